"""Benchmark of the synthesis stage (issue 4): build / solve / total time per formulation.

    python benchmarks/synthesis.py            # RR (all formulations) + cube on UR5 and Panda
    python benchmarks/synthesis.py --rr-only

RR uses the analytic sector bounds of the paper's arm (DESIGN.md §8, closed form,
so "bounds excluded" is exact); UR5 and Panda use ``ctpdc.sector_bounds`` and
``ctpdc.embedding.mass_model`` over their joint and velocity limits (their time is
printed separately). Peak memory is the process's ru_maxrss.
"""

from __future__ import annotations

import argparse
import resource
import sys
import time

import numpy as np

import ctpdc
from ctpdc.embedding.convex import ConvexModel
from ctpdc.synthesis import StoredMassModel, design

RR_ENTRIES = [(0, 0, 0), (0, 0, 1), (1, 0, 0), (1, 0, 1), (0, 1, 0), (0, 1, 1), (1, 1, 0)]
#: exact ranges of −N1, −N2 of the RR arm over q ∈ [−π, π]², |v| ≤ 5 (closed form, DESIGN.md §8)
RR_BOUNDS = np.array([29.43, 47.31, 5.0, 10.0, 9.81, 22.31, 5.0])
RR_E0 = np.array([-1.0, -1.2121, -2.7268, -2.2272])


def peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def rr_setup():
    model = ConvexModel.from_entries(2, RR_ENTRIES, -RR_BOUNDS, RR_BOUNDS)
    m1 = m2 = 2.0
    a1 = a2 = 0.5
    Mc = np.array([[(m1 + m2) * a1 ** 2 + m2 * a2 ** 2, m2 * a2 ** 2], [m2 * a2 ** 2, m2 * a2 ** 2]])
    H = np.array([[[2 * m2 * a1 * a2, m2 * a1 * a2], [m2 * a1 * a2, 0.0]]])
    mass = StoredMassModel(M_const=Mc, H=H, lower=[-1.0], upper=[1.0], names=("cos q2",))
    dom = ctpdc.Domain([-np.pi] * 2, [np.pi] * 2, [-5.0] * 2, [5.0] * 2)
    return model, mass, dom


def line(name, d, total, extra=""):
    lm = ", ".join(f"{g['count']}×{g['size']}" for g in d.options["lmis"])
    print(f"{name:<34s} status {d.status:<9s} certified {str(d.certified):<5s} build {d.build_time:7.3f} s  "
          f"solve {d.solve_time:7.3f} s  total {total:7.3f} s  LMIs {d.options['lmi_count']} ({lm})  "
          f"vars {d.options['variables']}  worst eig {d.check.get('worst', float('nan')):.3e}  "
          f"peak {peak_mb():.0f} MB {extra}", flush=True)


def run(name, **kw):
    t = time.perf_counter()
    d = design(law="torque", **kw)
    line(name, d, time.perf_counter() - t)
    return d


def bench_rr():
    model, mass, dom = rr_setup()
    common = dict(model=model, domain=dom, alpha=0.5, mu=200.0, e0=RR_E0)
    print("== RR (paper's example, alpha = 0.5, mu = 200), bounds excluded ==")
    dv = run("vertex / ignore", formulation="vertex", inertia="ignore", **common)
    run("paper / ignore", formulation="paper", inertia="ignore", **common)
    run("cube / ignore", formulation="cube", inertia="ignore", **common)
    for form in ("reduced", "full"):
        run(f"vertex / descriptor ({form})", formulation="vertex", inertia="descriptor", mass_model=mass,
            descriptor_form=form, **common)
        run(f"cube / descriptor ({form})", formulation="cube", inertia="descriptor", mass_model=mass,
            descriptor_form=form, **common)
    ratio = dv.build_time / dv.solve_time
    print(f"vertex/ignore: build / solver time = {ratio:.3f} (target <= 2)")


def arm_models(robot, dom, samples):
    t = time.perf_counter()
    bounds = ctpdc.sector_bounds(robot, dom, samples=samples, validate=samples, seed=0)
    tb = time.perf_counter() - t
    t = time.perf_counter()
    mass = ctpdc.embedding.mass_model(robot, dom, samples=samples // 5, validate=samples // 5, seed=0)
    tm = time.perf_counter() - t
    return bounds, mass, tb, tm


def bench_arm(name, samples):
    robot = ctpdc.load_robot(name)
    dom = ctpdc.Domain.from_robot(robot)
    bounds, mass, tb, tm = arm_models(robot, dom, samples)
    print(f"== {name}: n = {robot.n}, joint and velocity limits: p = {bounds.p} scheduled entries, "
          f"r = {mass.r} mass parameters (vertices PD: {mass.positive_definite}, min eigenvalue "
          f"{mass.min_vertex_eigenvalue:.3g}); sector_bounds {tb:.1f} s, mass_model {tm:.1f} s "
          "(not in the figures below) ==", flush=True)
    run(f"{name} cube / ignore", robot=robot, bounds=bounds, domain=dom, formulation="cube", inertia="ignore",
        alpha=0.5)
    e0 = np.concatenate([np.full(robot.n, 0.1), np.full(robot.n, 0.5)])  # 0.1 rad, 0.5 rad/s per joint
    d = run(f"{name} cube / ignore, min mu", robot=robot, bounds=bounds, domain=dom, formulation="cube",
            inertia="ignore", alpha=0.5, e0=e0, objective="min_mu")
    print(f"  smallest certified input bound from e0 = [0.1 rad; 0.5 rad/s]: mu = {d.mu:.4g}", flush=True)
    try:
        run(f"{name} cube / descriptor", robot=robot, bounds=bounds, domain=dom, mass_model=mass,
            formulation="cube", inertia="descriptor", alpha=0.5)
        return
    except ctpdc.ModelError as exc:
        print(f"{name} cube / descriptor over the limits: refused: {exc}", flush=True)
    # the descriptor needs a PD mass box: shrink the joint box about its center until it is
    c = 0.5 * (dom.q_lower + dom.q_upper)
    h = 0.5 * (dom.q_upper - dom.q_lower)
    for frac in (0.25, 0.1, 0.05):
        sub = ctpdc.Domain(c - frac * h, c + frac * h, dom.v_lower, dom.v_upper)
        b2, m2, _, _ = arm_models(robot, sub, samples)
        if not m2.positive_definite:
            print(f"  {frac:.0%} of the joint range: mass box not PD (min vertex eigenvalue "
                  f"{m2.min_vertex_eigenvalue:.3g})", flush=True)
            continue
        print(f"  {frac:.0%} of the joint range (full velocity limits): p = {b2.p}, r = {m2.r}", flush=True)
        for form in ("reduced", "full"):
            run(f"{name} cube / descriptor {form} ({frac:.0%} box)", robot=robot, bounds=b2, domain=sub,
                mass_model=m2, formulation="cube", inertia="descriptor", alpha=0.5, descriptor_form=form)
        return


def cvxpy_reference():
    """The same vertex problem through cvxpy's canonicalization, for comparison."""
    from ctpdc.synthesis import build_problem
    model, _, _ = rr_setup()
    prob = build_problem(model, formulation="vertex", alpha=0.5, mu=200.0, e0=RR_E0)
    cvx, _ = prob.to_cvxpy()
    t = time.perf_counter()
    cvx.solve(solver="CLARABEL")
    tot = time.perf_counter() - t
    print(f"reference: vertex/ignore via cvxpy: status {cvx.status}, compilation {cvx.compilation_time:.3f} s, "
          f"solver {cvx.solver_stats.solve_time:.3f} s, total {tot:.3f} s (ctpdc assembles the conic data itself)")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rr-only", action="store_true")
    ap.add_argument("--robots", default="ur5,panda")
    ap.add_argument("--samples", type=int, default=20000, help="sector-bound samples for the arms")
    a = ap.parse_args(argv)
    bench_rr()
    cvxpy_reference()
    if not a.rr_only:
        for name in a.robots.split(","):
            bench_arm(name.strip(), a.samples)
    print(f"peak memory (ru_maxrss) {peak_mb():.0f} MB")


if __name__ == "__main__":
    sys.exit(main())
