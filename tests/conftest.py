import os

os.environ.setdefault("MPLBACKEND", "Agg")

import numpy as np
import pytest

import ctpdc

ALL_ROBOTS = list(ctpdc.builtin_robots())


@pytest.fixture(scope="session")
def robots():
    """Every built-in robot, loaded once."""
    return {name: ctpdc.load_robot(name) for name in ALL_ROBOTS}


@pytest.fixture
def rng():
    return np.random.default_rng(12345)
