"""Keep-out regions and their rows of the CBF condition ``L u + a + α(h̃) ≥ 0`` (Eqs. 8-13).

For a point p with ṗ = J q̇ and p̈ = J̇q̇ + J M⁻¹ (B u + c), the distance V to the region's surface,
its rate V̇ and the time-headway barrier h̃ = V + τ_d V̇ (Eq. 8) give

    dh̃/dt = L u + a,   L = τ_d nᵀ J M⁻¹ B,
    a = V̇ + τ_d [ κ + nᵀ J̇q̇ + nᵀ J M⁻¹ c ]                         (Eqs. 12-13)

with n the outward unit normal and κ the curvature term of Eq. 11, (‖ṗ‖² − V̇²)/d for a sphere and
0 for a half-space.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from mjcbf.errors import InvalidParameterError, InvalidTypeError
from mjcbf.safety import kernels
from mjcbf.safety.dynamics import PointState
from mjcbf.safety.geometry import Geom
from mjcbf.validate import positive, real, refuse, vector

Array = NDArray[np.float64]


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
        center = vector("Sphere center", self.center, (2, 3), "[m]")
        object.__setattr__(self, "center", tuple(center.tolist()))
        object.__setattr__(self, "radius", positive("Sphere radius", self.radius, "[m]"))

    def distance(self, p: Array) -> float:
        """V(p) = ‖p − y_o‖ − δ_o [m] (Sec. 3.1), by the filter's own kernel."""
        return float(
            kernels.min_distance(np.asarray(p, dtype=np.float64), *pack_obstacles((self,)))
        )

    def row(self, s: PointState, tau_d: float) -> BarrierRow:
        """The row (L, a, h̃, V) at the state ``s`` with time headway ``tau_d`` [s]."""
        return barrier_rows(pack_obstacles((self,)), s, tau_d)[0]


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
        normal = vector("HalfSpace normal", self.normal, (2, 3))
        offset = real("HalfSpace offset", self.offset, "[m]")
        object.__setattr__(self, "normal", tuple(unit_normal(normal, self.normal).tolist()))
        object.__setattr__(self, "offset", offset)

    def distance(self, p: Array) -> float:
        """V(p) = nᵀp − o [m], by the filter's own kernel."""
        return float(
            kernels.min_distance(np.asarray(p, dtype=np.float64), *pack_obstacles((self,)))
        )

    def row(self, s: PointState, tau_d: float) -> BarrierRow:
        """The row (L, a, h̃, V); no curvature term for a plane."""
        return barrier_rows(pack_obstacles((self,)), s, tau_d)[0]


def unit_normal(normal: Array, given: object) -> Array:
    """``normal`` / ‖normal‖, scaled by its largest |component| first so that neither a huge
    (1e200) nor a tiny (1e-200) normal over- or underflows; a zero normal raises naming
    ``given``."""
    scale = float(np.max(np.abs(normal)))
    if scale == 0.0:
        refuse("HalfSpace normal", "non-zero (a direction into the safe side)", given)
    scaled = normal / scale
    return scaled / float(np.linalg.norm(scaled))


class PackedObstacles(NamedTuple):
    """Obstacles as arrays for :func:`mjcbf.safety.kernels.barrier_rows`.

    Attributes:
        kinds: ``kernels.SPHERE`` or ``kernels.HALFSPACE``. Shape (m,).
        geoms: Centre y_o [m] or unit normal n, zero-padded to 3. Shape (m, 3).
        dims: 2 (x-y plane) or 3. Shape (m,).
        sizes: Radius δ_o or offset o [m]. Shape (m,).
    """

    kinds: NDArray[np.int64]
    geoms: Array
    dims: NDArray[np.int64]
    sizes: Array


def pack_obstacles(obstacles: Sequence[Sphere | HalfSpace]) -> PackedObstacles:
    """Pack Sphere/HalfSpace obstacles into arrays (once, at construction)."""
    m = len(obstacles)
    packed = PackedObstacles(
        kinds=np.zeros(m, dtype=np.int64),
        geoms=np.zeros((m, 3)),
        dims=np.zeros(m, dtype=np.int64),
        sizes=np.zeros(m),
    )
    for i, o in enumerate(obstacles):
        geom = o.center if isinstance(o, Sphere) else o.normal
        packed.kinds[i] = kernels.SPHERE if isinstance(o, Sphere) else kernels.HALFSPACE
        packed.geoms[i, : len(geom)] = geom
        packed.dims[i] = len(geom)
        packed.sizes[i] = o.radius if isinstance(o, Sphere) else o.offset
    return packed


def barrier_rows(packed: PackedObstacles, s: PointState, tau_d: float) -> list[BarrierRow]:
    """The rows (L, a, h̃, V) of every packed obstacle at the state ``s`` (Eqs. 8-13)."""
    m, nu = packed.kinds.shape[0], s.JMinvB.shape[1]
    L, a, h, V = np.zeros((m, nu)), np.zeros(m), np.zeros(m), np.zeros(m)
    kernels.barrier_rows(s.p, s.v, s.jdot_qdot, s.JMinvB, s.JMinvc, *packed, tau_d, L, a, h, V)
    return [BarrierRow(L=L[i], a=float(a[i]), h=float(h[i]), V=float(V[i])) for i in range(m)]


Obstacle = Sphere | HalfSpace | Geom
_OBSTACLE_TYPES = (Sphere, HalfSpace, Geom)


def check_obstacles(obstacles: Sequence[Obstacle]) -> tuple[Obstacle, ...]:
    """A non-empty tuple of Sphere/HalfSpace/Geom, or an error naming what was given."""
    if isinstance(obstacles, _OBSTACLE_TYPES):
        return (obstacles,)
    if isinstance(obstacles, (str, bytes)) or not isinstance(obstacles, Iterable):
        raise InvalidTypeError(
            "obstacles must be mjcbf.Sphere, mjcbf.HalfSpace, mjcbf.Geom or a list of them, got "
            f"{type(obstacles).__name__}"
        )
    items = tuple(obstacles)
    if not items:
        raise InvalidParameterError(
            "obstacles must hold at least one Sphere, HalfSpace or Geom, got none"
        )
    for item in items:
        if not isinstance(item, _OBSTACLE_TYPES):
            raise InvalidTypeError(
                "obstacles must be mjcbf.Sphere, mjcbf.HalfSpace or mjcbf.Geom, got "
                f"{type(item).__name__}"
            )
    return items
