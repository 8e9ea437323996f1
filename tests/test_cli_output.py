"""Output people can read: every command has the same ``--quiet``, progress bars have a total
(tqdm then shows the time left), and no result is printed on a progress bar's line."""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from mjcbf.bench.options import QUIET_HELP
from mjcbf.cli import build_parser

BAR = re.compile(r"\d+%\|")  # tqdm's default bar (and every bar of mjcbf's) shows "NN%|"
ETA = re.compile(r"\| \d+(\.\d+)?/\d+ \[\d\d:\d\d<")  # "| n/total [elapsed<remaining"
RESULTS = ("min V =", "wrote ", "demo outputs are under")


def _commands(
    parser: argparse.ArgumentParser, prefix: tuple[str, ...] = ()
) -> dict[tuple[str, ...], argparse.ArgumentParser]:
    """Every command that runs something (the leaves of the sub-command tree), by its words."""
    subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    if not subs:
        return {prefix: parser}
    found: dict[tuple[str, ...], argparse.ArgumentParser] = {}
    for name, sub in subs[0].choices.items():
        found |= _commands(sub, (*prefix, name))
    return found


COMMANDS = _commands(build_parser())


def test_the_commands_are_found() -> None:
    assert set(COMMANDS) == {
        ("simulate",),
        ("compare",),
        ("demo",),
        ("bench", "violations"),
        ("bench", "speed"),
        ("bench", "rl"),
        ("bench", "soak"),
    }


@pytest.mark.parametrize("words", sorted(COMMANDS), ids=" ".join)
def test_every_command_has_the_same_quiet(words: tuple[str, ...]) -> None:
    parser = COMMANDS[words]
    (quiet,) = [a for a in parser._actions if "--quiet" in a.option_strings]
    assert quiet.help == QUIET_HELP and quiet.default is False and quiet.nargs == 0
    assert "--quiet" in parser.format_help()
    assert parser.parse_args(["--quiet"]).quiet is True


def _run(argv: list[str], cwd: Path) -> tuple[int, str]:
    """``mjcbf ARGV`` in a fresh process, unbuffered as on a terminal: the exit status, and
    stdout and stderr (tqdm's) interleaved in one text, as a terminal shows them."""
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    cmd = [sys.executable, "-m", "mjcbf.cli", *argv]
    done = subprocess.run(
        cmd, cwd=cwd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, timeout=600
    )
    return done.returncode, done.stdout.decode("utf-8", "replace")


def _shown(line: str) -> str:
    """What a terminal shows of one line: each carriage return goes back to its start, and
    what follows overwrites what was there (tqdm redraws its bar so, and clears it so)."""
    shown = ""
    for segment in line.split("\r"):
        shown = segment + shown[len(segment) :]
    return shown


def _check_bars_apart_from_results(text: str) -> None:
    bars = [segment for segment in re.split("[\r\n]", text) if BAR.search(segment)]
    assert bars, f"no progress bar in {text!r}"
    for bar in bars:
        assert ETA.search(bar), f"a bar without a total or the time left: {bar!r}"
    for line in map(_shown, text.split("\n")):
        if BAR.search(line):
            assert not any(r in line for r in RESULTS), f"a result on a bar's line: {line!r}"
    assert any(r in text for r in RESULTS)


def test_simulate_prints_its_results_below_the_bars(tmp_path: Path) -> None:
    argv = ["simulate", "--scenario", "paper", "--duration", "0.05", "--no-plots"]
    argv += ["--fps", "40", "--out", str(tmp_path / "run")]
    rc, text = _run(argv, tmp_path)
    assert rc == 0, text
    _check_bars_apart_from_results(text)
    assert "render" in text  # the video's bar too


def test_demo_prints_its_results_above_its_bar(tmp_path: Path) -> None:
    rc, text = _run(["demo", "--out", str(tmp_path / "out"), "--duration", "0.05"], tmp_path)
    assert rc == 0, text
    _check_bars_apart_from_results(text)
    assert text.count("min V =") == 4  # both scenarios, unfiltered and filtered
    assert text.rstrip().endswith(f"demo outputs are under {tmp_path / 'out'}/")


def test_quiet_prints_nothing(tmp_path: Path) -> None:
    argv = ["simulate", "--scenario", "paper", "--duration", "0.05", "--no-plots"]
    rc, text = _run([*argv, "--out", str(tmp_path / "run"), "--quiet"], tmp_path)
    assert rc == 0 and text == ""
    assert (tmp_path / "run" / "video.mp4").is_file()
