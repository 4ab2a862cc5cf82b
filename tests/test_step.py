"""The controller step's exact factorization, its node counts by segment size, and its C kernels,
against independent references.

The claim under test (ctpdc.control.pdc's docstring): the θ the step schedules its gains on
makes the model's rows the error dynamics exactly, to rounding — checked with RNEA and CRBA
called here (robot.nonlinear_effects, robot.mass_matrix) and the model's own A(θ) — and, inside
the domain, it lies within STEP_TOL × span of the path integral's θ (a 96-node reference), with
the proof's inequality ‖r − r_p‖₂ ≤ ‖r̃ − r_p‖₂ (r̃ the uncorrected rule's) checked state by state;
on Panda (torque law and acceleration law), UR5 and RR, seeded.
"""

import math
from types import SimpleNamespace

import numpy as np
import pytest

import ctpdc
from ctpdc import dynamics
from ctpdc.control import ComputedTorque, PDCComputedTorque, cancelling_design
from ctpdc.control.pdc import EXACT_FLOOR, STEP_TOL, ExactTheta
from ctpdc.embedding import Domain

NAMES = ["panda", "panda-accel", "ur5", "rr-accel"]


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
    """(design, its margin as a fraction of the box's span): stand-in (torque-law) designs for Panda
    and UR5 on tubes, an acceleration-law stand-in for Panda on its tube (acceleration bounds, a
    classical gain), and an acceleration-law design for RR."""
    from ctpdc.embedding.acceleration import acceleration_bounds

    out = {}
    for name in ("panda", "ur5"):
        r = robots[name]
        F = ComputedTorque.from_poles(r, [c for i in range(r.n) for c in (-3 - 0.4 * i + 3j, -3 - 0.4 * i - 3j)]).F
        out[name] = (cancelling_design(r, _tube(r), F, kind="affine", samples=1500, seed=1), 0.1 / 1.2)
    r = robots["panda"]
    tube = _tube(r)
    b = acceleration_bounds(r, tube, samples=1024, validate=0, refine=False, seed=0)
    model = b.convex_model()
    F = np.zeros((model.p + 1, r.n, 2 * r.n))
    F[0] = ComputedTorque.from_poles(r, [c for i in range(r.n) for c in (-4 + 4j, -4 - 4j)]).F
    d = SimpleNamespace(gain_kind="affine", F=F, model=model, P=np.eye(2 * r.n), domain=tube, inertia="scheduled",
                        law="acceleration")   # a design's contract (no certificate: the step is tested)
    out["panda-accel"] = (d, b.margin / (1 + 2 * b.margin))
    r = robots["rr"]
    v = 7.5 * np.ones(2)
    dom = Domain.from_robot(r, v_lower=-v, v_upper=v)
    b = acceleration_bounds(r, dom, samples=4096, validate=0, seed=0)
    d = ctpdc.design(r, domain=dom, bounds=b, law="acceleration", rate=1000.0, alpha=0.5, formulation="cube")
    out["rr-accel"] = (d, b.margin / (1 + 2 * b.margin))
    return out


def _segments(design, sn, count, sizes, rng):
    """``count`` fresh states of the design's domain with their segments rescaled (x_d and the
    direction kept) to the given sizes (count,): (X (count, 2n), Xd (count, 2n))."""
    q, v, qd, vd = design.domain.sample(count, rng)
    X, Xd = np.hstack([q, v]), np.hstack([qd, vd])
    size = (np.abs(Xd - X) / sn.scale).max(axis=1)
    return Xd - (sizes / size)[:, None] * (Xd - X), Xd


def _theta(robot, design, X, Xd, nodes):
    """θ of the ``nodes``-point rule's factorization (N2 with damping; M(q) for the acceleration law)."""
    n = robot.n
    f = dynamics.dynamics_of(robot).factors(*(np.ascontiguousarray(a[None]) for a in (X[:n], X[n:], Xd[:n], Xd[n:])),
                                             nodes, mass=True)
    if design.model.feeds == "MinvN":
        return design.model.parameters(f.N1[0], f.N2[0], f.M[0])
    return design.model.parameters(f.N1[0], f.N2[0])


@pytest.mark.parametrize("name", NAMES)
def test_the_steps_factorization_is_exact_to_rounding(robots, step_designs, name):
    """At fresh seeded states with segment sizes 1e-10 to 3 (log-uniform; beyond 1 the state leaves
    the domain), the step's θ (last_theta, unclipped) makes the model's rows the error dynamics:
    [A(θ) ē]_low = −M(q)⁻¹ΔN (acceleration law) or −ΔN (torque law), ΔN = N(q_d, v_d) − N(q, v)
    with damping from robot.nonlinear_effects, in torque units to 1e-13 (‖N(x_d)‖ + ‖N(x)‖)."""
    robot, (design, _) = robots[name.split("-")[0]], step_designs[name]
    ctrl = PDCComputedTorque(robot, design)
    assert ctrl.exact
    rng = np.random.default_rng([len(name), 15])
    sizes = 10.0 ** rng.uniform(-10, math.log10(3.0), 60)
    X, Xd = _segments(design, ctrl.step_nodes, 60, sizes, rng)
    n = robot.n
    worst, used = 0.0, set()
    for k in range(60):
        q, v, qd, vd = X[k, :n], X[k, n:], Xd[k, :n], Xd[k, n:]
        ctrl.torque(q, v, qd, vd, np.zeros(n))
        used.add(ctrl.last_nodes)
        rows = (design.model.A(ctrl.last_theta) @ (Xd[k] - X[k]))[n:]
        Nd, N = robot.nonlinear_effects(qd, vd), robot.nonlinear_effects(q, v)
        got = robot.mass_matrix(q) @ rows if design.model.feeds == "MinvN" else rows
        worst = max(worst, float(np.abs(got + (Nd - N)).max() / (np.abs(Nd).max() + np.abs(N).max())))
    assert worst <= 1e-13, worst
    assert len(used) >= 2, used


@pytest.mark.parametrize("name", NAMES)
def test_the_steps_theta_is_within_the_tolerance_of_the_path_integral(robots, step_designs, name):
    """Inside the domain (sizes 1e-5 to 1, log-uniform): |θ − θ_path| ≤ STEP_TOL × span, θ_path from
    96 nodes, for every count the step used (at most 2 nodes on the tubes; RR's domain is its whole
    joint box, whose segments are longer); the correction never moves
    θ farther from θ_path than the uncorrected rule of the same count (‖r − r_p‖₂ ≤ ‖r̃ − r_p‖₂, the
    proof's inequality); and STEP_TOL is at most 0.11 of the design's margin (its box's span)."""
    robot, (design, margin) = robots[name.split("-")[0]], step_designs[name]
    ctrl = PDCComputedTorque(robot, design)
    sn = ctrl.step_nodes
    assert sn.sizes[-1] == math.inf and all(a < b for a, b in zip(sn.counts, sn.counts[1:]))
    assert max(sn.counts) <= 2 or not design.domain.is_tube, sn
    assert STEP_TOL <= 0.11 * margin
    rng = np.random.default_rng([len(name), 2026])
    sizes = 10.0 ** rng.uniform(-5, 0, 80)
    X, Xd = _segments(design, sn, 80, sizes, rng)
    n = robot.n
    span = design.model.upper - design.model.lower
    worst: dict = {}
    for k in range(80):
        ctrl.torque(X[k, :n], X[k, n:], Xd[k, :n], Xd[k, n:], np.zeros(n))
        m = ctrl.last_nodes
        assert m == sn.count(sizes[k] * (1 + 1e-12)) or m == sn.count(sizes[k] * (1 - 1e-12))
        ref = _theta(robot, design, X[k], Xd[k], 96)
        dist = (ctrl.last_theta - ref) / span
        plain = (_theta(robot, design, X[k], Xd[k], m) - ref) / span
        if sizes[k] > EXACT_FLOOR:
            assert np.linalg.norm(dist) <= np.linalg.norm(plain) * (1 + 1e-6) + 1e-9, (k, m)
        worst[m] = max(worst.get(m, 0.0), float(np.abs(dist).max()))
    assert len(worst) >= 2, worst
    assert max(worst.values()) <= STEP_TOL, worst


def test_the_size_limits_are_where_the_smaller_rule_fails(robots, step_designs):
    """Each limit h_m is tight: at 4 h_m (the m-node error grows as h^(2m), 4^(2m) ≥ 16) the
    uncorrected m-node rule's θ error (2-norm over the spans) exceeds STEP_TOL on some fresh state,
    so fewer nodes are not used where they would move θ farther than the claim."""
    robot, (design, _) = robots["panda"], step_designs["panda"]
    sn = PDCComputedTorque(robot, design).step_nodes
    assert len(sn.counts) >= 2
    rng = np.random.default_rng(11)
    span = design.model.upper - design.model.lower
    for m, h in zip(sn.counts[:-1], sn.sizes[:-1]):
        if 4 * h >= 1.0:
            continue
        X, Xd = _segments(design, sn, 60, np.full(60, 4 * h), rng)
        errs = [np.linalg.norm((_theta(robot, design, X[k], Xd[k], m) - _theta(robot, design, X[k], Xd[k], 96)) / span)
                for k in range(60)]
        assert max(errs) > STEP_TOL, (m, h, max(errs))


def test_step_nodes_count_and_the_fixed_count(robots, step_designs):
    sn = dynamics.StepNodes((1, 2, 4), (1e-4, 0.05, math.inf), np.ones(4), 0.0)
    assert [sn.count(h) for h in (0.0, 1e-4, 2e-4, 0.05, 0.3, 7.0, math.nan)] == [1, 1, 2, 2, 4, 4, 4]
    robot, (design, _) = robots["ur5"], step_designs["ur5"]
    ctrl = PDCComputedTorque(robot, design, nodes=5)      # a given count: always that one
    assert ctrl.step_nodes.counts == (5,) and ctrl.nodes == 5 and math.isnan(ctrl.node_error)
    q, v, qd, vd = design.domain.sample(3, np.random.default_rng(0))
    for s in zip(q, v, qd, vd):
        ctrl.torque(*s, np.zeros(robot.n))
        assert ctrl.last_nodes == 5
    # the last count meets the goal over the whole domain (h = 1), the one before it does not
    auto = PDCComputedTorque(robot, design)
    assert auto.node_error <= dynamics.STEP_MARGIN * STEP_TOL
    assert len(auto.step_nodes.counts) == 1 or auto.step_nodes.sizes[-2] < 1.0


def test_a_model_that_does_not_represent_the_dynamics_is_not_corrected(robots, step_designs):
    """A hand-made model (random G) misses the dynamics at the path integral's θ: the step keeps the
    rule's θ (exact False), chosen for 1e-9 × span as before the correction."""
    from ctpdc.embedding import ConvexModel

    robot, (d, _) = robots["ur5"], step_designs["ur5"]
    rng = np.random.default_rng(5)
    G = rng.standard_normal(d.model.G.shape)
    G[:, :robot.n] = 0.0
    model = ConvexModel(n=robot.n, A_const=d.model.A_const.copy(), G=G, lower=d.model.lower.copy(),
                        upper=d.model.upper.copy(), names=d.model.names, entries=d.model.entries.copy(),
                        L=d.model.L.copy(), c=d.model.c.copy())
    ctrl = PDCComputedTorque(robot, type(d)("affine", d.F, model, d.P, d.domain, None))
    assert not ctrl.exact and PDCComputedTorque(robot, d).exact
    span = model.upper - model.lower
    for q, v, qd, vd in zip(*d.domain.sample(4, rng)):
        ctrl.torque(q, v, qd, vd, np.zeros(robot.n))
        ref = _theta(robot, d, np.r_[q, v], np.r_[qd, vd], 96)
        assert np.abs(ctrl.last_theta - ref).max() <= 1e-9 * span.max()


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


def _random_model(rng, n, p, dense, zero_row=None):
    """A ConvexModel with random lower blocks: one entry per G_k (plain) or dense G_k; row
    ``zero_row`` of every G_k zero (an equation the correction must drop)."""
    from ctpdc.embedding import ConvexModel

    A = np.zeros((2 * n, 2 * n))
    A[:n, n:] = np.eye(n)
    A[n:] = rng.standard_normal((n, 2 * n))
    G = np.zeros((p, 2 * n, 2 * n))
    for k in range(p):
        if dense:
            G[k, n:] = rng.standard_normal((n, 2 * n)) * (rng.random((n, 2 * n)) < 0.5)
        else:
            G[k, n + k % n, rng.integers(2 * n)] = rng.standard_normal()
    if zero_row is not None:
        G[:, n + zero_row] = 0.0
    lo = -rng.uniform(0.5, 2.0, p)
    return ConvexModel(n=n, A_const=A, G=G, lower=lo, upper=lo + rng.uniform(1.0, 3.0, p),
                       names=tuple(f"t{k}" for k in range(p)), entries=np.zeros((0, 3), int), L=np.zeros((p, 0)),
                       c=np.zeros(p))


def _same_as_numpy(monkeypatch, ex, got, R0, e, Nd, N, M):
    """exact_step's (R, raw, low) equal ExactTheta.apply's (numpy, ctpdc._kernels hidden) from r̃ = R0."""
    import ctpdc.control.pdc as pdc_mod

    R, raw, low = got
    R2, raw2 = R0.copy(), np.empty(len(raw))
    with monkeypatch.context() as mp:
        mp.setattr(pdc_mod, "_kernels", None)
        low2 = ex.apply(R2, raw2, e, Nd, N, M)
    np.testing.assert_allclose(raw, raw2, rtol=0, atol=1e-10)
    np.testing.assert_allclose(R, R2, rtol=0, atol=1e-10)
    assert low == pytest.approx(low2, abs=1e-10)


@pytest.mark.parametrize("dense", [False, True])
def test_the_correction_meets_the_identity_in_c_and_numpy(dense, monkeypatch):
    """exact_step's correction (C, its schedule product S = [0 I] reading r̃ and the extra rows from
    the work vector) and ExactTheta.apply (numpy) agree, and the corrected r meets C0 ē + J r = y
    (y = −Y(N_d − N + D ė), Y = M⁻¹ or I), checked from A(θ) directly; a row no parameter reads is
    dropped (that row keeps C0 ē); raw is r, R[:p] is r clipped; low as locate's."""
    rng = np.random.default_rng(7 + dense)
    n, p, k_e = 3, 9, 4
    nn = n * n
    for trial in range(6):
        zero = 1 if trial % 3 == 2 else None
        model = _random_model(rng, n, p, dense, zero)
        damping = rng.uniform(0, 0.5, n)
        ex = ExactTheta(model, damping)
        e = rng.standard_normal(2 * n)
        Nd, N = rng.standard_normal(n), rng.standard_normal(n)
        B = rng.standard_normal((n, n))
        M = B @ B.T + n * np.eye(n) if trial % 2 else None
        R0 = np.r_[rng.uniform(-0.2, 1.2, p), rng.uniform(0.1, 0.9, k_e)]
        x0 = 2 * nn if M is not None else 0
        buf = np.r_[rng.standard_normal(2 * nn), np.zeros(2 * nn if M is not None else 0), R0]
        S = np.hstack([np.zeros((p + k_e, len(buf) - x0 - len(R0))), np.eye(p + k_e)])
        R, raw = np.empty(p + k_e), np.empty(p)
        low = kern.exact_step(buf, R, raw, kern.exact_plan(*ex.fused(S, x0), n), e, Nd, N,
                              np.zeros(0) if M is None else M)
        _same_as_numpy(monkeypatch, ex, (R, raw, low), R0, e, Nd, N, M)
        np.testing.assert_array_equal(R[:p], np.clip(raw, 0, 1))
        np.testing.assert_array_equal(R[p:], R0[p:])
        assert low == pytest.approx(min(raw.min(), 1 - raw.max(), R0[p:].min(), 1 - R0[p:].max()), abs=1e-15)
        # the identity, from A(θ) directly
        span = model.upper - model.lower
        Ae = (model.A(model.lower + span * raw) @ e)[n:]
        y = -(Nd - N + damping * e[n:])
        y = np.linalg.solve(M, y) if M is not None else y
        keep = np.ones(n, bool) if zero is None else np.arange(n) != zero
        np.testing.assert_allclose(Ae[keep], y[keep], rtol=0, atol=1e-10 * (1 + np.abs(y).max()))
        if zero is not None:   # untouched: that row's value is C0 ē whatever r is
            np.testing.assert_allclose(Ae[zero], (model.A(model.lower) @ e)[n + zero], rtol=1e-12, atol=1e-12)


def test_exact_step_is_the_solve_the_product_and_the_correction(monkeypatch):
    """exact_step (G = −M⁻¹[N1, N2 + D] into the work vector, R = S x, then the correction) equals
    numpy's solve, product and ExactTheta's numpy path; it checks its arguments."""
    rng = np.random.default_rng(3)
    n, p, k_e = 3, 8, 2
    model = _random_model(rng, n, p, False)
    damping = rng.uniform(0, 0.5, n)
    ex = ExactTheta(model, damping)
    nn = n * n
    for minv in (True, False):
        buf = np.r_[rng.standard_normal(2 * nn), np.zeros(2 * nn if minv else 0), rng.standard_normal(5), 1.0]
        x0 = 2 * nn if minv else 0
        S = rng.standard_normal((p + k_e, len(buf) - x0)) * (rng.random((p + k_e, len(buf) - x0)) < 0.3)
        I, F = ex.fused(S, x0)
        plan = kern.exact_plan(I, F, n)
        e, Nd, N = rng.standard_normal(2 * n), rng.standard_normal(n), rng.standard_normal(n)
        B = rng.standard_normal((n, n))
        M = B @ B.T + n * np.eye(n) if minv else None
        R, raw = np.empty(p + k_e), np.empty(p)
        low = kern.exact_step(buf, R, raw, plan, e, Nd, N, M if minv else np.zeros(0))
        ref = buf.copy()
        if minv:
            N1, N2 = buf[:nn].reshape(n, n), buf[nn:2 * nn].reshape(n, n)
            ref[x0:x0 + 2 * nn] = -np.linalg.solve(M, np.hstack([N1, N2 + np.diag(damping)])).ravel()
        np.testing.assert_allclose(buf, ref, rtol=0, atol=1e-12 * (1 + np.abs(ref).max()))
        _same_as_numpy(monkeypatch, ex, (R, raw, low), S @ ref[x0:], e, Nd, N, M)
    with pytest.raises(ValueError, match="exact_step"):
        kern.exact_step(buf, np.empty(p), raw, plan, e, Nd, N, np.zeros(0))          # R shorter than S's rows
    with pytest.raises(ValueError, match="exact_step"):
        kern.exact_step(np.zeros(1), R, raw, plan, e, Nd, N, np.zeros(0))            # S reads beyond buf
    with pytest.raises(ValueError, match="exact_step"):
        kern.exact_step(buf, R, raw, plan, e, Nd[:-1], N, np.zeros(0))               # another n than the plan's
    with pytest.raises(TypeError, match="exact_step"):
        kern.exact_step(buf, R, raw, (I, F), e, Nd, N, np.zeros(0))                  # not a plan
    bad = I.copy()
    bad[3 + (p + 1) + 2 * int(I[1]) + 1] = 2 * n                                    # a column outside ē
    with pytest.raises(ValueError, match="exact_plan"):
        kern.exact_plan(bad, F, n)
    with pytest.raises(ValueError, match="exact_plan"):
        kern.exact_plan(I, F[:-1], n)                                                # F shorter than I says
    assert math.isnan(kern.exact_step(np.r_[buf[:2 * nn], np.zeros(2 * nn), buf[2 * nn:]], R, raw, kern.exact_plan(
        *ex.fused(np.ones((p + k_e, 2 * nn + 6)), 2 * nn), n), e, Nd, N, -np.eye(n).ravel()))   # M not definite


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


def test_rule_nodes_is_the_node_states_product():
    rng = np.random.default_rng(6)
    S, X, out = rng.standard_normal((4, 2)), rng.standard_normal(10), np.empty((4, 5))
    kern.rule_nodes(S, X, out)
    np.testing.assert_allclose(out, S @ X.reshape(2, 5), rtol=1e-15, atol=1e-15)
    with pytest.raises(ValueError, match="rule_nodes"):
        kern.rule_nodes(S, X, np.empty((4, 4)))


def test_segment_size_is_the_scaled_max_difference():
    rng = np.random.default_rng(2)
    X, w = rng.standard_normal(10), rng.uniform(0, 3, 5)
    assert kern.segment_size(X, w) == pytest.approx(float((np.abs(X[5:] - X[:5]) * w).max()), rel=1e-15)
    X[7] = np.nan
    assert math.isnan(kern.segment_size(X, w))


def test_step_rows_copies_the_inputs_and_sizes_the_segment():
    """step_rows: the five vectors into X = [q, v, q_d, v_d, a_d] and the size of segment_size on
    X[:4n]; NaN if a value is not finite; None, X untouched, for anything but C-contiguous float64 (n,) vectors."""
    rng = np.random.default_rng(4)
    n = 3
    w = rng.uniform(0, 3, 2 * n)
    xs = [rng.standard_normal(n) for _ in range(5)]
    X = np.empty(5 * n)
    h = kern.step_rows(X, *xs, w)
    np.testing.assert_array_equal(X, np.concatenate(xs))
    assert h == kern.segment_size(X[:4 * n], w) == float((np.abs(X[2 * n:4 * n] - X[:2 * n]) * w).max())
    for bad in (np.inf, -np.inf, np.nan):
        ys = [x.copy() for x in xs]
        ys[4][1] = bad                                                      # a_d too, though h does not read it
        assert math.isnan(kern.step_rows(X, *ys, w))
    X[:] = 7.0
    strided = np.zeros((n, 2))
    strided[:, 0] = xs[2]
    for other in (xs[2].astype(np.float32), xs[2].astype(np.int64), xs[2][:n - 1], xs[2][:, None],
                  list(xs[2]), 0.5, strided[:, 0]):
        assert kern.step_rows(X, xs[0], xs[1], other, xs[3], xs[4], w) is None
        assert np.all(X == 7.0)
    with pytest.raises(ValueError, match="step_rows"):
        kern.step_rows(np.empty(5 * n + 1), *xs, w)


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


def _step_states(design, count, rng):
    """``count`` seeded states of the design's domain (q, v, q_d, v_d, a_d): segments shrunk log-uniformly
    by 1 to 1e-4 (both rungs of the node ladder), a tenth with velocities tripled (outside the domain),
    and a few with q = q_d, v = v_d (the uncorrected path below EXACT_FLOOR)."""
    q, v, qd, vd = (np.ascontiguousarray(a) for a in design.domain.sample(count, rng))
    shrink = 10.0 ** rng.uniform(-4, 0, (count, 1))
    q, v = qd - shrink * (qd - q), vd - shrink * (vd - v)
    v[: count // 10] *= 3.0
    q[-3:], v[-3:] = qd[-3:], vd[-3:]
    return [tuple(np.ascontiguousarray(x) for x in s) for s in zip(q, v, qd, vd, rng.uniform(-1, 1, q.shape))]


def _observed(ctrl, state):
    """What a step shows: τ and the controller's public attributes after it (copies)."""
    tau = ctrl.torque(*state).copy()
    return (tau, ctrl.last_u.copy(), ctrl.last_schedule.copy(), ctrl.last_theta.copy(), ctrl.last_nodes,
            ctrl.out_of_domain)


def _unfused(robot, design):
    """A controller that takes the unfused step (the path before the fused plan; C calls per piece)."""
    ref = PDCComputedTorque(robot, design)
    ref._fused = None
    return ref


@pytest.mark.parametrize("name", NAMES)
def test_the_fused_step_is_the_unfused_step_bitwise(robots, step_designs, name):
    """The fused step (step_load, the rung's Pinocchio calls, step_finish on the plan) gives the unfused
    step's τ, u, r, θ, node count and out_of_domain bit for bit, on 400 seeded states (Panda's tube
    designs, torque and acceleration law; 200 on UR5 and RR): both rungs, states outside the domain,
    segments below EXACT_FLOOR, and inputs that are not float64 vectors (lists, float32, strided)."""
    robot, (design, _) = robots[name.split("-")[0]], step_designs[name]
    fused, ref = PDCComputedTorque(robot, design), _unfused(robot, design)
    assert fused._fused is not None
    rng = np.random.default_rng([len(name), 9])
    states = _step_states(design, 400 if name.startswith("panda") else 200, rng)
    strided = np.zeros((robot.n, 2))
    strided[:, 0] = states[0][2]
    states += [(list(states[1][0]),) + states[1][1:], (states[2][0].astype(np.float32),) + states[2][1:],
               states[3][:2] + (strided[:, 0],) + states[3][3:]]
    counts, outside = set(), set()
    for s in states:
        got, want = _observed(fused, s), _observed(ref, s)
        for a, b in zip(got[:4], want[:4]):
            np.testing.assert_array_equal(a, b)
        assert got[4:] == want[4:]
        counts.add(got[4])
        outside.add(got[5])
    assert len(counts) >= 2 and outside == {True, False}, (counts, outside)


def test_the_fused_step_refuses_what_the_unfused_step_refuses(robots, step_designs):
    """Non-finite or misshapen inputs: the same InputError; the next step is unaffected."""
    robot, (design, _) = robots["panda"], step_designs["panda-accel"]
    fused, ref = PDCComputedTorque(robot, design), _unfused(robot, design)
    s = _step_states(design, 4, np.random.default_rng(5))[0]
    for k, bad in ((0, np.nan), (3, np.inf), (4, -np.inf)):
        t = [x.copy() for x in s]
        t[k][1] = bad
        for ctrl in (fused, ref):
            with pytest.raises(ctpdc.InputError, match="finite"):
                ctrl.torque(*t)
    for ctrl in (fused, ref):
        with pytest.raises(ctpdc.InputError):
            ctrl.torque(s[0][:-1], *s[1:])
    np.testing.assert_array_equal(_observed(fused, s)[0], _observed(ref, s)[0])


def test_a_declined_fused_step_takes_the_numpy_correction(robots, step_designs, monkeypatch):
    """Where step_finish declines (NaN: M(q) not numerically definite, a NaN) the step finishes as the
    unfused step does when exact_step declines (ExactTheta.apply in numpy): the same torques to rounding."""
    robot, (design, _) = robots["panda"], step_designs["panda-accel"]
    fused, ref = PDCComputedTorque(robot, design), _unfused(robot, design)
    finish = fused._fused.finish
    monkeypatch.setattr(fused, "_fused", fused._fused._replace(finish=lambda plan, k: (finish(plan, k), math.nan)[1]))
    monkeypatch.setattr(ref, "_exact_step", lambda *args: math.nan)
    for s in _step_states(design, 40, np.random.default_rng(6)):
        got, want = _observed(fused, s), _observed(ref, s)
        for a, b in zip(got[:4], want[:4]):
            np.testing.assert_array_equal(a, b)
        assert got[4:] == want[4:]


def _plan_parts(rng, n=3, p=7, k_e=3, minv=True):
    """A small step plan's pieces from random data: (exact plan, arrays, ladder, xoff, the model's
    ExactTheta) with rungs of 1 and 2 nodes whose records are random n × n arrays."""
    model = _random_model(rng, n, p, False)
    damping = rng.uniform(0, 0.5, n)
    ex = ExactTheta(model, damping)
    nn = 2 * n * n
    xoff = 2 * nn if minv else nn
    buf = np.zeros(xoff + 5 * n + 1)
    buf[-1] = 1.0
    x0 = nn if minv else 0
    S = rng.standard_normal((p + k_e, len(buf) - x0)) * (rng.random((p + k_e, len(buf) - x0)) < 0.3)
    exact = kern.exact_plan(*ex.fused(S, x0), n)
    B = rng.standard_normal((n, n))
    M = (B @ B.T + n * np.eye(n)).ravel()
    C = rng.standard_normal((p + 1, n, 2 * n)) * (rng.random((p + 1, n, 2 * n)) < 0.4)
    nz = np.nonzero(C[1:])
    arrays = (buf, np.zeros(p + k_e), np.zeros(p), M, rng.standard_normal(n), rng.standard_normal(n), np.zeros(n),
              np.zeros(n), rng.uniform(0.5, 2.0, 2 * n), damping, C[0].copy(), np.stack(nz, 1).astype(np.int64),
              C[1:][nz].copy())
    ladder = []
    for m, size in ((1, 0.3), (2, math.inf)):
        s, w = dynamics.gauss_legendre(m)
        S_m = np.concatenate([np.stack([1.0 - s, s], axis=1), [[-1.0, 1.0]]])
        records = tuple(memoryview(rng.standard_normal(n * n)) for _ in range(2 * m))
        ladder.append((size, S_m, np.zeros((m + 1, 2 * n)), np.ascontiguousarray(w), records))
    return exact, arrays, tuple(ladder), xoff, ex


@pytest.mark.parametrize("minv", [True, False])
def test_step_load_and_finish_are_the_pieces_they_fuse(minv):
    """step_load: the inputs into X (step_rows'), the rung by the segment size (the first whose size
    bounds h) and its node states S [x; x_d] (rule_nodes'); -1 for non-finite or non-float64 inputs and
    for h <= floor. step_finish: rule_sums' sums into NN, exact_step, affine_apply's u and inner_torque's
    τ, bit for bit; the plan holds its buffers (the caller's references may go)."""
    rng = np.random.default_rng(11 + minv)
    exact, arrays, ladder, xoff, ex = _plan_parts(rng, minv=minv)
    n, p = 3, 7
    buf, R, raw, M, Nd, N, u, tau, w, d, C0, idx, val = arrays
    keep = object()
    plan = kern.step_plan(exact, arrays, ladder, xoff, 1 if minv else 0, int(minv), 1e-8, keep)
    ref_buf = buf.copy()
    seen = set()
    for trial in range(40):
        xs = [rng.standard_normal(n) for _ in range(5)]
        scale = 10.0 ** rng.uniform(-3, 0)
        xs[2], xs[3] = xs[0] + scale * (xs[2] - xs[0]), xs[1] + scale * (xs[3] - xs[1])
        k = kern.step_load(plan, *xs)
        X = ref_buf[xoff:xoff + 5 * n]
        h = kern.step_rows(X, *xs, w)
        assert k == (0 if h <= 0.3 else 1)
        seen.add(k)
        np.testing.assert_array_equal(buf[xoff:xoff + 5 * n], X)
        size, S_m, QV, W, records = ladder[k]
        want_QV = np.empty_like(QV)
        kern.rule_nodes(S_m, X[:4 * n], want_QV)
        np.testing.assert_array_equal(QV, want_QV)
        low = kern.step_finish(plan, k)
        kern.rule_sums(list(records), W[None, :], ref_buf[:2 * n * n], n * n)
        R2, raw2, u2, tau2 = np.empty_like(R), np.empty_like(raw), np.empty(n), np.empty(n)
        low2 = kern.exact_step(ref_buf, R2, raw2, exact, QV[-1], Nd, N, M.reshape(n, n) if minv else np.zeros(0))
        kern.affine_apply(C0, R2, QV[-1], idx, val, u2)
        kern.inner_torque(M.reshape(n, n), X, u2, Nd, d, tau2, 1 if minv else 0)
        assert low == low2
        for a, b in ((buf, ref_buf), (R, R2), (raw, raw2), (u, u2), (tau, tau2)):
            np.testing.assert_array_equal(a, b)
    assert seen == {0, 1}
    xs = [rng.standard_normal(n) for _ in range(5)]
    assert kern.step_load(plan, xs[0], xs[1], xs[0], xs[1], xs[4]) == -1          # h = 0 <= floor
    for bad in (np.nan, np.inf):
        ys = [x.copy() for x in xs]
        ys[4][0] = bad
        assert kern.step_load(plan, *ys) == -1
    for other in (xs[2].astype(np.float32), list(xs[2]), xs[2][:-1], np.zeros((n, 2))[:, 0]):
        before = buf.copy()
        assert kern.step_load(plan, xs[0], xs[1], other, xs[3], xs[4]) == -1
        np.testing.assert_array_equal(buf, before)                                 # X untouched
    # the plan holds every buffer: with the caller's references gone, it still writes τ
    tau_ref = tau
    del arrays, buf, R, raw, M, Nd, N, u, ladder
    import gc
    gc.collect()
    k = kern.step_load(plan, *[rng.standard_normal(n) for _ in range(5)])
    assert math.isfinite(kern.step_finish(plan, k)) and np.all(np.isfinite(tau_ref))


def test_step_plan_checks_its_layout():
    """step_plan: TypeError for a wrong exact plan or tuple shapes; ValueError for lengths that do not
    fit the exact plan, gain indices out of range, a rung's records or weights, and the law's code;
    step_load / step_finish refuse another object and a rung that is not the plan's."""
    rng = np.random.default_rng(13)
    exact, arrays, ladder, xoff, ex = _plan_parts(rng)
    ok = (exact, arrays, ladder, xoff, 1, 1, 1e-8, None)
    plan = kern.step_plan(*ok)

    def swap(pos, value, at=None):
        args = list(ok)
        if at is None:
            args[pos] = value
        else:
            t = list(args[pos])
            t[at] = value
            args[pos] = tuple(t)
        return args

    for args in (swap(0, (1, 2)), swap(1, arrays[:-1]), swap(2, ()), swap(2, (ladder[0][:4],))):
        with pytest.raises(TypeError, match="step_plan"):
            kern.step_plan(*args)
    bad_idx = arrays[11].copy()
    bad_idx[0, 2] = 6                                                   # a column beyond 2n
    short_rung = ladder[1][:4] + (ladder[1][4][:3],)                    # 2 weights, 3 records
    for args in (swap(1, np.zeros(6), at=1),                          # R not the plan's rows
                 swap(1, np.zeros(8), at=3),                          # M not n × n
                 swap(1, np.zeros(2), at=7),                          # tau not (n,)
                 swap(1, bad_idx, at=11),
                 swap(1, arrays[11].astype(np.float64), at=11),       # idx not int64
                 swap(2, (ladder[0], short_rung)),
                 swap(2, ((0.3, ladder[0][1], ladder[0][2], np.zeros(0), ()),)),
                 swap(3, len(arrays[0]) - 5 * 3 + 1),                 # X beyond the work vector
                 swap(4, 2)):
        with pytest.raises(ValueError, match="step_plan"):
            kern.step_plan(*args)
    with pytest.raises(TypeError, match="step_load"):
        kern.step_load(exact, *arrays[4:9])
    with pytest.raises(TypeError, match="step_finish"):
        kern.step_finish(exact, 0)
    with pytest.raises(ValueError, match="step_finish"):
        kern.step_finish(plan, 2)


def test_exact_plan_wants_one_pair_per_parameter_and_row():
    """exact_plan refuses pairs whose rows are not ascending within a parameter (the correction sums J Jᵀ
    row by row and counts on one pair per (parameter, row))."""
    rng = np.random.default_rng(17)
    n, p = 3, 6
    ex = ExactTheta(_random_model(rng, n, p, True), rng.uniform(0, 0.5, n))
    I, F = ex.fused(np.eye(p), 0)
    kptr = I[3:3 + p + 1]
    k = int(np.flatnonzero(np.diff(kptr) >= 2)[0])
    u = 3 + p + 1 + int(kptr[k])                                        # prow of k's first pair in I
    kern.exact_plan(I, F, n)
    bad = I.copy()
    bad[u], bad[u + 1] = I[u + 1], I[u]
    with pytest.raises(ValueError, match="exact_plan"):
        kern.exact_plan(bad, F, n)
