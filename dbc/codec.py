"""CAN frame codec: the DBC's frames <-> hexapose values, on the hot path.

The DBC (``dbc/hexapose.dbc``, classic CAN 2.0; ``dbc/hexapose_fd.dbc``, CAN FD)
is the single source of truth.  :meth:`Codec.from_dbc` loads it strictly with
cantools, checks every rule hexapose relies on (below) and compiles each
message into integer shift/mask/scale tables, so that decoding a frame is one
``int.from_bytes`` plus a few shifts (no cantools call per frame).

API (the daemon, simulator and replay use it)::

    codec = Codec.from_dbc(path=None, fd=False)   # default: the shipped DBC
    codec.input_ids          # frozenset[int]: identifiers of every input frame (kernel filters)
    codec.sample_modulus     # 256 (classic) / 65536 (FD): the input sample counter wraps here
    frame = codec.decode(msg)     # SensorFrame or None (rejected); never raises on a bad frame
    codec.rejects            # Counter[(arbitration_id, reason)] of rejected frames
    codec.accepted           # Counter[arbitration_id] of accepted input frames
    codec.events             # Counter[(arbitration_id, "counter_jump")]: accepted, but frames were lost
    codec.encode_outputs(pose, valid=..., status=..., method=..., ...) -> list[can.Message]
    codec.encode_heartbeat(state=..., uptime_s=..., ...) -> can.Message
    codec.encode_inputs(sample, values) -> list[can.Message]       # the sensor side (simulator)
    codec.encode_message(name, values, counter=...) -> can.Message # any DBC message (tests, faults)
    codec.decode_message(msg) -> DecodedFrame | None               # any DBC message, CRC checked
    codec.encode_errors      # Counter[(message, signal)] of values that did not fit their signal

Decode checks, in this order, each failure counted in ``rejects`` under one
reason (REJECT_REASONS): ``error_frame``, ``remote_frame``, ``unknown_id``
(not an input identifier of the DBC, or an extended identifier),
``frame_format`` (CAN FD frame on the classic profile or the reverse), ``dlc``
(data length differs from the DBC), ``crc``, ``counter_repeat`` (same sample
counter as the previous frame of that identifier: a stuck or replaying
transmitter), ``range`` (a raw value outside the DBC's [min|max]).  A counter
that advances by more than one (frames lost, a sensor node restarted) is
accepted and counted in ``events`` as ``counter_jump``; the stream re-syncs on
it.  At most MAX_UNKNOWN_IDS distinct identifiers that are not in the DBC are
counted separately; further ones are counted under arbitration_id -1, so a
flood of random identifiers cannot grow memory.

Frame protection (named in the DBC comments and README): byte 0 of every frame
is CRC-8/SAE-J1850 (AUTOSAR ``Crc_CalculateCRC8``: polynomial 0x1D, init 0xFF,
final XOR 0xFF, not reflected) over the identifier as two bytes big-endian,
then payload bytes 1..DLC-1.  Check value: crc8_sae_j1850(b"123456789") = 0x4B.

Values are SI units: lengths L1..L9 in metres, angles t1_i / t2_i in radians
(README "Conventions").  A raw value named "SNA" in the DBC's value table means
"no reading": the name is then absent from ``SensorFrame.values``.

Quantisation of the outputs (rounded to nearest): position 1 um per count
(|error| <= 0.5 um, range +-8 m); quaternion components 1.25e-7 per count
(rotation error <= 0.25 urad, range +-1); cost 0.01 (saturates at 655.34).
Strict encode: a value that does not fit its signal (out of range, NaN) is sent
as SNA, counted in ``encode_errors`` and, for the pose, flags the status frame
(``EncodeError`` = 1, ``Valid`` = 0): it is never published as valid.
"""

from __future__ import annotations

import math
import re
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType
from typing import Any, Iterable, Mapping, Sequence

import can

from hexapose.solvers.codes import METHOD_CODES, STATUS_CODES
from hexapose.solvers.errors import ConfigError

REJECT_REASONS = ("error_frame", "remote_frame", "unknown_id", "frame_format", "dlc", "crc", "counter_repeat", "range")
"""Every reason a frame can be rejected for (keys of :attr:`Codec.rejects`)."""

EVENT_REASONS = ("counter_jump",)
"""Anomalies of accepted frames (keys of :attr:`Codec.events`)."""

MAX_UNKNOWN_IDS = 256
"""Distinct identifiers outside the DBC counted separately before lumping them under -1."""

_MEAS_RE = re.compile(r"^(L[1-9]|t[12]_[1-6])$")
POSE_SIGNALS = ("PosX", "PosY", "PosZ", "QuatW", "QuatX", "QuatY", "QuatZ")

# ----------------------------------------------------------------------------- CRC


def _crc8_table(poly: int) -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ poly) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


CRC8_POLY = 0x1D
CRC8_INIT = 0xFF
CRC8_XOROUT = 0xFF
_CRC_TABLE = _crc8_table(CRC8_POLY)
_new = object.__new__


def crc8_sae_j1850(data: bytes | bytearray | Iterable[int], init: int = CRC8_INIT) -> int:
    """CRC-8/SAE-J1850 (poly 0x1D, init 0xFF, xorout 0xFF, not reflected).  b"123456789" -> 0x4B."""
    crc = init
    t = _CRC_TABLE
    for b in data:
        crc = t[crc ^ b]
    return crc ^ CRC8_XOROUT


def _id_prefix(frame_id: int, extended: bool = False) -> bytes:
    return frame_id.to_bytes(4 if extended else 2, "big")


def frame_crc(frame_id: int, data: bytes | bytearray, extended: bool = False) -> int:
    """The CRC byte hexapose puts in byte 0 of frame `frame_id` whose payload is `data` (byte 0 ignored)."""
    return crc8_sae_j1850(_id_prefix(frame_id, extended) + bytes(data[1:]))


def new_message(timestamp: float, arbitration_id: int, data: bytearray, is_fd: bool, brs: bool, is_extended_id: bool = False,
                is_remote_frame: bool = False, is_error_frame: bool = False, channel: Any = None, is_rx: bool = True,
                esi: bool = False, dlc: int | None = None) -> can.Message:
    """``can.Message(timestamp=..., arbitration_id=..., data=data, is_fd=..., bitrate_switch=...,
    ...)`` with every slot set directly and no checks (its __init__ was a third of encoding a
    frame); `dlc` defaults to ``len(data)``.  `data` is used as given, not copied."""
    m = _new(can.Message)
    m.timestamp = timestamp
    m.arbitration_id = arbitration_id
    m.is_extended_id = is_extended_id
    m.is_remote_frame = is_remote_frame
    m.is_error_frame = is_error_frame
    m.channel = channel
    m.is_fd = is_fd
    m.is_rx = is_rx
    m.bitrate_switch = brs
    m.error_state_indicator = esi
    m.data = data
    m.dlc = len(data) if dlc is None else dlc
    return m


# ----------------------------------------------------------------------------- layout


@dataclass(frozen=True, slots=True)
class FieldLayout:
    """One signal compiled from the DBC: value = raw * scale + offset.

    shift/mask address the raw bits in ``int.from_bytes(data, "little")``;
    sign is the sign bit (0 = unsigned); lo/hi the raw range from the DBC's
    [min|max]; sna the raw value named "SNA" (None if the signal has none).
    """

    name: str
    shift: int
    length: int
    mask: int
    sign: int
    scale: float
    offset: float
    lo: int
    hi: int
    sna: int | None
    unit: str
    choices: Mapping[int, str]
    div: float = 1.0  # 1 / scale (an exact integer for decimal scales): value = raw / div + offset

    def to_raw(self, value: float) -> int | None:
        """Raw integer for a physical value, or None if it does not fit (NaN, out of range)."""
        if value is None or not math.isfinite(value):
            return None
        raw = round((value - self.offset) * self.div)
        if raw < self.lo or raw > self.hi or raw == self.sna:
            return None
        return raw


@dataclass(frozen=True, slots=True)
class FrameLayout:
    """One DBC message compiled for the codec."""

    name: str
    frame_id: int
    length: int
    is_fd: bool
    brs: bool
    cycle_time_ms: int | None
    senders: tuple[str, ...]
    crc_init: int  # CRC register after the identifier bytes
    counter: FieldLayout
    fields: tuple[FieldLayout, ...]  # every signal except CRC and Counter
    measurements: tuple[FieldLayout, ...]  # the L*/t*_* subset (inputs)

    @property
    def is_input(self) -> bool:
        return bool(self.measurements)

    def field(self, name: str) -> FieldLayout:
        for f in self.fields:
            if f.name == name:
                return f
        if name == "Counter":
            return self.counter
        raise KeyError(f"{self.name} has no signal {name!r}")


@dataclass(frozen=True)
class SensorFrame:
    """One accepted input frame.

    sample: the sample counter of its sampling instant (0 .. sample_modulus-1).
    timestamp: the receive timestamp of the can.Message (seconds, bus clock).
    values: measurement name ("L1".."L9", "t1_i", "t2_i") -> SI value (m, rad);
        readings sent as SNA are absent.
    message: the DBC message name.
    """

    sample: int
    timestamp: float
    arbitration_id: int
    values: dict[str, float]
    message: str = ""


def _sensor_frame(sample: int, timestamp: float, arbitration_id: int, values: dict[str, float], message: str) -> SensorFrame:
    """SensorFrame(...) without the frozen dataclass's one ``object.__setattr__`` per field
    (decode's hot path: about half the cost of building the frame)."""
    f = _new(SensorFrame)
    f.__dict__.update(sample=sample, timestamp=timestamp, arbitration_id=arbitration_id, values=values, message=message)
    return f


@dataclass(frozen=True, slots=True)
class DecodedFrame:
    """Any DBC message decoded by :meth:`Codec.decode_message`: physical values, SNA -> None."""

    name: str
    frame_id: int
    counter: int
    timestamp: float
    values: dict[str, float | None]


# ----------------------------------------------------------------------------- codec


class Codec:
    """Compiled DBC codec.  Build with :meth:`from_dbc`.  Not thread-safe (one per thread)."""

    def __init__(self, layouts: Sequence[FrameLayout], *, fd: bool, source: str = "<layouts>"):
        self.fd = fd
        self.source = source
        self.messages: dict[str, FrameLayout] = {m.name: m for m in layouts}
        self.by_id: dict[int, FrameLayout] = {m.frame_id: m for m in layouts}
        inputs = [m for m in layouts if m.is_input]
        self._inputs: dict[int, FrameLayout] = {m.frame_id: m for m in inputs}
        self.input_ids: frozenset[int] = frozenset(self._inputs)
        widths = {m.counter.length for m in inputs}
        if len(widths) != 1:
            raise ConfigError(f"input messages must share one sample-counter width, found {sorted(widths)}", file=source)
        self.sample_modulus: int = 1 << widths.pop()
        # measurement name -> input message carrying it
        self.measurement_message: dict[str, str] = {}
        for m in inputs:
            for f in m.measurements:
                if f.name in self.measurement_message:
                    raise ConfigError(f"measurement {f.name} is carried by both {self.measurement_message[f.name]} and {m.name}", file=source)
                self.measurement_message[f.name] = m.name
        self.pose_messages: tuple[FrameLayout, ...] = tuple(m for m in layouts if any(f.name in POSE_SIGNALS for f in m.fields))
        status = [m for m in layouts if any(f.name == "SolStatus" for f in m.fields)]
        heartbeat = [m for m in layouts if any(f.name == "UptimeS" for f in m.fields)]
        if len(status) != 1 or len(heartbeat) != 1:
            raise ConfigError("the DBC needs exactly one status message (signal SolStatus) and one heartbeat (signal UptimeS)", file=source)
        self.status_message: FrameLayout = status[0]
        self.heartbeat_message: FrameLayout = heartbeat[0]
        have = {f.name for m in self.pose_messages for f in m.fields}
        missing = [s for s in POSE_SIGNALS if s not in have]
        if missing:
            raise ConfigError(f"the DBC has no output signal(s) {missing}", file=source)
        # looked up once (encode_outputs names the signal when it is missing, as before)
        st_fields = {f.name: f for f in self.status_message.fields}
        self._cost_field: FieldLayout | None = st_fields.get("Cost")
        self._input_sample_mask: int | None = (1 << st_fields["InputSample"].length) - 1 if "InputSample" in st_fields else None
        self.status_codes: dict[str, int] = {v: k for k, v in self.status_message.field("SolStatus").choices.items()}
        self.method_codes: dict[str, int] = {v: k for k, v in self.status_message.field("Method").choices.items()}
        self.worst_codes: dict[str, int] = {v: k for k, v in self.status_message.field("Worst").choices.items()}
        self.state_codes: dict[str, int] = {v: k for k, v in self.heartbeat_message.field("State").choices.items()}
        for table, names, sig in (
            (self.status_codes, tuple(STATUS_CODES), "SolStatus"),
            (self.method_codes, ("none", *METHOD_CODES), "Method"),
            (self.state_codes, ("starting", "running", "degraded", "stopping", "fault"), "State"),
        ):
            lacking = [n for n in names if n not in table]
            if lacking:
                raise ConfigError(f"value table of {sig} lacks {lacking}", file=source, key=sig)

        self.rejects: Counter[tuple[int, str]] = Counter()
        self.accepted: Counter[int] = Counter()
        self.events: Counter[tuple[int, str]] = Counter()
        self.encode_errors: Counter[tuple[str, str]] = Counter()
        self._unknown_seen: set[int] = set()
        self._last_counter: dict[int, int] = {}
        self._out_counter = 0
        self._hb_counter = 0

    @property
    def input_layouts(self) -> Mapping[int, FrameLayout]:
        """Identifier -> compiled layout of every input message (read-only view for batch decoders)."""
        return MappingProxyType(self._inputs)

    # ------------------------------------------------------------------ construction

    @classmethod
    def from_dbc(cls, path: str | Path | None = None, fd: bool = False) -> "Codec":
        """Load and check a DBC.  Default: the shipped ``hexapose.dbc`` (``hexapose_fd.dbc`` if fd).

        Raises ConfigError naming the file (and message/signal) when the DBC
        breaks a rule: parse error, duplicate identifier or name, a message that
        is not all-FD / all-classic as asked, a signal that is big-endian,
        multiplexed or float, byte 0 not ``CRC``, no 8/16-bit ``Counter`` at bit
        8, a missing output signal or value table.
        """
        import cantools

        if path is None:
            from hexapose.dbc import path as dbc_path

            path = dbc_path("hexapose_fd.dbc" if fd else "hexapose.dbc")
        path = Path(path)
        try:
            text = path.read_text(encoding="utf-8")
        except OSError as exc:
            raise ConfigError(f"cannot read DBC: {exc.strerror or exc}", file=path) from exc
        except UnicodeDecodeError as exc:
            raise ConfigError(f"not a DBC: not UTF-8 text (byte {exc.start}); a binary file?", file=path) from exc
        # cantools only warns on a duplicate identifier or name and keeps the last one.
        ids = Counter(int(m.group(1)) for m in re.finditer(r"^BO_\s+(\d+)\s+\w+\s*:", text, re.M))
        names = Counter(m.group(1) for m in re.finditer(r"^BO_\s+\d+\s+(\w+)\s*:", text, re.M))
        dup_ids = sorted(i for i, n in ids.items() if n > 1)
        dup_names = sorted(k for k, n in names.items() if n > 1)
        if dup_ids or dup_names:
            raise ConfigError(f"duplicate message identifier(s) {[hex(i) for i in dup_ids]} / name(s) {dup_names}", file=path)
        try:
            db = cantools.database.load_string(text, database_format="dbc", strict=True)
        except Exception as exc:  # cantools raises ParseError / various on bad files
            raise ConfigError(f"not a valid DBC: {exc}", file=path) from exc
        if not isinstance(db, cantools.database.can.Database):
            raise ConfigError("not a CAN database", file=path)
        layouts = [_compile(m, fd=fd, source=str(path)) for m in db.messages]
        return cls(layouts, fd=fd, source=str(path))

    # ------------------------------------------------------------------ decode (hot path)

    def _reject(self, fid: int, reason: str) -> None:
        if fid not in self.by_id and fid not in self._unknown_seen:
            if len(self._unknown_seen) >= MAX_UNKNOWN_IDS:
                fid = -1
            else:
                self._unknown_seen.add(fid)
        self.rejects[(fid, reason)] += 1

    def decode(self, msg: can.Message) -> SensorFrame | None:
        """Validate and decode one input frame; None (and a counted reject) if it is bad.  Never raises."""
        fid = msg.arbitration_id
        try:
            if msg.is_error_frame:
                self._reject(fid, "error_frame")
                return None
            if msg.is_remote_frame:
                self._reject(fid, "remote_frame")
                return None
            lay = self._inputs.get(fid)
            if lay is None or msg.is_extended_id:
                self._reject(fid, "unknown_id")
                return None
            if msg.is_fd != lay.is_fd:
                self._reject(fid, "frame_format")
                return None
            data = msg.data
            if len(data) != lay.length:
                self._reject(fid, "dlc")
                return None
            crc = lay.crc_init
            t = _CRC_TABLE
            for b in data[1:]:
                crc = t[crc ^ b]
            if (crc ^ 0xFF) != data[0]:
                self._reject(fid, "crc")
                return None
            v = int.from_bytes(data, "little")
            c = lay.counter
            counter = (v >> c.shift) & c.mask
            last = self._last_counter.get(fid)
            if last is not None:
                d = (counter - last) & c.mask
                if d == 0:
                    self._reject(fid, "counter_repeat")
                    return None
                if d != 1:
                    self.events[(fid, "counter_jump")] += 1
            self._last_counter[fid] = counter
            values: dict[str, float] = {}
            for f in lay.measurements:
                raw = (v >> f.shift) & f.mask
                if f.sign and raw & f.sign:
                    raw -= f.mask + 1
                if raw == f.sna:
                    continue
                if raw < f.lo or raw > f.hi:
                    self._reject(fid, "range")
                    return None
                values[f.name] = raw / f.div + f.offset
            self.accepted[fid] += 1
            return _sensor_frame(counter, msg.timestamp, fid, values, lay.name)
        except Exception:  # noqa: BLE001 - a malformed object must never stop the loop
            self._reject(fid if isinstance(fid, int) else -1, "unknown_id")
            return None

    def reset_counters(self) -> None:
        """Forget the last sample counter of every identifier (e.g. after the bus was reopened)."""
        self._last_counter.clear()

    def stats(self) -> dict[str, Any]:
        """JSON-friendly snapshot of the counters (identifiers as hex strings)."""

        def key(fid: int) -> str:
            return "other" if fid < 0 else f"0x{fid:03X}"

        return {
            "accepted": {key(i): n for i, n in sorted(self.accepted.items())},
            "rejected": {f"{key(i)}:{r}": n for (i, r), n in sorted(self.rejects.items())},
            "events": {f"{key(i)}:{r}": n for (i, r), n in sorted(self.events.items())},
            "encode_errors": {f"{m}.{s}": n for (m, s), n in sorted(self.encode_errors.items())},
        }

    # ------------------------------------------------------------------ generic encode / decode

    def _pack(self, lay: FrameLayout, counter: int, raws: Iterable[tuple[FieldLayout, int]], timestamp: float | None, crc_xor: int = 0) -> can.Message:
        v = (counter & lay.counter.mask) << lay.counter.shift
        for f, raw in raws:
            v |= (raw & f.mask) << f.shift
        data = bytearray(v.to_bytes(lay.length, "little"))
        crc = lay.crc_init
        t = _CRC_TABLE
        for b in data[1:]:
            crc = t[crc ^ b]
        data[0] = (crc ^ 0xFF) ^ crc_xor
        return new_message(0.0 if timestamp is None else timestamp, lay.frame_id, data, lay.is_fd, lay.brs)

    def _raw_for(self, lay: FrameLayout, f: FieldLayout, value: Any) -> tuple[int, bool]:
        """(raw, ok).  Not ok: value missing / did not fit -> SNA (or the nearest limit if no SNA)."""
        if isinstance(value, str):
            for k, name in f.choices.items():
                if name == value:
                    return k, True
            value = None
        elif isinstance(value, bool):
            value = int(value)
        if value is not None:
            raw = f.to_raw(float(value))
            if raw is not None:
                return raw, True
        if f.sna is not None:
            return f.sna, value is None
        if value is None or not math.isfinite(float(value)):
            return 0, value is None
        return (f.lo if float(value) < f.offset + f.lo * f.scale else f.hi), False

    def encode_message(
        self,
        name: str,
        values: Mapping[str, Any],
        *,
        counter: int,
        timestamp: float | None = None,
        crc_xor: int = 0,
    ) -> can.Message:
        """Encode any DBC message by name from physical values (choice names allowed).

        A signal absent from `values` is sent as SNA (or 0 without SNA).  A value
        that does not fit is sent as SNA (or clamped to the nearest limit for a
        signal without SNA) and counted in ``encode_errors``.  `crc_xor` != 0
        corrupts the CRC on purpose (fault injection).
        """
        lay = self.messages[name]
        raws = []
        for f in lay.fields:
            raw, ok = self._raw_for(lay, f, values.get(f.name))
            if not ok:
                self.encode_errors[(lay.name, f.name)] += 1
            raws.append((f, raw))
        return self._pack(lay, counter, raws, timestamp, crc_xor)

    def decode_message(self, msg: can.Message) -> DecodedFrame | None:
        """Decode any frame of the DBC (inputs and outputs), CRC checked; None if unknown/bad.

        Does not touch the reject counters or the counter-continuity state.
        """
        lay = self.by_id.get(msg.arbitration_id)
        data = msg.data
        if lay is None or msg.is_extended_id or msg.is_error_frame or msg.is_remote_frame or len(data) != lay.length:
            return None
        crc = lay.crc_init
        for b in data[1:]:
            crc = _CRC_TABLE[crc ^ b]
        if (crc ^ 0xFF) != data[0]:
            return None
        v = int.from_bytes(data, "little")
        values: dict[str, float | None] = {}
        for f in lay.fields:
            raw = (v >> f.shift) & f.mask
            if f.sign and raw & f.sign:
                raw -= f.mask + 1
            values[f.name] = None if raw == f.sna else raw / f.div + f.offset
        return DecodedFrame(lay.name, lay.frame_id, (v >> lay.counter.shift) & lay.counter.mask, msg.timestamp, values)

    # ------------------------------------------------------------------ sensor side

    def encode_inputs(self, sample: int, values: Mapping[str, float], timestamp: float | None = None) -> list[can.Message]:
        """Input frames of one sampling instant: every input message carrying at least one named value.

        `values`: measurement name -> SI value.  Names the DBC does not carry
        raise KeyError (a programming error on the sensor side).  Signals of a
        sent message without a value are SNA.  Frames in identifier order.
        """
        wanted: dict[str, None] = {}
        for n in values:
            wanted[self.measurement_message[n]] = None
        out = []
        for lay in sorted((self.messages[m] for m in wanted), key=lambda m: m.frame_id):
            out.append(self.encode_message(lay.name, values, counter=sample % self.sample_modulus, timestamp=timestamp))
        return out

    def input_messages_for(self, names: Iterable[str]) -> list[FrameLayout]:
        """The input messages needed to carry the measurements `names`, in identifier order."""
        wanted = {self.measurement_message[n] for n in names}
        return sorted((self.messages[m] for m in wanted), key=lambda m: m.frame_id)

    # ------------------------------------------------------------------ daemon outputs

    def encode_outputs(
        self,
        pose: Any = None,
        *,
        valid: bool = False,
        status: Any = "no_data",
        method: Any = None,
        candidates: int = 0,
        cost: float = math.nan,
        worst: str | None = None,
        input_sample: int = 0,
        flagged: bool = False,
        refined: bool = False,
        timestamp: float | None = None,
    ) -> list[can.Message]:
        """Pose frames then the status frame of one tick, all with the same rolling Counter.

        pose: a :class:`~hexapose.solvers.Pose`, a (position (3,), quaternion (4,) w,x,y,z) pair,
            or None (pose signals SNA).  Position in metres, base frame.
        valid: publish as usable.  Forced to False when pose is None or any pose value does not
            fit (then EncodeError = 1 and the value is SNA).
        status: Status enum / name / integer code (the DBC's SolStatus table).
        method: method name, integer code, or None ("none").
        candidates: saturates at 15.  cost: NaN -> SNA; above 655.34 saturates.
        worst: measurement name ("L3", "t1_2") or None.  input_sample: the input sample counter used.
        """
        if pose is None:
            pos: Sequence[float] | None = None
            quat: Sequence[float] | None = None
        elif hasattr(pose, "position"):
            pos, quat = pose.position, pose.quaternion
            if hasattr(pos, "tolist") and hasattr(quat, "tolist"):
                pos, quat = pos.tolist(), quat.tolist()  # floats, not numpy scalars
        else:
            pos, quat = pose
        pose_values: dict[str, float | None] = {}
        if pos is None or quat is None:
            pose_values = dict.fromkeys(POSE_SIGNALS)
        else:
            pose_values = {"PosX": pos[0], "PosY": pos[1], "PosZ": pos[2], "QuatW": quat[0], "QuatX": quat[1], "QuatY": quat[2], "QuatZ": quat[3]}
        counter = self._out_counter
        self._out_counter = (counter + 1) & 0xFF
        encode_error = False
        out: list[can.Message] = []
        isfinite = math.isfinite
        for lay in self.pose_messages:
            raws = []
            for f in lay.fields:
                val = pose_values.get(f.name)
                raw: int | None = None
                if val is not None:
                    x = float(val)
                    if isfinite(x):  # FieldLayout.to_raw, inlined (7 signals a tick)
                        raw = round((x - f.offset) * f.div)
                        if raw < f.lo or raw > f.hi or raw == f.sna:
                            raw = None
                if raw is None:
                    if val is not None:
                        encode_error = True
                        self.encode_errors[(lay.name, f.name)] += 1
                    raw = f.sna if f.sna is not None else 0
                raws.append((f, raw))
            out.append(self._pack(lay, counter, raws, timestamp))
        if pos is None or quat is None or encode_error:
            valid = False
        st = self.status_message
        status_code = self._code(status, self.status_codes, "SolStatus")
        method_code = 0 if method is None else self._code(method, self.method_codes, "Method")
        worst_code = 0 if worst is None else self.worst_codes.get(str(worst), 0)
        if worst is not None and worst_code == 0:
            self.encode_errors[(st.name, "Worst")] += 1
        cost_f = self._cost_field or st.field("Cost")
        if cost is None or not math.isfinite(cost):
            cost_raw = cost_f.sna if cost_f.sna is not None else 0
        else:
            cost_raw = min(max(round((cost - cost_f.offset) / cost_f.scale), cost_f.lo), cost_f.hi)
        raws_by_name = {
            "Valid": int(bool(valid)),
            "Flagged": int(bool(flagged)),
            "Refined": int(bool(refined)),
            "EncodeError": int(encode_error),
            "Method": method_code,
            "SolStatus": status_code,
            "Candidates": min(max(int(candidates), 0), 15),
            "Worst": worst_code,
            "Cost": cost_raw,
            "InputSample": int(input_sample) & (self._input_sample_mask or ((1 << st.field("InputSample").length) - 1)),  # 8 bits classic, the whole 16-bit counter on CAN FD
        }
        out.append(self._pack(st, counter, [(f, raws_by_name.get(f.name, 0)) for f in st.fields], timestamp))
        return out

    def _code(self, value: Any, table: Mapping[str, int], signal: str) -> int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        name = getattr(value, "value", value)
        try:
            return table[str(name)]
        except KeyError:
            raise ValueError(f"{signal}: unknown name {name!r} (DBC value table: {sorted(table)})") from None

    def encode_heartbeat(
        self,
        *,
        state: Any = "running",
        uptime_s: float = 0.0,
        deadline_misses: int = 0,
        rejected_frames: int = 0,
        recording_active: bool = False,
        recording_error: bool = False,
        geometry_mismatch: bool = False,
        timestamp: float | None = None,
    ) -> can.Message:
        """The heartbeat/health frame (own rolling counter).

        deadline_misses, rejected_frames: totals since start; sent modulo 256 (rolling counts).
        uptime_s saturates at 2^24-1 s.
        """
        hb = self.heartbeat_message
        counter = self._hb_counter
        self._hb_counter = (counter + 1) & 0xFF
        raws_by_name = {
            "State": self._code(state, self.state_codes, "State"),
            "RecordingActive": int(bool(recording_active)),
            "RecordingError": int(bool(recording_error)),
            "GeometryMismatch": int(bool(geometry_mismatch)),
            "UptimeS": min(max(int(uptime_s), 0), 2**24 - 1),
            "DeadlineMisses": max(int(deadline_misses), 0) & 0xFF,
            "RejectedFrames": max(int(rejected_frames), 0) & 0xFF,
        }
        return self._pack(hb, counter, [(f, raws_by_name.get(f.name, 0)) for f in hb.fields], timestamp)


# ----------------------------------------------------------------------------- output side (consumers, tests)


@dataclass(frozen=True, slots=True)
class PoseReport:
    """One tick's pose as a consumer reads it (assembled from frames with equal Counter)."""

    counter: int
    timestamp: float
    position: tuple[float, float, float] | None
    quaternion: tuple[float, float, float, float] | None
    valid: bool
    status: str
    method: str
    candidates: int
    cost: float
    worst: str | None
    input_sample: int
    flagged: bool
    refined: bool
    encode_error: bool


class PoseAssembler:
    """Assemble the daemon's pose + status frames into :class:`PoseReport` (what a CONSUMER does).

    Feed every received frame; returns a report when the status frame and all
    pose frames of one Counter are in.  Frames failing the CRC are counted in
    ``rejects``.  A report is emitted with the pose as None when any pose value
    is SNA.
    """

    def __init__(self, codec: Codec):
        self.codec = codec
        self._ids = {m.frame_id for m in codec.pose_messages} | {codec.status_message.frame_id}
        self._pending: dict[int, dict[str, DecodedFrame]] = {}
        self.rejects: Counter[str] = Counter()
        self._status_inv = {v: k for k, v in codec.status_codes.items()}
        self._method_inv = {v: k for k, v in codec.method_codes.items()}
        self._worst_inv = {v: k for k, v in codec.worst_codes.items()}

    def feed(self, msg: can.Message) -> PoseReport | None:
        if msg.arbitration_id not in self._ids:
            return None
        d = self.codec.decode_message(msg)
        if d is None:
            self.rejects["crc_or_dlc"] += 1
            return None
        group = self._pending.setdefault(d.counter, {})
        group[d.name] = d
        if len(self._pending) > 8:  # drop the oldest incomplete ticks
            for k in list(self._pending)[:-8]:
                del self._pending[k]
        if len(group) < len(self._ids):
            return None
        del self._pending[d.counter]
        vals: dict[str, float | None] = {}
        for fr in group.values():
            vals.update(fr.values)
        st = group[self.codec.status_message.name].values
        p = [vals.get(s) for s in POSE_SIGNALS]
        position = quaternion = None
        if all(x is not None for x in p):
            position = (float(p[0]), float(p[1]), float(p[2]))  # type: ignore[arg-type]
            quaternion = (float(p[3]), float(p[4]), float(p[5]), float(p[6]))  # type: ignore[arg-type]
        worst = self._worst_inv.get(int(st["Worst"] or 0), "none")
        return PoseReport(
            counter=d.counter,
            timestamp=max(fr.timestamp for fr in group.values()),
            position=position,
            quaternion=quaternion,
            valid=bool(st["Valid"]),
            status=self._status_inv.get(int(st["SolStatus"] or 0), str(st["SolStatus"])),
            method=self._method_inv.get(int(st["Method"] or 0), str(st["Method"])),
            candidates=int(st["Candidates"] or 0),
            cost=math.nan if st["Cost"] is None else float(st["Cost"]),
            worst=None if worst == "none" else worst,
            input_sample=int(st["InputSample"] or 0),
            flagged=bool(st["Flagged"]),
            refined=bool(st["Refined"]),
            encode_error=bool(st["EncodeError"]),
        )


# ----------------------------------------------------------------------------- compile one cantools message


def _compile(m: Any, *, fd: bool, source: str) -> FrameLayout:
    where = f"{m.name} (0x{m.frame_id:03X})"
    if m.is_extended_frame:
        raise ConfigError(f"{where}: extended identifiers are not used by hexapose", file=source, key=m.name)
    if bool(m.is_fd) != fd:
        raise ConfigError(f"{where}: is {'a CAN FD' if m.is_fd else 'a classic'} frame in a {'CAN FD' if fd else 'classic'} profile", file=source, key=m.name)
    if not fd and m.length > 8:
        raise ConfigError(f"{where}: classic frames carry at most 8 bytes", file=source, key=m.name)
    if m.length < 2:
        raise ConfigError(f"{where}: needs at least CRC and Counter", file=source, key=m.name)
    brs = False
    if fd:
        attrs = getattr(getattr(m, "dbc", None), "attributes", None) or {}
        brs_attr = attrs.get("CANFD_BRS")
        brs = True if brs_attr is None else str(brs_attr.value) in ("1", "True")
    sigs = {s.name: s for s in m.signals}
    for s in m.signals:
        key = f"{m.name}.{s.name}"
        if s.byte_order != "little_endian":
            raise ConfigError(f"{where}: signal {s.name} must be little-endian (Intel)", file=source, key=key)
        if s.is_multiplexer or s.multiplexer_ids or s.is_float:
            raise ConfigError(f"{where}: signal {s.name}: multiplexed or float signals are not supported", file=source, key=key)
    crc = sigs.get("CRC")
    if crc is None or crc.start != 0 or crc.length != 8 or crc.is_signed:
        raise ConfigError(f"{where}: byte 0 must be the unsigned 8-bit signal CRC", file=source, key=f"{m.name}.CRC")
    cnt = sigs.get("Counter")
    if cnt is None or cnt.start != 8 or cnt.length not in (4, 8, 12, 16) or cnt.is_signed:
        raise ConfigError(f"{where}: needs an unsigned Counter of 4/8/12/16 bits at bit 8", file=source, key=f"{m.name}.Counter")

    def field(s: Any) -> FieldLayout:
        key = f"{m.name}.{s.name}"
        scale = float(s.scale)
        offset = float(s.offset)
        if scale <= 0:
            raise ConfigError(f"{where}: signal {s.name}: scale must be positive", file=source, key=key)
        mask = (1 << s.length) - 1
        if s.is_signed:
            rmin, rmax = -(1 << (s.length - 1)), (1 << (s.length - 1)) - 1
        else:
            rmin, rmax = 0, mask
        lo, hi = rmin, rmax
        if s.minimum is not None:
            lo = max(rmin, math.ceil((float(s.minimum) - offset) / scale - 1e-6))
        if s.maximum is not None:
            hi = min(rmax, math.floor((float(s.maximum) - offset) / scale + 1e-6))
        choices = {int(k): str(v) for k, v in (s.choices or {}).items()}
        sna = next((k for k, v in choices.items() if v == "SNA"), None)
        inv = 1.0 / scale
        div = float(round(inv)) if abs(inv - round(inv)) < 1e-6 * inv else inv
        return FieldLayout(s.name, s.start, s.length, mask, (1 << (s.length - 1)) if s.is_signed else 0, scale, offset, lo, hi, sna, s.unit or "", choices, div)

    fields = tuple(field(s) for s in m.signals if s.name not in ("CRC", "Counter"))
    meas = tuple(f for f in fields if _MEAS_RE.match(f.name))
    crc_init = CRC8_INIT
    for b in _id_prefix(m.frame_id):
        crc_init = _CRC_TABLE[crc_init ^ b]
    return FrameLayout(
        name=m.name,
        frame_id=m.frame_id,
        length=m.length,
        is_fd=bool(m.is_fd),
        brs=brs,
        cycle_time_ms=m.cycle_time,
        senders=tuple(m.senders or ()),
        crc_init=crc_init,
        counter=field(cnt),
        fields=fields,
        measurements=meas,
    )
