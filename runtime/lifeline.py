"""Stopping the rig whatever stops it: signals to the launcher, and children that end with it.

Launcher side: ``interrupt_on_signals`` turns SIGINT, SIGTERM and SIGHUP (Ctrl-C, ``kill PID``,
systemd or a CI timeout, a closed terminal) into ``Interrupted``, which the launcher handles as a
clean stop (children stopped, logs and ``truth.csv`` kept; exit status 128 + the signal).

Children: a launcher that is SIGKILLed runs no handler at all, so each child holds the read end of
a pipe whose only write end the launcher holds (``Lifeline``). The kernel closes that end when the
launcher dies however it dies; the child's watcher thread then reads EOF and stops its process:
SIGTERM to itself (its own clean stop), then, if that has not ended it within ``LOST_GRACE_S``,
``os._exit``. A pipe rather than ``PR_SET_PDEATHSIG``: the latter fires when the *thread* that
started the child ends, needs ``preexec_fn`` (unsafe in a process with Zenoh's threads) and is
Linux-only.
"""

from __future__ import annotations

import os
import signal
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from types import FrameType

LIFELINE_ENV = "FORMATION_SIL_LIFELINE_FD"
LOST_GRACE_S = 0.6  # a child whose launcher died is gone within this (and the read's wake-up) of it
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
LOST_EXIT_STATUS = 128 + signal.SIGTERM


class Interrupted(KeyboardInterrupt):
    """The process was asked to stop by ``signum``; a subclass of KeyboardInterrupt, so that code
    which already stops cleanly on Ctrl-C does so on every stop signal."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum

    @property
    def exit_status(self) -> int:
        return 128 + self.signum

    @property
    def name(self) -> str:
        return signal.Signals(self.signum).name


@contextmanager
def interrupt_on_signals() -> Iterator[None]:
    """Raise ``Interrupted`` in the main thread on the first stop signal; ignore later ones (the
    clean stop they interrupted would otherwise leave children behind). Restores the handlers."""
    raised = False

    def handler(signum: int, _frame: FrameType | None) -> None:
        nonlocal raised
        if not raised:
            raised = True
            raise Interrupted(signum)

    previous = {sig: signal.signal(sig, handler) for sig in STOP_SIGNALS}
    try:
        yield
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)


class Lifeline:
    """The launcher's end: a pipe whose read end every child inherits (``pass_fds`` and ``env``)."""

    def __init__(self) -> None:
        self.read_fd, self._write_fd = os.pipe()  # both close-on-exec: only pass_fds crosses

    def env(self) -> dict[str, str]:
        return {LIFELINE_ENV: str(self.read_fd)}

    def close(self) -> None:
        """Close both ends (after every child has been stopped): children still holding the read end
        see EOF, as they would if the launcher had died."""
        for fd in (self.read_fd, self._write_fd):
            try:
                os.close(fd)
            except OSError:
                pass


def follow_lifeline(grace_s: float = LOST_GRACE_S) -> bool:
    """In a child: stop this process when the launcher's end of the lifeline closes.

    Does nothing (returns False) where the process was not started with a lifeline, e.g. a plant
    or firmware run on its own.
    """
    value = os.environ.pop(LIFELINE_ENV, None)  # not handed on to processes this one starts
    if value is None:
        return False
    fd = int(value)

    def watch() -> None:
        try:
            while os.read(fd, 1):
                pass  # nothing is ever written; a read returns only at EOF
        except OSError:
            pass
        print("launcher gone: stopping", file=sys.stderr, flush=True)
        os.kill(os.getpid(), signal.SIGTERM)
        threading.Event().wait(grace_s)
        os._exit(LOST_EXIT_STATUS)  # the clean stop did not finish in time

    threading.Thread(target=watch, name="lifeline", daemon=True).start()
    return True
