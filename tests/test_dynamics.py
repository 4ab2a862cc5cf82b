"""The dynamics core (ctpdc.dynamics): fixed and adaptive rules, raw batches, the node-count rule.

Expected values come from elsewhere: the identity N(x_d) − N(x) = N1 e + N2 ė checked with
rnea (Robot.nonlinear_effects), finite differences of N, crba through Robot.mass_matrix, and
the node counts main's verify chose before the core existed.
"""

import numpy as np
import pytest

import ctpdc
import ctpdc.dynamics as dyn_mod
from ctpdc.dynamics import Dynamics, choose_nodes, dynamics_of, gauss_legendre
from ctpdc.embedding import Domain
from ctpdc.errors import InputError

ROBOTS = ["rr", "ur5", "panda"]
#: Fixed node counts that reach 1e-10 over each robot's full domain (choose_nodes before the core).
FULL_DOMAIN_NODES = {"rr": 12, "ur5": 48, "panda": 24}


def _states(robot, count, seed):
    dom = Domain.from_robot(robot)
    return [np.ascontiguousarray(a) for a in dom.sample(count, np.random.default_rng(seed))]


@pytest.mark.parametrize("name", ROBOTS)
def test_fixed_rule_satisfies_the_identity_and_agrees_with_the_adaptive_rule(robots, name):
    robot = robots[name]
    Q, V, Qd, Vd = _states(robot, 25, 1)
    m = FULL_DOMAIN_NODES[name]
    f = dynamics_of(robot).factors(Q, V, Qd, Vd, m, mass=True)
    assert f.N.shape == (25, 2, robot.n, robot.n) and f.M.shape == (25, robot.n, robot.n)
    for b in range(25):
        dN = robot.nonlinear_effects(Qd[b], Vd[b]) - robot.nonlinear_effects(Q[b], V[b])  # damping included
        res = dN - f.N1[b] @ (Qd[b] - Q[b]) - f.N2[b] @ (Vd[b] - V[b])
        assert np.linalg.norm(res) <= 1e-8 * (1 + np.linalg.norm(dN)), (b, np.linalg.norm(res))
        a = ctpdc.factorize(robot, Q[b], V[b], Qd[b], Vd[b])
        scale = 1 + max(np.abs(a.N1).max(), np.abs(a.N2).max())
        np.testing.assert_allclose(f.N1[b], a.N1, rtol=0, atol=1e-9 * scale)
        np.testing.assert_allclose(f.N2[b], a.N2, rtol=0, atol=1e-9 * scale)
        M = robot.mass_matrix(Q[b])
        np.testing.assert_allclose(f.M[b], M, rtol=0, atol=1e-12 * np.abs(M).max())
        assert np.array_equal(f.M[b], f.M[b].T)


def test_fixed_rule_is_exact_where_the_integrand_is_a_low_order_polynomial(robots):
    """A segment with q_d = q: N(q, v(s)) is quadratic in v, so N2 is ∂N/∂v at the midpoint
    velocity and N1 the average of ∂N/∂q, exact with 2 nodes (Gauss–Legendre is exact to degree 3)."""
    robot = robots["rr"]
    rng = np.random.default_rng(3)
    q = rng.uniform(-np.pi, np.pi, (5, 2))
    V, Vd = rng.uniform(-5, 5, (5, 2)), rng.uniform(-5, 5, (5, 2))
    a = dynamics_of(robot).factors(q, V, q.copy(), Vd, 2)
    b = dynamics_of(robot).factors(q, V, q.copy(), Vd, 9)
    np.testing.assert_allclose(a.N, b.N, rtol=0, atol=1e-12 * (1 + np.abs(b.N).max()))
    for k in range(5):
        _, dv = robot.nonlinear_effects_derivatives(q[k], 0.5 * (V[k] + Vd[k]))
        np.testing.assert_allclose(a.N2[k], dv, rtol=0, atol=1e-12 * (1 + np.abs(dv).max()))


@pytest.mark.parametrize("name", ROBOTS)
def test_derivatives_equal_finite_differences_of_N(robots, name):
    """∂N/∂q, ∂N/∂v of the raw batch (no damping) against central differences of rnea (with
    damping D v, so ∂/∂v gets D added)."""
    robot = robots[name]
    n = robot.n
    Q, V, _, _ = _states(robot, 4, 2)
    rows = dynamics_of(robot).derivatives(Q, V)
    assert rows.shape == (4, 2 * n * n)
    h = 1e-6
    for b in range(4):
        Jq, Jv = rows[b, :n * n].reshape(n, n), rows[b, n * n:].reshape(n, n) + np.diag(robot.damping)
        for j in range(n):
            e = np.zeros(n)
            e[j] = h
            fq = (robot.nonlinear_effects(Q[b] + e, V[b]) - robot.nonlinear_effects(Q[b] - e, V[b])) / (2 * h)
            fv = (robot.nonlinear_effects(Q[b], V[b] + e) - robot.nonlinear_effects(Q[b], V[b] - e)) / (2 * h)
            scale = 1 + np.abs(fq).max() + np.abs(fv).max()
            np.testing.assert_allclose(Jq[:, j], fq, rtol=0, atol=1e-6 * scale)
            np.testing.assert_allclose(Jv[:, j], fv, rtol=0, atol=1e-6 * scale)
        np.testing.assert_array_equal(dynamics_of(robot).derivatives_at(Q[b], V[b]), rows[b])
    M = dynamics_of(robot).mass(Q)
    for b in range(4):
        np.testing.assert_array_equal(M[b], dynamics_of(robot).mass_at(Q[b]))
        np.testing.assert_allclose(M[b], robot.mass_matrix(Q[b]), rtol=0, atol=1e-12 * np.abs(M[b]).max())


@pytest.mark.parametrize("name", ["rr", "finger_edu", "ur5", "panda"])
def test_batches_do_not_depend_on_the_data_pool_or_the_block_size(robots, name, monkeypatch):
    """The pool of Data objects (below _ONE_DATA_N joints) and one Data with copies give the
    same N and M bit for bit, in blocks of 20 states (the last one partial)."""
    robot = robots[name]
    Q, V, Qd, Vd = _states(robot, 37, 9)
    ref = Dynamics(robot).factors(Q, V, Qd, Vd, 8, mass=True)
    monkeypatch.setattr(dyn_mod, "BLOCK_ROWS", 8 * 20)
    for one_data_n in (1, 100):  # one Data / the pool, whatever n is
        monkeypatch.setattr(dyn_mod, "_ONE_DATA_N", one_data_n)
        d = Dynamics(robot)
        assert (len(d._slots) == 1) == (robot.n >= one_data_n)
        got = d.factors(Q, V, Qd, Vd, 8, mass=True)
        np.testing.assert_array_equal(got.N, ref.N)
        np.testing.assert_array_equal(got.M, ref.M)
        np.testing.assert_array_equal(d.derivatives(Q, V), Dynamics(robot).derivatives(Q, V))


@pytest.mark.parametrize("name", ["rr", "panda"])
def test_fixed_rule_of_a_controller_step_equals_the_batch(robots, name):
    """FixedRule.run's node records, weighted, are the batch's N1, N2 (without damping); its
    delta is x_d − x; the outputs of one state do not leak into the next."""
    robot = robots[name]
    n, m = robot.n, 10
    Q, V, Qd, Vd = _states(robot, 3, 4)
    dyn = dynamics_of(robot)
    rule = dyn.fixed_rule(m)
    batch = dyn.factors(Q, V, Qd, Vd, m)
    D = np.diag(robot.damping)
    out = np.empty(rule.size)
    for b in range(3):
        X4 = np.array([np.r_[Q[b], V[b]], np.r_[Qd[b], Vd[b]]])
        rule.run(X4, memoryview(out).cast("B"))
        rec = out.reshape(2, m, n, n)
        if rule.transposed:  # pragma: no cover
            rec = np.swapaxes(rec, 2, 3)
        N1, N2 = np.tensordot(rule.w, rec[0], axes=1), np.tensordot(rule.w, rec[1], axes=1)
        scale = 1 + np.abs(batch.N[b]).max()
        np.testing.assert_allclose(N1, batch.N1[b], rtol=0, atol=1e-13 * scale)
        np.testing.assert_allclose(N2 + D, batch.N2[b], rtol=0, atol=1e-13 * scale)
        np.testing.assert_array_equal(rule.delta, X4[1] - X4[0])


def test_gauss_legendre_integrates_polynomials_exactly():
    s, w = gauss_legendre(5)
    for k in range(10):  # exact to degree 2m − 1 = 9
        assert float(w @ s ** k) == pytest.approx(1.0 / (k + 1), rel=1e-14)
    with pytest.raises(ValueError):
        s[0] = 0.0  # the cached rule is read-only


@pytest.mark.parametrize("name", ROBOTS)
def test_chooser_picks_the_counts_verify_chose_before(robots, name):
    robot = robots[name]
    choice = choose_nodes(robot, Domain.from_robot(robot))
    assert choice.nodes == FULL_DOMAIN_NODES[name] and choice.error <= dyn_mod.NODE_TOL
    assert tuple(choice) == (choice.nodes, choice.error)  # unpacks as (m, error)
    # the re-exports are the one rule
    from ctpdc.verification import choose_nodes as ver_choose
    assert ver_choose is choose_nodes


def test_chooser_on_a_tube_and_with_a_measure(robots):
    """rr on a tube around the paper's trajectory needs fewer nodes than the full box; with a
    measure (θ's map over the span, as the PDC controller passes) the error is that of θ."""
    rr = robots["rr"]
    box = Domain.from_robot(rr)
    t = np.linspace(0, 10, 200)
    qd = np.stack([np.sin(t), 0.5 * np.cos(t)], 1)
    tube = box.tube(qd, np.gradient(qd, t, axis=0), 0.3, 1.0)
    assert choose_nodes(rr, tube).nodes < choose_nodes(rr, box).nodes
    n2 = 2 * rr.n ** 2
    T = np.eye(n2)[:3] / 7.0  # three entries, each over a span of 7
    m, err = choose_nodes(rr, box, tol=1e-9, measure=T)
    Q, V, Qd, Vd = dyn_mod.pilot_states(box, 96, np.random.default_rng([0, 7919]))
    a, b = (dynamics_of(rr).factors(Q, V, Qd, Vd, k) for k in (m, 2 * m))
    want = np.abs((a.rows - b.rows) @ T.T).max()
    assert err == pytest.approx(want, rel=1e-6, abs=1e-15) and err <= 1e-9
    with pytest.raises(InputError, match="mine: no Gauss–Legendre rule"):
        choose_nodes(rr, box, tol=1e-300, what="mine")


@pytest.mark.parametrize("name, want", [("rr", 10), ("ur5", 28)])
def test_controller_chooser_keeps_the_counts_it_had(robots, name, want):
    """The PDC controller's θ-accuracy choice is the one rule with a measure and without the
    extreme segments: the counts it chose before the core (rr's paper box with the paper's
    vertex stand-in, UR5's full box with an affine stand-in)."""
    from ctpdc.control import cancelling_design, choose_nodes as pdc_choose, paper_classical_gain
    robot = robots[name]
    if name == "rr":
        dom = Domain(-np.pi * np.ones(2), np.pi * np.ones(2), -5 * np.ones(2), 5 * np.ones(2))
        d = cancelling_design(robot, dom, paper_classical_gain(), kind="vertex")
    else:
        dom = Domain.from_robot(robot)
        M0 = robot.mass_matrix(0.5 * (robot.q_lower + robot.q_upper))
        d = cancelling_design(robot, dom, M0 @ np.hstack([-64 * np.eye(robot.n), -16 * np.eye(robot.n)]),
                              kind="affine", samples=2000)
    m, err = pdc_choose(robot, d.model, d.domain)
    assert m == want and err <= 1e-9
