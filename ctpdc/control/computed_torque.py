"""Classical computed torque (paper eq. 4, with ctpdc's sign) and the controller interface.

Sign convention (shared/DESIGN.md §2): e = q_d − q, ė = v_d − v, ē = [e; ė] (2n,),
A0 = [[0, I], [0, 0]], B = [[0], [I]], outer loop u = F ē with A0 + B F Hurwitz.

Classical law:  τ = M(q) (a_d − u) + N(q, v)   ⇒   ë = u  exactly (on the nominal model).

It is evaluated as a single inverse-dynamics call, τ = RNEA(q, v, a_d − u) (+ D v for
viscous damping), which equals M(q)(a_d − u) + N(q, v) without forming M.
Units: q [rad|m], v [rad/s|m/s], a_d [rad/s²|m/s²], τ [N·m|N]; F has units
[1/s², 1/s] in its [e, ė] columns.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import pinocchio as pin

from ..errors import InputError

try:  # the step's inputs into the work rows in one C call (arithmetic only)
    from .. import _kernels
except ImportError:  # pragma: no cover - built without a C compiler: numpy
    _kernels = None

__all__ = ["Controller", "ComputedTorque", "check_gain", "error_system", "pole_mismatch", "PAPER_CLASSICAL_K", "paper_classical_gain"]

#: The classical outer-loop gain printed in the paper (Section IV). It stabilizes with
#: e = q − q_d; with ctpdc's e = q_d − q the same loop is F = −K (DESIGN §2).
#: Closed-loop poles of A0 − B K: −6 ± 6i, −3 ± 3i.
PAPER_CLASSICAL_K = np.array([[35.9846, -0.0014, 8.9979, -3.0020],
                              [-0.0014, 36.0154, 2.9980, 9.0021]])
PAPER_CLASSICAL_K.setflags(write=False)

#: The poles the paper's classical gain was placed at.
PAPER_CLASSICAL_POLES = (-6 + 6j, -6 - 6j, -3 + 3j, -3 - 3j)


_NAMES = ("q", "v", "q_d", "v_d", "a_d")


def paper_classical_gain() -> np.ndarray:
    """F = −K for the paper's printed classical gain K, shape (2, 4) [1/s², 1/s]."""
    return -PAPER_CLASSICAL_K.copy()


def pole_mismatch(got, want) -> float:
    """Largest distance between two pole sets under the best one-to-one matching."""
    from scipy.optimize import linear_sum_assignment

    got, want = np.asarray(got, complex).ravel(), np.asarray(want, complex).ravel()
    if got.shape != want.shape:
        return math.inf
    D = np.abs(got[:, None] - want[None, :])
    r, c = linear_sum_assignment(D)
    return float(D[r, c].max())


def error_system(n: int) -> tuple[np.ndarray, np.ndarray]:
    """(A0, B) of the linear error system ė̄ = A0 ē + B u: shapes (2n, 2n), (2n, n)."""
    A0 = np.zeros((2 * n, 2 * n))
    A0[:n, n:] = np.eye(n)
    B = np.zeros((2 * n, n))
    B[n:, :] = np.eye(n)
    return A0, B


class Controller:
    """Common interface of ctpdc's tracking controllers.

    ``torque(q, v, q_d, v_d, a_d) -> τ`` (n,) [N·m|N]; after each call:
    ``last_u`` (n,) the outer-loop signal u, ``last_theta`` (p,) the scheduling
    parameters or None, ``last_weights`` (2^p,) the vertex weights or None,
    ``out_of_domain`` True when the state left the design's domain.
    ``P`` is the design's Lyapunov matrix (2n, 2n) or None; ``name`` a short label.
    The returned τ and the ``last_*`` arrays are internal buffers overwritten by the
    next call: copy them to keep them.
    """

    name = "controller"
    P = None
    last_theta = None
    last_weights = None
    n_theta = 0
    n_weights = 0

    def __init__(self, robot):
        self.robot = robot
        self.n = n = robot.n
        self.model = robot.model
        self.data = robot.model.createData()
        self._X = np.zeros((5, n))          # rows: q, v, q_d, v_d, a_d
        self._Xflat = self._X.reshape(-1)
        self._ones = np.ones(5 * n)
        self._shape = (n,)
        self._rows = tuple(self._X[i] for i in range(5))
        self._rows_in = _kernels.step_rows if _kernels is not None else None
        self._no_scale = np.zeros(2 * n)    # step_rows' segment size, unused here
        self._zero = np.zeros(n)
        self._damping = np.array(robot.damping, dtype=float)
        self._has_damping = bool(np.any(self._damping != 0.0))
        self.last_u = np.zeros(n)
        self.out_of_domain = False
        self._tau = np.zeros(n)

    def _load(self, q, v, q_d, v_d, a_d):
        """Copy the inputs into the work buffer; raise InputError on bad shape or non-finite values.
        C-contiguous float64 (n,) vectors in one C call (:func:`ctpdc._kernels.step_rows`), every
        controller alike; anything else is converted here, or named in the error."""
        if self._rows_in is not None:
            h = self._rows_in(self._Xflat, q, v, q_d, v_d, a_d, self._no_scale)
            if h is not None and h == h:
                return self._rows
        return self._load_general(q, v, q_d, v_d, a_d)

    def _load_general(self, q, v, q_d, v_d, a_d):
        """:meth:`_load` for any input: converts it, or raises InputError naming what is wrong."""
        xs = (q, v, q_d, v_d, a_d)
        try:
            fast = q.shape == v.shape == q_d.shape == v_d.shape == a_d.shape == self._shape
        except AttributeError:
            fast = False
        if not fast:
            xs = tuple(self._coerce(x, i) for i, x in enumerate(xs))
        try:
            np.concatenate(xs, out=self._Xflat)                   # one copy into the work buffer
        except (TypeError, ValueError) as exc:
            raise InputError(f"{type(self).__name__}.torque: q, v, q_d, v_d, a_d must be real vectors of "
                             f"shape ({self.n},): {exc}") from None
        if not math.isfinite(np.dot(self._ones, self._Xflat)):   # one product catches NaN and inf
            self._raise_if_non_finite()
        return self._rows

    def _raise_if_non_finite(self):
        X = self._X
        bad = [w for i, w in enumerate(_NAMES) if not np.isfinite(X[i]).all()]
        if bad:
            raise InputError(f"{type(self).__name__}.torque: non-finite value in {', '.join(bad)} "
                             f"({'; '.join(np.array2string(X[_NAMES.index(b)]) for b in bad)}); "
                             "check the sensor signal or the trajectory")

    def _coerce(self, x, i):
        try:
            a = np.asarray(x, dtype=float)
        except (TypeError, ValueError) as exc:
            raise InputError(f"{type(self).__name__}.torque: {_NAMES[i]} is not a real vector: {exc}") from None
        if a.shape != (self.n,):
            raise InputError(f"{type(self).__name__}.torque: {_NAMES[i]} must have shape ({self.n},), "
                             f"got {a.shape}")
        return a

    def torque(self, q, v, q_d, v_d, a_d) -> np.ndarray:  # pragma: no cover - interface
        raise NotImplementedError


def check_gain(F, n, what="gain") -> np.ndarray:
    """F as a float (n, 2n) array [1/s², 1/s] (u = F ē); raises InputError on shape or non-finite values."""
    F = np.array(F, dtype=float)
    if F.shape != (n, 2 * n):
        raise InputError(f"{what}: expected shape ({n}, {2 * n}) (u = F [e; ė]), got {F.shape}")
    if not np.all(np.isfinite(F)):
        raise InputError(f"{what}: values must be finite")
    return F


class ComputedTorque(Controller):
    """Classical computed torque τ = M(q)(a_d − u) + N(q, v), u = F ē.

    Parameters
    ----------
    robot : Robot          the controller's model (may differ from the plant)
    gain : (n, 2n)         F with A0 + B F Hurwitz (checked: InputError otherwise)

    With an exact model the error obeys ë = u = F ē (linear, time invariant).
    """

    name = "classical CT"

    def __init__(self, robot, gain):
        super().__init__(robot)
        F = check_gain(gain, self.n)
        A0, B = error_system(self.n)
        eig = np.linalg.eigvals(A0 + B @ F)
        if not np.all(eig.real < 0):
            raise InputError(f"ComputedTorque: A0 + B F is not Hurwitz (eigenvalues "
                             f"{np.array2string(eig, precision=3)}); with e = q_d − q the gain must "
                             "be negative definite-like, e.g. F = −K for a textbook K, or use from_poles")
        self.F = F
        self.F.setflags(write=False)
        self.poles = eig
        self._e = np.zeros(2 * self.n)
        self._acc = np.zeros(self.n)

    @classmethod
    def from_poles(cls, robot, poles) -> "ComputedTorque":
        """Place the 2n eigenvalues of A0 + B F at ``poles`` (scipy.signal.place_poles).

        ``poles``: 2n values in the open left half plane, complex ones in conjugate
        pairs, each repeated at most n times (the rank of B).
        """
        from scipy.signal import place_poles

        n = robot.n
        p = np.asarray(poles, dtype=complex).ravel()
        if p.shape != (2 * n,):
            raise InputError(f"from_poles: need {2 * n} poles for n = {n} joints, got {p.size}")
        if not np.all(np.isfinite(p)) or not np.all(p.real < 0):
            raise InputError(f"from_poles: poles must be finite with negative real part, got {p}")
        A0, B = error_system(n)
        try:
            with warnings.catch_warnings():   # its robustness-iteration warning; the result is checked below
                warnings.simplefilter("ignore", UserWarning)
                res = place_poles(A0, B, p)
        except ValueError as exc:
            raise InputError(f"from_poles: cannot place {p}: {exc}") from None
        ctl = cls(robot, -res.gain_matrix)
        miss = pole_mismatch(ctl.poles, p)
        if not miss <= 1e-6 * max(1.0, float(np.abs(p).max())):
            raise InputError(f"from_poles: placement missed the requested poles by {miss:.2e} (got "
                             f"{np.array2string(np.sort_complex(ctl.poles), precision=4)}); avoid poles "
                             "repeated more than n times")
        return ctl

    @staticmethod
    def paper_gain() -> np.ndarray:
        """The paper's classical gain in ctpdc's sign, F = −K (2, 4); see :func:`paper_classical_gain`."""
        return paper_classical_gain()

    @classmethod
    def paper(cls, robot) -> "ComputedTorque":
        """The paper's classical baseline F = −K (poles −6 ± 6i, −3 ± 3i); robot must have n = 2."""
        if robot.n != 2:
            raise InputError(f"ComputedTorque.paper: the paper's gain is for n = 2 joints, robot has {robot.n}; "
                             "use from_poles")
        return cls(robot, paper_classical_gain())

    def gain(self, q=None, v=None, q_d=None, v_d=None) -> np.ndarray:
        """The constant outer-loop gain F (n, 2n) (arguments accepted for interface symmetry)."""
        return self.F

    def torque(self, q, v, q_d, v_d, a_d) -> np.ndarray:
        """τ = M(q)(a_d − F ē) + N(q, v), shape (n,) [N·m|N]."""
        q, v, q_d, v_d, a_d = self._load(q, v, q_d, v_d, a_d)
        n = self.n
        e = self._e
        np.subtract(q_d, q, out=e[:n])
        np.subtract(v_d, v, out=e[n:])
        u = np.dot(self.F, e, out=self.last_u)
        np.subtract(a_d, u, out=self._acc)
        tau = pin.rnea(self.model, self.data, q, v, self._acc)
        if self._has_damping:
            tau = tau + self._damping * v
        return tau
