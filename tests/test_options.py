"""DesignOptions: one description of every design option, shared by the API, the config and the CLI."""

from __future__ import annotations

import dataclasses
import inspect

import numpy as np
import pytest

from ctpdc.cli import build_parser
from ctpdc.config import DesignConfig, parse_config
from ctpdc.errors import ConfigError, InputError
from ctpdc.synthesis import DesignOptions, OptionError, build_problem, design, load_design
from ctpdc.synthesis.options import option_specs

from test_synthesis import rr_domain, rr_e0, rr_model

#: The defaults of design()'s keywords before DesignOptions existed (main's signature, written out here).
DOCUMENTED = {"formulation": "auto", "inertia": None, "mass": "auto", "alpha": 0.5, "mu": None, "e0": None,
              "objective": "feasibility", "solver": "CLARABEL", "descriptor_form": "reduced", "margin": 1e-5,
              "scaling": True, "alpha_tol": 1e-2, "alpha_max": 100.0, "diagnose": True, "samples": None, "seed": 0}
#: The options issue #15 added (the law, the control rate and its region, the region of attraction).
DOCUMENTED.update({"law": "acceleration", "rate": None, "speed": 0.3, "condition": 1e3, "roa": False})
#: The options of objective 'min_gain' (issue #15): the paper's eq. 18 noise on its first joint.
DOCUMENTED.update({"gain_noise_q": 0.05 / 3 ** 0.5, "gain_noise_v": (0.5 + 1 / 3) ** 0.5, "gain_torque": True,
                   "gain_worst_case": False, "gain_directions": 1})
#: The options issue #18 added (uncertain inertial parameters: a payload, the links' relative error).
DOCUMENTED.update({"payload_mass": None, "payload_link": None, "payload_com": None, "payload_com_box": None,
                   "payload_model": None, "inertia_error": None})

#: One bad value per option, and a fragment of the message it must give.
BAD = [("formulation", "vertices", "must be one of 'auto'"), ("inertia", "rigid", "must be one of 'descriptor'"),
       ("mass", "sphere", "must be one of 'auto'"), ("alpha", -1.0, "must be a finite number >= 0 [1/s]"),
       ("alpha", float("nan"), "must be a finite number"), ("alpha", True, "got true"),
       ("mu", 0.0, "must be a finite number > 0 [N·m]"), ("e0", [1.0, float("inf")], "entry 2 is inf"),
       ("objective", "fast", "must be one of 'feasibility'"), ("solver", "mosek", "must be one of 'CLARABEL'"),
       ("descriptor_form", "half", "must be one of 'reduced'"), ("margin", -1e-5, "must be a finite number >= 0"),
       ("scaling", 1, "must be true or false"), ("alpha_tol", 1.0, "in (0, 1)"),
       ("alpha_max", 0.0, "must be a finite number > 0"), ("diagnose", "yes", "must be true or false"),
       ("samples", 0, "must be an integer >= 1"), ("seed", 1.5, "must be an integer >= 0"),
       ("law", "velocity", "must be one of 'torque', 'acceleration'"), ("rate", 0.0, "must be a finite number > 0 [Hz]"),
       ("speed", 3.0, "must be a finite number in (0, 2]"), ("condition", 1.0, "must be a finite number > 1"),
       ("roa", "yes", "must be true or false"), ("payload_mass", [0.0], "a list of 2 non-negative"),
       ("payload_mass", [0.0, -1.0], "entry 2 is -1.0"), ("payload_link", "", "must be a non-empty string"),
       ("payload_com", [0.0, 0.0], "a list of 3"), ("payload_com_box", [0.0, 0.0, -0.1], "entry 3 is -0.1"),
       ("payload_model", -0.5, "must be a finite number >= 0, got -0.5"), ("inertia_error", 1.0, "in [0, 1)")]


def test_defaults_are_the_documented_ones_and_design_shows_them():
    opts = DesignOptions()
    assert {f.name: getattr(opts, f.name) for f in dataclasses.fields(opts)} == DOCUMENTED
    assert opts.effective_inertia == "scheduled"  # the default law is 'acceleration'
    assert DesignOptions(law="torque").effective_inertia == "descriptor"
    assert DesignOptions(law="torque", formulation="paper").effective_inertia == "ignore"
    params = inspect.signature(design).parameters
    for name, default in DOCUMENTED.items():
        assert params[name].kind is inspect.Parameter.KEYWORD_ONLY and params[name].default == default, name
    assert not any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values())
    # every field has a meaning, and a check that accepts its default
    for o in option_specs():
        assert o.doc and o.check(o.default) == o.default, o.name


@pytest.mark.parametrize("name, value, fragment", BAD)
def test_each_bad_value_names_its_option(name, value, fragment):
    with pytest.raises(OptionError) as info:
        DesignOptions(**{name: value})
    err = info.value
    assert err.option == name and isinstance(err, InputError) and isinstance(err, ValueError)
    assert str(err).startswith(f"design option {name}: ") and fragment in str(err)
    assert err.render("cli").startswith(f"--{name.replace('_', '-')}: ")
    with pytest.raises(OptionError, match=f"design option {name}: "):  # the same check through design()
        design(model=rr_model(), domain=rr_domain(), **{name: value})


def test_rules_between_options_name_the_option():
    cases = [(dict(formulation="paper", inertia="descriptor"), "formulation", "Theorem 1 as printed"),
             (dict(mu=200.0), "mu", "needs the initial error e0"),
             (dict(objective="min_mu"), "objective", "needs the initial error e0")]
    for kw, name, fragment in cases:
        with pytest.raises(OptionError) as info:
            DesignOptions(**kw)
        assert info.value.option == name and fragment in str(info.value)
    err = pytest.raises(OptionError, DesignOptions, formulation="paper", inertia="descriptor").value
    assert "inertia='ignore'" in err.render("api")
    assert 'inertia = "ignore"' in err.render("toml") and "--inertia ignore" in err.render("cli")


def test_unknown_options_are_errors_that_list_the_valid_ones():
    with pytest.raises(OptionError, match=r"design option alpah: unknown option \(did you mean 'alpha'\?") as info:
        design(model=rr_model(), domain=rr_domain(), alpah=0.5)
    assert info.value.option == "alpah" and "alpha_max" in str(info.value)
    with pytest.raises(OptionError, match="unknown option"):
        build_problem(rr_model(), formulation="vertex", bogus=1)


def test_values_are_normalized_and_the_object_is_frozen():
    o = DesignOptions(alpha=1, solver="scs", e0=np.arange(4.0), mu=np.float64(3))
    assert (o.alpha, o.solver, o.e0, o.mu) == (1.0, "SCS", (0.0, 1.0, 2.0, 3.0), 3.0)
    assert type(o.alpha) is float and type(o.mu) is float
    assert np.array_equal(o.e0_array, np.arange(4.0))
    with pytest.raises(dataclasses.FrozenInstanceError):
        o.alpha = 2.0  # type: ignore[misc]
    assert dataclasses.replace(o, alpha=0.2).alpha == 0.2
    with pytest.raises(OptionError, match="alpha"):
        dataclasses.replace(o, alpha=-0.2)


def test_builder_rejects_what_only_design_resolves():
    with pytest.raises(OptionError, match="'auto' is resolved by ctpdc.design"):
        build_problem(rr_model(), formulation="auto")
    with pytest.raises(OptionError, match="'max_alpha' is a bisection"):
        build_problem(rr_model(), objective="max_alpha", mu=200.0, e0=rr_e0())
    with pytest.raises(OptionError, match="design option e0: needs 4 values"):
        build_problem(rr_model(), e0=[1.0, 2.0])


def test_options_object_and_keywords_give_the_same_design():
    kw = dict(law="torque", formulation="cube", inertia="ignore", alpha=0.5, mu=200.0, e0=tuple(rr_e0()))
    a = design(model=rr_model(), domain=rr_domain(), **kw)
    b = design(model=rr_model(), domain=rr_domain(), options=DesignOptions(**kw))
    c = design(model=rr_model(), domain=rr_domain(), options=DesignOptions(**dict(kw, alpha=0.1)), alpha=0.5)
    assert a.certified and np.array_equal(a.F, b.F) and np.array_equal(a.F, c.F) and a.mu == b.mu == c.mu


# -- config ------------------------------------------------------------------------------------
def test_config_design_table_is_the_options():
    from ctpdc.config import _SCHEMA

    keys = set(_SCHEMA["design"])
    assert keys == {o.name for o in option_specs() if o.config} | {"q0", "v0"}
    assert {"samples", "seed"}.isdisjoint(keys)  # those are the [bounds] section's
    c = parse_config('[robot]\nname = "rr"\n')
    assert isinstance(c.design, DesignConfig) and isinstance(c.design, DesignOptions)
    assert c.design.options() == DesignOptions()


@pytest.mark.parametrize("text, match", [
    ('alpha_tol = 2.0', r"\[design\] alpha_tol: must be a finite number in \(0, 1\), got 2.0 \(e.g. alpha_tol = 0.01\)"),
    ('descriptor_form = "half"', r"\[design\] descriptor_form: must be one of 'reduced', 'full'"),
    ('diagnose = 1', r"\[design\] diagnose: must be true or false, got 1"),
    ('formulation = "paper"\ninertia = "descriptor"',
     r"\[design\] formulation: 'paper' is Theorem 1 as printed, which ignores M\(q\) \(set inertia = \"ignore\""),
    ('samples = 10', r"\[design\] samples: unknown key"),
])
def test_config_errors_name_file_section_and_key(text, match):
    with pytest.raises(ConfigError, match=r"^x.toml: " + match):
        parse_config(f'[robot]\nname = "rr"\n[design]\n{text}\n', source="x.toml")


def test_round_trip_config_to_options_to_design_file(tmp_path):
    text = ('[robot]\nname = "rr"\n[design]\nlaw = "torque"\nformulation = "cube"\ninertia = "ignore"\nalpha = 0.4\n'
            'objective = "min_mu"\nsolver = "clarabel"\nmargin = 2e-5\nalpha_tol = 0.02\ndiagnose = false\n'
            f'e0 = {[float(x) for x in rr_e0()]}\n')
    c = parse_config(text)
    opts = c.design.options(e0=c.design.e0)
    assert (opts.formulation, opts.alpha, opts.objective, opts.solver, opts.margin, opts.alpha_tol, opts.diagnose) \
        == ("cube", 0.4, "min_mu", "CLARABEL", 2e-5, 0.02, False)
    assert np.array_equal(opts.e0_array, rr_e0())
    d = design(model=rr_model(), domain=rr_domain(), options=opts)
    assert d.certified, d.message
    path = tmp_path / "d.json"
    d.save(path)
    back = load_design(path)
    assert DesignOptions.from_dict(back.options["requested"]) == opts
    assert (back.options["objective"], back.options["requested_alpha"], back.options["margin"]) == \
        ("min_mu", 0.4, 2e-5)
    assert back.formulation == "cube" and back.inertia == "ignore" and back.alpha == 0.4


def test_a_design_file_without_the_recorded_options_still_loads(tmp_path):
    d = design(model=rr_model(), domain=rr_domain(), law="torque", formulation="cube", inertia="ignore")
    old = dataclasses.replace(d, options={k: v for k, v in d.options.items() if k != "requested"})
    old.save(tmp_path / "old.json")
    back = load_design(tmp_path / "old.json")
    assert "requested" not in back.options and back.certified == d.certified


# -- CLI ---------------------------------------------------------------------------------------
def test_cli_has_a_flag_for_each_flagged_option(capsys):
    with pytest.raises(SystemExit):
        build_parser().parse_args(["design", "--help"])
    out = capsys.readouterr().out
    flagged = [o.name for o in option_specs() if o.flag]
    assert {"formulation", "inertia", "mass", "alpha", "mu", "objective", "solver"} <= set(flagged)
    for name in flagged:
        assert f"--{name.replace('_', '-')}" in out, name
    args = build_parser().parse_args(["design", "rr", "--alpha", "0.7", "--mass", "ball"])
    assert (args.alpha, args.mass) == (0.7, "ball")


def test_uncertain_parameters_need_the_acceleration_law_and_a_mass_range():
    assert DesignOptions(law="acceleration", payload_mass=[0.0, 3.0]).uncertain_parameters
    assert DesignOptions(law="acceleration", inertia_error=0.2).uncertain_parameters
    assert not DesignOptions(law="acceleration", inertia_error=0.0).uncertain_parameters
    for changes, fragment in [({"law": "torque", "payload_mass": [0.0, 3.0]}, "posed for the acceleration law"),
                              ({"law": "acceleration", "payload_mass": [3.0, 1.0]}, "lo <= hi"),
                              ({"law": "acceleration", "payload_link": "tool"}, "mass range is not given")]:
        with pytest.raises(OptionError, match=fragment):
            DesignOptions(**changes)
