"""The options of a design, in one place: :class:`DesignOptions`.

Each field of :class:`DesignOptions` carries its default, its unit, a one-line meaning and
the check of its value (field metadata, read by :func:`option_specs`); the checks and the
rules that tie options together run once, in ``__post_init__``. Every front end derives from
this one description:

- :func:`ctpdc.design` and :func:`~ctpdc.synthesis.lmi.build_problem` take ``options=`` and
  any field as a keyword (the keyword wins); an unknown keyword is an error that lists the
  valid names. The keywords are collected as ``**changes`` and turned into a
  :class:`DesignOptions` by :meth:`DesignOptions.build`, never passed on, so that a field is
  written once (here) and not again in each signature; :func:`with_option_keywords` gives
  those functions the full signature (``help()``, ``inspect.signature``).
- :mod:`ctpdc.config`: the ``[design]`` table's schema is the fields with ``config=True``,
  checked by the same checks, and its dataclass is :class:`~ctpdc.config.DesignConfig`, a
  subclass that adds the initial state (``q0``, ``v0``);
- :mod:`ctpdc.cli`: a ``--flag`` for each field with ``flag=True``.

So a new option touches this class and the code that uses it, nothing else.

Errors: a bad value raises :class:`OptionError` (an :class:`~ctpdc.errors.InputError`) that
carries the field name, the problem and an example or suggested settings, so each front end
names the option in its own syntax (:meth:`OptionError.render`: ``alpha=0.5`` for the API,
``alpha = 0.5`` in a TOML file, ``--alpha 0.5`` on the command line).

The value checks (:class:`Real`, :class:`Integer`, :class:`Flag`, :class:`Choice`,
:class:`Vector`, :class:`Maybe`) are plain callables ``check(value) -> normalized value``
that raise :class:`BadValue`; :mod:`ctpdc.config` uses them for its other sections too.
"""

from __future__ import annotations

import dataclasses
import difflib
import inspect
import math
from dataclasses import dataclass, field
from typing import Any, Callable, NamedTuple

import numpy as np

from ..errors import InputError, Setting, spell

__all__ = ["DesignOptions", "OptionError", "OptionSpec", "option_specs", "with_option_keywords",
           "BadValue", "Real", "Integer", "Flag", "Choice", "Vector", "Text", "Maybe", "fmt_value", "suggest"]


# --------------------------------------------------------------------------------------------
# value checks
# --------------------------------------------------------------------------------------------
class BadValue(InputError):
    """A value that fails its check: ``problem`` ("must be ..., got ..."), and either a ready
    ``hint`` or an ``example`` literal that the caller renders as ``<name> = <example>``."""

    def __init__(self, problem: str, *, hint: str = "", example: str | None = None):
        self.problem, self.hint, self.example = problem, hint, example
        super().__init__(problem + (f" ({hint})" if hint else ""))


def fmt_value(v) -> str:
    """A value as the messages show it (strings quoted, booleans as true/false)."""
    return repr(v) if isinstance(v, str) else str(v).lower() if isinstance(v, bool) else str(v)


def suggest(word, valid) -> str:
    """'did you mean X? valid: ...' (or just the valid names)."""
    close = difflib.get_close_matches(str(word), list(valid), n=1, cutoff=0.5)
    lst = ", ".join(sorted(valid))
    return f"did you mean {close[0]!r}? valid: {lst}" if close else f"valid: {lst}"


def _number(v, what: str, example: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(float(v)):
        raise BadValue(f"must be {what}, got {fmt_value(v)}", example=example)
    return float(v)


@dataclass(frozen=True)
class Real:
    """A finite real number in [lo, hi] (ends open when ``strict_lo`` / ``strict_hi``) → float."""

    lo: float | None = None
    hi: float | None = None
    strict_lo: bool = False
    strict_hi: bool = False
    unit: str = ""
    example: str = "1.0"

    @property
    def what(self) -> str:
        unit = f" [{self.unit}]" if self.unit else ""
        if self.lo is not None and self.hi is not None:
            return (f"a finite number in {'(' if self.strict_lo else '['}{self.lo:g}, {self.hi:g}"
                    f"{')' if self.strict_hi else ']'}{unit}")
        lo = "" if self.lo is None else f" > {self.lo:g}" if self.strict_lo else f" >= {self.lo:g}"
        hi = "" if self.hi is None else f" < {self.hi:g}" if self.strict_hi else f" <= {self.hi:g}"
        return "a finite number" + lo + hi + unit

    def __call__(self, v) -> float:
        x = _number(v, self.what, self.example)
        if (self.lo is not None and (x < self.lo or (self.strict_lo and x == self.lo))) or \
                (self.hi is not None and (x > self.hi or (self.strict_hi and x == self.hi))):
            raise BadValue(f"must be {self.what}, got {fmt_value(v)}", example=self.example)
        return x


@dataclass(frozen=True)
class Integer:
    """An integer ≥ lo (not a bool) → int."""

    lo: int = 0
    example: str = "1"

    def __call__(self, v) -> int:
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < self.lo:
            raise BadValue(f"must be an integer >= {self.lo}, got {fmt_value(v)}", example=self.example)
        return int(v)


@dataclass(frozen=True)
class Flag:
    """true or false (a bool, not 0/1) → bool."""

    def __call__(self, v) -> bool:
        if not isinstance(v, (bool, np.bool_)):
            raise BadValue(f"must be true or false, got {fmt_value(v)}")
        return bool(v)


@dataclass(frozen=True)
class Choice:
    """One of ``options`` (compared in upper case when ``upper``) → the option."""

    options: tuple
    upper: bool = False

    def __call__(self, v) -> str:
        if isinstance(v, str) and (v.upper() if self.upper else v) in self.options:
            return v.upper() if self.upper else v
        raise BadValue(f"must be one of {', '.join(repr(o) for o in self.options)}, got {fmt_value(v)}",
                       hint=suggest(v, self.options) if isinstance(v, str) else "")


@dataclass(frozen=True)
class Vector:
    """A non-empty list (or 1-D array) of finite numbers, optionally of a fixed length,
    positive or non-negative → tuple of floats; a number alone when ``scalar_ok`` → float."""

    length: int | None = None
    positive: bool = False
    nonneg: bool = False
    scalar_ok: bool = False
    unit: str = ""
    example: str = "[0.0, 0.0]"

    @property
    def what(self) -> str:
        return (("a positive number or " if self.positive else "a number or ") if self.scalar_ok else "") + \
            "a list of " + (f"{self.length} " if self.length else "") + \
            ("positive " if self.positive else "non-negative " if self.nonneg else "") + \
            "finite numbers" + (f" [{self.unit}]" if self.unit else "")

    def __call__(self, v):
        if isinstance(v, np.ndarray) and v.ndim == 1:
            v = v.tolist()
        if self.scalar_ok and not isinstance(v, (list, tuple)):
            x = _number(v, self.what, self.example)
            if (self.positive and x <= 0) or (self.nonneg and x < 0):
                raise BadValue(f"must be {self.what}, got {fmt_value(v)}", example=self.example)
            return x
        if not isinstance(v, (list, tuple)) or not v or (self.length is not None and len(v) != self.length):
            raise BadValue(f"must be {self.what}, got {fmt_value(v)}", example=self.example)
        out = []
        for i, x in enumerate(v):
            if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(float(x)) \
                    or (self.positive and x <= 0) or (self.nonneg and x < 0):
                raise BadValue(f"must be {self.what}; entry {i + 1} is {fmt_value(x)}", example=self.example)
            out.append(float(x))
        return tuple(out)


@dataclass(frozen=True)
class Text:
    """A non-empty string → str."""

    example: str = "'name'"

    def __call__(self, v) -> str:
        if not isinstance(v, str) or not v.strip():
            raise BadValue(f"must be a non-empty string, got {fmt_value(v)}", example=self.example)
        return v


@dataclass(frozen=True)
class Maybe:
    """None, or a value that passes ``check`` (API only: a TOML file has no None)."""

    check: Callable

    def __call__(self, v):
        return None if v is None else self.check(v)


# --------------------------------------------------------------------------------------------
# errors naming the option
# --------------------------------------------------------------------------------------------
class OptionError(InputError):
    """A bad design option or combination of options.

    ``option`` is the field name, ``problem`` what is wrong; the fix is an ``example`` value
    of the option, or ``hint`` with ``{0}``, ``{1}``, ... filled by the ``settings``
    ((name, value) pairs). :meth:`render` writes the message in the caller's syntax; ``str()``
    is the API's (``design option alpha: must be ... (e.g. alpha=0.5)``).
    """

    def __init__(self, option: str, problem: str, *, example: str | None = None, hint: str = "",
                 settings: tuple = ()):
        self.option, self.problem, self.example, self.hint, self.settings = option, problem, example, hint, settings
        super().__init__(self.render("api"))

    def name(self, style: str = "api") -> str:
        """The option as written in ``style``: 'api' and 'toml' ``alpha_max``, 'cli' ``--alpha-max``."""
        return "--" + self.option.replace("_", "-") if style == "cli" else self.option

    def fix(self, style: str = "api") -> str:
        """The hint in ``style`` ('api', 'toml' or 'cli'), '' if none; the settings written by
        :func:`ctpdc.errors.spell` (TOML without the section: the caller names [design])."""
        if self.hint:
            return self.hint.format(*(spell(Setting(k, v), style) for k, v in self.settings))
        if self.example is not None:
            sep = " " if style == "cli" else " = " if style == "toml" else "="
            return f"e.g. {self.name(style)}{sep}{self.example}"
        return ""

    def render(self, style: str = "api") -> str:
        """'design option alpha: ...' (api); 'alpha: ...' (toml: the caller adds file and section);
        '--alpha: ...' (cli)."""
        head = f"design option {self.option}" if style == "api" else self.name(style)
        fix = self.fix(style)
        return f"{head}: {self.problem}" + (f" ({fix})" if fix else "")


# --------------------------------------------------------------------------------------------
# the options
# --------------------------------------------------------------------------------------------
def option(default, check: Callable, doc: str, *, unit: str = "", config: bool = True, flag: bool = False):
    """A :class:`DesignOptions` field: ``doc`` one line; ``config``: a key of the config's
    [design] table; ``flag``: a ``ctpdc design --flag``."""
    return field(default=default, metadata={"check": check, "doc": doc, "unit": unit, "config": config,
                                            "flag": flag})


FORMULATIONS = ("auto", "paper", "vertex", "cube")
INERTIAS = ("descriptor", "ignore", "scheduled")
LAWS = ("torque", "acceleration")
MASSES = ("auto", "polytope", "ball")
OBJECTIVES = ("feasibility", "min_mu", "max_alpha", "min_bound", "min_gain")
SOLVERS = ("CLARABEL", "SCS")
#: Default noise scales of objective 'min_gain' [rad, rad/s]: the standard deviations of the paper's
#: eq. 18 on its first joint, δq = 0.05 r and δv = sin(6πt) + r with r uniform in [−1, 1]:
#: 0.05/√3 and √(1/2 + 1/3).
GAIN_NOISE_Q = 0.05 / math.sqrt(3.0)
GAIN_NOISE_V = math.sqrt(0.5 + 1.0 / 3.0)
DESCRIPTOR_FORMS = ("reduced", "full")


@dataclass(frozen=True)
class DesignOptions:
    """Every option of a design (:func:`ctpdc.design`), validated on construction.

    Rules between options: ``formulation='paper'`` (Theorem 1 as printed) ignores M(q), so
    it takes ``inertia='ignore'`` (the default for it); an input bound ``mu``, the
    objective 'min_mu' and ``roa`` need the initial error ``e0`` (the bound holds on the
    ellipsoid through e0, paper eq. 17). Sign convention: e0 = [q_d(0) − q(0); v_d(0) − v(0)].

    The law: ``law='torque'`` is the paper's (inertia 'descriptor' or 'ignore');
    ``law='acceleration'`` (the default: it wins ``ctpdc bench`` at the arms' rates; DESIGN.md §9)
    makes the error loop d/dt ē = (A(θ) + B F(θ)) ē exactly, with θ the entries of −M(q)⁻¹N1,
    −M(q)⁻¹N2, so its certificate needs no model of M(q): its inertia is 'scheduled' (the only
    value it takes), and formulation 'paper' is not for it. A ``rate`` [Hz] adds the disk |λ| < speed · rate for every frozen
    closed-loop eigenvalue and cond(X) ≤ ``condition``; it needs an explicit loop (law
    'acceleration', or inertia 'ignore'), not the descriptor form.

    The objective 'min_gain' (:mod:`.lmi`, :func:`~ctpdc.synthesis.lmi.build_problem`) keeps the
    decay α (and the rate's disk and conditioning) as constraints and minimizes a certified bound
    γ on E‖R^½ F(θ) n‖², n a measurement noise [δq; δv] of standard deviations ``gain_noise_q``,
    ``gain_noise_v`` (R: M(q)² for the torque noise with ``gain_torque``), averaged over the
    domain's sampled states (or its worst case over the θ box with ``gain_worst_case``): "as fast
    as asked, with the smallest gains the noise sees".
    """

    law: str = option("acceleration", Choice(LAWS), flag=True, doc=(
        "outer-loop law: 'torque' tau = M a_d - F e + N(q_d, v_d) (the paper's: u is a torque), "
        "'acceleration' tau = M(q) (a_d - F e) + N(q_d, v_d) (DESIGN.md §9: gains in 1/s², 1/s)"))
    formulation: str = option("auto", Choice(FORMULATIONS), flag=True, doc=(
        "LMIs: 'auto' (vertex while 2^(p + r) <= 1024, else cube), 'paper' (Theorem 1's 3^p classes), "
        "'vertex' (2^p vertex LMIs), 'cube' (affine gain, matrix cube, 2p + 1 LMIs)"))
    inertia: str | None = option(None, Maybe(Choice(INERTIAS)), flag=True, doc=(
        "law 'torque': 'descriptor' (the certificate includes M(q)) or 'ignore' (Theorem 1 as printed); "
        "law 'acceleration': 'scheduled' (M(q)^-1 is inside theta: no model of M(q)); "
        "None: descriptor (ignore for formulation 'paper'), scheduled for law 'acceleration'"))
    mass: str = option("auto", Choice(MASSES), flag=True, doc=(
        "descriptor model of M(q): 'polytope' (boxed entries; needs PD vertices), 'ball' (norm ball, any arm), "
        "'auto' (the polytope when its vertices are PD)"))
    alpha: float = option(0.5, Real(0, unit="1/s", example="0.5"), unit="1/s", flag=True, doc=(
        "decay rate: dV/dt <= -2 alpha V; for objective 'max_alpha' the starting guess"))
    mu: float | None = option(None, Maybe(Real(0, strict_lo=True, unit="N·m", example="200.0")), unit="N·m",
                              flag=True, doc="input bound |u| <= mu on the ellipsoid through e0; None: no bound")
    e0: tuple | None = option(None, Maybe(Vector(example="[-1.0, -1.2121, -2.7268, -2.2272]")),
                              unit="rad or m, rad/s or m/s", doc=(
        "(2n,) initial error [q_d(0) - q(0); v_d(0) - v(0)] of the input bound"))
    rate: float | None = option(None, Maybe(Real(0, strict_lo=True, unit="Hz", example="1000.0")), unit="Hz",
                                flag=True, doc=(
        "control rate the design is made for: every frozen closed-loop eigenvalue gets |lambda| T <= speed "
        "(T = 1/rate) and cond(X) <= condition; None: continuous time"))
    speed: float = option(0.3, Real(0, 2, strict_lo=True, example="0.3"), unit="1", flag=True, doc=(
        "with a rate: bound kappa on |lambda| T of every frozen closed-loop mode (the disk |lambda| < kappa rate)"))
    condition: float = option(1e3, Real(1, strict_lo=True, example="1000.0"), unit="1", flag=True, doc=(
        "with a rate: bound on the condition number of X = P^-1 (t I / condition <= X <= t I), so that "
        "V = e'Pe also contracts on the held loop"))
    roa: bool = option(False, Flag(), doc=(
        "with e0: the certified ellipsoid through e0 stays inside the domain's error box (X_ii <= b_i^2, "
        "DESIGN.md §9), so the region of attraction contains e0"))
    payload_mass: tuple | None = option(None, Maybe(Vector(length=2, nonneg=True, unit="kg", example="[0.0, 3.0]")),
                                        unit="kg", flag=True, doc=(
        "[lo, hi] mass range of a payload the certificate covers (issue #18; a point mass on payload_link); "
        "None: no payload"))
    payload_link: str | None = option(None, Maybe(Text(example="'panda_link8'")), flag=True, doc=(
        "URDF link carrying the payload; None: the flange (the last joint's child link)"))
    payload_com: tuple | None = option(None, Maybe(Vector(length=3, unit="m", example="[0.0, 0.0, 0.05]")),
                                       unit="m", flag=True,
                                       doc="payload centre of mass in the link frame; None: the origin")
    payload_com_box: tuple | None = option(None, Maybe(Vector(length=3, nonneg=True, unit="m",
                                                              example="[0.02, 0.02, 0.02]")), unit="m", flag=True,
                                           doc=(
        "half-widths of the box around payload_com the centre of mass may be anywhere in; None: zero"))
    payload_model: float | None = option(None, Maybe(Real(0, example="1.0")), unit="kg", flag=True, doc=(
        "payload mass the law's model carries (at payload_link, payload_com); the certificate covers the true "
        "mass anywhere in payload_mass, with the error m - payload_model. A model inside the range shrinks "
        "the error's norm (the middle of G's spread: about a third of the range for Panda's flange); None: 0"))
    inertia_error: float | None = option(None, Maybe(Real(0, 1, strict_hi=True, example="0.2")), unit="1",
                                         flag=True, doc=(
        "relative error rho of every link's inertial parameters (each link scaled by s in [1 - rho, 1 + rho]); "
        "None: the URDF's values are exact"))
    objective: str = option("feasibility", Choice(OBJECTIVES), flag=True, doc=(
        "'feasibility' (the paper), 'min_mu' (smallest mu at alpha), 'max_alpha' (largest alpha at mu; bisection), "
        "'min_bound' (with uncertain inertial parameters: the smallest certified ultimate bound on |e|), "
        "'min_gain' (smallest bound on E|F(theta) n|^2 for measurement noise n of scales gain_noise_q, "
        "gain_noise_v, at alpha: the gains the noise sees)"))
    gain_noise_q: tuple | float = option(GAIN_NOISE_Q, Vector(positive=True, scalar_ok=True, unit="rad or m",
                                                                 example="0.03"), unit="rad or m", doc=(
        "objective 'min_gain': standard deviation of the position measurement noise per joint (a number: every "
        "joint); the default is the paper's eq. 18 (0.05 r, r uniform in [-1, 1]); only its ratio to gain_noise_v "
        "shapes the gains"))
    gain_noise_v: tuple | float = option(GAIN_NOISE_V, Vector(positive=True, scalar_ok=True, unit="rad/s or m/s",
                                                                 example="0.9"), unit="rad/s or m/s", doc=(
        "objective 'min_gain': standard deviation of the velocity measurement noise per joint (a number: every "
        "joint); the default is the paper's eq. 18 on its first joint (sin(6 pi t) + r)"))
    gain_torque: bool = option(True, Flag(), doc=(
        "objective 'min_gain' with law 'acceleration': weigh F n by M(q) (R = the mean of M(q)^2 over the domain), "
        "so the bound is on the torque noise E|M(q) F n|^2 [(N m)^2]; false: on the acceleration F n [(rad/s^2)^2]"))
    gain_worst_case: bool = option(False, Flag(), doc=(
        "objective 'min_gain': bound the worst case over the whole theta box (false: the mean over the domain's "
        "sampled states, which the robot visits; the box's corners make the worst case favour large robust gains "
        "over the cancellation of theta)"))
    gain_directions: int = option(1, Integer(0, "4"), doc=(
        "objective 'min_gain' (the mean): covariance directions of the sampled theta kept exactly; the rest is "
        "bounded by a diagonal (looser). Each kept direction mixes every gain variable and makes the solver's "
        "system denser: more directions, a tighter bound and a slower design"))
    solver: str = option("CLARABEL", Choice(SOLVERS, upper=True), flag=True, doc="conic solver")
    descriptor_form: str = option("reduced", Choice(DESCRIPTOR_FORMS), doc=(
        "descriptor LMIs: 'reduced' (size 3n) or 'full' (size 4n, DESIGN.md §7); both certify the same condition"))
    margin: float = option(1e-5, Real(0, example="1e-05"), unit="scaled units", doc=(
        "strictness margin of the decay LMIs and their cube multipliers ('< 0' is '<= -margin I')"))
    scaling: bool = option(True, Flag(), doc=(
        "scale states and inputs for the solver (results are in robot units either way)"))
    alpha_tol: float = option(1e-2, Real(0, 1, strict_lo=True, strict_hi=True, example="0.01"), doc=(
        "relative tolerance of the alpha bisections"))
    alpha_max: float = option(100.0, Real(0, strict_lo=True, unit="1/s", example="100.0"), unit="1/s", doc=(
        "cap of the alpha bisection (objective 'max_alpha')"))
    diagnose: bool = option(True, Flag(), doc=(
        "on infeasibility, also find the smallest feasible mu at alpha and the largest alpha at mu"))
    samples: int | None = option(None, Maybe(Integer(1, "100000")), config=False, doc=(
        "samples of the sector-bound search when design() computes the bounds (config: [bounds] samples)"))
    seed: int = option(0, Integer(0, "0"), config=False, doc=(
        "seed of the sector bounds and the mass model when design() computes them"))

    def __post_init__(self):
        for f in dataclasses.fields(DesignOptions):
            try:
                value = f.metadata["check"](getattr(self, f.name))
            except BadValue as exc:
                raise OptionError(f.name, exc.problem, example=exc.example, hint=exc.hint) from None
            object.__setattr__(self, f.name, value)
        if self.formulation == "paper" and self.inertia == "descriptor":
            raise OptionError("formulation", "'paper' is Theorem 1 as printed, which ignores M(q)",
                              hint="set {0}, or {1} for the descriptor design",
                              settings=(("inertia", "ignore"), ("formulation", "vertex")))
        self._check_law()
        if self._initial_error_given():
            return
        if self.roa:
            raise OptionError("roa", "the region-of-attraction LMIs need the initial error e0 (the ellipsoid "
                              "through e0 must stay inside the error box)", hint="give e0, or remove roa")
        if self.mu is not None:
            raise OptionError("mu", "an input bound needs the initial error e0: the bound holds on the "
                              "ellipsoid through e0 (paper eq. 17)", hint="give e0, or remove mu")
        if self.objective == "min_mu":
            raise OptionError("objective", "'min_mu' needs the initial error e0: the input bound holds on "
                              "the ellipsoid through e0", hint="give e0")

    def _check_law(self):
        """The rules tying ``law``, ``inertia``, ``formulation`` and ``rate`` together."""
        if self.law == "acceleration":
            if self.inertia not in (None, "scheduled"):
                raise OptionError("inertia", f"{self.inertia!r} is for law 'torque'; the acceleration law's "
                                  "certificate needs no model of M(q) (M(q)^-1 is inside theta)",
                                  hint="set {0} for the paper's law, or remove inertia",
                                  settings=(("law", "torque"),))
            if self.formulation == "paper":
                raise OptionError("formulation", "'paper' is Theorem 1 for the torque law",
                                  hint="set {0}, or use {1} or {2} with law 'acceleration'",
                                  settings=(("law", "torque"), ("formulation", "vertex"), ("formulation", "cube")))
        elif self.inertia == "scheduled":
            raise OptionError("inertia", "'scheduled' (M(q)^-1 inside theta) is the acceleration law's",
                              hint="set {0}, or inertia 'descriptor' / 'ignore' for law 'torque'",
                              settings=(("law", "acceleration"),))
        if self.uncertain_parameters and self.law != "acceleration":
            raise OptionError("payload_mass" if self.payload_mass is not None else "inertia_error",
                              "the certificate for uncertain inertial parameters (DESIGN.md §9, issue #18) is "
                              "posed for the acceleration law", hint="set {0}", settings=(("law", "acceleration"),))
        if self.objective == "min_bound" and not self.uncertain_parameters:
            raise OptionError("objective", "'min_bound' minimizes the ultimate bound on |e| that uncertain inertial "
                              "parameters leave (issue #18); no payload_mass or inertia_error is given",
                              hint="give {0}, or another objective", settings=(("payload_mass", [0.0, 3.0]),))
        if self.payload_mass is not None and self.payload_mass[0] > self.payload_mass[1]:
            raise OptionError("payload_mass", f"must be [lo, hi] with lo <= hi, got {list(self.payload_mass)}",
                              example="[0.0, 3.0]")
        if self.payload_mass is None and (self.payload_link, self.payload_com, self.payload_com_box,
                                          self.payload_model) != (None,) * 4:
            raise OptionError("payload_mass", "payload_link, payload_com, payload_com_box and payload_model describe "
                              "a payload whose mass range is not given", example="[0.0, 3.0]")
        if self.payload_model and self.inertia_error:
            # the model's payload is merged into its link's inertia, so a link scale would scale it too
            raise OptionError("payload_model", "is not combined with inertia_error (the link scales would scale "
                              "the modelled payload as well)", hint="give one of the two")
        if self.rate is not None and self.effective_inertia == "descriptor":
            raise OptionError("rate", "the rate's LMI region is posed for the explicit loops d/dt e = (A + B F) e "
                              "(law 'acceleration', or inertia 'ignore'), not the descriptor form",
                              hint="set {0}", settings=(("law", "acceleration"),))

    def _initial_error_given(self) -> bool:
        """Whether the rules needing e0 are met (a config may give the initial state instead)."""
        return self.e0 is not None

    @property
    def effective_inertia(self) -> str:
        """``inertia``, with None resolved: 'scheduled' for law 'acceleration', 'ignore' for
        formulation 'paper', else 'descriptor'."""
        if self.inertia is not None:
            return self.inertia
        if self.law == "acceleration":
            return "scheduled"
        return "ignore" if self.formulation == "paper" else "descriptor"

    @property
    def uncertain_parameters(self) -> bool:
        """Whether the design covers inertial parameters off their nominal values (a payload range,
        a relative error on the links)."""
        return self.payload_mass is not None or bool(self.inertia_error)

    @property
    def disk_radius(self) -> float | None:
        """The radius r = speed · rate [1/s] of the disk |λ| < r every frozen closed-loop
        eigenvalue must lie in, or None without a rate."""
        return None if self.rate is None else self.speed * self.rate

    @property
    def e0_array(self) -> np.ndarray | None:
        """``e0`` as a (2n,) float array, or None."""
        return None if self.e0 is None else np.asarray(self.e0, float)

    @classmethod
    def build(cls, base: "DesignOptions | None" = None, changes: dict | None = None) -> "DesignOptions":
        """``base`` (default: the defaults) with ``changes`` {field: value}, validated; an unknown
        name is an :class:`OptionError` listing the valid ones. Always a plain DesignOptions."""
        names = [f.name for f in dataclasses.fields(DesignOptions)]
        for key in changes or {}:
            if key not in names:
                raise OptionError(key, "unknown option", hint=suggest(key, names))
        values = {k: getattr(base, k) for k in names} if base is not None else {}
        values.update(changes or {})
        return DesignOptions(**values)

    def to_dict(self) -> dict:
        """JSON-ready {field: value} (e0 as a list); :meth:`from_dict` reads it back."""
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(DesignOptions)}
        d["e0"] = None if self.e0 is None else list(self.e0)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "DesignOptions":
        """The options recorded by :meth:`to_dict` (unknown names are errors)."""
        return cls.build(None, dict(d))


class OptionSpec(NamedTuple):
    """One field of :class:`DesignOptions` as the front ends see it."""

    name: str
    default: Any
    type: str
    unit: str
    doc: str
    check: Callable
    config: bool
    flag: bool


def option_specs() -> list:
    """The fields of :class:`DesignOptions` in order, as :class:`OptionSpec`."""
    return [OptionSpec(f.name, f.default, str(f.type), f.metadata["unit"], f.metadata["doc"], f.metadata["check"],
                       f.metadata["config"], f.metadata["flag"]) for f in dataclasses.fields(DesignOptions)]


def with_option_keywords(base: DesignOptions):
    """Decorator: the function's signature shows every option as a keyword (default from
    ``base``) in place of its ``**changes``; the function collects them with
    :meth:`DesignOptions.build`."""
    def wrap(fn):
        sig = inspect.signature(fn)
        params = [p for p in sig.parameters.values() if p.kind is not inspect.Parameter.VAR_KEYWORD]
        params += [inspect.Parameter(s.name, inspect.Parameter.KEYWORD_ONLY, default=getattr(base, s.name),
                                     annotation=s.type) for s in option_specs()]
        fn.__signature__ = sig.replace(parameters=params)
        return fn
    return wrap
