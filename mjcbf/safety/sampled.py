"""Sampled-data correction: the CBF condition imposed on the states MuJoCo will actually reach.

A continuous-time CBF holds ``dh̃/dt + α(h̃) ≥ 0`` at the sampling instants only; with the action
held for the control period T = N physics steps and the state moving, h̃ drifts between samples
(measured: −0.4 mm of penetration in ``paper-vertical`` with the plain continuous-time filter at
1 ms). The discrete-time counterpart of the same condition, on MuJoCo's own integrator, is

    h̃(x_{k+N}(u)) ≥ h̃(x_k) − T α(h̃(x_k))          (one row per obstacle)
    V(x_{k+j}(u)) ≥ ε_lin,  j = 1..N                 (the distance after every physics step)

where x_{k+j}(u) is the state after j physics steps with ctrl u held. The second set is needed
because h̃ ≥ 0 at the samples bounds V only up to O(T² p̈): without it V settles a fraction of a
micrometre inside the obstacle when the arm rests on the boundary (measured: −0.15 µm).
x_{k+j}(u) is smooth in u and affine to second order; its derivative is taken by finite
differences around a reference ctrl on a scratch ``MjData``: every row is linear in u, ``G u ≥ b``,
the same shape as the continuous-time rows. ε_lin covers what the linearization leaves out.
"""

from __future__ import annotations

from typing import NamedTuple

import mujoco
import numpy as np
from numpy.typing import NDArray

from mjcbf.safety import kernels
from mjcbf.safety.bounds import ctrlrange_clamp
from mjcbf.safety.geometry import Clearance

Array = NDArray[np.float64]
FD_STEP = 1e-6  # finite-difference step in ctrl, relative to the ctrl range (or 1 if unlimited)
# ε_lin [m]. The linearization error is at most C Δu² with C = 1.2e-4 m (h̃) and 1.7e-8 m (V)
# per ctrl² (measured, tests/test_filter.py); the filter re-linearizes whenever its answer moves by
# more than 1e-3, so what is left is below 1.2e-4 x (1e-3)² ≈ 1.2e-10 m, inside ε_lin.
LINEARIZATION_MARGIN = 1e-9


# MuJoCo's warnings of a state it reset (NaN/huge qpos, qvel, qacc) or a ctrl it zeroed
_BAD_INDEX = np.array(
    [
        mujoco.mjtWarning.mjWARN_BADQPOS,
        mujoco.mjtWarning.mjWARN_BADQVEL,
        mujoco.mjtWarning.mjWARN_BADQACC,
        mujoco.mjtWarning.mjWARN_BADCTRL,
    ],
    dtype=np.int64,
)


MAX_VALUE = kernels.MAX_VALUE  # mjMAXVAL [qpos, qvel and ctrl units]


def usable_state(data: mujoco.MjData) -> bool:
    """qpos and qvel are numbers MuJoCo accepts (within ±``MAX_VALUE``; NaN is not: its next
    ``mj_step`` from any other state resets the data to qpos0, so nothing can be said of it), and
    the mocap poses (moved obstacles) are finite."""
    return bool(kernels.usable(data.qpos, data.qvel, data.mocap_pos, data.mocap_quat))


def clear_instabilities(data: mujoco.MjData) -> None:
    """Zero the counts that ``instabilities`` reads (before a simulation: MuJoCo's reset clears
    the warnings and counts one again, so a count can only be compared with zero)."""
    data.warning.number[_BAD_INDEX] = 0  # a view of MuJoCo's counts


def instabilities(data: mujoco.MjData) -> int:
    """How often, since ``clear_instabilities``, MuJoCo has found NaN, inf or huge values in
    qpos, qvel or qacc of ``data`` (and reset it to qpos0), or a non-finite ctrl (and zeroed it):
    a simulation through one of these proves nothing."""
    return int(data.warning.number[_BAD_INDEX].sum())


class Prediction(NamedTuple):
    """The next control period, affine in u around ``u_ref``.

    Attributes:
        h: h̃ of each barrier at the end of the period, at u_ref [m]. Shape (m,).
        dh_du: ∂h/∂u. Shape (m, nu).
        V: V of each barrier after each physics step, at u_ref [m]. Shape (N·m,), step-major.
        dV_du: ∂V/∂u. Shape (N·m, nu).
    """

    h: Array
    dh_du: Array
    V: Array
    dV_du: Array


class OnePeriodPrediction:
    """Predict h̃ and V over one control period of ``n_steps`` physics steps with u held.

    Args:
        model: The MuJoCo model (its integrator and timestep are the ones predicted).
        clearance: The barriers whose h̃ and V are predicted (``mjcbf.safety.geometry``).
        tau_d: Time headway [s].
        n_steps: Physics steps per control period N.
    """

    def __init__(
        self, model: mujoco.MjModel, clearance: Clearance, tau_d: float, n_steps: int
    ) -> None:
        self.model, self.clearance = model, clearance
        self.tau_d, self.n_steps = tau_d, int(n_steps)
        self._scratch = mujoco.MjData(model)
        self._spec = int(mujoco.mjtState.mjSTATE_INTEGRATION)  # everything mj_step reads
        size = mujoco.mj_stateSize(model, self._spec)
        self._state = np.zeros(size)
        # the last predicted period: its start, ctrl, end state and min over its steps of V
        self._last_start, self._last_end = np.full(size, np.nan), np.zeros(size)
        self._last_u, self._last_min_V = np.full(model.nu, np.nan), -np.inf
        lo, self._hi = ctrlrange_clamp(model)  # MuJoCo clamps ctrl here
        span = np.where(np.isfinite(self._hi - lo), self._hi - lo, 1.0)
        self._eps = FD_STEP * np.where(span > 0.0, span, 1.0)

    def _simulate(self, u: Array) -> tuple[Array, Array]:
        """(h̃ at the period's end (m,), V after each physics step (N·m,)) from the state saved
        by ``linearize``, with ctrl u held."""
        m, s, clearance = self.model, self._scratch, self.clearance
        mujoco.mj_setState(m, s, self._state, self._spec)
        s.ctrl[:] = u
        clear_instabilities(s)
        n_obs = clearance.size
        h, V = np.zeros(n_obs), np.zeros(self.n_steps * n_obs)
        last = self.n_steps - 1
        for j in range(self.n_steps):
            mujoco.mj_step(m, s)
            mujoco.mj_kinematics(m, s)
            if j == last:  # h̃ needs V̇ at the period's end (only V is read after inner steps)
                mujoco.mj_comPos(m, s)
            out = V[j * n_obs : (j + 1) * n_obs]
            clearance.headways(s, self.tau_d, h, out, j == last)
        if instabilities(s):  # MuJoCo reset the unstable scratch data: fail closed
            h[:], V[:] = -np.inf, -np.inf
        return h, V

    def simulated(self, start: Array, u: Array, end: Array) -> float | None:
        """If the last ``predict`` began at the integration state ``start`` with ctrl ``u``:
        its end state x_{k+N}(u), copied into ``end``, and min over its physics steps of V [m]
        (−inf when MuJoCo found it unstable). None otherwise. The shield's period check reuses
        the period that the nominal check has just simulated (the same ``mj_step`` calls)."""
        if not (np.array_equal(start, self._last_start) and np.array_equal(u, self._last_u)):
            return None
        end[:] = self._last_end
        return self._last_min_V

    def predict(self, data: mujoco.MjData, u: Array) -> tuple[Array, Array]:
        """(h̃ at the period's end, V after each physics step) with ctrl u held, from the state of
        ``data`` (not changed): one simulated period."""
        mujoco.mj_getState(self.model, data, self._state, self._spec)
        h, V = self._simulate(u)
        # the record that ``simulated`` reads: the start state written last, so it is whole
        self._last_start[:] = np.nan
        self._last_u[:] = u
        mujoco.mj_getState(self.model, self._scratch, self._last_end, self._spec)
        self._last_min_V = float(V.min())
        self._last_start[:] = self._state
        return h, V

    def linearize(self, data: mujoco.MjData, u_ref: Array, hi: Array | None = None) -> Prediction:
        """The prediction at ``u_ref`` and its one-sided finite-difference derivative in u (a
        step up, or down where it would pass ``hi``, default the ctrlrange)."""
        mujoco.mj_getState(self.model, data, self._state, self._spec)
        h0, V0 = self._simulate(u_ref)
        hi = self._hi if hi is None else np.minimum(hi, self._hi)
        nu = self.model.nu
        dh, dV = np.zeros((h0.size, nu)), np.zeros((V0.size, nu))
        for i in range(nu):
            step = self._eps[i] if u_ref[i] + self._eps[i] <= hi[i] else -self._eps[i]
            u = u_ref.copy()
            u[i] += step
            h, V = self._simulate(u)
            with np.errstate(invalid="ignore", over="ignore"):  # an unstable period: −inf rows
                dh[:, i] = (h - h0) / step
                dV[:, i] = (V - V0) / step
        return Prediction(h=h0, dh_du=dh, V=V0, dV_du=dV)
