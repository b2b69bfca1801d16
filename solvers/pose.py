"""The platform pose (p, R): position of the platform frame's origin in the base
frame (metres) and orientation as a unit quaternion (w, x, y, z) mapping platform
coordinates to base coordinates."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import numpy as np

from .rotation import Array, matrix_to_quat, matrix_to_rpy, quat_normalize, quat_to_matrix, rpy_to_matrix


@dataclass(frozen=True, eq=False)
class Pose:
    """Platform pose.

    position: (3,) metres, base frame.  quaternion: (4,) unit, (w, x, y, z),
    normalised to w >= 0 on construction.  The rotation matrix is cached.
    """

    position: Array
    quaternion: Array
    _R: Array = field(init=False, repr=False, compare=False)

    def __init__(self, position: Sequence[float] | Array, quaternion: Sequence[float] | Array = (1.0, 0.0, 0.0, 0.0)):
        p = np.array(position, dtype=float).reshape(3)
        q = quat_normalize(np.array(quaternion, dtype=float).reshape(4))
        object.__setattr__(self, "position", p)
        object.__setattr__(self, "quaternion", q)
        object.__setattr__(self, "_R", quat_to_matrix(q))

    @classmethod
    def _deferred(cls, build: Callable[[], dict[str, Array]], known: dict[str, Array] | None = None) -> "Pose":
        """A pose with the arrays in `known` (by name) set and the others made by ``build()`` on first use.

        build returns the missing ones of position, quaternion and ``_R``
        (the rotation matrix) by name.  For the solver: runner-up candidates
        are rarely looked at, and the chosen pose's rotation matrix is not
        read in a four_angles tick; small numpy arrays are a measurable part
        of a solve.
        """
        pose = object.__new__(cls)
        d = pose.__dict__
        if known:
            d.update(known)
        d["_build"] = build
        return pose

    def __getattr__(self, name: str) -> Any:
        # Reached only for attributes not set yet, i.e. a _deferred pose's arrays before first use.
        d = self.__dict__
        if name in ("position", "quaternion", "_R"):
            build = d.get("_build")
            if build is not None:
                d.update(build())  # pure: a racing thread sets the same arrays
                d.pop("_build", None)
            if name in d:  # also when another thread has just materialised it
                return d[name]
        raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")

    @property
    def rotation(self) -> Array:
        """Rotation matrix R (3, 3): platform coordinates -> base coordinates."""
        return self._R

    @classmethod
    def from_matrix(cls, position: Sequence[float] | Array, rotation: Array) -> "Pose":
        return cls(position, matrix_to_quat(np.asarray(rotation, dtype=float)))

    @classmethod
    def from_rpy(cls, position: Sequence[float] | Array, roll: float, pitch: float, yaw: float) -> "Pose":
        """Roll-pitch-yaw in radians, R = Rz(yaw) Ry(pitch) Rx(roll)."""
        return cls.from_matrix(position, rpy_to_matrix(roll, pitch, yaw))

    def rpy(self) -> tuple[float, float, float]:
        """(roll, pitch, yaw) in radians, R = Rz(yaw) Ry(pitch) Rx(roll)."""
        return matrix_to_rpy(self._R)

    def transform(self, points: Array) -> Array:
        """Platform-frame points (..., 3) to base-frame points."""
        return np.asarray(points) @ self._R.T + self.position

    def distance(self, other: "Pose") -> tuple[float, float]:
        """(position error in metres, rotation angle between the two in radians)."""
        dp = float(np.linalg.norm(self.position - other.position))
        rel = self._R.T @ other._R
        skew = np.array([rel[2, 1] - rel[1, 2], rel[0, 2] - rel[2, 0], rel[1, 0] - rel[0, 1]])
        ang = float(np.arctan2(np.linalg.norm(skew), np.trace(rel) - 1.0))
        return dp, ang

    def to_dict(self) -> dict[str, Any]:
        return {"position": self.position.tolist(), "quaternion": self.quaternion.tolist()}  # Python floats, one call each

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "Pose":
        return cls(d["position"], d["quaternion"])

    def __repr__(self) -> str:
        p = ", ".join(f"{x:.9g}" for x in self.position)
        q = ", ".join(f"{x:.9g}" for x in self.quaternion)
        return f"Pose(position=[{p}], quaternion=[{q}])"
