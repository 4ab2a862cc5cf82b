"""Scenarios: a validated config turned into the pipeline's objects.

This is the glue the CLI and the benchmark suite share (no logic lives only in
the CLI): config → robot, domain, trajectory, noise → bounds → design →
verification → closed-loop comparison of classical computed torque and the
PDC law.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .config import Config, builtin_configs, load_config, parse_config
from .errors import ConfigError, InputError

__all__ = ["Scenario", "load_scenario", "load_design_scenario", "scenario_config", "robot_of_config",
           "default_config_name", "task_times", "Comparison", "classical_controller", "run_design", "run_verify",
           "run_comparison", "comparison_rate", "design_options", "registry_rate", "closed_loop_speed",
           "domain_words", "classical_decay", "design_advice", "peak_ratio", "WEAK_FRACTION", "TAIL_START"]


@dataclass(frozen=True, eq=False)
class Scenario:
    """A config with the objects it describes: robot (Robot: the controller's model), domain
    (Domain), trajectory (Trajectory), noise (Noise or None), e0 ((2n,) initial error of the
    design's input bound, or None), q0, v0 ((n,) initial state of a simulation) and
    ``initial_state`` (where q0, v0 came from, in words). ``plant``: the simulated and verified
    robot when its load options differ from the controller's model (None: the same robot)."""

    config: Config
    robot: object
    domain: object
    trajectory: object
    noise: object
    e0: np.ndarray | None
    q0: np.ndarray | None
    v0: np.ndarray | None
    initial_state: str = ""
    plant: object = None

    @property
    def true_robot(self):
        """The robot simulated and verified: ``plant``, or ``robot`` when they are the same."""
        return self.robot if self.plant is None else self.plant


def default_config_name(robot_name: str) -> str | None:
    """The built-in config of a built-in robot: ``<name>`` or ``<name>_paper``."""
    configs = builtin_configs()
    for stem in (robot_name, f"{robot_name}_paper"):
        if stem in configs:
            return stem
    return None


def load_scenario(target: str | None = None, *, config: str | None = None, overrides: dict | None = None,
                  flags: dict | None = None) -> Scenario:
    """Build a :class:`Scenario`.

    ``target``: a built-in robot name or a URDF path (wins over the config's robot);
    ``config``: a TOML path or a built-in config name (default: the target's built-in
    config if it has one); ``overrides``: {"section.key": value} from the command line
    ("robot.lock", "robot.allow", "robot.armature", ... change how the robot loads); ``flags``:
    {"section.key": "--flag"}, so that an error names the flag (:meth:`Config.merged`).
    """
    return _materialize(scenario_config(target, config=config, overrides=overrides, flags=flags))


def _config_file(config: str) -> Config:
    builtin = builtin_configs()
    return load_config(builtin[config] if config in builtin and not Path(config).exists() else config)


def scenario_config(target: str | None = None, *, config: str | None = None, overrides: dict | None = None,
                    flags: dict | None = None) -> Config:
    """The validated :class:`Config` of :func:`load_scenario` (same arguments), before the robot is loaded."""
    if config is not None:
        cfg = _config_file(config)
    elif target is not None and default_config_name(str(target)) is not None:
        cfg = load_config(builtin_configs()[default_config_name(str(target))])
    elif target is not None:
        key = "name" if not str(target).endswith(".urdf") and not Path(str(target)).exists() else "urdf"
        # json.dumps gives a valid TOML basic string (quotes and backslashes escaped)
        cfg = parse_config(f"schema = 1\n[robot]\n{key} = {json.dumps(str(target))}\n",
                           source="defaults", base=Path.cwd())
    else:
        raise InputError("give a robot (built-in name or URDF path) or --config FILE")
    ov = dict(overrides or {})
    if target is not None and config is not None:
        is_path = str(target).endswith(".urdf") or Path(str(target)).exists()
        ov["robot.urdf" if is_path else "robot.name"] = str(Path(target).resolve()) if is_path else str(target)
    return cfg.merged(ov, flags) if ov else cfg


def robot_of_config(cfg: Config):
    """The robot of ``cfg``'s [robot] section (:func:`ctpdc.load_robot` with its load options)."""
    from .robot import load_robot

    return load_robot(cfg.robot.source, **cfg.robot.load_kwargs())


#: [robot] keys and the :class:`~ctpdc.robot.LoadOptions` field each one sets.
_LOAD_FIELDS = {"lock": "lock_joints", "position_limits": "position_limits", "velocity_limits": "velocity_limits",
                "gravity": "gravity", "allow": "allow", "continuous_range": "continuous_range",
                "armature": "armature", "damping": "damping", "coulomb_friction": "coulomb_friction"}


def load_design_scenario(design, *, config: str | None = None, overrides: dict | None = None,
                         flags: dict | None = None) -> Scenario:
    """The scenario of a design file, for ``verify`` and ``simulate``.

    The robot is rebuilt from the load options stored in the design (allow, locks, limits,
    drives): that is the controller's model, whatever the config says. The rest (trajectory,
    initial state, simulation settings) comes from ``config`` (default: the robot's built-in
    config, if any) and ``overrides``. [robot] keys given explicitly, in ``config`` (other than
    name and urdf) or as "robot.*" overrides, change the *plant* (``Scenario.plant``): the
    simulated and verified robot, e.g. other drives; ``allow`` adds to the stored overrides.
    The plant must have the design's joints (a different lock is refused).
    """
    from .robot import robot_from_options

    info = design.robot or {}
    stored = dict(info.get("load_options") or {})
    if not stored:
        if not info.get("name"):
            raise InputError("the design file does not say which robot it is for (field robot.name)")
        stored = {"source": info["name"]}
    source = str(stored["source"])
    ov = dict(overrides or {})
    given = {k.split(".", 1)[1] for k, v in ov.items() if k.startswith("robot.") and v is not None}
    if config is not None:
        given |= set(_config_file(config).raw.get("robot", {})) - {"name", "urdf"}
    cfg = scenario_config(source, config=config, overrides=ov, flags=flags)
    model = robot_from_options(stored)
    changes = {}
    for key in sorted(given):
        value = getattr(cfg.robot, key)
        if key == "lock":
            value = tuple((k, x) for k, x in value) if value and isinstance(value[0], tuple) else \
                tuple((k, None) for k in value or ())
        elif key == "allow":
            value = tuple(sorted(set(stored.get("allow") or ()) | set(value)))
        changes[_LOAD_FIELDS[key]] = value
    plant = None
    if changes:
        plant = robot_from_options({**stored, **changes})
        if plant.joint_names != model.joint_names:
            raise InputError(f"the robot options give joints {', '.join(plant.joint_names)}; the design is for "
                             f"{', '.join(model.joint_names)} (lock the joints the design locked)")
    sc = _materialize(cfg, robot=model)
    return dataclasses.replace(sc, plant=plant)


def _materialize(cfg: Config, robot=None) -> Scenario:
    from .embedding import Domain

    robot = robot_of_config(cfg) if robot is None else robot
    cfg = cfg.for_robot(robot)
    n = robot.n
    trajectory = _trajectory(cfg, robot)
    d = cfg.domain
    box = Domain.from_robot(robot, q_lower=d.q_lower, q_upper=d.q_upper, v_lower=d.v_lower, v_upper=d.v_upper)
    if d.kind in ("tube", "path"):
        qd, vd, ad = trajectory.evaluate(task_times(cfg))
        box = box.tube(qd, vd, d.e_max, d.edot_max, a=ad, path=d.kind == "path")  # a_d: a payload's disturbance
    q0 = _vec(cfg.design.q0 if cfg.design.q0 is not None else cfg.simulate.q0, n)
    v0 = _vec(cfg.design.v0 if cfg.design.v0 is not None else cfg.simulate.v0, n)
    if cfg.design.e0 is not None:
        e0 = np.asarray(cfg.design.e0, float)
    elif q0 is not None or v0 is not None:
        qd0, vd0, _ = trajectory.evaluate(0.0)
        e0 = np.concatenate([qd0 - (q0 if q0 is not None else qd0), vd0 - (v0 if v0 is not None else vd0)])
    else:
        e0 = None
    sq0 = _vec(cfg.simulate.q0, n)
    sv0 = _vec(cfg.simulate.v0, n)
    if sq0 is not None:
        start = "q(0), v(0) from [simulate] q0, v0"
    elif q0 is not None:
        sq0, sv0, start = q0, v0, "q(0), v(0) from [design] q0, v0"
    else:  # a stated default: off the trajectory, so that the run shows the controller at work
        err = _vec(cfg.simulate.initial_error, n)
        qd0, vd0, _ = trajectory.evaluate(0.0)
        sq0, sv0 = np.clip(qd0 - err, robot.q_lower, robot.q_upper), np.asarray(vd0, float).copy()
        start = (f"q(0) = q_d(0) - e(0) with e(0) = {_fmt_vec(cfg.simulate.initial_error)} rad or m per joint "
                 f"([simulate] initial_error), v(0) = v_d(0)")
    return Scenario(cfg, robot, box, trajectory, _noise(cfg, n), e0, sq0, sv0, start)


def _fmt_vec(x) -> str:
    return f"{x:g}" if isinstance(x, (int, float)) else "[" + ", ".join(f"{v:g}" for v in x) + "]"


def _vec(x, n):
    return None if x is None else np.broadcast_to(np.asarray(x, float), (n,)).copy()


def _trajectory(cfg: Config, robot):
    from .simulation import QuinticTrajectory, SineTrajectory, paper_trajectory

    t = cfg.simulate.trajectory
    n = robot.n
    if t.kind == "paper":
        return paper_trajectory()
    if t.kind == "sines":
        return SineTrajectory(offset=_vec(t.center, n), amplitude=_vec(t.amplitude, n),
                              frequency=_vec(t.omega, n), phase=_vec(t.phase, n))
    if t.kind == "quintic":
        a, b = _vec(t.q_start, n), _vec(t.q_end, n)
        pts = [a, b, a] if t.back_and_forth else [a, b]
        return QuinticTrajectory(np.array(pts), float(t.duration))
    raise ConfigError(f"{cfg.source}: [simulate.trajectory] kind: unknown {t.kind!r}")  # validated before


def _noise(cfg: Config, n: int):
    from .simulation import GaussianNoise, PaperNoise

    nz = cfg.simulate.noise
    if nz.kind == "none":
        return None
    if nz.kind == "paper":
        return PaperNoise(start=nz.start)
    lev = np.broadcast_to(np.asarray(nz.level if nz.level is not None else 0.0, float), (2 * n,))
    return GaussianNoise(std_q=lev[:n].copy(), std_v=lev[n:].copy(), start=nz.start)


# -- stages -------------------------------------------------------------------

def run_design(sc: Scenario, *, progress: bool = False, n_jobs=None, backend=None, log=None):
    """Sector bounds and the LMI design of a scenario: (bounds, design).

    ``log``: a :class:`~ctpdc.parallel.ProgressLog` that reports each stage (bounds, mass
    model, solve) with its elapsed time, and the solver's iterations.
    """
    from .embedding import sector_bounds
    from .embedding.payload import model_robot
    from .parallel import ProgressLog
    from .synthesis import design

    log = log or ProgressLog("off")
    c = sc.config
    options = design_options(sc)
    robot = model_robot(sc.robot, options)       # the law's model: with payload_model, carrying it
    with log.stage("bounds"):
        if options.law == "acceleration":  # θ from M(q)⁻¹N1, M(q)⁻¹N2, searched over Ω (4n dimensions)
            from .embedding.acceleration import DEFAULT_MARGIN, acceleration_bounds
            margin = max(c.bounds.margin, DEFAULT_MARGIN)
            bounds = acceleration_bounds(robot, sc.domain, samples=c.bounds.samples, seed=c.bounds.seed,
                                         margin=margin, validate=c.bounds.validate)
            what = "entries of M(q)^-1 N1, M(q)^-1 N2"
        else:
            margin = c.bounds.margin
            bounds = sector_bounds(robot, sc.domain, samples=c.bounds.samples, seed=c.bounds.seed,
                                   margin=margin, validate=c.bounds.validate, n_jobs=n_jobs,
                                   backend=backend, progress=progress)
            what = "entries of N1, N2"
        log.done(f"p = {len(bounds.names)} scheduled parameters ({what} that vary over the domain), margin "
                 f"{margin:g}, {c.bounds.samples} samples, {bounds.validation_outside} of {bounds.validate} "
                 "held-out outside")
    mm = None
    if options.effective_inertia == "descriptor" and options.mass != "ball":  # here: n_jobs/backend reach it
        from .embedding import mass_model
        with log.stage("mass model"):
            mm = mass_model(robot, sc.domain, n_jobs=n_jobs, backend=backend, progress=progress)
            log.done(f"polytope of M(q), {mm.r} parameter(s)")
    with log.stage(f"solve ({options.solver})"):
        d = design(robot, options=options, domain=sc.domain, bounds=bounds, mass_model=mm,
                   desired_range=_desired_range(sc), quiet=not progress)
        log.done(f"{d.formulation}/{d.inertia}: status {d.status}, certified {d.certified}, "
                 f"{(d.options or {}).get('solves', 1)} solve(s), {(d.options or {}).get('iterations')} iterations")
    return bounds, d


def registry_rate(sc: Scenario):
    """(rate [Hz], where it comes from) of the scenario's robot when it is a built-in loaded by
    name (the registry's :attr:`~ctpdc.robot.registry.RobotEntry.rate`), else (None, "")."""
    from .robot import builtin_robots

    name = sc.config.robot.name
    entry = builtin_robots().get(name) if name is not None else None
    return (None, "") if entry is None else (entry.rate, f"the registry's rate for {name} ({entry.rate_source})")


def design_options(sc: Scenario):
    """The :class:`~ctpdc.synthesis.DesignOptions` of a scenario: the config's [design], and for
    an acceleration-law design of a built-in robot with no ``rate``, the registry's rate. A
    torque-law design keeps the config's (continuous-time) options: the rate's LMI region is
    not posed for the descriptor form."""
    options = sc.config.design.options(e0=sc.e0)
    if options.law == "acceleration" and options.rate is None:
        rate, _ = registry_rate(sc)
        if rate is not None:
            options = dataclasses.replace(options, rate=rate)
    return options


def task_times(cfg: Config, samples: int = 4001) -> np.ndarray:
    """The times [s] at which the task's desired signals are sampled for a tube domain and the
    region of attraction's error box: [0, t_end] on ``samples`` points, t_end = [simulate] t_final,
    or one period of the slowest joint of a sines trajectory when that is longer (so the tube
    covers every q_d, v_d the trajectory reaches, whatever the run's length)."""
    t_end = float(cfg.simulate.t_final)
    traj = cfg.simulate.trajectory
    if traj.kind == "sines":
        omega = np.abs(np.atleast_1d(np.asarray(traj.omega, float)))
        if np.any(omega > 0):
            t_end = max(t_end, 2.0 * math.pi / float(omega[omega > 0].min()))
    return np.linspace(0.0, t_end, int(samples))


def _desired_range(sc: Scenario):
    qd, vd, _ = sc.trajectory.evaluate(task_times(sc.config))
    return qd.min(0), qd.max(0), vd.min(0), vd.max(0)


def run_verify(sc: Scenario, design, *, progress: bool = False, n_jobs=None, backend=None, samples=None,
               log=None, rate="design", parameters=None):
    """Verify ``design`` on the scenario's true robot (:attr:`Scenario.true_robot`; carrying the design's
    payload_model, when it has one, as the law's model does); returns the
    Verification. ``log``: a :class:`~ctpdc.parallel.ProgressLog` for the stage line; ``rate``:
    the held loop's control rate [Hz] ("design": the design's own, :func:`ctpdc.verify`);
    ``parameters``: the parameter set a payload design's ultimate bound is checked for (None: its own)."""
    from .embedding.payload import model_robot
    from .parallel import ProgressLog
    from .verification import verify

    log = log or ProgressLog("off")
    c = sc.config.verify
    n = int(samples or c.samples)
    robot = model_robot(sc.true_robot, (design.options or {}).get("requested") or {})   # with its payload_model
    with log.stage("verify"):
        v = verify(design, robot, samples=n, seed=c.seed, adversarial=c.adversarial,
                   n_jobs=n_jobs, backend=backend, progress=progress, rate=rate, parameters=parameters)
        at = "" if v.held is None else f", held loop at {v.held.rate:g} Hz: decay {v.held.decay:.4g} 1/s"
        log.done(f"{n} states{' + adversarial search' if c.adversarial else ''}{at}: holds {v.holds}")
    return v


def classical_controller(robot):
    """The classical baseline: the paper's gain for the RR arm (F = −K), otherwise
    closed-loop poles −6 ± 6i and −3 ± 3i alternating over the joints."""
    from .control import ComputedTorque

    if robot.name == "rr":
        return ComputedTorque.paper(robot)
    poles = []
    for i in range(robot.n):
        a = 6.0 if i % 2 == 0 else 3.0
        poles += [complex(-a, a), complex(-a, -a)]
    return ComputedTorque.from_poles(robot, poles)


def domain_words(domain) -> str:
    """Which domain Ω a design used, in words: the tube's error widths [rad or m, rad/s or m/s]
    around the desired range, or the box of the limits (or the [domain] overrides)."""
    def vec(x):
        x = np.asarray(x, float)
        return f"{x[0]:g}" if np.all(x == x[0]) else "[" + ", ".join(f"{v:g}" for v in x) + "]"

    if domain.is_tube:
        around = (f"the trajectory itself (q_d, v_d, a_d on it, within {float(domain.path_gap.max()):.2g})"
                  if domain.is_path else "q_d, v_d's range")
        return (f"{domain.kind} around the trajectory: |e| <= {vec(domain.e_max)} rad or m, |ė| <= "
                f"{vec(domain.edot_max)} rad/s or m/s around {around} (within the limits)")
    return "box: q, q_d and v, v_d anywhere in the limits (or the [domain] overrides)"


def peak_ratio(peak, limits) -> float | None:
    """max_i peak_i / limit_i: the worst joint's peak |τ| over its effort limit (URDF), over the
    joints with a positive limit; None when no joint has one. ``peak``, ``limits`` (n,) [N·m or N]."""
    peak, limits = np.asarray(peak, float), np.asarray(limits, float)
    ok = limits > 0
    return float(np.max(peak[ok] / limits[ok])) if ok.any() else None


def classical_decay(robot) -> float:
    """The slowest decay rate min −Re λ [1/s] of classical CT's error loop ë = F ē
    (:func:`classical_controller`'s poles): what a design's certified α is compared with."""
    return float(np.min(-np.real(classical_controller(robot).poles)))


#: A certified α below this fraction of classical CT's slowest decay (:func:`classical_decay`) is weak.
WEAK_FRACTION = 0.5


def design_advice(sc: Scenario, design, e0=None):
    """What to relax when a certified design is weak or does not cover the run's initial error,
    as an :class:`~ctpdc.errors.Advice` (None when neither): weak when its α is below
    :data:`WEAK_FRACTION` × classical CT's slowest decay (then: a larger α or the largest one,
    the acceleration law at a rate, a tube); ``e0`` ((2n,), [q_d(0) − q(0); v_d(0) − v(0)],
    default the design's) outside the certified level set (then: roa, a smaller initial error, a
    wider tube). Uncertified designs carry their own advice (:attr:`Design.advice`)."""
    from .errors import Advice, Setting, Spelling
    from .synthesis.options import option_specs
    from .synthesis.synthesize import TUBE

    if not design.certified:
        return None
    flagged = {o.name for o in option_specs() if o.flag}

    def opt(name, value):
        return Setting(name, value, "design", flag=name in flagged)

    parts = []
    ct = classical_decay(sc.robot)
    if design.alpha < WEAK_FRACTION * ct:
        fixes = [Advice("a larger alpha (now {0}; {1} finds the largest)",
                        (opt("alpha", design.alpha), opt("objective", "max_alpha")))]
        if design.law != "acceleration":
            rate = registry_rate(sc)[0] or sc.config.simulate.control_rate
            fixes.append(Advice("the acceleration law at the control rate ({0}, {1}: gains in 1/s², no M(q)⁻¹ "
                                "amplification)", (opt("law", "acceleration"), opt("rate", rate))))
        if not design.domain.is_tube:
            fixes.append(Advice("a tube around the trajectory ({0}), which narrows the bounds", (TUBE,)))
        parts.append(Advice.join([f"weak: certified decay α = {design.alpha:.4g} 1/s, below {WEAK_FRACTION:g} × "
                                  f"classical CT's {ct:.4g} 1/s; for a faster certificate try ",
                                  Advice.join(fixes, "; ")]))
    e0 = design.e0 if e0 is None else e0
    roa = design.roa or {}
    if e0 is not None and roa.get("level") is not None:
        e0 = np.asarray(e0, float)
        lev = float(e0 @ design.P @ e0)
        if lev > roa["level"]:
            smaller = Spelling("an initial error closer to 0 (q0, v0 nearer q_d(0), v_d(0))",
                               "[simulate] q0, v0 nearer q_d(0), v_d(0) (or [simulate] initial_error)")
            wider = (Spelling("a wider tube (larger e_max, edot_max in Domain.tube)", "[domain] e_max, edot_max larger")
                     if design.domain.is_tube else TUBE)
            fixes = [Advice("{0} (the certified ellipsoid through e0, inside the domain's error box)",
                            (opt("roa", True),))] if not (design.options or {}).get("roa") else []
            fixes += [Advice("{0}", (smaller,)), Advice("{0}", (wider,))]
            parts.append(Advice.join([f"e0 outside the certified level set (e0ᵀPe0 = {lev:.4g} > c = "
                                      f"{roa['level']:.4g}): convergence from it is not certified; to cover it: ",
                                      Advice.join(fixes, "; ")]))
    return Advice.join(parts, ". ") if parts else None


def closed_loop_speed(sc: Scenario, design, *, points: int = 41) -> float:
    """Largest |λ| [1/s] of the frozen true closed loop on the desired trajectory (ē = 0):
    [[0, I], [X]] with X = M(q)⁻¹(F(θ) − [N1 N2]) (torque law) or F(θ) − M(q)⁻¹[N1 N2]
    (acceleration law). |λ|·T of the fastest mode says how coarse a held period T is for it."""
    from .control import PDCComputedTorque
    from .factorization import factorize

    robot, n = sc.robot, sc.robot.n
    ctrl = PDCComputedTorque(robot, design)
    t = np.linspace(0.0, sc.config.simulate.t_final, points)
    qd, vd, _ = sc.trajectory.evaluate(t)
    A = np.zeros((2 * n, 2 * n))
    A[:n, n:] = np.eye(n)
    worst = 0.0
    for q, v in zip(qd, vd):
        f = factorize(robot, q, v, q, v)
        Minv = np.linalg.inv(robot.mass_matrix(q))
        F = ctrl.gain(q, v, q, v)
        N = np.hstack([f.N1, f.N2])
        A[n:] = F - Minv @ N if ctrl.law.name == "acceleration" else Minv @ (F - N)
        worst = max(worst, float(np.abs(np.linalg.eigvals(A)).max()))
    return worst


#: Start [s] of the tail over which a comparison's RMS error is also reported (the issue's "RMS
#: error after 2 s"; at most half the run).
TAIL_START = 2.0


def tail_start(t_final: float) -> float:
    """Start [s] of the tail of a run of ``t_final`` [s]: :data:`TAIL_START`, at most half the run."""
    return min(TAIL_START, 0.5 * float(t_final))


@dataclass(frozen=True)
class Comparison:
    """Classical vs proposed on one scenario: logs and metrics by controller name
    ("classical", "proposed"), with the settings used: control rate [Hz] and where it came
    from (``rate_source``), the design's own rate [Hz] or None, plant step [s], simulated
    time [s], the design's fastest closed-loop mode [1/s] on the trajectory and |λ|·T
    (``hold_ratio``), and ``warnings`` (e.g. a design run slower than its rate)."""

    logs: dict
    metrics: dict
    errors: dict = field(default_factory=dict)
    noise: str = "none"
    mismatch: float = 1.0
    wall_time: float = 0.0
    control_rate: float = 0.0
    dt: float = 0.0
    t_final: float = 0.0
    fastest_mode: float = math.nan
    rate_source: str = ""
    design_rate: float | None = None
    warnings: tuple = ()

    @property
    def hold_ratio(self) -> float:
        """|λ|·T of the fastest closed-loop mode at the run's rate."""
        return self.fastest_mode / self.control_rate if self.control_rate else math.nan

    @property
    def tail(self) -> float:
        """Start [s] of the tail the metrics' tail figures cover (:func:`tail_start` of the run)."""
        return tail_start(self.t_final)


def comparison_rate(sc: Scenario, design, rate=None) -> tuple[float, str]:
    """(control rate [Hz], where it comes from) of a run: ``rate`` when given (e.g. ``--rate``),
    else the design's own rate, else the config's [simulate] control_rate."""
    if rate is not None:
        if isinstance(rate, bool) or not isinstance(rate, (int, float)) or not math.isfinite(rate) or rate <= 0:
            raise InputError(f"run_comparison: rate must be a positive number [Hz] or None, got {rate!r}")
        return float(rate), "given (--rate)"
    own = getattr(design, "rate", None)
    if own is not None:
        return float(own), "the design's rate"
    return float(sc.config.simulate.control_rate), "[simulate] control_rate (the design has no rate)"


def bound_words(design, cmp: "Comparison", payload: float) -> str:
    """One sentence setting a design's certified ultimate bound (``design.ultimate``) beside each run
    of ``cmp``: max |e_i| over t ≥ the metrics' tail [rad | m] per joint, how many joints are inside
    the bound, and whether the plant (carrying ``payload`` [kg], masses × ``cmp.mismatch``) is in the
    design's parameter set: outside it the bound is not claimed."""
    from .synthesis.design import parameters_text

    ub = design.ultimate
    ps, m = ub.parameters, float(payload or 0.0)
    pl = ps.payload
    in_set = (pl is None and m == 0.0) or (pl is not None and pl.mass_lo <= m <= pl.mass_hi)
    in_set = in_set and abs(cmp.mismatch - 1.0) <= (ps.relative or 0.0)
    tail = cmp.tail
    parts = []
    for name, log in cmp.logs.items():
        worst = np.abs(log.e[log.t >= tail]).max(axis=0)
        parts.append(f"{name} max |e_i| = [{', '.join(f'{x:.3g}' for x in worst)}] "
                     f"({int(np.sum(worst <= ub.bound))} of {len(worst)} joints inside)")
    plant = f"payload {m:g} kg, masses x{cmp.mismatch:g}"
    return (f"ultimate bound |e_i| <= [{', '.join(f'{x:.3g}' for x in ub.bound)}] rad or m, certified for "
            f"{parameters_text(ps)}; this plant ({plant}) is "
            + ("in that set" if in_set else "OUTSIDE it (the bound is not claimed for this run)")
            + f"; after {tail:g} s: " + "; ".join(parts))


def path_warning(domain, trajectory, t_final: float, samples: int = 2001) -> str:
    """'' unless ``domain`` is a path tube whose path the ``trajectory``'s desired signals leave on
    [0, t_final] [s] (``samples`` times): then a sentence saying so, with the first time; a path
    design's certificate is for its own trajectory."""
    if not domain.is_path:
        return ""
    t = np.linspace(0.0, float(t_final), int(samples))
    qd, vd, _ = trajectory.evaluate(t)
    on = domain.on_path(qd, vd)
    if on.all():
        return ""
    return (f"this run's desired trajectory leaves the design's path domain at t = {t[np.argmin(on)]:.4g} s: "
            "a path design is certified around its own trajectory only, so its ultimate bound is not claimed "
            "for this run (design on this trajectory, or with [domain] kind = \"tube\")")


def run_comparison(sc: Scenario, design, *, noise=None, mismatch: float | None = None,
                   progress: bool = False, t_final: float | None = None, rate=None,
                   rate_source: str | None = None, payload: float | None = None) -> Comparison:
    """Simulate classical CT and the PDC law on the scenario's plant (scaled by
    ``mismatch``, carrying ``payload`` [kg] at the design's payload link and com: None, the
    config's [simulate] payload) tracking its trajectory, both at the same control rate; a run
    that diverges is kept as an error.

    ``rate`` [Hz]: None runs at the design's rate, or without one at the config's
    [simulate] control_rate (:func:`comparison_rate`); a number runs there (``rate_source``
    says why, in words). The plant step is the config's dt, reduced to a whole fraction of the
    control period when needed. A rate below the design's is run, with a warning in
    :attr:`Comparison.warnings` (:class:`~ctpdc.simulation.SlowRateWarning`).
    """
    import warnings as _warnings

    from .control import PDCComputedTorque
    from .embedding.payload import payload_plant
    from .errors import SimulationError
    from .simulation import SlowRateWarning, simulate, tracking_metrics
    from .simulation.simulator import rate_warning

    s = sc.config.simulate
    mismatch = s.mismatch if mismatch is None else mismatch
    noise = sc.noise if noise is None else (None if noise is False else noise)
    plant = sc.true_robot if mismatch == 1.0 else sc.true_robot.with_inertia_scale(mismatch)
    plant = payload_plant(plant, s.payload if payload is None else payload, design.options or {})
    ctrls = {"classical": classical_controller(sc.robot), "proposed": PDCComputedTorque(sc.robot, design)}
    logs, metrics, errors = {}, {}, {}
    t0 = time.perf_counter()
    tf = float(t_final or s.t_final)
    control_rate, source = comparison_rate(sc, design, rate)
    source = rate_source or source
    Tc = 1.0 / control_rate
    dt = Tc / max(1, math.ceil(Tc / float(s.dt) - 1e-9))  # a whole fraction of the period, <= the config's
    fastest = closed_loop_speed(sc, design)
    design_rate = getattr(design, "rate", None)
    notes = [w for w in (rate_warning(design_rate, control_rate, "the PDC design"),
                         path_warning(design.domain, sc.trajectory, tf)) if w]
    sat = s.saturation
    if sat == "effort_limits":
        sat = "effort"
    for name, ctrl in ctrls.items():
        try:
            with _warnings.catch_warnings():   # the slow-rate warning is in ``notes``, once
                _warnings.simplefilter("ignore", SlowRateWarning)
                log = simulate(plant, ctrl, sc.trajectory, t_final=tf, dt=dt, control_rate=control_rate,
                               q0=sc.q0, v0=sc.v0, noise=noise, saturation=sat, seed=s.noise.seed,
                               progress=progress)
        except SimulationError as exc:
            errors[name] = str(exc)
            continue
        logs[name] = log
        metrics[name] = tracking_metrics(log, noise_start=getattr(noise, "start", None),
                                         tail_start=tail_start(tf))
    return Comparison(logs, metrics, errors, "none" if noise is None else type(noise).__name__, mismatch,
                      time.perf_counter() - t0, control_rate, dt, tf, fastest, source, design_rate, tuple(notes))
