"""Nominal controllers that return env actions (ctrl), e.g. the PD of Eq. 5."""

from __future__ import annotations

from collections.abc import Sequence

import mujoco
import numpy as np
from numpy.typing import NDArray

from mjcbf.errors import InvalidParameterError
from mjcbf.safety.dynamics import ActuatorMap
from mjcbf.validate import positive

Array = NDArray[np.float64]


class PDController:
    """The PD law of Eq. 5, τ = M(q) (K_p (r − q) − K_d q̇), as ctrl u with B u = τ.

    M comes from ``mj_fullM``; B from the model's (affine) actuators; u solves B u = τ in the
    least-squares sense (exactly for the paper's arm, B = gear·I).

    Args:
        model: MuJoCo model (hinge or slide joints: nq == nv).
        reference: r [rad]. Shape (nv,).
        kp: K_p > 0 [1/s^2].
        kd: K_d > 0 [1/s].
    """

    def __init__(
        self, model: mujoco.MjModel, reference: Sequence[float], kp: float = 0.1, kd: float = 0.05
    ) -> None:
        if model.nq != model.nv:
            raise InvalidParameterError(
                "PDController needs nq == nv (hinge/slide joints), "
                f"got nq={model.nq}, nv={model.nv}"
            )
        kp, kd = positive("kp", kp, "[1/s^2]"), positive("kd", kd, "[1/s]")
        r = np.asarray(reference, dtype=np.float64)
        if r.shape != (model.nv,) or not np.all(np.isfinite(r)):
            raise InvalidParameterError(
                f"reference must be {model.nv} finite numbers [rad], got {reference!r}"
            )
        self.model, self.reference, self.kp, self.kd = model, r, float(kp), float(kd)
        self._actuators = ActuatorMap(model)
        self._M = np.zeros((model.nv, model.nv))
        self._B_pinv = (
            np.linalg.pinv(self._actuators.B(mujoco.MjData(model)))
            if self._actuators.constant
            else None
        )

    def torque(self, data: mujoco.MjData) -> Array:
        """τ of Eq. 5 [N m]. Shape (nv,).

        M(q) is recomputed for the current qpos (``mj_fwdPosition``): after ``mj_step``
        ``data.qM`` can still hold M of the previous state (it does with the Euler integrator)."""
        mujoco.mj_fwdPosition(self.model, data)
        mujoco.mj_fullM(self.model, data, self._M)
        return np.asarray(
            self._M @ (self.kp * (self.reference - data.qpos) - self.kd * data.qvel),
            dtype=np.float64,
        )

    def __call__(self, data: mujoco.MjData) -> Array:
        """The action (ctrl) whose actuator torque is τ of Eq. 5: u = B⁺ τ."""
        B_pinv = (
            self._B_pinv if self._B_pinv is not None else np.linalg.pinv(self._actuators.B(data))
        )
        return np.asarray(B_pinv @ self.torque(data), dtype=np.float64)
