"""point_geom_distance against MuJoCo's mj_geomDistance, finite differences and closed forms."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from mjcbf.errors import InvalidParameterError, UnsupportedModelError
from mjcbf.safety.shapes import SUPPORTED_TYPES, check_point_geom, point_geom_distance

R_PROBE = 1e-3  # [m] radius of the probe sphere: V(p) = mj_geomDistance(probe, geom) + r
CENTER = np.array([0.4, -0.2, 0.7])
POSE = 'pos="0.4 -0.2 0.7" axisangle="1 2 3 40"'  # off-origin, rotated about a non-axis direction

# ccd_tolerance tightened from MuJoCo's 1e-6: the sphere-ellipsoid pair goes through the convex
# solver, whose answer is only that precise (the other pairs here have closed forms in MuJoCo).
XML = f"""
<mujoco>
  <option ccd_tolerance="1e-13" ccd_iterations="1000"><flag contact="disable"/></option>
  <default><geom contype="0" conaffinity="0"/></default>
  <worldbody>
    <geom name="plane" type="plane" size="1 1 0.1" pos="0.1 -0.2 0.3" axisangle="1 2 3 40"/>
    <geom name="sphere" type="sphere" size="0.3" {POSE}/>
    <geom name="capsule" type="capsule" size="0.2 0.35" {POSE}/>
    <geom name="box" type="box" size="0.3 0.2 0.45" {POSE}/>
    <geom name="cylinder" type="cylinder" size="0.25 0.4" {POSE}/>
    <geom name="ellipsoid" type="ellipsoid" size="0.3 0.45 0.2" {POSE}/>
    <body name="probe" mocap="true"><geom name="probe" type="sphere" size="{R_PROBE}"/></body>
  </worldbody>
</mujoco>
"""
SOLIDS = ["sphere", "capsule", "box", "cylinder", "ellipsoid"]


@pytest.fixture(scope="module")
def scene() -> tuple[mujoco.MjModel, mujoco.MjData]:
    model = mujoco.MjModel.from_xml_string(XML)
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    return model, data


def _V(model: mujoco.MjModel, data: mujoco.MjData, geom: int, p: np.ndarray) -> float:
    return point_geom_distance(model, data, geom, p, np.zeros(3), np.zeros(3))


def _local_inside(name: str, size: np.ndarray, q: np.ndarray) -> bool:
    """Whether the geom-frame point q is inside the solid (an independent membership test)."""
    if name == "sphere":
        return bool(q @ q < size[0] ** 2)
    if name == "capsule":
        z = np.clip(q[2], -size[1], size[1])
        return bool(q[0] ** 2 + q[1] ** 2 + (q[2] - z) ** 2 < size[0] ** 2)
    if name == "box":
        return bool(np.all(np.abs(q) < size))
    if name == "cylinder":
        return bool(q[0] ** 2 + q[1] ** 2 < size[0] ** 2 and abs(q[2]) < size[1])
    return bool(np.sum((q / size) ** 2) < 1.0)


def _points(
    model: mujoco.MjModel, data: mujoco.MjData, name: str, inside: bool, count: int, seed: int
) -> list[np.ndarray]:
    """``count`` random world points inside (or outside, within 0.6 m) the geom ``name``."""
    rng = np.random.default_rng(seed)
    g = model.geom(name).id
    R = data.geom_xmat[g].reshape(3, 3)
    size = model.geom_size[g]
    points: list[np.ndarray] = []
    while len(points) < count:
        q = rng.uniform(-1.0, 1.0, 3) * (np.max(size[:3]) + (0.0 if inside else 0.6))
        if _local_inside(name, size, q) == inside:
            points.append(data.geom_xpos[g] + R @ q)
    return points


@pytest.mark.parametrize("inside", [False, True], ids=["outside", "inside"])
@pytest.mark.parametrize("name", [*SOLIDS, "plane"])
def test_matches_mj_geom_distance(
    scene: tuple[mujoco.MjModel, mujoco.MjData], name: str, inside: bool
) -> None:
    model, data = scene
    if name == "plane":
        points = [CENTER + np.random.default_rng(i).uniform(-0.8, 0.8, 3) for i in range(200)]
    else:
        points = _points(
            model, data, name, inside, 100, seed=2 * [*SOLIDS, "plane"].index(name) + inside
        )
    g, probe = model.geom(name).id, model.geom("probe").id
    fromto = np.zeros(6)
    checked = 0
    for p in points:
        V = _V(model, data, g, p)
        if name == "plane" and (V < 0.0) != inside:
            continue
        if abs(V) < 2.0 * R_PROBE:  # the probe straddles the surface: MuJoCo sees a contact
            continue
        data.mocap_pos[0] = p
        mujoco.mj_kinematics(model, data)
        expected = mujoco.mj_geomDistance(model, data, probe, g, 10.0, fromto) + R_PROBE
        assert V == pytest.approx(expected, abs=3e-6), p
        assert (V < 0.0) == inside
        checked += 1
    assert checked >= 20


def test_ellipsoid_inside_independent(scene: tuple[mujoco.MjModel, mujoco.MjData]) -> None:
    """Inside an ellipsoid MuJoCo's convex solver (EPA) is only as exact as ccd_tolerance, so
    also check independently: the witness is on the surface, p − witness is along the normal
    there (KKT), and no point of a dense surface sample is nearer."""
    model, data = scene
    g = model.geom("ellipsoid").id
    e = model.geom_size[g]
    R, c = data.geom_xmat[g].reshape(3, 3), data.geom_xpos[g]
    th, ph = np.meshgrid(np.linspace(0.0, np.pi, 600), np.linspace(0.0, 2 * np.pi, 1200))
    surface = np.stack(
        [e[0] * np.sin(th) * np.cos(ph), e[1] * np.sin(th) * np.sin(ph), e[2] * np.cos(th)], -1
    ).reshape(-1, 3)
    n, w = np.zeros(3), np.zeros(3)
    for p in _points(model, data, "ellipsoid", True, 20, seed=7):
        V = point_geom_distance(model, data, g, p, n, w)
        x = R.T @ (w - c)
        assert np.sum((x / e) ** 2) == pytest.approx(1.0, abs=1e-12)
        normal = R @ (x / e**2)
        np.testing.assert_allclose(n, normal / np.linalg.norm(normal), atol=1e-12)
        np.testing.assert_allclose(p - V * n, w, atol=1e-10)
        nearest = np.min(np.linalg.norm(surface - R.T @ (p - c), axis=1))
        assert -V <= nearest + 1e-12
        assert nearest - (-V) < 2e-3  # the sample's spacing


@pytest.mark.parametrize("inside", [False, True], ids=["outside", "inside"])
@pytest.mark.parametrize("name", SOLIDS)
def test_gradient_is_unit_normal_and_witness_on_surface(
    scene: tuple[mujoco.MjModel, mujoco.MjData], name: str, inside: bool
) -> None:
    model, data = scene
    g = model.geom(name).id
    n, w = np.zeros(3), np.zeros(3)
    h = 1e-6
    for p in _points(model, data, name, inside, 40, seed=11 + inside):
        V = point_geom_distance(model, data, g, p, n, w)
        fd = np.array(
            [(_V(model, data, g, p + h * ei) - _V(model, data, g, p - h * ei)) / (2 * h)
             for ei in np.eye(3)]
        )  # fmt: skip
        np.testing.assert_allclose(n, fd, atol=1e-5)
        assert np.linalg.norm(n) == pytest.approx(1.0, abs=1e-12)
        np.testing.assert_allclose(w, p - V * n, atol=1e-10)
        assert _V(model, data, g, w) == pytest.approx(0.0, abs=1e-10)


def test_plane_exact(scene: tuple[mujoco.MjModel, mujoco.MjData]) -> None:
    model, data = scene
    g = model.geom("plane").id
    z_axis = data.geom_xmat[g].reshape(3, 3)[:, 2]
    n, w = np.zeros(3), np.zeros(3)
    for p in [CENTER, -CENTER, data.geom_xpos[g] + 0.25 * z_axis, np.zeros(3)]:
        V = point_geom_distance(model, data, g, p, n, w)
        assert V == pytest.approx((p - data.geom_xpos[g]) @ z_axis, abs=1e-14)
        np.testing.assert_allclose(n, z_axis, atol=1e-15)
        np.testing.assert_allclose(w, p - V * z_axis, atol=1e-15)


def test_closed_forms_and_degenerate_points(scene: tuple[mujoco.MjModel, mujoco.MjData]) -> None:
    """Local-frame points with known answers, among them the degenerate ones (any unit n)."""
    model, data = scene
    n, w = np.zeros(3), np.zeros(3)

    def at(name: str, q: tuple[float, float, float]) -> float:
        g = model.geom(name).id
        p = data.geom_xpos[g] + data.geom_xmat[g].reshape(3, 3) @ np.array(q)
        V = point_geom_distance(model, data, g, p, n, w)
        assert np.linalg.norm(n) == pytest.approx(1.0, abs=1e-14)
        np.testing.assert_allclose(w, p - V * n, atol=1e-14)
        return V

    assert at("sphere", (0.0, 0.0, 0.0)) == pytest.approx(-0.3, abs=1e-14)
    assert at("capsule", (0.0, 0.0, 0.1)) == pytest.approx(-0.2, abs=1e-14)
    assert at("capsule", (0.0, 0.0, 0.6)) == pytest.approx(0.05, abs=1e-14)
    assert at("box", (0.0, 0.0, 0.0)) == pytest.approx(-0.2, abs=1e-14)
    assert at("box", (0.1, 0.0, 0.3)) == pytest.approx(-0.15, abs=1e-14)  # y and z faces tie
    assert at("box", (0.4, 0.3, 0.55)) == pytest.approx(math.sqrt(0.03), abs=1e-14)
    assert at("cylinder", (0.0, 0.0, 0.0)) == pytest.approx(-0.25, abs=1e-14)
    assert at("cylinder", (0.0, 0.0, 0.3)) == pytest.approx(-0.1, abs=1e-14)  # on the axis
    assert at("cylinder", (0.0, 0.35, 0.1)) == pytest.approx(0.1, abs=1e-14)
    assert at("cylinder", (0.18, 0.24, 0.52)) == pytest.approx(0.13, abs=1e-14)  # rim region
    assert at("ellipsoid", (0.0, 0.0, 0.0)) == pytest.approx(-0.2, abs=1e-14)
    assert at("ellipsoid", (0.0, 0.0, 0.5)) == pytest.approx(0.3, abs=1e-14)
    assert at("ellipsoid", (0.0, 0.6, 0.0)) == pytest.approx(0.15, abs=1e-14)
    # Inside, on the minor plane, inside the evolute: the closest point leaves the plane, at
    # x_i = e_i² y_i/(e_i² − e_z²) (i = x, y) and x_z from the surface equation; a point just off
    # the plane (the Newton branch) must agree.
    e, y = np.array([0.3, 0.45, 0.2]), np.array([0.01, 0.02, 0.0])
    x = np.zeros(3)
    x[:2] = e[:2] ** 2 * y[:2] / (e[:2] ** 2 - e[2] ** 2)
    x[2] = e[2] * math.sqrt(1.0 - (x[0] / e[0]) ** 2 - (x[1] / e[1]) ** 2)
    expected = -float(np.linalg.norm(x - y))
    assert at("ellipsoid", (0.01, 0.02, 0.0)) == pytest.approx(expected, abs=1e-14)
    assert at("ellipsoid", (0.01, 0.02, 1e-9)) == pytest.approx(expected, abs=1e-9)


def test_ellipsoid_with_equal_axes_is_a_sphere() -> None:
    model = mujoco.MjModel.from_xml_string(
        f'<mujoco><worldbody><geom type="ellipsoid" size="0.3 0.3 0.3" {POSE}/>'
        f'<geom type="sphere" size="0.3" {POSE}/></worldbody></mujoco>'
    )
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    rng = np.random.default_rng(3)
    for _ in range(50):
        p = CENTER + rng.uniform(-0.6, 0.6, 3)
        assert _V(model, data, 0, p) == pytest.approx(_V(model, data, 1, p), abs=1e-14)


UNSUPPORTED_XML = """
<mujoco>
  <asset>
    <mesh name="tet" vertex="0 0 0  0.1 0 0  0 0.1 0  0 0 0.1"/>
    <hfield name="terrain" nrow="3" ncol="3" size="1 1 0.1 0.1"/>
  </asset>
  <worldbody>
    <geom name="tet" type="mesh" mesh="tet"/>
    <geom type="hfield" hfield="terrain"/>
    <geom name="ball" type="sphere" size="0.1"/>
  </worldbody>
</mujoco>
"""
SUPPORTED = "plane, sphere, capsule, ellipsoid, cylinder, box"


@pytest.mark.parametrize(
    ("geom", "label", "kind"), [(0, "'tet'", "mesh"), (1, "#1", "hfield")], ids=["mesh", "hfield"]
)
def test_unsupported_types_raise(geom: int, label: str, kind: str) -> None:
    model = mujoco.MjModel.from_xml_string(UNSUPPORTED_XML)
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    message = (
        f"geom {label} is a {kind}: the distance from a point is computed only to geoms of type "
        f"{SUPPORTED}; for this geom use robot=mjcbf.Subtree(...) (geom-to-geom distances by "
        "MuJoCo) instead of a point"
    )
    with pytest.raises(UnsupportedModelError) as raised:
        check_point_geom(model, geom)
    assert str(raised.value) == message
    with pytest.raises(UnsupportedModelError) as raised:
        point_geom_distance(model, data, geom, np.ones(3), np.zeros(3), np.zeros(3))
    assert str(raised.value) == message
    check_point_geom(model, 2)
    with pytest.raises(InvalidParameterError, match=r"geom id must be in \[0, 3\), got 3"):
        check_point_geom(model, 3)


def test_supported_types() -> None:
    assert {int(t) for t in SUPPORTED_TYPES} == {
        int(mujoco.mjtGeom.mjGEOM_PLANE),
        int(mujoco.mjtGeom.mjGEOM_SPHERE),
        int(mujoco.mjtGeom.mjGEOM_CAPSULE),
        int(mujoco.mjtGeom.mjGEOM_ELLIPSOID),
        int(mujoco.mjtGeom.mjGEOM_CYLINDER),
        int(mujoco.mjtGeom.mjGEOM_BOX),
    }
