"""Pipeline stage 2: the exact factorization of the nonlinear-effects difference.

With x = (q, v), x_d = (q_d, v_d), e = q_d − q, ė = v_d − v and the segment
x(s) = x + s (x_d − x), s ∈ [0, 1] (shared/DESIGN.md §4):

    N(x_d) − N(x) = N1 e + N2 ė,
    N1 = ∫₀¹ ∂N/∂q (x(s)) ds,   N2 = ∫₀¹ ∂N/∂v (x(s)) ds.

This module is the stage's public API: :func:`factorize` and :func:`factorize_batch`
(options and inputs validated here) and their results. The integrals are computed by
the dynamics core (:mod:`ctpdc.dynamics`, which owns the Pinocchio Data objects and the
rules): Gauss–Legendre quadrature on Pinocchio's analytical RNEA derivatives, whose error
estimate compares the rules with m and m' = m + max(4, m/2) nodes; while it misses the
tolerance, m grows to m' and the comparison repeats. The m'-node result is returned: the
integrand is analytic, so the rule converges spectrally and the error of the m'-node rule
is far below the estimate, which is that of the m-node rule.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .dynamics import DEFAULT_TOL, MAX_NODES, Factorization, dynamics_of, gauss_legendre, initial_nodes
from .errors import InputError

__all__ = ["Factorization", "FactorizationBatch", "factorize", "factorize_batch", "gauss_legendre",
           "initial_nodes", "DEFAULT_TOL", "MAX_NODES"]


@dataclass(frozen=True)
class FactorizationBatch:
    """Factorizations of B state pairs: N1, N2 (B, n, n); nodes, error_estimate,
    residual (B,); converged (B,) bool; dN (B, n)."""

    N1: np.ndarray
    N2: np.ndarray
    nodes: np.ndarray
    error_estimate: np.ndarray
    converged: np.ndarray
    residual: np.ndarray
    dN: np.ndarray

    def __len__(self) -> int:
        return self.N1.shape[0]

    def __getitem__(self, i) -> Factorization:
        return Factorization(self.N1[i], self.N2[i], int(self.nodes[i]), float(self.error_estimate[i]),
                             bool(self.converged[i]), float(self.residual[i]), self.dN[i], -1)


def _check_options(nodes, tol, max_nodes):
    if nodes is not None and (int(nodes) != nodes or nodes < 1 or nodes > MAX_NODES):
        raise InputError(f"factorize: nodes must be an integer in [1, {MAX_NODES}], got {nodes}")
    if not (tol > 0):
        raise InputError(f"factorize: tol must be positive, got {tol}")
    if not (4 <= max_nodes <= MAX_NODES):
        raise InputError(f"factorize: max_nodes must be in [4, {MAX_NODES}], got {max_nodes}")


def factorize(robot, q, v, q_d, v_d, *, tol: float = DEFAULT_TOL, nodes: int | None = None,
              max_nodes: int = MAX_NODES) -> Factorization:
    """Factorize N(q_d, v_d) − N(q, v) = N1 (q_d − q) + N2 (v_d − v) exactly.

    Parameters
    ----------
    robot : Robot
    q, v, q_d, v_d : (n,)  measured and desired positions [rad|m] and velocities
    tol : relative tolerance of the quadrature error estimate (see :class:`Factorization`)
    nodes : fixed node count (no error estimate, ``error_estimate`` is NaN);
        for hot loops where the count was chosen beforehand over the domain
    max_nodes : largest node count tried; if not met, ``converged`` is False

    The returned object reports ``nodes``, ``error_estimate`` and the identity
    ``residual``. Not thread safe per robot (one work space per robot object).
    """
    if nodes is not None or max_nodes != MAX_NODES or not tol > 0:
        _check_options(nodes, tol, max_nodes)
    return dynamics_of(robot).factorize(q, v, q_d, v_d, tol, nodes, max_nodes)


def factorize_batch(robot, q, v, q_d, v_d, *, tol: float = DEFAULT_TOL, nodes: int | None = None,
                    max_nodes: int = MAX_NODES) -> FactorizationBatch:
    """:func:`factorize` for B state pairs at once; inputs (B, n), results (B, ...).

    Each pair gets its own node count (or the fixed ``nodes``).
    """
    _check_options(nodes, tol, max_nodes)
    n = robot.n
    arrs = []
    for x, w in ((q, "q"), (v, "v"), (q_d, "q_d"), (v_d, "v_d")):
        a = np.ascontiguousarray(x, dtype=float)
        if a.ndim != 2 or a.shape[1] != n:
            raise InputError(f"factorize_batch: {w} must have shape (B, {n}), got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise InputError(f"factorize_batch: {w} has non-finite values")
        arrs.append(a)
    B = arrs[0].shape[0]
    if any(a.shape[0] != B for a in arrs):
        raise InputError(f"factorize_batch: q, v, q_d, v_d must have the same number of rows, got "
                         f"{[a.shape[0] for a in arrs]}")
    dyn = dynamics_of(robot)
    N1 = np.empty((B, n, n))
    N2 = np.empty((B, n, n))
    m = np.empty(B, dtype=int)
    est = np.empty(B)
    ok = np.empty(B, dtype=bool)
    res = np.empty(B)
    dN = np.empty((B, n))
    Q, V, Qd, Vd = arrs
    for b in range(B):
        f = dyn.factorize(Q[b], V[b], Qd[b], Vd[b], tol, nodes, max_nodes)
        N1[b], N2[b], m[b], est[b], ok[b], res[b], dN[b] = (f.N1, f.N2, f.nodes, f.error_estimate,
                                                             f.converged, f.residual, f.dN)
    return FactorizationBatch(N1, N2, m, est, ok, res, dN)
