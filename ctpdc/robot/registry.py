"""The registry of built-in robots (``robots/registry.toml``).

example-robot-data 6 ships only data: its URDFs are found under the
installed distribution's ``share/example-robot-data/robots`` folder, located
through the package's metadata, never through a hard-coded site path.
"""

from __future__ import annotations

import importlib.metadata
import importlib.resources
import sys
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

from ..errors import InputError, UnknownRobotError

__all__ = ["RobotEntry", "builtin_robots", "left_out", "get_entry", "example_robot_data_dir"]

_ENTRY_KEYS = {"source", "urdf", "description", "lock", "velocity", "position", "allow", "notes",
               "armature", "damping", "coulomb_friction"}
_DRIVE_KEYS = ("armature", "damping", "coulomb_friction")


def data_dir(package: str, folder: str) -> Path:
    """Folder of built-in data shipped as ``package`` (e.g. ctpdc.robots).

    Installed, it is a package inside ctpdc; in a source checkout whose
    ``ctpdc/`` shadows the installed package, it is the repository's top-level
    ``folder`` (robots/, configs/).
    """
    root = Path(__file__).resolve().parents[2]
    if (root / "pyproject.toml").is_file() and (root / folder).is_dir():  # this ctpdc's own checkout
        return root / folder  # (an editable install of another checkout maps ctpdc.robots there)
    try:
        return Path(str(importlib.resources.files(package)))
    except ModuleNotFoundError:
        return root / folder


@dataclass(frozen=True)
class RobotEntry:
    """One built-in robot: where its URDF is and the options it loads with."""

    name: str
    source: str
    urdf: str
    description: str
    lock: tuple = ()
    velocity: tuple | None = None
    position: tuple | None = None
    allow: tuple = ()
    notes: str = ""
    armature: float | tuple | None = None          # [kg·m² or kg], see ctpdc.robot.drives
    damping: float | tuple | None = None           # [N·m·s/rad or N·s/m]
    coulomb_friction: float | tuple | None = None  # [N·m or N]

    @property
    def path(self) -> Path:
        """Absolute path of the URDF file."""
        if self.source == "ctpdc":
            return data_dir("ctpdc.robots", "robots") / self.urdf
        return example_robot_data_dir() / self.urdf


@lru_cache(maxsize=1)
def example_robot_data_dir() -> Path:
    """The ``robots`` folder of the installed example-robot-data package."""
    try:
        dist = importlib.metadata.distribution("example-robot-data")
    except importlib.metadata.PackageNotFoundError:
        raise InputError("example-robot-data is not installed (pip install example-robot-data)") from None
    for f in dist.files or ():
        parts = Path(str(f)).parts
        if "example-robot-data" in parts and "robots" in parts:
            i = parts.index("robots")
            if i > 0 and parts[i - 1] == "example-robot-data":
                return Path(str(dist.locate_file(Path(*parts[: i + 1])))).resolve()
    raise InputError("example-robot-data is installed but ships no robots folder; reinstall it")


@lru_cache(maxsize=1)
def _registry() -> dict:
    text = (data_dir("ctpdc.robots", "robots") / "registry.toml").read_text("utf-8")
    return tomllib.loads(text)


@lru_cache(maxsize=1)
def builtin_robots() -> dict[str, RobotEntry]:
    """All built-in robots by name, in registry order."""
    out = {}
    for name, raw in _registry()["robots"].items():
        extra = set(raw) - _ENTRY_KEYS
        if extra:  # a defect of ours, caught by the tests
            raise InputError(f"robots/registry.toml: [robots.{name}]: unknown key(s) {sorted(extra)}")
        out[name] = RobotEntry(
            name=name,
            source=raw["source"],
            urdf=raw["urdf"],
            description=raw.get("description", ""),
            lock=tuple(raw.get("lock", ())),
            velocity=tuple(raw["velocity"]) if "velocity" in raw else None,
            position=tuple(tuple(p) for p in raw["position"]) if "position" in raw else None,
            allow=tuple(raw.get("allow", ())),
            notes=raw.get("notes", ""),
            **{k: tuple(raw[k]) if isinstance(raw[k], list) else raw[k] for k in _DRIVE_KEYS if k in raw},
        )
    return out


def left_out() -> dict[str, str]:
    """example-robot-data models that are not built in, with the reason."""
    return dict(_registry().get("left_out", {}))


def get_entry(name: str) -> RobotEntry:
    """The entry of a built-in robot; :class:`UnknownRobotError` lists valid names."""
    robots = builtin_robots()
    if name not in robots:
        raise UnknownRobotError(name, list(robots))
    return robots[name]
