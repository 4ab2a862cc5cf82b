"""``ctpdc bench``: every arm at its own rate (the registry's, no silent raise), with the rate, law,
domain, certified decay, |λ|·T, RMS error (whole run and after 2 s), ∫‖τ‖² and peak/limit for both
controllers, in bench.md, bench.csv and a figure."""

from __future__ import annotations

import csv
import io
import math

import pytest

from ctpdc.bench import COLUMNS, BenchResult, BenchRow, run_bench
from ctpdc.robot.registry import get_entry

#: The columns the issue asks for (both controllers where it applies).
WANTED = ["rate_hz", "law", "domain", "certified_decay", "held_decay", "lambda_T", "rms_classical", "rms_proposed",
          "rms_tail_classical", "rms_tail_proposed", "energy_classical", "energy_proposed", "peak_ratio_classical",
          "peak_ratio_proposed"]


def test_columns_and_table_carry_rate_law_domain_decay_and_both_controllers():
    assert all(c in COLUMNS for c in WANTED)
    row = BenchRow(robot="ur5", dof=6, p=66, law="acceleration", domain="tube", rate_hz=500.0, sim_time=4.0,
                   certified=True, verified=True, certified_decay=3.19, held_decay=3.18, lambda_T=0.126,
                   rms_classical=0.02, rms_proposed=0.015, rms_tail_classical=6e-4, rms_tail_proposed=7e-5,
                   energy_classical=2.2e4, energy_proposed=2.2e4, peak_ratio_classical=0.43, peak_ratio_proposed=0.8)
    res = BenchResult(rows=[row, BenchRow(robot="failed", stage="design", reason="infeasible: ... Relax: --alpha 1")])
    md = res.markdown.splitlines()
    head = [c.strip() for c in md[0].strip("|").split(" | ")]
    cells = [c.strip() for c in md[2].strip("|").split(" | ")]
    assert len(head) == len(cells) == md[1].count("---")
    got = dict(zip(head, cells))
    assert got["rate Hz (sim s)"] == "500 (4)" and got["law"] == "acceleration" and got["domain"] == "tube"
    assert got["decay 1/s (held)"] == "3.19 (3.18)" and got["|λ|·T"] == "0.126"
    assert got["RMS e CT (t ≥ 2 s)"] == "0.02 (0.0006)" and got["RMS e PDC (t ≥ 2 s)"] == "0.015 (7e-05)"
    assert got["peak/limit CT, PDC"] == "0.43, 0.8"
    assert md[3].endswith("| design: infeasible: ... Relax: --alpha 1 |")
    rows = list(csv.DictReader(io.StringIO(res.csv())))
    assert float(rows[0]["rate_hz"]) == 500.0 and float(rows[0]["rms_tail_proposed"]) == 7e-5
    assert math.isnan(float(rows[1]["rate_hz"]))


def test_quick_bench_runs_rr_at_the_registrys_rate_and_writes_table_csv_figure(tmp_path):
    res = run_bench(tmp_path, robots=["rr"], quick=True, n_jobs=1)
    (row,) = res.rows
    assert row.stage == "done", row.reason
    assert row.rate_hz == get_entry("rr").rate == 1000.0 and row.sim_time == 4.0
    assert row.law == "torque" and row.domain == "box" and row.certified and row.verified
    assert row.lambda_T == pytest.approx(row.fastest_mode / row.rate_hz)
    for c in WANTED[3:]:
        if c != "held_decay":  # the paper's design has no rate: no held-loop check
            assert math.isfinite(getattr(row, c)), c
    assert row.rms_tail_proposed < row.rms_proposed and row.rms_tail_classical < row.rms_classical
    for name in ("bench.md", "bench.csv", "bench.png"):
        assert (tmp_path / name).stat().st_size > 0
    assert "| rr | 2 |" in (tmp_path / "bench.md").read_text()


def test_bench_with_a_mismatched_plant_simulates_it_with_the_nominal_controllers(tmp_path):
    """--mismatch / --payload change only the simulated plant: the design and its verification are the
    nominal ones, and the error no longer decays to the nominal run's (a disturbance that does not vanish
    at ē = 0, DESIGN.md §9)."""
    nominal = run_bench(tmp_path / "a", robots=["rr"], quick=True, n_jobs=1).rows[0]
    res = run_bench(tmp_path / "b", robots=["rr"], quick=True, n_jobs=1, mismatch=1.2)
    (row,) = res.rows
    assert row.stage == "done", row.reason
    assert nominal.plant == "nominal" and row.plant == "masses ×1.2" and res.settings["plant"] == "masses ×1.2"
    assert row.certified_decay == nominal.certified_decay and row.p == nominal.p   # the same design and check
    for ctrl in ("classical", "proposed"):
        assert getattr(row, f"rms_tail_{ctrl}") > 5 * getattr(nominal, f"rms_tail_{ctrl}"), ctrl
    assert "| masses ×1.2 |" in (tmp_path / "b" / "bench.md").read_text()
    assert list(csv.DictReader(io.StringIO(res.csv())))[0]["plant"] == "masses ×1.2"


@pytest.mark.parametrize("kw, what", [({"mismatch": 0.0}, "mismatch"), ({"payload": -1.0}, "payload"),
                                      ({"mismatch": float("nan")}, "mismatch")])
def test_bench_rejects_a_bad_plant_naming_the_argument(tmp_path, kw, what):
    from ctpdc.errors import InputError
    with pytest.raises(InputError, match=f"bench: {what} must be"):
        run_bench(tmp_path, robots=["rr"], quick=True, **kw)
    assert not any(tmp_path.iterdir())  # nothing written


def test_cli_bench_flags_reject_bad_values_without_a_traceback(capsys):
    from ctpdc.cli import main
    rc = main(["bench", "--robots", "rr", "--payload", "-2"])
    err = capsys.readouterr().err
    assert rc == 2 and "--payload: expected a finite number >= 0" in err and "Traceback" not in err
