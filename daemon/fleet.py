"""A fleet of logs on Dask: one task per log (``hexapose fleet summary|solve|export|calibrate``;
``calibrate``: one task per machine and day).

Each per-log job below is a plain function of a file path (and a few options)
that returns a JSON-able dict; :func:`run` maps one of them over many logs on a
Dask cluster (``distributed``): by default a local cluster of worker processes
on this machine bound to 127.0.0.1 (nothing to set up), or an existing cluster
given by its scheduler address.  A job that fails returns ``{"ok": False,
"error": ...}`` for its log and the others go on.  The workers need hexapose
installed (the same version) and read the log files themselves, so on a
cluster the paths must be visible to every worker (a shared file system or
object store mount).

Machine and day of a log: the ``hostname`` the daemon wrote into the log's
metadata (else the geometry's name) and the UTC day of its first message.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import math
import os
import uuid
from collections import Counter
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Sequence

import numpy as np

from hexapose.replay import format as fmt
from hexapose.replay.info import log_info
from hexapose.replay.logread import Log, message_bodies
from hexapose.replay.scan import LogError
from hexapose.solvers.errors import HexaposeError

#: Length of a window of the residual level over time, s.
LEVEL_WINDOW_S = 60.0


def machine_of(log: Log) -> str:
    """The machine a log comes from: its recorded hostname, else its geometry's name."""
    name = (log.info.get("hostname") or log.info.get("geometry_name") or "unknown").strip()
    # A partition directory name: keep it to a safe alphabet.
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name) or "unknown"


def day_of(t_ns: int) -> str:
    """UTC day (YYYY-MM-DD) of a time in ns since the Unix epoch."""
    return _dt.datetime.fromtimestamp(t_ns / 1e9, tz=_dt.timezone.utc).strftime("%Y-%m-%d")


def _guard(fn: Callable[..., dict[str, Any]]) -> Callable[..., dict[str, Any]]:
    """Turn the expected failures of one log into a result row, so one bad log never stops the others."""

    def job(path: Any, *args: Any, **kwargs: Any) -> dict[str, Any]:
        try:
            out = fn(path, *args, **kwargs)
            return {"log": path if isinstance(path, str) else ", ".join(path), "ok": True, **out}
        except (HexaposeError, OSError, ValueError, KeyError) as exc:
            return {"log": path if isinstance(path, str) else ", ".join(path), "ok": False, "error": f"{type(exc).__name__}: {exc}" if not isinstance(exc, HexaposeError) else str(exc)}

    job.__name__ = fn.__name__
    job.__qualname__ = fn.__qualname__
    job.__doc__ = fn.__doc__
    return job


def _summary(path: str, gap_s: float = 0.1) -> dict[str, Any]:
    """Machine, duration, statuses, drops, gaps, worst sensor and the residual level over time of one log.

    A compact log is summarised from its Ticks columns (numpy, a batch of chunks at a time); a JSON log
    from its solution records.  Both give the same figures for the same ticks (the compact
    cost is a float32: the residual level agrees to about 1e-7)."""
    with Log(path) as log:
        info = log_info(log, gap_s=gap_s)
        machine = machine_of(log)
        t0 = info["start_ns"]
        if log.is_compact(fmt.TOPIC_SOLUTION):
            ticks = _TickTally(t0)
            for cols in _tick_batches(log):
                ticks.add(cols)
            tally = ticks.result()
        else:
            tally = _tally_records(log.json_messages(fmt.TOPIC_SOLUTION), t0)
    worst: Counter[str] = tally["worst"]
    return {
        "machine": machine,
        "day": day_of(t0) if t0 else None,
        "start_ns": t0,
        "duration_s": info["duration_s"],
        "ticks": tally["ticks"],
        "valid": tally["valid"],
        "statuses": dict(tally["statuses"]),
        "drops": info["drops"],
        "gaps": sum(g["count"] for g in info["gaps"].values()),
        "largest_gap_s": max((g["largest_s"] for g in info["gaps"].values()), default=0.0),
        "finished": info["finished"],
        "bad_chunks": info["bad_chunks"],
        "worst_sensor": worst.most_common(1)[0][0] if worst else None,
        "worst_counts": dict(worst),
        "residual_level": tally["level"],
    }


def _levels(windows: dict[int, list[np.ndarray]]) -> list[dict[str, Any]]:
    """The residual level over time: per window of LEVEL_WINDOW_S, the median chi2 / dof of its fresh solves."""
    out = []
    for k in sorted(windows):
        v = np.concatenate(windows[k])
        out.append({"t_s": k * LEVEL_WINDOW_S, "chi2_dof_median": float(np.median(v)), "solves": int(len(v))})
    return out


def _tally_records(sols: list[tuple[int, dict[str, Any]]], t0: int) -> dict[str, Any]:
    """Ticks, valid, statuses, worst-sensor counts and residual level of solution records (JSON logs)."""
    statuses = Counter(str(r.get("status")) for _, r in sols)
    valid = sum(1 for _, r in sols if r.get("valid"))
    worst = Counter(w for _, r in sols if (w := (r.get("solution") or {}).get("worst")))
    # Residual level: the median of cost / dof (chi2 per degree of freedom) of fresh solves per window.
    windows: dict[int, list[float]] = {}
    for t, r in sols:
        sol = r.get("solution") or {}
        cost = sol.get("cost")
        dof = max(1, fmt.solution_dof(sol) or 0)
        if r.get("fresh") and cost is not None and math.isfinite(float(cost)):
            windows.setdefault(int((t - t0) / 1e9 // LEVEL_WINDOW_S), []).append(float(cost) / dof)
    level = _levels({k: [np.asarray(v)] for k, v in windows.items()})
    return {"ticks": len(sols), "valid": valid, "statuses": statuses, "worst": worst, "level": level}


def _tick_batches(log: Log, rows: int = 1 << 16) -> Iterator[dict[str, np.ndarray]]:
    """The ticks of a compact /hexapose/solution as columns (:data:`fmt.TICK_COLUMNS`, either
    layout), in file order, in batches of the blocks of whole chunks holding about `rows`
    ticks: memory for a batch whatever the log's length, and numpy's per-call cost spread over
    many blocks (a chunk holds 0.25 s of ticks)."""
    cid = log.channel_id(fmt.TOPIC_SOLUTION)
    if cid is None:
        return
    chunks = [c for c in log.scan.chunks if c.index.get(cid) is not None]
    blocks: list[dict[str, np.ndarray]] = []
    held = 0
    for c, data in log.scan.buffers(chunks):
        for t, body in message_bodies(data, c.index[cid]):
            try:
                b = fmt.decode_ticks_block(body)  # copies: the chunk buffer is reused
            except ValueError as exc:
                raise LogError(f"{log.path}: chunk at {c.start}: malformed tick block at {t} ns: {exc}") from exc
            blocks.append(b)
            held += len(b["t_ns"])
        if held >= rows:
            yield {k: np.concatenate([b[k] for b in blocks]) for k, _ in fmt.TICK_COLUMNS}
            blocks, held = [], 0
    if blocks:
        yield {k: np.concatenate([b[k] for b in blocks]) for k, _ in fmt.TICK_COLUMNS}


class _TickTally:
    """What :func:`_tally_records` counts, from Ticks columns added a batch at a time (numpy; no
    record per tick).  Names of statuses and worst sensors keep the order of their first tick
    (as a Counter of records does, so the two agree on ties)."""

    def __init__(self, t0: int):
        self.t0 = t0
        self.ticks = self.valid = 0
        self.statuses: Counter[str] = Counter()
        self.worst: Counter[str] = Counter()
        self.windows: dict[int, list[np.ndarray]] = {}

    @staticmethod
    def _count(into: Counter[str], codes: np.ndarray, names: dict[int, str]) -> None:
        u, first, n = np.unique(codes, return_index=True, return_counts=True)
        for i in np.argsort(first, kind="stable").tolist():
            c = int(u[i])
            into[names.get(c, str(c))] += int(n[i])

    def add(self, cols: dict[str, np.ndarray]) -> None:
        fl = cols["flags"]
        self.ticks += len(fl)
        self.valid += int(np.count_nonzero(fl & fmt.T_VALID))
        self._count(self.statuses, cols["status_code"], fmt.STATUS_NAMES)
        w = cols["worst"]
        named = ((fl & fmt.T_SOLVED) != 0) & (w != fmt.NO_CODE)
        if named.any():
            self._count(self.worst, w[named], fmt.WORST_NAMES)
        cost = cols["cost"].astype(np.float64)
        ok = ((fl & fmt.T_FRESH) != 0) & np.isfinite(cost)  # cost is NaN where nothing was solved
        if ok.any():
            dof = cols["dof"][ok].astype(np.int64)
            chi = cost[ok] / np.maximum(1, np.where(dof == fmt.NO_CODE, 0, dof))
            win = (((cols["t_ns"][ok].astype(np.int64) - self.t0) / 1e9) // LEVEL_WINDOW_S).astype(np.int64)
            order = np.argsort(win, kind="stable")
            win, chi = win[order], chi[order]
            cut = np.flatnonzero(np.diff(win)) + 1
            for k, part in zip(win[np.r_[0, cut]].tolist(), np.split(chi, cut)):
                self.windows.setdefault(k, []).append(part)

    def result(self) -> dict[str, Any]:
        return {"ticks": self.ticks, "valid": self.valid, "statuses": self.statuses, "worst": self.worst, "level": _levels(self.windows)}


def _solve(path: str, geometry: str | None = None, method: str | None = None) -> dict[str, Any]:
    """Re-solve one log (optionally with another geometry or method) and compare with what it recorded."""
    from hexapose.replay.logread import apply_sigma_overrides
    from hexapose.replay.resolve import check_method, resolve
    from hexapose.solvers import Geometry

    check_method(method)
    with Log(path) as log:
        g = None
        if geometry:
            g = Geometry.load(geometry) if Path(geometry).exists() or "/" in geometry else Geometry.example(geometry)
            g = apply_sigma_overrides(g, log.config.get("solver", {}))
        # one task per worker process and one worker per CPU: the batch solver keeps to one thread
        rep = resolve(log, method=method, geometry=g, threads=1)
        d = rep.differences()
        machine = machine_of(log)
    return {
        "machine": machine,
        "sets": len(rep.sets),
        "method": rep.method,
        "recorded_method": rep.recorded_method,
        "statuses": dict(Counter(rep.status)),
        "compared": d["compared"],
        "status_differs": d["status_differs"],
        "max_abs_difference": d["per_axis"],
        "max_rotation_difference_rad": d["angle"],
    }


def _export(path: str, out_dir: str, force: bool = False) -> dict[str, Any]:
    """One log's ticks into the dataset ``out_dir/machine=M/day=D/<log name>.parquet``."""
    from hexapose.replay.output import open_output
    from hexapose.replay.parquet import schema, sensor_names, tick_rows, write_rows

    with Log(path) as log:
        sols = log.json_messages(fmt.TOPIC_SOLUTION)
        machine = machine_of(log)
        day = day_of(sols[0][0]) if sols else "unknown"
        part = Path(out_dir) / f"machine={machine}" / f"day={day}"
        part.mkdir(parents=True, exist_ok=True)
        out = part / (Path(path).stem + ".parquet")
        names = sensor_names(log)
        with open_output(out, "wb", inputs=[path], force=force) as fh:
            n = write_rows(tick_rows(log, names, sols), schema(names), fh)
    return {"machine": machine, "day": day, "rows": n, "out": str(out)}


def _identity(path: str) -> dict[str, Any]:
    """Machine and day of one log (from its metadata and its first message), nothing decoded."""
    with Log(path) as log:
        machine = machine_of(log)
        sols = log.scan.times(cid) if (cid := log.channel_id(fmt.TOPIC_SOLUTION)) is not None else np.zeros(0)
        rx = log.scan.times(cid) if (cid := log.channel_id(fmt.TOPIC_RX)) is not None else np.zeros(0)
        first = int(min(sols.min() if len(sols) else np.iinfo(np.int64).max, rx.min() if len(rx) else np.iinfo(np.int64).max))
    return {"machine": machine, "day": day_of(first) if first < np.iinfo(np.int64).max else "unknown"}


def _calibrate(paths: Sequence[str], geometry: str | None = None, params: Sequence[str] | None = None, holdout: float = 0.2) -> dict[str, Any]:
    """Calibrate one machine from the logs of one day (every coherent set of their /can/rx)."""
    from hexapose.replay.sets import read_sets
    from hexapose.solvers import Geometry
    from hexapose.solvers.calibrate import calibrate

    paths = list(paths)
    if geometry:
        nominal = Geometry.load(geometry) if Path(geometry).exists() or "/" in geometry else Geometry.example(geometry)
    else:
        with Log(paths[0]) as log:
            nominal = log.geometry()
    sets = read_sets(paths, nominal)
    cal = calibrate(nominal, sets, params=params, holdout=holdout)
    rep = cal.report
    return {
        "logs": paths,
        "sets": rep["sets"],
        "chi2_dof": rep["fit"]["chi2_dof"],
        "holdout": {k: {"unique_fraction": v["unique_fraction"], "chi2_dof": v["chi2_dof"]} for k, v in rep["holdout"].items() if isinstance(v, dict)},
        "parameters": [{k: q[k] for k in ("name", "unit", "nominal", "estimate", "correction", "sigma")} for q in rep["parameters"] if q.get("fitted", True)],
        "geometry_toml": cal.toml(f"hexapose fleet calibrate: {len(paths)} logs"),
    }


def drift(results: Iterable[dict[str, Any]], threshold: float = 3.0) -> list[dict[str, Any]]:
    """Per machine and parameter: the estimate of every day, and its change from the first day
    in units of the combined 1-sigma; `drifting` when any change exceeds `threshold`."""
    by: dict[tuple[str, str], list[tuple[str, dict[str, Any]]]] = {}
    for r in results:
        if not r.get("ok"):
            continue
        for q in r["parameters"]:
            by.setdefault((r["machine"], q["name"]), []).append((r["day"], q))
    out = []
    for (machine, name), days in sorted(by.items()):
        days.sort(key=lambda d: d[0])
        first = days[0][1]
        changes = []
        for day, q in days:
            sig = math.hypot(first["sigma"], q["sigma"])
            z = (q["estimate"] - first["estimate"]) / sig if sig > 0 else 0.0
            changes.append({"day": day, "estimate": q["estimate"], "sigma": q["sigma"], "change": q["estimate"] - first["estimate"], "z": z})
        out.append({"machine": machine, "parameter": name, "unit": first["unit"], "days": changes,
                    "drifting": any(abs(c["z"]) > threshold for c in changes)})
    return out


identify_log = _guard(_identity)
calibrate_group = _guard(_calibrate)
summarize_log = _guard(_summary)
solve_log = _guard(_solve)
export_log = _guard(_export)

#: The per-log jobs by command name.
JOBS: dict[str, Callable[..., dict[str, Any]]] = {"summary": summarize_log, "solve": solve_log, "export": export_log, "calibrate": calibrate_group}


@contextlib.contextmanager
def client(scheduler: str | None = None, workers: int | None = None) -> Iterator[Any]:
    """A Dask client: to `scheduler` (an address such as tcp://10.0.0.5:8786) or to a new
    local cluster of `workers` processes (default: the number of CPUs) on 127.0.0.1."""
    try:
        from distributed import Client, LocalCluster
    except ImportError as exc:
        raise HexaposeError("hexapose fleet needs Dask: install hexapose with the 'fleet' extra (pip install '.[fleet]' from the checkout)") from exc
    if scheduler:
        try:
            c = Client(scheduler, timeout="10s")
        except OSError as exc:
            raise HexaposeError(f"cannot reach the Dask scheduler {scheduler}: {exc}") from exc
        try:
            yield c
        finally:
            c.close()
        return
    n = workers or os.cpu_count() or 1
    with LocalCluster(n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1", dashboard_address=None, silence_logs=40) as cluster, Client(cluster) as c:
        yield c


def run(job: Callable[..., dict[str, Any]], paths: Sequence[Any], *args: Any, dask_client: Any, progress: Callable[[int, int], None] | None = None, **kwargs: Any) -> list[dict[str, Any]]:
    """Map `job` over `paths` on the Dask client, one task per item (a log, or a list of logs
    for a per-machine job); results in the order of `paths`.

    A task that raises (a bug, a worker that died) becomes an ``ok: False`` row too.
    """
    from distributed import as_completed

    # A readable key per task, made unique per call: a key Dask already holds (an earlier run on
    # the same client or shared scheduler that has not released it yet) would return that run's
    # result instead of computing this one.
    run_id = uuid.uuid4().hex[:8]
    futures = [dask_client.submit(job, p, *args, pure=False, key=f"{job.__name__}-{i}-{os.path.basename(p if isinstance(p, str) else p[0])}-{run_id}", **kwargs)
               for i, p in enumerate(paths)]
    index = {f.key: i for i, f in enumerate(futures)}
    results: list[dict[str, Any] | None] = [None] * len(paths)
    done = 0
    for fut in as_completed(futures):
        i = index[fut.key]
        try:
            results[i] = fut.result()
        except Exception as exc:  # noqa: BLE001 - any failure of one task is that log's row, the rest go on
            item = paths[i]
            results[i] = {"log": item if isinstance(item, str) else ", ".join(item), "ok": False, "error": f"{type(exc).__name__}: {exc}"}
        done += 1
        if progress is not None:
            progress(done, len(paths))
    return [r if r is not None else {"log": str(p), "ok": False, "error": "no result"} for r, p in zip(results, paths)]


def fleet_summary(rows: Iterable[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per machine: logs, hours, ticks, valid fraction, statuses, drops, gaps, most frequent worst sensor."""
    by: dict[str, dict[str, Any]] = {}
    for r in rows:
        if not r.get("ok"):
            continue
        m = by.setdefault(r["machine"], {"machine": r["machine"], "logs": 0, "hours": 0.0, "ticks": 0, "valid": 0, "statuses": Counter(), "drops": 0, "gaps": 0, "worst": Counter(), "days": set()})
        m["logs"] += 1
        m["hours"] += r["duration_s"] / 3600.0
        m["ticks"] += r["ticks"]
        m["valid"] += r["valid"]
        m["statuses"].update(r["statuses"])
        m["drops"] += r["drops"]
        m["gaps"] += r["gaps"]
        m["worst"].update(r["worst_counts"])
        if r.get("day"):
            m["days"].add(r["day"])
    out = []
    for m in sorted(by.values(), key=lambda m: m["machine"]):
        out.append({
            "machine": m["machine"], "logs": m["logs"], "days": sorted(m["days"]), "hours": m["hours"], "ticks": m["ticks"],
            "valid_fraction": m["valid"] / m["ticks"] if m["ticks"] else None, "statuses": dict(m["statuses"]),
            "drops": m["drops"], "gaps": m["gaps"], "worst_sensor": m["worst"].most_common(1)[0][0] if m["worst"] else None,
        })
    return out


def expand(paths: Iterable[str]) -> list[str]:
    """Files as given, directories as the *.mcap files under them (sorted); missing ones are an error."""
    out: list[str] = []
    for p in paths:
        q = Path(p)
        if q.is_dir():
            out += sorted(str(f) for f in q.rglob("*.mcap"))
        elif q.exists():
            out.append(str(q))
        else:
            raise HexaposeError(f"{p}: no such file or directory")
    if not out:
        raise HexaposeError("no logs given (files or directories of *.mcap)")
    return out
