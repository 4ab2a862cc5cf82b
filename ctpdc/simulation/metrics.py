"""Tracking and effort metrics of a :class:`~ctpdc.simulation.SimulationLog`.

Position error e = q_d − q [rad|m]; the torque is piecewise constant (zero-order hold),
so ∫‖τ‖² dt = Σ_k ‖τ_k‖² Δt over the held intervals exactly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..errors import InputError

__all__ = ["TrackingMetrics", "tracking_metrics", "rms", "settling_time"]


@dataclass(frozen=True)
class TrackingMetrics:
    """Summary of one run.

    rms_error : RMS over time of ‖e‖₂ on the whole run [rad|m]
    rms_error_before, rms_error_after : the same on t < noise_start and t ≥ noise_start
        (NaN when that window is empty; both equal the full value's windows if noise_start is None)
    rms_error_tail : RMS of ‖e‖₂ on t ≥ tail_start (after the transient)
    max_error_tail, max_velocity_error_tail : max over t ≥ tail_start of max_i |e_i|, |ė_i|
    torque_energy : ∫‖τ‖² dt [N²·m²·s]
    peak_torque : (n,) max_t |τ_i| [N·m|N]
    settling_time : first t after which max_i |e_i| stays ≤ band [s] (NaN if never)
    band : the error band used [rad|m]
    out_of_domain_fraction : share of control instants flagged out of the design's domain
    """

    rms_error: float
    rms_error_before: float
    rms_error_after: float
    rms_error_tail: float
    max_error_tail: float
    max_velocity_error_tail: float
    torque_energy: float
    peak_torque: tuple
    settling_time: float
    band: float
    noise_start: float | None
    tail_start: float
    out_of_domain_fraction: float


def rms(x: np.ndarray) -> float:
    """sqrt(mean ‖x_k‖²) over rows; NaN for no rows."""
    x = np.asarray(x, float)
    if x.shape[0] == 0:
        return math.nan
    return float(np.sqrt(np.mean(np.sum(x.reshape(x.shape[0], -1) ** 2, axis=1))))


def settling_time(t: np.ndarray, err_inf: np.ndarray, band: float) -> float:
    """First t_k with err_inf[j] ≤ band for all j ≥ k (NaN if the last sample is outside)."""
    outside = np.nonzero(err_inf > band)[0]
    if outside.size == 0:
        return float(t[0])
    last = outside[-1]
    return math.nan if last + 1 >= t.size else float(t[last + 1])


def tracking_metrics(log, *, noise_start: float | None = None, tail_start: float = 5.0,
                     band: float = 1e-3) -> TrackingMetrics:
    """Compute :class:`TrackingMetrics` for ``log`` (see there for the definitions)."""
    if not (band > 0):
        raise InputError(f"tracking_metrics: band must be positive, got {band}")
    t, e, ed = log.t, log.e, log.edot
    if t.size < 2:
        raise InputError("tracking_metrics: the log needs at least 2 samples")
    ns = noise_start
    before = t < ns if ns is not None else np.ones_like(t, dtype=bool)
    after = t >= ns if ns is not None else np.zeros_like(t, dtype=bool)
    tail = t >= tail_start
    dt = 1.0 / log.control_rate
    held = log.tau[:-1]
    energy = float(np.sum(held ** 2) * dt)
    einf = np.abs(e).max(axis=1)
    return TrackingMetrics(
        rms_error=rms(e), rms_error_before=rms(e[before]), rms_error_after=rms(e[after]),
        rms_error_tail=rms(e[tail]),
        max_error_tail=float(einf[tail].max()) if tail.any() else math.nan,
        max_velocity_error_tail=float(np.abs(ed[tail]).max()) if tail.any() else math.nan,
        torque_energy=energy, peak_torque=tuple(float(x) for x in np.abs(log.tau).max(axis=0)),
        settling_time=settling_time(t, einf, band), band=float(band), noise_start=ns,
        tail_start=float(tail_start), out_of_domain_fraction=float(np.mean(log.out_of_domain)))
