"""The URDF gate: a corpus of bad files generated here, each refused with its specific
one-line message (file, element, field), fast, without opening any other file."""

from __future__ import annotations

import math
import os
import signal
import sys
import time

import numpy as np
import pinocchio as pin
import pytest
import yourdfpy  # noqa: F401  (imported before auditing: module files are not the gate's opens)
from lxml import etree
from scipy.spatial.transform import Rotation

import ctpdc
from ctpdc.errors import URDFError
from ctpdc.robot import urdf as gate
from ctpdc.robot.drives import FileDrive
from ctpdc.robot.registry import builtin_robots, example_robot_data_dir, get_entry

# -- audit: every file Python opens while a load runs ------------------------
_OPENED: list = []
_ACTIVE = [False]


def _audit(event, args):
    if _ACTIVE[0] and event == "open" and isinstance(args[0], (str, bytes, os.PathLike)):
        _OPENED.append(os.path.realpath(os.fsdecode(args[0])))


sys.addaudithook(_audit)


class _Audit:
    def __enter__(self):
        _OPENED.clear()
        _ACTIVE[0] = True
        return _OPENED

    def __exit__(self, *exc):
        _ACTIVE[0] = False
        return False


@pytest.fixture(autouse=True)
def _no_hang():
    """Fail (instead of hanging) if a case takes more than 10 s."""
    def boom(*_):
        raise TimeoutError("the gate took more than 10 s")
    old = signal.signal(signal.SIGALRM, boom)
    signal.alarm(10)
    yield
    signal.alarm(0)
    signal.signal(signal.SIGALRM, old)


# -- a valid two-joint arm, and edits of it ---------------------------------
BASE = """<?xml version="1.0" encoding="UTF-8"?>
<robot name="arm">
  <link name="base">
    <visual><geometry><mesh filename="{mesh}"/></geometry></visual>
  </link>
  <link name="link1">
    <inertial><origin xyz="0.1 0 0" rpy="0 0 0"/><mass value="1.0"/>
      <inertia ixx="0.01" ixy="0" ixz="0" iyy="0.02" iyz="0" izz="0.02"/></inertial>
    <visual><geometry><mesh filename="package://arm/meshes/link1.stl"/></geometry></visual>
    <collision><geometry><mesh filename="{mesh}"/></geometry></collision>
  </link>
  <link name="link2">
    <inertial><origin xyz="0.2 0 0" rpy="0 0 0"/><mass value="0.5"/>
      <inertia ixx="0.005" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/></inertial>
  </link>
  <joint name="j1" type="revolute">
    <parent link="base"/><child link="link1"/>
    <origin xyz="0 0 0.1" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-1.5" upper="1.5" effort="10" velocity="2"/>
    <dynamics damping="0.1" friction="0"/>
  </joint>
  <joint name="j2" type="revolute">
    <parent link="link1"/><child link="link2"/>
    <origin xyz="0.4 0 0" rpy="1.5707963267948966 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-2" upper="2" effort="5" velocity="3"/>
  </joint>
</robot>
"""

J2_LIMIT = '<limit lower="-2" upper="2" effort="5" velocity="3"/>'
L1_INERTIA = '<inertia ixx="0.01" ixy="0" ixz="0" iyy="0.02" iyz="0" izz="0.02"/>'
L2_INERTIA = '<inertia ixx="0.005" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/>'
STRAY_JOINT = """  <joint name="j3" type="fixed"><parent link="{p}"/><child link="{c}"/></joint>
</robot>"""


def base(tmp_path) -> str:
    mesh = tmp_path / "mesh.stl"
    mesh.write_text("solid x\nendsolid x\n")
    return BASE.format(mesh=mesh)


def edit(old, new, count=1):
    def make(tmp_path):
        text = base(tmp_path)
        assert old in text, old
        return text.replace(old, new, count)
    return make


def prepend(head):
    return lambda tmp_path: base(tmp_path).replace('<?xml version="1.0" encoding="UTF-8"?>\n',
                                                   '<?xml version="1.0"?>\n' + head + "\n")


def chain(n_moving, n_fixed=0, n_links=None):
    """A serial chain: ``n_fixed`` fixed joints then ``n_moving`` revolute joints."""
    def make(tmp_path):
        parts = ['<robot name="chain">', '<link name="l0"/>']
        total = n_fixed + n_moving
        for i in range(1, total + 1):
            parts.append(f'<link name="l{i}"><inertial><origin xyz="0.05 0 0"/><mass value="0.1"/>'
                         '<inertia ixx="1e-4" iyy="1e-4" izz="1e-4" ixy="0" ixz="0" iyz="0"/></inertial></link>')
            if i <= n_fixed:
                parts.append(f'<joint name="j{i}" type="fixed"><parent link="l{i - 1}"/><child link="l{i}"/>'
                             '<origin xyz="0.01 0 0"/></joint>')
            else:
                parts.append(f'<joint name="j{i}" type="revolute"><parent link="l{i - 1}"/><child link="l{i}"/>'
                             '<origin xyz="0.1 0 0"/><axis xyz="0 0 1"/>'
                             '<limit lower="-1" upper="1" effort="1" velocity="1"/></joint>')
        for k in range(total + 1, (n_links or 0)):
            parts.append(f'<link name="x{k}"/><joint name="jx{k}" type="fixed"><parent link="l0"/>'
                         f'<child link="x{k}"/></joint>')
        parts.append("</robot>")
        return "\n".join(parts)
    return make


def billion_laughs(tmp_path):
    ents = '<!ENTITY lol0 "lol">' + "".join(
        f'<!ENTITY lol{i} "' + f"&lol{i - 1};" * 10 + '">' for i in range(1, 10))
    return base(tmp_path).replace('<?xml version="1.0" encoding="UTF-8"?>',
                                  f'<?xml version="1.0"?>\n<!DOCTYPE robot [{ents}]>').replace(
        '<robot name="arm">', '<robot name="&lol9;">')


def huge(tmp_path):
    return base(tmp_path) + "<!--" + "x" * gate.MAX_BYTES + "-->"


def many_tags(tmp_path):
    return base(tmp_path).replace("</robot>", "<gazebo/>" * (gate.MAX_TAGS + 1) + "</robot>")


def a_directory(tmp_path):
    d = tmp_path / "dir.urdf"
    d.mkdir()
    return d


def a_fifo(tmp_path):
    p = tmp_path / "fifo.urdf"
    os.mkfifo(p)
    return p


def link_to_directory(tmp_path):
    d = tmp_path / "real_dir"
    d.mkdir()
    p = tmp_path / "link.urdf"
    p.symlink_to(d)
    return p


def latin1(tmp_path):
    return base(tmp_path).replace('<robot name="arm">', '<robot name="bras">\n<!-- d\u00e9j\u00e0 -->').encode("latin-1")


def mimic(tmp_path, leader="j1"):
    return base(tmp_path).replace(J2_LIMIT, J2_LIMIT + f'<mimic joint="{leader}" multiplier="2" offset="0"/>')


def mimic_cycle(tmp_path):
    return mimic(tmp_path).replace('<dynamics damping="0.1" friction="0"/>',
                                   '<dynamics damping="0.1" friction="0"/><mimic joint="j2"/>')


def drive(actuator, joint="j1", extra=""):
    """BASE with a transmission giving Drake's drive extensions (check 7)."""
    block = (f'<transmission name="t"><joint name="{joint}"/><actuator name="m">{actuator}</actuator>{extra}'
             '</transmission>\n</robot>')
    return lambda tmp_path: base(tmp_path).replace('<robot name="arm">', '<robot name="arm" '
                                                   'xmlns:drake="http://drake.mit.edu">').replace("</robot>", block)


ROTOR = '<drake:rotor_inertia value="1e-4"/>'


# (id, builder, element, field, phrase, load options)
CASES = [
    ("malformed_xml", edit('<link name="link2">', '<link name="link2>'), "line", "XML", "malformed XML", {}),
    ("unclosed_tag", edit("</robot>", ""), "line", "XML", "malformed XML", {}),
    ("billion_laughs", billion_laughs, "document", "DOCTYPE", "DOCTYPE or entity", {}),
    ("external_entity_file", prepend('<!DOCTYPE robot [<!ENTITY x SYSTEM "file:///etc/passwd">]>'),
     "document", "DOCTYPE", "not allowed", {}),
    ("external_entity_http", prepend('<!DOCTYPE robot [<!ENTITY x SYSTEM "http://127.0.0.1:9/x">]>'),
     "document", "DOCTYPE", "not allowed", {}),
    ("external_dtd", prepend('<!DOCTYPE robot SYSTEM "/etc/passwd">'), "document", "DOCTYPE", "not allowed", {}),
    ("parameter_entity", prepend('<!DOCTYPE robot [<!ENTITY % p SYSTEM "file:///etc/passwd"> %p;]>'),
     "document", "DOCTYPE", "not allowed", {}),
    ("non_utf8", latin1, "document", "encoding", "not valid UTF-8", {}),
    ("declared_latin1", lambda t: base(t).replace('encoding="UTF-8"', 'encoding="ISO-8859-1"'),
     "document", "encoding", "declares encoding", {}),
    ("root_not_robot", lambda t: '<?xml version="1.0"?>\n<sdf version="1.6"><model name="m"/></sdf>\n',
     "document", "root", "root element is <sdf>", {}),
    ("robot_without_name", edit('<robot name="arm">', "<robot>"), "robot", "@name", "has no name", {}),
    ("missing_child_link", edit('<child link="link2"/>', '<child link="nowhere"/>'),
     "joint 'j2'", "child/@link", "link 'nowhere' does not exist", {}),
    ("missing_parent_link", edit('<parent link="base"/>', '<parent link="bse"/>'),
     "joint 'j1'", "parent/@link", "link 'bse' does not exist", {}),
    ("joint_without_child", edit('<child link="link2"/>', ''), "joint 'j2'", "child/@link", "missing", {}),
    ("cycle_no_root", edit("</robot>", STRAY_JOINT.format(p="link2", c="base")), "robot", "joint", "cycle", {}),
    ("cycle_beside_tree", edit("</robot>", '<link name="a"/><link name="b"/>'
                                           '<joint name="ab" type="fixed"><parent link="a"/><child link="b"/></joint>'
                                           '<joint name="ba" type="fixed"><parent link="b"/><child link="a"/></joint>'
                                           "</robot>"),
     "joint '", "parent/@link", "form a cycle through links", {}),
    ("self_loop", edit('<child link="link2"/>', '<child link="link1"/>'), "joint 'j2'", "child/@link",
     "its own parent", {}),
    ("two_parents", edit("</robot>", STRAY_JOINT.format(p="base", c="link2")), "link 'link2'", "parent",
     "two parent joints, 'j2' and 'j3'", {}),
    ("two_roots", edit("</robot>", '<link name="stray"/></robot>'), "robot", "link", "2 root links", {}),
    ("duplicate_link", edit("</robot>", '<link name="link1"/></robot>'), "link 'link1'", "@name",
     "two links have this name", {}),
    ("duplicate_joint", edit('<joint name="j2"', '<joint name="j1"'), "joint 'j1'", "@name",
     "two joints have this name", {}),
    ("nan_origin", edit('<origin xyz="0 0 0.1" rpy="0 0 0"/>', '<origin xyz="0 nan 0.1" rpy="0 0 0"/>'),
     "joint 'j1'", "origin/@xyz", "'nan' is not a finite decimal number", {}),
    ("inf_rpy", edit('rpy="1.5707963267948966 0 0"', 'rpy="inf 0 0"'), "joint 'j2'", "origin/@rpy",
     "'inf' is not a finite", {}),
    ("overflow_mass", edit('<mass value="1.0"/>', '<mass value="1e999"/>'), "link 'link1'",
     "inertial/mass/@value", "'1e999' is not finite", {}),
    ("absurd_mass", edit('<mass value="1.0"/>', '<mass value="1e300"/>'), "link 'link1'",
     "inertial/mass/@value", "larger in magnitude than", {}),
    ("nan_inertia", edit(L2_INERTIA, L2_INERTIA.replace('ixx="0.005"', 'ixx="NaN"')), "link 'link2'",
     "inertial/inertia/@ixx", "not a finite decimal number", {}),
    ("inf_velocity", edit('velocity="3"', 'velocity="inf"'), "joint 'j2'", "limit/@velocity", "not a finite", {}),
    ("nan_damping", edit('damping="0.1"', 'damping="nan"'), "joint 'j1'", "dynamics/@damping", "not a finite", {}),
    ("nan_axis", edit('<axis xyz="0 0 1"/>', '<axis xyz="0 0 nan"/>'), "joint 'j1'", "axis/@xyz", "not a finite", {}),
    ("two_numbers_xyz", edit('<origin xyz="0.4 0 0"', '<origin xyz="0.4 0"'), "joint 'j2'", "origin/@xyz",
     "expected 3 numbers", {}),
    ("python_float_syntax", edit('<mass value="0.5"/>', '<mass value="0_5"/>'), "link 'link2'",
     "inertial/mass/@value", "not a finite decimal number", {}),
    ("negative_mass", edit('<mass value="1.0"/>', '<mass value="-1.0"/>'), "link 'link1'",
     "inertial/mass/@value", "negative mass", {}),
    ("zero_mass_moving", edit('<mass value="0.5"/>', '<mass value="0"/>'), "link 'link2'", "inertial/mass",
     "moves with joint 'j2' but has no mass", {}),
    ("no_inertial_moving", edit("""    <inertial><origin xyz="0.2 0 0" rpy="0 0 0"/><mass value="0.5"/>
      """ + L2_INERTIA + "</inertial>\n", ""), "link 'link2'", "inertial/mass", "has no mass", {}),
    ("inertial_without_mass", edit('<mass value="0.5"/>', ''), "link 'link2'", "inertial/mass",
     "without <mass>", {}),
    ("not_psd_inertia", edit(L1_INERTIA, L1_INERTIA.replace('ixx="0.01"', 'ixx="-0.01"')), "link 'link1'",
     "inertial/inertia", "not positive semidefinite", {}),
    ("triangle_inequality", edit(L1_INERTIA, L1_INERTIA.replace('izz="0.02"', 'izz="0.05"')), "link 'link1'",
     "inertial/inertia", "triangle inequality", {}),
    ("zero_inertia_without_override", edit(L2_INERTIA, L2_INERTIA.replace("0.005", "0").replace("0.01", "0")),
     "link 'link2'", "inertial/inertia", "not positive definite", {}),
    ("lower_above_upper", edit(J2_LIMIT, '<limit lower="2" upper="-2" effort="5" velocity="3"/>'),
     "joint 'j2'", "limit/@lower, limit/@upper", "lower 2 >= upper -2", {}),
    ("lower_equals_upper", edit(J2_LIMIT, '<limit lower="0" upper="0" effort="5" velocity="3"/>'),
     "joint 'j2'", "limit/@lower, limit/@upper", "lower 0 >= upper 0", {}),
    ("zero_velocity", edit('velocity="3"', 'velocity="0"'), "joint 'j2'", "limit/@velocity",
     "velocity limit is 0", {}),
    ("negative_velocity", edit('velocity="3"', 'velocity="-3"'), "joint 'j2'", "limit/@velocity",
     "negative velocity limit", {}),
    ("zero_effort", edit('effort="10"', 'effort="0"'), "joint 'j1'", "limit/@effort", "effort limit is 0", {}),
    ("missing_effort", edit('effort="10" ', ''), "joint 'j1'", "limit/@effort", "effort limit is missing", {}),
    ("no_limit_element", edit(J2_LIMIT, ""), "joint 'j2'", "limit", "without <limit>", {}),
    ("two_limit_elements", edit(J2_LIMIT, J2_LIMIT * 2), "joint 'j2'", "limit", "2 <limit> elements", {}),
    ("negative_damping", edit('damping="0.1"', 'damping="-0.1"'), "joint 'j1'", "dynamics/@damping",
     "negative damping", {}),
    ("zero_axis", edit('<axis xyz="0 0 1"/>', '<axis xyz="0 0 0"/>'), "joint 'j1'", "axis/@xyz", "zero axis", {}),
    ("floating_joint", edit('<joint name="j1" type="revolute">', '<joint name="j1" type="floating">'),
     "joint 'j1'", "@type", "'floating'", {}),
    ("planar_joint", edit('<joint name="j2" type="revolute">', '<joint name="j2" type="planar">'),
     "joint 'j2'", "@type", "'planar'", {}),
    ("unknown_joint_type", edit('<joint name="j2" type="revolute">', '<joint name="j2" type="ball">'),
     "joint 'j2'", "@type", "unknown joint type 'ball'", {}),
    ("mimic_unknown_leader", lambda t: mimic(t, "nope"), "joint 'j2'", "mimic/@joint",
     "mimics joint 'nope', which does not exist", {}),
    ("mimic_cycle", mimic_cycle, "joint 'j1'", "mimic/@joint", "mimic joints form a cycle", {}),
    ("mimic_locked_outside_limits", mimic, "joint 'j2'", "mimic", "2.8 is outside its limits",
     {"lock_joints": {"j1": 1.4}}),
    ("drive_outside_actuator", drive("", extra=ROTOR), "transmission 't'", "actuator", "inside the transmission's",
     {}),
    ("drive_unknown_joint", drive(ROTOR, joint="j9"), "transmission 't'", "joint/@name", "'j9' does not exist", {}),
    ("drive_negative_rotor", drive('<drake:rotor_inertia value="-1"/>'), "transmission 't'",
     "actuator/drake:rotor_inertia/@value", "negative rotor inertia", {}),
    ("drive_nan_gear", drive('<drake:gear_ratio value="nan"/>'), "transmission 't'",
     "actuator/drake:gear_ratio/@value", "not a finite", {}),
    ("drive_two_rotor_values", drive(ROTOR * 2), "transmission 't'", "actuator/drake:rotor_inertia",
     "2 <drake:rotor_inertia> elements", {}),
    ("drive_twice_for_a_joint", lambda t: drive(ROTOR)(t).replace("</robot>", '<transmission name="u"><joint '
     f'name="j1"/><actuator name="m2">{ROTOR}</actuator></transmission></robot>'), "transmission 'u'",
     "joint/@name", "has a drive in another transmission too", {}),
    ("drive_of_a_fixed_joint", lambda t: drive(ROTOR, joint="j3")(t).replace("</robot>", STRAY_JOINT.format(
     p="link2", c="tip").replace("</robot>", '<link name="tip"/></robot>')), "transmission 't'", "joint/@name",
     "'j3' is not a moving joint", {}),
    ("all_fixed", edit('type="revolute"', 'type="fixed"', 2), "robot", "joint", "no moving joint", {}),
    ("lock_outside_limits", lambda t: base(t), "joint 'j2'", "lock_joints", "outside the limits",
     {"lock_joints": {"j2": 3.0}}),
    ("huge_file", huge, "", "", "more than the", {}),
    ("too_many_tags", many_tags, "document", "size", "markup characters", {}),
    ("too_many_links", chain(2, n_links=gate.MAX_LINKS + 1), "robot", "link",
     f"{gate.MAX_LINKS + 1} links", {}),
    ("too_deep", chain(1, n_fixed=gate.MAX_DEPTH), "link 'l257'", "depth",
     f"more than {gate.MAX_DEPTH} joints from the root", {}),
    ("too_many_dof", chain(gate.MAX_DOF + 1), "robot", "joint", f"{gate.MAX_DOF + 1} moving joints", {}),
    ("directory", a_directory, "", "", "is a directory", {}),
    ("fifo", a_fifo, "", "", "is a FIFO", {}),
    ("symlink_to_directory", link_to_directory, "", "", "is a directory", {}),
]


def _write(tmp_path, made):
    if isinstance(made, os.PathLike):
        return made
    path = tmp_path / "robot.urdf"
    if isinstance(made, str):
        path.write_text(made, encoding="utf-8")
    else:
        path.write_bytes(made)
    return path


def _refuse(path, opts):
    t0 = time.perf_counter()
    with _Audit() as opened, pytest.raises(URDFError) as info:
        ctpdc.load_robot(path, **opts)
    elapsed = time.perf_counter() - t0
    return info.value, elapsed, set(opened)


@pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])
def test_bad_file_is_refused_with_its_message(tmp_path, monkeypatch, case):
    _, make, element, fld, phrase, opts = case
    path = _write(tmp_path, make(tmp_path))
    built = []
    monkeypatch.setattr(pin, "buildModelFromXML", lambda *a, **k: built.append(1))  # never reached
    err, elapsed, opened = _refuse(path, opts)
    msg = str(err)
    assert "\n" not in msg
    assert msg.startswith(f"{path}: "), msg
    assert err.element.startswith(element), (err.element, msg)
    assert err.field == fld, (err.field, msg)
    assert phrase in err.problem, msg
    assert err.hint, msg  # says what would fix it
    assert isinstance(err, ctpdc.InputError) and err.exit_code == 2
    assert elapsed < 10.0
    assert not built, "the gate let the file reach Pinocchio"
    assert opened <= {os.path.realpath(path)}, opened


# -- valid files ------------------------------------------------------------

def test_base_arm_loads_with_the_file_masses_and_opens_no_mesh(tmp_path):
    path = _write(tmp_path, base(tmp_path))
    with _Audit() as opened:
        robot = ctpdc.load_robot(path)
    assert set(opened) == {os.path.realpath(path)}
    assert robot.n == 2 and robot.joint_names == ("j1", "j2")
    total = sum(robot.model.inertias[i].mass for i in range(robot.model.njoints))
    assert total == pytest.approx(1.0 + 0.5, rel=1e-12)  # the numbers written in BASE
    np.testing.assert_allclose(robot.q_lower, [-1.5, -2.0])
    np.testing.assert_allclose(robot.v_limit, [2.0, 3.0])
    np.testing.assert_allclose(robot.damping, [0.1, 0.0])
    assert "mesh" not in robot.xml and "visual" not in robot.xml


def test_every_builtin_loads_without_opening_other_files():
    example_robot_data_dir()  # locating the package reads its metadata once (cached): not part of a load
    for name in builtin_robots():
        entry = get_entry(name)
        t0 = time.perf_counter()
        with _Audit() as opened:
            robot = ctpdc.load_robot(name)
        assert time.perf_counter() - t0 < 10.0
        assert robot.n >= 1
        assert set(opened) <= {os.path.realpath(entry.path)}, (name, opened)


def test_each_registry_override_is_needed():
    """Every allow entry in the registry is required: without it the file is refused."""
    needing = {name: e.allow for name, e in builtin_robots().items() if e.allow}
    assert needing == {"rr": ("point_masses",), "double_pendulum": ("missing_limits",)}
    for name, allow in needing.items():
        entry = get_entry(name)
        for a in allow:
            with pytest.raises(URDFError) as info:
                gate.read_urdf(entry.path, allow=[x for x in allow if x != a], lock=())
            assert ("allow=['%s']" % a) in str(info.value), str(info.value)
        assert entry.notes  # the reason is written in the registry


def test_point_masses_override_keeps_mass_positive(tmp_path):
    zero_inertia = L2_INERTIA.replace("0.005", "0").replace("0.01", "0")
    path = _write(tmp_path, edit(L2_INERTIA, zero_inertia)(tmp_path))
    robot = ctpdc.load_robot(path, allow=["point_masses"])
    assert robot.n == 2
    path = _write(tmp_path, edit(L2_INERTIA, zero_inertia)(tmp_path).replace('<mass value="0.5"/>',
                                                                           '<mass value="0"/>'))
    with pytest.raises(URDFError, match="no mass"):
        ctpdc.load_robot(path, allow=["point_masses"])


def test_massless_link_between_joints_needs_its_override(tmp_path):
    text = base(tmp_path).replace('<mass value="1.0"/>', '<mass value="0"/>').replace(
        L1_INERTIA, L1_INERTIA.replace("0.01", "0").replace("0.02", "0"))
    path = _write(tmp_path, text)
    with pytest.raises(URDFError, match="massless_links"):
        ctpdc.load_robot(path)
    robot = ctpdc.load_robot(path, allow=["massless_links"])
    assert robot.check_mass_matrix(samples=20) > 0


def test_missing_limits_override_needs_load_limits(tmp_path):
    path = _write(tmp_path, edit(J2_LIMIT, '<limit lower="0" upper="0" effort="0" velocity="0"/>')(tmp_path))
    with pytest.raises(URDFError, match="no usable position limits"):
        ctpdc.load_robot(path, allow=["missing_limits"])
    robot = ctpdc.load_robot(path, allow=["missing_limits"], position_limits=[[-1, 1], [-2, 2]],
                             velocity_limits=[1, 1])
    np.testing.assert_allclose(robot.q_upper, [1, 2])


def test_unknown_override_is_refused(tmp_path):
    path = _write(tmp_path, base(tmp_path))
    with pytest.raises(URDFError, match="valid: massless_links, missing_limits, point_masses"):
        ctpdc.load_robot(path, allow=["point_mass"])


def test_locked_mimic_joint_loads_and_matches_the_full_model(tmp_path):
    path = _write(tmp_path, mimic(tmp_path))
    locked = ctpdc.load_robot(path, lock_joints={"j2": 0.7})
    full = ctpdc.load_robot(_write_named(tmp_path, "full.urdf", base(tmp_path)))
    assert locked.n == 1
    for q1 in (-1.0, 0.2, 1.3):
        np.testing.assert_allclose(locked.mass_matrix([q1])[0, 0], full.mass_matrix([q1, 0.7])[0, 0], rtol=1e-12)
        np.testing.assert_allclose(locked.gravity_torque([q1])[0], full.gravity_torque([q1, 0.7])[0], atol=1e-12)


def test_drake_transmissions_give_the_armature_and_ros_ones_are_not_read(tmp_path):
    gear = ROTOR + '<drake:gear_ratio value="50"/>'
    checked = gate.read_urdf(_write(tmp_path, drive(gear)(tmp_path)))
    assert checked.drives["j1"].armature == pytest.approx(1e-4 * 50 ** 2, rel=1e-15)
    assert checked.drives["j1"].damping == 0.1 and checked.drives["j1"].friction == 0.0
    assert checked.drives["j2"] == FileDrive()  # nothing in the file: no value, not a zero
    robot = ctpdc.load_robot(_write(tmp_path, drive(gear)(tmp_path)))
    np.testing.assert_allclose(robot.armature, [0.25, 0.0], rtol=1e-15)
    ros = ('<transmission name="r"><type>transmission_interface/SimpleTransmission</type><joint name="other">'
           '<hardwareInterface>EffortJointInterface</hardwareInterface></joint><actuator name="a">'
           '<mechanicalReduction>50</mechanicalReduction></actuator></transmission>\n</robot>')
    robot = ctpdc.load_robot(_write(tmp_path, base(tmp_path).replace("</robot>", ros)))
    np.testing.assert_array_equal(robot.armature, [0.0, 0.0])


def _write_named(tmp_path, name, text):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_continuous_joint_becomes_an_angle_in_its_range(tmp_path):
    text = edit('<joint name="j2" type="revolute">', '<joint name="j2" type="continuous">')(tmp_path)
    text = text.replace(J2_LIMIT, '<limit effort="5" velocity="3"/>')
    robot = ctpdc.load_robot(_write(tmp_path, text), continuous_range=(-2.5, 2.5))
    assert robot.nq == robot.nv == 2
    np.testing.assert_allclose([robot.q_lower[1], robot.q_upper[1]], [-2.5, 2.5])


def test_lumped_body_matches_the_parallel_axis_theorem(tmp_path):
    # link2 (1 kg, diag(a) at its origin) with link2b (2 kg, diag(b)) fixed 0.3 m along x:
    # m = 3, com = 0.2 x, I_c = diag(a + b) + (1 * 0.2^2 + 2 * 0.1^2) diag(0, 1, 1)
    text = base(tmp_path).replace('<origin xyz="0.2 0 0" rpy="0 0 0"/><mass value="0.5"/>',
                                  '<origin xyz="0 0 0" rpy="0 0 0"/><mass value="1.0"/>')
    text = text.replace("</robot>", """<link name="link2b"><inertial><origin xyz="0 0 0"/><mass value="2"/>
      <inertia ixx="0.03" ixy="0" ixz="0" iyy="0.02" iyz="0" izz="0.02"/></inertial></link>
      <link name="tip"/>
      <joint name="jb" type="fixed"><parent link="link2"/><child link="link2b"/><origin xyz="0.3 0 0"/></joint>
      <joint name="jt" type="fixed"><parent link="link2b"/><child link="tip"/></joint>
    </robot>""")
    path = _write(tmp_path, text)
    checked = gate.read_urdf(path)
    body = next(b for b in checked.bodies if b.joint == "j2")
    assert body.links[0] == "link2" and set(body.links) == {"link2", "link2b", "tip"}
    assert body.mass == pytest.approx(3.0)
    np.testing.assert_allclose(body.com, [0.2, 0, 0], atol=1e-15)
    expected = np.diag([0.005 + 0.03, 0.01 + 0.02, 0.01 + 0.02]) + (0.04 + 0.02) * np.diag([0, 1, 1])
    np.testing.assert_allclose(body.inertia, expected, atol=1e-15)
    robot = ctpdc.load_robot(path)  # check_built_model agrees with Pinocchio's lumping
    Y = robot.model.inertias[robot.model.getJointId("j2")]
    np.testing.assert_allclose(Y.inertia, expected, atol=1e-12)


def test_check_built_model_catches_a_dropped_inertial(tmp_path):
    checked = gate.read_urdf(_write(tmp_path, base(tmp_path)))
    gate.check_built_model(checked, pin.buildModelFromXML(checked.xml))  # agrees
    root = etree.fromstring(checked.xml.encode())
    link2 = next(el for el in root.findall("link") if el.get("name") == "link2")
    link2.remove(link2.find("inertial"))  # what urdfdom does with an inertial it cannot read
    dropped = pin.buildModelFromXML(etree.tostring(root).decode())
    with pytest.raises(URDFError) as info:
        gate.check_built_model(checked, dropped)
    assert "link 'link2'" in str(info.value) and "Pinocchio built mass 0 kg" in str(info.value)
    root = etree.fromstring(checked.xml.encode())
    root.find("joint/limit").set("velocity", "7.0")
    with pytest.raises(URDFError, match=r"joint 'j1', limit/@velocity: Pinocchio built 7.0"):
        gate.check_built_model(checked, pin.buildModelFromXML(etree.tostring(root).decode()))


def test_rpy_conversion_matches_scipy_and_round_trips():
    rng = np.random.default_rng(7)
    angles = [rng.uniform(-math.pi, math.pi, 3) for _ in range(50)]
    angles += [np.array([0.3, math.pi / 2, -0.4]), np.array([0.3, -math.pi / 2, 1.1])]  # gimbal lock
    for rpy in angles:
        R = gate._rpy_matrix(rpy)
        np.testing.assert_allclose(R, Rotation.from_euler("xyz", rpy).as_matrix(), atol=1e-14)  # extrinsic x, y, z
        np.testing.assert_allclose(gate._rpy_matrix(gate._matrix_rpy(R)), R, atol=1e-12)


def test_chains_at_the_bounds_load_and_beyond_are_refused_fast(tmp_path):
    t0 = time.perf_counter()
    robot = ctpdc.load_robot(_write_named(tmp_path, "dof.urdf", chain(gate.MAX_DOF)(tmp_path)))
    assert robot.n == gate.MAX_DOF
    deep = ctpdc.load_robot(_write_named(tmp_path, "deep.urdf", chain(1, n_fixed=gate.MAX_DEPTH - 1)(tmp_path)))
    assert deep.n == 1
    assert time.perf_counter() - t0 < 10.0
    t0 = time.perf_counter()
    with pytest.raises(URDFError, match="moving joints"):
        ctpdc.load_robot(_write_named(tmp_path, "dof2.urdf", chain(gate.MAX_DOF + 1)(tmp_path)))
    assert time.perf_counter() - t0 < 2.0


# -- the XML parser itself (defence in depth behind the DOCTYPE refusal) -------

def test_parser_never_loads_an_external_dtd_or_entity(tmp_path):
    target = tmp_path / "target.dtd"
    target.write_text("this is not a DTD <!ENTITY &&& ")  # loading it would be a parse error
    for doc in (f'<!DOCTYPE robot SYSTEM "{target}"><robot name="a"><link/></robot>',
                f'<!DOCTYPE robot [<!ENTITY % p SYSTEM "{target}"> %p;]><robot name="a"><link/></robot>',
                f'<!DOCTYPE robot [<!ENTITY x SYSTEM "file://{target}">]><robot name="a"><link>&x;</link></robot>',
                '<!DOCTYPE robot SYSTEM "http://127.0.0.1:9/robot.dtd"><robot name="a"><link/></robot>'):
        root = etree.fromstring(('<?xml version="1.0"?>' + doc).encode(), gate.make_parser())
        assert root.tag == "robot"
        assert not (root[0].text or "").strip()  # no entity text was substituted


def test_parser_refuses_malformed_xml_and_entity_amplification():
    with pytest.raises(etree.XMLSyntaxError):  # no recovery mode
        etree.fromstring(b'<robot name="a"><link name="x></robot>', gate.make_parser())
    ents = '<!ENTITY a0 "lol">' + "".join(f'<!ENTITY a{i} "' + f"&a{i - 1};" * 10 + '">' for i in range(1, 10))
    doc = f'<?xml version="1.0"?><!DOCTYPE r [{ents}]><robot name="a"><link>&a9;</link></robot>'.encode()
    t0 = time.perf_counter()
    try:
        root = etree.fromstring(doc, gate.make_parser())
        assert len(etree.tostring(root)) < 10_000  # not expanded
    except etree.XMLSyntaxError:
        pass
    assert time.perf_counter() - t0 < 1.0


def test_random_corruptions_load_or_give_one_line_urdf_errors(tmp_path):
    """Seeded corruptions of BASE (values replaced, elements or characters deleted): every
    one loads with finite, positive definite dynamics or is refused with a URDFError."""
    import random
    import re

    rng = random.Random(2024)
    tokens = ["0", "-1", "1e308", "1e-320", "nan", "", " ", "a", "1 2", "1 2 3 4", "-0", '"', "<",
              "&amp;", "base", "link1", "link2", "fixed", "continuous", "prismatic", "floating"]
    text0 = base(tmp_path)
    outcomes = {"loaded": 0, "refused": 0}
    t0 = time.perf_counter()
    for it in range(300):
        t = text0
        for _ in range(rng.randint(1, 3)):
            op = rng.random()
            values = [m.span() for m in re.finditer(r'"[^"]*"', t)]
            tags = [m.span() for m in re.finditer(r"<[a-z]+[^<>]*/>", t)]
            if op < 0.6 and values:
                a, b = rng.choice(values)
                t = t[:a + 1] + rng.choice(tokens) + t[b - 1:]
            elif op < 0.8 and tags:
                a, b = rng.choice(tags)
                t = t[:a] + t[b:]
            else:
                i = rng.randrange(len(t))
                t = t[:i] + t[i + rng.randint(1, 20):]
        path = _write_named(tmp_path, f"f{it}.urdf", t)
        with _Audit() as opened:
            try:
                robot = ctpdc.load_robot(path)
            except URDFError as err:
                assert "\n" not in str(err) and str(err).startswith(str(path))
                outcomes["refused"] += 1
                continue
            finally:
                assert set(opened) <= {os.path.realpath(path)}
        assert robot.check_mass_matrix(samples=5) > 0
        assert np.all(np.isfinite(robot.nonlinear_effects(np.zeros(robot.n), np.ones(robot.n))))
        outcomes["loaded"] += 1
    assert outcomes["loaded"] > 10 and outcomes["refused"] > 100, outcomes
    assert time.perf_counter() - t0 < 10.0
