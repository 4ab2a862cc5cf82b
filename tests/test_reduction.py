"""Reduction by exact affine dependence among the scheduled entries."""


import numpy as np
import pytest

import ctpdc
from ctpdc import Domain, convex_model, load_robot, sector_bounds
from ctpdc.embedding import find_reduction, reduced_model
from ctpdc.errors import InputError

from test_bounds import rr_jacobians


@pytest.fixture(scope="module")
def rr_b():
    rr = load_robot("rr")
    return rr, sector_bounds(rr, Domain.from_robot(rr), samples=8192, validate=4096, n_jobs=1)


def test_rr_rank_six(rr_b):
    """Closed form: z4 = 2C(v1+v2) sin q2 = z3 − z7 (z3 = 2C v2 sin q2, z7 = −2C v1 sin q2), and the
    other six (sin q1, sin(q1+q2), v1v2 cos q2, v2² cos q2, v1² cos q2, v2 sin q2, v1 sin q2 mixes)
    are independent: rank 6, one vertex bit saved."""
    _, b = rr_b
    red = b.reduction
    assert red.exact and red.rank == 6
    assert red.residual < 1e-12
    m = convex_model(b, reduce=True)
    assert m.p == 6 and m.vertices().shape == (64, 4, 4)
    # reconstruct closed-form entries (independent of Pinocchio) from the selected ones
    rng = np.random.default_rng(0)
    for _ in range(200):
        dq, dv = rr_jacobians(rng.uniform(-np.pi, np.pi, 2), rng.uniform(-5, 5, 2))
        z = -np.stack([dq, dv])[b.entries[:, 0], b.entries[:, 1], b.entries[:, 2]]
        np.testing.assert_allclose(red.reconstruct(z[red.selected]), z, atol=1e-10)
    # the dependence is the closed-form one: z3 − z4 − z7 = 0 lies in the null space of the map
    k3, k4, k7 = (b.names.index(s) for s in ("-N2[0,0]", "-N2[0,1]", "-N2[1,0]"))
    a = np.zeros(b.p)
    a[[k3, k4, k7]] = [1.0, -1.0, -1.0]
    np.testing.assert_allclose(a @ red.T, 0.0, atol=1e-12)
    np.testing.assert_allclose(a @ red.z0, 0.0, atol=1e-12)


def test_reduced_bounds_are_the_selected_entries_bounds(rr_b):
    _, b = rr_b
    m = convex_model(b, reduce=True)
    sel = b.reduction.selected
    np.testing.assert_array_equal(m.lower, b.lower[sel])
    np.testing.assert_array_equal(m.upper, b.upper[sel])
    np.testing.assert_allclose(m.L @ b.reduction.T, np.eye(m.p), atol=1e-14)


def test_plain_when_no_reduction_requested_or_found():
    robot = load_robot("rr")
    b = sector_bounds(robot, Domain.from_robot(robot), samples=2048, validate=0, n_jobs=1, reduce_samples=0)
    assert b.reduction is None
    assert convex_model(b, reduce=True).p == 7
    with pytest.raises(InputError):
        reduced_model(b)


def test_find_reduction_synthetic():
    rng = np.random.default_rng(3)
    theta = rng.normal(size=(600, 3))
    T = rng.normal(size=(7, 3))
    z0 = rng.normal(size=7)
    Z = z0 + theta @ T.T
    span = Z.max(0) - Z.min(0)
    red = find_reduction(Z[:300], Z[300:], span)
    assert red.rank == 3 and red.exact
    np.testing.assert_allclose(red.reconstruct(Z[300:, red.selected]), Z[300:], atol=1e-10)
    # independent columns: no reduction
    W = rng.normal(size=(600, 5))
    red = find_reduction(W[:300], W[300:], np.ones(5))
    assert red.rank == 5
    # a dependence spoiled by noise of 1e-6 of the span is not exact at tol 1e-9
    Zn = Z + 1e-6 * span * rng.normal(size=Z.shape)
    red = find_reduction(Zn[:300], Zn[300:], span)
    assert red.rank == 7
    with pytest.raises(InputError):
        find_reduction(Z[:5], Z[300:], span)


def test_reduction_ur5_big_saving():
    """UR5: many entries are affine in fewer parameters; the reduced affine model is exact."""
    robot = load_robot("ur5")
    dom = Domain.from_robot(robot)
    b = sector_bounds(robot, dom, samples=2048, validate=0, refine=False, n_jobs=1)
    red = b.reduction
    assert red.exact and red.rank < b.p
    m = convex_model(b, reduce=True)
    rng = np.random.default_rng(9)
    q, v, qd, vd = dom.sample(5, rng)
    for i in range(5):
        f = ctpdc.factorize(robot, q[i], v[i], qd[i], vd[i])
        n = robot.n
        A = np.block([[np.zeros((n, n)), np.eye(n)], [-f.N1, -f.N2]])
        np.testing.assert_allclose(m.A(m.parameters(f.N1, f.N2)), A, atol=1e-10)
