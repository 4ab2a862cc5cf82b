"""A convex (polytopic) model of the mass matrix M(q) for the descriptor design (DESIGN.md §7).

    M(q) = M_c + Σ_l φ_l H_l,   φ ∈ [lower, upper] (box),   φ = L m + c,

with m the upper-triangle entries of M (m_k = M[i, j], i ≤ j, row-major) over
the q box of the domain (a tube: its state box, a valid over-approximation).
Constant entries go to M_c; affine dependence among the others is removed
as in :mod:`.reduction` (φ are independent entries of M themselves, e.g. for
the RR arm M depends on cos q2 only: one parameter, φ = M[0,0]). Bounds of φ
come from the same search as the sector bounds (:mod:`.search`: sampling, multistart refinement,
adversarial pass, margin = max(floor, 2 × the largest adversarial excess), held-out validation),
or, for arms of up to 3 joints, from a proof (:mod:`.proof`; the constant entries and the
reduction m = z0 + T φ are then identities of the exact expansion): :attr:`MassPolytope.kind`. The descriptor LMI needs every vertex M(φ^i) ≻ 0:
:attr:`MassPolytope.min_vertex_eigenvalue` and :attr:`MassPolytope.positive_definite`
say whether they are. Units: kg·m² (revolute), kg (prismatic).

This module owns the two models of M(q): :class:`MassPolytope` (an affine family over a
box, :mod:`.family`, with the search record of :func:`mass_model`) and :class:`MassBall`
(the norm-bounded model of :func:`mass_ball`, its own type). Tell them apart with
``isinstance``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..dynamics import dynamics_of
from ..errors import InputError
from ..parallel import clarabel_settings
from .proof import DEFAULT_MAX_CELLS, DEFAULT_PROOF_TOL, Expansion, enclose, expansion
from .search import (DEFAULT_ADVERSARIAL_STARTS, DEFAULT_CONST_TOL, DEFAULT_MARGIN, DEFAULT_MARGIN_FACTOR,
                     DEFAULT_RANDOM_STARTS, adversarial_pass, check_search_options, held_out, margin_from_excess,
                     one_blas_thread, refine_extremes, sample_extremes, seed_stream, sobol_points)
from .family import MAX_VERTEX_PARAMETERS, AffineFamily
from .domain import Domain
from .reduction import find_reduction

__all__ = ["MassPolytope", "MassModel", "mass_model", "MassBall", "mass_ball"]


#: The search record of :func:`mass_model` a :class:`MassPolytope` may carry (all or none).
SEARCH_FIELDS = ("entries", "L", "c", "sampled_lower", "sampled_upper", "refined_lower", "refined_upper",
                 "margin", "validation_outside", "validate", "reduction_residual")
#: Largest r for which an unknown min_vertex_eigenvalue is computed from the 2^r vertices.
PD_CHECK_PARAMETERS = 16


@dataclass(frozen=True, eq=False)
class MassPolytope:
    """M(φ) = M_c + Σ_l φ_l H_l over lower ≤ φ ≤ upper: the polytopic model of M(q).

    An affine matrix family over a box (``family``, an
    :class:`~ctpdc.embedding.family.AffineFamily`, by composition: it owns the vertices,
    memberships and weights), plus the optional record of the search that built it
    (:func:`mass_model`). Without the record (e.g. a design file's affine form) φ(M) is the
    least-squares solution of M − M_c = Σ φ_l H_l.

    Attributes
    ----------
    M_const : (n, n)            M_c (symmetric)
    H : (r, n, n)               symmetric basis matrices
    lower, upper : (r,)         parameter bounds (margin included)
    names : tuple[str]          e.g. "M[0,0]" (default "phi0", "phi1", ...)
    n : int                     joints (from M_const when not given)
    min_vertex_eigenvalue : float | None   smallest eigenvalue of M over all vertices
    kind : str | None           'proven' | 'searched' (how :func:`mass_model` got the φ bounds), None unknown
    positive_definite : bool | None        every vertex M(φ^i) ≻ 0 (needed by the descriptor LMI)
    the search record (all given or none, :data:`SEARCH_FIELDS`):
    entries : (t, 2) int        (row, col), row ≤ col: the non-constant upper-triangle entries m
    L : (r, t), c : (r,)        φ = L m + c
    sampled_lower, sampled_upper, refined_lower, refined_upper : (r,)
    margin : float              fraction of each span added on both sides (0 when proven)
    validation_outside : int    held-out q samples with some φ outside [lower, upper]
    validate : int
    reduction_residual : float  largest held-out |m − reconstruction| / span
    """

    M_const: np.ndarray
    H: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    names: tuple = ()
    n: int | None = None
    entries: np.ndarray | None = None
    L: np.ndarray | None = None
    c: np.ndarray | None = None
    sampled_lower: np.ndarray | None = None
    sampled_upper: np.ndarray | None = None
    refined_lower: np.ndarray | None = None
    refined_upper: np.ndarray | None = None
    margin: float | None = None
    validation_outside: int | None = None
    validate: int | None = None
    reduction_residual: float | None = None
    min_vertex_eigenvalue: float | None = None
    positive_definite: bool | None = None
    kind: str | None = None

    def __post_init__(self):
        M = np.asarray(self.M_const, float)
        if M.ndim != 2 or M.shape[0] != M.shape[1]:
            raise InputError(f"MassPolytope: M_const must be square, got shape {M.shape}")
        n = M.shape[0]
        if self.n is not None and int(self.n) != n:
            raise InputError(f"MassPolytope: M_const has shape {M.shape}, expected ({self.n}, {self.n})")
        lower = np.asarray(self.lower, float).reshape(-1)
        r = lower.shape[0]
        H = np.asarray(self.H, float)
        if H.size != r * n * n:
            raise InputError(f"MassPolytope: H has shape {H.shape}, expected ({r}, {n}, {n})")
        names = tuple(str(x) for x in self.names) if self.names else tuple(f"phi{l}" for l in range(r))
        try:
            family = AffineFamily(M, H.reshape(r, n, n), lower, self.upper, names)
        except InputError as exc:
            raise InputError(f"MassPolytope: {str(exc).split(': ', 1)[-1]}") from None
        given = [k for k in SEARCH_FIELDS if getattr(self, k) is not None]
        if given and len(given) != len(SEARCH_FIELDS):
            missing = sorted(set(SEARCH_FIELDS) - set(given))
            raise InputError(f"MassPolytope: the search record needs all of its fields; missing {', '.join(missing)}")
        for k, v in (("n", n), ("M_const", M), ("H", family.basis), ("lower", family.lower),
                     ("upper", family.upper), ("names", names), ("family", family)):
            object.__setattr__(self, k, v)
        if given:
            ent = np.asarray(self.entries, int).reshape(-1, 2)
            shapes = {"L": (np.shape(self.L), (r, len(ent))), "c": (np.shape(self.c), (r,))}
            for what, (got, want) in shapes.items():
                if tuple(got) != want:
                    raise InputError(f"MassPolytope: {what} has shape {tuple(got)}, expected {want}")
            object.__setattr__(self, "entries", ent)

    @property
    def r(self) -> int:
        """Number of parameters φ."""
        return self.family.p

    @property
    def searched(self) -> bool:
        """Whether the polytope carries the search record of :func:`mass_model`."""
        return self.entries is not None

    def M(self, phi) -> np.ndarray:
        """M(φ) = M_c + Σ φ_l H_l; φ (..., r) → (..., n, n)."""
        return self.family.at(phi)

    def center_matrix(self) -> np.ndarray:
        """M at the centre of the φ box, (n, n) (as :meth:`MassBall.center_matrix`)."""
        return self.family.center()

    def parameters(self, M) -> np.ndarray:
        """φ from mass matrices M (..., n, n) → (..., r): φ = L m + c with the upper-triangle
        entries m (search record), else by least squares on M − M_c = Σ φ_l H_l."""
        M = np.asarray(M, float)
        if self.entries is not None:
            m = M[..., self.entries[:, 0], self.entries[:, 1]]
            return m @ np.asarray(self.L, float).T + np.asarray(self.c, float)
        pinv = self.__dict__.get("_H_pinv")
        if pinv is None:
            pinv = np.linalg.pinv(self.H.reshape(self.r, -1))
            object.__setattr__(self, "_H_pinv", pinv)
        return (M - self.M_const).reshape(M.shape[:-2] + (-1,)) @ pinv

    def memberships(self, phi) -> np.ndarray:
        """(w₀ˡ, w₁ˡ) per parameter, clipped to [0, 1]; φ (..., r) → (..., r, 2)."""
        return self.family.memberships(phi)

    def weights(self, phi) -> np.ndarray:
        """Vertex weights (tensor product, order of :func:`vertex_bits`); φ (..., r) → (..., 2^r)."""
        return self.family.weights(phi)

    def vertex_parameters(self) -> np.ndarray:
        """φ at every vertex, (2^r, r)."""
        return self.family.vertex_parameters()

    def vertices(self) -> np.ndarray:
        """M at every vertex, (2^r, n, n)."""
        return self.family.vertices()

    def vertex_definiteness(self) -> tuple[bool | None, float | None]:
        """(positive definite?, smallest vertex eigenvalue): the stored values, else computed from
        the vertices when r ≤ :data:`PD_CHECK_PARAMETERS`, else (None, None) (unknown)."""
        pd, lam = self.positive_definite, self.min_vertex_eigenvalue
        if pd is None and self.r <= PD_CHECK_PARAMETERS:
            Mv = self.vertices()
            lam = float(np.linalg.eigvalsh(0.5 * (Mv + np.swapaxes(Mv, 1, 2)))[:, 0].min())
            pd = lam > 0
        return pd, lam

    def summary(self) -> str:
        pd, lam = self.positive_definite, self.min_vertex_eigenvalue
        what = ("all vertices positive definite" if pd else "NOT all vertices positive definite: the descriptor "
                "design needs PD vertices (shrink the margin/domain)" if pd is not None else "vertices not checked")
        lam = "n/a" if lam is None else f"{lam:.6g}"
        return (f"mass model: {self.r} parameter(s) {', '.join(self.names)}, 2^{self.r} vertices, "
                f"min vertex eigenvalue {lam} ({what})")

    def affine_dict(self) -> dict:
        """The affine description (M_const, H, lower, upper, names) as lists: enough to rebuild
        every use a design makes of the polytope."""
        return {"M_const": self.M_const.tolist(), "H": self.H.tolist(), "lower": self.lower.tolist(),
                "upper": self.upper.tolist(), "names": list(self.names)}

    def to_dict(self) -> dict:
        """The full record of a searched polytope (the 'native' form of a design file);
        the affine form (:meth:`affine_dict`) without the search record."""
        if not self.searched:
            return self.affine_dict()
        d = {k: getattr(self, k) for k in ("n", "margin", "validation_outside", "validate", "reduction_residual",
                                             "min_vertex_eigenvalue", "positive_definite")}
        if self.kind is not None:  # records written before the kind existed save back unchanged
            d["kind"] = self.kind
        for k in ("M_const", "H", "lower", "upper", "entries", "L", "c", "sampled_lower", "sampled_upper",
                  "refined_lower", "refined_upper"):
            d[k] = np.asarray(getattr(self, k)).tolist()
        d["names"] = list(self.names)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "MassPolytope":
        """Inverse of :meth:`to_dict` (either form)."""
        if "entries" not in d:
            return cls(**{k: d[k] for k in ("M_const", "H", "lower", "upper")}, names=tuple(d.get("names", ())))
        n, r = int(d["n"]), len(d["names"])
        ent = np.asarray(d["entries"], int).reshape(-1, 2)
        arr = lambda k: np.asarray(d[k], float)  # noqa: E731
        return cls(n=n, M_const=arr("M_const").reshape(n, n), H=arr("H").reshape(r, n, n),
                   lower=arr("lower"), upper=arr("upper"), names=tuple(d["names"]), entries=ent,
                   L=arr("L").reshape(r, len(ent)), c=arr("c"), sampled_lower=arr("sampled_lower"),
                   sampled_upper=arr("sampled_upper"), refined_lower=arr("refined_lower"),
                   refined_upper=arr("refined_upper"), margin=float(d["margin"]),
                   validation_outside=int(d["validation_outside"]), validate=int(d["validate"]),
                   reduction_residual=float(d["reduction_residual"]),
                   min_vertex_eigenvalue=float(d["min_vertex_eigenvalue"]),
                   positive_definite=bool(d["positive_definite"]), kind=d.get("kind"))


#: The name :func:`mass_model`'s result had before the polytope types were merged.
MassModel = MassPolytope


def mass_model(robot, domain: Domain, *, samples: int = 20_000, seed: int = 0, margin: float = DEFAULT_MARGIN,
               refine: bool = True, validate: int = 20_000, n_jobs: int | None = None,
               backend: str | None = None, progress: bool = False, const_tol: float = DEFAULT_CONST_TOL,
               reduce_samples: int = 512, reduce_tol: float = 1e-9, refine_starts: int = 2,
               prove: bool = True) -> MassPolytope:
    """The convex model of M(q) over the q box of ``domain`` (see the module docstring).

    Parameters as :func:`ctpdc.sector_bounds`; ``samples``/``validate`` count q samples; ``margin`` is
    the floor of the searched margin (max(floor, 2 × the largest adversarial excess)); ``prove``:
    prove the bounds when the arm allows it (:mod:`.proof`; ``kind`` says which).
    """
    check_search_options(samples, seed, margin, validate, const_tol, refine_starts)
    if not isinstance(domain, Domain):
        raise InputError(f"domain must be a ctpdc.Domain, got {type(domain).__name__}")
    if domain.n != robot.n:
        raise InputError(f"domain has {domain.n} joints but robot {robot.name!r} has {robot.n}")
    if isinstance(reduce_samples, bool) or not isinstance(reduce_samples, int) or reduce_samples < 1:
        raise InputError(f"mass_model: reduce_samples must be a positive integer, got {reduce_samples!r}")
    with one_blas_thread():
        return _mass_model(robot, domain, samples, seed, margin, refine, validate, n_jobs, backend, progress,
                           const_tol, reduce_samples, reduce_tol, refine_starts, bool(prove))


def _mass_model(robot, domain, samples, seed, margin, refine, validate, n_jobs, backend, progress,
                const_tol, reduce_samples, reduce_tol, refine_starts, prove) -> MassPolytope:
    n = robot.n
    ql, qh, _, _ = domain.state_box()
    iu, ju = np.triu_indices(n)
    tri = iu * n + ju                                   # flat indices of the upper triangle
    pre = sample_extremes(robot, "mass", ql, qh, samples=samples, seed=seed, n_jobs=n_jobs, backend=backend,
                          progress=progress, what="mass model")
    fmin, fmax = pre.sampled_min[tri], pre.sampled_max[tri]
    scale = max(1.0, float(np.abs(np.r_[fmin, fmax]).max()))
    sched = np.flatnonzero(fmax - fmin > const_tol * scale)   # into the triangle
    const = np.setdiff1d(np.arange(len(tri)), sched)
    M_c = np.zeros((n, n))
    cval = 0.5 * (fmin + fmax)
    for k in const:
        M_c[iu[k], ju[k]] = M_c[ju[k], iu[k]] = cval[k]
    entries = np.stack([iu[sched], ju[sched]], axis=1).reshape(-1, 2)
    t = len(sched)
    if t == 0:
        raise InputError(f"mass_model: M(q) of {robot.name!r} is constant over this domain; "
                         "use the constant matrix directly")
    # reduction: φ = independent entries among the scheduled ones
    def msamples(s):
        X = sobol_points(ql, qh, s, 0, reduce_samples)
        return dynamics_of(robot).mass(X).reshape(len(X), -1)[:, tri[sched]]
    span0 = fmax[sched] - fmin[sched]
    if t > 1:
        red = find_reduction(msamples(seed_stream(seed, 2)), msamples(seed_stream(seed, 3)), span0,
                             tol=reduce_tol)
        sel, T, z0, resid = red.selected, red.T, red.z0, red.residual
        if not red.exact:  # no exact reduction: every scheduled entry is a parameter
            sel = np.arange(t)
    else:
        sel, T, z0, resid = np.array([0]), np.ones((1, 1)), np.zeros(1), 0.0
    if len(sel) == t:
        sel, T, z0, resid = np.arange(t), np.eye(t), np.zeros(t), 0.0
    feat = tri[sched][sel]                              # raw features of the parameters φ
    rmn, rmx = pre.sampled_min.copy(), pre.sampled_max.copy()
    excess = np.zeros(len(feat))
    if refine:
        rmn, rmx, _ = refine_extremes(robot, "mass", ql, qh, pre, feat, n_jobs, backend, progress,
                                     refine_starts, random_starts=DEFAULT_RANDOM_STARTS, seed=seed)
        adv = adversarial_pass(robot, "mass", ql, qh, feat, rmn, rmx, starts=DEFAULT_ADVERSARIAL_STARTS,
                               seed=seed, n_jobs=n_jobs, backend=backend, progress=progress)
        rmn, rmx, excess = adv.minimum, adv.maximum, adv.excess
    s_lo, s_hi = pre.sampled_min[feat], pre.sampled_max[feat]
    r_lo, r_hi = rmn[feat], rmx[feat]
    span = r_hi - r_lo
    enc = _prove_mass(robot, ql, qh, seed, tri, sched, const, cval, sel, T, z0, feat, rmn, rmx) if prove else None
    if enc is not None:
        lower, upper, margin, kind = enc.lower, enc.upper, 0.0, "proven"
    else:
        margin = margin_from_excess(margin, DEFAULT_MARGIN_FACTOR, excess)
        lower, upper, kind = r_lo - margin * span, r_hi + margin * span, "searched"
    outside = 0
    if validate:
        F = n * n
        chk_lo, chk_hi = np.full((1, F), -np.inf), np.full((1, F), np.inf)
        chk_lo[0, feat], chk_hi[0, feat] = lower, upper
        cnt, _, _ = held_out(robot, "mass", ql, qh, count=validate, seed=seed, check_lo=chk_lo, check_hi=chk_hi,
                              n_jobs=n_jobs, backend=backend, progress=progress, what="mass model")
        outside = int(cnt[0])
    # M(φ) = M_c + Σ_j z0_j S_j + Σ_l φ_l Σ_j T_jl S_j, S_j symmetric unit at entries[j]
    S = np.zeros((t, n, n))
    S[np.arange(t), entries[:, 0], entries[:, 1]] = 1.0
    S[np.arange(t), entries[:, 1], entries[:, 0]] = 1.0
    M_c = M_c + np.tensordot(z0, S, axes=1)
    H = np.tensordot(T.T, S, axes=1)
    r = len(sel)
    L = np.zeros((r, t))
    L[np.arange(r), sel] = 1.0
    names = tuple(f"M[{entries[k, 0]},{entries[k, 1]}]" for k in sel)
    if r <= MAX_VERTEX_PARAMETERS:
        lam = float(np.min(np.linalg.eigvalsh(AffineFamily(M_c, H, lower, upper, names).vertices())))
    else:  # too many vertices to list: the box's worst case by interval bound (a lower bound)
        lam = float(np.linalg.eigvalsh(M_c + np.tensordot(0.5 * (lower + upper), H, axes=1))[0]
                    - np.sum(0.5 * (upper - lower) * np.abs(np.linalg.eigvalsh(H)).max(-1)))
    return MassPolytope(n=n, M_const=M_c, H=H, lower=lower, upper=upper, names=names, entries=entries, L=L,
                        c=np.zeros(r), sampled_lower=s_lo, sampled_upper=s_hi, refined_lower=r_lo,
                        refined_upper=r_hi, margin=float(margin), validation_outside=outside,
                        validate=int(validate), reduction_residual=float(resid), min_vertex_eigenvalue=lam,
                        positive_definite=bool(lam > 0), kind=kind)


def _prove_mass(robot, ql, qh, seed, tri, sched, const, cval, sel, T, z0, feat, rmn, rmx):
    """The proof of the polytope (:mod:`.proof`): the constant entries are constant and the reduction
    m = z0 + T φ is an identity (both read off the exact expansion's coefficients, to the rounding
    allowance), and the enclosure of φ. None when the arm or the budget does not allow it."""
    exp = expansion(robot, "mass", ql, qh, seed=seed)
    if not isinstance(exp, Expansion):
        return None
    C = exp.C.reshape(exp.C.shape[0], -1)
    unit = np.zeros(C.shape[1])
    unit[0] = 1.0                               # the constant basis function (index 0 on every axis)
    scale = max(1.0, float(np.max(np.abs(C))))
    for k in const:                             # a constant entry: no coefficient but the constant one
        if np.max(np.abs(C[tri[k]] - cval[k] * unit)) > 1e-9 * scale:
            return None
    ident = C[tri[sched]] - z0[:, None] * unit - T @ C[feat]
    if np.max(np.abs(ident)) > 1e-9 * scale:
        return None
    span = np.maximum(rmx[feat] - rmn[feat], 0.0)
    enc = enclose(exp, feat, ql, qh, attained_min=rmn[feat], attained_max=rmx[feat],
                  tol=np.maximum(DEFAULT_PROOF_TOL * span, 1e-12 * scale), max_cells=DEFAULT_MAX_CELLS)
    return enc if enc.complete else None


# =============================================================================================
# the norm-bounded (ball) model: M(q) = M0 + M0^{1/2} Δ(q) M0^{1/2}, ‖Δ‖₂ ≤ δ < 1
# =============================================================================================
#: Bisection tolerance on log κ when choosing M0 (relative, ~1 %).
BALL_KAPPA_TOL = 5e-2
#: Samples (of ``samples``) used by the SDP that chooses M0.
BALL_SDP_SAMPLES = 128
#: Extreme samples added per side and round, and the rounds of the cutting-plane loop.
BALL_SDP_EXTREMES = 16
BALL_SDP_ROUNDS = 2


@dataclass(frozen=True, eq=False)
class MassBall:
    """A congruence-scaled norm-bounded model of M(q) over the q box of a domain:

        M(q) = M0 + M0^{1/2} Δ(q) M0^{1/2},   Δ symmetric,   ‖Δ(q)‖₂ ≤ δ < 1,

    equivalently the generalized eigenvalues of (M(q), M0) lie in [1 − δ, 1 + δ]. Every
    matrix of the set is positive definite (δ < 1), however badly M(q) is conditioned.
    Built by :func:`mass_ball`; used by the descriptor LMI through the Petersen lemma
    (:mod:`ctpdc.synthesis.lmi`). Units of M0: kg·m² (revolute), kg (prismatic).

    Attributes
    ----------
    n : int
    M0 : (n, n)                 the centre, symmetric positive definite
    delta : float               the radius δ = (b − a)/(b + a) < 1 (margin included)
    lower, upper : float        1 − δ and 1 + δ: bounds of the generalized eigenvalues of (M(q), M0)
    sampled_lower, sampled_upper : float   their extremes over the sampled q (relative to M0)
    refined_lower, refined_upper : float   after bounded local optimization (≤ / ≥ the sampled ones)
    margin : float              safety margin, a fraction of log(refined_upper / refined_lower)
                                added on both sides (multiplicatively, so lower stays > 0)
    samples : int               q samples of the search
    center : str                how M0 was chosen: 'sdp' (min κ over the samples) or 'mean'
    validate : int              held-out q samples
    validation_outside : int    held-out samples with ‖Δ(q)‖₂ > δ
    validation_max : float      largest held-out ‖Δ(q)‖₂
    """

    n: int
    M0: np.ndarray
    delta: float
    lower: float
    upper: float
    sampled_lower: float
    sampled_upper: float
    refined_lower: float
    refined_upper: float
    margin: float
    samples: int
    center: str
    validate: int
    validation_outside: int
    validation_max: float

    def __post_init__(self):
        M0 = np.asarray(self.M0, float)
        if M0.shape != (self.n, self.n) or not np.all(np.isfinite(M0)):
            raise InputError(f"MassBall: M0 must be a finite ({self.n}, {self.n}) matrix, got shape {M0.shape}")
        if np.max(np.abs(M0 - M0.T)) > 1e-12 * max(1.0, np.max(np.abs(M0))):
            raise InputError("MassBall: M0 must be symmetric")
        object.__setattr__(self, "M0", 0.5 * (M0 + M0.T))
        if np.linalg.eigvalsh(self.M0)[0] <= 0:
            raise InputError("MassBall: M0 must be positive definite")
        if not (math.isfinite(self.delta) and 0 <= self.delta < 1):
            raise InputError(f"MassBall: delta must lie in [0, 1), got {self.delta!r}")

    @property
    def positive_definite(self) -> bool:
        """Every matrix of the ball is positive definite (δ < 1): always True."""
        return True

    def center_matrix(self) -> np.ndarray:
        """The ball's centre M0, (n, n) (as :meth:`MassPolytope.center_matrix`)."""
        return self.M0

    @property
    def kappa(self) -> float:
        """(1 + δ)/(1 − δ): the spread of M(q) relative to M0 the ball covers."""
        return (1 + self.delta) / (1 - self.delta)

    def sqrt(self) -> np.ndarray:
        """M0^{1/2} (symmetric), (n, n)."""
        w, U = np.linalg.eigh(self.M0)
        return (U * np.sqrt(w)) @ U.T

    def inv_sqrt(self) -> np.ndarray:
        """M0^{−1/2} (symmetric), (n, n)."""
        w, U = np.linalg.eigh(self.M0)
        return (U / np.sqrt(w)) @ U.T

    def deviation(self, M) -> np.ndarray:
        """‖M0^{−1/2} (M − M0) M0^{−1/2}‖₂ for mass matrices M (..., n, n) → (...)."""
        Wi = self.inv_sqrt()
        D = Wi @ (np.asarray(M, float) - self.M0) @ Wi
        ev = np.linalg.eigvalsh(0.5 * (D + np.swapaxes(D, -1, -2)))
        return np.maximum(-ev[..., 0], ev[..., -1])

    def contains(self, M) -> np.ndarray:
        """Whether M (..., n, n) lies in the ball (‖Δ‖₂ ≤ δ) → bool (...)."""
        return self.deviation(M) <= self.delta

    def summary(self) -> str:
        return (f"mass model: norm-bounded ball M0 + M0^½ Δ M0^½, ‖Δ‖ ≤ δ = {self.delta:.4g} "
                f"(κ = {self.kappa:.4g}, M0 by {self.center}, margin {self.margin:g}; "
                f"held-out {self.validation_outside} / {self.validate} outside, max ‖Δ‖ {self.validation_max:.4g})")

    def to_dict(self) -> dict:
        d = {k: getattr(self, k) for k in ("n", "delta", "lower", "upper", "sampled_lower", "sampled_upper",
                                             "refined_lower", "refined_upper", "margin", "samples", "center",
                                             "validate", "validation_outside", "validation_max")}
        d["kind"] = "ball"
        d["M0"] = self.M0.tolist()
        return {k: (float(v) if isinstance(v, (float, np.floating)) else v) for k, v in d.items()}

    @classmethod
    def from_dict(cls, d: dict) -> "MassBall":
        try:
            n = int(d["n"])
            f = {k: float(d[k]) for k in ("delta", "lower", "upper", "sampled_lower", "sampled_upper",
                                           "refined_lower", "refined_upper", "margin", "validation_max")}
            return cls(n=n, M0=np.asarray(d["M0"], float).reshape(n, n), samples=int(d["samples"]),
                       center=str(d["center"]), validate=int(d["validate"]),
                       validation_outside=int(d["validation_outside"]), **f)
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(f"MassBall: malformed record ({exc})") from None


def _mass_batch(robot, Q) -> np.ndarray:
    """M(q) (symmetrized) at the rows of Q (B, n) → (B, n, n), from the dynamics core."""
    return dynamics_of(robot).mass(np.ascontiguousarray(Q, dtype=float))


def _gen_eigs(M, Wi) -> np.ndarray:
    """Eigenvalues of Wi M Wi (Wi = M0^{−1/2}), (B, n)."""
    G = Wi @ M @ Wi
    return np.linalg.eigvalsh(0.5 * (G + np.swapaxes(G, 1, 2)))


def _isqrt(M0):
    w, U = np.linalg.eigh(0.5 * (M0 + M0.T))
    return (U / np.sqrt(w)) @ U.T


def _kappa_of(M, M0) -> float:
    ev = _gen_eigs(M, _isqrt(M0))
    return float(ev[:, -1].max() / ev[:, 0].min())


def _min_kappa_center(Ms: np.ndarray, kappa_hi: float, tol: float = BALL_KAPPA_TOL):
    """M0 minimizing κ = b/a with a M0 ⪯ M_s ⪯ b M0 over the samples M_s: bisection on κ of the
    convex feasibility problem Y ⪯ M_s ⪯ κ Y (Clarabel, assembled directly). Returns Y or None."""
    import clarabel
    import scipy.sparse as sp

    S, n = Ms.shape[0], Ms.shape[1]
    d = 1.0 / np.sqrt(np.mean(np.diagonal(Ms, axis1=1, axis2=2), axis=0))  # diagonal normalization
    Mh = d[None, :, None] * Ms * d[None, None, :]
    iu, ju = np.triu_indices(n)
    nv = len(iu)
    tri = ju * (ju + 1) // 2 + iu                      # Clarabel: upper triangle by columns
    w = np.where(iu == ju, 1.0, math.sqrt(2.0))
    ntri = nv
    sv = Mh[:, iu, ju] * w[None, :]                     # (S, ntri) in variable order
    bM = np.zeros((S, ntri))
    bM[:, tri] = sv
    rows = (np.arange(S)[:, None] * ntri + tri[None, :]).ravel()
    cols = np.tile(np.arange(nv), S)
    vals = np.tile(w, S)
    settings = clarabel_settings()
    cones = [clarabel.PSDTriangleConeT(n)] * (2 * S)
    P = sp.csc_matrix((nv, nv))
    c = np.zeros(nv)

    def feasible(kappa):
        # M_s − Y ⪰ 0: s = svec(M_s) − svec(Y);  κY − M_s ⪰ 0: s = −svec(M_s) + κ svec(Y)
        A = sp.csc_matrix((np.concatenate([vals, -kappa * vals]),
                           (np.concatenate([rows, S * ntri + rows]), np.concatenate([cols, cols]))),
                          shape=(2 * S * ntri, nv))
        b = np.concatenate([bM.ravel(), -bM.ravel()])
        sol = clarabel.DefaultSolver(P, c, A, b, cones, settings).solve()
        if str(sol.status).split(".")[-1] != "Solved":
            return None
        y = np.asarray(sol.x)
        Y = np.zeros((n, n))
        Y[iu, ju] = y
        Y[ju, iu] = y
        return Y

    hi = math.log(max(kappa_hi, 1.0 + 1e-9))
    lo = max(0.0, hi - math.log(8.0))  # search κ in [κ_hi / 8, κ_hi] (any feasible point is a valid M0)
    best = feasible(math.exp(hi) * (1 + tol))
    if best is None:
        return None
    hi = math.log(math.exp(hi) * (1 + tol))
    while hi - lo > tol:
        mid = 0.5 * (lo + hi)
        Y = feasible(math.exp(mid))
        if Y is None:
            lo = mid
        else:
            hi, best = mid, Y
    Y = best / d[:, None] / d[None, :]
    Y = 0.5 * (Y + Y.T)
    return Y if np.linalg.eigvalsh(Y)[0] > 0 else None


def _sdp_center(Ms, Mmean, k_mean, rounds: int = BALL_SDP_ROUNDS):
    """Cutting planes for the min-κ centre: solve on a subset of the samples (spread ones and the
    extremes for the current centre), add the extremes for the new centre, repeat; keep the best
    centre measured on all samples. Returns (M0, 'sdp' | 'mean')."""
    step = max(1, len(Ms) // BALL_SDP_SAMPLES)
    idx = set(range(0, len(Ms), step))
    best, best_k, how = Mmean, k_mean, "mean"
    cur = Mmean
    for _ in range(rounds):
        ev = _gen_eigs(Ms, _isqrt(cur))
        idx |= set(np.argsort(ev[:, 0])[:BALL_SDP_EXTREMES].tolist())
        idx |= set(np.argsort(ev[:, -1])[-BALL_SDP_EXTREMES:].tolist())
        Y = _min_kappa_center(Ms[sorted(idx)], best_k)
        if Y is None:
            break
        k = _kappa_of(Ms, Y)
        if k < best_k:
            best, best_k, how = Y, k, "sdp"
        cur = Y
    return best, how


#: Largest number of q-box corners the mass ball's refinement evaluates (2^12).
MAX_CORNERS = 4096


def _box_corners(ql, qh) -> np.ndarray:
    """The corners of the q box [ql, qh] (2^m, n) over its m non-degenerate joints, or (0, n)
    when there are more than :data:`MAX_CORNERS`."""
    free = np.flatnonzero(ql < qh)
    if 2 ** len(free) > MAX_CORNERS:
        return np.empty((0, len(ql)))
    bits = ((np.arange(2 ** len(free))[:, None] >> np.arange(len(free))[None, :]) & 1).astype(bool)
    C = np.tile(np.asarray(ql, float), (len(bits), 1))
    C[:, free] = np.where(bits, qh[free], ql[free])
    return C


def _refine_gen(robot, ql, qh, Wi, starts, sign, maxiter=60):
    """Bounded local optimization of λ_min (sign +1: minimize) or −λ_max (sign −1) of
    M0^{−1/2} M(q) M0^{−1/2} from the given q starts; returns the best value found."""
    from scipy.optimize import minimize

    dyn = dynamics_of(robot)
    fixed = ql == qh

    def f(q):
        M = dyn.mass_at(np.clip(q, ql, qh))
        ev = np.linalg.eigvalsh(Wi @ M @ Wi)
        return float(ev[0]) if sign > 0 else float(-ev[-1])

    best = math.inf
    bounds = [(a, b) for a, b in zip(ql, qh)]
    for q0 in starts:
        best = min(best, f(q0))
        if np.all(fixed):
            continue
        res = minimize(f, q0, method="L-BFGS-B", bounds=bounds, options={"maxiter": maxiter})
        best = min(best, float(res.fun), f(np.clip(res.x, ql, qh)))
    return best if sign > 0 else -best


def mass_ball(robot, domain: Domain, *, samples: int = 20_000, seed: int = 0, margin: float = DEFAULT_MARGIN,
              refine: bool = True, validate: int = 20_000, refine_starts: int = 4,
              center: str = "sdp") -> MassBall:
    """The norm-bounded model :class:`MassBall` of M(q) over the q box of ``domain`` (a tube:
    its state box, a valid over-approximation).

    1. M(q) at ``samples`` scrambled-Sobol q of the box;
    2. M0: ``center='sdp'`` minimizes κ = b/a with a M0 ⪯ M(q_s) ⪯ b M0 over a subset of the
       samples (bisection on κ, convex feasibility in M0), kept only if it beats the sample
       mean on all samples; ``'mean'`` takes the sample mean;
    3. a, b: the extreme generalized eigenvalues of (M(q), M0) over the samples, widened by a
       bounded local optimization (L-BFGS-B over the q box from the ``refine_starts`` most
       extreme samples), then by the safety margin ``margin`` (fraction of log(b/a), on both
       sides); M0 ← ((a + b)/2) M0, δ = (b − a)/(b + a);
    4. held-out Sobol samples (another stream) count ‖Δ(q)‖₂ > δ (reported, not used).
    """
    check_search_options(samples, seed, margin, validate, 0.0, refine_starts)
    if not isinstance(domain, Domain):
        raise InputError(f"domain must be a ctpdc.Domain, got {type(domain).__name__}")
    if domain.n != robot.n:
        raise InputError(f"domain has {domain.n} joints but robot {robot.name!r} has {robot.n}")
    if center not in ("sdp", "mean"):
        raise InputError(f"mass_ball: center must be 'sdp' or 'mean', got {center!r}")
    ql, qh, _, _ = domain.state_box()
    ql, qh = np.asarray(ql, float), np.asarray(qh, float)
    with one_blas_thread():
        Q = sobol_points(ql, qh, seed_stream(seed, 20), 0, samples)
        Ms = _mass_batch(robot, Q)
        lam_min = float(np.linalg.eigvalsh(Ms)[:, 0].min())
        if not lam_min > 0:
            raise InputError(f"mass_ball: M(q) of {robot.name!r} is not positive definite at a sample "
                             f"(λ_min = {lam_min:.3g}); check the URDF inertias")
        Mmean = Ms.mean(axis=0)
        M0, how = Mmean, "mean"
        k_mean = _kappa_of(Ms, Mmean)
        if center == "sdp" and k_mean > 1 + 1e-12:
            M0, how = _sdp_center(Ms, Mmean, k_mean)
        Wi = _isqrt(M0)
        ev = _gen_eigs(Ms, Wi)
        s_lo, s_hi = float(ev[:, 0].min()), float(ev[:, -1].max())
        r_lo, r_hi = s_lo, s_hi
        if refine:
            # starts: the most extreme samples and the most extreme corners of the q box (M(q)'s
            # extremes often sit at joint limits, where Sobol points rarely land: Panda's default
            # ball was left at q2 = q4 = lower limit by 1.4e-5 with sampled starts only)
            k = min(refine_starts, samples)
            C = _box_corners(ql, qh)
            evc = _gen_eigs(_mass_batch(robot, C), Wi) if len(C) else np.empty((0, robot.n))
            r_lo, r_hi = min(r_lo, float(evc[:, 0].min(initial=r_lo))), max(r_hi, float(evc[:, -1].max(initial=r_hi)))
            lo_starts = list(Q[np.argsort(ev[:, 0])[:k]]) + list(C[np.argsort(evc[:, 0])[:k]])
            hi_starts = list(Q[np.argsort(ev[:, -1])[::-1][:k]]) + list(C[np.argsort(evc[:, -1])[::-1][:k]])
            r_lo = min(r_lo, _refine_gen(robot, ql, qh, Wi, lo_starts, +1))
            r_hi = max(r_hi, _refine_gen(robot, ql, qh, Wi, hi_starts, -1))
        span = math.log(r_hi / r_lo)
        a, b = r_lo * math.exp(-margin * span), r_hi * math.exp(margin * span)
        c = 0.5 * (a + b)
        M0 = c * M0
        delta = (b - a) / (b + a)
        outside, vmax = 0, 0.0
        if validate:
            Qv = sobol_points(ql, qh, seed_stream(seed, 21), 0, validate)
            Wi0 = _isqrt(M0)
            dev = np.abs(_gen_eigs(_mass_batch(robot, Qv), Wi0) - 1.0).max(axis=1)
            outside, vmax = int(np.count_nonzero(dev > delta)), float(dev.max())
    return MassBall(n=robot.n, M0=M0, delta=float(delta), lower=1.0 - delta, upper=1.0 + delta,
                    sampled_lower=s_lo / c, sampled_upper=s_hi / c, refined_lower=r_lo / c,
                    refined_upper=r_hi / c, margin=float(margin), samples=int(samples), center=how,
                    validate=int(validate), validation_outside=outside, validation_max=vmax)
