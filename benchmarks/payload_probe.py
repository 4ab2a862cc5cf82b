"""What limits a payload certificate: a sampled necessary condition (issue #18).

The certificate of a payload design (README, "With uncertain inertial parameters") is one quadratic
V = ēᵀX⁻¹ē for the true loop of the acceleration law with the nominal model,

    d/dt ē = [ė; G (A_v(θ) + F) ē] + [0; d],   G = M_t(q)⁻¹ M0(q),   d = M_t⁻¹(ΔM a_d + ΔN),

with V̇ ≤ −2α(V − V∞), V∞ ≤ 1, the ellipsoid {V ≤ 1} inside the domain's error box, every frozen
mode of the nominal loop in the disk |λ| < speed · rate and cond(X) ≤ condition. ctpdc poses it over
the θ box with G − I in a norm ball ‖W(G − I)W⁻¹‖ ≤ δ (``ctpdc.embedding.payload``).

This probe poses the same conditions only at S sampled states of the tube around the config's
trajectory (a quarter of them at corners of the unit cube of domain_states), with payload masses
{0, m/2, m} at the flange (``--heaviest``: m alone, the condition a V that may depend on m must meet
at m), and with everything *exact* at those states: θ (a 3-node rule), G and d
(d̄: the largest |d_i| over the samples and the a_d box, exact in a_d). It has fewer constraints
than any certificate over the box, so **infeasible here means no such certificate exists** with
these settings (for the ``--gain free`` variant: whatever the gain schedule, one gain per sampled
state shared by its masses). Feasible here is only a necessary condition. ``--g-box`` replaces the
exact G by random corners of the box over its entries (what a polytope on G's entries would have
to cover). ``--ball`` replaces it by the design's own representation, the norm ball
‖W(G − I)W⁻¹‖ ≤ δ (W fitted as ``ctpdc.embedding.payload.disturbance_bounds(weight="fit")`` fits it
on the tube; δ the largest over the samples, or ``--delta``), posed by the design's Petersen LMI
at each sampled state (ẋ = C A_cl x + B L Δ R S_v A_cl x + B d with G − I = Γ_c + L Δ R, here
Γ_c = 0, C = I): infeasible there means no payload design of ctpdc's kind exists with these
settings and that δ, however its θ box or its solver behaves.

    python benchmarks/payload_probe.py 0.5                 # feasible
    python benchmarks/payload_probe.py 3                   # infeasible: the ellipsoid cannot fit |ė| ≤ 0.5
    python benchmarks/payload_probe.py 3 --edot-max 2      # feasible
    python benchmarks/payload_probe.py 3 --alpha 30 --condition 1e6   # feasible (neither alone is)
    python benchmarks/payload_probe.py 3 --gain free       # infeasible (any schedule)
    python benchmarks/payload_probe.py 3 --edot-max 2 --g-box   # infeasible
    python benchmarks/payload_probe.py 3 --heaviest        # 3 kg alone (no range)
    python benchmarks/payload_probe.py 1.5 --alpha 30 --condition 1e6 --ball --delta 0.612   # feasible
    python benchmarks/payload_probe.py 3 --alpha 30 --condition 1e6 --ball   # infeasible (exact G: feasible)
    python benchmarks/payload_probe.py 2 --alpha 30 --condition 1e6 --ball --gain free --solver SCS   # infeasible
    python benchmarks/payload_probe.py 3 --alpha 30 --condition 1e6 --force   # feasible, |e| <= ~1 mrad
    python benchmarks/payload_probe.py 3 --alpha 30 --condition 1e6 --ball --model 1   # feasible (samples' δ, d̄)
    python benchmarks/payload_probe.py 3 --alpha 30 --condition 1e6 --ball --model 1 --delta 0.5851 \
        --dbar 9.39 6.24 12.64 13.81 35.24 31.64 30.2   # infeasible: the 0–3 kg design's own δ and d̄
    python benchmarks/payload_probe.py 3 --alpha 30 --condition 1e6 --ball --model 1 --delta 0.4708 \
        --dbar 2.155 2.386 3.229 10.17 28.68 15.09 25.49   # feasible: the path design's (configs/panda_payload.toml)

The probe's states are the tube's (its box included); the path design's δ and d̄ are bounded on the path
(README, "On the trajectory itself"), which is why that design certifies where the tube's does not.

``--model KG``: the law's model carries KG kg at the flange (the design option payload_model), so G = M_t⁻¹M_c
and d = M_t⁻¹((M_t − M_c) a_d + N_t − N_c), the error m − KG of either sign.

``--force`` poses the payload as what it is, a force at its point: with J (3, n) the point's translational
Jacobian (world frame), ΔM = m JᵀJ and ΔM a_d + ΔN = m Jᵀ c, c = J a_d + J̇ v − g, so the true loop is
ë = z − M0⁻¹Jᵀ F with F = m ŷ, ŷ = J ë − c: a scalar m ∈ [0, m̄] on a 3-vector channel, and the disturbance
c (|c_i| ≤ c̄_i over the samples and the a_d box) inside that channel. Solving the loop (ŷ = J z − Λ0⁻¹F − c,
Λ0⁻¹ = J M0⁻¹Jᵀ) and the S-procedure Fᵀ Λ (m̄ ŷ − F) ≥ 0 (any Λ ⪰ 0; Y = Λ⁻¹) give at each state the LMI
[[He(Z) + 2αX, −B M0⁻¹Jᵀ Y + (m̄/2) Zᵀ S_vᵀ Jᵀ, 0], [*, −Y − (m̄/2) He(Λ0⁻¹ Y), −(m̄/2) C̄], [*, *, −diag ν]] ⪯ 0,
exact in q at the samples. It is not a design: J(q), M0⁻¹Jᵀ and Λ0⁻¹ vary over the tube by more than their
size (‖J − J_c‖ up to 2.2 ‖J_c‖), and their box's corners make it infeasible (at a quarter of the config's
amplitude too), so a certificate over the domain needs another cover of them.

LMIs in cvxpy with Clarabel (``--solver SCS``: SCS), in the scaled state ẽ = T⁻¹ē, T = diag(I, ωI) (X = T X̃ T); the
solver's verdict is printed as Clarabel gives it (an 'infeasible' of reduced accuracy says so).
"""

from __future__ import annotations

import argparse
import math
import time

import cvxpy as cp
import numpy as np
import pinocchio as pin

from ctpdc.dynamics import dynamics_of
from ctpdc.embedding import Domain
from ctpdc.embedding.acceleration import acceleration_matrices, domain_states
from ctpdc.scenario import load_scenario

OMEGA = 10.0     # state scaling ė ~ ω e
MARGIN = 1e-7    # strictness of the LMIs (scaled units)


def sampled_loops(args):
    """(A (S, 2n, 2n) nominal loops, G (S, P, n, n), d̄ (n,), n) at the sampled states and masses."""
    sc = load_scenario(config=args.config)
    robot = sc.robot
    n = robot.n
    freq = np.asarray(sc.trajectory.frequency, float)
    t = np.linspace(0.0, 2 * math.pi / float(freq[freq > 0].min()), 2001)
    q, v, a = sc.trajectory.evaluate(t)
    dom = Domain.from_robot(robot).tube(q, v, args.e_max, args.edot_max, a=a)
    rng = np.random.default_rng(args.seed)
    U = rng.random((args.states, 4 * n))
    U[: args.states // 4] = np.round(U[: args.states // 4])
    Q, V, Qd, Vd = domain_states(dom, U)
    law = robot.with_payload(args.model, (0.0, 0.0, 0.0), None) if args.model else robot   # the law's model
    th = acceleration_matrices(law, Q, V, Qd, Vd, 3)                # M_c⁻¹N1, M_c⁻¹N2 (S, 2, n, n)
    A = np.zeros((args.states, 2 * n, 2 * n))
    A[:, :n, n:] = np.eye(n)
    A[:, n:, :n], A[:, n:, n:] = -th[:, 0], -th[:, 1]
    heavy = robot.with_payload(args.mass, (0.0, 0.0, 0.0), None)
    M0, Mh = dynamics_of(robot).mass(Q), dynamics_of(heavy).mass(Q)
    amax = np.maximum(np.abs(dom.ad_lower), np.abs(dom.ad_upper))
    fractions = np.linspace(0.0, 1.0, 3) if not args.heaviest else np.ones(1)
    G = np.empty((args.states, len(fractions), n, n))
    dbar = np.zeros(n)
    z = np.zeros(n)
    fc = (args.model or 0.0) / args.mass                # the law's model: M_c = M0 + fc (Mh − M0)
    for s in range(args.states):
        dN = pin.rnea(heavy.model, heavy.data, Q[s], V[s], z) - pin.rnea(robot.model, robot.data, Q[s], V[s], z)
        Mc = M0[s] + fc * (Mh[s] - M0[s])
        for j, f in enumerate(fractions):       # M_t and ΔN are affine in the mass
            Mt = M0[s] + f * (Mh[s] - M0[s])
            G[s, j] = np.linalg.solve(Mt, Mc)
            dbar = np.maximum(dbar, np.abs(np.linalg.solve(Mt, (f - fc) * dN))
                              + np.abs(np.linalg.solve(Mt, (f - fc) * (Mh[s] - M0[s]))) @ amax)
    if args.dbar is not None:
        if len(args.dbar) != n:
            raise SystemExit(f"--dbar: give {n} values, got {len(args.dbar)}")
        dbar = np.asarray(args.dbar, float)
    if args.force:
        return A, G, dbar, n, _force(robot, dom, args, Q, V, M0)
    if args.ball:
        return A, G, dbar, n, _ball(law, dom, args, G)
    if args.g_box:
        lo, hi = G.min(axis=(0, 1)), G.max(axis=(0, 1))
        print(f"G entry box: largest off-diagonal span {np.max((hi - lo) - np.diag(np.diag(hi - lo))):.3g}")
        pick = np.random.default_rng(args.seed + 1).random(G.shape) < 0.5
        G = np.where(pick, lo, hi)
    return A, G, dbar, n, None


def _ball(robot, dom, args, G):
    """(Γ_c, L, R) of the design's ball ‖W(G − I)W⁻¹‖ ≤ δ written as G − I = Γ_c + L Δ R, ‖Δ‖ ≤ 1 (Γ_c = 0,
    L = δ W⁻¹, R = W), W fitted as the design fits it (``fit_weight`` on the tube's state box, payload 0..m
    at the flange); δ the largest over the probe's samples, or ``--delta`` (e.g. a design's, with its margin)."""
    from ctpdc.embedding.payload import ParameterSet, Payload, fit_weight

    W = fit_weight(robot, dom, ParameterSet(Payload(robot.flange, 0.0, args.mass, model_mass=args.model or 0.0)),
                   seed=args.seed)[0]
    Wi = np.linalg.inv(W)
    n = G.shape[-1]
    sampled = float(np.linalg.norm(W @ (G - np.eye(n)) @ Wi, 2, axis=(-2, -1)).max())
    delta = sampled if args.delta is None else args.delta
    print(f"ball: δ = {delta:.4f} (largest over the probe's samples {sampled:.4f})")
    return np.zeros((n, n)), delta * Wi, W


def _force(robot, dom, args, Q, V, M0):
    """("force", J (S, 3, n), M0⁻¹Jᵀ (S, n, 3), Λ0⁻¹ (S, 3, 3), c̄ (3,)) at the sampled states (module docstring)."""
    model, data = robot.model, robot.data
    fid = model.getFrameId(robot.flange)
    g = model.gravity.linear.copy()
    amax = np.maximum(np.abs(dom.ad_lower), np.abs(dom.ad_upper))
    J = np.array([pin.computeFrameJacobian(model, data, q, fid, pin.LOCAL_WORLD_ALIGNED)[:3] for q in Q])
    cbar = np.zeros(3)
    for q, v, Js in zip(Q, V, J):
        pin.forwardKinematics(model, data, q, v, np.zeros(robot.n))
        drift = pin.getFrameClassicalAcceleration(model, data, fid, pin.LOCAL_WORLD_ALIGNED).linear - g
        cbar = np.maximum(cbar, np.abs(drift) + np.abs(Js) @ amax)
    Bf = np.linalg.solve(M0, np.swapaxes(J, 1, 2))
    print(f"force: c̄ = {np.round(cbar, 2)} m/s²")
    return "force", J, Bf, J @ Bf, cbar


def probe(args):
    A, G, dbar, n, ball = sampled_loops(args)
    S, P = G.shape[:2]
    n2 = 2 * n
    T = np.r_[np.ones(n), np.full(n, OMEGA)]

    def scaled(M):                                 # T⁻¹ M T
        return M * T[None, :] / T[:, None]

    X = cp.Variable((n2, n2), symmetric=True)
    Ks = [cp.Variable((n, n2)) for _ in range(S if args.gain == "free" else 1)]
    nu = cp.Variable(n)
    tc = cp.Variable()
    r, alpha = args.speed * args.rate, args.alpha
    Bs = np.vstack([np.zeros((n, n)), np.eye(n) / OMEGA])      # T⁻¹ B
    D = Bs @ np.diag(dbar)
    cons = []
    force = ball is not None and isinstance(ball[0], str)
    if force:
        _, Jf, Bff, Lif, cbar = ball
        ball = None
        Y = cp.Variable((3, 3), symmetric=True)
        nu = cp.Variable(3)
        SvT = OMEGA * np.hstack([np.zeros((n, n)), np.eye(n)])                     # S_v T (scaled)
        Cb = np.diag(cbar)
        cons.append(Y >> 0)
    if ball is not None:   # Γ = Γ_c + L Δ R: ẋ = C A_cl x + B L Δ R S_v A_cl x + B d, C = I + B Γ_c S_v
        Gc, Lb, Rb = ball
        eps = cp.Variable(S)
        Cm = np.eye(n2)
        Cm[n:, n:] += Gc
        BWWB = Bs @ Lb @ Lb.T @ Bs.T
        WS = OMEGA * Rb @ np.hstack([np.zeros((n, n)), np.eye(n)])                 # R S_v T (scaled)
    for s in range(S):
        K = Ks[s if args.gain == "free" else 0]
        Z = scaled(A[s]) @ X + Bs @ K
        cons.append(cp.bmat([[-r * X, Z], [Z.T, -r * X]]) << -MARGIN * np.eye(2 * n2))     # the disk, nominal
        if force:                                  # every m in [0, m̄] at once, through the force channel
            xf = -Bs @ Bff[s] @ Y + (args.mass / 2) * Z.T @ SvT.T @ Jf[s].T
            ff = -Y - (args.mass / 2) * (Lif[s] @ Y + Y @ Lif[s])
            L = cp.bmat([[Z + Z.T + 2 * alpha * X, xf, np.zeros((n2, 3))], [xf.T, ff, -(args.mass / 2) * Cb],
                         [np.zeros((3, n2)), -(args.mass / 2) * Cb, -cp.diag(nu)]])
            cons.append(L << -MARGIN * np.eye(n2 + 6))
            continue
        if ball is not None:                       # the design's LMI at this state, every mass in the ball
            CZ = Cm @ Z
            mid = WS @ Z
            L = cp.bmat([[CZ + CZ.T + 2 * alpha * X + eps[s] * BWWB, mid.T, D],
                         [mid, -eps[s] * np.eye(n), np.zeros((n, n))],
                         [D.T, np.zeros((n, n)), -cp.diag(nu)]])
            cons.append(L << -MARGIN * np.eye(n2 + 2 * n))
            continue
        for j in range(P):
            At = A[s].copy()
            At[n:] = G[s, j] @ A[s][n:]
            Zt = scaled(At) @ X + (Bs @ G[s, j]) @ K
            L = cp.bmat([[Zt + Zt.T + 2 * alpha * X, D], [D.T, -cp.diag(nu)]])
            cons.append(L << -MARGIN * np.eye(n2 + n))                                       # V̇ ≤ −2α(V − V∞)
    b = np.r_[np.full(n, args.e_max), np.full(n, args.edot_max)]
    cons += [cp.sum(nu) <= 2 * alpha, nu >= 0,                                               # V∞ ≤ 1
             cp.diag(X) <= b ** 2 / T ** 2,                                                  # {V ≤ 1} in the box
             X >> (tc / args.condition) * np.diag(T ** -2.0), X << tc * np.diag(T ** -2.0)]
    prob = cp.Problem(cp.Minimize(cp.sum(cp.multiply(cp.diag(X)[:n], 1.0 / b[:n] ** 2))), cons)
    t0 = time.perf_counter()
    try:
        prob.solve(solver=args.solver)
        status = prob.status
    except cp.error.SolverError as exc:
        status = f"solver error ({exc})"
    print(f"{args.mass:g} kg, |e| <= {args.e_max:g}, |ė| <= {args.edot_max:g}, gain {args.gain}"
          f"{', G entry box' if args.g_box else ''}{', the ball' if args.ball else ''}{', force' if force else ''}, α = {alpha:g}, disk {r:g} 1/s, cond <= {args.condition:g}, "
          + (f"{S} states, every mass in [0, {args.mass:g}] kg" if force else f"{S} states x {P} masses: d̄ = {np.round(dbar, 2)} rad/s²"))
    print(f"  {args.solver}: {status} ({time.perf_counter() - t0:.1f} s, {prob.solver_stats.num_iters if prob.solver_stats else '?'} "
          "iterations)")
    if status in ("optimal", "optimal_inaccurate"):
        Xr = T[:, None] * X.value * T[None, :]
        bound = np.sqrt(float(np.sum(nu.value)) / (2 * alpha) * np.diag(Xr))
        print(f"  bound |e| <= {np.round(bound[:n], 4)} rad, |ė| <= {np.round(bound[n:], 3)} rad/s")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("mass", type=float, help="payload range 0..mass [kg] at the flange")
    ap.add_argument("--config", default="panda")
    ap.add_argument("--states", type=int, default=30)
    ap.add_argument("--e-max", type=float, default=0.1)
    ap.add_argument("--edot-max", type=float, default=0.5)
    ap.add_argument("--alpha", type=float, default=3.0)
    ap.add_argument("--speed", type=float, default=0.6)
    ap.add_argument("--rate", type=float, default=1000.0)
    ap.add_argument("--condition", type=float, default=1e4)
    ap.add_argument("--gain", choices=["constant", "free"], default="constant")
    ap.add_argument("--g-box", action="store_true")
    ap.add_argument("--heaviest", action="store_true",
                    help="the mass m alone (no range): what a Lyapunov function depending on m would face at m")
    ap.add_argument("--ball", action="store_true", help="G in the design's norm ball (module docstring)")
    ap.add_argument("--delta", type=float, default=None, help="the ball's radius (default: the samples' largest)")
    ap.add_argument("--force", action="store_true", help="the payload as a force at its point (module docstring)")
    ap.add_argument("--model", type=float, default=None,
                    help="the law's model carries this payload [kg] (a design's payload_model); G = M_t⁻¹M_c")
    ap.add_argument("--dbar", type=float, nargs="+", default=None, help="d̄ (n values, e.g. a design's) [rad/s²]")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--solver", choices=["CLARABEL", "SCS"], default="CLARABEL")
    args = ap.parse_args()
    if args.force and args.model:
        raise SystemExit("--force poses the bare model's payload (m in [0, m̄]); drop --model")
    probe(args)


if __name__ == "__main__":
    main()
