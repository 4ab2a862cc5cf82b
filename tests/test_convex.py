"""The convex model: vertex weights reproduce A(q̄) from the factorization; the mass-matrix model."""

import math

import numpy as np
import pytest

import ctpdc
from ctpdc import Domain, convex_model, load_robot, sector_bounds
from ctpdc.embedding import MassModel, mass_model
from ctpdc.errors import InputError


def _A(N1, N2):
    n = N1.shape[0]
    return np.block([[np.zeros((n, n)), np.eye(n)], [-N1, -N2]])


def _bounds(name, samples=8192):
    robot = load_robot(name)
    dom = Domain.from_robot(robot)
    return robot, dom, sector_bounds(robot, dom, samples=samples, validate=4096, n_jobs=1)


@pytest.mark.parametrize("name", ["rr", "double_pendulum", "finger_edu"])
@pytest.mark.parametrize("reduce", [False, True])
def test_vertex_weights_reproduce_A(name, reduce):
    """w ≥ 0, Σ w = 1, Σ w_i A_i = A(q̄) = [[0, I], [−N1, −N2]] at random pairs of the domain."""
    robot, dom, b = _bounds(name)
    model = convex_model(b, reduce=reduce)
    V = model.vertices()
    assert V.shape == (2 ** model.p, 2 * robot.n, 2 * robot.n)
    rng = np.random.default_rng(7)
    q, v, qd, vd = dom.sample(12, rng)
    for i in range(12):
        f = ctpdc.factorize(robot, q[i], v[i], qd[i], vd[i])
        theta = model.parameters(f.N1, f.N2)
        assert model.in_domain(theta)
        w = model.weights(theta)
        assert w.shape == (2 ** model.p,)
        assert np.all(w >= 0)
        assert abs(w.sum() - 1) < 1e-12
        np.testing.assert_allclose(np.tensordot(w, V, axes=1), _A(f.N1, f.N2), rtol=0, atol=1e-10)
        # and the convex combination of the vertex parameters is θ itself
        np.testing.assert_allclose(w @ model.vertex_parameters(), theta, rtol=0, atol=1e-10)


@pytest.mark.parametrize("name", ["so100", "ur5"])
def test_affine_form_reproduces_A_large_p(name):
    """For 5-6 joint arms (p in the 40-60s), the affine form A(θ) = A_c + Σ θ_k G_k (no 2^p list)."""
    robot, dom, b = _bounds(name, samples=4096)
    assert b.p > 20
    rng = np.random.default_rng(8)
    q, v, qd, vd = dom.sample(8, rng)
    for reduce in (False, True):
        model = convex_model(b, reduce=reduce)
        for i in range(8):
            f = ctpdc.factorize(robot, q[i], v[i], qd[i], vd[i])
            theta = model.parameters(f.N1, f.N2)
            assert model.in_domain(theta)
            np.testing.assert_allclose(model.A(theta), _A(f.N1, f.N2), rtol=0, atol=1e-10)
    with pytest.raises(InputError):
        convex_model(b).weights(np.zeros(b.p))


def test_convex_model_round_trip():
    _, _, b = _bounds("rr", samples=2048)
    m = convex_model(b)
    m2 = type(m).from_dict(m.to_dict())
    np.testing.assert_array_equal(m2.vertices(), m.vertices())
    import json
    b2 = type(b).from_dict(json.loads(json.dumps(b.to_dict())))
    np.testing.assert_array_equal(convex_model(b2, reduce=True).vertices(), convex_model(b, reduce=True).vertices())
    assert b2.names == b.names and b2.validation_outside == b.validation_outside


# -- the mass-matrix model -------------------------------------------------------------
def rr_mass(q2):
    """Closed-form M(q) of the paper's RR arm (DESIGN.md §8, textbook m12)."""
    m1 = m2 = 2.0
    a1 = a2 = 0.5
    c = math.cos(q2)
    m11 = (m1 + m2) * a1 ** 2 + m2 * a2 ** 2 + 2 * m2 * a1 * a2 * c
    m12 = m2 * a2 ** 2 + m2 * a1 * a2 * c
    return np.array([[m11, m12], [m12, m2 * a2 ** 2]])


def test_rr_mass_model_one_parameter():
    robot = load_robot("rr")
    mm = mass_model(robot, Domain.from_robot(robot), samples=4096, validate=4096, n_jobs=1)
    assert mm.r == 1
    assert mm.validation_outside == 0
    # φ = M[0,0] = 1.5 + cos q2 ∈ [0.5, 2.5]; proven (issue 16): an enclosure, no margin, within
    # the proof's tolerance (1e-3 of the span 2) of the exact range
    assert mm.names == ("M[0,0]",)
    assert mm.refined_lower[0] == pytest.approx(0.5, abs=1e-9)
    assert mm.refined_upper[0] == pytest.approx(2.5, abs=1e-9)
    assert mm.kind == "proven" and mm.margin == 0.0
    assert 0.5 - 2e-3 <= mm.lower[0] <= 0.5 and 2.5 <= mm.upper[0] <= 2.5 + 2e-3
    rng = np.random.default_rng(1)
    for q2 in rng.uniform(-np.pi, np.pi, 20):
        M = rr_mass(q2)
        phi = mm.parameters(M)
        np.testing.assert_allclose(mm.M(phi), M, atol=1e-12)
        w = mm.weights(phi)
        assert np.all(w >= 0) and abs(w.sum() - 1) < 1e-12
        np.testing.assert_allclose(np.tensordot(w, mm.vertices(), axes=1), M, atol=1e-12)
    lam = np.linalg.eigvalsh(mm.vertices()).min()
    assert mm.min_vertex_eigenvalue == pytest.approx(lam, abs=1e-12)
    assert mm.positive_definite and lam > 0
    mm2 = MassModel.from_dict(mm.to_dict())
    np.testing.assert_array_equal(mm2.vertices(), mm.vertices())


@pytest.mark.parametrize("name", ["double_pendulum", "finger_edu", "ur5"])
def test_mass_model_reproduces_M(name):
    robot = load_robot(name)
    dom = Domain.from_robot(robot)
    mm = mass_model(robot, dom, samples=2048, validate=2048, n_jobs=1)
    assert mm.validation_outside == 0
    rng = np.random.default_rng(4)
    for q in rng.uniform(dom.q_lower, dom.q_upper, (10, robot.n)):
        M = robot.mass_matrix(q)
        phi = mm.parameters(M)
        assert np.all(phi >= mm.lower) and np.all(phi <= mm.upper)
        np.testing.assert_allclose(mm.M(phi), M, atol=1e-10)
    if mm.r <= 14:
        lam = np.linalg.eigvalsh(mm.vertices()).min()
        assert mm.min_vertex_eigenvalue == pytest.approx(lam, abs=1e-10)
        assert mm.positive_definite == (lam > 0)
        assert ("NOT" in mm.summary()) == (not mm.positive_definite)
