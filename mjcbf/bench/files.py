"""The benchmarks' result files, one writer: ``results.json`` (the summary, indented, read by
people and by the tables) and, where a benchmark keeps one record per run, those records
compressed (``runs.json.gz``: the certified suite's 16 000 runs are 8 MB as indented JSON)."""

from __future__ import annotations

import gzip
import json
from pathlib import Path
from typing import Any

RESULTS = "results.json"
RUNS = "runs.json.gz"


def write_results(
    out: Path, results: dict[str, Any], runs: Any = None, runs_name: str = RUNS
) -> list[Path]:
    """Write ``results`` to ``out``/results.json and, when given, ``runs`` to
    ``out``/``runs_name`` (compact JSON, gzip); the paths written."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = [write_json(out / RESULTS, results)]
    if runs is not None:
        paths.append(out / runs_name)
        # mtime=0: the same runs give the same bytes
        with gzip.GzipFile(paths[1], "wb", mtime=0) as f:
            f.write(json.dumps(runs, separators=(",", ":")).encode("utf-8"))
    return paths


def write_json(path: Path, obj: Any) -> Path:
    """``obj`` as indented JSON (one space) with a final newline, to ``path``."""
    path.write_text(json.dumps(obj, indent=1) + "\n", encoding="utf-8")
    return path


def read_runs(folder: Path, runs_name: str = RUNS) -> Any:
    """The per-run records of a results folder (``write_results``' ``runs_name``)."""
    with gzip.open(Path(folder) / runs_name, "rt", encoding="utf-8") as f:
        return json.load(f)
