"""verify's check of an ultimate bound (issue #18) on the true loop, with sampled parameters as well as states.

A design for uncertain inertial parameters (:class:`~ctpdc.synthesis.design.UltimateBound`) claims,
for V = ēᵀ P ē (e = q_d − q, ē = [e; ė]), every state of the domain with θ in the model's box and
every parameter π of its :class:`~ctpdc.embedding.payload.ParameterSet`,

    V̇ ≤ −2α (V − V∞)          (so V̇ < 0 wherever V > V∞),

which it derives from bounds on the disturbance's terms (:mod:`ctpdc.embedding.payload`):
|d_i| ≤ d̄_i and ‖W (G − I) W⁻¹‖₂ ≤ δ. This module checks both on the true plant. With the
nominal model (M0, N0) in the law τ = M0(q)(a_d − F(θ) ē) + N0(q_d, v_d) and the true plant
M_t = M0 + ΔM, N_t = N0 + ΔN, the error's acceleration is exactly (:func:`true_error_acceleration`)

    ë = M_t(q)⁻¹ (M0(q) z + ΔM(q) a_d + ΔN(q, v)),    z = F(θ) ē − M0(q)⁻¹ [N1 N2] ē,

(z the nominal loop's velocity rows, N1, N2 the nominal factorization), so
V̇ = 2 ēᵀ P [ė; ë]; d = M_t⁻¹(ΔM a_d + ΔN) and G − I = M_t⁻¹ M0 − I. ΔM and ΔN come from the
plant of the parameter point (:func:`~ctpdc.embedding.payload.true_plant`: body i's ten parameters
scaled by s_i, the payload a point mass in its link's frame; the drives' armature and damping are the
nominal ones and cancel in the differences).

Sampling (seeded ``default_rng([seed, 18])``), for each of ``points`` points of the parameter box
(:meth:`~ctpdc.embedding.payload.ParameterSet.sample` with its corners: the all-low and all-high
corners, random corners, uniform points): two thirds of ``states``
shared by every point, half uniform over Ω and half on the shell V∞ ≤ V ≤ 2 V∞ around a desired
state of Ω (ē = √(s V∞) L⁻ᵀ u, u on the unit sphere, P = L Lᵀ), where the claim is tight; and a
third adversarial: at (q, v) of Ω with the disturbance d that point makes there, ē maximizes the
frozen claim 2ēᵀP(A_t ē + B d) over an ellipsoid ēᵀPē = s V∞ (the trust-region subproblem, solved
exactly), and q_d = q + e, v_d = v + ė; states outside Ω are dropped. a_d lies in the
domain's desired-acceleration box (at its corners half the time: d is affine in a_d). On a path
tube (:attr:`~ctpdc.embedding.Domain.is_path`) the desired signals, a_d with them, are drawn on the
path, and the adversarial state moves to q = q_d − e, v = v_d − ė instead. States
whose θ leaves the model's box are not the certificate's (the main verification counts them) and
are skipped here.

Parameter points have the coordinates θ_π = (m, c_x, c_y, c_z, s_1 … s_n) (4 + n,) of
:mod:`ctpdc.embedding.payload`: the payload's mass [kg], its centre of mass in its link's frame [m]
and one scale per joint's body.

This module owns :func:`check_bound`, :func:`true_error_acceleration` and :func:`within`; the result is
:class:`~ctpdc.verification.report.BoundCheck`.
"""

from __future__ import annotations

import numpy as np

from ..dynamics import Dynamics, dynamics_of
from ..embedding.payload import ParameterSet, true_plant
from .loop import ClosedLoops
from .report import BoundCheck, State

__all__ = ["check_bound", "true_error_acceleration", "within", "BOUND_STATES", "PARAMETER_POINTS", "SHELL"]

#: States of the bound check (half uniform over Ω, half on the shell), each with every parameter point.
BOUND_STATES = 4000
#: Parameter points of the bound check.
PARAMETER_POINTS = 8
#: The shell's range of V / V∞.
SHELL = (1.0, 2.0)


def within(inner: ParameterSet, outer: ParameterSet, n: int) -> bool:
    """Whether every parameter of ``inner`` is one of ``outer`` (boxes compared; the same payload link)."""
    if inner.payload is not None and (outer.payload is None or inner.payload.link != outer.payload.link):
        return False
    (li, hi), (lo, ho) = inner.box(n), outer.box(n)
    return bool(np.all(li >= lo - 1e-12) and np.all(hi <= ho + 1e-12))


def true_error_acceleration(M0, z, dM, dN, a_d) -> np.ndarray:
    """ë (B, n) of the true loop: M_t⁻¹ (M0 z + ΔM a_d + ΔN), M_t = M0 + ΔM (module docstring);
    M0, dM (B, n, n), z, dN, a_d (B, n)."""
    rhs = np.einsum("bij,bj->bi", M0, z) + np.einsum("bij,bj->bi", dM, a_d) + dN
    return np.linalg.solve(M0 + dM, rhs[..., None])[..., 0]


def _states(loops: ClosedLoops, level: float, count: int, rng: np.random.Generator, accelerations):
    """((Q, V, Qd, Vd) (B, n) each, a_d (B, n)): half uniform over Ω, half on the shell (module
    docstring); a_d by :func:`_accelerations`, or on a path tube the path's at each state's time."""
    dom, n = loops.spec.domain, loops.n
    half = count // 2
    path = dom.is_path
    uniform = dom.sample(count - half, rng, accelerations=path)
    q, v, qd, vd, *ad = dom.sample(half, rng, accelerations=path)
    u = rng.standard_normal((half, 2 * n))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    s = rng.uniform(*SHELL, (half, 1))
    eb = np.sqrt(s * level) * np.linalg.solve(loops.L.T, u.T).T   # ēᵀPē = s V∞
    q, v = qd - eb[:, :n], vd - eb[:, n:]
    keep = dom.contains(q, v, qd, vd)
    out = tuple(np.ascontiguousarray(np.concatenate([a, b[keep]])) for a, b in zip(uniform, (q, v, qd, vd, *ad)))
    if path:
        return out[:4], out[4]
    return out, _accelerations(accelerations, len(out[0]), n, rng)


def _accelerations(bounds, B: int, n: int, rng: np.random.Generator) -> np.ndarray:
    """a_d (B, n) in the box ``bounds`` (lo, hi): its corners for half the rows (d is affine in a_d)."""
    if bounds is None:
        return np.zeros((B, n))
    lo, hi = (np.broadcast_to(np.asarray(x, float), (n,)) for x in bounds)
    a = lo + rng.random((B, n)) * (hi - lo)
    corner = rng.random(B) < 0.5
    a[corner] = np.where(rng.random((int(corner.sum()), n)) < 0.5, lo, hi)
    return a


class _Worst:
    """The largest value seen and where: (value, state row (4n,), parameter point, a_d)."""

    def __init__(self):
        self.value, self.row, self.theta, self.a = -np.inf, None, None, None

    def update(self, values, rows, theta, A):
        i = int(np.argmax(values)) if len(values) else 0
        if len(values) and (values[i] > self.value or self.row is None):  # the first batch's state, even at −inf
            self.value, self.row, self.theta, self.a = float(values[i]), rows[i].copy(), theta, A[i].copy()


def check_bound(loops: ClosedLoops, robot, ultimate, *, parameters: ParameterSet | None = None,
                states: int = BOUND_STATES, points: int = PARAMETER_POINTS, seed: int = 0, nodes: int = 8,
                accelerations=None) -> BoundCheck:
    """Check a design's ultimate bound (``ultimate``, :class:`~ctpdc.synthesis.design.UltimateBound`) on the
    true loop (module docstring) for ``parameters`` (default the design's own set; a wider set tests
    what the design does not claim). ``accelerations``: (lo, hi) (n,) each, the desired accelerations'
    box [rad/s²] (None: a_d = 0); not used on a path tube, whose a_d is the path's. ``nodes``: the Gauss–Legendre rule of N1, N2."""
    n = loops.n
    ps = ultimate.parameters if parameters is None else parameters
    rng = np.random.default_rng([int(seed), 18])
    common, A_common = _states(loops, ultimate.level, int(states) - int(states) // 3, rng, accelerations)
    theta = ps.sample(n, int(points), rng, corners=True)
    nominal = dynamics_of(robot)
    M0r, tau0 = nominal.rigid(*common[:2], A_common)
    ctx = _Context(loops, robot, ultimate, nodes)
    worst, premise = _Worst(), _Worst()
    counts = np.zeros(4, dtype=np.int64)      # violations, not decreasing, disturbance outside, θ outside
    total = 0
    for th in theta:
        plant = dynamics_of(true_plant(robot, ps, th))
        Mk, tauk = plant.rigid(*common[:2], A_common)
        parts = [(common, A_common, Mk - M0r, tauk - tau0)]
        hard = _adversarial(loops, ultimate.level, int(states) // 3, accelerations, rng, nominal, plant, int(nodes),
                            robot)
        if hard is not None:
            parts.append(hard)
        for X, A, dM, dN_a in parts:
            total += len(X[0])
            counts += ctx.evaluate(X, A, dM, dN_a, th, worst, premise)
    row = lambda w: State.of_row(w.row)  # noqa: E731
    checked = total // len(theta)
    return BoundCheck(alpha=loops.alpha, level=float(ultimate.level), worst=worst.value, worst_state=row(worst),
                      worst_parameters=tuple(float(x) for x in worst.theta),
                      worst_acceleration=tuple(float(x) for x in worst.a), violations=int(counts[0]),
                      not_decreasing=int(counts[1]), disturbance_outside=int(counts[2]),
                      disturbance_excess=premise.value, disturbance_state=row(premise),
                      disturbance_parameters=tuple(float(x) for x in premise.theta),
                      states=checked, points=len(theta), theta_outside=int(counts[3]) // len(theta),
                      parameters=_describe(ps), within_design=within(ps, ultimate.parameters, n))


def _errors(nominal: Dynamics, plant: Dynamics, q, v, A):
    """(M0 (B, n, n), ΔM (B, n, n), ΔM a_d + ΔN (B, n)) at states (q, v) and a_d = A (B, n) each: the plant's
    rigid-body terms less the nominal's (the armature cancels)."""
    M0r, tau0 = nominal.rigid(q, v, A)
    Mk, tauk = plant.rigid(q, v, A)
    return M0r, Mk - M0r, tauk - tau0


def _sphere_maximizer(H: np.ndarray, b: np.ndarray, r: np.ndarray) -> np.ndarray:
    """argmax of yᵀ H y + 2 bᵀ y over |y| = r, batched (H (B, m, m) symmetric, b (B, m), r (B,)): the
    trust-region subproblem's boundary solution y = (λI − H)⁻¹ b with λ ≥ λ_max(H) and |y| = r, by
    bisection on the secular equation Σ c_j²/(λ − h_j)² = r² (c = Uᵀ b, H = U diag(h) Uᵀ). Where b is
    orthogonal to H's top eigenvector (the hard case) the result is short of r: still a search point."""
    h, U = np.linalg.eigh(H)
    c = np.einsum("bji,bj->bi", U, b)
    top = h[:, -1]
    lo, hi = top.copy(), top + np.linalg.norm(b, axis=1) / r + 1e-300
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        with np.errstate(divide="ignore", invalid="ignore"):
            long = np.sum((c / (mid[:, None] - h)) ** 2, axis=1) > r ** 2
        lo, hi = np.where(long, mid, lo), np.where(long, hi, mid)
    with np.errstate(divide="ignore", invalid="ignore"):
        y = np.einsum("bij,bj->bi", U, np.nan_to_num(c / (hi[:, None] - h)))
    return y


def _adversarial(loops: ClosedLoops, level: float, count: int, accelerations, rng, nominal: Dynamics,
                 plant: Dynamics, nodes: int, robot):
    """States where the claim is hardest for one parameter point (module docstring): (q, v) of Ω and a_d
    drawn, d and G at them; ē the maximizer over the ellipsoid ēᵀPē = s V∞ (s log-uniform in [1/4, 4])
    of the frozen claim 2ēᵀP(A_t ē + B d) with A_t = [[0, I], [G X]] the true loop's matrix at
    (q, v, q, v) (:func:`_sphere_maximizer`); then q_d = q + e, v_d = v + ė, so that d is exact at the
    state. On a path tube (q_d, v_d, a_d) are drawn on the path instead and kept, and the state moves:
    q = q_d − e, v = v_d − ė, with ΔM, ΔN recomputed there. Kept where the state lies in Ω.
    Returns ((Q, V, Qd, Vd), A, ΔM, ΔM a_d + ΔN) or None."""
    if count < 1:
        return None
    n, dom, P = loops.n, loops.spec.domain, loops.P
    if dom.is_path:
        q, v, qd, vd, A = dom.sample(count, rng, accelerations=True)
    else:
        q, v, _, _ = dom.sample(count, rng)
        A = _accelerations(accelerations, count, n, rng)
    M0r, dM, dN_a = _errors(nominal, plant, q, v, A)
    Mt = M0r + dM                                             # Pinocchio's crba has the armature
    d = np.linalg.solve(Mt, dN_a[..., None])[..., 0]
    f = loops.factors(robot, q, v, q.copy(), v.copy(), nodes)
    X = loops.blocks(f, model=False).true                     # (B, n, 2n) at ē = 0
    At = np.zeros((count, 2 * n, 2 * n))
    At[:, :n, n:] = np.eye(n)
    At[:, n:, :] = np.linalg.solve(Mt, f.M) @ X               # G X
    PA = P @ At
    L, Li = loops.L, loops.Linv
    H = Li @ (PA + np.swapaxes(PA, 1, 2)) @ Li.T              # in y = Lᵀ ē
    bvec = (Li @ P[:, n:] @ d[..., None])[..., 0]
    r = np.sqrt(level * np.exp(rng.uniform(np.log(0.25), np.log(4.0), count)))
    E = np.linalg.solve(L.T, _sphere_maximizer(H, bvec, r).T).T
    if dom.is_path:
        ql, qh, vl, vh = dom.state_box()
        q, v = np.clip(qd - E[:, :n], ql, qh), np.clip(vd - E[:, n:], vl, vh)
        _, dM, dN_a = _errors(nominal, plant, q, v, A)
    else:
        qd, vd = q + E[:, :n], v + E[:, n:]
    keep = dom.contains(q, v, qd, vd)
    if not keep.any():
        return None
    states = tuple(np.ascontiguousarray(a[keep]) for a in (q, v, qd, vd))
    return states, A[keep], dM[keep], dN_a[keep]


class _Context:
    """What every evaluation of the bound check shares: the loops, P, α, V∞ and the disturbance's bounds."""

    def __init__(self, loops: ClosedLoops, robot, ultimate, nodes: int):
        self.loops, self.robot, self.nodes = loops, robot, int(nodes)
        self.level = float(ultimate.level)
        dist = ultimate.disturbance
        self.W = np.asarray(dist.weight, float)
        self.Wi = np.linalg.inv(self.W)
        self.d_bar, self.delta = np.asarray(dist.d_bar, float), float(dist.delta)

    def evaluate(self, X, A, dM, dN_a, theta, worst: _Worst, premise: _Worst) -> np.ndarray:
        """Check the states X = (Q, V, Qd, Vd) with a_d = A and the parameter point ``theta`` (ΔM,
        ΔM a_d + ΔN given); update the worst values; returns the counts (violations, not decreasing,
        disturbance outside, θ outside)."""
        loops, n = self.loops, self.loops.n
        Q, V, Qd, Vd = X
        f = loops.factors(self.robot, Q, V, Qd, Vd, self.nodes)
        blocks = loops.blocks(f, model=False)
        inside = blocks.at.excess <= 0.0
        E = np.concatenate([Qd - Q, Vd - V], axis=1)                # ē (B, 2n)
        z = np.einsum("bij,bj->bi", blocks.true, E)
        P, alpha, level = loops.P, loops.alpha, self.level
        Vl = np.einsum("bi,ij,bj->b", E, P, E)
        dN = dN_a - np.einsum("bij,bj->bi", dM, A)
        edd = true_error_acceleration(f.M, z, dM, dN, A)
        Vdot = 2.0 * np.einsum("bi,ij,bj->b", E, P, np.concatenate([E[:, n:], edd], axis=1))
        claim = (Vdot + 2.0 * alpha * (Vl - level)) / (2.0 * alpha * level)   # ≤ 0 claimed (units of 2αV∞)
        claim[~inside] = -np.inf
        rows = np.concatenate([Q, V, Qd, Vd], axis=1)
        worst.update(claim, rows, theta, A)
        Mt = f.M + dM
        d = np.linalg.solve(Mt, dN_a[..., None])[..., 0]
        GI = np.linalg.solve(Mt, f.M) - np.eye(n)
        norm = np.linalg.norm(self.W @ GI @ self.Wi, 2, axis=(1, 2))
        with np.errstate(divide="ignore", invalid="ignore"):
            over_d = np.max(np.where(np.abs(d) > 0, np.abs(d) / self.d_bar - 1.0, -1.0), axis=1)
            over_g = np.where(norm > 0, norm / self.delta - 1.0, -1.0)
        excess = np.where(inside, np.maximum(over_d, over_g), -np.inf)
        premise.update(excess, rows, theta, A)
        return np.array([np.count_nonzero(claim > 0.0), np.count_nonzero(inside & (Vl > level) & ~(Vdot < 0.0)),
                         np.count_nonzero(excess > 0.0), np.count_nonzero(~inside)])


def _describe(ps: ParameterSet) -> str:
    from ..synthesis.design import parameters_text  # lazy: verification reads designs, not the reverse
    return parameters_text(ps)
