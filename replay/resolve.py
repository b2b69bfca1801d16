"""Re-solve a log offline: raw frames -> coherent sets -> poses, and compare.

1. The /can/rx frames are decoded with the codec built from the log's own DBC
   (:func:`hexapose.replay.batchdecode.decode_frames`, the codec's tables
   applied to whole arrays).
2. Coherent sample sets are rebuilt with the daemon's own
   :class:`hexapose.daemon.loop.Assembler` (same required names, counter
   modulus and resync time as the recording daemon), frames fed in receive
   order with their receive time as arrival time.
3. Every rebuilt set is solved: with ``solve_batch`` when the solvers provide
   it (closed-form methods), else one ``solve`` per set; lengths_only always
   goes one by one, warm-started from the previous valid pose like the daemon.
4. Each set the daemon solved (a /hexapose/sample_set record, then the fresh
   /hexapose/solution record of the same tick) is matched to its rebuilt set
   by sample counter and newest receive time, and the poses are compared.
"""

from __future__ import annotations

import itertools
import math
import re
from bisect import bisect_right
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import numpy as np

from hexapose.solvers.errors import HexaposeError

from . import format as fmt
from .batchdecode import Decoded, decode_frames
from .logread import Log

AXES = ("x", "y", "z", "roll", "pitch", "yaw")


@dataclass
class RebuiltSet:
    """One rebuilt coherent set: sample counter, newest receive time (ns), values (m, rad)."""

    sample: int
    newest_ns: int
    values: dict[str, float]


class SetTable:
    """Rebuilt sets as columns: sample (N,), newest_ns (N,) int64, values name -> (N,)
    float64 (NaN = not in that set).  Indexing or iterating gives RebuiltSet rows."""

    def __init__(self, sample: np.ndarray, newest_ns: np.ndarray, values: dict[str, np.ndarray]):
        self.sample = np.asarray(sample, np.int64)
        self.newest_ns = np.asarray(newest_ns, np.int64)
        self.values = values

    @classmethod
    def from_rows(cls, rows: list[RebuiltSet]) -> "SetTable":
        names = sorted({k for r in rows for k in r.values})
        vals = {k: np.array([r.values.get(k, math.nan) for r in rows], float) for k in names}
        return cls(np.array([r.sample for r in rows], np.int64), np.array([r.newest_ns for r in rows], np.int64), vals)

    def __len__(self) -> int:
        return len(self.sample)

    def __getitem__(self, i: int) -> RebuiltSet:
        vals = {k: float(v[i]) for k, v in self.values.items() if not math.isnan(v[i])}
        return RebuiltSet(int(self.sample[i]), int(self.newest_ns[i]), vals)

    def __iter__(self):  # type: ignore[no-untyped-def]
        for i in range(len(self)):
            yield self[i]

    def column(self, name: str) -> np.ndarray:
        return self.values.get(name, np.full(len(self), np.nan))


@dataclass
class Replayed:
    """Result of :func:`resolve`.

    sets: the rebuilt coherent sets, in completion order.
    position (N, 3) m, quaternion (N, 4) (w, x, y, z): the re-solved pose of each
        set (NaN rows: none); status: (N,) status names; methods: (N,) method names.
    method, legs, refine: what was asked for; batch: solve_batch was used.
    matched: (set index, recorded solution record) of each tick the daemon solved
        that was found among the rebuilt sets (the record holds at least "sample",
        "status" and "solution" {"status", "method", "pose"}).
    unmatched: recorded solves with no rebuilt set (should be 0).
    inputs_identical: every matched set has exactly the recorded values (None: not checked).
    decoded_frames, rejects: decode figures.  assembler: "fast" (whole-array, a
        clean log) or "daemon" (the daemon's Assembler frame by frame).
    """

    sets: SetTable
    position: np.ndarray
    quaternion: np.ndarray
    status: list[str]
    methods: list[str]
    method: str
    legs: tuple[int, ...]
    refine: bool
    batch: bool = False
    matched: list[tuple[int, dict[str, Any]]] = field(default_factory=list)
    unmatched: int = 0
    inputs_identical: bool | None = True
    decoded_frames: int = 0
    rejects: dict[tuple[int, str], int] = field(default_factory=dict)
    recorded_method: str | None = None
    assembler: str = "daemon"

    def pose(self, i: int) -> Any:
        from hexapose.solvers import Pose

        if not np.all(np.isfinite(self.position[i])):
            return None
        return Pose(self.position[i], self.quaternion[i])

    def differences(self) -> dict[str, Any]:
        """Largest |replayed - recorded| per axis (m; rad for roll/pitch/yaw), the largest
        rotation angle between the two (rad), and status agreement, over matched ticks
        where both have a pose."""
        worst = dict.fromkeys(AXES, 0.0)
        rows, rec_p, rec_q = [], [], []
        same = differs = 0
        for i, rec in self.matched:
            sol = rec.get("solution") or {}
            if self.status[i] == sol.get("status", rec.get("status")):
                same += 1
            else:
                differs += 1
            pose = sol.get("pose")
            if pose is None or not np.all(np.isfinite(self.position[i])):
                continue
            rows.append(i)
            rec_p.append(pose["position"])
            rec_q.append(pose["quaternion"])
        angle = 0.0
        if rows:
            from hexapose.solvers.rotation import quat_to_matrix

            idx = np.array(rows)
            P, Q = self.position[idx], self.quaternion[idx]
            RP, RQ = np.array(rec_p, float), np.array(rec_q, float)
            dp = np.abs(P - RP).max(axis=0)
            ra, rb = _rpy(quat_to_matrix(Q)), _rpy(quat_to_matrix(RQ))
            dr = np.abs(np.remainder(ra - rb + np.pi, 2 * np.pi) - np.pi).max(axis=0)
            for k, v in zip(AXES, [*dp, *dr]):
                worst[k] = float(v)
            # rotation angle of q_a^-1 q_b from its vector part and scalar (well conditioned near 0)
            wa, va, wb, vb = Q[:, 0], Q[:, 1:], RQ[:, 0], RQ[:, 1:]
            w = wa * wb + np.einsum("ij,ij->i", va, vb)
            v = wa[:, None] * vb - wb[:, None] * va - np.cross(va, vb)
            angle = float((2 * np.arctan2(np.linalg.norm(v, axis=1), np.abs(w))).max())
        return {"per_axis": worst, "angle": angle, "compared": len(rows), "same_status": same, "status_differs": differs}


def _rpy(R: np.ndarray) -> np.ndarray:
    """(N, 3) roll, pitch, yaw of rotation matrices R = Rz(yaw) Ry(pitch) Rx(roll)."""
    pitch = np.arcsin(np.clip(-R[:, 2, 0], -1.0, 1.0))
    roll = np.arctan2(R[:, 2, 1], R[:, 2, 2])
    yaw = np.arctan2(R[:, 1, 0], R[:, 0, 0])
    return np.stack([roll, pitch, yaw], axis=1)


def _config_solver(log: Log) -> dict[str, Any]:
    return dict(log.config.get("solver", {}))


def rebuild_sets(log: Log, codec: Any, required: Sequence[str], progress: Callable[[int, int], None] | None = None, *, fast: bool = True) -> tuple[SetTable, Decoded, str]:
    """Decode /can/rx and assemble coherent sets exactly as the daemon's Assembler does.

    fast: try the whole-array path first.  It applies when the log is clean:
    the accepted frames form runs of one sample counter each, every run the
    same identifiers in the same order, carrying every required name, and each
    run's counter one more than the previous (mod the counter width) within the
    resync time.  For such a log the daemon's assembler completes exactly one
    set per run, at the frame that brings the last required name, with the
    values of the run's frames up to that one; the fast path computes the same
    with numpy.  Anything else (lost or late frames, a restart, garbage that
    passed) goes frame by frame through the daemon's Assembler.
    Returns (sets, decoded frames, "fast" | "daemon").
    """
    frames = log.frames(fmt.TOPIC_RX, progress=progress)
    dec = decode_frames(codec, frames)
    rate = float(log.config.get("loop", {}).get("rate_hz", 0) or 0)
    resync = max(0.1, 20.0 / rate) if rate > 0 else 0.1
    if fast:
        sets = _assemble_fast(codec, dec, required, resync)
        if sets is not None:
            return sets, dec, "fast"
    return SetTable.from_rows(_assemble_daemon(codec, dec, required, resync)), dec, "daemon"


def _assemble_fast(codec: Any, dec: Decoded, required: Sequence[str], resync: float) -> SetTable | None:
    n = len(dec.id)
    if n == 0:
        return SetTable.from_rows([])
    s = dec.sample
    starts = np.flatnonzero(np.r_[True, s[1:] != s[:-1]])
    runs = len(starts)
    width = n // runs
    if width * runs != n or not np.array_equal(starts, np.arange(runs) * width):
        return None
    ids = dec.id.reshape(runs, width)
    if not np.all(ids == ids[0]):
        return None
    order = ids[0].tolist()
    if len(set(order)) != width:
        return None
    counters = s[starts]
    if runs > 1 and not np.all((np.diff(counters) % codec.sample_modulus) == 1):
        return None
    t = dec.t_ns.reshape(runs, width)
    # frame k of every run carries these names; a name must not be missing (NaN / SNA) anywhere
    names_of = {fid: [f.name for f in lay.measurements] for fid, lay in codec._inputs.items()}  # noqa: SLF001
    carried: dict[str, int] = {}
    for k, fid in enumerate(order):
        for name in names_of[fid]:
            carried.setdefault(name, k)
    if any(r not in carried for r in required):
        return None
    complete_at = max(carried[r] for r in required)
    used = [name for name, k in carried.items() if k <= complete_at]
    cols = {}
    for name in used:
        v = dec.values[name].reshape(runs, width)[:, carried[name]]
        if name in required and np.isnan(v).any():
            return None
        cols[name] = v
    # time between completions must stay within the resync window, and frames of a
    # run must all arrive before the next run starts (no interleaving): true by construction
    done = t[:, complete_at]
    if runs > 1 and np.any(np.diff(done) / 1e9 > resync):
        return None
    newest = t[:, : complete_at + 1].max(axis=1)
    return SetTable(counters, newest, {k: v for k, v in cols.items() if not np.isnan(v).all()})


def _assemble_daemon(codec: Any, dec: Decoded, required: Sequence[str], resync: float) -> list[RebuiltSet]:
    try:
        from hexapose.daemon.loop import Assembler
    except ImportError:  # pragma: no cover - the daemon package is part of hexapose
        from ._assembler import Assembler  # type: ignore[no-redef]
    asm = Assembler(required, codec.sample_modulus, resync_after=resync)
    names_of = {fid: [f.name for f in lay.measurements] for fid, lay in codec._inputs.items()}  # noqa: SLF001
    cols = {k: v.tolist() for k, v in dec.values.items()}
    ids = dec.id.tolist()
    samples = dec.sample.tolist()
    times = dec.t_ns.tolist()
    out: list[RebuiltSet] = []
    frame = _Frame()
    add = asm.add
    isnan = math.isnan
    for k in range(len(ids)):
        vals = {}
        for name in names_of[ids[k]]:
            v = cols[name][k]
            if not isnan(v):
                vals[name] = v
        t = times[k]
        frame.sample = samples[k]
        frame.timestamp = t / 1e9
        frame.arbitration_id = ids[k]
        frame.values = vals
        if add(frame, t / 1e9):
            latest = asm.latest
            out.append(RebuiltSet(latest.sample, int(round(latest.newest_rx * 1e9)), dict(latest.values)))
    return out


class _Frame:
    """The few attributes the assembler reads (a SensorFrame without the allocation per frame)."""

    __slots__ = ("sample", "timestamp", "arbitration_id", "values")


def required_names(geometry: Any, legs: Sequence[int]) -> tuple[str, ...]:
    try:
        from hexapose.daemon.loop import required_names as daemon_required

        return tuple(daemon_required(geometry, legs))
    except ImportError:  # pragma: no cover
        names = [f"L{i}" for i in range(1, 7)] + [f"L{7 + j}" for j in range(len(geometry.passive_legs))]
        for leg in legs or sorted(geometry.encoders):
            names += [f"{e}_{leg}" for e in geometry.encoders.get(leg, ())]
        return tuple(names)


def measurement_of(geometry: Any, legs: Sequence[int], values: dict[str, float]) -> Any:
    """The solver's Measurement from a set's values (as the daemon builds it)."""
    from hexapose.solvers import Measurement

    encoders = geometry.encoders
    angles = {}
    for leg in legs or sorted(encoders):
        fitted = encoders.get(leg, ())
        if "t1" in fitted:
            angles[leg] = (values[f"t1_{leg}"], values[f"t2_{leg}"] if "t2" in fitted else None)
    return Measurement(
        tuple(values[f"L{i}"] for i in range(1, 7)),
        angles,
        tuple(values[f"L{7 + j}"] for j in range(len(geometry.passive_legs))),
    )


_STATUS_NAMES = {0: "unique", 1: "ambiguous", 2: "degenerate", 3: "inconsistent", 4: "no_solution"}
_METHOD_NAMES = {v: k for k, v in fmt.METHOD_CODES.items()}


def solve_sets(geometry: Any, sets: SetTable, method: str, legs: Sequence[int], refine: bool, *, batch: bool = True) -> tuple[np.ndarray, np.ndarray, list[str], list[str], bool]:
    """(positions (N, 3), quaternions (N, 4), statuses, methods, batch used) for the sets.

    Closed-form methods (and "auto") go through ``solve_batch`` (same results as
    single calls, to round-off); lengths_only goes one by one, warm-started from
    the previous valid pose as in the daemon; batch=False forces single calls.
    """
    from hexapose import solvers

    n = len(sets)
    P = np.full((n, 3), np.nan)
    Q = np.full((n, 4), np.nan)
    if n == 0:
        return P, Q, [], [], False
    fn = getattr(solvers, "solve_batch", None)
    if batch and fn is not None and method != "lengths_only":
        L, T1, T2, PS = _arrays(geometry, sets, legs)
        res = fn(geometry, L, T1, T2, PS, method=method, refine=refine, legs=list(legs) or None)
        statuses = [_STATUS_NAMES.get(int(c), str(int(c))) for c in res.status.tolist()]
        methods = [_METHOD_NAMES.get(int(c), method) for c in res.method.tolist()]
        return np.asarray(res.position, float), np.asarray(res.quaternion, float), statuses, methods, True
    statuses, methods = [], []
    prior = None
    leg_arg = list(legs) or None
    for i, s in enumerate(sets):
        try:
            m = measurement_of(geometry, legs, s.values)
        except (KeyError, ValueError):
            statuses.append("no_solution")
            methods.append(method)
            continue
        sol = solvers.solve(geometry, m, method, prior=prior, refine=refine, legs=leg_arg)
        if sol.valid:
            prior = sol.pose
        if sol.pose is not None:
            P[i] = sol.pose.position
            Q[i] = sol.pose.quaternion
        statuses.append(sol.status.value)
        methods.append(sol.method)
    return P, Q, statuses, methods, False


def _arrays(geometry: Any, sets: SetTable, legs: Sequence[int]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    n = len(sets)
    L = np.stack([sets.column(f"L{i}") for i in range(1, 7)], axis=1)
    t1 = np.full((n, 6), np.nan)
    t2 = np.full((n, 6), np.nan)
    for leg in legs or sorted(geometry.encoders):
        fitted = geometry.encoders.get(leg, ())
        if "t1" in fitted:
            t1[:, leg - 1] = sets.column(f"t1_{leg}")
        if "t2" in fitted:
            t2[:, leg - 1] = sets.column(f"t2_{leg}")
    k = len(geometry.passive_legs)
    P = np.stack([sets.column(f"L{7 + j}") for j in range(k)], axis=1) if k else None
    return L, t1, t2, P  # type: ignore[return-value]


def resolve(
    log: Log,
    *,
    method: str | None = None,
    geometry: Any = None,
    progress: Callable[[int, int], None] | None = None,
    batch: bool = True,
    fast: bool = True,
    check_inputs: bool = False,
) -> Replayed:
    """Re-solve a log (see the module docstring).  method/geometry None = as recorded.

    batch=False: one ``solve`` per set (bit-identical to the daemon's calls);
    fast=False: always the daemon's Assembler frame by frame; check_inputs:
    also compare each matched set's values with the recorded
    /hexapose/sample_set (parses every sample-set record: slower).
    """
    cfg = _config_solver(log)
    recorded_method = cfg.get("method") or log.info.get("method")
    if isinstance(recorded_method, str) and recorded_method.startswith('"'):
        recorded_method = recorded_method.strip('"')
    use_method = method or recorded_method or "auto"
    legs = tuple(int(x) for x in (cfg.get("legs") or ()))
    refine = bool(cfg.get("refine", True))
    g = geometry if geometry is not None else log.geometry()
    codec = log.codec()
    sets, dec, how = rebuild_sets(log, codec, required_names(g, legs), progress=progress, fast=fast)
    P, Q, statuses, methods, used_batch = solve_sets(g, sets, use_method, legs, refine, batch=batch)
    rep = Replayed(sets, P, Q, statuses, methods, use_method, legs, refine, batch=used_batch, decoded_frames=len(dec.index), rejects=dec.rejects, recorded_method=recorded_method, assembler=how)
    _match(log, rep, check_inputs)
    return rep


_SOLUTION_RE = re.compile(rb'"solution":\{"status":"(\w+)","method":(?:"(\w*)"|null),"pose":(?:null|\{"position":\[([^\]]*)\],"quaternion":\[([^\]]*)\]\})')
HEAD = 1024
SHORT = 256
_SAMPLE_RE = re.compile(rb'"sample":(-?\d+|null)[,}]')
_FRESH_RE = re.compile(rb'"fresh":(true|false)[,}]')


def _solution_records(log: Log) -> list[tuple[int, dict[str, Any]]]:
    """(log time, {"sample", "fresh", "solution": {"status", "method", "pose"}}) of the fresh solves.

    The records of a chunk are joined into one newline-separated text (compact
    JSON has no raw newline) and the few fields needed are cut out by regular
    expressions run over that text once (key order of Solution.to_dict:
    status, method, pose); a record of another shape is parsed with json.loads."""
    import json

    cid = log.channel_id(fmt.TOPIC_SOLUTION)
    out: list[tuple[int, dict[str, Any]]] = []
    if cid is None:
        return out
    for c in log.scan.chunks:
        idx = c.index.get(cid)
        if idx is None:
            continue
        data = log.scan.chunk_data(c)
        mv = memoryview(data)
        times = idx[:, 0].tolist()
        offs = idx[:, 1].tolist()
        raws = [data[o + 31 : o + 9 + int.from_bytes(mv[o + 1 : o + 9], "little")] for o in offs]
        # everything needed sits in the first HEAD bytes of the daemon's record (the
        # solver's candidates and residuals follow); a record cut short there simply
        # does not match and goes to json.loads
        blob = b"\n".join([r[:HEAD] for r in raws])
        starts = list(itertools.accumulate((min(len(r), HEAD) + 1 for r in raws[:-1]), initial=0))
        hit = np.zeros(len(raws), bool)
        sample: dict[int, bytes] = {}
        fresh: dict[int, bytes] = {}
        # "sample" and "fresh" come first in the daemon's record: search the first bytes only
        heads = b"\n".join([r[:SHORT] for r in raws])
        hstarts = list(itertools.accumulate((min(len(r), SHORT) + 1 for r in raws[:-1]), initial=0))
        for m in _SAMPLE_RE.finditer(heads):
            sample.setdefault(bisect_right(hstarts, m.start()) - 1, m.group(1))
        for m in _FRESH_RE.finditer(heads):
            fresh.setdefault(bisect_right(hstarts, m.start()) - 1, m.group(1))
        for m in _SOLUTION_RE.finditer(blob):
            k = bisect_right(starts, m.start()) - 1
            if hit[k] or k not in sample:
                continue
            hit[k] = True
            if fresh.get(k, b"true") != b"true":
                continue
            g1, g3 = sample[k], m.group(3)
            pose = None
            if g3 is not None:
                pose = {"position": [float(x) for x in g3.split(b",")], "quaternion": [float(x) for x in m.group(4).split(b",")]}
            g2 = m.group(2)
            out.append((times[k], {"sample": None if g1 == b"null" else int(g1), "fresh": True, "solution": {"status": m.group(1).decode(), "method": g2.decode() if g2 else None, "pose": pose}}))
        for k in np.flatnonzero(~hit).tolist():
            raw = raws[k]
            if b'"solution":{' not in raw:
                continue  # not a fresh solve (cached re-publish, stale, no data)
            rec = json.loads(raw)
            if rec.get("fresh", True) and rec.get("solution") is not None:
                out.append((times[k], rec))
    out.sort(key=lambda x: x[0])
    return out


_NOT_FRESH: dict[str, Any] = {}
_SOL_KEY = b'"solution":{"status":"'


def _fast_solution(raw: bytes) -> dict[str, Any] | None:
    """The fields replay needs from one solution record, cut out with bytes.find
    (the daemon's key order); _NOT_FRESH for a tick that solved nothing new;
    None when the record does not have the expected shape (then json.loads)."""
    j = raw.find(_SOL_KEY)
    if j < 0:
        return _NOT_FRESH if b'"solution"' not in raw else None
    head = raw[:j]
    if b'"fresh":false' in head:
        return _NOT_FRESH
    k = head.find(b'"sample":')
    if k < 0:
        return None
    e = head.find(b",", k)
    sv = head[k + 9 : e]
    try:
        sample = None if sv == b"null" else int(sv)
        j += len(_SOL_KEY)
        q = raw.index(b'"', j)
        status = raw[j:q].decode()
        m = raw.index(b'"method":', q)
        if raw.startswith(b"null", m + 9):
            method = None
        else:
            method = raw[m + 10 : raw.index(b'"', m + 10)].decode()
        p = raw.index(b'"pose":', m)
        if raw.startswith(b"null", p + 7):
            pose = None
        else:
            a = raw.index(b"[", p)
            b = raw.index(b"]", a)
            c = raw.index(b"[", b)
            d = raw.index(b"]", c)
            pose = {"position": [float(x) for x in raw[a + 1 : b].split(b",")], "quaternion": [float(x) for x in raw[c + 1 : d].split(b",")]}
    except ValueError:
        return None
    return {"sample": sample, "fresh": True, "solution": {"status": status, "method": method, "pose": pose}}


def _match(log: Log, rep: Replayed, check_inputs: bool) -> None:
    """Pair each recorded fresh solve with its rebuilt set.

    The daemon records, on a tick that solved a new set, the sample set (at log
    time = the set's newest receive time, ns) and then the tick's solution: the
    k-th sample-set record and the k-th fresh solution belong together.  The
    rebuilt set is found by (sample counter, newest receive time +-3 ns: the
    daemon truncates float seconds to ns, the recorder rounds).
    """
    by_key: dict[tuple[int, int], int] = {}
    for i, key in enumerate(zip(rep.sets.sample.tolist(), rep.sets.newest_ns.tolist())):
        by_key[key] = i
    ss_cid = log.channel_id(fmt.TOPIC_SAMPLE_SET)
    ss_times = np.sort(log.scan.times(ss_cid)).tolist() if ss_cid is not None else []
    fresh = _solution_records(log)
    values: list[dict[str, Any]] | None = [r for _, r in log.json_messages(fmt.TOPIC_SAMPLE_SET)] if check_inputs else None
    if not check_inputs:
        rep.inputs_identical = None
    for k, (t, (_, sol)) in enumerate(zip(ss_times, fresh)):
        sample = sol.get("sample")
        i = None
        if sample is not None:
            for dt in (0, -1, 1, -2, 2, -3, 3):
                i = by_key.get((int(sample), int(t) + dt))
                if i is not None:
                    break
        if i is None:
            rep.unmatched += 1
            continue
        if values is not None:
            ss = values[k]
            if ss.get("sample") != sample or dict(ss.get("values", {})) != rep.sets[i].values:
                rep.inputs_identical = False
        rep.matched.append((i, sol))
    if len(fresh) != len(ss_times):
        rep.unmatched += abs(len(fresh) - len(ss_times))


def check_method(method: str | None) -> None:
    known = {"auto", "six_angles", "four_angles", "three_angles", "passive_legs", "lengths_only"}
    if method is not None and method not in known:
        raise HexaposeError(f"unknown method {method!r}; one of {', '.join(sorted(known))}")
