"""The acceleration law's convex model: θ = entries of −M(q)⁻¹N1, −M(q)⁻¹N2 (DESIGN.md §9).

Expected values come from the adaptive single-state factorization (ctpdc.factorize) and
robot.mass_matrix with a numpy solve, not from the batch path under test.
"""

from __future__ import annotations

import numpy as np
import pytest

import ctpdc
from ctpdc.embedding import ConvexModel, Domain
from ctpdc.embedding.acceleration import AccelerationBounds, acceleration_bounds, acceleration_matrices, domain_states
from ctpdc.errors import InputError
from ctpdc.scheduling import controller_spec


def independent_minv_n(robot, q, v, qd, vd):
    """(M⁻¹N1, M⁻¹N2) at one state pair, from factorize and mass_matrix (damping in N2)."""
    f = ctpdc.factorize(robot, q, v, qd, vd)
    M = robot.mass_matrix(q)
    return np.linalg.solve(M, f.N1), np.linalg.solve(M, f.N2)


def rr_box():
    r = ctpdc.load_robot("rr")
    v = 7.5 * np.ones(2)
    return r, Domain.from_robot(r, v_lower=-v, v_upper=v)


def tube(robot, rng):
    c = 0.5 * (robot.q_lower + robot.q_upper)
    t = np.linspace(0, 2 * np.pi, 200)[:, None] * np.ones(robot.n)
    return Domain.from_robot(robot).tube(c + 0.3 * np.sin(t), 0.3 * np.cos(t), 0.1, 0.5)


@pytest.fixture(scope="module")
def rr_bounds():
    r, d = rr_box()
    return r, d, acceleration_bounds(r, d, samples=4096, validate=4096, seed=3)


@pytest.fixture(scope="module")
def pendulum_bounds():  # damping: N2 includes D before M⁻¹ is applied
    r = ctpdc.load_robot("double_pendulum")
    d = tube(r, None)
    return r, d, acceleration_bounds(r, d, samples=4096, validate=4096, seed=1)


def test_theta_map_reproduces_minus_minv_n(rr_bounds, pendulum_bounds):
    for robot, domain, b in (rr_bounds, pendulum_bounds):
        model = b.convex_model()
        assert model.feeds == "MinvN" and model.theta_map.feeds == "MinvN"
        rng = np.random.default_rng(11)
        Q, V, Qd, Vd = domain.sample(5, rng)
        for k in range(5):
            G1, G2 = independent_minv_n(robot, Q[k], V[k], Qd[k], Vd[k])
            expect = np.array([-(G1, G2)[m][i, j] for m, i, j in b.entries])
            f = ctpdc.factorize(robot, Q[k], V[k], Qd[k], Vd[k])
            got = model.parameters(f.N1, f.N2, robot.mass_matrix(Q[k]))
            np.testing.assert_allclose(got, expect, rtol=1e-9, atol=1e-9)
            # the batch path the search uses gives the same matrices
            G = acceleration_matrices(robot, *(np.ascontiguousarray(x[k:k + 1]) for x in (Q, V, Qd, Vd)), b.nodes)[0]
            np.testing.assert_allclose(G[0], G1, rtol=1e-8, atol=1e-8)
            np.testing.assert_allclose(G[1], G2, rtol=1e-8, atol=1e-8)
        with pytest.raises(InputError, match="pass the mass matrix"):
            model.parameters(f.N1, f.N2)
    r = pendulum_bounds[0]
    assert np.any(r.damping) and not rr_bounds[0].damping.any()


def test_model_contains_fresh_samples_and_the_constants_hold(rr_bounds, pendulum_bounds):
    for robot, domain, b in (rr_bounds, pendulum_bounds):
        model = b.convex_model()
        Q, V, Qd, Vd = domain.sample(150, np.random.default_rng(2024))
        theta, A = [], []
        for k in range(len(Q)):
            G1, G2 = independent_minv_n(robot, Q[k], V[k], Qd[k], Vd[k])
            f = ctpdc.factorize(robot, Q[k], V[k], Qd[k], Vd[k])
            theta.append(model.parameters(f.N1, f.N2, robot.mass_matrix(Q[k])))
            A.append(np.block([[np.zeros((robot.n, robot.n)), np.eye(robot.n)], [-G1, -G2]]))
        theta = np.array(theta)
        assert model.in_domain(theta).all()
        # A(θ) is the true loop's matrix: the unscheduled entries are the constants
        np.testing.assert_allclose(model.A(theta), np.array(A), atol=1e-8 * (1 + np.abs(A).max()))
        assert b.validation_outside == 0 and b.validate == 4096
        assert np.all(b.lower <= b.refined_lower) and np.all(b.refined_lower <= b.sampled_lower)
        assert np.all(b.sampled_upper <= b.refined_upper) and np.all(b.refined_upper <= b.upper)
        np.testing.assert_allclose(b.upper - b.refined_upper, b.margin * (b.refined_upper - b.refined_lower))


def test_rr_scheduled_entries_and_the_seed():
    r, d = rr_box()
    a = acceleration_bounds(r, d, samples=1024, validate=0, seed=5, refine=False)
    b = acceleration_bounds(r, d, samples=1024, validate=0, seed=5, refine=False)
    np.testing.assert_array_equal(a.lower, b.lower)
    # rr: N2[1, 1] = 0 (DESIGN.md §8: 7 scheduled entries of −N1, −N2), but M⁻¹ mixes the rows,
    # so all 8 entries of −M⁻¹N1, −M⁻¹N2 vary
    assert a.p == 8 and len(a.const_entries) == 0 and ctpdc.sector_bounds(r, d, samples=1024, validate=0).p == 7


def test_domain_states_cover_the_domain():
    r = ctpdc.load_robot("finger_edu")
    for dom in (Domain.from_robot(r), tube(r, None)):
        U = np.random.default_rng(0).random((500, 4 * r.n))
        assert dom.contains(*domain_states(dom, U), tol=1e-12).all()


def test_feeds_round_trip_and_old_files():
    m = ConvexModel.from_entries(2, [[0, 0, 0]], [-1.0], [1.0], feeds="MinvN")
    back = ConvexModel.from_dict(m.to_dict())
    assert back.feeds == "MinvN" and back.names == ("-MinvN1[0,0]",)
    old = m.to_dict()
    del old["feeds"]
    assert ConvexModel.from_dict(old).feeds == "N"
    with pytest.raises(InputError, match="feeds"):
        ConvexModel.from_entries(2, [[0, 0, 0]], [-1.0], [1.0], feeds="M")
    with pytest.raises(InputError, match="damping cannot be folded"):
        m.theta_map.dense(damping=np.ones(2))


def test_bounds_object_round_trips_and_rejects_bad_input(rr_bounds):
    r, d, b = rr_bounds
    back = AccelerationBounds.from_dict(b.to_dict())
    assert back.feeds == "MinvN" and back.convex_model().feeds == "MinvN"
    np.testing.assert_array_equal(back.lower, b.lower)
    with pytest.raises(InputError, match="refine_iterations"):
        acceleration_bounds(r, d, refine_iterations=0)
    with pytest.raises(InputError, match="samples"):
        acceleration_bounds(r, d, samples=0)


def test_controller_spec_accepts_the_scheduled_inertia_only_with_its_model(rr_bounds):
    r, d, b = rr_bounds
    des = ctpdc.design(r, domain=d, bounds=b, law="acceleration", formulation="cube", alpha=0.5, rate=1000.0)
    assert des.certified and des.inertia == "scheduled"
    with pytest.raises(InputError, match="does not compute yet"):  # callers that read θ from N rows
        controller_spec(des, r)
    spec = controller_spec(des, r, feeds=("N", "MinvN"))
    assert spec.inertia == "scheduled" and spec.scheduler.feeds == "MinvN"
    f = ctpdc.factorize(r, np.zeros(2), np.zeros(2), np.full(2, 0.1), np.zeros(2))
    M = r.mass_matrix(np.zeros(2))
    np.testing.assert_allclose(spec.scheduler.theta(f.N1, f.N2, M), des.model.parameters(f.N1, f.N2, M))
    import dataclasses
    bad = dataclasses.replace(des, inertia="ignore")
    with pytest.raises(InputError, match="does not match its model"):
        controller_spec(bad, r, feeds=("N", "MinvN"))
