"""The README's Python example runs as written, and its links lead somewhere.

The README keeps what a first visit needs; the rest lives on the docs site (``docs/*.md``),
whose examples ``tests/test_docs.py`` runs.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
TEXT = README.read_text(encoding="utf-8")
BLOCKS = re.findall(r"```python\n(.*?)```", TEXT, flags=re.S)
LINK = re.compile(r"!?\[[^\]\n]*\]\((?P<target>[^)\s]+)\)")


def test_readme_has_a_python_example_that_filters_an_action() -> None:
    # tests/wheel_smoke.py runs the first one from the installed wheel (make wheel-check)
    assert BLOCKS and "SafeActionWrapper" in BLOCKS[0]


@pytest.mark.parametrize("block", BLOCKS, ids=[f"example{i}" for i in range(len(BLOCKS))])
def test_readme_example_runs(block: str) -> None:
    exec(compile(block, str(README), "exec"), {"__name__": "readme"})


def test_readme_links_to_files_that_exist() -> None:
    targets = [m["target"] for m in LINK.finditer(TEXT)]
    local = [t.partition("#")[0] for t in targets if not re.match(r"^[a-z][a-z0-9+.-]*:", t)]
    assert {"docs/index.md", "docs/safe_rl.md", "docs/benchmarks.md"} <= set(local)
    for target in local:
        assert (ROOT / target).exists(), target


def test_readme_links_to_headings_that_exist() -> None:
    """``docs/PAGE.md#anchor`` links land on a heading of that page (mkdocs' toc slugs)."""
    for m in LINK.finditer(TEXT):
        path, _, anchor = m["target"].partition("#")
        if not anchor or not path.startswith("docs/"):
            continue
        headings = re.findall(r"^#+ (.+)$", (ROOT / path).read_text(encoding="utf-8"), re.M)
        slugs = {re.sub(r"\s+", "-", re.sub(r"[^\w\s-]", "", h).strip().lower()) for h in headings}
        assert anchor in slugs, m["target"]
