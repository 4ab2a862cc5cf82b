"""Verification throughput against the raw rate of the Pinocchio calls it needs.

Per sampled state, verify makes m calls of computeRNEADerivatives (the fixed-node
factorization of the dynamics core, ctpdc.dynamics, m chosen by ``choose_nodes`` over
the domain) and one crba. The
bare loop below makes exactly those calls on the same kind of states and does
nothing else; verify's sampling throughput (states/s, adversarial search off) is
compared with it in the same run. On 1 core both are timed as CPU time of this
process (the machine may be shared; wall-clock figures are printed too); on 2
cores both are wall time through ctpdc.parallel with a warm worker pool. Best of
``--repeat`` interleaved runs. BLAS is limited to one thread per process.

    python benchmarks/verification.py                       # rr, ur5, panda
    python benchmarks/verification.py --robots rr --samples 40000 --design real
    python benchmarks/verification.py --design real --cache /tmp/ctpdc-designs
    python benchmarks/verification.py --figures             # the paper's example, 100,000 states

``--design standin`` (default) uses an affine gain over the plain model (the
numpy work of a ``cube`` design, with P = I); ``--design real`` uses ``ctpdc.design``
(vertex descriptor for n ≤ 2, cube descriptor on the sine tubes of ``--figures`` for
UR5 and Panda; minutes each, so ``--cache DIR`` keeps them). ``--figures`` designs the
paper's RR example three ways (Theorem 1 ``paper`` and its ``vertex`` form with
inertia="ignore", and the rigorous ``vertex`` descriptor design) and the cube
descriptor designs of UR5 and Panda, and verifies each on ``--samples`` states
(default there 100,000) with the adversarial search.
"""

from __future__ import annotations

import os

for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pinocchio as pin

import ctpdc
from ctpdc.embedding import ConvexModel, Domain
from ctpdc.dynamics import gauss_legendre
from ctpdc.parallel import parallel_map, worker_robot
from ctpdc.scheduling import controller_spec
from ctpdc.verification import choose_nodes, verify
from ctpdc.verification.loop import ClosedLoops
from ctpdc.verification.plan import BATCH, CHUNK, SampleTask, chunks, sample_task
from ctpdc.verification.workspace import Workspace


def standin_design(robot, alpha=0.5):
    """Affine gain over a plain model with sampled bounds (numpy cost of a cube design)."""
    dom = Domain.from_robot(robot)
    rng = np.random.default_rng(1)
    q, v = robot.random_states(2000, rng)
    Z = -np.array([np.stack(robot.nonlinear_effects_derivatives(a, b)) for a, b in zip(q, v)])
    lo, hi = Z.min(0), Z.max(0)
    ent = np.array([(m, i, j) for m in range(2) for i in range(robot.n) for j in range(robot.n)
                    if hi[m, i, j] - lo[m, i, j] > 1e-9])
    model = ConvexModel.from_entries(robot.n, ent, lo[tuple(ent.T)] - 1e-3, hi[tuple(ent.T)] + 1e-3,
                                     constants=Z.mean(0))
    n, p = robot.n, model.p
    F = np.zeros((p + 1, n, 2 * n))
    F[0] = -np.hstack([16 * np.eye(n), 8 * np.eye(n)]) - model.A_const[n:]
    F[1:] = -model.G[:, n:, :]
    return SimpleNamespace(P=np.eye(2 * n), alpha=alpha, gain_kind="affine", F=F, model=model, domain=dom,
                           inertia="ignore", formulation="standin",
                           gain=lambda th: F[0] + np.tensordot(th, F[1:], axes=1))


def real_design(robot, cache=None):
    """ctpdc.design's rigorous design: vertex descriptor over the full domain for n ≤ 2, cube
    descriptor on the sine tube of :data:`TUBES` otherwise (over the full boxes there is none).
    With ``cache`` (a folder) the design is loaded from / saved to <cache>/<robot>.json."""
    path = Path(cache) / f"{robot.name}.json" if cache else None
    if path is not None and path.exists():
        return ctpdc.load_design(path)
    if robot.n <= 2:
        d = ctpdc.design(robot, law="torque", formulation="vertex", inertia="descriptor")
    elif robot.name in TUBES:
        d = ctpdc.design(robot, law="torque", formulation="cube", inertia="descriptor", alpha=0.5,
                         domain=sine_tube(robot, *TUBES[robot.name]))
    else:
        d = ctpdc.design(robot, law="torque", formulation="cube", inertia="descriptor")
    if not np.all(np.isfinite(d.P)):
        sys.exit(f"{robot.name}: the design has no solution ({d.status}): use --design standin")
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        d.save(path)
    return d


def _node_inputs(task):
    """(robot, count, node positions, node velocities, positions, data, zero) of a bench task:
    the same seeded states and Gauss–Legendre nodes verify uses."""
    ref, domain, m, seed, count = task
    robot = worker_robot(ref)
    Q, V, Qd, Vd = domain.sample(count, np.random.default_rng([seed, 1]))
    s, _ = gauss_legendre(m)
    n = robot.n
    qs = list((Q[:, None, :] + s[None, :, None] * (Qd - Q)[:, None, :]).reshape(-1, n))
    vs = list((V[:, None, :] + s[None, :, None] * (Vd - V)[:, None, :]).reshape(-1, n))
    return robot, count, qs, vs, list(Q), robot.model.createData(), np.zeros(n)


def _bare_task(task):
    """Exactly the Pinocchio calls verify makes for ``count`` states: m derivative calls + crba.
    Returns (CPU seconds, wall seconds) of the loop."""
    robot, count, qs, vs, ql, data, zero = _node_inputs(task)
    model = robot.model
    f, crba = pin.computeRNEADerivatives, pin.crba
    c, t = time.process_time(), time.perf_counter()
    for i in range(len(qs)):
        f(model, data, qs[i], vs[i], zero)
    for i in range(count):
        crba(model, data, ql[i])
    return time.process_time() - c, time.perf_counter() - t


def _read_task(task):
    """The same calls, each followed by copying its results out (what any use of them needs)."""
    robot, count, qs, vs, ql, data, zero = _node_inputs(task)
    model, n = robot.model, robot.n
    f, crba = pin.computeRNEADerivatives, pin.crba
    out = np.empty((len(qs), 2, n, n))
    outm = np.empty((count, n, n))
    c = time.process_time()
    for i in range(len(qs)):
        a, b, _ = f(model, data, qs[i], vs[i], zero)
        out[i, 0] = a
        out[i, 1] = b
    for i in range(count):
        outm[i] = crba(model, data, ql[i])
    return time.process_time() - c


def _verify_task(loops, robot, m, group, work):
    """verify's sampling task over the chunks ``group`` (run inline, as with n_jobs=1)."""
    return SampleTask(loops, robot.options, 0, m, tuple(group), work)


def bare_rate(robot, domain, m, samples, n_jobs):
    """(CPU, wall) states/s of the bare loop: 1 job inline, or n_jobs through the pool (wall only)."""
    tasks = [(robot.options, domain, m, c, k) for c, k in chunks(samples)]
    if n_jobs == 1:
        times = [_bare_task(t) for t in tasks]
        return samples / sum(t[0] for t in times), samples / sum(t[1] for t in times)
    t = time.perf_counter()
    parallel_map(_bare_task, tasks, n_jobs=n_jobs)
    wall = samples / (time.perf_counter() - t)
    return wall, wall


def verify_rate(design, robot, m, samples, n_jobs):
    """(CPU, wall) states/s of verify's sampling stage. 1 job: the chunk tasks verify runs,
    timed here (CPU); n_jobs > 1: verify's own sampling throughput (wall)."""
    if n_jobs == 1:
        task = _verify_task(ClosedLoops(controller_spec(design, robot)), robot, m, chunks(samples), Workspace())
        c, t = time.process_time(), time.perf_counter()
        sample_task(task)
        return samples / (time.process_time() - c), samples / (time.perf_counter() - t)
    res = verify(design, robot, samples=samples, seed=0, adversarial=False, n_jobs=n_jobs)
    return res.throughput, res.throughput


def interleaved_ratio(design, robot, m, samples, repeat, bare=None):
    """1 core: for each batch of chunks (as verify groups them, :data:`BATCH` states), the
    bare calls then verify's chunk task on the same seeded states, CPU time each; returns
    (median of the per-batch rate ratios,
    bare states/s, verify states/s) over ``repeat`` passes. Interleaving batch by
    batch lets machine noise hit both sides alike. ``bare``: another baseline task
    (returning CPU seconds), e.g. :func:`_read_task`."""
    loops = ClosedLoops(controller_spec(design, robot))
    work = Workspace()  # kept across the batches, as one task of verify keeps it
    ratios, tb, tv = [], 0.0, 0.0
    cs = chunks(samples)
    per = max(1, BATCH // CHUNK)  # verify checks up to BATCH states at once
    for _ in range(repeat):
        for i in range(0, len(cs), per):
            group = cs[i:i + per]
            tasks = [(robot.options, design.domain, m, c, k) for c, k in group]
            b = sum(_bare_task(t)[0] if bare is None else bare(t) for t in tasks)
            task = _verify_task(loops, robot, m, group, work)
            t = time.process_time()
            sample_task(task)
            v = time.process_time() - t
            ratios.append(b / v)
            tb, tv = tb + b, tv + v
    n = repeat * samples
    return float(np.median(ratios)), n / tb, n / tv


def throughput(args):
    print(f"ctpdc {ctpdc.__version__}, pinocchio {pin.__version__}, {args.samples} states per run, "
          f"best of {args.repeat}")
    print("bare: only the Pinocchio calls verify makes (m computeRNEADerivatives + 1 crba per state)")
    print(f"{'robot':<7} {'n':>2} {'nodes':>5} {'jobs':>4} {'clock':>5} {'bare states/s':>14} "
          f"{'verify states/s':>16} {'ratio':>6}")
    for name in args.robots:
        robot = ctpdc.load_robot(name)
        design = standin_design(robot) if args.design == "standin" else real_design(robot, args.cache)
        print(f"{name}: {args.design} design, {design.inertia}, cond(P) = {np.linalg.cond(design.P):.3g}")
        m, _ = choose_nodes(robot, design.domain)
        for jobs in args.jobs:
            if jobs > 1:  # warm the worker pool
                verify(design, robot, samples=2 * CHUNK * jobs, adversarial=False, n_jobs=jobs)
                bare_rate(robot, design.domain, m, 2 * CHUNK * jobs, jobs)
            bare, ver = [0.0, 0.0], [0.0, 0.0]
            for _ in range(args.repeat):
                bare = [max(a, b) for a, b in zip(bare, bare_rate(robot, design.domain, m, args.samples, jobs))]
                ver = [max(a, b) for a, b in zip(ver, verify_rate(design, robot, m, args.samples, jobs))]
            clocks = (("cpu", 0), ("wall", 1)) if jobs == 1 else (("wall", 1),)
            for clock, i in clocks:
                print(f"{name:<7} {robot.n:>2} {m:>5} {jobs:>4} {clock:>5} {bare[i]:>14,.0f} {ver[i]:>16,.0f} "
                      f"{ver[i] / bare[i]:>6.2f}")
            if jobs == 1:
                med, b, v = interleaved_ratio(design, robot, m, args.samples, args.repeat)
                print(f"{'':<7} {'':>2} {'':>5} {'':>4} {'cpu':>5} {b:>14,.0f} {v:>16,.0f} {med:>6.2f}   "
                      "(median over batches, bare and verify interleaved)")
                tasks = [(robot.options, design.domain, m, c, k) for c, k in chunks(args.samples)]
                read = max(args.samples / sum(_read_task(t) for t in tasks) for _ in range(args.repeat))
                print(f"{'':<7} {'':>2} {'':>5} {'':>4} {'cpu':>5} {read:>14,.0f} {'':>16} "
                      f"{ver[0] / read:>6.2f}   (baseline: the calls + copying their results out)")
            sys.stdout.flush()


#: Tubes for the cube designs: (e_max [rad], edot_max [rad/s], amplitude scale of the config's sines).
#: Over the full joint boxes the synthesis stage finds no design (UR5: solver failure; Panda: the
#: mass model's box has indefinite vertices), so the certificate is made for a tube.
TUBES = {"ur5": (0.2, 0.5, 1.0), "panda": (0.1, 0.3, 0.5)}


def sine_tube(robot, e_max, edot_max, amp):
    """A tube around configs/<robot>.toml's sines (one per joint, ω = 1 rad/s), amplitude × amp."""
    if robot.name == "panda":
        c = np.array([0, 0, 0, -1.571, 0, 1.867, 0])
        a = np.array([0.6, 0.5288, 0.6, 0.4503, 0.6, 0.5655, 0.6])
    else:
        c = 0.5 * (robot.q_lower + robot.q_upper)
        a = np.minimum(0.3 * 0.5 * (robot.q_upper - robot.q_lower), 0.6)
    t = np.linspace(0, 2 * np.pi, 400)[:, None]
    return Domain.from_robot(robot).tube(c + amp * a * np.sin(t), amp * a * np.cos(t), e_max, edot_max)


def figures(args):
    samples = args.samples if args.samples_given else 100_000
    rr = ctpdc.load_robot("rr")
    e0 = np.array([-1.0, -1.2121320343559643, -2.7267604552648372, -2.2272077938642145])  # DESIGN.md §8
    cases = [(rr, dict(formulation="paper", inertia="ignore", alpha=0.5, mu=200.0, e0=e0)),
             (rr, dict(formulation="vertex", inertia="ignore", alpha=0.5, mu=200.0, e0=e0)),
             (rr, dict(formulation="vertex", inertia="descriptor", alpha=0.5, mu=200.0, e0=e0))]
    for name, (e_max, edot_max, amp) in TUBES.items():
        robot = ctpdc.load_robot(name)
        tube = sine_tube(robot, e_max, edot_max, amp)
        cases.append((robot, dict(formulation="cube", inertia="descriptor", alpha=0.5, domain=tube)))
        if name == "panda":  # the certificate without M(q), to show the gap at n = 7
            cases.append((robot, dict(formulation="cube", inertia="ignore", alpha=0.5, domain=tube)))
    for robot, kw in cases:
        shown = {k: v for k, v in kw.items() if k not in ("e0", "domain")}
        where = ""
        if "domain" in kw:
            e, ed, amp = TUBES[robot.name]
            where = f" on a tube (e_max {e}, edot_max {ed}) around the config's sines × {amp}"
        print(f"\n== {robot.name}: ctpdc.design({', '.join(f'{k}={v!r}' for k, v in shown.items())}){where}")
        t = time.perf_counter()
        try:
            d = ctpdc.design(robot, law="torque", **kw)
        except ctpdc.CtpdcError as exc:
            print(f"   no design: {exc}")
            continue
        print(f"   {d.status}, certified {d.certified}, alpha {d.alpha:g}, p = {d.model.p}, "
              f"{time.perf_counter() - t:.1f} s: {d.message}")
        if not np.all(np.isfinite(d.P)):
            continue
        v = verify(d, robot, samples=samples, seed=1, adversarial=True, n_jobs=args.jobs[-1])
        print("   " + v.summary().replace("\n", "\n   "))
        sys.stdout.flush()


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robots", nargs="+", default=["rr", "ur5", "panda"])
    ap.add_argument("--samples", type=int, default=None)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--design", choices=("standin", "real"), default="standin")
    ap.add_argument("--cache", default=None, help="folder to keep --design real designs in (reused)")
    ap.add_argument("--jobs", nargs="+", type=int, default=[1, 2])
    ap.add_argument("--figures", action="store_true", help="the verification figures of issue 5")
    args = ap.parse_args(argv)
    args.samples_given = args.samples is not None
    if args.samples is None:
        args.samples = 20_000
    figures(args) if args.figures else throughput(args)


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    main()
