"""verify's sampling plan: which states are checked, in which tasks, and how results combine.

Sampling is split into fixed chunks of :data:`CHUNK` states; chunk c draws its states from
``numpy.random.default_rng([seed, c])`` (:meth:`~ctpdc.embedding.Domain.sample`), so results
do not depend on ``n_jobs`` or the back end (:mod:`ctpdc.parallel`). Chunks are grouped into
about 4 tasks per worker (:func:`tasks`); a task checks its consecutive chunks in batches of
up to :data:`BATCH` states (:func:`sample_task`), each reduced inside the task to a small
:class:`BatchPart` (maxima with their states, counts, the :data:`KEEP` smallest certified
rates), and :func:`combine` reduces the parts in task order. The results do not depend on
the batch size: counts add, maxima and minima combine, and a batch's KEEP largest μ hold
every state of it that can be among the adversarial search's starts.

This module owns the constants, :class:`SampleTask`, :class:`BatchPart`, :class:`Sampled`
and the functions above. A state travels as one row x (4n,) = [q, v, q_d, v_d]
(:meth:`~ctpdc.verification.report.State.of_row`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from ..parallel import worker_robot
from .loop import ClosedLoops
from .proofs import extremes
from .report import ConditionCheck, HeldCheck, State
from .workspace import Workspace

__all__ = ["CHUNK", "BATCH", "KEEP", "Chunk", "chunks", "SampleTask", "tasks", "sample_task", "check_batch",
           "Extreme", "Top", "top", "BatchPart", "HeldPart", "held_part", "Sampled", "combine"]

#: States per chunk: the unit of work and of seeding (never depends on n_jobs).
CHUNK = 2000
#: Largest batch of states checked together: a task's consecutive chunks are evaluated as one
#: batch, so the per-batch work of the proofs and of the numpy calls is shared (UR5 and Panda
#: tube designs: 0.75 of the bare calls at 2,000 states, 0.82 at 8,000).
BATCH = 8000
#: Worst states kept per batch (starts for the adversarial searches come from these).
KEEP = 8


class Chunk(NamedTuple):
    """Chunk ``index`` of a run: ``count`` states from ``default_rng([seed, index])``."""

    index: int
    count: int


def chunks(samples: int) -> list[Chunk]:
    """The chunks of a run of ``samples`` states: all of :data:`CHUNK` states but the last."""
    return [Chunk(c, min(CHUNK, samples - c * CHUNK)) for c in range(-(-samples // CHUNK))]


@dataclass(frozen=True)
class SampleTask:
    """One task of the sampling stage (picklable): check ``chunks`` of ``seed``'s states on
    ``loops`` with the fixed ``nodes``-point rule; ``robot`` a Robot or its LoadOptions
    (:func:`ctpdc.parallel.worker_robot`); ``work`` the run's :class:`Workspace`."""

    loops: ClosedLoops
    robot: object
    seed: int
    nodes: int
    chunks: tuple
    work: Workspace


def tasks(loops: ClosedLoops, robot, seed: int, nodes: int, samples: int, workers: int) -> list[SampleTask]:
    """The tasks of a run: 4 per worker, sizes differing by one chunk at most, the larger
    ones first (the workers finish together); one :class:`Workspace` shared by all."""
    cs = chunks(samples)
    count = min(len(cs), 4 * max(1, workers))
    edges = [len(cs) * i // count for i in range(count + 1)]
    groups = sorted((cs[a:b] for a, b in zip(edges, edges[1:])), key=len, reverse=True)
    work = Workspace()
    return [SampleTask(loops, robot, seed, nodes, tuple(g), work) for g in groups]


def sample_task(task: SampleTask) -> list["BatchPart"]:
    """Draw the task's chunks and check them in batches of up to :data:`BATCH` states."""
    work = task.work.resident()
    robot = worker_robot(task.robot)
    out, batch, held = [], [], 0
    for j, (c, count) in enumerate(task.chunks):
        batch.append(task.loops.spec.domain.sample(count, np.random.default_rng([task.seed, c])))
        held += count
        if j + 1 == len(task.chunks) or held + task.chunks[j + 1].count > BATCH:
            states = (np.ascontiguousarray(np.concatenate(x)) for x in zip(*batch))
            out.append(check_batch(task.loops, robot, task.nodes, *states, work=work))
            batch, held = [], 0
    return out


class Extreme(NamedTuple):
    """A condition over a batch: the largest λ, its state x (4n,), the violations."""

    value: float
    state: np.ndarray
    violations: int


class Top(NamedTuple):
    """The largest values of a per-state quantity over a batch (k,), largest first, and their
    states (k, 4n): where the model searches start."""

    values: np.ndarray
    states: np.ndarray


def top(values: np.ndarray, X: np.ndarray, keep: int = KEEP) -> Top:
    """The ``keep`` largest of ``values`` (B,) (NaN last; the first of equal values first) and
    their rows of X (B, 4n), as fresh arrays."""
    i = np.argsort(-np.nan_to_num(values, nan=-np.inf), kind="stable")[:keep]
    return Top(values[i].copy(), X[i].copy())


class BatchPart(NamedTuple):
    """What one batch contributes (:func:`check_batch`).

    true_decay, true_plain, model_decay, model_plain : :class:`Extreme` of the four checks
    true_rate, model_rate : the smallest certified rate −μ/2 of each loop [1/s]
    top_mu (KEEP,), top_states (KEEP, 4n) : the true loop's largest μ and their states
    outside : states with θ outside the box; excess : largest excursion (≥ 0, × span)
    mass_outside : states with M(q) outside the mass model, or None
    held : the held loop at the run's rate (:class:`HeldPart`), or None without a rate
    theta_top : the largest θ excursions (× span) and their states (:class:`Top`)
    mass_top : the largest excursions of M(q) beyond the mass model (descriptor designs with
        one, :meth:`~ctpdc.verification.loop.ModelMass.excursion`), or None
    """

    true_decay: Extreme
    true_plain: Extreme
    model_decay: Extreme
    model_plain: Extreme
    true_rate: float
    model_rate: float
    top_mu: np.ndarray
    top_states: np.ndarray
    outside: int
    excess: float
    mass_outside: int | None
    held: "HeldPart | None" = None
    theta_top: Top | None = None
    mass_top: Top | None = None


class HeldPart(NamedTuple):
    """The held loop over a batch: the largest ρ and its state x (4n,), the states with
    ρ > e^{−2αT} (``violations``) and with ρ ≥ 1 (``diverging``)."""

    ratio: float
    state: np.ndarray
    violations: int
    diverging: int


def held_part(loops: ClosedLoops, f, X: np.ndarray, work: Workspace) -> HeldPart:
    """The :class:`HeldPart` of a batch (factors ``f``, state rows X (B, 4n))."""
    rho = loops.held(f, work)
    i = int(np.argmax(rho))
    limit = np.exp(-2.0 * loops.alpha * loops.period)
    return HeldPart(float(rho[i]), X[i].copy(), int(np.count_nonzero(~(rho <= limit))),
                    int(np.count_nonzero(~(rho < 1.0))))


def check_batch(loops: ClosedLoops, robot, nodes: int, Q, V, Qd, Vd, work: Workspace) -> BatchPart:
    """Check states (B, n) each on both loops; the large intermediates live in ``work`` and are
    reduced to a :class:`BatchPart` (fresh arrays only) before returning."""
    f = loops.factors(robot, Q, V, Qd, Vd, nodes, work)
    Ht, Hm, at = loops.normalized(f, work)
    X = np.concatenate([Q, V, Qd, Vd], axis=1)
    true = extremes(Ht, KEEP, loops.alpha, loops.L)
    model = true if Hm is Ht else extremes(Hm, 1, loops.alpha, loops.L)  # Hm is Ht: the same loop
    excess, inside = at.excess, at.mass_inside
    return BatchPart(*(Extreme(w.value, X[w.index], w.violations)
                       for w in (true.decay, true.plain, model.decay, model.plain)),
                     float(-0.5 * true.mu[0]), float(-0.5 * model.mu[0]), true.mu, X[true.top],
                     int(np.count_nonzero(~(excess <= 0.0))), float(np.maximum(excess.max(initial=-np.inf), 0.0)),
                     None if inside is None else int(np.count_nonzero(~inside)),
                     None if loops.period is None else held_part(loops, f, X, work), top(excess, X),
                     None if inside is None else mass_top(loops, f.M, inside, X))


#: For the mass ball, the excursion ‖M0^{-1/2}(M − M0)M0^{-1/2}‖₂ − δ costs an eigenvalue problem
#: per state (2.9 µs on Panda, about a fifth of its per-state Pinocchio work in a tube design):
#: only every this-many-th state of a batch, and every state found outside, is ranked for the
#: search's starts. Membership itself is exact at every state (Cholesky tests in the loop).
MASS_RANK_STRIDE = 16


def mass_top(loops: ClosedLoops, M: np.ndarray, inside: np.ndarray, X: np.ndarray) -> Top:
    """The :class:`Top` of M(q)'s excursion beyond the mass model over a batch (M (B, n, n),
    ``inside`` (B,) exact membership, X (B, 4n)): every state for the polytope, for the ball
    the states outside and every :data:`MASS_RANK_STRIDE`-th one."""
    if not loops.mass.ball:
        return top(loops.mass.excursion(M), X)
    idx = np.union1d(np.flatnonzero(~inside), np.arange(0, len(M), MASS_RANK_STRIDE))
    return top(loops.mass.excursion(M[idx]), X[idx])


class Sampled(NamedTuple):
    """The sampling stage's results (:func:`combine`): the four :class:`ConditionCheck`,
    the smallest certified rates, θ and M(q) outside their models, the true loop's
    largest μ with their states (top_mu (k,), top_states (k, 4n), k = KEEP per batch), and the
    largest excursions beyond the models with their states (:class:`Top`, KEEP per batch;
    ``mass_top`` None without a mass model)."""

    true_decay: ConditionCheck
    true_plain: ConditionCheck
    model_decay: ConditionCheck
    model_plain: ConditionCheck
    true_rate: float
    model_rate: float
    theta_outside: int
    theta_excess: float
    mass_outside: int | None
    top_mu: np.ndarray
    top_states: np.ndarray
    held: HeldCheck | None = None
    theta_top: Top | None = None
    mass_top: Top | None = None


def combine(parts: list[BatchPart], alpha: float, samples: int, rate: float | None = None) -> Sampled:
    """Reduce the parts of a run, in task order (the first of equal maxima wins); ``rate`` [Hz]:
    the held loop's, when the parts have it."""
    def check(field, system, a):
        worst = max((getattr(p, field) for p in parts), key=lambda e: e.value)
        return ConditionCheck(system, a, worst.value, State.of_row(worst.state),
                              sum(getattr(p, field).violations for p in parts), samples)

    return Sampled(check("true_decay", "true", alpha), check("true_plain", "true", 0.0),
                   check("model_decay", "model", alpha), check("model_plain", "model", 0.0),
                   min(p.true_rate for p in parts), min(p.model_rate for p in parts),
                   sum(p.outside for p in parts), max(p.excess for p in parts),
                   None if parts[0].mass_outside is None else sum(p.mass_outside for p in parts),
                   np.concatenate([p.top_mu for p in parts]), np.concatenate([p.top_states for p in parts]),
                   _held(parts, alpha, samples, rate), _top([p.theta_top for p in parts]),
                   _top([p.mass_top for p in parts]))


def _top(tops: list) -> Top | None:
    if tops[0] is None:
        return None
    return Top(np.concatenate([t.values for t in tops]), np.concatenate([t.states for t in tops]))


def _held(parts, alpha, samples, rate) -> HeldCheck | None:
    if rate is None or parts[0].held is None:
        return None
    worst = max((p.held for p in parts), key=lambda h: h.ratio)
    return HeldCheck(float(rate), alpha, worst.ratio, State.of_row(worst.state),
                     sum(p.held.violations for p in parts), sum(p.held.diverging for p in parts), samples)
