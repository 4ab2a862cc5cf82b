"""The scenario layer: sampled-data rate choice, and the CLI keeping a certified design."""

import math

import numpy as np

import ctpdc
from ctpdc.cli import main
from ctpdc.scenario import HOLD_RATIO, closed_loop_speed, load_scenario, run_comparison

FAST = {"bounds.samples": 4096, "bounds.validate": 4096, "verify.samples": 1000}


def _rr_design():
    sc = load_scenario("rr", overrides=FAST)
    bounds = ctpdc.sector_bounds(sc.robot, sc.domain, samples=4096, validate=4096, n_jobs=1)
    return sc, ctpdc.design(sc.robot, domain=sc.domain, bounds=bounds, alpha=0.5, mu=200.0, e0=sc.e0)


def test_closed_loop_speed_and_auto_rate():
    sc, d = _rr_design()
    fastest = closed_loop_speed(sc, d, points=11)
    # independent recomputation at one trajectory point
    r, n = sc.robot, sc.robot.n
    qd, vd, _ = sc.trajectory.evaluate(0.0)
    dq, dv = r.nonlinear_effects_derivatives(qd, vd)
    A = np.block([[np.zeros((n, n)), np.eye(n)], [-dq, -dv]])
    B = np.vstack([np.zeros((n, n)), np.eye(n)])
    F = ctpdc.PDCComputedTorque(r, d).gain(qd, vd, qd, vd)
    D = np.block([[np.eye(n), np.zeros((n, n))], [np.zeros((n, n)), np.linalg.inv(r.mass_matrix(qd))]])
    lam0 = np.abs(np.linalg.eigvals(D @ (A + B @ F))).max()
    assert fastest >= lam0 * (1 - 1e-9)
    cmp = run_comparison(sc, d, rate="auto", t_final=0.5)
    assert fastest / cmp.control_rate <= HOLD_RATIO + 1e-12
    k = cmp.control_rate / sc.config.simulate.control_rate
    assert k == math.floor(k) and cmp.dt <= 1 / cmp.control_rate + 1e-15
    assert set(cmp.metrics) == {"classical", "proposed"} and not cmp.errors


def test_failed_design_never_replaces_a_certified_one(tmp_path, capsys):
    out = tmp_path / "d.json"
    args = ["design", "rr", "--out", str(out), "--samples", "4096", "--verify-samples", "1000", "--jobs", "1", "--quiet"]
    assert main(args) == 0
    before = out.read_bytes()
    assert main(args + ["--mu", "1e-3"]) == 1
    assert out.read_bytes() == before and ctpdc.load_design(out).certified
    failed = ctpdc.load_design(tmp_path / "d.failed.json")
    assert not failed.certified and failed.status == "infeasible"
    assert "holds a certified design" in capsys.readouterr().out
