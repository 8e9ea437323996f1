"""Time mjcbf's whole-body filter on ``mjcbf/Arm7-v0`` next to mink's ``CollisionAvoidanceLimit``.

What it measures, per call, in one interleaved loop (``time.perf_counter_ns`` around each call,
GC off while timing; median and p99 in µs):

* ours: ``mjcbf.CBFFilter(model, [Geom("obstacle")], robot=Subtree("link1"), time_headway=0.2,
  alpha=10.0)`` ``.filter(data, u)`` with ``discretization="continuous"`` (7 rows + DAQP), with
  ``discretization="sampled", period_steps=env.frame_skip, shield="off"`` and with the same
  sampled rows and the default braking shield. ``data`` is current (``mj_forward`` untimed, as
  ``SafeActionWrapper`` does it); ``u`` is the env step's position targets.
* mink: ``Configuration.update(data.qpos)`` (after copying the mocap box pose) plus
  ``CollisionAvoidanceLimit(geom_pairs=[(link1_geom .. link7_geom, ["obstacle"])])``
  ``.compute_qp_inequalities(configuration, dt=0.02)`` with mink's default distances; the same
  rows alone on an already updated configuration; the rows with a 10 m detection distance (all
  7 rows every call, as ours); and one ``mink.solve_ik`` (solver "daqp") with that limit and a
  position ``FrameTask`` on the ``end_effector`` site towards the env's goal.
* references: the raw ``env.step`` (10 physics steps), ``mj_forward``, and MuJoCo's floor for the
  7 pairs: 7 ``mj_geomDistance`` calls with fromto, at our cutoff and at mink's 1 cm one.

Not the same problem: mink's rows are velocity-level differential-IK rows
(``G Δq ≤ h``, ``Δq = v dt``: the normal approach speed of each pair is kept below a fraction
of its distance), ours are torque-level (here: servo-target-level) CBF rows on the
second-order dynamics ``L u + a + α(h̃) ≥ 0`` solved as a QP over the ctrl box. Mink skips the
obstacle as it stands (it has contype = conaffinity = 0, mink keeps only pairs that could
collide): its limit is built on a copy of the model with the obstacle's contype/conaffinity
set to 1 (kinematics identical).

States: resets with seeds 0..K-1; from each, ``--horizon`` env steps whose actions alternate
between uniform random position targets and the reaching pose of the goal behind the box (an
adversarial reach through it: about a third of the states end up inside the box); every case is
timed at every ``--every``-th state, before the env steps on with the raw action. The sampled
filters run (untimed) at every state, and their previous answer (their linearization point) is
set before each timed call to their answer at the previous state, as in a rollout.

Run by hand from the repository root (about 2 minutes on 2 cores)::

    .venv/bin/pip install mink   # mink 1.3.0 needs no other mujoco than the venv's
    .venv/bin/python benchmarks/mink_rows.py [--seeds 30] [--horizon 40] [--every 4] [--reps 15]

Writes ``benchmarks/results/mink-rows/results.json`` and ``results.md``.
"""

# ruff: noqa: I001  (mjcbf picks the GL backend: it must be imported before mujoco and mink)
from __future__ import annotations

import argparse
import copy
import gc
import json
import os
import platform
import subprocess
import time
from collections.abc import Callable
from datetime import datetime, timezone
from importlib.metadata import version
from pathlib import Path
from typing import Any

import mjcbf
import gymnasium as gym
import mink
import mujoco
import numpy as np
from mink.limits import CollisionAvoidanceLimit

from mjcbf.bench.machine import cpu_model, usable_cores
from mjcbf.safety.geometry import DISTMAX

OUT = Path(__file__).resolve().parent / "results" / "mink-rows"
ROBOT_GEOMS = [f"link{i}_geom" for i in range(1, 8)]
MINK_DT = 0.02  # [s] the env's control period (frame_skip 10 x 2 ms)
WIDE_DETECTION = 10.0  # [m] mink detection distance that keeps all 7 rows on every call


class Case:
    """A timed callable ``fn() -> Any``, with an untimed ``before()`` and ``after()``."""

    def __init__(
        self,
        name: str,
        fn: Callable[[], Any],
        before: Callable[[], None] | None = None,
        after: Callable[[], None] | None = None,
        kind: str = "",
    ) -> None:
        self.name, self.fn, self.before, self.after, self.kind = name, fn, before, after, kind
        self.ns: list[int] = []
        self.last: Any = None


def cpuinfo() -> dict[str, Any]:
    processors, cores = 0, set()
    phys = core = ""
    with open("/proc/cpuinfo", encoding="utf-8") as fh:
        for line in fh:
            key, _, value = line.partition(":")
            key, value = key.strip(), value.strip()
            if key == "processor":
                processors += 1
            elif key == "physical id":
                phys = value
            elif key == "core id":
                core = value
                cores.add((phys, core))
    return {
        "cpu_model": cpu_model(),
        "logical_processors": processors,
        "physical_cores": len(cores) or None,
        "usable_cores": usable_cores(),
        "platform": platform.platform(),
        "python": platform.python_version(),
    }


def git_commit() -> str:
    try:
        return subprocess.run(
            ["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=True
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def git_dirty() -> bool | None:
    try:
        out = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            check=True,
        ).stdout
    except (OSError, subprocess.CalledProcessError):
        return None
    return bool(out.strip())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    parser.add_argument("--seeds", type=int, default=30, help="resets with seeds 0..K-1")
    parser.add_argument("--horizon", type=int, default=40, help="env steps per reset")
    parser.add_argument("--every", type=int, default=4, help="time at every n-th state")
    parser.add_argument("--reps", type=int, default=15, help="interleaved rounds per state")
    parser.add_argument("--out", type=Path, default=OUT)
    args = parser.parse_args()

    env = gym.make(mjcbf.ARM7_ENV_ID).unwrapped
    model, data = env.model, env.data
    frame_skip = int(env.frame_skip)
    common = {"robot": mjcbf.Subtree("link1"), "time_headway": 0.2, "alpha": 10.0}
    obstacles = [mjcbf.Geom("obstacle")]
    filters = {
        "continuous": mjcbf.CBFFilter(model, obstacles, discretization="continuous", **common),
        "sampled": mjcbf.CBFFilter(
            model,
            obstacles,
            discretization="sampled",
            period_steps=frame_skip,
            shield="off",
            **common,
        ),
        "shield": mjcbf.CBFFilter(
            model, obstacles, discretization="sampled", period_steps=frame_skip, **common
        ),
    }
    assert filters["shield"].shield is not None and filters["sampled"].shield is None
    n_rows = filters["continuous"].clearance.size

    # mink: the env's model keeps no pair (the obstacle cannot collide); a copy where it can
    as_is = CollisionAvoidanceLimit(model, geom_pairs=[(ROBOT_GEOMS, ["obstacle"])])
    mink_model = copy.deepcopy(model)
    obstacle_id = mink_model.geom("obstacle").id
    mink_model.geom_contype[obstacle_id] = 1
    mink_model.geom_conaffinity[obstacle_id] = 1
    pairs = [(ROBOT_GEOMS, ["obstacle"])]
    limit = CollisionAvoidanceLimit(mink_model, geom_pairs=pairs)
    wide = CollisionAvoidanceLimit(
        mink_model, geom_pairs=pairs, collision_detection_distance=WIDE_DETECTION
    )
    assert len(limit.geom_id_pairs) == n_rows == len(ROBOT_GEOMS)
    config = mink.Configuration(mink_model)
    task = mink.FrameTask("end_effector", "site", position_cost=1.0, orientation_cost=0.0)

    robot_ids = [model.geom(name).id for name in ROBOT_GEOMS]
    fromto = np.zeros(6)
    spec = int(mujoco.mjtState.mjSTATE_INTEGRATION)
    saved = np.zeros(mujoco.mj_stateSize(model, spec))
    u = np.zeros(model.nu)
    prev_answer: dict[str, np.ndarray | None] = dict.fromkeys(filters)

    def restore() -> None:
        mujoco.mj_setState(model, data, saved, spec)
        mujoco.mj_forward(model, data)

    def mink_update() -> None:
        config.data.mocap_pos[:] = data.mocap_pos
        config.data.mocap_quat[:] = data.mocap_quat
        config.update(data.qpos)

    def floor(distmax: float) -> Callable[[], float]:
        def run() -> float:
            total = 0.0
            for g in robot_ids:
                total += mujoco.mj_geomDistance(model, data, g, obstacle_id, distmax, fromto)
            return total

        return run

    def ours(key: str) -> Case:
        f = filters[key]

        def before() -> None:
            f._last_u = prev_answer[key]  # the rollout's linearization point (sampled rows)

        label = {
            "continuous": "ours: continuous rows + QP (no shield)",
            "sampled": 'ours: sampled rows + QP, shield="off"',
            "shield": "ours: sampled rows + QP + braking shield (default)",
        }[key]
        return Case(label, lambda: f.filter(data, u), before=before, kind=f"ours-{key}")

    def mink_rows() -> Any:
        mink_update()
        return limit.compute_qp_inequalities(config, MINK_DT)

    def mink_wide() -> Any:
        mink_update()
        return wide.compute_qp_inequalities(config, MINK_DT)

    def mink_ik() -> Any:
        mink_update()
        return mink.solve_ik(config, [task], MINK_DT, "daqp", limits=[limit])

    cases = [
        *(ours(key) for key in filters),
        Case("mink: update + CollisionAvoidanceLimit rows (defaults)", mink_rows, kind="mink"),
        Case(
            "mink: rows only, configuration already updated",
            lambda: limit.compute_qp_inequalities(config, MINK_DT),
            before=mink_update,
            kind="mink-rows-only",
        ),
        Case(
            f"mink: update + rows, detection distance {WIDE_DETECTION:g} m (all 7 rows)",
            mink_wide,
            kind="mink-wide",
        ),
        Case("mink: update + solve_ik (FrameTask + limit, daqp)", mink_ik, kind="mink-ik"),
        Case("env.step (raw, 10 physics steps)", lambda: env.step(u), after=restore, kind="step"),
        Case(
            "mj_forward",
            lambda: mujoco.mj_forward(model, data),
            kind="forward",
        ),
        Case(
            f"MuJoCo floor: 7 x mj_geomDistance + fromto, distmax {DISTMAX:g} m (ours)",
            floor(DISTMAX),
            kind="floor-ours",
        ),
        Case(
            "MuJoCo floor: 7 x mj_geomDistance + fromto, distmax 0.01 m (mink's)",
            floor(limit.collision_detection_distance),
            kind="floor-mink",
        ),
    ]

    stats: dict[str, Any] = {
        "states": 0,
        "V_below_0": 0,
        "V_below_1cm": 0,
        "min_V": [],
        "ours_active": dict.fromkeys(filters, 0),
        "ours_feasible": dict.fromkeys(filters, 0),
        "shield_acted": 0,
        "mink_active_rows": [],
        "mink_as_is_rows": len(as_is.geom_id_pairs),
    }

    clock = time.perf_counter_ns
    load_start = os.getloadavg()
    t_start = time.time()
    checked = False
    for seed in range(args.seeds):
        env.reset(seed=seed)
        rng = np.random.default_rng(seed)
        for f in filters.values():
            f.reset()
        prev_answer = dict.fromkeys(filters)
        for step in range(args.horizon):
            mujoco.mj_forward(model, data)
            if step % 2 == 0:
                u[:] = rng.uniform(env.action_space.low, env.action_space.high)
            else:
                u[:] = env.reaching_pose(env.goal)
            if (step + 1) % args.every:  # not timed: the sampled filters still see the state
                for key in ("sampled", "shield"):
                    filters[key]._last_u = prev_answer[key]
                    filters[key].filter(data, u)
                    prev_answer[key] = filters[key]._last_u
                env.step(u.copy())
                continue
            task.set_target(mink.SE3.from_translation(env.goal))
            mujoco.mj_getState(model, data, saved, spec)
            if not checked:  # the filters must not change data; warm every case up once
                before = (data.qpos.copy(), data.qvel.copy(), data.xpos.copy(), data.ctrl.copy())
                for case in cases:
                    if case.before:
                        case.before()
                    case.fn()
                    if case.after:
                        case.after()
                    after = (data.qpos, data.qvel, data.xpos, data.ctrl)
                    assert all(np.array_equal(a, b) for a, b in zip(before, after, strict=True)), (
                        case.name
                    )
                checked = True
            V = env.surface_distance()
            stats["states"] += 1
            stats["min_V"].append(V)
            stats["V_below_0"] += V < 0.0
            stats["V_below_1cm"] += V < 0.01
            gc.disable()
            for rep in range(args.reps):
                shift = rep % len(cases)
                for case in cases[shift:] + cases[:shift]:
                    if case.before:
                        case.before()
                    t0 = clock()
                    out = case.fn()
                    t1 = clock()
                    case.ns.append(t1 - t0)
                    case.last = out
                    if case.after:
                        case.after()
            gc.enable()
            for case in cases:
                if case.kind.startswith("ours-"):
                    key = case.kind[5:]
                    stats["ours_active"][key] += bool(case.last.active)
                    stats["ours_feasible"][key] += bool(case.last.feasible)
                    if key == "shield":
                        stats["shield_acted"] += (
                            case.last.shield is not None and case.last.shield.weight > 0.0
                        )
                    prev_answer[key] = filters[key]._last_u
                elif case.kind == "mink":
                    stats["mink_active_rows"].append(int(np.isfinite(case.last.h).sum()))
            restore()
            env.step(u.copy())
    wall = time.time() - t_start

    step_median = float(np.median(next(c for c in cases if c.kind == "step").ns)) / 1e3
    rows = []
    for case in cases:
        us = np.asarray(case.ns, dtype=np.float64) / 1e3
        median = float(np.median(us))
        rows.append(
            {
                "case": case.name,
                "kind": case.kind,
                "median_us": median,
                "p99_us": float(np.percentile(us, 99)),
                "mean_us": float(us.mean()),
                "calls": len(us),
                "ratio_to_env_step": median / step_median,
            }
        )
    active = stats["mink_active_rows"]
    min_V = np.asarray(stats["min_V"])
    summary = {
        "states": stats["states"],
        "states_V_below_0": int(stats["V_below_0"]),
        "states_V_below_1cm": int(stats["V_below_1cm"]),
        "V_percentiles_m": {str(p): float(np.percentile(min_V, p)) for p in (0, 10, 50, 90, 100)},
        "ours_active_states": stats["ours_active"],
        "ours_feasible_states": stats["ours_feasible"],
        "shield_acted_states": int(stats["shield_acted"]),
        "mink_states_with_active_rows": int(sum(a > 0 for a in active)),
        "mink_mean_active_rows": float(np.mean(active)),
        "mink_pairs_on_env_model_as_is": stats["mink_as_is_rows"],
        "ours_rows": n_rows,
    }
    result = {
        "benchmark": "mink-rows",
        "run": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "commit": git_commit(),
        "tracked_files_modified": git_dirty(),
        "command": "benchmarks/mink_rows.py "
        + f"--seeds {args.seeds} --horizon {args.horizon} --every {args.every} --reps {args.reps}",
        "wall_s": wall,
        "versions": {
            name: version(name)
            for name in ("mink", "mujoco", "numpy", "daqp", "qpsolvers", "gymnasium")
        }
        | {"mjcbf": mjcbf.__version__},
        "machine": cpuinfo()
        | {"load_average_start": load_start, "load_average_end": os.getloadavg()},
        "settings": {
            "env": mjcbf.ARM7_ENV_ID,
            "frame_skip": frame_skip,
            "timestep_s": float(model.opt.timestep),
            "seeds": list(range(args.seeds)),
            "env_steps_per_reset": args.horizon,
            "timed_every_n_states": args.every,
            "reps_per_state": args.reps,
            "actions": "even steps uniform in the action space, odd steps env.reaching_pose(goal)",
            "ours": {
                "obstacles": ["Geom('obstacle')"],
                "robot": "Subtree('link1')",
                "time_headway": 0.2,
                "alpha": 10.0,
                "period_steps": frame_skip,
            },
            "mink": {
                "geom_pairs": [[ROBOT_GEOMS, ["obstacle"]]],
                "gain": limit.gain,
                "minimum_distance_from_collisions": limit.minimum_distance_from_collisions,
                "collision_detection_distance": limit.collision_detection_distance,
                "wide_collision_detection_distance": WIDE_DETECTION,
                "dt": MINK_DT,
                "model": "env model copy with obstacle contype = conaffinity = 1",
                "solve_ik": "FrameTask('end_effector', 'site', position_cost=1, "
                "orientation_cost=0) towards env.goal, limits=[limit], solver 'daqp'",
            },
            "distmax_ours_m": DISTMAX,
        },
        "summary": summary,
        "cases": rows,
    }
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "results.json").write_text(json.dumps(result, indent=2) + "\n", encoding="utf-8")
    (args.out / "results.md").write_text(markdown(result), encoding="utf-8")
    print(markdown(result))


def markdown(r: dict[str, Any]) -> str:
    m, v, s = r["machine"], r["versions"], r["summary"]
    lines = [
        "# mjcbf whole-body filter vs mink CollisionAvoidanceLimit on mjcbf/Arm7-v0",
        "",
        f"Run {r['run']} at commit {r['commit'][:12]}"
        + (" (tracked files modified)" if r["tracked_files_modified"] else "")
        + f"; {m['cpu_model']}, {m['logical_processors']} logical processors"
        + f" ({m['usable_cores']} usable), load average "
        + ", ".join(f"{x:.2f}" for x in m["load_average_start"])
        + " at the start; "
        + ", ".join(f"{k} {val}" for k, val in v.items())
        + f"; Python {m['python']}. Wall time {r['wall_s']:.0f} s.",
        "",
        f"`{r['command']}`: {s['states']} states (resets with seeds "
        f"0..{len(r['settings']['seeds']) - 1}, {r['settings']['env_steps_per_reset']} env "
        f"steps each, every {r['settings']['timed_every_n_states']}th state timed; actions "
        "alternate uniform random targets and the reaching pose of the goal behind the box), "
        f"{r['settings']['reps_per_state']} interleaved rounds per state; "
        "`time.perf_counter_ns` around each call, GC off. Ratios: median over the median of "
        "the raw env.step of this run.",
        "",
        "| case | median [µs] | p99 [µs] | calls | ratio to env.step |",
        "|---|---:|---:|---:|---:|",
    ]
    for c in r["cases"]:
        lines.append(
            f"| {c['case']} | {c['median_us']:.3g} | {c['p99_us']:.3g} | {c['calls']} | "
            f"{c['ratio_to_env_step']:.3g} |"
        )
    n = s["states"]
    lines += [
        "",
        f"States: minimum link-box distance V median {s['V_percentiles_m']['50']:.3f} m "
        f"(min {s['V_percentiles_m']['0']:.3f}, max {s['V_percentiles_m']['100']:.3f}); "
        f"{s['states_V_below_1cm']}/{n} with V < 1 cm, {s['states_V_below_0']}/{n} with V < 0. "
        "Filter active (u changed): "
        + ", ".join(f"{k} {val}/{n}" for k, val in s["ours_active_states"].items())
        + f"; shield moved the answer towards braking at {s['shield_acted_states']}/{n}. "
        f"Mink rows active (finite h) at {s['mink_states_with_active_rows']}/{n} states, "
        f"{s['mink_mean_active_rows']:.2f} of 7 rows on average.",
        "",
        "Caveats:",
        "",
        "- Different problems. mink's rows are velocity-level differential-IK rows "
        "(G Δq ≤ h on Δq = v dt, a bound on each pair's approach speed); ours are "
        "torque-level (here servo-target-level) CBF rows on the second-order dynamics, "
        "`L u + a + α(h̃) ≥ 0`, solved as a QP over the ctrl box. The sampled variants "
        "predict the whole control period with MuJoCo (finite differences of mj_step), the "
        "shield also rolls a braking plan out.",
        f"- mink keeps no pair on the env's own model ({s['mink_pairs_on_env_model_as_is']} "
        "pairs: the obstacle has contype = conaffinity = 0); its limit and Configuration run "
        "on a model copy with the obstacle's contype/conaffinity set to 1.",
        "- With mink's defaults (detection 1 cm) a pair farther than 1 cm costs one "
        "mj_geomDistance with a 1 cm cutoff and gives no row; the 10 m row keeps all 7 rows, "
        "as ours always does (our cutoff: "
        f"{r['settings']['distmax_ours_m']:g} m).",
        "- Our filter is handed a current `data` (the wrapper's mj_forward, timed separately); "
        "mink's cases include `Configuration.update` (mj_kinematics + mj_comPos) unless "
        "marked 'rows only'.",
        "- States follow the raw (unfiltered) motion, so the shield's plan from the previous "
        "answer never matches the state: each shield call certifies anew (the closed-loop, "
        "on-plan path can be cheaper). Inside the box (V < 0) the shield returns the braking "
        "ctrl after simulating one period and one check.",
        "",
    ]
    return "\n".join(lines)


if __name__ == "__main__":
    main()
