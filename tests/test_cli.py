"""The ``ctpdc`` command line: help, exit codes, one-line user errors, and the
design → verify round trip through files.

Most runs are in-process (``ctpdc.cli.main``, output captured); a few run
``python -m ctpdc`` in a subprocess to see what a user sees (no traceback).
Sample counts are small (flags), ``--jobs 1`` keeps the work inline.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import ctpdc
from ctpdc.cli import main

FAST = ["--samples", "4096", "--jobs", "1", "--quiet"]
#: dof of the built-in robots as documented (notes/common.md, registry descriptions)
KNOWN_DOF = {"rr": 2, "double_pendulum": 2, "twodofs": 2, "finger_edu": 3, "ur3": 6, "ur5": 6, "ur10": 6,
             "panda": 7, "kinova": 6, "z1": 6, "xarm7": 7, "so100": 5, "so101": 5, "talos_left_arm": 6}


def run(capsys, argv):
    """(exit code, stdout, stderr) of an in-process run."""
    rc = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err


def assert_user_error(rc, err, *fragments):
    """Exit 2, exactly one line on stderr, starting with 'ctpdc: error:', holding every fragment."""
    assert rc == 2, err
    assert "Traceback" not in err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert lines[0].startswith("ctpdc: error:"), err
    for f in fragments:
        assert str(f) in lines[0], (f, lines[0])
    return lines[0]


# -- help ------------------------------------------------------------------------

HELP_OPTIONS = {
    "robots": ["--verbose"],
    "info": ["--samples", "--seed", "robot"],
    "design": ["--config", "--out", "--alpha", "--mu", "--formulation", "--inertia", "--samples",
               "--verify-samples", "--no-verify", "--quiet", "--jobs", "--scheduler"],
    "verify": ["--samples", "--seed", "--no-adversarial", "--no-save", "design"],
    "simulate": ["--config", "--out-dir", "--t-final", "--noise", "--mismatch", "--control-rate", "target"],
    "demo": ["--out-dir", "--quick"],
    "bench": ["--robots", "--out-dir", "--quick", "--jobs", "--scheduler"],
}


def test_top_level_help_lists_every_command(capsys):
    rc, out, _ = run(capsys, ["--help"])
    assert rc == 0
    for cmd in HELP_OPTIONS:
        assert cmd in out
    assert "e = q_d - q" in out  # the sign convention is stated


@pytest.mark.parametrize("command", sorted(HELP_OPTIONS))
def test_command_help_mentions_its_options(capsys, command):
    rc, out, err = run(capsys, [command, "--help"])
    assert rc == 0, err
    assert out.startswith(f"usage: ctpdc {command}")
    for opt in HELP_OPTIONS[command]:
        assert opt in out, (command, opt)


# -- usage errors (argparse) -------------------------------------------------------

@pytest.mark.parametrize("argv, fragment", [
    ([], "COMMAND"),
    (["robots", "--bogus"], "--bogus"),
    (["frobnicate"], "frobnicate"),
    (["design", "rr", "--alpha", "abc"], "--alpha"),
    (["design", "rr", "--formulation", "bogus"], "bogus"),
])
def test_usage_errors_are_one_line(capsys, argv, fragment):
    rc, _, err = run(capsys, argv)
    assert_user_error(rc, err, fragment, "--help")


# -- robots --------------------------------------------------------------------------

def test_robots_lists_every_builtin_with_its_dof(capsys):
    rc, out, _ = run(capsys, ["robots"])
    assert rc == 0
    listed = {}
    for line in out.splitlines():  # rich table rows: "│ name │ dof │ source │ ..."
        m = re.match(r"^\W*([A-Za-z0-9_]+)\s*\W\s*(\d+)\s*\W", line)
        if m:
            listed[m.group(1)] = int(m.group(2))
    names = list(ctpdc.builtin_robots())
    assert len(names) >= 8
    for name in names:
        expected = KNOWN_DOF.get(name)
        if expected is None:  # a robot added later: its model says
            expected = ctpdc.load_robot(name).n
        assert listed.get(name) == expected, (name, listed)


def test_info_checks_the_model(capsys):
    rc, out, err = run(capsys, ["info", "rr", "--samples", "5"])
    assert rc == 0, err
    assert "positive definite at 5 random states" in out
    m = re.search(r"worst relative residual ([0-9.e+-]+)", out)
    assert m and float(m.group(1)) < 1e-8  # the factorization is exact up to rounding


# -- bad input: robots, URDFs ----------------------------------------------------------

@pytest.mark.parametrize("command", ["design", "info", "simulate"])
def test_unknown_robot_lists_valid_names(capsys, command):
    rc, _, err = run(capsys, [command, "nosuchbot", "--jobs", "1"])
    line = assert_user_error(rc, err, "nosuchbot")
    for name in ctpdc.builtin_robots():
        assert name in line


def test_bench_unknown_robot(capsys, tmp_path):
    rc, _, err = run(capsys, ["bench", "--robots", "rr", "nosuchbot", "--out-dir", tmp_path / "b"])
    assert_user_error(rc, err, "nosuchbot", "rr")
    assert not (tmp_path / "b" / "bench.md").exists()  # refused before any work


def test_missing_urdf(capsys, tmp_path):
    path = tmp_path / "nope.urdf"
    rc, _, err = run(capsys, ["design", path, "--out", tmp_path / "d.json", *FAST])
    line = assert_user_error(rc, err, str(path))
    assert "not a file" in line or "no such file" in line.lower()
    assert not (tmp_path / "d.json").exists()


def _arm3_urdf(lower=-1.5, upper=1.5) -> str:
    """A 3R arm (joints about y, links 0.3 m along z, 1 kg each, gravity -z)."""
    def link(name, m=1.0, L=0.3):
        i = m * L * L / 12
        return (f'<link name="{name}"><inertial><origin xyz="0 0 {L / 2}"/><mass value="{m}"/>'
                f'<inertia ixx="{i:.6g}" iyy="{i:.6g}" izz="{m * 1e-3:.6g}" ixy="0" ixz="0" iyz="0"/>'
                f'</inertial></link>')

    def joint(name, parent, child, z):
        return (f'<joint name="{name}" type="revolute"><parent link="{parent}"/><child link="{child}"/>'
                f'<origin xyz="0 0 {z}"/><axis xyz="0 1 0"/>'
                f'<limit lower="{lower}" upper="{upper}" effort="50" velocity="2"/></joint>')

    return ('<?xml version="1.0"?>\n<robot name="arm3">\n<link name="base"/>\n'
            + "\n".join([link("l1"), link("l2"), link("l3"), joint("j1", "base", "l1", 0),
                         joint("j2", "l1", "l2", 0.3), joint("j3", "l2", "l3", 0.3)]) + "\n</robot>\n")


@pytest.mark.parametrize("command", ["design", "info"])
def test_malformed_urdf(capsys, tmp_path, command):
    path = tmp_path / "broken.urdf"
    path.write_text(_arm3_urdf()[:-20])  # cut off: unclosed tags
    rc, _, err = run(capsys, [command, path, "--jobs", "1"])
    assert_user_error(rc, err, str(path), "XML")


def test_urdf_with_bad_limits_names_the_joint(capsys, tmp_path):
    path = tmp_path / "badlim.urdf"
    path.write_text(_arm3_urdf(lower=1.5, upper=-1.5))
    rc, _, err = run(capsys, ["design", path, "--out", tmp_path / "d.json", *FAST])
    assert_user_error(rc, err, str(path), "joint 'j1'", "lower")


# -- bad input: configs -------------------------------------------------------------------

def test_config_bad_value_names_file_section_key(capsys, tmp_path):
    cfg = tmp_path / "bad.toml"
    cfg.write_text('schema = 1\n[robot]\nname = "rr"\n[design]\nalpha = -1\n')
    rc, _, err = run(capsys, ["design", "--config", cfg, "--out", tmp_path / "d.json", *FAST])
    assert_user_error(rc, err, str(cfg), "[design] alpha", "-1")
    assert not (tmp_path / "d.json").exists()


def test_config_unknown_key_suggests_the_valid_one(capsys, tmp_path):
    cfg = tmp_path / "typo.toml"
    cfg.write_text('schema = 1\n[robot]\nname = "rr"\n[design]\nalpah = 0.5\n')
    rc, _, err = run(capsys, ["design", "--config", cfg, *FAST])
    assert_user_error(rc, err, str(cfg), "[design] alpah", "unknown", "did you mean 'alpha'")


def test_config_unknown_section(capsys, tmp_path):
    cfg = tmp_path / "typo.toml"
    cfg.write_text('schema = 1\n[robot]\nname = "rr"\n[desgin]\nalpha = 0.5\n')
    rc, _, err = run(capsys, ["design", "--config", cfg, *FAST])
    assert_user_error(rc, err, str(cfg), "desgin", "did you mean 'design'")


def test_bad_value_from_a_flag(capsys, tmp_path):
    rc, _, err = run(capsys, ["design", "rr", "--alpha", "-1", "--out", tmp_path / "d.json", *FAST])
    assert_user_error(rc, err, "command line", "alpha", "-1")


def test_missing_config_file(capsys, tmp_path):
    cfg = tmp_path / "nope.toml"
    rc, _, err = run(capsys, ["design", "rr", "--config", cfg, *FAST])
    assert_user_error(rc, err, str(cfg), "no such config file")


def test_design_without_robot_or_config(capsys):
    rc, _, err = run(capsys, ["design", *FAST])
    assert_user_error(rc, err, "--config")


def test_out_is_a_folder_is_refused_before_the_work(capsys, tmp_path):
    rc, out, err = run(capsys, ["design", "rr", "--out", tmp_path, *FAST])
    assert_user_error(rc, err, str(tmp_path), "folder")
    assert "sector bounds" not in out


# -- design -> verify round trip ------------------------------------------------------------

@pytest.fixture(scope="module")
def designed(tmp_path_factory):
    """`ctpdc design rr` (the paper's config, small samples): (path, exit code, stdout, stderr)."""
    path = tmp_path_factory.mktemp("design") / "d.json"
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main(["design", "rr", "--out", str(path), "--samples", "4096", "--verify-samples", "2000",
                   "--jobs", "1", "--quiet"])
    return path, rc, out.getvalue(), err.getvalue()


def test_design_rr_writes_a_certified_verified_design(designed):
    path, rc, out, err = designed
    assert rc == 0, out + err
    assert err == ""
    d = ctpdc.load_design(path)
    assert d.certified
    # the config's values (configs/rr_paper.toml) and the flags reached the design
    assert d.alpha == pytest.approx(0.5) and d.mu == pytest.approx(200.0)
    assert d.bounds_info["samples"] == 4096
    assert (d.robot or {}).get("name") == "rr"
    v = d.verification
    assert v is not None and v["holds"] is True and v["samples"] == 2000
    assert v["worst_eigenvalue"] < 0
    assert f"design written to {path}" in out
    assert "holds: True" in out


def test_verify_updates_the_file(designed, capsys, tmp_path):
    src, rc0, _, _ = designed
    assert rc0 == 0
    path = tmp_path / "d.json"
    shutil.copy(src, path)
    before = ctpdc.load_design(path)
    rc, out, err = run(capsys, ["verify", path, "--samples", "1500", "--no-adversarial", "--jobs", "1", "--quiet"])
    assert rc == 0, out + err
    after = ctpdc.load_design(path)
    v = after.verification
    assert v["samples"] == 1500 and v["holds"] is True and not v["adversarial"]
    assert v["worst_eigenvalue"] < 0
    # the design itself is unchanged, only its verification
    np.testing.assert_array_equal(after.P, before.P)
    np.testing.assert_array_equal(after.F, before.F)
    assert f"verification stored in {path}" in out


def test_verify_no_save_leaves_the_file(designed, capsys, tmp_path):
    src, rc0, _, _ = designed
    assert rc0 == 0
    path = tmp_path / "d.json"
    shutil.copy(src, path)
    data = path.read_bytes()
    rc, _, err = run(capsys, ["verify", path, "--samples", "500", "--no-adversarial", "--no-save", "--jobs", "1"])
    assert rc == 0, err
    assert path.read_bytes() == data


def test_verify_missing_design_file(capsys, tmp_path):
    path = tmp_path / "nope.json"
    rc, _, err = run(capsys, ["verify", path])
    assert_user_error(rc, err, str(path))


def _corrupt(kind: str, text: str) -> str:
    if kind == "invalid_json":
        return text[: len(text) // 2]  # a half-written file
    if kind == "not_a_dict":
        return "[1, 2, 3]"
    d = json.loads(text)
    if kind == "schema_version":
        d["schema_version"] = 99
    elif kind == "format":
        d["format"] = "something-else"
    elif kind == "shape":
        d["P"] = [[1.0, 0.0], [0.0, 1.0]]
    elif kind == "nan":
        d["P"][0][0] = float("nan")  # Python's json writes NaN, which is not JSON
    elif kind == "formulation":
        d["formulation"] = "magic"
    return json.dumps(d)


@pytest.mark.parametrize("kind, fragment", [
    ("invalid_json", "JSON"), ("not_a_dict", "format"), ("schema_version", "schema_version"),
    ("format", "format"), ("shape", "'P'"), ("nan", "'P'"), ("formulation", "formulation"),
])
@pytest.mark.parametrize("command", ["verify", "simulate"])
def test_corrupted_design_file(designed, capsys, tmp_path, kind, fragment, command):
    src, rc0, _, _ = designed
    assert rc0 == 0
    path = tmp_path / "bad.json"
    path.write_text(_corrupt(kind, src.read_text()))
    data = path.read_bytes()
    argv = [command, path, "--jobs", "1"] + (["--out-dir", tmp_path / "sim"] if command == "simulate" else [])
    rc, _, err = run(capsys, argv)
    assert_user_error(rc, err, str(path), fragment)
    assert path.read_bytes() == data
    assert not (tmp_path / "sim").exists()


# -- failures do not lose the previous design -------------------------------------------------

def _snapshot(folder: Path) -> dict:
    return {p.name: p.read_bytes() for p in folder.iterdir()}


@pytest.mark.parametrize("bad", [["--alpha", "-1"], ["--formulation", "bogus"], ["--config", "nope.toml"],
                                 ["--samples", "0"]])
def test_failed_run_keeps_the_old_design(designed, capsys, tmp_path, bad):
    src, rc0, _, _ = designed
    assert rc0 == 0
    path = tmp_path / "d.json"
    shutil.copy(src, path)
    before = _snapshot(tmp_path)
    rc, _, err = run(capsys, ["design", "rr", "--out", path, "--jobs", "1", "--quiet", *bad])
    assert_user_error(rc, err)
    assert _snapshot(tmp_path) == before  # same bytes, no stray temp file
    assert ctpdc.load_design(path).certified


def test_interrupted_run_keeps_the_old_design(designed, capsys, tmp_path, monkeypatch):
    """Ctrl-C while the file is being written (after bounds and the LMI design ran):
    the previous design stays, byte for byte, with no temp file left."""
    src, rc0, _, _ = designed
    assert rc0 == 0
    path = tmp_path / "d.json"
    shutil.copy(src, path)
    before = _snapshot(tmp_path)

    def interrupted_fsync(fd):
        raise KeyboardInterrupt

    monkeypatch.setattr(os, "fsync", interrupted_fsync)
    rc, out, err = run(capsys, ["design", "rr", "--out", path, "--formulation", "cube", "--no-verify", *FAST])
    assert rc == 130, out + err
    assert "interrupted" in err and "Traceback" not in err
    assert "sector bounds" in out  # the pipeline did run up to the save
    assert _snapshot(tmp_path) == before
    assert ctpdc.load_design(path).certified


# -- infeasible and non-2-dof designs ---------------------------------------------------------

def test_infeasible_design_exits_1_and_says_what_to_relax(capsys, tmp_path):
    path = tmp_path / "inf.json"
    rc, out, err = run(capsys, ["design", "rr", "--mu", "1e-3", "--formulation", "cube", "--no-verify",
                                "--out", path, *FAST])
    assert rc == 1, out + err
    assert "Traceback" not in err
    text = out.lower()
    assert "infeasible" in text
    assert "relax" in text and "increase mu" in text


def test_design_messages_print_flags(capsys, tmp_path):
    """On the command line a design's suggestions are flags (or, without one, the config key), in
    `design`'s summary and headline and in `verify`'s refusal of the file."""
    import re
    path = tmp_path / "inf.json"
    rc, out, err = run(capsys, ["design", "rr", "--mu", "1e-3", "--formulation", "cube", "--inertia", "ignore",
                                "--no-verify", "--out", path, *FAST])
    assert rc == 1, out + err
    d = ctpdc.load_design(path)
    want = d.options["diagnosis"]["min_mu_at_alpha"]  # the diagnosis's smallest feasible μ at α
    for line in ([ln for ln in out.splitlines() if ln.strip().startswith("infeasible")][0],
                 [ln for ln in out.splitlines() if ln.startswith("NOT certified")][0]):
        got = float(re.search(r"increase mu: --mu ([0-9.e+-]+) ", line).group(1))
        assert want <= got <= want * (1 + 1e-5), line
        assert "mu=" not in line and "[design] mu" not in line and '[domain] kind = "tube"' in line
    rc, out, err = run(capsys, ["verify", path, "--samples", "10", "--no-save"])
    assert rc == 1 and "refusing to verify" in err and "increase mu: --mu " in err and "mu=" not in err


@pytest.fixture(scope="module")
def arm3_design(tmp_path_factory):
    """`ctpdc design arm3.urdf --law torque --inertia ignore` with no config: (design path, exit code, stdout, stderr)."""
    folder = tmp_path_factory.mktemp("arm3")
    urdf = folder / "arm3.urdf"
    urdf.write_text(_arm3_urdf())
    path = folder / "arm3.json"
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main(["design", str(urdf), "--law", "torque", "--inertia", "ignore", "--verify-samples", "500", "--out", str(path),
                   *FAST])
    return path, rc, out.getvalue(), err.getvalue()


def test_design_bare_urdf_non_2dof_inertia_ignore(arm3_design):
    """A 3-joint URDF with no config: defaults for everything (domain from its limits,
    sines inside them); the certificate without M(q) is then checked on the true loop."""
    path, rc, out, err = arm3_design
    assert rc in (0, 1), out + err
    assert "Traceback" not in err
    assert "arm3 (n = 3)" in out
    d = ctpdc.load_design(path)
    assert d.model.n == 3 and d.inertia == "ignore"
    if d.certified:  # then verified, and the exit code is the verification's verdict
        assert d.verification is not None and d.verification["samples"] == 500
        assert rc == (0 if d.verification["holds"] else 1)
        assert f"holds: {d.verification['holds']}" in out
    else:
        assert rc == 1


SIM_FAST = ["--t-final", "0.5", "--dt", "0.001", "--control-rate", "1000", "--jobs", "1", "--quiet"]


@pytest.mark.parametrize("which", ["rr", "arm3"])
def test_simulate_a_design_file(designed, arm3_design, capsys, tmp_path, which):
    """`ctpdc simulate design.json`, also for a design of a URDF that is not built in."""
    path = (designed if which == "rr" else arm3_design)[0]
    if not ctpdc.load_design(path).certified:
        pytest.skip("the design is not certified")  # its own test says why
    rc, out, err = run(capsys, ["simulate", path, "--out-dir", tmp_path / "sim", *SIM_FAST])
    assert rc == 0, out + err
    assert "classical" in out and "proposed" in out
    for name in ("positions", "velocities", "torques", "errors"):
        png = tmp_path / "sim" / f"{name}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize("which", ["arm3", "finger_edu"])
def test_design_bare_urdf_non_2dof_default(capsys, tmp_path, which):
    """`ctpdc design some.urdf` with no config and no options: a certified or a clearly
    reported result (exit 0 or 1), never a traceback."""
    if which == "arm3":
        urdf = tmp_path / "arm3.urdf"
        urdf.write_text(_arm3_urdf())
    else:
        urdf = ctpdc.builtin_robots()["finger_edu"].path
    path = tmp_path / "d.json"
    rc, out, err = run(capsys, ["design", urdf, "--verify-samples", "500", "--out", path, *FAST])
    assert "Traceback" not in err
    assert rc in (0, 1), out + err
    assert path.exists()


# -- as a user runs it: a subprocess, no traceback ----------------------------------------------

def _cli(args, cwd):
    env = dict(os.environ, MPLBACKEND="Agg")
    return subprocess.run([sys.executable, "-m", "ctpdc", *map(str, args)], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=120)


@pytest.mark.parametrize("case", ["unknown_robot", "bad_config", "corrupted_design"])
def test_subprocess_user_error_has_no_traceback(designed, tmp_path, case):
    if case == "unknown_robot":
        args, frag = ["design", "nosuchbot"], "nosuchbot"
    elif case == "bad_config":
        cfg = tmp_path / "bad.toml"
        cfg.write_text('schema = 1\n[robot]\nname = "rr"\n[verify]\nsamples = "many"\n')
        args, frag = ["design", "--config", cfg.name], "[verify] samples"
    else:
        bad = tmp_path / "bad.json"
        bad.write_text(_corrupt("schema_version", designed[0].read_text()))
        args, frag = ["verify", bad.name], "schema_version"
    p = _cli(args, tmp_path)
    assert p.returncode == 2, p.stderr
    assert_user_error(p.returncode, p.stderr, frag)
    assert not (tmp_path / "design.json").exists()


def test_subprocess_help(tmp_path):
    p = _cli(["verify", "--help"], tmp_path)
    assert p.returncode == 0 and p.stderr == ""
    assert "--samples" in p.stdout


# -- one set of robot options, hints in the user's syntax, third-party features (issue #17) -----

FIXTURES = Path(__file__).parent / "fixtures"


def test_robot_flags_on_every_command_that_loads_a_robot(capsys):
    for command in ("info", "design", "verify", "simulate"):
        rc, out, _ = run(capsys, [command, "--help"])
        assert rc == 0
        for flag in ("--config", "--allow", "--lock", "--armature", "--damping", "--coulomb-friction"):
            assert flag in out, (command, flag)


def test_refused_files_say_the_defect_in_one_line_with_flag_hints(capsys):
    """The two refused third-party cases (xArm6's inertia, Puma 560's missing inertials), as fixtures."""
    rc, _, err = run(capsys, ["info", FIXTURES / "triangle_arm.urdf"])
    assert_user_error(rc, err, "triangle inequality", "link 'l2'")
    rc, _, err = run(capsys, ["design", FIXTURES / "no_inertial_arm.urdf", *FAST])
    line = assert_user_error(rc, err, "no <inertial>", "link 'l1'")
    assert "--allow massless_links" in line and "--lock j1" in line  # the command line's syntax
    assert "allow=[" not in line and "lock_joints" not in line


def test_robot_error_hints_per_front_end():
    with pytest.raises(ctpdc.errors.URDFError) as info:
        ctpdc.load_robot(FIXTURES / "no_inertial_arm.urdf")
    exc = info.value
    assert "allow=['massless_links']" in str(exc) and "lock_joints=['j1']" in str(exc)  # the API's
    toml = exc.render("toml")
    assert '[robot] allow = ["massless_links"]' in toml and '[robot] lock = ["j1"]' in toml
    assert "--allow massless_links" in exc.render("cli")


def test_bad_robot_flag_names_the_flag(capsys):
    rc, _, err = run(capsys, ["info", "rr", "--allow", "massles_links"])
    assert_user_error(rc, err, "--allow", "did you mean 'massless_links'")
    rc, _, err = run(capsys, ["info", "rr", "--lock", "nosuchjoint"])
    assert_user_error(rc, err, "nosuchjoint", "--lock q1")


def test_gripper_with_mimic_joint_needs_only_a_flag(capsys):
    rc, out, err = run(capsys, ["info", FIXTURES / "gripper_arm.urdf", "--samples", "5"])
    assert rc == 0, err
    assert "n = 3 joints" in out and "mimics 'finger_joint1'" in out
    rc, out, err = run(capsys, ["info", FIXTURES / "gripper_arm.urdf", "--lock", "finger_joint1", "--samples", "5"])
    assert rc == 0, err
    assert "n = 2 joints" in out and "locked: finger_joint1 = 0, finger_joint2 = 0" in out


def test_drive_flags_reach_the_model(capsys):
    rc, out, err = run(capsys, ["info", FIXTURES / "drive_arm.urdf", "--samples", "5"])
    assert rc == 0, err
    assert "urdf drake:rotor_inertia" in out
    rc, out, err = run(capsys, ["info", FIXTURES / "drive_arm.urdf", "--armature", "0.5,0.25,0.01",
                                "--damping", "1", "--coulomb-friction", "0.1,0.2,0.3", "--samples", "5"])
    assert rc == 0, err
    assert "armature 0.25 (option)" in out and "damping 1 (option)" in out and "Coulomb 0.3 (option)" in out


@pytest.fixture(scope="module")
def gripper_design(tmp_path_factory):
    """`ctpdc design gripper_arm.urdf --lock finger_joint1` (flags only): (path, rc, stdout, stderr)."""
    path = tmp_path_factory.mktemp("gripper") / "g.json"
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main(["design", str(FIXTURES / "gripper_arm.urdf"), "--lock", "finger_joint1", "--armature", "0.01",
                   "--verify-samples", "500", "--out", str(path), *FAST])
    return path, rc, out.getvalue(), err.getvalue()


def test_design_file_keeps_the_robot_options(gripper_design):
    path, rc, out, err = gripper_design
    assert rc in (0, 1), out + err
    opts = ctpdc.load_design(path).robot["load_options"]
    assert ["finger_joint1", None] in opts["lock_joints"] and opts["armature"] == 0.01


def test_verify_and_simulate_reload_the_stored_options(gripper_design, capsys, tmp_path):
    """verify and simulate on a design whose robot needs a lock: no flag, no config (exited 2 before)."""
    src, rc0, out0, err0 = gripper_design
    if not ctpdc.load_design(src).certified:
        pytest.skip("the design is not certified: " + out0)
    path = tmp_path / "g.json"
    shutil.copy(src, path)
    rc, out, err = run(capsys, ["verify", path, "--samples", "300", "--no-adversarial", "--jobs", "1", "--quiet"])
    assert rc in (0, 1) and "Traceback" not in err, out + err
    assert "on the true closed loop" in out
    rc, out, err = run(capsys, ["simulate", path, "--out-dir", tmp_path / "sim", *SIM_FAST])
    assert rc == 0, out + err
    assert "plant differs" not in out
    # a flag changes the plant, not the controller's model
    rc, out, err = run(capsys, ["simulate", path, "--out-dir", tmp_path / "sim2", "--damping", "0.2", *SIM_FAST])
    assert rc == 0, out + err
    assert "plant differs from the design's robot" in out and "damping: 0.2" in out
    # a lock that changes the joints is refused, naming both
    rc, _, err = run(capsys, ["simulate", path, "--out-dir", tmp_path / "sim3", "--lock", "j2,finger_joint1",
                              *SIM_FAST])
    assert_user_error(rc, err, "the design is for j1, j2")


def test_simulate_states_its_settings(arm3_design, capsys, tmp_path):
    """Rate, initial state (the stated default), torque limits (on), the level set in words, units."""
    path = arm3_design[0]
    if not ctpdc.load_design(path).certified:
        pytest.skip("the design is not certified")
    rc, out, err = run(capsys, ["simulate", path, "--out-dir", tmp_path / "sim", *SIM_FAST])
    assert rc == 0, out + err
    assert "control rate 1000 Hz" in out
    assert "q(0) = q_d(0) - e(0) with e(0) = 0.05 rad or m per joint ([simulate] initial_error)" in out
    assert "torque limits: the URDF's effort limits [50, 50, 50] N·m or N" in out
    m = re.search(r"level set V\(ē\) = ēᵀ P ē <= c = ([0-9.e+-]+);.* V\(ē0\) = ([0-9.e+-]+): e0 (inside|outside)", out)
    assert m, out
    assert (float(m.group(2)) <= float(m.group(1))) == (m.group(3) == "inside")
    for unit in ("[rad or m]", "[N·m or N]", "[s]"):
        assert unit in out
    assert "‖‖" not in out and "Noise noise" not in out
    rc, out, err = run(capsys, ["simulate", path, "--out-dir", tmp_path / "sim2", "--no-torque-limits",
                                "--initial-error", "0.1", *SIM_FAST])
    assert rc == 0, out + err
    assert "torque limits: off" in out and "e(0) = 0.1 rad" in out


# -- config keys -------------------------------------------------------------------------------

def test_config_lists_every_key_with_type_default_unit(capsys):
    from ctpdc.config import config_keys

    rc, out, _ = run(capsys, ["config"])
    assert rc == 0
    for k in config_keys():
        assert f"  {k.key}: {k.type}" in out, k
    assert "alpha: a finite number >= 0 [1/s], default 0.5: decay rate" in out
    assert "armature: a number or a list of non-negative finite numbers [kg·m² or kg]" in out


def test_config_example_is_a_valid_config_at_the_defaults(capsys):
    """Each key of `ctpdc config --example`, uncommented on its own, parses to the dataclass default."""
    from ctpdc.config import config_keys, parse_config

    rc, text, _ = run(capsys, ["config", "--example"])
    assert rc == 0
    base = text.replace("\n[robot]\n", '\n[robot]\nname = "rr"\n', 1)
    parse_config(base)
    checked = 0
    for k in config_keys():
        line = f"# {k.key} = "
        if k.default is None or not k.section or (k.section == "simulate.trajectory" and k.key != "kind"):
            continue  # a trajectory's parameters belong to its kind (checked in test_config.py)
        lines = base.split("\n")
        start = lines.index(f"[{k.section}]")
        i = next(j for j in range(start, len(lines)) if lines[j].startswith(line))
        lines[i] = lines[i][2:]
        cfg = parse_config("\n".join(lines))
        obj = cfg
        for part in k.section.split("."):
            obj = getattr(obj, part)
        expected = "effort_limits" if k.key == "saturation" else k.default
        assert getattr(obj, k.key) == expected, k
        checked += 1
    assert checked >= 30


# -- progress a log can show -------------------------------------------------------------------

def test_progress_off_a_terminal_shows_each_stage_and_the_solver(tmp_path):
    """`ctpdc design` with stderr to a file: one line per stage with the elapsed time, a solver
    iteration line, and heartbeats (interval shortened by CTPDC_PROGRESS_INTERVAL)."""
    log = tmp_path / "log.txt"
    env = dict(os.environ, MPLBACKEND="Agg", CTPDC_PROGRESS_INTERVAL="0.2")
    with open(log, "w") as f:
        p = subprocess.run([sys.executable, "-m", "ctpdc", "design", "rr", "--samples", "4096",
                            "--verify-samples", "500", "--jobs", "1", "--out", str(tmp_path / "d.json")],
                           cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=f, text=True, timeout=300)
    assert p.returncode == 0, p.stdout + log.read_text()
    text = log.read_text()
    stamp = r"^\[\s*\d+\.\d s\] "
    for stage in ("bounds: p = 7 scheduled parameters", "mass model: ", r"solve \(CLARABEL\): vertex/descriptor",
                  "verify: 500 states"):
        assert re.search(stamp + stage, text, re.M), (stage, text)
    assert re.search(stamp + r"solve \(CLARABEL\): Clarabel iteration \d+, primal cost", text, re.M), text
    assert "Traceback" not in text


def test_progress_log_heartbeat_and_terminal_mode():
    import time

    from ctpdc.parallel import ProgressLog, current_log

    buf = io.StringIO()
    log = ProgressLog("lines", stream=buf, interval=0.05)
    with log.stage("work"):
        assert current_log() is log
        time.sleep(0.3)
        log.done("finished")
    assert current_log() is None
    lines = buf.getvalue().splitlines()
    assert any("work: " in ln and "still running" in ln for ln in lines), lines
    assert re.match(r"^\[\s*\d+\.\d s\] work: finished \(0\.\d s\)$", lines[-1]), lines
    term = ProgressLog("terminal", interval=0.05)
    with term.stage("work"):
        term.progress("iteration 3")
        time.sleep(0.1)
        term.done("ok")
    quiet = io.StringIO()
    off = ProgressLog("off", stream=quiet)
    with off.stage("work"):
        off.done("ok")
    assert quiet.getvalue() == ""
