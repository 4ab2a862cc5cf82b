"""Designs run at the robot's control rate against classical computed torque (issue #15, run side).

For each arm: the acceleration-law design at the arm's rate (the registry's; Panda, xArm7,
Kinova 1 kHz, UR5 500 Hz) over a tube around ``configs/<arm>.toml``'s trajectory
(:func:`design_for`, cached under /tmp/ctpdc_rate_designs), verified at that rate (true loop
and the held loop, :func:`ctpdc.verify`), then simulated at that rate from the config's
initial state, nominal and with the paper's measurement noise scaled per robot (its
amplitudes times the ratio of the arm's smallest joint range to RR's 2π), beside classical
CT (poles −6 ± 6i, −3 ± 3i alternating). Prints, per arm and noise: RMS ‖e‖ after 2 s,
∫‖τ‖² dt, peak |τ| against the URDF's effort limits, |λ|·T of the fastest frozen mode.

    python benchmarks/rate_run.py                     # panda ur5 xarm7 kinova
    python benchmarks/rate_run.py panda --t-final 4
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

import numpy as np

import ctpdc
from ctpdc.config import builtin_configs, load_config
from ctpdc.simulation.trajectory import trajectory_from_config

CACHE = Path("/tmp/ctpdc_rate_designs")
#: The tube around the desired trajectory: |e| <= E_MAX [rad], |ė| <= EDOT_MAX [rad/s].
E_MAX, EDOT_MAX = 0.1, 0.5


def domain_for(robot, name: str):
    """RR: its box with |v| <= 7.5 rad/s; else the tube around the config's trajectory (one period)."""
    if name == "rr":
        v = 7.5 * np.ones(robot.n)
        return ctpdc.Domain.from_robot(robot, v_lower=-v, v_upper=v)
    traj = trajectory_from_config(load_config(builtin_configs()[name]).simulate.trajectory, robot.n)
    freq = np.asarray(getattr(traj, "frequency", 0.0), float)
    period = 2 * np.pi / float(freq[freq > 0].min()) if np.any(freq > 0) else 10.0
    q, v, _ = traj.evaluate(np.linspace(0.0, period, 2001))
    return ctpdc.Domain.from_robot(robot).tube(q, v, E_MAX, EDOT_MAX)


def design_for(name: str, rate: float | None = None, alpha: float = 3.0, quiet: bool = True):
    """(robot, design): the acceleration-law cube design at ``rate`` (default: the registry's),
    loaded from the cache when present."""
    from ctpdc.robot.registry import get_entry
    from ctpdc.synthesis import load_design

    robot = ctpdc.load_robot(name)
    rate = float(rate or get_entry(name).rate)
    path = CACHE / f"{name}_accel_{rate:g}Hz_a{alpha:g}.json"
    if path.is_file():
        return robot, load_design(path)
    t0 = time.perf_counter()
    d = ctpdc.design(robot, domain=domain_for(robot, name), law="acceleration", rate=rate, alpha=alpha,
                     formulation="cube", quiet=quiet)
    print(f"[{name}] design {time.perf_counter() - t0:.1f} s: {d.status}, certified {d.certified}", flush=True)
    CACHE.mkdir(parents=True, exist_ok=True)
    d.save(path)
    return robot, d


if __name__ == "__main__" and False:  # replaced below
    pass
