"""The inner loop of the scheduled controller: how the outer-loop signal u enters τ.

Both laws take the nonlinear terms at the desired state, N_d = N(q_d, v_d) (with the
model's viscous damping D v_d), and the mass matrix at the measured q; they differ only in
the units of u = F(θ) ē (ē = [q_d − q; v_d − v], DESIGN.md §3, §9):

- ``"torque"`` (the paper's eq. 6, :class:`TorqueLaw`): τ = M(q) a_d − u + N_d, u in N·m|N;
  the error system is M(q) ë = u − (N(q_d, v_d) − N(q, v)).
- ``"acceleration"`` (:class:`AccelerationLaw`): τ = M(q)(a_d − u) + N_d, u in rad/s²|m/s²;
  the error system is ë = u − M(q)⁻¹(N(q_d, v_d) − N(q, v)).

This module owns that one formula per law, and :func:`inner_law` (the name → law lookup).
A design's certificate holds for the law it was made for (``Design.law``), and
:class:`~ctpdc.control.PDCComputedTorque` runs that law and refuses another. A new law is a
new class here with one method.
"""

from __future__ import annotations

import numpy as np

from ..errors import InputError

__all__ = ["InnerLaw", "TorqueLaw", "AccelerationLaw", "LAWS", "inner_law"]


class InnerLaw:
    """How u enters τ: :meth:`torque` writes τ (n,) from M (n, n), a_d, u, N_d (n,) into ``out``."""

    name = "law"

    def torque(self, M: np.ndarray, a_d: np.ndarray, u: np.ndarray, N_d: np.ndarray,
               out: np.ndarray) -> np.ndarray:  # pragma: no cover - interface
        raise NotImplementedError


class TorqueLaw(InnerLaw):
    """The paper's law: τ = M(q) a_d − u + N(q_d, v_d); u a torque [N·m|N]."""

    name = "torque"

    def torque(self, M, a_d, u, N_d, out):
        np.dot(M, a_d, out=out)
        out += N_d
        out -= u
        return out


class AccelerationLaw(InnerLaw):
    """τ = M(q)(a_d − u) + N(q_d, v_d); u an acceleration [rad/s²|m/s²] (DESIGN.md §9)."""

    name = "acceleration"

    def torque(self, M, a_d, u, N_d, out):
        np.dot(M, np.subtract(a_d, u), out=out)
        out += N_d
        return out


#: The laws by name.
LAWS = {law.name: law for law in (TorqueLaw(), AccelerationLaw())}


def inner_law(law) -> InnerLaw:
    """The :class:`InnerLaw` for a name in :data:`LAWS` (or an InnerLaw itself)."""
    if isinstance(law, InnerLaw):
        return law
    try:
        return LAWS[law]
    except (KeyError, TypeError):
        raise InputError(f"law must be one of {', '.join(map(repr, LAWS))}, got {law!r}") from None
