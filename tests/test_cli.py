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
