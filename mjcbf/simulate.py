"""Run a scenario of Sec. 5 (PD nominal control, with or without the CBF) and record every step."""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import mujoco
import numpy as np
from numpy.typing import NDArray
from tqdm import tqdm

from mjcbf.envs.scenarios import Scenario, get_scenario
from mjcbf.envs.two_link_arm import TwoLinkArmEnv
from mjcbf.safety.barriers import Sphere
from mjcbf.safety.controllers import PDController
from mjcbf.safety.filter import CBFFilter
from mjcbf.safety.wrapper import SafeActionWrapper
from mjcbf.validate import positive

Array = NDArray[np.float64]
TRAJECTORY_KEYS = ("t", "q", "qd", "u_nominal", "u", "h", "V", "active")


@dataclass(frozen=True)
class RunConfig:
    """How to run a scenario.

    Attributes:
        scenario: Name in ``mjcbf.envs.scenarios.SCENARIOS``.
        filtered: Apply the CBF filter (SafeActionWrapper) to the PD action.
        duration: Simulated time [s]; None = the scenario's (60 s).
        time_headway: τ_d [s]. alpha: γ of α(h̃) = γ h̃ [1/s].
        discretization: "sampled" (default) or "continuous" (the paper's condition as printed).
        backup: The braking shield (``mjcbf.safety.backup``): "none" by default here — the
            paper's set-up stays far inside the arm's ±100 N m (measured over 60 s: max |τ|
            0.2 N m in ``paper``, 9.1 N m in ``paper-vertical``), so the shield would never act
            and only cost time; "brake" turns it on.
    """

    scenario: str = "paper"
    filtered: bool = True
    duration: float | None = None
    time_headway: float = 1.8
    alpha: float = 1.0
    discretization: str = "sampled"
    backup: str = "none"


@dataclass
class Run:
    """One simulated run: its scenario, the per-step trajectory and the summary."""

    scenario: Scenario
    config: RunConfig
    trajectory: dict[str, Array]
    summary: dict[str, Any]
    timestep: float
    env: TwoLinkArmEnv


def run_scenario(config: RunConfig, progress: bool = True) -> Run:
    """Simulate ``config`` with one PD/filter call per physics step (RK4, 1 ms).

    Row k of the trajectory is the state at t = (k+1)·dt after physics step k, the actions
    (nominal and applied) of that step, and h̃ and V recomputed from that state.
    """
    scenario = get_scenario(config.scenario)
    duration = positive(
        "duration", scenario.duration if config.duration is None else config.duration, "[s]"
    )
    base = TwoLinkArmEnv(
        m1=scenario.m1,
        m2=scenario.m2,
        l1=scenario.l1,
        l2=scenario.l2,
        gravity=scenario.gravity,
        obstacle_center=scenario.obstacle_center,
        obstacle_radius=scenario.obstacle_radius,
        render_mode="rgb_array",
    )
    obstacles = (Sphere(center=scenario.obstacle_center, radius=scenario.obstacle_radius),)
    env: Any = (
        SafeActionWrapper(
            base,
            obstacles,
            time_headway=config.time_headway,
            alpha=config.alpha,
            discretization=config.discretization,
            backup=config.backup,
        )
        if config.filtered
        else base
    )
    # measures h̃ and V only
    meter = CBFFilter(base.model, obstacles, time_headway=config.time_headway, alpha=config.alpha)
    env.reset(seed=0, options={"scenario": scenario.name})
    model, data = base.model, base.data
    controller = PDController(model, scenario.reference, kp=scenario.kp, kd=scenario.kd)
    dt = model.opt.timestep
    n = round(duration / dt)
    rec = {
        "t": np.zeros(n),
        "q": np.zeros((n, model.nq)),
        "qd": np.zeros((n, model.nv)),
        "u_nominal": np.zeros((n, model.nu)),
        "u": np.zeros((n, model.nu)),
        "h": np.zeros(n),
        "V": np.zeros(n),
        "active": np.zeros(n, dtype=bool),
    }
    infeasible = 0
    filter_times = []
    mujoco.mj_forward(model, data)
    label = f"{scenario.name} {'filtered' if config.filtered else 'unfiltered'}"
    start = time.perf_counter()
    for k in tqdm(range(n), desc=label, unit="step", disable=not progress, mininterval=0.5):
        u_nominal = controller(data)
        if config.filtered:
            tic = time.perf_counter()
            env.step(u_nominal)
            filter_times.append(time.perf_counter() - tic)
            result = env.last_result
            rec["u"][k], rec["active"][k] = result.u, result.active
            infeasible += not result.feasible
        else:
            env.step(u_nominal)
            rec["u"][k] = u_nominal
        mujoco.mj_forward(model, data)
        rows = meter.rows(data)
        rec["t"][k] = (k + 1) * dt
        rec["q"][k], rec["qd"][k] = data.qpos, data.qvel
        rec["u_nominal"][k] = u_nominal
        rec["h"][k] = min(row.h for row in rows)
        rec["V"][k] = min(row.V for row in rows)
    wall = time.perf_counter() - start
    correction = np.linalg.norm(rec["u"] - rec["u_nominal"], axis=1)
    summary = {
        "scenario": scenario.name,
        "filter": config.filtered,
        "steps": n,
        "duration_s": n * dt,
        "timestep_s": dt,
        "time_headway_s": config.time_headway,
        "alpha_per_s": config.alpha,
        "discretization": config.discretization if config.filtered else None,
        "min_V": float(rec["V"].min()),
        "min_h": float(rec["h"].min()),
        "violation_steps": int(np.count_nonzero(rec["V"] < 0.0)),
        "filter_active_steps": int(np.count_nonzero(rec["active"])),
        "infeasible_steps": int(infeasible),
        "max_correction": float(correction.max()),
        "final_q": rec["q"][-1].tolist(),
        "final_V": float(rec["V"][-1]),
        "wall_time_s": wall,
        "wrapped_step_median_us": float(np.median(filter_times) * 1e6) if filter_times else None,
    }
    return Run(scenario, config, rec, summary, dt, base)


def save_run(run: Run, out: Path) -> None:
    """Write ``summary.json`` and ``trajectory.npz`` (keys ``TRAJECTORY_KEYS``) into ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    (out / "summary.json").write_text(json.dumps(run.summary, indent=2) + "\n")
    np.savez_compressed(out / "trajectory.npz", **run.trajectory)  # type: ignore[arg-type]
