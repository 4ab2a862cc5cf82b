"""The parallel back end: order, determinism across n_jobs and back ends (local loky, dask)."""

import numpy as np
import pytest

from ctpdc import Domain, load_robot, sector_bounds
from ctpdc.errors import InputError
from ctpdc.parallel import parallel_map, worker_robot


def _square(x):
    return x * x


def _fields(b):
    return (b.sampled_lower, b.sampled_upper, b.refined_lower, b.refined_upper, b.lower, b.upper)


def test_parallel_map_order_inline_and_local():
    tasks = list(range(23))
    assert parallel_map(_square, tasks, n_jobs=1) == [t * t for t in tasks]
    assert parallel_map(_square, tasks, n_jobs=2) == [t * t for t in tasks]
    assert parallel_map(_square, [], n_jobs=2) == []


def test_parallel_map_bad_options():
    for bad in (0, -2, 1.5, True):
        with pytest.raises(InputError, match="n_jobs"):
            parallel_map(_square, [1], n_jobs=bad)
    with pytest.raises(InputError, match="backend"):
        parallel_map(_square, [1], backend="spark")
    with pytest.raises(InputError, match="backend"):
        parallel_map(_square, [1], backend=3)


def test_worker_robot_rebuilds_from_options_once():
    rr = load_robot("rr")
    assert worker_robot(rr) is rr
    a = worker_robot(rr.options)
    assert a is worker_robot(rr.options) and a is not rr and a.n == 2


@pytest.fixture(scope="module")
def rr_inline():
    rr = load_robot("rr")
    dom = Domain.from_robot(rr)
    # 20000 samples = 3 chunks: chunk boundaries matter for determinism
    return rr, dom, sector_bounds(rr, dom, samples=20_000, validate=20_000, n_jobs=1)


def test_bounds_identical_on_two_local_workers(rr_inline):
    rr, dom, a = rr_inline
    b = sector_bounds(rr, dom, samples=20_000, validate=20_000, n_jobs=2)
    for x, y in zip(_fields(a), _fields(b)):
        np.testing.assert_array_equal(x, y)
    assert a.validation_outside == b.validation_outside == 0


@pytest.mark.parametrize("processes", [False, True])
def test_bounds_identical_on_dask(rr_inline, processes):
    distributed = pytest.importorskip("distributed")
    rr, dom, a = rr_inline
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=processes,
                                  dashboard_address=None) as cluster:
        b = sector_bounds(rr, dom, samples=20_000, validate=20_000, backend=cluster.scheduler_address)
    for x, y in zip(_fields(a), _fields(b)):
        np.testing.assert_array_equal(x, y)
    assert b.validation_outside_refined == a.validation_outside_refined


def test_dask_unreachable_scheduler_is_an_input_error(monkeypatch):
    pytest.importorskip("distributed")
    import ctpdc.parallel
    monkeypatch.setattr(ctpdc.parallel, "DASK_CONNECT_TIMEOUT", 1.0)
    with pytest.raises(InputError, match="dask"):
        parallel_map(_square, [1, 2], backend="tcp://127.0.0.1:9")
