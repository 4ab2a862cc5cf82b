"""The worst values and violation counts of a batch, proved by Cholesky tests.

For a loop with H = He(P D (A + B F)) (B, 2n, 2n) at B states and P = L Lᵀ, the
normalized matrices Ĥ = L⁻¹ H L⁻ᵀ have λ_max(Ĥ) = μ = max over ē of ēᵀHē / ēᵀPē, and by
Sylvester's law of inertia

    λ_max(H + cP) > 0   exactly when   μ > −c,

so the states violating V̇ ≤ −2αV (c = 2α) or V̇ < 0 (c = 0) are counted by Cholesky tests
of −cI − Ĥ, without eigenvalues. This module owns :func:`extremes`, which turns one loop's
Ĥ into its two checks (:class:`Worst`: the largest λ_max(H + cP), where, how many states
violate) and its largest μ (the smallest certified rates −μ/2), on top of
:func:`ctpdc._spectra.largest` (eigenvalues only at the states its proofs cannot place
below the running maximum; exact to rounding).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .._spectra import Dense, largest

__all__ = ["Worst", "Extremes", "extremes"]


class Worst(NamedTuple):
    """One condition over a batch: the largest λ_max(H + cP), the index of its state, and the
    number of states with λ_max(H + cP) > 0."""

    value: float
    index: int
    violations: int


class Extremes(NamedTuple):
    """The checks of one loop over a batch.

    decay : :class:`Worst` of λ_max(H + 2αP) (the claimed condition V̇ ≤ −2αV)
    plain : :class:`Worst` of λ_max(H) (V̇ < 0)
    mu : (keep,) the largest μ = λ_max(Ĥ), descending; top : (keep,) their state indices
    """

    decay: Worst
    plain: Worst
    mu: np.ndarray
    top: np.ndarray


def extremes(Hh, keep: int, alpha: float, L: np.ndarray) -> Extremes:
    """The :class:`Extremes` of one loop from its Ĥ = L⁻¹ H L⁻ᵀ, a stack of
    :mod:`ctpdc._spectra` (:class:`~ctpdc._spectra.Dense`, :class:`~ctpdc._spectra.LowRank`)
    or an array (B, 2n, 2n); ``alpha`` [1/s] the claimed decay rate, ``L`` (2n, 2n) the
    Cholesky factor of P (λ_max(H + cP) is read back from μ's state through it)."""
    if isinstance(Hh, np.ndarray):
        Hh = Dense(Hh)
    a2 = 2.0 * alpha
    mu, top = largest(Hh, keep)

    def worst(shift, among):
        """largest(…, 1) over the states ``among`` (all when empty), seeded with ``top``."""
        if len(among) == 0:
            return largest(Hh, 1, shift, L, first=top)
        v, i = largest(Hh.subset(among), 1, shift, L, first=np.flatnonzero(np.isin(among, top)))
        return v, among[i]

    if mu[0] < -a2:  # no violation in the batch
        bad = bad_p = np.empty(0, int)
    else:  # λ_max(H + 2αP) > 0 exactly where μ > −2α: its maximum is among those states
        eye = np.eye(Hh.d)
        bad = np.flatnonzero(~Hh.below(-a2 * eye))
        bad_p = bad if a2 == 0.0 else bad[~Hh.below(0.0 * eye, bad)]
    lam_d, i_d = worst(a2, bad)
    lam_p, i_p = (lam_d, i_d) if a2 == 0.0 else worst(0.0, bad_p)
    return Extremes(Worst(float(lam_d[0]), int(i_d[0]), len(bad)),
                    Worst(float(lam_p[0]), int(i_p[0]), len(bad_p)), mu, top)
