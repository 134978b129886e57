"""Helpers shared by the CAN tests."""

from __future__ import annotations

import time

import can

WAIT_S = 10.0


def recv_n(bus: can.BusABC, n: int, timeout_s: float = WAIT_S) -> list[can.Message]:
    """Up to ``n`` frames from ``bus``, waiting at most ``timeout_s`` [s] in all."""
    deadline, out = time.monotonic() + timeout_s, []
    while len(out) < n and (remaining := deadline - time.monotonic()) > 0:
        message = bus.recv(timeout=min(remaining, 1.0))
        if message is not None:
            out.append(message)
    return out
