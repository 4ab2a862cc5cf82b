"""Sector-bounds throughput against the raw Pinocchio derivative-call rate, and refinement on Panda.

    python benchmarks/bounds.py                 # RR, UR5, Panda; 1 and 2 cores; Panda refinement
    python benchmarks/bounds.py --robots rr --samples 200000 --no-refine

For each robot, in the same run and over the same Sobol states of the (q, v)
box: the raw rate of a bare loop of ``pin.computeRNEADerivatives`` (states
generated beforehand, nothing stored), and the rate of the bounds sampling
stage (Sobol generation + the loop + streaming min/max + argmin/argmax states)
on 1 and 2 local cores through ctpdc.parallel. Targets (issue 3): 1 core ≥ 70 %
of raw, 2 cores ≥ 1.6× 1 core. The machine may be shared: each figure is the
best of ``--repeat`` runs, and the CPU seconds spent inside the sampling tasks
are reported too (a busy machine slows wall time, not CPU time).

Then Panda's full sector bounds over its full limits with the defaults its config uses
(20000 samples, 20000 held out, seed 0, margin floor 0.01): wall time, how much the
refinement widened the sampled bounds, the adversarial pass's largest excess and the margin
set from it, and how many held-out samples fall outside (issue 16: under 60 s).

    python benchmarks/bounds.py --independent panda ur5 xarm7

runs, for each robot, the default bounds and then an independent multistart search
(tests/independent_search.py: 5 uniform random starts per bound, scipy L-BFGS-B with its own
finite differences, 60 iterations, over the full limits) and prints the largest excess it
found beyond the bounds (negative: none found; issue 16).
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np
import pinocchio as pin

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from ctpdc import Domain, load_robot, sector_bounds  # noqa: E402
from ctpdc.embedding.search import Chunk, sample_chunk, sample_extremes, seed_stream, sobol_points, task_layout  # noqa: E402
from ctpdc.parallel import cpu_count, parallel_map  # noqa: E402


def _noop(x):
    return x


def _timed_chunk(task):
    """A sampling task that also reports (pid, CPU seconds) of the worker that ran it."""
    t0 = time.process_time()
    sample_chunk(task)
    return os.getpid(), time.process_time() - t0


def cpu_accounting(robot, lo, hi, count, seed, n_jobs):
    """CPU seconds spent in sampling tasks (summed over workers) and the busiest worker's share."""
    ref = robot if n_jobs == 1 else robot.options
    tasks = [Chunk(ref, "rnea", lo, hi, seed_stream(seed, 0), off, cnt) for off, cnt in task_layout(count, n_jobs, None)]
    per = {}
    for pid, cpu in parallel_map(_timed_chunk, tasks, n_jobs=n_jobs):
        per[pid] = per.get(pid, 0.0) + cpu
    return sum(per.values()), max(per.values()), len(per)


def raw_rate(robot, lo, hi, count, seed) -> float:
    """Derivative calls per second of a bare loop over the same Sobol states."""
    X = sobol_points(lo, hi, seed_stream(seed, 0), 0, count)
    n = robot.n
    Q, V = np.ascontiguousarray(X[:, :n]), np.ascontiguousarray(X[:, n:])
    model, data, zero = robot.model, robot.data, np.zeros(n)
    f = pin.computeRNEADerivatives
    t = time.perf_counter()
    for q, v in zip(Q, V):
        f(model, data, q, v, zero)
    return count / (time.perf_counter() - t)


def sampling_rate(robot, lo, hi, count, seed, n_jobs) -> float:
    t = time.perf_counter()
    sample_extremes(robot, "rnea", lo, hi, samples=count, seed=seed, n_jobs=n_jobs, backend=None, progress=False,
            what="bench")
    return count / (time.perf_counter() - t)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--robots", nargs="+", default=["rr", "ur5", "panda"])
    ap.add_argument("--samples", type=int, default=None, help="samples per rate measurement "
                    "(default 200000 for n <= 2, 100000 otherwise)")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-refine", action="store_true", help="skip the Panda refinement study")
    ap.add_argument("--refine-samples", type=int, default=20_000)
    ap.add_argument("--independent", nargs="+", metavar="ROBOT",
                    help="only: default bounds, then an independent multistart search against them")
    args = ap.parse_args(argv)
    if args.independent:
        return independent(args.independent)
    print(f"cores available: {cpu_count()}; load average {os.getloadavg()}")
    parallel_map(_noop, list(range(4)), n_jobs=2)  # start the worker pool once (not timed)
    for name in args.robots:
        robot = load_robot(name)
        ql, qh, vl, vh = Domain.from_robot(robot).state_box()
        lo, hi = np.concatenate([ql, vl]), np.concatenate([qh, vh])
        count = args.samples or (200_000 if robot.n <= 2 else 100_000)
        sampling_rate(robot, lo, hi, 16384, args.seed, 2)  # warm the workers' robot cache
        raw, one, two = [], [], []
        for _ in range(args.repeat):
            raw.append(raw_rate(robot, lo, hi, count, args.seed))
            one.append(sampling_rate(robot, lo, hi, count, args.seed, 1))
            two.append(sampling_rate(robot, lo, hi, count, args.seed, 2))
        r, a, b = max(raw), max(one), max(two)
        print(f"{name:6s} n={robot.n} samples={count}: raw {r:9.0f}/s | bounds 1 core {a:9.0f}/s "
              f"({100 * a / r:5.1f}% of raw) | 2 cores {b:9.0f}/s ({b / a:4.2f}x 1 core, {b / r:4.2f}x raw)")
        print(f"        per run raw {[round(x) for x in raw]}, 1 core {[round(x) for x in one]}, "
              f"2 cores {[round(x) for x in two]}; load average {os.getloadavg()[0]:.1f}")
        c1, _, _ = cpu_accounting(robot, lo, hi, count, args.seed, 1)
        c2, busiest, workers = cpu_accounting(robot, lo, hi, count, args.seed, 2)
        print(f"        CPU seconds in sampling tasks: 1 core {c1:.3f}, 2 cores {c2:.3f} over {workers} workers "
              f"(busiest {busiest:.3f}): the 2-core run needs {c2 / c1:.2f}x the CPU of the 1-core run; "
              f"on two idle cores its wall time would be about {c1 / busiest:.2f}x faster")
    if not args.no_refine:
        robot = load_robot("panda")
        t = time.perf_counter()
        bnd = sector_bounds(robot, Domain.from_robot(robot), samples=args.refine_samples,
                            validate=args.refine_samples, seed=args.seed, n_jobs=2)
        print(f"panda sector bounds ({args.refine_samples} samples, 2 cores, {time.perf_counter() - t:.1f} s: "
              + ", ".join(f"{k} {v:.1f}" for k, v in bnd.timings.items()) + ")")
        print("  " + bnd.summary())
        print(f"  {bnd.p} scheduled entries, {len(bnd.const_entries)} constant; "
              f"refinement widened the sampled bounds by a median {100 * bnd.widening_median:.1f}% and a max "
              f"{100 * bnd.widening_max:.1f}% of the span; {int(np.sum(bnd.widening > 0))} of {bnd.p} entries widened "
              f"({bnd.refine_evaluations} derivative calls)")
        print(f"  validation: {bnd.validation_outside} of {bnd.validate} held-out samples outside the bounds "
              f"(margin {100 * bnd.margin:g}%), {bnd.validation_outside_refined} outside the refined bounds "
              f"(largest excursion {100 * bnd.validation_excess:.3f}% of span)")
        red = bnd.reduction
        if red is not None:
            print(f"  reduction: rank {red.rank} of {bnd.p} (exact: {red.exact}, residual {red.residual:.1e})")


def independent(names, samples=20_000):
    sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tests"))
    from independent_search import beyond
    for name in names:
        robot = load_robot(name)
        t = time.perf_counter()
        bnd = sector_bounds(robot, Domain.from_robot(robot), samples=samples, validate=samples, seed=0)
        tb = time.perf_counter() - t
        t = time.perf_counter()
        worst, where, count, runs = beyond(robot, bnd, starts=5, maxiter=60)
        print(f"{name}: bounds {tb:.1f} s ({bnd.summary()})")
        print(f"  independent search ({runs} L-BFGS-B runs, {time.perf_counter() - t:.1f} s): largest excess "
              f"beyond the bounds {100 * worst:+.3f} % of span (at {where}); {count} entries beyond")


if __name__ == "__main__":
    main()
