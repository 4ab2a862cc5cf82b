"""Atomic writes: an interrupted save leaves the previous file intact and readable."""

from __future__ import annotations

import errno
import os
import select
import signal
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from ctpdc._io import atomic_write_bytes, atomic_write_text

OLD = "old contents\n" * 1000


def _temps(folder):
    return sorted(p.name for p in folder.iterdir() if p.name.startswith(".") and p.name.endswith(".tmp"))


class _HalfThenFail:
    """A file object whose write stores half of the data, then raises ``exc``."""

    def __init__(self, fh, exc):
        self.fh, self.exc = fh, exc

    def __enter__(self):
        return self

    def __exit__(self, *a):
        self.fh.close()
        return False

    def write(self, data):
        self.fh.write(data[: len(data) // 2])
        self.fh.flush()
        raise self.exc

    def flush(self):
        self.fh.flush()

    def fileno(self):
        return self.fh.fileno()


def test_atomic_write_replaces_the_file(tmp_path):
    path = tmp_path / "out.txt"
    atomic_write_text(path, OLD)
    atomic_write_text(path, "new\n")
    assert path.read_text() == "new\n"
    assert _temps(tmp_path) == []


def test_failed_rename_keeps_the_old_file(tmp_path, monkeypatch):
    path = tmp_path / "out.txt"
    atomic_write_text(path, OLD)

    def boom(src, dst):
        raise OSError(errno.EIO, "simulated failure at rename")
    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(OSError, match="simulated failure"):
        atomic_write_text(path, "new contents\n")
    assert path.read_text() == OLD
    assert _temps(tmp_path) == []


@pytest.mark.parametrize("exc", [OSError(errno.ENOSPC, "No space left on device"), KeyboardInterrupt()],
                         ids=["disk_full", "keyboard_interrupt"])
def test_failure_midway_through_the_write_keeps_the_old_file(tmp_path, monkeypatch, exc):
    path = tmp_path / "out.txt"
    atomic_write_text(path, OLD)
    real = os.fdopen
    monkeypatch.setattr(os, "fdopen", lambda fd, mode: _HalfThenFail(real(fd, mode), exc))
    with pytest.raises(type(exc)):
        atomic_write_bytes(path, b"y" * 100_000)
    assert path.read_text() == OLD
    assert _temps(tmp_path) == []


_CHILD = textwrap.dedent("""
    import os, signal, sys, time
    from ctpdc import _io
    # Ctrl-C raises KeyboardInterrupt even when this child inherits SIGINT ignored (a suite started in the
    # background without job control): what is tested is the writer under the interrupt, not the disposition
    signal.signal(signal.SIGINT, signal.default_int_handler)
    real = os.fdopen

    class Slow:  # writes 1 MB at a time, so that the parent can interrupt it mid-way
        def __init__(self, fh): self.fh = fh
        def __enter__(self): return self
        def __exit__(self, *a): self.fh.close(); return False
        def flush(self): self.fh.flush()
        def fileno(self): return self.fh.fileno()
        def write(self, data):
            view = memoryview(data)
            for i in range(0, len(view), 1 << 20):
                self.fh.write(view[i:i + (1 << 20)]); self.fh.flush()
                if i == 0:
                    print("writing", flush=True)
                time.sleep(0.02)

    os.fdopen = lambda fd, mode: Slow(real(fd, mode))
    _io.atomic_write_bytes(sys.argv[1], b"z" * (48 << 20))
    print("done", flush=True)
""")


def _interrupt_child(path, sig):
    proc = subprocess.Popen([sys.executable, "-c", _CHILD, str(path)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        ready, _, _ = select.select([proc.stdout], [], [], 30.0)
        assert ready, "the child did not start writing"
        assert proc.stdout.readline().strip() == "writing"
        proc.send_signal(sig)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    return proc


def test_child_interrupted_mid_write_of_a_big_file_keeps_the_old_file(tmp_path):
    path = tmp_path / "big.bin"
    atomic_write_text(path, OLD)
    proc = _interrupt_child(path, signal.SIGINT)
    assert proc.returncode != 0  # it did not finish
    assert "KeyboardInterrupt" in proc.stderr.read()
    assert path.read_text() == OLD
    assert _temps(tmp_path) == []  # the interrupted writer removed its temporary file


def test_child_killed_mid_write_of_a_big_file_keeps_the_old_file(tmp_path):
    path = tmp_path / "big.bin"
    atomic_write_text(path, OLD)
    proc = _interrupt_child(path, signal.SIGKILL)
    assert proc.returncode == -signal.SIGKILL
    assert path.read_text() == OLD
    # SIGKILL runs no cleanup: at most a hidden partial temporary file remains beside it,
    # never under the target's name, and the next write still works.
    left = _temps(tmp_path)
    assert all(name.startswith(".big.bin.") for name in left) and len(left) <= 1
    atomic_write_text(path, "after\n")
    assert path.read_text() == "after\n"


def test_interrupted_design_save_leaves_the_old_design_readable(tmp_path, monkeypatch):
    synthesis = pytest.importorskip("ctpdc.synthesis")
    from ctpdc.embedding.convex import ConvexModel
    from ctpdc.embedding.domain import Domain

    model = ConvexModel.from_entries(1, [[0, 0, 0]], [-2.0], [3.0])
    domain = Domain([-1.0], [1.0], [-1.0], [1.0])
    first = synthesis.design(law="torque", model=model, domain=domain, formulation="vertex", inertia="ignore",
                             alpha=0.5, diagnose=False)
    second = synthesis.design(law="torque", model=model, domain=domain, formulation="vertex", inertia="ignore",
                              alpha=1.0, diagnose=False)
    path = tmp_path / "design.json"
    first.save(path)
    real = os.fdopen
    monkeypatch.setattr(os, "fdopen", lambda fd, mode: _HalfThenFail(real(fd, mode), KeyboardInterrupt()))
    with pytest.raises(KeyboardInterrupt):
        second.save(path)
    monkeypatch.setattr(os, "fdopen", real)
    back = synthesis.load_design(path)
    assert back.alpha == first.alpha == 0.5
    np.testing.assert_array_equal(back.F, first.F)
    assert _temps(tmp_path) == []
    second.save(path)  # and an uninterrupted save replaces it
    assert synthesis.load_design(path).alpha == 1.0
