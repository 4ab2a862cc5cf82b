"""Pipeline stage 5: a posteriori verification of a design on the TRUE closed loop.

With u = F(θ) ē, θ = θ(N1, N2) the scheduled parameters, the real error system is
(shared/DESIGN.md §5, §7; e = q_d − q, ē = [e; ė])

    d/dt ē = D(q) (A(q̄) + B F(θ)) ē,   A = [[0, I], [−N1, −N2]],   D(q) = diag(I, M(q)⁻¹),

with N1, N2 the exact factorization at q̄ = (q, v, q_d, v_d) and M the robot's
mass matrix. V = ēᵀ P ē satisfies V̇ ≤ −2αV at q̄ for every ē iff

    λ(q̄) = λ_max(He(P D (A + B F)) + 2αP) ≤ 0,     He(X) = X + Xᵀ.

:func:`verify` samples Ω (``design.domain``), evaluates λ for the claimed α
(``design.alpha``) and for α = 0 (plain V̇ < 0), on the true loop and on the
design's model, counts θ outside the model's box, then maximizes λ by a
bounded local search from the worst samples, and searches the same way for states where the
robot leaves the design's model (θ outside its box; for descriptor designs M(q) outside the
mass model): the certificate covers only the model, so a verification holds only where the
robot stays in it (:attr:`Verification.model_holds`). The model check uses the
design's model matrix A(θ) at the actual θ, with D = I for ``inertia="ignore"``
(what the paper's Theorem 1 certifies) and, for ``inertia="descriptor"`` (whose
LMIs include M(q)), D = diag(I, M̃⁻¹) with M̃ the mass model's reconstruction of
M(q) (the real M for the norm-bounded ball, whose set contains it where
‖M0^{-1/2}(M(q) − M0)M0^{-1/2}‖₂ ≤ δ), so the gap between what the design assumed and
what the robot does is visible. Each check also gives the decay rate V certifies at
the state, rate = −½ λ_max(L⁻¹ H L⁻ᵀ) with P = L Lᵀ, H = He(P D (A + B F)):
V̇ ≤ −2·rate·V, and the claimed condition holds there iff rate ≥ α.

For the acceleration law (inertia "scheduled", DESIGN.md §9) the true loop is
d/dt ē = (A(q̄) + B F(θ)) ē with A = [[0, I], [−M⁻¹N1, −M⁻¹N2]] (D = I) and θ read from
M(q)⁻¹N1, M(q)⁻¹N2; the model's loop is then the true one wherever θ is in the box.

**The held loop at a rate** (:mod:`.held`): with ``rate`` (the design's own by default), u is
held over each period T = 1/rate and, with the plant frozen at each sampled state for one
period, ē_k ↦ Φ ē_k; verify computes ρ = λ_max(L⁻¹ΦᵀPΦL⁻ᵀ) (V(ē_{k+1}) ≤ ρ V(ē_k)) at every
sampled state and, with the adversarial search, maximizes it from the worst sample, and reports
the held decay rate α_T = −ln(ρ)/(2T). ``Verification.holds`` then also requires α_T ≥ α.
What it proves: the frozen-plant sampled-data loop contracts V at α_T at the checked states;
not the loop whose state moves during a period, nor states between samples.

N1, N2 use a fixed Gauss–Legendre node count chosen once per run on pilot states by the
dynamics core (:func:`choose_nodes`); the adversarial worst state is re-evaluated with the
adaptive :func:`ctpdc.factorize`. Per state the work is m calls of Pinocchio's RNEA
derivatives and one crba (:meth:`ctpdc.dynamics.Dynamics.factors`); everything else is
batched. The design is validated once (:func:`ctpdc.scheduling.controller_spec`), and θ,
the box and F(θ) are its :class:`~ctpdc.scheduling.Scheduler`'s.

The stage, module by module:

- :mod:`.report`: the results (:class:`Verification`, :class:`ConditionCheck`,
  :class:`AdversarialSearch`, :class:`State`, :class:`StateValues`) and their JSON;
- :mod:`.plan`: the sampling plan (chunks, seeding ``default_rng([seed, c])``, tasks,
  batches, the combination of their parts);
- :mod:`.loop`: the closed loops (true and model) and the matrices the checks test;
- :mod:`.proofs`: worst values and violation counts by Cholesky tests;
- :mod:`.held`: the held loop at a control rate (Φ, ρ, a batched matrix exponential);
- :mod:`.adversarial`: the local searches (the claimed λ, the held loop, the model's excursions);
- :mod:`.ultimate`: a design for uncertain inertial parameters: its ultimate bound V̇ ≤ −2α(V − V∞) and
  the disturbance's bounds checked on the true plant with sampled parameters as well as states
  (:class:`BoundCheck`; ``Verification.holds`` then requires it);
- :mod:`.workspace`: the work arrays kept across batches;
- this module: :func:`verify`, :func:`evaluate`.
"""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np

from ..dynamics import Factors, choose_nodes, dynamics_of
from ..errors import InputError
from ..factorization import factorize_batch
from ..parallel import cpu_count, parallel_map
from ..scheduling import controller_spec
from .adversarial import EVALUATIONS_PER_DIMENSION, SearchTask, local_search, model_tasks, starts
from .loop import ClosedLoops
from .plan import BATCH, CHUNK, KEEP, combine, sample_task, tasks
from .report import (AdversarialSearch, BoundCheck, ConditionCheck, HeldCheck, ModelSearch, State, StateValues,
                     Verification)
from .ultimate import BOUND_STATES, PARAMETER_POINTS, check_bound

__all__ = ["Verification", "ConditionCheck", "AdversarialSearch", "ModelSearch", "HeldCheck", "BoundCheck", "State",
           "StateValues", "verify",
           "evaluate", "held_rate",
           "choose_nodes", "CHUNK", "BATCH", "KEEP", "ADVERSARIAL_STARTS"]

#: What θ is computed from here: N1, N2 (torque law) or M(q)⁻¹N1, M(q)⁻¹N2 (acceleration law).
FEEDS = ("N", "MinvN")
#: Starts of the adversarial search.
ADVERSARIAL_STARTS = 8


def evaluate(design, robot, q, v, q_d, v_d, *, nodes: int | None = None) -> StateValues:
    """λ_max of the four checks at given states (B, n) (or one state (n,)).

    ``nodes=None`` uses the adaptive :func:`ctpdc.factorize_batch`; an integer fixes the
    Gauss–Legendre node count (as :func:`verify` does after choosing it).
    """
    loops = ClosedLoops(controller_spec(design, robot, caller="evaluate", feeds=FEEDS))
    n = loops.n
    arrs = [np.atleast_2d(np.asarray(x, float)) for x in (q, v, q_d, v_d)]
    if any(a.ndim != 2 or a.shape[1] != n for a in arrs) or len({a.shape[0] for a in arrs}) != 1:
        raise InputError(f"evaluate: q, v, q_d, v_d must all have shape (B, {n}) or ({n},)")
    if nodes is not None and (int(nodes) != nodes or nodes < 1):
        raise InputError(f"evaluate: nodes must be a positive integer or None, got {nodes}")
    return loops.values(_factors(loops, robot, arrs, nodes))


def _factors(loops: ClosedLoops, robot, arrs, nodes: int | None) -> Factors:
    """N1, N2 and M at the states ``arrs`` (Q, V, Qd, Vd): adaptive (``nodes`` None) or fixed."""
    if nodes is not None:
        return loops.factors(robot, *(np.ascontiguousarray(a) for a in arrs), int(nodes))
    fb = factorize_batch(robot, *arrs)
    return Factors(np.stack([fb.N1, fb.N2], axis=1), dynamics_of(robot).mass(np.ascontiguousarray(arrs[0])))


#: Evaluations of the held loop's adversarial search, per dimension of Ω (4n): one start.
HELD_EVALUATIONS_PER_DIMENSION = 20


def held_rate(design, rate="design") -> float | None:
    """The rate [Hz] verify checks the held loop at: the design's own (``rate="design"``, None for
    a continuous-time design), none (``rate=None``), or a positive number."""
    if isinstance(rate, str) and rate == "design":
        r = getattr(design, "rate", None)
        return None if r is None else float(r)
    if rate is None:
        return None
    if isinstance(rate, bool) or not isinstance(rate, (int, float, np.integer, np.floating)) \
            or not math.isfinite(float(rate)) or rate <= 0:
        raise InputError(f"verify: rate must be a positive number [Hz], 'design' or None, got {rate!r}")
    return float(rate)


def verify(design, robot, *, samples: int = 100_000, seed: int = 0, adversarial: bool = True,
           n_jobs: int | None = None, backend: str | None = None, progress: bool = False,
           rate="design", parameters=None, bound_states: int = BOUND_STATES,
           parameter_points: int = PARAMETER_POINTS, accelerations=None) -> Verification:
    """Check a design on the true closed loop d/dt ē = D(q)(A + B F) ē (module docstring).

    Parameters
    ----------
    design : a ctpdc Design (P, alpha, gain_kind, F, model, domain, inertia, formulation)
    robot : the Robot the design is for (its real M(q) and N(q, v) are used)
    samples : uniform states of ``design.domain`` to check (≥ 1)
    seed : non-negative integer; chunk c uses ``default_rng([seed, c])``
    adversarial : run the bounded local searches: of the claimed λ from the worst samples, of the
        held loop's ratio, and of the robot's excursions beyond the design's model
    n_jobs, backend : parallel execution (:func:`ctpdc.parallel.parallel_map`); results
        do not depend on them
    progress : show a progress bar on a terminal
    rate : the control rate [Hz] of the held-loop check (:mod:`.held`): "design" (default) the
        design's own rate (none for a continuous-time design), None no held check, or a number
    parameters : a design for uncertain inertial parameters (``design.ultimate``): the
        :class:`~ctpdc.embedding.payload.ParameterSet` its ultimate bound is checked for (:mod:`.ultimate`;
        default the design's own; a wider set shows what the design does not cover)
    bound_states, parameter_points : the bound check's states and parameter points (each state with
        every point)
    accelerations : (lo, hi) (n,) each [rad/s²]: the desired accelerations of the bound check (default:
        the domain's desired-acceleration box if it has one, else a_d = 0; on a path tube the path's
        a_d at each state, and this is not used)

    Returns a :class:`Verification`; ``worst_eigenvalue`` and ``violation_fraction``
    refer to the claimed condition V̇ ≤ −2·design.alpha·V on the true loop; ``held`` to the
    held loop at the rate; ``theta_search``, ``mass_search`` to the model searches; ``holds``
    requires the condition, the held loop and that the robot stays in the model (no sampled
    θ or M(q) outside it, no searched excursion > 0).
    """
    if isinstance(samples, bool) or not isinstance(samples, (int, np.integer)) or samples < 1:
        raise InputError(f"verify: samples must be a positive integer, got {samples!r}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise InputError(f"verify: seed must be a non-negative integer, got {seed!r}")
    if not isinstance(adversarial, bool):
        raise InputError(f"verify: adversarial must be True or False, got {adversarial!r}")
    samples, seed = int(samples), int(seed)
    t0 = time.perf_counter()
    spec = controller_spec(design, robot, caller="verify", feeds=FEEDS)
    loops = ClosedLoops(spec, held_rate(design, rate))
    nodes, node_error = choose_nodes(robot, spec.domain, seed=seed)
    ref = robot.options
    workers = cpu_count() if n_jobs in (None, -1) else int(n_jobs) if isinstance(n_jobs, int) else 1
    t1 = time.perf_counter()
    parts = [p for r in parallel_map(sample_task, tasks(loops, ref, seed, nodes, samples, workers), n_jobs=n_jobs,
                                     backend=backend, progress=progress, description="verify: sampling")
             for p in r]
    t_sampling = time.perf_counter() - t1
    s = combine(parts, loops.alpha, samples, loops.control_rate)
    held = s.held

    adv = theta_search = mass_search = None
    if adversarial:
        first = s.true_decay.worst_state.row()  # the worst λ, then the smallest certified rates
        todo = [SearchTask(loops, ref, nodes, x, EVALUATIONS_PER_DIMENSION * 4 * spec.n)
                for x in starts(first, s.top_mu, s.top_states, ADVERSARIAL_STARTS)]
        found = parallel_map(local_search, todo, n_jobs=n_jobs, backend=backend, progress=progress,
                             description="verify: adversarial search")
        best = max(found, key=lambda r: r.value)
        st = State.of_row(best.state)
        ev = loops.values(_factors(loops, robot, [a[None] for a in st.arrays()], None))  # adaptive rule
        adv = AdversarialSearch(len(todo), sum(r.evaluations for r in found), float(ev.true_decay[0]), st,
                                s.true_decay.worst, bool(ev.inside[0]))
        if held is not None:  # one start, the sampled worst ratio; re-evaluated with the adaptive rule
            task = SearchTask(loops, ref, nodes, held.worst_state.row(), HELD_EVALUATIONS_PER_DIMENSION * 4 * spec.n,
                              "held")
            hs = State.of_row(local_search(task).state)
            rho = float(loops.held(_factors(loops, robot, [a[None] for a in hs.arrays()], None))[0])
            held = dataclasses.replace(held, searched_ratio=rho, searched_state=hs)
        if spec.scheduler.p:
            theta_search = _model_search(loops, robot, ref, nodes, "theta", s.theta_top, seed, n_jobs, backend,
                                         progress)
        if s.mass_top is not None:
            mass_search = _model_search(loops, robot, ref, nodes, "mass", s.mass_top, seed, n_jobs, backend,
                                        progress)
    bound = _bound(design, loops, robot, parameters, bound_states, parameter_points, seed, nodes, accelerations)
    total = time.perf_counter() - t0
    return Verification(loops.alpha, s.true_decay, s.true_plain, s.model_decay, s.model_plain, s.true_rate,
                        s.model_rate, s.theta_outside, s.theta_excess, s.mass_outside, adv, samples, seed, nodes,
                        node_error, total, t_sampling, samples / t_sampling if t_sampling > 0 else math.inf,
                        n_jobs, backend, spec.inertia, str(getattr(design, "formulation", "")), spec.gain_kind,
                        held, theta_search, mass_search, bound)


def _bound(design, loops: ClosedLoops, robot, parameters, states, points, seed, nodes, accelerations):
    """The ultimate bound's check (:mod:`.ultimate`) of a design for uncertain inertial parameters, else None."""
    ultimate = getattr(design, "ultimate", None)
    if ultimate is None:
        if parameters is not None:
            raise InputError("verify: parameters= is for a design with an ultimate bound (uncertain inertial "
                             "parameters: payload_mass or inertia_error)")
        return None
    for name, x in (("bound_states", states), ("parameter_points", points)):
        if isinstance(x, bool) or not isinstance(x, (int, np.integer)) or x < 1:
            raise InputError(f"verify: {name} must be a positive integer, got {x!r}")
    if accelerations is None and design.domain.has_accelerations:  # the domain's a_d box
        accelerations = (design.domain.ad_lower, design.domain.ad_upper)
    return check_bound(loops, robot, ultimate, parameters=parameters, states=int(states), points=int(points),
                       seed=seed, nodes=nodes, accelerations=accelerations)


def _model_search(loops: ClosedLoops, robot, ref, nodes: int, model: str, top, seed: int, n_jobs, backend,
                  progress) -> ModelSearch:
    """The search for states where the robot leaves the design's model (``model`` 'theta' or
    'mass', :func:`.adversarial.model_tasks`) from the sampled largest excursions ``top``
    (:class:`.plan.Top`); the best state is re-evaluated with the adaptive factorization."""
    todo = model_tasks(loops, ref, nodes, model, top.values, top.states, seed)
    found = parallel_map(local_search, todo, n_jobs=n_jobs, backend=backend, progress=progress,
                         description=f"verify: {'θ' if model == 'theta' else 'M(q)'} outside the model")
    best = max(found, key=lambda r: -np.inf if np.isnan(r.value) else r.value)
    st = State.of_row(best.state)
    f = _factors(loops, robot, [a[None] for a in st.arrays()], None)
    excess = loops.theta_excursion(f) if model == "theta" else loops.mass_excursion(f)
    return ModelSearch(model, float(excess[0]), st, loops.worst_parameter(model, f),
                       model == "theta" or not loops.mass.ball, float(np.nanmax(top.values)), len(todo),
                       sum(r.evaluations for r in found))
