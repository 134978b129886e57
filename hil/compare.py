"""Controller comparison and Monte Carlo over seeds (in-process runs, in parallel).

What crosses into a worker process is a scenario's resolved TOML text (``Scenario.to_toml``),
never a pickled ``Scenario``: the scenario holds classes of the compiled build (mypyc), whose
frozen dataclasses do not survive unpickling, and a text is what every build, compiled or not,
rebuilds exactly (floats are written with ``repr``). ``--jobs 1`` takes the same path, so the
figures do not depend on the number of jobs.
"""

from __future__ import annotations

import multiprocessing
import signal
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from firmware_py.controllers import ControllerKind
from hil.inprocess import run_inprocess
from hil.metrics import SATURATION_GRACE_S, SETTLE_S, evaluate
from runtime.scenario import Scenario, parse_scenario


@dataclass(frozen=True)
class RunFigures:
    """The figures one run contributes to a table."""

    controller: str
    seed: int
    all_pass: bool
    max_distance_error_m: float | None  # None: the run ended before SETTLE_S (not evaluated)
    max_bearing_error_rad: float | None
    connectivity_margin_m: float
    collision_min_m: float | None
    saturated_fraction: float | None  # None: the run ended before SATURATION_GRACE_S
    flips: int | None
    wall_s: float


def run_figures(scenario: Scenario) -> RunFigures:
    """Run one scenario in-process and reduce it to its figures."""
    record = run_inprocess(scenario, progress=False)
    result = evaluate(scenario, record.truth)
    o = result["objectives"]
    return RunFigures(
        controller=scenario.controller.value, seed=scenario.seed, all_pass=bool(result["all_pass"]),
        max_distance_error_m=o["iii_formation"]["max_distance_error_m"],
        max_bearing_error_rad=o["iii_formation"]["max_bearing_error_rad"],
        connectivity_margin_m=o["i_connectivity"]["worst_margin_m"],
        collision_min_m=o["ii_collision"]["min_distance_m"],
        saturated_fraction=o["voltage"]["saturated_fraction"],
        flips=o["voltage"]["limit_to_limit_flips"], wall_s=record.wall_s,
    )


def run_figures_of_toml(text: str) -> RunFigures:
    """A worker's entry: the figures of the scenario whose resolved TOML is ``text``."""
    return run_figures(parse_scenario(text, "<resolved scenario>"))


def _ignore_sigint() -> None:
    """A worker leaves Ctrl-C to the parent, which terminates it (no traceback from each worker)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def run_many(scenarios: list[Scenario], jobs: int, label: str) -> list[RunFigures]:
    """Run scenarios on ``jobs`` worker processes (spawned), showing progress on stderr."""
    results: list[RunFigures] = []
    start = time.monotonic()
    texts = [s.to_toml() for s in scenarios]
    if jobs <= 1:
        for k, text in enumerate(texts, 1):
            results.append(run_figures_of_toml(text))
            _progress(label, k, len(texts), start)
    else:
        # A Pool, not a ProcessPoolExecutor: leaving its block (done, a worker's error, Ctrl-C or
        # SIGTERM) terminates the workers at once, where an executor would first finish every
        # queued run.
        with multiprocessing.get_context("spawn").Pool(jobs, initializer=_ignore_sigint) as pool:
            for k, figures in enumerate(pool.imap_unordered(run_figures_of_toml, texts), 1):
                results.append(figures)
                _progress(label, k, len(texts), start)
    sys.stderr.write("\n")
    return sorted(results, key=lambda r: (r.controller, r.seed))


def _progress(label: str, done: int, total: int, start: float) -> None:
    elapsed = time.monotonic() - start
    eta = elapsed / done * (total - done)
    sys.stderr.write(f"\r{label}: {done}/{total} runs, {elapsed:.0f} s elapsed, ~{eta:.0f} s left ")
    sys.stderr.flush()


def _worst(values: Sequence[float | None], pick: Callable[[list[float]], float] = max, scale: float = 1.0,
           digits: int = 4, unit: str = "", missing: str = "-") -> str:
    """``pick`` (max; min, or sum for a total) of the evaluated values with its ``unit``, or
    ``missing`` when no run reached the window."""
    evaluated = [v for v in values if v is not None]
    return f"{scale * pick(evaluated):.{digits}f}{unit}" if evaluated else missing


def comparison_table(results: list[RunFigures]) -> str:
    """One row per controller: worst figures over its seeds ("-": no run reached the window)."""
    lines = [
        f"| controller | runs | pass | worst e_l after {SETTLE_S:g} s [m] | worst e_phi after {SETTLE_S:g} s [rad] "
        "| worst connectivity margin [m] | closest collision-pair approach [m] "
        f"| most ticks at the voltage limit after {SATURATION_GRACE_S:g} s | limit-to-limit flips |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for kind in ControllerKind:
        rows = [r for r in results if r.controller == kind.value]
        if not rows:
            continue
        lines.append(
            f"| {kind.value} | {len(rows)} | {sum(r.all_pass for r in rows)}/{len(rows)} "
            f"| {_worst([r.max_distance_error_m for r in rows])} "
            f"| {_worst([r.max_bearing_error_rad for r in rows])} "
            f"| {min(r.connectivity_margin_m for r in rows):.3f} "
            f"| {_worst([r.collision_min_m for r in rows], pick=min, digits=3)} "
            f"| {_worst([r.saturated_fraction for r in rows], scale=100.0, digits=2, unit=' %')} "
            f"| {_worst([r.flips for r in rows], pick=sum, digits=0)} |"
        )
    if any(r.max_distance_error_m is None or r.saturated_fraction is None for r in results):
        lines.append(f"\n-: not evaluated, the runs ended before the window (after {SETTLE_S:g} s, "
                     f"after {SATURATION_GRACE_S:g} s); a run with an objective not evaluated does not pass.")
    return "\n".join(lines)


def distribution_text(results: list[RunFigures]) -> str:
    """Pass rate and the distribution of the steady-state errors over seeds."""
    passed = sum(r.all_pass for r in results)
    failed = [r.seed for r in results if not r.all_pass]
    lines = [f"pass rate: {passed}/{len(results)}" + (f" (failed seeds: {failed})" if failed else "")]
    for what, values in (("distance error [m]", [r.max_distance_error_m for r in results]),
                         ("bearing error [rad]", [r.max_bearing_error_rad for r in results])):
        evaluated = np.array([v for v in values if v is not None])
        figures = (", ".join(f"p{q} {np.percentile(evaluated, q):.4f}" for q in (0, 50, 90, 100))
                   if evaluated.size else f"not evaluated (every run ended before {SETTLE_S:g} s)")
        lines.append(f"max {what} after {SETTLE_S:g} s: {figures}")
    lines += [
        f"worst connectivity margin [m]: {min(r.connectivity_margin_m for r in results):.3f}",
        f"max saturated fraction after {SATURATION_GRACE_S:g} s: "
        + _worst([r.saturated_fraction for r in results], scale=100.0, digits=2, unit=" %", missing="not evaluated"),
    ]
    return "\n".join(lines)
