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
- N1, N2 by a Gauss–Legendre rule of the dynamics core (:meth:`ctpdc.dynamics.FixedRule.sums`)
  whose node count depends on the segment's size h = max_j |x_d − x|_j / scale_j: the counts
  and their size limits are chosen once at construction by :func:`ctpdc.dynamics.choose_step_nodes`
  (:func:`step_nodes`: m against 2m nodes on random states of the domain and on shorter
  segments) so that θ is accurate to ``node_tol`` relative to each parameter's span, the
  domain's count (:func:`choose_nodes`) on long segments and fewer on short ones (small
  tracking errors: the m-node error is O(h^(2m)); tests/test_step.py checks the claim against
  a 96-node reference on Panda, UR5 and RR);
- for feeds 'MinvN', −M(q)⁻¹[N1, N2 + D] by one Cholesky solve of the n×n mass matrix with 2n
  right-hand sides (:func:`ctpdc._kernels.spd_solve`, into the work vector); the same M(q) then
  serves the law;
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

from .. import dynamics
from ..errors import InputError
from ..scheduling import StepInputs, controller_spec
from .computed_torque import Controller
from .law import inner_law
from .standin import StandInDesign, cancelling_design  # noqa: F401  (their home before; still importable here)

try:  # the step's Cholesky solve and segment size in C (arithmetic only)
    from .. import _kernels
except ImportError:  # pragma: no cover - built without a C compiler: numpy
    _kernels = None


def _segment_size(X: np.ndarray, inv_scale: np.ndarray) -> float:
    """max_j |X[k + j] − X[j]| · inv_scale[j] for X = [x; x_d] (2k,): the size by which a step picks
    its nodes (ctpdc._kernels.segment_size's numpy twin)."""
    k = len(inv_scale)
    return float((np.abs(X[k:] - X[:k]) * inv_scale).max())


__all__ = ["PDCComputedTorque", "design_law", "choose_nodes", "step_nodes", "NODE_CANDIDATES", "StandInDesign", "cancelling_design"]

#: What θ is computed from here: N1, N2 (torque law) or M(q)⁻¹N1, M(q)⁻¹N2 (acceleration law).
FEEDS = ("N", "MinvN")
#: Node counts tried by :func:`choose_nodes`, in order (the core's ladder).
NODE_CANDIDATES = dynamics.NODE_LADDER


def _theta_measure(robot, model, domain) -> np.ndarray:
    """θ's map over each parameter's span, acting on the rows (vec N1, vec N2): (p, 2n²); for
    feeds 'MinvN' through M⁻¹ at the domain's centre (θ reads M(q)⁻¹[N1 N2])."""
    T, _ = model.theta_map.dense()
    span = np.asarray(model.upper, float) - np.asarray(model.lower, float)
    measure = T / span[:, None]
    if model.feeds == "MinvN":  # θ reads M(q)⁻¹[N1 N2]: the rows' errors through M⁻¹ at the domain's centre
        ql, qh, _, _ = domain.state_box()
        Minv = np.linalg.inv(robot.mass_matrix(0.5 * (ql + qh)))
        n = robot.n
        per = np.kron(np.eye(2), np.kron(Minv, np.eye(n)))  # vec(M⁻¹ N) = (M⁻¹ ⊗ I) vec N, row-major, per matrix
        measure = measure @ per
    return measure


def choose_nodes(robot, model, domain, *, tol: float = 1e-9, samples: int = 200,
                 seed: int = 0) -> dynamics.NodeChoice:
    """The dynamics core's node count (:func:`ctpdc.dynamics.choose_nodes`) for θ accuracy: the
    smallest m of :data:`NODE_CANDIDATES` with max_k |θ_m − θ_2m|_k / (upper_k − lower_k) ≤ ``tol``
    over ``samples`` random states of ``domain`` (seeded by ``seed``; without the extreme
    segments verify adds for its certificate, so a controller keeps the count it had).
    Returns ``(nodes, worst_error)``; raises InputError if even the largest candidate misses ``tol``.
    """
    return dynamics.choose_nodes(robot, domain, tol=tol, pilot=samples, seed=seed,
                                 measure=_theta_measure(robot, model, domain), extremes=False,
                                 what="PDCComputedTorque")


def step_nodes(robot, model, domain, *, tol: float = 1e-9, samples: int = 200,
               seed: int = 0) -> dynamics.StepNodes:
    """The node counts of a step by its segment's size (:func:`ctpdc.dynamics.choose_step_nodes`)
    in the θ measure of :func:`choose_nodes`: the domain's count (that of :func:`choose_nodes`)
    and fewer nodes for short segments, each where it keeps θ within ``tol`` × span."""
    return dynamics.choose_step_nodes(robot, domain, tol=tol, pilot=samples, seed=seed,
                                      measure=_theta_measure(robot, model, domain), what="PDCComputedTorque")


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
    nodes : fixed quadrature node count; None chooses the counts by segment size with
        :func:`step_nodes`
    node_tol, node_samples, seed : options of :func:`step_nodes` (and :func:`choose_nodes`)
    law : None (the design's law, :func:`design_law`), or "torque" / "acceleration", which must
        be the design's: an InputError otherwise. A certificate holds only for its law, and the
        gains' units are the law's (N·m per rad for the torque law, 1/s² for the acceleration
        law: M(q) between them, a factor up to 10³ on a light wrist), so running a design under
        the other law is not a weaker guarantee but a wrong controller; it is refused, not warned.

    Attributes after construction: ``nodes`` (the domain's count, used on long segments),
    ``step_nodes`` (:class:`~ctpdc.dynamics.StepNodes`: the counts by segment size; one count
    if ``nodes`` was given), ``node_error`` (worst relative θ error measured, NaN if ``nodes``
    was given), ``law``, ``spec`` (the ControllerSpec), ``rate`` (the design's control rate
    [Hz] or None). After each :meth:`torque` call: ``last_nodes`` (the count used), ``last_u`` (n,),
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
            counts = step_nodes(robot, spec.model, spec.domain, tol=node_tol, samples=node_samples, seed=seed)
        else:
            if int(nodes) != nodes or not 1 <= nodes <= 512:
                raise InputError(f"PDCComputedTorque: nodes must be an integer in [1, 512], got {nodes}")
            counts = dynamics.StepNodes((int(nodes),), (math.inf,), dynamics.segment_scale(spec.domain), math.nan)
        self.step_nodes = counts
        self.nodes = counts.counts[-1]
        self.node_error = counts.error
        self.last_nodes = self.nodes
        dyn = dynamics.dynamics_of(robot)
        self._ladder = tuple((h, dyn.fixed_rule(m)) for h, m in zip(counts.sizes, counts.counts))
        self._rule = self._ladder[-1][1]
        self._by_size = len(self._ladder) > 1
        self._inv_scale = dynamics.inverse_scale(counts.scale)
        self._size = _kernels.segment_size if _kernels is not None else _segment_size
        self._solve = _kernels.spd_solve if _kernels is not None else None
        self._layout()
        # crba in this Pinocchio fills the full matrix; symmetrize only if it does not
        M = pin.crba(robot.model, self.data, 0.5 * (robot.q_lower + robot.q_upper) + 0.1)
        self._sym = not np.allclose(np.tril(M, -1), np.triu(M, 1).T)
        if not (self._sym or M.flags.c_contiguous):  # pragma: no cover - another binding layout
            self._solve = None

    def _layout(self):
        """The work vector and the schedule on it.

        buffer = [NN (2n²) | G (2n², feeds 'MinvN') | X (5n: q, v, q_d, v_d, a_d) | 1]: the rule
        writes its sums NN = (vec N1, vec N2) (without damping, Pinocchio's storage order); for
        feeds 'MinvN' the solve writes G = −M(q)⁻¹[N1, N2 + D] (n, 2n), row-major. The schedule
        reads x = the buffer from NN ('N') or from G ('MinvN') and maps it by one product to
        r and the domain's normalized coordinates c, so that min(product, 1 − product) > 0 ⟺
        θ strictly inside the box and the state inside the domain.
        """
        n, p = self.n, self.n_theta
        rule = self._rule
        n2, ns = n * n, 2 * n * n
        ng = ns if self._minv else 0
        self._buf = np.zeros(ns + ng + 5 * n + 1)
        self._buf[-1] = 1.0
        self._NN = self._buf[:ns]
        rest = self._buf[ns:]
        self._X = rest[ng:ng + 5 * n].reshape(5, n)
        self._Xflat = self._X.reshape(-1)
        self._rows = tuple(self._X[i] for i in range(5))
        self._X4 = self._X[:4].reshape(2, 2 * n)   # the segment [[q, v], [q_d, v_d]] the rule reads
        self._X4flat = self._X4.reshape(-1)
        self._ebar = rule.delta                      # [q_d − q; v_d − v] (2n,), after each run
        self._x = rest if self._minv else self._buf
        x0 = 0 if self._minv else ns                 # where G ('MinvN') or X ('N') starts in x
        W = np.zeros((ns, len(self._x)))
        if self._minv:
            # K = [0 | −D] and the solve's N1, N2 views (storage order undone): G = M⁻¹(K − [N1 N2])
            self._K = np.zeros((1, n, 2 * n))
            self._K[0, :, n:] = -np.diag(self._damping)
            self._G = rest[:ng].reshape(1, n, 2 * n)
            N1, N2 = (self._NN[a * n2:(a + 1) * n2].reshape(1, n, n) for a in range(2))
            if rule.transposed:  # pragma: no cover - column-major storage
                N1, N2 = N1.transpose(0, 2, 1), N2.transpose(0, 2, 1)
            self._N1, self._N2 = N1, N2
            i, j = np.divmod(np.arange(n2), n)      # rows (vec G1, vec G2) of M⁻¹[N1, N2 + D] = −G
            for a in range(2):
                W[a * n2 + np.arange(n2), i * 2 * n + a * n + j] = -1.0
        else:                                        # NN[a n² + perm[t]] is stored at a n² + t
            perm = np.arange(n2).reshape(n, n).T.ravel() if rule.transposed else np.arange(n2)
            for a in range(2):
                W[a * n2 + perm, a * n2 + np.arange(n2)] = 1.0
        coords = self.domain.unit_coordinates()
        one = len(self._x) - 1
        E = np.zeros((len(coords.b), len(self._x)))
        E[:, x0 + ng:x0 + ng + 4 * n] = coords.A
        E[:, one] = coords.b
        damping = None if self._minv else self._damping  # 'MinvN': in K, before M⁻¹
        self._step = self.spec.scheduler.step(damping, StepInputs(W, one, E))
        self._M = None
        self._Dv = np.zeros(n)
        self._R = np.zeros(p + len(coords.b))       # [r; c]: the schedule and the domain's coordinates
        self._r = self._R[:p]
        self._mem = self._R                          # the gain reads r = [:p] (clipped)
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
        rule = self._rule
        if self._by_size:  # the fewest nodes that keep θ to the tolerance on a segment this short
            h = self._size(self._X4flat, self._inv_scale)
            for size, rule in self._ladder:
                if h <= size:
                    break
            self._ebar = rule.delta
            self.last_nodes = rule.nodes
        rule.sums(self._X4, self._NN)
        if self._minv:  # G = −M(q)⁻¹[N1, N2 + D], by Cholesky in C; keeps M(q) for the law
            M = self._M = pin.crba(self.model, self.data, self._rows[0]) if not self._sym else self._mass(self._rows[0])
            if self._solve is None or not self._solve(M, self._K, self._G, self._N1, self._N2):
                self._solve_numpy(M)
        low = self._step.locate(self._x, self._R)
        if low > 0.0:                                # strictly inside: no clipping
            self._last_r = self._r
            return False
        self._r_raw[:] = self._r
        self._last_r = self._r_raw
        self._step.clip(self._R)
        return bool(low < 0.0)

    def _mass(self, q) -> np.ndarray:
        """M(q) (n, n), symmetric."""
        M = pin.crba(self.model, self.data, q)
        return np.triu(M) + np.triu(M, 1).T if self._sym else M

    def _solve_numpy(self, M) -> None:
        """G = −M⁻¹[N1, N2 + D] by numpy's solve (without ctpdc._kernels, or where M(q) is not
        numerically definite)."""
        np.copyto(self._G[0], np.linalg.solve(M, self._K[0] - np.hstack([self._N1[0], self._N2[0]])))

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
        u = self._step.apply(self._mem, self._ebar, self.last_u)
        M = self._M if self._minv else self._mass(q)
        N_d = pin.nonLinearEffects(self.model, self.data, q_d, v_d)  # N(q_d, v_d) without damping
        if self._has_damping:
            N_d += np.multiply(self._damping, v_d, out=self._Dv)
        return self.law.torque(M, a_d, u, N_d, self._tau)
