"""Desired trajectories q_d(t), v_d(t), a_d(t) (units rad|m, rad/s|m/s, rad/s²|m/s²; t in s).

Every trajectory is a frozen dataclass with ``n`` and ``evaluate(t) -> (q_d, v_d, a_d)``:
for a scalar t each is (n,), for an array t of shape (T,) each is (T, n).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..errors import InputError

__all__ = ["Trajectory", "SineTrajectory", "QuinticTrajectory", "paper_trajectory", "trajectory_from_config"]


class Trajectory:
    """Base of the desired trajectories."""

    n: int

    def evaluate(self, t):  # pragma: no cover - interface
        raise NotImplementedError

    def range(self, t_final: float, samples: int = 4001):
        """(q_min, q_max, v_min, v_max) over [0, t_final] on a grid of ``samples`` points, each (n,)."""
        t = np.linspace(0.0, float(t_final), int(samples))
        q, v, _ = self.evaluate(t)
        return q.min(0), q.max(0), v.min(0), v.max(0)

    def check_limits(self, robot, t_final: float, samples: int = 4001) -> None:
        """Raise InputError if q_d or v_d leaves the robot's position or velocity limits on [0, t_final]."""
        qmin, qmax, vmin, vmax = self.range(t_final, samples)
        bad_q = np.where((qmin < robot.q_lower) | (qmax > robot.q_upper))[0]
        bad_v = np.where((np.maximum(-vmin, vmax) > robot.v_limit))[0]
        if bad_q.size:
            i = int(bad_q[0])
            raise InputError(f"trajectory: q_d of joint {robot.joint_names[i]!r} spans [{qmin[i]:.4g}, "
                             f"{qmax[i]:.4g}], outside its limits [{robot.q_lower[i]:.4g}, {robot.q_upper[i]:.4g}]")
        if bad_v.size:
            i = int(bad_v[0])
            raise InputError(f"trajectory: |v_d| of joint {robot.joint_names[i]!r} reaches "
                             f"{max(-vmin[i], vmax[i]):.4g} > velocity limit {robot.v_limit[i]:.4g}")


def _as_matrix(x, n, what):
    a = np.array(x, dtype=float)
    if a.ndim == 1:
        a = a[:, None]
    if a.ndim != 2 or a.shape[0] != n:
        raise InputError(f"SineTrajectory: {what} must have shape ({n}, k) or ({n},), got {np.shape(x)}")
    if not np.all(np.isfinite(a)):
        raise InputError(f"SineTrajectory: {what} must be finite")
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class SineTrajectory(Trajectory):
    """q_d,i(t) = offset_i + Σ_k amplitude_ik sin(frequency_ik t + phase_ik).

    offset (n,) [rad|m]; amplitude, frequency [rad/s], phase [rad]: (n, k) (or (n,) for k = 1).
    """

    offset: np.ndarray
    amplitude: np.ndarray
    frequency: np.ndarray
    phase: np.ndarray = None
    n: int = field(init=False)

    def __post_init__(self):
        off = np.array(self.offset, dtype=float).reshape(-1)
        n = off.shape[0]
        if n < 1 or not np.all(np.isfinite(off)):
            raise InputError("SineTrajectory: offset must be a non-empty finite vector")
        off.setflags(write=False)
        A = _as_matrix(self.amplitude, n, "amplitude")
        W = _as_matrix(self.frequency, n, "frequency")
        P = _as_matrix(np.zeros_like(A) if self.phase is None else self.phase, n, "phase")
        if not (A.shape == W.shape == P.shape):
            raise InputError(f"SineTrajectory: amplitude, frequency, phase need the same shape, got "
                             f"{A.shape}, {W.shape}, {P.shape}")
        for k, val in (("offset", off), ("amplitude", A), ("frequency", W), ("phase", P), ("n", n)):
            object.__setattr__(self, k, val)

    def evaluate(self, t):
        """(q_d, v_d, a_d) at t (scalar → (n,), (T,) → (T, n))."""
        t = np.asarray(t, dtype=float)
        arg = self.frequency * t[..., None, None] + self.phase          # (..., n, k)
        s, c = np.sin(arg), np.cos(arg)
        q = self.offset + (self.amplitude * s).sum(-1)
        v = (self.amplitude * self.frequency * c).sum(-1)
        a = -(self.amplitude * self.frequency ** 2 * s).sum(-1)
        return q, v, a


def paper_trajectory() -> SineTrajectory:
    """The paper's reference (DESIGN §8):
    q_d1 = (2/π) sin t + (2/(3π)) sin 3t,  q_d2 = 0.1 sin 5t − 0.3 cos(6t + π/4)
    (written as 0.3 sin(6t + π/4 − π/2))."""
    return SineTrajectory(offset=[0.0, 0.0],
                          amplitude=[[2 / math.pi, 2 / (3 * math.pi)], [0.1, 0.3]],
                          frequency=[[1.0, 3.0], [5.0, 6.0]],
                          phase=[[0.0, 0.0], [0.0, math.pi / 4 - math.pi / 2]])


@dataclass(frozen=True, eq=False)
class QuinticTrajectory(Trajectory):
    """Rest-to-rest quintic segments through ``waypoints`` (W, n), each lasting ``segment_time`` s.

    On a segment from a to b with τ = (t − t_k)/T: q = a + (b − a)(10τ³ − 15τ⁴ + 6τ⁵); v and a
    are zero at every waypoint. Before t = 0 it holds the first waypoint, after the last
    segment the last one. Peak speed on a segment: 1.875 |b − a| / T.
    """

    waypoints: np.ndarray
    segment_time: float
    n: int = field(init=False)

    def __post_init__(self):
        W = np.array(self.waypoints, dtype=float)
        if W.ndim != 2 or W.shape[0] < 2:
            raise InputError(f"QuinticTrajectory: waypoints must have shape (W >= 2, n), got {W.shape}")
        if not np.all(np.isfinite(W)):
            raise InputError("QuinticTrajectory: waypoints must be finite")
        T = float(self.segment_time)
        if not (T > 0 and math.isfinite(T)):
            raise InputError(f"QuinticTrajectory: segment_time must be positive, got {self.segment_time}")
        W.setflags(write=False)
        object.__setattr__(self, "waypoints", W)
        object.__setattr__(self, "segment_time", T)
        object.__setattr__(self, "n", W.shape[1])

    @property
    def duration(self) -> float:
        return self.segment_time * (self.waypoints.shape[0] - 1)

    @classmethod
    def random(cls, robot, *, segments: int, segment_time: float, seed: int, margin: float = 0.15,
               speed_fraction: float = 0.8) -> "QuinticTrajectory":
        """Seeded random waypoints inside the robot's limits shrunk by ``margin`` × range on each side,
        with steps shortened so the peak speed stays within ``speed_fraction`` × v_limit."""
        if not (0 <= margin < 0.5):
            raise InputError(f"QuinticTrajectory.random: margin must be in [0, 0.5), got {margin}")
        rng = np.random.default_rng(seed)
        span = robot.q_upper - robot.q_lower
        lo, hi = robot.q_lower + margin * span, robot.q_upper - margin * span
        max_step = speed_fraction * robot.v_limit * segment_time / 1.875
        pts = [0.5 * (lo + hi)]
        for _ in range(int(segments)):
            target = rng.uniform(lo, hi)
            step = np.clip(target - pts[-1], -max_step, max_step)
            pts.append(np.clip(pts[-1] + step, lo, hi))
        return cls(np.array(pts), segment_time)

    def evaluate(self, t):
        """(q_d, v_d, a_d) at t (scalar → (n,), (T,) → (T, n))."""
        t = np.asarray(t, dtype=float)
        W, T = self.waypoints, self.segment_time
        nseg = W.shape[0] - 1
        k = np.clip(np.floor(t / T), 0, nseg - 1).astype(int)
        tau = np.clip(t / T - k, 0.0, 1.0)
        tau = np.where(t >= self.duration, 1.0, np.where(t < 0, 0.0, tau))
        a, b = W[k], W[k + 1]
        d = b - a
        tt = tau[..., None]
        s = tt ** 3 * (10 - 15 * tt + 6 * tt ** 2)
        ds = 30 * tt ** 2 * (1 - tt) ** 2 / T
        dds = 60 * tt * (1 - tt) * (1 - 2 * tt) / T ** 2
        return a + d * s, d * ds, d * dds


def trajectory_from_config(cfg, n: int) -> Trajectory:
    """A trajectory from a ``[simulate.trajectory]`` config (``ctpdc.config.TrajectoryConfig``-like:
    ``kind`` "paper" | "sines" (center, amplitude, omega [rad/s], phase; scalars broadcast) |
    "quintic" (q_start, q_end, duration [s], back_and_forth)) for an n-joint robot."""
    kind = getattr(cfg, "kind", None)
    if kind == "paper":
        if n != 2:
            raise InputError(f"trajectory 'paper' is the paper's 2-joint trajectory; the robot has n = {n}")
        return paper_trajectory()
    vec = lambda x, what: np.broadcast_to(np.asarray(0.0 if x is None and what == "phase" else x,  # noqa: E731
                                                     dtype=float), (n,)).copy()
    if kind == "sines":
        for what in ("center", "amplitude", "omega"):
            if getattr(cfg, what) is None:
                raise InputError(f"trajectory 'sines' needs {what}")
        return SineTrajectory(vec(cfg.center, "center"), vec(cfg.amplitude, "amplitude"),
                              vec(cfg.omega, "omega"), vec(cfg.phase, "phase"))
    if kind == "quintic":
        for what in ("q_start", "q_end", "duration"):
            if getattr(cfg, what) is None:
                raise InputError(f"trajectory 'quintic' needs {what}")
        a, b = vec(cfg.q_start, "q_start"), vec(cfg.q_end, "q_end")
        pts = [a, b, a] if getattr(cfg, "back_and_forth", False) else [a, b]
        return QuinticTrajectory(np.array(pts), float(cfg.duration))
    raise InputError(f"trajectory kind must be 'paper', 'sines' or 'quintic', got {kind!r}")
