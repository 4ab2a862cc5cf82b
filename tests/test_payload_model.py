"""Issue #18's parameter model: the payload / scaled-link plant, ΔM and ΔN by Pinocchio's
regressor, the disturbance d and G of the true loop, and their bounds over a domain.

Expected values are independent of the code under test: a point mass's gravity torque in
closed form (RR) and as m g × lever arm from the link frame's placement (Panda); ΔM, ΔN by
CRBA/RNEA on a model whose inertias are the parameter error; ë of the true loop from the
payload robot's ABA under the acceleration law.
"""

import dataclasses

import numpy as np
import pinocchio as pin
import pytest

import ctpdc
from ctpdc.control.law import AccelerationLaw
from ctpdc.embedding import Domain
from ctpdc.embedding.payload import (Disturbance, ParameterSet, Payload, disturbance_bounds, disturbance_terms,
                                     parameter_model, parameter_set, parameter_vertices, point_mass_parameters,
                                     true_plant)
from ctpdc.errors import InputError
from ctpdc.synthesis.options import DesignOptions, OptionError

G = 9.81


@pytest.fixture(scope="module")
def panda():
    return ctpdc.load_robot("panda")


@pytest.fixture(scope="module")
def rr():
    return ctpdc.load_robot("rr")


@pytest.fixture(scope="module")
def rr_drives():
    """The RR with drives (armature in M, damping in N): they must stay the nominal's."""
    return ctpdc.load_robot("rr", armature=0.05, damping=0.2)


def _sets(robot):
    """Parameter sets covering each kind: payload only, payload with a com box, relative, both."""
    link = robot.flange
    return [ParameterSet(Payload(link, 0.0, 3.0)),
            ParameterSet(Payload(link, 0.5, 2.0, (0.02, -0.01, 0.05), (0.01, 0.02, 0.03))),
            ParameterSet(relative=0.2),
            ParameterSet(Payload(link, 0.0, 1.0, (0.1, 0.0, 0.0)), relative=0.1)]


# -- the plant ---------------------------------------------------------------------------
def test_flange_is_the_last_joints_child_link(panda, rr):
    assert panda.flange == "panda_link7"
    assert rr.flange == "link2"


def test_rr_payload_gravity_closed_form(rr):
    """m at the tip of link 2 (0.5 m along its x): g1 += m G (a1 c1 + a2 c12), g2 += m G a2 c12."""
    m = 1.7
    plant = rr.with_payload(m, (0.5, 0.0, 0.0))
    rng = np.random.default_rng(0)
    for q in rng.uniform(-np.pi, np.pi, (20, 2)):
        c1, c12 = np.cos(q[0]), np.cos(q[0] + q[1])
        want = rr.gravity_torque(q) + m * G * np.array([0.5 * c1 + 0.5 * c12, 0.5 * c12])
        np.testing.assert_allclose(plant.gravity_torque(q), want, rtol=1e-12, atol=1e-10)


def _lever_arm_gravity(robot, q, m, com, link):
    """τ_g of a point mass m at ``com`` in ``link``'s frame: −a_i · ((p − o_i) × m g) for each revolute
    joint between the base and the link (axis a_i = the joint frame's z, origin o_i), positions from
    the nominal model's kinematics."""
    model, data = robot.model, robot.model.createData()
    pin.forwardKinematics(model, data, q)
    pin.updateFramePlacements(model, data)
    p = data.oMf[model.getFrameId(link)].act(np.asarray(com, float))
    force = m * np.array(model.gravity.linear)
    out = np.zeros(robot.n)
    for i in model.supports[model.frames[model.getFrameId(link)].parentJoint][1:]:
        assert model.joints[i].shortname() == "JointModelRZ"  # the axis below is the frame's z
        o, a = data.oMi[i].translation, data.oMi[i].rotation[:, 2]
        out[i - 1] = -a @ np.cross(p - o, force)
    return out


@pytest.mark.parametrize("link, com", [(None, (0.0, 0.0, 0.0)), ("panda_link8", (0.03, -0.02, 0.1)),
                                       ("panda_hand_tcp", (0.0, 0.0, 0.0)), ("panda_link4", (0.1, 0.0, 0.0))])
def test_panda_payload_gravity_lever_arm(panda, link, com):
    m = 2.5
    plant = panda.with_payload(m, com, link)
    rng = np.random.default_rng(1)
    for q in rng.uniform(panda.q_lower, panda.q_upper, (10, panda.n)):
        want = panda.gravity_torque(q) + _lever_arm_gravity(panda, q, m, com, link or panda.flange)
        np.testing.assert_allclose(plant.gravity_torque(q), want, rtol=1e-11, atol=1e-10)


def test_plants_rebuild_and_keep_the_drives(rr_drives):
    plant = rr_drives.with_link_scales([1.2, 0.8]).with_payload(1.0, (0.5, 0, 0))
    again = ctpdc.robot.model.robot_from_options(dataclasses.asdict(plant.options))
    q, v = np.array([0.3, -0.4]), np.array([0.5, 1.0])
    np.testing.assert_allclose(again.mass_matrix(q), plant.mass_matrix(q), rtol=1e-14)
    np.testing.assert_array_equal(plant.armature, rr_drives.armature)
    np.testing.assert_array_equal(plant.damping, rr_drives.damping)
    masses = [plant.model.inertias[i].mass for i in (1, 2)]
    np.testing.assert_allclose(masses, [2.0 * 1.2, 2.0 * 0.8 + 1.0])
    # scales compose; the payload replaces the previous one
    assert plant.with_link_scales([0.5, 1.0]).options.link_scales == (0.6, 0.8)
    assert plant.with_payload(2.0).payload[0] == 2.0


def test_plant_input_errors(panda):
    with pytest.raises(ctpdc.robot.model.UnknownLinkError, match="panda_link8"):
        panda.with_payload(1.0, link="panda_lnk8")
    with pytest.raises(InputError, match="fixed to the base"):
        panda.with_payload(1.0, link="panda_link0")
    with pytest.raises(InputError, match="payload mass"):
        panda.with_payload(-1.0)
    with pytest.raises(InputError, match="link scales"):
        panda.with_link_scales([1.0, 2.0])


# -- the parameter set from the options --------------------------------------------------
def test_parameter_set_from_options(panda):
    o = DesignOptions(law="acceleration", payload_mass=(0.0, 3.0))
    ps = parameter_set(o, panda)
    assert ps.payload == Payload("panda_link7", 0.0, 3.0) and ps.relative is None
    o = DesignOptions(law="acceleration", payload_mass=(1.0, 2.0), payload_link="panda_link8",
                      payload_com=(0, 0, 0.05), payload_com_box=(0.01, 0.01, 0.02), inertia_error=0.1)
    ps = parameter_set(o, panda)
    assert ps.payload.com == (0.0, 0.0, 0.05) and ps.payload.com_box == (0.01, 0.01, 0.02) and ps.relative == 0.1
    lo, hi = ps.box(panda.n)
    np.testing.assert_allclose(lo, [1.0, -0.01, -0.01, 0.03] + [0.9] * 7)
    np.testing.assert_allclose(hi, [2.0, 0.01, 0.01, 0.07] + [1.1] * 7)
    assert ParameterSet.from_dict(ps.to_dict()) == ps


def test_parameter_set_unknown_link_names_the_option(panda):
    o = DesignOptions(law="acceleration", payload_mass=(0.0, 3.0), payload_link="panda_lnk8")
    with pytest.raises(OptionError) as exc:
        parameter_set(o, panda)
    assert exc.value.option == "payload_link"
    msg = exc.value.render("cli")
    assert msg.startswith("--payload-link:") and "'panda_link8'" in msg and "\n" not in msg
    with pytest.raises(OptionError, match="fixed to the base"):
        parameter_set(dataclasses.replace(o, payload_link="panda_link0"), panda)


def test_point_mass_parameters_match_pinocchio():
    rng = np.random.default_rng(2)
    m, c = rng.uniform(0.1, 3, 5), rng.normal(size=(5, 3))
    want = np.array([pin.Inertia(mi, ci, np.zeros((3, 3))).toDynamicParameters() for mi, ci in zip(m, c)])
    np.testing.assert_allclose(point_mass_parameters(m, c), want, rtol=1e-13, atol=1e-14)


def test_vertices_cover_the_box_corners(panda):
    ps = ParameterSet(Payload("panda_link7", 0.0, 3.0, (0, 0, 0.1), (0.01, 0, 0.02)))
    V = parameter_vertices(ps, panda.n)
    assert V.shape == (8, 11) and len({tuple(v) for v in V}) == 8
    assert np.all(ps.contains(V))
    big = parameter_vertices(ParameterSet(Payload("panda_link7", 0.0, 3.0, (0, 0, 0), (0.01, 0.01, 0.01)),
                                          relative=0.2), panda.n, cap=16)
    lo, hi = ParameterSet(Payload("panda_link7", 0.0, 3.0, (0, 0, 0), (0.01, 0.01, 0.01)), relative=0.2).box(7)
    assert len(big) == 16 and np.allclose(big[0], lo) and np.allclose(big[1], hi)


# -- ΔM, ΔN: regressor route against the model-difference routes ------------------------
def _error_model(robot, model, theta):
    """A copy of the robot's model whose inertias are the parameter error Δπ (no armature)."""
    err = pin.Model(robot.model)
    dpi = model.delta_pi(theta[None])[0].reshape(robot.n, 10)
    for i in range(1, err.njoints):
        # linear in the inertias: a negative mass (a scale below 1) is fine; no mass has no com
        err.inertias[i] = pin.Inertia.FromDynamicParameters(dpi[i - 1]) if dpi[i - 1, 0] else pin.Inertia.Zero()
    err.armature = np.zeros(robot.n)
    return err


@pytest.mark.parametrize("name", ["rr_drives", "panda"])
def test_regressor_route_equals_model_difference(name, request):
    robot = request.getfixturevalue(name)
    rng = np.random.default_rng(3)
    for ps in _sets(robot):
        model = parameter_model(robot, ps)
        for _ in range(3):
            theta = ps.sample(robot.n, 1, rng)[0]
            q = rng.uniform(robot.q_lower, robot.q_upper)
            v = rng.uniform(-robot.v_limit, robot.v_limit)
            t = disturbance_terms(robot, model, q[None], v[None], theta[None])
            # route 1: RNEA on the error model (ΔM's columns: RNEA(q, 0, e_j) − RNEA(q, 0, 0); Pinocchio
            # 4.1's CRBA returns garbage on M[0, 0] when a body's mass is negative, as a scale < 1 makes it)
            err = _error_model(robot, model, theta)
            data = err.createData()
            zero = np.zeros(robot.n)
            g = pin.rnea(err, data, q, zero, zero).copy()
            dM = np.array([pin.rnea(err, data, q, zero, e) - g for e in np.eye(robot.n)]).T
            dN = pin.rnea(err, data, q, v, zero)
            # route 2: the difference of the plant and the nominal (drives equal, so they cancel)
            plant = true_plant(robot, ps, theta)
            dM2 = plant.mass_matrix(q) - robot.mass_matrix(q)
            dN2 = plant.nonlinear_effects(q, v) - robot.nonlinear_effects(q, v)
            scale = max(1.0, np.abs(dM).max())
            np.testing.assert_allclose(dM2, dM, atol=1e-11 * scale)
            np.testing.assert_allclose(dN2, dN, atol=1e-10 * max(1.0, np.abs(dN).max()))
            Mt = robot.mass_matrix(q) + dM
            np.testing.assert_allclose(t.gain[0, 0], np.linalg.solve(Mt, dM), atol=1e-10)
            np.testing.assert_allclose(t.offset[0, 0], np.linalg.solve(Mt, dN), atol=1e-9 * max(1, np.abs(dN).max()))


# -- the true loop: ë = G z + d -------------------------------------------------------------
@pytest.mark.parametrize("name", ["rr_drives", "panda"])
def test_true_loop_identity(name, request):
    """The payload robot under the acceleration law τ = M0(q)(a_d − u) + N0(q_d, v_d): its
    ë = a_d − q̈ (ABA of the true plant) equals G z + d, z = u − M0⁻¹(N0(x_d) − N0(x)) the nominal loop's."""
    robot = request.getfixturevalue(name)
    rng = np.random.default_rng(4)
    n = robot.n
    law = AccelerationLaw()
    for ps in _sets(robot):
        for _ in range(3):
            theta = ps.sample(n, 1, rng)[0]
            plant = true_plant(robot, ps, theta)
            q = rng.uniform(robot.q_lower, robot.q_upper)
            v = rng.uniform(-robot.v_limit, robot.v_limit)
            qd, vd = q + rng.uniform(-0.2, 0.2, n), v + rng.uniform(-0.5, 0.5, n)
            ad = rng.uniform(-3, 3, n)
            ebar = np.concatenate([qd - q, vd - v])
            u = rng.normal(scale=30.0, size=(n, 2 * n)) @ ebar          # any gain: the identity holds for all
            M0 = robot.mass_matrix(q)
            tau = law.torque(M0, ad, u, robot.nonlinear_effects(qd, vd), np.empty(n))
            edd = ad - plant.forward_dynamics(q, v, tau)
            z = u - np.linalg.solve(M0, robot.nonlinear_effects(qd, vd) - robot.nonlinear_effects(q, v))
            t = disturbance_terms(robot, ps, q[None], v[None], theta[None])
            pred = t.G[0, 0] @ z + t.d(ad[None])[0, 0]
            np.testing.assert_allclose(pred, edd, atol=1e-9 * max(1.0, np.abs(edd).max()))


class _FixedGainLaw(ctpdc.control.computed_torque.Controller):
    """The acceleration law with a constant gain on the nominal model: τ = M0(q)(a_d − F ē) + N0(q_d, v_d)."""

    name = "fixed gain"

    def __init__(self, robot, F):
        super().__init__(robot)
        self.F = F

    def torque(self, q, v, q_d, v_d, a_d):
        self.last_u = self.F @ np.concatenate([q_d - q, v_d - v])
        return AccelerationLaw().torque(self.robot.mass_matrix(q), a_d, self.last_u,
                                        self.robot.nonlinear_effects(q_d, v_d), np.empty(self.n))


@pytest.mark.parametrize("name", ["rr_drives", "panda"])
def test_one_simulated_step_follows_the_identity(name, request):
    """One control period T of the simulator on the true plant: (ė(T) − ė(0)) / T = G z + d at t = 0, to O(T)."""
    from ctpdc.simulation import simulate
    from ctpdc.simulation.trajectory import SineTrajectory

    robot = request.getfixturevalue(name)
    n = robot.n
    rng = np.random.default_rng(8)
    ps = _sets(robot)[3]
    theta = ps.sample(n, 1, rng)[0]
    plant = true_plant(robot, ps, theta)
    centre = 0.5 * (robot.q_lower + robot.q_upper)
    traj = SineTrajectory(centre, 0.3 * np.ones(n), np.ones(n))
    F = -np.hstack([100.0 * np.eye(n), 20.0 * np.eye(n)])
    q0, v0 = centre + rng.uniform(-0.05, 0.05, n), rng.uniform(-0.2, 0.2, n)
    T = 1e-5
    log = simulate(plant, _FixedGainLaw(robot, F), traj, t_final=T, dt=T / 4, control_rate=1 / T, q0=q0, v0=v0)
    edot = log.v_d - log.v
    measured = (edot[1] - edot[0]) / T
    qd, vd, ad = traj.evaluate(0.0)
    ebar = np.concatenate([qd - q0, vd - v0])
    dN = robot.nonlinear_effects(qd, vd) - robot.nonlinear_effects(q0, v0)
    z = F @ ebar - np.linalg.solve(robot.mass_matrix(q0), dN)
    t = disturbance_terms(robot, ps, q0[None], v0[None], theta[None])
    pred = t.G[0, 0] @ z + t.d(ad[None])[0, 0]
    tol = 2e-3 * max(1.0, np.abs(pred).max())
    np.testing.assert_allclose(measured, pred, rtol=0, atol=tol)
    # both parts of the error are far above the tolerance: neither d nor G − I could be left out
    assert np.abs(t.d(ad[None])[0, 0]).max() > 50 * tol and np.abs(t.gain[0, 0] @ z).max() > 50 * tol


def test_nominal_parameters_give_no_disturbance(panda):
    ps = ParameterSet(Payload(panda.flange, 0.0, 3.0), relative=0.2)
    rng = np.random.default_rng(5)
    q, v = rng.uniform(panda.q_lower, panda.q_upper, (4, 7)), rng.uniform(-1, 1, (4, 7))
    t = disturbance_terms(panda, ps, q, v, np.array([[0.0, 0, 0, 0] + [1.0] * 7]))
    assert np.abs(t.offset).max() < 1e-12 and np.abs(t.gain).max() < 1e-12


# -- the bounds ------------------------------------------------------------------------------
def test_bounds_need_acceleration_bounds(rr):
    with pytest.raises(InputError, match=r"a=a_d.*a_lower"):
        disturbance_bounds(rr, Domain.from_robot(rr), ParameterSet(relative=0.2), samples=64)
    with pytest.raises(InputError, match="no payload"):
        disturbance_bounds(rr, Domain.from_robot(rr, a_lower=[-1, -1], a_upper=[1, 1]), ParameterSet(), samples=64)


def _held_out_check(robot, domain, ps, dist, count, seed):
    """Fresh uniform states, desired accelerations and parameters (numpy's generator, not the
    search's Sobol streams) against d_bar and δ."""
    rng = np.random.default_rng(seed)
    n = robot.n
    ql, qh, vl, vh = domain.state_box()
    Q, V = rng.uniform(ql, qh, (count, n)), rng.uniform(vl, vh, (count, n))
    A = rng.uniform(domain.ad_lower, domain.ad_upper, (count, n))
    theta = ps.sample(n, count, rng)[:, None]
    t = disturbance_terms(robot, ps, Q, V, theta)
    d = np.abs(t.d(A)[:, 0])
    W = dist.weight
    norm = np.linalg.norm(W @ t.gain[:, 0] @ np.linalg.inv(W), 2, axis=(-2, -1))
    assert np.all(d <= dist.d_bar), (d.max(0), dist.d_bar)
    assert norm.max() <= dist.delta
    return d.max(0), norm.max()


def test_rr_bounds_hold_on_held_out_states(rr):
    """RR with masses ±20 % over a box with |a_d| <= 10 rad/s²."""
    dom = Domain.from_robot(rr, a_lower=[-10, -10], a_upper=[10, 10])
    ps = ParameterSet(relative=0.2)
    dist = disturbance_bounds(rr, dom, ps, samples=4096, seed=0, n_jobs=1)
    assert isinstance(dist, Disturbance) and dist.validation_outside == 0 and dist.vertices == 4
    assert np.all(dist.reached <= np.r_[dist.d_bar, dist.delta])
    _held_out_check(rr, dom, ps, dist, 20000, seed=6)
    # the worst case: the set holds a plant that reaches most of each bound (attained values)
    assert np.all(dist.reached[:2] > 0.5 * dist.d_bar)
    again = Disturbance.from_dict(dist.to_dict())
    np.testing.assert_array_equal(again.d_bar, dist.d_bar)
    assert again.parameters == ps


def _panda_tube(robot, half=0.3, e_max=0.1, edot_max=0.5):
    """A tube around sines of amplitude ``half`` [rad] and 1 rad/s about the middle of Panda's limits."""
    t = np.linspace(0.0, 2 * np.pi, 400)[:, None]
    c = 0.5 * (robot.q_lower + robot.q_upper)
    q, v, a = c + half * np.sin(t), half * np.cos(t) * np.ones(robot.n), -half * np.sin(t) * np.ones(robot.n)
    return Domain.from_robot(robot).tube(q, v, e_max, edot_max, a=a)


@pytest.mark.slow
def test_panda_flange_payload_bounds(panda):
    """Panda, 0–3 kg at the flange, a tube: d_bar and δ hold on held-out states and parameters; the
    fitted weight brings δ below 1 where M0(q_c)^½ does not."""
    dom = _panda_tube(panda)
    ps = ParameterSet(Payload(panda.flange, 0.0, 3.0))
    dist = disturbance_bounds(panda, dom, ps, samples=2048, seed=0, n_jobs=1, weight="fit")
    assert dist.validation_outside == 0
    d_max, norm = _held_out_check(panda, dom, ps, dist, 4000, seed=7)
    assert dist.delta < 1.0
    print(f"panda 0-3 kg at {panda.flange}: delta {dist.delta:.4f} (fitted W), d_bar {np.round(dist.d_bar, 3)}")


# -- front ends ------------------------------------------------------------------------------
def test_cli_payload_flags_parse():
    from ctpdc.cli import build_parser

    p = build_parser()
    a = p.parse_args(["design", "panda", "--payload", "0:3", "--payload-link", "panda_link8",
                      "--payload-com", "0,0,0.1", "--payload-com-box", "0.01,0.01,0.02", "--inertia-error", "0.2"])
    assert a.payload_mass == [0.0, 3.0] and a.payload_link == "panda_link8" and a.payload_com == [0.0, 0.0, 0.1]
    assert a.payload_com_box == [0.01, 0.01, 0.02] and a.inertia_error == 0.2
    assert p.parse_args(["design", "panda", "--payload-mass", "1,2"]).payload_mass == [1.0, 2.0]
    assert p.parse_args(["design", "panda", "--payload", "2"]).payload_mass == [2.0, 2.0]
    assert p.parse_args(["simulate", "d.json", "--payload", "1.5"]).payload == 1.5


@pytest.mark.parametrize("argv, fragments", [
    (["design", "rr", "--law", "acceleration", "--inertia", "scheduled", "--payload", "0:3:4"],
     ("--payload ([design] payload_mass)", "2 non-negative", "e.g. --payload 0.0,3.0")),
    (["design", "rr", "--payload", "heavy"], ("--payload", "lo:hi")),
    (["design", "rr", "--payload", "0:3"], ("payload_mass", "acceleration")),
    (["simulate", "rr", "--payload", "-1"], ("--payload ([simulate] payload)", ">= 0 [kg]", "e.g. --payload 1.5")),
])
def test_cli_payload_errors_are_one_line(capsys, tmp_path, argv, fragments):
    from ctpdc.cli import main

    rc = main(argv + ["--quiet", "--out" if argv[0] == "design" else "--out-dir", str(tmp_path / "x")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "\n" not in err and "Traceback" not in err, err
    for f in fragments:
        assert f in err, (f, err)


def test_config_payload_keys():
    from ctpdc.config import parse_config

    cfg = parse_config('schema = 1\n[robot]\nname = "panda"\n[design]\nlaw = "acceleration"\n'
                       'payload_mass = [0.0, 3.0]\npayload_link = "panda_link8"\npayload_com = [0.0, 0.0, 0.05]\n'
                       'inertia_error = 0.1\n[simulate]\npayload = 1.5\n')
    assert cfg.design.payload_mass == (0.0, 3.0) and cfg.design.payload_link == "panda_link8"
    assert cfg.design.inertia_error == 0.1 and cfg.simulate.payload == 1.5
    ps = parameter_set(cfg.design.options(), ctpdc.load_robot("panda"))
    assert ps.payload.link == "panda_link8" and ps.payload.com == (0.0, 0.0, 0.05)


def test_payload_plant_follows_the_design(panda):
    from ctpdc.embedding.payload import payload_plant

    o = DesignOptions(law="acceleration", payload_mass=(0.0, 3.0), payload_link="panda_link8", payload_com=(0, 0, 0.1))
    plant = payload_plant(panda, 1.5, o.to_dict())
    assert plant.payload[0] == 1.5 and plant.payload[2] == "panda_link8"
    np.testing.assert_array_equal(plant.payload[1], [0, 0, 0.1])
    assert payload_plant(panda, 0.0, o) is panda
    assert payload_plant(panda, 2.0, {}).payload[2] == panda.flange
