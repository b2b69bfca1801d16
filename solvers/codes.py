"""The registries of the solvers: status codes, methods, worst-sensor codes, reasons.

Everything that names a solver outcome or a solver method on the wire, in a
log, in a configuration file or on the command line reads these tables:
the DBC generator (``dbc/generate.py``) and the codec build their value
tables from them, the daemon's configuration, the CLI and the replay take
their lists of methods from :data:`METHODS`, and the solvers dispatch through
:data:`METHOD_SPECS`.

A method is registered once, in :data:`METHOD_SPECS`, with its wire code, the
sensors it needs and where its two closed forms live (one measurement set:
``single``; N sets as numpy columns: ``many``).  The closed forms are named
as (module, function) inside :mod:`hexapose.solvers` and imported on first
use, as python-can's ``BACKENDS`` table names its interfaces: this module
imports only the sensor names (:mod:`.sensors`), so every layer can read it
without loading the solvers.
"""

from __future__ import annotations

import enum
import importlib
from dataclasses import dataclass, field
from typing import Any, Callable

from .sensors import KINDS, LEGS, WORST_BASE, name

# --------------------------------------------------------------------------- statuses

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


class Reason(enum.Enum):
    """Why a method cannot give a pose from a measurement (before any closed form runs).

    The status follows from the reason (:attr:`status`), never from the
    wording of a message.
    """

    MISSING = "missing"  # a sensor the method needs is absent -> no_solution
    OUT_OF_RANGE = "out_of_range"  # a reading outside its configured range -> no_solution
    SINGULAR = "singular"  # the reading is valid but the joint is singular (|t2| ~ 90 deg) -> degenerate

    @property
    def status(self) -> str:
        """The status name (a :data:`STATUS_CODES` key) this reason gives."""
        return "degenerate" if self is Reason.SINGULAR else "no_solution"


# --------------------------------------------------------------------------- methods


@dataclass(frozen=True)
class MethodSpec:
    """One solver method.

    name: what configs, the CLI, logs and the DBC call it.  code: its wire
    code (DBC ``Method`` signal, logs, batch results; 0 = none).  legs: the
    instrumented legs it takes, as the encoders each needs ("t1t2" = both,
    "t1" = t1 only suffices); () = none.  passive: passive lengths it needs.
    summary: one line for help texts and docs.  single / many: (module,
    function) of its closed form for one set (``f(C, o, legs0) ->
    methods.ClosedForm``) and for N sets (``f(C, geometry, layout, L, t1, t2,
    P, legs0) -> batch._CF``); None for the iterative lengths_only.
    """

    name: str
    code: int
    legs: tuple[str, ...]
    passive: int
    summary: str
    single: tuple[str, str] | None = None
    many: tuple[str, str] | None = None
    _fns: dict[str, Callable[..., Any]] = field(default_factory=dict, repr=False, compare=False)

    def closed_form(self, kind: str) -> Callable[..., Any]:
        """The closed form for one set (kind "single") or for many ("many"), imported on first use."""
        fn = self._fns.get(kind)
        if fn is None:
            where = self.single if kind == "single" else self.many
            if where is None:
                raise ValueError(f"{self.name} has no closed form")
            fn = getattr(importlib.import_module(f"{__package__}.{where[0]}"), where[1])
            self._fns[kind] = fn
        return fn


#: Every method, in the order "auto" prefers them (the first whose sensors are present wins).
METHOD_SPECS: dict[str, MethodSpec] = {
    s.name: s
    for s in (
        MethodSpec("six_angles", 1, ("t1t2", "t1t2", "t1t2"), 0, "both encoders on 3 legs: three joint points fix the pose",
                   ("methods", "six_angles"), ("batch", "_cf_six")),
        MethodSpec("four_angles", 2, ("t1t2", "t1t2"), 0, "both encoders on 2 legs: a rotation about B_iB_j, two roots (Prop. 1)",
                   ("methods", "four_angles"), ("batch", "_cf_four")),
        MethodSpec("three_angles", 3, ("t1t2", "t1"), 0, "both encoders on one leg, t1 on another: up to two candidates (Prop. 2)",
                   ("methods", "three_angles"), ("batch", "_cf_three")),
        MethodSpec("passive_legs", 4, (), 3, "three passive legs on a planar machine: one 9x9 linear solve (Prop. 3)",
                   ("methods", "passive_legs"), ("batch", "_cf_passive")),
        MethodSpec("lengths_only", 5, (), 0, "Newton-Raphson on the six lengths from a warm start (the classic baseline)"),
    )
}  # fmt: skip

#: Method names, "auto" excluded (the solver methods proper).
METHODS: tuple[str, ...] = tuple(METHOD_SPECS)

#: What a configuration or the CLI may ask for: "auto" (choose from the sensors present) or a method.
METHOD_CHOICES: tuple[str, ...] = ("auto", *METHODS)

#: Integer codes of the solver methods (DBC value tables, logs, batch results); 0 = none.
METHOD_CODES: dict[str, int] = {s.name: s.code for s in METHOD_SPECS.values()}


def method_spec(name: str) -> MethodSpec:
    """The spec of method `name`; ValueError naming the choices for an unknown one."""
    try:
        return METHOD_SPECS[name]
    except KeyError:
        raise ValueError(f"unknown method {name!r} (choose from {', '.join(METHOD_CHOICES)})") from None


def check_method(name: str) -> str:
    """`name` if it is "auto" or a method, else ValueError naming the choices."""
    if name != "auto":
        method_spec(name)
    return name


# --------------------------------------------------------------------------- worst-sensor codes


def _worst_codes() -> dict[str, int]:
    # per kind and leg, from the sensor model's table: L1..L9 = 1..9, t1_i = 10 + i, t2_i = 20 + i, 0 = none
    out = {"none": 0}
    out.update({name(kind, leg): WORST_BASE[kind] + leg for kind in KINDS for leg in LEGS[kind]})
    return out


#: Wire code of the measurement named in ``Solution.worst`` (DBC ``Worst`` signal); "none" = 0.
WORST_CODES: dict[str, int] = _worst_codes()

__all__ = [
    "METHODS", "METHOD_CHOICES", "METHOD_CODES", "METHOD_SPECS", "MethodSpec", "Reason", "STATUS_CODES",
    "WORST_CODES", "check_method", "method_spec",
]  # fmt: skip
