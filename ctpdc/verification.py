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
bounded local search from the worst samples. The model check uses the
design's model matrix A(θ) = ``design.model.A(θ)`` at the actual θ, with
D = I for ``inertia="ignore"`` (what the paper's Theorem 1 certifies) and, for
``inertia="descriptor"`` (whose LMIs include M(q)), D = diag(I, M̃⁻¹) with M̃ the
mass model's reconstruction M_c + Σ φ_l H_l of M(q), φ counted when outside its
box; so the gap between what the design assumed and what the robot does is visible.
For the norm-bounded mass ball (:class:`~ctpdc.embedding.MassBall`) the model's set
contains the real M(q) wherever ‖M0^{-1/2}(M(q) − M0)M0^{-1/2}‖₂ ≤ δ, so the model
check uses the real M, and ``mass_outside`` counts the states where that norm exceeds δ.
Each check also gives the decay rate V certifies at the state,
rate = −½ λ_max(L⁻¹ H L⁻ᵀ) with P = L Lᵀ, H = He(P D (A + B F)): V̇ ≤ −2·rate·V,
and the claimed condition holds there iff rate ≥ α (Sylvester's law of inertia).

Sampling is split into fixed chunks of :data:`CHUNK` states; chunk c draws
from ``numpy.random.default_rng([seed, c])``, so results do not depend on
``n_jobs`` or the back end. N1, N2 use a fixed Gauss–Legendre node count
chosen once per run on pilot states (random and extreme segments of Ω) by
comparing m and 2m nodes; the adversarial worst state is re-evaluated with
the adaptive :func:`ctpdc.factorize`. Per state the work is m calls of
Pinocchio's RNEA derivatives and one crba, made by the dynamics core
(:meth:`ctpdc.dynamics.Dynamics.factors`, which also chooses m: :func:`choose_nodes`);
everything else is batched over the chunk (numpy, BLAS, and C kernels for θ, the
solves M X = K and the definiteness tests), in work arrays kept across chunks. The worst values, violation counts and smallest rates of a chunk come from
batched Cholesky tests (λ_max(S) < t exactly when t·I − S factorizes;
:mod:`ctpdc._spectra`), with eigenvalues computed only at the states those
tests cannot place below the running maximum; they are exact to rounding.
"""

from __future__ import annotations

import math
import threading
import time
import uuid
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np

from ._spectra import Dense, LowRank, largest, positive_definite
from .embedding.mass import MassBall
from .dynamics import Factors, choose_nodes, dynamics_of
from .errors import InputError
from .factorization import factorize_batch
from .parallel import cpu_count, parallel_map, worker_robot

try:  # θ's gather, the solves M X = K (arithmetic on numpy buffers, ctpdc/_kernels.c)
    from . import _kernels
except ImportError:  # pragma: no cover - built without a C compiler: numpy
    _kernels = None

__all__ = ["Verification", "ConditionCheck", "AdversarialSearch", "StateValues", "verify", "evaluate",
           "choose_nodes"]

#: States per chunk: the unit of work and of seeding (never depends on n_jobs).
CHUNK = 2000
#: Largest batch of states checked together: a task's consecutive chunks are evaluated as one
#: batch, so the per-batch work of the proofs and of the numpy calls is shared (UR5 and Panda
#: tube designs: 0.75 of the bare calls at 2,000 states, 0.82 at 8,000). The results do not
#: depend on it: counts add, maxima and minima combine, and a batch's KEEP largest μ hold every
#: state of it that can be among the ADVERSARIAL_STARTS − 1 largest overall.
BATCH = 8000
#: Worst states kept per batch (starts for the adversarial search come from these).
KEEP = 8
#: Starts of the adversarial search.
ADVERSARIAL_STARTS = 8
#: Relative difference up to which the model's M̃ and constant entries are taken for the true ones.
_SAME_LOOP = 1e-14
#: From this many joints on, verify's Cholesky tests use the loops' low-rank structure (n×n).
_LOWRANK_N = 3


# ---------------------------------------------------------------- results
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

    def arrays(self) -> tuple:
        return tuple(np.array(a, float) for a in (self.q, self.v, self.q_d, self.v_d))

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
    def holds(self) -> bool:
        """True when no sampled or searched state violates the claimed condition."""
        return self.worst_eigenvalue <= 0.0 and self.true_decay.violations == 0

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
                "inertia": self.inertia, "formulation": self.formulation, "gain_kind": self.gain_kind}

    @classmethod
    def from_dict(cls, d: dict) -> "Verification":
        """Inverse of :meth:`to_dict` (derived fields are recomputed, not read)."""
        try:
            adv = d["adversarial"]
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
                       str(d["gain_kind"]))
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(f"verification record: missing or malformed field ({exc}); "
                             "re-run `ctpdc verify` to regenerate it") from exc

    def summary(self) -> str:
        """A one-screen text report."""
        def line(c: ConditionCheck) -> str:
            return (f"  {c.system:<5s} α = {c.alpha:<6.3g} worst λ = {c.worst:+.4e}   violations "
                    f"{c.violations:>7d} / {c.samples} ({100 * c.fraction:.2f} %)")

        def st(s: State) -> str:
            f = lambda t: "[" + ", ".join(f"{x:+.3f}" for x in t) + "]"  # noqa: E731
            return f"q = {f(s.q)}  v = {f(s.v)}\n    q_d = {f(s.q_d)}  v_d = {f(s.v_d)}"

        verdict = "HOLDS" if self.holds else "VIOLATED"
        out = [f"verification ({self.formulation}, inertia={self.inertia}, {self.gain_kind} gains): "
               f"V̇ ≤ −2αV with α = {self.alpha:g} {verdict} on the true closed loop",
               f"  worst λ_max(He(P D (A+BF)) + 2αP) = {self.worst_eigenvalue:+.4e}, "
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


# ---------------------------------------------------------------- kernel
class _Kernel:
    """What a worker needs from a design: picklable arrays and the model, domain."""

    def __init__(self, design, robot):
        missing = [f for f in ("P", "alpha", "gain_kind", "F", "model", "domain", "inertia")
                   if not hasattr(design, f)]
        if missing:
            raise InputError(f"verify: design lacks {', '.join(missing)}; pass a ctpdc Design")
        model = design.model
        n = int(model.n)
        if robot.n != n:
            raise InputError(f"verify: the design is for n = {n} joints, the robot {robot.name!r} has "
                             f"{robot.n}; load the robot the design was made for")
        P = np.array(design.P, dtype=float)
        if P.shape != (2 * n, 2 * n):
            raise InputError(f"verify: design.P must have shape ({2 * n}, {2 * n}), got {P.shape}")
        if not np.all(np.isfinite(P)):
            status = getattr(design, "status", None)
            raise InputError("verify: design.P has non-finite entries: the design has no solution"
                             + (f" (status {status!r})" if status else "") + "; fix the synthesis first")
        if np.max(np.abs(P - P.T)) > 1e-9 * max(1.0, np.max(np.abs(P))):
            raise InputError("verify: design.P is not symmetric; the design file is corrupt")
        P = 0.5 * (P + P.T)
        if np.linalg.eigvalsh(P)[0] <= 0:
            raise InputError("verify: design.P is not positive definite, so V = ēᵀPē is no Lyapunov "
                             "candidate; re-run the synthesis")
        alpha = float(design.alpha)
        if not (math.isfinite(alpha) and alpha >= 0):
            raise InputError(f"verify: design.alpha must be finite and >= 0, got {design.alpha}")
        kind = design.gain_kind
        F = np.array(design.F, dtype=float)
        p = model.p
        want = {"vertex": (2 ** p, n, 2 * n), "affine": (p + 1, n, 2 * n)}
        if kind not in want:
            raise InputError(f"verify: design.gain_kind must be 'vertex' or 'affine', got {kind!r}")
        if F.shape != want[kind]:
            raise InputError(f"verify: design.F has shape {F.shape}, expected {want[kind]} for "
                             f"{kind} gains over p = {p} parameters")
        if design.inertia not in ("ignore", "descriptor"):
            raise InputError(f"verify: design.inertia must be 'ignore' or 'descriptor', "
                             f"got {design.inertia!r}")
        self.n, self.p, self.P, self.alpha, self.kind = n, p, P, alpha, kind
        self.L = np.linalg.cholesky(P)
        self.Lt = self.L.T.copy()
        self.Linv = np.linalg.inv(self.L)
        E = np.zeros((2 * n, 2 * n))
        E[:, n:] = self.Lt[:, :n]
        self.C0 = E @ self.Linv.T
        self.F = F.reshape(F.shape[0], n * 2 * n)
        self.model, self.domain = model, design.domain
        Ac, G = np.asarray(model.A_const, float), np.asarray(model.G, float).reshape(p, 2 * n, 2 * n)
        top = np.hstack([np.zeros((n, n)), np.eye(n)])
        if not (np.array_equal(Ac[:n], top) and not np.any(G[:, :n])):
            raise InputError("verify: the design's model A(θ) must have the upper block [0 I] "
                             "(shared/DESIGN.md §4); the design file is corrupt")
        self.A_low, self.G_low = Ac[n:].reshape(-1), G[:, n:].reshape(p, -1)  # A(θ)'s lower block
        lo, hi = np.ascontiguousarray(model.lower, float), np.ascontiguousarray(model.upper, float)
        self._box = (lo, hi, 1.0 / (hi - lo))  # θ's box and 1 / its span
        self._sparse_maps(model)
        self._exact = self._exactness(model)
        self.inertia = design.inertia
        self.mass_model = getattr(design, "mass_model", None) if design.inertia == "descriptor" else None
        self.ball = isinstance(self.mass_model, MassBall)
        if self.ball:  # ‖M0^{-1/2} (M − M0) M0^{-1/2}‖ ≤ δ
            M0, delta = np.asarray(self.mass_model.M0, float).reshape(n, n), float(self.mass_model.delta)
            self.ball_hi, self.ball_lo = (1.0 + delta) * M0, (1.0 - delta) * M0
        elif self.mass_model is not None:
            self.M_const = np.asarray(self.mass_model.M_const, float).reshape(n, n)
            self.H = np.asarray(self.mass_model.H, float).reshape(-1, n, n)
        self.nodes = None  # set by verify / evaluate
        self._token = uuid.uuid4().hex  # the same in every pickled copy (see _resident)

    def _sparse_maps(self, model):
        """Gather forms of θ = L z + c (L with one nonzero per row) and of A(θ)'s lower block (each
        entry moved by one θ_k at most): the usual reduction, each θ_k scaling one raw entry.
        None where they do not apply.
        They replace two dense (B × p) products per chunk, the largest part of :meth:`loops`
        for the cube designs of 6- and 7-joint arms."""
        p = self.p
        self._theta_map = self._lower_map = None
        Lm = np.asarray(model.L, float)
        if p and np.all(np.count_nonzero(Lm, axis=1) == 1):
            col = np.argmax(Lm != 0, axis=1)
            # z = −N{m}[i, j] of entry (m, i, j), read from the rows (vec N1, vec N2)
            self._theta_map = (self._entry_columns(model)[col].astype(np.int64), -Lm[np.arange(p), col],
                               np.ascontiguousarray(model.c, float))
        nz = np.count_nonzero(self.G_low, axis=0)
        if p and np.all(nz <= 1):  # each entry of the block moved by one θ_k at most
            kj = np.argmax(self.G_low != 0, axis=0)  # (n·2n,), 0 where no θ_k moves the entry
            self._lower_map = (kj, self.G_low[kj, np.arange(len(kj))], self.A_low)

    def _entry_columns(self, model) -> np.ndarray:
        """Column of each scheduled raw entry (m, i, j) of the model in the rows
        NN = (vec N1, vec N2) (B, 2n²) of :meth:`_rows_of`."""
        n = self.n
        e = np.asarray(model.entries, int).reshape(-1, 3)
        return e[:, 0] * n * n + e[:, 1] * n + e[:, 2]

    def _exactness(self, model):
        """(NN columns, values) of the lower block's constant entries if the model's scheduled
        entries are exactly −N (A_low_j = a_j + Σ_k G_kj (c_k − Σ_e L_ke N_e), composed once);
        None if some scheduled entry is another function of N (a reduced parametrization)."""
        n, nn = self.n, self.n * self.n
        Lm = np.asarray(model.L, float)
        coef = np.zeros((n * 2 * n, 2 * nn))  # A_low as a linear map of NN = (vec N1, vec N2) ...
        if self.p:
            np.add.at(coef.T, self._entry_columns(model), -(self.G_low.T @ Lm).T)
            off = self.A_low + self.G_low.T @ np.asarray(model.c, float)  # ... plus an offset
        else:
            off = self.A_low.copy()
        j = np.arange(n * 2 * n)
        i, c = j // (2 * n), j % (2 * n)
        f = (c >= n) * nn + i * n + c % n  # the true entry −NN[:, f_j] of column j
        want = np.zeros_like(coef)
        want[j, f] = -1.0
        sched = np.any(coef != 0, axis=1)
        tol = 1e-12 * (1.0 + np.abs(off).max())
        if np.abs(coef[sched] - want[sched]).max(initial=0.0) > 1e-12 or np.abs(off[sched]).max(initial=0.0) > tol:
            return None
        return f[~sched], off[~sched]

    def parameters(self, N1, N2, NN=None) -> np.ndarray:
        """θ (B, p) of the design's model at factorizations N1, N2 (B, n, n); NN: their rows
        (vec N1, vec N2) (B, 2n²), when already formed."""
        if self._theta_map is None:
            return self.model.parameters(N1, N2)
        idx, scale, c = self._theta_map
        NN = self._rows_of(N1, N2) if NN is None else NN
        theta = self._empty("theta", (len(NN), len(idx)))
        np.take(NN, idx, axis=1, out=theta, mode="clip")  # valid indices; "raise" would buffer
        theta *= scale
        theta += c
        return theta

    def _scheduled(self, N1, N2, NN):
        """(θ, :meth:`excursion` of θ) from the rows NN: in one pass in C (ctpdc._kernels) where
        θ is a gather of NN, else :meth:`parameters` and :meth:`excursion`."""
        if _kernels is None or self._theta_map is None or not self.p:
            theta = self.parameters(N1, N2, NN)
            return theta, self.excursion(theta)
        idx, scale, c = self._theta_map
        B = len(NN)
        theta, excess = self._empty("theta", (B, self.p)), self._empty("excess", (B,))
        if B:
            _kernels.theta_box(np.ascontiguousarray(NN), idx, scale, c, *self._box, theta, excess)
        return theta, excess

    def _rows_of(self, N1, N2) -> np.ndarray:
        B, nn = len(N1), self.n * self.n
        NN = self._empty("NN", (B, 2 * nn))
        NN[:, :nn] = N1.reshape(B, nn)
        NN[:, nn:] = N2.reshape(B, nn)
        return NN

    # -- work arrays ------------------------------------------------------
    @contextmanager
    def reusing(self):
        """Within the block, the large work arrays of :meth:`dynamics` and :meth:`loops` are
        buffers kept across calls (each overwritten by the next call), not fresh allocations:
        fresh ones of a few MB per chunk are returned to the OS and fault their pages back in
        (about 1.3 page faults per state on Panda, 10 % of its throughput). Used by verify's
        chunks, whose results are reduced to numbers inside the block."""
        self._work = self.__dict__.setdefault("_work_arrays", {})
        try:
            yield
        finally:
            self._work = None

    def _empty(self, name: str, shape) -> np.ndarray:
        """np.empty(shape), or within :meth:`reusing` the kept buffer ``name``; each name is
        used for one array at a time."""
        work = self.__dict__.get("_work")
        if work is None:
            return np.empty(shape)
        size = math.prod(shape)
        buf = work.get(name)
        if buf is None or buf.size < size:
            buf = work[name] = np.empty(size)
        return buf[:size].reshape(shape)

    def excursion(self, theta) -> np.ndarray:
        """Per state, θ's largest excursion beyond the model's box in units of the span, (B,):
        max_k max(θ_k − upper_k, lower_k − θ_k) / span_k, ≤ 0 exactly when θ lies in the box
        (lower ≤ θ ≤ upper, as ``model.in_domain``), −inf when p = 0, NaN for a NaN θ."""
        if not self.p:
            return np.full(len(theta), -np.inf)
        lo, hi, inv_span = self._box
        e = np.subtract(theta, hi, out=self._empty("exc_hi", theta.shape))
        np.maximum(e, np.subtract(lo, theta, out=self._empty("exc_lo", theta.shape)), out=e)
        e *= inv_span
        return e.max(axis=1)

    def model_lower(self, theta) -> np.ndarray:
        """The lower block of the model's A(θ) (B, n·2n), rows first."""
        if self._lower_map is None:
            return self.A_low + theta @ self.G_low
        kj, g, a = self._lower_map
        return theta[:, kj] * g + a

    # -- gains ----------------------------------------------------------
    def gains(self, theta: np.ndarray) -> np.ndarray:
        """F(θ) for a batch θ (B, p) → (B, n, 2n)."""
        B = theta.shape[0]
        if self.kind == "affine":
            G = np.matmul(theta, self.F[1:], out=self._empty("BF", (B, self.F.shape[1])))
            G += self.F[0]
        else:
            mu = self.model.memberships(theta)  # (B, p, 2), clipped
            G = np.empty((B, self.F.shape[1]))
            per = max(1, (1 << 22) >> self.p)  # at most ~4M weights held at once
            for b0 in range(0, B, per):
                m = mu[b0:b0 + per]
                w = np.empty((len(m), 1 << self.p))
                w[:, 0] = 1.0
                for k in range(self.p):  # loop over p, never 2^p; bit k ↔ parameter k
                    h = 1 << k
                    np.multiply(w[:, :h], m[:, k, 1, None], out=w[:, h:2 * h])
                    w[:, :h] *= m[:, k, 0, None]
                G[b0:b0 + per] = w @ self.F
        return G.reshape(B, self.n, 2 * self.n)

    # -- Pinocchio part: N1, N2 by fixed-node Gauss–Legendre, and M ------
    def dynamics(self, robot, Q, V, Qd, Vd, stacked: bool = False):
        """(N1, N2, M), each (B, n, n), for states (B, n); with ``stacked``, (N, M): N (B, 2, n, n)
        holding N1 = N[:, 0] and N2 = N[:, 1] (damping included). The dynamics core's fixed
        ``nodes``-point rule (:meth:`ctpdc.dynamics.Dynamics.factors`), written into this
        kernel's work arrays (:meth:`reusing`)."""
        B, n = Q.shape
        out = Factors(self._empty("N", (B, 2, n, n)), self._empty("M", (B, n, n)))
        f = dynamics_of(robot).factors(Q, V, Qd, Vd, self.nodes, mass=True, out=out)
        return (f.N, f.M) if stacked else (f.N1, f.N2, f.M)

    def __getstate__(self):
        state = dict(self.__dict__)
        state.pop("_work_arrays", None)
        state.pop("_work", None)
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._copy = True  # came through pickling: a worker's copy (see _resident)

    def claimed(self, N1, N2, M) -> np.ndarray:
        """λ_max(He(P D (A + B F)) + 2αP) on the true loop only, (B,)."""
        Ht = self.matrices(N1, N2, M, model=False)[0]
        return np.linalg.eigvalsh(Ht + 2.0 * self.alpha * self.P)[:, -1]

    # -- numpy part ---------------------------------------------------------
    def loops(self, N1, N2, M, model: bool = True, NN=None):
        """The closed loops d/dt ē = [[0, I], [X]] ē: the lower blocks X (B, n, 2n) of the true
        loop, X = M⁻¹(B F − [N1 N2]), and of the model (None when ``model`` is False), and θ,
        θ's excursion beyond the box (:meth:`excursion`, ≤ 0 exactly when θ is inside), φ(M)
        inside the mass box (None unless a descriptor design).

        Where the model's loop is the true one (the design's A(θ) is exact, :meth:`_exact_A`,
        and its M̃ is M(q): the mass ball, or a polytope whose reconstruction equals M to
        rounding at every state), the true block is returned for both. NN: the rows
        (vec N1, vec N2) (B, 2n²), when the caller holds them (:meth:`dynamics` ``stacked``)."""
        n, B = self.n, len(M)
        NN = self._rows_of(N1, N2) if NN is None else NN
        theta, excess = self._scheduled(N1, N2, NN)
        BF = self.gains(theta)
        X = _solve(M, BF, N1, N2, out=self._empty("X", BF.shape))
        if not model:
            return X, None, theta, excess, None
        mass_inside = None
        Mm = M  # the design's model of M(q)
        if self.inertia == "descriptor":
            mm = self.mass_model
            if self.ball:  # the ball contains the real M(q) where mass_inside: the model check uses it
                # ‖D‖₂ < δ for D = M0^{-1/2}(M − M0)M0^{-1/2} ⟺ (1 + δ)M0 − M ≻ 0 and M − (1 − δ)M0 ≻ 0
                # (congruence by M0^{1/2}, Sylvester's law of inertia)
                D = np.subtract(self.ball_hi, M, out=self._empty("ball", M.shape))
                mass_inside = positive_definite(D)
                mass_inside &= positive_definite(np.subtract(M, self.ball_lo, out=D))
            elif mm is not None:
                phi = np.asarray(mm.parameters(M), float)  # affine form only: by least squares
                lo, hi = np.asarray(mm.lower, float), np.asarray(mm.upper, float)
                mass_inside = np.all((phi >= lo) & (phi <= hi), axis=-1)
                Mm = np.matmul(phi, self.H.reshape(len(self.H), -1), out=self._empty("Mm", (B, n * n)))
                Mm = Mm.reshape(B, n, n)
                Mm += self.M_const
                if B and _max_abs(np.subtract(Mm, M, out=self._empty("Mm_gap", M.shape))) <= _SAME_LOOP * _max_abs(M):
                    Mm = M  # the reconstruction is M to rounding
            if Mm is M and self._exact_A(NN):
                return X, X, theta, excess, mass_inside  # the model's loop is the true loop
        Km = self.model_lower(theta).reshape(B, n, 2 * n) + BF  # the model's A(θ) + B F
        if self.inertia == "descriptor":
            Km = _solve(Mm, Km)
        return X, Km, theta, excess, mass_inside

    def _exact_A(self, NN) -> bool:
        """The model's A(θ) equals [[0, I], [−N1, −N2]] at every state given by its rows NN =
        (vec N1, vec N2) (B, 2n²) (to :data:`_SAME_LOOP`): its scheduled entries reproduce −N
        exactly (checked once, on the composition of θ(·) and A(·)) and its constant entries
        equal the states' ones."""
        if self._exact is None:
            return False
        cols, vals = self._exact
        if not len(cols):
            return True
        G = np.take(NN, cols, axis=1, out=self._empty("const_entries", (len(NN), len(cols))), mode="clip")
        G += vals
        return bool(_max_abs(G) <= _SAME_LOOP * (_max_abs(NN) + 1.0))

    def matrices(self, N1, N2, M, model: bool = True):
        """He(P D (A + B F)) for the true loop and the model (None when ``model`` is
        False), (B, 2n, 2n) each, and θ, θ inside the box, φ(M) inside the mass box."""
        X, Xm, theta, excess, mass_inside = self.loops(N1, N2, M, model)
        n, P = self.n, self.P
        out = []
        for Z in (X,) if Xm is None or Xm is X else (X, Xm):  # Xm is X: the model is the true loop
            PA = P[:, n:] @ Z  # P [[0, I], [Z]] = [0 | P[:, :n]] + P[:, n:] Z
            PA[:, :, n:] += P[:, :n]
            out.append(PA + np.swapaxes(PA, 1, 2))
        return out[0], None if Xm is None else out[-1], theta, excess, mass_inside

    def normalized(self, N1, N2, M, NN=None):
        """Ĥ = L⁻¹ H L⁻ᵀ (P = L Lᵀ) for the true loop and the model as stacks
        (:class:`ctpdc._spectra.Dense` (B, 2n, 2n), or from :data:`_LOWRANK_N` joints on
        :class:`ctpdc._spectra.LowRank`), and θ, θ inside the box, φ(M) inside the mass box.
        With H = P A + Aᵀ P, Ĥ = Y + Yᵀ for Y = Lᵀ A L⁻ᵀ = C0 + U Z, U = Lᵀ[:, n:], Z = X L⁻ᵀ
        (X the loop's lower block); λ_max(Ĥ) is μ of :meth:`rate`, and H = L Ĥ Lᵀ. Where
        :meth:`loops` finds the model's loop equal to the true one (descriptor designs whose
        A(θ) and M̃ are exact), both stacks are the same object."""
        X, Xm, theta, excess, mass_inside = self.loops(N1, N2, M, NN=NN)
        n, Lit, U = self.n, self.Linv.T, self.Lt[:, self.n:]
        B = X.shape[0]
        out = []
        for A in (X, Xm) if Xm is not X else (X,):  # Xm is X: the model reproduces the true loop
            # Lᵀ [[0, I], [A]] L⁻ᵀ = C0 + Lᵀ[:, n:] (A L⁻ᵀ), C0 = [0 | Lᵀ[:, :n]] L⁻ᵀ
            if n >= _LOWRANK_N:
                V = self._empty(f"V{len(out)}", (A.size,))  # (B, n, 2n) · (2n, 2n)
                out.append(LowRank(self.C0 + self.C0.T, U, A, right=Lit, out=V))
            else:
                Z = (A.reshape(B * n, 2 * n) @ Lit).reshape(B, n, 2 * n)
                Y = U @ Z
                Y += self.C0
                out.append(Dense(Y + np.swapaxes(Y, 1, 2)))
        return out[0], out[-1], theta, excess, mass_inside

    def rate(self, H):
        """μ = max over ē of (ēᵀHē)/(ēᵀPē) = λ_max(L⁻¹ H L⁻ᵀ), P = L Lᵀ; (B,). V̇ ≤ μ V at the state,
        and λ_max(H + 2αP) > 0 exactly when μ > −2α (Sylvester's law of inertia)."""
        Li = self.Linv
        return np.linalg.eigvalsh(Li @ H @ Li.T)[:, -1]

    def values(self, N1, N2, M) -> StateValues:
        """Every λ at every state (full eigenvalue computations)."""
        Ht, Hm, theta, excess, mass_inside = self.matrices(N1, N2, M)
        P, a2 = self.P, 2.0 * self.alpha
        lam = lambda H, c: np.linalg.eigvalsh(H + c * P)[:, -1]  # noqa: E731
        return StateValues(lam(Ht, a2), lam(Ht, 0.0), lam(Hm, a2), lam(Hm, 0.0), theta, excess <= 0.0, mass_inside,
                           -0.5 * self.rate(Ht), -0.5 * self.rate(Hm))

    def extremes(self, Hh, keep: int):
        """The checks of one loop from its Ĥ = L⁻¹ H L⁻ᵀ, H = He(P D (A + B F)) (a stack from
        :meth:`normalized` or an array (B, 2n, 2n)): ((worst λ_max(H + 2αP), its index,
        violations), (the same for λ_max(H)), (the ``keep`` largest μ = λ_max(Ĥ), their indices)).

        λ_max(H + cP) > 0 exactly when μ > −c (Sylvester's law of inertia), so the
        violations are counted by Cholesky tests of −cI − Ĥ; the maxima come from
        :func:`ctpdc._spectra.largest`, which computes eigenvalues only at the states
        it cannot prove below the best."""
        if isinstance(Hh, np.ndarray):
            Hh = Dense(Hh)
        a2 = 2.0 * self.alpha
        mu, top = largest(Hh, keep)

        def worst(shift, among):
            """largest(…, 1) over the states ``among`` (all when empty), seeded with ``top``."""
            if len(among) == 0:
                return largest(Hh, 1, shift, self.L, first=top)
            v, i = largest(Hh.subset(among), 1, shift, self.L, first=np.flatnonzero(np.isin(among, top)))
            return v, among[i]

        if mu[0] < -a2:  # no violation in the chunk
            bad = bad_p = np.empty(0, int)
        else:  # λ_max(H + 2αP) > 0 exactly where μ > −2α: its maximum is among those states
            eye = np.eye(Hh.d)
            bad = np.flatnonzero(~Hh.below(-a2 * eye))
            bad_p = bad if a2 == 0.0 else bad[~Hh.below(0.0 * eye, bad)]
        viol_d, viol_p = len(bad), len(bad_p)
        lam_d, i_d = worst(a2, bad)
        lam_p, i_p = (lam_d, i_d) if a2 == 0.0 else worst(0.0, bad_p)
        return (float(lam_d[0]), int(i_d[0]), viol_d), (float(lam_p[0]), int(i_p[0]), viol_p), (mu, top)


def _max_abs(a: np.ndarray) -> float:
    """max |a| without an |a| temporary (NaN propagates)."""
    return float(max(a.max(), -a.min()))


def _solve(M: np.ndarray, K: np.ndarray, N1=None, N2=None, out=None) -> np.ndarray:
    """M⁻¹ K (B, n, c) for mass matrices M (B, n, n), or with N1, N2 (B, n, n) given
    M⁻¹(K − [N1 N2]) (c = 2n): by Cholesky in C (ctpdc._kernels, the subtraction fused), else
    (module missing, or some M not definite) numpy's LU inverse times K (1.6x less than
    np.linalg.solve with 2n right-hand sides at n = 6-7). ``out``: where to write it (C path)."""
    if _kernels is not None and len(M):
        out = np.empty(K.shape) if out is None else out
        args = () if N1 is None else (N1, N2)
        if _kernels.spd_solve(np.ascontiguousarray(M), np.ascontiguousarray(K), out, *args):
            return out
    if N1 is not None:
        n = N1.shape[-1]
        K = K.copy()
        K[:, :, :n] -= N1
        K[:, :, n:] -= N2
    return np.linalg.inv(M) @ K


# ---------------------------------------------------------------- public API
def evaluate(design, robot, q, v, q_d, v_d, *, nodes: int | None = None) -> StateValues:
    """λ_max of the four checks at given states (B, n) (or one state (n,)).

    ``nodes=None`` uses the adaptive :func:`ctpdc.factorize_batch`; an integer fixes the
    Gauss–Legendre node count (as :func:`verify` does after choosing it).
    """
    k = _Kernel(design, robot)
    arrs = [np.atleast_2d(np.asarray(x, float)) for x in (q, v, q_d, v_d)]
    if any(a.ndim != 2 or a.shape[1] != k.n for a in arrs) or len({a.shape[0] for a in arrs}) != 1:
        raise InputError(f"evaluate: q, v, q_d, v_d must all have shape (B, {k.n}) or ({k.n},)")
    if nodes is None:
        fb = factorize_batch(robot, *arrs)
        N1, N2 = fb.N1, fb.N2
        M = np.stack([robot.mass_matrix(x) for x in arrs[0]])
    else:
        if int(nodes) != nodes or nodes < 1:
            raise InputError(f"evaluate: nodes must be a positive integer or None, got {nodes}")
        k.nodes = int(nodes)
        N1, N2, M = k.dynamics(robot, *arrs)
    return k.values(N1, N2, M)


#: Per thread of a worker: the kernel copy whose work arrays are warm.
_RESIDENT = threading.local()


def _resident(kernel: _Kernel) -> _Kernel:
    """In a worker, the first copy of this kernel that reached the thread: every task
    arrives with its own unpickled copy, whose work arrays (:meth:`_Kernel.reusing`) would be
    allocated again (the Pinocchio work space is the robot's, :func:`ctpdc.dynamics.dynamics_of`). One kernel is kept per thread, until another one arrives. Inline (not pickled) kernels
    are used as they are, so nothing outlives verify in the caller's process."""
    if not kernel.__dict__.get("_copy"):
        return kernel
    held = getattr(_RESIDENT, "kernel", None)
    if held is not None and held._token == kernel._token and held.nodes == kernel.nodes:
        return held
    _RESIDENT.kernel = kernel
    return kernel


def _chunk_task(task):
    """Sample the chunks ``task[3]`` (chunk c from ``default_rng([seed, c])``) and check them in
    batches of up to :data:`BATCH` states; returns per-batch partial statistics."""
    kernel, robot_ref, seed, chunks = task
    kernel = _resident(kernel)
    robot = worker_robot(robot_ref)
    out, batch, held = [], [], 0
    for j, (c, count) in enumerate(chunks):
        batch.append(kernel.domain.sample(count, np.random.default_rng([seed, c])))
        held += count
        if j + 1 == len(chunks) or held + chunks[j + 1][1] > BATCH:
            out.append(_block_part(kernel, robot, *(np.ascontiguousarray(np.concatenate(x)) for x in zip(*batch))))
            batch, held = [], 0
    return out


def _block_part(kernel, robot, Q, V, Qd, Vd):
    with kernel.reusing():
        return _block_values(kernel, robot, Q, V, Qd, Vd)


def _block_values(kernel, robot, Q, V, Qd, Vd):
    N, M = kernel.dynamics(robot, Q, V, Qd, Vd, stacked=True)
    Ht, Hm, theta, excess, mass_inside = kernel.normalized(N[:, 0], N[:, 1], M, NN=N.reshape(len(N), -1))
    X = np.concatenate([Q, V, Qd, Vd], axis=1)
    part = {}
    rate = []
    checks = {"true": kernel.extremes(Ht, KEEP)}
    checks["model"] = checks["true"] if Hm is Ht else kernel.extremes(Hm, 1)  # Hm is Ht: the same loop
    for side, (decay, plain, (mu, top)) in checks.items():
        for cond, (lam, i, viol) in (("decay", decay), ("plain", plain)):
            part[f"{side}_{cond}"] = (lam, X[i], viol)
        rate.append(float(-0.5 * mu[0]))
        if side == "true":  # largest μ = smallest certified rate: starts of the adversarial search
            part["top"] = (mu, X[top])
    part["rate"] = tuple(rate)
    part["outside"] = int(np.count_nonzero(~(excess <= 0.0)))
    part["mass_outside"] = None if mass_inside is None else int(np.count_nonzero(~mass_inside))
    part["excess"] = float(np.maximum(excess.max(initial=-np.inf), 0.0))
    return part


class _Box:
    """Unit-cube parametrization u ∈ [0, 1]^{4n} of Ω (exact for boxes; for a tube,
    (q_d, v_d, e, ė) with q = clip(q_d − e) into the state box, which stays in Ω)."""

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

    def state(self, u):
        x = self.lo + np.clip(u, 0.0, 1.0) * (self.hi - self.lo)
        n = self.n
        if not self.d.is_tube:
            return x[:n], x[n:2 * n], x[2 * n:3 * n], x[3 * n:]
        qd, vd, e, ed = x[:n], x[n:2 * n], x[2 * n:3 * n], x[3 * n:]
        ql, qh, vl, vh = self.d.state_box()
        return np.clip(qd - e, ql, qh), np.clip(vd - ed, vl, vh), qd, vd

    def unit(self, q, v, qd, vd):
        x = np.concatenate([qd, vd, qd - q, vd - v] if self.d.is_tube else [q, v, qd, vd])
        return np.clip((x - self.lo) / self.span, 0.0, 1.0)


def _adversarial_task(task):
    """One bounded local search maximizing the claimed λ from one start; returns (λ, x, evaluations).

    L-BFGS-B on the unit cube with forward-difference gradients evaluated as one batch of
    4n + 1 states, then a derivative-free Powell polish (λ_max is not smooth where the
    largest eigenvalue is multiple)."""
    from scipy.optimize import minimize
    kernel, robot_ref, x0, budget = task
    robot = worker_robot(robot_ref)
    box = _Box(kernel.domain)
    n = kernel.n
    dim = 4 * n
    count = [0]
    h = 1e-6

    def lam(U):
        count[0] += len(U)
        st = [np.stack(a) for a in zip(*(box.state(u) for u in U))]
        return kernel.claimed(*kernel.dynamics(robot, *st))

    def f_grad(u):
        u = np.clip(u, 0.0, 1.0)
        step = np.where(u + h <= 1.0, h, -h)
        U = np.vstack([u, u + np.diag(step)])
        val = lam(U)
        return -val[0], -(val[1:] - val[0]) / step

    def f(u):
        return -float(lam(np.clip(u, 0.0, 1.0)[None, :])[0])

    u0 = box.unit(x0[:n], x0[n:2 * n], x0[2 * n:3 * n], x0[3 * n:])
    best_u, best = u0, f(u0)
    res = minimize(f_grad, u0, jac=True, method="L-BFGS-B", bounds=[(0.0, 1.0)] * dim,
                   options={"maxfun": max(10, budget // (2 * (dim + 1)))})
    if res.fun < best:
        best_u, best = np.clip(res.x, 0.0, 1.0), float(res.fun)
    rest = max(budget - count[0], 4 * dim)
    res = minimize(f, best_u, method="Powell", bounds=[(0.0, 1.0)] * dim,
                   options={"maxfev": rest, "xtol": 1e-6, "ftol": 1e-12})
    if res.fun < best:
        best_u, best = np.clip(res.x, 0.0, 1.0), float(res.fun)
    return -best, np.concatenate(box.state(best_u)), count[0]


def verify(design, robot, *, samples: int = 100_000, seed: int = 0, adversarial: bool = True,
           n_jobs: int | None = None, backend: str | None = None, progress: bool = False) -> Verification:
    """Check a design on the true closed loop d/dt ē = D(q)(A + B F) ē (module docstring).

    Parameters
    ----------
    design : a ctpdc Design (P, alpha, gain_kind, F, model, domain, inertia, formulation)
    robot : the Robot the design is for (its real M(q) and N(q, v) are used)
    samples : uniform states of ``design.domain`` to check (≥ 1)
    seed : non-negative integer; chunk c uses ``default_rng([seed, c])``
    adversarial : run the bounded local search from the worst samples
    n_jobs, backend : parallel execution (:func:`ctpdc.parallel.parallel_map`); results
        do not depend on them
    progress : show a progress bar on a terminal

    Returns a :class:`Verification`; ``worst_eigenvalue`` and ``violation_fraction``
    refer to the claimed condition V̇ ≤ −2·design.alpha·V on the true loop.
    """
    if isinstance(samples, bool) or not isinstance(samples, (int, np.integer)) or samples < 1:
        raise InputError(f"verify: samples must be a positive integer, got {samples!r}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise InputError(f"verify: seed must be a non-negative integer, got {seed!r}")
    if not isinstance(adversarial, bool):
        raise InputError(f"verify: adversarial must be True or False, got {adversarial!r}")
    samples, seed = int(samples), int(seed)
    t0 = time.perf_counter()
    kernel = _Kernel(design, robot)
    _check_gains(kernel, design, robot, seed)
    kernel.nodes, node_error = choose_nodes(robot, kernel.domain, seed=seed)
    ref = robot.options

    chunks = [(c, min(CHUNK, samples - c * CHUNK)) for c in range(-(-samples // CHUNK))]
    workers = cpu_count() if n_jobs in (None, -1) else int(n_jobs) if isinstance(n_jobs, int) else 1
    # 4 tasks per worker, sizes differing by one chunk at most, the larger ones first: the
    # workers finish together
    count = min(len(chunks), 4 * max(1, workers))
    edges = [len(chunks) * i // count for i in range(count + 1)]
    groups = sorted((chunks[a:b] for a, b in zip(edges, edges[1:])), key=len, reverse=True)
    tasks = [(kernel, ref, seed, g) for g in groups]
    t1 = time.perf_counter()
    parts = [p for r in parallel_map(_chunk_task, tasks, n_jobs=n_jobs, backend=backend, progress=progress,
                                               description="verify: sampling") for p in r]
    t_sampling = time.perf_counter() - t1

    n = kernel.n
    checks = {}
    for name, system, alpha in (("true_decay", "true", kernel.alpha), ("true_plain", "true", 0.0),
                                ("model_decay", "model", kernel.alpha), ("model_plain", "model", 0.0)):
        worst = max(parts, key=lambda p: p[name][0])[name]
        x = worst[1]
        checks[name] = ConditionCheck(system, alpha, worst[0], State.of(x[:n], x[n:2 * n], x[2 * n:3 * n],
                                                                         x[3 * n:]),
                                      sum(p[name][2] for p in parts), samples)
    outside = sum(p["outside"] for p in parts)
    excess = max(p["excess"] for p in parts)
    mass_outside = None if parts[0]["mass_outside"] is None else sum(p["mass_outside"] for p in parts)
    true_rate = min(p["rate"][0] for p in parts)
    model_rate = min(p["rate"][1] for p in parts)

    adv = None
    if adversarial:
        mu = np.concatenate([p["top"][0] for p in parts])
        X = np.concatenate([p["top"][1] for p in parts])
        starts = [np.concatenate(checks["true_decay"].worst_state.arrays())]  # the worst λ, then the
        for i in np.argsort(mu)[::-1]:                                         # smallest certified rates
            if len(starts) >= ADVERSARIAL_STARTS:
                break
            if not any(np.array_equal(X[i], x) for x in starts):
                starts.append(X[i])
        budget = 60 * 4 * n
        found = parallel_map(_adversarial_task, [(kernel, ref, x, budget) for x in starts], n_jobs=n_jobs,
                             backend=backend, progress=progress, description="verify: adversarial search")
        best = max(found, key=lambda r: r[0])
        x = best[1]
        st = State.of(x[:n], x[n:2 * n], x[2 * n:3 * n], x[3 * n:])
        ev = evaluate(design, robot, *st.arrays())  # adaptive factorization
        adv = AdversarialSearch(len(starts), sum(r[2] for r in found), float(ev.true_decay[0]), st,
                                checks["true_decay"].worst, bool(ev.inside[0]))
    total = time.perf_counter() - t0
    return Verification(kernel.alpha, checks["true_decay"], checks["true_plain"], checks["model_decay"],
                        checks["model_plain"], true_rate, model_rate, outside, excess, mass_outside, adv,
                        samples, seed, kernel.nodes, node_error, total, t_sampling,
                        samples / t_sampling if t_sampling > 0 else math.inf, n_jobs, backend,
                        str(design.inertia), str(getattr(design, "formulation", "")), kernel.kind)


def _check_gains(kernel: _Kernel, design, robot, seed: int) -> None:
    """The batched gains must equal ``design.gain(θ)`` (a few random θ in and around the box)."""
    if not hasattr(design, "gain"):
        return
    rng = np.random.default_rng([seed, 104729])
    lo, hi = kernel.model.lower, kernel.model.upper
    span = hi - lo
    theta = rng.uniform(lo - 0.1 * span, hi + 0.1 * span, (4, kernel.p))
    theta[0] = 0.5 * (lo + hi)
    mine = kernel.gains(theta)
    for t, g in zip(theta, mine):
        ref = np.asarray(design.gain(t), float)
        if ref.shape != g.shape or not np.allclose(ref, g, rtol=1e-9, atol=1e-9 * (1 + np.abs(ref).max())):
            raise InputError("verify: design.gain(θ) disagrees with the gain formula for "
                             f"gain_kind={kernel.kind!r}; the design object is inconsistent")
