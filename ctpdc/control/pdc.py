"""The scheduled computed-torque controller with a PDC outer loop (paper eqs 6, 15; DESIGN.md §9).

    torque law:        τ = M(q) a_d − u + N(q_d, v_d)        ⇒  M(q) ë = u − (N(q_d, v_d) − N(q, v))
    acceleration law:  τ = M(q)(a_d − u) + N(q_d, v_d)       ⇒  ë = u − M(q)⁻¹(N(q_d, v_d) − N(q, v))

with u = F(θ) ē, ē = [q_d − q; v_d − v] (the inner loop is one piece, :mod:`ctpdc.control.law`).
The law is the design's (:attr:`ctpdc.synthesis.Design.law`): a certificate holds only for the
law it was made for. θ are the scheduling parameters of the design's convex model, from the
exact factorization N(x_d) − N(x) = N1 e + N2 ė at the current (q, v, q_d, v_d): θ = L z + c,
z the scheduled entries of −N1, −N2 (torque law, the model's ``feeds`` 'N') or of −M(q)⁻¹N1,
−M(q)⁻¹N2 (acceleration law, ``feeds`` 'MinvN'); F(θ) for vertex and affine gains as in
:mod:`ctpdc.scheduling`.

This module owns the controller's step: which pieces it calls and the layout of its work
vector. The pieces are the cores':

- the design is validated once by :func:`ctpdc.scheduling.controller_spec`;
- N1, N2 at a fixed Gauss–Legendre node count, by the dynamics core's
  :class:`~ctpdc.dynamics.FixedRule`; the count is chosen once at construction by
  :func:`ctpdc.dynamics.choose_nodes` (m against 2m nodes on random states of the domain)
  so that θ is accurate to ``node_tol`` relative to each parameter's span (:func:`choose_nodes`);
- for feeds 'MinvN', M(q)⁻¹[N1 N2] by one Cholesky solve (LAPACK dposv) of the n×n mass
  matrix with 2n right-hand sides, in place in the work vector; the same M(q) then serves the law;
- θ, the memberships, their clipping and F(θ), by the scheduling core's
  :class:`~ctpdc.scheduling.StepSchedule`, laid out on the controller's work vector
  (:class:`~ctpdc.scheduling.StepInputs`) so that one matrix product gives the normalized
  parameters and the domain's normalized coordinates (:meth:`ctpdc.Domain.unit_coordinates`);
- τ from u by the inner law (:class:`~ctpdc.control.law.TorqueLaw` or
  :class:`~ctpdc.control.law.AccelerationLaw`).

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
from scipy.linalg import lapack

from .. import dynamics
from ..errors import InputError
from ..scheduling import StepInputs, controller_spec
from .computed_torque import Controller
from .law import inner_law
from .standin import StandInDesign, cancelling_design  # noqa: F401  (their home before; still importable here)

__all__ = ["PDCComputedTorque", "design_law", "choose_nodes", "NODE_CANDIDATES", "StandInDesign", "cancelling_design"]

#: What θ is computed from here: N1, N2 (torque law) or M(q)⁻¹N1, M(q)⁻¹N2 (acceleration law).
FEEDS = ("N", "MinvN")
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
    measure = T / span[:, None]
    if model.feeds == "MinvN":  # θ reads M(q)⁻¹[N1 N2]: the rows' errors through M⁻¹ at the domain's centre
        ql, qh, _, _ = domain.state_box()
        Minv = np.linalg.inv(robot.mass_matrix(0.5 * (ql + qh)))
        n = robot.n
        per = np.kron(np.eye(2), np.kron(Minv, np.eye(n)))  # vec(M⁻¹ N) = (M⁻¹ ⊗ I) vec N, row-major, per matrix
        measure = measure @ per
    return dynamics.choose_nodes(robot, domain, tol=tol, pilot=samples, seed=seed,
                                 measure=measure, extremes=False, what="PDCComputedTorque")


def design_law(design) -> str:
    """The inner law a design's certificate is for: its ``law`` ('torque' | 'acceleration'), or for
    an object without one (stand-ins), 'acceleration' iff its model reads θ from M(q)⁻¹N1, M(q)⁻¹N2."""
    law = getattr(design, "law", None)
    if isinstance(law, str):
        return law
    model = getattr(design, "model", None)
    return "acceleration" if getattr(model, "feeds", "N") == "MinvN" else "torque"


class PDCComputedTorque(Controller):
    """The scheduled law for a design: τ = M(q) a_d − F(θ) ē + N(q_d, v_d) (torque law) or
    τ = M(q)(a_d − F(θ) ē) + N(q_d, v_d) (acceleration law), the design's law.

    Parameters
    ----------
    robot : Robot            the controller's model (the design's robot)
    design : a ctpdc Design or an object with ``gain_kind`` ("vertex"|"affine"), ``F``
        (2^p | p+1, n, 2n), ``model`` (ConvexModel), ``P`` (2n, 2n) and ``domain`` (Domain);
        validated by :func:`ctpdc.scheduling.controller_spec`
    nodes : fixed quadrature node count; None chooses it with :func:`choose_nodes`
    node_tol, node_samples, seed : options of :func:`choose_nodes`
    law : None (the design's law, :func:`design_law`), or "torque" / "acceleration", which must
        be the design's: an InputError otherwise. A certificate holds only for its law, and the
        gains' units are the law's (N·m per rad for the torque law, 1/s² for the acceleration
        law: M(q) between them, a factor up to 10³ on a light wrist), so running a design under
        the other law is not a weaker guarantee but a wrong controller; it is refused, not warned.

    Attributes after construction: ``nodes``, ``node_error`` (worst relative θ error
    measured, NaN if ``nodes`` was given), ``law``, ``spec`` (the ControllerSpec), ``rate``
    (the design's control rate [Hz] or None). After each :meth:`torque` call: ``last_u`` (n,),
    ``last_theta`` (p,) (unclipped), ``last_schedule`` (p,) r = (θ − lower)/span (unclipped),
    ``last_weights`` (2^p,) for vertex designs (None for affine), ``out_of_domain`` (θ outside
    the model's box or the state outside ``design.domain``). ``schedule_scale`` = (lower, span).
    """

    name = "proposed PDC-CT"

    def __init__(self, robot, design, *, nodes: int | None = None, node_tol: float = 1e-9,
                 node_samples: int = 200, seed: int = 0, law=None):
        super().__init__(robot)
        spec = self.spec = controller_spec(design, robot, caller="PDCComputedTorque", certificate=False,
                                           feeds=FEEDS)
        own = design_law(design)
        if (own == "acceleration") != (spec.model.feeds == "MinvN"):
            raise InputError(f"PDCComputedTorque: the design's law {own!r} does not match its model, whose θ is "
                             f"read from {'M(q)⁻¹N' if spec.model.feeds == 'MinvN' else 'N'}; the design is corrupt")
        if law is not None and inner_law(law).name != own:
            raise InputError(f"PDCComputedTorque: the design is certified for the {own!r} law, not "
                             f"{inner_law(law).name!r}; its gains are in the {own} law's units (leave law unset)")
        self.law = inner_law(own)
        self.design = design
        self.rate = getattr(design, "rate", None)
        self.gain_kind = spec.gain_kind
        self.P = spec.P
        self.domain = spec.domain
        self.convex_model = spec.model
        self.n_theta = spec.p
        self.n_weights = 2 ** spec.p if spec.gain_kind == "vertex" else 0
        self._minv = spec.model.feeds == "MinvN"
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
        ng = ns if self._minv else 0                 # the block M⁻¹[N1 N2] (feeds 'MinvN')
        self._buf = np.zeros(nst + ns + ng + 5 * n + 1)
        self._buf[-1] = 1.0
        self._stack2 = self._buf[:nst].reshape(2 * m, n2)
        self._bstack = memoryview(self._buf).cast("B")[:8 * nst]
        flat = self._buf[nst:]
        self._NN = flat[:ns].reshape(2, n2)
        # G region: (2n, n) C-order = the (n, 2n) Fortran matrix [N1 N2], overwritten in place by M⁻¹[N1 N2]
        self._GT = flat[ns:ns + ng].reshape(2 * n, n) if ng else None
        self._X = flat[ns + ng:ns + ng + 5 * n].reshape(5, n)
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
        self._fused = not self._minv and k_rows * (nst + len(flat)) <= _FUSED_SIZE
        # x: the part of the buffer the schedule reads; x0: where flat starts in x ('MinvN': x starts at G)
        x_len, x0 = (len(self._buf), nst) if self._fused else (len(flat) - ng, -ng)
        W = np.zeros((ns, x_len))
        if self._minv:                               # rows (vec G1, vec G2) of G = M⁻¹[N1 N2], row-major:
            i, j = np.divmod(np.arange(n2), n)       # G_a[i, j] sits at GT[a n + j, i]
            for a in range(2):
                W[a * n2 + np.arange(n2), (a * n + j) * n + i] = 1.0
            self._N1, self._N2 = (self._NN[a].reshape(n, n) for a in range(2))
            if rule.transposed:  # pragma: no cover - column-major storage
                self._N1, self._N2 = self._N1.T, self._N2.T
            self._Gf = self._GT.T                    # (n, 2n) Fortran view: dposv's right-hand side
            self._D_diag = self._NN[1, ::n + 1]      # N2's diagonal (the same place in either storage)
        for a in range(2 if not self._minv else 0):  # NN[a n² + perm[t]] = Σ_k w_k stack[a m + k][t]
            rows = a * n2 + perm
            if self._fused:
                for k in range(m):
                    W[rows, (a * m + k) * n2 + np.arange(n2)] = rule.w[k]
            else:
                W[rows, a * n2 + np.arange(n2)] = 1.0
        one = x_len - 1
        E = np.zeros((len(coords.b), x_len))
        E[:, x0 + ns + ng:x0 + ns + ng + 4 * n] = coords.A
        E[:, one] = coords.b
        E1 = -E
        E1[:, one] += 1.0
        self._x = self._buf if self._fused else flat[ng:]
        damping = None if self._minv else self._damping  # 'MinvN': added to N2 before M⁻¹ (:meth:`_schedule`)
        self._step = self.spec.scheduler.step(damping, StepInputs(W, one, np.concatenate([E, E1])))
        self._M = None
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
        if self._minv:
            self._inverse_mass_rows()
        R = self._step.memberships(self._x, out=self._R)
        if min(R.tolist()) > 0.0:                    # strictly inside: no clipping
            self._last_r = self._r
            return False
        self._r_raw[:] = self._r
        self._last_r = self._r_raw
        out = bool(R.min() < 0.0)
        self._step.clip(R)
        return out

    def _mass(self, q) -> np.ndarray:
        """M(q) (n, n), symmetric."""
        M = pin.crba(self.model, self.data, q)
        return np.triu(M) + np.triu(M, 1).T if self._sym else M

    def _inverse_mass_rows(self) -> None:
        """G = M(q)⁻¹[N1 N2] (damping in N2) into the work vector, by one Cholesky solve; keeps M(q)."""
        if self._has_damping:
            self._D_diag += self._damping
        Gf = self._Gf
        np.copyto(Gf[:, :self.n], self._N1)
        np.copyto(Gf[:, self.n:], self._N2)
        M = self._M = self._mass(self._X[0])
        _, x, info = lapack.dposv(M, Gf, overwrite_b=1)   # upper triangle of M; Gf is Fortran: in place
        if info != 0 or x is not Gf and not np.shares_memory(x, Gf):
            np.copyto(Gf, np.linalg.solve(M, np.hstack([self._N1, self._N2])) if info != 0 else x)

    def gain(self, q, v, q_d, v_d) -> np.ndarray:
        """F(θ(q, v, q_d, v_d)), shape (n, 2n): u = F ē. Returns a copy."""
        self._load(q, v, q_d, v_d, self._zero)
        self._schedule()
        return self._step.gain(self._mem, out=self._Fout).copy()

    def torque(self, q, v, q_d, v_d, a_d) -> np.ndarray:
        """τ (n,) [N·m|N] by the design's law: τ = M(q) a_d − F(θ) ē + N(q_d, v_d) (torque law) or
        τ = M(q)(a_d − F(θ) ē) + N(q_d, v_d) (acceleration law)."""
        q, v, q_d, v_d, a_d = self._load(q, v, q_d, v_d, a_d)
        self.out_of_domain = self._schedule()
        F = self._step.gain(self._mem, out=self._Fout)
        u = np.dot(F, self._ebar, out=self.last_u)
        M = self._M if self._minv else self._mass(q)
        N_d = pin.rnea(self.model, self.data, q_d, v_d, self._zero)  # N(q_d, v_d) without damping
        tau = self.law.torque(M, a_d, u, N_d, self._tau)
        if self._has_damping:
            tau += self._damping * v_d
        return tau
