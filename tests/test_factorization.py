"""Stage 2: the exact factorization N(x_d) − N(x) = N1 e + N2 ė."""

import numpy as np
import pytest
from scipy.integrate import quad_vec

import ctpdc
from ctpdc.errors import InputError
from conftest import ALL_ROBOTS


def _identity_error(robot, f, q, v, qd, vd):
    """(‖N(x_d) − N(x) − N1 e − N2 ė‖, ‖N(x_d) − N(x)‖ + 1e-6): the identity recomputed
    independently from N itself."""
    dN = robot.nonlinear_effects(qd, vd) - robot.nonlinear_effects(q, v)
    return np.linalg.norm(dN - f.N1 @ (qd - q) - f.N2 @ (vd - v)), np.linalg.norm(dN) + 1e-6


@pytest.mark.parametrize("name", ALL_ROBOTS)
def test_identity_residual_over_full_limits(robots, name):
    robot = robots[name]
    rng = np.random.default_rng(10)
    q, v = robot.random_states(40, rng)
    qd, vd = robot.random_states(40, rng)
    for i in range(40):
        f = ctpdc.factorize(robot, q[i], v[i], qd[i], vd[i])
        err, scale = _identity_error(robot, f, q[i], v[i], qd[i], vd[i])
        assert err <= 1e-9 * scale, (name, i, err, f.nodes)
        assert f.converged
        assert f.residual == pytest.approx(err, abs=1e-9 * scale)


def test_ur5_long_segments_need_and_get_more_nodes(robots):
    ur5 = robots["ur5"]
    q = np.full(6, -6.0)
    qd = np.full(6, 6.0)
    q[2], qd[2] = -3.0, 3.0
    v, vd = -ur5.v_limit, ur5.v_limit
    f = ctpdc.factorize(ur5, q, v, qd, vd)
    assert f.nodes > 40 and f.converged
    assert f.relative_residual < 1e-9
    coarse = ctpdc.factorize(ur5, q, v, qd, vd, nodes=8)
    assert coarse.relative_residual > 1e-4  # a fixed small rule is not enough here (DESIGN §4)


@pytest.mark.parametrize("name", ["rr", "panda", "kinova"])
def test_factors_equal_an_independent_adaptive_quadrature(robots, name):
    robot = robots[name]
    rng = np.random.default_rng(11)
    q, v = robot.random_states(2, rng)
    qd, vd = robot.random_states(2, rng)
    for i in range(2):
        def jac(s):
            dq, dv = robot.nonlinear_effects_derivatives(q[i] + s * (qd[i] - q[i]), v[i] + s * (vd[i] - v[i]))
            return np.concatenate([dq.ravel(), dv.ravel()])
        ref, _ = quad_vec(jac, 0.0, 1.0, epsabs=1e-12, epsrel=1e-12)
        f = ctpdc.factorize(robot, q[i], v[i], qd[i], vd[i])
        got = np.concatenate([f.N1.ravel(), f.N2.ravel()])
        np.testing.assert_allclose(got, ref, atol=1e-8 * (1 + np.abs(ref).max()))


def test_factors_are_the_jacobians_on_the_diagonal(robots):
    panda = robots["panda"]
    q, v = panda.random_states(1, np.random.default_rng(12))
    f = ctpdc.factorize(panda, q[0], v[0], q[0], v[0])
    dq, dv = panda.nonlinear_effects_derivatives(q[0], v[0])
    np.testing.assert_allclose(f.N1, dq, atol=1e-10)
    np.testing.assert_allclose(f.N2, dv, atol=1e-10)
    assert f.residual == 0.0 or f.residual < 1e-12


def test_batch_equals_single(robots):
    robot = robots["z1"]
    rng = np.random.default_rng(13)
    q, v = robot.random_states(6, rng)
    qd, vd = robot.random_states(6, rng)
    batch = ctpdc.factorize_batch(robot, q, v, qd, vd)
    assert len(batch) == 6 and batch.N1.shape == (6, 6, 6)
    for i in range(6):
        f = ctpdc.factorize(robot, q[i], v[i], qd[i], vd[i])
        np.testing.assert_array_equal(batch.N1[i], f.N1)
        np.testing.assert_array_equal(batch.N2[i], f.N2)
        assert batch.nodes[i] == f.nodes
        assert batch[i].residual == pytest.approx(f.residual, abs=1e-15)


def test_tolerance_drives_the_node_count(robots):
    robot = robots["xarm7"]
    rng = np.random.default_rng(14)
    q, v = robot.random_states(1, rng)
    qd, vd = robot.random_states(1, rng)
    loose = ctpdc.factorize(robot, q[0], v[0], qd[0], vd[0], tol=1e-3)
    tight = ctpdc.factorize(robot, q[0], v[0], qd[0], vd[0], tol=1e-13)
    assert loose.nodes <= tight.nodes
    assert loose.error_estimate <= 1e-3 and tight.error_estimate <= 1e-13
    capped = ctpdc.factorize(robot, q[0], v[0], qd[0], vd[0], tol=1e-300, max_nodes=8)
    assert not capped.converged and capped.nodes <= 8


def test_bad_inputs_are_clear_errors(robots):
    rr = robots["rr"]
    z = np.zeros(2)
    with pytest.raises(ctpdc.InputError, match="q_d must have shape"):
        ctpdc.factorize(rr, z, z, np.zeros(3), z)
    with pytest.raises(ctpdc.InputError, match="non-finite values in v"):
        ctpdc.factorize(rr, z, np.array([np.nan, 0.0]), z, z)
    with pytest.raises(ctpdc.InputError, match="nodes"):
        ctpdc.factorize(rr, z, z, z, z, nodes=0)
    with pytest.raises(ctpdc.InputError, match="same number of rows"):
        ctpdc.factorize_batch(rr, np.zeros((2, 2)), np.zeros((2, 2)), np.zeros((3, 2)), np.zeros((2, 2)))


def test_one_joint_robot_and_other_input_forms(robots):
    """n = 1 (rr with its elbow locked): Pinocchio's (1, 1) derivative buffers are
    both C- and F-ordered. Lists and integer arrays give the float result."""
    one = ctpdc.load_robot("rr", lock_joints={"q2": 0.7})
    assert one.n == 1
    rng = np.random.default_rng(3)
    q, v = one.random_states(20, rng)
    qd, vd = one.random_states(20, rng)
    for i in range(20):
        f = ctpdc.factorize(one, q[i], v[i], qd[i], vd[i])
        err, scale = _identity_error(one, f, q[i], v[i], qd[i], vd[i])
        assert f.N1.shape == f.N2.shape == (1, 1)
        assert err <= 1e-9 * scale
    rr = robots["rr"]
    ref = ctpdc.factorize(rr, np.array([0.0, 1.0]), np.array([1.0, 0.0]), np.array([2.0, 0.0]),
                          np.array([0.0, -1.0]))
    for args in (([0, 1], [1, 0], [2, 0], [0, -1]),
                 (np.array([0, 1]), np.array([1, 0]), np.array([2, 0]), np.array([0, -1]))):
        f = ctpdc.factorize(rr, *args)
        np.testing.assert_array_equal(f.N1, ref.N1)
        np.testing.assert_array_equal(f.N2, ref.N2)
    with pytest.raises(ctpdc.InputError, match="real vectors"):
        ctpdc.factorize(rr, np.array([1j, 0]), np.zeros(2), np.zeros(2), np.zeros(2))
    with pytest.raises(ctpdc.InputError, match="non-finite values in q_d"):
        ctpdc.factorize(rr, np.zeros(2), np.zeros(2), np.array([np.inf, 0.0]), np.zeros(2))


@pytest.mark.parametrize("name", ["rr", "ur5", "panda"])
def test_results_do_not_share_the_work_space(robots, name):
    """factorize reuses preallocated buffers; what it returns must not change on the next call."""
    robot = robots[name]
    rng = np.random.default_rng(4)
    q, v = robot.random_states(2, rng)
    qd, vd = robot.random_states(2, rng)
    a = ctpdc.factorize(robot, q[0], v[0], qd[0], vd[0])
    kept = [x.copy() for x in (a.N1, a.N2, a.dN)]
    ctpdc.factorize(robot, q[1], v[1], qd[1], vd[1])
    ctpdc.factorize(robot, q[1], v[1], qd[1], vd[1], tol=1e-14)  # a longer, multi-pass call
    for x, y in zip((a.N1, a.N2, a.dN), kept):
        np.testing.assert_array_equal(x, y)


@pytest.mark.parametrize("name", ["rr", "ur5", "panda"])
def test_first_pass_uses_the_documented_node_counts(robots, name):
    """The hot path takes the first count from the inputs as lists (_nodes_for); it must
    agree with initial_nodes on the arrays, and the later counts with next_nodes."""
    from ctpdc.dynamics import initial_nodes, next_nodes
    robot = robots[name]
    rng = np.random.default_rng(5)
    q, v = robot.random_states(30, rng)
    qd, vd = robot.random_states(30, rng)
    first_pass = 0
    for i in range(30):
        f = ctpdc.factorize(robot, q[i], v[i], qd[i], vd[i])
        m = initial_nodes(qd[i] - q[i])
        counts = [m, next_nodes(m)]
        while counts[-1] < f.nodes:
            counts.append(next_nodes(counts[-1]))
        assert counts[-1] == f.nodes and f.evaluations == sum(counts), (i, counts, f.nodes, f.evaluations)
        first_pass += len(counts) == 2
    assert first_pass >= 15  # the common case is the one-pass path


def test_inputs_whose_travel_overflows_get_a_clear_error(robots):
    """Finite positions near 1e308 make Σ|q_d − q| overflow: an InputError naming it, not an
    OverflowError from the node count."""
    rr = robots["rr"]
    big = np.array([1e308, -1e308])
    with pytest.raises(InputError, match="overflows"):
        ctpdc.factorize(rr, big, np.zeros(2), -big, np.zeros(2))
    with pytest.raises(InputError, match="overflows"):
        ctpdc.factorization.initial_nodes(np.array([1e308, 1e308]))
