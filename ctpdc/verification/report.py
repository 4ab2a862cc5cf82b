"""Verification's results and their JSON: what :func:`ctpdc.verification.verify` and
:func:`ctpdc.verification.evaluate` return.

This module owns :class:`State` (a point q̄ of Ω), :class:`ConditionCheck` (one condition
λ_max(He(P D (A + B F)) + 2αP) over the samples, on one loop), :class:`AdversarialSearch`,
:class:`ModelSearch` (the search for states where the robot leaves the design's model),
:class:`HeldCheck` (the held loop at a control rate, :mod:`.held`),
:class:`Verification` (the whole record, its summary and its exact JSON round trip) and
:class:`StateValues` (per-state values). Frozen; no computation beyond derived fields.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..errors import InputError

__all__ = ["State", "ConditionCheck", "AdversarialSearch", "ModelSearch", "HeldCheck", "BoundCheck", "Verification",
           "StateValues"]

@dataclass(frozen=True)
class State:
    """A point q̄ of Ω: q, v, q_d, v_d, each a tuple of n floats [rad|m, rad/s|m/s]."""

    q: tuple
    v: tuple
    q_d: tuple
    v_d: tuple

    @classmethod
    def of(cls, q, v, q_d, v_d) -> "State":
        return cls(*(tuple(float(x) for x in np.asarray(a, float).reshape(-1)) for a in (q, v, q_d, v_d)))

    @classmethod
    def of_row(cls, x) -> "State":
        """From one row x (4n,) = [q, v, q_d, v_d] (the layout of the sampling plan's states)."""
        x = np.asarray(x, float).reshape(-1)
        n = len(x) // 4
        return cls.of(x[:n], x[n:2 * n], x[2 * n:3 * n], x[3 * n:])

    def arrays(self) -> tuple:
        return tuple(np.array(a, float) for a in (self.q, self.v, self.q_d, self.v_d))

    def row(self) -> np.ndarray:
        """[q, v, q_d, v_d] (4n,), the inverse of :meth:`of_row`."""
        return np.concatenate(self.arrays())

    def text(self, sep: str = ", ", middle: str | None = None) -> str:
        """q = [...], v = [...], q_d = [...], v_d = [...] to 3 decimals, joined by ``sep``
        (``middle`` between v and q_d, when given)."""
        f = lambda k: f"{k} = [" + ", ".join(f"{x:+.3f}" for x in getattr(self, k)) + "]"  # noqa: E731
        return f"{f('q')}{sep}{f('v')}{sep if middle is None else middle}{f('q_d')}{sep}{f('v_d')}"

    def to_dict(self) -> dict:
        return {"q": list(self.q), "v": list(self.v), "q_d": list(self.q_d), "v_d": list(self.v_d)}

    @classmethod
    def from_dict(cls, d: dict) -> "State":
        return cls.of(d["q"], d["v"], d["q_d"], d["v_d"])


@dataclass(frozen=True)
class ConditionCheck:
    """λ_max(He(P D (A + B F)) + 2αP) over the sampled states, for one system and one α.

    system : "true" (real M(q), exact N1, N2) or "model" (the design's model)
    alpha : decay rate checked [1/s] (0: plain V̇ < 0)
    worst : largest λ seen; worst_state : where
    violations : states with λ > 0; samples : states checked
    """

    system: str
    alpha: float
    worst: float
    worst_state: State
    violations: int
    samples: int

    @property
    def fraction(self) -> float:
        """violations / samples."""
        return self.violations / self.samples if self.samples else math.nan

    def to_dict(self) -> dict:
        return {"system": self.system, "alpha": self.alpha, "worst": self.worst,
                "worst_state": self.worst_state.to_dict(), "violations": self.violations,
                "samples": self.samples, "fraction": self.fraction}

    @classmethod
    def from_dict(cls, d: dict) -> "ConditionCheck":
        return cls(str(d["system"]), float(d["alpha"]), float(d["worst"]), State.from_dict(d["worst_state"]),
                   int(d["violations"]), int(d["samples"]))


@dataclass(frozen=True)
class AdversarialSearch:
    """Bounded local maximization of the claimed condition's λ on the true loop.

    starts : local searches run (from the worst samples)
    evaluations : λ evaluations made
    worst : largest λ found, re-evaluated with the adaptive factorization
    worst_state : where (inside Ω)
    sampled_worst : the largest λ among the samples, for comparison
    theta_inside : whether θ at worst_state lies in the model's box
    """

    starts: int
    evaluations: int
    worst: float
    worst_state: State
    sampled_worst: float
    theta_inside: bool

    def to_dict(self) -> dict:
        return {"starts": self.starts, "evaluations": self.evaluations, "worst": self.worst,
                "worst_state": self.worst_state.to_dict(), "sampled_worst": self.sampled_worst,
                "theta_inside": self.theta_inside}

    @classmethod
    def from_dict(cls, d: dict) -> "AdversarialSearch":
        return cls(int(d["starts"]), int(d["evaluations"]), float(d["worst"]),
                   State.from_dict(d["worst_state"]), float(d["sampled_worst"]), bool(d["theta_inside"]))


@dataclass(frozen=True)
class ModelSearch:
    """Bounded local maximization of how far the robot leaves the design's model over Ω
    (:func:`ctpdc.verification.adversarial.model_tasks`).

    model : "theta" (θ against the model's box: max_k max(θ_k − upper_k, lower_k − θ_k) / span_k)
        or "mass" (M(q) against the mass model: φ(M(q)) against the polytope's box, in spans, or
        ‖M0^{-1/2}(M(q) − M0)M0^{-1/2}‖₂ − δ for the ball)
    excess : the largest excursion found, re-evaluated with the adaptive factorization; > 0: the
        robot leaves the model at ``state``, ≤ 0: it stays inside everywhere searched
    state : where (inside Ω)
    parameter : the parameter that leaves its range most there (its name in the model)
    per_span : whether ``excess`` is in units of the parameter's span (else dimensionless: the ball)
    sampled_excess : the largest excursion among the sampled states, for comparison (for the
        mass ball: among the states ranked, :data:`~ctpdc.verification.plan.MASS_RANK_STRIDE`)
    starts : local searches run; evaluations : excursion evaluations made
    """

    model: str
    excess: float
    state: State
    parameter: str
    per_span: bool
    sampled_excess: float
    starts: int
    evaluations: int

    @property
    def inside(self) -> bool:
        """The robot stays in the model at every state searched (excess ≤ 0; False for NaN)."""
        return self.excess <= 0.0

    def line(self) -> str:
        """One line for people."""
        what, where = ("θ", "the model's box") if self.model == "theta" else ("M(q)", "the mass model")
        unit = " × span" if self.per_span else ""
        tail = (f"({self.starts} starts, {self.evaluations} evaluations; sampled largest "
                f"{self.sampled_excess:+.3g}{unit})")
        if self.inside:
            return f"{what} stays in {where}: largest excursion found {self.excess:+.3g}{unit} {tail}"
        return (f"{what} leaves {where} at {self.state.text(', ')} by {self.excess:.3g}{unit} ({self.parameter}) "
                f"{tail}")

    def to_dict(self) -> dict:
        return {"model": self.model, "excess": self.excess, "state": self.state.to_dict(),
                "parameter": self.parameter, "per_span": self.per_span, "sampled_excess": self.sampled_excess,
                "starts": self.starts, "evaluations": self.evaluations, "inside": self.inside}

    @classmethod
    def from_dict(cls, d: dict) -> "ModelSearch":
        return cls(str(d["model"]), float(d["excess"]), State.from_dict(d["state"]), str(d["parameter"]),
                   bool(d["per_span"]), float(d["sampled_excess"]), int(d["starts"]), int(d["evaluations"]))


@dataclass(frozen=True)
class HeldCheck:
    """The held loop at a control rate (:mod:`ctpdc.verification.held`): u held over each period
    T = 1/rate, the plant frozen at the state over one period, V(ē_{k+1}) ≤ ρ V(ē_k).

    rate : the rate checked [Hz]; alpha : the claimed decay rate [1/s]
    worst_ratio : the largest ρ over the sampled states; worst_state : where
    violations : sampled states with ρ > e^{−2αT} (the claimed rate fails there at this rate)
    diverging : sampled states with ρ ≥ 1 (V does not contract over a period)
    samples : states checked
    searched_ratio, searched_state : the largest ρ the adversarial search found from the
        sampled worst (None when not run)
    """

    rate: float
    alpha: float
    worst_ratio: float
    worst_state: State
    violations: int
    diverging: int
    samples: int
    searched_ratio: float | None = None
    searched_state: State | None = None

    @property
    def period(self) -> float:
        """T = 1/rate [s]."""
        return 1.0 / self.rate

    @property
    def ratio(self) -> float:
        """The largest ρ, samples and search."""
        return self.worst_ratio if self.searched_ratio is None else max(self.worst_ratio, self.searched_ratio)

    @property
    def state(self) -> State:
        """Where :attr:`ratio` occurs."""
        if self.searched_ratio is not None and self.searched_ratio > self.worst_ratio:
            return self.searched_state
        return self.worst_state

    @property
    def decay(self) -> float:
        """α_T = −ln(ρ) / (2T) [1/s] for the largest ρ: the held loop's certified decay rate
        (V(ē_{k+1}) ≤ e^{−2 α_T T} V(ē_k) at every checked state)."""
        return -math.log(self.ratio) / (2.0 * self.period) if self.ratio > 0 else math.inf

    @property
    def converges(self) -> bool:
        """α_T > 0: V contracts over every checked period (the held loop converges there)."""
        return self.ratio < 1.0 and self.diverging == 0

    @property
    def holds(self) -> bool:
        """α_T ≥ α: the claimed decay rate holds for the held loop at this rate."""
        return self.decay >= self.alpha and self.violations == 0

    def to_dict(self) -> dict:
        return {"rate": self.rate, "alpha": self.alpha, "worst_ratio": self.worst_ratio,
                "worst_state": self.worst_state.to_dict(), "violations": self.violations,
                "diverging": self.diverging, "samples": self.samples, "searched_ratio": self.searched_ratio,
                "searched_state": None if self.searched_state is None else self.searched_state.to_dict(),
                "decay": self.decay, "converges": self.converges, "holds": self.holds}

    @classmethod
    def from_dict(cls, d: dict) -> "HeldCheck":
        ss = d.get("searched_state")
        sr = d.get("searched_ratio")
        return cls(float(d["rate"]), float(d["alpha"]), float(d["worst_ratio"]), State.from_dict(d["worst_state"]),
                   int(d["violations"]), int(d["diverging"]), int(d["samples"]),
                   None if sr is None else float(sr), None if ss is None else State.from_dict(ss))

    def summary(self) -> str:
        """Two lines for people."""
        verdict = "HOLDS" if self.holds else ("converges, below the claimed rate" if self.converges else "FAILS")
        return (f"held loop at {self.rate:g} Hz (u held over T = {1e3 * self.period:.4g} ms, plant frozen over a "
                f"period): {verdict}\n  certified held decay α_T = {self.decay:+.4g} 1/s (claimed α = "
                f"{self.alpha:g}); worst V ratio per period {self.ratio:.6g} (e^(-2αT) = "
                f"{math.exp(-2 * self.alpha * self.period):.6g}); {self.violations} / {self.samples} states "
                f"below α, {self.diverging} not contracting"
                + ("" if self.searched_ratio is None else f"; search worst ratio {self.searched_ratio:.6g}"))


@dataclass(frozen=True)
class BoundCheck:
    """The ultimate bound of a design for uncertain inertial parameters, checked on the true loop with
    sampled parameters as well as states (:mod:`ctpdc.verification.ultimate`).

    alpha [1/s], level V∞: the claim V̇ ≤ −2α(V − V∞) for every state of Ω (θ in the model's box)
    and every parameter of the set; worst : the largest (V̇ + 2α(V − V∞)) / (2α V∞) found (> 0: a
    violation), at worst_state, worst_parameters (θ_π (4 + n,): mass, centre of mass, body scales)
    and worst_acceleration a_d (n,); violations : evaluations with a positive value; not_decreasing :
    evaluations with V > V∞ and V̇ ≥ 0 (the bound's ellipsoid not attracting there);
    disturbance_outside : evaluations where the disturbance leaves the design's bounds (|d_i| > d̄_i
    or ‖W (G − I) W⁻¹‖₂ > δ: the certificate's premise fails), disturbance_excess the largest relative
    excess (max_i |d_i|/d̄_i − 1, ‖·‖/δ − 1), at disturbance_state, disturbance_parameters; states,
    points : sampled states and parameter points (each state with every point); theta_outside : states
    skipped, θ outside the model's box; parameters : the parameter set checked (in words);
    within_design : whether it lies in the design's set (False: the check tests more than is claimed)
    """

    alpha: float
    level: float
    worst: float
    worst_state: State
    worst_parameters: tuple
    worst_acceleration: tuple
    violations: int
    not_decreasing: int
    disturbance_outside: int
    disturbance_excess: float
    disturbance_state: State
    disturbance_parameters: tuple
    states: int
    points: int
    theta_outside: int
    parameters: str
    within_design: bool

    @property
    def evaluations(self) -> int:
        """Checked (state, parameter) pairs: (states − theta_outside) × points."""
        return (self.states - self.theta_outside) * self.points

    @property
    def premise_holds(self) -> bool:
        """The disturbance stays within the design's bounds d̄, δ at every checked pair."""
        return self.disturbance_outside == 0

    @property
    def holds(self) -> bool:
        """V̇ ≤ −2α(V − V∞) at every checked pair and the disturbance within the design's bounds."""
        return self.violations == 0 and self.not_decreasing == 0 and self.premise_holds

    def to_dict(self) -> dict:
        return {"alpha": self.alpha, "level": self.level, "worst": self.worst,
                "worst_state": self.worst_state.to_dict(), "worst_parameters": list(self.worst_parameters),
                "worst_acceleration": list(self.worst_acceleration), "violations": self.violations,
                "not_decreasing": self.not_decreasing, "disturbance_outside": self.disturbance_outside,
                "disturbance_excess": self.disturbance_excess, "disturbance_state": self.disturbance_state.to_dict(),
                "disturbance_parameters": list(self.disturbance_parameters), "states": self.states,
                "points": self.points, "theta_outside": self.theta_outside, "parameters": self.parameters,
                "within_design": self.within_design, "holds": self.holds}

    @classmethod
    def from_dict(cls, d: dict) -> "BoundCheck":
        num = lambda x: -math.inf if x is None else float(x)  # noqa: E731 - −inf (nothing checked) is null in JSON
        return cls(float(d["alpha"]), float(d["level"]), num(d["worst"]), State.from_dict(d["worst_state"]),
                   tuple(float(x) for x in d["worst_parameters"]), tuple(float(x) for x in d["worst_acceleration"]),
                   int(d["violations"]), int(d["not_decreasing"]), int(d["disturbance_outside"]),
                   num(d["disturbance_excess"]), State.from_dict(d["disturbance_state"]),
                   tuple(float(x) for x in d["disturbance_parameters"]), int(d["states"]), int(d["points"]),
                   int(d["theta_outside"]), str(d["parameters"]), bool(d["within_design"]))

    def summary(self) -> str:
        """A few lines for people."""
        verdict = "HOLDS" if self.holds else "VIOLATED"
        scope = "" if self.within_design else " (a WIDER set than the design's)"
        out = [f"ultimate bound for {self.parameters}{scope}: V̇ ≤ −2α(V − V∞) with α = {self.alpha:g}, "
               f"V∞ = {self.level:.4g}: {verdict} on the true loop",
               f"  worst (V̇ + 2α(V − V∞)) / (2αV∞) = {self.worst:+.4g}; {self.violations} / {self.evaluations} "
               f"(state, parameter) pairs violate it, {self.not_decreasing} with V > V∞ and V̇ ≥ 0"]
        if self.violations:
            out.append(f"  worst at {self.worst_state.text(', ')}, parameters {list(self.worst_parameters)}, "
                       f"a_d = {list(self.worst_acceleration)}")
        out.append(f"  disturbance outside the design's bounds (|d_i| > d̄_i or ‖W(G − I)W⁻¹‖ > δ) at "
                   f"{self.disturbance_outside} pairs (largest relative excess {self.disturbance_excess:+.3g}"
                   + (f", parameters {list(self.disturbance_parameters)})" if self.disturbance_outside else ")"))
        if self.disturbance_outside and not self.violations:
            out.append("  the certificate does not cover these parameters (its premise fails); the claimed inequality "
                       "itself held at the checked pairs, which the certificate does not promise")
        out.append(f"  {self.states} states ({self.theta_outside} with θ outside the box skipped) × {self.points} "
                   "parameter points")
        return "\n".join(out)


@dataclass(frozen=True)
class Verification:
    """Result of :func:`verify`.

    alpha : the claimed decay rate [1/s]; the claimed condition is V̇ ≤ −2αV
    true_decay, true_plain : checks of the real closed loop at α and at 0
    model_decay, model_plain : the same for the design's model
    true_rate, model_rate : the smallest decay rate V certifies over the sampled states,
        min over states of max{r : V̇ ≤ −2rV at that state} [1/s]; the claimed
        condition holds at the samples iff true_rate ≥ alpha (negative: V grows somewhere)
    theta_outside : sampled states whose θ leaves the model's box
    theta_excess : largest excursion beyond the box, in units of the parameter's span
    mass_outside : descriptor designs with a mass model: sampled states whose M(q)
        parameters φ leave the mass model's box, or for the mass ball whose
        ‖M0^{-1/2}(M(q) − M0)M0^{-1/2}‖₂ exceeds δ (None otherwise)
    adversarial : the local search (None when not run)
    samples, seed : sampled states and seed
    nodes : Gauss–Legendre nodes used for N1, N2; node_error : pilot estimate of their
        relative error (max |rule(m) − rule(2m)| / (max |entry| + 1))
    time : total wall time [s]; sampling_time : of the sampling stage [s]
    throughput : sampled states per second of the sampling stage
    n_jobs, backend : as requested
    inertia, formulation, gain_kind : copied from the design
    held : the held loop at ``rate`` (:class:`HeldCheck`), None when no rate was checked
    theta_search : the search for θ outside the model's box (:class:`ModelSearch`), None when
        not run (no adversarial search, or no parameters)
    mass_search : the same for M(q) and the mass model (descriptor designs with one), else None
    bound : a design for uncertain inertial parameters: its ultimate bound checked on the true loop with
        sampled parameters (:class:`BoundCheck`), else None; :attr:`holds` then requires it
    """

    alpha: float
    true_decay: ConditionCheck
    true_plain: ConditionCheck
    model_decay: ConditionCheck
    model_plain: ConditionCheck
    true_rate: float
    model_rate: float
    theta_outside: int
    theta_excess: float
    mass_outside: int | None
    adversarial: AdversarialSearch | None
    samples: int
    seed: int
    nodes: int
    node_error: float
    time: float
    sampling_time: float
    throughput: float
    n_jobs: int | None
    backend: str | None
    inertia: str
    formulation: str
    gain_kind: str
    held: HeldCheck | None = None
    theta_search: ModelSearch | None = None
    mass_search: ModelSearch | None = None
    bound: BoundCheck | None = None

    @property
    def rate(self) -> float | None:
        """The control rate [Hz] the held loop was checked at, or None (continuous time only)."""
        return None if self.held is None else self.held.rate

    @property
    def worst_eigenvalue(self) -> float:
        """Largest λ of the claimed condition on the true loop (samples and adversarial search)."""
        w = self.true_decay.worst
        if self.adversarial is not None:
            w = max(w, self.adversarial.worst)
        return w

    @property
    def worst_state(self) -> State:
        """Where :attr:`worst_eigenvalue` occurs."""
        if self.adversarial is not None and self.adversarial.worst > self.true_decay.worst:
            return self.adversarial.worst_state
        return self.true_decay.worst_state

    @property
    def violation_fraction(self) -> float:
        """Fraction of sampled states violating the claimed condition on the true loop."""
        return self.true_decay.fraction

    @property
    def model_holds(self) -> bool:
        """The robot stays in the design's model at every sampled and searched state: θ in the
        model's box and (descriptor designs with a mass model) M(q) in the mass model."""
        searched = all(s is None or s.inside for s in (self.theta_search, self.mass_search))
        return self.theta_outside == 0 and not self.mass_outside and searched

    @property
    def condition_holds(self) -> bool:
        """No sampled or searched state violates the claimed condition on the true loop, and, when
        a rate was checked, the held loop keeps the claimed rate there (:attr:`HeldCheck.holds`)."""
        continuous = self.worst_eigenvalue <= 0.0 and self.true_decay.violations == 0
        return continuous and (self.held is None or self.held.holds)

    @property
    def holds(self) -> bool:
        """:attr:`condition_holds` and :attr:`model_holds`: the claimed condition holds at every
        checked state and the robot stays in the design's model there (the certificate's premise)."""
        return self.condition_holds and self.model_holds and (self.bound is None or self.bound.holds)

    def to_dict(self) -> dict:
        """JSON-ready dict (plain floats, ints, strings, lists)."""
        return {"alpha": self.alpha, "holds": self.holds, "worst_eigenvalue": self.worst_eigenvalue,
                "violation_fraction": self.violation_fraction, "worst_state": self.worst_state.to_dict(),
                "true_decay": self.true_decay.to_dict(), "true_plain": self.true_plain.to_dict(),
                "model_decay": self.model_decay.to_dict(), "model_plain": self.model_plain.to_dict(),
                "true_rate": self.true_rate, "model_rate": self.model_rate,
                "theta_outside": self.theta_outside, "theta_excess": self.theta_excess,
                "mass_outside": self.mass_outside,
                "adversarial": None if self.adversarial is None else self.adversarial.to_dict(),
                "samples": self.samples, "seed": self.seed, "nodes": self.nodes,
                "node_error": self.node_error, "time": self.time, "sampling_time": self.sampling_time,
                "throughput": self.throughput, "n_jobs": self.n_jobs, "backend": self.backend,
                "inertia": self.inertia, "formulation": self.formulation, "gain_kind": self.gain_kind,
                "rate": self.rate, "held": None if self.held is None else self.held.to_dict(),
                "model_holds": self.model_holds,
                "theta_search": None if self.theta_search is None else self.theta_search.to_dict(),
                "mass_search": None if self.mass_search is None else self.mass_search.to_dict(),
                "bound": None if self.bound is None else self.bound.to_dict()}

    @classmethod
    def from_dict(cls, d: dict) -> "Verification":
        """Inverse of :meth:`to_dict` (derived fields are recomputed, not read). Records written
        before the model searches (no ``theta_search``, ``mass_search``) load with them absent."""
        try:
            adv = d["adversarial"]
            searches = [None if d.get(k) is None else ModelSearch.from_dict(d[k]) for k in ("theta_search",
                                                                                          "mass_search")]
            return cls(float(d["alpha"]), ConditionCheck.from_dict(d["true_decay"]),
                       ConditionCheck.from_dict(d["true_plain"]), ConditionCheck.from_dict(d["model_decay"]),
                       ConditionCheck.from_dict(d["model_plain"]), float(d["true_rate"]),
                       float(d["model_rate"]), int(d["theta_outside"]),
                       float(d["theta_excess"]),
                       None if d["mass_outside"] is None else int(d["mass_outside"]),
                       None if adv is None else AdversarialSearch.from_dict(adv),
                       int(d["samples"]), int(d["seed"]), int(d["nodes"]), float(d["node_error"]),
                       float(d["time"]), float(d["sampling_time"]), float(d["throughput"]),
                       d["n_jobs"], d["backend"], str(d["inertia"]), str(d["formulation"]),
                       str(d["gain_kind"]), None if d.get("held") is None else HeldCheck.from_dict(d["held"]),
                       *searches, None if d.get("bound") is None else BoundCheck.from_dict(d["bound"]))
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(f"verification record: missing or malformed field ({exc}); "
                             "re-run `ctpdc verify` to regenerate it") from exc

    def summary(self) -> str:
        """A one-screen text report."""
        def line(c: ConditionCheck) -> str:
            return (f"  {c.system:<5s} α = {c.alpha:<6.3g} worst λ = {c.worst:+.4e}   violations "
                    f"{c.violations:>7d} / {c.samples} ({100 * c.fraction:.2f} %)")

        def st(s: State) -> str:
            return s.text("  ", "\n    ")

        at = "" if self.held is None else f" and at {self.held.rate:g} Hz"
        head = (f"verification ({self.formulation}, inertia={self.inertia}, {self.gain_kind} gains): "
                f"V̇ ≤ −2αV with α = {self.alpha:g}")
        if self.bound is not None and not self.bound.holds and self.condition_holds and self.model_holds:
            out = [f"{head} holds on the nominal loop{at}, but the ULTIMATE BOUND IS VIOLATED on the true loop "
                   f"with the parameters off their nominal values ({self.bound.parameters})"]
        elif self.holds or not self.condition_holds:
            out = [f"{head} {'HOLDS' if self.holds else 'VIOLATED'} on the true closed loop{at}"]
        else:
            out = [f"{head} DOES NOT HOLD: the robot leaves the design's model inside Ω (the condition "
                   f"itself holds at the checked states of the true closed loop{at})"]
        for srch, outside, what in ((self.theta_search, self.theta_outside, "θ outside the model's box"),
                                    (self.mass_search, self.mass_outside, "M(q) outside the mass model")):
            if srch is not None and not srch.inside:
                out.append(f"  {srch.line()}")
            elif outside:
                out.append(f"  {what} at {outside} / {self.samples} sampled states")
        out += [f"  worst λ_max(He(P D (A+BF)) + 2αP) = {self.worst_eigenvalue:+.4e}, "
               f"violating fraction {100 * self.violation_fraction:.3f} %",
               f"  worst state: {st(self.worst_state)}",
               "checks over the sampled states (λ > 0 is a violation):",
               line(self.true_decay), line(self.true_plain), line(self.model_decay), line(self.model_plain),
               f"  certified decay rate over the samples: true loop {self.true_rate:+.4g} 1/s, "
               f"model {self.model_rate:+.4g} 1/s (claimed {self.alpha:g})",
               f"  θ outside the model's box at {self.theta_outside} / {self.samples} states "
               f"(largest excursion {self.theta_excess:.3g} × span)"]
        if self.mass_outside is not None:
            out.append(f"  M(q) outside the mass model (polytope box, or ball ‖Δ‖ > δ) at {self.mass_outside} / "
                       f"{self.samples} states")
        if self.adversarial is not None:
            a = self.adversarial
            out.append(f"adversarial search: {a.starts} starts, {a.evaluations} evaluations, worst λ = "
                       f"{a.worst:+.4e} (sampled worst {a.sampled_worst:+.4e})"
                       + ("" if a.theta_inside else ", θ outside the box there"))
        out += [f"model search: {srch.line()}" for srch in (self.theta_search, self.mass_search) if srch is not None]
        if self.bound is not None:
            out.append(self.bound.summary())
        if self.held is not None:
            out.append(self.held.summary())
        else:
            out.append("held loop: not checked (no control rate: continuous time only)")
        out.append(f"{self.samples} states, seed {self.seed}, {self.nodes} Gauss–Legendre nodes "
                   f"(pilot error {self.node_error:.1e}); {self.time:.2f} s total, "
                   f"{self.throughput:,.0f} states/s sampling")
        return "\n".join(out)


@dataclass(frozen=True)
class StateValues:
    """Per-state values from :func:`evaluate`; every array has leading dimension B.

    true_decay, true_plain, model_decay, model_plain : (B,) λ_max values
    theta : (B, p) scheduled parameters; inside : (B,) bool, θ within the model's box
    mass_inside : (B,) bool, φ(M(q)) within the mass model's box, or M(q) within the mass ball
        (descriptor designs), else None
    true_rate, model_rate : (B,) the decay rate V certifies at the state: V̇ ≤ −2·rate·V
        [1/s] (the claimed condition holds there iff rate ≥ alpha)
    """

    true_decay: np.ndarray
    true_plain: np.ndarray
    model_decay: np.ndarray
    model_plain: np.ndarray
    theta: np.ndarray
    inside: np.ndarray
    mass_inside: np.ndarray | None = None
    true_rate: np.ndarray | None = None
    model_rate: np.ndarray | None = None
