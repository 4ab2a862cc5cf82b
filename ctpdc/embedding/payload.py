"""Uncertain inertial parameters (a payload, scaled links) and the disturbance they make (issue #18).

The law in the controller uses the nominal model (M0, N0); the true robot has
M_t = M0 + ΔM, N_t = N0 + ΔN, both linear in the inertial parameters, so ΔM(q) a + ΔN(q, v)
= Y(q, v, a) Δπ (Pinocchio's ``computeJointTorqueRegressor``). With the acceleration law
τ = M0(q)(a_d − F(θ) ē) + N0(q_d, v_d) and ë = a_d − q̈ (e = q_d − q), the true loop is exactly

    d/dt ē = [ė; G(q) z] + [0; d],    z = (A(θ) + B F(θ))_v ē   (the nominal loop's velocity rows),
    G = M_t⁻¹ M0 = I − M_t⁻¹ ΔM,      d = M_t(q)⁻¹ Y(q, v, a_d) Δπ = M_t⁻¹ (ΔM(q) a_d + ΔN(q, v)).

(From M_t(a_d − ë) + N_t(q, v) = M0(a_d − F ē) + N0(q_d, v_d) and N0(q_d, v_d) − N0(q, v) = N1 e + N2 ė.)
d depends on the state and the trajectory, not on the closed loop, so it is bounded on the
domain; G − I is a multiplicative error bounded in a constant weighting W:
‖W (G(q) − I) W⁻¹‖₂ ≤ δ. At one q, G − I = −M0^-½ (I + Δs)⁻¹Δs M0^½ with Δs = M0^-½ ΔM M0^-½
(q): with a payload (ΔM ⪰ 0) the weight M0(q)^½ of that same q gives the symmetric
−(I + Δs)⁻¹Δs, of norm below 1. A constant W multiplies that by up to cond(W M0(q)^-½), which
grows with the domain: measured on Panda, 0–3 kg at the flange, over a tube around its
config's sines (e 0.1 rad, ė 0.5 rad/s), δ = 4.2 with W = M0(q_c)^½ (the spectral radius of
G − I is 0.53 there); the plain 2-norm (W = I) of M_t⁻¹ΔM exceeds 1 as well. :func:`fit_weight`
finds a constant W that contracts every sampled G − I (δ = 0.91 on that tube).

The law's model may itself carry part of the payload (``Payload.model_mass``, the design option
payload_model; :func:`model_robot` builds that robot): then ΔM = (m − model_mass) J_cᵀJ_c and G − I has
either sign, and since ‖W(G − I)W⁻¹‖ grows with |m − model_mass| a model inside the range shrinks δ
(the searched δ on that tube, 0–2 kg: 0.73 with the bare model, 0.47 with a 0.7 kg one).

This module owns the parameter set (:class:`ParameterSet`: :class:`Payload` and the relative
box on every link; :func:`parameter_set` from the design options), its coordinates θ, the
evaluation of d and G at states and parameters (:func:`disturbance_terms`) and the bounds of
the disturbance over a domain (:class:`Disturbance`, :func:`disturbance_bounds`).

Coordinates of one true parameter (:data:`THETA_LAYOUT`): θ = (m, c_x, c_y, c_z, s_1 … s_n)
(4 + n,): the payload's mass [kg] and centre of mass [m] in its link's frame, and the scale
of body i (joint i's child link and every link fixed to it: Pinocchio's body of joint i).
Then Δπ = Σ_i (s_i − 1) π0_i + π_point(m, R c + p) on the payload's body (R, p: the link
frame in that joint's frame), and ΔM(q) a + ΔN(q, v) = Y(q, v, a) Δπ with Pinocchio's
``computeJointTorqueRegressor`` (:meth:`ctpdc.dynamics.Dynamics.regressors`); armature and
damping are the drives': not in Y, never changed.

The bounds (:func:`disturbance_bounds`) use the search of :mod:`.search` over the box of
x = (q, v, θ_searched): (q, v) over the domain's state box (the projection of Ω: d and G
depend on the state, not on q_d, v_d), θ_searched the parameter coordinates that vary. On a
path tube (:attr:`~.domain.Domain.is_path`) d depends on q, v and a_d jointly along the
trajectory, so x = (s, e, ė, θ_searched) instead: the path's time coordinate s, and the state
q = q_d(s) − e, v = v_d(s) − ė with a_d = a_d(s) (:class:`DisturbanceFeatures`), and the
combinations of extremes the trajectory never reaches are left out.
The features at x are, with a_d over the domain's desired-acceleration box,

    f_i(x) = max_{θ' ∈ V ∪ {θ}} max_{a_d} |d_i|  (exact in a_d: d is affine in it),
    f_{n+1}(x) = max_{θ' ∈ V ∪ {θ}} ‖W (G − I) W⁻¹‖₂,

V the parameter box's vertices (all of them up to :data:`VERTEX_CAP`, else a seeded subset
that always holds the two corners with every coordinate low / high). d and G are not affine
in Δπ (M_t⁻¹ depends on it), so the vertices need not hold the maxima: the interior is
searched through θ in the search coordinates (Sobol samples, local refinement, the
adversarial pass, held-out samples). Only the maxima are searched; the margin is the shared
rule's (:func:`~.search.margin_from_excess`) as a fraction of each reached maximum.
Units: kg, m, rad/s².
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from ..dynamics import dynamics_of
from ..errors import InputError
from ..parallel import clarabel_settings
from ..robot.model import UnknownLinkError
from .domain import Domain
from .search import (DEFAULT_ADVERSARIAL_STARTS, DEFAULT_MARGIN, DEFAULT_MARGIN_FACTOR, DEFAULT_RANDOM_STARTS,
                     adversarial_pass, check_search_options, held_out, margin_from_excess, one_blas_thread,
                     refine_extremes, sample_extremes, seed_stream)

__all__ = ["Payload", "ParameterSet", "Disturbance", "ParameterModel", "DisturbanceTerms", "DisturbanceFeatures",
           "parameter_set", "parameter_model", "parameter_vertices", "fit_weight", "point_mass_parameters",
           "disturbance_terms",
           "disturbance_bounds", "true_plant", "payload_plant", "model_robot", "THETA_LAYOUT", "VERTEX_CAP"]

#: The layout of a parameter point θ (4 + n,): payload mass [kg], its centre of mass in the link frame [m],
#: then one scale [1] per joint's body.
THETA_LAYOUT = ("mass", "com_x", "com_y", "com_z", "scale_1 ... scale_n")
#: Most parameter-box vertices evaluated at every state (more: a seeded subset, module docstring).
VERTEX_CAP = 64
#: States per block of the feature evaluation (bounds the (states × parameters × n × n) arrays).
_BLOCK = 256


def _finite(x, what, length=None, nonneg=False) -> tuple:
    try:
        a = np.asarray(x, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        a = np.full(1, np.nan)
    if (length is not None and a.shape != (length,)) or not np.all(np.isfinite(a)) or (nonneg and np.any(a < 0)):
        raise InputError(f"{what}: expected {length or 'finite'} {'non-negative ' if nonneg else ''}finite "
                         f"number(s), got {x!r}")
    return tuple(a.tolist())


@dataclass(frozen=True)
class Payload:
    """A point mass on a link: mass in [mass_lo, mass_hi] [kg] at a centre of mass in the box
    com ± com_box [m], in the frame of ``link`` (a link name of the robot's URDF; the flange
    when the caller gives none). A point mass: no rotational inertia about its own centre.

    ``model_mass`` [kg]: the point mass the nominal model (the law's) already carries at ``com``
    (:func:`model_robot`); the parameter error is then the true payload less that one, so
    ΔM = (m − model_mass) J_cᵀJ_c has either sign (J_c: the point's translational Jacobian)."""

    link: str
    mass_lo: float
    mass_hi: float
    com: tuple = (0.0, 0.0, 0.0)
    com_box: tuple = (0.0, 0.0, 0.0)
    model_mass: float = 0.0

    def __post_init__(self):
        lo, hi = _finite((self.mass_lo, self.mass_hi), "Payload: mass_lo, mass_hi [kg]", 2, nonneg=True)
        if lo > hi:
            raise InputError(f"Payload: need mass_lo <= mass_hi, got {lo} > {hi} [kg]")
        if not isinstance(self.link, str) or not self.link:
            raise InputError(f"Payload: link must be a link name, got {self.link!r}")
        object.__setattr__(self, "mass_lo", lo)
        object.__setattr__(self, "mass_hi", hi)
        object.__setattr__(self, "com", _finite(self.com, "Payload: com [m]", 3))
        object.__setattr__(self, "com_box", _finite(self.com_box, "Payload: com_box [m]", 3, nonneg=True))
        object.__setattr__(self, "model_mass", _finite(self.model_mass, "Payload: model_mass [kg]", 1, nonneg=True)[0])


@dataclass(frozen=True)
class ParameterSet:
    """The set of true inertial parameters the certificate covers: an optional ``payload`` and
    ``relative`` ρ: every link's ten inertial parameters scaled by its own s_i ∈ [1 − ρ, 1 + ρ]
    (a link's density off by up to ρ; physically consistent for every s_i). None: no error of that kind.

    In coordinates θ (:data:`THETA_LAYOUT`, 4 + n) the set is the box :meth:`box`."""

    payload: Payload | None = None
    relative: float | None = None

    def __post_init__(self):
        if self.payload is not None and not isinstance(self.payload, Payload):
            raise InputError(f"ParameterSet: payload must be a Payload or None, got {type(self.payload).__name__}")
        if self.relative is not None:
            rho = _finite(self.relative, "ParameterSet: relative", 1, nonneg=True)[0]
            if rho >= 1:
                raise InputError(f"ParameterSet: relative must lie in [0, 1), got {rho}")
            object.__setattr__(self, "relative", rho)

    @property
    def empty(self) -> bool:
        """No parameter error at all (no payload range, no relative error)."""
        return self.payload is None and not self.relative

    def box(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """(lower, upper) of θ (4 + n,) each; a coordinate that does not vary has lower == upper."""
        lo, hi = np.zeros(4 + n), np.zeros(4 + n)
        if self.payload is not None:
            p = self.payload
            lo[0], hi[0] = p.mass_lo, p.mass_hi
            lo[1:4] = np.subtract(p.com, p.com_box)
            hi[1:4] = np.add(p.com, p.com_box)
        rho = self.relative or 0.0
        lo[4:], hi[4:] = 1.0 - rho, 1.0 + rho
        return lo, hi

    def sample(self, n: int, count: int, rng: np.random.Generator, *, corners: bool = False) -> np.ndarray:
        """``count`` points of :meth:`box`: (count, 4 + n), uniform over it; ``corners`` True: the
        all-low and the all-high corner first, then random corners and uniform points alternately
        (verify's bound check: d and G are not affine in θ, so both corners and interior matter)."""
        lo, hi = self.box(n)
        if not corners:
            return lo + rng.random((count, 4 + n)) * (hi - lo)
        out = np.empty((count, 4 + n))
        for k in range(count):
            if k < 2:
                out[k] = lo if k == 0 else hi
            elif k % 2 == 0:
                out[k] = np.where(rng.random(4 + n) < 0.5, lo, hi)
            else:
                out[k] = lo + rng.random(4 + n) * (hi - lo)
        return out

    def contains(self, theta, tol: float = 0.0) -> np.ndarray:
        """True where θ (..., 4 + n) lies in the box (widened by ``tol``)."""
        theta = np.asarray(theta, float)
        lo, hi = self.box(theta.shape[-1] - 4)
        return np.all((theta >= lo - tol) & (theta <= hi + tol), -1)

    def to_dict(self) -> dict:
        p = self.payload
        return {"payload": None if p is None else {"link": p.link, "mass_lo": p.mass_lo, "mass_hi": p.mass_hi,
                                                   "com": list(p.com), "com_box": list(p.com_box),
                                                   "model_mass": p.model_mass},
                "relative": self.relative}

    @classmethod
    def from_dict(cls, d: dict) -> "ParameterSet":
        if not isinstance(d, dict) or set(d) - {"payload", "relative"}:
            raise InputError(f"ParameterSet: expected a dict with payload, relative, got {d!r}")
        p = d.get("payload")
        return cls(None if p is None else Payload(**p), d.get("relative"))


@dataclass(frozen=True)
class Disturbance:
    """Bounds, over a domain and a :class:`ParameterSet`, of the terms the module docstring derives.

    d_bar (n,) [rad/s²]: |d_i| ≤ d_bar_i; delta [1]: ‖W (G − I) W⁻¹‖₂ ≤ delta (< 1 for a
    certificate); weight W (n, n), symmetric positive definite; ``samples`` states × parameter
    sets evaluated and ``margin`` the relative margin added to the searched maxima.

    Added by :func:`disturbance_bounds`: ``reached`` (n + 1,) the searched maxima of |d_i| and of
    the norm before the margin; ``vertices`` the parameter vertices evaluated at every state;
    ``validate`` held-out samples (states and parameters), ``validation_outside`` how many of them
    exceed a bound, ``validation_max`` (n + 1,) their largest values; ``seconds`` the search's time.
    """

    d_bar: np.ndarray
    delta: float
    weight: np.ndarray
    parameters: ParameterSet
    samples: int = 0
    margin: float = 0.0
    reached: np.ndarray | None = None
    vertices: int = 0
    validate: int = 0
    validation_outside: int = 0
    validation_max: np.ndarray | None = None
    seconds: float = 0.0

    def summary(self) -> str:
        """One line: δ, d_bar per joint, margin and validation."""
        dbar = ", ".join(f"{x:.4g}" for x in self.d_bar)
        return (f"parameter error: delta = {self.delta:.4g} (||W (G - I) W^-1||_2 bound, < 1 needed), "
                f"d_bar = [{dbar}] rad/s^2, margin {self.margin:.3g}, {self.validation_outside} of "
                f"{self.validate} held-out samples outside")

    def to_dict(self) -> dict:
        arr = lambda a: None if a is None else np.asarray(a, float).tolist()  # noqa: E731
        return {"d_bar": arr(self.d_bar), "delta": float(self.delta), "weight": arr(self.weight),
                "parameters": self.parameters.to_dict(), "samples": int(self.samples), "margin": float(self.margin),
                "reached": arr(self.reached), "vertices": int(self.vertices), "validate": int(self.validate),
                "validation_outside": int(self.validation_outside), "validation_max": arr(self.validation_max),
                "seconds": float(self.seconds)}

    @classmethod
    def from_dict(cls, d: dict) -> "Disturbance":
        d = dict(d)
        d["parameters"] = ParameterSet.from_dict(d["parameters"])
        for k in ("d_bar", "weight", "reached", "validation_max"):
            if d.get(k) is not None:
                d[k] = np.asarray(d[k], float)
        return cls(**d)


# -- from the options ---------------------------------------------------------------
def parameter_set(options, robot) -> ParameterSet:
    """The :class:`ParameterSet` a design's options describe (``payload_mass``, ``payload_link``,
    ``payload_com``, ``payload_com_box``, ``inertia_error``). ``payload_link`` None is the flange,
    :attr:`ctpdc.robot.Robot.flange`: the child link of the last joint (the body frame whose
    parent frame is joint n's own frame). A link the robot lacks, or one fixed to its base, is an
    :class:`~ctpdc.synthesis.options.OptionError` naming payload_link (close names listed)."""
    from ..synthesis.options import OptionError

    payload = None
    if options.payload_mass is not None:
        try:
            at = robot.link_placement(options.payload_link)
        except UnknownLinkError as exc:
            raise OptionError("payload_link", f"no link {exc.name!r} in robot {robot.name!r}",
                              hint=exc.listing) from None
        except InputError as exc:
            raise OptionError("payload_link", str(exc).partition(": ")[2], example=repr(robot.flange)) from None
        lo, hi = options.payload_mass
        payload = Payload(at.link, lo, hi, options.payload_com or (0.0, 0.0, 0.0),
                          options.payload_com_box or (0.0, 0.0, 0.0), options.payload_model or 0.0)
    return ParameterSet(payload, options.inertia_error or None)


def model_robot(robot, options):
    """The robot the law models under ``options`` (DesignOptions or a design file's dict):
    ``robot`` carrying the payload_model's point mass [kg] at payload_com in payload_link when it
    is given (in place of any payload ``robot`` had), else ``robot``. Every stage of such a design
    (bounds, the law, verification) takes this robot; its load options, stored in the design file,
    rebuild it."""
    o = options if isinstance(options, dict) else options.to_dict()
    mass = o.get("payload_model")
    if not mass:
        return robot
    now = robot.payload   # already the law's model (run_design hands design() its robot): not rebuilt
    if now.mass == mass and now.link == (o.get("payload_link") or robot.flange) \
            and np.array_equal(now.com, o.get("payload_com") or (0.0, 0.0, 0.0)):
        return robot
    return payload_plant(robot, mass, o)


def true_plant(robot, parameters: ParameterSet, theta) -> object:
    """The robot whose inertial parameters are the point θ (4 + n,) of ``parameters``: body i scaled
    by s_i and the payload (mass θ_0 at θ_1:4 in its link's frame) attached; drives unchanged."""
    theta = np.asarray(theta, float)
    if theta.shape != (4 + robot.n,):
        raise InputError(f"true_plant: theta must have {4 + robot.n} values (mass, com (3), one scale per body)")
    out = robot.with_link_scales(theta[4:]) if np.any(theta[4:] != 1.0) else robot
    if parameters.payload is not None and (theta[0] > 0 or parameters.payload.model_mass > 0):
        out = out.with_payload(float(theta[0]), theta[1:4], parameters.payload.link)   # replaces the model's
    return out


def payload_plant(robot, mass: float, design_options) -> object:
    """``robot`` carrying a point mass ``mass`` [kg] where a design puts its payload: at its
    payload_com (None: the origin) in its payload_link (None: the flange); ``design_options`` a
    :class:`~ctpdc.synthesis.options.DesignOptions` or the dict a design file stores. ``mass`` 0:
    ``robot`` itself, or, when ``robot`` carries a payload (a design's payload_model), ``robot``
    without it: the plant carries ``mass`` and nothing else. The simulator's mismatched plant
    (``[simulate] payload``)."""
    o = design_options if isinstance(design_options, dict) else design_options.to_dict()
    if not mass and not robot.payload.mass:
        return robot
    return robot.with_payload(float(mass), o.get("payload_com") or (0.0, 0.0, 0.0), o.get("payload_link"))


# -- the parameter model on a robot -------------------------------------------------------
def point_mass_parameters(mass, com) -> np.ndarray:
    """The ten inertial parameters (Pinocchio's order) of point masses ``mass`` (P,) [kg] at ``com``
    (P, 3) [m], about the frame's origin: (m, m c, m(|c|² I − c cᵀ) as xx, xy, yy, xz, yz, zz); (P, 10)."""
    m = np.asarray(mass, float)[:, None]
    c = np.asarray(com, float)
    x, y, z = c[:, 0:1], c[:, 1:2], c[:, 2:3]
    return np.hstack([m, m * c, m * (y * y + z * z), -m * x * y, m * (x * x + z * z), -m * x * z, -m * y * z,
                      m * (x * x + y * y)])


@dataclass(frozen=True, eq=False)
class ParameterModel:
    """A :class:`ParameterSet` on a robot: Δπ = Σ_i φ_i π0_i (i < n) + Σ_l φ_{n+l} e_{body, l}, with
    φ(θ) = (s − 1 (n,), the payload's ten parameters in its joint's frame (10,), less those of the model's
    payload (``model_mass`` at ``com``)) (:meth:`phi`).

    n : int; nominal (n, 10) the bodies' parameters π0; joint the payload's body (0-based, −1 none);
    rotation (3, 3), translation (3,) the payload link's frame in that joint's frame."""

    n: int
    nominal: np.ndarray
    parameters: ParameterSet
    joint: int = -1
    rotation: np.ndarray | None = None
    translation: np.ndarray | None = None

    @property
    def k(self) -> int:
        """The number of coordinates φ: n + 10."""
        return self.n + 10

    def phi(self, theta) -> np.ndarray:
        """φ at points θ (..., 4 + n) → (..., n + 10)."""
        theta = np.asarray(theta, float)
        flat = theta.reshape(-1, 4 + self.n)
        out = np.zeros((len(flat), self.k))
        out[:, :self.n] = flat[:, 4:] - 1.0
        if self.joint >= 0:
            c = flat[:, 1:4] @ self.rotation.T + self.translation
            out[:, self.n:] = point_mass_parameters(flat[:, 0], c)
            p = self.parameters.payload
            if p.model_mass:
                c0 = np.asarray(p.com, float) @ self.rotation.T + self.translation
                out[:, self.n:] -= point_mass_parameters([p.model_mass], c0[None])
        return out.reshape(theta.shape[:-1] + (self.k,))

    def delta_pi(self, theta) -> np.ndarray:
        """Δπ at points θ (P, 4 + n) → (P, 10 n): the bodies' parameter errors, flattened as the
        regressor's columns."""
        ph = self.phi(np.atleast_2d(theta))
        out = (ph[:, :self.n, None] * self.nominal[None]).reshape(len(ph), -1)
        if self.joint >= 0:
            out[:, 10 * self.joint:10 * self.joint + 10] += ph[:, self.n:]
        return out

    def reduce(self, Y: np.ndarray) -> np.ndarray:
        """Regressors Y (..., n, 10 n) → the columns of φ (..., n, n + 10): Y Δπ = reduce(Y) φ."""
        Y4 = Y.reshape(Y.shape[:-1] + (self.n, 10))
        cols = np.einsum("...jil,il->...ji", Y4, self.nominal)
        pay = Y4[..., self.joint, :] if self.joint >= 0 else np.zeros(Y.shape[:-1] + (10,))
        return np.concatenate([cols, pay], -1)


def parameter_model(robot, parameters: ParameterSet) -> ParameterModel:
    """The :class:`ParameterModel` of ``parameters`` on ``robot`` (the payload's link resolved)."""
    if not isinstance(parameters, ParameterSet):
        raise InputError(f"parameters must be a ParameterSet, got {type(parameters).__name__}")
    if parameters.payload is None:
        return ParameterModel(robot.n, robot.inertial_parameters(), parameters)
    at = robot.link_placement(parameters.payload.link)
    return ParameterModel(robot.n, robot.inertial_parameters(), parameters, at.joint - 1, at.rotation, at.translation)


def parameter_vertices(parameters: ParameterSet, n: int, *, cap: int = VERTEX_CAP, seed: int = 0) -> np.ndarray:
    """The vertices of the parameter box over its varying coordinates: (V, 4 + n), all of them
    while 2^t ≤ ``cap`` (t varying coordinates), else ``cap`` of them: the all-low and all-high
    corners and a seeded random choice of the others (module docstring)."""
    lo, hi = parameters.box(n)
    var = np.flatnonzero(hi > lo)
    t = len(var)
    if 2 ** t <= cap:
        bits = (np.arange(2 ** t)[:, None] >> np.arange(t)[None]) & 1
    else:
        rng = np.random.default_rng(seed_stream(seed, 11))
        picks = set()
        while len(picks) < cap - 2:
            picks.add(tuple(rng.integers(0, 2, t).tolist()))
        picks.discard(tuple([0] * t))
        picks.discard(tuple([1] * t))
        bits = np.array([[0] * t, [1] * t] + sorted(picks))[:cap]
    out = np.tile(lo, (len(bits), 1))
    out[:, var] = np.where(bits.astype(bool), hi[var], lo[var])
    return out


# -- d and G at states ---------------------------------------------------------------------
class DisturbanceTerms(NamedTuple):
    """d and G at B states × P parameter points (module docstring):

    offset (B, P, n) [rad/s²]: M_t⁻¹ ΔN(q, v), the disturbance at a_d = 0;
    gain (B, P, n, n) [1]: M_t⁻¹ ΔM(q), so that d = offset + gain a_d and G = M_t⁻¹M0 = I − gain.
    """

    offset: np.ndarray
    gain: np.ndarray

    def d(self, a_d) -> np.ndarray:
        """d at desired accelerations a_d (B, n) (or (n,)): (B, P, n) [rad/s²]."""
        a = np.asarray(a_d, float)
        a = np.broadcast_to(a, (self.offset.shape[0], a.shape[-1]))
        return self.offset + np.einsum("bpij,bj->bpi", self.gain, a)

    @property
    def G(self) -> np.ndarray:
        """G = M_t⁻¹ M0 (B, P, n, n)."""
        return np.eye(self.gain.shape[-1]) - self.gain


def _regressor_terms(robot, model: ParameterModel, Q, V):
    """(M0 (B, n, n), columns of ΔN in φ (B, n, k), columns of ΔM in φ (B, n, n, k)) at states (B, n):
    one batch of (n + 2) B regressors through the dynamics core (ΔM's column j: Y(q, 0, e_j) − Y(q, 0, 0))."""
    dyn = dynamics_of(robot)
    B, n = Q.shape
    eye = np.eye(n)
    Qs = np.ascontiguousarray(np.tile(Q, (n + 2, 1)))
    Vs = np.zeros_like(Qs)
    Vs[:B] = V
    As = np.zeros_like(Qs)
    As[2 * B:] = np.repeat(eye, B, axis=0)
    Y = model.reduce(dyn.regressors(Qs, Vs, As)).reshape(n + 2, B, n, model.k)
    NY = Y[0]
    MY = np.moveaxis(Y[2:] - Y[1][None], 0, 2)        # (B, n, n, k): [b, i, j, l]
    return dyn.mass(np.ascontiguousarray(Q)), NY, MY


def _terms(M0, NY, MY, Phi) -> DisturbanceTerms:
    """d's and G's terms from the regressor columns and parameters Phi (B, P, k)."""
    dN = np.einsum("bik,bpk->bpi", NY, Phi)
    dM = np.einsum("bijk,bpk->bpij", MY, Phi)
    sol = np.linalg.solve(M0[:, None] + dM, np.concatenate([dN[..., None], dM], -1))
    return DisturbanceTerms(sol[..., 0], sol[..., 1:])


def disturbance_terms(robot, parameters, Q, V, theta) -> DisturbanceTerms:
    """d and G (:class:`DisturbanceTerms`) at states (Q, V) (B, n) each and parameter points θ
    (P, 4 + n) shared by every state, or (B, P, 4 + n) per state; ``parameters`` a
    :class:`ParameterSet` or its :class:`ParameterModel`."""
    model = parameters if isinstance(parameters, ParameterModel) else parameter_model(robot, parameters)
    Q = np.atleast_2d(np.asarray(Q, float))
    V = np.atleast_2d(np.asarray(V, float))
    theta = np.asarray(theta, float)
    if theta.ndim == 1:
        theta = theta[None]
    Phi = np.broadcast_to(model.phi(theta), (len(Q),) + theta.shape[-2:-1] + (model.k,))
    return _terms(*_regressor_terms(robot, model, Q, V), Phi)


@dataclass(frozen=True, eq=False)
class DisturbanceFeatures:
    """The features of :func:`disturbance_bounds` for the search of :mod:`.search` (its feature-object
    protocol): at x = (q (n), v (n), θ[searched]) the n + 1 values max |d_i| and max ‖W (G − I) W⁻¹‖₂
    over the vertices and θ and, for d, exactly over the desired-acceleration box a_mid ± a_half.
    On a path tube (``path``: the :class:`~.domain.Domain`), x = (s, e (n), ė (n), θ[searched]):
    (q_d, v_d, a_d) = the path's polyline at s, q = q_d − e, v = v_d − ė clipped into the state box
    (|e| up to e_max + path_gap: q_d itself is within path_gap of the polyline), and a_d in
    a_d(s) ± path_gap."""

    model: ParameterModel
    a_mid: np.ndarray
    a_half: np.ndarray
    weight: np.ndarray
    weight_inv: np.ndarray
    vertices: np.ndarray      # (V, 4 + n)
    theta: np.ndarray         # (4 + n,) values of the coordinates not searched
    searched: np.ndarray      # (t,) indices of θ in x[2n:] (x[2n + 1:] on a path)
    path: Domain | None = None

    def count(self, robot) -> int:
        return self.model.n + 1

    def theta_of(self, X) -> np.ndarray:
        """θ (B, 4 + n) of search points X (B, 2n + t), (B, 2n + 1 + t) on a path."""
        th = np.tile(self.theta, (len(X), 1))
        th[:, self.searched] = X[:, 2 * self.model.n + (self.path is not None):]
        return th

    def states(self, X):
        """(Q, V, a_mid, a_half) (B, n) each (a_mid, a_half (n,) off a path) of search points X."""
        n = self.model.n
        if self.path is None:
            return np.ascontiguousarray(X[:, :n]), np.ascontiguousarray(X[:, n:2 * n]), self.a_mid, self.a_half
        dom = self.path
        p = dom.path_point(X[:, 0])
        ql, qh, vl, vh = dom.state_box()
        Q = np.clip(p[:, :n] - X[:, 1:n + 1], ql, qh)
        V = np.clip(p[:, n:2 * n] - X[:, n + 1:2 * n + 1], vl, vh)
        return Q, V, p[:, 2 * n:], np.broadcast_to(dom.path_gap[2 * n:], (len(X), n))

    @staticmethod
    def search_box(domain: Domain):
        """(lo, hi) of the state part of x over ``domain`` (module docstring of the class)."""
        n = domain.n
        if not domain.is_path:
            ql, qh, vl, vh = domain.state_box()
            return np.concatenate([ql, vl]), np.concatenate([qh, vh])
        g = domain.path_gap
        w = np.concatenate([domain.e_max + g[:n], domain.edot_max + g[n:2 * n]])
        return np.concatenate([[0.0], -w]), np.concatenate([[len(domain.path) - 1.0], w])

    def batch(self, robot, X) -> np.ndarray:
        X = np.asarray(X, float)
        n = self.model.n
        out = np.empty((len(X), n + 1))
        phv = self.model.phi(self.vertices)
        for b0 in range(0, len(X), _BLOCK):
            Xb = X[b0:b0 + _BLOCK]
            B = len(Xb)
            own = self.model.phi(self.theta_of(Xb))[:, None]
            Phi = np.concatenate([np.broadcast_to(phv, (B,) + phv.shape), own], 1)
            Q, V, a_mid, a_half = self.states(Xb)
            t = _terms(*_regressor_terms(robot, self.model, Q, V), Phi)
            am, ah = (np.broadcast_to(a, (B, n))[:, None, :, None] for a in (a_mid, a_half))
            dmax = np.abs(t.offset + (t.gain @ am)[..., 0]) + (np.abs(t.gain) @ ah)[..., 0]   # (B, P, n)
            out[b0:b0 + B, :n] = dmax.max(1)
            out[b0:b0 + B, n] = np.linalg.norm(self.weight @ t.gain @ self.weight_inv, 2, axis=(-2, -1)).max(1)
        return out


#: Samples of G − I (states × parameter vertices) the fitted weight starts from, the extremes added per
#: round, its rounds, and the states it is measured on.
FIT_SAMPLES, FIT_EXTREMES, FIT_ROUNDS, FIT_CHECK = 128, 32, 3, 4096
#: Relative tolerance of the fitted weight's bisection on γ.
FIT_TOL = 1e-2


def _svec_basis(n: int):
    """Upper-triangle-by-columns indices and the symmetric matrices of the svec basis (Clarabel's
    PSDTriangleConeT convention: off-diagonals × √2, so ⟨svec A, svec B⟩ = tr(A B))."""
    iu, ju = np.triu_indices(n)
    order = np.lexsort((iu, ju))                       # by columns: (j, then i)
    iu, ju = iu[order], ju[order]
    w = np.where(iu == ju, 1.0, math.sqrt(2.0))
    E = np.zeros((len(iu), n, n))
    E[np.arange(len(iu)), iu, ju] = 1.0 / w
    E[np.arange(len(iu)), ju, iu] = 1.0 / w
    return iu, ju, w, E


def _contraction_weight(X: np.ndarray, gamma_hi: float):
    """P ⪰ I with X_kᵀ P X_k ⪯ γ² P for every k and γ as small as bisection finds (≤ ``gamma_hi``),
    Clarabel assembled directly: (P, γ) or None when even ``gamma_hi`` is infeasible."""
    import clarabel
    import scipy.sparse as sp

    S, n = X.shape[0], X.shape[1]
    iu, ju, w, E = _svec_basis(n)
    t = len(iu)
    XEX = np.einsum("kai,lab,kbj->klij", X, E, X)      # (S, t, n, n): X_kᵀ E_l X_k
    K = (XEX[:, :, iu, ju] * w).transpose(0, 2, 1)     # (S, t, t): svec(X_kᵀ P X_k) = K_k svec(P)
    eye = np.eye(t)
    settings = clarabel_settings()
    cones = [clarabel.PSDTriangleConeT(n)] * (S + 1)
    c = np.where(iu == ju, 1.0, 0.0)                   # min tr P: keeps P bounded
    b = np.concatenate([np.zeros(S * t), -np.where(iu == ju, 1.0, 0.0)])  # P − I ⪰ 0

    def feasible(g):
        A = sp.csc_matrix(np.vstack([(K - g * g * eye).reshape(S * t, t), -eye]))
        sol = clarabel.DefaultSolver(sp.csc_matrix((t, t)), c, A, b, cones, settings).solve()
        if str(sol.status).split(".")[-1] not in ("Solved", "AlmostSolved"):
            return None
        P = np.zeros((n, n))
        P[iu, ju] = np.asarray(sol.x) / w
        P[ju, iu] = P[iu, ju]
        if not np.all(np.isfinite(P)) or np.linalg.eigvalsh(P)[0] <= 0:
            return None
        W, Wi = _sqrtm(P)   # the solver's word is not enough: the norms it promises, measured
        return P if float(_weighted_norms(W, Wi, X).max()) <= g * (1 + 1e-3) else None

    best = feasible(gamma_hi)
    if best is None:
        return None
    lo, hi = 0.0, gamma_hi
    while hi - lo > FIT_TOL * hi:
        mid = 0.5 * (lo + hi)
        P = feasible(mid)
        if P is None:
            lo = mid
        else:
            hi, best = mid, P
    return best, hi


def _weighted_norms(W, Wi, X) -> np.ndarray:
    return np.linalg.norm(W @ X @ Wi, 2, axis=(-2, -1))


def fit_weight(robot, domain: Domain, parameters: ParameterSet, *, seed: int = 0) -> tuple[np.ndarray, str]:
    """A constant weight W making ‖W (G − I) W⁻¹‖₂ small over the domain's state box and the parameter
    box's vertices: the quasi-convex problem min γ s.t. X_kᵀ P X_k ⪯ γ² P (P = W², X_k = G − I at
    samples; a common quadratic contraction of the X_k) by bisection, on cutting planes (start from
    :data:`FIT_SAMPLES` samples, add the :data:`FIT_EXTREMES` worst of :data:`FIT_CHECK` each round).
    Returns (W, 'fit') or, when the fit does no better than M0(q_c)^½ on the check samples, that
    weight and 'center'. An aid to the choice of W only: :func:`disturbance_bounds` bounds δ in it."""
    from .search import sobol_points

    n = robot.n
    ql, qh, vl, vh = domain.state_box()
    W0, W0i = _sqrtm(dynamics_of(robot).mass_at(0.5 * (ql + qh)))
    if domain.is_path:  # G depends on q alone: the path tube's q
        Q = np.ascontiguousarray(domain.sample(FIT_CHECK, np.random.default_rng(seed_stream(seed, 12)))[0])
    else:
        Q = sobol_points(ql, qh, seed_stream(seed, 12), 0, FIT_CHECK)
    verts = parameter_vertices(parameters, n, seed=seed)
    X = -disturbance_terms(robot, parameters, Q, np.zeros_like(Q), verts).gain.reshape(-1, n, n)
    best, best_g, how = (W0, W0i), float(_weighted_norms(W0, W0i, X).max()), "center"
    idx = set(range(0, len(X), max(1, len(X) // FIT_SAMPLES)))
    cur = best
    for _ in range(FIT_ROUNDS):
        idx |= set(np.argsort(_weighted_norms(*cur, X))[-FIT_EXTREMES:].tolist())
        got = _contraction_weight(X[sorted(idx)], max(best_g, 1e-6) * 1.01)
        if got is None:
            break
        cur = _sqrtm(got[0])
        g = float(_weighted_norms(*cur, X).max())
        if g < best_g:
            best, best_g, how = cur, g, "fit"
    W = best[0] / np.sqrt(np.linalg.eigvalsh(best[0] @ best[0])[-1])  # scale is free: ‖W‖₂ = 1
    return 0.5 * (W + W.T), how


def _sqrtm(M) -> tuple[np.ndarray, np.ndarray]:
    w, U = np.linalg.eigh(0.5 * (M + M.T))
    return (U * np.sqrt(w)) @ U.T, (U / np.sqrt(w)) @ U.T


def disturbance_bounds(robot, domain: Domain, parameters: ParameterSet, *, weight=None, samples: int = 20_000,
                       seed: int = 0, progress=None, validate: int | None = None, refine: bool = True,
                       n_jobs: int | None = None, backend: str | None = None) -> Disturbance:
    """Bounds of the payload / parameter disturbance over ``domain`` and every parameter of ``parameters``.

    Returns a :class:`Disturbance`: d_bar (n,) [rad/s²] with |d_i| ≤ d_bar_i and delta with
    ‖W (G − I) W⁻¹‖₂ ≤ delta, both over the domain's states (its state box: d and G depend on
    (q, v) only), its desired accelerations (``domain.ad_lower``, ``ad_upper``: required) and the
    parameter box (vertices and interior, module docstring), searched as :mod:`.search` does
    (``samples`` Sobol points of (q, v, θ), refinement, adversarial pass, the shared margin rule)
    and checked on ``validate`` (default ``samples``; 0 skips) held-out points. ``weight``: W
    (n, n) symmetric positive definite; None: M0(q_c)^½, q_c the centre of the state box's q range;
    'fit': :func:`fit_weight` (a common contraction weight of the sampled G − I).
    δ ≥ 1 is returned as found (no certificate can use it). ``progress``: rich bars (terminal only).
    """
    validate = samples if validate is None else validate
    check_search_options(samples, seed, DEFAULT_MARGIN, validate, 0.0)
    if not isinstance(domain, Domain):
        raise InputError(f"domain must be a ctpdc.Domain, got {type(domain).__name__}")
    if domain.n != robot.n:
        raise InputError(f"domain has {domain.n} joints but robot {robot.name!r} has {robot.n}")
    if not isinstance(parameters, ParameterSet):
        raise InputError(f"parameters must be a ParameterSet, got {type(parameters).__name__}")
    if parameters.empty:
        raise InputError("parameters: the set has no payload and no relative error: there is no disturbance to bound")
    if not domain.has_accelerations:
        raise InputError("a payload or inertia-error design bounds the disturbance over the desired accelerations too, "
                         "and this domain has no bounds for them [rad/s^2]: give them with "
                         "Domain.tube(q_d, v_d, e_max, edot_max, a=a_d) or "
                         "Domain.from_robot(robot, a_lower=..., a_upper=...)")
    n = robot.n
    t0 = time.perf_counter()
    ql, qh, vl, vh = domain.state_box()
    if weight is None:
        W, Wi = _sqrtm(dynamics_of(robot).mass_at(0.5 * (ql + qh)))
    elif isinstance(weight, str):
        if weight != "fit":
            raise InputError(f"weight must be None, 'fit' or a symmetric positive definite matrix, got {weight!r}")
        W = fit_weight(robot, domain, parameters, seed=seed)[0]
        Wi = np.linalg.inv(W)
    else:
        W = np.asarray(weight, float)
        if W.shape != (n, n) or not np.all(np.isfinite(W)) or np.max(np.abs(W - W.T)) > 1e-12 * np.abs(W).max() \
                or np.linalg.eigvalsh(0.5 * (W + W.T))[0] <= 0:
            raise InputError(f"weight must be a symmetric positive definite ({n}, {n}) matrix")
        W = 0.5 * (W + W.T)
        Wi = np.linalg.inv(W)
    model = parameter_model(robot, parameters)
    plo, phi_ = parameters.box(n)
    searched = np.flatnonzero(phi_ > plo)
    verts = parameter_vertices(parameters, n, seed=seed)
    feats = DisturbanceFeatures(model, 0.5 * (domain.ad_lower + domain.ad_upper),
                                0.5 * (domain.ad_upper - domain.ad_lower), W, Wi, verts, 0.5 * (plo + phi_), searched,
                                domain if domain.is_path else None)
    slo, shi = DisturbanceFeatures.search_box(domain)
    lo = np.concatenate([slo, plo[searched]])
    hi = np.concatenate([shi, phi_[searched]])
    progress = bool(progress)
    what = "payload bounds"
    F = np.arange(n + 1)
    with one_blas_thread():
        pre = sample_extremes(robot, feats, lo, hi, samples=samples, seed=seed, n_jobs=n_jobs, backend=backend,
                              progress=progress, what=what)
        top = pre.sampled_max.copy()
        excess = np.zeros(n + 1)
        if refine:
            _, top, _ = refine_extremes(robot, feats, lo, hi, pre, F, n_jobs, backend, progress, 2,
                                        random_starts=DEFAULT_RANDOM_STARTS, seed=seed, signs=(-1,))
            adv = adversarial_pass(robot, feats, lo, hi, F, np.zeros(n + 1), top, starts=DEFAULT_ADVERSARIAL_STARTS,
                                   seed=seed, n_jobs=n_jobs, backend=backend, progress=progress, signs=(-1,))
            top, excess = adv.maximum, adv.excess
        margin = margin_from_excess(DEFAULT_MARGIN, DEFAULT_MARGIN_FACTOR, excess)
        bound = top * (1.0 + margin)
        outside, vmax = 0, None
        if validate:
            cnt, _, vmax = held_out(robot, feats, lo, hi, count=validate, seed=seed,
                                    check_lo=np.full((1, n + 1), -np.inf), check_hi=bound[None], n_jobs=n_jobs,
                                    backend=backend, progress=progress, what=what)
            outside = int(cnt[0])
    return Disturbance(d_bar=bound[:n], delta=float(bound[n]), weight=W, parameters=parameters, samples=int(samples),
                       margin=float(margin), reached=top, vertices=len(verts), validate=int(validate),
                       validation_outside=outside, validation_max=vmax, seconds=time.perf_counter() - t0)
