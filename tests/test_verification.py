"""Verification on the true closed loop (issue 5): the check can fail, it agrees with an
independent recomputation, its counts and seeding are reproducible, and on the paper's
example it shows the M(q) gap of Theorem 1 while the descriptor design holds."""

import dataclasses
import json
from types import SimpleNamespace

import numpy as np
import pytest
import scipy.linalg as sla

import ctpdc
from ctpdc.embedding import ConvexModel, Domain
from ctpdc.embedding.mass import mass_model
from ctpdc.errors import InputError
from ctpdc.scheduling import controller_spec
from ctpdc.verification import CHUNK, Verification, choose_nodes, evaluate, verify
from ctpdc.verification.loop import ClosedLoops, ModelBlock
from ctpdc.verification.plan import check_batch
from ctpdc.verification.proofs import extremes
from ctpdc.verification.workspace import FRESH, Workspace

import rr_closed_form as rr_cf


# ------------------------------------------------------------------ stand-in designs
def _plain_model(robot, domain, *, count=3000, margin=0.05, seed=1, shrink=None):
    """A plain ConvexModel whose bounds come from sampled Jacobians over the (q, v) box."""
    rng = np.random.default_rng(seed)
    q = rng.uniform(domain.q_lower, domain.q_upper, (count, robot.n))
    v = rng.uniform(domain.v_lower, domain.v_upper, (count, robot.n))
    Z = -np.array([np.stack(robot.nonlinear_effects_derivatives(a, b)) for a, b in zip(q, v)])
    lo, hi = Z.min(0), Z.max(0)
    ent = np.array([(m, i, j) for m in range(2) for i in range(robot.n) for j in range(robot.n)
                    if hi[m, i, j] - lo[m, i, j] > 1e-9])
    lo, hi = lo[tuple(ent.T)], hi[tuple(ent.T)]
    mid, half = 0.5 * (lo + hi), 0.5 * (hi - lo) * (1 + 2 * margin)
    if shrink is not None:
        half = half * shrink
    return ConvexModel.from_entries(robot.n, ent, mid - half, mid + half, constants=Z.mean(0))


def cancelling_design(robot, *, alpha=0.5, scale=1.0, shrink=None, domain=None):
    """Affine gain that cancels the model exactly: A(θ) + B F(θ) = A0 + B F0 for every θ,
    and P with He(P (A0 + B F0)) + 2αP = −I. So the model check is −1 at every state
    (closed form), and the true loop differs from it only through M(q)⁻¹."""
    domain = Domain.from_robot(robot) if domain is None else domain
    model = _plain_model(robot, domain, shrink=shrink)
    n, p = robot.n, model.p
    F0 = -np.hstack([16.0 * np.eye(n), 8.0 * np.eye(n)])
    F = np.zeros((p + 1, n, 2 * n))
    F[0] = F0 - model.A_const[n:]
    F[1:] = -model.G[:, n:, :]
    F *= scale
    Acl0 = np.zeros((2 * n, 2 * n))
    Acl0[:n, n:] = np.eye(n)
    Acl0[n:] = F0
    P = sla.solve_continuous_lyapunov((Acl0 + alpha * np.eye(2 * n)).T, -np.eye(2 * n))
    return SimpleNamespace(P=0.5 * (P + P.T), alpha=alpha, gain_kind="affine", F=F, model=model, domain=domain,
                           inertia="ignore", formulation="standin",
                           gain=lambda th: F[0] + np.tensordot(th, F[1:], axes=1))


def vertex_design(robot, *, seed=3):
    """Vertex gains (random around a PD gain) over a plain model, for the gain-formula check."""
    d = cancelling_design(robot)
    model = d.model
    rng = np.random.default_rng(seed)
    F = d.F[0] + rng.normal(size=(2 ** model.p, robot.n, 2 * robot.n))
    return SimpleNamespace(**{**vars(d), "gain_kind": "vertex", "F": F,
                              "gain": lambda th: np.tensordot(model.weights(th), F, axes=1)})


def _by_hand(design, robot, q, v, q_d, v_d, M=None):
    """λ_max(He(P D (A + B F)) + 2αP) rebuilt from scratch: ctpdc.factorize (adaptive),
    M from ``M`` or robot.mass_matrix, F from design.gain, eigenvalues by numpy."""
    n = robot.n
    f = ctpdc.factorize(robot, q, v, q_d, v_d)
    A = np.block([[np.zeros((n, n)), np.eye(n)], [-f.N1, -f.N2]])
    theta = design.model.parameters(f.N1, f.N2)
    Bm = np.vstack([np.zeros((n, n)), np.eye(n)])
    Acl = A + Bm @ np.asarray(design.gain(theta))
    Mq = robot.mass_matrix(q) if M is None else M
    D = sla.block_diag(np.eye(n), np.linalg.inv(Mq))
    out = {}
    for name, X in (("true", D @ Acl), ("model", Acl)):
        H = design.P @ X + (design.P @ X).T
        out[name + "_decay"] = np.linalg.eigvalsh(H + 2 * design.alpha * design.P).max()
        out[name + "_plain"] = np.linalg.eigvalsh(H).max()
    return out


@pytest.fixture(scope="module")
def rr():
    return ctpdc.load_robot("rr")


@pytest.fixture(scope="module")
def panda():
    return ctpdc.load_robot("panda")


def _paper_e0():
    """ē(0) of the paper's example: q(0) = [1, 1], v(0) = [4, 4] (DESIGN.md §8)."""
    qd0 = np.array([0.0, -0.3 * np.cos(np.pi / 4)])
    vd0 = np.array([2 / np.pi + 2 / np.pi, 0.5 + 1.8 * np.sin(np.pi / 4)])
    return np.concatenate([qd0 - 1.0, vd0 - 4.0])


@pytest.fixture(scope="module")
def rr_designs(rr):
    """The paper's example designed two ways: Theorem 1 in its exact vertex form (ignores
    M(q)) and the rigorous descriptor form; α = 0.5, μ = 200, ē(0) of the paper."""
    e0 = _paper_e0()
    assert np.allclose(e0, [-1, -1.2121, -2.7268, -2.2272], atol=1e-4)
    dom = Domain.from_robot(rr)
    bounds = ctpdc.sector_bounds(rr, dom, samples=5000, validate=5000, n_jobs=1)
    masses = mass_model(rr, dom, samples=5000, validate=5000, n_jobs=1)
    out = {}
    for inertia in ("ignore", "descriptor"):
        d = ctpdc.design(rr, law="torque", formulation="vertex", inertia=inertia, alpha=0.5, mu=200.0, e0=e0,
                         bounds=bounds, mass_model=masses if inertia == "descriptor" else None)
        assert d.certified, d.message
        out[inertia] = d
    return out


# ------------------------------------------------------------------ the paper's example (issue 5)
def test_theorem1_design_violates_on_the_true_loop_but_not_on_its_model(rr, rr_designs):
    """DESIGN.md §7: the Theorem-1 certificate drops M(q)⁻¹; on the real arm V̇ ≤ −2αV
    fails at a large fraction of states (~28 % reported there), while the model it was
    designed for shows none."""
    d = rr_designs["ignore"]
    v = verify(d, rr, samples=4000, seed=1, adversarial=False, n_jobs=1)
    assert v.violation_fraction > 0.1 and v.true_plain.fraction > 0.05 and not v.holds
    assert v.model_decay.violations == 0 and v.model_plain.violations == 0
    assert v.model_decay.worst < 0 and v.model_rate >= d.alpha
    assert v.true_rate < 0  # V even grows somewhere


def test_descriptor_design_holds_on_fresh_states_and_adversarially(rr, rr_designs):
    d = rr_designs["descriptor"]
    v = verify(d, rr, samples=5000, seed=2, adversarial=True, n_jobs=1)
    assert v.true_decay.violations == 0 and v.true_plain.violations == 0
    assert v.adversarial is not None and v.adversarial.worst < 0 and v.worst_eigenvalue < 0
    assert v.holds and v.true_rate >= d.alpha
    assert v.mass_outside == 0 and v.theta_outside == 0 and v.model_holds
    # the model searches find the robot inside its model (RR: bounds and mass polytope proven)
    for s in (v.theta_search, v.mass_search):
        assert s is not None and s.excess <= 0 and s.inside and s.evaluations > 0
        assert s.excess >= s.sampled_excess - 1e-9  # it starts from the sampled largest excursion
    assert "θ stays in the model's box: largest excursion found" in v.summary()
    # stored in the design file and read back
    stored = d.with_verification(v.to_dict())
    text = json.dumps(stored.to_dict(), allow_nan=False)
    assert Verification.from_dict(json.loads(text)["verification"]) == v
    # a record written before the model searches loads with them absent
    old = json.loads(text)["verification"]
    for k in ("theta_search", "mass_search", "model_holds"):
        old.pop(k)
    assert Verification.from_dict(old) == dataclasses.replace(v, theta_search=None, mass_search=None)


def _excursion(theta, lower, upper):
    """max_k max(θ_k − upper_k, lower_k − θ_k) / span_k, by hand."""
    return float(np.max(np.maximum(theta - upper, lower - theta) / (upper - lower)))


def test_narrowed_model_box_is_reported_with_the_state(rr, rr_designs, tmp_path):
    """A saved RR design whose model's largest θ range is cut at its middle (through the API:
    the design re-saved and loaded) does not hold, and verify names a state where θ leaves the
    box, by as much as ctpdc.factorize and the model's θ map say there."""
    d = rr_designs["descriptor"]
    m = d.model
    k = int(np.argmax(m.upper - m.lower))
    upper = m.upper.copy()
    upper[k] = 0.5 * (m.lower[k] + m.upper[k])
    path = dataclasses.replace(d, model=dataclasses.replace(m, upper=upper)).save(tmp_path / "narrowed.json")
    loaded = ctpdc.load_design(path)
    assert np.array_equal(loaded.model.upper, upper)
    v = verify(loaded, rr, samples=500, seed=6, adversarial=True, n_jobs=1)
    assert v.theta_outside > 0 and not v.model_holds and not v.holds
    s = v.theta_search
    assert s.excess > 0 and not s.inside and s.parameter == m.names[k]
    assert s.excess >= s.sampled_excess - 1e-9
    q, qv, qd, vd = s.state.arrays()
    assert loaded.domain.contains(q, qv, qd, vd)
    f = ctpdc.factorize(rr, q, qv, qd, vd)
    theta = loaded.model.parameters(f.N1, f.N2)
    assert theta[k] > upper[k] and not loaded.model.in_domain(theta)
    assert s.excess == pytest.approx(_excursion(theta, m.lower, upper), abs=1e-9)
    text = v.summary()
    assert s.line() in text and f"θ leaves the model's box at {s.state.text(', ')}" in s.line()
    back = Verification.from_dict(json.loads(json.dumps(v.to_dict(), allow_nan=False)))
    assert back == v and not back.holds


def test_model_search_finds_an_excursion_the_samples_miss(rr, rr_designs):
    """The bound that the intact design's search comes closest to is moved inside past the θ found
    there, by half the gap between the searched and the sampled largest excursions (so every
    sampled θ stays inside): 200 samples see no θ outside the box, the search does, and the
    verification does not hold."""
    d = rr_designs["descriptor"]
    m = d.model
    s0 = verify(d, rr, samples=200, seed=3, adversarial=True, n_jobs=1).theta_search
    k = m.names.index(s0.parameter)
    f = ctpdc.factorize(rr, *s0.state.arrays())
    theta_k, span = m.parameters(f.N1, f.N2)[k], m.upper[k] - m.lower[k]
    cut = 0.5 * (s0.excess - s0.sampled_excess) * span
    assert cut > 0
    lower, upper = m.lower.copy(), m.upper.copy()
    if upper[k] - theta_k < theta_k - lower[k]:
        upper[k] = theta_k - cut
    else:
        lower[k] = theta_k + cut
    narrowed = dataclasses.replace(d, model=dataclasses.replace(m, lower=lower, upper=upper))
    v = verify(narrowed, rr, samples=200, seed=3, adversarial=True, n_jobs=1)
    assert v.theta_outside == 0 and v.theta_search.excess > 0 and not v.holds
    assert v.theta_search.parameter == m.names[k]
    f = ctpdc.factorize(rr, *v.theta_search.state.arrays())
    assert v.theta_search.excess == pytest.approx(_excursion(narrowed.model.parameters(f.N1, f.N2), lower, upper),
                                                  abs=1e-9)
    first = v.summary().splitlines()
    assert ("DOES NOT HOLD: the robot leaves the design's model" in first[0] or "VIOLATED" in first[0])
    assert v.theta_search.line() == first[1].strip()  # the state, right under the verdict


def test_narrowed_mass_model_is_reported_with_the_state(rr, rr_designs):
    """A descriptor design whose mass polytope has one φ range cut at its middle: M(q) leaves
    it, at a state where φ(M(q)) from the closed-form RR mass matrix is outside the box."""
    d = rr_designs["descriptor"]
    mm = d.mass_model
    j = int(np.argmax(mm.upper - mm.lower))
    upper = mm.upper.copy()
    upper[j] = 0.5 * (mm.lower[j] + mm.upper[j])
    narrowed = dataclasses.replace(d, mass_model=dataclasses.replace(mm, upper=upper))
    v = verify(narrowed, rr, samples=300, seed=7, adversarial=True, n_jobs=1)
    assert v.mass_outside > 0 and not v.model_holds and not v.holds
    s = v.mass_search
    assert s.model == "mass" and s.per_span and s.excess > 0 and s.parameter == mm.names[j]
    phi = narrowed.mass_model.parameters(rr_cf.mass_matrix(np.array(s.state.q)))
    assert phi[j] > upper[j]
    assert s.excess == pytest.approx(_excursion(phi, mm.lower, upper), abs=1e-9)
    assert s.line() in v.summary()


def test_loaded_design_verifies_identically(rr, rr_designs, tmp_path):
    d = rr_designs["descriptor"]
    path = d.save(tmp_path / "design.json")
    loaded = ctpdc.load_design(path)
    a = verify(d, rr, samples=600, seed=4, adversarial=False, n_jobs=1).to_dict()
    b = verify(loaded, rr, samples=600, seed=4, adversarial=False, n_jobs=1).to_dict()
    for x in (a, b):
        for k in ("time", "sampling_time", "throughput"):
            x.pop(k)
    assert a == b


def test_real_design_with_gains_cut_by_100_is_caught(rr, rr_designs):
    d = rr_designs["descriptor"]
    bad = dataclasses.replace(d, F=d.F / 100.0)
    v = verify(bad, rr, samples=1000, seed=3, adversarial=False, n_jobs=1)
    assert v.violation_fraction > 0.5 and not v.holds and v.model_decay.violations > 0


def test_real_design_values_match_hand_recomputation(rr, rr_designs):
    rng = np.random.default_rng(17)
    for d in rr_designs.values():
        q, v, qd, vd = d.domain.sample(3, rng)
        vals = evaluate(d, rr, q, v, qd, vd)
        for b in range(3):
            ref = _by_hand(d, rr, q[b], v[b], qd[b], vd[b], M=rr_cf.mass_matrix(q[b]))
            for key in ("true_decay", "true_plain"):
                assert getattr(vals, key)[b] == pytest.approx(ref[key], abs=1e-9 * (1 + abs(ref[key])))
            if d.inertia == "ignore":  # the model check is the same loop without M(q)⁻¹
                assert vals.model_decay[b] == pytest.approx(ref["model_decay"], abs=1e-9)
            else:  # the descriptor model includes M(q) (exact for the RR arm: affine in cos q2)
                assert vals.model_decay[b] == pytest.approx(ref["true_decay"], abs=1e-8)


def test_descriptor_model_check_uses_the_mass_models_reconstruction(rr, rr_designs):
    """The model loop of a descriptor design is diag(I, M̃⁻¹)(A(θ) + B F) with M̃ = M_c + Σ φ_l H_l
    the mass model's reconstruction: equal to the true loop when M̃ = M (rr's exact model),
    and recomputed by hand when the reconstruction is shifted on purpose."""
    d = rr_designs["descriptor"]
    mm = d.mass_model
    shifted = dataclasses.replace(d, mass_model=dataclasses.replace(mm, M_const=mm.M_const + 0.05 * np.eye(2)))
    rng = np.random.default_rng(23)
    q, v, qd, vd = d.domain.sample(5, rng)
    vals = evaluate(shifted, rr, q, v, qd, vd)
    n = rr.n
    for b in range(5):
        f = ctpdc.factorize(rr, q[b], v[b], qd[b], vd[b])
        theta = d.model.parameters(f.N1, f.N2)
        Acl = np.block([[np.zeros((n, n)), np.eye(n)], [-f.N1, -f.N2]])
        Acl[n:] += np.asarray(d.gain(theta))
        M = rr.mass_matrix(q[b])
        Mm = shifted.mass_model.M_const + np.tensordot(np.asarray(mm.parameters(M[None]))[0], mm.H, axes=1)
        assert np.abs(Mm - M).max() > 0.04  # the model is wrong on purpose
        X = sla.block_diag(np.eye(n), np.linalg.inv(Mm)) @ Acl
        H = d.P @ X + (d.P @ X).T
        ref = np.linalg.eigvalsh(H + 2 * d.alpha * d.P).max()
        assert vals.model_decay[b] == pytest.approx(ref, abs=1e-9 * (1 + abs(ref)))
        assert vals.model_decay[b] != pytest.approx(vals.true_decay[b], abs=1e-6)


@pytest.mark.parametrize("name", ["rr", "panda"])
def test_parameter_maps_equal_the_models(name, rr, panda, rr_designs):
    """verify's gather forms of θ(N1, N2) (the scheduler's) and of A(θ)'s lower block
    (ModelBlock) equal ConvexModel.parameters and ConvexModel.A, and a model whose L mixes
    entries (no gather form) still goes through the dense map."""
    robot = {"rr": rr, "panda": panda}[name]
    designs = [cancelling_design(robot)] + ([rr_designs["descriptor"]] if name == "rr" else [])
    rng = np.random.default_rng(31)
    n = robot.n
    for d in designs:
        sched = controller_spec(d, robot).scheduler
        block = ModelBlock(d.model)
        assert d.model.theta_map.gather is not None and block.gather is not None
        N1, N2 = rng.standard_normal((2, 50, n, n))
        NN = np.concatenate([N1.reshape(50, -1), N2.reshape(50, -1)], axis=1)
        theta = sched.scheduled(NN)[0]
        np.testing.assert_allclose(theta, d.model.parameters(N1, N2), rtol=1e-13, atol=1e-12)
        low = block.at(theta).reshape(50, n, 2 * n)
        np.testing.assert_allclose(low, d.model.A(theta)[:, n:], rtol=1e-13, atol=1e-12)
        mixed = dataclasses.replace(d.model, L=d.model.L + 0.01 * np.roll(d.model.L, 1, axis=1))
        dm = (SimpleNamespace(**{**vars(d), "model": mixed}) if isinstance(d, SimpleNamespace)
              else dataclasses.replace(d, model=mixed))
        assert mixed.theta_map.gather is None
        np.testing.assert_allclose(controller_spec(dm, robot).scheduler.scheduled(NN)[0],
                                   mixed.parameters(N1, N2), rtol=1e-13, atol=1e-12)


def test_model_loop_is_the_true_loop_only_where_the_model_is_exact(rr, rr_designs):
    """rr's descriptor model reproduces A(q̄) and M(q) exactly, so verify takes its loop for
    the true one; with a constant entry of A(θ) moved, or a scheduled coefficient scaled,
    the model's loop is computed and equals the hand recomputation from ConvexModel.A."""
    d = rr_designs["descriptor"]
    q, v, qd, vd = d.domain.sample(6, np.random.default_rng(41))
    loops = ClosedLoops(controller_spec(d, rr))
    nodes = choose_nodes(rr, d.domain)[0]
    X, Xm, _ = loops.blocks(loops.factors(rr, q, v, qd, vd, nodes))
    assert Xm is X
    n = rr.n
    const = loops.block.constants[0][0]  # a constant entry of A's lower block, as a flat (vec N1, vec N2) index
    row, col = (const % (n * n)) // n, n * (const // (n * n)) + const % n
    Ac = d.model.A_const.copy()
    Ac[n + row, col] += 0.5
    G = d.model.G.copy()
    G[0] *= 1.01
    for model in (dataclasses.replace(d.model, A_const=Ac), dataclasses.replace(d.model, G=G)):
        dd = dataclasses.replace(d, model=model)
        kk = ClosedLoops(controller_spec(dd, rr))
        X2, Xm2, _ = kk.blocks(kk.factors(rr, q, v, qd, vd, nodes))
        assert Xm2 is not X2 and np.abs(Xm2 - X2).max() > 1e-3
        vals = evaluate(dd, rr, q, v, qd, vd)
        for b in range(6):
            f = ctpdc.factorize(rr, q[b], v[b], qd[b], vd[b])
            theta = model.parameters(f.N1, f.N2)
            Am = np.array(model.A(theta), float)
            Am[n:] += np.asarray(dd.gain(theta))
            Xh = sla.block_diag(np.eye(n), np.linalg.inv(rr.mass_matrix(q[b]))) @ Am
            H = dd.P @ Xh + (dd.P @ Xh).T
            ref = np.linalg.eigvalsh(H + 2 * dd.alpha * dd.P).max()
            assert vals.model_decay[b] == pytest.approx(ref, abs=1e-9 * (1 + abs(ref)))
    assert ModelBlock(dataclasses.replace(d.model, G=G)).constants is None


# ------------------------------------------------------------------ the check can fail
def test_wrong_design_reports_violations(rr):
    """Gains scaled down by 100: the nearly open loop cannot decay at α = 0.5."""
    good = cancelling_design(rr)
    bad = cancelling_design(rr, scale=0.01)
    vb = verify(bad, rr, samples=1500, seed=1, adversarial=False, n_jobs=1)
    assert vb.violation_fraction > 0.5 and vb.worst_eigenvalue > 0 and not vb.holds
    assert vb.model_decay.violations > 0
    vg = verify(good, rr, samples=1500, seed=1, adversarial=False, n_jobs=1)
    # the exact model check of the good design is −1 everywhere (closed form)
    assert vg.model_decay.worst == pytest.approx(-1.0, abs=1e-8)
    lam_min_P = np.linalg.eigvalsh(good.P)[0]
    assert vg.model_plain.worst == pytest.approx(-1.0 - 2 * good.alpha * lam_min_P, abs=1e-8)
    assert vg.model_decay.violations == 0


# ------------------------------------------------------------------ independent recomputation
@pytest.mark.parametrize("name", ["rr", "panda"])
def test_per_state_values_match_hand_recomputation(name, rr, panda):
    robot = {"rr": rr, "panda": panda}[name]
    design = cancelling_design(robot)
    rng = np.random.default_rng(7)
    q, v, qd, vd = design.domain.sample(4, rng)
    nodes, _ = choose_nodes(robot, design.domain)
    fixed = evaluate(design, robot, q, v, qd, vd, nodes=nodes)
    adaptive = evaluate(design, robot, q, v, qd, vd)
    for b in range(4):
        M = rr_cf.mass_matrix(q[b]) if name == "rr" else None
        ref = _by_hand(design, robot, q[b], v[b], qd[b], vd[b], M=M)
        scale = 1.0 + abs(ref["true_decay"])
        for key in ("true_decay", "true_plain", "model_decay", "model_plain"):
            assert getattr(fixed, key)[b] == pytest.approx(ref[key], abs=1e-7 * scale), key
            assert getattr(adaptive, key)[b] == pytest.approx(ref[key], abs=1e-9 * scale), key


def test_reported_worst_matches_hand_recomputation(rr):
    design = cancelling_design(rr)
    res = verify(design, rr, samples=800, seed=3, adversarial=True, n_jobs=1)
    for check in (res.true_decay, res.true_plain):
        ref = _by_hand(design, rr, *check.worst_state.arrays())
        key = "true_decay" if check.alpha else "true_plain"
        assert check.worst == pytest.approx(ref[key], abs=1e-8 * (1 + abs(ref[key])))
    adv = res.adversarial
    ref = _by_hand(design, rr, *adv.worst_state.arrays())
    assert adv.worst == pytest.approx(ref["true_decay"], abs=1e-9 * (1 + abs(ref["true_decay"])))
    assert adv.worst >= adv.sampled_worst - 1e-9  # the search starts at the sampled worst
    assert design.domain.contains(*adv.worst_state.arrays(), tol=1e-12)
    assert res.worst_eigenvalue == max(res.true_decay.worst, adv.worst)


def test_certified_rate_is_the_generalized_eigenvalue(rr):
    """rate = −½ max eig(H, P) (scipy's generalized symmetric solver), and the claimed
    condition holds at a state exactly when rate ≥ α."""
    design = cancelling_design(rr)
    rng = np.random.default_rng(4)
    q, v, qd, vd = design.domain.sample(40, rng)
    vals = evaluate(design, rr, q, v, qd, vd)
    n = rr.n
    for b in range(0, 40, 8):
        f = ctpdc.factorize(rr, q[b], v[b], qd[b], vd[b])
        th = design.model.parameters(f.N1, f.N2)
        A = np.block([[np.zeros((n, n)), np.eye(n)], [-f.N1, -f.N2 + design.gain(th)[:, n:]]])
        A[n:, :n] += design.gain(th)[:, :n]
        X = sla.block_diag(np.eye(n), np.linalg.inv(rr_cf.mass_matrix(q[b]))) @ A
        H = design.P @ X + X.T @ design.P
        mu = sla.eigh(H, design.P, eigvals_only=True).max()
        assert vals.true_rate[b] == pytest.approx(-0.5 * mu, rel=1e-9, abs=1e-9)
    assert np.array_equal(vals.true_rate >= design.alpha, vals.true_decay <= 0)


def test_vertex_gains_batched_equal_model_weights(rr):
    """verify's batched tensor-product gains equal Σ_j w_j(θ) F_j from ConvexModel.weights."""
    design = vertex_design(rr)
    rng = np.random.default_rng(11)
    q, v, qd, vd = design.domain.sample(3, rng)
    vals = evaluate(design, rr, q, v, qd, vd)
    for b in range(3):
        ref = _by_hand(design, rr, q[b], v[b], qd[b], vd[b])
        assert vals.true_decay[b] == pytest.approx(ref["true_decay"], abs=1e-9 * (1 + abs(ref["true_decay"])))
    # F(θ) has one source, the scheduler over design.F: a design object's own gain() is not consulted
    broken = SimpleNamespace(**{**vars(design), "gain": lambda th: np.zeros((2, 4))})
    runs = [verify(d, rr, samples=10, seed=1, adversarial=False, n_jobs=1).to_dict() for d in (design, broken)]
    for r in runs:
        for k in ("time", "sampling_time", "throughput"):
            r.pop(k)
    assert runs[0] == runs[1]


# ------------------------------------------------------------------ counts, seeding, determinism
@pytest.mark.parametrize("name", ["rr", "panda"])
def test_theta_outside_count_matches_independent_count(name, rr, panda):
    """A model with bounds shrunk to 60 %: the count of θ outside the box equals a count
    made from the same per-chunk seeds with ctpdc.factorize, and the violations, worst
    values and smallest rate equal those of every state evaluated in full (Panda: the
    tests of verify's low-rank Schur complements)."""
    rr = {"rr": rr, "panda": panda}[name]
    design = cancelling_design(rr, shrink=0.6)
    samples, seed = CHUNK + 300, 5
    res = verify(design, rr, samples=samples, seed=seed, adversarial=False, n_jobs=1)
    count, viol, worst, rate = 0, 0, {}, np.inf
    for c, size in ((0, CHUNK), (1, 300)):
        q, v, qd, vd = design.domain.sample(size, np.random.default_rng([seed, c]))
        for b in range(0, size, 7 if name == "rr" else 97):  # recomputed fully: same decisions
            f = ctpdc.factorize(rr, q[b], v[b], qd[b], vd[b])
            th = design.model.parameters(f.N1, f.N2)
            assert bool(design.model.in_domain(th)) == bool(
                evaluate(design, rr, q[b], v[b], qd[b], vd[b]).inside[0])
        N = ctpdc.factorize_batch(rr, q, v, qd, vd)
        th = design.model.parameters(N.N1, N.N2)
        count += int(np.count_nonzero(~design.model.in_domain(th)))
        vals = evaluate(design, rr, q, v, qd, vd)
        viol += int(np.count_nonzero(vals.true_decay > 0))
        for key in ("true_decay", "true_plain", "model_decay", "model_plain"):
            worst[key] = max(worst.get(key, -np.inf), getattr(vals, key).max())
        rate = min(rate, vals.true_rate.min())
    assert res.theta_outside == count > 0
    assert res.true_decay.violations == viol
    for key, val in worst.items():  # verify's Cholesky proofs find the same maxima
        assert getattr(res, key).worst == pytest.approx(val, abs=1e-9 * (1 + abs(val))), key
    assert res.true_rate == pytest.approx(rate, abs=1e-9)
    assert res.theta_excess > 0


def test_results_do_not_depend_on_n_jobs(rr):
    design = cancelling_design(rr)
    a = verify(design, rr, samples=2 * CHUNK + 100, seed=9, adversarial=False, n_jobs=1).to_dict()
    b = verify(design, rr, samples=2 * CHUNK + 100, seed=9, adversarial=False, n_jobs=2).to_dict()
    for d in (a, b):
        for k in ("time", "sampling_time", "throughput", "n_jobs"):
            d.pop(k)
    assert a == b
    c = verify(design, rr, samples=2 * CHUNK + 100, seed=10, adversarial=False, n_jobs=1).to_dict()
    assert c["true_decay"]["worst"] != a["true_decay"]["worst"]


def test_to_dict_is_json_and_round_trips(rr):
    design = cancelling_design(rr)
    res = verify(design, rr, samples=300, seed=2, adversarial=True, n_jobs=1)
    d = json.loads(json.dumps(res.to_dict()))
    back = Verification.from_dict(d)
    assert back == res
    assert back.to_dict() == d
    text = res.summary()
    assert "worst" in text and str(res.samples) in text and len(text.splitlines()) < 25
    with pytest.raises(InputError, match="malformed"):
        Verification.from_dict({"alpha": 0.5})


def test_tube_domain_states_stay_inside(rr):
    box = Domain.from_robot(rr)
    t = np.linspace(0, 6.3, 200)
    qd = np.stack([(2 / np.pi) * np.sin(t), 0.1 * np.sin(5 * t) - 0.3 * np.cos(6 * t + np.pi / 4)], 1)
    vd = np.gradient(qd, t, axis=0)
    tube = box.tube(qd, vd, 0.5, 1.0)
    design = cancelling_design(rr, domain=tube)
    res = verify(design, rr, samples=400, seed=0, adversarial=True, n_jobs=1)
    for st in (res.true_decay.worst_state, res.model_decay.worst_state, res.adversarial.worst_state):
        assert tube.contains(*st.arrays(), tol=1e-12)


# ------------------------------------------------------------------ node count
@pytest.mark.parametrize("name", ["rr", "panda"])
def test_chosen_node_count_makes_the_identity_exact(name, rr, panda):
    """With the chosen fixed node count, N(x_d) − N(x) = N1 e + N2 ė holds to round-off
    on fresh states of the domain, including its longest segments (checked with rnea)."""
    robot = {"rr": rr, "panda": panda}[name]
    dom = Domain.from_robot(robot)
    m, est = choose_nodes(robot, dom)
    assert est <= 1e-10
    design = cancelling_design(robot)
    rng = np.random.default_rng(21)
    q, v, qd, vd = dom.sample(20, rng)
    q[:5], qd[:5] = dom.q_lower, dom.q_upper  # the longest segments
    f = ClosedLoops(controller_spec(design, robot)).factors(robot, q, v, qd, vd, m)
    N1, N2, M = f.N1, f.N2, f.M
    for b in range(20):
        dN = robot.nonlinear_effects(qd[b], vd[b]) - robot.nonlinear_effects(q[b], v[b])
        res = dN - N1[b] @ (qd[b] - q[b]) - N2[b] @ (vd[b] - v[b])
        assert np.linalg.norm(res) <= 1e-8 * (1 + np.linalg.norm(dN))
        assert np.allclose(M[b], robot.mass_matrix(q[b]), atol=1e-12)


# ------------------------------------------------------------------ validation
def test_invalid_inputs_raise(rr, panda):
    design = cancelling_design(rr)
    for kw, match in (({"samples": 0}, "samples"), ({"samples": 2.5}, "samples"), ({"seed": -1}, "seed"),
                      ({"adversarial": "yes"}, "adversarial")):
        with pytest.raises(InputError, match=match):
            verify(design, rr, **kw)
    with pytest.raises(InputError, match="joints"):
        verify(design, panda, samples=10)
    with pytest.raises(InputError, match="lacks"):
        verify(SimpleNamespace(P=design.P), rr, samples=10)
    with pytest.raises(InputError, match="positive definite"):
        verify(SimpleNamespace(**{**vars(design), "P": -design.P}), rr, samples=10)
    with pytest.raises(InputError, match="shape"):
        verify(SimpleNamespace(**{**vars(design), "F": design.F[:2]}), rr, samples=10)


@pytest.mark.parametrize("cond", [1.0, 30.0])
@pytest.mark.parametrize("offset", [0.0, -20.0])
def test_extremes_equal_brute_force(cond, offset):
    """proofs.extremes computes eigenvalues only where Cholesky tests cannot prove a state
    below the best; it must give the brute-force maxima of λ_max(H + 2αP) and λ_max(H) with
    their states, count μ > −2α and μ > 0 exactly, and return the largest μ, for P near I
    and ill-conditioned, with ties, with violations (offset 0) and without (offset −20)."""
    rng = np.random.default_rng([int(cond), int(-offset)])
    Qm = np.linalg.qr(rng.standard_normal((4, 4)))[0]
    P = Qm @ np.diag(np.geomspace(1.0, cond, 4)) @ Qm.T
    L = np.linalg.cholesky(P)
    Linv = np.linalg.inv(L)
    H = rng.standard_normal((3000, 4, 4))
    H = H + np.swapaxes(H, 1, 2) + offset * P
    H[100:200] = H[0]  # ties
    Hh = Linv @ H @ Linv.T
    mu = np.linalg.eigvalsh(Hh)[:, -1]
    for alpha in (0.0, 0.5, 2.5):
        decay, plain, top, at = extremes(Hh, 8, alpha, L)
        for (lam, i, viol), shift in ((decay, 2 * alpha), (plain, 0.0)):
            brute = np.linalg.eigvalsh(H + shift * P)[:, -1]
            assert lam == pytest.approx(brute.max(), abs=1e-12 * (1 + abs(lam)))
            assert brute[i] == pytest.approx(lam, abs=1e-12 * (1 + abs(lam)))
            assert viol == np.count_nonzero(mu + shift > 0) == np.count_nonzero(brute > 0)
        np.testing.assert_allclose(top, np.sort(mu)[::-1][:8], rtol=0, atol=1e-12 * (1 + np.abs(mu).max()))
        np.testing.assert_allclose(mu[at], top, rtol=0, atol=1e-12 * (1 + np.abs(mu).max()))
    assert (offset == 0.0) == (np.count_nonzero(mu > 0) > 0)  # both cases are exercised


@pytest.mark.parametrize("name", ["rr", "panda"])
def test_batches_on_kept_work_arrays_equal_fresh_ones(name, rr, panda, rr_designs):
    """verify's batches write their large intermediates into a Workspace kept across batches;
    two batches in a row on one workspace give what fresh arrays give, so nothing of one
    batch leaks into the next, and the second batch allocates no new buffer.
    rr: the real descriptor design (mass polytope); Panda: damped, the low-rank path."""
    robot = {"rr": rr, "panda": panda}[name]
    design = rr_designs["descriptor"] if name == "rr" else cancelling_design(panda)
    loops = ClosedLoops(controller_spec(design, robot))
    nodes, _ = choose_nodes(robot, design.domain)
    states = [tuple(map(np.ascontiguousarray, design.domain.sample(300, np.random.default_rng([5, c]))))
              for c in range(2)]
    kept = Workspace()
    got = [check_batch(loops, robot, nodes, *states[0], work=kept)]
    held = dict(kept.buffers)
    got.append(check_batch(loops, robot, nodes, *states[1], work=kept))
    assert held and kept.buffers.keys() == held.keys()
    assert all(kept.buffers[k] is held[k] for k in held)
    for s, part in zip(states, got):
        _same(part, check_batch(loops, robot, nodes, *s, work=FRESH))
    assert not FRESH.buffers


def _same(a, b):
    """a equals b to rounding: numbers, arrays, None, or (named) tuples of them."""
    if isinstance(b, tuple):
        assert isinstance(a, tuple) and len(a) == len(b)
        for x, y in zip(a, b):
            _same(x, y)
    elif b is None:
        assert a is None
    else:
        np.testing.assert_allclose(np.asarray(a, float), np.asarray(b, float), rtol=1e-12, atol=1e-12)


def test_workers_keep_one_warm_copy_of_the_workspace(rr):
    """Each task of verify brings its own pickled copy of the run's workspace (without
    buffers); a worker thread keeps the first copy and uses it for the later tasks of the
    same run, and drops it when a copy of another run arrives; an inline workspace is never
    held, so nothing of a run outlives it in the caller's process."""
    import pickle
    from concurrent.futures import ThreadPoolExecutor

    design = cancelling_design(rr)
    loops = ClosedLoops(controller_spec(design, rr))
    q, v, qd, vd = design.domain.sample(50, np.random.default_rng(2))
    work = Workspace()
    check_batch(loops, rr, 6, q, v, qd, vd, work=work)
    first, second = pickle.loads(pickle.dumps(work)), pickle.loads(pickle.dumps(work))
    assert work.buffers and not first.buffers  # buffers do not travel

    def in_a_worker():  # a fresh thread: nothing held yet
        assert work.resident() is work  # inline: used as it is, never held
        assert first.resident() is first and second.resident() is first
        other = pickle.loads(pickle.dumps(Workspace()))
        assert other.resident() is other and second.resident() is second
        for _ in range(2):  # a cold copy, then the same copy warm, give what the inline one gives
            _same(check_batch(loops, rr, 6, q, v, qd, vd, work=second.resident()),
                  check_batch(loops, rr, 6, q, v, qd, vd, work=work))

    with ThreadPoolExecutor(1) as pool:
        pool.submit(in_a_worker).result()


def test_results_do_not_depend_on_the_batch_size(rr, rr_designs, monkeypatch):
    """Consecutive chunks are checked in batches of up to BATCH states; counts, maxima, the
    certified rate and the adversarial search's starts (hence its result) are the same for
    batches of one chunk and of several, on the real designs (Theorem 1's violates at many
    states, so every state counts; a partial last chunk)."""
    import ctpdc.verification.plan as plan
    for design in (rr_designs["descriptor"], rr_designs["ignore"]):
        runs = []
        for batch in (plan.CHUNK, 3 * plan.CHUNK, plan.BATCH):
            monkeypatch.setattr(plan, "BATCH", batch)
            d = verify(design, rr, samples=5 * CHUNK + 300, seed=4, n_jobs=1).to_dict()
            for k in ("time", "sampling_time", "throughput"):
                d.pop(k)
            runs.append(d)
        assert runs[0] == runs[1] == runs[2]
        assert runs[0]["adversarial"]["evaluations"] > 0
    assert runs[0]["true_decay"]["violations"] > 1000  # the Theorem-1 design
