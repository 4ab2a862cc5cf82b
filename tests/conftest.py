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


@pytest.fixture(scope="session")
def rr_acceleration():
    """(robot, domain, bounds) of the acceleration law for the RR arm over its box with
    |v| <= 7.5 rad/s (DESIGN.md §9), seeded: the rate tests' common model."""
    from ctpdc.embedding import Domain
    from ctpdc.embedding.acceleration import acceleration_bounds
    r = ctpdc.load_robot("rr")
    v = 7.5 * np.ones(2)
    d = Domain.from_robot(r, v_lower=-v, v_upper=v)
    return r, d, acceleration_bounds(r, d, samples=4096, validate=4096, seed=0)
