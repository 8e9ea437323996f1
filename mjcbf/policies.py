"""Nominal policies for runs and benchmarks on any MuJoCo env: random, and adversarial (towards an
obstacle geom). Each is ``policy(k, data) -> action`` for control step k."""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import mujoco
import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]
Policy = Callable[[int, mujoco.MjData], Array]

HOLD = 0.1  # [s] the random policy holds each action this long
_POSITION_STEP = 1.0  # [rad or m] the Jacobian adversary's target offset for position servos
_FAR = 1e6  # [m] distmax for the adversary's witness query: every pair is measured
_TINY = 1e-9  # [m]


def action_box(env: Any) -> tuple[Array, Array]:
    """The env's action space bounds (low, high), float64."""
    space = env.action_space
    return np.asarray(space.low, dtype=np.float64), np.asarray(space.high, dtype=np.float64)


def random_policy(env: Any, rng: np.random.Generator, n_ctrl: int) -> Policy:
    """Actions uniform in the action space (±1 where unbounded), each held :data:`HOLD` seconds,
    drawn from ``rng``, for ``n_ctrl`` control steps."""
    lo, hi = action_box(env)
    lo, hi = np.where(np.isfinite(lo), lo, -1.0), np.where(np.isfinite(hi), hi, 1.0)
    period = float(env.model.opt.timestep) * int(env.frame_skip)
    n_holds = math.ceil(n_ctrl * period / HOLD + 1e-9)
    table = rng.uniform(lo, hi, size=(n_holds, lo.size))

    def policy(k: int, data: mujoco.MjData) -> Array:
        return np.asarray(table[min(int(k * period / HOLD + 1e-9), n_holds - 1)])

    return policy


def towards_obstacle(
    env: Any, obstacle: int, robot: tuple[int, ...] | None, point: str | None
) -> Policy:
    """The ctrl that pushes the robot towards geom ``obstacle``, at every control step.

    The pushed point is the robot geoms' witness point nearest to the obstacle (``robot``), or
    the point itself (``point``); n is the unit vector from it to the obstacle's witness point
    (the geom's centre when they touch) and g = Jᵀ n its joint-space direction. Actuators on
    joints get, scaled by s = gear sign · g_dof / ‖g‖∞: position servos (affine bias with
    biasprm[1] < 0) the target q + :data:`_POSITION_STEP` · s, the others the middle of their
    action range plus s times its half-width; every action is clipped to the action space.
    """
    from mjcbf.safety.dynamics import resolve_point
    from mjcbf.safety.shapes import point_geom_distance

    model = env.model
    lo, hi = action_box(env)
    kind, pid = ("", -1) if point is None else resolve_point(model, point)
    fromto, jac = np.zeros(6), np.zeros((3, model.nv))
    normal_out, witness_out = np.zeros(3), np.zeros(3)
    on_joint = (int(mujoco.mjtTrn.mjTRN_JOINT), int(mujoco.mjtTrn.mjTRN_JOINTINPARENT))
    joint = [
        int(model.actuator_trnid[a, 0]) if model.actuator_trntype[a] in on_joint else -1
        for a in range(model.nu)
    ]
    position_like = [
        model.actuator_biastype[a] == mujoco.mjtBias.mjBIAS_AFFINE
        and model.actuator_biasprm[a, 1] < 0.0
        for a in range(model.nu)
    ]
    mid = 0.5 * (np.where(np.isfinite(lo), lo, 0.0) + np.where(np.isfinite(hi), hi, 0.0))
    half = 0.5 * np.where(np.isfinite(hi - lo), hi - lo, 2.0)

    def push(data: mujoco.MjData) -> tuple[Array, Array, int]:
        """(point pushed [m], unit direction to the obstacle, its body)."""
        if robot is None:
            p = data.site_xpos[pid] if kind == "site" else data.xpos[pid]
            body = int(model.site_bodyid[pid]) if kind == "site" else pid
            point_geom_distance(model, data, obstacle, np.asarray(p), normal_out, witness_out)
            return np.array(p), -normal_out.copy(), body  # n points out of the obstacle
        best, witness, other, body = math.inf, np.zeros(3), np.zeros(3), 0
        for g in robot:
            d = mujoco.mj_geomDistance(model, data, g, obstacle, _FAR, fromto)
            if d < best:
                best, body = d, int(model.geom_bodyid[g])
                witness, other = fromto[:3].copy(), fromto[3:].copy()
        gap = other - witness
        norm = float(np.linalg.norm(gap))
        if norm <= _TINY:
            gap, norm = data.geom_xpos[obstacle] - witness, float(np.linalg.norm(gap))
        return witness, gap / max(norm, _TINY), body

    def policy(k: int, data: mujoco.MjData) -> Array:
        p, n, body = push(data)
        mujoco.mj_jac(model, data, jac, None, p, body)
        g_q = jac.T @ n
        scale = float(np.max(np.abs(g_q))) or 1.0
        u = mid.copy()
        for a, j in enumerate(joint):
            if j < 0:
                continue
            push_q = g_q[model.jnt_dofadr[j]] / scale  # along the joint
            if position_like[a]:  # a joint target, through the servo's own gear
                target = data.qpos[model.jnt_qposadr[j]] + _POSITION_STEP * push_q
                u[a] = servo_ctrl(model, a, target)
            else:  # a force along the actuator's length: the gear's sign turns it
                u[a] = mid[a] + half[a] * float(np.sign(model.actuator_gear[a, 0])) * push_q
        return np.asarray(np.clip(u, lo, hi))

    return policy


def servo_ctrl(model: mujoco.MjModel, actuator: Any, target: Any) -> Any:
    """The ctrl at which an affine (position-like) servo on a joint holds the joint at
    ``target`` [rad or m]: its force gain·ctrl + b₀ + b₁·(gear·q) + b₂·(gear·q̇) is zero at
    q = target at rest, so ctrl = −(b₀ + b₁·gear·target) / gain (= target for MJCF's
    ``position``; for Arm7Reach's normalized servos (target − c) / s). ``actuator`` and
    ``target`` may be arrays."""
    gain = model.actuator_gainprm[actuator, 0]
    b0, b1 = model.actuator_biasprm[actuator, 0], model.actuator_biasprm[actuator, 1]
    stiffness = -b1 * model.actuator_gear[actuator, 0]
    plain = (b0 == 0.0) & (stiffness == gain)  # MJCF's position servo: ctrl is the target, exactly
    return np.where(plain, target, (stiffness * target - b0) / gain)


def adversarial_policy(
    env: Any, obstacle: int, robot: tuple[int, ...] | None, point: str | None
) -> Policy:
    """Through geom ``obstacle``: the constant servo targets ``env.reaching_pose(c)`` (c its
    centre at the current state) as ctrl (:func:`servo_ctrl`), clipped to the action space, when
    the env has ``reaching_pose`` (each actuator a servo on a joint); otherwise
    :func:`towards_obstacle`."""
    model, data = env.model, env.data
    mujoco.mj_forward(model, data)
    reaching_pose = getattr(env, "reaching_pose", None)
    if callable(reaching_pose):
        lo, hi = action_box(env)
        q = np.asarray(reaching_pose(data.geom_xpos[obstacle].copy()))
        qpos = q[model.jnt_qposadr[model.actuator_trnid[:, 0]]]
        target = np.clip(servo_ctrl(model, np.arange(model.nu), qpos), lo, hi)
        return lambda k, d: target
    return towards_obstacle(env, obstacle, robot, point)
