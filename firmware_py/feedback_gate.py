"""Which wheel feedback a lockstep step uses when a tick's frame is missing (lost, late or refused).

A firmware that ran its odometry on whatever feedback it held would take a
missing frame's wheel as standing still for a tick and then as moving twice
as far the next: a speed spike that the current loop answers at the voltage
limit. Instead, a step uses a *complete* sample (both wheels' frames of one
tick): the newest one, with the time since the previous complete sample
(``feedback_dt_s``), or, when this tick's is incomplete, the previous one
again with ``feedback_dt_s = 0`` (the estimate is held; the counts of the
next complete sample cover the gap). Without missing frames every sample is
complete and one tick apart, and ``feedback_dt_s`` is None (the period):
the same step as without the gate, bit for bit.

Pure bookkeeping (no I/O).
"""

from __future__ import annotations

from firmware_py.firmware import WheelFeedbackSample
from protocols.can_codec import Wheel, WheelFeedback
from protocols.vesc_codec import VescStatus5


class FeedbackGate:
    """Complete wheel-feedback samples for lockstep steps.

    Parameters
    ----------
    period_s : float
        Control period [s].
    last_tick : int, optional
        Tick of the last complete sample already used (a firmware restarted
        from a checkpoint: the checkpoint's tick), with ``last_sample``.
    last_sample : WheelFeedbackSample, optional
        That sample (the checkpoint's counts).
    """

    def __init__(self, period_s: float, last_tick: int | None = None,
                 last_sample: WheelFeedbackSample | None = None) -> None:
        self.period_s = period_s
        self._right = self._left = False
        self._tick = last_tick
        self._sample = last_sample
        self.held_ticks = 0  # steps that held the estimate (this tick's feedback incomplete)

    def arrived(self, message: object) -> None:
        """Note a decoded frame of this tick (anything but wheel feedback is ignored)."""
        # A wheel's position: the reference driver's feedback frame, a VESC's STATUS_5 (its tachometer).
        if isinstance(message, (WheelFeedback, VescStatus5)):
            if message.wheel is Wheel.RIGHT:
                self._right = True
            else:
                self._left = True

    def take(self, tick: int, latest: WheelFeedbackSample | None) -> tuple[WheelFeedbackSample, float | None]:
        """The sample for the step of ``tick`` and its ``feedback_dt_s``; ``latest``: both wheels' newest."""
        if self._right and self._left and latest is not None:
            gap = 1 if self._tick is None else tick - self._tick
            self._right = self._left = False
            self._tick, self._sample = tick, latest
            return latest, None if gap == 1 else gap * self.period_s
        self.held_ticks += 1
        held = self._sample if self._sample is not None else latest
        return (held if held is not None else WheelFeedbackSample(0, 0, 0.0, 0.0)), 0.0
