"""The one result record every solver returns."""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field
from typing import Any, Mapping

from .pose import Pose


#: Integer codes of a tick's status, shared by the DBC value tables, the logs
#: and the daemon.  0..4 are Solution statuses; stale and no_data are the
#: daemon's own (no fresh coherent sample set).  Keys are plain strings; a
#: Status member looks them up as well (it hashes and compares as its value).
STATUS_CODES: dict[str, int] = {
    "unique": 0,
    "ambiguous": 1,
    "degenerate": 2,
    "inconsistent": 3,
    "no_solution": 4,
    "stale": 5,
    "no_data": 6,
}

#: Integer codes of the solver methods (DBC value tables, logs, batch results).
METHOD_CODES: dict[str, int] = {
    "six_angles": 1,
    "four_angles": 2,
    "three_angles": 3,
    "passive_legs": 4,
    "lengths_only": 5,
}


class Status(str, enum.Enum):
    """Outcome of a solve.  Only UNIQUE (or AMBIGUOUS resolved by continuity,
    flagged) may ever be published as a valid pose."""

    UNIQUE = "unique"
    AMBIGUOUS = "ambiguous"
    DEGENERATE = "degenerate"
    INCONSISTENT = "inconsistent"
    NO_SOLUTION = "no_solution"

    def __str__(self) -> str:  # JSON/CLI friendly
        return self.value


@dataclass(frozen=True, eq=False)
class Solution:
    """Result of :func:`hexapose.solvers.solve`.

    pose: the chosen pose, or None (degenerate / no_solution).
    status: see :class:`Status`.
    method: the method that ran (after "auto" resolution).
    candidates: every pose that fits the measurements the method used
        (best first); with two candidates and status AMBIGUOUS, both fit.
    residuals: measured minus predicted at `pose`: after refinement for every
        measurement present, without it for every measurement the closed form
        did not use (keys "L1".."L6" leg lengths in m, "L7".."L9"
        passive lengths in m, "t1_i" / "t2_i" encoder angles of leg i in rad).
    cost: weighted sum of squared residuals / number of residuals (1 ~ at the noise).
    condition: condition figure of the step that fixes the pose (larger = worse;
        inf when degenerate).
    iterations: Gauss-Newton / Newton iterations run (0 for a pure closed form).
    refined: whether the weighted refinement ran and was kept.
    worst: name of the measurement that disagrees most (set when INCONSISTENT).
    message: human-readable reason for any status other than UNIQUE.
    """

    pose: Pose | None
    status: Status
    method: str
    candidates: tuple[Pose, ...] = ()
    residuals: Mapping[str, float] = field(default_factory=dict)
    cost: float = math.nan
    condition: float = math.nan
    iterations: int = 0
    refined: bool = False
    worst: str | None = None
    message: str = ""

    @classmethod
    def _fast(cls, pose: Pose | None, status: Status, method: str, candidates: tuple[Pose, ...], residuals: Mapping[str, float], cost: float, condition: float, iterations: int, refined: bool, worst: str | None, message: str) -> "Solution":
        """Solution(every field, in order) without the frozen dataclass's per-field setattr (solver hot path)."""
        s = object.__new__(cls)
        s.__dict__.update(pose=pose, status=status, method=method, candidates=candidates, residuals=residuals, cost=cost, condition=condition, iterations=iterations, refined=refined, worst=worst, message=message)
        return s

    @property
    def valid(self) -> bool:
        """True when the pose may be used (status UNIQUE)."""
        return self.status is Status.UNIQUE and self.pose is not None

    def to_dict(self) -> dict[str, Any]:
        def num(x: float) -> float | None:
            return None if not math.isfinite(x) else float(x)

        return {
            "status": self.status.value,
            "method": self.method,
            "pose": self.pose.to_dict() if self.pose is not None else None,
            "candidates": [c.to_dict() for c in self.candidates],
            "residuals": {k: float(v) for k, v in self.residuals.items()},
            "cost": num(self.cost),
            "condition": num(self.condition),
            "iterations": self.iterations,
            "refined": self.refined,
            "worst": self.worst,
            "message": self.message,
        }
