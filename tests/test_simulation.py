"""Trajectories, noise, the closed-loop simulator, metrics, plots and the demo."""

import math

import numpy as np
import pytest

import ctpdc
from ctpdc.control import ComputedTorque, PDCComputedTorque, cancelling_design, paper_classical_gain
from ctpdc.embedding import Domain
from ctpdc.errors import InputError, SimulationError
from ctpdc.simulation import (GaussianNoise, PaperNoise, QuinticTrajectory, SineTrajectory, UniformNoise,
                              paper_trajectory, simulate, tracking_metrics)
from ctpdc.simulation.demo import rr_closed_form, zoh_reference_error
from ctpdc.simulation.metrics import settling_time

Q0, V0 = np.array([1.0, 1.0]), np.array([4.0, 4.0])


# -- trajectories ------------------------------------------------------------------
def test_paper_trajectory_matches_its_formula():
    t = np.linspace(0, 10, 501)
    q, v, a = paper_trajectory().evaluate(t)
    q1 = 2 / math.pi * np.sin(t) + 2 / (3 * math.pi) * np.sin(3 * t)
    q2 = 0.1 * np.sin(5 * t) - 0.3 * np.cos(6 * t + math.pi / 4)
    assert np.allclose(q[:, 0], q1, atol=1e-14) and np.allclose(q[:, 1], q2, atol=1e-14)
    v2 = 0.5 * np.cos(5 * t) + 1.8 * np.sin(6 * t + math.pi / 4)
    a2 = -2.5 * np.sin(5 * t) + 10.8 * np.cos(6 * t + math.pi / 4)
    assert np.allclose(v[:, 1], v2, atol=1e-13) and np.allclose(a[:, 1], a2, atol=1e-12)
    qs, vs, as_ = paper_trajectory().evaluate(1.3)          # scalar t gives (n,)
    assert qs.shape == (2,) and np.allclose(qs, q[65], atol=1e-14)


@pytest.mark.parametrize("traj", [
    SineTrajectory([0.1, -0.2, 0.3], [[0.5, 0.1], [0.2, 0.0], [1.0, 0.3]], [[1.0, 7.0], [2.0, 1.0], [0.5, 3.0]],
                   [[0.3, 0.0], [1.0, 0.0], [0.0, 2.0]]),
    QuinticTrajectory([[0.0, 1.0], [1.0, -0.5], [0.2, 0.2]], 1.5),
])
def test_trajectory_derivatives_by_finite_differences(traj):
    t = np.linspace(0.05, 2.9, 97)
    h = 1e-5
    q, v, a = traj.evaluate(t)
    qp, vp, _ = traj.evaluate(t + h)
    qm, vm, _ = traj.evaluate(t - h)
    assert np.allclose((qp - qm) / (2 * h), v, atol=1e-7)
    assert np.allclose((vp - vm) / (2 * h), a, atol=1e-6)


def test_quintic_hits_waypoints_at_rest_and_stays_in_limits(robots):
    W = np.array([[0.0, 1.0], [1.0, -0.5], [0.2, 0.2]])
    tr = QuinticTrajectory(W, 2.0)
    q, v, a = tr.evaluate(np.array([0.0, 2.0, 4.0, 5.0]))
    assert np.allclose(q[:3], W) and np.allclose(q[3], W[-1])
    assert np.allclose(v, 0) and np.allclose(a, 0)
    panda = robots["panda"]
    rt = QuinticTrajectory.random(panda, segments=4, segment_time=2.0, seed=3)
    rt.check_limits(panda, rt.duration)             # raises if q_d or v_d leave the limits
    with pytest.raises(InputError, match="outside its limits"):
        QuinticTrajectory(np.array([panda.q_lower - 0.1, panda.q_upper]), 100.0).check_limits(panda, 100.0)
    with pytest.raises(InputError):
        QuinticTrajectory([[0.0, 1.0]], 1.0)


# -- noise -------------------------------------------------------------------------
def test_paper_noise_follows_eq_18():
    t = np.arange(0, 8, 1e-3)
    nz = PaperNoise(start=4.0)
    dq, dv = nz.sample(t, 2, np.random.default_rng(0))
    off = t < 4.0
    assert np.all(dq[off] == 0) and np.all(dv[off] == 0)
    on = ~off
    assert np.abs(dq[on]).max() <= 0.05 and np.abs(dq[on]).max() > 0.049
    r3 = dv[on, 0] - np.sin(6 * np.pi * t[on])            # r for q̇1
    r4 = dv[on, 1] / 0.1 - np.sin(60 * np.pi * t[on])     # r for q̇2
    for r in (dq[on, 0] / 0.05, dq[on, 1] / 0.05, r3, r4):
        assert np.abs(r).max() <= 1 + 1e-12 and abs(r.mean()) < 0.05 and abs(r.var() - 1 / 3) < 0.02
    assert abs(np.corrcoef(dq[on, 0], dq[on, 1])[0, 1]) < 0.05        # independent channels
    dq2, _ = nz.sample(t, 2, np.random.default_rng(0))
    assert np.array_equal(dq, dq2)


def test_gaussian_and_uniform_noise():
    t = np.arange(0, 2, 1e-3)
    dq, dv = GaussianNoise(std_q=0.01, std_v=[0.1, 0.2], start=1.0).sample(t, 2, np.random.default_rng(1))
    assert np.all(dq[t < 1] == 0)
    assert abs(dv[t >= 1, 1].std() - 0.2) < 0.02 and abs(dq[t >= 1, 0].std() - 0.01) < 0.001
    dq, dv = UniformNoise(amp_q=0.02, amp_v=0.3).sample(t, 3, np.random.default_rng(1))
    assert np.abs(dq).max() <= 0.02 and np.abs(dv).max() <= 0.3 and dq.shape == (t.size, 3)
    with pytest.raises(InputError):
        GaussianNoise(std_q=-1.0).sample(t, 2, np.random.default_rng(0))


# -- simulator against an independent one --------------------------------------------
def test_simulator_matches_an_independent_closed_form_simulator(robots):
    """Pinocchio + RK4 + ZOH against closed-form RR dynamics + scipy DOP853 per hold interval."""
    from scipy.integrate import solve_ivp

    robot = robots["rr"]
    ct = ComputedTorque.paper(robot)
    traj = paper_trajectory()
    rate, T = 500.0, 1.0
    log = simulate(robot, ct, traj, t_final=T, dt=1 / rate / 4, control_rate=rate, q0=Q0, v0=V0)
    K = -paper_classical_gain()
    x = np.r_[Q0, V0]
    for k in range(int(T * rate)):
        t = k / rate
        assert np.allclose(log.q[k], x[:2], atol=1e-9) and np.allclose(log.v[k], x[2:], atol=1e-8)
        qd, vd, ad = traj.evaluate(t)
        M, N = rr_closed_form(x[:2], x[2:])
        tau = M @ (ad + K @ np.r_[qd - x[:2], vd - x[2:]]) + N
        assert np.allclose(log.tau[k], tau, rtol=1e-8, atol=1e-7)

        def f(_t, y):
            Mi, Ni = rr_closed_form(y[:2], y[2:])
            return np.r_[y[2:], np.linalg.solve(Mi, tau - Ni)]

        x = solve_ivp(f, (t, t + 1 / rate), x, method="DOP853", rtol=1e-11, atol=1e-12).y[:, -1]


def test_zoh_reference_error_function_agrees_with_simulator(robots):
    robot = robots["rr"]
    log = simulate(robot, ComputedTorque.paper(robot), paper_trajectory(), t_final=10.0, dt=5e-3,
                   control_rate=200.0, q0=Q0, v0=V0)
    ours = np.abs(log.e[log.t >= 5.0]).max()
    ref = zoh_reference_error(200.0, t_final=10.0)
    assert abs(ours - ref) < 1e-8 * max(1.0, ref) + 1e-10
    assert ref > 5e-3          # at 200 Hz the hold leaves ≈ 5× the 1 kHz error (1.35e-3 rad)


# -- the paper's example: both controllers track --------------------------------------
@pytest.fixture(scope="module")
def rr_design(robots):
    """A real RR vertex design (α = 0.5, μ = 200) when ctpdc.design exists, else a stand-in."""
    robot = robots["rr"]
    qd0, vd0, _ = paper_trajectory().evaluate(0.0)
    e0 = np.r_[qd0 - Q0, vd0 - V0]
    dom = Domain(-np.pi * np.ones(2), np.pi * np.ones(2), -5 * np.ones(2), 5 * np.ones(2))
    if hasattr(ctpdc, "design"):
        d = ctpdc.design(robot, law="torque", domain=dom, formulation="vertex", alpha=0.5, mu=200.0, e0=e0)
        assert d.certified
        return d
    return cancelling_design(robot, dom, paper_classical_gain(), kind="vertex")  # pragma: no cover


@pytest.mark.parametrize("which", ["classical", "proposed"])
def test_both_controllers_track_the_paper_trajectory_at_2khz(robots, rr_design, which):
    robot = robots["rr"]
    ctrl = (ComputedTorque.paper(robot) if which == "classical" else
            PDCComputedTorque(robot, rr_design, node_tol=1e-9))   # θ checked against factorize's below
    log = simulate(robot, ctrl, paper_trajectory(), t_final=10.0, dt=5e-4, control_rate=2000.0, q0=Q0, v0=V0)
    tail = log.t >= 5.0
    assert np.abs(log.e[tail]).max() < 1e-3
    assert np.abs(log.edot[tail]).max() < 1e-2
    assert not log.out_of_domain.any()
    if which == "proposed":
        assert log.V is not None and log.theta.shape == (len(log), rr_design.model.p)
        assert log.weights.shape == (len(log), 2 ** rr_design.model.p)
        assert np.allclose(log.weights.sum(1), 1.0, atol=1e-12)
        assert log.V[0] <= 1.0 + 1e-6          # ē(0) lies in {ēᵀPē ≤ 1} (the input-bound LMI)
        assert np.linalg.norm(log.u, axis=1).max() <= 200.0 * (1 + 1e-6)   # ‖u‖ ≤ μ
        # θ logged equals the model's parameters from an exact factorization at a logged state
        k = 1234
        fac = ctpdc.factorize(robot, log.q[k], log.v[k], log.q_d[k], log.v_d[k])
        assert np.allclose(log.theta[k], rr_design.model.parameters(fac.N1, fac.N2), atol=1e-8)


def test_pdc_gain_matches_the_designs_own_gain(robots, rr_design):
    """PDCComputedTorque.gain (fused scheduling) against Design.gain(θ) on θ from factorize."""
    if not hasattr(rr_design, "gain"):
        pytest.skip("stand-in design has no gain(θ)")      # pragma: no cover
    robot = robots["rr"]
    ctrl = PDCComputedTorque(robot, rr_design, node_tol=1e-9)   # θ checked against factorize's
    q, v, qd, vd = rr_design.domain.sample(20, np.random.default_rng(5))
    for k in range(20):
        F = ctrl.gain(q[k], v[k], qd[k], vd[k])
        fac = ctpdc.factorize(robot, q[k], v[k], qd[k], vd[k])
        th = rr_design.model.parameters(fac.N1, fac.N2)
        assert np.allclose(F, rr_design.gain(th), atol=1e-9 * (1 + np.abs(F).max()))


def test_tracking_error_scales_with_the_hold_period(robots):
    robot = robots["rr"]
    ct = ComputedTorque.paper(robot)
    errs = []
    for rate in (500.0, 1000.0):
        lg = simulate(robot, ct, paper_trajectory(), t_final=8.0, dt=1 / rate, control_rate=rate, q0=Q0, v0=V0)
        errs.append(np.abs(lg.e[lg.t >= 5.0]).max())
    assert 1.8 < errs[0] / errs[1] < 2.2        # first order in 1/rate


# -- failure modes, saturation, mismatch ---------------------------------------------
def test_divergence_raises_with_the_log_kept(robots):
    robot = robots["rr"]
    absurd = ComputedTorque.from_poles(robot, [-900, -950, -1000, -1050])   # stable only in continuous time
    with pytest.raises(SimulationError, match="diverged") as exc:
        simulate(robot, absurd, paper_trajectory(), t_final=2.0, dt=1e-3, control_rate=1000.0, q0=Q0, v0=V0)
    log = exc.value.log
    assert log is not None and not log.completed and 2 < len(log) < 2001
    assert np.all(np.isfinite(log.q)) and "diverged" in log.message
    assert np.array_equal(log.q[0], Q0) and np.abs(log.v[-1]).max() > 100 * np.abs(V0).max()


def test_saturation_clips_the_applied_torque(robots):
    robot = robots["rr"]
    log = simulate(robot, ComputedTorque.paper(robot), paper_trajectory(), t_final=1.0, dt=1e-3,
                   control_rate=1000.0, q0=Q0, v0=V0, saturation=[30.0, 20.0])
    assert np.all(np.abs(log.tau) <= np.array([30.0, 20.0]) + 1e-12)
    assert np.abs(log.tau_cmd[:, 0]).max() > 30.0
    assert np.allclose(np.clip(log.tau_cmd, [-30, -20], [30, 20]), log.tau)
    with pytest.raises(InputError, match="saturation"):
        simulate(robot, ComputedTorque.paper(robot), paper_trajectory(), t_final=0.1, saturation="max")


def test_model_mismatch_plant_differs_from_the_controller(robots):
    """With the plant's masses scaled by s and no friction, M_p = sM, N_p = sN, so over a short hold
    q̈ = (a_d − u)/s + (1/s − 1) M⁻¹ N; compare with the simulated velocity change."""
    robot = robots["rr"]
    s = 1.2
    plant = robot.with_inertia_scale(s)
    ct = ComputedTorque.paper(robot)
    rate = 1e5
    log = simulate(plant, ct, paper_trajectory(), t_final=2 / rate, dt=1 / rate, control_rate=rate, q0=Q0, v0=V0)
    qd, vd, ad = paper_trajectory().evaluate(0.0)
    u = ct.F @ np.r_[qd - Q0, vd - V0]
    M, N = robot.mass_matrix(Q0), robot.nonlinear_effects(Q0, V0)
    qdd = (ad - u) / s + (1 / s - 1) * np.linalg.solve(M, N)
    assert np.allclose((log.v[1] - log.v[0]) * rate, qdd, rtol=1e-3, atol=1e-2)
    assert not np.allclose(qdd, ad - u, atol=1e-1)      # the mismatch matters


def test_noise_runs_are_seeded(robots):
    robot = robots["rr"]
    ct = ComputedTorque.paper(robot)
    kw = dict(t_final=0.5, dt=1e-3, control_rate=1000.0, q0=Q0, v0=V0, noise=PaperNoise(start=0.1))
    a, b = simulate(robot, ct, paper_trajectory(), seed=4, **kw), simulate(robot, ct, paper_trajectory(), seed=4, **kw)
    c = simulate(robot, ct, paper_trajectory(), seed=5, **kw)
    assert np.array_equal(a.tau, b.tau) and not np.array_equal(a.tau, c.tau)
    assert np.array_equal(a.q_meas[a.t < 0.1], a.q[a.t < 0.1]) and not np.allclose(a.q_meas, a.q)


def test_option_validation(robots):
    robot = robots["rr"]
    ct = ComputedTorque.paper(robot)
    tr = paper_trajectory()
    with pytest.raises(InputError, match="whole multiple"):
        simulate(robot, ct, tr, t_final=1.0, dt=3e-4, control_rate=1000.0)
    with pytest.raises(InputError, match="t_final"):
        simulate(robot, ct, tr, t_final=-1.0)
    with pytest.raises(InputError, match="q0"):
        simulate(robot, ct, tr, t_final=1.0, q0=[np.nan, 0.0])
    with pytest.raises(InputError, match="joints"):
        simulate(robots["ur5"], ct, tr, t_final=1.0)


# -- a 7-joint arm -------------------------------------------------------------------
def test_panda_tracks_a_quintic_with_an_affine_pdc(robots):
    robot = robots["panda"]
    tr = QuinticTrajectory.random(robot, segments=2, segment_time=1.5, seed=2, speed_fraction=0.5)
    # M(q) ë = F_lin ē under the stand-in: scale by a mid-range M so the loop is ≈ ë = F0 ē (poles −8, −8)
    M0 = robot.mass_matrix(0.5 * (robot.q_lower + robot.q_upper))
    F = M0 @ np.hstack([-64.0 * np.eye(robot.n), -16.0 * np.eye(robot.n)])
    d = cancelling_design(robot, Domain.from_robot(robot), F, kind="affine", samples=1500, seed=0)
    ctrl = PDCComputedTorque(robot, d)
    q0 = tr.evaluate(0.0)[0] + 0.05
    log = simulate(robot, ctrl, tr, t_final=3.0, dt=2e-3, control_rate=500.0, q0=q0, v0=np.zeros(robot.n))
    e0 = np.abs(log.e[0]).max()
    assert e0 > 0.049
    # bounded and shrinking: the loop M(q) ë = F_lin ē is only approximately ë = F0 ē away from q_mid
    assert np.abs(log.e).max() < 2 * e0
    assert np.abs(log.e[log.t >= 2.0]).max() < 0.2 * e0
    assert not log.out_of_domain.any()


# -- metrics -------------------------------------------------------------------------
def test_metrics_on_known_signals(robots):
    robot = robots["rr"]
    log = simulate(robot, ComputedTorque.paper(robot), paper_trajectory(), t_final=2.0, dt=1e-3,
                   control_rate=1000.0, q0=Q0, v0=V0, noise=PaperNoise(start=1.0))
    m = tracking_metrics(log, noise_start=1.0, tail_start=1.5, band=0.05)
    held = log.tau[:-1]
    assert math.isclose(m.torque_energy, float(np.sum(held ** 2)) * 1e-3, rel_tol=1e-12)
    assert np.allclose(m.peak_torque, np.abs(log.tau).max(0))
    e = log.e
    assert math.isclose(m.rms_error_before, math.sqrt(np.mean(np.sum(e[log.t < 1] ** 2, 1))), rel_tol=1e-12)
    assert math.isclose(m.rms_error_after, math.sqrt(np.mean(np.sum(e[log.t >= 1] ** 2, 1))), rel_tol=1e-12)
    t = np.arange(10.0)
    err = np.array([5, 4, 3, 0.5, 2, 0.5, 0.4, 0.3, 0.2, 0.1])
    assert settling_time(t, err, 1.0) == 5.0
    assert math.isnan(settling_time(t, np.r_[err[:-1], 3.0], 1.0))
    assert settling_time(t, np.zeros(10), 1.0) == 0.0


# -- plots and the demo ----------------------------------------------------------------
def test_plots_write_pngs(robots, tmp_path):
    from ctpdc.simulation.plots import plot_errors, plot_torques, plot_tracking
    robot = robots["rr"]
    tr = paper_trajectory()
    logs = {"classical CT": simulate(robot, ComputedTorque.paper(robot), tr, t_final=0.5, q0=Q0, v0=V0)}
    for f in (plot_tracking(logs, tmp_path / "p.png"), plot_tracking(logs, tmp_path / "v.png", kind="velocity"),
              plot_torques(logs, tmp_path / "t.png"), plot_errors(logs, tmp_path / "e.png", noise_start=0.2)):
        assert f.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not list(tmp_path.glob(".*.tmp"))
    with pytest.raises(InputError):
        plot_tracking(logs, tmp_path / "x.png", kind="acceleration")


def test_quick_demo_report_numbers_come_from_the_run(tmp_path):
    from ctpdc.simulation.demo import run_demo
    res = run_demo(tmp_path / "demo", quick=True)
    text = res.report.read_text()
    assert all(f.exists() and f.read_bytes()[:4] == b"\x89PNG" for f in res.figures)
    for scen, per in res.metrics.items():
        for label, m in per.items():
            assert f"| {scen} | {label} | {m.torque_energy:.1f} |" in text
        word = "YES, less" if res.less_energy[scen] else "NO, not less"
        assert f"**{scen}**: torque energy ∫‖τ‖²dt — {word}" in text
        ep, ec = per["proposed PDC-CT"].torque_energy, per["classical CT"].torque_energy
        assert res.less_energy[scen] == (ep < ec)
    for rate, ours, _ in res.zoh:
        assert f"| {rate:g} | {ours:.4e} |" in text
    assert set(res.metrics) == {"nominal", "noise", "mass -20%", "mass +20%"}


def test_config_bridges():
    from types import SimpleNamespace as NS

    from ctpdc.simulation import noise_from_config, trajectory_from_config

    assert trajectory_from_config(NS(kind="paper"), 2).evaluate(0.7)[0].tolist() == \
        paper_trajectory().evaluate(0.7)[0].tolist()
    with pytest.raises(InputError, match="2-joint"):
        trajectory_from_config(NS(kind="paper"), 3)
    s = trajectory_from_config(NS(kind="sines", center=0.1, amplitude=[0.2, 0.3], omega=2.0, phase=0.0), 2)
    t = 0.4
    assert np.allclose(s.evaluate(t)[0], 0.1 + np.array([0.2, 0.3]) * np.sin(2.0 * t))
    qz = trajectory_from_config(NS(kind="quintic", q_start=[0.0, 0.0], q_end=[1.0, -1.0], duration=2.0,
                                   back_and_forth=True), 2)
    assert np.allclose(qz.evaluate(2.0)[0], [1.0, -1.0]) and np.allclose(qz.evaluate(4.0)[0], [0.0, 0.0])
    with pytest.raises(InputError, match="kind"):
        trajectory_from_config(NS(kind="spline"), 2)
    assert noise_from_config(NS(kind="none", level=None, start=0.0), 2) is None
    assert noise_from_config(NS(kind="paper", level=None, start=4.0), 2) == PaperNoise(start=4.0)
    g = noise_from_config(NS(kind="gaussian", level=[0.1, 0.2, 0.3, 0.4], start=1.0), 2)
    assert isinstance(g, GaussianNoise) and g.std_v == (0.3, 0.4) and g.start == 1.0
    with pytest.raises(InputError, match="level"):
        noise_from_config(NS(kind="gaussian", level=None, start=0.0), 2)


# -- the rate of a run (issue #15) --------------------------------------------------------------

def test_registry_rates_and_the_design_default():
    """UR arms 500 Hz (RTDE), Panda 1 kHz (libfranka), others 1 kHz; an acceleration-law design of a
    built-in takes the registry's rate when the config gives none, a torque-law design keeps none."""
    from ctpdc.robot.registry import DEFAULT_RATE, builtin_robots
    from ctpdc.scenario import design_options, load_scenario

    reg = builtin_robots()
    assert {n: reg[n].rate for n in ("ur3", "ur5", "ur10", "panda", "xarm7", "kinova")} == \
        {"ur3": 500.0, "ur5": 500.0, "ur10": 500.0, "panda": 1000.0, "xarm7": DEFAULT_RATE, "kinova": DEFAULT_RATE}
    assert "RTDE" in reg["ur5"].rate_source and "libfranka" in reg["panda"].rate_source
    torque = design_options(load_scenario("ur5", overrides={"design.law": "torque", "design.inertia": "descriptor"}))
    assert torque.rate is None                                                       # torque law: no rate
    acc = design_options(load_scenario("ur5"))  # configs/ur5.toml: the acceleration law, no [design] rate
    assert acc.law == "acceleration" and acc.rate == 500.0
    given = design_options(load_scenario("ur5", overrides={"design.law": "acceleration", "design.inertia": "scheduled",
                                                          "design.rate": 250.0}))
    assert given.rate == 250.0


def test_bench_runs_an_arm_at_its_own_rate():
    """No silent raise: the bench runs RR at the registry's 1 kHz and reports |λ|·T there."""
    from ctpdc.bench import bench_robot

    row = bench_robot("rr", quick=True, n_jobs=1)
    assert row.stage == "done", row.reason
    assert row.rate_hz == 1000.0 and row.law == "torque" and row.domain == "box"
    assert row.lambda_T == pytest.approx(row.fastest_mode / 1000.0, rel=1e-12)
    assert np.isfinite(row.rms_classical) and np.isfinite(row.rms_proposed) and row.certified_decay > 0
