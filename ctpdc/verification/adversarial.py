"""The adversarial searches: bounded local maximization of the claimed λ on the true loop, and
of the robot's excursion beyond the design's model.

λ(q̄) = λ_max(He(P D (A + B F)) + 2αP) is maximized over Ω from a few starts (the sampled
worst state, then the states of the smallest certified rates), on the unit-cube
parametrization of Ω (:class:`UnitBox`): L-BFGS-B with forward-difference gradients, each
gradient one batch of 4n + 1 states, then a derivative-free Powell polish (λ_max is not
smooth where the largest eigenvalue is multiple). N1, N2 use the run's fixed node count;
:func:`ctpdc.verification.verify` re-evaluates the best state found with the adaptive rule.

The model searches (objectives 'theta' and 'mass', :func:`model_tasks`) maximize, by the same
:func:`local_search` with L-BFGS-B only (its batched gradients; a Powell pass costs one state
per evaluation and the excursion is a max of smooth entries, which the multistart covers),

    g(q̄) = max_k max(θ_k − upper_k, lower_k − θ_k) / span_k          (θ from N1, N2 or
                                                                      M(q)⁻¹N1, M(q)⁻¹N2)

and, for descriptor designs with a mass model, how far M(q) leaves it
(:meth:`~ctpdc.verification.loop.ModelMass.excursion`): g > 0 where the robot leaves the model
the certificate was made for. They start from the sampled states of the largest excursion and
from :data:`MODEL_RANDOM_STARTS` states drawn from ``default_rng([seed, 0, 1])`` (the sampling
chunks draw from two-word seeds [seed, c]), so they are deterministic given the seed.

This module owns :class:`UnitBox`, :func:`starts`, :class:`SearchTask`, :func:`local_search`,
its result :class:`Found`, :func:`model_tasks` and the search budgets.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from ..dynamics import Factors, dynamics_of
from ..parallel import worker_robot
from .loop import ClosedLoops

__all__ = ["UnitBox", "starts", "SearchTask", "Found", "local_search", "model_tasks", "EVALUATIONS_PER_DIMENSION",
           "MODEL_EVALUATIONS_PER_DIMENSION", "MODEL_SAMPLED_STARTS", "MODEL_RANDOM_STARTS", "OBJECTIVES"]

#: Budget of λ evaluations per dimension of the search (4n dimensions).
EVALUATIONS_PER_DIMENSION = 60
#: Budget of the model searches per start and dimension (4n dimensions).
MODEL_EVALUATIONS_PER_DIMENSION = 40
#: Starts of each model search from the sampled states of the largest excursion ...
MODEL_SAMPLED_STARTS = 4
#: ... and from seeded random states of Ω.
MODEL_RANDOM_STARTS = 2
#: What a :class:`SearchTask` maximizes (:class:`SearchTask`).
OBJECTIVES = ("claimed", "held", "theta", "mass")
#: Forward-difference step on the unit cube.
_STEP = 1e-6


class UnitBox:
    """Unit-cube parametrization u ∈ [0, 1]^{4n} of Ω: exact for a box domain (u ↦ q, v,
    q_d, v_d); for a tube, u ↦ (q_d, v_d, e, ė) with q = clip(q_d − e) into the state box
    (and v likewise), which stays in Ω."""

    def __init__(self, domain):
        self.d, n = domain, domain.n
        self.n = n
        if domain.is_tube:
            self.lo = np.concatenate([domain.qd_lower, domain.vd_lower, -domain.e_max, -domain.edot_max])
            self.hi = np.concatenate([domain.qd_upper, domain.vd_upper, domain.e_max, domain.edot_max])
        else:
            self.lo = np.concatenate([domain.q_lower, domain.v_lower, domain.q_lower, domain.v_lower])
            self.hi = np.concatenate([domain.q_upper, domain.v_upper, domain.q_upper, domain.v_upper])
        self.span = np.where(self.hi > self.lo, self.hi - self.lo, 1.0)

    def state(self, u) -> tuple:
        """(q, v, q_d, v_d), each (n,), at u (4n,) (clipped into the cube)."""
        x = self.lo + np.clip(u, 0.0, 1.0) * (self.hi - self.lo)
        n = self.n
        if not self.d.is_tube:
            return x[:n], x[n:2 * n], x[2 * n:3 * n], x[3 * n:]
        qd, vd, e, ed = x[:n], x[n:2 * n], x[2 * n:3 * n], x[3 * n:]
        ql, qh, vl, vh = self.d.state_box()
        return np.clip(qd - e, ql, qh), np.clip(vd - ed, vl, vh), qd, vd

    def unit(self, x) -> np.ndarray:
        """u (4n,) of a state row x = [q, v, q_d, v_d] (4n,), clipped into the cube."""
        n = self.n
        q, v, qd, vd = x[:n], x[n:2 * n], x[2 * n:3 * n], x[3 * n:]
        y = np.concatenate([qd, vd, qd - q, vd - v] if self.d.is_tube else [q, v, qd, vd])
        return np.clip((y - self.lo) / self.span, 0.0, 1.0)


def starts(first: np.ndarray, mu: np.ndarray, states: np.ndarray, count: int) -> list[np.ndarray]:
    """Up to ``count`` distinct start rows (4n,): ``first`` (the sampled worst λ), then the
    ``states`` (k, 4n) in order of decreasing μ (k,) (the smallest certified rates)."""
    out = [first]
    for i in np.argsort(mu)[::-1]:
        if len(out) >= count:
            break
        if not any(np.array_equal(states[i], x) for x in out):
            out.append(states[i])
    return out


@dataclass(frozen=True)
class SearchTask:
    """One local search (picklable): from the state row ``start`` (4n,), at most about
    ``budget`` evaluations on ``loops`` with the fixed ``nodes``-point rule; ``robot`` a
    Robot or its LoadOptions; ``objective`` 'claimed' (λ_max(H + 2αP), the continuous-time
    condition), 'held' (ln ρ / 2T of the held loop at the loops' rate, :meth:`ClosedLoops.held_decay`),
    'theta' (θ's excursion beyond the box × span, :meth:`ClosedLoops.theta_excursion`) or 'mass'
    (M(q)'s beyond the mass model, :meth:`ClosedLoops.mass_excursion`); ``polish``: end with the
    derivative-free Powell pass (one state per evaluation), else spend the budget on L-BFGS-B."""

    loops: ClosedLoops
    robot: object
    nodes: int
    start: np.ndarray
    budget: int
    objective: str = "claimed"
    polish: bool = True


    def __post_init__(self):
        if self.objective not in OBJECTIVES:
            raise ValueError(f"SearchTask: objective must be one of {OBJECTIVES}, got {self.objective!r}")


class Found(NamedTuple):
    """A local search's result: the largest value found, its state row x (4n,), evaluations made."""

    value: float
    state: np.ndarray
    evaluations: int


def local_search(task: SearchTask) -> Found:
    """Maximize the task's objective from ``task.start`` (module docstring)."""
    from scipy.optimize import minimize
    loops, nodes = task.loops, task.nodes
    robot = worker_robot(task.robot)
    box = UnitBox(loops.spec.domain)
    dim = 4 * loops.n
    count = [0]
    if task.objective == "mass":  # M(q) only: no factorization
        dyn = dynamics_of(robot)
        value = lambda st: loops.mass_excursion(Factors(None, dyn.mass(st[0])))  # noqa: E731
    else:
        of = {"claimed": loops.claimed, "held": loops.held_decay, "theta": loops.theta_excursion}[task.objective]
        value = lambda st: of(loops.factors(robot, *st, nodes))  # noqa: E731

    def lam(U):
        count[0] += len(U)
        return value([np.stack(a) for a in zip(*(box.state(u) for u in U))])

    def f_grad(u):
        u = np.clip(u, 0.0, 1.0)
        step = np.where(u + _STEP <= 1.0, _STEP, -_STEP)
        val = lam(np.vstack([u, u + np.diag(step)]))
        return -val[0], -(val[1:] - val[0]) / step

    def f(u):
        return -float(lam(np.clip(u, 0.0, 1.0)[None, :])[0])

    u0 = box.unit(task.start)
    best_u, best = u0, f(u0)
    share = 2 if task.polish else 1  # of the budget, L-BFGS-B's: a half, or all of it
    res = minimize(f_grad, u0, jac=True, method="L-BFGS-B", bounds=[(0.0, 1.0)] * dim,
                   options={"maxfun": max(10, task.budget // (share * (dim + 1)))})
    if res.fun < best:
        best_u, best = np.clip(res.x, 0.0, 1.0), float(res.fun)
    if not task.polish:
        return Found(-best, np.concatenate(box.state(best_u)), count[0])
    rest = max(task.budget - count[0], 4 * dim)
    res = minimize(f, best_u, method="Powell", bounds=[(0.0, 1.0)] * dim,
                   options={"maxfev": rest, "xtol": 1e-6, "ftol": 1e-12})
    if res.fun < best:
        best_u, best = np.clip(res.x, 0.0, 1.0), float(res.fun)
    return Found(-best, np.concatenate(box.state(best_u)), count[0])


def model_tasks(loops: ClosedLoops, robot, nodes: int, objective: str, values: np.ndarray, states: np.ndarray,
                seed: int) -> list[SearchTask]:
    """The local searches of one model search ('theta' or 'mass'): from the
    :data:`MODEL_SAMPLED_STARTS` distinct sampled states of the largest excursion (``values``
    (k,), ``states`` (k, 4n)) and :data:`MODEL_RANDOM_STARTS` states of Ω drawn from
    ``default_rng([seed, 0, 1])``; each start's budget is
    :data:`MODEL_EVALUATIONS_PER_DIMENSION` · 4n evaluations."""
    values = np.nan_to_num(values, nan=-np.inf)
    rows = starts(states[int(np.argmax(values))], values, states, MODEL_SAMPLED_STARTS)
    drawn = loops.spec.domain.sample(MODEL_RANDOM_STARTS, np.random.default_rng([seed, 0, 1]))
    rows += list(np.concatenate(drawn, axis=1))
    budget = MODEL_EVALUATIONS_PER_DIMENSION * 4 * loops.n
    return [SearchTask(loops, robot, nodes, x, budget, objective, polish=False) for x in rows]
