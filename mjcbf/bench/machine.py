"""What the benchmarks ran on, one record for every benchmark: the CPU, the cores this process
may use, the platform, the package versions, the date and the load average."""

from __future__ import annotations

import datetime as _dt
import os
import platform
from collections.abc import Sequence
from importlib import metadata
from typing import Any

PACKAGES = ("mujoco", "numpy", "gymnasium")  # what every benchmark depends on


def cpu_model() -> str:
    """The CPU's model name from /proc/cpuinfo, else what ``platform`` knows."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown"


def usable_cores() -> int:
    """Cores this process may run on (its affinity), else the machine's count."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 0


def package_version(dist: str) -> str | None:
    """The installed version of distribution ``dist``, None when it is not installed."""
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return None


def load_average() -> list[float]:
    """The 1, 5 and 15 minute load averages (empty where the OS has none)."""
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except (AttributeError, OSError):
        return []


def machine_info(packages: Sequence[str] = ()) -> dict[str, Any]:
    """The machine and software a benchmark runs on, at its start: CPU model, cores, platform,
    Python, the versions of ``PACKAGES`` and of ``packages``, the date (UTC) and the load
    average. ``finish`` adds the load average at the end."""
    return {
        "cpu": cpu_model(),
        "cpu_count": os.cpu_count(),
        "cpus_available": usable_cores(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "versions": {name: package_version(name) for name in (*PACKAGES, *packages)},
        "date_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "load_average_at_start": load_average(),
    }


def finish(machine: dict[str, Any]) -> dict[str, Any]:
    """``machine`` with the load average at the end of the run."""
    return machine | {"load_average_at_end": load_average()}


def describe(machine: dict[str, Any]) -> str:
    """One sentence for a results.md: the CPU, cores, load and versions."""
    versions = ", ".join(f"{k} {v}" for k, v in machine["versions"].items() if v is not None)
    load = ", ".join(f"{x:.2f}" for x in machine["load_average_at_start"]) or "unknown"
    end = machine.get("load_average_at_end")
    if end is not None:
        load += (
            " at the start, " + (", ".join(f"{x:.2f}" for x in end) or "unknown") + " at the end"
        )
    return (
        f"{machine['cpu']}, {machine['cpus_available']} usable cores (cpu_count "
        f"{machine['cpu_count']}; load average {load}); Python {machine['python']}, {versions}; "
        f"{machine['platform']}; {machine['date_utc']}"
    )
