"""`hexapose status [--json] [--watch] [--socket PATH]`: ask a running daemon.

Exit codes (for scripts and monitoring):

- 0: the daemon is running and its pose is valid;
- 2: the daemon is running but its pose is not valid (stale, no data, inconsistent, ...);
- 3: no daemon answers on the socket (not running, or no permission);
- 4: something answered but not with a status document.

(1 stays the generic ``error: ...`` of every hexapose command, usage errors
included; the table of every code is :mod:`hexapose.daemon.cli.exitcodes`.)
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time

from hexapose.daemon.status import NotRunning, default_socket_path, query

from .args import positive_float
from .exitcodes import EXIT_OK as EXIT_VALID
from .exitcodes import EXIT_STATUS_BAD_REPLY as EXIT_BAD_REPLY
from .exitcodes import EXIT_STATUS_INVALID as EXIT_INVALID
from .exitcodes import EXIT_STATUS_NOT_RUNNING as EXIT_NOT_RUNNING

TYPE_CHECKING = False  # typing.TYPE_CHECKING without importing typing: `hexapose status` is kept light
if TYPE_CHECKING:
    from typing import Any


def add_subparser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser(
        "status",
        help="show a running daemon's status (exit 0 valid pose, 2 invalid pose, 3 not running, 4 bad reply)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--socket", default=None, metavar="PATH", help=f"status socket (default {default_socket_path()})")
    p.add_argument("--json", action="store_true", help="print the raw JSON document")
    p.add_argument("--watch", nargs="?", const=1.0, type=positive_float, metavar="S", help="refresh every S seconds (default 1) until Ctrl-C")
    p.add_argument("--timeout", type=positive_float, default=2.0, metavar="S", help="give up after S seconds (default 2)")
    p.set_defaults(func=_do_status)


def fetch(path: str, timeout: float) -> tuple[int, dict[str, Any] | None, str]:
    """(exit code, document or None, message)."""
    try:
        doc = query(path, timeout)
    except NotRunning as exc:
        return EXIT_NOT_RUNNING, None, str(exc)
    except (ValueError, UnicodeDecodeError) as exc:
        return EXIT_BAD_REPLY, None, f"{path}: not a hexapose status document ({exc})"
    if "valid" not in doc or "diagnostics" not in doc:
        return EXIT_BAD_REPLY, None, f"{path}: not a hexapose status document (keys {sorted(doc)[:6]})"
    return (EXIT_VALID if doc["valid"] else EXIT_INVALID), doc, ""


def _do_status(args: argparse.Namespace) -> int:
    path = args.socket or default_socket_path()
    code = EXIT_NOT_RUNNING
    try:
        while True:
            code, doc, msg = fetch(path, args.timeout)
            if args.watch and not args.json and sys.stdout.isatty():
                sys.stdout.write("\x1b[H\x1b[2J")
            if doc is None:
                print(msg, file=sys.stderr if not args.watch else sys.stdout)
            elif args.json:
                print(json.dumps(doc, indent=None if args.watch else 2))
            else:
                print(format_status(doc))
            sys.stdout.flush()
            if not args.watch:
                return code
            time.sleep(args.watch)
    except KeyboardInterrupt:  # --watch ends with Ctrl-C: the exit code of the last poll
        return code


def _ms(s: dict[str, Any] | None) -> str:
    if not s or s.get("p50") is None:
        return "-"
    return f"p50 {s['p50']:.3f}  p99 {s['p99']:.3f}  max {s['max']:.3f} ms  (n {s['n']})"


def _dur(s: float) -> str:
    s = int(s)
    h, rem = divmod(s, 3600)
    m, sec = divmod(rem, 60)
    return f"{h}h{m:02d}m{sec:02d}s" if h else f"{m}m{sec:02d}s"


def format_status(doc: dict[str, Any]) -> str:
    """A readable table of the status document."""
    d = doc["diagnostics"]
    cfg = doc.get("config", {})
    bus = cfg.get("bus", {})
    last = doc.get("last") or {}
    rows: list[tuple[str, str]] = []
    rows.append(("daemon", f"hexapose {doc.get('hexapose', '?')}  pid {doc.get('pid', '?')}  up {_dur(doc.get('uptime_s', 0))}"))
    rows.append(
        (
            "config",
            f"{cfg.get('source', '?')}: {bus.get('interface') or '?'}:{bus.get('channel') or '?'}{' fd' if bus.get('fd') else ''}, "
            f"{cfg.get('loop', {}).get('rate_hz', '?')} Hz, geometry {cfg.get('geometry', {}).get('name', '?')}, "
            f"method {cfg.get('solver', {}).get('method', '?')}",
        )
    )
    valid = "VALID" if doc.get("valid") else "INVALID"
    flag = " (continuity)" if last.get("continuity") else ""
    age = last.get("age_ms")
    rows.append(
        (
            "pose",
            f"{valid}  status {last.get('status', '-')}{flag}  method {last.get('method') or '-'}  sample {last.get('sample')}"
            + (f"  age {age:.2f} ms" if isinstance(age, (int, float)) else ""),
        )
    )
    pose = last.get("pose")
    if pose:
        p = pose["position"]
        q = pose["quaternion"]
        rows.append(("position", "  ".join(f"{n} {v:+.6f}" for n, v in zip("xyz", p)) + " m"))
        rows.append(("quaternion", "  ".join(f"{n} {v:+.7f}" for n, v in zip("wxyz", q))))
    if last.get("message"):
        rows.append(("message", str(last["message"])))
    if last.get("worst"):
        rows.append(("worst", str(last["worst"])))
    gm = d.get("geometry_mismatch") or {}
    if gm.get("mismatch"):  # instead of a worst sensor: the way out is calibration
        rows.append(("GEOMETRY", str(gm.get("message") or "the geometry does not match the machine: run hexapose calibrate")))
    rows.append(
        (
            "loop",
            f"{d['ticks']} ticks ({d.get('rate_achieved_hz', 0):.1f} Hz), {d['deadline_misses']} deadline misses, "
            f"{d['skipped_slots']} skipped, {d['stale_ticks']} stale, {d['no_data_ticks']} no data",
        )
    )
    rows.append(("statuses", ", ".join(f"{k} {v}" for k, v in sorted(d.get("status_counts", {}).items())) or "-"))
    rows.append(("latency", _ms(d.get("latency_ms"))))
    rows.append(("solve time", _ms(d.get("solve_time_ms"))))
    rows.append(("jitter", _ms(d.get("jitter_ms"))))
    rows.append(("tick cpu", _ms(d.get("tick_cpu_ms"))))
    f = d["frames"]
    ss = d["sample_sets"]
    rows.append(
        (
            "frames",
            f"received {f['received']}, sent {f['sent']}, rejected {f['rejected']}, late {f['late']}, send errors {f['send_errors']}",
        )
    )
    for aid, reasons in sorted(f.get("rejected_by_id", {}).items()):
        rows.append(("  rejected", f"{aid}: " + ", ".join(f"{r} {n}" for r, n in sorted(reasons.items()))))
    rows.append(("sample sets", f"coherent {ss['coherent']}, abandoned {ss['abandoned']}, resyncs {ss['resyncs']}"))
    b = d["bus"]
    rows.append(
        (
            "bus",
            f"{b['state']}, error frames {b['error_frames']}, failures {b['failures']}, opens {b['opens']}"
            + (f", last error: {b['last_error']}" if b.get("last_error") else ""),
        )
    )
    r = doc.get("recorder") or {}
    if r.get("state") == "off":
        rows.append(("recorder", "off"))
    else:
        rows.append(
            (
                "recorder",
                f"{r.get('state')}  {r.get('file') or '-'}  written {r.get('written', 0)}  dropped {r.get('dropped', 0)}"
                + (f"  error: {r['error']}" if r.get("error") else ""),
            )
        )
    if doc.get("recording_error"):
        rows.append(("RECORDING", f"{doc['recording_error']}" + ("  (required: the daemon stops)" if doc.get("recording_required") else "")))
    w = d.get("watchdog", {})
    if w.get("interval_s"):
        rows.append(("watchdog", f"every {w['interval_s']:.3g} s, {w.get('sent', 0)} notify datagrams"))
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"{k:<{width}}  {v}" for k, v in rows)


def _finite(x: Any) -> bool:
    return isinstance(x, (int, float)) and math.isfinite(x)
