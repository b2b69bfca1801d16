"""The real kernel path at rate: `hexapose run` on vcan0 fed by `hexapose sim` in its own
process, `candump` receiving the same frames in the same machine as the C floor.

Every actor is its own process on vcan0 (inside User-Mode Linux when the host has no vcan):

- the feeder, ``hexapose sim -i socketcan -c vcan0 --rate R`` (``--fd`` on the FD profile);
- the daemon, ``hexapose run`` at the same rate, ``[recording]`` on or off;
- the C floor, ``candump -L vcan0,100:7E0`` receiving exactly the sensor frames the daemon
  receives (identifiers 0x100-0x11F) and writing them to a file;
- a second candump capturing the daemon's status frames only: the ticks as a consumer sees
  them (valid or not, and why).

CPU: where the kernel charges short bursts of CPU to the process that ran them
(:func:`e2e.accounting_follows_bursts`), utime + stime of each process (the daemon with its
recorder child) are read from /proc/PID/stat at the start and the end of the measured window.
User-Mode Linux 6.1 does not (tick accounting at 100 Hz on a jiffy-based scheduler clock: a
process that wakes, works for a millisecond and sleeps is charged next to nothing), so there a
``SCHED_IDLE`` soaker (:class:`e2e.Soaker`) measures what the others leave of the guest's one
CPU, in phases: with nothing else running (its idle rate), with the feeder alone, and after
the measured window: everything; everything and a second candump on the floor's frames
(candump's CPU per frame: what it adds); everything but the daemon, just after it stopped (the
daemon's CPU per tick: what it adds, less the status capture's work at candump's cost per
frame).  The soaker is stopped while the window's ticks are timed.
Frames and ticks are counted in the captures over the window (kernel receive times).

A measurement, not a timing test: it asserts only what holds at any speed (the feeder and the
daemon ran through the window, the frames arrived, every tick is a solve or says ``stale`` or
``no_data``: no solver failure on clean data, the daemon exits cleanly) and prints the figures as a table (and
``$HEXAPOSE_RATE_OUT``, JSON, when set).  In CI it runs one short case (200 Hz, 10 s, classic
CAN, recording on).  The full measurement of docs/daemon-timing.md is one command::

    HEXAPOSE_RATE_S=60 HEXAPOSE_RATE_PROFILE=both HEXAPOSE_RATE_RECORDING=both \\
        python tests/harness/run_vcan.py -- tests/test_vcan_rate.py

Settings (environment): ``HEXAPOSE_RATE_HZ`` (default 200), ``HEXAPOSE_RATE_S`` (measured
window, default 10), ``HEXAPOSE_RATE_WARMUP_S`` (default 5), ``HEXAPOSE_RATE_PROFILE``
(``classic``, ``fd`` or ``both``; default classic), ``HEXAPOSE_RATE_RECORDING`` (``on``,
``off`` or ``both``; default on), ``HEXAPOSE_RATE_PHASE_S`` (each soaker phase, default 3),
``HEXAPOSE_RATE_OUT`` (a JSON file, appended one line per
case), ``HEXAPOSE_RATE_STRACE=1`` (attach ``strace -f -c`` to the feeder and to the daemon
with its recorder child for the measured window and report system calls per sample and per
tick by kind; strace slows both a lot, so that run's rates and CPU say nothing).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import sys
import time
from pathlib import Path
from typing import Any

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent / "harness"))

import e2e

pytestmark = [pytest.mark.vcan, pytest.mark.slow]

FLOOR_FILTER = "100:7E0"  # 0x100-0x11F: every sensor frame of both DBCs, nothing the daemon sends
FD_DBC = e2e.DBC_PATH.with_name("hexapose_fd.dbc")


def _choices(var: str, default: str, values: dict[str, list[Any]]) -> list[Any]:
    v = os.environ.get(var, default).strip().lower()
    if v not in values:
        raise pytest.UsageError(f"{var}={v!r}: expected one of {', '.join(values)}")
    return values[v]


PROFILES = _choices("HEXAPOSE_RATE_PROFILE", "classic", {"classic": ["classic"], "fd": ["fd"], "both": ["classic", "fd"]})
RECORDING = _choices("HEXAPOSE_RATE_RECORDING", "on", {"on": [True], "off": [False], "both": [True, False]})


def _strace_counts(path: Path) -> dict[str, int]:
    """``strace -c`` summary -> system call name -> calls (errors included)."""
    out: dict[str, int] = {}
    row = re.compile(r"^\s*[\d.]+\s+[\d.]+\s+\d+\s+(\d+)\s+(?:(\d+)\s+)?(\w+)\s*$")
    for line in path.read_text(errors="replace").splitlines():
        m = row.match(line)
        if m and m.group(3) != "total":
            out[m.group(3)] = out.get(m.group(3), 0) + int(m.group(1))
    return out


def _attach_strace(name: str, pids: list[int], wd: Path) -> e2e.Proc:
    """``strace -f -c`` attached to running processes (all their threads): counts only the
    measured window, not the start-up; SIGINT detaches it and it writes the summary."""
    cmd = ["strace", "-f", "-c", "-o", str(wd / f"{name}.strace")]
    for p in pids:
        cmd += ["-p", str(p)]
    return e2e.Proc(f"strace-{name}", cmd, wd)


def measure(channel: str, rate: float, duration: float, warmup: float, recording: bool, fd: bool, strace: bool,
            phase: float = 3.0) -> dict[str, Any]:
    wd = e2e.workdir("hxk")
    lay = e2e.Layout.from_dbc(FD_DBC if fd else e2e.DBC_PATH)
    sock = wd / "s.sock"
    floor_log, status_log = wd / "floor.log", wd / "status.log"
    # where the kernel does not charge short bursts of CPU to the process (User-Mode Linux), a
    # soaker measures the CPU instead: each process's CPU is what a phase with it running adds
    # to an adjacent phase without it (module docstring)
    soak = None if e2e.accounting_follows_bursts() else e2e.Soaker(wd)
    floor = status_cap = daemon = feeder = extra = None
    phases: dict[str, tuple[e2e.Mark, e2e.Mark]] = {}
    all_ticks = 0

    def soak_phase(name: str) -> None:
        if soak is not None:
            time.sleep(1.0)  # what was just started or stopped is past it
            a_ = soak.mark()
            time.sleep(phase)
            phases[name] = (a_, soak.mark())

    try:
        if soak is not None:
            soak.calibrate(phase)
        # long enough for the daemon's start (up to 180 s in the guest) and every phase, and short
        # enough that hexapose sim encodes the whole run before it sends (PREPARE_MAX_SAMPLES)
        feeder = e2e.start_feeder(channel, rate, warmup + duration + 5 * phase + 240.0, wd / "truth.jsonl", wd, seed=3,
                                  extra=["--fd"] if fd else [])
        if not e2e.wait_for_frame(channel, 0x100, 0x7E0, timeout=180.0):
            raise AssertionError(f"no frames from the feeder: {feeder.stderr()[-2000:]}")
        soak_phase("feeder")
        if soak is not None:
            soak.pause()  # not while the ticks are timed: a busy guest answers timers later
        floor = e2e.start_candump(channel, floor_log, wd, filters=FLOOR_FILTER, name="candump-floor")
        status_cap = e2e.start_candump(channel, status_log, wd, filters=f"{lay.status_id:03X}:7FF", name="candump-status")
        cfg = e2e.daemon_config(wd / "hexapose.toml", channel, rate, sock, recording=(wd / "logs") if recording else None)
        if fd:
            text = cfg.read_text().replace('channel = "', 'fd = true\nchannel = "', 1)
            cfg.write_text(text)
        daemon = e2e.start_daemon(cfg, sock, wd)
        max_age = float(e2e.query_status(sock)["config"]["loop"]["max_sample_age_ms"]) / 1e3
        end = time.monotonic() + 180
        while e2e.query_status(sock)["diagnostics"]["frames"]["received"] == 0:
            if time.monotonic() > end or not feeder.alive():
                raise AssertionError(f"no frames reach the daemon: {feeder.stderr()[-2000:]}")
            time.sleep(0.5)
        time.sleep(warmup)

        def snap() -> dict[str, Any]:
            d = e2e.query_status(sock)["diagnostics"]
            return {"wall": time.time(), "daemon": sum(e2e.tree_cpu(daemon.pid).values()), "recorder_pids": e2e.children(daemon.pid),
                    "floor": e2e.cpu_seconds(floor.pid), "status_cap": e2e.cpu_seconds(status_cap.pid),
                    "feeder": sum(e2e.tree_cpu(feeder.pid).values()), "frames": d["frames"]["received"], "ticks": d["ticks"]}

        tracers = []
        traced: list[tuple[float, int]] = []  # (wall time, ticks) when strace attached and when it detached
        if strace:
            traced.append((time.time(), e2e.query_status(sock)["diagnostics"]["ticks"]))
            tracers = [_attach_strace("feeder", [feeder.pid], wd), _attach_strace("daemon", [daemon.pid, *e2e.children(daemon.pid)], wd)]
            time.sleep(2.0)  # attached (strace stops each thread once to attach)
        a = snap()
        time.sleep(duration)
        b = snap()
        for t in tracers:
            t.stop(signal.SIGINT, timeout=60)
        if strace:
            traced.append((time.time(), e2e.query_status(sock)["diagnostics"]["ticks"]))
        feeder_alive = feeder.alive()
        diag = e2e.query_status(sock)["diagnostics"]  # the daemon's counts before the soaker runs again
        if soak is not None:  # everything still running: the CPU phases
            soak.resume()
            ticks_before = e2e.query_status(sock)["diagnostics"]["ticks"]
            soak_phase("all")
            all_ticks = e2e.query_status(sock)["diagnostics"]["ticks"] - ticks_before
            # a second candump on the same frames: what it adds is candump's CPU for them
            extra = e2e.start_candump(channel, wd / "extra.log", wd, filters=FLOOR_FILTER, name="candump-extra")
            soak_phase("all+candump")
            extra.stop(signal.SIGINT)
        daemon_rc = daemon.stop(signal.SIGTERM, timeout=120)
        soak_phase("no_daemon")  # what the daemon's phase adds to this is the daemon's
        feeder.stop(signal.SIGINT, timeout=60)
        feeder_out = e2e.feeder_stats(feeder)
    finally:
        for p in (feeder, daemon):
            if p is not None and p.alive():
                p.stop(signal.SIGKILL)
        for c in (floor, status_cap, extra):
            if c is not None and c.alive():
                c.stop(signal.SIGINT)
        if soak is not None:
            soak.stop()
    t0, t1 = a["wall"], b["wall"]
    all_inputs = e2e.parse_candump(floor_log, fd=fd)
    inputs = [f for f in all_inputs if t0 <= f.ts < t1]
    ticks = []
    for f in e2e.parse_candump(status_log, fd=fd):
        if t0 <= f.ts < t1 and e2e.frame_ok(f.fid, f.data, lay.length[f.fid]):
            sig = lay.db.decode_message(f.fid, f.data, decode_choices=True)
            ticks.append((f.ts, e2e._name(sig["Valid"]) == "valid", e2e._name(sig["SolStatus"]), int(sig["InputSample"])))
    valid = sum(v for _, v, _, _ in ticks)
    by_status: dict[str, int] = {}
    for _, _, s, _ in ticks:
        by_status[s] = by_status.get(s, 0) + 1
    # age of each valid pose: its status frame minus the newest frame of its input set (both kernel times)
    sets = e2e.input_sets(all_inputs, lay, counter_bytes=2 if fd else 1)
    counts: dict[frozenset[int], int] = {}
    for s in sets:
        counts[s.ids] = counts.get(s.ids, 0) + 1
    required = max(counts, key=lambda k: (counts[k], len(k))) if counts else frozenset()
    by_c: dict[int, list[float]] = {}
    for s in sets:
        if required <= s.ids:
            by_c.setdefault(s.counter, []).append(s.newest_rx)
    ages = []
    for ts, v, _, c in ticks:
        if v:
            rx = [x for x in by_c.get(c, []) if x <= ts]
            if rx:
                ages.append(ts - rx[-1])
    wall = t1 - t0
    n_in = len(inputs)
    if soak is None:
        cpu = {k: b[k] - a[k] for k in ("daemon", "floor", "status_cap", "feeder")}
        cpu_method = "utime + stime, /proc/PID/stat"
    else:
        cpu = e2e.soaked_cpu(soak, phases, [f.ts for f in all_inputs], all_ticks, wall, n_in, len(ticks))
        cpu_method = f"a SCHED_IDLE soaker, {phase:g} s phases (this kernel does not charge short bursts of CPU)"
    samples = n_in / max(1, len(required))
    res: dict[str, Any] = {
        "profile": "fd" if fd else "classic", "rate_hz": rate, "window_s": wall, "recording": recording,
        "max_sample_age_ms": max_age * 1e3, "strace": strace,
        "ticks": len(ticks), "ticks_expected": rate * wall, "valid": valid, "valid_share": valid / len(ticks) if ticks else 0.0,
        "statuses": by_status, "input_frames": n_in, "frames_per_sample": len(required), "input_samples_per_s": samples / wall,
        "daemon_frames_received": b["frames"] - a["frames"], "daemon_ticks": b["ticks"] - a["ticks"],
        "cpu_s": cpu,
        "cpu_per_frame_us": {k: (cpu[k] / n_in * 1e6 if n_in else None) for k in ("daemon", "floor", "feeder")},
        "cpu_share": {k: cpu[k] / wall for k in cpu},
        "daemon_cpu_per_tick_us": cpu["daemon"] / len(ticks) * 1e6 if ticks else None,
        "feeder_cpu_per_sample_us": cpu["feeder"] / samples * 1e6 if samples else None,
        "valid_age_ms": {"max": max(ages) * 1e3 if ages else None, "over_max_age": sum(x > max_age for x in ages), "n": len(ages)},
        "catch_up": diag.get("catch_up"), "deadline_misses": diag.get("deadline_misses"),
        "receive_path": diag.get("receive_path"),
        "expired_at_send": diag.get("expired_at_send"), "valid_sent_late": diag.get("valid_sent_late"),
        "capture_drops": {"floor": e2e.capture_drops(floor_log), "status": e2e.capture_drops(status_log)},  # candump -d
        "feeder_alive": feeder_alive, "feeder": feeder_out, "daemon_exit": daemon_rc, "machine": os.uname().release,
        "cpus": os.cpu_count(), "recorder_process": bool(b["recorder_pids"]), "cpu_method": cpu_method,
    }
    if strace:
        res["syscalls"] = {}
        # per sample and per tick of the whole traced interval (attach to detach), not only the window
        (ta, ka), (tb, kb) = traced
        traced_samples = sum(1 for f in all_inputs if ta <= f.ts < tb) / max(1, len(required))
        for name, per, n in (("feeder", "sample", round(traced_samples)), ("daemon", "tick", kb - ka)):
            counts_ = _strace_counts(wd / f"{name}.strace")
            res["syscalls"][name] = {"per": per, "n": n, "total": sum(counts_.values()),
                                     "by_kind": {k: v / max(1, n) for k, v in sorted(counts_.items(), key=lambda kv: -kv[1]) if v >= max(1, n) // 20}}
    shutil.rmtree(wd, ignore_errors=True)
    return res


def table(r: dict[str, Any]) -> str:
    pf = r["cpu_per_frame_us"]
    ratio = pf["daemon"] / pf["floor"] if pf["daemon"] and pf["floor"] else float("nan")
    rows = [
        ("case", f"{r['profile']} CAN, {r['rate_hz']:g} Hz, {r['window_s']:.1f} s measured, recording {'on' if r['recording'] else 'off'}"
                 f"{', under strace' if r['strace'] else ''} ({r['machine']}, {r['cpus']} CPU)"),
        ("ticks (status frames)", f"{r['ticks']} of {r['ticks_expected']:.0f} slots"),
        ("valid ticks", f"{r['valid']} = {100 * r['valid_share']:.2f} %  (target >= 99 %)"),
        ("statuses", ", ".join(f"{k} {v}" for k, v in sorted(r["statuses"].items()))),
        ("sensor frames in window", f"{r['input_frames']} ({r['input_samples_per_s']:.1f} samples/s of {r['frames_per_sample']} frames from the feeder)"),
        ("CPU per frame, daemon", f"{pf['daemon']:.0f} us" + ("  (with its recorder child)" if r["recorder_process"] else "") if pf["daemon"] is not None else "-"),
        ("CPU per frame, candump", f"{pf['floor']:.0f} us  (the C floor)" if pf["floor"] is not None else "-"),
        ("daemon / candump", f"{ratio:.1f} x"),
        ("CPU measured by", r.get("cpu_method", "-")),
        ("CPU per tick, daemon", f"{r['daemon_cpu_per_tick_us']:.0f} us" if r["daemon_cpu_per_tick_us"] else "-"),
        ("CPU per sample, feeder", f"{r['feeder_cpu_per_sample_us']:.0f} us" if r["feeder_cpu_per_sample_us"] else "-"),
        ("CPU share of the window", ", ".join(f"{k} {100 * v:.0f} %" for k, v in r["cpu_share"].items())),
        ("frames the captures lost", f"{r['capture_drops']['floor']} (floor), {r['capture_drops']['status']} (status)"),
        ("valid pose age (max)", f"{r['valid_age_ms']['max']:.1f} ms, {r['valid_age_ms']['over_max_age']} over max_sample_age {r['max_sample_age_ms']:.1f} ms"
         if r["valid_age_ms"]["max"] is not None else "-"),
        ("daemon: expired at send; sent late", f"{r.get('expired_at_send')}; {r.get('valid_sent_late')}  (stale after the last check; valid, send ended past max_sample_age)"),
    ]
    for who, sc in (r.get("syscalls") or {}).items():
        kinds = ", ".join(f"{k} {v:.1f}" for k, v in sc["by_kind"].items())
        rows.append((f"syscalls per {sc['per']}, {who}", f"{sc['total'] / max(1, sc['n']):.1f} ({kinds}; {sc['n']} {sc['per']}s)"))
    w = max(len(k) for k, _ in rows)
    return "\n".join(f"| {k:<{w}} | {v} |" for k, v in rows)


@pytest.mark.parametrize("recording", RECORDING, ids=lambda r: "recording_on" if r else "recording_off")
@pytest.mark.parametrize("profile", PROFILES)
def test_daemon_at_rate_on_vcan_with_the_simulator_in_its_own_process(vcan_channel: str, profile: str, recording: bool,
                                                                      capsys: pytest.CaptureFixture[str]) -> None:
    rate = float(os.environ.get("HEXAPOSE_RATE_HZ", "200"))
    seconds = float(os.environ.get("HEXAPOSE_RATE_S", "10"))
    warmup = float(os.environ.get("HEXAPOSE_RATE_WARMUP_S", "5"))
    strace = os.environ.get("HEXAPOSE_RATE_STRACE", "") not in ("", "0")
    if strace and shutil.which("strace") is None:
        pytest.skip("HEXAPOSE_RATE_STRACE needs strace")
    phase = float(os.environ.get("HEXAPOSE_RATE_PHASE_S", "3"))
    r = measure(vcan_channel, rate, seconds, warmup, recording, profile == "fd", strace, phase)
    with capsys.disabled():
        print(f"\n{table(r)}\n", flush=True)
    out = os.environ.get("HEXAPOSE_RATE_OUT")
    if out:
        with open(out, "a") as fh:
            fh.write(json.dumps(r) + "\n")
    # what holds at any speed
    assert r["feeder_alive"], "the feeder ended inside the measured window"
    assert r["input_frames"] > 0 and r["daemon_frames_received"] > 0 and r["ticks"] > 0, r
    assert set(k for k, v in r["statuses"].items() if v) <= {"unique", "ambiguous", "stale", "no_data"}, r["statuses"]
    assert r["daemon_exit"] == 0
