"""The benchmark suite across the built-in robots (``ctpdc bench``, ``benchmarks/suite.py``).

For each robot, its standard scenario (``configs/<robot>.toml``: its law and domain (Panda,
UR5, xArm7, Kinova: the acceleration law and the tube around the trajectory; the others: the
torque law over the limits box), a trajectory within the limits, α and μ chosen per robot in
``[bench]``) goes through bounds, design (formulation chosen automatically), verification and a
closed-loop comparison with classical computed torque. Every number in the table is produced by
the run that writes it; a robot that fails at some stage stays in the table with the stage and
the reason, and a weak certified design (α well below classical CT's decay) or one whose level
set excludes the initial error says what to relax (:func:`ctpdc.scenario.design_advice`).

Every arm runs at its own control rate: the registry's (:attr:`ctpdc.robot.registry.RobotEntry.rate`,
1 kHz unless the robot's interface says otherwise; UR3/UR5/UR10 500 Hz), both controllers at
that rate, with no raise of the rate for fast modes. The table says the rate, the design's
law, its domain (box or tube), the certified decay (the true loop's over the verified samples
and, with a design rate, the held loop's), |λ|·T of the fastest closed-loop mode on the
trajectory at the run's rate, and for both controllers the RMS error (whole run, and over
t ≥ 2 s: :data:`ctpdc.scenario.TAIL_START`), ∫‖τ‖² and the worst joint's peak |τ| over its
effort limit. The figure (bench.png): stage times, and the PDC law's ∫‖τ‖² and RMS error after
2 s relative to classical CT's, per robot.

With a mismatched plant (``mismatch``: every link's mass and inertia scaled; ``payload``: a point
mass [kg] at the design's payload link and centre of mass, the flange by default; ``ctpdc bench
--mismatch X --payload KG``, issue #18) both controllers keep the nominal model and only the
simulated plant changes; the ``plant`` column says which. Design and verification are the nominal
ones: a design's certificate covers a mismatch only when it was designed for it (payload_mass,
inertia_error).
"""

from __future__ import annotations

import csv
import io
import math
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ._io import atomic_write_bytes, atomic_write_text
from .errors import CtpdcError, InputError

__all__ = ["BenchRow", "BenchResult", "bench_robot", "run_bench", "plant_words", "COLUMNS"]

COLUMNS = ["robot", "dof", "p", "formulation", "inertia", "law", "domain", "lmi_count", "lmi_max_size", "bounds_s",
           "design_s", "verify_s", "simulate_s", "certified", "verified", "worst_eigenvalue", "violation_fraction",
           "certified_decay", "held_decay", "fastest_mode", "lambda_T", "rate_hz", "sim_time", "plant",
           "rms_classical", "rms_proposed", "rms_tail_classical", "rms_tail_proposed", "energy_classical",
           "energy_proposed", "peak_ratio_classical", "peak_ratio_proposed", "stage", "reason"]

#: Settings of a quick run (``--quick``) and of the standard run.
QUICK = {"bounds.samples": 8192, "bounds.validate": 8192, "verify.samples": 5000, "simulate.t_final": 4.0}
STANDARD = {"bounds.samples": 32768, "bounds.validate": 32768, "verify.samples": 20000, "simulate.t_final": 8.0}


@dataclass
class BenchRow:
    """One robot's results (NaN / None where a stage did not run)."""

    robot: str
    dof: int = 0
    p: int = 0
    formulation: str = ""
    inertia: str = ""
    law: str = ""
    domain: str = ""
    lmi_count: int = 0
    lmi_max_size: int = 0
    bounds_s: float = math.nan
    design_s: float = math.nan
    verify_s: float = math.nan
    simulate_s: float = math.nan
    certified: bool = False
    verified: bool | None = None
    worst_eigenvalue: float = math.nan
    violation_fraction: float = math.nan
    certified_decay: float = math.nan
    held_decay: float = math.nan
    fastest_mode: float = math.nan
    lambda_T: float = math.nan
    rate_hz: float = math.nan
    sim_time: float = math.nan
    plant: str = "nominal"                 # the simulated plant (:func:`plant_words`)
    rms_classical: float = math.nan
    rms_proposed: float = math.nan
    rms_tail_classical: float = math.nan   # RMS ‖e‖ over t >= TAIL_START (2 s) [rad or m]
    rms_tail_proposed: float = math.nan
    energy_classical: float = math.nan
    energy_proposed: float = math.nan
    peak_ratio_classical: float = math.nan  # worst joint's peak |τ| / effort limit
    peak_ratio_proposed: float = math.nan
    stage: str = "done"
    reason: str = ""

    def values(self) -> list:
        return [getattr(self, c) for c in COLUMNS]


@dataclass
class BenchResult:
    rows: list = field(default_factory=list)
    wall_time: float = 0.0
    settings: dict = field(default_factory=dict)

    @property
    def markdown(self) -> str:
        head = ("| robot | dof | p | rate Hz (sim s) | plant | law | domain | formulation | LMIs (max size) | bounds s | "
                "design s | verify s | certified | verified | worst λ | decay 1/s (held) | |λ|·T | RMS e CT "
                "(t ≥ 2 s) | RMS e PDC (t ≥ 2 s) | ∫τ² CT | ∫τ² PDC | peak/limit CT, PDC | stage: reason |")
        lines = [head, "|" + "---|" * 23]
        for r in self.rows:
            lines.append(
                f"| {r.robot} | {r.dof} | {r.p} | {_f(r.rate_hz, '.0f')} ({_f(r.sim_time, '.2g')}) | {r.plant} | {r.law} | "
                f"{r.domain} | {r.formulation} {r.inertia} | {r.lmi_count} ({r.lmi_max_size}) | "
                f"{_f(r.bounds_s, '.1f')} | {_f(r.design_s, '.1f')} | {_f(r.verify_s, '.1f')} | "
                f"{'yes' if r.certified else 'no'} | {'-' if r.verified is None else ('yes' if r.verified else 'NO')} | "
                f"{_f(r.worst_eigenvalue, '.3g')} | {_f(r.certified_decay, '.3g')} ({_f(r.held_decay, '.3g')}) | "
                f"{_f(r.lambda_T, '.3g')} | "
                f"{_f(r.rms_classical, '.3g')} ({_f(r.rms_tail_classical, '.3g')}) | "
                f"{_f(r.rms_proposed, '.3g')} ({_f(r.rms_tail_proposed, '.3g')}) | "
                f"{_f(r.energy_classical, '.4g')} | {_f(r.energy_proposed, '.4g')} | "
                f"{_f(r.peak_ratio_classical, '.2g')}, {_f(r.peak_ratio_proposed, '.2g')} | "
                f"{r.stage}{': ' + r.reason if r.reason else ''} |")
        lines.append("")
        lines.append(f"total wall time {self.wall_time:.1f} s; settings {self.settings}")
        return "\n".join(lines)

    def csv(self) -> str:
        buf = io.StringIO()
        w = csv.writer(buf)
        w.writerow(COLUMNS)
        for r in self.rows:
            w.writerow(r.values())
        return buf.getvalue()


def _f(x, fmt):
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else format(x, fmt)


def plant_words(mismatch: float = 1.0, payload: float = 0.0) -> str:
    """The simulated plant in a few words: 'nominal', 'masses ×1.2', 'payload 1.5 kg' or both."""
    parts = ([f"masses ×{mismatch:g}"] if mismatch != 1.0 else []) + ([f"payload {payload:g} kg"] if payload else [])
    return ", ".join(parts) or "nominal"


def _check_plant(mismatch, payload) -> tuple:
    """(mismatch, payload) as floats; InputError naming the argument otherwise."""
    out = []
    for name, x, lo_ok in (("mismatch", mismatch, False), ("payload", payload, True)):
        try:
            v = float(x)
        except (TypeError, ValueError):
            v = math.nan
        if not math.isfinite(v) or v < 0 or (v == 0 and not lo_ok):
            raise InputError(f"bench: {name} must be a finite number {'>= 0 [kg]' if lo_ok else '> 0'}, got {x!r}; "
                             f"e.g. {name}={'1.5' if lo_ok else '1.2'}")
        out.append(v)
    return tuple(out)


def bench_robot(name: str, *, quick: bool = False, progress: bool = False, n_jobs=None, backend=None,
                mismatch: float = 1.0, payload: float = 0.0) -> BenchRow:
    """Run one robot's standard scenario; never raises for a stage failure (it is recorded).
    ``mismatch``, ``payload``: the simulated plant (module docstring)."""
    from .scenario import (default_config_name, design_advice, load_scenario, peak_ratio, registry_rate, run_comparison,
                           run_design, run_verify)

    mismatch, payload = _check_plant(mismatch, payload)
    row = BenchRow(robot=name, plant=plant_words(mismatch, payload))
    stage = "config"
    try:
        settings = dict(QUICK if quick else STANDARD)
        sc = load_scenario(name, config=default_config_name(name))
        b = sc.config.bench
        for key, val in (("design.alpha", b.alpha), ("design.mu", b.mu)):
            if val is not None:
                settings[key] = val
        settings["design.formulation"] = "auto"
        sc = load_scenario(name, config=default_config_name(name), overrides=settings)
        row.dof = sc.robot.n
        stage = "bounds+design"
        t0 = time.perf_counter()
        bounds, design = run_design(sc, progress=progress, n_jobs=n_jobs, backend=backend)
        row.design_s = float(design.options.get("total_time", design.build_time + design.solve_time))
        row.bounds_s = time.perf_counter() - t0 - row.design_s
        row.p, row.formulation, row.inertia = design.model.p, design.formulation, design.inertia
        row.law, row.domain = design.law, design.domain.kind
        lmis = design.options.get("lmis", [])
        row.lmi_count = int(sum(x.get("count", 0) for x in lmis))
        row.lmi_max_size = int(max((x.get("size", 0) for x in lmis), default=0))
        row.certified = bool(design.certified)
        if not design.certified:
            row.stage, row.reason = "design", f"{design.status}: {design.message_in('cli')}"  # as ctpdc design flags
            return row
        stage = "verify"
        t0 = time.perf_counter()
        v = run_verify(sc, design, progress=progress, n_jobs=n_jobs, backend=backend)
        row.verify_s = time.perf_counter() - t0
        row.verified = bool(v.holds)
        row.worst_eigenvalue = float(v.worst_eigenvalue)
        row.violation_fraction = float(v.violation_fraction)
        row.certified_decay = float(v.true_rate)
        row.held_decay = math.nan if v.held is None else float(v.held.decay)
        notes = []
        advice = design_advice(sc, design)
        if advice is not None:  # weak, or e0 outside the certified set: what to relax
            notes.append(advice.render("cli"))
        stage = "simulate"
        t0 = time.perf_counter()
        rate, source = registry_rate(sc)  # the arm's own rate, for both controllers
        cmp = run_comparison(sc, design, progress=progress, rate=rate, rate_source=source, mismatch=mismatch,
                             payload=payload)
        row.simulate_s = time.perf_counter() - t0
        row.fastest_mode, row.rate_hz, row.sim_time = cmp.fastest_mode, cmp.control_rate, cmp.t_final
        row.lambda_T = cmp.hold_ratio
        notes += list(cmp.warnings)
        row.reason = "; ".join(notes)
        limits = np.asarray(sc.true_robot.effort_limit, float)
        for ctrl in ("classical", "proposed"):
            m = cmp.metrics.get(ctrl)
            if m is not None:
                setattr(row, f"rms_{ctrl}", m.rms_error)
                setattr(row, f"rms_tail_{ctrl}", m.rms_error_tail)
                setattr(row, f"energy_{ctrl}", m.torque_energy)
                ratio = peak_ratio(m.peak_torque, limits)
                setattr(row, f"peak_ratio_{ctrl}", math.nan if ratio is None else ratio)
        if cmp.errors:
            row.stage = "simulate"
            row.reason = "; ".join([f"{k}: {v}" for k, v in cmp.errors.items()] + notes)
    except CtpdcError as exc:
        row.stage, row.reason = stage, str(exc)
    except Exception as exc:  # a crash in one robot must not lose the others' rows
        tb = traceback.extract_tb(exc.__traceback__)[-1]
        row.stage, row.reason = stage, f"{type(exc).__name__}: {exc} ({Path(tb.filename).name}:{tb.lineno})"
    return row


def run_bench(out_dir, *, robots=None, quick: bool = False, progress: bool = False, n_jobs=None,
              backend=None, mismatch: float = 1.0, payload: float = 0.0) -> BenchResult:
    """Run :func:`bench_robot` for ``robots`` (default: every built-in); write bench.md,
    bench.csv and bench.png into ``out_dir`` (atomically, after each robot). ``mismatch``,
    ``payload``: the simulated plant of every robot (module docstring)."""
    from .robot import builtin_robots

    mismatch, payload = _check_plant(mismatch, payload)

    names = list(robots) if robots else list(builtin_robots())
    unknown = [r for r in names if r not in builtin_robots()]
    if unknown:
        from .errors import UnknownRobotError
        raise UnknownRobotError(unknown[0], list(builtin_robots()))
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    res = BenchResult(settings={**(QUICK if quick else STANDARD), "plant": plant_words(mismatch, payload)})
    t0 = time.perf_counter()
    for i, name in enumerate(names):
        if progress:
            print(f"[{i + 1}/{len(names)}] {name} ...", flush=True)
        res.rows.append(bench_robot(name, quick=quick, progress=progress, n_jobs=n_jobs, backend=backend,
                                    mismatch=mismatch, payload=payload))
        res.wall_time = time.perf_counter() - t0
        atomic_write_text(out / "bench.md", res.markdown + "\n")
        atomic_write_text(out / "bench.csv", res.csv())
    plot_bench(res, out / "bench.png")
    return res


def plot_bench(res: BenchResult, path) -> Path:
    """Stage times per robot (stacked) and torque energy / RMS error of the PDC law relative to classical CT."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = res.rows
    names = [f"{r.robot} ({_f(r.rate_hz, '.0f')} Hz, {r.law or '-'})" for r in rows]  # each at its own rate
    x = np.arange(len(rows))
    fig, axes = plt.subplots(1, 2, figsize=(13, 4.5))
    bottom = np.zeros(len(rows))
    for key, label in (("bounds_s", "bounds"), ("design_s", "design"), ("verify_s", "verify"), ("simulate_s", "simulate")):
        vals = np.nan_to_num(np.array([getattr(r, key) for r in rows], float))
        axes[0].bar(x, vals, bottom=bottom, label=label)
        bottom += vals
    axes[0].set_xticks(x, names, rotation=45, ha="right")
    axes[0].set_ylabel("wall time [s]")
    axes[0].set_title("time per stage")
    axes[0].legend()
    ratio_e = np.array([r.energy_proposed / r.energy_classical for r in rows], float)
    ratio_r = np.array([r.rms_tail_proposed / r.rms_tail_classical for r in rows], float)
    axes[1].bar(x - 0.2, ratio_e, 0.4, label="∫‖τ‖² PDC / CT")
    axes[1].bar(x + 0.2, ratio_r, 0.4, label="RMS ‖e‖ (t ≥ 2 s) PDC / CT")
    axes[1].axhline(1.0, color="k", lw=0.8)
    axes[1].set_xticks(x, names, rotation=45, ha="right")
    axes[1].set_yscale("log")
    axes[1].set_title("proposed law relative to classical computed torque"
                      + (f" (plant: {res.settings['plant']})" if res.settings.get("plant", "nominal") != "nominal" else ""))
    axes[1].legend()
    for ax, r in ((axes[1], rows),):
        for xi, row in zip(x, r):
            if row.stage != "done":
                ax.text(xi, 1.0, f"failed: {row.stage}", rotation=90, ha="center", va="bottom", fontsize=7)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    return atomic_write_bytes(path, buf.getvalue())
