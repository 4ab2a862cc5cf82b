"""Controllers: pole placement, the two inner-loop identities, scheduling, validation."""

import numpy as np
import pytest

import ctpdc
from ctpdc.control import (PAPER_CLASSICAL_K, ComputedTorque, PDCComputedTorque, cancelling_design, choose_nodes,
                           error_system, paper_classical_gain)
from ctpdc.embedding import Domain
from ctpdc.errors import InputError

ROBOTS = ["rr", "double_pendulum", "ur5", "panda"]


def _states(robot, rng, count, scale=0.5):
    """Random (q, v, q_d, v_d, a_d) inside the limits (velocities at ``scale`` of the limit)."""
    q, v = robot.random_states(count, rng, velocity_scale=scale)
    qd, vd = robot.random_states(count, rng, velocity_scale=scale)
    ad = rng.uniform(-2, 2, (count, robot.n))
    return q, v, qd, vd, ad


def _poles(n, rng):
    """2n distinct stable poles, complex ones in conjugate pairs."""
    out = []
    while len(out) < 2 * n:
        if len(out) <= 2 * n - 2 and rng.random() < 0.5:
            re, im = -rng.uniform(1, 10), rng.uniform(0.5, 8)
            out += [complex(re, im), complex(re, -im)]
        else:
            out.append(complex(-rng.uniform(1, 10), 0))
    return np.array(out)


@pytest.mark.parametrize("name", ROBOTS)
def test_from_poles_places_exactly_the_requested_poles(robots, rng, name):
    robot = robots[name]
    n = robot.n
    A0, B = error_system(n)
    for _ in range(3):
        poles = _poles(n, rng)
        ct = ComputedTorque.from_poles(robot, poles)
        eig = np.linalg.eigvals(A0 + B @ ct.F)      # recomputed in numpy, independently of scipy
        assert np.allclose(np.sort_complex(eig), np.sort_complex(poles), atol=1e-7 * np.abs(poles).max())


def test_paper_gain_has_the_paper_poles(robots):
    F = paper_classical_gain()
    assert np.array_equal(F, -PAPER_CLASSICAL_K) and np.array_equal(ComputedTorque.paper_gain(), F)
    A0, B = error_system(2)
    eig = np.sort_complex(np.linalg.eigvals(A0 + B @ F))
    want = np.sort_complex(np.array([-6 + 6j, -6 - 6j, -3 + 3j, -3 - 3j]))
    assert np.allclose(eig, want, atol=2e-3)        # the paper prints K to 4 decimals
    assert np.allclose(ComputedTorque.paper(robots["rr"]).F, F)
    with pytest.raises(InputError, match="n = 2"):
        ComputedTorque.paper(robots["ur5"])


@pytest.mark.parametrize("name", ROBOTS)
def test_classical_law_gives_edd_equal_u(robots, rng, name):
    """τ = M(a_d − u) + N ⇒ M q̈ + N = τ with q̈ = a_d − u, i.e. ë = u (checked with the
    independently assembled M(q), N(q, v) and Pinocchio's ABA)."""
    robot = robots[name]
    ct = ComputedTorque.from_poles(robot, _poles(robot.n, rng))
    for q, v, qd, vd, ad in zip(*_states(robot, rng, 5)):
        tau = ct.torque(q, v, qd, vd, ad).copy()
        u = ct.last_u.copy()
        assert np.allclose(u, ct.F @ np.r_[qd - q, vd - v], rtol=1e-12, atol=1e-12)
        M, N = robot.mass_matrix(q), robot.nonlinear_effects(q, v)
        assert np.allclose(M @ (ad - u) + N, tau, rtol=1e-10, atol=1e-9)
        qdd = robot.forward_dynamics(q, v, tau)
        edd = ad - qdd
        assert np.allclose(edd, u, rtol=1e-8, atol=1e-8 * (1 + np.abs(u).max()))


def _box(robot):
    return Domain.from_robot(robot)


@pytest.fixture(scope="module")
def standins(robots):
    """Affine stand-in designs (exact cancellation) for several robots, vertex for rr."""
    out = {}
    rng = np.random.default_rng(7)
    for name in ROBOTS:
        r = robots[name]
        F = ComputedTorque.from_poles(r, _poles(r.n, rng)).F
        out[name] = cancelling_design(r, _box(r), F, kind="affine", samples=1500, seed=1)
    out["rr-vertex"] = cancelling_design(robots["rr"], _box(robots["rr"]), paper_classical_gain(), kind="vertex")
    return out


@pytest.mark.parametrize("name", ROBOTS + ["rr-vertex"])
def test_proposed_law_error_identity(robots, standins, rng, name):
    """τ = M a_d − u + N(x_d) ⇒ M(q) ë = u − (N(q_d, v_d) − N(q, v)), with q̈ from ABA."""
    robot = robots[name.split("-")[0]]
    design = standins[name]
    ctrl = PDCComputedTorque(robot, design, node_tol=1e-9)   # θ checked against factorize's
    q, v, qd, vd, ad = _states(robot, rng, 4, scale=0.3)
    for k in range(4):
        tau = ctrl.torque(q[k], v[k], qd[k], vd[k], ad[k]).copy()
        u = ctrl.last_u.copy()
        edd = ad[k] - robot.forward_dynamics(q[k], v[k], tau)
        M = robot.mass_matrix(q[k])
        dN = robot.nonlinear_effects(qd[k], vd[k]) - robot.nonlinear_effects(q[k], v[k])
        lhs, rhs = M @ edd, u - dN
        assert np.allclose(lhs, rhs, rtol=1e-8, atol=1e-8 * (1 + np.abs(rhs).max()))
        # θ is the factorization's, and the stand-in cancels: M ë = F_lin ē
        fac = ctpdc.factorize(robot, q[k], v[k], qd[k], vd[k])
        theta = design.model.parameters(fac.N1, fac.N2)
        span = design.model.upper - design.model.lower
        assert np.max(np.abs(ctrl.last_theta - theta) / span) < 1e-8
        if not ctrl.out_of_domain:
            eb = np.r_[qd[k] - q[k], vd[k] - v[k]]
            assert np.allclose(lhs, design.F_lin @ eb, rtol=1e-7, atol=1e-7 * (1 + np.abs(lhs).max()))


def test_vertex_weights_and_gain_match_plain_sums(robots, standins, rng):
    robot = robots["rr"]
    vd_design, aff_design = standins["rr-vertex"], standins["rr"]
    ctrl = PDCComputedTorque(robot, vd_design)
    model = vd_design.model
    # same F_lin for an affine stand-in on rr: both cancel exactly, so torques agree
    aff = cancelling_design(robot, _box(robot), paper_classical_gain(), kind="affine")
    ctrl_aff = PDCComputedTorque(robot, aff)
    assert aff_design is not aff
    for q, v, qd, vd, ad in zip(*_states(robot, rng, 6, scale=0.5)):
        F = ctrl.gain(q, v, qd, vd)
        theta = ctrl.last_theta.copy()
        w = model.weights(theta)
        assert np.allclose(ctrl.last_weights, w, atol=1e-13)
        assert abs(w.sum() - 1) < 1e-12 and np.all(w >= 0)
        plain = sum(w[j] * vd_design.F[j] for j in range(len(w)))     # plain loop over vertices
        assert np.allclose(F, plain, atol=1e-10)
        tau = ctrl.torque(q, v, qd, vd, ad).copy()
        assert np.allclose(ctrl.last_u, F @ np.r_[qd - q, vd - v], atol=1e-10)
        tau_aff = ctrl_aff.torque(q, v, qd, vd, ad).copy()
        assert np.allclose(tau, tau_aff, rtol=1e-9, atol=1e-9)
        # affine gain: F(θ) = F[0] + Σ θ_k F[k+1]
        Fa = ctrl_aff.gain(q, v, qd, vd)
        th = ctrl_aff.last_theta
        assert np.allclose(Fa, aff.F[0] + np.tensordot(th, aff.F[1:], axes=1), atol=1e-10)


def test_out_of_domain_flag(robots, standins):
    robot = robots["rr"]
    ctrl = PDCComputedTorque(robot, standins["rr-vertex"])
    z, a = np.zeros(2), np.zeros(2)
    ctrl.torque(np.array([0.3, -0.2]), np.array([1.0, 0.5]), np.array([0.1, 0.2]), z, a)
    assert not ctrl.out_of_domain
    ctrl.torque(np.array([0.3, -0.2]), np.array([6.0, 0.5]), np.array([0.1, 0.2]), z, a)  # |v| > 5
    assert ctrl.out_of_domain
    assert np.all(np.isfinite(ctrl.last_u)) and np.all(np.isfinite(ctrl.last_weights))
    # a tube: the error box is part of the domain
    dom = _box(robot)
    tube = dom.tube(np.array([[-0.5, -0.5], [0.5, 0.5]]), np.array([[-1, -1], [1, 1]]), 0.3, 1.0)
    d = standins["rr-vertex"]
    tdesign = type(d)(d.gain_kind, d.F, d.model, d.P, tube, d.F_lin)
    tc = ctrl.__class__(robot, tdesign, nodes=ctrl.nodes)
    tc.torque(np.array([0.1, 0.1]), z, np.array([0.2, 0.2]), z, a)
    assert not tc.out_of_domain
    tc.torque(np.array([0.1, 0.1]), z, np.array([0.45, 0.2]), z, a)   # |e1| = 0.35 > 0.3
    assert tc.out_of_domain


def test_choose_nodes_meets_its_tolerance_on_fresh_states(robots, standins):
    robot = robots["ur5"]
    d = standins["ur5"]
    m, err = choose_nodes(robot, d.model, d.domain, tol=1e-7, samples=60, seed=3)
    assert err <= 1e-7
    rng = np.random.default_rng(99)
    q, v, qd, vd = d.domain.sample(40, rng)
    ref = ctpdc.factorize_batch(robot, q, v, qd, vd)
    fix = ctpdc.factorize_batch(robot, q, v, qd, vd, nodes=m)
    span = d.model.upper - d.model.lower
    e = np.abs(d.model.parameters(fix.N1, fix.N2) - d.model.parameters(ref.N1, ref.N2)) / span
    assert e.max() < 1e-5          # held-out states: within a small factor of the tolerance
    if m > 4:                      # and the next smaller candidate would not have met it
        from ctpdc.control.pdc import NODE_CANDIDATES
        smaller = NODE_CANDIDATES[NODE_CANDIDATES.index(m) - 1]
        q, v, qd, vd = d.domain.sample(60, np.random.default_rng(3))
        ref = ctpdc.factorize_batch(robot, q, v, qd, vd)
        fs = ctpdc.factorize_batch(robot, q, v, qd, vd, nodes=smaller)
        es = np.abs(d.model.parameters(fs.N1, fs.N2) - d.model.parameters(ref.N1, ref.N2)) / span
        assert es.max() > 1e-7


@pytest.mark.parametrize("kind", ["classical", "pdc"])
def test_non_finite_or_misshaped_input_raises(robots, standins, kind):
    robot = robots["rr"]
    ctrl = ComputedTorque.paper(robot) if kind == "classical" else PDCComputedTorque(robot, standins["rr"])
    ok = np.zeros(2)
    for bad_at in range(5):
        args = [ok.copy() for _ in range(5)]
        args[bad_at][1] = np.nan if bad_at % 2 else np.inf
        with pytest.raises(InputError, match="non-finite"):
            ctrl.torque(*args)
    with pytest.raises(InputError, match="shape"):
        ctrl.torque(np.zeros(3), ok, ok, ok, ok)
    with pytest.raises(InputError, match="shape"):
        ctrl.torque(0.0, ok, ok, ok, ok)
    with pytest.raises(InputError, match="shape"):
        ctrl.torque(ok[:, None], ok, ok, ok, ok)                 # (n, 1): n values, but not a vector
    tau = ctrl.torque([0.1, 0.2], ok, ok, ok, ok)      # lists are accepted
    assert tau.shape == (2,) and np.all(np.isfinite(tau))
    tau = tau.copy()
    np.testing.assert_array_equal(ctrl.torque(np.array([0.1, 0.2]), ok, ok, ok, ok), tau)
    np.testing.assert_array_equal(ctrl.torque(np.array([1, 2]), ok, ok, ok, ok),      # integers too
                                  ctrl.torque(np.array([1.0, 2.0]), ok, ok, ok, ok))
    np.testing.assert_array_equal(ctrl.torque(np.array([0.1, 9.0, 0.2])[::2], ok, ok, ok, ok), tau)   # a strided view
    with pytest.raises(InputError, match="real vector"):
        ctrl.torque(np.array([1j, 0]), ok, ok, ok, ok)


def test_gain_validation(robots, standins):
    robot = robots["rr"]
    with pytest.raises(InputError, match="Hurwitz"):
        ComputedTorque(robot, PAPER_CLASSICAL_K)            # the paper's sign: unstable with e = q_d − q
    with pytest.raises(InputError, match="shape"):
        ComputedTorque(robot, np.zeros((2, 2)))
    with pytest.raises(InputError, match="poles"):
        ComputedTorque.from_poles(robot, [-1, -2, -3])
    with pytest.raises(InputError, match="negative real part"):
        ComputedTorque.from_poles(robot, [-1, -2, -3, 1])
    d = standins["rr"]
    bad = type(d)("vertex", d.F, d.model, d.P, d.domain, d.F_lin)   # affine F declared as vertex
    with pytest.raises(InputError, match="vertex design needs F of shape"):
        PDCComputedTorque(robot, bad)
    with pytest.raises(InputError, match="gain_kind"):
        PDCComputedTorque(robot, type(d)("spline", d.F, d.model, d.P, d.domain, d.F_lin))
    with pytest.raises(InputError, match="n = 2 joints"):
        PDCComputedTorque(robots["ur5"], d)


def test_reduced_model_parameters_and_affine_gain(robots, standins, rng):
    """θ = L z + c with a general L (fewer parameters than scheduled entries) and c ≠ 0."""
    from ctpdc.embedding import ConvexModel

    robot = robots["ur5"]
    base = standins["ur5"].model
    q_ent = len(base.entries)
    p = 5
    L = rng.standard_normal((p, q_ent)) / q_ent
    c = rng.standard_normal(p)
    z_lo, z_hi = base.lower, base.upper
    mid, rad = L @ (0.5 * (z_lo + z_hi)) + c, np.abs(L) @ (0.5 * (z_hi - z_lo))
    G = rng.standard_normal((p, 2 * robot.n, 2 * robot.n))
    G[:, :robot.n] = 0.0       # A(θ) keeps its upper block [0 I] (controller_spec checks it)
    model = ConvexModel(n=robot.n, A_const=base.A_const.copy(), G=G, lower=mid - rad, upper=mid + rad,
                        names=tuple(f"theta{k}" for k in range(p)), entries=base.entries.copy(), L=L, c=c)
    F = rng.standard_normal((p + 1, robot.n, 2 * robot.n))
    d = type(standins["ur5"])("affine", F, model, np.eye(2 * robot.n), standins["ur5"].domain, None)
    ctrl = PDCComputedTorque(robot, d)
    assert not ctrl.exact                      # a random model does not represent the dynamics: θ is the rule's
    for qq, vv, qd, vd, _ in zip(*_states(robot, rng, 4, scale=0.3)):
        Fg = ctrl.gain(qq, vv, qd, vd)
        fac = ctpdc.factorize(robot, qq, vv, qd, vd)
        th = model.parameters(fac.N1, fac.N2)
        assert not ctrl.out_of_domain
        assert np.allclose(ctrl.last_theta, th, atol=1e-9 * (1 + np.abs(th).max()))
        assert np.allclose(Fg, F[0] + np.tensordot(th, F[1:], axes=1), atol=1e-8)


# ----------------------------------------------------------------- against an independent computation
DATA = __import__("pathlib").Path(__file__).parent / "data"


@pytest.fixture(scope="module")
def rr_designs():
    """Design files of the rr arm: a vertex design (``ctpdc design rr``) and a cube (affine) one."""
    return {kind: ctpdc.load_design(DATA / f) for kind, f in
            (("vertex", "design_v1_rr_cli.json"), ("affine", "design_v1_rr_cube_stored.json"))}


def _expected_torque(robot, design, q, v, qd, vd, ad, *, clip=True):
    """(τ, θ): τ = M(q) a_d − F(θ) ē + N(q_d, v_d), θ (unclipped) from the adaptive
    ctpdc.factorize and F from Design.gain at θ clipped into the box when ``clip`` (as the
    controller does), else at θ itself."""
    fac = ctpdc.factorize(robot, q, v, qd, vd)
    theta = design.model.parameters(fac.N1, fac.N2)
    F = design.gain(np.clip(theta, design.model.lower, design.model.upper) if clip else theta)
    return robot.mass_matrix(q) @ ad - F @ np.r_[qd - q, vd - v] + robot.nonlinear_effects(qd, vd), theta


@pytest.mark.parametrize("kind", ["vertex", "affine"])
def test_torque_equals_the_formula_with_the_designs_gain(robots, rr_designs, kind):
    robot, design = robots["rr"], rr_designs[kind]
    ctrl = PDCComputedTorque(robot, design, node_tol=1e-9)   # θ checked against factorize's
    rng = np.random.default_rng(21)
    q, v, qd, vd = design.domain.sample(30, rng)
    ad = rng.uniform(-2, 2, (30, 2))
    v[20:] *= 1.8                                   # some of the last ten leave the velocity box
    clipped = 0
    for k in range(30):
        tau = ctrl.torque(q[k], v[k], qd[k], vd[k], ad[k]).copy()
        want, theta = _expected_torque(robot, design, q[k], v[k], qd[k], vd[k], ad[k])
        np.testing.assert_allclose(tau, want, rtol=0, atol=1e-9 * (1 + np.abs(want).max()))
        outside = bool(np.any((theta < design.model.lower) | (theta > design.model.upper)))
        assert ctrl.out_of_domain == (outside or not design.domain.contains(q[k], v[k], qd[k], vd[k]))
        if kind == "affine" and outside:            # Design.gain extrapolates an affine F(θ), the controller clips
            clipped += 1
            free, _ = _expected_torque(robot, design, q[k], v[k], qd[k], vd[k], ad[k], clip=False)
            assert np.abs(free - tau).max() > 1e-6
    assert kind == "vertex" or clipped > 0
    assert sum(not design.domain.contains(*x) for x in zip(q, v, qd, vd)) > 0


@pytest.fixture(scope="module")
def rr_accel_design(robots):
    """An acceleration-law cube design for RR at 1 kHz (box with |v| <= 7.5 rad/s; 0.3 s)."""
    from ctpdc.embedding.acceleration import acceleration_bounds

    r = robots["rr"]
    v = 7.5 * np.ones(2)
    dom = Domain.from_robot(r, v_lower=-v, v_upper=v)
    b = acceleration_bounds(r, dom, samples=4096, validate=4096, seed=0)
    d = ctpdc.design(r, domain=dom, bounds=b, law="acceleration", rate=1000.0, alpha=0.5, formulation="cube")
    assert d.certified, d.message
    return d


def test_acceleration_design_runs_the_acceleration_law(robots, rr_accel_design):
    """An acceleration design: τ = M(q)(a_d − F(θ) ē) + N(q_d, v_d) with θ from numpy's solve of
    M(q)⁻¹[N1 N2] (factorize, robot.mass_matrix) and F from Design.gain; ë = u − M⁻¹(N(x_d) − N(x))
    by ABA."""
    robot, design = robots["rr"], rr_accel_design
    ctrl = PDCComputedTorque(robot, design, node_tol=1e-9)   # θ checked against factorize's
    assert design.law == "acceleration" and ctrl.law.name == "acceleration" and ctrl.rate == 1000.0
    rng = np.random.default_rng(4)
    q, v, qd, vd = design.domain.sample(10, rng)
    ad = rng.uniform(-2, 2, (10, 2))
    span = design.model.upper - design.model.lower
    for k in range(10):
        tau = ctrl.torque(q[k], v[k], qd[k], vd[k], ad[k]).copy()
        u = ctrl.last_u.copy()
        f = ctpdc.factorize(robot, q[k], v[k], qd[k], vd[k])
        M = robot.mass_matrix(q[k])
        G = np.linalg.solve(M, np.hstack([f.N1, f.N2]))
        e = design.model.entries
        theta = -np.stack([G[:, :2], G[:, 2:]])[e[:, 0], e[:, 1], e[:, 2]]
        np.testing.assert_allclose(ctrl.last_theta, theta, rtol=0, atol=1e-9 * span.max())
        eb = np.r_[qd[k] - q[k], vd[k] - v[k]]
        np.testing.assert_allclose(u, design.gain(theta) @ eb, rtol=1e-9, atol=1e-9)
        want = M @ (ad[k] - design.gain(theta) @ eb) + robot.nonlinear_effects(qd[k], vd[k])
        np.testing.assert_allclose(tau, want, rtol=1e-12, atol=1e-9 * (1 + np.abs(want).max()))
        edd = ad[k] - robot.forward_dynamics(q[k], v[k], tau)
        dN = robot.nonlinear_effects(qd[k], vd[k]) - robot.nonlinear_effects(q[k], v[k])
        np.testing.assert_allclose(edd, u - np.linalg.solve(M, dN), rtol=1e-8, atol=1e-8 * (1 + np.abs(u).max()))


def test_acceleration_law_with_joint_damping(robots):
    """Damping enters N2 before M⁻¹ (θ from M⁻¹(N2 + D)): the controller's θ equals numpy's."""
    from ctpdc.embedding.acceleration import acceleration_bounds

    r = ctpdc.load_robot("rr", damping=0.3)
    v = 5.0 * np.ones(2)
    dom = Domain.from_robot(r, v_lower=-v, v_upper=v)
    b = acceleration_bounds(r, dom, samples=1024, validate=0, seed=0)
    des = ctpdc.design(r, domain=dom, bounds=b, law="acceleration", alpha=0.5, formulation="cube")
    ctrl = PDCComputedTorque(r, des, node_tol=1e-9)   # θ checked against factorize's
    rng = np.random.default_rng(3)
    for q, vv, qd, vd in zip(*dom.sample(5, rng)):
        ctrl.torque(q, vv, qd, vd, np.zeros(2))
        f = ctpdc.factorize(r, q, vv, qd, vd)          # N2 includes the damping
        theta = des.model.parameters(f.N1, f.N2, r.mass_matrix(q))
        np.testing.assert_allclose(ctrl.last_theta, theta, rtol=0, atol=1e-9 * (1 + np.abs(theta).max()))


def test_a_designs_law_is_the_controllers(robots, rr_designs, rr_accel_design):
    """The certificate holds for the design's law only: another explicit law is an error."""
    robot = robots["rr"]
    assert PDCComputedTorque(robot, rr_designs["vertex"]).law.name == "torque"
    assert PDCComputedTorque(robot, rr_designs["vertex"], law="torque").law.name == "torque"
    with pytest.raises(InputError, match="certified for the 'torque' law"):
        PDCComputedTorque(robot, rr_designs["vertex"], law="acceleration")
    with pytest.raises(InputError, match="certified for the 'acceleration' law"):
        PDCComputedTorque(robot, rr_accel_design, law="torque")
    with pytest.raises(InputError, match="law must be one of 'torque', 'acceleration'"):
        PDCComputedTorque(robot, rr_designs["vertex"], law="velocity")


@pytest.mark.parametrize("name", ["rr", "ur5"])
def test_out_of_domain_is_the_domains_membership(robots, standins, name):
    """out_of_domain ⟺ the state leaves Domain.contains or θ leaves the model's box, for the box
    and for a tube (the controller's rows are the domain's unit coordinates)."""
    robot = robots[name]
    d = standins[name]
    box = d.domain
    mid = 0.5 * (box.q_lower + box.q_upper)
    tube = box.tube(np.stack([mid - 0.3, mid + 0.3]), np.stack([-0.5 * box.v_upper, 0.5 * box.v_upper]), 0.2, 0.8)
    rng = np.random.default_rng(8)
    for dom in (box, tube):
        ctrl = PDCComputedTorque(robot, type(d)(d.gain_kind, d.F, d.model, d.P, dom, d.F_lin), nodes=12)
        q, v, qd, vd = dom.sample(40, rng)
        widen = rng.uniform(0.8, 1.25, (4, 40, robot.n))   # about half the states leave the domain
        q, v, qd, vd = mid + (q - mid) * widen[0], v * widen[1], mid + (qd - mid) * widen[2], vd * widen[3]
        seen = set()
        for k in range(40):
            ctrl.torque(q[k], v[k], qd[k], vd[k], np.zeros(robot.n))
            th = ctrl.last_theta
            want = not dom.contains(q[k], v[k], qd[k], vd[k]) or bool(np.any((th < d.model.lower) |
                                                                               (th > d.model.upper)))
            assert ctrl.out_of_domain == want
            seen.add(want)
        assert seen == {True, False}


@pytest.mark.parametrize("name", ["rr-vertex", "panda", "rr-accel"])
def test_kernels_and_numpy_step_agree(robots, standins, rr_accel_design, monkeypatch, name):
    """The step with ctpdc._kernels (rule sums, M⁻¹[N1 N2], the schedule's product and the
    segment size in C) equals the numpy path: the same node counts, torques and θ to rounding,
    inside and outside the domain."""
    pytest.importorskip("ctpdc._kernels")
    import ctpdc.control.pdc as pdc_mod
    import ctpdc.dynamics as dyn_mod
    import ctpdc.scheduling as sched_mod

    robot = robots[name.split("-")[0]]
    design = rr_accel_design if name == "rr-accel" else standins[name]
    rng = np.random.default_rng(2)
    q, v, qd, vd = design.domain.sample(12, rng)
    shrink = np.geomspace(1.0, 1e-4, 12)[:, None]    # long and short segments: several node counts
    q, v = qd - shrink * (qd - q), vd - shrink * (vd - v)
    v[:3] *= 3.0                                      # and some states outside the domain
    states = list(zip(q, v, qd, vd, rng.uniform(-1, 1, q.shape)))

    def run(ctrl):
        out = []
        for s in states:
            tau = ctrl.torque(*s).copy()
            out.append((tau, ctrl.last_schedule.copy(), ctrl.last_nodes, ctrl.out_of_domain))
        return out

    fast = run(PDCComputedTorque(robot, design))
    for mod in (pdc_mod, dyn_mod, sched_mod):
        monkeypatch.setattr(mod, "_kernels", None)
    slow = run(PDCComputedTorque(robot, design))
    counts = set()
    for (a, ra, ma, oa), (b, rb, mb, ob) in zip(fast, slow):
        assert (ma, oa) == (mb, ob)
        counts.add(ma)
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12 * (1 + np.abs(a).max()))
        np.testing.assert_allclose(ra, rb, rtol=0, atol=1e-12)
    assert len(counts) > 1


def test_step_inputs_read_the_rows_through_a_layout(standins):
    """StepInputs: memberships of x through NN = W x (a random layout, constants on x[one]) and
    the extra rows equal memberships on NN itself plus E x."""
    from ctpdc.scheduling import Scheduler, StepInputs

    d = standins["rr-vertex"]
    sched = Scheduler.of(d.model, d.gain_kind, d.F)
    n, k = d.model.n, 11
    rng = np.random.default_rng(5)
    W = rng.standard_normal((2 * n * n, k))
    W[:, -1] = 0.0
    E = rng.standard_normal((3, k))
    plain, laid = sched.step(), sched.step(inputs=StepInputs(W, k - 1, E))
    for _ in range(5):
        x = rng.standard_normal(k)
        x[-1] = 1.0
        got = laid.memberships(x)
        np.testing.assert_allclose(got[:2 * d.model.p], plain.memberships(W @ x), rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(got[2 * d.model.p:], E @ x, rtol=1e-12, atol=1e-12)
    with pytest.raises(InputError, match="StepInputs"):
        sched.step(inputs=StepInputs(W[1:], 0))
    with pytest.raises(InputError, match="extra"):
        sched.step(inputs=StepInputs(W, 0, E[:, 1:]))


def test_a_joint_the_trajectory_holds_still_is_inside_the_tube_and_leaving_it_is_not(robots):
    """A tube whose desired range is a single point in a joint (q_d, v_d constant there): its unit
    coordinates are finite, a state on the trajectory is inside (not flagged, no clipping), and a
    desired position off that point is outside (Domain.contains agrees on both)."""
    import warnings
    from ctpdc.control import PDCComputedTorque, cancelling_design
    from ctpdc.embedding import Domain

    r = robots["rr"]
    t = np.linspace(0.0, 2 * np.pi, 400)
    qd = np.stack([0.5 * np.sin(t), np.full_like(t, 0.3)], 1)
    vd = np.stack([0.5 * np.cos(t), np.zeros_like(t)], 1)
    dom = Domain.from_robot(r).tube(qd, vd, 0.1, 0.5, a=np.zeros_like(qd))
    with warnings.catch_warnings():
        warnings.simplefilter("error")                       # no division by zero
        uc = dom.unit_coordinates()
    assert np.all(np.isfinite(uc.A)) and np.all(np.isfinite(uc.b))
    c = PDCComputedTorque(r, cancelling_design(r, dom, np.hstack([-36 * np.eye(2), -12 * np.eye(2)])))
    k = 10
    on = (qd[k] + np.array([0.02, -0.01]), vd[k] + 0.1, qd[k], vd[k])
    x = np.concatenate(on)
    assert np.all((uc.A @ x + uc.b > 0) & (uc.A @ x + uc.b < 1))
    c.torque(*on, np.zeros(2))
    assert not c.out_of_domain and np.all((c.last_schedule > 0) & (c.last_schedule < 1))
    off = (on[0], on[1], qd[k] + np.array([0.0, 1e-6]), vd[k])
    c.torque(*off, np.zeros(2))
    assert c.out_of_domain
    assert bool(dom.contains(*(np.atleast_2d(a) for a in on))[0])
    assert not bool(dom.contains(*(np.atleast_2d(a) for a in off))[0])
