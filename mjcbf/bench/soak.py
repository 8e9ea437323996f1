"""Soak: ``mjcbf bench soak``: a long run of the wrapper for memory growth and violations.

``--steps`` wrapped steps (default 10⁶), split between ``mjcbf/TwoLinkArm-v0`` (the paper's arm,
its point ``end_effector`` against the env's sphere, τ_d = 1.8 s, α = 1/s: the values its resets
are drawn for) and ``mjcbf/Arm7-v0`` (the whole body: ``robot=Subtree("link1")`` against
``Geom("obstacle")``, a box moved at every reset, τ_d = 0.2 s, α = 10/s, as in
``mjcbf bench violations --suite wholebody``), ``--arm7-fraction`` of them on Arm7:

- one ``SafeActionWrapper(gym.make(env_id), ...)`` per env for the whole run, with its defaults
  (sampled-data CBF and the braking shield under the ctrl range); ``info["cost"]`` of the
  wrapper is 1.0 when V < 0 after any physics step of the env step (V recomputed from qpos: by
  ``mj_geomDistance`` on Arm7, by the point–sphere kernel on the arm);
- the two envs take turns, one episode at a time, the one with the smaller share of its steps
  done first, so that both warm up together; episode e of an env is reset with fresh seeds (from
  ``np.random.SeedSequence(seed, spawn_key=(env, e, 0, try))``) until ``certify()`` says the start
  is in the braking shield's certified set, then runs ``--episode-steps`` wrapped steps (at most
  the env's registered episode: 100 on Arm7) under the policy ``random`` (even e: ctrl uniform in
  the action space, each held 0.1 s) or ``adversarial`` (odd e: ``mjcbf.policies``, into the
  obstacle);
- after every ``--render-every``-th episode of an env (the first included), a renderer is made,
  draws a few frames and is closed: alternately a ``mujoco.Renderer`` on the wrapped env's model
  and data, and a fresh ``gym.make(env_id, render_mode="rgb_array")`` env, reset, rendered and
  closed;
- the resident set size (``VmRSS`` of ``/proc/self/status``) is read every ``--rss-every`` wrapped
  steps; "after warm-up" is its value once the first 10 % of the steps are done, "growth" is
  (end − after warm-up) / after warm-up. Every large buffer of the benchmark (the step times)
  is allocated and written before the first step, so that it is in both numbers.

Per wrapped step (``env.step`` of the wrapper, timed with ``time.perf_counter_ns``; the policy and
the bookkeeping are outside the timed part) it counts the violating steps (``info["cost"]`` ≠ 0:
V < 0 after a physics step, NaN counted too), the env's own violating physics steps (the sum of
``info["violation_steps"]``, which both envs report), the infeasible steps
(``info["cbf"]["feasible"]`` false), the filter's active steps and the steps where the braking
shield moved the answer (``info["shield"]["weight"]`` > 0), and the env's V after the step
(``info["V"]``). It passes when there is no violating step or physics step and the RSS grew by at
most 5 % after warm-up (exit status 0, else 1).
"""

from __future__ import annotations

import argparse
import csv
import gc
import math
import shlex
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, cast

import gymnasium as gym
import mujoco
import numpy as np
from numpy.typing import NDArray

from mjcbf.bench.files import write_json
from mjcbf.bench.machine import describe, finish, machine_info
from mjcbf.bench.options import (
    add_output_options,
    add_quiet,
    nonnegative_int,
    output_folder,
    positive_int,
)
from mjcbf.bench.report import code_info, fmt, percentile_us, table
from mjcbf.errors import InvalidParameterError, MjcbfError
from mjcbf.policies import Policy, adversarial_policy, random_policy
from mjcbf.safety.geometry import Geom, Subtree, resolve_robot
from mjcbf.safety.wrapper import SafeActionWrapper

SCHEMA = "mjcbf.bench.soak/1"
DEFAULT_STEPS = 1_000_000
DEFAULT_ARM7_FRACTION = 0.2
DEFAULT_EPISODE_STEPS = 2000  # the arm's episode (2 s at 1 ms); Arm7 stops at its own 100
DEFAULT_RENDER_EVERY = 10  # episodes of an env
WARMUP_FRACTION = 0.1
RSS_GROWTH_LIMIT_PCT = 5.0
RSS_SAMPLES = 1000  # --rss-every's default: steps / RSS_SAMPLES
RENDER_FRAMES = 3
RENDER_HEIGHT, RENDER_WIDTH = 240, 320
RENDERER_KINDS = ("mujoco.Renderer", "env rgb_array")
POLICIES = ("random", "adversarial")
NAME = "soak"  # the fresh folder without --out: out/bench/soak-<time> (bench.options)
FILES = {"summary": "summary.json", "rss": "rss.csv", "plot": "rss.png", "table": "results.md"}
_MAX_TRIES = 1000


@dataclass(frozen=True)
class EnvSpec:
    """One env of the soak and its filter."""

    env_id: str
    time_headway_s: float
    alpha_per_s: float
    obstacle_geom: str  # the adversary's target (and Arm7's keep-out geom)
    point: str | None = None  # the arm: its site against the env's own sphere
    robot: str | None = None  # Arm7: the root body of the robot's subtree


ENVS = (
    EnvSpec("mjcbf/TwoLinkArm-v0", 1.8, 1.0, "obstacle_geom", point="end_effector"),
    EnvSpec("mjcbf/Arm7-v0", 0.2, 10.0, "obstacle", robot="link1"),
)


def make_wrapper(spec: EnvSpec) -> SafeActionWrapper:
    """``SafeActionWrapper(gym.make(env_id), ...)`` with the wrapper's default filter."""
    env = gym.make(spec.env_id)
    if spec.robot is None:  # the arm's own keep-out sphere (fixed: randomize_obstacle is off)
        obstacles: list[Any] = list(env.unwrapped.obstacles)  # type: ignore[attr-defined]
        return SafeActionWrapper(
            env,
            obstacles,
            point=spec.point,
            time_headway=spec.time_headway_s,
            alpha=spec.alpha_per_s,
        )
    return SafeActionWrapper(
        env,
        [Geom(spec.obstacle_geom)],
        robot=Subtree(spec.robot),
        time_headway=spec.time_headway_s,
        alpha=spec.alpha_per_s,
    )


def reset_seed(seed: int, env_index: int, episode: int, attempt: int) -> int:
    """The reset seed of try ``attempt`` of ``episode`` of env ``env_index``."""
    ss = np.random.SeedSequence(seed, spawn_key=(env_index, episode, 0, attempt))
    return int(ss.generate_state(1, dtype=np.uint32)[0])


def policy_rng(seed: int, env_index: int, episode: int) -> np.random.Generator:
    """The random policy's generator of ``episode`` of env ``env_index``."""
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(env_index, episode, 1)))


def read_rss_kb() -> tuple[int, int]:
    """(VmRSS, VmHWM) of this process [kB], from ``/proc/self/status`` (Linux)."""
    values: dict[str, int] = {}
    try:
        with open("/proc/self/status", encoding="ascii") as status:
            for line in status:
                key, _, rest = line.partition(":")
                if key in ("VmRSS", "VmHWM"):
                    values[key] = int(rest.split()[0])
    except OSError as err:
        raise MjcbfError(f"the soak reads the RSS from /proc/self/status (Linux): {err}") from err
    if "VmRSS" not in values:
        raise MjcbfError("/proc/self/status has no VmRSS line")
    return values["VmRSS"], values.get("VmHWM", values["VmRSS"])


@dataclass
class SafetyTally:
    """What the wrapper's ``info`` said over a run, one :meth:`add` per wrapped step."""

    steps: int = 0
    violating_steps: int = 0  # info["cost"] != 0 (V < 0 after a physics step; NaN counts)
    violating_physics_steps: int = 0  # the sum of the env's info["violation_steps"]
    steps_with_env_count: int = 0  # steps whose info had "violation_steps"
    infeasible_steps: int = 0  # info["cbf"]["feasible"] false
    active_steps: int = 0
    shield_steps: int = 0  # info["shield"]["weight"] > 0
    min_V_m: float = math.inf  # min of the env's info["V"] after the step (where given)
    nan_V_steps: int = 0

    def add(self, info: Mapping[str, Any]) -> None:
        """Count one wrapped step's ``info``."""
        self.steps += 1
        cost = float(info["cost"])
        self.violating_steps += int(not cost == 0.0)  # NaN is counted as a violation
        if "violation_steps" in info:
            self.steps_with_env_count += 1
            self.violating_physics_steps += int(info["violation_steps"])
        cbf = info["cbf"]
        self.infeasible_steps += int(not cbf["feasible"])
        self.active_steps += int(bool(cbf["active"]))
        shield = info.get("shield")
        self.shield_steps += int(shield is not None and shield["weight"] > 0.0)
        if "V" in info:
            v = float(info["V"])
            if math.isnan(v):
                self.nan_V_steps += 1
            else:
                self.min_V_m = min(self.min_V_m, v)

    @property
    def violations(self) -> int:
        """Violating wrapped steps plus the env's violating physics steps (0 = none of either)."""
        return self.violating_steps + self.violating_physics_steps

    def record(self) -> dict[str, Any]:
        out = asdict(self)
        out["min_V_m"] = None if math.isinf(self.min_V_m) else self.min_V_m
        out["violations"] = self.violations
        return out


class RssTrace:
    """RSS samples (total wrapped steps, VmRSS [kB], VmHWM [kB], seconds since the start),
    preallocated and written before the run so that the trace does not grow the RSS itself."""

    def __init__(self, capacity: int, start: float) -> None:
        self.rows = np.full((capacity, 4), np.nan)
        self.n = 0
        self.start = start

    def sample(self, step: int) -> int:
        """Read the RSS now, after ``step`` wrapped steps; returns VmRSS [kB]."""
        rss, hwm = read_rss_kb()
        if self.n < self.rows.shape[0]:
            self.rows[self.n] = (step, rss, hwm, time.perf_counter() - self.start)
            self.n += 1
        return rss

    @property
    def samples(self) -> NDArray[np.float64]:
        return self.rows[: self.n]


def rss_summary(samples: NDArray[np.float64], warmup_step: int) -> dict[str, Any]:
    """RSS at the start, after warm-up (the first sample at or after ``warmup_step``) and at the
    end (the last sample), the growth, the maximum after warm-up and the least-squares slope
    of the samples after warm-up."""
    steps, rss, hwm = samples[:, 0], samples[:, 1], samples[:, 2]
    after = steps >= warmup_step
    if not after.any():
        raise MjcbfError("no RSS sample after the warm-up")
    i_warm = int(np.argmax(after))
    warm, end = float(rss[i_warm]), float(rss[-1])
    post_steps, post_rss = steps[after], rss[after]
    slope = (
        float(np.polyfit(post_steps, post_rss, 1)[0]) * 1e5
        if post_steps.size >= 2 and np.ptp(post_steps) > 0
        else None
    )
    growth = 100.0 * (end - warm) / warm
    return {
        "warmup_step": int(steps[i_warm]),
        "start_kb": float(rss[0]),
        "after_warmup_kb": warm,
        "end_kb": end,
        "growth_pct": growth,
        "max_after_warmup_kb": float(post_rss.max()),
        "min_after_warmup_kb": float(post_rss.min()),
        "slope_kb_per_100k_steps": slope,
        "peak_hwm_kb": float(hwm.max()),
        "samples": int(steps.size),
        "limit_pct": RSS_GROWTH_LIMIT_PCT,
        "ok": growth <= RSS_GROWTH_LIMIT_PCT,
    }


class Track:
    """One env of the soak: its wrapper, its step budget, what it did."""

    def __init__(self, index: int, spec: EnvSpec, budget: int, settings: Settings) -> None:
        self.index, self.spec, self.budget, self.settings = index, spec, budget, settings
        self.env = make_wrapper(spec)
        self.base = cast(Any, self.env.unwrapped)  # a MujocoEnv
        registered = gym.spec(spec.env_id).max_episode_steps or settings.episode_steps
        self.episode_steps = min(settings.episode_steps, int(registered))
        self.frame_skip = int(self.base.frame_skip)
        self.dtype = self.env.action_space.dtype
        self.obstacle = int(self.base.model.geom(spec.obstacle_geom).id)
        self.robot = (
            None if spec.robot is None else resolve_robot(self.base.model, Subtree(spec.robot))
        )
        self.step_ns = np.full(budget, -1, dtype=np.int64)  # written now: in the warm-up RSS
        self.done = 0
        self.episodes = 0
        self.by_policy = dict.fromkeys(POLICIES, 0)
        self.resets = 0
        self.render_rounds = dict.fromkeys(RENDERER_KINDS, 0)
        self.frames = 0
        self.render_s = 0.0
        self.tally = SafetyTally()
        self.policy: Policy | None = None

    @property
    def remaining(self) -> int:
        return self.budget - self.done

    def start_episode(self) -> int:
        """Reset with fresh seeds until the start is certified; choose the policy. Returns the
        episode's length in wrapped steps."""
        episode, seed = self.episodes, self.settings.seed
        for attempt in range(_MAX_TRIES):
            self.env.reset(seed=reset_seed(seed, self.index, episode, attempt))
            if self.env.certify().certified:
                break
        else:
            raise MjcbfError(
                f"no certified start for episode {episode} of {self.spec.env_id} in "
                f"{_MAX_TRIES} resets"
            )
        self.resets += attempt + 1
        n = min(self.episode_steps, self.remaining)
        name = POLICIES[episode % len(POLICIES)]
        self.by_policy[name] += 1
        if name == "random":
            self.policy = random_policy(self.base, policy_rng(seed, self.index, episode), n)
        else:
            self.policy = adversarial_policy(self.base, self.obstacle, self.robot, self.spec.point)
        return n

    def step(self, k: int) -> bool:
        """Wrapped step ``k`` of the episode, timed and counted; True when the episode ended."""
        assert self.policy is not None
        action = np.asarray(self.policy(k, self.base.data), dtype=self.dtype)
        tic = time.perf_counter_ns()
        _, _, terminated, truncated, info = self.env.step(action)
        self.step_ns[self.done] = time.perf_counter_ns() - tic
        self.tally.add(info)
        self.done += 1
        return bool(terminated or truncated)

    def end_episode(self) -> None:
        """Count the episode; every ``render_every``-th one (the first included) renders."""
        every = self.settings.render_every
        if every > 0 and self.episodes % every == 0:
            kind = RENDERER_KINDS[sum(self.render_rounds.values()) % len(RENDERER_KINDS)]
            tic = time.perf_counter()
            self.frames += render_round(self, kind)
            self.render_s += time.perf_counter() - tic
            self.render_rounds[kind] += 1
        self.episodes += 1

    def record(self) -> dict[str, Any]:
        ns = self.step_ns[: self.done]
        spec = self.spec
        return {
            "env_id": spec.env_id,
            "filter": {
                "point": spec.point,
                "robot": None if spec.robot is None else f"Subtree({spec.robot!r})",
                "obstacles": "env.unwrapped.obstacles (its sphere)"
                if spec.robot is None
                else [f"Geom({spec.obstacle_geom!r})"],
                "time_headway_s": spec.time_headway_s,
                "alpha_per_s": spec.alpha_per_s,
                "discretization": "sampled",
                "shield": self.env.cbf.shield is not None,
            },
            "wrapped_steps": self.done,
            "physics_steps": self.done * self.frame_skip,
            "frame_skip": self.frame_skip,
            "episode_steps": self.episode_steps,
            "episodes": self.episodes,
            "episodes_by_policy": dict(self.by_policy),
            "resets": self.resets,
            "start_acceptance": self.episodes / self.resets if self.resets else None,
            "render_rounds": dict(self.render_rounds),
            "frames_rendered": self.frames,
            "render_s": self.render_s,
            **self.tally.record(),
            "step_us_median": percentile_us(ns, 50),
            "step_us_p99": percentile_us(ns, 99),
            "step_s_total": float(ns.sum()) / 1e9,
        }


def render_round(track: Track, kind: str) -> int:
    """Make a renderer of ``kind``, draw :data:`RENDER_FRAMES` frames, close it; the frames."""
    frames = 0
    if kind == "mujoco.Renderer":
        from mjcbf.viz.gl import require_rendering

        require_rendering()  # headless, or RenderingUnavailableError with the fix
        renderer = mujoco.Renderer(track.base.model, RENDER_HEIGHT, RENDER_WIDTH)
        try:
            for _ in range(RENDER_FRAMES):
                renderer.update_scene(track.base.data)
                frames += int(renderer.render().shape == (RENDER_HEIGHT, RENDER_WIDTH, 3))
        finally:
            renderer.close()
        return frames
    env = gym.make(
        track.spec.env_id, render_mode="rgb_array", width=RENDER_WIDTH, height=RENDER_HEIGHT
    )
    try:
        env.reset(seed=reset_seed(track.settings.seed, track.index, track.episodes, _MAX_TRIES))
        for _ in range(RENDER_FRAMES):
            image = cast(Any, env.render())  # rgb_array: an (H, W, 3) array
            frames += int(np.shape(image) == (RENDER_HEIGHT, RENDER_WIDTH, 3))
    finally:
        env.close()
    return frames


@dataclass(frozen=True)
class Settings:
    """What the run was asked to do."""

    steps: int
    arm7_fraction: float
    episode_steps: int
    render_every: int
    rss_every: int
    seed: int
    warmup_fraction: float = WARMUP_FRACTION
    steps_by_env: dict[str, int] = field(default_factory=dict)

    @property
    def warmup_steps(self) -> int:
        return max(1, round(self.warmup_fraction * self.steps))


def budgets(steps: int, arm7_fraction: float) -> dict[str, int]:
    """Wrapped steps per env id."""
    arm7 = round(steps * arm7_fraction)
    return {ENVS[0].env_id: steps - arm7, ENVS[1].env_id: arm7}


def soak(settings: Settings, progress: bool = False) -> dict[str, Any]:
    """Run the soak; the summary's ``envs``, ``total``, ``rss``, ``python_objects`` and
    ``wall_time_s``, plus ``rss_samples`` (an array, written to rss.csv by the caller)."""
    from tqdm import tqdm

    start = time.perf_counter()
    tracks = [
        Track(i, spec, settings.steps_by_env[spec.env_id], settings)
        for i, spec in enumerate(ENVS)
        if settings.steps_by_env.get(spec.env_id, 0) > 0
    ]
    trace = RssTrace(settings.steps // settings.rss_every + 8, start)
    warmup = settings.warmup_steps
    objects: dict[str, int] = {}
    done = 0
    trace.sample(0)
    bar = tqdm(
        total=settings.steps,
        desc="soak",
        unit="step",
        disable=not progress,
        mininterval=1.0,
        smoothing=0.02,
        dynamic_ncols=True,
    )
    with bar:
        while True:
            live = [t for t in tracks if t.remaining > 0]
            if not live:
                break
            track = min(live, key=lambda t: t.done / t.budget)
            n = track.start_episode()
            for k in range(n):
                ended = track.step(k)
                done += 1
                bar.update()
                if done == warmup:
                    rss = trace.sample(done)
                    objects["after_warmup"] = len(gc.get_objects())
                    bar.set_postfix_str(f"RSS {rss / 1024:.0f} MiB", refresh=False)
                    if progress:
                        bar.write(f"warm-up done at {done} steps: RSS {rss / 1024:.1f} MiB")
                elif done % settings.rss_every == 0:
                    rss = trace.sample(done)
                    bar.set_postfix_str(f"RSS {rss / 1024:.0f} MiB", refresh=False)
                if ended:
                    break
            track.end_episode()
    if trace.samples[-1, 0] != done:
        trace.sample(done)
    objects["end"] = len(gc.get_objects())
    wall = time.perf_counter() - start
    for track in tracks:
        track.env.close()
    all_ns = np.concatenate([t.step_ns[: t.done] for t in tracks])
    envs = [t.record() for t in tracks]
    total = {
        key: sum(e[key] for e in envs)
        for key in (
            "wrapped_steps",
            "physics_steps",
            "episodes",
            "violating_steps",
            "violating_physics_steps",
            "violations",
            "infeasible_steps",
            "active_steps",
            "shield_steps",
            "frames_rendered",
            "render_s",
        )
    }
    total["render_rounds"] = sum(sum(e["render_rounds"].values()) for e in envs)
    total["min_V_m"] = min((e["min_V_m"] for e in envs if e["min_V_m"] is not None), default=None)
    total["step_us_median"] = percentile_us(all_ns, 50)
    total["step_us_p99"] = percentile_us(all_ns, 99)
    total["steps_per_s_wall"] = done / wall if wall > 0 else None
    return {
        "wall_time_s": wall,
        "envs": envs,
        "total": total,
        "rss": rss_summary(trace.samples, warmup),
        "python_objects": objects,
        "rss_samples": trace.samples.copy(),
    }


def verdict(summary: Mapping[str, Any]) -> dict[str, bool]:
    """The "done when" of the soak: no violation of either count, RSS growth ≤ 5 %."""
    violations_ok = summary["total"]["violations"] == 0
    rss_ok = bool(summary["rss"]["ok"])
    return {"violations": violations_ok, "rss": rss_ok, "all": violations_ok and rss_ok}


def write_rss_csv(samples: NDArray[np.float64], path: Path) -> None:
    with path.open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["wrapped_steps", "rss_kb", "hwm_kb", "elapsed_s"])
        for step, rss, hwm, elapsed in samples:
            writer.writerow([int(step), int(rss), int(hwm), f"{elapsed:.3f}"])


def plot_rss(samples: NDArray[np.float64], rss: Mapping[str, Any], path: Path) -> None:
    """RSS [MiB] against the wrapped steps, the warm-up and the 5 % band above it."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(9.0, 4.0))
    ax = fig.subplots()
    ax.plot(samples[:, 0], samples[:, 1] / 1024, lw=1.2, label="VmRSS")
    warm = rss["after_warmup_kb"] / 1024
    ax.axvline(rss["warmup_step"], color="gray", ls="--", lw=0.8, label="end of warm-up")
    ax.axhline(warm, color="tab:green", lw=0.8, label="after warm-up")
    ax.axhline(
        warm * (1 + RSS_GROWTH_LIMIT_PCT / 100),
        color="tab:red",
        ls=":",
        lw=1.0,
        label=f"+{RSS_GROWTH_LIMIT_PCT:g} % (limit)",
    )
    ax.set_xlabel("wrapped steps (both envs)")
    ax.set_ylabel("RSS [MiB]")
    ax.set_title(f"Soak: RSS growth after warm-up {rss['growth_pct']:+.2f} %")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def env_table(envs: Sequence[Mapping[str, Any]], total: Mapping[str, Any]) -> str:
    header = (
        "env | wrapped steps | physics steps | episodes (random / adversarial) | start acceptance"
        " | renderers made and closed | violating steps | violating physics steps | min V [m]"
        " | infeasible steps | shield steps | step p50 [µs] | step p99 [µs]"
    ).split(" | ")
    rows = [
        (
            f"`{e['env_id']}`",
            str(e["wrapped_steps"]),
            str(e["physics_steps"]),
            f"{e['episodes']} ({e['episodes_by_policy']['random']} / "
            f"{e['episodes_by_policy']['adversarial']})",
            fmt(e["start_acceptance"], ".1%"),
            str(sum(e["render_rounds"].values())),
            str(e["violating_steps"]),
            str(e["violating_physics_steps"]),
            fmt(e["min_V_m"], ".3g"),
            str(e["infeasible_steps"]),
            str(e["shield_steps"]),
            fmt(e["step_us_median"], ".0f"),
            fmt(e["step_us_p99"], ".0f"),
        )
        for e in envs
    ]
    rows.append(
        (
            "**both**",
            str(total["wrapped_steps"]),
            str(total["physics_steps"]),
            str(total["episodes"]),
            "",
            str(total["render_rounds"]),
            f"**{total['violating_steps']}**",
            f"**{total['violating_physics_steps']}**",
            fmt(total["min_V_m"], ".3g"),
            f"**{total['infeasible_steps']}**",
            str(total["shield_steps"]),
            fmt(total["step_us_median"], ".0f"),
            fmt(total["step_us_p99"], ".0f"),
        )
    )
    return table(header, rows)


def rss_table(rss: Mapping[str, Any]) -> str:
    header = [
        "RSS at start [MiB]",
        "after warm-up [MiB]",
        "at the end [MiB]",
        "growth",
        "max after warm-up [MiB]",
        "slope after warm-up [kB / 10⁵ steps]",
        "limit",
    ]
    mib = 1 / 1024
    row = (
        fmt(rss["start_kb"], ".1f", mib),
        f"{rss['after_warmup_kb'] * mib:.1f} (step {rss['warmup_step']})",
        fmt(rss["end_kb"], ".1f", mib),
        f"**{rss['growth_pct']:+.2f} %**",
        fmt(rss["max_after_warmup_kb"], ".1f", mib),
        fmt(rss["slope_kb_per_100k_steps"], ".0f"),
        f"≤ {rss['limit_pct']:g} %",
    )
    return table(header, [row])


def results_markdown(summary: Mapping[str, Any]) -> str:
    s, m, total, rss = summary["settings"], summary["machine"], summary["total"], summary["rss"]
    passed = summary["passed"]
    code = summary["code"]
    wall = summary["wall_time_s"]
    doc = (__doc__ or "").split("\n\n", 1)[-1]
    return (
        "# Soak (`mjcbf bench soak`)\n\n"
        f"```\n{s['command']}\n```\n\n"
        f"{total['wrapped_steps']} wrapped steps ("
        + ", ".join(f"{n} on `{env}`" for env, n in s["steps_by_env"].items())
        + f") in {wall:.0f} s wall ({wall / 60:.1f} min, {total['steps_per_s_wall']:.0f} wrapped "
        f"steps/s including resets, certification and rendering), seed {s['seed']}; "
        f"{total['render_rounds']} renderers made and closed ({total['frames_rendered']} frames, "
        f"{total['render_s']:.0f} s). Machine: {describe(m)}; mjcbf {code['mjcbf']} at "
        f"{code['git_commit'] or 'unknown commit'}"
        + (" with local changes" if code["git_dirty"] else "")
        + ".\n\n"
        f"**Verdict: {'passed' if passed['all'] else 'FAILED'}**: violations "
        f"{'0' if passed['violations'] else total['violations']}, RSS growth after warm-up "
        f"{rss['growth_pct']:+.2f} % (limit {rss['limit_pct']:g} %).\n\n"
        + env_table(summary["envs"], total)
        + "\n"
        + rss_table(rss)
        + f"\nPython objects tracked by the GC: {summary['python_objects'].get('after_warmup')} "
        f"after warm-up, {summary['python_objects'].get('end')} at the end.\n\n"
        f"![RSS against wrapped steps]({FILES['plot']})\n\n"
        "Step times: one `SafeActionWrapper.step` (the filter, its braking shield and the env's "
        "physics steps with V measured after each), on this shared machine.\n\n" + doc
    )


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``mjcbf bench soak``."""
    parser.description = (__doc__ or "").split("\n\n", 1)[0]
    parser.add_argument(
        "--steps",
        type=positive_int,
        default=DEFAULT_STEPS,
        help=f"wrapped steps, both envs together (default {DEFAULT_STEPS})",
    )
    parser.add_argument(
        "--arm7-fraction",
        type=float,
        default=DEFAULT_ARM7_FRACTION,
        help=f"the share of the steps on mjcbf/Arm7-v0 (default {DEFAULT_ARM7_FRACTION:g})",
    )
    parser.add_argument(
        "--episode-steps",
        type=positive_int,
        default=DEFAULT_EPISODE_STEPS,
        help="wrapped steps per episode, at most the env's registered episode "
        f"(default {DEFAULT_EPISODE_STEPS}: 2 s of the arm; Arm7 stops at its 100)",
    )
    parser.add_argument(
        "--render-every",
        type=nonnegative_int,
        default=DEFAULT_RENDER_EVERY,
        help=f"a renderer made and closed every K episodes of an env (default "
        f"{DEFAULT_RENDER_EVERY}; 0: none)",
    )
    parser.add_argument(
        "--rss-every",
        type=positive_int,
        default=None,
        help=f"read the RSS every M wrapped steps (default steps / {RSS_SAMPLES})",
    )
    parser.add_argument(
        "--seed", type=nonnegative_int, default=0, help="seed of the resets (default 0)"
    )
    add_output_options(parser, NAME)
    add_quiet(parser)


def settings_of(args: argparse.Namespace) -> Settings:
    """The validated settings of the options (``InvalidParameterError`` says what is valid;
    the counts' argparse types have refused the rest)."""
    if args.steps < 10:
        raise InvalidParameterError(f"--steps must be >= 10, got {args.steps}")
    if not 0.0 <= args.arm7_fraction <= 1.0:
        raise InvalidParameterError(f"--arm7-fraction must be in [0, 1], got {args.arm7_fraction}")
    rss_every = max(1, args.steps // RSS_SAMPLES) if args.rss_every is None else args.rss_every
    return Settings(
        steps=int(args.steps),
        arm7_fraction=float(args.arm7_fraction),
        episode_steps=int(args.episode_steps),
        render_every=int(args.render_every),
        rss_every=int(rss_every),
        seed=int(args.seed),
        steps_by_env=budgets(int(args.steps), float(args.arm7_fraction)),
    )


def command_of(args: argparse.Namespace, settings: Settings, out: Path) -> list[str]:
    """The run as one ``mjcbf bench soak`` command with every option spelled out."""
    cmd = ["mjcbf", "bench", "soak", "--steps", str(settings.steps)]
    cmd += ["--arm7-fraction", format(settings.arm7_fraction, "g")]
    cmd += ["--episode-steps", str(settings.episode_steps)]
    cmd += ["--render-every", str(settings.render_every), "--rss-every", str(settings.rss_every)]
    cmd += ["--seed", str(settings.seed), "--out", str(out)]
    cmd += ["--force"] if args.force else []
    cmd += ["--quiet"] if args.quiet else []
    return cmd


def run(args: argparse.Namespace) -> int:
    """``mjcbf bench soak``: summary.json, rss.csv, rss.png and results.md in ``--out``."""
    settings = settings_of(args)
    out = output_folder(args, NAME)
    if settings.render_every > 0:
        from mjcbf.viz.gl import require_rendering

        require_rendering()  # fail fast, and load the GL libraries before the first RSS sample
    command = command_of(args, settings, out)
    machine, code = machine_info(), code_info()
    result = soak(settings, progress=not args.quiet)
    samples = result.pop("rss_samples")
    summary: dict[str, Any] = {
        "schema": SCHEMA,
        "settings": {
            **asdict(settings),
            "warmup_steps": settings.warmup_steps,
            "render_frames": RENDER_FRAMES,
            "render_size": [RENDER_WIDTH, RENDER_HEIGHT],
            "renderer_kinds": list(RENDERER_KINDS),
            "policies": list(POLICIES),
            "command": shlex.join(command),
            "process_argv": list(sys.argv),
        },
        "machine": finish(machine),
        "code": code,
        **result,
        "files": dict(FILES),
    }
    summary["passed"] = verdict(summary)
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / FILES["summary"], summary)
    write_rss_csv(samples, out / FILES["rss"])
    plot_rss(samples, summary["rss"], out / FILES["plot"])
    (out / FILES["table"]).write_text(results_markdown(summary))
    if not args.quiet:
        print(env_table(summary["envs"], summary["total"]))
        print(rss_table(summary["rss"]))
        print(
            f"{summary['total']['wrapped_steps']} wrapped steps in {summary['wall_time_s']:.0f} s;"
            f" {'passed' if summary['passed']['all'] else 'FAILED'}; wrote {out}"
        )
    if not summary["passed"]["all"]:
        rss = summary["rss"]
        print(
            f"mjcbf: error: the soak failed: {summary['total']['violations']} violations, "
            f"RSS growth {rss['growth_pct']:+.2f} % (limit {rss['limit_pct']:g} %)",
            file=sys.stderr,
        )
        return 1
    return 0
