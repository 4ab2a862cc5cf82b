"""Measurement noise added to [q; v] before the controller sees them (seeded).

Each model is a frozen dataclass with ``sample(t, n, rng) -> (δq, δv)``, t of shape (T,)
(the controller's sample instants), results (T, n); drawn once before a run.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..errors import InputError

__all__ = ["Noise", "PaperNoise", "GaussianNoise", "UniformNoise", "noise_from_config"]


class Noise:
    """Base of the noise models."""

    start: float = 0.0

    def sample(self, t, n: int, rng: np.random.Generator):  # pragma: no cover - interface
        raise NotImplementedError

    def describe(self) -> str:  # pragma: no cover - interface
        raise NotImplementedError


def _check_start(start):
    if not math.isfinite(start) or start < 0:
        raise InputError(f"noise: start must be a finite time >= 0 [s], got {start}")


@dataclass(frozen=True)
class PaperNoise(Noise):
    """The paper's eq. 18, switched on at ``start`` (4 s in the paper):

        δq_i = 0.05 r,   δv_i = sin(6πt) + r (even i, 0-based),  0.1 (sin(60πt) + r) (odd i)

    r uniform in [−1, 1], drawn independently per channel and per sample. For n = 2
    this is exactly [0.05 r; 0.05 r; sin(6πt) + r; 0.1 (sin(60πt) + r)]; for other n the
    two velocity patterns alternate over the joints. ``scale`` multiplies everything.
    """

    start: float = 4.0
    scale: float = 1.0

    def __post_init__(self):
        _check_start(self.start)
        if not (self.scale >= 0 and math.isfinite(self.scale)):
            raise InputError(f"PaperNoise: scale must be finite and >= 0, got {self.scale}")

    def sample(self, t, n, rng):
        t = np.asarray(t, dtype=float)
        on = (t >= self.start)[:, None] * self.scale
        r = rng.uniform(-1.0, 1.0, (t.size, 2 * n))
        dq = 0.05 * r[:, :n]
        slow = np.sin(6 * np.pi * t)[:, None]
        fast = np.sin(60 * np.pi * t)[:, None]
        even = (np.arange(n) % 2 == 0)[None, :]
        dv = np.where(even, slow + r[:, n:], 0.1 * (fast + r[:, n:]))
        return dq * on, dv * on

    def describe(self) -> str:
        return f"paper eq. 18 from t = {self.start:g} s" + ("" if self.scale == 1 else f" (x{self.scale:g})")


def _per_joint(x, n, what):
    a = np.broadcast_to(np.asarray(x, dtype=float), (n,))
    if not np.all(np.isfinite(a)) or np.any(a < 0):
        raise InputError(f"noise: {what} must be finite and >= 0 (scalar or one per joint)")
    return a


@dataclass(frozen=True)
class GaussianNoise(Noise):
    """Independent zero-mean Gaussian noise, standard deviations ``std_q`` [rad|m] and
    ``std_v`` [rad/s|m/s] (scalars or per joint), from ``start`` on."""

    std_q: float = 0.0
    std_v: float = 0.0
    start: float = 0.0

    def __post_init__(self):
        _check_start(self.start)

    def sample(self, t, n, rng):
        t = np.asarray(t, dtype=float)
        on = (t >= self.start)[:, None]
        sq, sv = _per_joint(self.std_q, n, "std_q"), _per_joint(self.std_v, n, "std_v")
        return rng.standard_normal((t.size, n)) * sq * on, rng.standard_normal((t.size, n)) * sv * on

    def describe(self) -> str:
        return f"Gaussian (std q {self.std_q}, std v {self.std_v}) from t = {self.start:g} s"


@dataclass(frozen=True)
class UniformNoise(Noise):
    """Independent uniform noise in [−amp, amp], amplitudes ``amp_q``, ``amp_v`` (scalars or
    per joint), from ``start`` on."""

    amp_q: float = 0.0
    amp_v: float = 0.0
    start: float = 0.0

    def __post_init__(self):
        _check_start(self.start)

    def sample(self, t, n, rng):
        t = np.asarray(t, dtype=float)
        on = (t >= self.start)[:, None]
        aq, av = _per_joint(self.amp_q, n, "amp_q"), _per_joint(self.amp_v, n, "amp_v")
        return (rng.uniform(-1, 1, (t.size, n)) * aq * on, rng.uniform(-1, 1, (t.size, n)) * av * on)

    def describe(self) -> str:
        return f"uniform (amp q {self.amp_q}, amp v {self.amp_v}) from t = {self.start:g} s"


def noise_from_config(cfg, n: int):
    """A noise model from a ``[simulate.noise]`` config (``kind`` "none" | "paper" | "gaussian",
    ``level``, ``start`` [s]); None for "none". For "gaussian", ``level`` is one standard
    deviation for every channel or 2n values (q then v); for "paper" an optional scale."""
    kind = getattr(cfg, "kind", "none")
    start = float(getattr(cfg, "start", 0.0))
    level = getattr(cfg, "level", None)
    if kind in (None, "none"):
        return None
    if kind == "paper":
        return PaperNoise(start=start, scale=1.0 if level is None else float(level))
    if kind == "gaussian":
        if level is None:
            raise InputError("noise 'gaussian' needs level (a standard deviation, or 2n values)")
        lv = np.broadcast_to(np.asarray(level, dtype=float), (2 * n,))
        return GaussianNoise(std_q=tuple(lv[:n]), std_v=tuple(lv[n:]), start=start)
    raise InputError(f"noise kind must be 'none', 'paper' or 'gaussian', got {kind!r}")
