"""Affine matrix families over a parameter box: the one type behind every polytopic model.

    X(θ) = X_c + Σ_k θ_k G_k,   lower ≤ θ ≤ upper   (the box; lower_k < upper_k)

This module owns the box arithmetic shared by every such model: the vertex convention
(vertex i ∈ {0, 1}^p, θ^i_k = lower_k if bit k of i is 0 else upper_k, index j = Σ_k bit_k 2^k),
the one vertex routine (with the :data:`MAX_VERTEX_PARAMETERS` guard), the memberships
w₁ᵏ = (θ_k − lower_k)/span_k clipped to [0, 1], w₀ᵏ = 1 − w₁ᵏ, the tensor-product vertex
weights w_j = Π_k wᵏ_{bit k of j}, the centre and radius, containment and the excursion
beyond the box.

Users: :class:`ctpdc.embedding.ConvexModel` (A(θ) of the error system, DESIGN.md §5, plus
its θ-map) and :class:`ctpdc.embedding.mass.MassPolytope` (M(φ), DESIGN.md §7). A new
uncertainty model that is affine over a box is an :class:`AffineFamily` plus whatever maps
the robot's state to its parameters; one that is not (the norm-bounded mass ball) is its
own type. F(θ) of a design is in :mod:`ctpdc.scheduling`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import InputError

__all__ = ["AffineFamily", "vertex_bits", "MAX_VERTEX_PARAMETERS"]

#: Largest p for which the vertices or the vertex weights (2^p items) are materialized.
MAX_VERTEX_PARAMETERS = 20


def vertex_bits(p: int) -> np.ndarray:
    """(2^p, p) array of 0/1: row j holds the bits of vertex j (bit k = (j >> k) & 1)."""
    j = np.arange(2 ** p)[:, None]
    return ((j >> np.arange(p)[None, :]) & 1).astype(np.int8)


def check_vertex_count(p: int, what: str) -> None:
    """Raise InputError if 2^p vertices are too many to list (p > :data:`MAX_VERTEX_PARAMETERS`)."""
    if p > MAX_VERTEX_PARAMETERS:
        raise InputError(f"{what}: p = {p} parameters means 2^{p} vertices, more than "
                         f"2^{MAX_VERTEX_PARAMETERS}; use an affine (cube) design for this many")


def _frozen(x) -> np.ndarray:
    """A read-only float view of x (the caller's array stays writable)."""
    a = np.asarray(x, dtype=float).view()
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class AffineFamily:
    """X(θ) = const + Σ_k θ_k basis[k] over the box lower ≤ θ ≤ upper.

    Attributes
    ----------
    const : (*shape)        X_c (any matrix shape, e.g. (2n, 2n) for A, (n, n) for M)
    basis : (p, *shape)     G_k
    lower, upper : (p,)     the box, lower < upper
    names : tuple[str]      one per parameter (default "theta0", "theta1", ...)

    Arrays are stored as read-only float views. Every θ argument is (..., p), batched.
    """

    const: np.ndarray
    basis: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    names: tuple = ()

    def __post_init__(self):
        lower = _frozen(np.asarray(self.lower, float).reshape(-1))
        upper = _frozen(np.asarray(self.upper, float).reshape(-1))
        const = _frozen(self.const)
        p = lower.shape[0]
        basis = np.asarray(self.basis, float)
        if basis.shape != (p,) + const.shape:
            if basis.size != p * const.size:
                raise InputError(f"AffineFamily: basis has shape {basis.shape}, expected {(p,) + const.shape}")
            basis = basis.reshape((p,) + const.shape)
        if upper.shape != (p,):
            raise InputError(f"AffineFamily: upper has shape {upper.shape}, expected ({p},)")
        if np.any(~(lower < upper)):
            raise InputError("AffineFamily: every parameter needs lower < upper")
        names = tuple(str(x) for x in self.names) if self.names else tuple(f"theta{k}" for k in range(p))
        if len(names) != p:
            raise InputError(f"AffineFamily: {len(names)} names for {p} parameters")
        for k, v in (("const", const), ("basis", _frozen(basis)), ("lower", lower), ("upper", upper),
                     ("names", names)):
            object.__setattr__(self, k, v)

    # -- shape -----------------------------------------------------------------------------
    @property
    def p(self) -> int:
        """Number of parameters."""
        return self.lower.shape[0]

    @property
    def shape(self) -> tuple:
        """Shape of one matrix X(θ)."""
        return self.const.shape

    @property
    def span(self) -> np.ndarray:
        """upper − lower, (p,)."""
        return self.upper - self.lower

    # -- the family ------------------------------------------------------------------------
    def at(self, theta) -> np.ndarray:
        """X(θ) = X_c + Σ θ_k G_k; θ (..., p) → (..., *shape)."""
        return self.const + np.tensordot(np.asarray(theta, float), self.basis, axes=1)

    def center(self) -> np.ndarray:
        """X at the centre of the box, (*shape)."""
        return self.at(0.5 * (self.lower + self.upper))

    def center_radius(self) -> tuple[np.ndarray, np.ndarray]:
        """θ = center + radius ⊙ δ with δ ∈ [−1, 1]^p: (center, radius), each (p,)."""
        return 0.5 * (self.upper + self.lower), 0.5 * (self.upper - self.lower)

    # -- the box ---------------------------------------------------------------------------
    def contains(self, theta, tol: float = 0.0) -> np.ndarray:
        """True where every θ_k lies in [lower_k − tol·span_k, upper_k + tol·span_k]; (..., p) → (...)."""
        th = np.asarray(theta, float)
        span = self.upper - self.lower
        return np.all((th >= self.lower - tol * span) & (th <= self.upper + tol * span), axis=-1)

    def excursion(self, theta) -> np.ndarray:
        """θ's largest excursion beyond the box in units of the span, (..., p) → (...):
        max_k max(θ_k − upper_k, lower_k − θ_k) / span_k, ≤ 0 exactly inside the box,
        −inf when p = 0, NaN for a NaN θ."""
        th = np.asarray(theta, float)
        if not self.p:
            return np.full(th.shape[:-1], -np.inf)
        e = np.maximum(th - self.upper, self.lower - th) * (1.0 / (self.upper - self.lower))
        return e.max(axis=-1)

    def memberships(self, theta) -> np.ndarray:
        """(w₀ᵏ, w₁ᵏ) per parameter, w₁ᵏ = (θ_k − lower_k)/span_k clipped to [0, 1], w₀ᵏ = 1 − w₁ᵏ;
        θ (..., p) → (..., p, 2)."""
        th = np.asarray(theta, float)
        w1 = np.clip((th - self.lower) / (self.upper - self.lower), 0.0, 1.0)
        return np.stack([1.0 - w1, w1], axis=-1)

    def weights(self, theta) -> np.ndarray:
        """Vertex weights w_j = Π_k wᵏ_{bit k of j} (tensor product of :meth:`memberships`);
        θ (..., p) → (..., 2^p), index order of :func:`vertex_bits`. Non-negative, summing to 1
        (to rounding); inside the box Σ_j w_j θ^j = θ."""
        check_vertex_count(self.p, "weights")
        return product_weights(self.memberships(theta))

    # -- vertices --------------------------------------------------------------------------
    def vertex_parameters(self) -> np.ndarray:
        """θ at every vertex, (2^p, p): θ^j_k = upper_k if bit k of j else lower_k."""
        check_vertex_count(self.p, "vertices")
        return np.where(vertex_bits(self.p) == 1, self.upper, self.lower)

    def vertices(self) -> np.ndarray:
        """X at every vertex, (2^p, *shape)."""
        return self.at(self.vertex_parameters())

    # -- persistence -----------------------------------------------------------------------
    def to_dict(self) -> dict:
        """JSON-ready dict (lists of floats)."""
        return {"const": self.const.tolist(), "basis": self.basis.tolist(), "lower": self.lower.tolist(),
                "upper": self.upper.tolist(), "names": list(self.names)}

    @classmethod
    def from_dict(cls, d: dict) -> "AffineFamily":
        """Inverse of :meth:`to_dict` (shapes are validated)."""
        try:
            return cls(const=np.asarray(d["const"], float), basis=np.asarray(d["basis"], float),
                       lower=np.asarray(d["lower"], float), upper=np.asarray(d["upper"], float),
                       names=tuple(d.get("names", ())))
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(f"AffineFamily: malformed record ({exc})") from None


def product_weights(mu: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """Tensor-product vertex weights from memberships mu (..., p, 2) → (..., 2^p):
    w_j = Π_k mu[..., k, bit k of j]. A loop over p (never 2^p): after step k the first 2^(k+1)
    entries hold the weights of the first k + 1 parameters. ``out``: a (..., 2^p) buffer."""
    p = mu.shape[-2]
    w = np.empty(mu.shape[:-2] + (1 << p,)) if out is None else out
    w[..., 0] = 1.0
    for k in range(p):
        h = 1 << k
        np.multiply(w[..., :h], mu[..., k, 1, None], out=w[..., h:2 * h])
        w[..., :h] *= mu[..., k, 0, None]
    return w
