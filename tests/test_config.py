"""Scenario configs: the built-in files, the schema's errors, CLI overrides."""

from __future__ import annotations

import dataclasses
import inspect
import math
import os

import numpy as np
import pytest

import ctpdc
from ctpdc import config as cfgmod
from ctpdc.config import builtin_configs, load_config, parse_config
from ctpdc.errors import ConfigError

MINIMAL = '[robot]\nname = "rr"\n'


def _err(text, match, tmp_path=None):
    with pytest.raises(ConfigError) as info:
        parse_config(text, source="x.toml")
    msg = str(info.value)
    assert "\n" not in msg and msg.startswith("x.toml: "), msg
    assert match in msg, msg
    assert isinstance(info.value, ctpdc.InputError) and info.value.exit_code == 2
    return msg


# -- built-in configs ----------------------------------------------------------

def test_one_builtin_config_per_robot_and_the_paper_first():
    names = builtin_configs()
    assert "rr_paper" in names
    for robot in ctpdc.builtin_robots():
        if robot != "rr":
            assert robot in names, robot


@pytest.mark.parametrize("name", sorted(builtin_configs()))
def test_builtin_config_loads_and_fits_its_robot(robots, name):
    c = load_config(builtin_configs()[name])
    robot = robots[c.robot.name]
    c.check_robot(robot)
    assert c.design.alpha >= 0 and c.bench.alpha is not None
    if c.design.law == "torque":  # an input bound in N·m for the paper's law
        assert c.bench.mu > 0, name
    else:  # the acceleration-law scenarios bound the modes by the rate, not u by mu
        assert c.design.mu is None and c.bench.mu is None, name
    t = c.simulate.trajectory
    if t.kind == "sines":  # sample the trajectory itself (not the analytic range the code uses)
        ts = np.linspace(0, c.simulate.t_final, 4001)[:, None]
        center, amp, w, ph = (np.broadcast_to(np.asarray(x, float), (robot.n,))
                              for x in (t.center, t.amplitude, t.omega, t.phase))
        q = center + amp * np.sin(w * ts + ph)
        v = amp * w * np.cos(w * ts + ph)
        assert np.all(q >= robot.q_lower) and np.all(q <= robot.q_upper), name
        assert np.all(np.abs(v) <= robot.v_limit), name
        q0, v0 = np.asarray(c.simulate.q0), np.asarray(c.simulate.v0)
        assert np.all(q0 >= robot.q_lower) and np.all(q0 <= robot.q_upper), name
        assert np.all(np.abs(v0) <= robot.v_limit), name


#: The arms whose configs are designs for their interface's rate (issue #15), and that rate [Hz].
RATE_ARMS = {"panda": 1000.0, "ur5": 500.0, "xarm7": 1000.0, "kinova": 1000.0}


@pytest.mark.parametrize("name", sorted(RATE_ARMS))
def test_rate_arm_config_designs_for_its_rate_over_the_trajectorys_tube(name):
    """Acceleration law, cube, roa (or min_gain), the registry's rate (not written in the file), the tube
    |e| <= 0.1, |ė| <= 0.5 around the sines' whole range, and an initial error inside the tube."""
    from ctpdc.scenario import design_options, load_scenario

    sc = load_scenario(name)
    c = sc.config
    assert c.design.rate is None and c.simulate.control_rate == RATE_ARMS[name]
    opts = design_options(sc)
    assert (opts.law, opts.formulation, opts.rate) == ("acceleration", "cube", RATE_ARMS[name])
    # roa, except for objective min_gain with the paper's noise (the config says why: roa makes its bound loose)
    assert opts.roa or (opts.objective == "min_gain" and opts.gain_noise_v[0] == pytest.approx(np.sqrt(5 / 6), rel=1e-5))
    assert opts.alpha == c.bench.alpha and opts.alpha >= 2.0
    d = sc.domain
    assert d.is_tube and np.all(d.e_max == 0.1) and np.all(d.edot_max == 0.5)
    t = c.simulate.trajectory  # the desired range over a whole period: center ± amplitude, ± amplitude·ω
    center, amp, w = (np.asarray(x, float) for x in (t.center, t.amplitude, t.omega))
    np.testing.assert_allclose(d.qd_lower, center - amp, atol=1e-6)
    np.testing.assert_allclose(d.qd_upper, center + amp, atol=1e-6)
    np.testing.assert_allclose(d.vd_upper, amp * w, atol=1e-6)
    np.testing.assert_allclose(d.vd_lower, -amp * w, atol=1e-6)
    n = sc.robot.n
    assert np.all(np.abs(sc.e0[:n]) <= d.e_max) and np.all(np.abs(sc.e0[n:]) <= d.edot_max)
    np.testing.assert_allclose(np.abs(sc.e0[:n]), 0.05, atol=1e-3)


def test_tube_covers_a_whole_period_whatever_the_run_length():
    """Kinova's slowest sine has a period of 2π/0.4189 = 15 s > t_final = 10 s: the tube still holds
    its whole range, and a shorter run (the bench's) gives the same tube."""
    from ctpdc.scenario import load_scenario, task_times

    sc = load_scenario("kinova")
    assert task_times(sc.config)[-1] == pytest.approx(2 * math.pi / 0.4189)
    short = load_scenario("kinova", overrides={"simulate.t_final": 4.0})
    for f in ("qd_lower", "qd_upper", "vd_lower", "vd_upper"):
        np.testing.assert_array_equal(getattr(short.domain, f), getattr(sc.domain, f))
    np.testing.assert_allclose(sc.domain.qd_upper - sc.domain.qd_lower, 1.2, atol=1e-6)


def test_rr_paper_config_is_the_papers_example():
    c = load_config(builtin_configs()["rr_paper"])
    assert (c.robot.name, c.design.alpha, c.design.mu) == ("rr", 0.5, 200.0)
    assert c.domain.q_lower == (-math.pi, -math.pi) and c.domain.v_upper == (5.0, 5.0)
    assert c.simulate.trajectory.kind == "paper" and c.simulate.noise.kind == "paper"
    # ē(0) from q(0), v(0) and the paper's trajectory at t = 0 (DESIGN.md §8, closed form here)
    qd0 = np.array([0.0, -0.3 * math.cos(math.pi / 4)])
    vd0 = np.array([2 / math.pi + 2 / math.pi, 0.5 + 1.8 * math.sin(math.pi / 4)])
    e0 = np.concatenate([qd0 - np.array(c.design.q0), vd0 - np.array(c.design.v0)])
    np.testing.assert_allclose(e0, [-1, -1.2121, -2.7268, -2.2272], atol=1e-4)
    theorem1 = load_config(builtin_configs()["rr_paper_theorem1"])
    assert (theorem1.design.formulation, theorem1.design.inertia) == ("paper", "ignore")


def test_config_is_frozen_and_data_only():
    c = parse_config(MINIMAL)
    with pytest.raises(dataclasses.FrozenInstanceError):
        c.design.alpha = 2.0  # type: ignore[misc]
    src = inspect.getsource(cfgmod)
    for bad in ("eval(", "exec(", "pickle", "yaml.load", "__import__", "importlib.import_module"):
        assert bad not in src, bad
    c = parse_config('[robot]\nurdf = "__import__(\'os\').system(\'false\')"\n')
    assert "__import__" in c.robot.urdf  # just a string


# -- errors --------------------------------------------------------------------

@pytest.mark.parametrize("text, match", [
    ('[robot]\nname = "rr"\n[design]\nalpah = 0.5\n', "[design] alpah: unknown key (did you mean 'alpha'?"),
    ('[robot]\nname = "rr"\n[desing]\nalpha = 0.5\n', "desing: unknown section (did you mean 'design'?"),
    ('[robot]\nname = "rr"\n[design]\nalpha = -1\n', "[design] alpha: must be a finite number >= 0 [1/s], got -1 (e.g. alpha = 0.5)"),
    ('[robot]\nname = "rr"\n[design]\nalpha = "fast"\n', "[design] alpha: must be a finite number >= 0 [1/s], got 'fast'"),
    ('[robot]\nname = "rr"\n[design]\nalpha = nan\n', "[design] alpha: must be a finite number"),
    ('[robot]\nname = "rr"\n[design]\nmu = inf\nq0 = [1.0, 1.0]\nv0 = [0.0, 0.0]\n', "[design] mu: must be a finite number > 0"),
    ('[robot]\nname = "rr"\n[design]\nmu = 0\nq0 = [1.0, 1.0]\nv0 = [0.0, 0.0]\n', "[design] mu: must be a finite number > 0"),
    ('[robot]\nname = "rr"\n[bounds]\nsamples = true\n', "[bounds] samples: must be an integer >= 1, got true"),
    ('[robot]\nname = "rr"\n[bounds]\nsamples = 1.5\n', "[bounds] samples: must be an integer >= 1, got 1.5"),
    ('[robot]\nname = "rr"\n[verify]\nadversarial = 1\n', "[verify] adversarial: must be true or false, got 1"),
    ('[robot]\nname = "rr"\n[design]\nformulation = "vertx"\n', "[design] formulation: must be one of 'auto', 'paper', 'vertex', 'cube', got 'vertx' (did you mean 'vertex'?"),
    ('[robot]\nname = "rr"\n[design]\nsolver = "mosek"\n', "[design] solver: must be one of 'CLARABEL', 'SCS'"),
    ('[robot]\nname = "rr"\nurdf = "a.urdf"\n', "[robot] name: give exactly one of name"),
    ('[robot]\nlock = ["x"]\n', "[robot] name: give exactly one of name"),
    ('[robot]\nname = "ur55"\n', "[robot] name: unknown built-in robot 'ur55' (did you mean 'ur5'?"),
    ('[domain]\nkind = "box"\n', "robot: missing section"),
    ('schema = 2\n[robot]\nname = "rr"\n', "schema: this ctpdc reads schema 1, the file has 2"),
    ('[robot]\nname = "rr"\nallow = ["point_mass"]\n', "[robot] allow: unknown override 'point_mass' (did you mean 'point_masses'?"),
    ('[robot]\nname = "rr"\nlock = { q2 = "up" }\n', "[robot] lock: joint 'q2': the lock value must be a finite number"),
    ('[robot]\nname = "rr"\ngravity = [0.0, -9.81]\n', "[robot] gravity: must be a list of 3 finite numbers"),
    ('[robot]\nname = "rr"\nvelocity_limits = [1.0, -1.0]\n', "[robot] velocity_limits: must be a list of positive finite numbers [rad/s or m/s]; entry 2 is -1.0"),
    ('[robot]\nname = "rr"\nposition_limits = [[1.0, -1.0]]\n', "[robot] position_limits: entry 1 must be [lower, upper] with finite lower < upper"),
    ('[robot]\nname = "rr"\n[domain]\nkind = "tube"\n', "[domain] e_max: a tube domain needs e_max and edot_max"),
    ('[robot]\nname = "rr"\n[domain]\ne_max = 0.5\n', "[domain] e_max: only used by a tube domain"),
    ('[robot]\nname = "rr"\n[domain]\nq_lower = [1.0, 0.0]\nq_upper = [0.0, 1.0]\n', "[domain] q_upper: entry 1: q_lower 1 >= q_upper 0"),
    ('[robot]\nname = "rr"\n[design]\nmu = 200.0\n', "[design] mu: an input bound needs the initial error"),
    ('[robot]\nname = "rr"\n[design]\ne0 = [0.0, 0.0, 0.0, 0.0]\nq0 = [1.0, 1.0]\nv0 = [0.0, 0.0]\n', "[design] e0: give either e0 or the initial state"),
    ('[robot]\nname = "rr"\n[design]\nq0 = [1.0, 1.0]\n', "[design] v0: q0 and v0 go together"),
    ('[robot]\nname = "rr"\n[design]\nlaw = "torque"\nformulation = "paper"\n',
     "[design] formulation: 'paper' is Theorem 1 as printed"),
    ('[robot]\nname = "rr"\n[simulate]\nt_final = 1.0\ndt = 2.0\n', "[simulate] dt: step 2 s is not smaller than t_final 1 s"),
    ('[robot]\nname = "rr"\n[simulate]\ndt = 0.01\ncontrol_rate = 1000.0\n', "[simulate] control_rate: 1000 Hz is faster than the plant step"),
    ('[robot]\nname = "rr"\n[simulate.trajectory]\nkind = "sines"\ncenter = 0.0\n', "[simulate.trajectory] amplitude: kind = 'sines' needs amplitude"),
    ('[robot]\nname = "rr"\n[simulate.trajectory]\nkind = "paper"\nduration = 2.0\n', "[simulate.trajectory] duration: not a parameter of kind = 'paper'"),
    ('[robot]\nname = "rr"\n[simulate.trajectory]\nkind = "spline"\n', "[simulate.trajectory] kind: must be one of 'paper', 'sines', 'quintic'"),
    ('[robot]\nname = "rr"\n[simulate.trajectory]\nomgea = 1.0\n', "[simulate.trajectory] omgea: unknown key (did you mean 'omega'?"),
    ('[robot]\nname = "rr"\n[simulate.noise]\nkind = "gaussian"\n', "[simulate.noise] level: gaussian noise needs its standard deviation"),
    ('[robot]\nname = "rr"\n[simulate]\nnoise = "pink"\n', "[simulate] noise: must be one of 'none', 'paper', 'gaussian'"),
    ('[robot]\nname = "rr"\n[simulate]\nmismatch = 0\n', "[simulate] mismatch: must be a finite number > 0"),
    ('[robot]\nname = "rr"\n[simulate]\nsaturation = [1.0, 0.0]\n', "[simulate] saturation: must be a positive number or a list of positive finite numbers"),
    ('[robot]\nname = "rr"\n[run]\nn_jobs = 0\n', "[run] n_jobs: must be an integer >= 1, got 0"),
    ('[robot]\nname = "rr"\n[design]\nalpha = 0.5\nalpha = 0.6\n', "not valid TOML"),
    ('[robot\nname = "rr"\n', "not valid TOML"),
    ('[robot]\nname = "rr"\ndesign = 3\n', "[robot] design: unknown key"),
    ('[robot]\nname = "rr"\n[simulate]\ntrajectory = "paper"\n', "[simulate] trajectory: must be a table [simulate.trajectory]"),
])
def test_bad_config_names_the_field(text, match):
    _err(text, match)


def test_file_errors_name_the_file(tmp_path):
    with pytest.raises(ConfigError, match="no such config file"):
        load_config(tmp_path / "missing.toml")
    with pytest.raises(ConfigError, match="not a regular file"):
        load_config(tmp_path)
    fifo = tmp_path / "fifo.toml"
    os.mkfifo(fifo)
    with pytest.raises(ConfigError, match="not a regular file"):  # and no hang
        load_config(fifo)
    bad = tmp_path / "latin.toml"
    bad.write_bytes('[robot]\nname = "d\u00e9j\u00e0"\n'.encode("latin-1"))
    with pytest.raises(ConfigError, match=f"{bad}: not valid UTF-8 at byte"):
        load_config(bad)
    big = tmp_path / "big.toml"
    big.write_text(MINIMAL + "#" * cfgmod.MAX_CONFIG_BYTES)
    with pytest.raises(ConfigError, match="more than the"):
        load_config(big)
    wrong = tmp_path / "wrong.toml"
    wrong.write_text(MINIMAL + "[design]\nalpha = -1\n")
    with pytest.raises(ConfigError, match=rf"^{wrong}: \[design\] alpha: must be"):
        load_config(wrong)


def test_check_robot_checks_lengths_and_the_trajectory(robots):
    rr = robots["rr"]
    c = parse_config(MINIMAL + "[simulate]\nq0 = [1.0, 1.0, 1.0]\nv0 = [0.0, 0.0, 0.0]\n", source="x.toml")
    with pytest.raises(ConfigError, match=r"x.toml: \[simulate\] q0: needs 2 values for rr \(n = 2\), got 3"):
        c.check_robot(rr)
    c = parse_config(MINIMAL + '[simulate.trajectory]\nkind = "sines"\ncenter = 0.0\namplitude = [3.5, 0.1]\n'
                     'omega = 1.0\n', source="x.toml")
    with pytest.raises(ConfigError, match="desired position of joint 1 .* leaves the domain"):
        c.check_robot(rr)
    c = parse_config(MINIMAL + '[simulate.trajectory]\nkind = "quintic"\nq_start = [0.0, 0.0]\n'
                     'q_end = [3.0, 0.0]\nduration = 0.5\n', source="x.toml")
    with pytest.raises(ConfigError, match="desired velocity of joint 1"):  # 15/8 * 3 / 0.5 = 11.25 > 5
        c.check_robot(rr)
    c = parse_config(MINIMAL + '[simulate.trajectory]\nkind = "quintic"\nq_start = [0.0, 0.0]\n'
                     'q_end = [3.0, 0.0]\nduration = 2.0\n', source="x.toml")
    c.check_robot(rr)  # 15/8 * 3 / 2 = 2.81 <= 5
    panda = robots["panda"]
    with pytest.raises(ConfigError, match="'paper' is the paper's 2-joint trajectory"):
        parse_config('[robot]\nname = "panda"\n').check_robot(panda)


def test_quintic_peak_speed_bound_is_attained():
    # s(τ) = 10τ³ − 15τ⁴ + 6τ⁵: the peak of ds/dτ over [0, 1] is 15/8, sampled here
    tau = np.linspace(0, 1, 100001)
    ds = 30 * tau**2 - 60 * tau**3 + 30 * tau**4
    t = cfgmod.TrajectoryConfig(kind="quintic", q_start=(0.0,), q_end=(2.0,), duration=4.0)
    _, _, vmax = cfgmod.trajectory_range(t, 1)
    assert vmax[0] == pytest.approx(ds.max() * 2.0 / 4.0, rel=1e-9)


# -- overrides -----------------------------------------------------------------

def test_merged_overrides_win_and_are_validated(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text(MINIMAL + "[design]\nalpha = 0.5\nsolver = \"scs\"\n[run]\nquiet = false\n")
    c = load_config(path)
    assert c.design.solver == "SCS"
    m = c.merged({"design.alpha": 0.8, "run": {"quiet": True, "n_jobs": None}, "simulate.noise": "paper"})
    assert (m.design.alpha, m.run.quiet, m.run.n_jobs, m.simulate.noise.kind) == (0.8, True, None, "paper")
    assert c.design.alpha == 0.5  # the original is unchanged
    with pytest.raises(ConfigError, match=r"^command line: \[design\] alpha: must be a finite number >= 0"):
        c.merged({"design.alpha": -2})
    with pytest.raises(ConfigError, match=r"command line: \[design\] alhpa: unknown option \(did you mean 'alpha'"):
        c.merged({"design.alhpa": 1.0})
    with pytest.raises(ConfigError, match=r"command line: desgn: unknown section \(did you mean 'design'"):
        c.merged({"desgn.alpha": 1.0})
    with pytest.raises(ConfigError, match=r"\+ command line: \[design\] mu: an input bound needs"):
        c.merged({"design.mu": 100.0})
    m = c.merged({"robot.urdf": "other.urdf"})  # replaces the name
    assert m.robot.name is None and m.robot.urdf == str(tmp_path.cwd() / "other.urdf")
    m = c.merged({"robot.lock": {"q2": 0.3}})
    assert m.robot.load_kwargs()["lock_joints"] == {"q2": 0.3}


def test_relative_urdf_is_taken_from_the_config_folder(tmp_path):
    (tmp_path / "sub").mkdir()
    path = tmp_path / "sub" / "c.toml"
    path.write_text('[robot]\nurdf = "arm.urdf"\nallow = ["point_masses"]\n')
    c = load_config(path)
    assert c.robot.source == str((tmp_path / "sub" / "arm.urdf").resolve())
    assert c.robot.load_kwargs()["allow"] == ("point_masses",)


def test_config_drives_load_robot():
    c = parse_config('[robot]\nname = "rr"\nvelocity_limits = [2.0, 3.0]\ngravity = [0.0, 0.0, 0.0]\n')
    r = ctpdc.load_robot(c.robot.source, **c.robot.load_kwargs())
    assert r.v_limit.tolist() == [2.0, 3.0]
    np.testing.assert_allclose(r.nonlinear_effects(np.array([0.3, 0.2]), np.zeros(2)), 0.0, atol=1e-14)
    c = parse_config('[robot]\nname = "rr"\nlock = { q2 = 0.5 }\n')
    assert ctpdc.load_robot(c.robot.source, **c.robot.load_kwargs()).n == 1


def test_for_robot_fills_a_trajectory_inside_the_limits(robots):
    for name in ("panda", "ur5", "twodofs", "so101"):
        robot = robots[name]
        c = parse_config(f'[robot]\nname = "{name}"\n').for_robot(robot)
        t = c.simulate.trajectory
        assert t.kind == "sines"
        ts = np.linspace(0, 30, 6001)[:, None]
        q = np.asarray(t.center) + np.asarray(t.amplitude) * np.sin(np.asarray(t.omega) * ts)
        v = np.asarray(t.amplitude) * np.asarray(t.omega) * np.cos(np.asarray(t.omega) * ts)
        assert np.all(q >= robot.q_lower) and np.all(q <= robot.q_upper), name
        assert np.all(np.abs(v) <= 0.4 * robot.v_limit + 1e-12), name
    rr = parse_config(MINIMAL).for_robot(robots["rr"])
    assert rr.simulate.trajectory.kind == "paper"
    explicit = parse_config('[robot]\nname = "panda"\n[simulate.trajectory]\nkind = "paper"\n')
    with pytest.raises(ConfigError, match="2-joint trajectory"):
        explicit.for_robot(robots["panda"])
