"""compare/montecarlo: what crosses into a worker is the scenario's TOML, and the figures do not
depend on the number of jobs or on the build (a pickled compiled dataclass broke the workers)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

from firmware_py.controllers import ControllerKind
from hil.compare import run_many
from runtime.scenario import load_scenario, parse_scenario


def test_a_non_default_resolved_scenario_round_trips_through_its_toml() -> None:
    chain8 = load_scenario(Path(__file__).parents[1] / "runtime" / "scenarios" / "chain8.toml")
    s = chain8.with_overrides(seed=4_000_000_000, controller="desai_lpsi", duration_s=1.25)
    assert parse_scenario(s.to_toml()) == s


def test_two_jobs_give_the_figures_of_one_job() -> None:
    base = load_scenario().with_overrides(duration_s=2.5)
    scenarios = [base.with_overrides(seed=seed, controller=kind)
                 for kind in (ControllerKind.FUZZY_DSC, ControllerKind.DESAI_LPSI) for seed in (7, 8)]
    one, two = run_many(scenarios, 1, "one job"), run_many(scenarios, 2, "two jobs")
    without_wall = [[dataclasses.replace(r, wall_s=0.0) for r in rs] for rs in (one, two)]
    assert without_wall[0] == without_wall[1]
    assert [(r.controller, r.seed) for r in one] == [("desai_lpsi", 7), ("desai_lpsi", 8),
                                                    ("fuzzy_dsc", 7), ("fuzzy_dsc", 8)]
    assert all(r.saturated_fraction is not None for r in one)  # 2.5 s: the voltage window was evaluated
