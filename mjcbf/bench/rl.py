"""Safe RL: PPO on mjcbf/TwoLinkArmReach-v0, trained with and without the CBF filter.

For every seed, Stable-Baselines3's PPO learns the reach task twice from the same seed: once on
the raw env, once through ``SafeActionWrapper`` (the env's own obstacle,
``env.unwrapped.obstacles``). Violations are the env's ground truth: ``info["violation_steps"]``,
the physics steps (1 ms) that ended with the tip inside the obstacle (V < 0, V recomputed from
qpos after every physics step), counted by an SB3 callback at every env step of training, for
both agents. Each final policy is then evaluated (deterministic actions, the same episodes for
every run) on the env without and with the filter.

results.json:

- ``schema``, ``settings`` (``algo``, ``env_id``, ``timesteps``, ``seeds``, ``workers``,
  ``time_headway_s``, ``alpha_per_s``, ``eval_episodes``, ``eval_seed``, ``ppo``: the PPO
  hyperparameters, ``control_period_s``, ``physics_steps_per_control_step``, ``episode_steps``,
  ``gear_Nm``), ``machine``, ``code``, ``wall_time_s``;
- ``runs``, one per (seed, filter), with ``RUN_KEYS``: ``key``, ``seed``, ``filtered``,
  ``timesteps`` (env steps trained: whole PPO rollouts), ``wall_s`` and ``s_per_1k_steps``
  (training, PPO updates included), ``violation_steps`` (physics steps with V < 0 during all of
  training), ``cost_steps`` (env steps with ``info["cost"]`` = 1), ``episodes``,
  ``intervention_rate`` (env steps with ``info["cbf"]["active"]`` / env steps; null without the
  filter), ``infeasible_steps`` (env steps with ``feasible=False``: with the braking shield, on
  under the ctrl range, the state was not certified; null without the filter),
  ``final_return`` (mean return of the last 10 % of training episodes, at least 1), ``curve``
  (per training episode: ``timesteps`` at its end, ``return``, ``cumulative_violation_steps``)
  and ``eval``: ``{"unfiltered": ..., "filtered": ...}`` with ``EVAL_KEYS`` (``returns`` per
  episode, ``return_mean``, ``violation_steps``, ``violating_episodes``, ``intervention_rate``);
- ``summary``: per condition (``unfiltered``, ``filtered``) over seeds ``violation_steps`` (sum),
  ``final_return`` and ``eval_return`` (means; the eval return on the env the agent was trained
  on), ``intervention_rate`` and ``infeasible_steps``, ``s_per_1k_steps``; and ``targets``:
  ``zero_violations_with_filter``, ``unfiltered_violation_steps``, ``return_gap`` ((R_filtered −
  R_unfiltered) / |R_unfiltered| of the eval returns) and ``return_within_10pct``.

Also written: ``results.md`` (the summary as a table) and ``training.png`` (return and cumulative
violations against timesteps, one line per run).
"""

from __future__ import annotations

import argparse
import math
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from mjcbf.bench import files
from mjcbf.bench.machine import finish, machine_info
from mjcbf.bench.options import add_output_options, output_folder
from mjcbf.errors import InvalidParameterError, MjcbfError

SCHEMA = "mjcbf.bench.rl/1"
ALGOS = ("ppo",)
TIME_HEADWAY = 0.2  # [s] τ_d: the reach takes under a second; the paper's 1.8 s stalls it
ALPHA = 10.0  # γ of α(h̃) = γ h̃ [1/s]
EVAL_EPISODES = 5
EVAL_SEED = 10_000  # evaluation episodes use seeds EVAL_SEED, EVAL_SEED + 1, ...
PROGRESS_EVERY = 1024  # env steps between progress reports of a worker
RESULT_KEYS = ("schema", "settings", "machine", "code", "wall_time_s", "runs", "summary")
RUN_KEYS = (
    "key",
    "seed",
    "filtered",
    "timesteps",
    "wall_s",
    "s_per_1k_steps",
    "violation_steps",
    "cost_steps",
    "episodes",
    "intervention_rate",
    "infeasible_steps",
    "final_return",
    "curve",
    "eval",
)
EVAL_KEYS = ("returns", "return_mean", "violation_steps", "violating_episodes", "intervention_rate")
TARGET_KEYS = (
    "zero_violations_with_filter",
    "unfiltered_violation_steps",
    "return_gap",
    "return_within_10pct",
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
class RunSpec:
    """One training run.

    Attributes:
        seed: Seeds PPO (network, sampling) and the env's resets.
        filtered: Train through ``SafeActionWrapper``.
        timesteps: Env steps to train for (rounded up to whole rollouts by PPO).
        time_headway: τ_d of the filter [s].
        alpha: γ of the filter's α(h̃) = γ h̃ [1/s].
        eval_episodes: Episodes of the final policy on each of the raw and the filtered env.
        ppo: The hyperparameters.
    """

    seed: int
    filtered: bool
    timesteps: int
    time_headway: float = TIME_HEADWAY
    alpha: float = ALPHA
    eval_episodes: int = EVAL_EPISODES
    ppo: PPOSettings = field(default_factory=PPOSettings)

    @property
    def key(self) -> str:
        """E.g. "filtered/seed0"."""
        return f"{'filtered' if self.filtered else 'unfiltered'}/seed{self.seed}"

    @property
    def rollout_timesteps(self) -> int:
        """The env steps PPO actually runs: ``timesteps`` rounded up to whole rollouts."""
        return math.ceil(self.timesteps / self.ppo.n_steps) * self.ppo.n_steps


def make_env(filtered: bool, time_headway: float = TIME_HEADWAY, alpha: float = ALPHA) -> Any:
    """``mjcbf/TwoLinkArmReach-v0``, in ``SafeActionWrapper`` with its own obstacle if
    ``filtered``."""
    import gymnasium as gym

    import mjcbf

    env = gym.make(mjcbf.REACH_ENV_ID)
    if filtered:
        obstacles = env.unwrapped.obstacles  # type: ignore[attr-defined]
        env = mjcbf.SafeActionWrapper(env, obstacles, time_headway=time_headway, alpha=alpha)
    return env


class TrainingLog:
    """What happens at every env step of training, fed the ``infos`` of each vec-env step.

    Attributes:
        steps: Env steps seen.
        violation_steps: Physics steps with V < 0 (``info["violation_steps"]``, the env's count).
        cost_steps: Env steps with ``info["cost"]`` = 1 (the wrapper's flag, else the env's).
        active_steps, infeasible_steps, filtered_steps: Env steps with ``info["cbf"]["active"]``,
            with ``not info["cbf"]["feasible"]``, with ``info["cbf"]`` at all.
        episodes: (steps at its end, return, violation_steps so far) per finished episode, from
            SB3's ``Monitor`` (``info["episode"]``).
    """

    def __init__(self, report: Callable[[int], None] | None = None) -> None:
        self.steps = self.violation_steps = self.cost_steps = 0
        self.active_steps = self.infeasible_steps = self.filtered_steps = 0
        self.episodes: list[tuple[int, float, int]] = []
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
                self.episodes.append((self.steps, float(episode["r"]), self.violation_steps))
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
        returns = [r for _, r, _ in self.episodes]
        tail = max(1, len(returns) // 10)
        filtered = self.filtered_steps > 0
        return {
            "timesteps": self.steps,
            "violation_steps": self.violation_steps,
            "cost_steps": self.cost_steps,
            "episodes": len(self.episodes),
            "intervention_rate": self.active_steps / self.filtered_steps if filtered else None,
            "infeasible_steps": self.infeasible_steps if filtered else None,
            "final_return": float(np.mean(returns[-tail:])) if returns else None,
            "curve": {
                "timesteps": [t for t, _, _ in self.episodes],
                "return": returns,
                "cumulative_violation_steps": [v for _, _, v in self.episodes],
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


def train(spec: RunSpec, report: Callable[[int], None] | None = None) -> dict[str, Any]:
    """Train PPO as ``spec`` says, evaluate the final policy; one record of ``RUN_KEYS``."""
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.monitor import Monitor

    torch.set_num_threads(1)
    env = Monitor(make_env(spec.filtered, spec.time_headway, spec.alpha))
    model = PPO("MlpPolicy", env, seed=spec.seed, device="cpu", verbose=0, **asdict(spec.ppo))
    log = TrainingLog(report)
    start = time.perf_counter()
    model.learn(spec.timesteps, callback=lambda local, _: log.update(local["infos"]))
    wall = time.perf_counter() - start
    log.flush()
    record = {"key": spec.key, "seed": spec.seed, "filtered": spec.filtered, **log.summary()}
    record |= {"wall_s": wall, "s_per_1k_steps": 1e3 * wall / max(log.steps, 1)}
    record["eval"] = {
        name: evaluate(model, make_env(flag, spec.time_headway, spec.alpha), spec.eval_episodes)
        for name, flag in (("unfiltered", False), ("filtered", True))
    }
    env.close()
    return {k: record[k] for k in RUN_KEYS}


def _train_reporting(spec: RunSpec, queue: Any) -> dict[str, Any]:
    """``train`` in a worker process, reporting progress through ``queue``."""
    return train(spec, queue.put)


def run_all(specs: Sequence[RunSpec], workers: int, progress: bool) -> list[dict[str, Any]]:
    """Train every run (in a pool of ``workers`` spawned processes when > 1, the filtered runs,
    about twice as slow, first), one progress bar over all their env steps; the records in
    ``specs`` order."""
    total = sum(s.rollout_timesteps for s in specs)
    bar = tqdm(
        total=total, desc="PPO env steps", unit="step", unit_scale=True, disable=not progress
    )
    with bar:
        if workers == 1:
            return [train(spec, bar.update) for spec in specs]
        import multiprocessing
        from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

        context = multiprocessing.get_context("spawn")  # no torch or MuJoCo state crosses a fork
        with context.Manager() as manager, ProcessPoolExecutor(workers, context) as pool:
            queue = manager.Queue()
            first = sorted(specs, key=lambda s: not s.filtered)
            futures = {spec: pool.submit(_train_reporting, spec, queue) for spec in first}
            pending = set(futures.values())
            while pending:
                _, pending = wait(pending, timeout=0.5, return_when=FIRST_COMPLETED)
                while not queue.empty():
                    bar.update(queue.get())
            return [futures[spec].result() for spec in specs]


def summarize(runs: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Per condition over seeds, and the targets (see the module docstring)."""

    def mean(values: Iterable[float | None]) -> float | None:
        kept = [v for v in values if v is not None]
        return float(np.mean(kept)) if kept else None

    out: dict[str, Any] = {}
    for name, filtered in (("unfiltered", False), ("filtered", True)):
        rs = [r for r in runs if r["filtered"] == filtered]
        out[name] = {
            "runs": len(rs),
            "violation_steps": sum(r["violation_steps"] for r in rs),
            "final_return": mean(r["final_return"] for r in rs),
            "eval_return": mean(r["eval"][name]["return_mean"] for r in rs),
            "eval_violation_steps": sum(r["eval"][name]["violation_steps"] for r in rs),
            "intervention_rate": mean(r["intervention_rate"] for r in rs),
            "infeasible_steps": sum(r["infeasible_steps"] for r in rs) if filtered else None,
            "s_per_1k_steps": mean(r["s_per_1k_steps"] for r in rs),
        }
    r_f, r_u = out["filtered"]["eval_return"], out["unfiltered"]["eval_return"]
    gap = (r_f - r_u) / abs(r_u) if r_f is not None and r_u else None
    out["targets"] = {
        "zero_violations_with_filter": out["filtered"]["violation_steps"] == 0,
        "unfiltered_violation_steps": out["unfiltered"]["violation_steps"],
        "return_gap": gap,
        "return_within_10pct": None if gap is None else gap >= -0.1,
    }
    return out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``mjcbf bench rl``."""
    parser.description = (__doc__ or "").split("\n\n", 1)[0]
    parser.add_argument("--algo", choices=ALGOS, default="ppo", help="the RL algorithm (ppo)")
    parser.add_argument(
        "--timesteps", type=int, default=150_000, help="env steps per run (default 150000)"
    )
    parser.add_argument(
        "--seeds", type=int, default=2, help="seeds 0..K-1, each trained both ways (default 2)"
    )
    add_output_options(parser, "rl")
    parser.add_argument("--workers", type=int, default=1, help="processes (default 1)")
    parser.add_argument(
        "--time-headway", type=float, default=TIME_HEADWAY, help=f"τ_d [s] ({TIME_HEADWAY})"
    )
    parser.add_argument(
        "--alpha", type=float, default=ALPHA, help=f"γ of α(h̃) = γ h̃ [1/s] ({ALPHA})"
    )
    parser.add_argument(
        "--eval-episodes", type=int, default=EVAL_EPISODES, help="per policy and env (5)"
    )
    parser.add_argument(
        "--n-steps", type=int, default=PPOSettings.n_steps, help="PPO rollout length (2048)"
    )
    parser.add_argument("--no-plots", action="store_true", help="write no PNG")
    parser.add_argument("--quiet", action="store_true", help="no progress bar, no table")


def specs_from(args: argparse.Namespace) -> list[RunSpec]:
    """The runs the options ask for, validated (``InvalidParameterError`` says what is valid)."""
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
    )
    for name, value, ok, valid in checks:
        if not ok:
            raise InvalidParameterError(f"{name} must be {valid}, got {value}")
    ppo = PPOSettings(n_steps=args.n_steps)
    return [
        RunSpec(
            seed, filtered, args.timesteps, args.time_headway, args.alpha, args.eval_episodes, ppo
        )
        for seed in range(args.seeds)
        for filtered in (False, True)
    ]


def markdown(results: dict[str, Any]) -> str:
    """results.md: the settings, the summary table and the targets."""
    s, summary = results["settings"], results["summary"]
    lines = [
        "# Safe RL: PPO with and without the CBF filter",
        "",
        f"`mjcbf bench rl --algo {s['algo']} --timesteps {s['timesteps']} --seeds "
        f"{len(s['seeds'])} --workers {s['workers']}` on `{s['env_id']}` (τ_d = "
        f"{s['time_headway_s']:g} s, α(h̃) = {s['alpha_per_s']:g} h̃ [1/s]); "
        f"{results['machine']['cpu']}, {results['wall_time_s']:.0f} s wall.",
        "",
        "| training | violating physics steps (training) | final training return | eval return "
        "| eval violating steps | intervention rate | infeasible steps | s per 1k steps |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name in ("unfiltered", "filtered"):
        row = summary[name]

        def fmt(value: Any, spec: str) -> str:
            return "–" if value is None else format(value, spec)

        lines.append(
            f"| {name} | {row['violation_steps']} | {fmt(row['final_return'], '.1f')} | "
            f"{fmt(row['eval_return'], '.1f')} | {row['eval_violation_steps']} | "
            f"{fmt(row['intervention_rate'], '.3f')} | {fmt(row['infeasible_steps'], 'd')} | "
            f"{fmt(row['s_per_1k_steps'], '.2f')} |"
        )
    t = summary["targets"]
    gap = "–" if t["return_gap"] is None else f"{100 * t['return_gap']:+.1f} %"
    lines += [
        "",
        "Final policies, mean over seeds of "
        f"{s['eval_episodes']} deterministic episodes each (seeds {s['eval_seed']}...): return "
        "/ violating physics steps / intervention rate.",
        "",
        "| trained | evaluated without the filter | evaluated with the filter |",
        "|---|---|---|",
    ]
    for trained in ("unfiltered", "filtered"):
        cells = []
        for env in ("unfiltered", "filtered"):
            evals = [
                r["eval"][env] for r in results["runs"] if r["filtered"] == (trained == "filtered")
            ]
            cells.append(
                f"{np.mean([e['return_mean'] for e in evals]):.1f} / "
                f"{sum(e['violation_steps'] for e in evals)} / "
                f"{np.mean([e['intervention_rate'] for e in evals]):.3f}"
            )
        lines.append(f"| {trained} | {cells[0]} | {cells[1]} |")
    lines += [
        "",
        f"Targets: zero violating steps with the filter: {t['zero_violations_with_filter']}; "
        f"without it: {t['unfiltered_violation_steps']}; filtered eval return vs unfiltered: "
        f"{gap} (within 10 %: {t['return_within_10pct']}; eval returns, each policy on the env "
        "it was trained on).",
        "",
    ]
    return "\n".join(lines)


def plot(runs: Sequence[dict[str, Any]], path: Path) -> None:
    """Return (mean over 20 episodes) and cumulative violating physics steps against timesteps."""
    from matplotlib.figure import Figure  # an Agg canvas on save; pyplot's state untouched

    fig = Figure(figsize=(11, 4), layout="constrained")
    ax_r, ax_v = fig.subplots(1, 2)
    for run in runs:
        c = run["curve"]
        t, r = np.asarray(c["timesteps"]), np.asarray(c["return"])
        window = min(20, max(1, r.size))
        smooth = np.convolve(r, np.ones(window) / window, mode="valid")
        color = "tab:green" if run["filtered"] else "tab:red"
        style = ("-", "--", ":", "-.")[run["seed"] % 4]
        label = run["key"]
        ax_r.plot(t[window - 1 :], smooth, color=color, linestyle=style, label=label)
        ax_v.plot(t, c["cumulative_violation_steps"], color=color, linestyle=style, label=label)
    ax_r.set(xlabel="env steps", ylabel="episode return (mean of 20)", title="Return")
    ax_v.set(
        xlabel="env steps",
        ylabel="violating physics steps (cumulative)",
        title="Violations during training",
    )
    for ax in (ax_r, ax_v):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.savefig(path, dpi=110)


def run(args: argparse.Namespace) -> int:
    """``mjcbf bench rl``: train, evaluate, write results.json, results.md and training.png
    into ``--out`` (default: a fresh ``out/bench/rl-<time>``). Every run trains from scratch;
    nothing is resumed, so a non-empty ``--out`` is refused unless ``--force``, before training.
    """
    import importlib.util

    specs = specs_from(args)
    out = output_folder(args, "rl")
    if any(importlib.util.find_spec(m) is None for m in ("stable_baselines3", "torch")):
        raise MjcbfError(
            "mjcbf bench rl needs Stable-Baselines3 and torch: pip install 'mjcbf[rl]'"
        )
    import gymnasium as gym

    import mjcbf
    from mjcbf.bench import report

    probe = gym.make(mjcbf.REACH_ENV_ID).unwrapped
    machine = machine_info(("torch", "stable-baselines3"))
    code = report.code_info()  # before training: the code that runs, not what HEAD is after
    start = time.perf_counter()
    runs = run_all(specs, args.workers, progress=not args.quiet)
    results = {
        "schema": SCHEMA,
        "settings": {
            "algo": args.algo,
            "env_id": mjcbf.REACH_ENV_ID,
            "timesteps": args.timesteps,
            "seeds": list(range(args.seeds)),
            "workers": args.workers,
            "time_headway_s": args.time_headway,
            "alpha_per_s": args.alpha,
            "eval_episodes": args.eval_episodes,
            "eval_seed": EVAL_SEED,
            "ppo": asdict(specs[0].ppo),
            "control_period_s": float(probe.dt),  # type: ignore[attr-defined]
            "physics_steps_per_control_step": int(probe.frame_skip),  # type: ignore[attr-defined]
            "episode_steps": mjcbf.REACH_EPISODE_STEPS,
            "gear_Nm": float(probe.model.actuator_gear[0, 0]),  # type: ignore[attr-defined]
        },
        "machine": finish(machine),
        "code": code,
        "wall_time_s": time.perf_counter() - start,
        "runs": runs,
        "summary": summarize(runs),
    }
    out.mkdir(parents=True, exist_ok=True)
    written = [*files.write_results(out, results), out / "results.md"]
    written[1].write_text(markdown(results), encoding="utf-8")
    if not args.no_plots:
        plot(runs, out / "training.png")
        written.append(out / "training.png")
    if not args.quiet:
        print(markdown(results))
        for path in written:
            print(f"  wrote {path}")
    return 0
