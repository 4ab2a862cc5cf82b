"""An independent multistart search for entries of −N1, −N2 beyond given sector bounds (issue 16).

Shares no code with ctpdc.embedding: the entries come from ``Robot.nonlinear_effects_derivatives``
(Pinocchio's RNEA derivatives, damping included), the starts from numpy's default_rng, and the
local searches are scipy's L-BFGS-B with its own finite-difference gradient, over the full
(q, v) box of the bounds' domain. Used by tests/test_bounds.py and ``benchmarks/bounds.py --independent``.
"""

import numpy as np
from scipy.optimize import minimize


def beyond(robot, bounds, *, starts: int = 5, maxiter: int = 60, seed: int = 12345):
    """(largest excess beyond [lower, upper] as a fraction of the span (≤ 0: none found), its entry name,
    the number of entries with some value found beyond, local searches run)."""
    ql, qh, vl, vh = bounds.domain.state_box()
    lo, hi = np.concatenate([ql, vl]), np.concatenate([qh, vh])
    n = robot.n
    rng = np.random.default_rng(seed)
    worst, where, count, runs = -np.inf, None, 0, 0
    for k, (m, i, j) in enumerate(bounds.entries):
        span = bounds.upper[k] - bounds.lower[k]
        hit = False
        for sign in (1.0, -1.0):     # maximize sign·z
            def f(x, m=m, i=i, j=j, sign=sign):
                dq, dv = robot.nonlinear_effects_derivatives(x[:n], x[n:])
                return -sign * -(dq if m == 0 else dv)[i, j]
            for _ in range(starts):
                x0 = lo + rng.random(len(lo)) * (hi - lo)
                res = minimize(f, x0, method="L-BFGS-B", bounds=list(zip(lo, hi)), options={"maxiter": maxiter})
                runs += 1
                z = -res.fun * sign
                ex = (z - bounds.upper[k]) / span if sign > 0 else (bounds.lower[k] - z) / span
                if ex > worst:
                    worst, where = ex, bounds.names[k]
                hit = hit or ex > 0
        count += hit
    return float(worst), where, count, runs
