"""The braking shield: torque limits without losing feasibility, by a braking controller and the
set of states it certifies.

Under ctrl bounds the time-headway CBF (Eq. 8) is not a valid CBF: a state can satisfy h̃ ≥ 0 and
still be moving too fast for the bounded torques to stop the point before V = 0 (measured: the
sampled-data filter under ±40 N m violates in 12.5 % of the violation benchmark's 1 ms episodes,
always after steps where no ctrl in the box met the rows). The fix here is the backup-set idea of
Gurriet et al. (2018) and Wabersich & Zeilinger (2018), on MuJoCo's own integrator:

* The **braking controller** π_b brakes every joint at rate k while compensating every force that
  is not ctrl (gravity, Coriolis, passive, applied): ``u_b = clip(B⁺ (−k M q̇ − c))``, held for
  T_b = H T (H whole control periods, T_b ≈ ``BRAKE_HOLD`` s: a new braking ctrl every physics
  step would cost more than the physics), with ``k = min(k_max, 1/(2 T_b))`` so that the held
  action does not overshoot (k T_b ≤ 1/2).
* A state x is **certified** when π_b, simulated from x with MuJoCo's ``mj_step`` exactly as the env
  will run it, brings the arm to rest — ‖q̇‖∞ ≤ ``rest_speed`` with its holding ctrl strictly
  inside the bounds — within ``horizon`` seconds, with V ≥ ε after *every* physics step on the way,
  and V at rest ≥ the tip travel that the remaining speed can still give, 2 ‖J‖ ‖q̇‖ / k. At rest
  π_b is unsaturated, so M q̈ = −k M q̇ and the remaining joint travel is ‖q̇‖/k (the factor 2
  covers the zero-order hold and the change of M along the way).
* **The shield**: a candidate ctrl u (the CBF-QP's answer) is applied only when the state it
  reaches after one period, x_{k+1}(u), is certified and V ≥ ε after every physics step of that
  period. Otherwise the answer is moved towards π_b(x_k), u(λ) = u + λ (u_b − u), with the
  smallest λ found by bisection that passes, where u_b is the action of the braking plan that
  certified x_k (π_b of the state where its current hold began). λ = 1 always passes from a
  certified x_k: x_{k+1} is then the next state of x_k's own braking rollout, whose tail is a
  braking rollout to rest (same simulator, same held actions). Hence certified states stay
  certified, V ≥ ε at every physics step, and the constraint set is never empty (forward
  invariance, exact up to the determinism of ``mj_step``).

Assumptions (``docs/sampled_data.md``): the env steps MuJoCo with ``mj_step`` and the action as
``ctrl`` held for ``period_steps`` physics steps (as Gymnasium's ``MujocoEnv`` does); no contact on
the arm and no other agent moves the obstacles (the rollout sees the future only as the model
predicts it); actuators affine in ctrl; the holding ctrl must fit the bounds (an arm that gravity
overpowers cannot be certified anywhere, and the filter says so: ``feasible=False``).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import mujoco
import numpy as np
from numpy.typing import NDArray

from mjcbf.safety.bounds import CtrlBox
from mjcbf.safety.dynamics import AffineDynamics
from mjcbf.safety.geometry import Clearance, MinDistance
from mjcbf.safety.sampled import (
    OnePeriodPrediction,
    clear_instabilities,
    instabilities,
    usable_state,
)
from mjcbf.validate import positive

Array = NDArray[np.float64]
MARGIN = 1e-9  # ε [m]: V after every physics step must stay at least this far out
HOLD_FRACTION = 0.9  # at rest the holding ctrl must lie within this fraction of the bounds
BRAKE_HOLD = 0.01  # [s] T_b: the braking ctrl is recomputed every ceil(T_b / T) control periods
BISECTION_STEPS = 2  # λ found to 1/4 of the way to π_b (each step costs one braking rollout)
SETTLE_TRAVEL = 0.05  # [rad or m] the braking has settled once 2‖q̇‖/k is below this


class Certificate(NamedTuple):
    """The braking rollout from one state.

    Attributes:
        certified: True when the rollout reached rest safely (see the module docstring).
        min_V: min over the rollout's physics steps of V [m].
        stop_time: Time the rollout took to settle, or how far it got [s].
        reason: "rest" when certified, else "violation", "horizon", "hold" (at rest but the
            holding ctrl saturates) or "unstable" (MuJoCo found NaN or huge values on the way).
    """

    certified: bool
    min_V: float
    stop_time: float
    reason: str


class ShieldResult(NamedTuple):
    """What the shield did with a candidate ctrl.

    Attributes:
        u: The applied ctrl [ctrl units]. Shape (nu,).
        weight: λ: 0 = the candidate itself, 1 = the braking plan's ctrl.
        certified: True when u leads to a certified state with V ≥ ε on the way.
    """

    u: Array
    weight: float
    certified: bool


class BrakingShield:
    """Certify states by a braking rollout and shield a candidate ctrl with it.

    Args:
        model: The MuJoCo model (its integrator and timestep are the ones simulated).
        dynamics: ``M q̈ = B u + c`` of the model (``mjcbf.safety.dynamics``).
        clearance: The barriers that must keep V ≥ ε (``mjcbf.safety.geometry``).
        box: The ctrl box, force limits included (``mjcbf.safety.bounds``).
        period_steps: Physics steps per control period N (the env's frame skip).
        horizon: Longest braking rollout [s].
        rest_speed: ‖q̇‖∞ below which the arm counts as at rest [rad/s or m/s].
        max_rate: k_max, the largest braking rate [1/s].
        prediction: The sampled-data condition's one-period prediction, whose last simulated
            period the period check reuses when it is the same (start, ctrl); None: none.
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        dynamics: AffineDynamics,
        clearance: Clearance,
        box: CtrlBox,
        period_steps: int,
        horizon: float = 3.0,
        rest_speed: float = 1e-3,
        max_rate: float = 100.0,
        prediction: OnePeriodPrediction | None = None,
    ) -> None:
        self.model, self.dynamics, self.clearance, self.box = model, dynamics, clearance, box
        self.prediction = prediction
        self.n_steps = int(period_steps)
        self.period = float(model.opt.timestep) * self.n_steps  # T [s]
        self.hold_periods = max(1, round(BRAKE_HOLD / self.period))  # H
        hold = self.hold_periods * self.period  # T_b [s]
        self.rate = min(positive("max_rate", max_rate, "[1/s]"), 0.5 / hold)  # k [1/s]
        self.horizon = positive("horizon", horizon, "[s]")
        self.rest_speed = positive("rest_speed", rest_speed, "[rad/s]")
        self._max_holds = max(1, int(np.ceil(self.horizon / hold)))
        self._scratch = mujoco.MjData(model)
        self._min_V = MinDistance(clearance, self._scratch)  # V after each physics step
        self._spec = int(mujoco.mjtState.mjSTATE_INTEGRATION)
        size = mujoco.mj_stateSize(model, self._spec)
        self._start, self._next = np.zeros(size), np.zeros(size)
        self._certified_next = np.full(size, np.nan)  # x_{k+1} of the last certified answer
        self._held = np.zeros(model.nu)  # the braking plan's ctrl in its current hold
        self._phase = 0  # control periods of the current hold done (0: a new hold starts)
        self._Mqd, self._c = np.zeros(model.nv), np.zeros(model.nv)
        # where the holding ctrl must lie at rest: the box less (1 − HOLD_FRACTION) of its span
        self._hold_box = None if box.moves else _hold_box(*box.at(self._scratch))
        self._B_pinv: Array | None = None

    # -- the braking controller -------------------------------------------------------------
    def braking_ctrl(self, data: mujoco.MjData) -> tuple[Array, Array]:
        """(u_b clipped to the bounds, u_b unclipped) = B⁺(−k M q̇ − c) at the current state
        [ctrl units]; ``data`` must be current (``mj_forward``)."""
        m, actuators = self.model, self.dynamics.actuators
        mujoco.mj_mulM(m, data, self._Mqd, data.qvel)
        c = actuators.nonctrl_forces(data, self._c)
        if self._B_pinv is None or not actuators.constant:
            self._B_pinv = np.asarray(np.linalg.pinv(actuators.B(data)), dtype=np.float64)
        raw = self._B_pinv @ (-self.rate * self._Mqd - c)
        lo, hi = self.box.at(data)
        return np.minimum(np.maximum(raw, lo), hi), raw

    # -- certification ------------------------------------------------------------------------
    def certify(self, data: mujoco.MjData) -> Certificate:
        """Whether the state of ``data`` is certified (the module docstring); ``data`` is not
        changed."""
        mujoco.mj_getState(self.model, data, self._start, self._spec)
        return self._rollout_from(self._start)

    def _rollout_from(self, state: Array) -> Certificate:
        """The braking rollout from a saved integration state (a new hold starts there), on the
        scratch data."""
        m, s = self.model, self._scratch
        mujoco.mj_setState(m, s, state, self._spec)
        clear_instabilities(s)
        mujoco.mj_forward(m, s)
        certificate = self._braking_rollout(s)
        if instabilities(s):  # MuJoCo reset the unstable scratch data: proves nothing
            return Certificate(False, certificate.min_V, certificate.stop_time, "unstable")
        return certificate

    def _braking_rollout(self, s: mujoco.MjData) -> Certificate:
        """The braking plan from the state of the scratch data ``s`` (see ``_rollout_from``)."""
        m = self.model
        if not usable_state(s):  # MuJoCo's first step would reset it: proves nothing
            return Certificate(False, math.nan, 0.0, "unstable")
        min_V = self._min_V()
        if not min_V >= MARGIN:  # NaN fails too
            return Certificate(False, min_V, 0.0, "violation")
        n_hold = self.hold_periods * self.n_steps
        for hold in range(self._max_holds):
            u, raw = self.braking_ctrl(s)
            rest = self._at_rest(s, raw)
            t = hold * n_hold * float(m.opt.timestep)
            if rest is not None:
                return rest._replace(min_V=min(min_V, rest.min_V), stop_time=t)
            s.ctrl[:] = u
            lowest = self._steps(n_hold)
            min_V = min(min_V, lowest)
            if lowest < MARGIN:
                return Certificate(False, min_V, t, "violation")
            mujoco.mj_forward(m, s)
        return Certificate(False, min_V, self.horizon, "horizon")

    def _at_rest(self, s: mujoco.MjData, raw: Array) -> Certificate | None:
        """A Certificate when the braking has settled — π_b unsaturated (within
        ``HOLD_FRACTION`` of the bounds) and the remaining joint travel 2‖q̇‖/k below
        ``SETTLE_TRAVEL`` — else None (keep braking). Settled, M q̈ = −k M q̇: what is left of the
        motion moves the point at most 2 ‖J‖ ‖q̇‖ / k, which V must cover. At rest
        (‖q̇‖∞ ≤ ``rest_speed``) a saturated hold or too small a V ends the rollout uncertified.
        For several barriers each must cover its own travel (``Clearance.settled_margin``)."""
        speed = math.sqrt(float(s.qvel @ s.qvel))
        if 2.0 * speed > SETTLE_TRAVEL * self.rate:
            return None
        at_rest = float(np.max(np.abs(s.qvel))) <= self.rest_speed
        lo, hi = self._hold_box if self._hold_box is not None else _hold_box(*self.box.at(s))
        if not (np.all(raw >= lo) and np.all(raw <= hi)):  # saturated (or NaN)
            return Certificate(False, np.inf, 0.0, "hold") if at_rest else None
        V = self._min_V()
        if not self.clearance.settled_margin(s, speed, self.rate) >= MARGIN:  # NaN fails
            return Certificate(False, V, 0.0, "violation") if at_rest else None
        return Certificate(True, V, 0.0, "rest")

    def _period(self, u: Array) -> bool:
        """One period from the saved start state with u held, its end state into ``_next``;
        True when V ≥ ε after every physics step of it."""
        if self.prediction is not None:  # the nominal check may have just simulated it
            min_V = self.prediction.simulated(self._start, u, self._next)
            if min_V is not None:
                return min_V >= MARGIN
        m, s = self.model, self._scratch
        mujoco.mj_setState(m, s, self._start, self._spec)
        s.ctrl[:] = u
        clear_instabilities(s)
        safe = self._steps(self.n_steps) >= MARGIN and not instabilities(s)
        mujoco.mj_getState(m, s, self._next, self._spec)
        return safe

    def _steps(self, n: int) -> float:
        """Up to n ``mj_step`` of the scratch data with its ctrl held; min over them of V after
        each physics step [m], −inf for a NaN V (fails closed). It stops at the first V < ε
        (that period or rollout fails)."""
        m, s, min_V_of = self.model, self._scratch, self._min_V
        lowest = math.inf
        for _ in range(n):
            mujoco.mj_step(m, s)
            mujoco.mj_kinematics(m, s)
            V = min_V_of()
            if not V >= lowest:  # lower, or NaN
                lowest = V if V == V else -math.inf
                if not lowest >= MARGIN:
                    break
        return lowest

    def _next_is_certified(self, u: Array) -> bool:
        """u keeps V ≥ ε over the period and x_{k+1}(u) is certified."""
        return self._period(u) and self._rollout_from(self._next).certified

    # -- the shield ---------------------------------------------------------------------------
    def shield(self, data: mujoco.MjData, u: Array) -> ShieldResult:
        """The candidate ``u`` if it keeps the state certified, else u moved towards the braking
        plan by the smallest λ found that does; ``data`` must be current (``mj_forward``)."""
        mujoco.mj_getState(self.model, data, self._start, self._spec)
        # on the plan of the last answer (else the env was reset or moved: certify anew)
        known = bool(np.array_equal(self._start, self._certified_next))
        if self._next_is_certified(u):
            return self._accept(u, 0.0, phase=0)
        if not known or self._phase == 0:  # a new hold of the plan starts here
            self._held[:] = self.braking_ctrl(data)[0]
        if not known:
            if not self._rollout_from(self._start).certified:
                self._certified_next[:] = np.nan
                return ShieldResult(u=self._held.copy(), weight=1.0, certified=False)
            self._phase = 0
        u_b = self._held.copy()
        lo_w, hi_w = 0.0, 1.0  # λ = lo_w fails, λ = hi_w passes
        for _ in range(BISECTION_STEPS):
            mid = 0.5 * (lo_w + hi_w)
            if self._next_is_certified(u + mid * (u_b - u)):
                hi_w = mid
            else:
                lo_w = mid
        if hi_w == 1.0:  # on the plan: one period further into its hold
            chosen, phase = u_b, (self._phase + 1) % self.hold_periods
        else:
            chosen, phase = u + hi_w * (u_b - u), 0
        # its period again, into _next (the last check may have been another λ); it fails only
        # if mj_step is not deterministic: then say so and brake
        if not self._period(chosen):
            self.forget()
            return ShieldResult(u=u_b, weight=1.0, certified=False)
        return self._accept(chosen, hi_w, phase=phase)

    def forget(self) -> None:
        """Forget the braking plan (a new episode: the start is certified anew)."""
        self._certified_next[:] = np.nan
        self._phase = 0

    def _accept(self, u: Array, weight: float, phase: int) -> ShieldResult:
        """Keep x_{k+1}(u) (left in ``_next``) and the plan's phase there."""
        self._certified_next[:] = self._next
        self._phase = phase
        return ShieldResult(u=u, weight=weight, certified=True)


def _hold_box(lo: Array, hi: Array) -> tuple[Array, Array]:
    """The ctrl box shrunk by (1 − ``HOLD_FRACTION``)/2 of its span at each side (an infinite
    side stays infinite) [ctrl units]."""
    span = np.where(np.isfinite(hi - lo), hi - lo, 0.0)
    shrink = (1.0 - HOLD_FRACTION) * span / 2.0
    return lo + shrink, hi - shrink
