"""Sampled-data correction: the CBF condition imposed on the state MuJoCo will actually reach.

A continuous-time CBF holds ``dh̃/dt + α(h̃) ≥ 0`` at the sampling instants only; with the action
held for the control period T and the state moving, h̃ drifts between samples (measured: −0.4 mm
of penetration in ``paper-vertical`` with a plain continuous-time filter at 1 ms). The
discrete-time counterpart of the same condition is

    h̃(x_{k+1}(u)) ≥ h̃(x_k) − T α(h̃(x_k)),

where x_{k+1}(u) is the state after one control period of MuJoCo's own integrator with ctrl u held.
x_{k+1}(u) is smooth in u and, for the short periods here, affine to high accuracy; its
derivative is taken by finite differences around a reference ctrl on a scratch ``MjData``, which
gives one linear row ``G u ≥ b`` per obstacle, the same shape as the continuous-time row.
"""

from __future__ import annotations

from collections.abc import Sequence

import mujoco
import numpy as np
from numpy.typing import NDArray

from mjcbf.safety.barriers import Obstacle
from mjcbf.safety.dynamics import PointDynamics

Array = NDArray[np.float64]
_FD_STEP = 1e-3  # finite-difference step in ctrl, relative to the ctrl scale (range or 1)


class OnePeriodPrediction:
    """h̃ of every obstacle after ``n_steps`` physics steps with ctrl u held, affine in u.

    Args:
        model: The MuJoCo model (its integrator and timestep are the ones predicted).
        dynamics: The point whose h̃ is predicted.
        obstacles: The keep-out regions.
        tau_d: Time headway [s].
        n_steps: Physics steps per control period.
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        dynamics: PointDynamics,
        obstacles: Sequence[Obstacle],
        tau_d: float,
        n_steps: int,
    ) -> None:
        self.model, self.dynamics, self.obstacles = model, dynamics, tuple(obstacles)
        self.tau_d, self.n_steps = tau_d, int(n_steps)
        self._scratch = mujoco.MjData(model)
        limited = model.actuator_ctrllimited.astype(bool)
        span = np.where(limited, np.diff(model.actuator_ctrlrange, axis=1)[:, 0], 1.0)
        self._eps = _FD_STEP * np.where(span > 0.0, span, 1.0)
        self._hi = np.where(limited, model.actuator_ctrlrange[:, 1], np.inf)

    def _h_after(self, data: mujoco.MjData, u: Array) -> Array:
        """h̃_i(x_{k+1}(u)) for every obstacle i, by stepping a copy of ``data``."""
        m, s = self.model, self._scratch
        mujoco.mj_copyData(s, m, data)
        s.ctrl[:] = u
        mujoco.mj_step(m, s, self.n_steps)
        mujoco.mj_kinematics(m, s)
        mujoco.mj_comPos(m, s)
        p = self.dynamics.position(s)
        v = self.dynamics.jacobian(s) @ s.qvel
        return np.array([o.headway(p, v, self.tau_d) for o in self.obstacles])

    def linearize(self, data: mujoco.MjData, u_ref: Array) -> tuple[Array, Array]:
        """(h0, G) with h̃(x_{k+1}(u)) ≈ h0 + G (u − u_ref). Shapes (m,), (m, nu)."""
        h0 = self._h_after(data, u_ref)
        G = np.zeros((len(self.obstacles), self.model.nu))
        for i in range(self.model.nu):
            step = self._eps[i] if u_ref[i] + self._eps[i] <= self._hi[i] else -self._eps[i]
            u = u_ref.copy()
            u[i] += step
            G[:, i] = (self._h_after(data, u) - h0) / step
        return h0, G

