"""Independent numpy re-check of a design's LMIs, in the robot's own units.

Nothing here uses the solver's values of expressions: every LMI is rebuilt from
the returned X (P⁻¹), the gains K = F X and, where the formulation has them, the
certificate multipliers (X3, X4 of the descriptor form, T_k and S_k of the
matrix cube), and its extreme eigenvalue is computed with ``numpy.linalg.eigvalsh``.

With the norm-bounded mass ball the decay LMIs are the Petersen-augmented ones
(:func:`petersen_matrix`), rebuilt from X, the multipliers and ε; λ_max < 0 of those
proves the descriptor LMI for every M(q) in the ball.

Cube multipliers are repaired before use: T_k' = T_k + τ_k I with
τ_k = max(0, −λ_min(T_k ∓ L_k)) satisfies T_k' ⪰ ±L_k exactly, so the test
λ_max(L_c + Σ T_k') < 0 is a rigorous proof of the cube condition whatever the
solver's accuracy on the multiplier LMIs.

:func:`check_rate_region` re-checks what a rate and ``roa`` add (disk, conditioning, error box);
:func:`check_gain_bound` the LMIs of objective 'min_gain' (X ⪰ νW², [[Z, K], [Kᵀ, X]] ⪰ 0) and,
independently of them, the noise power trace(R F(θ) W² F(θ)ᵀ) at vertices or sampled θ.

Every entry of ``lmis`` reports ``max_eigenvalue`` of a matrix that must be
negative (decay conditions: strictly; input-bound conditions, stated as
−L ⪯ 0: non-strictly).

Uncertain inertial parameters (issue #18): :func:`check_ultimate_bound` rebuilds the ultimate-bound
LMI (:func:`ultimate_bound_matrix`, the derivation in :mod:`.lmi`) in robot units from X, the
gains, ν, ε and the cube multipliers T_b (repaired as above), from the design's
:class:`~ctpdc.embedding.payload.Disturbance` (d̄, δ, W), and recomputes V∞ = Σν/(2α) and the bound
√(V∞ (P⁻¹)_ii) per joint from ν and P.
"""

from __future__ import annotations

import math

import numpy as np

from ..embedding.mass import MassBall

__all__ = ["check_certificate", "check_design", "petersen_matrix", "check_rate_region", "ultimate_bound_matrix",
           "check_ultimate_bound", "check_gain_bound"]


def _blk(M):
    n = M.shape[-1]
    E = np.zeros(M.shape[:-2] + (2 * n, 2 * n))
    E[..., :n, :n] = np.eye(n)
    E[..., n:, n:] = M
    return E


def _he(Z):
    return Z + np.swapaxes(Z, -1, -2)


def _lmax(L):
    return np.linalg.eigvalsh(0.5 * (L + np.swapaxes(L, -1, -2)))[..., -1]


def _lmin(L):
    return np.linalg.eigvalsh(0.5 * (L + np.swapaxes(L, -1, -2)))[..., 0]


def _desc(AXBK, E, X1, X3, X4, alpha):
    """He([[X3, X4], [AXBK − E X3, −E X4]]) + 2α diag(X1, 0), batched."""
    N = np.broadcast_shapes(AXBK.shape[:-2], E.shape[:-2])
    n2 = X1.shape[0]
    Z = np.zeros(N + (2 * n2, 2 * n2))
    Z[..., :n2, :n2] = X3
    Z[..., :n2, n2:] = X4
    Z[..., n2:, :n2] = AXBK - E @ X3
    Z[..., n2:, n2:] = -E @ X4
    L = _he(Z)
    L[..., :n2, :n2] += 2 * alpha * X1
    return L


def _desc_reduced(AXBK, M, X1, Y3, Y4, alpha):
    """He([[A0 X1 + B Y3, B Y4], [S_b AXBK − M Y3, −M Y4]]) + 2α diag(X1, 0), batched (size 3n)."""
    n2 = X1.shape[0]
    n = n2 // 2
    N = np.broadcast_shapes(AXBK.shape[:-2], M.shape[:-2])
    Z = np.zeros(N + (n2 + n, n2 + n))
    Z[..., :n, :n2] = X1[n:, :]          # A0 X1: rows 0..n of A0 X1 are the velocity rows of X1
    Z[..., n:n2, :n2] = Y3               # B Y3
    Z[..., n:n2, n2:] = Y4               # B Y4
    Z[..., n2:, :n2] = AXBK[..., n:, :] - M @ Y3
    Z[..., n2:, n2:] = -M @ Y4
    L = _he(Z)
    L[..., :n2, :n2] += 2 * alpha * X1
    return L


def petersen_matrix(L, ball, Y, eps):
    """[[L + ε U Uᵀ, δ Vᵀ], [δ V, −ε I]] in robot units, batched over L (N, d, d) and ε (N,):
    U = −J M0^½ (J: the last n rows, where M multiplies the multipliers), V = M0^½ Y, Y (n, d)
    the multiplier rows M multiplies ([Y3, Y4] reduced; the bottom rows of [X3, X4] full).
    λ_max < 0 proves L(M) ≺ 0 for every M = M0 + M0^½ Δ M0^½, ‖Δ‖₂ ≤ δ (Petersen's lemma:
    He(U Δ V) ⪯ ε U Uᵀ + ε⁻¹ δ² Vᵀ V, then a Schur complement)."""
    L = np.asarray(L, float)
    N, d = L.shape[0], L.shape[-1]
    n = ball.n
    W = ball.sqrt()
    U = np.zeros((d, n))
    U[d - n:] = -W
    V = W @ Y
    eps = np.asarray(eps, float).reshape(-1)
    out = np.zeros((N, d + n, d + n))
    out[:, :d, :d] = L + eps[:, None, None] * (U @ U.T)
    out[:, :d, d:] = ball.delta * V.T
    out[:, d:, :d] = ball.delta * V
    out[:, d:, d:] = -eps[:, None, None] * np.eye(n)
    return out


def check_certificate(*, formulation, inertia, model, mass_model, X, F, multipliers, alpha, mu, e0) -> dict:
    """Recompute every LMI of a design; returns {'lmis': [...], 'worst', 'passed', ...}.

    ``worst`` is the largest eigenvalue over the decay LMIs (must be < 0); ``passed``
    also needs X ≻ 0 and the input-bound conditions (≤ 0). ``mu_checked`` is the
    bound ‖F(θ) ē‖ on {ēᵀ X⁻¹ ē ≤ 1} recomputed exactly at the vertex gains
    (vertex/paper, or cube with p ≤ 12).
    """
    n, p = model.n, model.p
    B = model.B
    X = np.asarray(X, float)
    F = np.asarray(F, float)
    K = F @ X
    out = []
    desc = inertia == "descriptor"
    reduced = desc and "Y3" in multipliers
    X3 = X4 = None
    if desc:
        X3 = np.asarray(multipliers["Y3" if reduced else "X3"], float)
        X4 = np.asarray(multipliers["Y4" if reduced else "X4"], float)
        Mv = None if isinstance(mass_model, MassBall) or formulation == "cube" else mass_model.vertices()
        Ev = (Mv if reduced else _blk(Mv)) if Mv is not None else None

    def dlmi(AXBK, E):
        return _desc_reduced(AXBK, E, X, X3, X4, alpha) if reduced else _desc(AXBK, E, X, X3, X4, alpha)
    ball = desc and isinstance(mass_model, MassBall)
    if ball:
        eps = np.asarray(multipliers["eps"], float).reshape(-1)
        Y = np.concatenate([X3, X4], axis=1) if reduced else np.concatenate([X3[n:], X4[n:]], axis=1)

        def pet(L, e):
            return petersen_matrix(L, mass_model, Y, e)
    if formulation == "vertex":
        Av = model.vertices()
        AXBK = Av @ X + B @ K
        if ball:
            L = dlmi(AXBK, mass_model.M0 if reduced else _blk(mass_model.M0))
            out.append(("decay (vertex, mass ball: Petersen)", L.shape[0], L.shape[-1] + n,
                        float(_lmax(pet(L, eps)).max())))
        elif desc:
            L = dlmi(AXBK[:, None], Ev[None, :])
            out.append(("decay (vertex × mass vertex)", L.shape[0] * L.shape[1], L.shape[-1], float(_lmax(L).max())))
        else:
            L = _he(AXBK) + 2 * alpha * X
            out.append(("decay (vertex)", L.shape[0], L.shape[-1], float(_lmax(L).max())))
    elif formulation == "paper":
        from .lmi import paper_classes
        W, Ac, _ = paper_classes(model)
        Kbar = (W @ K.reshape(K.shape[0], -1)).reshape(-1, *K.shape[1:])
        L = _he(Ac @ X + B @ Kbar) + 2 * alpha * X
        out.append(("decay (paper class)", L.shape[0], L.shape[-1], float(_lmax(L).max())))
        Lv = _he(model.vertices() @ X + B @ K) + 2 * alpha * X
        out.append(("decay (vertex, implied)", Lv.shape[0], Lv.shape[-1], float(_lmax(Lv).max())))
    else:  # cube: K(θ) = K0 + Σ θ_k K_k; δ-coefficients K̂0 = K(center), K̂_k = r_k K_k
        center, radius = model.center_radius()
        Kh0 = K[0] + np.tensordot(center, K[1:], axes=1)
        Khk = radius[:, None, None] * K[1:]
        Ac = model.A(center)
        Gk = radius[:, None, None] * model.G
        if desc:
            Mc = mass_model.center_matrix()  # M0 of the ball, M at the centre of the polytope's box
            Lc = dlmi(Ac @ X + B @ Kh0, Mc if reduced else _blk(Mc))
            n2 = 2 * n
            na = n if reduced else n2
            Lk = []
            if p:
                Z = np.zeros((p, n2 + na, n2 + na))
                Z[:, n2:, :n2] = (Gk @ X + B @ Khk)[:, n:, :] if reduced else Gk @ X + B @ Khk
                Lk.append(_he(Z))
            if not ball and mass_model.r:
                rH = 0.5 * (mass_model.upper - mass_model.lower)[:, None, None] * mass_model.H
                if reduced:
                    Hs = rH
                else:
                    Hs = np.zeros((mass_model.r, n2, n2))
                    Hs[:, n:, n:] = rH  # diag(0, ρ_l H_l)
                Z = np.zeros((mass_model.r, n2 + na, n2 + na))
                Z[:, n2:, :n2] = -Hs @ X3
                Z[:, n2:, n2:] = -Hs @ X4
                Lk.append(_he(Z))
            Lk = np.concatenate(Lk) if Lk else np.zeros((0, n2 + na, n2 + na))
        else:
            Lc = _he(Ac @ X + B @ Kh0) + 2 * alpha * X
            Lk = _he(Gk @ X + B @ Khk)
        d = Lc.shape[-1]
        if len(Lk):
            T = np.asarray(multipliers["T"], float).reshape(len(Lk), d, d)
            raw = np.minimum(_lmin(T - Lk), _lmin(T + Lk))
            tau = np.maximum(0.0, -raw)
            Tsum = (T + tau[:, None, None] * np.eye(d)).sum(axis=0)
            out.append(("cube multiplier T_k ⪰ ±L_k (before repair)", 2 * len(Lk), d, float(-raw.min())))
        else:
            Tsum = np.zeros((d, d))
        if ball:
            out.append(("decay (cube center, repaired multipliers, mass ball: Petersen)", 1, d + n,
                        float(_lmax(pet((Lc + Tsum)[None], eps[:1]))[0])))
        else:
            out.append(("decay (cube center, repaired multipliers)", 1, d, float(_lmax(Lc + Tsum))))
    decay = [o for o in out if o[0].startswith("decay")]
    worst = max(o[3] for o in decay)
    bounds = []
    lam_X = float(np.linalg.eigvalsh(0.5 * (X + X.T))[0])
    bounds.append(("X positive definite (−λ_min)", 1, 2 * n, -lam_X))
    mu_checked = None
    if e0 is not None:
        e0 = np.asarray(e0, float)
        level = float(e0 @ np.linalg.solve(X, e0))
        bounds.append(("initial error in ellipsoid (e0ᵀPe0 − 1)", 1, 2 * n + 1, level - 1.0))
    if mu is not None:
        w, U = np.linalg.eigh(0.5 * (X + X.T))
        Xh = (U * np.sqrt(np.clip(w, 0, None))) @ U.T  # X^{1/2}
        if formulation in ("vertex", "paper"):
            mu_checked = float(np.linalg.norm(F @ Xh, ord=2, axis=(1, 2)).max())
        elif p <= 12:
            Fv = F[0] + np.tensordot(model.vertex_parameters(), F[1:], axes=1)
            mu_checked = float(np.linalg.norm(Fv @ Xh, ord=2, axis=(1, 2)).max())
        if formulation == "cube":
            center, radius = model.center_radius()
            Kh0 = K[0] + np.tensordot(center, K[1:], axes=1)
            Khk = radius[:, None, None] * K[1:]
            m = 2 * n + n
            Nc = np.zeros((m, m))
            Nc[:2 * n, :2 * n] = X
            Nc[2 * n:, :2 * n] = Kh0
            Nc[:2 * n, 2 * n:] = Kh0.T
            Nc[2 * n:, 2 * n:] = mu ** 2 * np.eye(n)
            if p:
                Nk = np.zeros((p, m, m))
                Nk[:, 2 * n:, :2 * n] = Khk
                Nk[:, :2 * n, 2 * n:] = np.swapaxes(Khk, 1, 2)
                S = np.asarray(multipliers["S"], float).reshape(p, m, m)
                raw = np.minimum(_lmin(S - Nk), _lmin(S + Nk))
                sig = np.maximum(0.0, -raw)
                Nc = Nc - (S + sig[:, None, None] * np.eye(m)).sum(axis=0)
            bounds.append(("input bound (cube, repaired multipliers; −λ_min)", 1, m, -float(_lmin(Nc))))
        else:
            bounds.append(("input bound (vertex gains: max‖F_j X^½‖ − μ)", F.shape[0], 3 * n, mu_checked - mu))
    passed = bool(worst < 0 and all(b[3] <= 0 for b in bounds))
    if mu is not None and mu_checked is not None:
        passed = passed and mu_checked <= mu * (1 + 1e-9)
    lmis = [{"name": a, "count": int(b), "size": int(c), "max_eigenvalue": float(v)} for a, b, c, v in out + bounds]
    return {"lmis": lmis, "worst": float(worst), "passed": passed, "mu_checked": mu_checked,
            "lambda_min_X": lam_X}


def check_design(design) -> dict:
    """:func:`check_certificate` for a :class:`~ctpdc.synthesis.Design`."""
    return check_certificate(formulation=design.formulation, inertia=design.inertia, model=design.model,
                             mass_model=design.mass_model, X=design.X, F=design.F,
                             multipliers=design.multipliers, alpha=design.alpha, mu=design.mu, e0=design.e0)


def check_rate_region(*, formulation, model, X, F, multipliers, radius=None, condition=None, error_box=None) -> dict:
    """Re-check the LMIs a rate and a region of attraction add (:mod:`.lmi`), in robot units:
    {'lmis': [...], 'passed', 'cond_X', 'fastest'}.

    - disk |λ| < ``radius`` [1/s]: λ_max of [[−rX, A X + B K], [*, −rX]] at every vertex
      (vertex gains), or for the affine gain λ_max(D_c + Σ U_k') with the cube multipliers
      ``multipliers['U']`` repaired as in :func:`check_certificate` (U_k' = U_k + τ_k I ⪰ ±D_k);
      must be < 0;
    - conditioning: cond(X) − ``condition`` (≤ 0, to a relative 1e-6);
    - ``error_box`` (lo, hi) (2n,): max_i X_ii − b_i², b_i = min(−lo_i, hi_i) (≤ 0).

    ``fastest`` is max |λ(A_i + B F_i)| over the vertices (vertex gains; an independent
    eigenvalue check of the disk), else None. ``radius``/``condition``/``error_box`` None skip
    their checks.
    """
    X = np.asarray(X, float)
    F = np.asarray(F, float)
    K = F @ X
    B = model.B
    out, fastest = [], None
    if radius is not None:
        r = float(radius)

        def disk(M):
            N = M.shape[:-2]
            d = X.shape[0]
            L = np.zeros(N + (2 * d, 2 * d))
            L[..., :d, :d] = -r * X
            L[..., d:, d:] = -r * X
            L[..., :d, d:] = M
            L[..., d:, :d] = np.swapaxes(M, -1, -2)
            return L
        if formulation in ("vertex", "paper"):
            Av = model.vertices()
            out.append(("disk |λ| < speed·rate (vertex)", len(Av), 2 * X.shape[0],
                        float(_lmax(disk(Av @ X + B @ K)).max())))
            fastest = float(np.abs(np.linalg.eigvals(Av + B @ F)).max())
        else:
            center, radius_k = model.center_radius()
            Kh0 = K[0] + np.tensordot(center, K[1:], axes=1)
            Khk = radius_k[:, None, None] * K[1:]
            Dc = disk(model.A(center) @ X + B @ Kh0)
            if model.p:
                Dk = disk(radius_k[:, None, None] * model.G @ X + B @ Khk)
                Dk[:, :X.shape[0], :X.shape[0]] = 0.0
                Dk[:, X.shape[0]:, X.shape[0]:] = 0.0
                d = Dc.shape[-1]
                U = np.asarray(multipliers["U"], float).reshape(model.p, d, d)
                raw = np.minimum(_lmin(U - Dk), _lmin(U + Dk))
                tau = np.maximum(0.0, -raw)
                Dc = Dc + (U + tau[:, None, None] * np.eye(d)).sum(axis=0)
                out.append(("disk cube multiplier U_k ⪰ ±D_k (before repair)", 2 * model.p, d, float(-raw.min())))
            out.append(("disk |λ| < speed·rate (cube center, repaired multipliers)", 1, Dc.shape[-1],
                        float(_lmax(Dc))))
    disk_ok = all(v < 0 for name, _, _, v in out if name.startswith("disk |"))
    bounds = []
    w = np.linalg.eigvalsh(0.5 * (X + X.T))
    cond = float(w[-1] / w[0]) if w[0] > 0 else float("inf")
    if condition is not None:
        bounds.append(("conditioning cond(X) − condition", 1, X.shape[0], cond - float(condition)))
    if error_box is not None:
        lo, hi = (np.asarray(x, float).reshape(-1) for x in error_box)
        half = np.minimum(-lo, hi)
        bounds.append(("ellipsoid in the error box max(X_ii − b_i²)", X.shape[0], 1,
                       float(np.max(np.diag(X) - np.maximum(half, 0.0) ** 2))))
    tol = {"conditioning cond(X) − condition": 1e-6 * float(condition or 1.0)}
    passed = bool(disk_ok and all(v <= tol.get(name, 0.0) for name, _, _, v in bounds))
    lmis = [{"name": a, "count": int(b), "size": int(c), "max_eigenvalue": float(v)} for a, b, c, v in out + bounds]
    return {"lmis": lmis, "passed": passed, "cond_X": cond, "fastest": fastest}


# --------------------------------------------------------------------------------------------
# the ultimate bound under uncertain inertial parameters (issue #18; :func:`.lmi._ultimate_bound`)
# --------------------------------------------------------------------------------------------
def ultimate_bound_matrix(Z, X, alpha, disturbance, eps, nu):
    """The ultimate-bound LMI in robot units, batched over Z = A(θ) X + B K(θ) (N, 2n, 2n) and ε (N,):
    [[He(Z) + 2αX + ε B W⁻¹W⁻ᵀBᵀ, δ (W S_v Z)ᵀ, B D], [δ W S_v Z, −εI, 0], [D Bᵀ, 0, −diag ν]]
    (size 4n), W, δ, D = diag(d̄) from ``disturbance``. λ_max ≤ 0 proves, for the state x = ē of
    ẋ = (Z X⁻¹ + B W⁻¹ΔW S_v Z X⁻¹) x + B d with ‖Δ‖ ≤ δ, |d_i| ≤ d̄_i, that
    V̇ + 2αV ≤ Σ ν_i (d_i/d̄_i)² ≤ Σ ν_i for V = xᵀ X⁻¹ x (:mod:`.lmi`, the derivation)."""
    Z = np.asarray(Z, float)
    N, n2 = Z.shape[0], Z.shape[-1]
    n = n2 // 2
    W = np.asarray(disturbance.weight, float)
    Wi = np.linalg.inv(W)
    eps = np.asarray(eps, float).reshape(-1)
    out = np.zeros((N, 4 * n, 4 * n))
    out[:, :n2, :n2] = _he(Z) + 2 * alpha * X
    out[:, n:n2, n:n2] += eps[:, None, None] * (Wi @ Wi.T)
    mid = float(disturbance.delta) * W @ Z[:, n:, :]       # δ W S_v Z (N, n, 2n)
    out[:, n2:n2 + n, :n2] = mid
    out[:, :n2, n2:n2 + n] = np.swapaxes(mid, 1, 2)
    out[:, n2:n2 + n, n2:n2 + n] = -eps[:, None, None] * np.eye(n)
    D = np.diag(np.asarray(disturbance.d_bar, float))
    out[:, n:n2, n2 + n:] = D
    out[:, n2 + n:, n:n2] = D
    out[:, n2 + n:, n2 + n:] = -np.diag(np.asarray(nu, float))
    return out


def check_ultimate_bound(*, formulation, model, X, F, multipliers, alpha, disturbance, P=None) -> dict:
    """Re-check the ultimate-bound LMIs of a design for uncertain inertial parameters, in robot units:
    {'lmis': [...], 'passed', 'level', 'bound'}.

    Vertex gains: λ_max of :func:`ultimate_bound_matrix` at every vertex with its ε_i; affine gain:
    λ_max(L_c + Σ T_k') at the cube centre with the multipliers ``multipliers['Tb']`` repaired as in
    :func:`check_certificate` (T_k' = T_k + τ_k I ⪰ ±L_k on the first 3n rows, where L_k is not
    zero). Must be ≤ 0 (the bound needs the non-strict inequality). ``level`` V∞ = Σν/(2α) and
    ``bound`` (n,) |e_i| ≤ √(V∞ (P⁻¹)_ii) [rad | m] are recomputed from ν and P (``P`` default X⁻¹):
    V̇ ≤ −2α(V − V∞) on the domain, so {V ≤ V∞} is invariant and every level above it is entered.
    """
    X = np.asarray(X, float)
    F = np.asarray(F, float)
    K = F @ X
    B = model.B
    n = model.n
    eps = np.asarray(multipliers["eps_bound"], float).reshape(-1)
    nu = np.asarray(multipliers["nu"], float).reshape(-1)
    out = []
    if formulation in ("vertex", "paper"):
        Z = model.vertices() @ X + B @ K
        L = ultimate_bound_matrix(Z, X, alpha, disturbance, np.broadcast_to(eps, (len(Z),)), nu)
        out.append(("ultimate bound (vertex)", len(Z), 4 * n, float(_lmax(L).max())))
    else:
        center, radius = model.center_radius()
        Kh0 = K[0] + np.tensordot(center, K[1:], axes=1)
        Lc = ultimate_bound_matrix((model.A(center) @ X + B @ Kh0)[None], X, alpha, disturbance, eps[:1], nu)[0]
        if model.p:
            m = 3 * n
            Zk = radius[:, None, None] * model.G @ X + B @ (radius[:, None, None] * K[1:])
            Lk = np.zeros((model.p, m, m))
            Lk[:, :2 * n, :2 * n] = _he(Zk)
            mid = float(disturbance.delta) * np.asarray(disturbance.weight, float) @ Zk[:, n:, :]
            Lk[:, 2 * n:, :2 * n] = mid
            Lk[:, :2 * n, 2 * n:] = np.swapaxes(mid, 1, 2)
            T = np.asarray(multipliers["Tb"], float).reshape(model.p, m, m)
            raw = np.minimum(_lmin(T - Lk), _lmin(T + Lk))
            tau = np.maximum(0.0, -raw)
            Lc[:m, :m] += (T + tau[:, None, None] * np.eye(m)).sum(axis=0)
            out.append(("ultimate bound cube multiplier T_k ⪰ ±L_k (before repair)", 2 * model.p, m,
                        float(-raw.min())))
        out.append(("ultimate bound (cube center, repaired multipliers)", 1, 4 * n, float(_lmax(Lc))))
    bound_lmis = [v for name, _, _, v in out if not name.endswith("(before repair)")]
    level = float(nu.sum() / (2.0 * alpha)) if alpha > 0 else float("inf")
    Xp = np.linalg.inv(np.asarray(P, float)) if P is not None else X
    diag = np.diag(Xp)[:n]
    bound = np.sqrt(level * np.clip(diag, 0.0, None))
    passed = bool(all(v <= 0 for v in bound_lmis) and np.all(nu >= 0) and np.all(eps > 0) and alpha > 0
                  and np.all(diag > 0) and math.isfinite(level))
    lmis = [{"name": a, "count": int(b), "size": int(c), "max_eigenvalue": float(v)} for a, b, c, v in out]
    return {"lmis": lmis, "passed": passed, "level": level, "bound": bound.tolist()}


def check_gain_bound(*, formulation, model, X, F, multipliers, Z, noise_q, noise_v, states, floor: float = 1.0,
                     worst_case: bool = False, samples: int = 2000, seed: int = 0,
                     directions: int | None = None) -> dict:
    """Re-check objective 'min_gain''s LMIs (:mod:`.lmi`) in robot units: {'lmis', 'passed', 'bound',
    'gain_checked', 'gain_weighted'}. R = ``states.weight``, W = diag(noise_q, noise_v) [rad, rad/s],
    ν = ``floor``, Z = ``Z`` (m, n, n).

    - X ⪰ ν W² (−λ_min(X − ν W²) ≤ 0);
    - mean (default): [[Z_j, K_j], [K_jᵀ, X]] ⪰ 0 for the vertex gains (weights w̄_i, the mean over
      the sampled θ (``states.theta``) of the vertex weights: convexity of ‖·‖²), or the affine gain's
      mean gain and ``directions`` covariance directions (weights 1) and each K̂_k (weight c_k, the
      diagonal bound on the rest; :func:`~ctpdc.synthesis.lmi.gain_moments`, recomputed here);
      then ``bound`` = Σ_j w_j trace(R Z_j)/ν ≥ the mean over the states of E‖R^½ F(θ_s) n‖²
      (noise of covariance W²);
    - ``worst_case``: [[Z, K], [Kᵀ, X]] ⪰ 0 at every vertex gain, or for the affine gain by the
      cube with the multipliers ``multipliers['Sg']`` (p, 3n, 3n) repaired as in
      :func:`check_certificate` (S_k' = S_k + τ_k I ⪰ ±N_k); ``bound`` = trace(R Z)/ν ≥ E‖R^½ F(θ) n‖²
      at every θ of the box.

    ``gain_checked`` is the bounded quantity computed directly from F: the mean over ``states.theta``
    of trace(R F W² Fᵀ), or its max over the vertices (2^p ≤ 4096) or ``samples`` random θ and as
    many random corners (seeded); it must not exceed ``bound``."""
    from .lmi import gain_moments
    X = np.asarray(X, float)
    F = np.asarray(F, float)
    Z = np.asarray(Z, float).reshape(-1, model.n, model.n)
    n = model.n
    R = np.asarray(states.weight, float)
    w2 = np.concatenate([np.broadcast_to(np.asarray(noise_q, float), (n,)),
                         np.broadcast_to(np.asarray(noise_v, float), (n,))]) ** 2
    K = F @ X
    out = [("noise inside the ellipsoid X ⪰ νW² (−λ_min)", 1, 2 * n, -float(_lmin(X - floor * np.diag(w2))))]

    def block(Zm, Km, Xm):
        m = Km.shape[:-2]
        L = np.zeros(m + (3 * n, 3 * n))
        L[..., :n, :n] = Zm
        L[..., :n, n:] = Km
        L[..., n:, :n] = np.swapaxes(Km, -1, -2)
        L[..., n:, n:] = Xm
        return L

    def gains_at(theta):
        if formulation in ("vertex", "paper"):
            return np.tensordot(model.weights(theta), F, axes=1)
        return F[0] + np.tensordot(theta, F[1:], axes=1)

    def noise_power(Fs):  # trace(R F W² Fᵀ) per gain
        return np.einsum("ij,bjk,bik->b", R, Fs * w2, Fs)
    theta = np.asarray(states.theta, float)
    if not worst_case:
        if formulation in ("vertex", "paper"):  # Σ_i w̄_i ‖F_i W‖² ≥ the mean (convexity)
            Kj, wj = K, model.weights(theta).mean(axis=0)
        else:
            center, radius = model.center_radius()
            Kh0 = K[0] + np.tensordot(center, K[1:], axes=1)
            Khk = radius[:, None, None] * K[1:]
            mom = gain_moments(model, theta, directions)
            rest = np.flatnonzero(mom.residual > 0)
            Kj = np.concatenate([(Kh0 + np.tensordot(mom.mean, Khk, axes=1))[None],
                                 np.tensordot(mom.directions.T, Khk, axes=1), Khk[rest]])
            wj = np.concatenate([np.ones(1 + mom.directions.shape[1]), mom.residual[rest]])
        out.append(("gain bound [[Z_j, K_j], [K_jᵀ, X]] (mean over the sampled states; −λ_min)", len(Kj), 3 * n,
                    -float(_lmin(block(Z, Kj, X)).min())))
        bound = float(np.sum(wj * np.einsum("ij,bji->b", R, Z))) / floor
        gain_checked = float(noise_power(gains_at(theta)).mean())
    else:
        if formulation in ("vertex", "paper"):
            out.append(("gain bound [[Z, K_j], [K_jᵀ, X]] (vertex gains; −λ_min)", K.shape[0], 3 * n,
                        -float(_lmin(block(Z[0], K, X)).min())))
            Fs = F
        else:
            center, radius = model.center_radius()
            Nc = block(Z[0], K[0] + np.tensordot(center, K[1:], axes=1), X)
            if model.p:
                Nk = block(np.zeros((model.p, n, n)), radius[:, None, None] * K[1:],
                           np.zeros((model.p, 2 * n, 2 * n)))
                S = np.asarray(multipliers["Sg"], float).reshape(model.p, 3 * n, 3 * n)
                raw = np.minimum(_lmin(S - Nk), _lmin(S + Nk))
                tau = np.maximum(0.0, -raw)
                Nc = Nc - (S + tau[:, None, None] * np.eye(3 * n)).sum(axis=0)
                out.append(("gain bound cube multiplier S_k ⪰ ±N_k (before repair)", 2 * model.p, 3 * n,
                            float(-raw.min())))
            out.append(("gain bound (cube, repaired multipliers; −λ_min)", 1, 3 * n, -float(_lmin(Nc))))
            if 2 ** model.p <= 4096:
                th = model.vertex_parameters()
            else:
                rng = np.random.default_rng([int(seed), 18])
                lo, hi = model.lower, model.upper
                th = np.vstack([rng.uniform(lo, hi, (samples, model.p)),
                                np.where(rng.random((samples, model.p)) < 0.5, lo, hi)])
            Fs = gains_at(th)
        bound = float(np.trace(R @ Z[0])) / floor
        gain_checked = float(noise_power(Fs).max())
    checks = [o for o in out if "before repair" not in o[0]]
    passed = bool(all(v <= 0 for _, _, _, v in checks) and gain_checked <= bound * (1 + 1e-9))
    lmis = [{"name": a, "count": int(b), "size": int(c), "max_eigenvalue": float(v)} for a, b, c, v in out]
    return {"lmis": lmis, "passed": passed, "bound": bound, "gain_checked": gain_checked,
            "gain_weighted": not np.allclose(R, np.eye(n))}
