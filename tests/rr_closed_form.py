"""The paper's RR arm in closed form (shared/DESIGN.md §8): an independent reference."""

import numpy as np

M1 = M2 = 2.0
A1 = A2 = 0.5
G = 9.81


def mass_matrix(q):
    c2 = np.cos(q[1])
    m11 = (M1 + M2) * A1**2 + M2 * A2**2 + 2 * M2 * A1 * A2 * c2
    m12 = M2 * A2**2 + M2 * A1 * A2 * c2
    m22 = M2 * A2**2
    return np.array([[m11, m12], [m12, m22]])


def nonlinear_effects(q, v):
    s2 = np.sin(q[1])
    n1 = (-M2 * A1 * A2 * (2 * v[0] * v[1] + v[1] ** 2) * s2
          + (M1 + M2) * G * A1 * np.cos(q[0]) + M2 * G * A2 * np.cos(q[0] + q[1]))
    n2 = M2 * A1 * A2 * v[0] ** 2 * s2 + M2 * G * A2 * np.cos(q[0] + q[1])
    return np.array([n1, n2])
