"""``mjcbf bench violations --suite wholebody`` (mjcbf.bench.wholebody): the quick suite's files
and keys, no violation or infeasible step under the filter, the refusal of a non-empty --out."""

from __future__ import annotations

import gzip
import json
from pathlib import Path

import mujoco
import numpy as np
import pytest

from mjcbf.bench import wholebody
from mjcbf.cli import main
from mjcbf.policies import towards_obstacle
from mjcbf.safety.geometry import Subtree, resolve_robot

ROW_KEYS = {
    "filter",
    "episodes",
    "violating_episodes",
    "violation_steps",
    "physics_steps",
    "min_V_m",
    "self_collision_violation_steps",
    "joint_limit_violation_steps",
    "infeasible_steps",
    "active_rate",
    "mean_correction",
    "filter_us_median",
    "filter_us_p99",
    "env_step_us_median",
    "filter_over_env_step",
    "start_acceptance",
    "adversarial_violation_share",
}


def test_quick_suite_writes_the_documented_files_and_the_filter_never_violates(
    tmp_path: Path,
) -> None:
    out = tmp_path / "wb"
    argv = ["bench", "violations", "--suite", "wholebody", "--quick", "--quiet", "--workers", "2"]
    rc = main([*argv, "--self-collision", "--joint-limits", "--out", str(out)])
    assert rc == 0  # --quick: the unfiltered row violated
    assert {p.name for p in out.iterdir()} == {
        "results.json",
        "results.md",
        "episodes.json.gz",
        "min_V_wholebody.png",
    }
    results = json.loads((out / "results.json").read_text())
    assert results["schema"] == wholebody.SCHEMA
    for key in ("settings", "machine", "code", "wall_time_s", "timing", "rows", "files"):
        assert key in results
    settings = results["settings"]
    assert settings["command"].startswith("mjcbf bench violations --suite wholebody")
    assert settings["env_id"] == "mjcbf/Arm7-v0" and settings["obstacles"] == ["obstacle"]
    assert settings["episodes"] == 4 and settings["duration_s"] == 0.4
    assert results["code"]["git_commit"] is None or len(results["code"]["git_commit"]) == 40
    assert 0.0 < results["start_acceptance"] <= 1.0
    assert results["timing"]["env_step_calls"] >= wholebody.ENV_STEP_CALLS_TOTAL
    rows = {row["filter"]: row for row in results["rows"]}
    assert set(rows) == set(wholebody.FILTERS)
    for row in rows.values():
        assert ROW_KEYS <= set(row)
        assert row["episodes"] == 4
    none, safe = rows["none"], rows["sampled+limits"]
    assert none["violating_episodes"] > 0 and none["adversarial_violation_share"] >= 1 / 3
    assert safe["violation_steps"] == 0 and safe["violating_episodes"] == 0
    assert safe["infeasible_steps"] == 0
    assert safe["self_collision_violation_steps"] == 0
    assert safe["joint_limit_violation_steps"] == 0
    assert safe["min_V_m"] >= 0.0
    assert safe["filter_us_median"] > 0 and safe["filter_over_env_step"] > 0
    episodes = json.loads(gzip.decompress((out / "episodes.json.gz").read_bytes()))
    assert [e["episode"] for e in episodes] == [0, 1, 2, 3]
    assert [e["policy"] for e in episodes] == ["random", "adversarial"] * 2
    for e in episodes:
        assert set(e["runs"]) == set(wholebody.FILTERS)
        assert e["runs"]["none"]["physics_steps"] == e["runs"]["sampled+limits"]["physics_steps"]
    md = (out / "results.md").read_text()
    assert settings["command"] in md and "violating" in md and "| no filter |" in md


def test_a_non_empty_out_is_refused_unless_forced(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "taken"
    out.mkdir()
    (out / "keep.txt").write_text("x")
    argv = ["bench", "violations", "--suite", "wholebody", "--quick", "--quiet", "--no-plots"]
    assert main([*argv, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("mjcbf: error:") and "--force" in err and "\n" not in err
    assert {p.name for p in out.iterdir()} == {"keep.txt"}


def test_the_start_is_restored_exactly_for_each_filter() -> None:
    """The episode's two runs start from the same state: mocap pose included."""
    setup = wholebody.Setup(
        "mjcbf/Arm7-v0", "link1", ("obstacle",), False, False, 0.2, 10.0, 0, 0.1, 1
    )
    env = wholebody.make_env(setup.env_id)
    env.reset(seed=wholebody.reset_seed(0, 1, 0))
    model, data = env.model, env.data
    state = np.empty(mujoco.mj_stateSize(model, wholebody.STATE))
    mujoco.mj_getState(model, data, state, wholebody.STATE)
    mocap = data.mocap_pos.copy()
    env.reset(seed=12345)  # moves the box
    assert not np.array_equal(data.mocap_pos, mocap)
    mujoco.mj_setState(model, data, state, wholebody.STATE)
    np.testing.assert_array_equal(data.mocap_pos, mocap)


def test_the_fallback_adversary_drives_the_arm_into_the_box() -> None:
    """Envs without ``reaching_pose`` get ``mjcbf.policies.towards_obstacle``: ctrl within the
    action space, and on Arm7 (seed 2) it takes the unfiltered arm inside the box within 1 s."""
    setup = wholebody.Setup(
        "mjcbf/Arm7-v0", "link1", ("obstacle",), False, False, 0.2, 10.0, 0, 1.0, 1
    )
    env = wholebody.make_env(setup.env_id)
    env.reset(seed=2)
    model, data = env.model, env.data
    lo, hi = np.asarray(env.action_space.low), np.asarray(env.action_space.high)
    robot = resolve_robot(model, Subtree(setup.robot))
    policy = towards_obstacle(env, model.geom("obstacle").id, robot, None)
    truth = wholebody.GroundTruth(model, setup)
    v_min = truth.measure(data)[0]
    assert v_min > 0.0
    for k in range(50):
        mujoco.mj_forward(model, data)
        u = policy(k, data)
        assert u.shape == (model.nu,) and np.all(u >= lo) and np.all(u <= hi)
        data.ctrl[:] = u
        for _ in range(env.frame_skip):
            mujoco.mj_step(model, data)
            v_min = min(v_min, truth.measure(data)[0])
    assert v_min < 0.0


def test_an_env_of_ones_own_selects_the_suite_on_gymnasiums_reacher(tmp_path: Path) -> None:
    """``--env/--robot/--obstacle`` alone run the certified-start suite on that env: here
    Gymnasium's Reacher-v5 as it ships, its target geom (moved by its own slide joints) the
    obstacle; every physics step is checked and the filter's row has no violating step."""
    out = tmp_path / "reacher"
    argv = ["bench", "violations", "--env", "Reacher-v5", "--robot", "body0"]
    rc = main(
        [*argv, "--obstacle", "target", "--quick", "--quiet", "--no-plots", "--out", str(out)]
    )
    assert rc == 0
    results = json.loads((out / "results.json").read_text())
    assert results["schema"] == wholebody.SCHEMA
    settings = results["settings"]
    assert settings["env_id"] == "Reacher-v5" and settings["obstacles"] == ["target"]
    rows = {r["filter"]: r for r in results["rows"]}
    shielded = rows["sampled+limits"]
    assert shielded["physics_steps"] > 0 and shielded["violation_steps"] == 0
    assert shielded["infeasible_steps"] == 0


def test_own_env_options_with_another_suite_are_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "never"
    argv = ["bench", "violations", "--suite", "certified", "--env", "Reacher-v5", "--quick"]
    assert main([*argv, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert (
        "--env: options of --suite wholebody (an env of your own), not of --suite certified" in err
    )
    assert not out.exists()


def test_an_unknown_env_id_is_one_line_naming_env(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "never"
    assert main(["bench", "violations", "--env", "Nope-v0", "--quick", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "--env 'Nope-v0'" in err and "Traceback" not in err
    assert not out.exists()
