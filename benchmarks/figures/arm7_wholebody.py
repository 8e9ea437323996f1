"""Render docs/img/arm7_wholebody.png: Arm7-v0 driven through its box, without and with the filter.

The same start and the same adversarial position targets (``Arm7Env.reaching_pose`` of the box's
centre) for 1 s; each panel is the frame where the robot came closest to the box, with that
distance (every robot–obstacle pair by ``mj_geomDistance``) written under it.

    MUJOCO_GL=egl .venv/bin/python benchmarks/figures/arm7_wholebody.py
"""

from __future__ import annotations

import os
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym
import mujoco
import numpy as np
from matplotlib.figure import Figure

import mjcbf
from mjcbf.safety.monitor import SafetyMonitor

OUT = Path(__file__).resolve().parents[2] / "docs" / "img" / "arm7_wholebody.png"
SEED, STEPS = 3, 50


def closest_frame(filtered: bool) -> tuple[np.ndarray, float]:
    env = gym.make(mjcbf.ARM7_ENV_ID, width=480, height=480).unwrapped
    obstacles, robot = [mjcbf.Geom("obstacle")], mjcbf.Subtree("link1")
    stepper = (
        mjcbf.SafeActionWrapper(env, obstacles, robot=robot, time_headway=0.2, alpha=10.0)
        if filtered
        else env
    )
    stepper.reset(seed=SEED)
    model, data = env.model, env.data
    monitor = SafetyMonitor(model, obstacles, robot=robot)
    box = data.geom_xpos[model.geom("obstacle").id].copy()
    target = env.reaching_pose(box)  # type: ignore[attr-defined]
    renderer = mujoco.Renderer(model, 480, 480)
    best, frame = np.inf, np.zeros((480, 480, 3), np.uint8)
    for _ in range(STEPS):
        stepper.step(target.astype(np.float32))
        V = monitor.distance(data)
        if V < best:
            renderer.update_scene(data, camera="overview")
            best, frame = V, renderer.render().copy()
    renderer.close()
    env.close()
    return frame, best


def main() -> None:
    fig = Figure(figsize=(8, 4.4), dpi=100)
    for i, filtered in enumerate((False, True)):
        frame, V = closest_frame(filtered)
        ax = fig.add_subplot(1, 2, i + 1)
        ax.imshow(frame)
        ax.set_axis_off()
        label = "SafeActionWrapper(robot=Subtree('link1'))" if filtered else "no filter"
        ax.set_title(f"{label}\nclosest: V = {V * 1000:+.1f} mm", fontsize=10)
    fig.tight_layout()
    fig.savefig(OUT)
    print(OUT)


if __name__ == "__main__":
    main()
