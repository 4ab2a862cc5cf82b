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

Advice as data: an :class:`Advice` is such a hint on its own (a template and its settings),
kept by a result that suggests settings (a design's message, :class:`ctpdc.synthesis.Design`)
and by an error raised with :meth:`CtpdcError.advised`; :meth:`Advice.render` is the one
rendering, by :func:`spell`. A fix that is no single option (the design's domain: a
``Domain`` object in the API, ``[domain]`` keys in a file) is a :class:`Spelling`, its text
in each style.
"""

from __future__ import annotations

from string import Formatter
from typing import NamedTuple

__all__ = [
    "Setting",
    "Literal",
    "Spelling",
    "spell",
    "Advice",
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


class Spelling(NamedTuple):
    """A suggestion that is no single option, written out per style: ``api`` (Python),
    ``toml`` (config keys), ``cli`` (the command line; '' : the TOML text, as for a setting
    without a flag)."""

    api: str
    toml: str
    cli: str = ""


def spell(setting: Setting | Spelling, style: str = "api") -> str:
    """``setting`` as written in ``style``: 'api' ``name=value``, 'toml' ``[section] key = value``
    (without the section when it is ''), 'cli' ``--key value`` (the TOML form when there is no flag).
    A :class:`Spelling` gives its own text for the style."""
    if style not in STYLES:
        raise ValueError(f"style must be one of {', '.join(STYLES)}, got {style!r}")
    if isinstance(setting, Spelling):
        return setting.cli or setting.toml if style == "cli" else getattr(setting, style)
    key = setting.key or setting.name
    if style == "cli" and setting.flag:
        return f"--{key.replace('_', '-')} {_literal(setting.value, 'cli')}"
    if style in ("toml", "cli"):
        head = f"[{setting.section}] " if setting.section else ""
        return f"{head}{key} = {_literal(setting.value, 'toml')}"
    return f"{setting.name}={_literal(setting.value, 'api')}"


def _escaped(text: str) -> str:
    return text.replace("{", "{{").replace("}", "}}")


class Advice(NamedTuple):
    """A message that suggests settings: ``text`` with ``{0}``, ``{1}``, ... where the
    ``settings`` (:class:`Setting` or :class:`Spelling`) go, each written by :func:`spell` in the
    style of :meth:`render`. Literal braces in ``text`` are doubled (``{{``), as for
    :meth:`str.format`; :meth:`plain` and :meth:`join` do it for text they are given."""

    text: str = ""
    settings: tuple = ()

    @classmethod
    def plain(cls, text: str) -> "Advice":
        """Text without settings (braces in it kept as they are)."""
        return cls(_escaped(str(text)))

    @classmethod
    def join(cls, parts, sep: str = "") -> "Advice":
        """One advice of ``parts`` (Advice, or str taken as plain text) joined by ``sep``: the
        placeholders of each part are renumbered after the settings of the parts before it."""
        text, settings = [], []
        for part in parts:
            if not isinstance(part, Advice):
                part = cls.plain(part)
            for literal, fld, spec, conv in Formatter().parse(part.text):
                text.append(_escaped(literal))
                if fld is not None:
                    if not fld.isdigit() or spec or conv:
                        raise ValueError(f"advice placeholders are {{0}}, {{1}}, ...; got {{{fld}}} in {part.text!r}")
                    text.append("{" + str(int(fld) + len(settings)) + "}")
            settings.extend(part.settings)
            text.append(_escaped(sep))
        if text and sep:
            text.pop()
        return cls("".join(text), tuple(settings))

    def render(self, style: str = "api") -> str:
        """The text with each setting as written in ``style`` ('api', 'toml' or 'cli')."""
        return self.text.format(*(spell(s, style) for s in self.settings))

    def to_dict(self) -> dict:
        """JSON-ready form; :meth:`from_dict` reads it back (a :class:`Literal` value stays one)."""
        def one(s):
            if isinstance(s, Spelling):
                return {"spelling": s._asdict()}
            value = list(s.value) if isinstance(s.value, tuple) else s.value
            return {**s._asdict(), "value": value, "literal": isinstance(s.value, Literal)}
        return {"text": self.text, "settings": [one(s) for s in self.settings]}

    @classmethod
    def from_dict(cls, d: dict) -> "Advice":
        """The advice written by :meth:`to_dict`; raises ValueError (or KeyError, TypeError) for another form."""
        def one(s):
            if "spelling" in s:
                return Spelling(**s["spelling"])
            s = dict(s)
            literal = s.pop("literal", False)
            value = Literal(s["value"]) if literal else s["value"]
            return Setting(**{**s, "value": value})
        if not isinstance(d, dict) or not isinstance(d.get("text"), str):
            raise ValueError("advice needs a text")
        out = cls(d["text"], tuple(one(s) for s in d.get("settings", ())))
        out.render("api")  # a placeholder without its setting fails here, not when shown
        return out


class CtpdcError(Exception):
    """Base class of every error raised on purpose by ctpdc.

    ``advice``: the message as an :class:`Advice` when its fix is a setting (see :meth:`advised`),
    else None."""

    exit_code = 1
    advice: Advice | None = None

    @classmethod
    def advised(cls, advice: Advice) -> "CtpdcError":
        """The error whose message is ``advice`` (``str()`` the API's, :meth:`render` any style)."""
        err = cls(advice.render("api"))
        err.advice = advice
        return err

    def render(self, style: str = "api") -> str:
        """The message with its suggested settings in ``style`` ('api', 'toml' or 'cli'); ``str()``
        is 'api'. Errors without settings read the same in every style."""
        return str(self) if self.advice is None else self.advice.render(style)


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
