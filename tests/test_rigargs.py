"""The rig processes' shared command line: what the launcher writes, each process reads back."""

from __future__ import annotations

from pathlib import Path

import pytest

from runtime.rigargs import READY_TIMEOUT_S, RigArgs, parse_rig_args
from runtime.zenoh_setup import RigCredentials, write_credentials


def test_rig_args_round_trip_through_the_command_line() -> None:
    base = RigArgs(scenario=Path("s.toml"), run_dir=Path("run"), mode="lockstep", router_port=7447,
                   can_interface="socketcan", can_port=None, channel_prefix="vcan", robot=2)
    assert parse_rig_args(base.to_argv(), "test", needs_robot=True) == base
    assert "--ready-timeout" not in base.to_argv()  # the default is not spelled out
    slow = RigArgs(**{**base.__dict__, "ready_timeout_s": 900.0, "command_timeout_s": 30.0,
                      "can_interface": "socketcand", "can_port": 29536})
    assert parse_rig_args(slow.to_argv(), "test", needs_robot=True) == slow
    assert base.ready_timeout_s == READY_TIMEOUT_S
    secured = RigArgs(**{**base.__dict__, "zenoh_credentials": Path("/run/secrets/robot2.json")})
    assert parse_rig_args(secured.to_argv(), "test", needs_robot=True) == secured
    assert "--zenoh-credentials" not in base.to_argv() and base.zenoh_credential() is None


def test_a_process_reads_its_own_credentials_file_and_no_password_is_on_its_command_line(tmp_path) -> None:  # noqa: ANN001
    credentials = RigCredentials.generate(3)
    files = write_credentials(credentials, tmp_path / "secrets")
    args = RigArgs(Path("s.toml"), Path("run"), "lockstep", 7447, "socketcan", None, "vcan", 2,
                   zenoh_credentials=files.by_principal["robot2"])
    parsed = parse_rig_args(args.to_argv(), "test", needs_robot=True)
    assert parsed.zenoh_credential() == credentials.credential("robot2")
    assert not any(c.password in " ".join(args.to_argv()) for c in credentials.by_principal.values())


def test_a_ready_timeout_that_is_not_positive_is_refused() -> None:
    argv = RigArgs(Path("s.toml"), Path("run"), "lockstep", 7447, "socketcan", None, "vcan", 1).to_argv()
    for option in ("--ready-timeout", "--command-timeout"):
        with pytest.raises(SystemExit):
            parse_rig_args([*argv, option, "0"], "test", needs_robot=True)
