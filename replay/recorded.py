"""The fresh solves a log recorded on /hexapose/solution, as numpy columns.

``replay solve`` compares every re-solved pose with the recorded one, so it
needs, for each tick that solved a new set, the sample counter and the
solver's status, method and pose.  A 500 Hz log holds 500 such records per
second of about 1.4 kB each (the solver's candidates and residuals follow the
pose); ``json.loads`` on each would cost more than the re-solve itself.

Fast path: the daemon writes every record with one key order
(:meth:`hexapose.daemon.run.Daemon.solution_record`, then
``Solution.to_dict``), so one compiled pattern, matched at each record's known
start and bounded by its end (``pattern.match(chunk, start, end)``: it cannot
run into the next record), cuts out the few fields needed; the floats of all
positions, then of all quaternions, are parsed by one ``np.fromstring`` call
each (the same correctly rounded decimal -> double conversion as ``float``).  Any record of another shape
(another writer, a future key order, NaN written as null) is parsed with
``json.loads``: the result is the same, only slower.
"""

from __future__ import annotations

import json
import math
import re
import warnings
from dataclasses import dataclass
from itertools import repeat
from typing import Any, Callable, TypeGuard

import numpy as np

from . import format as fmt
from .logread import BlockBuffer, block_error, message_bodies, u64_at

_RECORD_RE = re.compile(
    rb'\{"timestamp":\{"sec":\d++,"nsec":\d++\},"tick":-?\d++,"sample":(-?\d++|null),'
    rb'"status":"\w*+","status_code":-?\d++,"valid":(?:true|false),"continuity":(?:true|false),"fresh":(true|false),'
    rb'"pose":(?:null|\{"position":\[[^\]]*+\],"quaternion":\[[^\]]*+\]\}),'
    rb'"solve_time_s":[^,]*+,"latency_s":[^,]*+,"age_s":[^,]*+,'
    rb'"solution":\{"status":"(\w++)","method":(?:"(\w*+)"|null),"pose":(?:null|\{"position":\[([^\]]*+)\],"quaternion":\[([^\]]*+)\]\})'
)
"""The daemon's solution record up to the solver's pose (possessive quantifiers: nothing to backtrack into).
Groups: sample, fresh, solution status, solution method, position, quaternion (None: no pose)."""

_NUM = rb"(-?(?:0|[1-9][0-9]*+)(?:\.[0-9]++)?(?:[eE][-+]?[0-9]++)?)"  # a JSON number (json.loads reads the same value)
_TF_RE = re.compile(
    rb'\{"timestamp":\{"sec":[0-9]++,"nsec":[0-9]++\},"parent_frame_id":"' + fmt.PARENT_FRAME.encode() + rb'","child_frame_id":"' + fmt.CHILD_FRAME.encode() + rb'",'
    rb'"translation":\{"x":' + _NUM + rb',"y":' + _NUM + rb',"z":' + _NUM + rb'\},"rotation":\{"x":' + _NUM + rb',"y":' + _NUM + rb',"z":' + _NUM + rb',"w":' + _NUM + rb"\}\}"
)
"""The FrameTransform :func:`hexapose.replay.format.encode_tf` writes; groups: translation x, y, z,
rotation x, y, z, w.  Anything else (another writer, a non-finite value) goes through ``json.loads``."""

_GROUPS: Callable[[re.Match[bytes]], tuple[Any, ...]] = re.Match.groups


def _all_matched(found: list[re.Match[bytes] | None]) -> TypeGuard[list[re.Match[bytes]]]:
    """Whether every record matched (narrows `found` for mypy)."""
    return None not in found


_MSG_BODY = 31  # opcode (1) + record length (8) + channel id (2) + sequence (4) + log and publish time (8 + 8)


@dataclass
class RecordedSolves:
    """The recorded fresh solves, in log-time order.

    t_ns: (N,) int64 log time (ns).  sample: (N,) int64 sample counter, valid
    where has_sample.  status: solver status names; method: method names (None
    when not recorded).  position (N, 3) m and quaternion (N, 4) (w, x, y, z):
    the solver's pose, NaN where has_pose is False.
    """

    t_ns: np.ndarray
    sample: np.ndarray
    has_sample: np.ndarray
    status: list[str]
    method: list[str | None]
    position: np.ndarray
    quaternion: np.ndarray
    has_pose: np.ndarray
    set_ns: np.ndarray | None = None
    """Compact logs: the newest receive time (ns) of each solve's set (JSON logs: None, the
    /hexapose/sample_set records' times say it)."""

    def __len__(self) -> int:
        return len(self.t_ns)

    def record(self, k: int) -> dict[str, Any]:
        """Record k in the shape ``Replayed.matched`` documents: {"sample", "fresh", "solution": {"status", "method", "pose"}}."""
        pose = None
        if self.has_pose[k]:
            pose = {"position": self.position[k].tolist(), "quaternion": self.quaternion[k].tolist()}
        sample = int(self.sample[k]) if self.has_sample[k] else None
        return {"sample": sample, "fresh": True, "solution": {"status": self.status[k], "method": self.method[k], "pose": pose}}


def _floats(text: bytes, count: int) -> np.ndarray | None:
    """`count` floats from comma-separated decimal text, or None when it is not `count` plain numbers."""
    if not count:
        return np.zeros(0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # numpy warns (does not raise) on text it cannot read to the end
        try:
            out = np.fromstring(text, dtype=np.float64, sep=",")
        except (ValueError, DeprecationWarning):
            return None
    return out if len(out) == count else None


def _pose_of(rec: dict[str, Any]) -> tuple[list[float], list[float]] | None:
    pose = rec.get("pose")
    if not pose:
        return None
    return [math_nan(v) for v in pose["position"]], [math_nan(v) for v in pose["quaternion"]]


def math_nan(v: Any) -> float:
    """A JSON number, or NaN for null (a non-finite value written by :func:`hexapose.replay.format.dumps`)."""
    return float("nan") if v is None or v == b"null" else float(v)


def _names(items: tuple[bytes | None, ...]) -> list[str | None]:
    """bytes -> str for a column of a few distinct names (decoded once each)."""
    table = {x: (x.decode() if x is not None else None) for x in set(items)}
    return [table[x] for x in items]


def _parse_poses(texts: list[bytes], width: int) -> np.ndarray:
    """(n, width) floats of n comma-separated texts (NaN rows: not `width` plain numbers)."""
    flat = _floats(b",".join(texts), width * len(texts))
    if flat is not None:
        return flat.reshape(-1, width)
    out = np.full((len(texts), width), np.nan)
    for k, text in enumerate(texts):
        vals = text.split(b",")
        if len(vals) == width:
            out[k] = [math_nan(v) for v in vals]
    return out


def recorded_solves(log: Any) -> RecordedSolves:
    """Every fresh solve of the log's /hexapose/solution topic (see the module docstring)."""
    reader = SolveReader(log)
    for c in reader.chunks:
        reader.take(c, log.scan.chunk_data(c))
    return reader.result()


class SolveReader:
    """The recorded fresh solves read chunk by chunk: ``take`` each chunk of ``chunks``
    (in that order), then ``result()``.  Only copies are kept of a chunk's data,
    so its buffer may be reused after ``take``."""

    def __init__(self, log: Any):
        self.cid = log.channel_id(fmt.TOPIC_SOLUTION)
        self.compact = self.cid is not None and log.is_compact(fmt.TOPIC_SOLUTION)
        self.tf_cid = log.channel_id(fmt.TOPIC_TF) if self.compact else None
        want = {self.cid, self.tf_cid} - {None}
        self.chunks = [c for c in log.scan.chunks if any(c.index.get(k) is not None for k in want)]
        self.path = log.path
        self._ticks = BlockBuffer(_tick_shape)
        self._tf: list[tuple[int, list[float]]] = []
        self.m_times: list[int] = []  # records cut out by the pattern: log time, groups
        self.m_groups: list[tuple[Any, ...]] = []
        self.j_rows: list[tuple[int, dict[str, Any]]] = []  # records parsed by json.loads: log time, record
        self.j_seq: list[int] = []  # place of each of those among all rows read (ties in time keep file order)

    def take(self, c: Any, data: Any) -> None:
        """Read this chunk's solution records out of its uncompressed records `data` (bytes-like)."""
        if self.compact:
            self._take_compact(c, data)
            return
        idx = c.index.get(self.cid)
        if idx is None or not len(idx):
            return
        offs = idx[:, 1].astype(np.int64)
        lens = u64_at(data, offs + 1).astype(np.int64)  # each message's record length
        starts = (offs + _MSG_BODY).tolist()
        ends = (offs + 9 + lens).tolist()
        times = idx[:, 0].astype(np.int64).tolist()
        found = list(map(_RECORD_RE.match, repeat(data), starts, ends))
        if _all_matched(found):  # the daemon's records only: no loop in Python
            self.m_times += times
            self.m_groups += map(_GROUPS, found)
            return
        for t, m, s, e in zip(times, found, starts, ends):
            if m is not None:
                self.m_times.append(t)
                self.m_groups.append(m.groups())
                continue
            body = bytes(data[s:e])
            if b'"solution":{' not in body:
                continue  # not a fresh solve (cached re-publish, stale, no data)
            rec = json.loads(body)
            if rec.get("fresh", True) and rec.get("solution") is not None:
                self.j_seq.append(len(self.m_times) + len(self.j_rows))
                self.j_rows.append((t, rec))

    def _take_compact(self, c: Any, data: Any) -> None:
        idx = c.index.get(self.cid)
        if idx is not None:
            self._ticks.take(data, idx, lambda t, body: block_error(f"{self.path}: chunk at {c.start}", "tick", fmt.decode_ticks_block, fmt.TICKS_NAME, t, body))
        idx = c.index.get(self.tf_cid) if self.tf_cid is not None else None
        if idx is not None:
            match = _TF_RE.fullmatch
            for t, body in message_bodies(data, idx):
                m = match(body)
                if m is not None:  # the recorder's own FrameTransform (format.encode_tf): the seven numbers as json would read them
                    tx, ty, tz, qx, qy, qz, qw = map(float, m.groups())
                    self._tf.append((t, [tx, ty, tz, qw, qx, qy, qz]))
                    continue
                try:
                    r = json.loads(body.tobytes())
                    tr, ro = r["translation"], r["rotation"]
                    self._tf.append((t, [tr["x"], tr["y"], tr["z"], ro["w"], ro["x"], ro["y"], ro["z"]]))
                except (ValueError, KeyError, TypeError):
                    continue  # a transform that is not one: no pose to compare there

    def result(self) -> RecordedSolves:
        """The fresh solves taken, in log-time order (equal times in file order)."""
        if self.compact:
            ticks, self._ticks = self._ticks, BlockBuffer(_tick_shape)
            buf, starts, shapes = ticks.arrays()
            return _compact_columns(_decode_ticks(buf, starts, shapes), self._tf)
        return _columns(self.m_times, self.m_groups, self.j_rows, self.j_seq)


_TICK_SIZES = {2: tuple(np.dtype(dt).itemsize for _, dt in fmt.TICK_COLUMNS), 1: tuple(np.dtype(dt).itemsize for _, dt in fmt.TICK_COLUMNS_1)}


def _tick_shape(body: Any) -> tuple[int, int] | None:
    """(ticks, layout) of a well-formed Ticks block: layout 2 (compact-2, the columns of
    :data:`hexapose.replay.format.TICK_COLUMNS`) or 1 (compact-1: TICK_COLUMNS_1 only); None otherwise.
    compact-2 is tried first: a compact-2 block also starts with a well-formed compact-1 message."""
    n = fmt.seq_block_count(body, _TICK_SIZES[2])
    if n is not None:
        return n, 2
    n = fmt.seq_block_count(body, _TICK_SIZES[1])
    if n is None:
        return None
    # compact-1 only when nothing but padding follows, as decode_ticks_block decides: more bytes
    # are a compact-2 tail, here a malformed one (the decoder raises for it)
    rel = 0
    for size in _TICK_SIZES[1]:
        rel += -rel % 4 + 4
        if n:
            rel += -rel % size
        rel += n * size
    rel += -rel % 4
    return (n, 1) if 4 + rel + 4 > len(body) else None


def _decode_ticks(buf: Any, starts: np.ndarray, shapes: np.ndarray) -> dict[str, np.ndarray]:
    """The columns (TICK_COLUMNS) of all Ticks blocks; compact-1 blocks read cost NaN, dof and
    worst NO_CODE, as :func:`hexapose.replay.format.decode_ticks_block` gives them."""
    if not len(starts):
        return fmt.decode_seq_blocks(buf, starts, np.zeros(0, np.int64), fmt.TICK_COLUMNS)
    counts, layout = shapes[:, 0], shapes[:, 1]
    if np.all(layout == 2):
        return fmt.decode_seq_blocks(buf, starts, counts, fmt.TICK_COLUMNS)
    # compact-1 (an old log) all at once; a mix of layouts (never written by one recorder) block by block, in file order
    groups = [(starts, counts, 1)] if np.all(layout == 1) else [(starts[k : k + 1], counts[k : k + 1], int(layout[k])) for k in range(len(starts))]
    parts = []
    for st, ct, lay in groups:
        part = fmt.decode_seq_blocks(buf, st, ct, fmt.TICK_COLUMNS if lay == 2 else fmt.TICK_COLUMNS_1)
        n = int(ct.sum())
        part.setdefault("cost", np.full(n, np.nan, np.float32))
        part.setdefault("dof", np.full(n, fmt.NO_CODE, np.uint8))
        part.setdefault("worst", np.full(n, fmt.NO_CODE, np.uint8))
        parts.append(part)
    return {name: np.concatenate([p[name] for p in parts]) for name, _ in fmt.TICK_COLUMNS}


def _compact_columns(cols: dict[str, np.ndarray], tf: list[tuple[int, list[float]]]) -> RecordedSolves:
    """The fresh solves of the columns of all compact Ticks blocks.  A solve's pose is known where
    the block's FrameTransform was written at its tick (the newest valid pose of each block)."""
    fl = cols["flags"]
    keep = np.flatnonzero(((fl & fmt.T_FRESH) != 0) & ((fl & fmt.T_SOLVED) != 0))
    t_ns = cols["t_ns"][keep].astype(np.int64)
    order = np.argsort(t_ns, kind="stable")
    keep, t_ns = keep[order], t_ns[order]
    sample = cols["sample"][keep].astype(np.int64)
    lat = cols["latency_ns"][keep].astype(np.int64)
    has_lat = lat != fmt.NO_I64
    set_ns = np.where(has_lat, t_ns - np.where(has_lat, lat, 0), -1)
    status = _code_names(cols["solver_status"][keep], fmt.STATUS_NAMES, True)
    method = _code_names(cols["method"][keep], fmt.METHOD_NAMES, False)
    n = len(keep)
    P, Q = np.full((n, 3), np.nan), np.full((n, 4), np.nan)
    has_pose = np.zeros(n, bool)
    if tf and n:
        tt = np.asarray([t for t, _ in tf], np.int64)
        vals = np.asarray([v for _, v in tf], float)
        pos = np.minimum(np.searchsorted(t_ns, tt), n - 1)
        hit = (t_ns[pos] == tt) & (np.asarray(status, dtype=object)[pos] == "unique")
        P[pos[hit]] = vals[hit, :3]
        Q[pos[hit]] = vals[hit, 3:]
        has_pose[pos[hit]] = True
    return RecordedSolves(t_ns, sample, (sample >= 0) & has_lat, status, method, P, Q, has_pose, set_ns=set_ns)  # type: ignore[arg-type]


def _code_names(codes: np.ndarray, table: dict[int, str], as_text: bool) -> list[Any]:
    """table[code] of each code (not in the table: the code as text when as_text, else None),
    one lookup per distinct code."""
    u, inv = np.unique(np.asarray(codes, np.int64), return_inverse=True)
    names = np.array([table.get(c, str(c) if as_text else None) for c in u.tolist()], dtype=object)
    return names[inv.ravel()].tolist()  # type: ignore[no-any-return]


def _columns(m_times: list[int], m_groups: list[tuple[Any, ...]], j_rows: list[tuple[int, dict[str, Any]]], j_seq: list[int]) -> RecordedSolves:
    # pattern rows, whole columns at once
    if m_groups:
        g_sample, g_fresh, g_status, g_method, g_pos, g_quat = zip(*m_groups)
        fresh = np.array(g_fresh) == b"true"
        seq = np.arange(len(m_groups), dtype=np.int64)
        if j_seq:  # the pattern rows' places among all rows read
            js_arr = np.asarray(j_seq, np.int64) - np.arange(len(j_seq))  # pattern rows read before each json row
            seq += np.searchsorted(js_arr, seq, side="right")
        s_arr = np.array(g_sample)
        has_sample = s_arr != b"null"
        sample = np.where(has_sample, s_arr, b"-1").astype(np.int64)
        t_ns = np.asarray(m_times, np.int64)
        statuses: list[str | None] = _names(g_status)
        methods = _names(g_method)
        P = np.full((len(t_ns), 3), np.nan)
        Q = np.full((len(t_ns), 4), np.nan)
        if None not in g_pos:
            has_pose = np.ones(len(t_ns), bool)
            P, Q = _parse_poses(list(g_pos), 3), _parse_poses(list(g_quat), 4)
        else:
            has_pose = np.array([p is not None for p in g_pos], bool)
            w = np.flatnonzero(has_pose).tolist()
            if w:
                P[w] = _parse_poses([g_pos[k] for k in w], 3)
                Q[w] = _parse_poses([g_quat[k] for k in w], 4)
        if not fresh.all():
            keep = np.flatnonzero(fresh)
            kl = keep.tolist()
            t_ns, sample, has_sample, P, Q, has_pose, seq = t_ns[keep], sample[keep], has_sample[keep], P[keep], Q[keep], has_pose[keep], seq[keep]
            statuses, methods = [statuses[k] for k in kl], [methods[k] for k in kl]
    else:
        t_ns, sample, has_sample, has_pose, seq = np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, bool), np.zeros(0, bool), np.zeros(0, np.int64)
        P, Q, statuses, methods = np.zeros((0, 3)), np.zeros((0, 4)), [], []
    if j_rows:  # records of another shape, then everything in log-time order
        jt, js, jh, jst, jm, jP, jQ, jp = [], [], [], [], [], [], [], []
        for t, rec in j_rows:
            sol = rec["solution"]
            sm = rec.get("sample")
            pose = _pose_of(sol)
            jt.append(t)
            js.append(-1 if sm is None else int(sm))
            jh.append(sm is not None)
            jst.append(sol.get("status", rec.get("status")))
            jm.append(sol.get("method"))
            jp.append(pose is not None)
            jP.append(pose[0] if pose else [math.nan] * 3)
            jQ.append(pose[1] if pose else [math.nan] * 4)
        t_ns = np.concatenate([t_ns, np.asarray(jt, np.int64)])
        seq = np.concatenate([seq, np.asarray(j_seq, np.int64)])
        sample = np.concatenate([sample, np.asarray(js, np.int64)])
        has_sample = np.concatenate([has_sample, np.asarray(jh, bool)])
        has_pose = np.concatenate([has_pose, np.asarray(jp, bool)])
        P = np.concatenate([P, np.asarray(jP, float).reshape(-1, 3)])
        Q = np.concatenate([Q, np.asarray(jQ, float).reshape(-1, 4)])
        statuses, methods = statuses + jst, methods + jm
    order = np.lexsort((seq, t_ns))
    if len(order) and np.any(order != np.arange(len(order))):
        ol = order.tolist()
        statuses = [statuses[i] for i in ol]
        methods = [methods[i] for i in ol]
        t_ns, sample, has_sample, P, Q, has_pose = t_ns[order], sample[order], has_sample[order], P[order], Q[order], has_pose[order]
    return RecordedSolves(t_ns, sample, has_sample, statuses, methods, P, Q, has_pose)  # type: ignore[arg-type]
