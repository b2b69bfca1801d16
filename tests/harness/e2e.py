"""The daemon checked end to end from outside, on a real SocketCAN interface.

Every actor is its own process on the same interface (vcan0, usually inside
User-Mode Linux through ``tests/harness/run_vcan.py``):

- the feeder: ``hexapose sim -i socketcan -c vcan0 --truth FILE [--fault ...]``;
- the daemon: ``hexapose run --config FILE`` (status socket on, live view off);
- the capture: ``candump -L`` (can-utils), whose timestamps are the kernel's
  receive times of every frame, input and output alike.

Nothing here uses the project's codec to judge the daemon: the capture is parsed
by hand, checked with an independent CRC-8/SAE-J1850 and decoded with cantools
from the shipped DBC; poses are compared with the feeder's truth file.  The
project's code only runs in the feeder and the daemon processes.

Used by ``tests/test_e2e_vcan.py`` (scenarios) and ``tests/test_vcan_rate.py`` (the
issue-14 figures: valid share and CPU per frame against candump's).
"""

from __future__ import annotations

import json
import math
import mmap
import os
import re
import shutil
import signal
import struct
import subprocess
import sys
import tempfile
import time
from bisect import bisect_right
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Sequence

import cantools

import hexapose.dbc

DBC_PATH = Path(hexapose.dbc.__file__).resolve().parent / "hexapose.dbc"
"""The shipped classic-CAN DBC (what an outside consumer is given)."""

HEXAPOSE = [str(Path(sys.executable).with_name("hexapose"))] if Path(sys.executable).with_name("hexapose").exists() else [sys.executable, "-m", "hexapose.daemon"]
"""The ``hexapose`` command of this interpreter's environment."""

CLK_TCK = os.sysconf("SC_CLK_TCK")


# ----------------------------------------------------------------------------- the DBC, independently


def load_dbc(path: Path = DBC_PATH) -> Any:
    return cantools.database.load_file(str(path))


def crc8_j1850(data: bytes) -> int:
    """CRC-8/SAE-J1850 as the DBC's comment defines it (poly 0x1D, init 0xFF, xorout 0xFF, not
    reflected); written here again, bit by bit, so the check does not lean on the project's table."""
    crc = 0xFF
    for b in data:
        crc ^= b
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1D) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc ^ 0xFF


def frame_ok(fid: int, data: bytes, length: int) -> bool:
    """Right length and right CRC byte (computed over id>>8, id&0xFF, bytes 1..DLC-1)."""
    return len(data) == length and length > 0 and crc8_j1850(bytes((fid >> 8, fid & 0xFF)) + data[1:]) == data[0]


@dataclass(frozen=True)
class Layout:
    """The parts of the DBC the check needs: input and output identifiers, lengths."""

    db: Any
    inputs: dict[int, str]  # frame id -> message name (sent by the sensor nodes)
    outputs: dict[int, str]  # pose and status frames (sent by HEXAPOSE, one set per tick)
    length: dict[int, int]
    status_id: int
    heartbeat_id: int

    @classmethod
    def from_dbc(cls, path: Path = DBC_PATH) -> "Layout":
        db = load_dbc(path)
        inputs, outputs, length = {}, {}, {}
        status_id = heartbeat_id = -1
        for m in db.messages:
            length[m.frame_id] = m.length
            if "HEXAPOSE" in m.senders:
                if m.name in ("HXP_HEARTBEAT", "HXP_FD_HEARTBEAT"):
                    heartbeat_id = m.frame_id
                    continue
                outputs[m.frame_id] = m.name
                if m.name in ("HXP_STATUS", "HXP_FD_STATUS"):
                    status_id = m.frame_id
            else:
                inputs[m.frame_id] = m.name
        return cls(db, inputs, outputs, length, status_id, heartbeat_id)

    def required_inputs(self, sensors: Iterable[str]) -> set[int]:
        """The input frames that carry any of `sensors` (what one sample of the feeder sends)."""
        want = set(sensors)
        return {fid for fid, name in self.inputs.items() if want & {s.name for s in self.db.get_message_by_frame_id(fid).signals}}


# ----------------------------------------------------------------------------- the capture


@dataclass(frozen=True)
class Frame:
    ts: float  # kernel receive time (wall clock, s)
    fid: int
    data: bytes


_LINE = re.compile(r"^\((\d+\.\d+)\)\s+\S+\s+([0-9A-Fa-f]{3,8})#([0-9A-Fa-f]*)\s*$")


_DROP = re.compile(r"DROPCOUNT: dropped (\d+)")


def capture_drops(path: Path) -> int:
    """Frames the capture's own socket lost (``candump -d`` DROPCOUNT lines): a starved candump
    whose receive queue overflowed, not frames missing on the bus."""
    with open(path, encoding="ascii", errors="replace") as fh:
        return sum(int(m.group(1)) for m in map(_DROP.search, fh) if m)


_FD_LINE = re.compile(r"^\((\d+\.\d+)\)\s+\S+\s+([0-9A-Fa-f]{3,8})##[0-9A-Fa-f]([0-9A-Fa-f]*)\s*$")


def parse_candump(path: Path, fd: bool = False) -> list[Frame]:
    """``candump -L`` lines ``(1700000000.123456) vcan0 204#3996...``; remote lines skipped, and
    CAN FD lines (``ID##<flags><data>``) unless `fd`."""
    out = []
    with open(path, encoding="ascii", errors="replace") as fh:
        for line in fh:
            m = _LINE.match(line) or (_FD_LINE.match(line) if fd else None)
            if m is None:
                continue
            out.append(Frame(float(m.group(1)), int(m.group(2), 16), bytes.fromhex(m.group(3))))
    return out


@dataclass(frozen=True)
class Tick:
    """One published tick: the pose and status frames that carry the same tick Counter."""

    ts: float  # receive time of its status frame (the last one the daemon sends)
    first_ts: float  # receive time of its first frame
    counter: int
    valid: bool
    flagged: bool
    status: str
    method: str
    worst: str
    input_sample: int
    position: tuple[float, float, float] | None  # m, base frame; None: SNA or a frame missing
    quaternion: tuple[float, float, float, float] | None  # (w, x, y, z)
    complete: bool  # all pose frames and the status frame present


def _name(v: Any) -> str:
    """The value-table name of a decoded signal (cantools NamedSignalValue), else its number as text."""
    return str(getattr(v, "name", v))


def decode_ticks(frames: Sequence[Frame], lay: Layout) -> list[Tick]:
    """The daemon's ticks from a capture, in order (cantools decoding of the shipped DBC)."""
    ticks: list[Tick] = []
    group: list[Frame] = []

    def flush() -> None:
        if not group:
            return
        g = list(group)
        group.clear()
        sig: dict[str, Any] = {}
        for f in g:
            sig.update(lay.db.decode_message(f.fid, f.data, decode_choices=True))
        ids = {f.fid for f in g}
        complete = ids == set(lay.outputs)
        if lay.status_id not in ids:  # pose frames without their status frame: an incomplete tick
            ticks.append(Tick(g[-1].ts, g[0].ts, g[0].data[1], False, False, "(no status frame)", "", "", -1, None, None, False))
            return

        def num(name: str) -> float | None:
            v = sig.get(name)  # a NamedSignalValue ("SNA") is no number
            return float(v) if isinstance(v, (int, float)) else None
        pos = tuple(num(n) for n in ("PosX", "PosY", "PosZ"))
        quat = tuple(num(n) for n in ("QuatW", "QuatX", "QuatY", "QuatZ"))
        status_frame = next(f for f in g if f.fid == lay.status_id)
        ticks.append(Tick(
            ts=status_frame.ts, first_ts=g[0].ts, counter=g[0].data[1],
            valid=_name(sig["Valid"]) == "valid", flagged=_name(sig["Flagged"]) == "continuity", status=_name(sig["SolStatus"]),
            method=_name(sig["Method"]), worst=_name(sig["Worst"]), input_sample=int(sig["InputSample"]),
            position=pos if all(x is not None for x in pos) else None,  # type: ignore[arg-type]
            quaternion=quat if all(x is not None for x in quat) else None,  # type: ignore[arg-type]
            complete=complete))

    for f in frames:
        if f.fid not in lay.outputs or not frame_ok(f.fid, f.data, lay.length[f.fid]):
            continue  # a malformed frame on an output identifier is no tick of the daemon: see bad_outputs()
        if group and f.data[1] != group[0].data[1]:
            flush()
        group.append(f)
        if f.fid == lay.status_id:
            flush()
    flush()
    return ticks


@dataclass(frozen=True)
class InputSet:
    """A run of well-formed input frames that carry the same sample counter (one feeder sample)."""

    counter: int
    ids: frozenset[int]
    first_rx: float
    newest_rx: float


def input_sets(frames: Sequence[Frame], lay: Layout, counter_bytes: int = 1) -> list[InputSet]:
    """Well-formed input frames grouped into samples (consecutive frames with equal Counter;
    malformed frames -- wrong length or CRC -- are left out, as the daemon drops them).
    counter_bytes: the Counter's width after the CRC byte (1 on classic CAN, 2 on the FD
    profile, whose 16-bit Counter the status frame's InputSample echoes)."""
    out: list[InputSet] = []
    cur: list[Frame] = []

    def counter(f: Frame) -> int:
        return int.from_bytes(f.data[1 : 1 + counter_bytes], "little")

    def flush() -> None:
        if cur:
            out.append(InputSet(counter(cur[0]), frozenset(f.fid for f in cur), cur[0].ts, max(f.ts for f in cur)))
            cur.clear()

    for f in frames:
        if f.fid not in lay.inputs or not frame_ok(f.fid, f.data, lay.length[f.fid]):
            continue
        if cur and (counter(f) != counter(cur[0]) or f.fid in {g.fid for g in cur}):
            flush()
        cur.append(f)
    flush()
    return out


def bad_outputs(frames: Sequence[Frame], lay: Layout) -> int:
    """Frames with an output identifier (pose, status, heartbeat) and the wrong length or CRC.
    The daemon never sends one; a feeder's garbage burst may."""
    ids = {**lay.outputs, lay.heartbeat_id: "HXP_HEARTBEAT"}
    return sum(1 for f in frames if f.fid in ids and not frame_ok(f.fid, f.data, lay.length[f.fid]))


def malformed_inputs(frames: Sequence[Frame], lay: Layout) -> int:
    """Frames with an input identifier of the DBC but the wrong length or CRC (what the daemon must count and drop)."""
    return sum(1 for f in frames if f.fid in lay.inputs and not frame_ok(f.fid, f.data, lay.length[f.fid]))


# ----------------------------------------------------------------------------- truth


@dataclass
class Truth:
    """The feeder's truth file (JSON lines: sample, counter, t, mono, position, quaternion)."""

    counter: list[int]
    t: list[float]  # s since the feeder's start
    wall: list[float]  # sampling instants on the wall clock (mono + the wall-monotonic offset)
    position: list[tuple[float, float, float]]
    quaternion: list[tuple[float, float, float, float]]
    by_counter: dict[int, list[int]] = field(default_factory=dict)

    @classmethod
    def load(cls, path: Path, wall_minus_mono: float) -> "Truth":
        c, ts, w, p, q = [], [], [], [], []
        with open(path) as fh:
            for line in fh:
                if not line.strip():
                    continue
                r = json.loads(line)
                c.append(int(r["counter"]) % 256)
                ts.append(float(r["t"]))
                w.append(float(r["mono"]) + wall_minus_mono)
                p.append(tuple(r["position"]))
                q.append(tuple(r["quaternion"]))
        t = cls(c, ts, w, p, q)
        for i, k in enumerate(c):
            t.by_counter.setdefault(k, []).append(i)
        return t

    def sample_before(self, counter: int, wall: float) -> int | None:
        """Index of the last sample with bus counter `counter` sampled at or before `wall` (+ 1 ms)."""
        idx = self.by_counter.get(counter % 256)
        if not idx:
            return None
        times = [self.wall[i] for i in idx]
        j = bisect_right(times, wall + 1e-3)
        return idx[j - 1] if j else None


def pose_error(t: Tick, truth: Truth, i: int) -> tuple[float, float]:
    """(position error m, rotation error rad) of tick `t` against truth sample i."""
    assert t.position is not None and t.quaternion is not None
    p, q = t.position, t.quaternion
    tp, tq = truth.position[i], truth.quaternion[i]
    dp = math.dist(p, tp)
    nq = math.sqrt(sum(x * x for x in q)) or 1.0
    dot = abs(sum(a * b for a, b in zip(q, tq))) / nq
    return dp, 2.0 * math.acos(min(1.0, dot))


@dataclass(frozen=True)
class Judged:
    """A valid tick matched with its input set and its truth sample."""

    tick: Tick
    age_rx: float  # s: first frame of the tick minus the newest frame of its input set (kernel times)
    age_truth: float  # s: first frame of the tick minus the sampling instant (truth file)
    sample_t: float  # s since the feeder's start: the sampling instant of the set (truth file)
    pos_err: float  # m (NaN: pose frames missing from the capture)
    rot_err: float  # rad


def judge_valid(ticks: Sequence[Tick], sets: Sequence[InputSet], truth: Truth, required: set[int]) -> tuple[list[Judged], list[Tick]]:
    """Every valid tick matched: its input set = the last complete set with its InputSample
    received before the tick; the truth sample = that counter's instant before the set's receive.
    Returns (judged, unmatched valid ticks)."""
    complete = [s for s in sets if required <= s.ids]
    by_c: dict[int, list[InputSet]] = {}
    for s in complete:
        by_c.setdefault(s.counter, []).append(s)
    judged, unmatched = [], []
    for t in ticks:
        if not t.valid:
            continue
        cands = by_c.get(t.input_sample, [])
        j = bisect_right([s.newest_rx for s in cands], t.first_ts)
        i = truth.sample_before(t.input_sample, cands[j - 1].newest_rx) if j else None
        if not j or i is None:
            unmatched.append(t)
            continue
        s = cands[j - 1]
        # a tick whose pose frames the capture lost (see capture_drops) is aged, not compared
        dp, dr = pose_error(t, truth, i) if t.position is not None and t.quaternion is not None else (math.nan, math.nan)
        judged.append(Judged(t, t.first_ts - s.newest_rx, t.first_ts - truth.wall[i], truth.t[i], dp, dr))
    return judged, unmatched


# ----------------------------------------------------------------------------- processes


def cpu_seconds(pid: int) -> float:
    """utime + stime of a process (all its threads), seconds, from /proc/PID/stat."""
    with open(f"/proc/{pid}/stat") as fh:
        rest = fh.read().rsplit(")", 1)[1].split()
    return (int(rest[11]) + int(rest[12])) / CLK_TCK  # fields 14 and 15 of proc(5)


def accounting_follows_bursts(bursts: int = 40, burst_s: float = 0.001, period_s: float = 0.005) -> bool:
    """Whether this kernel charges short bursts of CPU to the process that ran them, as a
    periodic daemon uses it: `bursts` spins of `burst_s`, each at the start of a `period_s`
    slot (absolute deadlines, like the daemon's loop).  A kernel that samples the running
    process at its timer tick charges such a process about nothing or about a whole tick per
    hit, depending on how the slots line up with its tick (User-Mode Linux 6.1: tick
    accounting at 100 Hz with a jiffy-based scheduler clock; /proc/PID/stat,
    /proc/PID/schedstat and the process's own process_time read 0.0 for 0.8 s of such spins).
    True when the charge is within a factor of two of what was spun."""
    spun = 0.0
    c0 = time.process_time()
    t = time.monotonic()
    for _ in range(bursts):
        t += period_s
        time.sleep(max(0.0, t - time.monotonic()))
        t0 = time.perf_counter()
        while time.perf_counter() - t0 < burst_s:
            pass
        spun += time.perf_counter() - t0
    return 0.5 * spun <= time.process_time() - c0 <= 2.0 * spun


_SOAK = r"""
import mmap, os, struct, sys
os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
with open(sys.argv[1], "r+b") as fh:
    m = mmap.mmap(fh.fileno(), 8)
pack, n = struct.pack_into, 0
while True:
    x = 0
    for i in range(5000):  # a fixed block of work, no system call
        x += i
    n += 1
    pack("<Q", m, 0, n)
"""


class Soaker:
    """CPU used by everything else on a one-CPU machine, without the kernel's accounting.

    A ``SCHED_IDLE`` process (it runs only when no other process wants the CPU, and a waking
    one preempts it at once) counts fixed blocks of pure computation into a shared page.  Over
    an interval, the share of the CPU the others took is one minus its block rate there over
    its rate with nothing else running (:meth:`calibrate`).  It includes the kernel's work for
    them (system calls, the CAN stack), which is what they cost the machine.  A busy machine
    answers timers later than an idle one (in User-Mode Linux the guest's kernel must first stop
    the soaker's host process), so :meth:`pause` it while anything else is timed."""

    def __init__(self, workdir: Path):
        self.path = workdir / "soak.page"
        self.path.write_bytes(bytes(8))
        self.proc = Proc("soaker", [sys.executable, "-c", _SOAK, str(self.path)], workdir)
        self._fh = open(self.path, "rb")
        self._page = mmap.mmap(self._fh.fileno(), 8, access=mmap.ACCESS_READ)
        self.idle_rate: float | None = None
        end = time.monotonic() + 60.0
        while self.blocks() == 0:  # started (Python's start-up is seconds in User-Mode Linux)
            if time.monotonic() > end or not self.proc.alive():
                raise RuntimeError(f"the soaker did not start: {self.proc.stderr()[-2000:]}")
            time.sleep(0.05)

    def blocks(self) -> int:
        return int.from_bytes(self._page[:8], "little")

    def mark(self) -> "Mark":
        """(wall-clock time, blocks so far): the start or end of an interval."""
        return time.time(), self.blocks()

    def calibrate(self, seconds: float, parts: int = 5) -> float:
        """The block rate with nothing else running (the caller starts nothing meanwhile): the
        highest of `parts` equal intervals, since anything else that runs (a process still
        finishing, the host taking the CPU away) only lowers it."""
        rates = []
        for _ in range(parts):
            a = self.mark()
            time.sleep(seconds / parts)
            b = self.mark()
            rates.append((b[1] - a[1]) / (b[0] - a[0]))
        self.idle_rate = max(rates)
        return self.idle_rate

    def busy(self, a: "Mark", b: "Mark") -> float:
        """CPU seconds the other processes used between marks `a` and `b`."""
        assert self.idle_rate, "calibrate first"
        wall = b[0] - a[0]
        return max(0.0, wall - (b[1] - a[1]) / self.idle_rate)

    def pause(self) -> None:
        """Stop it (SIGSTOP): the machine idles as it would without it, e.g. while a timing is measured."""
        os.kill(self.proc.pid, signal.SIGSTOP)

    def resume(self) -> None:
        os.kill(self.proc.pid, signal.SIGCONT)

    def stop(self) -> None:
        self.proc.stop(signal.SIGKILL)
        self._page.close()
        self._fh.close()


Mark = tuple[float, int]
"""A :class:`Soaker` reading: (wall-clock time, blocks so far)."""


def soaked_cpu(soak: Soaker, phases: dict[str, tuple[Mark, Mark]], input_times: Sequence[float], all_ticks: int,
               wall: float, n_in: int, n_status: int) -> dict[str, float]:
    """CPU seconds of each process over a measured window of `wall` s with `n_in` sensor frames
    and `n_status` status frames, from the soaker's phases (start and end marks): ``feeder``
    (the feeder alone), ``all`` (feeder, the C floor, the status capture and the daemon, which
    made `all_ticks` ticks in it), ``all+candump`` (and a second candump on the floor's frames)
    and ``no_daemon`` (all but the daemon, just after it stopped).  `input_times`: every sensor
    frame's receive time (wall clock).

    Each process's CPU is what a phase with it adds to the adjacent phase without it: candump's
    per frame from ``all+candump`` over ``all``, the daemon's per tick from ``all`` over
    ``no_daemon`` (less the status capture's work for its one frame per tick, at candump's cost
    per frame), the feeder's share of the CPU from its phase alone."""

    def share(name: str) -> float:
        a, b = phases[name]
        return soak.busy(a, b) / (b[0] - a[0])

    def frames(name: str) -> int:
        a, b = phases[name]
        return sum(1 for t in input_times if a[0] <= t < b[0])

    (wa, wb) = phases["all"]
    all_s = wb[0] - wa[0]
    ca, cb = phases["all+candump"]
    floor_per_frame = max(0.0, (share("all+candump") - share("all")) * (cb[0] - ca[0])) / max(1, frames("all+candump"))
    daemon_per_tick = max(0.0, (share("all") - share("no_daemon")) * all_s - floor_per_frame * all_ticks) / max(1, all_ticks)
    return {"feeder": share("feeder") * wall, "floor": floor_per_frame * n_in, "status_cap": floor_per_frame * n_status,
            "daemon": daemon_per_tick * n_status}


def raw_can_socket(channel: str, can_id: int, mask: int, fd: bool = False) -> Any:
    """A raw CAN socket bound to `channel` whose kernel filter passes only `can_id`/`mask`
    (`fd`: CAN FD frames too)."""
    import socket as sk

    s = sk.socket(sk.PF_CAN, sk.SOCK_RAW, sk.CAN_RAW)
    s.setsockopt(sk.SOL_CAN_RAW, sk.CAN_RAW_FILTER, struct.pack("=II", can_id, mask))
    if fd:
        s.setsockopt(sk.SOL_CAN_RAW, sk.CAN_RAW_FD_FRAMES, 1)
    s.bind((channel,))
    return s


def wait_for_frame(channel: str, can_id: int, mask: int, timeout: float) -> bool:
    """Whether a frame matching `can_id`/`mask` (classic or FD) appears on `channel` within
    `timeout` s (a socket of its own: nothing else is started to see it)."""
    import socket as sk

    s = raw_can_socket(channel, can_id, mask, fd=True)
    try:
        s.settimeout(timeout)
        try:
            s.recv(72)
            return True
        except sk.timeout:
            return False
    finally:
        s.close()


def children(pid: int) -> list[int]:
    """Pids whose parent is `pid` (from /proc/*/stat: /proc/PID/task/*/children needs a kernel option)."""
    out: list[int] = []
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            with open(f"/proc/{d}/stat") as fh:
                if int(fh.read().rsplit(")", 1)[1].split()[1]) == pid:
                    out.append(int(d))
        except (OSError, IndexError, ValueError):
            pass
    return out


def tree_cpu(pid: int) -> dict[int, float]:
    """CPU seconds of a process and its children (the daemon's recorder child), by pid."""
    out = {}
    for p in [pid, *children(pid)]:
        try:
            out[p] = cpu_seconds(p)
        except (OSError, IndexError, ValueError):
            pass
    return out


def _children_cpu() -> float:
    """utime + stime of this process's reaped children (s)."""
    import resource

    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def _rcv_entries() -> int | None:
    try:
        with open("/proc/net/can/rcvlist_all") as fh:
            return sum(1 for line in fh if line.strip().startswith(("vcan", "can")))
    except OSError:
        return None


class Proc:
    """A child process with stdout/stderr in files under `workdir`."""

    def __init__(self, name: str, cmd: list[str], workdir: Path, stdout: Path | None = None):
        self.name = name
        self.cmd = cmd
        self.out_path = stdout or workdir / f"{name}.out"
        self.err_path = workdir / f"{name}.err"
        self._out = open(self.out_path, "wb")
        self._err = open(self.err_path, "wb")
        self.p = subprocess.Popen(cmd, stdout=self._out, stderr=self._err, stdin=subprocess.DEVNULL)
        self.pid = self.p.pid

    def alive(self) -> bool:
        return self.p.poll() is None

    def send_signal(self, sig: int) -> None:
        if self.alive():
            os.kill(self.pid, sig)

    def wait(self, timeout: float) -> int:
        try:
            return self.p.wait(timeout)
        finally:
            if self.p.poll() is not None:
                self._close()

    def stop(self, sig: int = signal.SIGTERM, timeout: float = 30.0) -> int:
        """Signal it (SIGCONT too: it may be stopped), wait; SIGKILL after `timeout`."""
        if self.alive():
            os.kill(self.pid, signal.SIGCONT)
            os.kill(self.pid, sig)
        try:
            return self.wait(timeout)
        except subprocess.TimeoutExpired:
            self.p.kill()
            return self.wait(10)

    def _close(self) -> None:
        for fh in (self._out, self._err):
            if not fh.closed:
                fh.close()

    def stderr(self) -> str:
        return self.err_path.read_text(errors="replace")  # the child writes it unbuffered by us

    def stdout(self) -> str:
        return self.out_path.read_text(errors="replace")


def start_candump(channel: str, path: Path, workdir: Path, filters: str = "", name: str = "candump") -> Proc:
    """``candump -L CHANNEL[,FILTERS] > path``; returns once its socket is bound (kernel receive
    list grew), or after 2 s where /proc/net/can is missing."""
    exe = shutil.which("candump")
    if exe is None:
        raise RuntimeError("no candump (apt-get install can-utils)")
    before = _rcv_entries()
    spec = f"{channel},{filters}" if filters else channel
    # -d: report the frames its socket dropped; -r: a big receive queue (root may force it), so a
    # starved candump in a one-CPU guest loses nothing
    p = Proc(name, [exe, "-L", "-d", "-r", "8388608", spec], workdir, stdout=path)
    end = time.monotonic() + 20.0
    while time.monotonic() < end:
        if not p.alive():
            raise RuntimeError(f"candump exited: {p.stderr()}")
        n = _rcv_entries()
        if before is None or n is None:
            time.sleep(2.0)
            break
        if n > before:
            break
        time.sleep(0.02)
    return p


def daemon_config(path: Path, channel: str, rate_hz: float, socket: Path, *, recording: Path | None = None,
                  max_sample_age_ms: float | None = None, extra: str = "") -> Path:
    rec = f'enabled = true\ndirectory = "{recording}"' if recording is not None else "enabled = false"
    age = f"max_sample_age_ms = {max_sample_age_ms!r}\n" if max_sample_age_ms is not None else ""
    path.write_text(
        f'[bus]\ninterface = "socketcan"\nchannel = "{channel}"\nreopen_min_s = 0.05\nreopen_max_s = 0.5\n\n'
        f'[geometry]\nexample = "general-6-6"\n\n'
        f"[loop]\nrate_hz = {rate_hz!r}\n{age}\n"
        f"[recording]\n{rec}\n\n"
        f'[status]\nenabled = true\nsocket = "{socket}"\n\n'
        f"[live]\nenabled = false\n{extra}"
    )
    return path


def query_status(socket: Path, timeout: float = 10.0) -> dict[str, Any]:
    from hexapose.daemon.status import query

    return query(socket, timeout=timeout)


def start_daemon(config: Path, socket: Path, workdir: Path, timeout: float = 400.0, prefix: Sequence[str] = ()) -> Proc:
    """``hexapose run --config FILE`` (after `prefix`, e.g. strace); returns once its status socket
    answers with the bus open."""
    p = Proc("daemon", [*prefix, *HEXAPOSE, "run", "--config", str(config), "--log-level", "WARNING"], workdir)
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if not p.alive():
            raise RuntimeError(f"hexapose run exited {p.p.returncode}: {p.stderr()[-2000:]}")
        if socket.exists():
            try:
                doc = query_status(socket, timeout=5.0)
                if doc.get("running") and doc["diagnostics"]["bus"]["state"] == "active":
                    return p
            except Exception:  # noqa: BLE001 - not answering yet
                pass
        time.sleep(0.1)
    p.stop(signal.SIGKILL)
    raise RuntimeError(f"hexapose run not ready within {timeout:.0f} s: {p.stderr()[-2000:]}")


def start_feeder(channel: str, rate_hz: float, duration: float, truth: Path, workdir: Path,
                 faults: Sequence[str] = (), seed: int = 1, extra: Sequence[str] = (), prefix: Sequence[str] = ()) -> Proc:
    cmd = [*prefix, *HEXAPOSE, "sim", "-i", "socketcan", "-c", channel, "--rate", f"{rate_hz:g}", "--duration", f"{duration:g}",
           "--truth", str(truth), "--seed", str(seed), *extra]
    for f in faults:
        cmd += ["--fault", f]
    return Proc("feeder", cmd, workdir)


def feeder_stats(p: Proc) -> dict[str, Any]:
    """The feeder's closing JSON line (SimStats)."""
    lines = [ln for ln in p.stdout().splitlines() if ln.startswith("{")]
    return json.loads(lines[-1]) if lines else {}


def workdir(prefix: str = "hxe") -> Path:
    """A short directory under /tmp (a Unix socket path must stay under 108 bytes)."""
    return Path(tempfile.mkdtemp(prefix=prefix, dir="/tmp"))


def wall_minus_mono() -> float:
    return time.time() - time.monotonic()


class StatusWatch:
    """The daemon's status frames, live, on a raw CAN socket whose kernel filter passes only them
    (50-200 frames/s: cheap even in User-Mode Linux).  Used to time a stall between two ticks."""

    def __init__(self, channel: str, lay: Layout):
        self.lay = lay
        self.sock = raw_can_socket(channel, lay.status_id, 0x7FF)
        self.valid = 0
        self.seen = 0

    def next(self, timeout: float) -> bool | None:
        """Wait for the next status frame: its Valid bit, or None on timeout."""
        import socket as sk

        self.sock.settimeout(timeout)
        try:
            raw = self.sock.recv(16)
        except sk.timeout:
            return None
        _cid, dlc = struct.unpack("=IB3x", raw[:8])
        sig = self.lay.db.decode_message(self.lay.status_id, raw[8 : 8 + dlc], decode_choices=True)
        v = _name(sig["Valid"]) == "valid"
        self.seen += 1
        self.valid += v
        return v

    def wait_valid(self, n: int, timeout: float) -> None:
        """Until `n` valid ticks were seen (since the watch opened)."""
        end = time.monotonic() + timeout
        while self.valid < n:
            left = end - time.monotonic()
            if left <= 0:
                raise AssertionError(f"only {self.valid} valid of {self.seen} ticks within {timeout:.0f} s")
            self.next(left)

    def close(self) -> None:
        self.sock.close()


# ----------------------------------------------------------------------------- one run


@dataclass
class Run:
    """What one end-to-end run left behind, decoded."""

    rate_hz: float
    max_age: float  # s, the daemon's effective max_sample_age
    ticks: list[Tick]
    sets: list[InputSet]
    required: frozenset[int]  # input frames of one complete sample
    truth: Truth
    judged: list[Judged]
    unmatched: list[Tick]
    frames: list[Frame]
    drops: int  # frames the capture's socket dropped (candump -d)
    diag: dict[str, Any]  # the daemon's diagnostics just before it was stopped
    feeder: dict[str, Any]  # the feeder's SimStats
    daemon_rc: int
    stall: tuple[float, float] | None  # wall times of SIGSTOP and SIGCONT
    cpu: dict[str, float]  # CPU seconds over the feeder's run: daemon (+children), candump, feeder
    lay: Layout
    workdir: Path

    @property
    def period(self) -> float:
        return 1.0 / self.rate_hz

    def truth_wall_of(self, t_sim: float) -> float:
        """Wall time of the feeder's first sample at or after `t_sim` seconds into its run."""
        i = next(i for i, t in enumerate(self.truth.t) if t >= t_sim - 1e-9)
        return self.truth.wall[i]

    def ticks_between(self, a: float, b: float) -> list[Tick]:
        return [t for t in self.ticks if a <= t.first_ts < b]


def run(channel: str, rate_hz: float, duration: float, *, faults: Sequence[str] = (), seed: int = 1,
        stall_s: float | None = None, stall_after_valid: int = 25, recording: bool = False,
        max_sample_age_ms: float | None = None, capture_filters: str = "", keep: bool = False) -> Run:
    """Capture, daemon, feeder (in that order, each its own process); optionally SIGSTOP the daemon
    for `stall_s` between two of its ticks once `stall_after_valid` valid ticks went out, then
    SIGCONT; wait for the feeder, stop the daemon (SIGTERM), stop the capture, decode."""
    wd = workdir()
    lay = Layout.from_dbc()
    sock = wd / "s.sock"
    cap_path = wd / "capture.log"
    cap = start_candump(channel, cap_path, wd, filters=capture_filters)
    daemon = feeder = None
    watch = None
    stall: tuple[float, float] | None = None
    try:
        cfg = daemon_config(wd / "hexapose.toml", channel, rate_hz, sock, recording=(wd / "logs") if recording else None,
                            max_sample_age_ms=max_sample_age_ms)
        daemon = start_daemon(cfg, sock, wd)
        doc = query_status(sock)
        max_age = float(doc["config"]["loop"]["max_sample_age_ms"]) / 1e3
        if stall_s is not None:
            watch = StatusWatch(channel, lay)
        offset = wall_minus_mono()
        cpu0 = {"daemon": sum(tree_cpu(daemon.pid).values()), "candump": cpu_seconds(cap.pid), "feeder": _children_cpu()}
        feeder = start_feeder(channel, rate_hz, duration, wd / "truth.jsonl", wd, faults, seed)
        if watch is not None:
            watch.wait_valid(stall_after_valid, timeout=duration + 400)
            watch.next(timeout=5.0)  # stop right after a tick went out: not between a decision and its frames
            t_stop = time.time()
            daemon.send_signal(signal.SIGSTOP)
            time.sleep(stall_s)
            t_cont = time.time()
            daemon.send_signal(signal.SIGCONT)
            stall = (t_stop, t_cont)
        feeder.wait(timeout=duration + 600)
        cpu = {"daemon": sum(tree_cpu(daemon.pid).values()) - cpu0["daemon"], "candump": cpu_seconds(cap.pid) - cpu0["candump"],
               "feeder": _children_cpu() - cpu0["feeder"]}  # the only child reaped meanwhile
        time.sleep(max(0.3, 10 * (1.0 / rate_hz)))  # the last ticks out
        diag = query_status(sock)["diagnostics"]
        rc = daemon.stop(signal.SIGTERM, timeout=60)
    finally:
        if watch is not None:
            watch.close()
        for p in (feeder, daemon):
            if p is not None and p.alive():
                p.stop(signal.SIGKILL)
        cap.stop(signal.SIGINT)
    fstats = feeder_stats(feeder)
    frames = parse_candump(cap_path)
    ticks = decode_ticks(frames, lay)
    sets = input_sets(frames, lay)
    counts: dict[frozenset[int], int] = {}
    for s in sets:
        counts[s.ids] = counts.get(s.ids, 0) + 1
    required = max(counts, key=lambda k: (counts[k], len(k))) if counts else frozenset()
    truth = Truth.load(wd / "truth.jsonl", offset)
    judged, unmatched = judge_valid(ticks, sets, truth, set(required))
    out = Run(rate_hz, max_age, ticks, sets, required, truth, judged, unmatched, frames, capture_drops(cap_path), diag, fstats, rc, stall, cpu, lay, wd)
    if not keep:
        shutil.rmtree(wd, ignore_errors=True)
    return out
