"""The hostile-input fuzz tests (``tests/fuzz_cases.py``, issue 12), in a fresh interpreter.

Hypothesis's draws depend on what ran before them in the same process (measured: other tests
first changed which examples ``fuzz_cases.py`` drew, even with a fixed seed), so the fuzz runs in
a pytest process of its own, where the same examples are drawn on every run."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

CASES = Path(__file__).with_name("fuzz_cases.py")


def test_the_public_api_survives_hostile_input() -> None:
    out = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", str(CASES)],
        cwd=CASES.parent.parent,
        capture_output=True,
        text=True,
        timeout=900,
        check=False,
    )
    assert out.returncode == 0, out.stdout[-8000:] + out.stderr[-2000:]
