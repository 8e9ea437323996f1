"""The peer comparison of ``mjcbf bench speed``: the same QP solved by other tools, and cbfpy.

This is our own tooling, kept out of the installed package (issue 13): ``mjcbf bench speed``,
run from a checkout of the repository, loads it from here (``mjcbf.bench.speed.load_peers``);
installed without the repository, the speed benchmark records the peers as skipped, with that
reason. Peers solve the same QP as ours (rows and bounds from ``CBFFilter.build_qp``):
``qpsolvers.solve_qp`` rebuilt each call (osqp, daqp, quadprog), a parametrized cvxpy problem
built once, and cbfpy (the optional ``peers`` extra) on the same arm with the same barrier
h̃ = V + τ_d V̇ and its own analytic dynamics in JAX. Every peer's answer is checked against ours
on several states (``agreement``); a peer that cannot be imported is skipped with the reason.
"""

from __future__ import annotations

import contextlib
import io
import os
import sys
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from functools import partial
from typing import Any

import mujoco
import numpy as np
from numpy.typing import NDArray

from mjcbf.bench.speed import (
    AGREEMENT_TOL,
    ALPHA,
    OSQP_PEER_SETTINGS,
    Q0,
    QD0,
    TAU_D,
    U_NOMINAL,
    Case,
    Problem,
    Settings,
    check_states,
    state_data,
)

Array = NDArray[np.float64]


class PeerUnavailable(Exception):
    """A peer cannot be set up here; the message is recorded in results.json."""


class QpsolversPeer:
    """``qpsolvers.solve_qp`` with a named solver, the solver rebuilt at every call.

    ``min ½‖u‖² − ûᵀu`` s.t. ``−L u ≤ −b``, ``lo ≤ u ≤ hi``: the same minimizer as ‖u − û‖².
    OSQP gets sparse P and G (what it wants) and our OSQP tolerances; others get dense arrays.
    """

    def __init__(self, solver: str, nu: int) -> None:
        import qpsolvers
        from scipy import sparse

        if solver not in qpsolvers.available_solvers:
            raise PeerUnavailable(f"qpsolvers has no {solver!r} here")
        self.solver = solver
        self._solve_qp = qpsolvers.solve_qp
        self._sparse = solver == "osqp"
        self._csc = sparse.csc_matrix
        self._P: Any = sparse.eye(nu, format="csc") if self._sparse else np.eye(nu)
        # raise_error=False: what OSQP does today, said explicitly (no deprecation warning per call)
        osqp_kwargs = {**OSQP_PEER_SETTINGS, "raise_error": False}
        self._kwargs: dict[str, Any] = osqp_kwargs if self._sparse else {}

    def solve(self, qp: Any) -> Array:
        G = self._csc(-qp.L) if self._sparse else -qp.L
        x = self._solve_qp(
            self._P,
            -qp.u_nominal,
            G,
            -qp.b,
            lb=qp.lo,
            ub=qp.hi,
            solver=self.solver,
            **self._kwargs,
        )
        if x is None:
            raise RuntimeError(f"qpsolvers/{self.solver} found no solution")
        return np.asarray(x, dtype=np.float64)


class CvxpyPeer:
    """A cvxpy problem with Parameters for û, L, b (and the bounds), built once, solved each call.

    ``min ‖u − û‖²`` s.t. ``L u ≥ b`` (and ``lo ≤ u ≤ hi``); DPP, so cvxpy caches its
    canonicalization and each solve only substitutes the parameter values.
    """

    def __init__(self, solver: str, nu: int, m: int, bounded: bool) -> None:
        try:
            import cvxpy as cp
        except ImportError as err:
            raise PeerUnavailable(
                f"cvxpy is not installed ({err}); pip install -e '.[peers]' in the checkout"
            ) from err
        if solver not in cp.installed_solvers():
            raise PeerUnavailable(f"cvxpy has no solver {solver!r} here")
        self.solver = solver
        self._u = cp.Variable(nu)
        self._uh = cp.Parameter(nu)
        self._L = cp.Parameter((m, nu))
        self._b = cp.Parameter(m)
        constraints = [self._L @ self._u >= self._b]
        self._lo = cp.Parameter(nu)
        self._hi = cp.Parameter(nu)
        if bounded:
            constraints += [self._u >= self._lo, self._u <= self._hi]
        self._problem = cp.Problem(cp.Minimize(cp.sum_squares(self._u - self._uh)), constraints)
        if not self._problem.is_dpp():
            raise PeerUnavailable("the cvxpy problem is not DPP")
        self._kwargs: dict[str, Any] = {"warm_start": True}
        if solver == "OSQP":
            self._kwargs |= OSQP_PEER_SETTINGS
        self.bounded = bounded

    def solve(self, qp: Any) -> Array:
        self._uh.value = qp.u_nominal
        self._L.value = qp.L
        self._b.value = qp.b
        if self.bounded:
            self._lo.value = qp.lo
            self._hi.value = qp.hi
        self._problem.solve(solver=self.solver, **self._kwargs)
        if self._u.value is None:
            raise RuntimeError(f"cvxpy/{self.solver}: {self._problem.status}")
        return np.asarray(self._u.value, dtype=np.float64)


def _import_jax() -> Any:
    """Import JAX for the CPU, single-threaded, in float64 (cbfpy's recommended CPU set-up)."""
    if "jax" not in sys.modules:
        flags = os.environ.get("XLA_FLAGS", "")
        if "--xla_cpu_multi_thread_eigen" not in flags:
            os.environ["XLA_FLAGS"] = (flags + " --xla_cpu_multi_thread_eigen=false").strip()
        os.environ.setdefault("JAX_PLATFORMS", "cpu")
    import jax

    jax.config.update("jax_enable_x64", True)  # elastiqp needs float64; qpax is compared in it too
    return jax


def cbfpy_config_class() -> Any:
    """A ``cbfpy.CBFConfig`` for the paper's point-mass arm, z = (q, q̇), u = ctrl.

    ``ż = f(z) + g(z) u`` with ``f = (q̇, M⁻¹(−C(q, q̇) q̇ − g(q)))`` and ``g = (0, M⁻¹ B)``,
    B = gear·I (Sec. 4.1 in closed form, in JAX). One relative-degree-1 barrier per sphere,
    ``h̃ = V + τ_d V̇`` with ``V = ‖p − y_o‖ − δ`` and ``V̇ = nᵀ J q̇`` (Eqs. 8-9), α(h̃) = γ h̃.
    """
    jax = _import_jax()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # cbfpy warns about OPENBLAS_NUM_THREADS at import
        from cbfpy import CBFConfig
    jnp = jax.numpy

    from mjcbf.envs.model import ArmParameters

    arm = ArmParameters()

    class TwoLinkArmCBFConfig(CBFConfig):
        def __init__(
            self,
            spheres: Sequence[tuple[tuple[float, float], float]],
            bounds: tuple[Array, Array] | None,
            backend: str,
            solver_tol: float,
        ) -> None:
            self.centers = jnp.asarray([c for c, _ in spheres], dtype=jnp.float64)
            self.radii = jnp.asarray([r for _, r in spheres], dtype=jnp.float64)
            lo, hi = bounds if bounds is not None else (None, None)
            super().__init__(n=4, m=2, u_min=lo, u_max=hi, backend=backend, solver_tol=solver_tol)

        def _mass(self, q: Any) -> Any:
            c2 = jnp.cos(q[1])
            m11 = (arm.m1 + arm.m2) * arm.l1**2 + arm.m2 * arm.l2**2
            m11 = m11 + 2.0 * arm.m2 * arm.l1 * arm.l2 * c2
            m12 = arm.m2 * arm.l2**2 + arm.m2 * arm.l1 * arm.l2 * c2
            return jnp.array([[m11, m12], [m12, arm.m2 * arm.l2**2]])

        def f(self, z: Any) -> Any:
            q, qd = z[:2], z[2:]
            h = arm.m2 * arm.l1 * arm.l2 * jnp.sin(q[1])
            coriolis = jnp.array([-h * (2.0 * qd[0] * qd[1] + qd[1] ** 2), h * qd[0] ** 2])
            c1, c12 = jnp.cos(q[0]), jnp.cos(q[0] + q[1])
            grav = arm.gravity * jnp.array(
                [(arm.m1 + arm.m2) * arm.l1 * c1 + arm.m2 * arm.l2 * c12, arm.m2 * arm.l2 * c12]
            )
            return jnp.concatenate([qd, jnp.linalg.solve(self._mass(q), -(coriolis + grav))])

        def g(self, z: Any) -> Any:
            B = arm.gear * jnp.eye(2)
            return jnp.vstack([jnp.zeros((2, 2)), jnp.linalg.solve(self._mass(z[:2]), B)])

        def h_1(self, z: Any) -> Any:
            q, qd = z[:2], z[2:]
            s1, c1 = jnp.sin(q[0]), jnp.cos(q[0])
            s12, c12 = jnp.sin(q[0] + q[1]), jnp.cos(q[0] + q[1])
            p = jnp.array([arm.l1 * c1 + arm.l2 * c12, arm.l1 * s1 + arm.l2 * s12])
            J = jnp.array(
                [
                    [-arm.l1 * s1 - arm.l2 * s12, -arm.l2 * s12],
                    [arm.l1 * c1 + arm.l2 * c12, arm.l2 * c12],
                ]
            )
            e = p[None, :] - self.centers
            d = jnp.linalg.norm(e, axis=1)
            return d - self.radii + TAU_D * (e @ (J @ qd)) / d

        def alpha(self, h: Any) -> Any:
            return ALPHA * h

    return TwoLinkArmCBFConfig


class CbfpyPeer:
    """cbfpy's ``CBF.safety_filter(z, û)`` (jitted), its answer brought back as a NumPy array."""

    def __init__(self, problem: Problem, backend: str, solver_tol: float) -> None:
        try:
            config_class = cbfpy_config_class()
            from cbfpy import CBF
        except ImportError as err:
            raise PeerUnavailable(
                f"cbfpy/jax are not installed ({err}); pip install -e '.[peers]' in the checkout"
            ) from err
        if backend == "elastiqp":
            try:
                import elastiqp.jax  # noqa: F401
            except ImportError as err:
                raise PeerUnavailable(
                    f"elastiqp[jax] is not installed ({err}); "
                    "pip install -e '.[peers]' in the checkout"
                ) from err
        self.backend, self.solver_tol = backend, solver_tol
        bounds = problem.cbf.bounds if problem.bounded else None
        t0 = time.perf_counter()
        # cbfpy prints notes on tolerances and warns on JAX settings: keep the benchmark's output
        with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):
            warnings.simplefilter("ignore")
            self._cbf = CBF.from_config(config_class(problem.spheres, bounds, backend, solver_tol))
            z = np.concatenate([Q0, QD0])
            np.asarray(self._cbf.safety_filter(z, np.array(U_NOMINAL)))  # JIT compile
        self.compile_s = time.perf_counter() - t0

    def qp_data(self, z: Array, u: Array) -> tuple[Array, Array]:
        """cbfpy's G and h (``G u ≤ h``) at (z, û): −L and −b for the CBF rows."""
        _, _, _, _, G, h = self._cbf.qp_data(z, u)
        return np.asarray(G), np.asarray(h)

    def filter(self, z: Array, u: Array) -> Array:
        return np.asarray(self._cbf.safety_filter(z, u), dtype=np.float64)


@dataclass
class PeerSpec:
    """A peer of one problem: how to build it, and how to call it for the timing."""

    key: str
    label: str
    problem: str
    build: Callable[[], Any]
    kind: str  # "qp": solves a QP from build_qp; "cbfpy": filters a state itself
    info: dict[str, Any] = field(default_factory=dict)


def peer_specs(problems: dict[str, Problem], quick: bool) -> list[PeerSpec]:
    """Every peer of every problem (cbfpy: its default and its ElastiQP backend, at its default
    tolerance 1e-3 and at 1e-6, on P1; default and ElastiQP at 1e-6 on P8)."""
    nu = 2
    specs: list[PeerSpec] = []
    for key, problem in problems.items():
        m = len(problem.spheres)
        for solver in ("osqp", "daqp", "quadprog"):
            specs.append(
                PeerSpec(
                    f"qpsolvers_{solver}_{key}",
                    f"qpsolvers.solve_qp({solver}), rebuilt, {problem.label}",
                    key,
                    partial(QpsolversPeer, solver, nu),
                    "qp",
                    {"solver": solver, "settings": OSQP_PEER_SETTINGS if solver == "osqp" else {}},
                )
            )
        for solver in ("CLARABEL", "OSQP"):
            specs.append(
                PeerSpec(
                    f"cvxpy_{solver.lower()}_{key}",
                    f"cvxpy, parametrized ({solver}), {problem.label}",
                    key,
                    partial(CvxpyPeer, solver, nu, m, problem.bounded),
                    "qp",
                    {"solver": solver},
                )
            )
    cbfpy_runs = [
        ("P1", "qpax", 1e-3),
        ("P1", "qpax", 1e-6),
        ("P1", "elastiqp", 1e-3),
        ("P1", "elastiqp", 1e-6),
        ("P8", "qpax", 1e-3),
        ("P8", "elastiqp", 1e-6),
    ]
    if quick:  # JAX's start-up and each compilation take seconds: one configuration only
        cbfpy_runs = [("P1", "elastiqp", 1e-6)]
    for key, backend, tol in cbfpy_runs:
        default = " (its default)" if backend == "qpax" and tol == 1e-3 else ""
        specs.append(
            PeerSpec(
                f"cbfpy_{backend}_tol{tol:.0e}_{key}",
                f"cbfpy {backend}, tol {tol:.0e}{default}, {problems[key].label}",
                key,
                partial(CbfpyPeer, problems[key], backend, tol),
                "cbfpy",
                {"backend": backend, "solver_tol": tol},
            )
        )
    return specs


def _solve_with_peer(peer: Any, cbf: Any, data: mujoco.MjData, u: Array) -> Array:
    """Our rows (``build_qp``) solved by the peer: the filter with its solver swapped."""
    return np.asarray(peer.solve(cbf.build_qp(data, u)[0]))


def build_peers(
    model: mujoco.MjModel, problems: dict[str, Problem], settings: Settings
) -> tuple[list[Case], list[dict[str, Any]], list[dict[str, Any]]]:
    """Set up every peer, check its answers against ours, and make its timed case.

    Returns the cases, the agreement records and the skipped peers (with the reason).
    """
    u0 = np.array(U_NOMINAL)
    states = check_states(model, settings.check_states)
    cases: list[Case] = []
    agreement: list[dict[str, Any]] = []
    skipped: list[dict[str, Any]] = []
    unavailable: dict[str, str] = {}  # a family that failed once is not retried
    for spec in peer_specs(problems, settings.quick):
        family = spec.key.rsplit("_", 1)[0]  # the peer without its problem (P1, P2, P8)
        if family in unavailable:
            skipped.append({"key": spec.key, "label": spec.label, "reason": unavailable[family]})
            continue
        try:
            peer = spec.build()
        except PeerUnavailable as err:
            unavailable[family] = str(err)
            skipped.append({"key": spec.key, "label": spec.label, "reason": str(err)})
            continue
        except Exception as err:  # a peer that breaks is reported, not fatal
            reason = f"{type(err).__name__}: {err}"
            skipped.append({"key": spec.key, "label": spec.label, "reason": reason})
            continue
        problem = problems[spec.problem]
        cbf = problem.cbf
        diffs, n_active = [], 0
        try:
            for q, qd, u in states:
                data = state_data(cbf.model, q, qd)
                ours = cbf.filter(data, u)
                if not ours.feasible:
                    continue
                n_active += int(ours.active)
                if spec.kind == "cbfpy":
                    theirs = peer.filter(np.concatenate([q, qd]), u)
                else:
                    theirs = peer.solve(cbf.build_qp(data, u)[0])
                diffs.append(float(np.max(np.abs(theirs - ours.u))))
        except Exception as err:
            reason = f"failed on a check state: {type(err).__name__}: {err}"
            skipped.append({"key": spec.key, "label": spec.label, "reason": reason})
            continue
        record: dict[str, Any] = {
            "key": spec.key,
            "label": spec.label,
            "problem": spec.problem,
            "states": len(diffs),
            "active_states": n_active,
            "max_abs_diff": max(diffs),
            "tolerance": AGREEMENT_TOL,
            "agrees": max(diffs) <= AGREEMENT_TOL,
        }
        info = dict(spec.info)
        if spec.kind == "cbfpy":
            z0 = np.concatenate([Q0, QD0])
            data0 = state_data(cbf.model, Q0, QD0)
            qp0, _ = cbf.build_qp(data0, u0)
            G, h = peer.qp_data(z0, u0)
            m = qp0.b.size
            record["max_abs_diff_L"] = float(np.max(np.abs(-G[:m] - qp0.L)))
            record["max_abs_diff_b"] = float(np.max(np.abs(-h[:m] - qp0.b)))
            info["compile_s"] = peer.compile_s
            fn: Callable[[], Any] = partial(peer.filter, z0, u0)
            info["timed"] = "CBF.safety_filter(z, û) (jitted) + np.asarray of the answer"
        else:
            data = state_data(cbf.model, Q0, QD0)
            fn = partial(_solve_with_peer, peer, cbf, data, u0)
            info["timed"] = "CBFFilter.build_qp (our MuJoCo rows) + the peer's solve"
        agreement.append(record)
        cases.append(Case(spec.key, spec.label, "peer", fn, problem=spec.problem, info=info))
    return cases, agreement, skipped
