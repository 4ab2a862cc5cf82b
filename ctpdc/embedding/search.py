"""The extreme-value search shared by the sector bounds (:mod:`.bounds`) and the mass polytope (:mod:`.mass`).

A *feature* is one entry of a raw quantity evaluated through the dynamics core
(:mod:`ctpdc.dynamics`) at a state x of a box [lo, hi] (d,):

- ``"rnea"``: x = (q, v), d = 2n, the features are vec ∂N/∂q, vec ∂N/∂v without damping (2n²,);
- ``"mass"``: x = q, d = n, the features are vec M(q) (n²,), symmetric;
- an object with ``count(robot) -> F`` and ``batch(robot, X (B, d)) -> (B, F)`` (picklable, for
  the workers): features of another quantity over a box of its own (e.g. the payload
  disturbance of :mod:`.payload`).

This module owns how the extremes of every feature over the box are searched:

1. :func:`sample_extremes`: a scrambled, seeded Sobol sequence over the box in tasks of whole
   segments of :data:`SEGMENT` samples (each task fast-forwards the same sequence to its own
   offset, so results do not depend on ``n_jobs``, the task layout or the back end), streaming
   min/max per segment and the states attaining them, through :func:`ctpdc.parallel.parallel_map`;
2. :func:`refine_extremes`: multistart bounded local optimization (L-BFGS-B) of each feature's
   min and max, started from the extremes of its best segments *and* from seeded uniform random
   states of the box (stream 4), so the budget is (extreme + random starts) × 2 bounds × the
   number of features: it scales with p;
3. :func:`adversarial_pass`: an independent multistart (its own random starts, stream 5,
   nothing shared with step 2) whose job is to beat step 2; its first round's excess beyond the
   refined extremes, per feature as a fraction of the refined span, is what the callers' safety
   margins are set from (:func:`margin_from_excess`); later rounds search again the features the
   previous round beat, and every value attained joins the extremes;
4. :func:`held_out`: fresh held-out Sobol samples (stream 1) counted against given boxes.

Local optimization: the objective sign·f_k/scale (scale = the feature's sampled span, so the
optimizer's tolerances are relative to the feature) with its gradient by central differences
computed in one batch of 2d + 1 states through the dynamics core (one-sided at the box's
faces). Every value kept is the feature evaluated at a state in the box, so searched extremes
are attained values: inner bounds of the true range.
"""

from __future__ import annotations

import contextlib
import math
import time
import warnings
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from scipy.optimize import minimize
from scipy.stats import qmc

from ..dynamics import dynamics_of
from ..errors import InputError
from ..parallel import cpu_count, parallel_map, worker_robot

__all__ = ["SEGMENT", "Extremes", "Chunk", "Adversary", "sobol_points", "sample_chunk", "feature_count", "features_at",
           "features_batch", "one_blas_thread", "seed_stream", "task_layout", "robot_ref", "sample_extremes",
           "held_out", "check_search_options", "refine_extremes", "adversarial_pass", "margin_from_excess",
           "DEFAULT_MARGIN", "DEFAULT_MARGIN_FACTOR", "DEFAULT_CONST_TOL", "DEFAULT_RANDOM_STARTS",
           "DEFAULT_ADVERSARIAL_STARTS", "DEFAULT_ADVERSARIAL_ROUNDS", "LOCAL_MAXITER"]

#: Default margin floor, as a fraction of each entry's span, added on both sides.
DEFAULT_MARGIN = 0.01
#: Default k in margin = max(floor, k × the largest excess the adversarial pass found).
DEFAULT_MARGIN_FACTOR = 2.0
#: Default relative tolerance under which an entry is constant.
DEFAULT_CONST_TOL = 1e-9
#: Default uniform random starts per bound in the refinement (besides the sampled extremes).
DEFAULT_RANDOM_STARTS = 2
#: Default uniform random starts per bound in the adversarial pass.
DEFAULT_ADVERSARIAL_STARTS = 3
#: Default most rounds of the adversarial pass (later rounds search the features the previous one beat).
DEFAULT_ADVERSARIAL_ROUNDS = 8
#: An excess (fraction of span) at most this is round-off, not a miss of the search.
ROUND_OFF = 1e-9
#: L-BFGS-B iterations per local search.
LOCAL_MAXITER = 100
#: Samples per segment: extremes are kept per segment (the refinement starts from the
#: best segments' extremes). A power of 2 keeps Sobol's balance.
SEGMENT = 8192
#: Most segments per task (bounds a task's memory: its states, (count, d)).
MAX_SEGMENTS_PER_TASK = 16
#: Samples per stacked min/max update in the inner loop.
BLOCK = 128
#: Seed streams (with the caller's seed): sampling, held-out, refinement starts, adversarial starts.
STREAM_SAMPLES, STREAM_HELD_OUT, STREAM_REFINE, STREAM_ADVERSARY = 0, 1, 4, 5


# -- features at states -------------------------------------------------------------
def feature_count(robot, quantity) -> int:
    """F, the number of raw features of ``quantity`` (module docstring)."""
    if not isinstance(quantity, str):
        return int(quantity.count(robot))
    return 2 * robot.n ** 2 if quantity == "rnea" else robot.n ** 2


def features_at(robot, quantity, x: np.ndarray) -> np.ndarray:
    """The raw features at one state x (d,): flat [∂N/∂q, ∂N/∂v] (no damping) or flat M(q) (symmetric)."""
    if not isinstance(quantity, str):
        return quantity.batch(robot, np.asarray(x, float)[None])[0]
    dyn = dynamics_of(robot)
    if quantity == "rnea":
        return dyn.derivatives_at(x[:robot.n], x[robot.n:])
    return dyn.mass_at(x[:robot.n]).reshape(-1)


def features_batch(robot, quantity, X: np.ndarray) -> np.ndarray:
    """The raw features at the rows of X (B, d) → (B, F), one batch through the dynamics core."""
    dyn, n = dynamics_of(robot), robot.n
    X = np.asarray(X, float)
    if not isinstance(quantity, str):
        return quantity.batch(robot, X)
    if quantity == "rnea":
        return dyn.derivatives(np.ascontiguousarray(X[:, :n]), np.ascontiguousarray(X[:, n:]))
    return dyn.mass(np.ascontiguousarray(X[:, :n])).reshape(len(X), -1)


def one_blas_thread():
    """Limit BLAS to one thread: L-BFGS-B's tiny BLAS calls slow down ~25x with a threaded
    OpenBLAS on a busy machine (measured). No-op without threadpoolctl."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # pragma: no cover
        return contextlib.nullcontext()
    return threadpool_limits(1)


def seed_stream(seed: int, stream: int) -> int:
    """The seed of stream ``stream`` of the caller's ``seed`` (independent streams)."""
    return int(np.random.SeedSequence([int(seed), stream]).generate_state(1)[0])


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


# -- sampling -----------------------------------------------------------------------
@dataclass(frozen=True)
class Chunk:
    """One sampling task: ``count`` Sobol states from ``offset`` of the sequence ``seed``."""

    robot: object          # Robot (inline) or LoadOptions (rebuilt once per worker)
    quantity: object       # "rnea" | "mass" | a feature object (module docstring)
    lo: np.ndarray         # (d,) state box
    hi: np.ndarray
    seed: int
    offset: int
    count: int
    check_lo: np.ndarray | None = None   # (k, F) feature boxes: count samples outside each
    check_hi: np.ndarray | None = None


def sample_chunk(task: Chunk):
    """Streaming min/max of the features over one chunk of Sobol states, per segment.

    A chunk covers whole segments of :data:`SEGMENT` samples (the last may be
    short). Returns (min (S, F), max (S, F), argmin states (S, F, d), argmax
    states (S, F, d), outside counts (k,) or None) for its S segments.
    """
    robot = worker_robot(task.robot)
    dyn, n = dynamics_of(robot), robot.n
    X = sobol_points(task.lo, task.hi, task.seed, task.offset, task.count)
    F = feature_count(robot, task.quantity)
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
        if not isinstance(task.quantity, str):
            seg[...] = task.quantity.batch(robot, X[g0:g1])
        elif task.quantity == "rnea":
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


@dataclass(frozen=True, eq=False)
class Extremes:
    """Sampled extremes: global (F,), the states attaining them (F, d), and per segment
    (S, F) / (S, F, d) for multi-start refinement; ``timings`` in seconds."""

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


def _jobs_hint(n_jobs) -> int:
    return cpu_count() if n_jobs in (None, -1) else int(n_jobs)


def task_layout(count: int, n_jobs, backend):
    """(offset, count) of each task: whole segments, about 4 tasks per worker (the layout
    never changes results: segments are fixed and ties keep the earliest sample)."""
    segs = -(-count // SEGMENT)
    jobs = 1 if (n_jobs == 1 and backend in (None, "local")) else _jobs_hint(n_jobs)
    per = max(1, min(MAX_SEGMENTS_PER_TASK, -(-segs // (4 * jobs))))
    step = per * SEGMENT
    return [(off, min(step, count - off)) for off in range(0, count, step)]


def robot_ref(robot, n_jobs, backend):
    """What a task carries: the robot itself inline, its load options for workers."""
    inline = n_jobs == 1 and backend in (None, "local")
    return robot if inline else robot.options


def sample_extremes(robot, quantity, lo, hi, *, samples, seed, n_jobs, backend, progress, what) -> Extremes:
    """Sampled min/max of the raw features (Sobol stream 0) and the states attaining them."""
    ref = robot_ref(robot, n_jobs, backend)
    t0 = time.perf_counter()
    s_seed = seed_stream(seed, STREAM_SAMPLES)
    tasks = [Chunk(ref, quantity, lo, hi, s_seed, off, cnt) for off, cnt in task_layout(samples, n_jobs, backend)]
    res = parallel_map(sample_chunk, tasks, n_jobs=n_jobs, backend=backend, progress=progress,
                       description=f"{what}: sampling")
    smn = np.concatenate([r[0] for r in res])
    smx = np.concatenate([r[1] for r in res])
    sxmn = np.concatenate([r[2] for r in res])
    sxmx = np.concatenate([r[3] for r in res])
    ar = np.arange(smn.shape[1])
    i0, i1 = smn.argmin(0), smx.argmax(0)     # first occurrence: ties keep the earliest segment
    return Extremes(smn[i0, ar], smx[i1, ar], sxmn[i0, ar], sxmx[i1, ar], smn, smx, sxmn, sxmx,
                    {"sample_s": time.perf_counter() - t0})


def held_out(robot, quantity, lo, hi, *, count, seed, check_lo, check_hi, n_jobs, backend, progress, what):
    """Held-out Sobol samples (stream 1): (outside counts (k,), min (F,), max (F,))."""
    ref = robot_ref(robot, n_jobs, backend)
    v_seed = seed_stream(seed, STREAM_HELD_OUT)
    tasks = [Chunk(ref, quantity, lo, hi, v_seed, off, cnt, check_lo, check_hi)
             for off, cnt in task_layout(count, n_jobs, backend)]
    res = parallel_map(sample_chunk, tasks, n_jobs=n_jobs, backend=backend, progress=progress,
                       description=f"{what}: validating")
    outside = sum(r[4] for r in res)
    return (outside, np.concatenate([r[0] for r in res]).min(0), np.concatenate([r[1] for r in res]).max(0))


def _count(name, value, minimum):
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        what = "a positive integer" if minimum == 1 else "a non-negative integer"
        raise InputError(f"{name} must be {what}, got {value!r}")


def _real(name, value, what):
    if isinstance(value, bool) or not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
        raise InputError(f"{name} must be a finite number >= 0{what}, got {value!r}")


def check_search_options(samples, seed, margin, validate, const_tol, refine_starts=1, *, random_starts=0,
                         adversarial_starts=0, margin_factor=0.0):
    """Shared input checks (InputError naming the field)."""
    _count("refine_starts", refine_starts, 1)
    _count("samples", samples, 1)
    if isinstance(validate, bool) or not isinstance(validate, (int, np.integer)) or validate < 0:
        raise InputError(f"validate must be a non-negative integer (0 skips validation), got {validate!r}")
    _count("seed", seed, 0)
    _count("random_starts", random_starts, 0)
    _count("adversarial_starts", adversarial_starts, 0)
    _real("margin", margin, " (fraction of each span)")
    _real("margin_factor", margin_factor, "")
    _real("const_tol", const_tol, "")


# -- local searches -----------------------------------------------------------------
@dataclass(frozen=True)
class _Local:
    robot: object
    quantity: str
    lo: np.ndarray
    hi: np.ndarray
    jobs: tuple            # ((feature index, sign ±1, x0 (d,), scale > 0), ...)
    maxiter: int = LOCAL_MAXITER


def _local_task(task: _Local):
    """Bounded local optimization of sign·f_k from x0 for each job (k, sign, x0, scale):
    [(best value of f_k seen at a state in the box, that state, feature evaluations), ...]."""
    robot = worker_robot(task.robot)
    lo, hi = task.lo, task.hi
    d = len(lo)
    h = 1e-6 * np.maximum(1.0, np.abs(hi - lo))
    eye = np.eye(d)
    out = []
    for k, sign, x0, scale in task.jobs:
        x0 = np.clip(np.asarray(x0, float), lo, hi)
        best = [sign * features_at(robot, task.quantity, x0)[k], x0.copy(), 1]

        def fun(x, k=k, sign=sign, best=best, scale=scale):
            x = np.clip(x, lo, hi)
            Xp = np.minimum(x + h * eye, hi)          # one-sided at the box's faces
            Xm = np.maximum(x - h * eye, lo)
            f = features_batch(robot, task.quantity, np.vstack([x[None], Xp, Xm]))[:, k]
            f0 = sign * f[0]
            if f0 < best[0]:
                best[0], best[1] = f0, x.copy()
            step = np.diagonal(Xp - Xm)
            g = np.where(step > 0, (f[1:d + 1] - f[d + 1:]) / np.where(step > 0, step, 1.0), 0.0)
            best[2] += 1 + 2 * d
            return f0 / scale, sign * g / scale

        with one_blas_thread():
            minimize(fun, x0, jac=True, method="L-BFGS-B", bounds=list(zip(lo, hi)),
                     options={"maxiter": task.maxiter, "ftol": 1e-12, "gtol": 1e-8})
        out.append((sign * best[0], best[1], best[2]))
    return out


def _multistart(robot, quantity, lo, hi, jobs, n_jobs, backend, progress, description):
    """Run the local searches ``jobs`` [(k, sign, x0, scale)] in parallel; results in job order."""
    if not jobs:
        return []
    ref = robot_ref(robot, n_jobs, backend)
    groups = max(1, min(len(jobs), 4 * _jobs_hint(n_jobs)))
    split = [tuple(jobs[g::groups]) for g in range(groups)]
    out = parallel_map(_local_task, [_Local(ref, quantity, lo, hi, s) for s in split],
                       n_jobs=n_jobs, backend=backend, progress=progress, description=description)
    res = [None] * len(jobs)
    for g, group_out in enumerate(out):
        for i, r in enumerate(group_out):
            res[g + i * groups] = r
    return res


def _random_starts(lo, hi, features, count, seed, stream):
    """(len(features), 2, count, d) uniform states of the box, seeded by (seed, stream)."""
    rng = np.random.default_rng(seed_stream(seed, stream))
    u = rng.random((len(features), 2, count, len(lo)))
    return np.asarray(lo) + u * (np.asarray(hi) - np.asarray(lo))


def _fold(jobs, results, rmn, rmx):
    evals = 0
    for (k, sign, _, _), (val, _, ne) in zip(jobs, results):
        evals += ne
        if sign > 0 and val < rmn[k]:
            rmn[k] = val
        elif sign < 0 and val > rmx[k]:
            rmx[k] = val
    return evals


def refine_extremes(robot, quantity, lo, hi, pre: Extremes, features, n_jobs, backend, progress, starts=2, *,
                    random_starts=DEFAULT_RANDOM_STARTS, seed=0, signs=(1, -1)):
    """Multistart local optimization of min and max of each raw feature in ``features``, from the
    extremes of its ``starts`` best segments and ``random_starts`` uniform random states (stream 4):
    (min (F,), max (F,), evaluations); the other features keep their sampled values. ``signs``:
    the bounds searched, +1 the min and −1 the max ((−1,) for features bounded from above only)."""
    rmn, rmx = pre.sampled_min.copy(), pre.sampled_max.copy()
    span = np.maximum(pre.sampled_max - pre.sampled_min, 1e-300)
    rand = _random_starts(lo, hi, features, random_starts, seed, STREAM_REFINE)
    jobs = []
    for i, k in enumerate(features):
        for b, sign in enumerate((1, -1)):
            if sign not in signs:
                continue
            for x0 in list(pre.starts(k, sign, starts)) + list(rand[i, b]):
                jobs.append((int(k), sign, x0, float(span[k])))
    res = _multistart(robot, quantity, lo, hi, jobs, n_jobs, backend, progress, "refining")
    evals = _fold(jobs, res, rmn, rmx)
    return rmn, rmx, evals


class Adversary(NamedTuple):
    """What :func:`adversarial_pass` found, in feature space.

    minimum, maximum : (F,)   the refined extremes widened by the values the pass attained
    excess : (m,)             per searched feature, how far the first round got beyond the refined
                              extremes (max of above the max, below the min), as a fraction of the
                              refined span (0: nothing beyond): the measure of the refinement's misses
    last_excess : (m,)        the same for the last round that searched the feature, beyond
                              everything found before it
    rounds : int              rounds run
    starts : int              random starts per bound and round
    evaluations : int         feature evaluations spent
    seconds : float
    """

    minimum: np.ndarray
    maximum: np.ndarray
    excess: np.ndarray
    last_excess: np.ndarray
    rounds: int
    starts: int
    evaluations: int
    seconds: float


def adversarial_pass(robot, quantity, lo, hi, features, rmn, rmx, *, starts=DEFAULT_ADVERSARIAL_STARTS,
                     rounds=DEFAULT_ADVERSARIAL_ROUNDS, seed=0, n_jobs=None, backend=None,
                     progress=False, signs=(1, -1)) -> Adversary:
    """An independent multistart search trying to beat the refined extremes ``rmn``, ``rmx`` (F,) of the
    raw features ``features``; see :class:`Adversary`.

    Round 1 runs ``starts`` uniform random local searches per bound (stream 5, none shared with the
    refinement) for every feature; each later round (up to ``rounds``) runs as many fresh ones for
    the features the previous round beat, so a feature whose extremes are hard to find gets more
    search. The first round measures how much the refinement misses (``excess``); the later
    rounds only improve the extremes (their values join ``minimum``/``maximum``). ``signs`` as
    :func:`refine_extremes`'.
    """
    t0 = time.perf_counter()
    features = np.asarray(features, int)
    amn, amx = np.asarray(rmn, float).copy(), np.asarray(rmx, float).copy()
    span = np.maximum(amx - amn, 1e-300)
    excess = np.zeros(len(features))
    first = excess
    todo = np.arange(len(features))
    evals = done = 0
    while len(todo) and done < max(1, rounds):
        f = features[todo]
        rand = _random_starts(lo, hi, f, starts, seed, STREAM_ADVERSARY + 100 * done)
        jobs = [(int(k), sign, x0, float(span[k])) for i, k in enumerate(f)
                for b, sign in enumerate((1, -1)) if sign in signs for x0 in rand[i, b]]
        bmn, bmx = amn.copy(), amx.copy()
        res = _multistart(robot, quantity, lo, hi, jobs, n_jobs, backend, progress, "adversarial search")
        evals += _fold(jobs, res, amn, amx)
        excess = excess.copy()
        excess[todo] = np.maximum(0.0, np.maximum(amx[f] - bmx[f], bmn[f] - amn[f]) / span[f])
        if done == 0:
            first = excess.copy()
        excess[excess <= ROUND_OFF] = 0.0         # a gain of round-off size is no gain
        todo = todo[excess[todo] > 0]
        done += 1
    return Adversary(amn, amx, first, excess, done, int(starts), int(evals), time.perf_counter() - t0)


def margin_from_excess(floor: float, factor: float, excess) -> float:
    """The safety margin (fraction of each span): max(floor, factor × the largest excess found)."""
    excess = np.asarray(excess, float)
    return float(max(floor, factor * (float(excess.max()) if excess.size else 0.0)))
