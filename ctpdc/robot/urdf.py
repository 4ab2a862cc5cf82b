"""Strict URDF reading: the gate in front of every model ctpdc builds.

URDFs come from anywhere, and the usual parsers accept broken files silently
(urdfdom drops a bad inertial with a log line, recovery modes turn bad markup
into names, deep chains exhaust memory). So ctpdc reads and checks the file
itself, in this order, and refuses it with a one-line :class:`URDFError`
naming the file, the element and the field, and saying what would fix it:

1. the file: a regular file (not a directory, device, FIFO or a link to one),
   at most :data:`MAX_BYTES`, opened without blocking and read once;
2. the XML: strict UTF-8, no DOCTYPE and no entity (so no billion laughs and
   no external entity), no recovery mode, no network, a ``<robot name=...>``
   root (an undeclared ``drake:`` prefix, which Drake accepts, is declared as
   Drake's namespace :data:`DRAKE_NS` before parsing);
3. the tree: unique link and joint names, every referenced link present, one
   parent per link, one root, no cycle, at most :data:`MAX_LINKS` links,
   depth at most :data:`MAX_DEPTH`, at most :data:`MAX_DOF` moving joints
   (Pinocchio's data grows like nv³: measured 20 MB at nv = 64, 1.1 GB at 256);
4. the numbers: every origin, axis, mass, inertia, limit, dynamics, mimic
   and drive value a finite decimal number of magnitude at most :data:`MAX_ABS`;
5. the joints: type revolute, continuous, prismatic or fixed (floating and
   planar are refused), a non-zero axis, lower < upper, positive velocity and
   effort limits, damping and friction >= 0; a ``<mimic>`` joint (ctpdc's
   coordinates are independent, and Pinocchio's ABA refuses mimic joints) is
   locked: at multiplier · x + offset when its leader is locked at x (inside
   its own limits), at its default (0 clipped into its limits) with a note
   when the leader moves; it must name an existing moving joint, no cycle;
6. the bodies: each moving body (the child link of a moving joint with every
   link rigidly fixed to it, lumped as Pinocchio does) has a positive mass
   and a positive definite rotational inertia, and each of its links has a
   physically valid inertia (positive semidefinite, triangle inequality on
   the principal moments);
7. the drives: a ``<transmission>`` that gives Drake's ``drake:rotor_inertia``
   or ``drake:gear_ratio`` has them inside its one ``<actuator>``, at most one
   of each, each with a finite ``value`` (rotor inertia >= 0), and names one
   moving joint of the file, which no other such transmission names; the
   joint's armature is rotor_inertia · gear_ratio² (Drake's reflected
   inertia; defaults 0 and 1). Other transmissions (ROS control) are not
   read. A drive of a locked joint has no effect and is dropped.

Overrides are explicit (``allow=``, see :data:`ALLOW`). No file name inside
the URDF is ever resolved or opened (meshes are not even read): Pinocchio is
given a canonical XML string that ctpdc writes from the checked values (links
with their inertials, joints), and :func:`check_built_model` then compares
the masses, centres of mass, inertias and limits Pinocchio built with the
file's, so that nothing is dropped or misread silently. The drive values
(check 7 and ``<dynamics>``) are returned in :attr:`CheckedURDF.drives`; the
robot model applies them (Pinocchio's URDF parser reads no transmission).
"""

from __future__ import annotations

import math
import os
import re
import stat
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from lxml import etree

from ..errors import Literal, Setting, URDFError
from .drives import FileDrive

__all__ = [
    "CheckedURDF", "BodyInertia", "read_urdf", "DRAKE_NS", "check_built_model", "make_parser",
    "ALLOW", "MAX_BYTES", "MAX_TAGS", "MAX_LINKS", "MAX_DEPTH", "MAX_DOF", "MAX_ABS",
]

#: Largest URDF accepted [bytes].
MAX_BYTES = 8 * 1024 * 1024
#: Most markup characters ``<`` accepted (bounds the XML tree's memory before parsing).
MAX_TAGS = 200_000
#: Most ``<link>`` elements accepted.
MAX_LINKS = 512
#: Longest chain of joints from the root to a link.
MAX_DEPTH = 256
#: Most moving (revolute, continuous, prismatic) joints after locking.
MAX_DOF = 64
#: Relative tolerance of the inertia checks (eigenvalues, triangle inequality).
INERTIA_RTOL = 1e-6
#: Largest magnitude of any number read (finite but absurd values would overflow the dynamics).
MAX_ABS = 1e9
#: Drake's XML namespace (``drake:rotor_inertia``, ``drake:gear_ratio``).
DRAKE_NS = "http://drake.mit.edu"

#: Gate overrides a caller may opt into (``allow=`` of :func:`read_urdf`).
ALLOW = {
    "point_masses": "moving bodies may have zero rotational inertia (point masses); their mass must stay positive",
    "massless_links": "moving bodies may have zero mass and inertia (e.g. a link between two joints of a wrist); "
                      "M(q) > 0 is then only checked at sampled states",
    "missing_limits": "joints may lack position, velocity or effort limits (absent or all zero in <limit>): "
                      "position_limits / velocity_limits must then be given when loading",
}

_SUPPORTED = ("revolute", "continuous", "prismatic", "fixed")
_UNSUPPORTED = {
    "floating": "a floating base (6 dof, nq = 7 != nv = 6)",
    "planar": "a planar joint (3 dof, nq = 4 != nv = 3)",
}
_MOVING = ("revolute", "prismatic")  # after continuous joints are rewritten
_NUMBER = re.compile(r"[+-]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][+-]?\d+)?")


@dataclass(frozen=True)
class BodyInertia:
    """One moving body as Pinocchio lumps it: the child link of a moving joint
    with every link rigidly fixed to it.

    ``mass`` [kg]; ``com`` (3,) [m] and ``inertia`` (3, 3) [kg·m²] about the
    centre of mass, both in the child link's frame (= the joint frame).
    """

    joint: str
    links: tuple
    mass: float
    com: np.ndarray
    inertia: np.ndarray


@dataclass(frozen=True)
class CheckedURDF:
    """A URDF that passed the gate.

    ``xml`` is the canonical file ctpdc wrote from the checked values
    (continuous joints as revolute over ``continuous_range``, locked joints
    fixed, axes normalised, no visual or collision element) that Pinocchio
    builds from; ``urdf`` is the yourdfpy object model of it (no mesh loaded);
    ``link_masses`` maps each link with an inertial to its mass [kg] as
    written in the file; ``bodies`` the moving bodies (see
    :class:`BodyInertia`); ``total_mass`` the sum of all link masses [kg];
    ``joints`` the moving joints' names; ``joint_values`` maps each to
    (lower, upper, effort, velocity, damping, friction) as Pinocchio must
    hold them; ``fixed_joints`` lists (fixed joint, its child link);
    ``allow`` the overrides used; ``drives`` maps each moving joint to its
    :class:`~ctpdc.robot.drives.FileDrive` (what the file gives, check 7 and
    ``<dynamics>``); ``notes`` are one-line remarks for the user (mimic joints
    locked at their default).
    """

    path: Path
    xml: str
    urdf: object
    link_masses: dict = field(default_factory=dict)
    continuous_joints: tuple = ()
    locked: tuple = ()
    bodies: tuple = ()
    total_mass: float = 0.0
    root_link: str = ""
    joints: tuple = ()
    joint_values: dict = field(default_factory=dict)
    fixed_joints: tuple = ()
    allow: tuple = ()
    drives: dict = field(default_factory=dict)
    notes: tuple = ()


# --------------------------------------------------------------------------
# 1-2. file and XML
# --------------------------------------------------------------------------

def make_parser() -> etree.XMLParser:
    """The only XML parser ctpdc uses on a URDF: no entities, no DTD, no network, no recovery."""
    return etree.XMLParser(resolve_entities=False, no_network=True, recover=False, load_dtd=False,
                           dtd_validation=False, attribute_defaults=False, huge_tree=False,
                           remove_comments=True, remove_pis=True, encoding="utf-8")
    # Not collect_ids=False: with lxml 6.0 / libxml2 2.14 it makes libxml2 load
    # an external DTD subset (<!DOCTYPE robot SYSTEM "/some/file">) from disk.


def _read_bytes(path: Path) -> bytes:
    """The file's bytes, refusing anything but a bounded regular file (never blocks on a FIFO)."""
    try:
        st = os.stat(path)  # follows symbolic links: a link to a regular file is fine
    except FileNotFoundError:
        raise URDFError(path, "", "", "no such file", "check the path") from None
    except OSError as exc:
        raise URDFError(path, "", "", f"cannot read the file ({exc.strerror or exc})",
                        "check the path and its permissions") from None
    if not stat.S_ISREG(st.st_mode):
        kind = ("a directory" if stat.S_ISDIR(st.st_mode) else "a FIFO" if stat.S_ISFIFO(st.st_mode)
                else "a device" if stat.S_ISCHR(st.st_mode) or stat.S_ISBLK(st.st_mode)
                else "a socket" if stat.S_ISSOCK(st.st_mode) else "not a regular file")
        raise URDFError(path, "", "", f"is {kind}, not a regular file", "give the path of a .urdf file")
    if st.st_size > MAX_BYTES:
        raise URDFError(path, "", "", f"file is {st.st_size} bytes, more than the {MAX_BYTES} accepted",
                        "is this really a URDF? strip meshes or generated blocks from it")
    flags = os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0)
    try:
        fd = os.open(path, flags)
    except OSError as exc:
        raise URDFError(path, "", "", f"cannot open the file ({exc.strerror or exc})",
                        "check the path and its permissions") from None
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):  # replaced between stat and open
            raise URDFError(path, "", "", "is not a regular file", "give the path of a .urdf file")
        chunks, total = [], 0
        while True:
            chunk = os.read(fd, 1 << 20)
            if not chunk:
                break
            total += len(chunk)
            if total > MAX_BYTES:
                raise URDFError(path, "", "", f"file is more than the {MAX_BYTES} bytes accepted",
                                "is this really a URDF?")
            chunks.append(chunk)
    finally:
        os.close(fd)
    return b"".join(chunks)


_ROBOT_OPEN = re.compile(rb"<robot(?=[\s>/])")


def _declare_drake(data: bytes) -> bytes:
    """Declare Drake's namespace on ``<robot>`` when the file uses ``drake:`` without it (Drake accepts that)."""
    if b"drake:" not in data or b"xmlns:drake" in data:
        return data
    m = _ROBOT_OPEN.search(data)
    if m is None:
        return data
    return data[:m.end()] + b' xmlns:drake="' + DRAKE_NS.encode("ascii") + b'"' + data[m.end():]


def _strict_parse(path: Path, data: bytes):
    if b"<!DOCTYPE" in data or b"<!ENTITY" in data or b"<!doctype" in data.lower():
        raise URDFError(path, "document", "DOCTYPE", "DOCTYPE or entity declarations are not allowed",
                        "remove the <!DOCTYPE ...> block; a URDF needs none")
    try:
        data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise URDFError(path, "document", "encoding", f"not valid UTF-8 at byte {exc.start}",
                        "save the file as UTF-8") from None
    tags = data.count(b"<")
    if tags > MAX_TAGS:
        raise URDFError(path, "document", "size", f"{tags} markup characters '<', more than the {MAX_TAGS} accepted",
                        "is this really a URDF?")
    m = re.match(rb"\s*<\?xml[^>]*encoding\s*=\s*[\"']([^\"']+)", data.lstrip(b"\xef\xbb\xbf"))
    if m and m.group(1).decode("ascii", "replace").lower().replace("_", "-") not in ("utf-8", "utf8"):
        raise URDFError(path, "document", "encoding", f"declares encoding {m.group(1).decode('ascii', 'replace')!r}",
                        "save the file as UTF-8 and declare encoding=\"UTF-8\" (or nothing)")
    data = _declare_drake(data)
    try:
        root = etree.fromstring(data, parser=make_parser())
    except etree.XMLSyntaxError as exc:
        line = getattr(exc, "lineno", None)
        msg = str(getattr(exc, "msg", "") or exc).splitlines()[0] if str(exc) else "syntax error"
        raise URDFError(path, f"line {line}" if line else "document", "XML", f"malformed XML: {msg}",
                        "fix the XML syntax") from None
    if root is None:
        raise URDFError(path, "document", "XML", "empty document", "a URDF has a <robot> root")
    doc = root.getroottree().docinfo
    if doc.internalDTD is not None or doc.externalDTD is not None or doc.doctype:
        raise URDFError(path, "document", "DOCTYPE", "DOCTYPE or entity declarations are not allowed",
                        "remove the <!DOCTYPE ...> block; a URDF needs none")
    for el in root.iter():
        if not isinstance(el.tag, str):  # an entity reference survived
            raise URDFError(path, "document", "entity", "entity references are not allowed",
                            "write the text out in full")
    if root.tag != "robot":
        raise URDFError(path, "document", "root", f"root element is <{root.tag}>, expected <robot>",
                        "a URDF file has a single <robot name=\"...\"> root")
    if not (root.get("name") or "").strip():
        raise URDFError(path, "robot", "@name", "the <robot> element has no name",
                        "add name=\"...\" to <robot>")
    return root


# --------------------------------------------------------------------------
# 3-5. elements, numbers, joints
# --------------------------------------------------------------------------

@dataclass
class _Link:
    name: str
    mass: float | None = None
    com: np.ndarray | None = None      # (3,) in the link frame
    rot: np.ndarray | None = None      # (3, 3) inertial frame in the link frame
    inertia: np.ndarray | None = None  # (3, 3) about the com, in the inertial frame


@dataclass
class _Joint:
    name: str
    type: str
    parent: str
    child: str
    T: np.ndarray            # (4, 4) child frame in the parent frame at q = 0
    axis: np.ndarray         # (3,) unit
    lower: float | None = None
    upper: float | None = None
    effort: float | None = None
    velocity: float | None = None
    damping: float | None = None    # None: absent from the file
    friction: float | None = None
    mimic: str | None = None        # the leader's name
    mimic_multiplier: float = 1.0
    mimic_offset: float = 0.0


class _Ctx:
    """Where an error is (file and element), so messages name both."""

    def __init__(self, path):
        self.path = path

    def fail(self, element, fld, problem, hint="", settings=()):
        raise URDFError(self.path, element, fld, problem, hint, settings)


def allow_setting(*overrides) -> Setting:
    """The load option ``allow`` (gate overrides, :data:`ALLOW`) as an error's suggested setting."""
    return Setting("allow", list(overrides), "robot")


def limits_setting(which: str) -> Setting:
    """The load option ``position_limits`` or ``velocity_limits`` (config keys, no flag) as a setting."""
    return Setting(which, Literal("[[lower, upper], ...]" if which == "position_limits" else "[...]"), "robot",
                   flag=False)


def _one(ctx, el, tag, element, prefix=""):
    found = el.findall(tag)
    if len(found) > 1:
        ctx.fail(element, f"{prefix}{tag}", f"{len(found)} <{tag}> elements, at most one allowed",
                 f"keep a single <{tag}>")
    return found[0] if found else None


def _numbers(ctx, el, attr, count, element, fld, default=None):
    raw = el.get(attr)
    if raw is None:
        if default is None:
            ctx.fail(element, fld, "missing", f"add {attr}=\"...\"")
        return np.array(default, dtype=float)
    toks = raw.split()
    if len(toks) != count:
        ctx.fail(element, fld, f"expected {count} number{'s' if count > 1 else ''}, got {raw!r}",
                 f"write {count} decimal number{'s' if count > 1 else ''} separated by spaces")
    vals = []
    for t in toks:
        if not _NUMBER.fullmatch(t):
            ctx.fail(element, fld, f"{t!r} is not a finite decimal number", "write a number such as 0.25 or 1e-3")
        x = float(t)
        if not math.isfinite(x):
            ctx.fail(element, fld, f"{t!r} is not finite", "use a finite value")
        if abs(x) > MAX_ABS:
            ctx.fail(element, fld, f"{t!r} is larger in magnitude than the {MAX_ABS:g} accepted",
                     "check the units (SI: m, kg, rad, N, N m)")
        vals.append(x)
    return np.array(vals, dtype=float)


def _number(ctx, el, attr, element, fld, default=None):
    return float(_numbers(ctx, el, attr, 1, element, fld, None if default is None else [default])[0])


def _rpy_matrix(rpy) -> np.ndarray:
    """URDF convention: R = Rz(yaw) Ry(pitch) Rx(roll)."""
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                     [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                     [-sp, cp * sr, cp * cr]])


def _matrix_rpy(R) -> tuple[float, float, float]:
    """Inverse of :func:`_rpy_matrix` (any rotation, including pitch = ±π/2)."""
    c = math.hypot(R[0, 0], R[1, 0])
    if c > 1e-9:
        return math.atan2(R[2, 1], R[2, 2]), math.atan2(-R[2, 0], c), math.atan2(R[1, 0], R[0, 0])
    p = math.copysign(math.pi / 2, -R[2, 0])
    return math.atan2(-R[1, 2], R[1, 1]), p, 0.0


def _origin(ctx, el, element, prefix=""):
    o = _one(ctx, el, "origin", element, prefix)
    T = np.eye(4)
    if o is not None:
        T[:3, 3] = _numbers(ctx, o, "xyz", 3, element, f"{prefix}origin/@xyz", [0, 0, 0])
        T[:3, :3] = _rpy_matrix(_numbers(ctx, o, "rpy", 3, element, f"{prefix}origin/@rpy", [0, 0, 0]))
    return T


def _parse_link(ctx, el) -> _Link:
    name = el.get("name")
    if not (name or "").strip():
        ctx.fail(f"link at line {el.sourceline}", "@name", "link has no name",
                 "add name=\"...\" to every <link>")
    element = f"link {name!r}"
    link = _Link(name)
    inert = _one(ctx, el, "inertial", element)
    if inert is None:
        return link
    T = _origin(ctx, inert, element, "inertial/")
    m = _one(ctx, inert, "mass", element, "inertial/")
    if m is None:
        ctx.fail(element, "inertial/mass", "an <inertial> without <mass>", "add <mass value=\"...\"/> (kg)")
    mass = _number(ctx, m, "value", element, "inertial/mass/@value")
    if mass < 0:
        ctx.fail(element, "inertial/mass/@value", f"negative mass {mass:g}", "a mass is >= 0 kg")
    I = _one(ctx, inert, "inertia", element, "inertial/")
    if I is None:
        ctx.fail(element, "inertial/inertia", "an <inertial> without <inertia>",
                 "add <inertia ixx iyy izz ixy ixz iyz/> (kg m^2)")
    v = {k: _number(ctx, I, k, element, f"inertial/inertia/@{k}") for k in ("ixx", "ixy", "ixz", "iyy", "iyz", "izz")}
    link.mass, link.com, link.rot = mass, T[:3, 3].copy(), T[:3, :3].copy()
    link.inertia = np.array([[v["ixx"], v["ixy"], v["ixz"]], [v["ixy"], v["iyy"], v["iyz"]],
                             [v["ixz"], v["iyz"], v["izz"]]])
    return link


def _parse_joint(ctx, el, links, allow) -> _Joint:
    name = el.get("name")
    if not (name or "").strip():
        ctx.fail(f"joint at line {el.sourceline}", "@name", "joint has no name", "add name=\"...\" to every <joint>")
    element = f"joint {name!r}"
    jtype = el.get("type")
    if jtype in _UNSUPPORTED:
        ctx.fail(element, "@type", f"type {jtype!r} ({_UNSUPPORTED[jtype]}) is not supported",
                 "ctpdc handles fixed-base arms with revolute, continuous and prismatic joints: "
                 "make it fixed or remove it")
    if jtype not in _SUPPORTED:
        ctx.fail(element, "@type", f"unknown joint type {jtype!r}", f"use one of {', '.join(_SUPPORTED)}")
    ends = {}
    for tag in ("parent", "child"):
        e = _one(ctx, el, tag, element)
        ln = None if e is None else e.get("link")
        if not ln:
            ctx.fail(element, f"{tag}/@link", f"missing <{tag} link=\"...\"/>", f"name the {tag} link")
        if ln not in links:
            ctx.fail(element, f"{tag}/@link", f"link {ln!r} does not exist",
                     "add that <link> or fix the name")
        ends[tag] = ln
    if ends["parent"] == ends["child"]:
        ctx.fail(element, "child/@link", f"link {ends['child']!r} is its own parent (a cycle)",
                 "a joint connects two different links")
    T = _origin(ctx, el, element)
    j = _Joint(name, jtype, ends["parent"], ends["child"], T, np.array([1.0, 0.0, 0.0]))
    ax = _one(ctx, el, "axis", element)
    if ax is not None:
        a = _numbers(ctx, ax, "xyz", 3, element, "axis/@xyz", [1, 0, 0])
        norm = float(np.linalg.norm(a))
        if jtype != "fixed":
            if not norm > 1e-9:
                ctx.fail(element, "axis/@xyz", f"zero axis {ax.get('xyz')!r}", "give a non-zero direction, e.g. \"0 0 1\"")
            j.axis = a / norm
    missing_ok = "missing_limits" in allow
    lim = _one(ctx, el, "limit", element)
    if lim is not None:
        for attr in ("lower", "upper", "effort", "velocity"):
            if lim.get(attr) is not None:
                setattr(j, attr, _number(ctx, lim, attr, element, f"limit/@{attr}"))
    if jtype in _MOVING:
        if lim is None and not missing_ok:
            ctx.fail(element, "limit", f"a {jtype} joint without <limit>",
                     "add <limit lower upper effort velocity/>, or load with {0} and {1}, {2}",
                     (allow_setting("missing_limits"), limits_setting("position_limits"),
                      limits_setting("velocity_limits")))
        lo, hi = j.lower or 0.0, j.upper or 0.0
        if lo > hi or (lo == hi and not missing_ok):
            ctx.fail(element, "limit/@lower, limit/@upper", f"lower {lo:g} >= upper {hi:g}",
                     "give lower < upper, or load with {0} and {1}",
                     (allow_setting("missing_limits"), limits_setting("position_limits")))
    if jtype != "fixed":
        for attr in ("velocity", "effort"):
            x = getattr(j, attr)
            if x is not None and x < 0:
                ctx.fail(element, f"limit/@{attr}", f"negative {attr} limit {x:g}", f"give a positive {attr} limit")
            if (lim is not None or jtype in _MOVING) and not (x is not None and x > 0) and not missing_ok:
                ctx.fail(element, f"limit/@{attr}", f"{attr} limit is {'missing' if x is None else f'{x:g}'}",
                         f"give a positive {attr} limit, or load with {{0}}" + (" and {1}" if attr == "velocity" else ""),
                         (allow_setting("missing_limits"), limits_setting("velocity_limits")))
    dyn = _one(ctx, el, "dynamics", element)
    if dyn is not None:
        for attr in ("damping", "friction"):
            if dyn.get(attr) is not None:
                x = _number(ctx, dyn, attr, element, f"dynamics/@{attr}")
                if x < 0:
                    ctx.fail(element, f"dynamics/@{attr}", f"negative {attr} {x:g}",
                             f"{attr} is >= 0 (a negative value injects energy)")
                setattr(j, attr, x)
    mim = _one(ctx, el, "mimic", element)
    if mim is not None and jtype != "fixed":  # a fixed joint mimics nothing
        j.mimic = mim.get("joint") or ""
        if not j.mimic:
            ctx.fail(element, "mimic/@joint", "a <mimic> without joint=\"...\"", "name the leader joint")
        j.mimic_multiplier = _number(ctx, mim, "multiplier", element, "mimic/@multiplier", 1.0)
        j.mimic_offset = _number(ctx, mim, "offset", element, "mimic/@offset", 0.0)
    return j


def _axis_transform(joint_type: str, axis, value: float) -> np.ndarray:
    """4x4 motion of a 1-dof joint at ``value`` [rad or m] about/along the unit ``axis``."""
    a = np.asarray(axis, float)
    T = np.eye(4)
    if joint_type == "prismatic":
        T[:3, 3] = value * a
    else:
        K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
        T[:3, :3] = np.eye(3) + math.sin(value) * K + (1 - math.cos(value)) * K @ K
    return T


# --------------------------------------------------------------------------
# 6. bodies
# --------------------------------------------------------------------------

def _link_physical(ctx, link: _Link, why: str):
    """A single link's inertia: symmetric PSD and the triangle inequality (tolerance INERTIA_RTOL)."""
    lam = np.linalg.eigvalsh(link.inertia)
    scale = max(float(np.max(np.abs(lam))), 1e-300)
    element, fld = f"link {link.name!r}", "inertial/inertia"
    if lam[0] < -INERTIA_RTOL * scale:
        ctx.fail(element, fld, f"inertia is not positive semidefinite (principal moments "
                 f"{', '.join(f'{x:.4g}' for x in lam)}) on {why}",
                 "fix ixx..izz (a CAD export with a sign error?)")
    if lam[0] + lam[1] < lam[2] - INERTIA_RTOL * scale:
        ctx.fail(element, fld, f"principal moments {', '.join(f'{x:.4g}' for x in lam)} violate the triangle "
                 f"inequality I1 + I2 >= I3 on {why}", "no rigid body has these moments: fix ixx..izz")


def _bodies(ctx, links, joints, children, allow):
    """Lump each moving joint's child with the links fixed to it; check mass and inertia."""
    out = []
    for j in joints:
        if j.type not in _MOVING:
            continue
        members, stack, poses = [], [(j.child, np.eye(4))], {}
        while stack:  # the links rigidly attached to j.child, with their pose in its frame
            ln, T = stack.pop()
            members.append(ln)
            poses[ln] = T
            for c in children.get(ln, ()):
                if c.type == "fixed":
                    stack.append((c.child, T @ c.T))
        why = f"the moving body of joint {j.name!r}"
        mass = 0.0
        parts = []
        for ln in members:
            link = links[ln]
            if link.inertia is None:
                continue
            _link_physical(ctx, link, why)
            T = poses[ln]
            c = T[:3, :3] @ link.com + T[:3, 3]
            R = T[:3, :3] @ link.rot
            parts.append((link.mass, c, R @ link.inertia @ R.T))
            mass += link.mass
        element = f"link {j.child!r}"
        lumped = f" (with the links fixed to it: {', '.join(members[1:])})" if len(members) > 1 else ""
        if mass <= 0.0:
            if "massless_links" in allow:
                out.append(BodyInertia(j.name, tuple(members), 0.0, np.zeros(3), np.zeros((3, 3))))
                continue
            none = "" if parts else " (no <inertial>)"
            ctx.fail(element, "inertial/mass", f"moves with joint {j.name!r} but has no mass{none}{lumped}",
                     "give it an <inertial> with a positive mass, lock the joint ({0}), or load with {1}",
                     (Setting("lock_joints", [j.name], "robot", key="lock"), allow_setting("massless_links")))
        com = sum(m * c for m, c, _ in parts) / mass
        Ic = np.zeros((3, 3))
        for m, c, Ii in parts:
            d = c - com
            Ic += Ii + m * (float(d @ d) * np.eye(3) - np.outer(d, d))
        Ic = 0.5 * (Ic + Ic.T)
        lam = np.linalg.eigvalsh(Ic)
        if not lam[0] > INERTIA_RTOL * max(lam[-1], 0.0) or lam[-1] <= 0.0:
            if "point_masses" not in allow:
                ctx.fail(element, "inertial/inertia", f"moves with joint {j.name!r} but its rotational inertia "
                         f"is not positive definite (principal moments {', '.join(f'{x:.4g}' for x in lam)}){lumped}",
                         "give it a physical <inertia>, or load with {0} if it is a point mass",
                         (allow_setting("point_masses"),))
        out.append(BodyInertia(j.name, tuple(members), float(mass), com, Ic))
    return tuple(out)


# --------------------------------------------------------------------------
# canonical XML for Pinocchio
# --------------------------------------------------------------------------

def _fmt(*xs) -> str:
    return " ".join(repr(float(x)) for x in xs)


def _canonical_xml(robot_name, links, joints) -> str:
    root = etree.Element("robot", name=robot_name)
    for link in links.values():
        le = etree.SubElement(root, "link", name=link.name)
        if link.inertia is not None:
            ie = etree.SubElement(le, "inertial")
            etree.SubElement(ie, "origin", xyz=_fmt(*link.com), rpy=_fmt(*_matrix_rpy(link.rot)))
            etree.SubElement(ie, "mass", value=_fmt(link.mass))
            I = link.inertia
            etree.SubElement(ie, "inertia", ixx=_fmt(I[0, 0]), ixy=_fmt(I[0, 1]), ixz=_fmt(I[0, 2]),
                             iyy=_fmt(I[1, 1]), iyz=_fmt(I[1, 2]), izz=_fmt(I[2, 2]))
    for j in joints:
        je = etree.SubElement(root, "joint", name=j.name, type=j.type)
        etree.SubElement(je, "origin", xyz=_fmt(*j.T[:3, 3]), rpy=_fmt(*_matrix_rpy(j.T[:3, :3])))
        etree.SubElement(je, "parent", link=j.parent)
        etree.SubElement(je, "child", link=j.child)
        if j.type in _MOVING:
            etree.SubElement(je, "axis", xyz=_fmt(*j.axis))
            etree.SubElement(je, "limit", lower=_fmt(j.lower or 0.0), upper=_fmt(j.upper or 0.0),
                             effort=_fmt(j.effort or 0.0), velocity=_fmt(j.velocity or 0.0))
            if j.damping or j.friction:
                etree.SubElement(je, "dynamics", damping=_fmt(j.damping or 0.0), friction=_fmt(j.friction or 0.0))
    return etree.tostring(root, pretty_print=True, xml_declaration=True, encoding="utf-8").decode("utf-8")


# --------------------------------------------------------------------------
# public entry points
# --------------------------------------------------------------------------

def read_urdf(path, *, allow=(), continuous_range=(-math.pi, math.pi), lock=()) -> CheckedURDF:
    """Read and check the URDF at ``path``; raise :class:`URDFError` if refused.

    ``allow`` names gate overrides (keys of :data:`ALLOW`).
    ``continuous_range`` [rad] is the range given to continuous joints, which
    are rewritten as revolute joints (an angle coordinate, nq = nv).
    ``lock`` is a sequence of (joint name, value or None): each becomes a
    fixed joint at that value [rad or m] (None: 0 clipped into the limits).
    """
    path = Path(path)
    ctx = _Ctx(path)
    allow = tuple(allow)
    unknown = sorted(set(allow) - set(ALLOW))
    if unknown:
        ctx.fail("", "allow", f"unknown override(s) {unknown}", f"valid: {', '.join(sorted(ALLOW))}")
    try:
        lo_c, hi_c = (float(x) for x in continuous_range)
    except (TypeError, ValueError):
        ctx.fail("", "continuous_range", f"expected (lower, upper), got {continuous_range!r}", "e.g. (-pi, pi)")
    if not (math.isfinite(lo_c) and math.isfinite(hi_c) and lo_c < hi_c):
        ctx.fail("", "continuous_range", f"need finite lower < upper, got {continuous_range!r}", "e.g. (-pi, pi)")

    root = _strict_parse(path, _read_bytes(path))
    robot_name = root.get("name").strip()
    link_els, joint_els = root.findall("link"), root.findall("joint")
    if len(link_els) > MAX_LINKS:
        ctx.fail("robot", "link", f"{len(link_els)} links, more than the {MAX_LINKS} accepted",
                 "ctpdc is for manipulators: split the file or lock a sub-tree")
    if len(joint_els) > MAX_LINKS:
        ctx.fail("robot", "joint", f"{len(joint_els)} joints, more than the {MAX_LINKS} accepted",
                 "ctpdc is for manipulators: split the file")
    links = {}
    for el in link_els:
        link = _parse_link(ctx, el)
        if link.name in links:
            ctx.fail(f"link {link.name!r}", "@name", "two links have this name", "give every link a unique name")
        links[link.name] = link
    if not links:
        ctx.fail("robot", "link", "no <link> element", "a URDF has at least one link")
    joints, parent_of = [], {}
    for el in joint_els:
        j = _parse_joint(ctx, el, links, allow)
        if any(k.name == j.name for k in joints):
            ctx.fail(f"joint {j.name!r}", "@name", "two joints have this name", "give every joint a unique name")
        if j.child in parent_of:
            ctx.fail(f"link {j.child!r}", "parent", f"has two parent joints, {parent_of[j.child].name!r} and "
                     f"{j.name!r}", "a URDF is a tree: each link has one parent joint")
        parent_of[j.child] = j
        joints.append(j)

    # tree: one root, no cycle, bounded depth (iterative, no recursion)
    roots = [n for n in links if n not in parent_of]
    if not roots:
        ctx.fail("robot", "joint", "every link has a parent: the joints form a cycle",
                 "a URDF is a tree with one root link")
    if len(roots) > 1:
        shown = ", ".join(repr(r) for r in roots[:5]) + (", ..." if len(roots) > 5 else "")
        ctx.fail("robot", "link", f"{len(roots)} root links ({shown}): the tree is not connected",
                 "connect every link to the root through a joint, or remove the stray links")
    children = {}
    for j in joints:
        children.setdefault(j.parent, []).append(j)
    depth = {roots[0]: 0}
    frontier = [roots[0]]
    while frontier:
        nxt = []
        for ln in frontier:
            for c in children.get(ln, ()):
                depth[c.child] = depth[ln] + 1
                if depth[c.child] > MAX_DEPTH:
                    ctx.fail(f"link {c.child!r}", "depth", f"more than {MAX_DEPTH} joints from the root",
                             "ctpdc is for manipulators: this chain is too deep")
                nxt.append(c.child)
        frontier = nxt
    if len(depth) < len(links):
        start = next(n for n in links if n not in depth)
        seen, cur = [], start
        while cur not in seen:
            seen.append(cur)
            cur = parent_of[cur].parent
        cyc = seen[seen.index(cur):]
        ctx.fail(f"joint {parent_of[cyc[0]].name!r}", "parent/@link",
                 f"the joints form a cycle through links {', '.join(repr(c) for c in reversed(cyc))}",
                 "a URDF is a tree: remove one joint of the cycle")

    # continuous joints become revolute angles; locked joints become fixed
    by_name = {j.name: j for j in joints}
    continuous = []
    for j in joints:
        if j.type == "continuous":
            continuous.append(j.name)
            j.type, j.lower, j.upper = "revolute", lo_c, hi_c
    moving = {j.name for j in joints if j.type in _MOVING}  # before locking (check 7 needs them)
    locked, notes = [], []
    for item in lock:
        try:
            jname, value = item
        except (TypeError, ValueError):
            ctx.fail("", "lock_joints", f"expected (joint name, value or None), got {item!r}", "")
        j = by_name.get(jname)
        if j is None or j.type not in _MOVING:
            ctx.fail(f"joint {jname!r}", "", "no such revolute, continuous or prismatic joint to lock",
                     f"movable joints: {', '.join(sorted(moving)) or 'none'}" + (", e.g. {0}" if moving else ""),
                     (Setting("lock_joints", [sorted(moving)[0]] if moving else [], "robot", key="lock"),))
        if value is not None:
            x = float(value)
            if not math.isfinite(x):
                ctx.fail(f"joint {jname!r}", "lock_joints", f"lock value {value!r} is not finite", "give a number")
            if _has_range(j) and not (j.lower <= x <= j.upper):
                ctx.fail(f"joint {jname!r}", "lock_joints", f"lock value {x:g} is outside the limits "
                         f"[{j.lower:g}, {j.upper:g}]", "lock it at a value within its limits")
        locked.append((jname, _lock(j, value)))
    _lock_mimic_joints(ctx, joints, by_name, moving, locked, notes)
    dof = sum(j.type in _MOVING for j in joints)
    if dof == 0:
        ctx.fail("robot", "joint", "no moving joint (revolute, continuous or prismatic)",
                 "add a moving joint, or lock fewer joints")
    if dof > MAX_DOF:
        ctx.fail("robot", "joint", f"{dof} moving joints, more than the {MAX_DOF} accepted "
                 "(Pinocchio's data grows like n^3)", "lock the joints you do not control")

    bodies = _bodies(ctx, links, joints, children, allow)
    drives = _drives(ctx, root, joints, moving)
    xml = _canonical_xml(robot_name, links, joints)
    masses = {ln: float(l.mass) for ln, l in links.items() if l.mass is not None}
    model = _yourdfpy_model(ctx, xml)
    return CheckedURDF(path=path, xml=xml, urdf=model, link_masses=masses,
                       continuous_joints=tuple(continuous), locked=tuple(locked), bodies=bodies,
                       total_mass=float(sum(masses.values())), root_link=roots[0],
                       joints=tuple(j.name for j in joints if j.type in _MOVING),
                       joint_values={j.name: (j.lower or 0.0, j.upper or 0.0, j.effort or 0.0, j.velocity or 0.0,
                                              j.damping or 0.0, j.friction or 0.0) for j in joints if j.type in _MOVING},
                       fixed_joints=tuple((j.name, j.child) for j in joints if j.type == "fixed"),
                       allow=allow, drives=drives, notes=tuple(notes))


def _has_range(j: _Joint) -> bool:
    return j.lower is not None and j.upper is not None and j.lower < j.upper


def _lock(j: _Joint, value) -> float:
    """Make ``j`` a fixed joint at ``value`` [rad or m] (None: 0 clipped into its limits); return the value."""
    x = (min(max(0.0, j.lower), j.upper) if _has_range(j) else 0.0) if value is None else float(value)
    j.T = j.T @ _axis_transform(j.type, j.axis, x)
    j.type, j.mimic = "fixed", None
    return x


def _lock_mimic_joints(ctx, joints, by_name, moving, locked, notes):
    """Check 5 for ``<mimic>``: lock each follower with its leader (or at its default when the leader moves)."""
    pending = [j for j in joints if j.mimic is not None]
    for j in pending:
        if j.mimic not in moving:
            what = "does not exist" if j.mimic not in by_name else "is not a revolute, continuous or prismatic joint"
            ctx.fail(f"joint {j.name!r}", "mimic/@joint", f"mimics joint {j.mimic!r}, which {what}",
                     "fix the leader's name or remove the <mimic>")
    values = dict(locked)
    while pending:
        j = next((k for k in pending if k.mimic in values), None)
        if j is not None:  # the leader is locked at x: the follower is at multiplier x + offset
            x = j.mimic_multiplier * values[j.mimic] + j.mimic_offset
            if _has_range(j) and not (j.lower - 1e-12 <= x <= j.upper + 1e-12):
                ctx.fail(f"joint {j.name!r}", "mimic", f"follows {j.mimic!r} locked at {values[j.mimic]:g}: "
                         f"{x:g} is outside its limits [{j.lower:g}, {j.upper:g}]",
                         f"lock {j.mimic!r} at another value, or lock {j.name!r} itself at a value within its limits")
            x = min(max(x, j.lower), j.upper) if _has_range(j) else x
        else:
            pend = {k.name for k in pending}
            j = next((k for k in pending if k.mimic not in pend), None)
            if j is None:
                ctx.fail(f"joint {pending[0].name!r}", "mimic/@joint", "mimic joints form a cycle ("
                         + ", ".join(f"{k.name!r} mimics {k.mimic!r}" for k in pending) + ")",
                         "remove one <mimic> of the cycle")
            x = None
        pending.remove(j)
        leader = j.mimic
        values[j.name] = _lock(j, x)
        locked.append((j.name, values[j.name]))
        if x is None:
            notes.append(f"joint {j.name!r} mimics {leader!r}, which moves: locked at {values[j.name]:.4g} "
                         f"(ctpdc's joints are independent); lock {leader!r} too to hold both")
        else:
            notes.append(f"joint {j.name!r} mimics {leader!r}: locked with it at {values[j.name]:.4g}")


_DRAKE_ROTOR, _DRAKE_GEAR = f"{{{DRAKE_NS}}}rotor_inertia", f"{{{DRAKE_NS}}}gear_ratio"


def _drives(ctx, root, joints, moving) -> dict:
    """Check 7: Drake's drive extensions in ``<transmission>``, and ``<dynamics>``, per moving joint."""
    found = {}
    for t in root.findall("transmission"):
        tags = list(t.iter(_DRAKE_ROTOR, _DRAKE_GEAR))
        if not tags:
            continue  # a ROS control transmission: nothing for the dynamics
        element = f"transmission {t.get('name')!r}" if t.get("name") else f"transmission at line {t.sourceline}"
        acts = t.findall("actuator")
        if len(acts) != 1 or any(el.getparent() is not acts[0] for el in tags):
            ctx.fail(element, "actuator", f"drake:rotor_inertia / drake:gear_ratio must be inside the transmission's "
                     f"one <actuator> (it has {len(acts)})", "put them in a single <actuator> element, as Drake reads them")
        tjoints = t.findall("joint")
        jname = tjoints[0].get("name") if len(tjoints) == 1 else None
        if not jname:
            ctx.fail(element, "joint/@name", f"names {len(tjoints)} <joint> elements; a drive has exactly one",
                     "give one <joint name=\"...\"/>")
        if jname not in moving:
            what = "does not exist" if all(j.name != jname for j in joints) else "is not a moving joint"
            ctx.fail(element, "joint/@name", f"joint {jname!r} {what}", "fix the joint name or remove the transmission")
        if jname in found:
            ctx.fail(element, "joint/@name", f"joint {jname!r} has a drive in another transmission too",
                     "keep one transmission with drake:rotor_inertia per joint")
        vals = {}
        for tag, key in ((_DRAKE_ROTOR, "rotor_inertia"), (_DRAKE_GEAR, "gear_ratio")):
            els = acts[0].findall(tag)
            if len(els) > 1:
                ctx.fail(element, f"actuator/drake:{key}", f"{len(els)} <drake:{key}> elements, at most one allowed",
                         f"keep a single <drake:{key}>")
            if els:
                vals[key] = _number(ctx, els[0], "value", element, f"actuator/drake:{key}/@value")
        if vals.get("rotor_inertia", 0.0) < 0:
            ctx.fail(element, "actuator/drake:rotor_inertia/@value", f"negative rotor inertia {vals['rotor_inertia']:g}",
                     "a rotor inertia is >= 0 (kg m^2)")
        found[jname] = vals
    return {j.name: FileDrive(damping=j.damping, friction=j.friction, **found.get(j.name, {}))
            for j in joints if j.type in _MOVING}


def _yourdfpy_model(ctx, xml: str):
    import yourdfpy

    root = etree.fromstring(xml.encode("utf-8"), parser=make_parser())
    try:
        robot = yourdfpy.URDF._parse_robot(xml_element=root)
    except (KeyError, ValueError, TypeError, AttributeError) as exc:  # a defect of ours
        ctx.fail("robot", "", f"yourdfpy cannot read the checked file ({exc!r})", "report this as a ctpdc bug")
    return yourdfpy.URDF(robot=robot, build_scene_graph=False, load_meshes=False,
                         filename_handler=lambda fname: fname)  # never resolve or open meshes


def check_built_model(checked: CheckedURDF, model) -> None:
    """Compare the Pinocchio ``model`` built from ``checked.xml`` with the file's values.

    Checks, per moving joint, the lumped body's mass, centre of mass and
    rotational inertia and the joint's limits and damping; per link fixed to
    another, its mass (Pinocchio's frame inertias); and the total mass.
    Raises :class:`URDFError` naming the first difference (something the
    parser dropped or misread).
    """
    ctx = _Ctx(checked.path)
    hint = "the URDF parser read something else than ctpdc did: report this with the file"
    ids = {model.names[i]: i for i in range(1, model.njoints)}
    if sorted(ids) != sorted(checked.joints):
        ctx.fail("robot", "joint", f"Pinocchio built joints {sorted(ids)}, the file has {sorted(checked.joints)}", hint)
    for b in checked.bodies:
        Y = model.inertias[ids[b.joint]]
        scale = max(b.mass, 1e-12)
        if not math.isclose(Y.mass, b.mass, rel_tol=1e-9, abs_tol=1e-12):
            ctx.fail(f"link {b.links[0]!r}", "inertial/mass", f"Pinocchio built mass {Y.mass:.12g} kg for the body "
                     f"of joint {b.joint!r}, the file gives {b.mass:.12g} kg", hint)
        if b.mass > 0:
            lever, inertia = np.asarray(Y.lever), np.asarray(Y.inertia)
            if not np.allclose(lever, b.com, rtol=1e-8, atol=1e-10):
                ctx.fail(f"link {b.links[0]!r}", "inertial/origin", f"Pinocchio built centre of mass {lever.tolist()}, "
                         f"the file gives {b.com.tolist()}", hint)
            tol = 1e-8 * max(float(np.max(np.abs(b.inertia))), 1e-12 * scale)
            if not np.allclose(inertia, b.inertia, rtol=1e-8, atol=tol):
                ctx.fail(f"link {b.links[0]!r}", "inertial/inertia", "Pinocchio built another rotational inertia "
                         f"for the body of joint {b.joint!r} (max difference "
                         f"{float(np.max(np.abs(inertia - b.inertia))):.3g})", hint)
    for jn, (lo, hi, effort, velocity, damping, friction) in checked.joint_values.items():
        iq, iv = model.idx_qs[ids[jn]], model.idx_vs[ids[jn]]
        built = (model.lowerPositionLimit[iq], model.upperPositionLimit[iq], model.effortLimit[iv],
                 model.velocityLimit[iv], model.damping[iv], model.friction[iv])
        for what, a, b in zip(("lower", "upper", "effort", "velocity", "damping", "friction"), built,
                              (lo, hi, effort, velocity, damping, friction)):
            if not math.isclose(float(a), b, rel_tol=1e-12, abs_tol=1e-12):
                fld = f"dynamics/@{what}" if what in ("damping", "friction") else f"limit/@{what}"
                ctx.fail(f"joint {jn!r}", fld, f"Pinocchio built {float(a)!r}, the file gives {b!r}", hint)
    frames = {(f.name, str(f.type)): f for f in model.frames}
    for jn, child in checked.fixed_joints:  # a link fixed to another keeps its own inertia on a frame
        f = frames.get((jn, "FIXED_JOINT"))
        fi = getattr(f, "inertia", None)
        if fi is None:
            continue  # an older Pinocchio without frame inertias: the total below still holds
        want = checked.link_masses.get(child, 0.0)
        if not math.isclose(float(fi.mass), want, rel_tol=1e-9, abs_tol=1e-12):
            ctx.fail(f"link {child!r}", "inertial/mass", f"Pinocchio built mass {float(fi.mass):.12g} kg, "
                     f"the file gives {want:.12g} kg", hint)
    built_total = float(sum(model.inertias[i].mass for i in range(model.njoints)))
    if not math.isclose(built_total, checked.total_mass, rel_tol=1e-9, abs_tol=1e-12):
        ctx.fail("robot", "inertial/mass", f"Pinocchio's model holds {built_total:.12g} kg in all, "
                 f"the file's links {checked.total_mass:.12g} kg", hint)
