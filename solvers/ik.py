"""Inverse kinematics: pose -> every sensor reading (closed form, exact).

For leg i: d = p + R b_i - a_i, rho_i = |d|, n = d / rho_i,
t2 = asin(n . u_i), t1 = atan2(-n . v_i, n . w_i)   (README "Conventions").
"""

from __future__ import annotations

import numpy as np

from .geometry import Geometry
from .measurement import Measurement
from .pose import Pose
from .rotation import Array, quat_to_matrix


def leg_vectors(geometry: Geometry, pose: Pose) -> Array:
    """d_i = p + R b_i - a_i for the six actuated legs, (6, 3), metres, base frame."""
    return pose.position + geometry.B @ pose.rotation.T - geometry.A


def inverse_kinematics(geometry: Geometry, pose: Pose) -> Measurement:
    """Every reading the machine could give at `pose`.

    Returns lengths of legs 1..6 (m), both encoder angles (t1, t2) of every leg
    (rad; the caller drops the ones not fitted, e.g. with
    ``Measurement.with_angles(geometry.encoders)``) and passive-leg lengths (m).
    """
    d = leg_vectors(geometry, pose)
    rho = np.linalg.norm(d, axis=1)
    n = d / rho[:, None]
    nu = np.einsum("ij,ij->i", n, geometry.U)
    nv = np.einsum("ij,ij->i", n, geometry.V)
    nw = np.einsum("ij,ij->i", n, geometry.W)
    t2 = np.arcsin(np.clip(nu, -1.0, 1.0))
    t1 = np.arctan2(-nv, nw)
    passive: tuple[float, ...] = ()
    if len(geometry.passive_legs):
        dp = pose.position + geometry.B_passive @ pose.rotation.T - geometry.A_passive
        passive = tuple(float(x) for x in np.linalg.norm(dp, axis=1))
    return Measurement(
        tuple(float(x) for x in rho),
        {i + 1: (float(t1[i]), float(t2[i])) for i in range(6)},
        passive,
    )


def inverse_kinematics_batch(geometry: Geometry, positions: Array, quaternions: Array) -> dict[str, Array]:
    """Vectorised IK over N poses.

    positions (N, 3) m, quaternions (N, 4) (w, x, y, z).  Returns a dict with
    ``lengths`` (N, 6) m, ``t1`` and ``t2`` (N, 6) rad, ``passive`` (N, k) m.
    """
    R = quat_to_matrix(np.asarray(quaternions, dtype=float))
    p = np.asarray(positions, dtype=float)
    d = p[:, None, :] + np.einsum("nij,lj->nli", R, geometry.B) - geometry.A[None]
    rho = np.linalg.norm(d, axis=2)
    n = d / rho[..., None]
    nu = np.einsum("nlj,lj->nl", n, geometry.U)
    nv = np.einsum("nlj,lj->nl", n, geometry.V)
    nw = np.einsum("nlj,lj->nl", n, geometry.W)
    out = {"lengths": rho, "t1": np.arctan2(-nv, nw), "t2": np.arcsin(np.clip(nu, -1.0, 1.0))}
    if len(geometry.passive_legs):
        dp = p[:, None, :] + np.einsum("nij,lj->nli", R, geometry.B_passive) - geometry.A_passive[None]
        out["passive"] = np.linalg.norm(dp, axis=2)
    else:
        out["passive"] = np.zeros((p.shape[0], 0))
    return out


def leg_direction(geometry: Geometry, leg: int, t1: float, t2: float) -> Array:
    """Unit direction n of leg `leg` (1..6) from its encoder angles, base frame.

    n = sin(t2) u + cos(t2) (cos(t1) w - sin(t1) v).
    """
    lg = geometry.legs[leg - 1]
    return np.sin(t2) * lg.u + np.cos(t2) * (np.cos(t1) * lg.w - np.sin(t1) * lg.v)
