"""Packaging guards: every subpackage ships, built-in data is found through the package."""

import sys
from pathlib import Path

if sys.version_info >= (3, 11):
    import tomllib
else:
    import tomli as tomllib

import ctpdc
from ctpdc.robot.registry import example_robot_data_dir

ROOT = Path(__file__).resolve().parents[1]


def test_every_subpackage_is_listed_in_pyproject():
    listed = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    found = {".".join(p.relative_to(ROOT).parent.parts) for p in (ROOT / "ctpdc").rglob("__init__.py")}
    assert found <= listed, f"add to pyproject.toml [tool.setuptools] packages: {sorted(found - listed)}"


def test_builtin_files_exist():
    for name, entry in ctpdc.builtin_robots().items():
        assert entry.path.is_file(), (name, entry.path)
    assert (example_robot_data_dir() / "ur_description").is_dir()
