"""Reduction of the scheduling parameters by exact affine dependence (beyond the paper).

Scheduled entries z (q of them) that are affine functions of fewer
parameters, z = z0 + T θ with r < q, need only 2^r vertices. Detection, from
samples Z (S, q) of the entries at states of the domain:

1. scale each column by its span and centre it; the numerical rank r of the
   centred samples (singular values above ``tol`` × the largest) is the number
   of independent directions;
2. a column-pivoted QR picks r entries S that span them, and least squares
   gives z = z0 + T z_S (T[S] = I, z0[S] = 0): the parameters θ are r of the
   entries themselves, so θ = L z with L a selection (L T = I, c = 0) and the
   bounds of θ are the validated bounds of those entries: the box in θ holds
   every reachable θ with no extra search;
3. the relation is accepted (``exact``) only when it reconstructs every entry
   of held-out samples to ``tol`` × its span.

The relation holds for the Jacobians ∂N/∂q, ∂N/∂v at every state of the box;
N1, N2 are averages of those Jacobians along a segment, and averaging keeps an
affine relation, so it holds for every factorization too.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import qr

from ..errors import InputError
from .convex import ConvexModel, unit_basis

__all__ = ["Reduction", "find_reduction", "reduced_model"]


@dataclass(frozen=True, eq=False)
class Reduction:
    """z = z0 + T θ with θ = z[selected] (an exact affine dependence among entries).

    Attributes
    ----------
    rank : int                  r, number of independent entries
    selected : (r,) int         indices (into the scheduled entries) of the parameters θ
    T : (q, r), z0 : (q,)       the affine map (T[selected] = I, z0[selected] = 0)
    exact : bool                held-out reconstruction within tol × span for every entry
    residual : float            largest held-out reconstruction error / span
    tol : float
    names : tuple[str]          names of all q scheduled entries
    singular_values : (q,)      of the span-scaled, centred fit samples
    """

    rank: int
    selected: np.ndarray
    T: np.ndarray
    z0: np.ndarray
    exact: bool
    residual: float
    tol: float
    names: tuple
    singular_values: np.ndarray

    @property
    def L(self) -> np.ndarray:
        """θ = L z: the (r, q) selection matrix; L T = I."""
        L = np.zeros((self.rank, len(self.z0)))
        L[np.arange(self.rank), self.selected] = 1.0
        return L

    def reconstruct(self, theta: np.ndarray) -> np.ndarray:
        """z = z0 + T θ; θ (..., r) → (..., q)."""
        return self.z0 + np.asarray(theta, float) @ self.T.T

    def to_dict(self) -> dict:
        return {"rank": self.rank, "selected": self.selected.tolist(), "T": self.T.tolist(),
                "z0": self.z0.tolist(), "exact": self.exact, "residual": self.residual, "tol": self.tol,
                "names": list(self.names), "singular_values": self.singular_values.tolist()}

    @classmethod
    def from_dict(cls, d: dict) -> "Reduction":
        q = len(d["names"])
        return cls(rank=int(d["rank"]), selected=np.asarray(d["selected"], int),
                   T=np.asarray(d["T"], float).reshape(q, int(d["rank"])), z0=np.asarray(d["z0"], float),
                   exact=bool(d["exact"]), residual=float(d["residual"]), tol=float(d["tol"]),
                   names=tuple(d["names"]), singular_values=np.asarray(d["singular_values"], float))


def find_reduction(Z_fit: np.ndarray, Z_check: np.ndarray, span: np.ndarray, *, tol: float = 1e-9,
                   names=None) -> Reduction:
    """Detect z = z0 + T z_S from samples Z_fit (S, q), checked on held-out Z_check (S', q).

    ``span`` (q,) scales each entry (e.g. its bound width); must be > 0.
    """
    Z_fit = np.asarray(Z_fit, float)
    Z_check = np.asarray(Z_check, float)
    span = np.asarray(span, float)
    q = Z_fit.shape[1]
    if Z_fit.ndim != 2 or Z_check.ndim != 2 or Z_check.shape[1] != q or span.shape != (q,):
        raise InputError(f"find_reduction: need Z_fit (S, q), Z_check (S', q), span (q,); got "
                         f"{Z_fit.shape}, {Z_check.shape}, {span.shape}")
    if np.any(~(span > 0)):
        raise InputError("find_reduction: every span must be > 0")
    if Z_fit.shape[0] < q + 1:
        raise InputError(f"find_reduction: need more than {q} fit samples, got {Z_fit.shape[0]}")
    names = tuple(names) if names is not None else tuple(f"z{k}" for k in range(q))
    Y = Z_fit / span
    mean = Y.mean(0)
    Yc = Y - mean
    sv = np.linalg.svd(Yc, compute_uv=False)
    r0 = max(1, int(np.count_nonzero(sv > tol * max(sv[0], 1e-300))))
    _, _, piv = qr(Yc, mode="economic", pivoting=True)
    for r in range(r0, q + 1):  # the smallest rank, from the detected one up, that is exact
        sel, T, z0 = _fit(Yc, mean, span, piv[:r])
        resid = max(_residual(Z_check, sel, T, z0, span), _residual(Z_fit, sel, T, z0, span))
        if resid <= tol:
            break
    return Reduction(rank=r, selected=sel, T=T, z0=z0, exact=bool(resid <= tol), residual=resid,
                     tol=float(tol), names=names, singular_values=sv)


def _fit(Yc, mean, span, cols):
    """Least-squares z = z0 + T z_S on span-scaled centred samples: (sel, T (q, r), z0 (q,))."""
    sel = np.sort(np.asarray(cols, int))
    r = len(sel)
    Ts, *_ = np.linalg.lstsq(Yc[:, sel], Yc, rcond=None)      # y_c = y_c[S] Ts, Ts (r, q)
    Ts = Ts.T
    Ts[sel] = np.eye(r)
    T = Ts * span[:, None] / span[sel][None, :]
    z0 = (mean - Ts @ mean[sel]) * span
    z0[sel] = 0.0
    return sel, T, z0


def _residual(Z, sel, T, z0, span) -> float:
    """Largest |z − (z0 + T z_S)| / span over the samples Z (S, q)."""
    if len(Z) == 0:
        return float("inf")
    return float(np.max(np.abs(z0 + Z[:, sel] @ T.T - Z) / span))


def reduced_model(bounds) -> ConvexModel:
    """The convex model in the independent entries θ = z[selected] of ``bounds.reduction``.

    A(θ) = A_c + Σ_j z0_j E_j + Σ_k θ_k (Σ_j T_jk E_j), θ_k ∈ [lower, upper] of entry selected[k].
    Raises InputError when the bounds carry no exact reduction.
    """
    red = bounds.reduction
    if red is None or not red.exact:
        raise InputError("reduced_model: these bounds have no exact reduction (run sector_bounds with "
                         "reduce_samples > 0, or use the plain model)")
    plain = bounds.convex_model()
    E = unit_basis(bounds.n, bounds.entries)                     # (q, 2n, 2n)
    A_c = plain.A_const + np.tensordot(red.z0, E, axes=1)
    G = np.tensordot(red.T.T, E, axes=1)                          # (r, 2n, 2n)
    sel = red.selected
    return ConvexModel(n=bounds.n, A_const=A_c, G=G, lower=bounds.lower[sel].copy(),
                       upper=bounds.upper[sel].copy(), names=tuple(bounds.names[k] for k in sel),
                       entries=bounds.entries.copy(), L=red.L, c=np.zeros(red.rank))
