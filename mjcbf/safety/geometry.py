"""The geometry of the barriers: V, its gradient ∂V/∂q and h̃ = V + τ_d V̇ (Eq. 8), one owner.

Every barrier of the filter is a signed distance V(q) ≥ 0 of one kind of constraint:

- :class:`PointObstacles`: a point of the robot (site or body) against ``Sphere``/``HalfSpace``
  (the paper's case, compiled kernels);
- :class:`PointGeoms`: a point against geoms of the model (:func:`mjcbf.safety.shapes`);
- :class:`GeomPairs`: pairs of geoms, robot against obstacle or robot against robot
  (``mj_geomDistance``: signed distance and witness points, every primitive and convex meshes);
- :class:`GeomSpheres`: robot geoms against ``Sphere`` obstacles;
- :class:`JointLimits`: q − q_lo and q_hi − q of limited hinge and slide joints.

Each gives V and G = ∂V/∂q at the witness points, ``G_k = n_kᵀ (J_a(w_a) − J_b(w_b))`` with n the
unit normal from b to a and J from ``mj_jac`` (by the envelope theorem V̇ = G q̇ exactly, also while
the witness points slide). :class:`Clearance` stacks them. The continuous condition also needs V̈:
``V̈ = Ġq̇ + G q̈`` where Ġq̇ (how the normal and the witness points move, the curvature of the
pair) is taken by a central difference of G q̇ along q̇ on a scratch ``MjData``; the sampled-data
condition needs none of it, it measures h̃ on MuJoCo's own prediction (``docs/geometry.md``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import mujoco
import numpy as np
from numpy.typing import NDArray

from mjcbf.errors import InvalidParameterError, UnknownNameError, UnsupportedModelError
from mjcbf.safety import kernels
from mjcbf.safety.dynamics import PointDynamics
from mjcbf.validate import text

if TYPE_CHECKING:
    from mjcbf.safety.barriers import HalfSpace, Sphere

Array = NDArray[np.float64]
DISTMAX = 1e3  # [m] mj_geomDistance's cutoff: pairs farther apart report this (a lower bound)
FD_TRAVEL = 1e-5  # [rad or m] configuration step of the central difference of G q̇ along q̇
_TINY = 1e-12  # [m] below this the witness segment gives no normal: use the centres' direction
_UNMEASURABLE = (int(mujoco.mjtGeom.mjGEOM_HFIELD), int(mujoco.mjtGeom.mjGEOM_SDF))


@dataclass(frozen=True)
class Geom:
    """A geom of the model as an obstacle, by name. Its pose is read from ``data`` and its size
    from the model at every call, so a mocap body moved at a reset or between steps is followed
    with no rebuild, and a body moved by the physics is predicted like the robot. A plane geom is
    a half-space."""

    name: str

    def __post_init__(self) -> None:
        text("Geom name", self.name, "a non-empty str (a geom of the model)")


@dataclass(frozen=True)
class Subtree:
    """The robot as every collision geom (contype or conaffinity ≠ 0) of ``body`` and of every
    body below it."""

    body: str

    def __post_init__(self) -> None:
        text("Subtree body", self.body, "a non-empty str (a body of the model)")


Robot = Subtree | Sequence[str]


def _name(model: mujoco.MjModel, obj: mujoco.mjtObj, i: int) -> str:
    return mujoco.mj_id2name(model, obj, i) or f"#{i}"


def geom_id(model: mujoco.MjModel, name: str, role: str) -> int:
    """The id of geom ``name``; an error listing the model's named geoms otherwise."""
    gid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, name) if isinstance(name, str) else -1
    if gid < 0:
        names = [model.geom(i).name for i in range(model.ngeom) if model.geom(i).name]
        raise UnknownNameError(
            f"unknown {role} geom {name!r}; the model's geoms: {', '.join(names) or '(none)'}"
        )
    return int(gid)


def check_measurable(model: mujoco.MjModel, gid: int, role: str) -> None:
    gtype = int(model.geom_type[gid])
    if gtype in _UNMEASURABLE:
        raise UnsupportedModelError(
            f"{role} geom {_name(model, mujoco.mjtObj.mjOBJ_GEOM, gid)!r} is of type "
            f"{mujoco.mjtGeom(gtype).name}, whose distance MuJoCo cannot measure "
            "(mj_geomDistance); use a primitive or a convex mesh"
        )


def _collides(model: mujoco.MjModel, g: int) -> bool:
    return bool(model.geom_contype[g] or model.geom_conaffinity[g])


def subtree_geoms(model: mujoco.MjModel, body: str) -> tuple[int, ...]:
    """The collision geoms (contype or conaffinity ≠ 0) of ``body`` and its descendants."""
    bid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, body)
    if bid <= 0:
        names = [model.body(i).name for i in range(1, model.nbody) if model.body(i).name]
        what = "the world body has no subtree to guard" if bid == 0 else "unknown body"
        raise UnknownNameError(
            f"{what}: Subtree({body!r}); the model's bodies: {', '.join(names) or '(none)'}"
        )
    inside = np.zeros(model.nbody, dtype=bool)
    inside[bid] = True
    for b in range(bid + 1, model.nbody):  # parents come before their children
        inside[b] = inside[model.body_parentid[b]]
    geoms = tuple(
        g for g in range(model.ngeom) if inside[model.geom_bodyid[g]] and _collides(model, g)
    )
    if not geoms:
        all_geoms = [
            _name(model, mujoco.mjtObj.mjOBJ_GEOM, g)
            for g in range(model.ngeom)
            if inside[model.geom_bodyid[g]]
        ]
        raise InvalidParameterError(
            f"Subtree({body!r}) has no collision geoms (contype or conaffinity != 0); its geoms: "
            f"{', '.join(all_geoms) or '(none)'}"
        )
    return geoms


def resolve_robot(model: mujoco.MjModel, robot: Robot) -> tuple[int, ...]:
    """The robot's geom ids from a :class:`Subtree` or a list of geom names."""
    if isinstance(robot, Subtree):
        geoms = subtree_geoms(model, robot.body)
    elif isinstance(robot, str) or not isinstance(robot, Sequence):
        raise InvalidParameterError(
            f"robot must be mjcbf.Subtree(body) or a list of geom names, got {robot!r}"
        )
    else:
        if not robot:
            raise InvalidParameterError("robot must name at least one geom, got an empty list")
        geoms = tuple(geom_id(model, name, "robot") for name in robot)
    for g in geoms:
        check_measurable(model, g, "robot")
        if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_PLANE:
            raise UnsupportedModelError(
                f"robot geom {_name(model, mujoco.mjtObj.mjOBJ_GEOM, g)!r} is a plane (infinite); "
                "a robot's geoms must be bounded"
            )
    return tuple(dict.fromkeys(geoms))


def self_collision_pairs(
    model: mujoco.MjModel, geoms: Sequence[int]
) -> tuple[tuple[int, int], ...]:
    """The pairs among ``geoms`` that MuJoCo's collision filter admits: contype/conaffinity
    compatible, on different weld bodies, not parent and child (unless the model disables that
    filter) and not excluded by an ``<exclude>``."""
    filter_parent = not (model.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_FILTERPARENT)
    excluded = {int(s) for s in model.exclude_signature}
    weld, parent = model.body_weldid, model.body_parentid
    pairs = []
    for i, a in enumerate(geoms):
        for b in geoms[i + 1 :]:
            if not (
                model.geom_contype[a] & model.geom_conaffinity[b]
                or model.geom_contype[b] & model.geom_conaffinity[a]
            ):
                continue
            w1, w2 = int(weld[model.geom_bodyid[a]]), int(weld[model.geom_bodyid[b]])
            if w1 == w2:
                continue
            if filter_parent and w1 and w2 and (w1 == weld[parent[w2]] or w2 == weld[parent[w1]]):
                continue
            b1, b2 = int(model.geom_bodyid[a]), int(model.geom_bodyid[b])
            if ((b1 << 16) + b2) in excluded or ((b2 << 16) + b1) in excluded:
                continue
            pairs.append((int(a), int(b)))
    return tuple(pairs)


class Constraint:
    """One kind of barrier: ``size`` signed distances V(q) that must stay ≥ 0.

    Subclasses give :meth:`distances` (after ``mj_kinematics``) and :meth:`jacobian` (V and
    G = ∂V/∂q, after ``mj_kinematics`` and ``mj_comPos``); the rest follows from them.
    """

    size: int = 0
    names: tuple[str, ...] = ()

    def distances(self, data: mujoco.MjData, V: Array) -> None:
        """V of every barrier into ``V`` (shape (size,)) [m]. Valid after ``mj_kinematics``."""
        raise NotImplementedError

    def jacobian(self, data: mujoco.MjData, V: Array, G: Array) -> None:
        """V (shape (size,)) and G = ∂V/∂q (shape (size, nv)) [m, m/rad] at the witness points.
        Valid after ``mj_kinematics`` and ``mj_comPos``."""
        raise NotImplementedError

    def segment(self, data: mujoco.MjData, k: int) -> Array:
        """Barrier k's witness segment: the robot's point, then the obstacle's [m], shape (6,);
        NaN where the barrier has no points (a joint limit). Valid after ``mj_kinematics``."""
        return np.full(6, np.nan)

    def travel_gains(self, data: mujoco.MjData) -> Array:
        """Per barrier, a bound on how fast V can change with q, |ΔV| ≤ gain ‖Δq‖ to first order
        [m/rad] (default ‖G‖). Valid after ``mj_kinematics`` and ``mj_comPos``."""
        V, G = np.zeros(self.size), np.zeros((self.size, data.qvel.shape[0]))
        self.jacobian(data, V, G)
        return np.asarray(np.linalg.norm(G, axis=1))

    def headways(self, data: mujoco.MjData, tau_d: float, h: Array, V: Array, rate: bool) -> None:
        """V, and h̃ = V + τ_d G q̇ when ``rate`` (after ``mj_comPos`` too; else h is V)."""
        if not rate:
            self.distances(data, V)
            h[:] = V
            return
        G = np.zeros((self.size, data.qvel.shape[0]))
        self.jacobian(data, V, G)
        h[:] = V + tau_d * (G @ data.qvel)


class PointObstacles(Constraint):
    """A point of the robot against ``Sphere``/``HalfSpace`` obstacles (Eqs. 8-13, compiled)."""

    def __init__(
        self,
        model: mujoco.MjModel,
        dynamics: PointDynamics,
        obstacles: Sequence[Sphere | HalfSpace],
    ) -> None:
        from mjcbf.safety.barriers import pack_obstacles

        self.model, self.dynamics = model, dynamics
        self.packed = pack_obstacles(obstacles)
        self.size = len(obstacles)
        self.names = tuple(repr(o) for o in obstacles)
        self._zero = np.zeros(3)
        self._N = np.zeros((self.size, 3))  # the obstacles' unit normals at p

    def distances(self, data: mujoco.MjData, V: Array) -> None:
        kernels.headways(self.dynamics.position(data), self._zero, *self.packed, 0.0, V, V)

    def headways(self, data: mujoco.MjData, tau_d: float, h: Array, V: Array, rate: bool) -> None:
        dyn = self.dynamics
        v = dyn.jacobian(data) @ data.qvel if rate else self._zero
        kernels.headways(dyn.position(data), v, *self.packed, tau_d, h, V)

    def min_distance(self, data: mujoco.MjData) -> float:
        return float(kernels.min_distance(self.dynamics.position(data), *self.packed))

    def segment(self, data: mujoco.MjData, k: int) -> Array:
        out = np.empty(6)
        kernels.witness_segment(self.dynamics.position(data), *self.packed, k, out)
        return out

    def travel_gains(self, data: mujoco.MjData) -> Array:
        """‖J‖₂ of the point for every obstacle (the point's displacement in any direction)."""
        gain = kernels.spectral_norm(self.dynamics.jacobian(data))
        return np.full(self.size, gain)

    def jacobian(self, data: mujoco.MjData, V: Array, G: Array) -> None:
        dyn = self.dynamics
        kernels.surface_normals(dyn.position(data), *self.packed, V, self._N)
        np.matmul(self._N, dyn.jacobian(data), out=G)


class GeomPairs(Constraint):
    """Pairs of geoms (a, b): V = their signed distance by ``mj_geomDistance`` (negative when they
    overlap), G = nᵀ (J_a(w_a) − J_b(w_b)) with n the unit normal from b to a and w the witness
    points. Robot against obstacle geoms, and robot against robot (self-collision)."""

    def __init__(self, model: mujoco.MjModel, pairs: Sequence[tuple[int, int]]) -> None:
        self.model, self.pairs = model, tuple(pairs)
        self.size = len(self.pairs)
        g = mujoco.mjtObj.mjOBJ_GEOM
        self.names = tuple(f"{_name(model, g, a)}|{_name(model, g, b)}" for a, b in self.pairs)
        self._bodies = [(int(model.geom_bodyid[a]), int(model.geom_bodyid[b])) for a, b in pairs]
        self._fromto = np.zeros(6)
        self._jac = np.zeros((3, model.nv))
        self._jac_b = np.zeros((3, model.nv))

    def distances(self, data: mujoco.MjData, V: Array) -> None:
        m = self.model
        for k, (a, b) in enumerate(self.pairs):
            V[k] = mujoco.mj_geomDistance(m, data, a, b, DISTMAX, None)

    def segment(self, data: mujoco.MjData, k: int) -> Array:
        return self.witness(data, k)[1].copy()

    def witness(self, data: mujoco.MjData, k: int) -> tuple[float, Array]:
        """(V, fromto) of pair k: the witness segment from geom a to geom b [m]. Shape (6,).
        NaN where a pose is not finite (e.g. a mocap pose set to inf after the filter's call):
        ``mj_geomDistance`` does not return from such poses."""
        pair = list(self.pairs[k])
        if not (
            np.isfinite(data.geom_xpos[pair]).all() and np.isfinite(data.geom_xmat[pair]).all()
        ):
            self._fromto[:] = np.nan
            return math.nan, self._fromto
        dist = mujoco.mj_geomDistance(self.model, data, *self.pairs[k], DISTMAX, self._fromto)
        return float(dist), self._fromto

    def jacobian(self, data: mujoco.MjData, V: Array, G: Array) -> None:
        m, jac, jac_b = self.model, self._jac, self._jac_b
        for k, (a, b) in enumerate(self.pairs):
            dist, ft = self.witness(data, k)
            V[k] = dist
            if dist >= DISTMAX:
                G[k] = 0.0
                continue
            n = _normal(ft[:3] - ft[3:], dist, data.geom_xpos[a] - data.geom_xpos[b])
            body_a, body_b = self._bodies[k]
            mujoco.mj_jac(m, data, jac, None, ft[:3], body_a)
            mujoco.mj_jac(m, data, jac_b, None, ft[3:], body_b)
            G[k] = n @ (jac - jac_b)

    def travel_gains(self, data: mujoco.MjData) -> Array:
        """Per pair, the bound of :func:`geom_travel_gain` of both geoms, summed: every point of
        either geom, not only the witness points (a link turning about itself swings its far end
        while its witness point stays)."""
        m = self.model
        return np.array(
            [geom_travel_gain(m, data, a) + geom_travel_gain(m, data, b) for a, b in self.pairs]
        )


def geom_travel_gain(model: mujoco.MjModel, data: mujoco.MjData, geom: int) -> float:
    """A bound on the displacement of every point of ``geom`` per unit joint displacement,
    ‖J_c‖₂ + r ‖J_ω‖₂ [m/rad] (J_c at the geom's centre, J_ω its body's rotation, r the geom's
    bounding radius ``geom_rbound``): |δx| ≤ |δc| + |δθ| |x − c| to first order. 0 for a geom
    that no joint moves. Valid after ``mj_kinematics`` and ``mj_comPos``."""
    if model.body_weldid[model.geom_bodyid[geom]] == 0:  # welded to the world (or mocap)
        return 0.0
    jacp, jacr = np.zeros((3, model.nv)), np.zeros((3, model.nv))
    mujoco.mj_jacGeom(model, data, jacp, jacr, geom)
    radius = float(model.geom_rbound[geom])
    return kernels.spectral_norm(jacp) + radius * kernels.spectral_norm(jacr)


def _normal(segment: Array, dist: float, centres: Array) -> Array:
    """The unit normal from b to a (the direction that increases the signed distance)."""
    length = math.sqrt(float(segment @ segment))
    if length > _TINY:
        return np.asarray(segment / length * (1.0 if dist >= 0.0 else -1.0))
    length = math.sqrt(float(centres @ centres))
    return np.asarray(centres / length) if length > _TINY else np.array([1.0, 0.0, 0.0])


class PointGeoms(Constraint):
    """A point of the robot (site or body origin) against model geoms: V and the normal from
    :func:`mjcbf.safety.shapes.point_geom_distance`; G = nᵀ (J_p − J_b(w_b))."""

    def __init__(
        self, model: mujoco.MjModel, dynamics: PointDynamics, geoms: Sequence[int]
    ) -> None:
        from mjcbf.safety import shapes

        for g in geoms:
            shapes.check_point_geom(model, g)
        self.model, self.dynamics, self.geoms = model, dynamics, tuple(geoms)
        self.size = len(self.geoms)
        self.names = tuple(_name(model, mujoco.mjtObj.mjOBJ_GEOM, g) for g in self.geoms)
        self._distance = shapes.point_geom_distance
        self._n, self._w = np.zeros(3), np.zeros(3)
        self._jac_b = np.zeros((3, model.nv))

    def distances(self, data: mujoco.MjData, V: Array) -> None:
        p = self.dynamics.position(data)
        for k, g in enumerate(self.geoms):
            V[k] = self._distance(self.model, data, g, p, self._n, self._w)

    def jacobian(self, data: mujoco.MjData, V: Array, G: Array) -> None:
        dyn, m = self.dynamics, self.model
        p = dyn.position(data)
        J = dyn.jacobian(data)
        for k, g in enumerate(self.geoms):
            V[k] = self._distance(m, data, g, p, self._n, self._w)
            mujoco.mj_jac(m, data, self._jac_b, None, self._w, int(m.geom_bodyid[g]))
            G[k] = self._n @ (J - self._jac_b)

    def segment(self, data: mujoco.MjData, k: int) -> Array:
        p = np.asarray(self.dynamics.position(data), dtype=np.float64)
        self._distance(self.model, data, self.geoms[k], p, self._n, self._w)
        return np.concatenate([p, self._w])

    def travel_gains(self, data: mujoco.MjData) -> Array:
        """‖J_p‖₂ of the point plus :func:`geom_travel_gain` of each obstacle geom."""
        point = kernels.spectral_norm(self.dynamics.jacobian(data))
        return np.array([point + geom_travel_gain(self.model, data, g) for g in self.geoms])


class GeomSpheres(Constraint):
    """Robot geoms against ``Sphere`` obstacles (3-D): V = distance from the geom to the centre
    minus the radius; G = −nᵀ J_g(w) with n the geom's outward normal at the witness w."""

    def __init__(
        self, model: mujoco.MjModel, geoms: Sequence[int], spheres: Sequence[Sphere]
    ) -> None:
        from mjcbf.safety import shapes

        for g in geoms:
            shapes.check_point_geom(model, g)
        self.model, self.geoms = model, tuple(geoms)
        self.pairs = [(g, s) for g in self.geoms for s in range(len(spheres))]
        self.centers = np.array([s.center for s in spheres], dtype=np.float64)
        self.radii = np.array([s.radius for s in spheres], dtype=np.float64)
        self.size = len(self.pairs)
        self.names = tuple(
            f"{_name(model, mujoco.mjtObj.mjOBJ_GEOM, g)}|{spheres[s]!r}" for g, s in self.pairs
        )
        self._distance = shapes.point_geom_distance
        self._n, self._w = np.zeros(3), np.zeros(3)
        self._jac = np.zeros((3, model.nv))

    def distances(self, data: mujoco.MjData, V: Array) -> None:
        for k, (g, s) in enumerate(self.pairs):
            d = self._distance(self.model, data, g, self.centers[s], self._n, self._w)
            V[k] = d - self.radii[s]

    def jacobian(self, data: mujoco.MjData, V: Array, G: Array) -> None:
        m = self.model
        for k, (g, s) in enumerate(self.pairs):
            d = self._distance(m, data, g, self.centers[s], self._n, self._w)
            V[k] = d - self.radii[s]
            mujoco.mj_jac(m, data, self._jac, None, self._w, int(m.geom_bodyid[g]))
            G[k] = -(self._n @ self._jac)

    def segment(self, data: mujoco.MjData, k: int) -> Array:
        g, sphere = self.pairs[k]
        centre = self.centers[sphere]
        self._distance(self.model, data, g, centre, self._n, self._w)
        return np.concatenate([self._w, centre - self.radii[sphere] * self._n])

    def travel_gains(self, data: mujoco.MjData) -> Array:
        """:func:`geom_travel_gain` of each robot geom (the spheres are fixed)."""
        return np.array([geom_travel_gain(self.model, data, g) for g, _ in self.pairs])


class JointLimits(Constraint):
    """Every limited hinge and slide joint kept in its range: V = q − q_lo and q_hi − q [rad or
    m], G = ±e (the joint's dof); Ġ = 0."""

    def __init__(self, model: mujoco.MjModel) -> None:
        kinds = (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE))
        joints = [
            j for j in range(model.njnt) if model.jnt_limited[j] and model.jnt_type[j] in kinds
        ]
        if not joints:
            raise InvalidParameterError(
                "joint_limits=True needs at least one limited hinge or slide joint; the model has "
                "none"
            )
        self.model = model
        self.qadr = np.array([model.jnt_qposadr[j] for j in joints for _ in (0, 1)])
        self.dof = np.array([model.jnt_dofadr[j] for j in joints for _ in (0, 1)])
        self.sign = np.tile([1.0, -1.0], len(joints))
        self.offset = np.array(
            [
                -model.jnt_range[j, 0] if s == 0 else model.jnt_range[j, 1]
                for j in joints
                for s in (0, 1)
            ]
        )
        self.size = 2 * len(joints)
        self.names = tuple(
            f"{_name(model, mujoco.mjtObj.mjOBJ_JOINT, j)}:{side}"
            for j in joints
            for side in ("lo", "hi")
        )

    def distances(self, data: mujoco.MjData, V: Array) -> None:
        V[:] = self.sign * data.qpos[self.qadr] + self.offset

    def jacobian(self, data: mujoco.MjData, V: Array, G: Array) -> None:
        self.distances(data, V)
        G[:] = 0.0
        G[np.arange(self.size), self.dof] = self.sign


class Clearance:
    """Every barrier of a filter, stacked: the one owner of V, G and h̃ (and the continuous rows).

    Args:
        model: The MuJoCo model.
        constraints: The kinds of barrier, each with its own V.
    """

    def __init__(self, model: mujoco.MjModel, constraints: Sequence[Constraint]) -> None:
        self.model, self.constraints = model, tuple(constraints)
        sizes = [c.size for c in self.constraints]
        self.size = int(sum(sizes))
        self.slices = []
        start = 0
        for size in sizes:
            self.slices.append(slice(start, start + size))
            start += size
        self.names = tuple(n for c in self.constraints for n in c.names)
        self._V, self._h = np.zeros(self.size), np.zeros(self.size)
        self._G = np.zeros((self.size, model.nv))
        self._scratch: mujoco.MjData | None = None
        point = [c for c in self.constraints if isinstance(c, PointObstacles)]
        # the paper's case: one compiled min over the point's obstacles
        self.point_only = point[0] if len(point) == len(self.constraints) == 1 else None

    def distances(self, data: mujoco.MjData) -> Array:
        """V of every barrier [m] (a reused buffer). Valid after ``mj_kinematics``."""
        for c, sl in zip(self.constraints, self.slices, strict=True):
            c.distances(data, self._V[sl])
        return self._V

    def min_distance(self, data: mujoco.MjData) -> float:
        """min over the barriers of V [m]. Valid after ``mj_kinematics``."""
        if self.point_only is not None:
            return self.point_only.min_distance(data)
        return float(np.min(self.distances(data)))

    def headways(self, data: mujoco.MjData, tau_d: float, h: Array, V: Array, rate: bool) -> None:
        """V and (when ``rate``, after ``mj_comPos`` too) h̃ = V + τ_d V̇ of every barrier."""
        for c, sl in zip(self.constraints, self.slices, strict=True):
            c.headways(data, tau_d, h[sl], V[sl], rate)

    def segment(self, data: mujoco.MjData, index: int) -> Array:
        """The witness segment of barrier ``index`` (robot point, obstacle point) [m], shape (6,),
        NaN for a joint limit. Valid after ``mj_kinematics``."""
        for c, sl in zip(self.constraints, self.slices, strict=True):
            if sl.start <= index < sl.stop:
                return c.segment(data, index - sl.start)
        raise IndexError(f"barrier {index} of {self.size}")

    def jacobian(self, data: mujoco.MjData) -> tuple[Array, Array]:
        """(V, G = ∂V/∂q) of every barrier (reused buffers). Shapes (size,), (size, nv)."""
        for c, sl in zip(self.constraints, self.slices, strict=True):
            c.jacobian(data, self._V[sl], self._G[sl])
        return self._V, self._G

    def gdot_qdot(self, data: mujoco.MjData) -> Array:
        """Ġ q̇ = (∂(G q̇)/∂q) q̇ of every barrier [m/s²], by a central difference along q̇ on a
        scratch copy of the state (mocap poses included). Shape (size,)."""
        m, qvel = self.model, data.qvel
        speed = math.sqrt(float(qvel @ qvel))
        if speed == 0.0:
            return np.zeros(self.size)
        if self._scratch is None:
            self._scratch = mujoco.MjData(m)
        s = self._scratch
        s.mocap_pos[:], s.mocap_quat[:] = data.mocap_pos, data.mocap_quat
        s.qvel[:] = qvel
        eps = FD_TRAVEL / speed  # [s]
        rates = []
        for sign in (1.0, -1.0):
            s.qpos[:] = data.qpos
            mujoco.mj_integratePos(m, s.qpos, qvel, sign * eps)
            mujoco.mj_kinematics(m, s)
            mujoco.mj_comPos(m, s)
            rates.append(self.jacobian(s)[1] @ qvel)
        return np.asarray((rates[0] - rates[1]) / (2.0 * eps))

    def rows(
        self, data: mujoco.MjData, sol: Array, tau_d: float
    ) -> tuple[Array, Array, Array, Array]:
        """The continuous rows ``L u + a + α(h̃) ≥ 0`` of every barrier (Eqs. 12-13 in general
        form): L = τ_d G M⁻¹B, a = V̇ + τ_d (Ġq̇ + G M⁻¹c), with V̇ = G q̇; and h̃, V. ``sol`` is
        M⁻¹[Bᵀ; cᵀ] (``AffineDynamics.solve``). Valid after ``mj_forward``."""
        nu = sol.shape[0] - 1
        gdq = self.gdot_qdot(data)  # first: it reuses the buffers of jacobian()
        V, G = self.jacobian(data)
        Vdot = G @ data.qvel
        L = tau_d * (G @ sol[:nu].T)
        a = Vdot + tau_d * (gdq + G @ sol[nu])
        return L, a, V + tau_d * Vdot, V.copy()

    def settled_margin(self, data: mujoco.MjData, speed: float, rate: float) -> float:
        """min over the barriers of V − 2 ‖G‖ ‖q̇‖ / k [m]: what is left of V once a settled
        braking (M q̈ = −k M q̇) has moved the joints by at most 2 ‖q̇‖ / k. Valid after
        ``mj_kinematics`` and ``mj_comPos``."""
        V = self.distances(data)
        worst = math.inf
        for c, sl in zip(self.constraints, self.slices, strict=True):
            gains = c.travel_gains(data)
            margin = float(np.min(V[sl] - 2.0 * gains * speed / rate))
            if math.isnan(margin):  # no bound: it fails the caller's check
                return margin
            worst = min(worst, margin)
        return worst


class MinDistance:
    """min over the barriers of V at one ``MjData`` [m], for the loops that measure it after
    every physics step (the shield's rollouts). The paper's case reads the point's position
    through a view of ``data`` taken once and calls the compiled kernel; every other case is
    ``Clearance.min_distance``. Call after ``mj_kinematics``.

    Args:
        clearance: The barriers.
        data: The ``MjData`` it measures (a scratch of the caller's).
    """

    def __init__(self, clearance: Clearance, data: mujoco.MjData) -> None:
        self.clearance, self.data = clearance, data
        self._bind()

    def _bind(self) -> None:
        point = self.clearance.point_only
        self._point = None if point is None else point.dynamics.position(self.data)  # a view
        self._packed = None if point is None else point.packed

    def __getstate__(self) -> dict[str, object]:
        return {"clearance": self.clearance, "data": self.data}

    def __setstate__(self, state: dict[str, object]) -> None:
        """After unpickling or copying: the view is taken again, of the new ``data``."""
        self.__dict__.update(state)
        self._bind()

    def __call__(self) -> float:
        if self._point is not None and self._packed is not None:
            return float(kernels.min_distance(self._point, *self._packed))
        return self.clearance.min_distance(self.data)
