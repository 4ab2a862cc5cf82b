"""Drive dynamics (armature, viscous and Coulomb friction) and <mimic> joints in the robot model.

Expected values come from the numbers written in tests/fixtures/drive_arm.urdf
(rotor inertia · gear ratio², Drake's reflected inertia) and from Pinocchio's
model without the drives, never from the code under test. Drake 1.51's
MultibodyPlant.CalcMassMatrix on the same fixture agrees with ctpdc's M(q) to
4.4e-16 at these 200 states (a one-off comparison; Drake is not a dependency).
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
from lxml import etree

import ctpdc
from ctpdc.errors import InputError, URDFError
from ctpdc.parallel import worker_robot
from ctpdc.robot import robot_from_options
from ctpdc.robot.registry import RobotEntry, example_robot_data_dir

FIXTURE = Path(__file__).parent / "fixtures" / "drive_arm.urdf"
# the fixture's drake:rotor_inertia [kg m^2 | kg] and drake:gear_ratio (j3: Drake's default ratio 1)
ROTOR = np.array([1.2e-4, 8e-5, 2e-3])
GEAR = np.array([100.0, 160.0, 1.0])
REFLECTED = ROTOR * GEAR ** 2  # 1.2, 2.048, 0.002
DAMPING = np.array([0.5, 0.3, 0.0])   # <dynamics damping>
COULOMB = np.array([0.2, 0.0, 0.0])   # <dynamics friction>


def _plain(tmp_path, text=None) -> Path:
    """The fixture without its <transmission> elements (no drive extension)."""
    root = etree.fromstring((text or FIXTURE.read_text()).encode())
    for t in root.findall("transmission"):
        root.remove(t)
    p = tmp_path / "plain.urdf"
    p.write_bytes(etree.tostring(root))
    return p


@pytest.fixture(scope="module")
def arm():
    return ctpdc.load_robot(FIXTURE)


def _states(robot, count, seed):
    rng = np.random.default_rng(seed)
    q, v = robot.random_states(count, rng)
    return q, v, rng.normal(size=(count, robot.n))


# -- armature --------------------------------------------------------------

def test_drake_extension_adds_the_reflected_inertia_to_M(arm, tmp_path):
    plain = ctpdc.load_robot(_plain(tmp_path))
    np.testing.assert_array_equal(plain.armature, 0.0)
    np.testing.assert_allclose(arm.armature, REFLECTED, rtol=1e-15)
    q, _, _ = _states(arm, 200, 0)
    for qi in q:
        np.testing.assert_allclose(arm.mass_matrix(qi), plain.mass_matrix(qi) + np.diag(REFLECTED), rtol=0, atol=1e-12)


def test_armature_option_gives_the_same_M_as_the_extension(arm, tmp_path):
    opt = ctpdc.load_robot(_plain(tmp_path), armature=REFLECTED.tolist())
    assert [d.armature_source for d in opt.drives.joints] == ["option"] * 3
    q, _, _ = _states(arm, 200, 1)
    for qi in q:
        np.testing.assert_allclose(opt.mass_matrix(qi), arm.mass_matrix(qi), rtol=0, atol=1e-12)
    # a scalar is every joint's; an option overrides the file
    both = ctpdc.load_robot(FIXTURE, armature=0.25)
    np.testing.assert_array_equal(both.armature, [0.25] * 3)


def test_pinocchio_algorithms_include_the_armature_consistently(arm, tmp_path):
    """crba: M + diag(a); rnea(q, v, q̈) gains a ⊙ q̈; aba inverts rnea; computeMinverse inverts M;
    computeRNEADerivatives: ∂τ/∂q, ∂τ/∂v unchanged, its M has the armature; N(q, v) unchanged."""
    plain = ctpdc.load_robot(_plain(tmp_path))
    m0, d0 = plain.model, plain.model.createData()
    m1, d1 = arm.model, arm.model.createData()
    q, v, a = _states(arm, 50, 2)
    for qi, vi, ai in zip(q, v, a):
        tau0 = pin.rnea(m0, d0, qi, vi, ai).copy()
        tau1 = pin.rnea(m1, d1, qi, vi, ai).copy()
        np.testing.assert_allclose(tau1, tau0 + REFLECTED * ai, rtol=0, atol=1e-12)
        np.testing.assert_allclose(pin.aba(m1, d1, qi, vi, tau1), ai, rtol=0, atol=1e-10)
        M1 = arm.mass_matrix(qi)
        Minv = pin.computeMinverse(m1, d1, qi)
        Minv = np.triu(Minv) + np.triu(Minv, 1).T
        np.testing.assert_allclose(Minv @ M1, np.eye(3), rtol=0, atol=1e-12)
        pin.computeRNEADerivatives(m0, d0, qi, vi, ai)
        pin.computeRNEADerivatives(m1, d1, qi, vi, ai)
        np.testing.assert_allclose(d1.dtau_dq, d0.dtau_dq, rtol=0, atol=1e-12)
        np.testing.assert_allclose(d1.dtau_dv, d0.dtau_dv, rtol=0, atol=1e-12)
        np.testing.assert_allclose(np.triu(d1.M) + np.triu(d1.M, 1).T, M1, rtol=0, atol=1e-12)
        # what the factorization uses: N and its derivatives do not see the armature
        np.testing.assert_allclose(arm.nonlinear_effects(qi, vi), plain.nonlinear_effects(qi, vi), atol=1e-12)
        for x, y in zip(arm.nonlinear_effects_derivatives(qi, vi), plain.nonlinear_effects_derivatives(qi, vi)):
            np.testing.assert_allclose(x, y, rtol=0, atol=1e-12)


# -- viscous and Coulomb friction -----------------------------------------

def test_damping_from_the_file_and_the_option_is_one_thing(arm):
    np.testing.assert_array_equal(arm.damping, DAMPING)
    np.testing.assert_array_equal(arm.model.damping, DAMPING)
    srcs = [d.damping_source for d in arm.drives.joints]
    assert srcs == ["urdf dynamics/@damping", "urdf dynamics/@damping", "none"]
    over = ctpdc.load_robot(FIXTURE, damping=[1.0, 2.0, 3.0])
    np.testing.assert_array_equal(over.damping, [1.0, 2.0, 3.0])
    q, v, _ = _states(arm, 5, 3)
    for qi, vi in zip(q, v):  # N = rnea(q, v, 0) + D v, and ∂N/∂v gains D
        expected = pin.rnea(over.model, over.model.createData(), qi, vi, np.zeros(3)) + np.array([1.0, 2.0, 3.0]) * vi
        np.testing.assert_allclose(over.nonlinear_effects(qi, vi), expected, atol=1e-12)
        dv_over = over.nonlinear_effects_derivatives(qi, vi)[1]
        dv_arm = arm.nonlinear_effects_derivatives(qi, vi)[1]
        np.testing.assert_allclose(dv_over - dv_arm, np.diag([1.0, 2.0, 3.0] - DAMPING), atol=1e-12)


def test_coulomb_friction_acts_in_the_plant_not_in_N(arm, tmp_path):
    np.testing.assert_array_equal(arm.coulomb_friction, COULOMB)
    assert arm.drives.joints[0].coulomb_source == "urdf dynamics/@friction"
    assert any("certificate does not cover" in n for n in arm.notes)
    none = ctpdc.load_robot(FIXTURE, coulomb_friction=0.0)
    q, v, _ = _states(arm, 20, 4)
    for qi, vi in zip(q, v):
        np.testing.assert_array_equal(arm.nonlinear_effects(qi, vi), none.nonlinear_effects(qi, vi))
        np.testing.assert_allclose(arm.coulomb_torque(vi), COULOMB * np.sign(vi), rtol=0, atol=0)
        np.testing.assert_allclose(arm.friction_torque(vi), DAMPING * vi + COULOMB * np.sign(vi), rtol=0, atol=1e-15)
        tau = np.array([1.0, -2.0, 3.0])
        a = arm.forward_dynamics(qi, vi, tau)
        lhs = arm.mass_matrix(qi) @ a + arm.nonlinear_effects(qi, vi) + COULOMB * np.sign(vi)
        np.testing.assert_allclose(lhs, tau, rtol=0, atol=1e-10)
    np.testing.assert_array_equal(arm.coulomb_torque(np.zeros(3)), 0.0)  # no stiction model


class _Hold:
    """A controller stub: a constant torque (the simulator's interface)."""

    name = "hold"
    out_of_domain = False

    def __init__(self, n, tau):
        self.n, self._tau, self.last_u = n, np.asarray(tau, float), np.zeros(n)

    def torque(self, q, v, qd, vd, ad):
        return self._tau.copy()


class _Still:
    n = 3

    def evaluate(self, t):
        z = np.zeros((len(t), 3))
        return z + [0.3, -0.2, 0.05], z, z


def test_simulator_plant_has_armature_and_coulomb_friction(arm):
    """One held period in the simulator equals RK4 on Robot.forward_dynamics (armature, D, f_c)."""
    from ctpdc.simulation import simulate

    tau = np.array([2.0, -1.0, 0.5])
    v0 = np.array([0.4, -0.3, 0.05])
    log = simulate(arm, _Hold(3, tau), _Still(), t_final=0.01, dt=0.005, control_rate=100.0, v0=v0)
    x = np.r_[log.q[0], log.v[0]]
    h = 0.005

    def f(x):
        return np.r_[x[3:], arm.forward_dynamics(x[:3], x[3:], tau)]

    for _ in range(2):
        k1 = f(x)
        k2 = f(x + h / 2 * k1)
        k3 = f(x + h / 2 * k2)
        k4 = f(x + h * k3)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    np.testing.assert_allclose(np.r_[log.q[1], log.v[1]], x, rtol=0, atol=1e-13)
    no_coulomb = simulate(ctpdc.load_robot(FIXTURE, coulomb_friction=0.0), _Hold(3, tau), _Still(),
                          t_final=0.01, dt=0.005, control_rate=100.0, v0=v0)
    assert abs(no_coulomb.v[1, 0] - log.v[1, 0]) > 1e-4  # 0.2 N m of friction on joint 1 shows


# -- sources, options, rebuilding ----------------------------------------------

def test_drives_report_what_was_read(arm):
    d = arm.drives
    assert [j.joint for j in d.joints] == ["j1", "j2", "j3"]
    assert [j.armature_source for j in d.joints] == ["urdf drake:rotor_inertia"] * 3
    assert [j.coulomb_source for j in d.joints] == ["urdf dynamics/@friction", "none", "none"]
    text = arm.drives_summary()
    assert "urdf drake:rotor_inertia" in text and "2.048" in text and "certificate" in text
    assert "drives:" in arm.summary()
    assert ctpdc.load_robot("rr").drives_summary().startswith("drives: none")


def test_options_round_trip_through_a_design_file_and_workers(arm):
    robot = ctpdc.load_robot(FIXTURE, armature=[0.1, 0.2, 0.3], damping=1.5, coulomb_friction=(0.0, 0.1, 0.0))
    stored = json.loads(json.dumps(dataclasses.asdict(robot.options)))  # what a design file holds
    for again in (robot_from_options(stored), worker_robot(robot.options)):
        np.testing.assert_array_equal(again.armature, [0.1, 0.2, 0.3])
        np.testing.assert_array_equal(again.damping, [1.5] * 3)
        np.testing.assert_array_equal(again.coulomb_friction, [0.0, 0.1, 0.0])
        q = np.array([0.1, -0.4, 0.05])
        np.testing.assert_array_equal(again.mass_matrix(q), robot.mass_matrix(q))
    old = {k: v for k, v in stored.items() if k not in ("armature", "damping", "coulomb_friction")}
    np.testing.assert_array_equal(robot_from_options(old).armature, arm.armature)  # designs before the options
    with pytest.raises(InputError, match="armature: expected a number >= 0"):
        robot_from_options({**stored, "armature": "heavy"})
    heavy = robot.with_inertia_scale(2.0)  # scales the links, not the drives
    np.testing.assert_array_equal(heavy.armature, robot.armature)


@pytest.mark.parametrize("kw, phrase", [
    ({"armature": [0.1, 0.2]}, "got 2 values for the 3 joints"),
    ({"armature": -0.1}, "armature: expected a number >= 0"),
    ({"damping": float("nan")}, "damping: expected"),
    ({"coulomb_friction": "1"}, "coulomb_friction: expected"),
    ({"coulomb_friction": [[1, 2, 3]]}, "coulomb_friction: expected"),
])
def test_bad_drive_options_are_one_line_errors(kw, phrase):
    with pytest.raises(InputError) as info:
        ctpdc.load_robot(FIXTURE, **kw)
    assert phrase in str(info.value) and "\n" not in str(info.value)


def test_registry_entries_may_give_drives(monkeypatch):
    from ctpdc.robot import model as model_mod

    rr = model_mod.get_entry("rr")
    entry = RobotEntry(**{**dataclasses.asdict(rr), "armature": (0.1, 0.2), "damping": 0.5})
    monkeypatch.setattr(model_mod, "builtin_robots", lambda: {"rr": entry})
    monkeypatch.setattr(model_mod, "get_entry", lambda name: entry)
    robot = ctpdc.load_robot("rr")
    np.testing.assert_array_equal(robot.armature, [0.1, 0.2])
    np.testing.assert_array_equal(robot.damping, [0.5, 0.5])
    np.testing.assert_array_equal(ctpdc.load_robot("rr", armature=0.0).armature, [0.0, 0.0])  # the option wins


def test_undeclared_drake_prefix_reads_as_declared(arm, tmp_path):
    p = tmp_path / "undeclared.urdf"
    p.write_text(FIXTURE.read_text().replace(' xmlns:drake="http://drake.mit.edu"', ""))
    np.testing.assert_array_equal(ctpdc.load_robot(p).armature, arm.armature)


# -- <mimic> joints ----------------------------------------------------------

MIMIC = FIXTURE.read_text().replace(
    '<limit lower="0" upper="0.1" effort="50" velocity="0.2"/>',
    '<limit lower="0" upper="0.1" effort="50" velocity="0.2"/><mimic joint="j2" multiplier="-0.05" offset="0.02"/>')


def test_mimic_follower_of_a_locked_leader_is_locked_with_it(tmp_path):
    p = tmp_path / "mimic.urdf"
    p.write_text(MIMIC)
    robot = ctpdc.load_robot(p, lock_joints={"j2": -1.2})
    assert robot.joint_names == ("j1",)
    x3 = -0.05 * -1.2 + 0.02  # multiplier x + offset = 0.08 m
    full = ctpdc.load_robot(_plain(tmp_path, FIXTURE.read_text()))
    ref = ctpdc.load_robot(_plain(tmp_path, FIXTURE.read_text()), lock_joints={"j2": -1.2, "j3": x3})
    assert any("'j3' mimics 'j2': locked with it at 0.08" in n for n in robot.notes)
    for q1 in (-1.0, 0.4, 2.0):
        np.testing.assert_allclose(robot.mass_matrix([q1]), ref.mass_matrix([q1]) + REFLECTED[0], atol=1e-12)
        np.testing.assert_allclose(robot.gravity_torque([q1]), full.gravity_torque([q1, -1.2, x3])[:1], atol=1e-12)


def test_mimic_follower_of_a_moving_leader_is_locked_at_its_default_with_a_note(tmp_path):
    p = tmp_path / "mimic.urdf"
    p.write_text(MIMIC)
    robot = ctpdc.load_robot(p)
    assert robot.joint_names == ("j1", "j2")
    note = next(n for n in robot.notes if "mimics" in n)
    assert "'j3' mimics 'j2', which moves: locked at 0" in note and "lock 'j2' too" in note
    with pytest.raises(URDFError, match=r"joint 'j3', mimic: follows 'j2' locked at 2: -0.08 is outside"):
        ctpdc.load_robot(p, lock_joints={"j2": 2.0})


def test_example_robot_data_panda_with_fingers_loads_with_a_note():
    robot = ctpdc.load_robot(example_robot_data_dir() / "panda_description/urdf/panda.urdf")
    assert robot.n == 8 and robot.joint_names[-1] == "panda_finger_joint1"
    note = next(n for n in robot.notes if "mimic" in n)
    assert "panda_finger_joint2" in note and "panda_finger_joint1" in note and "\n" not in note
    assert robot.check_mass_matrix(samples=20) > 0
    both = ctpdc.load_robot(example_robot_data_dir() / "panda_description/urdf/panda.urdf",
                            lock_joints={"panda_finger_joint1": 0.03})
    assert both.n == 7 and ("panda_finger_joint2", 0.03) in [tuple(x) for x in _locked(both)]


def _locked(robot):
    note = next(n for n in robot.notes if n.startswith("locked: "))
    return [(k, float(x)) for k, x in (p.split(" = ") for p in note[len("locked: "):].split(", "))]


def test_drive_of_a_locked_joint_is_dropped(arm):
    robot = ctpdc.load_robot(FIXTURE, lock_joints=["j3"])
    np.testing.assert_allclose(robot.armature, REFLECTED[:2], rtol=1e-15)
    assert math.isclose(robot.mass_matrix([0.1, 0.2])[1, 1] - arm.mass_matrix([0.1, 0.2, 0.0])[1, 1], 0.0,
                        abs_tol=1e-12)
