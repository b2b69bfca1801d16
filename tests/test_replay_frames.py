"""Reading raw frames back: the whole-array fixed-layout parser equals json.loads on every record, odd frames included."""

from __future__ import annotations

import os
from pathlib import Path

import can
import numpy as np
import pytest

from hexapose.replay import format as fmt
from hexapose.replay.logread import Log, parse_frames_json
from hexapose.replay.recorder import Recorder
from hexapose.replay.scan import iter_chunk_messages

FIELDS = ("t_ns", "id", "extended", "fd", "brs", "error", "remote", "dlc", "data")


def _odd_frames(n: int, seed: int) -> list[tuple[can.Message, int]]:
    rng = np.random.default_rng(seed)
    out = []
    t = 1_700_000_000_000_000_000
    for k in range(n):
        t += int(rng.integers(1, 3_000_000_000))  # up to 3 s apart: every digit of sec and nsec moves
        kind = k % 9
        if kind == 0:
            m = can.Message(arbitration_id=int(rng.integers(0, 0x1FFFFFFF)), is_extended_id=True, data=os.urandom(8))
        elif kind == 1:
            m = can.Message(arbitration_id=0x123, is_remote_frame=True, dlc=int(rng.integers(0, 9)))
        elif kind == 2:
            m = can.Message(arbitration_id=0, is_error_frame=True, data=b"\x04\x00", check=False)
        elif kind == 3:
            m = can.Message(arbitration_id=0x7FF, data=os.urandom(int(rng.integers(0, 8))))  # short payload
        elif kind == 4:
            m = can.Message(arbitration_id=0x100, is_fd=True, bitrate_switch=True, data=os.urandom(64))  # too long for the classic layout
        else:
            m = can.Message(arbitration_id=0x100 + kind, data=os.urandom(8))
        out.append((m, t))
    return out


@pytest.mark.parametrize("fd", [False, True])
def test_fixed_parser_equals_json_on_odd_frames(tmp_path: Path, fd: bool) -> None:
    """The JSON encoding (logs of hexapose <= 0.1)."""
    rec = Recorder(tmp_path, fsync=False, fd=fd, chunk_seconds=0.01, encoding="json").start()
    for m, t in _odd_frames(3000, seed=int(fd)):
        rec.frame_in(m, t)
    rec.close()
    with Log(rec.files[0]) as log:
        fast = log.frames()
        cid = log.channel_id(fmt.TOPIC_RX)
        assert len(log.scan.chunks) > 1
        recs = sorted(((t, d) for _, t, d in iter_chunk_messages(log.scan, {cid})), key=lambda x: x[0])
    slow = parse_frames_json(recs, fast.data.shape[1])
    assert len(fast) == 3000
    for k in FIELDS:
        assert np.array_equal(getattr(fast, k), getattr(slow, k)), k
    assert fast.fd.any() and fast.remote.any() and fast.error.any() and fast.extended.any() and (fast.dlc < 8).any()


@pytest.mark.parametrize("fd", [False, True])
def test_compact_blocks_keep_every_frame_exactly(tmp_path: Path, fd: bool) -> None:
    """The compact encoding: odd frames (remote, error, extended, short, 64-byte FD in a classic
    recorder) come back field for field, through blocks of both data widths."""
    frames = _odd_frames(3000, seed=10 + int(fd))
    rec = Recorder(tmp_path, fsync=False, fd=fd, chunk_seconds=0.01).start()
    for m, t in frames:
        rec.frame_in(m, t)
    rec.close()
    with Log(rec.files[0]) as log:
        got = log.frames()
        assert len(log.scan.chunks) > 1
        widths = set()
        for _, t, d in iter_chunk_messages(log.scan, {log.channel_id(fmt.TOPIC_RX)}):
            widths.add(fmt.decode_frames_block(d)["data"].shape[1])
    assert widths <= {8, 64} and 64 in widths
    assert len(got) == 3000 and got.t_ns.tolist() == [t for _, t in frames]
    assert got.id.tolist() == [m.arbitration_id for m, _ in frames]
    for k, attr in (("extended", "is_extended_id"), ("fd", "is_fd"), ("brs", "bitrate_switch"), ("error", "is_error_frame"), ("remote", "is_remote_frame")):
        assert getattr(got, k).tolist() == [bool(getattr(m, attr)) for m, _ in frames], k
    assert got.dlc.tolist() == [m.dlc for m, _ in frames]
    for i, (m, _) in enumerate(frames):
        n = min(m.dlc, got.data.shape[1]) if not m.is_remote_frame else 0
        assert bytes(got.data[i, :n]) == bytes(m.data)[:n] and not got.data[i, n:].any()


def test_a_channel_without_the_fixed_layout_is_read_with_json(tmp_path: Path) -> None:
    """Another writer's CanFrame records (no layout metadata, keys in another order) read the same."""
    import json

    from mcap.writer import Writer

    frames = _odd_frames(200, seed=7)
    path = tmp_path / "other.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema("hexapose.CanFrame", "jsonschema", fmt.schema_bytes(fmt.CAN_FRAME_SCHEMA))
        cid = w.register_channel(fmt.TOPIC_RX, "json", sid)
        for m, t in frames:
            r = {"data": bytes(m.data).hex(), "dlc": m.dlc, "id": m.arbitration_id, "timestamp": {"nsec": t % 10**9, "sec": t // 10**9},
                 "extended": m.is_extended_id, "fd": m.is_fd, "brs": m.bitrate_switch, "error": m.is_error_frame, "remote": m.is_remote_frame}
            w.add_message(cid, t, json.dumps(r).encode(), t)
        w.finish()
    with Log(path) as log:
        got = log.frames()
    assert got.t_ns.tolist() == [t for _, t in frames]
    assert got.id.tolist() == [m.arbitration_id for m, _ in frames]
    assert [bytes(got.data[i, : got.dlc[i]]) for i in range(len(got)) if not got.remote[i]] == [bytes(m.data) for m, _ in frames if not m.is_remote_frame]


def test_one_pass_buffers_hold_each_chunks_records(tmp_path: Path) -> None:
    """Scan.buffers: the same bytes as chunk_data for every chunk, cached or not, through one reused buffer."""
    rec = Recorder(tmp_path, fsync=False, chunk_seconds=0.01, encoding="json").start()
    frames = _odd_frames(1000, seed=3)
    for k in range(30):
        for m, t in frames:
            rec.frame_in(m, t + k * 10**10)
    rec.close()
    with Log(rec.files[0]) as log:
        chunks = log.scan.chunks
        cache = log.scan._cache
        before = set(cache)
        assert 0 < len(before) < len(chunks)  # some chunks cached by the scan, some not
        got = [(c, bytes(d)) for c, d in log.scan.buffers(chunks)]
        assert set(cache) == before  # the pass added nothing to the cache
        want = [log.scan.chunk_data(c) for c in chunks]
    assert [c for c, _ in got] == chunks
    assert [d for _, d in got] == want


def _blocks(log: Log, topic: str) -> list[bytes]:
    return [bytes(d) for _, _, d in iter_chunk_messages(log.scan, {log.channel_id(topic)})]


def _frames_decodes(body: bytes) -> bool:
    try:
        fmt.decode_frames_block(body)
    except ValueError:
        return False
    return True


def _recorded_rx_blocks(tmp_path: Path, n: int, seed: int) -> list[bytes]:
    """The CanFrames blocks of /can/rx of an FD log of n odd frames, in small chunks."""
    rec = Recorder(tmp_path, fsync=False, fd=True, chunk_seconds=0.01).start()
    for m, t in _odd_frames(n, seed=seed):
        rec.frame_in(m, t)
    rec.close()
    with Log(rec.files[0]) as log:
        return _blocks(log, fmt.TOPIC_RX)


def test_many_blocks_decode_as_each_block_alone(tmp_path: Path) -> None:
    """decode_frames_blocks (one gather per column over many blocks, both data widths) gives
    exactly the columns of decode_frames_block block by block, concatenated."""
    bodies = _recorded_rx_blocks(tmp_path, 2000, 21)
    shapes = [fmt.frames_block_shape(b) for b in bodies]
    assert len(bodies) > 3 and None not in shapes and {w for w, _ in shapes} == {8, 64}  # type: ignore[misc]
    one = [fmt.decode_frames_block(b) for b in bodies]
    assert [(c["data"].shape[1], len(c["t_ns"])) for c in one] == shapes
    starts = np.cumsum([0] + [len(b) for b in bodies[:-1]])
    got = fmt.decode_frames_blocks(b"".join(bodies), starts, np.array([w for w, _ in shapes]), np.array([n for _, n in shapes]))  # type: ignore[misc]
    for k in ("t_ns", "id", "flags", "dlc"):
        want = np.concatenate([c[k] for c in one])
        assert got[k].dtype == want.dtype and np.array_equal(got[k], want), k
    want = np.concatenate([np.pad(c["data"], ((0, 0), (0, 64 - c["data"].shape[1]))) for c in one])
    assert np.array_equal(got["data"], want)


def test_block_shape_check_accepts_exactly_what_the_decoder_accepts(tmp_path: Path) -> None:
    """frames_block_shape refuses a block exactly when decode_frames_block raises: every cut of a
    real block, and blocks with a count, the header or the width changed."""
    bodies = _recorded_rx_blocks(tmp_path, 300, 22)
    rng = np.random.default_rng(0)
    tried = refused = 0
    for body in bodies[:3]:
        variants = [body[:n] for n in range(len(body) + 1)] + [body + b"\0" * 3]
        for _ in range(300):
            b = bytearray(body)
            pos = int(rng.choice([0, 1, 4, 8, 9, 10, 11, int(rng.integers(0, len(b)))]))
            b[pos] = int(rng.integers(0, 256))
            variants.append(bytes(b))
        for v in variants:
            ok = fmt.frames_block_shape(v) is not None
            assert ok == _frames_decodes(v), (len(v), v[:16].hex())
            tried += 1
            refused += not ok
    assert refused > 100 and tried - refused > 20


def test_a_malformed_block_is_named_as_the_decoder_says(tmp_path: Path) -> None:
    """A CanFrames block cut short (another writer: the chunk's CRC is right) fails the read
    with one LogError naming the file, the chunk, the block's time and the decoder's reason."""
    from mcap.writer import Writer

    from hexapose.replay.scan import LogError

    rec = Recorder(tmp_path, fsync=False).start()
    for m, t in _odd_frames(50, seed=23):
        rec.frame_in(m, t)
    rec.close()
    with Log(rec.files[0]) as log:
        good = _blocks(log, fmt.TOPIC_RX)[0]
    cut = good[: len(good) - 5]
    with pytest.raises(ValueError) as exc:
        fmt.decode_frames_block(cut)
    path = tmp_path / "other.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema(fmt.CAN_FRAMES_NAME, "ros2msg", fmt.CAN_FRAMES_MSG.encode())
        cid = w.register_channel(fmt.TOPIC_RX, "cdr", sid)
        w.add_message(cid, 1_000, good, 1_000)
        w.add_message(cid, 2_000, cut, 2_000)
        w.finish()
    with Log(path) as log, pytest.raises(LogError) as err:
        log.frames()
    msg = str(err.value)
    assert msg.startswith(f"{path}: chunk at ") and msg.endswith(f": malformed frame block at 2000 ns: {exc.value}")
