"""One coherent set of sensor readings (one sampling instant)."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

from .errors import MeasurementError

AnglePair = tuple[float, float | None]


@dataclass(frozen=True)
class Measurement:
    """Sensor readings of one instant.

    lengths: the six actuated leg lengths rho_1..rho_6 in metres (joint centre to
        joint centre, i.e. calibrated offset + stroke).
    angles: leg number (1..6) -> (t1, t2) universal-joint encoder angles in
        radians (conventions in README); t2 is None when only t1 is fitted.
        Legs without encoders are absent.
    passive: passive-leg lengths (legs 7, 8, 9 in geometry order), metres.
    """

    lengths: tuple[float, ...]
    angles: Mapping[int, AnglePair] = field(default_factory=dict)
    passive: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        lengths = tuple(float(x) for x in self.lengths)
        if len(lengths) != 6:
            raise MeasurementError(f"lengths: expected 6 leg lengths, got {len(lengths)}")
        angles: dict[int, AnglePair] = {}
        for k, pair in dict(self.angles).items():
            leg = int(k)
            if not 1 <= leg <= 6:
                raise MeasurementError(f"angles: leg number must be 1..6, got {k!r}")
            if pair is None:
                continue
            if isinstance(pair, (int, float)):
                pair = (float(pair), None)
            if len(pair) == 1:
                pair = (pair[0], None)
            t1, t2 = pair[0], pair[1]
            if t1 is None:
                raise MeasurementError(f"angles: leg {leg}: t1 missing (t2 alone is not a fitted set)")
            angles[leg] = (float(t1), None if t2 is None else float(t2))
        passive = tuple(float(x) for x in self.passive)
        for name, vals in (("lengths", lengths), ("passive", passive)):
            for i, x in enumerate(vals):
                if not math.isfinite(x) or x <= 0.0:
                    raise MeasurementError(f"{name}[{i}]: must be a finite positive length in metres, got {x!r}")
        for leg, (t1, t2) in angles.items():
            for angle in (t1, t2):
                if angle is not None and not math.isfinite(angle):
                    raise MeasurementError(f"angles: leg {leg}: non-finite angle {angle!r}")
        object.__setattr__(self, "lengths", lengths)
        object.__setattr__(self, "angles", dict(sorted(angles.items())))
        object.__setattr__(self, "passive", passive)

    @classmethod
    def _fast(cls, lengths: tuple[float, ...], angles: dict[int, AnglePair], passive: tuple[float, ...]) -> "Measurement":
        """Measurement(lengths, angles, passive) for readings that are already floats, with
        `angles` keyed by leg numbers 1..6 in increasing order (the daemon's decoded sets):
        the checks of ``__post_init__`` without its copies.  Anything else (a check fails, an
        int, a leg out of order) goes through the full constructor: the same result, the same
        errors."""
        isf = math.isfinite
        last = 0
        ok = type(lengths) is tuple and type(passive) is tuple and type(angles) is dict and len(lengths) == 6
        if ok:
            for x in lengths:
                if type(x) is not float or not (x > 0.0 and isf(x)):
                    ok = False
                    break
        if ok:
            for x in passive:
                if type(x) is not float or not (x > 0.0 and isf(x)):
                    ok = False
                    break
        if ok:
            for leg, (t1, t2) in angles.items():
                if type(leg) is not int or not last < leg <= 6 or type(t1) is not float or not isf(t1) or not (t2 is None or (type(t2) is float and isf(t2))):
                    ok = False
                    break
                last = leg
        if not ok:
            return cls(lengths, angles, passive)
        m = object.__new__(cls)
        m.__dict__.update(lengths=lengths, angles=angles, passive=passive)
        return m

    def with_angles(self, legs: Mapping[int, str | Sequence[str]]) -> "Measurement":
        """A copy that keeps only the encoders named per leg ("t1", "t2")."""
        out: dict[int, AnglePair] = {}
        for leg, which in legs.items():
            if leg not in self.angles:
                continue
            t1, t2 = self.angles[leg]
            which_s = {which} if isinstance(which, str) else set(which)
            if "t1" in which_s:
                out[leg] = (t1, t2 if "t2" in which_s else None)
        return Measurement(self.lengths, out, self.passive)

    def to_dict(self) -> dict[str, Any]:
        return {
            "lengths": list(self.lengths),
            "angles": {str(k): [t1, t2] for k, (t1, t2) in self.angles.items()},
            "passive": list(self.passive),
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "Measurement":
        """From the JSON shape ``{"lengths": [...], "angles": {"1": [t1, t2]}, "passive": [...]}``."""
        if "lengths" not in d:
            raise MeasurementError("measurement: key 'lengths' missing")
        unknown = set(d) - {"lengths", "angles", "passive"}
        if unknown:
            raise MeasurementError(f"measurement: unknown key(s) {sorted(unknown)}")
        angles = {int(k): (tuple(v) if isinstance(v, (list, tuple)) else (v, None)) for k, v in (d.get("angles") or {}).items()}
        return cls(tuple(d["lengths"]), angles, tuple(d.get("passive") or ()))  # type: ignore[arg-type]

    @classmethod
    def from_json(cls, text: str) -> "Measurement":
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise MeasurementError(f"measurement: not valid JSON: {exc}") from exc
        if not isinstance(data, dict):
            raise MeasurementError("measurement: expected a JSON object")
        return cls.from_dict(data)
