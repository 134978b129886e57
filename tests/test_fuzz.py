"""The fuzz harness (tools/fuzz.py): a short run of every target, and proof that its oracle catches findings.

The full runs (a million inputs per target) are ``python -m tools.fuzz --target all --inputs 1000000``;
here each target gets a few thousand, so that the generators are seen to reach past each parser's
first check (every target accepts some inputs and rejects others) and nothing new is found.
"""

from __future__ import annotations

import ast
import random
import re
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import common as mav

import hil.vcan_medium as vcan_medium
import tools.fuzz as fuzz
from firmware_py.mavlink_vehicle import MavlinkConfig, MavlinkVehicle, ParameterTable, ParamSpec
from runtime.scenario import ScenarioError, parse_scenario

ROOT = Path(__file__).resolve().parents[1]
SHORT_RUN = {"can-robot": 3000, "can-vesc": 3000, "neighbour": 3000, "mavlink": 3000, "socketcand": 3000,
             "scenario": 2000}

# Parser bugs the fuzzer found and that are not fixed yet (signature patterns), each with a strict
# xfail reproducer below; none today. Fixed since, their reproducers now plain tests below: tomllib's
# RecursionError and ValueError, an int beyond the float range, a waypoint on the start (IndexError)
# or far beyond the others (ZeroDivisionError), a designed gain outside its key's range, PARAM_SET
# of +-FLT_MAX.
KNOWN_FINDINGS: dict[str, tuple[str, ...]] = {}


def test_every_target_has_a_short_run() -> None:
    assert set(SHORT_RUN) == set(fuzz.all_targets())


@pytest.mark.parametrize("name", sorted(SHORT_RUN))
def test_short_run_finds_nothing_new(name: str) -> None:
    target = fuzz.all_targets()[name]()
    try:
        report = fuzz.run_target(target, inputs=SHORT_RUN[name], seed=1, input_limit_s=5.0, shrink_seconds=0.0)
    finally:
        target.close()
    assert report.inputs == SHORT_RUN[name]
    assert report.accepted > 0, "the generator never got an input accepted"
    assert report.rejections > 0, "the generator never got an input rejected"
    known = KNOWN_FINDINGS.get(name, ())
    new = {signature: record.input_text[:500] for signature, record in report.distinct.items()
           if not any(re.fullmatch(pattern, signature) for pattern in known)}
    assert not new, f"new findings: {new}"


# --------------------------------------------------------------------------------- the known parser bugs

_DEFAULT = (ROOT / "runtime" / "scenarios" / "default.toml").read_text(encoding="utf-8")


def test_deeply_nested_toml_is_a_scenario_error() -> None:
    with pytest.raises(ScenarioError):
        parse_scenario("a = " + "[" * 1200)


def test_integer_of_4400_digits_is_a_scenario_error() -> None:
    with pytest.raises(ScenarioError):
        parse_scenario("a = " + "9" * 4400)


def test_integer_beyond_float_range_is_a_scenario_error() -> None:
    with pytest.raises(ScenarioError):
        parse_scenario(_DEFAULT.replace("duration_s = 60.0", "duration_s = 1" + "0" * 309))


_WAYPOINTS = (ROOT / "runtime" / "scenarios" / "waypoints.toml").read_text(encoding="utf-8")
_LEGS = "waypoints_m = [[4.0, 1.0], [8.0, 0.0], [12.0, 1.5]]"


def test_waypoints_on_the_start_give_a_leader_that_stays_there() -> None:
    assert _LEGS in _WAYPOINTS and "stop_s = 3.0" in _WAYPOINTS  # with stops at every waypoint
    s = parse_scenario(_WAYPOINTS.replace(_LEGS, "waypoints_m = [[0.0, 0.0], [0.0, 0.0]]"))
    for t in (0.0, 1.0, 5.0, 100.0):
        sample = s.path.sample(t)
        assert (sample.hx_m, sample.hy_m, sample.hvx_m_s, sample.hvy_m_s) == (0.0, 0.0, 0.0, 0.0)
    # Its resolved scenario (the run's scenario.toml) keeps the waypoints as given and loads again
    # (fuzz finding: it once wrote back the empty list the path kept, which the loader refuses).
    again = parse_scenario(s.to_toml())
    assert again.path.waypoints == ((0.0, 0.0), (0.0, 0.0)) and again.to_toml() == s.to_toml()


def test_far_waypoint_is_a_scenario_error() -> None:
    with pytest.raises(ScenarioError, match=r"waypoints_m\[0\].*\[-1000000.0, 1000000.0\] m"):
        parse_scenario(_WAYPOINTS.replace(_LEGS, "waypoints_m = [[4.4e32, 1.0], [8.0, 0.0], [12.0, 1.5]]"))


def test_a_designed_gain_outside_its_range_is_refused_at_load() -> None:
    husky = (ROOT / "runtime" / "scenarios" / "husky.toml").read_text(encoding="utf-8")
    assert "inductance_h = 0.0008" in husky
    with pytest.raises(ScenarioError, match=r"'gains\.k4', designed from the \[robot\] constants.*set 'gains\.k4'"):
        parse_scenario(husky.replace("inductance_h = 0.0008", "inductance_h = 0.00008"))
    # Given explicitly, the same robot loads, and its resolved scenario loads again unchanged.
    scenario = parse_scenario(husky.replace("inductance_h = 0.0008", "inductance_h = 0.00008")
                              + "\n[gains]\nk4 = 0.5\n")
    assert scenario.gains.k4 == 0.5 and parse_scenario(scenario.to_toml()) == scenario


@pytest.mark.parametrize("value", [3.4028234663852886e38, -3.4028234663852886e38])
def test_param_set_of_float32_max_is_refused_by_an_echo(value: float) -> None:
    vehicle = MavlinkVehicle(MavlinkConfig(1), ParameterTable([ParamSpec("FORM_K1", 1.0, 0.001, 100.0)]))
    station = mav.MAVLink(None, 255, 190)
    message = station.param_set_encode(1, 1, b"FORM_K1", value, mav.MAV_PARAM_TYPE_REAL32)
    replies = vehicle.receive(message.pack(station), 1.0)
    assert vehicle.stats.handler_errors == 0 and vehicle.stats.param_refused == 1 and len(replies) == 1
    echo = mav.MAVLink(None, 1, 1).parse_char(replies[0])
    assert echo.param_id == "FORM_K1" and echo.param_value == 1.0  # the unchanged value


# --------------------------------------------------------------------------------- the oracle catches findings


class ToyError(ValueError):
    """The toy parser's documented error."""


def toy_parse(data: bytes) -> bytes:
    """A length-prefixed record with a checksum byte; a record shorter than its prefix is the bug."""
    n = data[0] if data else 0
    body = data[1:1 + n]
    if data[1 + n] != sum(body) & 0xFF:  # IndexError when the record is cut short: undocumented
        raise ToyError("bad checksum")
    if body.startswith(b"\xfe"):
        while True:  # a hang
            pass
    return body


class ToyTarget(fuzz.FuzzTarget[bytes]):
    name = "toy"
    covers = "a length-prefixed record (a deliberately broken parser)"
    documented = ("ToyError",)

    def __init__(self, hangs: bool = False) -> None:
        self.hangs = hangs

    def reset(self) -> None:
        pass

    def generate(self, rng: random.Random, mutator: fuzz.Mutator, pool: fuzz.OutcomePool[bytes]) -> bytes:
        data = b"\x02ab\xc3" if rng.random() < 0.5 else b"\x02\xfe\x00\xfe"
        return data if rng.random() < 0.2 else mutator.mutate(data, max_len=8)

    def run(self, inp: bytes) -> str:
        if not self.hangs and inp[1:2] == b"\xfe":
            return fuzz.ACCEPTED
        _, error = fuzz.expect((ToyError,), toy_parse, inp)
        return fuzz.ACCEPTED if error is None else fuzz.rejected(error)

    def describe(self, inp: bytes) -> str:
        return repr(inp)

    def shrink(self, inp: bytes) -> Iterator[bytes]:
        return fuzz._shrink_bytes(inp)


def test_cli_reports_an_undocumented_exception_and_exits_1(capsys: pytest.CaptureFixture[str]) -> None:
    status = fuzz.main(["--target", "toy", "--inputs", "400", "--quiet", "--shrink-seconds", "2", "--stuck-s", "0"],
                       targets={"toy": ToyTarget})
    out = capsys.readouterr().out
    assert status == 1
    assert "FINDING in toy" in out and "IndexError at" in out and "in toy_parse" in out
    assert "Traceback (most recent call last)" in out
    minimal = re.search(r"minimal: (b'.*')", out)
    assert minimal is not None and len(ast.literal_eval(minimal.group(1))) <= 2
    assert "| toy | 400 |" in out and "exit 1" in out


def test_a_hang_is_interrupted_and_the_run_goes_on() -> None:
    report = fuzz.run_target(ToyTarget(hangs=True), inputs=25, seed=3, input_limit_s=0.2, shrink_seconds=0.0)
    hangs = [record for signature, record in report.distinct.items() if signature.startswith("hang")]
    assert hangs and hangs[0].finding.kind == "hang" and "toy_parse" in hangs[0].finding.summary
    assert report.inputs == 25 and report.accepted + report.rejections > 0


def test_a_lax_key_parser_breaks_the_canonical_key_property(monkeypatch: pytest.MonkeyPatch) -> None:
    def lax(key: str) -> int:
        return int(key.split("/")[-2])  # accepts '/007/', ' 7', any prefix

    monkeypatch.setattr(fuzz, "robot_id_from_key", lax)
    report = fuzz.run_target(fuzz.NeighbourTarget(), inputs=2000, seed=1, shrink_seconds=0.0)
    assert "property: robot_id_from_key" in report.distinct
    assert any(signature.startswith(("ValueError", "IndexError")) for signature in report.distinct)


def test_a_medium_bug_is_caught_on_both_paths(monkeypatch: pytest.MonkeyPatch) -> None:
    real = vcan_medium._parse_send

    def buggy(args):  # type: ignore[no-untyped-def]
        if len(args) > 1 and args[1] == b"7":
            raise KeyError("dlc 7")
        return real(args)

    monkeypatch.setattr(vcan_medium, "_parse_send", buggy)
    target = fuzz.SocketcandTarget()
    try:
        report = fuzz.run_target(target, inputs=1500, seed=2, shrink_seconds=0.0)
    finally:
        target.close()
    assert "property: no internal error" in report.distinct  # bcm mode: the catch-all answered
    assert any(signature.startswith("KeyError at hil/vcan_medium.py") for signature in report.distinct)  # raw mode


def test_runs_are_deterministic() -> None:
    first, second = (fuzz.run_target(fuzz.CanTarget(fuzz.RobotProfile()), inputs=800, seed=7) for _ in range(2))
    assert (first.accepted, first.rejected) == (second.accepted, second.rejected)


def test_command_line_runs_a_target() -> None:
    done = subprocess.run([sys.executable, "-m", "tools.fuzz", "--target", "neighbour", "--inputs", "300", "--quiet"],
                          cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stdout + done.stderr
    assert "| neighbour | 300 |" in done.stdout and "0 findings: exit 0" in done.stdout
