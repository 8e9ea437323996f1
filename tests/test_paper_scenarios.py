"""The paper's scenarios, 60 s, every physics step, V recomputed from q by forward kinematics."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from mjcbf.envs import analytic, get_scenario
from mjcbf.simulate import RunConfig, run_scenario


def _V_from_q(q: np.ndarray, scenario: str) -> np.ndarray:
    sc = get_scenario(scenario)
    tips = np.array([analytic.forward_kinematics(qk, sc.l1, sc.l2) for qk in q])
    return np.linalg.norm(tips - np.array(sc.obstacle_center), axis=1) - sc.obstacle_radius


@pytest.fixture(scope="module", params=["paper", "paper-vertical"])
def runs(request: pytest.FixtureRequest) -> dict[str, Any]:
    name = request.param
    return {
        "name": name,
        "unfiltered": run_scenario(RunConfig(scenario=name, filtered=False), progress=False),
        "filtered": run_scenario(RunConfig(scenario=name, filtered=True), progress=False),
    }


def test_without_the_filter_the_tip_enters_the_obstacle(runs: dict[str, Any]) -> None:
    run = runs["unfiltered"]
    V = _V_from_q(run.trajectory["q"], runs["name"])
    assert V.min() < -0.1 and run.summary["violation_steps"] > 1000
    assert run.summary["violation_steps"] == int(np.count_nonzero(V < 0.0))
    assert np.min(run.trajectory["h"]) < 0.0  # Figs. 7: h̃ goes below zero


def test_with_the_filter_no_physics_step_is_inside(runs: dict[str, Any]) -> None:
    run = runs["filtered"]
    assert run.summary["steps"] == 60_000 and run.summary["duration_s"] == pytest.approx(60.0)
    V = _V_from_q(run.trajectory["q"], runs["name"])  # recomputed from q, not the filter's belief
    assert V.min() >= 0.0
    assert run.summary["violation_steps"] == 0 and run.summary["min_V"] >= 0.0
    assert run.summary["infeasible_steps"] == 0
    assert run.summary["filter_active_steps"] > 1000  # it had to act to get there


def test_with_the_filter_the_tip_is_held_at_the_boundary(runs: dict[str, Any]) -> None:
    run = runs["filtered"]
    # the reference puts the tip at the obstacle's centre: the filter holds it on the boundary
    assert 0.0 <= run.summary["final_V"] < 0.01
    assert np.all(np.isfinite(run.trajectory["u"]))


def test_the_continuous_time_filter_drifts_in_when_vertical() -> None:
    """The paper's condition held only at the 1 ms samples lets the resting arm sink (~0.4 mm)."""
    run = run_scenario(
        RunConfig(scenario="paper-vertical", discretization="continuous", duration=50.0),
        progress=False,
    )
    assert -1e-3 < run.summary["min_V"] < -1e-4
    assert run.summary["violation_steps"] > 0
