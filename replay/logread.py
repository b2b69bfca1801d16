"""Reading hexapose logs back: frames as numpy arrays, JSON topics, attachments.

:class:`Log` wraps a :class:`~hexapose.replay.scan.Scan` (finished or cut-off
files alike).  Compact CanFrames blocks are checked and copied chunk by chunk
and decoded all together (:class:`BlockBuffer`).  Raw CAN frames in the fixed
JSON layout (see :mod:`hexapose.replay.format`) are parsed a whole chunk at a
time with numpy; records that do not match the layout (another writer, an
oversized payload) fall back to ``json.loads`` one by one.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
import tomllib
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np

from . import format as fmt
from .scan import ChunkInfo, LogError, Scan, scan

#: Hex digit value of each ASCII code (0 for anything else).
_HEX = np.zeros(256, np.uint8)
for _i, _c in enumerate(b"0123456789ABCDEF"):
    _HEX[_c] = _i
for _i, _c in enumerate(b"abcdef"):
    _HEX[_c] = 10 + _i


_MSG_BODY = 31
"""Bytes from the start of an MCAP Message record to its data: opcode, length, channel id, sequence, log and publish time."""


@dataclass
class Frames:
    """N raw CAN frames, sorted by time.

    t_ns: (N,) int64 wall-clock ns.  id: (N,) int64.  extended, fd, brs, error,
    remote: (N,) bool.  dlc: (N,) int64 bytes.  data: (N, W) uint8, zero past dlc.
    """

    t_ns: np.ndarray
    id: np.ndarray
    extended: np.ndarray
    fd: np.ndarray
    brs: np.ndarray
    error: np.ndarray
    remote: np.ndarray
    dlc: np.ndarray
    data: np.ndarray

    def __len__(self) -> int:
        return len(self.t_ns)

    @classmethod
    def empty(cls, width: int = 8) -> "Frames":
        z = np.zeros(0, np.int64)
        b = np.zeros(0, bool)
        return cls(z, z.copy(), b, b.copy(), b.copy(), b.copy(), b.copy(), z.copy(), np.zeros((0, width), np.uint8))

    @classmethod
    def concat(cls, parts: list["Frames"], sort: bool = True) -> "Frames":
        """The frames of all parts, in time order (stable: equal times keep the parts' order; sort=False: as given)."""
        if not parts:
            return cls.empty()
        if len(parts) == 1:
            f = parts[0]
            t = f.t_ns
            if not sort or len(t) < 2 or bool(np.all(t[1:] >= t[:-1])):
                return f
            return f.take(np.argsort(t, kind="stable"))
        width = max(p.data.shape[1] for p in parts)
        data = np.concatenate([p.data if p.data.shape[1] == width else np.pad(p.data, ((0, 0), (0, width - p.data.shape[1]))) for p in parts])
        t_ns, fid, extended, fd, brs, error, remote, dlc = (np.concatenate([getattr(p, k) for p in parts]) for k in ("t_ns", "id", "extended", "fd", "brs", "error", "remote", "dlc"))
        f = cls(t_ns, fid, extended, fd, brs, error, remote, dlc, data)
        t = f.t_ns
        if not sort or len(t) < 2 or bool(np.all(t[1:] >= t[:-1])):
            return f
        return f.take(np.argsort(t, kind="stable"))

    def take(self, idx: np.ndarray) -> "Frames":
        return Frames(*(getattr(self, k)[idx] for k in ("t_ns", "id", "extended", "fd", "brs", "error", "remote", "dlc", "data")))

    def messages(self) -> Iterator[Any]:
        """The frames as python-can ``can.Message`` objects (timestamp in s)."""
        import can

        for i in range(len(self)):
            n = int(self.dlc[i])
            yield can.Message(
                timestamp=int(self.t_ns[i]) / 1e9,
                arbitration_id=int(self.id[i]),
                is_extended_id=bool(self.extended[i]),
                is_fd=bool(self.fd[i]),
                bitrate_switch=bool(self.brs[i]),
                is_error_frame=bool(self.error[i]),
                is_remote_frame=bool(self.remote[i]),
                dlc=n,
                data=bytes(self.data[i, : min(n, self.data.shape[1])]) if not self.remote[i] else b"",
                check=False,
            )


#: Byte value of every two-character hex pair read as a little-endian uint16 (first char in the low byte).
_HEX2 = (_HEX[np.arange(65536) & 0xFF].astype(np.uint16) << 4 | _HEX[np.arange(65536) >> 8]).astype(np.uint8)


def _digits(rows: np.ndarray, col: int, width: int) -> np.ndarray:
    """Right-aligned decimal field -> int64 (spaces count as leading zeros)."""
    if width < 8:
        return _digits_small(rows, col, width)
    low = _swar8(np.ascontiguousarray(rows[:, col + width - 8 : col + width]).view("<u8").ravel())
    return low if width == 8 else _digits_small(rows, col, width - 8) * 100_000_000 + low


def _digits_small(rows: np.ndarray, col: int, width: int) -> np.ndarray:
    if width <= 2:
        out = _DEC[rows[:, col]]
        return out * 10 + _DEC[rows[:, col + 1]] if width == 2 else out
    block = rows[:, col : col + width].astype(np.int64) - 48
    block[block < 0] = 0
    weights = 10 ** np.arange(width - 1, -1, -1, dtype=np.int64)
    return block @ weights


#: Decimal digit value of each ASCII code (0 for anything else, the space padding included).
_DEC = np.zeros(256, np.int64)
_DEC[48:58] = np.arange(10)
_SPACE_TO_ZERO, _ZEROS = np.uint64(0x1010101010101010), np.uint64(0x3030303030303030)
_PAIRS, _QUADS, _LOW32 = np.uint64(0x00FF00FF00FF00FF), np.uint64(0x0000FFFF0000FFFF), np.uint64(0xFFFFFFFF)
_U8, _U16, _U32 = np.uint64(8), np.uint64(16), np.uint64(32)
_U10, _U100, _U10000 = np.uint64(10), np.uint64(100), np.uint64(10000)


_FLAGS = ("extended", "fd", "brs", "error", "remote")


class _Compact:
    """Where the fields of a fixed-layout frame record are copied to, per record.

    Only the ~50 bytes replay reads of each ~200-byte message are gathered,
    into rows whose 8-byte groups are aligned: the last 8 digits of sec, nsec
    and id are read as uint64 words, the hex payload as uint16 pairs.
    cols: byte offsets from the start of the MCAP Message record; the other
    attributes: column of each field in a row.
    """

    def __init__(self, max_data: int):
        c = fmt.FRAME_COLS
        b = _MSG_BODY
        cols: list[int] = []
        for k in ("sec", "nsec", "id"):
            col, w = c[k]
            assert 8 <= w <= 18, (k, w)
            cols += range(b + col + w - 8, b + col + w)
        self.hi: dict[str, tuple[int, int]] = {}
        for k in ("sec", "nsec", "id"):
            col, w = c[k]
            self.hi[k] = (len(cols), w - 8)
            cols += range(b + col, b + col + w - 8)
        self.dlc = (len(cols), c["dlc"][1])
        cols += range(b + c["dlc"][0], b + c["dlc"][0] + c["dlc"][1])
        self.flags = len(cols)
        cols += [b + c[k][0] for k in _FLAGS]
        cols += [0] * (-len(cols) % 8)  # padding (the opcode byte) up to the 8-aligned payload
        self.data = len(cols)
        cols += range(b + fmt.FRAME_DATA_COL, b + fmt.FRAME_DATA_COL + 2 * max_data)
        cols += [0] * (-len(cols) % 8)
        self.cols = np.asarray(cols, np.int64)
        self.span = int(self.cols.max()) + 1
        self.max_data = max_data

    def parse(self, a: np.ndarray) -> Frames:
        """The frames of (N, len(cols)) gathered rows."""
        a = np.ascontiguousarray(a)
        lo = _swar8(a[:, :24].view("<u8"))  # (N, 3): the low 8 digits of sec, nsec and id
        sec, nsec, fid = (_digits_small(a, *self.hi[k]) * 100_000_000 + lo[:, j] for j, k in enumerate(("sec", "nsec", "id")))
        dlc = _digits_small(a, *self.dlc)
        extended, fd, brs, error, remote = (a[:, self.flags + j] == ord("t") for j in range(len(_FLAGS)))
        md = self.max_data
        data = _HEX2[a[:, self.data : self.data + 2 * md].view("<u2")]
        if (dlc < md).any():  # past the DLC the record holds padding, not hex: zero
            data[np.arange(md)[None, :] >= np.minimum(dlc, md)[:, None]] = 0
        return Frames(sec * 1_000_000_000 + nsec, fid, extended, fd, brs, error, remote, dlc, data)


def _swar8(x: np.ndarray) -> np.ndarray:
    """Eight right-aligned decimal characters (space = leading zero) held in little-endian uint64 words -> int64.

    Three multiply-shift-mask steps combine digit pairs, then quads, then all eight ("SWAR")."""
    x = (x | _SPACE_TO_ZERO) - _ZEROS  # space (0x20) | 0x10 = "0"; digits keep their code
    x = (x * _U10 + (x >> _U8)) & _PAIRS
    x = (x * _U100 + (x >> _U16)) & _QUADS
    x = (x * _U10000 + (x >> _U32)) & _LOW32
    return x.astype(np.int64)


def parse_frames_json(records: list[tuple[int, bytes]], width: int = 64) -> Frames:
    """Parse CanFrame JSON records one by one (any layout)."""
    n = len(records)
    out = Frames(
        np.zeros(n, np.int64), np.zeros(n, np.int64), np.zeros(n, bool), np.zeros(n, bool), np.zeros(n, bool),
        np.zeros(n, bool), np.zeros(n, bool), np.zeros(n, np.int64), np.zeros((n, width), np.uint8),
    )
    for i, (t, raw) in enumerate(records):
        try:
            r = json.loads(raw)
            ts = r.get("timestamp") or {}
            out.t_ns[i] = int(ts.get("sec", 0)) * 1_000_000_000 + int(ts.get("nsec", 0)) if ts else t
            out.id[i] = int(r["id"])
            for k in ("extended", "fd", "brs", "error", "remote"):
                getattr(out, k)[i] = bool(r.get(k, False))
            data = bytes.fromhex(r.get("data", ""))[:width]
            out.dlc[i] = int(r.get("dlc", len(data)))
            out.data[i, : len(data)] = np.frombuffer(data, np.uint8)
        except (ValueError, KeyError, TypeError) as exc:
            raise LogError(f"malformed CAN frame record at {t} ns: {exc}") from exc
    return out


class FrameReader:
    """The frames of one CanFrame topic, read chunk by chunk: ``take`` each chunk of
    ``chunks`` (in that order), then ``result()``.

    Fixed-layout records: the bytes of the fields are gathered out of each
    chunk at the offsets the message index gives (:class:`_Compact`: a copy,
    so the chunk's buffer may be reused after ``take``) and all are parsed
    together in ``result``.  A record of another length (an oversized payload,
    another writer) or one cut by the end of its chunk goes through
    ``json.loads`` at once.
    """

    def __init__(self, log: "Log", topic: str, chunks: list[ChunkInfo] | None = None):
        self.cid = log.channel_id(topic)
        pool = log.scan.chunks if chunks is None else chunks
        self.chunks: list[ChunkInfo] = [c for c in pool if c.index.get(self.cid) is not None] if self.cid is not None else []
        ch = log.scan.channels.get(self.cid) if self.cid is not None else None
        meta = ch.metadata if ch is not None else {}
        self.compact = ch is not None and fmt.is_compact(ch, log.scan.schemas.get(ch.schema_id))
        self._blocks = BlockBuffer(fmt.frames_block_shape)
        self.path = log.path
        fixed = meta.get(fmt.LAYOUT_KEY) == fmt.LAYOUT
        self.rsize = int(meta.get("record_size", "0") or 0)
        self.max_data = (self.rsize - fmt.FRAME_DATA_COL - 2) // 2 if fixed else 64
        self.lay = _Compact(self.max_data) if fixed and self.max_data >= 0 else None
        self._gathered: list[np.ndarray] = []
        self._seq: list[np.ndarray] = []  # place in the file (message order) of the gathered rows, for ties in time
        self._json: list[tuple[Frames, np.ndarray]] = []
        self._base = 0

    def take(self, c: ChunkInfo, data: Any) -> None:
        """Read this chunk's frames out of its uncompressed records `data` (bytes-like)."""
        assert self.cid is not None  # self.chunks is empty without the topic
        idx = c.index[self.cid]
        if self.compact:
            self._blocks.take(data, idx, lambda t, body: block_error(f"{self.path}: chunk at {c.start}", "frame", fmt.decode_frames_block, fmt.CAN_FRAMES_NAME, t, body))
            return
        n = len(idx)
        slow = np.arange(n)
        lay = self.lay
        if lay is not None:
            raw = np.frombuffer(data, np.uint8)
            offs = idx[:, 1].astype(np.int64)
            ok = offs + lay.span <= len(raw)
            ok[ok] = u64_at(data, offs[ok] + 1) == self.rsize + _MSG_BODY - 9  # the fixed record length
            pick = slow if ok.all() else np.flatnonzero(ok)
            if len(pick):
                self._gathered.append(np.lib.stride_tricks.sliding_window_view(raw, lay.span)[offs[pick]][:, lay.cols])
                self._seq.append(pick + self._base)
            slow = np.flatnonzero(~ok)
        if len(slow):
            recs = []
            for i in slow.tolist():
                t, off = int(idx[i, 0]), int(idx[i, 1])
                length = int.from_bytes(bytes(data[off + 1 : off + 9]), "little")
                recs.append((t, bytes(data[off + _MSG_BODY : off + 9 + length])))
            self._json.append((parse_frames_json(recs, max(8, self.max_data)), slow + self._base))
        self._base += n

    def result(self) -> Frames:
        """All frames taken, in time order (equal times in file order)."""
        if self.compact:
            blocks, self._blocks = self._blocks, BlockBuffer(fmt.frames_block_shape)
            if not blocks.starts:
                return Frames.empty()
            buf, starts, shapes = blocks.arrays()
            f = frames_of_block(fmt.decode_frames_blocks(buf, starts, shapes[:, 0], shapes[:, 1]))
            return Frames.concat([f])  # time order (stable: equal times keep the blocks' order), as concatenating block by block
        parts: list[Frames] = []
        seqs: list[np.ndarray] = []
        if self._gathered:
            assert self.lay is not None
            g = self._gathered
            rows = np.empty((sum(len(x) for x in g), len(self.lay.cols)), np.uint8)  # C order: one copy, no re-layout later
            np.concatenate(g, out=rows)
            parts.append(self.lay.parse(rows))
            seqs.append(np.concatenate(self._seq))
        for f, seq in self._json:
            parts.append(f)
            seqs.append(seq)
        if not parts:
            return Frames.empty()
        if len(parts) == 1:
            return Frames.concat(parts)  # sorted already unless the file is not in time order
        f = Frames.concat(parts, sort=False)
        return f.take(np.lexsort((np.concatenate(seqs), f.t_ns)))


def message_bodies(data: Any, idx: np.ndarray) -> Iterator[tuple[int, memoryview]]:
    """(log_time, message data) of each (log_time, offset) row of a message index, in index order."""
    mv = memoryview(data)
    if len(idx) <= 8:  # a compact topic has a block or two per chunk: plain integers beat array set-up
        from_bytes = int.from_bytes
        for t, off in idx.tolist():
            yield t, mv[off + _MSG_BODY : off + 9 + from_bytes(mv[off + 1 : off + 9], "little")]
        return
    offs = idx[:, 1].astype(np.int64)
    lens = u64_at(data, offs + 1).astype(np.int64)
    for t, off, length in zip(idx[:, 0].tolist(), offs.tolist(), lens.tolist()):
        yield t, mv[off + _MSG_BODY : off + 9 + length]


def frames_of_block(cols: dict[str, np.ndarray]) -> Frames:
    """Frames of one decoded CanFrames block (see :func:`hexapose.replay.format.decode_frames_block`)."""
    fl = cols["flags"]
    data = cols["data"]
    dlc = cols["dlc"]
    if data.shape[1] < 8:
        data = np.pad(data, ((0, 0), (0, 8 - data.shape[1])))
    remote = (fl & fmt.F_REMOTE) != 0
    return Frames(cols["t_ns"], cols["id"], (fl & fmt.F_EXTENDED) != 0, (fl & fmt.F_FD) != 0, (fl & fmt.F_BRS) != 0, (fl & fmt.F_ERROR) != 0, remote, dlc, data)


class BlockBuffer:
    """The compact blocks of one topic, gathered for one decode of them all.

    ``take`` checks each block's shape in plain Python (`shape_of`: a few integer
    reads, None for a malformed block), raises at once for a malformed one (the
    error `bad(log_time, body)` gives, as decoding it there would) and copies the
    block into one buffer; ``arrays`` gives (buffer, block starts, shapes).
    """

    def __init__(self, shape_of: Callable[[Any], Any]):
        self.shape_of = shape_of
        self.buf = bytearray()
        self.starts: list[int] = []
        self.shapes: list[Any] = []

    def take(self, data: Any, idx: np.ndarray, bad: Callable[[int, memoryview], Exception]) -> None:
        shape_of, buf = self.shape_of, self.buf
        for t, body in message_bodies(data, idx):
            shape = shape_of(body)
            if shape is None:
                raise bad(t, body)
            self.starts.append(len(buf))
            self.shapes.append(shape)
            buf += body

    def arrays(self) -> tuple[bytes | bytearray, np.ndarray, np.ndarray]:
        return self.buf, np.asarray(self.starts, np.int64), np.asarray(self.shapes, np.int64)


def block_error(where: str, what: str, decode: Callable[[Any], Any], schema: str, t: int, body: Any) -> Exception:
    """The LogError for a compact block (`what`: "frame", "tick") whose shape check refused it:
    the reason `decode` (the block's decoder) gives, else that of the stricter shape check."""
    try:
        decode(body)
    except ValueError as exc:
        return LogError(f"{where}: malformed {what} block at {t} ns: {exc}")
    # the shape check is stricter than the decoder (never for a block the recorder wrote)
    return LogError(f"{where}: malformed {what} block at {t} ns: {schema}: arrays not where CDR puts them")


class Log:
    """One hexapose MCAP log opened for replay (finished or cut off)."""

    def __init__(self, path: str | os.PathLike[str]):
        self.path = Path(path)
        self.scan: Scan = scan(self.path)
        self.attachments: dict[str, bytes] = {a.name: a.data for a in self.scan.attachments}
        self.metadata: dict[str, dict[str, str]] = {m.name: dict(m.metadata) for m in self.scan.metadata}

    def close(self) -> None:
        self.scan.close()

    def __enter__(self) -> "Log":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ what the file says about itself

    @property
    def info(self) -> dict[str, str]:
        return self.metadata.get(fmt.METADATA_NAME, {})

    @property
    def config(self) -> dict[str, Any]:
        raw = self.attachments.get(fmt.ATTACH_CONFIG)
        if raw is None:
            return {}
        try:
            return dict(json.loads(raw))
        except ValueError as exc:
            raise LogError(f"{self.path}: attachment {fmt.ATTACH_CONFIG} is not JSON: {exc}") from exc

    @property
    def fd(self) -> bool:
        return self.info.get("fd") == "true" or bool(self.config.get("bus", {}).get("fd", False))

    def geometry_text(self) -> str | None:
        raw = self.attachments.get(fmt.ATTACH_GEOMETRY)
        return raw.decode() if raw is not None else None

    def geometry(self) -> Any:
        """The recorded geometry (hexapose.solvers.Geometry), with the [solver] sigma overrides of the config applied."""
        from hexapose.solvers import Geometry

        text = self.geometry_text()
        if text is None:
            raise LogError(f"{self.path}: no geometry attached (give --geometry)")
        try:
            g = Geometry.from_dict(tomllib.loads(text), source=f"{self.path}:{fmt.ATTACH_GEOMETRY}")
        except tomllib.TOMLDecodeError as exc:
            raise LogError(f"{self.path}: attached geometry is not TOML: {exc}") from exc
        return apply_sigma_overrides(g, self.config.get("solver", {}))

    def codec(self) -> Any:
        """A Codec built from the attached DBC (the shipped one if none is attached)."""
        from hexapose.dbc.codec import Codec

        raw = self.attachments.get(fmt.ATTACH_DBC)
        fd = self.fd
        if raw is None:
            return Codec.from_dbc(fd=fd)
        shipped = _shipped_dbc(raw)
        if shipped is not None:  # the very bytes of a shipped DBC: read that file (no temporary file to write and delete)
            return Codec.from_dbc(shipped, fd=fd)
        with tempfile.TemporaryDirectory() as d:
            p = Path(d) / "recorded.dbc"
            p.write_bytes(raw)
            return Codec.from_dbc(p, fd=fd)

    # ------------------------------------------------------------------ messages

    def channel_id(self, topic: str) -> int | None:
        return self.scan.topic_channel(topic)

    def frames(self, topic: str = fmt.TOPIC_RX, progress: Callable[[int, int], None] | None = None) -> Frames:
        """Every frame of a CanFrame topic, sorted by time (see :class:`FrameReader`)."""
        reader = FrameReader(self, topic)
        for k, c in enumerate(reader.chunks):
            reader.take(c, self.scan.chunk_data(c))
            if progress is not None:
                progress(k + 1, len(reader.chunks))
        return reader.result()

    def is_compact(self, topic: str) -> bool:
        """The topic holds compact CDR blocks (CanFrames or Ticks) rather than JSON records."""
        cid = self.channel_id(topic)
        ch = self.scan.channels.get(cid) if cid is not None else None
        return ch is not None and fmt.is_compact(ch, self.scan.schemas.get(ch.schema_id))

    def record_counts(self) -> dict[str, int]:
        """Records per topic: frames on a compact CanFrames topic, ticks on a compact Ticks
        topic (read from each block's head: the chunks are decompressed), else messages."""
        out: dict[str, int] = {}
        for cid, ch in self.scan.channels.items():
            schema = self.scan.schemas.get(ch.schema_id)
            compact = fmt.is_compact(ch, schema)
            n = 0
            if not compact:
                out[ch.topic] = out.get(ch.topic, 0) + sum(len(c.index[cid]) for c in self.scan.chunks if cid in c.index)
                continue
            assert schema is not None  # is_compact
            for c, data in self.scan.buffers([c for c in self.scan.chunks if c.index.get(cid) is not None]):
                idx = c.index[cid]
                head = 4 + (4 if schema.name == fmt.CAN_FRAMES_NAME else 0)  # the first array's length
                pos = idx[:, 1].astype(np.int64) + _MSG_BODY + head
                ok = pos + 4 <= len(data)
                n += int(u64_at(data, pos[ok]).astype(np.int64).__and__(0xFFFFFFFF).sum()) if ok.any() else 0
            out[ch.topic] = out.get(ch.topic, 0) + n
        return out

    def published_poses(self, frames: "Frames | None" = None) -> dict[str, np.ndarray]:
        """The poses the daemon published, decoded from the /can/tx frames (or `frames`) with
        the log's DBC the way a consumer does (:class:`hexapose.dbc.codec.PoseAssembler`).

        Returns t_ns (N,) int64 (receive time of the report's newest frame), position (N, 3),
        quaternion (N, 4) (NaN where not published), valid (N,) bool.  Values are at the
        DBC's resolution."""
        from hexapose.dbc.codec import PoseAssembler

        if frames is None:
            frames = self.frames(fmt.TOPIC_TX)
        asm = PoseAssembler(self.codec())
        t, P, Q, V = [], [], [], []
        for i, msg in enumerate(frames.messages()):
            r = asm.feed(msg)
            if r is None:
                continue
            t.append(int(frames.t_ns[i]))
            P.append(r.position if r.position is not None else (math.nan,) * 3)
            Q.append(r.quaternion if r.quaternion is not None else (math.nan,) * 4)
            V.append(r.valid)
        return {"t_ns": np.asarray(t, np.int64), "position": np.asarray(P, float).reshape(-1, 3), "quaternion": np.asarray(Q, float).reshape(-1, 4), "valid": np.asarray(V, bool)}

    def _published_into(self, rows: list[tuple[int, dict[str, Any]]]) -> None:
        """Set the "pose" of each valid compact tick record to the pose it published on /can/tx
        (decoded as a consumer does, at the DBC's resolution): a tick's frames are sent just
        before its time, so its report is the newest one after the previous tick's time."""
        pub = self.published_poses()
        if not len(pub["t_ns"]) or not rows:
            return
        times = np.asarray([t for t, _ in rows], np.int64)
        k = np.searchsorted(times, pub["t_ns"], side="left")  # the first tick at or after each report
        for j, i in enumerate(k.tolist()):
            if i < len(rows) and pub["valid"][j] and rows[i][1].get("valid") and np.isfinite(pub["position"][j]).all():
                rows[i][1]["pose"] = {"position": pub["position"][j].tolist(), "quaternion": pub["quaternion"][j].tolist()}

    def record_times(self, topic: str) -> np.ndarray:
        """Log time (ns, int64) of every record of a topic in file order: of each frame or tick
        of a compact topic (the first column of each block), else of each message."""
        cid = self.channel_id(topic)
        if cid is None:
            return np.zeros(0, np.int64)
        ch = self.scan.channels[cid]
        schema = self.scan.schemas.get(ch.schema_id)
        if not fmt.is_compact(ch, schema):
            return self.scan.times(cid)
        assert schema is not None  # is_compact
        head = 4 if schema.name == fmt.CAN_FRAMES_NAME else 0
        parts = []
        for c, data in self.scan.buffers([c for c in self.scan.chunks if c.index.get(cid) is not None]):
            idx = c.index[cid]
            for t, body in message_bodies(data, idx):
                if len(body) < 4 + head + 4:
                    raise LogError(f"{self.path}: chunk at {c.start}: block at {t} ns cut short")
                n = int.from_bytes(body[4 + head : 8 + head], "little")
                if 12 + 8 * n > len(body):
                    raise LogError(f"{self.path}: chunk at {c.start}: block at {t} ns holds fewer than its {n} records")
                parts.append(np.frombuffer(body[12 : 12 + 8 * n], "<u8").astype(np.int64))
        return np.concatenate(parts) if parts else np.zeros(0, np.int64)

    def solutions(self, progress: Callable[[int, int], None] | None = None) -> Iterator[tuple[int, dict[str, Any]]]:
        """(log_time ns, record) of every tick on /hexapose/solution, either encoding, chunk by
        chunk (time order within a chunk; the recorder writes chunks in time order).

        Records have the shape of :data:`hexapose.replay.format.SOLUTION_SCHEMA`; those of a
        compact log carry no pose (see :func:`hexapose.replay.format.tick_records`)."""
        cid = self.channel_id(fmt.TOPIC_SOLUTION)
        if cid is None:
            return
        chunks = [c for c in self.scan.chunks if c.index.get(cid) is not None]
        for k, (c, data) in enumerate(self.scan.buffers(chunks)):
            yield from self.solutions_in(c, data)
            if progress is not None:
                progress(k + 1, len(chunks))

    def solutions_in(self, c: ChunkInfo, data: Any) -> list[tuple[int, dict[str, Any]]]:
        """(log_time, record) of the /hexapose/solution ticks of one chunk (its records `data`), by time."""
        cid = self.channel_id(fmt.TOPIC_SOLUTION)
        idx = c.index.get(cid) if cid is not None else None
        if idx is None:
            return []
        compact = self.is_compact(fmt.TOPIC_SOLUTION)
        rows: list[tuple[int, dict[str, Any]]] = []
        for t, body in message_bodies(data, idx):
            try:
                if compact:
                    rows.extend(fmt.tick_records(fmt.decode_ticks_block(body)))
                else:
                    rows.append((t, json.loads(body.tobytes())))
            except ValueError as exc:
                raise LogError(f"{self.path}: chunk at {c.start}: malformed solution record at {t} ns: {exc}") from exc
        rows.sort(key=lambda x: x[0])
        return rows

    def frames_in(self, topics: list[str], c: ChunkInfo, data: Any) -> Frames:
        """The frames of `topics` in one chunk (its records `data`), in time order."""
        parts = []
        for topic in topics:
            reader = FrameReader(self, topic, chunks=[c])
            if reader.chunks:
                reader.take(c, data)
                parts.append(reader.result())
        return Frames.concat(parts) if parts else Frames.empty()

    def chunks_of(self, topics: list[str]) -> list[ChunkInfo]:
        """The chunks holding messages of any of `topics`, in file order."""
        cids = {self.channel_id(t) for t in topics} - {None}
        return [c for c in self.scan.chunks if any(k in c.index for k in cids)]

    def iter_frames(self, topics: list[str], progress: Callable[[int, int], None] | None = None) -> Iterator[Frames]:
        """The frames of `topics` chunk by chunk (time order within each chunk; the recorder
        writes chunks in time order): memory for one chunk, whatever the file's size."""
        chunks = self.chunks_of(topics)
        for k, (c, data) in enumerate(self.scan.buffers(chunks)):
            yield self.frames_in(topics, c, data)
            if progress is not None:
                progress(k + 1, len(chunks))

    def json_messages(self, topic: str) -> list[tuple[int, dict[str, Any]]]:
        """(log_time ns, record) of a JSON topic, sorted by time (the ticks of a compact
        /hexapose/solution as records too)."""
        cid = self.channel_id(topic)
        if cid is None:
            return []
        if topic == fmt.TOPIC_SOLUTION and self.is_compact(topic):
            rows = sorted(self.solutions(), key=lambda x: x[0])
            if self.channel_id(fmt.TOPIC_TX) is not None:
                self._published_into(rows)
            return rows
        out: list[tuple[int, dict[str, Any]]] = []
        loads = json.loads
        for c in self.scan.chunks:
            idx = c.index.get(cid)
            if idx is None:
                continue
            data = self.scan.chunk_data(c)
            mv = memoryview(data)
            for t, off in idx.tolist():
                length = int.from_bytes(mv[off + 1 : off + 9], "little")
                try:
                    out.append((t, loads(mv[off + 31 : off + 9 + length].tobytes())))
                except ValueError as exc:  # a writer without chunk CRCs: damage shows only here
                    raise LogError(f"{self.path}: chunk {c.number} at byte {c.start}: message at offset {off} of {topic} is not JSON ({exc})") from exc
        out.sort(key=lambda x: x[0])
        return out


def u64_at(buf: Any, pos: np.ndarray) -> np.ndarray:
    """The little-endian uint64 at each byte position `pos` of `buf` (positions need no alignment).

    A read-only uint64 view of the buffer with a stride of one byte: element i
    is bytes i..i+7, so one gather reads every field (no (n, 8) byte gather)."""
    n = len(buf) - 7
    if n <= 0:
        return np.zeros(len(pos), np.uint64)
    view = np.ndarray((n,), dtype="<u8", buffer=buf, offset=0, strides=(1,))
    return view[pos]


def _shipped_dbc(raw: bytes) -> Path | None:
    """The shipped DBC file whose bytes are `raw`, if any."""
    from hexapose.dbc import path as dbc_path

    for name in ("hexapose.dbc", "hexapose_fd.dbc"):
        p = dbc_path(name)
        try:
            if p.stat().st_size == len(raw) and p.read_bytes() == raw:
                return p
        except OSError:
            continue
    return None


def apply_sigma_overrides(geometry: Any, solver_cfg: dict[str, Any]) -> Any:
    """The geometry with the daemon's [solver] length/passive/encoder sigma overrides (None = keep)."""
    over = {k: solver_cfg.get(k) for k in ("length_sigma", "passive_sigma", "encoder_sigma") if solver_cfg.get(k) is not None}
    if not over:
        return geometry
    return replace(geometry, sensors=replace(geometry.sensors, **over))
