"""The daemon's imperative shell: bus, clock, signals, status socket, recorder, systemd.

:class:`Daemon` runs the fixed-rate loop on the monotonic clock; the slot grid,
the phase lock to the sensors and the deadline accounting are the pure
:class:`~hexapose.daemon.schedule.Schedule` (see that module and
``docs/daemon-timing.md``).  In each slot the loop receives frames and runs
exactly one tick (:func:`hexapose.daemon.loop.step`):

- receiving: it blocks until a frame is queued, then reads *every* queued frame
  in one go (:class:`~hexapose.daemon.bus.FrameIO`: the raw socket on
  SocketCAN), records them, decodes and assembles them.  A pass reads for at
  most :data:`DRAIN_BUDGET_S`; what is left is read first in the next slot, so a
  backlog (a stall, an overload) is worked off within a bounded time per tick
  and the loop resumes with the newest complete set.  A frame received more
  than :func:`skip_age` before it is read can no longer be part of a fresh set:
  it is recorded and counted (``catch_up.frames_skipped``), not decoded;
- a set is aged from the kernel receive time of its newest frame (bus
  timestamps are wall clock; the loop converts them with ``time.time() -
  time.monotonic()`` measured every tick), so a set read late is stale however
  recently the loop read it;
- trigger "data" (default): the tick runs as soon as a newer coherent set is
  complete, else at half the slot (stale check); trigger "deadline": at the
  slot's start.

A tick that ends after its slot's end is a deadline miss with a cause; the
schedule then skips ahead to the slot that contains "now" (no burst of
catch-up ticks) and counts the skipped slots.  WATCHDOG=1 is sent from the
loop only after ticks that ended on time.

Bus failures (an exception from recv/send, the interface deleted or
re-created) never stop the daemon: the bus is shut down, the failure
counted and reported, and reopened with exponential back-off
(``bus.reopen_min_s`` .. ``bus.reopen_max_s``); ticks go on (``stale``).
``run(duration=...)`` returns after `duration` seconds whatever the bus does.
"""

from __future__ import annotations

import errno as errno_mod
import gc
import logging
import math
import os
import signal
import socket
import sys
import threading
import time
from collections import Counter, deque
from typing import Any, Callable, Iterator, Mapping, Sequence

import can

from hexapose.dbc.errors import BusError
from hexapose.replay.errors import RecordingError
from hexapose.replay.recorder import hexapose_version
from hexapose.replay import format as fmt
from hexapose.replay.format import FramePacker
from hexapose.replay.recorder import RecorderLike
from hexapose.solvers.errors import HexaposeError
from hexapose.solvers.solution import METHOD_CODES, STATUS_CODES

from .bus import FrameIO, frame_io, open_bus, sleep_until
from .config import DaemonConfig
from .live import LivePublisher
from .loop import MAX_RX_AGE, DaemonState, TickOutput, expire, sent_late, step
from .notify import Notifier
from .garbage import GcPolicy
from .schedule import DATA_CUTOFF, EARLY, MIN_GAP, PHASE_GAIN, PHASE_TARGET, RELOCK_SLOTS, Schedule, SlotPlan

log = logging.getLogger("hexapose.daemon")

BusFactory = Callable[[], can.BusABC]

DRAIN_BUDGET_S = 0.02
"""s: the longest one pass of reading queued frames runs before the loop ticks.

Reading a frame that is only recorded costs a few microseconds (a 1 s backlog at
500 Hz, 2500 frames, is read in one or two passes on this machine); an input
rate the loop cannot keep up with still gets a tick (stale) at least every
20 ms."""
DRAIN_CHUNK = 64
"""Frames read between two checks of the drain's time budget."""
POLL_S = 0.1
"""s: longest sleep while the bus is down (a stop request or the end of `duration` is seen within it)."""
NAP_LEAD = 0.02
"""trigger "data": the loop sleeps until this fraction of T before the next set is due (the
previous set's receive time + T), then reads everything queued, instead of waking for every
frame of a set: one wake-up per set rather than one per frame (and on python-can's virtual bus
no hand-over of the interpreter lock with the sending thread per frame)."""

_FATAL_ERRNO = {errno_mod.ENETDOWN, errno_mod.ENODEV, errno_mod.ENXIO, errno_mod.EBADF, errno_mod.ENOTCONN, errno_mod.EPIPE}


def skip_age(max_age: float, period: float) -> float:
    """s: a frame received more than this before the loop reads it is not decoded.

    A set is stale when its newest frame is older than `max_age`; the frames of one
    set arrive within a fraction of a period, so a frame this old (5 max ages, at
    least 50 ms) cannot complete a fresh set."""
    return max(5.0 * max_age, 10.0 * period, 0.05)


def _snapshot(counter: Mapping[Any, int]) -> dict[Any, int]:
    """Copy a Counter another thread may be inserting into (retry on a concurrent resize)."""
    for _ in range(5):
        try:
            return dict(counter)
        except RuntimeError:
            continue
    return {}


class TickProfile:
    """CPU per tick (thread time, s) split by part, summed over the ticks (``Daemon(profile=True)``).

    receive: waiting, reading, decoding, assembling; solve: the solver; encode_send: the
    tick's frames built and sent; recording: the recorder calls (frames in and out, the
    tick's records); loop: the rest (schedule, diagnostics, periodic jobs)."""

    PARTS = ("receive", "solve", "encode_send", "recording", "loop")

    def __init__(self) -> None:
        self.ticks = 0
        self.total = 0.0
        self.parts = dict.fromkeys(self.PARTS, 0.0)

    def per_tick_us(self) -> dict[str, float]:
        n = max(1, self.ticks)
        out = {k: 1e6 * v / n for k, v in self.parts.items()}
        out["total"] = 1e6 * self.total / n
        return out


def _decision(tick: int, out: TickOutput, t_send: float) -> dict[str, Any]:
    """The keys of a recorded tick both encodings share (the solver's record comes apart);
    `tick`: the daemon's tick count, `t_send`: wall-clock s when its frames went out."""
    return {
        "tick": tick,
        "sample": out.sample,
        "status": out.status,
        "status_code": out.status_code,
        "valid": out.valid,
        "continuity": out.continuity,
        "fresh": out.fresh,
        "pose": out.pose.to_dict() if out.pose is not None else None,
        "solve_time_s": out.solve_time,
        "latency_s": (t_send - out.newest_rx) if (out.fresh and math.isfinite(out.newest_rx)) else None,
        "age_s": out.age if math.isfinite(out.age) else None,
    }


class Daemon:
    """One running hexapose daemon.

    config: the validated configuration.
    bus_factory: opens the bus (with kernel filters); default: python-can from ``[bus]``
        through :func:`hexapose.daemon.bus.open_bus`.
    codec: the frame codec; default ``Codec.from_dbc(config.bus.dbc, fd=config.bus.fd)``.
    recorder: a started-or-not Recorder, None (recording off), or "config" to build
        one from ``[recording]`` when enabled.
    notifier: systemd notify; default from the environment (a no-op outside systemd).
    serve_status: serve the status socket of ``[status]``.
    on_tick: optional callback(out, t_send_wall) after each tick (demo / tests).
    profile: split the loop thread's CPU per tick by part (:class:`TickProfile`, in
        :attr:`profile` and the diagnostics' ``tick_cpu_split_us``; a few more clock reads
        per tick, for benchmarks).
    """

    def __init__(
        self,
        config: DaemonConfig,
        *,
        bus_factory: BusFactory | None = None,
        codec: Any = None,
        recorder: Any = "config",
        notifier: Notifier | None = None,
        serve_status: bool | None = None,
        solve: Any = None,
        on_tick: Callable[[TickOutput, float], None] | None = None,
        profile: bool = False,
    ):
        self.config = config
        if codec is None:
            from hexapose.dbc.codec import Codec

            codec = Codec.from_dbc(config.bus.dbc, fd=config.bus.fd)
        self.codec = codec
        self.bus_factory = bus_factory or self._default_bus_factory
        self.notifier = notifier if notifier is not None else Notifier()
        self.serve_status = config.status.enabled if serve_status is None else serve_status
        self.on_tick = on_tick
        modulo = int(getattr(codec, "sample_modulus", 256))
        self.state = DaemonState.from_config(config, modulo=modulo, solve=solve, encode=self._encode)
        self.recorder: RecorderLike | None = self._make_recorder() if recorder == "config" else recorder
        self._rx_rows, self._tx_rows = FramePacker(), FramePacker()  # the tick's frames, for the recorder
        # a compact log keeps one Ticks row per tick: built straight from the decision (tick_row)
        self._compact_log = getattr(self.recorder, "encoding", None) == "compact"
        self.recording_error: str | None = None
        self._fatal: RecordingError | None = None
        self.live = LivePublisher.from_config(config) if config.live.enabled else None  # Foxglove live view feed (docs/live.md)
        self.bus: can.BusABC | None = None
        self.started_wall = time.time()
        self.started_mono = time.monotonic()
        # bus diagnostics
        self.frames_received = 0
        self.frames_sent = 0
        self.error_frames = 0
        self.bus_failures = 0
        self.bus_opens = 0
        self.send_errors = 0
        self.bus_state = "closed"
        self.last_bus_error: str | None = None
        self.bus_error_log: deque[tuple[float, str]] = deque(maxlen=8)
        self.recent_misses: deque[dict[str, float | str | None]] = deque(maxlen=16)
        lp = config.loop
        self.schedule = Schedule(lp.period, lp.trigger)
        self.profile: TickProfile | None = TickProfile() if profile else None
        self._io: FrameIO | None = None
        self._batch: list[Any] = []
        self._backlog = False  # the last read pass stopped at its time budget with frames queued
        self._skip_age = skip_age(lp.max_age, lp.period)
        # catch-up diagnostics
        self.frames_skipped = 0  # read too long after their receive time to be decoded (recorded)
        self.sets_skipped = 0  # complete sets superseded before a tick solved them
        self.gaps = 0  # solved sets received more than 2 periods after the previous solved one
        self.last_gap = math.nan  # s, receive time between the two solved sets of the last gap
        self.max_gap = 0.0  # s, the longest such gap since start
        self.drain_cut = 0  # read passes stopped by DRAIN_BUDGET_S with frames still queued
        self.gc_passes = [0, 0, 0]  # collections the loop ran, by generation (hexapose.daemon.garbage)
        self.gc_forced = 0  # of them, run without the slack (FORCE_FACTOR x the threshold pending)
        self._gc_policy: GcPolicy | None = None  # set while the loop runs with automatic collection off
        self.last_backlog = 0.0  # s, age of the oldest frame of the last read batch
        self.max_backlog = 0.0  # s, the largest such age since start
        self._rx_rec_cpu = self._encode_cpu = 0.0  # profile accumulators (s)
        self._tx_pending: list[tuple[tuple[Any, ...], int]] = []  # frames sent, not yet packed for the recorder (_record)
        self._t_stop = math.inf
        self._next_due = -math.inf  # monotonic: when the next set is expected (trigger "data" naps until then)
        self._backoff = config.bus.reopen_min_s
        self._next_open = 0.0
        self._ifindex: int | None = None
        self._next_if_check = 0.0
        self._got_frame_since_open = False
        # loop bookkeeping
        self._stop = False
        self._rotate = False
        self._fresh = False
        self._last_tick_start = math.nan
        self._slot = 0
        self._running = False
        self.ready = threading.Event()
        self._status_server: Any = None
        self._last_status_line = ""
        self._next_status_notify = 0.0
        self._periodic_job: Iterator[None] | None = None
        self._periodic_since = 0.0
        self._next_diag = 0.0
        self.loop_cpu = 0.0
        self.loop_wall = 0.0
        self.stop_reason = ""

    @property
    def extra_ticks(self) -> int:
        """New sets that came after their slot's stale check: a second tick of that slot."""
        return self.schedule.extra_ticks

    @property
    def phase_acquisitions(self) -> int:
        """Times the slot grid snapped to a set's arrival (start, sensors back after a gap)."""
        return self.schedule.acquisitions

    @property
    def phase_shift(self) -> float:
        """s, sum of the phase-lock corrections of the slot grid."""
        return self.schedule.phase_shift

    # ------------------------------------------------------------------ construction helpers

    def _default_bus_factory(self) -> can.BusABC:
        b = self.config.bus
        return open_bus(
            interface=b.interface,
            channel=b.channel,
            bitrate=b.bitrate,
            fd=b.fd,
            can_filters=self.can_filters(),
            **dict(b.options),
        )

    def can_filters(self) -> list[dict[str, Any]]:
        """Kernel receive filters: exactly the codec's input identifiers (all standard 11-bit; the codec rejects extended ones)."""
        return [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in sorted(self.codec.input_ids)]

    def _make_recorder(self) -> RecorderLike | None:
        r = self.config.recording
        if not r.enabled:
            return None
        try:
            make: Callable[..., RecorderLike]
            if r.process:
                from hexapose.replay.recorder_process import RecorderProcess

                make = RecorderProcess
            else:
                from hexapose.replay.recorder import Recorder

                make = Recorder
        except ImportError as exc:
            raise RecordingError(f"recording is enabled but the recorder is not available: {exc}") from exc
        geometry_file = self.config.geometry.file
        geometry_src: Any = None
        if geometry_file.startswith("example:"):
            from hexapose.solvers.geometry import example_path

            geometry_src = example_path(geometry_file.split(":", 1)[1])
        else:
            geometry_src = geometry_file
        return make(
            r.directory,
            dbc=self.config.bus.dbc,
            geometry=geometry_src,
            config=self.config.to_dict(),
            metadata={
                "method": self.config.solver.method,
                "geometry_name": self.config.geometry.geometry.name,
                "rate_hz": self.config.loop.rate_hz,
                "ambiguity": self.config.solver.ambiguity,
            },
            rotate_bytes=int(r.rotate_size_mb * 2**20) or None,
            rotate_seconds=r.rotate_interval_s or None,
            keep_bytes=int(r.retention_mb * 2**20) or None,
            keep_files=r.retention_files or None,
            queue_size=r.queue_size,
            fd=self.config.bus.fd,
            bus_channel=self.config.bus.channel,
            encoding=r.encoding,
        )

    # ------------------------------------------------------------------ encoding

    def _encode(self, state: DaemonState, out: TickOutput) -> list[Any]:
        """Pose + status frames of one tick (``[outputs]``), and the heartbeat when due."""
        if self.profile is None:
            return self._encode_frames(state, out)
        c0 = time.thread_time()
        try:
            return self._encode_frames(state, out)
        finally:
            self._encode_cpu += time.thread_time() - c0

    def _encode_frames(self, state: DaemonState, out: TickOutput) -> list[Any]:
        cfg = self.config.outputs
        msgs: list[Any] = []
        if cfg.pose or cfg.status:
            sol = out.solution
            frames = self.codec.encode_outputs(
                out.pose,
                valid=out.valid,
                status=out.status,
                method=sol.method if sol is not None and sol.method in METHOD_CODES else None,
                candidates=len(sol.candidates) if sol is not None else 0,
                cost=sol.cost if sol is not None else math.nan,
                worst=sol.worst if sol is not None else None,
                input_sample=out.sample or 0,
                flagged=out.continuity,
                refined=bool(sol.refined) if sol is not None else False,
            )
            if not (cfg.pose and cfg.status):
                status_id = self.codec.status_message.frame_id
                frames = [m for m in frames if (m.arbitration_id == status_id) == cfg.status]
            msgs.extend(frames)
        if cfg.heartbeat and out.now >= state.next_heartbeat:
            period = 1.0 / cfg.heartbeat_hz
            state.next_heartbeat = state.next_heartbeat + period if out.now - state.next_heartbeat < period else out.now + period
            rec = self.recorder.state() if self.recorder is not None else None
            msgs.append(
                self.codec.encode_heartbeat(
                    state=self.health(),
                    uptime_s=out.now - self.started_mono,
                    deadline_misses=state.diag.deadline_misses,
                    rejected_frames=sum(_snapshot(self.codec.rejects).values()),
                    recording_active=bool(rec and rec.get("state") == "recording"),
                    recording_error=bool(rec and rec.get("state") == "error"),
                    geometry_mismatch=state.diag.mismatch.last.mismatch,
                )
            )
        return msgs

    def health(self) -> str:
        """Heartbeat State: running (valid pose), degraded (invalid pose / bus trouble), stopping."""
        if self._stop:
            return "stopping"
        last = self.state.last
        if self.bus is None or last is None or not last.valid:
            return "degraded"
        return "running"

    # ------------------------------------------------------------------ bus handling

    def _open_bus(self, now: float) -> None:
        try:
            self.bus = self.bus_factory()
        except can.CanInterfaceNotImplementedError as exc:
            raise BusError(f"python-can cannot use this interface: {exc}") from exc
        except (can.CanError, OSError, BusError, ValueError) as exc:
            self.bus = None
            self.bus_state = "down"
            self.last_bus_error = f"open: {exc}"
            self.bus_error_log.append((time.time(), self.last_bus_error))
            self._next_open = now + self._backoff
            log.warning("bus open failed (%s); retrying in %.2g s", exc, self._backoff)
            self._backoff = min(self._backoff * 2, self.config.bus.reopen_max_s)
            return
        self._io = frame_io(self.bus)
        self._backlog = False
        self.bus_opens += 1
        self.bus_state = "active"
        reset = getattr(self.codec, "reset_counters", None)
        if reset is not None:
            reset()  # a reopened bus: the per-identifier counter continuity starts again
        self._got_frame_since_open = False
        self._ifindex = self._current_ifindex()
        self._next_if_check = now + 1.0
        if self.bus_opens > 1:
            log.warning("bus reopened (%s)", getattr(self.bus, "channel_info", "?"))

    def _current_ifindex(self) -> int | None:
        if self.config.bus.interface != "socketcan" and getattr(self.bus, "__class__", type).__name__ != "SocketcanBus":
            return None
        chan = getattr(self.bus, "channel", None) or self.config.bus.channel
        try:
            return socket.if_nametoindex(str(chan))
        except OSError:
            return -1

    def _bus_failed(self, exc: BaseException, now: float) -> None:
        self.bus_failures += 1
        self.last_bus_error = str(exc)
        self.bus_error_log.append((time.time(), self.last_bus_error))
        self.bus_state = "down"
        log.warning("bus failure (%s); reopening in %.2g s", exc, self._backoff)
        self._close_bus()
        self._next_open = now + self._backoff
        self._backoff = min(self._backoff * 2, self.config.bus.reopen_max_s)

    def _close_bus(self) -> None:
        b, self.bus = self.bus, None
        self._io = None
        self._backlog = False
        if b is not None:
            try:
                b.shutdown()
            except Exception as exc:  # noqa: BLE001 - a broken bus may fail to close; we are dropping it anyway
                log.debug("bus shutdown: %s", exc)

    def _check_interface(self, now: float) -> None:
        """socketcan: the interface deleted or re-created under us leaves the socket deaf; reopen."""
        self._next_if_check = now + 1.0
        if self._ifindex is None or self.bus is None:
            return
        idx = self._current_ifindex()
        if idx != self._ifindex:
            self._bus_failed(OSError(errno_mod.ENODEV, f"interface {self.config.bus.channel} changed (ifindex {self._ifindex} -> {idx})"), now)

    def _on_message(self, msg: Any, arrival: float) -> bool:
        """One received frame read at monotonic `arrival` (see :meth:`_on_frames`); True when a newer set completed."""
        return self._on_frames((msg,), arrival)

    def _on_frames(self, frames: Any, read: float) -> bool:
        """Frames read together at monotonic `read`: record them all, then decode and assemble
        the ones that can still be part of a fresh set.  True when a newer set completed."""
        n = len(frames)
        if n == 0:
            return False
        self.frames_received += n
        rec = self.recorder
        prof = self.profile
        if rec is not None:
            c0 = time.thread_time() if prof is not None else 0.0
            self._rx_rows.add_messages(frames)  # packed; recorded once per tick (_record)
            if prof is not None:
                self._rx_rec_cpu += time.thread_time() - c0
        if not self._got_frame_since_open:
            self._got_frame_since_open = True
            self._backoff = self.config.bus.reopen_min_s
        wall = time.time()
        oldest = wall - self._skip_age  # received before this: cannot be part of a fresh set
        plausible = wall - MAX_RX_AGE  # bus timestamps before this are not on the wall clock
        first = frames[0].timestamp
        if plausible < first <= wall:
            backlog = wall - first
            self.last_backlog = backlog
            if backlog > self.max_backlog:
                self.max_backlog = backlog
        decode = self.codec.decode
        add = self.state.assembler.add
        fresh = False
        skipping = False
        for m in frames:
            if m.is_error_frame:
                self.error_frames += 1
                self._error_state(m)
                continue
            ts = m.timestamp
            if plausible < ts < oldest:
                self.frames_skipped += 1
                skipping = True
                continue
            if skipping:
                # the skipped frames broke each identifier's counter sequence: not a sensor's jump
                self.codec.reset_counters()
                skipping = False
            f = decode(m)
            if f is not None and add(f, read):
                fresh = True
        if fresh:
            self._fresh = True
        return fresh

    def _error_state(self, msg: Any) -> None:
        """Bus state from a SocketCAN error frame (linux/can/error.h)."""
        cid = msg.arbitration_id
        data = msg.data
        if cid & 0x40:
            self.bus_state = "bus_off"
        elif cid & 0x100:
            self.bus_state = "active"
        elif cid & 0x04 and len(data) > 1:
            d1 = data[1]
            if d1 & 0x30:
                self.bus_state = "error_passive"
            elif d1 & 0x0C:
                self.bus_state = "error_warning"
            elif d1 & 0x40:
                self.bus_state = "active"

    def _receive(self, t_end: float, stop_on_fresh: bool, not_before: float = -math.inf, now: float | None = None) -> None:
        """Receive until monotonic `t_end`; with `stop_on_fresh`, return as soon as a newer
        coherent set is complete, but not before `not_before`.  Every wake-up reads all
        queued frames (:meth:`_drain`); a backlog left by the previous pass is read first.
        `now`: the caller's monotonic reading just before, which decides whether to sleep (a
        clock read is a system call where there is no vDSO, tens of microseconds in User-Mode
        Linux; a reading that is late by a backlog's drain only makes the absolute sleep return
        at once).  The waits below read the clock afresh: a reading taken before frames were
        decoded would let a wait run past `t_end`."""
        mono = time.monotonic
        if self._backlog and self.bus is not None:
            self._drain()
        if stop_on_fresh and not self._fresh and self.bus is not None:
            # the sensors are periodic: sleep until just before the next set is due, then read
            # it in one go (a set that comes early waits at most NAP_LEAD T plus timer slack)
            due = min(self._next_due, t_end)
            rem = due - (now if now is not None else mono())
            if rem > 5e-5:
                sleep_until(due)  # one clock_nanosleep (time.sleep reads the clock once more)
                self._drain()
        while not self._stop:
            now = mono()
            if stop_on_fresh and self._fresh:
                if now >= not_before:
                    return
                rem = not_before - now
            else:
                rem = t_end - now
                if rem <= 0:
                    return
            bus = self.bus
            if bus is None:
                if now >= self._next_open:
                    self._open_bus(now)
                    continue
                time.sleep(min(rem, max(0.0, self._next_open - now), POLL_S))
                continue
            if now >= self._next_if_check:
                self._check_interface(now)
                continue
            io = self._io
            assert io is not None  # opened with the bus
            try:
                msg = io.wait(rem)
            except (can.CanError, OSError, ValueError) as exc:
                self._bus_failed(exc, mono())
                continue
            if msg is not None:
                t = mono()
                self._on_frames((msg,), t)
                self._drain(t + DRAIN_BUDGET_S)

    def _drain(self, t_limit: float | None = None) -> None:
        """Read every frame already queued (no waiting), in chunks, until the queue is empty or
        monotonic `t_limit` (None: DRAIN_BUDGET_S after the first read, which saves a clock
        read: one system call, tens of microseconds in User-Mode Linux); a pass cut by the
        limit leaves ``_backlog`` set."""
        io = self._io
        batch = self._batch
        mono = time.monotonic
        while self.bus is not None:
            assert io is not None  # opened with the bus
            batch.clear()
            try:
                dry = io.queued(batch, DRAIN_CHUNK)
            except (can.CanError, OSError, ValueError) as exc:
                self._on_frames(batch, mono())
                self._bus_failed(exc, mono())
                return
            now = mono()
            self._on_frames(batch, now)
            if dry:
                self._backlog = False
                return
            if t_limit is None:
                t_limit = now + DRAIN_BUDGET_S
            elif now >= t_limit:
                self._backlog = True
                self.drain_cut += 1
                return

    def _send(self, out: TickOutput) -> tuple[TickOutput, float]:
        """Send the tick's frames, their age checked once more just before (:func:`loop.expire`:
        a pose older than ``max_sample_age`` by now goes out stale).  The frames are prepared
        for the kernel first (packed, on SocketCAN), so that only the system call is left
        between the check and the send.  Returns what went out and the wall-clock time after
        the last send."""
        io = self._io
        if self.bus is None or io is None:
            return expire(self.state, out, time.monotonic()), time.time()
        prepared = io.prepare(out.messages)
        checked = expire(self.state, out, time.monotonic())
        if checked is not out:
            prepared = io.prepare(checked.messages)
        return checked, self._send_frames(checked.messages, prepared)

    def _send_frames(self, msgs: tuple[Any, ...], prepared: Sequence[Any] | None = None) -> float:
        """Send `msgs` (`prepared`: :meth:`FrameIO.prepare` of them), then record the ones that
        went out; the wall-clock time after the last send."""
        io = self._io
        assert io is not None  # :meth:`_send` sends only with a bus open
        if prepared is None:
            prepared = io.prepare(msgs)
        failed: list[int] | None = None
        i, n = 0, len(msgs)
        while i < n:
            try:
                i += io.send_prepared(prepared[i:])  # SocketCAN: one sendmmsg for the tick; up to the first failure
            except (can.CanError, OSError) as exc:  # frame i did not go out
                self.send_errors += 1
                failed = (failed or []) + [i]
                code = getattr(exc, "error_code", None) or getattr(exc, "errno", None)
                if code in _FATAL_ERRNO:
                    self._bus_failed(exc, time.monotonic())
                    failed += list(range(i + 1, n))
                    break
                i += 1
        t = time.time()
        out = msgs if failed is None else tuple(m for i, m in enumerate(msgs) if i not in failed)
        self.frames_sent += len(out)
        rec = self.recorder
        if rec is not None and out:
            self._tx_pending.append((out, int(t * 1e9)))  # packed in _record (recording's part of the tick)
        return t

    def _pack_sent(self) -> None:
        """Pack the frames sent since the last call for the recorder (the tick's record of them)."""
        for msgs, t_ns in self._tx_pending:
            self._tx_rows.add_messages(msgs, t_ns)
        self._tx_pending.clear()

    # ------------------------------------------------------------------ the loop

    def request_stop(self, reason: str = "requested") -> None:
        self.stop_reason = self.stop_reason or reason
        self._stop = True

    def request_rotate(self) -> None:
        self._rotate = True

    def _install_signals(self) -> None:
        def on_term(signum: int, frame: Any) -> None:
            self.request_stop(signal.Signals(signum).name)

        def on_hup(signum: int, frame: Any) -> None:
            self._rotate = True

        signal.signal(signal.SIGTERM, on_term)
        signal.signal(signal.SIGINT, on_term)
        signal.signal(signal.SIGHUP, on_hup)

    def _apply_scheduling(self) -> Callable[[], None]:
        """Apply ``loop.cpu_affinity`` / ``loop.sched_priority`` to the calling thread; returns
        what puts the previous ones back (run() calls it on the way out: in-process users such
        as the demo and the benchmark must not keep a SCHED_FIFO thread, whose threads and
        child processes would inherit it)."""
        lp = self.config.loop
        undo: list[Callable[[], None]] = []

        def restore() -> None:
            for fn in reversed(undo):
                try:
                    fn()
                except OSError as exc:
                    log.warning("cannot restore the scheduling of the loop thread: %s", exc)

        if lp.cpu_affinity:
            old_cpus = os.sched_getaffinity(0)
            undo.append(lambda: os.sched_setaffinity(0, old_cpus))
            try:
                os.sched_setaffinity(0, set(lp.cpu_affinity))
            except OSError as exc:
                raise HexaposeError(f"loop.cpu_affinity {list(lp.cpu_affinity)}: {exc.strerror}") from exc
        if lp.sched_priority > 0:
            try:
                old_policy, old_param = os.sched_getscheduler(0), os.sched_getparam(0)
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(lp.sched_priority))
            except (OSError, AttributeError) as exc:
                restore()
                raise HexaposeError(f"loop.sched_priority {lp.sched_priority}: cannot set SCHED_FIFO ({exc})") from exc
            undo.append(lambda: os.sched_setscheduler(0, old_policy, old_param))
        return restore

    def run(self, *, duration: float | None = None, install_signals: bool | None = None) -> int:
        """Run until SIGTERM/SIGINT, :meth:`request_stop`, or `duration` seconds (counted from
        this call, bus or no bus).  Returns 0."""
        self._t_stop = time.monotonic() + duration if duration is not None else math.inf
        if install_signals is None:
            install_signals = threading.current_thread() is threading.main_thread()
        if install_signals:
            self._install_signals()
        restore_scheduling = self._apply_scheduling()
        old_switch = sys.getswitchinterval()
        sys.setswitchinterval(min(old_switch, 0.0005))  # the loop thread gets the GIL back within 0.5 ms
        try:
            self._start_services()
            if not self._stop and time.monotonic() >= self._t_stop:
                self.request_stop("duration")
            self._loop()
        finally:
            if self._gc_policy is not None:  # the loop turned automatic collection off
                self._gc_policy = None
                gc.enable()
            self._shutdown()
            sys.setswitchinterval(old_switch)
            restore_scheduling()
        if self._fatal is not None:
            raise self._fatal
        return 0

    def _start_services(self) -> None:
        if self.recorder is not None:
            self.recorder.start()
            self._check_recording(starting=True)
        if self.serve_status:
            from .status_server import StatusServer

            self._status_server = StatusServer(self.config.status.socket, self.status_document)
            self._status_server.start()
        if self.bus_factory == self._default_bus_factory:
            from .bus import bus_config

            b = self.config.bus
            bus_config(b.interface, b.channel, b.bitrate, b.fd, **dict(b.options))  # a config error is fatal, not retried
        now = time.monotonic()
        while self.bus is None and not self._stop and now < self._t_stop:
            if now >= self._next_open:
                self._open_bus(now)
                if self.bus is None:
                    self.notifier.status(f"waiting for the bus: {self.last_bus_error}")
                continue
            # short sleeps: a stop request or the end of `duration` ends the wait within POLL_S
            time.sleep(max(0.0, min(self._next_open - now, self._t_stop - now, POLL_S)))
            now = time.monotonic()

    def _check_recording(self, starting: bool = False) -> None:
        """A recording that failed to start or stopped: an ERROR in the journal (once), the
        status document's ``recording_error``, and with ``[recording] required`` the end of
        the run (RecordingError: one line, exit code 1)."""
        rec = self.recorder
        if rec is None or self.recording_error is not None:
            return
        st = rec.state()
        if st.get("state") != "error":
            return
        what = "failed to start" if starting else "stopped"
        self.recording_error = f"recording {what}: {st.get('error') or 'unknown error'}"
        required = self.config.recording.required
        log.error("%s%s", self.recording_error, "" if required else " (running on without a recording: [recording] required = false)")
        if required:
            self._fatal = RecordingError(self.recording_error + " ([recording] required = true)")
            if starting:
                raise self._fatal
            self.request_stop("recording failed")

    def _loop(self) -> None:
        mono = time.monotonic
        tt = time.thread_time
        T = self.config.loop.period
        data_trigger = self.config.loop.trigger == "data"
        state = self.state
        d = state.diag
        sched = self.schedule
        prof = self.profile
        t_stop = self._t_stop
        # Everything built so far (modules, DBC, geometry, codec tables) lives as long as the
        # daemon: move it out of the collector's sight, so that a full collection during the
        # loop only scans what the loop itself keeps (a 10-20 ms pause otherwise).
        gc.collect()
        gc.freeze()
        # and automatic collection off: the loop collects after a tick, in its slack (garbage.py)
        gcp = self._gc_policy = GcPolicy(gc.get_threshold(), T) if gc.isenabled() else None
        gc_t0 = gcp.thresholds[0] if gcp is not None else 0
        if gcp is not None:
            gc.disable()
        self._running = True
        cpu0, wall0 = tt(), time.perf_counter()
        sched.start(mono())
        self.notifier.ready(self.one_line())
        self.ready.set()
        log.info("running: %s", self.config.summary())
        c_prev = tt()
        last_solved_rx = math.nan
        last_completed = state.assembler.completed
        plan: SlotPlan | None = None
        while not self._stop:
            t_plan = mono()
            plan = sched.plan(t_plan)
            if plan.start >= t_stop:
                self.request_stop("duration")
                break
            self._receive(plan.wait_until, data_trigger, plan.not_before, t_plan)
            if self._stop:
                break
            if not self._fresh and self.bus is not None and not self._backlog:
                self._drain()  # a stale check sees what came meanwhile
            c0 = tt()
            now = mono()
            self._fresh = False
            state.rx_offset = rx_offset = time.time() - now  # bus timestamps (wall clock) -> monotonic, every tick
            state, out = step(state, (), now)
            c1 = tt() if prof is not None else 0.0
            out, t_send = self._send(out)  # its age checked again right before the send (loop.expire)
            c2 = tt() if prof is not None else 0.0
            if sent_late(state, out, t_send - rx_offset):  # counted; logged at the 1st, 2nd, 4th, ...
                if d.valid_sent_late & (d.valid_sent_late - 1) == 0:
                    log.warning("a valid pose left %.1f ms after its set was received (max_sample_age %.1f ms): %d so far",
                                (t_send - rx_offset - out.received) * 1e3, state.config.loop.max_age * 1e3, d.valid_sent_late)
            if out.fresh:
                if math.isfinite(out.newest_rx):
                    d.latency.push(t_send - out.newest_rx)
                # catch-up accounting: complete sets no tick solved, and gaps in what was solved
                completed = state.assembler.completed
                self.sets_skipped += max(0, completed - last_completed - 1)
                last_completed = completed
                rx = out.received
                if rx == rx and last_solved_rx == last_solved_rx and rx - last_solved_rx > 2.0 * T:
                    self.gaps += 1
                    self.last_gap = gap = rx - last_solved_rx
                    if gap > self.max_gap:
                        self.max_gap = gap
                last_solved_rx = rx
                if rx == rx:
                    self._next_due = rx + (1.0 - NAP_LEAD) * T
            if self._last_tick_start == self._last_tick_start:  # not NaN
                d.jitter.push(abs(now - self._last_tick_start - T))
            self._last_tick_start = now
            self._record(out, t_send)
            if self.live is not None:
                self.live.tick(out, t_send, d.ticks)  # never blocks, never raises
            c3 = tt() if prof is not None else 0.0
            if self.on_tick is not None:
                self.on_tick(out, t_send)
            if self._rotate:
                self._rotate = False
                if self.recorder is not None:
                    self.recorder.rotate()
                    log.info("SIGHUP: recording rotated")
            end = mono()
            c_end = tt()
            cpu = c_end - c0
            d.tick_cpu.push(cpu)
            v = sched.done(plan, now, end, fresh=out.fresh, arrival=out.received if out.fresh else None, cpu=cpu)
            if v.phase is not None:
                assert v.wake is not None  # set with the phase
                d.phase.push(v.phase)
                d.wake.push(v.wake)
            d.skipped_slots = sched.skipped_slots
            if v.missed:
                d.deadline_misses += 1
                if v.cause == "late_start":
                    d.misses_late_start += 1
                elif v.cause == "overrun":
                    d.misses_overrun += 1
                self.recent_misses.append(
                    {
                        "time": time.time(),
                        "cause": v.cause,
                        "late_ms": (end - v.slot_end) * 1e3,
                        "tick_start_phase": (now - (v.slot_end - T)) / T,
                        "set_phase": v.phase,  # where in its slot the set arrived (None: no new set)
                        "wake_ms": v.wake * 1e3 if v.wake is not None else None,  # set arrival -> tick start
                        "tick_wall_ms": (end - now) * 1e3,
                        "tick_cpu_ms": cpu * 1e3,
                    }
                )
            elif v.on_time:
                # only a tick that ended on time feeds the watchdog (an extra tick for a slot
                # whose stale check already ran is not a miss, but not proof of timeliness either)
                self.notifier.watchdog(end)
            self._periodic(end, v.slot_end - end)  # once a second, sliced over ticks that left slack
            if gcp is not None:
                counts = gc.get_count()
                if counts[0] > gc_t0:  # else nothing is due: no clock read
                    due = gcp.due(counts, v.slot_end - mono())
                    if due is not None:
                        gc.collect(due[0])
                        self.gc_passes[due[0]] += 1
                        self.gc_forced += due[1]
            if prof is not None:
                c_last = tt()
                p = prof.parts
                rx_rec, enc = self._rx_rec_cpu, self._encode_cpu
                p["receive"] += c0 - c_prev - rx_rec
                p["solve"] += c1 - c0 - enc
                p["encode_send"] += enc + c2 - c1
                p["recording"] += rx_rec + c3 - c2
                p["loop"] += c_last - c3
                prof.total += c_last - c_prev
                prof.ticks += 1
                self._rx_rec_cpu = self._encode_cpu = 0.0
                c_prev = c_last
        self.loop_cpu = tt() - cpu0
        self.loop_wall = time.perf_counter() - wall0
        self._slot = plan.k if plan is not None else 0
        self._running = False

    def _record(self, out: TickOutput, t_send: float) -> None:
        rec = self.recorder
        if rec is None:
            return
        rec.frames_in(self._rx_rows.take())  # one compact record per tick and direction
        self._pack_sent()
        rec.frames_out(self._tx_rows.take())
        t_ns = int(t_send * 1e9)
        if self._compact_log:  # one packed row per tick; the pose only for the 3D view's transform
            pose = out.pose if out.valid else None
            rec.tick(t_ns, fmt.pack_tick(self.tick_row(out, t_ns)), (pose.position, pose.quaternion) if pose is not None else None)
            return
        latest = self.state.assembler.latest
        if out.fresh and latest is not None:
            rec.sample_set(int(latest.newest_rx * 1e9) if math.isfinite(latest.newest_rx) else t_ns, latest.sample, latest.values)
        rec.solution(t_ns, self.solution_record(out, t_send))

    def solution_record(self, out: TickOutput, t_send: float) -> dict[str, Any]:
        """The tick's decision as recorded (hexapose.replay's solution topic)."""
        rec = _decision(self.state.diag.ticks, out, t_send)
        sol = out.solution
        if sol is not None and out.fresh:
            rec["solution"] = sol.to_dict()
        return rec

    def tick_row(self, out: TickOutput, t_ns: int) -> tuple[Any, ...]:
        """The tick's Ticks row as a compact log keeps it (``[recording] encoding = "compact"``),
        straight from the decision (:func:`hexapose.replay.format.tick_values`): the row
        :meth:`solution_record` would give, with the latency exact in ns (the send's time minus
        the set's newest receive time), and no record, candidates or residuals built for it."""
        sol = out.solution if out.fresh else None
        latency = None
        if out.fresh:
            rx = out.newest_rx
            latency = t_ns - int(rx * 1e9) if math.isfinite(rx) else 0
        status = method = worst = None
        cost, dof = math.nan, None
        if sol is not None:
            status, method, worst, dof = sol.status.value, sol.method, sol.worst, len(sol.residuals) - 6
            if math.isfinite(sol.cost):
                cost = sol.cost
        return fmt.tick_values(t_ns, self.state.diag.ticks, out.sample, out.status_code, valid=out.valid, continuity=out.continuity,
                               fresh=out.fresh, solved=sol is not None, solver_status=status, method=method, cost=cost, dof=dof,
                               worst=worst, solve_time_s=out.solve_time, latency_ns=latency,
                               age_s=out.age if math.isfinite(out.age) else None)

    def _periodic_steps(self) -> Iterator[None]:
        """Once a second: systemd STATUS= (when it changed) and a diagnostics record, in
        slices of at most ~0.1 ms, one per tick that left slack.  Done in one go it took
        0.2-0.8 ms (a sort per 4096-sample window), so the tick after it started late: at
        1 kHz that was a deadline miss a second."""
        self.state.diag.mismatch.verdict(time.monotonic())  # on the loop thread; the others read .last
        self._check_recording()
        line = self.one_line()
        if line != self._last_status_line:
            self.notifier.status(line)
            self._last_status_line = line
        if self.recorder is None and (self.live is None or not self.live.connected):
            return
        yield
        doc = self.diagnostics(windows=False)
        for key, w, scale in self._windows():
            yield
            doc[key] = w.summary(scale)
        yield
        if self.live is not None:
            self.live.diagnostics(doc)
        if self.recorder is not None:
            self.recorder.diagnostics(time.time_ns(), doc)

    def _periodic(self, end: float, slack: float) -> None:
        """Start the once-a-second job when due; run one slice of it in a tick with `slack` s left
        (or anyway once it has waited a second)."""
        if self._periodic_job is None:
            if end < self._next_status_notify:
                return
            self._next_status_notify = end + 1.0
            self._periodic_job = self._periodic_steps()
            self._periodic_since = end
        if slack >= min(5e-4, 0.4 * self.config.loop.period) or end - self._periodic_since > 1.0:
            try:
                next(self._periodic_job)
            except StopIteration:
                self._periodic_job = None

    def _shutdown(self) -> None:
        self.notifier.stopping()
        if self._status_server is not None:
            self._status_server.close()
            self._status_server = None
        if self.recorder is not None:
            try:
                self.recorder.frames_in(self._rx_rows.take())
                self._pack_sent()
                self.recorder.frames_out(self._tx_rows.take())
                self.recorder.close()
            except Exception as exc:  # noqa: BLE001 - closing must go on to the bus
                log.error("recorder close: %s", exc)
        if self.live is not None:
            self.live.close()
        self._close_bus()
        self.bus_state = "closed"
        self.notifier.close()

    # ------------------------------------------------------------------ reporting

    def one_line(self) -> str:
        """The one-line summary (systemd STATUS=, `hexapose demo`)."""
        d = self.state.diag
        last = self.state.last
        st = last.status if last is not None else "starting"
        lat = d.latency.summary(1e3)
        lat_s = f"lat p99 {lat['p99']:.2f} ms" if lat["p99"] is not None else "lat -"
        return (
            f"{st}{' (continuity)' if last is not None and last.continuity else ''}; bus {self.bus_state}; "
            f"{d.ticks} ticks, {d.deadline_misses} misses, {d.stale_ticks} stale; {lat_s}"
            + (f"; {d.valid_sent_late} valid sent late" if d.valid_sent_late else "")
            + (f"; {d.mismatch.last.short}" if d.mismatch.last.mismatch else "")
        )

    def _windows(self) -> tuple[tuple[str, Any, float], ...]:
        """(key, window, scale) of every sliding window in the diagnostics."""
        d = self.state.diag
        return (
            ("latency_ms", d.latency, 1e3),
            ("solve_time_ms", d.solve_time, 1e3),
            ("jitter_ms", d.jitter, 1e3),
            ("set_phase", d.phase, 1.0),
            ("wake_ms", d.wake, 1e3),
            ("tick_cpu_ms", d.tick_cpu, 1e3),
        )

    def diagnostics(self, windows: bool = True) -> dict[str, Any]:
        """Every diagnostic (counters, windows in ms), JSON-able.  windows=False leaves the
        window summaries out (the loop adds them one per tick, see :meth:`_periodic_steps`)."""
        d = self.state.diag
        a = self.state.assembler
        accepted = _snapshot(getattr(self.codec, "accepted", Counter()))
        rejects = _snapshot(getattr(self.codec, "rejects", Counter()))
        rej_by_id: dict[str, dict[str, int]] = {}
        for key, n in rejects.items():
            if isinstance(key, tuple) and len(key) == 2:
                aid, reason = key
            else:
                aid, reason = "?", str(key)
            rej_by_id.setdefault(_hexid(aid), {})[str(reason)] = n
        uptime = time.monotonic() - self.started_mono
        return {
            "ticks": d.ticks,
            "solves": d.solves,
            "valid_ticks": d.valid_ticks,
            "continuity_ticks": d.continuity_ticks,
            "stale_ticks": d.stale_ticks,
            "no_data_ticks": d.no_data_ticks,
            "deadline_misses": d.deadline_misses,
            "deadline_misses_by_cause": dict(self.schedule.by_cause),
            "skipped_slots": d.skipped_slots,
            "extra_ticks": self.extra_ticks,
            "recent_misses": list(self.recent_misses),
            "status_counts": dict(d.status_counts),
            "geometry_mismatch": d.mismatch.last.to_dict(),
            "measurement_errors": d.measurement_errors,
            "solver_errors": d.solver_errors,
            "rate_hz": self.config.loop.rate_hz,
            "rate_achieved_hz": (d.ticks - self.extra_ticks) / uptime if uptime > 0 else 0.0,
            "frames": {
                "received": self.frames_received,
                "sent": self.frames_sent,
                "send_errors": self.send_errors,
                "accepted_by_id": {_hexid(k): v for k, v in accepted.items()},
                "rejected_by_id": rej_by_id,
                "rejected": sum(rejects.values()),
                "events": {f"{_hexid(k[0])}:{k[1]}": n for k, n in _snapshot(getattr(self.codec, "events", Counter())).items()},
                "encode_errors": {f"{k[0]}.{k[1]}": n for k, n in _snapshot(getattr(self.codec, "encode_errors", Counter())).items()},
                "late": a.late,
            },
            "sample_sets": {"coherent": a.completed, "abandoned": a.abandoned, "resyncs": a.resyncs, "pending": len(a.pending),
                            "untrusted_timestamps": self.state.untrusted_timestamps},
            "catch_up": {
                "frames_skipped": self.frames_skipped,
                "sets_skipped": self.sets_skipped,
                "gaps": self.gaps,
                "last_gap_s": self.last_gap if math.isfinite(self.last_gap) else None,
                "max_gap_s": self.max_gap,
                "drain_cut": self.drain_cut,
                "backlog_s": self.last_backlog,
                "max_backlog_s": self.max_backlog,
            },
            "bus": {
                "state": self.bus_state,
                "error_frames": self.error_frames,
                "failures": self.bus_failures,
                "opens": self.bus_opens,
                "last_error": self.last_bus_error,
                "recent_errors": [{"time": t, "error": e} for t, e in list(self.bus_error_log)],
                "channel_info": getattr(self.bus, "channel_info", None),
            },
            "phase_shift_ms": self.phase_shift * 1e3,
            "phase_acquisitions": self.phase_acquisitions,
            "watchdog": {"interval_s": self.notifier.watchdog_interval, "sent": self.notifier.sent, "failures": self.notifier.failures},
            "receive_path": self._io.kind if self._io is not None else None,
            "expired_at_send": d.expired_at_send,
            "valid_sent_late": d.valid_sent_late,
            "gc": {"in_slack": self._gc_policy is not None, "passes": list(self.gc_passes), "forced": self.gc_forced},
            **({"tick_cpu_split_us": self.profile.per_tick_us()} if self.profile is not None else {}),
            **({key: w.summary(scale) for key, w, scale in self._windows()} if windows else {}),
        }

    def status_document(self) -> dict[str, Any]:
        """The status socket's JSON document."""
        last = self.state.last
        rec = self.recorder.state() if self.recorder is not None else {"state": "off"}
        return {
            "hexapose": hexapose_version(),
            "pid": os.getpid(),
            "running": self._running,
            "started": self.started_wall,
            "uptime_s": time.monotonic() - self.started_mono,
            "config": self.config.to_dict(),
            "summary": self.one_line(),
            "valid": bool(last is not None and last.valid),
            "last": last.to_dict() if last is not None else None,
            "diagnostics": self.diagnostics(),
            "recorder": rec,
            "recording_error": self.recording_error,  # a recording that failed to start or stopped (None: fine or off)
            "recording_required": self.config.recording.enabled and self.config.recording.required,
        }


def _hexid(x: Any) -> str:
    return f"0x{x:03X}" if isinstance(x, int) else str(x)


__all__ = ["Daemon", "STATUS_CODES", "TickProfile", "DATA_CUTOFF", "EARLY", "MIN_GAP", "PHASE_GAIN", "PHASE_TARGET", "RELOCK_SLOTS"]
