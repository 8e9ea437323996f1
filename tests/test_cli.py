"""``mjcbf simulate``: the files and keys that design.md promises."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from mjcbf import simulate
from mjcbf.cli import main
from mjcbf.simulate import TRAJECTORY_KEYS

# design.md's contract for `mjcbf simulate`'s summary.json (the paper's runs)
SUMMARY_KEYS = set(simulate.SUMMARY_KEYS) | {"scenario", "final_q"}


@pytest.mark.parametrize("filtered", [False, True])
def test_simulate_writes_summary_and_trajectory(tmp_path: Path, filtered: bool) -> None:
    out = tmp_path / "run"
    argv = ["simulate", "--scenario", "paper", "--duration", "0.5", "--out", str(out)]
    argv += ["--no-video", "--no-plots", "--quiet"] + ([] if filtered else ["--no-filter"])
    assert main(argv) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert SUMMARY_KEYS <= set(summary)
    assert summary["filter"] is filtered and summary["scenario"] == "paper"
    assert summary["steps"] == 500 and summary["duration_s"] == pytest.approx(0.5)
    traj = np.load(out / "trajectory.npz")
    assert set(traj.files) == set(TRAJECTORY_KEYS)
    assert all(traj[k].shape[0] == 500 for k in TRAJECTORY_KEYS)
    assert traj["q"].dtype == np.float64 and traj["active"].dtype == bool
    np.testing.assert_allclose(traj["t"][[0, -1]], [0.001, 0.5])
    assert summary["min_V"] == pytest.approx(float(traj["V"].min()))


def test_bad_scenario_is_refused_with_the_choices(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as err:
        main(["simulate", "--scenario", "moon"])
    assert err.value.code == 2
    assert (
        "invalid choice: 'moon' (choose from 'paper', 'paper-vertical')" in capsys.readouterr().err
    )


def test_demo_writes_both_scenarios_side_by_side(tmp_path: Path) -> None:
    assert main(["demo", "--out", str(tmp_path), "--duration", "0.4", "--quiet"]) == 0
    for scenario in ("paper", "paper-vertical"):
        folder = tmp_path / scenario
        assert (folder / "video.mp4").stat().st_size > 0
        for name in ("film_strip", "q", "torque", "h", "V"):
            assert (folder / "figures" / f"{name}.png").is_file()
        for run in ("unfiltered", "filtered"):
            summary = json.loads((folder / run / "summary.json").read_text())
            assert summary["filter"] is (run == "filtered") and summary["steps"] == 400


def test_a_non_empty_out_is_refused_before_anything_runs(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "run"
    argv = ["simulate", "--scenario", "paper", "--duration", "0.05", "--out", str(out)]
    argv += ["--no-video", "--no-plots", "--quiet"]
    assert main(argv) == 0
    before = {p.name: p.stat().st_mtime_ns for p in out.iterdir()}
    capsys.readouterr()
    assert main(argv) == 2  # nothing overwritten
    err = capsys.readouterr().err.strip()
    assert err == (
        f"mjcbf: error: --out {str(out)!r} is not empty; give --force to write into it (files of "
        "the same names are replaced) or choose another folder"
    )
    assert {p.name: p.stat().st_mtime_ns for p in out.iterdir()} == before
    assert main([*argv, "--force"]) == 0
    (tmp_path / "file").write_text("x")
    assert main([*argv[:5], "--out", str(tmp_path / "file"), "--no-video", "--quiet"]) == 2
    assert (tmp_path / "file").read_text() == "x"


# --- hostile input: one line, exit status 2, nothing written ------------------------------------
RUN = ["simulate", "--scenario", "paper", "--duration", "0.05", "--no-plots", "--quiet"]
ARM7 = ["simulate", "--env", "mjcbf/Arm7-v0", "--robot", "link1", "--obstacle", "obstacle"]


def _error(capsys: pytest.CaptureFixture[str]) -> str:
    """The one line on stderr (and nothing else there)."""
    err = capsys.readouterr().err
    assert err.endswith("\n") and err.count("\n") == 1, err
    assert "Traceback" not in err
    return err.strip()


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (
            [*RUN, "--width", "7"],
            "mjcbf: error: --width must be in [16, 4096] [px], got 7",
        ),
        (
            [*RUN, "--height", "479"],
            "mjcbf: error: --height must be even (H.264 video in yuv420p needs even frame sizes), "
            "got 479; use 478 or 480",
        ),
        ([*RUN, "--fps", "0"], "mjcbf: error: --fps must be a finite number > 0 [1/s], got 0"),
        (
            [*RUN, "--duration", "0.0004", "--no-video"],
            "mjcbf: error: duration must be at least one control period of paper (0.001 s) and "
            "at most 3600 s, got 0.0004",
        ),
        (
            [*ARM7, "--duration", "0.0004", "--no-video", "--no-plots"],
            "mjcbf: error: duration must be at least one control period of mjcbf/Arm7-v0 "
            "(0.02 s) and at most 3600 s, got 0.0004",
        ),
    ],
)
def test_bad_options_are_refused_before_anything_runs(
    argv: list[str], message: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "run"
    assert main([*argv, "--out", str(out)]) == 2
    assert _error(capsys) == message
    assert not out.exists()  # not even made


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (
            [*ARM7, "--seed", "-1"],
            "argument --seed: must be an integer >= 0, got '-1' (see mjcbf simulate --help)",
        ),
        (
            [*RUN, "--duration", "inf"],
            "argument --duration: must be a finite number > 0, got 'inf' (see mjcbf simulate "
            "--help)",
        ),
        (
            ["bench", "speed", "--calls", "0"],
            "argument --calls: must be an integer >= 1, got '0' (see mjcbf bench speed --help)",
        ),
        (
            ["bench", "violations", "--seed", "-3"],
            "argument --seed: must be an integer >= 0, got '-3' (see mjcbf bench violations "
            "--help)",
        ),
    ],
)
def test_usage_errors_are_one_line_too(
    argv: list[str], message: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "run"
    with pytest.raises(SystemExit) as exit_:
        main([*argv, "--out", str(out)])
    assert exit_.value.code == 2
    assert _error(capsys) == f"mjcbf: error: {message}"
    assert not out.exists()


def test_an_out_under_a_file_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "file").write_text("x")
    assert main([*RUN, "--no-video", "--out", str(tmp_path / "file" / "run")]) == 2
    assert _error(capsys) == (
        f"mjcbf: error: --out {str(tmp_path / 'file' / 'run')!r} cannot be made: "
        f"{str(tmp_path / 'file')!r} is a file, not a folder"
    )


BENCHES = [
    ["bench", "speed", "--quick", "--no-peers", "--no-plot"],
    ["bench", "violations", "--quick", "--quiet", "--no-plots", "--workers", "1"],
    ["bench", "violations", "--suite", "certified", "--quick", "--quiet", "--no-plots"],
    ["bench", "violations", "--suite", "wholebody", "--quick", "--quiet", "--no-plots"],
    ["bench", "rl", "--timesteps", "64", "--n-steps", "64", "--seeds", "1", "--quiet"],
    ["bench", "soak", "--steps", "10", "--quiet"],
]


@pytest.mark.parametrize(
    "argv", BENCHES, ids=["speed", "violations", "certified", "wholebody", "rl", "soak"]
)
def test_every_bench_refuses_a_non_empty_out(
    argv: list[str], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "results"
    out.mkdir()
    (out / "results.json").write_text("{}")
    before = (out / "results.json").stat().st_mtime_ns
    assert main([*argv, "--out", str(out)]) == 2
    assert _error(capsys) == (
        f"mjcbf: error: --out {str(out)!r} is not empty; give --force to write into it (files "
        "of the same names are replaced) or choose another folder"
    )
    assert [p.name for p in out.iterdir()] == ["results.json"]
    assert (out / "results.json").stat().st_mtime_ns == before
    (tmp_path / "file").write_text("x")
    assert main([*argv, "--out", str(tmp_path / "file")]) == 2
    assert (
        _error(capsys) == f"mjcbf: error: --out {str(tmp_path / 'file')!r} is a file, not a folder"
    )


def test_demo_refuses_its_non_empty_folders_but_leaves_the_rest_of_out_alone(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "bench").mkdir()  # other outputs in --out are no reason to refuse
    (tmp_path / "paper-vertical").mkdir()
    (tmp_path / "paper-vertical" / "keep.txt").write_text("x")
    assert main(["demo", "--out", str(tmp_path), "--duration", "0.4", "--quiet"]) == 2
    assert _error(capsys) == (
        f"mjcbf: error: --out {str(tmp_path)!r} holds {str(tmp_path / 'paper-vertical')!r}, "
        "which is not empty; give --force to write into it (files of the same names are "
        "replaced) or choose another folder"
    )
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bench", "paper-vertical"]
