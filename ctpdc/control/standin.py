"""Stand-in PDC designs: gains that cancel the scheduled nonlinearity (no LMI, no certificate).

This module owns :class:`StandInDesign` and :func:`cancelling_design`, used by tests,
benchmarks and fallbacks where a design of the right shape is needed without solving
LMIs: F(θ) = F_lin − [A(θ)]_{bottom rows}, so A(θ) + B F(θ) = A0 + B F_lin over the
model's box (sign convention e = q_d − q, u = F ē, shared/DESIGN.md §2).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..embedding.convex import ConvexModel
from ..embedding.domain import Domain
from ..errors import InputError
from .computed_torque import check_gain, error_system

__all__ = ["StandInDesign", "cancelling_design"]


@dataclass(frozen=True, eq=False)
class StandInDesign:
    """A PDC design that cancels the scheduled nonlinearity (no LMI; for tests, benchmarks, fallbacks).

    Gains F(θ) = F_lin − [A(θ)]_{bottom rows}, so that A(θ) + B F(θ) = A0 + B F_lin for every
    θ inside the model's box: the error system becomes M(q) ë = F_lin ē. Fields follow
    the design contract (:func:`ctpdc.scheduling.controller_spec`): ``gain_kind``, ``F``,
    ``model``, ``P`` (solution of the Lyapunov equation of A0 + B F_lin, a certificate of the
    nominal ë = F_lin ē only), ``domain``; and ``F_lin`` (n, 2n), ``note``.
    """

    gain_kind: str
    F: np.ndarray
    model: ConvexModel
    P: np.ndarray
    domain: Domain
    F_lin: np.ndarray | None
    note: str = ("stand-in design (exact cancellation of the scheduled entries, no LMI, "
                 "no certificate with M(q)^-1)")


def cancelling_design(robot, domain, F_lin, *, kind: str = "affine", margin: float = 0.1,
                      samples: int = 4000, seed: int = 0) -> StandInDesign:
    """Build a :class:`StandInDesign` for ``robot`` over ``domain`` (a Domain).

    The convex model schedules every entry of −N1, −N2 that varies over the domain's
    state box (ranges of ∂N/∂q, ∂N/∂v sampled at ``samples`` seeded states, widened by
    ``margin`` × span on each side). ``F_lin`` (n, 2n) with A0 + B F_lin Hurwitz;
    ``kind`` "affine" or "vertex" (vertex needs p ≤ 12 here).
    """
    from scipy.linalg import solve_continuous_lyapunov

    n = robot.n
    F_lin = check_gain(F_lin, n, "F_lin")
    A0, B = error_system(n)
    if not np.all(np.linalg.eigvals(A0 + B @ F_lin).real < 0):
        raise InputError("cancelling_design: A0 + B F_lin must be Hurwitz")
    rng = np.random.default_rng(seed)
    ql, qh, vl, vh = domain.state_box()
    Q = rng.uniform(ql, qh, (samples, n))
    V = rng.uniform(vl, vh, (samples, n))
    J = np.empty((samples, 2, n, n))
    for k in range(samples):
        J[k, 0], J[k, 1] = robot.nonlinear_effects_derivatives(Q[k], V[k])
    Z = -J                                   # entries of −N1, −N2
    zmin, zmax = Z.min(0), Z.max(0)
    scale = 1.0 + np.abs(Z).max()
    varies = (zmax - zmin) > 1e-9 * scale
    entries = np.argwhere(varies)            # (p, 3): matrix, row, col
    span = zmax - zmin
    lo = (zmin - margin * span)[varies]
    hi = (zmax + margin * span)[varies]
    const = np.where(varies, 0.0, Z[0])
    model = ConvexModel.from_entries(n, entries, lo, hi, constants=const)
    p = model.p
    # bottom rows of A(θ) = A_c + Σ θ_k G_k are affine in θ
    Abot_c = model.A_const[n:]
    Gbot = model.G[:, n:]
    if kind == "affine":
        F = np.concatenate([(F_lin - Abot_c)[None], -Gbot], axis=0)
    elif kind == "vertex":
        if p > 12:
            raise InputError(f"cancelling_design: vertex form with p = {p} parameters is too large here; "
                             "use kind='affine'")
        th = model.vertex_parameters()
        F = F_lin[None] - (Abot_c[None] + np.tensordot(th, Gbot, axes=1))
    else:
        raise InputError(f"cancelling_design: kind must be 'affine' or 'vertex', got {kind!r}")
    Acl = A0 + B @ F_lin
    P = solve_continuous_lyapunov(Acl.T, -np.eye(2 * n))
    P = 0.5 * (P + P.T)
    return StandInDesign(kind, F, model, P, domain, F_lin)
