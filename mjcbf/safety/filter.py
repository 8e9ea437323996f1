"""``CBFFilter``: the time-headway CBF-QP of Eq. 15, built from a MuJoCo model."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import NamedTuple, cast

import mujoco
import numpy as np
from numpy.typing import NDArray

from mjcbf.errors import FrozenAttributeError, InvalidActionError, InvalidParameterError
from mjcbf.safety import kernels
from mjcbf.safety.barriers import (
    BarrierRow,
    HalfSpace,
    Obstacle,
    Sphere,
    barrier_rows,
    check_obstacles,
    pack_obstacles,
)
from mjcbf.safety.bounds import Bounds, CtrlBox, check_box, resolve_ctrl_bounds
from mjcbf.safety.conditions import ContinuousCondition, SampledCondition
from mjcbf.safety.dynamics import AffineDynamics, PointDynamics
from mjcbf.safety.geometry import (
    Clearance,
    Constraint,
    Geom,
    GeomPairs,
    GeomSpheres,
    JointLimits,
    PointGeoms,
    PointObstacles,
    Robot,
    Subtree,
    check_measurable,
    geom_id,
    resolve_robot,
    self_collision_pairs,
)
from mjcbf.safety.guard import Frozen, ModelCheck, OneCallAtATime
from mjcbf.safety.qp import (
    FEASIBILITY_TOL,
    QP,
    DaqpQP,
    OsqpQP,
    QpsolversQP,
    Solution,
    build_qp,
    project_halfspace,
    project_halfspace_box,
    row_slack,
)
from mjcbf.safety.sampled import MAX_VALUE, OnePeriodPrediction, usable_state
from mjcbf.safety.shield import BrakingShield, Certificate, ShieldResult
from mjcbf.validate import choice, flag, integer, pair, positive, require, text, texts

Array = NDArray[np.float64]
Alpha = float | Callable[[float], float]
MultiRowSolver = DaqpQP | OsqpQP | QpsolversQP
DISCRETIZATIONS = ("continuous", "sampled")
SHIELDS = ("auto", "on", "off")
# [physics steps] the longest control period T: every call simulates it (MuJoCo's prediction and
# the braking shield's rollouts: ~1 s a call at 10⁴ steps on the paper's arm, a 10⁷ period hangs
# a call for a quarter of an hour); the benchmarks use at most 20, Gymnasium's MuJoCo envs 5
MAX_PERIOD_STEPS = 10_000
PERIOD_STEPS_WHY = (
    "physics steps per control period, each simulated by every call; the benchmarks use <= 20"
)
_BOUNDS_VALID = "'auto', None or (lo, hi): two arrays of real numbers [ctrl units]"
_BOX_VALID = "(lo, hi): two arrays of real numbers [ctrl units], or (None, None)"
_ALPHA_VALID = "a gain > 0 [1/s] (a finite number) or an extended class-K callable"
_RELINEARIZE = 1e-3  # [ctrl units] re-linearize the sampled-data rows when u moved further


class FilterResult(NamedTuple):
    """What the filter did in one call.

    Attributes:
        u: Applied ctrl (always finite) [ctrl units]. Shape (nu,).
        active: True when u differs from the nominal action.
        h: min over the barriers of h̃ = V + τ_d V̇ (Eq. 8) at the call [m].
        V: min over the barriers of the distance to the surface [m].
        correction: ‖u − û‖ [ctrl units].
        feasible: True when u keeps the filter's guarantee for the coming control period: its
            rows hold within the ctrl box, or, with the braking shield, u leads to a certified
            state (the rows alone may then be missed: ``slack`` > 0). False: the best effort;
            always False when the state is already inside (V < 0) or not finite.
        status: "nominal" (û already safe), "filtered" (u differs from û and is feasible), or
            "infeasible".
        slack: max over rows of b − L u ≥ 0: how far the rows are missed [m/s].
        solver: The solver that produced u.
        nearest: The barrier of least V at the call (``CBFFilter.clearance.names``: an obstacle,
            "robot geom|obstacle geom", or "joint:lo"/"joint:hi").
        shield: What the braking shield did (``mjcbf.safety.shield.ShieldResult``: its weight λ,
            0 = the QP's answer, 1 = the braking plan, and whether u is certified), or None
            without the shield.
        constraint_force: max |qfrc_constraint| at the call [N or N m]: contacts, joint limits
            and equalities acting on the model (0.0 when MuJoCo has no active constraint). The
            sampled-data prediction and the shield simulate them (``mj_step``); the continuous
            condition's rows leave them out, so its answer is exact only where this is 0.
    """

    u: Array
    active: bool
    h: float
    V: float
    correction: float
    feasible: bool
    status: str
    slack: float
    solver: str
    nearest: str = ""
    shield: ShieldResult | None = None
    constraint_force: float = 0.0


def _alpha_function(alpha: Alpha) -> Callable[[float], float]:
    if callable(alpha):
        return CheckedAlpha(alpha)
    gain = float(alpha)
    if not math.isfinite(gain) or gain <= 0.0:
        raise InvalidParameterError(
            f"alpha must be a gain > 0 [1/s] or an extended class-K callable, got {alpha!r}"
        )
    return LinearAlpha(gain)


class _FixedAlpha:
    """α is fixed once built: the conditions and the compiled rows keep what they were built
    with, so assigning to its parameters raises ``FrozenAttributeError``."""

    __slots__ = ()

    def __setattr__(self, name: str, value: object) -> None:
        raise FrozenAttributeError(
            f"{type(self).__name__}.{name} is fixed at construction: build a new filter with alpha="
        )

    def __delattr__(self, name: str) -> None:
        self.__setattr__(name, None)


class CheckedAlpha(_FixedAlpha):
    """A user's α, called as given; a value that is not a finite number raises an error naming
    α (so that no NaN ever reaches the QP)."""

    __slots__ = ("fn",)
    fn: Callable[[float], float]

    def __init__(self, fn: Callable[[float], float]) -> None:
        object.__setattr__(self, "fn", fn)

    def __reduce__(self) -> tuple[type[CheckedAlpha], tuple[Callable[[float], float]]]:
        return (type(self), (self.fn,))

    def __call__(self, h: float) -> float:
        if not math.isfinite(h):  # the state's own values are beyond float range, not α's fault
            return math.nan  # a NaN row: never met, so the answer is infeasible
        try:
            value = float(self.fn(h))
        except (TypeError, ValueError, ArithmeticError) as err:
            raise InvalidParameterError(
                f"alpha must return a finite number, got an error for h̃ = {h!r}: {err!r}"
            ) from err
        if not math.isfinite(value):
            raise InvalidParameterError(
                f"alpha returned {value!r} for h̃ = {h!r}; α must be an extended class-K function "
                "that returns finite numbers"
            )
        return value


class LinearAlpha(_FixedAlpha):
    """α(h̃) = γ h̃ [1/s] (a class, not a lambda, so that filters pickle)."""

    __slots__ = ("gain",)
    gain: float

    def __init__(self, gain: float) -> None:
        object.__setattr__(self, "gain", gain)

    def __reduce__(self) -> tuple[type[LinearAlpha], tuple[float]]:
        return (type(self), (self.gain,))

    def __call__(self, h: float) -> float:
        return self.gain * h


def _read_only_views(bounds: tuple[Array, Array] | None) -> tuple[Array, Array] | None:
    """Views of the bounds that cannot be written (``CBFFilter.bounds``; made at each read, so
    that they stay read-only after pickling, which does not keep NumPy's flag)."""
    if bounds is None:
        return None
    lo, hi = bounds[0].view(), bounds[1].view()
    lo.setflags(write=False)
    hi.setflags(write=False)
    return lo, hi


class CBFFilter:
    """Minimally change a nominal ctrl so that a point of the robot stays out of every obstacle.

    Each obstacle gives one row ``L u + a + α(h̃) ≥ 0`` of the time-headway CBF (Eqs. 8-13);
    the filter solves Eq. 15, ``min ‖u − û‖²`` over those rows and the ctrl bounds. One row is
    solved exactly in closed form (a projection; with bounds, an exact 1-D search over its KKT
    multiplier); several rows with a dual active-set method: compiled into the rows' kernel on
    the continuous path of a point (``mjcbf.safety.activeset``), else DAQP; or with OSQP (one
    problem, updated and warm-started) or any solver qpsolvers knows.

    Args:
        model: MuJoCo model; its actuators must be affine in ctrl (refused otherwise; force
            limits are kept by the ctrl box of ``mjcbf.safety.bounds``).
        obstacles: Sphere, HalfSpace and Geom (a geom of the model, followed as it moves)
            keep-out regions.
        point: Site or body whose position p is kept out (default "end_effector"); or
        robot: the robot's geoms, ``mjcbf.Subtree("body")`` or a list of geom names: every one of
            them is kept out of every obstacle (``mjcbf.safety.geometry``). Not both.
        time_headway: τ_d of Eq. 8 [s] (1.8 in the paper).
        alpha: Gain γ of α(h̃) = γ h̃ [1/s], or an extended class-K callable.
        ctrl_bounds: "auto" (the model's ctrlrange where limited), None (unbounded: only on a
            model whose actuators MuJoCo does not clamp, e.g. ``ArmParameters(ctrl_limited=
            False)``), or (lo, hi) within the ctrlrange.
        solver: "auto" (closed form for one row; several rows of the continuous condition for
            a point (no ``robot=``, ``self_collision`` or ``joint_limits``) against ``Sphere``/
            ``HalfSpace`` obstacles, with α linear and a fixed ctrl box (no actuator
            ``forcerange``): the compiled dual active-set method of ``mjcbf.safety.activeset``,
            with DAQP where it reports the rows infeasible or round-off stops it; DAQP
            otherwise), "osqp" (one persistent, warm-started OSQP problem), or any solver name
            qpsolvers knows (rebuilt each call).
        discretization: "continuous" (the paper's condition dh̃/dt + α(h̃) ≥ 0 at the sample) or
            "sampled" (h̃(x_{k+1}(u)) ≥ h̃ − T α(h̃) on MuJoCo's own prediction of the next
            control period, see ``mjcbf.safety.sampled``).
        period_steps: Physics steps per control period T (the env's frame skip), for "sampled";
            at most ``MAX_PERIOD_STEPS`` (10⁴: each call simulates the period).
        shield: The braking shield of ``mjcbf.safety.shield``: "auto" (on when the
            discretization is "sampled" and ctrl is bounded: the answer is moved towards a
            braking controller whenever the state it leads to could not be braked to rest
            safely), "on" (whenever "sampled"), or "off".
        self_collision: Also keep the robot's geoms apart, the pairs MuJoCo would collide.
        joint_limits: Also keep every limited hinge and slide joint inside its range.
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        obstacles: Sequence[Obstacle] | Obstacle,
        point: str | None = None,
        time_headway: float = 1.8,
        alpha: Alpha = 1.0,
        ctrl_bounds: Bounds = "auto",
        solver: str = "auto",
        discretization: str = "continuous",
        period_steps: int = 1,
        shield: str = "auto",
        *,
        robot: Robot | None = None,
        self_collision: bool = False,
        joint_limits: bool = False,
    ) -> None:
        require("model", model, mujoco.MjModel, "a mujoco.MjModel")
        self.model = model
        self._obstacles = check_obstacles(obstacles)  # type: ignore[arg-type]
        self._check = ModelCheck(model)  # data of this model only (mjcbf.safety.guard)
        self._busy = OneCallAtATime()  # one call at a time: the scratch data is shared
        self._tau_d = tau_d = positive("time_headway", time_headway, "[s]")
        if not callable(alpha):
            alpha = positive("alpha", alpha, valid=_ALPHA_VALID)
        self._alpha = _alpha_function(alpha)
        if point is not None:
            text("point", point, "a site or body name (str) or None")
        if robot is not None and not isinstance(robot, Subtree):
            texts("robot", robot, "mjcbf.Subtree(body) or a list of geom names")
        self_collision = flag("self_collision", self_collision)
        joint_limits = flag("joint_limits", joint_limits)
        if ctrl_bounds is not None and not isinstance(ctrl_bounds, str):
            ctrl_bounds = pair("ctrl_bounds", ctrl_bounds, _BOUNDS_VALID)
        text("solver", solver, "'auto', 'osqp' or the name of a solver that qpsolvers knows")
        choice("discretization", discretization, DISCRETIZATIONS)
        period_steps = integer("period_steps", period_steps, 1, MAX_PERIOD_STEPS, PERIOD_STEPS_WHY)
        choice("shield", shield, SHIELDS)
        if robot is not None and point is not None:
            raise InvalidParameterError(
                f"give point= (one site or body) or robot= (geoms), not both; got point={point!r} "
                f"and robot={robot!r}"
            )
        self.dynamics: AffineDynamics = (
            PointDynamics(model, "end_effector" if point is None else point)
            if robot is None
            else AffineDynamics(model)
        )
        barriers = _constraints(
            model, self.dynamics, self._obstacles, robot, self_collision, joint_limits
        )
        self.clearance = Clearance(model, barriers)
        self._bounds = resolve_ctrl_bounds(model, ctrl_bounds)  # new arrays, not the caller's
        self.box = CtrlBox(model, self.dynamics.actuators, self._bounds)
        self.nu = model.nu
        self.discretization = discretization
        if shield == "on" and discretization != "sampled":
            raise InvalidParameterError(
                "shield='on' needs discretization='sampled' (the shield simulates the held "
                f"action over the control period), got discretization={discretization!r}"
            )
        self._timestep = float(model.opt.timestep)  # [s] the sampled condition's and shield's
        self.period = self._timestep * int(period_steps)  # T [s]
        use_shield = discretization == "sampled" and (
            shield == "on" or (shield == "auto" and self.box.bounded)
        )
        prediction = (
            OnePeriodPrediction(model, self.clearance, tau_d, int(period_steps))
            if discretization == "sampled"
            else None
        )
        self.shield = (
            BrakingShield(
                model,
                self.dynamics,
                self.clearance,
                self.box,
                int(period_steps),
                prediction=prediction,
            )
            if use_shield
            else None
        )
        # the paper's case: a point against Sphere/HalfSpace only, a fixed box (compiled paths)
        point_only = self.clearance.point_only
        self._point_only = point_only is not None and not (self.box.moves or self.box.has_rows)
        m = self.clearance.size
        self._auto_solver = solver == "auto"
        self._full_solver: OsqpQP | None = None
        self._packed = point_only.packed if point_only is not None else None
        # the compiled paths' obstacles (taken only when self._point_only)
        self._compiled = self._packed if self._packed is not None else pack_obstacles(())
        self.condition: ContinuousCondition | SampledCondition = (
            SampledCondition(
                self.alpha, self.period, prediction, self._headways, prune=self._packed is None
            )
            if prediction is not None
            else ContinuousCondition(self.alpha, self._rows)
        )
        self._was_nominal = True  # the last answer was û (clipped to the box): see _filter
        # γ of a linear α(h̃) = γ h̃ for the compiled paths (continuous rows, solver "auto"):
        # one row solved in the kernel, or several rows from the kernel; None: the general path
        compiled = (
            self._auto_solver
            and discretization == "continuous"
            and not callable(alpha)
            and self._point_only
        )
        gain = float(alpha) if compiled else None  # type: ignore[arg-type]
        self._gain = gain if m == 1 else None
        self._several_rows = gain is not None and m > 1
        # the ctrl box of the compiled paths: NaN = unbounded
        self._box = (
            np.full((2, self.nu), np.nan) if self._bounds is None else np.array(self._bounds)
        )
        # the several-rows kernel's fixed arguments: its outputs L, b, h̃, V in one buffer
        # (kernels.rows_parts; reused: no result refers to them), the obstacles, τ_d, γ, the box
        rows = np.empty(m * (self.nu + 3))
        unbounded = np.array([np.full(self.nu, -np.inf), np.full(self.nu, np.inf)])
        rows_box = unbounded if self._bounds is None else self._box  # ±inf: made once, not per call
        self._rows_args = (rows, *self._compiled, self._tau_d, gain or 0.0, rows_box)
        self._one_row_solver = "closed_form" if self._bounds is None else "closed_form_box"
        self._last_u: Array | None = None
        self._nearest = 0  # the barrier of least V at the last call
        self._only_name = self.clearance.names[0] if self.clearance.size else ""
        self._qp_solver: MultiRowSolver
        if solver == "auto":
            self._qp_solver = DaqpQP(self.nu)
        elif solver == "osqp":
            self._qp_solver = OsqpQP(self.nu, m + self.box.rows_count, self.box.bounded)
        else:
            self._qp_solver = QpsolversQP(solver)

    # fixed at construction (mjcbf.safety.guard.Frozen): the conditions, the kernels and the
    # scratch keep what they were built with, so assigning raises FrozenAttributeError
    tau_d = Frozen[float](
        "the sampled-data prediction and the compiled rows are built with it; build a new filter "
        "with time_headway="
    )
    """τ_d, the time headway of h̃ = V + τ_d V̇ (Eq. 8) [s] (fixed: assigning raises)."""
    alpha = Frozen[Callable[[float], float]](
        "the conditions and the compiled rows are built with it; build a new filter with alpha="
    )
    """α of the condition dh̃/dt ≥ −α(h̃) (Eq. 14), a function of h̃ [m] giving [m/s] (fixed:
    assigning raises)."""
    bounds = Frozen[tuple[Array, Array] | None](
        "the ctrl box, the shield and the compiled paths are built with them; build a new filter "
        "with ctrl_bounds=",
        expose=_read_only_views,
    )
    """The static ctrl bounds (lo, hi) [ctrl units] as read-only views, or None (unbounded)
    (fixed: assigning raises)."""
    obstacles = Frozen[tuple[Obstacle, ...]](
        "its barriers, kernels and scratch are built from them; build a new filter, or give an "
        "obstacle that moves as a geom of the model, mjcbf.Geom(name), which the filter follows "
        "at every call"
    )
    """The obstacles the filter was built for (fixed: assigning raises)."""

    def adopt(self, data: mujoco.MjData) -> None:
        """Accept ``data`` although its ``model`` is not the filter's model object: after
        unpickling an env, ``data.model`` is MuJoCo's snapshot of the model, while the env steps
        the data with the model the filter holds (``SafeActionWrapper`` calls this)."""
        self._check.adopt(data)

    def reset(self) -> None:
        """Forget the previous answer (call at the start of an episode)."""
        with self._busy:
            self._last_u = None
            self._was_nominal = True
            if self.shield is not None:
                self.shield.forget()

    def certify(self, data: mujoco.MjData) -> Certificate:
        """Whether the state of ``data`` is in the braking shield's certified set (its braking
        rollout reaches rest with V ≥ ε at every physics step); ``data`` is not changed."""
        if self.shield is None:
            raise InvalidParameterError(
                "certify() needs the braking shield: discretization='sampled' with bounded ctrl "
                "(or shield='on')"
            )
        self._check_timestep()
        self._check(data)
        with self._busy:
            return self.shield.certify(data)

    def _check_timestep(self) -> None:
        """The sampled condition's period and the shield's rates are the timestep's at
        construction: a changed ``model.opt.timestep`` raises, with the fix."""
        if float(self.model.opt.timestep) != self._timestep:
            raise InvalidParameterError(
                f"model.opt.timestep is {float(self.model.opt.timestep)!r} s, but the filter was "
                f"built for {self._timestep!r} s: its control period and the braking shield's "
                "rates depend on it; build a new filter after changing the timestep"
            )

    def rows(self, data: mujoco.MjData) -> list[BarrierRow]:
        """The barrier rows (L, a, h̃, V) at the current state (valid after ``mj_forward``): one
        per barrier (``self.clearance.names``)."""
        self._check(data)
        with self._busy:
            return self._rows(data)

    def _rows(self, data: mujoco.MjData) -> list[BarrierRow]:
        if self._packed is not None:
            return barrier_rows(self._packed, self.dynamics.evaluate(data), self._tau_d)  # type: ignore[attr-defined]
        sol = self.dynamics.solve(data, self.box.pinned(data))
        L, a, h, V = self.clearance.rows(data, sol, self._tau_d)
        return [
            BarrierRow(L=L[i], a=float(a[i]), h=float(h[i]), V=float(V[i])) for i in range(V.size)
        ]

    def nearest_segment(self, data: mujoco.MjData) -> Array:
        """The witness segment (robot point, obstacle point) [m], at the state of ``data`` (after
        ``mj_kinematics``), of the barrier that was nearest at the last call (shape (6,); NaN for
        a joint limit)."""
        self._check(data)
        with self._busy:
            return self.clearance.segment(data, self._nearest)

    def _headways(self, data: mujoco.MjData) -> tuple[Array, Array]:
        """(h̃, V) of every barrier at the current state, without the rows' L and a."""
        if self._packed is not None:
            rows = self._rows(data)
            return np.array([r.h for r in rows]), np.array([r.V for r in rows])
        h, V = np.zeros(self.clearance.size), np.zeros(self.clearance.size)
        self.clearance.headways(data, self._tau_d, h, V, True)
        return h, V

    def build_qp(
        self,
        data: mujoco.MjData,
        u_nominal: Array,
        u_ref: Array | None = None,
        headways: tuple[Array, Array] | None = None,
        *,
        box: tuple[Array | None, Array | None] | None = None,
    ) -> tuple[QP, tuple[Array, Array]]:
        """Eq. 15 at the current state, as values (nothing is solved); also (h̃, V) at the state.

        See :meth:`_build_qp`; ``data`` must be of this filter's model. The QP's bounds are
        copies (writing into them changes nothing of the filter)."""
        self._check(data)
        u_hat = self._nominal(u_nominal)
        if not kernels.within(u_hat, MAX_VALUE):  # as filter refuses it
            raise InvalidActionError(_bad_nominal(self.nu, u_hat))
        if box is not None:
            box = self._box_argument(box)
        with self._busy:
            qp, headways = self._build_qp(data, u_hat, u_ref, headways, box=box)
        lo, hi = (None, None) if qp.lo is None or qp.hi is None else (qp.lo.copy(), qp.hi.copy())
        return qp._replace(lo=lo, hi=hi), headways

    def _box_argument(
        self, box: tuple[Array | None, Array | None]
    ) -> tuple[Array | None, Array | None]:
        """A ``box=`` given to ``build_qp``: (None, None), or (lo, hi) as float64 of shape
        (nu,), no NaN, lo ≤ hi; else ``InvalidParameterError``."""
        if len(box) != 2:
            raise InvalidParameterError(f"box must be (lo, hi), got {len(box)} items")
        lo, hi = box
        if lo is None and hi is None:
            return None, None
        if lo is None or hi is None:
            raise InvalidParameterError("box must be (lo, hi) or (None, None), not one side")
        lo, hi = pair("box", (lo, hi), _BOX_VALID)  # numbers, named in the error
        check_box("box", lo, hi, self.nu, box)
        return lo, hi

    def _build_qp(
        self,
        data: mujoco.MjData,
        u_nominal: Array,
        u_ref: Array | None = None,
        headways: tuple[Array, Array] | None = None,
        *,
        box: tuple[Array | None, Array | None] | None = None,
    ) -> tuple[QP, tuple[Array, Array]]:
        """Eq. 15 at the current state, as values (nothing is solved); also (h̃, V) at the state.

        Continuous: one row per barrier. Sampled: the h̃ rows first (one per barrier), then the
        V rows of every physics step of the period (see ``mjcbf.safety.sampled``), all linearized
        at ``u_ref`` (default: û clipped to the box). Rows of the joints' ``actuatorfrcrange``
        follow the first block (``mjcbf.safety.bounds``). ``headways``: (h̃, V) at this state
        when already computed (they do not depend on u); ``box``: the ctrl box at this state,
        likewise.
        """
        lo, hi = self._box_at(data) if box is None else box
        u_ref = self._clip(u_nominal, lo, hi) if u_ref is None else u_ref
        rows = self.condition.rows(data, u_ref, lo, hi, headways)
        L, b = self._with_coupling(data, rows.L, rows.b)
        qp = build_qp(
            u_nominal, np.vstack([L, rows.L_more]), np.concatenate([b, rows.b_more]), lo, hi
        )
        return qp, rows.headways

    def _with_coupling(self, data: mujoco.MjData, L: Array, b: Array) -> tuple[Array, Array]:
        """The rows with the joints' ``actuatorfrcrange`` rows appended."""
        if not self.box.has_rows:
            return L, b
        A, b_c = self.box.rows(data)
        return np.vstack([L, A]), np.concatenate([b, b_c])

    def _box_at(self, data: mujoco.MjData) -> tuple[Array | None, Array | None]:
        """The QP's bounds at this state (None, None when unbounded)."""
        if not self.box.bounded:
            return None, None
        if not self.box.moves:
            assert self._bounds is not None
            return self._bounds
        return self.box.at(data)

    def filter(self, data: mujoco.MjData, u_nominal: Array) -> FilterResult:
        """The safe ctrl closest to ``u_nominal``; ``data`` must be current (``mj_forward``) and
        of this filter's model. One call at a time: a call while another thread is inside
        raises ``ConcurrentUseError`` (``mjcbf.safety.guard``)."""
        self._check(data)
        busy = self._busy
        busy.acquire()  # the hot path: ``with self._busy`` written out
        try:
            result = self._filter(data, u_nominal)
        finally:
            busy.release()
        if data.nefc:  # constraint forces act: reported in a field of their own
            force = float(np.max(np.abs(data.qfrc_constraint)))
            return result._replace(constraint_force=force)
        return result

    def _nominal(self, u_nominal: Array) -> Array:
        """û as a float64 copy of shape (nu,) (results never alias the input), else
        ``InvalidActionError``; its values are checked where they are used."""
        try:
            u_hat = np.array(u_nominal, dtype=np.float64)
        except (TypeError, ValueError) as err:
            raise InvalidActionError(f"u_nominal must be numbers, got {u_nominal!r}") from err
        if u_hat.shape != (self.nu,):
            raise InvalidActionError(_bad_nominal(self.nu, np.asarray(u_nominal)))
        return u_hat

    def _filter(self, data: mujoco.MjData, u_nominal: Array) -> FilterResult:
        u_hat = self._nominal(u_nominal)
        if self._gain is not None:  # the paper's case: one row, α linear, solved exactly
            return self._filter_one_row(data, u_hat, self._gain)  # checks finiteness itself
        if self._several_rows:  # several rows, continuous, α linear: one kernel
            return self._filter_rows(data, u_hat)  # checks finiteness itself
        if not kernels.within(u_hat, MAX_VALUE):
            raise InvalidActionError(_bad_nominal(self.nu, u_hat))
        if not usable_state(data):
            return self._unusable_state(u_hat)
        if self.condition.relinearizes:
            self._check_timestep()
        lo, hi = self._box_at(data)
        known: tuple[Array, Array] | None = None  # (h̃, V) at the state, once computed
        # û first, exactly: always with force limits (its clamped forces pass unchanged); sampled,
        # after an answer that was û (one simulated period instead of nu + 1 or 2(nu + 1), which
        # the shield's period check then reuses; while the filter acts, the QP comes first)
        if self.box.moves or (self.condition.relinearizes and self._was_nominal):
            passes, known = self._nominal_passes(data, u_hat, lo, hi)
            if passes:
                u = self._clip(u_hat, *self._static_box())
                self._last_u = u if self.condition.relinearizes else None
                return self._finish(data, u_hat, Solution(u, True, 0.0, "nominal"), known)
        # With force limits, the QP stays closest to û clipped to the state's box: the ctrl that
        # gives û's (clamped) actuator forces at the sample.
        u_obj = self._clip(u_hat, lo, hi) if self.box.moves else u_hat
        # Sampled-data rows are linearized where the answer is expected: at the previous answer
        # (the filter's answer moves little between control periods), else at û clipped.
        u_ref = self._clip(u_obj if self._last_u is None else self._last_u, lo, hi)
        qp, headways = self._build_qp(data, u_obj, u_ref, known, box=(lo, hi))
        solution = self._solve(qp)
        if self.condition.relinearizes and np.max(np.abs(solution.u - u_ref)) > _RELINEARIZE:
            # The one-period map is affine in u only to first order: re-linearize once at the
            # answer, so that what remains is quadratic in the (small) change of the answer.
            qp, headways = self._build_qp(data, u_obj, solution.u, headways, box=(lo, hi))
            solution = self._solve(qp)
        self._last_u = solution.u if self.condition.relinearizes else None
        self._was_nominal = bool(np.array_equal(solution.u, self._clip(u_obj, lo, hi)))
        return self._finish(data, u_hat, solution, headways)

    def _finish(
        self,
        data: mujoco.MjData,
        u_hat: Array,
        solution: Solution,
        headways: tuple[Array, Array],
    ) -> FilterResult:
        """The result (measured against û), the nearest barrier, then the shield if any."""
        h, V = headways
        if not (np.isfinite(solution.u).all() and np.isfinite(h).all() and np.isfinite(V).all()):
            return self._unusable_state(u_hat)  # values beyond float range
        result = _result(u_hat, solution, float(np.min(h)), float(np.min(V)))
        self._nearest = int(np.argmin(V))
        result = result._replace(nearest=self.clearance.names[self._nearest])
        return result if self.shield is None else self._shielded(data, u_hat, result)

    def _unusable_state(self, u_hat: Array) -> FilterResult:
        """A state with NaN or inf in it: nothing can be certified; the best effort is û clipped
        to the static bounds (finite), with ``feasible=False``."""
        self._last_u = None
        u = self._clip(u_hat, *self._static_box())
        return FilterResult(
            u=u.copy(),
            active=bool(np.any(u != u_hat)),
            h=math.nan,
            V=math.nan,
            correction=math.dist(u.tolist(), u_hat.tolist()),
            feasible=False,
            status="infeasible",
            slack=math.inf,
            solver="none",
            nearest="",
        )

    def _static_box(self) -> tuple[Array | None, Array | None]:
        return self._bounds if self._bounds is not None else (None, None)

    def _nominal_passes(
        self, data: mujoco.MjData, u_hat: Array, lo: Array | None, hi: Array | None
    ) -> tuple[bool, tuple[Array, Array]]:
        """Whether û itself meets the condition, with the forces MuJoCo will apply (clamped),
        and (h̃, V) at the state. Sampled: on MuJoCo's prediction with û held (exact, no
        linearization). Continuous: the rows at û clipped to the state's box, which gives the
        same forces at the sample."""
        u_box = self._clip(u_hat, lo, hi)
        ok, headways = self.condition.passes(data, self._clip(u_hat, *self._static_box()), u_box)
        if ok and self.box.has_rows:
            A, b = self.box.rows(data)
            ok = bool(np.all(A @ u_box >= b))
        return ok, headways

    def _shielded(self, data: mujoco.MjData, u_hat: Array, result: FilterResult) -> FilterResult:
        """The QP's answer through the braking shield (``mjcbf.safety.shield``)."""
        assert self.shield is not None
        shielded = self.shield.shield(data, result.u)
        if not _applicable(shielded.u):  # a braking plan beyond what MuJoCo applies
            self.shield.forget()
            return self._unusable_state(u_hat)
        outside = result.V >= 0.0  # from inside an obstacle nothing is guaranteed
        if shielded.weight == 0.0:
            # certified: safe even where the h̃ rows were missed (then slack > 0)
            if not outside:
                return result._replace(feasible=False, status="infeasible", shield=shielded)
            status = result.status if result.feasible else "filtered"
            return result._replace(feasible=True, status=status, shield=shielded)
        correction = math.dist(shielded.u.tolist(), u_hat.tolist())
        return result._replace(
            u=shielded.u,
            active=correction > 0.0,
            correction=correction,
            feasible=shielded.certified and outside,
            status="filtered" if shielded.certified and outside else "infeasible",
            shield=shielded,
        )

    def _filter_one_row(self, data: mujoco.MjData, u_hat: Array, gain: float) -> FilterResult:
        """The hot path: MuJoCo queries, then one compiled kernel for the row and projection."""
        dyn = cast(PointDynamics, self.dynamics)  # the compiled paths: a point (constructor)
        p, qpos, qvel = dyn.prepare(data)
        u = np.empty(self.nu)
        code, slack, correction, h, V = kernels.filter_one_row(
            p, dyn.jacs, qpos, qvel, dyn.sol, *self._compiled, self._tau_d, gain, u_hat,
            self._box, u,
        )  # fmt: skip
        if code == 2:
            raise InvalidActionError(_bad_nominal(self.nu, u_hat))
        if code == 3:
            return self._unusable_state(u_hat)  # MuJoCo's next step would reset this state
        if not (math.isfinite(correction) and math.isfinite(h)):  # a non-finite state
            return self._unusable_state(u_hat)
        # already inside: the guarantee is already lost (code 1: a ctrl MuJoCo would zero)
        feasible = code == 0 and V >= 0.0
        return _kernel_result(
            u, h, V, correction, feasible, slack, self._one_row_solver, self._only_name
        )

    def _filter_rows(self, data: mujoco.MjData, u_hat: Array) -> FilterResult:
        """Several obstacles: the rows and their QP in one compiled kernel (the dual active-set
        method, ``mjcbf.safety.activeset``); DAQP's best effort when the rows cannot all hold."""
        dyn = cast(PointDynamics, self.dynamics)
        p, qpos, qvel = dyn.prepare(data)
        u = np.empty(self.nu)
        code, slack, correction, h_min, V_min, nearest = kernels.filter_rows(
            p, dyn.jacs, qpos, qvel, dyn.sol, u_hat, u, *self._rows_args
        )
        if code == 2:
            raise InvalidActionError(_bad_nominal(self.nu, u_hat))
        if code == 3:
            return self._unusable_state(u_hat)  # a state MuJoCo would reset, or rows beyond range
        self._nearest = int(nearest)
        name = self.clearance.names[self._nearest]
        if code == kernels.ROWS_UNSOLVED:  # DAQP: exact, or its relaxed best effort
            box = self._box  # the kernel's box (NaN: unbounded)
            lo, hi = (None, None) if np.isnan(box[0, 0]) else (box[0].copy(), box[1].copy())
            L, b = kernels.rows_parts(self._rows_args[0], self.nu)[:2]
            qp = QP(u_nominal=u_hat, L=L.copy(), b=b.copy(), lo=lo, hi=hi)
            result = _result(u_hat, self._qp_solver.solve(qp), h_min, V_min)
            return result._replace(nearest=name)
        # from inside an obstacle (V < 0) the guarantee is already lost
        feasible = code == kernels.ROWS_SOLVED and slack <= FEASIBILITY_TOL and V_min >= 0.0
        solver = "active_set" if correction > 0.0 else "nominal"
        return _kernel_result(u, h_min, V_min, correction, feasible, slack, solver, name)

    @staticmethod
    def _clip(u: Array, lo: Array | None, hi: Array | None) -> Array:
        """u clipped to the box (u itself when unbounded)."""
        return u if lo is None or hi is None else kernels.clipped(u, lo, hi)

    def _solve(self, qp: QP) -> Solution:
        """Solve with the primary rows (one per obstacle) first; add the others only when the
        answer misses them: an answer of the relaxed problem that meets every row is optimal."""
        m = self.clearance.size + self.box.rows_count
        primary = qp._replace(L=qp.L[:m], b=qp.b[:m])
        solution = self._solve_rows(primary, self._qp_solver)
        if qp.b.size == m or row_slack(qp, solution.u) <= 0.0:
            return solution
        if not isinstance(self._qp_solver, OsqpQP):  # shape-agnostic solvers
            return self._solve_rows(qp, self._qp_solver)
        if self._full_solver is None:
            self._full_solver = OsqpQP(self.nu, qp.b.size, self.box.bounded)
        return self._solve_rows(qp, self._full_solver)

    def _solve_rows(self, qp: QP, solver: MultiRowSolver) -> Solution:
        if self._auto_solver and qp.b.size == 1:  # exact; returns û itself when it is safe
            if qp.lo is None or qp.hi is None:
                return project_halfspace(qp.u_nominal, qp.L[0], float(qp.b[0]))
            return project_halfspace_box(qp.u_nominal, qp.L[0], float(qp.b[0]), qp.lo, qp.hi)
        if _nominal_is_safe(qp):
            return Solution(u=qp.u_nominal, feasible=True, slack=0.0, solver="nominal")
        return solver.solve(qp)


def _applicable(u: Array) -> bool:
    """u is a ctrl MuJoCo applies: within ±``MAX_VALUE`` (it zeroes a larger one)."""
    return bool(kernels.within(u, MAX_VALUE))


def _bad_nominal(nu: int, u_hat: Array) -> str:
    """The message for a nominal ctrl MuJoCo would not apply."""
    return (
        f"u_nominal must be {nu} finite numbers within ±{MAX_VALUE:g} (MuJoCo zeroes a larger "
        f"ctrl), got {u_hat!r}"
    )


def _result(u_hat: Array, solution: Solution, h: float, V: float) -> FilterResult:
    """The result of a solved QP, with min h̃ and min V at the state: never feasible from inside
    an obstacle (V < 0: the guarantee is already lost) or with a ctrl MuJoCo would zero."""
    correction = math.dist(solution.u.tolist(), u_hat.tolist())
    active = correction > 0.0
    feasible = solution.feasible and V >= 0.0 and _applicable(solution.u)
    status = ("filtered" if active else "nominal") if feasible else "infeasible"
    return FilterResult(
        u=solution.u,
        active=active,
        h=h,
        V=V,
        correction=correction,
        feasible=feasible,
        status=status,
        slack=solution.slack,
        solver=solution.solver,
    )


def _kernel_result(
    u: Array,
    h: float,
    V: float,
    correction: float,
    feasible: bool,
    slack: float,
    solver: str,
    nearest: str,
) -> FilterResult:
    """The result of a compiled path (one row, or several rows with their QP): active when u
    moved, status from feasible."""
    active = correction > 0.0
    status = ("filtered" if active else "nominal") if feasible else "infeasible"
    # positional, in the fields' order: half the time of keywords, on the hot path
    return FilterResult(u, active, h, V, correction, feasible, status, slack, solver, nearest)


def _nominal_is_safe(qp: QP) -> bool:
    """û satisfies every row and lies within the bounds: the QP's answer is û itself."""
    if not bool(np.all(qp.L @ qp.u_nominal >= qp.b)):
        return False
    if qp.lo is None or qp.hi is None:
        return True
    return bool(np.all((qp.u_nominal >= qp.lo) & (qp.u_nominal <= qp.hi)))


def _constraints(
    model: mujoco.MjModel,
    dynamics: AffineDynamics,
    obstacles: Sequence[Obstacle],
    robot: Robot | None,
    self_collision: bool,
    joint_limits: bool,
) -> list[Constraint]:
    """The barriers of a filter: the robot (a point or geoms) against every obstacle, the robot
    against itself, the joint limits. Bad combinations are refused before anything is built."""
    geoms = [o for o in obstacles if isinstance(o, Geom)]
    spheres = [o for o in obstacles if isinstance(o, Sphere)]
    planes = [o for o in obstacles if isinstance(o, HalfSpace)]
    obstacle_ids = [geom_id(model, g.name, "obstacle") for g in geoms]
    for gid in obstacle_ids:
        check_measurable(model, gid, "obstacle")
    constraints: list[Constraint] = []
    if robot is None:
        assert isinstance(dynamics, PointDynamics)
        if self_collision:
            raise InvalidParameterError(
                "self_collision=True needs robot= (the robot's geoms), not a single point"
            )
        if spheres or planes:  # in the user's order
            python = [o for o in obstacles if not isinstance(o, Geom)]
            constraints.append(PointObstacles(model, dynamics, python))
        if obstacle_ids:
            constraints.append(PointGeoms(model, dynamics, obstacle_ids))
    else:
        robot_ids = resolve_robot(model, robot)
        for name, gid in zip((g.name for g in geoms), obstacle_ids, strict=True):
            if gid in robot_ids:
                raise InvalidParameterError(
                    f"geom {name!r} is both a robot geom and an obstacle; remove it from one"
                )
        if planes or any(len(s.center) != 3 for s in spheres):
            raise InvalidParameterError(
                "with robot=, obstacles must be mjcbf.Geom or 3-D mjcbf.Sphere; give a "
                "HalfSpace as a plane geom of the model (mjcbf.Geom) and a disc as a 3-D Sphere "
                "or a cylinder geom"
            )
        if spheres:
            constraints.append(GeomSpheres(model, robot_ids, spheres))
        if obstacle_ids:
            pairs = [(r, o) for r in robot_ids for o in obstacle_ids]
            constraints.append(GeomPairs(model, pairs))
        if self_collision:
            pairs = list(self_collision_pairs(model, robot_ids))
            if not pairs:
                raise InvalidParameterError(
                    "self_collision=True, but MuJoCo's collision filter admits no pair of the "
                    "robot's geoms (contype/conaffinity, parent-child, <exclude>)"
                )
            constraints.append(GeomPairs(model, pairs))
    if joint_limits:
        constraints.append(JointLimits(model))
    return constraints
