"""The ``ctpdc`` command line: a thin layer over the public API (see :mod:`ctpdc.scenario`).

Exit codes: 0 success, 1 infeasible design or failed certificate, 2 bad input
(unknown robot, bad config field, missing file). User errors print one line,
never a traceback, with their hints written as command-line flags
(:meth:`ctpdc.errors.CtpdcError.render`). Progress goes to stderr unless
``--quiet``: bars and a status line on a terminal, one line per stage with its
elapsed time (and the solver's iterations every few seconds) otherwise
(:class:`ctpdc.parallel.ProgressLog`).

``design`` and ``simulate`` say which domain the design used (box or tube, :func:`ctpdc.scenario.domain_words`),
its law and rate, and for a weak certified design (α far below classical CT's decay) or an initial
error outside the certified level set what to relax, as flags (:func:`ctpdc.scenario.design_advice`);
``simulate`` also gives each controller's peak |τ| over the URDF's effort limits.

Robot options are one set (:class:`ctpdc.robot.LoadOptions`): ``--allow``,
``--lock``, ``--armature``, ``--damping``, ``--coulomb-friction`` and the
config's [robot] keys, on ``info``, ``design``, ``verify`` and ``simulate``.
Flags override the config. A design file stores the options its robot was
loaded with; ``verify`` and ``simulate`` rebuild that robot from them, and
flags or [robot] keys of a given ``--config`` change the plant only (see
:func:`ctpdc.scenario.load_design_scenario`).
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

from .errors import CtpdcError, InputError

__all__ = ["main", "build_parser"]


def _progress(args) -> bool:
    return not args.quiet and sys.stderr.isatty()


def _log(args):
    from .parallel import ProgressLog

    return ProgressLog.for_cli(args.quiet)


def _console():
    from rich.console import Console

    # no markup: brackets in units ("[rad]") and messages ("‖[q; v]‖") are text; piped output is
    # 160 columns wide, so that tables keep their numbers whole
    return Console(highlight=False, soft_wrap=True, markup=False, width=None if sys.stdout.isatty() else 160)


def _backend(args):
    return getattr(args, "scheduler", None)


def _overrides(args, mapping: dict) -> dict:
    return {key: getattr(args, attr) for attr, key in mapping.items() if getattr(args, attr, None) is not None}


#: Flags whose name is not --<dest>.
_FLAG_OF_DEST = {"saturation": "--no-torque-limits", "adversarial": "--no-adversarial", "payload_mass": "--payload"}


def _flags(*mappings) -> dict:
    """Config key → the flag that sets it, for error messages (:meth:`ctpdc.config.Config.merged`)."""
    return {key: _FLAG_OF_DEST.get(dest, "--" + dest.replace("_", "-")) for m in mappings for dest, key in m.items()}


# -- robot options ------------------------------------------------------------------

def _names(text: str) -> list:
    """'a,b' → ['a', 'b'] (argparse type of --allow)."""
    out = [x.strip() for x in text.split(",") if x.strip()]
    if not out:
        raise argparse.ArgumentTypeError(f"expected a comma-separated list of names, got {text!r}")
    return out


def _lock_list(text: str):
    """'j1,j2' → ['j1', 'j2']; 'j1=0.1,j2=0' → {'j1': 0.1, 'j2': 0.0} (argparse type of --lock)."""
    items = _names(text)
    if not any("=" in x for x in items):
        return items
    out = {}
    for x in items:
        name, sep, value = x.partition("=")
        try:
            out[name.strip()] = float(value) if sep else 0.0
        except ValueError:
            raise argparse.ArgumentTypeError(f"{x!r}: expected joint=value [rad or m]") from None
    return out


def _numbers(text: str):
    """'0.1' → 0.1 (every joint); '0.1,0.2' → [0.1, 0.2] (one per joint)."""
    try:
        values = [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number or a comma-separated list of numbers, "
                                         f"got {text!r}") from None
    if not values:
        raise argparse.ArgumentTypeError(f"expected a number or a comma-separated list of numbers, got {text!r}")
    return values[0] if len(values) == 1 and "," not in text else values


#: Robot flag (argparse dest) → config key; the meaning and units are the [robot] keys'.
_ROBOT_FLAGS = {"allow": "robot.allow", "lock": "robot.lock", "armature": "robot.armature",
                "damping": "robot.damping", "coulomb_friction": "robot.coulomb_friction"}


def _add_robot_flags(parser, *, config: bool = True) -> None:
    """--config, --allow, --lock and the drive options: the [robot] keys as flags."""
    from .config import config_keys

    keys = {k.key: k for k in config_keys() if k.section == "robot"}
    if config:
        parser.add_argument("--config", help="TOML scenario file or built-in config name "
                            "(every key: ctpdc config --example)")
    g = parser.add_argument_group("robot options (override the config's [robot] keys)")
    g.add_argument("--allow", type=_names, metavar="NAMES", help="URDF-gate overrides, comma-separated: "
                   + ", ".join(sorted(_allow_names())))
    g.add_argument("--lock", type=_lock_list, metavar="JOINTS",
                   help="joints held fixed, comma-separated (name or name=value [rad or m])")
    for dest in ("armature", "damping", "coulomb_friction"):
        k = keys[dest]
        g.add_argument("--" + dest.replace("_", "-"), dest=dest, type=_numbers, metavar="X[,X...]",
                       help=f"{k.doc}: one number, or one per joint [{k.unit}]".replace("%", "%%"))


def _allow_names():
    from .robot.urdf import ALLOW

    return ALLOW


def _robot_overrides(args) -> dict:
    return _overrides(args, _ROBOT_FLAGS)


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
    from .scenario import robot_of_config, scenario_config

    robot = robot_of_config(scenario_config(args.robot, config=args.config, overrides=_robot_overrides(args),
                                            flags=_flags(_ROBOT_FLAGS)))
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


def _vector(text: str) -> list:
    """'0,3' or '0:3' → [0.0, 3.0] (argparse type of a list-valued design option; the length is
    the option's check's)."""
    try:
        values = [float(x) for x in text.replace(":", ",").split(",") if x.strip()]
    except ValueError:
        values = []
    if not values:
        raise argparse.ArgumentTypeError(f"expected numbers separated by commas (or lo:hi), got {text!r}")
    return values


def _mass_range(text: str) -> list:
    """--payload: 'lo:hi' (or 'lo,hi') [kg] → [lo, hi]; one mass 'm' → [m, m]."""
    values = _vector(text)
    return values * 2 if len(values) == 1 else values


def _number(text: str, positive: bool) -> float:
    try:
        x = float(text)
    except ValueError:
        x = math.nan
    if not math.isfinite(x) or x < 0 or (positive and x == 0):
        raise argparse.ArgumentTypeError(f"expected a finite number {'> 0' if positive else '>= 0'}, got {text!r}")
    return x


def _positive(text: str) -> float:
    """A finite number > 0 (argparse type)."""
    return _number(text, True)


def _non_negative(text: str) -> float:
    """A finite number >= 0 (argparse type)."""
    return _number(text, False)


#: Design options with a shorter flag besides --<option>, and the argparse type of that option.
_OPTION_ALIASES = {"payload_mass": (("--payload",), _mass_range)}


def _add_option_flags(parser) -> None:
    """``--<option>`` for each flagged design option: its choices or type, its meaning and unit."""
    from .synthesis.options import Choice, Integer, Maybe, Real, Vector

    for o in _option_flags():
        check = o.check.check if isinstance(o.check, Maybe) else o.check
        kw = {"choices": list(check.options)} if isinstance(check, Choice) else \
            {"type": float} if isinstance(check, Real) else {"type": int} if isinstance(check, Integer) else \
            {"type": _vector, "metavar": "X[,X...]"} if isinstance(check, Vector) else {}
        aliases, kind = _OPTION_ALIASES.get(o.name, ((), None))
        if kind is not None:
            kw.update(type=kind, metavar="LO:HI")
        doc = o.doc + (f" [{o.unit}]" if o.unit else "")
        parser.add_argument("--" + o.name.replace("_", "-"), *aliases, dest=o.name, help=doc.replace("%", "%%"), **kw)


def _design_flags() -> dict:
    """Flag (argparse dest) → config key of ``ctpdc design``."""
    flags = {o.name: f"design.{o.name}" for o in _option_flags()}
    flags.update({"samples": "bounds.samples", "seed": "bounds.seed", "margin": "bounds.margin",
                  "verify_samples": "verify.samples"})
    return flags


def _verification_ok(design) -> bool:
    v = design.verification
    return v is None or bool(v.get("holds"))


def _rate_words(sc) -> str:
    """Where a design's rate came from: [design] rate (or --rate), or the registry's."""
    from .scenario import registry_rate

    if sc.config.design.rate is not None:
        return "[design] rate or --rate"
    rate, source = registry_rate(sc)
    return source if rate is not None else "given"


def _cmd_design(args) -> int:
    from .scenario import domain_words, design_advice, load_scenario, run_design, run_verify

    console = _console()
    if Path(args.out).is_dir():  # before the work, not after it
        raise InputError(f"--out {args.out}: is a folder; give the design file's path, "
                         f"e.g. {Path(args.out) / 'design.json'}")
    log = _log(args)
    sc = load_scenario(args.robot, config=args.config,
                       overrides={**_overrides(args, _design_flags()), **_robot_overrides(args)},
                       flags=_flags(_design_flags(), _ROBOT_FLAGS))
    console.print(f"ctpdc design {sc.robot.name} (n = {sc.robot.n}) from {sc.config.source}")
    bounds, design = run_design(sc, progress=_progress(args), n_jobs=args.jobs, backend=_backend(args), log=log)
    entries = "M(q)^-1 N1, M(q)^-1 N2" if design.law == "acceleration" else "N1, N2"
    console.print(f"sector bounds: p = {len(bounds.names)} scheduled parameters (the entries of {entries} that "
                  f"vary over the domain), margin {bounds.margin:g}, {bounds.validation_outside} of {bounds.validate} "
                  f"held-out samples outside")
    console.print(f"domain: {domain_words(design.domain)}; law {design.law}, "
                  + ("continuous time" if design.rate is None else f"rate {design.rate:g} Hz ({_rate_words(sc)})"))
    if design.certified and not args.no_verify:
        v = run_verify(sc, design, progress=_progress(args), n_jobs=args.jobs, backend=_backend(args), log=log)
        design = design.with_verification(v.to_dict())
    out = Path(args.out)
    good = design.certified and _verification_ok(design)
    if not good and _holds_certified_design(out):
        out = out.with_name(out.stem + ".failed.json")  # never replace a good design with a failed one
        console.print(f"{args.out} holds a certified design: this failed one goes to {out} instead")
    design.save(out)
    console.print(design.summary("cli"))
    if design.verification is not None:
        console.print(_verification_line(design.verification))
    console.print(design.headline("cli"))
    advice = design_advice(sc, design)
    if advice is not None:
        console.print(advice.render("cli"))
    console.print(f"design written to {out} (with the robot's load options: verify and simulate reload them)")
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
    held = v.get("held")
    at = "" if not held else (f"; held loop at {held.get('rate'):g} Hz: decay {held.get('decay'):+.4g} 1/s "
                              f"(claimed {held.get('alpha'):g})")
    return (f"verification on the true closed loop ({v.get('samples')} states"
            f"{' + adversarial search' if v.get('adversarial') else ''}): worst eigenvalue "
            f"{v.get('worst_eigenvalue'):+.4e}, violating fraction {100 * v.get('violation_fraction', float('nan')):.3f} %"
            f"{at}, holds: {v.get('holds')}")


def _refuse(path, design, what) -> int:
    """Exit 1 with one line: a design that is not certified (as stored, or on load) is not run."""
    print(f"ctpdc: {path}: refusing to {what} a design that is not certified: "
          f"{design.message_in('cli')}", file=sys.stderr)
    return 1


_VERIFY_FLAGS = {"samples": "verify.samples", "seed": "verify.seed", "adversarial": "verify.adversarial"}


def _plant_note(sc) -> str | None:
    """What differs between the plant and the design's robot, or None."""
    if sc.plant is None:
        return None
    a, b = sc.robot.options, sc.plant.options
    diff = [f"{f}: {getattr(b, f)!r} (design: {getattr(a, f)!r})" for f in
            ("allow", "position_limits", "velocity_limits", "gravity", "armature", "damping", "coulomb_friction")
            if getattr(a, f) != getattr(b, f)]
    return "plant differs from the design's robot (the controller keeps the design's model): " + \
        ("; ".join(diff) or "same options")


def _payload_parameters(design, masses):
    """The parameter set verify checks with ``--payload LO:HI`` (``masses`` [lo, hi] or [m] as
    :func:`_mass_range` parses it, [kg]): the design's, with that mass range."""
    import dataclasses

    from .embedding.payload import ParameterSet
    from .errors import InputError

    if masses is None:
        return None
    ub = design.ultimate
    if ub is None or ub.parameters.payload is None:
        raise InputError("--payload: the design has no payload range to check (design it with payload_mass)")
    if len(masses) != 2:
        raise InputError(f"--payload: expected LO:HI [kg], got {len(masses)} numbers")
    pl = dataclasses.replace(ub.parameters.payload, mass_lo=masses[0], mass_hi=masses[1])
    return ParameterSet(pl, ub.parameters.relative)


def _cmd_verify(args) -> int:
    from .scenario import load_design_scenario, run_verify
    from .synthesis import load_design

    console = _console()
    design = load_design(args.design)
    if not design.certified:
        return _refuse(args.design, design, "verify")
    parameters = _payload_parameters(design, args.payload)
    args.adversarial = False if args.no_adversarial else None
    sc = load_design_scenario(design, config=args.config,
                              overrides={**_overrides(args, _VERIFY_FLAGS), **_robot_overrides(args)},
                              flags=_flags(_VERIFY_FLAGS, _ROBOT_FLAGS))
    note = _plant_note(sc)
    if note:
        console.print(note)
    rate = "design" if args.rate is None else args.rate
    v = run_verify(sc, design, progress=_progress(args), n_jobs=args.jobs, backend=_backend(args), log=_log(args),
                   rate=rate, parameters=parameters)
    console.print(v.summary())
    console.print(design.headline("cli"))
    if not args.no_save:
        design.with_verification(v.to_dict()).save(args.design)
        console.print(f"verification stored in {args.design}")
    return 0 if v.holds else 1


# -- simulate / demo / bench ------------------------------------------------------

_SIM_FLAGS = {"t_final": "simulate.t_final", "rate": "simulate.control_rate", "dt": "simulate.dt",
              "mismatch": "simulate.mismatch", "payload": "simulate.payload", "noise": "simulate.noise",
              "initial_error": "simulate.initial_error",
              "saturation": "simulate.saturation"}

_NOISE_WORDS = {"none": "no measurement noise", "paper": "the paper's measurement noise (eq. 18)",
                "gaussian": "Gaussian measurement noise"}


def _noise_words(sc) -> str:
    nz = sc.config.simulate.noise
    words = _NOISE_WORDS[nz.kind]
    return words if nz.kind == "none" else f"{words} from {nz.start:g} s"


def _torque_limits_words(sc) -> str:
    sat = sc.config.simulate.saturation
    if sat is None:
        return "torque limits: off (no saturation)"
    if sat == "effort_limits":
        lim = ", ".join(f"{x:.4g}" for x in sc.true_robot.effort_limit)
        return f"torque limits: the URDF's effort limits [{lim}] N·m or N (off: --no-torque-limits)"
    return f"torque limits: [simulate] saturation = {sat} N·m or N"


def _roa_words(sc, design) -> str:
    """The certified level set and where the simulation's ē0 is in it (and in the tube), in words,
    with what would cover ē0 when it is outside (:func:`ctpdc.scenario.design_advice`)."""
    from .scenario import design_advice

    level = (design.roa or {}).get("level")
    if level is None or not np.all(np.isfinite(design.P)):
        return "region of attraction: none (the design has no certificate)"
    qd0, vd0, _ = sc.trajectory.evaluate(0.0)
    e0 = np.concatenate([qd0 - sc.q0, vd0 - sc.v0])
    v0 = float(e0 @ design.P @ e0)
    where = "inside" if v0 <= level else "outside"
    advice = design_advice(sc, design, e0) if where == "outside" else None
    text = (f"region of attraction: the certified level set V(ē) = ēᵀ P ē <= c = {level:.4g}; the simulation's "
            f"initial error ē0 = [q_d(0) - q(0); v_d(0) - v(0)] has V(ē0) = {v0:.4g}")
    if advice is None:  # the advice says where e0 is itself
        text += f": e0 {where} the certified level set"
    dom = design.domain
    if dom.is_tube:
        width = np.concatenate([dom.e_max, dom.edot_max])
        out = np.flatnonzero(np.abs(e0) > width)
        if out.size:
            i = int(out[0])
            what = "e" if i < sc.robot.n else "ė"
            text += (f"; ē0 is outside the design's tube ({what}0 of joint {i % sc.robot.n + 1} is "
                     f"{abs(e0[i]):.4g} > {width[i]:g})")
    return text + ("" if advice is None else f". {advice.render('cli')}")


def _payload_words(sc, design) -> str:
    """', payload 1.5 kg on <link>' when the simulated plant carries one ([simulate] payload)."""
    mass = sc.config.simulate.payload
    if not mass:
        return ""
    link = (design.options or {}).get("payload_link") or sc.robot.flange
    return f", payload {mass:g} kg on {link}"


def _cmd_simulate(args) -> int:
    from rich.table import Table

    from .scenario import (bound_words, comparison_rate, domain_words, load_design_scenario, load_scenario,
                           peak_ratio, run_comparison, run_design)
    from .simulation.plots import plot_errors, plot_joint_errors, plot_torques, plot_tracking
    from .simulation.simulator import rate_warning
    from .synthesis import load_design

    console = _console()
    target = args.target
    args.saturation = False if args.no_torque_limits else None
    overrides = {**_overrides(args, _SIM_FLAGS), **_robot_overrides(args)}
    flags = _flags(_SIM_FLAGS, _ROBOT_FLAGS)
    if target.endswith(".json"):  # a design file (load_design reports a missing or bad one)
        design = load_design(target)
        if not design.certified:
            return _refuse(target, design, "simulate")
        sc = load_design_scenario(design, config=args.config, overrides=overrides, flags=flags)
    else:
        sc = load_scenario(target, config=args.config, overrides=overrides, flags=flags)
        _, design = run_design(sc, progress=_progress(args), n_jobs=args.jobs, backend=_backend(args),
                               log=_log(args))
        if not design.certified:
            console.print(design.summary("cli"))
            console.print("no certified design to simulate: relax the design options (see above)")
            return 1
    s = sc.config.simulate
    rate, source = comparison_rate(sc, design, args.rate)
    slow = rate_warning(design.rate, rate, "the PDC design")
    if slow:  # before the run: a design run slower than its rate is not covered by its certificate
        console.print(f"warning: {slow}")
    console.print(f"ctpdc simulate {sc.robot.name} (n = {sc.robot.n}) from {sc.config.source}: {s.t_final:g} s, "
                  f"control rate {rate:g} Hz ({source}; --rate to change), law {design.law}, plant step "
                  f"dt <= {s.dt:g} s, {_noise_words(sc)}, plant masses x{s.mismatch:g}{_payload_words(sc, design)}")
    console.print(f"initial state: {sc.initial_state}")
    console.print(_torque_limits_words(sc))
    note = _plant_note(sc)
    if note:
        console.print(note)
    console.print(f"design: {design.law} law, domain {domain_words(design.domain)}")
    console.print(_roa_words(sc, design))
    cmp = run_comparison(sc, design, progress=_progress(args), rate=args.rate)
    console.print(f"fastest closed-loop mode on the trajectory |λ| = {cmp.fastest_mode:.4g} 1/s: |λ|·T = "
                  f"{cmp.hold_ratio:.3g} at {cmp.control_rate:g} Hz")
    out = Path(args.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    noise_start = getattr(sc.noise, "start", None)
    what = f"{sc.robot.name}, {_noise_words(sc)}"
    if cmp.logs:
        plot_tracking(cmp.logs, out / "positions.png", kind="position", noise_start=noise_start,
                      title=f"joint positions vs reference: {what}")
        plot_tracking(cmp.logs, out / "velocities.png", kind="velocity", noise_start=noise_start,
                      title=f"joint velocities vs reference: {what}")
        plot_torques(cmp.logs, out / "torques.png", noise_start=noise_start, title=f"applied torques: {what}")
        plot_errors(cmp.logs, out / "errors.png", noise_start=noise_start,
                    title=f"tracking error and V(ē): {what}")
        if design.ultimate is not None:
            plot_joint_errors(cmp.logs, out / "joint_errors.png", design.ultimate.bound,
                              title=f"|e_i| and the design's ultimate bound: {what}{_payload_words(sc, design)}")
    table = Table(title=f"{sc.robot.name}: classical CT vs proposed PDC ({_noise_words(sc)}, "
                        f"plant masses x{cmp.mismatch:g}, {cmp.control_rate:g} Hz)")
    tail = cmp.tail
    limits = np.asarray(sc.true_robot.effort_limit, float)
    for col in ("controller", "RMS ‖e‖ [rad or m]", f"RMS ‖e‖ after {tail:g} s [rad or m]",
                "∫‖τ‖² dt [N²·m²·s]", "peak |τ| [N·m or N]", "peak |τ| / effort limit (worst joint)",
                "settling [s] (max |e_i| <= 1e-3)"):
        table.add_column(col)
    for name, m in cmp.metrics.items():
        settled = "not settled" if not np.isfinite(m.settling_time) else f"{m.settling_time:.3g}"
        ratio = peak_ratio(m.peak_torque, limits)
        table.add_row(name, f"{m.rms_error:.4g}", f"{m.rms_error_tail:.3g}", f"{m.torque_energy:.4g}",
                      f"{max(m.peak_torque):.4g}", "-" if ratio is None else f"{ratio:.3g}", settled)
    console.print(table)
    for name, err in cmp.errors.items():
        console.print(f"{name}: stopped: {err}")
    if design.ultimate is not None and cmp.metrics:
        console.print(bound_words(design, cmp, sc.config.simulate.payload))
    for w in cmp.warnings:
        console.print(f"warning: {w}")
    console.print(f"plots in {out}/")
    return 0 if not cmp.errors else 1


def _cmd_config(args) -> int:
    from .config import config_keys, example_config

    if args.example:
        print(example_config(), end="")
        return 0
    print("config keys (section, key: type [unit], default: meaning); flags override the file; "
          "a TOML template: ctpdc config --example")
    section = None
    for k in config_keys():
        if k.section != section:
            section = k.section
            print(f"[{section}]" if section else "top level")
        unit = f" [{k.unit}]" if k.unit else ""
        default = "not set" if k.default is None else repr(k.default)
        print(f"  {k.key}: {k.type}{unit}, default {default}: {k.doc}")
    return 0


def _cmd_demo(args) -> int:
    from .simulation.demo import run_demo

    console = _console()
    res = run_demo(args.out_dir, quick=args.quick, progress=_progress(args))
    console.print(f"paper's RR example end to end ({'quick' if args.quick else 'full'} run, {res.wall_time:.1f} s); "
                  f"PDC design: {res.design_source}")
    for scenario in res.less_energy:
        console.print(f"  {scenario:>10s}: proposed law used {'LESS' if res.less_energy[scenario] else 'MORE'} "
                      f"torque energy than classical CT, {'lower' if res.less_peak[scenario] else 'higher'} peak torque")
    for line in (res.at_rate.summary() if res.at_rate is not None else ("section 6 (the design at the rate) failed: the report says why",)):
        console.print(line)
    console.print(f"report: {res.report}  (figures beside it)")
    return 0 if res.certified else 1


def _cmd_bench(args) -> int:
    from .bench import run_bench

    res = run_bench(args.out_dir, robots=args.robots or None, quick=args.quick, progress=_progress(args),
                    n_jobs=args.jobs, backend=_backend(args), mismatch=args.mismatch, payload=args.payload)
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
    _add_robot_flags(i)
    i.set_defaults(func=_cmd_info)

    d = sub.add_parser("design", parents=[common], help="bounds, LMI design and verification; writes a design file",
                       description="Run the pipeline on a robot: sector bounds over the domain, the LMI design, "
                       "and verification on the true closed loop. Options override the config "
                       "(default config: the robot's built-in one in configs/, if any).")
    d.add_argument("robot", nargs="?", default=None, help="built-in name or URDF path (or give --config)")
    _add_robot_flags(d)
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
    v.add_argument("--samples", type=int, help="random states (default: [verify] samples, 100000)")
    v.add_argument("--seed", type=int, help="seed (default: [verify] seed, 1)")
    v.add_argument("--no-adversarial", action="store_true", help="skip the adversarial search")
    v.add_argument("--no-save", action="store_true", help="do not store the result in the design file")
    v.add_argument("--rate", type=float, metavar="HZ", help="control rate of the held-loop check [Hz] "
                   "(default: the design's rate; a continuous-time design has none)")
    v.add_argument("--payload", type=_mass_range, metavar="LO:HI", help="a payload design: check its ultimate bound "
                   "for this payload mass range [kg] (default: the design's own; a wider one shows what it does not "
                   "cover)")
    _add_robot_flags(v)
    v.set_defaults(func=_cmd_verify)

    s = sub.add_parser("simulate", parents=[common], help="closed loop: classical CT vs the PDC law, with plots",
                       description="Simulate a design file (or design first for a robot name) against classical "
                       "computed torque; writes PNG plots and prints metrics.")
    s.add_argument("target", help="design file (.json) or robot name / URDF")
    s.add_argument("--out-dir", default="out/simulate")
    s.add_argument("--t-final", type=float, dest="t_final", help="simulated time [s] (default 10)")
    s.add_argument("--rate", "--control-rate", type=float, dest="rate", metavar="HZ",
                   help="controller rate [Hz] (default: the design's rate; for a design without one, "
                   "[simulate] control_rate, 1000); slower than the design's rate is a warning")
    s.add_argument("--dt", type=float, help="plant RK4 step [s]")
    s.add_argument("--noise", choices=["none", "paper", "gaussian"])
    s.add_argument("--mismatch", type=float, help="plant mass/inertia scale (1 = exact model)")
    s.add_argument("--payload", type=float, metavar="KG", help="mass the plant carries at the design's payload link "
                   "and com (its flange and origin if it has none) [kg]")
    s.add_argument("--initial-error", type=_numbers, dest="initial_error", metavar="E[,E...]",
                   help="e(0) = q_d(0) - q(0) per joint when the config gives no q0 [rad or m] (default 0.05)")
    s.add_argument("--no-torque-limits", action="store_true", dest="no_torque_limits",
                   help="no torque saturation (default: the URDF's effort limits)")
    _add_robot_flags(s)
    s.set_defaults(func=_cmd_simulate)

    c = sub.add_parser("config", parents=[common], help="every config key: meaning, type, default, unit",
                       description="List every key of a scenario config (TOML) with its meaning, type, default "
                       "and unit; --example prints them as a commented TOML file to start from.")
    c.add_argument("--example", action="store_true", help="print a TOML file with every key at its default")
    c.set_defaults(func=_cmd_config)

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
    b.add_argument("--mismatch", type=_positive, default=1.0, metavar="X",
                   help="simulated plant's link masses and inertias × X (both controllers keep the nominal model)")
    b.add_argument("--payload", type=_non_negative, default=0.0, metavar="KG",
                   help="point mass the simulated plant carries at the design's payload link (the flange)")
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
        print(f"ctpdc: error: {exc.render('cli')}", file=sys.stderr)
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
