"""`hexapose bench fleet`: how `hexapose fleet` scales with Dask workers on this machine.

Figures (wall clock, the local cluster started before the clock and warmed up
with one task per worker):
- fleet solve, 1 worker / 2 workers (logs per second): ``fleet.solve_log`` over
  20 one-minute 500 Hz logs (copies of one synthetic log with distinct names;
  ``--quick``: 4 logs of 2 s), the heaviest per-log job (decode, assemble,
  batch solve, compare);
- fleet summary, 1 / 2 workers (logs per second): ``fleet.summarize_log`` over the
  same logs (compact encoding: the file's scan, ``replay info``'s record times and the
  Ticks columns, read and decompressed; no re-solve);
- the speed-ups 2 workers / 1 worker, as ratios of the figures of the same run.
"""

from __future__ import annotations

import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

from hexapose.daemon import fleet


def _speed(job: Any, paths: list[str], workers: int, runs: int) -> list[float]:
    with fleet.client(workers=workers) as c:
        fleet.run(job, paths[:workers], dask_client=c)  # warm up: imports and the first file reads on every worker
        out = []
        for _ in range(runs):
            t0 = time.perf_counter()
            rows = fleet.run(job, paths, dask_client=c)
            dt = time.perf_counter() - t0
            failed = [r for r in rows if not r["ok"]]
            if failed:
                raise RuntimeError(f"bench fleet: {failed[0]['log']}: {failed[0]['error']}")
            out.append(len(paths) / dt)
    return out


def run(quick: bool) -> list[dict[str, Any]]:
    from hexapose.replay.synth import make_log

    n_logs, seconds, runs = (4, 2.0, 1) if quick else (20, 60.0, 3)
    out: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory() as d:
        src, _stand, samples = make_log(Path(d) / "src", seconds=seconds, rate=500.0, seed=3)
        del samples
        paths = []
        for i in range(n_logs):
            dst = Path(d) / f"machine-{i:02d}.mcap"
            shutil.copyfile(src, dst)
            paths.append(str(dst))
        size_mb = Path(src).stat().st_size / 1e6
        for label, job in (("solve", fleet.solve_log), ("summary", fleet.summarize_log)):
            speeds = {w: _speed(job, paths, w, runs) for w in (1, 2)}
            med = {w: sorted(v)[len(v) // 2] for w, v in speeds.items()}
            for w in (1, 2):
                out.append({
                    "name": f"fleet {label}, {w} worker{'s' if w > 1 else ''} (logs/s)", "unit": "logs/s", "median": med[w], "p99": min(speeds[w]), "n": runs,
                    "note": f"{n_logs} logs of {seconds:g} s at 500 Hz ({size_mb:.1f} MB each); p99 column: slowest run",
                })
            out.append({
                "name": f"fleet {label}, speed-up 2 workers / 1", "unit": "x", "median": med[2] / med[1], "p99": min(speeds[2]) / max(speeds[1]), "n": runs,
                "target": ">= 1.7" if label == "solve" else "", "note": "ratio of the two figures above (same run, same logs)",
            })
    return out
