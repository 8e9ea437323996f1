"""Whole-body barriers: rows of every geom pair by finite differences, bad input, mocap moves."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import mujoco
import numpy as np
import pytest

from mjcbf import CBFFilter, Geom, HalfSpace, Sphere, Subtree
from mjcbf.errors import InvalidParameterError, UnknownNameError, UnsupportedModelError
from mjcbf.safety.geometry import Clearance, GeomPairs, self_collision_pairs

# A 3-DoF spatial arm of capsules (motors, gravity, damping) and one obstacle of every type MuJoCo
# measures; the "slider" box rides a slide joint, so the physics moves it like the robot.
_ARM = """
<mujoco>
  <compiler angle="radian"/>
  <!-- ccd_tolerance: the convex solver (ellipsoid, mesh pairs) as precise as the test needs -->
  <option timestep="0.002" gravity="0 0 -9.81" ccd_tolerance="1e-11">
    <flag contact="disable"/>
  </option>
  <asset><mesh name="tetra" vertex="0 0 0  0.2 0 0  0 0.2 0  0 0 0.2"/></asset>
  <worldbody>
    <body name="link1" pos="0 0 0.2">
      <joint name="j1" axis="0 0 1" damping="0.1" range="-3 3"/>
      <geom name="g1" type="capsule" fromto="0 0 0 0 0 0.3" size="0.05"/>
      <body name="link2" pos="0 0 0.3">
        <joint name="j2" axis="0 1 0" damping="0.1" range="-2 2"/>
        <geom name="g2" type="capsule" fromto="0 0 0 0.4 0 0" size="0.04"/>
        <body name="link3" pos="0.4 0 0">
          <joint name="j3" axis="0 1 0" damping="0.1" range="-2.5 2.5"/>
          <geom name="g3" type="box" size="0.15 0.03 0.02" pos="0.15 0 0"/>
          <site name="tip" pos="0.3 0 0"/>
        </body>
      </body>
    </body>
    <body name="obstacles" mocap="true" pos="0 0 0">
      <geom name="o_sphere" type="sphere" size="0.1" pos="0.7 0.3 0.6" contype="0" conaffinity="0"/>
      <geom name="o_capsule" type="capsule" size="0.05 0.2" pos="0.2 -0.6 0.5"
            euler="0.3 0.2 0.1" contype="0" conaffinity="0"/>
      <geom name="o_box" type="box" size="0.1 0.15 0.05" pos="0.8 -0.2 0.3"
            euler="0.2 0.4 0.3" contype="0" conaffinity="0"/>
      <geom name="o_cylinder" type="cylinder" size="0.08 0.2" pos="-0.4 0.4 0.6"
            euler="0.5 0 0.2" contype="0" conaffinity="0"/>
      <geom name="o_ellipsoid" type="ellipsoid" size="0.1 0.15 0.2" pos="0.5 0.5 0.9"
            euler="0.1 0.2 0.3" contype="0" conaffinity="0"/>
      <geom name="o_mesh" type="mesh" mesh="tetra" pos="-0.5 -0.4 0.3" contype="0"
            conaffinity="0"/>
      <geom name="o_plane" type="plane" size="2 2 0.1" pos="0 0 -0.1" contype="0"
            conaffinity="0"/>
    </body>
    <body name="slider" pos="0.3 0.6 0.3">
      <joint name="slide" type="slide" axis="1 0.2 0" damping="0.5"/>
      <geom name="o_slider" type="box" size="0.06 0.06 0.06" euler="0.3 0.1 0"
            contype="0" conaffinity="0"/>
    </body>
  </worldbody>
  <actuator>
    <motor name="m1" joint="j1" gear="5"/>
    <motor name="m2" joint="j2" gear="5"/>
    <motor name="m3" joint="j3" gear="5"/>
  </actuator>
</mujoco>
"""
MODEL = mujoco.MjModel.from_xml_string(_ARM)
OBSTACLE_GEOMS = [
    "o_sphere",
    "o_capsule",
    "o_box",
    "o_cylinder",
    "o_ellipsoid",
    "o_mesh",
    "o_plane",
    "o_slider",
]
ROBOT = Subtree("link1")
TAU_D = 0.4


def _state(rng: np.random.Generator) -> mujoco.MjData:
    data = mujoco.MjData(MODEL)
    data.qpos[:3] = rng.uniform(-1.0, 1.0, 3)
    data.qvel[:] = rng.uniform(-1.0, 1.0, MODEL.nv)
    mujoco.mj_forward(MODEL, data)
    return data


def _headways(clearance: Clearance, data: mujoco.MjData) -> np.ndarray:
    mujoco.mj_kinematics(MODEL, data)
    mujoco.mj_comPos(MODEL, data)
    h, V = np.zeros(clearance.size), np.zeros(clearance.size)
    clearance.headways(data, TAU_D, h, V, True)
    return h


def _shifted(data: mujoco.MjData, qacc: np.ndarray, dt: float) -> mujoco.MjData:
    """The state dt later to second order: q + dt q̇ + dt²/2 q̈, q̇ + dt q̈."""
    out = mujoco.MjData(MODEL)
    out.qpos[:] = data.qpos
    step = data.qvel + 0.5 * dt * qacc
    mujoco.mj_integratePos(MODEL, out.qpos, step, dt)
    out.qvel[:] = data.qvel + dt * qacc
    out.mocap_pos[:], out.mocap_quat[:] = data.mocap_pos, data.mocap_quat
    return out


@pytest.mark.parametrize("obstacle", OBSTACLE_GEOMS)
def test_rows_of_every_pair_type_match_finite_differences_of_h(obstacle: str) -> None:
    """dh̃/dt = L u + a (Eqs. 12-13 with G at the witness points and Ġq̇) equals the central
    difference of h̃ along MuJoCo's own motion, at generic states, for every robot geom."""
    cbf = CBFFilter(MODEL, [Geom(obstacle)], robot=ROBOT, time_headway=TAU_D, ctrl_bounds=None)
    rng = np.random.default_rng(OBSTACLE_GEOMS.index(obstacle))
    # MuJoCo's convex solver (ellipsoid, mesh) is only as precise as ccd_tolerance
    rel = 5e-3 if obstacle in ("o_ellipsoid", "o_mesh") else 2e-4
    checked = 0
    for _ in range(12):
        data = _state(rng)
        u = rng.uniform(-1.0, 1.0, MODEL.nu)
        data.ctrl[:] = u
        mujoco.mj_forward(MODEL, data)
        rows = cbf.rows(data)
        dt = 1e-5
        plus = _headways(cbf.clearance, _shifted(data, data.qacc, dt))
        minus = _headways(cbf.clearance, _shifted(data, data.qacc, -dt))
        fd = (plus - minus) / (2 * dt)
        for k, row in enumerate(rows):
            if row.V > 0.5:  # far pairs: their witness points can jump between faces
                continue
            predicted = float(row.L @ u + row.a)
            assert predicted == pytest.approx(fd[k], rel=rel, abs=2e-4), cbf.clearance.names[k]
            checked += 1
    assert checked >= 3


def test_gradient_G_is_the_derivative_of_V() -> None:
    """V̇ = G q̇ at the witness points (the envelope theorem), also for the moving slider."""
    clearance = Clearance(
        MODEL, [GeomPairs(MODEL, [(MODEL.geom("g2").id, MODEL.geom(g).id) for g in OBSTACLE_GEOMS])]
    )
    rng = np.random.default_rng(1)
    for _ in range(5):
        data = _state(rng)
        mujoco.mj_comPos(MODEL, data)
        G = clearance.jacobian(data)[1].copy()
        eps = 1e-6
        moved = []
        for sign in (1.0, -1.0):
            d = mujoco.MjData(MODEL)
            d.qpos[:] = data.qpos
            mujoco.mj_integratePos(MODEL, d.qpos, data.qvel, sign * eps)
            mujoco.mj_kinematics(MODEL, d)
            moved.append(clearance.distances(d).copy())
        np.testing.assert_allclose(G @ data.qvel, (moved[0] - moved[1]) / (2 * eps), atol=1e-6)


def test_mocap_obstacle_is_followed_without_rebuild() -> None:
    cbf = CBFFilter(MODEL, [Geom("o_box")], robot=ROBOT, ctrl_bounds=None)
    data = _state(np.random.default_rng(2))
    before = cbf.rows(data)[0].V
    data.mocap_pos[0] += (0.0, 0.0, 0.25)
    mujoco.mj_forward(MODEL, data)
    after = cbf.rows(data)[0].V
    ft = np.zeros(6)
    truth = mujoco.mj_geomDistance(
        MODEL, data, MODEL.geom("g1").id, MODEL.geom("o_box").id, 10.0, ft
    )
    assert after != pytest.approx(before)
    assert after == pytest.approx(truth, abs=1e-12)


def test_whole_body_filter_keeps_every_geom_out_under_an_adversary(
    closed_loop: Callable[..., tuple[float, int]],
) -> None:
    """The sampled-data condition with the whole subtree: the arm pushed into a box by full
    torque; V over every robot–obstacle pair, recomputed after every physics step, stays ≥ 0."""
    from mjcbf.safety.monitor import SafetyMonitor

    obstacles = [Geom("o_box"), Geom("o_slider")]
    cbf = CBFFilter(
        MODEL,
        obstacles,
        robot=ROBOT,
        time_headway=0.3,
        alpha=5.0,
        ctrl_bounds=None,
        discretization="sampled",
        period_steps=5,
    )
    monitor = SafetyMonitor(MODEL, obstacles, robot=ROBOT)
    data = mujoco.MjData(MODEL)
    data.qpos[:3] = (-0.3, 0.3, 0.2)
    mujoco.mj_forward(MODEL, data)
    assert monitor.distance(data) > 0.05
    box = data.geom_xpos[MODEL.geom("o_box").id].copy()
    jac = np.zeros((3, MODEL.nv))
    tip = MODEL.site("tip").id

    def push(k: int) -> np.ndarray:  # full torque that drives the tip at the box
        mujoco.mj_jacSite(MODEL, data, jac, None, tip)
        g = jac[:, :3].T @ (box - data.site_xpos[tip])
        return np.asarray(3.0 * g / max(float(np.max(np.abs(g))), 1e-9))

    def nearest_is_a_pair(result: Any) -> None:  # the per-pair diagnostic: the pair's names
        pair = result.nearest.split("|")
        assert pair[0] in ("g1", "g2", "g3") and pair[1] in ("o_box", "o_slider")

    min_V, active = closed_loop(
        cbf, data, push, monitor, 150, 5, feasible=False, check=nearest_is_a_pair
    )
    assert active > 20 and min_V >= 0.0


@pytest.mark.parametrize(
    ("kwargs", "error", "message"),
    [
        (
            {"obstacles": [Geom("nope")], "robot": ROBOT},
            UnknownNameError,
            "unknown obstacle geom 'nope'; the model's geoms: g1, g2, g3, o_sphere, o_capsule",
        ),
        (
            {"obstacles": [Geom("o_box")], "robot": ["g1", "gx"]},
            UnknownNameError,
            "unknown robot geom 'gx'; the model's geoms:",
        ),
        (
            {"obstacles": [Geom("g2")], "robot": ROBOT},
            InvalidParameterError,
            "geom 'g2' is both a robot geom and an obstacle; remove it from one",
        ),
        (
            {"obstacles": [Geom("o_box")], "robot": Subtree("obstacles")},
            InvalidParameterError,
            "Subtree('obstacles') has no collision geoms (contype or conaffinity != 0); its geoms: "
            "o_sphere, o_capsule, o_box",
        ),
        (
            {"obstacles": [Geom("o_box")], "robot": Subtree("nobody")},
            UnknownNameError,
            "unknown body: Subtree('nobody'); the model's bodies: link1, link2, link3",
        ),
        (
            {"obstacles": [Geom("o_box")], "robot": Subtree("world")},
            UnknownNameError,
            "the world body has no subtree to guard: Subtree('world')",
        ),
        (
            {"obstacles": [Geom("o_box")], "robot": ROBOT, "point": "tip"},
            InvalidParameterError,
            "give point= (one site or body) or robot= (geoms), not both",
        ),
        (
            {"obstacles": [Geom("o_box")], "robot": []},
            InvalidParameterError,
            "robot must name at least one geom, got an empty list",
        ),
        (
            {"obstacles": [HalfSpace((0.0, 0.0, 1.0), 0.0)], "robot": ROBOT},
            InvalidParameterError,
            "with robot=, obstacles must be mjcbf.Geom or 3-D mjcbf.Sphere",
        ),
        (
            {"obstacles": [Sphere((0.0, 0.0), 0.1)], "robot": ROBOT},
            InvalidParameterError,
            "with robot=, obstacles must be mjcbf.Geom or 3-D mjcbf.Sphere",
        ),
        (
            {"obstacles": [Geom("o_box")], "point": "tip", "self_collision": True},
            InvalidParameterError,
            "self_collision=True needs robot= (the robot's geoms), not a single point",
        ),
    ],
)
def test_bad_whole_body_input_is_refused_by_name(
    kwargs: dict[str, object], error: type[Exception], message: str
) -> None:
    with pytest.raises(error) as err:
        CBFFilter(MODEL, **kwargs)  # type: ignore[arg-type]
    assert message in str(err.value)


def test_a_geom_type_mujoco_cannot_measure_is_refused() -> None:
    xml = """<mujoco><asset><hfield name="hf" nrow="3" ncol="3" size="1 1 0.1 0.1"/></asset>
      <worldbody><geom name="ground" type="hfield" hfield="hf"/>
      <body name="b"><joint axis="0 0 1"/><geom name="g" size="0.1" pos="0.5 0 0"/></body>
      </worldbody><actuator><motor joint="j" /></actuator></mujoco>""".replace(
        '<joint axis="0 0 1"/>', '<joint name="j" axis="0 0 1"/>'
    )
    model = mujoco.MjModel.from_xml_string(xml)
    with pytest.raises(UnsupportedModelError) as err:
        CBFFilter(model, [Geom("ground")], robot=Subtree("b"))
    assert str(err.value) == (
        "obstacle geom 'ground' is of type mjGEOM_HFIELD, whose distance MuJoCo cannot measure "
        "(mj_geomDistance); use a primitive or a convex mesh"
    )


def test_self_collision_pairs_follow_mujocos_filter() -> None:
    """Parent-child pairs and <exclude> are dropped, contype/conaffinity respected."""
    xml = """<mujoco><worldbody>
      <body name="a"><joint axis="0 0 1"/><geom name="ga" size="0.1"/>
        <body name="b" pos="0.3 0 0"><joint axis="0 0 1"/><geom name="gb" size="0.1"/>
          <body name="c" pos="0.3 0 0"><joint axis="0 0 1"/><geom name="gc" size="0.1"/>
            <geom name="gc2" size="0.05" pos="0.1 0 0" contype="2" conaffinity="2"/>
            <body name="d" pos="0.3 0 0"><joint axis="0 0 1"/><geom name="gd" size="0.1"/>
            </body></body></body></body></worldbody>
      <contact><exclude body1="a" body2="d"/></contact></mujoco>"""
    model = mujoco.MjModel.from_xml_string(xml)
    geoms = [model.geom(n).id for n in ("ga", "gb", "gc", "gc2", "gd")]
    pairs = {
        (model.geom(a).name, model.geom(b).name) for a, b in self_collision_pairs(model, geoms)
    }
    # a-b, b-c, c-d parents; a-d excluded; gc2 (contype 2) meets nothing of type 1; gc/gc2 one body
    assert pairs == {("ga", "gc"), ("gb", "gd")}


def test_point_against_a_model_geom_matches_the_python_sphere() -> None:
    """The arm's tip against the env's own obstacle geom (a sphere on a mocap body) gives the same
    rows as the equivalent mjcbf.Sphere, the paper's closed form (Eqs. 8-13)."""
    import gymnasium as gym

    from mjcbf.envs.two_link_arm import TwoLinkArmEnv

    env = gym.make("mjcbf/TwoLinkArm-v0", gravity=9.81).unwrapped
    assert isinstance(env, TwoLinkArmEnv)
    env.reset(seed=3, options={"scenario": "paper-vertical"})
    model, data = env.model, env.data
    data.qvel[:] = (0.7, -0.4)
    mujoco.mj_forward(model, data)
    by_geom = CBFFilter(model, [Geom("obstacle_geom")], time_headway=1.8)
    by_sphere = CBFFilter(model, env.obstacles, time_headway=1.8)
    (g,), (s,) = by_geom.rows(data), by_sphere.rows(data)
    assert g.V == pytest.approx(s.V, abs=1e-12) and g.h == pytest.approx(s.h, abs=1e-12)
    np.testing.assert_allclose(g.L, s.L, rtol=1e-9, atol=1e-12)
    assert g.a == pytest.approx(s.a, rel=1e-6, abs=1e-8)
    # moving the geom (mocap) moves the barrier; the Python sphere stays where it was built
    data.mocap_pos[model.body("obstacle").mocapid[0]] += (0.1, 0.0, 0.0)
    mujoco.mj_forward(model, data)
    assert by_geom.rows(data)[0].V != pytest.approx(by_sphere.rows(data)[0].V, abs=1e-3)
    env.close()


def test_an_obstacle_moved_during_the_period_is_outside_the_guarantee() -> None:
    """docs/geometry.md: the prediction assumes the mocap pose of the call. A box pushed into a
    resting arm between two physics steps is entered; the filter answers only at its next call."""
    from mjcbf.safety.monitor import SafetyMonitor

    cbf = CBFFilter(
        MODEL,
        [Geom("o_box")],
        robot=ROBOT,
        ctrl_bounds=None,
        discretization="sampled",
        period_steps=5,
    )
    monitor = SafetyMonitor(MODEL, [Geom("o_box")], robot=ROBOT)
    data = mujoco.MjData(MODEL)
    data.qpos[:3] = (-0.3, 0.3, 0.2)
    mujoco.mj_forward(MODEL, data)
    hold = CBFFilter(MODEL, [Geom("o_box")], robot=ROBOT, ctrl_bounds=None).rows(data)
    assert min(r.V for r in hold) > 0.05
    result = cbf.filter(data, np.zeros(MODEL.nu))
    assert result.feasible
    data.ctrl[:] = result.u
    tip = data.geom_xpos[MODEL.geom("g3").id].copy()
    for _ in range(5):  # the user moves the box onto the link within the period
        data.mocap_pos[0] += (tip - data.geom_xpos[MODEL.geom("o_box").id]) / 3.0
        mujoco.mj_step(MODEL, data)
    assert monitor.distance(data) < 0.0
    mujoco.mj_forward(MODEL, data)
    later = cbf.filter(data, np.zeros(MODEL.nu))  # the next call sees it and acts
    assert later.V < 0.0 and later.active


@pytest.mark.parametrize("as_geom", [False, True])
def test_the_settle_bound_covers_a_link_turning_about_itself(as_geom: bool) -> None:
    """A bar on a hinge at its middle, a ball 1 m from the axis, V = 5e-5 m: the witness point
    hardly moves while the bar's ends swing in. Braking to rest enters the ball, so the state
    must not be certified (a bound of ‖G‖ at the witness would certify it)."""
    rc, V0 = (0.001, 7e-5) if as_geom else (0.01, 5e-5)
    r = 1.0 - rc - V0
    xml = f"""<mujoco><option timestep="0.002" gravity="0 0 0"/><worldbody>
      <body name="link"><joint name="j" axis="0 0 1"/>
        <geom name="bar" type="capsule" fromto="-0.5 0 0 0.5 0 0" size="{rc}" mass="1"/></body>
      <geom name="ball" pos="0 1 0" size="{r}" contype="0" conaffinity="0"/></worldbody>
      <actuator><motor joint="j" ctrlrange="-50 50"/></actuator></mujoco>"""
    model = mujoco.MjModel.from_xml_string(xml)
    obstacle = Geom("ball") if as_geom else Sphere((0.0, 1.0, 0.0), r)
    cbf = CBFFilter(model, [obstacle], robot=["bar"], discretization="sampled", period_steps=1)
    shield = cbf.shield
    assert shield is not None
    data = mujoco.MjData(model)
    data.qvel[0] = 1.2
    mujoco.mj_forward(model, data)
    certificate = cbf.certify(data)
    probe = mujoco.MjData(model)  # the braking plan, continued by hand to rest
    probe.qvel[0] = 1.2
    mujoco.mj_forward(model, probe)
    min_V = cbf.clearance.min_distance(probe)
    for _ in range(300):
        probe.ctrl[:] = shield.braking_ctrl(probe)[0]
        for _ in range(shield.hold_periods * shield.n_steps):
            mujoco.mj_step(model, probe)
            mujoco.mj_kinematics(model, probe)
            min_V = min(min_V, cbf.clearance.min_distance(probe))
        mujoco.mj_forward(model, probe)
    assert min_V < 0.0
    assert not certificate.certified


def test_info_names_the_nearest_pair_and_its_witness_points() -> None:
    import gymnasium as gym

    import mjcbf

    env = mjcbf.SafeActionWrapper(
        gym.make(mjcbf.ARM7_ENV_ID), [Geom("obstacle")], robot=Subtree("link1"), time_headway=0.2
    )
    env.reset(seed=0)
    model, data = env.unwrapped.model, env.unwrapped.data  # type: ignore[attr-defined]
    _, _, _, _, info = env.step(env.action_space.sample())
    robot_geom, obstacle = info["cbf"]["nearest"].split("|")
    segment = info["cbf"]["witness"]
    assert segment.shape == (6,) and np.all(np.isfinite(segment))
    ft = np.zeros(6)
    mujoco.mj_kinematics(model, data)
    dist = mujoco.mj_geomDistance(
        model, data, model.geom(robot_geom).id, model.geom(obstacle).id, 10.0, ft
    )
    np.testing.assert_allclose(segment, ft, atol=1e-12)
    assert np.linalg.norm(segment[:3] - segment[3:]) == pytest.approx(abs(dist), abs=1e-9)


def test_a_nan_obstacle_pose_is_unusable_not_a_crash() -> None:
    """Review finding: a NaN mocap pose crashed mj_geomDistance; now the filter gives a finite
    best effort with feasible=False, and the ground truth counts it as a violation."""
    from mjcbf.safety.monitor import SafetyMonitor

    data = _state(np.random.default_rng(5))
    data.mocap_pos[0, 0] = np.nan
    mujoco.mj_forward(MODEL, data)
    for discretization in ("continuous", "sampled"):
        cbf = CBFFilter(
            MODEL, [Geom("o_box")], robot=ROBOT, ctrl_bounds=None, discretization=discretization
        )
        result = cbf.filter(data, np.ones(MODEL.nu))
        assert np.all(np.isfinite(result.u)) and not result.feasible
    assert SafetyMonitor(MODEL, [Geom("o_box")], robot=ROBOT).distance(data) == -np.inf


def test_the_compiled_spectral_norm_bounds_the_svds_from_above() -> None:
    """‖J‖₂ of the settle bound: never below ``np.linalg.norm(J, 2)``, at most 1e-12 relative
    above it, on random, rank-deficient, nearly degenerate and badly scaled Jacobians; 0 for 0;
    inf (no bound) for a non-finite J."""
    from mjcbf.safety.kernels import spectral_norm

    rng = np.random.default_rng(11)
    cases = []
    for n in (1, 2, 3, 7):
        for _ in range(300):
            J = rng.normal(size=(3, n)) * 10.0 ** rng.uniform(-3, 3)
            if rng.random() < 0.3:
                J[2] = 0.0  # planar arm
            cases.append(J)
    U, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    W, _ = np.linalg.qr(rng.normal(size=(2, 2)))
    cases.append(U[:, :2] @ np.diag([1.0, 1.0 - 5.6e-9]) @ W.T)  # nearly equal top values
    cases += [s * np.array([[1.0, 1.0], [1.0, 1.0], [0.0, 0.0]]) for s in (1e-200, 1e-80, 1e160)]
    for J in cases:
        exact = np.linalg.norm(J, 2)
        assert exact <= spectral_norm(J) <= exact * (1.0 + 2e-12)
    assert spectral_norm(np.zeros((3, 4))) == 0.0
    assert spectral_norm(np.array([[np.nan, 0.0], [0.0, 0.0], [0.0, 0.0]])) == np.inf
    assert spectral_norm(np.array([[np.inf, 0.0], [0.0, 0.0], [0.0, 0.0]])) == np.inf
