"""Sector bounds: the RR arm against its closed form (DESIGN.md §8), validation, several robots."""

import math

import numpy as np
import pytest

import ctpdc
from ctpdc import Domain, InputError, load_robot, sector_bounds

# The paper's RR arm (DESIGN.md §8): point masses at the link tips.
M1 = M2 = 2.0
A1 = A2 = 0.5
G = 9.81
C = M2 * A1 * A2  # 0.5


def rr_jacobians(q, v):
    """Closed-form ∂N/∂q, ∂N/∂v of the RR arm (from n1, n2 in DESIGN.md §8); q, v (2,)."""
    q1, q2 = q
    v1, v2 = v
    s2, c2 = math.sin(q2), math.cos(q2)
    s1, s12 = math.sin(q1), math.sin(q1 + q2)
    dq = np.array([[-(M1 + M2) * G * A1 * s1 - M2 * G * A2 * s12,
                    -C * (2 * v1 * v2 + v2 ** 2) * c2 - M2 * G * A2 * s12],
                   [-M2 * G * A2 * s12, C * v1 ** 2 * c2 - M2 * G * A2 * s12]])
    dv = np.array([[-2 * C * v2 * s2, -C * (2 * v1 + 2 * v2) * s2],
                   [2 * C * v1 * s2, 0.0]])
    return dq, dv


# Analytic ranges of z = −entry over q ∈ [−π, π]², v ∈ [−5, 5]² (symmetric, ±value):
#  z1 = (m1+m2) g a1 sin q1 + m2 g a2 sin(q1+q2): both sines reach 1 together (q2 = 0)
#  z2 = C (2 v1 v2 + v2²) cos q2 + m2 g a2 sin(q1+q2): v2(2v1+v2) ∈ [−25, 75], cos q2 = ±1, q1 free
#  z3 = 2 C v2 sin q2;  z4 = 2 C (v1 + v2) sin q2;  z5 = m2 g a2 sin(q1+q2)
#  z6 = −C v1² cos q2 + m2 g a2 sin(q1+q2);  z7 = −2 C v1 sin q2
VMAX = 5.0
RR_EXPECTED = {
    "-N1[0,0]": (M1 + M2) * G * A1 + M2 * G * A2,                    # 29.43
    "-N1[0,1]": C * max(3 * VMAX ** 2, VMAX ** 2) + M2 * G * A2,      # 47.31
    "-N2[0,0]": 2 * C * VMAX,                                         # 5
    "-N2[0,1]": 2 * C * 2 * VMAX,                                     # 10
    "-N1[1,0]": M2 * G * A2,                                          # 9.81
    "-N1[1,1]": C * VMAX ** 2 + M2 * G * A2,                          # 22.31
    "-N2[1,0]": 2 * C * VMAX,                                         # 5
}


@pytest.fixture(scope="module")
def rr():
    return load_robot("rr")


@pytest.fixture(scope="module")
def rr_bounds(rr):
    return sector_bounds(rr, Domain.from_robot(rr), samples=100_000, validate=100_000, seed=0, n_jobs=1)


def test_rr_closed_form_matches_pinocchio(rr):
    rng = np.random.default_rng(3)
    for _ in range(20):
        q = rng.uniform(-np.pi, np.pi, 2)
        v = rng.uniform(-5, 5, 2)
        dq, dv = rr.nonlinear_effects_derivatives(q, v)
        edq, edv = rr_jacobians(q, v)
        np.testing.assert_allclose(dq, edq, atol=1e-10)
        np.testing.assert_allclose(dv, edv, atol=1e-10)


def test_rr_paper_domain_entries_and_constant(rr_bounds):
    b = rr_bounds
    assert b.p == 7
    assert set(b.names) == set(RR_EXPECTED)
    assert b.const_entries.tolist() == [[1, 1, 1]]        # N2(2,2) in the paper's 1-based terms
    assert abs(b.const_values[0]) < 1e-12
    assert b.convex_model().vertices().shape == (128, 4, 4)


def test_rr_bounds_within_0p1_percent_of_analytic(rr_bounds):
    b = rr_bounds
    for k, nm in enumerate(b.names):
        exp = RR_EXPECTED[nm]
        assert b.refined_lower[k] == pytest.approx(-exp, rel=1e-3), nm
        assert b.refined_upper[k] == pytest.approx(exp, rel=1e-3), nm
        # refined values are attained values: never beyond the true range (up to round-off)
        assert -exp - 1e-9 <= b.refined_lower[k] and b.refined_upper[k] <= exp + 1e-9, nm


def test_rr_validation_no_held_out_sample_outside(rr_bounds):
    b = rr_bounds
    assert b.validate == 100_000
    assert b.validation_outside == 0
    assert b.validation_outside_refined == 0


def test_rr_bounds_are_proven_and_tight(rr_bounds):
    """RR (2 joints): a proof, no margin; the enclosure contains the analytic range and is at most
    proof_tol (1e-3) of the span wider than it."""
    b = rr_bounds
    assert b.kind == "proven" and b.proven and b.margin == 0.0, b.proof
    assert "branch and bound" in b.proof
    for k, nm in enumerate(b.names):
        exp = RR_EXPECTED[nm]
        assert b.lower[k] <= -exp and b.upper[k] >= exp, nm
        assert b.upper[k] - exp <= 1.1e-3 * 2 * exp and -exp - b.lower[k] <= 1.1e-3 * 2 * exp, nm
    assert b.const_max_deviation < 1e-9


def test_searched_margin_follows_the_adversarial_pass(rr):
    """prove=False: margin = max(floor, k × the largest adversarial excess), applied to the reached range."""
    b = sector_bounds(rr, Domain.from_robot(rr), samples=4096, validate=4096, n_jobs=1, prove=False,
                      margin=0.004, margin_factor=3.0)
    assert b.kind == "searched" and "prove=False" in b.proof
    assert b.adversarial_excess.shape == (b.p,) and np.all(b.adversarial_excess >= 0)
    assert b.margin == pytest.approx(max(0.004, 3.0 * b.largest_excess))
    span = b.refined_upper - b.refined_lower
    np.testing.assert_allclose(b.lower, b.refined_lower - b.margin * span, rtol=0, atol=1e-12)
    np.testing.assert_allclose(b.upper, b.refined_upper + b.margin * span, rtol=0, atol=1e-12)
    assert b.margin_floor == 0.004 and b.margin_factor == 3.0 and b.adversarial_starts == 3
    # the reached range is attained: never beyond the analytic one
    for k, nm in enumerate(b.names):
        assert -RR_EXPECTED[nm] - 1e-9 <= b.refined_lower[k] and b.refined_upper[k] <= RR_EXPECTED[nm] + 1e-9
    again = SectorBounds_from(b)
    assert again.kind == "searched" and again.margin == b.margin
    np.testing.assert_array_equal(again.adversarial_excess, b.adversarial_excess)


def SectorBounds_from(b):
    from ctpdc.embedding import SectorBounds
    return SectorBounds.from_dict(b.to_dict())


def test_rr_closed_form_jacobians_inside_bounds(rr_bounds):
    """Independent of Pinocchio: closed-form entries at random states lie within the bounds."""
    b = rr_bounds
    rng = np.random.default_rng(11)
    for _ in range(2000):
        dq, dv = rr_jacobians(rng.uniform(-np.pi, np.pi, 2), rng.uniform(-5, 5, 2))
        z = -np.stack([dq, dv])[b.entries[:, 0], b.entries[:, 1], b.entries[:, 2]]
        assert np.all(z >= b.lower) and np.all(z <= b.upper)


def test_refinement_widens_sampled_bounds(rr):
    """Sampling alone underestimates z2 = −N1[0,1] (its max sits on the velocity box's corner)."""
    b = sector_bounds(rr, Domain.from_robot(rr), samples=4096, validate=0, n_jobs=1, prove=False)
    k = b.names.index("-N1[0,1]")
    exp = RR_EXPECTED["-N1[0,1]"]
    assert b.sampled_upper[k] < exp * (1 - 1e-3)
    assert b.refined_upper[k] == pytest.approx(exp, rel=1e-6)
    assert b.widening_max > 0 and b.widening_median >= 0
    nr = sector_bounds(rr, Domain.from_robot(rr), samples=4096, validate=0, refine=False, n_jobs=1)
    np.testing.assert_array_equal(nr.refined_upper, nr.sampled_upper)
    assert nr.widening_max == 0


@pytest.mark.parametrize("name", ["rr", "double_pendulum", "finger_edu"])
def test_factorizations_lie_within_bounds(name):
    """−N1, −N2 from ctpdc.factorize at random pairs of the domain (incl. damping) are inside."""
    robot = load_robot(name)
    dom = Domain.from_robot(robot)
    b = sector_bounds(robot, dom, samples=8192, validate=8192, n_jobs=1)
    assert b.validation_outside == 0
    rng = np.random.default_rng(5)
    q, v, qd, vd = dom.sample(30, rng)
    for i in range(30):
        f = ctpdc.factorize(robot, q[i], v[i], qd[i], vd[i])
        Z = -np.stack([f.N1, f.N2])
        z = Z[b.entries[:, 0], b.entries[:, 1], b.entries[:, 2]]
        assert np.all(z >= b.lower) and np.all(z <= b.upper)
        if len(b.const_entries):
            zc = Z[b.const_entries[:, 0], b.const_entries[:, 1], b.const_entries[:, 2]]
            np.testing.assert_allclose(zc, b.const_values, atol=1e-8)


def test_damping_enters_n2_diagonal():
    robot = load_robot("double_pendulum")
    assert np.all(robot.damping > 0)
    b = sector_bounds(robot, Domain.from_robot(robot), samples=4096, validate=0, n_jobs=1)
    # the double pendulum's ∂N/∂v has the damping on its diagonal, so −N2[1,1] = −damping[1] const
    # when nothing else moves it: check it against the derivative call (which adds damping)
    _, dv = robot.nonlinear_effects_derivatives(np.zeros(2), np.zeros(2))
    for (m, i, j), val in zip(b.const_entries, b.const_values):
        assert m == 1 and val == pytest.approx(-dv[i, j], abs=1e-9)
        assert val == pytest.approx(-robot.damping[i], abs=1e-9)


def test_tube_bounds_inside_box_bounds(rr):
    box = Domain.from_robot(rr)
    t = np.linspace(0, 10, 500)
    qd = np.stack([(2 / np.pi) * np.sin(t) + (2 / (3 * np.pi)) * np.sin(3 * t),
                   0.1 * np.sin(5 * t) - 0.3 * np.cos(6 * t + np.pi / 4)], 1)
    vd = np.gradient(qd, t, axis=0)
    tube = box.tube(qd, vd, 0.3, 1.0)
    bt = sector_bounds(rr, tube, samples=8192, validate=8192, n_jobs=1, margin=0.0)
    bb = sector_bounds(rr, box, samples=8192, validate=0, n_jobs=1, margin=0.0)
    assert bt.validation_outside == 0
    assert bt.proven and bb.proven
    for k, nm in enumerate(bt.names):
        kb = bb.names.index(nm)
        # both are enclosures at most proof_tol (1e-3) x span above attained values: the tube's reached
        # range lies in the box's, its enclosure in the box's up to that tolerance
        tol = 1e-3 * (bb.upper[kb] - bb.lower[kb]) + 1e-9
        assert bt.refined_lower[k] >= bb.lower[kb] and bt.refined_upper[k] <= bb.upper[kb]
        assert bt.lower[k] >= bb.lower[kb] - tol and bt.upper[k] <= bb.upper[kb] + tol
    assert np.sum(bt.upper - bt.lower) < 0.8 * np.sum(bb.upper - bb.lower)
    # states of the tube: Jacobian entries inside the tube's bounds
    rng = np.random.default_rng(2)
    q, v, _, _ = tube.sample(500, rng)
    for i in range(500):
        dq, dv = rr_jacobians(q[i], v[i])
        z = -np.stack([dq, dv])[bt.entries[:, 0], bt.entries[:, 1], bt.entries[:, 2]]
        assert np.all(z >= bt.lower - 1e-9) and np.all(z <= bt.upper + 1e-9)


def test_same_seed_same_bounds_other_seed_differs(rr):
    dom = Domain.from_robot(rr)
    a = sector_bounds(rr, dom, samples=3000, validate=0, refine=False, n_jobs=1, seed=4)
    b = sector_bounds(rr, dom, samples=3000, validate=0, refine=False, n_jobs=1, seed=4)
    c = sector_bounds(rr, dom, samples=3000, validate=0, refine=False, n_jobs=1, seed=5)
    np.testing.assert_array_equal(a.sampled_upper, b.sampled_upper)
    assert np.any(a.sampled_upper != c.sampled_upper)


def test_input_errors(rr):
    dom = Domain.from_robot(rr)
    for kw in ({"samples": 0}, {"samples": 1.5}, {"margin": -0.1}, {"validate": -1}, {"seed": -2},
               {"const_tol": float("nan")}):
        with pytest.raises(InputError):
            sector_bounds(rr, dom, **kw)
    with pytest.raises(InputError, match="joints"):
        sector_bounds(rr, Domain(np.zeros(3) - 1, np.ones(3), -np.ones(3), np.ones(3)))
    with pytest.raises(InputError, match="Domain"):
        sector_bounds(rr, "box")


def test_table_one_paper_column(rr_bounds):
    from ctpdc.embedding import table_one
    t = table_one(rr_bounds, paper=True)
    rows = {r["variable"]: r for r in t.rows}
    assert [r["variable"] for r in t.rows] == [f"z{k}" for k in range(1, 8)]
    assert rows["z2"]["entry"] == "-N1[0,1]" and rows["z6"]["entry"] == "-N1[1,1]"
    # the paper excludes reached values exactly for z2 (lower side −47.31 < −23.65) and z6 (22.31 > 19.92)
    excl = {v for v, r in rows.items() if r["paper_excludes_reached"]}
    assert excl == {"z2", "z6"}
    assert rows["z1"]["paper_width_ratio"] == pytest.approx(2 * 59.6034 / (2 * 29.43), rel=1e-3)
    assert rows["z5"]["paper_width_ratio"] == pytest.approx(2 * 19.9195 / (2 * 9.81), rel=1e-3)
    assert "z2, z6" in t.text and "-47.3100" in t.text
    import json
    d = json.loads(t.to_json())
    assert d["rows"][1]["paper_lower"] == -23.6525
    with pytest.raises(InputError):
        table_one(sector_bounds(load_robot("finger_edu"), Domain.from_robot(load_robot("finger_edu")),
                                samples=512, validate=0, refine=False, n_jobs=1), paper=True)
    plain = table_one(rr_bounds)
    assert len(plain.rows) == 7 and "paper" not in plain.text.split("\n")[1]


def test_table_one_write(rr_bounds, tmp_path):
    import json
    from ctpdc.embedding import table_one
    t = table_one(rr_bounds, paper=True)
    t.write(tmp_path / "t.json")
    t.write(tmp_path / "t.txt")
    assert json.loads((tmp_path / "t.json").read_text())["rows"][0]["variable"] == "z1"
    assert (tmp_path / "t.txt").read_text().startswith("Table I")


def test_progress_flag_quiet_off_terminal(rr):
    b = sector_bounds(rr, Domain.from_robot(rr), samples=1024, validate=1024, n_jobs=1, progress=True)
    assert b.p == 7


@pytest.mark.slow
def test_independent_multistart_finds_nothing_beyond_default_bounds():
    """Issue 16: an independent multistart (5 random starts per bound, scipy L-BFGS-B with its own finite
    differences, over the full limits; tests/independent_search.py) finds no entry beyond the default
    searched bounds of so100 (5 joints; Panda, UR5, xArm7: ``python benchmarks/bounds.py --independent``)."""
    from independent_search import beyond
    robot = load_robot("so100")
    b = sector_bounds(robot, Domain.from_robot(robot), samples=20_000, validate=20_000, seed=0)
    assert b.kind == "searched" and "joints" in b.proof
    assert b.margin == pytest.approx(max(0.01, 2.0 * b.largest_excess))
    worst, where, count, runs = beyond(robot, b, starts=5, maxiter=60)
    assert runs == 2 * 5 * b.p
    assert count == 0 and worst <= 0, (worst, where)


def test_proof_encloses_a_known_expansion():
    """The branch and bound on an expansion with a closed-form range (independent of any robot):
    f(u, t) = 3 cos u sin u + 2 t² cos 2u − t over u ∈ [−1, 2] (trig), t ∈ [−1, 1]."""
    from ctpdc.embedding.proof import Expansion, enclose
    C = np.zeros((1, 5, 3))
    C[0, 4, 0] = 1.5           # 3 cos u sin u = 1.5 sin 2u
    C[0, 3, 2] = 2.0           # 2 t² cos 2u
    C[0, 0, 1] = -1.0          # −t
    exp = Expansion(("trig", "poly"), np.array([0.0, 0.0]), np.array([1.0, 1.0]), C, np.zeros(1), np.zeros(1))
    lo, hi = np.array([-1.0, -1.0]), np.array([2.0, 1.0])
    u, t = np.meshgrid(np.linspace(-1, 2, 601), np.linspace(-1, 1, 401), indexing="ij")
    f = 1.5 * np.sin(2 * u) + 2 * t ** 2 * np.cos(2 * u) - t
    np.testing.assert_allclose(exp.values(np.c_[u.ravel()[::97], t.ravel()[::97]])[:, 0], f.ravel()[::97], atol=1e-12)
    tol = 1e-4 * (f.max() - f.min())
    enc = enclose(exp, [0], lo, hi, attained_min=[0.0], attained_max=[0.0], tol=[tol])
    assert enc.complete
    assert enc.lower[0] <= f.min() and enc.upper[0] >= f.max()
    assert enc.upper[0] - f.max() <= 2 * tol and f.min() - enc.lower[0] <= 2 * tol


def test_proof_refused_beyond_three_joints():
    from ctpdc.embedding.proof import proof_obstacle
    assert proof_obstacle(load_robot("rr")) is None
    assert "7 joints" in proof_obstacle(load_robot("panda"))
    robot = load_robot("so100")
    with pytest.raises(InputError, match="cannot be proven"):
        sector_bounds(robot, Domain.from_robot(robot), samples=512, validate=0, refine=False, prove=True)


def test_rr_mass_model_proven_contains_closed_form():
    """The RR mass polytope is proven: its one parameter (an entry of M depending on cos q2 only,
    DESIGN.md §8) has the closed-form range over q2 ∈ [−π, π] inside its bounds, within 1e-3 of span."""
    from ctpdc.embedding import MassPolytope, mass_model
    rr = load_robot("rr")
    mm = mass_model(rr, Domain.from_robot(rr), samples=2048, validate=2048)
    assert mm.kind == "proven" and mm.margin == 0.0 and mm.r == 1
    base, amp = {"M[0,0]": ((M1 + M2) * A1 ** 2 + M2 * A2 ** 2, 2 * C), "M[0,1]": (M2 * A2 ** 2, C)}[mm.names[0]]
    lo_true, hi_true = base - amp, base + amp
    assert mm.lower[0] <= lo_true and mm.upper[0] >= hi_true
    assert mm.upper[0] - hi_true <= 1.1e-3 * (hi_true - lo_true) and lo_true - mm.lower[0] <= 1.1e-3 * (hi_true - lo_true)
    assert MassPolytope.from_dict(mm.to_dict()).kind == "proven"
