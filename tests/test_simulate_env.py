"""``mjcbf simulate|compare --env``: any registered MuJoCo env, its files, video and figures."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import mujoco
import numpy as np
import pytest

from mjcbf import cli, simulate
from mjcbf.cli import main
from mjcbf.errors import InvalidParameterError
from mjcbf.policies import HOLD
from mjcbf.simulate import (
    ENV_TRAJECTORY_KEYS,
    POLICIES,
    EnvConfig,
    EnvRun,
    run_env,
)
from mjcbf.viz import figures, gl, video

ARM7 = ["--env", "mjcbf/Arm7-v0", "--robot", "link1", "--obstacle", "obstacle"]
SUMMARY_KEYS = set(simulate.SUMMARY_KEYS) | {
    "env",
    "robot",
    "obstacles",
}  # an env run's summary.json
LINKS = [f"link{i}_geom" for i in range(1, 8)]


def _truth(model: mujoco.MjModel, traj: dict[str, np.ndarray], row: int) -> float:
    """V of row ``row`` from its qpos and mocap poses, by mj_geomDistance (independent oracle)."""
    data = mujoco.MjData(model)
    data.qpos[:] = traj["qpos"][row]
    data.mocap_pos[:], data.mocap_quat[:] = traj["mocap_pos"][row], traj["mocap_quat"][row]
    mujoco.mj_kinematics(model, data)
    box = model.geom("obstacle").id
    return min(
        mujoco.mj_geomDistance(model, data, model.geom(g).id, box, 10.0, None) for g in LINKS
    )


@pytest.fixture(scope="module")
def arm7_runs() -> dict[bool, EnvRun]:
    """Arm7-v0 for 0.4 s under the adversarial policy, without (False) and with (True) the CBF."""
    return {
        filtered: run_env(
            EnvConfig(
                "mjcbf/Arm7-v0", ("obstacle",), robot="link1", filtered=filtered, duration=0.4
            ),
            progress=False,
        )
        for filtered in (False, True)
    }


# --- the command line ---------------------------------------------------------------------------
@pytest.mark.parametrize("filtered", [True, False])
def test_simulate_env_writes_the_documented_keys(tmp_path: Path, filtered: bool) -> None:
    out = tmp_path / "run"
    argv = ["simulate", *ARM7, "--duration", "0.4", "--no-video", "--quiet", "--out", str(out)]
    assert main(argv + ([] if filtered else ["--no-filter"])) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert SUMMARY_KEYS <= set(summary)
    assert summary["env"] == "mjcbf/Arm7-v0" and summary["filter"] is filtered
    assert summary["robot"] == "link1" and summary["obstacles"] == ["obstacle"]
    assert summary["steps"] == 200 and summary["duration_s"] == pytest.approx(0.4)  # 2 ms steps
    traj = np.load(out / "trajectory.npz")
    assert set(traj.files) == set(ENV_TRAJECTORY_KEYS)
    assert all(traj[k].shape[0] == 200 for k in ENV_TRAJECTORY_KEYS)
    assert traj["qpos"].shape == (200, 7) and traj["fromto"].shape == (200, 6)
    assert traj["mocap_pos"].shape == (200, 2, 3) and traj["mocap_quat"].shape == (200, 2, 4)
    np.testing.assert_allclose(traj["t"][[0, -1]], [0.002, 0.4])
    assert summary["min_V"] == pytest.approx(float(traj["V"].min()))
    assert summary["violation_steps"] == int(np.count_nonzero(traj["V"] < 0.0))
    assert summary["filter_active_steps"] == int(np.count_nonzero(traj["active"]))
    assert {p.name for p in (out / "figures").iterdir()} == {"ctrl.png", "h.png", "V.png"}
    if filtered:
        assert summary["violation_steps"] == 0 and summary["min_V"] >= 0.0
        assert summary["filter_active_steps"] > 0 and summary["max_correction"] > 0.0
    else:  # the adversarial targets drive the arm into the box
        assert summary["violation_steps"] > 0 and summary["min_V"] < -0.01
        assert summary["filter_active_steps"] == 0 and summary["max_correction"] == 0.0


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (
            ["--scenario", "paper", *ARM7],
            "mjcbf: error: --scenario and --env are mutually exclusive: give one",
        ),
        (
            ["--env", "mjcbf/Arm7-v0", "--robot", "link9", "--obstacle", "obstacle"],
            "mjcbf: error: unknown body: Subtree('link9'); the model's bodies: base, link1, link2, "
            "link3, link4, link5, link6, link7, obstacle_body, goal_body",
        ),
        (
            ["--env", "mjcbf/Arm7-v0", "--robot", "link1", "--obstacle", "box"],
            "mjcbf: error: unknown obstacle geom 'box'; the model's geoms: floor, base_geom, "
            "link1_geom, link2_geom, link3_geom, link4_geom, link5_geom, link6_geom, link7_geom, "
            "tool_marker, obstacle, goal",
        ),
        (
            ["--env", "mjcbf/Arm7-v0", "--point", "tip", "--obstacle", "obstacle"],
            "mjcbf: error: unknown point 'tip': it is neither a site nor a body of the model; "
            "sites: end_effector; bodies: base, link1, link2, link3, link4, link5, link6, link7, "
            "obstacle_body, goal_body",
        ),
        (
            ["--env", "NoSuchEnv-v0", "--robot", "link1", "--obstacle", "obstacle"],
            "mjcbf: error: cannot make env 'NoSuchEnv-v0': ",
        ),
        (
            ["--env", "mjcbf/Arm7-v0", "--obstacle", "obstacle"],
            "mjcbf: error: --env needs the robot: --robot BODY (its subtree's collision geoms) or "
            "--point SITE_OR_BODY, exactly one",
        ),
        (
            ["--env", "mjcbf/Arm7-v0", "--robot", "link1"],
            "mjcbf: error: --env needs at least one --obstacle GEOM",
        ),
        (
            ["--scenario", "paper", "--policy", "random", "--seed", "3"],
            "mjcbf: error: --policy, --seed need --env (the paper's scenarios fix the arm, the "
            "obstacle and the PD controller)",
        ),
    ],
)
@pytest.mark.parametrize("command", ["simulate", "compare"])
def test_bad_runs_are_refused_in_one_line_and_write_nothing(
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    command: str,
    argv: list[str],
    message: str,
) -> None:
    out = tmp_path / "out"
    assert main([command, *argv, "--out", str(out), "--quiet"]) == 2
    captured = capsys.readouterr()
    assert captured.err.startswith(message) and captured.err.count("\n") == 1, captured.err
    assert captured.out == ""
    assert not out.exists()


def test_the_clis_policy_choices_are_the_simulations() -> None:
    assert cli.POLICIES == POLICIES


def test_compare_env_writes_a_side_by_side_video(tmp_path: Path) -> None:
    problem = gl.rendering_problem()
    if problem is not None:
        pytest.skip(f"no headless OpenGL backend can make a context: {problem}")
    import imageio_ffmpeg

    out = tmp_path / "cmp"
    argv = ["compare", *ARM7, "--duration", "0.4", "--out", str(out), "--no-plots", "--quiet"]
    assert main([*argv, "--width", "160", "--height", "120", "--fps", "10"]) == 0
    for run in ("unfiltered", "filtered"):
        summary = json.loads((out / run / "summary.json").read_text())
        assert summary["filter"] is (run == "filtered") and summary["steps"] == 200
    reader = imageio_ffmpeg.read_frames(str(out / "video.mp4"))
    meta = next(reader)
    assert tuple(meta["size"]) == (320, 120) and meta["fps"] == pytest.approx(10)
    frames = np.stack([np.frombuffer(f, np.uint8).reshape(120, 320, 3) for f in reader])
    assert frames.shape == (4, 120, 320, 3)  # 0.4 s at 10 fps, real time
    assert frames.mean() > 60 and frames.std() > 20  # not black, not flat
    assert all(frame.max() > 100 for frame in frames)
    # by the end the unfiltered arm is in the box, the filtered one outside it
    last = frames[-1].astype(int)
    assert np.abs(last[:, :160] - last[:, 160:]).mean() > 1.0


# --- the recorded run ---------------------------------------------------------------------------
def test_V_is_the_ground_truth_and_fromto_the_nearest_pair(arm7_runs: dict[bool, EnvRun]) -> None:
    for run in arm7_runs.values():
        traj, model = run.trajectory, run.env.model
        for row in (0, 57, 199):
            assert traj["V"][row] == pytest.approx(_truth(model, traj, row), abs=1e-9)
        assert np.all(np.isfinite(traj["fromto"]))  # every nearest barrier is a geom pair
        gap = np.linalg.norm(traj["fromto"][:, 3:] - traj["fromto"][:, :3], axis=1)
        outside = traj["V"] > 1e-6
        np.testing.assert_allclose(gap[outside], traj["V"][outside], atol=1e-6)
        np.testing.assert_allclose(
            traj["mocap_pos"][:, 0], run.env.obstacle_center[None].repeat(200, 0)
        )
        assert np.all(traj["h"] <= traj["V"] + 0.2 * 10.0)  # h̃ = V + τ_d V̇ is finite
    unfiltered = arm7_runs[False].trajectory
    assert np.any(unfiltered["V"] < 0.0) and np.all(np.isfinite(unfiltered["h"]))


def test_actions_are_held_over_each_control_period(arm7_runs: dict[bool, EnvRun]) -> None:
    traj = arm7_runs[True].trajectory
    u = traj["u"].reshape(20, 10, 7)  # 20 control steps of 10 physics steps
    assert np.all(u == u[:, :1])
    assert np.all(traj["active"].reshape(20, 10) == traj["active"][::10, None])


def test_random_policy_is_uniform_held_and_seeded() -> None:
    def run(seed: int) -> np.ndarray:
        config = EnvConfig(
            "mjcbf/Arm7-v0",
            ("obstacle",),
            robot="link1",
            filtered=False,
            duration=0.4,
            policy="random",
            seed=seed,
        )
        return run_env(config, progress=False).trajectory["u_nominal"]

    u, again, other = run(1), run(1), run(2)
    np.testing.assert_array_equal(u, again)
    assert not np.array_equal(u, other)
    changes = np.flatnonzero(np.any(np.diff(u, axis=0) != 0.0, axis=1)) + 1  # rows of a new u
    per_hold = round(HOLD / 0.002)
    assert changes.tolist() == [per_hold, 2 * per_hold, 3 * per_hold]
    high = np.array([2.9, 1.8, 2.9, -0.1, 2.9, 1.9, 2.9])
    low = np.array([-2.9, -1.8, -2.9, -3.0, -2.9, -1.9, -2.9])
    assert np.all(u >= low) and np.all(u <= high)


def test_the_jacobian_adversary_drives_an_env_without_reaching_pose_in() -> None:
    """Reacher-v5 has no reaching_pose: the Jᵀ n torques push its arm into the target geom."""
    runs = {
        filtered: run_env(
            EnvConfig("Reacher-v5", ("target",), robot="body0", filtered=filtered, duration=1.0),
            progress=False,
        )
        for filtered in (False, True)
    }
    assert runs[False].summary["violation_steps"] > 0
    assert runs[True].summary["violation_steps"] == 0
    assert runs[True].summary["filter_active_steps"] > 0


# --- video and figures of an env run -----------------------------------------------------------
def test_the_witness_segment_is_drawn_yellow_then_red(arm7_runs: dict[bool, EnvRun]) -> None:
    problem = gl.rendering_problem()
    if problem is not None:
        pytest.skip(f"no headless OpenGL backend can make a context: {problem}")
    run = arm7_runs[False]
    traj = run.trajectory

    def frames(**changes: np.ndarray) -> np.ndarray:
        replay = dataclasses.replace(run, trajectory={**traj, **changes})
        return video.render_frames(replay, fps=10, width=320, height=240, progress=False)

    drawn = frames()
    plain = frames(fromto=np.full_like(traj["fromto"], np.nan))
    safe = frames(V=np.abs(traj["V"]))  # the same segments, all drawn as if V >= 0
    rows = video.frame_rows(run, 10)
    assert traj["V"][rows[0]] > 0.0 and traj["V"][rows[-1]] < 0.0
    first = np.any(drawn[0] != plain[0], axis=2)  # the segment and its end balls
    assert first.sum() > 10
    r, g, b = drawn[0][first].astype(int).T
    assert np.mean((r > 150) & (g > 110) & (b < 90)) > 0.5  # yellow
    last = np.any(drawn[-1] != plain[-1], axis=2)
    assert last.sum() > 10
    red, yellow = drawn[-1][last].astype(int), safe[-1][last].astype(int)
    assert red[:, 1].mean() < yellow[:, 1].mean() - 30  # red where V < 0 (inside the red box)
    assert red[:, 0].mean() > 100


def test_env_figures_draw_the_recorded_actions(
    arm7_runs: dict[bool, EnvRun], tmp_path: Path
) -> None:
    runs = [arm7_runs[False], arm7_runs[True]]
    paths = figures.write_figures(runs, tmp_path, width_px=800, height_px=500)
    assert set(paths) == set(figures.ENV_FIGURE_NAMES) == {"ctrl", "h", "V"}
    figure = figures.ctrl_figure(runs)
    panels = [ax for ax in figure.axes if ax.get_visible()]
    assert len(panels) == 7
    for a, ax in enumerate(panels):
        lines = {line.get_label(): np.asarray(line.get_ydata()) for line in ax.get_lines()}
        np.testing.assert_array_equal(lines["filtered: applied u"], runs[1].trajectory["u"][:, a])
        np.testing.assert_array_equal(
            lines["filtered: nominal û"], runs[1].trajectory["u_nominal"][:, a]
        )
        np.testing.assert_array_equal(lines["unfiltered: u = û"], runs[0].trajectory["u"][:, a])
    h = figures.h_figure(runs)
    h_lines = {line.get_label(): line for line in h.axes[0].get_lines()}
    np.testing.assert_array_equal(h_lines["filtered"].get_ydata(), runs[1].trajectory["h"])
    assert h.axes[0].get_title().endswith("mjcbf/Arm7-v0, unfiltered vs filtered")


def test_paper_figures_refuse_env_runs(arm7_runs: dict[bool, EnvRun]) -> None:
    from mjcbf.errors import InvalidParameterError

    with pytest.raises(InvalidParameterError) as err:
        figures.film_strip_figure([arm7_runs[True]])
    assert str(err.value) == (
        "the film_strip figure draws the paper's 2-link arm; env runs have the figures ctrl, h, V"
    )


def test_the_default_duration_is_the_envs_episode() -> None:
    config = EnvConfig("Reacher-v5", ("target",), point="fingertip", filtered=False)
    summary = run_env(config, progress=False).summary
    assert summary["control_steps"] == 50 and summary["duration_s"] == pytest.approx(1.0)


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"seed": -1}, "seed must be an integer >= 0, got -1"),
        (
            {"duration": 0.019},
            "duration must be at least one control period of mjcbf/Arm7-v0 (0.02 s) and at most "
            "3600 s, got 0.019",
        ),
        (
            {"duration": 1e9},
            "duration must be at least one control period of mjcbf/Arm7-v0 (0.02 s) and at most "
            "3600 s, got 1000000000.0",
        ),
    ],
)
def test_a_seed_or_duration_out_of_range_is_refused_before_the_run(
    changes: dict[str, Any], message: str
) -> None:
    config = dataclasses.replace(
        EnvConfig("mjcbf/Arm7-v0", ("obstacle",), robot="link1"), **changes
    )
    with pytest.raises(InvalidParameterError) as err:
        run_env(config, progress=False)
    assert str(err.value) == message
