"""Designs run at the robot's control rate against classical computed torque (issue #15, run side).

For each arm: the acceleration-law design at the arm's rate (the registry's; Panda, xArm7,
Kinova 1 kHz, UR5 500 Hz) over a tube around ``configs/<arm>.toml``'s trajectory
(:func:`design_for`, cached under /tmp/ctpdc_rate_designs), verified at that rate (true loop
and the held loop, :func:`ctpdc.verify`), then simulated at that rate from the config's
initial state, nominal and with the paper's measurement noise scaled per robot (its
amplitudes times the ratio of the arm's smallest joint range to RR's 2π), beside classical
CT (poles −6 ± 6i, −3 ± 3i alternating), plant RK4 at the config's dt or finer where the
drives' damping makes it stiff (a whole fraction of the period), no torque saturation (the peak is compared with the
URDF's effort limits instead). The noise is the paper's eq. 18 from t = 0 scaled by the ratio of
the arm's largest trajectory amplitude to the paper's RR trajectory's. Prints, per arm and
noise: RMS ‖e‖ over t ≥ 2 s, ∫‖τ‖² dt, peak |τ| / effort limit (worst joint), |λ|·T of the
fastest closed-loop mode on the trajectory; and the verification at the rate.

    python benchmarks/rate_run.py                     # panda ur5 xarm7 kinova
    python benchmarks/rate_run.py panda --t-final 4
    python benchmarks/rate_run.py ur5 kinova --objective min_gain   # the gains the noise sees, minimized
    python benchmarks/rate_run.py kinova --config   # the design `ctpdc design kinova` makes
    python benchmarks/rate_run.py panda --design design.json   # a design file (ctpdc design panda --out ...)
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import sys

import numpy as np

import ctpdc
from ctpdc.control import PDCComputedTorque

sys.path.insert(0, str(Path(__file__).resolve().parent))
import rate_designs  # noqa: E402  (the design domains, beside this script)

CACHE = Path("/tmp/ctpdc_rate_designs")


def domain_for(robot, name: str):
    """RR: its box with |v| <= 7.5 rad/s; else the tube around the config's trajectory (one
    period; |e| <= 0.1 rad, |ė| <= 0.5 rad/s): benchmarks/rate_designs.py's domains."""
    return rate_designs.domain_for(robot, name)[0]


#: Version of the designs in the cache (3: the held-loop margin of ctpdc.design with a rate, at the domain's states).
CACHE_VERSION = 3


def design_for(name: str, rate: float | None = None, alpha: float = 3.0, quiet: bool = True,
               objective: str = "feasibility", extra: dict | None = None, paper_noise: bool = False):
    """(robot, design): the acceleration-law cube design at ``rate`` (default: the registry's) with
    ``objective`` (and the design options ``extra``), loaded from the cache when present (one file
    per arm, rate, α, objective and options)."""
    from ctpdc.robot.registry import get_entry
    from ctpdc.synthesis import load_design

    robot = ctpdc.load_robot(name)
    rate = float(rate or get_entry(name).rate)
    tag = "".join(f"_{k}{v:g}" for k, v in sorted((extra or {}).items())) + ("_paper-noise" if paper_noise else "")
    extra = dict(extra or {}, **(paper_noise_scales(robot.n) if paper_noise else {}))
    path = CACHE / f"{name}_accel_{rate:g}Hz_a{alpha:g}_{objective}{tag}_v{CACHE_VERSION}.json"
    if path.is_file():
        return robot, load_design(path)
    t0 = time.perf_counter()
    d = ctpdc.design(robot, domain=domain_for(robot, name), law="acceleration", rate=rate, alpha=alpha,
                     formulation="cube", objective=objective, quiet=quiet, **extra)
    print(f"[{name}] design {time.perf_counter() - t0:.1f} s: {d.status}, certified {d.certified}", flush=True)
    CACHE.mkdir(parents=True, exist_ok=True)
    d.save(path)
    return robot, d


def noise_scale(sc) -> float:
    """The paper's eq. 18 noise scaled to the arm: its largest trajectory amplitude over RR's."""
    t = np.linspace(0.0, 2 * np.pi, 2001)
    ref = ctpdc.paper_trajectory().evaluate(t)[0]
    q = sc.trajectory.evaluate(t)[0]
    return float(np.ptp(q, axis=0).max() / np.ptp(ref, axis=0).max())


def paper_noise_scales(n: int) -> dict:
    """The paper's eq. 18 as objective min_gain's noise scales (standard deviations; the run's
    per-arm factor multiplies both and does not change the design): δq = 0.05 r on every joint,
    δv = sin(6πt) + r on even joints and a tenth of it on odd ones (r uniform in [−1, 1])."""
    sv = np.sqrt(0.5 + 1.0 / 3.0)
    return {"gain_noise_q": 0.05 / np.sqrt(3.0), "gain_noise_v": tuple(sv if i % 2 == 0 else 0.1 * sv for i in range(n))}


def design_for_config(name: str, overrides: dict | None = None, paper_noise: bool = False):
    """(robot, design) as ``ctpdc design NAME`` makes it (configs/<name>.toml: its bounds, domain, rate,
    roa and e0) with the [design] ``overrides`` {"design.key": value} (and the paper's noise scales for
    objective min_gain), cached like :func:`design_for`; prints the design's time (bounds + LMIs + held
    margin; not verify)."""
    from ctpdc.scenario import load_scenario, run_design
    from ctpdc.synthesis import load_design

    ov = dict(overrides or {})
    if paper_noise:
        ov.update({f"design.{k}": v for k, v in paper_noise_scales(ctpdc.load_robot(name).n).items()})
    tag = "".join(f"_{k.split('.', 1)[1]}{v if isinstance(v, str) else format(np.ravel(v)[0], 'g')}"
                  for k, v in sorted(ov.items()))
    path = CACHE / f"{name}_config{tag}_v{CACHE_VERSION}.json"
    sc = load_scenario(name, overrides={k: list(v) if isinstance(v, tuple) else v for k, v in ov.items()})
    if path.is_file():
        return sc.robot, load_design(path)
    t0 = time.perf_counter()
    _, d = run_design(sc)
    print(f"[{name}] config design {time.perf_counter() - t0:.1f} s: {d.status}, certified {d.certified}; "
          f"{d.message}", flush=True)
    CACHE.mkdir(parents=True, exist_ok=True)
    d.save(path)
    return sc.robot, d


def run(name: str, t_final: float, samples: int, adversarial: bool, objective: str = "feasibility",
        alpha: float = 3.0, extra: dict | None = None, paper_noise: bool = False,
        config: dict | None = None, design_file: str | None = None) -> list[dict]:
    """Verify and simulate one arm's design: :func:`design_for` (this script's domain, no roa), or with
    ``config`` (the [design] overrides, {} for none) :func:`design_for_config`, or the design file
    ``design_file`` (e.g. written by ``ctpdc design ARM --out FILE``)."""
    from ctpdc.scenario import classical_controller, closed_loop_speed, load_scenario
    from ctpdc.simulation import PaperNoise, simulate

    if design_file is not None:
        from ctpdc.synthesis import load_design
        robot, design = ctpdc.load_robot(name), load_design(design_file)
    elif config is None:
        robot, design = design_for(name, alpha=alpha, objective=objective, extra=extra, paper_noise=paper_noise)
    else:
        robot, design = design_for_config(name, config, paper_noise=paper_noise)
    rate = float(design.rate)
    t0 = time.perf_counter()
    v = ctpdc.verify(design, robot, samples=samples, adversarial=adversarial)
    t_verify = time.perf_counter() - t0
    sc = load_scenario(name)
    lam = closed_loop_speed(sc, design)
    print(f"\n== {name} (n = {robot.n}) at {rate:g} Hz: design {design.status}, certified {design.certified}, "
          f"α = {design.alpha:g} 1/s, p = {design.model.p}, design time {design.options.get('total_time', 0):.1f} s")
    print(f"   verify ({samples} states{' + adversarial' if adversarial else ''}, {t_verify:.1f} s): holds {v.holds}; "
          f"true-loop decay {v.true_rate:.3g} 1/s, θ outside the box at {v.theta_outside}; "
          + (v.held.summary().replace("\n", ";") if v.held is not None else "no held check"))
    print(f"   fastest closed-loop mode on the trajectory |λ| = {lam:.4g} 1/s: |λ|·T = {lam / rate:.3g}; "
          f"initial state: {sc.initial_state}")
    scale = noise_scale(sc)
    # plant step: the config's, or finer where the drives' viscous damping makes explicit RK4 stiff
    # (h · max D / λ_min(M(q0)) <= 1; xArm7's wrist: D/λ_min ≈ 7e4 1/s)
    stiff = float(np.max(np.asarray(robot.damping, float)) / np.linalg.eigvalsh(robot.mass_matrix(sc.q0))[0])
    dt_max = min(sc.config.simulate.dt, 1.0 / stiff) if stiff > 0 else sc.config.simulate.dt
    dt = (1.0 / rate) / np.ceil((1.0 / rate) / dt_max - 1e-9)
    print(f"   plant RK4 step {dt:.3g} s ({round(1.0 / (rate * dt))} per control period)")
    limits = np.asarray(robot.effort_limit, float)
    rows = []
    for noise in (None, PaperNoise(start=0.0, scale=scale)):
        for label, ctrl in (("classical CT", classical_controller(robot)), ("PDC", PDCComputedTorque(robot, design))):
            t1 = time.perf_counter()
            try:
                log = simulate(robot, ctrl, sc.trajectory, t_final=t_final, dt=dt, control_rate=rate,
                               q0=sc.q0, v0=sc.v0, noise=noise, seed=0)
            except ctpdc.SimulationError as exc:
                print(f"   {label:13s} {'noise x%.3g' % scale if noise else 'nominal':12s} DIVERGED: {exc}")
                rows.append({"robot": name, "controller": label, "noise": noise is not None, "diverged": True})
                continue
            late = log.t >= 2.0
            rms = float(np.sqrt(np.mean(log.e[late] ** 2)))
            energy = float(np.sum(log.tau[:-1] ** 2) / rate)
            peak = float((np.abs(log.tau).max(axis=0) / limits).max())
            rows.append({"robot": name, "controller": label, "noise": noise is not None, "rms": rms,
                         "energy": energy, "peak_over_limit": peak, "rate": rate, "lambda_T": lam / rate})
            print(f"   {label:13s} {'noise x%.3g' % scale if noise else 'nominal':12s} RMS e (t >= 2 s) {rms:.3e} rad  "
                  f"∫‖τ‖² {energy:10.4g}  peak |τ|/limit {peak:.3g}  ({time.perf_counter() - t1:.1f} s)")
        pdc, ct = rows[-1], rows[-2]
        if "rms" in pdc and "rms" in ct:
            print(f"   -> PDC / CT ({'noise' if noise else 'nominal'}): RMS {pdc['rms'] / ct['rms']:.3g}, "
                  f"∫‖τ‖² {pdc['energy'] / ct['energy']:.3g}")
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("robots", nargs="*", default=["panda", "ur5", "xarm7", "kinova"])
    ap.add_argument("--t-final", type=float, default=4.0, help="simulated time [s]")
    ap.add_argument("--samples", type=int, default=20000, help="verify's sampled states")
    ap.add_argument("--adversarial", action="store_true", help="also verify's adversarial search")
    ap.add_argument("--objective", default="feasibility", help="the design's objective (e.g. min_gain)")
    ap.add_argument("--alpha", type=float, default=3.0, help="the design's decay rate [1/s]")
    ap.add_argument("--gain-noise", choices=("default", "paper"), default="default", help=(
        "objective min_gain: the noise scales, the options' defaults or the paper's eq. 18 per joint "
        "(velocity noise alternating 1 and 0.1 over the joints, as the run's noise)"))
    ap.add_argument("--speed", type=float, help="the design's |λ|·T bound (default: the option's)")
    ap.add_argument("--config", action="store_true", help=(
        "design as `ctpdc design ARM` does (the config's bounds, domain, roa, e0), with --objective, "
        "--gain-noise and --set overriding its [design]"))
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help=(
        "with --config: a [design] key (TOML value), e.g. --set roa=true --set alpha=2.5"))
    ap.add_argument("--design", help="a design file to run (one robot), e.g. from `ctpdc design ARM --out FILE`")
    args = ap.parse_args(argv)
    for name in args.robots:
        extra = {} if args.speed is None else {"speed": args.speed}
        config = None
        if args.config:
            import tomllib
            config = {"design.objective": args.objective} if args.objective != "feasibility" else {}
            for item in args.set:
                key, value = item.split("=", 1)
                config[f"design.{key}"] = tomllib.loads(f"v = {value}")["v"]
        run(name, args.t_final, args.samples, args.adversarial, args.objective, args.alpha, extra,
            paper_noise=args.gain_noise == "paper", config=config, design_file=args.design)

if __name__ == "__main__":
    main()
