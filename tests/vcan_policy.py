"""Where the ``vcan``-marked tests run: on this kernel, in a kernel-vcan guest, or nowhere (skip).

- This kernel has ``vcan0..vcan4`` (:func:`runtime.canbus.vcan_available`): they
  run here, and ``tests/test_vcan_guest.py`` has nothing to do.
- Else, where :mod:`tools.vcan_guest` can boot a guest: ``test_vcan_guest.py``
  runs ``tests/test_kernel_vcan.py`` in one guest, and here they skip with
  :data:`IN_GUEST`.
- Else they skip with :func:`tools.vcan_guest.guest_unavailable_reason`.

``FORMATION_SIL_REQUIRE_VCAN=1`` (CI sets it) turns every skip that means
"did not run anywhere" into a failure; the guest's own report must show no
skip either.
"""

from __future__ import annotations

import functools
import os
from pathlib import Path

import pytest

from runtime.canbus import vcan_available
from tools.vcan_guest import guest_unavailable_reason

INTERFACES = 5  # vcan0..vcan4, one per robot of the default scenario
KERNEL_VCAN_FILE = Path(__file__).with_name("test_kernel_vcan.py")  # every vcan test lives here
GUEST_TEST = (Path(__file__).with_name("test_vcan_guest.py"), "test_kernel_vcan_tests_pass_in_a_guest")
IN_GUEST = "runs in the kernel-vcan guest (tests/test_vcan_guest.py)"
NOT_IN_SESSION = f"{IN_GUEST}, which this session did not collect"
REQUIRE_ENV = "FORMATION_SIL_REQUIRE_VCAN"


def require_vcan() -> bool:
    """Whether a vcan test that cannot run is a failure (``FORMATION_SIL_REQUIRE_VCAN=1``)."""
    return os.environ.get(REQUIRE_ENV) == "1"


@functools.cache
def host_has_vcan() -> bool:
    """This kernel has ``vcan0..vcan4``."""
    return all(vcan_available(f"vcan{k}") for k in range(INTERFACES))


@functools.cache
def not_here_reason() -> str | None:
    """Why the vcan tests do not run in this process (None where they do)."""
    if host_has_vcan():
        return None
    return guest_unavailable_reason() or IN_GUEST


def skip_or_fail(reason: str) -> None:
    """Skip with ``reason``; a failure instead under ``FORMATION_SIL_REQUIRE_VCAN=1``."""
    if require_vcan():
        pytest.fail(f"{REQUIRE_ENV}=1, and this kernel-vcan test did not run: {reason}", pytrace=False)
    pytest.skip(reason)
