"""The ``ctpdc`` command line: a thin layer over the public API (see :mod:`ctpdc.scenario`).

Exit codes: 0 success, 1 infeasible design or failed certificate, 2 bad input
(unknown robot, bad config field, missing file). User errors print one line,
never a traceback. Progress bars go to stderr, only on a terminal and without
``--quiet``.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np

from .errors import CtpdcError, InputError

__all__ = ["main", "build_parser"]


def _progress(args) -> bool:
    return not args.quiet and sys.stderr.isatty()


def _console():
    from rich.console import Console

    return Console(highlight=False, soft_wrap=True)


def _backend(args):
    return getattr(args, "scheduler", None)


def _overrides(args, mapping: dict) -> dict:
    return {key: getattr(args, attr) for attr, key in mapping.items() if getattr(args, attr, None) is not None}


# -- robots / info --------------------------------------------------------------

def _cmd_robots(args) -> int:
    from rich.table import Table

    from .robot import builtin_robots, left_out, load_robot

    table = Table(title="built-in robots")
    for col in ("name", "dof", "source", "description"):
        table.add_column(col)
    for name, entry in builtin_robots().items():
        table.add_row(name, str(load_robot(name).n), entry.source, entry.description)
    console = _console()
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


# -- design / verify --------------------------------------------------------------

def _option_flags() -> list:
    """The design options with a command-line flag (``flag=True`` in :class:`~ctpdc.synthesis.DesignOptions`)."""
    from .synthesis.options import option_specs

    return [o for o in option_specs() if o.flag]


def _add_option_flags(parser) -> None:
    """``--<option>`` for each flagged design option: its choices or type, its meaning and unit."""
    from .synthesis.options import Choice, Integer, Maybe, Real

    for o in _option_flags():
        check = o.check.check if isinstance(o.check, Maybe) else o.check
        kw = {"choices": list(check.options)} if isinstance(check, Choice) else \
            {"type": float} if isinstance(check, Real) else {"type": int} if isinstance(check, Integer) else {}
        doc = o.doc + (f" [{o.unit}]" if o.unit else "")
        parser.add_argument("--" + o.name.replace("_", "-"), dest=o.name, help=doc.replace("%", "%%"), **kw)


def _design_flags() -> dict:
    """Flag (argparse dest) → config key of ``ctpdc design``."""
    flags = {o.name: f"design.{o.name}" for o in _option_flags()}
    flags.update({"samples": "bounds.samples", "seed": "bounds.seed", "margin": "bounds.margin",
                  "verify_samples": "verify.samples"})
    return flags


def _verification_ok(design) -> bool:
    v = design.verification
    return v is None or bool(v.get("holds"))


def _cmd_design(args) -> int:
    from .scenario import load_scenario, run_design, run_verify

    console = _console()
    if Path(args.out).is_dir():  # before the work, not after it
        raise InputError(f"--out {args.out}: is a folder; give the design file's path, "
                         f"e.g. {Path(args.out) / 'design.json'}")
    sc = load_scenario(args.robot, config=args.config, overrides=_overrides(args, _design_flags()))
    console.print(f"[bold]ctpdc design[/bold] {sc.robot.name} (n = {sc.robot.n}) from {sc.config.source}")
    bounds, design = run_design(sc, progress=_progress(args), n_jobs=args.jobs, backend=_backend(args))
    console.print(f"sector bounds: {len(bounds.names)} scheduled entries, margin {bounds.margin:g}, "
                  f"{bounds.validation_outside} of {bounds.validate} held-out samples outside")
    if design.certified and not args.no_verify:
        v = run_verify(sc, design, progress=_progress(args), n_jobs=args.jobs, backend=_backend(args))
        design = design.with_verification(v.to_dict())
    out = Path(args.out)
    good = design.certified and _verification_ok(design)
    if not good and _holds_certified_design(out):
        out = out.with_name(out.stem + ".failed.json")  # never replace a good design with a failed one
        console.print(f"{args.out} holds a certified design: this failed one goes to {out} instead")
    design.save(out)
    console.print(design.summary())
    if design.verification is not None:
        console.print(_verification_line(design.verification))
    console.print(design.headline())
    console.print(f"design written to {out}")
    return 0 if good else 1


def _holds_certified_design(path: Path) -> bool:
    from .synthesis import load_design

    if not path.is_file():
        return False
    try:
        old = load_design(path)
    except CtpdcError:
        return False
    return bool(old.certified) and _verification_ok(old)


def _verification_line(v: dict) -> str:
    return (f"verification on the true closed loop ({v.get('samples')} states"
            f"{' + adversarial search' if v.get('adversarial') else ''}): worst eigenvalue "
            f"{v.get('worst_eigenvalue'):+.4e}, violating fraction {100 * v.get('violation_fraction', float('nan')):.3f} %, "
            f"holds: {v.get('holds')}")


def _refuse(path, design, what) -> int:
    """Exit 1 with one line: a design that is not certified (as stored, or on load) is not run."""
    print(f"ctpdc: {path}: refusing to {what} a design that is not certified: {design.message}", file=sys.stderr)
    return 1


def _robot_of(design):
    from .robot import load_robot, robot_from_options

    opts = (design.robot or {}).get("load_options")
    if opts:
        return robot_from_options(opts)
    name = (design.robot or {}).get("name")
    if not name:
        raise InputError("the design file does not say which robot it is for (field robot.name)")
    return load_robot(name)


def _cmd_verify(args) -> int:
    from .synthesis import load_design
    from .verification import verify

    console = _console()
    design = load_design(args.design)
    if not design.certified:
        return _refuse(args.design, design, "verify")
    robot = _robot_of(design)
    v = verify(design, robot, samples=args.samples, seed=args.seed, adversarial=not args.no_adversarial,
               n_jobs=args.jobs, backend=_backend(args), progress=_progress(args))
    console.print(v.summary())
    console.print(design.headline())
    if not args.no_save:
        design.with_verification(v.to_dict()).save(args.design)
        console.print(f"verification stored in {args.design}")
    return 0 if v.holds else 1


# -- simulate / demo / bench ------------------------------------------------------

_SIM_FLAGS = {"t_final": "simulate.t_final", "control_rate": "simulate.control_rate", "dt": "simulate.dt",
              "mismatch": "simulate.mismatch", "noise": "simulate.noise"}


def _cmd_simulate(args) -> int:
    from rich.table import Table

    from .scenario import load_scenario, run_comparison, run_design
    from .simulation.plots import plot_errors, plot_torques, plot_tracking
    from .synthesis import load_design

    console = _console()
    target = args.target
    design = None
    if target.endswith(".json"):  # a design file (load_design reports a missing or bad one)
        design = load_design(target)
        if not design.certified:
            return _refuse(target, design, "simulate")
        info = design.robot or {}
        robot_name = (info.get("load_options") or {}).get("source") or info.get("name")  # a URDF path or a name
        sc = load_scenario(robot_name, config=args.config, overrides=_overrides(args, _SIM_FLAGS))
        sc = dataclasses.replace(sc, robot=_robot_of(design))
    else:
        sc = load_scenario(target, config=args.config, overrides=_overrides(args, _SIM_FLAGS))
        _, design = run_design(sc, progress=_progress(args), n_jobs=args.jobs, backend=_backend(args))
        if not design.certified:
            console.print(design.summary())
            console.print("no certified design to simulate: relax the design options (see above)")
            return 1
    cmp = run_comparison(sc, design, progress=_progress(args))
    out = Path(args.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    noise_start = getattr(sc.noise, "start", None)
    if cmp.logs:
        plot_tracking(cmp.logs, out / "positions.png", kind="position", noise_start=noise_start)
        plot_tracking(cmp.logs, out / "velocities.png", kind="velocity", noise_start=noise_start)
        plot_torques(cmp.logs, out / "torques.png", noise_start=noise_start)
        plot_errors(cmp.logs, out / "errors.png", noise_start=noise_start)
    table = Table(title=f"{sc.robot.name}: classical CT vs proposed PDC ({cmp.noise} noise, mass x{cmp.mismatch:g})")
    for col in ("controller", "RMS |e| [rad]", "RMS |e| after 5 s", "int |tau|^2 dt", "peak |tau|", "settling [s]"):
        table.add_column(col)
    for name, m in cmp.metrics.items():
        table.add_row(name, f"{m.rms_error:.4g}", f"{m.rms_error_tail:.3g}", f"{m.torque_energy:.4g}",
                      f"{max(m.peak_torque):.4g}", f"{m.settling_time:.3g}")
    console.print(table)
    for name, err in cmp.errors.items():
        console.print(f"{name}: stopped: {err}")
    console.print(f"plots in {out}/")
    return 0 if not cmp.errors else 1


def _cmd_demo(args) -> int:
    from .simulation.demo import run_demo

    console = _console()
    res = run_demo(args.out_dir, quick=args.quick, progress=_progress(args))
    console.print(f"paper's RR example end to end ({'quick' if args.quick else 'full'} run, {res.wall_time:.1f} s); "
                  f"PDC design: {res.design_source}")
    for scenario in res.less_energy:
        console.print(f"  {scenario:>10s}: proposed law used {'LESS' if res.less_energy[scenario] else 'MORE'} "
                      f"torque energy than classical CT, {'lower' if res.less_peak[scenario] else 'higher'} peak torque")
    console.print(f"report: {res.report}  (figures beside it)")
    return 0 if res.certified else 1


def _cmd_bench(args) -> int:
    from .bench import run_bench

    res = run_bench(args.out_dir, robots=args.robots or None, quick=args.quick, progress=_progress(args),
                    n_jobs=args.jobs, backend=_backend(args))
    print(res.markdown)
    print(f"results in {args.out_dir}/ (bench.md, bench.csv, bench.png)")
    return 0


# -- parser -----------------------------------------------------------------------

class _Parser(argparse.ArgumentParser):
    """argparse with the CLI's one-line error format (``ctpdc: error: ...``, exit 2)."""

    def error(self, message):
        sub = self.prog[len("ctpdc"):].strip() if self.prog.startswith("ctpdc") else self.prog
        self.exit(2, f"ctpdc: error: {sub + ': ' if sub else ''}{message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--quiet", action="store_true", help="no progress bars")
    common.add_argument("--jobs", type=int, default=None, metavar="N", help="parallel workers (default: all cores)")
    common.add_argument("--scheduler", default=None, metavar="ADDRESS",
                        help="run parallel work on a Dask cluster (e.g. tcp://host:8786; needs ctpdc[dask])")
    p = _Parser(prog="ctpdc", description="Design, certify and simulate robust computed-torque "
                                "(PDC) tracking controllers for URDF manipulators. Sign: e = q_d - q.")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    r = sub.add_parser("robots", parents=[common], help="list the built-in robots (name, dof, source)")
    r.add_argument("-v", "--verbose", action="store_true", help="also list left-out example-robot-data models")
    r.set_defaults(func=_cmd_robots)

    i = sub.add_parser("info", parents=[common], help="model summary and a factorization check of a robot")
    i.add_argument("robot", help="built-in name or URDF path")
    i.add_argument("--samples", type=int, default=200, help="random states checked (default 200)")
    i.add_argument("--seed", type=int, default=0)
    i.set_defaults(func=_cmd_info)

    d = sub.add_parser("design", parents=[common], help="bounds, LMI design and verification; writes a design file",
                       description="Run the pipeline on a robot: sector bounds over the domain, the LMI design, "
                       "and verification on the true closed loop. Options override the config "
                       "(default config: the robot's built-in one in configs/, if any).")
    d.add_argument("robot", nargs="?", default=None, help="built-in name or URDF path (or give --config)")
    d.add_argument("--config", help="TOML scenario file or built-in config name")
    d.add_argument("--out", default="design.json", help="design file to write (default design.json)")
    _add_option_flags(d)
    d.add_argument("--samples", type=int, help="bounds samples")
    d.add_argument("--seed", type=int, help="bounds seed")
    d.add_argument("--margin", type=float, help="bounds safety margin (fraction of span)")
    d.add_argument("--verify-samples", type=int, dest="verify_samples")
    d.add_argument("--no-verify", action="store_true", help="skip the verification")
    d.set_defaults(func=_cmd_design)

    v = sub.add_parser("verify", parents=[common], help="verify a design file on the true closed loop",
                       description="Sample the domain, compute lambda_max(He(P D (A + B F)) + 2 alpha P) with the "
                       "real M(q) and factorization, search adversarially, store the result in the file.")
    v.add_argument("design", help="design file (JSON)")
    v.add_argument("--samples", type=int, default=100_000)
    v.add_argument("--seed", type=int, default=1)
    v.add_argument("--no-adversarial", action="store_true")
    v.add_argument("--no-save", action="store_true", help="do not store the result in the design file")
    v.set_defaults(func=_cmd_verify)

    s = sub.add_parser("simulate", parents=[common], help="closed loop: classical CT vs the PDC law, with plots",
                       description="Simulate a design file (or design first for a robot name) against classical "
                       "computed torque; writes PNG plots and prints metrics.")
    s.add_argument("target", help="design file (.json) or robot name / URDF")
    s.add_argument("--config", help="TOML scenario file or built-in config name")
    s.add_argument("--out-dir", default="out/simulate")
    s.add_argument("--t-final", type=float, dest="t_final")
    s.add_argument("--control-rate", type=float, dest="control_rate", help="[Hz]")
    s.add_argument("--dt", type=float, help="plant RK4 step [s]")
    s.add_argument("--noise", choices=["none", "paper", "gaussian"])
    s.add_argument("--mismatch", type=float, help="plant mass/inertia scale (1 = exact model)")
    s.set_defaults(func=_cmd_simulate)

    m = sub.add_parser("demo", parents=[common], help="the paper's RR example end to end, with a report",
                       description="Model, bounds (beside the paper's Table I), designs, verification, simulations "
                       "of classical vs proposed with and without noise and with mass mismatch, plots and a "
                       "markdown report whose numbers come from this run.")
    m.add_argument("--out-dir", default="out/demo")
    m.add_argument("--quick", action="store_true", help="shorter runs and fewer samples")
    m.set_defaults(func=_cmd_demo)

    b = sub.add_parser("bench", parents=[common], help="the benchmark suite across the built-in robots",
                       description="For every built-in robot: bounds, design, verification and simulation "
                       "against classical CT; a markdown and CSV table and a figure.")
    b.add_argument("--robots", nargs="*", help="subset of built-in robots")
    b.add_argument("--out-dir", default="out/bench")
    b.add_argument("--quick", action="store_true", help="fewer samples and shorter runs")
    b.set_defaults(func=_cmd_bench)
    return p


def main(argv=None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --help (0) or a usage error (2): return the code, as for every command
        return exc.code if isinstance(exc.code, int) else 2
    try:
        return int(args.func(args) or 0)
    except CtpdcError as exc:
        print(f"ctpdc: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except FileNotFoundError as exc:
        print(f"ctpdc: error: {exc.filename or exc}: no such file (check the path)", file=sys.stderr)
        return 2
    except OSError as exc:  # e.g. --out is a folder or not writable
        print(f"ctpdc: error: {exc.filename or ''}: {exc.strerror or exc} (check the path and its permissions)",
              file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("ctpdc: interrupted; files already written are intact", file=sys.stderr)
        return 130
