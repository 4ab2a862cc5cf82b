"""Validated sector bounds of the entries of −N1, −N2 over a domain (shared/DESIGN.md §5).

N1, N2 are averages of the Jacobians ∂N/∂q, ∂N/∂v along the segment from
(q, v) to (q_d, v_d). Over a box domain the segment stays in the box and
equals the Jacobian when the ends meet, so the range of each entry of −N1
(−N2) is exactly the range of −∂N/∂q (−∂N/∂v) over the (q, v) box: a search
in 2n dimensions. For a tube domain the same search runs over the tube's
(q, v) state box (:meth:`Domain.state_box`): every segment of the tube lies
in that box, so the bounds are valid, but they over-approximate the tube's
true ranges.

The search, for every entry at once:

1. sampling: a scrambled, seeded Sobol sequence over the box, in tasks of
   whole segments of 8192 samples (each task fast-forwards the same sequence
   to its own offset, so the result does not depend on ``n_jobs``, the task
   layout or the back end), streaming min/max in stacked blocks (a task holds
   at most 16 segments of states; the result keeps only each segment's
   extremes and their states), parallel through
   :func:`ctpdc.parallel.parallel_map`;
2. refinement: bounded local optimization (L-BFGS-B, central-difference
   gradients, objective scaled by the entry's span) of each entry's min and
   max, started from the extremes of its ``refine_starts`` best segments;
   every value kept is the entry evaluated at a state in the box, so refined
   bounds are still attained values (inner bounds of the true range);
3. an explicit safety margin, a fraction of each entry's span added on both
   sides (reported; 0 allowed);
4. validation on fresh held-out Sobol samples (another seed stream),
   counting samples outside the final bounds and outside the refined bounds.

Entries whose span is at most ``const_tol`` times the largest magnitude of
their matrix (at least 1) are constant and not scheduled.
"""

from __future__ import annotations

import contextlib
import math
import time
import warnings
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import minimize
from scipy.stats import qmc

from ..dynamics import dynamics_of
from ..errors import InputError
from ..parallel import parallel_map, worker_robot
from .convex import ConvexModel
from .domain import Domain

__all__ = ["SectorBounds", "sector_bounds", "convex_model", "DEFAULT_MARGIN", "DEFAULT_CONST_TOL"]

#: Default safety margin, as a fraction of each entry's span, added on both sides.
DEFAULT_MARGIN = 0.01
#: Default relative tolerance under which an entry is constant.
DEFAULT_CONST_TOL = 1e-9
#: Samples per segment: extremes are kept per segment (the refinement starts from the
#: best segments' extremes). A power of 2 keeps Sobol's balance.
SEGMENT = 8192
#: Most segments per task (bounds a task's memory: its states, (count, d)).
MAX_SEGMENTS_PER_TASK = 16
#: Samples per stacked min/max update in the inner loop.
BLOCK = 128


# -- the inner loop ----------------------------------------------------------------
@dataclass(frozen=True)
class _Chunk:
    robot: object          # Robot (inline) or LoadOptions (rebuilt once per worker)
    quantity: str          # "rnea": [∂N/∂q, ∂N/∂v] without damping, (2n²,); "mass": M(q), (n²,)
    lo: np.ndarray         # (d,) state box, d = 2n (q, v) or n (q)
    hi: np.ndarray
    seed: int
    offset: int
    count: int
    check_lo: np.ndarray | None = None   # (k, F) feature boxes: count samples outside each
    check_hi: np.ndarray | None = None


def sobol_points(lo, hi, seed: int, offset: int, count: int) -> np.ndarray:
    """Points ``offset … offset+count−1`` of a scrambled Sobol sequence scaled to [lo, hi]; (count, d)."""
    lo = np.asarray(lo, float)
    hi = np.asarray(hi, float)
    eng = qmc.Sobol(len(lo), scramble=True, seed=seed)
    if offset:
        eng.fast_forward(offset)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # balance warning for counts not 2^m
        u = eng.random(count)
    return lo + u * (hi - lo)


def _sample_chunk(task: _Chunk):
    """Streaming min/max of the features over one chunk of Sobol states, per segment.

    A chunk covers whole segments of :data:`SEGMENT` samples (the last may be
    short). Returns (min (S, F), max (S, F), argmin states (S, F, d), argmax
    states (S, F, d), outside counts (k,) or None) for its S segments.
    """
    robot = worker_robot(task.robot)
    dyn, n = dynamics_of(robot), robot.n
    X = sobol_points(task.lo, task.hi, task.seed, task.offset, task.count)
    nn = n * n
    F = 2 * nn if task.quantity == "rnea" else nn
    B = min(BLOCK, task.count)
    ar = np.arange(F)
    checks = task.check_lo is not None
    outside = np.zeros(len(task.check_lo), dtype=np.int64) if checks else None
    Q = np.ascontiguousarray(X[:, :n])
    V = np.ascontiguousarray(X[:, n:])
    feats = np.empty((min(SEGMENT, task.count), F))  # one segment's features, from the dynamics core
    seg_mn, seg_mx, seg_xmn, seg_xmx = [], [], [], []
    for g0 in range(0, task.count, SEGMENT):
        g1 = min(g0 + SEGMENT, task.count)
        mn = np.full(F, np.inf)
        mx = np.full(F, -np.inf)
        imn = np.zeros(F, dtype=np.int64)
        imx = np.zeros(F, dtype=np.int64)
        seg = feats[:g1 - g0]
        if task.quantity == "rnea":
            dyn.derivatives(Q[g0:g1], V[g0:g1], out=seg)
        else:
            dyn.mass(Q[g0:g1], out=seg.reshape(-1, n, n))
        for s in range(g0, g1, B):
            e = min(B, g1 - s)
            blk = seg[s - g0:s - g0 + e]
            i0 = blk.argmin(0)
            i1 = blk.argmax(0)
            lo_b = blk[i0, ar]
            hi_b = blk[i1, ar]
            u = lo_b < mn                       # strict: ties keep the first sample
            mn[u] = lo_b[u]
            imn[u] = s + i0[u]
            u = hi_b > mx
            mx[u] = hi_b[u]
            imx[u] = s + i1[u]
            if checks:
                for c in range(len(outside)):
                    outside[c] += int(np.count_nonzero(
                        np.any((blk < task.check_lo[c]) | (blk > task.check_hi[c]), axis=1)))
        seg_mn.append(mn)
        seg_mx.append(mx)
        seg_xmn.append(X[imn])
        seg_xmx.append(X[imx])
    return np.array(seg_mn), np.array(seg_mx), np.array(seg_xmn), np.array(seg_xmx), outside


def _features(robot, quantity: str, x: np.ndarray) -> np.ndarray:
    """The raw features at one state x (d,): flat [∂N/∂q, ∂N/∂v] (no damping) or flat M(q) (symmetric)."""
    dyn = dynamics_of(robot)
    if quantity == "rnea":
        return dyn.derivatives_at(x[:robot.n], x[robot.n:])
    return dyn.mass_at(x[:robot.n]).reshape(-1)


@dataclass(frozen=True)
class _Refine:
    robot: object
    quantity: str
    lo: np.ndarray
    hi: np.ndarray
    jobs: tuple            # ((feature index, sign ±1, x0 (d,), scale > 0), ...)
    maxiter: int = 100


def _one_blas_thread():
    """Limit BLAS to one thread: L-BFGS-B's tiny BLAS calls slow down ~25x with a threaded
    OpenBLAS on a busy machine (measured). No-op without threadpoolctl."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # pragma: no cover
        return contextlib.nullcontext()
    return threadpool_limits(1)


def _refine_task(task: _Refine):
    """Bounded local optimization of sign·f_k from x0 for each job (k, sign, x0, scale):
    [(best value of f_k seen at a state in the box, that state, derivative calls), ...].

    The objective is divided by ``scale`` (the feature's sampled span) so that the
    optimizer's tolerances are relative to the feature, whatever its units and size.
    """
    robot = worker_robot(task.robot)
    lo, hi = task.lo, task.hi
    d = len(lo)
    h = 1e-6 * np.maximum(1.0, np.abs(hi - lo))
    out = []
    for k, sign, x0, scale in task.jobs:
        x0 = np.clip(np.asarray(x0, float), lo, hi)
        best = [sign * _features(robot, task.quantity, x0)[k], x0.copy(), 1]

        def fun(x, k=k, sign=sign, best=best, scale=scale):
            x = np.clip(x, lo, hi)
            f0 = sign * _features(robot, task.quantity, x)[k]
            if f0 < best[0]:
                best[0], best[1] = f0, x.copy()
            g = np.empty(d)
            for i in range(d):
                xp = x.copy()
                xm = x.copy()
                xp[i] += h[i]
                xm[i] -= h[i]
                g[i] = (_features(robot, task.quantity, xp)[k] - _features(robot, task.quantity, xm)[k]) / (2 * h[i])
            best[2] += 1 + 2 * d
            return f0 / scale, sign * g / scale

        with _one_blas_thread():
            minimize(fun, x0, jac=True, method="L-BFGS-B", bounds=list(zip(lo, hi)),
                     options={"maxiter": task.maxiter, "ftol": 1e-12, "gtol": 1e-8})
        out.append((sign * best[0], best[1], best[2]))
    return out


# -- the search shared by sector bounds and the mass model --------------------------
@dataclass(frozen=True, eq=False)
class _Search:
    """Sampled extremes: global (F,), the states attaining them (F, d), and per segment
    (S, F) / (S, F, d) for multi-start refinement."""

    sampled_min: np.ndarray
    sampled_max: np.ndarray
    x_min: np.ndarray
    x_max: np.ndarray
    seg_min: np.ndarray
    seg_max: np.ndarray
    seg_xmin: np.ndarray
    seg_xmax: np.ndarray
    timings: dict

    def starts(self, k: int, sign: int, count: int) -> list:
        """Up to ``count`` start states for minimizing (sign +1) or maximizing (−1) feature k:
        the extremes of the best segments, best first."""
        vals = self.seg_min[:, k] if sign > 0 else -self.seg_max[:, k]
        order = np.argsort(vals, kind="stable")[:count]
        xs = self.seg_xmin if sign > 0 else self.seg_xmax
        return [xs[g, k] for g in order]


def _seed_stream(seed: int, stream: int) -> int:
    return int(np.random.SeedSequence([int(seed), stream]).generate_state(1)[0])


def _chunks(count: int, n_jobs, backend):
    """(offset, count) of each task: whole segments, about 4 tasks per worker (the layout
    never changes results: segments are fixed and ties keep the earliest sample)."""
    segs = -(-count // SEGMENT)
    jobs = 1 if (n_jobs == 1 and backend in (None, "local")) else _jobs_hint(n_jobs)
    per = max(1, min(MAX_SEGMENTS_PER_TASK, -(-segs // (4 * jobs))))
    step = per * SEGMENT
    return [(off, min(step, count - off)) for off in range(0, count, step)]


def _robot_ref(robot, n_jobs, backend):
    inline = n_jobs == 1 and backend in (None, "local")
    return robot if inline else robot.options


def _search(robot, quantity, lo, hi, *, samples, seed, n_jobs, backend, progress, what) -> _Search:
    """Sampled min/max of the raw features and the states attaining them."""
    ref = _robot_ref(robot, n_jobs, backend)
    t0 = time.perf_counter()
    s_seed = _seed_stream(seed, 0)
    tasks = [_Chunk(ref, quantity, lo, hi, s_seed, off, cnt) for off, cnt in _chunks(samples, n_jobs, backend)]
    res = parallel_map(_sample_chunk, tasks, n_jobs=n_jobs, backend=backend, progress=progress,
                       description=f"{what}: sampling")
    smn = np.concatenate([r[0] for r in res])
    smx = np.concatenate([r[1] for r in res])
    sxmn = np.concatenate([r[2] for r in res])
    sxmx = np.concatenate([r[3] for r in res])
    ar = np.arange(smn.shape[1])
    i0, i1 = smn.argmin(0), smx.argmax(0)     # first occurrence: ties keep the earliest segment
    t1 = time.perf_counter()
    return _Search(smn[i0, ar], smx[i1, ar], sxmn[i0, ar], sxmx[i1, ar], smn, smx, sxmn, sxmx,
                   {"sample_s": t1 - t0})


def _jobs_hint(n_jobs) -> int:
    from ..parallel import cpu_count
    return cpu_count() if n_jobs in (None, -1) else int(n_jobs)


def _validate(robot, quantity, lo, hi, *, count, seed, check_lo, check_hi, n_jobs, backend, progress, what):
    """Held-out Sobol samples (stream 1): (outside counts (k,), min (F,), max (F,))."""
    ref = _robot_ref(robot, n_jobs, backend)
    v_seed = _seed_stream(seed, 1)
    tasks = [_Chunk(ref, quantity, lo, hi, v_seed, off, cnt, check_lo, check_hi)
             for off, cnt in _chunks(count, n_jobs, backend)]
    res = parallel_map(_sample_chunk, tasks, n_jobs=n_jobs, backend=backend, progress=progress,
                       description=f"{what}: validating")
    outside = sum(r[4] for r in res)
    return (outside, np.concatenate([r[0] for r in res]).min(0), np.concatenate([r[1] for r in res]).max(0))


def check_search_options(samples, seed, margin, validate, const_tol, refine_starts=1):
    """Shared input checks (InputError naming the field)."""
    if isinstance(refine_starts, bool) or not isinstance(refine_starts, (int, np.integer)) or refine_starts < 1:
        raise InputError(f"refine_starts must be a positive integer, got {refine_starts!r}")
    if isinstance(samples, bool) or not isinstance(samples, (int, np.integer)) or samples < 1:
        raise InputError(f"samples must be a positive integer, got {samples!r}")
    if isinstance(validate, bool) or not isinstance(validate, (int, np.integer)) or validate < 0:
        raise InputError(f"validate must be a non-negative integer (0 skips validation), got {validate!r}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise InputError(f"seed must be a non-negative integer, got {seed!r}")
    if not (isinstance(margin, (int, float)) and math.isfinite(margin) and margin >= 0):
        raise InputError(f"margin must be a finite number >= 0 (fraction of each span), got {margin!r}")
    if not (isinstance(const_tol, (int, float)) and math.isfinite(const_tol) and const_tol >= 0):
        raise InputError(f"const_tol must be a finite number >= 0, got {const_tol!r}")


# -- public result ----------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class SectorBounds:
    """Sector bounds of the scheduled entries z_k of −N1, −N2 over a domain.

    z_k = −N{matrix+1}[row, col] (0-based row, col); units N·m/rad (N1) or
    N·m·s/rad (N2), or N/m, N·s/m for prismatic joints.

    Attributes
    ----------
    n : int                          joints
    names : tuple[str]               e.g. "-N1[0,1]", one per scheduled entry (p of them)
    entries : (p, 3) int             (matrix 0|1 for N1|N2, row, col)
    lower, upper : (p,)              final bounds: refined, widened by ``margin`` × span each side
    sampled_lower, sampled_upper     extremes of the Sobol samples
    refined_lower, refined_upper     after local optimization (attained values; before margin)
    margin : float                   safety margin as a fraction of each span (refined_upper − refined_lower)
    const_entries : (c, 3) int       entries with span ≤ const_tol × scale: not scheduled
    const_values : (c,)              their values of −N1 / −N2 (mid-range)
    samples, validate, seed : int    sample counts and the seed
    validation_outside : int         held-out samples with some entry outside [lower, upper]
    validation_outside_refined : int held-out samples outside [refined_lower, refined_upper]
    validation_excess : float        largest held-out excursion beyond the refined bounds, fraction of span
    const_max_deviation : float      largest held-out deviation of a constant entry from its value
    widening : (p,)                  per entry, (sampled span → refined span) widening as a fraction
                                     of the refined span
    widening_median, widening_max : float
    refine_evaluations : int         derivative calls spent in refinement
    timings : dict                   seconds: sample_s, refine_s, validate_s, total_s
    domain : Domain                  the domain the bounds hold on (a tube: via its state box)
    robot_name : str
    reduction : Reduction or None    affine dependence among the scheduled entries (:mod:`.reduction`)
    """

    n: int
    names: tuple
    entries: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    sampled_lower: np.ndarray
    sampled_upper: np.ndarray
    refined_lower: np.ndarray
    refined_upper: np.ndarray
    margin: float
    const_entries: np.ndarray
    const_values: np.ndarray
    samples: int
    validate: int
    seed: int
    validation_outside: int
    validation_outside_refined: int
    validation_excess: float
    const_max_deviation: float
    widening: np.ndarray
    widening_median: float
    widening_max: float
    refine_evaluations: int
    timings: dict
    domain: Domain
    robot_name: str = ""
    reduction: object = field(default=None)

    @property
    def p(self) -> int:
        """Number of scheduled entries."""
        return len(self.names)

    def constants(self) -> np.ndarray:
        """(2, n, n) values of −N1, −N2 at the constant entries (0 elsewhere)."""
        C = np.zeros((2, self.n, self.n))
        if len(self.const_entries):
            e = self.const_entries
            C[e[:, 0], e[:, 1], e[:, 2]] = self.const_values
        return C

    def convex_model(self) -> ConvexModel:
        """The plain convex model: θ = the scheduled entries, constants in A_const."""
        return ConvexModel.from_entries(self.n, self.entries, self.lower, self.upper, self.constants())

    def to_dict(self) -> dict:
        """JSON-ready summary (no reduction samples)."""
        d = {"robot": self.robot_name, "n": self.n, "names": list(self.names),
             "entries": self.entries.tolist(), "lower": self.lower.tolist(), "upper": self.upper.tolist(),
             "sampled_lower": self.sampled_lower.tolist(), "sampled_upper": self.sampled_upper.tolist(),
             "refined_lower": self.refined_lower.tolist(), "refined_upper": self.refined_upper.tolist(),
             "margin": self.margin, "const_entries": self.const_entries.tolist(),
             "const_values": self.const_values.tolist(), "samples": self.samples, "validate": self.validate,
             "seed": self.seed, "validation_outside": self.validation_outside,
             "validation_outside_refined": self.validation_outside_refined,
             "validation_excess": self.validation_excess, "const_max_deviation": self.const_max_deviation,
             "widening": self.widening.tolist(), "widening_median": self.widening_median,
             "widening_max": self.widening_max, "refine_evaluations": self.refine_evaluations,
             "timings": dict(self.timings), "domain": self.domain.to_dict()}
        if self.reduction is not None:
            d["reduction"] = self.reduction.to_dict()
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "SectorBounds":
        """Inverse of :meth:`to_dict`."""
        from .reduction import Reduction
        arr = lambda k: np.asarray(d[k], float)  # noqa: E731
        ent = lambda k: np.asarray(d[k], int).reshape(-1, 3)  # noqa: E731
        try:
            return cls(n=int(d["n"]), names=tuple(d["names"]), entries=ent("entries"), lower=arr("lower"),
                       upper=arr("upper"), sampled_lower=arr("sampled_lower"), sampled_upper=arr("sampled_upper"),
                       refined_lower=arr("refined_lower"), refined_upper=arr("refined_upper"),
                       margin=float(d["margin"]), const_entries=ent("const_entries"),
                       const_values=arr("const_values"), samples=int(d["samples"]), validate=int(d["validate"]),
                       seed=int(d["seed"]), validation_outside=int(d["validation_outside"]),
                       validation_outside_refined=int(d["validation_outside_refined"]),
                       validation_excess=float(d["validation_excess"]),
                       const_max_deviation=float(d["const_max_deviation"]), widening=arr("widening"),
                       widening_median=float(d["widening_median"]), widening_max=float(d["widening_max"]),
                       refine_evaluations=int(d["refine_evaluations"]), timings=dict(d["timings"]),
                       domain=Domain.from_dict(d["domain"]), robot_name=str(d.get("robot", "")),
                       reduction=Reduction.from_dict(d["reduction"]) if "reduction" in d else None)
        except KeyError as exc:
            raise InputError(f"SectorBounds.from_dict: missing field {exc.args[0]!r}") from exc


def _entry_names(entries) -> tuple:
    return tuple(f"-N{m + 1}[{i},{j}]" for m, i, j in entries)


def sector_bounds(robot, domain: Domain, *, samples: int = 100_000, seed: int = 0,
                  margin: float = DEFAULT_MARGIN, refine: bool = True, validate: int = 100_000,
                  n_jobs: int | None = None, backend: str | None = None, progress: bool = False,
                  const_tol: float = DEFAULT_CONST_TOL, reduce_samples: int = 1024,
                  reduce_tol: float = 1e-9, refine_starts: int = 2) -> SectorBounds:
    """Validated bounds of every non-constant entry of −N1, −N2 over ``domain``.

    Parameters
    ----------
    robot : Robot
    domain : Domain                  box (exact ranges) or tube (valid over its state box)
    samples : int                    Sobol samples of the (q, v) state box
    seed : int                       seeds the sampling (stream 0), validation (1) and reduction (2, 3)
    margin : float                   safety margin, fraction of each span added on both sides (0 allowed)
    refine : bool                    local optimization from the most extreme samples
    validate : int                   held-out samples counted against the bounds (0 skips)
    n_jobs, backend                  see :func:`ctpdc.parallel.parallel_map`; results do not depend on them
    progress : bool                  rich progress bars (terminal only)
    const_tol : float                an entry is constant when its span ≤ const_tol × max(1, the
                                     largest |entry| of its matrix)
    reduce_samples : int             states (fit and as many held out) for detecting affine
                                     dependence among the entries (0 skips; see :mod:`.reduction`)
    reduce_tol : float               relative tolerance of that detection
    refine_starts : int              local optimizations per bound, started from the extremes of
                                     the best segments of 8192 samples

    Damping D adds the constant D to the diagonal of ∂N/∂v (so of N2). For a tube domain the
    search covers the tube's (q, v) state box: valid, but wider than the tube's true ranges.
    """
    check_search_options(samples, seed, margin, validate, const_tol, refine_starts)
    if isinstance(reduce_samples, bool) or not isinstance(reduce_samples, (int, np.integer)) or reduce_samples < 0:
        raise InputError(f"reduce_samples must be a non-negative integer (0 skips), got {reduce_samples!r}")
    if not isinstance(domain, Domain):
        raise InputError(f"domain must be a ctpdc.Domain, got {type(domain).__name__}")
    if domain.n != robot.n:
        raise InputError(f"domain has {domain.n} joints but robot {robot.name!r} has {robot.n}")
    with _one_blas_thread():
        return _sector_bounds(robot, domain, samples, seed, margin, refine, validate, n_jobs, backend, progress,
                              const_tol, reduce_samples, reduce_tol, refine_starts)


def _sector_bounds(robot, domain, samples, seed, margin, refine, validate, n_jobs, backend, progress,
                   const_tol, reduce_samples, reduce_tol, refine_starts) -> SectorBounds:
    n, nn = robot.n, robot.n ** 2
    t_start = time.perf_counter()
    ql, qh, vl, vh = domain.state_box()
    lo, hi = np.concatenate([ql, vl]), np.concatenate([qh, vh])
    offset = np.concatenate([np.zeros(nn), np.diag(robot.damping).ravel()])  # damping on ∂N/∂v

    # constant detection from the samples, then refinement of the rest
    pre = _search(robot, "rnea", lo, hi, samples=samples, seed=seed, n_jobs=n_jobs, backend=backend,
                  progress=progress, what="sector bounds")
    fmin, fmax = pre.sampled_min + offset, pre.sampled_max + offset
    scale = np.repeat([max(1.0, np.abs(np.r_[fmin[:nn], fmax[:nn]]).max()),
                       max(1.0, np.abs(np.r_[fmin[nn:], fmax[nn:]]).max())], nn)
    sched = np.flatnonzero(fmax - fmin > const_tol * scale)
    const = np.setdiff1d(np.arange(2 * nn), sched)
    rmn, rmx = pre.sampled_min.copy(), pre.sampled_max.copy()
    evals = 0
    t_ref = time.perf_counter()
    if refine and len(sched):
        rmn, rmx, evals = refine_extremes(robot, "rnea", lo, hi, pre, sched, n_jobs, backend, progress,
                                          refine_starts)
    t_ref = time.perf_counter() - t_ref
    # features f → entries z = −f
    to_entry = lambda k: (k // nn, (k % nn) // n, k % n)  # noqa: E731
    entries = np.array([to_entry(k) for k in sched], dtype=int).reshape(-1, 3)
    s_lo, s_hi = -(pre.sampled_max + offset)[sched], -(pre.sampled_min + offset)[sched]
    r_lo, r_hi = -(rmx + offset)[sched], -(rmn + offset)[sched]
    span = r_hi - r_lo
    lower, upper = r_lo - margin * span, r_hi + margin * span
    widening = ((s_lo - r_lo) + (r_hi - s_hi)) / span if len(sched) else np.zeros(0)
    c_entries = np.array([to_entry(k) for k in const], dtype=int).reshape(-1, 3)
    c_values = -(0.5 * (fmin + fmax))[const] + 0.0  # no −0

    # validation on held-out samples: counts against final and refined bounds (features space)
    t_val = time.perf_counter()
    outside = outside_ref = 0
    excess = dev = 0.0
    if validate:
        big = np.full(2 * nn, np.inf)
        chk_lo, chk_hi = np.tile(-big, (2, 1)), np.tile(big, (2, 1))
        chk_lo[0, sched], chk_hi[0, sched] = -upper - offset[sched], -lower - offset[sched]
        chk_lo[1, sched], chk_hi[1, sched] = -r_hi - offset[sched], -r_lo - offset[sched]
        cnt, vmn, vmx = _validate(robot, "rnea", lo, hi, count=validate, seed=seed, check_lo=chk_lo,
                                  check_hi=chk_hi, n_jobs=n_jobs, backend=backend, progress=progress,
                                  what="sector bounds")
        outside, outside_ref = int(cnt[0]), int(cnt[1])
        if len(sched):
            z_lo, z_hi = -(vmx + offset)[sched], -(vmn + offset)[sched]
            excess = float(max(0.0, np.max(np.maximum(r_lo - z_lo, z_hi - r_hi) / span)))
        if len(const):
            dev = float(np.max(np.maximum(np.abs(-(vmx + offset)[const] - c_values),
                                          np.abs(-(vmn + offset)[const] - c_values))))
    t_val = time.perf_counter() - t_val

    reduction = None
    if reduce_samples and len(sched) > 1:
        from .reduction import find_reduction
        Zf = -scheduled_jacobian_samples(robot, lo, hi, sched, offset, reduce_samples, _seed_stream(seed, 2))
        Zc = -scheduled_jacobian_samples(robot, lo, hi, sched, offset, reduce_samples, _seed_stream(seed, 3))
        reduction = find_reduction(Zf, Zc, span, tol=reduce_tol, names=_entry_names(entries))
    timings = {"sample_s": pre.timings["sample_s"], "refine_s": t_ref, "validate_s": t_val,
               "total_s": time.perf_counter() - t_start}
    return SectorBounds(
        n=n, names=_entry_names(entries), entries=entries, lower=lower, upper=upper,
        sampled_lower=s_lo, sampled_upper=s_hi, refined_lower=r_lo, refined_upper=r_hi, margin=float(margin),
        const_entries=c_entries, const_values=c_values, samples=int(samples), validate=int(validate),
        seed=int(seed), validation_outside=outside, validation_outside_refined=outside_ref,
        validation_excess=excess, const_max_deviation=dev, widening=widening,
        widening_median=float(np.median(widening)) if len(widening) else 0.0,
        widening_max=float(np.max(widening)) if len(widening) else 0.0, refine_evaluations=int(evals),
        timings=timings, domain=domain, robot_name=robot.name, reduction=reduction)


def refine_extremes(robot, quantity, lo, hi, pre: _Search, features, n_jobs, backend, progress, starts=2):
    """Local optimization of min and max of each raw feature in ``features``, from the extremes
    of its ``starts`` best segments: (min (F,), max (F,), evaluations); the other features keep
    their sampled values."""
    ref = _robot_ref(robot, n_jobs, backend)
    rmn, rmx = pre.sampled_min.copy(), pre.sampled_max.copy()
    span = np.maximum(pre.sampled_max - pre.sampled_min, 1e-300)
    jobs = [(int(k), sign, x0, float(span[k])) for k in features for sign in (1, -1)
            for x0 in pre.starts(k, sign, starts)]
    groups = max(1, min(len(jobs), 4 * _jobs_hint(n_jobs)))
    split = [tuple(jobs[g::groups]) for g in range(groups)]
    out = parallel_map(_refine_task, [_Refine(ref, quantity, lo, hi, s) for s in split],
                       n_jobs=n_jobs, backend=backend, progress=progress, description="refining")
    evals = 0
    for g, group in enumerate(split):
        for (k, sign, _, _), (val, x, ne) in zip(group, out[g]):
            evals += ne
            if sign > 0 and val < rmn[k]:
                rmn[k] = val
            elif sign < 0 and val > rmx[k]:
                rmx[k] = val
    return rmn, rmx, evals


def scheduled_jacobian_samples(robot, lo, hi, features, offset, count: int, seed: int) -> np.ndarray:
    """Raw features f (with the damping offset) at ``count`` Sobol states, columns ``features``; (count, q)."""
    X = sobol_points(lo, hi, seed, 0, count)
    n = robot.n
    raw = dynamics_of(robot).derivatives(np.ascontiguousarray(X[:, :n]), np.ascontiguousarray(X[:, n:]))
    return (raw + offset)[:, features]


def convex_model(bounds: SectorBounds, reduce: bool = False) -> ConvexModel:
    """The convex model of the error system from sector bounds.

    ``reduce=False``: the plain model (θ = the scheduled entries, 2^p vertices).
    ``reduce=True``: when the bounds found an exact affine dependence z = z0 + T θ
    among the entries (:attr:`SectorBounds.reduction`, exact on held-out samples),
    the model in the r < p independent entries θ (2^r vertices); otherwise the
    plain model.
    """
    if not isinstance(bounds, SectorBounds):
        raise InputError(f"convex_model: bounds must be SectorBounds, got {type(bounds).__name__}")
    if not isinstance(reduce, bool):
        raise InputError(f"convex_model: reduce must be True or False, got {reduce!r}")
    red = bounds.reduction
    if reduce and red is not None and red.exact and red.rank < bounds.p:
        from .reduction import reduced_model
        return reduced_model(bounds)
    return bounds.convex_model()
