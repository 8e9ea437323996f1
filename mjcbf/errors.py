"""The exceptions of mjcbf: one root, one subclass per kind of failure."""

from __future__ import annotations


class MjcbfError(Exception):
    """Root of every error that mjcbf raises on purpose."""


class InvalidParameterError(MjcbfError, ValueError):
    """A construction argument is outside its valid range (the message names the range)."""


class InvalidTypeError(InvalidParameterError, TypeError):
    """A construction argument is of the wrong kind (None, a str or a bool where a number is
    expected, a non-MuJoCo env); the message names the argument, what it got and what is valid.

    A ``TypeError`` like the builtin's, and an ``InvalidParameterError`` (so a ``ValueError``)
    as well, since such arguments raised that before this class existed (as numpy's
    ``AxisError`` is both a ``ValueError`` and an ``IndexError``).
    """


class UnknownNameError(MjcbfError, KeyError):
    """A name (scenario, site, body, solver) is not a valid one (the message lists them)."""

    def __str__(self) -> str:  # KeyError would quote the message; show it as written.
        return str(self.args[0]) if self.args else ""


class UnsupportedModelError(MjcbfError):
    """The MuJoCo model is outside what the filter handles (e.g. actuators with activation)."""


class InvalidActionError(MjcbfError, ValueError):
    """An action has the wrong shape or holds NaN or inf; nothing was simulated."""


class RenderingUnavailableError(MjcbfError, RuntimeError):
    """No headless OpenGL backend could make a context (the message says what to install)."""


class ConcurrentUseError(MjcbfError, RuntimeError):
    """One filter was called from two threads at once: its scratch data is its own (give each
    thread, or each worker, a filter of its own)."""


class FrozenAttributeError(MjcbfError, AttributeError):
    """An attribute fixed at construction was assigned (the message says what to do instead)."""
