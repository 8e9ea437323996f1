"""Signed distance from a point to a MuJoCo geom, with its gradient and the closest surface point.

``mj_geomDistance`` measures geom-to-geom distances; the filter also keeps a single point (a site
or body origin of the robot) out of a model geom. :func:`point_geom_distance` gives, for the point
p and the geom's surface S,

    V(p) = ±min_{y ∈ S} ‖p − y‖   (negative inside),   n = ∂V/∂p,   witness = argmin_{y ∈ S} ‖p − y‖

in closed form for spheres, capsules, boxes, cylinders and planes (a half-space: V = local z), and
for ellipsoids by a safeguarded Newton root find on the Lagrange multiplier of the closest-point
problem (Eberly, "Distance from a point to an ellipse, an ellipsoid, or a hyperellipsoid"). n is
the outward unit normal at the witness, so witness = p − V n. Everything is computed with Python
floats in the geom's frame (a few µs a call); the pose is read from ``data.geom_xpos`` and
``data.geom_xmat``, valid after ``mj_kinematics``.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import mujoco
import numpy as np
from numpy.typing import NDArray

from mjcbf.errors import InvalidParameterError, UnsupportedModelError

Array = NDArray[np.float64]

SUPPORTED_TYPES: tuple[mujoco.mjtGeom, ...] = (
    mujoco.mjtGeom.mjGEOM_PLANE,
    mujoco.mjtGeom.mjGEOM_SPHERE,
    mujoco.mjtGeom.mjGEOM_CAPSULE,
    mujoco.mjtGeom.mjGEOM_ELLIPSOID,
    mujoco.mjtGeom.mjGEOM_CYLINDER,
    mujoco.mjtGeom.mjGEOM_BOX,
)

_MAX_ITERATIONS = 100  # steps of the ellipsoid root find (typically 3-6 are taken)
_REL_TOL = 16.0 * 2.0**-52  # the root find stops once a step is below this fraction of u

# (V [m], local normal (3 floats), local witness (3 floats)) of a point in the geom's frame.
_Local = tuple[float, float, float, float, float, float, float]


def _type_name(kind: int) -> str:
    """``mjGEOM_ELLIPSOID`` → ``"ellipsoid"``; an unknown number → ``"type <kind>"``."""
    for t in mujoco.mjtGeom.__members__.values():
        if int(t) == kind:
            return t.name.removeprefix("mjGEOM_").lower()
    return f"type {kind}"


def check_point_geom(model: mujoco.MjModel, geom: int) -> None:
    """Raise unless :func:`point_geom_distance` handles geom ``geom`` of ``model``.

    Args:
        model: The MuJoCo model.
        geom: Geom id, 0 ≤ geom < model.ngeom.

    Raises:
        InvalidParameterError: ``geom`` is not a geom id of ``model``.
        UnsupportedModelError: The geom's type is not in :data:`SUPPORTED_TYPES` (mesh, hfield,
            sdf); the message names the geom and its type and says to use ``mjcbf.Subtree``.
    """
    if not 0 <= geom < model.ngeom:
        raise InvalidParameterError(f"geom id must be in [0, {model.ngeom}), got {geom!r}")
    kind = int(model.geom_type[geom])
    if kind in _SHAPES:
        return
    name = model.geom(geom).name
    label = f"'{name}'" if name else f"#{geom}"
    supported = ", ".join(_type_name(int(t)) for t in SUPPORTED_TYPES)
    raise UnsupportedModelError(
        f"geom {label} is a {_type_name(kind)}: the distance from a point is computed only to "
        f"geoms of type {supported}; for this geom use robot=mjcbf.Subtree(...) "
        "(geom-to-geom distances by MuJoCo) instead of a point"
    )


def point_geom_distance(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    geom: int,
    p: Array,
    n_out: Array,
    witness_out: Array,
) -> float:
    """Signed distance V [m] from the world point p to the surface of geom ``geom``.

    The pose is read from ``data.geom_xpos`` / ``data.geom_xmat`` (valid after
    ``mj_kinematics``), the size from ``model.geom_size``. A plane is the half-space local
    z ≤ 0 (MuJoCo's planes face +z in the geom frame). At a degenerate point (a sphere's centre,
    a box's medial plane, a cylinder's or capsule's axis) n is still a unit vector (the geom's
    local +x, or the first of the tied faces) and V is exact.

    Args:
        model: The MuJoCo model.
        data: Its data, after ``mj_kinematics``.
        geom: Geom id, of a type in :data:`SUPPORTED_TYPES`.
        p: The point, world frame [m]. Shape (3,).
        n_out: Output: the unit gradient ∂V/∂p, the outward normal at the witness (world
            frame). Shape (3,).
        witness_out: Output: the closest surface point, world frame [m]. Shape (3,).

    Returns:
        V [m], negative inside.

    Raises:
        UnsupportedModelError: The geom's type is not supported (see :func:`check_point_geom`).
    """
    shape = _SHAPES.get(int(model.geom_type[geom]))
    if shape is None:
        check_point_geom(model, geom)
        raise AssertionError("unreachable")  # pragma: no cover
    c0, c1, c2 = data.geom_xpos[geom].tolist()
    r = data.geom_xmat[geom].tolist()  # row-major R: world = R · local
    p0, p1, p2 = p.tolist()
    d0, d1, d2 = p0 - c0, p1 - c1, p2 - c2
    V, n0, n1, n2, w0, w1, w2 = shape(
        model.geom_size[geom].tolist(),
        r[0] * d0 + r[3] * d1 + r[6] * d2,
        r[1] * d0 + r[4] * d1 + r[7] * d2,
        r[2] * d0 + r[5] * d1 + r[8] * d2,
    )
    n_out[0] = r[0] * n0 + r[1] * n1 + r[2] * n2
    n_out[1] = r[3] * n0 + r[4] * n1 + r[5] * n2
    n_out[2] = r[6] * n0 + r[7] * n1 + r[8] * n2
    witness_out[0] = c0 + r[0] * w0 + r[1] * w1 + r[2] * w2
    witness_out[1] = c1 + r[3] * w0 + r[4] * w1 + r[5] * w2
    witness_out[2] = c2 + r[6] * w0 + r[7] * w1 + r[8] * w2
    return V


# Each shape maps (geom_size, local point q) to _Local.


def _plane(size: list[float], q0: float, q1: float, q2: float) -> _Local:
    """Half-space local z ≤ 0: V = q_z, n = +z."""
    return q2, 0.0, 0.0, 1.0, q0, q1, 0.0


def _ball(radius: float, q0: float, q1: float, q2: float) -> _Local:
    """Ball of ``radius`` about the local origin; at the centre n = +x."""
    d = math.sqrt(q0 * q0 + q1 * q1 + q2 * q2)
    if d == 0.0:
        return -radius, 1.0, 0.0, 0.0, radius, 0.0, 0.0
    n0, n1, n2 = q0 / d, q1 / d, q2 / d
    return d - radius, n0, n1, n2, radius * n0, radius * n1, radius * n2


def _sphere(size: list[float], q0: float, q1: float, q2: float) -> _Local:
    """Sphere of radius size[0]."""
    return _ball(size[0], q0, q1, q2)


def _capsule(size: list[float], q0: float, q1: float, q2: float) -> _Local:
    """Capsule of radius size[0] around the segment z ∈ [−size[1], size[1]]."""
    z = min(max(q2, -size[1]), size[1])
    V, n0, n1, n2, w0, w1, w2 = _ball(size[0], q0, q1, q2 - z)
    return V, n0, n1, n2, w0, w1, w2 + z


def _box(size: list[float], q0: float, q1: float, q2: float) -> _Local:
    """Box of half-sizes size[0:3]; inside, the nearest face (ties: lowest axis, + side)."""
    s0, s1, s2 = size[0], size[1], size[2]
    a0, a1, a2 = abs(q0), abs(q1), abs(q2)
    if a0 <= s0 and a1 <= s1 and a2 <= s2:  # inside or on the surface
        g0, g1, g2 = s0 - a0, s1 - a1, s2 - a2
        if g0 <= g1 and g0 <= g2:
            sign = -1.0 if q0 < 0.0 else 1.0
            return -g0, sign, 0.0, 0.0, sign * s0, q1, q2
        if g1 <= g2:
            sign = -1.0 if q1 < 0.0 else 1.0
            return -g1, 0.0, sign, 0.0, q0, sign * s1, q2
        sign = -1.0 if q2 < 0.0 else 1.0
        return -g2, 0.0, 0.0, sign, q0, q1, sign * s2
    w0 = min(max(q0, -s0), s0)
    w1 = min(max(q1, -s1), s1)
    w2 = min(max(q2, -s2), s2)
    e0, e1, e2 = q0 - w0, q1 - w1, q2 - w2
    d = math.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
    return d, e0 / d, e1 / d, e2 / d, w0, w1, w2


def _cylinder(size: list[float], q0: float, q1: float, q2: float) -> _Local:
    """Cylinder of radius size[0] and half-height size[1] along z; on the axis the radial
    direction is +x, on the mid-plane the cap normal is +z."""
    radius, half = size[0], size[1]
    rho = math.sqrt(q0 * q0 + q1 * q1)
    u0, u1 = (q0 / rho, q1 / rho) if rho > 0.0 else (1.0, 0.0)
    sz = -1.0 if q2 < 0.0 else 1.0
    dr = rho - radius
    dz = abs(q2) - half
    if dr > 0.0 and dz > 0.0:  # beyond the rim: the closest point is on the circle edge
        d = math.sqrt(dr * dr + dz * dz)
        w0, w1, w2 = radius * u0, radius * u1, sz * half
        return d, dr / d * u0, dr / d * u1, dz / d * sz, w0, w1, w2
    if dr >= dz:  # the side is nearest (outside: dz ≤ 0; inside: the larger of two negatives)
        return dr, u0, u1, 0.0, radius * u0, radius * u1, q2
    return dz, 0.0, 0.0, sz, q0, q1, sz * half


def _lagrange_root(a: list[float], c: list[float], lo: float, hi: float) -> float:
    """The root u > 0 of F(u) = Σ (a_i/(u + c_i))² − 1, a_i ≥ 0, c_i ≥ 0, F(lo) ≥ 0 ≥ F(hi).

    F is decreasing on u > 0. Newton's method runs on the equivalent h(u) = 1 − (F(u) + 1)^(−1/2),
    which is exactly linear in u when one term dominates (a point near an axis, where Newton on F
    itself would crawl away from the pole), inside the bracket [lo, hi] that every evaluation
    tightens; a step that leaves it is replaced by bisection, so the iteration cannot fail. u is
    measured from the pole of the smallest semi-axis, so it keeps its relative precision when the
    root is near that pole (a point near the ellipsoid's minor plane).
    """
    u = lo
    for _ in range(_MAX_ITERATIONS):
        s = 0.0
        ds = 0.0
        for ai, ci in zip(a, c, strict=True):
            t = ai / (u + ci)
            t2 = t * t
            s += t2
            ds += t2 / (u + ci)
        if s > 1.0:
            lo = u
        elif s < 1.0:
            hi = u
        else:
            return u
        # u − h/h' with h' = −S^(−3/2) Σ a_i²/(u + c_i)³, √S − 1 written as (S − 1)/(√S + 1)
        step = (s - 1.0) / (math.sqrt(s) + 1.0) * s / ds if ds > 0.0 else math.inf
        if abs(step) <= _REL_TOL * u or hi - lo <= _REL_TOL * u:
            return u
        u = u + step if lo < u + step < hi else 0.5 * (lo + hi)
    return u


def _ellipse_closest(e0: float, e1: float, y0: float, y1: float) -> tuple[float, float]:
    """Closest point of the ellipse (x0/e0)² + (x1/e1)² = 1 to (y0, y1), e0 ≥ e1 > 0, y ≥ 0."""
    if y1 > 0.0:
        if y0 > 0.0:
            z0, z1 = y0 / e0, y1 / e1
            g = z0 * z0 + z1 * z1 - 1.0
            if g == 0.0:
                return y0, y1
            r0 = (e0 / e1) ** 2
            a0, c0 = r0 * z0, r0 - 1.0
            lo = max(z1, a0 - c0)
            hi = 1.0 if g < 0.0 else max(lo, math.hypot(a0, z1))
            u = _lagrange_root([a0, z1], [c0, 0.0], lo, hi)
            return r0 * y0 / (u + c0), y1 / u
        return 0.0, e1
    numer, denom = e0 * y0, e0 * e0 - e1 * e1
    if numer < denom:  # inside the evolute: the closest point leaves the axis
        xde = numer / denom
        return e0 * xde, e1 * math.sqrt(max(0.0, 1.0 - xde * xde))
    return e0, 0.0


def _ellipsoid_closest(
    e0: float, e1: float, e2: float, y0: float, y1: float, y2: float
) -> tuple[float, float, float]:
    """Closest point of the ellipsoid Σ (x_i/e_i)² = 1 to y, e0 ≥ e1 ≥ e2 > 0, y ≥ 0 (Eberly)."""
    if y2 > 0.0:
        if y1 > 0.0:
            if y0 > 0.0:
                z0, z1, z2 = y0 / e0, y1 / e1, y2 / e2
                g = z0 * z0 + z1 * z1 + z2 * z2 - 1.0
                if g == 0.0:
                    return y0, y1, y2
                r0, r1 = (e0 / e2) ** 2, (e1 / e2) ** 2
                a0, a1 = r0 * z0, r1 * z1
                c0, c1 = r0 - 1.0, r1 - 1.0
                lo = max(z2, a0 - c0, a1 - c1)
                hi = 1.0 if g < 0.0 else max(lo, math.sqrt(a0 * a0 + a1 * a1 + z2 * z2))
                u = _lagrange_root([a0, a1, z2], [c0, c1, 0.0], lo, hi)
                return r0 * y0 / (u + c0), r1 * y1 / (u + c1), y2 / u
            x1, x2 = _ellipse_closest(e1, e2, y1, y2)
            return 0.0, x1, x2
        if y0 > 0.0:
            x0, x2 = _ellipse_closest(e0, e2, y0, y2)
            return x0, 0.0, x2
        return 0.0, 0.0, e2
    n0, d0 = e0 * y0, e0 * e0 - e2 * e2
    n1, d1 = e1 * y1, e1 * e1 - e2 * e2
    if n0 < d0 and n1 < d1:
        xde0, xde1 = n0 / d0, n1 / d1
        discr = 1.0 - xde0 * xde0 - xde1 * xde1
        if discr > 0.0:  # inside the evolute: the closest point leaves the minor plane
            return e0 * xde0, e1 * xde1, e2 * math.sqrt(discr)
    x0, x1 = _ellipse_closest(e0, e1, y0, y1)
    return x0, x1, 0.0


def _ellipsoid(size: list[float], q0: float, q1: float, q2: float) -> _Local:
    """Ellipsoid of semi-axes size[0:3]: the axes are sorted (largest first) and the point is
    reflected into the positive octant for :func:`_ellipsoid_closest`, then mapped back."""
    q = (q0, q1, q2)
    i, j, k = sorted(range(3), key=size.__getitem__, reverse=True)
    x = [0.0, 0.0, 0.0]
    x[i], x[j], x[k] = _ellipsoid_closest(
        size[i], size[j], size[k], abs(q[i]), abs(q[j]), abs(q[k])
    )
    x0 = -x[0] if q0 < 0.0 else x[0]
    x1 = -x[1] if q1 < 0.0 else x[1]
    x2 = -x[2] if q2 < 0.0 else x[2]
    m0, m1, m2 = x0 / (size[0] * size[0]), x1 / (size[1] * size[1]), x2 / (size[2] * size[2])
    inv = 1.0 / math.sqrt(m0 * m0 + m1 * m1 + m2 * m2)  # m ∝ the outward normal at x
    v0, v1, v2 = q0 - x0, q1 - x1, q2 - x2
    d = math.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
    z0, z1, z2 = q0 / size[0], q1 / size[1], q2 / size[2]
    V = -d if z0 * z0 + z1 * z1 + z2 * z2 < 1.0 else d
    return V, m0 * inv, m1 * inv, m2 * inv, x0, x1, x2


_SHAPES: dict[int, Callable[[list[float], float, float, float], _Local]] = {
    int(mujoco.mjtGeom.mjGEOM_PLANE): _plane,
    int(mujoco.mjtGeom.mjGEOM_SPHERE): _sphere,
    int(mujoco.mjtGeom.mjGEOM_CAPSULE): _capsule,
    int(mujoco.mjtGeom.mjGEOM_ELLIPSOID): _ellipsoid,
    int(mujoco.mjtGeom.mjGEOM_CYLINDER): _cylinder,
    int(mujoco.mjtGeom.mjGEOM_BOX): _box,
}
