"""``truth.csv``, the plant's ground truth (rig.md's run-directory contract): written by the
plant process and the in-process run, read back by every tool that re-evaluates a run.

Exceptions: ``RunDirectoryError`` (a ``ValueError``) for a ``truth.csv`` that cannot be
read back; its message is one line naming the file and, where known, the line and what is
wrong.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from plant.simulator import truth_columns


class RunDirectoryError(ValueError):
    """A run directory, or one of its files, that cannot be read back (the message names the file)."""


def write_truth_csv(path: Path, columns: list[str], truth: np.ndarray) -> None:
    """``truth.csv``: a header, then one row per plant tick, full double precision.

    Written to a temporary file first and renamed: a process stopped while
    writing leaves no ``truth.csv`` or a whole one, never a truncated one.
    """
    header = ",".join(columns)
    partial = path.with_name(f".{path.name}.partial")
    np.savetxt(partial, truth, delimiter=",", header=header, comments="", fmt="%.17g")
    os.replace(partial, path)


def subset_truth_columns(robots: Sequence[int]) -> list[str]:
    """The header of a truth of some robots only (a host's plant of a fleet spread over hosts): ``t``,
    then each robot's nine columns of ``truth_columns``, in the order given.

    >>> subset_truth_columns([3])[:3]
    ['t', 'x3', 'y3']
    """
    whole = truth_columns(max(robots) + 1) if robots else ["t"]
    return ["t", *(name for k in robots for name in whole[1 + 9 * k:10 + 9 * k])]


def read_truth_csv(path: Path, robots: Sequence[int] | None = None) -> tuple[list[str], np.ndarray]:
    """Read ``truth.csv`` back: its columns and the (ticks, columns) table.

    ``robots``: the file holds these robots' columns only (``subset_truth_columns``), as a host's
    plant writes it; by default robots ``0 .. n-1``.

    A header-only file gives a (0, columns) table (a rig run stopped before
    its first tick); whether that is enough is the caller's decision.

    Raises
    ------
    RunDirectoryError
        If the file is missing, unreadable or empty, its header is not
        ``t`` then 9 columns per robot, a row has the wrong number of
        fields, a field is not a number, the last line is cut short (no
        end of line: a truncated file) or the time does not increase.
    """
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise RunDirectoryError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise RunDirectoryError(f"{path}: cannot be read: {exc}") from None
    if not text:
        raise RunDirectoryError(f"{path}: empty (not even a header)")
    if not text.endswith("\n"):
        last = text.count("\n") + 1
        raise RunDirectoryError(f"{path} line {last}: cut short (no end of line); the file is truncated")
    lines = text[:-1].split("\n")
    columns = lines[0].split(",")
    if robots is not None:
        if columns != subset_truth_columns(robots):
            raise RunDirectoryError(f"{path} line 1: not the truth.csv header of robots {list(robots)} (t, then "
                                    f"x, y, theta, w_r, w_l, i_r, i_l, u_r, u_l of each); got {lines[0][:60]!r}")
    elif (len(columns) - 1) // 9 < 1 or columns != truth_columns((len(columns) - 1) // 9):
        raise RunDirectoryError(f"{path} line 1: not a truth.csv header (t, then x0, y0, theta0, w0_r, w0_l, "
                                f"i0_r, i0_l, u0_r, u0_l per robot); got {lines[0][:60]!r}")
    for number, line in enumerate(lines[1:], 2):
        fields = line.count(",") + 1
        if fields != len(columns):
            what = "an empty line" if not line else f"{fields} fields"
            raise RunDirectoryError(f"{path} line {number}: {what}, expected {len(columns)} (the header's)")
    if len(lines) == 1:
        return columns, np.empty((0, len(columns)))
    try:
        truth = np.loadtxt(lines[1:], delimiter=",", ndmin=2)
    except ValueError:
        raise RunDirectoryError(_first_non_number(path, lines)) from None
    back = np.flatnonzero(~(np.diff(truth[:, 0]) > 0))
    if back.size:
        row = int(back[0]) + 1
        raise RunDirectoryError(f"{path} line {row + 2}: t = {float(truth[row, 0])!r} s does not follow "
                                f"t = {float(truth[row - 1, 0])!r} s")
    return columns, truth


def _first_non_number(path: Path, lines: list[str]) -> str:
    for number, line in enumerate(lines[1:], 2):
        for k, field in enumerate(line.split(",")):
            try:
                float(field)
            except ValueError:
                return f"{path} line {number}: {field[:30]!r} is not a number (column {k + 1})"
    return f"{path}: not a table of numbers"
