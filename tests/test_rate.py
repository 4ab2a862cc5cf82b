"""Designs for a control rate (issue #15, synthesis side): the disk |λ| < speed · rate, the
conditioning bound on X, the region-of-attraction LMIs, their options and their records.

Every claim is checked independently of the solver: numpy eigenvalues of A(θ) + B F(θ) at
sampled θ of the box, eigenvalues of the returned X, the ellipsoid's reach √X_ii.
"""

from __future__ import annotations

import numpy as np
import pytest

import ctpdc
from ctpdc.cli import build_parser
from ctpdc.config import parse_config
from ctpdc.embedding import Domain
from ctpdc.embedding.acceleration import acceleration_bounds
from ctpdc.errors import InputError
from ctpdc.synthesis import DesignOptions, OptionError, build_problem, error_box, load_design
from ctpdc.synthesis.check import check_rate_region

E0 = np.array([-1.0, -1.2121, -2.7268, -2.2272])  # the paper's ē(0) (DESIGN.md §8)


def paper_range():
    tr = ctpdc.paper_trajectory()
    q, v, _ = tr.evaluate(np.linspace(0, 2 * np.pi, 4001))
    return q.min(0), q.max(0), v.min(0), v.max(0)


def closed_loop(design, theta):
    return design.model.A(theta) + design.model.B @ design.gain(theta)


def sampled_theta(model, count, seed):
    rng = np.random.default_rng(seed)
    inner = rng.uniform(model.lower, model.upper, (count, model.p))
    corners = np.where(rng.random((count, model.p)) < 0.5, model.lower, model.upper)
    return np.vstack([inner, corners])


@pytest.fixture(scope="module", params=["vertex", "cube"])
def rate_design(request, rr_acceleration):
    r, d, b = rr_acceleration
    return ctpdc.design(r, domain=d, bounds=b, law="acceleration", rate=1000.0, alpha=0.5,
                        formulation=request.param)


def test_every_frozen_mode_is_inside_the_disk(rate_design):
    d = rate_design
    assert d.certified, d.message
    radius = 0.3 * 1000.0
    lam = np.linalg.eigvals(closed_loop(d, sampled_theta(d.model, 3000, 7)))
    assert np.abs(lam).max() < radius
    assert (-lam.real).min() > 0  # and Hurwitz
    fm = d.options["frozen_modes"]
    assert fm["max_abs"] < radius and fm["max_abs_T"] == pytest.approx(fm["max_abs"] / 1000.0)
    assert d.options["law"] == "acceleration" and d.options["rate"] == 1000.0 and d.inertia == "scheduled"
    assert "|λ|·T < 0.3 at 1000 Hz" in d.message and "held loop" in d.message
    names = [x["name"] for x in d.check["lmis"]]
    assert any(n.startswith("disk |λ|") for n in names) and any(n.startswith("conditioning") for n in names)


def test_the_conditioning_bound_holds_on_the_returned_X(rate_design):
    w = np.linalg.eigvalsh(rate_design.X)
    assert w[0] > 0 and w[-1] / w[0] <= 1e3 * (1 + 1e-6)
    assert rate_design.check["cond_X"] == pytest.approx(w[-1] / w[0])


def test_a_tight_disk_and_condition_are_met_with_and_without_scaling(rr_acceleration):
    r, d, b = rr_acceleration
    for scaling in (True, False):
        des = ctpdc.design(r, domain=d, bounds=b, law="acceleration", rate=1000.0, speed=0.06, condition=50.0,
                           alpha=0.5, formulation="vertex", scaling=scaling)
        assert des.certified, des.message
        lam = np.linalg.eigvals(closed_loop(des, sampled_theta(des.model, 1000, 3)))
        assert np.abs(lam).max() < 60.0
        w = np.linalg.eigvalsh(des.X)
        assert w[-1] / w[0] <= 50.0 * (1 + 1e-6)


def test_the_region_of_attraction_contains_e0(rr_acceleration):
    r, d, b = rr_acceleration
    dr = paper_range()
    des = ctpdc.design(r, domain=d, bounds=b, law="acceleration", rate=1000.0, alpha=0.5, formulation="cube",
                       e0=E0, roa=True, desired_range=dr)
    assert des.certified, des.message
    assert E0 @ des.P @ E0 <= 1.0 + 1e-9
    lo, hi, _ = error_box(d, dr)
    reach = np.sqrt(np.diag(des.X))  # the ellipsoid {ēᵀPē ≤ 1} reaches ±√X_ii
    assert np.all(reach <= np.minimum(-lo, hi) * (1 + 1e-9))
    assert des.roa["e0_inside"] is True and des.roa["level"] >= 1.0 - 1e-9
    assert "e0 lies in a certified level set" in des.message
    # without the ROA LMIs the same request does not put e0 inside (DESIGN.md §9's finding)
    plain = ctpdc.design(r, domain=d, bounds=b, law="acceleration", rate=1000.0, alpha=0.5, formulation="cube",
                         desired_range=dr)
    assert plain.certified and (E0 @ plain.P @ E0 > plain.roa["level"])


def test_an_infeasible_rate_design_says_what_to_relax(rr_acceleration):
    r, d, b = rr_acceleration
    # decay α = 3 1/s cannot fit in the disk |λ| < 1 1/s
    des = ctpdc.design(r, domain=d, bounds=b, law="acceleration", rate=1000.0, speed=0.001, alpha=3.0,
                       formulation="vertex", diagnose=False)
    assert not des.certified and des.status == "infeasible"
    assert "lower alpha" in des.message and "a higher rate or a larger speed" in des.message


def test_options_rules_for_the_law_and_the_rate(rr_acceleration):
    r, d, b = rr_acceleration
    cases = [(dict(law="torque", rate=1000.0), "rate", "descriptor"),
             (dict(law="acceleration", inertia="descriptor"), "inertia", "needs no model of M(q)"),
             (dict(law="torque", inertia="scheduled"), "inertia", "acceleration law"),
             (dict(law="acceleration", formulation="paper"), "formulation", "torque law"),
             (dict(roa=True), "roa", "need the initial error e0")]
    for kw, name, fragment in cases:
        err = pytest.raises(OptionError, DesignOptions, **kw).value
        assert err.option == name and fragment in str(err), str(err)
    assert DesignOptions(law="torque", rate=1000.0, inertia="ignore").disk_radius == 300.0
    assert DesignOptions(law="acceleration").effective_inertia == "scheduled"
    model = b.convex_model()
    with pytest.raises(OptionError, match="law 'torque' needs a model whose θ is read from N1, N2"):
        build_problem(model, formulation="cube")
    with pytest.raises(OptionError, match="law 'acceleration' needs a model"):
        ctpdc.design(r, domain=d, bounds=ctpdc.sector_bounds(r, d, samples=512, validate=0), law="acceleration")
    with pytest.raises(InputError, match="error_box"):
        build_problem(model, law="acceleration", e0=E0, roa=True)
    with pytest.raises(OptionError, match="'vertex' and 'cube'"):
        build_problem(ctpdc.sector_bounds(r, d, samples=512, validate=0).convex_model(), formulation="paper",
                      inertia="ignore", rate=1000.0)


def test_design_file_round_trip_with_law_and_rate(tmp_path, rr_acceleration):
    r, d, b = rr_acceleration
    des = ctpdc.design(r, domain=d, bounds=b, law="acceleration", rate=1000.0, alpha=0.5, formulation="cube")
    des.save(tmp_path / "d.json")
    back = load_design(tmp_path / "d.json")
    assert back.inertia == "scheduled" and back.model.feeds == "MinvN"
    assert (back.options["law"], back.options["rate"], back.options["speed"]) == ("acceleration", 1000.0, 0.3)
    assert DesignOptions.from_dict(back.options["requested"]) == DesignOptions(law="acceleration", rate=1000.0,
                                                                               alpha=0.5, formulation="cube")
    np.testing.assert_array_equal(back.F, des.F)
    again = check_rate_region(formulation=back.formulation, model=back.model, X=back.X, F=back.F,
                              multipliers=back.multipliers, radius=300.0, condition=1e3)
    assert again["passed"]


def test_config_and_cli_take_the_new_options():
    c = parse_config('[robot]\nname = "rr"\n[design]\nlaw = "acceleration"\nrate = 1000\nspeed = 0.25\n'
                     'condition = 500.0\n')
    o = c.design.options()
    assert (o.law, o.rate, o.speed, o.condition, o.effective_inertia) == ("acceleration", 1000.0, 0.25, 500.0,
                                                                          "scheduled")
    args = build_parser().parse_args(["design", "rr", "--law", "acceleration", "--rate", "500", "--speed", "0.2"])
    assert (args.law, args.rate, args.speed) == ("acceleration", 500.0, 0.2)


@pytest.mark.slow
def test_panda_at_1khz_over_its_tube_is_certified_inside_the_disk():
    """Panda over a tube around its config's sines (e_max 0.1 rad, edot_max 0.5 rad/s), α = 3,
    1 kHz, the cube (p = 91): certified, and the frozen modes at sampled θ inside |λ| < 300."""
    r = ctpdc.load_robot("panda")
    c = np.array([0, 0, 0, -1.571, 0, 1.867, 0])
    a = np.array([0.6, 0.5288, 0.6, 0.4503, 0.6, 0.5655, 0.6])
    t = np.linspace(0, 2 * np.pi, 400)[:, None]
    d = Domain.from_robot(r).tube(c + a * np.sin(t), a * np.cos(t), 0.1, 0.5)
    b = acceleration_bounds(r, d, samples=8192, validate=4096)
    assert b.validation_outside == 0
    des = ctpdc.design(r, domain=d, bounds=b, law="acceleration", rate=1000.0, alpha=3.0, formulation="cube")
    assert des.certified, des.message
    lam = np.linalg.eigvals(closed_loop(des, sampled_theta(des.model, 500, 1)))
    assert np.abs(lam).max() < 300.0 and (-lam.real).min() > 0
