"""The one sensor model: every sensor kind of hexapose defined once.

Sensor kinds (``KINDS``), their measurement names and readings:

========== ============ ===================================================
kind       name         reading (geometric value minus the sensor's offset)
========== ============ ===================================================
length     ``L1``..L6   rho_i - length_offset_i (m), actuated leg i
passive    ``L7``..L9   rho_k - length_offset_k (m), passive leg k
t1         ``t1_i``     t1_i - t1_offset_i (rad), first U-joint encoder of leg i
t2         ``t2_i``     t2_i - t2_offset_i (rad), second U-joint encoder of leg i
========== ============ ===================================================

with d = p + R b - a (base frame), rho = |d|, n = d / rho, t2 = asin(n.u),
t1 = atan2(-n.v, n.w) (``/work/shared/design/kinematics.md``).  So the
geometric value is reading + offset: :func:`to_geometric` at the entry of the
solvers, :func:`to_readings` where simulated readings are made.  Names are built
(:func:`name`) and parsed (:func:`parse`) here only.

Jacobians (all vectorised over N poses, pure functions of arrays):

- with respect to the pose, 6 columns (dp_x, dp_y, dp_z, dth_x, dth_y, dth_z):
  p <- p + dp and R <- exp([dth]x) R, both small vectors in the base frame
  (a platform point at p + R b moves by dp + dth x (R b));
- with respect to the geometry parameters of :func:`parameter_names`:

  ``a_i.x|y|z``   base joint centre of leg i (base frame, m); i = 7..9 passive
  ``b_i.x|y|z``   platform joint centre of leg i (platform frame, m)
  ``offset_Li``   the length offset of leg i (m)
  ``t1_offset_i``, ``t2_offset_i``  encoder zero offsets (rad), fitted encoders only
  ``axis_i.rv``, ``axis_i.rw``  small rotations (rad) of leg i's U-joint frame
      (u_i, v_i, w_i) about its own v_i and w_i: they tilt the first axis u_i
      (about w_i: u -> u + e v; about v_i: u -> u - e w) and carry v_i along so
      that it stays perpendicular.  A rotation about u_i itself is the t1
      zero offset, so it is not a separate parameter.  Legs with encoders only.

  :func:`with_parameters` applies a correction vector in that order (the axis
  rotations as exp([rv v_i + rw w_i]x) applied to u_i and v_i).

Sigmas come from ``geometry.sensors``: length_sigma, passive_sigma,
encoder_sigma.
"""

from __future__ import annotations

import math
import re
from typing import Any, Mapping, NamedTuple, Sequence

import numpy as np

from .errors import MeasurementError
from .geometry import Geometry
from .measurement import Measurement
from .rotation import Array, quat_to_matrix

KINDS = ("length", "passive", "t1", "t2")
"""Sensor kinds, in the order of the measurement layout (lengths, passive lengths, encoders)."""

_KIND_CODE = {k: c for c, k in enumerate(KINDS)}

WORST_BASE = {"length": 0, "passive": 0, "t1": 10, "t2": 20}
"""Wire code of each kind's sensors in the DBC ``Worst`` signal: base + leg (L1..L9 = 1..9,
t1_i = 10 + i, t2_i = 20 + i; 0 = none).  A new kind takes the next free decade."""

LEGS = {"length": range(1, 7), "passive": range(7, 10), "t1": range(1, 7), "t2": range(1, 7)}
"""The legs (numbers) a sensor of each kind can sit on."""
_NAME_RE = re.compile(r"^(?:L([1-9])|(t[12])_([1-6]))$")


# --------------------------------------------------------------------------- names


def name(kind: str, leg: int) -> str:
    """Measurement name of sensor `kind` on leg `leg` (1..6 actuated, 7..9 passive): "L3", "t1_2"."""
    if kind == "length":
        if not 1 <= leg <= 6:
            raise ValueError(f"length sensor: leg must be 1..6, got {leg}")
        return f"L{leg}"
    if kind == "passive":
        if not 7 <= leg <= 9:
            raise ValueError(f"passive length sensor: leg must be 7..9, got {leg}")
        return f"L{leg}"
    if kind in ("t1", "t2"):
        if not 1 <= leg <= 6:
            raise ValueError(f"encoder {kind}: leg must be 1..6, got {leg}")
        return f"{kind}_{leg}"
    raise ValueError(f"unknown sensor kind {kind!r} (have: {', '.join(KINDS)})")


def parse(text: str) -> tuple[str, int]:
    """(kind, leg) of a measurement name; MeasurementError for anything else."""
    m = _NAME_RE.match(text)
    if m is None:
        raise MeasurementError(f"unknown measurement name {text!r} (expected L1..L9, t1_1..t1_6 or t2_1..t2_6)")
    if m.group(1):
        leg = int(m.group(1))
        return ("length" if leg <= 6 else "passive"), leg
    return m.group(2), int(m.group(3))


def sensor_names(geometry: Geometry) -> tuple[str, ...]:
    """Every sensor `geometry` has: L1..L6, the passive lengths, then t1_i / t2_i of the fitted encoders by leg."""
    out = [name("length", i) for i in range(1, 7)] + [name("passive", p.number) for p in geometry.passive_legs]
    for leg in geometry.legs:
        out += [name(e, leg.number) for e in leg.encoders]
    return tuple(out)


def sigma(geometry: Geometry, kind: str) -> float:
    """1-sigma noise of one sensor of `kind` (m or rad), from ``geometry.sensors``."""
    s = geometry.sensors
    if kind == "length":
        return float(s.length_sigma)
    if kind == "passive":
        return float(s.passive_sigma)
    if kind in ("t1", "t2"):
        return float(s.encoder_sigma)
    raise ValueError(f"unknown sensor kind {kind!r}")


def sigmas(geometry: Geometry, names: Sequence[str]) -> Array:
    """(m,) 1-sigma noise per measurement name."""
    return np.array([sigma(geometry, parse(n)[0]) for n in names], dtype=float)


class Layout(NamedTuple):
    """Measurement names resolved once: kind code (index into KINDS) and 0-based leg slot per column.

    slot: leg - 1 for actuated-leg sensors, k - 7 for passive legs.
    """

    names: tuple[str, ...]
    kind: np.ndarray
    slot: np.ndarray


def layout(geometry: Geometry, names: Sequence[str]) -> Layout:
    """Resolve `names` against `geometry`; MeasurementError naming a sensor the geometry lacks."""
    kinds, idx = [], []
    npass = len(geometry.passive_legs)
    enc = geometry.encoders
    for n in names:
        kind, leg = parse(n)
        if kind == "passive" and leg - 7 >= npass:
            raise MeasurementError(f"{n}: the geometry {geometry.name!r} has {npass} passive legs")
        if kind in ("t1", "t2") and kind not in enc.get(leg, ()):
            raise MeasurementError(f"{n}: the geometry {geometry.name!r} has no encoder {kind} on leg {leg}")
        kinds.append(_KIND_CODE[kind])
        idx.append(leg - 7 if kind == "passive" else leg - 1)
    return Layout(tuple(names), np.array(kinds, dtype=np.int64), np.array(idx, dtype=np.int64))


# --------------------------------------------------------------------------- readings <-> geometric values


def to_geometric(geometry: Geometry, measurement: Measurement) -> Measurement:
    """Sensor readings -> geometric values (reading + offset).  The same object when the geometry has no offsets."""
    if not geometry.has_offsets:
        return measurement
    lo, eo, po = geometry.length_offsets, geometry.encoder_offsets, geometry.passive_offsets
    lengths = tuple(x + float(lo[i]) for i, x in enumerate(measurement.lengths))
    angles = {leg: (t1 + float(eo[leg - 1, 0]), None if t2 is None else t2 + float(eo[leg - 1, 1])) for leg, (t1, t2) in measurement.angles.items()}
    passive = tuple(x + float(po[k]) for k, x in enumerate(measurement.passive[: po.shape[0]])) + tuple(measurement.passive[po.shape[0] :])
    return Measurement(lengths, angles, passive)


def to_geometric_batch(geometry: Geometry, lengths: Array, t1: Array | None, t2: Array | None, passive: Array | None) -> tuple[Array, Array | None, Array | None, Array | None]:
    """Column form of :func:`to_geometric`: lengths (N, 6), t1/t2 (N, 6) (NaN = absent), passive (N, k)."""
    L = np.asarray(lengths, dtype=float)
    if not geometry.has_offsets or L.ndim != 2 or L.shape[1] != 6:
        return lengths, t1, t2, passive  # (a wrong shape is the solver's to report)
    N = L.shape[0]
    L = L + geometry.length_offsets
    T1 = None if t1 is None else np.asarray(t1, dtype=float).reshape(N, 6) + geometry.encoder_offsets[:, 0]
    T2 = None if t2 is None else np.asarray(t2, dtype=float).reshape(N, 6) + geometry.encoder_offsets[:, 1]
    P = passive
    if passive is not None:
        P = np.array(passive, dtype=float).reshape(N, -1)
        k = min(P.shape[1], geometry.passive_offsets.shape[0])
        P[:, :k] += geometry.passive_offsets[:k]
    return L, T1, T2, P


def to_readings(geometry: Geometry, values: Mapping[str, Array]) -> dict[str, Array]:
    """Geometric values -> sensor readings (value - offset), for the dict of ``inverse_kinematics_batch``.

    Keys ``lengths`` (N, 6), ``t1``/``t2`` (N, 6), ``passive`` (N, k).  The
    same dict when the geometry has no offsets.
    """
    if not geometry.has_offsets:
        return dict(values)
    out = dict(values)
    out["lengths"] = np.asarray(values["lengths"], dtype=float) - geometry.length_offsets
    out["t1"] = np.asarray(values["t1"], dtype=float) - geometry.encoder_offsets[:, 0]
    out["t2"] = np.asarray(values["t2"], dtype=float) - geometry.encoder_offsets[:, 1]
    if "passive" in values:
        out["passive"] = np.asarray(values["passive"], dtype=float) - geometry.passive_offsets
    return out


# --------------------------------------------------------------------------- parameters


def parameter_names(geometry: Geometry) -> tuple[str, ...]:
    """The geometry parameters, in the order of :func:`parameter_jacobian`'s columns (see module docstring)."""
    out: list[str] = []
    for leg in geometry.legs:
        out += [f"a_{leg.number}.{c}" for c in "xyz"]
    for leg in geometry.legs:
        out += [f"b_{leg.number}.{c}" for c in "xyz"]
    out += [f"offset_L{leg.number}" for leg in geometry.legs]
    for leg in geometry.legs:
        out += [f"{e}_offset_{leg.number}" for e in leg.encoders]
    for leg in geometry.legs:
        if leg.encoders:
            out += [f"axis_{leg.number}.rv", f"axis_{leg.number}.rw"]
    for p in geometry.passive_legs:
        out += [f"a_{p.number}.{c}" for c in "xyz"] + [f"b_{p.number}.{c}" for c in "xyz"] + [f"offset_L{p.number}"]
    return tuple(out)


def parameter_values(geometry: Geometry) -> Array:
    """(P,) current values: joint coordinates (m), offsets (m, rad); the axis rotations are 0 by definition."""
    vals: list[float] = []
    vals += geometry.A.reshape(-1).tolist() + geometry.B.reshape(-1).tolist() + geometry.length_offsets.tolist()
    for leg in geometry.legs:
        vals += [leg.t1_offset if e == "t1" else leg.t2_offset for e in leg.encoders]
    vals += [0.0] * (2 * sum(1 for leg in geometry.legs if leg.encoders))
    for p in geometry.passive_legs:
        vals += p.base.tolist() + p.platform.tolist() + [p.length_offset]
    return np.array(vals, dtype=float)


def _param_index(geometry: Geometry) -> dict[str, int]:
    return {n: j for j, n in enumerate(parameter_names(geometry))}


def rotation_vector_matrix(r: Array) -> Array:
    """exp([r]x): the rotation by |r| rad about r / |r| (Rodrigues), (..., 3) -> (..., 3, 3)."""
    r = np.asarray(r, dtype=float)
    th = np.linalg.norm(r, axis=-1)[..., None, None]
    K = np.zeros(r.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -r[..., 2], r[..., 1], -r[..., 0]
    K[..., 1, 0], K[..., 2, 0], K[..., 2, 1] = r[..., 2], -r[..., 1], r[..., 0]
    small = th < 1e-8
    ths = np.where(small, 1.0, th)
    A = np.where(small, 1.0 - th**2 / 6, np.sin(ths) / ths)
    B = np.where(small, 0.5 - th**2 / 24, (1 - np.cos(ths)) / ths**2)
    return np.eye(3) + A * K + B * (K @ K)


def with_parameters(geometry: Geometry, delta: Sequence[float] | Array, *, name: str | None = None, description: str | None = None) -> Geometry:
    """`geometry` with the correction `delta` (P,) added to its parameters (order of :func:`parameter_names`).

    Limits, ranges, sensors, workspace and home are kept.  The axis
    corrections rotate (u_i, v_i) by exp([rv v_i + rw w_i]x).
    """
    delta = np.asarray(delta, dtype=float)
    names = parameter_names(geometry)
    if delta.shape != (len(names),):
        raise ValueError(f"delta: expected {len(names)} values, got shape {delta.shape}")
    d = geometry.to_dict()
    vals = dict(zip(names, delta.tolist()))
    for leg, t in zip(geometry.legs, d["leg"]):
        i = leg.number
        t["base"] = [x + vals[f"a_{i}.{c}"] for x, c in zip(t["base"], "xyz")]
        t["platform"] = [x + vals[f"b_{i}.{c}"] for x, c in zip(t["platform"], "xyz")]
        t["length_offset"] = leg.length_offset + vals[f"offset_L{i}"]
        for e in leg.encoders:
            t[f"{e}_offset"] = getattr(leg, f"{e}_offset") + vals[f"{e}_offset_{i}"]
        if leg.encoders:
            Q = rotation_vector_matrix(vals[f"axis_{i}.rv"] * leg.v + vals[f"axis_{i}.rw"] * leg.w)
            u = Q @ leg.u
            v = Q @ leg.v
            u /= np.linalg.norm(u)
            v -= (v @ u) * u
            v /= np.linalg.norm(v)
            t["u"], t["v"] = u.tolist(), v.tolist()
        for key in ("length_offset", "t1_offset", "t2_offset"):
            if key in t and t[key] == 0.0:
                del t[key]
    for p, t in zip(geometry.passive_legs, d.get("passive_leg", [])):
        k = p.number
        t["base"] = [x + vals[f"a_{k}.{c}"] for x, c in zip(t["base"], "xyz")]
        t["platform"] = [x + vals[f"b_{k}.{c}"] for x, c in zip(t["platform"], "xyz")]
        off = p.length_offset + vals[f"offset_L{k}"]
        if off != 0.0:
            t["length_offset"] = off
        else:
            t.pop("length_offset", None)
    if name is not None:
        d["name"] = name
    if description is not None:
        d["description"] = description
    return Geometry.from_dict(d, source=geometry.source)


def parameter_delta(reference: Geometry, geometry: Geometry) -> Array:
    """(P,) the correction that :func:`with_parameters` adds to `reference` to give `geometry` (its inverse).

    Both geometries must have the same legs and encoders.  The U-joint frame
    of a leg with encoders is written as the rotation exp([rv v + rw w]x) that
    takes the reference u to the geometry's u (unique: its axis is normal to
    u), the remaining rotation about u being a t1 zero offset.
    """
    names = parameter_names(reference)
    if parameter_names(geometry) != names:
        raise ValueError(f"geometries {reference.name!r} and {geometry.name!r} do not have the same parameters")
    out = parameter_values(geometry) - parameter_values(reference)
    pidx = {n: j for j, n in enumerate(names)}
    for leg0, leg in zip(reference.legs, geometry.legs):
        if not leg0.encoders:
            continue
        i = leg0.number
        axis = np.cross(leg0.u, leg.u)
        s, c = float(np.linalg.norm(axis)), float(leg0.u @ leg.u)
        r = np.zeros(3) if s < 1e-15 else axis / s * np.arctan2(s, c)
        out[pidx[f"axis_{i}.rv"]] = r @ leg0.v
        out[pidx[f"axis_{i}.rw"]] = r @ leg0.w
        v_rot = rotation_vector_matrix(r) @ leg0.v
        phi = float(np.arctan2(np.cross(v_rot, leg.v) @ leg.u, v_rot @ leg.v))
        if "t1" in leg0.encoders:
            # the geometry's frame is the rotated reference frame turned by phi about u: t1 reads phi less
            out[pidx[f"t1_offset_{i}"]] += phi
    return out


# --------------------------------------------------------------------------- the sensor model on components
#
# The forward model and the pose-Jacobian rows written once, on components: a vector is three values,
# a rotation nine (row-major), each value a float or an array (all broadcasting together).  The
# solvers' column forms call these on (M,) columns or on stacks of legs (:mod:`.batch`), the
# array form below (:func:`linearise`) on (N, m) blocks, the inverse kinematics (:mod:`.ik`) on
# (N, 6).  The per-tick form on floats, compiled ahead of time, is :func:`.kernel.linearise`.

Comps = Any
"""A vector (3) or a row-major rotation (9) as components, each a float or an array: a tuple or list
of them, or an array whose first axis is the component."""


def leg_vector(p: Comps, R: Comps, a: Comps, b: Comps) -> tuple[tuple[Any, Any, Any], tuple[Any, Any, Any]]:
    """(d, q) of a leg: q = R b (the platform joint's lever arm), d = p + R b - a (joint to joint), base frame, m.

    p: platform position, a: base joint (base frame), b: platform joint (platform frame), R: platform to base.
    """
    qx = R[0] * b[0] + R[1] * b[1] + R[2] * b[2]
    qy = R[3] * b[0] + R[4] * b[1] + R[5] * b[2]
    qz = R[6] * b[0] + R[7] * b[1] + R[8] * b[2]
    return (p[0] + qx - a[0], p[1] + qy - a[1], p[2] + qz - a[2]), (qx, qy, qz)


def leg_length(d: Comps) -> Any:
    """rho = |d| (m): the reading of a length sensor (before its offset)."""
    return _sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])


def ujoint_xy(d: Comps, u: Comps, v: Comps, w: Comps) -> tuple[Any, Any, Any, Any]:
    """(X, Y, s, X^2 + Y^2) of leg vector d in its U-joint frame (u, v, w): X = d.w, Y = -d.v, s = d.u.

    t1 = atan2(Y, X), t2 = atan2(s, sqrt(X^2 + Y^2)) (:func:`t1_angle`, :func:`t2_angle`); X^2 + Y^2 is kept
    above 1e-300 so that the gradients stay finite at the singularity (|t2| = 90 deg).
    """
    X = d[0] * w[0] + d[1] * w[1] + d[2] * w[2]
    Y = -(d[0] * v[0] + d[1] * v[1] + d[2] * v[2])
    s = d[0] * u[0] + d[1] * u[1] + d[2] * u[2]
    hh = X * X + Y * Y
    hh = np.maximum(hh, 1e-300) if isinstance(hh, np.ndarray) else max(hh, 1e-300)
    return X, Y, s, hh


def t1_angle(X: Any, Y: Any) -> Any:
    """t1 = atan2(Y, X) (rad), from :func:`ujoint_xy`."""
    return np.arctan2(Y, X)


def t2_angle(s: Any, hh: Any) -> Any:
    """t2 = atan2(s, sqrt(X^2 + Y^2)) (rad), from :func:`ujoint_xy`."""
    return np.arctan2(s, _sqrt(hh))


def length_gradient(d: Comps, rho: Any) -> tuple[Any, Any, Any]:
    """d rho / d d = n = d / rho (unit leg direction)."""
    inv = 1.0 / rho
    return d[0] * inv, d[1] * inv, d[2] * inv


def t1_gradient(X: Any, Y: Any, hh: Any, v: Comps, w: Comps) -> tuple[Any, Any, Any]:
    """d t1 / d d = -(X v + Y w) / (X^2 + Y^2)."""
    k = -1.0 / hh
    return k * (X * v[0] + Y * w[0]), k * (X * v[1] + Y * w[1]), k * (X * v[2] + Y * w[2])


def t2_gradient(d: Comps, s: Any, hh: Any, rho: Any, u: Comps) -> tuple[Any, Any, Any]:
    """d t2 / d d = (h u - (s / h) (d - s u)) / rho^2, h = sqrt(X^2 + Y^2)."""
    h = _sqrt(hh)
    r2 = rho * rho
    k1 = h / r2
    k2 = s / (h * r2)
    return k1 * u[0] - k2 * (d[0] - s * u[0]), k1 * u[1] - k2 * (d[1] - s * u[1]), k1 * u[2] - k2 * (d[2] - s * u[2])


def encoder(kind: str, d: Comps, rho: Any, u: Comps, v: Comps, w: Comps, gradient: bool = True) -> tuple[Any, tuple[Any, Any, Any] | None]:
    """(reading (rad), its gradient w.r.t. d or None) of a U-joint encoder of `kind` ("t1", "t2") on a leg of vector d."""
    X, Y, s, hh = ujoint_xy(d, u, v, w)
    if kind == "t1":
        return t1_angle(X, Y), (t1_gradient(X, Y, hh, v, w) if gradient else None)
    if kind == "t2":
        return t2_angle(s, hh), (t2_gradient(d, s, hh, rho, u) if gradient else None)
    raise ValueError(f"not an encoder kind: {kind!r}")


def pose_row(g: Comps, q: Comps) -> tuple[Any, Any, Any, Any, Any, Any]:
    """Jacobian row w.r.t. (dp, dtheta) of a reading whose gradient w.r.t. d is g: (g, q x g), q = R b."""
    return g[0], g[1], g[2], q[1] * g[2] - q[2] * g[1], q[2] * g[0] - q[0] * g[2], q[0] * g[1] - q[1] * g[0]


def joint_point(a: Comps, u: Comps, v: Comps, w: Comps, rho: Any, c1: Any, s1: Any, c2: Any, s2: Any) -> tuple[Any, Any, Any]:
    """The platform joint B = a + rho n of a leg from its length and encoder angles (the encoders' model inverted).

    n = sin t2 u + cos t2 (cos t1 w - sin t1 v) (unit, base frame); c1, s1, c2, s2 = cos and sin of
    t1 and t2.  With a = 0 and rho = 1: the direction n itself.
    """
    k = rho * c2
    m = rho * s2
    return a[0] + m * u[0] + k * (c1 * w[0] - s1 * v[0]), a[1] + m * u[1] + k * (c1 * w[1] - s1 * v[1]), a[2] + m * u[2] + k * (c1 * w[2] - s1 * v[2])


def _sqrt(x: Any) -> Any:
    return np.sqrt(x) if isinstance(x, np.ndarray) else math.sqrt(x)


def pose_components(positions: Array, rotations: Array) -> tuple[list[Array], list[Array]]:
    """N poses (N, 3), (N, 3, 3) as components (N, 1) that broadcast against (m,) per-sensor constants."""
    p = np.asarray(positions, dtype=float).reshape(-1, 3)
    R = np.asarray(rotations, dtype=float).reshape(-1, 3, 3)
    return [p[:, k, None] for k in range(3)], [R[:, r, c, None] for r in range(3) for c in range(3)]


def columns(V: Array) -> list[Array]:
    """Per-sensor vectors (m, 3) as three (m,) components."""
    return [V[:, k] for k in range(3)]


def leg_lengths(A: Array, B: Array, positions: Array, rotations: Array) -> Array:
    """(N, m) lengths rho of m legs (joints A, B (m, 3)) at N poses."""
    pc, Rc = pose_components(positions, rotations)
    return leg_length(leg_vector(pc, Rc, columns(A), columns(B))[0])  # type: ignore[no-any-return]


def readings(A: Array, B: Array, U: Array, V: Array, W: Array, positions: Array, rotations: Array) -> tuple[Array, Array, Array]:
    """(rho, t1, t2), each (N, m), of m legs (joints A, B and U-joint axes U, V, W, all (m, 3)) at N poses (the inverse kinematics)."""
    pc, Rc = pose_components(positions, rotations)
    d, _ = leg_vector(pc, Rc, columns(A), columns(B))
    X, Y, s, hh = ujoint_xy(d, columns(U), columns(V), columns(W))
    return leg_length(d), t1_angle(X, Y), t2_angle(s, hh)


# --------------------------------------------------------------------------- forward model and Jacobians (arrays)


def _as_rotations(rotations: Array) -> Array:
    R = np.asarray(rotations, dtype=float)
    if R.shape[-1] == 4:  # quaternions (w, x, y, z)
        R = quat_to_matrix(R)
    return R.reshape(-1, 3, 3)


def linearise(
    geometry: Geometry,
    names: Sequence[str] | Layout,
    positions: Array,
    rotations: Array,
    *,
    pose: bool = True,
    params: bool = False,
) -> tuple[Array, Array | None, Array | None]:
    """Predicted readings and their Jacobians at N poses.

    positions (N, 3) m; rotations (N, 3, 3) (or quaternions (N, 4)).  Returns
    (pred (N, m), J_pose (N, m, 6) or None, J_param (N, m, P) or None) for the
    measurement `names` (or a :class:`Layout`); readings include the offsets.
    Columns of J_pose: (dp, dth) as in the module docstring; of J_param: the
    parameters of :func:`parameter_names`.
    """
    lay = names if isinstance(names, Layout) else layout(geometry, names)
    p = np.asarray(positions, dtype=float).reshape(-1, 3)
    R = _as_rotations(rotations)
    N, m = p.shape[0], len(lay.names)
    kind, idx = lay.kind, lay.slot
    is_pass = kind == _KIND_CODE["passive"]
    # every column's leg among the actuated legs (0..5) and passive legs (6..)
    joint = np.where(is_pass, 6 + idx, idx)
    A = np.concatenate([geometry.A, geometry.A_passive])[joint]
    B = np.concatenate([geometry.B, geometry.B_passive])[joint]
    pc, Rc = pose_components(p, R)
    d, q = leg_vector(pc, Rc, columns(A), columns(B))  # components (N, m)
    rho = leg_length(d)
    leg_idx = np.where(is_pass, 0, idx)
    U, V, W = geometry.U[leg_idx], geometry.V[leg_idx], geometry.W[leg_idx]
    Uc, Vc, Wc = columns(U), columns(V), columns(W)
    X, Y, s, hh = ujoint_xy(d, Uc, Vc, Wc)
    is_t1 = kind == _KIND_CODE["t1"]
    is_t2 = kind == _KIND_CODE["t2"]
    is_len = ~(is_t1 | is_t2)
    length_off = np.concatenate([geometry.length_offsets, geometry.passive_offsets])[joint]
    offset = np.where(is_t1, geometry.encoder_offsets[leg_idx, 0], np.where(is_t2, geometry.encoder_offsets[leg_idx, 1], length_off))
    geo = np.where(is_len[None], rho, np.where(is_t1[None], t1_angle(X, Y), t2_angle(s, hh)))
    pred = geo - offset[None]
    if not (pose or params):
        return pred, None, None
    # gradient of each reading with respect to d (base frame), per kind
    g = [np.where(is_len[None], gl, np.where(is_t1[None], g1, g2)) for gl, g1, g2 in zip(length_gradient(d, rho), t1_gradient(X, Y, hh, Vc, Wc), t2_gradient(d, s, hh, rho, Uc))]
    g_d = np.stack(g, axis=-1)  # (N, m, 3)
    Jp = None
    if pose:
        Jp = np.stack(pose_row(g, q), axis=-1)
    Jg = None
    if params:
        pidx = _param_index(geometry)
        P = len(pidx)
        Jg = np.zeros((N, m, P))
        gb = np.einsum("nji,nmj->nmi", R, g_d)  # R^T g: platform-frame gradient
        # dt / d(frame rotation), base frame: (rho g) x n = g x d (an encoder's gradient w.r.t. n is rho g)
        axis_grad = np.cross(g_d, np.stack(d, axis=-1))
        for j in range(m):
            kname, leg = parse(lay.names[j])
            Jg[:, j, [pidx[f"a_{leg}.{c}"] for c in "xyz"]] = -g_d[:, j]
            Jg[:, j, [pidx[f"b_{leg}.{c}"] for c in "xyz"]] = gb[:, j]
            if kname in ("length", "passive"):
                Jg[:, j, pidx[f"offset_L{leg}"]] = -1.0
            else:
                Jg[:, j, pidx[f"{kname}_offset_{leg}"]] = -1.0
                Jg[:, j, pidx[f"axis_{leg}.rv"]] = axis_grad[:, j] @ V[j]
                Jg[:, j, pidx[f"axis_{leg}.rw"]] = axis_grad[:, j] @ W[j]
    return pred, Jp, Jg


def predict(geometry: Geometry, names: Sequence[str] | Layout, positions: Array, rotations: Array) -> Array:
    """(N, m) readings the sensors `names` give at N poses (offsets included)."""
    return linearise(geometry, names, positions, rotations, pose=False)[0]


def pose_jacobian(geometry: Geometry, names: Sequence[str] | Layout, positions: Array, rotations: Array) -> Array:
    """(N, m, 6) d reading / d (dp, dth) (module docstring for the convention)."""
    return linearise(geometry, names, positions, rotations)[1]  # type: ignore[return-value]


def parameter_jacobian(geometry: Geometry, names: Sequence[str] | Layout, positions: Array, rotations: Array) -> Array:
    """(N, m, P) d reading / d parameter, columns in the order of :func:`parameter_names`."""
    return linearise(geometry, names, positions, rotations, pose=False, params=True)[2]  # type: ignore[return-value]
