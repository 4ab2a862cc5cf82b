"""Strict URDF parsing (the gate in front of every model ctpdc builds).

The file is read by ctpdc itself (bounded size, strict UTF-8 XML, no DOCTYPE,
no entities, no network, no recovery mode) and only then handed to yourdfpy's
object model, which is used to inspect limits and joint types and to rewrite
the file (continuous joints become revolute angle coordinates). Pinocchio is
fed the rewritten XML string, never the original path, and no mesh is opened.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from lxml import etree

from ..errors import URDFError

__all__ = ["CheckedURDF", "read_urdf", "ALLOW", "MAX_BYTES"]

#: Largest URDF accepted [bytes].
MAX_BYTES = 8 * 1024 * 1024

#: Gate overrides a caller may opt into (``allow=`` of :func:`read_urdf`).
ALLOW = {
    "point_masses": "moving links may have zero rotational inertia (point masses)",
}


@dataclass(frozen=True)
class CheckedURDF:
    """A URDF that passed the gate.

    ``xml`` is the rewritten file (continuous joints as revolute with the
    given range) that Pinocchio builds from; ``urdf`` is the yourdfpy object
    model of it; ``link_masses`` maps each link with an inertial to its mass
    [kg] as written in the file.
    """

    path: Path
    xml: str
    urdf: object
    link_masses: dict = field(default_factory=dict)
    continuous_joints: tuple = ()
    locked: tuple = ()


def _strict_parse(path: Path, data: bytes):
    head = data[:4096].lower()
    if b"<!doctype" in data.lower() or b"<!entity" in head:
        raise URDFError(path, "document", "DOCTYPE", "DOCTYPE or entity declarations are not allowed",
                        "remove the <!DOCTYPE ...> block; URDF needs none")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise URDFError(path, "document", "encoding", f"not valid UTF-8 at byte {exc.start}",
                        "save the file as UTF-8") from None
    parser = etree.XMLParser(resolve_entities=False, no_network=True, recover=False,
                             load_dtd=False, dtd_validation=False, huge_tree=False,
                             remove_comments=True, remove_pis=True)
    try:
        root = etree.fromstring(text.encode("utf-8"), parser=parser)
    except etree.XMLSyntaxError as exc:
        line = getattr(exc, "lineno", None)
        raise URDFError(path, f"line {line}" if line else "document", "XML",
                        f"malformed XML: {exc.msg if hasattr(exc, 'msg') else exc}",
                        "fix the XML syntax") from None
    if root.tag != "robot":
        raise URDFError(path, "document", "root", f"root element is <{root.tag}>, expected <robot>",
                        "a URDF file has a single <robot> root")
    return root


def _axis_transform(joint_type: str, axis, value: float) -> np.ndarray:
    """4x4 motion of a 1-dof joint at ``value`` [rad or m] about/along ``axis``."""
    a = np.asarray(axis if axis is not None else (1.0, 0.0, 0.0), float)
    a = a / np.linalg.norm(a)
    T = np.eye(4)
    if joint_type == "prismatic":
        T[:3, 3] = value * a
    else:
        K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
        T[:3, :3] = np.eye(3) + math.sin(value) * K + (1 - math.cos(value)) * K @ K
    return T


def read_urdf(path, *, allow=(), continuous_range=(-math.pi, math.pi), lock=()) -> CheckedURDF:
    """Read and check the URDF at ``path``; raise :class:`URDFError` if refused.

    ``continuous_range`` [rad] is the range given to continuous joints, which
    are rewritten as revolute joints (an angle coordinate, nq = nv).
    ``lock`` is a sequence of (joint name, value or None): each becomes a
    fixed joint at that value (None: 0 clipped into the joint's limits).
    """
    import yourdfpy

    path = Path(path)
    unknown = set(allow) - set(ALLOW)
    if unknown:
        raise URDFError(path, "", "allow", f"unknown override(s) {sorted(unknown)}",
                        f"valid: {', '.join(sorted(ALLOW))}")
    if not path.is_file():
        raise URDFError(path, "", "", "no such file", "check the path")
    size = path.stat().st_size
    if size > MAX_BYTES:
        raise URDFError(path, "", "", f"file is {size} bytes, more than the {MAX_BYTES} accepted",
                        "is this really a URDF?")
    root = _strict_parse(path, path.read_bytes())
    try:
        robot = yourdfpy.URDF._parse_robot(xml_element=root)
    except (KeyError, ValueError, TypeError, AttributeError) as exc:
        raise URDFError(path, "robot", "", f"cannot read the URDF structure ({exc!r})",
                        "check required attributes (name, link, type)") from None
    lo, hi = continuous_range
    continuous = []
    for joint in robot.joints:
        if joint.type == "continuous":
            continuous.append(joint.name)
            joint.type = "revolute"
            if joint.limit is None:
                joint.limit = yourdfpy.Limit(effort=0.0, velocity=0.0, lower=lo, upper=hi)
            else:
                joint.limit.lower, joint.limit.upper = lo, hi
    by_name = {j.name: j for j in robot.joints}
    locked = []
    for jname, value in lock:
        j = by_name.get(jname)
        if j is None or j.type not in ("revolute", "prismatic"):
            movable = [k for k, jj in by_name.items() if jj.type in ("revolute", "prismatic")]
            raise URDFError(path, f"joint {jname!r}", "lock_joints",
                            "no such revolute or prismatic joint to lock",
                            f"movable joints: {', '.join(movable)}")
        x = 0.0 if value is None else float(value)
        if value is None and j.limit is not None and j.limit.lower is not None and j.limit.upper is not None \
                and j.limit.lower < j.limit.upper:
            x = min(max(x, j.limit.lower), j.limit.upper)
        origin = np.eye(4) if j.origin is None else np.asarray(j.origin, float)
        j.origin = origin @ _axis_transform(j.type, j.axis, x)
        j.type = "fixed"
        j.mimic = None
        locked.append((jname, x))
    model = yourdfpy.URDF(robot=robot, build_scene_graph=False, load_meshes=False,
                          filename_handler=lambda fname: fname)  # never resolve or open meshes
    masses = {l.name: float(l.inertial.mass) for l in robot.links
              if l.inertial is not None and l.inertial.mass is not None}
    xml = model.write_xml_string().decode("utf-8")
    return CheckedURDF(path=path, xml=xml, urdf=model, link_masses=masses,
                       continuous_joints=tuple(continuous), locked=tuple(locked))
