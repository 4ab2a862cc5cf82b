"""The closed loops verify checks, evaluated for batches of states.

With u = F(θ) ē (e = q_d − q, ē = [e; ė]) the error system is d/dt ē = [[0, I], [X]] ē with
lower block (shared/DESIGN.md §5, §7)

    true loop, torque law:        X = M(q)⁻¹ (B F(θ) − [N1 N2])       (B F = F: B = [[0], [I]])
    true loop, acceleration law:  X = F(θ) − M(q)⁻¹[N1 N2]            (inertia "scheduled")
    model loop:  X_m = A_low(θ) + F(θ)               (inertia "ignore": D = I, the paper's; and
                                                      "scheduled", where it is the true loop
                                                      while θ = θ(M⁻¹N) is in the box)
                 X_m = M̃⁻¹ (A_low(θ) + F(θ))         (inertia "descriptor")

with N1, N2 the exact factorization at q̄ = (q, v, q_d, v_d), A_low(θ) the lower block of the
model's A(θ) and M̃ the mass model's M(q): the polytope's reconstruction M_c + Σ φ_l H_l, or
for the norm-bounded ball (whose set contains M(q) wherever ‖M0^{-1/2}(M − M0)M0^{-1/2}‖₂ ≤ δ)
the real M. θ, its box and F(θ) are the design's :class:`~ctpdc.scheduling.Scheduler`; for the
acceleration law θ is read from the rows of M(q)⁻¹[N1 N2] (the model's ``feeds`` 'MinvN').
With a control rate, :meth:`ClosedLoops.held` gives the held loop's contraction per period
(:mod:`.held`).

This module owns :class:`ClosedLoops`: the lower blocks (:meth:`~ClosedLoops.blocks`), the
exactness shortcut (where the model's loop is the true one, one block serves both:
:class:`ModelBlock`, :class:`ModelMass`), H = He(P D (A + B F)) (:meth:`~ClosedLoops.matrices`)
and the normalized stacks Ĥ = L⁻¹ H L⁻ᵀ, P = L Lᵀ, that the proofs test
(:meth:`~ClosedLoops.normalized`), how far the robot leaves the design's model (θ beyond its
box, :meth:`~ClosedLoops.theta_excursion`; M(q) beyond the mass model,
:meth:`~ClosedLoops.mass_excursion`; the parameter furthest out, :func:`furthest`), and the
solves M⁻¹ K (:func:`solve`).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .._spectra import Dense, LowRank, positive_definite
from ..dynamics import Factors, dynamics_of
from ..embedding.convex import ConvexModel
from ..embedding.mass import MassBall
from ..scheduling import ControllerSpec
from .held import contraction, held_maps
from .report import StateValues
from .workspace import FRESH, Workspace

try:  # the solves M X = K (arithmetic on numpy buffers, ctpdc/_kernels.c)
    from .. import _kernels
except ImportError:  # pragma: no cover - built without a C compiler: numpy
    _kernels = None

__all__ = ["ClosedLoops", "Loops", "Scheduled", "ModelBlock", "ModelMass", "solve", "furthest", "SAME_LOOP"]

#: Relative difference up to which the model's M̃ and constant entries are taken for the true ones.
SAME_LOOP = 1e-14
#: From this many joints on, the normalized stacks keep the loops' low-rank structure (n×n).
_LOWRANK_N = 3


class Scheduled(NamedTuple):
    """What a batch of B states schedules: θ (B, p), θ's excursion beyond the box (B,) in
    units of the span (≤ 0 exactly inside), and M(q) inside the mass model (B,) bool
    (descriptor designs with a mass model, else None)."""

    theta: np.ndarray
    excess: np.ndarray
    mass_inside: np.ndarray | None


class Loops(NamedTuple):
    """One per-state quantity of the true loop and of the model's loop: lower blocks X
    (B, n, 2n), matrices H (B, 2n, 2n) or normalized stacks Ĥ (:mod:`ctpdc._spectra`).
    ``model`` is ``true`` (the same object) where the model's loop is the true loop, None
    when not asked. ``at``: the :class:`Scheduled` values of the states."""

    true: object
    model: object
    at: Scheduled


class ModelBlock:
    """The lower block of the model's A(θ), rows first (B, n·2n), and whether it is exact.

    ``at(θ)`` = a + θ G_low; a gather θ[:, k_j] g_j + a_j where each entry of the block is
    moved by one θ_k at most (the usual reduction: it replaces a dense (B × p) product).
    The model is exact (:meth:`exact`) where A_low(θ(N1, N2)) = [−N1 −N2]: its scheduled
    entries reproduce −N (checked once, on the composition of θ(·) and A(·)) and its
    constant entries equal the state's.
    """

    def __init__(self, model: ConvexModel):
        n, p = model.n, model.p
        self.n = n
        self.const = np.asarray(model.A_const, float)[n:].reshape(-1)
        self.basis = np.asarray(model.G, float).reshape(p, 2 * n, 2 * n)[:, n:].reshape(p, -1)
        self.gather = None
        if p and np.all(np.count_nonzero(self.basis, axis=0) <= 1):
            kj = np.argmax(self.basis != 0, axis=0)  # (n·2n,), 0 where no θ_k moves the entry
            self.gather = (kj, self.basis[kj, np.arange(len(kj))])
        self.constants = self._constants(model)

    def at(self, theta: np.ndarray) -> np.ndarray:
        """A_low(θ) (B, n·2n) for θ (B, p)."""
        if self.gather is None:
            return self.const + theta @ self.basis
        kj, g = self.gather
        return theta[:, kj] * g + self.const

    def _constants(self, model: ConvexModel):
        """(NN columns, values) of the block's constant entries if the scheduled entries are
        exactly −N (A_low_j = a_j + Σ_k G_kj (c_k − Σ_e L_ke N_e), composed once); None if
        some scheduled entry is another function of N (a reduced parametrization)."""
        n, nn, p = self.n, self.n * self.n, model.p
        Lm = np.asarray(model.L, float)
        coef = np.zeros((n * 2 * n, 2 * nn))  # A_low as a linear map of NN = (vec N1, vec N2) ...
        if p:
            np.add.at(coef.T, model.theta_map.columns, -(self.basis.T @ Lm).T)
            off = self.const + self.basis.T @ np.asarray(model.c, float)  # ... plus an offset
        else:
            off = self.const.copy()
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

    def exact(self, NN: np.ndarray, work: Workspace = FRESH) -> bool:
        """A_low(θ) = [−N1 −N2] at every state of the rows NN = (vec N1, vec N2) (B, 2n²), to
        :data:`SAME_LOOP`."""
        if self.constants is None:
            return False
        cols, vals = self.constants
        if not len(cols):
            return True
        G = np.take(NN, cols, axis=1, out=work.empty("const_entries", (len(NN), len(cols))), mode="clip")
        G += vals
        return bool(max_abs(G) <= SAME_LOOP * (max_abs(NN) + 1.0))


class ModelMass:
    """The mass model's M̃ at states M(q) (B, n, n), and whether M(q) lies in the model.

    Polytope: φ = φ(M) (the model's own map), inside where φ is in its box, M̃ = M_c + Σ φ_l H_l
    (M itself where that equals M to :data:`SAME_LOOP`). Ball: M̃ = M, inside where
    ‖M0^{-1/2}(M − M0)M0^{-1/2}‖₂ < δ ⟺ (1 + δ)M0 − M ≻ 0 and M − (1 − δ)M0 ≻ 0 (congruence by
    M0^{1/2}, Sylvester's law of inertia).
    """

    def __init__(self, mass_model, n: int):
        self.mass_model, self.n = mass_model, n
        self.ball = isinstance(mass_model, MassBall)
        if self.ball:
            M0, delta = np.asarray(mass_model.M0, float).reshape(n, n), float(mass_model.delta)
            self.ball_hi, self.ball_lo = (1.0 + delta) * M0, (1.0 - delta) * M0
        else:
            self.M_const = np.asarray(mass_model.M_const, float).reshape(n, n)
            self.H = np.asarray(mass_model.H, float).reshape(-1, n * n)

    def of(self, M: np.ndarray, work: Workspace = FRESH) -> tuple[np.ndarray, np.ndarray]:
        """(M̃ (B, n, n), inside (B,) bool); M̃ is M (the same object) where the model gives M."""
        if self.ball:
            D = np.subtract(self.ball_hi, M, out=work.empty("ball", M.shape))
            inside = positive_definite(D)
            inside &= positive_definite(np.subtract(M, self.ball_lo, out=D))
            return M, inside
        mm, B, n = self.mass_model, len(M), self.n
        phi = np.asarray(mm.parameters(M), float)  # affine form only: by least squares
        inside = np.all((phi >= np.asarray(mm.lower, float)) & (phi <= np.asarray(mm.upper, float)), axis=-1)
        Mm = np.matmul(phi, self.H, out=work.empty("Mm", (B, n * n))).reshape(B, n, n)
        Mm += self.M_const
        if B and max_abs(np.subtract(Mm, M, out=work.empty("Mm_gap", M.shape))) <= SAME_LOOP * max_abs(M):
            return M, inside  # the reconstruction is M to rounding
        return Mm, inside

    def excursion(self, M: np.ndarray) -> np.ndarray:
        """How far M(q) (B, n, n) leaves the model (B,), ≤ 0 inside: for the polytope φ(M)'s largest
        excursion beyond its box in units of each span, max_l max(φ_l − upper_l, lower_l − φ_l) /
        span_l; for the ball ‖M0^{-1/2}(M − M0)M0^{-1/2}‖₂ − δ (dimensionless)."""
        mm = self.mass_model
        if self.ball:
            return mm.deviation(M) - float(mm.delta)
        return mm.family.excursion(mm.parameters(M))

    def worst_parameter(self, M: np.ndarray) -> str:
        """The name of the φ that leaves its box most at one M(q) (n, n); for the ball its norm."""
        if self.ball:
            return "‖M0^-½ (M − M0) M0^-½‖₂ − δ"
        return furthest(self.mass_model.family, self.mass_model.parameters(M))


class ClosedLoops:
    """The true loop and the model's loop of a validated design (:class:`~ctpdc.scheduling.ControllerSpec`),
    for batches of states. Picklable (sent to verify's workers).

    Attributes: spec, n, P (2n, 2n), alpha [1/s], L (P = L Lᵀ), Linv = L⁻¹, C0, block
    (:class:`ModelBlock`), mass (:class:`ModelMass` or None), law ('torque' | 'acceleration':
    'acceleration' for inertia 'scheduled'), control_rate [Hz] of the held-loop check or None, period
    T = 1/rate [s] or None.
    """

    def __init__(self, spec: ControllerSpec, rate: float | None = None):
        n = spec.n
        self.law = "acceleration" if spec.inertia == "scheduled" else "torque"
        self.control_rate = None if rate is None else float(rate)
        self.period = None if rate is None else 1.0 / float(rate)
        self.spec, self.n, self.P, self.alpha = spec, n, spec.P, float(spec.alpha)
        self.L = np.linalg.cholesky(self.P)
        self.Lt = self.L.T.copy()
        self.Linv = np.linalg.inv(self.L)
        E = np.zeros((2 * n, 2 * n))
        E[:, n:] = self.Lt[:, :n]
        self.C0 = E @ self.Linv.T  # Lᵀ [[0, I], [0, 0]] L⁻ᵀ
        self.block = ModelBlock(spec.model)
        self.descriptor = spec.inertia == "descriptor"
        self.mass = None if spec.mass_model is None else ModelMass(spec.mass_model, n)

    # -- the states ------------------------------------------------------------------------
    def factors(self, robot, Q, V, Qd, Vd, nodes: int, work: Workspace = FRESH) -> Factors:
        """N1, N2 (damping included) and M at states (B, n) each, by the dynamics core's fixed
        ``nodes``-point rule (:meth:`ctpdc.dynamics.Dynamics.factors`), into ``work``."""
        B, n = Q.shape
        out = Factors(work.empty("N", (B, 2, n, n)), work.empty("M", (B, n, n)))
        return dynamics_of(robot).factors(Q, V, Qd, Vd, nodes, mass=True, out=out)

    # -- the loops -------------------------------------------------------------------------
    def blocks(self, f: Factors, model: bool = True, work: Workspace = FRESH) -> Loops:
        """The lower blocks X (B, n, 2n) of the true loop and (with ``model``) of the model's."""
        n, M = self.n, f.M
        B = len(M)
        sched = self.spec.scheduler
        NN, G = self.feed_rows(f, work)  # acceleration law: θ from M⁻¹[N1 N2]; X = F(θ) − M⁻¹[N1 N2]
        theta, excess = sched.scheduled(NN, theta=work.empty("theta", (B, sched.p)), excess=work.empty("excess", (B,)))
        BF = sched.gains(theta, out=work.empty("BF", (B, n * 2 * n)))
        if self.law == "acceleration":
            X = np.subtract(BF.reshape(B, n, 2 * n), G, out=work.empty("X", (B, n, 2 * n)))
            if model and self.block.exact(NN, work):
                return Loops(X, X, Scheduled(theta, excess, None))  # the model's loop is the true loop
        else:
            X = solve(M, BF, f.N1, f.N2, out=work.empty("X", BF.shape))
        if not model:
            return Loops(X, None, Scheduled(theta, excess, None))
        Mm, mass_inside = M, None  # the design's model of M(q)
        if self.descriptor:
            if self.mass is not None:
                Mm, mass_inside = self.mass.of(M, work)
            if Mm is M and self.block.exact(NN, work):
                return Loops(X, X, Scheduled(theta, excess, mass_inside))  # the model's loop is the true loop
        Km = self.block.at(theta).reshape(B, n, 2 * n) + BF  # the model's A(θ) + B F
        if self.descriptor:
            Km = solve(Mm, Km)
        return Loops(X, Km, Scheduled(theta, excess, mass_inside))

    def feed_rows(self, f: Factors, work: Workspace = FRESH) -> tuple[np.ndarray, np.ndarray | None]:
        """(NN (B, 2n²), G): the rows θ is read from, (vec N1, vec N2) for the torque law (G None)
        or (vec M⁻¹N1, vec M⁻¹N2) for the acceleration law (the model's ``feeds``), with
        G = M(q)⁻¹[N1 N2] (B, n, 2n) (:meth:`inverse_mass_rows`)."""
        if self.law != "acceleration":
            return f.rows, None
        B, n = len(f.M), self.n
        G = self.inverse_mass_rows(f, work)
        NN = work.empty("NNG", (B, 2 * n * n))
        NN[:, :n * n] = G[:, :, :n].reshape(B, -1)
        NN[:, n * n:] = G[:, :, n:].reshape(B, -1)
        return NN, G

    def theta_excursion(self, f: Factors) -> np.ndarray:
        """θ's largest excursion beyond the model's box (B,), in units of each parameter's span:
        max_k max(θ_k − upper_k, lower_k − θ_k) / span_k (≤ 0 exactly inside; −inf for p = 0)."""
        return self.spec.scheduler.scheduled(self.feed_rows(f)[0])[1]

    def mass_excursion(self, f: Factors) -> np.ndarray:
        """M(q)'s excursion beyond the mass model (B,) (:meth:`ModelMass.excursion`); requires one."""
        if self.mass is None:
            raise ValueError("ClosedLoops.mass_excursion: the design has no mass model")
        return self.mass.excursion(f.M)

    def worst_parameter(self, model: str, f: Factors) -> str:
        """The name of the parameter that leaves its range most at the first state of ``f``:
        a θ of the model's box (``model`` 'theta') or of the mass model ('mass')."""
        if model == "mass":
            return self.mass.worst_parameter(f.M[0])
        return furthest(self.spec.model.family, self.spec.scheduler.scheduled(self.feed_rows(f)[0][:1])[0][0])

    def inverse_mass_rows(self, f: Factors, work: Workspace = FRESH) -> np.ndarray:
        """G = M(q)⁻¹[N1 N2] (B, n, 2n) (N2 with damping): A_o's lower block is −G."""
        B, n = len(f.M), self.n
        K = work.empty("NK", (B, n, 2 * n))
        K[:, :, :n] = f.N1
        K[:, :, n:] = f.N2
        return solve(f.M, K, out=work.empty("G", (B, n, 2 * n)))

    def held(self, f: Factors, work: Workspace = FRESH) -> np.ndarray:
        """ρ (B,): V(ē_{k+1}) ≤ ρ V(ē_k) over one held period T = 1/rate with the plant frozen at
        each state (:mod:`.held`): u = F(θ) ē_k held, B_u = [0; I] (acceleration law) or
        [0; M(q)⁻¹] (torque law). Requires a rate."""
        if self.period is None:
            raise ValueError("ClosedLoops.held: no rate given")
        B, n = len(f.M), self.n
        NN, G = self.feed_rows(f)
        sched = self.spec.scheduler
        Minv = None
        if G is None:
            G = self.inverse_mass_rows(f, work)
            Minv = solve(f.M, np.broadcast_to(np.eye(n), (B, n, n)).copy())
        theta, _ = sched.scheduled(NN)
        F = sched.gains(theta).reshape(B, n, 2 * n)
        return contraction(held_maps(G, F, self.period, Minv), self.L)

    def held_decay(self, f: Factors) -> np.ndarray:
        """−α_T (B,) = ln(ρ) / (2T) [1/s]: the held loop's certified decay rate with its sign
        flipped (the quantity the adversarial search maximizes)."""
        return np.log(self.held(f)) / (2.0 * self.period)

    def matrices(self, f: Factors, model: bool = True) -> Loops:
        """H = He(P D (A + B F)) (B, 2n, 2n) of the true loop and (with ``model``) the model's."""
        loops = self.blocks(f, model)
        n, P = self.n, self.P
        out = []
        for Z in (loops.true,) if loops.model is None or loops.model is loops.true else loops[:2]:
            PA = P[:, n:] @ Z  # P [[0, I], [Z]] = [0 | P[:, :n]] + P[:, n:] Z
            PA[:, :, n:] += P[:, :n]
            out.append(PA + np.swapaxes(PA, 1, 2))
        return Loops(out[0], None if loops.model is None else out[-1], loops.at)

    def normalized(self, f: Factors, work: Workspace = FRESH) -> Loops:
        """Ĥ = L⁻¹ H L⁻ᵀ of both loops as stacks (:class:`ctpdc._spectra.Dense` (B, 2n, 2n), or
        from :data:`_LOWRANK_N` joints on :class:`ctpdc._spectra.LowRank`). With H = P A + Aᵀ P,
        Ĥ = Y + Yᵀ for Y = Lᵀ A L⁻ᵀ = C0 + U Z, U = Lᵀ[:, n:], Z = X L⁻ᵀ (X the lower block);
        λ_max(Ĥ) = μ of :meth:`rate`. One stack serves both where the loops are the same."""
        loops = self.blocks(f, work=work)
        n, Lit, U = self.n, self.Linv.T, self.Lt[:, self.n:]
        out = []
        for A in loops[:2] if loops.model is not loops.true else loops[:1]:
            if n >= _LOWRANK_N:
                V = work.empty(f"V{len(out)}", (A.size,))  # (B, n, 2n) · (2n, 2n)
                out.append(LowRank(self.C0 + self.C0.T, U, A, right=Lit, out=V))
            else:
                B = A.shape[0]
                Z = (A.reshape(B * n, 2 * n) @ Lit).reshape(B, n, 2 * n)
                Y = U @ Z
                Y += self.C0
                out.append(Dense(Y + np.swapaxes(Y, 1, 2)))
        return Loops(out[0], out[-1], loops.at)

    # -- per-state values ------------------------------------------------------------------
    def rate(self, H: np.ndarray) -> np.ndarray:
        """μ = max over ē of (ēᵀHē)/(ēᵀPē) = λ_max(L⁻¹ H L⁻ᵀ), (B,): V̇ ≤ μ V at the state, and
        λ_max(H + 2αP) > 0 exactly when μ > −2α (Sylvester's law of inertia)."""
        Li = self.Linv
        return np.linalg.eigvalsh(Li @ H @ Li.T)[:, -1]

    def claimed(self, f: Factors) -> np.ndarray:
        """λ_max(He(P D (A + B F)) + 2αP) on the true loop only, (B,)."""
        Ht = self.matrices(f, model=False).true
        return np.linalg.eigvalsh(Ht + 2.0 * self.alpha * self.P)[:, -1]

    def values(self, f: Factors) -> StateValues:
        """Every λ and rate at every state (full eigenvalue computations)."""
        Ht, Hm, at = self.matrices(f)
        P, a2 = self.P, 2.0 * self.alpha
        lam = lambda H, c: np.linalg.eigvalsh(H + c * P)[:, -1]  # noqa: E731
        return StateValues(lam(Ht, a2), lam(Ht, 0.0), lam(Hm, a2), lam(Hm, 0.0), at.theta, at.excess <= 0.0,
                           at.mass_inside, -0.5 * self.rate(Ht), -0.5 * self.rate(Hm))


def furthest(family, values: np.ndarray) -> str:
    """The name of the parameter of ``family`` (an :class:`~ctpdc.embedding.family.AffineFamily`)
    furthest beyond its range at ``values`` (p,), in units of each span (as ``family.excursion``)."""
    values = np.asarray(values, float)
    return str(family.names[int(np.argmax(np.maximum(values - family.upper, family.lower - values) / family.span))])


def max_abs(a: np.ndarray) -> float:
    """max |a| without an |a| temporary (NaN propagates)."""
    return float(max(a.max(), -a.min()))


def solve(M: np.ndarray, K: np.ndarray, N1=None, N2=None, out=None) -> np.ndarray:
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
