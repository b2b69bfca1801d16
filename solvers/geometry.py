"""Machine geometry: joint centres, universal-joint axes, limits and sensor model.

A geometry is loaded once from a TOML file and validated; every error names the
file, the leg and the key.  Coordinates: base joint centres a_i in the base
frame, platform joint centres b_i in the platform frame, metres.  u_i is the
first U-joint axis (fixed in the base), v_i the second axis at encoder zero,
w_i = u_i x v_i.  See README "Conventions".
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from .errors import GeometryError
from .rotation import Array

UNIT_TOL = 1e-6
"""Tolerance on |u| = 1, |v| = 1 and u.v = 0 in geometry files."""

ENCODER_NAMES = ("t1", "t2")

_TOP_KEYS = {"name", "description", "leg", "passive_leg", "sensors", "workspace", "home"}
_LEG_KEYS = {"base", "platform", "u", "v", "encoders", "min_length", "max_length", "t1_range", "t2_range", "length_offset", "t1_offset", "t2_offset"}
_PASSIVE_KEYS = {"base", "platform", "min_length", "max_length", "length_offset"}
_SENSOR_KEYS = {"length_sigma", "passive_sigma", "encoder_bits", "encoder_sigma", "length_resolution"}
_WORKSPACE_KEYS = {"position", "orientation"}
_HOME_KEYS = {"position", "quaternion"}


@dataclass(frozen=True, eq=False)
class Leg:
    """Actuated leg i (1..6).  Vectors in metres / unit; angles in radians.

    Sensor offsets (see :mod:`.sensors`): the length sensor reads
    rho - length_offset (m), encoder t1 reads t1 - t1_offset and t2 reads
    t2 - t2_offset (rad), t1, t2 the geometric angles.  min_length,
    max_length, t1_range, t2_range bound the geometric values.
    """

    number: int
    base: Array
    platform: Array
    u: Array
    v: Array
    w: Array
    encoders: tuple[str, ...]
    min_length: float
    max_length: float
    t1_range: tuple[float, float]
    t2_range: tuple[float, float]
    length_offset: float = 0.0
    t1_offset: float = 0.0
    t2_offset: float = 0.0


@dataclass(frozen=True, eq=False)
class PassiveLeg:
    """Passive leg k (7..): a measured length between base point and platform point.

    Its sensor reads rho - length_offset (m).
    """

    number: int
    base: Array
    platform: Array
    min_length: float
    max_length: float
    length_offset: float = 0.0


@dataclass(frozen=True)
class SensorModel:
    """Sensor noise of the machine (1-sigma).

    length_sigma, passive_sigma: metres.  encoder_bits: resolution of one
    encoder over a full turn.  encoder_sigma: radians; by default the
    quantisation noise of `encoder_bits`, 2 pi / 2^bits / sqrt(12).
    length_resolution: metres per count of the length sensor (0 = continuous).
    """

    length_sigma: float = 1e-6
    passive_sigma: float = 1e-6
    encoder_bits: int = 17
    encoder_sigma: float = 2 * math.pi / 2**17 / math.sqrt(12)
    length_resolution: float = 0.0


@dataclass(frozen=True)
class Workspace:
    """Box around the home pose used by simulators and studies.

    position: half-widths (m) along base x, y, z; orientation: half-widths (rad)
    of roll, pitch, yaw.
    """

    position: tuple[float, float, float] = (0.1, 0.1, 0.1)
    orientation: tuple[float, float, float] = (math.radians(15),) * 3


@dataclass(frozen=True, eq=False)
class Geometry:
    """A validated machine description.  Build with :meth:`load` or :meth:`from_dict`."""

    name: str
    legs: tuple[Leg, ...]
    passive_legs: tuple[PassiveLeg, ...] = ()
    sensors: SensorModel = field(default_factory=SensorModel)
    workspace: Workspace = field(default_factory=Workspace)
    home_position: Array = field(default_factory=lambda: np.zeros(3))
    home_quaternion: Array = field(default_factory=lambda: np.array([1.0, 0.0, 0.0, 0.0]))
    source: str = "<dict>"
    description: str = ""

    # Stacked arrays for vectorised code, derived once.
    A: Array = field(init=False, repr=False)
    B: Array = field(init=False, repr=False)
    U: Array = field(init=False, repr=False)
    V: Array = field(init=False, repr=False)
    W: Array = field(init=False, repr=False)
    A_passive: Array = field(init=False, repr=False)
    B_passive: Array = field(init=False, repr=False)
    length_offsets: Array = field(init=False, repr=False)
    """(6,) m, actuated legs' length_offset."""
    encoder_offsets: Array = field(init=False, repr=False)
    """(6, 2) rad, t1_offset and t2_offset per leg."""
    passive_offsets: Array = field(init=False, repr=False)
    """(k,) m, passive legs' length_offset."""
    has_offsets: bool = field(init=False, repr=False)
    """Whether any sensor offset is non-zero (readings then differ from geometric values)."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "A", np.array([leg.base for leg in self.legs]))
        object.__setattr__(self, "B", np.array([leg.platform for leg in self.legs]))
        object.__setattr__(self, "U", np.array([leg.u for leg in self.legs]))
        object.__setattr__(self, "V", np.array([leg.v for leg in self.legs]))
        object.__setattr__(self, "W", np.array([leg.w for leg in self.legs]))
        object.__setattr__(self, "A_passive", np.array([p.base for p in self.passive_legs]).reshape(-1, 3))
        object.__setattr__(self, "B_passive", np.array([p.platform for p in self.passive_legs]).reshape(-1, 3))
        object.__setattr__(self, "length_offsets", np.array([leg.length_offset for leg in self.legs], dtype=float))
        object.__setattr__(self, "encoder_offsets", np.array([(leg.t1_offset, leg.t2_offset) for leg in self.legs], dtype=float).reshape(-1, 2))
        object.__setattr__(self, "passive_offsets", np.array([p.length_offset for p in self.passive_legs], dtype=float))
        has = bool(np.any(self.length_offsets != 0) or np.any(self.encoder_offsets != 0) or np.any(self.passive_offsets != 0))
        object.__setattr__(self, "has_offsets", has)

    @property
    def encoders(self) -> dict[int, tuple[str, ...]]:
        """Fitted encoders per leg number, e.g. {1: ("t1", "t2"), 2: ("t1",)}."""
        return {leg.number: leg.encoders for leg in self.legs if leg.encoders}

    @classmethod
    def load(cls, path: str | Path) -> "Geometry":
        """Load and validate a geometry TOML file.  Raises GeometryError naming file, leg and key."""
        path = Path(path)
        try:
            with path.open("rb") as fh:
                data = tomllib.load(fh)
        except FileNotFoundError as exc:
            raise GeometryError("geometry file not found", file=path) from exc
        except OSError as exc:  # a directory, no permission, ...
            raise GeometryError(f"cannot read: {exc.strerror or exc}", file=path) from exc
        except UnicodeDecodeError as exc:
            raise GeometryError(f"not UTF-8 text (byte {exc.start}); a binary file?", file=path) from exc
        except tomllib.TOMLDecodeError as exc:
            raise GeometryError(f"not valid TOML: {exc}", file=path) from exc
        return cls.from_dict(data, source=str(path))

    @classmethod
    def example(cls, name: str) -> "Geometry":
        """One of the shipped example geometries by stem, e.g. ``"general-6-6"``."""
        res = resources.files("hexapose.solvers.geometries") / f"{name}.toml"
        if not res.is_file():
            raise GeometryError(f"no shipped example geometry named {name!r} (have: {', '.join(example_names())})")
        with resources.as_file(res) as p:
            return cls.load(p)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], source: str = "<dict>") -> "Geometry":
        return _parse(data, source)

    def to_dict(self) -> dict[str, Any]:
        """The TOML-shaped dict of this geometry (round-trips through from_dict)."""
        d: dict[str, Any] = {"name": self.name}
        if self.description:
            d["description"] = self.description
        d["leg"] = []
        for leg in self.legs:
            t: dict[str, Any] = {
                "base": leg.base.tolist(),
                "platform": leg.platform.tolist(),
                "u": leg.u.tolist(),
                "v": leg.v.tolist(),
                "encoders": list(leg.encoders),
                "min_length": leg.min_length,
                "max_length": leg.max_length,
                "t1_range": list(leg.t1_range),
                "t2_range": list(leg.t2_range),
            }
            # offsets only when set: the shipped (uncalibrated) files stay as they are
            for key in ("length_offset", "t1_offset", "t2_offset"):
                if getattr(leg, key) != 0.0:
                    t[key] = float(getattr(leg, key))
            d["leg"].append(t)
        if self.passive_legs:
            d["passive_leg"] = []
            for p in self.passive_legs:
                tp: dict[str, Any] = {"base": p.base.tolist(), "platform": p.platform.tolist(), "min_length": p.min_length, "max_length": p.max_length}
                if p.length_offset != 0.0:
                    tp["length_offset"] = float(p.length_offset)
                d["passive_leg"].append(tp)
        s = self.sensors
        d["sensors"] = {
            "length_sigma": s.length_sigma,
            "passive_sigma": s.passive_sigma,
            "encoder_bits": s.encoder_bits,
            "encoder_sigma": s.encoder_sigma,
            "length_resolution": s.length_resolution,
        }
        d["workspace"] = {"position": list(self.workspace.position), "orientation": list(self.workspace.orientation)}
        d["home"] = {"position": self.home_position.tolist(), "quaternion": self.home_quaternion.tolist()}
        return d


def example_names() -> list[str]:
    """Stems of the shipped example geometry files."""
    root = resources.files("hexapose.solvers.geometries")
    return sorted(p.name[:-5] for p in root.iterdir() if p.name.endswith(".toml"))


def example_path(name: str) -> Path:
    """Filesystem path of a shipped example geometry (installed package data)."""
    res = resources.files("hexapose.solvers.geometries") / f"{name}.toml"
    return Path(str(res))


# --------------------------------------------------------------------------- parsing


def _vec(value: Any, source: str, key: str, *, unit: bool = False) -> Array:
    if not isinstance(value, (list, tuple)) or len(value) != 3:
        raise GeometryError(f"expected a list of 3 numbers, got {value!r}", file=source, key=key)
    try:
        arr = np.array([float(x) for x in value])
    except (TypeError, ValueError) as exc:
        raise GeometryError(f"expected numbers, got {value!r}", file=source, key=key) from exc
    if not np.all(np.isfinite(arr)):
        raise GeometryError(f"non-finite value in {value!r}", file=source, key=key)
    if unit and abs(np.linalg.norm(arr) - 1.0) > UNIT_TOL:
        raise GeometryError(f"axis must be a unit vector (|{key}| = {np.linalg.norm(arr):.9g})", file=source, key=key)
    return arr


def _num(value: Any, source: str, key: str, *, positive: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise GeometryError(f"expected a number, got {value!r}", file=source, key=key)
    x = float(value)
    if not math.isfinite(x) or (positive and x <= 0):
        raise GeometryError(f"expected a finite{' positive' if positive else ''} number, got {value!r}", file=source, key=key)
    return x


def _range(value: Any, source: str, key: str) -> tuple[float, float]:
    if not isinstance(value, (list, tuple)) or len(value) != 2:
        raise GeometryError(f"expected [min, max], got {value!r}", file=source, key=key)
    lo, hi = _num(value[0], source, key), _num(value[1], source, key)
    if lo >= hi:
        raise GeometryError(f"min must be below max, got {value!r}", file=source, key=key)
    return lo, hi


def _table(data: Mapping[str, Any], key: str, allowed: set[str], source: str) -> Mapping[str, Any]:
    """The optional top-level table `key` of a geometry file ({} when absent), its keys checked."""
    raw = data.get(key, {})
    if not isinstance(raw, Mapping):
        raise GeometryError("expected a table", file=source, key=key)
    _check_keys(raw, allowed, source, f"{key}.")
    return raw


def _check_keys(table: Mapping[str, Any], allowed: set[str], source: str, where: str) -> None:
    unknown = sorted(set(table) - allowed)
    if unknown:
        raise GeometryError(f"unknown key(s) {unknown} (allowed: {sorted(allowed)})", file=source, key=f"{where}{unknown[0]}")


def _parse(data: Mapping[str, Any], source: str) -> Geometry:
    if not isinstance(data, Mapping):
        raise GeometryError("expected a table at top level", file=source)
    _check_keys(data, _TOP_KEYS, source, "")
    name = data.get("name")
    if not isinstance(name, str) or not name:
        raise GeometryError("missing or empty machine name", file=source, key="name")
    raw_legs = data.get("leg")
    if not isinstance(raw_legs, list):
        raise GeometryError("missing [[leg]] tables (exactly six are needed)", file=source, key="leg")
    if len(raw_legs) != 6:
        raise GeometryError(f"exactly six [[leg]] tables are needed, found {len(raw_legs)}", file=source, key="leg")

    legs: list[Leg] = []
    for i, raw in enumerate(raw_legs, start=1):
        where = f"leg[{i}]."
        if not isinstance(raw, Mapping):
            raise GeometryError("expected a table", file=source, key=f"leg[{i}]")
        _check_keys(raw, _LEG_KEYS, source, where)
        for req in ("base", "platform", "u", "v"):
            if req not in raw:
                raise GeometryError(f"leg {i}: missing key", file=source, key=where + req)
        base = _vec(raw["base"], source, where + "base")
        plat = _vec(raw["platform"], source, where + "platform")
        u = _vec(raw["u"], source, where + "u", unit=True)
        v = _vec(raw["v"], source, where + "v", unit=True)
        if abs(float(u @ v)) > UNIT_TOL:
            raise GeometryError(f"leg {i}: v must be perpendicular to u (u.v = {float(u @ v):.3g})", file=source, key=where + "v")
        u = u / np.linalg.norm(u)
        v = v - (v @ u) * u
        v = v / np.linalg.norm(v)
        enc_raw = raw.get("encoders", [])
        if not isinstance(enc_raw, list) or any(e not in ENCODER_NAMES for e in enc_raw) or len(set(enc_raw)) != len(enc_raw):
            raise GeometryError(f"leg {i}: encoders must be a list drawn from {list(ENCODER_NAMES)}, got {enc_raw!r}", file=source, key=where + "encoders")
        if "t2" in enc_raw and "t1" not in enc_raw:
            raise GeometryError(f"leg {i}: t2 without t1 is not supported (t2 is measured about the moved axis)", file=source, key=where + "encoders")
        min_len = _num(raw.get("min_length", 1e-3), source, where + "min_length", positive=True)
        max_len = _num(raw.get("max_length", 1e3), source, where + "max_length", positive=True)
        if min_len >= max_len:
            raise GeometryError(f"leg {i}: min_length must be below max_length", file=source, key=where + "min_length")
        t1r = _range(raw.get("t1_range", [-math.pi, math.pi]), source, where + "t1_range")
        t2r = _range(raw.get("t2_range", [-math.pi / 2, math.pi / 2]), source, where + "t2_range")
        offs = [_num(raw.get(key, 0.0), source, where + key) for key in ("length_offset", "t1_offset", "t2_offset")]
        legs.append(Leg(i, base, plat, u, v, np.cross(u, v), tuple(e for e in ENCODER_NAMES if e in enc_raw), min_len, max_len, t1r, t2r, *offs))

    passive: list[PassiveLeg] = []
    raw_passive = data.get("passive_leg", [])
    if not isinstance(raw_passive, list):
        raise GeometryError("expected [[passive_leg]] tables", file=source, key="passive_leg")
    if len(raw_passive) > 3:
        raise GeometryError(f"at most three [[passive_leg]] tables are supported, found {len(raw_passive)}", file=source, key="passive_leg")
    for k, raw in enumerate(raw_passive, start=7):
        where = f"passive_leg[{k - 6}]."
        if not isinstance(raw, Mapping):
            raise GeometryError("expected a table", file=source, key=f"passive_leg[{k - 6}]")
        _check_keys(raw, _PASSIVE_KEYS, source, where)
        for req in ("base", "platform"):
            if req not in raw:
                raise GeometryError(f"passive leg {k}: missing key", file=source, key=where + req)
        min_len = _num(raw.get("min_length", 1e-3), source, where + "min_length", positive=True)
        max_len = _num(raw.get("max_length", 1e3), source, where + "max_length", positive=True)
        p_off = _num(raw.get("length_offset", 0.0), source, where + "length_offset")
        passive.append(PassiveLeg(k, _vec(raw["base"], source, where + "base"), _vec(raw["platform"], source, where + "platform"), min_len, max_len, p_off))

    # Two legs with both joints coincident are one leg counted twice: the
    # equations become dependent, so reject the file rather than solve wrongly.
    all_legs = [(leg.number, leg.base, leg.platform) for leg in legs] + [(p.number, p.base, p.platform) for p in passive]
    for x in range(len(all_legs)):
        for y in range(x + 1, len(all_legs)):
            nx, ax, bx = all_legs[x]
            ny, ay, by = all_legs[y]
            if np.linalg.norm(ax - ay) < 1e-9 and np.linalg.norm(bx - by) < 1e-9:
                raise GeometryError(f"legs {nx} and {ny} have coincident base and platform joints", file=source, key=f"leg[{ny}].base" if ny <= 6 else f"passive_leg[{ny - 6}].base")

    sensors = SensorModel()
    raw_s = _table(data, "sensors", _SENSOR_KEYS, source)
    if raw_s:
        bits = raw_s.get("encoder_bits", 17)
        if isinstance(bits, bool) or not isinstance(bits, int) or not 4 <= bits <= 32:
            raise GeometryError(f"expected an integer 4..32, got {bits!r}", file=source, key="sensors.encoder_bits")
        enc_sigma = raw_s.get("encoder_sigma", 2 * math.pi / 2**bits / math.sqrt(12))
        sensors = SensorModel(
            length_sigma=_num(raw_s.get("length_sigma", 1e-6), source, "sensors.length_sigma", positive=True),
            passive_sigma=_num(raw_s.get("passive_sigma", raw_s.get("length_sigma", 1e-6)), source, "sensors.passive_sigma", positive=True),
            encoder_bits=bits,
            encoder_sigma=_num(enc_sigma, source, "sensors.encoder_sigma", positive=True),
            length_resolution=_num(raw_s.get("length_resolution", 0.0), source, "sensors.length_resolution"),
        )

    workspace = Workspace()
    raw_w = _table(data, "workspace", _WORKSPACE_KEYS, source)
    if raw_w:
        workspace = Workspace(
            tuple(_vec(raw_w.get("position", list(workspace.position)), source, "workspace.position")),  # type: ignore[arg-type]
            tuple(_vec(raw_w.get("orientation", list(workspace.orientation)), source, "workspace.orientation")),  # type: ignore[arg-type]
        )

    raw_h = _table(data, "home", _HOME_KEYS, source)
    home_p = _vec(raw_h.get("position", [0.0, 0.0, 0.0]), source, "home.position")
    q = raw_h.get("quaternion", [1.0, 0.0, 0.0, 0.0])
    if not isinstance(q, list) or len(q) != 4:
        raise GeometryError(f"expected [w, x, y, z], got {q!r}", file=source, key="home.quaternion")
    home_q = np.array([_num(x, source, "home.quaternion") for x in q])
    if abs(np.linalg.norm(home_q) - 1) > UNIT_TOL:
        raise GeometryError("quaternion must be unit", file=source, key="home.quaternion")
    desc = data.get("description", "")
    if not isinstance(desc, str):
        raise GeometryError("expected a string", file=source, key="description")

    return Geometry(
        name=name,
        legs=tuple(legs),
        passive_legs=tuple(passive),
        sensors=sensors,
        workspace=workspace,
        home_position=home_p,
        home_quaternion=home_q,
        source=source,
        description=desc,
    )
