"""`hexapose bench daemon`: the daemon at 500 Hz and 1 kHz fed by the simulator.

The simulator runs on its own thread in the same process and sends on
python-can's in-process ``virtual`` interface (the transport is named in every
figure's note); the daemon runs the same loop as ``hexapose run`` with
recording on (MCAP to a temporary directory, removed afterwards).  500 Hz uses
the classic CAN profile (``hexapose.dbc``), 1 kHz the CAN FD profile
(``hexapose_fd.dbc``: classic CAN 2.0 cannot carry 1 kHz of this traffic).

Figures per rate: deadline misses (count and % of ticks), rate achieved,
input-to-output latency (newest input frame's receive timestamp -> pose frames
sent, p50/p99), loop-thread CPU per tick (``time.thread_time``), daemon CPU in
% of one core (process CPU minus the simulator thread's, plus the recorder's child
process, over wall time: loop, recorder and status together), stale ticks, misses by
cause and the wake-up time (set complete -> tick start).  Each rate runs twice: normal
scheduling (the default unit), then with the loop thread at SCHED_FIFO 50 (``loop.
sched_priority``, as the real-time drop-in; needs root or CAP_SYS_NICE, skipped
otherwise; its figures are named "... SCHED_FIFO 50 ...").  Before each rate, the
scheduler floor: how often a do-nothing loop at that rate wakes later than the slack a
tick has (the daemon cannot do better than that); the misses are reported by cause
(``hexapose.daemon.schedule``) next to it, with their ratio to the floor.  After the run,
the work floor: the slots a loop misses that only burns the daemon's measured CPU per tick
(:func:`work_floor`; on this kind of machine a busy thread is preempted more often than a
sleeping one), with the misses' ratio to it.  Next to it the
solve floor: the tick's solve back to back and after sleeping one period (:func:`solve_floor`).

The normal-scheduling run is profiled (``Daemon(profile=True)``): the loop thread's CPU
per tick split into receive (wait, read, decode, assemble), solve, encode + send,
recording (the recorder calls in the loop) and loop (schedule, diagnostics, periodic
work), next to the recorder process's CPU per tick.  When ``strace`` is on the PATH, a
short extra run under ``strace -f -c`` gives the system calls per tick by kind (the
process tree: loop, simulator thread, recorder process).  ``quick``: 2 s per run.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any


REALTIME_PRIORITY = 50
"""SCHED_FIFO priority of the loop thread in the real-time variant (as the systemd drop-in)."""


def _scenario(rate: float, fd: bool, duration: float, sched_priority: int = 0, profile: bool = False) -> dict[str, Any]:
    from hexapose.daemon.cli.demo import run_demo

    logs = Path(tempfile.mkdtemp(prefix="hexapose-bench-"))
    try:
        return run_demo(duration=duration, rate=rate, fd=fd, record=True, logs=logs, consumer=False,
                        config_overrides={"loop": {"sched_priority": sched_priority}} if sched_priority else None,
                        daemon_options={"profile": True} if profile else None)
    finally:
        shutil.rmtree(logs, ignore_errors=True)


_STRACE_CHILD = """
import json, sys
from hexapose.daemon.bench.daemon import _scenario
s = _scenario(float(sys.argv[1]), sys.argv[2] == "fd", float(sys.argv[3]))
print(json.dumps({"ticks": s["ticks"]}))
"""


def syscalls_per_tick(rate: float, fd: bool, duration: float) -> dict[str, Any] | None:
    """System calls per tick by kind: the same scenario in a child process under
    ``strace -f -c`` (every thread and the recorder process).  None without strace (or when
    it cannot trace here)."""
    strace = shutil.which("strace")
    if strace is None:
        return None
    with tempfile.TemporaryDirectory(prefix="hexapose-bench-strace-") as tmp:
        out = Path(tmp) / "strace.txt"
        try:
            r = subprocess.run([strace, "-f", "-c", "-o", str(out), sys.executable, "-c", _STRACE_CHILD, str(rate), "fd" if fd else "classic", str(duration)],
                               capture_output=True, text=True, timeout=duration + 120, env={**os.environ, "PYTHONUNBUFFERED": "1"})
        except (OSError, subprocess.TimeoutExpired) as exc:
            print(f"bench daemon: strace run skipped: {exc}", file=sys.stderr)
            return None
        lines = [ln for ln in r.stdout.splitlines() if ln.startswith("{")]
        if r.returncode != 0 or not lines or not out.exists():
            print(f"bench daemon: strace run skipped (exit {r.returncode}): {r.stderr.strip()[-200:]}", file=sys.stderr)
            return None
        ticks = max(1, int(json.loads(lines[-1])["ticks"]))
        calls: dict[str, int] = {}
        for ln in out.read_text().splitlines():
            parts = ln.split()
            # "% time  seconds  usecs/call  calls  [errors]  syscall"
            if len(parts) >= 5 and parts[0].replace(".", "", 1).isdigit() and parts[-1] != "total":
                try:
                    calls[parts[-1]] = int(parts[3])
                except ValueError:
                    continue
    total = sum(calls.values())
    return {"ticks": ticks, "per_tick": {k: v / ticks for k, v in sorted(calls.items(), key=lambda kv: -kv[1])}, "total_per_tick": total / ticks}


def scheduler_floor(rate: float, duration: float, slack: float) -> dict[str, Any]:
    """A do-nothing loop at `rate` Hz (absolute deadlines, sleep until each): how often this
    machine wakes a thread more than `slack` (fraction of the period) late.

    The daemon cannot do better than the platform: a wake-up that late is a deadline miss
    for any loop whose tick starts there.  One thread, nothing else running in the process."""
    import time

    T = 1.0 / rate
    mono = time.monotonic
    t0 = mono()
    n = int(duration * rate)
    late: list[float] = []
    for k in range(1, n + 1):
        due = t0 + k * T
        now = mono()
        if due > now:
            time.sleep(due - now)
        late.append(mono() - due)
    late.sort()
    over = sum(1 for x in late if x > slack * T)
    return {"n": n, "over": over, "p99_ms": late[int(0.99 * (n - 1))] * 1e3, "max_ms": late[-1] * 1e3}


def work_floor(rate: float, duration: float, work: float, phase: float) -> dict[str, Any]:
    """A loop at `rate` Hz that does nothing but burn `work` seconds of its thread's CPU each
    period (a busy loop on ``time.thread_time``), starting `phase` T into each slot as the
    daemon's ticks do: how many of its slots end late.

    On a virtual machine a thread that uses its core is preempted and woken late more often
    than one that only sleeps, so this is the floor for a loop with the daemon's CPU per tick
    (the do-nothing loop of :func:`scheduler_floor` is the floor for a loop with none)."""
    import time

    T = 1.0 / rate
    mono, tt = time.monotonic, time.thread_time
    t0 = mono()
    n = int(duration * rate)
    missed = 0
    for k in range(1, n + 1):
        slot = t0 + k * T
        due = slot + phase * T
        now = mono()
        if due > now:
            time.sleep(due - now)
        c = tt()
        while tt() - c < work:
            pass
        if mono() > slot + T:
            missed += 1
    return {"n": n, "missed": missed}


def solve_floor(rate: float, n: int) -> tuple[list[int], list[int]]:
    """The tick's solve (general-6-6, method auto, refined) on `n` noisy samples of a 1 kHz
    trajectory, twice: back to back, and each call after sleeping one period of `rate` Hz as a
    tick does.  Returns the loop thread's CPU time per call (ns) of both, in that order.

    On a virtual machine a thread that slept finds its core's caches, TLB and branch
    predictors taken over (by the host's other work, or the core's idle state), and the same
    work then costs more CPU: this is the part of the loop's "solve" that is the platform's.
    Nothing else runs in the process meanwhile."""
    import time

    import numpy as np

    from hexapose.solvers import Geometry, solve
    from hexapose.solvers.ik import inverse_kinematics_batch
    from hexapose.solvers.noise import NoiseModel, apply_noise_batch

    from .solvers import _measurements, trajectory

    g = Geometry.example("general-6-6")
    pos, q = trajectory(g, n)
    ms = _measurements(g, "four_angles", apply_noise_batch(inverse_kinematics_batch(g, pos, q), NoiseModel.from_geometry(g), np.random.default_rng(0)))
    tt = time.thread_time_ns
    T = 1.0 / rate
    for m in ms[:50]:
        solve(g, m, "auto")  # warm
    out: tuple[list[int], list[int]] = ([], [])
    for gap, times in ((0.0, out[0]), (T, out[1])):
        for m in ms:
            if gap:
                time.sleep(gap)
            c = tt()
            solve(g, m, "auto")
            times.append(tt() - c)
    return out


def _solve_floor_figures(rate: float, n: int) -> list[dict[str, Any]]:
    import numpy as np

    hot, slept = solve_floor(rate, n)
    tag = f"{rate:g} Hz solve floor"
    return [
        {"name": f"{tag}: back to back", "unit": "us", "median": float(np.median(hot)) / 1e3, "p99": float(np.percentile(hot, 99)) / 1e3, "n": n,
         "note": "the tick's solve (general-6-6, auto, refined) called in a loop, thread CPU time per call"},
        {"name": f"{tag}: after sleeping one period", "unit": "us", "median": float(np.median(slept)) / 1e3, "p99": float(np.percentile(slept, 99)) / 1e3, "n": n,
         "baseline": f"{tag}: back to back",
         "note": f"the same calls, each after a {1e3 / rate:g} ms sleep as in the loop: what the loop's 'CPU per tick: solve' is at best on this machine"},
    ]


def run(quick: bool) -> list[dict[str, Any]]:
    """Each rate twice: normal scheduling (the default unit), then the loop thread at
    SCHED_FIFO 50 (the real-time drop-in; skipped where the process may not use it)."""
    from hexapose.solvers.errors import HexaposeError

    duration = 2.0 if quick else 60.0
    out: list[dict[str, Any]] = []
    from hexapose.daemon.schedule import PHASE_TARGET

    for rate, fd, miss_target in ((500.0, False, "0"), (1000.0, True, "< 0.1 %")):
        fl = scheduler_floor(rate, duration, 1.0 - PHASE_TARGET)
        floor_pct = 100.0 * fl["over"] / fl["n"]
        out.append({"name": f"{rate:g} Hz scheduler floor: wake-ups later than {1.0 - PHASE_TARGET:g} T", "unit": "% of wake-ups",
                    "median": floor_pct, "p99": floor_pct, "n": fl["n"],
                    "note": f"a do-nothing loop sleeping to absolute deadlines, {duration:g} s, this process alone: {fl['over']} wake-ups "
                            f"that late (a tick starting there misses), wake-up lateness p99 {fl['p99_ms']:.3f} ms, max {fl['max_ms']:.2f} ms"})
        out += _solve_floor_figures(rate, 200 if quick else 2000)
        s = _scenario(rate, fd, duration, profile=True)
        out += _figures(s, rate, f"{rate:g} Hz", duration, miss_target)
        out += _split_figures(s, rate, f"{rate:g} Hz", floor_pct)
        work = s["loop_cpu_percent"] / 100.0 / rate  # the loop thread's mean CPU per tick, waiting included
        wf = work_floor(rate, duration, work, PHASE_TARGET)
        wf_pct = 100.0 * wf["missed"] / wf["n"]
        miss_pct = _miss_pct(s)
        out.append({"name": f"{rate:g} Hz work floor: slots missed by a loop burning the daemon's CPU per tick", "unit": "% of slots",
                    "median": wf_pct, "p99": wf_pct, "n": wf["n"],
                    "note": f"a loop doing nothing but {1e6 * work:.0f} us of thread CPU per period (the daemon loop thread's mean), starting "
                            f"{PHASE_TARGET:g} T into each slot, {duration:g} s right after the daemon's run: {wf['missed']} slots ended late"})
        ratio = _ratio(miss_pct, wf_pct)
        out.append({"name": f"{rate:g} Hz deadline misses / work floor", "unit": "x", "median": ratio, "p99": ratio, "n": s["ticks"],
                    "note": f"{miss_pct:.3f} % of the daemon's ticks missed vs {wf_pct:.3f} % of the work floor's slots"})
        sc = syscalls_per_tick(rate, fd, 1.0 if quick else 5.0)
        if sc is not None:
            top = sorted(sc["per_tick"].items(), key=lambda kv: -kv[1])
            out.append({"name": f"{rate:g} Hz system calls per tick", "unit": "calls", "median": sc["total_per_tick"], "p99": sc["total_per_tick"],
                        "n": sc["ticks"], "note": "strace -f -c of the same scenario (every thread and the recorder process), by kind: "
                                                   + ", ".join(f"{k} {v:.2f}" for k, v in top[:10])})
            for kind in ("futex", "recvmsg", "recvfrom", "sendto", "sendmsg", "write", "pselect6", "poll", "clock_gettime", "clock_nanosleep"):
                if kind in sc["per_tick"]:
                    n = sc["per_tick"][kind]
                    out.append({"name": f"{rate:g} Hz system calls per tick: {kind}", "unit": "calls", "median": n, "p99": n, "n": sc["ticks"],
                                "note": "strace -f -c, the process tree"})
        try:
            s = _scenario(rate, fd, duration, REALTIME_PRIORITY)
        except HexaposeError as exc:
            print(f"bench daemon: real-time variant skipped: {exc}", file=sys.stderr)
            continue
        rt = _figures(s, rate, f"{rate:g} Hz SCHED_FIFO {REALTIME_PRIORITY}", duration, miss_target)
        keep = ("deadline misses", "wake-up", "latency", "daemon CPU", "stale ticks")
        out += [f for f in rt if any(k in f["name"] for k in keep) and "per tick" not in f["name"]]
    return out


def _figures(s: dict[str, Any], rate: float, tag: str, duration: float, miss_target: str) -> list[dict[str, Any]]:
    ticks = max(1, s["ticks"])
    rec = s["recorder"]
    note = (
        f"{s['transport']}, simulator thread in-process, recording {rec.get('state')} "
        f"({rec.get('dropped', 0)} dropped), {duration:g} s, {s['ticks']} ticks"
    )
    lat = s["latency_ms"]
    w = s["wake_ms"]
    cpu = s["tick_cpu_ms"]  # the daemon's sliding window: the last 4096 ticks
    per_tick_all_us = 1e6 * s["daemon_cpu_s"] / ticks
    return [
        {"name": f"{tag} deadline misses", "unit": "ticks", "median": s["deadline_misses"], "p99": s["deadline_misses"],
         "n": ticks, "target": miss_target if miss_target == "0" else "< 0.1 % of ticks", "note": note},
        {"name": f"{tag} deadline misses", "unit": "% of ticks", "median": 100.0 * s["deadline_misses"] / ticks,
         "p99": 100.0 * s["deadline_misses"] / ticks, "n": ticks, "target": "0" if rate == 500 else "< 0.1",
         "note": note + "; by cause: {late_start} started after their slot ended (data read late), {overrun} ran past it".format(**s["deadline_misses_by_cause"])},
        {"name": f"{tag} wake-up: set complete -> tick start", "unit": "ms", "median": w["p50"], "p99": w["p99"], "n": w["n"],
         "note": "newest input frame's bus timestamp to the start of the tick that solves it (last 4096 fresh ticks)"
                 + (f"; max {w['max']:.3f} ms" if w["max"] is not None else "")},
        {"name": f"{tag} rate achieved", "unit": "Hz", "median": s["rate_achieved_hz"], "p99": s["rate_achieved_hz"], "n": ticks, "note": note},
        {"name": f"{tag} latency input->pose frames", "unit": "ms", "median": lat["p50"], "p99": lat["p99"], "n": lat["n"],
         "target": "p99 <= 1", "note": note + f"; max {lat['max']:.3f} ms" if lat["max"] is not None else note},
        {"name": f"{tag} loop CPU per tick", "unit": "us", "median": 1e3 * (cpu["p50"] or 0.0), "p99": 1e3 * (cpu["p99"] or 0.0),
         "n": cpu["n"], "note": "time.thread_time of the loop thread around one tick (solve, encode, send, record); "
                                f"mean incl. receiving {1e6 * s['loop_cpu_percent'] / 100.0 / rate:.0f} us"},
        {"name": f"{tag} daemon CPU", "unit": "% of one core", "median": s["daemon_cpu_percent"], "p99": s["daemon_cpu_percent"],
         "target": "<= 50" if rate == 1000 else "", "note": f"process CPU minus the simulator thread's, plus the recorder's child process ({100.0 * s['recorder_process_cpu_s'] / max(1e-9, s['duration_s']):.1f} %); loop thread alone {s['loop_cpu_percent']:.1f} %"},
        {"name": f"{tag} daemon CPU per tick", "unit": "us", "median": per_tick_all_us, "p99": per_tick_all_us, "n": ticks,
         "target": f"<= {0.5e6 / rate:.0f}" if rate == 1000 else "",
         "note": f"all daemon threads (loop, recorder, status) / ticks; x {rate:g} Hz = {per_tick_all_us * rate / 1e4:.1f} % of one core at the nominal rate"},
        {"name": f"{tag} stale ticks", "unit": "ticks", "median": s["status_counts"].get("stale", 0), "p99": s["status_counts"].get("stale", 0), "n": ticks,
         "note": f"statuses {s['status_counts']}; simulator late_skipped {s['sim']['late_skipped']}, max late {s['sim']['max_late_ms']:.2f} ms"},
    ]


def _miss_pct(s: dict[str, Any]) -> float:
    """The scenario's deadline misses, % of its ticks."""
    return 100.0 * s["deadline_misses"] / max(1, s["ticks"])


def _ratio(misses: float, floor: float) -> float:
    """Misses against a floor (both % of ticks or slots): 0 when neither has any, inf when only the misses do."""
    return misses / floor if floor > 0 else (0.0 if misses == 0 else float("inf"))


def _split_figures(s: dict[str, Any], rate: float, tag: str, floor_pct: float) -> list[dict[str, Any]]:
    """The profiled run's CPU per tick by part, and its misses by cause against the floor."""
    diag = s.get("diagnostics", {})
    split = diag.get("tick_cpu_split_us")
    ticks = max(1, s["ticks"])
    figs: list[dict[str, Any]] = []
    if split:
        # the child's start-up (a Python interpreter importing numpy, ~0.4 s of CPU here) is paid once,
        # not per tick: the per-tick figure is what it uses while recording
        start_cpu = float(((s.get("recorder") or {}).get("process") or {}).get("start_cpu_s") or 0.0)
        rec_child = 1e6 * max(0.0, s["recorder_process_cpu_s"] - start_cpu) / ticks
        for part in ("receive", "solve", "encode_send", "recording", "loop"):
            figs.append({"name": f"{tag} CPU per tick: {part.replace('_', ' + ')}", "unit": "us", "median": split[part], "p99": split[part], "n": ticks,
                         "note": "loop thread, time.thread_time per part (Daemon(profile=True)), mean over the run"})
        figs.append({"name": f"{tag} CPU per tick: recorder process", "unit": "us", "median": rec_child, "p99": rec_child, "n": ticks,
                     "note": f"the recorder's child process CPU while recording / ticks (its start-up, {start_cpu:.2f} s of CPU once, not included: "
                             f"{1e6 * s['recorder_process_cpu_s'] / ticks:.0f} us per tick with it)"})
        total = split["total"] + rec_child
        figs.append({"name": f"{tag} CPU per tick with recording", "unit": "us", "median": total, "p99": total, "n": ticks, "target": "<= 200",
                     "note": f"loop thread {split['total']:.0f} us + recorder process {rec_child:.0f} us per tick (status and other threads not included)"})
    by = s.get("deadline_misses_by_cause", {})
    miss_pct = _miss_pct(s)
    ratio = _ratio(miss_pct, floor_pct)
    figs.append({"name": f"{tag} deadline misses / scheduler floor", "unit": "x", "median": ratio, "p99": ratio, "n": ticks, "target": "<= 1.5",
                 "note": f"{miss_pct:.3f} % of ticks missed vs {floor_pct:.3f} % of a do-nothing loop's wake-ups late; by cause: "
                         + ", ".join(f"{k} {v}" for k, v in by.items())})
    own = by.get("overrun", 0)
    figs.append({"name": f"{tag} deadline misses from the daemon's own work (overrun)", "unit": "ticks", "median": own, "p99": own, "n": ticks, "target": "0",
                 "note": "ticks whose own CPU time would not fit in the slot even started on time with data on target"})
    cu = diag.get("catch_up", {})
    if cu:
        figs.append({"name": f"{tag} frames read too late to decode", "unit": "frames", "median": cu.get("frames_skipped", 0), "p99": cu.get("frames_skipped", 0), "n": ticks,
                     "note": f"catch-up: sets skipped {cu.get('sets_skipped')}, gaps {cu.get('gaps')}, max gap {cu.get('max_gap_s') or 0:.3f} s, max backlog {cu.get('max_backlog_s') or 0:.3f} s"})
    return figs
