"""Which motor drivers a standalone firmware has heard, and which frames it may send them.

Pure protocol state (time is an argument, house style 2), used by
``firmware_py.standalone``, the firmware run against whatever drivers are on its bus.
Its safety rules:

- a driver is *heard* once any frame of its own (feedback or status: a decoded message with a
  ``wheel``) has arrived, and *live* while the last one is at most ``silence_ns`` old;
- commands go out only while every driver of the robot is live (the law needs both wheels);
- a frame goes only to drivers that are live (:meth:`DriverPresence.may_command`), and a stop
  frame (zero volts, zero duty) only to drivers that have been heard at all
  (:meth:`DriverPresence.may_stop`): never a frame to a driver the firmware has not heard;
- which drivers a frame addresses is read from the frame itself, decoded with the bus's own codec
  (:func:`addressed_wheels`): a VESC ``SET_DUTY`` addresses its wheel's controller, the reference
  voltage command both drivers.

:class:`FeedbackFreshness` tells a free-running loop whether a new sample of both wheels has
arrived since its last step (real drivers send no SYNC that would mark one).

>>> from protocols.can_codec import Wheel
>>> p = DriverPresence(silence_ns=100)
>>> p.heard(Wheel.RIGHT, 0); p.all_live(50)
False
>>> p.heard(Wheel.LEFT, 40); p.all_live(90), p.all_live(120), p.silent(120)
(True, False, (<Wheel.RIGHT: 'right'>,))
"""

from __future__ import annotations

from protocols.can_codec import Wheel

WHEELS = (Wheel.RIGHT, Wheel.LEFT)


def message_wheel(message: object) -> Wheel | None:
    """The wheel (driver) a decoded message comes from or goes to, if it names one."""
    wheel = getattr(message, "wheel", None)
    return wheel if isinstance(wheel, Wheel) else None


def addressed_wheels(message: object) -> tuple[Wheel, ...]:
    """The drivers a decoded command frame addresses: its ``wheel``, or both (one frame for both
    drivers, the reference profile's voltage command)."""
    wheel = message_wheel(message)
    return WHEELS if wheel is None else (wheel,)


class DriverPresence:
    """When each of a robot's two drivers was last heard [ns, the caller's monotonic clock].

    Parameters
    ----------
    silence_ns : int
        A driver not heard for longer than this is silent [ns], positive.

    Raises
    ------
    ValueError
        If ``silence_ns`` is not positive.
    """

    def __init__(self, silence_ns: int) -> None:
        if silence_ns <= 0:
            raise ValueError(f"silence_ns must be positive [ns], got {silence_ns}")
        self.silence_ns = silence_ns
        self._last_ns: dict[Wheel, int] = {}

    def heard(self, wheel: Wheel, now_ns: int) -> None:
        """A frame of ``wheel``'s driver arrived at ``now_ns``."""
        self._last_ns[wheel] = now_ns

    def ever_heard(self, wheel: Wheel) -> bool:
        return wheel in self._last_ns

    def live(self, wheel: Wheel, now_ns: int) -> bool:
        last = self._last_ns.get(wheel)
        return last is not None and now_ns - last <= self.silence_ns

    def all_live(self, now_ns: int) -> bool:
        """Every driver of the robot heard within ``silence_ns``."""
        return all(self.live(w, now_ns) for w in WHEELS)

    def silent(self, now_ns: int) -> tuple[Wheel, ...]:
        """The drivers not live now (never heard, or quiet too long)."""
        return tuple(w for w in WHEELS if not self.live(w, now_ns))

    def may_command(self, wheels: tuple[Wheel, ...], now_ns: int) -> bool:
        """Whether a command frame addressing ``wheels`` may go out: every driver of the robot live."""
        return bool(wheels) and self.all_live(now_ns)

    def may_stop(self, wheels: tuple[Wheel, ...]) -> bool:
        """Whether a stop frame (zero) addressing ``wheels`` may go out: one of them was heard."""
        return any(self.ever_heard(w) for w in wheels)


class FeedbackFreshness:
    """Whether both wheels' feedback has been renewed since the last step.

    Every kind of feedback frame a wheel has ever sent (the reference's encoder frame; a VESC's
    STATUS and STATUS_5) must have arrived again since the last :meth:`take`, so that a step never
    mixes a new ERPM with the previous tachometer of a wheel. The sample's time is the newest
    frame's time stamp [s].
    """

    def __init__(self) -> None:
        self._kinds: set[tuple[str, Wheel]] = set()
        self._fresh: set[tuple[str, Wheel]] = set()
        self._stamp_s: float | None = None

    def arrived(self, message: object, stamp_s: float) -> None:
        """A feedback frame (decoded) arrived, stamped ``stamp_s`` [s]."""
        wheel = message_wheel(message)
        if wheel is None:
            return
        key = (type(message).__name__, wheel)
        self._kinds.add(key)
        self._fresh.add(key)
        if self._stamp_s is None or stamp_s > self._stamp_s:
            self._stamp_s = stamp_s

    def complete(self) -> bool:
        """Both wheels renewed, every kind of their feedback."""
        wheels = {w for _, w in self._fresh}
        return len(wheels) == len(WHEELS) and self._kinds <= self._fresh

    def take(self) -> float | None:
        """Start a new sample: return the time stamp of the one just used [s] (None: none)."""
        stamp, self._stamp_s = self._stamp_s, None
        self._fresh.clear()
        return stamp
