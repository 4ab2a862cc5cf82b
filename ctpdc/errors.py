"""Exceptions of ctpdc.

Every error a user can cause is a :class:`CtpdcError`; the ones about bad input
also subclass the built-in :class:`ValueError`, so callers may catch either.
Messages are one line: what is wrong, where (file, element, field), and what
would fix it. The CLI prints ``err.render("cli")`` and exits with ``err.exit_code``.

Hints in the user's syntax: an error whose fix is a setting carries it as
:class:`Setting` (option name, value, config section and key) and a hint with
``{0}``, ``{1}``, ... where the settings go; :meth:`CtpdcError.render` writes
each setting as the front end spells it (:func:`spell`): ``lock_joints=['j7']``
for the API, ``[robot] lock = ["j7"]`` in a TOML file, ``--lock j7`` on the
command line. ``str(err)`` is the API's.
"""

from __future__ import annotations

from typing import NamedTuple

__all__ = [
    "Setting",
    "Literal",
    "spell",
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


#: Styles of :func:`spell` and :meth:`CtpdcError.render`.
STYLES = ("api", "toml", "cli")


class Setting(NamedTuple):
    """A setting an error message suggests.

    ``name``: the Python API's keyword (``lock_joints``); ``value``: what to set
    it to; ``section``: its config section ('' for a key the caller places, as
    a design option in [design]); ``key``: its config key and command-line flag
    stem when they differ from ``name`` (``lock``: ``[robot] lock``, ``--lock``);
    ``flag``: False when the command line has no flag for it (the hint then
    names the config key).
    """

    name: str
    value: object
    section: str = ""
    key: str = ""
    flag: bool = True


class Literal(str):
    """A value a hint shows verbatim in every style (a placeholder such as ``[[lower, upper], ...]``)."""


def _literal(value, style: str) -> str:
    if isinstance(value, Literal):
        return str(value)
    if style == "toml":
        if isinstance(value, (list, tuple)):
            return "[" + ", ".join(_literal(v, style) for v in value) + "]"
        return f'"{value}"' if isinstance(value, str) else str(value).lower() if isinstance(value, bool) \
            else str(value)
    if style == "cli":
        return ",".join(str(v) for v in value) if isinstance(value, (list, tuple)) else str(value)
    return repr(list(value) if isinstance(value, tuple) else value)


def spell(setting: Setting, style: str = "api") -> str:
    """``setting`` as written in ``style``: 'api' ``name=value``, 'toml' ``[section] key = value``
    (without the section when it is ''), 'cli' ``--key value`` (the TOML form when there is no flag)."""
    if style not in STYLES:
        raise ValueError(f"style must be one of {', '.join(STYLES)}, got {style!r}")
    key = setting.key or setting.name
    if style == "cli" and setting.flag:
        return f"--{key.replace('_', '-')} {_literal(setting.value, 'cli')}"
    if style in ("toml", "cli"):
        head = f"[{setting.section}] " if setting.section else ""
        return f"{head}{key} = {_literal(setting.value, 'toml')}"
    return f"{setting.name}={_literal(setting.value, 'api')}"


class CtpdcError(Exception):
    """Base class of every error raised on purpose by ctpdc."""

    exit_code = 1

    def render(self, style: str = "api") -> str:
        """The message with its suggested settings in ``style`` ('api', 'toml' or 'cli'); ``str()``
        is 'api'. Errors without settings read the same in every style."""
        return str(self)


class InputError(CtpdcError, ValueError):
    """Bad input from the user (argument, file or option). CLI exit code 2."""

    exit_code = 2


class URDFError(InputError):
    """A URDF file that ctpdc refuses to load.

    Attributes: ``path`` (file), ``element`` (e.g. ``joint 'elbow'``),
    ``field`` (e.g. ``limit/@lower``), ``hint`` (what would fix it, with ``{0}``, ...
    where the ``settings`` go: see :meth:`render`), ``settings`` (:class:`Setting` s).
    """

    def __init__(self, path, element: str, field: str, problem: str, hint: str = "", settings: tuple = ()):
        self.path = str(path)
        self.element = element
        self.field = field
        self.problem = problem
        self.settings = tuple(settings)
        self._template = hint
        self.hint = hint
        self.hint = self._hint("api")
        super().__init__(self.render("api"))

    def _hint(self, style: str) -> str:
        return self._template.format(*(spell(s, style) for s in self.settings)) if self.settings else self.hint

    def render(self, style: str = "api") -> str:
        where = ", ".join(p for p in (self.element, self.field) if p)
        msg = f"{self.path}: {where + ': ' if where else ''}{self.problem}"
        hint = self._hint(style) if self.settings else self.hint
        return msg + (f" ({hint})" if hint else "")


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
