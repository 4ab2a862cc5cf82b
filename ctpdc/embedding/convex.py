"""The exact convex (polytopic) model of the error system (shared/DESIGN.md §5).

    d/dt ē = D(q) (A(θ) + B F) ē,   A(θ) = A_c + Σ_k θ_k G_k,   θ ∈ [lower, upper] (box)

θ are the scheduling parameters. In the plain model (the paper's), θ_k is one
non-constant entry z_k of −N1 or −N2 and G_k the unit matrix at its place in
A = [[0, I], [−N1, −N2]]. In a reduced model, the scheduled entries are an
affine function z = z0 + T θ of fewer parameters. Either way θ is computed
from a factorization by the linear map θ = L z + c, with z the scheduled
entries (``entries``) read from (N1, N2).

What feeds θ (``feeds``): "N" (the torque law: z from N1, N2) or "MinvN" (the
acceleration law, DESIGN.md §9: z from M(q)⁻¹N1, M(q)⁻¹N2, so that A(θ) = [[0, I],
[−M⁻¹N1, −M⁻¹N2]] is the true closed loop's matrix); :meth:`ThetaMap.feed` turns a
factorization (N1, N2, M) into the matrices θ is read from.

This module owns the model: :class:`ConvexModel` = the affine family A(θ) over the box
(:class:`~ctpdc.embedding.family.AffineFamily`, which owns vertices, memberships and
weights) + its θ-map (:class:`ThetaMap`, the one computation of θ from (N1, N2)). F(θ)
of a design is in :mod:`ctpdc.scheduling`.

Vertices: i ∈ {0, 1}^p, A_i = A(θ^i) with θ^i_k = lower_k if i_k = 0 else
upper_k; vertex index j = Σ_k i_k 2^k (bit k ↔ parameter k). Membership
w₀ᵏ = (upper_k − θ_k)/(upper_k − lower_k), w₁ᵏ = 1 − w₀ᵏ; w_i = Π_k wᵏ_{i_k}.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from .family import MAX_VERTEX_PARAMETERS, AffineFamily, vertex_bits

__all__ = ["ConvexModel", "ThetaMap", "unit_basis", "vertex_bits", "MAX_VERTEX_PARAMETERS", "FEEDS"]

#: What θ is read from: the factorization's N1, N2 ("N") or M(q)⁻¹N1, M(q)⁻¹N2 ("MinvN").
FEEDS = ("N", "MinvN")


def unit_basis(n: int, entries: np.ndarray) -> np.ndarray:
    """G_k for scheduled entries (matrix, row, col): the unit matrix at the place of
    −N1[row, col] (matrix 0) or −N2[row, col] (matrix 1) in the 2n×2n A. Shape (p, 2n, 2n)."""
    entries = np.asarray(entries, dtype=int).reshape(-1, 3)
    G = np.zeros((len(entries), 2 * n, 2 * n))
    for k, (m, i, j) in enumerate(entries):
        G[k, n + i, (n if m else 0) + j] = 1.0
    return G


@dataclass(frozen=True, eq=False)
class ThetaMap:
    """θ = L z + c with z_e = −N{m}[i, j] for each scheduled entry e = (m, i, j) of (N1, N2).

    The rows of a factorization are NN = (vec N1, vec N2) (B, 2n²), row-major; entry
    (m, i, j) is column ``columns[e]`` = m n² + i n + j. When every row of L has one
    nonzero (the usual case, each θ_k scaling one raw entry), θ is a gather:
    θ_k = NN[:, idx_k] · scale_k + c_k (``gather`` = (idx, scale), else None).

    With ``feeds="MinvN"`` the matrices read are M(q)⁻¹N1, M(q)⁻¹N2 in place of N1, N2
    (:meth:`feed`): :meth:`of` then takes M, and the rows NN of :meth:`of_rows` are
    (vec M⁻¹N1, vec M⁻¹N2) (damping included in N2 before M⁻¹ is applied).

    Attributes: n (joints), entries (q, 3) int, L (p, q), c (p,), feeds ('N' | 'MinvN'),
    columns (q,) int64, gather (idx (p,) int64, scale (p,)) or None.
    """

    n: int
    entries: np.ndarray
    L: np.ndarray
    c: np.ndarray
    feeds: str = "N"

    def __post_init__(self):
        if self.feeds not in FEEDS:
            raise InputError(f"ThetaMap: feeds must be one of {', '.join(map(repr, FEEDS))}, got {self.feeds!r}")
        n = self.n
        e = np.asarray(self.entries, int).reshape(-1, 3)
        cols = (e[:, 0] * n * n + e[:, 1] * n + e[:, 2]).astype(np.int64)
        Lm = np.asarray(self.L, float)
        gather = None
        if Lm.shape[0] and np.all(np.count_nonzero(Lm, axis=1) == 1):
            col = np.argmax(Lm != 0, axis=1)
            gather = (cols[col], -Lm[np.arange(Lm.shape[0]), col])  # z = −NN: the sign goes to scale
        object.__setattr__(self, "columns", cols)
        object.__setattr__(self, "gather", gather)

    @property
    def p(self) -> int:
        """Number of parameters θ."""
        return self.L.shape[0]

    def feed(self, N1: np.ndarray, N2: np.ndarray, M: np.ndarray | None = None):
        """The matrices θ is read from, (..., n, n) each: (N1, N2) for feeds 'N', or
        (M⁻¹N1, M⁻¹N2) for feeds 'MinvN' (M (..., n, n) the mass matrix at q; required)."""
        if self.feeds == "N":
            return N1, N2
        if M is None:
            raise InputError("ThetaMap: this model's θ is read from M(q)⁻¹N1, M(q)⁻¹N2 (the acceleration "
                             "law): pass the mass matrix M at q")
        M = np.asarray(M, float)
        G = np.linalg.solve(M[..., None, :, :], np.stack([np.asarray(N1, float), np.asarray(N2, float)], axis=-3))
        return G[..., 0, :, :], G[..., 1, :, :]

    def values(self, N1: np.ndarray, N2: np.ndarray) -> np.ndarray:
        """z = the scheduled raw entries −N{m}[i, j]; N1, N2 (..., n, n) → (..., q)."""
        e = np.asarray(self.entries, int).reshape(-1, 3)
        stack = np.stack([N1, N2], axis=-3)  # (..., 2, n, n)
        return -stack[..., e[:, 0], e[:, 1], e[:, 2]]

    def of(self, N1: np.ndarray, N2: np.ndarray, M: np.ndarray | None = None) -> np.ndarray:
        """θ from a factorization; N1, N2 (..., n, n) → (..., p); M (..., n, n): the mass
        matrix at q, required for feeds 'MinvN' (ignored for 'N')."""
        N1, N2 = self.feed(np.asarray(N1, float), np.asarray(N2, float), M)
        if self.gather is None:
            return self.values(N1, N2) @ self.L.T + self.c
        lead, nn = N1.shape[:-2], self.n * self.n
        NN = np.concatenate([N1.reshape(-1, nn), N2.reshape(-1, nn)], axis=1)
        return self.of_rows(NN).reshape(lead + (self.p,))

    def of_rows(self, NN: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """θ (B, p) from the rows NN = (vec N1, vec N2) (B, 2n²); ``out``: a (B, p) buffer."""
        if self.gather is None:
            z = np.negative(NN[:, self.columns])
            return np.add(np.matmul(z, self.L.T), self.c, out=out)
        idx, scale = self.gather
        theta = np.empty((len(NN), len(idx))) if out is None else out
        np.take(NN, idx, axis=1, out=theta, mode="clip")  # valid indices; "raise" would buffer
        theta *= scale
        theta += self.c
        return theta

    def dense(self, damping=None) -> tuple[np.ndarray, np.ndarray]:
        """(T (p, 2n²), c') with θ = T · NN + c' on the rows NN = (vec N1, vec N2) (2n²,).
        ``damping`` (n,): the joint damping D of rows whose N2 excludes it (N2 + diag D is the
        factorization's): folded into c' = c + T vec(0, diag D)."""
        n, nn = self.n, self.n * self.n
        if self.feeds == "MinvN" and damping is not None and np.any(np.asarray(damping) != 0):
            raise InputError("ThetaMap.dense: θ is read from M(q)⁻¹N2, so the damping cannot be folded into "
                             "a constant: give rows that include it")
        T = np.zeros((self.p, 2 * nn))
        for col, k in enumerate(self.columns):
            T[:, k] -= self.L[:, col]  # z = −N{m}[i, j]
        c = np.array(self.c, dtype=float)
        if damping is not None and np.any(np.asarray(damping) != 0):
            vecD = np.zeros(2 * nn)
            vecD[nn:] = np.diag(np.asarray(damping, float)).ravel()
            c = c + T @ vecD
        return T, c


@dataclass(frozen=True, eq=False)
class ConvexModel:
    """A(θ) = A_c + Σ θ_k G_k over the box lower ≤ θ ≤ upper, and θ's map from (N1, N2).

    By composition: ``family`` is the :class:`~ctpdc.embedding.family.AffineFamily`
    (A_const, G, lower, upper, names), which answers every question about the box and
    its vertices; ``theta_map`` is the :class:`ThetaMap` (entries, L, c). The methods
    below delegate to them (composition, not subclassing, keeps the field names and the
    constructor every stage uses).

    Attributes
    ----------
    n : int                   joints; the error state ē has 2n entries
    A_const : (2n, 2n)        A_c (holds [[0, I], [·, ·]] and the constant entries)
    G : (p, 2n, 2n)           basis matrices
    lower, upper : (p,)       parameter bounds (safety margin included)
    names : tuple[str]        one per parameter, e.g. "-N1[0,1]" or "theta3"
    entries : (q, 3) int      scheduled raw entries (matrix 0|1, row, col) of N1|N2
    L : (p, q), c : (p,)      θ = L z + c, z_k = −N{matrix}[row, col]
    feeds : 'N' | 'MinvN'     z from N1, N2, or from M(q)⁻¹N1, M(q)⁻¹N2 (the acceleration law)
    """

    n: int
    A_const: np.ndarray
    G: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    names: tuple
    entries: np.ndarray
    L: np.ndarray
    c: np.ndarray
    feeds: str = "N"

    def __post_init__(self):
        p = len(self.names)
        n2 = 2 * self.n
        shapes = {"A_const": (self.A_const.shape, (n2, n2)), "G": (self.G.shape, (p, n2, n2)),
                  "lower": (self.lower.shape, (p,)), "upper": (self.upper.shape, (p,)),
                  "L": (self.L.shape, (p, len(self.entries))), "c": (self.c.shape, (p,))}
        for what, (got, want) in shapes.items():
            if tuple(got) != want:
                raise InputError(f"ConvexModel: {what} has shape {tuple(got)}, expected {want}")
        if np.any(~(self.lower < self.upper)):
            raise InputError("ConvexModel: every parameter needs lower < upper")
        for a in (self.A_const, self.G, self.lower, self.upper, self.L, self.c):
            a.setflags(write=False)
        object.__setattr__(self, "family", AffineFamily(self.A_const, self.G, self.lower, self.upper, self.names))
        object.__setattr__(self, "theta_map", ThetaMap(self.n, self.entries, self.L, self.c, self.feeds))

    @property
    def p(self) -> int:
        """Number of scheduling parameters."""
        return len(self.names)

    @property
    def B(self) -> np.ndarray:
        """B = [[0], [I]], shape (2n, n)."""
        return np.vstack([np.zeros((self.n, self.n)), np.eye(self.n)])

    def scheduled_values(self, N1: np.ndarray, N2: np.ndarray) -> np.ndarray:
        """z = the scheduled raw entries −N{m}[i, j]; N1, N2 (..., n, n) → (..., q)."""
        return self.theta_map.values(N1, N2)

    def parameters(self, N1: np.ndarray, N2: np.ndarray, M: np.ndarray | None = None) -> np.ndarray:
        """θ = L z + c from a factorization; (..., n, n) → (..., p) (M: for feeds 'MinvN')."""
        return self.theta_map.of(N1, N2, M)

    def A(self, theta: np.ndarray) -> np.ndarray:
        """A(θ) = A_c + Σ θ_k G_k; θ (..., p) → (..., 2n, 2n)."""
        return self.family.at(theta)

    def in_domain(self, theta: np.ndarray, tol: float = 0.0) -> np.ndarray:
        """True where every θ_k lies in [lower_k − tol·span, upper_k + tol·span]; (..., p) → (...)."""
        return self.family.contains(theta, tol)

    def memberships(self, theta: np.ndarray) -> np.ndarray:
        """(w₀ᵏ, w₁ᵏ) per parameter, clipped to [0, 1]; θ (..., p) → (..., p, 2)."""
        return self.family.memberships(theta)

    def weights(self, theta: np.ndarray) -> np.ndarray:
        """Vertex weights w_j = Π_k wᵏ_{bit k of j} as a tensor product; θ (..., p) → (..., 2^p).

        Non-negative and summing to 1 (up to round-off); index order as :func:`vertex_bits`.
        """
        return self.family.weights(theta)

    def vertex_parameters(self) -> np.ndarray:
        """θ at every vertex, (2^p, p)."""
        return self.family.vertex_parameters()

    def vertices(self) -> np.ndarray:
        """A_i at every vertex, (2^p, 2n, 2n)."""
        return self.family.vertices()

    def center_radius(self) -> tuple[np.ndarray, np.ndarray]:
        """θ = center + radius ⊙ δ with δ ∈ [−1, 1]^p: (center, radius), each (p,)."""
        return self.family.center_radius()

    def to_dict(self) -> dict:
        """JSON-ready dict (lists of floats)."""
        return {"n": self.n, "A_const": self.A_const.tolist(), "G": self.G.tolist(),
                "lower": self.lower.tolist(), "upper": self.upper.tolist(), "names": list(self.names),
                "entries": self.entries.tolist(), "L": self.L.tolist(), "c": self.c.tolist(), "feeds": self.feeds}

    @classmethod
    def from_dict(cls, d: dict) -> "ConvexModel":
        """Inverse of :meth:`to_dict` (shapes are validated)."""
        n = int(d["n"])
        p = len(d["names"])
        ent = np.asarray(d["entries"], dtype=int).reshape(-1, 3)
        return cls(n=n, A_const=np.asarray(d["A_const"], float),
                   G=np.asarray(d["G"], float).reshape(p, 2 * n, 2 * n),
                   lower=np.asarray(d["lower"], float), upper=np.asarray(d["upper"], float),
                   names=tuple(d["names"]), entries=ent,
                   L=np.asarray(d["L"], float).reshape(p, len(ent)), c=np.asarray(d["c"], float),
                   feeds=str(d.get("feeds", "N")))  # files written before feeds existed: "N"

    @classmethod
    def from_entries(cls, n: int, entries, lower, upper, constants=None, feeds: str = "N") -> "ConvexModel":
        """The plain (unreduced) model: θ_k = z_k = −N{m}[i, j] for each scheduled entry
        (−(M⁻¹N{m})[i, j] with ``feeds="MinvN"``).

        ``constants``: optional (2, n, n) values of −N1, −N2 for the entries that
        are not scheduled (0 where unknown).
        """
        ent = np.asarray(entries, dtype=int).reshape(-1, 3)
        A_c = np.zeros((2 * n, 2 * n))
        A_c[:n, n:] = np.eye(n)
        if constants is not None:
            C = np.asarray(constants, float).reshape(2, n, n).copy()
            C[ent[:, 0], ent[:, 1], ent[:, 2]] = 0.0
            A_c[n:, :n] = C[0]
            A_c[n:, n:] = C[1]
        head = "-N" if feeds == "N" else "-MinvN"
        names = tuple(f"{head}{m + 1}[{i},{j}]" for m, i, j in ent)
        p = len(ent)
        return cls(n=n, A_const=A_c, G=unit_basis(n, ent), lower=np.asarray(lower, float).copy(),
                   upper=np.asarray(upper, float).copy(), names=names, entries=ent,
                   L=np.eye(p), c=np.zeros(p), feeds=feeds)
