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
process, over wall time: loop, recorder and status together), stale ticks.  ``quick``: 2 s per rate.
"""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path
from typing import Any


def _scenario(rate: float, fd: bool, duration: float) -> dict[str, Any]:
    from .cli_demo import run_demo

    logs = Path(tempfile.mkdtemp(prefix="hexapose-bench-"))
    try:
        return run_demo(duration=duration, rate=rate, fd=fd, record=True, logs=logs, consumer=False)
    finally:
        shutil.rmtree(logs, ignore_errors=True)


def run(quick: bool) -> list[dict[str, Any]]:
    duration = 2.0 if quick else 60.0
    out: list[dict[str, Any]] = []
    for rate, fd, miss_target in ((500.0, False, "0"), (1000.0, True, "< 0.1 %")):
        s = _scenario(rate, fd, duration)
        tag = f"{rate:g} Hz"
        ticks = max(1, s["ticks"])
        rec = s["recorder"]
        note = (
            f"{s['transport']}, simulator thread in-process, recording {rec.get('state')} "
            f"({rec.get('dropped', 0)} dropped), {duration:g} s, {s['ticks']} ticks"
        )
        lat = s["latency_ms"]
        cpu = s["tick_cpu_ms"]  # the daemon's sliding window: the last 4096 ticks
        daemon_cpu_s = s["process_cpu_s"] - (s["sim_cpu_s"] if s["sim_cpu_s"] == s["sim_cpu_s"] else 0.0) + s["recorder_process_cpu_s"]
        per_tick_all_us = 1e6 * daemon_cpu_s / ticks
        out += [
            {"name": f"{tag} deadline misses", "unit": "ticks", "median": s["deadline_misses"], "p99": s["deadline_misses"],
             "n": ticks, "target": miss_target if miss_target == "0" else "< 0.1 % of ticks", "note": note},
            {"name": f"{tag} deadline misses", "unit": "% of ticks", "median": 100.0 * s["deadline_misses"] / ticks,
             "p99": 100.0 * s["deadline_misses"] / ticks, "n": ticks, "target": "0" if rate == 500 else "< 0.1",
             "note": note + "; by cause: {late_start} started after their slot ended (data read late), {overrun} ran past it".format(**s["deadline_misses_by_cause"])},
            {"name": f"{tag} wake-up: set complete -> tick start", "unit": "ms", "median": s["wake_ms"]["p50"], "p99": s["wake_ms"]["p99"], "n": s["wake_ms"]["n"],
             "note": "newest input frame's bus timestamp to the start of the tick that solves it (last 4096 fresh ticks); "
                     f"max {s['wake_ms']['max']} ms" if s["wake_ms"]["max"] is None else f"newest input frame's bus timestamp to the start of the tick that solves it (last 4096 fresh ticks); max {s['wake_ms']['max']:.3f} ms"},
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
    return out
