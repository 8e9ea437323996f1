"""The ctrl box: where every actuator's force is affine in ctrl (the one owner of the bounds).

MuJoCo clamps an actuator's force ``f = gain · ctrl + bias(q, q̇)`` to its ``forcerange`` and
the sum on a joint to the joint's ``actuatorfrcrange``. Inside both, ``qfrc_actuator = B u + c_act``
is affine in u and the CBF's rows are exact. So the filter keeps u

- within the static bounds (the model's ``ctrlrange`` where ``ctrllimited``, or the user's),
- within each force-limited actuator's ctrl interval at the current state,
  ``(lo_f − bias)/gain ≤ u ≤ (hi_f − bias)/gain`` (the sides swapped for a negative gain): a box
  that moves with the state (a position actuator's moves with q and q̇),
- and, for each joint with ``actuatorfrcrange``, ``lo_j ≤ Σ_i moment_ij (gain_i u_i + bias_i) +
  gravcomp_j ≤ hi_j``: two general linear rows ``A u ≥ b``.

At the sample this loses nothing: a ctrl beyond an actuator's force interval gives the same
(clamped) force as the interval's end. Over the hold of a control period the state moves, and
with it the interval; the sampled-data condition and the braking shield simulate that exactly
(``mj_step`` applies the clamps as the env will).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import mujoco
import numpy as np
from numpy.typing import NDArray

from mjcbf.errors import InvalidParameterError
from mjcbf.safety.dynamics import ActuatorMap

Array = NDArray[np.float64]
_ROUNDING = 1e-6  # relative tolerance of explicit bounds beyond the ctrlrange (float32 rounding)
Bounds = (
    str | tuple[Sequence[float] | NDArray[np.float64], Sequence[float] | NDArray[np.float64]] | None
)


def check_box(name: str, lo: Array, hi: Array, nu: int, given: object) -> None:
    """``InvalidParameterError`` naming ``name`` unless lo and hi [ctrl units] have shape
    (nu,), no NaN and lo ≤ hi (``given``: what the caller was given, for the message)."""
    if (
        lo.shape != (nu,)
        or hi.shape != (nu,)
        or np.any(lo > hi)
        or np.any(np.isnan(lo))
        or np.any(np.isnan(hi))
    ):
        raise InvalidParameterError(
            f"{name} must be two arrays of shape ({nu},) with lo <= hi and no NaN, got {given!r}"
        )


def resolve_ctrl_bounds(model: mujoco.MjModel, bounds: Bounds) -> tuple[Array, Array] | None:
    """Resolve ``bounds``: "auto" = the model's ctrlrange where ctrl is limited, None = unbounded,
    or explicit (lo, hi) [ctrl units].

    MuJoCo clamps ctrl to the ctrlrange of a ``ctrllimited`` actuator, so a filter that plans
    beyond it would certify torques the plant never applies: None, or explicit bounds wider than
    the ctrlrange, on such an actuator are refused (``InvalidParameterError``, with the fix)."""
    nu = model.nu
    limited = model.actuator_ctrllimited.astype(bool)
    if bounds is None:
        if np.any(limited):
            names = [model.actuator(i).name or str(i) for i in np.flatnonzero(limited)]
            raise InvalidParameterError(
                f"ctrl_bounds=None (unbounded) on a model whose actuators {names} are ctrllimited: "
                "MuJoCo clamps their ctrl to the ctrlrange, so an unbounded QP would plan torques "
                "that are never applied; use ctrl_bounds='auto' (the ctrlrange), bounds within "
                "it, or a model without ctrllimited actuators"
            )
        return None
    if isinstance(bounds, str):
        if bounds != "auto":
            raise InvalidParameterError(
                f"ctrl_bounds must be 'auto', None or (lo, hi), got {bounds!r}"
            )
        if not np.any(model.actuator_ctrllimited):
            return None
        return ctrlrange_clamp(model)
    lo = np.asarray(bounds[0], dtype=np.float64).reshape(-1)
    hi = np.asarray(bounds[1], dtype=np.float64).reshape(-1)
    check_box("ctrl_bounds", lo, hi, nu, bounds)
    clamp_lo, clamp_hi = ctrlrange_clamp(model)
    # an env's float32 action space rounds the ctrlrange outwards by up to 6e-8 relative: such
    # bounds are the ctrlrange (clipped to it); beyond the tolerance they are refused
    tol = _ROUNDING * np.maximum(1.0, np.abs(np.where(limited, model.actuator_ctrlrange.T, 0.0)))
    wider = np.flatnonzero(limited & ((lo < clamp_lo - tol[0]) | (hi > clamp_hi + tol[1])))
    if wider.size:
        i = int(wider[0])
        raise InvalidParameterError(
            f"ctrl_bounds of actuator {model.actuator(i).name or i!r} are [{lo[i]}, {hi[i]}], "
            f"wider than its ctrlrange [{clamp_lo[i]}, {clamp_hi[i]}] that MuJoCo clamps ctrl to; "
            "give bounds within the ctrlrange (or ctrl_bounds='auto')"
        )
    lo, hi = np.maximum(lo, clamp_lo), np.minimum(hi, clamp_hi)
    if np.any(lo > hi):
        raise InvalidParameterError(
            f"ctrl_bounds leave no ctrl within the ctrlrange: lo {lo.tolist()} > hi {hi.tolist()}"
        )
    return lo, hi


def action_bounds(model: mujoco.MjModel, low: Array, high: Array) -> tuple[Array, Array] | None:
    """The model's ctrlrange (where limited) intersected with an env's action space [low, high],
    so that a filtered action is one the env accepts; None when neither bounds anything."""
    lo = np.where(np.isfinite(low), low, -np.inf).astype(np.float64)
    hi = np.where(np.isfinite(high), high, np.inf).astype(np.float64)
    limits = resolve_ctrl_bounds(model, "auto")
    if limits is not None:
        lo, hi = np.maximum(lo, limits[0]), np.minimum(hi, limits[1])
    if not (np.isfinite(lo).any() or np.isfinite(hi).any()):
        return None
    return lo, hi


def ctrlrange_clamp(model: mujoco.MjModel) -> tuple[Array, Array]:
    """(lo, hi) that MuJoCo clamps ctrl to: the ctrlrange where ``ctrllimited``, else ±inf."""
    limited = model.actuator_ctrllimited.astype(bool)
    lo = np.where(limited, model.actuator_ctrlrange[:, 0], -np.inf).astype(np.float64)
    hi = np.where(limited, model.actuator_ctrlrange[:, 1], np.inf).astype(np.float64)
    return lo, hi


class CouplingRows(NamedTuple):
    """The rows ``A u ≥ b`` of the joints' ``actuatorfrcrange`` at one state.

    Attributes:
        A: Shape (2 n_joints, nu) [N m per ctrl unit].
        b: Shape (2 n_joints,) [N m].
    """

    A: Array
    b: Array


class CtrlBox:
    """The ctrl box of a model: static bounds, force limits mapped to ctrl, joint coupling rows.

    Args:
        model: The MuJoCo model.
        actuators: Its affine actuator map (gain, bias, moment).
        bounds: The static bounds (lo, hi) [ctrl units], or None (unbounded).
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        actuators: ActuatorMap,
        bounds: tuple[Array, Array] | None,
    ) -> None:
        self.model, self.actuators = model, actuators
        nu = model.nu
        self.static = bounds
        self._lo = np.full(nu, -np.inf) if bounds is None else np.array(bounds[0], dtype=float)
        self._hi = np.full(nu, np.inf) if bounds is None else np.array(bounds[1], dtype=float)
        # a zero gain: the force does not depend on ctrl, so its limits do not bound ctrl
        forced = model.actuator_forcelimited.astype(bool) & (model.actuator_gainprm[:, 0] != 0.0)
        self._forced = np.flatnonzero(forced)
        self._force_lo = model.actuator_forcerange[self._forced, 0].astype(np.float64)
        self._force_hi = model.actuator_forcerange[self._forced, 1].astype(np.float64)
        self._coupled = [
            j for j in range(model.njnt) if model.jnt_actfrclimited[j] and model.jnt_dofadr[j] >= 0
        ]
        # force limits make the box move with the state
        self.moves = self._forced.size > 0
        self.has_rows = len(self._coupled) > 0
        self.rows_count = 2 * len(self._coupled)  # rows A u ≥ b: two per coupled joint
        self.bounded = bounds is not None or self.moves

    @property
    def static_bounds(self) -> tuple[Array, Array]:
        """The static bounds (lo, hi) [ctrl units], ±inf where unbounded."""
        return self._lo, self._hi

    def at(self, data: mujoco.MjData) -> tuple[Array, Array]:
        """(lo, hi) [ctrl units] at the state of ``data`` (valid after ``mj_forward``): the static
        bounds intersected with each force-limited actuator's interval of unclamped force. Where
        that interval misses the static bounds (no ctrl gives an unclamped force: the force is the
        same for every ctrl), the box shrinks to the static bound nearest to it."""
        if not self.moves:
            return self._lo, self._hi
        idx, gain = self._forced, self.actuators.gain[self._forced]
        bias = self.actuators.bias_force(data)[idx]
        with np.errstate(divide="ignore", invalid="ignore"):
            a, b = (self._force_lo - bias) / gain, (self._force_hi - bias) / gain
        f_lo, f_hi = np.where(gain > 0, a, b), np.where(gain > 0, b, a)
        lo, hi = self._lo.copy(), self._hi.copy()
        s_lo, s_hi = lo[idx], hi[idx]
        new_lo = np.clip(np.maximum(s_lo, f_lo), s_lo, s_hi)
        new_hi = np.clip(np.minimum(s_hi, f_hi), s_lo, s_hi)
        new_hi = np.maximum(new_hi, new_lo)  # an empty intersection: the nearest static bound
        lo[idx], hi[idx] = new_lo, new_hi
        return lo, hi

    def pinned(self, data: mujoco.MjData) -> tuple[NDArray[np.int64], Array]:
        """The force-limited actuators whose interval of unclamped force misses the static bounds
        (every ctrl in the box gives the same clamped force), and that force [N or N m]: for them
        ``gain · u + bias`` is not the force MuJoCo applies."""
        if not self.moves:
            return np.zeros(0, dtype=np.int64), np.zeros(0)
        idx, gain = self._forced, self.actuators.gain[self._forced]
        lo, hi = self._lo[idx], self._hi[idx]
        bias = self.actuators.bias_force(data)[idx]
        f_lo, f_hi = (
            np.minimum(gain * lo, gain * hi) + bias,
            np.maximum(gain * lo, gain * hi) + bias,
        )
        above, below = f_lo >= self._force_hi, f_hi <= self._force_lo
        out = above | below
        force = np.where(above, self._force_hi, self._force_lo)
        return idx[out], force[out]

    def rows(self, data: mujoco.MjData) -> CouplingRows:
        """The ``actuatorfrcrange`` rows ``A u ≥ b`` at the state of ``data`` (none when no
        joint limits its actuators' total force)."""
        nu = self.model.nu
        if not self.has_rows:
            return CouplingRows(A=np.zeros((0, nu)), b=np.zeros(0))
        act = self.actuators
        moment = act.moment(data)
        bias = act.bias_force(data)
        A, b = np.zeros((2 * len(self._coupled), nu)), np.zeros(2 * len(self._coupled))
        for k, j in enumerate(self._coupled):
            dof = int(self.model.jnt_dofadr[j])
            lo, hi = self.model.jnt_actfrcrange[j]
            row = moment[:, dof] * act.gain  # ∂(qfrc_actuator_dof)/∂u
            drift = float(moment[:, dof] @ bias + act.gravcomp[dof] * data.qfrc_gravcomp[dof])
            A[2 * k], b[2 * k] = row, lo - drift
            A[2 * k + 1], b[2 * k + 1] = -row, drift - hi
        return CouplingRows(A=A, b=b)
