"""A law whose model carries a payload (design option payload_model, issue #18): the parameter error is
the true payload less the modelled one, so ΔM = (m − m_c) J_cᵀJ_c has either sign.

Independent expected values: the RR arm's closed form (tests/rr_closed_form.py) with the payload added
to the tip mass, for the model (m2 + m_c) and the plant (m2 + m); on Panda, two plants Pinocchio builds
from the bare URDF with each mass; the spectrum of G − I recomputed in numpy.
"""

import numpy as np
import pytest

import ctpdc
from ctpdc.dynamics import dynamics_of
from ctpdc.embedding import Domain
from ctpdc.embedding.acceleration import acceleration_bounds
from ctpdc.embedding.payload import (Disturbance, disturbance_terms, model_robot, parameter_set, payload_plant,
                                     true_plant)
from ctpdc.synthesis import load_design
from ctpdc.synthesis.options import DesignOptions, OptionError
from ctpdc.verification import verify
from ctpdc.verification.ultimate import true_error_acceleration

import rr_closed_form as cf
from test_payload_certificate import AD, TIP, rr_extremes, rr_mass, rr_nle, sqrtm_spd


def _options(robot, lo, hi, model, link, com=(0.0, 0.0, 0.0)):
    return DesignOptions(law="acceleration", payload_mass=(lo, hi), payload_link=link, payload_com=com,
                         payload_model=model)


def test_the_model_robot_carries_the_modelled_payload_and_the_terms_are_the_two_plants_difference():
    rr = ctpdc.load_robot("rr")
    o = _options(rr, 0.0, 3.0, 1.0, "link2", TIP)
    rm = model_robot(rr, o)
    ps = parameter_set(o, rm)
    assert ps.payload.model_mass == 1.0
    rng = np.random.default_rng(0)
    q, v = rng.uniform(-3, 3, (4, 2)), rng.uniform(-7, 7, (4, 2))
    for qi in q:
        np.testing.assert_allclose(rm.mass_matrix(qi), rr_mass(qi, cf.M2 + 1.0), atol=1e-12)
    signs = set()
    for m in (0.0, 0.4, 1.0, 2.5, 3.0):
        t = disturbance_terms(rm, ps, q, v, np.array([[m, *TIP, 1.0, 1.0]]))
        for i, (qi, vi) in enumerate(zip(q, v)):
            Mt, Mc = rr_mass(qi, cf.M2 + m), rr_mass(qi, cf.M2 + 1.0)
            np.testing.assert_allclose(t.gain[i, 0], np.linalg.solve(Mt, Mt - Mc), atol=1e-12)
            dN = rr_nle(qi, vi, cf.M2 + m) - rr_nle(qi, vi, cf.M2 + 1.0)
            np.testing.assert_allclose(t.offset[i, 0], np.linalg.solve(Mt, dN), atol=1e-10)
            # G − I = −M_t⁻¹(M_t − M_c): real spectrum of the sign of m_c − m
            ev = np.linalg.eigvals(t.G[i, 0] - np.eye(2)).real
            signs.add(int(np.sign(ev[np.argmax(np.abs(ev))])) if np.abs(ev).max() > 1e-12 else 0)
    assert signs == {-1, 0, 1}            # lighter, equal and heavier than the model were all exercised


def test_panda_terms_with_a_modelled_payload_equal_two_pinocchio_plants():
    panda = ctpdc.load_robot("panda")
    com = (0.01, -0.02, 0.05)
    o = _options(panda, 0.0, 3.0, 1.2, "panda_link8", com)
    rm = model_robot(panda, o)
    ps = parameter_set(o, rm)
    rng = np.random.default_rng(1)
    q = rng.uniform(panda.q_lower, panda.q_upper, (3, 7))
    v = rng.uniform(-1, 1, (3, 7))
    for m in (0.0, 0.7, 3.0):
        t = disturbance_terms(rm, ps, q, v, np.array([[m, *com] + [1.0] * 7]))
        plant = panda.with_payload(m, com, "panda_link8") if m else panda
        model = panda.with_payload(1.2, com, "panda_link8")
        for i in range(3):
            Mt, Mc = plant.mass_matrix(q[i]), model.mass_matrix(q[i])
            np.testing.assert_allclose(t.gain[i, 0], np.linalg.solve(Mt, Mt - Mc), atol=1e-10)
            dN = plant.nonlinear_effects(q[i], v[i]) - model.nonlinear_effects(q[i], v[i])
            np.testing.assert_allclose(t.offset[i, 0], np.linalg.solve(Mt, dN), atol=1e-9)
        # the verified plant of that parameter point is that plant: the model's payload replaced, not added
        np.testing.assert_allclose(dynamics_of(true_plant(rm, ps, [m, *com] + [1.0] * 7)).mass(q),
                                   dynamics_of(plant).mass(q), atol=1e-12)


def test_the_simulated_plant_carries_the_given_mass_only():
    panda = ctpdc.load_robot("panda")
    o = _options(panda, 0.0, 3.0, 1.0, None)
    rm = model_robot(panda, o)
    assert rm.payload.mass == 1.0 and model_robot(panda, DesignOptions(law="acceleration")) is panda
    q = np.linspace(-0.5, 0.5, 7)
    np.testing.assert_allclose(payload_plant(rm, 0.0, o).mass_matrix(q), panda.mass_matrix(q), atol=1e-12)
    np.testing.assert_allclose(payload_plant(rm, 2.0, o.to_dict()).mass_matrix(q),
                               panda.with_payload(2.0).mass_matrix(q), atol=1e-12)


def test_payload_model_errors_name_the_option():
    with pytest.raises(OptionError, match="payload_mass.*payload_model"):
        DesignOptions(law="acceleration", payload_model=1.0)
    with pytest.raises(OptionError, match="payload_model.*inertia_error"):
        DesignOptions(law="acceleration", payload_mass=(0.0, 3.0), payload_model=1.0, inertia_error=0.1)
    with pytest.raises(OptionError, match="payload_model"):
        DesignOptions(law="acceleration", payload_mass=(0.0, 3.0), payload_model=-1.0)


def test_cli_payload_model_without_a_range_is_one_line(capsys, tmp_path):
    from ctpdc.cli import main

    rc = main(["design", "rr", "--law", "acceleration", "--inertia", "scheduled", "--payload-model", "1", "--quiet", "--out",
               str(tmp_path / "x.json")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "\n" not in err and "Traceback" not in err, err
    assert "payload_mass" in err and "payload_model" in err, err
    assert not (tmp_path / "x.json").exists()


# -- a design whose law models 0.2 kg of a 0–0.5 kg tip payload -------------------------------------
MODEL = 0.2
RANGE = (0.0, 0.5)


@pytest.fixture(scope="module")
def model_design():
    r = ctpdc.load_robot("rr")
    vmax = 7.5 * np.ones(2)
    d = Domain.from_robot(r, v_lower=-vmax, v_upper=vmax)
    o = dict(law="acceleration", rate=1000.0, alpha=1.0, formulation="cube", payload_mass=list(RANGE),
             payload_com=list(TIP), payload_link="link2", payload_model=MODEL, objective="min_bound")
    rm = model_robot(r, DesignOptions(**o))
    b = acceleration_bounds(rm, d, samples=4096, validate=4096, seed=0)
    dmax, gmax, W = rr_extremes(d, RANGE[1], count=4000, model=MODEL, masses=6)
    dist = Disturbance(1.5 * dmax, min(0.95, 1.1 * gmax), W, parameter_set(DesignOptions(**o), rm), samples=4000)
    return r, d, ctpdc.design(r, domain=d, bounds=b, disturbance=dist, **o), gmax


def test_a_model_in_the_range_shrinks_the_error_the_design_sees(model_design):
    """With the model at 0.2 of the 0–0.5 kg range the error's weighted norm is below the bare model's over
    the same states (the largest |m − m_c| drops from 0.5 to 0.3 kg)."""
    r, d, des, gmax = model_design
    rng = np.random.default_rng(3)
    q = d.sample(4000, rng)[0]
    W = sqrtm_spd(cf.mass_matrix(np.zeros(2)))
    bare = max(np.linalg.norm(W @ (np.linalg.solve(rr_mass(qi, cf.M2 + RANGE[1]), rr_mass(qi, cf.M2)) - np.eye(2))
                              @ np.linalg.inv(W), 2) for qi in q)
    assert gmax < 0.75 * bare, (gmax, bare)


def test_a_design_with_a_modelled_payload_certifies_round_trips_and_verifies(model_design, tmp_path):
    r, d, des, _ = model_design
    assert des.certified, des.message
    assert des.robot["load_options"]["payload_mass"] == MODEL
    path = des.save(tmp_path / "model.json")
    back = load_design(path)
    from ctpdc.scenario import load_design_scenario
    sc = load_design_scenario(back, config="rr_paper_1khz")
    np.testing.assert_allclose(sc.robot.mass_matrix(np.array([0.3, -0.7])),
                               rr_mass(np.array([0.3, -0.7]), cf.M2 + MODEL), atol=1e-12)
    rm = model_robot(r, back.options["requested"])
    acc = (-AD * np.ones(2), AD * np.ones(2))
    own = verify(back, rm, samples=800, seed=0, adversarial=False, accelerations=acc, bound_states=1000)
    assert own.bound is not None and own.bound.within_design and own.bound.holds and own.holds, own.summary()
    from ctpdc.embedding.payload import ParameterSet, Payload
    wide = verify(back, rm, samples=500, seed=0, adversarial=False, accelerations=acc, bound_states=1000,
                  parameters=ParameterSet(Payload("link2", 0.0, 4.0, TIP, model_mass=MODEL)))
    assert not wide.bound.within_design and not wide.holds and wide.bound.violations > 0


def test_the_controller_of_such_a_design_gives_the_true_loop_on_the_closed_form_plant(model_design):
    """τ of the PDC controller on the model robot, applied to the closed-form plant with m2 + m (lighter and
    heavier than the model): ë = a_d − q̈ is M_t⁻¹(M_c z + ΔM a_d + ΔN) with ΔM = M_t − M_c of either sign."""
    from ctpdc.control import PDCComputedTorque

    r, d, des, _ = model_design
    rm = model_robot(r, des.options["requested"])
    ctl = PDCComputedTorque(rm, des)
    rng = np.random.default_rng(5)
    q, v = rng.uniform(-3, 3, (4, 2)), rng.uniform(-7, 7, (4, 2))
    qd, vd = q + rng.uniform(-0.1, 0.1, (4, 2)), v + rng.uniform(-0.3, 0.3, (4, 2))
    a_d = rng.uniform(-AD, AD, (4, 2))
    f = ctpdc.factorize_batch(rm, q, v, qd, vd)
    for m in (0.0, 0.5):
        for i in range(4):
            e = np.concatenate([qd[i] - q[i], vd[i] - v[i]])
            tau = ctl.torque(q[i], v[i], qd[i], vd[i], a_d[i])
            Mt, Mc = rr_mass(q[i], cf.M2 + m), rr_mass(q[i], cf.M2 + MODEL)
            edd = a_d[i] - np.linalg.solve(Mt, tau - rr_nle(q[i], v[i], cf.M2 + m))
            z = ctl.gain(q[i], v[i], qd[i], vd[i]) @ e - np.linalg.solve(Mc, np.hstack([f.N1[i], f.N2[i]]) @ e)
            dN = rr_nle(q[i], v[i], cf.M2 + m) - rr_nle(q[i], v[i], cf.M2 + MODEL)
            got = true_error_acceleration(Mc[None], z[None], (Mt - Mc)[None], dN[None], a_d[i][None])[0]
            np.testing.assert_allclose(got, edd, rtol=1e-7, atol=1e-7)


def test_the_design_commands_verification_runs_on_the_laws_model(model_design, monkeypatch):
    """run_verify (ctpdc design's own verification, whose scenario holds the bare robot) hands verify the
    robot carrying the payload_model: the law's model, relative to which the parameter points are taken."""
    import ctpdc.verification as V
    from ctpdc.scenario import load_scenario, run_verify

    r, d, des, _ = model_design
    seen = []
    class Stop(Exception):
        pass

    def fake(design, robot, **kw):
        seen.append(robot)
        raise Stop

    monkeypatch.setattr(V, "verify", fake)
    sc = load_scenario(config="rr_paper_1khz")
    assert sc.true_robot.payload.mass == 0.0
    with pytest.raises(Stop):
        run_verify(sc, des, samples=10)
    q = np.array([0.4, -1.1])
    np.testing.assert_allclose(seen[0].mass_matrix(q), rr_mass(q, cf.M2 + MODEL), atol=1e-12)


def test_simulate_sets_the_runs_beside_the_certified_bound_and_says_when_the_plant_is_outside(model_design, capsys,
                                                                                              tmp_path):
    """`ctpdc simulate` of a payload design: a joint_errors.png with the bound, and one line per run with
    max |e_i| against it, saying whether the plant's payload is in the certified range."""
    from ctpdc.cli import main

    r, d, des, _ = model_design
    path = des.save(tmp_path / "model.json")
    fast = ["--config", "rr_paper_1khz", "--t-final", "1", "--dt", "0.001", "--jobs", "1", "--quiet"]
    for mass, verdict in ((0.4, "is in that set"), (2.0, "is OUTSIDE it")):
        rc = main(["simulate", str(path), "--payload", str(mass), "--out-dir", str(tmp_path / f"s{mass}"), *fast])
        out = " ".join(capsys.readouterr().out.split())
        assert rc == 0, out
        assert "certified for payload 0–0.5 kg on link2" in out and verdict in out, out
        assert f"payload {mass:g} kg" in out and "proposed max |e_i| = [" in out, out
        png = tmp_path / f"s{mass}" / "joint_errors.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
