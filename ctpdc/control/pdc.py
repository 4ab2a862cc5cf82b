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

This module owns the controller's step: which pieces it calls, the layout of its work vector,
and the correction of its θ to an exact factorization (below). The pieces are the cores':

- the design is validated once by :func:`ctpdc.scheduling.controller_spec`;
- the inputs are copied into the work vector with the segment size h below in one C call
  (:func:`ctpdc._kernels.step_rows`; inputs other than C-contiguous float64 (n,) vectors take the
  controller's general load, which converts them or raises InputError);
- Ñ1, Ñ2 by an m-node Gauss–Legendre rule of the dynamics core
  (:meth:`ctpdc.dynamics.FixedRule.sums`) on the segment x(s) = x + s (x_d − x), m by the
  segment's size h = max_j |x_d − x|_j / scale_j (:func:`ctpdc.dynamics.choose_step_nodes`,
  :func:`step_nodes`; chosen once at construction);
- for feeds 'MinvN', −M(q)⁻¹[Ñ1, Ñ2 + D] by one Cholesky solve of the n×n mass matrix with 2n
  right-hand sides (:func:`ctpdc._kernels.spd_solve`, into the work vector); the same M(q) then
  serves the law;
- θ, the memberships, their clipping and F(θ), by the scheduling core's
  :class:`~ctpdc.scheduling.StepSchedule`, laid out on the controller's work vector
  (:class:`~ctpdc.scheduling.StepInputs`) so that one matrix product gives the normalized
  parameters and the domain's normalized coordinates (:meth:`ctpdc.Domain.unit_coordinates`);
- the correction of θ (:class:`ExactTheta`; with :mod:`ctpdc._kernels`, the solve above, the
  schedule's product and the correction are one C call, :func:`ctpdc._kernels.exact_step`, on a
  layout validated once at construction, :func:`ctpdc._kernels.exact_plan`);
- τ from u by the inner law (:class:`~ctpdc.control.law.TorqueLaw` or
  :class:`~ctpdc.control.law.AccelerationLaw`).

**The fused step.** Those pieces' C calls acquired the buffer of every argument on every call (7
for exact_step, 6 each for affine_apply and inner_torque, 3 for rule_nodes) and had Python between
them: on Panda at 1 kHz that was 6 us of the step beside Pinocchio's 10. So where it can, the step
is two C calls around the Pinocchio calls, on a plan built once at construction
(:func:`ctpdc._kernels.step_plan`, a capsule). The plan holds, acquired once and released with it,
every buffer the step reads or writes: the work vector (the rows q, v, q_d, v_d, a_d; the rule's
sums; G), R and the corrected r, u (``last_u``) and τ; each rung of the node ladder (its size, node
states, weights and the node records, which are Pinocchio's dtau_dq, dtau_dv in each node's Data:
:attr:`ctpdc.dynamics.FixedRule.layout`); where crba leaves M(q) and nonLinearEffects N(q_d, v_d)
and N(q, v) in their Data (checked at construction to hold exactly what the calls return,
:func:`_pinocchio_memory`); the affine gain's nonzeros
(:attr:`ctpdc.scheduling.StepSchedule.sparse_gain`), the exact plan, the law's code and the
damping; and it keeps alive the Data objects whose memory it reads. A step is then

  1. :func:`ctpdc._kernels.step_load`: the inputs into the rows (as step_rows), h, the rung for h and
     its node states; −1 sends the step down the unfused path (inputs not C-contiguous float64 (n,)
     vectors, a value not finite, h ≤ :data:`EXACT_FLOOR`);
  2. the rung's computeRNEADerivatives calls, crba, nonLinearEffects(q_d, v_d) and (q, v) (Python,
     prebound: :class:`_Fused`);
  3. :func:`ctpdc._kernels.step_finish`: the rule's sums, exact_step (solve, product, correction,
     clipping), u = F(θ) ē and τ, with no buffer acquisition; NaN (M(q) not numerically definite, a
     NaN) finishes in numpy as the unfused step does (:meth:`PDCComputedTorque._declined`).

The arithmetic is the unfused pieces', in the same order: the same τ bit for bit (tests/test_step.py).
Vertex gains, dense affine gains, uncorrected models and a build without :mod:`ctpdc._kernels` keep
the unfused step.

**The correction: an exact factorization at the step.** The certificate does not need θ to
be the straight-path integral's; it needs (i) the error dynamics to be exactly the model's,
ë = [A(θ) ē]_low + u (acceleration law) or M(q) ë = [A(θ) ē]_low + u (torque law), where
[·]_low are the last n rows, at the θ the gains are scheduled on, and (ii) that θ in the box.
With r = (θ − lower)/span (p,) the model's rows are affine in r,

    [A(θ) ē]_low = C0 ē + J(ē) r,   C0 = [A_c + Σ_k lower_k G_k]_low (n, 2n),
                                    J(ē)[:, k] = span_k [G_k]_low ē (n, p),

[rad/s²] (acceleration law: the rows of ë) or [N·m] (torque law), and the dynamics ask for

    y = −Y (N(q_d, v_d) − N(q, v) + D ė),   Y = M(q)⁻¹ (feeds 'MinvN') or I (feeds 'N'),

from two RNEA calls (N without the damping D; N(q_d, v_d) is the law's own). From the
quadrature's r̃ the step takes the smallest change in r that meets (i):

    ρ = y − C0 ē − J r̃ (n,),   r = r̃ + Jᵀ λ,   (J Jᵀ) λ = ρ,

so C0 ē + J r = y: the factorization the gains are scheduled on is exact to rounding (tested: in
torque units to 1e-13 of ‖N(x_d)‖ + ‖N(x)‖; an
equation whose row of J vanishes, e.g. ē = 0 on every column a row's parameters read, is
dropped: its ρ is then rounding too). On a plain model (each G_k one entry of the lower block,
every model of :mod:`ctpdc.embedding`'s bounds) J Jᵀ is diagonal and this is the rank-one
correction [N1 N2] = [Ñ1 Ñ2] + ρ (Wē)ᵀW/(ēᵀW²ē) of each row restricted to its scheduled entries,
with W = the entries' spans; the constant entries are not touched, so the model still
represents the result.

What it proves. Let r_p be the path integral's parameters and ε = r̃ − r_p the rule's error
(span-relative). If the model represents the path integral (A(θ_p) ē = y, true of the bounds'
models up to their constant tolerance), ρ = −J ε and r − r_p = (I − P) ε, P the orthogonal
projector onto the row space of J: so ‖r − r_p‖∞ ≤ ‖r − r_p‖₂ ≤ ‖ε‖₂. The node counts are chosen
so that ‖ε‖₂ ≤ ``node_tol`` on the domain's pilot segments (:func:`step_nodes`, the Euclidean
measure), hence the corrected θ is within ``node_tol`` × span of the path integral's (a
sampled claim, like the node counts before: the pilots are not a proof over Ω). The default
:data:`STEP_TOL` = 1e-3 of the box's span is 0.10 of the smallest safety margin the bounds
searches add (0.01 of the refined span each side, :data:`ctpdc.embedding.search.DEFAULT_MARGIN`,
0.0098 of the box's span) and 0.022 of the acceleration bounds' (0.05, 0.045 of the box's span),
so the corrected θ lies in the design's box whenever the path integral's θ lies inside it by
that much: the rest of the margin is what it had for the search's misses, and the
continuous-time certificate covers every θ of the box. (Verify's sampled checks evaluate the
gains at the path integral's θ; the step's differ from them by at most that distance.) Short segments need few nodes (the m-node error is O(h^(2m))): on Panda's
1 kHz tube, 1 node up to h ≈ 0.09 and 2 nodes beyond (tests/test_step.py checks the identity
with RNEA and the distance against a 96-node reference on Panda, UR5 and RR). Segments shorter
than :data:`EXACT_FLOOR` are not corrected: there the 1-node rule's residual is below rounding
and the correction (∝ rounding / |ē|) would only amplify it. Verification and the bounds use
the exact adaptive factorization (the path integral) and are not changed by this.

A model that does not represent the dynamics at the path integral (a hand-made ConvexModel:
its defect, checked at construction on seeded domain states, above :data:`MODEL_TOL`) is not
corrected (``exact`` False): its θ is the rule's, with ``node_tol`` 1e-9 × span by default (the
fixed-count tolerance the step had before the correction).

Outside the domain θ is clipped into the box, for vertex and for affine gains (the
memberships in [0, 1], so a vertex gain stays in the convex hull of the F_j and an affine
gain at the box's nearest face), and ``out_of_domain`` is set. ``Design.gain`` and verify
do not clip affine gains; the certificate covers only θ inside the box, so outside it no
gain is certified either way, and clipping keeps the controller's gain bounded.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import pinocchio as pin

from .. import dynamics
from ..errors import InputError
from ..scheduling import StepInputs, controller_spec
from .computed_torque import Controller
from .law import inner_law
from .standin import StandInDesign, cancelling_design  # noqa: F401  (their home before; still importable here)

try:  # the step's Cholesky solve, segment size and correction in C (arithmetic only)
    from .. import _kernels
except ImportError:  # pragma: no cover - built without a C compiler: numpy
    _kernels = None


def _segment_size(X: np.ndarray, inv_scale: np.ndarray) -> float:
    """max_j |X[k + j] − X[j]| · inv_scale[j] for X = [x; x_d] (2k,): the size by which a step picks
    its nodes (ctpdc._kernels.segment_size's numpy twin)."""
    k = len(inv_scale)
    return float((np.abs(X[k:] - X[:k]) * inv_scale).max())


__all__ = ["PDCComputedTorque", "ExactTheta", "design_law", "choose_nodes", "step_nodes", "NODE_CANDIDATES",
           "STEP_TOL", "EXACT_FLOOR", "MODEL_TOL", "StandInDesign", "cancelling_design"]

#: Default ``node_tol`` of a corrected step: its θ within this × span of the path integral's
#: (a tenth of the smallest margin of the bounds searches, module docstring).
STEP_TOL = 1e-3
#: Default ``node_tol`` of an uncorrected step (a model that does not represent the dynamics).
PLAIN_TOL = 1e-9
#: Segments shorter than this (the size of :func:`ctpdc.dynamics.segment_scale`) are not corrected:
#: the 1-node rule's residual there is O(h³) relative, below rounding.
EXACT_FLOOR = 1e-8
#: A model is corrected when its rows reproduce the dynamics at the path integral's θ to this
#: (relative to max |y|) on the construction's check states.
MODEL_TOL = 1e-6
#: Domain states of that check, and the rule's nodes there (the path integral to ~1e-12 on the domains here).
_CHECK_STATES, _CHECK_NODES = 16, 32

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


def step_nodes(robot, model, domain, *, tol: float = 1e-9, samples: int = 200, seed: int = 0,
               euclidean: bool = False) -> dynamics.StepNodes:
    """The node counts of a step by its segment's size (:func:`ctpdc.dynamics.choose_step_nodes`)
    in the θ measure of :func:`choose_nodes`: for each count, the segments on which it keeps the
    θ error (over each parameter's span) within ``tol``, its largest entry or, with ``euclidean``,
    its 2-norm (what bounds a corrected step's distance to the path integral, module docstring)."""
    return dynamics.choose_step_nodes(robot, domain, tol=tol, pilot=samples, seed=seed,
                                      measure=_theta_measure(robot, model, domain), what="PDCComputedTorque",
                                      euclidean=euclidean)


class ExactTheta:
    """The correction of a step's normalized parameters to an exact factorization (module docstring).

    Built from a ConvexModel (n joints, p parameters) and the robot's damping D (n,): C0 =
    [A_c + Σ lower_k G_k]_low (n, 2n) and the nonzeros of H_k = span_k [G_k]_low (n, 2n), grouped by
    parameter and row. :meth:`apply` corrects r in numpy: C0 ē + J(ē) r = y = −Y (N_d − N + D ė)
    afterwards; :meth:`fused` packs the same for :func:`ctpdc._kernels.exact_plan` (the layout of
    :func:`ctpdc._kernels.exact_step`, the step's C path). :meth:`defect` measures how well the
    model represents given factorizations (the controller's ``exact`` test)."""

    def __init__(self, model, damping):
        n = self.n = model.n
        self.p = p = model.p
        self.damping = np.asarray(damping, float)
        lo = np.asarray(model.lower, float)
        self.span = np.asarray(model.upper, float) - lo
        G = np.asarray(model.G, float)[:, n:, :]
        self.C0 = np.ascontiguousarray(np.asarray(model.A_const, float)[n:] + np.tensordot(lo, G, axes=1))
        self.H = G * self.span[:, None, None]              # (p, n, 2n): J(ē)[:, k] = H[k] ē
        k, i, j = np.nonzero(self.H)                        # C order: by parameter, then row
        first = np.r_[True, (k[1:] != k[:-1]) | (i[1:] != i[:-1])] if len(k) else np.zeros(0, bool)
        starts = np.flatnonzero(first)
        kptr = np.searchsorted(k[starts], np.arange(p + 1))
        self._I = np.concatenate([[p, len(starts), len(k)], kptr, i[starts], np.r_[starts, len(k)], j]).astype(np.int64)
        self._F = np.concatenate([self.H[k, i, j], self.C0.ravel(), self.damping])

    def apply(self, R, raw, e, N_d, N, M=None) -> float:
        """Correct r = R[:p] at ē = ``e`` (2n,), N(q_d, v_d) = ``N_d`` and N(q, v) = ``N`` (n,) without
        damping, M(q) (n, n) for feeds 'MinvN' (None: the torque law): the corrected r into ``raw``
        (p,), and R[:p] = raw clipped into [0, 1]. Returns min(raw, 1 − raw, R[p:], 1 − R[p:]) as
        :meth:`ctpdc.scheduling.StepSchedule.locate` (> 0: θ strictly in the box and the state in
        the domain; NaN if some value is NaN). The equations are scaled by J Jᵀ's diagonal and
        solved by least squares (relative cut 1e-13: a row no parameter reads is dropped, as the C
        path's pivots do)."""
        n, p = self.n, self.p
        y = -(N_d - N + self.damping * e[n:])
        if M is not None:
            y = np.linalg.solve(M, y)
        J = self.jacobian(e)
        rho = y - self.C0 @ e - J @ R[:p]
        K = J @ J.T
        d = np.sqrt(np.diag(K))
        w = np.divide(1.0, d, out=np.zeros(n), where=d > 0)
        mu = np.linalg.lstsq(w[:, None] * K * w, w * rho, rcond=1e-13)[0]   # rows scaled, as C's pivots
        raw[:] = R[:p] + J.T @ (w * mu)
        np.clip(raw, 0.0, 1.0, out=R[:p])
        return min(float(raw.min(initial=np.inf)), 1.0 - float(raw.max(initial=-np.inf)),
                   float(R[p:].min(initial=np.inf)), 1.0 - float(R[p:].max(initial=-np.inf)))

    def fused(self, S: np.ndarray, x0: int):
        """(I, F) of :func:`ctpdc._kernels.exact_plan` for a schedule whose product is S (rows, k) on
        x = buf[x0:] (the schedule's R on the controller's work vector, StepInputs)."""
        rows, cols = np.nonzero(S)
        indptr = np.concatenate([[0], np.cumsum(np.bincount(rows, minlength=len(S)))])
        I = np.concatenate([self._I, [x0, len(S)], indptr, cols]).astype(np.int64)
        return I, np.concatenate([self._F, S[rows, cols]])

    def jacobian(self, e) -> np.ndarray:
        """J(ē) (n, p): the derivative of the model's rows in r at ē (2n,)."""
        return np.einsum("kij,j->ik", self.H, e)

    def defect(self, E, Y, Rp) -> float:
        """max over rows b of ‖C0 ē_b + J(ē_b) r_b − y_b‖∞ / max(‖y_b‖∞, tiny) for ē (B, 2n), y (B, n),
        r (B, p): 0 when the model reproduces the dynamics y at those r."""
        got = E @ self.C0.T + np.einsum("kij,bj,bk->bi", self.H, E, Rp)
        scale = np.maximum(np.abs(Y).max(axis=1), 1e-300)
        return float((np.abs(got - Y).max(axis=1) / scale).max(initial=0.0))


def _pinocchio_memory(model, data, data_x, n: int):
    """Flat views (M (n²,), N_d (n,), N (n,)) of where crba leaves M(q) in ``data`` and nonLinearEffects
    leaves N(q_d, v_d) in ``data`` and N(q, v) in ``data_x`` (the fused step reads them there), or None
    unless, after the step's sequence of calls at two seeded states, they hold exactly what the calls
    return (M read in row order: so M is exactly symmetric, as this crba writes it)."""
    views = tuple(np.asarray(x).reshape(-1, order="A") for x in (data.M, data.nle, data_x.nle))
    if not all(np.shares_memory(v, x) for v, x in zip(views, (data.M, data.nle, data_x.nle))):
        return None  # pragma: no cover - another binding layout: copies
    rng = np.random.default_rng(0)
    for _ in range(2):
        q, v, q_d, v_d = rng.uniform(-1.0, 1.0, (4, n))
        got = (pin.crba(model, data, q), pin.nonLinearEffects(model, data, q_d, v_d),
               pin.nonLinearEffects(model, data_x, q, v))
        if not all(np.array_equal(view, np.asarray(g).reshape(-1)) for view, g in zip(views, got)):
            return None  # pragma: no cover - not aliased, or M not exactly symmetric
    return views


def _represents(robot, model, domain, exact: ExactTheta, seed: int) -> bool:
    """Whether the model's rows reproduce the dynamics at the path integral's θ (defect ≤
    :data:`MODEL_TOL`) on :data:`_CHECK_STATES` seeded states of ``domain``: y = −Y(N1 e + N2 ė)
    from the :data:`_CHECK_NODES`-node rule (N2 with damping, Y = M(q)⁻¹ for feeds 'MinvN')."""
    rng = np.random.default_rng([int(seed), 7919, 2])
    Q, V, Qd, Vd = (np.ascontiguousarray(a) for a in domain.sample(_CHECK_STATES, rng))
    f = dynamics.dynamics_of(robot).factors(Q, V, Qd, Vd, _CHECK_NODES, mass=True)
    E = np.hstack([Qd - Q, Vd - V])
    n = robot.n
    Y = -(np.einsum("bij,bj->bi", f.N1, E[:, :n]) + np.einsum("bij,bj->bi", f.N2, E[:, n:]))
    if model.feeds == "MinvN":
        Y = np.linalg.solve(f.M, Y[..., None])[..., 0]
        theta = model.parameters(f.N1, f.N2, f.M)
    else:
        theta = model.parameters(f.N1, f.N2)
    Rp = (theta - np.asarray(model.lower, float)) / exact.span
    return exact.defect(E, Y, Rp) <= MODEL_TOL


def design_law(design) -> str:
    """The inner law a design's certificate is for: its ``law`` ('torque' | 'acceleration'), or for
    an object without one (stand-ins), 'acceleration' iff its model reads θ from M(q)⁻¹N1, M(q)⁻¹N2."""
    law = getattr(design, "law", None)
    if isinstance(law, str):
        return law
    model = getattr(design, "model", None)
    return "acceleration" if getattr(model, "feeds", "N") == "MinvN" else "torque"


class _Fused(NamedTuple):
    """The fused step's plan (:func:`ctpdc._kernels.step_plan`) and what its hot path calls, prebound:
    one tuple unpacked into locals (a controller's many attributes make each attribute load cost)."""

    plan: object
    load: object                   # ctpdc._kernels.step_load
    finish: object                 # ctpdc._kernels.step_finish
    rungs: tuple                   # per rung: (its derivative calls (Data, q_k, v_k), its node count)
    model: object
    data: object                   # crba and N(q_d, v_d)
    data_x: object                 # N(q, v)
    q: np.ndarray                  # the work rows q, v, q_d, v_d (n,)
    v: np.ndarray
    q_d: np.ndarray
    v_d: np.ndarray
    zero: np.ndarray
    rnea_d: object                 # pinocchio.computeRNEADerivatives
    crba: object
    nle: object                    # pinocchio.nonLinearEffects
    raw: np.ndarray                # the corrected r (p,): last_schedule
    tau: np.ndarray                # τ (n,), written by finish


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
    node_tol : the θ accuracy the counts are chosen for, × each parameter's span: for a corrected
        step (``exact``) the distance to the path integral's θ (bounded by the rule's error in
        2-norm, module docstring), default :data:`STEP_TOL`; otherwise the rule's largest error,
        default 1e-9
    node_samples, seed : options of :func:`step_nodes` (and :func:`choose_nodes`)
    law : None (the design's law, :func:`design_law`), or "torque" / "acceleration", which must
        be the design's: an InputError otherwise. A certificate holds only for its law, and the
        gains' units are the law's (N·m per rad for the torque law, 1/s² for the acceleration
        law: M(q) between them, a factor up to 10³ on a light wrist), so running a design under
        the other law is not a weaker guarantee but a wrong controller; it is refused, not warned.

    Attributes after construction: ``exact`` (True when θ is corrected to an exact factorization,
    module docstring), ``nodes`` (the count used on the longest segments),
    ``step_nodes`` (:class:`~ctpdc.dynamics.StepNodes`: the counts by segment size; one count
    if ``nodes`` was given), ``node_error`` (the pilot θ error of ``nodes`` over the domain, in
    ``node_tol``'s measure; NaN if ``nodes`` was given), ``law``, ``spec`` (the ControllerSpec), ``rate`` (the design's control rate
    [Hz] or None). After each :meth:`torque` call: ``last_nodes`` (the count used), ``last_u`` (n,),
    ``last_theta`` (p,) (unclipped), ``last_schedule`` (p,) r = (θ − lower)/span (unclipped),
    ``last_weights`` (2^p,) for vertex designs (None for affine), ``out_of_domain`` (θ outside
    the model's box or the state outside ``design.domain``). ``schedule_scale`` = (lower, span).
    """

    name = "proposed PDC-CT"

    def __init__(self, robot, design, *, nodes: int | None = None, node_tol: float | None = None,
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
        exact = ExactTheta(spec.model, self._damping)
        self.exact = _represents(robot, spec.model, spec.domain, exact, seed)
        self._exact = exact if self.exact else None
        self._data_x = robot.model.createData()   # N(q, v) for the correction (self.data holds N(q_d, v_d))
        if node_tol is None:
            node_tol = STEP_TOL if self.exact else PLAIN_TOL
        if nodes is None:
            counts = step_nodes(robot, spec.model, spec.domain, tol=node_tol, samples=node_samples, seed=seed,
                                euclidean=self.exact)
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
        self._law_in_c = _kernels is not None and (self._sym or M.flags.c_contiguous)
        # prebound calls of the hot path
        self._crba, self._nle = pin.crba, pin.nonLinearEffects
        self._locate, self._apply, self._law_torque = self._step.locate, self._step.apply, self.law.step_torque
        self._plan, self._none = None, np.zeros(0)
        if self._exact is not None and self._law_in_c and not self._rule.transposed:
            self._exact_step = _kernels.exact_step
            x0 = 2 * self.n * self.n if self._minv else 0
            self._plan = _kernels.exact_plan(*self._exact.fused(self._step.R, x0), self.n)
        self._fused = self._fuse()

    def _fuse(self):
        """The fused step's plan (:func:`ctpdc._kernels.step_plan`, module docstring), or None where the
        step keeps its unfused path: no exact plan (θ not corrected, no C, storage transposed), a
        vertex or dense affine gain, a crba that fills one triangle, or Pinocchio's results not
        readable in place (:func:`_pinocchio_memory`)."""
        sparse = self._step.sparse_gain
        memory = None if self._plan is None or self._sym or sparse is None else \
            _pinocchio_memory(self.model, self.data, self._data_x, self.n)
        if memory is None:
            return None
        n = self.n
        ladder = tuple((float(size), rule.layout.S, rule.layout.states, rule.layout.weights, rule.layout.records)
                       for size, rule in self._ladder)
        arrays = (self._buf, self._R, self._r_raw, *memory, self.last_u, self._tau, self._inv_scale,
                  self._damping, *sparse)
        xoff = 2 * n * n * (2 if self._minv else 1)     # X's place in the work vector (_layout)
        keep = (self.data, self._data_x, tuple(rule for _, rule in self._ladder))
        plan = _kernels.step_plan(self._plan, arrays, ladder, xoff, self.law.code, int(self._minv), EXACT_FLOOR, keep)
        rows = self._rows
        return _Fused(plan, _kernels.step_load, _kernels.step_finish,
                      tuple((rule.layout.calls, rule.nodes) for _, rule in self._ladder), self.model, self.data,
                      self._data_x, rows[0], rows[1], rows[2], rows[3], self._zero, pin.computeRNEADerivatives,
                      pin.crba, pin.nonLinearEffects, self._r_raw, self._tau)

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
    def _load_segment(self, q, v, q_d, v_d, a_d) -> float:
        """The inputs into the work rows (as :meth:`Controller._load`: InputError on a bad shape or a
        non-finite value) and the size h of the segment [[q, v], [q_d, v_d]] by which the step picks its
        nodes; C-contiguous float64 (n,) vectors in one C call (:func:`ctpdc._kernels.step_rows`)."""
        if self._rows_in is not None:
            h = self._rows_in(self._Xflat, q, v, q_d, v_d, a_d, self._inv_scale)
            if h is not None and h == h:
                return h
        self._load_general(q, v, q_d, v_d, a_d)      # converts, or raises InputError
        return self._size(self._X4flat, self._inv_scale)

    def _schedule(self, h: float) -> bool:
        """The clipped memberships at the buffered state with segment size ``h``, and N(q_d, v_d)
        (``_Nd``, without damping, Pinocchio's buffer); returns True if outside the domain. (Locals
        and prebound calls: this is the step's hot path.)"""
        rule, exact = self._rule, self._exact
        if self._by_size:  # the fewest nodes that keep θ to the tolerance on a segment this short
            for size, rule in self._ladder:
                if h <= size:
                    break
            self._ebar = rule.delta
            self.last_nodes = rule.nodes
        rule.sums(self._X4, self._NN)
        M, rows, R = None, self._rows, self._R
        if self._minv:  # M(q) for the solve, the correction and the law
            M = self._M = self._crba(self.model, self.data, rows[0]) if not self._sym else self._mass(rows[0])
        N_d = self._Nd = self._nle(self.model, self.data, rows[2], rows[3])
        if exact is not None and h > EXACT_FLOOR:  # θ of an exact factorization (module docstring)
            N = self._nle(self.model, self._data_x, rows[0], rows[1])
            raw = self._last_r = self._r_raw
            if self._plan is not None:  # the solve, the schedule's product and the correction in one C call
                low = self._exact_step(self._buf, R, raw, self._plan, rule.delta, N_d, N,
                                       self._none if M is None else M)
                if low == low:
                    return low < 0.0                   # R[:p] clipped
            return self._correct(rule, M, N_d, N)
        self._solve_G(M)
        low = self._locate(self._x, R)
        if low > 0.0:                                # strictly inside: no clipping
            self._last_r = self._r
            return False
        self._r_raw[:] = self._r
        self._last_r = self._r_raw
        self._step.clip(R)
        return bool(low < 0.0)

    def _correct(self, rule, M, N_d, N) -> bool:
        """θ corrected to an exact factorization in numpy (the C path declined: M(q) not numerically
        definite, a NaN, or no C) from the rule's sums in the work vector; True if outside the domain."""
        self._solve_G(M)
        self._locate(self._x, self._R)
        return self._exact.apply(self._R, self._r_raw, rule.delta, N_d, N, M) < 0.0

    def _solve_G(self, M) -> None:
        """For feeds 'MinvN': G = −M(q)⁻¹[N1, N2 + D] into the work vector, by Cholesky in C."""
        if M is not None and (self._solve is None or not self._solve(M, self._K, self._G, self._N1, self._N2)):
            self._solve_numpy(M)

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
        self._schedule(self._load_segment(q, v, q_d, v_d, self._zero))
        return self._step.gain(self._mem, out=self._Fout).copy()

    def torque(self, q, v, q_d, v_d, a_d) -> np.ndarray:
        """τ (n,) [N·m|N] by the design's law: τ = M(q) a_d − F(θ) ē + N(q_d, v_d) (torque law) or
        τ = M(q)(a_d − F(θ) ē) + N(q_d, v_d) (acceleration law)."""
        fused = self._fused
        if fused is not None:  # the fused step (module docstring): C, the rung's Pinocchio calls, C
            plan, load, finish, rungs, model, data, data_x, xq, xv, xq_d, xv_d, zero, rnea_d, crba, nle, raw, tau = fused
            k = load(plan, q, v, q_d, v_d, a_d)
            if k >= 0:
                calls, self.last_nodes = rungs[k]
                for data_k, q_k, v_k in calls:
                    rnea_d(model, data_k, q_k, v_k, zero)
                M = crba(model, data, xq)
                N_d = nle(model, data, xq_d, xv_d)
                N = nle(model, data_x, xq, xv)
                low = finish(plan, k)
                self._last_r = raw
                if low == low:
                    self.out_of_domain = low < 0.0
                    return tau
                return self._declined(k, M, N_d, N)
        self.out_of_domain = self._schedule(self._load_segment(q, v, q_d, v_d, a_d))
        return self._law_step()

    def _declined(self, k: int, M, N_d, N) -> np.ndarray:
        """The rest of a fused step whose last C call declined (M(q) not numerically definite, a NaN),
        from the rule's sums it wrote, as the unfused step does."""
        rule = self._ladder[k][1]
        self._ebar, self._Nd = rule.delta, N_d
        if self._minv:
            self._M = M
        self.out_of_domain = self._correct(rule, M if self._minv else None, N_d, N)
        return self._law_step()

    def _law_step(self) -> np.ndarray:
        """τ from the step's clipped r: u = F(θ) ē, then the inner law."""
        u = self._apply(self._mem, self._ebar, self.last_u)
        M = self._M if self._minv else self._mass(self._rows[0])
        if self._law_in_c:                           # the schedule's N(q_d, v_d); the law adds D v_d
            return self._law_torque(M, self._Xflat, u, self._Nd, self._damping, self._tau)
        N_d = self._Nd
        if self._has_damping:
            N_d += np.multiply(self._damping, self._rows[3], out=self._Dv)
        return self.law.torque(M, self._rows[4], u, N_d, self._tau)
