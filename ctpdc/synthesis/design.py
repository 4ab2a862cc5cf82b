"""The result of the synthesis stage: a frozen :class:`Design`, saved as versioned JSON.

Sign convention: u = F(θ) ē with ē = [q_d − q; v_d − v] (2n,), and the closed loop
d/dt ē = D(q) (A(θ) + B F(θ)) ē, D = diag(I, M(q)⁻¹). The certificate is
V = ēᵀ P ē with V̇ ≤ −2αV (for inertia="descriptor" on the true loop with M(q)
in its convex model; for inertia="ignore", the paper's, only with D = I).

A design file carries its proof: a sha256 digest (:func:`certificate_digest`) over a canonical
form of the certified content (:func:`certified_content`: formulation, inertia, α, μ, e0, X, P,
the gains, the convex model, the mass model, the domain, the multipliers, the bounds' kind, and
the control rate and inner law when the design records them; for uncertain inertial parameters the
:class:`UltimateBound`: the parameter set, the disturbance's d̄, δ, W, V∞ and the bound per joint).
:func:`load_design` recomputes the numpy re-check of the
LMIs (:func:`~ctpdc.synthesis.check.check_certificate`, robot units; with an ultimate bound also
:func:`~ctpdc.synthesis.check.check_ultimate_bound`, the bound from ν and P, and the region of
attraction from P and the domain, which must contain {V ≤ V∞}), checks P = X⁻¹ and the
digest; a file whose numbers no longer satisfy them loads with ``certified`` False and the
one-line reason in ``message`` (and ``integrity``). The digest is integrity, not authenticity:
it catches content changed without re-deriving the certificate (a narrowed bound, which the
LMIs alone cannot see); the re-check is what proves the numbers. Files of the previous
version (no digest) still load and are re-checked.

The message's suggestions are data: ``advice`` (:class:`~ctpdc.errors.Advice`, the message
with its settings as :class:`~ctpdc.errors.Setting`) is stored beside ``message`` and shown in
the reader's syntax by :meth:`Design.message_in` (``summary`` and ``headline`` take the same
style): ``mu=12.5`` for the API, ``[design] mu = 12.5`` for a config file, ``--mu 12.5`` on
the command line. It is not certified content (the digest does not cover it); a file
without it (an earlier ctpdc) shows its message as written.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .._io import atomic_write_text
from ..embedding.convex import ConvexModel
from ..embedding.domain import Domain
from ..embedding.mass import MassBall, MassPolytope
from ..embedding.payload import Disturbance, ParameterSet
from ..errors import Advice, DesignFileError, InputError
from ..scheduling import GainSchedule

__all__ = ["Design", "load_design", "StoredMassModel", "SCHEMA_VERSION", "certified_content", "certificate_digest",
           "UltimateBound", "parameters_text"]

SCHEMA_VERSION = 1
FORMAT = "ctpdc-design"
STATUSES = ("optimal", "optimal_inaccurate", "infeasible", "unknown")


#: The name this module gave a polytope read from a design file; one type now (:class:`MassPolytope`).
StoredMassModel = MassPolytope


def parameters_text(ps: ParameterSet) -> str:
    """The parameter set in words: 'payload 0–3 kg on panda_link8' (with its centre-of-mass box),
    'every link's inertial parameters ±20 %', joined by 'and'; 'the nominal parameters' for neither."""
    parts = []
    if ps.payload is not None:
        pl = ps.payload
        com = "" if not any(pl.com) and not any(pl.com_box) else \
            f" (centre of mass {list(pl.com)} ± {list(pl.com_box)} m)"
        parts.append(f"payload {pl.mass_lo:g}–{pl.mass_hi:g} kg on {pl.link}{com}")
    if ps.relative:
        parts.append(f"every link's inertial parameters ±{100 * ps.relative:g} %")
    return " and ".join(parts) or "the nominal parameters"


@dataclass(frozen=True, eq=False)
class UltimateBound:
    """What a design for uncertain inertial parameters certifies (issue #18): for every parameter in
    ``parameters`` and every state of the domain, V̇ ≤ −2α(V − V∞) on the true loop, V = ēᵀ P ē, so
    {V ≤ V∞} is invariant, every level set above it is entered in finite time, and once inside
    |e_i| ≤ ``bound``_i = √(V∞ (P⁻¹)_ii) [rad | m].

    parameters : the :class:`~ctpdc.embedding.payload.ParameterSet` covered
    disturbance : its :class:`~ctpdc.embedding.payload.Disturbance` over the domain (d̄, δ, W), bounded
        over that same set (``disturbance.parameters == parameters``; the file stores it there only)
    level : V∞ = Σν/(2α) [1]; bound : (n,) the ultimate bound on |e_i|
    roa_level : the largest c with {V ≤ c} inside the domain's error box (the region of attraction),
        None without a certificate; the bound is covered (:attr:`covered`) only when c ≥ V∞: then
        every trajectory starting in {V ≤ c} stays in the domain, where d̄ and δ hold
    """

    parameters: ParameterSet
    disturbance: Disturbance
    level: float
    bound: np.ndarray
    roa_level: float | None = None

    def __post_init__(self):
        if not isinstance(self.disturbance, Disturbance) or self.disturbance.parameters != self.parameters:
            raise InputError("UltimateBound: the disturbance must be a Disturbance bounded over the parameter set "
                             "certified (disturbance.parameters == parameters)")

    @property
    def covered(self) -> bool:
        """The ellipsoid {V ≤ V∞} lies inside the domain's error box (roa_level ≥ level)."""
        return self.roa_level is not None and float(self.roa_level) >= self.level

    def text(self) -> str:
        """'ultimate bound |e_i| ≤ [...] rad for payload 0–3 kg on LINK (V∞ = ..., from the level set c = ...)'."""
        b = ", ".join(f"{x:.3g}" for x in self.bound)
        c = "n/a" if self.roa_level is None else f"{float(self.roa_level):.4g}"
        return (f"ultimate bound |e_i| ≤ [{b}] rad for {parameters_text(self.parameters)} "
                f"(V̇ ≤ −2α(V − V∞), V∞ = {self.level:.4g}; from every ē with ēᵀPē ≤ c = {c})")

    def to_dict(self) -> dict:
        """The file's form: the disturbance by its own ``to_dict`` (the parameter set inside it)."""
        return {"disturbance": self.disturbance.to_dict(), "level": float(self.level), "bound": _jsonable(np.asarray(self.bound, float)),
                "roa_level": None if self.roa_level is None else float(self.roa_level),
                "covered": self.covered}

    @classmethod
    def from_dict(cls, d: dict) -> "UltimateBound":
        roa = d.get("roa_level")
        dist = Disturbance.from_dict(d["disturbance"])
        return cls(dist.parameters, dist, float(d["level"]), np.asarray(d["bound"], float),
                   None if roa is None else float(roa))

    def certified_content(self) -> dict:
        """What the design's digest covers: the parameter set, the disturbance's certified numbers (d̄, δ,
        W, its samples and margin: not the search's record), V∞, the bound and the region's level."""
        dist = self.disturbance.to_dict()
        return {"parameters": self.parameters.to_dict(),
                "disturbance": {k: dist[k] for k in CERTIFIED_DISTURBANCE},
                "level": float(self.level), "bound": _jsonable(np.asarray(self.bound, float)),
                "roa_level": None if self.roa_level is None else float(self.roa_level)}


#: The fields of a :class:`~ctpdc.embedding.payload.Disturbance` the digest covers.
CERTIFIED_DISTURBANCE = ("d_bar", "delta", "weight", "samples", "margin")


@dataclass(frozen=True, eq=False)
class Design:
    """A PDC outer-loop design and its certificate.

    formulation : 'paper' | 'vertex' | 'cube'
    inertia : 'ignore' (paper) | 'descriptor' (certificate includes M(q))
    status : 'optimal' | 'optimal_inaccurate' | 'infeasible' | 'unknown'
    certified : status == 'optimal' and the numpy re-check passed
    alpha : the decay rate α [1/s] the design certifies (V̇ ≤ −2αV)
    mu : input bound ‖u‖ ≤ μ on {ēᵀ P ē ≤ 1} (None: no bound)
    e0 : (2n,) initial error used for the bound, or None
    X : (2n, 2n) = P⁻¹ (descriptor: X1); P : (2n, 2n), V = ēᵀ P ē
    gain_kind : 'vertex' (F (2^p, n, 2n), F(θ) = Σ_j w_j(θ) F_j) |
                'affine' (F (p+1, n, 2n), F(θ) = F[0] + Σ_k θ_k F[k+1])
    multipliers : extra certificate matrices in robot units: 'X3', 'X4' (descriptor, full form;
                  'Y3' (n, 2n), 'Y4' (n, n) for the reduced form), 'eps' (Petersen multipliers
                  ε > 0 of the mass ball: one per vertex LMI, or one for the cube),
                  'T' (cube decay multipliers), 'S' (cube input-bound multipliers), 'U' (cube disk
                  multipliers), 'Z' (m, n, n) and 'Sg' (cube, worst case) of objective 'min_gain' (:mod:`.lmi`)
    check, roa, verification, bounds_info, options : JSON-ready dicts (bounds_info["kind"]: 'proven' |
                  'searched', how the sector bounds were obtained, :mod:`ctpdc.embedding.bounds`)
    build_time, solve_time : [s]
    integrity : how :func:`load_design` established ``certified`` (digest, re-check), or why it did not;
                "" for a design not read from a file
    advice : ``message`` as an :class:`~ctpdc.errors.Advice` (its suggested settings as data), or None;
             used while its API rendering is ``message`` (:meth:`message_in`)
    ultimate : uncertain inertial parameters (issue #18): the certified ultimate bound per joint, the
               parameter set and its disturbance (:class:`UltimateBound`); None otherwise. Its multipliers
               are 'nu' (n,), 'eps_bound' (one per vertex, or one) and 'Tb' (cube)
    """

    formulation: str
    inertia: str
    status: str
    certified: bool
    message: str
    alpha: float
    mu: float | None
    e0: np.ndarray | None
    X: np.ndarray
    P: np.ndarray
    gain_kind: str
    F: np.ndarray
    model: ConvexModel
    mass_model: MassPolytope | MassBall | None
    domain: Domain
    robot: dict
    bounds_info: dict
    check: dict
    roa: dict
    verification: dict | None = None
    solver: str = "CLARABEL"
    build_time: float = 0.0
    solve_time: float = 0.0
    options: dict = field(default_factory=dict)
    multipliers: dict = field(default_factory=dict)
    integrity: str = ""
    advice: Advice | None = None
    ultimate: UltimateBound | None = None

    # -- gains ----------------------------------------------------------------
    @property
    def n(self) -> int:
        return self.model.n

    @property
    def law(self) -> str:
        """The inner law the certificate is for: 'torque' or 'acceleration' (``options["law"]``;
        a file written before the law was recorded: 'acceleration' iff inertia is 'scheduled')."""
        law = (self.options or {}).get("law")
        return str(law) if law else ("acceleration" if self.inertia == "scheduled" else "torque")

    @property
    def rate(self) -> float | None:
        """The control rate [Hz] the design was made for (``options["rate"]``), None: continuous time."""
        rate = (self.options or {}).get("rate")
        return None if rate is None else float(rate)

    @property
    def K(self) -> np.ndarray:
        """The LMI gain variables K = F X, same leading shape as F."""
        return self.F @ self.X

    def gain(self, theta) -> np.ndarray:
        """F(θ), θ (p,) or (..., p) → (n, 2n) or (..., n, 2n); u = F(θ) ē (:mod:`ctpdc.scheduling`)."""
        law = self.__dict__.get("_law")
        if law is None:
            law = GainSchedule(self.gain_kind, self.F, self.model.family)
            object.__setattr__(self, "_law", law)
        return law.gains(theta)

    def message_in(self, style: str = "api") -> str:
        """``message`` with its suggested settings as written in ``style``: 'api' (``mu=12.5``),
        'toml' (``[design] mu = 12.5``) or 'cli' (``--mu 12.5``). ``message`` itself when the design
        has no advice or the message was replaced since (e.g. 'not certified on load: ...')."""
        if self.advice is None or self.advice.render("api") != self.message:
            return self.message
        return self.advice.render(style)

    def with_verification(self, verification: dict) -> "Design":
        """A copy with ``verification`` filled (by :func:`ctpdc.verify`)."""
        return dataclasses.replace(self, verification=verification)

    # -- persistence ----------------------------------------------------------
    def to_dict(self) -> dict:
        ok = np.all(np.isfinite(self.X))
        mm = None
        if isinstance(self.mass_model, MassBall):
            mm = {"kind": "ball", "ball": _jsonable(self.mass_model.to_dict())}
        elif isinstance(self.mass_model, MassPolytope):
            native = _jsonable(self.mass_model.to_dict()) if self.mass_model.searched else None
            mm = {"kind": "polytope", "affine": self.mass_model.affine_dict(), "native": native}
        elif self.mass_model is not None:
            raise InputError(f"Design.mass_model must be a MassPolytope or a MassBall, "
                             f"got {type(self.mass_model).__name__}")
        return {
            "format": FORMAT, "schema_version": SCHEMA_VERSION,
            "formulation": self.formulation, "inertia": self.inertia, "status": self.status,
            "certified": bool(self.certified), "message": self.message, "alpha": float(self.alpha),
            "mu": None if self.mu is None else float(self.mu),
            "e0": None if self.e0 is None else np.asarray(self.e0, float).tolist(),
            "X": self.X.tolist() if ok else None, "P": self.P.tolist() if ok else None,
            "gain_kind": self.gain_kind, "F": self.F.tolist() if ok else None,
            "model": self.model.to_dict(), "mass_model": mm, "domain": self.domain.to_dict(),
            "robot": _jsonable(self.robot), "bounds_info": _jsonable(self.bounds_info),
            "check": _jsonable(self.check), "roa": _jsonable(self.roa),
            "verification": _jsonable(self.verification), "solver": self.solver,
            "build_time": float(self.build_time), "solve_time": float(self.solve_time),
            "options": _jsonable(self.options),
            "multipliers": {k: np.asarray(v, float).tolist() for k, v in self.multipliers.items()} if ok else {},
            "advice": None if self.advice is None else _jsonable(self.advice.to_dict()),
            "ultimate": None if self.ultimate is None else self.ultimate.to_dict(),
            "digest": certificate_digest(self),
        }

    def save(self, path) -> Path:
        """Write the design as JSON (atomically). Returns the path."""
        text = json.dumps(self.to_dict(), allow_nan=False, separators=(",", ":"))
        return atomic_write_text(path, text)

    def summary(self, style: str = "api") -> str:
        """A few lines for people; the message's settings as written in ``style`` (:meth:`message_in`)."""
        short = self._held_short() if self.certified else ""
        cert = (f"certified in continuous time only, NOT at {self.rate:g} Hz ({short})" if short
                else f"certified {self.certified}")
        lines = [f"design: formulation {self.formulation}, inertia {self.inertia}, status {self.status}, {cert}",
                 f"  alpha = {self.alpha:.6g} 1/s, mu = {self.mu if self.mu is None else f'{self.mu:.6g}'}, "
                 f"{self.F.shape[0]} {self.gain_kind} gain matrices, p = {self.model.p}",
                 f"  {self.message_in(style)}"]
        if self.inertia == "descriptor":
            info = (self.options or {}).get("mass_model") or {}
            if isinstance(self.mass_model, MassBall):
                mline = (f"  M(q) model: norm-bounded ball, ‖M0^-½ (M − M0) M0^-½‖ ≤ δ = {self.mass_model.delta:.4g}"
                         f" (κ = {self.mass_model.kappa:.4g})")
            elif self.mass_model is not None:
                mline = f"  M(q) model: polytope, {self.mass_model.r} parameter(s)"
            else:
                mline = "  M(q) model: none"
            if info.get("reason"):
                mline += f"; {info['reason']}"
            lines.append(mline)
        if self.check:
            w = self.check.get("worst")
            lines.append(f"  check: worst eigenvalue {_fmt(w, '.3e')}, passed {self.check.get('passed')}")
        if self.ultimate is not None:
            d = self.ultimate.disturbance
            lines.append(f"  uncertain parameters: {self.ultimate.text()}; disturbance |d| ≤ "
                         f"[{', '.join(f'{x:.4g}' for x in d.d_bar)}] rad/s², ‖W(G − I)W⁻¹‖ ≤ δ = {d.delta:.4g}"
                         + ("" if self.ultimate.covered else "; its ellipsoid leaves the domain's error box"))
        if self.roa:
            inside = self.roa.get("e0_inside")
            lines.append(f"  region of attraction: level c = {_fmt(self.roa.get('level'), '.4g')}, "
                         + ("no e0 given" if inside is None else f"e0 inside: {inside}"))
        return "\n".join(lines)

    def headline(self, style: str = "api") -> str:
        """One line saying what is certified: the decay rate, the rate it holds at, the level set
        {ēᵀ P ē ≤ c} and whether ē(0) lies in it, and the kind of bounds; or why nothing is (the
        message's settings as written in ``style``, :meth:`message_in`)."""
        if not self.certified:
            return f"NOT certified: {self.message_in(style)}"
        if self.ultimate is not None:
            return self._bound_headline()
        rate = "in continuous time"
        if self.rate is not None:  # the LMIs hold in continuous time; the rate is in the disk and verify's held loop
            speed = (self.options or {}).get("speed")
            rate += f" with every frozen mode |λ|·T < {speed:g} at {self.rate:g} Hz" if speed else f" (for {self.rate:g} Hz)"
            held = (self.verification or {}).get("held") or {}
            if held.get("decay") is not None and held.get("rate") is not None:
                ok = "holds" if held["decay"] >= self.alpha else "falls short of α"
                rate += f"; held loop at {held['rate']:g} Hz: decay {held['decay']:.4g} 1/s ({ok}, sampled)"
            else:
                rate += "; held loop at the rate not yet verified (ctpdc verify)"
        kind = (self.bounds_info or {}).get("kind")
        kind = f"{kind} bounds" if kind else f"bounds: {(self.bounds_info or {}).get('source', 'unknown')}"
        roa = self.roa or {}
        c = roa.get("level")
        inside, lev = roa.get("e0_inside"), roa.get("e0_level")
        if inside is None:
            e0 = "no e0 given"
        elif inside:
            e0 = f"e0 inside it (e0ᵀPe0 = {_fmt(lev, '.4g')})"
        else:
            e0 = f"e0 OUTSIDE it (e0ᵀPe0 = {_fmt(lev, '.4g')} > c)"
        mu = "" if self.mu is None else f", ‖u‖ ≤ μ = {self.mu:.4g}"
        body = (f"V̇ ≤ −2αV with α = {self.alpha:.4g} 1/s {rate}{mu}, on the level set "
                f"ēᵀPē ≤ c = {_fmt(c, '.4g')}; {e0}")
        return self._certified_line(kind, body)

    def _certified_line(self, kind: str, body: str) -> str:
        """'certified (kind, domain): body', or NOT certified at the rate when the held loop is known to decay
        slower than α (:meth:`_held_short`): the continuous LMIs hold, the loop as it runs does not."""
        kind = f"{kind}, {self.domain.kind} domain"
        short = self._held_short()
        if short:
            return (f"NOT certified at {self.rate:g} Hz ({short}; lower alpha or raise the rate); in continuous "
                    f"time ({kind}): {body}")
        return f"certified ({kind}): {body}"

    def _held_short(self) -> str:
        """'' unless the held loop at the design's rate is known to decay slower than α: then what says so
        (verify's held check, else the design's own held-loop record)."""
        if self.rate is None:
            return ""
        held = (self.verification or {}).get("held") or {}
        if held.get("decay") is not None and held.get("rate") is not None:
            if float(held["rate"]) == float(self.rate) and held["decay"] < self.alpha:
                return f"verify's held loop decays at {held['decay']:.4g} 1/s < α"
            return ""
        own = (self.options or {}).get("held") or {}
        if own.get("holds") is False and own.get("alpha_T") is not None:
            return f"the held loop decays at {own['alpha_T']:.4g} 1/s < α at the design's sampled states"
        return ""

    def _bound_headline(self) -> str:
        """The headline of a design for uncertain inertial parameters: the ultimate bound, for the rate,
        domain, model and parameter set it was made for."""
        ub = self.ultimate
        kind = (self.bounds_info or {}).get("kind") or (self.bounds_info or {}).get("source", "unknown")
        rate = "in continuous time" if self.rate is None else f"with every frozen mode |λ|·T < " \
            f"{(self.options or {}).get('speed', float('nan')):g} at {self.rate:g} Hz"
        checked = ((self.verification or {}).get("bound") or {})
        seen = "" if not checked else (f"; verify, {checked.get('states', 0)} states × {checked.get('points', 0)} "
                                        f"parameter points on the true loop: "
                                        + ("holds" if checked.get("holds") else "VIOLATED"))
        body = (f"{ub.text()}; on the true loop {rate} with α = {self.alpha:.4g} 1/s, while the state stays in "
                f"the domain and θ in the model's box{seen}")
        return self._certified_line(f"{kind} bounds", body)


def _mass_content(mm):
    if isinstance(mm, MassBall):
        return {"kind": "ball", "ball": _jsonable(mm.to_dict())}
    if isinstance(mm, MassPolytope):
        return {"kind": "polytope", "affine": _jsonable(mm.affine_dict())}
    return None


def certified_content(design) -> dict:
    """The canonical form of what a design certifies (module docstring): plain JSON types,
    arrays as nested lists of floats (non-finite → None)."""
    arr = lambda a: _jsonable(np.asarray(a, float))  # noqa: E731
    d = {"formulation": design.formulation, "inertia": design.inertia, "alpha": float(design.alpha),
         "mu": None if design.mu is None else float(design.mu),
         "e0": None if design.e0 is None else arr(design.e0), "X": arr(design.X), "P": arr(design.P),
         "gain_kind": design.gain_kind, "F": arr(design.F), "model": _jsonable(design.model.to_dict()),
         "mass_model": _mass_content(design.mass_model), "domain": _jsonable(design.domain.to_dict()),
         "multipliers": {k: arr(v) for k, v in sorted(design.multipliers.items())},
         "bounds_kind": (design.bounds_info or {}).get("kind")}
    if design.rate is not None:       # a design for a control rate (issue 15): part of what it certifies
        d["rate"] = float(design.rate)
    law = (design.options or {}).get("law")
    if law:
        d["law"] = str(law)
    ub = design.ultimate
    if ub is not None:               # uncertain inertial parameters (issue 18): the set, d̄, δ, W, the bound
        d["ultimate"] = _jsonable(ub.certified_content())
    return d


def certificate_digest(design) -> str:
    """'sha256:<hex>' of :func:`certified_content` as compact JSON with sorted keys (floats by repr,
    so a JSON round trip keeps the digest)."""
    text = json.dumps(certified_content(design), sort_keys=True, separators=(",", ":"), allow_nan=False)
    return "sha256:" + hashlib.sha256(text.encode("utf-8")).hexdigest()


def _fmt(x, spec) -> str:
    """A number formatted with ``spec``, or 'n/a' for None / non-numbers (uncertified designs)."""
    if isinstance(x, (int, float, np.floating)) and not isinstance(x, bool):
        return format(float(x), spec)
    return "n/a"


def _jsonable(x):
    """Convert numpy containers to plain JSON types (NaN/inf → None)."""
    if x is None or isinstance(x, (bool, str)):
        return x
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(float(x)) else None
    if isinstance(x, np.bool_):
        return bool(x)
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if dataclasses.is_dataclass(x):
        return _jsonable(dataclasses.asdict(x))
    return str(x)


# ---------------------------------------------------------------------------------------------
def _fail(path, msg):
    raise DesignFileError(f"{path}: {msg}")


def _array(path, d, key, shape, allow_none=False):
    v = d.get(key)
    if v is None:
        if allow_none:
            return None
        _fail(path, f"field '{key}' is missing")
    try:
        a = np.asarray(v, dtype=float)
    except (TypeError, ValueError):
        _fail(path, f"field '{key}' is not a numeric array")
    if shape is not None and a.shape != tuple(shape):
        _fail(path, f"field '{key}' has shape {a.shape}, expected {tuple(shape)}")
    if not np.all(np.isfinite(a)):
        _fail(path, f"field '{key}' has non-finite values")
    return a


def _load_mass(path, d):
    if d is None:
        return None
    if not isinstance(d, dict):
        _fail(path, "field 'mass_model' must be an object")
    if d.get("kind") == "ball":
        try:
            return MassBall.from_dict(d.get("ball") or {})
        except (InputError, TypeError, ValueError) as exc:
            _fail(path, f"field 'mass_model' (ball) is invalid ({exc})")
    try:
        aff = MassPolytope(**{k: d["affine"][k] for k in ("M_const", "H", "lower", "upper")},
                           names=tuple(d["affine"].get("names", ())))
    except (KeyError, TypeError, ValueError, InputError) as exc:
        _fail(path, f"field 'mass_model' is invalid ({exc})")
    native = d.get("native")
    if native is not None:
        try:
            return MassPolytope.from_dict(native)
        except (KeyError, TypeError, ValueError, InputError):  # the affine form is all a design uses
            pass
    return aff


def load_design(path) -> Design:
    """Read a design file written by :meth:`Design.save`.

    Raises :class:`~ctpdc.errors.DesignFileError` (one line, naming the field) for a file
    that is not JSON, has another schema version, or has missing, misshaped or
    non-finite fields.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise DesignFileError(f"{path}: cannot read the design file ({exc.strerror})") from None
    try:
        d = json.loads(text)
    except json.JSONDecodeError as exc:
        raise DesignFileError(f"{path}: not a JSON design file (line {exc.lineno}: {exc.msg})") from None
    if not isinstance(d, dict) or d.get("format") != FORMAT:
        _fail(path, f"field 'format' must be {FORMAT!r}; this is not a ctpdc design file")
    if d.get("schema_version") != SCHEMA_VERSION:
        _fail(path, f"field 'schema_version' is {d.get('schema_version')!r}; this ctpdc reads version "
                    f"{SCHEMA_VERSION} (re-run the design with this version)")
    for key, allowed in (("formulation", ("paper", "vertex", "cube")), ("inertia", ("ignore", "descriptor", "scheduled")),
                         ("status", STATUSES), ("gain_kind", ("vertex", "affine"))):
        if d.get(key) not in allowed:
            _fail(path, f"field '{key}' is {d.get(key)!r}, expected one of {', '.join(allowed)}")
    try:
        model = ConvexModel.from_dict(d["model"])
    except (KeyError, TypeError, ValueError) as exc:
        _fail(path, f"field 'model' is invalid ({exc})")
    try:
        domain = Domain.from_dict(d["domain"])
    except (KeyError, TypeError, ValueError) as exc:
        _fail(path, f"field 'domain' is invalid ({exc})")
    n, p = model.n, model.p
    n2 = 2 * n
    nf = 2 ** p if d["gain_kind"] == "vertex" else p + 1
    certified = d.get("certified")
    if not isinstance(certified, bool):
        _fail(path, "field 'certified' must be true or false")
    has = d.get("X") is not None
    if certified and not has:
        _fail(path, "field 'X' is missing for a certified design")
    if has:
        X = _array(path, d, "X", (n2, n2))
        P = _array(path, d, "P", (n2, n2))
        F = _array(path, d, "F", (nf, n, n2))
    else:
        X = np.full((n2, n2), np.nan)
        P = np.full((n2, n2), np.nan)
        F = np.full((nf, n, n2), np.nan)
    e0 = _array(path, d, "e0", (n2,), allow_none=True)
    alpha = d.get("alpha")
    if not isinstance(alpha, (int, float)) or not math.isfinite(alpha) or alpha < 0:
        _fail(path, f"field 'alpha' must be a finite number >= 0, got {alpha!r}")
    mu = d.get("mu")
    if mu is not None and (not isinstance(mu, (int, float)) or not math.isfinite(mu) or mu <= 0):
        _fail(path, f"field 'mu' must be a positive number or null, got {mu!r}")
    mult = {}
    raw = d.get("multipliers") or {}
    if not isinstance(raw, dict):
        _fail(path, "field 'multipliers' must be an object")
    for k, v in raw.items():
        if k not in ("X3", "X4", "Y3", "Y4", "T", "S", "eps", "U", "nu", "eps_bound", "Tb", "Sg", "Z"):
            _fail(path, f"field 'multipliers' has an unknown entry {k!r}")
        a = _array(path, {f"multipliers.{k}": v}, f"multipliers.{k}", None)
        want = {"X3": (n2, n2), "X4": (n2, n2), "Y3": (n, n2), "Y4": (n, n), "nu": (n,)}.get(k)
        if k == "eps_bound" and (a.ndim != 1 or a.size < 1):
            _fail(path, "field 'multipliers.eps_bound' must be a non-empty list of numbers")
        elif k == "eps_bound":
            pass
        elif k == "eps":
            if a.ndim != 1 or a.size < 1 or np.any(a <= 0):
                _fail(path, "field 'multipliers.eps' must be a non-empty list of positive numbers")
        elif want is not None and a.shape != want or want is None and (a.ndim != 3 or a.shape[1] != a.shape[2]):
            _fail(path, f"field 'multipliers.{k}' has shape {a.shape}")
        mult[k] = a
    if has and d["inertia"] == "descriptor" and not ({"X3", "X4"} <= set(mult) or {"Y3", "Y4"} <= set(mult)):
        _fail(path, "field 'multipliers' needs X3 and X4 (or Y3 and Y4) for an inertia='descriptor' design")
    mass = _load_mass(path, d.get("mass_model"))
    if has and isinstance(mass, MassBall) and "eps" not in mult:
        _fail(path, "field 'multipliers' needs eps for a design with the mass ball")
    if has and d["inertia"] == "descriptor" and mass is None:
        _fail(path, "field 'mass_model' is missing for an inertia='descriptor' design")
    for key in ("robot", "bounds_info", "check", "roa", "options"):
        if not isinstance(d.get(key, {}), dict):
            _fail(path, f"field '{key}' must be an object")
    advice = _load_advice(path, d.get("advice"))
    ultimate = None
    if d.get("ultimate") is not None:
        try:
            ultimate = UltimateBound.from_dict(d["ultimate"])
        except (KeyError, TypeError, ValueError, InputError) as exc:
            _fail(path, f"field 'ultimate' is invalid ({exc})")
        if ultimate.bound.shape != (n,) or np.asarray(ultimate.disturbance.d_bar).shape != (n,) \
                or np.asarray(ultimate.disturbance.weight).shape != (n, n):
            _fail(path, f"field 'ultimate' does not match the model's n = {n} joints")
        if has and not {"nu", "eps_bound"} <= set(mult):
            _fail(path, "field 'multipliers' needs nu and eps_bound for a design with an ultimate bound")
    stored = d.get("digest")
    if stored is not None and not isinstance(stored, str):
        _fail(path, "field 'digest' must be a string")
    design = Design(formulation=d["formulation"], inertia=d["inertia"], status=d["status"], certified=certified,
                    message=str(d.get("message", "")), alpha=float(alpha), mu=None if mu is None else float(mu),
                    e0=e0, X=X, P=P, gain_kind=d["gain_kind"], F=F, model=model, mass_model=mass, domain=domain,
                    robot=d.get("robot") or {}, bounds_info=d.get("bounds_info") or {}, check=d.get("check") or {},
                    roa=d.get("roa") or {}, verification=d.get("verification"), solver=str(d.get("solver", "")),
                    build_time=float(d.get("build_time", 0.0)), solve_time=float(d.get("solve_time", 0.0)),
                    options=d.get("options") or {}, multipliers=mult, advice=advice, ultimate=ultimate)
    return _established(design, stored)


def _load_advice(path, d) -> Advice | None:
    """The stored advice (None for a file without it); one line naming the field if malformed."""
    if d is None:
        return None
    try:
        return Advice.from_dict(d)
    except (KeyError, TypeError, ValueError, IndexError) as exc:
        _fail(path, f"field 'advice' is invalid ({exc})")


#: Largest |P X − I| accepted as P = X⁻¹ (relative to 1; the file stores both to full precision).
P_INVERSE_TOL = 1e-6


def _established(design: Design, stored_digest) -> Design:
    """The loaded design with ``certified`` recomputed (module docstring) and ``integrity`` saying how."""
    if not design.certified:
        return dataclasses.replace(design, integrity="stored as not certified")
    from .check import check_design
    reasons = []
    check = design.check
    if design.status != "optimal":
        reasons.append(f"status is {design.status!r}, not 'optimal'")
    try:
        check = check_design(design)
        if not check["passed"]:
            reasons.append(f"the numpy re-check of its LMIs fails (worst decay eigenvalue {check['worst']:.3e}"
                           + "".join(f"; {g['name']} {g['max_eigenvalue']:.3e}" for g in check["lmis"]
                                     if not g["name"].startswith("decay") and g["max_eigenvalue"] > 0) + ")")
    except (np.linalg.LinAlgError, KeyError, ValueError) as exc:
        reasons.append(f"the numpy re-check of its LMIs cannot run ({exc})")
    if design.ultimate is not None:
        reasons += _bound_reasons(design)
    off = float(np.max(np.abs(design.P @ design.X - np.eye(design.X.shape[0]))))
    if not off <= P_INVERSE_TOL:
        reasons.append(f"P is not X⁻¹ (max |P X − I| = {off:.3g})")
    digest = certificate_digest(design)
    if stored_digest is None:
        how = "no digest (file from an earlier ctpdc)"
    elif stored_digest != digest:
        how = "digest mismatch"
        reasons.append("its digest does not match its content: the certified numbers were changed after the "
                       "design was written")
    else:
        how = "digest verified"
    if reasons:
        why = "not certified on load: " + "; ".join(reasons)
        return dataclasses.replace(design, certified=False, message=why, check=check, integrity=f"{how}; {why}")
    return dataclasses.replace(design, check=check,
                               integrity=f"{how}; LMIs re-checked on load (worst decay eigenvalue {check['worst']:.3e})")


#: Relative amount by which the bound recomputed on load may exceed the stored one (rounding).
BOUND_TOL = 1e-9


def _bound_reasons(design: Design) -> list:
    """Why a design's stored ultimate bound does not hold (empty when it does): its LMIs re-checked from
    X, the gains and the multipliers; the level V∞ and the bound recomputed from ν and P; the region of
    attraction recomputed from P and the domain must contain {V ≤ V∞}."""
    from .check import check_ultimate_bound
    from .roa import region_of_attraction
    ub = design.ultimate
    try:
        res = check_ultimate_bound(formulation=design.formulation, model=design.model, X=design.X, F=design.F,
                                   multipliers=design.multipliers, alpha=design.alpha, disturbance=ub.disturbance,
                                   P=design.P)
    except (np.linalg.LinAlgError, KeyError, ValueError) as exc:
        return [f"the re-check of its ultimate bound cannot run ({exc})"]
    out = []
    if not res["passed"]:
        worst = max(g["max_eigenvalue"] for g in res["lmis"] if not g["name"].endswith("(before repair)"))
        out.append(f"the re-check of its ultimate-bound LMIs fails (largest eigenvalue {worst:.3e})")
    if res["level"] > ub.level * (1 + BOUND_TOL) or \
            np.any(np.asarray(res["bound"]) > np.asarray(ub.bound) * (1 + BOUND_TOL) + 1e-300):
        out.append(f"its stored ultimate bound is smaller than the one its numbers give "
                   f"({np.asarray(ub.bound).tolist()} < {res['bound']})")
    rng = (design.options or {}).get("desired_range")
    roa = region_of_attraction(design.P, design.domain, None if rng is None else tuple(np.asarray(x, float)
                                                                                      for x in rng))
    if roa["level"] is None or roa["level"] < res["level"]:
        out.append(f"the ellipsoid V ≤ V∞ = {res['level']:.4g} leaves the domain's error box (c = {roa['level']})")
    return out
