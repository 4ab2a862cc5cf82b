"""Region of attraction of a design: the largest level set of V = ēᵀ P ē inside the domain.

The convex model (and so the certificate) holds while (q, q_d, v, v_d) ∈ Ω. With
the desired signals in the range [qd_lower, qd_upper] × [vd_lower, vd_upper], the
state q = q_d − e stays in Ω's position box [q_lower, q_upper] for every such q_d
when qd_upper − q_upper ≤ e ≤ qd_lower − q_lower (same for ė with the velocity
box); a tube domain also requires |e| ≤ e_max, |ė| ≤ edot_max. This is the error
box [lo, hi] (2n,). The ellipsoid {ēᵀ P ē ≤ c} reaches ē_i = ±√(c (P⁻¹)_ii), so
the largest c that keeps it inside the box is

    c = min_i min(lo_i², hi_i²) / (P⁻¹)_ii        (0 if the box does not contain 0).

V decreases along trajectories that start in the set, so they stay in it and in Ω.
"""

from __future__ import annotations

import numpy as np

from ..errors import InputError

__all__ = ["error_box", "region_of_attraction"]


def error_box(domain, desired_range=None):
    """(lo, hi, source): the error box (2n,) of ē = [e; ė] for which Ω holds.

    ``desired_range``: (qd_lower, qd_upper, vd_lower, vd_upper), each (n,); default:
    the tube's desired range, or for a box domain its center point (stated in ``source``).
    """
    n = domain.n
    if desired_range is not None:
        try:
            qdl, qdu, vdl, vdu = (np.asarray(x, float).reshape(n) for x in desired_range)
        except (ValueError, TypeError):
            raise InputError("desired_range must be (qd_lower, qd_upper, vd_lower, vd_upper), "
                             f"each {n} values") from None
        if np.any(qdl > qdu) or np.any(vdl > vdu):
            raise InputError("desired_range: need qd_lower <= qd_upper and vd_lower <= vd_upper")
        source = "given desired range"
    elif domain.is_tube:
        qdl, qdu, vdl, vdu = domain.qd_lower, domain.qd_upper, domain.vd_lower, domain.vd_upper
        source = "tube's desired range"
    else:
        qdl = qdu = 0.5 * (domain.q_lower + domain.q_upper)
        vdl = vdu = 0.5 * (domain.v_lower + domain.v_upper)
        source = "center of the box (no desired range given)"
    lo = np.concatenate([qdu - domain.q_upper, vdu - domain.v_upper])
    hi = np.concatenate([qdl - domain.q_lower, vdl - domain.v_lower])
    if domain.is_tube:
        lo = np.maximum(lo, -np.concatenate([domain.e_max, domain.edot_max]))
        hi = np.minimum(hi, np.concatenate([domain.e_max, domain.edot_max]))
    return lo, hi, source


def region_of_attraction(P, domain, desired_range=None, e0=None) -> dict:
    """The largest level c with {ēᵀ P ē ≤ c} inside the error box, and whether e0 is inside.

    Returns a JSON-ready dict: level, reach (2n,) = √(c (P⁻¹)_ii), box_lower, box_upper,
    source, e0_level = e0ᵀ P e0 (or None), e0_inside (bool or None).
    """
    P = np.asarray(P, float)
    if not np.all(np.isfinite(P)):
        return {"level": None, "e0_inside": None, "e0_level": None, "source": "no certificate"}
    lo, hi, source = error_box(domain, desired_range)
    Pinv_diag = np.diag(np.linalg.inv(P))
    if np.any(lo > 0) or np.any(hi < 0) or np.any(Pinv_diag <= 0):
        c = 0.0
    else:
        c = float(np.min(np.minimum(lo ** 2, hi ** 2) / Pinv_diag))
    res = {"level": c, "reach": np.sqrt(c * Pinv_diag).tolist(), "box_lower": lo.tolist(),
           "box_upper": hi.tolist(), "source": source, "e0_level": None, "e0_inside": None}
    if e0 is not None:
        e0 = np.asarray(e0, float)
        lev = float(e0 @ P @ e0)
        res["e0_level"] = lev
        res["e0_inside"] = bool(lev <= c)
    return res
