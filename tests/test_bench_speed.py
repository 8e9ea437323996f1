"""``mjcbf bench speed --quick``: the output files, their schema, finite positive ratios.

No timing is asserted (a shared 2-core machine makes any threshold flaky); the targets are the
benchmark's business, reported as met / not met in results.json.
"""

from __future__ import annotations

import json
import math
import re
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import mjcbf
from mjcbf.bench import envstep, speed
from mjcbf.bench.options import fresh_folder
from mjcbf.cli import main

CASE_KEYS = {"key", "label", "group", "problem", "median_us", "p99_us", "mean_us", "min_us"}
REQUIRED_CASES = {
    "floor",
    "filter_P1",
    "filter_P2",
    "filter_P8",
    "filter_P2_sampled",
    "env_step_raw",
    "env_step_wrapped",
    "env_step_wrapped_shield",
    "env_step_wrapped_continuous",
    "env_step_raw_random",
    "env_step_wrapped_shield_random",
    "env_step_arm7_raw",
    "env_step_arm7_wrapped",
    "mj_step_arm7",
}
RAW_CASES = {"env_step_raw", "env_step_raw_random", "env_step_arm7_raw"}


def _positive(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) and x > 0


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Any], int]:
    out = tmp_path_factory.mktemp("speed")
    rc = main(["bench", "speed", "--quick", "--out", str(out)])
    results = json.loads((out / "results.json").read_text(encoding="utf-8"))
    return out, results, rc


def test_quick_run_writes_json_table_and_plot(quick_run: tuple[Path, dict[str, Any], int]) -> None:
    out, results, rc = quick_run
    assert rc == 0
    assert results["schema"] == speed.SCHEMA
    assert results["settings"]["quick"] is True
    table = (out / "results.md").read_text(encoding="utf-8")
    assert "| case | median [µs] | p99 [µs] | calls | ratio |" in table
    assert (out / "medians.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_machine_info_is_recorded(quick_run: tuple[Path, dict[str, Any], int]) -> None:
    machine = quick_run[1]["machine"]
    assert machine["cpu"] and machine["cpu_count"] >= machine["cpus_available"] >= 1
    for name in ("mujoco", "numpy", "gymnasium", "osqp", "qpsolvers"):
        assert machine["versions"][name]
    assert machine["python"] and machine["date_utc"]
    assert len(machine["load_average_at_start"]) == len(machine["load_average_at_end"]) == 3


def test_every_case_has_positive_finite_times(quick_run: tuple[Path, dict[str, Any], int]) -> None:
    cases = quick_run[1]["cases"]
    assert REQUIRED_CASES <= {c["key"] for c in cases}
    for case in cases:
        assert CASE_KEYS <= case.keys(), case["key"]
        assert case["group"] in ("mujoco", "ours", "peer", "env")
        assert case["calls"] >= 1
        for stat in ("median_us", "p99_us", "mean_us", "min_us"):
            assert _positive(case[stat]), (case["key"], stat, case[stat])
        assert case["min_us"] <= case["median_us"] <= case["p99_us"]
    assert len({c["key"] for c in cases}) == len(cases)


def test_every_ratio_is_finite_and_positive(quick_run: tuple[Path, dict[str, Any], int]) -> None:
    results = quick_run[1]
    keys = {c["key"] for c in results["cases"]}
    medians = {c["key"]: c["median_us"] for c in results["cases"]}
    assert results["ratios"]
    for r in results["ratios"]:
        assert _positive(r["value"]), r
        assert r["numerator"] in keys and r["denominator"] in keys
        assert r["value"] == pytest.approx(medians[r["numerator"]] / medians[r["denominator"]])
    # every non-floor case has its ratio (to the floor, to our filter, or to the raw step)
    with_ratio = {r["numerator"] for r in results["ratios"]}
    # mj_step_arm7 times another model than the floor's: no ratio
    assert keys - {"floor", "mj_step_arm7"} - RAW_CASES <= with_ratio
    assert "mj_step_arm7" not in with_ratio
    raw_of = {
        r["numerator"]: r["denominator"] for r in results["ratios"] if r["kind"] == "vs_raw_step"
    }
    assert raw_of["env_step_arm7_wrapped"] == "env_step_arm7_raw"  # each task over its own
    assert raw_of["env_step_wrapped_shield_random"] == "env_step_raw_random"


def test_targets_are_evaluated_or_say_why_not(quick_run: tuple[Path, dict[str, Any], int]) -> None:
    targets = quick_run[1]["targets"]
    assert {t["key"] for t in targets} == {t.key for t in speed.TARGETS}
    official = {t["key"] for t in targets if t["official"]}
    assert {"one_sphere_vs_floor", "eight_spheres_vs_floor", "wrapped_vs_raw_step"} <= official
    for t in targets:
        if t["value"] is None:
            assert t["met"] is None and t["reason"], t
        else:
            assert _positive(t["value"]), t
            assert isinstance(t["met"], bool)
            expected = (
                t["value"] <= t["threshold"] if t["op"] == "<=" else t["value"] >= t["threshold"]
            )
            assert t["met"] == expected
    floor_targets = [t for t in targets if t["denominator"] in ("floor", "env_step_raw")]
    assert all(t["value"] is not None for t in floor_targets)


def test_peers_agree_or_are_skipped_with_a_reason(
    quick_run: tuple[Path, dict[str, Any], int],
) -> None:
    results = quick_run[1]
    measured = {c["key"] for c in results["cases"] if c["group"] == "peer"}
    checked = {a["key"] for a in results["agreement"]}
    assert measured == checked
    for a in results["agreement"]:
        assert a["states"] >= 1
        assert math.isfinite(a["max_abs_diff"]) and a["max_abs_diff"] >= 0.0
        assert a["agrees"] == (a["max_abs_diff"] <= speed.AGREEMENT_TOL)
    for s in results["skipped"]:
        assert s["reason"], s
    # the exact QP solvers must reproduce our answer where they ran
    for a in results["agreement"]:
        if a["key"].startswith(("qpsolvers_daqp", "qpsolvers_quadprog", "cvxpy_clarabel")):
            assert a["agrees"], a


def test_benchmark_state_is_active(quick_run: tuple[Path, dict[str, Any], int]) -> None:
    problems = quick_run[1]["problem"]["problems"]
    assert set(problems) == {"P1", "P2", "P8"}
    for p in problems.values():
        assert p["rows_violated_by_nominal"] >= 1
        assert p["rows_active_at_answer"] >= 1
    assert problems["P8"]["rows_active_at_answer"] >= 2


RESULTS = Path(__file__).resolve().parent.parent / "benchmarks" / "results"


def _snapshot(folder: Path) -> dict[str, tuple[int, int]]:
    """(size, mtime [ns]) of every file under ``folder``, by relative path."""
    return {
        str(p.relative_to(folder)): (p.stat().st_size, p.stat().st_mtime_ns)
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


def test_without_out_a_fresh_folder_under_the_cwd_never_the_committed_results(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    committed = _snapshot(RESULTS)
    monkeypatch.chdir(tmp_path)
    assert main(["bench", "speed", "--quick", "--no-peers", "--no-plot"]) == 0
    assert [p.name for p in tmp_path.iterdir()] == ["out"]  # no benchmarks/results here either
    (written,) = (tmp_path / "out" / "bench").iterdir()
    assert re.fullmatch(r"speed-\d{8}-\d{6}", written.name)
    assert {p.name for p in written.iterdir()} == {"results.json", "results.md"}
    assert _snapshot(RESULTS) == committed
    again = fresh_folder("speed")  # the next run's folder, though in the same second
    assert again.name != written.name and not again.exists()


def test_the_default_filter_keeps_random_actions_out(
    quick_run: tuple[Path, dict[str, Any], int],
) -> None:
    """The random-action cases (an untrained RL policy) step the env for real: the default
    wrapper's steps, warm-up included, have cost 0 (no physics step inside)."""
    cases = {c["key"]: c for c in quick_run[1]["cases"]}
    shielded = cases["env_step_wrapped_shield_random"]["info"]
    assert shielded["steps_including_warmup"] > 0 and shielded["cost_steps"] == 0
    assert shielded["nominal"].startswith("uniform in [-1, 1]")


def test_the_async_vector_throughput_is_measured(
    quick_run: tuple[Path, dict[str, Any], int],
) -> None:
    vector = quick_run[1]["vector"]
    rates = vector["env_steps_per_s"]
    assert _positive(rates["1"]) and _positive(rates["2"])
    assert vector["ratio_2_over_1"] == pytest.approx(rates["2"] / rates["1"])
    # the rounds alternate between 1 and 2 workers: one ratio per round, and their median
    assert len(vector["ratio_per_round"]) == vector["rounds"] >= 1
    assert all(_positive(r) for r in vector["ratio_per_round"])
    assert vector["ratio_median_of_rounds"] == pytest.approx(np.median(vector["ratio_per_round"]))
    assert vector["met"] == (vector["ratio_2_over_1"] >= 1.7)
    assert "2 workers / 1" in (quick_run[0] / "results.md").read_text(encoding="utf-8")


def test_the_peers_live_outside_the_package(
    quick_run: tuple[Path, dict[str, Any], int], tmp_path: Path
) -> None:
    """The peer comparison is the repository's benchmarks/speed_peers.py: loaded in a checkout
    (the quick run has its cases), and without that file the peers are skipped with the reason."""
    assert speed.PEERS_FILE.is_file() and speed.PEERS_FILE.parent.name == "benchmarks"
    assert any(c["group"] == "peer" for c in quick_run[1]["cases"])
    module, missing = speed.load_peers(tmp_path / "none.py")
    assert module is None and "run mjcbf bench speed from a checkout" in missing
    import mjcbf.bench.speed as product

    assert not hasattr(product, "QpsolversPeer") and not hasattr(product, "build_peers")


def test_a_broken_peer_file_is_a_skip_with_its_reason(tmp_path: Path) -> None:
    broken = tmp_path / "speed_peers.py"
    broken.write_text("raise RuntimeError('no peers today')\n", encoding="utf-8")
    module, missing = speed.load_peers(broken)
    assert module is None and "RuntimeError: no peers today" in missing
    assert "mjcbf_speed_peers" not in sys.modules  # no half-loaded module left behind


def test_the_wrappers_physics_steps_are_counted_and_priced(
    quick_run: tuple[Path, dict[str, Any], int],
) -> None:
    """Each raw env makes its frame skip of physics steps per env step (1 on the arm, 10 on
    Arm7); the default wrapper adds its own simulations, the continuous one none; the physics
    alone give 1 + n min(mj_step) / mean(raw step), from this run's own numbers."""
    out, results, _ = quick_run
    cases = {c["key"]: c for c in results["cases"]}
    assert cases["env_step_raw"]["info"]["physics_steps_per_env_step"] == 1.0
    assert cases["env_step_arm7_raw"]["info"]["physics_steps_per_env_step"] == 10.0
    physics = {p["case"]: p for p in results["physics"]}
    assert set(physics) == set(envstep.RAW_OF)
    for key, p in physics.items():
        raw, step = cases[p["raw"]], cases[p["mj_step_case"]]
        n = p["filter_physics_steps_per_env_step"]
        assert n == pytest.approx(
            p["physics_steps_per_env_step"] - p["raw_physics_steps_per_env_step"]
        )
        assert p["physics_ratio"] == pytest.approx(1.0 + n * step["min_us"] / raw["mean_us"])
        assert p["ratio"] == pytest.approx(cases[key]["mean_us"] / raw["mean_us"])
    assert physics["env_step_wrapped_continuous"]["filter_physics_steps_per_env_step"] == 0.0
    for key in ("env_step_wrapped_shield", "env_step_arm7_wrapped"):
        assert physics[key]["filter_physics_steps_per_env_step"] >= 1.0  # the period, at least
    assert physics["env_step_arm7_wrapped"]["mj_step_case"] == "mj_step_arm7"
    assert "## What the wrapper's own simulations cost" in (out / "results.md").read_text(
        encoding="utf-8"
    )


class _Stepper:
    """A stand-in case: each step is ``nstep`` physics steps in one ``mj_step`` call (as
    Gymnasium's ``MujocoEnv`` steps), or raises."""

    def __init__(self, nstep: int, fail: bool = False) -> None:
        import mujoco

        self.model = mujoco.MjModel.from_xml_string(
            "<mujoco><worldbody><body><joint/><geom size='.1'/></body></worldbody></mujoco>"
        )
        self.data = mujoco.MjData(self.model)
        self.nstep, self.fail = nstep, fail
        self.round_starts = [0, 7, 9]  # a warm-up round, then two timed ones
        self.replayed: list[int | None] = []

    def advance(self) -> None:
        import mujoco

        mujoco.mj_step(self.model, self.data, nstep=self.nstep)
        if self.fail:
            raise RuntimeError("a step that fails")

    def start_round(self, k: int | None = None) -> None:
        self.replayed.append(k)
        self.data.time = 0.0


def test_counting_physics_steps_sums_nstep_and_restores_mj_step() -> None:
    import mujoco

    before = mujoco.mj_step
    assert envstep.count_physics_steps(_Stepper(5), 2) == 10
    assert mujoco.mj_step is before
    with pytest.raises(RuntimeError, match="a step that fails"):
        envstep.count_physics_steps(_Stepper(1, fail=True), 3)
    assert mujoco.mj_step is before
    # a replay of the timed rounds (their starts, the last entries): untimed steps not counted
    replay = _Stepper(3)
    assert envstep.count_like_timing(replay, [(2, 4), (1, 6)]) == 3.0
    assert replay.replayed == [7, 9]
    arm7 = envstep.EnvStepCase(None, policy="random", task=mjcbf.ARM7_ENV_ID)
    assert envstep.count_physics_steps(arm7, 3) == 30  # its frame skip, 10
    with pytest.raises(ValueError, match="'pd' is the arm's"):
        envstep.EnvStepCase(None, policy="pd", task=mjcbf.ARM7_ENV_ID)


def test_the_timed_rounds_are_replayed_with_the_same_actions() -> None:
    """The counting pass replays each timed round from its start: the same episodes and the
    same actions (random policy), so its count is of the steps that were timed."""
    case = envstep.EnvStepCase(None, policy="random")
    actions = []
    for k in (None, None):
        case.start_round(k)
        for _ in range(3):
            actions.append(case._action.copy())
            case.advance()
    replayed = []
    for k in list(case.round_starts):
        case.start_round(k)
        for _ in range(3):
            replayed.append(case._action.copy())
            case.advance()
    assert np.array_equal(np.array(actions), np.array(replayed))
    assert case.round_starts[2:] == case.round_starts[:2]  # the replay's starts, recorded too
    assert case.round_starts[1] == case.round_starts[0] + 4  # a reset and 3 steps: 4 actions
