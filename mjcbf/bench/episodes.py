"""Episodes of the violation benchmark, drawn reproducibly from a seed, and their nominal policies.

Episode ``i`` of seed ``s`` is drawn from ``numpy.random.SeedSequence(s, spawn_key=(i,))`` alone:
it does not depend on how many episodes are drawn, on the configuration it is run under, on the
worker or on the backend. A quick run's episodes are the first episodes of the full sweep.

Each episode of the point-mass 2-link arm (l₁ = l₂ = 1 m, M₁ = M₂ = 1 kg, RK4 at 1 ms) has:

- gravity 0 (the ``paper`` plane) or 9.81 m/s² along −y (``paper-vertical``), alternating;
- 1 to 3 spherical obstacles (discs in the arm's plane), centres 0.6-2.0 m from the base,
  radii 0.1-0.3 m;
- a start q(0), q̇(0) with q̇ uniform in [−2, 2]² rad/s, drawn until V ≥ 2 cm and
  h̃ = V + τ_d V̇ ≥ 0 (Eq. 8, τ_d = 1.8 s) for every obstacle: inside the safe set;
- a reference r [rad] whose tip position is inside the first obstacle or behind it (beyond its
  centre on the line from the start's tip), by inverse kinematics;
- a nominal policy (assigned in turn so that every few episodes cover all three):
  ``pd`` (Eq. 5, τ = M(q)(K_p(r − q) − K_d q̇), K_p log-uniform in [0.1, 4] s⁻² from the
  paper's gain to the README's stiff one, K_d = K_p/2 s⁻¹ as in the paper's 0.1/0.05),
  ``random`` (torques uniform in ±5 N m, each held for 0.1 s, the same in time whatever the
  control period: the undamped arm's speed random-walks to ~10 rad/s in 10 s), or
  ``adversarial`` (the tip driven at the nearest obstacle's centre at full torque:
  τ = τ_nom Jᵀn / ‖Jᵀn‖_∞, n the unit vector from the tip to the centre).

Every policy's torque is clipped to ±τ_nom = ``NOMINAL_TORQUE`` = 40 N m per joint (gravity needs
at most (M₁L₁ + M₂(L₁+L₂)) g = 29.4 N m at the shoulder), so the nominal torque of an episode is
the same function of the state under every configuration.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any

import mujoco
import numpy as np
from numpy.typing import NDArray

from mjcbf.safety.barriers import Sphere

Array = NDArray[np.float64]

POLICIES = ("pd", "random", "adversarial")
REFERENCE_KINDS = ("inside", "behind")
GRAVITIES = (0.0, 9.81)  # [m/s^2] along −y: the paper plane and the vertical reading
NOMINAL_TORQUE = 40.0  # τ_nom [N m]: every nominal torque is clipped to ±τ_nom per joint
RANDOM_TORQUE = 5.0  # [N m] the random policy's torques are uniform in ±RANDOM_TORQUE per joint
TIME_HEADWAY = 1.8  # τ_d [s] of the filters and of the start's safe-set test (Eq. 8)
START_SPEED = 2.0  # [rad/s] q̇(0) uniform in [−START_SPEED, START_SPEED]^2
START_MARGIN = 0.02  # [m] the start keeps V ≥ this from every obstacle surface
RANDOM_HOLD = 0.1  # [s] the random policy holds each torque this long (a multiple of 20 ms)
PD_GAINS = (0.1, 4.0)  # [1/s^2] K_p log-uniform in this range; K_d = K_p / 2 [1/s]
OBSTACLE_DISTANCE = (0.6, 2.0)  # [m] obstacle centre from the shoulder
OBSTACLE_RADIUS = (0.1, 0.3)  # [m]
LINK = 1.0  # [m] l₁ = l₂ of the benchmark's arm
_MAX_TRIES = 10_000


@dataclass(frozen=True)
class Episode:
    """One episode: everything needed to simulate it under any configuration.

    Attributes:
        index: Position in the sweep (0, 1, ...).
        seed: The sweep's seed; (seed, index) determine everything below.
        duration: Simulated time [s].
        gravity: Gravity along −y [m/s^2].
        obstacles: ((centre x, centre y), radius) of each disc [m].
        q0: q(0) [rad]. qd0: q̇(0) [rad/s].
        reference: r [rad]; its tip position is inside or behind obstacle 0.
        reference_kind: "inside" or "behind".
        policy: "pd", "random" or "adversarial".
        kp: K_p [1/s^2] and kd: K_d [1/s] of the PD policy (0 for the others).
        random_torques: The random policy's torques [N m], one pair per ``RANDOM_HOLD`` s.
    """

    index: int
    seed: int
    duration: float
    gravity: float
    obstacles: tuple[tuple[tuple[float, float], float], ...]
    q0: tuple[float, float]
    qd0: tuple[float, float]
    reference: tuple[float, float]
    reference_kind: str
    policy: str
    kp: float
    kd: float
    random_torques: tuple[tuple[float, float], ...]

    def spheres(self) -> tuple[Sphere, ...]:
        """The obstacles as ``mjcbf.Sphere`` discs (2-number centres: x-y distances)."""
        return tuple(Sphere(center=c, radius=r) for c, r in self.obstacles)

    def summary(self) -> dict[str, Any]:
        """The episode as JSON-ready values (without the random policy's torque table)."""
        out = asdict(self)
        out.pop("random_torques")
        out["obstacles"] = [{"center": list(c), "radius": r} for c, r in self.obstacles]
        return out


def tip(q: Array | tuple[float, float]) -> Array:
    """Tip position p(q) of the benchmark's arm [m]. Shape (2,)."""
    q1, q12 = q[0], q[0] + q[1]
    return np.array([LINK * (math.cos(q1) + math.cos(q12)), LINK * (math.sin(q1) + math.sin(q12))])


def inverse_kinematics(target: Array, elbow: float) -> tuple[float, float]:
    """Joint angles [rad] that put the tip at ``target`` [m] (clamped into the workspace).

    Args:
        target: Tip position. Shape (2,).
        elbow: +1 or −1: the sign of q₂ (the two IK branches).
    """
    dist = float(np.clip(np.linalg.norm(target), 0.05, 2.0 * LINK - 1e-3))
    angle = math.atan2(float(target[1]), float(target[0]))
    cos_q2 = (dist * dist - 2.0 * LINK * LINK) / (2.0 * LINK * LINK)
    q2 = elbow * math.acos(max(-1.0, min(1.0, cos_q2)))
    q1 = angle - math.atan2(LINK * math.sin(q2), LINK + LINK * math.cos(q2))
    return (math.remainder(q1, 2.0 * math.pi), q2)


def _tip_velocity(q: Array, qd: Array) -> Array:
    s1, s12 = math.sin(q[0]), math.sin(q[0] + q[1])
    c1, c12 = math.cos(q[0]), math.cos(q[0] + q[1])
    jac = np.array([[-s1 - s12, -s12], [c1 + c12, c12]]) * LINK
    return np.asarray(jac @ qd, dtype=np.float64)


def _headway(p: Array, v: Array, center: Array, radius: float) -> tuple[float, float]:
    """(V, h̃) of one disc at tip position p and velocity v (Eqs. 8-9)."""
    e = p - center
    d = float(np.linalg.norm(e))
    return d - radius, d - radius + TIME_HEADWAY * float(e @ v) / d


def sample_episode(seed: int, index: int, duration: float) -> Episode:
    """Episode ``index`` of the sweep with seed ``seed`` (see the module docstring)."""
    rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(index,)))
    policy = POLICIES[index % len(POLICIES)]
    reference_kind = REFERENCE_KINDS[(index // len(POLICIES)) % len(REFERENCE_KINDS)]
    gravity = GRAVITIES[(index // (len(POLICIES) * len(REFERENCE_KINDS))) % len(GRAVITIES)]
    n_obstacles = int(rng.choice([1, 2, 3], p=[0.5, 0.25, 0.25]))
    obstacles = []
    for _ in range(n_obstacles):
        angle = rng.uniform(-math.pi, math.pi)
        dist = rng.uniform(*OBSTACLE_DISTANCE)
        radius = rng.uniform(*OBSTACLE_RADIUS)
        obstacles.append(((dist * math.cos(angle), dist * math.sin(angle)), radius))
    centers = [np.array(c) for c, _ in obstacles]
    for _ in range(_MAX_TRIES):
        q = rng.uniform(-math.pi, math.pi, size=2)
        qd = rng.uniform(-START_SPEED, START_SPEED, size=2)
        p, v = tip(q), _tip_velocity(q, qd)
        values = [_headway(p, v, c, r) for c, (_, r) in zip(centers, obstacles, strict=True)]
        if all(V >= START_MARGIN and h >= 0.0 for V, h in values):
            break
    else:  # pragma: no cover - the obstacles never cover the whole workspace
        raise RuntimeError(f"no safe start found for episode {index} of seed {seed}")
    center, radius = centers[0], obstacles[0][1]
    if reference_kind == "inside":
        angle = rng.uniform(-math.pi, math.pi)
        offset = rng.uniform(0.0, 0.8) * radius
        target = center + offset * np.array([math.cos(angle), math.sin(angle)])
    else:  # behind: beyond the centre, on the line from the start's tip through it
        direction = (center - p) / float(np.linalg.norm(center - p))
        target = center + rng.uniform(1.2, 2.0) * radius * direction
    reference = inverse_kinematics(target, elbow=float(rng.choice([-1.0, 1.0])))
    kp = float(math.exp(rng.uniform(math.log(PD_GAINS[0]), math.log(PD_GAINS[1]))))
    n_holds = math.ceil(duration / RANDOM_HOLD + 1e-9)
    torques = rng.uniform(-RANDOM_TORQUE, RANDOM_TORQUE, size=(n_holds, 2))
    return Episode(
        index=index,
        seed=seed,
        duration=float(duration),
        gravity=gravity,
        obstacles=tuple(((float(c[0]), float(c[1])), float(r)) for c, r in obstacles),
        q0=(float(q[0]), float(q[1])),
        qd0=(float(qd[0]), float(qd[1])),
        reference=reference,
        reference_kind=reference_kind,
        policy=policy,
        kp=kp if policy == "pd" else 0.0,
        kd=kp / 2.0 if policy == "pd" else 0.0,
        random_torques=tuple((float(a), float(b)) for a, b in torques)
        if policy == "random"
        else (),
    )


def sample_episodes(seed: int, n: int, duration: float) -> list[Episode]:
    """Episodes 0 .. n−1 of the sweep with seed ``seed``, each ``duration`` s long."""
    return [sample_episode(seed, i, duration) for i in range(n)]


NominalPolicy = Callable[[float, mujoco.MjData], Array]


def make_policy(
    episode: Episode, model: mujoco.MjModel, site: str = "end_effector"
) -> NominalPolicy:
    """The episode's nominal policy: ``policy(t, data) -> τ`` [N m], shape (nv,), |τ_i| ≤ τ_nom.

    ``data`` must be current (after ``mj_forward``): PD reads M(q) from ``mj_fullM`` and the
    adversary reads J from ``mj_jacSite``. ``t`` is the time of the control step [s].
    """
    lim = NOMINAL_TORQUE
    if episode.policy == "pd":
        M = np.zeros((model.nv, model.nv))
        r = np.array(episode.reference)
        kp, kd = episode.kp, episode.kd

        def pd(t: float, data: mujoco.MjData) -> Array:
            mujoco.mj_fullM(model, data, M)
            return np.clip(M @ (kp * (r - data.qpos) - kd * data.qvel), -lim, lim)

        return pd
    if episode.policy == "random":
        table = np.array(episode.random_torques)

        def random(t: float, data: mujoco.MjData) -> Array:
            k = min(int(t / RANDOM_HOLD + 1e-9), len(table) - 1)
            return np.asarray(table[k], dtype=np.float64)

        return random
    centers = np.array([c for c, _ in episode.obstacles])
    radii = np.array([r for _, r in episode.obstacles])
    site_id = model.site(site).id
    jac = np.zeros((3, model.nv))

    def adversarial(t: float, data: mujoco.MjData) -> Array:
        p = data.site_xpos[site_id, :2]
        e = centers - p
        dist = np.linalg.norm(e, axis=1)
        k = int(np.argmin(dist - radii))
        mujoco.mj_jacSite(model, data, jac, None, site_id)
        g = jac[:2].T @ (e[k] / max(float(dist[k]), 1e-9))
        scale = float(np.max(np.abs(g)))
        return np.asarray(lim * g / scale if scale > 1e-9 else np.zeros(model.nv))

    return adversarial
