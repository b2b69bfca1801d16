"""Plant simulator: a hexapod's sensor nodes on a python-can bus.

Per sample k (sampling instant t_k = k / rate_hz after the start, on the
monotonic clock):

1. pose from the trajectory at t_k (static, per-axis sinusoids, smooth random,
   or a CSV of poses);
2. every reading by inverse kinematics (:func:`hexapose.solvers.inverse_kinematics_batch`);
   the geometry decides which encoders exist (``geometry.encoders``) and which
   passive legs;
3. the sensor model (:class:`hexapose.solvers.noise.NoiseModel`: Gaussian length
   noise, length resolution, encoder bits, bias), then the injected faults;
4. encoded with the DBC (:class:`hexapose.dbc.codec.Codec`), all frames of
   the instant carrying the sample counter k mod ``codec.sample_modulus``;
5. each frame sent at t_k + latency + jitter (jitter uniform in [0, jitter_s)
   per frame) against absolute deadlines, so timing does not drift.  A sample
   that is more than ``max_lag`` periods late is skipped (counted), as a
   sensor node with a full transmit queue would lose it.

Ground truth: one record per sample at its sampling instant, JSON lines
``{"sample": k, "counter": k_on_bus, "t": t_k, "mono": monotonic t_k,
"position": [x, y, z], "quaternion": [w, x, y, z]}`` (k is the unwrapped
sample index; "counter" the value on the bus, which differs from k mod
modulus once a counter-jump fault fired), or CSV with the same columns.

Usable as a library, from a thread::

    sim = Simulator(geometry, codec, bus, trajectory, noise, rate_hz=500, faults=Faults(drop=0.01),
                    truth_path="truth.jsonl")
    sim.start(duration=10.0); ...; stats = sim.stop()        # or: stats = sim.run(duration=10.0)
"""

from __future__ import annotations

import csv
import heapq
import io
import logging
import math
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Protocol, Sequence, cast

import can
import numpy as np

from hexapose.solvers import Geometry, Pose
from hexapose.solvers.errors import ConfigError
from hexapose.solvers.ik import inverse_kinematics_batch
from hexapose.solvers.noise import NoiseModel, apply_noise_batch
from hexapose.solvers.sensors import to_readings
from hexapose.solvers.rotation import Array, quat_normalize

from hexapose.dbc.codec import Codec

from .bus import SocketcanIO, frame_io, pack_frame, sleep_until, unpack_frame

log = logging.getLogger(__name__)

FAULT_KINDS = ("drop", "stuck", "bias", "bad_crc", "wrong_dlc", "counter_jump", "unknown_id", "garbage")
"""Keys of :attr:`SimStats.injected`."""

# ----------------------------------------------------------------------------- trajectories


class Trajectory(Protocol):
    """Pose as a function of time (seconds since the start)."""

    def poses(self, t: Array) -> tuple[Array, Array]:
        """positions (N, 3) m in the base frame, quaternions (N, 4) (w, x, y, z), at times t (N,)."""
        ...


def _rpy_quat(roll: Array, pitch: Array, yaw: Array) -> Array:
    """Quaternions of R = Rz(yaw) Ry(pitch) Rx(roll), vectorised, (N, 4)."""
    cr, sr = np.cos(roll / 2), np.sin(roll / 2)
    cp, sp = np.cos(pitch / 2), np.sin(pitch / 2)
    cy, sy = np.cos(yaw / 2), np.sin(yaw / 2)
    return np.stack(
        [cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy],
        axis=-1,
    )


def _quat_mul(a: Array, b: Array) -> Array:
    aw, ax, ay, az = np.moveaxis(np.broadcast_to(a, np.broadcast_shapes(a.shape, b.shape)), -1, 0)
    bw, bx, by, bz = np.moveaxis(np.broadcast_to(b, np.broadcast_shapes(a.shape, b.shape)), -1, 0)
    return np.stack(
        [aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by, aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw],
        axis=-1,
    )


@dataclass(frozen=True)
class Static:
    """A platform at rest at `pose`."""

    pose: Pose

    def poses(self, t: Array) -> tuple[Array, Array]:
        n = len(t)
        return np.tile(self.pose.position, (n, 1)), np.tile(self.pose.quaternion, (n, 1))


@dataclass(frozen=True)
class Sinusoid:
    """Per-axis sinusoids around a centre pose.

    position = centre + amplitude * sin(2 pi f t + phase) for x, y, z (m); roll,
    pitch, yaw offsets likewise (rad), applied as R = R_rpy(t) R_centre.
    amplitude, frequency (Hz), phase (rad): six values (x, y, z, roll, pitch, yaw).
    """

    centre: Pose
    amplitude: Sequence[float]
    frequency: Sequence[float]
    phase: Sequence[float] = (0.0,) * 6

    def poses(self, t: Array) -> tuple[Array, Array]:
        a, f, ph = (np.asarray(x, dtype=float).reshape(6) for x in (self.amplitude, self.frequency, self.phase))
        s = a * np.sin(2 * np.pi * np.asarray(t)[:, None] * f + ph)
        pos = self.centre.position + s[:, :3]
        q = _quat_mul(_rpy_quat(s[:, 3], s[:, 4], s[:, 5]), self.centre.quaternion)
        return pos, quat_normalize(q)

    @classmethod
    def default(cls, geometry: Geometry, scale: float = 0.5, frequency: float = 0.25) -> "Sinusoid":
        """Half the workspace on every axis, axes at incommensurate frequencies around `frequency` Hz."""
        ws = geometry.workspace
        amp = [*(scale * x for x in ws.position), *(scale * x for x in ws.orientation)]
        freq = [frequency * m for m in (1.0, 1.13, 0.87, 0.71, 1.29, 0.93)]
        phase = [0.0, 1.0, 2.0, 0.5, 1.5, 2.5]
        return cls(Pose(geometry.home_position, geometry.home_quaternion), amp, freq, phase)


@dataclass(frozen=True)
class SmoothRandom:
    """Smooth random motion inside `scale` x the workspace: per axis a sum of `terms`
    sinusoids with random frequencies up to `bandwidth_hz` and random phases,
    normalised so that each axis stays within its half-width."""

    centre: Pose
    half_widths: Sequence[float]  # x, y, z (m), roll, pitch, yaw (rad)
    bandwidth_hz: float = 0.5
    seed: int = 0
    terms: int = 4

    def poses(self, t: Array) -> tuple[Array, Array]:
        rng = np.random.default_rng(self.seed)
        f = rng.uniform(0.05, 1.0, (self.terms, 6)) * self.bandwidth_hz
        ph = rng.uniform(0, 2 * np.pi, (self.terms, 6))
        w = rng.uniform(0.5, 1.0, (self.terms, 6))
        w = w / w.sum(axis=0)  # sum of |weights| = 1 -> |s| <= half width
        tt = np.asarray(t)[:, None, None]
        s = (w * np.sin(2 * np.pi * f * tt + ph)).sum(axis=1) * np.asarray(self.half_widths, dtype=float)
        pos = self.centre.position + s[:, :3]
        q = _quat_mul(_rpy_quat(s[:, 3], s[:, 4], s[:, 5]), self.centre.quaternion)
        return pos, quat_normalize(q)

    @classmethod
    def default(cls, geometry: Geometry, scale: float = 0.5, seed: int = 0, bandwidth_hz: float = 0.5) -> "SmoothRandom":
        ws = geometry.workspace
        hw = [*(scale * x for x in ws.position), *(scale * x for x in ws.orientation)]
        return cls(Pose(geometry.home_position, geometry.home_quaternion), hw, bandwidth_hz, seed)


@dataclass(frozen=True)
class CsvTrajectory:
    """Poses from a CSV file with header ``t,x,y,z,qw,qx,qy,qz`` (seconds, metres) or
    ``t,x,y,z,roll,pitch,yaw`` (radians, R = Rz Ry Rx).  Linear interpolation of the
    position, normalised linear interpolation of the quaternion; held at the ends
    (or repeated when `loop`)."""

    t: Array
    positions: Array
    quaternions: Array
    loop: bool = False

    @classmethod
    def load(cls, path: str | Path, loop: bool = False) -> "CsvTrajectory":
        path = Path(path)
        try:
            text = path.read_text()
        except OSError as exc:
            raise ConfigError(f"cannot read trajectory: {exc.strerror or exc}", file=path) from exc
        except UnicodeDecodeError as exc:
            raise ConfigError(f"trajectory is not UTF-8 text (byte {exc.start}); a binary file?", file=path) from exc
        rows = list(csv.DictReader(io.StringIO(text)))
        if not rows:
            raise ConfigError("trajectory CSV has no rows", file=path)
        cols = set(rows[0])
        quat = {"qw", "qx", "qy", "qz"} <= cols
        rpy = {"roll", "pitch", "yaw"} <= cols
        if not ({"t", "x", "y", "z"} <= cols and (quat or rpy)):
            raise ConfigError("trajectory CSV needs columns t,x,y,z and qw,qx,qy,qz or roll,pitch,yaw", file=path, key=",".join(rows[0]))
        try:
            t = np.array([float(r["t"]) for r in rows])
            p = np.array([[float(r[k]) for k in "xyz"] for r in rows])
            if quat:
                q = np.array([[float(r[k]) for k in ("qw", "qx", "qy", "qz")] for r in rows])
            else:
                a = np.array([[float(r[k]) for k in ("roll", "pitch", "yaw")] for r in rows])
                q = _rpy_quat(a[:, 0], a[:, 1], a[:, 2])
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"trajectory CSV: not a number ({exc})", file=path) from exc
        if not (np.all(np.isfinite(t)) and np.all(np.isfinite(p)) and np.all(np.isfinite(q))):
            raise ConfigError("trajectory CSV: non-finite value", file=path)
        if len(t) > 1 and np.any(np.diff(t) <= 0):
            raise ConfigError("trajectory CSV: t must increase strictly", file=path, key="t")
        if np.any(np.linalg.norm(q, axis=1) < 1e-9):
            raise ConfigError("trajectory CSV: zero quaternion", file=path)
        q = quat_normalize(q)
        # keep consecutive quaternions in one hemisphere so interpolation takes the short way
        for i in range(1, len(q)):
            if q[i] @ q[i - 1] < 0:
                q[i] = -q[i]
        return cls(t, p, q, loop)

    def poses(self, t: Array) -> tuple[Array, Array]:
        tt = np.asarray(t, dtype=float) + self.t[0]
        if self.loop and len(self.t) > 1:
            span = self.t[-1] - self.t[0]
            tt = self.t[0] + np.mod(tt - self.t[0], span)
        pos = np.stack([np.interp(tt, self.t, self.positions[:, i]) for i in range(3)], axis=1)
        q = np.stack([np.interp(tt, self.t, self.quaternions[:, i]) for i in range(4)], axis=1)
        return pos, quat_normalize(q)


def make_trajectory(kind: str, geometry: Geometry, *, scale: float = 0.5, frequency: float = 0.25, seed: int = 0) -> Trajectory:
    """'static', 'sine', 'random' or 'csv:PATH' (PATH relative to the working directory)."""
    if kind == "static":
        return Static(Pose(geometry.home_position, geometry.home_quaternion))
    if kind in ("sine", "sinusoid"):
        return Sinusoid.default(geometry, scale=scale, frequency=frequency)
    if kind == "random":
        return SmoothRandom.default(geometry, scale=scale, seed=seed, bandwidth_hz=2 * frequency)
    if kind.startswith("csv:"):
        return CsvTrajectory.load(kind[4:])
    raise ConfigError(f"unknown trajectory {kind!r} (static, sine, random, csv:FILE)", key="trajectory")


# ----------------------------------------------------------------------------- faults


@dataclass(frozen=True)
class Faults:
    """Faults to inject, active for start_s <= t_k < stop_s (seconds since the start).

    drop: probability that an input frame is not sent (1.0 = the sensors go silent).
    drop_messages: restrict drop to these DBC message names (empty = all inputs).
    stuck: measurement names whose reading freezes at its value when the fault starts.
    bias: measurement name -> offset added to the reading (m or rad).
    bad_crc: probability that a frame's CRC byte is corrupted.
    wrong_dlc: probability that a frame is sent one byte short (or long, for short frames).
    counter_jump: probability per sample that the sample counter skips 2..9 ahead.
    unknown_id: probability per sample of one extra frame with an identifier not in the DBC.
    garbage_rate_hz: bursts per second of `garbage_burst` random frames (random identifier,
        length and payload; never a valid CRC, so they are always rejected).
    """

    drop: float = 0.0
    drop_messages: tuple[str, ...] = ()
    stuck: tuple[str, ...] = ()
    bias: Mapping[str, float] = field(default_factory=dict)
    bad_crc: float = 0.0
    wrong_dlc: float = 0.0
    counter_jump: float = 0.0
    unknown_id: float = 0.0
    garbage_rate_hz: float = 0.0
    garbage_burst: int = 20
    start_s: float = 0.0
    stop_s: float = math.inf

    @classmethod
    def parse(cls, specs: Sequence[str]) -> "Faults":
        """From CLI specs: ``drop=0.01``, ``drop_messages=HXP_LEN_12``, ``stuck=L3``, ``bias=L2:1e-4``,
        ``bad_crc=0.01``, ``wrong_dlc=0.01``, ``counter_jump=0.01``, ``unknown_id=0.05``, ``garbage=2``
        (bursts/s), ``burst=20``, ``from=2.0``, ``until=5.0``.  Repeatable."""
        kw: dict[str, Any] = {}
        stuck: list[str] = []
        drops: list[str] = []
        bias: dict[str, float] = {}
        floats = {"drop": "drop", "bad_crc": "bad_crc", "wrong_dlc": "wrong_dlc", "counter_jump": "counter_jump",
                  "unknown_id": "unknown_id", "garbage": "garbage_rate_hz", "from": "start_s", "until": "stop_s"}
        for spec in specs:
            key, sep, val = spec.partition("=")
            key = key.strip()
            if not sep:
                raise ConfigError(f"fault {spec!r}: expected KEY=VALUE", key="fault")
            try:
                if key in floats:
                    x = float(val)
                    if key not in ("from", "until", "garbage") and not 0.0 <= x <= 1.0:
                        raise ValueError("a probability must be in [0, 1]")
                    if x < 0:
                        raise ValueError("must not be negative")
                    kw[floats[key]] = x
                elif key == "burst":
                    kw["garbage_burst"] = int(val)
                elif key == "stuck":
                    stuck += [v.strip() for v in val.split(",") if v.strip()]
                elif key == "drop_messages":
                    drops += [v.strip() for v in val.split(",") if v.strip()]
                elif key == "bias":
                    name, _, off = val.partition(":")
                    bias[name.strip()] = float(off)
                else:
                    raise ValueError(f"unknown fault (have {', '.join([*floats, 'burst', 'stuck', 'drop_messages', 'bias'])})")
            except ValueError as exc:
                raise ConfigError(f"fault {spec!r}: {exc}", key="fault") from exc
        return cls(stuck=tuple(stuck), drop_messages=tuple(drops), bias=bias, **kw)

    @property
    def any(self) -> bool:
        return bool(self.drop or self.stuck or self.bias or self.bad_crc or self.wrong_dlc or self.counter_jump or self.unknown_id or self.garbage_rate_hz)


# ----------------------------------------------------------------------------- simulator


@dataclass
class SimStats:
    """What the simulator did.  injected: fault kind -> frames (or samples) affected."""

    samples: int = 0
    frames_sent: int = 0
    send_errors: int = 0
    late_skipped: int = 0
    max_late_s: float = 0.0
    injected: Counter[str] = field(default_factory=Counter)
    elapsed_s: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        return {
            "samples": self.samples,
            "frames_sent": self.frames_sent,
            "send_errors": self.send_errors,
            "late_skipped": self.late_skipped,
            "max_late_ms": self.max_late_s * 1e3,
            "injected": dict(self.injected),
            "elapsed_s": self.elapsed_s,
            "rate_hz": self.samples / self.elapsed_s if self.elapsed_s > 0 else 0.0,
        }


@dataclass(frozen=True)
class SampleFrames:
    """One sampling instant as generated (before timing): what the simulator *meant* to send."""

    sample: int
    counter: int
    t: float
    position: Array
    quaternion: Array
    values: dict[str, float]  # after noise and value faults, before encoding
    frames: list[can.Message]  # in send order, after frame faults (dropped frames absent)


class Simulator:
    """Sensor nodes of one machine on a python-can bus.  See the module docstring.

    geometry: default the shipped general-6-6.  codec: default the classic DBC (own
    instance: its counters are not shared).  bus: any python-can bus (required for
    run/start; not for :meth:`generate`).  trajectory: default a sinusoid over half
    the workspace.  noise: default NoiseModel.from_geometry(geometry); pass
    NoiseModel() for exact readings.  truth_path: ``.jsonl`` or ``.csv``.
    realtime=False sends as fast as possible (no sleeping; tests).  keep=True keeps every
    generated sample in :attr:`generated` (tests compare it with what arrived).
    """

    def __init__(
        self,
        geometry: Geometry | None = None,
        codec: Codec | None = None,
        bus: can.BusABC | None = None,
        trajectory: Trajectory | None = None,
        noise: NoiseModel | None = None,
        rate_hz: float = 500.0,
        faults: Faults | None = None,
        truth_path: str | Path | None = None,
        *,
        latency_s: float = 0.0,
        jitter_s: float = 0.0,
        seed: int = 0,
        realtime: bool = True,
        max_lag: int = 5,
        keep: bool = False,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
    ):
        if rate_hz <= 0 or not math.isfinite(rate_hz):
            raise ConfigError(f"sensor rate must be a positive number of Hz, got {rate_hz!r}", key="rate")
        if latency_s < 0 or jitter_s < 0:
            raise ConfigError("latency and jitter must not be negative", key="latency")
        self.geometry = geometry if geometry is not None else Geometry.example("general-6-6")
        self.codec = codec if codec is not None else Codec.from_dbc()
        self.bus = bus
        self.trajectory = trajectory if trajectory is not None else Sinusoid.default(self.geometry)
        self.noise = noise if noise is not None else NoiseModel.from_geometry(self.geometry)
        self.rate_hz = float(rate_hz)
        self.period = 1.0 / self.rate_hz
        self.faults = faults or Faults()
        self.truth_path = Path(truth_path) if truth_path is not None else None
        self.latency_s = latency_s
        self.jitter_s = jitter_s
        self.realtime = realtime
        self.max_lag = max_lag
        self.clock = clock
        self.sleep = sleep
        self.rng = np.random.default_rng(seed)
        self.stats = SimStats()
        self.generated: list[SampleFrames] | None = [] if keep else None
        """With keep=True: every generated sample (what the simulator meant to send), in order."""
        self.names = self.sensor_names(self.geometry)
        for n in [*self.names, *self.faults.stuck, *self.faults.bias]:
            if n not in self.codec.measurement_message:
                raise ConfigError(f"the DBC carries no measurement {n!r}", key="sensors")
        for n in self.faults.drop_messages:
            if n not in self.codec.messages:
                raise ConfigError(f"fault drop_messages: no DBC message {n!r}", key="fault")
        self._stuck_values: dict[str, float] = {}
        self._counter_offset = 0
        self._chunk: tuple[int, Array, Array, dict[str, Array]] | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None
        self._raw: SocketcanIO | None = None  # the bus's raw socket while run() sends on SocketCAN
        self._packed: list[list[bytes]] | None = None  # prepare(encode=True): every sample's frames, packed
        self._truth_fh: Any = None
        self._truth_cm: Any = None
        self._truth_csv: Any = None
        unknown = [i for i in range(0x700, 0x7FF) if i not in self.codec.by_id]
        self._unknown_ids = unknown or [0x7FF]
        self._all_ids = sorted(self.codec.by_id)

    # ------------------------------------------------------------------ sensors

    @staticmethod
    def sensor_names(geometry: Geometry) -> list[str]:
        """L1..L6, the fitted encoders (geometry.encoders) as t1_i / t2_i, L7.. for passive legs."""
        names = [f"L{k}" for k in range(1, 7)]
        for leg, encs in sorted(geometry.encoders.items()):
            names += [f"{e}_{leg}" for e in encs]
        names += [f"L{p.number}" for p in geometry.passive_legs]
        return names

    def _chunk_covers(self, k: int) -> bool:
        """Whether sample k's readings are already computed."""
        return self._chunk is not None and self._chunk[0] <= k < self._chunk[0] + len(self._chunk[1])

    def _compute(self, k0: int, n: int) -> None:
        t = cast(Array, (k0 + np.arange(n)) * self.period)  # numpy's stubs: int array * float is floating[Any], not float64
        pos, quat = self.trajectory.poses(t)
        exact = to_readings(self.geometry, inverse_kinematics_batch(self.geometry, pos, quat))
        noisy = apply_noise_batch(exact, self.noise, self.rng)
        self._chunk = (k0, pos, quat, noisy)

    def prepare(self, duration: float | None = None, samples: int | None = None, *, encode: bool = False) -> None:
        """Compute the readings of the whole run now (samples 0.. of `duration` s or `samples`).

        In-process runs (demo, bench) call it before the daemon starts: the chunks a
        running simulator computes (numpy, 0.3-0.6 ms holding the GIL every rate/10
        samples) would otherwise interrupt the daemon's ticks.  About 200 bytes per sample.

        encode: also encode every sample's frames now, packed as the kernel takes them
        (:func:`~hexapose.daemon.bus.pack_frame`; about 100 bytes more per sample), so that
        a run on SocketCAN only sends them (``hexapose sim`` on a real bus: the encoding is
        most of a sample's CPU).  Only for a run without faults (they alter frames as they
        are sent); ignored otherwise."""
        n = samples if samples is not None else (None if duration is None else max(1, int(round(duration * self.rate_hz))))
        if n is None:
            return
        self._compute(0, n)
        if encode and not self.faults.any:
            codec, modulus = self.codec, self.codec.sample_modulus
            self._packed = [[pack_frame(m) for m in codec.encode_inputs(k % modulus, self._readings(k)[2])] for k in range(n)]

    def _readings(self, k: int) -> tuple[Array, Array, dict[str, float]]:
        """Pose and noisy readings of sample k (computed in vectorised chunks of rate/10 samples,
        unless :meth:`prepare` computed the whole run)."""
        if not self._chunk_covers(k):
            self._compute(k, max(1, int(self.rate_hz // 10)))
        k0, pos, quat, noisy = self._chunk  # type: ignore[misc]
        i = k - k0
        vals: dict[str, float] = {}
        for n in self.names:
            if n[0] == "L":
                j = int(n[1:])
                vals[n] = float(noisy["lengths"][i, j - 1] if j <= 6 else noisy["passive"][i, j - 7])
            else:
                vals[n] = float(noisy[n[:2]][i, int(n[3:]) - 1])
        return pos[i], quat[i], vals

    # ------------------------------------------------------------------ one sample

    def generate_sample(self, k: int) -> SampleFrames:
        """Sample k: pose, readings, value faults, frames (frame faults applied).  No I/O, no timing."""
        t = k * self.period
        pos, quat, vals = self._readings(k)
        f = self.faults
        active = f.any and f.start_s <= t < f.stop_s
        inj = self.stats.injected
        if active:
            for n in f.stuck:
                if n in vals:
                    held = self._stuck_values.setdefault(n, vals[n])
                    vals[n] = held
                    inj["stuck"] += 1
            for n, b in f.bias.items():
                if n in vals:
                    vals[n] += b
                    inj["bias"] += 1
            if f.counter_jump and self.rng.random() < f.counter_jump:
                self._counter_offset += int(self.rng.integers(2, 10)) - 1
                inj["counter_jump"] += 1
        else:
            self._stuck_values.clear()
        counter = (k + self._counter_offset) % self.codec.sample_modulus
        frames = self.codec.encode_inputs(counter, vals)
        out: list[can.Message] = []
        for m in frames:
            if active:
                name = self.codec.by_id[m.arbitration_id].name
                if f.drop and (not f.drop_messages or name in f.drop_messages) and self.rng.random() < f.drop:
                    inj["drop"] += 1
                    continue
                if f.bad_crc and self.rng.random() < f.bad_crc:
                    m.data[0] ^= int(self.rng.integers(1, 256))
                    inj["bad_crc"] += 1
                elif f.wrong_dlc and self.rng.random() < f.wrong_dlc:
                    m = self._wrong_dlc(m)
                    inj["wrong_dlc"] += 1
            out.append(m)
        if active and f.unknown_id and self.rng.random() < f.unknown_id:
            fid = int(self.rng.choice(self._unknown_ids))
            out.append(can.Message(arbitration_id=fid, is_extended_id=False, is_fd=self.codec.fd,
                                   data=bytes(self.rng.integers(0, 256, 8, dtype=np.uint8))))
            inj["unknown_id"] += 1
        if active and f.garbage_rate_hz and self.rng.random() < f.garbage_rate_hz * self.period:
            out.extend(self._garbage(f.garbage_burst))
        return SampleFrames(k, counter, t, pos, quat, vals, out)

    def _wrong_dlc(self, m: can.Message) -> can.Message:
        data = bytes(m.data)
        lengths = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64) if m.is_fd else tuple(range(9))
        i = lengths.index(len(data))
        new = lengths[i - 1] if i > 0 and (i == len(lengths) - 1 or self.rng.random() < 0.5) else lengths[i + 1]
        data = data[:new] + bytes(max(0, new - len(data)))
        return can.Message(arbitration_id=m.arbitration_id, is_extended_id=False, data=data, is_fd=m.is_fd, bitrate_switch=m.bitrate_switch)

    def _garbage(self, n: int) -> list[can.Message]:
        """Random frames that the codec must reject (a valid CRC by chance is made invalid)."""
        out = []
        lengths = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64) if self.codec.fd else tuple(range(9))
        for _ in range(n):
            if self.rng.random() < 0.5:
                fid = int(self.rng.choice(self._all_ids))
            else:
                fid = int(self.rng.integers(0, 0x800))
            length = int(self.rng.choice(lengths))
            data = bytearray(self.rng.integers(0, 256, length, dtype=np.uint8).tobytes())
            lay = self.codec.by_id.get(fid)
            if lay is not None and length == lay.length and length > 0:
                from hexapose.dbc.codec import frame_crc

                if data[0] == frame_crc(fid, data):
                    data[0] ^= 0x5A
            out.append(can.Message(arbitration_id=fid, is_extended_id=False, data=data, is_fd=self.codec.fd))
        self.stats.injected["garbage"] += n
        return out

    # ------------------------------------------------------------------ truth

    def _open_truth(self) -> None:
        if self.truth_path is None:
            return
        from hexapose.replay.output import open_output

        try:
            self.truth_path.parent.mkdir(parents=True, exist_ok=True)
            # a temporary file renamed into place when the run ends: never half a file under the name
            # (`hexapose sim --truth` refuses an existing file without --force before it starts)
            self._truth_cm = open_output(self.truth_path, "w", newline="", force=True)
            self._truth_fh = self._truth_cm.__enter__()
        except OSError as exc:
            raise ConfigError(f"cannot write ground truth: {exc.strerror or exc}", file=self.truth_path) from exc
        if self.truth_path.suffix.lower() == ".csv":
            self._truth_csv = csv.writer(self._truth_fh)
            self._truth_csv.writerow(["sample", "counter", "t", "mono", "x", "y", "z", "qw", "qx", "qy", "qz"])

    def _write_truth(self, s: SampleFrames, mono: float) -> None:
        if self._truth_fh is None:
            return
        if self._truth_csv is not None:
            self._truth_csv.writerow([s.sample, s.counter, f"{s.t:.9f}", f"{mono:.9f}", *(f"{x:.12g}" for x in s.position), *(f"{x:.12g}" for x in s.quaternion)])
        else:
            p, q = s.position, s.quaternion  # hand-formatted JSON: json.dumps costs ~4x more per sample
            self._truth_fh.write(
                f'{{"sample": {s.sample}, "counter": {s.counter}, "t": {round(s.t, 9)!r}, "mono": {round(mono, 9)!r}, '
                f'"position": [{float(p[0])!r}, {float(p[1])!r}, {float(p[2])!r}], '
                f'"quaternion": [{float(q[0])!r}, {float(q[1])!r}, {float(q[2])!r}, {float(q[3])!r}]}}\n'
            )

    def _close_truth(self) -> None:
        if self._truth_fh is not None:
            self._truth_cm.__exit__(None, None, None)
            self._truth_fh = None
            self._truth_csv = None

    # ------------------------------------------------------------------ running

    def _send(self, msg: can.Message) -> None:
        assert self.bus is not None
        raw = self._raw
        if raw is not None:
            try:
                if raw.send_packed((pack_frame(msg),)):
                    self.stats.frames_sent += 1
                    return
            except can.CanError:
                pass  # a full transmit queue: python-can's send below waits for it
        try:
            self.bus.send(msg, timeout=self.period)
            self.stats.frames_sent += 1
        except can.CanError as exc:
            if self.stats.send_errors == 0:
                log.warning("simulator: send failed (%s); counting further failures", exc)
            self.stats.send_errors += 1

    def _send_all(self, msgs: Sequence[can.Message]) -> None:
        """The frames of one instant: on SocketCAN one ``sendmmsg`` for all of them (what fails
        to go out is sent again one by one, waiting for the transmit queue), else one by one."""
        raw = self._raw
        if raw is None or len(msgs) < 2:
            for m in msgs:
                self._send(m)
            return
        try:
            sent = raw.send_packed([pack_frame(m) for m in msgs])
        except can.CanError:
            sent = 0
        self.stats.frames_sent += sent
        for m in msgs[sent:]:
            self._send(m)

    def _send_packed(self, frames: list[bytes]) -> None:
        """Pre-encoded frames of one sample (prepare(encode=True)) on the raw socket; what does
        not go out at once is sent again through python-can, which waits for the queue."""
        raw = self._raw
        assert raw is not None
        try:
            sent = raw.send_packed(frames)
        except can.CanError:
            sent = 0
        self.stats.frames_sent += sent
        for f in frames[sent:]:
            self._send(unpack_frame(f))

    def run(self, duration: float | None = None, samples: int | None = None) -> SimStats:
        """Send until `duration` seconds / `samples` samples have passed, or :meth:`stop`.

        Paced against absolute deadlines.  System calls are few because under User-Mode Linux
        (and on a small controller) each costs tens to hundreds of microseconds: per sample
        one clock read, one absolute sleep (``clock_nanosleep``) and, on SocketCAN, one
        ``sendmmsg`` of all its frames (without latency or jitter) on the raw socket."""
        if self.bus is None:
            raise ConfigError("the simulator needs a bus to run", key="bus")
        n_total = samples if samples is not None else (None if duration is None else max(0, int(round(duration * self.rate_hz))))
        io = frame_io(self.bus)
        self._raw = io if isinstance(io, SocketcanIO) else None
        absolute = self.clock is time.monotonic and self.sleep is time.sleep  # injected clocks (tests) sleep relatively
        self._open_truth()
        events: list[tuple[float, int, can.Message]] = []
        seq = 0
        t0 = self.clock()
        now = t0
        k = 0
        try:
            while not self._stop.is_set():
                if n_total is not None and k >= n_total and not events:
                    break
                next_sample = t0 + k * self.period if (n_total is None or k < n_total) else math.inf
                due = min(next_sample, events[0][0] if events else math.inf)
                if self.realtime:
                    # `now` may be from before the last send: it is only ever earlier than the
                    # true time, so a wait is never skipped; when behind, read the clock again
                    if due > now:
                        if absolute:
                            sleep_until(min(due, now + 0.05))
                        else:
                            self.sleep(min(due - now, 0.05))
                        now = self.clock()
                        if due > now:
                            continue
                    else:
                        now = self.clock()
                    late = now - due
                    if late > self.stats.max_late_s:
                        self.stats.max_late_s = late
                if events and events[0][0] <= next_sample:
                    batch = [heapq.heappop(events)[2]]
                    while events and events[0][0] <= min(now, next_sample):  # all that are due, one call
                        batch.append(heapq.heappop(events)[2])
                    self._send_all(batch)
                    continue
                # sampling instant of sample k
                if self.realtime and now - next_sample > self.max_lag * self.period:
                    self.stats.late_skipped += 1
                    k += 1
                    continue
                packed = self._packed
                if packed is not None and k < len(packed) and self._raw is not None and self.generated is None and not self.faults.any:
                    # frames encoded by prepare(encode=True): only the truth and the send are left
                    assert self._chunk is not None  # prepare computed the whole run
                    _, pos, quat, _ = self._chunk
                    self._write_truth(SampleFrames(k, k % self.codec.sample_modulus, k * self.period, pos[k], quat[k], {}, []), next_sample)
                    self.stats.samples += 1
                    self._send_packed(packed[k])
                    k += 1
                    continue
                s = self.generate_sample(k)
                if self.generated is not None:
                    self.generated.append(s)
                self._write_truth(s, next_sample)
                self.stats.samples += 1
                if not self.realtime or (self.latency_s == 0.0 and not self.jitter_s):
                    if self.jitter_s:  # unpaced: no delay, but the same random stream as a paced run
                        for _ in s.frames:
                            self.rng.uniform(0, self.jitter_s)
                    self._send_all(s.frames)
                else:
                    for m in s.frames:
                        delay = self.latency_s + (self.rng.uniform(0, self.jitter_s) if self.jitter_s else 0.0)
                        heapq.heappush(events, (next_sample + delay, seq, m))
                        seq += 1
                k += 1
        finally:
            self.stats.elapsed_s = self.clock() - t0
            self._close_truth()
            self._raw = None
        return self.stats

    def start(self, duration: float | None = None, samples: int | None = None) -> None:
        """Run in a daemon thread; :meth:`stop` ends it.  An exception in the thread is re-raised by stop()."""
        if self._thread is not None:
            raise RuntimeError("simulator already started")
        self._stop.clear()

        def body() -> None:
            try:
                self.run(duration, samples)
            except BaseException as exc:  # noqa: BLE001 - handed to stop()
                self._error = exc

        self._thread = threading.Thread(target=body, name="hexapose-sim", daemon=True)
        self._thread.start()

    def join(self, timeout: float | None = None) -> bool:
        """Wait for the thread to finish; True if it did."""
        if self._thread is None:
            return True
        self._thread.join(timeout)
        return not self._thread.is_alive()

    def stop(self, timeout: float = 5.0) -> SimStats:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None
        if self._error is not None:
            err, self._error = self._error, None
            raise err
        return self.stats

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

