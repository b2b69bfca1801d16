"""The hexapose MCAP log format: topics, their schemas and the encoders (docs/log-format.md).

Raw CAN frames (/can/rx, /can/tx) and the loop's decisions (/hexapose/solution) are
written in the **compact encoding**: one CDR message (MCAP message encoding "cdr", schema
encoding "ros2msg") per block of up to 0.25 s, holding the block's frames or ticks as
columns (:data:`CAN_FRAMES_MSG`, :data:`TICKS_MSG`).  Foxglove and the independent MCAP
readers decode them without hexapose code.  The daemon hands its frames over as packed
rows (:class:`FramePacker`), one record per tick.

The other topics are JSON-encoded (``message_encoding = "json"``) with a JSON Schema
registered for each (``schema encoding = "jsonschema"``): the Foxglove FrameTransform, the
diagnostics and the recorder's events.

Times: the MCAP ``log_time`` and ``publish_time`` of every message are integer
nanoseconds on the wall clock (``time.time_ns()``, the clock the kernel uses for
SocketCAN receive timestamps); JSON records repeat it as ``timestamp = {"sec", "nsec"}``
(Foxglove's time type).

Logs of hexapose 0.1 used JSON for every topic, one message per frame and record; their
frame records have a **fixed layout** (numbers right-aligned in fixed-width fields, the
record padded with spaces to one length per channel) so that replay parses whole chunks
with numpy.  Those encoders stay here: the readers read both encodings, and the
:class:`~hexapose.replay.recorder.Recorder` writes the old one on request
(``encoding="json"``).
"""

from __future__ import annotations

import json
import math
import struct
import time
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from hexapose.solvers.codes import WORST_CODES
from hexapose.solvers.solution import METHOD_CODES, STATUS_CODES  # one table for DBC, logs and daemon

#: Topic names (fixed: tools and tests rely on them).
TOPIC_RX = "/can/rx"
TOPIC_TX = "/can/tx"
TOPIC_SAMPLE_SET = "/hexapose/sample_set"
TOPIC_SOLUTION = "/hexapose/solution"
TOPIC_TF = "/hexapose/platform_tf"
TOPIC_DIAGNOSTICS = "/hexapose/diagnostics"
TOPIC_RECORDER = "/hexapose/recorder"

#: Attachment names and the metadata record name.
ATTACH_DBC = "hexapose.dbc"
ATTACH_GEOMETRY = "geometry.toml"
ATTACH_CONFIG = "config.json"
METADATA_NAME = "hexapose"
PROFILE = ""  # no ROS profile: plain JSON topics

#: Frame ids of the transform (README conventions: base frame O, platform frame).
PARENT_FRAME = "base"
CHILD_FRAME = "platform"

_TIME_SCHEMA: dict[str, Any] = {
    "type": "object",
    "title": "time",
    "properties": {
        "sec": {"type": "integer", "minimum": 0},
        "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999},
    },
    "required": ["sec", "nsec"],
}

_POSE_SCHEMA: dict[str, Any] = {
    "type": ["object", "null"],
    "properties": {
        "position": {"type": "array", "items": {"type": "number"}, "minItems": 3, "maxItems": 3, "description": "platform origin in the base frame, m"},
        "quaternion": {
            "type": "array",
            "items": {"type": "number"},
            "minItems": 4,
            "maxItems": 4,
            "description": "unit quaternion (w, x, y, z), w >= 0, platform -> base",
        },
    },
    "required": ["position", "quaternion"],
}

CAN_FRAME_SCHEMA: dict[str, Any] = {
    "title": "hexapose.CanFrame",
    "description": "One raw CAN frame as seen on the bus (received on /can/rx, sent on /can/tx).",
    "type": "object",
    "properties": {
        "timestamp": {**_TIME_SCHEMA, "description": "kernel receive timestamp (rx) or send time (tx), wall clock"},
        "id": {"type": "integer", "minimum": 0, "maximum": 0x1FFFFFFF, "description": "arbitration identifier"},
        "extended": {"type": "boolean", "description": "29-bit identifier"},
        "fd": {"type": "boolean", "description": "CAN FD frame"},
        "brs": {"type": "boolean", "description": "CAN FD bit-rate switch"},
        "error": {"type": "boolean", "description": "error frame"},
        "remote": {"type": "boolean", "description": "remote transmission request"},
        "dlc": {"type": "integer", "minimum": 0, "maximum": 64, "description": "data length in bytes (python-can's dlc)"},
        "data": {"type": "string", "pattern": "^([0-9A-F]{2})*$", "description": "payload, upper-case hex, 2 characters per byte"},
    },
    "required": ["timestamp", "id", "extended", "fd", "brs", "error", "remote", "dlc", "data"],
}

SAMPLE_SET_SCHEMA: dict[str, Any] = {
    "title": "hexapose.SampleSet",
    "description": "The coherent set of decoded sensor values (one sampling instant) fed to one solve.",
    "type": "object",
    "properties": {
        "timestamp": {**_TIME_SCHEMA, "description": "when the set was handed to the solver, wall clock"},
        "sample": {"type": "integer", "description": "the sample counter shared by the set's frames"},
        "values": {
            "type": "object",
            "additionalProperties": {"type": "number"},
            "description": "L1..L6 actuated lengths (m), L7..L9 passive lengths (m), t1_i / t2_i encoder angles (rad)",
        },
    },
    "required": ["timestamp", "sample", "values"],
}

_SOLVER_SOLUTION_SCHEMA: dict[str, Any] = {
    "type": ["object", "null"],
    "description": "hexapose.solvers.Solution.to_dict() of a fresh solve (null when the tick re-published a cached set or solved nothing)",
    "properties": {
        "status": {"type": "string"},
        "method": {"type": ["string", "null"]},
        "pose": _POSE_SCHEMA,
        "candidates": {"type": "array", "items": _POSE_SCHEMA},
        "residuals": {"type": "object", "additionalProperties": {"type": "number"}, "description": "measured - predicted (m or rad)"},
        "cost": {"type": ["number", "null"]},
        "condition": {"type": ["number", "null"]},
        "iterations": {"type": "integer"},
        "refined": {"type": "boolean"},
        "worst": {"type": ["string", "null"]},
        "message": {"type": "string"},
    },
}

SOLUTION_SCHEMA: dict[str, Any] = {
    "title": "hexapose.Solution",
    "description": "The decision of one loop tick (written by the daemon): what was published and the solver's Solution.",
    "type": "object",
    "properties": {
        "timestamp": {**_TIME_SCHEMA, "description": "when the tick's frames were sent, wall clock"},
        "tick": {"type": "integer"},
        "sample": {"type": ["integer", "null"], "description": "sample counter of the coherent set used (null: none)"},
        "status": {"type": "string", "enum": list(STATUS_CODES)},
        "status_code": {"type": "integer", "description": "DBC code: unique=0 .. no_data=6"},
        "valid": {"type": "boolean", "description": "the pose was published as valid"},
        "continuity": {"type": "boolean", "description": "ambiguous, resolved by continuity (flagged)"},
        "fresh": {"type": "boolean", "description": "a new set was solved this tick (else the cached result was re-published)"},
        "pose": {**_POSE_SCHEMA, "description": "the pose published as valid, else null"},
        "solve_time_s": {"type": ["number", "null"], "description": "time spent in solve, s"},
        "latency_s": {"type": ["number", "null"], "description": "newest input frame receive -> pose frame sent, s"},
        "age_s": {"type": ["number", "null"], "description": "age of the set at the tick, s"},
        "solution": _SOLVER_SOLUTION_SCHEMA,
    },
    "required": ["timestamp", "status", "pose"],
}

FRAME_TRANSFORM_SCHEMA: dict[str, Any] = {
    "title": "foxglove.FrameTransform",
    "description": "Pose of the platform frame in the base frame (Foxglove's well-known transform).",
    "type": "object",
    "properties": {
        "timestamp": {**_TIME_SCHEMA, "description": "time of the pose"},
        "parent_frame_id": {"type": "string"},
        "child_frame_id": {"type": "string"},
        "translation": {
            "title": "foxglove.Vector3",
            "type": "object",
            "properties": {"x": {"type": "number"}, "y": {"type": "number"}, "z": {"type": "number"}},
            "required": ["x", "y", "z"],
        },
        "rotation": {
            "title": "foxglove.Quaternion",
            "type": "object",
            "properties": {"x": {"type": "number"}, "y": {"type": "number"}, "z": {"type": "number"}, "w": {"type": "number"}},
            "required": ["x", "y", "z", "w"],
        },
    },
    "required": ["timestamp", "parent_frame_id", "child_frame_id", "translation", "rotation"],
}

DIAGNOSTICS_SCHEMA: dict[str, Any] = {
    "title": "hexapose.Diagnostics",
    "description": "Daemon diagnostics, about once a second (counters since start, latency percentiles, recorder state).",
    "type": "object",
    "properties": {"timestamp": _TIME_SCHEMA, "recorder": {"type": "object"}},
    "required": ["timestamp"],
    "additionalProperties": True,
}

RECORDER_EVENT_SCHEMA: dict[str, Any] = {
    "title": "hexapose.RecorderEvent",
    "description": "Events of the recorder itself: start, dropped records (queue full), rotation, stop.",
    "type": "object",
    "properties": {
        "timestamp": _TIME_SCHEMA,
        "event": {"type": "string", "enum": ["start", "dropped", "rotate", "stop"]},
        "dropped": {"type": "integer", "description": "records dropped since the previous notice"},
        "dropped_total": {"type": "integer"},
        "dropped_by_topic": {"type": "object", "additionalProperties": {"type": "integer"}},
        "file_index": {"type": "integer"},
        "previous_file": {"type": ["string", "null"]},
        "message": {"type": "string"},
    },
    "required": ["timestamp", "event"],
}

#: topic -> (schema name, schema dict), in registration order (channel ids 1..7).
TOPICS: dict[str, dict[str, Any]] = {
    TOPIC_RX: CAN_FRAME_SCHEMA,
    TOPIC_TX: CAN_FRAME_SCHEMA,
    TOPIC_SAMPLE_SET: SAMPLE_SET_SCHEMA,
    TOPIC_SOLUTION: SOLUTION_SCHEMA,
    TOPIC_TF: FRAME_TRANSFORM_SCHEMA,
    TOPIC_DIAGNOSTICS: DIAGNOSTICS_SCHEMA,
    TOPIC_RECORDER: RECORDER_EVENT_SCHEMA,
}


def schema_bytes(schema: Mapping[str, Any]) -> bytes:
    """The schema as registered in the file (compact UTF-8 JSON)."""
    return json.dumps(schema, separators=(",", ":"), sort_keys=False).encode()


# --------------------------------------------------------------------------- raw frames

#: Channel metadata key naming the fixed layout, and its version.
LAYOUT_KEY = "hexapose_layout"
LAYOUT = "fixed-1"

_FRAME_HEAD = '{"timestamp":{"sec":%10d,"nsec":%9d},"id":%10d,"extended":%s,"fd":%s,"brs":%s,"error":%s,"remote":%s,"dlc":%2d,"data":"'
_B = ("false", "true ")

#: Column of each fixed field inside a frame record (0-based byte offsets), for the numpy parser.
_PROBE = _FRAME_HEAD % (0, 0, 0, "false", "false", "false", "false", "false", 0)
FRAME_DATA_COL = len(_PROBE)


def _col(after: str) -> int:
    return _PROBE.index(after) + len(after)


FRAME_COLS: dict[str, tuple[int, int]] = {
    "sec": (_col('"sec":'), 10),
    "nsec": (_col('"nsec":'), 9),
    "id": (_col('"id":'), 10),
    "extended": (_col('"extended":'), 5),
    "fd": (_col('"fd":'), 5),
    "brs": (_col('"brs":'), 5),
    "error": (_col('"error":'), 5),
    "remote": (_col('"remote":'), 5),
    "dlc": (_col('"dlc":'), 2),
}


def frame_record_size(max_data: int) -> int:
    """Byte length of every fixed-layout frame record for payloads up to `max_data` bytes."""
    return FRAME_DATA_COL + 2 * max_data + 2


def encode_frame(
    t_ns: int,
    arbitration_id: int,
    data: bytes,
    *,
    extended: bool = False,
    fd: bool = False,
    brs: bool = False,
    error: bool = False,
    remote: bool = False,
    dlc: int | None = None,
    record_size: int = 0,
) -> bytes:
    """One fixed-layout CanFrame record, padded with spaces to `record_size` bytes.

    t_ns: wall-clock nanoseconds.  A payload too long for `record_size` gives a
    longer (still valid JSON) record; readers then fall back to ``json.loads``.
    """
    sec, nsec = divmod(int(t_ns), 1_000_000_000)
    n = len(data) if dlc is None else dlc
    text = (
        _FRAME_HEAD % (sec, nsec, arbitration_id, _B[extended], _B[fd], _B[brs], _B[error], _B[remote], n)
        + data.hex().upper()
        + '"}'
    )
    pad = record_size - len(text)
    if pad > 0:
        text += " " * pad
    return text.encode()


def encode_message(msg: Any, t_ns: int, record_size: int) -> bytes:
    """CanFrame record of a python-can ``can.Message`` with time `t_ns` (ns)."""
    return encode_frame(
        t_ns,
        msg.arbitration_id,
        bytes(msg.data),
        extended=msg.is_extended_id,
        fd=msg.is_fd,
        brs=msg.bitrate_switch,
        error=msg.is_error_frame,
        remote=msg.is_remote_frame,
        dlc=msg.dlc,
        record_size=record_size,
    )


# --------------------------------------------------------------------------- JSON helpers


def stamp(t_ns: int) -> dict[str, int]:
    """Foxglove time {sec, nsec} of wall-clock nanoseconds."""
    sec, nsec = divmod(int(t_ns), 1_000_000_000)
    return {"sec": sec, "nsec": nsec}


def _finite(obj: Any) -> Any:
    """A copy of `obj` with NaN/inf floats replaced by None (strict JSON)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {str(k): _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    if hasattr(obj, "tolist"):  # numpy scalars and arrays
        return _finite(obj.tolist())
    if hasattr(obj, "value") and isinstance(obj.value, (str, int)):  # enums
        return obj.value
    return obj


def dumps(record: Mapping[str, Any]) -> bytes:
    """Strict JSON bytes of a record; NaN/inf become null, numpy values become plain numbers.

    The fast path is one ``json.dumps`` call; the slow path only runs when the
    record holds something plain JSON cannot carry.
    """
    try:
        return json.dumps(record, separators=(",", ":"), allow_nan=False).encode()
    except (ValueError, TypeError):
        return json.dumps(_finite(record), separators=(",", ":"), allow_nan=False, default=str).encode()


_TF_TEMPLATE = (
    '{"timestamp":{"sec":%d,"nsec":%d},"parent_frame_id":"' + PARENT_FRAME + '","child_frame_id":"' + CHILD_FRAME + '",'
    '"translation":{"x":%r,"y":%r,"z":%r},"rotation":{"x":%r,"y":%r,"z":%r,"w":%r}}'
)


def encode_tf(t_ns: int, position: Any, quaternion: Any) -> bytes:
    """foxglove.FrameTransform of a pose: position (m, base frame), quaternion (w, x, y, z)."""
    sec, nsec = divmod(int(t_ns), 1_000_000_000)
    px, py, pz = (float(v) for v in position)
    w, x, y, z = (float(v) for v in quaternion)
    return (_TF_TEMPLATE % (sec, nsec, px, py, pz, x, y, z, w)).encode()


# --------------------------------------------------------------------------- compact encoding (default since 0.2)
#
# Raw frames and the loop's decisions are the bulk of a log (six frames and a
# decision per tick at 1 kHz).  Written as one JSON message each they made
# about 1.1 GB per hour; in the compact encoding each of /can/rx, /can/tx and
# /hexapose/solution gets one message per *block* (at most BLOCK_NS of log
# time, closed early at every chunk end) holding that block's frames or ticks
# as columns.  The messages are ROS 2 CDR (MCAP message encoding "cdr",
# schema encoding "ros2msg"): Foxglove and the independent MCAP readers
# (mcap-ros2-support, the mcap CLI) decode them into named arrays without any
# hexapose code.  docs/log-format.md gives the layout byte by byte.

#: Channel metadata value of LAYOUT_KEY in a compact log.  "compact-2" (since 0.3): the Ticks
#: end with the solve's cost, dof and worst sensor; "compact-1" Ticks stop at age_ns (still read:
#: their cost reads as NaN, dof and worst as NO_CODE).  The CanFrames are the same in both.
COMPACT = "compact-2"
#: Every compact layout the readers read.
COMPACT_LAYOUTS = ("compact-1", "compact-2")
#: Log time one block covers at most (ns); blocks also end at every chunk end (0.25 s).
BLOCK_NS = 250_000_000
#: /hexapose/platform_tf: at most one FrameTransform per this much log time (ns): 20 Hz for the 3D view.
TF_EVERY_NS = 50_000_000
#: Frames (or ticks) one block holds at most.
BLOCK_ROWS = 8192

CAN_FRAMES_NAME = "hexapose/msg/CanFrames"
TICKS_NAME = "hexapose/msg/Ticks"

CAN_FRAMES_MSG = """\
# Raw CAN frames as seen on the bus (/can/rx: received, /can/tx: sent), one
# message per block of up to 0.25 s. Frame k is element k of each array.
uint8 data_width   # bytes per frame in data: 8 (classic CAN) or 64 (CAN FD)
uint64[] t_ns      # kernel receive time (rx) or send time (tx), wall clock, ns
uint32[] id        # arbitration identifier (11 or 29 bits)
uint8[] flags      # bit 0 extended id, 1 FD, 2 bit-rate switch, 3 error frame, 4 remote, 5 error-state indicator
uint8[] dlc        # data length, bytes
uint8[] data       # byte planes: byte j of frame k is data[j * len(t_ns) + k]; zero past dlc
"""

TICKS_MSG = """\
# The daemon loop's decisions (/hexapose/solution), one message per block of
# up to 0.25 s. Tick k is element k of each array.
uint64[] t_ns           # when the tick's pose frames were sent, wall clock, ns
uint32[] tick           # tick number since the daemon started
int32[] sample          # sample counter of the coherent set used; -1: none
uint8[] status_code     # published status: unique=0 ambiguous=1 degenerate=2 inconsistent=3 no_solution=4 stale=5 no_data=6
uint8[] flags           # bit 0 valid, 1 continuity, 2 fresh (a new set solved this tick), 3 a solver result is present
uint8[] solver_status   # status code of the solver's result; 255: none
uint8[] method          # six_angles=1 four_angles=2 three_angles=3 passive_legs=4 lengths_only=5; 255: none
uint32[] solve_ns       # time spent in the solve, ns; 4294967295: none
int64[] latency_ns      # newest input frame receive -> pose sent, ns (t_ns - latency_ns = the set's newest receive time); INT64_MIN: none
uint32[] age_ns         # age of the set at the tick, ns; 4294967295: none
float32[] cost          # the solve's chi2 (weighted residual sum of squares, no unit); NaN: none
uint8[] dof             # its degrees of freedom: measurements - 6 (at most 254); 255: none
uint8[] worst           # the sensor the solver named worst: L1..L9 = 1..9, t1_i = 10 + i, t2_i = 20 + i; 255: none
"""

#: Flag bits of a CanFrames element.
F_EXTENDED, F_FD, F_BRS, F_ERROR, F_REMOTE, F_ESI = 1, 2, 4, 8, 16, 32
#: Flag bits of a Ticks element.
T_VALID, T_CONTINUITY, T_FRESH, T_SOLVED = 1, 2, 4, 8
NO_CODE = 255
NO_U32 = 0xFFFFFFFF
NO_I64 = -(2**63)

_CDR_HEADER = b"\x00\x01\x00\x00"  # CDR, little endian (XCDR1)

ROW_WIDTH = 64
"""Data bytes of every packed frame row (any CAN FD payload fits; a block stores 8 when no frame has more)."""

_ROW_HEAD = struct.Struct("<QIBBxx")
"""A packed frame row: t_ns (uint64), id (uint32), flags, dlc (uint8), 2 bytes zero, then `width` data bytes."""


def row_size(width: int) -> int:
    """Bytes of one packed frame row (16 + width)."""
    return _ROW_HEAD.size + width


def row_dtype(width: int) -> "np.dtype[Any]":
    """numpy dtype of a packed frame row (see :func:`pack_row`)."""
    return np.dtype([("t_ns", "<u8"), ("id", "<u4"), ("flags", "u1"), ("dlc", "u1"), ("_pad", "<u2"), ("data", "u1", (width,))])


def message_flags(msg: Any) -> int:
    """CanFrames flag bits of a python-can ``can.Message``."""
    return (
        (F_EXTENDED if msg.is_extended_id else 0)
        | (F_FD if msg.is_fd else 0)
        | (F_BRS if msg.bitrate_switch else 0)
        | (F_ERROR if msg.is_error_frame else 0)
        | (F_REMOTE if msg.is_remote_frame else 0)
        | (F_ESI if getattr(msg, "error_state_indicator", False) else 0)
    )


def frame_ns(msg: Any, t_ns: int | None = None) -> int:
    """The time (ns) a frame is recorded with: `t_ns` when given, else the message's
    ``timestamp`` (s), else (no timestamp either) now."""
    if t_ns is not None:
        return t_ns
    ts = msg.timestamp
    return int(ts * 1e9 + 0.5) if ts else time.time_ns()


class FramePacker:
    """Packs frames into one record (fixed-size rows) for the recorder's
    ``frames_in`` / ``frames_out``: the daemon adds each frame of a tick, then
    hands ``take()`` over once per tick.

    width: data bytes per row (the recorder takes ROW_WIDTH rows).
    """

    __slots__ = ("width", "_fmt", "_rows")

    def __init__(self, width: int = ROW_WIDTH):
        self.width = int(width)
        self._fmt = struct.Struct(f"<QIBBxx{self.width}s").pack  # 's' pads with zero bytes
        self._rows: list[bytes] = []

    def add(self, t_ns: int, arbitration_id: int, flags: int, dlc: int, data: bytes) -> None:
        """One frame: t_ns wall-clock ns; flags: F_* bits; dlc: data length in bytes."""
        self._rows.append(self._fmt(t_ns, arbitration_id, flags, dlc, data))

    def add_message(self, msg: Any, t_ns: int | None = None) -> None:
        """A ``can.Message``; its time is :func:`frame_ns` of it and `t_ns`."""
        self._rows.append(self._fmt(frame_ns(msg, t_ns), msg.arbitration_id, message_flags(msg), msg.dlc, bytes(msg.data)))

    def add_messages(self, msgs: Iterable[Any], t_ns: int | None = None) -> None:
        """Several frames as :meth:`add_message` would add them one by one (the loop's frames of
        one read or one send: one call, the flag bits and :func:`frame_ns` inlined)."""
        pack = self._fmt
        append = self._rows.append
        for msg in msgs:
            if t_ns is None:
                ts = msg.timestamp
                t = int(ts * 1e9 + 0.5) if ts else time.time_ns()
            else:
                t = t_ns
            fl = ((F_EXTENDED if msg.is_extended_id else 0) | (F_FD if msg.is_fd else 0) | (F_BRS if msg.bitrate_switch else 0)
                  | (F_ERROR if msg.is_error_frame else 0) | (F_REMOTE if msg.is_remote_frame else 0)
                  | (F_ESI if getattr(msg, "error_state_indicator", False) else 0))
            append(pack(t, msg.arbitration_id, fl, msg.dlc, bytes(msg.data)))

    def __len__(self) -> int:
        return len(self._rows)

    def take(self) -> bytes:
        """The rows added since the last take, as one record (b"" when none)."""
        rows, self._rows = self._rows, []
        return b"".join(rows)


def pack_row(t_ns: int, arbitration_id: int, flags: int, dlc: int, data: bytes, width: int) -> bytes:
    """One packed frame row (see :class:`FramePacker`)."""
    return _ROW_HEAD.pack(t_ns, arbitration_id, flags, dlc) + bytes(data[:width]).ljust(width, b"\0")


class _Cdr:
    """A tiny XCDR1 little-endian writer (alignment relative to the body, after the 4-byte header)."""

    def __init__(self) -> None:
        self.parts: list[bytes] = [_CDR_HEADER]
        self.pos = 0

    def _align(self, n: int) -> None:
        pad = -self.pos % n
        if pad:
            self.parts.append(b"\0" * pad)
            self.pos += pad

    def u8(self, v: int) -> None:
        self.parts.append(bytes((v,)))
        self.pos += 1

    def seq(self, arr: np.ndarray, dtype: str) -> None:
        a = np.ascontiguousarray(arr, dtype=dtype)
        self._align(4)
        self.parts.append(struct.pack("<I", a.size))
        self.pos += 4
        if a.size:
            self._align(a.dtype.itemsize)
            b = a.tobytes()
            self.parts.append(b)
            self.pos += len(b)

    def bytes(self) -> bytes:
        return b"".join(self.parts)


class _CdrReader:
    def __init__(self, buf: Any, what: str):
        self.buf = memoryview(buf)
        if len(self.buf) < 4 or bytes(self.buf[:2]) != b"\x00\x01":
            raise ValueError(f"{what}: not little-endian CDR")
        self.pos = 0
        self.base = 4
        self.what = what

    def _align(self, n: int) -> None:
        self.pos += -self.pos % n

    def u8(self) -> int:
        p = self.base + self.pos
        if p >= len(self.buf):
            raise ValueError(f"{self.what}: cut short")
        self.pos += 1
        return self.buf[p]

    def seq(self, dtype: str, count: int | None = None, copy: bool = True) -> np.ndarray:
        self._align(4)
        p = self.base + self.pos
        if p + 4 > len(self.buf):
            raise ValueError(f"{self.what}: cut short")
        (n,) = struct.unpack_from("<I", self.buf, p)
        self.pos += 4
        dt = np.dtype(dtype)
        if count is not None and n != count:
            raise ValueError(f"{self.what}: array of {n} elements where {count} were expected")
        if n:
            self._align(dt.itemsize)
        p = self.base + self.pos
        end = p + n * dt.itemsize
        if end > len(self.buf):
            raise ValueError(f"{self.what}: array of {n} elements runs past the message")
        self.pos += n * dt.itemsize
        a = np.frombuffer(self.buf[p:end], dt)
        return a.copy() if copy else a


def encode_frames_block(rows: bytes, row_width: int = ROW_WIDTH) -> tuple[int, int, bytes]:
    """One CanFrames message from packed rows of `row_width` data bytes; returns (count, first
    t_ns, message bytes).  The message's data_width is 8 when no frame has more, else 64."""
    a = np.frombuffer(rows, row_dtype(row_width))
    width = 8 if not len(a) or int(a["dlc"].max()) <= 8 else 64
    w = _Cdr()
    w.u8(width)
    w.seq(a["t_ns"], "<u8")
    w.seq(a["id"], "<u4")
    w.seq(a["flags"], "u1")
    w.seq(a["dlc"], "u1")
    data = a["data"][:, :width] if width <= row_width else np.pad(a["data"], ((0, 0), (0, width - row_width)))
    if len(a):
        dl = np.minimum(a["dlc"], width)
        if (dl < width).any():  # zero past the dlc (a packer pads with zeros; a raw row may not)
            data = np.where(np.arange(width)[None, :] < dl[:, None], data, 0).astype(np.uint8)
    w.seq(np.ascontiguousarray(data.T).ravel(), "u1")
    return len(a), int(a["t_ns"][0]) if len(a) else 0, w.bytes()


def decode_frames_block(buf: Any) -> dict[str, np.ndarray]:
    """Columns of one CanFrames message: t_ns (int64), id (int64), flags, dlc (int64), data (n, width) uint8."""
    r = _CdrReader(buf, CAN_FRAMES_NAME)
    width = r.u8()
    t = r.seq("<u8", copy=False)
    n = len(t)
    fid = r.seq("<u4", n, copy=False)
    flags = r.seq("u1", n)
    dlc = r.seq("u1", n, copy=False)
    planes = r.seq("u1", n * width, copy=False)
    return {  # every array a copy: the buffer may be a chunk buffer that is reused
        "t_ns": t.astype(np.int64),
        "id": fid.astype(np.int64),
        "flags": flags,
        "dlc": dlc.astype(np.int64),
        "data": planes.reshape(width, n).T.copy(),
    }


# Many blocks at once.  A reader of a whole log meets one block per topic per chunk;
# decode_frames_block's dozen numpy calls per block cost more than the frames in it.
# The readers instead check each block's shape in plain Python (seq_block_count:
# a few integer reads), copy its bytes into one buffer, and decode every block of
# the topic together (decode_seq_blocks, decode_frames_blocks): one gather per
# column, whatever the number of blocks.  The element positions follow from the
# counts alone (XCDR1: each sequence length 4-aligned, its elements aligned to
# their size, relative to the body after the 4-byte header).

_U32 = struct.Struct("<I")


def seq_block_count(buf: Any, itemsizes: tuple[int, ...], head: int = 0, per_element: tuple[int, ...] | None = None) -> int | None:
    """The element count n of a CDR message made of `head` bytes of scalars followed by
    sequences of `itemsizes`-byte elements, sequence i holding n * per_element[i]
    elements (per_element None: all n), or None when `buf` is not exactly that
    (cut short, another count, not little-endian CDR): its own decoder then says why.

    For CanFrames: head 1 (data_width), per_element (1, 1, 1, 1, data_width)."""
    size = len(buf)
    if size < 8 + head or buf[0] != 0 or buf[1] != 1:
        return None
    rel = head
    n = -1
    for j, s in enumerate(itemsizes):
        rel += -rel % 4
        if 8 + rel > size:
            return None
        (count,) = _U32.unpack_from(buf, 4 + rel)
        rel += 4
        if n < 0:
            n = count
            if per_element is not None and per_element[0] != 1:
                return None
        elif count != n * (per_element[j] if per_element is not None else 1):
            return None
        if count:
            rel += -rel % s
        rel += count * s
    return n if 4 + rel <= size else None


def seq_offsets(starts: np.ndarray, counts: np.ndarray, itemsizes: tuple[int, ...], head: int = 0, per_element: np.ndarray | None = None) -> list[np.ndarray]:
    """Byte offset of the first element of each sequence of each message (see
    :func:`seq_block_count`) starting at `starts` with `counts` elements: one (B,)
    array per sequence.  per_element: (B, len(itemsizes)) multipliers of the counts."""
    starts = np.asarray(starts, np.int64)
    counts = np.asarray(counts, np.int64)
    rel = np.full(len(starts), head, np.int64)
    out = []
    for j, s in enumerate(itemsizes):
        c = counts if per_element is None else counts * per_element[:, j]
        rel = rel + (-rel % 4) + 4
        if s > 1:
            rel = np.where(c > 0, rel + (-rel % s), rel)
        out.append(starts + 4 + rel)
        rel = rel + c * s
    return out


def gather_column(buf: Any, first: np.ndarray, counts: np.ndarray, dtype: str) -> np.ndarray:
    """The elements of one sequence of many messages, concatenated: message b's `counts[b]`
    elements of `dtype` start at byte `first[b]` of `buf` (unaligned is fine)."""
    dt = np.dtype(dtype)
    total = int(counts.sum())
    if not total:
        return np.zeros(0, dt)
    s = dt.itemsize
    before = np.cumsum(counts) - counts
    pos = np.repeat(np.asarray(first, np.int64) - s * before, counts) + s * np.arange(total, dtype=np.int64)
    if s == 1:
        return np.frombuffer(buf, dt)[pos]
    view = np.ndarray((len(buf) - s + 1,), dtype=dt, buffer=buf, offset=0, strides=(1,))  # element i = bytes i .. i+s-1
    return view[pos]


def decode_seq_blocks(buf: Any, starts: np.ndarray, counts: np.ndarray, columns: tuple[tuple[str, str], ...]) -> dict[str, np.ndarray]:
    """Columns (name -> concatenated elements) of many messages of sequences `columns`
    (name, element dtype), each of `counts[b]` elements, the messages at byte `starts`
    of `buf`, each checked with :func:`seq_block_count`."""
    counts = np.asarray(counts, np.int64)
    firsts = seq_offsets(starts, counts, tuple(np.dtype(dt).itemsize for _, dt in columns))
    return {name: gather_column(buf, first, counts, dt) for (name, dt), first in zip(columns, firsts)}


_FRAME_SIZES = (8, 4, 1, 1, 1)


def frames_block_shape(buf: Any) -> tuple[int, int] | None:
    """(data_width, frame count) of a well-formed CanFrames message, None when it is not
    (:func:`decode_frames_block` then says why)."""
    if len(buf) < 5:
        return None
    width = buf[4]
    n = seq_block_count(buf, _FRAME_SIZES, 1, (1, 1, 1, 1, width))
    return None if n is None else (width, n)


def decode_frames_blocks(buf: Any, starts: np.ndarray, widths: np.ndarray, counts: np.ndarray) -> dict[str, np.ndarray]:
    """The columns of many CanFrames messages of `buf` (at byte `starts`, each of
    :func:`frames_block_shape` (widths[b], counts[b])), concatenated in the order given:
    what :func:`decode_frames_block` gives for each, with data (N, max(widths)) zero past
    a block's width."""
    counts = np.asarray(counts, np.int64)
    widths = np.asarray(widths, np.int64)
    mult = np.ones((len(counts), len(_FRAME_SIZES)), np.int64)
    mult[:, 4] = widths
    t, fid, flags, dlc, planes = seq_offsets(starts, counts, _FRAME_SIZES, 1, mult)
    width = int(widths.max()) if len(widths) else 8
    raw = np.frombuffer(buf, np.uint8)
    parts = []
    for p, w, n in zip(planes.tolist(), widths.tolist(), counts.tolist()):
        if n:
            block = raw[p : p + w * n].reshape(w, n).T  # byte planes -> (n, w), copied by the concatenation
            parts.append(block if w == width else np.pad(block, ((0, 0), (0, width - w))))
    return {
        "t_ns": gather_column(buf, t, counts, "<u8").astype(np.int64),
        "id": gather_column(buf, fid, counts, "<u4").astype(np.int64),
        "flags": gather_column(buf, flags, counts, "u1"),
        "dlc": gather_column(buf, dlc, counts, "u1").astype(np.int64),
        "data": np.concatenate(parts) if parts else np.zeros((0, width), np.uint8),
    }


#: Columns of a compact-1 Ticks message: name, CDR element type.
TICK_COLUMNS_1: tuple[tuple[str, str], ...] = (
    ("t_ns", "<u8"), ("tick", "<u4"), ("sample", "<i4"), ("status_code", "u1"), ("flags", "u1"),
    ("solver_status", "u1"), ("method", "u1"), ("solve_ns", "<u4"), ("latency_ns", "<i8"), ("age_ns", "<u4"),
)
#: The columns compact-2 adds after them (the solve's chi2, its degrees of freedom, the worst sensor).
TICK_COLUMNS_2: tuple[tuple[str, str], ...] = (("cost", "<f4"), ("dof", "u1"), ("worst", "u1"))
#: Columns of a Ticks message as written (compact-2) and as decoded from either layout.
TICK_COLUMNS: tuple[tuple[str, str], ...] = TICK_COLUMNS_1 + TICK_COLUMNS_2

WORST_NAMES = {v: k for k, v in WORST_CODES.items()}


def solution_dof(sol: Mapping[str, Any]) -> int | None:
    """Degrees of freedom of a solver result (``Solution.to_dict()``): its measurements minus the
    pose's 6, from "dof" when the record carries it, else from its residuals; None when neither."""
    d = sol.get("dof")
    if isinstance(d, int):
        return d
    res = sol.get("residuals")
    return len(res) - 6 if isinstance(res, Mapping) else None


def _u32_ns(seconds: Any) -> int:
    if seconds is None or not isinstance(seconds, (int, float)) or not math.isfinite(seconds):
        return NO_U32
    return min(NO_U32 - 1, max(0, int(round(seconds * 1e9))))


def tf_due(t_ns: int, last_ns: int) -> bool:
    """Whether a FrameTransform at log time `t_ns` is due, the last one written at `last_ns`
    (at most one each :data:`TF_EVERY_NS`)."""
    return t_ns - last_ns >= TF_EVERY_NS


def tick_values(t_ns: int, tick: int, sample: int | None, status_code: int, *, valid: bool, continuity: bool, fresh: bool,
                solved: bool, solver_status: str | None = None, method: str | None = None, cost: float = math.nan,
                dof: int | None = None, worst: str | None = None, solve_time_s: float | None = None,
                latency_ns: int | None = None, age_s: float | None = None) -> tuple[Any, ...]:
    """The Ticks row of one tick (values of :data:`TICK_COLUMNS`, ints but the float cost): the
    one place where a tick's decision becomes its row (codes, flag bits, the "none" values).

    t_ns: log time (ns, wall clock); latency_ns: t_ns minus the set's newest receive time, None
    when no set was solved; solve_time_s, age_s: seconds, None when not known; solved: the tick
    ran the solver (then solver_status, method, cost (NaN: none), dof and worst describe it; a
    worst name outside the table is not kept)."""
    fl = (T_VALID if valid else 0) | (T_CONTINUITY if continuity else 0) | (T_FRESH if fresh else 0)
    s_status = m = d = w = NO_CODE
    c = math.nan
    if solved:
        fl |= T_SOLVED
        s_status = STATUS_CODES.get(str(solver_status), NO_CODE)
        m = METHOD_CODES.get(str(method), NO_CODE)
        c = float(cost)
        if dof is not None:
            d = min(NO_CODE - 1, max(0, dof))
        if worst:
            w = WORST_CODES.get(str(worst), NO_CODE)
    return (
        int(t_ns), int(tick) & 0xFFFFFFFF, -1 if sample is None else int(sample), status_code & 0xFF, fl,
        s_status, m, _u32_ns(solve_time_s), NO_I64 if latency_ns is None else int(latency_ns), _u32_ns(age_s),
        c, d, w,
    )


def tick_row(t_ns: int, record: Mapping[str, Any], set_ns: int | None = None) -> tuple[Any, ...]:
    """:func:`tick_values` of one solution record (shape :data:`SOLUTION_SCHEMA`); `set_ns`: the
    set's newest receive time (ns) when the tick solved a set, which makes latency_ns exact.
    cost, dof and worst come from the solver's result in ``record["solution"]`` (its "cost",
    "residuals" or "dof", and "worst")."""
    sol = record.get("solution")
    solved = type(sol) is dict or isinstance(sol, Mapping)  # the dict first: typing's isinstance was a fifth of a row
    cost = math.nan
    dof = None
    if solved:
        assert sol is not None
        c = sol.get("cost")
        if isinstance(c, (int, float)):
            cost = float(c)  # NaN stays NaN: no cost
        dof = solution_dof(sol)
    if set_ns is not None:
        latency: int | None = int(t_ns) - int(set_ns)
    else:
        lat = record.get("latency_s")
        latency = int(round(lat * 1e9)) if isinstance(lat, (int, float)) and math.isfinite(lat) else None
    code = record.get("status_code")
    if not isinstance(code, int):
        code = STATUS_CODES.get(str(record.get("status")), NO_CODE)
    return tick_values(
        t_ns, record.get("tick") or 0, record.get("sample"), code, valid=bool(record.get("valid")),
        continuity=bool(record.get("continuity")), fresh=bool(record.get("fresh")), solved=solved,
        solver_status=sol.get("status") if solved else None, method=sol.get("method") if solved else None,  # type: ignore[union-attr]
        cost=cost, dof=dof, worst=sol.get("worst") if solved else None,  # type: ignore[union-attr]
        solve_time_s=record.get("solve_time_s"), latency_ns=latency, age_s=record.get("age_s"),
    )


#: One Ticks row packed as the recorder carries it between the daemon and its writer (the
#: columns of :data:`TICK_COLUMNS` in order, little-endian, no padding), and the numpy dtype that
#: reads many of them at once.
TICK_ROW = struct.Struct("<" + "".join({"<u8": "Q", "<u4": "I", "<i4": "i", "u1": "B", "<i8": "q", "<f4": "f"}[dt] for _, dt in TICK_COLUMNS))
TICK_ROW_DTYPE = np.dtype([(name, dt) for name, dt in TICK_COLUMNS])
_F32_MAX = float(np.finfo(np.float32).max)


def pack_tick(row: tuple[Any, ...]) -> bytes:
    """A :func:`tick_values` row packed (:data:`TICK_ROW`); a cost beyond float32 becomes +-inf,
    as the Ticks column would store it."""
    cost = row[10]
    if not -_F32_MAX <= cost <= _F32_MAX and cost == cost:
        row = (*row[:10], math.copysign(math.inf, cost), *row[11:])
    return TICK_ROW.pack(*row)


def encode_ticks_block(rows: Sequence[tuple[Any, ...]] | bytes, columns: tuple[tuple[str, str], ...] = TICK_COLUMNS) -> bytes:
    """One Ticks message (compact-2) from :func:`tick_values` rows, or from the same rows packed
    back to back (:func:`pack_tick`).  `columns`: TICK_COLUMNS_1 writes a compact-1 message (the
    first ten values of each row), for tests of the old layout."""
    w = _Cdr()
    if isinstance(rows, (bytes, bytearray, memoryview)):
        packed = np.frombuffer(rows, TICK_ROW_DTYPE)
        for name, dt in columns:
            w.seq(packed[name], dt)
        return w.bytes()
    cols = list(zip(*rows)) if rows else [()] * len(columns)
    for (_name, dt), col in zip(columns, cols):
        w.seq(np.asarray(col, dtype=np.dtype(dt).newbyteorder("=") if dt != "u1" else np.uint8), dt)
    return w.bytes()


def decode_ticks_block(buf: Any) -> dict[str, np.ndarray]:
    """Columns of one Ticks message of either layout, by the names of TICK_COLUMNS: a compact-1
    message (nothing after age_ns) gives cost NaN and dof, worst NO_CODE."""
    r = _CdrReader(buf, TICKS_NAME)
    out: dict[str, np.ndarray] = {}
    n: int | None = None
    for name, dt in TICK_COLUMNS_1:
        out[name] = r.seq(dt, n)
        n = len(out[name])
    assert n is not None
    r._align(4)
    if r.base + r.pos + 4 <= len(r.buf):  # compact-2 (a writer may pad the end to 4 bytes: fewer than a length)
        for name, dt in TICK_COLUMNS_2:
            out[name] = r.seq(dt, n)
    else:
        out["cost"] = np.full(n, np.nan, np.float32)
        out["dof"] = np.full(n, NO_CODE, np.uint8)
        out["worst"] = np.full(n, NO_CODE, np.uint8)
    return out


STATUS_NAMES = {v: k for k, v in STATUS_CODES.items()}
METHOD_NAMES = {v: k for k, v in METHOD_CODES.items()}


def tick_records(cols: Mapping[str, np.ndarray]) -> list[tuple[int, dict[str, Any]]]:
    """(t_ns, record) of decoded Ticks columns, in the shape of :data:`SOLUTION_SCHEMA` (no pose:
    the published pose is in the /can/tx frames and, per block, on /hexapose/platform_tf)."""
    out = []
    for t, tick, sample, code, fl, ss, m, sv, lat, age, cost, dof, worst in zip(*(cols[k].tolist() for k, _ in TICK_COLUMNS)):
        rec: dict[str, Any] = {
            "timestamp": stamp(t), "tick": tick, "sample": None if sample < 0 else sample,
            "status": STATUS_NAMES.get(code, str(code)), "status_code": code,
            "valid": bool(fl & T_VALID), "continuity": bool(fl & T_CONTINUITY), "fresh": bool(fl & T_FRESH), "pose": None,
            "solve_time_s": None if sv == NO_U32 else sv / 1e9,
            "latency_s": None if lat == NO_I64 else lat / 1e9,
            "age_s": None if age == NO_U32 else age / 1e9,
        }
        if fl & T_SOLVED:
            rec["solution"] = {
                "status": STATUS_NAMES.get(ss), "method": METHOD_NAMES.get(m), "pose": None,
                "cost": cost if math.isfinite(cost) else None, "dof": None if dof == NO_CODE else dof,
                "worst": None if worst == NO_CODE else WORST_NAMES.get(worst, str(worst)),
            }
        out.append((t, rec))
    return out


def tick_record_of(row: bytes, pose: tuple[Iterable[float], Iterable[float]] | None = None) -> dict[str, Any]:
    """The solution record (:data:`SOLUTION_SCHEMA`) of one packed Ticks row (:func:`pack_tick`),
    with `pose` ((position, quaternion) or None) as its pose."""
    packed = np.frombuffer(row, TICK_ROW_DTYPE, count=1)
    _, rec = tick_records({name: packed[name] for name, _ in TICK_COLUMNS})[0]
    if pose is not None:
        rec["pose"] = {"position": [float(x) for x in pose[0]], "quaternion": [float(x) for x in pose[1]]}
    return rec


#: topic -> the schema of its compact encoding.
COMPACT_SCHEMAS: dict[str, str] = {TOPIC_RX: CAN_FRAMES_NAME, TOPIC_TX: CAN_FRAMES_NAME, TOPIC_SOLUTION: TICKS_NAME}


def is_compact(channel: Any, schema: Any) -> bool:
    """True when a channel of a log holds compact blocks (CDR CanFrames or Ticks)."""
    return channel is not None and channel.message_encoding == "cdr" and schema is not None and schema.name in (CAN_FRAMES_NAME, TICKS_NAME)
