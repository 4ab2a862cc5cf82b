"""Sector bounds of the entries of −N1, −N2 over a domain (shared/DESIGN.md §5): proven or searched.

N1, N2 are averages of the Jacobians ∂N/∂q, ∂N/∂v along the segment from
(q, v) to (q_d, v_d). Over a box domain the segment stays in the box and
equals the Jacobian when the ends meet, so the range of each entry of −N1
(−N2) is exactly the range of −∂N/∂q (−∂N/∂v) over the (q, v) box: a search
in 2n dimensions. For a tube domain the same search runs over the tube's
(q, v) state box (:meth:`Domain.state_box`): every segment of the tube lies
in that box, so the bounds are valid, but they over-approximate the tube's
true ranges.

The stage, for every entry at once (the search itself lives in :mod:`.search`):

1. sampling: seeded scrambled Sobol states of the box, streaming min/max;
2. refinement: multistart L-BFGS-B of each entry's min and max from the extremes of its
   ``refine_starts`` best segments and ``random_starts`` uniform random states (budget ∝ p);
3. an adversarial pass: an independent multistart (``adversarial_starts`` random states per
   bound and round, its own seed stream) trying to beat step 2; its first round's excess beyond
   the refined extremes, per entry as a fraction of the span, is reported
   (:attr:`SectorBounds.adversarial_excess`) and sets the margin; later rounds search again the
   entries the previous round beat (``last_round_excess``: what the last one still found), and
   every value attained joins the reached range;
4. bounds, of one of two kinds (:attr:`SectorBounds.kind`):

   - ``"proven"`` (arms of up to 3 joints, ``prove`` not False): a rigorous enclosure of every
     entry over the box by :mod:`.proof` (exact finite expansion of the entries + branch and
     bound); no margin is added: the bounds contain the range by proof, and are at most
     ``proof_tol`` × span wider than a value the arm attains;
   - ``"searched"``: the reached range widened on both sides by the margin
     m = max(``margin``, ``margin_factor`` × the largest adversarial excess) × span: an explicit,
     reported choice (:attr:`SectorBounds.margin`); the true range may still exceed them;
     used when no proof is attempted or the proof does not complete within its cell budget;

5. validation on fresh held-out Sobol samples (another seed stream), counting samples outside
   the final bounds and outside the reached range.

Entries whose span is at most ``const_tol`` times the largest magnitude of
their matrix (at least 1) are constant and not scheduled.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from ..dynamics import dynamics_of
from ..errors import InputError
from .convex import ConvexModel
from .domain import Domain
from .proof import DEFAULT_MAX_CELLS, DEFAULT_PROOF_TOL, Expansion, enclose, expansion
from .search import (DEFAULT_ADVERSARIAL_STARTS, DEFAULT_CONST_TOL, DEFAULT_MARGIN, DEFAULT_MARGIN_FACTOR,
                     DEFAULT_RANDOM_STARTS, adversarial_pass, check_search_options, held_out, margin_from_excess,
                     one_blas_thread, refine_extremes, sample_extremes, seed_stream, sobol_points)

__all__ = ["SectorBounds", "sector_bounds", "convex_model", "DEFAULT_MARGIN", "DEFAULT_MARGIN_FACTOR",
           "DEFAULT_CONST_TOL", "BOUND_KINDS"]

#: What :attr:`SectorBounds.kind` can be.
BOUND_KINDS = ("proven", "searched")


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
    lower, upper : (p,)              final bounds: the proof's enclosure (kind "proven") or the
                                     reached range widened by ``margin`` × span each side ("searched")
    kind : str                       "proven" | "searched" (module docstring)
    sampled_lower, sampled_upper     extremes of the Sobol samples
    refined_lower, refined_upper     reached range: values attained at states of the box by the
                                     refinement and the adversarial pass (inner bounds)
    margin : float                   the margin used, fraction of each span (refined_upper −
                                     refined_lower): max(margin_floor, margin_factor × the largest
                                     adversarial excess) when searched, 0 when proven
    margin_floor, margin_factor      the requested floor and factor k of that rule
    adversarial_excess : (p,)        per entry, how far the adversarial pass (its first round) got beyond
                                     the refinement's extremes, fraction of the span (0: nothing beyond)
    last_round_excess : (p,)         the same for the last round that searched the entry, beyond
                                     everything found before it
    adversarial_rounds : int         rounds of the adversarial pass (later rounds: the entries beaten)
    random_starts, adversarial_starts : int   random starts per bound of the two multistarts
    proof : str                      how the kind was reached: the proof's method and cells, or
                                     why there is no proof
    const_entries : (c, 3) int       entries with span ≤ const_tol × scale: not scheduled
    const_values : (c,)              their values of −N1 / −N2 (mid-range)
    samples, validate, seed : int    sample counts and the seed
    validation_outside : int         held-out samples with some entry outside [lower, upper]
    validation_outside_refined : int held-out samples outside [refined_lower, refined_upper]
    validation_excess : float        largest held-out excursion beyond the refined bounds, fraction of span
    const_max_deviation : float      largest deviation of a constant entry from its value (held-out, or
                                     the proof's bound when proven)
    widening : (p,)                  per entry, (sampled span → refined span) widening as a fraction
                                     of the refined span
    widening_median, widening_max : float
    refine_evaluations : int         feature evaluations spent in refinement and the adversarial pass
    timings : dict                   seconds: sample_s, refine_s, adversarial_s, proof_s, validate_s, total_s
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
    kind: str = "searched"
    margin_floor: float | None = None
    margin_factor: float | None = None
    adversarial_excess: np.ndarray | None = None
    last_round_excess: np.ndarray | None = None
    adversarial_rounds: int = 0
    random_starts: int = 0
    adversarial_starts: int = 0
    proof: str = ""

    def __post_init__(self):
        if self.kind not in BOUND_KINDS:
            raise InputError(f"SectorBounds: kind must be one of {', '.join(BOUND_KINDS)}, got {self.kind!r}")
        for name in ("adversarial_excess", "last_round_excess"):
            if getattr(self, name) is None:
                object.__setattr__(self, name, np.zeros(len(self.names)))

    @property
    def p(self) -> int:
        """Number of scheduled entries."""
        return len(self.names)

    @property
    def proven(self) -> bool:
        """Whether the bounds contain every entry's range by proof (:mod:`.proof`)."""
        return self.kind == "proven"

    @property
    def largest_excess(self) -> float:
        """The largest adversarial excess over the entries (fraction of span; 0 when none)."""
        return float(np.max(self.adversarial_excess)) if self.p else 0.0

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

    def summary(self) -> str:
        """One line for people: kind, entries, margin rule, adversarial excess, validation."""
        if self.proven:
            how = f"proven ({self.proof})"
        else:
            how = (f"searched, margin {self.margin:.4g} of span = max(floor {self.margin_floor:g}, "
                   f"{self.margin_factor:g} x largest adversarial excess {self.largest_excess:.3g})")
        return (f"sector bounds: {self.p} scheduled entries, {how}; {self.validation_outside} of {self.validate} "
                f"held-out samples outside")

    def to_dict(self) -> dict:
        """JSON-ready summary (no reduction samples)."""
        d = {"robot": self.robot_name, "n": self.n, "names": list(self.names),
             "entries": self.entries.tolist(), "lower": self.lower.tolist(), "upper": self.upper.tolist(),
             "kind": self.kind, "proof": self.proof,
             "sampled_lower": self.sampled_lower.tolist(), "sampled_upper": self.sampled_upper.tolist(),
             "refined_lower": self.refined_lower.tolist(), "refined_upper": self.refined_upper.tolist(),
             "margin": self.margin, "margin_floor": self.margin_floor, "margin_factor": self.margin_factor,
             "adversarial_excess": np.asarray(self.adversarial_excess).tolist(),
             "last_round_excess": np.asarray(self.last_round_excess).tolist(),
             "adversarial_rounds": self.adversarial_rounds,
             "largest_excess": self.largest_excess, "random_starts": self.random_starts,
             "adversarial_starts": self.adversarial_starts, "const_entries": self.const_entries.tolist(),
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
        """Inverse of :meth:`to_dict` (records without the kind fields are read as searched)."""
        from .reduction import Reduction
        arr = lambda k: np.asarray(d[k], float)  # noqa: E731
        ent = lambda k: np.asarray(d[k], int).reshape(-1, 3)  # noqa: E731
        opt = lambda k: None if d.get(k) is None else float(d[k])  # noqa: E731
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
                       reduction=Reduction.from_dict(d["reduction"]) if "reduction" in d else None,
                       kind=str(d.get("kind", "searched")), margin_floor=opt("margin_floor"),
                       margin_factor=opt("margin_factor"),
                       adversarial_excess=(np.asarray(d["adversarial_excess"], float)
                                           if "adversarial_excess" in d else None),
                       last_round_excess=(np.asarray(d["last_round_excess"], float)
                                           if "last_round_excess" in d else None),
                       adversarial_rounds=int(d.get("adversarial_rounds", 0)),
                       random_starts=int(d.get("random_starts", 0)),
                       adversarial_starts=int(d.get("adversarial_starts", 0)), proof=str(d.get("proof", "")))
        except KeyError as exc:
            raise InputError(f"SectorBounds.from_dict: missing field {exc.args[0]!r}") from exc


def _entry_names(entries) -> tuple:
    return tuple(f"-N{m + 1}[{i},{j}]" for m, i, j in entries)


def _check_prove(prove):
    if prove not in ("auto", True, False):
        raise InputError(f"prove must be 'auto', True or False, got {prove!r}")


def sector_bounds(robot, domain: Domain, *, samples: int = 100_000, seed: int = 0,
                  margin: float = DEFAULT_MARGIN, refine: bool = True, validate: int = 100_000,
                  n_jobs: int | None = None, backend: str | None = None, progress: bool = False,
                  const_tol: float = DEFAULT_CONST_TOL, reduce_samples: int = 1024,
                  reduce_tol: float = 1e-9, refine_starts: int = 2, random_starts: int = DEFAULT_RANDOM_STARTS,
                  adversarial_starts: int = DEFAULT_ADVERSARIAL_STARTS,
                  margin_factor: float = DEFAULT_MARGIN_FACTOR, prove="auto",
                  proof_tol: float = DEFAULT_PROOF_TOL, proof_cells: int = DEFAULT_MAX_CELLS) -> SectorBounds:
    """Bounds of every non-constant entry of −N1, −N2 over ``domain``, proven or searched (module docstring).

    Parameters
    ----------
    robot : Robot
    domain : Domain                  box (exact ranges) or tube (valid over its state box)
    samples : int                    Sobol samples of the (q, v) state box
    seed : int                       seeds the sampling (stream 0), validation (1), reduction (2, 3),
                                     refinement starts (4), adversarial starts (5), proof check (6)
    margin : float                   floor of the safety margin of searched bounds, fraction of each span
                                     added on both sides (0 allowed)
    margin_factor : float            k in margin = max(floor, k × largest adversarial excess)
    refine : bool                    multistart local optimization (refinement and adversarial pass)
    validate : int                   held-out samples counted against the bounds (0 skips)
    n_jobs, backend                  see :func:`ctpdc.parallel.parallel_map`; results do not depend on them
    progress : bool                  rich progress bars (terminal only)
    const_tol : float                an entry is constant when its span ≤ const_tol × max(1, the
                                     largest |entry| of its matrix)
    reduce_samples : int             states (fit and as many held out) for detecting affine
                                     dependence among the entries (0 skips; see :mod:`.reduction`)
    reduce_tol : float               relative tolerance of that detection
    refine_starts : int              local optimizations per bound from the extremes of the best
                                     segments of 8192 samples
    random_starts : int              more per bound from uniform random states
    adversarial_starts : int         random starts per bound of the adversarial pass (0 skips it)
    prove : 'auto' | True | False    'auto'/True: prove the bounds when the arm allows it (up to 3
                                     revolute/prismatic joints, :func:`.proof.proof_obstacle`); True
                                     raises when it does not; False: searched bounds only
    proof_tol : float                the proof's tolerance, fraction of each span
    proof_cells : int                branch-and-bound cells per entry before the proof gives up

    Damping D adds the constant D to the diagonal of ∂N/∂v (so of N2). For a tube domain the
    search covers the tube's (q, v) state box: valid, but wider than the tube's true ranges.
    """
    check_search_options(samples, seed, margin, validate, const_tol, refine_starts, random_starts=random_starts,
                         adversarial_starts=adversarial_starts, margin_factor=margin_factor)
    _check_prove(prove)
    if isinstance(reduce_samples, bool) or not isinstance(reduce_samples, (int, np.integer)) or reduce_samples < 0:
        raise InputError(f"reduce_samples must be a non-negative integer (0 skips), got {reduce_samples!r}")
    if not (isinstance(proof_tol, (int, float)) and math.isfinite(proof_tol) and proof_tol > 0):
        raise InputError(f"proof_tol must be a finite number > 0 (fraction of each span), got {proof_tol!r}")
    if isinstance(proof_cells, bool) or not isinstance(proof_cells, (int, np.integer)) or proof_cells < 1:
        raise InputError(f"proof_cells must be a positive integer, got {proof_cells!r}")
    if not isinstance(domain, Domain):
        raise InputError(f"domain must be a ctpdc.Domain, got {type(domain).__name__}")
    if domain.n != robot.n:
        raise InputError(f"domain has {domain.n} joints but robot {robot.name!r} has {robot.n}")
    search = _Plan(samples, seed, margin, margin_factor, refine, refine_starts, random_starts, adversarial_starts,
                   prove, proof_tol, int(proof_cells))
    with one_blas_thread():
        return _sector_bounds(robot, domain, search, validate, n_jobs, backend, progress, const_tol,
                              reduce_samples, reduce_tol)


@dataclass(frozen=True)
class _Plan:
    """The search options of one call (validated)."""

    samples: int
    seed: int
    margin: float
    margin_factor: float
    refine: bool
    refine_starts: int
    random_starts: int
    adversarial_starts: int
    prove: object
    proof_tol: float
    proof_cells: int


def _prove(robot, quantity, lo, hi, plan: _Plan, features, rmn, rmx, seed):
    """(Enclosure or None, note): the proof of ``features`` (raw) over the box, or why there is none."""
    if plan.prove is False:
        return None, "not attempted (prove=False)"
    exp = expansion(robot, quantity, lo, hi, seed=seed)
    if not isinstance(exp, Expansion):
        if plan.prove is True:
            raise InputError(f"prove=True: the bounds of {robot.name!r} cannot be proven: {exp}")
        return None, f"no proof: {exp}"
    span = np.maximum(rmx[features] - rmn[features], 0.0)
    scale = max(1.0, float(np.max(np.abs(np.r_[rmn[features], rmx[features]])))) if len(features) else 1.0
    tol = np.maximum(plan.proof_tol * span, 1e-12 * scale)
    enc = enclose(exp, features, lo, hi, attained_min=rmn[features], attained_max=rmx[features], tol=tol,
                  max_cells=plan.proof_cells)
    if not enc.complete:
        if plan.prove is True:
            raise InputError(f"prove=True: the proof did not reach proof_tol = {plan.proof_tol:g} within "
                             f"proof_cells = {plan.proof_cells} cells per entry; raise proof_cells or proof_tol")
        return None, (f"proof incomplete: {plan.proof_cells} cells per entry did not reach {plan.proof_tol:g} "
                      f"of span ({enc.cells} cells, {enc.seconds:.1f} s); bounds searched")
    return enc, (f"exact trigonometric/polynomial expansion + branch and bound, within {plan.proof_tol:g} "
                 f"of span of attained values, {enc.cells} cells")


def _sector_bounds(robot, domain, plan: _Plan, validate, n_jobs, backend, progress, const_tol,
                   reduce_samples, reduce_tol) -> SectorBounds:
    n, nn = robot.n, robot.n ** 2
    t_start = time.perf_counter()
    seed = plan.seed
    ql, qh, vl, vh = domain.state_box()
    lo, hi = np.concatenate([ql, vl]), np.concatenate([qh, vh])
    offset = np.concatenate([np.zeros(nn), np.diag(robot.damping).ravel()])  # damping on ∂N/∂v

    # constant detection from the samples, then refinement of the rest
    pre = sample_extremes(robot, "rnea", lo, hi, samples=plan.samples, seed=seed, n_jobs=n_jobs, backend=backend,
                          progress=progress, what="sector bounds")
    fmin, fmax = pre.sampled_min + offset, pre.sampled_max + offset
    scale = np.repeat([max(1.0, np.abs(np.r_[fmin[:nn], fmax[:nn]]).max()),
                       max(1.0, np.abs(np.r_[fmin[nn:], fmax[nn:]]).max())], nn)
    sched = np.flatnonzero(fmax - fmin > const_tol * scale)
    const = np.setdiff1d(np.arange(2 * nn), sched)
    rmn, rmx = pre.sampled_min.copy(), pre.sampled_max.copy()
    evals = 0
    t_ref = time.perf_counter()
    if plan.refine and len(sched):
        rmn, rmx, evals = refine_extremes(robot, "rnea", lo, hi, pre, sched, n_jobs, backend, progress,
                                          plan.refine_starts, random_starts=plan.random_starts, seed=seed)
    t_ref = time.perf_counter() - t_ref
    excess_f = last_f = np.zeros(len(sched))
    t_adv, rounds = 0.0, 0
    if plan.refine and plan.adversarial_starts and len(sched):
        adv = adversarial_pass(robot, "rnea", lo, hi, sched, rmn, rmx, starts=plan.adversarial_starts, seed=seed,
                               n_jobs=n_jobs, backend=backend, progress=progress)
        rmn, rmx, excess_f, evals, t_adv = adv.minimum, adv.maximum, adv.excess, evals + adv.evaluations, adv.seconds
        last_f, rounds = adv.last_excess, adv.rounds
    # the proof covers the scheduled and the constant entries (raw features, no damping offset)
    t_proof = time.perf_counter()
    allf = np.concatenate([sched, const]).astype(int)
    enc, note = _prove(robot, "rnea", lo, hi, plan, allf, rmn, rmx, seed)
    t_proof = time.perf_counter() - t_proof
    # features f → entries z = −f
    to_entry = lambda k: (k // nn, (k % nn) // n, k % n)  # noqa: E731
    entries = np.array([to_entry(k) for k in sched], dtype=int).reshape(-1, 3)
    s_lo, s_hi = -(pre.sampled_max + offset)[sched], -(pre.sampled_min + offset)[sched]
    r_lo, r_hi = -(rmx + offset)[sched], -(rmn + offset)[sched]
    span = r_hi - r_lo
    c_entries = np.array([to_entry(k) for k in const], dtype=int).reshape(-1, 3)
    c_values = -(0.5 * (fmin + fmax))[const] + 0.0  # no −0
    if enc is not None:
        m = len(sched)
        lower, upper = -(enc.upper[:m] + offset[sched]), -(enc.lower[:m] + offset[sched])
        used_margin, kind = 0.0, "proven"
        proven_dev = (float(np.max(np.maximum(np.abs(-(enc.upper[m:] + offset[const]) - c_values),
                                              np.abs(-(enc.lower[m:] + offset[const]) - c_values))))
                      if len(const) else 0.0)
    else:
        used_margin = margin_from_excess(plan.margin, plan.margin_factor, excess_f)
        lower, upper = r_lo - used_margin * span, r_hi + used_margin * span
        kind, proven_dev = "searched", None
    widening = ((s_lo - r_lo) + (r_hi - s_hi)) / span if len(sched) else np.zeros(0)

    # validation on held-out samples: counts against final and refined bounds (features space)
    t_val = time.perf_counter()
    outside = outside_ref = 0
    excess = dev = 0.0
    if validate:
        big = np.full(2 * nn, np.inf)
        chk_lo, chk_hi = np.tile(-big, (2, 1)), np.tile(big, (2, 1))
        chk_lo[0, sched], chk_hi[0, sched] = -upper - offset[sched], -lower - offset[sched]
        chk_lo[1, sched], chk_hi[1, sched] = -r_hi - offset[sched], -r_lo - offset[sched]
        cnt, vmn, vmx = held_out(robot, "rnea", lo, hi, count=validate, seed=seed, check_lo=chk_lo,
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
    if proven_dev is not None:
        dev = max(dev, proven_dev)

    reduction = None
    if reduce_samples and len(sched) > 1:
        from .reduction import find_reduction
        Zf = -scheduled_jacobian_samples(robot, lo, hi, sched, offset, reduce_samples, seed_stream(seed, 2))
        Zc = -scheduled_jacobian_samples(robot, lo, hi, sched, offset, reduce_samples, seed_stream(seed, 3))
        reduction = find_reduction(Zf, Zc, span, tol=reduce_tol, names=_entry_names(entries))
    timings = {"sample_s": pre.timings["sample_s"], "refine_s": t_ref, "adversarial_s": t_adv,
               "proof_s": t_proof, "validate_s": t_val, "total_s": time.perf_counter() - t_start}
    return SectorBounds(
        n=n, names=_entry_names(entries), entries=entries, lower=lower, upper=upper,
        sampled_lower=s_lo, sampled_upper=s_hi, refined_lower=r_lo, refined_upper=r_hi, margin=float(used_margin),
        const_entries=c_entries, const_values=c_values, samples=int(plan.samples), validate=int(validate),
        seed=int(seed), validation_outside=outside, validation_outside_refined=outside_ref,
        validation_excess=excess, const_max_deviation=dev, widening=widening,
        widening_median=float(np.median(widening)) if len(widening) else 0.0,
        widening_max=float(np.max(widening)) if len(widening) else 0.0, refine_evaluations=int(evals),
        timings=timings, domain=domain, robot_name=robot.name, reduction=reduction, kind=kind,
        margin_floor=float(plan.margin), margin_factor=float(plan.margin_factor),
        adversarial_excess=np.asarray(excess_f, float), last_round_excess=np.asarray(last_f, float),
        adversarial_rounds=int(rounds), random_starts=int(plan.random_starts),
        adversarial_starts=int(plan.adversarial_starts if plan.refine else 0), proof=note)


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
