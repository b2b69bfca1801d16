"""`hexapose bench replay`: offline speed of `replay solve` and `replay recover`.

Figures:
- replay solve, 500 Hz log: a synthetic log written through the Recorder the
  way the daemon writes it (general-6-6, four_angles via auto, 5 input frames
  per sample, 20 s; ``--quick``: 1 s), then :func:`hexapose.replay.resolve.resolve`
  (decode, assemble, batch solve, match and compare with every recorded pose);
  figure = seconds of log per second of wall clock (median of 3 runs).  The
  note gives the share spent in ``solve_batch`` itself.
- replay solve without the solver: the same minus the time of solve_batch.
- the same 500 Hz run written in the JSON encoding of hexapose <= 0.1 (one
  JSON message per frame and record), re-solved the same way (the ratio row).
- log size at 1 kHz CAN FD (GB per hour): a synthetic daemon-like log (input
  frames, the pose and status frames sent each tick, the tick decisions, 20 s;
  ``--quick``: 1 s) in the compact encoding and in the JSON one, file bytes
  per second of log x 3600; and ``replay solve`` speed on the compact one (and without
  the time of solve_batch).
- recover: a cut-off frames-only log (1,000,000 frames, ~30 MB; ``--quick``:
  20,000) rewritten into an indexed file, MB of input per second.
"""

from __future__ import annotations

import gc
import os
import tempfile
import time
from typing import Any

import numpy as np


def _solve_speed(seconds: float, runs: int = 3, *, rate: float = 500.0, fd: bool = False, encoding: str = "compact") -> dict[str, Any]:
    from hexapose.replay import resolve as R
    from hexapose.replay.logread import Log
    from hexapose.replay.synth import make_log

    with tempfile.TemporaryDirectory() as d:
        path, stand, samples = make_log(d, seconds=seconds, rate=rate, seed=1, fd=fd, encoding=encoding)
        size = os.path.getsize(path)
        # the log is on disk: drop the writer's 10^5 objects (the samples' can.Message frames) so
        # that the collector's walks over them are not counted as replay time
        del samples
        speeds, solver_share, without = [], [], []
        for _ in range(runs):
            gc.collect()
            orig = R.solve_sets
            spent = [0.0]

            def timed(*a: Any, **k: Any) -> Any:
                t = time.perf_counter()
                try:
                    return orig(*a, **k)
                finally:
                    spent[0] += time.perf_counter() - t

            R.solve_sets = timed  # type: ignore[assignment]
            try:
                with Log(path) as log:
                    t0 = time.perf_counter()
                    rep = R.resolve(log)
                    dt = time.perf_counter() - t0
            finally:
                R.solve_sets = orig  # type: ignore[assignment]
            d_ = rep.differences()
            assert rep.unmatched == 0 and len(rep.matched) == stand.solved and max(d_["per_axis"].values()) < 1e-9, (rep.unmatched, d_)
            speeds.append(seconds / dt)
            solver_share.append(spent[0] / dt)
            without.append(seconds / max(1e-9, dt - spent[0]))
    return {"speed": speeds, "share": solver_share, "without": without, "sets": stand.solved, "gb_per_hour": size / seconds * 3600 / 1e9}


def _recover_speed(n_frames: int) -> dict[str, Any]:
    import can

    from hexapose.replay.recorder import Recorder
    from hexapose.replay.recover import recover

    with tempfile.TemporaryDirectory() as d:
        rec = Recorder(d, queue_size=n_frames + 10, fsync=False, rotate_bytes=None, rotate_seconds=None, chunk_seconds=0.05).start()
        frames = [can.Message(timestamp=1.7e9 + i * 5e-5, arbitration_id=0x100 + i % 5, data=os.urandom(8)) for i in range(1000)]
        for i in range(n_frames):
            m = frames[i % 1000]
            rec.frame_in(m, 1_700_000_000_000_000_000 + i * 50_000)
        rec.close()
        src = rec.files[0]
        size = os.path.getsize(src)
        cut = os.path.join(d, "cut.mcap")
        with open(src, "rb") as f, open(cut, "wb") as g:
            g.write(f.read(int(size * 0.97)))  # the footer and the last chunk are gone
        times = []
        for _ in range(3):
            out = os.path.join(d, "fixed.mcap")
            t0 = time.perf_counter()
            res = recover(cut, out)
            times.append(time.perf_counter() - t0)
            os.unlink(out)
    cut_size = int(size * 0.97)
    return {"mb_s": [cut_size / 1e6 / t for t in times], "size": cut_size, "messages": res.messages}


def run(quick: bool) -> list[dict[str, Any]]:
    out: list[dict[str, Any]] = []
    seconds = 1.0 if quick else 20.0
    r = _solve_speed(seconds, runs=1 if quick else 3)
    out.append({
        "name": "replay solve, 500 Hz log (x real time)", "unit": "x", "median": float(np.median(r["speed"])), "p99": float(np.min(r["speed"])), "n": len(r["speed"]),
        "target": ">= 200", "note": f"{seconds:g} s log, {r['sets']} poses; solve_batch takes {100 * float(np.median(r['share'])):.0f} % of the time (p99 column: slowest run)",
    })
    out.append({"name": "replay solve without the solver (x real time)", "unit": "x", "median": float(np.median(r["without"])), "p99": float(np.min(r["without"])), "n": len(r["without"])})
    rj = _solve_speed(seconds, runs=1 if quick else 3, encoding="json")
    out.append({
        "name": "replay solve, 500 Hz log, JSON encoding (x real time)", "unit": "x", "median": float(np.median(rj["speed"])), "p99": float(np.min(rj["speed"])), "n": len(rj["speed"]),
        "note": "the same run written as one JSON message per frame and record (logs of hexapose <= 0.1)",
    })
    fd = _solve_speed(seconds, runs=1 if quick else 3, rate=1000.0, fd=True)
    fdj = _solve_speed(seconds, runs=1, rate=1000.0, fd=True, encoding="json")
    out.append({
        "name": "log size, 1 kHz CAN FD (GB per hour)", "unit": "GB/h", "median": fd["gb_per_hour"], "p99": fd["gb_per_hour"], "n": 1,
        "target": "<= 0.3", "baseline": "log size, 1 kHz CAN FD, JSON encoding (GB per hour)",
        "note": f"compact encoding, every raw frame kept: {seconds:g} s synthetic daemon-like log (input frames, pose and status frames, tick decisions) x 3600 / {seconds:g}",
    })
    out.append({"name": "log size, 1 kHz CAN FD, JSON encoding (GB per hour)", "unit": "GB/h", "median": fdj["gb_per_hour"], "p99": fdj["gb_per_hour"], "n": 1, "note": "the same run in the JSON encoding of hexapose <= 0.1"})
    out.append({
        "name": "replay solve, 1 kHz CAN FD compact log (x real time)", "unit": "x", "median": float(np.median(fd["speed"])), "p99": float(np.min(fd["speed"])), "n": len(fd["speed"]),
        "target": ">= 200", "note": f"{seconds:g} s log, {fd['sets']} poses; solve_batch takes {100 * float(np.median(fd['share'])):.0f} % of the time (p99 column: slowest run)",
    })
    out.append({"name": "replay solve without the solver, 1 kHz CAN FD compact log (x real time)", "unit": "x", "median": float(np.median(fd["without"])), "p99": float(np.min(fd["without"])), "n": len(fd["without"])})
    rr = _recover_speed(20_000 if quick else 1_000_000)
    out.append({
        "name": "recover (MB/s of input)", "unit": "MB/s", "median": float(np.median(rr["mb_s"])), "p99": float(np.min(rr["mb_s"])), "n": len(rr["mb_s"]),
        "target": ">= 50", "note": f"{rr['size'] / 1e6:.1f} MB cut-off file, {rr['messages']:,} messages saved",
    })
    return out
