"""The proposed computed-torque law with a PDC outer loop (paper eqs 6, 15).

    τ = M(q) a_d − u + N(q_d, v_d),   u = F(θ) ē,   ē = [q_d − q; v_d − v]

which gives the error dynamics M(q) ë = u − (N(q_d, v_d) − N(q, v)) (DESIGN §3).
θ are the scheduling parameters of the design's convex model, computed from the exact
factorization N(x_d) − N(x) = N1 e + N2 ė at the current (q, v, q_d, v_d):
θ = L z + c with z the scheduled entries of −N1, −N2.

Gains (``design.gain_kind``):
- ``"vertex"``: F (2^p, n, 2n), F(θ) = Σ_j w_j(θ) F_j with the tensor-product weights of
  ``design.model.weights`` (index j = Σ_k bit_k 2^k);
- ``"affine"``: F (p+1, n, 2n), F(θ) = F[0] + Σ_k θ_k F[k+1].

The factorization in the loop uses a fixed Gauss–Legendre node count chosen once at
construction by the dynamics core's rule (:func:`ctpdc.dynamics.choose_nodes`, m against
2m nodes on random states of the design's domain) so that θ is accurate to ``node_tol``
(relative to each parameter's span); its Pinocchio calls are the core's
:class:`~ctpdc.dynamics.FixedRule`. This module owns the law, the θ map, the memberships
and the gain arithmetic of a step. Outside the domain the
memberships are clipped to [0, 1] (the gain stays in the convex hull of the vertex gains)
and ``out_of_domain`` is set.
"""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin

from .. import dynamics
from ..errors import InputError
from .computed_torque import Controller

__all__ = ["PDCComputedTorque", "choose_nodes", "NODE_CANDIDATES", "StandInDesign", "cancelling_design"]

#: Node counts tried by :func:`choose_nodes`, in order (the core's ladder).
NODE_CANDIDATES = dynamics.NODE_LADDER


def _theta_map(model, n, damping):
    """(T, c) with θ = T @ [vec(∂N/∂q-average); vec(∂N/∂v-average)] + c (damping folded into c)."""
    p = model.p
    n2 = n * n
    Lfull = np.zeros((p, 2 * n2))
    ent = np.asarray(model.entries, dtype=int)
    for col, (m, i, j) in enumerate(ent):
        Lfull[:, m * n2 + i * n + j] -= model.L[:, col]   # z = −N{m}[i, j]
    c = np.array(model.c, dtype=float)
    if np.any(damping != 0):
        vecD = np.zeros(2 * n2)
        vecD[n2:] = np.diag(damping).ravel()
        c = c + Lfull @ vecD
    return Lfull, c


def choose_nodes(robot, model, domain, *, tol: float = 1e-9, samples: int = 200,
                 seed: int = 0) -> dynamics.NodeChoice:
    """The dynamics core's node count (:func:`ctpdc.dynamics.choose_nodes`) for θ accuracy: the
    smallest m of :data:`NODE_CANDIDATES` with max_k |θ_m − θ_2m|_k / (upper_k − lower_k) ≤ ``tol``
    over ``samples`` random states of ``domain`` (seeded by ``seed``; without the extreme
    segments verify adds for its certificate, so a controller keeps the count it had).
    Returns ``(nodes, worst_error)``; raises InputError if even the largest candidate misses ``tol``.
    """
    Lfull, _ = _theta_map(model, robot.n, np.zeros(robot.n))
    span = np.asarray(model.upper, float) - np.asarray(model.lower, float)
    return dynamics.choose_nodes(robot, domain, tol=tol, pilot=samples, seed=seed,
                                 measure=Lfull / span[:, None], extremes=False, what="PDCComputedTorque")


class PDCComputedTorque(Controller):
    """The proposed law τ = M(q) a_d − F(θ) ē + N(q_d, v_d) for a design.

    Parameters
    ----------
    robot : Robot            the controller's model (the design's robot)
    design : object with ``gain_kind`` ("vertex"|"affine"), ``F`` (see module doc),
        ``model`` (ConvexModel), ``P`` (2n, 2n) and ``domain`` (Domain)
    nodes : fixed quadrature node count; None chooses it with :func:`choose_nodes`
    node_tol, node_samples, seed : options of :func:`choose_nodes`

    Attributes after construction: ``nodes``, ``node_error`` (worst relative θ error
    measured, NaN if ``nodes`` was given). After each :meth:`torque` call: ``last_u``,
    ``last_theta`` (p,), ``last_weights`` (2^p,) for vertex designs (None for affine),
    ``out_of_domain`` (θ outside the model's box or the state outside ``design.domain``).
    """

    name = "proposed PDC-CT"

    def __init__(self, robot, design, *, nodes: int | None = None, node_tol: float = 1e-9,
                 node_samples: int = 200, seed: int = 0):
        super().__init__(robot)
        n = self.n
        for attr in ("gain_kind", "F", "model", "P", "domain"):
            if not hasattr(design, attr):
                raise InputError(f"PDCComputedTorque: design has no attribute {attr!r} "
                                 "(expected a ctpdc Design: gain_kind, F, model, P, domain)")
        model = design.model
        if model.n != n:
            raise InputError(f"PDCComputedTorque: design is for n = {model.n} joints, robot has {n}")
        kind = design.gain_kind
        p = model.p
        F = np.asarray(design.F, dtype=float)
        if kind == "vertex":
            want = (2 ** p, n, 2 * n)
        elif kind == "affine":
            want = (p + 1, n, 2 * n)
        else:
            raise InputError(f"PDCComputedTorque: design.gain_kind must be 'vertex' or 'affine', got {kind!r}")
        if F.shape != want:
            raise InputError(f"PDCComputedTorque: {kind} design needs F of shape {want}, got {F.shape}")
        if not np.all(np.isfinite(F)):
            raise InputError("PDCComputedTorque: design.F has non-finite values")
        P = np.asarray(design.P, dtype=float)
        if P.shape != (2 * n, 2 * n):
            raise InputError(f"PDCComputedTorque: design.P must be ({2 * n}, {2 * n}), got {P.shape}")
        self.design = design
        self.gain_kind = kind
        self.P = P
        self.domain = design.domain
        self.convex_model = model
        self.n_theta = p
        self.n_weights = 2 ** p if kind == "vertex" else 0

        if nodes is None:
            nodes, err = choose_nodes(robot, model, design.domain, tol=node_tol, samples=node_samples, seed=seed)
        else:
            if int(nodes) != nodes or not 1 <= nodes <= 512:
                raise InputError(f"PDCComputedTorque: nodes must be an integer in [1, 512], got {nodes}")
            nodes, err = int(nodes), math.nan
        self.nodes = m = nodes
        self.node_error = err

        # -- preallocated work space for the hot loop --------------------------
        # stack: the 2m node derivative matrices; NN = W2 · stack = [vec N1; vec N2] (no damping).
        # flat = [vec NN (2n²) | X (5n: q, v, q_d, v_d, a_d) | 1]; one product R = T · flat gives
        # r = (θ − lower)/span (p), 1 − r (p) and the state's normalized box (and tube)
        # coordinates: all in [0, 1] inside the domain.
        rule = self._rule = dynamics.dynamics_of(robot).fixed_rule(m)
        w = rule.w
        n2 = n * n
        ns = 2 * n2
        nst = 2 * m * n2
        # buffer = [stack (2m n²) | flat]; small robots fold W2 into T and multiply the whole buffer
        self._buf = np.zeros(nst + ns + 5 * n + 1)
        self._stack2 = self._buf[:nst].reshape(2 * m, n2)
        W2 = np.zeros((2, 2 * m))
        W2[0, :m] = w
        W2[1, m:] = w
        self._W2 = W2
        self._flat = self._buf[nst:]
        self._flat[-1] = 1.0
        self._NN = self._flat[:ns].reshape(2, n2)
        self._X = self._flat[ns:ns + 5 * n].reshape(5, n)
        self._Xflat = self._X.reshape(-1)
        self._rows = tuple(self._X[i] for i in range(5))
        self._X4 = self._X[:4].reshape(2, 2 * n)   # the segment [[q, v], [q_d, v_d]] the rule reads
        self._ebar = rule.delta                      # [q_d − q; v_d − v] (2n,), after each run
        # the rule writes the 2m node records (dtau_dq blocks k, dtau_dv blocks m + k), in
        # Pinocchio's storage order, straight into the stack
        self._bstack = memoryview(self._buf).cast("B")[:8 * nst]
        tq = rule.transposed
        Lfull, c = _theta_map(model, n, self._damping)
        lo = np.array(model.lower, dtype=float)
        span = np.array(model.upper, dtype=float) - lo
        Tr = np.concatenate([Lfull, np.zeros((p, 5 * n)), (c - lo)[:, None]], axis=1) / span[:, None]
        Tr1 = -Tr
        Tr1[:, -1] += 1.0                            # rows giving 1 − r
        rows = [Tr, Tr1]
        lo4, hi4, tube = _domain_boxes(design.domain, n)
        Ts = np.zeros((4 * n, ns + 5 * n + 1))
        for i in range(4 * n):                       # (x_i − lo_i)/(hi_i − lo_i)
            width = hi4.ravel()[i] - lo4.ravel()[i]
            Ts[i, ns + i] = 1.0 / width
            Ts[i, -1] = -lo4.ravel()[i] / width
        rows.append(Ts)
        if tube is not None:                         # (ē_i + emax_i)/(2 emax_i), ē = x_d − x
            Tt = np.zeros((2 * n, ns + 5 * n + 1))
            for i in range(2 * n):
                Tt[i, ns + 2 * n + i] = 1.0 / (2 * tube[i])
                Tt[i, ns + i] = -1.0 / (2 * tube[i])
                Tt[i, -1] = 0.5
            rows.append(Tt)
        for Tk in list(rows[2:]):                    # 1 − (state coordinate): inside ⟺ min(R) ≥ 0
            Tk1 = -Tk
            Tk1[:, -1] += 1.0
            rows.append(Tk1)
        T = np.concatenate(rows, axis=0)
        if tq:  # stack blocks hold each matrix transposed (column-major storage): permute T's columns
            perm = np.arange(n2).reshape(n, n).T.ravel()
            T[:, :ns] = T[:, :ns].reshape(-1, 2, n2)[:, :, perm].reshape(-1, ns)
        self._fused = T.shape[0] * (nst + T.shape[1]) <= 40000
        if self._fused:   # T_f[:, node part] = T[:, NN part] ∘ (W2 ⊗ I), acting on the whole buffer
            Tf = np.einsum("rac,ak->rkc", T[:, :ns].reshape(-1, 2, n2), W2).reshape(T.shape[0], nst)
            Tn = T.copy()
            Tn[:, :ns] = 0.0
            self._T = np.concatenate([Tf, Tn], axis=1)
        else:
            self._T = T
        self._R = np.zeros(self._T.shape[0])
        self._r = self._R[:p]
        self._r1 = self._R[p:2 * p]
        self._mem = self._R[:2 * p]                  # memberships [w₁ (= r), w₀ (= 1 − r)] inside the box
        self._lo, self._span = lo, span
        self._r_raw = np.zeros(p)
        self._last_r = self._r
        self._Fout = np.zeros((n, 2 * n))
        if kind == "vertex":
            from ..embedding.convex import vertex_bits
            # log w_j = Σ_k log mu[bit_k(j), k]: one matrix product over log memberships
            bits = vertex_bits(p).astype(float)
            self._Blog = np.concatenate([bits, 1.0 - bits], axis=1)   # (2^p, 2p) on [r, 1 − r]
            self._logmu = np.zeros(2 * p)
            self._w = np.zeros(2 ** p)
            self._Fflat = F.reshape(2 ** p, 2 * n2).copy()
            self._coef = None
        else:
            # F(θ) = F0 + Σ θ_k F_k = (F0 + Σ lo_k F_k) + Σ r_k span_k F_k
            G = F.reshape(p + 1, 2 * n2)
            Fr = np.empty_like(G)
            Fr[0] = G[0] + lo @ G[1:]
            Fr[1:] = span[:, None] * G[1:]
            self._Fflat = Fr
            self._coef = np.ones(p + 1)
            self._w = None
        self._Ma = np.zeros(n)
        # crba in this Pinocchio fills the full matrix; symmetrize only if it does not
        M = pin.crba(robot.model, self.data, 0.5 * (robot.q_lower + robot.q_upper) + 0.1)
        self._sym = not np.allclose(np.tril(M, -1), np.triu(M, 1).T)

    @property
    def last_theta(self):
        """θ (p,) of the last call (unclipped)."""
        return self._lo + self._span * self._last_r

    # -- scheduling ---------------------------------------------------------
    def _schedule(self):
        """r = (θ − lower)/span at the buffered state; returns True if outside the domain."""
        self._rule.run(self._X4, self._bstack)
        if self._fused:
            R = np.dot(self._T, self._buf, out=self._R)
        else:
            np.dot(self._W2, self._stack2, out=self._NN)
            R = np.dot(self._T, self._flat, out=self._R)
        if min(R.tolist()) > 0.0:                    # strictly inside: no clipping
            self._last_r = self._r
            return False
        r = self._r
        out = bool(R.min() < 0.0)
        self._r_raw[:] = r
        self._last_r = self._r_raw
        np.clip(r, 0.0, 1.0, out=r)
        np.subtract(1.0, r, out=self._r1)
        if self.gain_kind == "vertex":               # log of a zero membership: floor it
            np.maximum(self._mem, 1e-300, out=self._mem)
        return out

    def _gain(self):
        """F(θ) (n, 2n) from the scheduled (clipped) memberships."""
        if self.gain_kind == "vertex":
            lm = np.log(self._mem, out=self._logmu)
            w = np.dot(self._Blog, lm, out=self._w)
            np.exp(w, out=w)
            np.dot(w, self._Fflat, out=self._Fout.reshape(-1))
            self.last_weights = w
        else:
            self._coef[1:] = self._r
            np.dot(self._coef, self._Fflat, out=self._Fout.reshape(-1))
        return self._Fout

    @property
    def last_schedule(self) -> np.ndarray:
        """Normalized parameters r = (θ − lower)/(upper − lower) of the last call (unclipped), (p,)."""
        return self._last_r

    @property
    def schedule_scale(self):
        """(lower, span): θ = lower + span · r."""
        return self._lo, self._span

    def gain(self, q, v, q_d, v_d) -> np.ndarray:
        """F(θ(q, v, q_d, v_d)), shape (n, 2n): u = F ē. Returns a copy."""
        self._load(q, v, q_d, v_d, self._zero)
        self._schedule()
        return self._gain().copy()

    def torque(self, q, v, q_d, v_d, a_d) -> np.ndarray:
        """τ = M(q) a_d − F(θ) ē + N(q_d, v_d), shape (n,) [N·m|N]."""
        q, v, q_d, v_d, a_d = self._load(q, v, q_d, v_d, a_d)
        out = self._schedule()
        F = self._gain()
        self.out_of_domain = out
        u = np.dot(F, self._ebar, out=self.last_u)
        M = pin.crba(self.model, self.data, q)
        if self._sym:
            M = np.triu(M) + np.triu(M, 1).T
        Ma = np.dot(M, a_d, out=self._Ma)
        tau = pin.rnea(self.model, self.data, q_d, v_d, self._zero)  # N(q_d, v_d) without damping
        np.add(tau, Ma, out=self._tau)
        np.subtract(self._tau, u, out=self._tau)
        if self._has_damping:
            self._tau += self._damping * v_d
        return self._tau


def _domain_boxes(domain, n):
    """Bounds of (q, v, q_d, v_d) as (4, n) arrays, and the tube's error bound (2n,) or None."""
    if domain.is_tube:
        ql, qh, vl, vh = domain.state_box()
        lo = np.stack([ql, vl, domain.qd_lower, domain.vd_lower])
        hi = np.stack([qh, vh, domain.qd_upper, domain.vd_upper])
        return lo, hi, np.concatenate([domain.e_max, domain.edot_max])
    lo = np.stack([domain.q_lower, domain.v_lower, domain.q_lower, domain.v_lower])
    hi = np.stack([domain.q_upper, domain.v_upper, domain.q_upper, domain.v_upper])
    return lo.astype(float), hi.astype(float), None


class StandInDesign:
    """A PDC design that cancels the scheduled nonlinearity (no LMI; for tests, benchmarks, fallbacks).

    Gains F(θ) = F_lin − [A(θ)]_{bottom rows}, so that A(θ) + B F(θ) = A0 + B F_lin for every
    θ inside the model's box: the error system becomes M(q) ë = F_lin ē. Attributes follow
    the design contract: ``gain_kind``, ``F``, ``model``, ``P`` (solution of the Lyapunov
    equation of A0 + B F_lin, a certificate of the nominal ë = F_lin ē only), ``domain``,
    and ``F_lin``, ``note``.
    """

    def __init__(self, gain_kind, F, model, P, domain, F_lin):
        self.gain_kind = gain_kind
        self.F = F
        self.model = model
        self.P = P
        self.domain = domain
        self.F_lin = F_lin
        self.note = ("stand-in design (exact cancellation of the scheduled entries, no LMI, "
                     "no certificate with M(q)^-1)")


def cancelling_design(robot, domain, F_lin, *, kind: str = "affine", margin: float = 0.1,
                      samples: int = 4000, seed: int = 0) -> StandInDesign:
    """Build a :class:`StandInDesign` for ``robot`` over ``domain`` (a Domain).

    The convex model schedules every entry of −N1, −N2 that varies over the domain's
    state box (ranges of ∂N/∂q, ∂N/∂v sampled at ``samples`` seeded states, widened by
    ``margin`` × span on each side). ``F_lin`` (n, 2n) with A0 + B F_lin Hurwitz;
    ``kind`` "affine" or "vertex" (vertex needs p ≤ 12 here).
    """
    from scipy.linalg import solve_continuous_lyapunov

    from ..embedding.convex import ConvexModel
    from .computed_torque import _check_gain, error_system

    n = robot.n
    F_lin = _check_gain(F_lin, n, "F_lin")
    A0, B = error_system(n)
    if not np.all(np.linalg.eigvals(A0 + B @ F_lin).real < 0):
        raise InputError("cancelling_design: A0 + B F_lin must be Hurwitz")
    rng = np.random.default_rng(seed)
    ql, qh, vl, vh = domain.state_box()
    Q = rng.uniform(ql, qh, (samples, n))
    V = rng.uniform(vl, vh, (samples, n))
    J = np.empty((samples, 2, n, n))
    for k in range(samples):
        J[k, 0], J[k, 1] = robot.nonlinear_effects_derivatives(Q[k], V[k])
    Z = -J                                   # entries of −N1, −N2
    zmin, zmax = Z.min(0), Z.max(0)
    scale = 1.0 + np.abs(Z).max()
    varies = (zmax - zmin) > 1e-9 * scale
    entries = np.argwhere(varies)            # (p, 3): matrix, row, col
    span = zmax - zmin
    lo = (zmin - margin * span)[varies]
    hi = (zmax + margin * span)[varies]
    const = np.where(varies, 0.0, Z[0])
    model = ConvexModel.from_entries(n, entries, lo, hi, constants=const)
    p = model.p
    # bottom rows of A(θ) = A_c + Σ θ_k G_k are affine in θ
    Abot_c = model.A_const[n:]
    Gbot = model.G[:, n:]
    if kind == "affine":
        F = np.concatenate([(F_lin - Abot_c)[None], -Gbot], axis=0)
    elif kind == "vertex":
        if p > 12:
            raise InputError(f"cancelling_design: vertex form with p = {p} parameters is too large here; "
                             "use kind='affine'")
        th = model.vertex_parameters()
        F = F_lin[None] - (Abot_c[None] + np.tensordot(th, Gbot, axes=1))
    else:
        raise InputError(f"cancelling_design: kind must be 'affine' or 'vertex', got {kind!r}")
    Acl = A0 + B @ F_lin
    P = solve_continuous_lyapunov(Acl.T, -np.eye(2 * n))
    P = 0.5 * (P + P.T)
    return StandInDesign(kind, F, model, P, domain, F_lin)
