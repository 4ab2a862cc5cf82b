"""Benchmark: one `ctpdc.factorize` call against the raw Pinocchio calls it makes.

For each built-in robot, seeded random pairs (x, x_d) over the full joint and
velocity limits. "raw" replays exactly the Pinocchio calls factorize made for
each pair (computeRNEADerivatives at the same nodes, rnea at both ends) in a
bare loop over precomputed inputs, in the same run. Prints time per call,
the ratio, node counts and the worst relative identity residual.

    python benchmarks/factorization.py [--pairs 200] [--robots rr ur5 ...]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import pinocchio as pin

import ctpdc
from ctpdc.factorization import gauss_legendre, initial_nodes, _next_nodes


def raw_inputs(robot, f, q, v, qd, vd):
    """The node points of every rule factorize evaluated for this pair."""
    dq, dv = qd - q, vd - v
    m = initial_nodes(dq)
    pts = []
    counts = [m]
    while counts[-1] != f.nodes:
        counts.append(_next_nodes(counts[-1]))
        if counts[-1] > f.nodes:
            raise RuntimeError("node sequence mismatch")
    for c in counts:
        s, _ = gauss_legendre(c)
        pts.extend(zip(q + s[:, None] * dq, v + s[:, None] * dv))
    return [(np.ascontiguousarray(a), np.ascontiguousarray(b)) for a, b in pts]


def bench(name, pairs, seed=0, repeats=3):
    robot = ctpdc.load_robot(name)
    rng = np.random.default_rng(seed)
    Q, V = robot.random_states(pairs, rng)
    Qd, Vd = robot.random_states(pairs, rng)
    fs = [ctpdc.factorize(robot, Q[i], V[i], Qd[i], Vd[i]) for i in range(pairs)]
    inputs = [raw_inputs(robot, fs[i], Q[i], V[i], Qd[i], Vd[i]) for i in range(pairs)]
    model, data, zero = robot.model, robot.model.createData(), np.zeros(robot.n)
    t_ours, t_raw = np.inf, np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        for i in range(pairs):
            ctpdc.factorize(robot, Q[i], V[i], Qd[i], Vd[i])
        t_ours = min(t_ours, time.perf_counter() - t0)
        t0 = time.perf_counter()
        for i in range(pairs):
            for qs, vs in inputs[i]:
                pin.computeRNEADerivatives(model, data, qs, vs, zero)
            pin.rnea(model, data, Qd[i], Vd[i], zero)
            pin.rnea(model, data, Q[i], V[i], zero)
        t_raw = min(t_raw, time.perf_counter() - t0)
    nodes = np.array([f.nodes for f in fs])
    evals = np.array([f.evaluations for f in fs])
    rel = max(f.residual / (np.linalg.norm(f.dN) + 1e-6) for f in fs)
    return dict(robot=name, n=robot.n, us_ours=1e6 * t_ours / pairs, us_raw=1e6 * t_raw / pairs,
                ratio=t_ours / t_raw, nodes_med=int(np.median(nodes)), nodes_max=int(nodes.max()),
                evals_med=int(np.median(evals)), rel_residual=rel)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pairs", type=int, default=200)
    ap.add_argument("--robots", nargs="*", default=list(ctpdc.builtin_robots()))
    args = ap.parse_args()
    print(f"{'robot':16s} {'n':>2s} {'factorize us':>13s} {'raw pin us':>11s} {'ratio':>6s} "
          f"{'nodes med/max':>14s} {'calls med':>9s} {'max rel resid':>13s}")
    for name in args.robots:
        r = bench(name, args.pairs)
        print(f"{r['robot']:16s} {r['n']:2d} {r['us_ours']:13.1f} {r['us_raw']:11.1f} {r['ratio']:6.2f} "
              f"{r['nodes_med']:>6d}/{r['nodes_max']:<7d} {r['evals_med']:9d} {r['rel_residual']:13.1e}")


if __name__ == "__main__":
    main()
