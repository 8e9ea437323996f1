"""Checks of arguments, with the messages the project's errors promise.

Each check returns the value in its plain form (a float, an int, a float64 array) or raises
before anything is built or simulated, with the message ``"<name> must be <valid>, got
<value!r>"``: :class:`~mjcbf.errors.InvalidTypeError` (a ``TypeError`` too) when the value is of
the wrong kind (None, a str, a bool or a complex number where a real number is expected), and
:class:`~mjcbf.errors.InvalidParameterError` (a ``ValueError``) when it is of the right kind but
outside the valid range.

A bool is not a number here (``True`` would silently be 1.0), nor is a complex number (numpy
would silently drop its imaginary part).
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Sequence
from typing import NoReturn

import numpy as np
from numpy.typing import NDArray

from mjcbf.errors import InvalidParameterError, InvalidTypeError

Array = NDArray[np.float64]
_REPR_LIMIT = 120  # [characters] of a value shown in a message (a huge array must not flood it)


def shown(value: object) -> str:
    """``repr(value)``, cut to about 120 characters."""
    text = repr(value)
    if len(text) <= _REPR_LIMIT:
        return text
    return f"{text[: _REPR_LIMIT - 30]}... ({len(text)} characters in all)"


def refuse(
    name: str, valid: str, value: object, error: type[InvalidParameterError] = InvalidParameterError
) -> NoReturn:
    """Raise ``error`` (``InvalidTypeError`` for a wrong kind) saying
    ``"<name> must be <valid>, got <value!r>"``."""
    raise error(f"{name} must be {valid}, got {shown(value)}")


def is_real(value: object) -> bool:
    """Whether ``value`` is one real number: an int, a float, a numpy integer or floating
    scalar or a 0-d array of one; not a bool, a complex number, a str or None."""
    if isinstance(value, (bool, np.bool_)):
        return False
    if isinstance(value, np.ndarray):
        return value.ndim == 0 and value.dtype.kind in "iuf"
    return isinstance(value, numbers.Real)


def _all_real(value: object) -> bool:
    """Whether ``value`` is a real number or a (nested) sequence or array of real numbers only."""
    if isinstance(value, np.ndarray):
        if value.dtype.kind == "O":
            return all(_all_real(item) for item in value.ravel())
        return value.dtype.kind in "iuf"
    if isinstance(value, Sequence) and not isinstance(value, (str, bytes)):
        return all(_all_real(item) for item in value)
    return is_real(value)


def _finite(name: str, value: object, valid: str) -> float:
    """``value`` as a finite float: a wrong kind raises ``InvalidTypeError``, NaN, ±inf or a
    number too large for a float ``InvalidParameterError``."""
    if not is_real(value):
        refuse(name, valid, value, InvalidTypeError)
    try:
        number = float(value)  # type: ignore[arg-type]
    except OverflowError:
        number = math.inf
    if not math.isfinite(number):
        refuse(name, valid, value)
    return number


def positive(name: str, value: object, unit: str = "", valid: str | None = None) -> float:
    """``value`` as a float if it is a finite number > 0, else an error saying
    ``"<name> must be a finite number > 0 [unit], got <value>"`` (or ``valid`` in place of
    "a finite number > 0 [unit]")."""
    where = f" {unit}" if unit else ""
    valid = f"a finite number > 0{where}" if valid is None else valid
    number = _finite(name, value, valid)
    if number <= 0.0:
        refuse(name, valid, value)
    return number


def real(name: str, value: object, unit: str = "", minimum: float | None = None) -> float:
    """``value`` as a float if it is a finite number (≥ ``minimum`` when given), else an error
    saying ``"<name> must be a finite number [>= minimum] [unit], got <value>"``."""
    bound = "" if minimum is None else f" >= {minimum:g}"
    valid = f"a finite number{bound}{f' {unit}' if unit else ''}"
    number = _finite(name, value, valid)
    if minimum is not None and number < minimum:
        refuse(name, valid, value)
    return number


def integer(
    name: str, value: object, minimum: int, maximum: int | None = None, why: str = ""
) -> int:
    """``value`` as an int if it is a whole number (``3`` or ``3.0``, not ``True``) in
    [minimum, maximum], else an error saying ``"<name> must be an integer in [minimum,
    maximum] (why), got <value>"``."""
    bound = f">= {minimum}" if maximum is None else f"in [{minimum}, {maximum}]"
    valid = f"an integer {bound}"
    valid += f" ({why})" if why else ""
    if not is_real(value):
        refuse(name, valid, value, InvalidTypeError)
    if isinstance(value, numbers.Integral):
        number = int(value)
    else:
        as_float = float(value)  # type: ignore[arg-type]
        if not as_float.is_integer():
            refuse(name, valid, value)
        number = int(as_float)
    if number < minimum or (maximum is not None and number > maximum):
        refuse(name, valid, value)
    return number


def flag(name: str, value: object) -> bool:
    """``value`` if it is a bool (or numpy bool), else ``InvalidTypeError`` saying
    ``"<name> must be True or False, got <value>"`` (a str such as "no" is not read as one)."""
    if not isinstance(value, (bool, np.bool_)):
        refuse(name, "True or False", value, InvalidTypeError)
    return bool(value)


def text(name: str, value: object, valid: str = "a non-empty str") -> str:
    """``value`` if it is a non-empty str: ``InvalidTypeError`` for another kind,
    ``InvalidParameterError`` for "" (both saying ``"<name> must be <valid>, got <value>"``)."""
    if not isinstance(value, str):
        refuse(name, valid, value, InvalidTypeError)
    if not value:
        refuse(name, valid, value)
    return value


def texts(name: str, value: object, valid: str) -> tuple[str, ...]:
    """``value`` as a tuple if it is a list or tuple of str (a single str is refused: it is a
    sequence of characters), else ``InvalidTypeError`` saying ``"<name> must be <valid>, got
    <value>"``. Whether it may be empty is the caller's to say."""
    if isinstance(value, (str, bytes)) or not isinstance(value, Sequence):
        refuse(name, valid, value, InvalidTypeError)
    if not all(isinstance(item, str) for item in value):
        refuse(name, valid, value, InvalidTypeError)
    return tuple(value)


def choice(name: str, value: object, choices: Sequence[str]) -> str:
    """``value`` if it is one of ``choices``, else an error saying ``"<name> must be one of a, b,
    got <value>"`` (``InvalidTypeError`` when it is not even a str)."""
    valid = f"one of {', '.join(choices)}"
    if not isinstance(value, str):
        refuse(name, valid, value, InvalidTypeError)
    if value not in choices:
        refuse(name, valid, value)
    return value


def require(name: str, value: object, types: type | tuple[type, ...], valid: str) -> None:
    """``InvalidTypeError`` saying ``"<name> must be <valid>, got <value>"`` unless ``value`` is
    an instance of ``types``."""
    if not isinstance(value, types):
        refuse(name, valid, value, InvalidTypeError)


def _floats(name: str, value: object, valid: str, shown_value: object) -> Array:
    """``value`` (checked to hold real numbers only) as a float64 array; a ragged nesting or a
    number too large for a float raises ``InvalidParameterError`` naming ``shown_value``."""
    if not _all_real(value):
        refuse(name, valid, shown_value, InvalidTypeError)
    try:
        return np.asarray(value, dtype=np.float64)
    except (ValueError, OverflowError):
        refuse(name, valid, shown_value)


def vector(name: str, value: object, sizes: Sequence[int], unit: str = "") -> Array:
    """``value`` as a float64 array if it holds one of ``sizes`` finite numbers, else an error
    saying ``"<name> must be 2 or 3 finite numbers [unit], got <value>"`` (``InvalidTypeError``
    when it holds anything but real numbers: a str, a bool, a complex number, None)."""
    valid = f"{' or '.join(map(str, sizes))} finite numbers{f' {unit}' if unit else ''}"
    if isinstance(value, (str, bytes)) or not isinstance(value, (Sequence, np.ndarray)):
        refuse(name, valid, value, InvalidTypeError)
    arr = _floats(name, value, valid, value)
    if arr.ndim != 1 or arr.shape[0] not in sizes or not np.all(np.isfinite(arr)):
        refuse(name, valid, value)
    return arr


def pair(name: str, value: object, valid: str) -> tuple[Array, Array]:
    """``value`` = (a, b), two arrays of real numbers (any shape; ±inf allowed), as float64
    arrays: ``InvalidTypeError`` unless it is a sequence of two such arrays,
    ``InvalidParameterError`` for a sequence of another length; both say ``"<name> must be
    <valid>, got <value>"``. Shapes and order are the caller's to check."""
    if isinstance(value, (str, bytes)) or not isinstance(value, (Sequence, np.ndarray)):
        refuse(name, valid, value, InvalidTypeError)
    if isinstance(value, np.ndarray) and value.ndim == 0:  # a 0-d array has no len()
        refuse(name, valid, value, InvalidTypeError)
    if len(value) != 2:
        refuse(name, valid, value)
    return _floats(name, value[0], valid, value), _floats(name, value[1], valid, value)
