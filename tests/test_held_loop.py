"""The held loop at a control rate (issue #15, run side): the batched matrix exponential, one
period's map Φ, V's contraction per period, verify at the design's rate and at another, the
simulator's and the CLI's rate.

Expected values are independent of the code under test: scipy's expm, an RK4 integration of the
frozen loop over one period, scipy's generalized symmetric eigenvalues, numpy solves.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import scipy.linalg as sl

import ctpdc
from ctpdc.cli import main
from ctpdc.control import PDCComputedTorque
from ctpdc.simulation import SlowRateWarning
from ctpdc.verification import Verification, evaluate
from ctpdc.verification.held import contraction, expm_batch, held_maps


@pytest.fixture(scope="module")
def fast_design(rr_acceleration):
    """A 1 kHz acceleration design pushed to its largest decay rate (|λ|·T < 0.3 at 1 kHz)."""
    r, dom, b = rr_acceleration
    d = ctpdc.design(r, domain=dom, bounds=b, law="acceleration", rate=1000.0, objective="max_alpha", alpha=0.5,
                     formulation="cube")
    assert d.certified and d.alpha > 5.0, d.message
    return d


def test_expm_batch_matches_scipy():
    rng = np.random.default_rng(0)
    for scale in (1e-3, 0.1, 1.0, 8.0):
        Z = scale * rng.standard_normal((20, 9, 9))
        want = np.stack([sl.expm(z) for z in Z])
        got = expm_batch(Z)
        assert np.abs(got - want).max() <= 1e-12 * np.abs(want).max()
    assert expm_batch(np.zeros((0, 3, 3))).shape == (0, 3, 3)


def _rk4_period(Ao, Bu, u, e0, T, steps=400):
    """ē(T) of d/dt ē = Ao ē + Bu u (u held), by RK4: the independent reference of Φ ē0."""
    h, x = T / steps, e0.copy()
    f = lambda y: Ao @ y + Bu @ u  # noqa: E731
    for _ in range(steps):
        k1 = f(x)
        k2 = f(x + 0.5 * h * k1)
        k3 = f(x + 0.5 * h * k2)
        k4 = f(x + h * k3)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


@pytest.mark.parametrize("law", ["acceleration", "torque"])
def test_held_map_is_one_period_of_the_frozen_loop(law):
    """Φ ē0 = ē(T) of d/dt ē = A_o ē + B_u F ē0 with A_o = [[0, I], [−G]], B_u = [0; I] or [0; M⁻¹]."""
    rng = np.random.default_rng(1)
    n, T = 3, 2e-3
    G = rng.standard_normal((4, n, 2 * n)) * 50
    F = rng.standard_normal((4, n, 2 * n)) * 40
    A = rng.standard_normal((4, n, n))
    M = A @ np.swapaxes(A, 1, 2) + np.eye(n)
    Minv = np.linalg.inv(M) if law == "torque" else None
    Phi = held_maps(G, F, T, Minv)
    for k in range(4):
        Ao = np.block([[np.zeros((n, n)), np.eye(n)], [-G[k]]])
        Bu = np.vstack([np.zeros((n, n)), np.eye(n) if Minv is None else Minv[k]])
        e0 = rng.standard_normal(2 * n)
        want = _rk4_period(Ao, Bu, F[k] @ e0, e0, T)
        np.testing.assert_allclose(Phi[k] @ e0, want, rtol=1e-9, atol=1e-11)


def test_contraction_is_the_largest_generalized_eigenvalue():
    rng = np.random.default_rng(2)
    A = rng.standard_normal((6, 6))
    P = A @ A.T + np.eye(6)
    Phi = 0.3 * rng.standard_normal((5, 6, 6))
    got = contraction(Phi, np.linalg.cholesky(P))
    want = [sl.eigh(p.T @ P @ p, P, eigvals_only=True)[-1] for p in Phi]
    np.testing.assert_allclose(got, want, rtol=1e-10)


def test_true_loop_of_the_acceleration_law(rr_acceleration, fast_design):
    """verify's true loop for law 'acceleration': λ_max(He(P A) + 2αP) with A = [[0, I], [F(θ) − M⁻¹[N1 N2]]],
    θ from M⁻¹[N1 N2] (numpy solve of factorize's N1, N2 with robot.mass_matrix)."""
    r, dom, _ = rr_acceleration
    d = fast_design
    rng = np.random.default_rng(3)
    Q, V, Qd, Vd = dom.sample(6, rng)
    ev = evaluate(d, r, Q, V, Qd, Vd)
    for k in range(6):
        f = ctpdc.factorize(r, Q[k], V[k], Qd[k], Vd[k])
        M = r.mass_matrix(Q[k])
        G = np.linalg.solve(M, np.hstack([f.N1, f.N2]))
        theta = d.model.parameters(f.N1, f.N2, M)
        A = np.block([[np.zeros((2, 2)), np.eye(2)], [d.gain(theta) - G]])
        H = d.P @ A + A.T @ d.P + 2 * d.alpha * d.P
        assert ev.true_decay[k] == pytest.approx(np.linalg.eigvalsh(H)[-1], rel=1e-7, abs=1e-7)
        assert ev.model_decay[k] == pytest.approx(ev.true_decay[k], rel=1e-12, abs=1e-12)  # exact in the box


def test_verify_at_the_design_rate_and_at_a_tenth_of_it(rr_acceleration, fast_design):
    """A 1 kHz design holds at 1 kHz (α_T ≥ α) and fails verify at 100 Hz (α_T < α); the held
    decay equals −ln ρ / 2T of the frozen loop recomputed with scipy's expm at the worst state."""
    r, _, _ = rr_acceleration
    d = fast_design
    at_rate = ctpdc.verify(d, r, samples=2000, seed=0, n_jobs=1)
    assert at_rate.rate == 1000.0 and at_rate.held is not None
    assert at_rate.held.decay >= d.alpha and at_rate.held.holds and at_rate.holds
    slow = ctpdc.verify(d, r, samples=2000, seed=0, n_jobs=1, rate=100.0)
    assert slow.rate == 100.0 and slow.true_decay.violations == 0      # continuous time still holds ...
    assert slow.held.decay < d.alpha and not slow.held.holds and not slow.holds   # ... the 100 Hz loop does not
    assert slow.held.violations > 0
    # α_T at the worst state, independently
    T = 0.01
    q, v, qd, vd = slow.held.state.arrays()
    f = ctpdc.factorize(r, q, v, qd, vd)
    M = r.mass_matrix(q)
    G = np.linalg.solve(M, np.hstack([f.N1, f.N2]))
    F = d.gain(d.model.parameters(f.N1, f.N2, M))
    Z = np.zeros((6, 6))
    Z[:2, 2:4], Z[2:4, :4], Z[2:4, 4:] = np.eye(2), -G, np.eye(2)
    E = sl.expm(T * Z)
    Phi = E[:4, :4] + E[:4, 4:] @ F
    rho = sl.eigh(Phi.T @ d.P @ Phi, d.P, eigvals_only=True)[-1]
    assert slow.held.decay == pytest.approx(-np.log(rho) / (2 * T), rel=1e-6)
    assert ctpdc.verify(d, r, samples=500, n_jobs=1, rate=None, adversarial=False).held is None
    back = Verification.from_dict(slow.to_dict())
    assert back.held == slow.held and back.holds == slow.holds and back.to_dict() == slow.to_dict()
    with pytest.raises(ctpdc.InputError, match="rate"):
        ctpdc.verify(d, r, samples=10, rate=-1.0)


def test_a_design_run_slower_than_its_rate_is_flagged(rr_acceleration, fast_design):
    r, _, _ = rr_acceleration
    ctrl = PDCComputedTorque(r, fast_design)
    traj = ctpdc.paper_trajectory()
    with pytest.warns(SlowRateWarning, match="100 Hz, slower than the 1000 Hz"):
        log = ctpdc.simulate(r, ctrl, traj, t_final=0.05, dt=0.01, control_rate=100.0)
    assert log.warnings and "slower than the 1000 Hz" in log.warnings[0]
    with warnings.catch_warnings():
        warnings.simplefilter("error", SlowRateWarning)
        assert ctpdc.simulate(r, ctrl, traj, t_final=0.01, dt=1e-3, control_rate=1000.0).warnings == ()


def test_cli_verify_and_simulate_at_another_rate(tmp_path, capsys, fast_design):
    """`ctpdc verify --rate 100` of a 1 kHz design exits 1; `ctpdc simulate` runs it at its rate
    by default and flags --rate 100."""
    path = tmp_path / "d.json"
    r = ctpdc.load_robot("rr")
    ctpdc.verify(fast_design, r, samples=200, n_jobs=1, adversarial=False)
    fast_design.save(path)
    common = ["--samples", "1000", "--no-adversarial", "--no-save", "--jobs", "1", "--quiet"]
    assert main(["verify", str(path), *common]) == 0
    out = capsys.readouterr().out
    assert "held loop at 1000 Hz" in out and "HOLDS" in out
    assert main(["verify", str(path), "--rate", "100", *common]) == 1
    out = capsys.readouterr().out
    assert "held loop at 100 Hz" in out and "VIOLATED" in out
    sim = ["--t-final", "0.3", "--out-dir", str(tmp_path / "sim"), "--jobs", "1", "--quiet"]
    main(["simulate", str(path), *sim])
    out = capsys.readouterr().out
    assert "control rate 1000 Hz (the design's rate" in out and "warning" not in out
    main(["simulate", str(path), "--rate", "100", *sim])
    out = capsys.readouterr().out
    assert "control rate 100 Hz (given (--rate)" in out
    assert "warning: the PDC design runs at 100 Hz, slower than the 1000 Hz its design was made for" in out
