"""The Panda with a payload at the flange against the nominal-model controllers (issue #18, run side).

The design: ``configs/panda.toml``'s (law 'acceleration', cube, α = 3 1/s, 1 kHz, the tube
|e| ≤ 0.1 rad, |ė| ≤ 0.5 rad/s around its trajectory), the one cached by
benchmarks/rate_run.py when present (same law, formulation, α, rate and tube; no region-of-
attraction constraint), else made with ``ctpdc.scenario.run_design`` on the config. Baseline:
classical CT on the nominal model tuned to the same bandwidth, poles −a ± ai on every joint with
|λ| = a√2 the design's fastest frozen closed-loop mode on the trajectory
(:func:`ctpdc.scenario.closed_loop_speed`); and the default classical CT of the bench
(poles −6 ± 6i, −3 ± 3i alternating). The plant carries 0, 1.5 and 3 kg at the flange
(``Robot.with_payload``, centre of mass at the flange's origin). Printed per run: RMS ‖e‖₂ over
t ≥ 2 s [rad], ∫‖τ‖² dt [N²m²s], peak |τ| / effort limit (worst joint).

Then the payload certificate: ``ctpdc.design(..., payload_mass=[0, m], objective='feasibility')``
on the tube with the trajectory's desired accelerations, the disturbance bounded with
``weight='fit'``, at |λ|·T < 0.6, cond(X) ≤ 1e6 and α = 30 1/s (:data:`SPEED`, :data:`CONDITION`,
:data:`ALPHA`; flags ``--speed``, ``--condition``, ``--alpha``, ``--objective``), for
m = 3, 1.5, 1, 0.5 kg until one certifies with its bound's ellipsoid inside the tube's error
box (``Design.certified``; else the first with a bound, said to be uncertified); that design and
classical CT tuned to its bandwidth are then run with the plant at 0, m/2 and m kg, and the max
|e_i| after 2 s is set beside the certified bound.

    python benchmarks/payload_run.py                   # the config's t_final (10 s)
    python benchmarks/payload_run.py --t-final 4 --no-certificate
    python benchmarks/payload_run.py --no-runs --ranges 1 0.5
    python benchmarks/payload_run.py --no-runs --ranges 3 --payload-model 1   # the law's model carries 1 kg
    python benchmarks/payload_run.py --no-runs --design FILE   # a payload design file (ctpdc design ... --out FILE)
    python benchmarks/payload_run.py --no-runs --design FILE --on-trajectory   # from e0 = 0: inside {V ≤ V∞}

A design's runs print max |e_i| over t ≥ 2 s and over the whole run beside its certified bound; from the
trajectory (``--on-trajectory``) the error starts inside the bound's ellipsoid and the whole run is the claim.
The certificate attempts (without ``--design``) are on the tube; configs/panda_payload.toml's path design
(``ctpdc design panda --config configs/panda_payload.toml --out FILE``) is run with ``--design FILE``.

With ``--payload-model KG`` (or a design file made with it) the law's model, and the bandwidth-matched
CT's, is the robot carrying KG kg at the flange (``ctpdc.embedding.payload.model_robot``); the plant
carries the run's mass and nothing else.
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

import numpy as np

import ctpdc
from ctpdc.control import ComputedTorque, PDCComputedTorque

RATE_CACHE = Path("/tmp/ctpdc_rate_designs/panda_accel_1000Hz_a3.json")
CACHE = Path("/tmp/ctpdc_payload_run")
PAYLOADS = (0.0, 1.5, 3.0)
#: Payload ranges [kg] tried for the certificate, largest first.
RANGES = (3.0, 1.5, 1.0, 0.5)
TAIL = 2.0
#: The payload design's disk |λ|·T < SPEED, cond(X) ≤ CONDITION and decay rate ALPHA [1/s]. The disturbance's
#: ellipsoid must fit the tube (|ė| ≤ 0.5 rad/s): the design defaults (0.3, 1e3, 3) leave 0–0.5 kg without a
#: verdict, (0.6, 1e4, 3) certify 0–0.5 kg and no more, and benchmarks/payload_probe.py shows that at α = 3,
#: cond 1e4 no certificate of this kind reaches 1.5 kg while α = 30 with cond 1e6 lets the ellipsoid fit;
#: (0.6, 1e6, 30) certify 0–1 kg. The held-loop check then verifies α at 1 kHz.
SPEED, CONDITION, ALPHA = 0.6, 1e6, 30.0


def config_design(sc):
    """(design, where it came from) for the scenario ``sc`` of configs/panda.toml."""
    from ctpdc.scenario import run_design
    from ctpdc.synthesis import load_design

    if RATE_CACHE.is_file():
        return load_design(RATE_CACHE), f"cached {RATE_CACHE} (benchmarks/rate_run.py)"
    path = CACHE / "panda_config.json"
    if path.is_file():
        return load_design(path), f"cached {path}"
    t0 = time.perf_counter()
    _, d = run_design(sc)
    CACHE.mkdir(parents=True, exist_ok=True)
    d.save(path)
    return d, f"run_design(configs/panda.toml), {time.perf_counter() - t0:.0f} s"


def bandwidth_ct(robot, speed: float) -> ComputedTorque:
    """Classical CT with poles −a ± ai on every joint, |λ| = a√2 = ``speed`` [1/s]."""
    a = speed / math.sqrt(2.0)
    return ComputedTorque.from_poles(robot, [complex(-a, a), complex(-a, -a)] * robot.n)


def run_row(plant, ctrl, sc, rate, t_final, limits, on_trajectory=False):
    """(RMS ‖e‖₂ on t ≥ TAIL [rad], ∫‖τ‖² [N²m²s], peak |τ|/limit, max |e_i| on t ≥ TAIL (n,), max |e_i| over the
    whole run (n,)) of one run, from the config's initial state or (``on_trajectory``) from q_d(0), v_d(0)."""
    from ctpdc.simulation import simulate
    from ctpdc.simulation.metrics import rms

    q0, v0 = (sc.trajectory.evaluate(0.0)[:2]) if on_trajectory else (sc.q0, sc.v0)
    log = simulate(plant, ctrl, sc.trajectory, t_final=t_final, dt=float(sc.config.simulate.dt), control_rate=rate,
                   q0=q0, v0=v0)
    late = log.t >= TAIL
    return (rms(log.e[late]), float(np.sum(log.tau[:-1] ** 2) / rate),
            float((np.abs(log.tau).max(axis=0) / limits).max()), np.abs(log.e[late]).max(axis=0),
            np.abs(log.e).max(axis=0))


def certificate(robot, sc, rate: float, samples: int, ranges=RANGES, speed=SPEED, condition=CONDITION,
                objective="feasibility", alpha=ALPHA, payload_model=None):
    """Try the payload ranges ``ranges`` [kg] (upper ends), in order; return (rows, design, m): the first certified
    one (LMIs re-checked, the bound's ellipsoid inside the tube's error box), else the first with a bound, else None."""
    from ctpdc.embedding import Domain, acceleration_bounds
    from ctpdc.embedding.payload import disturbance_bounds, model_robot, parameter_set
    from ctpdc.synthesis import DesignOptions

    freq = np.asarray(sc.trajectory.frequency, float)
    t = np.linspace(0.0, 2 * math.pi / float(freq[freq > 0].min()), 2001)
    q, v, a = sc.trajectory.evaluate(t)
    dom = Domain.from_robot(robot).tube(q, v, sc.config.domain.e_max, sc.config.domain.edot_max, a=a)
    t0 = time.perf_counter()
    robot = model_robot(robot, {"payload_model": payload_model})
    bounds = acceleration_bounds(robot, dom, samples=samples, validate=samples, seed=0)
    print(f"   bounds over the tube with a_d: {time.perf_counter() - t0:.1f} s", flush=True)
    rows, first = [], (None, None)
    for m in ranges:
        opts = DesignOptions(law="acceleration", payload_mass=[0.0, m], payload_model=payload_model)
        t0 = time.perf_counter()
        dist = disturbance_bounds(robot, dom, parameter_set(opts, robot), weight="fit", samples=samples, seed=0)
        d = ctpdc.design(robot, domain=dom, bounds=bounds, law="acceleration", rate=rate, alpha=alpha, formulation="cube",
                         payload_mass=[0.0, m], objective=objective, disturbance=dist, quiet=True, speed=speed,
                         condition=condition, payload_model=payload_model)
        ub = d.ultimate
        rows.append((m, d.status, float(dist.delta), None if ub is None else np.asarray(ub.bound, float),
                     None if ub is None else ub.covered, time.perf_counter() - t0))
        b = "—" if ub is None else "[" + ", ".join(f"{x:.3g}" for x in ub.bound) + "] rad"
        print(f"   payload 0–{m:g} kg: δ = {dist.delta:.3f}, status {d.status}, certified {d.certified}, bound {b}"
              + ("" if ub is None else f", ellipsoid inside the tube's error box: {ub.covered}")
              + f" ({rows[-1][-1]:.0f} s)" + ("" if d.certified else f"; {d.message}"), flush=True)
        if d.certified:  # certified: the LMIs re-checked and the bound's ellipsoid inside the error box
            return rows, d, m
        if ub is not None and first[0] is None:
            first = (d, m)
    return (rows, *first)


def main(argv=None):
    from ctpdc.scenario import classical_controller, closed_loop_speed, load_scenario

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--t-final", type=float, default=None, help="simulated time [s] (default: the config's)")
    ap.add_argument("--samples", type=int, default=20000, help="bound and disturbance samples")
    ap.add_argument("--no-certificate", action="store_true", help="skip the payload certificate attempts")
    ap.add_argument("--ranges", type=float, nargs="+", default=list(RANGES), help="payload ranges 0–m tried [kg]")
    ap.add_argument("--no-runs", action="store_true", help="skip the runs of the config's design")
    ap.add_argument("--speed", type=float, default=SPEED, help="the payload design's disk |λ|·T")
    ap.add_argument("--condition", type=float, default=CONDITION, help="the payload design's cond(X) bound")
    ap.add_argument("--objective", default="feasibility",
                    help="the payload design's objective (min_bound reached only reduced accuracy on Panda)")
    ap.add_argument("--alpha", type=float, default=ALPHA, help="the payload design's decay rate α [1/s] (V̇ ≤ −2α(V − V∞))")
    ap.add_argument("--payload-model", type=float, default=None, help="the mass [kg] the law's model carries")
    ap.add_argument("--design", default=None, help="a payload design file: run it instead of the certificate attempts")
    ap.add_argument("--masses", type=float, nargs="+", default=None,
                    help="plant payloads [kg] of the payload design's runs (default 0, m/2, m of its range 0–m)")
    ap.add_argument("--on-trajectory", action="store_true",
                    help="the payload design's runs start on the trajectory (e0 = 0), not at the config's e0")
    args = ap.parse_args(argv)
    sc = load_scenario(config="panda")
    robot = sc.robot
    design, source = config_design(sc)
    rate = float(design.rate)
    t_final = float(args.t_final or sc.config.simulate.t_final)
    lam = closed_loop_speed(sc, design)
    limits = np.asarray(robot.effort_limit, float)
    print(f"== panda at {rate:g} Hz, payload at {robot.flange}: design {design.status} ({source}), α = {design.alpha:g} 1/s")
    print(f"   fastest frozen mode of the design on the trajectory |λ| = {lam:.4g} 1/s; bandwidth-matched CT: "
          f"poles −{lam / math.sqrt(2):.4g} ± {lam / math.sqrt(2):.4g}i on every joint; {t_final:g} s runs, "
          f"plant dt {sc.config.simulate.dt:g} s")
    ctrls = {"PDC (config design)": PDCComputedTorque(robot, design), "CT, same bandwidth": bandwidth_ct(robot, lam),
             "CT, default poles": classical_controller(robot)}
    if args.no_runs:
        ctrls = {}
    print(f"\n| payload [kg] | controller | RMS ‖e‖ t ≥ {TAIL:g} s [rad] | ∫‖τ‖² dt [N²m²s] | peak \\|τ\\|/limit |")
    print("|---|---|---|---|---|")
    for m in PAYLOADS:
        plant = robot.with_payload(m) if m > 0 else robot
        for label, ctrl in ctrls.items():
            r, e, p, _, _ = run_row(plant, ctrl, sc, rate, t_final, limits)
            print(f"| {m:g} | {label} | {r:.3e} | {e:.5g} | {p:.3g} |", flush=True)
    if args.design:
        from ctpdc.synthesis import load_design

        d = load_design(args.design)
        m = float(d.options["requested"]["payload_mass"][1])
        print(f"\n== payload design {args.design}: status {d.status}, certified {d.certified}")
        return _runs(sc, robot, d, m, rate, t_final, limits, args.masses, args.on_trajectory)
    if args.no_certificate:
        return
    print(f"\n== payload certificate ({args.objective}, weight 'fit', α = {args.alpha:g}, |λ|·T < {args.speed:g}, cond(X) ≤ "
          f"{args.condition:g}, the tube with a_d)")
    rows, d, m = certificate(robot, sc, rate, args.samples, tuple(args.ranges), args.speed, args.condition,
                             args.objective, args.alpha, args.payload_model)
    if d is None or not d.certified:
        print("   no range of", args.ranges, "kg certifies" + ("" if d is None else
              f"; the runs below are of the uncertified 0–{m:g} kg design ({d.status}), its bound not certified"))
        if d is None:
            return
    _runs(sc, robot, d, m, rate, t_final, limits, args.masses, args.on_trajectory)


def _runs(sc, robot, d, m, rate, t_final, limits, masses=None, on_trajectory=False):
    """The payload design ``d`` (range 0–m kg) and classical CT tuned to its bandwidth, both on the design's model
    (the robot carrying its payload_model), with the plant carrying ``masses`` [kg] (default 0, m/2 and m): the
    table's rows; a mass outside the certified range says so (its bound is not claimed there)."""
    import dataclasses

    from ctpdc.embedding.payload import model_robot
    from ctpdc.scenario import closed_loop_speed

    model = model_robot(robot, d.options["requested"])
    lam_p = closed_loop_speed(dataclasses.replace(sc, robot=model), d)
    print(f"\n   the 0–{m:g} kg design: fastest frozen mode on the trajectory |λ| = {lam_p:.4g} 1/s, held loop "
          f"{(d.options.get('held') or {}).get('alpha_T', float('nan')):.4g} 1/s; certified bound "
          f"[{', '.join(f'{x:.3g}' for x in d.ultimate.bound)}] rad")
    print(f"\n| payload [kg] | controller | RMS ‖e‖ t ≥ {TAIL:g} s [rad] | ∫‖τ‖² dt [N²m²s] | peak \\|τ\\|/limit "
          f"| max \\|e_i\\| t ≥ {TAIL:g} s [rad] | inside the bound | max \\|e_i\\| whole run [rad] | inside the bound |")
    print("|---|---|---|---|---|---|---|---|---|")
    pair = {f"PDC (0–{m:g} kg design)": PDCComputedTorque(model, d), "CT, same bandwidth": bandwidth_ct(model, lam_p)}
    print(f"   runs from {'the trajectory (e0 = 0)' if on_trajectory else 'the config initial state'}")
    if model is not robot:
        print(f"   both on the law's model: the robot carrying {model.payload.mass:g} kg at {model.payload.link}")
    lo = float(d.options["requested"]["payload_mass"][0])
    for mm in (masses if masses is not None else (0.0, 0.5 * m, m)):
        plant = robot.with_payload(mm) if mm > 0 else robot
        claimed = lo <= mm <= m
        for label, ctrl in pair.items():
            r, e, p, worst, whole = run_row(plant, ctrl, sc, rate, t_final, limits, on_trajectory)
            inside = bool(np.all(worst <= d.ultimate.bound))
            print(f"| {mm:g}{'' if claimed else ' (outside the certified range)'} | {label} | {r:.3e} | {e:.5g} | "
                  f"{p:.3g} | {np.max(worst):.3g} | {inside} | {np.max(whole):.3g} | "
                  f"{bool(np.all(whole <= d.ultimate.bound))} |", flush=True)


if __name__ == "__main__":
    main()
