"""The docs site's pages: every Python example runs, and the generated parts are complete.

Every fenced block of ``docs/*.md`` whose info string is ``python`` runs, the blocks of one page
in order in one namespace of their own (a block may use what an earlier block of its page
defined), in an empty working folder. Shell blocks (```` ```bash ````, ```` ```sh ````,
```` ```console ````, ```` ```text ```` or no info string) are not run. A block whose line before
the fence (the nearest line that is not blank) is ``<!-- skip-exec -->`` is not run either: the
marker is for an example that would take minutes, and no page uses it today.

``make docs`` (``mkdocs build --strict``) builds the site; this file needs no mkdocs.
"""

from __future__ import annotations

import argparse
import importlib.util
import re
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
SKIP_MARKER = "<!-- skip-exec -->"
OPENING = re.compile(r"^(?P<indent>[ \t]*)(?P<fence>`{3,}|~{3,})\s*(?P<info>[^`]*)$")


@dataclass(frozen=True)
class Block:
    """One fenced code block of a page: ``line`` is the fence's line number (from 1)."""

    page: str
    line: int
    lang: str
    code: str
    skip: bool


def blocks(text: str, page: str) -> list[Block]:
    """Every fenced block of the Markdown ``text``, in order."""
    lines = text.splitlines()
    out: list[Block] = []
    i = 0
    while i < len(lines):
        m = OPENING.match(lines[i])
        if not m:
            i += 1
            continue
        indent, fence = len(m["indent"]), m["fence"]
        info = m["info"].strip().strip("{}").lstrip(".")
        lang = info.split()[0].lower() if info else ""
        before = next((s.strip() for s in reversed(lines[:i]) if s.strip()), "")
        closing = re.compile(rf"^[ \t]*{re.escape(fence[0])}{{{len(fence)},}}\s*$")
        j = i + 1
        while j < len(lines) and not closing.match(lines[j]):
            j += 1
        code = "\n".join(s[indent:] if s[:indent].isspace() else s for s in lines[i + 1 : j])
        out.append(Block(page, i + 1, lang, code + "\n", before == SKIP_MARKER))
        i = j + 1
    return out


def python_blocks(text: str, page: str) -> list[Block]:
    return [b for b in blocks(text, page) if b.lang == "python"]


def run_page(page_blocks: list[Block]) -> dict[str, object]:
    """Run the blocks of one page in order in one fresh namespace; the first that raises fails
    with its page and line."""
    namespace: dict[str, object] = {"__name__": "__docs__"}
    for block in page_blocks:
        if block.skip:
            continue
        code = compile(block.code, f"{block.page}:{block.line}", "exec")
        try:
            exec(code, namespace)
        except Exception as err:
            raise AssertionError(
                f"{block.page}: the python block at line {block.line} raised "
                f"{type(err).__name__}: {err}"
            ) from err
    return namespace


PAGES = sorted(DOCS.glob("*.md"))
WITH_PYTHON = [p for p in PAGES if python_blocks(p.read_text(encoding="utf-8"), p.name)]


def test_the_docs_have_python_examples() -> None:
    assert {"getting_started.md", "wholebody.md", "safe_rl.md"} <= {p.name for p in WITH_PYTHON}


@pytest.mark.parametrize("page", WITH_PYTHON, ids=[p.name for p in WITH_PYTHON])
def test_every_python_block_of_the_page_runs(
    page: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)  # an example that writes files writes them here
    run_page(python_blocks(page.read_text(encoding="utf-8"), page.name))


SAMPLE = """\
# A page

```python
x = 1
```

```bash
exit 1
```

```
not python
```

<!-- skip-exec -->

```python
raise RuntimeError("skipped: never run")
```

   ```python
   y = x + 1
   ```

~~~python
assert y == 3, "y is 2"
~~~
"""


def test_the_runner_runs_python_blocks_in_order_and_reports_the_failing_one() -> None:
    found = blocks(SAMPLE, "sample.md")
    assert [(b.lang, b.line, b.skip) for b in found] == [
        ("python", 3, False),
        ("bash", 7, False),
        ("", 11, False),
        ("python", 17, True),
        ("python", 21, False),
        ("python", 25, False),
    ]
    page = python_blocks(SAMPLE, "sample.md")
    assert run_page(page[:3])["y"] == 2  # the indented block sees the first block's x
    with pytest.raises(AssertionError, match=r"sample\.md: the python block at line 25 raised"):
        run_page(page)


def test_each_page_runs_in_a_fresh_namespace() -> None:
    first = run_page(python_blocks("```python\nz = 1\n```\n", "a.md"))
    assert first["z"] == 1
    with pytest.raises(AssertionError, match="NameError"):
        run_page(python_blocks("```python\nprint(z)\n```\n", "b.md"))


# ------------------------------------------------------------------ the generated parts (hooks)


def load_hooks() -> ModuleType:
    spec = importlib.util.spec_from_file_location("docs_hooks", DOCS / "hooks.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def every_command(parser: argparse.ArgumentParser, path: tuple[str, ...] = ()) -> list[tuple]:
    """(path, parser) of ``parser`` and of every sub-command below it, walked independently of
    the hook."""
    out: list[tuple] = [(path, parser)]
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                out += every_command(sub, (*path, name))
    return out


def test_the_cli_reference_lists_every_command_and_option() -> None:
    from mjcbf.cli import build_parser

    reference = load_hooks().cli_reference()
    commands = every_command(build_parser())
    assert len(commands) >= 9  # mjcbf, simulate, compare, bench (+4), demo
    for path, parser in commands:
        name = " ".join(("mjcbf", *path))
        assert re.search(rf"^#+ `{re.escape(name)}`$", reference, re.M), name
        section = reference.split(f"`{name}`\n", 1)[1]
        for action in parser._actions:
            if action.help is argparse.SUPPRESS or not action.option_strings:
                continue
            if isinstance(action, argparse._HelpAction):
                continue
            for option in action.option_strings:
                assert f"`{option}" in section, (name, option)


def test_the_results_placeholders_are_filled_from_the_committed_files() -> None:
    import json

    from mjcbf.bench.certified import readme_table

    hooks = load_hooks()
    results = ROOT / "benchmarks" / "results"
    rows = []
    for folder in ("certified-1ms", "certified"):
        rows += json.loads((results / folder / "results.json").read_text(encoding="utf-8"))["rows"]
    page = (DOCS / "benchmarks.md").read_text(encoding="utf-8")
    filled = hooks.expand_results(page, "benchmarks.md", DOCS)
    assert "<!-- results:" not in filled
    assert readme_table(rows) in filled
    first_table = hooks._tables((results / "wholebody" / "results.md").read_text("utf-8"))[0]
    assert first_table in hooks.expand_results("<!-- results: wholebody table=1 -->", "x.md", DOCS)
    assert "rl-variants/lag-lr0.2" in hooks.bench_outputs()  # the folders make bench writes
    hooks.bench_outputs = lambda: {"no-such-run"}  # type: ignore[attr-defined]  # not yet run
    missing = hooks.expand_results(
        '<!-- results: no-such-run run="mjcbf bench rl --out x" -->', "x.md", DOCS
    )
    assert missing.startswith("*Not yet run*") and "`mjcbf bench rl --out x`" in missing


def test_a_misspelt_results_placeholder_fails_the_build() -> None:
    with pytest.raises(ValueError, match="make bench"):
        load_hooks().expand_results("<!-- results: wholebdy -->", "x.md", DOCS)
