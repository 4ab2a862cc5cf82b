"""Benchmark: one `ctpdc.factorize` call against the raw Pinocchio calls it makes.

For each built-in robot, seeded random pairs (x, x_d) over the full joint and
velocity limits. "raw" replays exactly the Pinocchio calls factorize made for
each pair (computeRNEADerivatives at the same nodes, node k on the k-th of as many
pin.Data objects as factorize holds, rnea at both ends) in a bare loop over
precomputed inputs, in the same run. factorize (ctpdc.dynamics) evaluates node k of
a pass in its own Data (so it never copies a derivative matrix inside the loop);
"1-Data" replays the same calls on a single Data, which is cheaper by the cache
misses of touching T Data objects, and its ratio is printed too. Ratios are medians over interleaved blocks (ours, then
raw, on the same pairs), so that machine noise hits both sides alike. Prints
time per call, both ratios, node counts and the worst relative identity residual.

    python benchmarks/factorization.py [--pairs 200] [--robots rr ur5 ...] [--numpy]

With ctpdc._kernels built (pip install with a C compiler) the hot path's sums,
estimate and residual run in C; ``--numpy`` times the numpy fallback instead.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import pinocchio as pin

import ctpdc
import ctpdc.dynamics as fz
from ctpdc.dynamics import gauss_legendre, initial_nodes, next_nodes


def raw_inputs(robot, f, q, v, qd, vd, datas):
    """(Data, q, v) of every node factorize evaluated for this pair: the first
    pass runs rules m and m' on datas[0:m+m'], each later pass on datas[0:m'']."""
    dq, dv = qd - q, vd - v
    m = initial_nodes(dq)
    pts = []
    counts = [m]
    while counts[-1] != f.nodes:
        counts.append(next_nodes(counts[-1]))
        if counts[-1] > f.nodes:
            raise RuntimeError("node sequence mismatch")
    passes = [counts[:2]] + [[c] for c in counts[2:]]
    for p in passes:
        s = np.concatenate([gauss_legendre(c)[0] for c in p])
        pts.extend(zip(datas, q + s[:, None] * dq, v + s[:, None] * dv))
    return [(d, np.ascontiguousarray(a), np.ascontiguousarray(b)) for d, a, b in pts]


def bench(name, pairs, seed=0, blocks=15):
    robot = ctpdc.load_robot(name)
    rng = np.random.default_rng(seed)
    Q, V = robot.random_states(pairs, rng)
    Qd, Vd = robot.random_states(pairs, rng)
    fs = [ctpdc.factorize(robot, Q[i], V[i], Qd[i], Vd[i]) for i in range(pairs)]
    datas = [robot.model.createData() for _ in range(max(f.evaluations for f in fs))]  # ≥ any pass
    inputs = [raw_inputs(robot, fs[i], Q[i], V[i], Qd[i], Vd[i], datas) for i in range(pairs)]
    model, data, zero = robot.model, robot.model.createData(), np.zeros(robot.n)
    inputs1 = [[(data, a, b) for _, a, b in inp] for inp in inputs]  # the same calls on one Data
    factorize, rnea_d, rnea = ctpdc.factorize, pin.computeRNEADerivatives, pin.rnea

    def replay(calls):
        t = time.perf_counter()
        for i in range(pairs):
            for d, qs, vs in calls[i]:
                rnea_d(model, d, qs, vs, zero)
            rnea(model, data, Qd[i], Vd[i], zero)
            rnea(model, data, Q[i], V[i], zero)
        return time.perf_counter() - t

    ours, raw, raw1 = [], [], []
    for _ in range(blocks):
        t0 = time.perf_counter()
        for i in range(pairs):
            factorize(robot, Q[i], V[i], Qd[i], Vd[i])
        ours.append(time.perf_counter() - t0)
        raw.append(replay(inputs))
        raw1.append(replay(inputs1))
    ours, raw, raw1 = map(np.array, (ours, raw, raw1))
    nodes = np.array([f.nodes for f in fs])
    evals = np.array([f.evaluations for f in fs])
    rel = max(f.residual / (np.linalg.norm(f.dN) + 1e-6) for f in fs)
    return dict(robot=name, n=robot.n, us_ours=1e6 * ours.min() / pairs, us_raw=1e6 * raw.min() / pairs,
                ratio=float(np.median(ours / raw)), ratio_1data=float(np.median(ours / raw1)),
                nodes_med=int(np.median(nodes)), nodes_max=int(nodes.max()),
                evals_med=int(np.median(evals)), rel_residual=rel)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pairs", type=int, default=200)
    ap.add_argument("--blocks", type=int, default=15, help="interleaved timing blocks per robot")
    ap.add_argument("--robots", nargs="*", default=list(ctpdc.builtin_robots()))
    ap.add_argument("--numpy", action="store_true", help="time the numpy path (without ctpdc._kernels)")
    args = ap.parse_args()
    if args.numpy:
        fz._kernels = None
    print(f"hot path: {'C kernels (ctpdc._kernels)' if fz._kernels is not None else 'numpy'}")
    print(f"{'robot':16s} {'n':>2s} {'factorize us':>13s} {'raw pin us':>11s} {'ratio':>6s} {'1-Data':>6s} "
          f"{'nodes med/max':>14s} {'calls med':>9s} {'max rel resid':>13s}")
    for name in args.robots:
        r = bench(name, args.pairs, blocks=args.blocks)
        print(f"{r['robot']:16s} {r['n']:2d} {r['us_ours']:13.1f} {r['us_raw']:11.1f} {r['ratio']:6.2f} "
              f"{r['ratio_1data']:6.2f} "
              f"{r['nodes_med']:>6d}/{r['nodes_max']:<7d} {r['evals_med']:9d} {r['rel_residual']:13.1e}")


if __name__ == "__main__":
    main()
