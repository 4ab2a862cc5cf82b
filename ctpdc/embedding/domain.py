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

Path tube (tighter still): a tube whose desired signals also lie on the task's trajectory itself, not
anywhere in its range box: within ``path_gap`` of the polyline through ``path``'s samples of
(q_d, v_d, a_d) (consecutive in time; ``path_gap`` covers how far the trajectory strays from the
chords between them). What the path restricts is what a payload design's disturbance bound needs
(d depends on q, v and a_d jointly: :mod:`.payload`); the scheduled entries' bounds, the adversarial
searches and :meth:`Domain.unit_coordinates` keep the tube's box (a superset, so their claims hold on
the path tube too).

Membership: :meth:`Domain.contains` (batches), :meth:`Domain.unit_coordinates` (Ω as
{0 ≤ A x + b ≤ 1}, for a test by one matrix product in a controller step).

Desired accelerations (optional, either kind): ``ad_lower ≤ a_d ≤ ad_upper`` [rad/s² | m/s²],
the range a payload's disturbance is bounded over (:mod:`.payload`; issue #18); not part of
membership (Ω is a set of states).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from ..errors import InputError

__all__ = ["Domain", "UnitCoordinates", "POINT_WIDTH", "PATH_POINTS", "PATH_SAFETY"]

#: Width, relative to max(1, |value|), given to a coordinate whose range is a single point (a joint a
#: tube's trajectory holds still) in :meth:`Domain.unit_coordinates`.
POINT_WIDTH = 1e-9
#: Samples a path tube keeps of its trajectory (at most; :meth:`Domain.tube` with ``path=True``).
PATH_POINTS = 257
#: Factor on the largest measured distance of the trajectory's samples from the kept polyline: ``path_gap``.
PATH_SAFETY = 2.0


class UnitCoordinates(NamedTuple):
    """An affine map c = A x + b of x = [q; v; q_d; v_d] (4n,) with Ω = {x : 0 ≤ c ≤ 1}
    (:meth:`Domain.unit_coordinates`). A (k, 4n), b (k,); k = 4n (box) or 6n (tube)."""

    A: np.ndarray
    b: np.ndarray


def _polyline(X: np.ndarray):
    """(rows, gap) of a path from dense consecutive samples X (T, m): up to PATH_POINTS rows of X
    (evenly strided, the last kept) and PATH_SAFETY × the largest |x − chord(x)| per coordinate over
    every sample x, chord(x) its kept chord at x's fraction of the stride (time-uniform samples)."""
    T = len(X)
    if T < 2:
        raise InputError("Domain.tube: a path needs at least 2 samples of the trajectory")
    stride = max(1, math.ceil((T - 1) / (PATH_POINTS - 1)))
    keep = np.unique(np.append(np.arange(0, T, stride), T - 1))
    seg = np.minimum(np.searchsorted(keep, np.arange(T), side="right") - 1, len(keep) - 2)
    i0, i1 = keep[seg], keep[seg + 1]
    lam = ((np.arange(T) - i0) / (i1 - i0))[:, None]
    dev = np.abs(X - ((1.0 - lam) * X[i0] + lam * X[i1])).max(0)
    return X[keep], PATH_SAFETY * dev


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
    ``path`` (K, 3n), a tube's only: rows (q_d, v_d, a_d) of the task's trajectory at K ≥ 2
    consecutive times, and ``path_gap`` (3n,) ≥ 0: the desired signals are within path_gap of the
    polyline through them (module docstring); None: anywhere in the desired box.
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
    path: np.ndarray | None = None
    path_gap: np.ndarray | None = None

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
        if (self.path is None) != (self.path_gap is None):
            raise InputError("Domain: a path tube needs both path and path_gap")
        if self.path is not None:
            if not self.is_tube:
                raise InputError("Domain: path is a tube's: give e_max, edot_max and the desired range too")
            P = np.array(self.path, dtype=float)
            if P.ndim != 2 or P.shape[0] < 2 or P.shape[1] != 3 * n or not np.all(np.isfinite(P)):
                raise InputError(f"Domain: path must be (K >= 2, {3 * n}) finite rows (q_d, v_d, a_d)")
            P.setflags(write=False)
            object.__setattr__(self, "path", P)
            gap = _arr(self.path_gap, 3 * n, "path_gap")
            if np.any(gap < 0):
                raise InputError("Domain: path_gap must be >= 0")
            object.__setattr__(self, "path_gap", gap)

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

    def tube(self, q_d, v_d, e_max, edot_max, a=None, *, path: bool = False) -> "Domain":
        """A tube around a sampled desired trajectory q_d, v_d (T, n) with error box e_max, edot_max;
        ``a`` (T, n): its desired accelerations, whose range becomes ad_lower, ad_upper (None:
        this domain's, if any). ``path``: a path tube (module docstring; needs ``a``): the samples
        must be consecutive in time and dense; up to :data:`PATH_POINTS` of them (evenly strided,
        the last kept) become ``path``, and ``path_gap`` is :data:`PATH_SAFETY` × the largest distance,
        per coordinate, of every sample from its chord of the kept polyline."""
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
        path_rows = gap = None
        if path:
            if a is None:
                raise InputError("Domain.tube: path=True needs the trajectory's accelerations a (T, n)")
            path_rows, gap = _polyline(np.hstack([q_d, v_d, a]))
        return Domain(self.q_lower, self.q_upper, self.v_lower, self.v_upper,
                      q_d.min(0), q_d.max(0), v_d.min(0), v_d.max(0), e_max, edot_max, a_lo, a_hi,
                      path_rows, gap)

    # -- queries ----------------------------------------------------------
    @property
    def n(self) -> int:
        return self.q_lower.shape[0]

    @property
    def is_tube(self) -> bool:
        return self.e_max is not None

    @property
    def kind(self) -> str:
        """'box', 'tube' or 'path' (a path tube): the config's [domain] kind."""
        return "path" if self.is_path else "tube" if self.is_tube else "box"

    @property
    def is_path(self) -> bool:
        """Whether the desired signals are on a path (a path tube), not anywhere in the desired box."""
        return self.path is not None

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

    def sample(self, count: int, rng: np.random.Generator, *, accelerations: bool = False):
        """``count`` uniform samples of Ω: (q, v, q_d, v_d), each (count, n); a path tube's desired
        signals uniform in time along the path, then uniform within path_gap. ``accelerations``: also
        a_d (count, n) [rad/s² | m/s²], a path's at the same time (within path_gap), else uniform
        in the desired-acceleration box (zeros if the domain has none)."""
        n = self.n
        if not self.is_tube:
            q = rng.uniform(self.q_lower, self.q_upper, (count, n))
            qd = rng.uniform(self.q_lower, self.q_upper, (count, n))
            v = rng.uniform(self.v_lower, self.v_upper, (count, n))
            vd = rng.uniform(self.v_lower, self.v_upper, (count, n))
            return (q, v, qd, vd) + ((self._box_accelerations(count, rng),) if accelerations else ())
        if self.is_path:
            x = self.path_point(rng.uniform(0.0, len(self.path) - 1.0, count))
            x += rng.uniform(-1.0, 1.0, x.shape) * self.path_gap
            qd = np.clip(x[:, :n], self.qd_lower, self.qd_upper)
            vd = np.clip(x[:, n:2 * n], self.vd_lower, self.vd_upper)
            ad = x[:, 2 * n:]
        else:
            qd = rng.uniform(self.qd_lower, self.qd_upper, (count, n))
            vd = rng.uniform(self.vd_lower, self.vd_upper, (count, n))
            ad = self._box_accelerations(count, rng) if accelerations else None
        ql, qh, vl, vh = self.state_box()
        lo_q, hi_q = np.maximum(ql, qd - self.e_max), np.minimum(qh, qd + self.e_max)
        lo_v, hi_v = np.maximum(vl, vd - self.edot_max), np.minimum(vh, vd + self.edot_max)
        q = lo_q + rng.random((count, n)) * (hi_q - lo_q)
        v = lo_v + rng.random((count, n)) * (hi_v - lo_v)
        return (q, v, qd, vd) + ((ad,) if accelerations else ())

    def _box_accelerations(self, count, rng) -> np.ndarray:
        if not self.has_accelerations:
            return np.zeros((count, self.n))
        return rng.uniform(self.ad_lower, self.ad_upper, (count, self.n))

    def path_point(self, s) -> np.ndarray:
        """The path's polyline at s (B,) ∈ [0, K − 1] (sample k at s = k): rows (q_d, v_d, a_d) (B, 3n)."""
        P = self.path
        s = np.clip(np.asarray(s, float), 0.0, len(P) - 1.0)
        k = np.minimum(s.astype(int), len(P) - 2)
        lam = (s - k)[:, None]
        return (1.0 - lam) * P[k] + lam * P[k + 1]

    def on_path(self, q_d, v_d, tol: float = 0.0) -> np.ndarray:
        """True where (q_d, v_d) (B, n) is within path_gap (+ ``tol``) of the path's polyline, coordinate
        by coordinate: some chord point p_k + λ (p_{k+1} − p_k), λ ∈ [0, 1], is that close (the
        intersection over coordinates of the λ intervals, chord by chord). All True if not a path tube."""
        x = np.hstack([np.atleast_2d(np.asarray(q_d, float)), np.atleast_2d(np.asarray(v_d, float))])
        if not self.is_path:
            return np.ones(len(x), bool)
        m = x.shape[1]
        P, g = self.path[:, :m], self.path_gap[:m] + tol
        a, d = P[:-1], np.diff(P, axis=0)                           # chords a + λ d: (K − 1, m)
        out = np.zeros(len(x), bool)
        for b0 in range(0, len(x), 256):
            r = x[b0:b0 + 256, None, :] - a[None]                   # (b, K − 1, m): need |r − λ d| ≤ g
            with np.errstate(divide="ignore", invalid="ignore"):
                l1, l2 = (r - g) / d, (r + g) / d
            flat = d == 0
            lo = np.where(flat, np.where(np.abs(r) <= g, -np.inf, np.inf), np.minimum(l1, l2))
            hi = np.where(flat, np.where(np.abs(r) <= g, np.inf, -np.inf), np.maximum(l1, l2))
            lo, hi = np.maximum(lo.max(-1), 0.0), np.minimum(hi.min(-1), 1.0)
            out[b0:b0 + 256] = np.any(lo <= hi, axis=1)
        return out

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
        if self.is_path:
            flat = ok.reshape(-1)
            flat[flat] = self.on_path(q_d.reshape(-1, self.n)[flat], v_d.reshape(-1, self.n)[flat], tol)
            ok = flat.reshape(ok.shape)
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
        d = {"kind": self.kind}
        for f in ("q_lower", "q_upper", "v_lower", "v_upper", "qd_lower", "qd_upper",
                  "vd_lower", "vd_upper", "e_max", "edot_max", "ad_lower", "ad_upper", "path", "path_gap"):
            val = getattr(self, f)
            if val is not None:
                d[f] = val.tolist()
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "Domain":
        keys = {"q_lower", "q_upper", "v_lower", "v_upper", "qd_lower", "qd_upper",
                "vd_lower", "vd_upper", "e_max", "edot_max", "ad_lower", "ad_upper", "path", "path_gap"}
        extra = set(d) - keys - {"kind"}
        if extra:
            raise InputError(f"Domain: unknown field(s) {sorted(extra)}")
        return cls(**{k: d[k] for k in keys if k in d})
