"""The paper's example end to end (shared/DESIGN.md §8): ``run_demo(out_dir)``.

Steps: the RR model checked against its closed form; sector bounds beside the paper's
Table I; the PDC design (vertex, descriptor form with M(q), α = 0.5, μ = 200, ē(0) from
q(0) = [1, 1], v(0) = [4, 4]) and, in the full run, the paper's Theorem 1 as printed
(inertia ignored); verification on the true closed loop; simulation of classical
computed torque (the paper's gain, poles −6 ± 6i, −3 ± 3i) against the proposed law
without noise, with the paper's noise (eq. 18, from 4 s), and with the plant's masses
and inertias scaled by 0.8 and 1.2; plots (paper Figs 3–5, errors and V(ē)); the paper's RR at 1 kHz
(section 6); the RR with masses ±20 % (section 7, below); and a markdown report whose every number
comes from the run that wrote it.

Masses ±20 % (issue #18, report section 7): a design with ``inertia_error = 0.2`` (every link's
inertial parameters within ±20 %; law 'acceleration', 1 kHz, cube, α = 2 1/s, objective
'min_bound') on the tube |e_i| ≤ 0.2 rad, |ė_i| ≤ 1 rad/s around the paper's trajectory (the
paper's box and ē(0) do not certify: the disturbance's bound grows with the domain), which
certifies an ultimate bound on |e_i|; run from an ē(0) inside its certified set beside classical
CT (paper gain) with the plant's masses and inertias at 0.8, 1 and 1.2 × the model's. The
report says whether the design's RMS error from 4 s is no worse than classical CT's and whether
|e_i| stays inside the bound once ēᵀPē ≤ V∞ (:class:`MismatchResult`).

At 1 kHz (issue #15, report section 6): the design of ``configs/rr_paper_1khz.toml`` (law
'acceleration', τ = M(q)(a_d − F(θ) ē) + N(q_d, v_d); certified at the rate with the disk
|λ| < 8.485 1/s, classical CT's fastest mode; ē(0) inside the certified set over the box |q| ≤ π
and a velocity box per joint; α and the velocity box trade the transient's torque against the
first entry, and the config says why its values), verified with the held loop at 1 kHz, saved as
``design_1khz.json`` and run at 1 kHz from the paper's initial state beside classical CT (the
paper's gain, the baseline of section 5) and the paper's own design, without and with the
paper's noise. Convergence is the first time max_i |e_i| ≤ 1e-3 rad: at 1 kHz neither law
stays in that band (the hold leaves a first-order error, below), so "enters and stays" is
reported too but only says where the run's last excursion ends. ∫‖τ‖² is set beside the
trajectory's own ∫‖τ_d‖² (:func:`trajectory_torque_energy`), the same for every law. The report
and :meth:`RateResult.summary` (the console's lines) state issue #15's targets from the run:
∫‖τ‖² at least :data:`ENERGY_TARGET` below classical CT's with and without noise, the first entry
within :data:`ENTRY_TARGET` × classical CT's.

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
from .plots import plot_energy, plot_errors, plot_joint_errors, plot_torques, plot_tracking
from .simulator import simulate
from .trajectory import paper_trajectory

__all__ = ["DemoResult", "RateResult", "MismatchResult", "MismatchRun", "mismatch_run", "run_mismatch", "mismatch_report", "run_demo", "PAPER_TABLE_I", "RATE_CONFIG", "ENERGY_TARGET", "ENTRY_TARGET", "rr_closed_form",
           "zoh_reference_error", "trajectory_torque", "trajectory_torque_energy", "first_entry"]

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
#: The built-in config of the 1 kHz design (configs/rr_paper_1khz.toml).
RATE_CONFIG = "rr_paper_1khz"
#: The error band of the convergence times [rad].
BAND = 1e-3
#: Issue #15's targets for the 1 kHz design: ∫‖τ‖² at least this fraction below classical CT's
#: (both scenarios) and a first entry into |e| ≤ BAND within this multiple of classical CT's.
ENERGY_TARGET = 0.15
ENTRY_TARGET = 1.1
#: Labels of the controllers at 1 kHz.
CLASSICAL, PAPER, AT_RATE = "classical CT", "paper's design (torque law)", "1 kHz design (acceleration law)"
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


def trajectory_torque(robot, trajectory, t) -> np.ndarray:
    """(K, n) the trajectory's own torque τ_d = M(q_d) a_d + N(q_d, v_d) [N·m] at the times ``t`` (K,) [s]."""
    q, v, a = trajectory.evaluate(np.asarray(t, float))
    return np.array([robot.mass_matrix(qk) @ ak + robot.nonlinear_effects(qk, vk) for qk, vk, ak in zip(q, v, a)])


def trajectory_torque_energy(robot, trajectory, t_final: float, control_rate: float) -> float:
    """∫‖τ_d‖² dt [N²·m²·s] of the trajectory's own torque (:func:`trajectory_torque`), held over each
    period like a run's torque (Σ_k ‖τ_d(t_k)‖² / rate, t_k = k / rate, k = 0..K−1 with
    K = t_final · rate): what exact tracking from ē(0) = 0 needs with any law."""
    K = int(math.floor(t_final * control_rate + 1e-9))
    return float(np.sum(trajectory_torque(robot, trajectory, np.arange(K) / control_rate) ** 2) / control_rate)


def first_entry(log, band: float = BAND) -> float:
    """First control instant t_k [s] with max_i |e_i(t_k)| ≤ ``band`` [rad] (NaN if never)."""
    inside = np.abs(log.e).max(axis=1) <= band
    return float(log.t[np.argmax(inside)]) if inside.any() else math.nan


@dataclass(frozen=True)
class RateResult:
    """The paper's RR at 1 kHz (report section 6).

    config : the built-in config of the design (``RATE_CONFIG``); rate [Hz]; t_final, dt [s]
    design : the design (law 'acceleration', certified at ``rate``), with its verification
    design_file : its JSON, which ``ctpdc verify`` and ``ctpdc simulate`` read
    alpha_max : the largest α [1/s] with ē(0) inside (objective 'max_alpha'; NaN in quick runs)
    verification : :class:`~ctpdc.verification.Verification` of ``design`` (held loop at ``rate``)
    paper_held : the held loop of the paper's design at ``rate`` (HeldCheck, or None without one)
    fastest : {label: fastest frozen closed-loop mode on the trajectory [1/s]} of both designs
    metrics : {scenario ("nominal", "noise"): {label: TrackingMetrics}} at ``rate``
    entry : {scenario: {label: first t with max |e| ≤ BAND [s]}} (:func:`first_entry`)
    trajectory_energy : ∫‖τ_d‖² dt of the trajectory itself [N²m²s] (:func:`trajectory_torque_energy`)
    stays_2khz : {label: enter-and-stay time in |e| ≤ BAND [s] at 2 kHz} for classical CT and the
        1 kHz design (full run; empty in quick runs)
    """

    config: str
    rate: float
    t_final: float
    dt: float
    design: object
    design_file: Path
    alpha_max: float
    verification: object
    paper_held: object
    fastest: dict
    metrics: dict
    entry: dict
    trajectory_energy: float
    stays_2khz: dict

    def energy_change(self, scenario: str) -> float:
        """∫‖τ‖² of the 1 kHz design over classical CT's, minus 1 (−0.15: 15 % less)."""
        m = self.metrics[scenario]
        return m[AT_RATE].torque_energy / m[CLASSICAL].torque_energy - 1.0

    def excess_change(self, scenario: str) -> float:
        """The same for the energy above the trajectory's own (E − ∫‖τ_d‖²): the transient's and the noise's."""
        m, ed = self.metrics[scenario], self.trajectory_energy
        return (m[AT_RATE].torque_energy - ed) / (m[CLASSICAL].torque_energy - ed) - 1.0

    @property
    def entry_ratio(self) -> float:
        """First entry into |e| ≤ BAND of the 1 kHz design over classical CT's (nominal)."""
        return self.entry["nominal"][AT_RATE] / self.entry["nominal"][CLASSICAL]

    @property
    def e0_inside(self) -> bool:
        """ē(0) lies in the design's certified level set inside the domain's error box."""
        return bool((self.design.roa or {}).get("e0_inside"))

    def energy_met(self, scenario: str) -> bool:
        """∫‖τ‖² at least ENERGY_TARGET below classical CT's in ``scenario``."""
        return self.energy_change(scenario) <= -ENERGY_TARGET

    @property
    def entry_met(self) -> bool:
        """The first entry into |e| ≤ BAND (nominal) within ENTRY_TARGET × classical CT's."""
        return self.entry_ratio <= ENTRY_TARGET

    @property
    def held_holds(self) -> bool:
        """The held loop at the rate (``verify``) holds with a decay ≥ the design's α."""
        held = self.verification.held
        return held is not None and bool(held.holds) and held.decay >= self.design.alpha

    def summary(self) -> tuple:
        """Console lines (str) of section 6: the certificate, then each target with its figure."""
        d, held = self.design, self.verification.held
        cert = (f"certified {d.certified} at {self.rate:g} Hz, α = {d.alpha:g} 1/s, held decay "
                + ("not checked" if held is None else f"{held.decay:.4g} 1/s ({'holds' if self.held_holds else 'FAILS'})")
                + f", ē(0) {'inside' if self.e0_inside else 'OUTSIDE'} the certified set")
        energy = ", ".join(f"{s} {100 * self.energy_change(s):+.1f} % ({_yes(self.energy_met(s))})"
                           for s in self.metrics)
        return (f"{self.rate:g} Hz design ({d.options['law']} law): {cert}",
                f"  first |e| <= {BAND:g} rad at {_fmt(self.entry_ratio, '.3f')}x classical CT's "
                f"({_yes(self.entry_met)}, target <= {ENTRY_TARGET:g}x); ∫|τ|² vs classical CT: {energy} "
                f"(target <= {-100 * ENERGY_TARGET:+.0f} %)")


@dataclass(frozen=True)
class DemoResult:
    """What :func:`run_demo` produced.

    out_dir, report : folder and markdown report; figures : PNG paths
    design_source : how the PDC design was obtained; certified : its certificate status
    metrics : {scenario: {controller label: TrackingMetrics}}
    less_energy, less_peak : {scenario: True when the proposed law's ∫‖τ‖²dt (max_t ‖τ‖∞) is smaller}
    zoh : ((rate [Hz], ours [rad], independent reference [rad] or NaN), ...)
    wall_time : [s]
    at_rate : the paper's RR at 1 kHz (:class:`RateResult`), None when that section failed (the
        report says why)
    mismatch : the RR with masses ±20 % (:class:`MismatchResult`, section 7), None when that section
        failed (the report says why)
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
    at_rate: RateResult | None
    mismatch: "MismatchResult | None"


def _at_rate(out: Path, paper_design, *, quick: bool, t_final: float, reuse: dict, reuse_at: tuple,
             progress: bool):
    """Section 6: the 1 kHz design of ``RATE_CONFIG`` and the runs at its rate; (RateResult, logs).

    ``reuse``: {scenario: {label: SimulationLog}} of section 5, run at ``reuse_at`` = (rate [Hz],
    plant step [s]) for ``t_final``; used when that is this section's rate and step (quick runs),
    so they are not run twice. Quick runs compute the bounds and the verification on fewer
    samples and skip the α bisection and the 2 kHz runs.
    """
    import dataclasses

    import ctpdc
    from ..control import ComputedTorque, PDCComputedTorque
    from ..scenario import closed_loop_speed, design_options, load_scenario, run_design, run_verify

    few = {"bounds.samples": 20_000, "bounds.validate": 20_000, "verify.samples": 1000,
           "verify.adversarial": False}
    sc = load_scenario(config=RATE_CONFIG, overrides=few if quick else None)
    rate, dt = float(sc.config.design.rate), float(sc.config.simulate.dt)
    if tuple(map(float, reuse_at)) != (rate, dt):
        reuse = {}
    _progress(progress, f"design at {rate:g} Hz ({RATE_CONFIG})")
    bounds, design = run_design(sc)
    alpha_max = math.nan
    if not quick:
        _progress(progress, "largest alpha with e0 inside (max_alpha)")
        best = ctpdc.design(sc.robot, options=dataclasses.replace(design_options(sc), objective="max_alpha"),
                            domain=sc.domain, bounds=bounds, desired_range=design.options["desired_range"])
        alpha_max = best.alpha if best.certified else math.nan
    _progress(progress, f"verify the {rate:g} Hz design (held loop at {rate:g} Hz)")
    ver = run_verify(sc, design)
    design = design.with_verification(ver.to_dict())
    design_file = design.save(out / "design_1khz.json")
    paper_held = ctpdc.verify(paper_design, sc.robot, samples=1000 if quick else 20_000, seed=1, adversarial=False,
                              n_jobs=1, rate=rate).held if hasattr(paper_design, "status") else None
    paper_sc = load_scenario(config="rr_paper")
    fastest = {PAPER: closed_loop_speed(paper_sc, paper_design), AT_RATE: closed_loop_speed(sc, design)}

    robot, traj = sc.robot, sc.trajectory
    ctrls = {CLASSICAL: ComputedTorque.paper(robot), PAPER: PDCComputedTorque(robot, paper_design),
             AT_RATE: PDCComputedTorque(robot, design)}
    logs, metrics, entry = {}, {}, {}
    for name, noise in (("nominal", None), ("noise", PaperNoise(start=NOISE_START))):
        logs[name], metrics[name], entry[name] = {}, {}, {}
        for label, ctrl in ctrls.items():
            lg = reuse.get(name, {}).get(label)
            if lg is None:
                _progress(progress, f"simulate {label} at {rate:g} Hz, {name}")
                lg = simulate(robot, ctrl, traj, t_final=t_final, dt=dt, control_rate=rate, q0=sc.q0, v0=sc.v0,
                              noise=noise, seed=0)   # section 5's noise and seed (reuse)
            logs[name][label] = lg
            metrics[name][label] = tracking_metrics(lg, noise_start=NOISE_START if noise else None,
                                                    tail_start=5.0, band=BAND)
            entry[name][label] = first_entry(lg)
    stays = {}
    if not quick:  # the hold's error halves at 2 kHz (section 9): does the band then hold?
        for label in (CLASSICAL, AT_RATE):
            _progress(progress, f"simulate {label} at 2 kHz, nominal")
            lg = simulate(robot, ctrls[label], traj, t_final=t_final, dt=5e-4, control_rate=2000.0,
                          q0=sc.q0, v0=sc.v0)
            stays[label] = tracking_metrics(lg, tail_start=5.0, band=BAND).settling_time
    res = RateResult(config=RATE_CONFIG, rate=rate, t_final=t_final, dt=dt, design=design, design_file=design_file,
                     alpha_max=alpha_max, verification=ver, paper_held=paper_held, fastest=fastest,
                     metrics=metrics, entry=entry,
                     trajectory_energy=trajectory_torque_energy(robot, traj, t_final, rate), stays_2khz=stays)
    return res, logs


def _stays_sentence(classical: float, ours: float, rate: float, t_final: float) -> str:
    """Whether the hold lets each law stay in |e| ≤ BAND after the transient (max |e| on t ≥ 5 s [rad])."""
    tail = f"max |e| on t ≥ 5 s is {classical:.3e} rad (classical) and {ours:.3e} rad ({rate:g} Hz design)"
    out = [c for c, x in (("classical CT", classical), (f"the {rate:g} Hz design", ours)) if x > BAND]
    if not out:
        return f"Both stay in the band on this run's t ≥ 5 s: {tail}."
    who = " and ".join(out)
    return (f"{who[0].upper()}{who[1:]} {'do' if len(out) > 1 else 'does'} not stay in the band at {rate:g} Hz: "
            f"{tail}; the hold leaves an error first order in the period (section 9), so the enter-and-stay "
            "column only says where this run's last excursion ends"
            + ("" if t_final - 5.0 >= 2 * math.pi else " (t ≥ 5 s covers less than one period of the trajectory, 2π s)")
            + ".")


def _yes(ok) -> str:
    return "YES" if ok else "NO"


def _velocity_box(domain) -> str:
    """The box's velocity ranges in words: '\\|v\\| ≤ 5 rad/s', or per joint when they differ (markdown)."""
    lo, hi = np.asarray(domain.v_lower, float), np.asarray(domain.v_upper, float)
    if np.array_equal(lo, -hi):
        if np.all(hi == hi[0]):
            return f"\\|v\\| ≤ {hi[0]:g} rad/s"
        return ", ".join(f"\\|v{i + 1}\\| ≤ {x:g}" for i, x in enumerate(hi)) + " rad/s"
    return ", ".join(f"v{i + 1} ∈ [{a:g}, {b:g}]" for i, (a, b) in enumerate(zip(lo, hi))) + " rad/s"


def _rate_report(add, res: RateResult, paper_design, paper_rate: float) -> None:
    """Section 6 of the report: the two designs side by side, the runs at the rate, the targets."""
    d, r = res.design, res.rate
    roa_p, roa_r = (paper_design.roa or {}), (d.roa or {})
    dom_p, dom_r = paper_design.domain, d.domain
    held = res.verification.held
    add(f"## 6. The paper's RR at {r:g} Hz: a design certified at the rate\n")
    add(f"`configs/{res.config}.toml` (`ctpdc design rr --config configs/{res.config}.toml` makes the same "
        f"design; this run's is `{res.design_file.name}`). The law in acceleration units, "
        "τ = M(q)(a_d − F(θ) ē) + N(q_d, v_d), θ from M(q)⁻¹N1, M(q)⁻¹N2; the rate is in the design: "
        f"every frozen closed-loop eigenvalue in the disk |λ| < {d.options['speed'] * r:.4g} 1/s, the fastest "
        "mode of classical CT (poles −6 ± 6i), so the certified loop is no faster than the baseline; "
        f"ē(0) inside the certified set (`roa`). The velocity box is {_velocity_box(dom_r)}: with the "
        f"paper's {_velocity_box(dom_p)}, ē(0)'s velocity error "
        f"({', '.join(f'{abs(float(x)):.3g}' for x in d.e0[len(d.e0) // 2:])} rad/s) leaves no certified set "
        "through ē(0) (DESIGN.md §9); the config's comments say why each joint's range and α (the trade: a "
        "larger α or a wider velocity box buys larger gains, whose torque is spent in the transient). "
        + (f"The largest α with ē(0) inside is {res.alpha_max:.4g} 1/s (objective max_alpha); "
           if math.isfinite(res.alpha_max) else "")
        + f"{'the' if math.isfinite(res.alpha_max) else 'The'} design asks α = {d.alpha:g} 1/s (objective "
        f"{d.options['objective']}), which the held loop at {r:g} Hz "
        + ("is not checked for" if held is None else
           f"{'keeps' if res.held_holds else 'does not keep'} (held decay {held.decay:.4g} 1/s)") + ".\n")
    add(f"| | paper's setting (`configs/rr_paper.toml`) | {r:g} Hz design (`configs/{res.config}.toml`) |")
    add("|---|---|---|")
    add(f"| law, formulation, inertia | {(paper_design.options or {}).get('law') or 'torque'}, "
        f"{paper_design.formulation}, {paper_design.inertia} | {d.options['law']}, {d.formulation}, {d.inertia} |")
    add(f"| domain | \\|q\\| ≤ π, {_velocity_box(dom_p)} | \\|q\\| ≤ π, {_velocity_box(dom_r)} |")
    add(f"| rate in the certificate | none (continuous time) | {r:g} Hz: \\|λ\\|·T < {d.options['speed']:.4g}, "
        f"cond(X) ≤ {d.options['condition']:g} |")
    add(f"| certified | {paper_design.certified}, α = {paper_design.alpha:g} 1/s | {d.certified}, "
        f"α = {d.alpha:g} 1/s |")
    add(f"| certified level c; ē(0)ᵀPē(0); ē(0) inside | {_fmt(roa_p.get('level'))}; "
        f"{_fmt(roa_p.get('e0_level'))}; {roa_p.get('e0_inside')} | {_fmt(roa_r.get('level'))}; "
        f"{_fmt(roa_r.get('e0_level'))}; {roa_r.get('e0_inside')} |")
    ph = res.paper_held
    add(f"| held loop at {r:g} Hz (verify, {held.samples if held else 0} states) | "
        + ("not checked" if ph is None else f"{'holds' if ph.holds else 'fails'}, decay {ph.decay:.4g} 1/s")
        + " | " + ("not checked" if held is None else f"{'holds' if held.holds else 'fails'}, decay {held.decay:.4g} 1/s")
        + f"; true loop holds {res.verification.holds} |")
    add(f"| fastest closed-loop mode on the trajectory \\|λ\\| [1/s]; \\|λ\\|·T at {r:g} Hz | "
        f"{res.fastest[PAPER]:.4g}; {res.fastest[PAPER] / r:.3g} | {res.fastest[AT_RATE]:.4g}; "
        f"{res.fastest[AT_RATE] / r:.3g} |")
    add("")
    add(f"Runs at {r:g} Hz, {res.t_final:g} s from q(0) = {list(Q0)}, v(0) = {list(V0)}, plant RK4 dt = "
        f"{res.dt:g} s; classical CT with the paper's gain (section 5's baseline, decay 3 1/s, faster than "
        f"either certificate); the paper's design is section 5's, here at {r:g} Hz. The trajectory's own "
        f"torque, the same for every law: ∫‖τ_d‖²dt = {res.trajectory_energy:.1f} N²m²s.\n")
    add(f"| scenario | controller | ∫‖τ‖²dt [N²m²s] | vs classical | above ∫‖τ_d‖² [N²m²s] | peak \\|τ1\\|, \\|τ2\\| "
        f"[N·m] | first \\|e\\| ≤ {BAND:g} at [s] | enters and stays in \\|e\\| ≤ {BAND:g} at [s] | "
        "max \\|e\\| t ≥ 5 s [rad] | RMS ‖e‖ from 4 s [rad] | out of domain |")
    add("|---|---|---|---|---|---|---|---|---|---|---|")
    for s, per in res.metrics.items():
        ec = per[CLASSICAL].torque_energy
        for label, m in per.items():
            add(f"| {s} | {label} | {m.torque_energy:.1f} | {100 * (m.torque_energy / ec - 1):+.1f} % | "
                f"{m.torque_energy - res.trajectory_energy:.1f} | {m.peak_torque[0]:.2f}, {m.peak_torque[1]:.2f} | "
                f"{_fmt(res.entry[s][label], '.3f')} | {_fmt(m.settling_time, '.3f')} | {m.max_error_tail:.3e} | "
                f"{_fmt(m.rms_error_after, '.3e')} | {100 * m.out_of_domain_fraction:.1f} % |")
    nom = res.metrics["nominal"]
    ct, ours = nom[CLASSICAL], nom[AT_RATE]
    ec_n, ep_n = res.entry["nominal"][CLASSICAL], res.entry["nominal"][AT_RATE]
    add(f"\n### Targets at {r:g} Hz (issue #15)\n")
    add(f"- **Convergence**: the {r:g} Hz design first enters |e| ≤ {BAND:g} rad at {_fmt(ep_n, '.3f')} s, classical "
        f"CT at {_fmt(ec_n, '.3f')} s: ratio {_fmt(res.entry_ratio, '.3f')} — "
        f"{_yes(res.entry_met)}, within {ENTRY_TARGET:g}×. With noise (from {NOISE_START:g} s"
        f"{', after both entries' if max(ep_n, ec_n) < NOISE_START else ''}): "
        f"{_fmt(res.entry['noise'][AT_RATE], '.3f')} s and {_fmt(res.entry['noise'][CLASSICAL], '.3f')} s. "
        + _stays_sentence(ct.max_error_tail, ours.max_error_tail, r, res.t_final)
        + (f" At 2 kHz (half the hold's error) the band is entered and kept from "
           f"{_fmt(res.stays_2khz[AT_RATE], '.3f')} s by the {r:g} Hz design and from "
           f"{_fmt(res.stays_2khz[CLASSICAL], '.3f')} s by classical CT (ratio "
           f"{_fmt(res.stays_2khz[AT_RATE] / res.stays_2khz[CLASSICAL], '.3f')})."
           if res.stays_2khz else ""))
    for s in res.metrics:
        ch, ex = res.energy_change(s), res.excess_change(s)
        per = res.metrics[s]
        add(f"- **Torque, {s}**: ∫‖τ‖²dt {per[AT_RATE].torque_energy:.1f} vs {per[CLASSICAL].torque_energy:.1f} "
            f"N²m²s over {res.t_final:g} s, {100 * ch:+.1f} % — {_yes(res.energy_met(s))}, at least "
            f"{100 * ENERGY_TARGET:.0f} % below. "
            f"Above the trajectory's own ∫‖τ_d‖²dt = {res.trajectory_energy:.1f} (what the transient"
            f"{' and the noise' if s == 'noise' else ''} cost): {per[AT_RATE].torque_energy - res.trajectory_energy:.1f} vs "
            f"{per[CLASSICAL].torque_energy - res.trajectory_energy:.1f}, {100 * ex:+.1f} %"
            + ("" if res.energy_met(s) else
               f"; the trajectory's own torque is {100 * res.trajectory_energy / per[CLASSICAL].torque_energy:.0f} % "
               f"of classical CT's, so {100 * ENERGY_TARGET:.0f} % below needs the rest cut by "
               f"{100 * ENERGY_TARGET * per[CLASSICAL].torque_energy / (per[CLASSICAL].torque_energy - res.trajectory_energy):.0f} %")
            + ".")
    pp = nom[PAPER]
    add(f"- The paper's design at {r:g} Hz (for comparison): first entry {_fmt(res.entry['nominal'][PAPER], '.3f')} s "
        f"(ratio {_fmt(res.entry['nominal'][PAPER] / ec_n, '.3f')}), ∫‖τ‖²dt {100 * (pp.torque_energy / ct.torque_energy - 1):+.1f} % "
        f"nominal, {100 * (res.metrics['noise'][PAPER].torque_energy / res.metrics['noise'][CLASSICAL].torque_energy - 1):+.1f} % "
        f"with noise; its certified set does not contain ē(0) (section 3); section 5 runs it at {paper_rate:g} Hz.\n")


#: The ±20 % mass design (report section 7): tube around the paper's trajectory [rad, rad/s], α [1/s].
MISMATCH_TUBE = (0.2, 1.0)
MISMATCH_ALPHA = 2.0
MISMATCH_ERROR = 0.2
#: The plant's masses and inertias over the nominal model's in section 7's runs.
MISMATCH_SCALES = (0.8, 1.0, 1.2)
#: ē(0) of section 7: this direction scaled to ēᵀPē = MISMATCH_E0_FRACTION · c (c: the certified level).
MISMATCH_E0_DIRECTION = (0.02, -0.02, 0.2, -0.2)
MISMATCH_E0_FRACTION = 0.9
#: Labels of section 7's controllers: classical CT with the paper's gain, with poles −a ± ai on every
#: joint at the design's fastest frozen |λ| (a = |λ|/√2), and the design.
MISMATCH_CT, MISMATCH_FAST, MISMATCH_PDC = ("classical CT", "classical CT at the design's fastest mode",
                                            "±20 % design (acceleration law)")


@dataclass(frozen=True)
class MismatchRun:
    """One run of section 7 (the plant's masses and inertias scaled).

    metrics : its :class:`~ctpdc.simulation.metrics.TrackingMetrics` with noise_start = NOISE_START, so
        ``rms_error_after`` is the RMS of ‖e‖₂ from 4 s [rad] (section 5's mismatch metric)
    entry : first control instant with ēᵀPē ≤ V∞ (the design's P; NaN if never) [s]
    max_after_entry : max over t ≥ entry of |e_i| (n,) [rad] (NaN before any entry)
    stays : ēᵀPē ≤ V∞ at every control instant from ``entry`` on (the invariance the bound claims)
    """

    metrics: object
    entry: float
    max_after_entry: tuple
    stays: bool


@dataclass(frozen=True)
class MismatchResult:
    """The RR with its masses ±20 % (report section 7, issue #18).

    design : the design with ``inertia_error`` = MISMATCH_ERROR (law 'acceleration', 1 kHz, tube
        MISMATCH_TUBE around the paper's trajectory, α = MISMATCH_ALPHA, objective 'min_bound')
    e0 : (2n,) the runs' initial error ē(0) = [q_d(0) − q(0); v_d(0) − v(0)]; e0_level : ē(0)ᵀPē(0)
    speed : {label: fastest frozen closed-loop mode on the trajectory |λ| [1/s]}
    runs : {plant scale: {label: MismatchRun}}; logs : {plant scale: {label: SimulationLog}}
    rate [Hz], dt, t_final [s]
    """

    design: object
    e0: np.ndarray
    e0_level: float
    speed: dict
    runs: dict
    logs: dict
    rate: float
    dt: float
    t_final: float

    @property
    def bound(self) -> np.ndarray:
        """The certified ultimate bound on |e_i| (n,) [rad]."""
        return np.asarray(self.design.ultimate.bound, float)

    def no_worse(self, scale: float, against: str = MISMATCH_CT) -> bool:
        """The design's RMS error from NOISE_START is at most ``against``'s with the plant at ``scale``."""
        r = self.runs[scale]
        return r[MISMATCH_PDC].metrics.rms_error_after <= r[against].metrics.rms_error_after

    def inside(self, scale: float) -> bool:
        """The design's run entered {ēᵀPē ≤ V∞} and its |e_i| stayed within the certified bound after."""
        run = self.runs[scale][MISMATCH_PDC]
        return math.isfinite(run.entry) and bool(np.all(np.asarray(run.max_after_entry) <= self.bound))


def mismatch_run(log, P, level: float) -> MismatchRun:
    """:class:`MismatchRun` of ``log`` for the Lyapunov matrix ``P`` (2n, 2n) and level V∞ [1]."""
    eb = np.c_[log.e, log.edot]
    V = np.einsum("ki,ij,kj->k", eb, np.asarray(P, float), eb)
    inside = V <= level
    if inside.any():
        k = int(np.argmax(inside))
        entry, worst, stays = float(log.t[k]), tuple(np.abs(log.e[k:]).max(axis=0).tolist()), bool(inside[k:].all())
    else:
        entry, worst, stays = math.nan, (math.nan,) * log.e.shape[1], False
    return MismatchRun(metrics=tracking_metrics(log, noise_start=NOISE_START, tail_start=5.0, band=BAND),
                       entry=entry, max_after_entry=worst, stays=stays)


def run_mismatch(*, quick: bool = False, t_final: float = 10.0, progress: bool = False) -> MismatchResult:
    """Section 7: the ±20 % design (see :data:`MISMATCH_TUBE`) and its runs beside classical CT (paper
    gain) with the plant's masses and inertias at :data:`MISMATCH_SCALES`; quick runs use fewer bound samples."""
    import ctpdc
    from ..control import ComputedTorque, PDCComputedTorque
    from ..embedding import Domain, acceleration_bounds
    from ..errors import SolverError
    from ..scenario import closed_loop_speed, load_scenario

    sc = load_scenario(config=RATE_CONFIG)   # the RR at 1 kHz on the paper's trajectory: rate, dt
    robot, traj = sc.robot, sc.trajectory
    rate, dt = float(sc.config.design.rate), float(sc.config.simulate.dt)
    t = np.linspace(0.0, 2 * math.pi, 2001)   # the trajectory's period
    qd, vd, ad = traj.evaluate(t)
    box = Domain(-math.pi * np.ones(2), math.pi * np.ones(2), -7.5 * np.ones(2), 7.5 * np.ones(2))
    domain = box.tube(qd, vd, *MISMATCH_TUBE, a=ad)
    ns = 20_000 if quick else 100_000
    _progress(progress, f"design for masses ±{100 * MISMATCH_ERROR:g} % (min_bound, {rate:g} Hz)")
    bounds = acceleration_bounds(robot, domain, samples=ns, validate=ns, seed=0)
    design = ctpdc.design(robot, domain=domain, bounds=bounds, law="acceleration", rate=rate, alpha=MISMATCH_ALPHA,
                          formulation="cube", inertia_error=MISMATCH_ERROR, objective="min_bound")
    if design.ultimate is None:
        raise SolverError(f"the ±{100 * MISMATCH_ERROR:g} % design is {design.status}: no bound")
    P = np.asarray(design.P, float)
    d = np.asarray(MISMATCH_E0_DIRECTION, float)
    e0 = d * math.sqrt(MISMATCH_E0_FRACTION * float(design.roa["level"]) / float(d @ P @ d))
    qd0, vd0, _ = traj.evaluate(0.0)
    q0, v0 = qd0 - e0[:2], vd0 - e0[2:]
    fast = closed_loop_speed(sc, design)
    a = fast / math.sqrt(2.0)
    ctrls = {MISMATCH_CT: ComputedTorque.paper(robot),
             MISMATCH_FAST: ComputedTorque.from_poles(robot, [complex(-a, a), complex(-a, -a)] * robot.n),
             MISMATCH_PDC: PDCComputedTorque(robot, design)}
    runs, logs = {}, {}
    for s in MISMATCH_SCALES:
        plant = robot if s == 1.0 else robot.with_inertia_scale(s)
        runs[s], logs[s] = {}, {}
        for label, ctrl in ctrls.items():
            _progress(progress, f"simulate {label}, masses ×{s:g}")
            lg = simulate(plant, ctrl, traj, t_final=t_final, dt=dt, control_rate=rate, q0=q0, v0=v0)
            runs[s][label], logs[s][label] = mismatch_run(lg, P, design.ultimate.level), lg
    speed = {MISMATCH_CT: 6 * math.sqrt(2), MISMATCH_FAST: fast, MISMATCH_PDC: fast}
    return MismatchResult(design=design, e0=e0, e0_level=float(e0 @ P @ e0), speed=speed, runs=runs, logs=logs, rate=rate,
                          dt=dt, t_final=t_final)


def mismatch_report(res: MismatchResult) -> str:
    """Section 7 of the report (markdown): the ±20 % design, its bound, the runs and the issue's target."""
    lines: list[str] = []
    add = lines.append
    d, ub = res.design, res.design.ultimate
    dom = d.domain
    add(f"## 7. Masses ±{100 * MISMATCH_ERROR:g} %: a certified ultimate bound (issue #18)\n")
    add(f"Design: `ctpdc.design(rr, law='acceleration', rate={res.rate:g}, formulation='cube', "
        f"alpha={d.alpha:g}, inertia_error={MISMATCH_ERROR:g}, objective='min_bound')` on the tube "
        f"|e_i| ≤ {float(dom.e_max[0]):g} rad, |ė_i| ≤ {float(dom.edot_max[0]):g} rad/s around the paper's "
        f"trajectory (one period, desired accelerations included), inside |q| ≤ π, |v| ≤ 7.5 rad/s: every link's "
        f"ten inertial parameters within ±{100 * MISMATCH_ERROR:g} % of the URDF's. Status {d.status}; "
        f"{ub.text()}. The error box holds the ellipsoid {{V ≤ V∞}}: {ub.covered}. "
        "Sections 5–6's designs certify decay to zero for the nominal model only.\n")
    e0 = ", ".join(f"{x:.4g}" for x in res.e0)
    add(f"Runs: {res.t_final:g} s at {res.rate:g} Hz (ZOH, plant RK4 dt = {res.dt:g} s) from ē(0) = [{e0}] "
        f"(ē(0)ᵀPē(0) = {res.e0_level:.4g} ≤ c = {float(d.roa['level']):.4g}: inside the certified set), "
        "the plant's masses and inertias scaled (`Robot.with_inertia_scale`), both controllers on the nominal "
        f"model. Classical CT: the paper's gain (fastest mode {res.speed[MISMATCH_CT]:.4g} 1/s); the design's "
        f"fastest frozen mode on the trajectory is {res.speed[MISMATCH_PDC]:.4g} 1/s (its rate disk allows "
        f"{d.options['speed'] * res.rate:.4g}); '{MISMATCH_FAST}' has poles −a ± ai on both joints at that "
        "|λ| (a = |λ|/√2), the same bandwidth. Entry (the design's runs): the first instant with ēᵀPē ≤ V∞.\n")
    b = ", ".join(f"{x:.4g}" for x in res.bound)
    add(f"| masses × | controller | RMS ‖e‖ from {NOISE_START:g} s [rad] | ∫‖τ‖²dt [N²m²s] | peak \\|τ1\\|, "
        f"\\|τ2\\| [N·m] | enters ēᵀPē ≤ V∞ at [s] | max \\|e_i\\| after entry [rad] (bound [{b}]) | stays in |")
    add("|---|---|---|---|---|---|---|---|")
    for s, per in res.runs.items():
        for label, run in per.items():
            m = run.metrics
            worst = ", ".join(_fmt(x, ".3e") for x in run.max_after_entry)
            cert = f"{_fmt(run.entry, '.3f')} | {worst} | {run.stays}" if label == MISMATCH_PDC else "— | — | —"
            add(f"| {s:g} | {label} | {m.rms_error_after:.3e} | {m.torque_energy:.1f} | {m.peak_torque[0]:.2f}, "
                f"{m.peak_torque[1]:.2f} | {cert} |")
    add(f"\n### Targets with masses ±{100 * MISMATCH_ERROR:g} % (issue #18)\n")
    for s, per in res.runs.items():
        if s == 1.0:
            continue
        ap, ac = per[MISMATCH_PDC].metrics.rms_error_after, per[MISMATCH_CT].metrics.rms_error_after
        af = per[MISMATCH_FAST].metrics.rms_error_after
        add(f"- **masses ×{s:g}**: RMS ‖e‖ from {NOISE_START:g} s no worse than classical CT — "
            f"{_yes(res.no_worse(s))} ({ap:.3e} vs {ac:.3e} rad, ratio {ap / ac:.3g}); no worse than classical CT "
            f"at the design's fastest mode — {_yes(res.no_worse(s, MISMATCH_FAST))} ({af:.3e} rad, ratio {ap / af:.3g}); "
            "measured |e_i| after entry "
            f"inside the certified bound — {_yes(res.inside(s))}; ∫‖τ‖²dt "
            f"{per[MISMATCH_PDC].metrics.torque_energy:.1f} vs {per[MISMATCH_CT].metrics.torque_energy:.1f} and "
            f"{per[MISMATCH_FAST].metrics.torque_energy:.1f} N²m²s, peak |τ| {max(per[MISMATCH_PDC].metrics.peak_torque):.1f} "
            f"vs {max(per[MISMATCH_CT].metrics.peak_torque):.1f} and {max(per[MISMATCH_FAST].metrics.peak_torque):.1f} N·m.")
    add(f"Classical CT at the design's fastest mode puts all {len(res.e0)} modes there; the design "
        "has that mode only at some states and slower ones elsewhere, so the bandwidth-matched CT rejects the "
        "mismatch better at the cost of the torque above.\n")
    return "\n".join(lines)

def _fmt(x, spec=".4g"):
    return "n/a" if x is None or (isinstance(x, float) and math.isnan(x)) else format(x, spec)


def _progress(progress, msg):
    if progress:
        import sys
        print(f"[demo] {msg}", file=sys.stderr, flush=True)


def run_demo(out_dir, *, quick: bool = False, progress: bool = False) -> DemoResult:
    """Run the paper's RR example end to end into ``out_dir`` (created); return a :class:`DemoResult`.

    ``quick``: 6 s runs at 1 kHz (dt 1 ms), fewer verification samples, no Theorem-1 design and
    no independent ZOH reference; the full run uses 10 s at 2 kHz (dt 0.5 ms). Section 6 (1 kHz)
    runs for the same duration; quick runs there use fewer bound and verification samples, no α
    bisection and no 2 kHz runs, and reuse section 5's 1 kHz runs.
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
        design = ctpdc.design(robot, domain=domain, law="torque", formulation="vertex", alpha=0.5, mu=200.0, e0=e0,
                              bounds=bounds)
        t_design = time.perf_counter() - t0
        certified = bool(design.certified)
        design_source = (f"ctpdc.design: vertex, inertia={design.inertia}, μ = {_fmt(design.mu)}, "
                         f"status {design.status}; {design.headline()}")
        if not quick:
            _progress(progress, "design (Theorem 1 as printed: inertia ignored)")
            design_thm1 = ctpdc.design(robot, domain=domain, law="torque", formulation="vertex", inertia="ignore",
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

    # 6. at 1 kHz ----------------------------------------------------------------
    reuse = {s: {CLASSICAL: logs[s]["classical CT"], PAPER: logs[s]["proposed PDC-CT"]} for s in ("nominal", "noise")}
    at_rate, rate_logs = None, None
    try:
        at_rate, rate_logs = _at_rate(out, design, quick=quick, t_final=t_final, reuse=reuse, reuse_at=(rate, dt),
                                      progress=progress)
        _rate_report(add, at_rate, design, rate)
    except Exception as exc:  # noqa: BLE001 - the demo reports what failed and carries on
        add(f"## 6. The paper's RR at 1 kHz\n\nNot available: {type(exc).__name__}: {exc}\n")

    # 7. masses ±20 % ----------------------------------------------------------------
    mismatch = None
    try:
        mismatch = run_mismatch(quick=quick, t_final=t_final, progress=progress)
        add(mismatch_report(mismatch))
    except Exception as exc:  # noqa: BLE001 - the demo reports what failed and carries on
        add(f"## 7. Masses ±{100 * MISMATCH_ERROR:g} %: a certified ultimate bound\n\nNot available: "
            f"{type(exc).__name__}: {exc}\n")

    # 8. plots ------------------------------------------------------------------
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
    if rate_logs is not None:
        r = at_rate.rate
        t_ref = np.arange(int(round(at_rate.t_final * r)) + 1) / r
        e_ref = np.r_[0.0, np.cumsum(np.sum(trajectory_torque(robot, traj, t_ref[:-1]) ** 2, axis=1)) / r]
        figs += [
            plot_errors(rate_logs["nominal"], out / "rate_errors_1khz.png", band=BAND,
                        title=f"tracking error and V(ē) at {r:g} Hz, no noise (each design's own P)"),
            plot_energy(rate_logs, out / "rate_energy_1khz.png", reference=(t_ref, e_ref), noise_start=NOISE_START,
                        title=f"cumulative ∫‖τ‖² at {r:g} Hz (dashed: the trajectory's own torque)"),
            plot_torques(rate_logs["nominal"], out / "rate_torques_1khz.png", title=f"applied torques at {r:g} Hz, no noise"),
        ]
    if mismatch is not None:
        mlogs = {f"{label}, masses ×{s:g}": mismatch.logs[s][label] for s in MISMATCH_SCALES if s != 1.0
                 for label in (MISMATCH_CT, MISMATCH_PDC)}
        figs.append(plot_joint_errors(mlogs, out / "mismatch_errors.png", mismatch.bound,
                                      title=f"|e_i| with masses ±{100 * MISMATCH_ERROR:g} % (dashed: the certified bound)"))
    add("## 8. Figures\n")
    for f in figs:
        add(f"![{f.stem}]({f.name})")
    add("")

    # 9. zero-order hold ----------------------------------------------------------
    _progress(progress, "zero-order-hold scaling")
    zoh = []
    rates = (500.0, 1000.0, 2000.0, 4000.0) if not quick else (1000.0, 2000.0)
    for r in rates:
        lg = simulate(robot, classical, traj, t_final=10.0, dt=1.0 / r, control_rate=r, q0=Q0, v0=V0)
        ours = float(np.abs(lg.e[lg.t >= 5.0]).max())
        ref = zoh_reference_error(r) if (not quick and r <= 2000.0) else math.nan
        zoh.append((r, ours, ref))
    add("## 9. Error left by the zero-order hold (classical CT, no noise)\n")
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
                      zoh=tuple(zoh), wall_time=wall, at_rate=at_rate,
                      mismatch=mismatch)
