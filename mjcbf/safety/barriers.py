"""Keep-out regions and their rows of the CBF condition ``L u + a + α(h̃) ≥ 0`` (Eqs. 8-13).

For a point p with ṗ = J q̇ and p̈ = J̇q̇ + J M⁻¹ (B u + c), the distance V to the region's surface,
its rate V̇ and the time-headway barrier h̃ = V + τ_d V̇ (Eq. 8) give

    dh̃/dt = L u + a,   L = τ_d nᵀ J M⁻¹ B,
    a = V̇ + τ_d [ κ + nᵀ J̇q̇ + nᵀ J M⁻¹ c ]                         (Eqs. 12-13)

with n the outward unit normal and κ the curvature term of Eq. 11, (‖ṗ‖² − V̇²)/d for a sphere and
0 for a half-space.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from mjcbf.errors import InvalidParameterError
from mjcbf.safety.dynamics import PointState

Array = NDArray[np.float64]
_MIN_DISTANCE = 1e-12  # [m] below this the point sits at a sphere's centre; n is then arbitrary


class BarrierRow(NamedTuple):
    """One row of the CBF condition: ``L u + a + α(h) ≥ 0``.

    Attributes:
        L: τ_d nᵀ J M⁻¹ B [m/s per ctrl unit]. Shape (nu,).
        a: The drift of dh̃/dt [m/s].
        h: h̃ = V + τ_d V̇ (Eq. 8) [m].
        V: Distance to the surface, negative inside [m].
    """

    L: Array
    a: float
    h: float
    V: float


def _vector(name: str, value: Sequence[float], sizes: tuple[int, ...]) -> Array:
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim != 1 or arr.shape[0] not in sizes or not np.all(np.isfinite(arr)):
        raise InvalidParameterError(
            f"{name} must hold {' or '.join(map(str, sizes))} finite numbers [m], got {value!r}"
        )
    return arr


@dataclass(frozen=True)
class Sphere:
    """A ball of radius δ around ``center`` that the point must stay out of: V = ‖p − y_o‖ − δ.

    A 2-number centre is a disc in the world x-y plane (an infinite cylinder along z): distances
    are then measured in x-y only, as for the paper's planar arm.

    Args:
        center: y_o [m]. Shape (3,) or (2,).
        radius: δ_o > 0 [m].
    """

    center: tuple[float, ...]
    radius: float

    def __post_init__(self) -> None:
        center = _vector("Sphere center", self.center, (2, 3))
        radius = float(self.radius)
        if not math.isfinite(radius) or radius <= 0.0:
            raise InvalidParameterError(
                f"Sphere radius must be a finite number > 0 [m], got {self.radius!r}"
            )
        object.__setattr__(self, "center", tuple(center.tolist()))
        object.__setattr__(self, "radius", radius)

    def distance(self, p: Array) -> float:
        """V(p) = ‖p − y_o‖ − δ_o [m] (Sec. 3.1)."""
        k = len(self.center)
        return float(np.linalg.norm(p[:k] - np.asarray(self.center)) - self.radius)

    def _normal(self, p: Array) -> tuple[Array, float]:
        """Outward unit normal n = (p − y_o)/d and d = ‖p − y_o‖ (n arbitrary at the centre)."""
        e = p[: len(self.center)] - np.asarray(self.center)
        d = float(np.linalg.norm(e))
        if d < _MIN_DISTANCE:
            return np.eye(len(self.center))[0], _MIN_DISTANCE
        return e / d, d

    def headway(self, p: Array, v: Array, tau_d: float) -> float:
        """h̃ = V + τ_d V̇ (Eq. 8) at position p [m] and velocity v [m/s], V̇ = nᵀv (Eq. 9)."""
        n, d = self._normal(p)
        return d - self.radius + tau_d * float(n @ v[: len(self.center)])

    def row(self, s: PointState, tau_d: float) -> BarrierRow:
        """The row (L, a, h̃, V) at the state ``s`` with time headway ``tau_d`` [s]."""
        k = len(self.center)
        n, d = self._normal(s.p)
        v = s.v[:k]
        V = d - self.radius
        Vdot = float(n @ v)  # Eq. 9
        curvature = (float(v @ v) - Vdot * Vdot) / d  # first two terms of Eq. 11
        L = tau_d * (n @ s.JMinvB[:k])
        a = Vdot + tau_d * (curvature + float(n @ s.jdot_qdot[:k]) + float(n @ s.JMinvc[:k]))
        return BarrierRow(L=L, a=a, h=V + tau_d * Vdot, V=V)


@dataclass(frozen=True)
class HalfSpace:
    """The point must keep nᵀp ≥ offset: V = nᵀp − offset with n normalized (a wall or floor).

    Args:
        normal: Direction into the safe side; normalized here. Shape (3,) or (2,) (x-y plane).
        offset: o [m] along the normalized normal.
    """

    normal: tuple[float, ...]
    offset: float

    def __post_init__(self) -> None:
        normal = _vector("HalfSpace normal", self.normal, (2, 3))
        norm = float(np.linalg.norm(normal))
        if norm < 1e-12:
            raise InvalidParameterError(f"HalfSpace normal must be non-zero, got {self.normal!r}")
        if not math.isfinite(float(self.offset)):
            raise InvalidParameterError(
                f"HalfSpace offset must be a finite number [m], got {self.offset!r}"
            )
        object.__setattr__(self, "normal", tuple((normal / norm).tolist()))
        object.__setattr__(self, "offset", float(self.offset))

    def distance(self, p: Array) -> float:
        """V(p) = nᵀp − o [m]."""
        k = len(self.normal)
        return float(np.asarray(self.normal) @ p[:k] - self.offset)

    def headway(self, p: Array, v: Array, tau_d: float) -> float:
        """h̃ = V + τ_d nᵀv (Eq. 8) at position p [m] and velocity v [m/s]."""
        n = np.asarray(self.normal)
        k = len(self.normal)
        return float(n @ p[:k]) - self.offset + tau_d * float(n @ v[:k])

    def row(self, s: PointState, tau_d: float) -> BarrierRow:
        """The row (L, a, h̃, V); no curvature term for a plane."""
        k = len(self.normal)
        n = np.asarray(self.normal)
        V = float(n @ s.p[:k]) - self.offset
        Vdot = float(n @ s.v[:k])
        L = tau_d * (n @ s.JMinvB[:k])
        a = Vdot + tau_d * (float(n @ s.jdot_qdot[:k]) + float(n @ s.JMinvc[:k]))
        return BarrierRow(L=L, a=a, h=V + tau_d * Vdot, V=V)


Obstacle = Sphere | HalfSpace


def check_obstacles(obstacles: Sequence[Obstacle]) -> tuple[Obstacle, ...]:
    """A non-empty tuple of Sphere/HalfSpace, or an error naming what was given."""
    if isinstance(obstacles, (Sphere, HalfSpace)):
        return (obstacles,)
    items = tuple(obstacles)
    if not items:
        raise InvalidParameterError(
            "obstacles must hold at least one Sphere or HalfSpace, got none"
        )
    for item in items:
        if not isinstance(item, (Sphere, HalfSpace)):
            raise InvalidParameterError(
                f"obstacles must be mjcbf.Sphere or mjcbf.HalfSpace, got {type(item).__name__}"
            )
    return items
