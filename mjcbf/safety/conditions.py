"""The CBF conditions: how the barriers become the QP's rows ``L u ≥ b`` (Eq. 15).

- :class:`ContinuousCondition`: the paper's ``dh̃/dt + α(h̃) ≥ 0`` at the sample (Eq. 6 with
  Eqs. 12-13), one row per barrier.
- :class:`SampledCondition`: ``h̃(x_{k+N}(u)) ≥ h̃ − T α(h̃)`` and ``V(x_{k+j}(u)) ≥ ε`` on MuJoCo's
  own prediction of the coming control period (``mjcbf.safety.sampled``), linearized in u.

Each gives the rows at a state (:meth:`rows`) and says whether a given ctrl meets the condition
exactly (:meth:`passes`). ``CBFFilter`` composes one of them with the ctrl box, a solver and,
optionally, the braking shield.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import mujoco
import numpy as np
from numpy.typing import NDArray

from mjcbf.safety.barriers import BarrierRow
from mjcbf.safety.sampled import LINEARIZATION_MARGIN, OnePeriodPrediction

Array = NDArray[np.float64]
Headways = tuple[Array, Array]  # (h̃, V) of every barrier at the state


class Rows(NamedTuple):
    """A condition's rows ``L u ≥ b`` at one state.

    Attributes:
        L, b: The primary rows (one per barrier). Shapes (m, nu), (m,).
        L_more, b_more: Further rows (the sampled-data V rows of every physics step), added to
            the QP only when its answer misses them. Shapes (k, nu), (k,).
        headways: (h̃, V) of every barrier at the state [m].
    """

    L: Array
    b: Array
    L_more: Array
    b_more: Array
    headways: Headways


class ContinuousCondition:
    """``L u + a + α(h̃) ≥ 0`` at the sample (Eq. 6 with Eqs. 12-13), one row per barrier.

    Args:
        alpha: α, the extended class-K function [1/s].
        barrier_rows: The rows (L, a, h̃, V) of every barrier at a state.
    """

    relinearizes = False  # the rows are exact in u

    def __init__(
        self,
        alpha: Callable[[float], float],
        barrier_rows: Callable[[mujoco.MjData], list[BarrierRow]],
    ) -> None:
        self.alpha, self.barrier_rows = alpha, barrier_rows

    def rows(
        self,
        data: mujoco.MjData,
        u_ref: Array,
        lo: Array | None,
        hi: Array | None,
        headways: Headways | None = None,
    ) -> Rows:
        """One row per barrier, b = −(a + α(h̃)); ``u_ref``, the box and ``headways`` are not
        needed (the rows are affine in u)."""
        rows = self.barrier_rows(data)
        L = np.array([row.L for row in rows])
        b = np.array([-(row.a + self.alpha(row.h)) for row in rows])
        h, V = np.array([r.h for r in rows]), np.array([r.V for r in rows])
        nu = L.shape[1]
        return Rows(L, b, np.zeros((0, nu)), np.zeros(0), (h, V))

    def passes(self, data: mujoco.MjData, u: Array, u_box: Array) -> tuple[bool, Headways]:
        """Whether the rows hold at ``u_box`` (u clipped to the state's box: the same forces at
        the sample), and (h̃, V)."""
        rows = self.barrier_rows(data)
        ok = all(float(r.L @ u_box) + r.a + self.alpha(r.h) >= 0.0 for r in rows)
        return ok, (np.array([r.h for r in rows]), np.array([r.V for r in rows]))


class SampledCondition:
    """The condition on MuJoCo's prediction of the coming control period (``sampled.py``):
    ``h̃(x_{k+N}(u)) ≥ h̃ − T α(h̃)`` per barrier (primary rows) and ``V(x_{k+j}(u)) ≥ ε`` after
    every physics step j (further rows), linearized at a reference ctrl.

    Args:
        alpha: α [1/s].
        period: T [s].
        prediction: The one-period prediction on a scratch ``MjData``.
        headways: (h̃, V) of every barrier at a state.
        prune: Drop the V rows that hold for every u in the box (exact: they cannot be active).
    """

    relinearizes = True  # the rows are affine in u only to first order

    def __init__(
        self,
        alpha: Callable[[float], float],
        period: float,
        prediction: OnePeriodPrediction,
        headways: Callable[[mujoco.MjData], Headways],
        prune: bool,
    ) -> None:
        self.alpha, self.period, self.prediction = alpha, period, prediction
        self.headways, self.prune = headways, prune

    def _targets(self, h: Array) -> Array:
        """h̃ − T α(h̃) per barrier [m]."""
        return np.array([hk - self.period * self.alpha(hk) for hk in h.tolist()])

    def rows(
        self,
        data: mujoco.MjData,
        u_ref: Array,
        lo: Array | None,
        hi: Array | None,
        headways: Headways | None = None,
    ) -> Rows:
        """The rows linearized at ``u_ref`` (finite differences stay below ``hi``)."""
        h, V = self.headways(data) if headways is None else headways
        pred = self.prediction.linearize(data, u_ref, hi)
        L = np.vstack([pred.dh_du, pred.dV_du])
        with np.errstate(invalid="ignore"):  # an unstable prediction (−inf): the filter refuses it
            b = np.concatenate([self._targets(h) - pred.h, -pred.V])
            b = b + LINEARIZATION_MARGIN + L @ u_ref
        m = h.size
        L_V, b_V = L[m:], b[m:]
        if self.prune and lo is not None and hi is not None:
            L_V, b_V = _drop_slack_rows(L_V, b_V, lo, hi)
        return Rows(L[:m], b[:m], L_V, b_V, (h, V))

    def passes(self, data: mujoco.MjData, u: Array, u_box: Array) -> tuple[bool, Headways]:
        """Whether ``u`` itself, held over the period (forces clamped as MuJoCo clamps them),
        meets the condition on one simulated period (exact: no linearization)."""
        h, V = self.headways(data)
        h_next, V_next = self.prediction.predict(data, u)
        margin = LINEARIZATION_MARGIN
        ok = bool(np.all(h_next >= self._targets(h) + margin) and np.all(V_next >= margin))
        return ok, (h, V)


def _drop_slack_rows(L: Array, b: Array, lo: Array, hi: Array) -> tuple[Array, Array]:
    """The rows ``L u ≥ b`` that some u in the box [lo, hi] can miss; a row that holds at the box's
    worst corner (min over the box of L u ≥ b) cannot be active, so dropping it leaves the
    answer unchanged (the exact pair cutoff of the sampled-data condition)."""
    worst = np.minimum(L * lo, L * hi).sum(axis=1)
    keep = ~(worst >= b)
    return L[keep], b[keep]
