"""A failed or weak design says what to relax, in the API's, a config's and the command line's
terms (issue #15): an infeasible design at a rate (lower α, a higher rate, a tube), a weak
certified one (α far below classical CT's decay), and an initial error outside the certified
level set (roa, a smaller e0, a wider domain); never an empty list."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import ctpdc
from ctpdc.cli import main
from ctpdc.config import parse_config
from ctpdc.scenario import WEAK_FRACTION, classical_decay, design_advice, load_scenario, run_design

#: The paper's RR arm with the acceleration law at a rate, few bound samples (fast).
RR_AT_RATE = '''schema = 1
[robot]
name = "rr"
[bounds]
samples = 2000
validate = 2000
[design]
law = "acceleration"
alpha = {alpha}
rate = {rate}
diagnose = false
[simulate]
initial_error = 0.01
'''


def _scenario(tmp_path, **values):
    path = tmp_path / "rr_rate.toml"
    path.write_text(RR_AT_RATE.format(**values))
    return load_scenario(config=str(path)), path


def test_classical_decay_is_the_slowest_pole_of_classical_ct(robots):
    # classical_controller: poles −6 ± 6i, −3 ± 3i alternating (the paper's gain for RR: −6 ± 6i, −3 ± 3i)
    assert classical_decay(robots["ur5"]) == pytest.approx(3.0)
    assert classical_decay(robots["rr"]) == pytest.approx(3.0, rel=1e-3)


def test_infeasible_design_at_a_rate_says_lower_alpha_a_rate_and_a_tube(tmp_path):
    """α = 3 1/s with the disk |λ| < 0.3 · 10 Hz = 3 1/s: no mode can decay at 3 and stay in the disk."""
    sc, _ = _scenario(tmp_path, alpha=3.0, rate=10.0)
    _, d = run_design(sc)
    assert not d.certified and d.status == "infeasible"
    relax = {style: d.message_in(style).split("Relax: ", 1)[1] for style in ("api", "toml", "cli")}
    assert all(relax.values())  # never an empty list
    assert "alpha=3.0" in relax["api"] and "rate=10.0" in relax["api"] and ".tube(" in relax["api"]
    assert "[design] alpha = 3.0" in relax["toml"] and "[design] rate = 10.0" in relax["toml"]
    assert "--alpha 3.0" in relax["cli"] and "--rate 10.0" in relax["cli"] and "--speed 0.3" in relax["cli"]
    assert '[domain] kind = "tube" with e_max, edot_max' in relax["cli"]
    assert design_advice(sc, d) is None  # an uncertified design's advice is its message


def test_weak_design_says_a_larger_alpha_and_a_tube_in_each_syntax(tmp_path):
    sc, _ = _scenario(tmp_path, alpha=0.5, rate=1000.0)
    _, d = run_design(sc)
    assert d.certified and d.alpha < WEAK_FRACTION * classical_decay(sc.robot)
    a = design_advice(sc, d)
    cli, toml, api = a.render("cli"), a.render("toml"), a.render("api")
    assert cli.startswith("weak: certified decay α = 0.5 1/s")
    assert "--alpha 0.5" in cli and "--objective max_alpha" in cli and '[domain] kind = "tube"' in cli
    assert "[design] alpha = 0.5" in toml and '[design] objective = "max_alpha"' in toml
    assert "alpha=0.5" in api and "objective='max_alpha'" in api and ".tube(" in api
    assert "--law acceleration" not in cli  # it has the acceleration law already


def test_weak_torque_law_design_suggests_the_acceleration_law_at_the_registrys_rate(tmp_path):
    """The same advice for the paper's law names the law and the robot's rate (RR: 1 kHz)."""
    sc, _ = _scenario(tmp_path, alpha=0.5, rate=1000.0)
    _, d = run_design(sc)
    torque = dataclasses.replace(d, options={**d.options, "law": "torque"})
    cli = design_advice(sc, torque).render("cli")
    assert "--law acceleration" in cli and "--rate 1000.0" in cli


def test_initial_error_outside_the_level_set_says_roa_a_smaller_e0_or_a_wider_tube(tmp_path):
    sc, _ = _scenario(tmp_path, alpha=3.0, rate=1000.0)
    _, d = run_design(sc)
    assert d.certified
    n = sc.robot.n
    reach = np.sqrt(d.roa["level"] / np.diag(d.P))  # e along axis i is inside iff |e_i| <= reach_i
    inside, outside = np.zeros(2 * n), np.zeros(2 * n)
    inside[0], outside[0] = 0.5 * reach[0], 2.0 * reach[0]
    assert design_advice(sc, d, inside) is None
    cli = design_advice(sc, d, outside).render("cli")
    assert cli.startswith("e0 outside the certified level set")
    assert "[design] roa = true" in cli and "[simulate] q0, v0" in cli and '[domain] kind = "tube"' in cli


def test_cli_design_prints_the_domain_the_rate_and_the_weak_advice(capsys, tmp_path):
    _, path = _scenario(tmp_path, alpha=0.5, rate=1000.0)
    rc = main(["design", "--config", str(path), "--no-verify", "--quiet", "--out", str(tmp_path / "d.json")])
    out = capsys.readouterr().out
    assert rc == 0
    assert "the entries of M(q)^-1 N1, M(q)^-1 N2" in out
    assert "domain: box: q, q_d and v, v_d anywhere in the limits" in out and "rate 1000 Hz" in out
    assert "weak: certified decay α = 0.5 1/s" in out and "--objective max_alpha" in out


def test_config_tube_is_named_in_the_design_output(capsys, tmp_path):
    text = RR_AT_RATE.format(alpha=0.5, rate=1000.0) + "[domain]\nkind = \"tube\"\ne_max = 0.2\nedot_max = 1.0\n"
    path = tmp_path / "tube.toml"
    path.write_text(text)
    assert parse_config(text).domain.kind == "tube"
    rc = main(["design", "--config", str(path), "--no-verify", "--quiet", "--out", str(tmp_path / "d.json")])
    out = capsys.readouterr().out
    assert rc == 0 and "domain: tube around the trajectory: |e| <= 0.2 rad or m, |ė| <= 1 rad/s or m/s" in out
    assert '[domain] kind = "tube"' not in out.split("weak:", 1)[1]  # it has a tube already


def test_infeasible_design_on_a_tube_suggests_a_narrower_tube_not_a_tube(robots):
    """A design whose domain is a tube already is told to narrow it (the box advice would be 'a tube')."""
    from ctpdc.embedding import Domain
    rr = robots["rr"]
    t = np.linspace(0.0, 2 * np.pi, 200)
    qd = np.stack([0.5 * np.sin(t), 0.5 * np.cos(t)], 1)
    dom = Domain.from_robot(rr).tube(qd, np.gradient(qd, t, axis=0), 0.1, 0.5, a=np.zeros_like(qd))
    d = ctpdc.design(rr, domain=dom, law="acceleration", rate=10.0, alpha=3.0, samples=2000, quiet=True)
    assert not d.certified and d.status == "infeasible"
    relax = {style: d.message_in(style).split("Relax: ", 1)[1] for style in ("api", "cli")}
    assert "a narrower tube (smaller e_max, edot_max in Domain.tube)" in relax["api"] and ".tube(q_d" not in relax["api"]
    assert "[domain] e_max, edot_max smaller" in relax["cli"] and 'kind = "tube"' not in relax["cli"]


def test_cli_simulate_says_once_that_e0_is_outside_and_what_would_cover_it(capsys, tmp_path):
    _, path = _scenario(tmp_path, alpha=3.0, rate=1000.0)
    out_file = tmp_path / "d.json"
    assert main(["design", "--config", str(path), "--no-verify", "--quiet", "--out", str(out_file)]) == 0
    capsys.readouterr()
    rc = main(["simulate", str(out_file), "--config", str(path), "--quiet", "--t-final", "0.05",
               "--initial-error", "0.3", "--out-dir", str(tmp_path / "sim")])
    line = next(x for x in capsys.readouterr().out.splitlines() if x.startswith("region of attraction"))
    assert rc == 0
    assert line.count("outside the certified level set") == 1 and "[design] roa = true" in line
