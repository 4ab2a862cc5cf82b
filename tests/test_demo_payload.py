"""The demo's section 7 (issue #18): the RR with masses ±20 % under a design with inertia_error = 0.2.

Checked against values recomputed here from the runs' logs (not from the section's own numbers):
the RMS error from 4 s, the YES/NO of the issue's target, the entry into {ēᵀPē ≤ V∞} and the
measured |e_i| after it against the certified bound √(V∞ (P⁻¹)_ii).
"""

import math

import numpy as np
import pytest

from ctpdc.simulation.demo import (MISMATCH_CT, MISMATCH_PDC, NOISE_START, mismatch_report, mismatch_run,
                                   run_mismatch)


@pytest.fixture(scope="module")
def section():
    res = run_mismatch(quick=True, t_final=6.0)
    return res, mismatch_report(res)


def _rms_from(log, t0):
    e = log.e[log.t >= t0]
    return math.sqrt(float(np.mean(np.sum(e ** 2, axis=1))))


def test_the_design_certifies_a_bound_and_the_runs_start_inside_its_set(section):
    res, text = section
    d, ub = res.design, res.design.ultimate
    assert d.certified and ub is not None and ub.covered
    P = np.asarray(d.P, float)
    # the bound is the ellipsoid {ēᵀPē ≤ V∞}'s extent along e_i: √(V∞ (P⁻¹)_ii)
    np.testing.assert_allclose(res.bound, np.sqrt(ub.level * np.diag(np.linalg.inv(P))[:2]), rtol=1e-9)
    assert float(res.e0 @ P @ res.e0) <= float(d.roa["level"])
    np.testing.assert_allclose(res.e0_level, float(res.e0 @ P @ res.e0), rtol=1e-12)
    assert f"{ub.text()}" in text


def test_the_targets_follow_from_the_runs(section):
    res, text = section
    P, level = np.asarray(res.design.P, float), res.design.ultimate.level
    for s in (0.8, 1.2):
        logs = res.logs[s]
        ours, ct = _rms_from(logs[MISMATCH_PDC], NOISE_START), _rms_from(logs[MISMATCH_CT], NOISE_START)
        assert res.runs[s][MISMATCH_PDC].metrics.rms_error_after == pytest.approx(ours, rel=1e-12)
        assert res.runs[s][MISMATCH_CT].metrics.rms_error_after == pytest.approx(ct, rel=1e-12)
        assert res.no_worse(s) == (ours <= ct)
        word = "YES" if ours <= ct else "NO"
        assert f"**masses ×{s:g}**: RMS ‖e‖ from {NOISE_START:g} s no worse than classical CT — {word} " \
               f"({ours:.3e} vs {ct:.3e} rad" in text
        # entry and the measured error after it, recomputed from the log
        lg = logs[MISMATCH_PDC]
        eb = np.c_[lg.e, lg.edot]
        V = np.array([x @ P @ x for x in eb])
        k = int(np.flatnonzero(V <= level)[0])
        assert res.runs[s][MISMATCH_PDC].entry == lg.t[k]
        worst = np.abs(lg.e[k:]).max(axis=0)
        assert res.inside(s) == bool(np.all(worst <= res.bound))
        assert f"inside the certified bound — {'YES' if res.inside(s) else 'NO'}" in text
        # the claims on this run: no worse than classical CT, inside the bound once entered
        assert ours <= ct and res.inside(s) and res.runs[s][MISMATCH_PDC].stays


def test_mismatch_run_on_a_made_up_log():
    from types import SimpleNamespace as NS

    t = np.arange(6) * 1.0
    e = np.array([[2.0, 0.0], [1.0, 0.0], [0.5, 0.0], [0.2, 0.0], [0.6, 0.0], [0.1, 0.0]])
    log = NS(t=t, e=e, edot=np.zeros_like(e), tau=np.ones((6, 2)), control_rate=1.0,
             out_of_domain=np.zeros(6, bool))
    run = mismatch_run(log, np.eye(4), 0.3)     # V = e_1²: first ≤ 0.3 at t = 2 (0.25), left at t = 4 (0.36)
    assert run.entry == 2.0 and run.max_after_entry == (0.6, 0.0) and not run.stays
    never = mismatch_run(log, np.eye(4), 1e-3)
    assert math.isnan(never.entry) and not never.stays


def test_plot_joint_errors_writes_a_png_and_checks_the_bound(section, tmp_path):
    from ctpdc.errors import InputError
    from ctpdc.simulation.plots import plot_joint_errors

    res, _ = section
    logs = {MISMATCH_PDC: res.logs[0.8][MISMATCH_PDC]}
    f = plot_joint_errors(logs, tmp_path / "b.png", res.bound)
    assert f.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(InputError, match="bound"):
        plot_joint_errors(logs, tmp_path / "c.png", [0.1])
