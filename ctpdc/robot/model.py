"""The rigid-body model of a fully actuated manipulator (pipeline stage 1).

    M(q) q̈ + N(q, v) + f_c ⊙ sign(v) = τ,   N(q, v) = C(q, v) v + g(q) + D v

M includes the drives' armature (reflected rotor inertia, Pinocchio's
``model.armature``); D = diag(damping) is viscous friction (the URDF's
``<dynamics damping=...>`` or the ``damping`` option). Coulomb friction f_c
(``<dynamics friction=...>`` or the ``coulomb_friction`` option) is not
differentiable at v = 0, so it is not part of N nor of the exact
factorization: it acts in the plant (:meth:`Robot.forward_dynamics`, the
simulator) and a design's certificate does not cover it (see
:mod:`ctpdc.robot.drives`). Units: rad or m for q, rad/s or m/s for v, N·m
or N for τ.

This module owns :class:`Robot`, :class:`LoadOptions` (everything needed to
rebuild a robot: a design file stores them) and the loaders.
"""

from __future__ import annotations

import difflib
import math
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pinocchio as pin

from ..errors import InputError, ModelError, URDFError
from .drives import DRIVE_OPTIONS, Drives, coulomb_torque, drive_option, resolve_drives
from .registry import builtin_robots, get_entry
from .urdf import check_built_model, limits_setting, read_urdf

__all__ = ["Robot", "load_robot", "LoadOptions", "LinkPlacement", "Attached", "UnknownLinkError", "robot_from_options",
           "rebuild"]


def _vec(x, n, what):
    a = np.asarray(x, dtype=float)
    if a.shape != (n,):
        raise InputError(f"{what}: expected shape ({n},), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise InputError(f"{what}: values must be finite, got {a}")
    return a


class LinkPlacement(NamedTuple):
    """Where a URDF link is in the model: ``joint`` the index (1 … n) of the joint whose body
    carries it (Pinocchio merges links fixed to each other into one body), and the link
    frame's placement in that joint's frame, x_joint = ``rotation`` @ x_link + ``translation``
    (rotation (3, 3), translation (3,) [m])."""

    link: str
    joint: int
    rotation: np.ndarray
    translation: np.ndarray


class Attached(NamedTuple):
    """A point mass a robot carries (:attr:`Robot.payload`): ``mass`` [kg] at ``com`` (3,) [m] in the
    frame of the link ``link``."""

    mass: float
    com: np.ndarray
    link: str


class UnknownLinkError(InputError):
    """A link name the model does not have: ``name``, the ``close`` names (up to 3, closest
    first) and every ``valid`` one."""

    def __init__(self, what: str, name: str, valid: list):
        self.what, self.name, self.valid = what, name, list(valid)
        self.close = difflib.get_close_matches(str(name), self.valid, n=3, cutoff=0.4)
        self.listing = (f"did you mean {', '.join(map(repr, self.close))}? " if self.close else "") + \
            "links: " + ", ".join(self.valid)
        super().__init__(f"{what}: no link {name!r} in the model ({self.listing})")


def _link_names(model) -> list:
    return [f.name for f in model.frames if f.type == pin.FrameType.BODY]


def _flange(model) -> str:
    """The child link of the last joint: the body frame whose parent frame is joint n's frame."""
    last = model.njoints - 1
    for f in model.frames:
        if f.type == pin.FrameType.BODY and f.parentJoint == last and \
                model.frames[f.parentFrame].type == pin.FrameType.JOINT:
            return f.name
    raise ModelError(f"no child link of the last joint {model.names[last]!r} in the model")  # pragma: no cover


def _link_placement(model, link: str | None, what: str = "payload link") -> LinkPlacement:
    name = _flange(model) if link is None else link
    names = _link_names(model)
    if name not in names:
        raise UnknownLinkError(what, name, names)
    f = model.frames[model.getFrameId(name, pin.FrameType.BODY)]
    if f.parentJoint == 0:
        raise InputError(f"{what}: link {name!r} is fixed to the base: a mass there moves no joint "
                         f"(the flange is {_flange(model)!r})")
    return LinkPlacement(name, int(f.parentJoint), np.array(f.placement.rotation),
                         np.array(f.placement.translation))


def _check_scales(scales, n) -> tuple:
    try:
        s = np.asarray(scales, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        s = np.full(0, np.nan)
    if s.shape != (n,) or not np.all(np.isfinite(s)) or np.any(s <= 0):
        raise InputError(f"link scales: expected {n} positive finite numbers (one per joint's body), got {scales!r}")
    return tuple(s.tolist())


@dataclass(frozen=True)
class LoadOptions:
    """How a robot was loaded, so it can be rebuilt (pickling, parallel workers, design files).

    ``armature``, ``damping``, ``coulomb_friction``: None (the file's values,
    else 0), one number for every joint, or a tuple of one per joint; units in
    :data:`ctpdc.robot.drives.DRIVE_OPTIONS`. They override the file's values.

    The inertial parameters of a mismatched plant (issue #18; drives never change):
    ``inertia_scale`` scales every moving body's ten inertial parameters, ``link_scales``
    (n,) each body's by its own factor (body i: everything fixed to joint i's child link),
    then a point mass ``payload_mass`` [kg] is added at ``payload_com`` [m] in the frame of
    the link ``payload_link`` (None: :attr:`Robot.flange`).
    """

    source: str
    lock_joints: tuple = ()
    position_limits: tuple | None = None
    velocity_limits: tuple | None = None
    gravity: tuple | None = None
    continuous_range: tuple = (-math.pi, math.pi)
    allow: tuple = ()
    inertia_scale: float = 1.0
    armature: float | tuple | None = None
    damping: float | tuple | None = None
    coulomb_friction: float | tuple | None = None
    link_scales: tuple | None = None
    payload_mass: float = 0.0
    payload_com: tuple = (0.0, 0.0, 0.0)
    payload_link: str | None = None


class Robot:
    """A Pinocchio model with the quantities ctpdc needs.

    Attributes
    ----------
    name : str
    n, nq, nv : int              number of joints (nq == nv == n always)
    joint_names : tuple[str]
    q_lower, q_upper : (n,)      position limits [rad or m]
    v_limit : (n,)               velocity limits, |v| <= v_limit [rad/s or m/s]
    effort_limit : (n,)          [N·m or N]
    armature : (n,)              reflected rotor inertia, in M(q) [kg·m² or kg]
    damping : (n,)               viscous friction, in N [N·m·s/rad or N·s/m]
    coulomb_friction : (n,)      [N·m or N], in the plant but not in N (see module docstring)
    drives : Drives              the three above per joint, with where each came from
    gravity : (3,)               [m/s²], in the URDF's world frame
    model, data                  the Pinocchio objects (data is not thread safe)

    Instances are picklable: a worker rebuilds the model from the same source.
    """

    def __init__(self, model: pin.Model, *, name: str, options: LoadOptions, xml: str, drives: Drives,
                 notes: tuple = (), link_masses: dict | None = None):
        self.model = model
        self.data = model.createData()
        self.name = name
        self.options = options
        self.xml = xml
        self.notes = tuple(notes)
        self.link_masses = dict(link_masses or {})
        self.n = self.nq = self.nv = model.nv
        self.joint_names = tuple(model.names[i] for i in range(1, model.njoints))
        self.q_lower = np.array(model.lowerPositionLimit, dtype=float)
        self.q_upper = np.array(model.upperPositionLimit, dtype=float)
        self.v_limit = np.array(model.velocityLimit, dtype=float)
        self.effort_limit = np.array(model.effortLimit, dtype=float)
        self.drives = drives
        self.armature = np.array(model.armature, dtype=float)
        self.damping = np.array(model.damping, dtype=float)
        self.coulomb_friction = np.array(model.friction, dtype=float)
        self._has_coulomb = bool(np.any(self.coulomb_friction != 0.0))
        self.gravity = np.array(model.gravity.linear, dtype=float)
        self._zero = np.zeros(self.n)
        self._has_damping = bool(np.any(self.damping != 0.0))
        self._D = np.diag(self.damping)

    # -- pickling: rebuild from the source, never pickle Pinocchio objects ----
    def __reduce__(self):
        return (rebuild, (self.options,))

    def __repr__(self) -> str:
        return f"Robot({self.name!r}, n={self.n})"

    # -- dynamics ------------------------------------------------------------
    def mass_matrix(self, q) -> np.ndarray:
        """M(q) (armature on the diagonal included), symmetric positive definite (n, n) [kg·m² or kg]."""
        M = pin.crba(self.model, self.data, np.asarray(q, dtype=float))
        M = np.triu(M) + np.triu(M, 1).T
        return M

    def nonlinear_effects(self, q, v) -> np.ndarray:
        """N(q, v) = C(q, v) v + g(q) + D v, shape (n,) [N·m or N]."""
        q = np.asarray(q, dtype=float)
        v = np.asarray(v, dtype=float)
        tau = pin.rnea(self.model, self.data, q, v, self._zero).copy()
        if self._has_damping:
            tau += self.damping * v
        return tau

    def gravity_torque(self, q) -> np.ndarray:
        """g(q), shape (n,)."""
        return pin.computeGeneralizedGravity(self.model, self.data, np.asarray(q, dtype=float)).copy()

    def nonlinear_effects_derivatives(self, q, v) -> tuple[np.ndarray, np.ndarray]:
        """(∂N/∂q, ∂N/∂v) at (q, v), each (n, n), from Pinocchio's analytical RNEA derivatives."""
        q = np.asarray(q, dtype=float)
        v = np.asarray(v, dtype=float)
        pin.computeRNEADerivatives(self.model, self.data, q, v, self._zero)
        dq = np.array(self.data.dtau_dq)
        dv = np.array(self.data.dtau_dv)
        if self._has_damping:
            dv += self._D
        return dq, dv

    def coulomb_torque(self, v) -> np.ndarray:
        """f_c ⊙ sign(v), shape (n,) [N·m or N]: what Coulomb friction takes from τ (0 at v = 0).

        Not part of N or of the factorization, so not covered by a design's certificate.
        """
        return coulomb_torque(self.coulomb_friction, v)

    def friction_torque(self, v) -> np.ndarray:
        """All joint friction D v + f_c ⊙ sign(v), shape (n,) [N·m or N] (viscous part also in N)."""
        return self.damping * np.asarray(v, dtype=float) + self.coulomb_torque(v)

    def forward_dynamics(self, q, v, tau) -> np.ndarray:
        """q̈ = M(q)⁻¹ (τ − N(q, v) − f_c ⊙ sign(v)) by Pinocchio's ABA, shape (n,) (the plant:
        armature, viscous and Coulomb friction included)."""
        q = np.asarray(q, dtype=float)
        v = np.asarray(v, dtype=float)
        tau = np.asarray(tau, dtype=float)
        if self._has_damping:
            tau = tau - self.damping * v
        if self._has_coulomb:
            tau = tau - self.coulomb_torque(v)
        return pin.aba(self.model, self.data, q, v, tau).copy()

    # -- checks and helpers --------------------------------------------------
    def random_states(self, count: int, rng: np.random.Generator, *, velocity_scale: float = 1.0):
        """``count`` states uniform over the limits: (q, v), each (count, n)."""
        q = rng.uniform(self.q_lower, self.q_upper, size=(count, self.n))
        v = rng.uniform(-self.v_limit, self.v_limit, size=(count, self.n)) * velocity_scale
        return q, v

    def check_mass_matrix(self, samples: int = 200, seed: int = 0, *, rcond: float = 1e-10) -> float:
        """Check M(q) ≻ 0 at ``samples`` seeded random q within the limits.

        Returns the smallest eigenvalue seen; raises :class:`ModelError` naming
        the state when M is singular or indefinite there (e.g. a massless link).
        """
        rng = np.random.default_rng(seed)
        q_all, _ = self.random_states(samples, rng)
        worst = math.inf
        for q in q_all:
            M = self.mass_matrix(q)
            lam = np.linalg.eigvalsh(M)
            if lam[0] <= rcond * max(lam[-1], 1e-300):
                raise ModelError(
                    f"{self.name}: M(q) is singular at q = {np.array2string(q, precision=4)} "
                    f"(eigenvalues {np.array2string(lam, precision=3)}); a moving link may have no "
                    "mass or inertia: fix the URDF's <inertial> elements or lock that joint")
            worst = min(worst, lam[0])
        return worst

    def with_inertia_scale(self, factor: float) -> "Robot":
        """A copy whose link masses and inertias are scaled by ``factor`` (model mismatch; the
        drives' armature and friction are not scaled)."""
        if not (factor > 0 and math.isfinite(factor)):
            raise InputError(f"inertia scale must be a positive finite number, got {factor}")
        return rebuild(_replace(self.options, inertia_scale=self.options.inertia_scale * factor))

    # -- inertial parameters (issue #18) ---------------------------------------
    @property
    def link_names(self) -> tuple:
        """The URDF's link names (Pinocchio's body frames), in model order."""
        return tuple(_link_names(self.model))

    @property
    def flange(self) -> str:
        """The link a payload goes on by default: the child link of the last joint (found as the
        body frame whose parent frame is joint n's own frame; e.g. Panda's 'panda_link7')."""
        return _flange(self.model)

    def link_placement(self, link: str | None = None) -> LinkPlacement:
        """The joint whose body carries ``link`` (None: :attr:`flange`) and the link frame's
        placement in that joint's frame. Raises :class:`UnknownLinkError` (close names listed)
        for a name the model lacks, InputError for a link fixed to the base."""
        return _link_placement(self.model, link)

    def inertial_parameters(self) -> np.ndarray:
        """Each joint's body's ten inertial parameters (n, 10) in Pinocchio's order
        (m [kg], m c [kg·m], I_xx, I_xy, I_yy, I_xz, I_yz, I_zz [kg·m²] about the joint frame's
        origin, in that frame): the columns of ``computeJointTorqueRegressor`` they multiply."""
        return np.array([self.model.inertias[i].toDynamicParameters() for i in range(1, self.model.njoints)])

    def with_payload(self, mass: float, com=(0.0, 0.0, 0.0), link: str | None = None) -> "Robot":
        """A copy carrying a point mass ``mass`` [kg] at ``com`` [m] in the frame of ``link``
        (None: :attr:`flange`), in place of any payload this robot had; drives unchanged
        (the simulator's mismatched plant)."""
        if isinstance(mass, bool) or not isinstance(mass, (int, float)) or not (math.isfinite(mass) and mass >= 0):
            raise InputError(f"payload mass must be a finite number >= 0 [kg], got {mass!r}")
        c = _vec(com, 3, "payload com")
        _link_placement(self.model, link)  # a bad link fails here, naming it
        return rebuild(_replace(self.options, payload_mass=float(mass), payload_com=tuple(c.tolist()),
                                payload_link=link))

    def with_link_scales(self, scales) -> "Robot":
        """A copy whose body i's ten inertial parameters (mass, first moment, rotational
        inertia: centre of mass unchanged) are scaled by ``scales[i]`` (n,) > 0, on top of any
        scales it had; drives and payload unchanged."""
        s = np.asarray(_check_scales(scales, self.n))
        old = np.ones(self.n) if self.options.link_scales is None else np.asarray(self.options.link_scales)
        return rebuild(_replace(self.options, link_scales=tuple((old * s).tolist())))

    @property
    def payload(self) -> "Attached":
        """The payload this robot carries (mass 0.0 if none; link the flange when its options give none)."""
        o = self.options
        return Attached(o.payload_mass, np.array(o.payload_com, float),
                        _flange(self.model) if o.payload_link is None else o.payload_link)

    def summary(self) -> str:
        """A few lines: joints, limits, masses, gravity."""
        lines = [f"robot {self.name}: n = {self.n} joints, gravity {self.gravity.tolist()} m/s^2"]
        for i, jn in enumerate(self.joint_names):
            lines.append(f"  {jn:<28s} q in [{self.q_lower[i]:+.4f}, {self.q_upper[i]:+.4f}]  "
                         f"|v| <= {self.v_limit[i]:.3f}  effort {self.effort_limit[i]:.1f}  "
                         f"damping {self.damping[i]:.3g}")
        mass = sum(float(self.model.inertias[i].mass) for i in range(1, self.model.njoints))
        lines.append(f"  moving mass {mass:.4f} kg")
        lines.append("  " + self.drives_summary().replace("\n", "\n  "))
        lines.extend(f"  note: {n}" for n in self.notes)
        return "\n".join(lines)

    def drives_summary(self) -> str:
        """Per joint: armature, damping, Coulomb friction and where each came from (urdf, option, none)."""
        return self.drives.summary()


def _replace(opts: LoadOptions, **kw) -> LoadOptions:
    import dataclasses
    return dataclasses.replace(opts, **kw)


def rebuild(options: LoadOptions) -> Robot:
    """The robot ``options`` describe, loaded again (pickling, parallel workers)."""
    return _load(options)


def load_robot(name_or_urdf, *, lock_joints=None, position_limits=None, velocity_limits=None,
               gravity=None, continuous_range=(-math.pi, math.pi), allow=(), armature=None,
               damping=None, coulomb_friction=None) -> Robot:
    """Load a built-in robot by name or a URDF file by path.

    Parameters
    ----------
    name_or_urdf : str or path   a built-in name (see ``ctpdc robots``) or a .urdf file
    lock_joints : list of names, or dict name -> value [rad or m]; joints held
        fixed (default value 0 clipped into the joint's limits). For a built-in
        robot, the registry's locked joints are used when this is None.
    position_limits : (n, 2) array-like [[lower, upper], ...] overriding the file's
    velocity_limits : (n,) overriding the file's |v| limits
    gravity : (3,) [m/s²] overriding Pinocchio's default (0, 0, −9.81)
    continuous_range : (lower, upper) [rad] given to continuous joints, which
        become revolute angle coordinates so that e = q_d − q is a plain difference
    allow : URDF-gate overrides (see :data:`ctpdc.robot.urdf.ALLOW`)
    armature : number or (n,) [kg·m² revolute, kg prismatic]; overrides the file's
        drake:rotor_inertia · drake:gear_ratio²
    damping : number or (n,) viscous friction [N·m·s/rad or N·s/m]; overrides
        ``<dynamics damping>``
    coulomb_friction : number or (n,) [N·m or N]; overrides ``<dynamics friction>``
        (not covered by a design's certificate: see :mod:`ctpdc.robot.drives`)
    For a built-in robot, the registry's values are used where these are None.

    Raises :class:`~ctpdc.errors.UnknownRobotError` (lists valid names) for an
    unknown name, :class:`~ctpdc.errors.URDFError` for a refused file.
    """
    src = str(name_or_urdf)
    entry = None
    if src in builtin_robots():
        entry = get_entry(src)
    elif not Path(src).exists():
        get_entry(src)  # raises UnknownRobotError listing valid names
    if entry is not None:
        if lock_joints is None:
            lock_joints = entry.lock
        if position_limits is None and entry.position is not None:
            position_limits = entry.position
        if velocity_limits is None and entry.velocity is not None:
            velocity_limits = entry.velocity
        allow = tuple(sorted(set(allow) | set(entry.allow)))
        armature = entry.armature if armature is None else armature
        damping = entry.damping if damping is None else damping
        coulomb_friction = entry.coulomb_friction if coulomb_friction is None else coulomb_friction
    if isinstance(lock_joints, dict):
        lock = tuple(sorted((str(k), float(v)) for k, v in lock_joints.items()))
    else:
        lock = tuple((str(k), None) for k in (lock_joints or ()))
    opts = LoadOptions(
        source=src,
        lock_joints=lock,
        position_limits=None if position_limits is None else tuple(map(tuple, np.asarray(position_limits, float).tolist())),
        velocity_limits=None if velocity_limits is None else tuple(np.asarray(velocity_limits, float).ravel().tolist()),
        gravity=None if gravity is None else tuple(np.asarray(gravity, float).ravel().tolist()),
        continuous_range=tuple(float(x) for x in continuous_range),
        allow=tuple(allow),
        armature=drive_option(armature, "armature"),
        damping=drive_option(damping, "damping"),
        coulomb_friction=drive_option(coulomb_friction, "coulomb_friction"),
    )
    return _load(opts)


def _load(opts: LoadOptions) -> Robot:
    builtin = builtin_robots()
    entry = builtin.get(opts.source)
    path = entry.path if entry is not None else Path(opts.source)
    name = entry.name if entry is not None else path.stem
    checked = read_urdf(path, allow=opts.allow, continuous_range=opts.continuous_range,
                        lock=opts.lock_joints)
    try:
        full = pin.buildModelFromXML(checked.xml)
    except (RuntimeError, ValueError) as exc:
        raise URDFError(path, "robot", "", f"Pinocchio cannot build the model ({exc})",
                        "check joint types and link names") from None
    check_built_model(checked, full)  # masses, inertias, limits as in the file: nothing dropped
    notes = list(checked.notes)
    if checked.continuous_joints:
        lo, hi = opts.continuous_range
        notes.append(f"continuous joints {', '.join(checked.continuous_joints)} are angles in [{lo:.4g}, {hi:.4g}] rad")
    model = full
    if checked.locked:
        notes.append("locked: " + ", ".join(f"{k} = {x:.4g}" for k, x in checked.locked))
    if model.nq != model.nv:
        bad = [model.names[i] for i in range(1, model.njoints) if model.joints[i].nq != model.joints[i].nv]
        raise URDFError(path, f"joint {bad[0]!r}" if bad else "robot", "type",
                        "joint has more position than velocity coordinates (floating, planar or spherical)",
                        "ctpdc supports revolute, continuous and prismatic joints; lock or remove this joint")
    if model.nv == 0:
        raise URDFError(path, "robot", "", "the model has no moving joint", "add revolute or prismatic joints")
    n = model.nv
    if opts.position_limits is not None:
        pl = np.asarray(opts.position_limits, float)
        if pl.shape != (n, 2) or not np.all(np.isfinite(pl)) or np.any(pl[:, 0] >= pl[:, 1]):
            raise InputError(f"position_limits: expected {n} finite pairs [lower, upper] with lower < upper, got {pl.tolist()}")
        model.lowerPositionLimit = pl[:, 0].copy()
        model.upperPositionLimit = pl[:, 1].copy()
    if opts.velocity_limits is not None:
        vl = np.asarray(opts.velocity_limits, float)
        if vl.shape != (n,) or not np.all(np.isfinite(vl)) or np.any(vl <= 0):
            raise InputError(f"velocity_limits: expected {n} positive finite values, got {vl.tolist()}")
        model.velocityLimit = vl.copy()
    if opts.gravity is not None:
        g = _vec(opts.gravity, 3, "gravity")
        model.gravity = pin.Motion(g, np.zeros(3))
    _apply_parameters(model, opts)
    lo, hi, vmax = model.lowerPositionLimit, model.upperPositionLimit, model.velocityLimit
    names = [model.names[i] for i in range(1, model.njoints)]
    for i in range(n):
        if not (np.isfinite(lo[i]) and np.isfinite(hi[i]) and lo[i] < hi[i]):
            raise URDFError(path, f"joint {names[i]!r}", "limit/@lower, limit/@upper",
                            f"no usable position limits ({lo[i]}, {hi[i]})",
                            "give limits in the file or {0}", (limits_setting("position_limits"),))
        if not (np.isfinite(vmax[i]) and vmax[i] > 0):
            raise URDFError(path, f"joint {names[i]!r}", "limit/@velocity",
                            f"no usable velocity limit ({vmax[i]})",
                            "give a positive velocity limit in the file or {0}", (limits_setting("velocity_limits"),))
    drives = resolve_drives(names, checked.drives, **{k: getattr(opts, k) for k in DRIVE_OPTIONS})
    idx = [model.idx_vs[i] for i in range(1, model.njoints)]
    for attr, values in (("armature", drives.armature), ("damping", drives.damping),
                         ("friction", drives.coulomb_friction)):
        arr = np.zeros(n)
        arr[idx] = values
        setattr(model, attr, arr)
    if np.any(drives.coulomb_friction != 0):
        notes.append("Coulomb friction acts in the plant but is not part of N (not differentiable at v = 0): "
                     "a design's certificate does not cover it")
    return Robot(model, name=name, options=opts, xml=checked.xml, drives=drives, notes=tuple(notes),
                 link_masses=checked.link_masses)


def _apply_parameters(model, opts: LoadOptions) -> None:
    """Scale the bodies (``inertia_scale`` × ``link_scales``) and add the payload, in place."""
    n = model.njoints - 1
    scales = np.full(n, float(opts.inertia_scale))
    if opts.link_scales is not None:
        scales *= np.asarray(_check_scales(opts.link_scales, n))
    for i in range(1, model.njoints):
        if scales[i - 1] != 1.0:
            I = model.inertias[i]
            model.inertias[i] = pin.Inertia(I.mass * scales[i - 1], I.lever, I.inertia * scales[i - 1])
    if opts.payload_mass:
        at = _link_placement(model, opts.payload_link)
        c = at.rotation @ _vec(opts.payload_com, 3, "payload com") + at.translation
        model.inertias[at.joint] = model.inertias[at.joint] + pin.Inertia(float(opts.payload_mass), c, np.zeros((3, 3)))


def robot_from_options(options: dict) -> Robot:
    """Rebuild a robot from ``dataclasses.asdict(robot.options)`` (e.g. as stored in a design file).

    Raises :class:`~ctpdc.errors.InputError` naming the field when the dict is not valid.
    """
    import dataclasses

    if not isinstance(options, dict) or "source" not in options:
        raise InputError("robot options: expected a dict with at least 'source' (the robot name or URDF path)")
    valid = {f.name for f in dataclasses.fields(LoadOptions)}
    extra = set(options) - valid
    if extra:
        raise InputError(f"robot options: unknown field(s) {sorted(extra)} (valid: {', '.join(sorted(valid))})")

    def tup(x):
        return tuple(tup(i) for i in x) if isinstance(x, (list, tuple)) else x

    kw = {k: tup(v) for k, v in options.items()}
    kw["source"] = str(options["source"])
    kw.update({k: drive_option(kw.get(k), k) for k in DRIVE_OPTIONS})
    return _load(LoadOptions(**kw))
