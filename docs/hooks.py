"""MkDocs hook (``hooks:`` in mkdocs.yml): the parts of the docs generated at build time.

Nothing here is written by hand into a page, so nothing can drift from the repository:

- ``<!-- results: NAME -->`` is replaced by the committed benchmark results of the folder
  ``benchmarks/results/NAME``: its ``results.md`` whole, its headings demoted under the page's
  (``demote=N`` levels, 2 by default), its images served from ``results/NAME/``;
  ``table=K``: only its K-th table (from 1). A folder not committed yet reads "Not yet run" with
  the command that makes it (``run="mjcbf bench ..."``); ``kind=rl`` also says when the committed
  run is of an older ``mjcbf bench rl`` (its ``schema``). ``<!-- results: certified-summary -->``
  is the summary table of the certified suite (once the README's),
  ``mjcbf.bench.certified.readme_table`` over the rows of ``certified-1ms`` and ``certified``.
- ``<!-- cli-reference -->`` is replaced by every command and sub-command of
  ``mjcbf.cli.build_parser()``: usage, description and a table of options per argument group.
- A link of a page (or of an embedded results.md) to a file of the repository outside docs/ is
  rewritten: a ``benchmarks/results/NAME/results.md`` to its section of the benchmarks page, an
  image of the results to its copy, anything else to ``repo_url`` when mkdocs.yml sets one, else
  the link is dropped and its text kept.
"""

from __future__ import annotations

import argparse
import json
import posixpath
import re
import shlex
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
RESULTS_URI = "results"  # where the results' images are served in the site
BENCHMARKS_PAGE = "benchmarks.md"
CERTIFIED_FOLDERS = ("certified-1ms", "certified")  # the summary's order: 1 ms first

PLACEHOLDER = re.compile(r"^<!--\s*results:\s*(?P<name>[\w./-]+)(?P<opts>[^>]*?)\s*-->\s*$", re.M)
CLI_PLACEHOLDER = re.compile(r"^<!--\s*cli-reference\s*-->\s*$", re.M)
LINK = re.compile(r"(?P<bang>!?)\[(?P<text>[^\]\n]*)\]\((?P<target>[^)\s]+)\)")
FENCE = re.compile(r"^\s*(```|~~~)")


# ---------------------------------------------------------------------------------------- links


def _is_relative(target: str) -> bool:
    return not (
        target.startswith(("#", "/", "mailto:")) or re.match(r"^[a-zA-Z][a-zA-Z0-9+.-]*:", target)
    )


def rewrite_links(
    markdown: str, base: Path, page_uri: str, docs_dir: Path, repo_url: str | None
) -> str:
    """Rewrite the relative links of ``markdown`` (its files relative to ``base``) that leave
    ``docs_dir``; ``page_uri`` is the page's path in docs/ (``getting_started.md``)."""
    page_dir = posixpath.dirname(page_uri)

    def relative(uri: str) -> str:
        return posixpath.relpath(uri, page_dir or ".")

    def fix(m: re.Match[str]) -> str:
        target = m["target"]
        if not _is_relative(target):
            return m[0]
        path, _, anchor = target.partition("#")
        resolved = (base / path).resolve()
        try:
            uri = resolved.relative_to(docs_dir.resolve()).as_posix()
        except ValueError:
            pass
        else:  # inside docs/: a doc link relative to the page
            new = relative(uri) + (f"#{anchor}" if anchor else "")
            return f"{m['bang']}[{m['text']}]({new})"
        try:
            rel = resolved.relative_to(ROOT)
        except ValueError:
            return m[0]  # outside the repository: left for mkdocs to judge
        parts = rel.parts
        if parts[:2] == ("benchmarks", "results") and len(parts) == 4:
            if parts[3] == "results.md":
                new = f"{relative(BENCHMARKS_PAGE)}#results-{parts[2]}"
                return f"{m['bang']}[{m['text']}]({new})"
            if parts[3].endswith((".png", ".svg", ".jpg")):
                new = relative(f"{RESULTS_URI}/{parts[2]}/{parts[3]}")
                return f"{m['bang']}[{m['text']}]({new})"
        if repo_url:
            return f"{m['bang']}[{m['text']}]({repo_url.rstrip('/')}/blob/main/{rel.as_posix()})"
        return m["text"] if not m["bang"] else f"*{m['text']}*"

    return _outside_fences(markdown, lambda line: LINK.sub(fix, line))


def _outside_fences(markdown: str, change: Any) -> str:
    """Apply ``change`` to each line of ``markdown`` that is not inside a fenced code block."""
    out, fenced = [], False
    for line in markdown.split("\n"):
        if FENCE.match(line):
            fenced = not fenced
            out.append(line)
        else:
            out.append(line if fenced else change(line))
    return "\n".join(out)


# -------------------------------------------------------------------------------------- results


def _options(text: str) -> dict[str, str]:
    return dict(item.split("=", 1) for item in shlex.split(text) if "=" in item)


def _demote(markdown: str, by: int) -> str:
    return _outside_fences(markdown, lambda line: "#" * by + line if line.startswith("#") else line)


def _tables(markdown: str) -> list[str]:
    """The Markdown tables of ``markdown`` (runs of lines that start with ``|``), in order."""
    tables, current = [], []
    for line in [*markdown.split("\n"), ""]:
        if line.lstrip().startswith("|"):
            current.append(line)
        elif current:
            tables.append("\n".join(current))
            current = []
    return tables


def certified_table() -> str:
    """The summary table of the certified suite, from the committed results.json rows."""
    from mjcbf.bench.certified import readme_table

    rows = []
    for folder in CERTIFIED_FOLDERS:
        path = RESULTS / folder / "results.json"
        rows += json.loads(path.read_text(encoding="utf-8"))["rows"]
    return readme_table(rows)


def bench_outputs() -> set[str]:
    """The result folders ``make bench`` writes (``--out benchmarks/results/NAME`` in the
    Makefile)."""
    makefile = (ROOT / "Makefile").read_text(encoding="utf-8")
    return set(re.findall(r"--out benchmarks/results/(\S+)", makefile))


def _not_yet_run(name: str, run: str | None) -> str:
    how = f" (`{run}`)" if run else ""
    return f"*Not yet run*: `benchmarks/results/{name}/` is not committed yet{how}."


def rl_schema_note(name: str) -> str | None:
    """A note when ``benchmarks/results/NAME/results.json`` is of an older ``mjcbf bench rl``."""
    from mjcbf.bench.rl import SCHEMA

    path = RESULTS / name / "results.json"
    if not path.is_file():
        return None
    results = json.loads(path.read_text(encoding="utf-8"))
    schema = results.get("schema")
    if schema == SCHEMA:
        return None
    env = results.get("settings", {}).get("env_id", "?")
    return (
        f"*Not yet run with the current benchmark* ({SCHEMA}, four methods): the committed "
        f"`benchmarks/results/{name}/` is an earlier run ({schema}, on `{env}`), shown here as "
        "it is."
    )


def results_block(name: str, opts: dict[str, str], page_uri: str, docs_dir: Path) -> str:
    """The Markdown that replaces ``<!-- results: NAME ... -->``."""
    if name == "certified-summary":
        return certified_table()
    folder = RESULTS / name
    md = folder / "results.md"
    if not md.is_file():
        if name not in bench_outputs():  # a misspelt name must not read as "not yet run"
            raise ValueError(
                f"<!-- results: {name} -->: no benchmarks/results/{name}/results.md, and "
                "`make bench` (the Makefile) writes no such folder"
            )
        return _not_yet_run(name, opts.get("run"))
    text = md.read_text(encoding="utf-8")
    text = rewrite_links(text, folder, page_uri, docs_dir, repo_url=None)
    if "table" in opts:
        tables = _tables(text)
        k = int(opts["table"])
        if not 1 <= k <= len(tables):
            raise ValueError(f"{md} has {len(tables)} tables, not a table {k}")
        return tables[k - 1]
    body = _anchored(_demote(text, int(opts.get("demote", "2"))), f"results-{name}")
    note = rl_schema_note(name) if opts.get("kind") == "rl" else None
    return f"{note}\n\n{body}" if note else body


def _anchored(markdown: str, anchor: str) -> str:
    """``markdown`` with the id ``anchor`` on its first heading (links to results.md land
    there)."""
    lines = markdown.split("\n")
    fenced = False
    for i, line in enumerate(lines):
        if FENCE.match(line):
            fenced = not fenced
        elif not fenced and line.startswith("#"):
            lines[i] = f"{line} {{ #{anchor} }}"
            return "\n".join(lines)
    return f'<a id="{anchor}"></a>\n\n{markdown}'


def expand_results(markdown: str, page_uri: str, docs_dir: Path) -> str:
    def fill(m: re.Match[str]) -> str:
        return results_block(m["name"], _options(m["opts"]), page_uri, docs_dir)

    return PLACEHOLDER.sub(fill, markdown)


# ------------------------------------------------------------------------------------------ cli


def _subparsers(parser: argparse.ArgumentParser) -> list[tuple[str, str, argparse.ArgumentParser]]:
    """(name, help, parser) of each sub-command of ``parser``, in the order they were added."""
    out = []
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            helps = {a.dest: a.help or "" for a in action._choices_actions}
            for name, sub in action.choices.items():
                out.append((name, helps.get(name, ""), sub))
    return out


def commands(
    parser: argparse.ArgumentParser, path: tuple[str, ...] = ()
) -> list[tuple[tuple[str, ...], str, argparse.ArgumentParser]]:
    """Every command under ``parser``, depth first: (path of sub-command names, help, parser)."""
    out = []
    for name, help_, sub in _subparsers(parser):
        out.append(((*path, name), help_, sub))
        out += commands(sub, (*path, name))
    return out


CODE_SPAN = re.compile(r"(`+)(?:.+?)\1")


def _plain(text: str) -> str:
    """``text`` (argparse's help, written as plain text) safe as Markdown: outside its code
    spans, ``<``, ``>`` and ``*`` are shown as written rather than read as HTML or emphasis."""
    out, last = [], 0
    for m in CODE_SPAN.finditer(text):
        out += [_escape(text[last : m.start()]), m[0]]
        last = m.end()
    return "".join([*out, _escape(text[last:])])


def _escape(text: str) -> str:
    return text.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;").replace("*", "\\*")


def _cell(text: str) -> str:
    return _plain(" ".join(text.split())).replace("|", "\\|")


def _help(action: argparse.Action, prog: str) -> str:
    text = action.help or ""
    if "%" in text:
        params = {k: v for k, v in vars(action).items() if v is not argparse.SUPPRESS}
        params["prog"] = prog
        if params.get("choices") is not None:
            params["choices"] = ", ".join(map(str, params["choices"]))
        text = text % params
    return text


def _option(action: argparse.Action) -> str:
    if not action.option_strings:
        return f"`{action.metavar or action.dest}`"
    meta = ""
    if action.nargs != 0:
        if action.choices is not None and action.metavar is None:
            meta = " {" + ",".join(map(str, action.choices)) + "}"
        else:
            meta = f" {action.metavar or action.dest.upper()}"
        if action.nargs in ("+", "*"):
            meta += " ..."
    return ", ".join(f"`{s}{meta}`" for s in action.option_strings)


def _default(action: argparse.Action) -> str:
    if action.nargs == 0 or action.default in (None, argparse.SUPPRESS) or action.required:
        return ""
    value = action.default
    if isinstance(value, list | tuple):
        value = " ".join(map(str, value))
    return f"`{value}`"


def _usage(parser: argparse.ArgumentParser) -> str:
    formatter = argparse.HelpFormatter(parser.prog, width=100)
    formatter.add_usage(parser.usage, parser._actions, parser._mutually_exclusive_groups)
    return formatter.format_help().strip()


def render_command(path: tuple[str, ...], help_: str, parser: argparse.ArgumentParser) -> str:
    """One command as Markdown: heading, usage, description and its options by group."""
    level = "#" * min(2 + len(path) - 1, 6) if path else "##"
    command = " ".join(("mjcbf", *path))
    lines = [f"{level} `{command}`", ""]
    if help_:
        text = _cell(help_).rstrip(".")
        lines += [f"{text[0].upper()}{text[1:]}.", ""]
    lines += ["```text", _usage(parser), "```", ""]
    if parser.description and parser.description.strip() != help_.strip():
        lines += [_plain(parser.description.strip()), ""]
    for group in parser._action_groups:
        actions = [
            a
            for a in group._group_actions
            if a.help is not argparse.SUPPRESS
            and not isinstance(a, argparse._SubParsersAction | argparse._HelpAction)
        ]
        if not actions:
            continue
        title = group.title or "options"
        lines += [f"**{title[0].upper()}{title[1:]}**", ""]
        if group.description:
            lines += [_cell(group.description), ""]
        lines += ["| option | default | description |", "|---|---|---|"]
        for a in actions:
            lines.append(f"| {_option(a)} | {_default(a)} | {_cell(_help(a, parser.prog))} |")
        lines.append("")
    subs = _subparsers(parser)
    if subs:
        lines += ["| sub-command | what it does |", "|---|---|"]
        lines += [f"| `{command} {n}` | {_cell(h)} |" for n, h, _ in subs]
        lines.append("")
    return "\n".join(lines)


def cli_reference(parser: argparse.ArgumentParser | None = None) -> str:
    """Markdown for every command of ``mjcbf`` (the root first), from its argparse parser."""
    if parser is None:
        from mjcbf.cli import build_parser

        parser = build_parser()
    parts = [render_command((), "", parser)]
    parts += [render_command(path, help_, sub) for path, help_, sub in commands(parser)]
    return "\n".join(parts)


# --------------------------------------------------------------------------------- mkdocs hooks


def on_files(files: Any, config: Any) -> Any:
    """Serve the committed results' images at ``results/NAME/FILE``."""
    from mkdocs.structure.files import File

    for image in sorted(RESULTS.glob("*/*.png")):
        uri = f"{RESULTS_URI}/{image.parent.name}/{image.name}"
        files.append(File.generated(config, uri, abs_src_path=str(image)))
    return files


def on_page_markdown(markdown: str, page: Any, config: Any, files: Any) -> str:
    """Rewrite links that leave docs/, then fill the placeholders."""
    docs_dir = Path(config["docs_dir"])
    uri = page.file.src_uri
    base = (docs_dir / uri).parent
    markdown = rewrite_links(markdown, base, uri, docs_dir, config.get("repo_url"))
    markdown = expand_results(markdown, uri, docs_dir)
    if CLI_PLACEHOLDER.search(markdown):
        markdown = CLI_PLACEHOLDER.sub(lambda _: cli_reference(), markdown)
    return markdown
