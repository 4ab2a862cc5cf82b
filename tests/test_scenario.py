"""The scenario layer: the run's control rate, and the CLI keeping a certified design."""

import numpy as np

import ctpdc
from ctpdc.cli import main
from ctpdc.scenario import closed_loop_speed, load_scenario, run_comparison

FAST = {"bounds.samples": 4096, "bounds.validate": 4096, "verify.samples": 1000}


def _rr_design():
    sc = load_scenario("rr", overrides=FAST)
    bounds = ctpdc.sector_bounds(sc.robot, sc.domain, samples=4096, validate=4096, n_jobs=1)
    return sc, ctpdc.design(sc.robot, law="torque", domain=sc.domain, bounds=bounds, alpha=0.5, mu=200.0, e0=sc.e0)


def test_closed_loop_speed_and_the_runs_rate():
    sc, d = _rr_design()
    fastest = closed_loop_speed(sc, d, points=11)
    # independent recomputation at one trajectory point
    r, n = sc.robot, sc.robot.n
    qd, vd, _ = sc.trajectory.evaluate(0.0)
    dq, dv = r.nonlinear_effects_derivatives(qd, vd)
    A = np.block([[np.zeros((n, n)), np.eye(n)], [-dq, -dv]])
    B = np.vstack([np.zeros((n, n)), np.eye(n)])
    F = ctpdc.PDCComputedTorque(r, d).gain(qd, vd, qd, vd)
    D = np.block([[np.eye(n), np.zeros((n, n))], [np.zeros((n, n)), np.linalg.inv(r.mass_matrix(qd))]])
    lam0 = np.abs(np.linalg.eigvals(D @ (A + B @ F))).max()
    assert fastest >= lam0 * (1 - 1e-9)
    # no silent raise: a continuous-time design runs at the config's rate, a given rate wins
    cmp = run_comparison(sc, d, t_final=0.5)
    assert cmp.control_rate == sc.config.simulate.control_rate and "[simulate] control_rate" in cmp.rate_source
    assert cmp.hold_ratio == cmp.fastest_mode / cmp.control_rate and not cmp.warnings
    k = (1 / cmp.control_rate) / cmp.dt
    assert abs(k - round(k)) < 1e-9 and cmp.dt <= sc.config.simulate.dt + 1e-15
    assert set(cmp.metrics) == {"classical", "proposed"} and not cmp.errors
    cmp = run_comparison(sc, d, t_final=0.2, rate=4000.0)
    assert cmp.control_rate == 4000.0 and cmp.rate_source == "given (--rate)"
    assert all(log.control_rate == 4000.0 for log in cmp.logs.values())


def test_failed_design_never_replaces_a_certified_one(tmp_path, capsys):
    out = tmp_path / "d.json"
    args = ["design", "rr", "--out", str(out), "--samples", "4096", "--verify-samples", "1000", "--jobs", "1", "--quiet"]
    assert main(args) == 0
    before = out.read_bytes()
    assert main(args + ["--mu", "1e-3"]) == 1
    assert out.read_bytes() == before and ctpdc.load_design(out).certified
    failed = ctpdc.load_design(tmp_path / "d.failed.json")
    assert not failed.certified and failed.status == "infeasible"
    assert "holds a certified design" in capsys.readouterr().out


FIXTURES = __import__("pathlib").Path(__file__).parent / "fixtures"


def test_default_initial_state_is_off_the_trajectory():
    """No q0, v0 anywhere: q(0) = q_d(0) − 0.05 per joint (clipped into the limits), v(0) = v_d(0);
    torque limits are the URDF's effort limits."""
    sc = load_scenario(str(FIXTURES / "drive_arm.urdf"))
    qd0, vd0, _ = sc.trajectory.evaluate(0.0)
    expected = np.clip(qd0 - 0.05, sc.robot.q_lower, sc.robot.q_upper)
    np.testing.assert_allclose(sc.q0, expected, atol=0)
    np.testing.assert_allclose(sc.v0, vd0, atol=0)
    assert "initial_error" in sc.initial_state
    assert sc.config.simulate.saturation == "effort_limits"
    sc2 = load_scenario(str(FIXTURES / "drive_arm.urdf"), overrides={"simulate.initial_error": [0.1, 0.0, 0.01]})
    np.testing.assert_allclose(sc2.q0, np.clip(qd0 - [0.1, 0.0, 0.01], sc.robot.q_lower, sc.robot.q_upper))


def test_robot_keys_reach_the_loaded_robot():
    sc = load_scenario(str(FIXTURES / "drive_arm.urdf"),
                       overrides={"robot.armature": [0.5, 0.25, 0.01], "robot.coulomb_friction": 0.0})
    np.testing.assert_array_equal(sc.robot.armature, [0.5, 0.25, 0.01])
    np.testing.assert_array_equal(sc.robot.coulomb_friction, [0.0, 0.0, 0.0])
    # M(q) gains exactly the armature on its diagonal
    base = ctpdc.load_robot(FIXTURES / "drive_arm.urdf", armature=0.0)
    q = np.array([0.3, -0.4, 0.05])
    np.testing.assert_allclose(sc.robot.mass_matrix(q) - base.mass_matrix(q), np.diag([0.5, 0.25, 0.01]),
                               atol=1e-12)


def test_design_scenario_rebuilds_the_stored_robot_and_a_differing_plant():
    from ctpdc.scenario import load_design_scenario

    class Stub:  # what load_design_scenario reads of a design
        robot = {"name": "gripper_arm", "load_options": {
            "source": str(FIXTURES / "gripper_arm.urdf"), "lock_joints": [["finger_joint1", None]]}}

    sc = load_design_scenario(Stub())
    assert sc.robot.n == 2 and sc.plant is None and sc.true_robot is sc.robot
    sc = load_design_scenario(Stub(), overrides={"robot.damping": 0.2})
    assert sc.robot.n == 2 and np.all(sc.robot.damping == 0) and np.all(sc.plant.damping == 0.2)
    assert sc.true_robot is sc.plant
