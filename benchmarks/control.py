"""Controller step time against the raw Pinocchio calls it makes, and simulator speed.

Machine load inflates Python overhead more than the C++ calls: run on a quiet machine.

Per step, the proposed controller (PDCComputedTorque) makes m calls of
computeRNEADerivatives (m by the segment's size), one crba and two nonLinearEffects (N(q_d, v_d)
for the law, N(q, v) for the correction of θ to an exact factorization, ctpdc.control.pdc); the
classical one (ComputedTorque) makes one rnea. The "raw" loops below make those calls, at the domain's count, on the same states and
nothing else. Best of ``--repeat`` interleaved
runs, in the same process. Simulator speed: simulated seconds per wall second,
controller at 1 kHz with zero-order hold, plant RK4 with dt = 1 ms.

    python benchmarks/control.py                      # rr (real design if available), ur5, panda (stand-ins)
    python benchmarks/control.py --design real        # real cube designs for ur5 / panda too (minutes)
    python benchmarks/control.py --robots rr --zoh    # + the ZOH error table with the independent simulator

Stand-in designs (``ctpdc.control.cancelling_design``): affine gains that cancel the scheduled
entries (the numpy work of a cube design of the same size).

``--rate-design``: the issue #15 figure, Panda's acceleration-law design at 1 kHz
(``ctpdc.design(panda, domain=<tube around configs/panda.toml's trajectory>, law="acceleration",
rate=1000.0, alpha=3.0, formulation="cube")``, cached by benchmarks/rate_run.py under /tmp):
per-call step times of the PDC law and of classical CT measured in the same run (interleaved),
median and 99th percentile, with the controller's node counts by segment size
(:func:`ctpdc.control.pdc.step_nodes`) and at ``--nodes`` fixed counts, on uniform states of
the design's tube and on the states of closed-loop runs at 1 kHz (nominal, with noise), with the
Pinocchio calls alone of each step (:func:`raw_calls`) and the rest beside them (the step there is
the fused one: two C calls around the Pinocchio calls on a plan built at construction,
ctpdc.control.pdc's docstring).

    python benchmarks/control.py --rate-design --nodes 2 3
"""

from __future__ import annotations

import argparse
import math
import time
import timeit

import numpy as np
import pinocchio as pin

import ctpdc
from ctpdc.control import ComputedTorque, PDCComputedTorque, cancelling_design, paper_classical_gain
from ctpdc.embedding import Domain
from ctpdc.simulation import QuinticTrajectory, paper_trajectory, simulate


def make_design(robot, kind):
    if robot.name == "rr":
        dom = Domain(-math.pi * np.ones(2), math.pi * np.ones(2), -5 * np.ones(2), 5 * np.ones(2))
        if kind in ("auto", "real") and hasattr(ctpdc, "design"):
            qd0, vd0, _ = paper_trajectory().evaluate(0.0)
            e0 = np.r_[qd0 - 1.0, vd0 - 4.0]
            return (ctpdc.design(robot, law="torque", domain=dom, formulation="vertex", alpha=0.5, mu=200.0, e0=e0),
                    "real vertex")
        return cancelling_design(robot, dom, paper_classical_gain(), kind="vertex"), "stand-in vertex"
    dom = Domain.from_robot(robot)
    if kind == "real" and hasattr(ctpdc, "design"):
        # the descriptor form needs M(q) ≻ 0 over its mass-model box, which fails on the full box here
        return (ctpdc.design(robot, law="torque", domain=dom, formulation="cube", inertia="ignore"),
                "real cube (inertia ignored)")
    M0 = robot.mass_matrix(0.5 * (robot.q_lower + robot.q_upper))
    F = M0 @ np.hstack([-64.0 * np.eye(robot.n), -16.0 * np.eye(robot.n)])
    return cancelling_design(robot, dom, F, kind="affine", samples=2000), "stand-in affine"


def step_times(robot, pdc, ct, repeat, count=200):
    rng = np.random.default_rng(0)
    q, v, qd, vd = pdc.domain.sample(count, rng)
    v, vd = 0.3 * v, 0.3 * vd
    ad = rng.uniform(-1, 1, (count, robot.n))
    states = list(zip(q, v, qd, vd, ad))
    model, data = robot.model, robot.model.createData()
    z = np.zeros(robot.n)
    m = pdc.nodes
    drnea, crba, rnea = pin.computeRNEADerivatives, pin.crba, pin.rnea

    def run_pdc():
        for s in states:
            pdc.torque(*s)

    def raw_pdc():
        for a, b, c, d, e in states:
            for _ in range(m):
                drnea(model, data, a, b, z)
            crba(model, data, a)
            rnea(model, data, c, d, z)
            if pdc.exact:   # N(q, v) of the correction
                rnea(model, data, a, b, z)

    def run_ct():
        for s in states:
            ct.torque(*s)

    def raw_ct():
        for a, b, c, d, e in states:
            rnea(model, data, a, b, e)

    best = {k: math.inf for k in ("pdc", "raw_pdc", "ct", "raw_ct")}
    ratios = []
    for _ in range(repeat):   # interleaved
        now = {}
        for k, f in (("pdc", run_pdc), ("raw_pdc", raw_pdc), ("ct", run_ct), ("raw_ct", raw_ct)):
            now[k] = timeit.timeit(f, number=3) / (3 * count)
            best[k] = min(best[k], now[k])
        ratios.append(now["pdc"] / now["raw_pdc"])
    out = {k: 1e6 * x for k, x in best.items()}
    out["median_ratio"] = float(np.median(ratios))
    return out


def sim_speed(robot, ctrl, repeat):
    if robot.name == "rr":
        traj, T, q0, v0 = paper_trajectory(), 10.0, [1.0, 1.0], [4.0, 4.0]
    else:
        traj = QuinticTrajectory.random(robot, segments=3, segment_time=1.0, seed=1, speed_fraction=0.5)
        T, q0, v0 = 3.0, traj.evaluate(0.0)[0] + 0.02, np.zeros(robot.n)
    best, log = 0.0, None
    for _ in range(repeat):
        log = simulate(robot, ctrl, traj, t_final=T, dt=1e-3, control_rate=1000.0, q0=q0, v0=v0)
        best = max(best, log.real_time_factor)
    return best, log


def run_states(robot, design, t_final: float, noise: bool):
    """The states (q, v, q_d, v_d, a_d) the PDC step sees along a closed-loop run at the design's rate:
    configs/panda.toml's trajectory from its initial state (benchmarks/rate_run.py's run), nominal or
    with the paper's measurement noise scaled to the arm, one row per control period."""
    import rate_run

    from ctpdc.scenario import load_scenario
    from ctpdc.simulation import PaperNoise

    sc = load_scenario("panda")
    rate = float(design.rate)
    log = simulate(robot, PDCComputedTorque(robot, design), sc.trajectory, t_final=t_final, dt=1.0 / rate,
                   control_rate=rate, q0=sc.q0, v0=sc.v0, seed=0,
                   noise=PaperNoise(start=0.0, scale=rate_run.noise_scale(sc)) if noise else None)
    rows = slice(0, len(log.t) - 1)
    return list(zip(log.q_meas[rows], log.v_meas[rows], log.q_d[rows], log.v_d[rows], log.a_d[rows]))


def rate_design_steps(count: int = 4000, extra_nodes=()):
    """Median and 99th percentile of the PDC step and classical CT's, interleaved per state, on
    Panda's 1 kHz acceleration design; prints one line per state set and node count. State sets:
    ``tube`` ``count`` uniform random states of the design's domain (errors up to the tube's
    |e| <= 0.1 rad, |ė| <= 0.5 rad/s: long segments, the most nodes); ``run`` and ``run+noise``
    the states of a closed-loop run at 1 kHz (:func:`run_states`, ``count`` / 1000 s each)."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).parent))
    import rate_run

    from ctpdc.scenario import classical_controller

    robot, design = rate_run.design_for("panda", 1000.0)
    ct = classical_controller(robot)
    rng = np.random.default_rng(0)
    q, v, qd, vd = design.domain.sample(count, rng)
    ad = rng.uniform(-1, 1, q.shape)
    sets = {"tube": list(zip(q, v, qd, vd, ad)),
            "run": run_states(robot, design, count / design.rate, noise=False),
            "run+noise": run_states(robot, design, count / design.rate, noise=True)}
    print(f"\n== panda, acceleration-law cube design at {design.rate:g} Hz (p = {design.model.p}, domain "
          f"{'tube' if design.domain.is_tube else 'box'}); per call [us]")
    for nodes in (None, *extra_nodes):
        pdc = PDCComputedTorque(robot, design, nodes=nodes)
        label = ("by segment size " + "/".join(map(str, pdc.step_nodes.counts)) if nodes is None
                 else f"{pdc.nodes} nodes (given)")
        print(f"  nodes: {label}; θ {'corrected to an exact factorization' if pdc.exact else 'of the rule'}, "
              f"pilot error of the last count {pdc.node_error:.1e} x span")
        for name, states in sets.items():
            count = len(states)
            tp, tc, used = np.empty(count), np.empty(count), np.empty(count, int)
            clock = time.perf_counter
            for k, s in enumerate(states * 2):   # the first pass warms up
                t0 = clock()
                pdc.torque(*s)
                t1 = clock()
                ct.torque(*s)
                t2 = clock()
                if k >= count:
                    tp[k - count], tc[k - count], used[k - count] = t1 - t0, t2 - t1, pdc.last_nodes
            tp, tc = 1e6 * tp, 1e6 * tc
            mix = ", ".join(f"{m}: {np.mean(used == m):.0%}" for m in np.unique(used))
            print(f"    {name:10s} ({count} states; nodes {mix})\n      PDC median {np.median(tp):6.1f}  p99 "
                  f"{np.percentile(tp, 99):6.1f} | classical CT median {np.median(tc):5.1f}  p99 "
                  f"{np.percentile(tc, 99):5.1f} | median ratio {np.median(tp) / np.median(tc):.2f} (target <= 3), "
                  f"p99 {np.percentile(tp, 99) / 1e3:.3f} ms (target <= 0.3)")
            rp, rc = raw_calls(robot, states, used, pdc.exact)
            print(f"      of which the Pinocchio calls: PDC {np.median(rp):5.1f}, CT {np.median(rc):4.1f} (ratio "
                  f"{np.median(rp) / np.median(rc):.2f}); the rest (Python, arithmetic): PDC "
                  f"{np.median(tp) - np.median(rp):4.1f}, CT {np.median(tc) - np.median(rc):4.1f}")


def raw_calls(robot, states, nodes, exact: bool):
    """Per-state times [us] of the Pinocchio calls alone, interleaved: the PDC step's (``nodes[k]``
    computeRNEADerivatives, crba, nonLinearEffects at (q_d, v_d) and, with ``exact``, at (q, v)) and
    classical CT's (one rnea)."""
    model, data = robot.model, robot.model.createData()
    drnea, crba, nle, rnea = pin.computeRNEADerivatives, pin.crba, pin.nonLinearEffects, pin.rnea
    z = np.zeros(robot.n)
    count = len(states)
    rp, rc = np.empty(count), np.empty(count)
    clock = time.perf_counter
    for k, (q, v, qd, vd, ad) in enumerate(states * 2):   # the first pass warms up
        m = int(nodes[k % count])
        t0 = clock()
        for _ in range(m):
            drnea(model, data, q, v, z)
        crba(model, data, q)
        nle(model, data, qd, vd)
        if exact:
            nle(model, data, q, v)
        t1 = clock()
        rnea(model, data, q, v, ad)
        t2 = clock()
        if k >= count:
            rp[k - count], rc[k - count] = t1 - t0, t2 - t1
    return 1e6 * rp, 1e6 * rc


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rate-design", action="store_true", help="only the Panda 1 kHz acceleration design's step")
    ap.add_argument("--nodes", type=int, nargs="*", default=[], help="further node counts for --rate-design")
    ap.add_argument("--robots", nargs="+", default=["rr", "ur5", "panda"])
    ap.add_argument("--design", choices=["auto", "standin", "real"], default="auto")
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--zoh", action="store_true", help="ZOH error vs control rate, with the independent simulator")
    args = ap.parse_args()
    print(f"ctpdc {ctpdc.__version__}, pinocchio {pin.__version__}")
    if args.rate_design:
        rate_design_steps(extra_nodes=args.nodes)
        return
    for name in args.robots:
        robot = ctpdc.load_robot(name)
        t0 = time.perf_counter()
        design, label = make_design(robot, args.design)
        t_design = time.perf_counter() - t0
        pdc = PDCComputedTorque(robot, design)
        ct = (ComputedTorque.paper(robot) if name == "rr" else
              ComputedTorque.from_poles(robot, [c for i in range(robot.n) for c in (-3 - 0.4 * i + 3j, -3 - 0.4 * i - 3j)]))
        st = step_times(robot, pdc, ct, args.repeat)
        if hasattr(design, "certified"):
            label += f", status {design.status}, certified {design.certified}"
        print(f"\n== {name} (n = {robot.n}): {label} design, p = {design.model.p}, {pdc.nodes} nodes "
              f"(pilot θ error {pdc.node_error:.1e} × span), design {t_design:.1f} s")
        print(f"  proposed step {st['pdc']:8.2f} us   raw calls ({pdc.nodes} x drnea + crba + {1 + pdc.exact} x rnea) "
              f"{st['raw_pdc']:8.2f} us   ratio {st['pdc'] / st['raw_pdc']:.2f} (best/best), "
              f"{st['median_ratio']:.2f} (median of interleaved pairs)")
        print(f"  classical step {st['ct']:7.2f} us   raw calls (1 x rnea) {st['raw_ct']:22.2f} us   "
              f"ratio {st['ct'] / st['raw_ct']:.2f}")
        for lab, c in (("classical", ct), ("proposed", pdc)):
            rtf, log = sim_speed(robot, c, max(1, args.repeat // 2))
            tail = log.t >= log.t[-1] - 1.0
            print(f"  simulate {lab:9s}: {rtf:6.1f} x real time (1 kHz control, dt 1 ms); "
                  f"max |e| over the last 1 s {np.abs(log.e[tail]).max():.2e} rad, "
                  f"out of domain {100 * log.out_of_domain.mean():.1f} %")
    if args.zoh:
        from ctpdc.simulation.demo import zoh_reference_error
        robot = ctpdc.load_robot("rr")
        ct = ComputedTorque.paper(robot)
        print("\nZOH: classical CT (paper gain), paper trajectory from q(0) = [1, 1], v(0) = [4, 4]; "
              "max |e| over t in [5, 10] s")
        print("  rate [Hz]   ours [rad]    independent [rad]   ours x rate")
        for rate in (500.0, 1000.0, 2000.0, 4000.0):
            lg = simulate(robot, ct, paper_trajectory(), t_final=10.0, dt=1 / rate, control_rate=rate,
                          q0=[1, 1], v0=[4, 4])
            ours = float(np.abs(lg.e[lg.t >= 5.0]).max())
            ref = zoh_reference_error(rate)
            print(f"  {rate:8.0f}   {ours:.6e}   {ref:.6e}        {ours * rate:.4f}")


if __name__ == "__main__":
    main()
