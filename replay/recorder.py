"""The MCAP recorder the daemon loop writes through.

The loop calls, once per tick, :meth:`Recorder.frames_in` and
:meth:`~Recorder.frames_out` (the tick's frames packed into one record,
:class:`hexapose.replay.format.FramePacker`), :meth:`~Recorder.sample_set` and
:meth:`~Recorder.solution`, and :meth:`~Recorder.diagnostics` once a second; each
call only appends a tuple to a bounded in-memory queue (a ``collections.deque``:
no lock, no syscall, never waits).  A writer thread drains the queue into
blocks (the compact encoding of :mod:`hexapose.replay.format`) and writes them
with the ``mcap`` package's Writer.  Both this class and
:class:`hexapose.replay.recorder_process.RecorderProcess` implement
:class:`RecorderLike`.

- **Full queue:** the record is dropped and counted per topic; the counts are in
  :meth:`~Recorder.state` and a ``dropped`` event goes into the log
  (/hexapose/recorder) at the next chunk boundary.
- **Crash safety:** a chunk is closed every ``chunk_seconds`` (default 0.25 s)
  with ``Writer.flush()`` (which finalises the chunk in progress and its message
  index) and the file is flushed to the kernel (and ``fsync``-ed when
  ``fsync=True``).  After a SIGKILL everything but the last open chunk is in the
  file; ``hexapose replay recover`` rewrites it into an indexed file.
- **Rotation:** by size (``rotate_bytes``), by age (``rotate_seconds``) and on
  :meth:`~Recorder.rotate` (the daemon calls it on SIGHUP).  Files are named
  ``hexapose-YYYYmmdd-HHMMSS.mcap`` (UTC; ``-1``, ``-2``... when a name is taken).
  Each file is self-contained: the DBC, the geometry and the configuration are
  attached to every file.
- **Retention:** after each new file, the oldest files of the directory
  (``hexapose-*.mcap``) are deleted while there are more than ``keep_files``
  or they total more than ``keep_bytes``.
- **Closing** waits while the writer makes progress (no fixed timeout that a big
  backlog could outrun); it gives up only on a writer stalled for CLOSE_STALL_S.
- **Errors** (disk full, I/O error, unwritable directory): recording stops, the
  state becomes ``"error"`` with the message, later records are counted as
  dropped; nothing is raised into the caller.  :meth:`~Recorder.rotate` tries
  again with a new file (so freeing space and sending SIGHUP resumes recording).
"""

from __future__ import annotations

import collections
import datetime as _dt
import io
import json
import os
import re
import socket
import threading
import time
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Protocol, runtime_checkable

import numpy as np
from mcap.writer import CompressionType, Writer

from hexapose.replay.errors import RecordingError

from . import format as fmt
from . import scene

_RX, _TX, _SAMPLE, _SOLUTION, _DIAG = range(5)
_KIND_TOPIC = (fmt.TOPIC_RX, fmt.TOPIC_TX, fmt.TOPIC_SAMPLE_SET, fmt.TOPIC_SOLUTION, fmt.TOPIC_DIAGNOSTICS)
_RXB, _TXB = 5, 6
"""Queue kinds of a packed record (one tick's frames, :class:`hexapose.replay.format.FramePacker` rows);
counted as _RX / _TX (their kind - 5)."""
SINGLE_RUN = 512
"""Most single frames (frame_in / frame_out calls in a row) the writer packs into one record."""


ENCODINGS = ("compact", "json")

_NAME_RE = re.compile(r"^(?P<prefix>.+)-(?P<stamp>\d{8}-\d{6})(?:-(?P<n>\d+))?\.mcap$")


CLOSE_STALL_S = 10.0
"""s: close() gives up when the writer made no progress for this long (it never gives up on a
writer that is still writing: a big backlog on a busy machine only takes longer)."""


def hexapose_version() -> str:
    """The installed hexapose version ("unknown" when not installed)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("hexapose")
    except PackageNotFoundError:  # pragma: no cover - not installed
        return "unknown"


def default_directory() -> Path | None:
    """``$LOGS_DIRECTORY`` (systemd's LogsDirectory=; the first entry if several), else None."""
    value = os.environ.get("LOGS_DIRECTORY", "")
    first = value.split(":")[0].strip()
    return Path(first) if first else None


def shipped_dbc(fd: bool = False) -> bytes | None:
    """The DBC shipped in hexapose.dbc (hexapose_fd.dbc when `fd`), or None if absent."""
    try:
        from importlib.resources import files

        res = files("hexapose.dbc").joinpath("hexapose_fd.dbc" if fd else "hexapose.dbc")
        return res.read_bytes() if res.is_file() else None
    except (ModuleNotFoundError, OSError):
        return None


def _read_source(value: str | os.PathLike[str] | bytes | None, what: str) -> bytes | None:
    """File content of a path, or the text itself (a str holding a newline is text, not a path)."""
    if value is None:
        return None
    if isinstance(value, bytes):
        return value
    if isinstance(value, str) and "\n" in value:
        return value.encode()
    try:
        return Path(value).read_bytes()
    except OSError as exc:
        raise RecordingError(f"recording: cannot read the {what} to attach ({value}): {exc.strerror or exc}") from exc


def log_files(directory: str | os.PathLike[str], prefix: str = "hexapose") -> list[Path]:
    """The recorder's files in `directory`, oldest first (by the time in their names)."""
    out: list[tuple[str, int, Path]] = []
    try:
        entries = list(Path(directory).iterdir())
    except OSError:
        return []
    for p in entries:
        m = _NAME_RE.match(p.name)
        if m and m.group("prefix") == prefix and p.is_file():
            out.append((m.group("stamp"), int(m.group("n") or 0), p))
    out.sort()
    return [p for _, _, p in out]


def _flatten(d: Mapping[str, Any], prefix: str = "") -> dict[str, str]:
    out: dict[str, str] = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, Mapping):
            out.update(_flatten(v, key + "."))
        else:
            out[key] = v if isinstance(v, str) else json.dumps(v, default=str)
    return out


@runtime_checkable
class RecorderLike(Protocol):
    """What the daemon loop records through: :class:`Recorder` (a writer thread in the
    daemon's process) and :class:`hexapose.replay.recorder_process.RecorderProcess` (the
    same Recorder in a child process) both implement it.

    Every recording call returns at once and never raises: a full queue or a failed
    file counts the record as dropped and shows in :meth:`state`.  Times are wall-clock
    nanoseconds; values in m and rad.
    """

    def frames_in(self, record: bytes) -> None:
        """The frames one tick received, as one record of packed rows (format.FramePacker)."""
        ...

    def frames_out(self, record: bytes) -> None:
        """The frames one tick sent (packed rows)."""
        ...

    def frame_in(self, msg: Any, t_ns: int | None = None) -> None:
        """One received ``can.Message`` (tools and tests; the loop uses frames_in)."""
        ...

    def frame_out(self, msg: Any, t_ns: int | None = None) -> None:
        """One sent ``can.Message``."""
        ...

    def sample_set(self, t_ns: int, sample: int, values: Mapping[str, float]) -> None:
        """The coherent set a solve takes (t_ns: its newest frame's receive time)."""
        ...

    def solution(self, t_ns: int, record: Mapping[str, Any]) -> None:
        """One tick's decision (format.SOLUTION_SCHEMA shape), t_ns: when its frames were sent."""
        ...

    def tick(self, t_ns: int, row: bytes, pose: tuple[Iterable[float], Iterable[float]] | None = None) -> None:
        """One tick's decision as its packed Ticks row (format.pack_tick), and its valid pose or None."""
        ...

    def diagnostics(self, t_ns: int, record: Mapping[str, Any]) -> None:
        """The daemon's diagnostics (about once a second)."""
        ...

    def start(self) -> Any:
        """Open the first file; a failure shows as state "error".  Returns self."""
        ...

    def rotate(self) -> None:
        """Start a new file soon (safe from a signal handler)."""
        ...

    def close(self, timeout: float | None = None) -> None:
        """Write what is queued and finish the file (waits while the writer makes progress)."""
        ...

    def state(self) -> dict[str, Any]:
        """{"state": idle|recording|error|closed, "file", "files", "written", "dropped", ...}."""
        ...

    @property
    def files(self) -> list[str]:
        """Every file opened so far, in order."""
        ...


class Recorder:
    """Non-blocking MCAP recorder (writer thread behind a bounded queue).

    directory: where the files go (created if missing); default
        ``$LOGS_DIRECTORY``.
    dbc, geometry: path (or text) of the DBC and of the geometry TOML to attach;
        the DBC defaults to the one shipped with hexapose (``fd`` picks the FD one).
    config: the effective configuration (a JSON-able mapping), attached as
        ``config.json`` and repeated, flattened, in the ``config`` metadata.
    metadata: extra key/values for the ``hexapose`` metadata record
        (e.g. ``method``, ``geometry_name``, ``rate_hz``).
    rotate_bytes, rotate_seconds: start a new file past this size (bytes) / age (s);
        None disables.
    keep_bytes, keep_files: retention limit over the directory's files; None = keep all.
    queue_size: records the queue holds before dropping.
    chunk_seconds: the longest a record waits in memory before it is in the file
        (one chunk per interval).  Must be <= 0.5 for the 1 s crash guarantee.
    fsync: fsync the file after each chunk (power-loss safety; SIGKILL safety
        only needs the flush).
    compression: "zstd", "lz4" or "none" (chunk compression).
    fd: CAN FD payloads (up to 64 bytes) are expected; sets the frame record size.
    bus_channel: the bus channel name (e.g. "vcan0"), kept in the frame channels' metadata.
    prefix: file name prefix.
    encoding: "compact" (default: frames and ticks as CDR blocks, see
        :mod:`hexapose.replay.format` and docs/log-format.md) or "json" (one
        JSON message per frame and per record, the format of hexapose <= 0.1;
        kept to write such logs for tests).
    """

    def __init__(
        self,
        directory: str | os.PathLike[str] | None = None,
        *,
        dbc: str | os.PathLike[str] | bytes | None = None,
        geometry: str | os.PathLike[str] | bytes | None = None,
        config: Mapping[str, Any] | None = None,
        metadata: Mapping[str, Any] | None = None,
        rotate_bytes: int | None = 256 * 2**20,
        rotate_seconds: float | None = 3600.0,
        keep_bytes: int | None = None,
        keep_files: int | None = None,
        queue_size: int = 200_000,
        chunk_seconds: float = 0.25,
        fsync: bool = True,
        compression: str = "zstd",
        fd: bool = False,
        bus_channel: str | None = None,
        prefix: str = "hexapose",
        encoding: str = "compact",
    ) -> None:
        if directory is None:
            directory = default_directory()
            if directory is None:
                raise RecordingError("recording: no directory given and $LOGS_DIRECTORY is not set")
        self.directory = Path(directory)
        if not 0.01 <= chunk_seconds <= 0.5:
            raise RecordingError(f"recording: chunk_seconds must be in [0.01, 0.5] s, got {chunk_seconds!r}")
        if queue_size < 1:
            raise RecordingError(f"recording: queue_size must be >= 1, got {queue_size!r}")
        for name, val in (("rotate_bytes", rotate_bytes), ("keep_bytes", keep_bytes), ("keep_files", keep_files)):
            if val is not None and (not isinstance(val, int) or val < 1):
                raise RecordingError(f"recording: {name} must be a positive integer or None, got {val!r}")
        if rotate_seconds is not None and not rotate_seconds > 0:
            raise RecordingError(f"recording: rotate_seconds must be > 0 or None, got {rotate_seconds!r}")
        comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}.get(compression)
        if comp is None:
            raise RecordingError(f"recording: compression must be zstd, lz4 or none, got {compression!r}")
        if not re.fullmatch(r"[A-Za-z0-9_.]+", prefix):
            raise RecordingError(f"recording: prefix must be letters, digits, '_' or '.', got {prefix!r}")
        if encoding not in ENCODINGS:
            raise RecordingError(f"recording: encoding must be compact or json, got {encoding!r}")
        self.encoding = encoding
        self._compact = encoding == "compact"
        self._compression = comp
        try:
            Writer(io.BytesIO(), compression=comp)  # fails now if the codec is missing
        except Exception as exc:
            raise RecordingError(f"recording: compression {compression!r} unavailable: {exc}") from exc
        self.rotate_bytes = rotate_bytes
        self.rotate_seconds = rotate_seconds
        self.keep_bytes = keep_bytes
        self.keep_files = keep_files
        self.queue_size = int(queue_size)
        self.chunk_seconds = float(chunk_seconds)
        self.fsync = bool(fsync)
        self.prefix = prefix
        self.fd = bool(fd)
        self.bus_channel = bus_channel
        self.version = hexapose_version()
        self._record_size = fmt.frame_record_size(64 if fd else 8)
        self.width = fmt.ROW_WIDTH  # packed rows in memory; a block stores 8 data bytes per frame unless one has more
        self._packer = fmt.FramePacker(self.width)  # frame_in/frame_out's single frames, packed on the writer's side
        # compact blocks being filled (writer side): packed rows per topic, tick rows, newest valid pose
        self._blk_rows: list[list[bytes]] = [[], []]
        self._blk_t0 = [0, 0, 0]
        self._blk_n = [0, 0, 0]
        self._blk_ticks: list[bytes] = []  # the open Ticks block: packed rows (fmt.pack_tick)
        self._tf_last = -(2**63)  # log time of the last FrameTransform written (compact: 20 Hz at most)
        self._pending_set: int | None = None
        dbc_bytes = _read_source(dbc, "DBC") if dbc is not None else shipped_dbc(fd)
        self._attachments: list[tuple[str, str, bytes]] = []
        if dbc_bytes is not None:
            self._attachments.append((fmt.ATTACH_DBC, "text/x-dbc", dbc_bytes))
        geo = _read_source(geometry, "geometry")
        self._geometry_toml = geo  # for the machine's scene in every file (replay/scene.py)
        if geo is not None:
            self._attachments.append((fmt.ATTACH_GEOMETRY, "application/toml", geo))
        self._config = dict(config or {})
        if config is not None:
            self._attachments.append((fmt.ATTACH_CONFIG, "application/json", json.dumps(self._config, indent=2, default=str).encode()))
        self._metadata = {str(k): (v if isinstance(v, str) else json.dumps(v, default=str)) for k, v in (metadata or {}).items()}

        self._q: collections.deque[tuple[Any, ...]] = collections.deque()
        self._accepting = False
        self._drop_lock = threading.Lock()
        self._dropped = [0, 0, 0, 0, 0]
        self._dropped_noticed = 0
        self._written = 0
        self._written_by = [0, 0, 0, 0, 0, 0, 0]  # rx tx sample solution diag tf events
        self._state = "idle"
        self._error: str | None = None
        self._file: Path | None = None
        self._files: list[str] = []
        self._stream: Any = None
        self._writer: Writer | None = None
        self._ch: dict[str, int] = {}
        self._file_index = 0
        self._last_name = ("", -1)
        self._file_messages = 0
        self._opened_mono = 0.0
        self._next_chunk = 0.0
        self._rotate_req = False
        self._stopping = False
        self._thread: threading.Thread | None = None
        self._started = False
        self._yield_gil = True  # the writer thread lets the caller's thread run every 32 records
        self._poll = min(0.02, self.chunk_seconds / 5)
        self._chunks_closed = 0

    # ------------------------------------------------------------------ caller side (the loop)

    def frames_in(self, record: bytes) -> None:
        """Record the frames one tick received: `record` holds packed rows
        (:class:`hexapose.replay.format.FramePacker` of this recorder's ``width``).
        One call per tick; never blocks."""
        if record:
            if self._accepting and len(self._q) < self.queue_size:
                self._q.append((_RXB, record))
            else:
                self._drop(_RX, len(record) // fmt.row_size(self.width))

    def frames_out(self, record: bytes) -> None:
        """Record the frames one tick sent (packed rows, as :meth:`frames_in`)."""
        if record:
            if self._accepting and len(self._q) < self.queue_size:
                self._q.append((_TXB, record))
            else:
                self._drop(_TX, len(record) // fmt.row_size(self.width))

    def frame_in(self, msg: Any, t_ns: int | None = None) -> None:
        """Record one received ``can.Message``; its time is `t_ns` (wall-clock ns) when
        given, else its ``timestamp`` (the kernel receive time, s).

        Never blocks; the message must not be mutated afterwards.  A loop records
        a tick's frames with one :meth:`frames_in` call instead."""
        if self._accepting and len(self._q) < self.queue_size:
            self._q.append((_RX, msg, t_ns))  # packed by the writer (compact encoding): the caller pays an append
        else:
            self._drop(_RX)

    def frame_out(self, msg: Any, t_ns: int | None = None) -> None:
        """Record one sent ``can.Message``; `t_ns` = send time (wall-clock ns, default now)."""
        if self._accepting and len(self._q) < self.queue_size:
            self._q.append((_TX, msg, time.time_ns() if t_ns is None else t_ns))
        else:
            self._drop(_TX)

    def sample_set(self, t_ns: int, sample: int, values: Mapping[str, float]) -> None:
        """Record the coherent sample set handed to a solve (t_ns: wall-clock ns; values in m / rad)."""
        if self._accepting and len(self._q) < self.queue_size:
            self._q.append((_SAMPLE, t_ns, sample, values))
        else:
            self._drop(_SAMPLE)

    def solution(self, t_ns: int, record: Mapping[str, Any]) -> None:
        """Record one tick's decision (shape: :data:`hexapose.replay.format.SOLUTION_SCHEMA`).

        When ``record["pose"]`` is set and ``record["valid"]`` is not False, the
        pose also goes to /hexapose/platform_tf as a foxglove.FrameTransform."""
        if self._accepting and len(self._q) < self.queue_size:
            self._q.append((_SOLUTION, t_ns, record))
        else:
            self._drop(_SOLUTION)

    def tick(self, t_ns: int, row: bytes, pose: tuple[Iterable[float], Iterable[float]] | None = None) -> None:
        """Record one tick's decision as its packed Ticks row (compact encoding only): what
        :meth:`solution` records from a record, built by the caller without the record
        (:func:`hexapose.replay.format.tick_values`, then :func:`~hexapose.replay.format.pack_tick`).

        pose: (position (3,) m, quaternion (4,) w,x,y,z) of a valid pose, for
        /hexapose/platform_tf (at most every TF_EVERY_NS), or None.  In the JSON encoding the
        row is recorded as the record it decodes to (:func:`~hexapose.replay.format.tick_records`:
        the row's fields, not a whole solver result)."""
        if not self._compact:
            self.solution(t_ns, fmt.tick_record_of(row, pose))
            return
        if self._accepting and len(self._q) < self.queue_size:
            self._q.append((_SOLUTION, t_ns, row, pose))
        else:
            self._drop(_SOLUTION)

    def diagnostics(self, t_ns: int, record: Mapping[str, Any]) -> None:
        """Record the daemon's diagnostics (about once a second); the recorder's state is added."""
        if self._accepting and len(self._q) < self.queue_size:
            self._q.append((_DIAG, t_ns, record))
        else:
            self._drop(_DIAG)

    def _drop(self, kind: int, n: int = 1) -> None:
        with self._drop_lock:
            self._dropped[kind] += n

    # ------------------------------------------------------------------ control

    def start(self, *, thread: bool = True) -> "Recorder":
        """Open the first file and start the writer thread (`thread` False: no thread, the
        caller calls :meth:`pump`).  Never raises: a failure (e.g. an unwritable directory)
        shows as state "error"."""
        if self._thread is not None or self._started:
            return self
        self._started = True
        self._open_file()
        if thread:
            self._thread = threading.Thread(target=self._run, name="hexapose-recorder", daemon=True)
            self._thread.start()
        else:
            self._yield_gil = False  # nobody to yield to
        return self

    def rotate(self) -> None:
        """Start a new file (at the writer's next turn, within ~20 ms).  Safe from a signal handler."""
        self._rotate_req = True

    def close(self, timeout: float | None = None, *, on_wait: Callable[[], None] | None = None) -> None:
        """Write what is queued, finish the file (summary and index) and stop.  Never raises.

        Waits as long as the writer makes progress (records written, queue shrinking):
        a long backlog on a busy machine takes what it takes, however big the file.  It
        gives up (state "error") when the writer made no progress for CLOSE_STALL_S, or
        at `timeout` s when one is given.  `on_wait` is called about every 0.2 s meanwhile."""
        self._accepting = False
        self._stopping = True
        t = self._thread
        if t is not None:
            start = time.monotonic()
            last, last_t = self._progress(), start
            while t.is_alive():
                t.join(0.2)
                if on_wait is not None:
                    on_wait()
                now = time.monotonic()
                p = self._progress()
                if p != last:
                    last, last_t = p, now
                if t.is_alive() and now - last_t > CLOSE_STALL_S:
                    self._error = self._error or f"the writer made no progress for {CLOSE_STALL_S:g} s while closing ({len(self._q)} records queued)"
                    self._state = "error"
                    return
                if t.is_alive() and timeout is not None and now - start >= timeout:
                    self._error = self._error or f"writer thread did not stop within {timeout} s"
                    self._state = "error"
                    return
        else:
            self._finish_file()
        if self._state != "error":
            self._state = "closed"

    def backlog(self) -> int:
        """Records queued for the writer (a producer faster than the writer waits on this)."""
        return len(self._q)

    def _progress(self) -> tuple[int, int, int]:
        """What changes while the writer works: records written, queued, chunks closed."""
        return (self._written, len(self._q), self._chunks_closed)

    def __enter__(self) -> "Recorder":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def state(self) -> dict[str, Any]:
        """{"state": idle|recording|error|closed, "file", "files", "written", "dropped",
        "dropped_by_topic", "queued", "error"}."""
        dropped = list(self._dropped)
        return {
            "state": self._state,
            "file": str(self._file) if self._file else None,
            "files": len(self._files),
            "written": self._written,
            "dropped": sum(dropped),
            "dropped_by_topic": {t: n for t, n in zip(_KIND_TOPIC, dropped) if n},
            "queued": len(self._q),
            "chunks": self._chunks_closed,
            "error": self._error,
        }

    @property
    def files(self) -> list[str]:
        """Every file this recorder has opened, in order."""
        return list(self._files)

    # ------------------------------------------------------------------ writer thread

    def _run(self) -> None:
        try:
            while True:
                stopping = self._stopping
                self._turn(stopping)
                if stopping and not self._q:
                    break
                time.sleep(self._poll if not self._q else 0)
        except BaseException as exc:  # noqa: BLE001 - the recorder must never take the daemon down
            self._fail(exc)
        finally:
            self._finish_file()

    def _turn(self, stopping: bool = False) -> None:
        """One turn of the writer: write what is queued (until a chunk is due), close the chunk
        when due, rotate when asked or past a limit, retry a failed file on rotate."""
        self._drain()
        if self._writer is not None:
            now = time.monotonic()
            if now >= self._next_chunk:
                self._guard(self._end_chunk)
            if self._writer is not None and (
                self._rotate_req
                or (self.rotate_seconds is not None and now - self._opened_mono >= self.rotate_seconds)
                or (self.rotate_bytes is not None and self._file_messages and self._stream.tell() >= self.rotate_bytes)
            ):
                self._rotate_req = False
                self._guard(self._roll)
        elif self._rotate_req and not stopping:
            self._rotate_req = False
            self._open_file()  # retry after an error

    def pump(self) -> None:
        """The writer's work, on the calling thread, for a recorder started with
        ``start(thread=False)``: write what is queued, close a chunk when due, rotate.  Call it
        after queueing records and at least every ``chunk_seconds / 5`` (the recorder
        process's child does: one thread, no interpreter lock handed between two).  Never raises."""
        if self._thread is not None or self._stopping:
            return
        try:
            while True:
                self._turn()
                if not self._q or self._writer is None or time.monotonic() >= self._next_chunk:
                    break
        except Exception as exc:  # noqa: BLE001 - as the writer thread: recording stops, the caller goes on
            self._fail(exc)

    def _guard(self, fn: Any) -> None:
        try:
            fn()
        except Exception as exc:  # noqa: BLE001 - any write failure stops recording, never the caller
            self._fail(exc)

    def _fail(self, exc: BaseException) -> None:
        if isinstance(exc, OSError):
            msg = f"{exc.strerror or exc} (errno {exc.errno})" if exc.errno else str(exc)
        else:
            msg = f"{type(exc).__name__}: {exc}"
        self._error = f"recording stopped writing {self._file}: {msg}"
        self._state = "error"
        self._accepting = False
        w, s = self._writer, self._stream
        self._writer = None
        self._stream = None
        if s is not None:
            try:
                s.close()
            except OSError:  # the recording already failed; closing what is left must not raise again
                pass
        del w

    def _drain(self, complete: bool = False) -> None:
        """Write queued records until the queue is empty or the chunk is due
        (`complete`: until empty, for the end of a file)."""
        q = self._q
        if not q:
            return
        w = self._writer
        if w is None:  # error state: discard (already counted as drops from now on)
            counts = [0, 0, 0, 0, 0]
            rsize = fmt.row_size(self.width)
            while q:
                item = q.popleft()
                if item[0] >= _RXB:
                    counts[item[0] - _RXB] += len(item[1]) // rsize
                else:
                    counts[item[0]] += 1
            with self._drop_lock:
                for k, c in enumerate(counts):
                    self._dropped[k] += c
            return
        write = self._write_compact if self._compact else self._write_items
        try:
            while q:
                write(q, w)
                if not complete:
                    break
        except Exception as exc:  # noqa: BLE001
            self._fail(exc)

    def _write_compact(self, q: collections.deque[tuple[Any, ...]], w: Writer) -> None:
        """Compact encoding: packed frames and tick rows go into the open blocks
        (written when a block is full, spans BLOCK_NS, or a chunk ends)."""
        pop = q.popleft
        rsize = fmt.row_size(self.width)
        by = self._written_by
        rows, t0, nb = self._blk_rows, self._blk_t0, self._blk_n
        ticks = self._blk_ticks
        span, cap = fmt.BLOCK_NS, fmt.BLOCK_ROWS
        n = 0
        sleep = time.sleep
        monotonic = time.monotonic
        while q:
            item = pop()
            kind = item[0]
            if kind >= _RXB:
                k = kind - _RXB
                rec = item[1]
                c = len(rec) // rsize
                if not c:
                    continue
                t = int.from_bytes(rec[:8], "little")
                if nb[k] and (t - t0[k] >= span or nb[k] + c > cap):
                    self._flush_frames(k)
                if not nb[k]:
                    t0[k] = t
                rows[k].append(rec[: c * rsize])
                nb[k] += c
                by[k] += c
                n += c
            elif kind == _SAMPLE:
                self._pending_set = int(item[1])  # the next solution's set: its newest receive time
                continue
            elif kind == _SOLUTION:
                t = int(item[1])
                rec = item[2]
                if ticks and (t - t0[2] >= span or len(ticks) >= cap):
                    self._flush_ticks()
                if not ticks:
                    t0[2] = t
                if type(rec) is bytes:  # tick(): the row packed by the caller, and (position, quaternion) or None
                    ticks.append(rec)
                    tf = item[3]
                else:
                    set_ns = self._pending_set if rec.get("fresh") else None
                    self._pending_set = None
                    ticks.append(fmt.pack_tick(fmt.tick_row(t, rec, set_ns)))
                    pose = rec.get("pose") if rec.get("valid", True) is not False else None
                    tf = (pose["position"], pose["quaternion"]) if pose else None
                if tf is not None and fmt.tf_due(t, self._tf_last):
                    self._tf_last = t
                    w.add_message(self._ch[fmt.TOPIC_TF], t, fmt.encode_tf(t, *tf), t)
                    by[5] += 1
                by[3] += 1
                n += 1
            elif kind == _DIAG:
                t = item[1]
                drec = dict(item[2])
                drec.setdefault("timestamp", fmt.stamp(t))
                drec.setdefault("recorder", self.state())
                w.add_message(self._ch[fmt.TOPIC_DIAGNOSTICS], t, fmt.dumps(drec), t)
                by[4] += 1
                n += 1
            else:  # single can.Messages (frame_in / frame_out): a run of one kind packed into one record
                # (at most SINGLE_RUN frames, all within BLOCK_NS of the first: a block's time span holds)
                packer = self._packer
                t_first = fmt.frame_ns(item[1], item[2])
                packer.add_message(item[1], t_first)
                left = SINGLE_RUN - 1
                while left and q and q[0][0] == kind:
                    t = fmt.frame_ns(q[0][1], q[0][2])
                    if t - t_first >= span:
                        break
                    packer.add_message(pop()[1], t)
                    left -= 1
                q.appendleft((kind + _RXB, packer.take()))
                continue
            if n >= 32:
                self._written += n
                self._file_messages += n
                n = 0
                if self._yield_gil:
                    sleep(0)  # let the loop thread have the GIL
                if monotonic() >= self._next_chunk:
                    break  # a backlog must not grow the chunk: close it on time (crash safety)
        self._written += n
        self._file_messages += n

    def _flush_frames(self, k: int) -> None:
        """Write the open CanFrames block of topic k (0 rx, 1 tx)."""
        if not self._blk_n[k]:
            return
        rows = b"".join(self._blk_rows[k])
        self._blk_rows[k] = []
        self._blk_n[k] = 0
        _, t0, msg = fmt.encode_frames_block(rows, self.width)
        assert self._writer is not None
        self._writer.add_message(self._ch[fmt.TOPIC_RX if k == 0 else fmt.TOPIC_TX], t0, msg, t0)

    def _flush_ticks(self) -> None:
        """Write the open Ticks block."""
        if not self._blk_ticks:
            return
        rows = b"".join(self._blk_ticks)  # packed rows (fmt.pack_tick)
        self._blk_ticks.clear()  # in place: the writer loop holds this list
        assert self._writer is not None
        t0 = int.from_bytes(rows[:8], "little")  # the first row's t_ns
        self._writer.add_message(self._ch[fmt.TOPIC_SOLUTION], t0, fmt.encode_ticks_block(rows), t0)

    def _flush_blocks(self) -> None:
        if self._compact and self._writer is not None:
            self._flush_frames(0)
            self._flush_frames(1)
            self._flush_ticks()

    def _write_items(self, q: collections.deque[tuple[Any, ...]], w: Writer) -> None:
        pop = q.popleft
        add = w.add_message
        ch = self._ch
        rx, tx, ss, so, tf, dg = ch[fmt.TOPIC_RX], ch[fmt.TOPIC_TX], ch[fmt.TOPIC_SAMPLE_SET], ch[fmt.TOPIC_SOLUTION], ch[fmt.TOPIC_TF], ch[fmt.TOPIC_DIAGNOSTICS]
        rs = self._record_size
        enc = fmt.encode_message
        by = self._written_by
        n = 0
        sleep = time.sleep
        monotonic = time.monotonic
        while q:
            item = pop()
            kind = item[0]
            if kind >= _RXB:  # packed rows recorded in the JSON encoding: one record per frame
                a = np.frombuffer(item[1], fmt.row_dtype(self.width))
                chan = rx if kind == _RXB else tx
                for t, fid, fl, dl, data in zip(a["t_ns"].tolist(), a["id"].tolist(), a["flags"].tolist(), a["dlc"].tolist(), a["data"]):
                    add(chan, t, fmt.encode_frame(t, fid, bytes(data[: min(dl, self.width)]), extended=bool(fl & fmt.F_EXTENDED), fd=bool(fl & fmt.F_FD),
                                                  brs=bool(fl & fmt.F_BRS), error=bool(fl & fmt.F_ERROR), remote=bool(fl & fmt.F_REMOTE), dlc=dl, record_size=rs), t)
                    by[kind - _RXB] += 1
                    n += 1
                continue
            if kind == _RX:
                msg = item[1]
                t = fmt.frame_ns(msg, item[2])
                add(rx, t, enc(msg, t, rs), t)
            elif kind == _TX:
                msg = item[1]
                t = item[2]
                add(tx, t, enc(msg, t, rs), t)
            elif kind == _SAMPLE:
                t = item[1]
                sec, nsec = divmod(t, 1_000_000_000)
                add(ss, t, fmt.dumps({"timestamp": {"sec": sec, "nsec": nsec}, "sample": item[2], "values": item[3]}), t)
            elif kind == _SOLUTION:
                t = item[1]
                rec = item[2]
                if "timestamp" not in rec:
                    rec = {"timestamp": fmt.stamp(t), **rec}
                add(so, t, fmt.dumps(rec), t)
                pose = rec.get("pose")
                if pose and rec.get("valid", True) is not False:
                    add(tf, t, fmt.encode_tf(t, pose["position"], pose["quaternion"]), t)
                    by[5] += 1
                    n += 1
            else:
                t = item[1]
                rec = dict(item[2])
                rec.setdefault("timestamp", fmt.stamp(t))
                rec.setdefault("recorder", self.state())
                add(dg, t, fmt.dumps(rec), t)
            by[kind] += 1
            n += 1
            if not n & 31:
                self._written += n
                self._file_messages += n
                n = 0
                if self._yield_gil:
                    sleep(0)  # let the loop thread have the GIL
                if monotonic() >= self._next_chunk:
                    break  # a backlog must not grow the chunk: close it on time (crash safety)
        self._written += n
        self._file_messages += n

    def _event(self, event: str, **fields: Any) -> None:
        assert self._writer is not None
        t = time.time_ns()
        rec = {"timestamp": fmt.stamp(t), "event": event, **fields}
        self._writer.add_message(self._ch[fmt.TOPIC_RECORDER], t, fmt.dumps(rec), t)
        self._written_by[6] += 1
        self._written += 1

    def _notice_drops(self) -> None:
        dropped = list(self._dropped)
        total = sum(dropped)
        if total > self._dropped_noticed and self._writer is not None:
            self._event(
                "dropped",
                dropped=total - self._dropped_noticed,
                dropped_total=total,
                dropped_by_topic={t: n for t, n in zip(_KIND_TOPIC, dropped) if n},
                message="recorder queue full: records dropped",
            )
            self._dropped_noticed = total

    def _end_chunk(self) -> None:
        """Close the chunk in progress and push the file to the kernel (and disk)."""
        assert self._writer is not None
        self._flush_blocks()
        self._notice_drops()
        self._writer.flush()
        if self.fsync:
            os.fsync(self._stream.fileno())
        self._chunks_closed += 1
        self._next_chunk = time.monotonic() + self.chunk_seconds

    def _roll(self) -> None:
        old = str(self._file) if self._file else None
        if self._writer is not None:
            self._event("rotate", file_index=self._file_index, message="rotating to a new file")
        self._finish_file()
        self._open_file(previous=old)

    def _new_path(self) -> Path:
        """A fresh name; within one second the suffix only grows, so names sort in time order
        even after retention deleted an earlier file of the same second."""
        stamp = _dt.datetime.now(_dt.timezone.utc).strftime("%Y%m%d-%H%M%S")
        n = self._last_name[1] + 1 if self._last_name[0] == stamp else 0
        while True:
            path = self.directory / (f"{self.prefix}-{stamp}.mcap" if n == 0 else f"{self.prefix}-{stamp}-{n}.mcap")
            if not path.exists():
                self._last_name = (stamp, n)
                return path
            n += 1

    def _open_file(self, previous: str | None = None) -> None:
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
            path = self._new_path()
            stream = open(path, "xb")
        except OSError as exc:
            self._file = None
            self._fail(exc)
            self._error = f"recording cannot create a file in {self.directory}: {exc.strerror or exc}"
            return
        self._file = path
        self._stream = stream
        self._files.append(str(path))
        self._file_index += 1
        try:
            self._start_writer(previous)
        except Exception as exc:  # noqa: BLE001
            self._fail(exc)
            return
        self._error = None
        self._state = "recording"
        self._accepting = True
        self._guard(self._apply_retention)

    def _start_writer(self, previous: str | None) -> None:
        from mcap.writer import LIBRARY_IDENTIFIER

        w = Writer(self._stream, chunk_size=8 * 2**20, compression=self._compression)
        w.start(profile=fmt.PROFILE, library=f"hexapose {self.version}; {LIBRARY_IDENTIFIER}")
        t = time.time_ns()
        meta = {
            "version": self.version,
            "started_ns": str(t),
            "hostname": socket.gethostname(),
            "file_index": str(self._file_index),
            "previous_file": previous or "",
            "fd": json.dumps(self.fd),
            "bus_channel": self.bus_channel or "",
        }
        meta.update(self._metadata)
        w.add_metadata(fmt.METADATA_NAME, meta)
        if self._config:
            w.add_metadata("config", _flatten(self._config))
        for name, media, data in self._attachments:
            w.add_attachment(create_time=t, log_time=t, name=name, media_type=media, data=data)
        self._ch = {}
        self._blk_rows, self._blk_n, self._blk_ticks, self._pending_set, self._tf_last = [[], []], [0, 0, 0], [], None, -(2**63)
        schema_ids: dict[str, int] = {}
        if self._compact:
            frame_meta = {fmt.LAYOUT_KEY: fmt.COMPACT, "data_width": str(self.width), "bus_channel": self.bus_channel or ""}
            s_frames = w.register_schema(name=fmt.CAN_FRAMES_NAME, encoding="ros2msg", data=fmt.CAN_FRAMES_MSG.encode())
            s_ticks = w.register_schema(name=fmt.TICKS_NAME, encoding="ros2msg", data=fmt.TICKS_MSG.encode())
            for topic in (fmt.TOPIC_RX, fmt.TOPIC_TX):
                self._ch[topic] = w.register_channel(topic=topic, message_encoding="cdr", schema_id=s_frames, metadata=frame_meta)
            self._ch[fmt.TOPIC_SOLUTION] = w.register_channel(topic=fmt.TOPIC_SOLUTION, message_encoding="cdr", schema_id=s_ticks, metadata={fmt.LAYOUT_KEY: fmt.COMPACT})
        frame_meta = {fmt.LAYOUT_KEY: fmt.LAYOUT, "record_size": str(self._record_size), "bus_channel": self.bus_channel or ""}
        for topic, schema in fmt.TOPICS.items():
            if topic in self._ch or (self._compact and topic == fmt.TOPIC_SAMPLE_SET):
                continue  # compact logs: the set is known from the frames and the tick's sample and latency
            name = schema["title"]
            if name not in schema_ids:
                schema_ids[name] = w.register_schema(name=name, encoding="jsonschema", data=fmt.schema_bytes(schema))
            meta_c = frame_meta if topic in (fmt.TOPIC_RX, fmt.TOPIC_TX) else {}
            self._ch[topic] = w.register_channel(topic=topic, message_encoding="json", schema_id=schema_ids[name], metadata=meta_c)
        scene_msg = scene.recorded_scene(self._geometry_toml, t)  # Foxglove shows the machine in 3D at once (docs/live.md)
        if scene_msg is not None:
            sid = w.register_schema(name=scene.SCENE_UPDATE_SCHEMA["title"], encoding="jsonschema", data=fmt.schema_bytes(scene.SCENE_UPDATE_SCHEMA))
            w.add_message(w.register_channel(topic=scene.TOPIC_SCENE, message_encoding="json", schema_id=sid), t, scene_msg, t)
        self._writer = w
        self._opened_mono = time.monotonic()
        self._file_messages = 0  # data records in this file (size rotation waits for one)
        self._event("start", file_index=self._file_index, previous_file=previous, message=f"hexapose {self.version} recording")
        self._end_chunk()

    def _finish_file(self) -> None:
        w, s = self._writer, self._stream
        if w is None or s is None:
            return
        try:
            self._drain(complete=True)
            if self._writer is None:  # the drain failed
                return
            self._flush_blocks()
            self._notice_drops()
            self._event("stop", file_index=self._file_index, message="file finished")
            w.finish()
            s.flush()
            if self.fsync:
                os.fsync(s.fileno())
            s.close()
        except Exception as exc:  # noqa: BLE001
            self._fail(exc)
        finally:
            self._writer = None
            self._stream = None

    def _apply_retention(self) -> None:
        if self.keep_files is None and self.keep_bytes is None:
            return
        files = log_files(self.directory, self.prefix)
        current = self._file
        sizes = {}
        for p in files:
            try:
                sizes[p] = p.stat().st_size
            except OSError:
                sizes[p] = 0
        total = sum(sizes.values())
        count = len(files)
        for p in files:
            if p == current:
                continue
            if (self.keep_files is not None and count > self.keep_files) or (self.keep_bytes is not None and total > self.keep_bytes):
                try:
                    p.unlink()
                except OSError:
                    pass  # already gone or not ours to delete: keep recording
                count -= 1
                total -= sizes[p]
            else:
                break
