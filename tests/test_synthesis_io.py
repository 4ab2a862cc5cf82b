"""Design files (versioned JSON, atomic, validated) and the whole pipeline from a robot."""

import json

import numpy as np
import pytest

import ctpdc
from ctpdc.errors import DesignFileError
from ctpdc.synthesis import check_design, load_design

from test_synthesis import paper_design, rr_e0, rr_mass


@pytest.fixture(scope="module")
def designs():
    return {"vertex": paper_design("vertex"),
            "cube-desc": paper_design("cube", inertia="descriptor", mass_model=rr_mass()),
            "vertex-desc-full": paper_design("vertex", inertia="descriptor", mass_model=rr_mass(),
                                             descriptor_form="full")}


@pytest.mark.parametrize("which", ["vertex", "cube-desc", "vertex-desc-full"])
def test_round_trip(designs, which, tmp_path, rng):
    d = designs[which]
    path = d.save(tmp_path / "d.json")
    e = load_design(path)
    for f in ("formulation", "inertia", "status", "certified", "message", "alpha", "mu", "gain_kind", "solver"):
        assert getattr(e, f) == getattr(d, f), f
    for f in ("X", "P", "F", "e0"):
        np.testing.assert_array_equal(getattr(e, f), getattr(d, f))
    assert set(e.multipliers) == set(d.multipliers)
    th = rng.uniform(d.model.lower, d.model.upper, (10, d.model.p))
    np.testing.assert_array_equal(e.gain(th), d.gain(th))
    np.testing.assert_array_equal(e.model.G, d.model.G)
    np.testing.assert_array_equal(e.domain.q_upper, d.domain.q_upper)
    assert e.roa == json.loads(json.dumps(d.roa))
    # the loaded design re-checks to the same eigenvalues (all certificate data survived)
    assert check_design(e) == check_design(d)
    assert e.with_verification({"worst_eigenvalue": -1.0}).verification == {"worst_eigenvalue": -1.0}
    assert not list(tmp_path.glob(".*.tmp"))  # atomic write left no temporary file


def _corrupt(tmp_path, d, edit):
    path = d.save(tmp_path / "d.json")
    raw = json.loads(path.read_text())
    edit(raw)
    path.write_text(json.dumps(raw))
    return path


@pytest.mark.parametrize("edit, field", [
    (lambda r: r.update(schema_version=99), "schema_version"),
    (lambda r: r.update(format="something"), "format"),
    (lambda r: r["F"].pop(), "F"),
    (lambda r: r.update(X=[[1.0, 2.0]]), "X"),
    (lambda r: r["P"][0].__setitem__(0, float("nan")), "P"),
    (lambda r: r.update(formulation="magic"), "formulation"),
    (lambda r: r.update(alpha=-1), "alpha"),
    (lambda r: r.pop("model"), "model"),
])
def test_corrupted_file_names_the_field(designs, tmp_path, edit, field):
    path = _corrupt(tmp_path, designs["vertex"], edit)
    with pytest.raises(DesignFileError, match=field) as ei:
        load_design(path)
    assert "\n" not in str(ei.value)


def test_truncated_and_missing_files(designs, tmp_path):
    path = designs["vertex"].save(tmp_path / "d.json")
    path.write_text(path.read_text()[:-100])
    with pytest.raises(DesignFileError, match="not a JSON design file"):
        load_design(path)
    with pytest.raises(DesignFileError, match="cannot read"):
        load_design(tmp_path / "missing.json")


def test_infeasible_design_saves_and_loads(tmp_path):
    d = paper_design("vertex", mu=1.0, diagnose=False)
    e = load_design(d.save(tmp_path / "inf.json"))
    assert e.status == "infeasible" and not e.certified and np.all(np.isnan(e.F))


def test_pipeline_from_the_builtin_rr_robot(tmp_path):
    """design(robot) computes the bounds and the mass model itself (lazy imports)."""
    robot = ctpdc.load_robot("rr")
    dom = ctpdc.Domain([-np.pi] * 2, [np.pi] * 2, [-5.0] * 2, [5.0] * 2)
    d = ctpdc.design(robot, law="torque", domain=dom, alpha=0.5, mu=200.0, e0=rr_e0(), samples=2000)
    assert d.inertia == "descriptor" and d.formulation == "vertex"
    assert d.model.p == 7 and d.certified, d.message
    assert d.robot["name"] == robot.name and "load_options" in d.robot
    assert d.bounds_info["source"] == "ctpdc.sector_bounds"
    # the computed bounds contain the exact ones of the closed form (DESIGN.md §5)
    from test_synthesis import ENTRIES, rr_bounds
    exact = dict(zip(map(tuple, ENTRIES), rr_bounds()))
    for (m, i, j), lo, hi in zip(d.model.entries.tolist(), d.model.lower, d.model.upper):
        assert hi >= exact[(m, i, j)] * (1 - 1e-6) and lo <= -exact[(m, i, j)] * (1 - 1e-6)
    # the embedding stage's MassModel survives the file round trip as itself
    e = load_design(d.save(tmp_path / "rr.json"))
    assert type(e.mass_model) is type(d.mass_model)
    np.testing.assert_array_equal(e.mass_model.H, d.mass_model.H)
    assert check_design(e) == check_design(d)


def test_corrupted_descriptor_multipliers(designs, tmp_path):
    path = _corrupt(tmp_path, designs["cube-desc"], lambda r: r["multipliers"].pop("Y4"))
    with pytest.raises(DesignFileError, match="X3 and X4"):
        load_design(path)
    path = _corrupt(tmp_path, designs["cube-desc"], lambda r: r["multipliers"]["T"].pop())
    assert load_design(path).multipliers["T"].shape[0] == len(designs["cube-desc"].multipliers["T"]) - 1


# -- design files that carry their proof (issue 16) ---------------------------------------------
DATA = __import__("pathlib").Path(__file__).parent / "data"


def _narrow(r):
    lo, hi = r["model"]["lower"], r["model"]["upper"]
    lo[0] += 0.1 * (hi[0] - lo[0])


@pytest.mark.parametrize("edit, why", [
    (lambda r: r.update(F=(100 * np.asarray(r["F"])).tolist()), "re-check of its LMIs fails"),   # gains ×100
    (lambda r: r["P"][0].__setitem__(0, r["P"][0][0] * 1.01), "P is not X⁻¹"),                   # P perturbed
    (lambda r: r.update(alpha=2 * r["alpha"]), "digest"),                                         # α raised
    (_narrow, "digest"),                                                                          # a bound narrowed
])
@pytest.mark.parametrize("which", ["vertex", "cube-desc"])
def test_tampered_file_loads_uncertified(designs, tmp_path, which, edit, why):
    d = designs[which]
    assert d.certified
    e = load_design(_corrupt(tmp_path, d, edit))
    assert not e.certified
    assert e.message.startswith("not certified on load: ") and why in e.message and "\n" not in e.message
    assert e.headline().startswith("NOT certified: not certified on load")


def test_untampered_file_verifies_its_digest(designs, tmp_path):
    d = designs["vertex-desc-full"]
    raw = d.to_dict()
    assert raw["digest"].startswith("sha256:") and len(raw["digest"]) == 7 + 64
    e = load_design(d.save(tmp_path / "d.json"))
    assert e.certified and e.integrity.startswith("digest verified; LMIs re-checked")
    from ctpdc.synthesis.design import certificate_digest
    assert certificate_digest(e) == raw["digest"]
    # the digest depends on the content only: same design, same digest; another α, another digest
    import dataclasses
    assert certificate_digest(dataclasses.replace(d, message="x")) == raw["digest"]
    assert certificate_digest(dataclasses.replace(d, alpha=d.alpha * 1.0000001)) != raw["digest"]


def test_files_of_the_previous_version_load_and_are_rechecked():
    """No digest: re-checked, certified as stored when the LMIs still hold (tests/data, and /work/ref when present)."""
    paths = sorted(DATA.glob("design_v1_*.json"))
    ref = __import__("pathlib").Path("/work/ref")
    paths += sorted(ref.glob("*_design.json")) if ref.is_dir() else []
    assert len(paths) >= 3
    for p in paths:
        raw = json.loads(p.read_text())
        assert "digest" not in raw
        e = load_design(p)
        assert e.certified == raw["certified"], p
        assert e.integrity.startswith("no digest (file from an earlier ctpdc); LMIs re-checked"), p
        # the re-check is independent of the solver's stored verdict and agrees with it
        assert e.check["passed"] and e.check["worst"] == pytest.approx(raw["check"]["worst"], rel=1e-9), p


def test_previous_version_file_tampered_is_caught_by_the_recheck(tmp_path):
    raw = json.loads((DATA / "design_v1_rr_cli.json").read_text())
    raw["F"] = (100 * np.asarray(raw["F"])).tolist()
    path = tmp_path / "old.json"
    path.write_text(json.dumps(raw))
    e = load_design(path)
    assert not e.certified and "re-check of its LMIs fails" in e.message


def test_headline_says_what_is_certified(designs):
    d = designs["vertex"]
    h = d.headline()
    assert "\n" not in h and h.startswith("certified (")
    assert "α = 0.5 1/s in continuous time" in h and f"c = {d.roa['level']:.4g}" in h
    assert ("e0 inside" in h) == bool(d.roa["e0_inside"]) and ("e0 OUTSIDE" in h) == (not d.roa["e0_inside"])
    import dataclasses
    no_e0 = dataclasses.replace(d, roa=dict(d.roa, e0_inside=None, e0_level=None))
    assert "no e0 given" in no_e0.headline() and "None" not in no_e0.headline()
    assert "no e0 given" in no_e0.summary() and "e0 inside: None" not in no_e0.summary()
    at_rate = dataclasses.replace(d, options=dict(d.options, rate=1000.0))
    h = at_rate.headline()  # the LMIs hold in continuous time; the rate is the disk's and the held loop's
    assert "in continuous time" in h and "1000 Hz" in h and "held loop at the rate not yet verified" in h
    held = dataclasses.replace(at_rate, verification={"held": {"rate": 1000.0, "decay": 0.4}})
    assert "held loop at 1000 Hz: decay 0.4 1/s (falls short of α" in held.headline()
    assert held.headline().startswith("NOT certified at 1000 Hz (verify's held loop decays at 0.4 1/s < α")
    fine = dataclasses.replace(at_rate, verification={"held": {"rate": 1000.0, "decay": 0.6}})
    assert fine.headline().startswith("certified (") and "(holds, sampled)" in fine.headline()
    own = dataclasses.replace(at_rate, options=dict(at_rate.options, held={"holds": False, "alpha_T": -2.2}))
    assert own.headline().startswith("NOT certified at 1000 Hz (the held loop decays at -2.2 1/s < α")
    # the summary says the same: the continuous LMIs only, not the rate
    assert "certified in continuous time only, NOT at 1000 Hz (the held loop decays at -2.2" in own.summary()
    assert "certified True" in fine.summary() and "NOT at" not in fine.summary()
    # the headline names the domain the design used
    assert ("box domain" in h) != d.domain.is_tube and ("tube domain" in h) == d.domain.is_tube
    from ctpdc.synthesis.design import certificate_digest
    assert certificate_digest(at_rate) != certificate_digest(d)


def test_cli_refuses_an_uncertified_file(designs, tmp_path, capsys):
    from ctpdc.cli import main
    path = _corrupt(tmp_path, designs["vertex"], lambda r: r.update(F=(100 * np.asarray(r["F"])).tolist()))
    for cmd in (["verify", str(path), "--samples", "10", "--no-save"], ["simulate", str(path)]):
        assert main(cmd) == 1
        err = capsys.readouterr().err.strip()
        assert "\n" not in err and "refusing to" in err and "not certified on load" in err


# -- the message's suggestions as data (issue 17: hints in the syntax of where the user is) ---------

@pytest.fixture(scope="module")
def infeasible_rr():
    """The paper's RR request with ‖u‖ ≤ 1 N·m: infeasible, diagnosed (the smallest μ at α = 0.5)."""
    return paper_design("vertex", mu=1.0)


def _suggested_mu(text, head, tail):
    """The number between ``head`` and ``tail`` of the first 'increase mu' fix."""
    import re
    m = re.search(re.escape("increase mu: " + head) + r"([0-9.e+-]+)" + re.escape(tail), text)
    assert m, text
    return float(m.group(1))


def test_infeasible_message_names_the_option_in_each_style(infeasible_rr):
    d = infeasible_rr
    assert d.status == "infeasible" and d.advice is not None and d.message_in("api") == d.message
    # the smallest feasible μ at α, found independently by the min-μ objective
    want = paper_design("vertex", objective="min_mu").mu
    for style, head, tail in (("api", "mu=", " "), ("toml", "[design] mu = ", " "), ("cli", "--mu ", " ")):
        text = d.message_in(style)
        got = _suggested_mu(text, head, tail)
        assert want <= got <= want * (1 + 1e-5), (style, got, want)  # rounded up: on the feasible side
        assert "\n" not in text
    assert "mu=" not in d.message_in("cli") and "--mu" not in d.message_in("api")
    assert "[design] mu = " not in d.message_in("cli") and "--" not in d.message_in("toml")
    # a change of the domain has no flag: the config's [domain] keys on the command line, a Domain in the API
    assert '[domain] kind = "tube"' in d.message_in("cli") and '[domain] kind = "tube"' in d.message_in("toml")
    assert "Domain.from_robot(robot).tube(" in d.message_in("api")
    # summary and headline render the same advice
    assert d.message_in("cli") in d.summary("cli") and d.headline("cli") == "NOT certified: " + d.message_in("cli")
    assert d.summary() == d.summary("api") and d.message in d.summary()


def test_suggestions_without_a_flag_name_the_config_key():
    # no diagnosis, no μ: lower α, or let the bisection find the largest; roa has no flag
    d = paper_design("vertex", mu=None, e0=rr_e0(), alpha=500.0, diagnose=False, roa=True)
    assert d.status == "infeasible"
    cli, toml, api = d.message_in("cli"), d.message_in("toml"), d.message_in("api")
    assert "lower alpha (now --alpha 500.0; --objective max_alpha finds" in cli
    assert "[design] objective = \"max_alpha\"" in toml and "objective='max_alpha'" in api
    assert "[design] roa = false" in cli and "roa=False" in api


def test_advice_round_trips_through_the_design_file(infeasible_rr, tmp_path):
    d = infeasible_rr
    path = d.save(tmp_path / "inf.json")
    raw = json.loads(path.read_text())
    assert raw["advice"]["settings"][0] == {"name": "mu", "value": pytest.approx(d.advice.settings[0].value),
                                            "section": "design", "key": "", "flag": True, "literal": False}
    e = load_design(path)
    assert e.advice == d.advice and e.message == d.message
    for style in ("api", "toml", "cli"):
        assert e.message_in(style) == d.message_in(style)
    # a file without advice (an earlier ctpdc) shows its message as written, in every style
    raw.pop("advice")
    old = tmp_path / "old.json"
    old.write_text(json.dumps(raw))
    o = load_design(old)
    assert o.advice is None and o.message_in("cli") == o.message == d.message
    # a malformed advice names its field
    raw["advice"] = {"text": "set {0}", "settings": []}
    old.write_text(json.dumps(raw))
    with pytest.raises(DesignFileError, match="field 'advice'"):
        load_design(old)


def test_a_replaced_message_is_shown_as_written(infeasible_rr):
    import dataclasses
    d = dataclasses.replace(infeasible_rr, message="not certified on load: x")
    assert d.message_in("cli") == d.message and d.headline("cli") == "NOT certified: not certified on load: x"


def test_advice_is_not_certified_content(designs, tmp_path):
    """The digest of a certified design does not see the advice: a file written by ctpdc before the
    advice existed (tests/data/design_main_rr_cube.json, `paper_design("cube")` saved by main at
    56e6bf6) verifies, and the same design saved again (with its advice) has the same digest."""
    import dataclasses
    from ctpdc.errors import Advice, Setting
    from ctpdc.synthesis.design import certificate_digest
    path = DATA / "design_main_rr_cube.json"
    raw = json.loads(path.read_text())
    assert "advice" not in raw
    e = load_design(path)
    assert e.certified and e.integrity.startswith("digest verified") and e.advice is None
    fresh = paper_design("cube")  # the same design made here: its advice does not enter the digest
    assert fresh.advice is not None and fresh.certified
    assert certificate_digest(dataclasses.replace(fresh, advice=None)) == certificate_digest(fresh)
    other = Advice("try {0}", (Setting("solver", "SCS", "design"),))
    assert certificate_digest(dataclasses.replace(e, advice=other)) == raw["digest"]
    again = json.loads(dataclasses.replace(e, advice=other).save(tmp_path / "again.json").read_text())
    assert again["digest"] == raw["digest"] and again["advice"]["settings"][0]["value"] == "SCS"
    assert load_design(tmp_path / "again.json").integrity.startswith("digest verified")


def test_advice_joins_renumber_and_keep_braces():
    from ctpdc.errors import Advice, Literal, Setting, Spelling
    mu, tube = Setting("mu", 12.5, "design"), Spelling("domain=D", '[domain] kind = "tube"')
    a = Advice.join(["θ in {lo, hi}: ", Advice("set {0}", (mu,)), Advice("or {0}", (tube,))], "; ")
    assert a.settings == (mu, tube)
    assert a.render("api") == "θ in {lo, hi}: ; set mu=12.5; or domain=D"
    assert a.render("toml") == 'θ in {lo, hi}: ; set [design] mu = 12.5; or [domain] kind = "tube"'
    assert a.render("cli") == 'θ in {lo, hi}: ; set --mu 12.5; or [domain] kind = "tube"'
    lit = Advice("give {0}", (Setting("position_limits", Literal("[[lower, upper], ...]"), "robot", flag=False),))
    back = Advice.from_dict(json.loads(json.dumps(lit.to_dict())))
    assert back == lit and isinstance(back.settings[0].value, Literal)
    assert back.render("cli") == "give [robot] position_limits = [[lower, upper], ...]"


def test_mass_model_error_names_the_options_in_each_style():
    """The descriptor form refused for an indefinite polytope: its fix as flags on the command line."""
    r = ctpdc.load_robot("finger_edu")
    dom = ctpdc.Domain.from_robot(r)
    from ctpdc.embedding import mass_model
    poly = mass_model(r, dom, samples=2000, validate=0)
    with pytest.raises(ctpdc.ModelError) as ei:
        ctpdc.design(r, law="torque", domain=dom, mass_model=poly, mass="polytope", alpha=0.5, samples=2048)
    err = ei.value
    assert "inertia='ignore'" in str(err) and "law='acceleration'" in str(err)
    assert "--inertia ignore" in err.render("cli") and "--law acceleration" in err.render("cli")
    assert '[design] inertia = "ignore"' in err.render("toml") and "inertia='ignore'" not in err.render("cli")
