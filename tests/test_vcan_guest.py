"""The kernel-vcan tests in a Linux guest, where this kernel has no vcan (see vcan_policy.py).

One guest (``tools.vcan_guest``: virtme-ng, QEMU without KVM, no network
device) runs ``python -m pytest -m vcan tests/test_kernel_vcan.py``; this
test passes only if that session ran at least one test and every one of
them passed (no failure, no error, no skip). The rest tests the guest
tool's pure parts, without a guest.
"""

from __future__ import annotations

import os
import shlex
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import vcan_policy

from tools.vcan_guest import (
    find_vcan_kernel,
    guest_script,
    junit_summary,
    parse_status,
    run_in_guest,
    run_process_group,
    vng_command,
)

REPO = Path(__file__).resolve().parents[1]
GUEST_TIMEOUT_S = 900.0  # a hung guest is killed after this; a good run takes 6-10 minutes here
LOG_TAIL_CHARS = 6000


@pytest.mark.slow
@pytest.mark.timeout(GUEST_TIMEOUT_S + 120)  # the guest's own timeout ends it first
def test_kernel_vcan_tests_pass_in_a_guest(tmp_path: Path) -> None:
    """Passes when a guest session ran every kernel-vcan test and all passed. One session: the
    suite's time budget has no room for a second (a session takes about 7 minutes here), and the
    stalls once put down to load were most likely the firmware giving up on a plant that waited out a
    30 s command timeout (fixed: see ``firmware_py.process.FirmwareProcess.run_lockstep``)."""
    if vcan_policy.host_has_vcan():
        pytest.skip("this kernel has vcan0..vcan4: the vcan tests ran on it directly")
    reason = vcan_policy.not_here_reason()
    if reason != vcan_policy.IN_GUEST:
        vcan_policy.skip_or_fail(str(reason))
    failure = _guest_session(tmp_path / "session")
    if failure is not None:
        pytest.fail(failure, pytrace=False)


def _guest_session(out: Path) -> str | None:
    """One guest running ``tests/test_kernel_vcan.py``: None if every test ran and passed, else why not."""
    out.mkdir(parents=True)
    junit = out / "junit.xml"
    argv = [sys.executable, "-m", "pytest", "-m", "vcan", str(vcan_policy.KERNEL_VCAN_FILE.relative_to(REPO)),
            "-p", "no:cacheprovider",  # the checkout is read-only in the guest
            "-p", "no:hypothesispytest",  # not used there, and each import costs seconds in a guest
            # In the shared directory, so the rig runs' directories and logs are here after the guest is gone.
            f"--junitxml={junit}", "-o", "junit_logging=all", f"--basetemp={out / 'guest-tmp'}",
            "-v", "-o", "console_output_style=times", "-rA", "--durations=0"]
    result = run_in_guest(argv, out, interfaces=vcan_policy.INTERFACES, timeout_s=GUEST_TIMEOUT_S, cwd=REPO,
                          env={"PYTHONDONTWRITEBYTECODE": "1", vcan_policy.REQUIRE_ENV: "1"})
    print(result.log_text)  # the guest's pytest output: shown with -rA, -s or on failure
    print(f"guest: {result.describe()}")
    tail = result.log_text[-LOG_TAIL_CHARS:] or result.vng_stderr[-LOG_TAIL_CHARS:]
    if not junit.exists():
        return f"{result.describe()}; the guest wrote no junit report. Its output ends:\n{tail}"
    summary = junit_summary(junit.read_text())
    if result.returncode == 0 and summary.all_passed:
        return None
    problems = "\n\n".join(summary.problems)
    return (f"{result.describe()}; in the guest: {summary.tests} tests, {summary.failures} failed, "
            f"{summary.errors} errors, {summary.skipped} skipped\n{problems}\n--- guest output ends:\n{tail}")


def test_find_vcan_kernel_takes_the_newest_with_an_image_and_a_vcan_module() -> None:
    dep = "kernel/drivers/net/can/vcan.ko: kernel/drivers/net/can/dev/can-dev.ko\n"
    lists = {"6.1.0-58-amd64": dep, "6.1.0-9-amd64": dep, "6.12.1-amd64": "kernel/fs/9p/9p.ko:\n",
             "6.2.0-1-amd64": "kernel/drivers/net/can/vcan.ko.xz:\n"}
    images = ["vmlinuz-6.1.0-9-amd64", "vmlinuz-6.1.0-58-amd64", "vmlinuz-6.12.1-amd64", "config-6.2.0-1-amd64",
              "initrd.img-6.1.0-58-amd64"]
    assert find_vcan_kernel(images, lists) == "6.1.0-58-amd64"  # 58 > 9 as numbers; 6.12 has no vcan
    assert find_vcan_kernel([*images, "vmlinuz-6.2.0-1-amd64"], lists) == "6.2.0-1-amd64"  # compressed module
    assert find_vcan_kernel(images, {"6.1.0-58-amd64": "kernel/drivers/net/can/vcan.ko\n"}) == "6.1.0-58-amd64"
    assert find_vcan_kernel(images, {"6.1.0-58-amd64": "kernel/drivers/net/can/xvcan.ko:\n"}) is None
    assert find_vcan_kernel([], lists) is None


def test_guest_script_sets_up_vcan_reports_its_status_and_quotes_the_command() -> None:
    script = guest_script(["python", "-c", "print('a b')"], "/tmp/o ut", interfaces=3, cwd="/work/main",
                          env={"X": "it's"})
    lines = script.splitlines()
    assert lines[0] == "exec >'/tmp/o ut'/guest.log 2>&1"  # vng does not pass the guest's stdout back
    assert [line for line in lines if "type vcan" in line] == [
        f"ip link add dev vcan{k} type vcan && ip link set up vcan{k} || fail" for k in range(3)]
    assert "export X='it'\"'\"'s'" in lines
    assert any("cache=loose" in line and line.startswith("mount -t 9p -o ro,") for line in lines)
    run = next(line for line in lines if line.startswith("chroot "))
    words = shlex.split(run)
    assert words[:4] == ["chroot", "/run/hostroot", "/bin/sh", "-c"]
    cd, _, command = words[4].partition(" && exec ")
    assert cd == "cd /work/main" and shlex.split(command) == ["python", "-c", "print('a b')"]
    assert lines[-1] == "exit $rc"
    for bad in ({"argv": []}, {"argv": ["true"], "interfaces": 0}, {"argv": ["true"], "interfaces": 65}):
        with pytest.raises(ValueError):
            guest_script(bad["argv"], "/tmp/o", interfaces=bad.get("interfaces", 1), cwd="/")  # type: ignore[arg-type]


def test_vng_command_has_no_network_and_runs_the_script_file() -> None:
    command = vng_command("/v/vng", "/boot/vmlinuz-6.1.0-58-amd64", "/tmp/out")
    assert command[:3] == ["/v/vng", "--run", "/boot/vmlinuz-6.1.0-58-amd64"]
    assert {"--disable-kvm", "--force-9p"} <= set(command)
    assert not any(word.startswith(("--network", "-n")) for word in command)
    assert command[command.index("--rwdir") + 1] == "/tmp/out"
    assert command[-2:] == ["--exec", "sh /tmp/out/guest.sh"]  # short: the kernel command line holds it
    root = next(word for word in command if word.startswith("--qemu-opts="))
    assert "readonly=on" in root and "path=/," in root


def test_parse_status_and_junit_summary() -> None:
    assert parse_status("ready 21.5\nrc 3\n") == (21.5, 3)
    assert parse_status("ready 21.5\n") == (21.5, None)
    assert parse_status("ready x\nrc\n") == (None, None)
    report = ('<testsuites><testsuite name="pytest" errors="1" failures="1" skipped="0" tests="3">'
              '<testcase classname="tests.t" name="ok"/>'
              '<testcase classname="tests.t" name="bad"><failure message="assert 1 == 2">trace</failure></testcase>'
              '<testcase classname="tests.t" name="err"><error message="boom"/>'
              '<system-err>plant: no token</system-err></testcase>'
              '</testsuite></testsuites>')
    summary = junit_summary(report)
    assert (summary.tests, summary.failures, summary.errors, summary.skipped) == (3, 1, 1, 0)
    assert not summary.all_passed
    assert summary.problems == ("tests.t::bad failure: assert 1 == 2\ntrace",
                                "tests.t::err error: boom\n--- system-err:\nplant: no token")
    assert junit_summary('<testsuite tests="1" failures="0" errors="0" skipped="0"/>').all_passed
    assert not junit_summary('<testsuite tests="0"/>').all_passed  # nothing ran: not a pass
    for bad in ("", "<html/>"):
        with pytest.raises(ValueError):
            junit_summary(bad)


def _running(pid: int) -> bool:
    """Alive and not a zombie (a killed orphan stays a zombie until init reaps it)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return False
    return state not in ("Z", "X")


def _gone_soon(pid: int, within_s: float = 5.0) -> bool:
    deadline = time.monotonic() + within_s
    while _running(pid):
        if time.monotonic() > deadline:
            return False
        time.sleep(0.05)
    return True


@pytest.mark.parametrize("leader_s", [60.0, 0.0])
def test_run_process_group_leaves_nothing_running(tmp_path: Path, leader_s: float) -> None:
    """A leader that hangs is killed with its child at the timeout; a child that outlives its
    leader (QEMU after vng) is killed when the leader exits."""
    pid_file = tmp_path / "child.pid"
    child = f"import os, time; open({str(pid_file)!r}, 'w').write(str(os.getpid())); time.sleep(60)"
    leader = (f"import os, subprocess, sys, time; subprocess.Popen([sys.executable, '-c', {child!r}])\n"
              f"while not os.path.exists({str(pid_file)!r}): time.sleep(0.02)\n"
              f"time.sleep({leader_s})")
    start = time.monotonic()
    returncode, timed_out, _ = run_process_group([sys.executable, "-c", leader], timeout_s=3.0)
    pid = int(pid_file.read_text())
    try:
        assert timed_out is (leader_s > 0) and returncode == (None if leader_s > 0 else 0)
        assert time.monotonic() - start < 13
        assert _gone_soon(pid), f"child {pid} left running"
    finally:
        if _running(pid):
            os.kill(pid, signal.SIGKILL)


def test_a_checkout_under_tmp_stays_visible_in_the_guest() -> None:
    # The guest mounts its own tmpfs over /tmp: a checkout there is bound aside first, back after.
    script = guest_script(["true"], "/tmp/out", interfaces=1, cwd="/tmp/clone")
    lines = script.splitlines()
    aside = next(k for k, line in enumerate(lines) if "/run/hostroot/tmp/clone /run/vcan-guest-keep" in line)
    tmpfs = next(k for k, line in enumerate(lines) if line.startswith("mount -t tmpfs"))
    back = next(k for k, line in enumerate(lines) if "/run/vcan-guest-keep /run/hostroot/tmp/clone" in line)
    assert aside < tmpfs < back
    assert "vcan-guest-keep" not in guest_script(["true"], "/tmp/out", interfaces=1, cwd="/work/main")


def test_sigterm_to_the_guest_tool_ends_its_guest(tmp_path: Path) -> None:
    """``kill PID`` of ``python -m tools.vcan_guest`` (a CI timeout, say) ends the guest's process
    group as Ctrl-C does, and exits 128 + 15. A stand-in for the guest: a process that sleeps."""
    pid_file = tmp_path / "guest.pid"
    guest = f"import os, time; open({str(pid_file)!r}, 'w').write(str(os.getpid())); time.sleep(60)"
    driver = ("import sys, tools.vcan_guest as g\n"
              "g.guest_unavailable_reason = lambda: None\n"
              f"g.run_in_guest = lambda *a, **k: g.run_process_group([sys.executable, '-c', {guest!r}], 60.0)\n"
              f"raise SystemExit(g.main(['--out', {str(tmp_path)!r}, '--', 'true']))")
    tool = subprocess.Popen([sys.executable, "-c", driver], cwd=REPO, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 20
        while not pid_file.exists() or not pid_file.read_text():
            assert time.monotonic() < deadline and tool.poll() is None, tool.stderr.read() if tool.stderr else ""
            time.sleep(0.05)
        pid = int(pid_file.read_text())
        tool.send_signal(signal.SIGTERM)
        _, stderr = tool.communicate(timeout=10)
        assert tool.returncode == 128 + signal.SIGTERM, stderr
        assert "SIGTERM: the guest was stopped" in stderr
        assert _gone_soon(pid), f"guest stand-in {pid} left running"
    finally:
        if tool.poll() is None:
            tool.kill()
            tool.wait()
        if pid_file.exists() and pid_file.read_text() and _running(int(pid_file.read_text())):
            os.kill(int(pid_file.read_text()), signal.SIGKILL)
