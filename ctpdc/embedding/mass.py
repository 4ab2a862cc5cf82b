"""A convex (polytopic) model of the mass matrix M(q) for the descriptor design (DESIGN.md §7).

    M(q) = M_c + Σ_l φ_l H_l,   φ ∈ [lower, upper] (box),   φ = L m + c,

with m the upper-triangle entries of M (m_k = M[i, j], i ≤ j, row-major) over
the q box of the domain (a tube: its state box, a valid over-approximation).
Constant entries go to M_c; affine dependence among the others is removed
as in :mod:`.reduction` (φ are independent entries of M themselves, e.g. for
the RR arm M depends on cos q2 only: one parameter, φ = M[0,0]). Bounds of φ
come from the same sample + refine + margin + validate search as the sector
bounds. The descriptor LMI needs every vertex M(φ^i) ≻ 0:
:attr:`MassModel.min_vertex_eigenvalue` and :attr:`MassModel.positive_definite`
say whether they are. Units: kg·m² (revolute), kg (prismatic).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from .bounds import (DEFAULT_CONST_TOL, DEFAULT_MARGIN, _features, _one_blas_thread, _search, _seed_stream,
                     _validate, check_search_options, refine_extremes, sobol_points)
from .convex import MAX_VERTEX_PARAMETERS, vertex_bits
from .domain import Domain
from .reduction import find_reduction

__all__ = ["MassModel", "mass_model"]


@dataclass(frozen=True, eq=False)
class MassModel:
    """M(φ) = M_c + Σ_l φ_l H_l over lower ≤ φ ≤ upper.

    Attributes
    ----------
    n : int
    M_const : (n, n)            M_c (symmetric)
    H : (r, n, n)               symmetric basis matrices
    lower, upper : (r,)         parameter bounds (margin included)
    names : tuple[str]          e.g. "M[0,0]"
    entries : (t, 2) int        (row, col), row ≤ col: the non-constant upper-triangle entries m
    L : (r, t), c : (r,)        φ = L m + c
    sampled_lower, sampled_upper, refined_lower, refined_upper : (r,)
    margin : float              fraction of each span added on both sides
    validation_outside : int    held-out q samples with some φ outside [lower, upper]
    validate : int
    reduction_residual : float  largest held-out |m − reconstruction| / span
    min_vertex_eigenvalue : float   smallest eigenvalue of M over all vertices
    positive_definite : bool    every vertex M(φ^i) ≻ 0 (needed by the descriptor LMI)
    """

    n: int
    M_const: np.ndarray
    H: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    names: tuple
    entries: np.ndarray
    L: np.ndarray
    c: np.ndarray
    sampled_lower: np.ndarray
    sampled_upper: np.ndarray
    refined_lower: np.ndarray
    refined_upper: np.ndarray
    margin: float
    validation_outside: int
    validate: int
    reduction_residual: float
    min_vertex_eigenvalue: float
    positive_definite: bool

    def __post_init__(self):
        r, n, t = len(self.names), self.n, len(self.entries)
        shapes = {"M_const": (self.M_const.shape, (n, n)), "H": (self.H.shape, (r, n, n)),
                  "lower": (self.lower.shape, (r,)), "upper": (self.upper.shape, (r,)),
                  "L": (self.L.shape, (r, t)), "c": (self.c.shape, (r,))}
        for what, (got, want) in shapes.items():
            if tuple(got) != want:
                raise InputError(f"MassModel: {what} has shape {tuple(got)}, expected {want}")
        if np.any(~(self.lower < self.upper)):
            raise InputError("MassModel: every parameter needs lower < upper")

    @property
    def r(self) -> int:
        """Number of parameters φ."""
        return len(self.names)

    def M(self, phi) -> np.ndarray:
        """M(φ) = M_c + Σ φ_l H_l; φ (..., r) → (..., n, n)."""
        return self.M_const + np.tensordot(np.asarray(phi, float), self.H, axes=1)

    def parameters(self, M) -> np.ndarray:
        """φ = L m + c from mass matrices M (..., n, n) (upper triangle read) → (..., r)."""
        M = np.asarray(M, float)
        m = M[..., self.entries[:, 0], self.entries[:, 1]]
        return m @ self.L.T + self.c

    def memberships(self, phi) -> np.ndarray:
        """(w₀ˡ, w₁ˡ) per parameter, clipped to [0, 1]; φ (..., r) → (..., r, 2)."""
        w1 = np.clip((np.asarray(phi, float) - self.lower) / (self.upper - self.lower), 0.0, 1.0)
        return np.stack([1.0 - w1, w1], axis=-1)

    def weights(self, phi) -> np.ndarray:
        """Vertex weights (tensor product, order of :func:`vertex_bits`); φ (r,) → (2^r,)."""
        self._check_vertex_count()
        mu = self.memberships(phi)
        w = np.ones(1)
        for k in range(self.r):
            w = np.concatenate([w * mu[k, 0], w * mu[k, 1]])
        return w

    def vertex_parameters(self) -> np.ndarray:
        """φ at every vertex, (2^r, r)."""
        self._check_vertex_count()
        return np.where(vertex_bits(self.r) == 1, self.upper, self.lower)

    def vertices(self) -> np.ndarray:
        """M at every vertex, (2^r, n, n)."""
        return self.M(self.vertex_parameters())

    def _check_vertex_count(self):
        if self.r > MAX_VERTEX_PARAMETERS:
            raise InputError(f"MassModel: r = {self.r} parameters means 2^{self.r} vertices; too many")

    def summary(self) -> str:
        pd = "all vertices positive definite" if self.positive_definite else \
            "NOT all vertices positive definite: the descriptor design needs PD vertices (shrink the margin/domain)"
        return (f"mass model: {self.r} parameter(s) {', '.join(self.names)}, 2^{self.r} vertices, "
                f"min vertex eigenvalue {self.min_vertex_eigenvalue:.6g} ({pd})")

    def to_dict(self) -> dict:
        d = {k: getattr(self, k) for k in ("n", "margin", "validation_outside", "validate",
                                             "reduction_residual", "min_vertex_eigenvalue", "positive_definite")}
        for k in ("M_const", "H", "lower", "upper", "entries", "L", "c", "sampled_lower", "sampled_upper",
                  "refined_lower", "refined_upper"):
            d[k] = getattr(self, k).tolist()
        d["names"] = list(self.names)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "MassModel":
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
                   positive_definite=bool(d["positive_definite"]))


def mass_model(robot, domain: Domain, *, samples: int = 20_000, seed: int = 0, margin: float = DEFAULT_MARGIN,
               refine: bool = True, validate: int = 20_000, n_jobs: int | None = None,
               backend: str | None = None, progress: bool = False, const_tol: float = DEFAULT_CONST_TOL,
               reduce_samples: int = 512, reduce_tol: float = 1e-9, refine_starts: int = 2) -> MassModel:
    """The convex model of M(q) over the q box of ``domain`` (see the module docstring).

    Parameters as :func:`ctpdc.sector_bounds`; ``samples``/``validate`` count q samples.
    """
    check_search_options(samples, seed, margin, validate, const_tol, refine_starts)
    if not isinstance(domain, Domain):
        raise InputError(f"domain must be a ctpdc.Domain, got {type(domain).__name__}")
    if domain.n != robot.n:
        raise InputError(f"domain has {domain.n} joints but robot {robot.name!r} has {robot.n}")
    if isinstance(reduce_samples, bool) or not isinstance(reduce_samples, int) or reduce_samples < 1:
        raise InputError(f"mass_model: reduce_samples must be a positive integer, got {reduce_samples!r}")
    with _one_blas_thread():
        return _mass_model(robot, domain, samples, seed, margin, refine, validate, n_jobs, backend, progress,
                           const_tol, reduce_samples, reduce_tol, refine_starts)


def _mass_model(robot, domain, samples, seed, margin, refine, validate, n_jobs, backend, progress,
                const_tol, reduce_samples, reduce_tol, refine_starts) -> MassModel:
    n = robot.n
    ql, qh, _, _ = domain.state_box()
    iu, ju = np.triu_indices(n)
    tri = iu * n + ju                                   # flat indices of the upper triangle
    pre = _search(robot, "mass", ql, qh, samples=samples, seed=seed, n_jobs=n_jobs, backend=backend,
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
        return np.array([_features(robot, "mass", x)[tri[sched]] for x in X])
    span0 = fmax[sched] - fmin[sched]
    if t > 1:
        red = find_reduction(msamples(_seed_stream(seed, 2)), msamples(_seed_stream(seed, 3)), span0,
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
    if refine:
        rmn, rmx, _ = refine_extremes(robot, "mass", ql, qh, pre, feat, n_jobs, backend, progress,
                                     refine_starts)
    s_lo, s_hi = pre.sampled_min[feat], pre.sampled_max[feat]
    r_lo, r_hi = rmn[feat], rmx[feat]
    span = r_hi - r_lo
    lower, upper = r_lo - margin * span, r_hi + margin * span
    outside = 0
    if validate:
        F = n * n
        chk_lo, chk_hi = np.full((1, F), -np.inf), np.full((1, F), np.inf)
        chk_lo[0, feat], chk_hi[0, feat] = lower, upper
        cnt, _, _ = _validate(robot, "mass", ql, qh, count=validate, seed=seed, check_lo=chk_lo, check_hi=chk_hi,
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
        Vp = np.where(vertex_bits(r) == 1, upper, lower)
        lam = float(np.min(np.linalg.eigvalsh(M_c + np.tensordot(Vp, H, axes=1))))
    else:  # too many vertices to list: the box's worst case by interval bound (a lower bound)
        lam = float(np.linalg.eigvalsh(M_c + np.tensordot(0.5 * (lower + upper), H, axes=1))[0]
                    - np.sum(0.5 * span * (1 + 2 * margin) * np.abs(np.linalg.eigvalsh(H)).max(-1)))
    return MassModel(n=n, M_const=M_c, H=H, lower=lower, upper=upper, names=names, entries=entries, L=L,
                     c=np.zeros(r), sampled_lower=s_lo, sampled_upper=s_hi, refined_lower=r_lo,
                     refined_upper=r_hi, margin=float(margin), validation_outside=outside,
                     validate=int(validate), reduction_residual=float(resid), min_vertex_eigenvalue=lam,
                     positive_definite=bool(lam > 0))
