"""The held loop at a control rate: one period of u held, the plant frozen at the sampled state.

A controller running at rate R = 1/T computes u_k = F(θ_k) ē_k at t_k and holds it over
[t_k, t_k + T). With the plant's matrices frozen at the sampled state q̄ = (q, v, q_d, v_d)
(sign convention e = q_d − q, ē = [e; ė]), the error obeys over the period

    d/dt ē = A_o ē + B_u u_k,   A_o = [[0, I], [−M(q)⁻¹N1, −M(q)⁻¹N2]],

with B_u = [0; I] for the acceleration law (u in rad/s²) and B_u = [0; M(q)⁻¹] for the torque
law (u in N·m), so one period maps ē_k ↦ Φ ē_k with

    Φ = E11 + E12 F,   [[E11, E12], [0, I]] = expm(T · [[A_o, B_u], [0, 0]])   (3n × 3n),

(E11 = e^{A_o T}, E12 = ∫₀ᵀ e^{A_o s} ds B_u). V = ēᵀ P ē contracts over the period by the
factor ρ = max over ē of V(Φ ē)/V(ē) = λ_max(L⁻¹ Φᵀ P Φ L⁻ᵀ) = ‖Lᵀ Φ L⁻ᵀ‖₂², P = L Lᵀ, so the
held loop's certified decay rate at the state is α_T = −ln(ρ) / (2T) [1/s]
(V(ē_{k+1}) ≤ e^{−2 α_T T} V(ē_k)); the claimed rate holds at the rate where α_T ≥ α.

What this proves: for each checked state, the sampled-data loop *with the plant frozen at that
state for one period* contracts V at α_T; verify reports the smallest α_T over the sampled
states and an adversarial search. It is not a proof for the time-varying loop (the state
moves during the period: an O(T) perturbation of the frozen matrices, which the margin
α_T − α absorbs only when it is small), nor for states between the samples.

This module owns :func:`expm_batch` (scaling and squaring with a degree-12 Taylor polynomial,
over a stack: scipy 1.17's expm on a stack of 8,000 21×21 matrices took 5.4 s here, this
about 0.1 s), :func:`held_maps` (Φ for a batch) and :func:`contraction` (ρ for a batch).
"""

from __future__ import annotations

import numpy as np

__all__ = ["expm_batch", "held_maps", "contraction"]

#: Scale so that ‖Z / 2^s‖₁ ≤ this: the degree-12 Taylor polynomial's remainder is then below
#: ‖A‖¹³/13! · 14/13 ≈ 2.6e-18 (relative to ‖e^A‖ ≥ e^{−1/4}).
_SCALED_NORM = 0.25
#: 1/k!, k = 0..12.
_INV_FACT = tuple(1.0 / float(np.prod(np.arange(1, k + 1))) for k in range(13))


def expm_batch(Z: np.ndarray) -> np.ndarray:
    """e^Z for a stack Z (B, m, m): scaling and squaring with the degree-12 Taylor polynomial,
    evaluated by Paterson–Stockmeyer in powers of A⁴ (5 batched products, no solve); one
    squaring count for the batch, from its largest 1-norm."""
    Z = np.asarray(Z, float)
    B, m, _ = Z.shape
    if B == 0:
        return Z.copy()
    norm = float(np.abs(Z).sum(axis=1).max())
    s = max(0, int(np.ceil(np.log2(norm / _SCALED_NORM)))) if norm > _SCALED_NORM else 0
    A = Z / (2.0 ** s)
    c = _INV_FACT
    A2 = A @ A
    A3 = A2 @ A
    A4 = A2 @ A2
    d = np.arange(m)

    def block(k):  # c_k I + c_{k+1} A + c_{k+2} A² + c_{k+3} A³
        out = c[k + 1] * A + c[k + 2] * A2 + c[k + 3] * A3
        out[:, d, d] += c[k]
        return out

    top = block(8) + c[12] * A4
    E = block(0) + A4 @ (block(4) + A4 @ top)
    for _ in range(s):
        E = E @ E
    return E


def held_maps(G: np.ndarray, F: np.ndarray, T: float, Minv: np.ndarray | None = None) -> np.ndarray:
    """Φ (B, 2n, 2n) of one held period T [s] at B frozen states.

    G (B, n, 2n): M(q)⁻¹[N1 N2] (so A_o's lower block is −G); F (B, n, 2n): the gains F(θ);
    ``Minv`` (B, n, n): M(q)⁻¹ for the torque law (B_u = [0; M⁻¹]), None for the acceleration
    law (B_u = [0; I])."""
    B, n, _ = G.shape
    Z = np.zeros((B, 3 * n, 3 * n))
    Z[:, :n, n:2 * n] = T * np.eye(n)
    Z[:, n:2 * n, :2 * n] = -T * G
    Z[:, n:2 * n, 2 * n:] = T * (np.eye(n) if Minv is None else Minv)
    E = expm_batch(Z)
    return E[:, :2 * n, :2 * n] + E[:, :2 * n, 2 * n:] @ F


def contraction(Phi: np.ndarray, L: np.ndarray) -> np.ndarray:
    """ρ (B,) = λ_max(L⁻¹ Φᵀ P Φ L⁻ᵀ) = ‖Lᵀ Φ L⁻ᵀ‖₂² for P = L Lᵀ: V(Φ ē) ≤ ρ V(ē)."""
    Lt = L.T
    Y = Lt @ Phi @ np.linalg.inv(Lt)
    return np.linalg.eigvalsh(np.swapaxes(Y, 1, 2) @ Y)[:, -1]
