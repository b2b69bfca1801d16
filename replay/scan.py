"""A tolerant, fast scanner of MCAP files, finished or cut off.

It walks the top-level records of the data section once, without parsing the
messages inside the chunks one by one: a chunk is checked (decompressed, CRC
compared) and its messages are known from the message-index records that the
writer puts after it (``(log_time, offset)`` pairs, parsed with numpy).  A
file that ends in the middle of a record (SIGKILL, power loss, disk full)
simply ends there: everything before the last complete chunk is kept.

Used by ``replay info`` (counts, rates, gaps), ``replay recover`` (copies the
good chunks byte for byte and writes a fresh summary) and the replay readers
(they decompress a chunk once and slice the messages they need out of it).

Damage (a flipped byte, a torn write, a corrupt length) never turns into
changed values: every chunk's CRC is checked before its bytes are used, a
message index that does not match its chunk is rebuilt from the chunk, an
attachment whose CRC fails is dropped, and a record whose length or fields
make no sense is skipped by resynchronising on the next well-formed record.
Everything skipped is listed in :attr:`Scan.damage` (chunk number, byte
offset, reason); :meth:`Scan.damage_summary` says it in one line.
"""

from __future__ import annotations

import io
import mmap
import os
import struct
import threading
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import numpy as np
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import Attachment, Channel, Header, Metadata, Schema

from hexapose.solvers.errors import HexaposeError

MAGIC = b"\x89MCAP0\r\n"
_OPLEN = struct.Struct("<BQ")
_CHUNK_HEAD = struct.Struct("<QQQI")  # start, end, uncompressed size, uncompressed crc
_MSG_HEAD = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time

try:
    import zstandard as _zstd
except ImportError:  # pragma: no cover
    _zstd = None  # type: ignore[assignment]
try:
    import lz4.frame as _lz4
except ImportError:  # pragma: no cover
    _lz4 = None  # type: ignore[assignment]


CACHE_BYTES = 256 * 2**20
"""Decompressed chunk data a Scan keeps for further passes (bytes)."""

TAIL_CHECKED = 3
"""Complete chunks at the end of a file whose CRC scan(verify="tail") checks."""


class LogError(HexaposeError):
    """A file is not an MCAP log hexapose can read."""


class DamagedChunk(LogError):
    """A chunk fails to decompress or its CRC does not match: its bytes were changed."""

    def __init__(self, path: Path, chunk: "ChunkInfo", reason: str):
        self.chunk = chunk
        self.reason = reason
        super().__init__(f"{path}: chunk {chunk.number} at byte {chunk.start} is damaged: {reason}")


@dataclass
class ChunkInfo:
    """One complete chunk of the data section.

    start, end: byte range of the Chunk record in the file (opcode included).
    data_start, data_len: range of the (compressed) records inside it.
    index: channel id -> (n, 2) uint64 array of (log_time ns, offset in the
        uncompressed chunk) pairs, one per message.
    index_range: byte range of the message-index records that followed the
        chunk in the file, or None when they were missing or cut off (the index
        was then rebuilt by reading the chunk).
    """

    start: int
    end: int
    message_start_time: int
    message_end_time: int
    uncompressed_size: int
    uncompressed_crc: int
    compression: str
    data_start: int
    data_len: int
    index: dict[int, np.ndarray] = field(default_factory=dict)
    index_range: tuple[int, int] | None = None
    number: int = 0  # 1-based place among the file's chunk records (damaged ones included)

    @property
    def messages(self) -> int:
        return sum(len(v) for v in self.index.values())


@dataclass
class Damage:
    """One damaged part of a file: kind ("chunk", "attachment", "record"), chunk number (or None), byte offset, why."""

    kind: str
    number: int | None
    offset: int
    reason: str

    def __str__(self) -> str:
        what = f"chunk {self.number}" if self.kind == "chunk" and self.number else self.kind
        return f"{what} at byte {self.offset}: {self.reason}"


@dataclass
class Scan:
    """What a file holds.  `items` keeps the order of the top-level records kept
    (("chunk", ChunkInfo) or ("attachment"/"metadata"/"schema"/"channel", (start, end, record)))."""

    path: Path
    size: int
    header: Header | None = None
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    chunks: list[ChunkInfo] = field(default_factory=list)
    attachments: list[Attachment] = field(default_factory=list)
    metadata: list[Metadata] = field(default_factory=list)
    items: list[tuple[str, Any]] = field(default_factory=list)
    finished: bool = False  # a footer was found
    end_of_data: int = 0  # bytes of the file that were usable
    problem: str = ""  # why the scan stopped early ("" when the file is whole)
    bad_chunks: int = 0
    loose_messages: int = 0  # messages outside chunks (not supported; counted)
    damage: list[Damage] = field(default_factory=list)  # what was skipped, in file order
    rebuilt_indexes: int = 0  # chunks whose message index did not match them (rebuilt; nothing lost)
    _buf: Any = field(default=None, repr=False)
    _cache: dict[int, bytes] = field(default_factory=dict, repr=False)
    _cached: int = 0
    _verified: set[int] = field(default_factory=set, repr=False)

    def damage_summary(self) -> str:
        """One line on what of the file could not be read ("" when it is whole and finished)."""
        parts = []
        if self.damage:
            first = self.damage[0]
            n = len(self.damage)
            chunks = sum(1 for d in self.damage if d.kind == "chunk")
            others = n - chunks
            skipped = []
            if chunks:
                skipped.append(f"{chunks} damaged chunk{'s' if chunks > 1 else ''}")
            if others:
                skipped.append(f"{others} damaged record{'s' if others > 1 else ''}")
            parts.append(f"{str(first)}; skipped {' and '.join(skipped)} in all, read {len(self.chunks)} whole chunks ({self.messages} messages)")
        if self.rebuilt_indexes:
            parts.append(f"{self.rebuilt_indexes} message index{'es' if self.rebuilt_indexes > 1 else ''} did not match {'their chunks' if self.rebuilt_indexes > 1 else 'its chunk'} (rebuilt from the chunk; nothing lost)")
        if not self.finished and self.problem:
            parts.append(f"not finished: {self.problem} (replay recover makes it a valid file)")
        return "; ".join(parts)


    @property
    def messages(self) -> int:
        return sum(c.messages for c in self.chunks)

    def channel_counts(self) -> dict[int, int]:
        out: dict[int, int] = {}
        for c in self.chunks:
            for ch, arr in c.index.items():
                out[ch] = out.get(ch, 0) + len(arr)
        return out

    def topic_channel(self, topic: str) -> int | None:
        for cid, ch in self.channels.items():
            if ch.topic == topic:
                return cid
        return None

    def times(self, channel_id: int) -> np.ndarray:
        """Every log_time (ns, int64) of a channel, in file order."""
        parts = [c.index[channel_id][:, 0] for c in self.chunks if channel_id in c.index]
        return np.concatenate(parts).astype(np.int64) if parts else np.zeros(0, np.int64)

    def raw(self, start: int, end: int) -> memoryview:
        return memoryview(self._buf)[start:end]

    def chunk_data(self, chunk: ChunkInfo) -> bytes:
        """The uncompressed records of a chunk (kept in memory while the cache
        holds less than CACHE_BYTES, so several passes decompress once).

        The CRC is checked whenever a chunk is decompressed the first time:
        DamagedChunk (naming the chunk number and byte offset) rather than
        changed bytes."""
        key = chunk.start
        data = self._cache.get(key)
        if data is None:
            # a view of the mapped file, not a copy of the compressed bytes
            try:
                data = _decompress(chunk.compression, memoryview(self._buf)[chunk.data_start : chunk.data_start + chunk.data_len], chunk.uncompressed_size)
            except _CHUNK_ERRORS as exc:
                raise DamagedChunk(self.path, chunk, f"cannot decompress ({exc})") from exc
            if len(data) != chunk.uncompressed_size:
                raise DamagedChunk(self.path, chunk, f"decompressed to {len(data)} bytes, its header says {chunk.uncompressed_size}")
            if key not in self._verified and chunk.uncompressed_crc and zlib.crc32(data) != chunk.uncompressed_crc:
                # never hand out changed bytes, whether the scan verified this chunk or not
                raise DamagedChunk(self.path, chunk, "CRC mismatch")
            self._verified.add(key)
            if self._cached + len(data) <= CACHE_BYTES:
                self._cache[key] = data
                self._cached += len(data)
        return data

    def verify_chunk(self, chunk: ChunkInfo, scratch: bytearray) -> Any:
        """Decompress and CRC-check one chunk without caching it (zstd chunks go into `scratch`,
        which must hold its uncompressed size); returns its records, valid until the next call.
        DamagedChunk when the chunk is damaged."""
        cached = self._cache.get(chunk.start)
        if cached is not None:
            return cached  # checked when it was cached
        src = memoryview(self._buf)[chunk.data_start : chunk.data_start + chunk.data_len]
        data: bytes | memoryview
        try:
            if chunk.compression == "zstd" and _zstd is not None:
                data = memoryview(scratch)[: chunk.uncompressed_size]
                _zstd_into(data, src)
            else:
                data = _decompress(chunk.compression, src, chunk.uncompressed_size)
        except _CHUNK_ERRORS as exc:
            raise DamagedChunk(self.path, chunk, f"cannot decompress ({exc})") from exc
        if len(data) != chunk.uncompressed_size:
            raise DamagedChunk(self.path, chunk, f"decompressed to {len(data)} bytes, its header says {chunk.uncompressed_size}")
        if chunk.uncompressed_crc and zlib.crc32(data) != chunk.uncompressed_crc:
            raise DamagedChunk(self.path, chunk, "CRC mismatch")
        self._verified.add(chunk.start)
        return data

    def buffers(self, chunks: list[ChunkInfo]) -> Iterator[tuple[ChunkInfo, Any]]:
        """(chunk, its uncompressed records) for one pass over `chunks`.

        A chunk already in the cache comes from there; any other zstd chunk is
        decompressed into one buffer reused for every chunk and is valid only
        until the next item (keep copies, not views).  Fresh memory for each
        chunk would cost a page fault per 4 kB touched the first time (a third
        of the decompression time) and would leave the data cold in the cache
        for its readers; nothing is added to the cache."""
        todo = [c for c in chunks if c.start not in self._cache and c.compression == "zstd" and _zstd is not None]
        buf = bytearray(max((c.uncompressed_size for c in todo), default=0))
        for c in chunks:
            data = self._cache.get(c.start)
            if data is None and c.compression == "zstd" and _zstd is not None:
                view = memoryview(buf)[: c.uncompressed_size]
                try:
                    _zstd_into(view, memoryview(self._buf)[c.data_start : c.data_start + c.data_len])
                except _CHUNK_ERRORS as exc:
                    raise DamagedChunk(self.path, c, f"cannot decompress ({exc})") from exc
                if c.start not in self._verified and c.uncompressed_crc and zlib.crc32(view) != c.uncompressed_crc:
                    raise DamagedChunk(self.path, c, "CRC mismatch")
                yield c, view
            else:
                yield c, data if data is not None else self.chunk_data(c)

    def close(self) -> None:
        self._cache.clear()
        self._cached = 0
        buf, self._buf = self._buf, None
        if isinstance(buf, mmap.mmap):
            try:
                buf.close()
            except BufferError:
                # A view of the map is still alive: a frame held after its function returned, as
                # a sampling profiler's (Dask's, in a fleet worker, every 10 ms) keeps its locals.
                # The map goes when that last view does; the log was read all the same.
                pass

    def __enter__(self) -> "Scan":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


_ZSTD = threading.local()


def _zstd_decompressor() -> Any:
    """This thread's zstd decompressor (one context reused for every chunk; a context is not thread-safe)."""
    d = getattr(_ZSTD, "d", None)
    if d is None:
        d = _ZSTD.d = _zstd.ZstdDecompressor()
    return d


def _zstd_into(out: memoryview, data: Any) -> None:
    """Decompress one zstd chunk into `out`, which must be exactly its uncompressed size."""
    got = 0
    with _zstd_decompressor().stream_reader(data) as r:
        while got < len(out):
            n = r.readinto(out[got:])
            if not n:
                break
            got += n
    if got != len(out):
        raise LogError(f"chunk holds {got} bytes, its header says {len(out)}")


def _decompress(compression: str, data: Any, size: int) -> bytes:
    if compression == "":
        return bytes(data)
    if compression == "zstd":
        if _zstd is None:
            raise LogError("zstd-compressed chunk but the zstandard package is missing")
        return _zstd_decompressor().decompress(data, max_output_size=size)
    if compression == "lz4":
        if _lz4 is None:
            raise LogError("lz4-compressed chunk but the lz4 package is missing")
        return _lz4.decompress(bytes(data))
    raise LogError(f"unknown chunk compression {compression!r}")


def _stream(buf: Any, start: int, end: int) -> ReadDataStream:
    return ReadDataStream(io.BytesIO(buf[start:end]))


def parse_chunk_records(data: bytes, full: bool) -> tuple[dict[int, list[tuple[int, int]]], list[Schema], list[Channel]]:
    """Walk the records of an uncompressed chunk.

    full=False stops at the first message (schemas and channels come first in
    hexapose's files); full=True reads every record and builds the message index.
    """
    index: dict[int, list[tuple[int, int]]] = {}
    schemas: list[Schema] = []
    channels: list[Channel] = []
    pos, n = 0, len(data)
    unpack_oplen = _OPLEN.unpack_from
    unpack_msg = _MSG_HEAD.unpack_from
    while pos + 9 <= n:
        op, length = unpack_oplen(data, pos)
        body = pos + 9
        if body + length > n:
            break
        if op == Opcode.MESSAGE:
            if not full:
                break
            cid, _seq, log_time, _pub = unpack_msg(data, body)
            index.setdefault(cid, []).append((log_time, pos))
        elif op == Opcode.SCHEMA:
            schemas.append(Schema.read(_stream(data, body, body + length)))
        elif op == Opcode.CHANNEL:
            channels.append(Channel.read(_stream(data, body, body + length)))
        pos = body + length
    return index, schemas, channels


def _parse_message_index(buf: Any, body: int, length: int) -> tuple[int, np.ndarray]:
    (cid,) = struct.unpack_from("<H", buf, body)
    (nbytes,) = struct.unpack_from("<I", buf, body + 2)
    if 6 + nbytes != length or nbytes % 16:
        raise LogError("malformed message index")
    arr = np.frombuffer(buf, dtype="<u8", count=nbytes // 8, offset=body + 6).reshape(-1, 2)
    return cid, arr.copy()


#: Opcodes a data section may hold (the rest only appear in the summary section).
_DATA_OPCODES = {
    Opcode.HEADER, Opcode.FOOTER, Opcode.SCHEMA, Opcode.CHANNEL, Opcode.MESSAGE, Opcode.CHUNK,
    Opcode.MESSAGE_INDEX, Opcode.ATTACHMENT, Opcode.METADATA, Opcode.DATA_END,
}
_SUMMARY_OPCODES = {
    Opcode.SCHEMA, Opcode.CHANNEL, Opcode.CHUNK_INDEX, Opcode.ATTACHMENT_INDEX, Opcode.METADATA_INDEX,
    Opcode.STATISTICS, Opcode.SUMMARY_OFFSET, Opcode.FOOTER,
}
_COMPRESSIONS = ("", "zstd", "lz4")
#: What a damaged record raises when its fields are parsed (mcap's readers and struct).
_PARSE_ERRORS: tuple[type[BaseException], ...] = (struct.error, ValueError, McapError, IndexError, OverflowError)
_DECOMPRESS_ERRORS: tuple[type[BaseException], ...] = (ValueError, RuntimeError, MemoryError, OverflowError) + ((_zstd.ZstdError,) if _zstd is not None else ())
#: What a damaged chunk raises when it is decompressed, LogError included.
_CHUNK_ERRORS: tuple[type[BaseException], ...] = (LogError, *_DECOMPRESS_ERRORS)
#: What a damaged record raises when it is parsed, LogError included.
_RECORD_ERRORS: tuple[type[BaseException], ...] = (LogError, *_PARSE_ERRORS)


def _chunk_fields(buf: Any, body: int, end: int) -> tuple[int, int, int, int, str, int, int] | str:
    """(start_t, end_t, usize, ucrc, compression, data_start, data_len) of a Chunk record, or why it is not one."""
    length = end - body
    if length < 40:
        return f"chunk record of {length} bytes is too short"
    start_t, end_t, usize, ucrc = _CHUNK_HEAD.unpack_from(buf, body)
    (clen,) = struct.unpack_from("<I", buf, body + 28)
    if clen > 16 or 40 + clen > length:
        return f"compression name of {clen} bytes"
    try:
        compression = bytes(buf[body + 32 : body + 32 + clen]).decode("ascii")
    except UnicodeDecodeError:
        return "compression name is not text"
    if compression not in _COMPRESSIONS:
        return f"unknown compression {compression!r}"
    (dlen,) = struct.unpack_from("<Q", buf, body + 32 + clen)
    if 40 + clen + dlen != length:
        return f"record length {length} does not match its contents ({40 + clen + dlen})"
    if usize > 1 << 32:
        return f"uncompressed size {usize} is implausible"
    return start_t, end_t, usize, ucrc, compression, body + 40 + clen, dlen


def _plausible_record(buf: Any, pos: int, size: int, depth: int = 0) -> bool:
    """Whether a well-formed record the scanner can go on from starts at `pos` (used to resynchronise after damage).

    A chunk must be self-consistent (its inner lengths add up to its record
    length); an attachment must pass its CRC; a metadata record must parse and
    be followed by another plausible record."""
    if pos + 9 > size:
        return False
    op, length = _OPLEN.unpack_from(buf, pos)
    body, end = pos + 9, pos + 9 + length
    if end > size:
        return False
    if op == Opcode.CHUNK:
        return not isinstance(_chunk_fields(buf, body, end), str)
    if op == Opcode.DATA_END:
        return length == 4 and (end + 9 > size or buf[end] in _SUMMARY_OPCODES)
    if op == Opcode.FOOTER:
        return length == 20 and bytes(buf[end : end + 8]) == MAGIC
    if op == Opcode.ATTACHMENT:
        if length < 4:
            return False
        crc = struct.unpack_from("<I", buf, end - 4)[0]
        return crc != 0 and zlib.crc32(buf[body : end - 4]) == crc
    if op == Opcode.METADATA and depth == 0:
        try:
            Metadata.read(_stream(buf, body, end))
        except _PARSE_ERRORS:
            return False
        return _plausible_record(buf, end, size, depth + 1)
    return False


def _resync(buf: Any, pos: int, size: int) -> int | None:
    """The offset of the next plausible record at or after `pos`, or None."""
    candidates = (Opcode.CHUNK, Opcode.DATA_END, Opcode.FOOTER, Opcode.ATTACHMENT, Opcode.METADATA)
    while pos < size:
        nxt = [i for i in (buf.find(bytes([op]), pos) for op in candidates) if i >= 0]
        if not nxt:
            return None
        i = min(nxt)
        if _plausible_record(buf, i, size):
            return i
        pos = i + 1
    return None


def _after_damage(buf: Any, body: int, end: int, size: int) -> int | None:
    """Where to go on after a record that failed to parse: its end when a well-formed record (or the
    end of the file) follows, else the next well-formed record (its length may be the damaged part)."""
    if end == size or (end < size and (_plausible_record(buf, end, size) or buf[end] == Opcode.MESSAGE_INDEX and _index_record_ok(buf, end, size))):
        return end
    return _resync(buf, body, size)


def _index_record_ok(buf: Any, pos: int, size: int) -> bool:
    if pos + 15 > size:
        return False
    op, length = _OPLEN.unpack_from(buf, pos)
    (nbytes,) = struct.unpack_from("<I", buf, pos + 11)
    return op == Opcode.MESSAGE_INDEX and length == 6 + nbytes and nbytes % 16 == 0 and pos + 9 + length <= size


def _u64s(raw: np.ndarray, at: np.ndarray) -> np.ndarray:
    """The little-endian uint64 at each byte position `at` of the uint8 array `raw`."""
    if len(raw) < 8:
        return np.zeros(len(at), np.uint64)
    # a uint64 view with a stride of one byte: element i is bytes i..i+7 (one gather, no alignment needed)
    view = np.ndarray((len(raw) - 7,), dtype="<u8", buffer=raw, offset=0, strides=(1,))
    return view[at]


def _index_matches(data: Any, index: dict[int, np.ndarray]) -> bool:
    """Whether a chunk's message index is right and complete: every (log_time, offset) points at a
    Message record of that channel and log time, and no Message record of the chunk is left out
    (the records between the indexed messages are schemas and channels only)."""
    raw = np.frombuffer(data, np.uint8)
    n = len(raw)
    parts = []
    for cid, arr in index.items():
        if not len(arr):
            continue
        offs = arr[:, 1].astype(np.int64)
        if offs.min() < 0 or offs.max() + 31 > n:
            return False
        if not (raw[offs] == Opcode.MESSAGE).all():
            return False
        got_cid = raw[offs + 9].astype(np.uint16) | (raw[offs + 10].astype(np.uint16) << 8)
        if not (got_cid == cid).all() or not (_u64s(raw, offs + 15) == arr[:, 0]).all():
            return False
        parts.append(offs)
    offs = np.sort(np.concatenate(parts)) if parts else np.zeros(0, np.int64)
    lens = _u64s(raw, offs + 1).astype(np.int64) if len(offs) else offs
    ends = offs + 9 + lens
    if len(offs) and (ends.max() > n or (ends[:-1] > offs[1:]).any()):
        return False
    # walk what lies between the indexed messages (and before / after them): no message may hide there
    starts = np.concatenate(([0], ends))
    stops = np.concatenate((offs, [n]))
    for a, b in zip(starts[starts < stops].tolist(), stops[starts < stops].tolist()):
        while a < b:
            if a + 9 > b:
                return False
            op, length = _OPLEN.unpack_from(data, a)
            if op == Opcode.MESSAGE or a + 9 + length > b:
                return False
            a += 9 + length
    return True


def scan(path: str | os.PathLike[str], *, verify: bool | str = "all") -> Scan:
    """Scan a (possibly truncated or damaged) MCAP file.  Raises LogError when it is not MCAP at all.

    verify: which chunks are decompressed, their CRC compared and their message
    index checked against their records: "all" / True (default) every chunk;
    "tail" the last TAIL_CHECKED complete chunks, where a crash or a torn write
    can leave damage (the writer fsyncs chunk by chunk); "none" / False none.
    A chunk that fails is dropped and listed in ``damage`` (number, byte
    offset, reason, messages lost); an index that does not match its chunk is
    rebuilt from the chunk.  A record whose length or fields are damaged is
    skipped and the scan resynchronises on the next well-formed record.  An
    attachment whose CRC fails is dropped and listed too.  Chunks the scan did
    not verify are checked when first decompressed (:meth:`Scan.chunk_data`).
    """
    if verify is True:
        verify = "all"
    elif verify is False:
        verify = "none"
    if verify not in ("all", "tail", "none"):
        raise ValueError(f"verify must be 'all', 'tail' or 'none', not {verify!r}")
    p = Path(path)
    try:
        f = open(p, "rb")
    except OSError as exc:
        raise LogError(f"{p}: cannot open: {exc.strerror or exc}") from exc
    with f:
        size = os.fstat(f.fileno()).st_size
        if size < len(MAGIC):
            raise LogError(f"{p}: not an MCAP file (only {size} bytes)")
        try:
            buf: Any = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
        except OSError as exc:  # not a regular file (a FIFO, a device)
            raise LogError(f"{p}: cannot read: {exc.strerror or exc}") from exc
    if buf[:8] != MAGIC:
        buf.close()
        raise LogError(f"{p}: not an MCAP file (bad magic)")
    s = Scan(path=p, size=size, _buf=buf)
    pos = 8
    pending: ChunkInfo | None = None  # chunk whose message indexes are being read
    pending_index: dict[int, np.ndarray] = {}
    pending_start = 0
    in_summary = False
    n_chunks = 0  # chunk records seen, damaged ones included (their number in messages)

    def settle(complete: bool) -> None:
        nonlocal pending, pending_index
        if pending is None:
            return
        ch = pending
        pending, pending_index_now = None, pending_index
        pending_index = {}
        if complete and pending_start >= 0 and pending_index_now:
            ch.index = pending_index_now
            ch.index_range = (pending_start, pos)
        else:  # index missing or cut off: read the chunk itself
            try:
                data = s.chunk_data(ch)
            except DamagedChunk as exc:
                damaged("chunk", ch.number, ch.start, exc.reason)
                return
            idx, _, _ = parse_chunk_records(data, full=True)
            ch.index = {k: np.array(v, dtype=np.uint64).reshape(-1, 2) for k, v in idx.items()}
            ch.index_range = None
        s.chunks.append(ch)
        s.items.append(("chunk", ch))

    def damaged(kind: str, number: int | None, at: int, reason: str) -> None:
        s.damage.append(Damage(kind, number, at, reason))
        if kind == "chunk":
            s.bad_chunks += 1

    while True:
        if pos + 9 > size:
            if pos < size:
                s.problem = f"file ends inside a record header at byte {pos}"
            elif not s.finished:
                s.problem = s.problem or "file ends without a footer (not closed)"
            break
        op, length = _OPLEN.unpack_from(buf, pos)
        body = pos + 9
        end = body + length
        if not in_summary and (op not in _DATA_OPCODES or (end > size and op != Opcode.CHUNK and _resync(buf, body, size) is not None)):
            # a damaged record header: skip to the next record that makes sense
            settle(True)
            nxt = _resync(buf, body, size)
            damaged("record", None, pos, f"unreadable record (opcode 0x{op:02x}, length {length}); {'skipped ' + str((nxt or size) - pos) + ' bytes'}")
            if nxt is None:
                s.problem = f"no readable record after byte {pos}"
                pos = size
                break
            pos = nxt
            continue
        if end > size:
            # a chunk cut off by the end of the file (a crash), or one whose length is damaged:
            # damaged when a well-formed record follows somewhere
            nxt = _resync(buf, body, size) if op == Opcode.CHUNK else None
            if nxt is not None:
                settle(True)
                n_chunks += 1
                damaged("chunk", n_chunks, pos, f"record length {length} runs past the end of the file; skipped {nxt - pos} bytes")
                pos = nxt
                continue
            s.problem = f"file ends inside a record (opcode {op}, {length} bytes) at byte {pos}"
            break
        if op == Opcode.MESSAGE_INDEX and pending is not None:
            try:
                cid, arr = _parse_message_index(buf, body, length)
                pending_index[cid] = arr
            except _RECORD_ERRORS:
                pending_index = {}  # rebuilt from the chunk (settle sees pending_start < 0)
                pending_start = -1
                nxt = _after_damage(buf, body, end, size)
                damaged("record", None, pos, f"unreadable message index (length {length}); the chunk's index is rebuilt from the chunk" + (f"; skipped {nxt - pos} bytes" if nxt is not None and nxt != end else ""))
                if nxt is None:
                    settle(False)
                    s.problem = f"no readable record after byte {pos}"
                    pos = size
                    break
                pos = nxt
                continue
            pos = end
            continue
        settle(True)
        try:
            if op == Opcode.HEADER:
                s.header = Header.read(_stream(buf, body, end))
            elif op == Opcode.FOOTER:
                s.finished = True
                s.end_of_data = s.end_of_data or pos
                break
            elif op == Opcode.DATA_END:
                s.end_of_data = pos
                in_summary = True
            elif in_summary:
                # the summary is rebuilt from the data section; only its schemas and channels are
                # kept, for the channels whose first chunk was damaged
                if op == Opcode.SCHEMA:
                    sc = Schema.read(_stream(buf, body, end))
                    s.schemas.setdefault(sc.id, sc)
                elif op == Opcode.CHANNEL:
                    c = Channel.read(_stream(buf, body, end))
                    s.channels.setdefault(c.id, c)
            elif op == Opcode.CHUNK:
                n_chunks += 1
                fields = _chunk_fields(buf, body, end)
                if isinstance(fields, str):
                    nxt = _resync(buf, body, size)
                    damaged("chunk", n_chunks, pos, fields + (f"; skipped {(nxt or size) - pos} bytes" if nxt != end else ""))
                    if nxt is None:
                        s.problem = f"no readable record after byte {pos}"
                        pos = size
                        break
                    pos = nxt
                    continue
                start_t, end_t, usize, ucrc, compression, dstart, dlen = fields
                ch = ChunkInfo(pos, end, start_t, end_t, usize, ucrc, compression, dstart, dlen, number=n_chunks)
                if not s.channels:  # hexapose's writer registers schemas and channels in the first chunk
                    try:
                        data = s.chunk_data(ch)
                    except DamagedChunk as exc:
                        damaged("chunk", n_chunks, pos, exc.reason)
                        pos = end
                        continue
                    _, schemas, channels = parse_chunk_records(data, full=False)
                    for sc in schemas:
                        s.schemas[sc.id] = sc
                    for c in channels:
                        s.channels[c.id] = c
                pending, pending_index, pending_start = ch, {}, end
            elif op == Opcode.SCHEMA:
                sc = Schema.read(_stream(buf, body, end))
                s.schemas[sc.id] = sc
                s.items.append(("schema", (pos, end, sc)))
            elif op == Opcode.CHANNEL:
                c = Channel.read(_stream(buf, body, end))
                s.channels[c.id] = c
                s.items.append(("channel", (pos, end, c)))
            elif op == Opcode.ATTACHMENT:
                a = Attachment.read(_stream(buf, body, end))
                crc = struct.unpack_from("<I", buf, end - 4)[0] if length >= 4 else 0
                if crc and zlib.crc32(buf[body : end - 4]) != crc:
                    damaged("attachment", None, pos, f"attachment {a.name!r}: CRC mismatch")
                else:
                    s.attachments.append(a)
                    s.items.append(("attachment", (pos, end, a)))
            elif op == Opcode.METADATA:
                m = Metadata.read(_stream(buf, body, end))
                s.metadata.append(m)
                s.items.append(("metadata", (pos, end, m)))
            elif op == Opcode.MESSAGE:
                s.loose_messages += 1
        except _PARSE_ERRORS as exc:
            nxt = _after_damage(buf, body, end, size)
            damaged("record", None, pos, f"unreadable {Opcode(op).name.lower()} record ({type(exc).__name__}: {exc})" + (f"; skipped {(nxt or size) - pos} bytes" if nxt != end else ""))
            if nxt is None:
                s.problem = f"no readable record after byte {pos}"
                pos = size
                break
            end = nxt
        pos = end
        s.end_of_data = pos if not in_summary else s.end_of_data
    settle(not (pos + 9 > size or s.problem))
    todo = s.chunks if verify == "all" else s.chunks[-TAIL_CHECKED:] if verify == "tail" else []
    # one scratch buffer for every check: verifying a file does not fill the cache (memory stays bounded)
    scratch = bytearray(max((c.uncompressed_size for c in todo if c.start not in s._cache), default=0))
    for c in list(todo):
        try:
            data = s.verify_chunk(c, scratch)
        except DamagedChunk as exc:
            damaged("chunk", c.number, c.start, exc.reason)
            s.chunks.remove(c)
            s.items = [it for it in s.items if it[1] is not c]
            continue
        if not _index_matches(data, c.index):  # a damaged message index: the chunk itself is the truth
            idx, _, _ = parse_chunk_records(data, full=True)
            c.index = {k: np.array(v, dtype=np.uint64).reshape(-1, 2) for k, v in idx.items()}
            c.index_range = None
            s.rebuilt_indexes += 1
    # channels registered in the middle of a chunk (not hexapose's writer): find them
    missing = {cid for c in s.chunks for cid in c.index} - set(s.channels)
    if missing:
        for c in s.chunks:
            _, schemas, channels = parse_chunk_records(s.chunk_data(c), full=True)
            for sc in schemas:
                s.schemas[sc.id] = sc
            for chn in channels:
                s.channels[chn.id] = chn
    return s


def iter_chunk_messages(s: Scan, channel_ids: set[int] | None = None) -> Iterator[tuple[int, int, bytes]]:
    """(channel id, log_time ns, data) of every message, chunk by chunk (file order
    within a chunk is by channel then time, not global time order)."""
    for c in s.chunks:
        wanted = [k for k in c.index if channel_ids is None or k in channel_ids]
        if not wanted:
            continue
        data = s.chunk_data(c)
        for cid in wanted:
            for t, off in c.index[cid].tolist():
                (length,) = struct.unpack_from("<Q", data, off + 1)
                yield cid, int(t), data[off + 31 : off + 9 + length]
