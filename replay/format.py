"""The hexapose MCAP log format: topics, their JSON Schemas and the encoders.

Every topic is JSON-encoded (MCAP ``message_encoding = "json"``) with a JSON
Schema registered for it (``schema encoding = "jsonschema"``).  Foxglove reads
that pair natively (raw-message, plot and 3D panels), the Python standard
library writes and reads it (no code generation, no .proto files to ship), and
a person can read a record with ``mcap cat --json``.  Protobuf would be
smaller, but CAN payloads and poses are small anyway and the chunks are
zstd-compressed.

Times: the MCAP ``log_time`` and ``publish_time`` of every message are integer
nanoseconds on the wall clock (``time.time_ns()``, the clock the kernel uses
for SocketCAN receive timestamps), and each record repeats its time as
``timestamp = {"sec", "nsec"}`` (Foxglove's time type).

Raw CAN frames use a **fixed layout**: numbers right-aligned in fixed-width
fields, booleans padded to five characters and the record padded with
trailing spaces to one length per channel (JSON allows whitespace there).
Every frame record of a channel then has the same byte length and the same
field columns, so replay parses whole chunks at once with numpy instead of
calling ``json.loads`` 20,000 times per second of log.  Any JSON reader
reads the records as ordinary JSON.
"""

from __future__ import annotations

import json
import math
from typing import Any, Mapping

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
    if hasattr(obj, "value") and isinstance(getattr(obj, "value"), (str, int)):  # enums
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
