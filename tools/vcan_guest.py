"""Run a command on a real Linux kernel with vcan, where this machine's own kernel has none.

A virtme-ng guest (``vng``) boots a distribution kernel under QEMU and runs
the host's own userspace over a read-only 9p root, so the installed venv
and the checkout are there unchanged (``spec/rig.md``, "Kernel vcan on a
machine whose own kernel has none"). The guest command brings ``lo`` up,
loads ``vcan``, creates ``vcan0..vcanN-1`` and runs the command; it writes
its output and its exit status into ``out_dir``, the guest's only writable
directory that the host sees.

- :func:`guest_unavailable_reason`: ``None`` when a guest can run here, else
  what is missing (``qemu-system-x86_64``, ``vng``, busybox, a kernel image
  with a vcan module).
- :func:`run_in_guest`: boot one guest, run ``argv``, return a
  :class:`GuestResult`; a guest that outlives ``timeout_s`` is killed.
- ``python -m tools.vcan_guest [--interfaces N] [--timeout S] -- CMD...``:
  the same from a shell; prints the guest's output and exits with its status.

The pure part (finding the kernel among file names, the guest script, the
``vng`` command line, parsing the status file) is separate from the process
I/O so it is tested without booting anything.

>>> "ip link add dev vcan1 type vcan" in guest_script(["true"], "/tmp/out", interfaces=2, cwd="/")
True
"""

from __future__ import annotations

import argparse
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from xml.etree import ElementTree

from runtime.lifeline import Interrupted, interrupt_on_signals

__all__ = [
    "SCRIPT_NAME",
    "GuestResult",
    "JunitSummary",
    "find_vcan_kernel",
    "guest_script",
    "guest_unavailable_reason",
    "junit_summary",
    "parse_status",
    "run_in_guest",
    "run_process_group",
    "vng_command",
]

GUEST_ROOT = "/run/hostroot"  # where the guest mounts the host's root, cached, and chroots
ROOT_TAG = "hostroot"  # its 9p mount tag
KEEP_DIR = "/run/vcan-guest-keep"  # where a checkout under /tmp waits while the tmpfs goes over /tmp
SCRIPT_NAME = "guest.sh"  # what the guest runs
LOG_NAME = "guest.log"  # the guest's stdout and stderr; vng does not pass the guest's stdout back
STATUS_NAME = "guest.status"  # "ready <uptime s>" once vcan is up, then "rc <status>"
DEFAULT_TIMEOUT_S = 600.0
KILL_WAIT_S = 10.0
_VERSION_KEY = re.compile(r"(\d+)")


@dataclass(frozen=True)
class GuestResult:
    """What one guest run gave.

    Attributes
    ----------
    returncode : int or None
        The guest command's exit status; ``None`` if it never reported one
        (the guest did not boot, vcan could not be set up, the guest hung
        and was killed, the kernel panicked).
    log_text : str
        The guest command's stdout and stderr (and the set-up's), as written
        into ``out_dir``.
    ready : bool
        Whether ``lo`` and ``vcan0..vcanN-1`` were up before the command ran.
    boot_s : float or None
        Guest uptime when the command started [s] (boot time to the command).
    wall_s : float
        Host wall time of the whole run, from starting ``vng`` to its exit [s].
    timed_out : bool
        The guest was killed after ``timeout_s``.
    vng_returncode : int or None
        ``vng``'s own exit status (``None`` if it was killed).
    vng_stderr : str
        What ``vng`` and QEMU printed on the host.
    """

    returncode: int | None
    log_text: str
    ready: bool
    boot_s: float | None
    wall_s: float
    timed_out: bool
    vng_returncode: int | None
    vng_stderr: str

    def describe(self) -> str:
        """One line: how the guest run ended."""
        if self.timed_out:
            booted = f", vcan up after {self.boot_s:.0f} s" if self.boot_s is not None else ", vcan never up"
            return f"the guest was killed after {self.wall_s:.0f} s (timeout{booted})"
        if not self.ready:
            return f"the guest never had vcan up (vng exit status {self.vng_returncode})"
        if self.returncode is None:
            return f"the guest command reported no exit status (vng exit status {self.vng_returncode})"
        return f"the guest command exited with status {self.returncode} (boot {self.boot_s:.0f} s, " \
               f"wall {self.wall_s:.0f} s)"


def find_vcan_kernel(kernel_images: Iterable[str], module_lists: Mapping[str, str]) -> str | None:
    """The newest kernel version that has both an image and a vcan module.

    Parameters
    ----------
    kernel_images : iterable of str
        File names in ``/boot`` (``vmlinuz-6.1.0-58-amd64``, ...).
    module_lists : mapping of str to str
        Kernel version -> the text of its ``modules.dep`` and
        ``modules.builtin`` (vcan may be a module or built in).

    Returns
    -------
    str or None
        The version (``6.1.0-58-amd64``), or None.
    """
    versions = [name.removeprefix("vmlinuz-") for name in kernel_images if name.startswith("vmlinuz-")]
    with_vcan = [v for v in versions if re.search(r"(^|/)vcan\.ko", module_lists.get(v, ""), re.MULTILINE)]
    if not with_vcan:
        return None
    return max(with_vcan, key=lambda v: [int(part) for part in _VERSION_KEY.findall(v)])


def guest_script(argv: Sequence[str], out_dir: str, *, interfaces: int, cwd: str,
                 env: Mapping[str, str] | None = None) -> str:
    """The POSIX shell script the guest runs (written to ``out_dir/guest.sh``).

    Output goes to ``out_dir/guest.log``: vng does not pass the guest's
    stdout back. ``out_dir/guest.status`` gets ``ready <uptime>`` once
    ``lo`` and ``vcan0..vcan{interfaces-1}`` are up and ``rc <status>`` when
    ``argv`` is done; the status is written to a temporary name and renamed,
    so a half-written file never reads as a status.

    ``argv`` runs chrooted in the host's root as the second, cached 9p
    export of :func:`vng_command` (read-only, ``cache=loose``): vng mounts
    its root without a cache, and every Python start-up and import then
    pays 9p round trips (``python -c pass`` took 17 s there, 4.5 s here,
    under load). In the chroot ``/proc``, ``/sys`` and ``/dev`` are the
    guest's, ``/tmp`` is a fresh guest-only tmpfs (the only writable place
    besides ``out_dir``, which is bound at its own path).

    Raises
    ------
    ValueError
        If ``argv`` is empty or ``interfaces`` is not in 1..64.
    """
    if not argv:
        raise ValueError("argv: expected a command, got nothing")
    if not 1 <= interfaces <= 64:
        raise ValueError(f"interfaces: expected 1..64 vcan interfaces, got {interfaces}")
    out, root = shlex.quote(out_dir), GUEST_ROOT
    status = f"{out}/{STATUS_NAME}"
    vcans = "\n".join(f"ip link add dev vcan{k} type vcan && ip link set up vcan{k} || fail" for k in range(interfaces))
    exports = "".join(f"export {name}={shlex.quote(value)}\n" for name, value in sorted((env or {}).items()))
    inner = f"cd {shlex.quote(cwd)} && exec {shlex.join(argv)}"
    # A checkout under /tmp (CI may clone there) would vanish under the guest's own /tmp: keep it
    # by binding it aside before the tmpfs goes over /tmp, and back into place after.
    kept = cwd.rstrip("/") if cwd.startswith("/tmp/") and cwd.rstrip("/") != "/tmp" else None
    keep_aside = keep_back = ""
    if kept is not None:
        q = shlex.quote(kept)
        keep_aside = f"mkdir -p {KEEP_DIR} && mount --bind {root}{q} {KEEP_DIR} || fail\n"
        keep_back = f"mkdir -p {root}{q} && mount --bind {KEEP_DIR} {root}{q} || fail\n"
    return f"""exec >{out}/{LOG_NAME} 2>&1
fail() {{ echo 'vcan-guest: setting up the guest failed'; exit 125; }}
ip link set lo up || fail
modprobe vcan || fail
{vcans}
mkdir -p {root} || fail
mount -t 9p -o ro,trans=virtio,version=9p2000.L,access=any,msize=512000,cache=loose {ROOT_TAG} {root} || fail
for d in proc sys dev; do mount --rbind /$d {root}/$d || fail; done
{keep_aside}mount -t tmpfs -o mode=1777 guest-tmp {root}/tmp || fail
{keep_back}mkdir -p {root}{out} && mount --bind {out} {root}{out} || fail
{exports}echo "ready $(cut -d' ' -f1 /proc/uptime)" > {status}
chroot {root} /bin/sh -c {shlex.quote(inner)}
rc=$?
{{ cat {status}; echo "rc $rc"; }} > {status}.tmp && mv {status}.tmp {status}
exit $rc
"""


def vng_command(vng: str, kernel: str, out_dir: str, *, cpus: int = 2, memory: str = "4G") -> list[str]:
    """The ``vng`` command line that boots ``kernel`` and runs ``out_dir/guest.sh``.

    The script goes in a file, not in ``--exec``: vng passes ``--exec`` on
    the kernel command line (base64), which x86 cuts at 2048 bytes, and a
    cut script left the guest hanging without a word (seen here).
    ``--disable-kvm``: software emulation, as where there is no /dev/kvm;
    a guest under KVM was seen to hang at the start of the kernel (rig.md).
    ``--force-9p``: the host root over 9p, read-only, no virtiofsd needed;
    ``--qemu-opts`` exports it a second time, read-only too, for the cached
    mount of :func:`guest_script` (one virtio 9p device serves one mount).
    ``out_dir`` is the only writable host directory. No ``--network``: vng
    then gives QEMU ``-net none``, so the guest has ``lo`` and the vcans only.
    """
    # "--qemu-opts=..." in one word: its value starts with "-", which argparse would take for an option.
    root = (f"-fsdev local,id={ROOT_TAG},path=/,security_model=none,readonly=on,multidevs=remap "
            f"-device virtio-9p-pci,fsdev={ROOT_TAG},mount_tag={ROOT_TAG}")
    return [vng, "--run", kernel, "--disable-kvm", "--force-9p", "--cpus", str(cpus), "--memory", memory,
            "--rwdir", out_dir, f"--qemu-opts={root}",
            "--exec", f"sh {shlex.quote(os.path.join(out_dir, SCRIPT_NAME))}"]


def parse_status(text: str) -> tuple[float | None, int | None]:
    """``(boot_s, returncode)`` from a ``guest.status`` file; None for what it lacks.

    >>> parse_status("ready 38.93\\nrc 0\\n")
    (38.93, 0)
    >>> parse_status("")
    (None, None)
    """
    boot_s: float | None = None
    returncode: int | None = None
    for line in text.splitlines():
        key, _, value = line.partition(" ")
        try:
            if key == "ready":
                boot_s = float(value)
            elif key == "rc":
                returncode = int(value)
        except ValueError:
            continue  # a torn line: whatever it said is not known
    return boot_s, returncode


@dataclass(frozen=True)
class JunitSummary:
    """The totals of a pytest ``--junitxml`` report, and what went wrong, test by test.

    ``problems``: one entry per failed, erroring or skipped test case: its
    id, the kind, pytest's text (the traceback), and what the test printed
    (its ``system-out`` and ``system-err``, with ``-o junit_logging=all``).
    """

    tests: int
    failures: int
    errors: int
    skipped: int
    problems: tuple[str, ...]

    @property
    def all_passed(self) -> bool:
        """At least one test, and every one passed (a skip is not a pass here)."""
        return self.tests > 0 and self.failures == self.errors == self.skipped == 0


def junit_summary(xml_text: str) -> JunitSummary:
    """Parse a pytest junit XML report (``<testsuites><testsuite ...>``).

    >>> junit_summary('<testsuites><testsuite tests="2" failures="0" errors="0" skipped="1">'
    ...               '<testcase classname="t" name="a"><skipped message="no"/></testcase>'
    ...               '</testsuite></testsuites>').problems
    ('t::a skipped: no',)

    Raises
    ------
    ValueError
        If the text is not such a report.
    """
    try:
        root = ElementTree.fromstring(xml_text)
    except ElementTree.ParseError as exc:
        raise ValueError(f"not a junit XML report: {exc}") from exc
    suites = [root] if root.tag == "testsuite" else root.findall("testsuite")
    if not suites:
        raise ValueError(f"not a junit XML report: no <testsuite> under <{root.tag}>")
    totals = {key: sum(int(suite.get(key, "0")) for suite in suites)
              for key in ("tests", "failures", "errors", "skipped")}
    problems = []
    for case in (case for suite in suites for case in suite.iter("testcase")):
        # What the test printed and logged, when pytest ran with -o junit_logging=all.
        captured = [f"--- {e.tag}:\n{e.text}" for e in (*case.findall("system-out"), *case.findall("system-err"))
                    if e.text and e.text.strip()]
        for kind in ("failure", "error", "skipped"):
            for element in case.findall(kind):
                text = "\n".join(part for part in (element.get("message", ""), element.text or "", *captured) if part)
                problems.append(f"{case.get('classname')}::{case.get('name')} {kind}: {text}".rstrip())
    return JunitSummary(problems=tuple(problems), **totals)


def _find_vng() -> str | None:
    # Beside this interpreter first: a venv's scripts are not on PATH unless it is activated.
    beside = Path(sys.executable).parent / "vng"
    return str(beside) if os.access(beside, os.X_OK) else shutil.which("vng")


def _installed_vcan_kernel(boot: Path = Path("/boot"), modules: Path = Path("/lib/modules")) -> str | None:
    try:
        images = [p.name for p in boot.glob("vmlinuz-*") if os.access(p, os.R_OK)]
    except OSError:
        return None
    lists: dict[str, str] = {}
    for name in images:
        version = name.removeprefix("vmlinuz-")
        text = ""
        for listing in ("modules.dep", "modules.builtin"):
            try:
                text += (modules / version / listing).read_text(errors="replace")
            except OSError:
                pass
        lists[version] = text
    return find_vcan_kernel(images, lists)


def guest_unavailable_reason() -> str | None:
    """``None`` if :func:`run_in_guest` can boot a guest here, else everything that is missing.

    Checks, without booting: Linux on x86-64, ``qemu-system-x86_64`` on
    PATH, ``vng`` (beside this Python or on PATH), a busybox for vng's
    initramfs, and a readable ``/boot/vmlinuz-<version>`` whose
    ``/lib/modules/<version>`` has a vcan module.
    """
    if sys.platform != "linux" or os.uname().machine != "x86_64":
        return f"the kernel-vcan guest needs Linux on x86-64, this is {sys.platform} {os.uname().machine}"
    missing = []
    if shutil.which("qemu-system-x86_64") is None:
        missing.append("qemu-system-x86_64 (apt-get install qemu-system-x86)")
    if _find_vng() is None:
        missing.append("vng (pip install virtme-ng)")
    if not any(shutil.which(name) for name in ("busybox-static", "busybox.static", "busybox")):
        missing.append("busybox, for vng's initramfs (apt-get install busybox-static)")
    if _installed_vcan_kernel() is None:
        missing.append("a readable /boot/vmlinuz-<version> with a vcan module under /lib/modules/<version> "
                       "(apt-get install linux-image-amd64)")
    return f"no kernel-vcan guest: missing {'; '.join(missing)}" if missing else None


def run_in_guest(argv: Sequence[str], out_dir: str | os.PathLike[str], *, interfaces: int = 5,
                 timeout_s: float = DEFAULT_TIMEOUT_S, cwd: str | os.PathLike[str] | None = None,
                 env: Mapping[str, str] | None = None, cpus: int = 2, memory: str = "4G") -> GuestResult:
    """Boot a fresh guest with ``vcan0..vcan{interfaces-1}``, run ``argv`` in it, return what happened.

    Parameters
    ----------
    argv : sequence of str
        The command (absolute paths are safest: the guest's PATH is the
        host's, exported by the script, but no shell start-up files run).
    out_dir : str or os.PathLike
        An existing host directory, writable in the guest (at the same path);
        receives ``guest.sh`` (the script), ``guest.log`` and ``guest.status``.
    interfaces : int
        How many vcan interfaces, 1..64.
    timeout_s : float
        Host wall time after which the guest (vng, QEMU and all) is killed [s].
    cwd : str or os.PathLike, optional
        The command's directory (read-only in the guest); default this one.
    env : mapping of str to str, optional
        Variables exported to the command on top of ``PATH``.
    cpus, memory
        Guest CPUs and memory (QEMU ``-smp``, ``-m``).

    Raises
    ------
    RuntimeError
        If no guest can run here (:func:`guest_unavailable_reason`).
    ValueError
        As :func:`guest_script`.
    """
    reason = guest_unavailable_reason()
    if reason is not None:
        raise RuntimeError(reason)
    kernel = _installed_vcan_kernel()
    vng = _find_vng()
    assert kernel is not None and vng is not None  # guest_unavailable_reason checked both
    out = os.path.abspath(out_dir)
    for name in (LOG_NAME, STATUS_NAME):
        Path(out, name).unlink(missing_ok=True)  # never read an earlier run's status
    Path(out, SCRIPT_NAME).write_text(guest_script(
        argv, out, interfaces=interfaces, cwd=os.path.abspath(cwd or os.getcwd()),
        env={"PATH": os.environ.get("PATH", "/usr/bin:/bin"), **(env or {})}))
    command = vng_command(vng, f"/boot/vmlinuz-{kernel}", out, cpus=cpus, memory=memory)
    start = time.monotonic()
    vng_returncode, timed_out, vng_stderr = run_process_group(command, timeout_s)
    wall_s = time.monotonic() - start
    log_path, status_path = Path(out, LOG_NAME), Path(out, STATUS_NAME)
    log_text = log_path.read_text(errors="replace") if log_path.exists() else ""
    boot_s, returncode = parse_status(status_path.read_text() if status_path.exists() else "")
    return GuestResult(returncode=returncode, log_text=log_text, ready=boot_s is not None, boot_s=boot_s,
                       wall_s=wall_s, timed_out=timed_out, vng_returncode=vng_returncode, vng_stderr=vng_stderr)


def run_process_group(command: Sequence[str], timeout_s: float) -> tuple[int | None, bool, str]:
    """Run ``command`` in a session of its own; ``(returncode, timed_out, stderr)``.

    vng -> sh -> virtme-run -> QEMU is one process group: after ``timeout_s``
    [s], and whenever this call ends (Ctrl-C, a pytest timeout), every
    process still in it is killed, so nothing of a guest outlives the call.
    ``returncode`` is None when the command was killed.
    """
    with tempfile.TemporaryFile() as stderr:
        # vng runs virtme-run by name: the directory of this interpreter's scripts (the venv's bin,
        # where pip put both) first on PATH, so an interpreter run without activating its venv works.
        path = os.pathsep.join([os.path.dirname(sys.executable), os.environ.get("PATH", "/usr/bin:/bin")])
        proc = subprocess.Popen(command, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=stderr,
                                start_new_session=True, env={**os.environ, "PATH": path})
        timed_out = False
        try:
            proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            timed_out = True
        finally:
            _kill_group(proc)
        stderr.seek(0)
        return (None if timed_out else proc.returncode), timed_out, stderr.read().decode(errors="replace")


def _kill_group(proc: subprocess.Popen[bytes]) -> None:
    """SIGKILL what is left of ``proc``'s process group (by its id) and reap ``proc``."""
    if proc.poll() is None:
        # The leader is not yet reaped, so the group id is still ours.
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(KILL_WAIT_S)
        return
    # The leader exited; a member left behind (QEMU) keeps the group id reserved, so a process
    # other than the (reaped) leader in this group is one we started.
    for pid in _group_members(proc.pid):
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass


def _group_members(pgid: int) -> list[int]:
    members = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == pgid:
            continue
        try:
            stat = (entry / "stat").read_text()
        except OSError:
            continue
        fields = stat.rsplit(")", 1)[-1].split()  # after "pid (comm)": state ppid pgrp ...
        if len(fields) > 2 and int(fields[2]) == pgid:
            members.append(int(entry.name))
    return members


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tools.vcan_guest",
                                     description="Run a command in a fresh Linux guest with kernel vcan "
                                                 "(virtme-ng, QEMU without KVM, no network device).")
    parser.add_argument("--interfaces", type=int, default=5, help="vcan0..vcanN-1 (default 5)")
    parser.add_argument("--timeout", type=float, default=DEFAULT_TIMEOUT_S, help="kill the guest after S s")
    parser.add_argument("--out", help="host directory for guest.log and guest.status (default: a temporary one)")
    parser.add_argument("command", nargs=argparse.REMAINDER, help="-- CMD...")
    args = parser.parse_args(argv)
    command = args.command[1:] if args.command[:1] == ["--"] else args.command
    if not command:
        parser.error("expected a command after --")
    reason = guest_unavailable_reason()
    if reason is not None:
        print(f"vcan_guest: {reason}", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory(prefix="vcan-guest-") as scratch:
        out = args.out or scratch
        os.makedirs(out, exist_ok=True)
        try:
            # SIGTERM and SIGHUP end the guest as Ctrl-C does (run_process_group's finally kills it).
            with interrupt_on_signals():
                result = run_in_guest(command, out, interfaces=args.interfaces, timeout_s=args.timeout)
        except ValueError as exc:
            print(f"vcan_guest: {exc}", file=sys.stderr)
            return 2
        except Interrupted as stop:
            print(f"vcan_guest: {stop.name}: the guest was stopped", file=sys.stderr)
            return stop.exit_status
    sys.stdout.write(result.log_text)
    if result.returncode is None:
        sys.stderr.write(result.vng_stderr)
    print(f"vcan_guest: {result.describe()}", file=sys.stderr)
    return result.returncode if result.returncode is not None else 125


if __name__ == "__main__":
    sys.exit(main())
