"""Options that ``mjcbf``'s commands share: argparse number types, output folders, ``--quiet``.

An output folder is checked before anything runs (:func:`check_out`): a path that is a file, a
non-empty folder without ``--force``, or a folder that cannot be made or written is refused with
an :class:`~mjcbf.errors.InvalidParameterError` naming the option, so that nothing is simulated
and nothing is written (the folder is made only when the first file is written). A benchmark
without ``--out`` writes into a fresh folder, ``out/bench/<name>-<YYYYmmdd-HHMMSS>`` under the
current folder (:func:`fresh_folder`), never into the committed ``benchmarks/results/``:
``make bench`` names those folders and passes ``--force``.
"""

from __future__ import annotations

import argparse
import math
import os
import time
from collections.abc import Sequence
from pathlib import Path

from mjcbf.errors import InvalidParameterError

FRESH_ROOT = Path("out") / "bench"
"""Parent of the fresh folder of a benchmark run without ``--out`` (relative to the CWD)."""

STAMP = "%Y%m%d-%H%M%S"
"""``time.strftime`` format of a fresh folder's time stamp (local time)."""

QUIET_HELP = "no progress bars, no tables or results on stdout (errors still go to stderr)"
"""The help of every command's ``--quiet`` (:func:`add_quiet`)."""


def positive_float(text: str) -> float:
    """argparse type: a finite number > 0 (``nan`` and ``inf`` are refused)."""
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and value > 0.0):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text!r}")
    return value


def _integer_at_least(text: str, least: int) -> int:
    try:
        value = int(text)
    except ValueError:
        value = least - 1
    if value < least:
        raise argparse.ArgumentTypeError(f"must be an integer >= {least}, got {text!r}")
    return value


def nonnegative_int(text: str) -> int:
    """argparse type: an integer >= 0 (a seed)."""
    return _integer_at_least(text, 0)


def positive_int(text: str) -> int:
    """argparse type: an integer >= 1 (a count)."""
    return _integer_at_least(text, 1)


def _exists(path: Path) -> bool:
    return os.path.lexists(path)  # False, not an exception, where stat is not permitted


def check_out(out: Path, force: bool, parts: Sequence[str] = (), option: str = "--out") -> Path:
    """``out`` if a command may write into it, else ``InvalidParameterError`` (nothing is made).

    Refused: ``out`` (or ``out/part`` for a part of ``parts``) is a file; the nearest folder that
    exists above a missing ``out`` is a file or not writable; ``out`` itself (or, when ``parts``
    is given, one of ``out/part``: the command writes only there) is a non-empty folder and
    ``force`` is false.

    Args:
        out: The output folder.
        force: Write into a non-empty folder (files of the same names are replaced).
        parts: Subfolders of ``out`` that the command writes; empty: ``out`` itself.
        option: The option's name in the messages.
    """
    out = Path(out)
    given = f"{option} {str(out)!r}"
    above = out
    while not _exists(above) and above != above.parent:
        above = above.parent
    if above == out and not out.is_dir():
        raise InvalidParameterError(f"{given} is a file, not a folder")
    if above != out and not above.is_dir():
        raise InvalidParameterError(
            f"{given} cannot be made: {str(above)!r} is a file, not a folder"
        )
    if not os.access(above, os.W_OK | os.X_OK):
        raise InvalidParameterError(f"{given} cannot be written: {str(above)!r} is not writable")
    for folder in [out / part for part in parts] or [out]:
        where = given if folder == out else f"{given} holds {str(folder)!r}, which"
        if not _exists(folder):
            continue
        if not folder.is_dir():
            raise InvalidParameterError(f"{where} is a file, not a folder")
        try:
            empty = next(folder.iterdir(), None) is None
        except OSError as err:
            raise InvalidParameterError(f"{where} cannot be read: {err.strerror}") from None
        if not empty and not force:
            raise InvalidParameterError(
                f"{where} is not empty; give --force to write into it (files of the same names "
                "are replaced) or choose another folder"
            )
    return out


def fresh_folder(name: str, root: Path = FRESH_ROOT) -> Path:
    """``root/<name>-<YYYYmmdd-HHMMSS>`` (now), or with ``-2``, ``-3``, ... the first that does
    not exist; not made here."""
    base = f"{name}-{time.strftime(STAMP)}"
    path, n = root / base, 1
    while _exists(path):
        n += 1
        path = root / f"{base}-{n}"
    return path


def add_output_options(parser: argparse.ArgumentParser, name: str) -> None:
    """``--out DIR`` (default: a fresh ``out/bench/<name>-<YYYYmmdd-HHMMSS>``) and ``--force``."""
    parser.add_argument(
        "--out",
        type=Path,
        default=None,
        metavar="DIR",
        help=f"output folder (default: a fresh {FRESH_ROOT}/{name}-YYYYmmdd-HHMMSS under the "
        "current folder); a non-empty one is refused unless --force",
    )
    parser.add_argument(
        "--force", action="store_true", help="write into a non-empty --out (else refused)"
    )


def output_folder(args: argparse.Namespace, name: str) -> Path:
    """``args.out`` checked by :func:`check_out` (with ``args.force``), or without ``--out`` a
    fresh folder (:func:`fresh_folder`) for benchmark ``name``, checked too."""
    if args.out is None:
        return check_out(fresh_folder(name), force=False)
    return check_out(Path(args.out), bool(args.force))


def add_quiet(parser: argparse.ArgumentParser) -> None:
    """``--quiet``, the same for every command: no progress bars and nothing on stdout (the
    files are written as without it); errors still go to stderr."""
    parser.add_argument("--quiet", action="store_true", help=QUIET_HELP)
