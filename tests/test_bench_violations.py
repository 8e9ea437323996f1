"""``mjcbf bench violations``: episodes, the simulation loop, the metrics, the outputs, backends."""

from __future__ import annotations

import copy
import json
import math
from pathlib import Path

import mujoco
import numpy as np
import pytest

from mjcbf.bench import report
from mjcbf.bench.episodes import (
    NOMINAL_TORQUE,
    POLICIES,
    REFERENCE_KINDS,
    START_MARGIN,
    Episode,
    make_policy,
    sample_episode,
    sample_episodes,
)
from mjcbf.bench.violations import (
    Configuration,
    aggregate,
    configurations,
    simulate,
    sweep,
    violation_intervals,
    wilson_interval,
)
from mjcbf.cli import main
from mjcbf.envs.two_link_arm import TwoLinkArmEnv
from mjcbf.safety.controllers import PDController
from mjcbf.safety.filter import CBFFilter
from mjcbf.safety.monitor import SafetyMonitor
from mjcbf.safety.wrapper import SafeActionWrapper


def _env(episode: Episode, config: Configuration) -> TwoLinkArmEnv:
    env = TwoLinkArmEnv(
        gravity=episode.gravity, gear=config.torque_limit, frame_skip=config.period_ms
    )
    env.reset(seed=0)
    env.set_state(np.array(episode.q0), np.array(episode.qd0))
    return env


# --- episodes -------------------------------------------------------------------------------


def test_episodes_depend_on_seed_and_index_only() -> None:
    five = sample_episodes(7, 5, 10.0)
    assert sample_episodes(7, 3, 10.0) == five[:3]  # a shorter sweep is a prefix
    assert sample_episode(7, 4, 10.0) == five[4]
    assert sample_episode(8, 4, 10.0) != five[4]
    assert len({e.q0 for e in five}) == 5


def test_the_first_twelve_episodes_cover_every_policy_reference_and_gravity() -> None:
    combos = {(e.policy, e.reference_kind, e.gravity) for e in sample_episodes(0, 12, 1.0)}
    assert combos == {(p, r, g) for p in POLICIES for r in REFERENCE_KINDS for g in (0.0, 9.81)}


def test_starts_are_inside_the_safe_set_and_references_inside_or_behind() -> None:
    """Checked with MuJoCo and the filter's own rows, not with the sampler's formulas."""
    counts = {"inside": 0, "behind": 0}
    for episode in sample_episodes(3, 40, 1.0):
        env = _env(episode, Configuration("none", True, 1))
        rows = CBFFilter(env.model, episode.spheres()).rows(env.data)
        assert all(row.V >= START_MARGIN - 1e-12 and row.h >= -1e-12 for row in rows)
        assert 1 <= len(episode.obstacles) <= 3
        start_tip = env.data.site_xpos[env.model.site("end_effector").id, :2].copy()
        env.set_state(np.array(episode.reference), np.zeros(2))
        ref_tip = env.data.site_xpos[env.model.site("end_effector").id, :2]
        (cx, cy), radius = episode.obstacles[0]
        centre = np.array([cx, cy])
        if episode.reference_kind == "inside":
            assert np.linalg.norm(ref_tip - centre) < radius
        elif np.linalg.norm(ref_tip) < 1.99:  # not clamped to the edge of the workspace
            # beyond the centre, on the far side from the start's tip
            assert (ref_tip - centre) @ (centre - start_tip) > 0.0
            assert np.linalg.norm(ref_tip - centre) > radius
        counts[episode.reference_kind] += 1
    assert min(counts.values()) >= 10


def test_pd_policy_is_eq5_and_adversary_pushes_the_tip_at_the_obstacle() -> None:
    pd = sample_episode(0, 0, 1.0)
    assert pd.policy == "pd" and 0.1 <= pd.kp <= 4.0 and pd.kd == pytest.approx(pd.kp / 2)
    env = _env(pd, Configuration("none", True, 1))
    oracle = PDController(env.model, pd.reference, kp=pd.kp, kd=pd.kd)
    expected = np.clip(oracle.torque(env.data), -NOMINAL_TORQUE, NOMINAL_TORQUE)
    np.testing.assert_allclose(make_policy(pd, env.model)(0.0, env.data), expected, rtol=1e-12)

    adversary = sample_episode(0, 2, 1.0)
    assert adversary.policy == "adversarial"
    env = _env(adversary, Configuration("none", True, 1))
    env.set_state(np.array(adversary.q0), np.zeros(2))  # from rest, p̈ = J M⁻¹ τ
    tau = make_policy(adversary, env.model)(0.0, env.data)
    assert np.max(np.abs(tau)) == pytest.approx(NOMINAL_TORQUE)  # full torque
    m, d = env.model, env.data
    d.ctrl[:] = tau / NOMINAL_TORQUE
    mujoco.mj_forward(m, d)
    jac = np.zeros((3, 2))
    mujoco.mj_jacSite(m, d, jac, None, m.site("end_effector").id)
    accel = jac[:2] @ d.qacc
    p = d.site_xpos[m.site("end_effector").id, :2]
    distances = [np.linalg.norm(p - np.array(c)) - r for c, r in adversary.obstacles]
    target = np.array(adversary.obstacles[int(np.argmin(distances))][0])
    assert accel @ (target - p) > 0.1 * np.linalg.norm(accel) * np.linalg.norm(target - p)


# --- the simulation loop ------------------------------------------------------------------------


def test_V_is_the_monitor_after_every_physics_step() -> None:
    episode = sample_episode(0, 2, 0.3)
    config = Configuration("none", True, 5)
    trace = simulate(episode, config)
    env = _env(episode, config)
    m, d = env.model, env.data
    monitor, policy = SafetyMonitor(m, episode.spheres(), "end_effector"), make_policy(episode, m)
    expected = []
    for k in range(60):
        mujoco.mj_forward(m, d)
        d.ctrl[:] = policy(k * 5e-3, d) / config.torque_limit
        for _ in range(5):
            mujoco.mj_step(m, d)
            expected.append(monitor.distance(d))
    np.testing.assert_allclose(trace.V, expected, rtol=0.0, atol=1e-12)
    assert trace.V.shape == (300,) and trace.u.shape == (60, 2)


@pytest.mark.parametrize(
    ("filter_", "index", "period"), [("none", 20, 20), ("continuous", 2, 5), ("sampled", 2, 5)]
)
def test_loop_is_the_physics_of_wrapper_step(filter_: str, index: int, period: int) -> None:
    """Replaying the nominal actions through ``SafeActionWrapper.step`` (or the bare env) gives
    the same state after every control period, and info["cost"] flags the same periods."""
    episode = sample_episode(0, index, 0.4)
    config = Configuration(filter_, False, period)
    trace = simulate(episode, config)
    env = _env(episode, config)
    step = env.step
    if filter_ == "none":  # the bare env's cost is about its own (single) obstacle
        assert len(episode.obstacles) == 1
        env.obstacle_center = np.array(episode.obstacles[0][0])
        env.obstacle_radius = episode.obstacles[0][1]
    else:
        wrapper = SafeActionWrapper(env, episode.spheres(), discretization=filter_)
        wrapper.reset(seed=0)
        env.set_state(np.array(episode.q0), np.array(episode.qd0))
        step = wrapper.step  # type: ignore[assignment]
    costs = []
    for k in range(trace.u.shape[0]):
        *_, info = step(trace.u_nominal[k])
        np.testing.assert_array_equal(env.data.qpos, trace.qpos[k])
        costs.append(info["cost"])
    n = period
    flagged = [float(np.any(trace.V[n * k : n * (k + 1)] < 0.0)) for k in range(len(costs))]
    assert costs == flagged
    if filter_ == "none":
        assert sum(costs) > 0  # the comparison saw violations


# --- metrics -------------------------------------------------------------------------------


def test_violation_intervals_count_maximal_runs() -> None:
    assert violation_intervals(np.array([1.0, -1.0, -2.0, 0.5, -0.1, 0.0])) == (2, 1)
    assert violation_intervals(np.array([-1.0, 1.0])) == (1, 0)
    assert violation_intervals(np.array([0.0, 1.0])) == (0, -1)  # V = 0 is on the boundary


def _run(config: str, episode: int, **values: object) -> dict[str, object]:
    base: dict[str, object] = {
        "config": config,
        "episode": episode,
        "physics_steps": 1000,
        "control_steps": 1000,
        "violation_steps": 0,
        "violation_intervals": 0,
        "time_to_first_violation_s": None,
        "min_V_m": 0.1,
        "active_steps": 0,
        "correction_sum_Nm": 0.0,
        "correction_max_Nm": 0.0,
        "infeasible_steps": 0,
        "solver_failures": 0,
        "saturated_steps": 0,
        "negative_h_steps": 0,
        "cpu_s": 1.0,
        "filter_time_hist": np.zeros(800, dtype=np.int64),
    }
    return base | values


def test_aggregate_pools_runs() -> None:
    config = Configuration("continuous", True, 1)
    hist = np.zeros(800, dtype=np.int64)
    hist[300] = 10  # bin [10^2, 10^2.01) µs
    runs = [
        _run(config.key, 0, filter_time_hist=hist, active_steps=4, correction_sum_Nm=8.0),
        _run(
            config.key,
            1,
            violation_steps=30,
            violation_intervals=2,
            time_to_first_violation_s=0.25,
            min_V_m=-0.004,
            active_steps=6,
            correction_sum_Nm=22.0,
            correction_max_Nm=7.0,
            infeasible_steps=5,
            negative_h_steps=3,
        ),
    ]
    row = aggregate(config, runs)
    assert row["violation_rate"] == 0.5 and row["violating_episodes"] == 1
    assert row["violating_step_fraction"] == pytest.approx(30 / 2000)
    assert row["max_penetration_m"] == pytest.approx(0.004)
    assert row["mean_violation_duration_s"] == pytest.approx(0.015)  # 30 ms over 2 intervals
    assert row["mean_time_to_first_violation_s"] == pytest.approx(0.25)
    assert row["intervention_rate"] == pytest.approx(10 / 2000)
    assert row["mean_correction_Nm"] == pytest.approx(3.0)  # 30 N m over 10 active steps
    assert row["max_correction_Nm"] == 7.0 and row["infeasible_steps"] == 5
    assert row["infeasible_episodes"] == 1 and row["left_safe_set_episodes"] == 1
    assert row["filter_time_p50_us"] == pytest.approx(100.0, rel=0.012)
    lo, hi = row["violation_rate_ci95"]
    assert lo < 0.5 < hi


def test_wilson_interval_of_zero_violations() -> None:
    lo, hi = wilson_interval(0, 12)
    assert lo == 0.0 and hi == pytest.approx(1.96**2 / (12 + 1.96**2))


def test_no_filter_rows_have_no_filter_metrics() -> None:
    config = Configuration("none", True, 10)
    row = aggregate(config, [_run(config.key, 0)])
    assert row["intervention_rate"] is None and row["filter_time_p50_us"] is None
    assert row["key"] == "none/10ms" and row["family"] == "no filter"


def test_configurations_grid() -> None:
    grid = configurations([20, 1, 5, 10])
    assert len(grid) == 20 and len({c.key for c in grid}) == 20
    assert [c.period_ms for c in grid[:4]] == [1, 5, 10, 20]
    limits = {c.family: c.torque_limit for c in grid}
    assert limits["paper CBF (continuous), torque-limited"] == NOMINAL_TORQUE
    assert limits["sampled-data CBF, unlimited"] == 20 * NOMINAL_TORQUE
    assert configurations([1], ["sampled"]) == [
        Configuration("sampled", False, 1),
        Configuration("sampled", True, 1),
    ]


# --- outputs, CLI and backends ---------------------------------------------------------------


@pytest.fixture(scope="module")
def quick(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("violations")
    assert main(["bench", "violations", "--quick", "--quiet", "--out", str(out)]) == 0
    return out


def test_quick_run_writes_valid_results_in_which_no_filter_violates(quick: Path) -> None:
    results = json.loads((quick / "results.json").read_text())
    report.validate(results)
    s = results["settings"]
    assert (s["size"], s["episodes"], s["duration_s"], s["runs"]) == ("quick", 3, 2.0, 60)
    rows = {r["key"]: r for r in results["configurations"]}
    assert rows["none/1ms"]["violation_rate"] > 0.0
    assert rows["none/1ms"]["max_penetration_m"] > 0.01
    assert all(r["solver_failures"] == 0 for r in rows.values() if r["filter"] != "none")
    assert rows["sampled/unlimited/1ms"]["filter_time_p50_us"] > 0.0
    for name in ("results.md", "machine.json", "violations_vs_period.png", "min_V_histogram.png"):
        assert (quick / name).stat().st_size > 0
    table = (quick / "results.md").read_text()
    assert "| no filter | 1 | 3 |" in table and "sampled-data CBF, torque-limited" in table
    assert "- sampled-data CBF, unlimited: " in table  # the breakdown of the violating runs
    assert (
        json.loads((quick / "machine.json").read_text())["versions"]["mujoco"] == mujoco.__version__
    )


@pytest.mark.parametrize(
    ("path", "value", "message"),
    [
        (("configurations", 0, "violation_rate"), 1.5, "violation_rate in [0, 1]"),
        (("configurations", 3, "max_penetration_m"), 0.0, "violating episodes iff penetration"),
        (("configurations", 5, "intervention_rate"), None, "filter metrics exactly for filtered"),
        (("settings", "runs"), "60", "settings.runs must be int"),
    ],
)
def test_validate_names_what_is_wrong(
    quick: Path, path: tuple[object, ...], value: object, message: str
) -> None:
    results = json.loads((quick / "results.json").read_text())
    broken = copy.deepcopy(results)
    target = broken
    for key in path[:-1]:
        target = target[key]
    target[path[-1]] = value
    if path == ("configurations", 3, "max_penetration_m"):
        broken["configurations"][3]["violating_episodes"] = 1
        broken["configurations"][3]["violation_rate"] = 1 / 3
    with pytest.raises(report.ResultsSchemaError, match=message.replace("[", r"\[")):
        report.validate(broken)


def test_quick_fails_when_no_filter_does_not_violate(tmp_path: Path) -> None:
    argv = ["bench", "violations", "--quick", "--quiet", "--no-plots", "--filters", "none"]
    argv += ["--episodes", "1", "--duration", "0.1", "--out", str(tmp_path)]
    assert main(argv) == 1  # episode 0 (PD) stays out for 0.1 s


def _deterministic(records: list[dict[str, object]]) -> list[dict[str, object]]:
    return [{k: v for k, v in r.items() if k != "cpu_s"} for r in records]


def test_results_do_not_depend_on_workers_or_backend() -> None:
    episodes = sample_episodes(0, 3, 0.3)
    configs = configurations([1, 20])
    rows_1, runs_1 = sweep(episodes, configs, "local", workers=1)
    _, runs_2 = sweep(episodes, configs, "local", workers=2)
    assert _deterministic(runs_1) == _deterministic(runs_2)
    assert len(runs_1) == 3 * 10 and [r["episode"] for r in runs_1[:3]] == [0, 1, 2]
    assert math.isclose(rows_1[0]["min_V_m"], min(r["min_V_m"] for r in runs_1[:3]))
    pytest.importorskip("ray", reason="the Ray backend needs the extra 'ray'")
    _, runs_ray = sweep(episodes, configs, "ray", workers=2)
    assert _deterministic(runs_ray) == _deterministic(runs_1)
