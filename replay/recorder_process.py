"""The MCAP recorder in a child process, so that the loop thread keeps the GIL.

:class:`RecorderProcess` has the caller-side API of
:class:`~hexapose.replay.recorder.Recorder` (``frame_in``, ``frame_out``,
``sample_set``, ``solution``, ``diagnostics``, ``rotate``, ``start``,
``close``, ``state``, ``files``) and runs a real :class:`Recorder` in a child
Python process (``python -m hexapose.replay.recorder_process FD``).

Why a process: in the daemon's process the writer thread's encoding and MCAP
writing holds the GIL whenever it runs,
and the loop thread, woken by a CAN frame, then waits up to the interpreter's
switch interval before it runs: at 1 kHz that wait alone made several percent
of the ticks miss their deadline.  In a child the writer runs on the other core
and the loop thread only pays for handing the records over.

Caller side (the loop thread): each call appends a tuple of plain values to a
list (no syscall, no lock).  :meth:`~RecorderProcess.solution` (once per tick,
at most every ``SEND_EVERY_S``) and :meth:`~RecorderProcess.diagnostics` send that
batch as one ``marshal``-ed message on a non-blocking ``AF_UNIX``/``SOCK_SEQPACKET`` socket (messages
arrive whole and in order; a full socket refuses a whole message, never half
of one).  A refused message waits in an outgoing queue bounded by
``queue_size`` records; past that, records are dropped and counted per topic,
as the in-process recorder does with its full queue.  The loop never waits.

Child side: polls the socket every ``CHILD_POLL_S`` (it never sleeps in ``recv``:
a send to a process blocked on the socket wakes it inside the sender's syscall,
which cost the loop thread ~90 us per tick), reads the batches, feeds its Recorder (started without a writer thread: the child's one
thread writes after each batch with :meth:`Recorder.pump`, so no interpreter lock goes back
and forth between two threads), and sends its :meth:`Recorder.state` back
(JSON, about every 0.1 s, and a final one).  It ignores SIGINT, SIGTERM and
SIGHUP: the parent decides (``rotate``, ``close``).  On end of file (the daemon
died, SIGKILL included) it writes everything it received and finishes the
file, so a crash of the daemon loses nothing that reached the child.  It runs
at nice +10 while recording (the control loop wins a busy core) and puts its
threads back to the parent's niceness when it closes (where the kernel allows
it); the parent waits as long as the child makes progress.
"""

from __future__ import annotations

import json
import marshal
import math
import os
import pickle
import select
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import deque
from typing import Any, Iterable, Iterator, Mapping


from . import format as fmt
from .recorder import _DIAG, _KIND_TOPIC, _RX, _RXB, _SAMPLE, _SOLUTION, _TX, _TXB, Recorder, _read_source


# message types (the first byte of every socket message)
_INIT_PART = b"i"  # parent -> child: a part of the pickled Recorder arguments
_INIT_END = b"I"  # ... its last part
_BATCH_MARSHAL = b"B"  # a batch of records, marshal
_BATCH_PICKLE = b"P"  # a batch of records, pickle (values marshal cannot carry)
_ROTATE = b"R"
_CLOSE = b"C"
_STATE = b"S"  # child -> parent: Recorder.state() as JSON

_MAX_MESSAGE = 48 * 1024
"""Bytes per socket message: well below the kernel's default socket buffer (~208 KiB)."""
_BATCH_ITEMS = 256
"""Records per batch message at most (a batch of CAN FD frames stays below _MAX_MESSAGE)."""
_PART_BYTES = 32 * 1024
"""Packed frame bytes per batch message at most (a message must fit the socket buffer)."""
SEND_EVERY_S = 0.02
"""s: the caller sends its batch at most this often (one syscall per ~20 ticks at 1 kHz; 20 ms
of a 1 kHz CAN FD run is about 15 KB, well inside the socket buffer)."""
CHILD_POLL_S = 0.02
"""s: the child reads the socket this often (it never blocks on it; see child_main).  Each poll
costs the child a recv, a sleep and a writer turn (~0.1 ms of CPU on a busy 2-core VM, a sleep
alone 20 us): at 5 ms that was 26 ms of CPU a second with nothing to record."""
CHILD_NICE = 10
"""Niceness the child adds to its own: on a busy core the writer yields to the control loop."""
CLOSE_STALL_S = 10.0
"""s: close() gives up on a child that made no progress for this long (never on one that works)."""
START_TIMEOUT = 20.0
"""s: how long start() waits for the child's first state (interpreter start-up and imports)."""

_EXT, _FD, _BRS, _ERR, _RTR = 1, 2, 4, 8, 16


class _Frame:
    """The attributes of a ``can.Message`` the recorder reads (rebuilt in the child)."""

    __slots__ = ("timestamp", "arbitration_id", "data", "dlc", "is_extended_id", "is_fd", "bitrate_switch", "is_error_frame", "is_remote_frame")

    def __init__(self, timestamp: float, arbitration_id: int, flags: int, dlc: int, data: bytes):
        self.timestamp = timestamp
        self.arbitration_id = arbitration_id
        self.data = data
        self.dlc = dlc
        self.is_extended_id = bool(flags & _EXT)
        self.is_fd = bool(flags & _FD)
        self.bitrate_switch = bool(flags & _BRS)
        self.is_error_frame = bool(flags & _ERR)
        self.is_remote_frame = bool(flags & _RTR)


def _flags(msg: Any) -> int:
    return (
        (_EXT if msg.is_extended_id else 0)
        | (_FD if msg.is_fd else 0)
        | (_BRS if msg.bitrate_switch else 0)
        | (_ERR if msg.is_error_frame else 0)
        | (_RTR if msg.is_remote_frame else 0)
    )


def _counts1(kind: int, n: int) -> list[int]:
    c = [0, 0, 0, 0, 0]
    c[kind] = n
    return c


def _encode_batch(items: list[tuple[Any, ...]]) -> bytes:
    """One batch message: marshal (fast, plain Python values) or pickle (numpy values and the like)."""
    try:
        return _BATCH_MARSHAL + marshal.dumps(items)
    except ValueError:
        return _BATCH_PICKLE + pickle.dumps(items, protocol=pickle.HIGHEST_PROTOCOL)


class RecorderProcess:
    """A :class:`Recorder` running in a child process (see the module docstring).

    Takes the keyword arguments of :class:`Recorder` (validated here, in the
    caller, so that a wrong setting stops start-up with the same message).
    The DBC and geometry are read here and handed over as bytes.
    """

    def __init__(self, directory: str | os.PathLike[str] | None = None, **kwargs: Any) -> None:
        for key in ("dbc", "geometry"):
            if isinstance(kwargs.get(key), (str, os.PathLike)):
                kwargs[key] = _read_source(kwargs[key], "DBC" if key == "dbc" else "geometry")
        probe = Recorder(directory, **kwargs)  # validation only: raises RecordingError like Recorder
        self.directory = probe.directory
        self.queue_size = probe.queue_size
        self.width = probe.width
        self.encoding = probe.encoding
        self._compact = probe.encoding == "compact"
        self._rsize = fmt.row_size(self.width)
        # single frames (frame_in / frame_out) are packed here and sent as one record per tick
        self._rx_rows = fmt.FramePacker(self.width)
        self._tx_rows = fmt.FramePacker(self.width)
        self._kwargs = {**kwargs, "directory": str(probe.directory)}
        self._batch: list[tuple[Any, ...]] = []
        self._out: deque[tuple[bytes, list[int]]] = deque()  # refused messages and their record counts per kind
        self._out_records = 0
        self._dropped = [0, 0, 0, 0, 0]
        self._accepting = False
        self._rotate_req = False
        self._next_send = 0.0
        self._tf_last = -(2**63)  # log time of the last pose sent for /hexapose/platform_tf (tick())
        self._sock: socket.socket | None = None
        self._proc: subprocess.Popen[bytes] | None = None
        self._lock = threading.Lock()  # state reads (status thread and loop thread)
        self._child: dict[str, Any] = {"state": "idle", "file": None, "files": 0, "written": 0, "dropped": 0,
                                       "dropped_by_topic": {}, "queued": 0, "error": None, "files_list": []}
        self._error: str | None = None
        self._closed = False
        self._start_cpu_s = 0.0

    # ------------------------------------------------------------------ caller side (the loop)

    def frames_in(self, record: bytes) -> None:
        """Record the frames one tick received (packed rows, see :meth:`Recorder.frames_in`).  Never blocks."""
        if record:
            if self._accepting:
                self._take_single()
                self._batch.append((_RXB, record))
            else:
                self._dropped[_RX] += len(record) // self._rsize

    def frames_out(self, record: bytes) -> None:
        """Record the frames one tick sent (packed rows)."""
        if record:
            if self._accepting:
                self._take_single()
                self._batch.append((_TXB, record))
            else:
                self._dropped[_TX] += len(record) // self._rsize

    def frame_in(self, msg: Any, t_ns: int | None = None) -> None:
        """Record one received ``can.Message`` (time: `t_ns` wall-clock ns, else its timestamp).
        Packed here; the tick's frames go to the child as one record.  Never blocks."""
        if self._accepting:
            if self._compact:
                self._rx_rows.add_message(msg, t_ns)
            else:
                self._batch.append((_RX, t_ns, msg.timestamp, msg.arbitration_id, _flags(msg), msg.dlc, bytes(msg.data)))
        else:
            self._dropped[_RX] += 1

    def frame_out(self, msg: Any, t_ns: int | None = None) -> None:
        """Record one sent ``can.Message``; `t_ns` = send time (wall-clock ns, default now)."""
        if self._accepting:
            t = time.time_ns() if t_ns is None else t_ns
            if self._compact:
                self._tx_rows.add_message(msg, t)
            else:
                self._batch.append((_TX, t, 0.0, msg.arbitration_id, _flags(msg), msg.dlc, bytes(msg.data)))
        else:
            self._dropped[_TX] += 1

    def _take_single(self) -> None:
        """Batch the single frames packed since the last record (keeps the order of the calls)."""
        if len(self._rx_rows):
            self._batch.append((_RXB, self._rx_rows.take()))
        if len(self._tx_rows):
            self._batch.append((_TXB, self._tx_rows.take()))

    def sample_set(self, t_ns: int, sample: int, values: Mapping[str, float]) -> None:
        """Record the coherent sample set handed to a solve (t_ns: wall-clock ns; values in m / rad)."""
        if self._accepting:
            self._take_single()
            self._batch.append((_SAMPLE, t_ns, sample, dict(values) if not self._compact else {}))
        else:
            self._dropped[_SAMPLE] += 1

    def solution(self, t_ns: int, record: Mapping[str, Any]) -> None:
        """Record one tick's decision, then hand the tick's records to the child."""
        if self._accepting:
            self._take_single()
            self._batch.append((_SOLUTION, t_ns, record))
            self._maybe_send(t_ns)
        else:
            self._dropped[_SOLUTION] += 1

    def _maybe_send(self, t_ns: int) -> None:
        """After a tick's records: hand the batch over when SEND_EVERY_S has passed (or it is
        big).  Timed by the tick's own wall-clock time (no clock read: a system call where there
        is no vDSO); a clock set back sends at once rather than waiting for it to catch up."""
        now = t_ns * 1e-9
        if now >= self._next_send or now < self._next_send - 2 * SEND_EVERY_S or len(self._batch) >= _BATCH_ITEMS or self._rotate_req:
            self._next_send = now + SEND_EVERY_S
            self.flush()

    def tick(self, t_ns: int, row: bytes, pose: tuple[Iterable[float], Iterable[float]] | None = None) -> None:
        """Record one tick's packed Ticks row (:meth:`Recorder.tick`), then hand the tick's
        records to the child.  Only a pose the child will write (one each TF_EVERY_NS) is
        converted and sent."""
        if self._accepting:
            self._take_single()
            if pose is not None:
                if fmt.tf_due(t_ns, self._tf_last):
                    self._tf_last = t_ns
                    pose = ([float(x) for x in pose[0]], [float(x) for x in pose[1]])  # plain floats: marshal
                else:
                    pose = None
            self._batch.append((_SOLUTION, t_ns, row, pose))
            self._maybe_send(t_ns)
        else:
            self._dropped[_SOLUTION] += 1

    def diagnostics(self, t_ns: int, record: Mapping[str, Any]) -> None:
        """Record the daemon's diagnostics; the recorder's state (both processes) is added."""
        if self._accepting:
            self._take_single()
            rec = dict(record)
            rec.setdefault("recorder", self.state())
            self._batch.append((_DIAG, t_ns, rec))
            self.flush()
        else:
            self._dropped[_DIAG] += 1

    def pending(self) -> int:
        """Records this side still holds (batched or refused by a full socket)."""
        return self._out_records + len(self._batch)

    def flush(self) -> None:
        """Hand what is batched to the child now: queue it as messages and send what the
        socket takes (what it refuses stays queued).  Never waits."""
        self._take_single()
        batch = self._batch
        if len(batch) > 0:
            self._batch = []
            for part, counts in self._parts(batch):
                n = sum(counts)
                if self._out_records + n > self.queue_size:
                    for i, c in enumerate(counts):
                        self._dropped[i] += c
                    continue
                self._out.append((_encode_batch(part), counts))
                self._out_records += n
        if self._rotate_req:
            self._rotate_req = False
            self._out.append((_ROTATE, [0, 0, 0, 0, 0]))
        self._send_queued()

    def _parts(self, batch: list[tuple[Any, ...]]) -> Iterator[tuple[list[tuple[Any, ...]], list[int]]]:
        """The batch cut into messages of at most _BATCH_ITEMS items and about _PART_BYTES
        bytes, with their record counts per kind (a packed record counts its frames)."""
        part: list[tuple[Any, ...]] = []
        counts = [0, 0, 0, 0, 0]
        size = 0
        rsize = self._rsize
        for it in batch:
            kind = it[0]
            if kind >= _RXB:
                nbytes = len(it[1])
                if nbytes > _PART_BYTES:  # one tick's drain of a long backlog: split it by rows
                    step = (_PART_BYTES // rsize) * rsize
                    for k in range(0, nbytes, step):
                        yield [(kind, it[1][k : k + step])], _counts1(kind - _RXB, min(step, nbytes - k) // rsize)
                    continue
                c = nbytes // rsize
            else:
                nbytes, c = 200, 1
            if part and (len(part) >= _BATCH_ITEMS or size + nbytes > _PART_BYTES):
                yield part, counts
                part, counts, size = [], [0, 0, 0, 0, 0], 0
            part.append(it)
            counts[kind - _RXB if kind >= _RXB else kind] += c
            size += nbytes
        if part:
            yield part, counts

    def _send_queued(self) -> None:
        sock = self._sock
        out = self._out
        while out and sock is not None:
            try:
                data, counts = out[0]
                sock.send(data, socket.MSG_DONTWAIT)
            except IndexError:  # emptied by _child_lost from the status thread
                return
            except BlockingIOError:
                return  # the child is behind: try again next tick
            except OSError as exc:  # the child is gone
                self._child_lost(f"recorder process unreachable: {exc.strerror or exc}")
                return
            out.popleft()
            self._out_records -= sum(counts)

    def _child_lost(self, why: str) -> None:
        self._accepting = False
        self._error = self._error or why
        for _, counts in self._out:
            for i, c in enumerate(counts):
                self._dropped[i] += c
        self._out.clear()
        self._out_records = 0

    # ------------------------------------------------------------------ control

    def start(self) -> "RecorderProcess":
        """Start the child and wait for its first state.  Never raises: a failure shows as state "error"."""
        if self._proc is not None:
            return self
        parent, child = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        try:
            self._proc = subprocess.Popen(
                [sys.executable, "-m", "hexapose.replay.recorder_process", str(child.fileno())],
                pass_fds=(child.fileno(),),
                stdin=subprocess.DEVNULL,
                close_fds=True,
            )
        except OSError as exc:
            parent.close()
            self._error = f"cannot start the recorder process: {exc.strerror or exc}"
            return self
        finally:
            child.close()
        self._sock = parent
        init = pickle.dumps(self._kwargs, protocol=pickle.HIGHEST_PROTOCOL)
        parts = [init[k : k + _MAX_MESSAGE] for k in range(0, len(init), _MAX_MESSAGE)] or [b""]
        try:
            for i, part in enumerate(parts):
                parent.sendall((_INIT_END if i == len(parts) - 1 else _INIT_PART) + part)
        except OSError as exc:
            self._child_lost(f"recorder process unreachable: {exc.strerror or exc}")
            return self
        deadline = time.monotonic() + START_TIMEOUT
        while time.monotonic() < deadline and self._error is None:
            if self._read_states(timeout=0.1) or self._proc.poll() is not None:
                break
        with self._lock:
            self._read_states(0.0)
        self._start_cpu_s = float(self._child.get("cpu_s") or 0.0)  # interpreter start-up and imports
        if self._child.get("state") == "recording":
            self._accepting = True
        elif self._error is None and self._child.get("error") is None:
            self._error = "the recorder process did not start in time" if self._proc.poll() is None else f"the recorder process exited with code {self._proc.returncode}"
        return self

    def rotate(self) -> None:
        """Start a new file (sent with the next tick's batch).  Safe from a signal handler."""
        self._rotate_req = True

    def close(self, timeout: float | None = None) -> None:
        """Hand over what is queued, let the child finish its file, wait for it.  Never raises.

        Waits as long as the child makes progress (its state says records written or
        queued changed, or it used CPU): a big backlog on a loaded machine only takes
        longer.  The child is killed (state "error") when it made no progress for
        CLOSE_STALL_S, or at `timeout` s when one is given."""
        if self._closed:
            return
        self._closed = True
        self.flush()
        self._accepting = False
        proc, sock = self._proc, self._sock
        if proc is None or sock is None:
            return
        start = time.monotonic()
        deadline = math.inf if timeout is None else start + timeout
        try:
            sock.settimeout(CLOSE_STALL_S if timeout is None else max(0.1, min(CLOSE_STALL_S, timeout)))
            while self._out:
                data, counts = self._out.popleft()
                sock.send(data)  # each send waits at most the stall time for room in the socket
                self._out_records -= sum(counts)
            sock.send(_CLOSE)
        except OSError as exc:
            self._child_lost(f"recorder process unreachable at close: {exc.strerror or exc}")
        last, last_t = self._child_progress(proc.pid), time.monotonic()
        stalled = False
        while True:
            now = time.monotonic()
            if now >= deadline:
                break
            with self._lock:
                self._read_states(timeout=min(0.2, max(0.0, deadline - now)))
            if self._child.get("final") or proc.poll() is not None:
                break
            p = self._child_progress(proc.pid)
            if p != last:
                last, last_t = p, time.monotonic()
            elif time.monotonic() - last_t > CLOSE_STALL_S:
                stalled = True
                break
        try:
            proc.wait(0.1 if stalled else max(0.1, min(CLOSE_STALL_S, deadline - time.monotonic())))
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
            why = f"made no progress for {CLOSE_STALL_S:g} s" if stalled or timeout is None else f"did not finish within {timeout} s"
            self._error = self._error or f"the recorder process {why} while closing"
        with self._lock:
            self._read_states(0.0)
        sock.close()
        self._sock = None
        if not self._child.get("final") and self._error is None:
            self._error = f"the recorder process exited with code {proc.returncode} before finishing its file"

    def _child_progress(self, pid: int) -> tuple[Any, ...]:
        """What changes while the child works: its last state's counters and its CPU time."""
        try:
            with open(f"/proc/{pid}/stat", "rb") as f:
                fields = f.read().rsplit(b")", 1)[1].split()
            cpu = int(fields[11]) + int(fields[12])  # utime + stime, clock ticks
        except (OSError, IndexError, ValueError):
            cpu = -1
        c = self._child
        return (c.get("written"), c.get("queued"), c.get("chunks"), cpu)

    def __enter__(self) -> "RecorderProcess":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ state

    def _read_states(self, timeout: float) -> bool:
        """Take the child's state messages waiting on the socket (the newest wins); True if any."""
        sock = self._sock
        if sock is None:
            return False
        if timeout > 0:
            try:
                ready, _, _ = select.select([sock], [], [], timeout)
            except (OSError, ValueError):
                return False
            if not ready:
                return False
        got = False
        while True:
            try:
                data = sock.recv(1 << 18, socket.MSG_DONTWAIT)
            except OSError:  # nothing waiting (EAGAIN), or the socket is gone
                break
            if not data:
                break  # the child closed its end
            if data[:1] == _STATE:
                self._child = json.loads(data[1:])
                got = True
        return got

    def state(self) -> dict[str, Any]:
        """The child's :meth:`Recorder.state` plus what this side dropped or still holds;
        ``process``: the child's pid, CPU seconds (``start_cpu_s`` of them before it was
        ready: interpreter start-up and imports) and whether it runs."""
        with self._lock:
            self._read_states(0.0)
            c = dict(self._child)
        proc = self._proc
        alive = proc is not None and proc.poll() is None
        if proc is not None and not alive and not c.get("final") and self._error is None and not self._closed:
            self._child_lost(f"the recorder process exited with code {proc.returncode}")
        dropped = list(self._dropped)
        by_topic = dict(c.get("dropped_by_topic") or {})
        for t, n in zip(_KIND_TOPIC, dropped):
            if n:
                by_topic[t] = by_topic.get(t, 0) + n
        state = c.get("state", "idle")
        error = self._error or c.get("error")
        if self._error is not None and not self._closed:
            state = "error"
        if self._closed and state not in ("error",):
            state = "closed" if error is None else "error"
        return {
            "state": state,
            "file": c.get("file"),
            "files": c.get("files", 0),
            "written": c.get("written", 0),
            "dropped": int(c.get("dropped", 0)) + sum(dropped),
            "dropped_by_topic": by_topic,
            "queued": int(c.get("queued", 0)) + self._out_records + len(self._batch),
            "error": error,
            "process": {"pid": proc.pid if proc is not None else None, "running": alive, "cpu_s": c.get("cpu_s"), "start_cpu_s": self._start_cpu_s},
        }

    @property
    def files(self) -> list[str]:
        """Every file the child's recorder has opened, in order."""
        with self._lock:
            self._read_states(0.0)
            return list(self._child.get("files_list") or [])

    @property
    def child_cpu_s(self) -> float:
        """CPU seconds (user + system) the child has used, as it last reported."""
        return float(self._child.get("cpu_s") or 0.0)


# --------------------------------------------------------------------------- the child


def _child_state(rec: Recorder | None, error: str | None = None, final: bool = False) -> bytes:
    st: dict[str, Any] = rec.state() if rec is not None else {"state": "error", "error": error}
    if error and rec is not None:
        st["error"] = st.get("error") or error
        st["state"] = "error"
    st["files_list"] = rec.files if rec is not None else []
    st["cpu_s"] = time.process_time()
    st["final"] = final
    return _STATE + json.dumps(st, default=str).encode()


def _feed(rec: Recorder, items: list[tuple[Any, ...]]) -> None:
    for it in items:
        kind = it[0]
        if kind == _RXB:
            rec.frames_in(it[1])
        elif kind == _TXB:
            rec.frames_out(it[1])
        elif kind == _RX:
            rec.frame_in(_Frame(it[2], it[3], it[4], it[5], it[6]), it[1])
        elif kind == _TX:
            rec.frame_out(_Frame(it[2], it[3], it[4], it[5], it[6]), it[1])
        elif kind == _SAMPLE:
            rec.sample_set(it[1], it[2], it[3])
        elif kind == _SOLUTION:
            if len(it) == 4:  # tick(): a packed row and a pose
                rec.tick(it[1], it[2], it[3])
            else:
                rec.solution(it[1], it[2])
        else:
            rec.diagnostics(it[1], it[2])


def child_main(fd: int) -> int:
    """The child process: read the init message, run a Recorder, feed it until close or EOF."""
    for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(s, signal.SIG_IGN)  # the parent decides when recording ends
    base_nice = os.getpriority(os.PRIO_PROCESS, 0)
    try:
        if os.sched_getscheduler(0) != os.SCHED_OTHER:  # inherited from a real-time loop thread
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        os.nice(CHILD_NICE)
    except OSError:
        # Under the systemd unit (SystemCallFilter=~@resources) both calls fail with EPERM:
        # the child keeps the unit's policy (SCHED_FIFO 50 with the real-time drop-in).
        pass
    sock = socket.socket(fileno=fd)
    rec: Recorder | None = None

    def tell(final: bool = False, error: str | None = None) -> None:
        try:
            sock.send(_child_state(rec, error, final), 0 if final else socket.MSG_DONTWAIT)
        except OSError:
            pass  # a full socket drops a snapshot; a gone parent needs none

    init = b""
    while True:
        part = sock.recv(1 << 18)
        if not part:
            return 0
        init += part[1:]
        if part[:1] == _INIT_END:
            break
    try:
        kwargs = pickle.loads(init)
        directory = kwargs.pop("directory")
        rec = Recorder(directory, **kwargs)
        rec.start(thread=False)  # written from this thread (pump): no second thread, no GIL hand-over
    except Exception as exc:  # noqa: BLE001 - reported to the parent, which keeps running
        rec = None
        tell(final=True, error=f"recorder process: {exc}")
        return 1
    tell()
    # Poll instead of blocking in recv: a send to a process blocked on the socket wakes it
    # inside the sender's syscall (measured ~90 us of the loop thread per tick on 2 cores).
    sock.setblocking(False)
    next_state = time.monotonic() + 0.1
    data: bytes | None
    try:
        while True:
            try:
                data = sock.recv(1 << 18)
            except BlockingIOError:
                data = None
                rec.pump()  # what came since, and a chunk when due
                time.sleep(CHILD_POLL_S)
            if data is not None:
                if not data:
                    break  # the parent is gone (crashed or killed): finish the file
                t = data[:1]
                if t == _BATCH_MARSHAL:
                    _feed(rec, marshal.loads(data[1:]))
                    rec.pump()
                elif t == _BATCH_PICKLE:
                    _feed(rec, pickle.loads(data[1:]))
                    rec.pump()
                elif t == _ROTATE:
                    rec.rotate()
                elif t == _CLOSE:
                    break
            now = time.monotonic()
            if now >= next_state:
                next_state = now + 0.1
                tell()
    finally:
        _raise_priority(base_nice)  # finishing the file now matters more than yielding to the loop
        rec.close(on_wait=tell)
        tell(final=True)
        sock.close()
    return 0


def _raise_priority(nice: int) -> bool:
    """Every thread of this process back to niceness `nice` (Linux niceness is per thread).
    Needs CAP_SYS_NICE or RLIMIT_NICE; False when refused (the close then only takes longer)."""
    ok = True
    try:
        tids = [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        tids = [0]
    for tid in tids:
        try:
            os.setpriority(os.PRIO_PROCESS, tid, nice)
        except OSError:
            ok = False
    return ok


if __name__ == "__main__":  # pragma: no cover - run as the child
    sys.exit(child_main(int(sys.argv[1])))
