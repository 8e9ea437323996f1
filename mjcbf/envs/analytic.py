"""Closed-form kinematics and dynamics of the point-mass 2-link arm (Sec. 4.1, Eqs. 16-20).

These are the paper's formulas, used as oracles against MuJoCo's own quantities. Where the paper
has a misprint (errata 1 and 2, ``docs/errata.md``) both the corrected formula and the printed one
are given, so that the tests *show* the erratum instead of asserting it by hand.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]


def elbow_position(q: Array, l1: float) -> Array:
    """(x1, y1) of Eq. 17, corrected: y1 = L1 S1 [m]. Shape (2,)."""
    return np.array([l1 * np.cos(q[0]), l1 * np.sin(q[0])])


def elbow_position_as_printed(q: Array, l1: float) -> Array:
    """(x1, y1) of Eq. 17 as printed: y1 = L1 S2 (erratum 1) [m]. Shape (2,)."""
    return np.array([l1 * np.cos(q[0]), l1 * np.sin(q[1])])


def forward_kinematics(q: Array, l1: float, l2: float) -> Array:
    """End-effector position y(q) of Eq. 19 [m]. Shape (2,)."""
    q12 = q[0] + q[1]
    return np.array([l1 * np.cos(q[0]) + l2 * np.cos(q12), l1 * np.sin(q[0]) + l2 * np.sin(q12)])


def jacobian(q: Array, l1: float, l2: float) -> Array:
    """∂f/∂q of Eq. 20 [m/rad]. Shape (2, 2)."""
    s1, c1 = np.sin(q[0]), np.cos(q[0])
    s12, c12 = np.sin(q[0] + q[1]), np.cos(q[0] + q[1])
    return np.array([[-l1 * s1 - l2 * s12, -l2 * s12], [l1 * c1 + l2 * c12, l2 * c12]])


def jacobian_dot_qdot(q: Array, qd: Array, l1: float, l2: float) -> Array:
    """d/dt(∂f/∂q) q̇, corrected (erratum 2) [m/s^2]. Shape (2,).

    .. math:: [-L_1 C_1 \\dot q_1^2 - L_2 C_{12} (\\dot q_1+\\dot q_2)^2,\\;
              -L_1 S_1 \\dot q_1^2 - L_2 S_{12} (\\dot q_1+\\dot q_2)^2]
    """
    s1, c1 = np.sin(q[0]), np.cos(q[0])
    s12, c12 = np.sin(q[0] + q[1]), np.cos(q[0] + q[1])
    w12 = (qd[0] + qd[1]) ** 2
    return np.array(
        [-l1 * c1 * qd[0] ** 2 - l2 * c12 * w12, -l1 * s1 * qd[0] ** 2 - l2 * s12 * w12]
    )


def jacobian_dot_qdot_as_printed(q: Array, qd: Array, l1: float, l2: float) -> Array:
    """(d1, d2) of Eq. 20 exactly as printed (cross term 1·q̇1q̇2, d2's +q̇2² sign) [m/s^2]."""
    s1, c1 = np.sin(q[0]), np.cos(q[0])
    s12, c12 = np.sin(q[0] + q[1]), np.cos(q[0] + q[1])
    q1d, q2d = qd
    d1 = (-l1 * c1 - l2 * c12) * q1d**2 + (-l2 * c12) * q1d * q2d + (-l2 * c12) * q2d**2
    d2 = (-l1 * s1 - l2 * s12) * q1d**2 + (-l2 * s12) * q1d * q2d + (l2 * s12) * q2d**2
    return np.array([d1, d2])


def mass_matrix(q: Array, m1: float, m2: float, l1: float, l2: float) -> Array:
    """Point-mass inertia matrix M(q) [kg m^2]. Shape (2, 2)."""
    c2 = np.cos(q[1])
    m11 = (m1 + m2) * l1**2 + m2 * l2**2 + 2.0 * m2 * l1 * l2 * c2
    m12 = m2 * l2**2 + m2 * l1 * l2 * c2
    return np.array([[m11, m12], [m12, m2 * l2**2]])


def bias_force(
    q: Array, qd: Array, m1: float, m2: float, l1: float, l2: float, gravity: float
) -> Array:
    """C(q, q̇) q̇ + g(q) of Eq. 1, gravity along -y [N m]. Shape (2,)."""
    s2 = np.sin(q[1])
    h = m2 * l1 * l2 * s2
    coriolis = np.array([-h * (2.0 * qd[0] * qd[1] + qd[1] ** 2), h * qd[0] ** 2])
    c1, c12 = np.cos(q[0]), np.cos(q[0] + q[1])
    grav = gravity * np.array([(m1 + m2) * l1 * c1 + m2 * l2 * c12, m2 * l2 * c12])
    return coriolis + grav
