"""Uncertain inertial parameters (a payload, scaled links) and the disturbance they make (issue #18).

The law in the controller uses the nominal model (M0, N0); the true robot has
M_t = M0 + ΔM, N_t = N0 + ΔN, both linear in the inertial parameters, so ΔM(q) a + ΔN(q, v)
= Y(q, v, a) Δπ (Pinocchio's ``computeJointTorqueRegressor``). With the acceleration law
τ = M0(q)(a_d − F(θ) ē) + N0(q_d, v_d) and ë = a_d − q̈ (e = q_d − q), the true loop is exactly

    d/dt ē = [ė; G(q) z] + [0; d],    z = (A(θ) + B F(θ))_v ē   (the nominal loop's velocity rows),
    G = M_t⁻¹ M0 = I − M_t⁻¹ ΔM,      d = M_t(q)⁻¹ Y(q, v, a_d) Δπ = M_t⁻¹ (ΔM(q) a_d + ΔN(q, v)).

(From M_t(a_d − ë) + N_t(q, v) = M0(a_d − F ē) + N0(q_d, v_d) and N0(q_d, v_d) − N0(q, v) = N1 e + N2 ė.)
d depends on the state and the trajectory, not on the closed loop, so it is bounded on the
domain; G − I is a multiplicative error bounded in a constant weighting W:
‖W (G(q) − I) W⁻¹‖₂ ≤ δ. With W = M0(q_c)^½ and a payload (ΔM ⪰ 0), W(G − I)W⁻¹ is close to
the symmetric −(I + Δs)⁻¹Δs, Δs = M0^-½ ΔM M0^-½, whose norm is below 1; the plain 2-norm
(W = I) of M_t⁻¹ΔM can exceed 1 on light wrists.

This module owns the parameter set (:class:`ParameterSet`: :class:`Payload` and the relative
box on every link) and the bounds of the disturbance over a domain (:class:`Disturbance`).
Units: kg, m, rad/s².
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Payload", "ParameterSet", "Disturbance"]


@dataclass(frozen=True)
class Payload:
    """A point mass on a link: mass in [mass_lo, mass_hi] [kg] at a centre of mass in the box
    com ± com_box [m], in the frame of ``link`` (a link name of the robot's URDF; the flange
    when the caller gives none). A point mass: no rotational inertia about its own centre."""

    link: str
    mass_lo: float
    mass_hi: float
    com: tuple = (0.0, 0.0, 0.0)
    com_box: tuple = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class ParameterSet:
    """The set of true inertial parameters the certificate covers: an optional ``payload`` and
    ``relative`` ρ: every link's ten inertial parameters scaled by its own s_i ∈ [1 − ρ, 1 + ρ]
    (a link's density off by up to ρ; physically consistent for every s_i). None: no error of that kind."""

    payload: Payload | None = None
    relative: float | None = None


@dataclass(frozen=True)
class Disturbance:
    """Bounds, over a domain and a :class:`ParameterSet`, of the terms the module docstring derives.

    d_bar (n,) [rad/s²]: |d_i| ≤ d_bar_i; delta [1]: ‖W (G − I) W⁻¹‖₂ ≤ delta (< 1 for a
    certificate); weight W (n, n), symmetric positive definite; ``samples`` states × parameter
    sets evaluated and ``margin`` the relative margin added to the searched maxima.
    """

    d_bar: np.ndarray
    delta: float
    weight: np.ndarray
    parameters: ParameterSet
    samples: int = 0
    margin: float = 0.0
