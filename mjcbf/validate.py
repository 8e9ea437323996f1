"""Checks of construction arguments, with the messages the project's errors promise."""

from __future__ import annotations

import math

from mjcbf.errors import InvalidParameterError


def positive(name: str, value: object, unit: str = "") -> float:
    """``value`` as a float if it is a finite number > 0, else ``InvalidParameterError`` saying
    ``"<name> must be a finite number > 0 [unit], got <value>"``."""
    try:
        number = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        number = math.nan
    if not math.isfinite(number) or number <= 0.0:
        where = f" {unit}" if unit else ""
        raise InvalidParameterError(f"{name} must be a finite number > 0{where}, got {value!r}")
    return number
