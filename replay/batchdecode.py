"""Decode many recorded input frames at once with the codec's compiled DBC tables.

:meth:`hexapose.dbc.codec.Codec.decode` is the reference (one frame, the
daemon's hot path).  Replay has the whole log at hand, so this module applies
the very same tables (``codec.input_layouts``: identifier -> FrameLayout with each
signal's shift, mask, sign, scale divisor, offset, raw range and SNA) and the
very same checks, in the same order, to numpy arrays of frames: error, remote,
unknown identifier, FD/classic format, DLC, CRC-8/SAE-J1850, counter repeat
(per identifier, against the previous frame that passed the CRC), raw range.
Physical values are computed as ``raw / div + offset`` in float64 like the
codec, so the values are bit-identical (tests compare the two on every frame,
garbage included).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from .logread import Frames

_CRC = None


def _crc_table() -> np.ndarray:
    global _CRC
    if _CRC is None:
        from hexapose.dbc.codec import _CRC_TABLE

        _CRC = np.array(_CRC_TABLE, dtype=np.uint8)
    return _CRC


@dataclass
class Decoded:
    """Accepted input frames, in time order.

    index: (M,) positions in the Frames given.  sample: (M,) sample counters.
    t_ns: (M,) receive times.  values: measurement name -> (M,) float64, NaN
    where that frame does not carry the name (or sent SNA).
    rejects: {(arbitration_id, reason): count}.
    """

    index: np.ndarray
    sample: np.ndarray
    t_ns: np.ndarray
    id: np.ndarray
    values: dict[str, np.ndarray]
    rejects: dict[tuple[int, str], int]


def decode_frames(codec: Any, frames: Frames) -> Decoded:
    """Decode every frame; equivalent to calling ``codec.decode`` on each in order
    (for a fresh codec), but vectorised."""
    n = len(frames)
    alive = np.ones(n, bool)
    rejects: dict[tuple[int, str], int] = {}

    def reject(mask: np.ndarray, reason: str) -> None:
        reject_at(np.flatnonzero(mask & alive), reason)

    def reject_at(idx: np.ndarray, reason: str) -> None:
        """Reject frames idx (positions in `frames`, all still alive)."""
        if len(idx):
            ids, counts = np.unique(frames.id[idx], return_counts=True)
            for i, c in zip(ids.tolist(), counts.tolist()):
                rejects[(int(i), reason)] = rejects.get((int(i), reason), 0) + int(c)
            alive[idx] = False

    reject(frames.error, "error_frame")
    reject(frames.remote, "remote_frame")
    inputs = codec.input_layouts  # the codec's compiled tables are the single source of truth
    known = np.isin(frames.id, np.fromiter(inputs, np.int64, len(inputs)))
    reject(~known | frames.extended, "unknown_id")
    table = _crc_table()
    names: list[str] = sorted({f.name for lay in inputs.values() for f in lay.measurements})
    accepted: list[tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]] = []  # per identifier: frames, counters, values
    for fid, lay in inputs.items():
        sel = np.flatnonzero(alive & (frames.id == fid))
        if not len(sel):
            continue
        fmt_bad = frames.fd[sel] != lay.is_fd
        reject_at(sel[fmt_bad], "frame_format")
        sel = sel[~fmt_bad]
        dlc_bad = frames.dlc[sel] != lay.length
        reject_at(sel[dlc_bad], "dlc")
        sel = sel[~dlc_bad]
        if not len(sel):
            continue
        data = frames.data[sel, : lay.length]
        planes = np.ascontiguousarray(data.T)  # byte k of every frame contiguous: the CRC walks the bytes
        crc = np.full(len(sel), lay.crc_init, np.uint8)
        step = np.empty_like(crc)
        for k in range(1, lay.length):
            np.bitwise_xor(crc, planes[k], out=step)
            np.take(table, step, out=crc)
        crc_bad = (crc ^ 0xFF) != planes[0]
        reject_at(sel[crc_bad], "crc")
        sel = sel[~crc_bad]
        data = data[~crc_bad]
        if not len(sel):
            continue
        words = _little_words(data)
        c = lay.counter
        counter = _field(words, c.shift, c.length).astype(np.int64)
        repeat = np.zeros(len(sel), bool)
        repeat[1:] = counter[1:] == counter[:-1]
        reject_at(sel[repeat], "counter_repeat")
        keep = ~repeat
        sel, words, counter = sel[keep], [w[keep] for w in words], counter[keep]
        range_bad = np.zeros(len(sel), bool)
        vals: dict[str, np.ndarray] = {}
        for f in lay.measurements:
            raw = _field(words, f.shift, f.length).astype(np.int64)
            if f.sign:
                raw = np.where(raw & f.sign, raw - (f.mask + 1), raw)
            sna = (raw == f.sna) if f.sna is not None else np.zeros(len(sel), bool)
            range_bad |= ~sna & ((raw < f.lo) | (raw > f.hi))
            v = raw / f.div + f.offset
            v[sna] = np.nan
            vals[f.name] = v
        reject_at(sel[range_bad], "range")
        if range_bad.any():
            ok = ~range_bad
            sel, counter, vals = sel[ok], counter[ok], {k: v[ok] for k, v in vals.items()}
        accepted.append((sel, counter, vals))
    # the accepted frames are final only now: place each identifier's values at its frames' rank among them
    idx = np.flatnonzero(alive)
    m = len(idx)
    everything = m == n
    rank = None if everything else np.cumsum(alive) - 1
    values = {k: np.full(m, np.nan) for k in names}
    sample = np.zeros(m, np.int64)
    for sel, counter, vals in accepted:
        at = sel if everything else rank[sel]  # type: ignore[index]
        for name, v in vals.items():
            values[name][at] = v
        sample[at] = counter
    if everything:
        return Decoded(idx, sample, frames.t_ns, frames.id, values, rejects)
    return Decoded(idx, sample, frames.t_ns[idx], frames.id[idx], values, rejects)


def _little_words(data: np.ndarray) -> list[np.ndarray]:
    """The payload as little-endian uint64 words (word k holds bytes 8k..8k+7)."""
    n, length = data.shape
    padded = np.zeros((n, (length + 7) // 8 * 8), np.uint8)
    padded[:, :length] = data
    w = padded.view("<u8")
    return [w[:, k].copy() for k in range(w.shape[1])]


def _field(words: list[np.ndarray], shift: int, length: int) -> np.ndarray:
    """Bits [shift, shift+length) of the little-endian payload, as uint64 (length <= 64)."""
    k, s = divmod(shift, 64)
    mask = np.uint64((1 << length) - 1) if length < 64 else np.uint64(0xFFFFFFFFFFFFFFFF)
    lo = words[k] >> np.uint64(s)
    if s + length > 64 and k + 1 < len(words):
        lo = lo | (words[k + 1] << np.uint64(64 - s))
    return lo & mask
