"""Stage 1: robot models (closed form, derivatives, limits, options, errors)."""

import math
import pickle

import numpy as np
import pytest

import ctpdc
import rr_closed_form as cf
from conftest import ALL_ROBOTS


def test_rr_matches_closed_form_at_1000_states(robots):
    rr = robots["rr"]
    rng = np.random.default_rng(0)
    q = rng.uniform(-math.pi, math.pi, (1000, 2))
    v = rng.uniform(-5, 5, (1000, 2))
    for qi, vi in zip(q, v):
        np.testing.assert_allclose(rr.mass_matrix(qi), cf.mass_matrix(qi), rtol=0, atol=1e-10)
        np.testing.assert_allclose(rr.nonlinear_effects(qi, vi), cf.nonlinear_effects(qi, vi), rtol=0, atol=1e-10)


def test_rr_gravity_lies_in_the_plane_of_motion(robots):
    rr = robots["rr"]
    # q1 = 0: both links horizontal, the full gravity torque (m1 + m2) g a1 + m2 g a2
    tau = rr.nonlinear_effects(np.zeros(2), np.zeros(2))
    np.testing.assert_allclose(tau, [(cf.M1 + cf.M2) * cf.G * cf.A1 + cf.M2 * cf.G * cf.A2, cf.M2 * cf.G * cf.A2],
                               atol=1e-12)
    # q1 = pi/2: arm straight up, no gravity torque
    np.testing.assert_allclose(rr.nonlinear_effects(np.array([math.pi / 2, 0.0]), np.zeros(2)), 0, atol=1e-12)


@pytest.mark.parametrize("name", ALL_ROBOTS)
def test_mass_matrix_symmetric_positive_definite(robots, name):
    robot = robots[name]
    rng = np.random.default_rng(1)
    q, _ = robot.random_states(50, rng)
    for qi in q:
        M = robot.mass_matrix(qi)
        np.testing.assert_array_equal(M, M.T)
        assert np.linalg.eigvalsh(M)[0] > 0
    assert robot.check_mass_matrix(samples=100) > 0


@pytest.mark.parametrize("name", ["rr", "double_pendulum", "ur5", "panda", "kinova", "z1"])
def test_derivatives_match_finite_differences(robots, name):
    robot = robots[name]
    rng = np.random.default_rng(2)
    q, v = robot.random_states(3, rng)
    h = 1e-6
    for qi, vi in zip(q, v):
        dq, dv = robot.nonlinear_effects_derivatives(qi, vi)
        fd_q = np.column_stack([(robot.nonlinear_effects(qi + h * e, vi) - robot.nonlinear_effects(qi - h * e, vi)) / (2 * h)
                                for e in np.eye(robot.n)])
        fd_v = np.column_stack([(robot.nonlinear_effects(qi, vi + h * e) - robot.nonlinear_effects(qi, vi - h * e)) / (2 * h)
                                for e in np.eye(robot.n)])
        scale = 1 + max(np.abs(fd_q).max(), np.abs(fd_v).max())
        assert np.abs(dq - fd_q).max() / scale < 1e-6
        assert np.abs(dv - fd_v).max() / scale < 1e-6


def test_forward_dynamics_inverts_the_model(robots):
    """The plant: M q̈ + N + f_c ⊙ sign(v) = τ (xarm7's file has viscous damping and Coulomb friction 1 N m)."""
    for name in ["rr", "panda", "xarm7"]:
        robot = robots[name]
        rng = np.random.default_rng(3)
        q, v = robot.random_states(5, rng)
        for qi, vi in zip(q, v):
            tau = rng.normal(size=robot.n)
            a = robot.forward_dynamics(qi, vi, tau)
            coulomb = robot.coulomb_friction * np.sign(vi)
            np.testing.assert_allclose(robot.mass_matrix(qi) @ a + robot.nonlinear_effects(qi, vi) + coulomb,
                                       tau, atol=1e-9)
    np.testing.assert_array_equal(robots["xarm7"].coulomb_friction, np.ones(7))  # the file's <dynamics friction="1">


def test_damping_is_part_of_N(robots):
    x = robots["xarm7"]
    assert np.any(x.damping > 0)
    q = np.zeros(x.n)
    v = np.linspace(-1, 1, x.n)
    import pinocchio as pin
    expected = pin.rnea(x.model, x.model.createData(), q, v, np.zeros(x.n)) + x.damping * v
    np.testing.assert_allclose(x.nonlinear_effects(q, v), expected, atol=1e-12)


def test_every_builtin_has_finite_limits(robots):
    for name, r in robots.items():
        assert r.nq == r.nv == r.n == len(r.joint_names), name
        assert np.all(r.q_lower < r.q_upper), name
        assert np.all(r.v_limit > 0) and np.all(np.isfinite(r.v_limit)), name


def test_locked_joints_and_continuous_joints(robots):
    panda = robots["panda"]
    assert panda.n == 7 and all("finger" not in j for j in panda.joint_names)
    kinova = robots["kinova"]  # three continuous joints become angles
    assert kinova.nq == kinova.nv == 6
    assert any("continuous" in note for note in kinova.notes)
    np.testing.assert_allclose(kinova.q_lower[0], -math.pi)


def test_options_override_limits_and_gravity():
    r = ctpdc.load_robot("rr", velocity_limits=[2.0, 3.0], position_limits=[[-1, 1], [-2, 2]], gravity=[0, 0, 0])
    np.testing.assert_array_equal(r.v_limit, [2, 3])
    np.testing.assert_array_equal(r.q_lower, [-1, -2])
    np.testing.assert_allclose(r.nonlinear_effects(np.zeros(2), np.zeros(2)), 0, atol=1e-14)
    with pytest.raises(ctpdc.InputError, match="velocity_limits"):
        ctpdc.load_robot("rr", velocity_limits=[2.0, -1.0])
    with pytest.raises(ctpdc.InputError, match="position_limits"):
        ctpdc.load_robot("rr", position_limits=[[1, -1], [-2, 2]])


def test_lock_joint_at_value_matches_full_model():
    full = ctpdc.load_robot("rr")
    locked = ctpdc.load_robot("rr", lock_joints={"q2": 0.7})
    assert locked.n == 1
    # gravity torque of joint 1 with joint 2 held at 0.7 equals the full model's
    for q1 in (-1.0, 0.3, 2.0):
        np.testing.assert_allclose(locked.nonlinear_effects([q1], [0.0])[0],
                                   full.nonlinear_effects([q1, 0.7], [0.0, 0.0])[0], atol=1e-12)
        np.testing.assert_allclose(locked.mass_matrix([q1])[0, 0], full.mass_matrix([q1, 0.7])[0, 0], atol=1e-12)


def test_unknown_robot_lists_valid_names():
    with pytest.raises(ctpdc.UnknownRobotError) as info:
        ctpdc.load_robot("no_such_robot")
    msg = str(info.value)
    assert "no_such_robot" in msg and "rr" in msg and "panda" in msg and "\n" not in msg


def test_unknown_lock_joint_is_a_clear_error():
    with pytest.raises(ctpdc.InputError, match="nope"):
        ctpdc.load_robot("rr", lock_joints=["nope"])


def test_robot_pickles_by_rebuilding(robots):
    r = robots["panda"]
    r2 = pickle.loads(pickle.dumps(r))
    q = np.linspace(-0.5, 0.5, r.n)
    np.testing.assert_allclose(r2.mass_matrix(q), r.mass_matrix(q), atol=0)
    assert r2.joint_names == r.joint_names


def test_inertia_scale_scales_dynamics(robots):
    rr = robots["rr"]
    heavy = rr.with_inertia_scale(1.2)
    q, v = np.array([0.3, -0.4]), np.array([1.0, 2.0])
    np.testing.assert_allclose(heavy.mass_matrix(q), 1.2 * rr.mass_matrix(q), atol=1e-12)
    np.testing.assert_allclose(heavy.nonlinear_effects(q, v), 1.2 * rr.nonlinear_effects(q, v), atol=1e-12)


SINGULAR = """<?xml version="1.0"?>
<robot name="singular">
  <link name="base"/>
  <link name="l1"><inertial><origin xyz="0.5 0 0"/><mass value="1"/>
    <inertia ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"/></inertial></link>
  <link name="l2"><inertial><origin xyz="0 0 0"/><mass value="1"/>
    <inertia ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"/></inertial></link>
  <joint name="j1" type="revolute"><parent link="base"/><child link="l1"/><axis xyz="0 0 1"/>
    <limit lower="-1" upper="1" velocity="1" effort="1"/></joint>
  <joint name="j2" type="revolute"><parent link="l1"/><child link="l2"/><origin xyz="0.5 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-1" upper="1" velocity="1" effort="1"/></joint>
</robot>
"""


def test_singular_mass_matrix_is_a_clear_error(tmp_path):
    # the second link is a point mass on its own joint axis: M(q) is singular everywhere
    path = tmp_path / "singular.urdf"
    path.write_text(SINGULAR)
    robot = ctpdc.load_robot(path, allow=["point_masses"])
    with pytest.raises(ctpdc.ModelError, match="singular"):
        robot.check_mass_matrix(samples=10)
