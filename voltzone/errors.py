"""Project exceptions: every failure a user can cause or meet has its own type and a one-line message."""

from __future__ import annotations

from typing import Any


class VoltzoneError(Exception):
    """Base class of every error voltzone raises on purpose."""


class InputError(VoltzoneError):
    """Bad input: names the source (file or option), the field and the offending value."""

    def __init__(self, source: str, field: str, value: Any, reason: str) -> None:
        self.source = source
        self.field = field
        self.value = value
        self.reason = reason
        super().__init__(f"{source}: {field}={value!r}: {reason}")


class PowerFlowError(VoltzoneError):
    """The AC power flow failed: non-convergence, singular Jacobian or an island without reference."""


class SolverError(VoltzoneError):
    """A solver backend could not be run at all (missing binary, crashed, malformed model)."""
