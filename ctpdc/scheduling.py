"""The scheduling core shared by synthesis, verification and the controller: θ, the box, F(θ).

For a design with convex model A(θ) (:class:`~ctpdc.embedding.ConvexModel`) and gains F,

    θ = L z + c,   z = the scheduled entries −N{m}[i, j] of a factorization (N1, N2),
    u = F(θ) ē,    ē = [q_d − q; v_d − v]  (sign convention e = q_d − q),

with the gain laws (``gain_kind``)

- ``"vertex"``: F (2^p, n, 2n), F(θ) = Σ_j w_j(θ) F_j, w_j = Π_k wᵏ_{bit k of j} the
  tensor-product weights of the clipped memberships (:mod:`ctpdc.embedding.family`);
- ``"affine"``: F (p+1, n, 2n), F(θ) = F[0] + Σ_k θ_k F[k+1].

This module owns:

- :func:`controller_spec` → :class:`ControllerSpec`: the one validation of what a
  controller or a verifier needs from a design (typed, frozen);
- :class:`GainSchedule`: F(θ), batched (..., p) → (..., n, 2n) with optional work buffers;
  **a new control law's gain parametrization is a new ``gain_kind`` here** (and its
  shape in :func:`gain_count`);
- :class:`Scheduler`: θ from (N1, N2) (the model's :class:`~ctpdc.embedding.ThetaMap`),
  θ's excursion beyond the box, memberships, weights and F(θ), for batches of states;
- :class:`StepSchedule`: the same for one state at a time in precomputed linear form
  (normalized parameters r = (θ − lower)/span by one matrix product; vertex weights as
  exp(B_log · log[r; 1 − r])), cheap enough for a 1 kHz controller step; with
  :class:`StepInputs` it reads a caller's work vector directly (quadrature weights, storage
  order and constants folded into its matrix, the caller's own rows appended), so a
  controller step's whole θ / box / domain test is one matrix product
  (:meth:`StepSchedule.locate`: in C on its nonzeros, with :mod:`ctpdc._kernels`).

The box arithmetic (memberships, weights, vertices) is :class:`~ctpdc.embedding.family.AffineFamily`'s;
the θ-map is the model's. A new uncertainty model changes those, not this module.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from .embedding.convex import ConvexModel, ThetaMap
from .embedding.domain import Domain
from .embedding.family import AffineFamily, check_vertex_count, product_weights, vertex_bits
from .embedding.mass import MassBall, MassPolytope
from .errors import InputError

try:  # θ and its excursion in one pass in C (arithmetic only)
    from . import _kernels
except ImportError:  # pragma: no cover - built without a C compiler: numpy
    _kernels = None

__all__ = ["GAIN_KINDS", "gain_count", "GainSchedule", "Scheduler", "StepSchedule", "StepInputs", "SparseGain",
           "ControllerSpec", "controller_spec"]

#: The gain laws F(θ) a design may carry.
GAIN_KINDS = ("vertex", "affine")
#: Largest fraction of nonzero entries in an affine gain's F_1..F_p for which :meth:`StepSchedule.apply`
#: works on their nonzeros (in C) rather than forming F(θ).
SPARSE_GAIN = 0.25
#: The relative size of the entries of an affine gain's F_1..F_p that :meth:`StepSchedule.apply` drops
#: (:func:`_gain_support`): far below an LMI solver's accuracy and the controller's θ tolerance.
GAIN_DROP = 1e-12
#: Vertex weights held at once by :meth:`GainSchedule.gains` (memory bound, ~32 MB).
_WEIGHTS_AT_ONCE = 1 << 22


def gain_count(kind: str, p: int) -> int:
    """Number of gain matrices F has for ``kind`` over p parameters: 2^p (vertex) or p + 1 (affine)."""
    if kind == "vertex":
        return 2 ** p
    if kind == "affine":
        return p + 1
    raise InputError(f"gain_kind must be one of {', '.join(map(repr, GAIN_KINDS))}, got {kind!r}")


@dataclass(frozen=True, eq=False)
class GainSchedule:
    """F(θ) of a design: ``kind`` ('vertex' | 'affine'), ``F`` (2^p | p+1, n, 2n) and the
    parameter box ``box`` (the model's :class:`~ctpdc.embedding.family.AffineFamily`)."""

    kind: str
    F: np.ndarray
    box: AffineFamily

    def __post_init__(self):
        F = np.asarray(self.F, float)
        p = self.box.p
        count = gain_count(self.kind, p)
        if F.ndim != 3 or F.shape[0] != count or F.shape[2] != 2 * F.shape[1]:
            raise InputError(f"GainSchedule: {self.kind} gains over p = {p} parameters need F of shape "
                             f"({count}, n, 2n), got {F.shape}")
        if self.kind == "vertex":
            check_vertex_count(p, "GainSchedule")
        flat = F.reshape(count, -1).view()
        flat.setflags(write=False)
        object.__setattr__(self, "F", F)
        object.__setattr__(self, "flat", flat)

    @property
    def n(self) -> int:
        return self.F.shape[1]

    @property
    def p(self) -> int:
        return self.box.p

    def gains(self, theta, out: np.ndarray | None = None) -> np.ndarray:
        """F(θ) for θ (..., p) → (..., n, 2n); ``out``: a buffer of B·n·2n floats (B states)
        written and returned (reshaped). Vertex weights: a loop over p, never 2^p, at most
        ~4M weights at once; memberships clipped (outside the box F stays in the hull of F_j)."""
        th = np.asarray(theta, float)
        p, n = self.p, self.n
        if th.shape[-1:] != (p,):
            raise InputError(f"gain: theta must have {p} values in its last axis, got shape {th.shape}")
        lead = th.shape[:-1]
        T = th.reshape(-1, p)
        B = T.shape[0]
        G = np.empty((B, self.flat.shape[1])) if out is None else out.reshape(B, self.flat.shape[1])
        if self.kind == "affine":
            np.matmul(T, self.flat[1:], out=G)
            G += self.flat[0]
        else:
            mu = self.box.memberships(T)  # (B, p, 2)
            per = max(1, _WEIGHTS_AT_ONCE >> p)
            for b0 in range(0, B, per):
                w = product_weights(mu[b0:b0 + per])
                np.matmul(w, self.flat, out=G[b0:b0 + per])
        return G.reshape(lead + (n, 2 * n))

    def gain(self, theta) -> np.ndarray:
        """F(θ) at one θ (p,) → (n, 2n)."""
        return self.gains(np.asarray(theta, float).reshape(1, -1))[0]


@dataclass(frozen=True, eq=False)
class Scheduler:
    """θ, the box and F(θ) of one design, for batches of states.

    ``model`` the design's :class:`~ctpdc.embedding.ConvexModel`, ``law`` its
    :class:`GainSchedule`. Arrays are (B, ...) batches; ``out=`` arguments take buffers a
    caller reuses across batches (verification's work arrays).
    """

    model: ConvexModel
    law: GainSchedule

    def __post_init__(self):
        if self.law.box is not self.model.family:
            raise InputError("Scheduler: the gain schedule must be over the model's own box")
        lo, hi = np.ascontiguousarray(self.model.lower, float), np.ascontiguousarray(self.model.upper, float)
        object.__setattr__(self, "box_arrays", (lo, hi, 1.0 / (hi - lo)))  # lower, upper, 1 / span

    @classmethod
    def of(cls, model: ConvexModel, gain_kind: str, F) -> "Scheduler":
        """The scheduler of gains ``F`` of kind ``gain_kind`` over ``model``."""
        return cls(model, GainSchedule(gain_kind, F, model.family))

    @property
    def p(self) -> int:
        return self.model.p

    @property
    def theta_map(self) -> ThetaMap:
        return self.model.theta_map

    # -- θ ---------------------------------------------------------------------------------
    def theta(self, N1, N2, M=None) -> np.ndarray:
        """θ (..., p) from a factorization N1, N2 (..., n, n) (damping included in N2); M
        (..., n, n), the mass matrix at q, is required when the model's θ is read from
        M⁻¹N1, M⁻¹N2 (``model.feeds == "MinvN"``, the acceleration law) and ignored otherwise."""
        return self.model.theta_map.of(N1, N2, M)

    @property
    def feeds(self) -> str:
        """What θ is read from: 'N' (N1, N2) or 'MinvN' (M(q)⁻¹N1, M(q)⁻¹N2); the rows NN of
        :meth:`theta_rows` and :meth:`scheduled` are of those matrices."""
        return self.model.feeds

    def theta_rows(self, NN, out: np.ndarray | None = None) -> np.ndarray:
        """θ (B, p) from the rows NN = (vec N1, vec N2) (B, 2n²) (damping included in N2)."""
        return self.model.theta_map.of_rows(NN, out=out)

    def scheduled(self, NN, theta: np.ndarray | None = None, excess: np.ndarray | None = None):
        """(θ (B, p), :meth:`excursion` (B,)) from the rows NN (B, 2n²); in one pass in C
        (:mod:`ctpdc._kernels`) where θ is a gather of NN. ``theta``, ``excess``: buffers."""
        gather = self.model.theta_map.gather
        B = len(NN)
        if _kernels is None or gather is None or not self.p:
            theta = self.theta_rows(NN, out=theta)
            return theta, self.excursion(theta, out=excess)
        theta = np.empty((B, self.p)) if theta is None else theta
        excess = np.empty(B) if excess is None else excess
        if B:
            idx, scale = gather
            _kernels.theta_box(np.ascontiguousarray(NN), idx, scale, np.ascontiguousarray(self.model.c, float),
                               *self.box_arrays, theta, excess)
        return theta, excess

    # -- the box ---------------------------------------------------------------------------
    def excursion(self, theta, out: np.ndarray | None = None, work: np.ndarray | None = None) -> np.ndarray:
        """θ's largest excursion beyond the box in units of the span, θ (B, p) → (B,):
        max_k max(θ_k − upper_k, lower_k − θ_k) / span_k, ≤ 0 exactly inside the box (as
        ``model.in_domain``), −inf when p = 0, NaN for a NaN θ. ``work``: a (2, B, p) buffer."""
        theta = np.asarray(theta, float)
        if not self.p:
            out = np.empty(len(theta)) if out is None else out
            out.fill(-np.inf)
            return out
        lo, hi, inv_span = self.box_arrays
        e_hi, e_lo = (np.empty((2,) + theta.shape) if work is None else work.reshape((2,) + theta.shape))
        np.subtract(theta, hi, out=e_hi)
        np.maximum(e_hi, np.subtract(lo, theta, out=e_lo), out=e_hi)
        e_hi *= inv_span
        return np.max(e_hi, axis=1, out=out)

    def memberships(self, theta) -> np.ndarray:
        """Clipped (w₀ᵏ, w₁ᵏ); θ (..., p) → (..., p, 2)."""
        return self.model.family.memberships(theta)

    def weights(self, theta) -> np.ndarray:
        """Tensor-product vertex weights; θ (..., p) → (..., 2^p)."""
        return self.model.family.weights(theta)

    # -- gains -----------------------------------------------------------------------------
    def gains(self, theta, out: np.ndarray | None = None) -> np.ndarray:
        """F(θ) for θ (..., p) → (..., n, 2n) (:meth:`GainSchedule.gains`)."""
        return self.law.gains(theta, out=out)

    def gain(self, theta) -> np.ndarray:
        """F(θ) at one θ (p,) → (n, 2n)."""
        return self.law.gain(theta)

    def step(self, damping=None, inputs: "StepInputs | None" = None) -> "StepSchedule":
        """The single-state form (:class:`StepSchedule`); ``damping`` (n,): the joint damping
        of rows whose N2 excludes it (folded into the map, as the controller's rows do);
        ``inputs``: the caller's work-vector layout (:class:`StepInputs`), else x = NN."""
        return StepSchedule(self, damping, inputs)


def _gain_support(Ck: np.ndarray) -> np.ndarray:
    """The entries of an affine gain's F_1..F_p (p, n, c) that :meth:`StepSchedule.apply` keeps: in
    each row i, all but the smallest whose |·| sum to at most :data:`GAIN_DROP` · max |F_k|, so that
    |Δu_i| ≤ GAIN_DROP · max |F_k| · max |e| for memberships in [0, 1] (an LMI solver's gains carry
    entries of 1e-20…1e-12 where the design has none). Boolean (p, n, c)."""
    A = np.abs(Ck)
    keep = A > 0
    budget = GAIN_DROP * (float(A.max()) if A.size else 0.0)
    for i in range(A.shape[1]):
        row = A[:, i, :].ravel()
        order = np.argsort(row, kind="stable")
        small = order[np.cumsum(row[order]) <= budget]
        kept = keep[:, i, :].reshape(-1)
        kept[small] = False
        keep[:, i, :] = kept.reshape(A.shape[0], A.shape[2])
    return keep


class SparseGain(NamedTuple):
    """An affine gain on its nonzeros, u = (C0 + Σ_k r_k C_k) e (r = (θ − lower)/span, :func:`ctpdc._kernels.affine_apply`'s
    layout): C0 (n, 2n); idx (nnz, 3) int64 rows (k, i, j) with C_{k+1}[i, j] = val[t]; val (nnz,). C order."""

    C0: np.ndarray
    idx: np.ndarray
    val: np.ndarray


@dataclass(frozen=True, eq=False)
class StepInputs:
    """How a caller's work vector x (k,) holds what :class:`StepSchedule` reads, so that a step
    is one matrix product on x (no copy into NN, no separate constant):

    W : (2n², k)        NN = W · x, the rows (vec N1, vec N2) (e.g. quadrature weights over
                        node records in Pinocchio's storage order: x holds the records)
    one : int           an index with x[one] == 1.0 always: the constants ride on that column
    extra : (k_e, k)    further affine rows of x wanted from the same product (the caller's, e.g.
                        its domain's normalized coordinates; constants in column ``one``), or None;
                        :meth:`StepSchedule.locate` tells whether they are all inside (0, 1)
    """

    W: np.ndarray
    one: int
    extra: np.ndarray | None = None


class StepSchedule:
    """One state at a time, in precomputed linear form (no allocation per call):

    - normalized parameters r = R · NN + r0 (p,), r = (θ − lower)/span and NN = (vec N1, vec N2)
      (2n²,) — damping folded in when the rows exclude it (:meth:`Scheduler.step`); with
      :class:`StepInputs`, R acts on the caller's x instead (R ← R · W, r0 in column ``one``,
      r0 = 0) and the ``extra`` rows follow: :meth:`locate` gives [r; extra] (p + k_e,) from one
      product (in C on R's nonzeros, with :mod:`ctpdc._kernels`) and whether all lie strictly
      inside (0, 1); :meth:`memberships` the memberships [r; 1 − r; extra];
    - F(θ) from r clipped into [0, 1] (:meth:`clip`), memberships m = [r; 1 − r]:
      vertex: w = exp(B_log · log m) (2^p,), B_log = [bits, 1 − bits], F = w · F_flat;
      affine: F = [1, r] · F_r with F_r = [F0 + Σ lower_k F_k; span_k F_k]; u = F(θ) e by
      :meth:`apply` (affine gains whose F_k are mostly zero: on their nonzeros, in C).
      Both laws clip θ into the box (θ outside it has no certificate either way; the gain stays
      bounded), unlike :meth:`GainSchedule.gains` whose affine F(θ) extrapolates.

    Attributes: R (p + k_e, 2n² | k), r0 (p + k_e,), kind, B_log (2^p, 2p) or None,
    coefficients (2^p | p+1, n·2n), lower, span (p,), last_weights (2^p,) (vertex) or None.
    """

    def __init__(self, scheduler: Scheduler, damping=None, inputs: StepInputs | None = None):
        model, law = scheduler.model, scheduler.law
        p, n = model.p, law.n
        T, c = model.theta_map.dense(damping)
        lo = np.array(model.lower, dtype=float)
        span = np.array(model.upper, dtype=float) - lo
        Tr = np.concatenate([T, (c - lo)[:, None]], axis=1) / span[:, None]   # r = Tr · [NN; 1]
        R, r0 = Tr[:, :-1].copy(), Tr[:, -1].copy()
        if inputs is not None:  # act on the caller's x: R · W, the constants on column ``one``
            W = np.asarray(inputs.W, float)
            if W.ndim != 2 or W.shape[0] != R.shape[1] or not 0 <= inputs.one < W.shape[1]:
                raise InputError(f"StepInputs: W must be ({R.shape[1]}, k) with 0 <= one < k, got W "
                                 f"{W.shape}, one = {inputs.one}")
            R = R @ W
            R[:, inputs.one] += r0
            r0 = np.zeros(len(r0))
            if inputs.extra is not None:
                E = np.asarray(inputs.extra, float)
                if E.ndim != 2 or E.shape[1] != W.shape[1]:
                    raise InputError(f"StepInputs: extra must be (k_e, {W.shape[1]}), got {E.shape}")
                R, r0 = np.concatenate([R, E]), np.concatenate([r0, np.zeros(len(E))])
        self.R, self.r0, self._add = R, r0, inputs is None
        # the product in compressed-row form, in C: R is mostly gathers (θ of one entry each, the
        # domain's coordinates of one or two state entries), so its few nonzeros are all the work
        self._csr = None
        self._unit = _kernels.unit_rows if _kernels is not None else None
        if _kernels is not None and not self._add:
            rows, cols = np.nonzero(R)
            self._csr = (np.concatenate([[0], np.cumsum(np.bincount(rows, minlength=len(R)))]).astype(np.int64),
                         cols.astype(np.int64), np.ascontiguousarray(R[rows, cols]))
        self.kind, self.p, self.n = law.kind, p, n
        self._vertex = law.kind == "vertex"
        self.lower, self.span = lo, span
        if law.kind == "vertex":
            bits = vertex_bits(p).astype(float)
            self.B_log = np.concatenate([bits, 1.0 - bits], axis=1)
            self.coefficients = law.flat.copy()
            self._logm = np.zeros(2 * p)
            self.last_weights = np.zeros(2 ** p)
            self._coef = None
        else:
            G = law.flat
            Fr = np.empty_like(G)
            Fr[0] = G[0] + lo @ G[1:]
            Fr[1:] = span[:, None] * G[1:]
            self.B_log, self.coefficients, self.last_weights = None, Fr, None
            self._coef = np.ones(p + 1)
            self._coef_r = self._coef[1:]
        self._F = np.empty((n, 2 * n))
        self._apply = None
        if _kernels is not None and not self._vertex:
            # u = F(θ) ē from the nonzeros of F_r[1:] where they are few (a cube design's F_k mostly
            # cancel one θ_k each: ~4 % nonzero on Panda's), else F by one product then F ē
            C = self.coefficients.reshape(p + 1, n, 2 * n)
            keep = _gain_support(C[1:])
            if keep.sum() <= SPARSE_GAIN * keep.size:
                nz = np.nonzero(keep)
                self._apply = _kernels.affine_apply
                self._sparse = SparseGain(np.ascontiguousarray(C[0]),
                                          np.ascontiguousarray(np.stack(nz, 1), dtype=np.int64),
                                          np.ascontiguousarray(C[1:][nz]))
                for a in self._sparse:
                    a.setflags(write=False)   # sparse_gain hands them out (the fused step's plan holds them)

    @property
    def sparse_gain(self) -> SparseGain | None:
        """The affine gain on its nonzeros as :meth:`apply` uses it in C, or None where :meth:`apply`
        forms F (vertex gains, dense affine gains, no :mod:`ctpdc._kernels`). Read only."""
        return self._sparse if self._apply is not None else None

    def memberships(self, x, out: np.ndarray | None = None) -> np.ndarray:
        """[r; 1 − r] (2p,) at the rows NN (2n²,), unclipped (R · NN + r0); with
        :class:`StepInputs`, [r; 1 − r; extra] (2p + k_e,) at the caller's x (k,) (R · x)."""
        y = np.empty(len(self.R))
        self.locate(x, y)
        p = self.p
        out = np.empty(p + len(y)) if out is None else out
        out[:p], out[2 * p:] = y[:p], y[p:]
        np.subtract(1.0, y[:p], out=out[p:2 * p])
        return out

    def locate(self, x, out: np.ndarray) -> float:
        """[r; extra] (p + k_e,) = R · x (+ r0) into ``out`` (C-contiguous float64), unclipped, and how
        far inside the unit box they lie, min_i min(out_i, 1 − out_i): > 0 iff θ is strictly
        inside the box and every ``extra`` row strictly inside (0, 1) (for the domain's unit
        coordinates: the state inside the domain); NaN if some entry is NaN."""
        if self._csr is not None:
            return self._unit(*self._csr, x, out)
        np.dot(self.R, x, out=out)
        if self._add:
            out += self.r0
        return min(float(out.min()), 1.0 - float(out.max()))

    def clip(self, m: np.ndarray) -> np.ndarray:
        """Clip r = m[:p] in place into [0, 1] (m: :meth:`locate`'s or :meth:`memberships`'
        output; the rest is left alone: :meth:`gain` and :meth:`apply` read r only). Returns m."""
        np.clip(m[:self.p], 0.0, 1.0, out=m[:self.p])
        return m

    def apply(self, m: np.ndarray, e: np.ndarray, out: np.ndarray) -> np.ndarray:
        """u = F(θ) e (n,) into ``out`` from memberships m as for :meth:`gain` (a longer
        :meth:`memberships` may be passed whole) and e (2n,); affine gains with
        :mod:`ctpdc._kernels` without forming F (in C), else F by :meth:`gain` then F e."""
        if self._apply is not None:
            C0, idx, val = self._sparse
            self._apply(C0, m, e, idx, val, out)   # reads m[:p] only (idx's k < p)
            return out
        return np.dot(self.gain(m, out=self._F), e, out=out)

    def gain(self, m: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """F(θ) (n, 2n) from r = m[:p] in [0, 1] (:meth:`clip`; m: :meth:`locate`'s or
        :meth:`memberships`' output, read up to p); ``out``: an (n, 2n) buffer."""
        out = np.empty((self.n, 2 * self.n)) if out is None else out
        if self._vertex:
            p, logm = self.p, self._logm
            np.copyto(logm[:p], m[:p])
            np.subtract(1.0, m[:p], out=logm[p:])
            np.maximum(logm, 1e-300, out=logm)         # the log of a zero membership
            w = np.dot(self.B_log, np.log(logm, out=logm), out=self.last_weights)
            np.exp(w, out=w)
            np.dot(w, self.coefficients, out=out.reshape(-1))
        else:
            np.copyto(self._coef_r, m[:self.p])
            np.dot(self._coef, self.coefficients, out=out.reshape(-1))
        return out


# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class ControllerSpec:
    """What a controller or a verifier needs from a design, validated once (:func:`controller_spec`).

    n : int                          joints
    p : int                          scheduling parameters
    P : (2n, 2n)                     the Lyapunov matrix, symmetric positive definite (V = ēᵀ P ē)
    alpha : float | None             the certified decay rate [1/s] (None: the design has none)
    gain_kind : 'vertex' | 'affine'
    F : (2^p | p+1, n, 2n)           finite gains
    model : ConvexModel
    mass_model : MassPolytope | MassBall | None   (descriptor designs only)
    domain : Domain
    inertia : 'ignore' | 'descriptor' | 'scheduled' (the acceleration law: M(q)⁻¹ inside θ,
                                     whose model then has feeds 'MinvN')
    scheduler : Scheduler            θ, box and F(θ) of the design
    """

    n: int
    p: int
    P: np.ndarray
    alpha: float | None
    gain_kind: str
    F: np.ndarray
    model: ConvexModel
    mass_model: MassPolytope | MassBall | None
    domain: Domain
    inertia: str
    scheduler: Scheduler


#: The inertia a design may record (the synthesis options' values; 'scheduled': the acceleration law).
INERTIAS = ("ignore", "descriptor", "scheduled")
#: What every design must have, and what a certificate adds (verify).
_REQUIRED = ("gain_kind", "F", "model", "P", "domain")
_CERTIFICATE = ("alpha", "inertia")


def controller_spec(design, robot=None, *, caller: str = "verify", certificate: bool = True,
                    feeds: tuple = ("N",)) -> ControllerSpec:
    """The validated :class:`ControllerSpec` of ``design`` (a :class:`~ctpdc.synthesis.Design`
    or any object with its attributes), for ``robot`` (checked for the joint count) if given.

    ``caller`` prefixes the messages ("verify", "PDCComputedTorque"); ``certificate``
    (verify) also requires ``alpha`` and ``inertia`` (else alpha is None, inertia 'ignore').
    ``feeds``: the θ feeds the caller computes θ from (the model's ``feeds``: 'N' rows of
    N1, N2, or 'MinvN' rows of M(q)⁻¹N1, M(q)⁻¹N2); a design whose model needs another is
    refused, so that no caller reads θ from the wrong matrices.
    Raises :class:`~ctpdc.errors.InputError` naming what is wrong and how to fix it.
    """
    want = _REQUIRED + (_CERTIFICATE if certificate else ())
    missing = [f for f in want if not hasattr(design, f)]
    if missing:
        raise InputError(f"{caller}: design lacks {', '.join(missing)}; pass a ctpdc Design "
                         f"(with {', '.join(want)})")
    model = design.model
    if not isinstance(model, ConvexModel):
        raise InputError(f"{caller}: design.model must be a ctpdc ConvexModel, got {type(model).__name__}")
    n, p = int(model.n), model.p
    if robot is not None and robot.n != n:
        raise InputError(f"{caller}: the design is for n = {n} joints, the robot {robot.name!r} has "
                         f"{robot.n}; load the robot the design was made for")
    P = np.array(design.P, dtype=float)
    if P.shape != (2 * n, 2 * n):
        raise InputError(f"{caller}: design.P must have shape ({2 * n}, {2 * n}), got {P.shape}")
    if not np.all(np.isfinite(P)):
        status = getattr(design, "status", None)
        raise InputError(f"{caller}: design.P has non-finite entries: the design has no solution"
                         + (f" (status {status!r})" if status else "") + "; fix the synthesis first")
    if np.max(np.abs(P - P.T)) > 1e-9 * max(1.0, np.max(np.abs(P))):
        raise InputError(f"{caller}: design.P is not symmetric; the design file is corrupt")
    P = 0.5 * (P + P.T)
    if np.linalg.eigvalsh(P)[0] <= 0:
        raise InputError(f"{caller}: design.P is not positive definite, so V = ēᵀPē is no Lyapunov "
                         "candidate; re-run the synthesis")
    alpha = None
    if hasattr(design, "alpha"):
        alpha = float(design.alpha)
        if not (math.isfinite(alpha) and alpha >= 0):
            raise InputError(f"{caller}: design.alpha must be finite and >= 0, got {design.alpha}")
    kind = design.gain_kind
    if kind not in GAIN_KINDS:
        raise InputError(f"{caller}: design.gain_kind must be 'vertex' or 'affine', got {kind!r}")
    F = np.array(design.F, dtype=float)
    shape = (gain_count(kind, p), n, 2 * n)
    if F.shape != shape:
        raise InputError(f"{caller}: {kind} design needs F of shape {shape}, got {F.shape} "
                         f"({kind} gains over p = {p} parameters)")
    if not np.all(np.isfinite(F)):
        raise InputError(f"{caller}: design.F has non-finite values")
    inertia = getattr(design, "inertia", "ignore")
    if inertia not in INERTIAS:
        raise InputError(f"{caller}: design.inertia must be one of {', '.join(map(repr, INERTIAS))}, "
                         f"got {inertia!r}")
    if model.feeds not in feeds:
        raise InputError(f"{caller}: this design's θ is read from "
                         f"{'M(q)⁻¹N1, M(q)⁻¹N2 (the acceleration law)' if model.feeds == 'MinvN' else 'N1, N2'}, "
                         f"which {caller} does not compute yet; run it with a {feeds[0]!r}-fed design")
    if (inertia == "scheduled") != (model.feeds == "MinvN"):
        raise InputError(f"{caller}: design.inertia {inertia!r} does not match its model, whose θ is read "
                         f"from {'M(q)⁻¹N1, M(q)⁻¹N2' if model.feeds == 'MinvN' else 'N1, N2'}; "
                         "the design file is corrupt")
    top = np.hstack([np.zeros((n, n)), np.eye(n)])
    if not (np.array_equal(model.A_const[:n], top) and not np.any(model.G[:, :n])):
        raise InputError(f"{caller}: the design's model A(θ) must have the upper block [0 I] "
                         "(shared/DESIGN.md §4); the design file is corrupt")
    domain = design.domain
    if not isinstance(domain, Domain) or domain.n != n:
        raise InputError(f"{caller}: design.domain must be a ctpdc Domain over n = {n} joints")
    mass = getattr(design, "mass_model", None) if inertia == "descriptor" else None
    if mass is not None and not isinstance(mass, (MassPolytope, MassBall)):
        raise InputError(f"{caller}: design.mass_model must be a MassPolytope or a MassBall, "
                         f"got {type(mass).__name__}")
    if mass is not None and mass.n != n:
        raise InputError(f"{caller}: design.mass_model is over n = {mass.n} joints, the design over {n}")
    F.setflags(write=False)
    P.setflags(write=False)
    return ControllerSpec(n=n, p=p, P=P, alpha=alpha, gain_kind=kind, F=F, model=model, mass_model=mass,
                          domain=domain, inertia=inertia, scheduler=Scheduler.of(model, kind, F))
