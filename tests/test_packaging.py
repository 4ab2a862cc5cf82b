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


def test_c_kernels_are_built_where_a_compiler_is():
    """pip install builds ctpdc._kernels (optional in pyproject.toml); with a C compiler on the
    machine a missing module means the build failed silently and factorize fell back to numpy."""
    import shutil
    import sysconfig

    import pytest

    import ctpdc.dynamics as fz
    cc = (sysconfig.get_config_var("CC") or "cc").split()[0]
    if shutil.which(cc) is None:
        pytest.skip(f"no C compiler ({cc}) on this machine")
    assert fz._kernels is not None, "ctpdc._kernels is missing: reinstall with pip install -e '.[test]'"
