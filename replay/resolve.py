"""Re-solve a log offline: raw frames -> coherent sets -> poses, and compare.

0. One pass over the chunks (:meth:`hexapose.replay.scan.Scan.buffers`, each
   decompressed once into a reused buffer) feeds both the frame reader
   (:class:`hexapose.replay.logread.FrameReader`) and the reader of the
   recorded solves (:class:`hexapose.replay.recorded.SolveReader`).  In a
   compact log each reader only checks and copies a chunk's blocks; all the
   CanFrames (Ticks) blocks are then decoded together, one gather per column
   (:func:`hexapose.replay.format.decode_frames_blocks`,
   :func:`~hexapose.replay.format.decode_seq_blocks`): the cost follows the
   frames, not the number of blocks.
1. The /can/rx frames are decoded with the codec built from the log's own DBC
   (:func:`hexapose.replay.batchdecode.decode_frames`, the codec's tables
   applied to whole arrays).
2. Coherent sample sets are rebuilt with the daemon's own
   :class:`hexapose.dbc.assembly.Assembler` (same required names, counter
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

import contextlib
import gc
import math
from dataclasses import dataclass, field
from typing import Any, Callable, Iterator, Mapping, Sequence

import numpy as np

from hexapose.dbc.assembly import Assembler, required_names
from hexapose.solvers.codes import METHOD_CHOICES
from hexapose.solvers.errors import HexaposeError

from . import format as fmt
from .batchdecode import Decoded, decode_frames
from .logread import FrameReader, Frames, Log
from .recorded import RecordedSolves, SolveReader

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
    recorded: the log's fresh solves (columns); match_set[j], match_rec[j]: the
        rebuilt set and the recorded solve of the j-th pair found.
    matched (property): the same pairs as (set index, recorded solution record),
        the record holding "sample", "fresh" and "solution" {"status", "method", "pose"}.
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
    match_set: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    match_rec: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    recorded: RecordedSolves | None = None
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

    @property
    def matched(self) -> list[tuple[int, dict[str, Any]]]:
        rec = self.recorded
        if rec is None:
            return []
        return [(i, rec.record(k)) for i, k in zip(self.match_set.tolist(), self.match_rec.tolist())]

    def differences(self) -> dict[str, Any]:
        """Largest |replayed - recorded| per axis (m; rad for roll/pitch/yaw), the largest
        rotation angle between the two (rad), and status agreement, over matched ticks
        where both have a pose."""
        worst = dict.fromkeys(AXES, 0.0)
        rec = self.recorded
        angle = 0.0
        if rec is None or not len(self.match_set):
            return {"per_axis": worst, "angle": angle, "compared": 0, "same_status": 0, "status_differs": 0}
        si, ri = self.match_set, self.match_rec
        same_arr = np.asarray(self.status, dtype=object)[si] == np.asarray(rec.status, dtype=object)[ri]
        same = int(np.count_nonzero(same_arr))
        both = rec.has_pose[ri] & np.all(np.isfinite(self.position[si]), axis=1)
        idx, ridx = si[both], ri[both]
        if len(idx):
            from hexapose.solvers.rotation import quat_to_matrix

            P, Q = self.position[idx], self.quaternion[idx]
            RP, RQ = rec.position[ridx], rec.quaternion[ridx]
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
        return {"per_axis": worst, "angle": angle, "compared": int(len(idx)), "same_status": same, "status_differs": int(len(si) - same)}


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
    return sets_of_frames(log, codec, log.frames(fmt.TOPIC_RX, progress=progress), required, fast=fast)


def sets_of_frames(log: Log, codec: Any, frames: Frames, required: Sequence[str], *, fast: bool = True) -> tuple[SetTable, Decoded, str]:
    """:func:`rebuild_sets` on frames already read."""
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
    names_of = {fid: [f.name for f in lay.measurements] for fid, lay in codec.input_layouts.items()}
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
    asm = Assembler(required, codec.sample_modulus, resync_after=resync)
    names_of = {fid: [f.name for f in lay.measurements] for fid, lay in codec.input_layouts.items()}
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
            assert latest is not None  # add() returned True: a set completed
            out.append(RebuiltSet(latest.sample, int(round(latest.newest_rx * 1e9)), dict(latest.values)))
    return out


class _Frame:
    """The few attributes the assembler reads (a SensorFrame without the allocation per frame)."""

    __slots__ = ("sample", "timestamp", "arbitration_id", "values")
    sample: int
    timestamp: float
    arbitration_id: int
    values: Mapping[str, float]  # as FrameLike declares it (a protocol's attribute is invariant)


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


def _names_of(codes: Any, table: dict[int, str], default: str | None) -> list[str]:
    """Names of integer codes (default, or the code as text when None, for codes not in `table`), one lookup per distinct code."""
    u, inv = np.unique(np.asarray(codes).astype(np.int64), return_inverse=True)
    names = np.array([table.get(c, str(c) if default is None else default) for c in u.tolist()], dtype=object)
    return names[inv.ravel()].tolist()  # type: ignore[no-any-return]


def solve_sets(geometry: Any, sets: SetTable, method: str, legs: Sequence[int], refine: bool, *, batch: bool = True, threads: int | None = None) -> tuple[np.ndarray, np.ndarray, list[str], list[str], bool]:
    """(positions (N, 3), quaternions (N, 4), statuses, methods, batch used) for the sets.

    Closed-form methods (and "auto") go through ``solve_batch`` (same results as
    single calls, to round-off); lengths_only goes one by one, warm-started from
    the previous valid pose as in the daemon; batch=False forces single calls.
    threads: solve_batch's worker threads (None: one per CPU; 1 where the caller
    already runs one job per CPU, as ``hexapose fleet`` does).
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
        res = fn(geometry, L, T1, T2, PS, method=method, refine=refine, legs=list(legs) or None, threads=threads)
        statuses = _names_of(res.status, _STATUS_NAMES, None)
        methods = _names_of(res.method, _METHOD_NAMES, method)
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
    threads: int | None = None,
) -> Replayed:
    """Re-solve a log (see the module docstring).  method/geometry None = as recorded.

    batch=False: one ``solve`` per set (bit-identical to the daemon's calls);
    fast=False: always the daemon's Assembler frame by frame; check_inputs:
    also compare each matched set's values with the recorded
    /hexapose/sample_set (parses every sample-set record: slower).

    The cyclic garbage collector is paused meanwhile (see :func:`_gc_paused`).
    """
    with _gc_paused():
        return _resolve(log, method, geometry, progress, batch, fast, check_inputs, threads)


@contextlib.contextmanager
def _gc_paused() -> Iterator[None]:
    """No cyclic garbage collection inside the block (the previous state is restored after).

    A re-solve allocates some 10^5 short-lived container objects (the DBC
    parser's tokens, one tuple of fields per recorded solve, the solver's
    lists), which would trigger dozens of collections that each walk every
    live object of the process (tens of ms on a 20 s log, more in a process
    that holds much else) and find nothing to free: the numpy arrays that make
    up the work hold no cycles.  Reference counting still frees everything
    as usual; only cycles wait for the next collection after the block.
    """
    was = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was:
            gc.enable()


def _resolve(log: Log, method: str | None, geometry: Any, progress: Callable[[int, int], None] | None, batch: bool, fast: bool, check_inputs: bool, threads: int | None = None) -> Replayed:
    cfg = _config_solver(log)
    recorded_method = cfg.get("method") or log.info.get("method")
    if isinstance(recorded_method, str) and recorded_method.startswith('"'):
        recorded_method = recorded_method.strip('"')
    use_method = method or recorded_method or "auto"
    legs = tuple(int(x) for x in (cfg.get("legs") or ()))
    refine = bool(cfg.get("refine", True))
    g = geometry if geometry is not None else log.geometry()
    codec = log.codec()
    frames, recorded = _read(log, progress)
    sets, dec, how = sets_of_frames(log, codec, frames, required_names(g, legs), fast=fast)
    P, Q, statuses, methods, used_batch = solve_sets(g, sets, use_method, legs, refine, batch=batch, threads=threads)
    rep = Replayed(sets, P, Q, statuses, methods, use_method, legs, refine, batch=used_batch, decoded_frames=len(dec.index), rejects=dec.rejects, recorded_method=recorded_method, assembler=how)
    _match(log, rep, check_inputs, recorded)
    return rep


def _read(log: Log, progress: Callable[[int, int], None] | None) -> tuple[Frames, RecordedSolves]:
    """The input frames and the recorded solves, in one pass over the chunks (each
    decompressed once into a reused buffer, both readers take it while it is hot)."""
    frames = FrameReader(log, fmt.TOPIC_RX)
    solves = SolveReader(log)
    want = {c.start for c in frames.chunks} | {c.start for c in solves.chunks}
    chunks = [c for c in log.scan.chunks if c.start in want]
    in_frames, in_solves = {c.start for c in frames.chunks}, {c.start for c in solves.chunks}
    for k, (c, data) in enumerate(log.scan.buffers(chunks)):
        if c.start in in_frames:
            frames.take(c, data)
        if c.start in in_solves:
            solves.take(c, data)
        if progress is not None:
            progress(k + 1, len(chunks))
    return frames.result(), solves.result()


def _match(log: Log, rep: Replayed, check_inputs: bool, rec: RecordedSolves) -> None:
    """Pair each recorded fresh solve with its rebuilt set.

    The daemon records, on a tick that solved a new set, the sample set (at log
    time = the set's newest receive time, ns) and then the tick's solution: the
    k-th sample-set record and the k-th fresh solution belong together.  The
    rebuilt set is found by (sample counter, newest receive time +-3 ns: the
    daemon truncates float seconds to ns, the recorder rounds), nearest time
    first (0, -1, +1, -2, ...).
    """
    if rec.set_ns is not None:  # compact log: each solve says its set's newest receive time
        ss_times = rec.set_ns
    else:
        ss_cid = log.channel_id(fmt.TOPIC_SAMPLE_SET)
        ss_times = np.sort(log.scan.times(ss_cid)) if ss_cid is not None else np.zeros(0, np.int64)
    rep.recorded = rec
    n = min(len(ss_times), len(rec))
    found = _find_sets(rep.sets, rec.sample[:n], rec.has_sample[:n], ss_times[:n])
    ok = found >= 0
    rep.match_set = found[ok]
    rep.match_rec = np.flatnonzero(ok)
    rep.unmatched = int(n - ok.sum()) + abs(len(rec) - len(ss_times))
    if not check_inputs or rec.set_ns is not None:  # a compact log keeps no copy of the sets' values
        rep.inputs_identical = None
        return
    values = [r for _, r in log.json_messages(fmt.TOPIC_SAMPLE_SET)]
    for i, k in zip(rep.match_set.tolist(), rep.match_rec.tolist()):
        ss = values[k]
        if ss.get("sample") != int(rec.sample[k]) or dict(ss.get("values", {})) != rep.sets[i].values:
            rep.inputs_identical = False


def _find_sets(sets: SetTable, sample: np.ndarray, has_sample: np.ndarray, t_ns: np.ndarray) -> np.ndarray:
    """Index of the rebuilt set with counter sample[k] and newest receive time t_ns[k] +-3 ns (-1: none).

    Whole-array form of a dict {(sample, newest_ns): set index} looked up at
    t, t-1, t+1, ..., t+3; a log whose rebuilt sets share a newest receive time
    (not the daemon's: each set completes at its own newest frame) takes the dict."""
    m = len(t_ns)
    found = np.full(m, -1, np.int64)
    if not m or not len(sets):
        return found
    order = np.argsort(sets.newest_ns, kind="stable")
    ns = sets.newest_ns[order]
    if len(ns) > 1 and np.any(ns[1:] == ns[:-1]):
        by_key = {key: i for i, key in enumerate(zip(sets.sample.tolist(), sets.newest_ns.tolist()))}
        for k, (s, h, t) in enumerate(zip(sample.tolist(), has_sample.tolist(), t_ns.tolist())):
            if h:
                for dt in (0, -1, 1, -2, 2, -3, 3):
                    i = by_key.get((s, t + dt))
                    if i is not None:
                        found[k] = i
                        break
        return found
    for dt in (0, -1, 1, -2, 2, -3, 3):
        todo = np.flatnonzero((found < 0) & has_sample)
        if not len(todo):
            break
        want = t_ns[todo] + dt
        pos = np.minimum(np.searchsorted(ns, want), len(ns) - 1)
        cand = order[pos]
        hit = (ns[pos] == want) & (sets.sample[cand] == sample[todo])
        found[todo[hit]] = cand[hit]
    return found


def preload() -> None:
    """Import what :func:`resolve` loads on first use (the DBC parser, the daemon's assembler, the solvers)."""
    import cantools  # noqa: F401

    import hexapose.dbc.codec
    import hexapose.dbc.assembly
    import hexapose.solvers  # noqa: F401


def check_method(method: str | None) -> None:
    if method is not None and method not in METHOD_CHOICES:
        raise HexaposeError(f"unknown method {method!r}; one of {', '.join(METHOD_CHOICES)}")
