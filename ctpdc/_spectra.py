"""Largest eigenvalues over stacks of small symmetric matrices, with Cholesky proofs.

verify needs, per chunk of states, the few largest λ_max over a stack of matrices
and how many exceed a threshold, not every state's λ_max. A Cholesky
factorization of t·I − S succeeds exactly when λ_max(S) < t (up to rounding of
order eps·‖S‖, as for eigvalsh itself) and costs 4–11x less than an eigvalsh
for the sizes of verify (2n ≤ 14). :func:`largest` evaluates λ_max exactly on a
few states, proves every other state below the running k-th largest with one
batched Cholesky, and repeats on the states the proof fails for.
"""

from __future__ import annotations

import math

import numpy as np

try:  # the gufunc behind np.linalg.cholesky: returns NaN for a failed matrix instead of raising
    from numpy.linalg._umath_linalg import cholesky_lo as _cholesky_lo
except (ImportError, AttributeError):  # pragma: no cover - other numpy builds: the elimination path
    _cholesky_lo = None
try:  # per-matrix Cholesky in C, without LAPACK's per-call overhead (ctpdc/_kernels.c)
    from . import _kernels
except ImportError:  # pragma: no cover - built without a C compiler: numpy
    _kernels = None

__all__ = ["positive_definite", "largest"]

#: States evaluated exactly per round of :func:`largest`.
SAMPLE = 32
#: States evaluated exactly before the first proof over the whole stack, for k = 1 and k > 1
#: (measured on the UR5 and Panda tube designs: 152–175 exact values per chunk of 2,000
#: instead of 212–231 with 32 for both, the same results).
FIRST_SAMPLE = (12, 24)
#: Up to this size d the elimination runs across the stack in numpy (measured 3x faster than
#: LAPACK's per-matrix Cholesky at d = 4, 1.3x at d = 6, slower from d = 8 on).
_ACROSS = 6


def positive_definite(S: np.ndarray) -> np.ndarray:
    """(B,) bool: S_i (B, d, d) symmetric is numerically positive definite: its Cholesky
    factorization (all pivots > 0) succeeds; a NaN pivot fails. Per matrix in C
    (ctpdc._kernels), else across the stack in numpy up to d = 6 and LAPACK above."""
    B, d = S.shape[0], S.shape[-1]
    if B == 0:
        return np.zeros(0, bool)
    if _kernels is not None:
        ok = np.empty(B, bool)
        _kernels.positive_definite(np.ascontiguousarray(S, dtype=float), ok)
        return ok
    if d > _ACROSS and _cholesky_lo is not None:
        with np.errstate(invalid="ignore"):  # a failed factorization comes back as NaN
            L = _cholesky_lo(S, signature="d->d")
        return np.isfinite(L[:, -1, -1])
    return _eliminate(S)


def _eliminate(S: np.ndarray) -> np.ndarray:
    """:func:`positive_definite` by symmetric Gaussian elimination without pivoting, run for
    all matrices at once on a (d, d, B) copy; a pivot ≤ 0 (or NaN) means not definite."""
    A = np.ascontiguousarray(S.transpose(1, 2, 0))
    d = A.shape[0]
    ok = np.ones(A.shape[2], bool)
    with np.errstate(all="ignore"):  # rows already failed may overflow or divide by zero
        for j in range(d):
            piv = A[j, j]
            ok &= piv > 0
            if j + 1 < d:
                A[j + 1:, j + 1:] -= (A[j + 1:, j] / piv)[:, None, :] * A[j, j + 1:][None, :, :]
    return ok


class Dense:
    """A stack of symmetric matrices H (B, d, d), held as they are."""

    def __init__(self, H: np.ndarray):
        self.H = H
        self.d = H.shape[1]

    def __len__(self) -> int:
        return len(self.H)

    def full(self, idx) -> np.ndarray:
        """H[idx] (len(idx), d, d)."""
        return self.H[idx]

    def subset(self, idx) -> "Dense":
        return Dense(self.H[idx])

    def below(self, C: np.ndarray, idx=None) -> np.ndarray:
        """(len(idx),) bool: C − H_i ≻ 0 for the matrices ``idx`` (all when None)."""
        return positive_definite(np.subtract(C, self.H if idx is None else self.H[idx]))


class LowRank:
    """A stack H_i = H0 + U Z_i + Z_iᵀ Uᵀ (B, d, d), H0 (d, d) symmetric and U (d, r) of rank r
    constant, Z_i (r, d) per matrix, whose Cholesky tests are r×r.

    In the basis Q = [N | U (UᵀU)⁻¹] (Nᵀ U = 0, N orthonormal), QᵀUZ_iQ = [0; Z_i Q], so
    Qᵀ(C − H_i)Q = E − [[0, V1ᵀ], [V1, V2 + V2ᵀ]] with E = Qᵀ(C − H0)Q and Z_i Q = [V1 | V2].
    Its leading (d − r) block E11 does not depend on i: C − H_i ≻ 0 ⟺ E11 ≻ 0 and the r×r
    Schur complement E22 − V2 − V2ᵀ − (E21 − V1) E11⁻¹ (E21 − V1)ᵀ ≻ 0 (Sylvester's law of
    inertia). Verify's loops have r = d/2; H_i itself is formed only for :meth:`full`.
    """

    def __init__(self, H0: np.ndarray, U: np.ndarray, Z: np.ndarray, right: np.ndarray | None = None,
                 out: np.ndarray | None = None):
        """Z: the Z_i (B, r, d); or, with ``right`` (d', d) given, factors X_i (B, r, d') of
        Z_i = X_i · right (one product with right·Q instead of forming every Z_i). ``out``: a
        (B·r·d,) float64 buffer to hold the V_i (see the class docstring)."""
        d, r = U.shape
        self.d, self.r, self.H0, self.U, self.Z, self.right = d, r, H0, U, Z, right
        N = np.linalg.qr(U, mode="complete")[0][:, r:]
        Q = np.hstack([N, U @ np.linalg.inv(U.T @ U)])
        self.Q = Q
        self.H0q = Q.T @ H0 @ Q
        B = Z.shape[0]
        RQ = Q if right is None else right @ Q
        V = None if out is None else out[:B * r * d].reshape(B * r, d)
        self.V = np.matmul(Z.reshape(B * r, -1), RQ, out=V).reshape(B, r, d)  # Z_i Q = [V1 | V2]

    def __len__(self) -> int:
        return len(self.Z)

    def full(self, idx) -> np.ndarray:
        """H[idx] (len(idx), d, d), formed."""
        Z = self.Z[idx] if self.right is None else self.Z[idx] @ self.right
        UZ = self.U @ Z
        return self.H0 + UZ + np.swapaxes(UZ, 1, 2)

    def subset(self, idx) -> "LowRank":
        """The same structure for the matrices ``idx`` only."""
        sub = object.__new__(LowRank)
        sub.__dict__.update(self.__dict__)
        sub.Z, sub.V = self.Z[idx], self.V[idx]
        return sub

    def below(self, C: np.ndarray, idx=None) -> np.ndarray:
        """(len(idx),) bool: C − H_i ≻ 0 for the matrices ``idx`` (all when None)."""
        d, r = self.d, self.r
        V = self.V if idx is None else self.V[idx]
        E = self.Q.T @ C @ self.Q - self.H0q
        E = 0.5 * (E + E.T)
        m = d - r
        try:
            J = np.linalg.cholesky(E[:m, :m])
        except np.linalg.LinAlgError:  # E11 is the same for every i: no C − H_i is definite
            return np.zeros(len(V), bool)
        Jit = np.triu(np.linalg.inv(J).T)  # J⁻ᵀ: upper triangular (its rounding below set to 0)
        if _kernels is not None:  # the same arithmetic per matrix in C
            ok = np.empty(len(V), bool)
            _kernels.schur_definite(np.ascontiguousarray(Jit), np.ascontiguousarray(E[m:, :m]),
                                    np.ascontiguousarray(E[m:, m:]), V, ok)
            return ok
        V2 = V[:, :, m:]
        F = (E[m:, :m] - V[:, :, :m]).reshape(-1, m) @ Jit  # (E21 − V1) J⁻ᵀ
        F = F.reshape(len(V), r, m)
        Sc = E[m:, m:] - V2 - np.swapaxes(V2, 1, 2) - F @ np.swapaxes(F, 1, 2)
        return positive_definite(Sc)


def largest(H, k: int, shift: float = 0.0, L: np.ndarray | None = None,
            first=()) -> tuple[np.ndarray, np.ndarray]:
    """The k largest λ_i = λ_max(L (H_i + shift·I) Lᵀ) over a stack H of symmetric matrices
    (an array (B, d, d), :class:`Dense` or :class:`LowRank`; L = I when None, L invertible):
    (values (k,), indices (k,)), largest first.

    λ_i < t ⟺ t·L⁻¹L⁻ᵀ − shift·I − H_i ≻ 0, tested by Cholesky. ``first``: indices to
    evaluate exactly in the first round (likely maxima), with an evenly spaced sample.
    Exact wherever the proofs hold; a state within rounding of the k-th value may be
    taken for it (ties).
    """
    if isinstance(H, np.ndarray):
        H = Dense(H)
    B, d = len(H), H.d
    k = min(int(k), B)
    if k <= 0:
        return np.empty(0), np.empty(0, int)
    eye = np.eye(d)
    if L is None:
        W = eye
    else:
        Li = np.linalg.inv(L)
        W = Li @ Li.T
        W = 0.5 * (W + W.T)
    vals, idx = [], []

    def exact(i):
        S = H.full(i)
        if shift:
            S = S + shift * eye
        if L is not None:
            S = L @ S @ L.T
        vals.append(np.linalg.eigvalsh(S)[:, -1])
        idx.append(i)

    def kth():
        v = np.concatenate(vals)
        return v[np.argpartition(v, len(v) - k)[len(v) - k]]

    if B <= 2 * SAMPLE or k > SAMPLE:
        live = np.arange(B)
    else:
        s0 = FIRST_SAMPLE[0] if k == 1 else FIRST_SAMPLE[1]
        pick = np.unique(np.concatenate([np.asarray(first, int), np.arange(0, B, B // s0)]))
        exact(pick)
        fail = ~H.below(kth() * W - shift * eye)  # every state at once
        fail[pick] = False
        live = np.flatnonzero(fail)
        while len(live) > 2 * k + 2:
            # about √(live) exact values per round: each leaves about live·k/size states unproved
            size = min(SAMPLE, max(k + 2, math.isqrt(len(live))))
            keep = np.ones(len(live), bool)
            keep[::len(live) // size][:size] = False
            pick, rest = live[~keep], live[keep]
            exact(pick)
            live = rest[~H.below(kth() * W - shift * eye, rest)]
            if len(live) > len(rest) // 2:  # the proofs do not thin the states out (ties, flat tops)
                break
    exact(live)
    v, i = np.concatenate(vals), np.concatenate(idx)
    top = np.argsort(-v, kind="stable")[:k]
    return v[top], i[top]
