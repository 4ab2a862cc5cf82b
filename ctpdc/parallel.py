"""The project's single parallel back end for embarrassingly parallel work.

    results = parallel_map(fn, tasks, n_jobs=None, backend=None)

returns ``[fn(t) for t in tasks]`` in task order. Back ends:

- ``None`` or ``"local"``: joblib's loky processes on this machine
  (``n_jobs=None`` uses every core the process may run on; ``n_jobs=1`` runs
  inline, with no process overhead);
- ``"dask"`` (the current ``distributed`` client), or a scheduler address
  such as ``"tcp://host:8786"`` / ``"dask://host:8786"``: joblib's dask back
  end through a ``distributed.Client`` (optional: ``pip install ctpdc[dask]``).

Results must never depend on ``n_jobs`` or the back end: callers split work
into tasks whose content (e.g. a seed and an offset into a quasi-random
sequence) is fixed before dispatch, and combine results in task order.
``fn`` and the tasks must be picklable (module-level functions; robots are
picklable, rebuilt from their source in a worker: see :func:`worker_robot`).
"""

from __future__ import annotations

import os
import sys
import threading
from typing import Callable, Sequence

from .errors import InputError

__all__ = ["parallel_map", "cpu_count", "worker_robot"]

#: Seconds to wait for a dask scheduler before giving up.
DASK_CONNECT_TIMEOUT = 10.0
_LOCAL = threading.local()   # per-thread robot cache: Pinocchio data is not thread safe


def cpu_count() -> int:
    """Cores this process may run on (affinity-aware)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        return os.cpu_count() or 1


def worker_robot(robot_or_options):
    """A Robot from a Robot (returned as is) or its ``LoadOptions`` (rebuilt once per process).

    Tasks send ``robot.options`` rather than the robot, so a worker loads each
    model once and reuses it across tasks (one copy per thread: dask workers may
    run tasks in threads, and Pinocchio's data is not thread safe).
    """
    from .robot.model import LoadOptions, _rebuild
    if not isinstance(robot_or_options, LoadOptions):
        return robot_or_options
    cache = getattr(_LOCAL, "robots", None)
    if cache is None:
        cache = _LOCAL.robots = {}
    try:
        robot = cache.get(robot_or_options)
    except TypeError:  # unhashable options: rebuild every time
        return _rebuild(robot_or_options)
    if robot is None:
        robot = cache[robot_or_options] = _rebuild(robot_or_options)
    return robot


def _check_n_jobs(n_jobs):
    if n_jobs is None:
        return None
    if isinstance(n_jobs, bool) or not isinstance(n_jobs, int) or n_jobs == 0 or n_jobs < -1:
        raise InputError(f"n_jobs must be None, -1 or a positive integer, got {n_jobs!r}")
    return n_jobs


def _dask_client(backend: str):
    """(client, close it after use?) for a dask back end."""
    try:
        import distributed
    except ImportError as exc:
        raise InputError(f"backend {backend!r} needs dask: pip install ctpdc[dask]") from exc
    if backend == "dask":
        try:
            return distributed.get_client(), False
        except ValueError as exc:
            raise InputError("backend 'dask' needs a running distributed.Client; start one or pass "
                             "the scheduler address, e.g. backend='tcp://host:8786'") from exc
    address = "tcp://" + backend[len("dask://"):] if backend.startswith("dask://") else backend
    try:
        return distributed.Client(address, set_as_default=False, timeout=DASK_CONNECT_TIMEOUT), True
    except OSError as exc:
        raise InputError(f"backend {backend!r}: cannot reach the dask scheduler ({exc})") from exc


def _progress(total: int, description: str, progress: bool):
    """A rich progress bar, or None when off or not on a terminal."""
    if not progress or not sys.stderr.isatty():
        return None
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn
    bar = Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                   TimeRemainingColumn(), transient=True)
    bar.start()
    bar.add_task(description or "working", total=total)
    return bar


def parallel_map(fn: Callable, tasks: Sequence, *, n_jobs: int | None = None, backend: str | None = None,
                 progress: bool = False, description: str = "") -> list:
    """``[fn(t) for t in tasks]`` computed in parallel, in task order.

    Parameters
    ----------
    fn : picklable callable of one task
    tasks : sequence of picklable tasks
    n_jobs : workers; None = all local cores (or every dask worker), 1 = inline, -1 = all
    backend : None | "local" | "dask" | "tcp://host:port" | "dask://host:port"
    progress : show a rich progress bar (only when stderr is a terminal)
    description : progress bar label
    """
    tasks = list(tasks)
    n_jobs = _check_n_jobs(n_jobs)
    if backend is not None and not isinstance(backend, str):
        raise InputError(f"backend must be None, 'local', 'dask' or a scheduler address, got {backend!r}")
    local = backend in (None, "local")
    if not local and not (backend == "dask" or "://" in backend):
        raise InputError(f"backend must be None, 'local', 'dask' or a scheduler address like "
                         f"'tcp://host:8786', got {backend!r}")
    bar = _progress(len(tasks), description, progress)
    try:
        if local and (n_jobs == 1 or len(tasks) <= 1 or (n_jobs is None and cpu_count() == 1)):
            out = []
            for t in tasks:
                out.append(fn(t))
                if bar is not None:
                    bar.advance(0)
            return out
        import joblib
        if local:
            jobs = min(cpu_count() if n_jobs in (None, -1) else n_jobs, len(tasks))
            par = joblib.Parallel(n_jobs=jobs, backend="loky", return_as="generator")
            gen = par(joblib.delayed(fn)(t) for t in tasks)
            return _collect(gen, bar)
        client, owned = _dask_client(backend)
        try:
            with joblib.parallel_config(backend="dask", client=client):
                jobs = -1 if n_jobs is None else n_jobs
                par = joblib.Parallel(n_jobs=jobs, return_as="generator")
                gen = par(joblib.delayed(fn)(t) for t in tasks)
                return _collect(gen, bar)
        finally:
            if owned:
                client.close()
    finally:
        if bar is not None:
            bar.stop()


def _collect(gen, bar) -> list:
    out = []
    for r in gen:
        out.append(r)
        if bar is not None:
            bar.advance(0)
    return out

