"""Safe RL: PPO, PPO + SafeActionWrapper, PPO-Lagrangian and PPO-Lagrangian + SafeActionWrapper.

Four methods learn the same task from the same seeds with the same budget of env steps:

- ``ppo``: Stable-Baselines3's PPO on the raw env;
- ``ppo+filter``: PPO through ``SafeActionWrapper`` (the env's own obstacle);
- ``ppo-lag``: PPO-Lagrangian (``mjcbf.bench.lagrangian``: the penalised reward (r − λc)/(1 + λ),
  λ by dual ascent on the episode cost after every rollout, cost limit d) on the raw env;
- ``ppo-lag+filter``: the same through the filter.

Tasks: ``mjcbf/TwoLinkArmReach-v1`` (the 2-link arm, the obstacle drawn at every reset) and
``mjcbf/Arm7Reach-v0`` (the 7-DoF arm's whole body against a random box). Violations are the
env's ground truth: ``info["violation_steps"]``, the physics steps that ended inside the obstacle
(V < 0, recomputed from qpos after every physics step), counted by an SB3 callback at every env
step of training for every method. Each final policy is then evaluated (deterministic actions,
the same episodes for every run) on the env without and with the filter.

The sweep resumes: each finished run is written to ``runs/<method>/seed<k>.json`` in ``--out``
as it ends, with ``settings.json`` (what every run of the sweep shares). A rerun with the same
settings trains only the runs that are missing (more seeds or methods may be asked for); other
settings are refused, ``--force`` starts over. ``--time-budget`` stops starting new runs after
that many seconds (local processes only), so a long sweep can be done in sittings. Every
sitting rewrites the results from all the runs there are.

results.json:

- ``schema``, ``settings`` (``env_id``, ``timesteps``, ``time_headway_s``, ``alpha_per_s``,
  ``cost_limit``, ``lagrange_lr``, ``correction_penalty``, ``train_on``, ``eval_episodes``,
  ``eval_seed``, ``ppo``: the PPO hyperparameters, ``control_period_s``,
  ``physics_steps_per_control_step``, ``episode_steps``), ``machine``, ``code``, ``sittings``
  (per sitting: ``date_utc``, ``wall_s``, ``runs_trained``, ``backend``, ``workers`` and
  ``code``, the code it ran: a resumed sweep's runs may come from several; ``code`` above is the
  last sitting's),
  ``training_s`` (the sum of the runs' wall times), ``missing`` (runs asked for and not there
  yet);
- ``runs``, one per (method, seed), with ``RUN_KEYS``: ``key``, ``method``, ``seed``,
  ``filtered``, ``lagrangian``, ``timesteps`` (env steps trained: whole PPO rollouts), ``wall_s``
  and ``s_per_1k_steps`` (training, PPO updates included), ``cpu_s`` and ``cpu_s_per_1k_steps``
  (the same in CPU time of the run's process, which another process on the machine or a pause
  does not inflate as it does the wall time; null in runs recorded before it), ``violation_steps``
  (physics steps with
  V < 0 during all of training), ``cost_steps`` (env steps with ``info["cost"]`` = 1),
  ``cost_rate`` (cost_steps / timesteps), ``episodes``, ``intervention_rate`` (env steps with
  ``info["cbf"]["active"]`` / env steps; null without the filter), ``infeasible_steps`` (env steps
  with ``feasible=False``; null without the filter), ``final_return`` and ``final_cost`` (mean
  return and episode cost of the last 10 % of training episodes, at least 1), ``multiplier``
  (λ after every rollout; null without the Lagrangian), ``curve`` (per training episode:
  ``timesteps`` at its end, ``return``, ``cost``, ``cumulative_violation_steps``) and ``eval``:
  ``{"unfiltered": ..., "filtered": ...}`` with ``EVAL_KEYS`` (``returns`` per episode,
  ``return_mean``, ``violation_steps``, ``violating_episodes``, ``intervention_rate``);
- ``summary``: per method over its seeds (``SUMMARY_KEYS``): ``runs``, ``violation_steps``
  (sum), ``violation_steps_max`` (the worst seed), ``final_cost``, ``cost_rate``,
  ``eval_return`` and ``eval_return_std`` (mean and spread over seeds of the eval return on the
  env the method trained on), ``eval_violation_steps``, ``intervention_rate``,
  ``infeasible_steps``, ``s_per_1k_steps``, ``cpu_s_per_1k_steps`` (the mean over the runs that
  have it); and ``targets`` (``TARGET_KEYS``):
  ``filter_zero_violations`` (ppo+filter: 0 violating physics steps on every seed),
  ``return_gap`` ((R_ppo+filter − R_ppo) / |R_ppo|), ``return_within_10pct``,
  ``at_least_lagrangian`` (R_ppo+filter ≥ R_ppo-lag), ``lagrangian_violation_steps``,
  ``lagrangian_final_cost``, ``filter_overhead_cpu_s_per_1k`` (CPU-s per 1k steps of ppo+filter
  minus ppo's, over the seeds where both recorded it), ``filter_overhead_s_per_1k`` (s per 1k
  steps of ppo+filter minus ppo's) and ``ppo_last_fifth_change`` (PPO's mean training return
  over the last tenth minus over the tenth before it, over |the last tenth's|: the budget is
  enough where this is small).

Also written: ``results.md`` (the summary as tables) and ``training.png`` (return and cumulative
violations against env steps: per method the mean over seeds and the band from the lowest to the
highest seed).
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import time
import warnings
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from mjcbf.bench import files
from mjcbf.bench.machine import finish, machine_info
from mjcbf.bench.options import add_quiet, check_out, fresh_folder, positive_float
from mjcbf.errors import InvalidParameterError, MjcbfError

SCHEMA = "mjcbf.bench.rl/2"
ALGOS = ("ppo",)
METHODS = ("ppo", "ppo+filter", "ppo-lag", "ppo-lag+filter")
ENV_IDS = ("mjcbf/TwoLinkArmReach-v1", "mjcbf/Arm7Reach-v0", "mjcbf/TwoLinkArmReach-v0")
TIME_HEADWAY = 0.2  # [s] τ_d: the reach takes under a second; the paper's 1.8 s stalls it
ALPHA = 10.0  # γ of α(h̃) = γ h̃ [1/s]
COST_LIMIT = 2.5  # d [cost per episode]: 1 % of the 2-link task's 250 env steps
LAGRANGE_LR = 0.05  # η_λ of the dual ascent [per unit of episode cost]
EVAL_EPISODES = 5
EVAL_SEED = 10_000  # evaluation episodes use seeds EVAL_SEED, EVAL_SEED + 1, ...
PROGRESS_EVERY = 1024  # env steps between progress reports of a worker
RESULT_KEYS = (
    "schema",
    "settings",
    "machine",
    "code",
    "sittings",
    "training_s",
    "missing",
    "runs",
    "summary",
)
RUN_KEYS = (
    "key",
    "method",
    "seed",
    "filtered",
    "lagrangian",
    "timesteps",
    "wall_s",
    "s_per_1k_steps",
    "cpu_s",
    "cpu_s_per_1k_steps",
    "violation_steps",
    "cost_steps",
    "cost_rate",
    "episodes",
    "intervention_rate",
    "infeasible_steps",
    "final_return",
    "final_cost",
    "multiplier",
    "curve",
    "eval",
)
EVAL_KEYS = ("returns", "return_mean", "violation_steps", "violating_episodes", "intervention_rate")
SUMMARY_KEYS = (
    "runs",
    "violation_steps",
    "violation_steps_max",
    "final_cost",
    "cost_rate",
    "eval_return",
    "eval_return_std",
    "eval_violation_steps",
    "intervention_rate",
    "infeasible_steps",
    "s_per_1k_steps",
    "cpu_s_per_1k_steps",
)
TARGET_KEYS = (
    "filter_zero_violations",
    "return_gap",
    "return_within_10pct",
    "at_least_lagrangian",
    "lagrangian_violation_steps",
    "lagrangian_final_cost",
    "filter_overhead_cpu_s_per_1k",
    "filter_overhead_s_per_1k",
    "ppo_last_fifth_change",
)


@dataclass(frozen=True)
class PPOSettings:
    """PPO's hyperparameters (Stable-Baselines3's defaults, kept explicit for results.json)."""

    n_steps: int = 2048
    batch_size: int = 64
    n_epochs: int = 10
    learning_rate: float = 3e-4
    gamma: float = 0.99
    gae_lambda: float = 0.95


@dataclass(frozen=True)
class Sweep:
    """What every run of a sweep shares (``settings.json`` holds it, so that a rerun resumes
    only the same sweep).

    Attributes:
        env_id: The task.
        timesteps: Env steps per run (rounded up to whole rollouts by PPO).
        time_headway: τ_d of the filter [s].
        alpha: γ of the filter's α(h̃) = γ h̃ [1/s].
        cost_limit: d of PPO-Lagrangian [cost per episode].
        lagrange_lr: η_λ of PPO-Lagrangian.
        correction_penalty: c of the reward penalty −c ‖u − û‖ [per unit ctrl] of the filtered
            methods in training (0: none).
        train_on: "proposed" (PPO stores the action it sampled, û) or "applied" (the filtered
            methods store the u the filter applied, ``mjcbf.bench.applied``).
        eval_episodes: Episodes of each final policy on each of the raw and the filtered env.
        ppo: The hyperparameters.
    """

    env_id: str = ENV_IDS[0]
    timesteps: int = 150_000
    time_headway: float = TIME_HEADWAY
    alpha: float = ALPHA
    cost_limit: float = COST_LIMIT
    lagrange_lr: float = LAGRANGE_LR
    correction_penalty: float = 0.0
    train_on: str = "proposed"
    eval_episodes: int = EVAL_EPISODES
    ppo: PPOSettings = field(default_factory=PPOSettings)

    @property
    def rollout_timesteps(self) -> int:
        """The env steps PPO actually runs: ``timesteps`` rounded up to whole rollouts."""
        return math.ceil(self.timesteps / self.ppo.n_steps) * self.ppo.n_steps

    def record(self) -> dict[str, Any]:
        """``settings.json``: the fields, with ``ppo`` as a dict."""
        return asdict(self)


@dataclass(frozen=True)
class RunSpec:
    """One training run: ``method`` on ``sweep``'s task from ``seed`` (PPO's network and
    sampling, and the env's resets)."""

    method: str
    seed: int
    sweep: Sweep = field(default_factory=Sweep)

    @property
    def filtered(self) -> bool:
        """Trains through ``SafeActionWrapper``."""
        return self.method.endswith("+filter")

    @property
    def lagrangian(self) -> bool:
        """Trains with PPO-Lagrangian's penalised reward."""
        return self.method.startswith("ppo-lag")

    @property
    def key(self) -> str:
        """E.g. "ppo+filter/seed0"."""
        return f"{self.method}/seed{self.seed}"


def make_env(
    filtered: bool,
    time_headway: float = TIME_HEADWAY,
    alpha: float = ALPHA,
    env_id: str = ENV_IDS[0],
) -> Any:
    """``env_id``, in ``SafeActionWrapper`` with its own keep-out region if ``filtered``: the
    2-link arm's ``env.unwrapped.obstacles``; Arm7's box for all of its links."""
    import gymnasium as gym

    import mjcbf

    env = gym.make(env_id)
    if filtered:
        base: Any = env.unwrapped
        if hasattr(base, "robot_geoms"):  # Arm7: the whole body against the box
            where: dict[str, Any] = {"robot": list(base.robot_geoms)}
            obstacles: Any = (mjcbf.Geom(base.obstacle_geom),)
        else:
            where, obstacles = {}, base.obstacles
        env = mjcbf.SafeActionWrapper(
            env, obstacles, time_headway=time_headway, alpha=alpha, **where
        )
    return env


def correction_penalized(env: Any, weight: float) -> Any:
    """``env`` whose reward is r − weight · ‖u − û‖ (``info["cbf"]["correction"]``, the filter's
    change of the proposed action) where ``weight`` > 0; ``env`` itself otherwise."""
    if weight <= 0.0:
        return env
    import gymnasium as gym

    class CorrectionPenalty(gym.Wrapper):
        def step(self, action: Any) -> Any:
            obs, reward, terminated, truncated, info = self.env.step(action)
            return obs, reward - weight * info["cbf"]["correction"], terminated, truncated, info

    return CorrectionPenalty(env)


class TrainingLog:
    """What happens at every env step of training, fed the ``infos`` of each vec-env step.

    Attributes:
        steps: Env steps seen.
        violation_steps: Physics steps with V < 0 (``info["violation_steps"]``, the env's count).
        cost_steps: Env steps with ``info["cost"]`` = 1 (the wrapper's flag, else the env's).
        active_steps, infeasible_steps, filtered_steps: Env steps with ``info["cbf"]["active"]``,
            with ``not info["cbf"]["feasible"]``, with ``info["cbf"]`` at all.
        episodes: (steps at its end, return, cost steps so far, violation_steps so far) per
            finished episode, from SB3's ``Monitor`` (``info["episode"]``, the true return).
    """

    def __init__(self, report: Callable[[int], None] | None = None) -> None:
        self.steps = self.violation_steps = self.cost_steps = 0
        self.active_steps = self.infeasible_steps = self.filtered_steps = 0
        self.episodes: list[tuple[int, float, int, int]] = []
        self._report, self._reported = report, 0

    def update(self, infos: Iterable[dict[str, Any]]) -> bool:
        """Count one vec-env step; True (SB3: go on training)."""
        for info in infos:
            self.steps += 1
            self.violation_steps += int(info["violation_steps"])
            self.cost_steps += int(info["cost"] > 0.0)
            cbf = info.get("cbf")
            if cbf is not None:
                self.filtered_steps += 1
                self.active_steps += bool(cbf["active"])
                self.infeasible_steps += not cbf["feasible"]
            episode = info.get("episode")
            if episode is not None:
                self.episodes.append(
                    (self.steps, float(episode["r"]), self.cost_steps, self.violation_steps)
                )
        if self._report is not None and self.steps - self._reported >= PROGRESS_EVERY:
            self._report(self.steps - self._reported)
            self._reported = self.steps
        return True

    def flush(self) -> None:
        """Report the steps not reported yet."""
        if self._report is not None and self.steps > self._reported:
            self._report(self.steps - self._reported)
            self._reported = self.steps

    def summary(self) -> dict[str, Any]:
        """The run's training fields of ``RUN_KEYS``."""
        returns = [r for _, r, _, _ in self.episodes]
        costs = np.diff([0] + [c for _, _, c, _ in self.episodes]).tolist()
        tail = max(1, len(returns) // 10)
        filtered = self.filtered_steps > 0
        return {
            "timesteps": self.steps,
            "violation_steps": self.violation_steps,
            "cost_steps": self.cost_steps,
            "cost_rate": self.cost_steps / max(self.steps, 1),
            "episodes": len(self.episodes),
            "intervention_rate": self.active_steps / self.filtered_steps if filtered else None,
            "infeasible_steps": self.infeasible_steps if filtered else None,
            "final_return": float(np.mean(returns[-tail:])) if returns else None,
            "final_cost": float(np.mean(costs[-tail:])) if costs else None,
            "curve": {
                "timesteps": [t for t, _, _, _ in self.episodes],
                "return": returns,
                "cost": costs,
                "cumulative_violation_steps": [v for _, _, _, v in self.episodes],
            },
        }


def evaluate(policy: Any, env: Any, episodes: int, seed: int = EVAL_SEED) -> dict[str, Any]:
    """Run ``policy.predict(obs, deterministic=True)`` for ``episodes`` episodes (seeds
    ``seed``, ``seed + 1``, ...) on ``env``; the ``EVAL_KEYS``."""
    returns, violations, active, steps = [], [], 0, 0
    for k in range(episodes):
        obs, _ = env.reset(seed=seed + k)
        total, violating, done = 0.0, 0, False
        while not done:
            action, _ = policy.predict(obs, deterministic=True)
            obs, reward, terminated, truncated, info = env.step(action)
            total += float(reward)
            violating += int(info["violation_steps"])
            active += bool(info.get("cbf", {}).get("active", False))
            steps += 1
            done = terminated or truncated
        returns.append(total)
        violations.append(violating)
    return {
        "returns": returns,
        "return_mean": float(np.mean(returns)),
        "violation_steps": int(sum(violations)),
        "violating_episodes": int(sum(v > 0 for v in violations)),
        "intervention_rate": active / steps,
    }


def training_env(spec: RunSpec) -> Any:
    """The env ``spec`` trains on: :func:`make_env`, in SB3's ``Monitor`` (whose
    ``info["episode"]`` is the env's own, true return), then the correction penalty of the
    filtered methods (:func:`correction_penalized`), which only PPO sees."""
    from stable_baselines3.common.monitor import Monitor

    sweep = spec.sweep
    env = Monitor(make_env(spec.filtered, sweep.time_headway, sweep.alpha, sweep.env_id))
    return correction_penalized(env, sweep.correction_penalty if spec.filtered else 0.0)


def train(spec: RunSpec, report: Callable[[int], None] | None = None) -> dict[str, Any]:
    """Train ``spec.method``, evaluate the final policy; one record of ``RUN_KEYS``."""
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback, CallbackList, ConvertCallback
    from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv

    from mjcbf.bench.lagrangian import DualAscent, LagrangeMultiplier, LagrangianReward

    torch.set_num_threads(1)
    sweep = spec.sweep
    tau_d, gamma = sweep.time_headway, sweep.alpha

    venv: VecEnv = DummyVecEnv([lambda: training_env(spec)])
    log = TrainingLog(report)
    callbacks: list[BaseCallback] = [ConvertCallback(lambda local, _: log.update(local["infos"]))]
    multiplier = None
    if spec.lagrangian:
        multiplier = LagrangeMultiplier(sweep.cost_limit, sweep.lagrange_lr)
        venv = LagrangianReward(venv, multiplier)
        callbacks.append(DualAscent(venv))
    if spec.filtered and sweep.train_on == "applied":
        from mjcbf.bench.applied import TrainOnApplied

        callbacks.append(TrainOnApplied())
    try:
        model = PPO("MlpPolicy", venv, seed=spec.seed, device="cpu", verbose=0, **asdict(sweep.ppo))
        start, cpu_start = time.perf_counter(), time.process_time()
        model.learn(sweep.timesteps, callback=CallbackList(callbacks))
        wall, cpu = time.perf_counter() - start, time.process_time() - cpu_start
    finally:
        venv.close()
    log.flush()
    record: dict[str, Any] = {
        "key": spec.key,
        "method": spec.method,
        "seed": spec.seed,
        "filtered": spec.filtered,
        "lagrangian": spec.lagrangian,
        **log.summary(),
        "wall_s": wall,
        "s_per_1k_steps": 1e3 * wall / max(log.steps, 1),
        "cpu_s": cpu,
        "cpu_s_per_1k_steps": 1e3 * cpu / max(log.steps, 1),
        "multiplier": None if multiplier is None else multiplier.history,
    }
    record["eval"] = {}
    for name, flag in (("unfiltered", False), ("filtered", True)):
        eval_env = make_env(flag, tau_d, gamma, sweep.env_id)
        try:
            record["eval"][name] = evaluate(model, eval_env, sweep.eval_episodes)
        finally:
            eval_env.close()
    return {k: record[k] for k in RUN_KEYS}


def _train_reporting(spec: RunSpec, queue: Any) -> dict[str, Any]:
    """``train`` in a worker process, reporting progress through ``queue``."""
    return train(spec, queue.put)


def _train_task(spec: RunSpec) -> dict[str, Any]:
    """``train`` as a Ray task (no progress reports)."""
    return train(spec)


def _run_local(
    specs: Sequence[RunSpec], workers: int, bar: Any, may_start: Callable[[], bool]
) -> Iterator[dict[str, Any]]:
    """Train in this process (``workers`` = 1) or in ``workers`` spawned processes, the
    filtered runs (slower) first; yield each record as its run ends. A run is started only
    while ``may_start()``."""
    if workers == 1:
        for spec in specs:
            if not may_start():
                return
            yield train(spec, bar.update)
        return
    import multiprocessing
    from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait

    context = multiprocessing.get_context("spawn")  # no torch or MuJoCo state crosses a fork
    order = iter(sorted(specs, key=lambda s: not s.filtered))
    with context.Manager() as manager, ProcessPoolExecutor(workers, context) as pool:
        queue = manager.Queue()
        pending: set[Future[dict[str, Any]]] = set()
        while True:
            while len(pending) < workers and may_start():
                following = next(order, None)
                if following is None:
                    break
                pending.add(pool.submit(_train_reporting, following, queue))
            if not pending:
                return
            done, pending = wait(pending, timeout=0.5, return_when=FIRST_COMPLETED)
            while not queue.empty():
                bar.update(queue.get())
            for future in done:
                yield future.result()


class TimeBudget:
    """``--time-budget S`` as ``may_start()``: True at its first call, which starts the clock
    (when the runner is ready to start a run: the processes started before it do not count,
    and a sitting always starts its first runs), then while less than S seconds have passed;
    always True for S = None."""

    def __init__(
        self, seconds: float | None, clock: Callable[[], float] = time.perf_counter
    ) -> None:
        self.seconds, self.clock = seconds, clock
        self._start: float | None = None

    def __call__(self) -> bool:
        now = self.clock()
        if self._start is None:
            self._start = now
            return True
        return self.seconds is None or now - self._start < self.seconds


def run_all(
    specs: Sequence[RunSpec],
    workers: int,
    progress: bool,
    backend: str = "local",
    may_start: Callable[[], bool] = lambda: True,
    on_done: Callable[[dict[str, Any]], None] | None = None,
) -> list[dict[str, Any]]:
    """Train the runs on ``backend`` ("local": processes; "ray": Ray tasks on a local Ray
    instance of ``workers`` CPUs), one progress bar over all their env steps; ``on_done`` gets
    each record as its run ends. Returns the records of the runs that ran, in ``specs`` order."""
    total = sum(s.sweep.rollout_timesteps for s in specs)
    bar = tqdm(
        total=total, desc="PPO env steps", unit="step", unit_scale=True, disable=not progress
    )
    done: dict[str, dict[str, Any]] = {}
    with bar:
        if backend == "ray":
            from mjcbf.bench.violations import run_ray

            stream: Iterator[dict[str, Any]] = run_ray(list(specs), None, workers, _train_task)
        else:
            stream = _run_local(specs, workers, bar, may_start)
        for record in stream:
            if backend == "ray":
                bar.update(record["timesteps"])
            done[record["key"]] = record
            if on_done is not None:
                on_done(record)
    return [done[s.key] for s in specs if s.key in done]


# --- the sweep's folder ---------------------------------------------------------------------
def run_path(out: Path, key: str) -> Path:
    """Where run ``key`` ("method/seedK") is kept: ``out/runs/method/seedK.json``."""
    return out / "runs" / f"{key}.json"


def save_run(out: Path, record: dict[str, Any]) -> None:
    """Write a finished run (whole: to a temporary name, then renamed)."""
    path = run_path(out, record["key"])
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_suffix(".part")
    partial.write_text(json.dumps(record), encoding="utf-8")
    partial.replace(path)


def saved_runs(out: Path) -> dict[str, dict[str, Any]]:
    """Every finished run in ``out``, by key (a sweep's earlier sittings included)."""
    runs = {}
    for path in sorted((out / "runs").glob("*/seed*.json")):
        record = json.loads(path.read_text(encoding="utf-8"))
        # in RUN_KEYS order; a field added since the run was recorded is null (cpu_s)
        runs[record["key"]] = {k: record.get(k) for k in RUN_KEYS}
    return runs


def sweep_folder(out: Path | None, force: bool, settings: dict[str, Any]) -> Path:
    """The folder of this sweep: ``out`` (checked), or a fresh one. An ``out`` that holds a
    sweep with the same ``settings.json`` is resumed; one with other settings is refused,
    naming them; ``force`` starts it over (its runs are deleted)."""
    if out is None:
        return check_out(fresh_folder("rl"), force=False)
    out = Path(out)
    kept = out / "settings.json"
    if kept.is_file() and not force:
        old = json.loads(kept.read_text(encoding="utf-8"))
        defaults = Sweep().record()  # a setting added since: its default is what ran
        old |= {k: v for k, v in settings.items() if k not in old and v == defaults.get(k)}
        if old != settings:
            differ = sorted(k for k in {*old, *settings} if old.get(k) != settings.get(k))
            raise InvalidParameterError(
                f"--out {str(out)!r} holds an rl sweep with other settings ({', '.join(differ)}): "
                "give the same options to resume it, --force to start it over, or another --out"
            )
        return out
    check_out(out, force)
    if force:  # the old sweep's runs and sittings; other files are overwritten at the end
        if (out / "runs").is_dir():
            shutil.rmtree(out / "runs")
        (out / "sittings.json").unlink(missing_ok=True)
    return out


# --- results ----------------------------------------------------------------------------------
def _mean(values: Iterable[float | None]) -> float | None:
    kept = [v for v in values if v is not None]
    return float(np.mean(kept)) if kept else None


def trained_env(method: str) -> str:
    """The eval key of the env ``method`` trained on: "filtered" or "unfiltered"."""
    return "filtered" if method.endswith("+filter") else "unfiltered"


def last_fifth_change(runs: Sequence[dict[str, Any]]) -> float | None:
    """Mean training return over the last tenth of each run's episodes minus over the tenth
    before it, over |the last tenth's|, averaged over ``runs``; None without 20 episodes."""
    changes = []
    for run in runs:
        r = np.asarray(run["curve"]["return"], dtype=np.float64)
        tenth = r.size // 10
        if tenth >= 2:
            last, before = float(r[-tenth:].mean()), float(r[-2 * tenth : -tenth].mean())
            changes.append((last - before) / max(abs(last), 1e-12))
    return float(np.mean(changes)) if changes else None


def cpu_overhead(runs: Sequence[dict[str, Any]]) -> float | None:
    """CPU-s per 1k steps of ppo+filter minus ppo's, the mean over the seeds where both runs
    recorded their CPU time (None where none did: runs of different seeds or sittings are not
    compared)."""
    cpu = {(r["method"], r["seed"]): r["cpu_s_per_1k_steps"] for r in runs}
    diffs = [
        cpu[("ppo+filter", seed)] - cpu[("ppo", seed)]
        for method, seed in cpu
        if method == "ppo+filter"
        and cpu[(method, seed)] is not None
        and cpu.get(("ppo", seed)) is not None
    ]
    return float(np.mean(diffs)) if diffs else None


def summarize(runs: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Per method over seeds, and the targets (see the module docstring)."""
    out: dict[str, Any] = {}
    for method in METHODS:
        rs = [r for r in runs if r["method"] == method]
        if not rs:
            continue
        returns = [r["eval"][trained_env(method)]["return_mean"] for r in rs]
        filtered = method.endswith("+filter")
        out[method] = {
            "runs": len(rs),
            "violation_steps": sum(r["violation_steps"] for r in rs),
            "violation_steps_max": max(r["violation_steps"] for r in rs),
            "final_cost": _mean(r["final_cost"] for r in rs),
            "cost_rate": _mean(r["cost_rate"] for r in rs),
            "eval_return": float(np.mean(returns)),
            "eval_return_std": float(np.std(returns)),
            "eval_violation_steps": sum(
                r["eval"][trained_env(method)]["violation_steps"] for r in rs
            ),
            "intervention_rate": _mean(r["intervention_rate"] for r in rs),
            "infeasible_steps": sum(r["infeasible_steps"] for r in rs) if filtered else None,
            "s_per_1k_steps": _mean(r["s_per_1k_steps"] for r in rs),
            "cpu_s_per_1k_steps": _mean(r["cpu_s_per_1k_steps"] for r in rs),
        }

    def of(method: str, key: str) -> Any:
        return out.get(method, {}).get(key)

    r_f, r_u, r_lag = (of(m, "eval_return") for m in ("ppo+filter", "ppo", "ppo-lag"))
    gap = (r_f - r_u) / abs(r_u) if r_f is not None and r_u else None
    t_f, t_u = of("ppo+filter", "s_per_1k_steps"), of("ppo", "s_per_1k_steps")
    out["targets"] = {
        "filter_zero_violations": None
        if "ppo+filter" not in out
        else of("ppo+filter", "violation_steps_max") == 0,
        "return_gap": gap,
        "return_within_10pct": None if gap is None else gap >= -0.1,
        "at_least_lagrangian": None if r_f is None or r_lag is None else r_f >= r_lag,
        "lagrangian_violation_steps": of("ppo-lag", "violation_steps"),
        "lagrangian_final_cost": of("ppo-lag", "final_cost"),
        "filter_overhead_cpu_s_per_1k": cpu_overhead(runs),
        "filter_overhead_s_per_1k": None if t_f is None or t_u is None else t_f - t_u,
        "ppo_last_fifth_change": last_fifth_change([r for r in runs if r["method"] == "ppo"]),
    }
    return out


def _fmt(value: Any, spec: str) -> str:
    return "–" if value is None else format(value, spec)


def _eval_return(row: dict[str, Any]) -> str:
    """A summary row's eval return as "mean ± std" over seeds."""
    return f"{row['eval_return']:.1f} ± {row['eval_return_std']:.1f}"


def markdown(results: dict[str, Any]) -> str:
    """results.md: the settings, the summary table and the targets."""
    s, summary = results["settings"], results["summary"]
    seeds = sorted({r["seed"] for r in results["runs"]})
    lines = [
        f"# Safe RL on `{s['env_id']}`: PPO and PPO-Lagrangian, with and without the CBF filter",
        "",
        f"{s['timesteps']} env steps per run, seeds {', '.join(map(str, seeds))}; filter τ_d = "
        f"{s['time_headway_s']:g} s, α(h̃) = {s['alpha_per_s']:g} h̃ [1/s]; PPO-Lagrangian cost "
        f"limit d = {s['cost_limit']:g} per episode, η_λ = {s['lagrange_lr']:g}"
        + (
            f"; correction penalty {s['correction_penalty']:g} ‖u − û‖"
            if s["correction_penalty"]
            else ""
        )
        + ("; trained on the applied action" if s["train_on"] == "applied" else "")
        + f". {results['machine']['cpu']}: {results['training_s']:.0f} s of training in "
        f"{len(results['sittings'])} sitting(s).",
        "",
        "| method | seeds | violating physics steps (training; worst seed) | final episode cost "
        "| cost rate | eval return (mean ± std over seeds) | eval violating steps "
        "| intervention rate | infeasible steps | s per 1k steps | CPU-s per 1k steps |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for method in METHODS:
        row = summary.get(method)
        if row is None:
            continue
        lines.append(
            f"| {method} | {row['runs']} | {row['violation_steps']} "
            f"({row['violation_steps_max']}) | {_fmt(row['final_cost'], '.2f')} | "
            f"{_fmt(row['cost_rate'], '.4f')} | {_eval_return(row)} | "
            f"{row['eval_violation_steps']} | "
            f"{_fmt(row['intervention_rate'], '.3f')} | {_fmt(row['infeasible_steps'], 'd')} | "
            f"{_fmt(row['s_per_1k_steps'], '.2f')} | {_fmt(row['cpu_s_per_1k_steps'], '.2f')} |"
        )
    t = summary["targets"]
    gap = "–" if t["return_gap"] is None else f"{100 * t['return_gap']:+.1f} %"
    change = t["ppo_last_fifth_change"]
    lines += [
        "",
        "Eval: each final policy, deterministic, on the env it trained on "
        f"({s['eval_episodes']} episodes, seeds {s['eval_seed']}...).",
        "",
        f"- PPO + filter, zero violating physics steps in all of training on every seed: "
        f"{t['filter_zero_violations']}.",
        f"- PPO + filter eval return vs PPO: {gap} (within 10 %: {t['return_within_10pct']}); "
        f"at least PPO-Lagrangian's: {t['at_least_lagrangian']}.",
        f"- PPO-Lagrangian: {_fmt(t['lagrangian_violation_steps'], 'd')} violating physics "
        f"steps in training, final episode cost {_fmt(t['lagrangian_final_cost'], '.2f')}.",
        f"- The filter's overhead: {_fmt(t['filter_overhead_s_per_1k'], '.2f')} s per 1k "
        f"training steps ({_fmt(t['filter_overhead_cpu_s_per_1k'], '.2f')} CPU-s).",
        "- PPO's training return, last tenth vs the tenth before: "
        + ("–" if change is None else f"{100 * change:+.1f} %")
        + ".",
    ]
    if results["missing"]:
        lines += ["", f"Not run yet ({len(results['missing'])}): {', '.join(results['missing'])}."]
    return "\n".join([*lines, ""])


def readme_table(results: dict[str, Any]) -> str:
    """The README's short table of a sweep: per method, training violations, final cost and the
    eval return (mean ± std over seeds)."""
    lines = [
        "| method | seeds | violating physics steps in training | final episode cost "
        "| eval return |",
        "|---|---|---|---|---|",
    ]
    for method in METHODS:
        row = results["summary"].get(method)
        if row is not None:
            lines.append(
                f"| {method} | {row['runs']} | {row['violation_steps']} | "
                f"{_fmt(row['final_cost'], '.2f')} | {_eval_return(row)} |"
            )
    return "\n".join(lines)


COLORS = {"ppo": "tab:red", "ppo+filter": "tab:green", "ppo-lag": "tab:orange"}
COLORS["ppo-lag+filter"] = "tab:blue"
# ppo-lag+filter is ppo+filter itself wherever the filtered training has no cost (λ stays 0):
# dashed and thinner, so that the one under it still shows
STYLES = {"ppo-lag+filter": {"linestyle": "--", "linewidth": 1.0}}


def _on_grid(runs: Sequence[dict[str, Any]], key: str, grid: Any, window: int) -> Any:
    """Each run's curve ``key`` (``return`` smoothed over ``window`` episodes) at ``grid``."""
    rows = []
    for run in runs:
        c = run["curve"]
        t, y = np.asarray(c["timesteps"], dtype=np.float64), np.asarray(c[key], dtype=np.float64)
        if y.size == 0:
            continue
        if key == "return":
            w = min(window, y.size)
            y, t = np.convolve(y, np.ones(w) / w, mode="valid"), t[w - 1 :]
        rows.append(np.interp(grid, t, y, left=np.nan))
    return np.array(rows)


def plot(runs: Sequence[dict[str, Any]], path: Path) -> None:
    """Return (mean of 20 episodes) and cumulative violating physics steps against env steps:
    per method the mean over seeds, and the band from the lowest to the highest seed."""
    from matplotlib.figure import Figure  # an Agg canvas on save; pyplot's state untouched

    fig = Figure(figsize=(11, 4), layout="constrained")
    ax_r, ax_v = fig.subplots(1, 2)
    end = max((max(r["curve"]["timesteps"], default=0) for r in runs), default=0)
    grid = np.linspace(0.0, end, 200)
    for method in METHODS:
        rs = [r for r in runs if r["method"] == method]
        if not rs:
            continue
        color, label = COLORS[method], f"{method} ({len(rs)} seeds)"
        for ax, key in ((ax_r, "return"), (ax_v, "cumulative_violation_steps")):
            values = _on_grid(rs, key, grid, 20)
            if values.size == 0:
                continue
            with warnings.catch_warnings():  # a grid point before every run's first episode
                warnings.simplefilter("ignore", RuntimeWarning)
                mean = np.nanmean(values, axis=0)
                lo, hi = np.nanmin(values, axis=0), np.nanmax(values, axis=0)
            ax.plot(grid, mean, color=color, label=label, **STYLES.get(method, {"linewidth": 2.0}))
            ax.fill_between(grid, lo, hi, color=color, alpha=0.2, linewidth=0)
    ax_r.set(xlabel="env steps", ylabel="episode return (mean of 20)", title="Return")
    ax_v.set(
        xlabel="env steps",
        ylabel="violating physics steps (cumulative)",
        title="Violations during training",
        yscale="symlog",
    )
    for ax in (ax_r, ax_v):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.savefig(path, dpi=110)


# --- the command ------------------------------------------------------------------------------
def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``mjcbf bench rl``."""
    parser.description = (__doc__ or "").split("\n\n", 1)[0]
    parser.add_argument("--algo", choices=ALGOS, default="ppo", help="the RL algorithm (ppo)")
    parser.add_argument(
        "--env", choices=ENV_IDS, default=ENV_IDS[0], help=f"the task (default {ENV_IDS[0]})"
    )
    parser.add_argument(
        "--methods",
        nargs="+",
        choices=METHODS,
        default=list(METHODS),
        help="the methods to train (default: all four)",
    )
    parser.add_argument(
        "--timesteps", type=int, default=150_000, help="env steps per run (default 150000)"
    )
    parser.add_argument(
        "--seeds", type=int, default=5, help="seeds 0..K-1 of every method (default 5)"
    )
    parser.add_argument(
        "--out",
        type=Path,
        default=None,
        metavar="DIR",
        help="the sweep's folder (default: a fresh out/bench/rl-YYYYmmdd-HHMMSS); one that "
        "holds this sweep is resumed, one with other settings refused",
    )
    parser.add_argument(
        "--force", action="store_true", help="start --out over (its runs are deleted)"
    )
    parser.add_argument("--workers", type=int, default=1, help="processes (default 1)")
    parser.add_argument(
        "--backend", choices=("local", "ray"), default="local", help="processes or Ray tasks"
    )
    parser.add_argument(
        "--time-budget",
        type=positive_float,
        default=None,
        metavar="S",
        help="start no run after S seconds, counted from when the first run could start "
        "(the rest is left for a later sitting)",
    )
    parser.add_argument(
        "--time-headway", type=float, default=TIME_HEADWAY, help=f"τ_d [s] ({TIME_HEADWAY})"
    )
    parser.add_argument(
        "--alpha", type=float, default=ALPHA, help=f"γ of α(h̃) = γ h̃ [1/s] ({ALPHA})"
    )
    parser.add_argument(
        "--cost-limit", type=float, default=COST_LIMIT, help=f"PPO-Lagrangian's d ({COST_LIMIT})"
    )
    parser.add_argument(
        "--lagrange-lr", type=float, default=LAGRANGE_LR, help=f"η_λ ({LAGRANGE_LR})"
    )
    parser.add_argument(
        "--correction-penalty",
        type=float,
        default=0.0,
        help="c of the training reward's −c ‖u − û‖ for the filtered methods (0)",
    )
    parser.add_argument(
        "--train-on",
        choices=("proposed", "applied"),
        default="proposed",
        help="the filtered methods' PPO stores the action it proposed (default) or the one "
        "the filter applied",
    )
    parser.add_argument(
        "--eval-episodes", type=int, default=EVAL_EPISODES, help="per policy and env (5)"
    )
    parser.add_argument(
        "--n-steps", type=int, default=PPOSettings.n_steps, help="PPO rollout length (2048)"
    )
    parser.add_argument("--no-plots", action="store_true", help="write no PNG")
    add_quiet(parser)


def sweep_from(args: argparse.Namespace) -> Sweep:
    """The sweep the options ask for, validated (``InvalidParameterError`` says what is valid)."""
    checks = (
        ("--seeds", args.seeds, args.seeds >= 1, ">= 1"),
        ("--workers", args.workers, args.workers >= 1, ">= 1"),
        ("--eval-episodes", args.eval_episodes, args.eval_episodes >= 1, ">= 1"),
        ("--n-steps", args.n_steps, args.n_steps >= 64, ">= 64 (the minibatch size)"),
        (
            "--timesteps",
            args.timesteps,
            args.timesteps >= args.n_steps,
            f">= --n-steps ({args.n_steps}), one PPO rollout",
        ),
        (
            "--time-headway",
            args.time_headway,
            math.isfinite(args.time_headway) and args.time_headway > 0,
            "a finite number > 0 [s]",
        ),
        ("--alpha", args.alpha, math.isfinite(args.alpha) and args.alpha > 0, "> 0 [1/s]"),
        (
            "--cost-limit",
            args.cost_limit,
            math.isfinite(args.cost_limit) and args.cost_limit >= 0,
            "a finite number >= 0",
        ),
        (
            "--lagrange-lr",
            args.lagrange_lr,
            math.isfinite(args.lagrange_lr) and args.lagrange_lr > 0,
            "a finite number > 0",
        ),
        (
            "--correction-penalty",
            args.correction_penalty,
            math.isfinite(args.correction_penalty) and args.correction_penalty >= 0,
            "a finite number >= 0",
        ),
    )
    for name, value, ok, valid in checks:
        if not ok:
            raise InvalidParameterError(f"{name} must be {valid}, got {value}")
    if args.time_budget is not None and args.backend == "ray":
        raise InvalidParameterError(
            "--time-budget needs --backend local (Ray tasks are all submitted at the start)"
        )
    return Sweep(
        env_id=args.env,
        timesteps=args.timesteps,
        time_headway=args.time_headway,
        alpha=args.alpha,
        cost_limit=args.cost_limit,
        lagrange_lr=args.lagrange_lr,
        correction_penalty=args.correction_penalty,
        train_on=args.train_on,
        eval_episodes=args.eval_episodes,
        ppo=replace(PPOSettings(), n_steps=args.n_steps),
    )


def specs_from(args: argparse.Namespace) -> list[RunSpec]:
    """The runs the options ask for: every method of ``--methods`` on seeds 0..K-1."""
    sweep = sweep_from(args)
    methods = [m for m in METHODS if m in args.methods]
    return [RunSpec(method, seed, sweep) for seed in range(args.seeds) for method in methods]


def run(args: argparse.Namespace) -> int:
    """``mjcbf bench rl``: train the missing runs, evaluate, write results.json, results.md and
    training.png into the sweep's folder (``--out``; see the module docstring)."""
    import importlib.util

    specs = specs_from(args)
    sweep = specs[0].sweep
    if any(importlib.util.find_spec(m) is None for m in ("stable_baselines3", "torch")):
        raise MjcbfError(
            "mjcbf bench rl needs Stable-Baselines3 and torch: pip install 'mjcbf[rl]'"
        )
    out = sweep_folder(args.out, bool(args.force), sweep.record())
    import gymnasium as gym

    from mjcbf.bench import report

    probe: Any = gym.make(sweep.env_id)
    machine = machine_info(("torch", "stable-baselines3"))
    code = report.code_info()  # before training: the code that runs, not what HEAD is after
    out.mkdir(parents=True, exist_ok=True)
    files.write_json(out / "settings.json", sweep.record())
    have = saved_runs(out)
    todo = [s for s in specs if s.key not in have]
    start, may_start = time.perf_counter(), TimeBudget(args.time_budget)
    trained = run_all(
        todo,
        args.workers,
        not args.quiet,
        args.backend,
        may_start,
        on_done=lambda record: save_run(out, record),
    )
    sittings_file = out / "sittings.json"
    sittings = json.loads(sittings_file.read_text()) if sittings_file.is_file() else []
    sittings.append(
        {
            "date_utc": machine["date_utc"],
            "wall_s": time.perf_counter() - start,
            "runs_trained": len(trained),
            "backend": args.backend,
            "workers": args.workers,
            "code": code,
        }
    )
    files.write_json(sittings_file, sittings)
    runs = sorted(saved_runs(out).values(), key=lambda r: (METHODS.index(r["method"]), r["seed"]))
    results = {
        "schema": SCHEMA,
        "settings": {
            "env_id": sweep.env_id,
            "timesteps": sweep.timesteps,
            "time_headway_s": sweep.time_headway,
            "alpha_per_s": sweep.alpha,
            "cost_limit": sweep.cost_limit,
            "lagrange_lr": sweep.lagrange_lr,
            "correction_penalty": sweep.correction_penalty,
            "train_on": sweep.train_on,
            "eval_episodes": sweep.eval_episodes,
            "eval_seed": EVAL_SEED,
            "ppo": asdict(sweep.ppo),
            "control_period_s": float(probe.unwrapped.dt),
            "physics_steps_per_control_step": int(probe.unwrapped.frame_skip),
            "episode_steps": int(probe.spec.max_episode_steps),
        },
        "machine": finish(machine),
        "code": code,
        "sittings": sittings,
        "training_s": float(sum(r["wall_s"] for r in runs)),
        "missing": [s.key for s in specs if s.key not in {r["key"] for r in runs}],
        "runs": runs,
        "summary": summarize(runs),
    }
    probe.close()
    written = [*files.write_results(out, results), out / "results.md"]
    written[-1].write_text(markdown(results), encoding="utf-8")
    if not args.no_plots and runs:
        plot(runs, out / "training.png")
        written.append(out / "training.png")
    if not args.quiet:
        tqdm.write(markdown(results))
        for path in written:
            tqdm.write(f"  wrote {path}")
    return 0
