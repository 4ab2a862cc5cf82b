"""Designs for the robot's control rate with the acceleration-unit law (issue #15, synthesis side).

For each arm: ``ctpdc.design(robot, law="acceleration", rate=R, alpha=α, formulation="cube")``
over a tube around the config's desired trajectory (``configs/<arm>.toml`` [simulate.trajectory],
sampled over one period; e_max 0.1 rad, edot_max 0.5 rad/s), and for the paper's RR over its
box with velocities ±7.5 rad/s (DESIGN.md §9's note), both at 1 kHz (UR5 500 Hz). Prints one
row per arm: status, design time (bounds + LMIs + solve), p, the fastest frozen mode found
|λ|·T, the slowest frozen decay, cond(X).

    python benchmarks/rate_designs.py                 # rr panda ur5 xarm7 kinova
    python benchmarks/rate_designs.py panda --alpha 3 --json out.json
    python benchmarks/rate_designs.py rr --alpha 0.5 --roa     # e0 (config q0, v0) in the certified set
    python benchmarks/rate_designs.py ur5 --objective min_gain  # the smallest noise power the gains inject
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

import ctpdc
from ctpdc.config import builtin_configs, load_config
from ctpdc.simulation.trajectory import trajectory_from_config

#: Control rate of each arm's torque interface [Hz] (UR5's: 500 Hz).
RATES = {"ur5": 500.0}
E_MAX, EDOT_MAX = 0.1, 0.5


def domain_for(robot, name: str):
    """The design domain: RR's box with ±7.5 rad/s, else the tube around the config's trajectory."""
    if name == "rr":
        v = 7.5 * np.ones(robot.n)
        return ctpdc.Domain.from_robot(robot, v_lower=-v, v_upper=v), "box, |v| <= 7.5 rad/s"
    traj = trajectory_from_config(load_config(builtin_configs()[name]).simulate.trajectory, robot.n)
    freq = np.asarray(getattr(traj, "frequency", 0.0), float)  # sines: [rad/s]; one period of the slowest
    period = 2 * np.pi / float(freq[freq > 0].min()) if np.any(freq > 0) else 10.0
    q, v, _ = traj.evaluate(np.linspace(0.0, period, 2001))
    return ctpdc.Domain.from_robot(robot).tube(q, v, E_MAX, EDOT_MAX), f"tube e<={E_MAX}, edot<={EDOT_MAX}"


def initial_error(robot, name: str):
    """(e0 (2n,), desired range) from the config's trajectory and [simulate] q0, v0 (rr: the paper's)."""
    cfg = load_config(builtin_configs()["rr_paper" if name == "rr" else name])
    traj = trajectory_from_config(cfg.simulate.trajectory, robot.n)
    qd0, vd0, _ = traj.evaluate(0.0)
    q0, v0 = np.asarray(cfg.simulate.q0, float), np.asarray(cfg.simulate.v0, float)
    return np.concatenate([qd0 - q0, vd0 - v0]), traj.range(cfg.simulate.t_final)


def run(name: str, alpha: float, speed: float, formulation: str, roa: bool = False,
        objective: str = "feasibility") -> dict:
    robot = ctpdc.load_robot(name)
    rate = RATES.get(name, 1000.0)
    domain, what = domain_for(robot, name)
    extra = {}
    if roa:
        e0, rng = initial_error(robot, name)
        extra = {"e0": e0, "roa": True, "desired_range": rng}
    t0 = time.perf_counter()
    d = ctpdc.design(robot, domain=domain, law="acceleration", rate=rate, alpha=alpha, speed=speed,
                     formulation=formulation, objective=objective, **extra)
    wall = time.perf_counter() - t0
    fm = d.options.get("frozen_modes") or {}
    return {"robot": name, "n": robot.n, "rate": rate, "alpha": alpha, "domain": what, "status": d.status,
            "certified": d.certified, "design_s": wall, "bounds_s": d.bounds_info.get("timings", {}).get("total_s")
            if isinstance(d.bounds_info.get("timings"), dict) else None,
            "solve_s": d.solve_time, "build_s": d.build_time, "p": d.model.p, "formulation": d.formulation,
            "fastest_lambda_T": fm.get("max_abs_T"), "slowest_decay": fm.get("min_decay"),
            "cond_X": d.check.get("cond_X"), "e0_inside": d.roa.get("e0_inside"), "message": d.message,
            "held_alpha_T": (d.options.get("held") or {}).get("alpha_T"),
            "gain_bound": (d.options.get("gain_bound") or {}).get("bound")}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("robots", nargs="*", default=["rr", "panda", "ur5", "xarm7", "kinova"])
    ap.add_argument("--alpha", type=float, default=3.0, help="decay rate [1/s]")
    ap.add_argument("--speed", type=float, default=0.3, help="|λ|·T bound")
    ap.add_argument("--formulation", default="cube")
    ap.add_argument("--roa", action="store_true", help="e0 from the config's q0, v0 inside the certified set")
    ap.add_argument("--objective", default="feasibility", help="the design's objective (e.g. min_gain)")
    ap.add_argument("--json", help="write the rows here")
    args = ap.parse_args(argv)
    rows = []
    print("| robot | rate Hz | alpha | p | status | design s (solve s) | max |λ|T | min decay 1/s | cond X | e0 inside |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for name in args.robots:
        r = run(name, args.alpha, args.speed, args.formulation, args.roa, args.objective)
        rows.append(r)
        fmt = lambda x, f: "n/a" if x is None else format(x, f)  # noqa: E731
        print(f"| {name} | {r['rate']:g} | {r['alpha']:g} | {r['p']} | {r['status']}"
              f"{'' if r['certified'] else ' (not certified)'} | {r['design_s']:.1f} ({r['solve_s']:.1f}) | "
              f"{fmt(r['fastest_lambda_T'], '.3f')} | {fmt(r['slowest_decay'], '.2f')} | {fmt(r['cond_X'], '.3g')} | "
              f"{r['e0_inside']} |",
              flush=True)
        if not r["certified"]:
            print("   ", r["message"], flush=True)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(rows, fh, indent=1)


if __name__ == "__main__":
    main()
