"""Scenario configs: TOML files validated into small frozen dataclasses.

A config gives every option of the command line (a flag overrides the file,
see :meth:`Config.merged`). Loading parses TOML with :mod:`tomllib` (data
only: nothing is executed), refuses unknown sections and keys (suggesting the
closest valid one), and checks every value's type and range; an error is one
line naming the file, the section and the key::

    configs/x.toml: [design] alpha: must be a finite number >= 0 [1/s], got -1 (e.g. alpha = 0.5)

Sections (all optional except [robot]; units: rad or m, rad/s or m/s, s, Hz):

- top level: ``schema = 1``, ``name``, ``description``
- [robot]: ``name`` (built-in) or ``urdf`` (path, relative to the config's
  folder), ``lock`` (list of joints, or a table joint = value), ``position_limits``
  ([[lower, upper], ...]), ``velocity_limits``, ``gravity`` (3 values),
  ``allow`` (URDF-gate overrides), ``continuous_range`` ([lower, upper]),
  ``armature``, ``damping``, ``coulomb_friction`` (drive dynamics: one number or
  one per joint; :class:`ctpdc.robot.LoadOptions`)
- [domain]: ``kind`` ("box" | "tube" | "path"), ``q_lower``, ``q_upper``, ``v_lower``,
  ``v_upper`` (overrides of the robot's limits), ``e_max``, ``edot_max`` (tube: |e| ≤ e_max,
  |ė| ≤ edot_max around the range of [simulate.trajectory] over t_final, or over one period of
  its slowest sine when longer; :func:`ctpdc.scenario.task_times`; path: the same tube with the
  desired signals on that trajectory itself, :class:`ctpdc.embedding.Domain`)
- [bounds]: ``samples``, ``seed``, ``margin``, ``validate``
- [design]: the fields of :class:`~ctpdc.synthesis.DesignOptions` (their meaning, default,
  unit and check are written there once): ``formulation`` ("auto" | "paper" | "vertex" |
  "cube"), ``inertia`` ("descriptor" | "ignore"; a config with "paper" states "ignore"),
  ``mass``, ``alpha`` [1/s], ``mu`` [N·m], ``e0`` ([e; ė], 2n values) or ``q0`` and ``v0``
  (initial state), ``objective`` ("feasibility" | "min_mu" | "max_alpha"), ``solver``
  ("CLARABEL" | "SCS"), ``descriptor_form``, ``margin``, ``scaling``, ``alpha_tol``,
  ``alpha_max``, ``diagnose``
- [verify]: ``samples``, ``seed``, ``adversarial``
- [simulate]: ``t_final``, ``dt``, ``control_rate`` [Hz], ``q0``, ``v0``,
  ``initial_error`` (e(0) = q_d(0) − q(0) per joint when q0 is not given, default
  0.05 rad or m), ``mismatch`` (plant mass and inertia scale), ``payload`` (a mass [kg] the plant
  carries at the design's payload link and com), ``saturation`` (true =
  the URDF's effort limits, the default; false; or a bound per joint); [simulate.trajectory]
  ``kind`` = "paper" | "sines" (``center``, ``amplitude``, ``omega`` [rad/s],
  ``phase``: q_d = center + amplitude sin(omega t + phase)) | "quintic"
  (``q_start``, ``q_end``, ``duration``, ``back_and_forth``); [simulate.noise]
  ``kind`` = "none" | "paper" | "gaussian", ``level``, ``seed``, ``start`` [s]
- [bench]: ``alpha``, ``mu`` (the benchmark's per-robot choice), ``timeout`` [s]
- [run]: ``out``, ``quiet``, ``n_jobs``, ``scheduler`` (Dask address)

Every key's meaning, type, default and unit is written once, in the schema
(:class:`Key`; the [design] keys take theirs from :class:`~ctpdc.synthesis.DesignOptions`);
:func:`config_keys` lists them (``ctpdc config`` prints them, ``--example`` as a TOML file).

Vectors whose length is the robot's n are checked by :meth:`Config.check_robot`
once the robot is known; :meth:`Config.for_robot` also fills in a default
trajectory inside the robot's limits when the config gives none.
"""

from __future__ import annotations

import dataclasses
import math
import os
import stat
import sys
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Callable, NamedTuple

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

import numpy as np

from .errors import ConfigError
from .synthesis.options import (BadValue, Choice, DesignOptions, Flag, Integer, Maybe, OptionError, Real, Vector,
                                fmt_value, option_specs, suggest)

__all__ = [
    "Config", "RobotConfig", "DomainConfig", "BoundsConfig", "DesignConfig", "VerifyConfig",
    "TrajectoryConfig", "NoiseConfig", "SimulateConfig", "BenchConfig", "RunConfig",
    "load_config", "parse_config", "builtin_configs", "default_trajectory", "trajectory_range",
    "Key", "ConfigKey", "config_keys", "example_config", "SCHEMA", "MAX_CONFIG_BYTES",
    "DEFAULT_INITIAL_ERROR",
]

#: The config schema version this ctpdc reads.
SCHEMA = 1
#: Largest config file accepted [bytes].
MAX_CONFIG_BYTES = 1024 * 1024
#: e(0) = q_d(0) − q(0) of a simulation per joint when no initial state is given [rad or m].
DEFAULT_INITIAL_ERROR = 0.05

Vec = tuple  # tuple of floats


# --------------------------------------------------------------------------
# dataclasses
# --------------------------------------------------------------------------

@dataclass(frozen=True)
class RobotConfig:
    """Which robot and how it loads (the options of :func:`ctpdc.load_robot`).

    ``lock`` is a tuple of names, or of (name, value) pairs when values are given.
    """

    name: str | None = None
    urdf: str | None = None
    lock: tuple | None = None
    position_limits: tuple | None = None
    velocity_limits: Vec | None = None
    gravity: Vec | None = None
    allow: tuple = ()
    continuous_range: Vec = (-math.pi, math.pi)
    armature: float | Vec | None = None
    damping: float | Vec | None = None
    coulomb_friction: float | Vec | None = None

    @property
    def source(self) -> str:
        """What :func:`ctpdc.load_robot` takes: the built-in name or the URDF path."""
        return self.name if self.name is not None else self.urdf

    def load_kwargs(self) -> dict:
        """Keyword arguments of :func:`ctpdc.load_robot` (besides the source)."""
        lock = None
        if self.lock is not None:
            lock = dict(self.lock) if self.lock and isinstance(self.lock[0], tuple) else list(self.lock)
        return {"lock_joints": lock, "position_limits": self.position_limits,
                "velocity_limits": self.velocity_limits, "gravity": self.gravity,
                "continuous_range": self.continuous_range, "allow": self.allow, "armature": self.armature,
                "damping": self.damping, "coulomb_friction": self.coulomb_friction}


@dataclass(frozen=True)
class DomainConfig:
    """The domain Ω: the robot's limits box (with overrides), a tube, or a path tube."""

    kind: str = "box"
    q_lower: Vec | None = None
    q_upper: Vec | None = None
    v_lower: Vec | None = None
    v_upper: Vec | None = None
    e_max: float | Vec | None = None
    edot_max: float | Vec | None = None


@dataclass(frozen=True)
class BoundsConfig:
    """Sector-bound search (:func:`ctpdc.embedding.bounds.sector_bounds`)."""

    samples: int = 100_000
    seed: int = 0
    margin: float = 0.01
    validate: int = 100_000


@dataclass(frozen=True)
class DesignConfig(DesignOptions):
    """The [design] table: the :class:`~ctpdc.synthesis.DesignOptions` with ``config=True``
    (their defaults, units and checks are there), plus the initial state ``q0``, ``v0`` [rad or
    m, rad/s or m/s] that gives e0 with the desired trajectory at t = 0 (see
    :func:`ctpdc.scenario.load_scenario`). :meth:`options` is what :func:`ctpdc.design` takes."""

    q0: Vec | None = None
    v0: Vec | None = None

    def _initial_error_given(self) -> bool:
        # e0 may come from q0, v0 here or in [simulate]: Config checks the input-bound rule with both
        return True

    def options(self, e0=None) -> DesignOptions:
        """These options with the initial error ``e0`` ((2n,) or None), validated as the API's."""
        return DesignOptions.build(self, {"e0": e0})


@dataclass(frozen=True)
class VerifyConfig:
    """A-posteriori verification on the true closed loop."""

    samples: int = 100_000
    seed: int = 1
    adversarial: bool = True


@dataclass(frozen=True)
class TrajectoryConfig:
    """Desired trajectory. "paper": DESIGN.md §8 (n = 2). "sines": q_d = center + amplitude
    sin(omega t + phase) per joint. "quintic": rest-to-rest q_start → q_end in ``duration``
    [s] (then back again when ``back_and_forth``). Scalars apply to every joint."""

    kind: str = "paper"
    center: float | Vec | None = None
    amplitude: float | Vec | None = None
    omega: float | Vec | None = None
    phase: float | Vec = 0.0
    q_start: Vec | None = None
    q_end: Vec | None = None
    duration: float | None = None
    back_and_forth: bool = True


@dataclass(frozen=True)
class NoiseConfig:
    """Measurement noise on [q; v] from ``start`` [s]: "paper" (eq. 18) or "gaussian"
    with standard deviation ``level`` (scalar or 2n values)."""

    kind: str = "none"
    level: float | Vec | None = None
    seed: int = 0
    start: float = 4.0


@dataclass(frozen=True)
class SimulateConfig:
    """Closed-loop simulation. ``saturation``: "effort_limits" (default: the URDF's), None (off),
    or a bound per joint. Without ``q0``/``v0`` the run starts at q(0) = q_d(0) − initial_error,
    v(0) = v_d(0) (clipped into the limits)."""

    t_final: float = 10.0
    dt: float = 1e-4
    control_rate: float = 1000.0
    trajectory: TrajectoryConfig = field(default_factory=TrajectoryConfig)
    q0: Vec | None = None
    v0: Vec | None = None
    initial_error: float | Vec = DEFAULT_INITIAL_ERROR
    noise: NoiseConfig = field(default_factory=NoiseConfig)
    mismatch: float = 1.0
    payload: float = 0.0
    saturation: str | float | Vec | None = "effort_limits"


@dataclass(frozen=True)
class BenchConfig:
    """The benchmark's per-robot choices (None: use [design])."""

    alpha: float | None = None
    mu: float | None = None
    timeout: float | None = None


@dataclass(frozen=True)
class RunConfig:
    """How a command runs: output path, quiet, parallel jobs, Dask scheduler address."""

    out: str | None = None
    quiet: bool = False
    n_jobs: int | None = None
    scheduler: str | None = None


@dataclass(frozen=True)
class Config:
    """A validated scenario. ``source`` is the file (or "<overrides>"); ``raw`` the
    normalized values as given (used by :meth:`merged`)."""

    robot: RobotConfig
    domain: DomainConfig = field(default_factory=DomainConfig)
    bounds: BoundsConfig = field(default_factory=BoundsConfig)
    design: DesignConfig = field(default_factory=DesignConfig)
    verify: VerifyConfig = field(default_factory=VerifyConfig)
    simulate: SimulateConfig = field(default_factory=SimulateConfig)
    bench: BenchConfig = field(default_factory=BenchConfig)
    run: RunConfig = field(default_factory=RunConfig)
    name: str = ""
    description: str = ""
    source: str = ""
    raw: dict = field(default_factory=dict, repr=False, compare=False)

    def merged(self, overrides: dict, flags: dict | None = None) -> "Config":
        """A copy with ``overrides`` applied (command-line flags win over the file).

        ``flags`` maps "section.key" to the command-line flag that set it (e.g. "--lock"):
        an error about that value names the flag and writes its example as a flag value.

        ``overrides`` maps "section.key" (or "section.sub.key", e.g.
        "simulate.trajectory.kind") to a value, or nests dicts the same way;
        None values mean "not given" and are skipped. Values are validated
        like the file's; an error names the key as a command-line option.
        """
        flat = {}
        _flatten(overrides, "", flat)
        raw = _deep_copy(self.raw)
        base = Path.cwd()
        for dotted, value in flat.items():
            if value is None:
                continue
            parts = dotted.split(".")
            where = _Where("command line", base, flag=(flags or {}).get(dotted))
            section_schema = _SCHEMA
            target = raw
            for depth, part in enumerate(parts[:-1]):
                sub = section_schema.get(part)
                if not isinstance(sub, dict):
                    valid = [k for k, v in section_schema.items() if isinstance(v, dict)]
                    where.fail(".".join(parts[:depth]) or "", part, "unknown section", _suggest(part, valid))
                section_schema = sub
                target = target.setdefault(part, {})
            key = parts[-1]
            check = section_schema.get(key)
            if key == "noise" and isinstance(check, dict) and isinstance(value, str):  # noise = "paper"
                target[key] = {"kind": _noise_shorthand(value, where.at(".".join(parts[:-1]), key))}
                continue
            if check is None or isinstance(check, dict):
                where.fail(".".join(parts[:-1]), key, "unknown option", _suggest(key, _leaf_keys(section_schema)))
            target[key] = check(value, where.at(".".join(parts[:-1]), key))
            if parts[0] == "robot" and key in ("name", "urdf"):  # one replaces the other
                raw["robot"].pop("urdf" if key == "name" else "name", None)
        return _build(raw, f"{self.source} + command line" if self.source else "command line")

    def for_robot(self, robot) -> "Config":
        """This config completed for ``robot`` and checked against it (:meth:`check_robot`).

        When the config gives no [simulate.trajectory], the paper's trajectory
        is kept for the paper's arm ("rr") and every other robot gets
        :func:`default_trajectory` (sines inside its domain), so that a bare
        URDF needs no config.
        """
        cfg = self
        if "trajectory" not in self.raw.get("simulate", {}) and robot.name != "rr":
            raw = _deep_copy(self.raw)
            raw.setdefault("simulate", {})["trajectory"] = default_trajectory(robot, self.domain)
            cfg = _build(raw, self.source)
        cfg.check_robot(robot)
        return cfg

    def check_robot(self, robot) -> None:
        """Check the vectors whose length is the robot's n, and the trajectory's range.

        Raises :class:`ConfigError` naming the field. Sines and quintics are
        checked analytically against the domain (or the robot's limits).
        """
        n = robot.n
        src = self.source or "config"

        def vec(section, key, value, length):
            if value is None or isinstance(value, (int, float, str)):
                return
            if len(value) != length:
                raise ConfigError(f"{src}: [{section}] {key}: needs {length} values for {robot.name} "
                                  f"(n = {n}), got {len(value)}")

        r, d, de, s, t = self.robot, self.domain, self.design, self.simulate, self.simulate.trajectory
        if r.position_limits is not None:
            vec("robot", "position_limits", r.position_limits, n)
        vec("robot", "velocity_limits", r.velocity_limits, n)
        for k in ("q_lower", "q_upper", "v_lower", "v_upper", "e_max", "edot_max"):
            vec("domain", k, getattr(d, k), n)
        vec("design", "e0", de.e0, 2 * n)
        vec("design", "q0", de.q0, n)
        vec("design", "v0", de.v0, n)
        vec("simulate", "q0", s.q0, n)
        vec("simulate", "v0", s.v0, n)
        vec("simulate", "saturation", s.saturation, n)
        vec("simulate", "initial_error", s.initial_error, n)
        vec("simulate.noise", "level", s.noise.level, 2 * n)
        for k in ("center", "amplitude", "omega", "phase", "q_start", "q_end"):
            vec("simulate.trajectory", k, getattr(t, k), n)
        if t.kind == "paper" and n != 2:
            raise ConfigError(f"{src}: [simulate.trajectory] kind: 'paper' is the paper's 2-joint trajectory, "
                              f"{robot.name} has n = {n} (use kind = 'sines' or 'quintic')")
        ql = np.broadcast_to(np.asarray(d.q_lower if d.q_lower is not None else robot.q_lower, float), (n,))
        qh = np.broadcast_to(np.asarray(d.q_upper if d.q_upper is not None else robot.q_upper, float), (n,))
        vl = np.broadcast_to(np.asarray(d.v_lower if d.v_lower is not None else -robot.v_limit, float), (n,))
        vh = np.broadcast_to(np.asarray(d.v_upper if d.v_upper is not None else robot.v_limit, float), (n,))
        if np.any(ql >= qh) or np.any(vl >= vh):
            raise ConfigError(f"{src}: [domain] q_lower/q_upper, v_lower/v_upper: need lower < upper for every joint")
        lo, hi, vmax = trajectory_range(t, n)
        if lo is None:
            return
        tol = 1e-9
        for name, bad in (("position", (lo < ql - tol) | (hi > qh + tol)),
                          ("velocity", (vmax > np.minimum(-vl, vh) + tol))):
            if np.any(bad):
                j = int(np.argmax(bad))
                raise ConfigError(
                    f"{src}: [simulate.trajectory]: the desired {name} of joint {j + 1} ({robot.joint_names[j]}) "
                    f"leaves the domain (q_d in [{lo[j]:.4g}, {hi[j]:.4g}], |v_d| <= {vmax[j]:.4g}; domain q in "
                    f"[{ql[j]:.4g}, {qh[j]:.4g}], v in [{vl[j]:.4g}, {vh[j]:.4g}]) (shrink the amplitude or the speed)")

    def to_dict(self) -> dict:
        """The normalized values as nested dicts (TOML-like; None entries left out)."""
        return _deep_copy(self.raw)


def default_trajectory(robot, domain: DomainConfig | None = None) -> dict:
    """One sine per joint inside the domain (default: the robot's limits), as [simulate.trajectory] values.

    center = the middle of the position range, amplitude = min(0.3 × half range
    (at most π), 0.6 rad), omega = min(1 rad/s, 0.4 × velocity limit / amplitude):
    q_d stays in the middle 60 % of the range and |v_d| within 40 % of the limit.
    """
    n = robot.n
    d = domain or DomainConfig()
    lo = np.asarray(d.q_lower if d.q_lower is not None else robot.q_lower, float)
    hi = np.asarray(d.q_upper if d.q_upper is not None else robot.q_upper, float)
    vl = np.asarray(d.v_lower if d.v_lower is not None else -robot.v_limit, float)
    vh = np.asarray(d.v_upper if d.v_upper is not None else robot.v_limit, float)
    vmax = np.minimum(-vl, vh)
    half = np.minimum(0.5 * (hi - lo), math.pi)
    amp = np.minimum(0.3 * half, 0.6)
    omega = np.minimum(1.0, 0.4 * np.maximum(vmax, 0.0) / np.maximum(amp, 1e-12))
    return {"kind": "sines", "center": tuple(float(x) for x in 0.5 * (lo + hi)),
            "amplitude": tuple(float(x) for x in amp), "omega": tuple(float(x) for x in omega),
            "phase": tuple(0.0 for _ in range(n))}


def trajectory_range(t: TrajectoryConfig, n: int):
    """Analytic (q_lower, q_upper, |v| max), each (n,), of a sines or quintic trajectory.

    Returns (None, None, None) for "paper" (its range is the paper's, inside its domain).
    Quintic rest-to-rest s(τ) = 10τ³ − 15τ⁴ + 6τ⁵ peaks in speed at τ = 1/2 with
    ds/dτ = 15/8, so |v| ≤ 15 |q_end − q_start| / (8 duration).
    """
    if t.kind == "sines":
        c = np.broadcast_to(np.asarray(t.center, float), (n,))
        a = np.abs(np.broadcast_to(np.asarray(t.amplitude, float), (n,)))
        w = np.abs(np.broadcast_to(np.asarray(t.omega, float), (n,)))
        return c - a, c + a, a * w
    if t.kind == "quintic":
        q0 = np.asarray(t.q_start, float)
        q1 = np.asarray(t.q_end, float)
        return np.minimum(q0, q1), np.maximum(q0, q1), 15.0 * np.abs(q1 - q0) / (8.0 * t.duration)
    return None, None, None


# --------------------------------------------------------------------------
# validators
# --------------------------------------------------------------------------

class _Where:
    """Names the file, section and key of a value in error messages."""

    def __init__(self, source: str, base: Path, section: str = "", key: str = "", flag: str | None = None):
        self.source, self.base, self.section, self.key, self.flag = source, base, section, key, flag

    def at(self, section, key):
        return _Where(self.source, self.base, section, key, self.flag)

    def example(self, literal: str) -> str:
        """'e.g. key = literal' (a file), or 'e.g. --flag value' for a value set by a flag."""
        if self.flag:
            return f"e.g. {self.flag} {literal.strip('[]').replace(', ', ',').replace(chr(34), '')}"
        return f"e.g. {self.key} = {literal}"

    def fail(self, section, key, problem, hint=""):
        where = f"[{section}] {key}" if section else key
        if self.flag and key == self.key:
            where = f"{self.flag} ([{section}] {key})"
        raise ConfigError(f"{self.source}: {where}: {problem}" + (f" ({hint})" if hint else ""))

    def bad(self, problem, hint=""):
        self.fail(self.section, self.key, problem, hint)


_suggest = suggest
_fmt = fmt_value


def _adapt(check):
    """A value check of :mod:`ctpdc.synthesis.options` as a config validator (v, where) -> value:
    its failure names the file, section and key, the example written as ``key = value``."""
    def validate(v, w):
        try:
            return check(v)
        except BadValue as exc:
            w.bad(exc.problem, exc.hint or (w.example(exc.example) if exc.example is not None else ""))
    validate.what, validate.unit = _describe(check)
    return validate


def _describe(check) -> tuple:
    """(type, unit) of a value check of :mod:`ctpdc.synthesis.options`, for :func:`config_keys`."""
    inner = check.check if isinstance(check, Maybe) else check
    unit = getattr(inner, "unit", "")
    if isinstance(inner, Choice):
        return "one of " + ", ".join(repr(o) for o in inner.options), unit
    if isinstance(inner, Integer):
        return f"an integer >= {inner.lo}", unit
    if isinstance(inner, Flag):
        return "true or false", unit
    what = getattr(inner, "what", "value")
    return (what.replace(f" [{unit}]", "") if unit else what), unit


def _real(lo=None, hi=None, strict_lo=False, unit="", example="1.0"):
    return _adapt(Real(lo, hi, strict_lo=strict_lo, unit=unit, example=example))


def _int(lo=0, example="1"):
    return _adapt(Integer(lo, example))


_bool = _adapt(Flag())


def _text(v, w):
    if not isinstance(v, str):
        w.bad(f"must be a string, got {_fmt(v)}")
    return v


def _choice(*options, upper=False):
    return _adapt(Choice(options, upper=upper))


def _vector(length=None, positive=False, nonneg=False, scalar_ok=False, unit="", example="[0.0, 0.0]"):
    return _adapt(Vector(length, positive=positive, nonneg=nonneg, scalar_ok=scalar_ok, unit=unit, example=example))


def _pairs(v, w):
    if not isinstance(v, (list, tuple)) or not v:
        w.bad(f"must be a list of [lower, upper] pairs, got {_fmt(v)}", f"e.g. {w.key} = [[-3.14, 3.14], [-2.0, 2.0]]")
    out = []
    for i, p in enumerate(v):
        ok = isinstance(p, (list, tuple)) and len(p) == 2 and all(
            not isinstance(x, bool) and isinstance(x, (int, float)) and math.isfinite(float(x)) for x in p)
        if not ok or not float(p[0]) < float(p[1]):
            w.bad(f"entry {i + 1} must be [lower, upper] with finite lower < upper, got {_fmt(p)}",
                  f"e.g. {w.key} = [[-3.14, 3.14], ...]")
        out.append((float(p[0]), float(p[1])))
    return tuple(out)


def _range(v, w):
    x = _vector(2, example="[-3.141592653589793, 3.141592653589793]")(v, w)
    if not x[0] < x[1]:
        w.bad(f"needs lower < upper, got {_fmt(list(v))}", f"e.g. {w.key} = [-3.141592653589793, 3.141592653589793]")
    return x


def _names(v, w):
    if not isinstance(v, (list, tuple)) or not all(isinstance(x, str) and x for x in v):
        w.bad(f"must be a list of names, got {_fmt(v)}", f'e.g. {w.key} = ["gripper"]')
    if len(set(v)) != len(v):
        w.bad("names repeat", "list each once")
    return tuple(v)


def _lock(v, w):
    if isinstance(v, dict):
        out = []
        for k, x in v.items():
            if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(float(x)):
                w.bad(f"joint {k!r}: the lock value must be a finite number [rad or m], got {_fmt(x)}",
                      f'e.g. {w.key} = {{ {k} = 0.0 }}')
            out.append((str(k), float(x)))
        return tuple(sorted(out))
    return _names(v, w)


def _allow(v, w):
    from .robot.urdf import ALLOW

    names = _names(v, w)
    for x in names:
        if x not in ALLOW:
            w.bad(f"unknown override {x!r}", _suggest(x, ALLOW))
    return names


def _path(v, w):
    s = _text(v, w)
    if not s.strip():
        w.bad("must be a non-empty path")
    p = Path(s).expanduser()
    return str(p if p.is_absolute() else (w.base / p))


def _opt_text(v, w):
    s = _text(v, w)
    if not s.strip():
        w.bad("must not be empty")
    return s


def _saturation(v, w):
    if isinstance(v, bool):
        return "effort_limits" if v else None
    if isinstance(v, str):
        return _choice("none", "effort_limits")(v, w) if v != "none" else None
    return _vector(positive=True, scalar_ok=True, unit="N·m or N", example="[87.0, 87.0]")(v, w)


def _noise_shorthand(v, w):
    return _choice("none", "paper", "gaussian")(v, w)


class Key(NamedTuple):
    """One key of the schema: its value check ``check(value, where) -> value``, its meaning,
    and what the value is (``type``) and its ``unit`` (both default to the check's own)."""

    check: Callable
    doc: str
    type: str = ""
    unit: str = ""

    def __call__(self, v, w):
        return self.check(v, w)

    @property
    def what(self) -> str:
        """The value's type, e.g. 'a finite number >= 0' (without the unit)."""
        return self.type or getattr(self.check, "what", "") or "value"

    @property
    def units(self) -> str:
        return self.unit or getattr(self.check, "unit", "")


_K = Key
_VEC_Q = dict(unit="rad or m")
_VEC_V = dict(unit="rad/s or m/s")

_TRAJECTORY = {
    "kind": _K(_choice("paper", "sines", "quintic"), "desired trajectory: 'paper' (DESIGN.md §8, n = 2), "
               "'sines' (center + amplitude sin(omega t + phase)), 'quintic' (rest to rest q_start -> q_end)"),
    "center": _K(_vector(scalar_ok=True, example="[0.0, 0.5]", **_VEC_Q), "sines: center per joint"),
    "amplitude": _K(_vector(scalar_ok=True, nonneg=True, example="[0.5, 0.3]", **_VEC_Q), "sines: amplitude per joint"),
    "omega": _K(_vector(scalar_ok=True, nonneg=True, unit="rad/s", example="[1.0, 1.5]"),
                "sines: angular frequency per joint"),
    "phase": _K(_vector(scalar_ok=True, unit="rad", example="[0.0, 1.57]"), "sines: phase per joint"),
    "q_start": _K(_vector(example="[0.0, 0.0]", **_VEC_Q), "quintic: start position"),
    "q_end": _K(_vector(example="[0.5, -0.5]", **_VEC_Q), "quintic: end position"),
    "duration": _K(_real(0, strict_lo=True, unit="s", example="4.0"), "quintic: time from q_start to q_end"),
    "back_and_forth": _K(_bool, "quintic: return to q_start after reaching q_end"),
}

_NOISE = {
    "kind": _K(_choice("none", "paper", "gaussian"), "measurement noise on [q; v]: 'none', 'paper' (eq. 18), "
               "'gaussian' (standard deviation level)"),
    "level": _K(_vector(scalar_ok=True, nonneg=True, example="0.01"), "gaussian: standard deviation, "
                "one number or 2n values ([q; v])", unit="rad or m, rad/s or m/s"),
    "seed": _K(_int(0, "0"), "seed of the noise"),
    "start": _K(_real(0, unit="s", example="4.0"), "time the noise starts"),
}

_DRIVE_UNITS = {"armature": "kg·m² or kg", "damping": "N·m·s/rad or N·s/m", "coulomb_friction": "N·m or N"}
_DRIVE_DOCS = {"armature": "reflected rotor inertia added to M(q)'s diagonal (overrides drake:rotor_inertia "
               "x drake:gear_ratio²)",
               "damping": "viscous joint friction, part of N (overrides <dynamics damping>)",
               "coulomb_friction": "Coulomb joint friction, in the plant only: the certificate does not cover it "
               "(overrides <dynamics friction>)"}

_SCHEMA = {
    "schema": _K(_int(1, "1"), "config schema version this file is written for"),
    "name": _K(_text, "the scenario's name", "text"),
    "description": _K(_text, "one line about the scenario", "text"),
    "robot": {
        "name": _K(_opt_text, "built-in robot (see ctpdc robots); give name or urdf", "text"),
        "urdf": _K(_path, "URDF file, relative to the config's folder; give name or urdf", "path"),
        "lock": _K(_lock, "joints held fixed: a list of names (at 0 clipped into the limits), or a table "
                   "name = value", "list of names, or table name = value", "rad or m"),
        "position_limits": _K(_pairs, "position limits overriding the file's, one pair per joint",
                              "list of [lower, upper] pairs", "rad or m"),
        "velocity_limits": _K(_vector(positive=True, example="[2.0, 2.0]", **_VEC_V),
                              "|v| limits overriding the file's, one per joint"),
        "gravity": _K(_vector(3, unit="m/s^2", example="[0.0, 0.0, -9.81]"), "gravity vector in the world frame"),
        "allow": _K(_allow, "URDF-gate overrides (ctpdc.robot.urdf.ALLOW), e.g. missing_limits, massless_links, "
                    "point_masses", "list of names"),
        "continuous_range": _K(_range, "range given to continuous joints", "[lower, upper]", "rad"),
        **{k: _K(_vector(scalar_ok=True, nonneg=True, unit=_DRIVE_UNITS[k], example="0.1"), _DRIVE_DOCS[k])
           for k in ("armature", "damping", "coulomb_friction")},
    },
    "domain": {
        "kind": _K(_choice("box", "tube", "path"), "domain Ω: 'box' (the limits, with the overrides below), 'tube' "
                   "(|e| <= e_max, |ė| <= edot_max around the trajectory's range) or 'path' (the same around the "
                   "trajectory itself: the desired signals on it; a payload design's disturbance bound needs that)"),
        "q_lower": _K(_vector(example="[-3.14, -3.14]", **_VEC_Q), "lower position bound of the box per joint"),
        "q_upper": _K(_vector(example="[3.14, 3.14]", **_VEC_Q), "upper position bound of the box per joint"),
        "v_lower": _K(_vector(example="[-5.0, -5.0]", **_VEC_V), "lower velocity bound of the box per joint"),
        "v_upper": _K(_vector(example="[5.0, 5.0]", **_VEC_V), "upper velocity bound of the box per joint"),
        "e_max": _K(_vector(positive=True, scalar_ok=True, example="0.5", **_VEC_Q), "tube: largest |e| per joint"),
        "edot_max": _K(_vector(positive=True, scalar_ok=True, example="2.0", **_VEC_V),
                       "tube: largest |ė| per joint"),
    },
    "bounds": {
        "samples": _K(_int(1, "100000"), "random states of the sector-bound search"),
        "seed": _K(_int(0, "0"), "seed of the sector-bound search"),
        "margin": _K(_real(0, unit="fraction of each span", example="0.05"), "safety margin added to each bound"),
        "validate": _K(_int(0, "100000"), "held-out states that check the bounds"),
    },
    "design": {
        **{o.name: _K(_adapt(o.check), o.doc, unit=o.unit) for o in option_specs() if o.config},
        "q0": _K(_vector(example="[1.0, 1.0]", **_VEC_Q), "initial position giving e0 with q_d(0) "
                 "(instead of e0; with v0)"),
        "v0": _K(_vector(example="[4.0, 4.0]", **_VEC_V), "initial velocity giving e0 with v_d(0) (with q0)"),
    },
    "verify": {
        "samples": _K(_int(1, "100000"), "random states of the verification on the true closed loop"),
        "seed": _K(_int(0, "1"), "seed of the verification"),
        "adversarial": _K(_bool, "also search for the worst state from the worst samples"),
    },
    "simulate": {
        "t_final": _K(_real(0, strict_lo=True, unit="s", example="10.0"), "simulated time"),
        "dt": _K(_real(0, strict_lo=True, unit="s", example="0.0001"), "plant RK4 step"),
        "control_rate": _K(_real(0, strict_lo=True, unit="Hz", example="1000.0"),
                           "controller rate (torque held between updates); 1/control_rate a multiple of dt"),
        "q0": _K(_vector(example="[1.0, 1.0]", **_VEC_Q), "initial position (with v0)"),
        "v0": _K(_vector(example="[4.0, 4.0]", **_VEC_V), "initial velocity (with q0)"),
        "initial_error": _K(_vector(scalar_ok=True, example="0.05", **_VEC_Q),
                            "without q0, v0: start at q(0) = q_d(0) - initial_error, v(0) = v_d(0)"),
        "mismatch": _K(_real(0, strict_lo=True, unit="", example="1.2"),
                       "scale of the plant's masses and inertias (1 = the controller's model)", unit="1"),
        "payload": _K(_real(0, unit="kg", example="1.5"), "point mass the plant carries at the design's payload "
                      "link and com (its flange and origin if it has none); 0: none", unit="kg"),
        "saturation": _K(_saturation, "torque limits: true (the URDF's effort limits), false, or one bound per "
                         "joint", "true, false, or a list of positive numbers", "N·m or N"),
        "trajectory": _TRAJECTORY,
        "noise": _NOISE,
    },
    "bench": {
        "alpha": _K(_real(0, unit="1/s", example="0.5"), "the benchmark's alpha for this robot (None: [design])"),
        "mu": _K(_real(0, strict_lo=True, unit="N·m", example="200.0"), "the benchmark's mu (None: [design])"),
        "timeout": _K(_real(0, strict_lo=True, unit="s", example="600.0"), "time allowed per robot"),
    },
    "run": {
        "out": _K(_path, "output path", "path"),
        "quiet": _K(_bool, "no progress output"),
        "n_jobs": _K(_int(1, "2"), "parallel workers (default: all cores)"),
        "scheduler": _K(_opt_text, "Dask scheduler address, e.g. tcp://host:8786", "text"),
    },
}


class ConfigKey(NamedTuple):
    """One config key as :func:`config_keys` lists it: section ('' top level, 'simulate.noise', ...),
    key, what the value is, its default (None: not set), unit and meaning."""

    section: str
    key: str
    type: str
    default: object
    unit: str
    doc: str


def _defaults() -> dict:
    """{section: {key: default}} from the dataclasses (the one place the defaults are written)."""
    def of(cls):
        out = {}
        for f in fields(cls):
            if f.default is not dataclasses.MISSING:
                out[f.name] = f.default
        return out

    simulate = of(SimulateConfig)
    simulate["saturation"] = simulate["saturation"] == "effort_limits"  # as a file writes it: true
    return {"": {"schema": SCHEMA, "name": "", "description": ""}, "robot": of(RobotConfig),
            "domain": of(DomainConfig), "bounds": of(BoundsConfig), "design": of(DesignConfig),
            "verify": of(VerifyConfig), "simulate": simulate, "simulate.trajectory": of(TrajectoryConfig),
            "simulate.noise": of(NoiseConfig), "bench": of(BenchConfig), "run": of(RunConfig)}


def config_keys() -> list:
    """Every key of the config schema, in the schema's order, as :class:`ConfigKey`."""
    defaults = _defaults()
    out = []

    def walk(schema, section):
        subs = []
        for key, k in schema.items():
            if isinstance(k, dict):
                subs.append((k, f"{section}.{key}" if section else key))
                continue
            out.append(ConfigKey(section, key, k.what, defaults.get(section, {}).get(key), k.units, k.doc))
        for sub, name in subs:
            walk(sub, name)

    walk(_SCHEMA, "")
    return out


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return str(v).lower()
    if isinstance(v, str):
        return f'"{v}"'
    if isinstance(v, (tuple, list)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return repr(v) if isinstance(v, float) else str(v)


def example_config() -> str:
    """A TOML file listing every key, commented out at its default, with its meaning, type and unit.

    Keys without a default (None) are shown as ``# key =`` with their type; the file parses as
    it is (every key commented) and each line can be uncommented and edited.
    """
    lines = [f"# ctpdc scenario config (schema {SCHEMA}): every key, at its default. Uncomment to change;",
             "# command-line flags override the file. Units: rad or m, rad/s or m/s, s, Hz, N·m or N.",
             "# [robot] needs name (a built-in robot) or urdf (a file). Each key: its meaning; type [unit];",
             "# then the key at its default ('...': no default, not set)."]
    section = ""
    for k in config_keys():
        if k.section != section:
            section = k.section
            lines += ["", f"[{section}]"]
        unit = f" [{k.unit}]" if k.unit else ""
        lines.append(f"# {k.doc}; {k.type}{unit}")
        value = "..." if k.default is None else _toml_value(k.default)
        lines.append(f"schema = {SCHEMA}" if k.key == "schema" and not k.section else f"# {k.key} = {value}")
    return "\n".join(lines) + "\n"


def _leaf_keys(schema) -> list:
    return list(schema)


def _validate(data: dict, schema: dict, where: _Where, section: str = "") -> dict:
    out = {}
    for key, value in data.items():
        check = schema.get(key)
        if check is None:
            kind = "section" if isinstance(value, dict) else "key"
            where.fail(section, key, f"unknown {kind}", _suggest(key, schema))
        if isinstance(check, dict):
            if key == "noise" and isinstance(value, str):  # shorthand: noise = "paper"
                out[key] = {"kind": _noise_shorthand(value, where.at(section, key))}
                continue
            if not isinstance(value, dict):
                where.fail(section, key, f"must be a table [{(section + '.') if section else ''}{key}], got {_fmt(value)}")
            out[key] = _validate(value, check, where, f"{section}.{key}" if section else key)
        else:
            out[key] = check(value, where.at(section, key))
    return out


# --------------------------------------------------------------------------
# building the dataclasses, cross-field checks
# --------------------------------------------------------------------------

def _build(raw: dict, source: str) -> Config:
    def fail(section, key, problem, hint=""):
        _Where(source, Path.cwd()).fail(section, key, problem, hint)

    if raw.get("schema", SCHEMA) != SCHEMA:
        fail("", "schema", f"this ctpdc reads schema {SCHEMA}, the file has {raw['schema']}",
             f"write schema = {SCHEMA} and check the file against the docs")
    r = dict(raw.get("robot", {}))
    if "robot" not in raw:
        fail("", "robot", "missing section", "add [robot] with name = \"rr\" or urdf = \"path/to/robot.urdf\"")
    if ("name" in r) == ("urdf" in r):
        fail("robot", "name", "give exactly one of name (a built-in robot) and urdf (a file)",
             "e.g. name = \"rr\"" if "name" not in r else "remove one of them")
    if "name" in r:
        from .robot.registry import builtin_robots

        if r["name"] not in builtin_robots():
            fail("robot", "name", f"unknown built-in robot {r['name']!r}",
                 _suggest(r["name"], builtin_robots()) + "; or give urdf = \"path/to/robot.urdf\"")
    robot = RobotConfig(**r)
    d = raw.get("domain", {})
    domain = DomainConfig(**d)
    if domain.kind in ("tube", "path") and (domain.e_max is None or domain.edot_max is None):
        fail("domain", "e_max" if domain.e_max is None else "edot_max",
             f"a {domain.kind} domain needs e_max and edot_max", "e.g. e_max = 0.5, edot_max = 2.0")
    if domain.kind == "box":
        for k in ("e_max", "edot_max"):
            if getattr(domain, k) is not None:
                fail("domain", k, "only used by a tube domain", "set kind = \"tube\" or remove it")
    for lo_k, hi_k in (("q_lower", "q_upper"), ("v_lower", "v_upper")):
        lo, hi = getattr(domain, lo_k), getattr(domain, hi_k)
        if lo is not None and hi is not None:
            if len(lo) != len(hi):
                fail("domain", hi_k, f"has {len(hi)} values, {lo_k} has {len(lo)}", "give one per joint in both")
            bad = [i for i, (a, b) in enumerate(zip(lo, hi)) if not a < b]
            if bad:
                fail("domain", hi_k, f"entry {bad[0] + 1}: {lo_k} {lo[bad[0]]:g} >= {hi_k} {hi[bad[0]]:g}",
                     f"need {lo_k} < {hi_k}")
    bounds = BoundsConfig(**raw.get("bounds", {}))
    de = raw.get("design", {})
    try:
        design = DesignConfig(**de)
    except OptionError as exc:
        fail("design", exc.option, exc.problem, exc.fix("toml"))
    sim_raw = dict(raw.get("simulate", {}))
    traj = TrajectoryConfig(**sim_raw.pop("trajectory", {}))
    noise = NoiseConfig(**sim_raw.pop("noise", {}))
    simulate = SimulateConfig(trajectory=traj, noise=noise, **sim_raw)
    if design.e0 is not None and (design.q0 is not None or design.v0 is not None):
        fail("design", "e0", "give either e0 or the initial state q0, v0, not both", "remove one")
    if (design.q0 is None) != (design.v0 is None):
        fail("design", "v0" if design.v0 is None else "q0", "q0 and v0 go together", "give both")
    if (simulate.q0 is None) != (simulate.v0 is None):
        fail("simulate", "v0" if simulate.v0 is None else "q0", "q0 and v0 go together", "give both")
    has_e0 = design.e0 is not None or design.q0 is not None or simulate.q0 is not None
    if (design.mu is not None or design.objective == "min_mu") and not has_e0:
        fail("design", "mu" if design.mu is not None else "objective",
             "an input bound needs the initial error: give e0, or q0 and v0 (in [design] or [simulate])",
             "the bound holds on the ellipsoid through e0 (paper eq. 17)")
    if design.formulation == "paper" and design.inertia is None:  # a config states the inertia for 'paper'
        fail("design", "formulation", "'paper' is Theorem 1 as printed, which ignores M(q)",
             "set inertia = \"ignore\", or formulation = \"vertex\" for the descriptor design")
    if simulate.dt >= simulate.t_final:
        fail("simulate", "dt", f"step {simulate.dt:g} s is not smaller than t_final {simulate.t_final:g} s",
             "e.g. dt = 0.0001")
    if 1.0 / simulate.control_rate < simulate.dt * (1 - 1e-9):
        fail("simulate", "control_rate", f"{simulate.control_rate:g} Hz is faster than the plant step dt = "
             f"{simulate.dt:g} s", "lower control_rate or dt")
    tk = "simulate.trajectory"
    need = {"sines": ("center", "amplitude", "omega"), "quintic": ("q_start", "q_end", "duration"), "paper": ()}[traj.kind]
    for k in need:
        if getattr(traj, k) is None:
            fail(tk, k, f"kind = {traj.kind!r} needs {k}", f"give {', '.join(need)}")
    given = {k for k in _TRAJECTORY if k in raw.get("simulate", {}).get("trajectory", {})} - {"kind"}
    allowed = {"sines": {"center", "amplitude", "omega", "phase"},
               "quintic": {"q_start", "q_end", "duration", "back_and_forth"}, "paper": set()}[traj.kind]
    extra = sorted(given - allowed)
    if extra:
        fail(tk, extra[0], f"not a parameter of kind = {traj.kind!r}",
             f"its parameters: {', '.join(sorted(allowed)) or 'none'}")
    if traj.kind == "quintic" and len(traj.q_start) != len(traj.q_end):
        fail(tk, "q_end", f"has {len(traj.q_end)} values, q_start has {len(traj.q_start)}", "one per joint in both")
    if noise.kind == "gaussian" and noise.level is None:
        fail("simulate.noise", "level", "gaussian noise needs its standard deviation", "e.g. level = 0.01")
    if noise.kind != "gaussian" and noise.level is not None:
        fail("simulate.noise", "level", f"only used by kind = 'gaussian' (kind is {noise.kind!r})", "remove it")
    bench = BenchConfig(**raw.get("bench", {}))
    run = RunConfig(**raw.get("run", {}))
    return Config(robot=robot, domain=domain, bounds=bounds, design=design, verify=VerifyConfig(**raw.get("verify", {})),
                  simulate=simulate, bench=bench, run=run, name=raw.get("name", ""),
                  description=raw.get("description", ""), source=source, raw=_deep_copy(raw))


def _deep_copy(d):
    return {k: _deep_copy(v) if isinstance(v, dict) else v for k, v in d.items()}


def _flatten(d, prefix, out):
    if not isinstance(d, dict):
        raise ConfigError(f"command line: overrides must be a dict of option -> value, got {type(d).__name__}")
    for k, v in d.items():
        key = f"{prefix}.{k}" if prefix else str(k)
        if isinstance(v, dict) and key not in ("robot.lock",):
            _flatten(v, key, out)
        else:
            out[key] = v


# --------------------------------------------------------------------------
# loading
# --------------------------------------------------------------------------

def _read_text(path: Path) -> str:
    where = str(path)
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise ConfigError(f"{where}: no such config file (check the path; built-in configs: "
                          f"{', '.join(builtin_configs())})") from None
    except OSError as exc:
        raise ConfigError(f"{where}: cannot read the config file ({exc.strerror or exc})") from None
    if not stat.S_ISREG(st.st_mode):
        raise ConfigError(f"{where}: not a regular file (give the path of a .toml config)")
    if st.st_size > MAX_CONFIG_BYTES:
        raise ConfigError(f"{where}: {st.st_size} bytes, more than the {MAX_CONFIG_BYTES} accepted for a config")
    fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0))
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            raise ConfigError(f"{where}: not a regular file (give the path of a .toml config)")
        data = os.read(fd, MAX_CONFIG_BYTES + 1)
    finally:
        os.close(fd)
    if len(data) > MAX_CONFIG_BYTES:
        raise ConfigError(f"{where}: more than the {MAX_CONFIG_BYTES} bytes accepted for a config")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{where}: not valid UTF-8 at byte {exc.start} (save the file as UTF-8)") from None


def parse_config(text: str, *, source: str = "<string>", base: str | os.PathLike | None = None) -> Config:
    """Validate TOML ``text`` into a :class:`Config`; relative paths are taken from ``base`` (default: cwd)."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{source}: not valid TOML: {str(exc).splitlines()[0]} (fix the syntax)") from None
    raw = _validate(data, _SCHEMA, _Where(source, Path(base) if base is not None else Path.cwd()))
    return _build(raw, source)


def load_config(path) -> Config:
    """Read and validate the TOML config at ``path`` (:class:`ConfigError` on any problem)."""
    path = Path(path)
    return parse_config(_read_text(path), source=str(path), base=path.parent.resolve())


def builtin_configs() -> dict:
    """Built-in scenario configs by name (file stem) → path."""
    from .robot.registry import data_dir

    folder = data_dir("ctpdc.configs", "configs")  # also from a source checkout
    out = {}
    for entry in sorted(folder.iterdir(), key=lambda e: e.name):
        if entry.name.endswith(".toml"):
            out[entry.name[:-5]] = Path(str(entry))
    return out

