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

Progress (this module owns it): ``parallel_map(progress=True)`` draws a rich bar on a
terminal. :class:`ProgressLog` reports the stages of a run (``with log.stage("bounds")``)
for a log file as well: off a terminal, one line per stage with the run's elapsed time
(``[  12.3 s] bounds: 7 entries ...``), and while a stage runs a line at least every
:data:`HEARTBEAT` seconds; the LMI solver's iterations (Clarabel's per-iteration callback,
:func:`solver_callback`) are those lines during a solve. On a terminal a stage shows a
status line with its elapsed time (and the solver's iteration) beside the bars.
"""

from __future__ import annotations

import contextlib
import os
import sys
import threading
import time
from typing import Callable, Sequence

from .errors import InputError

__all__ = ["parallel_map", "cpu_count", "worker_robot", "ProgressLog", "current_log", "solver_callback",
           "clarabel_settings",
           "HEARTBEAT", "LONG_STAGE"]

#: Longest silence of a stage off a terminal [s] (env CTPDC_PROGRESS_INTERVAL overrides).
HEARTBEAT = 10.0
#: A stage running longer than this says so once [s].
LONG_STAGE = 60.0
_ACTIVE = threading.local()  # the ProgressLog of this thread's run, for the solver's callback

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
    from .robot.model import LoadOptions, rebuild
    if not isinstance(robot_or_options, LoadOptions):
        return robot_or_options
    cache = getattr(_LOCAL, "robots", None)
    if cache is None:
        cache = _LOCAL.robots = {}
    try:
        robot = cache.get(robot_or_options)
    except TypeError:  # unhashable options: rebuild every time
        return rebuild(robot_or_options)
    if robot is None:
        robot = cache[robot_or_options] = rebuild(robot_or_options)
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



# -- stage progress ------------------------------------------------------------------

class ProgressLog:
    """The stages of a run, shown as lines a log file keeps or as a status line on a terminal.

    ``mode``: "lines" (one line per stage and a heartbeat, for a log), "terminal" (a rich
    status line with the elapsed time), or "off". ``stream``: where lines go (default stderr).
    Use :meth:`stage` around each stage and :meth:`done` for its result line; the active log
    is :func:`current_log` (for the solver's callback). Lines start with the run's elapsed
    time: ``[  12.3 s] bounds: 7 entries``.
    """

    def __init__(self, mode: str = "lines", *, stream=None, interval: float | None = None):
        if mode not in ("lines", "terminal", "off"):
            raise InputError(f"ProgressLog: mode must be 'lines', 'terminal' or 'off', got {mode!r}")
        self.mode = mode
        self.stream = stream
        env = os.environ.get("CTPDC_PROGRESS_INTERVAL")
        self.interval = float(interval if interval is not None else env if env else HEARTBEAT)
        self.t0 = time.perf_counter()
        self._stage = None
        self._stage_t0 = 0.0
        self._last = 0.0
        self._status = None
        self._detail = ""
        self._lock = threading.Lock()

    @classmethod
    def for_cli(cls, quiet: bool) -> "ProgressLog":
        """'off' when quiet, 'terminal' when stderr is a terminal, else 'lines'."""
        return cls("off" if quiet else "terminal" if sys.stderr.isatty() else "lines")

    def elapsed(self) -> float:
        """Seconds since the log started."""
        return time.perf_counter() - self.t0

    def line(self, text: str) -> None:
        """One line ``[elapsed s] text`` (lines mode; printed above the status line on a terminal)."""
        with self._lock:
            self._last = time.perf_counter()
            if self.mode == "lines":
                print(f"[{self.elapsed():6.1f} s] {text}", file=self.stream or sys.stderr, flush=True)
            elif self.mode == "terminal" and self._status is not None:
                self._status.console.print(f"[{self.elapsed():6.1f} s] {text}", markup=False, highlight=False)

    def done(self, text: str) -> None:
        """The result line of the current stage: ``<stage>: text (took x s)``."""
        took = time.perf_counter() - self._stage_t0
        self.line(f"{self._stage or 'done'}: {text} ({took:.1f} s)")

    def progress(self, detail: str) -> None:
        """Progress inside the stage (e.g. a solver iteration): off a terminal a line for the first
        report of the stage and then at most every ``interval`` seconds; on one, the status line."""
        first, self._detail = not self._detail, detail
        if self.mode == "lines" and (first or time.perf_counter() - self._last >= self.interval):
            self.line(f"{self._stage}: {detail}")
        elif self.mode == "terminal":
            self._refresh()

    def _refresh(self):
        if self._status is not None:
            took = time.perf_counter() - self._stage_t0
            self._status.update(f"{self._stage}: {took:.0f} s" + (f", {self._detail}" if self._detail else ""))

    @contextlib.contextmanager
    def stage(self, name: str):
        """Run a stage: a heartbeat thread keeps the log alive (a line at least every
        ``interval`` s, and once "running long" after :data:`LONG_STAGE` s)."""
        if self.mode == "off":
            yield self
            return
        prev, self._stage, self._stage_t0, self._detail = self._stage, name, time.perf_counter(), ""
        self._last = time.perf_counter()
        stop = threading.Event()
        if self.mode == "terminal":
            from rich.console import Console
            self._status = Console(stderr=True).status(f"{name} ...")
            self._status.start()
        thread = threading.Thread(target=self._heartbeat, args=(name, stop), daemon=True)
        thread.start()
        _ACTIVE.log = self
        try:
            yield self
        finally:
            stop.set()
            thread.join()
            _ACTIVE.log = None
            if self._status is not None:
                self._status.stop()
                self._status = None
            self._stage = prev

    def _heartbeat(self, name, stop):
        said_long = False
        while not stop.wait(min(1.0, self.interval)):
            took = time.perf_counter() - self._stage_t0
            if self.mode == "terminal":
                self._refresh()
                continue
            if not said_long and took >= LONG_STAGE:
                said_long = True
                self.line(f"{name}: running long ({took:.0f} s so far); it goes on (Ctrl-C stops it, "
                          "files already written stay intact)")
            elif time.perf_counter() - self._last >= self.interval:
                self.line(f"{name}: {took:.1f} s elapsed, still running" +
                          (f" (last: {self._detail})" if self._detail else ""))


def current_log() -> ProgressLog | None:
    """The :class:`ProgressLog` whose stage runs in this thread, or None."""
    log = getattr(_ACTIVE, "log", None)
    return log if log is not None and log.mode != "off" else None


def clarabel_settings():
    """Clarabel's default settings, quiet and on one thread (every Clarabel solve of ctpdc takes them).

    One thread because Clarabel's worker threads cost more wall time than they saved on ctpdc's design
    LMIs, mostly as system time (same iterations; measured on Panda's, see the commit that made this
    change), and because one thread gives a solve the same result on every run."""
    import clarabel

    s = clarabel.DefaultSettings()
    s.verbose = False
    s.max_threads = 1
    return s


def solver_callback(solver: str):
    """A per-iteration callback for the LMI solver reporting to :func:`current_log` (None when
    no log is active). Clarabel calls it with its DefaultInfo; it returns False (never stops)."""
    log = current_log()
    if log is None:
        return None

    def callback(info) -> bool:
        log.progress(f"{solver} iteration {info.iterations}, primal cost {info.cost_primal:.4g}, "
                     f"gap {info.gap_rel:.2e}, primal residual {info.res_primal:.2e}")
        return False
    return callback
