"""Stage 2's core: Pinocchio's Data objects and the path integral of the RNEA derivatives.

This module owns every loop of Pinocchio calls that the pipeline makes in bulk, and the
one place where their results are read out of Pinocchio's buffers. With x = (q, v),
x_d = (q_d, v_d), e = q_d − q, ė = v_d − v and the segment x(s) = x + s (x_d − x)
(shared/DESIGN.md §4):

    N(x_d) − N(x) = N1 e + N2 ė,   N1 = ∫₀¹ ∂N/∂q (x(s)) ds,   N2 = ∫₀¹ ∂N/∂v (x(s)) ds,

by Gauss–Legendre quadrature on Pinocchio's analytical RNEA derivatives; N2 includes the
URDF's viscous damping D (∂(D v)/∂v = D). It holds:

- the rules: :func:`gauss_legendre` (nodes and weights on [0, 1]), the adaptive rule's
  node counts (:func:`initial_nodes`, :func:`next_nodes`) and the one chooser of a fixed
  count for a domain, :func:`choose_nodes` (compares m and 2m nodes on pilot states), with
  its controller form :func:`choose_step_nodes` (→ :class:`StepNodes`: node counts by the size
  of the segment, by the same comparison on pilot segments of a given size,
  :func:`segment_scale`; the controller's step corrects its rule to an exact factorization,
  :mod:`ctpdc.control.pdc`);
- :class:`Dynamics`, one per robot object (:func:`dynamics_of`), which owns the Data
  objects and work buffers: the adaptive single-state factorization behind
  :func:`ctpdc.factorize` (:meth:`Dynamics.factorize`), the fixed-rule batch
  (Q, V, Qd, Vd) (B, n) → N1, N2 [, M] (:meth:`Dynamics.factors`, used by verify and
  :func:`choose_nodes`), the raw batches of the bounds search (:meth:`Dynamics.derivatives`,
  :meth:`Dynamics.mass`), the inertial-parameter regressors of the payload bounds
  (:meth:`Dynamics.regressors`) and the single-state fixed rule of a controller step
  (:class:`FixedRule`).

How results are read: Pinocchio (through eigenpy) returns numpy arrays that alias the
Data's own matrices, which do not move between calls. Each Data's dtau_dq, dtau_dv and M
are read through flat memoryviews of that memory (:func:`_flat_view`), built once and
checked at construction to alias it (``np.shares_memory``) and to be contiguous. A round
of calls on K Data objects is then gathered with one ``bytes.join``; from
:data:`_ONE_DATA_N` joints on, one Data with a memoryview copy after each call is used
(fewer cache misses). If the views cannot be built (another binding layout), the batches
fall back to copying ``np.array(data.dtau_dq)`` after each call (:attr:`Dynamics.viewed`
is False) and :class:`FixedRule` raises. A controller step's :meth:`FixedRule.sums` reads the
views in C (:mod:`ctpdc._kernels`: the weighted sums straight from the Data objects).
Not thread safe: one :class:`Dynamics` per robot object per thread
(:func:`ctpdc.parallel.worker_robot` gives each thread its own robot).
"""

from __future__ import annotations

import math
from functools import lru_cache
from itertools import chain
from operator import sub
from typing import NamedTuple

import numpy as np
import pinocchio as pin

from .errors import InputError

try:  # the adaptive rule's sums, estimate and residual in C (built by pip install when a compiler is there)
    from . import _kernels
except ImportError:  # pragma: no cover - built without a C compiler: the numpy path
    _kernels = None

__all__ = ["Dynamics", "Factorization", "Factors", "FixedRule", "RuleLayout", "NodeChoice", "choose_nodes",
           "dynamics_of", "pilot_states", "StepNodes", "choose_step_nodes", "segment_scale", "inverse_scale", "STEP_COUNTS", "STEP_MARGIN",
           "gauss_legendre", "initial_nodes", "next_nodes", "DEFAULT_TOL", "MAX_NODES", "NODE_TOL",
           "NODE_LADDER"]

#: Default relative tolerance of the adaptive rule's error estimate.
DEFAULT_TOL = 1e-11
#: Largest number of nodes the adaptive rule tries (the result then says it did not converge).
MAX_NODES = 512
#: Default tolerance of :func:`choose_nodes` (m against 2m nodes, relative to max |entry| + 1).
NODE_TOL = 1e-10
#: Node counts tried by :func:`choose_nodes`, in order.
NODE_LADDER = (4, 6, 8, 10, 12, 14, 16, 20, 24, 28, 32, 40, 48, 56, 64, 80, 96, 112, 128, 160, 192, 256)
#: Largest rows (state × node) of node states and derivative records held at once by the batches.
BLOCK_ROWS = 40000
#: Data objects the batches cycle through below :data:`_ONE_DATA_N` joints (one call per Data per round).
_POOL = 16
#: From this many joints on, one Data with a copy after each call beats the pool (measured on
#: verify's loop: rr 0.87 of the bare calls with the pool vs 0.80, ur5 0.84 both, panda 0.86 vs 0.83).
_ONE_DATA_N = 6


# ---------------------------------------------------------------- the rules
@lru_cache(maxsize=64)
def gauss_legendre(m: int) -> tuple[np.ndarray, np.ndarray]:
    """Gauss–Legendre nodes s and weights w on [0, 1], each (m,). Cached (read-only)."""
    x, w = np.polynomial.legendre.leggauss(m)
    s, ws = 0.5 * (x + 1.0), 0.5 * w
    s.setflags(write=False)
    ws.setflags(write=False)
    return s, ws


def initial_nodes(dq: np.ndarray) -> int:
    """The adaptive rule's first node count for a segment whose positions move by ``dq`` [rad|m].

    The integrand is a trigonometric polynomial in s with frequencies up to
    about 2 Σ|Δq_j| (inertia terms are quadratic in each joint rotation), so
    the count grows with the segment length. Prismatic joints add little.
    """
    return _nodes_for(float(np.abs(dq).sum()) if len(dq) > 8 else sum(map(abs, dq.tolist())))


def next_nodes(m: int) -> int:
    """The adaptive rule's next node count after m: m + max(4, m // 2)."""
    return m + max(4, m // 2)


def _nodes_for(travel: float) -> int:
    """:func:`initial_nodes` from the travel Σ|Δq_j| ≥ 0 [rad]: between 6 and MAX_NODES // 2."""
    # fitted on rr, ur5, panda, xarm7: m ≈ 0.2–0.3 ω + 5–7 reaches 1e-11, ω = 2 Σ|Δq_j|
    try:
        return min(MAX_NODES // 2, 6 + math.ceil(0.5 * travel))
    except (OverflowError, ValueError):  # finite inputs whose travel overflows (|q| near 1e308)
        raise InputError(f"factorize: the travel Σ|q_d − q| = {travel} overflows; pass positions of "
                         "physical size (rad, m)") from None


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


# ---------------------------------------------------------------- results
class Factorization:
    """N(q_d, v_d) − N(q, v) = N1 (q_d − q) + N2 (v_d − v) at one state pair.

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


class Factors(NamedTuple):
    """A fixed-rule batch (:meth:`Dynamics.factors`).

    N : (B, 2, n, n)   N1 = N[:, 0] [N·m/rad], N2 = N[:, 1] [N·m·s/rad] (damping included)
    M : (B, n, n) the mass matrices M(q) (symmetric) [kg·m²|kg], or None when not asked
    """

    N: np.ndarray
    M: np.ndarray | None

    @property
    def N1(self) -> np.ndarray:
        return self.N[:, 0]

    @property
    def N2(self) -> np.ndarray:
        return self.N[:, 1]

    @property
    def rows(self) -> np.ndarray:
        """(vec N1, vec N2) per state, (B, 2n²), rows first (a view of N)."""
        return self.N.reshape(len(self.N), -1)


class NodeChoice(NamedTuple):
    """The fixed node count of :func:`choose_nodes` and its pilot error estimate."""

    nodes: int
    error: float


# ---------------------------------------------------------------- reading Data buffers
def _flat_view(x: np.ndarray):
    """(flat memoryview of x's own memory, stored transposed?) or (None, False)."""
    for arr, t in ((x, False), (x.T, True)):
        if arr.flags.c_contiguous:
            flat = arr.reshape(-1)
            if np.shares_memory(flat, x):
                return memoryview(flat), t
    return None, False


class _Slot:
    """One Data object and flat views of its dtau_dq, dtau_dv and M (None if not viewable)."""

    __slots__ = ("data", "dq", "dv", "M", "transposed", "M_transposed")

    def __init__(self, model):
        self.data = d = model.createData()
        (self.dq, tq), (self.dv, tv), (self.M, tm) = (_flat_view(x) for x in (d.dtau_dq, d.dtau_dv, d.M))
        if self.dq is None or self.dv is None or self.M is None or tq != tv:  # pragma: no cover
            self.dq = self.dv = self.M = None
        self.transposed, self.M_transposed = tq, tm


def _aliases(slot: _Slot, model, n: int) -> bool:
    """Whether the slot's views show what the next calls write (checked once per Data layout):
    two calls at different states, each compared with Pinocchio's returned matrices."""
    rng = np.random.default_rng(0)
    for _ in range(2):
        q, v = rng.uniform(-1.0, 1.0, n), rng.uniform(-1.0, 1.0, n)
        dq, dv, _ = pin.computeRNEADerivatives(model, slot.data, q, v, np.zeros(n))
        M = pin.crba(model, slot.data, q)
        for view, got, t in ((slot.dq, dq, slot.transposed), (slot.dv, dv, slot.transposed),
                             (slot.M, M, slot.M_transposed)):
            want = np.asarray(got).T if t else np.asarray(got)
            if not np.array_equal(np.frombuffer(view), want.reshape(-1)):
                return False  # pragma: no cover - views do not alias: the batches copy instead
    return True


# ---------------------------------------------------------------- the evaluator
class Dynamics:
    """The Pinocchio work space of one robot: Data objects, node-state buffers, results.

    Methods (shapes: B states, n joints; units rad|m, rad/s|m/s):

    - :meth:`factorize`: the adaptive factorization of one pair (the hot path of
      :func:`ctpdc.factorize`);
    - :meth:`factors`: the fixed m-node rule for a batch, N1, N2 (B, n, n) and M (B, n, n);
    - :meth:`derivatives`: ∂N/∂q, ∂N/∂v (no damping) at states (B, n), (B, 2n²);
    - :meth:`mass`: M(q) (symmetric) at (B, n), (B, n, n);
    - :meth:`regressors`: the joint-torque regressor Y(q, v, a) at (B, n), (B, n, 10 n);
    - :meth:`fixed_rule`: a :class:`FixedRule` for one state at a time.

    Not thread safe (one per robot object, :func:`dynamics_of`). Arrays returned are fresh
    or the caller's ``out``, never the work space.
    """

    def __init__(self, robot):
        self.robot = robot
        self.model = model = robot.model
        n = self.n = robot.n
        self.damping = np.array(robot.damping, float) if np.any(np.asarray(robot.damping) != 0) else None
        self.D = np.diag(self.damping) if self.damping is not None else None
        self.data = model.createData()  # single calls (rnea at the ends, copies)
        self.zero = np.zeros(n)
        self.nn = n * n
        self.nn2 = 2 * n * n
        # the batches' Data objects: a pool of _POOL below _ONE_DATA_N joints, else one
        first = _Slot(model)
        self.viewed = first.dq is not None and _aliases(first, model, n)
        self.transposed, self.M_transposed = first.transposed, first.M_transposed
        self._slots = [first] + ([_Slot(model) for _ in range(_POOL - 1)]
                                 if self.viewed and n < _ONE_DATA_N else [])
        self._rounds: dict = {}  # width → (buffer (R, width), rounds of (Data, row[:n], row[n:]))
        iu = np.triu_indices(n, 1)
        self._triangles = (iu[0] * n + iu[1], iu[1] * n + iu[0])  # flat (i, j) above and (j, i) below
        self._adaptive = _Adaptive(self)
        self.factorize = self._adaptive.factorize  # the hot path: one Python call less than the method

    # -- the adaptive rule ---------------------------------------------------
    def factorize(self, q, v, q_d, v_d, tol: float = DEFAULT_TOL, nodes: int | None = None,
                  max_nodes: int = MAX_NODES) -> Factorization:
        """Factorize N(x_d) − N(x) at one pair (n,) each: the rules m, m' = :func:`next_nodes` (m)
        from m = :func:`initial_nodes` (q_d − q), growing while their difference exceeds ``tol``
        (relative to max |entry| + 1), up to ``max_nodes``; or the fixed ``nodes``. Options are
        not checked here (:func:`ctpdc.factorize` does). Inputs: shapes and finiteness checked."""
        return self._adaptive.factorize(q, v, q_d, v_d, tol, nodes, max_nodes)

    # -- the batches -----------------------------------------------------------
    def _buffer(self, rows: int, width: int):
        """A kept (≥ rows, width) buffer and its rows as Pinocchio's arguments, in rounds of the
        pool's size: rounds[r] = [(slot, row[:n], row[n:]), …] (row[n:] empty for width n).
        Building the views per call costs more than the calls on small arms, so they are kept."""
        got = self._rounds.get(width)
        if got is None or len(got[0]) < rows:
            n, K = self.n, len(self._slots)
            cap = -(-max(rows, 1, 0 if got is None else 2 * len(got[0])) // K) * K
            buf = np.zeros((cap, width))
            calls = [(self._slots[i % K], buf[i, :n], buf[i, n:]) for i in range(cap)]
            got = self._rounds[width] = (buf, [calls[i:i + K] for i in range(0, cap, K)])
        return got

    def _records(self, rounds, rows: int) -> np.ndarray:
        """computeRNEADerivatives at the first ``rows`` argument rows of ``rounds``: their records
        (dtau_dq, dtau_dv) in Pinocchio's storage order, (rows, 2n²)."""
        model, zero, nn = self.model, self.zero, self.nn
        rnea_d, join = pin.computeRNEADerivatives, b"".join
        K = len(self._slots)
        full, rest = divmod(rows, K)
        if not self.viewed:  # pragma: no cover - buffers not viewable: copies
            out = np.empty((rows, 2, self.n, self.n))
            for i, (slot, qk, vk) in enumerate(chain.from_iterable(rounds)):
                if i == rows:
                    break
                rnea_d(model, slot.data, qk, vk, zero)
                out[i, 0], out[i, 1] = slot.data.dtau_dq, slot.data.dtau_dv
            return out.reshape(rows, 2 * nn)
        if K == 1:  # one Data: each record copied out after its call
            sq, sv = self._slots[0].dq, self._slots[0].dv
            data = self._slots[0].data
            buf = np.empty(rows * 2 * nn)
            mb = memoryview(buf)
            o = 0
            for _, qk, vk in chain(chain.from_iterable(rounds[:full]), rounds[full][:rest] if rest else ()):
                rnea_d(model, data, qk, vk, zero)
                mb[o:o + nn] = sq
                o += nn
                mb[o:o + nn] = sv
                o += nn
            return buf.reshape(rows, 2 * nn)
        views = [v for s in self._slots for v in (s.dq, s.dv)]
        parts = []
        for rnd in rounds[:full]:
            for slot, qk, vk in rnd:
                rnea_d(model, slot.data, qk, vk, zero)
            parts.append(join(views))
        if rest:
            for slot, qk, vk in rounds[full][:rest]:
                rnea_d(model, slot.data, qk, vk, zero)
            parts.append(join(views[:2 * rest]))
        return np.frombuffer(join(parts)).reshape(rows, 2 * nn)

    def _masses(self, rounds, rows: int) -> np.ndarray:
        """crba at the first ``rows`` rows of ``rounds`` (width n): M as Pinocchio stores it
        (upper triangle valid), (rows, n²)."""
        model, crba, join = self.model, pin.crba, b"".join
        K = len(self._slots)
        if not self.viewed:  # pragma: no cover - buffers not viewable: copies
            out = np.empty((rows, self.n, self.n))
            for i, (slot, qk, _) in enumerate(chain.from_iterable(rounds)):
                if i == rows:
                    break
                out[i] = crba(model, slot.data, qk)
            return out.reshape(rows, self.nn)
        full, rest = divmod(rows, K)
        views = [s.M for s in self._slots]
        parts = []
        for rnd in rounds[:full]:
            for slot, qk, _ in rnd:
                crba(model, slot.data, qk)
            parts.append(join(views))
        if rest:
            for slot, qk, _ in rounds[full][:rest]:
                crba(model, slot.data, qk)
            parts.append(join(views[:rest]))
        return np.frombuffer(join(parts)).reshape(rows, self.nn)

    def _mirror(self, M: np.ndarray) -> None:
        """Fill the lower triangle of flat mass matrices M (B, n²) from crba's upper one, in place."""
        up, lo = self._triangles  # column-major storage: crba's upper triangle reads as the lower one
        if self.M_transposed:
            M[:, up] = M[:, lo]
        else:
            M[:, lo] = M[:, up]

    def _sums(self, Q, V, Qd, Vd, m: int, out: np.ndarray, M: np.ndarray | None = None) -> None:
        """The m-node rule's sums without damping into ``out`` (B, 2n²) (rows (vec N1, vec N2),
        rows first) and, with ``M`` (B, n²), crba at Q (Pinocchio's storage, upper part valid).

        Node k of state b is (1 − s_k) x_b + s_k x_d,b, and the sums accumulate
        w_0 r_0 + w_1 r_1 + … in node order, elementwise: the arithmetic verify's C loop
        did before this core, so verify's figures are the same to the last bit."""
        B, n = Q.shape
        s, w = gauss_legendre(m)
        s0 = 1.0 - s
        per = max(1, min(B, BLOCK_ROWS // m))
        SB, rounds = self._buffer(per * m, 2 * n)
        if M is not None:
            QB, qrounds = self._buffer(per, n)
        tq, nn = self.transposed, self.nn
        for b0 in range(0, B, per):
            b1 = min(B, b0 + per)
            nb = b1 - b0
            rows = nb * m
            states = SB[:rows].reshape(nb, m, 2 * n)
            x, xd = np.concatenate((Q[b0:b1], V[b0:b1]), 1), np.concatenate((Qd[b0:b1], Vd[b0:b1]), 1)
            np.multiply(s0[None, :, None], x[:, None, :], out=states)
            states += s[None, :, None] * xd[:, None, :]
            rec = self._records(rounds, rows).reshape(nb, m, 2 * nn)
            acc = out[b0:b1]
            np.multiply(w[0], rec[:, 0], out=acc)
            for k in range(1, m):
                acc += w[k] * rec[:, k]
            if tq:  # pragma: no cover - column-major storage (not seen with eigenpy 3)
                blk = acc.reshape(nb, 2, n, n)
                blk[...] = np.swapaxes(blk, 2, 3).copy()
            if M is not None:
                QB[:nb] = Q[b0:b1]
                M[b0:b1] = self._masses(qrounds, nb)

    def factors(self, Q, V, Qd, Vd, nodes: int, *, mass: bool = False, out: Factors | None = None) -> Factors:
        """N1, N2 by the fixed ``nodes``-point Gauss–Legendre rule at B state pairs (B, n) each, and
        with ``mass`` M(q) (symmetric) at Q. Per state: ``nodes`` calls of computeRNEADerivatives
        (and one crba). ``out``: Factors of arrays (B, 2, n, n) and (B, n, n) to write into
        (C-contiguous). Inputs are used as given (C-contiguous float64, finite: not checked)."""
        B, n = Q.shape
        N = np.empty((B, 2, n, n)) if out is None else out.N
        Mf = None
        if mass:
            Mf = (np.empty((B, n, n)) if out is None or out.M is None else out.M).reshape(B, self.nn)
        self._sums(Q, V, Qd, Vd, int(nodes), N.reshape(B, self.nn2), Mf)
        if mass:
            self._mirror(Mf)
        if self.damping is not None:  # on N2's diagonal
            N.reshape(B, self.nn2)[:, self.nn::n + 1] += self.damping
        return Factors(N, None if Mf is None else Mf.reshape(B, n, n))

    def derivatives(self, Q, V, out: np.ndarray | None = None) -> np.ndarray:
        """(vec ∂N/∂q, vec ∂N/∂v) at states (B, n) each, rows first, without damping: (B, 2n²)
        [N·m/rad, N·m·s/rad]. ``out``: a (B, 2n²) array to write into."""
        B, n = Q.shape
        out = np.empty((B, self.nn2)) if out is None else out
        per = max(1, min(B, BLOCK_ROWS))
        SB, rounds = self._buffer(per, 2 * n)
        for b0 in range(0, B, per):
            b1 = min(B, b0 + per)
            SB[:b1 - b0, :n], SB[:b1 - b0, n:] = Q[b0:b1], V[b0:b1]
            rec = self._records(rounds, b1 - b0)
            if self.transposed:  # pragma: no cover - column-major storage
                rec = np.swapaxes(rec.reshape(-1, 2, n, n), 2, 3).reshape(-1, self.nn2)
            out[b0:b1] = rec
        return out

    def mass(self, Q, out: np.ndarray | None = None) -> np.ndarray:
        """M(q) (symmetric, from crba's upper triangle) at the rows of Q (B, n): (B, n, n)
        [kg·m²|kg]. ``out``: a (B, n, n) array to write into."""
        B, n = Q.shape
        out = np.empty((B, n, n)) if out is None else out
        flat = out.reshape(B, self.nn)
        per = max(1, min(B, BLOCK_ROWS))
        QB, rounds = self._buffer(per, n)
        for b0 in range(0, B, per):
            b1 = min(B, b0 + per)
            QB[:b1 - b0] = Q[b0:b1]
            flat[b0:b1] = self._masses(rounds, b1 - b0)
        self._mirror(flat)
        return out

    def regressors(self, Q, V, A, out: np.ndarray | None = None) -> np.ndarray:
        """Pinocchio's joint-torque regressor Y(q, v, a) at the rows of Q, V, A (B, n) each:
        (B, n, 10 n), with RNEA(q, v, a) = Y π for π the bodies' ten inertial parameters each
        (:meth:`ctpdc.robot.Robot.inertial_parameters`, flattened); armature and damping are not in
        Y (they are the drives'). ``out``: a (B, n, 10 n) array to write into."""
        B, n = Q.shape
        out = np.empty((B, n, 10 * n)) if out is None else out
        model, data, reg = self.model, self.data, pin.computeJointTorqueRegressor
        for b in range(B):
            out[b] = reg(model, data, Q[b], V[b], A[b])
        return out

    def rigid(self, Q, V, A) -> tuple:
        """(M (B, n, n), RNEA(q, v, a) (B, n)) at the rows of Q, V, A (B, n) each: the rigid bodies'
        mass matrix (armature on its diagonal, as :meth:`mass`) and inverse dynamics without the
        drives' damping [N·m|N]."""
        M = self.mass(np.ascontiguousarray(Q, dtype=float))
        model, data, rnea = self.model, self.data, pin.rnea
        tau = np.empty(Q.shape)
        for b in range(Q.shape[0]):
            tau[b] = rnea(model, data, Q[b], V[b], A[b])
        return M, tau

    def derivatives_at(self, q, v) -> np.ndarray:
        """(vec ∂N/∂q, vec ∂N/∂v) at one state (n,) each, rows first, without damping: (2n²,)
        (a fresh array; for local searches, where a batch of one costs more than the call)."""
        dq, dv, _ = pin.computeRNEADerivatives(self.model, self.data, q, v, self.zero)
        return np.concatenate((dq.reshape(-1), dv.reshape(-1)))

    def mass_at(self, q) -> np.ndarray:
        """M(q) (symmetric, from crba's upper triangle) at one q (n,): (n, n) (a fresh array)."""
        M = np.array(pin.crba(self.model, self.data, q), order="C")
        up, lo = self._triangles
        flat = M.reshape(-1)
        flat[lo] = flat[up]
        return M

    def fixed_rule(self, nodes: int) -> "FixedRule":
        """A :class:`FixedRule` of ``nodes`` points for one state at a time (its own Data objects)."""
        return FixedRule(self, nodes)


class RuleLayout(NamedTuple):
    """A :class:`FixedRule`'s buffers, for a caller that forms its node states and sums in C
    (:func:`ctpdc._kernels.step_plan`): node states = S [x; x_d] (rule_nodes'); the derivative calls
    read ``states``; the sums are Σ_k weights[k] (records[2k], records[2k + 1]) (rule_sums').

    S : (m + 1, 2)          the node states' coefficients, row m: [−1, 1] (x_d − x = :attr:`FixedRule.delta`)
    states : (m + 1, 2n)    the node states (q_k, v_k) the calls read, row m: x_d − x (writable)
    weights : (m,)          the rule's weights on [0, 1]
    records : tuple         2m flat memoryviews of n² float64: node k's ∂N/∂q, ∂N/∂v (Pinocchio's Data,
                            its storage order: transposed when :attr:`FixedRule.transposed`)
    calls : tuple           (Data, q_k, v_k) per node: computeRNEADerivatives(model, Data, q_k, v_k, 0)
                            writes node k's records
    """

    S: np.ndarray
    states: np.ndarray
    weights: np.ndarray
    records: tuple
    calls: tuple


class FixedRule:
    """The fixed m-node rule at one state at a time: a controller step's Pinocchio part.

    :meth:`run` takes X4 = [[q, v], [q_d, v_d]] (2, 2n), forms the node states
    (1 − s_k) x + s_k x_d (one matrix product, row m: :attr:`delta` = x_d − x = ē), makes the
    m derivative calls, node k on its own Data (no copy inside the loop), and writes their
    records into ``out`` with one ``bytes.join``: 2m blocks of n² float64, ∂N/∂q at nodes
    0…m−1 then ∂N/∂v at nodes 0…m−1, each in Pinocchio's storage order (transposed when
    :attr:`transposed`); the caller applies the weights :attr:`w` (no damping).
    :meth:`sums` makes the same calls and writes the weighted sums (vec N1, vec N2) instead;
    :attr:`layout` (:class:`RuleLayout`) exposes the buffers for a step that does both in C.
    Raises RuntimeError at construction if Pinocchio's buffers are not viewable.
    """

    def __init__(self, dyn: Dynamics, nodes: int):
        m = self.nodes = int(nodes)
        n = dyn.n
        self.s, self.w = gauss_legendre(m)
        self._model, self._zero = dyn.model, dyn.zero
        self._S = np.concatenate([np.stack([1.0 - self.s, self.s], axis=1), [[-1.0, 1.0]]], axis=0)
        self._QV = np.zeros((m + 1, 2, n))
        self._QVflat = self._QV.reshape(m + 1, 2 * n)
        self.delta = self._QVflat[m]
        slots = [_Slot(dyn.model) for _ in range(m)]
        if any(sl.dq is None for sl in slots):  # pragma: no cover - layout not viewable
            raise RuntimeError("Pinocchio's derivative buffers are not contiguous")
        self.transposed = slots[0].transposed
        self._views = [sl.dq for sl in slots] + [sl.dv for sl in slots]
        self._pairs = [v for sl in slots for v in (sl.dq, sl.dv)]   # node by node: rule_sums' order
        self._jobs = [(sl.data, self._QV[k, 0], self._QV[k, 1]) for k, sl in enumerate(slots)]
        self._W = self.w[None, :].copy()
        self._W2 = np.kron(np.eye(2), self._W)                      # (2, 2m): the numpy path's sums
        self._nn = n * n
        self.size = 2 * m * n * n  # float64 values written by run
        self.layout = RuleLayout(self._S, self._QVflat, self._W[0], tuple(self._pairs), tuple(self._jobs))

    def _calls(self, X4: np.ndarray) -> None:
        np.dot(self._S, X4, out=self._QVflat)
        model, rnea_d, zero = self._model, pin.computeRNEADerivatives, self._zero
        for data, qk, vk in self._jobs:
            rnea_d(model, data, qk, vk, zero)

    def run(self, X4: np.ndarray, out) -> None:
        """Records of the m nodes on the segment X4 (2, 2n) into ``out`` (a writable byte
        memoryview of :attr:`size` float64); :attr:`delta` holds x_d − x afterwards."""
        self._calls(X4)
        out[:] = b"".join(self._views)

    def sums(self, X4: np.ndarray, out: np.ndarray) -> None:
        """The rule's sums (vec N1, vec N2) without damping, each in Pinocchio's storage order
        (transposed when :attr:`transposed`), on the segment X4 (2, 2n) into ``out`` (2n²,)
        (C-contiguous float64); :attr:`delta` holds x_d − x afterwards. With :mod:`ctpdc._kernels`
        the weights are applied in C straight from the Data's memory (no gathered records)."""
        if _kernels is not None:                # _calls, inlined: this is a controller step's hot path
            _kernels.rule_nodes(self._S, X4, self._QVflat)
        else:
            np.dot(self._S, X4, out=self._QVflat)
        model, rnea_d, zero = self._model, pin.computeRNEADerivatives, self._zero
        for data, qk, vk in self._jobs:
            rnea_d(model, data, qk, vk, zero)
        if _kernels is not None:
            _kernels.rule_sums(self._pairs, self._W, out, self._nn)
        else:
            rec = np.frombuffer(b"".join(self._views)).reshape(len(self._views), self._nn)
            np.dot(self._W2, rec, out=out.reshape(2, self._nn))


_CACHE: dict = {}


def dynamics_of(robot) -> Dynamics:
    """The :class:`Dynamics` of a robot object (one per object, kept across calls)."""
    key = id(robot)
    dyn = _CACHE.get(key)
    if dyn is None or dyn.robot is not robot:
        if len(_CACHE) > 32:
            _CACHE.clear()
        dyn = _CACHE[key] = Dynamics(robot)
    return dyn


# ---------------------------------------------------------------- the adaptive rule's work space
class _Adaptive:
    """The adaptive rule's preallocated work space (one per :class:`Dynamics`).

    The four input vectors are copied into one buffer ``x`` = (q, v, q_d, v_d),
    so dx = x_d − x and the node states (1 − s) x + s x_d come from one matmul
    into a (cap + 1, 2n) buffer whose row halves are prebuilt views handed to
    Pinocchio. Node k of a pass runs in its own Data (cap of them, about
    40 kB each for a 2-joint arm and 110 kB for Panda), so the loop makes nothing
    but Pinocchio calls; the derivative matrices of all nodes are then gathered
    in one ``bytes.join`` of their flat views (or, with :mod:`ctpdc._kernels`,
    both quadrature sums, the error estimate and the residual are two C calls on
    those views; without it, numpy does them). Measured on rr this beats copying out
    of one Data after each call (benchmarks/factorization.py).
    """

    def __init__(self, dyn: Dynamics):
        self.dyn = dyn
        self.model = dyn.model
        self.data = dyn.data
        n = self.n = dyn.n
        self.nn = n * n
        self.nn2 = 2 * n * n
        self.D = dyn.D
        self.damping = dyn.damping
        self.shape = (n,)
        self.zero = dyn.zero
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
                sl = _Slot(self.model)
                if sl.dq is None:  # pragma: no cover - layout not viewable
                    raise RuntimeError("Pinocchio's derivative buffers are not contiguous")
                self.transposed = sl.transposed
                self.datas.append(sl.data)
                self.views += (sl.dq, sl.dv)
            # row 0: dx = x_d − x; row 1 + k: node k's state (q_k, v_k)
            self.X = np.empty((self.cap + 1, 2 * n))
            self.dx = self.X[0]
            self.dq, self.dv, self.dxb = self.dx[:n], self.dx[n:], self.dx.reshape(2, 1, n)
            self.qs = [self.X[k + 1, :n] for k in range(self.cap)]
            self.vs = [self.X[k + 1, n:] for k in range(self.cap)]
            self._plans.clear()
            self._pairs = [None] * (MAX_NODES // 2 + 1)  # initial_nodes ≤ MAX_NODES // 2

    def _pair(self, m):
        """:meth:`_plan` of the first pair (m, next_nodes(m)) under the default ``max_nodes``,
        kept in a list indexed by m."""
        p = self._pairs[m] = self._plan((m, next_nodes(m)))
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
                m2 = min(next_nodes(m), max_nodes)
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
                m2 = min(next_nodes(m), max_nodes)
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
        damped = self.D is not None
        if damped:
            N2 = N2 + self.D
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
                    res = math.hypot(*(dN - N1 @ dq - (N2 - (self.D if damped else 0.0)) @ dv).tolist())
                else:
                    self.Gv[...] = self.dxb
                    res = math.hypot(*(dN - b @ self.G).tolist())
            if damped:
                dN += self.damping * dv
        else:
            dN, res = np.full(self.n, np.nan), math.nan
        return Factorization(N1, N2, m, est, ok, res, dN, evals)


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


# ---------------------------------------------------------------- the fixed node count
def pilot_states(domain, count: int, rng: np.random.Generator, extremes: bool = True):
    """``count`` random states of Ω plus (with ``extremes``) max(8, count // 4) extreme segments
    (longest |q_d − q|, |v_d − v|), all inside Ω: (Q, V, Qd, Vd), each (count [+ extremes], n)."""
    q, v, qd, vd = domain.sample(count, rng)
    if not extremes:
        return tuple(np.ascontiguousarray(p) for p in (q, v, qd, vd))
    n = domain.n
    k = max(8, count // 4)
    signs = rng.integers(0, 2, (k, n)).astype(bool)
    if domain.is_tube:
        qd2 = rng.uniform(domain.qd_lower, domain.qd_upper, (k, n))
        vd2 = rng.uniform(domain.vd_lower, domain.vd_upper, (k, n))
        ql, qh, vl, vh = domain.state_box()
        q2 = np.clip(np.where(signs, qd2 - domain.e_max, qd2 + domain.e_max), ql, qh)
        v2 = np.clip(np.where(signs, vd2 - domain.edot_max, vd2 + domain.edot_max), vl, vh)
    else:
        lo, hi = domain.q_lower, domain.q_upper
        q2, qd2 = np.where(signs, lo, hi), np.where(signs, hi, lo)
        vs = rng.integers(0, 2, (k, n)).astype(bool)
        v2 = np.where(vs, domain.v_lower, domain.v_upper)
        vd2 = np.where(vs, domain.v_upper, domain.v_lower)
    return tuple(np.ascontiguousarray(np.vstack(p)) for p in ((q, q2), (v, v2), (qd, qd2), (vd, vd2)))


def _pilot_error(a: np.ndarray, b: np.ndarray, T: np.ndarray | None, euclidean: bool = False) -> float:
    """The error of rule rows ``a`` against the finer rule's ``b`` (B, 2n²) as :func:`choose_nodes`
    measures it: relative to max |entry| + 1 per state (``T`` None), max |T (a − b)|, or with
    ``euclidean`` the largest ‖T (a − b)‖₂ over the states."""
    if T is None:
        return float((np.abs(a - b).max(axis=1) / (np.abs(b).max(axis=1) + 1.0)).max(initial=0.0))
    if euclidean:
        return float(np.sqrt(np.square((a - b) @ T.T).sum(axis=1)).max(initial=0.0))
    return float(np.abs((a - b) @ T.T).max(initial=0.0))


def _measure_rows(dyn: Dynamics, measure) -> np.ndarray | None:
    return None if measure is None else np.asarray(measure, float).reshape(-1, dyn.nn2)


def choose_nodes(robot, domain, *, tol: float = NODE_TOL, pilot: int = 96, seed: int = 0,
                 measure: np.ndarray | None = None, extremes: bool = True, what: str = "verify",
                 euclidean: bool = False) -> NodeChoice:
    """The smallest node count m of :data:`NODE_LADDER` whose rule agrees with the 2m-node rule
    to ``tol`` on :func:`pilot_states` (``pilot`` random states of ``domain`` and, with
    ``extremes``, its longest segments, from ``default_rng([seed, 7919])``).

    The error of a pilot state is max |rule(m) − rule(2m)| over the entries of N1, N2 relative
    to (max |entry of rule(2m)| + 1) (``measure`` None), or, for a controller that needs
    some linear functions of N1, N2 to an absolute accuracy, max |measure @ (r(m) − r(2m))|
    with ``measure`` (k, 2n²) acting on the rows r = (vec N1, vec N2) (e.g. θ's map divided
    by each parameter's span), or with ``euclidean`` ‖measure @ (r(m) − r(2m))‖₂. Returns a
    :class:`NodeChoice` (m, largest error over the pilot states); raises InputError naming
    ``what`` if no rule of the ladder reaches ``tol``."""
    rng = np.random.default_rng([int(seed), 7919])
    Q, V, Qd, Vd = pilot_states(domain, pilot, rng, extremes)
    dyn = dynamics_of(robot)
    B = len(Q)
    T = _measure_rows(dyn, measure)

    def rule(m):
        out = np.empty((B, dyn.nn2))
        dyn._sums(Q, V, Qd, Vd, m, out)
        return out

    prev_m, prev, est = None, None, math.inf
    for m in NODE_LADDER:
        a = prev if prev_m == m else rule(m)
        b = rule(2 * m)
        est = _pilot_error(a, b, T, euclidean)
        if est <= tol:
            return NodeChoice(m, est)
        prev_m, prev = 2 * m, b
    raise InputError(f"{what}: no Gauss–Legendre rule up to {2 * NODE_LADDER[-1]} nodes reaches {tol:g} "
                     f"over the domain (error {est:.2e}); shrink the domain (its segments are too long)"
                     + (" or loosen the tolerance" if measure is not None else ""))


# ---------------------------------------------------------------- node counts by segment size
#: Counts a controller step may use by segment size (:func:`choose_step_nodes`).
STEP_COUNTS = (1, 2, 3, 4, 6, 8)
#: A count's size limit is where the pilot states meet this fraction of the tolerance (the margin
#: for states the pilots miss; the m-node error grows as size^(2m), so it costs 2^(-1/2m) in size).
STEP_MARGIN = 0.5


def segment_scale(domain) -> np.ndarray:
    """(2n,) the extent of x_d − x in Ω per coordinate [rad|m, rad/s|m/s]: a tube's (e_max, ė_max),
    a box's ranges (q_upper − q_lower, v_upper − v_lower). The size of a segment x → x_d is
    max_j |x_d − x|_j / scale_j (≤ 1 inside Ω)."""
    if domain.is_tube:
        scale = np.concatenate([domain.e_max, domain.edot_max])
    else:
        scale = np.concatenate([domain.q_upper - domain.q_lower, domain.v_upper - domain.v_lower])
    return np.asarray(scale, float)


def inverse_scale(scale: np.ndarray) -> np.ndarray:
    """1 / scale, 0 where a coordinate has no extent (it does not count in a segment's size)."""
    scale = np.asarray(scale, float)
    return np.divide(1.0, scale, out=np.zeros_like(scale), where=scale > 0)


class StepNodes(NamedTuple):
    """A controller step's node count by the size h of its segment (:func:`choose_step_nodes`).

    counts : (m_1 < … < m_D)     the counts; m_D serves the longest segments (and those beyond Ω)
    sizes : (h_1, …, h_{D−1}, ∞) m_i serves the segments with h ≤ h_i (the first i that does)
    scale : (2n,)                h = max_j |x_d − x|_j / scale_j (:func:`segment_scale`; a
                                 coordinate of scale 0 does not count, :func:`inverse_scale`)
    error : float                the pilot error of m_D over Ω (h ≤ 1)
    """

    counts: tuple
    sizes: tuple
    scale: np.ndarray
    error: float

    def count(self, size: float) -> int:
        """The node count for a segment of size ``size`` (NaN: the last count's)."""
        for h, m in zip(self.sizes, self.counts):
            if size <= h:
                return m
        return self.counts[-1]


def choose_step_nodes(robot, domain, *, tol: float = NODE_TOL, pilot: int = 96, seed: int = 0,
                      measure: np.ndarray | None = None, counts=STEP_COUNTS, what: str = "controller",
                      euclidean: bool = False) -> StepNodes:
    """The node counts of a controller step by the size h of its segment (:class:`StepNodes`).

    For each m of ``counts`` in increasing order: the largest size h_m at which the m-node rule
    meets :data:`STEP_MARGIN` · ``tol`` in the error measure of :func:`choose_nodes` (m against 2m
    nodes; ``measure`` and ``euclidean`` as there). The m-node Gauss rule's error on a segment of
    size h is O(h^(2m)) (its integrand is smooth in s), so short segments — small tracking errors
    — need few nodes. h_m is found on ``pilot`` random states of ``domain``
    (``default_rng([seed, 7919, 1])``) whose segments x → x_d are rescaled, keeping x_d and the
    direction, to size h: the largest h on a geometric grid (ratio 2^(1/4), from the O(h^(2m))
    estimate down) where their error meets the goal. A count whose h_m is no larger than the
    previous count's is dropped. The first count that meets the goal at h = 1 (the whole of Ω)
    ends the ladder: it serves every longer segment too (those leave Ω, where no certificate
    holds and θ is clipped). If no count of ``counts`` does, the domain's count m_D of
    :func:`choose_nodes` at ``tol`` (without the extreme segments) ends it. Raises InputError
    naming ``what`` if even that misses ``tol``."""
    scale = segment_scale(domain)
    rng = np.random.default_rng([int(seed), 7919, 1])
    Q, V, Qd, Vd = pilot_states(domain, pilot, rng, extremes=False)
    n = Q.shape[1]
    X, Xd = np.hstack([Q, V]), np.hstack([Qd, Vd])
    size = (np.abs(Xd - X) * inverse_scale(scale)).max(axis=1)
    keep = size > 0
    U = (Xd - X)[keep] / size[keep, None]           # unit-size directions
    Xd = np.ascontiguousarray(Xd[keep])
    dyn = dynamics_of(robot)
    T = _measure_rows(dyn, measure)
    goal = STEP_MARGIN * tol

    def error(m: int, h: float) -> float:
        Xh = Xd - h * U
        a, b = (np.empty((len(Xd), dyn.nn2)) for _ in range(2))
        args = (np.ascontiguousarray(Xh[:, :n]), np.ascontiguousarray(Xh[:, n:]),
                np.ascontiguousarray(Xd[:, :n]), np.ascontiguousarray(Xd[:, n:]))
        dyn._sums(*args, m, a)
        dyn._sums(*args, 2 * m, b)
        return _pilot_error(a, b, T, euclidean)

    out_m, out_h = [], []
    step = 2.0 ** -0.25
    last = None
    for m in sorted(set(int(c) for c in counts)):
        if m < 1:
            continue
        e1 = error(m, 1.0)
        if e1 <= goal:                 # the whole domain: this count ends the ladder
            last = NodeChoice(m, e1)
            break
        # from the O(h^(2m)) estimate, down the grid until the pilots meet the goal
        h = 2.0 ** (math.floor(4 * math.log2((goal / e1) ** (1.0 / (2 * m)))) / 4)
        while h > 1e-9 and error(m, h) > goal:
            h *= step
        if h <= 1e-9 or (out_h and h <= out_h[-1]):
            continue
        out_m.append(m)
        out_h.append(h)
    if last is None:
        last = choose_nodes(robot, domain, tol=tol, pilot=pilot, seed=seed, measure=measure, extremes=False,
                            what=what, euclidean=euclidean)
        while out_m and out_m[-1] >= last.nodes:
            out_m.pop()
            out_h.pop()
    scale.setflags(write=False)
    return StepNodes(tuple(out_m) + (last.nodes,), tuple(out_h) + (math.inf,), scale, last.error)
