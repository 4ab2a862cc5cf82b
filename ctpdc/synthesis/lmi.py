"""LMI builders of the synthesis stage (shared/DESIGN.md §6, §7).

The LMIs are assembled directly in the conic standard form shared by Clarabel
and SCS (A x + s = b, s in a product of PSD cones) with sparse numpy
arithmetic, without a modelling layer: a batch of N same-shaped LMIs (the 2^p
vertices, the 3^p classes) is one vectorized expression, and no Python loop
runs over vertices or vertex pairs. :meth:`LMIProblem.to_cvxpy` gives the same
problem as a cvxpy problem, to inspect it or to try another solver.

Every problem is posed in scaled coordinates (see :class:`Scaling`):
ē = T ẽ, u = S_u ũ, the second block row of the (descriptor) error equation
divided by the joint masses. Results are unscaled by :mod:`.synthesize`; the
numpy check (:mod:`.check`) runs in the robot's own units.

Formulations (all with the strictness margin ``margin``: "≺ 0" is "⪯ −margin·I"):

- ``vertex``  He(A_i X + B K_i) + 2αX ≺ 0 for the 2^p vertices i;
- ``paper``   the 3^p product classes of Theorem 1: class c (digit c_k ∈ {0,1,2}
  = i_k + j_k) sums He(A_i X + B K_j) over its pairs; the sum is the class size
  times He(A(θ^c) X + B K̄_c), θ^c_k ∈ {lower, middle, upper}, K̄_c the mean of
  the K_j of the class, and that average (same sign) is what is imposed;
- ``cube``    affine gain K(δ) = K̂0 + Σ δ_k K̂_k, θ = c + r ⊙ δ, δ ∈ [−1, 1]^p, and
  the matrix-cube condition T_k ⪰ ±L_k, L_c + Σ T_k ≺ 0 (2p + 1 LMIs).

With ``inertia="descriptor"`` the state LMI is a descriptor one for
E(q) d/dt ē = (A + B F) ē, E = diag(I, M(q)), V = ēᵀ X1⁻¹ ē, F = K X1⁻¹:

- ``full`` (DESIGN.md §7), augmented state ξ = [ē; d/dt ē], size 4n:
  He([[X3, X4], [A X1 + B K − E X3, −E X4]]) + 2α diag(X1, 0) ≺ 0;
- ``reduced`` (default), augmented state ξ = [ē; a] with a = d/dt ė, size 3n:
  d/dt ē = A0 ē + B a and M a = S_b (A + B F) ē (S_b: the velocity rows), so
  He([[A0 X1 + B X3, B X4], [S_b (A X1 + B K) − M X3, −M X4]]) + 2α diag(X1, 0) ≺ 0
  with X3 (n, 2n), X4 (n, n).

Proof (both): with 𝒳 = [[X1, 0], [X3, X4]] the LMI reads He(Â 𝒳) + 2α Ê 𝒳 ≺ 0,
Â the augmented system matrix, Ê = diag(I, 0). Its (2,2) block makes X4 invertible;
congruence with 𝒫 = 𝒳⁻¹ = [[P, 0], [P3, P4]] (P = X1⁻¹) gives
He(𝒫ᵀ Â) + 2α diag(P, 0) ≺ 0, and on the constraint set Â ξ = [d/dt ē; 0] the
quadratic form in ξ is exactly V̇ + 2αV, so V̇ < −2αV for ē ≠ 0. Both are affine
in (A, M): imposed at every (A vertex, M vertex) pair (vertex) or by the matrix
cube over (θ, φ) (cube) for a polytopic mass model, whose vertices must then be
positive definite; or over a norm-bounded mass ball (below).

Mass ball (:class:`~ctpdc.embedding.MassBall`: M = M0 + W Δ W, W = M0^½, Δ symmetric,
‖Δ‖₂ ≤ δ < 1). M enters both forms only through the last n rows (−M Y, Y = [X3, X4]
reduced, the bottom rows of [X3, X4] full), so L(M) = L(M0) + He(U Δ V) with U = −J W
(J: the last n rows) constant and V = W Y linear in the variables. Since
He(U Δ V) ⪯ ε U Uᵀ + ε⁻¹ δ² Vᵀ V for every ‖Δ‖ ≤ δ, ε > 0 (Petersen's lemma), the Schur
complement condition [[L(M0) + ε U Uᵀ, δ Vᵀ], [δ V, −ε I]] ≺ 0 (linear in the variables and ε)
implies L(M) ≺ 0 on the whole ball. ``vertex``: one such LMI per A vertex with its own ε_i;
``cube``: L(M0) is the cube centre L_c + Σ T_k (the T_k ⪰ ±L_k of θ as before) with one ε.
In scaled coordinates (where M appears as R_v⁻¹ M) Ũ = −g J R_v⁻¹ W, Ṽ = W Ỹ / g with g
chosen so that ‖Ũ‖₂ = 1; the unscaling congruence C (see :mod:`.synthesize`) satisfies
C Ũ = g ω U and Ṽ C = V / (g ω), so diag(C, g ω I) maps the scaled augmented LMI to the
robot-units one with ε = ε̃ g² ω² (what :mod:`.check` re-checks).

Input bound (paper eq. 17): [[1, ē0ᵀ], [ē0, X]] ⪰ 0 and [[X, K_jᵀ], [K_j, μ² I]] ⪰ 0
for every vertex gain; for the affine gain the second LMI is affine in δ and
imposed by the matrix cube as well (S_k ⪰ ±N_k, N_c − Σ S_k ⪰ 0). Both get the
small margin ``bound_margin``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from ..errors import InputError
from ..embedding.convex import vertex_bits
from ..embedding.mass import is_ball

__all__ = ["Scaling", "LMIProblem", "SolveResult", "build_problem", "solve_problem",
           "FORMULATIONS", "OBJECTIVES", "SOLVERS"]

FORMULATIONS = ("paper", "vertex", "cube")
OBJECTIVES = ("feasibility", "min_mu")
SOLVERS = ("CLARABEL", "SCS")

#: Without an input bound, X is normalized to I ⪯ X̃ ⪯ COND_LIMIT · I (the state LMIs are homogeneous).
COND_LIMIT = 1e4


# --------------------------------------------------------------------------------------------
# variables and batched affine matrix expressions
# --------------------------------------------------------------------------------------------
class _Vars:
    """Index bookkeeping of the decision vector x."""

    def __init__(self):
        self.nx = 0
        self.blocks = {}  # name -> index array

    def add(self, name: str, shape: tuple, symmetric: bool = False) -> np.ndarray:
        if symmetric:
            *lead, d, d2 = shape
            if d != d2:
                raise ValueError("symmetric block must be square")
            m = int(np.prod(lead)) if lead else 1
            ntri = d * (d + 1) // 2
            iu, ju = np.triu_indices(d)
            base = self.nx + ntri * np.arange(m)[:, None]  # (m, 1)
            tri = base + np.arange(ntri)[None, :]
            idx = np.empty((m, d, d), dtype=np.int64)
            idx[:, iu, ju] = tri
            idx[:, ju, iu] = tri
            idx = idx.reshape(tuple(lead) + (d, d))
            self.nx += m * ntri
        else:
            size = int(np.prod(shape))
            idx = (self.nx + np.arange(size, dtype=np.int64)).reshape(shape)
            self.nx += size
        self.blocks[name] = idx
        return idx


class _Aff:
    """A batch of N affine matrix expressions of shape (d1, d2) in x.

    Stored as sparse terms (batch, row, col, var, val) plus a dense constant (N, d1, d2).
    Duplicate terms are summed when the problem is assembled.
    """

    __slots__ = ("N", "d1", "d2", "b", "r", "c", "v", "val", "const")

    def __init__(self, N, d1, d2, b, r, c, v, val, const=None):
        self.N, self.d1, self.d2 = int(N), int(d1), int(d2)
        self.b, self.r, self.c, self.v, self.val = b, r, c, v, val
        self.const = np.zeros((self.N, self.d1, self.d2)) if const is None else const

    # constructors
    @classmethod
    def var(cls, idx: np.ndarray, N: int | None = None) -> "_Aff":
        """Variables: idx (d1, d2) broadcast to N copies, or idx (N, d1, d2)."""
        idx = np.asarray(idx)
        if idx.ndim == 2:
            N = 1 if N is None else N
            idx = np.broadcast_to(idx, (N,) + idx.shape)
        N, d1, d2 = idx.shape
        b, r, c = np.meshgrid(np.arange(N), np.arange(d1), np.arange(d2), indexing="ij")
        return cls(N, d1, d2, b.ravel(), r.ravel(), c.ravel(), idx.reshape(-1).copy(),
                   np.ones(N * d1 * d2))

    @classmethod
    def constant(cls, C: np.ndarray, N: int = 1) -> "_Aff":
        C = np.asarray(C, float)
        if C.ndim == 2:
            C = np.broadcast_to(C, (N,) + C.shape)
        e = np.zeros(0, dtype=np.int64)
        return cls(C.shape[0], C.shape[1], C.shape[2], e, e, e, e, np.zeros(0), np.array(C, float))

    @classmethod
    def zeros(cls, N, d1, d2) -> "_Aff":
        return cls.constant(np.zeros((N, d1, d2)))

    # algebra
    def _like(self, N, d1, d2, b, r, c, v, val, const):
        keep = val != 0.0
        return _Aff(N, d1, d2, b[keep], r[keep], c[keep], v[keep], val[keep], const)

    def __add__(self, o: "_Aff") -> "_Aff":
        N = max(self.N, o.N)
        if (self.d1, self.d2) != (o.d1, o.d2) or (self.N != o.N and 1 not in (self.N, o.N)):
            raise ValueError("shape mismatch in LMI expression")
        a, bb = self.broadcast(N), o.broadcast(N)
        return _Aff(N, a.d1, a.d2, np.concatenate([a.b, bb.b]), np.concatenate([a.r, bb.r]),
                    np.concatenate([a.c, bb.c]), np.concatenate([a.v, bb.v]),
                    np.concatenate([a.val, bb.val]), a.const + bb.const)

    def __neg__(self) -> "_Aff":
        return self.scale(-1.0)

    def __sub__(self, o: "_Aff") -> "_Aff":
        return self + (-o)

    def scale(self, s: float) -> "_Aff":
        return _Aff(self.N, self.d1, self.d2, self.b, self.r, self.c, self.v, self.val * s, self.const * s)

    def broadcast(self, N: int) -> "_Aff":
        if self.N == N:
            return self
        if self.N != 1:
            raise ValueError("cannot broadcast a batch")
        m = len(self.val)
        rep = np.repeat(np.arange(N), m)
        return _Aff(N, self.d1, self.d2, rep, np.tile(self.r, N), np.tile(self.c, N),
                    np.tile(self.v, N), np.tile(self.val, N),
                    np.broadcast_to(self.const, (N, self.d1, self.d2)).copy())

    @property
    def T(self) -> "_Aff":
        return _Aff(self.N, self.d2, self.d1, self.b, self.c, self.r, self.v, self.val,
                    np.swapaxes(self.const, 1, 2).copy())

    def he(self) -> "_Aff":
        """He(Z) = Z + Zᵀ."""
        return self + self.T

    def lmul(self, M: np.ndarray) -> "_Aff":
        """M @ self with constant M (e, d1) or a batch (N, e, d1)."""
        M = np.asarray(M, float)
        N = self.N if M.ndim == 2 else max(self.N, M.shape[0])
        s = self.broadcast(N)
        Mb = np.broadcast_to(M, (N,) + M.shape[-2:]) if M.ndim == 2 else M
        e = Mb.shape[1]
        coef = Mb[s.b, :, s.r] * s.val[:, None]  # (terms, e)
        t = len(s.val)
        return s._like(N, e, s.d2, np.repeat(s.b, e), np.tile(np.arange(e), t), np.repeat(s.c, e),
                       np.repeat(s.v, e), coef.reshape(-1), np.matmul(Mb, s.const))

    def rmul(self, M: np.ndarray) -> "_Aff":
        """self @ M with constant M (d2, e) or a batch (N, d2, e)."""
        M = np.asarray(M, float)
        N = self.N if M.ndim == 2 else max(self.N, M.shape[0])
        s = self.broadcast(N)
        Mb = np.broadcast_to(M, (N,) + M.shape[-2:]) if M.ndim == 2 else M
        e = Mb.shape[2]
        coef = Mb[s.b, s.c, :] * s.val[:, None]
        t = len(s.val)
        return s._like(N, s.d1, e, np.repeat(s.b, e), np.repeat(s.r, e), np.tile(np.arange(e), t),
                       np.repeat(s.v, e), coef.reshape(-1), np.matmul(s.const, Mb))

    def combine(self, W: sp.spmatrix) -> "_Aff":
        """Batch linear combination: out[c] = Σ_j W[c, j] self[j]; W (N_out, N)."""
        W = sp.csc_matrix(W)
        s = self
        cnt = np.diff(W.indptr)
        counts = cnt[s.b]
        rep = np.repeat(np.arange(len(s.val)), counts)
        starts = W.indptr[s.b]
        pos = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts) + np.repeat(starts, counts)
        const = np.tensordot(W.toarray(), s.const, axes=1) if s.const.any() else \
            np.zeros((W.shape[0], s.d1, s.d2))
        return _Aff(W.shape[0], s.d1, s.d2, W.indices[pos].astype(np.int64), s.r[rep], s.c[rep], s.v[rep],
                    s.val[rep] * W.data[pos], const)

    def sum_batch(self) -> "_Aff":
        return _Aff(1, self.d1, self.d2, np.zeros_like(self.b), self.r, self.c, self.v, self.val,
                    self.const.sum(axis=0, keepdims=True))

    def take(self, idx) -> "_Aff":
        """Batch elements idx (an index array into 0..N-1), as a new batch."""
        idx = np.asarray(idx)
        inv = np.full(self.N, -1)
        if np.unique(idx).size != idx.size:
            W = sp.csc_matrix((np.ones(idx.size), (np.arange(idx.size), idx)), shape=(idx.size, self.N))
            return self.combine(W)
        inv[idx] = np.arange(idx.size)
        keep = inv[self.b] >= 0
        return _Aff(idx.size, self.d1, self.d2, inv[self.b[keep]], self.r[keep], self.c[keep],
                    self.v[keep], self.val[keep], self.const[idx])

    @staticmethod
    def block(rows: list) -> "_Aff":
        """Block matrix from a list of rows of _Aff (or None for zero); shapes must agree."""
        heights = [next(x.d1 for x in row if x is not None) for row in rows]
        widths = [next(r[j].d2 for r in rows if r[j] is not None) for j in range(len(rows[0]))]
        N = max(x.N for row in rows for x in row if x is not None)
        ro = np.concatenate([[0], np.cumsum(heights)])
        co = np.concatenate([[0], np.cumsum(widths)])
        const = np.zeros((N, ro[-1], co[-1]))
        parts = []
        for i, row in enumerate(rows):
            for j, x in enumerate(row):
                if x is None:
                    continue
                x = x.broadcast(N)
                if (x.d1, x.d2) != (heights[i], widths[j]):
                    raise ValueError("block shape mismatch")
                parts.append((x.b, x.r + ro[i], x.c + co[j], x.v, x.val))
                const[:, ro[i]:ro[i + 1], co[j]:co[j + 1]] += x.const
        cat = [np.concatenate([p[k] for p in parts]) for k in range(5)]
        return _Aff(N, ro[-1], co[-1], *cat, const)


# --------------------------------------------------------------------------------------------
# scaling
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Scaling:
    """Coordinates of the scaled problem (all diagonal, positive).

    ē = T ẽ with T = diag(I, ω I); u = S_u ũ; the error equation's velocity rows
    are divided by R_v (descriptor: the joint masses diag(M_center); ignore: 1).
    The input-bound LMIs use S_u / σ with σ = max(S_u).
    """

    omega: float
    row: np.ndarray     # (n,) R_v
    input: np.ndarray   # (n,) S_u

    @property
    def n(self) -> int:
        return self.row.shape[0]

    @property
    def T(self) -> np.ndarray:
        return np.concatenate([np.ones(self.n), np.full(self.n, self.omega)])

    @property
    def R(self) -> np.ndarray:
        """Row scaling (2n,) applied to the error equation: diag(I, R_v⁻¹)."""
        return np.concatenate([np.ones(self.n), 1.0 / self.row])

    @property
    def sigma(self) -> float:
        return float(np.max(self.input))

    def to_dict(self) -> dict:
        return {"omega": self.omega, "row": self.row.tolist(), "input": self.input.tolist()}

    @classmethod
    def identity(cls, n: int) -> "Scaling":
        return cls(1.0, np.ones(n), np.ones(n))

    @classmethod
    def choose(cls, model, mass_model=None) -> "Scaling":
        """ω² = largest |entry| of −N1 over the box per unit mass (≥ 1); S_u = R_v ω²."""
        n = model.n
        reach = np.abs(model.A_const) + np.tensordot(np.maximum(np.abs(model.lower), np.abs(model.upper)),
                                                     np.abs(model.G), axes=1)
        if mass_model is None:
            row = np.ones(n)
        else:
            Mc = mass_model.center_matrix()
            row = np.clip(np.diag(Mc), 1e-12, None)
        a1 = np.max(reach[n:, :n] / row[:, None]) if n else 1.0
        omega = float(math.sqrt(min(max(a1, 1.0), 1e8)))
        return cls(omega, row, row * omega ** 2)


# --------------------------------------------------------------------------------------------
# the problem
# --------------------------------------------------------------------------------------------
@dataclass
class LMIProblem:
    """A built LMI problem in conic standard form: minimize cᵀx s.t. b − A x ∈ K.

    ``cones`` lists (name, count, size) groups of PSD cones in order; ``terms``
    holds the svec-independent description used to assemble A for each solver.
    ``blocks`` maps variable names to index arrays into x.
    """

    formulation: str
    inertia: str
    alpha: float
    mu: float | None
    objective: str
    nx: int
    c: np.ndarray
    cones: list
    blocks: dict
    scaling: Scaling
    info: dict
    _lmis: list = field(repr=False, default_factory=list)
    build_time: float = 0.0

    @property
    def lmi_count(self) -> int:
        return sum(n for _, n, _ in self.cones)

    def lmi_summary(self) -> list:
        """[(name, count, size)] of the LMI groups."""
        return list(self.cones)

    def conic_data(self, solver: str = "CLARABEL"):
        """(A csc, b) with svec order of ``solver`` (Clarabel: upper triangle by columns;
        SCS: lower triangle by columns; off-diagonals × √2)."""
        rows, cols, vals, bs = [], [], [], []
        off = 0
        for (_, N, d), expr in zip(self.cones, self._lmis):
            r, c = np.minimum(expr.r, expr.c), np.maximum(expr.r, expr.c)  # (r ≤ c): upper entry
            w = np.where(r == c, 1.0, math.sqrt(2.0) / 2.0)  # symmetrize: (S + Sᵀ)/2, × √2 off-diagonal
            tri = _tri_index(r, c, d, solver)
            ntri = d * (d + 1) // 2
            rows.append(off + expr.b * ntri + tri)
            cols.append(expr.v)
            vals.append(-expr.val * w)  # s = b − A x
            iu, ju = np.triu_indices(d)
            Cs = 0.5 * (expr.const + np.swapaxes(expr.const, 1, 2))
            wt = np.where(iu == ju, 1.0, math.sqrt(2.0))
            bvec = np.zeros((N, ntri))
            bvec[:, _tri_index(iu, ju, d, solver)] = Cs[:, iu, ju] * wt
            bs.append(bvec.reshape(-1))
            off += N * ntri
        A = sp.csc_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                          shape=(off, self.nx))
        A.sum_duplicates()
        return A, np.concatenate(bs)

    def to_cvxpy(self):
        """The same problem as a cvxpy problem ``(problem, x)``, x the decision vector."""
        import cvxpy as cp
        x = cp.Variable(self.nx)
        cons = []
        for (_, N, d), expr in zip(self.cones, self._lmis):
            for k in range(N):
                m = expr.b == k
                S = sp.csr_matrix((expr.val[m], (expr.r[m] * d + expr.c[m], expr.v[m])), shape=(d * d, self.nx))
                S = 0.5 * (S + S[np.arange(d * d).reshape(d, d).T.ravel()])
                C = 0.5 * (expr.const[k] + expr.const[k].T)
                M = cp.reshape(S @ x, (d, d), order="C") + C
                cons.append(0.5 * (M + M.T) >> 0)
        return cp.Problem(cp.Minimize(self.c @ x), cons), x


def _tri_index(r, c, d, solver):
    """Position of the upper entry (r ≤ c) in the solver's packed triangle."""
    if solver == "CLARABEL":
        return c * (c + 1) // 2 + r
    # SCS: lower triangle (row c, col r) stacked by columns
    return r * d - r * (r - 1) // 2 + (c - r)


@dataclass(frozen=True)
class SolveResult:
    """Raw outcome of one conic solve (status one of optimal, optimal_inaccurate, infeasible, unknown)."""

    status: str
    message: str
    x: np.ndarray | None
    solve_time: float
    iterations: int
    solver: str


def _check_inputs(model, formulation, inertia, mass_model, alpha, mu, e0, objective):
    if formulation not in FORMULATIONS:
        raise InputError(f"formulation must be one of {', '.join(FORMULATIONS)} (or 'auto'), got {formulation!r}")
    if inertia not in ("ignore", "descriptor"):
        raise InputError(f"inertia must be 'ignore' or 'descriptor', got {inertia!r}")
    if inertia == "descriptor" and mass_model is None:
        raise InputError("inertia='descriptor' needs a mass model (mass_model=...)")
    if inertia == "descriptor" and formulation == "paper":
        raise InputError("formulation 'paper' is Theorem 1 as printed, which ignores M(q): use inertia='ignore', "
                         "or formulation='vertex' for the descriptor design")
    if not (isinstance(alpha, (int, float)) and math.isfinite(alpha) and alpha >= 0):
        raise InputError(f"alpha must be a finite number >= 0 [1/s], got {alpha!r}")
    if objective not in OBJECTIVES:
        raise InputError(f"objective must be one of {', '.join(OBJECTIVES)} here, got {objective!r}")
    if mu is not None and not (math.isfinite(mu) and mu > 0):
        raise InputError(f"mu must be a positive finite input bound, got {mu!r}")
    if objective == "min_mu" and e0 is None:
        raise InputError("objective 'min_mu' needs the initial error e0 "
                         "(the input bound holds on the ellipsoid through e0)")
    if mu is not None and e0 is None:
        raise InputError("an input bound mu needs the initial error e0 (paper eq. 17); give e0=...")
    if e0 is not None:
        e0 = np.asarray(e0, float)
        if e0.shape != (2 * model.n,) or not np.all(np.isfinite(e0)):
            raise InputError(f"e0 must be a finite vector of {2 * model.n} values [e; ė], got shape {e0.shape}")
    if formulation in ("paper", "vertex") and model.p > 16:
        raise InputError(f"formulation {formulation!r} with p = {model.p} parameters means 2^{model.p} "
                         "vertices; use formulation='cube'")


def build_problem(model, *, formulation: str = "vertex", alpha: float = 0.5, mu: float | None = None,
                  e0=None, inertia: str = "ignore", mass_model=None, objective: str = "feasibility",
                  margin: float = 1e-5, bound_margin: float = 1e-6, scaling: bool | Scaling = True,
                  aux_bound: float | None = 1e3, descriptor_form: str = "reduced") -> LMIProblem:
    """Build the LMI problem for a :class:`~ctpdc.embedding.ConvexModel`.

    Parameters
    ----------
    model : ConvexModel          A(θ) over the parameter box (p parameters)
    formulation : 'paper' | 'vertex' | 'cube'
    alpha : decay rate α ≥ 0 [1/s] (V̇ ≤ −2αV)
    mu : input bound ‖u‖ ≤ μ [N·m] (with ``e0``), or None (no bound; X normalized, see COND_LIMIT)
    e0 : (2n,) initial error ē(0) = [q_d − q; v_d − v]
    inertia : 'ignore' (the paper) | 'descriptor' (needs ``mass_model``: a polytope M(q) = M_c + Σ φ_l H_l,
        or a :class:`~ctpdc.embedding.MassBall`, handled by Petersen's lemma)
    objective : 'feasibility' | 'min_mu' (then μ is a variable; ``mu`` is ignored)
    margin, bound_margin : strictness margins in scaled units (decay LMIs and their cube
        multipliers; input-bound LMIs and theirs), so that solver round-off cannot flip the numpy check
    scaling : True (choose), False (identity) or a :class:`Scaling`
    descriptor_form : 'full' (DESIGN.md §7: augmented state [ē; ė̄], LMIs of size 4n) or 'reduced'
        (augmented state [ē; ë], size 3n: the identity rows of E are eliminated); both certify
        V̇ ≤ −2αV for E(q) ė̄ = (A + BF) ē with V = ēᵀ X1⁻¹ ē
    aux_bound : descriptor only: entry bound on the multipliers X3, X4 in scaled units
        (None: unbounded); makes infeasibility detectable, restricts the search negligibly
    """
    t0 = time.perf_counter()
    _check_inputs(model, formulation, inertia, mass_model, alpha, mu, e0, objective)
    if descriptor_form not in ("full", "reduced"):
        raise InputError(f"descriptor_form must be 'full' or 'reduced', got {descriptor_form!r}")
    n, p = model.n, model.p
    n2 = 2 * n
    desc = inertia == "descriptor"
    if isinstance(scaling, Scaling):
        sc = scaling
    elif scaling:
        sc = Scaling.choose(model, mass_model if desc else None)
    else:
        sc = Scaling.identity(n)
    if not desc and not np.allclose(sc.row, 1.0):
        raise InputError("scaling: the row scaling must be 1 for inertia='ignore'")
    Tv, Rv = sc.T, sc.R
    # scaled data: Ã = R T⁻¹ A T, B̃ = R T⁻¹ B S_u, Ẽ = R E (E block-diagonal commutes with T)
    def sA(A):
        return (Rv / Tv)[:, None] * A * Tv[None, :]
    Bs = (Rv / Tv)[:, None] * model.B * sc.input[None, :]
    Shat = sc.input / sc.sigma

    V = _Vars()
    lmis, cones = [], []

    def add(name, expr):
        lmis.append(expr)
        cones.append((name, expr.N, expr.d1))

    I2 = np.eye(n2)
    reduced = desc and descriptor_form == "reduced"
    ball = desc and is_ball(mass_model)
    na = n if reduced else n2  # size of the extra (derivative) block of the descriptor LMI
    if desc:
        Ev = mass_model.vertices() if formulation != "cube" and not ball else None
        X1i = V.add("X1", (n2, n2), symmetric=True)
        X3i = V.add("X3", (na, n2))
        X4i = V.add("X4", (na, na))
    else:
        X1i = V.add("X1", (n2, n2), symmetric=True)
    X1 = _Aff.var(X1i)
    Sb = np.eye(n2)[n:]                      # bottom-row selector (n, 2n)
    Jb = np.eye(n2)[:, n:]                   # (2n, n)
    A0s = sA(np.block([[np.zeros((n, n)), np.eye(n)], [np.zeros((n, n2))]]))  # T⁻¹ A0 T

    def emat(M):
        """The scaled E for a mass matrix M: R diag(I, M) (full) or R_v⁻¹ M (reduced)."""
        return (Rv[n:, None] * M) if reduced else np.diag(Rv) @ _blkdiag_I(M)

    def ebasis(H):
        """The scaled direction of E for a mass direction H: R diag(0, H) or R_v⁻¹ H."""
        return (Rv[n:, None] * H) if reduced else np.diag(Rv) @ _blkdiag_0(H)

    def desc_lmi(AXBK, Emats, X3, X4):
        """Full: He([[X3, X4], [AXBK − E X3, −E X4]]) + 2α diag(X1, 0);
        reduced: He([[A0 X1 + J X3, J X4], [S_b AXBK − M X3, −M X4]]) + 2α diag(X1, 0); batched."""
        EX3, EX4 = X3.lmul(Emats), X4.lmul(Emats)
        N = max(AXBK.N, EX3.N)
        if reduced:
            top = [(X1.lmul(A0s) + X3.lmul(Jb)).broadcast(N), X4.lmul(Jb).broadcast(N)]
            bot = AXBK.lmul(Sb)
        else:
            top = [X3.broadcast(N), X4.broadcast(N)]
            bot = AXBK
        full = _Aff.block([top, [bot.broadcast(N) - EX3.broadcast(N), (-EX4).broadcast(N)]])
        dX = _Aff.block([[X1, None], [None, _Aff.zeros(1, na, na)]])
        return full.he() + dX.scale(2 * alpha).broadcast(N)

    if ball:
        # M = M0 + W Δ W (W = M0^½, ‖Δ‖ ≤ δ): the scaled LMI is L̃(M0) + He(Ũ Δ Ṽ) with
        # Ũ = −g J R_v⁻¹ W (J: the last n rows) and Ṽ = W Y / g, Y the rows of the multipliers that
        # M multiplies; g balances ‖Ũ‖ = 1 (the Petersen condition does not depend on it)
        W = mass_model.sqrt()
        dball = float(mass_model.delta)
        RW = Rv[n:, None] * W
        g = 1.0 / float(np.linalg.norm(RW, 2))
        dtot = n2 + na
        Ut = np.zeros((dtot, n))
        Ut[dtot - n:] = -g * RW
        UUt = Ut @ Ut.T

        def vball(X3, X4):
            """Ṽ = W Y / g (n, n2 + na), batch 1."""
            Y = _Aff.block([[X3, X4]]) if reduced else _Aff.block([[X3.lmul(Sb), X4.lmul(Sb)]])
            return Y.lmul(W / g)

        def petersen(L, Vt, epsi):
            """[[L + ε Ũ Ũᵀ, δ Ṽᵀ], [δ Ṽ, −ε I]] for a batch L (N, d, d), ε = x[epsi] (N,)."""
            N = L.N
            top = L + _scalar_mat(epsi, UUt)
            return _Aff.block([[top, Vt.T.scale(dball).broadcast(N)],
                               [Vt.scale(dball).broadcast(N), -_scalar_mat(epsi, np.eye(n))]])

    if desc and aux_bound:
        # |X3_ij|, |X4_ij| ≤ aux_bound (scaled units): keeps the feasible set bounded, so that the
        # interior-point solver can certify infeasibility (without it Clarabel stalls numerically)
        idx = np.concatenate([X3i.ravel(), X4i.ravel()])
        m_ = idx.size
        one = _Aff(m_, 1, 1, np.arange(m_), np.zeros(m_, dtype=np.int64), np.zeros(m_, dtype=np.int64),
                   idx.astype(np.int64), np.ones(m_), np.zeros((m_, 1, 1)))
        beta = _Aff.constant(np.full((m_, 1, 1), float(aux_bound)))
        add("descriptor multiplier bound β − x", beta - one)
        add("descriptor multiplier bound β + x", beta + one)

    if formulation in ("vertex", "paper"):
        Nv = 2 ** p
        Ki = V.add("K", (Nv, n, n2))
        K = _Aff.var(Ki)
        Av = sA(model.vertices())
        if formulation == "vertex":
            if ball:
                X3, X4 = _Aff.var(X3i), _Aff.var(X4i)
                L = desc_lmi(X1.lmul(Av) + K.lmul(Bs), emat(mass_model.center_matrix()), X3, X4)
                ei = V.add("eps", (Nv,))
                Aug = petersen(L, vball(X3, X4), ei)
                add("decay (vertex, mass ball: Petersen)", -Aug - _Aff.constant(margin * np.eye(dtot + n)))
            elif desc:
                Nk = Ev.shape[0]
                Es = np.stack([emat(Mk) for Mk in Ev])
                X3, X4 = _Aff.var(X3i), _Aff.var(X4i)
                ii = np.repeat(np.arange(Nv), Nk)
                kk = np.tile(np.arange(Nk), Nv)
                AXBK = X1.lmul(Av[ii]) + K.take(ii).lmul(Bs)
                L = desc_lmi(AXBK, Es[kk], X3, X4)
                add("decay (vertex × mass vertex)", -L - _Aff.constant(margin * np.eye(n2 + na)))
            else:
                L = (X1.lmul(Av) + K.lmul(Bs)).he() + X1.scale(2 * alpha).broadcast(Nv)
                add("decay (vertex)", -L - _Aff.constant(margin * I2))
        else:
            W, Ac = _paper_classes(model)
            Kbar = K.combine(W)
            L = (X1.lmul(sA(Ac)) + Kbar.lmul(Bs)).he() + X1.scale(2 * alpha).broadcast(W.shape[0])
            add("decay (paper class)", -L - _Aff.constant(margin * I2))
        gain_blocks = K
    else:  # cube
        center, radius = model.center_radius()
        K0i = V.add("K0", (n, n2))
        Kki = V.add("Kd", (p, n, n2))
        K0, Kd = _Aff.var(K0i), _Aff.var(Kki)
        Ac = sA(model.A(center))
        Gs = np.stack([sA(radius[k] * model.G[k]) for k in range(p)]) if p else np.zeros((0, n2, n2))
        if desc:
            X3, X4 = _Aff.var(X3i), _Aff.var(X4i)
            if ball:
                r = 0
            else:
                lo = np.asarray(mass_model.lower, float)
                hi = np.asarray(mass_model.upper, float)
                r = len(lo)
                Hm = np.asarray(mass_model.H, float).reshape(r, n, n)
            Ec = emat(mass_model.center_matrix())
            Lc = desc_lmi(X1.lmul(Ac) + K0.lmul(Bs), Ec, X3, X4)
            parts = []
            if p:
                AXBKk = X1.lmul(Gs) + Kd.lmul(Bs)  # (p, 2n, 2n)
                if reduced:
                    AXBKk = AXBKk.lmul(Sb)
                Zk = _Aff.block([[_Aff.zeros(p, n2, n2), _Aff.zeros(p, n2, na)],
                                 [AXBKk, _Aff.zeros(p, na, na)]])
                parts.append(Zk.he())
            if r:
                Hs = np.stack([ebasis(0.5 * (hi[l] - lo[l]) * Hm[l]) for l in range(r)])
                Zl = _Aff.block([[_Aff.zeros(r, n2, n2), _Aff.zeros(r, n2, na)],
                                 [-X3.lmul(Hs), -X4.lmul(Hs)]])
                parts.append(Zl.he())
            d = n2 + na
        else:
            Lc = (X1.lmul(Ac) + K0.lmul(Bs)).he() + X1.scale(2 * alpha)
            parts = [(X1.lmul(Gs) + Kd.lmul(Bs)).he()] if p else []
            d = n2
        m = sum(x.N for x in parts)
        if m:
            Lk = parts[0] if len(parts) == 1 else _concat_batch(parts)
            Ti = V.add("T", (m, d, d), symmetric=True)
            Tk = _Aff.var(Ti)
            mI = _Aff.constant(margin * np.eye(d))
            add("cube multiplier T_k - L_k", Tk - Lk - mI)
            add("cube multiplier T_k + L_k", Tk + Lk - mI)
            Lc = Lc + Tk.sum_batch()
        if ball:
            ei = V.add("eps", (1,))
            Aug = petersen(Lc, vball(X3, X4), ei)
            add("decay (cube center, mass ball: Petersen)", -Aug - _Aff.constant(margin * np.eye(d + n)))
        else:
            add("decay (cube center)", -Lc - _Aff.constant(margin * np.eye(d)))
        gain_blocks = None

    # input bound (paper eq. 17), in scaled units: ẽ0 = T⁻¹ e0, γ = (μ/σ)²
    gamma = None
    if e0 is not None:
        e0s = np.asarray(e0, float) / Tv
        E0 = _Aff.block([[_Aff.constant(np.ones((1, 1))), _Aff.constant(e0s[None, :])],
                         [_Aff.constant(e0s[:, None]), X1]])
        add("initial error in ellipsoid", E0 - _Aff.constant(bound_margin * np.eye(n2 + 1)))
        if objective == "min_mu":
            gi = V.add("gamma", (1, 1))
            gamma = _gamma_diag(gi[0, 0], n)
        elif mu is not None:
            gamma = _Aff.constant((mu / sc.sigma) ** 2 * np.eye(n))
    if gamma is not None:
        if formulation in ("vertex", "paper"):
            SK = gain_blocks.lmul(np.diag(Shat))
            Nv = SK.N
            Mb = _Aff.block([[X1.broadcast(Nv), SK.T], [SK, gamma.broadcast(Nv)]])
            add("input bound (vertex gain)", Mb - _Aff.constant(bound_margin * np.eye(n2 + n)))
        else:
            SK0 = K0.lmul(np.diag(Shat))
            Nc = _Aff.block([[X1, SK0.T], [SK0, gamma]])
            if p:
                SKd = Kd.lmul(np.diag(Shat))
                Nk = _Aff.block([[_Aff.zeros(p, n2, n2), SKd.T], [SKd, _Aff.zeros(p, n, n)]])
                Si = V.add("S", (p, n2 + n, n2 + n), symmetric=True)
                Sk = _Aff.var(Si)
                bI = _Aff.constant(bound_margin * np.eye(n2 + n))
                add("cube bound multiplier S_k - N_k", Sk - Nk - bI)
                add("cube bound multiplier S_k + N_k", Sk + Nk - bI)
                Nc = Nc - Sk.sum_batch()
            add("input bound (cube center)", Nc - _Aff.constant(bound_margin * np.eye(n2 + n)))
    if mu is None and objective != "min_mu":
        # homogeneous problem: fix the scale of X (and bound its condition number)
        if e0 is None:
            add("normalization X ⪰ I", X1 - _Aff.constant(np.eye(n2)))
            add("normalization X ⪯ κI", _Aff.constant(COND_LIMIT * np.eye(n2)) - X1)
        else:
            scale = COND_LIMIT * max(1.0, float(np.dot(e0s, e0s)))
            add("normalization X ⪯ κI", _Aff.constant(scale * np.eye(n2)) - X1)
    c = np.zeros(V.nx)
    if objective == "min_mu":
        c[V.blocks["gamma"].ravel()] = 1.0
    info = {"descriptor_form": descriptor_form if desc else None, "p": p, "n": n,
            "r": len(np.asarray(mass_model.lower).reshape(-1)) if desc and not ball else 0,
            "mass": None if not desc else ("ball" if ball else "polytope"),
            "ball": {"g": g, "delta": dball} if ball else None,
            "lmis": [{"name": nm, "count": int(N), "size": int(d)} for nm, N, d in cones],
            "variables": int(V.nx), "scaling": sc.to_dict()}
    prob = LMIProblem(formulation=formulation, inertia=inertia, alpha=float(alpha), mu=mu, objective=objective,
                      nx=V.nx, c=c, cones=cones, blocks=V.blocks, scaling=sc, info=info, _lmis=lmis)
    prob.build_time = time.perf_counter() - t0
    return prob


def _gamma_diag(gidx: int, n: int) -> _Aff:
    """γ I_n with γ = x[gidx]."""
    ar = np.arange(n)
    return _Aff(1, n, n, np.zeros(n, dtype=np.int64), ar, ar, np.full(n, gidx, dtype=np.int64), np.ones(n))


def _scalar_mat(idx: np.ndarray, C: np.ndarray) -> _Aff:
    """The batch x[idx[b]] · C (b = 0..N−1) for a constant matrix C (d1, d2)."""
    idx = np.asarray(idx, dtype=np.int64).reshape(-1)
    N = idx.size
    r, c = np.nonzero(C)
    m = r.size
    return _Aff(N, C.shape[0], C.shape[1], np.repeat(np.arange(N), m), np.tile(r, N), np.tile(c, N),
                np.repeat(idx, m), np.tile(C[r, c], N))


def _concat_batch(parts: list) -> _Aff:
    off = np.cumsum([0] + [x.N for x in parts])
    return _Aff(off[-1], parts[0].d1, parts[0].d2, np.concatenate([x.b + o for x, o in zip(parts, off)]),
                np.concatenate([x.r for x in parts]), np.concatenate([x.c for x in parts]),
                np.concatenate([x.v for x in parts]), np.concatenate([x.val for x in parts]),
                np.concatenate([x.const for x in parts]))


def _blkdiag_I(M: np.ndarray) -> np.ndarray:
    n = M.shape[0]
    E = np.eye(2 * n)
    E[n:, n:] = M
    return E


def _blkdiag_0(M: np.ndarray) -> np.ndarray:
    n = M.shape[0]
    E = np.zeros((2 * n, 2 * n))
    E[n:, n:] = M
    return E


def paper_classes(model):
    """The 3^p classes of Theorem 1 as (W, A_class, theta_class).

    Class index c = Σ_k c_k 3^k with c_k = i_k + j_k ∈ {0, 1, 2}. W (3^p, 2^p) sparse
    averages the vertex gains of the class (K̄_c = Σ_j W[c, j] K_j), A_class (3^p, 2n, 2n)
    = A(θ^c) is the average of the A_i of the class, θ^c_k = lower, middle or upper.
    """
    p = model.p
    per_bit = sp.csr_matrix(np.array([[1.0, 0.0], [0.5, 0.5], [0.0, 1.0]]))
    W = sp.csr_matrix(np.ones((1, 1)))
    for _ in range(p):  # bit k is the fastest-varying after the loop: kron(W_{p−1}, …, W_0)
        W = sp.kron(per_bit, W, format="csr")
    digits = (np.arange(3 ** p)[:, None] // 3 ** np.arange(p)[None, :]) % 3
    theta = model.lower + 0.5 * digits * (model.upper - model.lower)
    return W, model.A(theta), theta


def _paper_classes(model):
    W, A, _ = paper_classes(model)
    return W, A


# --------------------------------------------------------------------------------------------
# solving
# --------------------------------------------------------------------------------------------
def solve_problem(problem: LMIProblem, solver: str = "CLARABEL", *, max_iter: int | None = None,
                  time_limit: float | None = None) -> SolveResult:
    """Solve with Clarabel (default) or SCS. Solver failures give status 'unknown' with the
    solver's message, never 'infeasible'."""
    solver = str(solver).upper()
    if solver not in SOLVERS:
        raise InputError(f"solver must be one of {', '.join(SOLVERS)}, got {solver!r}")
    A, b = problem.conic_data(solver)
    sizes = [d for _, N, d in problem.cones for _ in range(N)]
    t0 = time.perf_counter()
    try:
        if solver == "CLARABEL":
            return _solve_clarabel(problem, A, b, sizes, max_iter, time_limit, t0)
        return _solve_scs(problem, A, b, sizes, max_iter, time_limit, t0)
    except Exception as exc:  # noqa: BLE001 - a crash of the backend is not a verdict
        return SolveResult("unknown", f"{solver} failed: {type(exc).__name__}: {exc}", None,
                           time.perf_counter() - t0, 0, solver)


def _solve_clarabel(problem, A, b, sizes, max_iter, time_limit, t0):
    import clarabel
    s = clarabel.DefaultSettings()
    s.verbose = False
    if max_iter is not None:
        s.max_iter = int(max_iter)
    if time_limit is not None:
        s.time_limit = float(time_limit)
    P = sp.csc_matrix((problem.nx, problem.nx))
    cones = [clarabel.PSDTriangleConeT(d) for d in sizes]
    sol = clarabel.DefaultSolver(P, problem.c, A, b, cones, s).solve()
    st = str(sol.status).split(".")[-1]
    dt = time.perf_counter() - t0
    # AlmostPrimalInfeasible is Clarabel's infeasibility verdict at its reduced tolerances: a verdict,
    # not a failure (the message says so); NumericalError, MaxIterations, ... are 'unknown'
    mapping = {"Solved": "optimal", "AlmostSolved": "optimal_inaccurate", "PrimalInfeasible": "infeasible",
               "AlmostPrimalInfeasible": "infeasible"}
    status = mapping.get(st, "unknown")
    msg = f"Clarabel: {st} after {sol.iterations} iterations"
    if st.startswith("Almost"):
        msg += " (reduced accuracy)"
    x = np.array(sol.x) if status in ("optimal", "optimal_inaccurate") else None
    return SolveResult(status, msg, x, float(getattr(sol, "solve_time", dt) or dt), int(sol.iterations), "CLARABEL")


def _solve_scs(problem, A, b, sizes, max_iter, time_limit, t0):
    import scs
    data = {"A": A, "b": b, "c": problem.c}
    settings = {"verbose": False, "eps_abs": 1e-9, "eps_rel": 1e-9, "max_iters": int(max_iter or 100000)}
    if time_limit is not None:
        settings["time_limit_secs"] = float(time_limit)
    sol = scs.SCS(data, {"s": sizes}, **settings).solve()
    info = sol["info"]
    st = str(info["status"])
    mapping = {"solved": "optimal", "solved_inaccurate": "optimal_inaccurate", "infeasible": "infeasible"}
    status = mapping.get(st, "unknown")
    x = np.array(sol["x"]) if status in ("optimal", "optimal_inaccurate") else None
    return SolveResult(status, f"SCS: {st} after {info['iter']} iterations", x,
                       time.perf_counter() - t0, int(info["iter"]), "SCS")
