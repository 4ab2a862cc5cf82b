"""Pipeline stage 2: the exact factorization of the nonlinear-effects difference.

With x = (q, v), x_d = (q_d, v_d), e = q_d − q, ė = v_d − v and the segment
x(s) = x + s (x_d − x), s ∈ [0, 1] (shared/DESIGN.md §4):

    N(x_d) − N(x) = N1 e + N2 ė,
    N1 = ∫₀¹ ∂N/∂q (x(s)) ds,   N2 = ∫₀¹ ∂N/∂v (x(s)) ds.

The integrals are computed by Gauss–Legendre quadrature on Pinocchio's
analytical RNEA derivatives. The error estimate compares the rules with m and
m' = m + max(4, m/2) nodes; while it misses the tolerance, m grows to m' and
the comparison repeats. The m'-node result is returned: the integrand is
analytic, so the rule converges spectrally and the error of the m'-node rule
is far below the estimate, which is that of the m-node rule.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import pinocchio as pin

from .errors import InputError

__all__ = ["Factorization", "FactorizationBatch", "factorize", "factorize_batch", "gauss_legendre",
           "initial_nodes"]

#: Default relative tolerance of the quadrature error estimate.
DEFAULT_TOL = 1e-11
#: Largest number of nodes tried before giving up (the result then says so).
MAX_NODES = 512


@lru_cache(maxsize=64)
def gauss_legendre(m: int) -> tuple[np.ndarray, np.ndarray]:
    """Gauss–Legendre nodes and weights on [0, 1], each (m,). Cached (read-only)."""
    x, w = np.polynomial.legendre.leggauss(m)
    s, ws = 0.5 * (x + 1.0), 0.5 * w
    s.setflags(write=False)
    ws.setflags(write=False)
    return s, ws


def initial_nodes(dq: np.ndarray) -> int:
    """First node count for a segment whose positions move by ``dq`` [rad].

    The integrand is a trigonometric polynomial in s with frequencies up to
    about 2 Σ|Δq_j| (inertia terms are quadratic in each joint rotation), so
    the count grows with the segment length. Prismatic joints add little.
    """
    omega = 2.0 * float(np.abs(dq).sum()) if len(dq) > 8 else 2.0 * sum(map(abs, dq.tolist()))
    # fitted on rr, ur5, panda, xarm7: m ≈ 0.2–0.3 ω + 5–7 reaches 1e-11
    return int(min(MAX_NODES // 2, max(4, math.ceil(0.25 * omega + 6))))


def _next_nodes(m: int) -> int:
    return m + max(4, m // 2)


@lru_cache(maxsize=128)
def _stacked_rules(ms: tuple) -> tuple[np.ndarray, np.ndarray]:
    """Nodes of several rules end to end (T,), and the block weight matrix (len(ms), T)."""
    parts = [gauss_legendre(m) for m in ms]
    s = np.concatenate([p[0] for p in parts])
    W = np.zeros((len(ms), s.shape[0]))
    o = 0
    for i, (_, w) in enumerate(parts):
        W[i, o:o + w.shape[0]] = w
        o += w.shape[0]
    s.setflags(write=False)
    W.setflags(write=False)
    return s, W


@dataclass(frozen=True)
class Factorization:
    """N(q_d, v_d) − N(q, v) = N1 (q_d − q) + N2 (v_d − v).

    Attributes
    ----------
    N1, N2 : (n, n)       the factors [N·m/rad, N·m·s/rad]
    nodes : int           Gauss–Legendre nodes of the returned rule (m')
    error_estimate : float  max |rule(m) − rule(m')| over the entries of N1, N2,
                          relative to (max |entry| + 1); an upper estimate of the
                          returned rule's error
    converged : bool      error_estimate <= tol
    residual : float      ‖N(x_d) − N(x) − N1 e − N2 ė‖₂ [N·m]
    dN : (n,)             N(x_d) − N(x)
    evaluations : int     derivative calls made
    """

    N1: np.ndarray
    N2: np.ndarray
    nodes: int
    error_estimate: float
    converged: bool
    residual: float
    dN: np.ndarray
    evaluations: int

    @property
    def relative_residual(self) -> float:
        """residual / (‖dN‖ + 1e-9): the identity's error relative to the difference."""
        return self.residual / (float(np.linalg.norm(self.dN)) + 1e-9)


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


def _flat_view(x: np.ndarray):
    """(flat memoryview of x's own memory, stored transposed?) or (None, False)."""
    for arr, t in ((x, False), (x.T, True)):
        if arr.flags.c_contiguous:
            flat = arr.reshape(-1)
            if np.shares_memory(flat, x):
                return memoryview(flat), t
    return None, False


class _Integrator:
    """Preallocated work space for one robot (not thread safe).

    ``data.dtau_dq`` / ``data.dtau_dv`` are views of Pinocchio's own buffers
    (they do not move between calls); each node copies them through flat
    memoryviews, the cheapest copy there is from Python.
    """

    def __init__(self, robot):
        self.robot = robot
        self.model = robot.model
        self.data = robot.model.createData()
        self.n = robot.n
        self.nn = robot.n * robot.n
        self.zero = np.zeros(self.n)
        (self.sq, tq), (self.sv, tv) = _flat_view(self.data.dtau_dq), _flat_view(self.data.dtau_dv)
        if self.sq is None or self.sv is None or tq != tv:  # pragma: no cover - layout not viewable
            raise RuntimeError("Pinocchio's derivative buffers are not contiguous")
        self.transposed = tq
        self.cap = 0
        self._grow(64)

    def _grow(self, m):
        if m > self.cap:
            self.cap = max(m, 2 * self.cap)
            self.buf = np.empty(self.cap * 2 * self.nn)
            self.mbuf = memoryview(self.buf)

    def rule(self, q, v, dq, dv, m):
        """Gauss–Legendre with m nodes: (2, n, n) stack of (N1, N2) without damping."""
        return self.rules(q, v, dq, dv, (m,))[0]

    def rules(self, q, v, dq, dv, ms):
        """Several Gauss–Legendre rules in one pass over their nodes: (len(ms), 2, n, n)."""
        s, W = _stacked_rules(ms)
        total = s.shape[0]
        if total > self.cap:
            self._grow(total)
        qs = list(q + s[:, None] * dq)  # row views, contiguous
        vs = list(v + s[:, None] * dv)
        model, data, zero, sq, sv, mb, nn = self.model, self.data, self.zero, self.sq, self.sv, self.mbuf, self.nn
        rnea_d = pin.computeRNEADerivatives
        o = 0
        for qk, vk in zip(qs, vs):
            rnea_d(model, data, qk, vk, zero)
            mb[o:o + nn] = sq
            o += nn
            mb[o:o + nn] = sv
            o += nn
        R = (W @ self.buf[:o].reshape(total, -1)).reshape(len(ms), 2, self.n, self.n)
        return R.transpose(0, 1, 3, 2) if self.transposed else R

    def factorize(self, q, v, q_d, v_d, tol, nodes, max_nodes, with_residual=True):
        dq = q_d - q
        dv = v_d - v
        if nodes is not None:
            R = self.rule(q, v, dq, dv, nodes)
            m, est, ok, evals = nodes, math.nan, True, nodes
        else:
            m = min(initial_nodes(dq), max(2, (2 * max_nodes) // 3))
            m2 = min(_next_nodes(m), max_nodes)
            A, R = self.rules(q, v, dq, dv, (m, m2))  # first pair in one pass
            evals = m + m2
            while True:
                absR = np.abs(R)
                est = float(np.abs(R - A).max() / (absR.max() + 1.0))
                m = m2
                ok = est <= tol
                if ok or m >= max_nodes:
                    break
                A = R
                m2 = min(_next_nodes(m), max_nodes)
                R = self.rule(q, v, dq, dv, m2)
                evals += m2
        N1, N2 = R[0], R[1]
        robot = self.robot
        if robot._has_damping:
            N2 = N2 + robot._D
        if with_residual:
            model, data, zero = self.model, self.data, self.zero
            dN = pin.rnea(model, data, q_d, v_d, zero) - pin.rnea(model, data, q, v, zero)
            if robot._has_damping:
                dN += robot.damping * dv
            r = dN - N1 @ dq - N2 @ dv
            res = math.sqrt(float(r @ r))
        else:
            dN, res = np.full(self.n, np.nan), math.nan
        return N1, N2, m, est, ok, res, dN, evals


_CACHE: dict = {}


def _integrator(robot) -> _Integrator:
    key = id(robot)
    it = _CACHE.get(key)
    if it is None or it.robot is not robot:
        if len(_CACHE) > 32:
            _CACHE.clear()
        it = _CACHE[key] = _Integrator(robot)
    return it


def _states(n, q, v, q_d, v_d):
    out = []
    for x, what in ((q, "q"), (v, "v"), (q_d, "q_d"), (v_d, "v_d")):
        a = x if type(x) is np.ndarray and x.dtype == np.float64 and x.flags.c_contiguous \
            else np.ascontiguousarray(x, dtype=float)
        if a.shape != (n,):
            raise InputError(f"factorize: {what} must have shape ({n},), got {a.shape}")
        out.append(a)
    if not math.isfinite(float(out[0].sum() + out[1].sum() + out[2].sum() + out[3].sum())):
        bad = [w for a, w in zip(out, ("q", "v", "q_d", "v_d")) if not np.all(np.isfinite(a))]
        raise InputError(f"factorize: non-finite values in {', '.join(bad)}")
    return out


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
    _check_options(nodes, tol, max_nodes)
    args = _states(robot.n, q, v, q_d, v_d)
    N1, N2, m, est, ok, res, dN, evals = _integrator(robot).factorize(*args, tol, nodes, max_nodes)
    return Factorization(N1, N2, m, est, ok, res, dN, evals)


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
    it = _integrator(robot)
    N1 = np.empty((B, n, n))
    N2 = np.empty((B, n, n))
    m = np.empty(B, dtype=int)
    est = np.empty(B)
    ok = np.empty(B, dtype=bool)
    res = np.empty(B)
    dN = np.empty((B, n))
    Q, V, Qd, Vd = arrs
    for b in range(B):
        N1[b], N2[b], m[b], est[b], ok[b], res[b], dN[b], _ = it.factorize(
            Q[b], V[b], Qd[b], Vd[b], tol, nodes, max_nodes)
    return FactorizationBatch(N1, N2, m, est, ok, res, dN)
