"""Rotation helpers: skew matrices, DCMs, scalar-first quaternions, rotation vectors, ZYX Euler.

Conventions are those of the package docstring: ``C_ab @ v_b = v_a``, ``q_ab`` scalar first,
Euler angles ZYX with ``C_nb = Rz(yaw) @ Ry(pitch) @ Rx(roll)``.
References: Groves 2nd ed. sec. 2.2 (eqs. 2.15-2.43), Sola, "Quaternion kinematics for the
error-state Kalman filter" (2017), sec. 2-4.

Every function takes a single rotation ((3,), (4,) or (3, 3)) unless it says it takes a stack.
"""

import math

import numpy as np


def skew(v):
    """Cross-product matrix: ``skew(a) @ b == np.cross(a, b)``. v: (3,) -> (3, 3)."""
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def C_from_q(q):
    """DCM from a unit quaternion. q: (4,) scalar first -> (3, 3)."""
    w, x, y, z = q
    return np.array(
        [
            [w * w + x * x - y * y - z * z, 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), w * w - x * x + y * y - z * z, 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z],
        ]
    )


def q_from_C(C):
    """Unit quaternion (scalar first, w >= 0) from a DCM (Shepperd's method). C: (3, 3) -> (4,)."""
    (c00, c01, c02), (c10, c11, c12), (c20, c21, c22) = np.asarray(C, dtype=float).tolist()
    tr = c00 + c11 + c22
    candidates = (tr, c00, c11, c22)
    i = candidates.index(max(candidates))  # the first largest, as np.argmax
    if i == 0:
        s = 2.0 * math.sqrt(1.0 + tr)
        q = (0.25 * s, (c21 - c12) / s, (c02 - c20) / s, (c10 - c01) / s)
    elif i == 1:
        s = 2.0 * math.sqrt(1.0 + c00 - c11 - c22)
        q = ((c21 - c12) / s, 0.25 * s, (c01 + c10) / s, (c02 + c20) / s)
    elif i == 2:
        s = 2.0 * math.sqrt(1.0 - c00 + c11 - c22)
        q = ((c02 - c20) / s, (c01 + c10) / s, 0.25 * s, (c12 + c21) / s)
    else:
        s = 2.0 * math.sqrt(1.0 - c00 - c11 + c22)
        q = ((c10 - c01) / s, (c02 + c20) / s, (c12 + c21) / s, 0.25 * s)
    q = np.array(q)
    return q if q[0] >= 0.0 else -q


def q_multiply(p, q):
    """Hamilton product ``p * q``: ``C_from_q(p*q) = C_from_q(p) @ C_from_q(q)``. (4,), (4,) -> (4,)."""
    pw, px, py, pz = p
    qw, qx, qy, qz = q
    return np.array(
        [
            pw * qw - px * qx - py * qy - pz * qz,
            pw * qx + px * qw + py * qz - pz * qy,
            pw * qy - px * qz + py * qw + pz * qx,
            pw * qz + px * qy - py * qx + pz * qw,
        ]
    )


def q_from_rotvec(phi):
    """Quaternion of the rotation vector phi (axis * angle, rad). (3,) -> (4,)."""
    angle = float(np.sqrt(phi @ phi))
    half = 0.5 * angle
    # sin(x)/x by its series where the division would lose digits (error < 1e-17 below 1e-4).
    k = 0.5 - angle * angle / 48.0 if angle < 1e-4 else np.sin(half) / angle
    return np.array([np.cos(half), k * phi[0], k * phi[1], k * phi[2]])


def C_from_rotvec(phi):
    """DCM of the rotation vector phi (rad). (3,) -> (3, 3)."""
    return C_from_q(q_from_rotvec(phi))


def rotvec_from_C(C):
    """Rotation vector (rad, angle in [0, pi]) of a DCM; inverse of :func:`C_from_rotvec`. (3, 3) -> (3,)."""
    q = q_from_C(C)
    s = float(np.sqrt(q[1] ** 2 + q[2] ** 2 + q[3] ** 2))
    angle = 2.0 * np.arctan2(s, q[0])
    k = 2.0 + s * s / 3.0 if s < 1e-6 else angle / s  # 2 asin(s) / s = 2 + s^2 / 3 + O(s^4)
    return k * q[1:]


def C_nb_from_euler(roll, pitch, yaw):
    """DCM body -> NED from ZYX Euler angles (rad): ``Rz(yaw) @ Ry(pitch) @ Rx(roll)``.

    Scalars -> (3, 3); arrays of shape (n,) -> (n, 3, 3).
    """
    cr, sr = np.cos(roll), np.sin(roll)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cy, sy = np.cos(yaw), np.sin(yaw)
    rows = [[cp * cy, sr * sp * cy - cr * sy, cr * sp * cy + sr * sy],
            [cp * sy, sr * sp * sy + cr * cy, cr * sp * sy - sr * cy],
            [-sp, sr * cp, cr * cp]]
    return np.stack([np.stack(r, -1) for r in rows], -2)


def rpy_from_q(q):
    """ZYX Euler angles (roll, pitch, yaw) in rad of a unit quaternion q_nb (4,), scalar first;
    yaw in [-pi, pi). Scalar code (it runs once per output row); returns a tuple of floats."""
    q0, q1, q2, q3 = q.tolist() if isinstance(q, np.ndarray) else map(float, q)
    c20 = 2.0 * (q1 * q3 - q0 * q2)
    c21 = 2.0 * (q2 * q3 + q0 * q1)
    c22 = q0 * q0 - q1 * q1 - q2 * q2 + q3 * q3
    c10 = 2.0 * (q1 * q2 + q0 * q3)
    c00 = q0 * q0 + q1 * q1 - q2 * q2 - q3 * q3
    yaw = math.atan2(c10, c00)
    return (math.atan2(c21, c22), -math.asin(min(1.0, max(-1.0, c20))),
            yaw if yaw < math.pi else -math.pi)


def wrap_pi(angle):
    """Wrap angles (rad, scalar or array) into [-pi, pi)."""
    return (np.asarray(angle) + np.pi) % (2.0 * np.pi) - np.pi


def theta_n_from_rpy_jacobian(pitch, yaw):
    """Jacobian J with ``delta_theta_n = J @ [d_roll, d_pitch, d_yaw]``.

    A small change of the ZYX Euler angles changes C_nb to ``(I + skew(delta_theta_n)) C_nb``;
    the columns are the roll, pitch and yaw axes resolved in n (Groves eq. 2.58, written in n).
    The roll axis is body x, so J does not depend on roll. Maps a roll/pitch/yaw covariance to
    the rotation-vector residual: ``R_theta = J R_rpy J^T``. Scalars (rad) -> (3, 3).
    """
    cp, sp = np.cos(pitch), np.sin(pitch)
    cy, sy = np.cos(yaw), np.sin(yaw)
    return np.array([[cp * cy, -sy, 0.0], [cp * sy, cy, 0.0], [-sp, 0.0, 1.0]])


def rpy_from_theta_n_jacobian(pitch, yaw):
    """The inverse of :func:`theta_n_from_rpy_jacobian`, written out:
    ``[d_roll, d_pitch, d_yaw] = J_inv @ delta_theta_n``; singular at pitch = +-90 deg.
    Maps a rotation-vector covariance to roll/pitch/yaw: ``R_rpy = J_inv R_theta J_inv^T``.
    Scalars (rad) -> (3, 3)."""
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    return np.array([[cy / cp, sy / cp, 0.0], [-sy, cy, 0.0], [sp * cy / cp, sp * sy / cp, 1.0]])
