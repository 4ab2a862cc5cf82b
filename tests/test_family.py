"""The affine matrix family over a box (ctpdc.embedding.family) and the types built on it:
ConvexModel (A(θ)), MassPolytope (M(φ)), and the design files written before they were merged.
Expected values are independent: vertices by itertools enumeration, weights as the product of
memberships per vertex, the file fixtures' gains and checks as computed by the code before the change."""

import itertools
import json
from pathlib import Path

import numpy as np
import pytest

from ctpdc.embedding import AffineFamily, ConvexModel, MassBall, MassModel, MassPolytope, vertex_bits
from ctpdc.embedding.family import MAX_VERTEX_PARAMETERS
from ctpdc.errors import InputError
from ctpdc.synthesis import StoredMassModel, check_design, load_design

from test_synthesis import rr_mass, rr_model

DATA = Path(__file__).parent / "data"


def random_family(rng, p, shape=(3, 3)):
    lo = rng.uniform(-2.0, 1.0, p)
    return AffineFamily(rng.normal(size=shape), rng.normal(size=(p,) + shape), lo, lo + rng.uniform(0.1, 3.0, p),
                        tuple(f"t{k}" for k in range(p)))


def brute_vertices(fam):
    """{bits: X at the vertex} by itertools enumeration: bits[k] = 1 ↔ upper_k."""
    out = {}
    for bits in itertools.product((0, 1), repeat=fam.p):
        th = np.where(np.array(bits) == 1, fam.upper, fam.lower)
        out[bits] = fam.const + sum(t * G for t, G in zip(th, fam.basis))
    return out


@pytest.mark.parametrize("p", [0, 1, 3, 5])
def test_vertices_match_itertools_enumeration(p):
    rng = np.random.default_rng([7, p])
    fam = random_family(rng, p)
    bits = vertex_bits(p)
    want = brute_vertices(fam)
    V = fam.vertices()
    assert V.shape == (2 ** p, 3, 3) and len(want) == 2 ** p
    for j in range(2 ** p):
        b = tuple(int(x) for x in bits[j])
        assert sum(bk << k for k, bk in enumerate(b)) == j  # index j = Σ bit_k 2^k
        np.testing.assert_allclose(V[j], want[b], rtol=0, atol=1e-12)


@pytest.mark.parametrize("p", [1, 2, 4, 6])
def test_weights_are_products_of_memberships_and_reproduce_theta(p):
    rng = np.random.default_rng([11, p])
    fam = random_family(rng, p)
    th = rng.uniform(fam.lower, fam.upper, (20, p))
    w = fam.weights(th)
    assert w.shape == (20, 2 ** p)
    for b in range(20):
        r = (th[b] - fam.lower) / (fam.upper - fam.lower)   # independent memberships
        for j, bits in enumerate(vertex_bits(p)):
            want = np.prod([r[k] if bits[k] else 1.0 - r[k] for k in range(p)])
            assert w[b, j] == pytest.approx(want, rel=1e-12, abs=1e-15)
        np.testing.assert_array_equal(fam.weights(th[b]), w[b])  # single θ = the batch row
    assert np.all(w >= 0) and np.allclose(w.sum(axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(w @ fam.vertex_parameters(), th, atol=1e-12)   # Σ w_j θ^j = θ
    np.testing.assert_allclose(np.tensordot(w, fam.vertices(), axes=1), fam.at(th), atol=1e-10)
    out = th + (fam.upper - fam.lower) * rng.choice([-0.7, 0.0, 0.7], (20, p))   # outside: clipped
    np.testing.assert_array_equal(fam.weights(out), fam.weights(np.clip(out, fam.lower, fam.upper)))


def test_box_memberships_excursion_and_containment():
    rng = np.random.default_rng(3)
    fam = random_family(rng, 4)
    span = fam.upper - fam.lower
    th = fam.lower + span * rng.uniform(-0.5, 1.5, (200, 4))
    mu = fam.memberships(th)
    np.testing.assert_allclose(mu[..., 1], np.clip((th - fam.lower) / span, 0, 1), rtol=0, atol=1e-15)
    np.testing.assert_allclose(mu.sum(axis=-1), 1.0, rtol=0, atol=1e-15)
    exc = fam.excursion(th)
    want = np.max(np.maximum(th - fam.upper, fam.lower - th) / span, axis=1)
    np.testing.assert_allclose(exc, want, rtol=1e-14, atol=0)
    assert np.array_equal(exc <= 0, fam.contains(th)) and np.array_equal(exc <= 0.1, fam.contains(th, 0.1))
    assert np.all(fam.excursion(fam.vertex_parameters()) == 0.0)
    c, r = fam.center_radius()
    np.testing.assert_allclose(c, 0.5 * (fam.lower + fam.upper))
    np.testing.assert_allclose(r, 0.5 * span)
    np.testing.assert_allclose(fam.center(), fam.vertices().mean(axis=0), atol=1e-12)  # the centre of the hull
    assert np.isnan(fam.excursion(np.full(4, np.nan)))
    empty = AffineFamily(np.eye(2), np.zeros((0, 2, 2)), [], [])
    assert empty.excursion(np.zeros((3, 0))).tolist() == [-np.inf] * 3


def test_family_round_trip_and_validation():
    rng = np.random.default_rng(5)
    fam = random_family(rng, 3, shape=(2, 4))
    back = AffineFamily.from_dict(json.loads(json.dumps(fam.to_dict())))
    for k in ("const", "basis", "lower", "upper"):
        np.testing.assert_array_equal(getattr(back, k), getattr(fam, k))
    assert back.names == fam.names and back.shape == (2, 4)
    with pytest.raises(InputError, match="lower < upper"):
        AffineFamily(np.eye(2), np.zeros((1, 2, 2)), [1.0], [1.0])
    with pytest.raises(InputError, match="basis has shape"):
        AffineFamily(np.eye(2), np.zeros((2, 3, 3)), [0.0, 0.0], [1.0, 1.0])
    with pytest.raises(InputError, match="names"):
        AffineFamily(np.eye(2), np.zeros((1, 2, 2)), [0.0], [1.0], ("a", "b"))
    with pytest.raises(InputError, match="malformed"):
        AffineFamily.from_dict({"const": [1.0]})
    big = AffineFamily(np.eye(2), np.zeros((MAX_VERTEX_PARAMETERS + 1, 2, 2)), np.zeros(21), np.ones(21))
    for call in (big.vertices, big.vertex_parameters, lambda: big.weights(np.zeros(21))):
        with pytest.raises(InputError, match="cube"):
            call()
    a = np.eye(2)
    AffineFamily(a, np.zeros((1, 2, 2)), [0.0], [1.0])
    a[0, 0] = 5.0  # the caller's array stays writable; the family's view is read-only
    with pytest.raises(ValueError):
        AffineFamily(np.eye(2), np.zeros((1, 2, 2)), [0.0], [1.0]).const[0, 0] = 1.0


def test_convex_model_is_its_family_plus_its_theta_map():
    model = rr_model()
    fam = model.family
    assert isinstance(fam, AffineFamily) and fam.p == model.p == 7
    np.testing.assert_array_equal(model.vertices(), fam.vertices())
    rng = np.random.default_rng(9)
    th = rng.uniform(model.lower, model.upper, (5, model.p))
    np.testing.assert_array_equal(model.A(th), fam.at(th))
    np.testing.assert_array_equal(model.weights(th), fam.weights(th))
    N1, N2 = rng.normal(size=(2, 5, 2, 2))
    z = np.array([[-(N1, N2)[m][b, i, j] for m, i, j in model.entries] for b in range(5)])  # z = −N{m}[i, j]
    np.testing.assert_array_equal(model.parameters(N1, N2), z)   # plain model: θ = z
    back = ConvexModel.from_dict(json.loads(json.dumps(model.to_dict())))
    np.testing.assert_array_equal(back.vertices(), model.vertices())


def test_mass_polytope_is_one_type_for_searched_and_stored_models():
    mm = rr_mass()
    assert StoredMassModel is MassPolytope and MassModel is MassPolytope and isinstance(mm, MassPolytope)
    assert not mm.searched and mm.r == 1 and mm.n == 2 and mm.names == ("cos q2",)
    np.testing.assert_array_equal(mm.vertices(), mm.family.vertices())
    np.testing.assert_allclose(mm.vertices(), [mm.M_const - mm.H[0], mm.M_const + mm.H[0]], atol=1e-14)
    phi = np.array([[-0.3], [0.9]])
    np.testing.assert_allclose(mm.parameters(mm.M(phi)), phi, atol=1e-12)   # least squares without a record
    pd, lam = mm.vertex_definiteness()
    assert pd and lam == pytest.approx(np.linalg.eigvalsh(mm.vertices()).min(), abs=1e-12)
    back = MassPolytope.from_dict(json.loads(json.dumps(mm.to_dict())))
    np.testing.assert_array_equal(back.vertices(), mm.vertices())
    with pytest.raises(InputError, match="search record"):
        MassPolytope(mm.M_const, mm.H, mm.lower, mm.upper, entries=np.array([[0, 0]]))
    with pytest.raises(InputError, match="lower < upper"):
        MassPolytope(mm.M_const, mm.H, [1.0], [0.0])
    assert not isinstance(mm, MassBall)


# ----------------------------------------------------------------- design files written before the change
@pytest.mark.parametrize("name", ["rr_cli", "rr_cube_stored", "rr_vertex_ball"])
def test_design_files_written_before_the_merge_load_unchanged(name, tmp_path):
    """Files saved by the code before the mass types were merged (mass_model 'polytope' with
    its native record, 'polytope' affine only, and 'ball') load, give the gains and the check
    that code computed, and save back to the same JSON."""
    want = json.loads((DATA / "expected_v1.json").read_text())[name]
    path = DATA / f"design_v1_{name}.json"
    d = load_design(path)
    assert type(d.mass_model).__name__ == {"MassModel": "MassPolytope", "StoredMassModel": "MassPolytope"}.get(
        want["mass_type"], want["mass_type"])
    np.testing.assert_allclose(d.gain(np.array(want["theta"])), want["gain"], rtol=1e-13, atol=1e-12)
    assert check_design(d)["worst"] == pytest.approx(want["worst"], rel=1e-12, abs=1e-15)
    src = json.loads(path.read_text())
    again = json.loads(d.save(tmp_path / "again.json").read_text())
    assert again["schema_version"] == src["schema_version"] == 1
    assert again["mass_model"] == src["mass_model"]
