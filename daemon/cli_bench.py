"""`hexapose bench [SUITE ...]`: every performance figure of the project.

Suites live in the package that owns the work and are listed in SUITES.  A
suite module exposes ``run(quick: bool) -> list[dict]``; each dict is one
figure with at least ``name`` (str), ``unit`` (str, e.g. "us", "poses/s",
"%"), ``median`` and ``p99`` (floats; for a throughput figure both may be the
same number), and optionally ``n`` (samples), ``target`` (str, e.g. "<= 100")
and ``note``.  Timings are wall-clock with time.perf_counter_ns unless a figure
says otherwise.  ``--quick`` uses tiny sizes (CI smoke test, no meaning as a
speed figure).
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import platform
import sys
import time
from pathlib import Path
from typing import Any

from hexapose.solvers.errors import HexaposeError

SUITES: dict[str, str] = {
    "solvers": "hexapose.solvers.bench_solvers",
    "codec": "hexapose.daemon.bench_codec",
    "daemon": "hexapose.daemon.bench_daemon",
    "record": "hexapose.replay.bench_record",
    "replay": "hexapose.replay.bench_replay",
}


def machine_info() -> dict[str, Any]:
    import numpy

    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        from importlib.metadata import version

        hexapose_version = version("hexapose")
    except Exception:
        hexapose_version = "unknown"
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "python": platform.python_version(),
        "numpy": numpy.__version__,
        "hexapose": hexapose_version,
        "platform": platform.platform(),
        "time": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }


def run_suites(names: list[str], quick: bool) -> dict[str, Any]:
    results: dict[str, Any] = {"machine": machine_info(), "quick": quick, "suites": {}}
    for name in names:
        module_name = SUITES[name]
        try:
            module = importlib.import_module(module_name)
        except ImportError as exc:
            raise HexaposeError(f"bench suite '{name}' is not available: {exc}") from exc
        results["suites"][name] = module.run(quick)
    return results


def format_table(results: dict[str, Any]) -> str:
    lines = []
    m = results["machine"]
    lines.append(f"machine: {m['cpu']}, {m['cores']} cores; Python {m['python']}, numpy {m['numpy']}; hexapose {m['hexapose']}")
    if results.get("quick"):
        lines.append("(--quick: tiny sizes, a smoke test, not a speed figure)")
    lines.append("")
    lines.append("| suite | figure | median | p99 | unit | target | n |")
    lines.append("| --- | --- | ---: | ---: | --- | --- | ---: |")
    for suite, figures in results["suites"].items():
        for f in figures:
            lines.append(
                f"| {suite} | {f['name']} | {_fmt(f['median'])} | {_fmt(f['p99'])} | {f['unit']} | {f.get('target', '')} | {f.get('n', '')} |"
            )
    return "\n".join(lines)


def _fmt(x: Any) -> str:
    if isinstance(x, (int, float)):
        if x == 0 or 0.01 <= abs(x) < 1e6:
            return f"{x:.3g}" if abs(x) < 100 else f"{x:,.0f}"
        return f"{x:.3g}"
    return str(x)


def compare(a: dict[str, Any], b: dict[str, Any]) -> str:
    lines = ["| suite | figure | A median | B median | B/A |", "| --- | --- | ---: | ---: | ---: |"]
    for suite, figs in b["suites"].items():
        old = {f["name"]: f for f in a["suites"].get(suite, [])}
        for f in figs:
            o = old.get(f["name"])
            if o is None:
                continue
            ratio = f["median"] / o["median"] if o["median"] else float("nan")
            lines.append(f"| {suite} | {f['name']} | {_fmt(o['median'])} | {_fmt(f['median'])} | {ratio:.3f} |")
    return "\n".join(lines)


def add_subparser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("bench", help="run benchmarks (median/p99), print a table and write JSON")
    p.add_argument("suites", nargs="*", choices=[*SUITES, "all"], default=["all"], metavar="SUITE", help=f"one or more of {', '.join(SUITES)}, all")
    p.add_argument("--quick", action="store_true", help="tiny sizes: a smoke test, not a speed figure")
    p.add_argument("--json", type=Path, metavar="FILE", help="write the results as JSON to FILE")
    p.add_argument("--compare", nargs=2, type=Path, metavar=("A.json", "B.json"), help="print B/A ratios of two result files and exit")
    p.set_defaults(func=_do_bench)


def _do_bench(args: argparse.Namespace) -> int:
    if args.compare:
        a, b = (json.loads(Path(x).read_text()) for x in args.compare)
        print(compare(a, b))
        return 0
    names = list(SUITES) if (not args.suites or "all" in args.suites) else list(dict.fromkeys(args.suites))
    results = run_suites(names, args.quick)
    print(format_table(results))
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))
        print(f"\nwrote {args.json}", file=sys.stderr)
    return 0
