"""Proven enclosures of the raw features (:mod:`.search`) over a box, for arms of up to 3 joints.

The method: an exact finite expansion, then branch and bound with a centred interval form.

**Why the features have a finite expansion.** For a chain of revolute joints (axis u fixed
in the parent's frame) and prismatic joints, with rigid links, armature and viscous damping
(Coulomb friction is not part of N: :mod:`ctpdc.robot.drives`):

- a revolute joint's transform is R(θ) = I + sin θ [u]× + (1 − cos θ)[u]×² (times constant
  placements): degree ≤ 1 in (cos θ, sin θ); a prismatic joint's is affine in its coordinate;
- the body Jacobian of link j, column k, is X_{j←k} S_k, a product in which each joint after
  k appears once: degree ≤ 1 in each coordinate; so M(q) = Σ_j J_jᵀ I_j J_j (+ diag(armature))
  has degree ≤ 2 in each coordinate, and the potential (gᵀ × the centres of mass) degree ≤ 1;
- N(q, v) = C(q, v) v + g(q) + D v, with C from the Christoffel symbols of ∂M/∂q: degree ≤ 2
  in each joint coordinate and a polynomial of degree ≤ 2 in v.

Differentiation keeps these spaces, so every entry of ∂N/∂q, ∂N/∂v and M(q) lies in the
tensor product, over the variables x_i of the box, of: span{1, cos u, sin u, cos 2u, sin 2u}
(u = θ − centre; a revolute coordinate), span{1, t, t²} (t = (x − centre)/half-width; a
prismatic coordinate or a velocity), or the constants (a variable fixed by the box). An
element of that space is determined exactly by its values on the tensor grid of 5 equally
spaced angles over a period and the 3 points t = −1, 0, 1: :func:`expansion` evaluates the
features there (one batch through :mod:`ctpdc.dynamics`) and solves for the coefficients.
Held-out random states then compare the expansion with the dynamics core: a residual above
round-off means a model outside the theorem's hypotheses, and the proof is refused.

**Enclosure.** On a cell X = c + [−r, r] of the box, f(X) ⊆ f(c) + Σ_i D_i(X) [−r_i, r_i],
where D_i(X) ⊇ {∂f/∂x_i(x): x ∈ X} is the interval evaluation of the differentiated expansion
(exact ranges of each basis function over the cell's interval, then midpoint-radius interval products
and sums, which contain the exact interval results);
the plain interval evaluation is intersected with it. :func:`enclose` branches and bounds:
a cell is kept for the max (min) side while its upper (lower) bound exceeds the best attained
value by more than the tolerance; kept cells are bisected along the variable with the largest
r_i max|D_i|. Every leaf of the partition has its bound folded in once, so the result is an
upper bound of the max (lower bound of the min) over the whole box, within the tolerance of an
attained value when the cell budget suffices (and still valid, only looser, when it does not).

**Floating point.** No directed rounding: the enclosure is widened by an allowance of
10 × the largest held-out residual + 1e-12 × Σ|coefficients| per feature, which bounds the
rounding of the coefficients (the 5-point DFT and the 3-point Vandermonde matrix are well
conditioned) and of the evaluation. "Proven" means: valid under the theorem above, up to
that allowance.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from .search import features_batch, seed_stream

__all__ = ["PROOF_MAX_JOINTS", "Expansion", "Enclosure", "proof_obstacle", "expansion", "enclose"]

#: Largest number of joints for which the bounds stage proves its bounds (grid 5^n × 3^n).
PROOF_MAX_JOINTS = 3
#: Joint models whose coordinate enters as an angle / as a length (module docstring).
REVOLUTE = frozenset({"JointModelRX", "JointModelRY", "JointModelRZ", "JointModelRevoluteUnaligned"})
PRISMATIC = frozenset({"JointModelPX", "JointModelPY", "JointModelPZ", "JointModelPrismaticUnaligned"})
#: Held-out states comparing the expansion with the dynamics core, and the largest residual
#: (relative to 1 + the feature's largest coefficient sum) accepted as round-off.
CHECK_STATES = 256
CHECK_TOL = 1e-9
#: Default branch-and-bound tolerance (fraction of each feature's span) and cell budget per feature.
DEFAULT_PROOF_TOL = 1e-3
DEFAULT_MAX_CELLS = 20_000
#: Cells evaluated per batch (bounds memory: cells × the coefficient tensor).
CELL_BATCH = 1024
_TWO_PI = 2.0 * math.pi


def proof_obstacle(robot, quantity: str = "rnea") -> str | None:
    """Why the features of ``robot`` cannot be proven here (a sentence), or None when they can."""
    if robot.n > PROOF_MAX_JOINTS:
        return f"{robot.n} joints (proofs are made for up to {PROOF_MAX_JOINTS})"
    for j in list(robot.model.joints)[1:]:
        name = j.shortname()
        if name not in REVOLUTE | PRISMATIC or j.nq != j.nv:
            return f"joint model {name} is neither a revolute nor a prismatic joint"
    return None


# -- bases ----------------------------------------------------------------------------
def _cos_range(a, b):
    """Exact range of cos over [a, b] (arrays)."""
    ca, cb = np.cos(a), np.cos(b)
    lo, hi = np.minimum(ca, cb), np.maximum(ca, cb)
    hi = np.where(np.ceil(a / _TWO_PI) * _TWO_PI <= b, 1.0, hi)
    lo = np.where(np.ceil((a - math.pi) / _TWO_PI) * _TWO_PI + math.pi <= b, -1.0, lo)
    return lo, hi


def _sin_range(a, b):
    return _cos_range(a - 0.5 * math.pi, b - 0.5 * math.pi)


def _sq_range(a, b):
    lo = np.where((a <= 0) & (b >= 0), 0.0, np.minimum(a * a, b * b))
    return lo, np.maximum(a * a, b * b)


@dataclass(frozen=True, eq=False)
class Expansion:
    """f(x) = Σ_α C[f, α] Π_i φ_{α_i}(x_i) for the features over a box (module docstring).

    kinds : tuple of 'trig' | 'poly' | 'const', one per variable
    mid, half : (d,)         centre and half-width of the box
    C : (F, m_1, …, m_d)     coefficients
    residual : (F,)          largest held-out |expansion − dynamics core|
    allowance : (F,)         the rounding allowance added to every enclosure
    """

    kinds: tuple
    mid: np.ndarray
    half: np.ndarray
    C: np.ndarray
    residual: np.ndarray
    allowance: np.ndarray

    @property
    def d(self) -> int:
        return len(self.kinds)

    def _basis(self, i, x):
        """Basis values (B, m_i) of variable i at x (B,)."""
        k = self.kinds[i]
        if k == "const":
            return np.ones((len(x), 1))
        if k == "trig":
            u = x - self.mid[i]
            return np.stack([np.ones_like(u), np.cos(u), np.sin(u), np.cos(2 * u), np.sin(2 * u)], 1)
        t = (x - self.mid[i]) / self.half[i]
        return np.stack([np.ones_like(t), t, t * t], 1)

    def _basis_intervals(self, i, a, b):
        """(lo, hi) of the basis (B, m_i) and of its x-derivative over the intervals [a, b] (B,)."""
        k = self.kinds[i]
        B = len(a)
        if k == "const":
            one, zero = np.ones((B, 1)), np.zeros((B, 1))
            return (one, one), (zero, zero)
        ones, zeros = np.ones(B), np.zeros(B)
        if k == "trig":
            ua, ub = a - self.mid[i], b - self.mid[i]
            c1, s1 = _cos_range(ua, ub), _sin_range(ua, ub)
            c2, s2 = _cos_range(2 * ua, 2 * ub), _sin_range(2 * ua, 2 * ub)
            lo = np.stack([ones, c1[0], s1[0], c2[0], s2[0]], 1)
            hi = np.stack([ones, c1[1], s1[1], c2[1], s2[1]], 1)
            dlo = np.stack([zeros, -s1[1], c1[0], -2 * s2[1], 2 * c2[0]], 1)
            dhi = np.stack([zeros, -s1[0], c1[1], -2 * s2[0], 2 * c2[1]], 1)
            return (lo, hi), (dlo, dhi)
        h = self.half[i]
        ta, tb = (a - self.mid[i]) / h, (b - self.mid[i]) / h
        sq = _sq_range(ta, tb)
        lo = np.stack([ones, ta, sq[0]], 1)
        hi = np.stack([ones, tb, sq[1]], 1)
        dlo = np.stack([zeros, ones / h, 2 * ta / h], 1)
        dhi = np.stack([zeros, ones / h, 2 * tb / h], 1)
        return (lo, hi), (dlo, dhi)

    def values(self, X, features=None) -> np.ndarray:
        """The expansion at the rows of X (B, d) → (B, F) (or the columns ``features``)."""
        X = np.asarray(X, float)
        C = self.C if features is None else self.C[np.asarray(features)]
        F = C.shape[0]
        T = np.einsum("fmr,bm->bfr", C.reshape(F, C.shape[1], -1), self._basis(0, X[:, 0]))
        for i in range(1, self.d):
            T = np.einsum("bfmr,bm->bfr", T.reshape(len(X), F, C.shape[i + 1], -1), self._basis(i, X[:, i]))
        return T[:, :, 0]

    def bounds(self, k: int, lo, hi):
        """Enclosures of feature k on the cells [lo, hi] (B, d): (lower (B,), upper (B,), centre value (B,),
        r_i max|D_i| (B, d)) with the centred form intersected with the plain interval form."""
        c = 0.5 * (lo + hi)
        r = 0.5 * (hi - lo)
        B, d = lo.shape
        fc = self.values(c, [k])[:, 0]
        base, der = [], []
        for i in range(d):
            (a, b), (da, db) = self._basis_intervals(i, lo[:, i], hi[:, i])
            base.append((0.5 * (a + b), 0.5 * (b - a)))
            der.append((0.5 * (da + db), 0.5 * (db - da)))
        Ck = self.C[k]
        m0 = Ck.shape[0]
        flat, absflat = Ck.reshape(m0, -1), np.abs(Ck).reshape(m0, -1)
        # prefixes: axes 0..i-1 contracted with the basis ranges (shared by the plain form and every D_i)
        prefix = [None] * (d + 1)
        prefix[1] = (base[0][0] @ flat, base[0][1] @ absflat)
        for i in range(1, d):
            prefix[i + 1] = _midrad_step(*prefix[i], base[i], Ck.shape[i])
        M, R = prefix[d]
        spread = np.zeros((B, d))
        for i in range(d):
            if self.kinds[i] == "const":
                continue
            if i == 0:
                Mi, Ri = der[0][0] @ flat, der[0][1] @ absflat
            else:
                Mi, Ri = _midrad_step(*prefix[i], der[i], Ck.shape[i])
            for j in range(i + 1, d):
                Mi, Ri = _midrad_step(Mi, Ri, base[j], Ck.shape[j])
            spread[:, i] = r[:, i] * (np.abs(Mi[:, 0]) + Ri[:, 0])
        w = spread.sum(1)
        lower = np.maximum(M[:, 0] - R[:, 0], fc - w)
        upper = np.minimum(M[:, 0] + R[:, 0], fc + w)
        return lower, upper, fc, spread


def _midrad_step(M, R, vec, m):
    """Contract the leading axis (size m) of the midpoint-radius intervals M ± R (B, m·rest) with the
    intervals mv ± rv (B, m): Σ_j (M_j ± R_j)(mv_j ± rv_j) ⊆ Σ M_j mv_j ± Σ (|M_j| rv_j + R_j (|mv_j| + rv_j))."""
    mv, rv = vec
    B = M.shape[0]
    M = M.reshape(B, m, -1)
    R = R.reshape(B, m, -1)
    Mn = np.einsum("bmr,bm->br", M, mv)
    Rn = np.einsum("bmr,bm->br", np.abs(M), rv) + np.einsum("bmr,bm->br", R, np.abs(mv) + rv)
    return Mn, Rn


def _axis(kind, mid, half):
    """(nodes (m,), inverse interpolation matrix (m, m)) of one variable."""
    if kind == "const":
        return np.array([mid]), np.ones((1, 1))
    if kind == "trig":
        u = _TWO_PI * np.arange(-2, 3) / 5.0
        V = np.stack([np.ones(5), np.cos(u), np.sin(u), np.cos(2 * u), np.sin(2 * u)], 1)
        return mid + u, np.linalg.inv(V)
    t = np.array([-1.0, 0.0, 1.0])
    V = np.stack([np.ones(3), t, t * t], 1)
    return mid + half * t, np.linalg.inv(V)


def expansion(robot, quantity: str, lo, hi, *, seed: int = 0) -> Expansion | str:
    """The exact expansion of the raw features of ``quantity`` over the box [lo, hi] (d,), or a
    sentence saying why there is none (:func:`proof_obstacle`, or a held-out residual above
    round-off)."""
    why = proof_obstacle(robot, quantity)
    if why is not None:
        return why
    n = robot.n
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    mid, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
    revolute = [j.shortname() in REVOLUTE for j in list(robot.model.joints)[1:]]
    kinds = []
    for i in range(len(lo)):
        if half[i] == 0:
            kinds.append("const")
        elif i < n and revolute[i]:
            kinds.append("trig")
        else:
            kinds.append("poly")
    axes = [_axis(k, m, h) for k, m, h in zip(kinds, mid, half)]
    grid = np.stack(np.meshgrid(*[a[0] for a in axes], indexing="ij"), -1).reshape(-1, len(lo))
    vals = features_batch(robot, quantity, grid)                       # (G, F)
    F = vals.shape[1]
    T = vals.T.reshape((F,) + tuple(len(a[0]) for a in axes))
    for i, (_, Vi) in enumerate(axes):
        T = np.moveaxis(np.tensordot(Vi, T, axes=([1], [i + 1])), 0, i + 1)
    rng = np.random.default_rng(seed_stream(seed, 6))
    Xc = lo + rng.random((CHECK_STATES, len(lo))) * (hi - lo)
    exp = Expansion(tuple(kinds), mid, half, T, np.zeros(F), np.zeros(F))
    resid = np.abs(exp.values(Xc) - features_batch(robot, quantity, Xc)).max(0)
    csum = np.abs(T).reshape(F, -1).sum(1)
    worst = float(np.max(resid / (1.0 + csum)))
    if worst > CHECK_TOL:
        return (f"the features are not of the expected finite form (held-out residual {worst:.2e} relative): "
                "the model is outside the theorem's hypotheses")
    return Expansion(tuple(kinds), mid, half, T, resid, 10.0 * resid + 1e-12 * csum)


class Enclosure(NamedTuple):
    """Proven bounds of some features (module docstring).

    lower, upper : (m,)        rigorous bounds (allowance included)
    attained_min, attained_max : (m,)   best values found at states (cell centres and the given ones)
    cells : int                cells evaluated, over all features
    complete : bool            every feature reached the tolerance within the cell budget
    seconds : float
    """

    lower: np.ndarray
    upper: np.ndarray
    attained_min: np.ndarray
    attained_max: np.ndarray
    cells: int
    complete: bool
    seconds: float


def enclose(exp: Expansion, features, lo, hi, *, attained_min, attained_max, tol, max_cells=DEFAULT_MAX_CELLS,
            stop_early: bool = True):
    """Branch and bound for each feature in ``features`` over the box [lo, hi] (d,); ``attained_*``
    (m,) are values already found at states (they prune from the start), ``tol`` (m,) absolute;
    ``max_cells`` per feature. ``stop_early``: return at the first feature that does not reach its
    tolerance (``complete`` False; the later features' bounds are then ±inf)."""
    t0 = time.perf_counter()
    features = np.asarray(features, int)
    m = len(features)
    lower, upper = np.full(m, -np.inf), np.full(m, np.inf)
    amin, amax = np.array(attained_min, float), np.array(attained_max, float)
    total, complete = 0, True
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    for j, k in enumerate(features):
        cl, ch = lo[None].copy(), hi[None].copy()
        want_max = want_min = np.ones(1, bool)
        up, dn = -np.inf, np.inf
        spent = 0
        tk = max(float(tol[j]), 4.0 * float(exp.allowance[k]))  # below the allowance nothing can be gained
        while len(cl):
            L, U, fc, spread = _batched(exp, int(k), cl, ch)
            spent += len(cl)
            amax[j] = max(amax[j], float(fc.max()))
            amin[j] = min(amin[j], float(fc.min()))
            # a side stops needing a cell once its bound is within tol of an attained value
            done_max = want_max & (U <= amax[j] + tk)
            done_min = want_min & (L >= amin[j] - tk)
            out_of_budget = spent >= max_cells
            if out_of_budget:
                complete = complete and not bool(np.any((want_max & ~done_max) | (want_min & ~done_min)))
                done_max, done_min = want_max, want_min
            up = max(up, float(U[done_max].max())) if done_max.any() else up
            dn = min(dn, float(L[done_min].min())) if done_min.any() else dn
            want_max, want_min = want_max & ~done_max, want_min & ~done_min
            keep = want_max | want_min
            if out_of_budget:
                break
            cl, ch, spread = cl[keep], ch[keep], spread[keep]
            want_max, want_min = want_max[keep], want_min[keep]
            if not len(cl):
                break
            axis = np.argmax(spread, 1)
            rows = np.arange(len(cl))
            cut = 0.5 * (cl[rows, axis] + ch[rows, axis])
            left_hi, right_lo = ch.copy(), cl.copy()
            left_hi[rows, axis] = cut
            right_lo[rows, axis] = cut
            cl, ch = np.vstack([cl, right_lo]), np.vstack([left_hi, ch])
            want_max, want_min = np.tile(want_max, 2), np.tile(want_min, 2)
        total += spent
        a = float(exp.allowance[k])
        lower[j] = min(dn, amin[j]) - a
        upper[j] = max(up, amax[j]) + a
        if stop_early and not complete:
            break
    return Enclosure(lower, upper, amin, amax, total, complete, time.perf_counter() - t0)


def _batched(exp, k, cl, ch):
    parts = [exp.bounds(k, cl[s:s + CELL_BATCH], ch[s:s + CELL_BATCH]) for s in range(0, len(cl), CELL_BATCH)]
    return tuple(np.concatenate([p[i] for p in parts]) for i in range(4))
