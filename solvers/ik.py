"""Inverse kinematics: pose -> every sensor reading (closed form, exact).

For leg i: d = p + R b_i - a_i, rho_i = |d|, n = d / rho_i,
t2 = asin(n . u_i), t1 = atan2(-n . v_i, n . w_i)   (docs/conventions.md), computed by the
one sensor model (:func:`.sensors.readings`).
"""

from __future__ import annotations

import numpy as np

from .geometry import Geometry
from .measurement import Measurement
from .pose import Pose
from .rotation import Array, quat_to_matrix
from .sensors import joint_point, leg_lengths, readings


def _ik(geometry: Geometry, positions: Array, rotations: Array) -> dict[str, Array]:
    """Every reading at N poses (positions (N, 3), rotations (N, 3, 3)): the sensor model of :mod:`.sensors`."""
    rho, t1, t2 = readings(geometry.A, geometry.B, geometry.U, geometry.V, geometry.W, positions, rotations)
    out = {"lengths": rho, "t1": t1, "t2": t2}
    if len(geometry.passive_legs):
        out["passive"] = leg_lengths(geometry.A_passive, geometry.B_passive, positions, rotations)
    else:
        out["passive"] = np.zeros((rho.shape[0], 0))
    return out


def inverse_kinematics(geometry: Geometry, pose: Pose) -> Measurement:
    """Every reading the machine could give at `pose`.

    Returns lengths of legs 1..6 (m), both encoder angles (t1, t2) of every leg
    (rad; the caller drops the ones not fitted, e.g. with
    ``Measurement.with_angles(geometry.encoders)``) and passive-leg lengths (m).
    """
    r = _ik(geometry, pose.position[None], pose.rotation[None])
    t1, t2 = r["t1"][0], r["t2"][0]
    return Measurement(
        tuple(float(x) for x in r["lengths"][0]),
        {i + 1: (float(t1[i]), float(t2[i])) for i in range(6)},
        tuple(float(x) for x in r["passive"][0]),
    )


def inverse_kinematics_batch(geometry: Geometry, positions: Array, quaternions: Array) -> dict[str, Array]:
    """Vectorised IK over N poses.

    positions (N, 3) m, quaternions (N, 4) (w, x, y, z).  Returns a dict with
    ``lengths`` (N, 6) m, ``t1`` and ``t2`` (N, 6) rad, ``passive`` (N, k) m.
    """
    return _ik(geometry, np.asarray(positions, dtype=float), quat_to_matrix(np.asarray(quaternions, dtype=float)))


def leg_direction(geometry: Geometry, leg: int, t1: float, t2: float) -> Array:
    """Unit direction n of leg `leg` (1..6) from its encoder angles, base frame.

    n = sin(t2) u + cos(t2) (cos(t1) w - sin(t1) v).
    """
    lg = geometry.legs[leg - 1]
    return np.array(joint_point((0.0, 0.0, 0.0), lg.u, lg.v, lg.w, 1.0, np.cos(t1), np.sin(t1), np.cos(t2), np.sin(t2)))
