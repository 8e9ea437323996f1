"""``mjcbf.episode.simulate_episode``: the one episode loop of ``simulate --env`` and the suites."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
import pytest

from mjcbf.envs.two_link_arm import TwoLinkArmEnv
from mjcbf.episode import FilterTally, simulate_episode
from mjcbf.errors import MjcbfError
from mjcbf.policies import adversarial_policy
from mjcbf.safety.barriers import Sphere
from mjcbf.safety.filter import FilterResult
from mjcbf.safety.geometry import Geom, Subtree, resolve_robot
from mjcbf.safety.monitor import SafetyMonitor
from mjcbf.safety.wrapper import SafeActionWrapper

OBSTACLE = Sphere(center=(0.0, 1.75), radius=0.2)  # [m] on the path of the arm's tip


def _arm(frame_skip: int = 5) -> TwoLinkArmEnv:
    env = TwoLinkArmEnv(gear=40.0, frame_skip=frame_skip)
    env.reset(seed=0)
    env.set_state(np.array([0.3, 0.4]), np.array([1.0, 0.5]))
    return env


def _towards_obstacle(k: int, data: mujoco.MjData) -> np.ndarray:
    """Full ctrl, both joints positive: the tip swings into ``OBSTACLE``."""
    return np.array([1.0, 0.6])


def test_V_after_every_physics_step_is_mujocos_geometry_of_the_stored_state() -> None:
    """Arm7 driven through its box: row j of ``measured`` is V of the state after physics step j,
    the same as ``mj_geomDistance`` over every robot-obstacle pair recomputed from that state."""
    env: Any = gym.make("mjcbf/Arm7-v0").unwrapped
    env.reset(seed=3)
    model, data = env.model, env.data
    robot = resolve_robot(model, Subtree("link1"))
    obstacle = model.geom("obstacle").id
    monitor = SafetyMonitor(model, [Geom("obstacle")], robot=Subtree("link1"))
    t0, dt, n_sub, n_ctrl = float(data.time), float(model.opt.timestep), int(env.frame_skip), 40
    states: list[tuple[float, Any, Any, Any]] = []

    def keep(j: int, d: mujoco.MjData) -> None:
        assert j == len(states)
        states.append((d.time, d.qpos.copy(), d.mocap_pos.copy(), d.mocap_quat.copy()))

    policy = adversarial_policy(env, obstacle, robot, None)
    run = simulate_episode(env, policy, monitor.distance, n_ctrl, after_physics_step=keep)
    assert run.measured.shape == (n_ctrl * n_sub,) and len(states) == n_ctrl * n_sub
    fresh = mujoco.MjData(model)
    expected = []
    for j, (t, qpos, mocap_pos, mocap_quat) in enumerate(states):
        assert t == pytest.approx(t0 + (j + 1) * dt, abs=1e-9)  # after the step, not before
        fresh.qpos[:], fresh.mocap_pos[:], fresh.mocap_quat[:] = qpos, mocap_pos, mocap_quat
        mujoco.mj_kinematics(model, fresh)
        expected.append(
            min(mujoco.mj_geomDistance(model, fresh, g, obstacle, 1e6, None) for g in robot)
        )
    np.testing.assert_array_equal(run.measured, expected)
    assert run.measured.min() < 0.0 < run.measured[0]  # it went in: V was measured inside too


@pytest.mark.parametrize("clip", [False, True])
def test_unfiltered_the_policy_is_held_over_the_period(clip: bool) -> None:
    """Without a filter: û (clipped to the action box only with ``clip``) is data.ctrl for the
    period's physics steps; the policy is called once per control step, at the forwarded state;
    nothing is timed or tallied."""
    env = _arm(frame_skip=4)
    model, fresh = env.model, mujoco.MjData(env.model)
    calls: list[tuple[int, float]] = []

    def policy(k: int, data: mujoco.MjData) -> np.ndarray:
        fresh.qpos[:] = data.qpos
        mujoco.mj_kinematics(model, fresh)  # after mj_step, data.xpos is of the previous qpos
        np.testing.assert_array_equal(data.site_xpos, fresh.site_xpos)
        calls.append((k, float(data.time)))
        return np.array([1.5 * np.sin(k), -0.5])

    run = simulate_episode(env, policy, lambda d: d.ctrl.copy(), 6, clip=clip)
    dt = float(env.model.opt.timestep)
    assert [k for k, _ in calls] == list(range(6))
    np.testing.assert_allclose([t for _, t in calls], np.arange(6) * 4 * dt, atol=1e-12)
    expected = np.clip(run.u_nominal, -1.0, 1.0) if clip else run.u_nominal
    np.testing.assert_array_equal(run.u, expected)
    assert clip == (not np.array_equal(run.u, run.u_nominal))  # 1.5 sin(2) is outside the box
    np.testing.assert_array_equal(run.measured, np.repeat(run.u, 4, axis=0))  # held, ZOH
    assert run.filter_ns.shape == (0,) and not run.active.any()
    assert run.tally.record() == FilterTally().record()


def test_the_filters_answer_is_applied_timed_and_tallied() -> None:
    """With a wrapper (the braking shield on): u is each ``FilterResult.u``; the tally and the
    active flags count what the results say; every call is timed."""
    env = _arm()
    wrapper = SafeActionWrapper(env, [OBSTACLE], time_headway=0.3, alpha=5.0, shield="on")
    results: list[FilterResult | None] = []
    monitor = SafetyMonitor(env.model, [OBSTACLE], "end_effector")
    run = simulate_episode(
        env,
        _towards_obstacle,
        monitor.distance,
        100,
        wrapper,
        after_filter=lambda k, r: results.append(r),
    )
    done = [r for r in results if r is not None]
    assert len(done) == 100
    np.testing.assert_array_equal(run.u, [r.u for r in done])
    np.testing.assert_array_equal(run.active, [r.active for r in done])
    tally = run.tally
    assert tally.active == sum(r.active for r in done) > 0  # the filter acted
    assert tally.infeasible == sum(not r.feasible for r in done)
    assert tally.shielded == sum(r.shield is not None and r.shield.weight > 0.0 for r in done)
    assert tally.correction == pytest.approx(sum(r.correction for r in done))
    assert run.filter_ns.shape == (100,) and (run.filter_ns > 0).all()
    assert run.measured.shape == (500,) and run.measured.min() >= 0.0  # kept out
    unfiltered = simulate_episode(_arm(), _towards_obstacle, monitor.distance, 100)
    assert unfiltered.measured.min() < 0.0  # the same policy without the filter goes in


def test_a_failing_filter_is_an_error_unless_failures_are_counted(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """An ``MjcbfError`` of the filter propagates; with ``failures=True`` it is a failure: û
    clipped is applied, ``after_filter`` gets None, the tally skips it."""
    env = _arm()
    wrapper = SafeActionWrapper(env, [OBSTACLE])
    filter_, calls = wrapper.cbf.filter, [0]

    def every_third_fails(data: mujoco.MjData, u: np.ndarray) -> FilterResult:
        calls[0] += 1
        if calls[0] % 3 == 2:
            raise MjcbfError("no answer")
        return filter_(data, u)

    monkeypatch.setattr(wrapper.cbf, "filter", every_third_fails)

    def policy(k: int, data: mujoco.MjData) -> np.ndarray:
        return np.array([2.0, -0.5])

    def measure(d: mujoco.MjData) -> float:
        return float(d.qpos[0])

    with pytest.raises(MjcbfError, match="no answer"):
        simulate_episode(env, policy, measure, 6, wrapper)
    calls[0] = 0
    got: list[FilterResult | None] = []
    run = simulate_episode(
        env, policy, measure, 6, wrapper, failures=True, after_filter=lambda k, r: got.append(r)
    )
    failed = [r is None for r in got]
    assert failed == [False, True, False, False, True, False]
    np.testing.assert_array_equal(run.u[failed], [[1.0, -0.5]] * 2)
    assert run.tally.active + run.tally.infeasible <= 4 and run.filter_ns.shape == (6,)
    assert not run.active[failed].any()
