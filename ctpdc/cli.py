"""The ``ctpdc`` command line: a thin layer over the public API.

Exit codes: 0 success, 1 infeasible design or failed certificate, 2 bad input.
User errors print one line (no traceback).
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from .errors import CtpdcError

__all__ = ["main"]


def _cmd_robots(args) -> int:
    from .robot import builtin_robots, left_out, load_robot
    from rich.console import Console
    from rich.table import Table

    table = Table(title="built-in robots")
    for col in ("name", "dof", "source", "description"):
        table.add_column(col)
    for name, entry in builtin_robots().items():
        dof = str(load_robot(name).n) if args.dof else "-"
        table.add_row(name, dof, entry.source, entry.description)
    console = Console()
    console.print(table)
    if args.verbose:
        for name, why in left_out().items():
            console.print(f"left out: {name}: {why}")
    return 0


def _cmd_info(args) -> int:
    from .factorization import factorize
    from .robot import load_robot

    robot = load_robot(args.robot)
    print(robot.summary())
    lam = robot.check_mass_matrix(samples=args.samples, seed=args.seed)
    print(f"M(q) positive definite at {args.samples} random states (smallest eigenvalue {lam:.4g})")
    rng = np.random.default_rng(args.seed)
    q, v = robot.random_states(args.samples, rng)
    qd, vd = robot.random_states(args.samples, rng)
    worst, nodes = 0.0, []
    for i in range(args.samples):
        f = factorize(robot, q[i], v[i], qd[i], vd[i])
        worst = max(worst, f.relative_residual)
        nodes.append(f.nodes)
    print(f"factorization N(x_d) - N(x) = N1 e + N2 edot at {args.samples} random pairs over the limits: "
          f"worst relative residual {worst:.2e}, Gauss-Legendre nodes {min(nodes)}-{max(nodes)}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="ctpdc", description="Robust computed-torque (PDC) controllers for URDF manipulators.")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("robots", help="list the built-in robots")
    r.add_argument("--dof", action="store_true", help="load each robot to show its dof")
    r.add_argument("-v", "--verbose", action="store_true", help="also list left-out example-robot-data models")
    r.set_defaults(func=_cmd_robots)
    i = sub.add_parser("info", help="model summary and a factorization check of a robot")
    i.add_argument("robot", help="built-in name or URDF path")
    i.add_argument("--samples", type=int, default=200)
    i.add_argument("--seed", type=int, default=0)
    i.set_defaults(func=_cmd_info)
    return p


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except CtpdcError as exc:
        print(f"ctpdc: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print("ctpdc: interrupted", file=sys.stderr)
        return 130
