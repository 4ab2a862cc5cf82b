"""ctpdc._kernels (arithmetic only: factorize's sums, verify's θ gather, solves and tests) against numpy."""

import math

import numpy as np
import pytest

import ctpdc
import ctpdc.dynamics as fz

kern = pytest.importorskip("ctpdc._kernels", reason="ctpdc was built without a C compiler")


def _both(robot, pairs, **kw):
    """factorize with the C kernels, then with the numpy path, on the same pairs."""
    c = [ctpdc.factorize(robot, *p, **kw) for p in pairs]
    saved = fz._kernels
    try:
        fz._kernels = None
        n = [ctpdc.factorize(robot, *p, **kw) for p in pairs]
    finally:
        fz._kernels = saved
    return c, n


@pytest.mark.parametrize("name", ["rr", "double_pendulum", "finger_edu", "ur5", "panda"])
@pytest.mark.parametrize("kw", [{}, {"tol": 1e-14}, {"nodes": 7}])
def test_kernels_equal_the_numpy_path(robots, name, kw):
    """Same N1, N2, dN, node counts and evaluations; estimate and residual to rounding (the
    sums run in another order). tol=1e-14 forces the refinement passes, nodes=7 the fixed
    rule; double_pendulum and panda have joint damping."""
    robot = robots[name]
    rng = np.random.default_rng([len(name), len(kw)])
    Q, V = robot.random_states(12, rng)
    Qd, Vd = robot.random_states(12, rng)
    c, n = _both(robot, list(zip(Q, V, Qd, Vd)), **kw)
    for a, b in zip(c, n):
        scale = 1.0 + max(np.abs(b.N1).max(), np.abs(b.N2).max())
        np.testing.assert_allclose(a.N1, b.N1, rtol=0, atol=1e-13 * scale)
        np.testing.assert_allclose(a.N2, b.N2, rtol=0, atol=1e-13 * scale)
        np.testing.assert_allclose(a.dN, b.dN, rtol=0, atol=1e-13 * (1 + np.abs(b.dN).max()))
        assert (a.nodes, a.evaluations, a.converged) == (b.nodes, b.evaluations, b.converged)
        assert a.residual == pytest.approx(b.residual, abs=1e-12 * scale)
        if "nodes" in kw:  # a fixed 7-node rule: the residual is what it is, the same on both paths
            assert math.isnan(a.error_estimate) and math.isnan(b.error_estimate)
        else:
            assert a.error_estimate == pytest.approx(b.error_estimate, abs=1e-13)
            assert a.relative_residual <= 1e-9


def test_rule_sums_is_the_weighted_sum_and_its_row_maxima():
    rng = np.random.default_rng(3)
    T, L, r = 9, 8, 2
    recs = rng.standard_normal((T, 2, L))
    views = [memoryview(np.ascontiguousarray(recs[k, h])) for k in range(T) for h in range(2)]
    W = rng.standard_normal((r, T))
    out = np.empty((r, 2 * L))
    got = kern.rule_sums(views, W, out, L)
    want = W @ recs.reshape(T, 2 * L)
    np.testing.assert_allclose(out, want, rtol=1e-14, atol=1e-14)
    assert got == pytest.approx(tuple(np.abs(want).max(1)), rel=1e-14)
    recs[4, 1, 3] = np.nan
    views[9] = memoryview(np.ascontiguousarray(recs[4, 1]))
    assert all(math.isnan(x) for x in kern.rule_sums(views, W, out, L))


def test_residual_matches_numpy_without_overflow():
    rng = np.random.default_rng(5)
    n = 3
    for mag in (1.0, 1e-200, 1e200):
        b = rng.standard_normal(2 * n * n)
        dx = rng.standard_normal(2 * n)
        td, t = mag * rng.standard_normal(n), mag * rng.standard_normal(n)
        dN = np.empty(n)
        got = kern.residual(b, dx, td, t, dN)
        np.testing.assert_array_equal(dN, td - t)
        NN = b.reshape(2, n, n)
        want = (td - t) - NN[0] @ dx[:n] - NN[1] @ dx[n:]
        assert got == pytest.approx(math.hypot(*want), rel=1e-13)
    assert kern.residual(b, dx, np.full(n, np.nan), t, dN) != kern.residual(b, dx, np.full(n, np.nan), t, dN)


def test_kernel_arguments_are_checked():
    L = 4
    views = [memoryview(np.zeros(L)) for _ in range(4)]
    W, out = np.zeros((2, 2)), np.zeros((2, 2 * L))
    with pytest.raises(TypeError):
        kern.rule_sums(tuple(views), W, out, L)
    with pytest.raises(TypeError):
        kern.rule_sums([np.zeros(L)] * 4, W, out, L)
    with pytest.raises(ValueError):
        kern.rule_sums(views, W, np.zeros((2, L)), L)  # out too small
    with pytest.raises(ValueError):
        kern.rule_sums(views, np.zeros((2, 3)), out, L)  # W not (r, T)
    with pytest.raises(ValueError):
        kern.rule_sums([memoryview(np.zeros(L + 1))] * 4, W, out, L)
    with pytest.raises(ValueError):
        kern.rule_sums(views, W, out.astype(np.float32), L)
    with pytest.raises((BufferError, ValueError)):  # not C-contiguous
        kern.rule_sums(views, W, np.zeros((2, 4 * L))[:, ::2], L)
    with pytest.raises(ValueError):
        kern.residual(np.zeros(5), np.zeros(4), np.zeros(2), np.zeros(2), np.zeros(2))
    with pytest.raises((TypeError, BufferError)):  # dN not writable
        kern.residual(np.zeros(8), np.zeros(4), np.zeros(2), np.zeros(2), np.zeros(2).tobytes())


def SimpleDesign(robot, dom):
    """The least verify needs: P = I, a zero affine gain over a one-entry model."""
    from types import SimpleNamespace

    from ctpdc.embedding import ConvexModel
    n = robot.n
    model = ConvexModel.from_entries(n, np.array([[0, 0, 0]]), np.array([-1.0]), np.array([1.0]),
                                     constants=np.zeros((2, n, n)))
    return SimpleNamespace(P=np.eye(2 * n), alpha=0.5, gain_kind="affine", F=np.zeros((2, n, 2 * n)),
                           model=model, domain=dom, inertia="ignore")


def test_spd_solve_and_positive_definite_match_numpy():
    rng = np.random.default_rng(8)
    for n in (1, 2, 6, 7):
        A = rng.standard_normal((50, n, n))
        M = A @ np.swapaxes(A, 1, 2) + 0.1 * np.eye(n)
        K = rng.standard_normal((50, n, 2 * n))
        out = np.empty_like(K)
        assert kern.spd_solve(M, K, out) is True
        np.testing.assert_allclose(out, np.linalg.solve(M, K), rtol=1e-9, atol=1e-9)
        N = rng.standard_normal((50, 2, n, n))  # strided views, as verify passes them
        assert kern.spd_solve(M, K, out, N[:, 0], N[:, 1]) is True
        want = np.linalg.solve(M, K - np.concatenate([N[:, 0], N[:, 1]], axis=2))
        np.testing.assert_allclose(out, want, rtol=1e-9, atol=1e-9)
        S = M - np.median(np.linalg.eigvalsh(M)[:, 0]) * np.eye(n)
        ok = np.empty(50, bool)
        kern.positive_definite(S, ok)
        lmin = np.linalg.eigvalsh(S)[:, 0]
        clear = np.abs(lmin) > 1e-9
        assert np.array_equal(ok[clear], (lmin > 0)[clear])
        bad = int(np.argmax(lmin))
        S[bad, -1, -1] = np.nan  # fails alone in its block of 8
        kern.positive_definite(S, ok)
        clear[bad] = False
        assert not ok[bad] and np.array_equal(ok[clear], (lmin > 0)[clear])
        M[7] = -M[7]
        assert kern.spd_solve(M, K, out) is False  # a general solver must take over
    with pytest.raises(ValueError):
        kern.spd_solve(M, K[:, :-1], out)
    with pytest.raises(ValueError):
        kern.spd_solve(M, K, out, N[:, 0], N[:, 1, :, :-1])  # N2 not (B, n, n)
    with pytest.raises(ValueError):
        kern.spd_solve(M, K[:, :, :-1].copy(), out[:, :, :-1].copy(), N[:, 0], N[:, 1])  # c != 2n
    with pytest.raises(TypeError):
        kern.spd_solve(M, K, out, N[:, 0])
    with pytest.raises(ValueError):
        kern.positive_definite(np.zeros((3, 2, 3)), np.empty(3, bool))
    with pytest.raises(ValueError):
        kern.positive_definite(np.zeros((3, 2, 2)), np.empty(3))  # ok must be bool
    with pytest.raises(ValueError):
        kern.schur_definite(np.eye(2), np.zeros((3, 2)), np.eye(3), np.zeros((4, 3, 4)), np.empty(4, bool))


@pytest.mark.parametrize("name", ["ur5", "panda"])
def test_verify_loops_with_c_solves_equal_numpy(robots, name, monkeypatch):
    """verify's loops solve M X = K by Cholesky in C and take θ from the C gather; numpy's
    paths give the same blocks."""
    import ctpdc.scheduling
    import ctpdc.verification.loop as loop
    from ctpdc.embedding import Domain
    from ctpdc.scheduling import controller_spec
    robot = robots[name]
    dom = Domain.from_robot(robot)
    loops = loop.ClosedLoops(controller_spec(SimpleDesign(robot, dom), robot))
    f = loops.factors(robot, *dom.sample(40, np.random.default_rng(3)), 6)
    a = loops.blocks(f)
    monkeypatch.setattr(loop, "_kernels", None)
    monkeypatch.setattr(ctpdc.scheduling, "_kernels", None)
    b = loops.blocks(f)
    for x, y in zip((a.true, a.model, a.at.theta, a.at.excess), (b.true, b.model, b.at.theta, b.at.excess)):
        np.testing.assert_allclose(x, y, rtol=1e-10, atol=1e-10 * (1 + np.abs(y).max()))


@pytest.mark.parametrize("name", ["ur5", "panda"])
def test_theta_box_equals_the_gather_and_the_box_arithmetic(robots, name):
    """theta_box forms θ = NN[:, idx]·scale + c and each state's largest excursion beyond the
    box in one pass: the same numbers as numpy's gather and max(θ − hi, lo − θ)/span, for a
    model over every entry whose box is the sampled range but for one entry cut to its middle
    half (states inside and outside), with a NaN state; the argument checks."""
    from types import SimpleNamespace

    from ctpdc.dynamics import dynamics_of
    from ctpdc.embedding import ConvexModel, Domain
    from ctpdc.scheduling import controller_spec
    robot = robots[name]
    n = robot.n
    dom = Domain.from_robot(robot)
    f = dynamics_of(robot).factors(*dom.sample(64, np.random.default_rng(4)), 6)
    N1, N2 = f.N1, f.N2
    Z = -np.stack([N1, N2], axis=1)
    ent = np.array([(m, i, j) for m in range(2) for i in range(n) for j in range(n)])
    lo, hi = Z.min(axis=0)[tuple(ent.T)], Z.max(axis=0)[tuple(ent.T)]
    j = np.argmax(hi - lo)  # one entry's box cut to the middle half of its range
    lo[j], hi[j] = np.quantile(Z[(slice(None), *ent[j])], [0.25, 0.75])
    model = ConvexModel.from_entries(n, ent, lo - 1e-9, hi + 1e-9, constants=np.zeros((2, n, n)))
    design = SimpleNamespace(P=np.eye(2 * n), alpha=0.5, gain_kind="affine", F=np.zeros((model.p + 1, n, 2 * n)),
                             model=model, domain=dom, inertia="ignore")
    sched = controller_spec(design, robot).scheduler
    NN = f.rows.copy()
    NN[5, 3] = np.nan
    theta, excess = sched.scheduled(NN)
    (idx, scale), c = model.theta_map.gather, model.c
    want = NN[:, idx] * scale + c
    np.testing.assert_array_equal(theta, want)
    ok = np.arange(len(NN)) != 5  # the model's own map (a matrix product: NaN fills the row)
    np.testing.assert_allclose(theta[ok], model.parameters(N1, N2)[ok], rtol=1e-14, atol=1e-14)
    span = model.upper - model.lower
    ref = (np.maximum(want - model.upper, model.lower - want) / span).max(axis=1)
    np.testing.assert_allclose(excess, ref, rtol=1e-15, atol=0)
    assert np.isnan(excess[5]) and np.count_nonzero(np.isnan(excess)) == 1
    inside = model.in_domain(want)
    assert np.array_equal(excess <= 0, inside) and np.count_nonzero(inside) > 16 and np.count_nonzero(~inside) > 16
    th, ex = np.empty_like(theta), np.empty(len(NN))
    with pytest.raises(ValueError, match="out of range"):
        kern.theta_box(NN, idx + NN.shape[1], scale, c, *sched.box_arrays, th, ex)
    with pytest.raises(ValueError):
        kern.theta_box(NN, idx.astype(np.float64), scale, c, *sched.box_arrays, th, ex)
    with pytest.raises(ValueError):
        kern.theta_box(NN, idx, scale, c, *sched.box_arrays, th[:-1], ex)


def test_schur_definite_lanes_are_independent():
    """schur_definite runs 8 matrices at a time: a NaN or indefinite matrix fails alone, its
    block neighbours keep their answers (checked against numpy's eigenvalues of the dense
    matrices); Jit must be upper triangular."""
    from scipy.linalg import solve_triangular
    rng = np.random.default_rng(21)
    for r in (3, 7):
        m, B = r, 21  # 2 full blocks and a tail of 5
        d = m + r
        E = rng.standard_normal((d, d))
        E = E @ E.T + d * np.eye(d)
        V = 0.4 * rng.standard_normal((B, r, d))
        V[3] += 0.5 * np.abs(E).max() * np.eye(r, d, m)  # V2 + V2ᵀ large: indefinite
        V[17, 1, 0] = np.nan
        Jit = solve_triangular(np.linalg.cholesky(E[:m, :m]), np.eye(m), lower=True).T
        ok = np.empty(B, bool)
        kern.schur_definite(Jit, E[m:, :m].copy(), E[m:, m:].copy(), V, ok)
        S = E - np.concatenate([np.concatenate([np.zeros((B, m, m)), np.swapaxes(V[:, :, :m], 1, 2)], 2),
                                np.concatenate([V[:, :, :m], V[:, :, m:] + np.swapaxes(V[:, :, m:], 1, 2)], 2)], 1)
        good = np.isfinite(S).all(axis=(1, 2))
        lmin = np.full(B, np.nan)
        lmin[good] = np.linalg.eigvalsh(S[good])[:, 0]
        assert not ok[17] and not ok[3]
        assert np.array_equal(ok[good], lmin[good] > 0) and np.count_nonzero(ok) >= B - 4
        Jit[1, 0] = 1e-300
        with pytest.raises(ValueError, match="upper triangular"):
            kern.schur_definite(Jit, E[m:, :m].copy(), E[m:, m:].copy(), V, ok)
