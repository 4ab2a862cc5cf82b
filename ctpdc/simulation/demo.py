"""The paper's example end to end (shared/DESIGN.md §8): ``run_demo(out_dir)``.

Steps: the RR model checked against its closed form; sector bounds beside the paper's
Table I; the PDC design (vertex, descriptor form with M(q), α = 0.5, μ = 200, ē(0) from
q(0) = [1, 1], v(0) = [4, 4]) and, in the full run, the paper's Theorem 1 as printed
(inertia ignored); verification on the true closed loop; simulation of classical
computed torque (the paper's gain, poles −6 ± 6i, −3 ± 3i) against the proposed law
without noise, with the paper's noise (eq. 18, from 4 s), and with the plant's masses
and inertias scaled by 0.8 and 1.2; plots (paper Figs 3–5, errors and V(ē)); and a
markdown report whose every number comes from the run that wrote it.

Zero-order hold and the control rate: the controller's torque is held for 1/rate s,
while the reference keeps moving, so the error after the transient does not vanish.
For classical CT on this trajectory it is first order in the period: measured here
with the paper's gain, max |e| over t ∈ [5, 10] s is 1.353e-3 rad at 1 kHz, 6.76e-4 rad
at 2 kHz (half), i.e. ≈ 1.35 rad·ms × (1/rate); an independent simulator (closed-form
RR dynamics, scipy DOP853 per hold interval) gives the same values to 1e-11 rad. The
report recomputes this table in the full (non-quick) run.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .._io import atomic_write_text
from .metrics import rms, tracking_metrics
from .noise import PaperNoise
from .plots import plot_errors, plot_torques, plot_tracking
from .simulator import simulate
from .trajectory import paper_trajectory

__all__ = ["DemoResult", "run_demo", "PAPER_TABLE_I", "rr_closed_form", "zoh_reference_error"]

#: The paper's Table I: name → (entry in ctpdc's naming, lower, upper).
PAPER_TABLE_I = (
    ("z1", "-N1[0,0]", -59.6034, 59.6034), ("z2", "-N1[0,1]", -23.6525, 47.2481),
    ("z3", "-N2[0,0]", -5.0220, 5.0220), ("z4", "-N2[0,1]", -10.0447, 10.0447),
    ("z5", "-N1[1,0]", -19.9195, 19.9195), ("z6", "-N1[1,1]", -22.3544, 19.9195),
    ("z7", "-N2[1,0]", -5.0228, 5.0228),
)
Q0 = (1.0, 1.0)
V0 = (4.0, 4.0)
NOISE_START = 4.0
_M1 = _M2 = 2.0
_A1 = _A2 = 0.5
_G = 9.81


def rr_closed_form(q, v):
    """(M(q), N(q, v)) of the paper's RR arm in closed form (DESIGN §8, textbook m12)."""
    c2, s2 = math.cos(q[1]), math.sin(q[1])
    m11 = (_M1 + _M2) * _A1 ** 2 + _M2 * _A2 ** 2 + 2 * _M2 * _A1 * _A2 * c2
    m12 = _M2 * _A2 ** 2 + _M2 * _A1 * _A2 * c2
    m22 = _M2 * _A2 ** 2
    n1 = (-_M2 * _A1 * _A2 * (2 * v[0] * v[1] + v[1] ** 2) * s2 + (_M1 + _M2) * _G * _A1 * math.cos(q[0])
          + _M2 * _G * _A2 * math.cos(q[0] + q[1]))
    n2 = _M2 * _A1 * _A2 * v[0] ** 2 * s2 + _M2 * _G * _A2 * math.cos(q[0] + q[1])
    return np.array([[m11, m12], [m12, m22]]), np.array([n1, n2])


def zoh_reference_error(control_rate: float, *, t_final: float = 10.0, tail_start: float = 5.0) -> float:
    """max_i |e_i| over t ≥ tail_start for classical CT (paper gain) on the paper's trajectory from
    q(0) = [1, 1], v(0) = [4, 4], with ZOH at ``control_rate``, computed independently of Pinocchio
    and of the RK4 simulator: closed-form dynamics, scipy DOP853 (rtol 1e-11) per hold interval."""
    from scipy.integrate import solve_ivp

    from ..control.computed_torque import PAPER_CLASSICAL_K

    K = np.array(PAPER_CLASSICAL_K)
    traj = paper_trajectory()
    Tc = 1.0 / control_rate
    steps = int(round(t_final * control_rate))
    x = np.array([*Q0, *V0])
    worst = 0.0
    for k in range(steps + 1):
        t = k * Tc
        qd, vd, ad = traj.evaluate(t)
        q, v = x[:2], x[2:]
        if t >= tail_start - 1e-12:
            worst = max(worst, float(np.abs(qd - q).max()))
        if k == steps:
            break
        M, N = rr_closed_form(q, v)
        tau = M @ (ad + K @ np.r_[qd - q, vd - v]) + N          # u = −K ē

        def f(_t, y, tau=tau):
            Mi, Ni = rr_closed_form(y[:2], y[2:])
            return np.r_[y[2:], np.linalg.solve(Mi, tau - Ni)]

        x = solve_ivp(f, (t, t + Tc), x, method="DOP853", rtol=1e-11, atol=1e-12).y[:, -1]
    return worst


@dataclass(frozen=True)
class DemoResult:
    """What :func:`run_demo` produced.

    out_dir, report : folder and markdown report; figures : PNG paths
    design_source : how the PDC design was obtained; certified : its certificate status
    metrics : {scenario: {controller label: TrackingMetrics}}
    less_energy, less_peak : {scenario: True when the proposed law's ∫‖τ‖²dt (max_t ‖τ‖∞) is smaller}
    zoh : ((rate [Hz], ours [rad], independent reference [rad] or NaN), ...)
    wall_time : [s]
    """

    out_dir: Path
    report: Path
    figures: tuple
    design_source: str
    certified: bool
    metrics: dict
    less_energy: dict
    less_peak: dict
    zoh: tuple
    wall_time: float


def _fmt(x, spec=".4g"):
    return "n/a" if x is None or (isinstance(x, float) and math.isnan(x)) else format(x, spec)


def _progress(progress, msg):
    if progress:
        import sys
        print(f"[demo] {msg}", file=sys.stderr, flush=True)


def run_demo(out_dir, *, quick: bool = False, progress: bool = False) -> DemoResult:
    """Run the paper's RR example end to end into ``out_dir`` (created); return a :class:`DemoResult`.

    ``quick``: 6 s runs at 1 kHz (dt 1 ms), fewer verification samples, no Theorem-1 design and
    no independent ZOH reference; the full run uses 10 s at 2 kHz (dt 0.5 ms).
    """
    import ctpdc
    from ..control import ComputedTorque, PDCComputedTorque
    from ..embedding.domain import Domain

    t_start = time.perf_counter()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    lines: list[str] = []
    add = lines.append
    rate, dt, t_final = (1000.0, 1e-3, 6.0) if quick else (2000.0, 5e-4, 10.0)

    # 1. model ------------------------------------------------------------
    _progress(progress, "model")
    robot = ctpdc.load_robot("rr")
    rng = np.random.default_rng(0)
    qs, vs = robot.random_states(200, rng)
    dM = max(float(np.abs(robot.mass_matrix(q) - rr_closed_form(q, v)[0]).max()) for q, v in zip(qs, vs))
    dN = max(float(np.abs(robot.nonlinear_effects(q, v) - rr_closed_form(q, v)[1]).max()) for q, v in zip(qs, vs))
    traj = paper_trajectory()
    qd0, vd0, _ = traj.evaluate(0.0)
    e0 = np.r_[qd0 - np.array(Q0), vd0 - np.array(V0)]
    domain = Domain(-math.pi * np.ones(2), math.pi * np.ones(2), -5 * np.ones(2), 5 * np.ones(2))

    add("# ctpdc demo: the paper's RR example, end to end\n")
    add(f"Run mode: {'quick' if quick else 'full'}; every number below was computed by this run "
        f"(ctpdc {ctpdc.__version__}).\n")
    add("## 1. Model\n")
    add(f"Built-in `rr` (Pinocchio) against the closed form of DESIGN §8 at 200 seeded states: "
        f"max |ΔM| = {dM:.2e} kg·m², max |ΔN| = {dN:.2e} N·m.  ")
    add(f"Initial state q(0) = {list(Q0)}, v(0) = {list(V0)} gives ē(0) = "
        f"[{', '.join(f'{x:.4f}' for x in e0)}] (e = q_d − q; the paper prints [−1, −1.2121, −2.7268, −2.2272]).\n")

    # 2–3. design -----------------------------------------------------------
    _progress(progress, "design (vertex, descriptor, alpha = 0.5, mu = 200)")
    design_source, certified, design, design_thm1, t_design = "", False, None, None, math.nan
    table = None
    try:
        nb = 20_000 if quick else 100_000
        bounds = ctpdc.sector_bounds(robot, domain, samples=nb, validate=nb, seed=0, progress=progress)
        from ..embedding.report import table_one
        table = table_one(bounds, paper=True)
        t0 = time.perf_counter()
        design = ctpdc.design(robot, domain=domain, formulation="vertex", alpha=0.5, mu=200.0, e0=e0,
                              bounds=bounds)
        t_design = time.perf_counter() - t0
        certified = bool(design.certified)
        design_source = (f"ctpdc.design: vertex, inertia={design.inertia}, μ = {_fmt(design.mu)}, "
                         f"status {design.status}; {design.headline()}")
        if not quick:
            _progress(progress, "design (Theorem 1 as printed: inertia ignored)")
            design_thm1 = ctpdc.design(robot, domain=domain, formulation="vertex", inertia="ignore",
                                       alpha=0.5, mu=200.0, e0=e0, bounds=bounds)
    except Exception as exc:  # noqa: BLE001 - the demo reports what failed and carries on
        from ..control.computed_torque import paper_classical_gain
        from ..control.pdc import cancelling_design
        design = cancelling_design(robot, domain, paper_classical_gain(), kind="vertex")
        design_source = (f"STAND-IN (ctpdc.design failed: {type(exc).__name__}: {exc}); "
                         f"{design.note}")
        certified = False

    add("## 2. Sector bounds (ours beside the paper's Table I)\n")
    kind = (design.bounds_info or {}).get("kind") if hasattr(design, "bounds_info") else None
    add("Ours are the bounds of the design's convex model over the box: "
        + ("proven enclosures of the exact ranges (no margin: an exact trigonometric/polynomial expansion of the "
           "entries and branch and bound, at most 0.1 % of the span wider than values the arm attains)"
           if kind == "proven" else "the reached ranges widened by the stage's safety margin")
        + "; the paper's come from its Taylor-series factorization.\n")
    add("| term | entry | paper lower | paper upper | ours lower | ours upper |")
    add("|---|---|---|---|---|---|")
    names = list(design.model.names)
    for z, entry, lo, hi in PAPER_TABLE_I:
        if entry in names:
            k = names.index(entry)
            ol, oh = f"{design.model.lower[k]:.4f}", f"{design.model.upper[k]:.4f}"
        else:
            ol = oh = "not scheduled"
        add(f"| {z} | {entry} | {lo:.4f} | {hi:.4f} | {ol} | {oh} |")
    extra = [nm for nm in names if nm not in {e for _, e, _, _ in PAPER_TABLE_I}]
    add(f"\n{design.model.p} scheduled parameters" + (f" (also {', '.join(extra)})" if extra else "") + ".\n")
    if table is not None:
        add("The bounds stage's own report (reached = refined extremes attained in the domain; "
            "it says where the paper's Table I excludes values the arm reaches):\n")
        add("```\n" + table.text + "\n```\n")

    add("## 3. Design\n")
    add(f"- Proposed law's outer loop: {design_source}" +
        (f"; synthesis took {t_design:.1f} s." if math.isfinite(t_design) else "."))
    if design_thm1 is not None:
        add(f"- Theorem 1 as printed (inertia ignored): status {design_thm1.status}, certified "
            f"{design_thm1.certified} (its certificate omits M(q)⁻¹; see verification).")
    add("")

    # 4. verification ---------------------------------------------------------
    add("## 4. Verification on the true closed loop\n")
    n_ver = 1000 if quick else 20000
    ver_rows = []
    if hasattr(design, "status"):
        try:
            from ..verification import verify
            for label, d in (("proposed (descriptor)", design), ("Theorem 1 as printed", design_thm1)):
                if d is None:
                    continue
                _progress(progress, f"verify {label}")
                vr = verify(d, robot, samples=n_ver, seed=1, adversarial=not quick, n_jobs=1)
                ver_rows.append((label, vr))
        except Exception as exc:  # noqa: BLE001
            add(f"Verification not available: {type(exc).__name__}: {exc}\n")
    else:
        add("Not run: the stand-in design has no certificate to verify.\n")
    if ver_rows:
        add(f"V̇ ≤ −2αV (α = 0.5) checked at {n_ver} seeded states of Ω"
            f"{' plus an adversarial search' if not quick else ''}:\n")
        add("| design | holds | worst λ_max | violating fraction |")
        add("|---|---|---|---|")
        for label, vr in ver_rows:
            add(f"| {label} | {vr.holds} | {vr.worst_eigenvalue:+.3e} | {100 * vr.violation_fraction:.2f} % |")
        add("")

    # 5. simulations ----------------------------------------------------------
    classical = ComputedTorque.paper(robot)
    proposed = PDCComputedTorque(robot, design)
    scenarios = (("nominal", None, 1.0), ("noise", PaperNoise(start=NOISE_START), 1.0),
                 ("mass -20%", None, 0.8), ("mass +20%", None, 1.2))
    labels = (("classical CT", classical), ("proposed PDC-CT", proposed))
    logs: dict = {}
    metrics: dict = {}
    for name, noise, scale in scenarios:
        plant = robot if scale == 1.0 else robot.with_inertia_scale(scale)
        logs[name], metrics[name] = {}, {}
        for label, ctrl in labels:
            _progress(progress, f"simulate {label}, {name}")
            lg = simulate(plant, ctrl, traj, t_final=t_final, dt=dt, control_rate=rate, q0=Q0, v0=V0,
                          noise=noise, seed=0)
            logs[name][label] = lg
            metrics[name][label] = tracking_metrics(lg, noise_start=NOISE_START if noise else None,
                                                    tail_start=5.0, band=1e-3)
    less_energy = {s: metrics[s]["proposed PDC-CT"].torque_energy < metrics[s]["classical CT"].torque_energy
                   for s in metrics}
    less_peak = {s: max(metrics[s]["proposed PDC-CT"].peak_torque) < max(metrics[s]["classical CT"].peak_torque)
                 for s in metrics}

    add("## 5. Simulation: classical computed torque vs the proposed law\n")
    add(f"Paper's trajectory, q(0) = {list(Q0)}, v(0) = {list(V0)}, {t_final:g} s, controller at "
        f"{rate:g} Hz with zero-order hold, plant RK4 on Pinocchio's ABA with dt = {dt:g} s. Classical: the "
        f"paper's gain (F = −K, poles −6 ± 6i, −3 ± 3i). Proposed: τ = M(q) a_d − F(θ) ē + N(q_d, v_d), "
        f"{proposed.nodes} Gauss–Legendre nodes (θ error ≤ {_fmt(proposed.node_error, '.1e')} × span). "
        "Noise: the paper's eq. 18 on the measured [q; v] from 4 s (seed 0). Mass mismatch: the plant's "
        "masses and inertias scaled, the controllers keep the nominal model.\n")
    add("| scenario | controller | ∫‖τ‖²dt [N²m²s] | peak \\|τ1\\|, \\|τ2\\| [N·m] | RMS ‖e‖ before 4 s [rad] | "
        "RMS ‖e‖ from 4 s [rad] | max \\|e\\| t ≥ 5 s [rad] | max \\|ė\\| t ≥ 5 s [rad/s] | enters and stays in "
        "\\|e\\| ≤ 1e-3 at [s] | out of domain |")
    add("|---|---|---|---|---|---|---|---|---|---|")
    for s in metrics:
        for label in metrics[s]:
            m, lg = metrics[s][label], logs[s][label]
            before, after = rms(lg.e[lg.t < NOISE_START]), rms(lg.e[lg.t >= NOISE_START])
            add(f"| {s} | {label} | {m.torque_energy:.1f} | {m.peak_torque[0]:.2f}, {m.peak_torque[1]:.2f} | "
                f"{before:.3e} | {after:.3e} | {m.max_error_tail:.3e} | {m.max_velocity_error_tail:.3e} | "
                f"{_fmt(m.settling_time, '.3f')} | {100 * m.out_of_domain_fraction:.1f} % |")
    add("\n### Did the proposed law use less torque than classical computed torque?\n")
    for s in metrics:
        ec, ep = metrics[s]["classical CT"].torque_energy, metrics[s]["proposed PDC-CT"].torque_energy
        pc, pp = max(metrics[s]["classical CT"].peak_torque), max(metrics[s]["proposed PDC-CT"].peak_torque)
        add(f"- **{s}**: torque energy ∫‖τ‖²dt — {'YES, less' if less_energy[s] else 'NO, not less'} "
            f"({ep:.1f} vs {ec:.1f} N²m²s, {100 * (ep / ec - 1):+.1f} %); peak |τ| — "
            f"{'less' if less_peak[s] else 'not less'} ({pp:.2f} vs {pc:.2f} N·m).")
    mc, mp = metrics["noise"]["classical CT"], metrics["noise"]["proposed PDC-CT"]
    add(f"- With noise, RMS ‖e‖ from 4 s: proposed {mp.rms_error_after:.3e} rad vs classical "
        f"{mc.rms_error_after:.3e} rad ({'proposed smaller' if mp.rms_error_after < mc.rms_error_after else 'proposed not smaller'}).")
    for s in ("mass -20%", "mass +20%"):
        ac = rms(logs[s]["classical CT"].e[logs[s]["classical CT"].t >= NOISE_START])
        ap = rms(logs[s]["proposed PDC-CT"].e[logs[s]["proposed PDC-CT"].t >= NOISE_START])
        add(f"- With {s}, RMS ‖e‖ from 4 s: proposed {ap:.3e} rad vs classical {ac:.3e} rad "
            f"({'proposed smaller' if ap < ac else 'proposed larger: it tracks worse under this mismatch'}).")
    sp, sc = metrics["nominal"]["proposed PDC-CT"].settling_time, metrics["nominal"]["classical CT"].settling_time
    add(f"- Convergence (nominal): the proposed law enters and stays in |e| ≤ 1e-3 rad at {_fmt(sp, '.3f')} s, "
        f"classical at {_fmt(sc, '.3f')} s; the torque comparison is at the paper's gains"
        + (", with the proposed law converging later." if sp > sc else
           ", with the proposed law converging no later." if sp <= sc else ".") + "\n")

    # 6. plots ------------------------------------------------------------------
    _progress(progress, "plots")
    figs = [
        plot_tracking(logs["noise"], out / "fig3_positions.png", kind="position", noise_start=NOISE_START,
                      title="joint positions vs reference, paper noise from 4 s (paper Fig. 3)"),
        plot_tracking(logs["noise"], out / "fig4_velocities.png", kind="velocity", noise_start=NOISE_START,
                      title="joint velocities vs reference, paper noise from 4 s (paper Fig. 4)"),
        plot_torques(logs["noise"], out / "fig5_torques.png", noise_start=NOISE_START,
                     title="applied torques, paper noise from 4 s (paper Fig. 5)"),
        plot_torques(logs["nominal"], out / "torques_nominal.png", title="applied torques, no noise"),
        plot_errors(logs["nominal"], out / "errors_nominal.png", title="tracking error and V(ē), no noise"),
        plot_errors(logs["noise"], out / "errors_noise.png", noise_start=NOISE_START,
                    title="tracking error and V(ē), paper noise from 4 s"),
    ]
    add("## 6. Figures\n")
    for f in figs:
        add(f"![{f.stem}]({f.name})")
    add("")

    # 7. zero-order hold ----------------------------------------------------------
    _progress(progress, "zero-order-hold scaling")
    zoh = []
    rates = (500.0, 1000.0, 2000.0, 4000.0) if not quick else (1000.0, 2000.0)
    for r in rates:
        lg = simulate(robot, classical, traj, t_final=10.0, dt=1.0 / r, control_rate=r, q0=Q0, v0=V0)
        ours = float(np.abs(lg.e[lg.t >= 5.0]).max())
        ref = zoh_reference_error(r) if (not quick and r <= 2000.0) else math.nan
        zoh.append((r, ours, ref))
    add("## 7. Error left by the zero-order hold (classical CT, no noise)\n")
    add("max |e| over t ∈ [5, 10] s; the reference column is an independent simulator (closed-form RR "
        "dynamics, scipy DOP853 per hold interval)" + (" (not run in quick mode)" if quick else "") + ".\n")
    add("| control rate [Hz] | ours [rad] | independent [rad] | ours × rate [rad·Hz] |")
    add("|---|---|---|---|")
    for r, ours, ref in zoh:
        add(f"| {r:g} | {ours:.4e} | {_fmt(ref, '.4e')} | {ours * r:.4g} |")
    add("\nThe error is first order in the hold period (constant error × rate).\n")
    wall = time.perf_counter() - t_start
    add(f"Total demo time {wall:.1f} s.")
    report = atomic_write_text(out / "report.md", "\n".join(lines) + "\n")
    return DemoResult(out_dir=out, report=report, figures=tuple(figs), design_source=design_source,
                      certified=certified, metrics=metrics, less_energy=less_energy, less_peak=less_peak,
                      zoh=tuple(zoh), wall_time=wall)
