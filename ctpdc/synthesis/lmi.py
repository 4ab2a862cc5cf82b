"""LMI builders of the synthesis stage (shared/DESIGN.md §6, §7).

:func:`build_problem` reads the :class:`~ctpdc.synthesis.DesignOptions` it needs and
dispatches to one short function per formulation (:func:`_paper`, :func:`_vertex`,
:func:`_cube`) that poses the decay LMIs; the pieces they share are small functions of
the build state :class:`_Builder`: the descriptor block (:func:`_descriptor_lmi`), the
mass ball's Petersen LMI (:func:`_petersen`), the multiplier bound, the input bound
(:func:`_input_bound`) and the normalization.

Why the hand-written affine algebra :class:`_Aff` and not cvxpy expressions: the LMIs
are assembled directly in the conic standard form shared by Clarabel and SCS
(A x + s = b, s in a product of PSD cones) with sparse numpy arithmetic, and a batch of
N same-shaped LMIs (the 2^p vertices, the 3^p classes, the vertex × mass-vertex pairs)
is one vectorized expression: no Python loop runs over vertices or vertex pairs. cvxpy
has no batched PSD constraint, so the same problem is one Python-level constraint per
LMI and cvxpy's canonicalization then walks each of them. Measured by
``python benchmarks/synthesis.py --rr-only`` on the RR vertex problem (257 LMIs): this
builder 2 ms, the same problem through cvxpy (:meth:`LMIProblem.to_cvxpy`) 0.6-0.7 s of
compilation, against a 0.07 s solve (a busy machine: 2-6 ms, 1.5-1.8 s); the gap grows
with 2^p.
:meth:`LMIProblem.to_cvxpy` still gives the problem as a cvxpy problem, to inspect it
or to try another solver.

Every problem is posed in scaled coordinates (see :class:`Scaling`):
ē = T ẽ, u = S_u ũ, the second block row of the (descriptor) error equation
divided by the joint masses. Results are unscaled by :mod:`.synthesize`; the
numpy check (:mod:`.check`) runs in the robot's own units.

Formulations (all with the strictness margin ``margin``: "≺ 0" is "⪯ −margin·I"):

- ``vertex``  He(A_i X + B K_i) + 2αX ≺ 0 for the 2^p vertices i;
- ``paper``   the 3^p product classes of Theorem 1: class c (digit c_k ∈ {0,1,2}
  = i_k + j_k) sums He(A_i X + B K_j) over its pairs; the sum is the class size
  times He(A(θ^c) X + B K̄_c), θ^c_k ∈ {lower, middle, upper}, K̄_c the mean of
  the K_j of the class, and that average (same sign) is what is imposed;
- ``cube``    affine gain K(δ) = K̂0 + Σ δ_k K̂_k, θ = c + r ⊙ δ, δ ∈ [−1, 1]^p, and
  the matrix-cube condition T_k ⪰ ±L_k, L_c + Σ T_k ≺ 0 (2p + 1 LMIs).

With ``inertia="descriptor"`` the state LMI is a descriptor one for
E(q) d/dt ē = (A + B F) ē, E = diag(I, M(q)), V = ēᵀ X1⁻¹ ē, F = K X1⁻¹:

- ``full`` (DESIGN.md §7), augmented state ξ = [ē; d/dt ē], size 4n:
  He([[X3, X4], [A X1 + B K − E X3, −E X4]]) + 2α diag(X1, 0) ≺ 0;
- ``reduced`` (default), augmented state ξ = [ē; a] with a = d/dt ė, size 3n:
  d/dt ē = A0 ē + B a and M a = S_b (A + B F) ē (S_b: the velocity rows), so
  He([[A0 X1 + B X3, B X4], [S_b (A X1 + B K) − M X3, −M X4]]) + 2α diag(X1, 0) ≺ 0
  with X3 (n, 2n), X4 (n, n).

Proof (both): with 𝒳 = [[X1, 0], [X3, X4]] the LMI reads He(Â 𝒳) + 2α Ê 𝒳 ≺ 0,
Â the augmented system matrix, Ê = diag(I, 0). Its (2,2) block makes X4 invertible;
congruence with 𝒫 = 𝒳⁻¹ = [[P, 0], [P3, P4]] (P = X1⁻¹) gives
He(𝒫ᵀ Â) + 2α diag(P, 0) ≺ 0, and on the constraint set Â ξ = [d/dt ē; 0] the
quadratic form in ξ is exactly V̇ + 2αV, so V̇ < −2αV for ē ≠ 0. Both are affine
in (A, M): imposed at every (A vertex, M vertex) pair (vertex) or by the matrix
cube over (θ, φ) (cube) for a polytopic mass model, whose vertices must then be
positive definite; or over a norm-bounded mass ball (below).

Mass ball (:class:`~ctpdc.embedding.MassBall`: M = M0 + W Δ W, W = M0^½, Δ symmetric,
‖Δ‖₂ ≤ δ < 1). M enters both forms only through the last n rows (−M Y, Y = [X3, X4]
reduced, the bottom rows of [X3, X4] full), so L(M) = L(M0) + He(U Δ V) with U = −J W
(J: the last n rows) constant and V = W Y linear in the variables. Since
He(U Δ V) ⪯ ε U Uᵀ + ε⁻¹ δ² Vᵀ V for every ‖Δ‖ ≤ δ, ε > 0 (Petersen's lemma), the Schur
complement condition [[L(M0) + ε U Uᵀ, δ Vᵀ], [δ V, −ε I]] ≺ 0 (linear in the variables and ε)
implies L(M) ≺ 0 on the whole ball. ``vertex``: one such LMI per A vertex with its own ε_i;
``cube``: L(M0) is the cube centre L_c + Σ T_k (the T_k ⪰ ±L_k of θ as before) with one ε.
In scaled coordinates (where M appears as R_v⁻¹ M) Ũ = −g J R_v⁻¹ W, Ṽ = W Ỹ / g with g
chosen so that ‖Ũ‖₂ = 1; the unscaling congruence C (see :mod:`.synthesize`) satisfies
C Ũ = g ω U and Ṽ C = V / (g ω), so diag(C, g ω I) maps the scaled augmented LMI to the
robot-units one with ε = ε̃ g² ω² (what :mod:`.check` re-checks).

Rate region (``rate`` given; explicit loops only: law 'acceleration', or inertia 'ignore').
Chilali & Gahinet (1996): with a common X ≻ 0, [[−rX, A X + B K], [(A X + B K)ᵀ, −rX]] ≺ 0
is, by a Schur complement, (A + BF) X (A + BF)ᵀ ≺ r² X, which puts every eigenvalue of
A + BF (F = K X⁻¹) in the disk |λ| < r; here r = speed · rate [1/s], so |λ|·T < speed at
T = 1/rate for every frozen θ. It is affine in A, so it is imposed at the 2^p vertices
(``vertex``, with the vertex gains: A(θ) + B F(θ) at any θ is Σ w_i (A_i + B F_i) with the
same weights, so the LMI at θ is the convex sum of the vertex ones) or by the matrix cube
over δ (``cube``: U_k ⪰ ±D_k, D_c + Σ U_k ≺ 0, D_k = [[0, G̃_k X̃ + B̃ K̂_k], [*, 0]], with
block-diagonal U_k = diag(U1_k, U2_k), for which the one LMI [[U1_k, M_k], [M_kᵀ, U2_k]] ⪰ 0
gives both signs by the congruence diag(I, −I): p LMIs of size 4n, not 2p).
Scaled coordinates: for the explicit forms R = I, so Ã = T⁻¹ A T, B̃ = T⁻¹ B S_u,
X = T X̃ T and K = S_u K̃ T give A X + B K = T (Ã X̃ + B̃ K̃) T; the robot-units disk matrix
is diag(T, T) · (the scaled one with the same r) · diag(T, T), a congruence. T = diag(I, ωI)
scales states, not time: Ã + B̃ F̃ = T⁻¹ (A + BF) T is similar to A + BF, with the same
eigenvalues, so the radius needs no scaling (it would if ω rescaled time, t̃ = ω t: then
λ̃ = λ/ω and r̃ = r/ω). The multipliers in robot units are U = diag(T, T) Ũ diag(T, T).

Conditioning (with a rate): t I / c ⪯ X ⪯ t I in robot units (c = ``condition``), i.e.
X̃ ⪰ (t/c) T⁻² and X̃ ⪯ t T⁻²; t = 1 when nothing else fixes the scale of the homogeneous
LMIs (no e0 and no μ: the builder's other normalization is then not added), else t is a
variable. A P = X⁻¹ of bounded condition is what lets V also contract on the held loop
(measured: with cond 1.4e7 the held loop at 1 kHz let V grow, with cond ≤ 1e3 it contracted).

Region of attraction (``roa``, DESIGN.md §9): with [[1, ē0ᵀ], [ē0, X]] ⪰ 0 (below), the
ellipsoid {ēᵀ X⁻¹ ē ≤ 1} contains e0; X_ii ≤ b_i² (b_i = min(−lo_i, hi_i) of the error box of
:func:`~ctpdc.synthesis.roa.error_box`) keeps it inside that box, since the ellipsoid reaches
ē_i = ±√X_ii. Scaled: X̃_ii ≤ b_i² / T_i². So e0 lies in a certified level set.

Objective 'min_gain' (:func:`_gain_bound`): what a measurement noise n = [δq; δv] (standard
deviations W = diag(gain_noise_q, gain_noise_v), covariance W²) does to the law is u = F(θ)(ē + n):
it injects F(θ) n, so E‖R^½ F(θ) n‖² = trace(R F W² Fᵀ) is the noise power in u (R = I) or, for the
acceleration law with R the mean of M(q)² over the domain, in the torque M(q) F n (classical CT's
is M Kd δv + ∂N/∂v δv). The objective keeps every constraint of the design (decay α, disk,
conditioning, input bound, roa) and minimizes a bound γ built from

    X ⪰ ν W²,   [[Z_j, K_j], [K_jᵀ, X]] ⪰ 0   (K_j = F_j X; ν > 0 a fixed conditioning scale),

which give Z_j ⪰ F_j X F_jᵀ ⪰ ν F_j W² F_jᵀ. What γ bounds (:class:`GainStates`: R and the θ at S
sampled states of the domain):

- the mean over the sampled states (default, :func:`_gain_mean`): for the affine gain
  F(δ) = F̂0 + Σ δ_k F̂_k with the samples' mean δ̄ and covariance ⪯ D Dᵀ + diag(c) (:func:`gain_moments`:
  ``gain_directions`` leading directions D, a diagonal c over the rest),
  mean_s F(δ_s) W² F(δ_s)ᵀ ⪯ F̄ W² F̄ᵀ + Σ_j F̃_j W² F̃_jᵀ + Σ_k c_k F̂_k W² F̂_kᵀ (F̄ = F(δ̄), F̃_j = Σ_k D_kj F̂_k,
  linear in the variables; equality with every direction kept), so γ = (trace(R Z̄) + Σ_j trace(R Z_j)
  + Σ_k c_k trace(R Z_k))/ν; each F̃_j involves every F̂_k and makes the solver's KKT system dense, the
  F̂_k alone do not (the option ``gain_directions``); for vertex gains,
  mean_s ‖Σ_i w_i(θ_s) F_i W‖² ≤ Σ_i w̄_i ‖F_i W‖² (convexity), γ = Σ_i w̄_i trace(R Z_i)/ν;
- the worst case over the θ box (``gain_worst_case``): one Z with [[Z, K(θ)], [K(θ)ᵀ, X]] ⪰ 0 for
  every θ, at the vertex gains or by the matrix cube with block-diagonal multipliers
  diag(S1_k, S2_k) ([[S1_k, K̂_k], [K̂_kᵀ, S2_k]] ⪰ 0 gives both signs by the congruence
  diag(I, −I); [[Z − Σ S1_k, K̂0], [K̂0ᵀ, X − Σ S2_k]] ⪰ 0), γ = trace(R Z)/ν.

Why the mean is the default: the box's corners are far outside the states the robot visits and
the worst case over them charges a gain that cancels θ (what classical CT does exactly) with the
corners' |θ|, so it picks large robust gains instead (measured on Kinova, cube, α = 3: with the
paper's noise ∫‖τ‖² 2.3× classical CT's with the worst case). The problem is homogeneous in
(X, K, Z) apart from X ⪰ νW², so ν only conditions it (:func:`gain_floor_scale`: the floor's
largest scaled entry is 1), except with ``roa``: X_ii ≤ b_i² then fixes X's scale and ν ≤ GAIN_ROA_ROOM ·
min_i b_i²/W_i² (the bound holds for every ν > 0; with roa it is loose, X being pinned by the ellipsoid
through e0). Why this measure at all: with the feasibility objective the rate
designs chose velocity gains ~10× classical CT's and, with the paper's noise (~1 rad/s on v),
6–27× its ∫‖τ‖² (benchmarks/rate_run.py); min μ bounds ‖F ē‖ on the ellipsoid through e0, which
is narrow in velocity, so it leaves the velocity gains almost free. The default scales are the
paper's eq. 18 noise on its first joint (σ_q = 0.05/√3 rad, σ_v = √(1/2 + 1/3) rad/s); only their
ratio per joint shapes the gains. Scaled: the LMIs are the congruence diag(S_u⁻¹, T⁻¹) of the
robot-units ones, Z = S_u Z̃ S_u. The optimum makes the decay LMI tight at α, which is why a
design at a rate then needs the held-loop margin of :mod:`.synthesize`.

Input bound (paper eq. 17): [[1, ē0ᵀ], [ē0, X]] ⪰ 0 and [[X, K_jᵀ], [K_j, μ² I]] ⪰ 0
for every vertex gain; for the affine gain the second LMI is affine in δ and
imposed by the matrix cube as well (S_k ⪰ ±N_k, N_c − Σ S_k ⪰ 0). Both get the
small margin ``bound_margin``.

Ultimate bound under uncertain inertial parameters (``options.uncertain_parameters``, law
'acceleration'; issue #18, :mod:`ctpdc.embedding.payload`; :func:`_ultimate_bound`). With the
nominal model in the law the true loop is, for x = ē,

    ẋ = A_cl x + B (G − I) z + B d,   A_cl = A(θ) + B F(θ),   z = S_v A_cl x,

(S_v: the velocity rows, B = [0; I]; θ is the nominal model's, so A_cl is in the design's
polytope), with G − I = W⁻¹ Δ W, ‖Δ‖₂ ≤ δ, and |d_i| ≤ d̄_i over the domain and the parameter set
(:class:`~ctpdc.embedding.payload.Disturbance`). Write d = D w, D = diag(d̄), |w_i| ≤ 1. For
V = xᵀ P x, P = X⁻¹, and any ν ∈ Rⁿ,

    V̇ + 2αV − Σ ν_i w_i² = [x; w]ᵀ [[He(P A_cl) + 2αP + He(U Δ V_), P B D], [D Bᵀ P, −diag ν]] [x; w]

with U = P B W⁻¹, V_ = W S_v A_cl. (1) For ‖Δ‖ ≤ δ and any ε > 0, He(U Δ V_) ⪯ ε U Uᵀ + ε⁻¹ δ² V_ᵀ V_
(Petersen: 0 ⪯ (√ε Uᵀ − Δ V_/√ε)ᵀ(...) and ΔᵀΔ ⪯ δ² I). (2) The congruence diag(X, I) turns the
bounding matrix into [[He(Z) + 2αX + ε B W⁻¹W⁻ᵀBᵀ + ε⁻¹δ² (W S_v Z)ᵀ(W S_v Z), B D], [D Bᵀ, −diag ν]],
Z = A_cl X = A(θ) X + B K(θ) (K = F X). (3) A Schur complement on the ε⁻¹ term gives the LMI

    L(θ) = [[He(Z) + 2αX + ε B W⁻¹W⁻ᵀBᵀ, δ (W S_v Z)ᵀ, B D],
            [δ W S_v Z,                  −ε I,         0  ],
            [D Bᵀ,                       0,        −diag ν]] ⪯ 0,

affine in (X, K, ε, ν) and in Z. Vertex: Z(θ) = Σ w_i Z_i with the vertex gains' weights, so
L(θ) = Σ w_i L_i (with ε = Σ w_i ε_i): one LMI per vertex, each with its own ε_i. Cube: L(δ) =
L_c + Σ δ_k L_k, the matrix cube with multipliers T_b,k ⪰ ±L_k on the first 3n rows and columns
(L_k is zero on the w block). Then, at every state of the domain and for every parameter of the set,
V̇ ≤ −2αV + Σ ν_i w_i² ≤ −2α(V − V∞), V∞ = Σν/(2α), so V(t) ≤ V∞ + (V(0) − V∞) e^{−2αt}: {V ≤ V∞}
is invariant, every level above it is entered in finite time, and inside it |e_i| ≤ √(V∞ X_ii)
(the ellipsoid's reach). The premise, that the state stays in the domain where d̄ and δ hold, holds
from every level set {V ≤ c} inside the domain's error box with c ≥ V∞ (the region of attraction,
:mod:`.roa`; :mod:`.synthesize` checks c ≥ V∞); with the domain's error box b the LMIs
X_ii ≤ κ b_i² make it so (V∞ ≤ 1/κ, so the ellipsoid's reach √(V∞ X_ii) ≤ b_i). One ν_i per component of w instead of one
μ‖D⁻¹d‖² ≤ μn is the S-procedure on the box |w_i| ≤ 1: never worse (ν_i = μ recovers it).

Scale: (X, K, ε, ν) ↦ (sX, sK, sε, ν/s) keeps L ⪯ 0 (congruence diag(√s I, √s I, I/√s)) and the
bound √(V∞ X_ii) unchanged, so Σν ≤ 2α/κ fixes the scale of X at no loss (κ = (ω²/max d̄)², for
X̃ of order 1; no other normalization is then added); objective 'min_bound' minimizes Σ_i X_ii over
the position rows (at its optimum Σν = 2α/κ, so the sum of the squared bounds times κ). The rate's
disk and conditioning LMIs are homogeneous in (X, K) and stay as they are; the nominal decay LMIs
are implied by L's (1,1) block and stay too. Scaled coordinates (R = I): with Z = T Z̃ T,
W_n = c_w W (‖W_n‖ = ‖W_n⁻¹‖; W's scale does not matter: it moves into ε) and the congruence
C = diag(T, (ω/c_w) I, (c_d ω)⁻¹ I), L = C L̃ C where L̃ is the same matrix in X̃, Z̃, W_n, c_d D,
the plain B = [0; I], ε̃ = ε c_w²/ω² and ν̂ = c_d² ω² ν (T B = ω B; c_d balances the w block). :mod:`.check` re-checks L in robot units.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
import scipy.sparse as sp

from ..errors import InputError
from ..embedding.mass import MassBall
from ..parallel import clarabel_settings, solver_callback
from .options import DesignOptions, OptionError, with_option_keywords

__all__ = ["Scaling", "LMIProblem", "SolveResult", "build_problem", "solve_problem", "BoundScaling", "GainStates",
           "gain_floor_scale", "gain_moments", "GainMoments", "FORMULATIONS", "OBJECTIVES", "SOLVERS"]

FORMULATIONS = ("paper", "vertex", "cube")
OBJECTIVES = ("feasibility", "min_mu", "min_bound", "min_gain")
SOLVERS = ("CLARABEL", "SCS")

#: Clarabel's relative and absolute gap tolerances for objective 'min_gain' (default 1e-8). The
#: certificate is the numpy check of the returned point, not the solver's word, and the gap only says how
#: far the bound is from its optimum: at 1e-6 Kinova's solve took 64 interior-point iterations, at 1e-3 42
#: (the bound 18 % above the optimum's, the noise ∫‖τ‖² in simulation the same to 7 %). The feasibility
#: tolerance stays at 1e-8: at 1e-7 Panda's cube multipliers failed the re-check by 1.5e-4.
GAIN_GAP = 1e-3
#: The same for the worst case over the θ box (``gain_worst_case``): at 1e-3 RR's cube multipliers of the
#: gain bound failed the re-check (by 6e-3 on a scale of 2e4), at 1e-6 they pass.
GAIN_GAP_WORST = 1e-6
#: Without an input bound, X is normalized to I ⪯ X̃ ⪯ COND_LIMIT · I (the state LMIs are homogeneous).
COND_LIMIT = 1e4


# --------------------------------------------------------------------------------------------
# variables and batched affine matrix expressions
# --------------------------------------------------------------------------------------------
class _Vars:
    """Index bookkeeping of the decision vector x."""

    def __init__(self):
        self.nx = 0
        self.blocks = {}  # name -> index array

    def add(self, name: str, shape: tuple, symmetric: bool = False) -> np.ndarray:
        if symmetric:
            *lead, d, d2 = shape
            if d != d2:
                raise ValueError("symmetric block must be square")
            m = int(np.prod(lead)) if lead else 1
            ntri = d * (d + 1) // 2
            iu, ju = np.triu_indices(d)
            base = self.nx + ntri * np.arange(m)[:, None]  # (m, 1)
            tri = base + np.arange(ntri)[None, :]
            idx = np.empty((m, d, d), dtype=np.int64)
            idx[:, iu, ju] = tri
            idx[:, ju, iu] = tri
            idx = idx.reshape(tuple(lead) + (d, d))
            self.nx += m * ntri
        else:
            size = int(np.prod(shape))
            idx = (self.nx + np.arange(size, dtype=np.int64)).reshape(shape)
            self.nx += size
        self.blocks[name] = idx
        return idx


class _Aff:
    """A batch of N affine matrix expressions of shape (d1, d2) in x.

    Stored as sparse terms (batch, row, col, var, val) plus a dense constant (N, d1, d2).
    Duplicate terms are summed when the problem is assembled.
    """

    __slots__ = ("N", "d1", "d2", "b", "r", "c", "v", "val", "const")

    def __init__(self, N, d1, d2, b, r, c, v, val, const=None):
        self.N, self.d1, self.d2 = int(N), int(d1), int(d2)
        self.b, self.r, self.c, self.v, self.val = b, r, c, v, val
        self.const = np.zeros((self.N, self.d1, self.d2)) if const is None else const

    # constructors
    @classmethod
    def var(cls, idx: np.ndarray, N: int | None = None) -> "_Aff":
        """Variables: idx (d1, d2) broadcast to N copies, or idx (N, d1, d2)."""
        idx = np.asarray(idx)
        if idx.ndim == 2:
            N = 1 if N is None else N
            idx = np.broadcast_to(idx, (N,) + idx.shape)
        N, d1, d2 = idx.shape
        b, r, c = np.meshgrid(np.arange(N), np.arange(d1), np.arange(d2), indexing="ij")
        return cls(N, d1, d2, b.ravel(), r.ravel(), c.ravel(), idx.reshape(-1).copy(),
                   np.ones(N * d1 * d2))

    @classmethod
    def constant(cls, C: np.ndarray, N: int = 1) -> "_Aff":
        C = np.asarray(C, float)
        if C.ndim == 2:
            C = np.broadcast_to(C, (N,) + C.shape)
        e = np.zeros(0, dtype=np.int64)
        return cls(C.shape[0], C.shape[1], C.shape[2], e, e, e, e, np.zeros(0), np.array(C, float))

    @classmethod
    def zeros(cls, N, d1, d2) -> "_Aff":
        return cls.constant(np.zeros((N, d1, d2)))

    # algebra
    def _like(self, N, d1, d2, b, r, c, v, val, const):
        keep = val != 0.0
        return _Aff(N, d1, d2, b[keep], r[keep], c[keep], v[keep], val[keep], const)

    def __add__(self, o: "_Aff") -> "_Aff":
        N = max(self.N, o.N)
        if (self.d1, self.d2) != (o.d1, o.d2) or (self.N != o.N and 1 not in (self.N, o.N)):
            raise ValueError("shape mismatch in LMI expression")
        a, bb = self.broadcast(N), o.broadcast(N)
        return _Aff(N, a.d1, a.d2, np.concatenate([a.b, bb.b]), np.concatenate([a.r, bb.r]),
                    np.concatenate([a.c, bb.c]), np.concatenate([a.v, bb.v]),
                    np.concatenate([a.val, bb.val]), a.const + bb.const)

    def __neg__(self) -> "_Aff":
        return self.scale(-1.0)

    def __sub__(self, o: "_Aff") -> "_Aff":
        return self + (-o)

    def scale(self, s: float) -> "_Aff":
        return _Aff(self.N, self.d1, self.d2, self.b, self.r, self.c, self.v, self.val * s, self.const * s)

    def broadcast(self, N: int) -> "_Aff":
        if self.N == N:
            return self
        if self.N != 1:
            raise ValueError("cannot broadcast a batch")
        m = len(self.val)
        rep = np.repeat(np.arange(N), m)
        return _Aff(N, self.d1, self.d2, rep, np.tile(self.r, N), np.tile(self.c, N),
                    np.tile(self.v, N), np.tile(self.val, N),
                    np.broadcast_to(self.const, (N, self.d1, self.d2)).copy())

    @property
    def T(self) -> "_Aff":
        return _Aff(self.N, self.d2, self.d1, self.b, self.c, self.r, self.v, self.val,
                    np.swapaxes(self.const, 1, 2).copy())

    def he(self) -> "_Aff":
        """He(Z) = Z + Zᵀ."""
        return self + self.T

    def lmul(self, M: np.ndarray) -> "_Aff":
        """M @ self with constant M (e, d1) or a batch (N, e, d1)."""
        M = np.asarray(M, float)
        N = self.N if M.ndim == 2 else max(self.N, M.shape[0])
        s = self.broadcast(N)
        Mb = np.broadcast_to(M, (N,) + M.shape[-2:]) if M.ndim == 2 else M
        e = Mb.shape[1]
        coef = Mb[s.b, :, s.r] * s.val[:, None]  # (terms, e)
        t = len(s.val)
        return s._like(N, e, s.d2, np.repeat(s.b, e), np.tile(np.arange(e), t), np.repeat(s.c, e),
                       np.repeat(s.v, e), coef.reshape(-1), np.matmul(Mb, s.const))

    def rmul(self, M: np.ndarray) -> "_Aff":
        """self @ M with constant M (d2, e) or a batch (N, d2, e)."""
        M = np.asarray(M, float)
        N = self.N if M.ndim == 2 else max(self.N, M.shape[0])
        s = self.broadcast(N)
        Mb = np.broadcast_to(M, (N,) + M.shape[-2:]) if M.ndim == 2 else M
        e = Mb.shape[2]
        coef = Mb[s.b, s.c, :] * s.val[:, None]
        t = len(s.val)
        return s._like(N, s.d1, e, np.repeat(s.b, e), np.repeat(s.r, e), np.tile(np.arange(e), t),
                       np.repeat(s.v, e), coef.reshape(-1), np.matmul(s.const, Mb))

    def combine(self, W: sp.spmatrix) -> "_Aff":
        """Batch linear combination: out[c] = Σ_j W[c, j] self[j]; W (N_out, N)."""
        W = sp.csc_matrix(W)
        s = self
        cnt = np.diff(W.indptr)
        counts = cnt[s.b]
        rep = np.repeat(np.arange(len(s.val)), counts)
        starts = W.indptr[s.b]
        pos = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts) + np.repeat(starts, counts)
        const = np.tensordot(W.toarray(), s.const, axes=1) if s.const.any() else \
            np.zeros((W.shape[0], s.d1, s.d2))
        return _Aff(W.shape[0], s.d1, s.d2, W.indices[pos].astype(np.int64), s.r[rep], s.c[rep], s.v[rep],
                    s.val[rep] * W.data[pos], const)

    def sum_batch(self) -> "_Aff":
        return _Aff(1, self.d1, self.d2, np.zeros_like(self.b), self.r, self.c, self.v, self.val,
                    self.const.sum(axis=0, keepdims=True))

    def take(self, idx) -> "_Aff":
        """Batch elements idx (an index array into 0..N-1), as a new batch."""
        idx = np.asarray(idx)
        inv = np.full(self.N, -1)
        if np.unique(idx).size != idx.size:
            W = sp.csc_matrix((np.ones(idx.size), (np.arange(idx.size), idx)), shape=(idx.size, self.N))
            return self.combine(W)
        inv[idx] = np.arange(idx.size)
        keep = inv[self.b] >= 0
        return _Aff(idx.size, self.d1, self.d2, inv[self.b[keep]], self.r[keep], self.c[keep],
                    self.v[keep], self.val[keep], self.const[idx])

    @staticmethod
    def block(rows: list) -> "_Aff":
        """Block matrix from a list of rows of _Aff (or None for zero); shapes must agree."""
        heights = [next(x.d1 for x in row if x is not None) for row in rows]
        widths = [next(r[j].d2 for r in rows if r[j] is not None) for j in range(len(rows[0]))]
        N = max(x.N for row in rows for x in row if x is not None)
        ro = np.concatenate([[0], np.cumsum(heights)])
        co = np.concatenate([[0], np.cumsum(widths)])
        const = np.zeros((N, ro[-1], co[-1]))
        parts = []
        for i, row in enumerate(rows):
            for j, x in enumerate(row):
                if x is None:
                    continue
                x = x.broadcast(N)
                if (x.d1, x.d2) != (heights[i], widths[j]):
                    raise ValueError("block shape mismatch")
                parts.append((x.b, x.r + ro[i], x.c + co[j], x.v, x.val))
                const[:, ro[i]:ro[i + 1], co[j]:co[j + 1]] += x.const
        cat = [np.concatenate([p[k] for p in parts]) for k in range(5)]
        return _Aff(N, ro[-1], co[-1], *cat, const)


# --------------------------------------------------------------------------------------------
# scaling
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Scaling:
    """Coordinates of the scaled problem (all diagonal, positive).

    ē = T ẽ with T = diag(I, ω I); u = S_u ũ; the error equation's velocity rows
    are divided by R_v (descriptor: the joint masses diag(M_center); ignore: 1).
    The input-bound LMIs use S_u / σ with σ = max(S_u).
    """

    omega: float
    row: np.ndarray     # (n,) R_v
    input: np.ndarray   # (n,) S_u

    @property
    def n(self) -> int:
        return self.row.shape[0]

    @property
    def T(self) -> np.ndarray:
        return np.concatenate([np.ones(self.n), np.full(self.n, self.omega)])

    @property
    def R(self) -> np.ndarray:
        """Row scaling (2n,) applied to the error equation: diag(I, R_v⁻¹)."""
        return np.concatenate([np.ones(self.n), 1.0 / self.row])

    @property
    def sigma(self) -> float:
        return float(np.max(self.input))

    def to_dict(self) -> dict:
        return {"omega": self.omega, "row": self.row.tolist(), "input": self.input.tolist()}

    @classmethod
    def identity(cls, n: int) -> "Scaling":
        return cls(1.0, np.ones(n), np.ones(n))

    @classmethod
    def choose(cls, model, mass_model=None) -> "Scaling":
        """ω² = largest |entry| of −N1 over the box per unit mass (≥ 1); S_u = R_v ω²."""
        n = model.n
        reach = np.abs(model.A_const) + np.tensordot(np.maximum(np.abs(model.lower), np.abs(model.upper)),
                                                     np.abs(model.G), axes=1)
        if mass_model is None:
            row = np.ones(n)
        else:
            Mc = mass_model.center_matrix()
            row = np.clip(np.diag(Mc), 1e-12, None)
        a1 = np.max(reach[n:, :n] / row[:, None]) if n else 1.0
        omega = float(math.sqrt(min(max(a1, 1.0), 1e8)))
        return cls(omega, row, row * omega ** 2)


# --------------------------------------------------------------------------------------------
# the problem
# --------------------------------------------------------------------------------------------
@dataclass
class LMIProblem:
    """A built LMI problem in conic standard form: minimize cᵀx s.t. b − A x ∈ K.

    ``cones`` lists (name, count, size) groups of PSD cones in order; ``terms``
    holds the svec-independent description used to assemble A for each solver.
    ``blocks`` maps variable names to index arrays into x.
    """

    formulation: str
    inertia: str
    alpha: float
    mu: float | None
    objective: str
    nx: int
    c: np.ndarray
    cones: list
    blocks: dict
    scaling: Scaling
    info: dict
    _lmis: list = field(repr=False, default_factory=list)
    build_time: float = 0.0

    @property
    def lmi_count(self) -> int:
        return sum(n for _, n, _ in self.cones)

    def lmi_summary(self) -> list:
        """[(name, count, size)] of the LMI groups."""
        return list(self.cones)

    def conic_data(self, solver: str = "CLARABEL"):
        """(A csc, b) with svec order of ``solver`` (Clarabel: upper triangle by columns;
        SCS: lower triangle by columns; off-diagonals × √2)."""
        rows, cols, vals, bs = [], [], [], []
        off = 0
        for (_, N, d), expr in zip(self.cones, self._lmis):
            r, c = np.minimum(expr.r, expr.c), np.maximum(expr.r, expr.c)  # (r ≤ c): upper entry
            w = np.where(r == c, 1.0, math.sqrt(2.0) / 2.0)  # symmetrize: (S + Sᵀ)/2, × √2 off-diagonal
            tri = _tri_index(r, c, d, solver)
            ntri = d * (d + 1) // 2
            rows.append(off + expr.b * ntri + tri)
            cols.append(expr.v)
            vals.append(-expr.val * w)  # s = b − A x
            iu, ju = np.triu_indices(d)
            Cs = 0.5 * (expr.const + np.swapaxes(expr.const, 1, 2))
            wt = np.where(iu == ju, 1.0, math.sqrt(2.0))
            bvec = np.zeros((N, ntri))
            bvec[:, _tri_index(iu, ju, d, solver)] = Cs[:, iu, ju] * wt
            bs.append(bvec.reshape(-1))
            off += N * ntri
        A = sp.csc_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                          shape=(off, self.nx))
        A.sum_duplicates()
        return A, np.concatenate(bs)

    def to_cvxpy(self):
        """The same problem as a cvxpy problem ``(problem, x)``, x the decision vector."""
        import cvxpy as cp
        x = cp.Variable(self.nx)
        cons = []
        for (_, N, d), expr in zip(self.cones, self._lmis):
            for k in range(N):
                m = expr.b == k
                S = sp.csr_matrix((expr.val[m], (expr.r[m] * d + expr.c[m], expr.v[m])), shape=(d * d, self.nx))
                S = 0.5 * (S + S[np.arange(d * d).reshape(d, d).T.ravel()])
                C = 0.5 * (expr.const[k] + expr.const[k].T)
                M = cp.reshape(S @ x, (d, d), order="C") + C
                cons.append(0.5 * (M + M.T) >> 0)
        return cp.Problem(cp.Minimize(self.c @ x), cons), x


def _tri_index(r, c, d, solver):
    """Position of the upper entry (r ≤ c) in the solver's packed triangle."""
    if solver == "CLARABEL":
        return c * (c + 1) // 2 + r
    # SCS: lower triangle (row c, col r) stacked by columns
    return r * d - r * (r - 1) // 2 + (c - r)


@dataclass(frozen=True)
class SolveResult:
    """Raw outcome of one conic solve (status one of optimal, optimal_inaccurate, infeasible, unknown)."""

    status: str
    message: str
    x: np.ndarray | None
    solve_time: float
    iterations: int
    solver: str


#: The builder's own defaults (Theorem 1's setting); :func:`~ctpdc.design` resolves 'auto' and the inertia.
BUILD_DEFAULTS = DesignOptions(law="torque", formulation="vertex", inertia="ignore")
#: Strictness margin of the input-bound LMIs and their cube multipliers (scaled units).
BOUND_MARGIN = 1e-6
#: Descriptor only: entry bound on the multipliers X3, X4 (scaled units).
AUX_BOUND = 1e3


@with_option_keywords(BUILD_DEFAULTS)
def build_problem(model, options: DesignOptions | None = None, *, mass_model=None, scale: Scaling | None = None,
                  bound_margin: float = BOUND_MARGIN, aux_bound: float | None = AUX_BOUND,
                  error_box=None, disturbance=None, bound_cap: float | None = None,
                  gain_states: GainStates | None = None, **changes) -> LMIProblem:
    """Build the LMI problem for a :class:`~ctpdc.embedding.ConvexModel`.

    Parameters
    ----------
    model : ConvexModel          A(θ) over the parameter box (p parameters)
    options : :class:`~ctpdc.synthesis.DesignOptions` (default :data:`BUILD_DEFAULTS`: vertex, ignore;
        with ``law="acceleration"`` as a keyword the inertia defaults to its 'scheduled');
        the builder reads formulation ('paper' | 'vertex' | 'cube'), inertia, alpha [1/s], mu [N·m]
        (None: no bound; X normalized, see COND_LIMIT), e0 (2n,), objective ('feasibility' |
        'min_mu': μ is a variable and ``mu`` is ignored), margin, scaling, descriptor_form
        ('reduced': augmented state [ē; ë], LMIs of size 3n; 'full': [ē; ė̄], size 4n; both certify
        V̇ ≤ −2αV for E(q) ė̄ = (A + BF) ē with V = ēᵀ X1⁻¹ ē)
    **changes : fields of DesignOptions overriding ``options`` (``scaling`` may also be a :class:`Scaling`)
    mass_model : inertia 'descriptor' only: a polytope M(q) = M_c + Σ φ_l H_l, or a
        :class:`~ctpdc.embedding.MassBall` (handled by Petersen's lemma)
    scale : the scaled coordinates to use (default: chosen, or the identity when ``scaling`` is false)
    bound_margin : strictness margin of the input-bound LMIs and their multipliers (scaled units);
        with ``margin`` it keeps solver round-off from flipping the numpy check
    aux_bound : descriptor only: entry bound on the multipliers X3, X4 in scaled units
        (None: unbounded); makes infeasibility detectable, restricts the search negligibly
    error_box : (lo, hi), each (2n,): the admissible error box of ``roa``
        (:func:`~ctpdc.synthesis.roa.error_box`); required with ``roa``
    disturbance : with uncertain inertial parameters (``options.uncertain_parameters``): the
        :class:`~ctpdc.embedding.payload.Disturbance` (d̄, δ, W) of the ultimate-bound LMIs
        (:func:`_ultimate_bound`); objective 'min_bound' minimizes the bound
    bound_cap : with a disturbance: Σ_i X_ii ≤ bound_cap over the position rows [rad²] (the objective
        'min_bound' minimizes that sum; :mod:`.synthesize` caps it in a feasibility solve when the
        optimum is only reached at reduced accuracy)
    gain_states : objective 'min_gain': the :class:`GainStates` (R and the sampled θ) the mean is
        over (default :meth:`GainStates.uniform`; :func:`ctpdc.design` passes the domain's states and,
        for the acceleration law with ``gain_torque``, R = the mean of M(q)² over them)

    With ``rate``: the disk |λ| < speed · rate and the conditioning bound (module docstring);
    with ``roa``: X_ii ≤ b_i².

    One short function per formulation (:func:`_paper`, :func:`_vertex`, :func:`_cube`) poses
    the decay LMIs; the input bound (:func:`_input_bound`) and the normalization are shared.
    """
    t0 = time.perf_counter()
    if isinstance(changes.get("scaling"), Scaling):
        scale = changes.pop("scaling")
    if options is None and changes.get("law") == "acceleration" and "inertia" not in changes:
        changes = dict(changes, inertia=None)  # the builder's default inertia 'ignore' is the torque law's
    opts = DesignOptions.build(options if options is not None else BUILD_DEFAULTS, changes)
    if opts.objective == "min_gain" and gain_states is None:
        gain_states = GainStates.uniform(model, seed=opts.seed)
    _check_context(model, opts, mass_model, error_box, gain_states)
    _check_bound_context(model, opts, disturbance)
    b = _Builder(model, opts, mass_model, scale, bound_margin, gain_states)
    if b.desc and aux_bound:
        _multiplier_bound(b, aux_bound)
    gains = {"paper": _paper, "vertex": _vertex, "cube": _cube}[opts.formulation](b)
    _input_bound(b, gains)
    if opts.objective == "min_gain":
        _gain_bound(b, gains, error_box if opts.roa else None)
    if opts.rate is not None:
        _disk(b, gains)
        _conditioning(b)
    if opts.roa:
        _roa_box(b, error_box)
    if opts.uncertain_parameters:  # the bound's Σν fixes the scale of X: no other normalization
        bound = _ultimate_bound(b, gains, disturbance, error_box, bound_cap)
    elif not b.scale_fixed:
        _normalization(b)
    prob = b.problem(t0)
    if opts.uncertain_parameters:
        prob.info["ultimate_bound"] = bound
        prob.c[bound["objective_index"]] = bound["objective_weight"]
        prob.build_time = time.perf_counter() - t0
    return prob


def _check_context(model, opts: DesignOptions, mass_model, error_box=None, gain_states=None):
    """What the options cannot check alone: the builder's formulations and objectives, the mass
    model, e0's length, the vertex count, the model's θ feed against the law, the error box."""
    feeds = getattr(model, "feeds", "N")
    if (opts.law == "acceleration") != (feeds == "MinvN"):
        want = "M(q)⁻¹N1, M(q)⁻¹N2 (feeds 'MinvN')" if opts.law == "acceleration" else "N1, N2 (feeds 'N')"
        raise OptionError("law", f"law {opts.law!r} needs a model whose θ is read from {want}; this model's "
                          f"feeds are {feeds!r}", hint="build the model for the law (for 'acceleration': "
                          "ctpdc.embedding.acceleration_bounds), or set {0}",
                          settings=(("law", "torque" if feeds == "N" else "acceleration"),))
    if opts.rate is not None and opts.formulation == "paper":
        raise OptionError("rate", "the rate's disk region is posed for 'vertex' and 'cube'",
                          hint="use {0}", settings=(("formulation", "vertex"),))
    if opts.roa and error_box is None:
        raise InputError("roa=True needs the admissible error box: build_problem(..., error_box=(lo, hi)) "
                         "(ctpdc.synthesis.error_box(domain))")
    if opts.formulation not in FORMULATIONS:
        raise OptionError("formulation", f"the LMI builder takes {', '.join(map(repr, FORMULATIONS))}, got "
                          f"{opts.formulation!r}", hint="'auto' is resolved by ctpdc.design")
    if opts.objective not in OBJECTIVES:
        raise OptionError("objective", f"the LMI builder takes {', '.join(map(repr, OBJECTIVES))}, got "
                          f"{opts.objective!r}", hint="'max_alpha' is a bisection of ctpdc.design")
    if opts.effective_inertia == "descriptor" and mass_model is None:
        raise InputError("inertia='descriptor' needs a mass model (mass_model=...)")
    for name in ("gain_noise_q", "gain_noise_v"):
        value = getattr(opts, name)
        if isinstance(value, tuple) and len(value) != model.n:
            raise OptionError(name, f"needs one value per joint (n = {model.n}) or a number, got {len(value)}")
    if gain_states is not None:
        R, th = np.asarray(gain_states.weight, float), np.asarray(gain_states.theta, float)
        if R.shape != (model.n, model.n) or np.linalg.eigvalsh(0.5 * (R + R.T))[0] < -1e-12 * max(1.0, abs(R).max()):
            raise InputError(f"gain_states.weight: needs a symmetric positive semidefinite ({model.n}, {model.n}) matrix")
        if th.ndim != 2 or th.shape[1] != model.p or th.shape[0] < 1 or not np.all(np.isfinite(th)):
            raise InputError(f"gain_states.theta: needs finite θ of shape (S, {model.p}), got {th.shape}")
    if opts.e0 is not None and len(opts.e0) != 2 * model.n:
        raise OptionError("e0", f"needs {2 * model.n} values [e; ė] for n = {model.n}, got {len(opts.e0)}")
    if opts.formulation in ("paper", "vertex") and model.p > 16:
        raise OptionError("formulation", f"{opts.formulation!r} with p = {model.p} parameters means 2^{model.p} "
                          "vertices", hint="use {0}", settings=(("formulation", "cube"),))


class GainStates(NamedTuple):
    """What objective 'min_gain' averages over (:func:`build_problem`'s ``gain_states``):
    ``weight`` R (n, n) symmetric PSD (the bound is on E‖R^½ F(θ) n‖²) and ``theta`` (S, p), the
    θ at S sampled states of the domain (the mean is over them); ``source`` says where they are from."""

    weight: np.ndarray
    theta: np.ndarray
    source: str = "given"

    @classmethod
    def uniform(cls, model, count: int = 256, seed: int = 0) -> "GainStates":
        """R = I and ``count`` θ uniform over the model's box (seeded): the default without a robot."""
        rng = np.random.default_rng([int(seed), 18])
        return cls(np.eye(model.n), rng.uniform(model.lower, model.upper, (count, model.p)),
                   f"{count} θ uniform over the box")


class _Gains(NamedTuple):
    """The gain variables a formulation posed: 2^p vertex gains K_i, or the affine K̂0, K̂_k."""

    vertex: _Aff | None = None
    center: _Aff | None = None
    deltas: _Aff | None = None


class _Ball(NamedTuple):
    """Petersen data of the mass ball (module docstring): W = M0^½, δ, the balance g, Ũ Ũᵀ."""

    W: np.ndarray
    delta: float
    g: float
    UUt: np.ndarray


class _Builder:
    """One build's shared state: the scaled data, the decision variables X1 (and the descriptor
    multipliers X3, X4), the LMIs posed so far; small helpers for the descriptor block."""

    def __init__(self, model, opts: DesignOptions, mass_model, scale: Scaling | None, bound_margin: float,
                 gain_states: GainStates | None = None):
        self.model, self.opts, self.mass_model = model, opts, mass_model
        self.gain_states = gain_states
        self.gain_cost = []  # objective 'min_gain': (variable name, weight per batch element) of trace(R Z)
        self.gain_floor = None  # objective 'min_gain': ν of X ⪰ νW² (:func:`gain_floor_scale`)
        n = self.n = model.n
        self.p = model.p
        n2 = self.n2 = 2 * n
        self.alpha, self.margin, self.bound_margin = opts.alpha, opts.margin, bound_margin
        self.desc = opts.effective_inertia == "descriptor"
        self.reduced = self.desc and opts.descriptor_form == "reduced"
        self.ball = self.desc and isinstance(mass_model, MassBall)
        self.na = n if self.reduced else n2  # size of the extra (derivative) block of the descriptor LMI
        if scale is not None:
            sc = scale
        elif opts.scaling:
            sc = Scaling.choose(model, mass_model if self.desc else None)
        else:
            sc = Scaling.identity(n)
        if not self.desc and not np.allclose(sc.row, 1.0):
            raise InputError("scaling: the row scaling must be 1 for inertia='ignore'")
        self.sc = sc
        self.Tv, self.Rv = sc.T, sc.R
        # scaled data: Ã = R T⁻¹ A T, B̃ = R T⁻¹ B S_u, Ẽ = R E (E block-diagonal commutes with T)
        self.Bs = (self.Rv / self.Tv)[:, None] * model.B * sc.input[None, :]
        self.Shat = sc.input / sc.sigma
        self.e0s = None if opts.e0 is None else opts.e0_array / self.Tv
        self.V = _Vars()
        self.lmis, self.cones = [], []
        self.X1 = _Aff.var(self.V.add("X1", (n2, n2), symmetric=True))
        self.X3 = self.X4 = None
        if self.desc:
            self.X3 = _Aff.var(self.V.add("X3", (self.na, n2)))
            self.X4 = _Aff.var(self.V.add("X4", (self.na, self.na)))
        self.Sb = np.eye(n2)[n:]                      # bottom-row selector (n, 2n)
        self.Jb = np.eye(n2)[:, n:]                   # (2n, n)
        self.A0s = self.sA(np.block([[np.zeros((n, n)), np.eye(n)], [np.zeros((n, n2))]]))  # T⁻¹ A0 T
        self.ball_data = _ball_data(self) if self.ball else None
        # the conditioning bound with t = 1 fixes the scale of X (no other normalization then)
        self.scale_fixed = opts.rate is not None and opts.e0 is None and opts.mu is None \
            and opts.objective not in ("min_mu", "min_gain") and not opts.uncertain_parameters

    def sA(self, A):
        """Scaled state matrices R T⁻¹ A T (one (2n, 2n) or a batch)."""
        return (self.Rv / self.Tv)[:, None] * A * self.Tv[None, :]

    def add(self, name: str, expr: _Aff):
        """Impose expr ⪰ 0 (a batch of expr.N LMIs of size expr.d1)."""
        self.lmis.append(expr)
        self.cones.append((name, expr.N, expr.d1))

    def emat(self, M):
        """The scaled E for a mass matrix M: R diag(I, M) (full) or R_v⁻¹ M (reduced)."""
        n = self.n
        return (self.Rv[n:, None] * M) if self.reduced else np.diag(self.Rv) @ _blkdiag_I(M)

    def ebasis(self, H):
        """The scaled direction of E for a mass direction H: R diag(0, H) or R_v⁻¹ H."""
        n = self.n
        return (self.Rv[n:, None] * H) if self.reduced else np.diag(self.Rv) @ _blkdiag_0(H)

    def problem(self, t0: float) -> LMIProblem:
        opts, V = self.opts, self.V
        c = np.zeros(V.nx)
        if opts.objective == "min_mu":
            c[V.blocks["gamma"].ravel()] = 1.0
        if opts.objective == "min_gain":  # Σ_j w_j trace(R Z_j) / σ², Z_j = S_u Z̃_j S_u
            Su = self.sc.input / self.sc.sigma
            RS = np.asarray(self.gain_states.weight, float) * Su[:, None] * Su[None, :]
            for name, w in self.gain_cost:
                idx = V.blocks[name].reshape(-1, self.n, self.n)
                np.add.at(c, idx.ravel(), (np.asarray(w, float)[:, None, None] * RS[None]).ravel())
        bd = self.ball_data
        info = {"descriptor_form": opts.descriptor_form if self.desc else None, "p": self.p, "n": self.n,
                "r": len(np.asarray(self.mass_model.lower).reshape(-1)) if self.desc and not self.ball else 0,
                "mass": None if not self.desc else ("ball" if self.ball else "polytope"),
                "ball": {"g": bd.g, "delta": bd.delta} if self.ball else None,
                "lmis": [{"name": nm, "count": int(N), "size": int(d)} for nm, N, d in self.cones],
                "variables": int(V.nx), "scaling": self.sc.to_dict(), "law": opts.law,
                "rate": opts.rate, "disk_radius": opts.disk_radius,
                "condition": opts.condition if opts.rate is not None else None, "roa": opts.roa,
                "gain_floor_scale": self.gain_floor,
                "gain_measure": (("worst" if opts.gain_worst_case else "mean") if opts.objective == "min_gain"
                                 else None),
                "gain_directions": opts.gain_directions if opts.objective == "min_gain" else None}
        prob = LMIProblem(formulation=opts.formulation, inertia=opts.effective_inertia, alpha=float(opts.alpha),
                          mu=opts.mu, objective=opts.objective, nx=V.nx, c=c, cones=self.cones, blocks=V.blocks,
                          scaling=self.sc, info=info, _lmis=self.lmis)
        prob.build_time = time.perf_counter() - t0
        return prob


# -- shared pieces ----------------------------------------------------------------------------
def _descriptor_lmi(b: _Builder, AXBK: _Aff, Emats) -> _Aff:
    """Full: He([[X3, X4], [AXBK − E X3, −E X4]]) + 2α diag(X1, 0);
    reduced: He([[A0 X1 + J X3, J X4], [S_b AXBK − M X3, −M X4]]) + 2α diag(X1, 0); batched."""
    X1, X3, X4 = b.X1, b.X3, b.X4
    EX3, EX4 = X3.lmul(Emats), X4.lmul(Emats)
    N = max(AXBK.N, EX3.N)
    if b.reduced:
        top = [(X1.lmul(b.A0s) + X3.lmul(b.Jb)).broadcast(N), X4.lmul(b.Jb).broadcast(N)]
        bot = AXBK.lmul(b.Sb)
    else:
        top = [X3.broadcast(N), X4.broadcast(N)]
        bot = AXBK
    full = _Aff.block([top, [bot.broadcast(N) - EX3.broadcast(N), (-EX4).broadcast(N)]])
    dX = _Aff.block([[X1, None], [None, _Aff.zeros(1, b.na, b.na)]])
    return full.he() + dX.scale(2 * b.alpha).broadcast(N)


def _ball_data(b: _Builder) -> _Ball:
    """M = M0 + W Δ W (W = M0^½, ‖Δ‖ ≤ δ): the scaled LMI is L̃(M0) + He(Ũ Δ Ṽ) with
    Ũ = −g J R_v⁻¹ W (J: the last n rows) and Ṽ = W Y / g, Y the rows of the multipliers that
    M multiplies; g balances ‖Ũ‖ = 1 (the Petersen condition does not depend on it)."""
    n = b.n
    W = b.mass_model.sqrt()
    RW = b.Rv[n:, None] * W
    g = 1.0 / float(np.linalg.norm(RW, 2))
    dtot = b.n2 + b.na
    Ut = np.zeros((dtot, n))
    Ut[dtot - n:] = -g * RW
    return _Ball(W, float(b.mass_model.delta), g, Ut @ Ut.T)


def _petersen(b: _Builder, L: _Aff, epsi) -> _Aff:
    """[[L + ε Ũ Ũᵀ, δ Ṽᵀ], [δ Ṽ, −ε I]] for a batch L (N, d, d), ε = x[epsi] (N,), Ṽ = W Y / g."""
    bd = b.ball_data
    Y = _Aff.block([[b.X3, b.X4]]) if b.reduced else _Aff.block([[b.X3.lmul(b.Sb), b.X4.lmul(b.Sb)]])
    Vt = Y.lmul(bd.W / bd.g)
    N = L.N
    top = L + _scalar_mat(epsi, bd.UUt)
    return _Aff.block([[top, Vt.T.scale(bd.delta).broadcast(N)],
                       [Vt.scale(bd.delta).broadcast(N), -_scalar_mat(epsi, np.eye(b.n))]])


def _multiplier_bound(b: _Builder, aux_bound: float):
    """|X3_ij|, |X4_ij| ≤ aux_bound (scaled units): keeps the feasible set bounded, so that the
    interior-point solver can certify infeasibility (without it Clarabel stalls numerically)."""
    idx = np.concatenate([b.V.blocks["X3"].ravel(), b.V.blocks["X4"].ravel()])
    m_ = idx.size
    one = _Aff(m_, 1, 1, np.arange(m_), np.zeros(m_, dtype=np.int64), np.zeros(m_, dtype=np.int64),
               idx.astype(np.int64), np.ones(m_), np.zeros((m_, 1, 1)))
    beta = _Aff.constant(np.full((m_, 1, 1), float(aux_bound)))
    b.add("descriptor multiplier bound β − x", beta - one)
    b.add("descriptor multiplier bound β + x", beta + one)


def _strict(b: _Builder, name: str, L: _Aff, d: int):
    """Impose L ≺ 0 as −L − margin·I ⪰ 0 (L of size d)."""
    b.add(name, -L - _Aff.constant(b.margin * np.eye(d)))


# -- the formulations -------------------------------------------------------------------------
def _vertex_gains(b: _Builder) -> _Aff:
    return _Aff.var(b.V.add("K", (2 ** b.p, b.n, b.n2)))


def _paper(b: _Builder) -> _Gains:
    """Theorem 1: one LMI per product class c, with A(θ^c) and the class mean K̄_c of the vertex gains."""
    K = _vertex_gains(b)
    W, Ac = _paper_classes(b.model)
    Kbar = K.combine(W)
    L = (b.X1.lmul(b.sA(Ac)) + Kbar.lmul(b.Bs)).he() + b.X1.scale(2 * b.alpha).broadcast(W.shape[0])
    _strict(b, "decay (paper class)", L, b.n2)
    return _Gains(vertex=K)


def _vertex(b: _Builder) -> _Gains:
    """He(A_i X + B K_i) + 2αX ≺ 0 at the 2^p vertices; descriptor: at every (A vertex, mass
    vertex) pair, or with the mass ball one Petersen LMI per A vertex (its own ε_i)."""
    X1, Nv = b.X1, 2 ** b.p
    K = _vertex_gains(b)
    Av = b.sA(b.model.vertices())
    if b.ball:
        L = _descriptor_lmi(b, X1.lmul(Av) + K.lmul(b.Bs), b.emat(b.mass_model.center_matrix()))
        ei = b.V.add("eps", (Nv,))
        _strict(b, "decay (vertex, mass ball: Petersen)", _petersen(b, L, ei), b.n2 + b.na + b.n)
    elif b.desc:
        Es = np.stack([b.emat(Mk) for Mk in b.mass_model.vertices()])
        Nk = Es.shape[0]
        ii = np.repeat(np.arange(Nv), Nk)
        kk = np.tile(np.arange(Nk), Nv)
        L = _descriptor_lmi(b, X1.lmul(Av[ii]) + K.take(ii).lmul(b.Bs), Es[kk])
        _strict(b, "decay (vertex × mass vertex)", L, b.n2 + b.na)
    else:
        L = (X1.lmul(Av) + K.lmul(b.Bs)).he() + X1.scale(2 * b.alpha).broadcast(Nv)
        _strict(b, "decay (vertex)", L, b.n2)
    return _Gains(vertex=K)


def _cube(b: _Builder) -> _Gains:
    """Affine gain K̂0 + Σ δ_k K̂_k over δ ∈ [−1, 1]^p: the matrix cube T_k ⪰ ±L_k, L_c + Σ T_k ≺ 0
    (descriptor: the mass directions join the L_k, or the mass ball's Petersen LMI at the centre)."""
    model, p, n2, X1 = b.model, b.p, b.n2, b.X1
    center, radius = model.center_radius()
    K0 = _Aff.var(b.V.add("K0", (b.n, n2)))
    Kd = _Aff.var(b.V.add("Kd", (p, b.n, n2)))
    Ac = b.sA(model.A(center))
    Gs = np.stack([b.sA(radius[k] * model.G[k]) for k in range(p)]) if p else np.zeros((0, n2, n2))
    if b.desc:
        Lc = _descriptor_lmi(b, X1.lmul(Ac) + K0.lmul(b.Bs), b.emat(b.mass_model.center_matrix()))
        parts = _cube_descriptor_directions(b, Gs, Kd)
        d = n2 + b.na
    else:
        Lc = (X1.lmul(Ac) + K0.lmul(b.Bs)).he() + X1.scale(2 * b.alpha)
        parts = [(X1.lmul(Gs) + Kd.lmul(b.Bs)).he()] if p else []
        d = n2
    if sum(x.N for x in parts):
        Lk = parts[0] if len(parts) == 1 else _concat_batch(parts)
        Tk = _Aff.var(b.V.add("T", (Lk.N, d, d), symmetric=True))
        mI = _Aff.constant(b.margin * np.eye(d))
        b.add("cube multiplier T_k - L_k", Tk - Lk - mI)
        b.add("cube multiplier T_k + L_k", Tk + Lk - mI)
        Lc = Lc + Tk.sum_batch()
    if b.ball:
        ei = b.V.add("eps", (1,))
        _strict(b, "decay (cube center, mass ball: Petersen)", _petersen(b, Lc, ei), d + b.n)
    else:
        _strict(b, "decay (cube center)", Lc, d)
    return _Gains(center=K0, deltas=Kd)


def _cube_descriptor_directions(b: _Builder, Gs, Kd) -> list:
    """The descriptor LMI's directions L_k: one per θ_k (through A and K̂_k) and, for a mass
    polytope, one per φ_l (through E, with half-width (upper − lower)/2)."""
    p, n, n2, na = b.p, b.n, b.n2, b.na
    parts = []
    if p:
        AXBKk = b.X1.lmul(Gs) + Kd.lmul(b.Bs)  # (p, 2n, 2n)
        if b.reduced:
            AXBKk = AXBKk.lmul(b.Sb)
        Zk = _Aff.block([[_Aff.zeros(p, n2, n2), _Aff.zeros(p, n2, na)],
                         [AXBKk, _Aff.zeros(p, na, na)]])
        parts.append(Zk.he())
    if not b.ball:
        lo = np.asarray(b.mass_model.lower, float)
        hi = np.asarray(b.mass_model.upper, float)
        r = len(lo)
        Hm = np.asarray(b.mass_model.H, float).reshape(r, n, n)
        if r:
            Hs = np.stack([b.ebasis(0.5 * (hi[l] - lo[l]) * Hm[l]) for l in range(r)])
            Zl = _Aff.block([[_Aff.zeros(r, n2, n2), _Aff.zeros(r, n2, na)],
                             [-b.X3.lmul(Hs), -b.X4.lmul(Hs)]])
            parts.append(Zl.he())
    return parts


# -- input bound and normalization (every formulation) ----------------------------------------
def _input_bound(b: _Builder, gains: _Gains):
    """Paper eq. 17 in scaled units (ẽ0 = T⁻¹ e0, γ = (μ/σ)²): [[1, ẽ0ᵀ], [ẽ0, X]] ⪰ 0 and
    [[X, (Ŝ K_j)ᵀ], [Ŝ K_j, γ I]] ⪰ 0 for each vertex gain, or by the matrix cube (S_k ⪰ ±N_k,
    N_c − Σ S_k ⪰ 0) for the affine gain; γ is a variable for objective 'min_mu'."""
    opts, n, n2, X1 = b.opts, b.n, b.n2, b.X1
    if b.e0s is None:
        return
    e0s = b.e0s
    E0 = _Aff.block([[_Aff.constant(np.ones((1, 1))), _Aff.constant(e0s[None, :])],
                     [_Aff.constant(e0s[:, None]), X1]])
    bI = _Aff.constant(b.bound_margin * np.eye(n2 + n))
    b.add("initial error in ellipsoid", E0 - _Aff.constant(b.bound_margin * np.eye(n2 + 1)))
    if opts.objective == "min_mu":
        gamma = _gamma_diag(b.V.add("gamma", (1, 1))[0, 0], n)
    elif opts.mu is not None:
        gamma = _Aff.constant((opts.mu / b.sc.sigma) ** 2 * np.eye(n))
    else:
        return
    Sh = np.diag(b.Shat)
    if gains.vertex is not None:
        SK = gains.vertex.lmul(Sh)
        Nv = SK.N
        Mb = _Aff.block([[X1.broadcast(Nv), SK.T], [SK, gamma.broadcast(Nv)]])
        b.add("input bound (vertex gain)", Mb - bI)
        return
    SK0 = gains.center.lmul(Sh)
    Nc = _Aff.block([[X1, SK0.T], [SK0, gamma]])
    if b.p:
        p = b.p
        SKd = gains.deltas.lmul(Sh)
        Nk = _Aff.block([[_Aff.zeros(p, n2, n2), SKd.T], [SKd, _Aff.zeros(p, n, n)]])
        Sk = _Aff.var(b.V.add("S", (p, n2 + n, n2 + n), symmetric=True))
        b.add("cube bound multiplier S_k - N_k", Sk - Nk - bI)
        b.add("cube bound multiplier S_k + N_k", Sk + Nk - bI)
        Nc = Nc - Sk.sum_batch()
    b.add("input bound (cube center)", Nc - bI)


# -- objective 'min_gain': the gains the measurement noise sees ------------------------------
def _noise_floor(b: _Builder) -> np.ndarray:
    """ν diag(W̃²) (2n,): the noise variances [σ_q²; σ_v²] in scaled coordinates (W̃ = T⁻¹ W) times
    ν = b.gain_floor (:func:`gain_floor_scale`; the bound is trace(Z)/ν)."""
    return b.gain_floor * (_noise_scales(b.opts, b.n) / b.Tv) ** 2


def _noise_scales(opts: DesignOptions, n: int) -> np.ndarray:
    """W's diagonal (2n,) [rad, rad/s]: gain_noise_q, gain_noise_v per joint."""
    return np.concatenate([np.broadcast_to(np.asarray(opts.gain_noise_q, float), (n,)),
                           np.broadcast_to(np.asarray(opts.gain_noise_v, float), (n,))])


#: Objective 'min_gain' with ``roa``: ν ≤ this fraction of min_i b_i² / W_i², so that νW² leaves room in
#: the error box for the ellipsoid through e0.
GAIN_ROA_ROOM = 0.5


def gain_floor_scale(opts: DesignOptions, scaling: Scaling, error_box=None) -> float:
    """ν of objective 'min_gain': the LMIs impose X ⪰ ν W² (robot units). Without ``error_box`` the
    LMIs are homogeneous in (X, K, Z) and ν = 1 / max(W̃²) only conditions them (the floor's largest
    scaled entry is 1). With ``roa``'s error box (lo, hi) (2n,), X_ii ≤ b_i² fixes the scale of X, so
    ν is at most GAIN_ROA_ROOM · min_i b_i² / W_i² (else X ⪰ νW² leaves no room for the box:
    infeasible); Z ⪰ F X Fᵀ ⪰ ν F W² Fᵀ holds for every ν > 0, the largest is the tightest."""
    w = _noise_scales(opts, scaling.n)
    nu = 1.0 / float(np.max((w / scaling.T) ** 2))
    if error_box is not None:
        lo, hi = (np.asarray(x, float).reshape(-1) for x in error_box)
        nu = min(nu, GAIN_ROA_ROOM * float(np.min(np.minimum(-lo, hi) ** 2 / w ** 2)))
    return nu


def _gain_bound(b: _Builder, gains: _Gains, error_box=None):
    """Objective 'min_gain' (module docstring): X̃ ⪰ ν W̃² and [[Z̃, K̃(δ)], [K̃(δ)ᵀ, X̃]] ⪰ 0 at each
    vertex gain, or over δ by the matrix cube with block-diagonal multipliers
    S_k = diag(S1_k, S2_k): [[S1_k, K̃_k], [K̃_kᵀ, S2_k]] ⪰ 0 (both signs by the congruence
    diag(I, −I)) and [[Z̃ − Σ S1_k, K̃0], [K̃0ᵀ, X̃ − Σ S2_k]] ⪰ 0; minimize trace(Z)/σ²
    (ν: :func:`gain_floor_scale`)."""
    n, n2, X1 = b.n, b.n2, b.X1
    b.gain_floor = gain_floor_scale(b.opts, b.sc, error_box)
    bI = _Aff.constant(b.bound_margin * np.eye(n + n2))
    b.add("noise inside the ellipsoid X ⪰ νW²", X1 - _Aff.constant(np.diag(_noise_floor(b)))
          - _Aff.constant(b.bound_margin * np.eye(n2)))
    if not b.opts.gain_worst_case:
        _gain_mean(b, gains, bI)
        return
    Z = _Aff.var(b.V.add("Zg", (1, n, n), symmetric=True))
    b.gain_cost.append(("Zg", [1.0]))
    if gains.vertex is not None:
        K = gains.vertex
        b.add("gain bound [[Z, K_j], [K_jᵀ, X]] (vertex gain)",
              _Aff.block([[Z.broadcast(K.N), K], [K.T, X1.broadcast(K.N)]]) - bI)
        return
    Zc, Xc = Z, X1
    if b.p:
        p = b.p
        S1 = _Aff.var(b.V.add("Sg1", (p, n, n), symmetric=True))
        S2 = _Aff.var(b.V.add("Sg2", (p, n2, n2), symmetric=True))
        b.add("gain bound cube multiplier [[S1_k, K_k], [K_kᵀ, S2_k]]",
              _Aff.block([[S1, gains.deltas], [gains.deltas.T, S2]]) - bI)
        Zc, Xc = Z - S1.sum_batch(), X1 - S2.sum_batch()
    b.add("gain bound [[Z, K0], [K0ᵀ, X]] (cube center)", _Aff.block([[Zc, gains.center], [gains.center.T, Xc]]) - bI)


class GainMoments(NamedTuple):
    """The moments of δ = (θ − c)/r over the sampled states that objective 'min_gain' uses
    (:func:`gain_moments`): ``mean`` δ̄ (p,), ``directions`` D (p, m) and ``residual`` c (p,) ≥ 0
    with Cov(δ) ⪯ D Dᵀ + diag(c) (equality when c = 0: all the covariance's directions kept)."""

    mean: np.ndarray
    directions: np.ndarray
    residual: np.ndarray


def gain_moments(model, theta, directions: int | None = None) -> GainMoments:
    """:class:`GainMoments` of δ = (θ − c)/r over the samples θ (S, p): the mean δ̄, the covariance's
    ``directions`` leading eigenvectors scaled by √λ (None: every eigenvalue above 1e-12 of the
    largest, and c = 0) and a diagonal c ⪰ the rest E = Cov − D Dᵀ (the smallest trace of λ_max(E) I,
    Gershgorin's c_k = Σ_l |E_kl| and Cauchy–Schwarz's c_k = √E_kk Σ_l √E_ll). Then, for the affine
    gain F = F̂0 + Σ δ_k F̂_k and any W, the mean over the samples of F W² Fᵀ is
    F(δ̄) W² F(δ̄)ᵀ + Σ_j F̃_j W² F̃_jᵀ + Σ_kl E_kl F̂_k W² F̂_lᵀ ⪯ ... + Σ_k c_k F̂_k W² F̂_kᵀ
    (F̃_j = Σ_k D_kj F̂_k; E ⪯ diag(c) gives E ⊗ I ⪯ diag(c) ⊗ I)."""
    center, radius = model.center_radius()
    theta = np.asarray(theta, float)
    if not model.p:
        return GainMoments(np.zeros(0), np.zeros((0, 0)), np.zeros(0))
    delta = (theta - center) / radius
    C = np.cov(delta.T, bias=True).reshape(model.p, model.p)
    lam, V = np.linalg.eigh(C)
    lam, V = lam[::-1], V[:, ::-1]
    keep = lam > 1e-12 * max(float(lam.max()), 1e-300)
    if directions is not None:
        keep &= np.arange(model.p) < int(directions)
    D = V[:, keep] * np.sqrt(lam[keep])
    if directions is None:
        return GainMoments(delta.mean(axis=0), D, np.zeros(model.p))
    E = C - D @ D.T
    E = 0.5 * (E + E.T)
    top = max(float(np.linalg.eigvalsh(E)[-1]), 0.0)
    d = np.sqrt(np.maximum(np.diag(E), 0.0))
    majorants = [np.full(model.p, top), np.abs(E).sum(axis=1), d * d.sum()]
    c = min(majorants, key=lambda x: float(x.sum()))
    return GainMoments(delta.mean(axis=0), D, c)


def _gain_mean(b: _Builder, gains: _Gains, bI: _Aff):
    """The mean over the sampled θ_s of :class:`GainStates` (module docstring): [[Z_j, K̃_j], [K̃_jᵀ, X̃]] ⪰ 0
    for the affine gain's mean, its kept covariance directions (weights 1) and each K̂_k (weight c_k, the
    diagonal bound on the rest; :func:`gain_moments` with ``gain_directions``), or for the vertex gains with
    the mean vertex weights w̄_i (an upper bound, by the convexity of ‖·‖²: the sampled states' PDC gain
    is Σ_i w_i F_i); cost Σ_j w_j trace(R Z_j)."""
    n, n2, X1 = b.n, b.n2, b.X1
    theta = np.asarray(b.gain_states.theta, float)
    if gains.vertex is not None:  # Jensen: mean_s ‖Σ_i w_i(θ_s) F_i W‖² ≤ Σ_i w̄_i ‖F_i W‖², w̄ = mean_s w(θ_s)
        Kj = gains.vertex
        w = b.model.weights(theta).mean(axis=0)
    else:  # K(δ) = K̂0 + Σ δ_k K̂_k, δ = (θ − c)/r: mean δ̄, kept directions D, residual diagonal c
        mom = gain_moments(b.model, theta, b.opts.gain_directions)
        D = mom.directions
        Kbar = gains.center + gains.deltas.combine(sp.csr_matrix(mom.mean[None])) if b.p else gains.center
        parts = [Kbar] + ([gains.deltas.combine(sp.csr_matrix(D.T))] if D.shape[1] else [])
        rest = np.flatnonzero(mom.residual > 0)
        if rest.size:
            parts.append(gains.deltas.take(rest))
        Kj = _concat_batch(parts)
        w = np.concatenate([np.ones(1 + D.shape[1]), mom.residual[rest]])
    Z = _Aff.var(b.V.add("Zg", (Kj.N, n, n), symmetric=True))
    b.gain_cost.append(("Zg", w))
    b.add("gain bound [[Z_j, K_j], [K_jᵀ, X]] (mean over the sampled states)",
          _Aff.block([[Z, Kj], [Kj.T, X1.broadcast(Kj.N)]]) - bI)


# -- the rate region, conditioning and region of attraction (explicit forms) ------------------
def _disk(b: _Builder, gains: _Gains):
    """[[−rX̃, ÃX̃ + B̃K̃], [*, −rX̃]] ≺ 0, r = speed · rate (module docstring): at each vertex
    with its gain, or by the matrix cube over δ with the affine gain (multipliers U_k)."""
    if b.desc:
        raise OptionError("rate", "the disk region is posed for the explicit loops, not the descriptor form",
                          hint="set {0}", settings=(("law", "acceleration"),))
    r, X1, n2, model = b.opts.disk_radius, b.X1, b.n2, b.model
    if gains.vertex is not None:
        Mv = X1.lmul(b.sA(model.vertices())) + gains.vertex.lmul(b.Bs)
        rX = X1.scale(-r).broadcast(Mv.N)
        _strict(b, "disk |λ| < speed·rate (vertex)", _Aff.block([[rX, Mv], [Mv.T, rX]]), 2 * n2)
        return
    center, radius = model.center_radius()
    Mc = X1.lmul(b.sA(model.A(center))) + gains.center.lmul(b.Bs)
    Dc = _Aff.block([[X1.scale(-r), Mc], [Mc.T, X1.scale(-r)]])
    if b.p:
        p = b.p
        Gs = np.stack([b.sA(radius[k] * model.G[k]) for k in range(p)])
        Mk = X1.lmul(Gs) + gains.deltas.lmul(b.Bs)
        # block-diagonal multipliers U_k = diag(U1_k, U2_k): [[U1, M_k], [M_kᵀ, U2]] ⪰ 0 is, by the
        # congruence diag(I, −I), also [[U1, −M_k], [−M_kᵀ, U2]] ⪰ 0, so one LMI gives U_k ⪰ ±D_k
        U1 = _Aff.var(b.V.add("U1", (p, n2, n2), symmetric=True))
        U2 = _Aff.var(b.V.add("U2", (p, n2, n2), symmetric=True))
        mI = _Aff.constant(b.margin * np.eye(2 * n2))
        b.add("disk cube multiplier [[U1_k, M_k], [M_kᵀ, U2_k]]", _Aff.block([[U1, Mk], [Mk.T, U2]]) - mI)
        Dc = Dc + _Aff.block([[U1.sum_batch(), None], [None, U2.sum_batch()]])
    _strict(b, "disk |λ| < speed·rate (cube center)", Dc, 2 * n2)


def _conditioning(b: _Builder):
    """t I / c ⪯ X ⪯ t I in robot units: X̃ − (t/c) T⁻² ⪰ 0 and t T⁻² − X̃ ⪰ 0 (t = 1 when
    :attr:`_Builder.scale_fixed`, else a variable)."""
    c, X1 = b.opts.condition, b.X1
    Tinv2 = np.diag(1.0 / b.Tv ** 2)
    if b.scale_fixed:
        tI = _Aff.constant(Tinv2)
    else:
        tI = _scalar_mat(b.V.add("t", (1,)), Tinv2)
    mI = _Aff.constant(b.bound_margin * np.eye(b.n2))
    b.add("conditioning X ⪰ tI/c", X1 - tI.scale(1.0 / c) - mI)
    b.add("conditioning X ⪯ tI", tI - X1 - mI)


def _roa_box(b: _Builder, error_box):
    """X_ii ≤ b_i² (robot units; scaled X̃_ii ≤ b_i² / T_i²), b_i = min(−lo_i, hi_i): the
    ellipsoid {ēᵀX⁻¹ē ≤ 1} through e0 inside the error box. 2n scalar LMIs."""
    lo, hi = (np.asarray(x, float).reshape(-1) for x in error_box)
    if lo.shape != (b.n2,) or hi.shape != (b.n2,):
        raise InputError(f"error_box: lo and hi need {b.n2} values each, got {lo.shape[0]} and {hi.shape[0]}")
    half = np.minimum(-lo, hi)
    if np.any(half <= 0):
        i = int(np.argmin(half))
        raise InputError(f"roa: the error box does not contain ē = 0 strictly (entry {i}: [{lo[i]:g}, {hi[i]:g}]); "
                         "widen the domain or give a desired range inside it")
    m_ = b.n2
    idx = np.asarray(b.V.blocks["X1"])[np.arange(m_), np.arange(m_)]
    diag = _Aff(m_, 1, 1, np.arange(m_), np.zeros(m_, dtype=np.int64), np.zeros(m_, dtype=np.int64),
                idx.astype(np.int64), np.ones(m_), np.zeros((m_, 1, 1)))
    cap = _Aff.constant((half ** 2 / b.Tv ** 2).reshape(m_, 1, 1))
    b.add("ellipsoid in the error box b_i² − X_ii", cap - diag)


def _normalization(b: _Builder):
    """Without an input bound the LMIs are homogeneous in the variables: fix the scale of X
    (I ⪯ X̃ ⪯ κI, or X̃ ⪯ κ max(1, |ẽ0|²) I with e0) and so bound its condition number."""
    opts, n2, X1 = b.opts, b.n2, b.X1
    if opts.mu is not None or opts.objective == "min_mu":
        return
    if opts.objective == "min_gain":  # X ⪰ νW² (:func:`_gain_bound`) fixes the scale from below
        w2 = float(np.max(_noise_floor(b)))
        scale = COND_LIMIT * max(w2, 0.0 if b.e0s is None else float(np.dot(b.e0s, b.e0s)))
        b.add("normalization X ⪯ κI", _Aff.constant(scale * np.eye(n2)) - X1)
        return
    if b.e0s is None:
        b.add("normalization X ⪰ I", X1 - _Aff.constant(np.eye(n2)))
        b.add("normalization X ⪯ κI", _Aff.constant(COND_LIMIT * np.eye(n2)) - X1)
    else:
        scale = COND_LIMIT * max(1.0, float(np.dot(b.e0s, b.e0s)))
        b.add("normalization X ⪯ κI", _Aff.constant(scale * np.eye(n2)) - X1)


# -- the ultimate bound under uncertain inertial parameters (issue #18) -----------------------
#: Relative margin of Σν ≤ 2α/κ and X_ii ≤ κ b_i² (solver round-off must not put {V ≤ V∞} outside the box).
BOUND_RELATIVE_MARGIN = 1e-6


class BoundScaling(NamedTuple):
    """The scaled data of the ultimate-bound LMIs (:func:`_ultimate_bound`; module docstring).

    weight_scale c_w: W_n = c_w W, ‖W_n‖₂ = ‖W_n⁻¹‖₂ / (δ r) (the LMIs do not depend on the scale of W: it
    balances ε̃, :func:`_bound_scaling`);
    kappa κ: Σν ≤ 2α/κ, so V∞ = Σν/(2α) ≤ 1/κ (chosen so that X̃ is of order 1: κ = (ω²/max d̄)²);
    omega ω of the state scaling; w_scale c_d: the w block scaled by c_d (c_d D in place of D and
    ν̂ = c_d² ω² ν, with c_d² = nκ/(2αω²) so that each ν̂ is of order 1 whatever α). Robot units from
    the scaled variables: ν = ν̂/(c_d ω)², ε = ε̃ ω²/c_w², the cube multipliers T_b = C T̃_b C with
    C = [T, (ω/c_w) 1_n].
    """

    weight_scale: float
    kappa: float
    omega: float
    w_scale: float
    nu_sum: float          # the bound on Σν̂ (scaled): c_d² · 2αω²/κ = n


def _bound_scaling(b: _Builder, dist) -> BoundScaling:
    W = np.asarray(dist.weight, float)
    omega = b.sc.omega
    # ‖W_n‖ = ‖W_n⁻¹‖, divided by √(δ r) (r: the disk radius, else ω): Petersen's ε balances ε‖U‖² against
    # δ²‖V‖²/ε with ‖V‖ ~ r‖W_n‖ ‖X̃‖, so this puts ε̃ near 1
    speed = b.opts.disk_radius if b.opts.disk_radius is not None else omega
    cw = math.sqrt(np.linalg.norm(np.linalg.inv(W), 2) / np.linalg.norm(W, 2)) \
        / math.sqrt(max(float(dist.delta), 1e-3) * speed)
    dmax = float(np.max(np.abs(dist.d_bar))) if np.size(dist.d_bar) else 0.0
    kappa = (omega ** 2 / dmax) ** 2 if dmax > 0 else 1.0
    cap = 2.0 * b.alpha * omega ** 2 / kappa                 # Σ ω²ν ≤ cap
    cd = math.sqrt(b.n / cap)
    return BoundScaling(cw, kappa, omega, cd, cd ** 2 * cap)


def _ultimate_bound(b: _Builder, gains: _Gains, dist, error_box=None, cap: float | None = None) -> dict:
    """The ultimate-bound LMIs of the true loop under uncertain inertial parameters (module docstring):
    L(θ) = [[He(Z) + 2αX + ε B W⁻¹W⁻ᵀBᵀ, δ (W S_v Z)ᵀ, B D], [δ W S_v Z, −εI, 0], [D Bᵀ, 0, −diag ν]] ≺ 0,
    Z = A(θ) X + B K(θ), at every vertex (its own ε_i) or by the matrix cube over δ (one ε, multipliers
    T_b on the first 3n rows, where L_k is not zero), and Σν ≤ 2α/κ; with ``error_box`` (lo, hi) (2n,)
    also X_ii ≤ κ b_i² (b_i = min(−lo_i, hi_i)), which keeps the bound's ellipsoid {V ≤ V∞} (V∞ ≤ 1/κ,
    reach √(V∞ X_ii)) inside the domain's error box, so the premise holds along the way. Returns the
    build facts (:class:`BoundScaling` fields, the objective's variables and weights)."""
    n, n2, X1, model = b.n, b.n2, b.X1, b.model
    bs = _bound_scaling(b, dist)
    Wn = bs.weight_scale * np.asarray(dist.weight, float)
    Wi = np.linalg.inv(Wn)
    Bp = np.eye(n2)[:, n:]                                    # B = [0; I] (unscaled: see the congruence)
    BWWB = Bp @ Wi @ Wi.T @ Bp.T
    WS = float(dist.delta) * Wn @ b.Sb                        # δ W S_v (n, 2n)
    DBt = bs.w_scale * np.diag(np.asarray(dist.d_bar, float)) @ Bp.T   # c_d D Bᵀ (n, 2n)
    nu = b.V.add("nu", (n,))
    ar = np.arange(n)
    nu_diag = _Aff(1, n, n, np.zeros(n, dtype=np.int64), ar, ar, nu.astype(np.int64), np.ones(n))

    def lmi(Z: _Aff, eps) -> _Aff:
        N = Z.N
        top = Z.he() + X1.scale(2 * b.alpha).broadcast(N) + _scalar_mat(eps, BWWB)
        mid = Z.lmul(WS)
        return _Aff.block([[top, mid.T, _Aff.constant(DBt.T)],
                           [mid, -_scalar_mat(eps, np.eye(n)), None],
                           [_Aff.constant(DBt), None, -nu_diag]])

    d = n2 + 2 * n
    if gains.vertex is not None:
        Z = X1.lmul(b.sA(model.vertices())) + gains.vertex.lmul(b.Bs)
        _strict(b, "ultimate bound (vertex)", lmi(Z, b.V.add("eps_bound", (Z.N,))), d)
    else:
        center, radius = model.center_radius()
        Lc = lmi(X1.lmul(b.sA(model.A(center))) + gains.center.lmul(b.Bs), b.V.add("eps_bound", (1,)))
        if b.p:
            p, m = b.p, n2 + n
            Gs = np.stack([b.sA(radius[k] * model.G[k]) for k in range(p)])
            Zk = X1.lmul(Gs) + gains.deltas.lmul(b.Bs)
            mid = Zk.lmul(WS)
            Lk = _Aff.block([[Zk.he(), mid.T], [mid, _Aff.zeros(p, n, n)]])
            Tb = _Aff.var(b.V.add("Tb", (p, m, m), symmetric=True))
            mI = _Aff.constant(b.margin * np.eye(m))
            b.add("ultimate bound cube multiplier T_k - L_k", Tb - Lk - mI)
            b.add("ultimate bound cube multiplier T_k + L_k", Tb + Lk - mI)
            Lc = Lc + _Aff.block([[Tb.sum_batch(), None], [None, _Aff.zeros(1, n, n)]])
        _strict(b, "ultimate bound (cube center)", Lc, d)
    total = _Aff(1, 1, 1, np.zeros(n, dtype=np.int64), np.zeros(n, dtype=np.int64), np.zeros(n, dtype=np.int64),
                 nu.astype(np.int64), -np.ones(n), np.full((1, 1, 1), (1 - BOUND_RELATIVE_MARGIN) * bs.nu_sum))
    b.add("ultimate bound level 2α/κ − Σν", total)
    if error_box is not None:
        lo, hi = (np.asarray(x, float).reshape(-1) for x in error_box)
        half = np.minimum(-lo, hi)
        if half.shape != (n2,) or np.any(half <= 0):
            raise InputError("the ultimate bound's error box must contain ē = 0 strictly (2n half-widths > 0); "
                             "widen the domain or give a desired range inside it")
        idx = np.asarray(b.V.blocks["X1"])[np.arange(n2), np.arange(n2)]
        diag = _Aff(n2, 1, 1, np.arange(n2), np.zeros(n2, dtype=np.int64), np.zeros(n2, dtype=np.int64),
                    idx.astype(np.int64), np.ones(n2), np.zeros((n2, 1, 1)))
        room = _Aff.constant(((1 - BOUND_RELATIVE_MARGIN) * bs.kappa * half ** 2 / b.Tv ** 2).reshape(n2, 1, 1))
        b.add("ultimate-bound ellipsoid in the error box κ b_i² − X_ii", room - diag)
    X_diag = np.asarray(b.V.blocks["X1"])[ar, ar]             # X̃_ii = X_ii on the position rows (T_i = 1)
    if b.opts.objective != "min_bound":                       # X is bounded below by Σν, not above
        b.add("normalization X ⪯ κI", _Aff.constant(COND_LIMIT * np.eye(n2)) - X1)
    if cap is not None:
        b.add("ultimate bound cap Σ X_ii ≤ cap", _Aff(1, 1, 1, np.zeros(n, dtype=np.int64), np.zeros(n, dtype=np.int64),
                                                      np.zeros(n, dtype=np.int64), X_diag.astype(np.int64),
                                                      -np.ones(n), np.full((1, 1, 1), float(cap))))
    return {**bs._asdict(), "objective_index": X_diag if b.opts.objective == "min_bound" else np.zeros(0, int),
            "objective_weight": 1.0}


def _check_bound_context(model, opts: DesignOptions, disturbance):
    """The ultimate bound's premises: a disturbance of the model's size, δ < 1, α > 0, law 'acceleration'."""
    if not opts.uncertain_parameters:
        if disturbance is not None:
            raise InputError("build_problem: a disturbance is for uncertain inertial parameters (payload_mass or "
                             "inertia_error)")
        return
    if disturbance is None:
        raise InputError("build_problem: uncertain inertial parameters need the disturbance's bounds "
                         "(disturbance=ctpdc.embedding.payload.disturbance_bounds(...))")
    n = model.n
    d_bar, W = np.asarray(disturbance.d_bar, float), np.asarray(disturbance.weight, float)
    if d_bar.shape != (n,) or W.shape != (n, n) or not np.all(np.isfinite(d_bar)) or np.any(d_bar < 0):
        raise InputError(f"disturbance: d_bar must be {n} finite numbers >= 0 and weight ({n}, {n}); got "
                         f"shapes {d_bar.shape}, {W.shape}")
    if not (0 <= float(disturbance.delta) < 1):
        raise InputError(f"disturbance: delta = {float(disturbance.delta):.4g}; the certificate needs "
                         "‖W (G − I) W⁻¹‖ ≤ delta < 1 (a smaller parameter set, or a better weight W)")
    if opts.alpha <= 0:
        raise OptionError("alpha", "the ultimate bound V∞ = Σν/(2α) needs alpha > 0", example="0.5")
    if opts.formulation not in ("vertex", "cube"):
        raise OptionError("formulation", "the ultimate bound is posed for 'vertex' and 'cube'",
                          hint="use {0}", settings=(("formulation", "cube"),))


def _gamma_diag(gidx: int, n: int) -> _Aff:
    """γ I_n with γ = x[gidx]."""
    ar = np.arange(n)
    return _Aff(1, n, n, np.zeros(n, dtype=np.int64), ar, ar, np.full(n, gidx, dtype=np.int64), np.ones(n))


def _scalar_mat(idx: np.ndarray, C: np.ndarray) -> _Aff:
    """The batch x[idx[b]] · C (b = 0..N−1) for a constant matrix C (d1, d2)."""
    idx = np.asarray(idx, dtype=np.int64).reshape(-1)
    N = idx.size
    r, c = np.nonzero(C)
    m = r.size
    return _Aff(N, C.shape[0], C.shape[1], np.repeat(np.arange(N), m), np.tile(r, N), np.tile(c, N),
                np.repeat(idx, m), np.tile(C[r, c], N))


def _concat_batch(parts: list) -> _Aff:
    off = np.cumsum([0] + [x.N for x in parts])
    return _Aff(off[-1], parts[0].d1, parts[0].d2, np.concatenate([x.b + o for x, o in zip(parts, off)]),
                np.concatenate([x.r for x in parts]), np.concatenate([x.c for x in parts]),
                np.concatenate([x.v for x in parts]), np.concatenate([x.val for x in parts]),
                np.concatenate([x.const for x in parts]))


def _blkdiag_I(M: np.ndarray) -> np.ndarray:
    n = M.shape[0]
    E = np.eye(2 * n)
    E[n:, n:] = M
    return E


def _blkdiag_0(M: np.ndarray) -> np.ndarray:
    n = M.shape[0]
    E = np.zeros((2 * n, 2 * n))
    E[n:, n:] = M
    return E


def paper_classes(model):
    """The 3^p classes of Theorem 1 as (W, A_class, theta_class).

    Class index c = Σ_k c_k 3^k with c_k = i_k + j_k ∈ {0, 1, 2}. W (3^p, 2^p) sparse
    averages the vertex gains of the class (K̄_c = Σ_j W[c, j] K_j), A_class (3^p, 2n, 2n)
    = A(θ^c) is the average of the A_i of the class, θ^c_k = lower, middle or upper.
    """
    p = model.p
    per_bit = sp.csr_matrix(np.array([[1.0, 0.0], [0.5, 0.5], [0.0, 1.0]]))
    W = sp.csr_matrix(np.ones((1, 1)))
    for _ in range(p):  # bit k is the fastest-varying after the loop: kron(W_{p−1}, …, W_0)
        W = sp.kron(per_bit, W, format="csr")
    digits = (np.arange(3 ** p)[:, None] // 3 ** np.arange(p)[None, :]) % 3
    theta = model.lower + 0.5 * digits * (model.upper - model.lower)
    return W, model.A(theta), theta


def _paper_classes(model):
    W, A, _ = paper_classes(model)
    return W, A


# --------------------------------------------------------------------------------------------
# solving
# --------------------------------------------------------------------------------------------
def solve_problem(problem: LMIProblem, solver: str = "CLARABEL", *, max_iter: int | None = None,
                  time_limit: float | None = None) -> SolveResult:
    """Solve with Clarabel (default) or SCS. Solver failures give status 'unknown' with the
    solver's message, never 'infeasible'."""
    solver = str(solver).upper()
    if solver not in SOLVERS:
        raise InputError(f"solver must be one of {', '.join(SOLVERS)}, got {solver!r}")
    A, b = problem.conic_data(solver)
    sizes = [d for _, N, d in problem.cones for _ in range(N)]
    t0 = time.perf_counter()
    try:
        if solver == "CLARABEL":
            return _solve_clarabel(problem, A, b, sizes, max_iter, time_limit, t0)
        return _solve_scs(problem, A, b, sizes, max_iter, time_limit, t0)
    except Exception as exc:  # noqa: BLE001 - a crash of the backend is not a verdict
        return SolveResult("unknown", f"{solver} failed: {type(exc).__name__}: {exc}", None,
                           time.perf_counter() - t0, 0, solver)


def _solve_clarabel(problem, A, b, sizes, max_iter, time_limit, t0):
    import clarabel
    s = clarabel_settings()
    if max_iter is not None:
        s.max_iter = int(max_iter)
    if time_limit is not None:
        s.time_limit = float(time_limit)
    if problem.objective == "min_gain":
        # the certificate is the numpy check of the returned point; the gap only says how far the bound
        # is from its optimum (measured: UR5's stalls at a relative gap 1.45e-8, just above the default 1e-8)
        s.tol_gap_abs = s.tol_gap_rel = GAIN_GAP if problem.info.get("gain_measure") == "mean" else GAIN_GAP_WORST
    P = sp.csc_matrix((problem.nx, problem.nx))
    cones = [clarabel.PSDTriangleConeT(d) for d in sizes]
    solver = clarabel.DefaultSolver(P, problem.c, A, b, cones, s)
    progress = solver_callback("Clarabel")  # a run's progress log, if one is active
    if progress is not None:
        solver.set_termination_callback(progress)
    sol = solver.solve()
    st = str(sol.status).split(".")[-1]
    dt = time.perf_counter() - t0
    # AlmostPrimalInfeasible is Clarabel's infeasibility verdict at its reduced tolerances: a verdict,
    # not a failure (the message says so); NumericalError, MaxIterations, ... are 'unknown'
    mapping = {"Solved": "optimal", "AlmostSolved": "optimal_inaccurate", "PrimalInfeasible": "infeasible",
               "AlmostPrimalInfeasible": "infeasible"}
    status = mapping.get(st, "unknown")
    msg = f"Clarabel: {st} after {sol.iterations} iterations"
    if st.startswith("Almost"):
        msg += " (reduced accuracy)"
    x = np.array(sol.x) if status in ("optimal", "optimal_inaccurate") else None
    return SolveResult(status, msg, x, float(getattr(sol, "solve_time", dt) or dt), int(sol.iterations), "CLARABEL")


def _solve_scs(problem, A, b, sizes, max_iter, time_limit, t0):
    import scs
    data = {"A": A, "b": b, "c": problem.c}
    settings = {"verbose": False, "eps_abs": 1e-9, "eps_rel": 1e-9, "max_iters": int(max_iter or 100000)}
    if time_limit is not None:
        settings["time_limit_secs"] = float(time_limit)
    sol = scs.SCS(data, {"s": sizes}, **settings).solve()
    info = sol["info"]
    st = str(info["status"])
    mapping = {"solved": "optimal", "solved_inaccurate": "optimal_inaccurate", "infeasible": "infeasible"}
    status = mapping.get(st, "unknown")
    x = np.array(sol["x"]) if status in ("optimal", "optimal_inaccurate") else None
    return SolveResult(status, f"SCS: {st} after {info['iter']} iterations", x,
                       time.perf_counter() - t0, int(info["iter"]), "SCS")
