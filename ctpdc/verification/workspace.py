"""Work arrays kept across verification batches, and the one copy of them a worker thread keeps.

This module owns :class:`Workspace`, the allocator of verify's large intermediates
(factorizations, θ, the loops' blocks, the stacks of the proofs): ``work.empty(name, shape)``
is ``np.empty(shape)`` written into a buffer kept under ``name`` and overwritten by the next
call with that name. Fresh arrays of a few MB per batch are returned to the OS and fault
their pages back in (about 1.3 page faults per state on Panda, 10 % of its throughput).
:data:`FRESH` allocates every time (for :func:`~ctpdc.verification.evaluate` and the
adversarial search, whose results outlive the call).

A workspace sent to a worker arrives as an empty copy (buffers are not pickled);
:meth:`Workspace.resident` gives the first copy of a run that reached the thread, so the
later tasks of the run reuse its buffers. A workspace used inline (not pickled) is used as
it is, so nothing outlives verify in the caller's process.
"""

from __future__ import annotations

import math
import threading
import uuid

import numpy as np

__all__ = ["Workspace", "FRESH"]

#: Per thread of a worker: the workspace copy whose buffers are warm.
_RESIDENT = threading.local()


class Workspace:
    """Named float64 buffers reused across batches; each name holds one array at a time.

    ``keep=False`` (:data:`FRESH`): every :meth:`empty` is a fresh ``np.empty``.
    """

    def __init__(self, keep: bool = True):
        self.keep = keep
        self.token = uuid.uuid4().hex  # the same in every pickled copy of this workspace
        self.copied = False            # True in a copy that came through pickling
        self.buffers: dict[str, np.ndarray] = {}

    def empty(self, name: str, shape) -> np.ndarray:
        """An uninitialized float64 array of ``shape``, in the buffer ``name`` (grown when short)."""
        if not self.keep:
            return np.empty(shape)
        size = math.prod(shape)
        buf = self.buffers.get(name)
        if buf is None or buf.size < size:
            buf = self.buffers[name] = np.empty(size)
        return buf[:size].reshape(shape)

    def resident(self) -> "Workspace":
        """In a worker thread, the first copy of this run's workspace that reached it (kept
        until a copy of another run arrives); an inline workspace is returned as it is."""
        if not self.copied:
            return self
        held = getattr(_RESIDENT, "work", None)
        if held is not None and held.token == self.token:
            return held
        _RESIDENT.work = self
        return self

    def __getstate__(self):
        return {"keep": self.keep, "token": self.token}

    def __setstate__(self, state):
        self.keep, self.token = state["keep"], state["token"]
        self.copied, self.buffers = True, {}


#: The workspace that keeps nothing.
FRESH = Workspace(keep=False)
