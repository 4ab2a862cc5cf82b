"""The controller step's node counts by segment size, and its C kernels, against independent references.

The claim under test (ctpdc.dynamics.choose_step_nodes, PDCComputedTorque): on a segment of size
h = max_j |x_d − x|_j / scale_j, the step's node count (fewer than the domain's for short segments)
keeps θ within ``node_tol`` × span of the exact factorization's θ — the tolerance the controller's
fixed count always had, and the order of verify's own (its N1, N2 to 1e-10 relative) — checked on
fresh seeded states against a 96-node Gauss–Legendre reference, on Panda, UR5 and RR.
"""

import math

import numpy as np
import pytest

import ctpdc
from ctpdc import dynamics
from ctpdc.control import ComputedTorque, PDCComputedTorque, cancelling_design
from ctpdc.embedding import Domain

#: the controller's default θ tolerance (× span)
TOL = 1e-9


def _tube(robot, half_width=0.3, e_max=0.1, edot_max=0.5):
    """A tube around a straight desired path through the middle of the joint box."""
    box = Domain.from_robot(robot)
    mid = 0.5 * (box.q_lower + box.q_upper)
    s = np.linspace(-1.0, 1.0, 50)[:, None]
    qd = mid + half_width * s
    vd = np.broadcast_to(0.5 * np.ones(robot.n), qd.shape) * np.cos(3 * s)
    return box.tube(qd, vd, e_max, edot_max)


@pytest.fixture(scope="module")
def step_designs(robots):
    """Stand-in (torque-law) designs for Panda and UR5 on tubes, and an acceleration-law design for RR."""
    from ctpdc.embedding.acceleration import acceleration_bounds

    out = {}
    for name in ("panda", "ur5"):
        r = robots[name]
        F = ComputedTorque.from_poles(r, [c for i in range(r.n) for c in (-3 - 0.4 * i + 3j, -3 - 0.4 * i - 3j)]).F
        out[name] = cancelling_design(r, _tube(r), F, kind="affine", samples=1500, seed=1)
    r = robots["rr"]
    v = 7.5 * np.ones(2)
    dom = Domain.from_robot(r, v_lower=-v, v_upper=v)
    b = acceleration_bounds(r, dom, samples=4096, validate=0, seed=0)
    out["rr-accel"] = ctpdc.design(r, domain=dom, bounds=b, law="acceleration", rate=1000.0, alpha=0.5,
                                   formulation="cube")
    return out


def _reference_theta(robot, design, q, v, qd, vd, nodes=96):
    """θ from a 96-node Gauss–Legendre factorization (N2 with damping; M(q) for the acceleration law)."""
    f = dynamics.dynamics_of(robot).factors(*(np.ascontiguousarray(a[None]) for a in (q, v, qd, vd)), nodes,
                                             mass=True)
    if design.model.feeds == "MinvN":
        return design.model.parameters(f.N1[0], f.N2[0], f.M[0])
    return design.model.parameters(f.N1[0], f.N2[0])


@pytest.mark.parametrize("name", ["panda", "ur5", "rr-accel"])
def test_fewer_nodes_keep_theta_within_the_tolerance(robots, step_designs, name):
    """Fresh seeded states at segment sizes from 1e-5 to 1 (log-uniform) of the domain: the step's θ
    (last_theta, the count it picked) is the 96-node θ to TOL × span, for every count it used, and
    it used fewer nodes than the domain's on the short segments."""
    robot, design = robots[name.split("-")[0]], step_designs[name]
    ctrl = PDCComputedTorque(robot, design)
    sn = ctrl.step_nodes
    assert sn.counts[-1] == ctrl.nodes and len(sn.counts) > 1 and sn.sizes[-1] == math.inf
    assert all(a < b for a, b in zip(sn.counts, sn.counts[1:])) and all(a < b for a, b in zip(sn.sizes, sn.sizes[1:]))
    rng = np.random.default_rng([len(name), 2026])
    q, v, qd, vd = design.domain.sample(80, rng)
    X, Xd = np.hstack([q, v]), np.hstack([qd, vd])
    size = (np.abs(Xd - X) / sn.scale).max(axis=1)
    h = 10.0 ** rng.uniform(-5, 0, 80)
    Xh = Xd - (h / size)[:, None] * (Xd - X)             # keep x_d and the direction, size h
    n = robot.n
    span = design.model.upper - design.model.lower
    worst: dict = {}
    for k in range(80):
        qk, vk = Xh[k, :n], Xh[k, n:]
        ctrl.torque(qk, vk, qd[k], vd[k], np.zeros(n))
        assert ctrl.last_nodes == sn.count(h[k] * (1 + 1e-12)) or ctrl.last_nodes == sn.count(h[k] * (1 - 1e-12))
        err = np.max(np.abs(ctrl.last_theta - _reference_theta(robot, design, qk, vk, qd[k], vd[k])) / span)
        worst[ctrl.last_nodes] = max(worst.get(ctrl.last_nodes, 0.0), float(err))
    assert min(worst) < ctrl.nodes and len(worst) >= 2, worst
    assert max(worst.values()) <= TOL, worst


def test_the_size_limits_are_where_the_next_smaller_rule_fails(robots, step_designs):
    """Each limit h_m is tight: at 4 h_m (2 grid decades of h^(2m) growth, 4^(2m) ≥ 16) the m-node
    rule misses the tolerance on some pilot-like state, so fewer nodes are not used where they fail."""
    robot, design = robots["panda"], step_designs["panda"]
    ctrl = PDCComputedTorque(robot, design)
    sn = ctrl.step_nodes
    rng = np.random.default_rng(11)
    q, v, qd, vd = design.domain.sample(60, rng)
    X, Xd = np.hstack([q, v]), np.hstack([qd, vd])
    U = (Xd - X) / (np.abs(Xd - X) / sn.scale).max(axis=1)[:, None]
    span = design.model.upper - design.model.lower
    n = robot.n
    for m, h in zip(sn.counts[:-1], sn.sizes[:-1]):
        if 4 * h >= 1.0:
            continue
        fixed = PDCComputedTorque(robot, design, nodes=m)
        errs = []
        for k in range(60):
            Xk = Xd[k] - 4 * h * U[k]
            fixed.torque(Xk[:n], Xk[n:], qd[k], vd[k], np.zeros(n))
            errs.append(np.max(np.abs(fixed.last_theta - _reference_theta(robot, design, Xk[:n], Xk[n:], qd[k],
                                                                           vd[k])) / span))
        assert max(errs) > TOL, (m, h, max(errs))


def test_step_nodes_count_and_the_fixed_count(robots, step_designs):
    sn = dynamics.StepNodes((1, 2, 4), (1e-4, 0.05, math.inf), np.ones(4), 0.0)
    assert [sn.count(h) for h in (0.0, 1e-4, 2e-4, 0.05, 0.3, 7.0, math.nan)] == [1, 1, 2, 2, 4, 4, 4]
    robot, design = robots["ur5"], step_designs["ur5"]
    ctrl = PDCComputedTorque(robot, design, nodes=5)      # a given count: always that one
    assert ctrl.step_nodes.counts == (5,) and ctrl.nodes == 5 and math.isnan(ctrl.node_error)
    q, v, qd, vd = design.domain.sample(3, np.random.default_rng(0))
    for s in zip(q, v, qd, vd):
        ctrl.torque(*s, np.zeros(robot.n))
        assert ctrl.last_nodes == 5
    # the domain's count is the controller's choose_nodes (the count it had before)
    from ctpdc.control import choose_nodes
    auto = PDCComputedTorque(robot, design)
    assert auto.nodes == choose_nodes(robot, design.model, design.domain).nodes


def test_segment_scale_is_the_domains_error_extent(robots):
    r = robots["ur5"]
    box = Domain.from_robot(r)
    np.testing.assert_array_equal(dynamics.segment_scale(box),
                                  np.r_[box.q_upper - box.q_lower, box.v_upper - box.v_lower])
    tube = _tube(r, e_max=0.2, edot_max=0.7)
    np.testing.assert_array_equal(dynamics.segment_scale(tube), np.r_[0.2 * np.ones(6), 0.7 * np.ones(6)])


@pytest.mark.parametrize("name", ["rr", "panda"])
def test_fixed_rule_sums_are_the_weighted_records(robots, name, monkeypatch):
    """FixedRule.sums (C from the Data's memory, and the numpy path) equals run's records weighted."""
    robot = robots[name]
    dyn = dynamics.dynamics_of(robot)
    rng = np.random.default_rng(4)
    q, v = robot.random_states(3, rng)
    qd, vd = robot.random_states(3, rng)
    for m in (1, 3):
        rule = dyn.fixed_rule(m)
        n2 = robot.n ** 2
        rec, got, slow = np.empty(rule.size), np.empty(2 * n2), np.empty(2 * n2)
        for b in range(3):
            X4 = np.array([np.r_[q[b], v[b]], np.r_[qd[b], vd[b]]])
            rule.run(X4, memoryview(rec).cast("B"))
            R = rec.reshape(2, m, n2)
            want = np.concatenate([rule.w @ R[0], rule.w @ R[1]])
            rule.sums(X4, got)
            with monkeypatch.context() as mp:
                mp.setattr(dynamics, "_kernels", None)
                rule.sums(X4, slow)
            np.testing.assert_allclose(got, want, rtol=0, atol=1e-13 * (1 + np.abs(want).max()))
            np.testing.assert_allclose(slow, want, rtol=0, atol=1e-13 * (1 + np.abs(want).max()))
            np.testing.assert_array_equal(rule.delta, X4[1] - X4[0])


# ----------------------------------------------------------------- the kernels against numpy
kern = pytest.importorskip("ctpdc._kernels", reason="ctpdc was built without a C compiler")


def test_unit_rows_is_the_product_and_its_margin():
    rng = np.random.default_rng(0)
    for _ in range(20):
        r, k = rng.integers(1, 9), rng.integers(1, 12)
        R = rng.standard_normal((r, k)) * (rng.random((r, k)) < 0.4)
        x = rng.uniform(-1, 1, k)
        rows, cols = np.nonzero(R)
        indptr = np.concatenate([[0], np.cumsum(np.bincount(rows, minlength=r))]).astype(np.int64)
        out = np.empty(r)
        low = kern.unit_rows(indptr, cols.astype(np.int64), R[rows, cols].copy(), x, out)
        np.testing.assert_allclose(out, R @ x, rtol=1e-13, atol=1e-14)
        assert low == pytest.approx(min((R @ x).min(), 1 - (R @ x).max()), abs=1e-13)
    x = np.array([np.nan, 0.5])
    assert math.isnan(kern.unit_rows(np.array([0, 1], np.int64), np.array([0], np.int64), np.ones(1), x,
                                     np.empty(1)))
    with pytest.raises(ValueError, match="out of range"):
        kern.unit_rows(np.array([0, 1], np.int64), np.array([5], np.int64), np.ones(1), np.ones(2), np.empty(1))
    with pytest.raises(ValueError, match="indptr"):
        kern.unit_rows(np.array([0, 2], np.int64), np.array([0], np.int64), np.ones(1), np.ones(2), np.empty(1))


def test_affine_apply_is_the_gain_times_the_error():
    rng = np.random.default_rng(1)
    p, n, c = 6, 3, 6
    C = rng.standard_normal((p + 1, n, c))
    C[1:] *= rng.random((p, n, c)) < 0.3
    r, e = rng.uniform(0, 1, 2 * p), rng.standard_normal(c)       # a longer r: its first p values
    nz = np.nonzero(C[1:])
    out = np.empty(n)
    kern.affine_apply(C[0].copy(), r, e, np.stack(nz, 1).astype(np.int64), C[1:][nz].copy(), out)
    np.testing.assert_allclose(out, (C[0] + np.tensordot(r[:p], C[1:], axes=1)) @ e, rtol=1e-13, atol=1e-13)
    with pytest.raises(ValueError, match="out of range"):
        kern.affine_apply(C[0].copy(), r[:1], e, np.array([[3, 0, 0]], np.int64), np.ones(1), out)


def test_segment_size_is_the_scaled_max_difference():
    rng = np.random.default_rng(2)
    X, w = rng.standard_normal(10), rng.uniform(0, 3, 5)
    assert kern.segment_size(X, w) == pytest.approx(float((np.abs(X[5:] - X[:5]) * w).max()), rel=1e-15)
    X[7] = np.nan
    assert math.isnan(kern.segment_size(X, w))


def test_the_step_applies_the_gain_on_its_nonzeros():
    """An affine gain with solver noise (entries of 1e-20…1e-13) beside its real entries: apply keeps
    the real ones, and u is F(θ) ē to GAIN_DROP × max|F_k| × max|ē|; a dense gain forms F."""
    from ctpdc import scheduling as sch
    from ctpdc.embedding import ConvexModel

    rng = np.random.default_rng(3)
    n, p = 2, 5
    A_const = np.zeros((2 * n, 2 * n))
    A_const[:n, n:] = np.eye(n)
    G = np.zeros((p, 2 * n, 2 * n))
    for k in range(p):
        G[k, n + k % n, k % (2 * n)] = 1.0
    model = ConvexModel(n=n, A_const=A_const, G=G, lower=-np.ones(p), upper=np.ones(p),
                        names=tuple(f"t{k}" for k in range(p)),
                        entries=np.array([[k % 2, k % n, (k // 2) % n] for k in range(p)]), L=np.eye(p), c=np.zeros(p))
    for noisy in (True, False):
        F = rng.standard_normal((p + 1, n, 2 * n))
        if noisy:
            F[1:] = np.where(rng.random((p, n, 2 * n)) < 0.2, F[1:], 10.0 ** rng.uniform(-20, -13, (p, n, 2 * n)))
        step = sch.Scheduler.of(model, "affine", F).step()
        assert (step._apply is not None) == noisy
        for _ in range(5):
            r = rng.uniform(0, 1, p)
            e = rng.standard_normal(2 * n)
            theta = step.lower + step.span * r
            want = (F[0] + np.tensordot(theta, F[1:], axes=1)) @ e
            u = step.apply(r, e, np.empty(n))
            bound = sch.GAIN_DROP * np.abs(step.coefficients[1:]).max() * np.abs(e).max() + 1e-13 * np.abs(want).max()
            assert np.abs(u - want).max() <= bound
