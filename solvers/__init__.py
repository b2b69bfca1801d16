"""hexapose.solvers: pure functions of (geometry, measurement) -> pose.

No I/O here except :meth:`Geometry.load`.  Conventions: docs/conventions.md.

The names below load on first use (PEP 562), so that a light command that only
needs the error tree (``hexapose status``) does not import numpy.
"""

from __future__ import annotations

import importlib

TYPE_CHECKING = False  # typing.TYPE_CHECKING without importing typing: `hexapose status` is kept light
if TYPE_CHECKING:
    from typing import Any

    from .errors import ConfigError, GeometryError, HexaposeError, MeasurementError
    from .geometry import Geometry, Leg, PassiveLeg, SensorModel, Workspace, example_names, example_path
    from .ik import inverse_kinematics, inverse_kinematics_batch, leg_direction
    from .measurement import Measurement
    from .pose import Pose
    from .solution import Solution, Status
    from .codes import METHOD_CHOICES, METHOD_CODES, METHOD_SPECS, METHODS, STATUS_CODES, WORST_CODES, MethodSpec, Reason
    from .solving import solve
    from .batch import BatchSolution, solve_batch

#: Exported name -> the module that defines it.
_EXPORTS: dict[str, str] = {
    "ConfigError": ".errors",
    "GeometryError": ".errors",
    "HexaposeError": ".errors",
    "MeasurementError": ".errors",
    "Geometry": ".geometry",
    "Leg": ".geometry",
    "PassiveLeg": ".geometry",
    "SensorModel": ".geometry",
    "Workspace": ".geometry",
    "example_names": ".geometry",
    "example_path": ".geometry",
    "inverse_kinematics": ".ik",
    "inverse_kinematics_batch": ".ik",
    "leg_direction": ".ik",
    "Measurement": ".measurement",
    "Pose": ".pose",
    "Solution": ".solution",
    "Status": ".solution",
    "METHOD_CHOICES": ".codes",
    "METHOD_CODES": ".codes",
    "METHOD_SPECS": ".codes",
    "METHODS": ".codes",
    "STATUS_CODES": ".codes",
    "WORST_CODES": ".codes",
    "MethodSpec": ".codes",
    "Reason": ".codes",
    "solve": ".solving",
    "BatchSolution": ".batch",
    "solve_batch": ".batch",
}


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(module, __name__), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))


__all__ = [
    "ConfigError",
    "Geometry",
    "GeometryError",
    "HexaposeError",
    "Leg",
    "Measurement",
    "MeasurementError",
    "PassiveLeg",
    "Pose",
    "SensorModel",
    "Solution",
    "Status",
    "Workspace",
    "example_names",
    "example_path",
    "inverse_kinematics",
    "inverse_kinematics_batch",
    "leg_direction",
    "METHODS",
    "METHOD_CHOICES",
    "METHOD_CODES",
    "METHOD_SPECS",
    "MethodSpec",
    "Reason",
    "STATUS_CODES",
    "WORST_CODES",
    "solve",
    "solve_batch",
    "BatchSolution",
]
