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
from operator import sub
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import pinocchio as pin

from .errors import InputError

try:  # the hot path's sums, estimate and residual in C (built by pip install when a compiler is there)
    from . import _kernels
except ImportError:  # pragma: no cover - built without a C compiler: the numpy path
    _kernels = None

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
    return _nodes_for(float(np.abs(dq).sum()) if len(dq) > 8 else sum(map(abs, dq.tolist())))


def _nodes_for(travel: float) -> int:
    """:func:`initial_nodes` from the travel Σ|Δq_j| ≥ 0 [rad]: between 6 and MAX_NODES // 2."""
    # fitted on rr, ur5, panda, xarm7: m ≈ 0.2–0.3 ω + 5–7 reaches 1e-11, ω = 2 Σ|Δq_j|
    try:
        return min(MAX_NODES // 2, 6 + math.ceil(0.5 * travel))
    except (OverflowError, ValueError):  # finite inputs whose travel overflows (|q| near 1e308)
        raise InputError(f"factorize: the travel Σ|q_d − q| = {travel} overflows; pass positions of "
                         "physical size (rad, m)") from None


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

    __slots__ = ("N1", "N2", "nodes", "error_estimate", "converged", "residual", "dN", "evaluations")

    def __init__(self, N1, N2, nodes, error_estimate, converged, residual, dN, evaluations):
        # a plain slotted class: a frozen dataclass's __init__ costs 3x more in the hot loop
        self.N1 = N1
        self.N2 = N2
        self.nodes = nodes
        self.error_estimate = error_estimate
        self.converged = converged
        self.residual = residual
        self.dN = dN
        self.evaluations = evaluations

    def __repr__(self) -> str:
        return (f"Factorization(n={self.N1.shape[0]}, nodes={self.nodes}, error_estimate={self.error_estimate:.2e}, "
                f"converged={self.converged}, residual={self.residual:.2e})")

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

    The four input vectors are copied into one buffer ``x`` = (q, v, q_d, v_d),
    so dx = x_d − x and the node states (1 − s) x + s x_d come from one matmul
    into a (cap + 1, 2n) buffer whose row halves are prebuilt views handed to
    Pinocchio. Node k of a pass runs in its own ``pin.Data`` (cap of them, about
    40 kB each for a 2-joint arm and 110 kB for Panda), so the loop makes nothing
    but Pinocchio calls; the derivative matrices of all nodes are then gathered
    in one ``bytes.join`` of flat memoryviews of Pinocchio's own buffers (they do
    not move between calls). Measured on rr this beats copying out of one Data
    after each call (benchmarks/factorization.py). With :mod:`ctpdc._kernels` (C,
    built at install) the gather, both quadrature sums, the error estimate and the
    residual are two calls on those views; without it, numpy does them.
    """

    def __init__(self, robot):
        self.robot = robot
        self.model = robot.model
        self.data = robot.model.createData()
        n = self.n = robot.n
        self.nn = n * n
        self.nn2 = 2 * n * n
        self.damped = robot._has_damping
        self.shape = (n,)
        self.zero = np.zeros(n)
        self.x = np.empty(4 * n)
        self.x2 = self.x.reshape(2, 2 * n)
        # b @ G = N1 dq + N2 dv for a record b = (vec N1, vec N2), rows first:
        # G[k n² + i n + j, i] = dx[k n + j], written through one strided view
        self.G = np.zeros((2 * self.nn, n))
        self.Gv = np.lib.stride_tricks.as_strided(
            self.G, shape=(2, n, n), strides=(8 * self.nn * n, 8 * (self.nn + 1), 8 * n))
        self.q, self.v, self.q_d, self.v_d = (self.x[i * n:(i + 1) * n] for i in range(4))
        self.cap = 0
        self.datas: list = []
        self.views: list = []
        self._plans: dict = {}
        self._grow(32)

    def _grow(self, m):
        if m > self.cap:
            n = self.n
            self.cap = max(m, 2 * self.cap)
            while len(self.datas) < self.cap:
                d = self.model.createData()
                (sq, tq), (sv, tv) = _flat_view(d.dtau_dq), _flat_view(d.dtau_dv)
                if sq is None or sv is None or tq != tv:  # pragma: no cover - layout not viewable
                    raise RuntimeError("Pinocchio's derivative buffers are not contiguous")
                self.transposed = tq
                self.datas.append(d)
                self.views += (sq, sv)
            # row 0: dx = x_d − x; row 1 + k: node k's state (q_k, v_k)
            self.X = np.empty((self.cap + 1, 2 * n))
            self.dx = self.X[0]
            self.dq, self.dv, self.dxb = self.dx[:n], self.dx[n:], self.dx.reshape(2, 1, n)
            self.qs = [self.X[k + 1, :n] for k in range(self.cap)]
            self.vs = [self.X[k + 1, n:] for k in range(self.cap)]
            self._plans.clear()
            self._pairs = [None] * (MAX_NODES // 2 + 1)  # initial_nodes ≤ MAX_NODES // 2

    def _pair(self, m):
        """:meth:`_plan` of the first pair (m, m + max(4, m/2)) under the default
        ``max_nodes``, kept in a list indexed by m."""
        p = self._pairs[m] = self._plan((m, _next_nodes(m)))
        return p

    def _plan(self, ms):
        """Nodes and weights of the rules ``ms`` evaluated in one pass, with views of
        the work buffers. Two rules (m, m2) get the weight rows of m2 and m2 − m."""
        p = self._plans.get(ms)
        if p is None:
            s, W = _stacked_rules(ms)
            T = s.shape[0]
            self._grow(T)
            if len(ms) == 2:
                W = np.vstack([W[1], W[1] - W[0]])
            S = np.vstack([[-1.0, 1.0], np.column_stack((1.0 - s, s))])  # dx, then the nodes
            p = self._plans[ms] = (S, W, T, self.X[:T + 1], self.datas[:T], self.qs[:T], self.vs[:T],
                                   self.views[:2 * T])
        return p

    def _run(self, plan):
        """Weighted sums of the node records vec(∂N/∂q), vec(∂N/∂v) along the
        segment from x[:2n] to x[2n:]: (rows of W, 2n²)."""
        S, W, T, X, datas, qs, vs, views = plan
        np.matmul(S, self.x2, out=X)
        model, zero = self.model, self.zero
        rnea_d = pin.computeRNEADerivatives
        for data, qk, vk in zip(datas, qs, vs):
            rnea_d(model, data, qk, vk, zero)
        if _kernels is not None and not self.transposed:
            R = np.empty((len(W), self.nn2))
            _kernels.rule_sums(views, W, R, self.nn)
            return R
        return W @ np.ndarray((T, self.nn2), buffer=b"".join(views))

    def _split(self, b):
        """One rule's record (2n²,) → N1, N2 (n, n) views."""
        n = self.n
        if self.transposed:  # column-major storage (not seen with eigenpy 3)
            N1T, N2T = b.reshape(2, n, n)
            return N1T.T, N2T.T
        return b.reshape(2, n, n)

    def rule(self, q, v, dq, dv, m):
        """Gauss–Legendre with m nodes: (2, n, n) stack of (N1, N2) without damping."""
        n = self.n
        x = self.x
        x[:n], x[n:2 * n] = q, v
        np.add(q, dq, out=x[2 * n:3 * n])
        np.add(v, dv, out=x[3 * n:])
        N1, N2 = self._split(self._run(self._plan((m,)))[0])
        return np.stack((N1, N2))

    def load(self, q, v, q_d, v_d):
        """Copy the inputs into ``x`` after checking their shapes (not finiteness)."""
        try:
            fast = q.shape == v.shape == q_d.shape == v_d.shape == self.shape
        except AttributeError:
            fast = False
        if not fast:
            q, v, q_d, v_d = _states(self.n, q, v, q_d, v_d)
        try:
            np.concatenate((q, v, q_d, v_d), out=self.x)
        except (TypeError, ValueError) as exc:
            raise InputError(f"factorize: q, v, q_d, v_d must be real vectors of shape ({self.n},): {exc}") from None

    def _name_non_finite(self):
        bad = [w for a, w in zip((self.q, self.v, self.q_d, self.v_d), ("q", "v", "q_d", "v_d"))
               if not np.all(np.isfinite(a))]
        if bad:
            raise InputError(f"factorize: non-finite values in {', '.join(bad)}")

    def factorize(self, q, v, q_d, v_d, tol, nodes, max_nodes, with_residual=True) -> Factorization:
        """One straight-line pass in the common case (the first pair of rules meets
        ``tol``): this is the hot path."""
        self.load(q, v, q_d, v_d)
        kernels = _kernels if not self.transposed else None
        xl = self.x.tolist()
        if not math.isfinite(sum(xl)):  # inf − inf and nan are caught; an overflow is checked again
            self._name_non_finite()
        n = self.n
        if nodes is not None:
            b = self._run(self._plan((nodes,)))[0]
            m, est, evals = nodes, math.nan, nodes
        else:
            m = _nodes_for(sum(map(abs, map(sub, xl[2 * n:3 * n], xl[:n]))))
            if max_nodes == MAX_NODES:
                plan = self._pairs[m] or self._pair(m)
                m2 = plan[2] - m
            else:
                m = min(m, max(2, (2 * max_nodes) // 3))
                m2 = min(_next_nodes(m), max_nodes)
                plan = self._plan((m, m2))
            # _run(plan), inlined: this loop is the hot path that benchmarks/factorization.py times
            S, W, T, X, datas, qs, vs, views = plan
            np.matmul(S, self.x2, out=X)
            model, zero, rnea_d = self.model, self.zero, pin.computeRNEADerivatives
            for data, qk, vk in zip(datas, qs, vs):
                rnea_d(model, data, qk, vk, zero)
            # rows of R: rule m2, rule m2 − rule m
            if kernels is not None:
                R = np.empty((2, self.nn2))
                d, a = kernels.rule_sums(views, W, R, self.nn)  # max |row|
                est = a / (d + 1.0)
            else:
                R = W @ np.frombuffer(b"".join(views)).reshape(T, self.nn2)
                if self.nn2 <= 32:  # Python's max beats two numpy reductions on short rows
                    rb, rdiff = R.tolist()
                    est = max(map(abs, rdiff)) / (max(map(abs, rb)) + 1.0)
                else:
                    d, a = np.abs(R).max(1).tolist()
                    est = a / (d + 1.0)
            b, m, evals = R[0], m2, m + m2
            while est > tol and m < max_nodes:
                m2 = min(_next_nodes(m), max_nodes)
                c = self._run(self._plan((m2,)))[0]
                evals += m2
                est = float(np.abs(c - b).max() / (np.abs(c).max() + 1.0))
                b, m = c, m2
        ok = nodes is not None or est <= tol
        dq, dv = self.dq, self.dv  # row 0 of the states matmul
        if self.transposed:
            N1, N2 = self._split(b)
        else:  # _split, inlined
            NN = b.reshape(2, n, n)
            N1, N2 = NN[0], NN[1]
        damped = self.damped
        if damped:
            N2 = N2 + self.robot._D
        if with_residual:
            model, data, zero, rnea = self.model, self.data, self.zero, pin.rnea
            tau_d, tau = rnea(model, data, self.q_d, self.v_d, zero), rnea(model, data, self.q, self.v, zero)
            # the damping D dv, in both dN and N2 dv, cancels in the residual
            if kernels is not None:
                dN = np.empty(n)
                res = kernels.residual(b, self.dx, tau_d, tau, dN)
            else:
                dN = tau_d - tau
                if self.transposed:
                    res = math.hypot(*(dN - N1 @ dq - (N2 - self.robot._D) @ dv).tolist())
                else:
                    self.Gv[...] = self.dxb
                    res = math.hypot(*(dN - b @ self.G).tolist())
            if damped:
                dN += self.robot.damping * dv
        else:
            dN, res = np.full(self.n, np.nan), math.nan
        return Factorization(N1, N2, m, est, ok, res, dN, evals)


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
    if nodes is not None or max_nodes != MAX_NODES or not tol > 0:
        _check_options(nodes, tol, max_nodes)
    return _integrator(robot).factorize(q, v, q_d, v_d, tol, nodes, max_nodes)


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
        f = it.factorize(Q[b], V[b], Qd[b], Vd[b], tol, nodes, max_nodes)
        N1[b], N2[b], m[b], est[b], ok[b], res[b], dN[b] = (f.N1, f.N2, f.nodes, f.error_estimate,
                                                             f.converged, f.residual, f.dN)
    return FactorizationBatch(N1, N2, m, est, ok, res, dN)
