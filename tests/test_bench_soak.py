"""``mjcbf bench soak`` (mjcbf.bench.soak): a few hundred steps write the documented files and
keys; the tally counts a violation, a NaN cost and an infeasible step; --out is guarded."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest

from mjcbf.bench import BENCHMARKS, soak
from mjcbf.cli import main

TOTAL_KEYS = {
    "wrapped_steps",
    "physics_steps",
    "episodes",
    "violating_steps",
    "violating_physics_steps",
    "violations",
    "infeasible_steps",
    "shield_steps",
    "render_rounds",
    "min_V_m",
    "step_us_median",
    "step_us_p99",
}
RSS_KEYS = {"start_kb", "after_warmup_kb", "end_kb", "growth_pct", "warmup_step", "limit_pct"}


def _rendering() -> bool:
    from mjcbf.errors import RenderingUnavailableError
    from mjcbf.viz.gl import require_rendering

    try:
        require_rendering()
    except RenderingUnavailableError:
        return False
    return True


def test_soak_is_registered() -> None:
    assert "soak" in BENCHMARKS


def test_a_short_soak_writes_the_summary_and_never_violates(tmp_path: Path) -> None:
    out = tmp_path / "soak"
    render_every = "2" if _rendering() else "0"
    argv = ["bench", "soak", "--steps", "400", "--episode-steps", "40", "--quiet"]
    rc = main([*argv, "--render-every", render_every, "--rss-every", "20", "--out", str(out)])
    assert {p.name for p in out.iterdir()} == set(soak.FILES.values())
    summary = json.loads((out / "summary.json").read_text())
    assert summary["schema"] == soak.SCHEMA
    assert rc == (0 if summary["passed"]["all"] else 1)
    settings = summary["settings"]
    assert settings["command"].startswith("mjcbf bench soak --steps 400")
    assert settings["steps_by_env"] == {"mjcbf/TwoLinkArm-v0": 320, "mjcbf/Arm7-v0": 80}
    total = summary["total"]
    assert TOTAL_KEYS <= set(total)
    assert total["wrapped_steps"] == 400
    assert total["violations"] == total["violating_steps"] == 0
    assert total["violating_physics_steps"] == total["infeasible_steps"] == 0
    assert summary["passed"]["violations"]
    envs = {e["env_id"]: e for e in summary["envs"]}
    arm, arm7 = envs["mjcbf/TwoLinkArm-v0"], envs["mjcbf/Arm7-v0"]
    assert arm["wrapped_steps"] == arm["physics_steps"] == 320  # frame_skip 1
    assert arm7["physics_steps"] == 10 * arm7["wrapped_steps"] == 800
    assert arm["episodes"] == 8 and arm7["episodes"] == 2  # 40 steps each
    for env in (arm, arm7):
        assert env["episodes_by_policy"]["random"] >= 1
        assert env["episodes_by_policy"]["adversarial"] >= 1
        assert env["steps_with_env_count"] == env["wrapped_steps"]  # both envs count V < 0
        assert env["filter"]["shield"] and env["min_V_m"] > 0.0
        assert 0.0 < env["step_us_median"] <= env["step_us_p99"]
        if render_every != "0":
            assert sum(env["render_rounds"].values()) >= 1
            assert env["frames_rendered"] == soak.RENDER_FRAMES * sum(env["render_rounds"].values())
    rss = summary["rss"]
    assert RSS_KEYS <= set(rss)
    assert rss["warmup_step"] == settings["warmup_steps"] == 40
    growth = 100 * (rss["end_kb"] - rss["after_warmup_kb"]) / rss["after_warmup_kb"]
    assert rss["growth_pct"] == pytest.approx(growth)
    assert summary["passed"]["rss"] == (rss["growth_pct"] <= 5.0)
    with (out / "rss.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == rss["samples"] and int(rows[-1]["wrapped_steps"]) == 400
    assert int(rows[0]["wrapped_steps"]) == 0 and all(int(r["rss_kb"]) > 0 for r in rows)
    assert "| **both** | 400 |" in (out / "results.md").read_text()


def _info(cost: float, feasible: bool = True, violation_steps: int = 0, V: float = 0.1) -> dict:
    return {
        "cost": cost,
        "V": V,
        "violation_steps": violation_steps,
        "cbf": {"feasible": feasible, "active": not feasible},
        "shield": {"weight": 0.0 if feasible else 1.0, "certified": feasible},
    }


def test_the_tally_counts_violations_nan_and_infeasible_steps() -> None:
    stream = [
        _info(0.0),
        _info(1.0, violation_steps=3, V=-0.01),
        _info(math.nan, V=math.nan),  # a NaN cost never passes as safe
        _info(0.0, feasible=False),
        {"cost": 0.0, "cbf": {"feasible": True, "active": False}},  # an env without the counts
    ]
    tally = soak.SafetyTally()
    for info in stream:
        tally.add(info)
    assert tally.steps == 5
    assert tally.violating_steps == 2
    assert tally.violating_physics_steps == 3 and tally.steps_with_env_count == 4
    assert tally.violations == 5
    assert tally.infeasible_steps == 1 and tally.active_steps == 1 and tally.shield_steps == 1
    assert tally.min_V_m == -0.01 and tally.nan_V_steps == 1
    summary = {"total": {"violations": tally.violations}, "rss": {"ok": True}}
    assert soak.verdict(summary) == {"violations": False, "rss": True, "all": False}
    clean = soak.SafetyTally()
    clean.add(_info(0.0))
    assert soak.verdict({"total": {"violations": clean.violations}, "rss": {"ok": True}})["all"]


def test_rss_summary_growth_warmup_and_slope() -> None:
    steps = np.arange(0, 1001, 100, dtype=np.float64)
    rss = np.full_like(steps, 1000.0)
    rss[0], rss[-1] = 500.0, 1060.0  # grew during warm-up (not counted), then 6 % at the end
    samples = np.column_stack([steps, rss, rss, steps / 100])
    summary = soak.rss_summary(samples, warmup_step=100)
    assert summary["after_warmup_kb"] == 1000.0 and summary["end_kb"] == 1060.0
    assert summary["growth_pct"] == pytest.approx(6.0) and not summary["ok"]
    assert summary["slope_kb_per_100k_steps"] > 0.0


def test_a_non_empty_out_and_bad_options_are_refused_before_anything_runs(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "keep.txt").write_text("x")
    assert main(["bench", "soak", "--steps", "10", "--out", str(tmp_path), "--quiet"]) == 2
    assert "is not empty; give --force" in capsys.readouterr().err
    assert [p.name for p in tmp_path.iterdir()] == ["keep.txt"]
    out = tmp_path / "new"
    for bad in (["--arm7-fraction", "1.5"], ["--steps", "5"]):
        assert main(["bench", "soak", *bad, "--out", str(out), "--quiet"]) == 2
        assert "mjcbf: error: --" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["bench", "soak", "--episode-steps", "0", "--out", str(out)])
    assert not out.exists()
