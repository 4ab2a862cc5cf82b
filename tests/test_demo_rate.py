"""The demo's 1 kHz section (issue #15): the design certified at the rate with the paper's ē(0)
inside its certified set, checked independently of ctpdc, and the report rows' claims."""

import json
import math
import tomllib
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

import rr_closed_form as cf
from ctpdc.control.computed_torque import PAPER_CLASSICAL_K
from ctpdc.errors import InputError
from ctpdc.simulation.demo import (AT_RATE, BAND, CLASSICAL, NOISE_START, PAPER, first_entry,
                                   trajectory_torque_energy)

#: Issue #15's targets for the paper's RR at 1 kHz, written out here: ∫‖τ‖² at least 15 % below
#: classical CT's with and without noise; the first entry into |e| ≤ 1e-3 within 1.1× classical CT's.
ENERGY_BELOW, ENTRY_WITHIN = 0.15, 1.1

CONFIG = Path(__file__).resolve().parents[1] / "configs" / "rr_paper_1khz.toml"


def paper_desired(t):
    """q_d, v_d (K, 2) of the paper's trajectory (DESIGN.md §8), written out here."""
    q = np.c_[2 / math.pi * np.sin(t) + 2 / (3 * math.pi) * np.sin(3 * t),
              0.1 * np.sin(5 * t) - 0.3 * np.cos(6 * t + math.pi / 4)]
    v = np.c_[2 / math.pi * np.cos(t) + 2 / math.pi * np.cos(3 * t),
              0.5 * np.cos(5 * t) + 1.8 * np.sin(6 * t + math.pi / 4)]
    return q, v


def paper_acceleration(t):
    return np.c_[-2 / math.pi * np.sin(t) - 6 / math.pi * np.sin(3 * t),
                 -2.5 * np.sin(5 * t) + 10.8 * np.cos(6 * t + math.pi / 4)]


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    from ctpdc.simulation.demo import run_demo
    res = run_demo(tmp_path_factory.mktemp("demo") / "out", quick=True)
    assert res.at_rate is not None, res.report.read_text()
    return res


def test_certified_set_contains_the_papers_e0_recomputed_from_the_stored_P(demo):
    """e0ᵀPe0 ≤ level and the ellipsoid inside the error box, from the design file's P (plain json),
    the config's domain (tomllib) and the trajectory's formula: no ctpdc code in the check."""
    stored = json.loads(demo.at_rate.design_file.read_text())
    cfg = tomllib.loads(CONFIG.read_text())
    assert stored["certified"] and stored["options"]["law"] == "acceleration" and stored["options"]["rate"] == 1000.0
    P = np.array(stored["P"])
    assert np.allclose(P, P.T) and np.linalg.eigvalsh(P).min() > 0
    q0, v0 = np.array(cfg["simulate"]["q0"]), np.array(cfg["simulate"]["v0"])
    qd0, vd0 = paper_desired(np.array([0.0]))
    e0 = np.r_[qd0[0] - q0, vd0[0] - v0]
    np.testing.assert_allclose(e0, [-1, -1.2121, -2.7268, -2.2272], atol=1e-4)   # the paper's ē(0)
    np.testing.assert_allclose(stored["e0"], e0, atol=1e-12)
    # error box: q = q_d − e must stay in the domain for every q_d the run visits (dense grid of [0, t_final])
    t = np.linspace(0.0, cfg["simulate"]["t_final"], 400_001)
    qd, vd = paper_desired(t)
    dom = cfg["domain"]
    lo = np.r_[qd.max(0) - dom["q_upper"], vd.max(0) - dom["v_upper"]]
    hi = np.r_[qd.min(0) - dom["q_lower"], vd.min(0) - dom["v_lower"]]
    assert np.all(lo < 0) and np.all(hi > 0)
    reach_unit = np.sqrt(np.diag(np.linalg.inv(P)))            # reach of {ēᵀPē ≤ 1} along each axis
    level = float(np.min(np.minimum(lo ** 2, hi ** 2) / reach_unit ** 2))
    e0_level = float(e0 @ P @ e0)
    assert e0_level <= level
    assert stored["roa"]["e0_inside"] is True
    assert stored["roa"]["e0_level"] == pytest.approx(e0_level, rel=1e-9)
    # the set through e0 inside the box, by points on its boundary: ē = √lev · L⁻ᵀ u, P = L Lᵀ, ‖u‖ = 1
    L = np.linalg.cholesky(P)
    u = np.random.default_rng(0).normal(size=(4, 20_000))
    u /= np.linalg.norm(u, axis=0)
    pts = math.sqrt(e0_level) * np.linalg.solve(L.T, u)
    np.testing.assert_allclose(np.einsum("ik,ij,jk->k", pts, P, pts), e0_level, rtol=1e-12)
    assert np.all(pts >= lo[:, None]) and np.all(pts <= hi[:, None])
    # and the axis reach (the support of the ellipsoid) inside the box as well
    assert np.all(math.sqrt(e0_level) * reach_unit <= np.minimum(-lo, hi))


def test_the_runs_from_e0_stay_in_the_certified_set_and_the_domain(demo):
    from ctpdc.control import PDCComputedTorque
    from ctpdc.simulation import paper_trajectory, simulate
    from ctpdc.synthesis import load_design
    import ctpdc
    d = load_design(demo.at_rate.design_file)
    robot = ctpdc.load_robot("rr")
    lg = simulate(robot, PDCComputedTorque(robot, d), paper_trajectory(), t_final=3.0, dt=1e-3,
                  control_rate=1000.0, q0=(1.0, 1.0), v0=(4.0, 4.0))
    assert lg.V[0] == pytest.approx(d.roa["e0_level"], rel=1e-9)
    assert np.all(lg.V <= lg.V[0] * (1 + 1e-9)) and lg.V[-1] < 1e-3 * lg.V[0]
    for per in demo.at_rate.metrics.values():
        assert per[AT_RATE].out_of_domain_fraction == 0.0


def test_design_at_the_rate_and_its_verification(demo):
    r = demo.at_rate
    d = r.design
    assert d.certified and d.rate == r.rate == 1000.0 and d.options["law"] == "acceleration"
    assert r.e0_inside and d.roa["e0_level"] <= d.roa["level"]
    held = r.verification.held
    assert held is not None and held.rate == 1000.0 and held.holds and held.decay >= d.alpha
    # the disk of the certificate is classical CT's fastest mode (the paper's gain), computed here
    Kp, Kd = PAPER_CLASSICAL_K[:, :2], PAPER_CLASSICAL_K[:, 2:]
    A = np.block([[np.zeros((2, 2)), np.eye(2)], [-Kp, -Kd]])
    assert d.options["speed"] * d.rate == pytest.approx(np.abs(np.linalg.eigvals(A)).max(), rel=1e-4)
    assert r.fastest[AT_RATE] <= d.options["speed"] * d.rate
    assert r.paper_held is not None and r.paper_held.rate == 1000.0


def test_the_issue_targets_are_met_by_the_run(demo):
    """Issue #15 on the paper's RR at 1 kHz, from this run's figures: certified at the rate with the
    held loop holding and ē(0) inside, first entry into |e| ≤ 1e-3 within 1.1× classical CT's, and
    ∫‖τ‖² at least 15 % below classical CT's with and without noise."""
    r = demo.at_rate
    assert r.design.certified and r.design.rate == 1000.0 and r.e0_inside
    held = r.verification.held
    assert held.rate == 1000.0 and held.holds and held.decay >= r.design.alpha and r.held_holds
    entry = r.entry["nominal"]
    assert BAND == 1e-3 and entry[AT_RATE] <= ENTRY_WITHIN * entry[CLASSICAL]
    assert r.entry_met
    for s in ("nominal", "noise"):
        per = r.metrics[s]
        assert per[AT_RATE].torque_energy <= (1 - ENERGY_BELOW) * per[CLASSICAL].torque_energy, s
        assert r.energy_met(s)


def test_console_prints_the_rate_rows(demo, capsys, monkeypatch, tmp_path):
    """``ctpdc demo`` prints section 6's certificate and each target with its figure (the run is the
    fixture's: run_demo is replaced)."""
    import ctpdc.simulation.demo as demo_module
    from ctpdc.cli import main
    monkeypatch.setattr(demo_module, "run_demo", lambda *a, **k: demo)
    assert main(["demo", "--quick", "--out-dir", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    r = demo.at_rate
    assert f"1000 Hz design (acceleration law): certified True at 1000 Hz, α = {r.design.alpha:g} 1/s" in out
    assert f"held decay {r.verification.held.decay:.4g} 1/s (holds), ē(0) inside the certified set" in out
    assert f"first |e| <= 0.001 rad at {r.entry_ratio:.3f}x classical CT's (YES, target <= 1.1x)" in out
    for s in ("nominal", "noise"):
        assert f"{s} {100 * r.energy_change(s):+.1f} % (YES)" in out
    assert r.summary() == tuple(line for line in out.splitlines() if line in r.summary())


def test_rate_rows_claims_follow_from_the_runs(demo):
    r, text = demo.at_rate, demo.report.read_text()
    assert "## 6. The paper's RR at 1000 Hz" in text
    v = tomllib.loads(CONFIG.read_text())["domain"]["v_upper"]    # the velocity box, per joint
    box = (f"\\|v\\| ≤ {v[0]:g}" if v[0] == v[1] else f"\\|v1\\| ≤ {v[0]:g}, \\|v2\\| ≤ {v[1]:g}") + " rad/s"
    assert f"| \\|q\\| ≤ π, \\|v\\| ≤ 5 rad/s | \\|q\\| ≤ π, {box} |" in text
    held = r.verification.held
    assert f"which the held loop at 1000 Hz keeps (held decay {held.decay:.4g} 1/s)" in text
    for s, per in r.metrics.items():
        assert set(per) == {CLASSICAL, PAPER, AT_RATE}
        for label, m in per.items():
            assert f"| {s} | {label} | {m.torque_energy:.1f} |" in text
        ch = r.energy_change(s)
        assert ch == pytest.approx(per[AT_RATE].torque_energy / per[CLASSICAL].torque_energy - 1)
        verdict = "YES" if ch <= -0.15 else "NO"
        assert f"**Torque, {s}**: ∫‖τ‖²dt {per[AT_RATE].torque_energy:.1f}" in text
        assert f"{100 * ch:+.1f} % — {verdict}, at least 15 % below" in text
    verdict = "YES" if r.entry_ratio <= 1.1 else "NO"
    assert f"ratio {r.entry_ratio:.3f} — {verdict}, within 1.1×" in text
    # the noise starts after both entries, so the noisy runs enter at the same instants
    if max(r.entry["nominal"].values()) < NOISE_START:
        assert r.entry["noise"] == r.entry["nominal"]
    tails = [r.metrics["nominal"][k].max_error_tail for k in (CLASSICAL, AT_RATE)]
    assert ("Both stay in the band" in text) == all(x <= BAND for x in tails)
    # quick runs reuse section 5's 1 kHz runs of classical CT and the paper's design
    for s in ("nominal", "noise"):
        assert r.metrics[s][CLASSICAL] == demo.metrics[s]["classical CT"]
        assert r.metrics[s][PAPER] == demo.metrics[s]["proposed PDC-CT"]
    for name in ("rate_errors_1khz", "rate_energy_1khz", "rate_torques_1khz"):
        f = demo.out_dir / f"{name}.png"
        assert f in demo.figures and f.read_bytes()[:4] == b"\x89PNG" and f"]({name}.png)" in text


def test_trajectory_torque_energy_against_the_closed_form(robots):
    from ctpdc.simulation import paper_trajectory
    rate, tf = 200.0, 1.5
    t = np.arange(int(tf * rate)) / rate
    qd, vd = paper_desired(t)
    ad = paper_acceleration(t)
    tau = np.array([cf.mass_matrix(q) @ a + cf.nonlinear_effects(q, v) for q, v, a in zip(qd, vd, ad)])
    expected = float(np.sum(tau ** 2) / rate)
    assert trajectory_torque_energy(robots["rr"], paper_trajectory(), tf, rate) == pytest.approx(expected, rel=1e-12)


def test_first_entry():
    log = SimpleNamespace(t=np.arange(5.0), e=np.array([[2e-3, 0], [0, -1.5e-3], [5e-4, -1e-3], [3e-3, 0], [0, 0]]))
    assert first_entry(log) == 2.0
    assert first_entry(log, band=1e-4) == 4.0
    assert math.isnan(first_entry(SimpleNamespace(t=log.t, e=log.e + 1.0)))


def test_plot_energy(robots, tmp_path):
    from ctpdc.control import ComputedTorque
    from ctpdc.simulation import paper_trajectory, simulate
    from ctpdc.simulation.plots import plot_energy
    robot = robots["rr"]
    lg = simulate(robot, ComputedTorque.paper(robot), paper_trajectory(), t_final=0.3, q0=(1.0, 1.0), v0=(4.0, 4.0))
    f = plot_energy({"nominal": {"classical CT": lg}}, tmp_path / "e.png", reference=(lg.t, lg.t))
    assert f.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(InputError):
        plot_energy({}, tmp_path / "x.png")
    with pytest.raises(InputError, match="shape"):
        plot_energy({"nominal": {"classical CT": lg}}, tmp_path / "x.png", reference=(lg.t, lg.t[:-1]))
