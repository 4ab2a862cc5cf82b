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

import numpy as np

try:  # the gufunc behind np.linalg.cholesky: returns NaN for a failed matrix instead of raising
    from numpy.linalg._umath_linalg import cholesky_lo as _cholesky_lo
except (ImportError, AttributeError):  # pragma: no cover - other numpy builds: the eigvalsh path
    _cholesky_lo = None

__all__ = ["positive_definite", "largest"]

#: States evaluated exactly per round of :func:`largest`.
SAMPLE = 32
#: Up to this size d the elimination runs across the stack in numpy (measured 3x faster than
#: LAPACK's per-matrix Cholesky at d = 4, 1.3x at d = 6, slower from d = 8 on).
_ACROSS = 6


def positive_definite(S: np.ndarray) -> np.ndarray:
    """(B,) bool: S_i (B, d, d) symmetric is numerically positive definite: its Cholesky
    factorization (all pivots > 0) succeeds. Non-finite entries give False."""
    B, d = S.shape[0], S.shape[-1]
    if B == 0:
        return np.zeros(0, bool)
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


def largest(H: np.ndarray, k: int, shift: float = 0.0, L: np.ndarray | None = None,
            first=()) -> tuple[np.ndarray, np.ndarray]:
    """The k largest λ_i = λ_max(L (H_i + shift·I) Lᵀ) over a stack H (B, d, d) of symmetric
    matrices (L = I when None; L invertible): (values (k,), indices (k,)), largest first.

    λ_i < t ⟺ t·L⁻¹L⁻ᵀ − shift·I − H_i ≻ 0, tested by Cholesky. ``first``: indices to
    evaluate exactly in the first round (likely maxima), with an evenly spaced sample.
    Exact wherever the proofs hold; a state within rounding of the k-th value may be
    taken for it (ties).
    """
    B, d = H.shape[0], H.shape[1]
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
        S = H[i] + shift * eye if shift else H[i]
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
        pick = np.unique(np.concatenate([np.asarray(first, int), np.arange(0, B, B // SAMPLE)]))
        exact(pick)
        fail = ~positive_definite(np.subtract(kth() * W - shift * eye, H))  # every state at once
        fail[pick] = False
        live = np.flatnonzero(fail)
        while len(live) > 2 * SAMPLE:
            pick = live[::len(live) // SAMPLE][:SAMPLE]
            exact(pick)
            rest = np.setdiff1d(live, pick, assume_unique=True)
            live = rest[~positive_definite(np.subtract(kth() * W - shift * eye, H[rest]))]
            if len(live) > len(rest) // 2:  # the proofs do not thin the states out (ties, flat tops)
                break
    exact(live)
    v, i = np.concatenate(vals), np.concatenate(idx)
    top = np.argsort(-v, kind="stable")[:k]
    return v[top], i[top]
