"""Exact CAN frame length (CRC-15 and bit stuffing) and the bus-load meter."""

from __future__ import annotations

import ast
import math
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from protocols.busload import (
    BusLoadMeter,
    can_frame_bits,
    crc15,
    minimum_frame_bits,
    worst_case_frame_bits,
)

# -- an independent, bit-by-bit reading of ISO 11898-1 -----------------------


def _bits(value: int, width: int) -> list[int]:
    return [(value >> i) & 1 for i in range(width - 1, -1, -1)]


def reference_frame_bits(arbitration_id: int, data: bytes, is_extended: bool) -> int:
    """Build the frame bit by bit, CRC it bit by bit, stuff it bit by bit."""
    if is_extended:
        bits = [0] + _bits(arbitration_id >> 18, 11) + [1, 1]  # SOF, IDA, SRR, IDE
        bits += _bits(arbitration_id & 0x3FFFF, 18) + [0, 0, 0]  # IDB, RTR, r1, r0
    else:
        bits = [0] + _bits(arbitration_id, 11) + [0, 0, 0]  # SOF, ID, RTR, IDE, r0
    bits += _bits(len(data), 4)
    for byte in data:
        bits += _bits(byte, 8)
    crc = 0
    for bit in bits:
        feedback = ((crc >> 14) & 1) ^ bit
        crc = (crc << 1) & 0x7FFF
        if feedback:
            crc ^= 0x4599
    bits += _bits(crc, 15)
    on_wire, run, last = 0, 0, None
    for bit in bits:
        on_wire += 1
        run = run + 1 if bit == last else 1
        last = bit
        if run == 5:  # stuff the opposite value; it starts the next run
            on_wire += 1
            last, run = 1 - bit, 1
    return on_wire + 1 + 2 + 7 + 3  # CRC delimiter, ACK slot + delimiter, EOF, IFS


standard_ids = st.integers(0, 0x7FF)
extended_ids = st.integers(0, 0x1FFF_FFFF)
payloads = st.binary(min_size=0, max_size=8) | st.lists(
    st.sampled_from([0x00, 0xFF, 0x0F, 0xF0, 0x1F, 0xE0, 0x83, 0x7C]), max_size=8
).map(bytes)
frames = st.one_of(
    st.tuples(standard_ids, payloads, st.just(False)),
    st.tuples(extended_ids, payloads, st.just(True)),
)

# -- CRC ---------------------------------------------------------------------


def test_crc15_check_value() -> None:
    # CRC-15/CAN in the CRC RevEng catalogue: check value of "123456789".
    assert crc15(int.from_bytes(b"123456789", "big"), 72) == 0x059E


def test_crc15_ignores_leading_zero_bits_and_rejects_overflow() -> None:
    assert crc15(0x123 << 7, 19) == crc15(0x123 << 7, 40)
    assert crc15(0, 0) == 0
    with pytest.raises(ValueError):
        crc15(0x100, 8)


# -- known frames --------------------------------------------------------------


def test_standard_id_zero_eight_zero_bytes_by_hand() -> None:
    # SOF + ID 0x000 + RTR + IDE + r0: 15 zeros -> stuff bits after zeros 5, 10 and 15
    # (the last one a '1' that the DLC's leading '1' continues); DLC 1000, then
    # 3 + 64 = 67 zeros -> 1 + (67 - 5) // 5 = 13 stuff bits; the CRC, 0x145B =
    # 001010001011011, has no run of five. 19 + 64 + 15 + 16 stuff + 13 = 127.
    assert crc15(8 << 64, 83) == 0x145B
    assert can_frame_bits(0x000, bytes(8)) == 127


def test_standard_id_0x123_no_data_by_hand() -> None:
    # 0 00100100011 000 0000: one run of 7 zeros at the end -> 1 stuff bit;
    # CRC 0x6858 = 110100001011000 -> none. 34 + 1 + 13 = 48.
    assert crc15(0x123 << 7, 19) == 0x6858
    assert can_frame_bits(0x123, b"") == 48


@pytest.mark.parametrize(
    ("arbitration_id", "data_hex", "is_extended", "expected"),
    [
        # Values from can-utils' canframelen.c (CFL_EXACT), compiled and run.
        (0x000, "0000000000000000", False, 127),
        (0x7FF, "ffffffffffffffff", False, 126),
        (0x123, "0102030405060708", False, 119),
        (0x555, "5555555555555555", False, 112),
        (0x123, "", False, 48),
        (0x7FF, "", False, 50),
        (0x000, "00", False, 59),
        (0x001, "aa55", False, 66),
        (0x0000_0000, "0000000000000000", True, 150),
        (0x1FFF_FFFF, "ffffffffffffffff", True, 149),
        (0x1234_5678, "0123456789abcdef", True, 135),
        (0x0000_0000, "", True, 74),
        (0x18FE_DF00, "ff00ff00ff00ff00", True, 143),
        (0x18FE_DF00, "010203", True, 98),
    ],
)
def test_against_can_utils_canframelen(
    arbitration_id: int, data_hex: str, is_extended: bool, expected: int
) -> None:
    data = bytes.fromhex(data_hex)
    assert can_frame_bits(arbitration_id, data, is_extended) == expected
    assert reference_frame_bits(arbitration_id, data, is_extended) == expected


def test_bounds_formulas() -> None:
    assert [minimum_frame_bits(n) for n in (0, 8)] == [47, 111]
    assert [minimum_frame_bits(n, True) for n in (0, 8)] == [67, 131]
    assert [worst_case_frame_bits(n) for n in (0, 8)] == [47 + 8, 111 + 24]
    assert [worst_case_frame_bits(n, True) for n in (0, 8)] == [67 + 13, 131 + 29]


# -- properties ----------------------------------------------------------------


@given(frames)
def test_matches_bit_by_bit_reference(frame: tuple[int, bytes, bool]) -> None:
    assert can_frame_bits(*frame) == reference_frame_bits(*frame)


@given(frames)
def test_between_no_stuffing_and_worst_case(frame: tuple[int, bytes, bool]) -> None:
    arbitration_id, data, is_extended = frame
    bits = can_frame_bits(arbitration_id, data, is_extended)
    assert minimum_frame_bits(len(data), is_extended) <= bits
    assert bits <= worst_case_frame_bits(len(data), is_extended)
    # The same bounds written out: 47 + 8n and 8n + 47 + floor((34 + 8n - 1) / 4).
    n, g = len(data), (54 if is_extended else 34)
    assert (g + 13) + 8 * n <= bits <= 8 * n + g + 13 + (g + 8 * n - 1) // 4


@pytest.mark.parametrize(
    ("arbitration_id", "data", "is_extended"),
    [(0x800, b"", False), (-1, b"", False), (0x2000_0000, b"", True), (0x1, bytes(9), False)],
)
def test_rejects_out_of_range(arbitration_id: int, data: bytes, is_extended: bool) -> None:
    with pytest.raises(ValueError):
        can_frame_bits(arbitration_id, data, is_extended)


def test_bound_helpers_reject_bad_dlc() -> None:
    with pytest.raises(ValueError):
        minimum_frame_bits(9)
    with pytest.raises(ValueError):
        worst_case_frame_bits(-1)


# -- the meter -----------------------------------------------------------------


def test_meter_counts_frames_and_bits() -> None:
    meter = BusLoadMeter()
    assert (meter.frames, meter.bits, meter.bitrate) == (0, 0, 1_000_000)
    assert meter.add(0x000, bytes(8)) == 127
    assert meter.add(0x123, b"") == 48
    assert meter.add(0x1234_5678, bytes.fromhex("0123456789abcdef"), True) == 135
    assert (meter.frames, meter.bits) == (3, 127 + 48 + 135)
    assert meter.load_fraction(0.001) == pytest.approx(310 / 1000)
    assert meter.load_fraction(0.0) == 0.0


@given(st.lists(frames, max_size=30), st.floats(1e-6, 1e3))
def test_meter_load_is_bits_over_capacity(frame_list: list, elapsed_s: float) -> None:
    meter = BusLoadMeter(bitrate=500_000)
    for frame in frame_list:
        meter.add(*frame)
    assert meter.frames == len(frame_list)
    assert meter.bits == sum(can_frame_bits(*f) for f in frame_list)
    assert meter.load_fraction(elapsed_s) == pytest.approx(meter.bits / (500_000 * elapsed_s))


def test_meter_rejects_bad_arguments() -> None:
    with pytest.raises(ValueError):
        BusLoadMeter(bitrate=0)
    meter = BusLoadMeter()
    for bad in (-1.0, math.inf, math.nan):
        with pytest.raises(ValueError):
            meter.load_fraction(bad)
    with pytest.raises(ValueError):
        meter.add(0x800, b"")
    assert meter.frames == 0


def test_module_is_pure() -> None:
    # the source, also when the build compiled the module
    tree = ast.parse((Path(__file__).resolve().parents[1] / "protocols" / "busload.py").read_text())
    imported = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            imported |= {alias.name.split(".")[0] for alias in node.names}
        elif isinstance(node, ast.ImportFrom):
            imported.add((node.module or "").split(".")[0])
    assert imported <= {"__future__", "functools"}
