"""Rotation helpers: unit quaternions (w, x, y, z) and rotation matrices.

Conventions (see README, "Conventions"): R maps platform coordinates to base
coordinates; a quaternion q = (w, x, y, z) with w >= 0 after normalisation is
the same rotation as R.  Roll-pitch-yaw, where shown, is the extrinsic
X-Y-Z sequence R = Rz(yaw) @ Ry(pitch) @ Rx(roll), in radians.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]


def quat_normalize(q: Array) -> Array:
    """Unit quaternion with w >= 0 (the two signs are the same rotation)."""
    q = np.asarray(q, dtype=float)
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    q = q / n
    sign = np.where(q[..., :1] < 0.0, -1.0, 1.0)
    return q * sign


def quat_to_matrix(q: Array) -> Array:
    """Rotation matrix (..., 3, 3) of unit quaternion(s) (..., 4) in (w, x, y, z)."""
    q = np.asarray(q, dtype=float)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    out = np.empty(q.shape[:-1] + (3, 3))
    out[..., 0, 0] = 1 - 2 * (y * y + z * z)
    out[..., 0, 1] = 2 * (x * y - w * z)
    out[..., 0, 2] = 2 * (x * z + w * y)
    out[..., 1, 0] = 2 * (x * y + w * z)
    out[..., 1, 1] = 1 - 2 * (x * x + z * z)
    out[..., 1, 2] = 2 * (y * z - w * x)
    out[..., 2, 0] = 2 * (x * z - w * y)
    out[..., 2, 1] = 2 * (y * z + w * x)
    out[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return out


def matrix_to_quat(m: Array) -> Array:
    """Unit quaternion(s) (w >= 0) of rotation matrix(es) (..., 3, 3).

    Shepperd's method, branch per element, so it is exact to round-off for
    every rotation (no loss near 180 degrees).
    """
    m = np.asarray(m, dtype=float)
    flat = m.reshape(-1, 3, 3)
    out = np.empty((flat.shape[0], 4))
    tr = flat[:, 0, 0] + flat[:, 1, 1] + flat[:, 2, 2]
    diag = np.stack([tr, flat[:, 0, 0], flat[:, 1, 1], flat[:, 2, 2]], axis=1)
    k = np.argmax(diag, axis=1)
    for case in range(4):
        sel = k == case
        if not np.any(sel):
            continue
        r = flat[sel]
        if case == 0:
            s = np.sqrt(1.0 + tr[sel]) * 2
            out[sel, 0] = 0.25 * s
            out[sel, 1] = (r[:, 2, 1] - r[:, 1, 2]) / s
            out[sel, 2] = (r[:, 0, 2] - r[:, 2, 0]) / s
            out[sel, 3] = (r[:, 1, 0] - r[:, 0, 1]) / s
        elif case == 1:
            s = np.sqrt(1.0 + r[:, 0, 0] - r[:, 1, 1] - r[:, 2, 2]) * 2
            out[sel, 0] = (r[:, 2, 1] - r[:, 1, 2]) / s
            out[sel, 1] = 0.25 * s
            out[sel, 2] = (r[:, 0, 1] + r[:, 1, 0]) / s
            out[sel, 3] = (r[:, 0, 2] + r[:, 2, 0]) / s
        elif case == 2:
            s = np.sqrt(1.0 + r[:, 1, 1] - r[:, 0, 0] - r[:, 2, 2]) * 2
            out[sel, 0] = (r[:, 0, 2] - r[:, 2, 0]) / s
            out[sel, 1] = (r[:, 0, 1] + r[:, 1, 0]) / s
            out[sel, 2] = 0.25 * s
            out[sel, 3] = (r[:, 1, 2] + r[:, 2, 1]) / s
        else:
            s = np.sqrt(1.0 + r[:, 2, 2] - r[:, 0, 0] - r[:, 1, 1]) * 2
            out[sel, 0] = (r[:, 1, 0] - r[:, 0, 1]) / s
            out[sel, 1] = (r[:, 0, 2] + r[:, 2, 0]) / s
            out[sel, 2] = (r[:, 1, 2] + r[:, 2, 1]) / s
            out[sel, 3] = 0.25 * s
    out = quat_normalize(out)
    return out.reshape(m.shape[:-2] + (4,))


def axis_angle_matrix(axis: Array, angle: float) -> Array:
    """Rot(axis, angle): right-handed rotation by `angle` rad about unit `axis`."""
    a = np.asarray(axis, dtype=float)
    a = a / np.linalg.norm(a)
    c, s = math.cos(angle), math.sin(angle)
    x, y, z = a
    C = 1 - c
    return np.array(
        [
            [c + x * x * C, x * y * C - z * s, x * z * C + y * s],
            [y * x * C + z * s, c + y * y * C, y * z * C - x * s],
            [z * x * C - y * s, z * y * C + x * s, c + z * z * C],
        ]
    )


def rpy_to_matrix(roll: float, pitch: float, yaw: float) -> Array:
    """R = Rz(yaw) Ry(pitch) Rx(roll) (extrinsic X, then Y, then Z), radians."""
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def matrix_to_rpy(m: Array) -> tuple[float, float, float]:
    """Inverse of :func:`rpy_to_matrix` (pitch in [-pi/2, pi/2])."""
    pitch = math.asin(max(-1.0, min(1.0, -float(m[2, 0]))))
    roll = math.atan2(float(m[2, 1]), float(m[2, 2]))
    yaw = math.atan2(float(m[1, 0]), float(m[0, 0]))
    return roll, pitch, yaw


def rotation_angle_between(r1: Array, r2: Array) -> Array:
    """Angle (rad) of the rotation r1^T r2, elementwise over leading axes."""
    rel = np.einsum("...ji,...jk->...ik", r1, r2)
    tr = np.trace(rel, axis1=-2, axis2=-1)
    # acos is ill-conditioned near 0; use the skew part as well.
    skew = np.stack(
        [rel[..., 2, 1] - rel[..., 1, 2], rel[..., 0, 2] - rel[..., 2, 0], rel[..., 1, 0] - rel[..., 0, 1]],
        axis=-1,
    )
    return np.arctan2(np.linalg.norm(skew, axis=-1), tr - 1.0)
