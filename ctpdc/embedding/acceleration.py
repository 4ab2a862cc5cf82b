"""Validated bounds of the acceleration law's scheduled entries, −M(q)⁻¹N1 and −M(q)⁻¹N2 (DESIGN.md §9).

With the law τ = M(q)(a_d − F ē) + N(q_d, v_d) the error loop is exactly

    d/dt ē = (A(θ) + B F) ē,   A = [[0, I], [−M(q)⁻¹N1, −M(q)⁻¹N2]],   B = [0; I],

(sign convention e = q_d − q), so θ are the entries of −M⁻¹N1 [1/s²] and −M⁻¹N2 [1/s] that
vary over Ω. Unlike the entries of N1, N2 (whose range over a box is the Jacobians' range
over the (q, v) box, DESIGN.md §5), M(q)⁻¹ is taken at q and N1, N2 along the segment to
(q_d, v_d), so the range is searched over Ω itself: 4n dimensions, parametrized by the unit
cube u ∈ [0, 1]^{4n} → (q, v, q_d, v_d) as :meth:`~ctpdc.embedding.Domain.sample` maps
uniform numbers (box: each coordinate over its interval; tube: q_d, v_d over the desired
range, then q, v over the error box around them, cut by the state box).

The search, for every entry at once (the steps of :mod:`.bounds`, in 4n dimensions):

1. sampling: ``samples`` points of a scrambled, seeded Sobol sequence in the unit cube
   (:func:`~ctpdc.embedding.bounds.sobol_points`), N1, N2 by the fixed Gauss–Legendre rule
   of :func:`~ctpdc.dynamics.choose_nodes` and M(q) from the dynamics core
   (:meth:`~ctpdc.dynamics.Dynamics.factors`, damping included in N2 before M⁻¹);
2. refinement: bounded local optimization (L-BFGS-B, forward-difference gradients, each
   gradient one batch of 4n + 1 states) of each entry's min and max from its most extreme
   sample; every state evaluated lies in Ω, so every entry's extremes are updated from all
   of them and the refined bounds are attained values (inner bounds of the true range);
3. an explicit safety margin, a fraction of each entry's span added on both sides
   (:data:`DEFAULT_MARGIN`, larger than the N-bounds' because the search is in 4n dimensions);
4. validation on fresh held-out Sobol samples (another seed stream), counting samples
   outside the final and the refined bounds.

Entries whose span is at most ``const_tol`` times the largest magnitude of their matrix (at
least 1) are constant and not scheduled. The result is a :class:`AccelerationBounds` (a
:class:`~ctpdc.embedding.SectorBounds` whose model reads θ from M⁻¹N1, M⁻¹N2: ``feeds``
'MinvN').
"""

from __future__ import annotations

import contextlib
import time
from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize

from ..dynamics import choose_nodes, dynamics_of
from ..errors import InputError
from .bounds import SectorBounds, check_search_options, sobol_points
from .convex import ConvexModel
from .domain import Domain

__all__ = ["AccelerationBounds", "acceleration_bounds", "acceleration_matrices", "domain_states",
           "DEFAULT_MARGIN", "DEFAULT_SAMPLES"]

#: Default safety margin, as a fraction of each entry's span, added on both sides.
DEFAULT_MARGIN = 0.05
#: Default Sobol samples of Ω (and held-out samples).
DEFAULT_SAMPLES = 20_000
#: States per call of the dynamics core while sampling.
_BLOCK = 4096
#: Forward-difference step of the refinement, in unit-cube coordinates.
_STEP = 1e-6


@dataclass(frozen=True, eq=False)
class AccelerationBounds(SectorBounds):
    """Sector bounds of the scheduled entries z_k = −(M(q)⁻¹N{m})[i, j] over Ω (units 1/s² for
    N1's, 1/s for N2's; 1/s² and 1/s per m for prismatic joints), from the 4n-dimensional search
    of this module. The fields are :class:`~ctpdc.embedding.SectorBounds`' (``reduction`` is
    None), plus ``nodes`` (the Gauss–Legendre rule of N1, N2) and ``feeds`` = 'MinvN'."""

    nodes: int = 0
    feeds: str = "MinvN"

    def convex_model(self) -> ConvexModel:
        """The plain model: θ = the scheduled entries of −M⁻¹N1, −M⁻¹N2, constants in A_const."""
        return ConvexModel.from_entries(self.n, self.entries, self.lower, self.upper, self.constants(),
                                        feeds="MinvN")

    def to_dict(self) -> dict:
        d = super().to_dict()
        d.update(nodes=int(self.nodes), feeds=self.feeds)
        return d


def domain_states(domain: Domain, U: np.ndarray):
    """(Q, V, Qd, Vd), each (B, n) C-contiguous, from unit-cube points U (B, 4n) laid out
    [u_q, u_v, u_qd, u_vd] (module docstring); uniform U gives :meth:`Domain.sample`'s law."""
    n = domain.n
    U = np.asarray(U, float)
    uq, uv, uqd, uvd = U[:, :n], U[:, n:2 * n], U[:, 2 * n:3 * n], U[:, 3 * n:]
    if not domain.is_tube:
        ql, qh, vl, vh = domain.q_lower, domain.q_upper, domain.v_lower, domain.v_upper
        Q, Qd = ql + uq * (qh - ql), ql + uqd * (qh - ql)
        V, Vd = vl + uv * (vh - vl), vl + uvd * (vh - vl)
    else:
        Qd = domain.qd_lower + uqd * (domain.qd_upper - domain.qd_lower)
        Vd = domain.vd_lower + uvd * (domain.vd_upper - domain.vd_lower)
        ql, qh, vl, vh = domain.state_box()
        lo_q, hi_q = np.maximum(ql, Qd - domain.e_max), np.minimum(qh, Qd + domain.e_max)
        lo_v, hi_v = np.maximum(vl, Vd - domain.edot_max), np.minimum(vh, Vd + domain.edot_max)
        Q, V = lo_q + uq * (hi_q - lo_q), lo_v + uv * (hi_v - lo_v)
    return tuple(np.ascontiguousarray(x) for x in (Q, V, Qd, Vd))


def acceleration_matrices(robot, Q, V, Qd, Vd, nodes: int) -> np.ndarray:
    """M(q)⁻¹N1, M(q)⁻¹N2 at B state pairs (B, n) each, by the fixed ``nodes``-point rule:
    (B, 2, n, n) [1/s², 1/s] (damping included in N2)."""
    f = dynamics_of(robot).factors(Q, V, Qd, Vd, int(nodes), mass=True)
    return np.linalg.solve(f.M[:, None], f.N)


def _entries_at(robot, domain, U, nodes) -> np.ndarray:
    """z = −vec(M⁻¹N1, M⁻¹N2) at unit-cube points U (B, 4n): (B, 2n²), in blocks."""
    n = domain.n
    out = np.empty((len(U), 2 * n * n))
    for b0 in range(0, len(U), _BLOCK):
        blk = domain_states(domain, U[b0:b0 + _BLOCK])
        out[b0:b0 + len(blk[0])] = -acceleration_matrices(robot, *blk, nodes).reshape(len(blk[0]), -1)
    return out


class _Extremes:
    """Running min/max of every entry over all states evaluated, and the points attaining them."""

    def __init__(self, Z, U):
        i0, i1 = Z.argmin(0), Z.argmax(0)
        ar = np.arange(Z.shape[1])
        self.lo, self.hi = Z[i0, ar].copy(), Z[i1, ar].copy()
        self.u_lo, self.u_hi = U[i0].copy(), U[i1].copy()

    def update(self, Z, U):
        i0, i1 = Z.argmin(0), Z.argmax(0)
        ar = np.arange(Z.shape[1])
        for vals, idx, best, at, better in ((Z[i0, ar], i0, self.lo, self.u_lo, np.less),
                                            (Z[i1, ar], i1, self.hi, self.u_hi, np.greater)):
            u = better(vals, best)
            best[u] = vals[u]
            at[u] = U[idx[u]]


def _refine(robot, domain, nodes, ext: _Extremes, sched, maxiter: int) -> int:
    """L-BFGS-B on each scheduled entry's min and max from its extreme point; updates ``ext``
    with every state evaluated. Returns the number of states evaluated."""
    d = 4 * domain.n
    count = [0]
    span = np.maximum(ext.hi - ext.lo, 1e-300)

    def batch(u):
        # u and u + h e_i (or u − h e_i at the upper face): forward differences, one batch
        h = np.where(u + _STEP <= 1.0, _STEP, -_STEP)
        U = np.vstack([u, u + np.diag(h)])
        Z = _entries_at(robot, domain, U, nodes)
        ext.update(Z, U)
        count[0] += len(U)
        return Z, h

    for k in sched:
        for sign in (1.0, -1.0):
            u0 = (ext.u_lo if sign > 0 else ext.u_hi)[k].copy()

            def fun(u, k=k, sign=sign):
                Z, h = batch(np.clip(u, 0.0, 1.0))
                g = (Z[1:, k] - Z[0, k]) / h
                return sign * Z[0, k] / span[k], sign * g / span[k]

            minimize(fun, u0, jac=True, method="L-BFGS-B", bounds=[(0.0, 1.0)] * d,
                     options={"maxiter": maxiter, "ftol": 1e-10, "gtol": 1e-8})
    return count[0]


def _names(entries) -> tuple:
    return tuple(f"-MinvN{m + 1}[{i},{j}]" for m, i, j in entries)


def acceleration_bounds(robot, domain: Domain, *, samples: int = DEFAULT_SAMPLES, seed: int = 0,
                        margin: float = DEFAULT_MARGIN, refine: bool = True, refine_iterations: int = 30,
                        validate: int = DEFAULT_SAMPLES, nodes: int | None = None,
                        const_tol: float = 1e-9) -> AccelerationBounds:
    """Validated bounds of every non-constant entry of −M(q)⁻¹N1, −M(q)⁻¹N2 over ``domain``.

    Parameters
    ----------
    robot : Robot
    domain : Domain                  box or tube; the search covers Ω itself (4n dimensions)
    samples : int                    Sobol points of Ω (stream 0 of ``seed``)
    seed : int                       seeds sampling (stream 0) and validation (stream 1)
    margin : float                   safety margin, fraction of each span added on both sides (0 allowed)
    refine : bool                    local optimization from each entry's extreme samples
    refine_iterations : int          L-BFGS-B iterations per bound (each: one batch of 4n + 1 states)
    validate : int                   held-out samples counted against the bounds (0 skips)
    nodes : int | None               Gauss–Legendre nodes of N1, N2 (None: :func:`~ctpdc.dynamics.choose_nodes`)
    const_tol : float                an entry is constant when its span ≤ const_tol × max(1, the largest
                                     |entry| of its matrix)

    Returns an :class:`AccelerationBounds`; ``.convex_model()`` is the model with feeds 'MinvN'.
    """
    check_search_options(samples, seed, margin, validate, const_tol)
    if isinstance(refine_iterations, bool) or not isinstance(refine_iterations, (int, np.integer)) \
            or refine_iterations < 1:
        raise InputError(f"refine_iterations must be a positive integer, got {refine_iterations!r}")
    if not isinstance(domain, Domain):
        raise InputError(f"domain must be a ctpdc.Domain, got {type(domain).__name__}")
    if domain.n != robot.n:
        raise InputError(f"domain has {domain.n} joints but robot {robot.name!r} has {robot.n}")
    try:  # L-BFGS-B's tiny BLAS calls are ~25x slower with a threaded BLAS on a busy machine (bounds.py)
        from threadpoolctl import threadpool_limits
        limit = threadpool_limits(1)
    except ImportError:  # pragma: no cover
        limit = contextlib.nullcontext()
    with limit:
        return _search(robot, domain, samples, seed, margin, refine, refine_iterations, validate, nodes, const_tol)


def _search(robot, domain, samples, seed, margin, refine, refine_iterations, validate, nodes, const_tol):
    n, nn = robot.n, robot.n ** 2
    t0 = time.perf_counter()
    m = int(nodes) if nodes is not None else choose_nodes(robot, domain, seed=seed, what="acceleration bounds").nodes
    cube0, cube1 = np.zeros(4 * n), np.ones(4 * n)
    U = sobol_points(cube0, cube1, _stream(seed, 0), 0, samples)
    Z = _entries_at(robot, domain, U, m)
    ext = _Extremes(Z, U)
    s_lo, s_hi = ext.lo.copy(), ext.hi.copy()
    scale = np.repeat([max(1.0, np.abs(np.r_[s_lo[:nn], s_hi[:nn]]).max()),
                       max(1.0, np.abs(np.r_[s_lo[nn:], s_hi[nn:]]).max())], nn)
    sched = np.flatnonzero(s_hi - s_lo > const_tol * scale)
    const = np.setdiff1d(np.arange(2 * nn), sched)
    t_sample = time.perf_counter() - t0
    evals = _refine(robot, domain, m, ext, sched, refine_iterations) if refine and len(sched) else 0
    t_refine = time.perf_counter() - t0 - t_sample
    r_lo, r_hi = ext.lo[sched], ext.hi[sched]
    span = r_hi - r_lo
    lower, upper = r_lo - margin * span, r_hi + margin * span
    widening = ((s_lo[sched] - r_lo) + (r_hi - s_hi[sched])) / span if len(sched) else np.zeros(0)
    c_values = 0.5 * (s_lo + s_hi)[const] + 0.0  # no −0
    outside = outside_ref = 0
    excess = dev = 0.0
    if validate:
        Zv = _entries_at(robot, domain, sobol_points(cube0, cube1, _stream(seed, 1), 0, validate), m)
        zs = Zv[:, sched]
        outside = int(np.count_nonzero(np.any((zs < lower) | (zs > upper), axis=1)))
        outside_ref = int(np.count_nonzero(np.any((zs < r_lo) | (zs > r_hi), axis=1)))
        if len(sched):
            excess = float(max(0.0, np.max(np.maximum(r_lo - zs.min(0), zs.max(0) - r_hi) / span)))
        if len(const):
            dev = float(np.abs(Zv[:, const] - c_values).max())
    t_total = time.perf_counter() - t0
    to_entry = lambda k: (k // nn, (k % nn) // n, k % n)  # noqa: E731
    entries = np.array([to_entry(k) for k in sched], dtype=int).reshape(-1, 3)
    return AccelerationBounds(
        n=n, names=_names(entries), entries=entries, lower=lower, upper=upper,
        sampled_lower=s_lo[sched], sampled_upper=s_hi[sched], refined_lower=r_lo, refined_upper=r_hi,
        margin=float(margin), const_entries=np.array([to_entry(k) for k in const], dtype=int).reshape(-1, 3),
        const_values=c_values, samples=int(samples), validate=int(validate), seed=int(seed),
        validation_outside=outside, validation_outside_refined=outside_ref, validation_excess=excess,
        const_max_deviation=dev, widening=widening,
        widening_median=float(np.median(widening)) if len(widening) else 0.0,
        widening_max=float(np.max(widening)) if len(widening) else 0.0, refine_evaluations=int(evals),
        timings={"sample_s": t_sample, "refine_s": t_refine, "validate_s": t_total - t_sample - t_refine,
                 "total_s": t_total},
        domain=domain, robot_name=robot.name, reduction=None, nodes=m)


def _stream(seed: int, stream: int) -> int:
    """The seed of stream ``stream`` of ``seed`` (independent Sobol scramblings)."""
    return int(np.random.SeedSequence([int(seed), 7, stream]).generate_state(1)[0])
