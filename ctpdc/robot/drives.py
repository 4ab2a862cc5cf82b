"""Drive dynamics of the joints: armature, viscous and Coulomb friction, and where each came from.

A joint's drive adds to the rigid-body model (DESIGN.md §1, §9 "Real drives are
not in the URDF")

    (M(q) + diag(armature)) q̈ + N(q, v) + D v + f_c ⊙ sign(v) = τ,   D = diag(damping),

- armature [kg·m² for a revolute joint, kg for a prismatic one]: the rotor
  inertia reflected through the gear, rotor_inertia · gear_ratio²; it is
  Pinocchio's ``model.armature``, which ``crba``, ``rnea``, ``aba``,
  ``computeMinverse`` and ``computeRNEADerivatives`` all include;
- damping [N·m·s/rad or N·s/m]: viscous friction, part of N (so of the exact
  factorization: it adds D to N2);
- coulomb_friction [N·m or N]: f_c ⊙ sign(v) is not differentiable at v = 0, so
  it is *not* part of N nor of the factorization N1 e + N2 ė, and a design's
  certificate does not cover it: it is a bounded, non-vanishing term (at most
  f_c per joint), like a payload, whose certificate is an ultimate bound. It
  acts in the plant (:meth:`ctpdc.robot.Robot.forward_dynamics` and the
  simulator).

This module owns the per-joint record (:class:`JointDrive`, :class:`Drives`),
the validation of the load options ``armature``, ``damping`` and
``coulomb_friction`` (a number for every joint or one number per joint), and
the rule that an option overrides what the URDF gives.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import InputError

__all__ = ["JointDrive", "Drives", "FileDrive", "DRIVE_OPTIONS", "drive_option", "resolve_drives",
           "coulomb_torque"]

#: The drive load options, with their units and what they override in the URDF.
DRIVE_OPTIONS = {
    "armature": ("kg m^2 (revolute) or kg (prismatic)", "drake:rotor_inertia x drake:gear_ratio^2"),
    "damping": ("N m s/rad (revolute) or N s/m (prismatic)", "dynamics/@damping"),
    "coulomb_friction": ("N m (revolute) or N (prismatic)", "dynamics/@friction"),
}

#: Where a value came from when neither the file nor an option gives it.
NONE = "none"
#: Where a value came from when a load option gives it.
OPTION = "option"


@dataclass(frozen=True)
class FileDrive:
    """What a URDF gives for one moving joint (None: absent from the file).

    rotor_inertia [kg·m² or kg] and gear_ratio [1] from a ``<transmission>``'s
    ``drake:rotor_inertia`` / ``drake:gear_ratio`` (Drake's defaults: gear
    ratio 1 when only the rotor inertia is given, rotor inertia 0 when only
    the gear ratio is); damping and friction from ``<dynamics>``.
    """

    rotor_inertia: float | None = None
    gear_ratio: float | None = None
    damping: float | None = None
    friction: float | None = None

    @property
    def armature(self) -> float | None:
        """Reflected rotor inertia rotor_inertia · gear_ratio² [kg·m² or kg], None without either."""
        if self.rotor_inertia is None and self.gear_ratio is None:
            return None
        ratio = 1.0 if self.gear_ratio is None else self.gear_ratio
        return (self.rotor_inertia or 0.0) * ratio * ratio


@dataclass(frozen=True)
class JointDrive:
    """One joint's drive values and their sources ("urdf ...", "option" or "none")."""

    joint: str
    armature: float            # [kg·m² or kg]
    armature_source: str
    damping: float             # [N·m·s/rad or N·s/m]
    damping_source: str
    coulomb_friction: float    # [N·m or N]
    coulomb_source: str


@dataclass(frozen=True)
class Drives:
    """The drives of a robot's n joints, in the robot's joint order."""

    joints: tuple

    @property
    def armature(self) -> np.ndarray:
        """(n,) [kg·m² or kg]."""
        return np.array([d.armature for d in self.joints], dtype=float)

    @property
    def damping(self) -> np.ndarray:
        """(n,) viscous friction [N·m·s/rad or N·s/m]."""
        return np.array([d.damping for d in self.joints], dtype=float)

    @property
    def coulomb_friction(self) -> np.ndarray:
        """(n,) [N·m or N]."""
        return np.array([d.coulomb_friction for d in self.joints], dtype=float)

    def summary(self) -> str:
        """One line when no joint has a drive term, else one line per joint with values and sources."""
        if not any(d.armature or d.damping or d.coulomb_friction for d in self.joints):
            return "drives: none (no armature, damping or Coulomb friction in the file or the options)"
        lines = ["drives: armature [kg m^2 | kg], damping [N m s/rad | N s/m], Coulomb friction [N m | N] "
                 "(Coulomb acts in the plant only: the certificate does not cover it)"]
        for d in self.joints:
            lines.append(f"  {d.joint:<28s} armature {d.armature:.4g} ({d.armature_source}), "
                         f"damping {d.damping:.4g} ({d.damping_source}), "
                         f"Coulomb {d.coulomb_friction:.4g} ({d.coulomb_source})")
        return "\n".join(lines)


def drive_option(value, name: str):
    """Normalise the load option ``name``: None, one number for every joint, or a tuple of numbers.

    Raises :class:`InputError` unless every number is finite and ≥ 0.
    """
    if value is None:
        return None
    a = np.asarray(value, dtype=float) if not isinstance(value, str) else None
    if a is None or a.ndim > 1 or a.size == 0 or not np.all(np.isfinite(a)) or np.any(a < 0):
        raise InputError(f"{name}: expected a number >= 0 for every joint, or one per joint, "
                         f"[{DRIVE_OPTIONS[name][0]}], got {value!r}")
    return float(a) if a.ndim == 0 else tuple(float(x) for x in a)


def _per_joint(value, name: str, joint_names) -> list | None:
    if value is None:
        return None
    n = len(joint_names)
    if isinstance(value, (int, float)):
        return [float(value)] * n
    if len(value) != n:
        raise InputError(f"{name}: got {len(value)} values for the {n} joints "
                         f"({', '.join(joint_names)}); give one number or {n}")
    return [float(x) for x in value]


def resolve_drives(joint_names, from_file: dict, *, armature=None, damping=None,
                   coulomb_friction=None) -> Drives:
    """The drives of ``joint_names``: each option (normalised by :func:`drive_option`)
    overrides the file's :class:`FileDrive` values (``from_file`` maps joint name to it)."""
    opts = {k: _per_joint(v, k, joint_names) for k, v in
            (("armature", armature), ("damping", damping), ("coulomb_friction", coulomb_friction))}
    out = []
    for i, jn in enumerate(joint_names):
        f = from_file.get(jn, FileDrive())
        file_values = {
            "armature": (f.armature, "urdf drake:rotor_inertia"),
            "damping": (f.damping, "urdf dynamics/@damping"),
            "coulomb_friction": (f.friction, "urdf dynamics/@friction"),
        }
        got = {}
        for key, (x, src) in file_values.items():
            if opts[key] is not None:
                got[key] = (opts[key][i], OPTION)
            elif x is not None:
                got[key] = (float(x), src)
            else:
                got[key] = (0.0, NONE)
        out.append(JointDrive(jn, got["armature"][0], got["armature"][1], got["damping"][0],
                              got["damping"][1], got["coulomb_friction"][0], got["coulomb_friction"][1]))
    return Drives(tuple(out))


def coulomb_torque(coulomb_friction, v) -> np.ndarray:
    """f_c ⊙ sign(v), shape (n,) [N·m or N]: the torque Coulomb friction takes from the joint
    (it enters like N: M q̈ + N + f_c ⊙ sign(v) = τ); zero at v = 0 (no stiction model)."""
    return np.asarray(coulomb_friction, dtype=float) * np.sign(np.asarray(v, dtype=float))

