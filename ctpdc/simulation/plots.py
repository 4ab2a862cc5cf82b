"""PNG figures of closed-loop runs (matplotlib, Agg backend; files written atomically).

Each function takes ``logs``: a dict label → SimulationLog (e.g. {"classical CT": ...,
"proposed PDC-CT": ...}) and a path, and returns the path written.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from .._io import atomic_write_bytes
from ..errors import InputError

__all__ = ["plot_tracking", "plot_torques", "plot_errors", "plot_energy", "plot_joint_errors"]

_COLORS = ("tab:blue", "black", "tab:red", "tab:green", "tab:purple", "tab:orange")


def _plt():
    import matplotlib
    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt
    return plt


def _save(fig, path) -> Path:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=120, bbox_inches="tight")
    _plt().close(fig)
    return atomic_write_bytes(path, buf.getvalue())


def _check(logs):
    if not logs:
        raise InputError("plots: need at least one log")
    ns = {lg.q.shape[1] for lg in logs.values()}
    if len(ns) != 1:
        raise InputError(f"plots: logs have different joint counts {sorted(ns)}")
    return ns.pop()


def _noise_line(ax, noise_start):
    if noise_start is not None:
        ax.axvline(noise_start, color="0.6", lw=0.8, ls=":")


def plot_tracking(logs: dict, path, *, kind: str = "position", noise_start: float | None = None,
                  title: str | None = None) -> Path:
    """Joint positions (``kind="position"``, paper Fig. 3) or velocities (``"velocity"``, Fig. 4)
    of each run against the reference (dotted), one panel per joint."""
    if kind not in ("position", "velocity"):
        raise InputError(f"plot_tracking: kind must be 'position' or 'velocity', got {kind!r}")
    n = _check(logs)
    plt = _plt()
    fig, axes = plt.subplots(n, 1, figsize=(8, 2.2 * n + 0.6), sharex=True, squeeze=False)
    first = next(iter(logs.values()))
    for i in range(n):
        ax = axes[i, 0]
        for c, (label, lg) in zip(_COLORS, logs.items()):
            y = lg.q[:, i] if kind == "position" else lg.v[:, i]
            ax.plot(lg.t, y, color=c, lw=1.1, label=label)
        ref = first.q_d[:, i] if kind == "position" else first.v_d[:, i]
        ax.plot(first.t, ref, color="tab:gray", lw=1.4, ls=":", label="reference")
        _noise_line(ax, noise_start)
        unit = "rad" if kind == "position" else "rad/s"
        ax.set_ylabel(f"{'q' if kind == 'position' else 'v'}{i + 1} [{unit}]")
        ax.grid(alpha=0.3)
    axes[0, 0].legend(loc="upper right", fontsize=8, ncol=len(logs) + 1)
    axes[-1, 0].set_xlabel("t [s]")
    fig.suptitle(title or f"joint {kind}s vs reference")
    return _save(fig, path)


def plot_torques(logs: dict, path, *, noise_start: float | None = None, title: str | None = None) -> Path:
    """Applied torques, one panel per run (paper Fig. 5: classical on top, proposed below)."""
    n = _check(logs)
    plt = _plt()
    k = len(logs)
    fig, axes = plt.subplots(k, 1, figsize=(8, 2.6 * k + 0.6), sharex=True, sharey=True, squeeze=False)
    for r, (label, lg) in enumerate(logs.items()):
        ax = axes[r, 0]
        for i in range(n):
            ax.plot(lg.t, lg.tau[:, i], lw=0.9, label=f"τ{i + 1}")
        _noise_line(ax, noise_start)
        ax.set_title(label, fontsize=10)
        ax.set_ylabel("τ [N·m]")
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right", fontsize=8, ncol=min(n, 7))
    axes[-1, 0].set_xlabel("t [s]")
    fig.suptitle(title or "applied torques")
    return _save(fig, path)


def plot_errors(logs: dict, path, *, noise_start: float | None = None, title: str | None = None,
                band: float | None = None) -> Path:
    """‖e‖₂ (top) and V(ē) = ēᵀPē where available (bottom), log scale; ``band`` [rad]: a dashed
    line at that error on the top panel (e.g. the band of the convergence times)."""
    _check(logs)
    plt = _plt()
    fig, axes = plt.subplots(2, 1, figsize=(8, 5.6), sharex=True)
    tiny = 1e-12
    for c, (label, lg) in zip(_COLORS, logs.items()):
        axes[0].semilogy(lg.t, np.maximum(np.linalg.norm(lg.e, axis=1), tiny), color=c, lw=1.0, label=label)
        if lg.V is not None:
            axes[1].semilogy(lg.t, np.maximum(lg.V, tiny), color=c, lw=1.0, label=label)
    if band is not None:
        axes[0].axhline(band, color="0.4", lw=0.8, ls="--", label=f"{band:g} rad")
    axes[0].set_ylabel("‖e‖ [rad]")
    axes[1].set_ylabel("V(ē) = ēᵀPē")
    if not any(lg.V is not None for lg in logs.values()):
        axes[1].text(0.5, 0.5, "no Lyapunov matrix P for these controllers", ha="center",
                     transform=axes[1].transAxes)
    for ax in axes:
        _noise_line(ax, noise_start)
        ax.grid(alpha=0.3, which="both")
        if ax.get_legend_handles_labels()[0]:
            ax.legend(loc="upper right", fontsize=8)
    axes[1].set_xlabel("t [s]")
    fig.suptitle(title or "tracking error and Lyapunov function")
    return _save(fig, path)


def plot_energy(panels: dict, path, *, reference=None, noise_start: float | None = None,
                title: str | None = None) -> Path:
    """Cumulative ∫₀ᵗ ‖τ‖² ds [N²·m²·s] of each run, one panel per entry of ``panels``
    ({panel title: {label: SimulationLog}}, e.g. {"nominal": ..., "noise": ...}).

    ``reference``: (t (K,) [s], cumulative (K,) [N²·m²·s]) drawn dashed in every panel, e.g.
    the trajectory's own torque (the part no law can save)."""
    if not panels:
        raise InputError("plot_energy: need at least one panel")
    for logs in panels.values():
        _check(logs)
    plt = _plt()
    k = len(panels)
    fig, axes = plt.subplots(1, k, figsize=(5.2 * k, 3.8), sharey=True, squeeze=False)
    for ax, (name, logs) in zip(axes[0], panels.items()):
        for c, (label, lg) in zip(_COLORS, logs.items()):
            held = np.sum(lg.tau[:-1] ** 2, axis=1) / lg.control_rate   # energy of each held interval
            ax.plot(lg.t, np.r_[0.0, np.cumsum(held)], color=c, lw=1.1, label=label)
        if reference is not None:
            t_ref, e_ref = (np.asarray(x, float) for x in reference)
            if t_ref.shape != e_ref.shape:
                raise InputError(f"plot_energy: reference t and cumulative differ in shape {t_ref.shape}, "
                                 f"{e_ref.shape}")
            ax.plot(t_ref, e_ref, color="tab:gray", lw=1.4, ls="--", label="trajectory's own τ_d")
        _noise_line(ax, noise_start)
        ax.set_title(name, fontsize=10)
        ax.set_xlabel("t [s]")
        ax.grid(alpha=0.3)
    axes[0, 0].set_ylabel("∫‖τ‖² dt [N²·m²·s]")
    axes[0, 0].legend(loc="upper left", fontsize=8)
    fig.suptitle(title or "cumulative torque energy")
    return _save(fig, path)


def plot_joint_errors(logs: dict, path, bound, *, title: str | None = None) -> Path:
    """|e_i| [rad] per joint (one panel each), log scale, with a dashed line at ``bound`` (n,) [rad]
    (e.g. a design's certified ultimate bound)."""
    _check(logs)
    n = next(iter(logs.values())).q.shape[1]
    bound = np.asarray(bound, float)
    if bound.shape != (n,) or not np.all(bound > 0):
        raise InputError(f"plot_joint_errors: bound must be {n} positive values, got {bound}")
    plt = _plt()
    fig, axes = plt.subplots(n, 1, figsize=(8, 2.6 * n), sharex=True, squeeze=False)
    tiny = 1e-12
    for i, ax in enumerate(axes[:, 0]):
        for c, (label, lg) in zip(_COLORS, logs.items()):
            ax.semilogy(lg.t, np.maximum(np.abs(lg.e[:, i]), tiny), color=c, lw=1.0, label=label)
        ax.axhline(bound[i], color="0.4", lw=0.8, ls="--", label=f"bound {bound[i]:.3g} rad")
        ax.set_ylabel(f"|e{i + 1}| [rad]")
        ax.grid(alpha=0.3, which="both")
        ax.legend(loc="lower right", fontsize=7)
    axes[-1, 0].set_xlabel("t [s]")
    fig.suptitle(title or "joint errors and the certified bound")
    return _save(fig, path)
