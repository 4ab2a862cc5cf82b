"""The inner loop of the scheduled controller: how the outer-loop signal u enters τ.

Both laws take the nonlinear terms at the desired state, N_d = N(q_d, v_d) (with the
model's viscous damping D v_d), and the mass matrix at the measured q; they differ only in
the units of u = F(θ) ē (ē = [q_d − q; v_d − v], DESIGN.md §3, §9):

- ``"torque"`` (the paper's eq. 6, :class:`TorqueLaw`): τ = M(q) a_d − u + N_d, u in N·m|N;
  the error system is M(q) ë = u − (N(q_d, v_d) − N(q, v)).
- ``"acceleration"`` (:class:`AccelerationLaw`): τ = M(q)(a_d − u) + N_d, u in rad/s²|m/s²;
  the error system is ë = u − M(q)⁻¹(N(q_d, v_d) − N(q, v)).

This module owns that one formula per law (:meth:`InnerLaw.torque`, and :meth:`InnerLaw.step_torque`,
the same with the model's damping added to N_d, in C with :mod:`ctpdc._kernels`: a controller
step's last piece), and :func:`inner_law` (the name → law lookup).
A design's certificate holds for the law it was made for (``Design.law``), and
:class:`~ctpdc.control.PDCComputedTorque` runs that law and refuses another. A new law is a
new class here with one method.
"""

from __future__ import annotations

import numpy as np

from ..errors import InputError

try:  # the step's inner law in one C call (arithmetic only)
    from .. import _kernels
except ImportError:  # pragma: no cover - built without a C compiler: numpy
    _kernels = None

__all__ = ["InnerLaw", "TorqueLaw", "AccelerationLaw", "LAWS", "inner_law"]


class InnerLaw:
    """How u enters τ: :meth:`torque` writes τ (n,) from M (n, n), a_d, u, N_d (n,) into ``out``."""

    name = "law"
    #: the law's number in :func:`ctpdc._kernels.inner_torque`
    code = -1

    def torque(self, M: np.ndarray, a_d: np.ndarray, u: np.ndarray, N_d: np.ndarray,
               out: np.ndarray) -> np.ndarray:  # pragma: no cover - interface
        raise NotImplementedError

    def step_torque(self, M: np.ndarray, X: np.ndarray, u: np.ndarray, N_d: np.ndarray, damping: np.ndarray,
                    out: np.ndarray) -> np.ndarray:
        """:meth:`torque` with N_d + D v_d for N_d = N(q_d, v_d) without damping (left unchanged), from
        a step's rows X = [q, v, q_d, v_d, a_d] (5n,), damping D (n,), M (n, n) C-contiguous; into ``out``."""
        if _kernels is not None:
            _kernels.inner_torque(M, X, u, N_d, damping, out, self.code)
            return out
        n = len(u)
        return self.torque(M, X[4 * n:], u, N_d + damping * X[3 * n:4 * n], out)


class TorqueLaw(InnerLaw):
    """The paper's law: τ = M(q) a_d − u + N(q_d, v_d); u a torque [N·m|N]."""

    name = "torque"
    code = 0

    def torque(self, M, a_d, u, N_d, out):
        np.dot(M, a_d, out=out)
        out += N_d
        out -= u
        return out


class AccelerationLaw(InnerLaw):
    """τ = M(q)(a_d − u) + N(q_d, v_d); u an acceleration [rad/s²|m/s²] (DESIGN.md §9)."""

    name = "acceleration"
    code = 1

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
