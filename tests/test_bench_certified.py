"""The braking shield on the certified suite's episodes (``mjcbf.bench.certified``): no violation
under torque limits from certified starts, on our arm and on Reacher-v5, and forward invariance
along a closed loop. Kept apart from tests/test_shield.py so that the product's tests import no
benchmark code."""

from __future__ import annotations

import json
from pathlib import Path

import mujoco
import numpy as np
import pytest

from mjcbf import SafeActionWrapper
from mjcbf.bench import certified, files


def start_model_dt(env_name: str) -> float:
    """The physics timestep of a benchmark env [s]: 1 ms for the arm, 10 ms for Reacher-v5."""
    return 0.01 if env_name == "reacher" else 0.001


@pytest.mark.parametrize(
    ("env_name", "period_ms"), [("arm", 20), ("arm", 5), ("reacher", 20)], ids=str
)
def test_adversarial_episodes_from_certified_starts_never_enter(
    env_name: str, period_ms: int
) -> None:
    """Full episodes (1 s, random and adversarial at full ctrl) from certified starts: V ≥ 0 at
    every physics step (recomputed from qpos), no infeasible step."""
    case = certified.Case(env_name, period_ms)
    for index in range(4):  # 2 random, 2 adversarial
        start = certified.draw_start(case, seed=7, index=index, duration=1.0)
        run = certified.run_episode(start, "sampled+limits", duration=1.0)
        assert run["physics_steps"] == round(1.0 / float(start_model_dt(env_name)))
        assert run["violation_steps"] == 0, run
        assert run["min_V_m"] >= 0.0
        assert run["infeasible_steps"] == 0, run


def test_without_the_shield_the_same_episode_enters() -> None:
    """The episode the quick benchmark found: the sampled-data filter without the shield enters
    (the QP runs out of torque), with the shield it stays out."""
    case = certified.Case("arm", 20)
    found = None
    for index in range(12):
        start = certified.draw_start(case, seed=0, index=index, duration=1.0)
        if certified.run_episode(start, "sampled", duration=1.0)["violation_steps"] > 0:
            found = start
            break
    assert found is not None, "no episode where the unshielded filter violates"
    shielded = certified.run_episode(found, "sampled+limits", duration=1.0)
    assert shielded["violation_steps"] == 0 and shielded["infeasible_steps"] == 0


def test_certified_states_stay_certified_along_the_closed_loop() -> None:
    """Forward invariance, sampled: after every shielded env step the state is certified again
    (an adversarial episode of the benchmark in which the shield acts)."""
    start = certified.draw_start(certified.Case("arm", 20), seed=0, index=1, duration=1.0)
    assert start.policy == "adversarial"
    env = certified.make_env(start.case, start.gravity)
    wrapper = SafeActionWrapper(env, start.spheres(), shield="on")
    wrapper.reset(seed=1)
    env.set_state(np.array(start.qpos), np.array(start.qvel))
    assert wrapper.certify().certified
    policy = certified.nominal_policy(start, env, "end_effector")
    acted = 0
    for k in range(50):
        mujoco.mj_forward(env.model, env.data)
        _, _, _, _, info = wrapper.step(policy(0.02 * k, env.data))
        assert info["cbf"]["feasible"] and info["cost"] == 0.0
        acted += info["shield"]["weight"] > 0.0
        assert info["shield"]["certified"] == info["cbf"]["feasible"]
        assert wrapper.certify().certified
    assert acted > 0  # the shield did act on this run


def test_certified_suite_writes_rows_with_the_documented_keys(tmp_path: Path) -> None:

    from mjcbf.cli import main

    out = tmp_path / "certified"
    argv = ["bench", "violations", "--suite", "certified", "--quick", "--quiet", "--no-plots"]
    assert main([*argv, "--envs", "reacher", "arm", "--periods", "20", "--out", str(out)]) == 0
    results = json.loads((out / "results.json").read_text())
    assert results["schema"] == certified.SCHEMA
    rows = {(r["case"], r["filter"]): r for r in results["rows"]}
    assert set(rows) == {(c, f) for c in ("arm/20ms", "reacher/20ms") for f in certified.FILTERS}
    for case in ("arm/20ms", "reacher/20ms"):
        shielded = rows[(case, "sampled+limits")]
        assert shielded["episodes"] == 4 and shielded["violation_steps"] == 0
        assert shielded["infeasible_steps"] == 0 and 0.0 < shielded["start_acceptance"] <= 1.0
        assert shielded["filter_over_env_step"] > 0.0
        assert rows[(case, "none")]["intervention_rate"] is None
    assert "sampled-data + limits" in (out / "results.md").read_text()
    per_run = files.read_runs(out)  # every run and start, compressed beside the rows
    assert "runs" not in results and len(per_run["runs"]) == 2 * 4 * len(certified.FILTERS)
    assert set(per_run["starts"]) == {"arm/20ms", "reacher/20ms"}
    assert results["machine"]["versions"]["mujoco"] and results["machine"]["load_average_at_end"]


def test_results_files_round_trip_and_are_reproducible(tmp_path: Path) -> None:
    runs = [{"seed": i, "min_V": 0.1 * i, "policy": "random"} for i in range(50)]
    first = files.write_results(tmp_path / "a", {"schema": "x"}, runs)
    second = files.write_results(tmp_path / "b", {"schema": "x"}, runs)
    assert [p.name for p in first] == [files.RESULTS, files.RUNS]
    assert files.read_runs(tmp_path / "a") == runs
    assert first[1].read_bytes() == second[1].read_bytes()  # no timestamp in the gzip header
    assert json.loads(first[0].read_text()) == {"schema": "x"}


def test_the_docs_certified_table_is_the_committed_results_and_backs_the_readme() -> None:
    """The summary table of the certified suite lives on the docs' benchmarks page, rendered at
    build time from the committed results.json rows (1 ms first) by docs/hooks.py, so it cannot
    drift from them; and the committed rows bear out the README's headline (no violating episode
    of the default filter in any case)."""
    import importlib.util

    root = Path(__file__).resolve().parents[1]
    results = root / "benchmarks" / "results"
    rows = []
    for folder in ("certified-1ms", "certified"):
        rows += json.loads((results / folder / "results.json").read_text(encoding="utf-8"))["rows"]
    assert len(rows) == 20
    page = (root / "docs" / "benchmarks.md").read_text(encoding="utf-8")
    assert "<!-- results: certified-summary -->" in page
    spec = importlib.util.spec_from_file_location("docs_hooks", root / "docs" / "hooks.py")
    assert spec is not None and spec.loader is not None
    hooks = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(hooks)
    table = certified.readme_table(rows)
    assert hooks.certified_table() == table
    assert table in hooks.expand_results(page, "benchmarks.md", root / "docs")
    assert len(table.strip().split("\n")) == 2 + len(rows)  # header, rule, one line per row
    shielded = [r for r in rows if r["filter"] == "sampled+limits"]
    assert len(shielded) == 5  # arm at 1, 5, 10, 20 ms and Reacher-v5
    assert all(r["violating_episodes"] == 0 and r["episodes"] == 1000 for r in shielded)
    readme = " ".join((root / "README.md").read_text(encoding="utf-8").split())
    assert "**0 violating episodes of 1000** in every case of the certified suite" in readme
