"""`hexapose demo`: the simulator and the daemon together, no CAN hardware needed.

The simulator (``hexapose.daemon.sim``) runs on its own thread and sends the
sensor frames of a moving platform on python-can's in-process ``virtual``
interface (or on a real SocketCAN channel: ``--interface socketcan --channel
vcan0``); the daemon runs in the main thread exactly as ``hexapose run`` does
(same loop, same codec, solver, recorder); a consumer thread decodes the pose
frames the daemon publishes and compares them with the simulator's ground
truth.  A live status line, then a summary: rate achieved, deadline misses,
latency p50/p99, pose error (p50/p99/max, um and urad), the log file.
"""

from __future__ import annotations

import argparse
import collections
import json
import math
import os
import sys
import threading
import time
from pathlib import Path
from typing import Any

import can
import numpy as np

from hexapose.solvers import Geometry
from hexapose.solvers.errors import HexaposeError

from .args import non_negative_float, positive_float


def add_subparser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("demo", help="simulator + daemon on a virtual CAN bus: live status, then accuracy/latency summary")
    p.add_argument("--duration", type=positive_float, default=10.0, metavar="S", help="seconds of motion (default 10)")
    p.add_argument("--rate", type=positive_float, default=500.0, metavar="HZ", help="sensor and loop rate (default 500)")
    p.add_argument("--interface", default="virtual", help="python-can interface (default virtual; or socketcan)")
    p.add_argument("--channel", default=None, help="channel (default: a private virtual channel; vcan0 for socketcan)")
    p.add_argument("--fd", action="store_true", help="CAN FD profile (hexapose_fd.dbc)")
    p.add_argument("--geometry", default="general-6-6", metavar="NAME|FILE", help="shipped example name or geometry TOML (default general-6-6)")
    p.add_argument("--trajectory", default="sine", metavar="KIND", help="simulated motion: sine, random, static or csv:FILE (default sine)")
    p.add_argument("--machine", default=None, metavar="NAME|FILE", help="geometry of the simulated machine, when it is not the daemon's --geometry (e.g. general-6-6-as-built)")
    p.add_argument("--socket", default=None, metavar="PATH", help="serve the daemon's status socket at PATH (for hexapose status --socket PATH)")
    p.add_argument("--amplitude", type=non_negative_float, default=0.5, metavar="SCALE", help="fraction of the workspace half-widths (default 0.5)")
    p.add_argument("--method", default="auto", help="solver method (default auto)")
    p.add_argument("--fault", action="append", default=[], metavar="KEY=VALUE", help="simulator fault, as `hexapose sim --fault` (repeatable)")
    p.add_argument("--logs", type=Path, default=None, metavar="DIR", help="recording directory (default ./logs)")
    p.add_argument("--no-record", action="store_true", help="run without the MCAP recorder")
    p.add_argument("--quiet", action="store_true", help="no live status line")
    p.set_defaults(func=_do_demo)


# ----------------------------------------------------------------------------- the demo as a library


class PoseChecker(threading.Thread):
    """Consumer side: decode the daemon's pose frames from the bus and compare with the truth.

    truth: the simulated poses by sample counter (:class:`Truth`), filled by the simulator
    thread.  A pose is compared with the newest sample of its counter generated before the
    pose frame was sent (its bus timestamp), so a consumer that lags behind the bus by more
    than one counter period still compares the right instants.
    """

    def __init__(self, bus: can.BusABC | None, codec: Any, truth: "Truth"):
        super().__init__(daemon=True, name="hexapose-demo-consumer")
        from hexapose.dbc.codec import PoseAssembler

        self.bus = bus
        self.assembler = PoseAssembler(codec)
        self.truth = truth
        self.pos_err: list[float] = []
        self.rot_err: list[float] = []
        self.reports = 0
        self.valid = 0
        self.invalid_status: dict[str, int] = {}
        self.worst: dict[str, int] = {}
        self.unmatched = 0
        self.halt = threading.Event()

    def run(self) -> None:
        bus = self.bus
        assert bus is not None  # started only with a consumer bus
        while not self.halt.is_set():
            try:
                msg = bus.recv(0.05)
            except (can.CanError, OSError):
                time.sleep(0.05)
                continue
            if msg is None:
                continue
            r = self.assembler.feed(msg)
            if r is None:
                continue
            self.reports += 1
            if not r.valid or r.position is None or r.quaternion is None:
                self.invalid_status[r.status] = self.invalid_status.get(r.status, 0) + 1
                if r.worst:
                    self.worst[r.worst] = self.worst.get(r.worst, 0) + 1
                continue
            self.valid += 1
            t = self.truth.at(r.input_sample, msg.timestamp)
            if t is None:
                self.unmatched += 1
                continue
            p, q = t
            # plain floats, no numpy: this thread shares the interpreter lock with the daemon's loop
            x, y, z = r.position
            self.pos_err.append(math.sqrt((x - p[0]) ** 2 + (y - p[1]) ** 2 + (z - p[2]) ** 2))
            self.rot_err.append(_quat_angle(r.quaternion, q))


TRUTH_DEPTH = 4
"""Samples of one counter value the demo keeps (the consumer may lag by that many counter periods)."""
TRUTH_KEEP = 4096
"""Newest samples the demo keeps the truth of (4 s at 1 kHz; the consumer lags by milliseconds)."""


class Truth:
    """The simulated poses by the sample counter's low `bits` (what a pose frame's InputSample
    carries: 8 bits classic, 16 FD): each key's last :data:`TRUTH_DEPTH` (wall time generated,
    position, quaternion).

    Only the newest `keep` samples are kept: with 16 bits the table would otherwise grow to
    65536 entries, each a container the garbage collector walks on the daemon's loop thread
    (at 1 kHz its generation-1 passes, inside ticks, took over 1 ms with them)."""

    def __init__(self, bits: int, keep: int = TRUTH_KEEP):
        self.mask = (1 << bits) - 1
        self._drop_lag = keep if self.mask + 1 > keep else None  # else the keys wrap first
        self._by_key: dict[int, collections.deque[tuple[float, tuple[float, ...], tuple[float, ...]]]] = {}

    def __len__(self) -> int:
        return len(self._by_key)

    def remember(self, counter: int, generated: float, position: Any, quaternion: Any) -> None:
        """Sample `counter`, generated at wall time `generated` (s): position (m), quaternion (w, x, y, z)."""
        key = counter & self.mask
        h = self._by_key.get(key)
        if h is None:
            h = self._by_key[key] = collections.deque(maxlen=TRUTH_DEPTH)
        h.append((generated, tuple(float(v) for v in position), tuple(float(v) for v in quaternion)))
        if self._drop_lag is not None:
            self._by_key.pop((counter - self._drop_lag) & self.mask, None)

    def at(self, key: int, sent: float) -> tuple[Any, Any] | None:
        """(position, quaternion) of the newest sample of `key` generated at or before `sent`."""
        best = None
        for gen, p, q in self._by_key.get(key) or ():
            if gen <= sent and (best is None or gen > best[0]):
                best = (gen, p, q)
        return None if best is None else (best[1], best[2])


def _quat_angle(a: Any, b: Any) -> float:
    """Rotation angle (rad) between two quaternions (w, x, y, z); `b` unit, `a` normalised here."""
    na = math.sqrt(sum(float(v) * float(v) for v in a))
    d = abs(sum(float(u) * float(v) for u, v in zip(a, b))) / na
    # 2 asin(|a x b|-ish): numerically better than 2 acos(d) for small angles
    return float(2.0 * math.atan2(math.sqrt(max(0.0, 1.0 - min(1.0, d * d))), d))


def send_only(bus: can.BusABC) -> None:
    """On python-can's ``virtual`` interface, stop delivering frames to `bus` (it only sends).

    Every virtual bus instance gets a deep copy of every frame sent on its channel;
    a sender that never reads (the simulator) would grow its queue without bound
    and cost the other senders a copy per frame.  No-op on other interfaces.
    """
    from can.interfaces import virtual

    if isinstance(bus, virtual.VirtualBus):
        with virtual.channels_lock:
            if bus.queue in bus.channel:
                bus.channel.remove(bus.queue)
            bus.channel_id_detached = True  # type: ignore[attr-defined]


def shutdown_bus(bus: can.BusABC) -> None:
    """Shut down a bus, re-attaching a :func:`send_only` virtual bus first (python-can removes its queue)."""
    from can.interfaces import virtual

    if isinstance(bus, virtual.VirtualBus) and getattr(bus, "channel_id_detached", False):
        with virtual.channels_lock:
            if virtual.channels.get(bus.channel_id) is not bus.channel:
                virtual.channels[bus.channel_id] = bus.channel  # the others left: python-can dropped the channel
            if bus.queue not in bus.channel:
                bus.channel.append(bus.queue)
    bus.shutdown()


def _pct(v: list[float], scale: float) -> dict[str, float | None]:
    if not v:
        return {"p50": None, "p99": None, "max": None, "n": 0}
    a = np.asarray(v) * scale
    p50, p99 = np.percentile(a, [50, 99])
    return {"p50": float(p50), "p99": float(p99), "max": float(a.max()), "n": int(a.size)}


def run_demo(
    *,
    duration: float = 10.0,
    rate: float = 500.0,
    interface: str = "virtual",
    channel: str | None = None,
    fd: bool = False,
    geometry: str = "general-6-6",
    trajectory: str = "sine",
    amplitude: float = 0.5,
    method: str = "auto",
    faults: list[str] | None = None,
    record: bool = True,
    logs: Path | None = None,
    live: Any = None,
    config_overrides: dict[str, dict[str, Any]] | None = None,
    consumer: bool = True,
    machine: str | None = None,
    socket: str | None = None,
    daemon_options: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Run simulator + daemon for `duration` s; return the summary dict (see :func:`format_summary`).

    live: optional callable(str) given the status line about twice a second.
    consumer: decode the published frames and compare with the truth (off for benchmarks:
        the consumer is not part of the daemon's load).
    machine: geometry (example name or file) of the simulated machine; default `geometry`.
    socket: path of the daemon's status socket (default: none served).
    daemon_options: extra keyword arguments of :class:`~hexapose.daemon.run.Daemon` (the
        benchmark's ``profile=True``).
    """
    from hexapose.dbc.codec import Codec
    from hexapose.daemon.config import config_from_dict
    from hexapose.daemon.run import Daemon
    from hexapose.daemon.sim import Faults, Simulator, make_trajectory

    if interface == "virtual" and channel is None:
        channel = f"hexapose-demo-{os.getpid()}"
    if interface == "socketcan" and channel is None:
        channel = "vcan0"
    gpath = Path(geometry)
    gtable = {"file": str(gpath.resolve())} if gpath.suffix == ".toml" or gpath.exists() else {"example": geometry}
    notes: list[str] = []
    rec_on = record
    if record:
        try:
            import hexapose.replay.recorder  # noqa: F401
        except ImportError:
            rec_on = False
            notes.append("recording off: hexapose.replay.recorder is not installed")
    data: dict[str, Any] = {
        "bus": {"interface": interface, "channel": channel, "fd": fd},
        "geometry": gtable,
        "solver": {"method": method},
        "loop": {"rate_hz": rate},
        "recording": {"enabled": rec_on, "directory": str(logs or Path("logs"))},
        "status": {"enabled": socket is not None, **({"socket": socket} if socket else {})},
    }
    for sec, vals in (config_overrides or {}).items():
        data.setdefault(sec, {}).update(vals)
    config = config_from_dict(data, source="<demo>", base_dir=Path.cwd())
    g: Geometry = config.geometry.geometry
    if machine is not None:  # the machine as built, the daemon with its drawing
        from hexapose.daemon.cli.calibrate import load_nominal

        g = load_nominal(machine)

    from hexapose.daemon.bus import open_bus

    sim_bus = open_bus(interface=interface, channel=channel, fd=fd)
    send_only(sim_bus)
    consumer_bus = open_bus(interface=interface, channel=channel, fd=fd, can_filters=None) if consumer else None
    sim = Simulator(
        g,
        Codec.from_dbc(config.bus.dbc, fd=fd),
        sim_bus,
        make_trajectory(trajectory, g, scale=amplitude),
        rate_hz=rate,
        faults=Faults.parse(faults or []),
    )
    generate = sim.generate_sample
    out_codec = Codec.from_dbc(config.bus.dbc, fd=fd)
    # the checker looks the truth up by the pose's InputSample: key it by the same bits (8 classic, 16 FD)
    truth = Truth(out_codec.status_message.field("InputSample").length)

    def generate_and_remember(k: int) -> Any:
        s = generate(k)
        truth.remember(s.counter, time.time(), s.position, s.quaternion)
        return s

    if consumer:  # only the consumer reads the truth
        sim.generate_sample = generate_and_remember  # type: ignore[method-assign]
    checker = PoseChecker(consumer_bus, out_codec, truth)
    latencies: list[float] = []

    def on_tick(out: Any, t_send: float) -> None:
        if out.fresh and out.newest_rx == out.newest_rx:  # the whole run's latencies (the daemon keeps a window)
            latencies.append(t_send - out.newest_rx)

    daemon = Daemon(config, on_tick=on_tick, **(daemon_options or {}))
    stop_live = threading.Event()

    def live_loop() -> None:
        while not stop_live.wait(0.5):
            if live is not None and daemon.ready.is_set():
                err = f"; error p50 {np.median(checker.pos_err[-500:]) * 1e6:.2f} um" if checker.pos_err else ""
                live(daemon.one_line() + err)

    printer = threading.Thread(target=live_loop, daemon=True, name="hexapose-demo-live")
    sim_cpu: dict[str, float] = {}
    sim_thread_body = sim.run

    def sim_run(duration: float | None = None, samples: int | None = None) -> Any:
        c0 = time.thread_time()
        try:
            return sim_thread_body(duration, samples)
        finally:
            sim_cpu["s"] = time.thread_time() - c0

    sim.run = sim_run  # type: ignore[method-assign]
    sim.prepare(duration=duration)  # no numpy chunks computed while the daemon runs
    try:
        if consumer:
            checker.start()
        printer.start()
        def drive() -> None:
            # the simulator starts once the daemon is ready; the daemon stops right after the
            # simulator's last sample has been solved (or early on Ctrl-C, which stops both)
            if not daemon.ready.wait(30):
                return
            sim.start(duration=duration)
            sim.join()
            time.sleep(3 * config.loop.period)
            daemon.request_stop("demo finished")

        driver = threading.Thread(target=drive, daemon=True, name="hexapose-demo-driver")
        driver.start()
        cpu0 = time.process_time()
        wall0 = time.monotonic()
        daemon.run(duration=duration + 30.0)
        wall = time.monotonic() - wall0
        cpu = time.process_time() - cpu0
        stats = sim.stop()
    finally:
        stop_live.set()
        checker.halt.set()
        if consumer:
            checker.join(2)
        if sim.running:
            sim.stop()
        shutdown_bus(sim_bus)
        if consumer_bus is not None:
            consumer_bus.shutdown()
    d = daemon.diagnostics()
    # the recorder's child process (recording.process) is part of the daemon's CPU
    rec_cpu = float(getattr(daemon.recorder, "child_cpu_s", 0.0) or 0.0)
    daemon_cpu = cpu - sim_cpu.get("s", 0.0) + rec_cpu  # every daemon thread plus the recorder's child, no simulator
    if os.environ.get("HEXAPOSE_DEMO_DEBUG"):
        print(json.dumps(d["recent_misses"], indent=0))
    rec = daemon.recorder.state() if daemon.recorder is not None else {"state": "off"}
    files = daemon.recorder.files if daemon.recorder is not None else []
    return {
        "transport": f"{interface}:{channel}{' (FD)' if fd else ''}",
        "rate_hz": rate,
        "duration_s": wall,
        "ticks": d["ticks"],
        "rate_achieved_hz": (daemon.state.diag.ticks - daemon.extra_ticks) / daemon.loop_wall if daemon.loop_wall else 0.0,
        "extra_ticks": daemon.extra_ticks,
        "deadline_misses": d["deadline_misses"],
        "deadline_misses_by_cause": d["deadline_misses_by_cause"],
        "wake_ms": d["wake_ms"],
        "skipped_slots": d["skipped_slots"],
        "status_counts": d["status_counts"],
        "latency_ms": {**_pct(latencies, 1e3), "window": d["latency_ms"]},
        "solve_time_ms": d["solve_time_ms"],
        "tick_cpu_ms": d["tick_cpu_ms"],
        "loop_cpu_percent": 100.0 * daemon.loop_cpu / daemon.loop_wall if daemon.loop_wall else 0.0,
        "process_cpu_percent": 100.0 * cpu / wall if wall else 0.0,
        "daemon_cpu_percent": 100.0 * daemon_cpu / wall if wall else 0.0,
        "daemon_cpu_s": daemon_cpu,
        "process_cpu_s": cpu,
        "recorder_process_cpu_s": rec_cpu,
        "sim_cpu_s": sim_cpu.get("s", math.nan),
        "sim": stats.to_dict(),
        "frames": d["frames"],
        "pose_reports": checker.reports,
        "valid_reports": checker.valid,
        "invalid_reports": checker.invalid_status,
        "worst": checker.worst,
        "unmatched": checker.unmatched,
        "position_error_um": _pct(checker.pos_err, 1e6),
        "rotation_error_urad": _pct(checker.rot_err, 1e6),
        "recorder": rec,
        "log_files": files,
        "geometry": config.geometry.geometry.name + (f" (simulated machine: {g.name})" if machine is not None else ""),
        "method": method,
        "notes": notes,
        "diagnostics": d,
    }


def format_summary(s: dict[str, Any]) -> str:
    def f(x: Any, fmt: str = ".3f") -> str:
        return "-" if x is None else format(x, fmt)

    lat = s["latency_ms"]
    pe, re_ = s["position_error_um"], s["rotation_error_urad"]
    lines = [
        f"hexapose demo: {s['duration_s']:.1f} s on {s['transport']}, geometry {s['geometry']}, method {s['method']}",
        f"  loop        {s['ticks']} ticks, {s['rate_achieved_hz']:.1f} Hz achieved (target {s['rate_hz']:g}), "
        f"{s['deadline_misses']} deadline misses, {s['skipped_slots']} skipped slots, {s['extra_ticks']} extra (late sensor sets)",
        "  statuses    " + ", ".join(f"{k} {v}" for k, v in sorted(s["status_counts"].items())),
        f"  latency     p50 {f(lat['p50'])} ms, p99 {f(lat['p99'])} ms, max {f(lat['max'])} ms "
        "(newest input frame received -> pose frames sent)",
        f"  solve time  p50 {f(s['solve_time_ms']['p50'])} ms, p99 {f(s['solve_time_ms']['p99'])} ms; "
        f"loop thread CPU {s['loop_cpu_percent']:.1f} % of one core",
        f"  pose error  position p50 {f(pe['p50'], '.2f')} / p99 {f(pe['p99'], '.2f')} / max {f(pe['max'], '.2f')} um; "
        f"rotation p50 {f(re_['p50'], '.2f')} / p99 {f(re_['p99'], '.2f')} / max {f(re_['max'], '.2f')} urad "
        f"({pe['n']} published poses vs ground truth)",
        f"  frames      {s['frames']['received']} received, {s['frames']['rejected']} rejected, {s['frames']['sent']} sent; "
        f"simulator {s['sim']['samples']} samples",
    ]
    if s["invalid_reports"]:
        lines.append("  invalid     " + ", ".join(f"{k} {v}" for k, v in sorted(s["invalid_reports"].items()))
                     + ("; worst measurement: " + ", ".join(f"{k} {v}" for k, v in sorted(s["worst"].items())) if s["worst"] else ""))
    r = s["recorder"]
    if r.get("state") == "off":
        lines.append("  recording   off")
    else:
        files = s["log_files"]
        lines.append(f"  recording   {r.get('state')}: {', '.join(files) or '-'} ({r.get('written', 0)} records, {r.get('dropped', 0)} dropped)")
        if r.get("error"):
            lines.append(f"  recording   error: {r['error']}")
    for n in s["notes"]:
        lines.append(f"  note        {n}")
    return "\n".join(lines)


def _do_demo(args: argparse.Namespace) -> int:
    if args.duration <= 0:
        raise HexaposeError("--duration must be > 0")
    tty = sys.stdout.isatty()

    def live(line: str) -> None:
        if args.quiet:
            return
        if tty:
            sys.stdout.write("\r\x1b[2K" + line[: os.get_terminal_size().columns - 1])
        else:
            sys.stdout.write(line + "\n")
        sys.stdout.flush()

    print(f"hexapose demo: simulator + daemon on {args.interface}, {args.rate:g} Hz, {args.duration:g} s (Ctrl-C stops early)")
    summary = run_demo(
        duration=args.duration,
        rate=args.rate,
        interface=args.interface,
        channel=args.channel,
        fd=args.fd,
        geometry=args.geometry,
        trajectory=args.trajectory,
        amplitude=args.amplitude,
        method=args.method,
        faults=args.fault,
        record=not args.no_record,
        logs=args.logs,
        live=live,
        machine=args.machine,
        socket=args.socket,
    )
    if tty and not args.quiet:
        sys.stdout.write("\n")
    print(format_summary(summary))
    return 0
