"""The quantities of Eqs. 9-13 at one point of the robot, read from MuJoCo (design.md, "The math").

With no contact active, ``M(q) q̈ = B u + c`` where ``u = data.ctrl`` and
``c = c_act + qfrc_passive + qfrc_applied + Jᵀ xfrc_applied − qfrc_bias``. MuJoCo gathers all but
the actuator part in ``qfrc_smooth``, so ``c = qfrc_smooth − qfrc_actuator + c_act``.
"""

from __future__ import annotations

from typing import NamedTuple

import mujoco
import numpy as np
from numpy.typing import NDArray

from mjcbf.errors import InvalidParameterError, UnknownNameError, UnsupportedModelError
from mjcbf.safety import kernels
from mjcbf.safety.views import DataViews

Array = NDArray[np.float64]

_AFFINE_BIAS = (int(mujoco.mjtBias.mjBIAS_NONE), int(mujoco.mjtBias.mjBIAS_AFFINE))
_CONSTANT_MOMENT_JOINTS = (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE))


class PointState(NamedTuple):
    """Kinematics of the point p and the control-affine map of its acceleration.

    ``p̈ = J̇q̇ + J M⁻¹ (B u + c) = jdot_qdot + JMinvB @ u + JMinvc``. All in world coordinates.

    Attributes:
        p: Position [m]. Shape (3,).
        v: Velocity ṗ = J q̇ [m/s]. Shape (3,).
        jdot_qdot: J̇ q̇ [m/s^2]. Shape (3,).
        JMinvB: J M⁻¹ B [m/s^2 per ctrl unit]. Shape (3, nu).
        JMinvc: J M⁻¹ c [m/s^2]. Shape (3,).
    """

    p: Array
    v: Array
    jdot_qdot: Array
    JMinvB: Array
    JMinvc: Array


def resolve_point(model: mujoco.MjModel, point: str) -> tuple[str, int]:
    """``("site", id)`` or ``("body", id)`` for a site or body name; else list the names."""
    if not isinstance(point, str):  # mj_name2id would crash on anything else
        raise InvalidParameterError(f"point must be a site or body name (str), got {point!r}")
    site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, point)
    if site >= 0:
        return "site", int(site)
    body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, point)
    if body > 0:  # body 0 is the world: it never moves
        return "body", int(body)
    sites = [model.site(i).name for i in range(model.nsite) if model.site(i).name]
    bodies = [model.body(i).name for i in range(1, model.nbody) if model.body(i).name]
    raise UnknownNameError(
        f"unknown point {point!r}: it is neither a site nor a body of the model; "
        f"sites: {', '.join(sites) or '(none)'}; bodies: {', '.join(bodies) or '(none)'}"
    )


def check_affine_actuators(model: mujoco.MjModel) -> None:
    """Refuse actuators whose force is not affine in ctrl (activation dynamics, non-fixed gains
    or non-affine biases). Force limits are accepted: inside ``forcerange`` (and a joint's
    ``actuatorfrcrange``) the force is affine in ctrl, and :class:`mjcbf.safety.bounds.CtrlBox`
    keeps ctrl there."""
    for i in range(model.nu):
        name = model.actuator(i).name or f"#{i}"
        dyn = mujoco.mjtDyn(model.actuator_dyntype[i]).name
        gain = mujoco.mjtGain(model.actuator_gaintype[i]).name
        bias = mujoco.mjtBias(model.actuator_biastype[i]).name
        if model.actuator_dyntype[i] != mujoco.mjtDyn.mjDYN_NONE:
            raise UnsupportedModelError(
                f"actuator {name!r} has activation dynamics (dyntype {dyn}); the CBF needs "
                "force affine in ctrl: use motor, position, velocity or general actuators "
                "with dyntype='none'"
            )
        if model.actuator_gaintype[i] != mujoco.mjtGain.mjGAIN_FIXED:
            raise UnsupportedModelError(
                f"actuator {name!r} has gaintype {gain}; "
                "only fixed gains (gaintype='fixed') keep the force affine in ctrl"
            )
        if model.actuator_biastype[i] not in _AFFINE_BIAS:
            raise UnsupportedModelError(
                f"actuator {name!r} has biastype {bias}; "
                "only biastype 'none' or 'affine' keep the force affine in ctrl"
            )


def actuator_moment(model: mujoco.MjModel, data: mujoco.MjData, out: Array) -> Array:
    """Dense actuator moment (the transmission Jacobian) into ``out``. Shape (nu, nv)."""
    mujoco.mju_sparse2dense(
        out, data.actuator_moment, data.moment_rownnz, data.moment_rowadr, data.moment_colind
    )
    return out


def _constant_moment(model: mujoco.MjModel) -> Array | None:
    """The moment matrix when every actuator drives a hinge or slide joint directly, else None."""
    moment = np.zeros((model.nu, model.nv))
    for i in range(model.nu):
        if model.actuator_trntype[i] != mujoco.mjtTrn.mjTRN_JOINT:
            return None
        joint = int(model.actuator_trnid[i, 0])
        if model.jnt_type[joint] not in _CONSTANT_MOMENT_JOINTS:
            return None
        moment[i, model.jnt_dofadr[joint]] = model.actuator_gear[i, 0]
    return moment


class ActuatorMap:
    """``qfrc_actuator = B u + c_act`` for actuators affine in ctrl (design.md).

    ``B = actuator_momentᵀ diag(gain)`` [N m per ctrl unit], shape (nv, nu); constant (computed
    once) when every actuator drives a hinge or slide joint, else read from ``data`` each call.
    """

    def __init__(self, model: mujoco.MjModel) -> None:
        check_affine_actuators(model)
        self.model = model
        self.gain = model.actuator_gainprm[:, 0].copy()
        self.bias = model.actuator_biasprm[:, :3].copy()
        # joints with actuatorgravcomp: MuJoCo adds qfrc_gravcomp to qfrc_actuator there
        self.gravcomp = model.jnt_actgravcomp[model.dof_jntid].astype(np.float64)
        self.has_bias = bool(np.any(self.bias != 0.0) or np.any(self.gravcomp))
        constant = _constant_moment(model)
        self.constant = constant is not None
        self._moment = constant if constant is not None else np.zeros((model.nu, model.nv))
        self._B = (self._moment * self.gain[:, None]).T.copy()

    def B(self, data: mujoco.MjData) -> Array:
        """B(q) [N m per ctrl unit]. Shape (nv, nu). Valid after ``mj_forward``."""
        if not self.constant:
            actuator_moment(self.model, data, self._moment)
            np.multiply(self._moment.T, self.gain, out=self._B)
        return self._B

    def bias_force(self, data: mujoco.MjData) -> Array:
        """Each actuator's force at ctrl = 0, b0 + b1 length + b2 velocity [N or N m]. Shape (nu,).
        Inside its forcerange an actuator's force is gain · ctrl + this."""
        force = self.bias[:, 0] + self.bias[:, 1] * data.actuator_length
        return np.asarray(force + self.bias[:, 2] * data.actuator_velocity)

    def moment(self, data: mujoco.MjData) -> Array:
        """The actuator moment (transmission Jacobian). Shape (nu, nv). Valid after
        ``mj_forward``."""
        if not self.constant:
            actuator_moment(self.model, data, self._moment)
        return self._moment

    def c_act(self, data: mujoco.MjData) -> Array:
        """The part of qfrc_actuator that does not depend on ctrl [N m]: bias forces mapped to
        joints, momentᵀ (b0 + b1 length + b2 velocity), plus ``qfrc_gravcomp`` on joints with
        ``actuatorgravcomp`` (MuJoCo applies that compensation through the actuators)."""
        force = self.bias_force(data)
        return np.asarray(self.moment(data).T @ force + self.gravcomp * data.qfrc_gravcomp)

    def nonctrl_forces(
        self, data: mujoco.MjData, out: Array, forces: tuple[Array, Array] | None = None
    ) -> Array:
        """c of ``M q̈ = B u + c`` into ``out`` [N m], shape (nv,): every generalized force that
        is not proportional to ctrl, c = qfrc_smooth − qfrc_actuator + c_act (the one place c is
        computed; valid after ``mj_forward``). ``forces``: (qfrc_smooth, qfrc_actuator) of
        ``data``, where the caller keeps their views (``DataViews``)."""
        smooth, actuator = (data.qfrc_smooth, data.qfrc_actuator) if forces is None else forces
        np.subtract(smooth, actuator, out=out)
        if self.has_bias:
            out += self.c_act(data)
        return out


class AffineDynamics:
    """``M q̈ = B u + c``: M⁻¹B and M⁻¹c by one ``mj_solveM`` into a reused buffer (the one owner
    of c, through :meth:`ActuatorMap.nonctrl_forces`). Call after ``mj_forward``.

    Args:
        model: The MuJoCo model; its actuators must be affine in ctrl (refused otherwise).
    """

    def __init__(self, model: mujoco.MjModel) -> None:
        self.model = model
        self.actuators = ActuatorMap(model)
        nv, nu = model.nv, model.nu
        self._rhs = np.zeros((nu + 1, nv))  # rows: Bᵀ (set once when B is constant), then c
        self._rhs[:nu] = (
            self.actuators.B(mujoco.MjData(model)).T if self.actuators.constant else 0.0
        )
        self.sol = np.zeros((nu + 1, nv))  # M⁻¹ [Bᵀ; cᵀ], by mj_solveM
        self._c = self._rhs[nu]  # c = qfrc_smooth − qfrc_actuator + c_act [N m]
        self._nu = nu
        self._pinned_last = False  # True: rows of _rhs were zeroed by the last solve

    def __setstate__(self, state: dict[str, object]) -> None:
        """After unpickling: the row buffers are views again (pickle copies them apart)."""
        self.__dict__.update(state)
        self._c = self._rhs[self._nu]

    def solve(
        self, data: mujoco.MjData, pinned: tuple[NDArray[np.int64], Array] | None = None
    ) -> Array:
        """M⁻¹ [Bᵀ; cᵀ] as rows ((M⁻¹B)ᵀ, then (M⁻¹c)ᵀ) at the current state. Shape (nu + 1, nv).

        ``pinned``: actuators whose force is clamped for every ctrl in the box, and that force
        (``CtrlBox.pinned``): their columns of B are 0 and c holds the clamped force instead of
        their bias."""
        if not self.actuators.constant or self._pinned_last:
            self._rhs[: self._nu] = self.actuators.B(data).T
            self._pinned_last = False
        self.actuators.nonctrl_forces(data, self._c)
        if pinned is not None and pinned[0].size:
            idx, force = pinned
            moment = self.actuators.moment(data)[idx]
            self._c += moment.T @ (force - self.actuators.bias_force(data)[idx])
            self._rhs[idx] = 0.0
            self._pinned_last = True
        mujoco.mj_solveM(self.model, data, self.sol, self._rhs)
        return self.sol


class PointDynamics(AffineDynamics):
    """p, ṗ, J̇q̇, J M⁻¹ B and J M⁻¹ c at a site or body, from ``mj_jacSite``/``mj_jacBody``,
    ``mj_jacDot`` and ``mj_solveM``. Buffers are allocated once; call after ``mj_forward``.

    Args:
        model: The MuJoCo model.
        point: Name of a site or a body (a body's point is its frame origin, ``xpos``).
    """

    def __init__(self, model: mujoco.MjModel, point: str) -> None:
        self.kind, self.id = resolve_point(model, point)
        self.body = int(model.site_bodyid[self.id]) if self.kind == "site" else self.id
        super().__init__(model)
        self.jacs = np.zeros((6, model.nv))  # rows: J, then J̇ (mj_jacDot)
        self._jacp, self._jacdot = self.jacs[:3], self.jacs[3:]
        self._views = DataViews(self._point_views)  # what prepare reads of each data

    def __setstate__(self, state: dict[str, object]) -> None:
        """After unpickling: the row buffers are views again (pickle copies them apart)."""
        super().__setstate__(state)
        self._jacp, self._jacdot = self.jacs[:3], self.jacs[3:]

    def position(self, data: mujoco.MjData) -> Array:
        """p [m] as MuJoCo last computed it (after ``mj_kinematics``). Shape (3,)."""
        return data.site_xpos[self.id] if self.kind == "site" else data.xpos[self.id]

    def jacobian(self, data: mujoco.MjData) -> Array:
        """Translational Jacobian J = ∂p/∂q [m/rad], into a reused buffer. Shape (3, nv)."""
        if self.kind == "site":
            mujoco.mj_jacSite(self.model, data, self._jacp, None, self.id)
        else:
            mujoco.mj_jacBody(self.model, data, self._jacp, None, self.id)
        return self._jacp

    def prepare(self, data: mujoco.MjData) -> tuple[Array, Array, Array]:
        """Run the MuJoCo queries into the reused buffers ``jacs`` (J, J̇) and ``sol``
        (M⁻¹[Bᵀ; cᵀ]); return (p [m], qpos, qvel), views of ``data`` (``DataViews``). Valid
        after ``mj_forward``. The filter's hot path: the calls are written out rather than
        through ``position``/``jacobian``."""
        m = self.model
        p, qpos, qvel, smooth, actuator = self._views(data)
        if self.kind == "site":
            mujoco.mj_jacSite(m, data, self._jacp, None, self.id)
        else:
            mujoco.mj_jacBody(m, data, self._jacp, None, self.id)
        mujoco.mj_jacDot(m, data, self._jacdot, None, p, self.body)
        # solve(data) written out: the paper's hot path
        if not self.actuators.constant or self._pinned_last:
            self._rhs[: self._nu] = self.actuators.B(data).T
            self._pinned_last = False
        self.actuators.nonctrl_forces(data, self._c, (smooth, actuator))
        mujoco.mj_solveM(m, data, self.sol, self._rhs)
        return p, qpos, qvel

    def _point_views(self, data: mujoco.MjData) -> tuple[Array, ...]:
        """(p, qpos, qvel, qfrc_smooth, qfrc_actuator): the views ``prepare`` reads."""
        return self.position(data), data.qpos, data.qvel, data.qfrc_smooth, data.qfrc_actuator

    def evaluate(self, data: mujoco.MjData) -> PointState:
        """Everything the barriers need at the current state (valid after ``mj_forward``)."""
        p = self.prepare(data)[0].copy()
        nu = self._nu
        s = PointState(
            p=p, v=np.zeros(3), jdot_qdot=np.zeros(3), JMinvB=np.zeros((3, nu)), JMinvc=np.zeros(3)
        )
        kernels.point_rates(self.jacs, data.qvel, self.sol, s.v, s.jdot_qdot, s.JMinvB, s.JMinvc)
        return s
