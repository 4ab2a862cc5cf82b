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
    d = ctpdc.design(robot, domain=dom, alpha=0.5, mu=200.0, e0=rr_e0(), samples=2000)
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
