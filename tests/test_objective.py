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
from ctpdc.synthesis.lmi import GAIN_ROA_ROOM, gain_moments
from ctpdc.synthesis.synthesize import GAIN_HELD_MARGIN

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


def domain_theta(design, robot, domain, count, seed):
    """θ (count, p) at fresh sampled states of the domain, from the factorization and M(q)."""
    q, v, qd, vd = domain.sample(count, np.random.default_rng(seed))
    f = ctpdc.factorize_batch(robot, q, v, qd, vd)
    M = np.stack([robot.mass_matrix(x) for x in q])
    return design.model.parameters(f.N1, f.N2, M)


@pytest.fixture(scope="module", params=["vertex", "cube"])
def rr_designs(request, rr_acceleration):
    """{feasibility, mean, worst}: RR designs at 1 kHz, α = 3, the given formulation."""
    r, d, b = rr_acceleration
    common = dict(domain=d, bounds=b, law="acceleration", rate=1000.0, alpha=3.0, formulation=request.param)
    return {"feasibility": ctpdc.design(r, objective="feasibility", **common),
            "mean": ctpdc.design(r, objective="min_gain", **common, **NOISE),
            "worst": ctpdc.design(r, objective="min_gain", gain_worst_case=True, **common, **NOISE)}


STD = np.array([0.03, 0.03, 0.9, 0.09])


def test_the_worst_case_bound_bounds_the_noise_at_every_theta(rr_designs):
    d = rr_designs["worst"]
    assert d.certified, d.message
    rec = d.options["gain_bound"]
    assert rec["units"] == "(N·m)²" and np.shape(rec["weight"]) == (2, 2)  # R = mean M(q)² (gain_torque)
    theta = sampled_theta(d.model, 200, 11)
    assert monte_carlo_gain(d, theta, STD, rec["weight"]) <= rec["bound"]
    assert rec["checked"] <= rec["bound"] and rec["measure"] == "worst case over the θ box"
    assert f"E‖M(q) F(θ) n‖² ≤ {rec['bound']:.4g} (N·m)² at every θ of the box" in d.message


def test_the_mean_bound_bounds_the_noise_over_the_domain(rr_acceleration, rr_designs):
    """Default measure: the mean over the domain's states; checked on 400 fresh states (another seed)
    by Monte Carlo over the noise, with R from the record recomputed independently."""
    r, dom, _ = rr_acceleration
    d, feas = rr_designs["mean"], rr_designs["feasibility"]
    assert d.certified, d.message
    rec = d.options["gain_bound"]
    assert rec["measure"] == "mean over the sampled states" and rec["checked"] <= rec["bound"]
    q = dom.sample(2000, np.random.default_rng(9))[0]
    R = np.mean([r.mass_matrix(x).T @ r.mass_matrix(x) for x in q], axis=0)
    assert np.asarray(rec["weight"]) == pytest.approx(R, rel=0.1)
    theta = domain_theta(d, r, dom, 400, 21)
    noise = np.random.default_rng(5).standard_normal((4000, 4)) * STD
    mean = np.mean([np.mean(np.einsum("bi,ij,bj->b", noise @ d.gain(t).T, R, noise @ d.gain(t).T)) for t in theta])
    assert mean <= rec["bound"]
    fmean = np.mean([np.mean(np.einsum("bi,ij,bj->b", noise @ feas.gain(t).T, R, noise @ feas.gain(t).T))
                     for t in theta])
    assert fmean > 3 * mean  # the objective did its job: the feasibility design injects more noise
    # the certificate still holds: decay, disk, conditioning (numpy, independent of the solver)
    th = sampled_theta(d.model, 300, 2)
    lam = np.linalg.eigvals(d.model.A(th) + d.model.B @ np.stack([d.gain(t) for t in th]))
    assert (-lam.real).min() > 0 and np.abs(lam).max() < 0.3 * 1000.0
    w = np.linalg.eigvalsh(d.X)
    assert w[-1] / w[0] <= 1e3 * (1 + 1e-6)
    assert "on average over the sampled states" in d.message


def test_the_held_margin_makes_the_held_loop_hold(rr_acceleration, rr_designs):
    """min_gain makes the decay LMI tight at α, so the first held loop falls short; the design
    redesigns at α_c > α, claims α, and the held loop at the rate decays at ≥ α at fresh states
    of the domain (scipy expm) and in verify."""
    r, dom, _ = rr_acceleration
    d = rr_designs["mean"]
    held = d.options["held"]
    assert d.certified and d.alpha == 3.0 and held["holds"] and held["alpha_T"] >= 3.0
    # posed at α (1 + GAIN_HELD_MARGIN) from the first solve (at α the cube's held loop fell short: α_T 2.91),
    # and a redesign exactly when that first held loop still fell short
    assert held["tries"][0]["alpha_design"] == pytest.approx(3.0 * (1 + GAIN_HELD_MARGIN))
    assert (len(held["tries"]) >= 2) == (held["tries"][0]["alpha_T"] < 3.0)
    assert check_design(d)["passed"]  # the LMIs posed at α_c also prove α
    T, n = 1e-3, 2
    worst = np.inf
    for th in domain_theta(d, r, dom, 300, 33):
        Z = np.zeros((6, 6))
        Z[:4, :4], Z[2:4, 4:] = d.model.A(th), np.eye(n)
        E = sl.expm(T * Z)
        Phi = E[:4, :4] + E[:4, 4:] @ d.gain(th)
        rho = sl.eigh(Phi.T @ d.P @ Phi, d.P, eigvals_only=True)[-1]
        worst = min(worst, -np.log(rho) / (2 * T))
    assert worst >= 3.0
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
    assert np.array_equal(rec["weight"], np.eye(3)) and rec["units"] == "(rad/s²)²"
    std = np.array([0.01] * 3 + [0.5] * 3)
    assert monte_carlo_gain(d, domain_theta(d, r, dom, 100, 4), std, None, count=4000) <= rec["bound"]
    assert d.options["held"]["holds"] and d.options["held"]["alpha_T"] >= 3.0


def test_gain_options_and_the_problem(rr_acceleration, tmp_path, rr_designs):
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
    assert "gain bound [[Z_j, K_j], [K_jᵀ, X]] (mean over the sampled states)" in names and p.c.any()
    p = build_problem(b.convex_model(), law="acceleration", objective="min_gain", formulation="cube", rate=1000.0,
                      gain_worst_case=True)
    assert "gain bound [[Z, K0], [K0ᵀ, X]] (cube center)" in [g[0] for g in p.lmi_summary()]
    # the design file keeps the gain certificate
    d = rr_designs["worst"]
    d.save(tmp_path / "d.json")
    back = load_design(tmp_path / "d.json")
    assert np.array_equal(back.multipliers["Z"], d.multipliers["Z"]) and back.options["held"] == d.options["held"]
    assert ("Sg" in d.multipliers) == (d.formulation == "cube")
    assert all(np.array_equal(back.multipliers[k], d.multipliers[k]) for k in d.multipliers)


@pytest.mark.parametrize("directions", [0, 1, 3, None])
def test_gain_moments_bound_the_mean_over_the_samples(rr_acceleration, directions):
    """For any affine gain F(δ) = F̂0 + Σ δ_k F̂_k, the mean over the samples of F W² Fᵀ, computed
    sample by sample, is ⪯ F(δ̄) W² F(δ̄)ᵀ + Σ_j F̃_j W² F̃_jᵀ + Σ_k c_k F̂_k W² F̂_kᵀ (equal with every
    direction kept); the samples are strongly correlated (θ from two latent variables), as on the arms."""
    model = rr_acceleration[2].convex_model()
    p, n = model.p, model.n
    rng = np.random.default_rng(7)
    latent = rng.uniform(-1, 1, (300, 2))
    mix = rng.standard_normal((2, p))
    center, radius = model.center_radius()
    delta = np.clip(np.tanh(latent @ mix + 0.1 * rng.standard_normal((300, p))), -1, 1)
    theta = center + radius * delta
    mom = gain_moments(model, theta, directions)
    cov = np.cov(delta.T, bias=True)
    rest = cov - mom.directions @ mom.directions.T
    assert np.linalg.eigvalsh(np.diag(mom.residual) - rest)[0] >= -1e-12  # E ⪯ diag(c)
    assert (directions is None) == (not mom.residual.any())
    W2 = np.diag(rng.uniform(0.1, 1.0, 2 * n))
    for trial in range(5):
        F0, Fk = rng.standard_normal((n, 2 * n)), rng.standard_normal((p, n, 2 * n))
        Fs = F0 + np.tensordot(delta, Fk, axes=1)
        exact = np.mean(Fs @ W2 @ np.swapaxes(Fs, 1, 2), axis=0)
        Fbar = F0 + np.tensordot(mom.mean, Fk, axes=1)
        Ft = np.tensordot(mom.directions.T, Fk, axes=1)
        bound = Fbar @ W2 @ Fbar.T + np.sum(Ft @ W2 @ np.swapaxes(Ft, 1, 2), axis=0) \
            + np.tensordot(mom.residual, Fk @ W2 @ np.swapaxes(Fk, 1, 2), axes=1)
        gap = np.linalg.eigvalsh(bound - exact)
        assert gap[0] >= -1e-9 * np.abs(exact).max()
        if directions is None:
            assert np.abs(gap).max() <= 1e-9 * np.abs(exact).max()


def test_min_gain_with_roa_bounds_the_noise_and_keeps_e0_inside(rr_acceleration):
    """With roa the error box fixes X's scale: ν is at most GAIN_ROA_ROOM · min_i b_i²/W_i² (so X ⪰ νW²
    leaves room in the box), the design certifies, e0 is inside, and the bound still holds by Monte Carlo."""
    r, dom, b = rr_acceleration
    e0 = np.array([0.05, -0.05, 0.2, 0.1])
    d = ctpdc.design(r, domain=dom, bounds=b, law="acceleration", rate=1000.0, alpha=3.0, formulation="cube",
                     objective="min_gain", roa=True, e0=e0, **NOISE)
    assert d.certified, d.message
    assert d.roa["e0_inside"]
    lo, hi = np.asarray(d.roa["box_lower"]), np.asarray(d.roa["box_upper"])
    half = np.minimum(-lo, hi)
    rec = d.options["gain_bound"]
    theta = domain_theta(d, r, dom, 400, 21)  # fresh states; the mean over them by Monte Carlo over the noise
    noise = np.random.default_rng(5).standard_normal((4000, 4)) * STD
    R = np.asarray(rec["weight"])
    mean = np.mean([np.mean(np.einsum("bi,ij,bj->b", noise @ d.gain(t).T, R, noise @ d.gain(t).T)) for t in theta])
    assert rec["checked"] <= rec["bound"] and mean <= rec["bound"]
    p = build_problem(b.convex_model(), law="acceleration", objective="min_gain", formulation="cube", rate=1000.0,
                      roa=True, e0=e0, error_box=(lo, hi), **NOISE)
    assert p.info["gain_floor_scale"] <= GAIN_ROA_ROOM * np.min(half ** 2 / STD ** 2) * (1 + 1e-12)


def test_more_kept_directions_give_a_bound_no_larger_and_still_above_the_noise(rr_acceleration):
    """gain_directions: with every covariance direction kept the mean is exact, with none the rest is a
    diagonal bound ⪰ the covariance, so for the same gains the first bound is below the second and the
    optimum is too (up to the solver's gap); both stay above a Monte Carlo of the noise on fresh states."""
    r, dom, b = rr_acceleration
    common = dict(domain=dom, bounds=b, law="acceleration", rate=1000.0, alpha=3.0, formulation="cube",
                  objective="min_gain", **NOISE)
    none = ctpdc.design(r, gain_directions=0, **common)
    every = ctpdc.design(r, gain_directions=b.convex_model().p, **common)
    assert none.certified and every.certified, (none.message, every.message)
    lo, hi = every.options["gain_bound"]["bound"], none.options["gain_bound"]["bound"]
    assert lo <= hi * (1 + 2e-3)
    R = np.asarray(every.options["gain_bound"]["weight"])
    noise = np.random.default_rng(5).standard_normal((4000, 4)) * STD
    for d, bound in ((every, lo), (none, hi)):
        theta = domain_theta(d, r, dom, 300, 23)
        mean = np.mean([np.mean(np.einsum("bi,ij,bj->b", noise @ d.gain(t).T, R, noise @ d.gain(t).T)) for t in theta])
        assert mean <= bound
    with pytest.raises(OptionError, match="gain_directions"):
        DesignOptions(gain_directions=-1)
