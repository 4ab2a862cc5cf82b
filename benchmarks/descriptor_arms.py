"""Rigorous descriptor (cube) designs with the norm-bounded mass ball for UR5 and Panda.

    python benchmarks/descriptor_arms.py                      # UR5 and Panda over their limits box
    python benchmarks/descriptor_arms.py --mu                 # the same with the scenario's μ and e0
    python benchmarks/descriptor_arms.py --case ur5:box       # one case (prints one JSON line)
    python benchmarks/descriptor_arms.py --robots ur5 --domains box,tube

Per case: sector bounds (20,000 samples + refinement + 20,000 held-out), the mass model chosen by
``ctpdc.design`` (polytope when its vertices are positive definite, else the ball), a cube +
descriptor design with objective 'feasibility' and no input bound (μ = None, α = 0.5), then
``ctpdc.verify(design, robot, samples=100_000, seed=1)`` on the true closed loop.

Domains: ``box`` = the joint × velocity limits; ``tube`` = the tube of the robot's benchmark
scenario (configs/<robot>.toml trajectory over its t_final, |e| ≤ 0.2 rad, |ė| ≤ 1 rad/s);
``box10`` = 10 % of the limits box around its centre. Peak memory is the case process's ru_maxrss.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time

import numpy as np

ROBOTS = ("ur5", "panda")
DOMAINS = ("box",)
E_MAX, EDOT_MAX = 0.2, 1.0


def make_domain(name, kind):
    import ctpdc
    from ctpdc.scenario import load_scenario
    sc = load_scenario(name)
    box = ctpdc.Domain.from_robot(sc.robot)
    if kind == "box":
        return sc.robot, box
    if kind == "box10":
        c = 0.5 * (box.q_lower + box.q_upper)
        h = 0.05 * (box.q_upper - box.q_lower)
        return sc.robot, ctpdc.Domain(c - h, c + h, 0.1 * box.v_lower, 0.1 * box.v_upper)
    if kind == "tube":
        t = np.linspace(0.0, sc.config.simulate.t_final, 4001)
        qd, vd, _ = sc.trajectory.evaluate(t)
        return sc.robot, box.tube(qd, vd, E_MAX, EDOT_MAX)
    raise SystemExit(f"unknown domain {kind!r}")


def run_case(case: str, with_mu: bool = False) -> dict:
    import ctpdc
    from ctpdc.scenario import load_scenario
    from ctpdc.synthesis import design

    name, kind = case.split(":")
    robot, dom = make_domain(name, kind)
    sc = load_scenario(name)
    mu, e0 = (sc.config.design.mu, sc.e0) if with_mu else (None, None)
    t0 = time.perf_counter()
    bounds = ctpdc.sector_bounds(robot, dom, samples=20_000, validate=20_000, seed=0)
    t_bounds = time.perf_counter() - t0
    t1 = time.perf_counter()
    d = design(robot, law="torque", domain=dom, bounds=bounds, formulation="cube", alpha=0.5, mu=mu, e0=e0,
               objective="feasibility", diagnose=False)
    t_design = time.perf_counter() - t1
    out = {"case": case, "mu": mu, "n": robot.n, "p": d.model.p, "bounds_time_s": t_bounds, "design_time_s": t_design,
           "build_s": d.build_time, "solve_s": d.solve_time, "status": d.status, "certified": d.certified,
           "mass_model": d.options.get("mass_model"), "check_worst": d.check.get("worst"),
           "lmis": d.options.get("lmis"), "message": d.message}
    if d.certified:
        th = np.random.default_rng(0).uniform(d.model.lower, d.model.upper, (2000, d.model.p))
        out["gain_norm_max"] = float(np.linalg.norm(d.gain(th), ord=2, axis=(1, 2)).max())
        t2 = time.perf_counter()
        v = ctpdc.verify(d, robot, samples=100_000, seed=1)
        out.update({"verify_time_s": time.perf_counter() - t2, "worst_eigenvalue": v.worst_eigenvalue,
                    "violation_fraction": v.violation_fraction, "violations": v.true_decay.violations,
                    "plain_violations": v.true_plain.violations, "true_rate": v.true_rate,
                    "adversarial_worst": None if v.adversarial is None else v.adversarial.worst,
                    "adversarial_evaluations": None if v.adversarial is None else v.adversarial.evaluations,
                    "theta_outside": v.theta_outside, "mass_outside": v.mass_outside, "holds": v.holds})
    out["peak_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    return out


def show(r: dict) -> None:
    mm = r.get("mass_model") or {}
    kind = mm.get("kind")
    mass = f"ball (δ = {mm['delta']:.4f})" if kind == "ball" else str(kind)
    print(f"{r['case']:<12s} μ={r.get('mu')} n={r['n']} p={r['p']:<3d} mass {mass}  "
          f"status {r['status']:<9s} certified {str(r['certified']):<5s} design {r['design_time_s']:7.1f} s "
          f"(build {r['build_s']:.1f} s, solve {r['solve_s']:.1f} s; bounds {r['bounds_time_s']:.1f} s)  "
          f"peak {r['peak_mb']:.0f} MB", flush=True)
    if r["certified"]:
        print(f"{'':12s} verify 100,000 states seed 1: worst λ {r['worst_eigenvalue']:+.3e}, violations "
              f"{r['violations']} ({100 * r['violation_fraction']:.3f} %), plain V̇<0 violations "
              f"{r['plain_violations']}, adversarial worst {r['adversarial_worst']:+.3e} "
              f"({r['adversarial_evaluations']} evals), certified rate {r['true_rate']:.3f} 1/s, "
              f"θ outside {r['theta_outside']}, M outside mass model {r['mass_outside']}, {r['verify_time_s']:.0f} s; "
              f"max ‖F(θ)‖ {r['gain_norm_max']:.3g}",
              flush=True)
    else:
        print(f"{'':12s} {r['message']}", flush=True)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--case", help="ROBOT:DOMAIN, run in this process, print a JSON line")
    ap.add_argument("--robots", default=",".join(ROBOTS))
    ap.add_argument("--domains", default=",".join(DOMAINS))
    ap.add_argument("--mu", action="store_true", help="add the scenario's input bound μ with its e0 "
                    "(configs/<robot>.toml) instead of μ = None")
    a = ap.parse_args(argv)
    if a.case:
        print(json.dumps(run_case(a.case, a.mu), default=str), flush=True)
        return 0
    for name in a.robots.split(","):
        for kind in a.domains.split(","):
            p = subprocess.run([sys.executable, __file__, "--case", f"{name}:{kind}"] + (["--mu"] if a.mu else []),
                               capture_output=True, text=True)
            lines = [x for x in p.stdout.splitlines() if x.startswith("{")]
            if p.returncode or not lines:
                print(f"{name}:{kind} failed (exit {p.returncode}): {p.stderr.strip().splitlines()[-1:]}")
                continue
            show(json.loads(lines[-1]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
