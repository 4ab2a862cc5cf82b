"""The norm-bounded mass ball M(q) = M0 + M0^½ Δ M0^½, ‖Δ‖₂ ≤ δ < 1 (ctpdc.embedding.mass_ball)
and the descriptor design that uses it through Petersen's lemma (ctpdc.synthesis.lmi).

Independent expected values: generalized eigenvalues of (M(q), M0) from scipy.linalg.eigh at
fresh random q; the ORIGINAL descriptor LMI rebuilt here in numpy (not with ctpdc's code) at
M = M0 + M0^½ Δ M0^½ for random symmetric Δ, at A(θ) vertices / random θ; the true closed loop
(ctpdc.verify)."""

import numpy as np
import pytest
import scipy.linalg as sl

import ctpdc
from ctpdc.embedding.mass import MassBall, MassPolytope, mass_ball
from ctpdc.synthesis import check_design, design, load_design

from test_synthesis import rr_domain, rr_e0, rr_mass, rr_model


def _ball(name, samples=2000):
    r = ctpdc.load_robot(name)
    dom = ctpdc.Domain.from_robot(r) if name != "rr" else rr_domain()
    return r, dom, mass_ball(r, dom, samples=samples, validate=1000, seed=0)


@pytest.fixture(scope="module")
def rr_ball():
    return _ball("rr")[2]


@pytest.fixture(scope="module")
def finger():
    r, dom, b = _ball("finger_edu")
    d = design(r, law="torque", domain=dom, alpha=0.5, samples=4096, seed=0, mass_model=b)
    return r, dom, b, d


# -- (1) the ball contains M(q) ---------------------------------------------------------------
@pytest.mark.parametrize("name", ["rr", "finger_edu", "ur5", "panda"])
def test_ball_contains_mass_matrix_at_fresh_q(name):
    r, dom, b = _ball(name)
    assert 0 < b.delta < 1
    assert b.validation_outside == 0 and b.validation_max <= b.delta
    rng = np.random.default_rng(12345)
    ql, qh, _, _ = dom.state_box()
    Q = rng.uniform(ql, qh, (1500, r.n))
    # independent: generalized eigenvalues of the pencil (M(q), M0), which lie in [1 − δ, 1 + δ]
    # exactly when ‖M0^{-1/2} (M − M0) M0^{-1/2}‖₂ ≤ δ
    lam = np.array([sl.eigh(r.mass_matrix(q), b.M0, eigvals_only=True) for q in Q])
    assert lam.min() >= 1 - b.delta and lam.max() <= 1 + b.delta
    assert np.all(b.contains(np.stack([r.mass_matrix(q) for q in Q[:50]])))
    # and the ball is not vacuous: the sampled spread reaches near its edges
    assert lam.min() < 1 - 0.8 * b.delta or lam.max() > 1 + 0.8 * b.delta


def test_ball_every_member_positive_definite_and_roundtrip(rr_ball):
    b = rr_ball
    rng = np.random.default_rng(3)
    W = sl.sqrtm(b.M0).real
    for _ in range(20):
        D = rng.standard_normal((2, 2))
        D = D + D.T
        D *= b.delta / np.abs(np.linalg.eigvalsh(D)).max()
        assert np.linalg.eigvalsh(b.M0 + W @ D @ W)[0] > 0
    b2 = MassBall.from_dict(b.to_dict())
    assert np.array_equal(b2.M0, b.M0) and b2.delta == b.delta and isinstance(b2, MassBall)


def test_ball_rejects_bad_options():
    r = ctpdc.load_robot("rr")
    with pytest.raises(ctpdc.InputError, match="center"):
        mass_ball(r, rr_domain(), center="median")
    with pytest.raises(ctpdc.InputError, match="delta"):
        MassBall(n=1, M0=np.eye(1), delta=1.0, lower=0.0, upper=2.0, sampled_lower=0.5, sampled_upper=1.5,
                 refined_lower=0.5, refined_upper=1.5, margin=0.0, samples=1, center="mean", validate=0,
                 validation_outside=0, validation_max=0.0)


# -- (2) the Petersen LMI implies the original descriptor LMI ---------------------------------
def _original_lmi(d, A, K, M):
    """λ_max of the descriptor LMI at A (2n, 2n), K = F X (n, 2n), mass matrix M (n, n),
    rebuilt from the design's variables (DESIGN.md §7; reduced form of lmi.py's docstring)."""
    n = d.n
    n2 = 2 * n
    X, alpha, mult = d.X, d.alpha, d.multipliers
    B = np.vstack([np.zeros((n, n)), np.eye(n)])
    AXBK = A @ X + B @ K
    if "Y3" in mult:  # He([[A0 X + B Y3, B Y4], [S_b (A X + B K) − M Y3, −M Y4]]) + 2α diag(X, 0)
        Y3, Y4 = mult["Y3"], mult["Y4"]
        A0 = np.block([[np.zeros((n, n)), np.eye(n)], [np.zeros((n, n2))]])
        Z = np.block([[A0 @ X + B @ Y3, B @ Y4], [AXBK[n:] - M @ Y3, -M @ Y4]])
        d_aux = n
    else:  # He([[X3, X4], [A X + B K − E X3, −E X4]]) + 2α diag(X, 0), E = diag(I, M)
        X3, X4 = mult["X3"], mult["X4"]
        E = np.block([[np.eye(n), np.zeros((n, n))], [np.zeros((n, n)), M]])
        Z = np.block([[X3, X4], [AXBK - E @ X3, -E @ X4]])
        d_aux = n2
    L = Z + Z.T
    L[:n2, :n2] += 2 * alpha * X
    assert L.shape == (n2 + d_aux, n2 + d_aux)
    return np.linalg.eigvalsh(L)[-1]


def _random_deltas(rng, n, delta, count):
    out = []
    for k in range(count):
        D = rng.standard_normal((n, n))
        D = D + D.T
        D /= np.abs(np.linalg.eigvalsh(D)).max()
        out.append(delta * (1.0 if k % 2 == 0 else rng.uniform()) * D)  # half on the sphere ‖Δ‖ = δ
    out.append(delta * np.eye(n))
    out.append(-delta * np.eye(n))
    return out


def _assert_implies(d, rng, count=40):
    b = d.mass_model
    assert isinstance(b, MassBall)
    W = sl.sqrtm(b.M0).real
    model = d.model
    if d.gain_kind == "vertex":
        thetas = model.vertex_parameters()
        K = d.F @ d.X
        pairs = list(zip(thetas, K))
    else:
        lo, hi = model.lower, model.upper
        th = rng.uniform(lo, hi, (12, model.p))
        th[: min(4, len(th))] = np.where(rng.integers(0, 2, (min(4, len(th)), model.p)) == 1, hi, lo)
        pairs = [(t, d.gain(t) @ d.X) for t in th]
    worst = -np.inf
    for Dl in _random_deltas(rng, d.n, b.delta, count):
        M = b.M0 + W @ Dl @ W
        for t, K in pairs[:: max(1, len(pairs) // 16)]:
            worst = max(worst, _original_lmi(d, model.A(t), K, M))
    assert worst < 0, worst
    return worst


@pytest.mark.parametrize("formulation,form", [("vertex", "reduced"), ("vertex", "full"), ("cube", "reduced")])
def test_petersen_implies_original_lmi_rr(rr_ball, formulation, form):
    d = design(None, law="torque", domain=rr_domain(), model=rr_model(), mass_model=rr_ball, formulation=formulation,
               alpha=0.5, mu=200.0, e0=rr_e0(), descriptor_form=form)
    assert d.certified, d.message
    assert d.options["mass_model"]["kind"] == "ball"
    eps = d.multipliers["eps"]
    assert eps.shape == ((2 ** d.model.p,) if formulation == "vertex" else (1,)) and np.all(eps > 0)
    _assert_implies(d, np.random.default_rng(7))


def test_petersen_implies_original_lmi_finger_edu(finger):
    r, dom, b, d = finger
    assert d.certified, d.message
    _assert_implies(d, np.random.default_rng(8), count=30)


def test_check_recomputes_augmented_lmi_and_detects_tampering(rr_ball):
    d = design(None, law="torque", domain=rr_domain(), model=rr_model(), mass_model=rr_ball, formulation="cube",
               alpha=0.5, mu=200.0, e0=rr_e0())
    ch = check_design(d)
    assert ch["passed"] and ch["worst"] < 0
    assert any("Petersen" in g["name"] for g in ch["lmis"])
    # the check uses the returned ε: with ε → 0 the augmented LMI's block −εI is ~0 while its
    # coupling δV ≠ 0, so it cannot be negative definite and the check must fail
    bad = dict(d.multipliers)
    bad["eps"] = d.multipliers["eps"] * 1e-9
    import dataclasses
    assert not check_design(dataclasses.replace(d, multipliers=bad))["passed"]


def test_ball_design_file_roundtrip(rr_ball, tmp_path):
    d = design(None, law="torque", domain=rr_domain(), model=rr_model(), mass_model=rr_ball, formulation="vertex",
               alpha=0.5, mu=200.0, e0=rr_e0())
    path = d.save(tmp_path / "ball.json")
    d2 = load_design(path)
    assert isinstance(d2.mass_model, MassBall) and d2.mass_model.delta == rr_ball.delta
    assert np.array_equal(d2.multipliers["eps"], d.multipliers["eps"])
    ch = check_design(d2)
    assert ch["passed"] and ch["worst"] == pytest.approx(d.check["worst"], rel=1e-9)
    assert "ball" in d2.summary() and "δ" in d2.summary()


# -- automatic choice -------------------------------------------------------------------------
def test_auto_mass_choice_keeps_pd_polytope_and_replaces_indefinite_one():
    # a PD polytope is used as given
    d = design(None, law="torque", domain=rr_domain(), model=rr_model(), mass_model=rr_mass(), formulation="vertex",
               alpha=0.5, mu=200.0, e0=rr_e0())
    assert d.options["mass_model"]["kind"] == "polytope" and isinstance(d.mass_model, MassPolytope)
    # finger_edu's polytope over its limits has an indefinite vertex: 'auto' replaces it by the ball
    r = ctpdc.load_robot("finger_edu")
    dom = ctpdc.Domain.from_robot(r)
    from ctpdc.embedding import mass_model
    poly = mass_model(r, dom, samples=2000, validate=0)
    assert not poly.positive_definite
    d = design(r, law="torque", domain=dom, mass_model=poly, alpha=0.5, samples=2048, diagnose=False)
    assert d.options["mass_model"]["kind"] == "ball" and "not positive definite" in d.options["mass_model"]["reason"]
    assert "ball" in d.summary()
    with pytest.raises(ctpdc.ModelError):
        design(r, law="torque", domain=dom, mass_model=poly, mass="polytope", alpha=0.5, samples=2048)


def test_no_mass_model_gives_uncertified_design(monkeypatch):
    import ctpdc.embedding.mass as mass_mod

    def boom(*a, **k):
        raise ctpdc.InputError("mass_ball: synthetic failure")
    monkeypatch.setattr(mass_mod, "mass_ball", boom)
    r = ctpdc.load_robot("finger_edu")
    d = design(r, law="torque", alpha=0.5, samples=2048)
    assert not d.certified and d.status == "unknown"
    assert "synthetic failure" in d.message
    text = d.summary()  # no TypeError on roa level None
    assert "n/a" in text


# -- (3) finger_edu over its joint box, verified on the true loop -----------------------------
def test_finger_edu_ball_design_certified_and_verified(finger):
    r, dom, b, d = finger
    assert d.certified and d.formulation == "cube" and d.inertia == "descriptor"
    v = ctpdc.verify(d, r, samples=3000, seed=11, n_jobs=1)
    assert v.true_decay.violations == 0 and v.worst_eigenvalue < 0, v.summary()
    assert v.mass_outside == 0 and v.theta_outside == 0
    assert v.true_rate >= d.alpha


def test_ball_membership_in_verify_matches_the_spectral_norm(finger):
    """verify's mass_inside (Cholesky tests of (1 + δ)M0 − M and M − (1 − δ)M0) is
    ‖M0^{-1/2}(M − M0)M0^{-1/2}‖₂ < δ recomputed with numpy's matrix 2-norm; δ is set to the
    median norm of the sampled states so that both answers occur."""
    import dataclasses
    from ctpdc.verification import evaluate
    r, dom, b, d = finger
    q, v, qd, vd = dom.sample(200, np.random.default_rng(12))
    W = np.asarray(b.inv_sqrt(), float)
    M0 = np.asarray(b.M0, float).reshape(r.n, r.n)
    norms = np.array([np.linalg.norm(W @ (r.mass_matrix(x) - M0) @ W, 2) for x in q])
    delta = float(np.median(norms))
    small = dataclasses.replace(d, mass_model=dataclasses.replace(b, delta=delta))
    got = evaluate(small, r, q, v, qd, vd).mass_inside
    clear = np.abs(norms - delta) > 1e-9
    assert np.array_equal(got[clear], (norms < delta)[clear])
    assert 50 < np.count_nonzero(got) < 150


# -- (4) the paper's RR settings with the ball forced -----------------------------------------
def test_rr_ball_forced_feasible_at_paper_settings(rr_ball):
    r = ctpdc.load_robot("rr")
    d = design(r, law="torque", domain=rr_domain(), model=rr_model(), mass="ball", alpha=0.5, mu=200.0, e0=rr_e0(),
               formulation="vertex")
    assert d.certified, d.message
    assert isinstance(d.mass_model, MassBall)
    v = ctpdc.verify(d, r, samples=2000, seed=5, n_jobs=1, adversarial=False)
    assert v.true_decay.violations == 0, v.summary()


def test_to_cvxpy_matches_conic_assembly_for_the_ball(rr_ball):
    """The cvxpy view of a ball problem has the same constraints: the conic solution satisfies it."""
    from ctpdc.synthesis import build_problem, solve_problem
    prob = build_problem(rr_model(), formulation="cube", alpha=0.5, mu=200.0, e0=rr_e0(), inertia="descriptor",
                         mass_model=rr_ball)
    res = solve_problem(prob)
    assert res.status == "optimal"
    cp_prob, x = prob.to_cvxpy()
    x.value = res.x
    worst = max(float(np.linalg.eigvalsh(0.5 * (c.args[0].value + c.args[0].value.T))[0]) for c in cp_prob.constraints)
    assert worst >= -1e-7 and "eps" in prob.blocks
