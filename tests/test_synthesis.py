"""LMI synthesis (issue 4) on the paper's RR example, plus the descriptor design and the
region of attraction (issue 5). Expected values are independent of the code under test:
the paper's settings, the closed-form RR model (tests/rr_closed_form.py), eigenvalues of
the closed loop recomputed here with numpy, and the equivalence vertex ≡ paper."""

import numpy as np
import pytest

import ctpdc
from ctpdc.embedding.convex import ConvexModel
from ctpdc.errors import InputError
from ctpdc.synthesis import (StoredMassModel, build_problem, check_design, design, paper_classes,
                             region_of_attraction, solve_problem)

import rr_closed_form as rr_cf

ENTRIES = [(0, 0, 0), (0, 0, 1), (1, 0, 0), (1, 0, 1), (0, 1, 0), (0, 1, 1), (1, 1, 0)]


def rr_bounds():
    """Exact ranges of the scheduled entries over q ∈ [−π, π]², |v| ≤ 5, from the closed form
    ∂N/∂q, ∂N/∂v (DESIGN.md §5: over a box they equal the ranges of N1, N2)."""
    m2a1a2 = rr_cf.M2 * rr_cf.A1 * rr_cf.A2
    g1 = (rr_cf.M1 + rr_cf.M2) * rr_cf.G * rr_cf.A1
    g2 = rr_cf.M2 * rr_cf.G * rr_cf.A2
    vmax = 5.0
    return np.array([g1 + g2,                          # −∂n1/∂q1 = g1 sin q1 + g2 sin(q1+q2)
                     m2a1a2 * 3 * vmax ** 2 + g2,      # (2 v1 v2 + v2²) cos q2 ... ≤ 75
                     m2a1a2 * 2 * vmax,                # ∂n1/∂v1 = −2 m2a1a2 v2 sin q2
                     m2a1a2 * 4 * vmax,                # ∂n1/∂v2 = −2 m2a1a2 (v1 + v2) sin q2
                     g2,                               # ∂n2/∂q1
                     m2a1a2 * vmax ** 2 + g2,          # ∂n2/∂q2 = m2a1a2 v1² cos q2 − g2 sin(q1+q2)
                     m2a1a2 * 2 * vmax])               # ∂n2/∂v1 = 2 m2a1a2 v1 sin q2


def rr_model():
    b = rr_bounds()
    return ConvexModel.from_entries(2, ENTRIES, -b, b)


def rr_mass():
    """M(q) = M_c + cos(q2) H, cos q2 ∈ [−1, 1], read off the closed form."""
    Mc = 0.5 * (rr_cf.mass_matrix([0, np.pi / 2]) + rr_cf.mass_matrix([0, -np.pi / 2]))
    H = rr_cf.mass_matrix([0, 0.0]) - Mc
    return StoredMassModel(M_const=Mc, H=H[None], lower=[-1.0], upper=[1.0], names=("cos q2",))


def rr_domain():
    return ctpdc.Domain([-np.pi] * 2, [np.pi] * 2, [-5.0] * 2, [5.0] * 2)


def rr_e0():
    """ē(0) from q(0) = [1, 1], v(0) = [4, 4] and the desired trajectory at t = 0 (DESIGN.md §8)."""
    t = 0.0
    qd = np.array([2 / np.pi * np.sin(t) + 2 / (3 * np.pi) * np.sin(3 * t),
                   0.1 * np.sin(5 * t) - 0.3 * np.cos(6 * t + np.pi / 4)])
    vd = np.array([2 / np.pi * np.cos(t) + 2 / np.pi * np.cos(3 * t),
                   0.5 * np.cos(5 * t) + 1.8 * np.sin(6 * t + np.pi / 4)])
    return np.concatenate([qd - [1.0, 1.0], vd - [4.0, 4.0]])


def paper_design(formulation, **kw):
    opts = dict(model=rr_model(), domain=rr_domain(), law="torque", formulation=formulation, inertia="ignore",
                alpha=0.5, mu=200.0, e0=rr_e0())
    opts.update(kw)
    return design(**opts)


@pytest.fixture(scope="module")
def vertex_rr():
    return paper_design("vertex")


@pytest.fixture(scope="module", params=["reduced", "full"])
def desc_rr(request):
    return paper_design("vertex", inertia="descriptor", mass_model=rr_mass(), descriptor_form=request.param)


def random_theta(model, count, rng):
    return rng.uniform(model.lower, model.upper, (count, model.p))


def decay_eigs(d, theta, Minv=None):
    """λ_max(He(P D (A(θ) + B F(θ))) + 2αP), D = diag(I, M⁻¹) (identity if Minv is None)."""
    A = d.model.A(theta) + d.model.B @ d.gain(theta)
    if Minv is not None:
        n = d.model.n
        D = np.tile(np.eye(2 * n), (len(theta), 1, 1))
        D[:, n:, n:] = Minv
        A = D @ A
    PA = d.P @ A
    return np.linalg.eigvalsh(PA + np.swapaxes(PA, 1, 2) + 2 * d.alpha * d.P)[:, -1]


# ------------------------------------------------------------------------------ the paper's example
def test_e0_and_bounds_match_design_note():
    np.testing.assert_allclose(rr_e0(), [-1.0, -1.2121, -2.7268, -2.2272], atol=1e-4)
    np.testing.assert_allclose(rr_bounds(), [29.43, 47.31, 5, 10, 9.81, 22.31, 5], atol=1e-12)


def test_vertex_feasible_with_128_gains_and_check(vertex_rr, rng):
    d = vertex_rr
    assert d.status == "optimal" and d.certified, d.message
    assert d.formulation == "vertex" and d.gain_kind == "vertex" and d.F.shape == (128, 2, 4)
    assert d.check["passed"] and d.check["worst"] < 0
    # independent: the Lyapunov decrease of the modelled loop (D = I) at vertices and random θ
    assert decay_eigs(d, d.model.vertex_parameters()).max() < 0
    assert decay_eigs(d, random_theta(d.model, 2000, rng)).max() < 0
    # input bound: ‖F_j ē‖ ≤ μ on {ēᵀPē ≤ 1}, and e0 inside it
    w, U = np.linalg.eigh(d.X)
    Xh = (U * np.sqrt(w)) @ U.T
    assert np.linalg.norm(d.F @ Xh, ord=2, axis=(1, 2)).max() <= 200.0
    assert rr_e0() @ d.P @ rr_e0() <= 1.0
    np.testing.assert_allclose(d.P @ d.X, np.eye(4), atol=1e-9)


def test_gain_is_the_weighted_sum_of_vertex_gains(vertex_rr, rng):
    d = vertex_rr
    th = random_theta(d.model, 5, rng)
    for t in th:
        expect = np.tensordot(d.model.weights(t), d.F, axes=1)
        np.testing.assert_allclose(d.gain(t), expect, rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(d.gain(th), np.stack([d.gain(t) for t in th]), atol=1e-9)
    np.testing.assert_allclose(d.gain(d.model.vertex_parameters()[37]), d.F[37], atol=1e-9)


def test_paper_feasible_and_equivalent_to_vertex():
    dp = paper_design("paper")
    assert dp.status == "optimal" and dp.certified and dp.F.shape == (128, 2, 4)
    assert dp.options["lmis"][0] == {"name": "decay (paper class)", "count": 3 ** 7, "size": 4}
    # common objective: smallest μ at α = 0.5, on the two LMI sets
    mv = paper_design("vertex", objective="min_mu")
    mp = paper_design("paper", objective="min_mu")
    assert mv.certified and mp.certified
    assert mp.mu == pytest.approx(mv.mu, rel=1e-5)
    assert mv.mu < 200.0


def test_paper_classes_are_averages_of_vertex_pairs(rng):
    """Each class sum Σ_{(i,j) in class} (A_i + B F_j) equals its size × (A(θ^c) + B K̄_c): brute force on p = 3."""
    b = rr_bounds()[:3]
    model = ConvexModel.from_entries(2, ENTRIES[:3], -b, b)
    W, Ac, _ = paper_classes(model)
    Kv = rng.normal(size=(8, 2, 4))
    Av = model.vertices()
    sums = {}
    for i in range(8):
        for j in range(8):
            c = sum(((i >> k & 1) + (j >> k & 1)) * 3 ** k for k in range(3))
            s, cnt = sums.get(c, (0.0, 0))
            sums[c] = (s + Av[i] + model.B @ Kv[j], cnt + 1)
    Kbar = np.tensordot(W.toarray(), Kv, axes=1)
    for c, (s, cnt) in sums.items():
        np.testing.assert_allclose(s / cnt, Ac[c] + model.B @ Kbar[c], atol=1e-12)
    assert len(sums) == 27


def test_cube_feasible_and_decay_holds_inside_the_box(rng):
    d = paper_design("cube")
    assert d.status == "optimal" and d.certified, d.message
    assert d.gain_kind == "affine" and d.F.shape == (8, 2, 4)
    assert decay_eigs(d, d.model.vertex_parameters()).max() < 0
    assert decay_eigs(d, random_theta(d.model, 2000, rng)).max() < 0
    assert d.check["mu_checked"] <= 200.0  # exact at the 128 vertices


def test_scaling_does_not_change_the_optimum():
    a = paper_design("vertex", objective="min_mu", scaling=True)
    b = paper_design("vertex", objective="min_mu", scaling=False)
    assert a.certified and b.certified
    assert a.mu == pytest.approx(b.mu, rel=1e-5)


def test_conic_assembly_agrees_with_cvxpy():
    """The hand-assembled conic data (svec order, signs) gives cvxpy's own optimum."""
    pytest.importorskip("cvxpy")
    prob = build_problem(rr_model(), formulation="cube", alpha=0.5, e0=rr_e0(), objective="min_mu")
    direct = solve_problem(prob)
    cvx, x = prob.to_cvxpy()
    cvx.solve(solver="CLARABEL")
    assert direct.status == "optimal" and cvx.status == "optimal"
    assert float(prob.c @ x.value) == pytest.approx(float(prob.c @ direct.x), rel=1e-5)
    scs = solve_problem(prob, "SCS")
    assert scs.status in ("optimal", "optimal_inaccurate")
    assert float(prob.c @ scs.x) == pytest.approx(float(prob.c @ direct.x), rel=1e-3)


def test_a_solve_gives_the_same_point_every_time():
    """Clarabel on one thread (ctpdc.parallel.clarabel_settings): the same problem twice, the same
    returned point bit for bit (a cube problem of the RR arm with many cones)."""
    from ctpdc.parallel import clarabel_settings

    s = clarabel_settings()
    assert s.max_threads == 1 and not s.verbose
    prob = build_problem(rr_model(), formulation="cube", alpha=0.5, e0=rr_e0(), objective="min_mu")
    first, second = solve_problem(prob), solve_problem(prob)
    assert first.status == "optimal"
    np.testing.assert_array_equal(first.x, second.x)


def test_infeasible_request_explains_what_to_relax():
    d = paper_design("vertex", mu=1.0)
    assert d.status == "infeasible" and not d.certified
    assert "increase mu" in d.message
    mv = paper_design("vertex", objective="min_mu")
    assert d.options["diagnosis"]["min_mu_at_alpha"] == pytest.approx(mv.mu, rel=1e-5)
    assert np.all(np.isnan(d.F)) and d.roa["level"] is None


def test_solver_failure_is_unknown_not_infeasible():
    prob = build_problem(rr_model(), formulation="vertex", alpha=0.5, mu=200.0, e0=rr_e0())
    res = solve_problem(prob, max_iter=2)
    assert res.status == "unknown" and "MaxIterations" in res.message and res.x is None


def test_check_fails_for_a_wrong_design(vertex_rr):
    import dataclasses
    bad = dataclasses.replace(vertex_rr, F=vertex_rr.F * 0.01)
    c = check_design(bad)
    assert not c["passed"] and c["worst"] > 0


def test_unknown_options_are_errors():
    with pytest.raises(InputError, match="formulation"):
        paper_design("vertices")
    with pytest.raises(InputError, match="objective"):
        paper_design("vertex", objective="fast")
    with pytest.raises(InputError, match="e0"):
        design(law="torque", model=rr_model(), domain=rr_domain(), formulation="vertex", inertia="ignore", mu=200.0)
    with pytest.raises(InputError, match="paper"):
        paper_design("paper", inertia="descriptor", mass_model=rr_mass())


# ------------------------------------------------------------------------------ descriptor (issue 5)
def test_descriptor_design_holds_on_the_true_loop(desc_rr, rng):
    d = desc_rr
    assert d.inertia == "descriptor" and d.status == "optimal" and d.certified, d.message
    size = {"reduced": 6, "full": 8}[d.options["descriptor_form"]]  # 3n or 4n
    assert d.options["lmis"][2] == {"name": "decay (vertex × mass vertex)", "count": 256, "size": size}
    assert d.alpha == 0.5
    # the claim: λ_max(He(P D (A + B F)) + 2αP) < 0 with D = diag(I, M(q)⁻¹), the true M from the
    # closed form at random q2 and θ anywhere in the box (θ and q are independent here: a superset)
    th = random_theta(d.model, 3000, rng)
    q2 = rng.uniform(-np.pi, np.pi, 3000)
    Minv = np.linalg.inv(np.stack([rr_cf.mass_matrix([0.0, a]) for a in q2]))
    assert decay_eigs(d, th, Minv).max() < 0


def test_ignore_design_is_not_a_certificate_for_the_true_loop(vertex_rr, rng):
    """DESIGN.md §7: the Theorem-1 design violates the decay with D = diag(I, M⁻¹) somewhere."""
    th = random_theta(vertex_rr.model, 3000, rng)
    q2 = rng.uniform(-np.pi, np.pi, 3000)
    Minv = np.linalg.inv(np.stack([rr_cf.mass_matrix([0.0, a]) for a in q2]))
    assert (decay_eigs(vertex_rr, th, Minv) > 0).mean() > 0.01


def test_descriptor_forms_agree_on_the_optimum():
    """The reduced (3n) and full (4n) descriptor LMIs give the same smallest μ on RR."""
    mu = [paper_design("vertex", inertia="descriptor", mass_model=rr_mass(), objective="min_mu",
                       descriptor_form=f).mu for f in ("reduced", "full")]
    assert mu[0] == pytest.approx(mu[1], rel=1e-4)


@pytest.mark.parametrize("form", ["reduced", "full"])
def test_descriptor_cube_and_max_alpha(rng, form):
    d = paper_design("cube", inertia="descriptor", mass_model=rr_mass(), objective="max_alpha", alpha_tol=0.05,
                     descriptor_form=form)
    assert d.certified and d.gain_kind == "affine"
    assert d.alpha >= 0.5  # feasible at the paper's α, so the bisection can only go up
    th = random_theta(d.model, 2000, rng)
    q2 = rng.uniform(-np.pi, np.pi, 2000)
    Minv = np.linalg.inv(np.stack([rr_cf.mass_matrix([0.0, a]) for a in q2]))
    assert decay_eigs(d, th, Minv).max() < 0
    # above the certified α (by more than the tolerance) the request is infeasible, and the
    # report gives the largest feasible α found
    high = paper_design("cube", inertia="descriptor", mass_model=rr_mass(), alpha=10.0)
    assert high.status == "infeasible"
    assert "decrease alpha" in high.message
    assert high.options["diagnosis"]["max_alpha_at_mu"] <= d.alpha * 1.06


def test_auto_rule():
    d = design(law="torque", model=rr_model(), domain=rr_domain(), mass_model=rr_mass(), alpha=0.5, mu=200.0,
               e0=rr_e0())
    assert d.inertia == "descriptor" and d.formulation == "vertex"  # 2^(7+1) ≤ 1024
    assert d.options["auto_rule"].startswith("auto")


# ------------------------------------------------------------------------------ region of attraction
def test_region_of_attraction_is_the_largest_level_set_in_the_box(vertex_rr, rng):
    d = vertex_rr
    rng_q = ([-0.9, -0.5], [0.9, 0.5], [-1.3, -2.4], [1.3, 2.4])
    roa = region_of_attraction(d.P, d.domain, rng_q, rr_e0())
    c = roa["level"]
    lo, hi = np.array(roa["box_lower"]), np.array(roa["box_upper"])
    np.testing.assert_allclose(lo, [0.9 - np.pi, 0.5 - np.pi, 1.3 - 5, 2.4 - 5])
    # points on the level set {ēᵀPē = c}: inside the box, and touching it in the limit
    L = np.linalg.cholesky(np.linalg.inv(d.P))
    u = rng.normal(size=(20000, 4))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    pts = np.sqrt(c) * u @ L.T
    assert np.all(pts <= hi + 1e-12) and np.all(pts >= lo - 1e-12)
    # the touching point: ē* = c P⁻¹ e_i / √(c P⁻¹_ii) for the binding coordinate i
    Pi = np.linalg.inv(d.P)
    ratios = np.sqrt(c * np.diag(Pi)) / np.minimum(-lo, hi)
    assert ratios.max() == pytest.approx(1.0, rel=1e-12)
    i = int(np.argmax(ratios))
    star = np.sqrt(c) * Pi[:, i] / np.sqrt(Pi[i, i])
    assert star @ d.P @ star == pytest.approx(c, rel=1e-10)
    assert roa["e0_inside"] == bool(rr_e0() @ d.P @ rr_e0() <= c)


def test_design_reports_roa(vertex_rr):
    r = vertex_rr.roa
    assert r["level"] > 0 and r["e0_level"] == pytest.approx(rr_e0() @ vertex_rr.P @ rr_e0())
    assert "center" in r["source"]


def test_descriptor_refuses_a_mass_box_with_singular_matrices():
    from ctpdc.errors import ModelError
    mm = rr_mass()
    wide = StoredMassModel(M_const=mm.M_const, H=mm.H, lower=[-3.0], upper=[3.0])  # M(−3) is indefinite
    assert np.linalg.eigvalsh(wide.vertices()[0])[0] < 0
    with pytest.raises(ModelError, match="positive definite"):
        paper_design("vertex", inertia="descriptor", mass_model=wide)
