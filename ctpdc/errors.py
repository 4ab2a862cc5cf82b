"""Exceptions of ctpdc.

Every error a user can cause is a :class:`CtpdcError`; the ones about bad input
also subclass the built-in :class:`ValueError`, so callers may catch either.
Messages are one line: what is wrong, where (file, element, field), and what
would fix it. The CLI prints ``str(err)`` and exits with ``err.exit_code``.
"""

from __future__ import annotations

__all__ = [
    "CtpdcError",
    "InputError",
    "URDFError",
    "ConfigError",
    "DesignFileError",
    "UnknownRobotError",
    "ModelError",
    "SolverError",
    "SimulationError",
]


class CtpdcError(Exception):
    """Base class of every error raised on purpose by ctpdc."""

    exit_code = 1


class InputError(CtpdcError, ValueError):
    """Bad input from the user (argument, file or option). CLI exit code 2."""

    exit_code = 2


class URDFError(InputError):
    """A URDF file that ctpdc refuses to load.

    Attributes: ``path`` (file), ``element`` (e.g. ``joint 'elbow'``),
    ``field`` (e.g. ``limit/@lower``), ``hint`` (what would fix it).
    """

    def __init__(self, path, element: str, field: str, problem: str, hint: str = ""):
        self.path = str(path)
        self.element = element
        self.field = field
        self.problem = problem
        self.hint = hint
        where = ", ".join(p for p in (element, field) if p)
        msg = f"{self.path}: {where + ': ' if where else ''}{problem}"
        if hint:
            msg += f" ({hint})"
        super().__init__(msg)


class ConfigError(InputError):
    """A config file or option with a bad, missing or unknown field."""


class DesignFileError(InputError):
    """A design file that is not a valid, supported ctpdc design."""


class UnknownRobotError(InputError):
    """A robot name that is neither built in nor an existing file."""

    def __init__(self, name: str, valid: list[str]):
        self.name = name
        self.valid = list(valid)
        super().__init__(
            f"unknown robot {name!r}: not a built-in name and not a file "
            f"(built-in: {', '.join(self.valid)}; or give a path to a .urdf file)"
        )


class ModelError(CtpdcError, ValueError):
    """The robot model cannot be used as asked (e.g. M(q) singular at a state)."""

    exit_code = 2


class SolverError(CtpdcError):
    """The LMI solver failed in a way that is not a verdict on feasibility."""


class SimulationError(CtpdcError):
    """A closed-loop simulation stopped (NaN, divergence); ``log`` keeps what ran."""

    def __init__(self, message: str, log=None):
        self.log = log
        super().__init__(message)
