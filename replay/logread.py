"""Reading hexapose logs back: frames as numpy arrays, JSON topics, attachments.

:class:`Log` wraps a :class:`~hexapose.replay.scan.Scan` (finished or cut-off
files alike).  Raw CAN frames in the fixed layout (see
:mod:`hexapose.replay.format`) are parsed a whole chunk at a time with numpy;
records that do not match the layout (another writer, an oversized payload)
fall back to ``json.loads`` one by one.
"""

from __future__ import annotations

import json
import os
import tempfile
import tomllib
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np

from . import format as fmt
from .scan import LogError, Scan, scan

#: Hex digit value of each ASCII code (0 for anything else).
_HEX = np.zeros(256, np.uint8)
for _i, _c in enumerate(b"0123456789ABCDEF"):
    _HEX[_c] = _i
for _i, _c in enumerate(b"abcdef"):
    _HEX[_c] = 10 + _i


@dataclass
class Frames:
    """N raw CAN frames, sorted by time.

    t_ns: (N,) int64 wall-clock ns.  id: (N,) int64.  extended, fd, brs, error,
    remote: (N,) bool.  dlc: (N,) int64 bytes.  data: (N, W) uint8, zero past dlc.
    """

    t_ns: np.ndarray
    id: np.ndarray
    extended: np.ndarray
    fd: np.ndarray
    brs: np.ndarray
    error: np.ndarray
    remote: np.ndarray
    dlc: np.ndarray
    data: np.ndarray

    def __len__(self) -> int:
        return len(self.t_ns)

    @classmethod
    def empty(cls, width: int = 8) -> "Frames":
        z = np.zeros(0, np.int64)
        b = np.zeros(0, bool)
        return cls(z, z.copy(), b, b.copy(), b.copy(), b.copy(), b.copy(), z.copy(), np.zeros((0, width), np.uint8))

    @classmethod
    def concat(cls, parts: list["Frames"]) -> "Frames":
        if not parts:
            return cls.empty()
        width = max(p.data.shape[1] for p in parts)
        data = np.concatenate([np.pad(p.data, ((0, 0), (0, width - p.data.shape[1]))) for p in parts])
        f = cls(
            *(np.concatenate([getattr(p, k) for p in parts]) for k in ("t_ns", "id", "extended", "fd", "brs", "error", "remote", "dlc")),
            data=data,
        )
        order = np.argsort(f.t_ns, kind="stable")
        return f.take(order)

    def take(self, idx: np.ndarray) -> "Frames":
        return Frames(*(getattr(self, k)[idx] for k in ("t_ns", "id", "extended", "fd", "brs", "error", "remote", "dlc", "data")))

    def messages(self) -> Iterator[Any]:
        """The frames as python-can ``can.Message`` objects (timestamp in s)."""
        import can

        for i in range(len(self)):
            n = int(self.dlc[i])
            yield can.Message(
                timestamp=int(self.t_ns[i]) / 1e9,
                arbitration_id=int(self.id[i]),
                is_extended_id=bool(self.extended[i]),
                is_fd=bool(self.fd[i]),
                bitrate_switch=bool(self.brs[i]),
                is_error_frame=bool(self.error[i]),
                is_remote_frame=bool(self.remote[i]),
                dlc=n,
                data=bytes(self.data[i, : min(n, self.data.shape[1])]) if not self.remote[i] else b"",
                check=False,
            )


def _digits(rows: np.ndarray, col: int, width: int) -> np.ndarray:
    """Right-aligned decimal field -> int64 (spaces count as leading zeros)."""
    block = rows[:, col : col + width].astype(np.int64) - 48
    block[block < 0] = 0
    weights = 10 ** np.arange(width - 1, -1, -1, dtype=np.int64)
    return block @ weights


def parse_frames_fixed(rows: np.ndarray, max_data: int) -> Frames:
    """Parse (N, record_size) uint8 rows of fixed-layout CanFrame records."""
    c = fmt.FRAME_COLS
    sec = _digits(rows, *c["sec"])
    nsec = _digits(rows, *c["nsec"])
    dlc = _digits(rows, *c["dlc"])
    flags = {k: rows[:, c[k][0]] == ord("t") for k in ("extended", "fd", "brs", "error", "remote")}
    hexcols = rows[:, fmt.FRAME_DATA_COL : fmt.FRAME_DATA_COL + 2 * max_data]
    nib = _HEX[hexcols]
    data = (nib[:, 0::2] << 4) | nib[:, 1::2]
    data[np.arange(max_data)[None, :] >= np.minimum(dlc, max_data)[:, None]] = 0
    return Frames(sec * 1_000_000_000 + nsec, _digits(rows, *c["id"]), flags["extended"], flags["fd"], flags["brs"], flags["error"], flags["remote"], dlc, data)


def parse_frames_json(records: list[tuple[int, bytes]], width: int = 64) -> Frames:
    """Parse CanFrame JSON records one by one (any layout)."""
    n = len(records)
    out = Frames(
        np.zeros(n, np.int64), np.zeros(n, np.int64), np.zeros(n, bool), np.zeros(n, bool), np.zeros(n, bool),
        np.zeros(n, bool), np.zeros(n, bool), np.zeros(n, np.int64), np.zeros((n, width), np.uint8),
    )
    for i, (t, raw) in enumerate(records):
        try:
            r = json.loads(raw)
            ts = r.get("timestamp") or {}
            out.t_ns[i] = int(ts.get("sec", 0)) * 1_000_000_000 + int(ts.get("nsec", 0)) if ts else t
            out.id[i] = int(r["id"])
            for k in ("extended", "fd", "brs", "error", "remote"):
                getattr(out, k)[i] = bool(r.get(k, False))
            data = bytes.fromhex(r.get("data", ""))[:width]
            out.dlc[i] = int(r.get("dlc", len(data)))
            out.data[i, : len(data)] = np.frombuffer(data, np.uint8)
        except (ValueError, KeyError, TypeError) as exc:
            raise LogError(f"malformed CAN frame record at {t} ns: {exc}") from exc
    return out


class Log:
    """One hexapose MCAP log opened for replay (finished or cut off)."""

    def __init__(self, path: str | os.PathLike[str]):
        self.path = Path(path)
        self.scan: Scan = scan(self.path)
        self.attachments: dict[str, bytes] = {a.name: a.data for a in self.scan.attachments}
        self.metadata: dict[str, dict[str, str]] = {m.name: dict(m.metadata) for m in self.scan.metadata}

    def close(self) -> None:
        self.scan.close()

    def __enter__(self) -> "Log":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ what the file says about itself

    @property
    def info(self) -> dict[str, str]:
        return self.metadata.get(fmt.METADATA_NAME, {})

    @property
    def config(self) -> dict[str, Any]:
        raw = self.attachments.get(fmt.ATTACH_CONFIG)
        if raw is None:
            return {}
        try:
            return dict(json.loads(raw))
        except ValueError as exc:
            raise LogError(f"{self.path}: attachment {fmt.ATTACH_CONFIG} is not JSON: {exc}") from exc

    @property
    def fd(self) -> bool:
        return self.info.get("fd") == "true" or bool(self.config.get("bus", {}).get("fd", False))

    def geometry_text(self) -> str | None:
        raw = self.attachments.get(fmt.ATTACH_GEOMETRY)
        return raw.decode() if raw is not None else None

    def geometry(self) -> Any:
        """The recorded geometry (hexapose.solvers.Geometry), with the [solver] sigma overrides of the config applied."""
        from hexapose.solvers import Geometry

        text = self.geometry_text()
        if text is None:
            raise LogError(f"{self.path}: no geometry attached (give --geometry)")
        try:
            g = Geometry.from_dict(tomllib.loads(text), source=f"{self.path}:{fmt.ATTACH_GEOMETRY}")
        except tomllib.TOMLDecodeError as exc:
            raise LogError(f"{self.path}: attached geometry is not TOML: {exc}") from exc
        return apply_sigma_overrides(g, self.config.get("solver", {}))

    def codec(self) -> Any:
        """A Codec built from the attached DBC (the shipped one if none is attached)."""
        from hexapose.daemon.codec import Codec

        raw = self.attachments.get(fmt.ATTACH_DBC)
        if raw is None:
            return Codec.from_dbc(fd=self.fd)
        with tempfile.TemporaryDirectory() as d:
            p = Path(d) / "recorded.dbc"
            p.write_bytes(raw)
            return Codec.from_dbc(p, fd=self.fd)

    # ------------------------------------------------------------------ messages

    def channel_id(self, topic: str) -> int | None:
        return self.scan.topic_channel(topic)

    def frames(self, topic: str = fmt.TOPIC_RX, progress: Callable[[int, int], None] | None = None) -> Frames:
        """Every frame of a CanFrame topic, sorted by time."""
        cid = self.channel_id(topic)
        if cid is None:
            return Frames.empty()
        ch = self.scan.channels[cid]
        fixed = ch.metadata.get(fmt.LAYOUT_KEY) == fmt.LAYOUT
        rsize = int(ch.metadata.get("record_size", "0") or 0)
        max_data = (rsize - fmt.FRAME_DATA_COL - 2) // 2 if fixed else 64
        parts: list[Frames] = []
        chunks = [c for c in self.scan.chunks if cid in c.index]
        for k, c in enumerate(chunks):
            data = np.frombuffer(self.scan.chunk_data(c), np.uint8)
            offs = c.index[cid][:, 1].astype(np.int64)
            # record length field of each message (bytes 1..8 after the offset)
            lens = data[(offs[:, None] + 1 + np.arange(8)[None, :])].copy().view("<u8").ravel().astype(np.int64) - 22
            body = offs + 31
            if fixed:
                good = lens == rsize
                if good.any():
                    rows = np.lib.stride_tricks.sliding_window_view(data, rsize)[body[good]]
                    parts.append(parse_frames_fixed(rows, max_data))
                bad = np.flatnonzero(~good)
            else:
                bad = np.arange(len(offs))
            if len(bad):
                recs = [(int(c.index[cid][i, 0]), data[body[i] : body[i] + lens[i]].tobytes()) for i in bad]
                parts.append(parse_frames_json(recs, max(8, max_data)))
            if progress is not None:
                progress(k + 1, len(chunks))
        return Frames.concat(parts)

    def json_messages(self, topic: str) -> list[tuple[int, dict[str, Any]]]:
        """(log_time ns, record) of a JSON topic, sorted by time."""
        cid = self.channel_id(topic)
        if cid is None:
            return []
        out: list[tuple[int, dict[str, Any]]] = []
        loads = json.loads
        for c in self.scan.chunks:
            idx = c.index.get(cid)
            if idx is None:
                continue
            data = self.scan.chunk_data(c)
            mv = memoryview(data)
            for t, off in idx.tolist():
                length = int.from_bytes(mv[off + 1 : off + 9], "little")
                out.append((t, loads(mv[off + 31 : off + 9 + length].tobytes())))
        out.sort(key=lambda x: x[0])
        return out


def apply_sigma_overrides(geometry: Any, solver_cfg: dict[str, Any]) -> Any:
    """The geometry with the daemon's [solver] length/passive/encoder sigma overrides (None = keep)."""
    over = {k: solver_cfg.get(k) for k in ("length_sigma", "passive_sigma", "encoder_sigma") if solver_cfg.get(k) is not None}
    if not over:
        return geometry
    return replace(geometry, sensors=replace(geometry.sensors, **over))
