"""The scheduling core (ctpdc.scheduling): θ from (N1, N2), the box, F(θ) batched and per
state, and the one validation of a design. Expected values are independent of the code under
test: F(θ) as a brute-force sum over the 2^p vertices with weights recomputed as products of
memberships, the affine formula written out, θ = L z + c with z read entry by entry."""

import itertools
from types import SimpleNamespace

import numpy as np
import pytest

import ctpdc
from ctpdc.control import cancelling_design
from ctpdc.control.computed_torque import ComputedTorque
from ctpdc.embedding import ConvexModel, Domain
from ctpdc.errors import InputError
from ctpdc.scheduling import ControllerSpec, GainSchedule, Scheduler, controller_spec

from test_synthesis import paper_design, rr_mass


def _lin_gain(n):
    return -np.hstack([16.0 * np.eye(n), 8.0 * np.eye(n)])


@pytest.fixture(scope="module")
def designs():
    """rr: the paper's vertex design (an LMI Design) and a vertex stand-in; ur5 and panda:
    affine stand-ins (cancelling_design), and a descriptor cube design with its mass polytope."""
    out = {"rr-paper": paper_design("vertex"),
           "rr-cube-desc": paper_design("cube", inertia="descriptor", mass_model=rr_mass())}
    rr = ctpdc.load_robot("rr")
    out["rr-vertex"] = cancelling_design(rr, Domain.from_robot(rr), ComputedTorque.paper_gain(), kind="vertex")
    for name in ("ur5", "panda"):
        r = ctpdc.load_robot(name)
        out[name] = cancelling_design(r, Domain.from_robot(r), _lin_gain(r.n), kind="affine", samples=600, seed=2)
    return out


def brute_gain(d, theta):
    """F(θ) written out: vertex Σ_bits (Π_k μ_k[bit_k]) F_{Σ bit_k 2^k}, affine F0 + Σ θ_k F_k."""
    m = d.model
    if d.gain_kind == "affine":
        return d.F[0] + sum(t * Fk for t, Fk in zip(theta, d.F[1:]))
    r = np.clip((theta - m.lower) / (m.upper - m.lower), 0.0, 1.0)
    out = np.zeros(d.F.shape[1:])
    for bits in itertools.product((0, 1), repeat=m.p):
        w = np.prod([r[k] if b else 1.0 - r[k] for k, b in enumerate(bits)])
        out += w * d.F[sum(b << k for k, b in enumerate(bits))]
    return out


@pytest.mark.parametrize("name", ["rr-paper", "rr-cube-desc", "rr-vertex", "ur5", "panda"])
def test_gains_match_the_written_out_formula(designs, name):
    d = designs[name]
    sched = Scheduler.of(d.model, d.gain_kind, d.F)
    m = d.model
    rng = np.random.default_rng([17, len(name)])
    span = m.upper - m.lower
    th = rng.uniform(m.lower - 0.3 * span, m.upper + 0.3 * span, (12, m.p))   # inside and outside
    th[0] = 0.5 * (m.lower + m.upper)
    G = sched.gains(th)
    assert G.shape == (12, m.n, 2 * m.n)
    scale = 1.0 + np.abs(d.F).max()
    for b in range(12):
        np.testing.assert_allclose(G[b], brute_gain(d, th[b]), rtol=0, atol=1e-12 * scale)
        np.testing.assert_allclose(sched.gain(th[b]), G[b], rtol=0, atol=1e-14 * scale)  # BLAS: B = 1 vs 12
    buf = np.full(12 * m.n * 2 * m.n, np.nan)
    np.testing.assert_array_equal(sched.gains(th, out=buf), G)   # into the caller's buffer
    np.testing.assert_array_equal(buf.reshape(G.shape), G)
    np.testing.assert_array_equal(sched.gains(th.reshape(3, 4, m.p)), G.reshape(3, 4, m.n, 2 * m.n))
    if hasattr(d, "gain"):   # a Design's gain is the core's
        np.testing.assert_array_equal(np.asarray(d.gain(th)), G)


@pytest.mark.parametrize("name", ["rr-paper", "rr-vertex", "ur5", "panda"])
def test_theta_from_a_factorization(designs, name):
    d = designs[name]
    m = d.model
    sched = Scheduler.of(m, d.gain_kind, d.F)
    robot = ctpdc.load_robot({"rr-paper": "rr", "rr-vertex": "rr"}.get(name, name))
    rng = np.random.default_rng(5)
    q, v, qd, vd = d.domain.sample(6, rng)
    fb = ctpdc.factorize_batch(robot, q, v, qd, vd)
    z = np.array([[-(fb.N1, fb.N2)[e[0]][b, e[1], e[2]] for e in m.entries] for b in range(6)])
    want = z @ m.L.T + m.c
    np.testing.assert_allclose(sched.theta(fb.N1, fb.N2), want, rtol=1e-14, atol=1e-12)
    NN = np.concatenate([fb.N1.reshape(6, -1), fb.N2.reshape(6, -1)], axis=1)
    np.testing.assert_array_equal(sched.theta_rows(NN), sched.theta(fb.N1, fb.N2))
    theta, exc = sched.scheduled(NN)   # the C kernel (or numpy) in one pass
    np.testing.assert_array_equal(theta, sched.theta_rows(NN))
    np.testing.assert_allclose(exc, m.family.excursion(theta), rtol=1e-15, atol=0)
    np.testing.assert_array_equal(sched.excursion(theta, out=np.empty(6), work=np.empty(2 * theta.size)),
                                  sched.excursion(theta))
    T, c = m.theta_map.dense()
    np.testing.assert_allclose(NN @ T.T + c, want, rtol=1e-14, atol=1e-12)


def test_dense_theta_map_of_a_reduced_model():
    """θ = L z + c with a dense L (a reduced parametrization): the gather does not apply."""
    rng = np.random.default_rng(8)
    n, ent = 2, np.array([(0, 0, 0), (0, 1, 1), (1, 0, 1)])
    L, c = rng.normal(size=(2, 3)), rng.normal(size=2)
    G = rng.normal(size=(2, 4, 4))
    G[:, :2] = 0.0
    A = np.zeros((4, 4))
    A[:2, 2:] = np.eye(2)
    model = ConvexModel(n=n, A_const=A, G=G, lower=np.array([-1.0, -2.0]), upper=np.array([1.0, 3.0]),
                        names=("a", "b"), entries=ent, L=L, c=c)
    assert model.theta_map.gather is None
    N1, N2 = rng.normal(size=(2, 4, n, n))
    z = np.stack([-N1[:, 0, 0], -N1[:, 1, 1], -N2[:, 0, 1]], axis=1)
    np.testing.assert_allclose(model.parameters(N1, N2), z @ L.T + c, rtol=1e-14)
    NN = np.concatenate([N1.reshape(4, -1), N2.reshape(4, -1)], axis=1)
    np.testing.assert_allclose(model.theta_map.of_rows(NN), z @ L.T + c, rtol=1e-14)


@pytest.mark.parametrize("name", ["rr-paper", "rr-vertex", "ur5"])
def test_single_state_step_equals_the_batch(designs, name):
    """StepSchedule: [r; 1 − r] by one product from rows without the damping, the gain from the
    clipped memberships; equal to the batch path at θ clipped to the box (to exp/log rounding
    for vertex gains)."""
    d = designs[name]
    m = d.model
    sched = Scheduler.of(m, d.gain_kind, d.F)
    n = m.n
    damping = np.linspace(0.1, 0.4, n)
    step = sched.step(damping)
    rng = np.random.default_rng(3)
    for _ in range(8):
        N1, N2 = rng.normal(size=(2, n, n)) * 5.0
        NN = np.concatenate([N1.ravel(), N2.ravel()])       # rows without the damping
        theta = sched.theta(N1, N2 + np.diag(damping))        # the factorization has it
        r = (theta - m.lower) / (m.upper - m.lower)
        mem = step.memberships(NN)
        np.testing.assert_allclose(mem, np.concatenate([r, 1.0 - r]), rtol=1e-12, atol=1e-12)
        F = step.gain(step.clip(mem), out=np.empty((n, 2 * n)))
        # the step clips θ to the box for both laws (as the controller does); vertex weights do not see it
        want = sched.gain(np.clip(theta, m.lower, m.upper))
        np.testing.assert_allclose(F, want, rtol=1e-12, atol=1e-11 * (1 + np.abs(d.F).max()))
        if d.gain_kind == "vertex":
            np.testing.assert_allclose(step.last_weights, m.weights(theta), rtol=1e-12, atol=1e-280)


# ----------------------------------------------------------------- the one validation
def test_controller_spec_of_designs(designs):
    d = designs["rr-cube-desc"]
    spec = controller_spec(d, ctpdc.load_robot("rr"))
    assert isinstance(spec, ControllerSpec) and spec.n == 2 and spec.p == 7
    assert spec.gain_kind == "affine" and spec.inertia == "descriptor" and spec.mass_model is d.mass_model
    assert spec.alpha == d.alpha and not spec.P.flags.writeable and not spec.F.flags.writeable
    np.testing.assert_allclose(spec.P, d.P, rtol=0, atol=1e-12 * np.abs(d.P).max())
    assert isinstance(spec.scheduler, Scheduler) and spec.scheduler.law.kind == "affine"
    s = controller_spec(designs["ur5"], ctpdc.load_robot("ur5"), caller="PDCComputedTorque", certificate=False)
    assert s.alpha is None and s.inertia == "ignore" and s.mass_model is None and s.n == 6
    assert controller_spec(designs["rr-paper"]).mass_model is None   # inertia 'ignore'


def test_controller_spec_errors(designs):
    d = designs["rr-paper"]
    rr, ur5 = ctpdc.load_robot("rr"), ctpdc.load_robot("ur5")
    base = {k: getattr(d, k) for k in ("P", "alpha", "gain_kind", "F", "model", "domain", "inertia", "mass_model")}

    def spec(**kw):
        return controller_spec(SimpleNamespace(**{**base, **kw}), rr)

    cases = [
        (lambda: controller_spec(SimpleNamespace(P=d.P), rr), "verify: design lacks"),
        (lambda: controller_spec(d, ur5), "n = 2 joints"),
        (lambda: controller_spec(d, ur5, caller="PDCComputedTorque"), "PDCComputedTorque: the design is for n = 2"),
        (lambda: spec(P=np.eye(3)), "shape"),
        (lambda: spec(P=np.full((4, 4), np.nan)), "non-finite"),
        (lambda: spec(P=d.P + np.triu(np.ones((4, 4)), 1)), "not symmetric"),
        (lambda: spec(P=-d.P), "positive definite"),
        (lambda: spec(alpha=-1.0), "alpha"),
        (lambda: spec(gain_kind="spline"), "gain_kind"),
        (lambda: spec(F=d.F[:3]), "vertex design needs F of shape"),
        (lambda: spec(F=np.full_like(d.F, np.inf)), "F has non-finite"),
        (lambda: spec(inertia="full"), "inertia"),
        (lambda: spec(inertia="descriptor", mass_model=object()), "MassPolytope or a MassBall"),
        (lambda: spec(model="rr"), "ConvexModel"),
        (lambda: spec(domain=None), "Domain"),
    ]
    for call, match in cases:
        with pytest.raises(InputError, match=match):
            call()
    bad = ConvexModel(n=2, A_const=np.zeros((4, 4)), G=np.asarray(d.model.G), lower=d.model.lower,
                      upper=d.model.upper, names=d.model.names, entries=d.model.entries, L=d.model.L, c=d.model.c)
    with pytest.raises(InputError, match=r"upper block \[0 I\]"):
        spec(model=bad)
    with pytest.raises(InputError, match="shape"):
        GainSchedule("affine", d.F, d.model.family)
