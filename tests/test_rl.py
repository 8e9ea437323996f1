"""``mjcbf bench rl``: a short PPO run, the bookkeeping, the ground truth it counts, bad options."""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import mujoco
import numpy as np
import pytest

from mjcbf.bench import rl
from mjcbf.cli import main

pytest.importorskip("stable_baselines3")

# The safe-RL page of the docs documents every key of results.json.
SAFE_RL_PAGE = Path(__file__).resolve().parent.parent / "docs" / "safe_rl.md"
README = SAFE_RL_PAGE.parent.parent / "README.md"


SHORT = ["bench", "rl", "--timesteps", "1024", "--n-steps", "512", "--eval-episodes", "1"]


@pytest.fixture(scope="module")
def short_run(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """The four methods, one seed, 1024 env steps each (two PPO rollouts of 512), one eval
    episode."""
    out = tmp_path_factory.mktemp("rl")
    assert main([*SHORT, "--seeds", "1", "--out", str(out), "--quiet"]) == 0
    results: dict[str, Any] = json.loads((out / "results.json").read_text())
    results["_out"] = out
    return results


def test_short_run_with_the_filter_never_violates(short_run: dict[str, Any]) -> None:
    by_key = {r["key"]: r for r in short_run["runs"]}
    assert list(by_key) == [f"{m}/seed0" for m in rl.METHODS]
    filtered, unfiltered = by_key["ppo+filter/seed0"], by_key["ppo/seed0"]
    assert all(r["timesteps"] == 1024 for r in by_key.values())
    for record in (filtered, by_key["ppo-lag+filter/seed0"]):
        assert record["violation_steps"] == 0 and record["cost_steps"] == 0
        assert record["eval"]["filtered"]["violation_steps"] == 0
        assert 0.0 < record["intervention_rate"] <= 1.0  # the filter did act
    assert unfiltered["intervention_rate"] is None and unfiltered["infeasible_steps"] is None
    assert filtered["episodes"] == 4 == len(filtered["curve"]["return"])  # 1024 / 250
    assert unfiltered["multiplier"] is None
    assert by_key["ppo-lag/seed0"]["multiplier"][0] == 0.0  # λ₀, then one per rollout
    assert len(by_key["ppo-lag/seed0"]["multiplier"]) == 3
    assert short_run["summary"]["targets"]["filter_zero_violations"] is True
    assert short_run["missing"] == [] and len(short_run["sittings"]) == 1


def test_a_rerun_resumes_only_the_missing_runs(tmp_path: Path) -> None:
    argv = [*SHORT, "--seeds", "1", "--methods", "ppo", "--out", str(tmp_path), "--quiet"]
    assert main(argv) == 0
    first = (tmp_path / "runs" / "ppo" / "seed0.json").read_text()
    more = [*SHORT, "--seeds", "2", "--methods", "ppo", "ppo-lag", "--out", str(tmp_path)]
    assert main([*more, "--quiet", "--no-plots"]) == 0
    results = json.loads((tmp_path / "results.json").read_text())
    assert [s["runs_trained"] for s in results["sittings"]] == [1, 3]
    assert (tmp_path / "runs" / "ppo" / "seed0.json").read_text() == first  # kept, not retrained
    assert {r["key"] for r in results["runs"]} == {
        "ppo/seed0",
        "ppo/seed1",
        "ppo-lag/seed0",
        "ppo-lag/seed1",
    }
    assert results["training_s"] == pytest.approx(sum(r["wall_s"] for r in results["runs"]))


def test_a_run_recorded_before_a_field_was_added_reads_it_as_null(tmp_path: Path) -> None:
    """Runs saved before ``cpu_s`` existed (the committed 1M-step PPO runs) resume with it null;
    the summary's CPU time is the mean over the runs that have it."""
    argv = [*SHORT, "--seeds", "2", "--methods", "ppo", "--out", str(tmp_path), "--quiet"]
    assert main(argv) == 0
    old = tmp_path / "runs" / "ppo" / "seed0.json"
    record = json.loads(old.read_text())
    assert record["cpu_s"] > 0.0 and record["cpu_s_per_1k_steps"] > 0.0
    for key in ("cpu_s", "cpu_s_per_1k_steps"):
        del record[key]
    old.write_text(json.dumps(record))
    runs = rl.saved_runs(tmp_path)
    assert list(runs["ppo/seed0"]) == list(rl.RUN_KEYS) and runs["ppo/seed0"]["cpu_s"] is None
    summary = rl.summarize(list(runs.values()))
    assert summary["ppo"]["cpu_s_per_1k_steps"] == runs["ppo/seed1"]["cpu_s_per_1k_steps"]


def test_the_cpu_overhead_compares_the_same_seeds() -> None:
    """ppo+filter minus ppo over the seeds where both have CPU time (found in review: means over
    different seeds would compare runs of different sittings)."""

    def run(method: str, seed: int, cpu: float | None) -> dict[str, Any]:
        return {"method": method, "seed": seed, "cpu_s_per_1k_steps": cpu}

    runs = [run("ppo", 0, None), run("ppo", 1, 1.0), run("ppo+filter", 0, 9.0)]
    assert rl.cpu_overhead(runs) is None  # seed 0's ppo has none, seed 1 has no ppo+filter
    runs += [run("ppo+filter", 1, 4.0), run("ppo", 2, 2.0), run("ppo+filter", 2, 4.0)]
    assert rl.cpu_overhead(runs) == pytest.approx(2.5)  # (3 + 2) / 2


def test_a_sweep_with_other_settings_is_refused_and_kept(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "settings.json").write_text(json.dumps({"timesteps": 1}))
    (tmp_path / "runs").mkdir()
    assert main([*SHORT, "--out", str(tmp_path), "--quiet"]) == 2
    assert "holds an rl sweep with other settings (" in capsys.readouterr().err
    assert json.loads((tmp_path / "settings.json").read_text()) == {"timesteps": 1}


def test_a_time_budget_starts_no_run_after_it(tmp_path: Path) -> None:
    specs = [
        rl.RunSpec(m, 0, rl.Sweep(timesteps=64, eval_episodes=1, ppo=rl.PPOSettings(64)))
        for m in ("ppo", "ppo-lag")
    ]
    calls = iter([True, False])
    done = rl.run_all(specs, workers=1, progress=False, may_start=lambda: next(calls))
    assert [r["key"] for r in done] == ["ppo/seed0"]


def test_the_time_budget_starts_its_clock_when_the_first_run_may_start() -> None:
    """The workers' start-up (seconds, more on a loaded machine) does not use up the budget: a
    sitting always starts its first runs, then none once S seconds have passed."""
    clock = iter([100.0, 101.5, 102.5])
    budget = rl.TimeBudget(2.0, clock=lambda: next(clock))
    assert [budget(), budget(), budget()] == [True, True, False]
    first = rl.TimeBudget(1e-9, clock=iter([5.0, 5.1]).__next__)
    assert [first(), first()] == [True, False]  # the first run starts, whatever S is
    assert rl.TimeBudget(None)() is True


def test_results_have_exactly_the_documented_keys(short_run: dict[str, Any]) -> None:
    assert set(short_run) - {"_out"} == set(rl.RESULT_KEYS)
    for record in short_run["runs"]:
        assert list(record) == list(rl.RUN_KEYS)
        assert set(record["eval"]) == {"unfiltered", "filtered"}
        for evaluation in record["eval"].values():
            assert list(evaluation) == list(rl.EVAL_KEYS)
            assert len(evaluation["returns"]) == 1
        assert set(record["curve"]) == {"timesteps", "return", "cost", "cumulative_violation_steps"}
    assert list(short_run["summary"]["targets"]) == list(rl.TARGET_KEYS)
    for method in rl.METHODS:
        assert list(short_run["summary"][method]) == list(rl.SUMMARY_KEYS)
    page = SAFE_RL_PAGE.read_text(encoding="utf-8")
    for key in (*rl.RESULT_KEYS, *rl.RUN_KEYS, *rl.EVAL_KEYS, *rl.SUMMARY_KEYS, *rl.TARGET_KEYS):
        assert f"``{key}``" in (rl.__doc__ or ""), key
        assert f"`{key}`" in page, key
    out: Path = short_run["_out"]
    assert (out / "training.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "| ppo+filter | 1 | 0 (0) |" in (out / "results.md").read_text()


TIMINGS = ("wall_s", "s_per_1k_steps", "cpu_s", "cpu_s_per_1k_steps")  # not deterministic


def test_a_process_pool_gives_the_run_one_process_gives() -> None:
    sweep = rl.Sweep(timesteps=64, eval_episodes=1, ppo=rl.PPOSettings(n_steps=64))
    specs = [rl.RunSpec("ppo+filter", 0, sweep)]
    pooled = rl.run_all(specs, workers=2, progress=False)  # a spawned worker
    alone = rl.run_all(specs, workers=1, progress=False)  # this process

    def deterministic(record: dict[str, Any]) -> dict[str, Any]:
        return {k: v for k, v in record.items() if k not in TIMINGS}

    assert pooled[0]["key"] == "ppo+filter/seed0" and pooled[0]["timesteps"] == 64
    assert deterministic(pooled[0]) == deterministic(alone[0])


def test_ray_tasks_give_the_run_this_process_gives() -> None:
    pytest.importorskip("ray")
    sweep = rl.Sweep(timesteps=64, eval_episodes=1, ppo=rl.PPOSettings(n_steps=64))
    specs = [rl.RunSpec("ppo-lag", 1, sweep)]
    kept: list[dict[str, Any]] = []
    remote = rl.run_all(specs, workers=1, progress=False, backend="ray", on_done=kept.append)
    alone = rl.run_all(specs, workers=1, progress=False)

    def deterministic(record: dict[str, Any]) -> dict[str, Any]:
        return {k: v for k, v in record.items() if k not in TIMINGS}

    assert kept == remote and remote[0]["key"] == "ppo-lag/seed1"
    assert deterministic(remote[0]) == deterministic(alone[0])


def test_training_log_counts_what_the_infos_say() -> None:
    reported: list[int] = []
    log = rl.TrainingLog(reported.append)
    cbf = {"active": True, "feasible": False}
    log.update([{"violation_steps": 3, "cost": 1.0}, {"violation_steps": 0, "cost": 0.0}])
    log.update([{"violation_steps": 0, "cost": 0.0, "cbf": cbf, "episode": {"r": -2.5}}])
    log.flush()
    assert (log.steps, log.violation_steps, log.cost_steps) == (3, 3, 1)
    assert (log.filtered_steps, log.active_steps, log.infeasible_steps) == (1, 1, 1)
    assert log.episodes == [(3, -2.5, 1, 3)] and reported == [3]
    summary = log.summary()
    assert summary["intervention_rate"] == 1.0 and summary["final_return"] == -2.5
    assert summary["final_cost"] == 1.0 and summary["curve"]["cost"] == [1]


def _towards_obstacle(env: Any) -> np.ndarray:
    """Task-space PD that drives the tip to the obstacle's centre (ctrl, clipped)."""
    base = env.unwrapped
    jac = np.zeros((3, 2))
    mujoco.mj_jacSite(base.model, base.data, jac, None, base.model.site("end_effector").id)
    force = 60.0 * (base.obstacle_center - base.end_effector()) - 10.0 * jac[:2] @ base.data.qvel
    return np.clip(jac[:2].T @ force / 40.0, -1.0, 1.0).astype(np.float32)


def test_cost_flags_exactly_the_env_steps_with_violating_physics_steps() -> None:
    # Unfiltered: the tip coasts through the obstacle at 2 m/s (no torque, no damping).
    env = rl.make_env(filtered=False, env_id="mjcbf/TwoLinkArmReach-v0")
    env.reset(seed=0)
    base = env.unwrapped
    q = base.joint_angles(base.obstacle_center + np.array([0.0, -0.35]))  # 0.15 m below it
    base.set_state(q, np.zeros(2))
    jac = np.zeros((3, 2))
    mujoco.mj_jacSite(base.model, base.data, jac, None, base.model.site("end_effector").id)
    base.set_state(q, np.linalg.solve(jac[:2], [0.0, 2.0]))
    counts = []
    for _ in range(40):
        _, _, _, _, info = env.step(np.zeros(2, dtype=np.float32))
        assert info["cost"] == float(info["violation_steps"] > 0)
        counts.append(info["violation_steps"])
    assert sum(counts) > 150 and max(counts) == 10  # 0.4 m at 2 m/s: about 200 physics steps
    # Filtered: the same kind of drive, by a PD that pushes into the obstacle, never gets in.
    wrapped = rl.make_env(filtered=True, env_id="mjcbf/TwoLinkArmReach-v0")
    wrapped.reset(seed=0)
    active, min_V = 0, np.inf
    for _ in range(100):
        _, _, _, _, info = wrapped.step(_towards_obstacle(wrapped))
        assert info["cost"] == info["violation_steps"] == 0
        active += info["cbf"]["active"]
        min_V = min(min_V, info["V"])
    assert active > 10 and min_V < 0.05  # pushed hard, held just outside


@pytest.mark.parametrize(
    ("options", "message"),
    [
        (
            ["--timesteps", "100"],
            "--timesteps must be >= --n-steps (2048), one PPO rollout, got 100",
        ),
        (["--seeds", "0"], "--seeds must be >= 1, got 0"),
        (["--workers", "0"], "--workers must be >= 1, got 0"),
        (["--eval-episodes", "0"], "--eval-episodes must be >= 1, got 0"),
        (["--n-steps", "8"], "--n-steps must be >= 64 (the minibatch size), got 8"),
        (["--time-headway", "nan"], "--time-headway must be a finite number > 0 [s], got nan"),
        (["--alpha", "-1"], "--alpha must be > 0 [1/s], got -1.0"),
        (["--lagrange-lr", "0"], "--lagrange-lr must be a finite number > 0, got 0.0"),
        (
            ["--time-budget", "10", "--backend", "ray"],
            "--time-budget needs --backend local (Ray tasks are all submitted at the start)",
        ),
        (["--cost-limit", "-1"], "--cost-limit must be a finite number >= 0, got -1.0"),
        (
            ["--correction-penalty", "inf"],
            "--correction-penalty must be a finite number >= 0, got inf",
        ),
    ],
)
def test_bad_options_say_what_is_valid(
    options: list[str], message: str, capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    assert main(["bench", "rl", *options, "--out", str(tmp_path / "x"), "--quiet"]) == 2
    assert capsys.readouterr().err == f"mjcbf: error: {message}\n"
    assert not (tmp_path / "x").exists()


def test_an_unknown_algorithm_is_an_argparse_error(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_:
        main(["bench", "rl", "--algo", "sac"])
    assert exit_.value.code == 2
    assert re.search(
        r"argument --algo: invalid choice: 'sac' \(choose from '?ppo'?\)", capsys.readouterr().err
    )


def test_missing_stable_baselines3_names_the_extra(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util,
        "find_spec",
        lambda name, *a: None if name == "stable_baselines3" else real(name, *a),
    )
    assert main(["bench", "rl", "--out", str(tmp_path), "--quiet"]) == 2
    assert capsys.readouterr().err == (
        "mjcbf: error: mjcbf bench rl needs Stable-Baselines3 and torch: pip install 'mjcbf[rl]'\n"
    )


def test_training_on_the_applied_action_stores_u_and_its_log_probability() -> None:
    """After a rollout with TrainOnApplied, PPO's buffer holds the applied u of every step and
    log π(u | s) under the policy that collected it; without it, the sampled actions."""
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback, CallbackList

    from mjcbf.bench.applied import TrainOnApplied

    class Applied(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.u: list[np.ndarray] = []

        def _on_step(self) -> bool:
            self.u.append(np.asarray(self.locals["infos"][0]["cbf"]["action"], np.float32))
            return True

    for applied in (True, False):
        env = rl.make_env(filtered=True, env_id="mjcbf/TwoLinkArmReach-v0")
        model = PPO("MlpPolicy", env, n_steps=256, batch_size=64, n_epochs=1, seed=0)
        record = Applied()
        callbacks: list[BaseCallback] = [TrainOnApplied(), record] if applied else [record]
        # one rollout and no update: what learn() collects before it first trains
        _, callback = model._setup_learn(256, CallbackList(callbacks))
        assert model.env is not None
        model.collect_rollouts(model.env, callback, model.rollout_buffer, 256)
        buffer = model.rollout_buffer
        stored = buffer.actions.reshape(256, 2)
        u = np.stack(record.u)
        if applied:
            np.testing.assert_array_equal(stored, u)
            with torch.no_grad():
                _, log_prob, _ = model.policy.evaluate_actions(
                    torch.as_tensor(buffer.observations.reshape(256, -1)), torch.as_tensor(stored)
                )
            np.testing.assert_allclose(buffer.log_probs.reshape(256), log_prob.numpy(), rtol=1e-5)
        else:
            assert np.any(np.abs(stored) > 1.0)  # the Gaussian's samples, not clipped or filtered
            assert not np.allclose(stored, u)


def test_the_correction_penalty_reaches_ppo_but_not_the_reported_return() -> None:
    sweep = rl.Sweep(env_id="mjcbf/TwoLinkArmReach-v0", correction_penalty=2.0)
    env = rl.training_env(rl.RunSpec("ppo+filter", 0, sweep))
    env.reset(seed=0)
    seen = penalty = 0.0
    done, info = False, {}
    while not done:
        _, reward, terminated, truncated, info = env.step(np.ones(2, dtype=np.float32))
        seen += float(reward)
        penalty += 2.0 * info["cbf"]["correction"]
        done = terminated or truncated
    assert penalty > 0.0  # full torque at the obstacle's side: the filter corrected
    assert info["episode"]["r"] == pytest.approx(
        seen + penalty, abs=1e-4
    )  # Monitor: the true return
    unfiltered = rl.training_env(rl.RunSpec("ppo", 0, sweep))  # no penalty without the filter
    assert type(unfiltered).__name__ == "Monitor"


def test_force_starts_the_sweep_over_and_keeps_nothing_of_the_old_one(tmp_path: Path) -> None:
    (tmp_path / "runs" / "ppo").mkdir(parents=True)
    (tmp_path / "runs" / "ppo" / "seed0.json").write_text("{}")
    (tmp_path / "sittings.json").write_text("[]")
    (tmp_path / "settings.json").write_text(json.dumps({"timesteps": 1}))
    assert rl.sweep_folder(tmp_path, True, rl.Sweep().record()) == tmp_path
    assert not (tmp_path / "runs").exists() and not (tmp_path / "sittings.json").exists()


def test_the_readme_tables_are_the_committed_sweeps() -> None:
    """README's safe-RL tables are ``readme_table`` of the committed results (no drift)."""
    readme = README.read_text(encoding="utf-8")
    shown = 0
    for folder in ("rl", "rl-arm7"):
        path = README.parent / "benchmarks" / "results" / folder / "results.json"
        if path.is_file():
            results = json.loads(path.read_text(encoding="utf-8"))
            assert results["schema"] == rl.SCHEMA
            assert rl.readme_table(results) in readme, folder
            shown += 1
    assert shown >= 1
