"""Objective 'min_gain' and the held-loop margin of a design at a rate (issue #15).

Independent expected values: the noise the gains inject, E‖R^½ F(θ) n‖², by Monte Carlo over
Gaussian noise of the stated standard deviations at sampled θ (not the trace formula of
check.py); the held loop's contraction with scipy's expm at the vertices (not held.py's
expm_batch); the returned matrices' eigenvalues.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg as sl

import ctpdc
from ctpdc.config import parse_config
from ctpdc.embedding import Domain
from ctpdc.embedding.acceleration import acceleration_bounds
from ctpdc.synthesis import DesignOptions, OptionError, build_problem, load_design
from ctpdc.synthesis.check import check_design

NOISE = {"gain_noise_q": 0.03, "gain_noise_v": (0.9, 0.09)}


def sampled_theta(model, count, seed):
    rng = np.random.default_rng(seed)
    inner = rng.uniform(model.lower, model.upper, (count, model.p))
    corners = np.where(rng.random((count, model.p)) < 0.5, model.lower, model.upper)
    return np.vstack([inner, corners])


def monte_carlo_gain(design, theta, std, weight, count=20000, seed=5):
    """max over θ of the sample mean of ‖R^½ F(θ) n‖², n ~ N(0, diag(std²))."""
    n = np.random.default_rng(seed).standard_normal((count, std.size)) * std
    R = np.eye(design.model.n) if weight is None else np.asarray(weight)
    out = []
    for th in theta:
        u = n @ design.gain(th).T
        out.append(np.mean(np.einsum("bi,ij,bj->b", u, R, u)))
    return max(out)


@pytest.fixture(scope="module", params=["vertex", "cube"])
def rr_pair(request, rr_acceleration):
    """(feasibility, min_gain) RR designs at 1 kHz, α = 3, the given formulation."""
    r, d, b = rr_acceleration
    common = dict(domain=d, bounds=b, law="acceleration", rate=1000.0, alpha=3.0, formulation=request.param)
    return (ctpdc.design(r, objective="feasibility", **common),
            ctpdc.design(r, objective="min_gain", **common, **NOISE))


def test_the_gain_bound_bounds_the_noise_the_gains_inject(rr_pair):
    feas, d = rr_pair
    assert d.certified, d.message
    rec = d.options["gain_bound"]
    assert rec["units"] == "(N·m)²" and np.shape(rec["weight"]) == (2, 2)  # R = mean M(q)² (gain_torque)
    std = np.array([0.03, 0.03, 0.9, 0.09])
    theta = sampled_theta(d.model, 200, 11)
    mc = monte_carlo_gain(d, theta, std, rec["weight"])
    assert mc <= rec["bound"]
    assert rec["checked"] <= rec["bound"]
    # the objective did its job: the feasibility design injects more noise at the same θ
    assert monte_carlo_gain(feas, theta, std, rec["weight"]) > 2 * mc
    # and the certificate still holds: decay, disk, conditioning (numpy, independent of the solver)
    lam = np.linalg.eigvals(d.model.A(theta) + d.model.B @ np.stack([d.gain(t) for t in theta]))
    assert (-lam.real).min() > 0 and np.abs(lam).max() < 0.3 * 1000.0
    w = np.linalg.eigvalsh(d.X)
    assert w[-1] / w[0] <= 1e3 * (1 + 1e-6)
    assert f"E‖M(q) F(θ) n‖² ≤ {rec['bound']:.4g} (N·m)²" in d.message


def test_the_held_margin_makes_the_held_loop_hold(rr_acceleration, rr_pair):
    """min_gain makes the decay LMI tight at α, so the first held loop falls short; the design
    redesigns at α_c > α, claims α, and the held loop at the rate decays at ≥ α at every vertex
    (scipy expm) and in verify."""
    r, _, _ = rr_acceleration
    _, d = rr_pair
    held = d.options["held"]
    assert d.certified and d.alpha == 3.0 and held["holds"]
    assert len(held["tries"]) >= 2 and held["tries"][0]["alpha_T"] < 3.0 and held["alpha_design"] > 3.0
    assert check_design(d)["passed"]  # the LMIs posed at α_c also prove α
    T, n = 1e-3, 2
    theta = d.model.vertex_parameters()
    worst = np.inf
    for th in theta:
        A = d.model.A(th)
        Z = np.zeros((6, 6))
        Z[:4, :4], Z[2:4, 4:] = A, np.eye(n)
        E = sl.expm(T * Z)
        Phi = E[:4, :4] + E[:4, 4:] @ d.gain(th)
        rho = sl.eigh(Phi.T @ d.P @ Phi, d.P, eigvals_only=True)[-1]
        worst = min(worst, -np.log(rho) / (2 * T))
    assert worst >= 3.0
    assert worst == pytest.approx(held["alpha_T"], rel=1e-6) or d.formulation == "cube"
    v = ctpdc.verify(d, r, samples=2000, seed=0, n_jobs=1)
    assert v.held is not None and v.held.holds and v.held.decay >= 3.0


def test_min_gain_on_a_three_joint_arm():
    r = ctpdc.load_robot("finger_edu")
    mid = 0.5 * (r.q_lower + r.q_upper)
    h, one = 0.3 * np.ones(3), np.ones(3)
    dom = Domain.from_robot(r, q_lower=mid - h, q_upper=mid + h, v_lower=-one, v_upper=one)
    b = acceleration_bounds(r, dom, samples=2048, validate=2048, seed=0)
    noise = {"gain_noise_q": 0.01, "gain_noise_v": 0.5}
    d = ctpdc.design(r, domain=dom, bounds=b, law="acceleration", rate=1000.0, alpha=3.0, formulation="cube",
                     objective="min_gain", gain_torque=False, **noise)
    assert d.certified, d.message
    rec = d.options["gain_bound"]
    assert rec["weight"] is None and rec["units"] == "(rad/s²)²"
    theta = sampled_theta(d.model, 150, 4)
    std = np.array([0.01] * 3 + [0.5] * 3)
    assert monte_carlo_gain(d, theta, std, None) <= rec["bound"]
    assert d.options["held"]["holds"]


def test_gain_options_and_the_problem(rr_acceleration, tmp_path, rr_pair):
    r, dom, b = rr_acceleration
    with pytest.raises(OptionError, match="gain_noise_v"):
        DesignOptions(objective="min_gain", gain_noise_v=-1.0)
    with pytest.raises(OptionError, match="gain_noise_q"):
        build_problem(b.convex_model(), law="acceleration", objective="min_gain", gain_noise_q=(0.1, 0.1, 0.1))
    opts = DesignOptions(objective="min_gain", gain_noise_q=0.01, gain_noise_v=[1.0, 0.1])
    assert opts.gain_noise_v == (1.0, 0.1) and DesignOptions.from_dict(opts.to_dict()) == opts
    cfg = parse_config('schema = 1\n[robot]\nname = "rr"\n[design]\nobjective = "min_gain"\ngain_noise_v = 0.5\n')
    assert cfg.design.objective == "min_gain" and cfg.design.gain_noise_v == 0.5
    p = build_problem(b.convex_model(), law="acceleration", objective="min_gain", formulation="cube", rate=1000.0)
    names = [g[0] for g in p.lmi_summary()]
    assert "gain bound [[Z, K0], [K0ᵀ, X]] (cube center)" in names and p.c.any()
    # the design file keeps the gain certificate
    _, d = rr_pair
    d.save(tmp_path / "d.json")
    back = load_design(tmp_path / "d.json")
    assert np.array_equal(back.multipliers["Z"], d.multipliers["Z"]) and back.options["held"] == d.options["held"]
