"""The braking shield (mjcbf.safety.shield): certified set, forward invariance, no violation under
torque limits from certified states, on our arm at 20 ms and on Reacher-v5."""

# ruff: noqa: I001
from __future__ import annotations

from collections.abc import Callable

import math

import mjcbf  # noqa: F401
import gymnasium as gym
import mujoco
import numpy as np
import pytest

from mjcbf import SafeActionWrapper, Sphere
from mjcbf.envs.two_link_arm import TwoLinkArmEnv
from mjcbf.envs.model import ArmParameters, build_model
from mjcbf.errors import InvalidParameterError
from mjcbf.safety.shield import MARGIN
from mjcbf.safety.conditions import SampledCondition
from mjcbf.safety.filter import CBFFilter
from mjcbf.safety.dynamics import PointDynamics
from mjcbf.safety.monitor import SafetyMonitor
from conftest import CHAIN_XML

OBSTACLE = Sphere((0.0, -2.0), 0.2)


def _arm(gear: float = 40.0, gravity: float = 0.0, frame_skip: int = 20) -> TwoLinkArmEnv:
    env = TwoLinkArmEnv(gear=gear, gravity=gravity, frame_skip=frame_skip)
    env.reset(seed=0)
    return env


def _wrap(env: TwoLinkArmEnv, shield: str = "on") -> SafeActionWrapper:
    return SafeActionWrapper(env, OBSTACLE, shield=shield)


def test_braking_from_a_settled_certificate_never_reaches_the_obstacle() -> None:
    """What the certificate promises after its rollout ends (settled): keep braking 3 s more,
    V stays ≥ 0 and the tip moves no further than the bound 2‖J‖‖q̇‖/k."""
    env = _arm(gravity=9.81)
    wrapper = _wrap(env)
    shield = wrapper.cbf.shield
    assert shield is not None
    env.set_state(np.array([-1.0, 0.8]), np.array([2.0, -1.0]))
    assert wrapper.certify().certified
    data = env.data
    settled = None
    site = env.model.site("end_effector").id
    for _ in range(400):
        mujoco.mj_forward(env.model, data)
        u, raw = shield.braking_ctrl(data)
        speed = float(np.linalg.norm(data.qvel))
        if settled is None and 2.0 * speed <= 0.05 * shield.rate and np.all(np.abs(raw) < 0.9):
            jac = np.zeros((3, 2))
            mujoco.mj_jacSite(env.model, data, jac, None, site)
            bound = 2.0 * np.linalg.norm(jac, 2) * speed / shield.rate
            settled = (data.site_xpos[site, :2].copy(), bound)
        data.ctrl[:] = u
        for _ in range(env.frame_skip):
            mujoco.mj_step(env.model, data)
            assert wrapper.monitor.distance(data) >= 0.0
        if settled is not None:
            assert np.linalg.norm(data.site_xpos[site, :2] - settled[0]) <= settled[1]
    assert settled is not None
    assert np.max(np.abs(data.qvel)) < 1e-3


def test_the_certificate_says_why_a_state_is_not_certified() -> None:
    env = _arm()
    wrapper = _wrap(env)
    # the tip at 1 cm from the surface, moving at it at 2 m/s: no ±40 N m stops that in time
    q = np.array([-math.pi / 2 + 0.105, 0.0])
    env.set_state(q, np.array([-1.0, 0.0]))
    cert = wrapper.certify()
    assert not cert.certified and cert.reason == "violation" and cert.min_V < MARGIN
    env.set_state(np.array([math.pi / 2, 0.0]), np.zeros(2))  # far away, at rest
    cert = wrapper.certify()
    assert cert.certified and cert.reason == "rest" and cert.stop_time == 0.0
    weak = _arm(gear=10.0, gravity=9.81)  # gravity needs 29 N m at the shoulder: cannot hold
    weak.set_state(np.array([0.0, 0.0]), np.zeros(2))
    cert = _wrap(weak).certify()
    assert not cert.certified and cert.reason == "hold"


def test_from_an_uncertified_state_the_filter_says_so_and_brakes() -> None:
    env = _arm()
    wrapper = _wrap(env)
    env.set_state(np.array([-math.pi / 2 + 0.105, 0.0]), np.array([-1.0, 0.0]))
    u = wrapper.action(np.array([-1.0, 0.0]))
    result = wrapper.last_result
    assert result is not None and not result.feasible and result.status == "infeasible"
    assert np.all(np.isfinite(u)) and result.shield is not None and result.shield.weight == 1.0
    assert u[0] > 0.0  # braking: against q̇₁ < 0


def test_far_from_the_obstacle_the_nominal_passes_unchanged() -> None:
    env = _arm()
    wrapper = _wrap(env)
    env.set_state(np.array([math.pi / 2, 0.0]), np.zeros(2))
    nominal = np.array([0.1, -0.05])
    u = wrapper.action(nominal)
    assert wrapper.last_result is not None and wrapper.last_result.status == "nominal"
    np.testing.assert_array_equal(u, nominal)


def test_the_wrapper_shields_by_default_only_under_ctrl_bounds() -> None:
    env = _arm()
    assert SafeActionWrapper(env, OBSTACLE).cbf.shield is not None
    assert SafeActionWrapper(env, OBSTACLE, shield="off").cbf.shield is None
    free = build_model(ArmParameters(ctrl_limited=False))  # MuJoCo does not clamp its ctrl
    unbounded = CBFFilter(free, OBSTACLE, ctrl_bounds=None, discretization="sampled")
    assert unbounded.shield is None
    with pytest.raises(InvalidParameterError, match=r"ctrl_bounds=None \(unbounded\) on a model"):
        CBFFilter(env.model, OBSTACLE, ctrl_bounds=None, discretization="sampled")


def test_bad_shield_options_are_refused() -> None:
    env = _arm()
    with pytest.raises(InvalidParameterError, match="shield must be one of auto, on, off"):
        CBFFilter(env.model, OBSTACLE, discretization="sampled", shield="yes")
    with pytest.raises(InvalidParameterError, match="needs discretization='sampled'"):
        CBFFilter(env.model, OBSTACLE, shield="on")
    with pytest.raises(InvalidParameterError, match="certify\\(\\) needs the braking shield"):
        CBFFilter(env.model, OBSTACLE).certify(env.data)


def test_reacher_wrapper_certifies_and_steps() -> None:
    env = gym.make("Reacher-v5")
    wrapper = SafeActionWrapper(env, Sphere((0.0, 0.15), 0.04), point="fingertip")
    wrapper.reset(seed=3)
    assert wrapper.cbf.shield is not None
    assert wrapper.certify().certified
    for _ in range(10):
        _, _, _, _, info = wrapper.step(np.array([1.0, -1.0]))
        assert info["cbf"]["feasible"] and info["cost"] == 0.0


LIMITED_CHAIN_XML = CHAIN_XML.replace(
    '<joint name="j2" type="hinge" axis="0 1 0"/>',
    '<joint name="j2" type="hinge" axis="0 1 0" range="-1.5 1.5"/>',
).replace(
    """    <motor name="m1" joint="j1" gear="20"/>
    <motor name="m2" joint="j2" gear="30"/>
    <position name="p3" joint="j3" kp="15" kv="1"/>""",
    """    <motor name="m1" joint="j1" gear="20" ctrlrange="-1 1"/>
    <motor name="m2" joint="j2" gear="30" ctrlrange="-1 1"/>
    <position name="p3" joint="j3" kp="15" kv="1" ctrlrange="-2 2"/>""",
)


@pytest.mark.parametrize("point", ["tip", "c"])
def test_a_3_link_spatial_chain_stays_out_of_a_3d_sphere(
    point: str, closed_loop: Callable[..., tuple[float, int]]
) -> None:
    """Any arm: 3 joints, damping, armature, a joint limit, gravity, a position actuator, ctrl
    bounds, 10 ms control at 1 ms RK4; a 3-D sphere; the point as a site or a body. An adversary
    pushes the point at the sphere's centre at full ctrl for 2 s: V ≥ 0 at every physics step."""
    model = mujoco.MjModel.from_xml_string(LIMITED_CHAIN_XML)
    assert model.jnt_limited[1] and model.dof_damping[0] > 0 and model.dof_armature[0] > 0
    data = mujoco.MjData(model)
    sphere = Sphere((0.62, 0.64, 0.56), 0.1)  # near where q = (0.8, -0.3, 0.6) puts the points
    cbf = CBFFilter(
        model, sphere, point=point, time_headway=0.3, discretization="sampled", period_steps=10
    )
    assert cbf.shield is not None  # "auto": ctrl is bounded
    monitor = SafetyMonitor(model, sphere, point)
    rng = np.random.default_rng(4)
    for _ in range(200):  # a certified start
        data.qpos[:] = rng.uniform(-1.2, 1.2, 3)
        data.qvel[:] = rng.uniform(-1.0, 1.0, 3)
        mujoco.mj_forward(model, data)
        if cbf.certify(data).certified:
            break
    assert cbf.certify(data).certified
    dyn = cbf.dynamics
    assert isinstance(dyn, PointDynamics)

    def adversary(k: int) -> np.ndarray:  # full ctrl that drives the point at the centre
        n = np.asarray(sphere.center) - dyn.position(data)
        g = dyn.actuators.B(data).T @ (dyn.jacobian(data).T @ n)
        return np.asarray(np.clip(g / np.max(np.abs(g)) * np.array([1.0, 1.0, 2.0]), -2.0, 2.0))

    min_V, active = closed_loop(cbf, data, adversary, monitor, 200, 10)
    assert min_V >= 0.0
    assert min_V < 0.1 and active > 50  # the adversary pushed it close; the filter held it


def test_the_shield_never_calls_a_state_inside_feasible() -> None:
    """Review finding: barely inside and moving out, the shield certified the next state and
    reported feasible=True; from inside an obstacle nothing is guaranteed."""
    env = _arm()
    wrapper = _wrap(env)
    env.set_state(np.array([-math.pi / 2 + 0.0999, 0.0]), np.array([1.0, 0.0]))
    wrapper.action(np.zeros(2))
    result = wrapper.last_result
    assert result is not None and result.V < 0.0
    assert not result.feasible and result.status == "infeasible"
    assert np.all(np.isfinite(result.u))


@pytest.mark.filterwarnings("ignore")
def test_an_unstable_simulation_is_never_certified() -> None:
    """Issue 12: at q̇ = 1e6 rad/s MuJoCo resets the scratch data to qpos0, which looks safe;
    the shield and the sampled-data prediction notice its warning and fail closed."""
    env = _arm()
    wrapper = _wrap(env)
    env.set_state(np.array([0.5, 0.3]), np.array([1e6, 0.0]))
    certificate = wrapper.certify()
    assert not certificate.certified and certificate.reason in ("unstable", "violation")
    wrapper.action(np.zeros(2))
    result = wrapper.last_result
    assert result is not None and not result.feasible and np.all(np.isfinite(result.u))
    sampled = SafeActionWrapper(env, OBSTACLE, shield="off")
    env.set_state(np.array([0.5, 0.3]), np.array([1e6, 0.0]))
    sampled.action(np.zeros(2))
    assert sampled.last_result is not None and not sampled.last_result.feasible


def test_a_changed_timestep_is_refused_with_the_fix() -> None:
    """Issue 12: the sampled condition's period and the shield's rates were computed from the
    timestep at construction; a later change raises instead of silently predicting wrongly."""
    env = _arm()
    cbf = CBFFilter(env.model, OBSTACLE, discretization="sampled")
    mujoco.mj_forward(env.model, env.data)
    assert cbf.filter(env.data, np.zeros(2)).feasible
    env.model.opt.timestep = 0.002
    with pytest.raises(InvalidParameterError) as err:
        cbf.filter(env.data, np.zeros(2))
    assert str(err.value) == (
        "model.opt.timestep is 0.002 s, but the filter was built for 0.001 s: its control period "
        "and the braking shield's rates depend on it; build a new filter after changing the "
        "timestep"
    )


def _shielded_arm(gravity: float) -> tuple[CBFFilter, mujoco.MjModel]:
    model = build_model(ArmParameters(gear=40.0, gravity=gravity))
    cbf = CBFFilter(
        model, [OBSTACLE], time_headway=0.2, alpha=10.0, discretization="sampled", period_steps=5
    )
    return cbf, model


def _counting(
    simulated: Callable[[np.ndarray, np.ndarray, np.ndarray], float | None], hits: list[bool]
) -> Callable[[np.ndarray, np.ndarray, np.ndarray], float | None]:
    """``OnePeriodPrediction.simulated`` that also records whether it found the period."""

    def counted(start: np.ndarray, u: np.ndarray, end: np.ndarray) -> float | None:
        found = simulated(start, u, end)
        hits.append(found is not None)
        return found

    return counted


def test_reusing_the_nominal_checks_period_changes_no_answer() -> None:
    """The shield's period check of an answer that is û reuses the sampled filter's own check of
    û (the same start state and ctrl): along closed loops, a filter that reuses it and one that
    simulates every period itself give the same ctrl, feasibility and plan, call by call."""
    reused_calls = 0
    for gravity in (0.0, 9.81):
        cbf, model = _shielded_arm(gravity)
        plain, _ = _shielded_arm(gravity)
        assert cbf.shield is not None and plain.shield is not None
        plain.shield.prediction = None  # every period simulated by the shield itself
        prediction = cbf.shield.prediction
        assert prediction is not None
        hits: list[bool] = []
        prediction.simulated = _counting(prediction.simulated, hits)  # type: ignore[method-assign,assignment]
        rng = np.random.default_rng(7)
        for _episode in range(3):
            data = mujoco.MjData(model)
            data.qpos[:] = rng.uniform(-np.pi, np.pi, 2)
            data.qvel[:] = rng.uniform(-1.0, 1.0, 2)
            cbf.reset()
            plain.reset()
            for step in range(150):
                mujoco.mj_forward(model, data)
                u_hat = rng.uniform(-1.0, 1.0, 2) if step % 20 else np.array([0.0, -1.0])
                a, b = cbf.filter(data, u_hat), plain.filter(data, u_hat)
                np.testing.assert_array_equal(a.u, b.u)
                assert (a.feasible, a.status) == (b.feasible, b.status)
                np.testing.assert_array_equal(
                    cbf.shield._certified_next, plain.shield._certified_next
                )
                data.ctrl[:] = a.u
                for _ in range(cbf.shield.n_steps):
                    mujoco.mj_step(model, data)
        reused_calls += sum(hits)
    assert reused_calls > 50  # the period was reused, not only offered


def test_a_nan_distance_fails_the_period_check() -> None:
    """A distance that comes out NaN is no evidence of safety: the period check fails."""
    cbf, model = _shielded_arm(0.0)
    shield = cbf.shield
    assert shield is not None
    data = mujoco.MjData(model)
    data.qpos[:] = (-1.0, 0.3)
    mujoco.mj_forward(model, data)
    mujoco.mj_getState(model, data, shield._start, shield._spec)
    shield.prediction = None
    assert shield._period(np.zeros(2))  # far from the obstacle: the period passes
    probe = shield._min_V
    shield._min_V = lambda: math.nan  # type: ignore[assignment]
    assert not shield._period(np.zeros(2))
    assert not shield._rollout_from(shield._start).certified
    shield._min_V = probe  # the real probe reads a NaN point as NaN, not as far away
    shield._scratch.site_xpos[:] = np.nan
    assert math.isnan(probe())


def test_the_rollouts_distance_probe_follows_a_copied_filter() -> None:
    """The probe reads the robot point through a view of the shield's scratch MjData: a pickled
    or deep-copied filter's probe views its own scratch, not the original's."""
    import copy
    import pickle

    cbf, _ = _shielded_arm(0.0)
    assert cbf.shield is not None
    for twin in (pickle.loads(pickle.dumps(cbf)), copy.deepcopy(cbf)):
        shield, condition = twin.shield, twin.condition
        assert shield is not None and isinstance(condition, SampledCondition)
        probe, scratch = shield._min_V, shield._scratch
        assert probe.data is scratch and np.shares_memory(probe._point, scratch.site_xpos)
        assert not np.shares_memory(probe._point, cbf.shield._scratch.site_xpos)
        assert shield.prediction is condition.prediction


def test_the_ground_truth_reads_a_nan_state_as_unmeasurable() -> None:
    """The monitor (the benchmarks' ground truth) never reads a NaN point as far away: a NaN
    qpos gives −inf (counted as a violation), like a NaN pose of a measured geom."""
    model = build_model(ArmParameters(gear=40.0))
    monitor = SafetyMonitor(model, [OBSTACLE], point="end_effector")
    data = mujoco.MjData(model)
    data.qpos[:] = (-1.0, 0.3)
    assert 0.0 < monitor.distance(data) < np.inf
    data.qpos[:] = np.nan
    assert monitor.distance(data) == -np.inf
