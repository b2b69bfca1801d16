"""`hexapose bench calibrate`: time and memory of :func:`hexapose.solvers.calibrate.calibrate`.

The machine: general-6-6 with its two instrumented legs (t1, t2 on legs 1 and
2) plus three passive legs, so that every parameter family is fitted
(base and platform joints, length offsets, encoder zero offsets, encoder axes,
passive legs' joints and offsets).  As built it differs from its drawing by
joint errors of 0.5 mm (1 sigma), length offsets of 0.5 mm and encoder zero
offsets of 2 mrad; 1 um length noise, 17-bit encoders; random reachable poses
over the workspace box (:func:`hexapose.solvers.calibrate.synthetic_machine`
and :func:`~hexapose.solvers.calibrate.synthetic_sets`).

Each size runs in a fresh subprocess, so its peak resident set size is the
calibration's own, plus the interpreter and numpy (shown separately as
"before").  The peak is the process's ``VmHWM`` (its address space since
``exec``): Linux keeps a forked and exec'd child's ``ru_maxrss`` at least at the
parent's size when it forked, which inside ``bench all`` is the other suites'
memory.

Figures:
- calibrate 2,000 sets, every family: wall time (median and slowest of 3 runs;
  target <= 30 s) and peak RSS (target <= 500 MB);
- the same run's process CPU time (all threads), which other jobs on the
  machine do not inflate;
- time for 500, 1,000, 2,000, 4,000 and 8,000 sets (one run each); linearity
  as the CPU time per set at 8,000 over that at 500 (1 = linear; the wall
  time ratio in the note) and the slope of log(CPU time) over log(sets);
- the peak RSS calibrate() adds, per 1,000 sets.
``--quick``: 100 and 200 sets, one run each.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from typing import Any, Sequence

import numpy as np

from hexapose.solvers.geometry import Geometry

SIZES = (500, 1000, 2000, 4000, 8000)
QUICK_SIZES = (100, 200)
TARGET_N = 2000


def bench_geometry() -> Geometry:
    """general-6-6 with three passive legs added (joints between the actuated ones)."""
    g = Geometry.example("general-6-6")
    d = g.to_dict()
    d["name"] = "general-6-6+3-passive"
    d["passive_leg"] = []
    for k in range(3):
        a, b = math.radians(60 + 120 * k), math.radians(120 * k)
        d["passive_leg"].append({
            "base": [0.5 * math.cos(a), 0.5 * math.sin(a), 0.0],
            "platform": [0.3 * math.cos(b), 0.3 * math.sin(b), 0.0],
            "min_length": 0.3,
            "max_length": 1.3,
        })
    return Geometry.from_dict(d, source="bench")


def peak_rss_mb() -> float:
    """Peak resident set size of this process's address space (MB): ``VmHWM`` of
    ``/proc/self/status``, else ``ru_maxrss`` (which a forked child inherits from its parent)."""
    try:
        with open("/proc/self/status", encoding="ascii") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024  # kB
    except OSError:
        pass
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _child(n: int, seed: int) -> dict[str, Any]:
    """One calibration of n sets, every family (runs in the subprocess)."""
    import time

    from hexapose.solvers.calibrate import PARAM_FAMILIES, calibrate, synthetic_machine, synthetic_sets

    nominal = bench_geometry()
    truth = synthetic_machine(nominal, seed)
    sets, _, _ = synthetic_sets(truth, n, seed + 1)
    before = peak_rss_mb()
    t0, c0 = time.perf_counter(), time.process_time()
    cal = calibrate(nominal, sets, params=PARAM_FAMILIES, seed=seed)
    dt, cpu = time.perf_counter() - t0, time.process_time() - c0
    peak = peak_rss_mb()
    rep = cal.report
    return {"n": n, "seconds": dt, "cpu_seconds": cpu, "rss_mb": peak, "rss_before_mb": before, "iterations": rep["fit"]["iterations"],
            "parameters": rep["observability"]["free_parameters"], "families": rep["families"], "chi2_dof": rep["fit"]["chi2_dof"]}


def _run_child(n: int, seed: int) -> dict[str, Any]:
    code = f"import json; from hexapose.daemon.bench.calibrate import _child; print(json.dumps(_child({n}, {seed})))"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env={**os.environ, "PYTHONHASHSEED": "0"})
    if r.returncode != 0:
        raise RuntimeError(f"bench calibrate: the {n}-set run failed: {r.stderr.strip().splitlines()[-1] if r.stderr.strip() else r.returncode}")
    return dict(json.loads(r.stdout.strip().splitlines()[-1]))


def scaling(runs: Sequence[dict[str, Any]], key: str = "seconds") -> tuple[float, float]:
    """(time per set at the largest size / at the smallest, slope of log time over log sets), time = runs[key]."""
    ns = np.array([r["n"] for r in runs], float)
    ts = np.array([r[key] for r in runs], float)
    i, j = int(np.argmin(ns)), int(np.argmax(ns))
    ratio = (ts[j] / ns[j]) / (ts[i] / ns[i])
    slope = float(np.polyfit(np.log(ns), np.log(ts), 1)[0]) if len(ns) > 1 else math.nan
    return float(ratio), slope


def run(quick: bool) -> list[dict[str, Any]]:
    sizes = QUICK_SIZES if quick else SIZES
    target_n = QUICK_SIZES[-1] if quick else TARGET_N
    series = [_run_child(n, seed=1) for n in sizes]
    at = next(r for r in series if r["n"] == target_n)
    repeats = [at] + ([] if quick else [_run_child(target_n, seed=1) for _ in range(2)])
    times = [r["seconds"] for r in repeats]
    cpus = [r["cpu_seconds"] for r in repeats]
    rss = [r["rss_mb"] for r in repeats]
    out: list[dict[str, Any]] = [
        {
            "name": f"calibrate {target_n} sets, every family", "unit": "s", "median": float(np.median(times)), "p99": float(max(times)), "n": len(times),
            "target": "<= 30", "note": f"{at['parameters']} parameters of {', '.join(at['families'])}; {at['iterations']} iterations, chi2/dof {at['chi2_dof']:.2f}; general-6-6 + 3 passive legs (p99 column: slowest run)",
        },
        {
            "name": f"calibrate {target_n} sets, every family, CPU time", "unit": "s", "median": float(np.median(cpus)), "p99": float(max(cpus)), "n": len(cpus),
            "note": "process CPU time (all threads): what the wall time is on an otherwise idle core",
        },
        {
            "name": f"calibrate {target_n} sets, peak RSS", "unit": "MB", "median": float(np.median(rss)), "p99": float(max(rss)), "n": len(rss),
            "target": "<= 500", "note": f"whole process; {at['rss_before_mb']:.0f} MB before calibrate() (interpreter, numpy, the sets)",
        },
    ]
    for r in series:
        out.append({"name": f"calibrate {r['n']} sets", "unit": "s", "median": r["seconds"], "p99": r["seconds"], "n": 1,
                    "note": f"{r['seconds'] / r['n'] * 1e3:.2f} ms/set wall, CPU {r['cpu_seconds']:.2f} s, {r['iterations']} iterations, peak RSS {r['rss_mb']:.0f} MB"})
    ratio, slope = scaling(series)
    cratio, cslope = scaling(series, "cpu_seconds")
    span = f"{sizes[-1]} / at {sizes[0]} sets"
    out.append({"name": f"CPU time per set at {span}", "unit": "x", "median": cratio, "p99": cratio, "n": 1, "target": "about 1 (linear)",
                "note": f"wall time per set: {ratio:.2f}x (includes the other jobs of the machine)"})
    out.append({"name": "growth exponent of CPU time over sets", "unit": "", "median": cslope, "p99": cslope, "n": len(series), "target": "about 1 (linear)",
                "note": "slope of log(CPU s) against log(sets) over " + ", ".join(str(n) for n in sizes) + f"; of the wall time: {slope:.2f}"})
    rss = [r["rss_mb"] - r["rss_before_mb"] for r in series]
    out.append({"name": f"peak RSS above the start, per 1000 sets at {sizes[-1]}", "unit": "MB", "median": rss[-1] / sizes[-1] * 1000, "p99": rss[-1] / sizes[-1] * 1000, "n": 1,
                "note": "added by calibrate(): " + ", ".join(f"{n}: {x:.0f} MB" for n, x in zip(sizes, rss))})
    return out
