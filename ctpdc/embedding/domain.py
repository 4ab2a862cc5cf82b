"""Compact domains Ω of q̄ = (q, q_d, v, v_d) over which the convex model holds.

Box (the default, from the robot's limits): q, q_d ∈ [q_lower, q_upper],
v, v_d ∈ [v_lower, v_upper]. Over a box, the range of each entry of N1 (N2)
equals the range of the same entry of ∂N/∂q (∂N/∂v) over the (q, v) box
(shared/DESIGN.md §5).

Tube (tighter, valid only while the closed loop stays in it): q_d, v_d within
the range of a desired trajectory [qd_lower, qd_upper] × [vd_lower, vd_upper],
and the error ē = (q_d − q, v_d − v) within |e| ≤ e_max, |ė| ≤ edot_max; q and
v are then within the desired box widened by the error box and intersected
with the limits box.

Membership: :meth:`Domain.contains` (batches), :meth:`Domain.unit_coordinates` (Ω as
{0 ≤ A x + b ≤ 1}, for a test by one matrix product in a controller step).

Desired accelerations (optional, either kind): ``ad_lower ≤ a_d ≤ ad_upper`` [rad/s² | m/s²],
the range a payload's disturbance is bounded over (:mod:`.payload`; issue #18); not part of
membership (Ω is a set of states).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from ..errors import InputError

__all__ = ["Domain", "UnitCoordinates", "POINT_WIDTH"]

#: Width, relative to max(1, |value|), given to a coordinate whose range is a single point (a joint a
#: tube's trajectory holds still) in :meth:`Domain.unit_coordinates`.
POINT_WIDTH = 1e-9


class UnitCoordinates(NamedTuple):
    """An affine map c = A x + b of x = [q; v; q_d; v_d] (4n,) with Ω = {x : 0 ≤ c ≤ 1}
    (:meth:`Domain.unit_coordinates`). A (k, 4n), b (k,); k = 4n (box) or 6n (tube)."""

    A: np.ndarray
    b: np.ndarray


def _arr(x, n, what):
    a = np.array(x, dtype=float).reshape(-1)
    if n is not None and a.shape != (n,):
        raise InputError(f"Domain: {what} must have {n} values, got {a.shape[0]}")
    if not np.all(np.isfinite(a)):
        raise InputError(f"Domain: {what} must be finite, got {a.tolist()}")
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class Domain:
    """A compact domain of (q, q_d, v, v_d), each (n,) [rad|m, rad/s|m/s].

    ``q_lower, q_upper, v_lower, v_upper`` bound q and q_d, v and v_d (the box).
    For a tube, ``qd_lower, qd_upper, vd_lower, vd_upper`` bound the desired
    signals and ``e_max, edot_max`` the error; otherwise they are None.
    ``ad_lower, ad_upper`` (n,) [rad/s² | m/s²] bound the desired accelerations, or are None.
    """

    q_lower: np.ndarray
    q_upper: np.ndarray
    v_lower: np.ndarray
    v_upper: np.ndarray
    qd_lower: np.ndarray | None = None
    qd_upper: np.ndarray | None = None
    vd_lower: np.ndarray | None = None
    vd_upper: np.ndarray | None = None
    e_max: np.ndarray | None = None
    edot_max: np.ndarray | None = None
    ad_lower: np.ndarray | None = None
    ad_upper: np.ndarray | None = None

    def __post_init__(self):
        n = np.asarray(self.q_lower).reshape(-1).shape[0]
        for f in ("q_lower", "q_upper", "v_lower", "v_upper"):
            object.__setattr__(self, f, _arr(getattr(self, f), n, f))
        tube = ("qd_lower", "qd_upper", "vd_lower", "vd_upper", "e_max", "edot_max")
        given = [getattr(self, f) is not None for f in tube]
        if any(given) and not all(given):
            missing = [f for f, g in zip(tube, given) if not g]
            raise InputError(f"Domain: a tube needs all of {', '.join(tube)}; missing {', '.join(missing)}")
        for f in tube if all(given) else ():
            object.__setattr__(self, f, _arr(getattr(self, f), n, f))
        if (self.ad_lower is None) != (self.ad_upper is None):
            raise InputError("Domain: desired-acceleration bounds need both ad_lower and ad_upper")
        if self.ad_lower is not None:
            for f in ("ad_lower", "ad_upper"):
                object.__setattr__(self, f, _arr(getattr(self, f), n, f))
            if np.any(self.ad_lower > self.ad_upper):
                raise InputError("Domain: need ad_lower <= ad_upper for every joint")
        if np.any(self.q_lower >= self.q_upper) or np.any(self.v_lower >= self.v_upper):
            raise InputError("Domain: need q_lower < q_upper and v_lower < v_upper for every joint")
        if self.is_tube:
            if np.any(self.qd_lower > self.qd_upper) or np.any(self.vd_lower > self.vd_upper):
                raise InputError("Domain: tube needs qd_lower <= qd_upper and vd_lower <= vd_upper")
            if np.any(self.e_max <= 0) or np.any(self.edot_max <= 0):
                raise InputError("Domain: tube needs e_max > 0 and edot_max > 0")
            if np.any(self.qd_lower < self.q_lower) or np.any(self.qd_upper > self.q_upper) \
                    or np.any(self.vd_lower < self.v_lower) or np.any(self.vd_upper > self.v_upper):
                raise InputError("Domain: the desired trajectory's range leaves the position/velocity box")

    # -- constructors -----------------------------------------------------
    @classmethod
    def from_robot(cls, robot, *, q_lower=None, q_upper=None, v_lower=None, v_upper=None, a_lower=None,
                   a_upper=None) -> "Domain":
        """The box of the robot's joint limits × velocity limits, with optional overrides, and
        optional desired-acceleration bounds ``a_lower``, ``a_upper`` (n,) [rad/s² | m/s²]."""
        return cls(robot.q_lower if q_lower is None else q_lower,
                   robot.q_upper if q_upper is None else q_upper,
                   -robot.v_limit if v_lower is None else v_lower,
                   robot.v_limit if v_upper is None else v_upper, ad_lower=a_lower, ad_upper=a_upper)

    def tube(self, q_d, v_d, e_max, edot_max, a=None) -> "Domain":
        """A tube around a sampled desired trajectory q_d, v_d (T, n) with error box e_max, edot_max;
        ``a`` (T, n): its desired accelerations, whose range becomes ad_lower, ad_upper (None:
        this domain's, if any)."""
        q_d = np.atleast_2d(np.asarray(q_d, float))
        v_d = np.atleast_2d(np.asarray(v_d, float))
        n = self.n
        e_max = np.broadcast_to(np.asarray(e_max, float), (n,))
        edot_max = np.broadcast_to(np.asarray(edot_max, float), (n,))
        if a is None:
            a_lo, a_hi = self.ad_lower, self.ad_upper
        else:
            a = np.atleast_2d(np.asarray(a, float))
            a_lo, a_hi = a.min(0), a.max(0)
        return Domain(self.q_lower, self.q_upper, self.v_lower, self.v_upper,
                      q_d.min(0), q_d.max(0), v_d.min(0), v_d.max(0), e_max, edot_max, a_lo, a_hi)

    # -- queries ----------------------------------------------------------
    @property
    def n(self) -> int:
        return self.q_lower.shape[0]

    @property
    def is_tube(self) -> bool:
        return self.e_max is not None

    @property
    def has_accelerations(self) -> bool:
        """Whether the desired accelerations are bounded (ad_lower, ad_upper given)."""
        return self.ad_lower is not None

    def state_box(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The (q, v) box every state of Ω lies in: (q_lo, q_hi, v_lo, v_hi), each (n,)."""
        if not self.is_tube:
            return self.q_lower, self.q_upper, self.v_lower, self.v_upper
        return (np.maximum(self.q_lower, self.qd_lower - self.e_max),
                np.minimum(self.q_upper, self.qd_upper + self.e_max),
                np.maximum(self.v_lower, self.vd_lower - self.edot_max),
                np.minimum(self.v_upper, self.vd_upper + self.edot_max))

    def sample(self, count: int, rng: np.random.Generator):
        """``count`` uniform samples of Ω: (q, v, q_d, v_d), each (count, n)."""
        n = self.n
        if not self.is_tube:
            q = rng.uniform(self.q_lower, self.q_upper, (count, n))
            qd = rng.uniform(self.q_lower, self.q_upper, (count, n))
            v = rng.uniform(self.v_lower, self.v_upper, (count, n))
            vd = rng.uniform(self.v_lower, self.v_upper, (count, n))
            return q, v, qd, vd
        qd = rng.uniform(self.qd_lower, self.qd_upper, (count, n))
        vd = rng.uniform(self.vd_lower, self.vd_upper, (count, n))
        ql, qh, vl, vh = self.state_box()
        lo_q, hi_q = np.maximum(ql, qd - self.e_max), np.minimum(qh, qd + self.e_max)
        lo_v, hi_v = np.maximum(vl, vd - self.edot_max), np.minimum(vh, vd + self.edot_max)
        q = lo_q + rng.random((count, n)) * (hi_q - lo_q)
        v = lo_v + rng.random((count, n)) * (hi_v - lo_v)
        return q, v, qd, vd

    def contains(self, q, v, q_d, v_d, tol: float = 0.0) -> np.ndarray:
        """True where (q, v, q_d, v_d) (..., n) lies in Ω (widened by ``tol``)."""
        q, v, q_d, v_d = (np.asarray(x, float) for x in (q, v, q_d, v_d))
        ok = np.all((q >= self.q_lower - tol) & (q <= self.q_upper + tol), -1)
        ok &= np.all((v >= self.v_lower - tol) & (v <= self.v_upper + tol), -1)
        if not self.is_tube:
            ok &= np.all((q_d >= self.q_lower - tol) & (q_d <= self.q_upper + tol), -1)
            ok &= np.all((v_d >= self.v_lower - tol) & (v_d <= self.v_upper + tol), -1)
            return ok
        ok &= np.all((q_d >= self.qd_lower - tol) & (q_d <= self.qd_upper + tol), -1)
        ok &= np.all((v_d >= self.vd_lower - tol) & (v_d <= self.vd_upper + tol), -1)
        ok &= np.all(np.abs(q_d - q) <= self.e_max + tol, -1)
        ok &= np.all(np.abs(v_d - v) <= self.edot_max + tol, -1)
        return ok

    def unit_coordinates(self) -> UnitCoordinates:
        """Ω's normalized coordinates, each in [0, 1] exactly inside: (x_i − lo_i)/(hi_i − lo_i)
        for x = [q; v; q_d; v_d] over the box that holds them (q, v over :meth:`state_box`; for a
        tube q_d, v_d over the desired box, then (ē_i + max_i)/(2 max_i) for ē = [q_d − q; v_d − v]
        over the error box). Used where membership is tested by one matrix product (a controller step).
        A range that is a single point (a joint that a tube's trajectory holds still: q_d or v_d
        constant) is widened about it to :data:`POINT_WIDTH` × max(1, |value|), so its coordinate is 1/2
        on the point and leaves [0, 1] half that width away; every coordinate is finite."""
        n = self.n
        if self.is_tube:
            ql, qh, vl, vh = self.state_box()
            lo = np.concatenate([ql, vl, self.qd_lower, self.vd_lower])
            hi = np.concatenate([qh, vh, self.qd_upper, self.vd_upper])
        else:
            lo = np.concatenate([self.q_lower, self.v_lower, self.q_lower, self.v_lower])
            hi = np.concatenate([self.q_upper, self.v_upper, self.q_upper, self.v_upper])
        width = hi - lo
        point = width <= POINT_WIDTH * np.maximum(1.0, np.maximum(np.abs(lo), np.abs(hi)))
        if np.any(point):  # a single point: centre a tiny range on it (0 · ∞ would make the coordinate NaN)
            mid, w = 0.5 * (lo + hi), POINT_WIDTH * np.maximum(1.0, np.abs(0.5 * (lo + hi)))
            lo, width = np.where(point, mid - 0.5 * w, lo), np.where(point, w, width)
        A, b = np.diag(1.0 / width), -lo / width
        if self.is_tube:
            half = 1.0 / (2 * np.concatenate([self.e_max, self.edot_max]))
            At = np.zeros((2 * n, 4 * n))
            At[:, :2 * n] = np.diag(-half)
            At[:, 2 * n:] = np.diag(half)
            A, b = np.concatenate([A, At]), np.concatenate([b, np.full(2 * n, 0.5)])
        return UnitCoordinates(A, b)

    def to_dict(self) -> dict:
        d = {"kind": "tube" if self.is_tube else "box"}
        for f in ("q_lower", "q_upper", "v_lower", "v_upper", "qd_lower", "qd_upper",
                  "vd_lower", "vd_upper", "e_max", "edot_max", "ad_lower", "ad_upper"):
            val = getattr(self, f)
            if val is not None:
                d[f] = val.tolist()
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "Domain":
        keys = {"q_lower", "q_upper", "v_lower", "v_upper", "qd_lower", "qd_upper",
                "vd_lower", "vd_upper", "e_max", "edot_max", "ad_lower", "ad_upper"}
        extra = set(d) - keys - {"kind"}
        if extra:
            raise InputError(f"Domain: unknown field(s) {sorted(extra)}")
        return cls(**{k: d[k] for k in keys if k in d})
