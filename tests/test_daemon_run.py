"""The running daemon on python-can's virtual bus: notify, status socket, stale/recovery,
bus failures and reopen, published frames.  The solver is a stand-in that returns the
pose the sensors were made from (what the loop does with it is under test here; the
real solver is exercised in test_daemon_integration.py)."""

from __future__ import annotations

import os
import socket
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import can
import pytest

from daemon_support import DaemonThread, Sensors, channel_name, make_config
from hexapose.daemon import cli
from hexapose.dbc.codec import Codec, PoseAssembler
from hexapose.daemon.notify import Notifier
from hexapose.solvers import Pose, Solution, Status


def home_solver(pose: Pose):  # type: ignore[no-untyped-def]
    def solve(geometry: Any, measurement: Any, method: str, prior: Any = None, **kw: Any) -> Solution:
        return Solution(pose=pose, status=Status.UNIQUE, method="four_angles", refined=True, cost=0.5)

    return solve


@pytest.fixture
def short_dir():  # type: ignore[no-untyped-def]
    d = tempfile.mkdtemp(prefix="hxd", dir="/tmp")
    yield Path(d)
    for p in sorted(Path(d).rglob("*"), reverse=True):
        p.unlink() if not p.is_dir() else p.rmdir()
    os.rmdir(d)


class NotifyListener(threading.Thread):
    """Reads a notify socket continuously (an AF_UNIX datagram queue holds only ~10 messages:
    a test that stops reading would make the daemon's later messages fail)."""

    def __init__(self, sock: socket.socket):
        super().__init__(daemon=True)
        self.sock = sock
        self.msgs: list[str] = []
        self.halt = threading.Event()
        sock.settimeout(0.05)

    def run(self) -> None:
        while not self.halt.is_set():
            try:
                self.msgs.append(self.sock.recv(4096).decode())
            except TimeoutError:
                continue

    def wait_for(self, pred: Any, timeout: float = 10.0) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if any(pred(m) for m in list(self.msgs)):
                return True
            time.sleep(0.01)
        return False

    def stop(self) -> None:
        self.halt.set()
        self.join(2)


def test_notify_status_socket_and_exit_codes(short_dir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    ch = channel_name()
    sock = str(short_dir / "hexapose.sock")
    cfg = make_config(ch, socket=sock)
    g = cfg.geometry.geometry
    home = Pose(g.home_position, g.home_quaternion)
    nsock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    nsock.bind(str(short_dir / "notify"))
    listener = NotifyListener(nsock)
    listener.start()
    notifier = Notifier(environ={"NOTIFY_SOCKET": str(short_dir / "notify"), "WATCHDOG_USEC": "100000"})
    sensors = Sensors(g, ch)
    sensors.start()
    try:
        with DaemonThread(cfg, solve=home_solver(home), notifier=notifier) as dt:
            assert listener.wait_for(lambda m: True)
            assert listener.msgs[0].startswith("READY=1\nSTATUS=")
            dt.wait_for(lambda t: len(t) > 50 and t[-1].valid)
            assert listener.wait_for(lambda m: m == "WATCHDOG=1")
            # a loaded machine can make the pose stale for an instant: ask until it is valid
            assert _until_code(["status", "--socket", sock], 0)
            out = capsys.readouterr().out
            assert "VALID" in out and "four_angles" in out
            sensors.pause()
            dt.wait_for(lambda t: t[-1].status == "stale")
            assert cli.main(["status", "--socket", sock, "--json"]) == 2
            capsys.readouterr()
            sensors.resume()
            dt.wait_for(lambda t: t[-1].valid)
        assert listener.wait_for(lambda m: m == "STOPPING=1", timeout=5)
        assert notifier.failures == 0
        assert not Path(sock).exists()
        assert cli.main(["status", "--socket", sock]) == 3
    finally:
        listener.stop()
        sensors.stop()
        nsock.close()


def _until_code(argv: list[str], code: int, timeout: float = 10.0) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cli.main(argv) == code:
            return True
        time.sleep(0.05)
    return False


@pytest.mark.parametrize("trigger", ["data", "deadline"])
def test_stale_within_two_ticks_and_recovery(trigger: str) -> None:
    ch = channel_name()
    cfg = make_config(ch, loop={"trigger": trigger})
    g = cfg.geometry.geometry
    home = Pose(g.home_position, g.home_quaternion)
    sensors = Sensors(g, ch)
    sensors.start()
    try:
        with DaemonThread(cfg, solve=home_solver(home)) as dt:
            dt.wait_for(lambda t: sum(x.valid for x in t) > 100)
            sensors.pause()
            ticks = dt.wait_for(lambda t: t[-1].status == "stale")
            last_fresh = max(i for i, x in enumerate(ticks) if x.fresh)
            first_stale = next(i for i, x in enumerate(ticks) if i > last_fresh and x.status == "stale")
            # "deadline" ticks at slot starts, so a set can be up to a slot older when it is solved
            assert first_stale - last_fresh <= (2 if trigger == "data" else 3)
            assert all(x.valid for x in ticks[last_fresh:first_stale])
            n = len(dt.snapshot())
            sensors.resume()
            after = dt.wait_for(lambda t: len(t) > n and t[-1].valid and t[-1].fresh)
            assert all(not x.valid for x in after[first_stale:n])  # nothing valid while stale
    finally:
        sensors.stop()


def test_published_frames_decode_to_the_pose() -> None:
    ch = channel_name()
    cfg = make_config(ch, outputs={"heartbeat_hz": 50.0})
    g = cfg.geometry.geometry
    pose = Pose(g.home_position + [0.01, -0.02, 0.005], g.home_quaternion)
    consumer = can.Bus(interface="virtual", channel=ch)
    codec = Codec.from_dbc()
    pa = PoseAssembler(codec)
    sensors = Sensors(g, ch, pose=pose)
    sensors.start()
    try:
        with DaemonThread(cfg, solve=home_solver(pose)) as dt:
            dt.wait_for(lambda t: sum(x.valid for x in t) > 20)
            reports = []
            heartbeats = 0
            end = time.monotonic() + 5
            while len(reports) < 20 and time.monotonic() < end:
                m = consumer.recv(0.1)
                if m is None:
                    continue
                if m.arbitration_id == codec.heartbeat_message.frame_id:
                    heartbeats += 1
                r = pa.feed(m)
                if r is not None and r.valid:
                    reports.append(r)
        assert len(reports) >= 20
        for r in reports:
            assert r.status == "unique" and r.method == "four_angles" and r.refined
            assert r.position is not None and max(abs(a - b) for a, b in zip(r.position, pose.position)) <= 0.5e-6
        assert heartbeats >= 1
    finally:
        sensors.stop()
        consumer.shutdown()


class FlakyBus:
    """Wraps a virtual bus; recv raises (as socketcan does when the interface goes down) when armed."""

    def __init__(self, channel: str, fail: threading.Event):
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.fail = fail
        self.channel_info = "flaky"

    def recv(self, timeout: float | None = None) -> can.Message | None:
        if self.fail.is_set():
            self.fail.clear()
            raise can.CanOperationError("Failed to receive: Network is down", 100)
        return self.bus.recv(timeout)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.bus.send(msg)

    def shutdown(self) -> None:
        self.bus.shutdown()


def test_bus_failure_reopens_with_backoff_and_resumes() -> None:
    ch = channel_name()
    cfg = make_config(ch, bus={"reopen_min_s": 0.01, "reopen_max_s": 0.05})
    g = cfg.geometry.geometry
    home = Pose(g.home_position, g.home_quaternion)
    fail = threading.Event()
    opens = {"n": 0}

    def factory() -> Any:
        opens["n"] += 1
        if opens["n"] in (1, 3, 4):  # refuse the first open and two reopens
            raise can.CanInitializationError("No such device")
        return FlakyBus(ch, fail)

    sensors = Sensors(g, ch)
    sensors.start()
    try:
        with DaemonThread(cfg, solve=home_solver(home), bus_factory=factory) as dt:
            dt.wait_for(lambda t: sum(x.valid for x in t) > 50)
            n = len(dt.snapshot())
            fail.set()
            dt.wait_for(lambda t: len(t) > n and not t[-1].valid)
            after = dt.wait_for(lambda t: len(t) > n + 5 and t[-1].valid and t[-1].fresh)
            assert any(x.status == "stale" for x in after[n:])
            d = dt.daemon.diagnostics()
            assert d["bus"]["failures"] == 1 and d["bus"]["opens"] == 2 and opens["n"] == 5
            errors = [e["error"] for e in d["bus"]["recent_errors"]]
            assert sum("Network is down" in e for e in errors) == 1 and sum("No such device" in e for e in errors) == 3
            assert d["bus"]["state"] == "active"
    finally:
        sensors.stop()


def _burn(seconds: float) -> None:
    """Spend `seconds` of this thread's own CPU (a slow tick whatever the machine's load)."""
    end = time.thread_time() + seconds
    while time.thread_time() < end:
        pass


def test_watchdog_only_while_ticks_are_on_time(short_dir: Path) -> None:
    """Every tick made too long (3 ms of its own CPU in 2 ms slots): the loop is alive but stops
    feeding the watchdog, and the misses are the daemon's own (overrun); back on time,
    WATCHDOG=1 resumes.  Pings are counted inside the loop thread, between two slow ticks, so
    a late listener cannot blur the window."""
    ch = channel_name()
    cfg = make_config(ch)
    g = cfg.geometry.geometry
    home = Pose(g.home_position, g.home_quaternion)
    nsock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    nsock.bind(str(short_dir / "notify"))
    nsock.settimeout(0.05)
    notifier = Notifier(environ={"NOTIFY_SOCKET": str(short_dir / "notify"), "WATCHDOG_USEC": "40000"})  # ping every 20 ms
    halt = threading.Event()

    def listen() -> None:  # keeps the datagram socket from filling up
        while not halt.is_set():
            try:
                nsock.recv(4096)
            except TimeoutError:
                continue

    listener = threading.Thread(target=listen, daemon=True)
    listener.start()
    sensors = Sensors(g, ch)
    sensors.start()
    slow: list[tuple[int, int]] = []  # (watchdog pings sent, deadline misses) at each slow tick
    pinged = [0]
    ping = notifier.watchdog

    def counted_ping(now: float | None = None) -> bool:
        ok = ping(now)
        pinged[0] += ok
        return ok

    notifier.watchdog = counted_ping  # type: ignore[method-assign]

    def slow_tick(out: Any) -> None:
        slow.append((pinged[0], dt.daemon.state.diag.deadline_misses))
        _burn(0.003)

    try:
        with DaemonThread(cfg, solve=home_solver(home), notifier=notifier) as dt:
            end = time.monotonic() + 10
            while pinged[0] < 3 and time.monotonic() < end:
                time.sleep(0.01)
            assert pinged[0] >= 3
            causes0 = dict(dt.daemon.schedule.by_cause)
            dt.hook = slow_tick
            end = time.monotonic() + 20
            while len(slow) < 60 and time.monotonic() < end:
                time.sleep(0.01)
            dt.hook = None
            assert len(slow) >= 60
            # from the second slow tick on (the first ran after an ordinary tick): no ping, and
            # every tick a miss
            (p1, m1), (p2, m2) = slow[1], slow[-1]
            assert p2 == p1
            assert m2 - m1 == len(slow) - 2
            by = dt.daemon.schedule.by_cause
            grown = {k: by[k] - causes0[k] for k in by}
            assert sum(by.values()) == dt.daemon.state.diag.deadline_misses
            # 3 ms of CPU never fits a 2 ms slot: an overrun, or, for the set that arrived while
            # the previous tick ran, a late start; never blamed on the scheduler or the sensors
            assert grown["overrun"] >= 1 and grown["delayed"] == 0 and grown["late_data"] == 0, grown
            assert grown["overrun"] + grown["late_start"] >= len(slow) - 2, grown
            pings = pinged[0]
            end = time.monotonic() + 20
            while pinged[0] == pings and time.monotonic() < end:
                time.sleep(0.01)
            assert pinged[0] > pings
    finally:
        halt.set()
        listener.join(2)
        sensors.stop()
        nsock.close()


@pytest.mark.parametrize(
    "can_id, data, state",
    [
        (0x004, bytes([0, 0x20, 0, 0, 0, 0, 0, 0]), "error_passive"),  # CAN_ERR_CRTL, RX passive
        (0x004, bytes([0, 0x08, 0, 0, 0, 0, 0, 0]), "error_warning"),  # CAN_ERR_CRTL, TX warning
        (0x040, bytes(8), "bus_off"),  # CAN_ERR_BUSOFF
        (0x100, bytes(8), "active"),  # CAN_ERR_RESTARTED
    ],
)
def test_error_frames_are_counted_and_give_the_bus_state(can_id: int, data: bytes, state: str) -> None:
    """SocketCAN error frames (linux/can/error.h): counted, the controller state reported,
    never decoded as data."""
    from hexapose.daemon.run import Daemon

    d = Daemon(make_config(channel_name()), bus_factory=lambda: None, recorder=None)  # type: ignore[arg-type,return-value]
    d.bus_state = "active" if state != "active" else "bus_off"
    msg = can.Message(arbitration_id=can_id, data=data, is_error_frame=True, is_extended_id=False)
    assert d._on_message(msg, 0.0) is False
    assert d.error_frames == 1 and d.frames_received == 1
    assert d.bus_state == state
    assert d.diagnostics()["bus"]["error_frames"] == 1


def test_phase_is_acquired_at_start_and_after_a_gap() -> None:
    """trigger "data" end to end: the first set snaps the slot grid to it, sensors back after a
    gap are acquired again.  (Where the phase settles, the slew limit and the exact re-lock rule
    are tested on the pure Schedule with invented times: tests/test_schedule.py.)"""
    ch = channel_name()
    cfg = make_config(ch)
    g = cfg.geometry.geometry
    home = Pose(g.home_position, g.home_quaternion)
    sensors = Sensors(g, ch)
    try:
        with DaemonThread(cfg, solve=home_solver(home)) as dt:
            time.sleep(0.05)  # the loop runs on its own grid before any sensor starts
            assert dt.daemon.phase_acquisitions == 0
            sensors.start()
            dt.wait_for(lambda t: sum(x.fresh for x in t) > 100)
            a0 = dt.daemon.phase_acquisitions
            assert a0 >= 1  # 1, or more when a loaded machine stalled the sensor thread > 10 slots
            sensors.pause()
            dt.wait_for(lambda t: t[-1].status == "stale")
            time.sleep(0.2)  # 100 slots without a set (RELOCK_SLOTS is 10)
            n = sum(x.fresh for x in dt.snapshot())
            sensors.resume()
            dt.wait_for(lambda t: sum(x.fresh for x in t) > n + 5)
            assert dt.daemon.phase_acquisitions >= a0 + 1
    finally:
        sensors.stop()


# ----------------------------------------------------------------------------- stalls and backlogs (D1, D2)


def _age_at_tick(out: Any, offset: float) -> float:
    """Age of the tick's set at the tick's start from its bus timestamp (wall clock) and the
    tick's monotonic start, converted here, independently of the daemon."""
    return out.now - (out.newest_rx - offset)


def test_a_stalled_loop_never_publishes_a_stale_set_as_valid_and_catches_up() -> None:
    """The loop thread blocked for 1 s while the sensors keep sending (as SIGSTOP/SIGCONT of the
    daemon): no valid pose from a set older than max_sample_age, then a valid fresh pose again
    within a few ticks, and the diagnostics say how much was skipped."""
    ch = channel_name()
    cfg = make_config(ch)
    g = cfg.geometry.geometry
    home = Pose(g.home_position, g.home_quaternion)
    max_age = cfg.loop.max_age
    offset = time.time() - time.monotonic()
    sensors = Sensors(g, ch)
    sensors.start()
    stalled: list[int] = []

    def stall(out: Any) -> None:
        if not stalled:
            stalled.append(len(dt.snapshot()))
            time.sleep(1.0)

    try:
        with DaemonThread(cfg, solve=home_solver(home)) as dt:
            dt.wait_for(lambda t: sum(x.valid for x in t) > 100, timeout=60)
            dt.hook = stall
            ticks = dt.wait_for(lambda t: bool(stalled) and len(t) > stalled[0] + 50 and sum(x.valid for x in t[stalled[0]:]) > 5, timeout=60)
            diag = dt.daemon.diagnostics()
    finally:
        sensors.stop()
    valid_ages = [_age_at_tick(x, offset) for x in ticks if x.valid]
    assert max(valid_ages) <= max_age + 2e-4, max(valid_ages)
    i = stalled[0]  # the tick that stalled is ticks[i - 1]
    # back to valid poses right after the backlog is read (a handful of ticks here; that the
    # first tick with fresh data publishes it is tested without threads below); wide margin:
    # a loaded machine also starves the sensor thread
    first_valid = next(n for n, x in enumerate(ticks[i:]) if x.valid and x.fresh)
    assert first_valid <= 50, [x.status for x in ticks[i : i + 60]]
    cu = diag["catch_up"]
    assert cu["frames_skipped"] >= 1000  # ~2500 frames arrived during the stall
    assert cu["gaps"] >= 1 and cu["last_gap_s"] is not None and cu["max_gap_s"] >= 0.9
    assert cu["max_backlog_s"] >= 0.9
    assert diag["skipped_slots"] >= 400


def test_a_backlog_at_start_is_read_in_one_go_and_the_newest_set_published() -> None:
    """2 s of old frames queued before the loop starts (the daemon came back to a full socket),
    live sensors after them: the old frames are recorded but not decoded, and the first ticks
    publish a valid pose from the live data."""
    from hexapose.dbc.codec import Codec
    from daemon_support import sensor_values

    ch = channel_name()
    cfg = make_config(ch)
    g = cfg.geometry.geometry
    home = Pose(g.home_position, g.home_quaternion)
    codec = Codec.from_dbc()
    values = sensor_values(g, home)
    T = cfg.loop.period
    offset = time.time() - time.monotonic()

    def factory() -> Any:
        bus = can.Bus(interface="virtual", channel=ch)
        t0 = time.time() - 2.0
        for k in range(int(2.0 / T)):
            for m in codec.encode_inputs(k % 256, values):
                m.timestamp = t0 + k * T
                bus.queue.put(m)
        return bus

    sensors = Sensors(g, ch)
    sensors.start()
    try:
        with DaemonThread(cfg, solve=home_solver(home), bus_factory=factory) as dt:
            ticks = dt.wait_for(lambda t: sum(x.valid for x in t) > 5, timeout=60)
            diag = dt.daemon.diagnostics()
    finally:
        sensors.stop()
    assert all(_age_at_tick(x, offset) <= cfg.loop.max_age + 2e-4 for x in ticks if x.valid)
    first_valid = next(n for n, x in enumerate(ticks) if x.valid)
    assert first_valid <= 50, [x.status for x in ticks[:60]]
    assert diag["catch_up"]["frames_skipped"] >= 4000  # 5000 queued, the newest 50 ms decoded
    assert diag["frames"]["received"] >= 5000


def test_frames_too_old_for_a_fresh_set_are_counted_not_decoded() -> None:
    """The receive path with invented frames: one call sees a batch of frames received 1 s
    ago and a fresh set; only the fresh one is decoded, the old ones are counted."""
    from hexapose.dbc.codec import Codec
    from hexapose.daemon.run import Daemon
    from daemon_support import sensor_values

    cfg = make_config(channel_name())
    g = cfg.geometry.geometry
    codec = Codec.from_dbc()
    d = Daemon(cfg, bus_factory=lambda: None, recorder=None)  # type: ignore[arg-type,return-value]
    decoded: list[Any] = []
    real = d.codec.decode
    d.codec.decode = lambda m: decoded.append(m) or real(m)  # type: ignore[method-assign]
    values = sensor_values(g, Pose(g.home_position, g.home_quaternion))
    old = codec.encode_inputs(1, values) + codec.encode_inputs(2, values)
    new = codec.encode_inputs(3, values)
    now, mono0 = time.time(), time.monotonic()
    for m in old:
        m.timestamp = now - 1.0
    for m in new:
        m.timestamp = now - 0.0005
    assert d._on_frames(old + new, time.monotonic()) is True
    assert decoded == new
    assert d.frames_skipped == len(old) and d.frames_received == len(old) + len(new)
    assert d.state.assembler.latest is not None and d.state.assembler.latest.sample == 3
    assert not d.codec.events  # the skipped frames do not read as counter jumps of the sensors
    assert d.last_backlog >= 0.99
    # the first tick after that read publishes the fresh set
    from hexapose.daemon.loop import step

    d.state.solve = home_solver(Pose(g.home_position, g.home_quaternion))
    d.state.rx_offset = now - mono0
    _, out = step(d.state, (), mono0 + 0.001)  # the tick 1.5 ms after the set was received
    assert out.valid and out.fresh and out.sample == 3


def test_a_backlog_is_read_in_bounded_passes_and_the_next_tick_is_fresh() -> None:
    """A queue of 2 s of frames (5000) then a fresh set, read through the daemon's drain with
    invented receive times: one unbounded pass reads all of it; the tick after it is valid."""
    from hexapose.dbc.codec import Codec
    from hexapose.daemon.loop import step
    from hexapose.daemon.run import Daemon
    from daemon_support import sensor_values

    # max_sample_age 100 ms: frames older than 5 max ages (0.5 s) are not decoded, and a
    # preempted read pass on a loaded machine does not push the newest set past that
    cfg = make_config(channel_name(), loop={"max_sample_age_ms": 100.0})
    g = cfg.geometry.geometry
    codec = Codec.from_dbc()
    home = Pose(g.home_position, g.home_quaternion)
    values = sensor_values(g, home)
    T = cfg.loop.period
    queue_: list[Any] = []
    for k in range(1001):
        queue_ += codec.encode_inputs(k % 256, values)

    class ListIO:
        kind = "test"

        def queued(self, out: list[Any], limit: int) -> bool:
            out.extend(queue_[:limit])
            del queue_[:limit]
            return not queue_

    d = Daemon(cfg, bus_factory=lambda: None, recorder=None, solve=home_solver(home))  # type: ignore[arg-type,return-value]
    now, mono0 = time.time(), time.monotonic()  # receive times invented after the (slow) set-up
    for i, m in enumerate(queue_):
        m.timestamp = now - 2.0 + (i // 5) * T
    d.bus = object()  # type: ignore[assignment]
    d._io = ListIO()  # type: ignore[assignment]
    d._drain(t_limit=time.monotonic() + 3600.0)
    assert not queue_ and not d._backlog
    assert d.frames_received == 5005 and d.frames_skipped >= 3500
    # the tick 1 ms after the newest set was received (invented: the drain's own time on a
    # loaded machine is not what is tested here)
    d.state.rx_offset = now - mono0
    _, out = step(d.state, (), mono0 + 0.001)
    assert out.valid and out.fresh and out.sample == 1000 % 256
    # a pass that runs out of time stops with the rest queued, and says so
    queue_ += codec.encode_inputs(7, values, timestamp=time.time()) * 100
    d._drain(t_limit=time.monotonic() - 1.0)
    assert queue_ and d._backlog and d.drain_cut == 1


def test_duration_bounds_a_run_while_the_bus_cannot_be_opened() -> None:
    from hexapose.daemon.run import Daemon

    cfg = make_config(channel_name(), bus={"reopen_min_s": 0.5, "reopen_max_s": 5.0})

    def refuse() -> Any:
        raise can.CanInitializationError("No such device")

    d = Daemon(cfg, bus_factory=refuse, recorder=None)
    t0 = time.monotonic()
    assert d.run(duration=1.0, install_signals=False) == 0
    took = time.monotonic() - t0
    assert 0.9 <= took < 4.0, took  # a 5 s retry wait would overshoot
    assert d.stop_reason == "duration" and d.bus_opens == 0


def test_run_puts_the_threads_scheduling_back() -> None:
    """loop.sched_priority applies to the loop thread while it runs; an in-process user (demo,
    benchmark, tests) gets its thread back as it was, so its later threads and child
    processes do not inherit SCHED_FIFO."""
    import os

    from hexapose.daemon.run import Daemon

    before = os.sched_getscheduler(0), os.sched_getparam(0).sched_priority, os.sched_getaffinity(0)
    cfg = make_config(channel_name(), loop={"sched_priority": 10, "cpu_affinity": [0]})
    seen: list[tuple[int, int, set[int]]] = []

    def tick(out: Any, t: float) -> None:
        if not seen:
            seen.append((os.sched_getscheduler(0), os.sched_getparam(0).sched_priority, os.sched_getaffinity(0)))

    d = Daemon(cfg, bus_factory=lambda: can.Bus(interface="virtual", channel=cfg.bus.channel), recorder=None, on_tick=tick)
    try:
        d.run(duration=0.2, install_signals=False)
    except Exception as exc:
        from hexapose.solvers.errors import HexaposeError

        if isinstance(exc, HexaposeError) and "SCHED_FIFO" in str(exc):
            pytest.skip(f"this process may not use SCHED_FIFO: {exc}")
        raise
    assert seen and seen[0][0] == os.SCHED_FIFO and seen[0][1] == 10 and seen[0][2] == {0}
    assert (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority, os.sched_getaffinity(0)) == before


def test_a_ticks_frames_go_out_in_one_batch_and_a_failed_frame_is_counted_alone() -> None:
    """_send_frames hands the tick's frames to FrameIO.send_prepared (one sendmmsg on SocketCAN); a frame
    that fails is counted and left out of what is recorded as sent, the frames after it still
    go out; a fatal errno (the interface went away) stops the tick's sends and fails the bus."""
    import errno

    from hexapose.daemon.bus import FrameIO
    from hexapose.daemon.run import Daemon

    class Bus:
        def __init__(self, fail: dict[int, int]) -> None:
            self.fail = fail
            self.sent: list[int] = []

        def send(self, msg: can.Message) -> None:
            code = self.fail.get(msg.arbitration_id)
            if code is not None:
                raise can.CanOperationError("send failed", code)
            self.sent.append(msg.arbitration_id)

    msgs = tuple(can.Message(arbitration_id=i, data=b"", is_extended_id=False) for i in (0x200, 0x201, 0x202, 0x203))
    d = Daemon(make_config(channel_name()), bus_factory=lambda: None, recorder=None)  # type: ignore[arg-type,return-value]
    bus = Bus({0x201: errno.ENOBUFS})
    d.bus, d._io = bus, FrameIO(bus)  # type: ignore[assignment,arg-type]
    d._send_frames(msgs)
    assert bus.sent == [0x200, 0x202, 0x203] and d.send_errors == 1 and d.frames_sent == 3

    failed: list[Exception] = []
    d._bus_failed = lambda exc, now: failed.append(exc)  # type: ignore[method-assign]
    bus = Bus({0x201: errno.ENODEV})
    d.bus, d._io = bus, FrameIO(bus)  # type: ignore[assignment,arg-type]
    d._send_frames(msgs)
    assert bus.sent == [0x200] and d.send_errors == 2 and d.frames_sent == 4 and len(failed) == 1
