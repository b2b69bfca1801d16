"""The daemon's per-tick logic, free of I/O: assemble coherent sample sets,
decide stale / solve / choose, count diagnostics.

The shell (:mod:`hexapose.daemon.run`) owns the bus, the clock and the
sockets; it feeds decoded frames in with :func:`ingest` as they arrive and
calls :func:`step` once per loop slot.  Tests and replay call the same two
functions with recorded frames and invented times, no bus needed.

Times: ``now`` and frame ``arrival`` are monotonic seconds (the loop's
clock; ``arrival`` = when the loop read the frame).  ``SensorFrame.timestamp``
is the bus receive timestamp (python-can's; on SocketCAN the kernel's receive
time, wall clock).  A set's age is taken from when it was *received*: with
:attr:`DaemonState.rx_offset` set (wall clock minus monotonic clock, which the
shell measures every tick), the receive time is the newest frame's bus
timestamp on the monotonic clock, never later than when the loop read it; so a
set read late (the daemon stopped, stalled or overloaded while frames kept
arriving) is as old as it really is.  Without it (replay, tests), the read time.
"""

from __future__ import annotations

import collections
import math
import time
from dataclasses import dataclass, field, replace
from typing import Any, Callable, Iterable, Mapping

import numpy as np

from hexapose.solvers import solve
from hexapose.solvers.errors import MeasurementError
from hexapose.solvers.measurement import Measurement
from hexapose.solvers.pipeline import DEFAULT_TUNING
from hexapose.solvers.pose import Pose
from hexapose.solvers.solution import STATUS_CODES, Solution, Status

from hexapose.dbc.assembly import Assembler, FrameLike, SampleSet, required_names

from .config import DaemonConfig
from .mismatch import GeometryMismatch



# --------------------------------------------------------------------------- sliding windows


class Window:
    """Fixed-size ring of the last `size` floats; percentiles on demand (cheap to push)."""

    __slots__ = ("_buf", "_n", "_i", "size", "max_ever", "count")

    def __init__(self, size: int):
        self.size = size
        self._buf = np.zeros(size)
        self._n = 0
        self._i = 0
        self.max_ever = 0.0
        self.count = 0

    def push(self, x: float) -> None:
        self._buf[self._i] = x
        self._i = (self._i + 1) % self.size
        if self._n < self.size:
            self._n += 1
        self.count += 1
        if x > self.max_ever:
            self.max_ever = x

    def values(self) -> np.ndarray:
        return self._buf[: self._n].copy()

    def summary(self, scale: float = 1.0) -> dict[str, float | int | None]:
        """p50 / p99 / max over the window and the all-time max, times `scale`.

        Percentiles by linear interpolation between order statistics (numpy's
        default), from one sort: cheap enough for the status socket."""
        n = self._n
        if n == 0:
            return {"n": 0, "p50": None, "p99": None, "max": None, "max_ever": None}
        v = np.sort(self._buf[:n])

        def q(f: float) -> float:
            x = f * (n - 1)
            i = int(x)
            j = min(i + 1, n - 1)
            return float(v[i] + (v[j] - v[i]) * (x - i))

        return {
            "n": n,
            "p50": q(0.50) * scale,
            "p99": q(0.99) * scale,
            "max": float(v[n - 1]) * scale,
            "max_ever": self.max_ever * scale,
        }


# --------------------------------------------------------------------------- diagnostics and state


@dataclass
class Diagnostics:
    """Counters and windows the loop maintains each tick (cheap: integer adds and ring writes)."""

    window: int = 4096
    ticks: int = 0
    solves: int = 0
    stale_ticks: int = 0
    no_data_ticks: int = 0
    valid_ticks: int = 0
    continuity_ticks: int = 0
    deadline_misses: int = 0
    misses_late_start: int = 0
    misses_overrun: int = 0
    expired_at_send: int = 0  # valid when solved, older than max_age when sent: published stale (expire())
    valid_sent_late: int = 0  # went out valid, but the send ended more than max_age after the set's receive time
    skipped_slots: int = 0
    measurement_errors: int = 0
    solver_errors: int = 0
    status_counts: collections.Counter[str] = field(default_factory=collections.Counter)
    mismatch: GeometryMismatch = field(default_factory=GeometryMismatch)  # "the geometry does not match the machine"
    solve_time: Window = field(init=False)
    latency: Window = field(init=False)
    jitter: Window = field(init=False)
    tick_cpu: Window = field(init=False)
    phase: Window = field(init=False)
    wake: Window = field(init=False)

    def __post_init__(self) -> None:
        self.phase = Window(self.window)
        self.wake = Window(self.window)
        self.solve_time = Window(self.window)
        self.latency = Window(self.window)
        self.jitter = Window(self.window)
        self.tick_cpu = Window(self.window)


@dataclass(frozen=True)
class TickOutput:
    """What one tick decided.

    status: status name (STATUS_CODES keys).  valid: the pose may be used.
    continuity: an ambiguous solve resolved by continuity (valid, flagged).
    pose: the published pose (None unless valid).  solution: the solver's
    record (None on stale / no_data, or the cached one when `fresh` is False).
    sample: the sample counter of the set used (None on no_data).
    fresh: this tick solved a set not solved before.
    newest_rx: newest input-frame receive timestamp of the set (bus clock, s).
    age: age of the set at `now` (s).  solve_time: s, 0 when not solved this tick.
    received: when the set was received (monotonic s; see the module docstring;
        NaN on no_data); ``age = now - received``.
    messages: frames to send (pose, status, maybe heartbeat).
    """

    now: float
    status: str
    valid: bool
    continuity: bool
    pose: Pose | None
    solution: Solution | None
    sample: int | None
    fresh: bool
    newest_rx: float
    age: float
    solve_time: float
    received: float = math.nan
    messages: tuple[Any, ...] = ()

    @property
    def status_code(self) -> int:
        return STATUS_CODES[self.status]

    def to_dict(self) -> dict[str, Any]:
        sol = self.solution
        return {
            "status": self.status,
            "status_code": self.status_code,
            "valid": self.valid,
            "continuity": self.continuity,
            "sample": self.sample,
            "age_ms": None if not math.isfinite(self.age) else self.age * 1000.0,
            "pose": self.pose.to_dict() if self.pose is not None else None,
            "method": sol.method if sol is not None else None,
            "candidates": len(sol.candidates) if sol is not None else 0,
            "worst": sol.worst if sol is not None else None,
            "message": sol.message if sol is not None else "",
            "cost": (None if sol is None or not math.isfinite(sol.cost) else float(sol.cost)),
        }


_new = object.__new__


def _tick_output(now: float, status: str, valid: bool, continuity: bool, pose: Pose | None, solution: Solution | None, sample: int | None,
                 fresh: bool, newest_rx: float, age: float, solve_time: float, received: float) -> TickOutput:
    """TickOutput(...) (messages empty) without the frozen dataclass's one ``object.__setattr__``
    per field: 13 of them were ~10 us of every tick on this VM."""
    out = _new(TickOutput)
    out.__dict__.update(now=now, status=status, valid=valid, continuity=continuity, pose=pose, solution=solution, sample=sample,
                        fresh=fresh, newest_rx=newest_rx, age=age, solve_time=solve_time, received=received, messages=())
    return out


Encoder = Callable[["DaemonState", TickOutput], list[Any]]
"""Builds the frames of one tick (pose/status/heartbeat) from its decision."""

SolveFn = Callable[..., Solution]


def _default_solve() -> SolveFn:
    return solve


@dataclass
class DaemonState:
    """Everything :func:`step` carries from one tick to the next."""

    config: DaemonConfig
    assembler: Assembler
    solve: SolveFn
    encode: Encoder | None = None
    clock: Callable[[], float] = time.perf_counter
    diag: Diagnostics = field(default_factory=Diagnostics)
    last: TickOutput | None = None
    last_valid_pose: Pose | None = None
    last_valid_time: float = -math.inf
    cached_sample: int | None = None
    cached: tuple[str, bool, bool, Pose | None, Solution | None] | None = None
    next_heartbeat: float = -math.inf
    heartbeat_counter: int = 0
    rx_offset: float | None = None
    """Bus receive timestamps minus the loop's clock (s; wall minus monotonic for SocketCAN and
    python-can's virtual bus), set by the shell; None: age sets from their read time."""
    untrusted_timestamps: int = 0
    """Sets whose bus timestamp was not on the expected clock (more than MAX_RX_AGE old or in
    the future): aged from their read time instead."""
    _names: tuple[tuple[str, ...], dict[int, tuple[str, str | None]], tuple[str, ...]] | None = None
    _solve_kw: tuple[Any, dict[str, Any]] | None = None
    """(the solver configuration, solve's keyword arguments from it): built once, not per tick."""

    @classmethod
    def from_config(
        cls,
        config: DaemonConfig,
        *,
        modulo: int = 256,
        solve: SolveFn | None = None,
        encode: Encoder | None = None,
    ) -> "DaemonState":
        geometry = config.geometry.geometry
        resync = max(0.1, 20 * config.loop.period)
        assembler = Assembler(required_names(geometry, config.solver.legs), modulo, resync_after=resync)
        return cls(
            config=config,
            assembler=assembler,
            solve=solve or _default_solve(),
            encode=encode,
            diag=Diagnostics(window=config.loop.window),
        )

    def measurement(self, values: Mapping[str, float]) -> Measurement:
        """The solver's Measurement from a coherent set's values (names L1..L9, t1_i, t2_i as in the README)."""
        if self._names is None:
            geometry = self.config.geometry.geometry
            lengths = tuple(f"L{i}" for i in range(1, 7))
            encoders = geometry.encoders
            angles: dict[int, tuple[str, str | None]] = {}
            for leg in sorted(self.config.solver.legs or encoders):  # in leg order, as Measurement keeps them
                fitted = encoders.get(leg, ())
                if "t1" in fitted:
                    angles[leg] = (f"t1_{leg}", f"t2_{leg}" if "t2" in fitted else None)
            passive = tuple(f"L{7 + j}" for j in range(len(geometry.passive_legs)))
            self._names = (lengths, angles, passive)
        lengths, angles, passive = self._names
        return Measurement._fast(
            tuple([values[n] for n in lengths]),
            {leg: (values[a], values[b] if b is not None else None) for leg, (a, b) in angles.items()},
            tuple([values[n] for n in passive]),
        )


# --------------------------------------------------------------------------- the pure-ish core


MAX_RX_AGE = 3600.0
"""s: a bus timestamp more than this before `now` is not taken as a receive time on the wall
clock (an interface stamping with its own clock): the set is aged from its read time."""

RX_SLACK = 0.005
"""s: a bus timestamp up to this far ahead of the read time is clock granularity / offset
measurement error, not another clock."""


def received_time(state: DaemonState, latest: SampleSet, now: float) -> float:
    """When `latest` was received, on the loop's clock (s): its newest frame's bus timestamp
    converted with :attr:`DaemonState.rx_offset`, at most its read time (``completed``)."""
    off = state.rx_offset
    read = latest.completed
    if off is None:
        return read
    rx = latest.newest_rx - off
    if not (now - MAX_RX_AGE <= rx <= read + RX_SLACK):  # NaN included
        state.untrusted_timestamps += 1
        return read
    return rx if rx < read else read


def ingest(state: DaemonState, frame: FrameLike, arrival: float) -> bool:
    """Feed one decoded frame (received at monotonic `arrival`); True when a newer coherent set completed."""
    return state.assembler.add(frame, arrival)


def choose(state: DaemonState, solution: Solution, now: float) -> tuple[str, bool, bool, Pose | None]:
    """(status, valid, continuity, pose) for one solution under the configured ambiguity policy.

    Only UNIQUE is valid as is.  AMBIGUOUS is valid (flagged ``continuity``)
    only with policy "continuity", a previous valid pose at most
    ``continuity_max_age_ms`` old, exactly one candidate within
    ``continuity_max_step_m`` / ``continuity_max_angle_rad`` of it.
    """
    status = solution.status.value
    if solution.status is Status.UNIQUE and solution.pose is not None:
        return status, True, False, solution.pose
    if solution.status is Status.AMBIGUOUS:
        cfg = state.config.solver
        prev = state.last_valid_pose
        if cfg.ambiguity == "continuity" and prev is not None and now - state.last_valid_time <= cfg.continuity_max_age_ms / 1000.0:
            near = []
            for cand in solution.candidates or ((solution.pose,) if solution.pose is not None else ()):
                dp, ang = cand.distance(prev)
                if dp <= cfg.continuity_max_step_m and ang <= cfg.continuity_max_angle_rad:
                    near.append(cand)
            if len(near) == 1:
                return status, True, True, near[0]
    return status, False, False, None


def step(state: DaemonState, frames: Iterable[tuple[FrameLike, float]], now: float) -> tuple[DaemonState, TickOutput]:
    """One loop tick at monotonic time `now` (s).

    `frames`: (decoded frame, monotonic arrival time) pairs not yet ingested
    (the live loop ingests as frames arrive and passes none).  Takes the newest
    coherent set; received (:func:`received_time`) more than ``loop.max_age``
    before `now` -> ``stale``, whenever it is read; never any -> ``no_data``;
    else solves it (once per set; a set already solved is published again from
    the cache) with the previous valid pose as prior, and chooses.  Returns the
    state (same object, updated) and the tick's decision with its frames.
    """
    for frame, arrival in frames:
        state.assembler.add(frame, arrival)
    d = state.diag
    d.ticks += 1
    latest = state.assembler.latest
    solution: Solution | None = None
    fresh = False
    solve_time = 0.0
    if latest is None:
        status, valid, continuity, pose, sample, age, rx = "no_data", False, False, None, None, math.inf, math.nan
        received = math.nan
        d.no_data_ticks += 1
    else:
        received = received_time(state, latest, now)
        sample, age, rx = latest.sample, now - received, latest.newest_rx
        if age > state.config.loop.max_age:
            status, valid, continuity, pose = "stale", False, False, None
            d.stale_ticks += 1
        elif state.cached is not None and state.cached_sample == latest.sample:
            status, valid, continuity, pose, solution = state.cached
        else:
            fresh = True
            t0 = state.clock()
            solution = _solve(state, latest.values)
            solve_time = state.clock() - t0
            d.solves += 1
            d.solve_time.push(solve_time)
            d.mismatch.push_solution(now, solution)
            if solution is None:
                status, valid, continuity, pose = "no_solution", False, False, None
            else:
                status, valid, continuity, pose = choose(state, solution, now)
            state.cached_sample = latest.sample
            state.cached = (status, valid, continuity, pose, solution)
    if valid:
        d.valid_ticks += 1
        if continuity:
            d.continuity_ticks += 1
        if fresh:
            state.last_valid_pose = pose
            state.last_valid_time = received
    d.status_counts[status] += 1
    out = _tick_output(now, status, valid, continuity, pose if valid else None, solution, sample, fresh, rx, age, solve_time, received)
    if state.encode is not None:
        # frozen: set the one field in place rather than copy the record (replace())
        out.__dict__["messages"] = tuple(state.encode(state, out))
    state.last = out
    return state, out


def expire(state: DaemonState, out: TickOutput, now: float) -> TickOutput:
    """The tick's output as it stands at `now` (monotonic s), just before it is sent.

    :func:`step` ages the set at the tick's start; a slow solve or a process
    starved of CPU between that check and the send would let a valid pose leave
    older than ``loop.max_age``.  Such a pose goes out ``stale`` instead (counted
    in ``expired_at_send``), with its frames encoded again.  Anything else is
    returned unchanged.
    """
    if not _too_old(state, out, now):
        return out
    d = state.diag
    d.valid_ticks -= 1
    if out.continuity:
        d.continuity_ticks -= 1
    d.status_counts[out.status] -= 1
    d.status_counts["stale"] += 1
    d.stale_ticks += 1
    d.expired_at_send += 1
    late = replace(out, status="stale", valid=False, continuity=False, pose=None, age=now - out.received, messages=())
    if state.encode is not None:
        object.__setattr__(late, "messages", tuple(state.encode(state, late)))
    state.last = late
    return late


def sent_late(state: DaemonState, out: TickOutput, sent: float) -> bool:
    """Whether `out`, which went out valid, left older than ``loop.max_age`` anyway: `sent`
    (monotonic s) is when its send returned.  The process lost its CPU after :func:`expire`;
    a frame that is out cannot be recalled, so it is counted (``valid_sent_late``)."""
    if not _too_old(state, out, sent):
        return False
    state.diag.valid_sent_late += 1
    return True


def _too_old(state: DaemonState, out: TickOutput, now: float) -> bool:
    """A valid output whose set is older than ``loop.max_age`` at `now` (the rule of
    :func:`expire` and :func:`sent_late`)."""
    return out.valid and now - out.received > state.config.loop.max_age


def _solve(state: DaemonState, values: Mapping[str, float]) -> Solution | None:
    """Solve one set; a bad measurement or a solver exception is counted, never raised into the loop."""
    try:
        m = state.measurement(values)
    except (MeasurementError, KeyError):
        state.diag.measurement_errors += 1
        return None
    cfg = state.config.solver
    kw = state._solve_kw
    if kw is None or kw[0] is not cfg:
        # once per configuration, not per tick (the tuning comparison is a dataclass __eq__)
        kw = state._solve_kw = (cfg, {"refine": cfg.refine, "legs": tuple(cfg.legs) or None,
                                      **({"tuning": cfg.tuning} if cfg.tuning != DEFAULT_TUNING else {})})  # [solver.tuning]; a test's solve stub need not take it
    try:
        return state.solve(state.config.geometry.geometry, m, cfg.method, prior=state.last_valid_pose, **kw[1])
    except Exception:  # noqa: BLE001 - a solver bug must not stop the loop; counted and reported
        state.diag.solver_errors += 1
        return None
