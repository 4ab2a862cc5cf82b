"""The certificate for uncertain inertial parameters (issue #18): the ultimate-bound LMIs, their numpy
re-check, the design file, and verify's check on the true loop with sampled parameters.

Independent expected values: the LMI's claim is tested on the frozen linear system it is about,
ẋ = (A_cl + B W⁻¹ΔW S_v A_cl) x + B d, simulated exactly (matrix exponential) with random admissible
Δ and bang-bang d; the true loop's error acceleration and the payload plant against the RR arm's
closed form (tests/rr_closed_form.py) with the payload added to the tip mass.
"""

import json

import numpy as np
import pytest
import scipy.linalg

import ctpdc
from ctpdc.embedding import Domain
from ctpdc.embedding.acceleration import acceleration_bounds
from ctpdc.embedding.payload import Disturbance, ParameterSet, Payload, true_plant
from ctpdc.synthesis import load_design
from ctpdc.synthesis.check import check_ultimate_bound
from ctpdc.synthesis.design import certificate_digest
from ctpdc.verification import verify
from ctpdc.dynamics import dynamics_of
from ctpdc.verification.ultimate import true_error_acceleration

import rr_closed_form as cf

#: The RR tip payload: the point mass sits where the closed form's m2 does (link2's frame, 0.5 m out).
TIP = (0.5, 0.0, 0.0)
#: Desired accelerations the RR disturbance is bounded over [rad/s²].
AD = 5.0


def sqrtm_spd(M):
    w, U = np.linalg.eigh(M)
    return (U * np.sqrt(w)) @ U.T


# -- the RR arm in closed form with a tip payload (an independent plant) ------------------------
def rr_mass(q, m2, m1=cf.M1):
    c2 = np.cos(q[1])
    a1, a2 = cf.A1, cf.A2
    m11 = (m1 + m2) * a1 ** 2 + m2 * a2 ** 2 + 2 * m2 * a1 * a2 * c2
    m12 = m2 * a2 ** 2 + m2 * a1 * a2 * c2
    return np.array([[m11, m12], [m12, m2 * a2 ** 2]])


def rr_nle(q, v, m2, m1=cf.M1):
    s2 = np.sin(q[1])
    a1, a2, g = cf.A1, cf.A2, cf.G
    n1 = (-m2 * a1 * a2 * (2 * v[0] * v[1] + v[1] ** 2) * s2 + (m1 + m2) * g * a1 * np.cos(q[0])
          + m2 * g * a2 * np.cos(q[0] + q[1]))
    n2 = m2 * a1 * a2 * v[0] ** 2 * s2 + m2 * g * a2 * np.cos(q[0] + q[1])
    return np.array([n1, n2])


def rr_extremes(domain, payload_hi, count=6000, seed=3, model=0.0, masses=5):
    """(max |d_i| (2,), max ‖W(G − I)W⁻¹‖, W) for a 0–payload_hi kg tip payload (``masses`` evenly spaced)
    with the law's model carrying ``model`` kg there, sampled from the closed form over the domain's (q, v)
    box and |a_d| ≤ AD at its corners: d = M_t⁻¹((M_t − M_c) a_d + N_t − N_c), G = M_t⁻¹ M_c (M_t, N_t: m2 + m;
    M_c, N_c: m2 + model), W = M_c(0)^½."""
    rng = np.random.default_rng(seed)
    q, v, _, _ = domain.sample(count, rng)
    a = rng.choice([-AD, AD], (count, 2))
    W = sqrtm_spd(rr_mass(np.zeros(2), cf.M2 + model))
    Wi = np.linalg.inv(W)
    dmax, gmax = np.zeros(2), 0.0
    for m in np.linspace(0.0, payload_hi, masses):
        for qi, vi, ai in zip(q, v, a):
            Mc, Mt = rr_mass(qi, cf.M2 + model), rr_mass(qi, cf.M2 + m)
            d = np.linalg.solve(Mt, (Mt - Mc) @ ai + rr_nle(qi, vi, cf.M2 + m) - rr_nle(qi, vi, cf.M2 + model))
            dmax = np.maximum(dmax, np.abs(d))
            gmax = max(gmax, np.linalg.norm(W @ (np.linalg.solve(Mt, Mc) - np.eye(2)) @ Wi, 2))
    return dmax, gmax, W


def rr_disturbance(domain, payload_hi, count=6000, seed=3):
    """The bare model's :func:`rr_extremes` with a margin (a test's bound, not a search)."""
    dmax, gmax, W = rr_extremes(domain, payload_hi, count, seed)
    ps = ParameterSet(Payload("link2", 0.0, payload_hi, TIP))
    return Disturbance(1.5 * dmax, min(0.95, 1.1 * gmax), W, ps, samples=count)


@pytest.fixture(scope="module")
def rr_setup(rr_acceleration):
    r, d, b = rr_acceleration
    return r, d, b, rr_disturbance(d, 0.25)


@pytest.fixture(scope="module")
def rr_payload_design(rr_setup):
    r, d, b, dist = rr_setup
    return ctpdc.design(r, domain=d, bounds=b, law="acceleration", rate=1000.0, alpha=1.0, formulation="cube",
                        payload_mass=[0.0, 0.25], payload_com=list(TIP), objective="min_bound", disturbance=dist)


#: A hand-built disturbance for the LMI tests (any numbers: the claim is about the linear system).
def abstract_disturbance(M0, d_bar, delta):
    return Disturbance(np.asarray(d_bar, float), delta, sqrtm_spd(M0), ParameterSet(Payload("tip", 0.0, 1.0)))


@pytest.fixture(scope="module")
def finger_setup():
    r = ctpdc.load_robot("finger_edu")
    mid = 0.5 * (r.q_lower + r.q_upper)
    d = Domain.from_robot(r, q_lower=mid - 0.5, q_upper=mid + 0.5, v_lower=-np.ones(3), v_upper=np.ones(3))
    b = acceleration_bounds(r, d, samples=2048, validate=1024, seed=0)
    return r, d, b, abstract_disturbance(r.mass_matrix(mid), [3.0, 4.0, 5.0], 0.3), mid


# -- the LMI's claim on the frozen linear system ------------------------------------------------
def frozen_claim(des, dist, seed, trials=12, steps=1500, h=2e-3):
    """Simulate ẋ = (A_cl + B W⁻¹ΔW S_v A_cl) x + B d exactly (zero-order hold of a bang-bang d, each step
    h) at random θ of the box (corners half the time), random Δ with ‖Δ‖₂ = δ, from ē0 on V = 4 V∞; return
    the largest V(t) − [V∞ + (V0 − V∞) e^{−2αt}] (must be ≤ 0) and the largest final |e_i| / bound_i."""
    rng = np.random.default_rng(seed)
    model, n, ub = des.model, des.n, des.ultimate
    P, alpha, Vinf = des.P, des.alpha, ub.level
    W = np.asarray(dist.weight)
    Wi = np.linalg.inv(W)
    B = model.B
    worst_gap, worst_final = -np.inf, 0.0
    lo, hi = model.lower, model.upper
    for k in range(trials):
        theta = np.where(rng.random(model.p) < 0.5, lo, hi) if k % 2 else rng.uniform(lo, hi)
        Acl = model.A(theta) + B @ des.gain(theta)
        G = rng.standard_normal((n, n))
        Delta = dist.delta * G / np.linalg.norm(G, 2)
        At = Acl + B @ Wi @ Delta @ W @ Acl[n:, :]
        Z = np.zeros((3 * n, 3 * n))
        Z[:2 * n, :2 * n] = At * h
        Z[:2 * n, 2 * n:] = B * h
        E = scipy.linalg.expm(Z)
        Phi, Gam = E[:2 * n, :2 * n], E[:2 * n, 2 * n:]
        u = rng.standard_normal(2 * n)
        x = u * np.sqrt(4 * Vinf / (u @ P @ u))
        V0 = x @ P @ x
        for s in range(1, steps + 1):
            d = dist.d_bar * np.where(rng.random(n) < 0.5, -1.0, 1.0) if s % 40 == 1 or s == 1 else d
            x = Phi @ x + Gam @ d
            gap = x @ P @ x - (Vinf + (V0 - Vinf) * np.exp(-2 * alpha * s * h))
            worst_gap = max(worst_gap, gap / Vinf)
        worst_final = max(worst_final, float(np.max(np.abs(x[:n]) / ub.bound)))
    return worst_gap, worst_final


@pytest.mark.parametrize("formulation", ["vertex", "cube"])
def test_the_bound_holds_on_the_frozen_linear_system_rr(rr_acceleration, formulation):
    r, d, b = rr_acceleration
    dist = abstract_disturbance(cf.mass_matrix(np.zeros(2)), [5.0, 8.0], 0.3)
    des = ctpdc.design(r, domain=d, bounds=b, law="acceleration", rate=1000.0, alpha=1.0, formulation=formulation,
                       payload_mass=[0.0, 1.0], objective="min_bound", disturbance=dist)
    assert des.certified, des.message
    ub = des.ultimate
    assert ub.covered and ub.level == pytest.approx(des.multipliers["nu"].sum() / (2 * des.alpha))
    np.testing.assert_allclose(ub.bound, np.sqrt(ub.level * np.diag(np.linalg.inv(des.P))[:2]), rtol=1e-9)
    gap, final = frozen_claim(des, dist, seed=1)
    assert gap <= 1e-9 and final <= 1.0 + 1e-3
    # an equilibrium under a constant d at a corner of its box lies in the invariant ellipsoid
    rng = np.random.default_rng(2)
    for _ in range(50):
        theta = rng.uniform(des.model.lower, des.model.upper)
        Acl = des.model.A(theta) + des.model.B @ des.gain(theta)
        x = -np.linalg.solve(Acl, des.model.B @ (dist.d_bar * rng.choice([-1.0, 1.0], 2)))
        assert x @ des.P @ x <= ub.level * (1 + 1e-9)


def test_the_bound_holds_on_the_frozen_linear_system_of_a_three_joint_arm(finger_setup):
    r, d, b, dist, _ = finger_setup
    des = ctpdc.design(r, domain=d, bounds=b, law="acceleration", rate=1000.0, alpha=1.0, payload_mass=[0.0, 1.0],
                       objective="min_bound", disturbance=dist)
    assert des.certified and des.formulation == "cube", des.message
    gap, final = frozen_claim(des, dist, seed=4, trials=8)
    assert gap <= 1e-9 and final <= 1.0 + 1e-3
    assert "ultimate bound |e_i| ≤" in des.headline() and "payload 0–1 kg on tip" in des.headline()
    # a held loop at the rate slower than α (here as verify would report it) makes it not certified at the rate
    import dataclasses
    slow = dataclasses.replace(des, verification={"held": {"rate": 1000.0, "decay": 0.5 * des.alpha}})
    assert slow.headline().startswith("NOT certified at 1000 Hz (verify's held loop decays at")
    assert "ultimate bound |e_i| ≤" in slow.headline()


def test_the_objective_minimizes_the_bound_and_a_larger_disturbance_needs_a_larger_one(rr_acceleration):
    r, d, b = rr_acceleration
    M0 = cf.mass_matrix(np.zeros(2))
    kw = dict(domain=d, bounds=b, law="acceleration", rate=1000.0, alpha=1.0, formulation="cube",
              payload_mass=[0.0, 1.0])
    small = ctpdc.design(r, objective="min_bound", disturbance=abstract_disturbance(M0, [5.0, 8.0], 0.3), **kw)
    loose = ctpdc.design(r, objective="feasibility", disturbance=abstract_disturbance(M0, [5.0, 8.0], 0.3), **kw)
    big = ctpdc.design(r, objective="min_bound", disturbance=abstract_disturbance(M0, [10.0, 16.0], 0.3), **kw)
    assert small.certified and loose.certified and big.certified
    assert np.sum(small.ultimate.bound ** 2) <= np.sum(loose.ultimate.bound ** 2)
    # d ↦ 2d with the same (X, K, ε) and ν ↦ 4ν is feasible (congruence diag(I, I, I/2)), so the optimum at
    # most doubles; it cannot stay as small (the bound on the linear system grows with d)
    ratio = big.ultimate.bound / small.ultimate.bound
    assert np.all(ratio <= 2.0 * (1 + 1e-3)) and np.all(ratio > 1.2)


def test_min_bound_needs_uncertain_parameters_and_the_builder_a_disturbance(rr_acceleration):
    r, d, b = rr_acceleration
    with pytest.raises(ctpdc.synthesis.OptionError, match="min_bound"):
        ctpdc.design(r, domain=d, bounds=b, law="acceleration", objective="min_bound")
    with pytest.raises(ctpdc.errors.InputError, match="delta"):
        ctpdc.design(r, domain=d, bounds=b, law="acceleration", payload_mass=[0.0, 1.0],
                     disturbance=abstract_disturbance(np.eye(2), [1.0, 1.0], 1.2))
    with pytest.raises(ctpdc.errors.InputError, match="disturbance= is for uncertain"):
        ctpdc.design(r, domain=d, bounds=b, law="acceleration",
                     disturbance=abstract_disturbance(np.eye(2), [1.0, 1.0], 0.2))


# -- the numpy re-check and the design file ---------------------------------------------------------
def test_the_numpy_recheck_catches_a_tampered_certificate(rr_payload_design, rr_setup, tmp_path):
    des, dist = rr_payload_design, rr_setup[3]
    assert des.certified, des.message
    kw = dict(formulation=des.formulation, model=des.model, F=des.F, multipliers=des.multipliers, alpha=des.alpha,
              disturbance=dist)
    ok = check_ultimate_bound(X=des.X, P=des.P, **kw)
    assert ok["passed"] and np.allclose(ok["bound"], des.ultimate.bound, rtol=1e-9)
    assert not check_ultimate_bound(X=0.8 * des.X, P=des.P / 0.8, **kw)["passed"]      # a smaller ellipsoid
    wider = Disturbance(2 * dist.d_bar, dist.delta, dist.weight, dist.parameters)
    assert not check_ultimate_bound(X=des.X, P=des.P, **dict(kw, disturbance=wider))["passed"]
    # the file round-trips, and load re-checks: a forger who rewrites the digest is still caught
    path = des.save(tmp_path / "payload.json")
    back = load_design(path)
    assert back.certified, back.message
    np.testing.assert_array_equal(back.ultimate.bound, des.ultimate.bound)
    assert back.ultimate.parameters == des.ultimate.parameters and back.ultimate.level == des.ultimate.level
    assert back.headline() == des.headline() and "payload 0–0.25 kg on link2" in back.headline()
    assert "uncertain parameters: ultimate bound |e_i| ≤" in back.summary() and "δ = " in back.summary()
    reach = np.sqrt(des.ultimate.level * np.diag(des.X))          # the bound's ellipsoid reaches ±reach
    for what in ("P", "bound", "domain"):
        raw = json.loads(path.read_text())
        if what == "domain":   # a box whose velocity half-width is below the ellipsoid's reach
            raw["domain"]["v_lower"] = (-0.5 * reach[2:]).tolist()
            raw["domain"]["v_upper"] = (0.5 * reach[2:]).tolist()
        elif what == "P":
            raw["X"] = (0.8 * np.asarray(raw["X"])).tolist()
            raw["P"] = (np.asarray(raw["P"]) / 0.8).tolist()
            raw["ultimate"]["bound"] = (np.sqrt(0.8) * np.asarray(raw["ultimate"]["bound"])).tolist()
        else:
            raw["ultimate"]["bound"] = (0.5 * np.asarray(raw["ultimate"]["bound"])).tolist()
        plain = load_design(_write(tmp_path / f"plain_{what}.json", raw))   # the digest catches the change ...
        assert not plain.certified and "digest does not match" in plain.message
        raw["digest"] = certificate_digest(plain)                           # ... a forger rewrites it: the
        bad = load_design(_write(tmp_path / f"forged_{what}.json", raw))    # re-check still catches it
        assert not bad.certified and "digest does not match" not in bad.message
        assert {"P": "ultimate-bound LMIs fails", "bound": "stored ultimate bound is smaller",
                "domain": "leaves the domain's error box"}[what] in bad.message


def _write(path, raw):
    path.write_text(json.dumps(raw))
    return path


# -- verify on the true loop ------------------------------------------------------------------------
def test_the_payload_plant_and_the_true_error_acceleration_match_the_closed_form(rr_payload_design):
    des = rr_payload_design
    r = ctpdc.load_robot("rr")
    ps = des.ultimate.parameters
    rng = np.random.default_rng(0)
    q, v = rng.uniform(-3, 3, (5, 2)), rng.uniform(-7, 7, (5, 2))
    a_d = rng.uniform(-AD, AD, (5, 2))
    Mt, tau = dynamics_of(true_plant(r, ps, [0.4, *TIP, 1.0, 1.0])).rigid(q, v, a_d)
    for i in range(5):
        np.testing.assert_allclose(Mt[i], rr_mass(q[i], cf.M2 + 0.4), atol=1e-12)
        np.testing.assert_allclose(tau[i], rr_mass(q[i], cf.M2 + 0.4) @ a_d[i] + rr_nle(q[i], v[i], cf.M2 + 0.4),
                                   atol=1e-10)
    # the links' relative error: body i scaled by s_i is the closed form with m_i s_i (point masses), with the payload
    plant = true_plant(r, ParameterSet(Payload("link2", 0.0, 1.0, TIP), 0.2), [0.3, *TIP, 0.8, 1.2])
    Ms, taus = dynamics_of(plant).rigid(q, v, a_d)
    for i in range(5):
        M = rr_mass(q[i], 1.2 * cf.M2 + 0.3, 0.8 * cf.M1)
        np.testing.assert_allclose(Ms[i], M, atol=1e-12)
        np.testing.assert_allclose(taus[i], M @ a_d[i] + rr_nle(q[i], v[i], 1.2 * cf.M2 + 0.3, 0.8 * cf.M1), atol=1e-10)
    # the law τ = M0(a_d − F(θ)ē) + N0(q_d, v_d) (the controller's) on the closed-form plant with m2 + 0.4 kg:
    # ë = a_d − q̈ must be the module's M_t⁻¹(M0 z + ΔM a_d + ΔN), z = F(θ)ē − M0⁻¹[N1 N2]ē
    from ctpdc.control import PDCComputedTorque
    qd, vd = q + rng.uniform(-0.1, 0.1, (5, 2)), v + rng.uniform(-0.3, 0.3, (5, 2))
    ctl = PDCComputedTorque(r, des)
    f = ctpdc.factorize_batch(r, q, v, qd, vd)
    for i in range(5):
        e = np.concatenate([qd[i] - q[i], vd[i] - v[i]])
        tau_i = ctl.torque(q[i], v[i], qd[i], vd[i], a_d[i])
        Mt_i = rr_mass(q[i], cf.M2 + 0.4)
        edd = a_d[i] - np.linalg.solve(Mt_i, tau_i - rr_nle(q[i], v[i], cf.M2 + 0.4))
        M0 = r.mass_matrix(q[i])
        z = ctl.gain(q[i], v[i], qd[i], vd[i]) @ e - np.linalg.solve(M0, np.hstack([f.N1[i], f.N2[i]]) @ e)
        dM = Mt_i - rr_mass(q[i], cf.M2)
        dN = rr_nle(q[i], v[i], cf.M2 + 0.4) - rr_nle(q[i], v[i], cf.M2)
        got = true_error_acceleration(M0[None], z[None], dM[None], dN[None], a_d[i][None])[0]
        np.testing.assert_allclose(got, edd, rtol=1e-7, atol=1e-7)


def test_verify_checks_the_bound_and_reports_a_payload_outside_the_certified_range(rr_payload_design, tmp_path):
    des = rr_payload_design
    r = ctpdc.load_robot("rr")
    acc = (-AD * np.ones(2), AD * np.ones(2))
    own = verify(des, r, samples=1000, seed=0, adversarial=False, accelerations=acc, bound_states=1200)
    assert own.bound is not None and own.bound.within_design
    assert own.bound.holds and own.holds, own.summary()
    wide = ParameterSet(Payload("link2", 0.0, 0.5, TIP))
    v2 = verify(des, r, samples=1000, seed=0, adversarial=False, accelerations=acc, bound_states=1200,
                parameters=wide)
    assert not v2.bound.within_design and not v2.bound.holds and not v2.holds
    assert v2.bound.disturbance_outside > 0 and v2.bound.disturbance_excess > 0
    assert "ULTIMATE BOUND IS VIOLATED" in v2.summary() and "WIDER set" in v2.summary()
    much = verify(des, r, samples=500, seed=0, adversarial=False, accelerations=acc, bound_states=1200,
                  parameters=ParameterSet(Payload("link2", 0.0, 4.0, TIP)))
    assert much.bound.violations > 0 and much.bound.worst > 0   # the claimed inequality itself fails there
    back = type(v2).from_dict(json.loads(json.dumps(v2.to_dict())))
    assert back.bound == v2.bound and back.holds == v2.holds
    # the command line: ctpdc verify --payload LO:HI
    path = des.save(tmp_path / "rr_payload.json")
    from ctpdc.cli import main
    assert main(["verify", str(path), "--samples", "500", "--no-adversarial", "--no-save", "--quiet",
                 "--payload", "0:0.5"]) == 1


def test_an_infeasible_bound_says_what_to_relax(rr_acceleration):
    r, d, b = rr_acceleration
    des = ctpdc.design(r, domain=d, bounds=b, law="acceleration", rate=1000.0, alpha=1.0, formulation="cube",
                       payload_mass=[0.0, 1.0], objective="min_bound",
                       disturbance=abstract_disturbance(cf.mass_matrix(np.zeros(2)), [5e3, 8e3], 0.3))
    assert not des.certified and des.status == "infeasible", des.message
    # no α bisection (a smaller α is not easier for the bound: V∞ = Σν/(2α)): the advice says what to try
    assert "another alpha" in des.message and "a smaller parameter set (now payload_mass=[0.0, 1.0])" in des.message
    assert des.options["diagnosis"] is None


def test_no_verdict_at_a_rate_suggests_speed_condition_and_a_smaller_set(rr_setup, monkeypatch):
    """A solve with no verdict (status 'unknown') of a payload design at a rate names, besides the other
    solver, the settings that most often give the solver room: the disk's speed, the conditioning, α
    (Panda 0–1 kg certifies at α = 30, cond 1e6, not at 3, 1e4) and the parameter set, in each syntax."""
    import ctpdc.synthesis.synthesize as syn
    from ctpdc.synthesis.lmi import SolveResult

    def stalled(problem, solver="CLARABEL", **kw):
        return SolveResult("unknown", "Clarabel: NumericalError after 3 iterations", None, 0.0, 3, solver)

    monkeypatch.setattr(syn, "solve_problem", stalled)
    r, d, b, dist = rr_setup
    des = ctpdc.design(r, domain=d, bounds=b, law="acceleration", rate=1000.0, alpha=1.0, formulation="cube",
                       payload_mass=[0.0, 0.25], payload_com=list(TIP), objective="feasibility", disturbance=dist,
                       speed=0.3, condition=1000.0)
    assert des.status == "unknown" and not des.certified
    cli, toml = des.message_in("cli"), des.message_in("toml")
    assert "NumericalError" in cli and "--solver SCS" in cli
    assert "--speed 0.3" in cli and "--condition 1000.0" in cli and "--payload" in cli and "--alpha 1.0" in cli
    assert "[design] speed = 0.3" in toml and "[design] condition = 1000.0" in toml
