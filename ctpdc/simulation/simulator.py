"""Closed-loop simulation: a plant on Pinocchio's ABA, a controller at its own rate (ZOH).

The plant M(q) q̈ + N(q, v) + f_c ⊙ sign(v) = τ (``robot_plant.forward_dynamics``:
armature, viscous damping and Coulomb friction included) is integrated with
fixed-step RK4 of step ``dt``; the controller runs every
1/``control_rate`` s on the (optionally noisy) measured [q; v] and its torque is held
constant in between (zero-order hold). 1/control_rate must be a whole multiple of dt.
Model mismatch: pass a plant that differs from the controller's robot, e.g.
``robot.with_inertia_scale(1.2)``.

A controller that states the control rate it was designed for (``controller.rate`` [Hz], e.g. a
:class:`~ctpdc.control.PDCComputedTorque` of a design made with ``rate=``) and is run slower
gets a :class:`SlowRateWarning` (a warning, and the message in ``SimulationLog.warnings``):
the design's certificate at its rate does not cover the slower loop.

The log holds one row per control instant t_k = k / control_rate, k = 0..K−1:
the true state at t_k, the references, the measured state, the torque applied on
[t_k, t_{k+1}), u, θ (and vertex weights), V(ē) = ēᵀPē of the true error when the
controller has a P, and the out-of-domain flag.
"""

from __future__ import annotations

import math
import numbers
import sys
import time
import warnings
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from ..errors import InputError, SimulationError

__all__ = ["SimulationLog", "simulate", "SlowRateWarning", "rate_warning"]

#: A run stops with SimulationError when ‖[q; v]‖₂ exceeds this (or is not finite).
DIVERGENCE_BOUND = 1e4


class SlowRateWarning(UserWarning):
    """A controller run slower than the control rate its design was made for."""


def rate_warning(design_rate, control_rate: float, what: str = "the controller") -> str | None:
    """The warning text when ``control_rate`` [Hz] is below ``design_rate`` [Hz] (None: no rate), else None."""
    if design_rate is None or not control_rate < float(design_rate) * (1.0 - 1e-9):
        return None
    return (f"{what} runs at {control_rate:g} Hz, slower than the {float(design_rate):g} Hz its design was made "
            f"for: the certificate at that rate (|λ|·T, the held loop) does not cover this run; run it at "
            f"{float(design_rate):g} Hz or make a design for {control_rate:g} Hz (rate = {control_rate:g})")


@dataclass(frozen=True, eq=False)
class SimulationLog:
    """What a closed-loop run did. Arrays have K rows (control instants); n joints.

    t (K,) [s]; q, v, q_d, v_d, a_d (K, n): true state and references;
    q_meas, v_meas (K, n): what the controller saw; tau (K, n): torque applied (after
    saturation) on [t_k, t_k + 1/control_rate); tau_cmd (K, n): before saturation;
    u (K, n); theta (K, p) or None; weights (K, 2^p) or None (vertex designs with
    2^p ≤ 1024); V (K,) or None; out_of_domain (K,) bool.
    completed: False if the run was stopped (``message`` says why);
    wall_time [s]: time spent in the loop; warnings: messages about the run (e.g. a
    :class:`SlowRateWarning`'s).
    """

    t: np.ndarray
    q: np.ndarray
    v: np.ndarray
    q_d: np.ndarray
    v_d: np.ndarray
    a_d: np.ndarray
    q_meas: np.ndarray
    v_meas: np.ndarray
    tau: np.ndarray
    tau_cmd: np.ndarray
    u: np.ndarray
    theta: np.ndarray | None
    weights: np.ndarray | None
    V: np.ndarray | None
    out_of_domain: np.ndarray
    controller: str
    control_rate: float
    dt: float
    noise: str
    plant: str
    completed: bool
    message: str
    wall_time: float
    warnings: tuple = ()

    @property
    def e(self) -> np.ndarray:
        """Position error q_d − q, (K, n)."""
        return self.q_d - self.q

    @property
    def edot(self) -> np.ndarray:
        """Velocity error v_d − v, (K, n)."""
        return self.v_d - self.v

    @property
    def real_time_factor(self) -> float:
        """Simulated seconds per wall-clock second."""
        return float(self.t[-1] - self.t[0]) / self.wall_time if self.wall_time > 0 and len(self.t) > 1 else math.nan

    def __len__(self) -> int:
        return self.t.shape[0]


def _vec(x, n, what):
    a = np.array(x, dtype=float).reshape(-1)
    if a.shape != (n,):
        raise InputError(f"simulate: {what} must have {n} values, got {a.shape[0]}")
    if not np.all(np.isfinite(a)):
        raise InputError(f"simulate: {what} must be finite, got {a.tolist()}")
    return a


def _saturation_limits(saturation, robot, n):
    if saturation is None:
        return None
    if isinstance(saturation, str):
        if saturation not in ("effort", "effort_limits"):
            raise InputError(f"simulate: saturation must be None, 'effort' or per-joint limits, got {saturation!r}")
        lim = np.array(robot.effort_limit, dtype=float)
    else:
        lim = np.broadcast_to(np.asarray(saturation, dtype=float), (n,)).copy()
    if not np.all(lim > 0):
        raise InputError(f"simulate: torque limits must be positive, got {lim.tolist()}")
    return lim


def simulate(robot_plant, controller, trajectory, *, t_final: float, dt: float = 1e-3,
             control_rate: float = 1000.0, q0=None, v0=None, noise=None, saturation=None,
             seed: int = 0, progress: bool = False, divergence_bound: float = DIVERGENCE_BOUND) -> SimulationLog:
    """Simulate ``controller`` tracking ``trajectory`` on ``robot_plant`` for ``t_final`` s.

    Parameters
    ----------
    robot_plant : Robot      the simulated arm (may differ from the controller's model)
    controller : Controller  ComputedTorque, PDCComputedTorque, or any object with the same interface
    trajectory : Trajectory  gives q_d, v_d, a_d
    t_final : float [s]; dt : plant RK4 step [s]; control_rate : controller rate [Hz]
    q0, v0 : (n,) initial state (default: the trajectory's at t = 0)
    noise : a Noise model (PaperNoise, GaussianNoise, UniformNoise) or None
    saturation : None, "effort" (alias "effort_limits": the plant's effort limits) or limits
        (n,) / scalar [N·m|N]
    seed : seeds the noise
    progress : show a progress bar (only on a terminal)
    divergence_bound : stop when ‖[q; v]‖₂ exceeds it

    Raises SimulationError (its ``.log`` keeps the rows that ran) on a non-finite or
    diverging state or torque.
    """
    n = robot_plant.n
    if controller.n != n:
        raise InputError(f"simulate: controller is for n = {controller.n} joints, plant has {n}")
    if trajectory.n != n:
        raise InputError(f"simulate: trajectory has n = {trajectory.n} joints, plant has {n}")
    for val, what in ((t_final, "t_final"), (dt, "dt"), (control_rate, "control_rate")):
        if isinstance(val, bool) or not (isinstance(val, numbers.Real) and math.isfinite(val) and val > 0):
            raise InputError(f"simulate: {what} must be a positive number, got {val!r}")
    slow = rate_warning(getattr(controller, "rate", None), float(control_rate), str(controller.name))
    if slow is not None:
        warnings.warn(slow, SlowRateWarning, stacklevel=2)
    Tc = 1.0 / control_rate
    sub = int(round(Tc / dt))
    if sub < 1 or abs(sub * dt - Tc) > 1e-9 * Tc:
        raise InputError(f"simulate: the control period 1/control_rate = {Tc:g} s must be a whole multiple "
                         f"of dt = {dt:g} s (e.g. dt = {Tc:g} or {Tc / 2:g})")
    h = Tc / sub
    K = int(math.floor(t_final * control_rate + 1e-9)) + 1
    t = np.arange(K) * Tc
    qd_all, vd_all, ad_all = (np.ascontiguousarray(a) for a in trajectory.evaluate(t))
    q = qd_all[0].copy() if q0 is None else _vec(q0, n, "q0")
    v = vd_all[0].copy() if v0 is None else _vec(v0, n, "v0")
    if noise is not None:
        if not hasattr(noise, "sample"):
            raise InputError(f"simulate: noise must be a Noise model (PaperNoise, GaussianNoise, ...), got {noise!r}")
        rng = np.random.default_rng(seed)
        dq_all, dv_all = noise.sample(t, n, rng)
    lim = _saturation_limits(saturation, robot_plant, n)

    # preallocated log: true state XL, measured XM (only with noise), torques, u, θ, weights
    XL = np.zeros((K, 2 * n))
    XM = np.zeros((K, 2 * n)) if noise is not None else XL
    DX = np.concatenate([dq_all, dv_all], axis=1) if noise is not None else None
    TAU, U = np.zeros((K, n)), np.zeros((K, n))
    TAUC = np.zeros((K, n)) if lim is not None else TAU
    p = int(getattr(controller, "n_theta", 0) or 0)
    nw = int(getattr(controller, "n_weights", 0) or 0)
    TH = np.zeros((K, p)) if p else None
    W = np.zeros((K, nw)) if 0 < nw <= 1024 else None
    OOD = np.zeros(K, dtype=bool)
    fast_theta = TH is not None and hasattr(controller, "last_schedule") and hasattr(controller, "schedule_scale")

    # RK4 work space: stages K4 (4, 2n) of ẋ = [v; q̈], stage states Y (2n)
    pmodel, pdata = robot_plant.model, robot_plant.model.createData()
    damping = np.array(robot_plant.damping, dtype=float)
    coulomb = np.array(robot_plant.coulomb_friction, dtype=float)  # f_c ⊙ sign(v), not in N
    has_coulomb = bool(np.any(coulomb != 0))
    has_damping = bool(np.any(damping != 0)) or has_coulomb
    aba = pin.aba
    K4 = np.zeros((4, 2 * n))
    x = np.concatenate([q, v])
    xq, xv = x[:n], x[n:]
    Y = np.zeros(2 * n)
    yq, yv = Y[:n], Y[n:]
    coef = np.array([1.0, 2.0, 2.0, 1.0]) * (h / 6.0)
    incr = np.zeros(2 * n)
    teff = np.zeros(n)
    half = 0.5 * h
    torque = controller.torque
    bound2 = float(divergence_bound) ** 2
    message, completed, k_done = "", True, K
    tau = np.zeros(n)

    show = progress and sys.stderr.isatty()
    bar = None
    if show:
        from rich.progress import Progress
        bar = Progress(transient=True)
        bar.start()
        task = bar.add_task(f"simulating {controller.name}", total=K)
        tick = max(1, K // 100)
    # row views made once (cheaper than slicing inside the loop)
    rows = list(zip(XL, XM, XM[:, :n], XM[:, n:], qd_all, vd_all, ad_all, TAU, U))
    rows_th = list(TH) if TH is not None else None
    rows_w = list(W) if W is not None else None
    t0 = time.perf_counter()
    try:
        for k in range(K):
            xl, xm, qm, vm, qdk, vdk, adk, tau, uk = rows[k]
            xl[:] = x
            if DX is not None:
                np.add(x, DX[k], out=xm)
            tc = torque(qm, vm, qdk, vdk, adk)
            if lim is not None:
                TAUC[k] = tc
                np.clip(tc, -lim, lim, out=tau)
            else:
                tau[:] = tc
            uk[:] = controller.last_u
            if rows_th is not None:
                rows_th[k][:] = controller.last_schedule if fast_theta else controller.last_theta
            if rows_w is not None:
                rows_w[k][:] = controller.last_weights
            OOD[k] = controller.out_of_domain
            if k == K - 1:
                break
            if has_damping:        # ABA on τ − D v − f_c ⊙ sign(v) (viscous and Coulomb friction)
                def acc(sq, sv, out):
                    np.multiply(damping, sv, out=teff)
                    if has_coulomb:
                        np.add(teff, coulomb * np.sign(sv), out=teff)
                    np.subtract(tau, teff, out=teff)
                    out[:] = aba(pmodel, pdata, sq, sv, teff)
            for _ in range(sub):   # RK4 with τ held
                K0, K1, K2, K3 = K4
                K0[:n] = xv
                if has_damping:
                    acc(xq, xv, K0[n:])
                else:
                    K0[n:] = aba(pmodel, pdata, xq, xv, tau)
                np.multiply(K0, half, out=Y)
                np.add(Y, x, out=Y)
                K1[:n] = yv
                if has_damping:
                    acc(yq, yv, K1[n:])
                else:
                    K1[n:] = aba(pmodel, pdata, yq, yv, tau)
                np.multiply(K1, half, out=Y)
                np.add(Y, x, out=Y)
                K2[:n] = yv
                if has_damping:
                    acc(yq, yv, K2[n:])
                else:
                    K2[n:] = aba(pmodel, pdata, yq, yv, tau)
                np.multiply(K2, h, out=Y)
                np.add(Y, x, out=Y)
                K3[:n] = yv
                if has_damping:
                    acc(yq, yv, K3[n:])
                else:
                    K3[n:] = aba(pmodel, pdata, yq, yv, tau)
                np.dot(coef, K4, out=incr)
                np.add(x, incr, out=x)
            if not np.dot(x, x) < bound2:
                big = float(np.sqrt(np.dot(x, x)))
                if not np.all(np.isfinite(tau)):
                    what = f"non-finite torque {tau.tolist()} from the controller"
                elif not math.isfinite(big):
                    what = "the state is not finite"
                else:
                    what = f"‖[q; v]‖ = {big:.3g} beyond the divergence bound {divergence_bound:g}"
                message = (f"diverged at t = {t[k + 1]:.6g} s ({controller.name}): {what}; the closed loop "
                           "is unstable at this gain or control rate")
                completed, k_done = False, k + 1
                break
            if bar is not None and k % tick == 0:
                bar.update(task, completed=k)
    finally:
        if bar is not None:
            bar.stop()
    wall = time.perf_counter() - t0
    Q, Vv = XL[:, :n], XL[:, n:]
    if fast_theta:                     # r → θ = lower + span · r
        lo_th, span_th = controller.schedule_scale
        TH[:k_done] = lo_th + span_th * TH[:k_done]
    QM, VM = XM[:, :n], XM[:, n:]

    sl = slice(0, k_done)
    Vlyap = None
    Pm = getattr(controller, "P", None)
    if Pm is not None:
        E = np.concatenate([qd_all[sl] - Q[sl], vd_all[sl] - Vv[sl]], axis=1)
        Vlyap = np.einsum("ki,ij,kj->k", E, Pm, E)
    log = SimulationLog(
        t=t[sl], q=Q[sl], v=Vv[sl], q_d=qd_all[sl], v_d=vd_all[sl], a_d=ad_all[sl],
        q_meas=QM[sl], v_meas=VM[sl], tau=TAU[sl], tau_cmd=TAUC[sl], u=U[sl],
        theta=None if TH is None else TH[sl], weights=None if W is None else W[sl], V=Vlyap,
        out_of_domain=OOD[sl], controller=str(controller.name), control_rate=float(control_rate),
        dt=float(h), noise="none" if noise is None else noise.describe(), plant=repr(robot_plant),
        completed=completed, message=message, wall_time=wall, warnings=() if slow is None else (slow,))
    if not completed:
        raise SimulationError(f"simulation stopped: {message}", log)
    return log
