"""The exceptions of mjcbf: one root, one subclass per kind of failure."""

from __future__ import annotations


class MjcbfError(Exception):
    """Root of every error that mjcbf raises on purpose."""


class InvalidParameterError(MjcbfError, ValueError):
    """A construction argument is outside its valid range (the message names the range)."""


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
