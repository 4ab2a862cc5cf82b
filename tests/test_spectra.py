"""The Cholesky-proved maxima of verify (ctpdc._spectra) against brute-force eigvalsh."""

import numpy as np
import pytest

import ctpdc._spectra as sp


def _stack(rng, B, d, shift):
    """Symmetric (B, d, d) matrices with eigenvalues spread around ``shift``."""
    A = rng.standard_normal((B, d, d))
    return 0.5 * (A + np.swapaxes(A, 1, 2)) - shift * np.eye(d)


@pytest.mark.parametrize("d", [1, 2, 4, 6, 8, 12, 14])
def test_positive_definite_matches_eigenvalues(d):
    """Both paths (elimination across the stack, LAPACK per matrix) agree with the sign of
    λ_min from eigvalsh, on a mix of definite and indefinite matrices."""
    rng = np.random.default_rng(d)
    S = _stack(rng, 3000, d, 0.0)
    S -= np.median(np.linalg.eigvalsh(S)[:, 0]) * np.eye(d)  # about half definite
    lmin = np.linalg.eigvalsh(S)[:, 0]
    clear = np.abs(lmin) > 1e-9  # the sign is decided beyond rounding
    want = lmin > 0
    assert 0.1 < want.mean() < 0.9
    paths = [sp.positive_definite(S), sp._eliminate(S)]
    if sp._cholesky_lo is not None:  # LAPACK through numpy's gufunc (the path above 6 without C)
        with np.errstate(invalid="ignore"):
            paths.append(np.isfinite(sp._cholesky_lo(S, signature="d->d")[:, -1, -1]))
    for got in paths:
        assert got.shape == (3000,) and got.dtype == bool
        assert np.array_equal(got[clear], want[clear])


def test_positive_definite_edge_cases(monkeypatch):
    S = np.stack([np.eye(3), -np.eye(3), np.diag([1.0, 0.0, 1.0]), np.eye(3)])
    S[3, 1, 1] = np.nan
    assert sp.positive_definite(S).tolist() == [True, False, False, False]
    assert sp._eliminate(S).tolist() == [True, False, False, False]
    big = np.stack([np.eye(9), -np.eye(9), np.full((9, 9), np.inf)])
    assert sp.positive_definite(big).tolist() == [True, False, False]
    assert sp.positive_definite(np.empty((0, 4, 4))).shape == (0,)
    monkeypatch.setattr(sp, "_kernels", None)  # without ctpdc._kernels: numpy's gufunc above 6
    assert sp.positive_definite(big).tolist() == [True, False, False]
    assert sp.positive_definite(S).tolist() == [True, False, False, False]
    monkeypatch.setattr(sp, "_cholesky_lo", None)  # and a numpy without the gufunc: elimination only
    assert sp.positive_definite(big).tolist() == [True, False, False]


@pytest.mark.parametrize("cond", [1.0, 30.0])
@pytest.mark.parametrize("B", [1, 50, 3000])
def test_largest_equals_brute_force(cond, B):
    """The k largest λ_max(L (H_i + c I) Lᵀ) and their indices equal the brute force, for
    P = L Lᵀ near I and ill-conditioned, with ties (equal matrices) and a flat top (many
    states within 1e-3 of the maximum)."""
    rng = np.random.default_rng([int(cond), B])
    d = 4
    Qm = np.linalg.qr(rng.standard_normal((d, d)))[0]
    L = np.linalg.cholesky(Qm @ np.diag(np.geomspace(1.0, cond, d)) @ Qm.T)
    H = _stack(rng, B, d, 0.0)
    if B > 100:
        H[100:200] = H[0]  # ties
        H[300:1300] = H[5] - 1e-3 * rng.random((1000, 1, 1)) * np.eye(d)  # a flat top below H[5]
    for shift in (0.0, 1.0, 5.0):
        for Lk in (None, L):
            S = H + shift * np.eye(d)
            brute = np.linalg.eigvalsh(S if Lk is None else Lk @ S @ Lk.T)[:, -1]
            for k in (1, 8, 40):
                vals, idx = sp.largest(H, k, shift, Lk, first=[3, 7] if B > 7 else ())
                kk = min(k, B)
                assert vals.shape == idx.shape == (kk,)
                want = np.sort(brute)[::-1][:kk]
                tol = 1e-12 * (1 + np.abs(want).max())
                np.testing.assert_allclose(vals, want, rtol=0, atol=tol)
                np.testing.assert_allclose(brute[idx], vals, rtol=0, atol=tol)
                assert len(set(idx.tolist())) == kk


def test_largest_evaluates_few_states():
    """On well-separated values the proofs leave few exact eigenvalue computations."""
    rng = np.random.default_rng(4)
    H = _stack(rng, 2000, 4, 0.0)
    calls = []
    eig = np.linalg.eigvalsh
    try:
        np.linalg.eigvalsh = lambda S: (calls.append(len(S)), eig(S))[1]
        sp.largest(H, 8)
    finally:
        np.linalg.eigvalsh = eig
    assert sum(calls) < 300


@pytest.mark.parametrize("r", [2, 3, 6, 7])
def test_low_rank_stack_equals_dense(r):
    """H_i = H0 + U Z_i + Z_iᵀ Uᵀ held as LowRank: its matrices, its r×r Schur-complement
    Cholesky tests and the maxima of largest agree with the dense stack (and eigvalsh)."""
    rng = np.random.default_rng(100 + r)
    d, B = 2 * r, 2500
    H0 = rng.standard_normal((d, d))
    H0 = H0 + H0.T
    U = np.triu(rng.standard_normal((d, d)) + 3 * np.eye(d))[:, r:]  # like Lᵀ[:, n:]: rank r
    Z = 0.3 * rng.standard_normal((B, r, d))
    lr = sp.LowRank(H0, U, Z)
    UZ = U @ Z
    H = H0 + UZ + np.swapaxes(UZ, 1, 2)
    idx = np.arange(0, B, 7)
    np.testing.assert_allclose(lr.full(idx), H[idx], rtol=0, atol=1e-12 * np.abs(H).max())
    mu = np.linalg.eigvalsh(H)[:, -1]
    for t in np.quantile(mu, [0.0, 0.3, 0.7, 1.0]) + [-1.0, 0.0, 0.0, 1e-3]:
        C = t * np.eye(d)
        want = mu < t
        clear = np.abs(mu - t) > 1e-9
        got = [lr.below(C), lr.subset(idx).below(C), lr.below(C, idx)]
        saved, sp._kernels = sp._kernels, None  # the numpy path of the same tests
        try:
            got += [lr.below(C), lr.below(C, idx)]
        finally:
            sp._kernels = saved
        for g in got:
            ref, ok = (want, clear) if len(g) == B else (want[idx], clear[idx])
            assert np.array_equal(g[ok], ref[ok])
    Qm = np.linalg.qr(rng.standard_normal((d, d)))[0]
    L = np.linalg.cholesky(Qm @ np.diag(np.geomspace(1.0, 20.0, d)) @ Qm.T)
    for shift, Lk, k in ((0.0, None, 8), (1.5, L, 1), (0.0, L, 1)):
        S = H + shift * np.eye(d)
        brute = np.linalg.eigvalsh(S if Lk is None else Lk @ S @ Lk.T)[:, -1]
        vals, at = sp.largest(lr, k, shift, Lk)
        tol = 1e-10 * (1 + np.abs(brute).max())
        np.testing.assert_allclose(vals, np.sort(brute)[::-1][:k], rtol=0, atol=tol)
        np.testing.assert_allclose(brute[at], vals, rtol=0, atol=tol)
