"""The scheduled computed-torque controller with a PDC outer loop (paper eqs 6, 15).

    τ = M(q) a_d − u + N(q_d, v_d),   u = F(θ) ē,   ē = [q_d − q; v_d − v]

(the torque law; the inner loop is one piece, :mod:`ctpdc.control.law`), which gives the
error dynamics M(q) ë = u − (N(q_d, v_d) − N(q, v)) (DESIGN §3). θ are the scheduling
parameters of the design's convex model, from the exact factorization
N(x_d) − N(x) = N1 e + N2 ė at the current (q, v, q_d, v_d): θ = L z + c, z the scheduled
entries of −N1, −N2; F(θ) for vertex and affine gains as in :mod:`ctpdc.scheduling`.

This module owns the controller's step: which pieces it calls and the layout of its work
vector. The pieces are the cores':

- the design is validated once by :func:`ctpdc.scheduling.controller_spec`;
- N1, N2 at a fixed Gauss–Legendre node count, by the dynamics core's
  :class:`~ctpdc.dynamics.FixedRule`; the count is chosen once at construction by
  :func:`ctpdc.dynamics.choose_nodes` (m against 2m nodes on random states of the domain)
  so that θ is accurate to ``node_tol`` relative to each parameter's span (:func:`choose_nodes`);
- θ, the memberships, their clipping and F(θ), by the scheduling core's
  :class:`~ctpdc.scheduling.StepSchedule`, laid out on the controller's work vector
  (:class:`~ctpdc.scheduling.StepInputs`) so that one matrix product gives the normalized
  parameters and the domain's normalized coordinates (:meth:`ctpdc.Domain.unit_coordinates`);
- τ from u by the inner law (:class:`~ctpdc.control.law.TorqueLaw` by default).

Outside the domain θ is clipped into the box, for vertex and for affine gains (the
memberships in [0, 1], so a vertex gain stays in the convex hull of the F_j and an affine
gain at the box's nearest face), and ``out_of_domain`` is set. ``Design.gain`` and verify
do not clip affine gains; the certificate covers only θ inside the box, so outside it no
gain is certified either way, and clipping keeps the controller's gain bounded.
"""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin

from .. import dynamics
from ..errors import InputError
from ..scheduling import StepInputs, controller_spec
from .computed_torque import Controller
from .law import inner_law
from .standin import StandInDesign, cancelling_design  # noqa: F401  (their home before; still importable here)

__all__ = ["PDCComputedTorque", "choose_nodes", "NODE_CANDIDATES", "StandInDesign", "cancelling_design"]

#: Node counts tried by :func:`choose_nodes`, in order (the core's ladder).
NODE_CANDIDATES = dynamics.NODE_LADDER
#: Largest fused matrix (rows × work-vector length) for which the quadrature weights are folded
#: into the schedule's product; above it the rows NN are summed first (fewer flops).
_FUSED_SIZE = 40000


def choose_nodes(robot, model, domain, *, tol: float = 1e-9, samples: int = 200,
                 seed: int = 0) -> dynamics.NodeChoice:
    """The dynamics core's node count (:func:`ctpdc.dynamics.choose_nodes`) for θ accuracy: the
    smallest m of :data:`NODE_CANDIDATES` with max_k |θ_m − θ_2m|_k / (upper_k − lower_k) ≤ ``tol``
    over ``samples`` random states of ``domain`` (seeded by ``seed``; without the extreme
    segments verify adds for its certificate, so a controller keeps the count it had).
    Returns ``(nodes, worst_error)``; raises InputError if even the largest candidate misses ``tol``.
    """
    T, _ = model.theta_map.dense()
    span = np.asarray(model.upper, float) - np.asarray(model.lower, float)
    return dynamics.choose_nodes(robot, domain, tol=tol, pilot=samples, seed=seed,
                                 measure=T / span[:, None], extremes=False, what="PDCComputedTorque")


class PDCComputedTorque(Controller):
    """The scheduled law τ = M(q) a_d − F(θ) ē + N(q_d, v_d) for a design.

    Parameters
    ----------
    robot : Robot            the controller's model (the design's robot)
    design : a ctpdc Design or an object with ``gain_kind`` ("vertex"|"affine"), ``F``
        (2^p | p+1, n, 2n), ``model`` (ConvexModel), ``P`` (2n, 2n) and ``domain`` (Domain);
        validated by :func:`ctpdc.scheduling.controller_spec`
    nodes : fixed quadrature node count; None chooses it with :func:`choose_nodes`
    node_tol, node_samples, seed : options of :func:`choose_nodes`
    law : "torque" (default, the paper's and every design's so far) or "acceleration"
        (τ = M(q)(a_d − F(θ) ē) + N(q_d, v_d), :mod:`ctpdc.control.law`); a design's
        certificate holds only for the law it was made for, which is not checked yet

    Attributes after construction: ``nodes``, ``node_error`` (worst relative θ error
    measured, NaN if ``nodes`` was given), ``law``, ``spec`` (the ControllerSpec). After each
    :meth:`torque` call: ``last_u`` (n,), ``last_theta`` (p,) (unclipped), ``last_schedule``
    (p,) r = (θ − lower)/span (unclipped), ``last_weights`` (2^p,) for vertex designs (None
    for affine), ``out_of_domain`` (θ outside the model's box or the state outside
    ``design.domain``). ``schedule_scale`` = (lower, span).
    """

    name = "proposed PDC-CT"

    def __init__(self, robot, design, *, nodes: int | None = None, node_tol: float = 1e-9,
                 node_samples: int = 200, seed: int = 0, law="torque"):
        super().__init__(robot)
        spec = self.spec = controller_spec(design, robot, caller="PDCComputedTorque", certificate=False)
        self.law = inner_law(law)
        self.design = design
        self.gain_kind = spec.gain_kind
        self.P = spec.P
        self.domain = spec.domain
        self.convex_model = spec.model
        self.n_theta = spec.p
        self.n_weights = 2 ** spec.p if spec.gain_kind == "vertex" else 0
        if nodes is None:
            nodes, err = choose_nodes(robot, spec.model, spec.domain, tol=node_tol, samples=node_samples, seed=seed)
        else:
            if int(nodes) != nodes or not 1 <= nodes <= 512:
                raise InputError(f"PDCComputedTorque: nodes must be an integer in [1, 512], got {nodes}")
            nodes, err = int(nodes), math.nan
        self.nodes = nodes
        self.node_error = err
        self._rule = dynamics.dynamics_of(robot).fixed_rule(nodes)
        self._layout()
        # crba in this Pinocchio fills the full matrix; symmetrize only if it does not
        M = pin.crba(robot.model, self.data, 0.5 * (robot.q_lower + robot.q_upper) + 0.1)
        self._sym = not np.allclose(np.tril(M, -1), np.triu(M, 1).T)

    def _layout(self):
        """The work vector and the schedule on it.

        buffer = [stack (2m n²) | NN (2n²) | X (5n: q, v, q_d, v_d, a_d) | 1]: the rule writes
        the 2m node records (∂N/∂q at nodes 0…m−1, then ∂N/∂v, in Pinocchio's storage order)
        into the stack. The schedule reads NN = W · x with x the whole buffer (small robots:
        the quadrature weights folded into its matrix) or x = [NN | X | 1] after NN = W2 · stack
        (larger ones). Its extra rows are the domain's normalized coordinates c and 1 − c, so
        that min(product) > 0 ⟺ θ strictly inside the box and the state inside the domain.
        """
        n, m, p = self.n, self.nodes, self.n_theta
        rule = self._rule
        n2, ns = n * n, 2 * n * n
        nst = 2 * m * n2
        self._buf = np.zeros(nst + ns + 5 * n + 1)
        self._buf[-1] = 1.0
        self._stack2 = self._buf[:nst].reshape(2 * m, n2)
        self._bstack = memoryview(self._buf).cast("B")[:8 * nst]
        flat = self._buf[nst:]
        self._NN = flat[:ns].reshape(2, n2)
        self._X = flat[ns:ns + 5 * n].reshape(5, n)
        self._Xflat = self._X.reshape(-1)
        self._rows = tuple(self._X[i] for i in range(5))
        self._X4 = self._X[:4].reshape(2, 2 * n)   # the segment [[q, v], [q_d, v_d]] the rule reads
        self._ebar = rule.delta                      # [q_d − q; v_d − v] (2n,), after each run
        self._W2 = np.zeros((2, 2 * m))
        self._W2[0, :m] = self._W2[1, m:] = rule.w
        # storage position t of a record holds entry perm[t] of the row-major matrix
        perm = np.arange(n2).reshape(n, n).T.ravel() if rule.transposed else np.arange(n2)
        coords = self.domain.unit_coordinates()
        k_rows = 2 * p + 2 * len(coords.b)
        self._fused = k_rows * (nst + len(flat)) <= _FUSED_SIZE
        x_len, x0 = (len(self._buf), nst) if self._fused else (len(flat), 0)   # x0: where flat starts in x
        W = np.zeros((ns, x_len))
        for a in range(2):                           # NN[a n² + perm[t]] = Σ_k w_k stack[a m + k][t]
            rows = a * n2 + perm
            if self._fused:
                for k in range(m):
                    W[rows, (a * m + k) * n2 + np.arange(n2)] = rule.w[k]
            else:
                W[rows, a * n2 + np.arange(n2)] = 1.0
        one = x_len - 1
        E = np.zeros((len(coords.b), x_len))
        E[:, x0 + ns:x0 + ns + 4 * n] = coords.A
        E[:, one] = coords.b
        E1 = -E
        E1[:, one] += 1.0
        self._x = self._buf if self._fused else flat
        self._step = self.spec.scheduler.step(self._damping, StepInputs(W, one, np.concatenate([E, E1])))
        self._R = np.zeros(k_rows)
        self._r = self._R[:p]
        self._mem = self._R[:2 * p]                  # memberships [r; 1 − r] after clipping
        self._r_raw = np.zeros(p)
        self._last_r = self._r
        self._Fout = np.zeros((n, 2 * n))
        if self.gain_kind == "vertex":
            self.last_weights = self._step.last_weights

    @property
    def last_theta(self):
        """θ (p,) of the last call (unclipped)."""
        return self._step.lower + self._step.span * self._last_r

    @property
    def last_schedule(self) -> np.ndarray:
        """Normalized parameters r = (θ − lower)/(upper − lower) of the last call (unclipped), (p,)."""
        return self._last_r

    @property
    def schedule_scale(self):
        """(lower, span): θ = lower + span · r."""
        return self._step.lower, self._step.span

    # -- a step ---------------------------------------------------------------
    def _schedule(self) -> bool:
        """The clipped memberships at the buffered state; returns True if outside the domain."""
        self._rule.run(self._X4, self._bstack)
        if not self._fused:
            np.dot(self._W2, self._stack2, out=self._NN)
        R = self._step.memberships(self._x, out=self._R)
        if min(R.tolist()) > 0.0:                    # strictly inside: no clipping
            self._last_r = self._r
            return False
        self._r_raw[:] = self._r
        self._last_r = self._r_raw
        out = bool(R.min() < 0.0)
        self._step.clip(R)
        return out

    def gain(self, q, v, q_d, v_d) -> np.ndarray:
        """F(θ(q, v, q_d, v_d)), shape (n, 2n): u = F ē. Returns a copy."""
        self._load(q, v, q_d, v_d, self._zero)
        self._schedule()
        return self._step.gain(self._mem, out=self._Fout).copy()

    def torque(self, q, v, q_d, v_d, a_d) -> np.ndarray:
        """τ (n,) [N·m|N] by the law: τ = M(q) a_d − F(θ) ē + N(q_d, v_d) (torque law)."""
        q, v, q_d, v_d, a_d = self._load(q, v, q_d, v_d, a_d)
        self.out_of_domain = self._schedule()
        F = self._step.gain(self._mem, out=self._Fout)
        u = np.dot(F, self._ebar, out=self.last_u)
        M = pin.crba(self.model, self.data, q)
        if self._sym:
            M = np.triu(M) + np.triu(M, 1).T
        N_d = pin.rnea(self.model, self.data, q_d, v_d, self._zero)  # N(q_d, v_d) without damping
        tau = self.law.torque(M, a_d, u, N_d, self._tau)
        if self._has_damping:
            tau += self._damping * v_d
        return tau
