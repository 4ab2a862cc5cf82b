"""Path tubes (issue #18): the tube around the task's trajectory itself, the desired signals on it
rather than anywhere in its range box, and a payload's disturbance bounded there.

Independent expected values: the trajectory evaluated in closed form on a grid 16 times finer than the
path's samples; the sines' identity a_d,i = −ω_i² (q_d,i − c_i); the RR arm's closed form with a tip
payload (tests/rr_closed_form.py); on Panda, two plants Pinocchio builds from the URDF with each mass.
"""

import numpy as np
import pytest

import ctpdc
from ctpdc.dynamics import dynamics_of
from ctpdc.embedding import Domain
from ctpdc.embedding.payload import ParameterSet, Payload, disturbance_bounds
from ctpdc.errors import InputError
from ctpdc.simulation import SineTrajectory

import rr_closed_form as cf
from test_payload_certificate import TIP, rr_mass, rr_nle

RR_SINES = SineTrajectory(offset=[0.3, -0.5], amplitude=[0.8, 1.0], frequency=[1.0, 2.0], phase=[0.0, 0.5])
PANDA_CENTER = np.array([0, 0, 0, -1.571, 0, 1.867, 0])
PANDA_AMP = np.array([0.6, 0.5288, 0.6, 0.4503, 0.6, 0.5655, 0.6])
PANDA_SINES = SineTrajectory(offset=PANDA_CENTER, amplitude=PANDA_AMP, frequency=np.ones(7))


def _domain(robot, traj, t_end, e_max, edot_max, path=True, samples=4001):
    qd, vd, ad = traj.evaluate(np.linspace(0.0, t_end, samples))
    return Domain.from_robot(robot).tube(qd, vd, e_max, edot_max, a=ad, path=path)


@pytest.fixture(scope="module")
def rr_path():
    r = ctpdc.load_robot("rr")
    return r, _domain(r, RR_SINES, 2 * np.pi, 0.1, 0.5)


@pytest.fixture(scope="module")
def panda_path():
    p = ctpdc.load_robot("panda")
    return p, _domain(p, PANDA_SINES, 10.0, 0.1, 0.5)


@pytest.mark.parametrize("which", ["rr", "panda"])
def test_the_path_holds_the_trajectory_between_its_samples_and_not_points_off_it(which, rr_path, panda_path):
    robot, dom = rr_path if which == "rr" else panda_path
    traj, t_end = (RR_SINES, 2 * np.pi) if which == "rr" else (PANDA_SINES, 10.0)
    assert dom.kind == "path" and dom.is_path and dom.is_tube and len(dom.path) <= 257
    qd, vd, ad = traj.evaluate(np.linspace(0.0, t_end, 16 * 4000 + 1))
    assert dom.on_path(qd[::4], vd[::4]).all()
    # the gap is at least the fine grid's distance from the polyline (each fine point against its chord)
    t = np.linspace(0.0, t_end, 16 * 4000 + 1)
    tk = np.linspace(0.0, t_end, 4001)[::16]
    tk = np.append(tk, t_end) if tk[-1] < t_end else tk
    k = np.minimum(np.searchsorted(tk, t, side="right") - 1, len(tk) - 2)
    lam = ((t - tk[k]) / (tk[k + 1] - tk[k]))[:, None]
    X = np.hstack([qd, vd, ad])
    dev = np.abs(X - ((1 - lam) * dom.path[k] + lam * dom.path[k + 1])).max(0)
    assert np.all(dev <= dom.path_gap)
    # and no wider than twice the chord's closed-form deviation for a sine, A ω^(2 + k) h² / 8 (k = 0, 1, 2 for
    # q_d, v_d, a_d; h the kept samples' spacing)
    A, w = (np.asarray(x, float).reshape(-1) for x in (traj.amplitude, traj.frequency))
    h = tk[1] - tk[0]
    closed = np.concatenate([A * w ** (2 + k) * h ** 2 / 8 for k in range(3)])
    assert np.all(dom.path_gap <= 2.0 * closed * (1 + 1e-9)), (dom.path_gap, closed)
    # a desired position 0.05 off the trajectory (the others on it) is off the path; the tube's box holds it
    i = np.arange(0, len(qd), 97)
    off = qd[i].copy()
    off[:, 0] += 0.05
    inside_box = (off[:, 0] <= dom.qd_upper[0])
    assert inside_box.sum() > 50
    assert not dom.on_path(off[inside_box], vd[i][inside_box]).any()
    plain = Domain.from_robot(robot).tube(qd, vd, 0.1, 0.5, a=ad)
    q = off[inside_box] - 0.01
    assert plain.contains(q, vd[i][inside_box], off[inside_box], vd[i][inside_box]).all()
    assert not dom.contains(q, vd[i][inside_box], off[inside_box], vd[i][inside_box]).any()
    # the desired box's corner is the plain tube's, not the path's
    corner = (dom.qd_upper[None], dom.vd_upper[None])
    assert plain.contains(corner[0], corner[1], *corner)[0] and not dom.contains(corner[0], corner[1], *corner)[0]


@pytest.mark.parametrize("which", ["rr", "panda"])
def test_samples_lie_in_the_path_tube_with_the_paths_accelerations(which, rr_path, panda_path):
    robot, dom = rr_path if which == "rr" else panda_path
    traj = RR_SINES if which == "rr" else PANDA_SINES
    rng = np.random.default_rng(7)
    q, v, qd, vd, ad = dom.sample(3000, rng, accelerations=True)
    assert dom.contains(q, v, qd, vd).all()
    assert np.all(np.abs(qd - q) <= dom.e_max) and np.all(np.abs(vd - v) <= dom.edot_max)
    # sines: a_d,i = −ω_i² (q_d,i − c_i), to within the gaps of a_d and q_d
    w2 = np.asarray(traj.frequency, float).reshape(-1) ** 2
    n = robot.n
    expected = -w2 * (qd - np.asarray(traj.offset))
    assert np.all(np.abs(ad - expected) <= dom.path_gap[2 * n:] + w2 * dom.path_gap[:n] + 1e-12)
    # without accelerations the same law, four arrays
    assert len(dom.sample(5, rng)) == 4


def test_a_path_round_trips_through_its_dict(panda_path):
    _, dom = panda_path
    back = Domain.from_dict(dom.to_dict())
    assert back.kind == "path"
    np.testing.assert_array_equal(back.path, dom.path)
    np.testing.assert_array_equal(back.path_gap, dom.path_gap)
    rng = np.random.default_rng(2)
    q, v, qd, vd = dom.sample(400, rng)
    qd = qd + rng.normal(0, 0.01, qd.shape) * (rng.random((400, 1)) < 0.5)
    np.testing.assert_array_equal(back.contains(q, v, qd, vd), dom.contains(q, v, qd, vd))
    assert Domain.from_dict(Domain.from_robot(ctpdc.load_robot("rr")).to_dict()).kind == "box"


def test_path_errors_name_the_problem(rr_path):
    r, dom = rr_path
    box = Domain.from_robot(r)
    qd, vd, ad = RR_SINES.evaluate(np.linspace(0, 1, 50))
    with pytest.raises(InputError, match="needs the trajectory's accelerations"):
        box.tube(qd, vd, 0.1, 0.5, path=True)
    with pytest.raises(InputError, match="path is a tube's"):
        Domain(box.q_lower, box.q_upper, box.v_lower, box.v_upper, path=dom.path, path_gap=dom.path_gap)
    d = dom.to_dict()
    with pytest.raises(InputError, match="both path and path_gap"):
        Domain.from_dict({k: v for k, v in d.items() if k != "path_gap"})
    with pytest.raises(InputError, match=r"path must be \(K >= 2, 6\)"):
        Domain.from_dict({**d, "path": [row[:5] for row in d["path"]]})
    with pytest.raises(InputError, match="path_gap must be >= 0"):
        Domain.from_dict({**d, "path_gap": [-1.0] * 6})


def test_a_config_path_domain(tmp_path):
    from ctpdc.config import ConfigError
    from ctpdc.scenario import domain_words, load_scenario

    sc = load_scenario("panda", config="panda", overrides={"domain.kind": "path"})
    assert sc.domain.kind == "path" and "trajectory itself" in domain_words(sc.domain)
    qd, vd, _ = sc.trajectory.evaluate(np.linspace(0.0, 10.0, 777))
    assert sc.domain.on_path(qd, vd).all()
    f = tmp_path / "p.toml"
    f.write_text('schema = 1\n[robot]\nname = "rr"\n[domain]\nkind = "path"\ne_max = 0.1\n')
    with pytest.raises(ConfigError, match=r"\[domain\] edot_max.*path domain needs e_max and edot_max"):
        load_scenario(config=str(f))


# -- the disturbance over a path --------------------------------------------------------------
def _rr_closed_form_max(dom, traj, t_end, m_hi, count=3000, seed=11):
    """max |d_i| over the path tube from the closed form: the trajectory at random times, states at random
    errors within the box, a_d the trajectory's, masses 0 … m_hi (bare model)."""
    rng = np.random.default_rng(seed)
    qd, vd, ad = traj.evaluate(rng.uniform(0, t_end, count))
    q = qd - rng.uniform(-1, 1, qd.shape) * dom.e_max
    v = vd - rng.uniform(-1, 1, vd.shape) * dom.edot_max
    out = np.zeros(2)
    for m in np.linspace(0.0, m_hi, 4):
        for qi, vi, ai in zip(q, v, ad):
            Mc, Mt = rr_mass(qi, cf.M2), rr_mass(qi, cf.M2 + m)
            d = np.linalg.solve(Mt, (Mt - Mc) @ ai + rr_nle(qi, vi, cf.M2 + m) - rr_nle(qi, vi, cf.M2))
            out = np.maximum(out, np.abs(d))
    return out


def test_the_rr_path_disturbance_bounds_the_closed_form_and_is_below_the_tubes(rr_path):
    r, dom = rr_path
    ps = ParameterSet(Payload("link2", 0.0, 0.5, TIP))
    on_path = disturbance_bounds(r, dom, ps, samples=2048, validate=2048, seed=0)
    tube = disturbance_bounds(r, Domain.from_dict({k: v for k, v in dom.to_dict().items()
                                                   if k not in ("path", "path_gap", "kind")}), ps,
                              samples=2048, validate=2048, seed=0)
    exact = _rr_closed_form_max(dom, RR_SINES, 2 * np.pi, 0.5)
    assert np.all(on_path.d_bar >= exact), (on_path.d_bar, exact)
    assert on_path.validation_outside == 0
    # the path leaves out the box's corners: the searched maximum is lower on every joint (measured 0.38, 0.71 of it)
    assert np.all(on_path.reached[:2] < 0.9 * tube.reached[:2]), (on_path.reached, tube.reached)


def test_the_panda_path_disturbance_bounds_two_pinocchio_plants(panda_path):
    p, dom = panda_path
    ps = ParameterSet(Payload(p.flange, 0.0, 3.0))
    b = disturbance_bounds(p, dom, ps, samples=512, validate=512, seed=0)
    rng = np.random.default_rng(4)
    q, v, qd, vd, ad = dom.sample(300, rng, accelerations=True)
    bare = dynamics_of(p)
    M0, t0 = bare.rigid(q, v, ad)
    worst = np.zeros(7)
    for m in (0.0, 1.5, 3.0):
        plant = dynamics_of(p.with_payload(m)) if m else bare
        Mt, tt = plant.rigid(q, v, ad)
        d = np.linalg.solve(Mt, (tt - t0)[..., None])[..., 0]
        worst = np.maximum(worst, np.abs(d).max(0))
    assert np.all(b.d_bar >= worst), (b.d_bar, worst)
    assert b.d_bar[0] < 0.6 * disturbance_bounds(
        p, Domain.from_dict({k: v for k, v in dom.to_dict().items() if k not in ("path", "path_gap", "kind")}), ps,
        samples=1024, validate=0, seed=0, refine=False).d_bar[0]


# -- a payload design on a path, verified ------------------------------------------------------
@pytest.fixture(scope="module")
def rr_path_design(rr_path):
    from ctpdc.embedding.acceleration import acceleration_bounds

    r, dom = rr_path
    b = acceleration_bounds(r, dom, samples=4096, validate=4096, seed=0)
    o = dict(law="acceleration", rate=1000.0, alpha=1.0, formulation="cube", payload_mass=[0.0, 0.5],
             payload_com=list(TIP), payload_link="link2", objective="min_bound")
    return r, dom, ctpdc.design(r, domain=dom, bounds=b, **o)


def test_a_path_design_certifies_round_trips_and_its_bound_check_uses_the_paths_accelerations(rr_path_design,
                                                                                              tmp_path):
    from ctpdc.synthesis import load_design
    from ctpdc.verification import verify

    r, dom, des = rr_path_design
    assert des.certified, des.message
    assert "path domain" in des.headline(), des.headline()
    back = load_design(des.save(tmp_path / "path.json"))
    assert back.domain.kind == "path"
    np.testing.assert_array_equal(back.domain.path, dom.path)
    v = verify(back, r, samples=600, seed=0, adversarial=False, bound_states=900)
    assert v.holds and v.bound.holds and v.bound.within_design, v.summary()
    # the states it checked are the path's, with the path's a_d: the worst one obeys the sines' identity
    w = v.bound.worst_state
    w2 = np.asarray(RR_SINES.frequency, float).reshape(-1) ** 2
    expected = -w2 * (np.asarray(w.q_d) - np.asarray(RR_SINES.offset))
    tol = dom.path_gap[4:] + w2 * dom.path_gap[:2] + 1e-12
    assert np.all(np.abs(np.asarray(v.bound.worst_acceleration) - expected) <= tol)
    assert back.domain.contains(np.array(w.q)[None], np.array(w.v)[None], np.array(w.q_d)[None],
                                np.array(w.v_d)[None])[0]
    wide = verify(back, r, samples=400, seed=0, adversarial=False, bound_states=900,
                  parameters=ParameterSet(Payload("link2", 0.0, 3.0, TIP)))
    assert not wide.bound.within_design and not wide.holds and wide.bound.violations > 0


def test_a_run_on_another_trajectory_is_told_the_path_bound_is_not_claimed(rr_path):
    from ctpdc.scenario import path_warning

    r, dom = rr_path
    assert path_warning(dom, RR_SINES, 12.0) == ""
    other = SineTrajectory(offset=[0.3, -0.5], amplitude=[0.8, 1.0], frequency=[1.0, 2.0], phase=[0.0, 0.9])
    msg = path_warning(dom, other, 12.0)
    assert "leaves the design's path domain at t = 0 s" in msg and "not claimed" in msg, msg
    plain = Domain.from_dict({k: v for k, v in dom.to_dict().items() if k not in ("path", "path_gap", "kind")})
    assert path_warning(plain, other, 12.0) == ""
