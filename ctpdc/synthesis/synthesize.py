"""``ctpdc.design``: convex model → LMIs → solve → unscale → numpy check → region of attraction.

Options: ``design(robot, *, options=None, domain, bounds, model, mass_model, desired_range,
quiet, **changes)``. The options of a design are one :class:`~ctpdc.synthesis.DesignOptions`
(every field's meaning, default, unit and check written once there); ``changes`` are any of
its fields as keywords, overriding ``options`` (``design(robot, alpha=0.8, mu=200.0, e0=e0)``
keeps working). They are not a pass-through: :meth:`DesignOptions.build` turns them into the
options object at once and an unknown name is an :class:`~ctpdc.synthesis.OptionError`
listing the valid ones; ``inspect.signature(design)`` lists every option with its default.
Listing the fields again as explicit keywords here would describe each option twice, and a
new option would have to be added to this signature too. The other parameters are the
design's data (robot, domain, precomputed bounds and models), not options.

The law (``law``): 'torque' is the paper's (θ from N1, N2 by :func:`ctpdc.sector_bounds`);
'acceleration' (DESIGN.md §9) takes θ from M(q)⁻¹N1, M(q)⁻¹N2 (bounds by
:func:`~ctpdc.embedding.acceleration_bounds` over Ω, the model's ``feeds`` 'MinvN'), whose
loop d/dt ē = (A(θ) + B F(θ)) ē is exact, so the explicit LMIs certify the true loop while
θ stays in its box; its inertia is 'scheduled' and no mass model is built. With a ``rate``
the design also bounds every frozen closed-loop eigenvalue, |λ|·T < speed, and cond(X)
(:mod:`.lmi`); ``options["frozen_modes"]`` reports the fastest mode found at the vertices or
at sampled θ (:func:`_frozen_modes`, numpy eigenvalues), and the message states what is
certified. The held loop at the rate is not checked here (that is :func:`ctpdc.verify`'s
job). ``roa`` adds X_ii ≤ b_i² for the error box of the domain and ``desired_range``.

Automatic formulation (``formulation="auto"``): ``vertex`` when the number of
vertex LMIs 2^(p + r) is at most 1024 (p scheduled parameters of A, r of M(q)
for the descriptor form; r = 0 otherwise), else ``cube``. ``paper`` is never
chosen automatically (it is equivalent to ``vertex`` and 1.5^p times larger).

Default inertia: ``descriptor`` (the certificate includes M(q)), except for
``formulation="paper"``, which is Theorem 1 as printed and uses ``ignore``.
The descriptor form needs a convex model of M(q) whose matrices are all positive
definite. ``mass="auto"`` (default) uses the polytope of :func:`~ctpdc.embedding.mass_model`
when all its vertices are positive definite (tighter; typical for 2-joint arms), else the
norm-bounded ball of :func:`~ctpdc.embedding.mass_ball` (M0 + M0^½ Δ M0^½, ‖Δ‖ ≤ δ < 1,
always positive definite), handled by Petersen's lemma in the LMIs. Which one, and why, is
``options["mass_model"]``. When no model can be built the design is returned uncertified
(status 'unknown', the reason in its message) instead of raising.

Held-loop margin (a ``rate`` with law 'acceleration', every objective but ``max_alpha``): the
continuous certificate does not bound the loop as it runs, with u held over T = 1/rate. So the
held map Φ(θ) = E11 + E12 F(θ) of :mod:`ctpdc.verification.held` (A(θ) frozen over the period;
for this law Φ depends on θ alone) is evaluated at the θ of 2,000 sampled states of the domain
(the states verify samples; without a robot: the vertices, or random θ and corners of the box),
with the design's P; while its decay α_T = −ln ρ / 2T falls short of α the LMIs are posed
again at α_c = α_c + 1.5 (α − α_T) + 0.01 α (:func:`_held_margin`, at most 3 times). The design
claims α (the certificate at α_c implies it) and records ``options["held"]``: α_c, the smallest
α_T found, where, the tries. What it proves: V̇ ≤ −2αV for the true loop while θ stays in its box,
and, at every checked θ, V(ē_{k+1}) ≤ e^{−2αT} V(ē_k) for the held loop frozen at θ; it is a
sampled check of Ω (verify's, on fewer states), not a proof for every θ, and says nothing of the
state's motion within a period (verify's caveat). Why not a margin derived from the disk: in
the P-norm the disk gives ‖A + BF‖_P < r, and the held error is O(T² ‖BF‖_P r), which at
|λ|T ≈ 0.3 is ~10× the decay per period αT — a bound of that kind asks for α_c ≈ α + 50 1/s.

Objectives: ``min_gain`` (:mod:`.lmi`: the smallest certified bound on the noise power the gains
inject, E‖R^½ F(θ) n‖² for measurement noise of scales ``gain_noise_q``, ``gain_noise_v``; R the
mean of M(q)² over the domain for the acceleration law with ``gain_torque``, so that the bound is
on the torque noise; ``options["gain_bound"]``). ``feasibility`` (the paper), ``min_mu`` (μ is a variable; when the
optimum is reached only at reduced accuracy, a feasibility solve at μ(1 + 1e-3)
gives the certified design), ``max_alpha`` (bisection on α: α multiplies X, so
the problem is quasi-convex, not convex), ``min_bound`` (uncertain inertial parameters: the
smallest ultimate bound, Σ_i X_ii over the position rows; at reduced accuracy likewise a
feasibility solve with that sum capped at 1 + 1e-3 times the value found). An infeasible request is diagnosed:
the smallest feasible μ at the requested α (one solve) and the largest feasible
α at the requested μ (a short bisection) go to ``options["diagnosis"]`` and the
message says which option to relax. "Infeasible" is the solver's verdict on
the posed problem (for the descriptor form that includes the entry bound
``aux_bound`` on its multipliers, see :func:`~ctpdc.synthesis.lmi.build_problem`).

Uncertain inertial parameters (``payload_mass``, ``inertia_error``; issue #18): the disturbance's
bounds (:class:`~ctpdc.embedding.payload.Disturbance`: d̄, δ, W over the domain and the parameter set,
given as ``disturbance=`` or computed by :func:`ctpdc.embedding.payload.disturbance_bounds`) enter the
ultimate-bound LMIs (:mod:`.lmi`), re-checked in numpy (:func:`~.check.check_ultimate_bound`); the
design records them, V∞ and the bound per joint as :class:`~ctpdc.synthesis.design.UltimateBound`
(``Design.ultimate``), and is certified only when, besides the LMIs, its ellipsoid {V ≤ V∞} lies in
the domain's error box (the region of attraction's level c ≥ V∞; the LMIs X_ii ≤ κ b_i² ask for it),
so that every trajectory from {V ≤ c} stays where the bounds hold.

Messages: every suggestion of a design's message that is an option is a
:class:`~ctpdc.errors.Setting` of [design] (with its flag when the command line has one), and
a change of the domain a :class:`~ctpdc.errors.Spelling` (a ``Domain`` in the API, the
[domain] keys in a file); the message is an :class:`~ctpdc.errors.Advice` kept as
``Design.advice``, so that each front end shows it in its own syntax (``Design.message_in``).
"""

from __future__ import annotations

import dataclasses
import math
import sys
import time

import numpy as np

from ..dynamics import dynamics_of
from ..embedding.domain import Domain
from ..embedding.mass import MassBall, MassPolytope
from ..errors import Advice, InputError, ModelError, Setting, Spelling
from .check import check_certificate, check_gain_bound, check_rate_region, check_ultimate_bound
from .design import Design, UltimateBound
from .lmi import GainStates, LMIProblem, build_problem, solve_problem
from .options import DesignOptions, option_specs, with_option_keywords
from .roa import error_box as roa_error_box, region_of_attraction

__all__ = ["design", "AUTO_VERTEX_LIMIT"]

#: ``auto`` picks ``vertex`` while 2^(p + r) ≤ this, else ``cube``.
AUTO_VERTEX_LIMIT = 1024
#: The smallest α [1/s] the bisections try for an ultimate bound (V∞ = Σν/(2α) needs α > 0).
BOUND_ALPHA_FLOOR = 1e-3
#: relative increase of μ (or of Σ X_ii for 'min_bound') when the optimum is only reached at reduced accuracy
MIN_MU_RELAX = 1e-3


#: Design options with a command-line flag (the others are suggested as [design] keys).
_FLAGGED = frozenset(o.name for o in option_specs() if o.flag)
#: The domain changes a message suggests (no flag: a config's [domain] keys, a Domain in the API).
SMALLER_BOX = Spelling("domain=Domain.from_robot(robot, q_lower=..., q_upper=..., v_lower=..., v_upper=...)",
                       "[domain] q_lower, q_upper, v_lower, v_upper")
TUBE = Spelling("domain=Domain.from_robot(robot).tube(q_d, v_d, e_max, edot_max)",
                '[domain] kind = "tube" with e_max, edot_max')
NARROWER_TUBE = Spelling("a narrower tube (smaller e_max, edot_max in Domain.tube)", "[domain] e_max, edot_max smaller")


def _option(name: str, value) -> Setting:
    """The design option ``name`` set to ``value``, as a message suggests it."""
    return Setting(name, value, "design", flag=name in _FLAGGED)


def _rounded(x: float, digits: int, up: bool) -> float:
    """``x`` to ``digits`` significant digits, rounded up or down (a suggested value stays on the
    feasible side of the one found)."""
    if not math.isfinite(x) or x == 0:
        return float(x)
    step = 10.0 ** (math.floor(math.log10(abs(x))) - digits + 1)
    return float(f"{(math.ceil if up else math.floor)(x / step) * step:.{digits}g}")


def _unscale(problem: LMIProblem, x: np.ndarray, model) -> dict:
    """Solver vector → matrices in robot units (see :class:`~ctpdc.synthesis.lmi.Scaling`)."""
    sc = problem.scaling
    T, R = sc.T, sc.R
    blk = problem.blocks
    n = model.n

    def get(name):
        return x[blk[name]]

    Xs = get("X1")
    X1 = T[:, None] * Xs * T[None, :]
    X1 = 0.5 * (X1 + X1.T)
    out = {"X": X1, "multipliers": {}}
    reduced = problem.info.get("descriptor_form") == "reduced"
    if problem.inertia == "descriptor" and reduced:
        # X3 (n, 2n) = ω X̃3 T, X4 (n, n) = ω² X̃4 R_v (robot units; see the congruence in check.py)
        w = sc.omega
        out["multipliers"]["Y3"] = w * get("X3") * T[None, :]
        out["multipliers"]["Y4"] = w ** 2 * get("X4") * sc.row[None, :]
    elif problem.inertia == "descriptor":
        out["multipliers"]["X3"] = T[:, None] * get("X3") * T[None, :]
        out["multipliers"]["X4"] = T[:, None] * get("X4") * (T / R)[None, :]
    if "eps" in blk:
        # Petersen multipliers of the mass ball: ε = ε̃ g² ω² (congruence diag(C, g ω I), see lmi.py)
        g = problem.info["ball"]["g"]
        out["multipliers"]["eps"] = np.asarray(get("eps"), float).reshape(-1) * (g * sc.omega) ** 2
    Su = sc.input
    if problem.formulation in ("vertex", "paper"):
        K = Su[None, :, None] * get("K") * T[None, None, :]
        out["F"] = K @ np.linalg.inv(X1)
        out["gain_kind"] = "vertex"
    else:
        center, radius = model.center_radius()
        Kh0 = Su[:, None] * get("K0") * T[None, :]
        Khk = Su[None, :, None] * get("Kd") * T[None, None, :]
        Kk = Khk / radius[:, None, None] if model.p else Khk
        K0 = Kh0 - np.tensordot(center, Kk, axes=1) if model.p else Kh0
        Xi = np.linalg.inv(X1)
        out["F"] = np.concatenate([(K0 @ Xi)[None], Kk @ Xi])
        out["gain_kind"] = "affine"
        if "T" in blk:
            if problem.inertia == "descriptor":
                C = np.concatenate([T, np.full(n, sc.omega) * sc.row]) if reduced else np.concatenate([T, T / R])
            else:
                C = T
            out["multipliers"]["T"] = C[None, :, None] * get("T") * C[None, None, :]
        if "U1" in blk:  # disk multipliers U_k = diag(T U1_k T, T U2_k T) (explicit forms, see lmi.py)
            U = np.zeros((model.p, 4 * n, 4 * n))
            U[:, :2 * n, :2 * n] = T[None, :, None] * get("U1") * T[None, None, :]
            U[:, 2 * n:, 2 * n:] = T[None, :, None] * get("U2") * T[None, None, :]
            out["multipliers"]["U"] = U
        if "S" in blk:
            Cb = np.concatenate([T, np.full(n, sc.sigma)])
            out["multipliers"]["S"] = Cb[None, :, None] * get("S") * Cb[None, None, :]
        if "Sg1" in blk:  # gain-bound multipliers diag(S_u S1_k S_u, T S2_k T) (objective 'min_gain')
            S = np.zeros((model.p, 3 * n, 3 * n))
            S[:, :n, :n] = Su[None, :, None] * get("Sg1") * Su[None, None, :]
            S[:, n:, n:] = T[None, :, None] * get("Sg2") * T[None, None, :]
            out["multipliers"]["Sg"] = S
    if "Zg" in blk:  # Z_j = S_u Z̃_j S_u ⪰ F_j X F_jᵀ (objective 'min_gain')
        Z = sc.input[None, :, None] * get("Zg") * sc.input[None, None, :]
        out["multipliers"]["Z"] = 0.5 * (Z + np.swapaxes(Z, 1, 2))
    if "gamma" in blk:
        out["mu"] = float(math.sqrt(max(float(get("gamma").ravel()[0]), 0.0)) * sc.sigma)
    if "nu" in blk:
        out["multipliers"].update(_unscale_bound(problem, get, T))
    return out


def _unscale_bound(problem: LMIProblem, get, T: np.ndarray) -> dict:
    """The ultimate bound's multipliers in robot units (:class:`~ctpdc.synthesis.lmi.BoundScaling`):
    ν = ν̂/(c_d ω)², ε = ε̃ ω²/c_w², T_b = C T̃_b C with C = [T, (ω/c_w) 1_n]."""
    bs = problem.info["ultimate_bound"]
    w, cw = bs["omega"], bs["weight_scale"]
    out = {"nu": np.asarray(get("nu"), float).reshape(-1) / (w * bs["w_scale"]) ** 2,
           "eps_bound": np.asarray(get("eps_bound"), float).reshape(-1) * w ** 2 / cw ** 2}
    if "Tb" in problem.blocks:
        n = len(out["nu"])
        C = np.concatenate([T, np.full(n, w / cw)])
        out["Tb"] = C[None, :, None] * get("Tb") * C[None, None, :]
    return out


class _Attempt:
    """One build + solve + unscale + check with ``options`` (formulation and inertia resolved)."""

    def __init__(self, model, mm, options: DesignOptions, error_box=None, disturbance=None, bound_cap=None,
                 gain_states=None):
        self.alpha, self.objective = options.alpha, options.objective
        self.problem = build_problem(model, options, mass_model=mm, error_box=error_box, disturbance=disturbance,
                                     bound_cap=bound_cap,
                                     gain_states=gain_states if options.objective == "min_gain" else None)
        self.result = solve_problem(self.problem, options.solver)
        self.mu = options.mu
        self.values = None
        self.check = {}
        if self.result.x is not None:
            self.values = _unscale(self.problem, self.result.x, model)
            self.mu = self.values.get("mu", options.mu)
            try:
                self.check = check_certificate(formulation=options.formulation, inertia=options.inertia,
                                               model=model, mass_model=mm, X=self.values["X"], F=self.values["F"],
                                               multipliers=self.values["multipliers"], alpha=options.alpha,
                                               mu=self.mu, e0=options.e0_array)
            except np.linalg.LinAlgError as exc:
                self.check = {"passed": False, "worst": float("nan"), "lmis": [], "error": str(exc)}
            if self.check.get("lmis") and (options.rate is not None or options.roa):
                extra = check_rate_region(formulation=options.formulation, model=model, X=self.values["X"],
                                          F=self.values["F"], multipliers=self.values["multipliers"],
                                          radius=options.disk_radius,
                                          condition=options.condition if options.rate is not None else None,
                                          error_box=error_box if options.roa else None)
                self.check = dict(self.check, lmis=self.check["lmis"] + extra["lmis"],
                                  passed=bool(self.check["passed"] and extra["passed"]), cond_X=extra["cond_X"])
            if self.check.get("lmis") and disturbance is not None:
                ub = check_ultimate_bound(formulation=options.formulation, model=model, X=self.values["X"],
                                          F=self.values["F"], multipliers=self.values["multipliers"],
                                          alpha=options.alpha, disturbance=disturbance)
                self.check = dict(self.check, lmis=self.check["lmis"] + ub["lmis"],
                                  passed=bool(self.check["passed"] and ub["passed"]),
                                  ultimate_level=ub["level"], ultimate_bound=ub["bound"])
            if self.check.get("lmis") and "Z" in self.values["multipliers"]:
                gain = check_gain_bound(formulation=options.formulation, model=model, X=self.values["X"],
                                        F=self.values["F"], multipliers=self.values["multipliers"],
                                        Z=self.values["multipliers"]["Z"], noise_q=options.gain_noise_q,
                                        noise_v=options.gain_noise_v, seed=options.seed,
                                        floor=self.problem.info["gain_floor_scale"],
                                        states=gain_states or GainStates.uniform(model, seed=options.seed),
                                        worst_case=options.gain_worst_case,
                                        directions=self.problem.info["gain_directions"])
                self.check = dict(self.check, lmis=self.check["lmis"] + gain["lmis"],
                                  passed=bool(self.check["passed"] and gain["passed"]),
                                  gain_bound=gain["bound"], gain_checked=gain["gain_checked"],
                                  gain_weighted=gain["gain_weighted"])

    @property
    def status(self) -> str:
        return self.result.status

    @property
    def ok(self) -> bool:
        return self.result.status == "optimal" and bool(self.check.get("passed"))


def _say(quiet, msg):
    if not quiet and sys.stderr.isatty():
        from rich.console import Console
        Console(stderr=True).print(msg)


@with_option_keywords(DesignOptions())
def design(robot=None, *, options: DesignOptions | None = None, domain: Domain | None = None, bounds=None,
           model=None, mass_model=None, desired_range=None, disturbance=None, quiet: bool = True,
           **changes) -> Design:
    """Design a PDC outer loop u = F(θ) ē and certify it.

    Parameters
    ----------
    robot : Robot, or None when ``model`` (and for the descriptor form ``mass_model``) is given
    options : :class:`DesignOptions` (default: its defaults)
    **changes : any field of :class:`DesignOptions` (law, formulation, inertia, mass, alpha [1/s], mu [N·m],
        e0 (2n,), rate [Hz], speed, condition, roa, objective, solver, descriptor_form, margin, scaling,
        alpha_tol, alpha_max, diagnose, samples, seed), overriding ``options``; an unknown name is an
        :class:`OptionError`
    domain : Domain (default: the robot's joint × velocity limits)
    bounds : precomputed sector bounds (an object with ``.convex_model()``; for law 'acceleration'
        an :class:`~ctpdc.embedding.AccelerationBounds`)
    model : precomputed ConvexModel (takes precedence over ``bounds``)
    mass_model : precomputed mass model for inertia='descriptor': a polytope
        (:class:`~ctpdc.embedding.MassModel`, M_const, H, lower, upper) or a norm-bounded ball
        (:class:`~ctpdc.embedding.MassBall`); used as it is, except that a polytope that is not
        positive definite is replaced by the ball under mass='auto'
    desired_range : (qd_lower, qd_upper, vd_lower, vd_upper) for the region of attraction (and the
        error box of ``roa``)
    disturbance : with uncertain inertial parameters (``payload_mass``, ``inertia_error``): a precomputed
        :class:`~ctpdc.embedding.payload.Disturbance` (default: computed from the robot by
        :func:`ctpdc.embedding.payload.disturbance_bounds` over the domain and
        :func:`~ctpdc.embedding.payload.parameter_set`); the design then certifies an ultimate bound
        on |e| per joint (module docstring)
    quiet : no progress lines on stderr

    With ``payload_model`` the design's robot is ``robot`` carrying that payload
    (:func:`ctpdc.embedding.payload.model_robot`): the law's model. Precomputed ``bounds``, ``model`` and
    ``disturbance`` must then be those of that robot.

    Returns a :class:`Design`; ``certified`` only when the solver says optimal and the
    numpy re-check of every LMI passes. Solver failures give status 'unknown'.
    """
    opts = DesignOptions.build(options, changes)
    inertia = opts.effective_inertia
    t_start = time.perf_counter()
    if robot is not None and opts.payload_model:
        from ..embedding.payload import model_robot  # lazy: another stage
        robot = model_robot(robot, opts)
    if domain is None:
        if robot is None:
            raise InputError("design: give a robot or a domain")
        domain = Domain.from_robot(robot)
    model, bounds_info = _convex_model(robot, domain, bounds, model, opts)
    if model.n != domain.n:
        raise InputError(f"design: the model has n = {model.n} joints but the domain {domain.n}")
    mm, mass_info = None, None
    if inertia == "descriptor":
        try:
            mm, mass_info = _choose_mass(robot, domain, mass_model, opts.mass, opts.seed)
        except (InputError, ModelError) as exc:
            if mass_model is not None or robot is None or opts.mass != "auto":
                raise
            return _no_mass_design(robot, model, domain, opts, bounds_info,
                                   f"no convex model of M(q) could be built ({exc})", t_start)
    r = mm.r if isinstance(mm, MassPolytope) else 0
    formulation, rule = _formulation(opts.formulation, model.p + r)
    e0 = opts.e0_array
    box = roa_error_box(domain, desired_range)[:2] if opts.roa or opts.uncertain_parameters else None
    base = dataclasses.replace(opts, formulation=formulation, inertia=inertia)
    disturbance = _disturbance(robot, domain, opts, disturbance, model.n)
    states = _gain_states(robot, domain, model, opts) if opts.objective == "min_gain" else None
    t_prep = time.perf_counter() - t_start
    attempts = []

    def attempt(a, m, obj, cap=None):
        _say(quiet, f"[synthesis] {formulation}/{inertia}: alpha = {a:.4g}, mu = {m}, objective {obj}")
        at = _Attempt(model, mm, dataclasses.replace(base, alpha=a, mu=m, objective=obj), box, disturbance, cap,
                      states)
        attempts.append(at)
        return at

    alpha, mu, objective = opts.alpha, opts.mu, opts.objective
    bisection = []
    if objective == "max_alpha":
        best, last = _max_alpha(attempt, alpha, mu, opts.alpha_tol, opts.alpha_max, bisection, steps=60,
                                floor=BOUND_ALPHA_FLOOR if opts.uncertain_parameters else 0.0)
        final = best if best is not None else last
    else:
        # min_gain's optimum makes the decay LMIs tight at α, so the held loop would fall just short of α
        # and the held margin would solve again: pose them at α (1 + GAIN_HELD_MARGIN) at once
        held_first = objective == "min_gain" and opts.rate is not None and inertia == "scheduled"
        final = attempt(alpha * (1 + GAIN_HELD_MARGIN) if held_first else alpha, mu, objective)
        if objective == "min_mu" and not final.ok and final.values is not None and final.mu:
            # the optimum sits on the boundary of the input-bound LMIs; when the solver only reaches
            # reduced accuracy there, certify a design at a slightly larger μ (feasibility solve)
            retry = attempt(alpha, final.mu * (1 + MIN_MU_RELAX), "feasibility")
            if retry.ok:
                final = retry
                bisection.append({"min_mu_inaccurate": attempts[-2].mu, "certified_at_mu": retry.mu})
        if objective == "min_bound" and not final.ok and final.values is not None:
            # likewise for the bound: a feasibility solve with Σ X_ii capped just above the inaccurate optimum
            found = float(np.trace(final.values["X"][:model.n, :model.n]))
            retry = attempt(alpha, mu, "feasibility", cap=found * (1 + MIN_MU_RELAX))
            if retry.ok:
                final = retry
                bisection.append({"min_bound_inaccurate": found, "certified_with_cap": found * (1 + MIN_MU_RELAX)})
    held = None
    if final.ok and opts.rate is not None and inertia == "scheduled" and objective != "max_alpha":
        final, held = _held_margin(attempt, final, model, opts, mu, objective, _held_states(robot, domain, model, opts))
    diagnosis = None
    # with an ultimate bound a smaller α is not easier (V∞ = Σν/(2α) grows as α shrinks, and its ellipsoid
    # must fit the domain), so the α bisection's diagnosis does not apply: _relax says what to try
    if not final.ok and opts.diagnose and final.status == "infeasible" and not opts.uncertain_parameters:
        diagnosis = _diagnose(attempt, final.alpha, mu, e0, objective, opts.alpha_tol)
    advice = _message(final, mu, e0, diagnosis, objective, opts.alpha_max, opts, held, domain.is_tube)
    build_time = sum(a.problem.build_time for a in attempts)
    solve_time = sum(a.result.solve_time for a in attempts)
    if final.values is not None:
        X, F, kind = final.values["X"], final.values["F"], final.values["gain_kind"]
        P = np.linalg.inv(X)
        P = 0.5 * (P + P.T)
        mult = final.values["multipliers"]
    else:
        kind = "affine" if formulation == "cube" else "vertex"
        X, P, F = _nan_certificate(model, kind)
        mult = {}
    roa = region_of_attraction(P, domain, desired_range, e0) if final.values is not None else _NO_ROA
    ultimate = _ultimate(final, disturbance, roa)
    if ultimate is not None:
        advice = _bound_message(advice, final, ultimate)
    info = final.problem.info
    record = {"objective": objective, "descriptor_form": opts.descriptor_form if inertia == "descriptor" else None,
              "requested_alpha": float(alpha),
              "requested_mu": None if mu is None else float(mu), "margin": opts.margin, "scaling": info["scaling"],
              "lmis": info["lmis"], "lmi_count": int(sum(g["count"] for g in info["lmis"])),
              "variables": info["variables"], "p": model.p, "r": r, "auto_rule": rule,
              "diagnosis": diagnosis, "bisection": bisection, "solves": len(attempts),
              "solver_message": final.result.message, "iterations": final.result.iterations,
              "prepare_time": t_prep, "mass_model": mass_info, "desired_range": None if desired_range is None else
              [np.asarray(x, float).tolist() for x in desired_range],
              "requested": opts.to_dict(), "law": opts.law, "rate": opts.rate,
              "speed": opts.speed if opts.rate is not None else None,
              "condition": opts.condition if opts.rate is not None else None, "roa": opts.roa,
              "gain_bound": _gain_record(final, opts, states) if objective == "min_gain" else None,
              "held": held,
              "frozen_modes": _frozen_modes(model, kind, F, opts.rate, opts.seed)  # the explicit loops' modes
              if final.values is not None and inertia != "descriptor" else None,
              "total_time": time.perf_counter() - t_start}
    if final.ok and opts.rate is not None and record["frozen_modes"]:
        advice = Advice.join([advice, f"; fastest frozen mode found |λ|·T = "
                                      f"{record['frozen_modes']['max_abs_T']:.3g}"])
    certified = final.ok and (ultimate is None or ultimate.covered)
    return Design(formulation=formulation, inertia=inertia, status=final.status, certified=certified,
                  message=advice.render("api"), advice=advice,
                  alpha=float(held["alpha"] if held is not None and final.ok else final.alpha),
                  mu=None if final.mu is None else float(final.mu),
                  e0=e0, X=X, P=P, gain_kind=kind, F=F, model=model, mass_model=mm, domain=domain,
                  robot=_robot_dict(robot), bounds_info=bounds_info, check=final.check, roa=roa, verification=None,
                  solver=final.result.solver, build_time=build_time, solve_time=solve_time, options=record,
                  multipliers=mult, ultimate=ultimate)


def _disturbance(robot, domain, opts: DesignOptions, given, n: int):
    """The :class:`~ctpdc.embedding.payload.Disturbance` of a design with uncertain inertial parameters
    (None without them): the given one, or computed over the domain for the options' parameter set in the
    fitted weight (:func:`~ctpdc.embedding.payload.fit_weight`, which keeps M0(q_c)^½ when it does no better;
    on a wide domain M0(q_c)^½ alone can leave δ ≥ 1, where no certificate exists)."""
    if not opts.uncertain_parameters:
        if given is not None:
            raise InputError("design: disturbance= is for uncertain inertial parameters (payload_mass or "
                             "inertia_error)")
        return None
    if given is not None:
        return given
    if robot is None:
        raise InputError("design: uncertain inertial parameters need a robot (or disturbance=)")
    from ..embedding import payload  # lazy: another stage
    parameters = payload.parameter_set(opts, robot)
    kw = {"seed": opts.seed} if opts.samples is None else {"samples": opts.samples, "seed": opts.seed}
    return payload.disturbance_bounds(robot, domain, parameters, weight="fit", **kw)


def _ultimate(final, disturbance, roa) -> UltimateBound | None:
    """The certified ultimate bound (:class:`UltimateBound`) from the final attempt's re-check, or None."""
    if disturbance is None or final.values is None or "ultimate_level" not in final.check:
        return None
    return UltimateBound(disturbance.parameters, disturbance, float(final.check["ultimate_level"]),
                         np.asarray(final.check["ultimate_bound"], float), roa.get("level"))


def _bound_message(advice: Advice, final, ub: UltimateBound) -> Advice:
    """The design's message with what the ultimate bound certifies, or why it is not covered."""
    if not final.ok:
        return advice
    if not ub.covered:
        return Advice.join([f"not certified: the ultimate-bound ellipsoid V ≤ V∞ = {ub.level:.4g} leaves the "
                            f"domain's error box (its largest level set inside is c = {_num(ub.roa_level)}), so "
                            "the disturbance bounds do not hold along the way; ",
                            Advice("a smaller parameter set, a larger alpha (now {0}) or a larger domain",
                                   (Setting("alpha", final.alpha, "design", flag=True),))])
    return Advice.join([advice, f"; with the parameters off their nominal values: {ub.text()}"])


def _num(x) -> str:
    return "n/a" if x is None else f"{float(x):.4g}"


def _gain_record(final, opts: DesignOptions, states) -> dict:
    """Objective 'min_gain''s result: the certified bound γ on E‖R^½ F(θ) n‖² (the mean over the
    sampled states, or the worst case over the box) and the value recomputed from F
    (:func:`~ctpdc.synthesis.check.check_gain_bound`), with the noise scales, R and the states."""
    torque = opts.law == "torque" or (opts.gain_torque and states is not None and "M(q)" in states.source)
    return {"bound": final.check.get("gain_bound"), "checked": final.check.get("gain_checked"),
            "measure": "worst case over the θ box" if opts.gain_worst_case else "mean over the sampled states",
            "noise_q": opts.gain_noise_q, "noise_v": opts.gain_noise_v,
            "weight": None if states is None else np.asarray(states.weight, float).tolist(),
            "states": None if states is None else states.source,
            "units": "(N·m)²" if torque else "(rad/s²)²"}


#: States of Ω over which objective 'min_gain' averages M(q)² (seeded).
GAIN_WEIGHT_SAMPLES = 256
#: Objective 'min_gain' at a rate: the decay LMIs are posed at α (1 + this) from the first solve (the held
#: loop of the optimum at α falls just short of α, and each redesign is another solve).
GAIN_HELD_MARGIN = 0.05


def _gain_states(robot, domain, model, opts: DesignOptions) -> GainStates:
    """The :class:`~ctpdc.synthesis.lmi.GainStates` of objective 'min_gain': θ at GAIN_WEIGHT_SAMPLES
    states of the domain (seeded; θ from the factorization, clipped to the model's box) and R = the
    mean of M(q)ᵀM(q) over them for law 'acceleration' with ``gain_torque`` (so E‖R^½ F n‖² is the
    torque noise), else R = I (u is already a torque, or the acceleration is asked). Without a robot:
    θ uniform over the box, R = I."""
    if robot is None:
        return GainStates.uniform(model, GAIN_WEIGHT_SAMPLES, opts.seed)
    theta, M = _domain_theta(robot, domain, model, GAIN_WEIGHT_SAMPLES, opts.seed, 18)
    theta = np.clip(theta, model.lower, model.upper)
    torque = opts.law == "acceleration" and opts.gain_torque
    R = np.einsum("bki,bkj->ij", M, M) / len(M) if torque else np.eye(model.n)
    return GainStates(R, theta, f"{len(M)} sampled states of the domain" + (", R = mean M(q)²" if torque else ""))


def _domain_theta(robot, domain, model, count: int, seed: int, stream: int):
    """(θ (count, p), M (count, n, n)) at ``count`` states of the domain drawn with the seeded stream
    [seed, stream]: θ from the adaptive factorization (and M(q) for a model fed by M⁻¹N), not clipped."""
    from ..factorization import factorize_batch  # lazy: an earlier stage of the pipeline
    q, v, qd, vd = domain.sample(count, np.random.default_rng([int(seed), stream]))
    f = factorize_batch(robot, q, v, qd, vd)
    M = dynamics_of(robot).mass(np.ascontiguousarray(q, dtype=float))
    return model.parameters(f.N1, f.N2, M if getattr(model, "feeds", "N") == "MinvN" else None), M


#: Redesigns of the held-loop margin (:func:`_held_margin`) and the step: α_c grows by this times
#: the shortfall α − α_T plus HELD_FLOOR · α.
HELD_TRIES = 3
#: States of the domain at which the held-loop margin evaluates the held loop (with a robot).
HELD_SAMPLES = 2000
HELD_GROWTH = 1.5
HELD_FLOOR = 0.01


def _held_states(robot, domain, model, opts: DesignOptions):
    """(θ (m, p), where) the held-loop margin checks: θ at HELD_SAMPLES states of the domain (seeded;
    the states verify samples, through the factorization) with a robot, else :func:`_mode_states`."""
    if robot is None:
        return _mode_states(model, opts.seed)
    theta, _ = _domain_theta(robot, domain, model, HELD_SAMPLES, opts.seed, 19)
    return theta, f"{HELD_SAMPLES} sampled states of the domain"


def _held_decay(model, kind, F, P, rate, states) -> dict:
    """The held loop's decay α_T = −ln ρ / (2T) [1/s] (:mod:`ctpdc.verification.held`: u = F(θ) ē held
    over T = 1/rate, A(θ) frozen) at ``states`` = (θ (m, p), where); the acceleration law only
    (B_u = [0; I], so Φ depends on θ alone). {'min', 'states', 'where'}."""
    from ..scheduling import Scheduler  # lazy: the scheduling core imports the embedding stage
    from ..verification.held import contraction, held_maps  # lazy: pure maths of the verification stage
    theta, where = states
    n = model.n
    G = -model.A(theta)[:, n:, :]  # the lower block of A(θ) is −M⁻¹[N1 N2]
    T = 1.0 / float(rate)
    rho = contraction(held_maps(G, Scheduler.of(model, kind, F).gains(theta), T), np.linalg.cholesky(P))
    alpha_T = -np.log(rho) / (2.0 * T)
    return {"min": float(alpha_T.min()), "states": int(len(theta)), "where": where}


def _held_margin(attempt, final, model, opts: DesignOptions, mu, objective, states):
    """(final attempt, record): the held loop at the rate must decay at α_T ≥ α at ``states``
    (:func:`_held_states`). While it does not, redesign with the decay LMIs at α_c = α_c + HELD_GROWTH ·
    (α − α_T) + HELD_FLOOR · α (at most HELD_TRIES times); the continuous certificate at α_c ≥ α
    implies the one at α, which the design then claims. What this proves (with the disk and
    cond(X)): V̇ ≤ −2α_c V ≤ −2αV on the true loop while θ stays in its box, and at each checked θ
    the held map contracts V by e^{−2α_T T} per period with α_T ≥ α; verify checks the same map at
    the robot's sampled states. The record: {'alpha', 'alpha_design', 'alpha_T', 'holds', 'states',
    'where', 'tries'}."""
    target, a_c, tries = float(opts.alpha), float(final.alpha), []
    while True:
        v = final.values
        P = np.linalg.inv(v["X"])
        h = _held_decay(model, v["gain_kind"], v["F"], 0.5 * (P + P.T), opts.rate, states)
        tries.append({"alpha_design": a_c, "alpha_T": h["min"]})
        if h["min"] >= target or len(tries) > HELD_TRIES:
            break
        a_next = a_c + HELD_GROWTH * (target - h["min"]) + HELD_FLOOR * target
        at = attempt(a_next, mu, objective)
        if not at.ok:
            tries.append({"alpha_design": a_next, "alpha_T": None, "status": at.status})
            break
        final, a_c = at, a_next
    best = [t for t in tries if t["alpha_T"] is not None][-1]
    return final, {"alpha": target, "alpha_design": a_c, "alpha_T": best["alpha_T"],
                   "holds": bool(best["alpha_T"] >= target), "states": h["states"], "where": h["where"],
                   "tries": tries}


def _mode_states(model, seed):
    """(θ (m, p), where): the vertices when 2^p ≤ AUTO_VERTEX_LIMIT, else FROZEN_SAMPLES uniform θ
    and as many random corners of the box (seeded)."""
    if 2 ** model.p <= AUTO_VERTEX_LIMIT:
        return model.vertex_parameters(), "vertices"
    rng = np.random.default_rng([int(seed), 15])
    lo, hi = model.lower, model.upper
    corners = np.where(rng.random((FROZEN_SAMPLES, model.p)) < 0.5, lo, hi)
    return np.vstack([rng.uniform(lo, hi, (FROZEN_SAMPLES, model.p)), corners]), "random θ and corners"


#: The region of attraction of a design without a certificate.
_NO_ROA = {"level": None, "e0_inside": None, "e0_level": None, "source": "no certificate"}


def _convex_model(robot, domain, bounds, model, opts: DesignOptions):
    """(ConvexModel, bounds_info): the given model, or the given bounds' model, or sector bounds computed here."""
    if model is not None:
        return model, {"source": "model given"}
    info = {}
    if bounds is None and opts.law == "acceleration":
        if robot is None:
            raise InputError("design: give a robot, bounds= or model=")
        from ..embedding.acceleration import DEFAULT_SAMPLES, acceleration_bounds
        bounds = acceleration_bounds(robot, domain, samples=opts.samples or DEFAULT_SAMPLES, seed=opts.seed)
        info["source"] = "ctpdc.embedding.acceleration_bounds"
    elif bounds is None:
        if robot is None:
            raise InputError("design: give a robot, bounds= or model=")
        bounds = _sector_bounds(robot, domain, opts.samples, opts.seed)
        info["source"] = "ctpdc.sector_bounds"
    else:
        info["source"] = "bounds given"
    info.update(_small_dict(bounds))
    return bounds.convex_model(), info


def _formulation(requested: str, q: int):
    """(formulation, rule): 'auto' resolved by the number q = p + r of scheduled parameters."""
    if requested != "auto":
        return requested, None
    formulation = "vertex" if 2 ** q <= AUTO_VERTEX_LIMIT else "cube"
    return formulation, f"auto: 2^(p + r) = 2^{q} {'<=' if formulation == 'vertex' else '>'} {AUTO_VERTEX_LIMIT}"


def _nan_certificate(model, kind):
    """(X, P, F) of NaNs in the shapes of a design with gain ``kind``."""
    n2 = 2 * model.n
    X = np.full((n2, n2), np.nan)
    F = np.full(((model.p + 1) if kind == "affine" else 2 ** model.p, model.n, n2), np.nan)
    return X, X.copy(), F


def _max_alpha(attempt, alpha0, mu, tol, alpha_max, log, steps, floor: float = 0.0):
    """Bisection on α (the LMIs are not jointly convex in α and X). Returns (best ok attempt, last).
    ``floor``: the smallest α tried (an ultimate bound needs α > 0: :data:`BOUND_ALPHA_FLOOR`)."""
    def run(a):
        at = attempt(a, mu, "feasibility")
        log.append({"alpha": float(a), "status": at.status, "certified": at.ok})
        return at

    a0 = max(float(alpha0), 1e-3)
    first = run(a0)
    if first.ok:
        lo, best, hi = a0, first, None
        a = a0
        while hi is None and len(log) < steps:
            a = min(2 * a, alpha_max)
            at = run(a)
            if at.ok:
                lo, best = a, at
                if a >= alpha_max:
                    return best, at
            else:
                hi = a
        last = best
    else:
        hi, best, last = a0, None, first
        z = run(floor)
        if not z.ok:
            return None, z
        lo, best = floor, z
    while hi is not None and (hi - lo) > tol * max(lo, 1e-3) and len(log) < steps:
        mid = 0.5 * (lo + hi)
        at = run(mid)
        if at.ok:
            lo, best = mid, at
        else:
            hi = mid
    return best, last


def _diagnose(attempt, alpha, mu, e0, objective, tol) -> dict:
    """What would make an infeasible request feasible: smallest μ at α, largest α at μ."""
    d = {"min_mu_at_alpha": None, "max_alpha_at_mu": None}
    if e0 is not None:
        at = attempt(alpha, None, "min_mu")
        if at.ok:
            d["min_mu_at_alpha"] = at.mu
    if mu is not None or objective != "max_alpha":
        log = []
        best, _ = _max_alpha(attempt, alpha, mu, max(tol, 0.05), alpha, log, steps=8)
        if best is not None:
            d["max_alpha_at_mu"] = float(best.alpha)
        d["alpha_bisection"] = log
    return d


def _message(final, mu, e0, diagnosis, objective, alpha_max, opts: DesignOptions, held=None,
             tube: bool = False) -> Advice:
    """What the design certifies, or why not and which settings would help (module docstring)."""
    st = final.status
    if final.ok:
        nominal = " for the nominal parameters" if opts.uncertain_parameters else ""  # the bound: _bound_message
        parts = [f"certified{nominal}: V̇ ≤ −2αV with α = {held['alpha'] if held else final.alpha:.6g} 1/s"]
        if opts.law == "acceleration":
            parts.append(" in continuous time on the true loop (acceleration law) while θ stays in its box")
        if final.mu is not None:
            parts.append(f", ‖u‖ ≤ μ = {final.mu:.6g} on the ellipsoid through e0")
        if objective == "max_alpha" and final.alpha >= alpha_max:  # the bisection stopped at its cap
            parts.append(Advice(" (α reached the cap {0}; raise it to search further)",
                                (_option("alpha_max", alpha_max),)))
        if opts.rate is not None:
            parts.append(f"; every frozen closed-loop eigenvalue |λ|·T < {opts.speed:g} at {opts.rate:g} Hz "
                         f"(disk |λ| < {opts.disk_radius:g} 1/s), cond(X) ≤ {opts.condition:g}; the held loop at "
                         "the rate is verify's check")
        if held is not None:
            parts.append(_held_message(held, opts))
        if objective == "min_gain" and final.check.get("gain_bound") is not None:
            rec = final.check
            weighted = opts.law == "acceleration" and opts.gain_torque and rec.get("gain_weighted")
            what, unit = ("E‖M(q) F(θ) n‖²", "(N·m)²") if weighted else \
                ("E‖F(θ) n‖²", "(N·m)²" if opts.law == "torque" else "(rad/s²)²")
            where = "at every θ of the box" if opts.gain_worst_case else "on average over the sampled states"
            parts.append(f"; {what} ≤ {rec['gain_bound']:.4g} {unit} {where} for measurement noise n of scales "
                         "gain_noise_q, gain_noise_v")
        if opts.roa:
            parts.append("; e0 lies in a certified level set inside the domain's error box")
        return Advice.join(parts)
    other = _option("solver", "SCS" if opts.solver == "CLARABEL" else "CLARABEL")
    if st == "optimal":
        return Advice.join(["solver reports optimal but the numpy re-check failed (worst eigenvalue "
                            f"{final.check.get('worst', float('nan')):.3e}): not certified; ",
                            Advice("try a larger margin ({0}) or {1}",
                                   (_option("margin", _rounded(10 * max(opts.margin, 1e-6), 2, True)), other))])
    if st == "optimal_inaccurate":
        return Advice.join([f"solver reached reduced accuracy only ({final.result.message}); not certified "
                            f"(numpy check {'passed' if final.check.get('passed') else 'failed'}); ",
                            Advice("try the other solver, {0}", (other,))])
    if st == "unknown":
        rescale = Advice("{0}", (_option("scaling", True),)) if not opts.scaling else Advice("rescale the problem")
        parts = [f"no verdict: {final.result.message}; ", Advice("try {0}", (other,)), " or ", rescale]
        if opts.rate is not None:
            # a stalled or diverging solve is often a problem at the edge of feasibility: the disk and the
            # conditioning bound are what a rate design can most often give up
            parts += ["; or give the solver room: ", Advice("a larger speed or condition (now {0}, {1})", (
                _option("speed", opts.speed), _option("condition", opts.condition)))]
        if opts.uncertain_parameters:
            which = _option("payload_mass", list(opts.payload_mass)) if opts.payload_mass is not None else \
                _option("inertia_error", opts.inertia_error)
            parts.append(Advice(", a larger alpha (now {0}: the bound's ellipsoid V ≤ V∞ = Σν/(2α) must fit the "
                                "domain's error box) or a smaller parameter set (now {1})",
                                (_option("alpha", opts.alpha), which)))
        return Advice.join(parts)
    head = (f"infeasible: no certificate for α = {final.alpha:.6g} 1/s"
            + (f" with ‖u‖ ≤ μ = {mu:.6g} from e0" if mu is not None else ""))
    return Advice.join([head, ". Relax: ", Advice.join(_relax(final, mu, diagnosis, opts, tube), "; ")])


def _held_message(held, opts: DesignOptions) -> Advice:
    """The held-loop part of a certified design's message (:func:`_held_margin`)."""
    where = f"at {held['states']} θ of the box ({held['where']})"
    posed = (f" (decay LMIs posed at α = {held['alpha_design']:.4g} for it)"
             if held["alpha_design"] > held["alpha"] else "")
    if held["holds"]:
        return Advice.plain(f"; held loop at {opts.rate:g} Hz: α_T ≥ {held['alpha_T']:.4g} 1/s {where}{posed}")
    return Advice(f"; but the held loop at {opts.rate:g} Hz decays only at α_T = {held['alpha_T']:.4g} < α "
                  f"{where}{posed}, so verify will not hold: lower alpha, or a higher rate (now {{0}})",
                  (_option("rate", opts.rate),))


def _relax(final, mu, diagnosis, opts: DesignOptions, tube: bool = False) -> list:
    """The fixes of an infeasible design, each an :class:`~ctpdc.errors.Advice`: the diagnosed μ
    and α (rounded to the feasible side), else the options to move, then the rate, roa and the domain
    (``tube``: the design's domain is a tube, so narrower widths, not a tube, are suggested)."""
    fixes = []
    if diagnosis:
        if diagnosis.get("min_mu_at_alpha") is not None:
            fixes.append(Advice("increase mu: {0} (the smallest feasible at this α)",
                                (_option("mu", _rounded(diagnosis["min_mu_at_alpha"], 6, True)),)))
        if diagnosis.get("max_alpha_at_mu") is not None and mu is not None:
            fixes.append(Advice("decrease alpha: {0} (the largest feasible found at this μ)",
                                (_option("alpha", _rounded(diagnosis["max_alpha_at_mu"], 4, False)),)))
        elif mu is not None and "alpha_bisection" in diagnosis and diagnosis.get("min_mu_at_alpha") is None:
            fixes.append(Advice("no α ≥ 0 is feasible at this μ: increase mu (now {0})", (_option("mu", mu),)))
    if opts.uncertain_parameters:
        fixes.append(Advice("another alpha (now {0}): the ultimate bound's V∞ = Σν/(2α) grows as α shrinks, so a "
                            "larger α can help as well as a smaller one", (_option("alpha", final.alpha),)))
    elif mu is None and diagnosis and "alpha_bisection" in diagnosis:
        best = diagnosis.get("max_alpha_at_mu")
        fixes.append(Advice("decrease alpha: {0} (the largest feasible found)",
                            (_option("alpha", _rounded(best, 4, False)),)) if best is not None else
                     Advice("no α ≥ 0 is feasible with these settings: relax the others"))
    elif mu is None:
        fixes.append(Advice("lower alpha (now {0}; {1} finds the largest feasible)",
                            (_option("alpha", final.alpha), _option("objective", "max_alpha"))))
    elif not diagnosis:
        fixes.append(Advice("increase mu or lower alpha (now {0}, {1}; {2} finds the smallest feasible μ and the "
                            "largest feasible α)", (_option("mu", mu), _option("alpha", final.alpha),
                                                     _option("diagnose", True))))
    if opts.rate is not None:
        # the disk |λ| < speed · rate grows with the rate: a faster control loop admits faster modes
        fixes.append(Advice.join([Advice("a higher rate or a larger speed (now {0}, {1}", (
            _option("rate", opts.rate), _option("speed", opts.speed))),
            f": modes within |λ| < {opts.disk_radius:g} 1/s) or a larger condition ",
            Advice("(now {0})", (_option("condition", opts.condition),))]))
    if opts.roa:
        fixes.append(Advice("a smaller e0, a larger domain (velocity box or tube widths) or {0}",
                            (_option("roa", False),)))
    if opts.uncertain_parameters:  # the disturbance grows with the parameter set; its ellipsoid must fit the domain
        which = _option("payload_mass", list(opts.payload_mass)) if opts.payload_mass is not None else \
            _option("inertia_error", opts.inertia_error)
        fixes.append(Advice("a smaller parameter set (now {0}) or a larger domain (the bound's ellipsoid must fit "
                            "in its error box)", (which,)))
    if tube:  # a tube already: narrowing it is what tightens the bounds
        fixes.append(Advice("or tighten the domain ({0}), which narrows the bounds", (NARROWER_TUBE,)))
    else:
        fixes.append(Advice("or tighten the domain (a smaller joint/velocity box: {0}; or a tube: {1}), which "
                            "narrows the bounds", (SMALLER_BOX, TUBE)))
    return fixes


#: Random θ of the box at which the frozen modes of a cube design are computed (plus as many corners).
FROZEN_SAMPLES = 2000


def _frozen_modes(model, kind, F, rate, seed) -> dict:
    """The frozen closed-loop modes λ(A(θ) + B F(θ)): at the vertices when 2^p ≤ AUTO_VERTEX_LIMIT,
    else at FROZEN_SAMPLES uniform θ and as many random corners of the box (seeded).
    {'max_abs' [1/s], 'max_abs_T' (|λ|·T at the rate, or None), 'min_decay' (min −Re λ) [1/s],
    'states', 'where'}."""
    from ..scheduling import Scheduler  # lazy: the scheduling core imports the embedding stage
    theta, where = _mode_states(model, seed)
    Acl = model.A(theta) + model.B @ Scheduler.of(model, kind, F).gains(theta)
    lam = np.linalg.eigvals(Acl)
    top = float(np.abs(lam).max())
    return {"max_abs": top, "max_abs_T": None if rate is None else top / rate,
            "min_decay": float((-lam.real).min()), "states": int(len(theta)), "where": where}


def _mass_pd(mm):
    """(positive definite?, smallest vertex eigenvalue) of a polytopic mass model."""
    return mm.vertex_definiteness()


def _choose_mass(robot, domain, given, mass, seed):
    """(mass model, info dict) for the descriptor design: the polytope when its vertices are
    positive definite, else the norm-bounded ball (module docstring)."""
    from ..embedding.mass import mass_ball, mass_model as mass_polytope  # lazy: another stage
    if given is not None:
        if not isinstance(given, (MassBall, MassPolytope)):
            raise InputError(f"design: mass_model must be a MassPolytope or a MassBall, got {type(given).__name__}; "
                             "build a polytope with ctpdc.embedding.MassPolytope(M_const, H, lower, upper)")
        if isinstance(given, MassBall):
            return given, {"kind": "ball", "reason": "given", "delta": float(given.delta)}
        pd, lam = _mass_pd(given)
        if pd is not False or mass == "polytope":
            if pd is False:
                _require_pd(given)
            return given, {"kind": "polytope", "reason": "given", "min_vertex_eigenvalue": lam}
        if robot is None:
            _require_pd(given)
        ball = mass_ball(robot, domain, seed=seed)
        return ball, {"kind": "ball", "delta": float(ball.delta),
                      "reason": f"the given polytope has a vertex that is not positive definite "
                                f"(smallest vertex eigenvalue {lam:.4g})"}
    if robot is None:
        raise InputError("design: inertia='descriptor' needs a robot or mass_model=")
    if mass == "ball":
        ball = mass_ball(robot, domain, seed=seed)
        return ball, {"kind": "ball", "reason": "requested (mass 'ball')", "delta": float(ball.delta)}
    try:
        poly = mass_polytope(robot, domain, seed=seed)
    except InputError as exc:  # e.g. M constant over the domain
        if mass == "polytope":
            raise
        poly, why = None, f"no polytope ({exc})"
    if poly is not None:
        pd, lam = _mass_pd(poly)
        if pd is not False or mass == "polytope":
            if pd is False:
                _require_pd(poly)
            return poly, {"kind": "polytope", "reason": "its vertices are positive definite",
                          "min_vertex_eigenvalue": lam}
        why = f"the polytope has a vertex that is not positive definite (smallest vertex eigenvalue {lam:.4g})"
    ball = mass_ball(robot, domain, seed=seed)
    return ball, {"kind": "ball", "reason": why, "delta": float(ball.delta)}


def _no_mass_design(robot, model, domain, opts: DesignOptions, bounds_info, reason, t_start):
    """An uncertified design (status 'unknown') when no mass model exists for the descriptor form."""
    formulation = _formulation(opts.formulation, model.p)[0]
    kind = "affine" if formulation == "cube" else "vertex"
    X, P, F = _nan_certificate(model, kind)
    advice = Advice.join([f"no verdict: {reason}; ", _NO_MASS_FIX])
    return Design(formulation=formulation, inertia="descriptor", status="unknown", certified=False,
                  message=advice.render("api"), advice=advice,
                  alpha=float(opts.alpha), mu=opts.mu, e0=opts.e0_array, X=X, P=P,
                  gain_kind=kind, F=F, model=model, mass_model=None, domain=domain, robot=_robot_dict(robot),
                  bounds_info=bounds_info, check={}, roa=dict(_NO_ROA), verification=None,
                  options={"objective": opts.objective, "mass_model": {"kind": None, "reason": reason},
                           "requested": opts.to_dict(), "total_time": time.perf_counter() - t_start})


#: What to do when the descriptor form has no mass model: a certificate without M(q), or a smaller domain.
_NO_MASS_FIX = Advice("use {0} (no M(q) in the certificate) or {1} (its certificate needs no model of M(q)), "
                      "or tighten the domain ({2}; or {3})",
                      (_option("inertia", "ignore"), _option("law", "acceleration"), SMALLER_BOX, TUBE))


def _require_pd(mm):
    """The descriptor LMI needs E(φ) = diag(I, M(φ)) invertible over the whole φ box
    (its block −He(M X4) ≺ 0); a box with a singular M(φ) makes it infeasible."""
    pd, lam = _mass_pd(mm)
    if pd is False:
        raise ModelError.advised(Advice.join([
            f"the mass model's box contains matrices M(φ) that are not positive definite (smallest vertex "
            f"eigenvalue {lam:.4g}): the descriptor LMI cannot be feasible; ", _NO_MASS_FIX]))


def _sector_bounds(robot, domain, samples, seed):
    import ctpdc
    fn = getattr(ctpdc, "sector_bounds", None)
    if fn is None:
        raise InputError("design: ctpdc.sector_bounds is not available; pass bounds= or model=")
    if samples is None:
        return fn(robot, domain, seed=seed)
    return fn(robot, domain, samples=samples, seed=seed)


def _small_dict(bounds) -> dict:
    """Short scalar facts about the bounds object for the design file."""
    out = {}
    d = None
    if hasattr(bounds, "to_dict"):
        try:
            d = bounds.to_dict()
        except Exception:  # noqa: BLE001 - informational only
            d = None
    elif dataclasses.is_dataclass(bounds):
        d = {f.name: getattr(bounds, f.name) for f in dataclasses.fields(bounds)}
    for k, v in (d or {}).items():
        if isinstance(v, (bool, int, float, str)) or v is None:
            out[str(k)] = v
    return out


def _robot_dict(robot) -> dict:
    if robot is None:
        return {"name": None}
    d = {"name": getattr(robot, "name", None), "n": getattr(robot, "n", None)}
    opts = getattr(robot, "options", None)
    if opts is not None and dataclasses.is_dataclass(opts):
        d["load_options"] = dataclasses.asdict(opts)
    return d
