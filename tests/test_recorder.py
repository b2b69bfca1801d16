"""The MCAP recorder: round trip through mcap's readers, drops, rotation, retention, I/O errors."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import can
import jsonschema
import pytest
from mcap.reader import NonSeekingReader, SeekingReader, make_reader

from hexapose.replay import format as fmt
from hexapose.replay.logread import Log
from hexapose.replay.recorder import Recorder, log_files


def _frames(n: int, t0: float, rate: float = 20000.0) -> list[can.Message]:
    return [
        can.Message(
            timestamp=t0 + i / rate,
            arbitration_id=0x100 + i % 7,
            is_extended_id=(i % 11 == 0),
            data=bytes((i + k) & 0xFF for k in range(i % 9)),
        )
        for i in range(n)
    ]


def _solution(i: int, valid: bool = True) -> dict:
    return {
        "tick": i,
        "sample": i & 0xFF,
        "status": "unique" if valid else "stale",
        "valid": valid,
        "pose": {"position": [0.01 * i, -0.002, 0.7], "quaternion": [1.0, 0.0, 0.0, 0.0]} if valid else None,
        "residuals": {"t1_2": 1e-7},
        "cost": float("nan"),  # must come out as null (strict JSON)
    }


def _read_all(path: Path, seeking: bool) -> list[tuple[str, int, bytes]]:
    with open(path, "rb") as f:
        reader = SeekingReader(f) if seeking else NonSeekingReader(f)
        return [(ch.topic, m.log_time, m.data) for _, ch, m in reader.iter_messages(log_time_order=False)]


def _record(tmp_path: Path, n_frames: int = 2000, n_sol: int = 100, thread: bool = True, t0: float | None = None, **kw) -> tuple[Recorder, list[can.Message]]:
    """`thread` False: no writer thread, the caller pumps after every record (the recorder process's child)."""
    rec = Recorder(tmp_path, config={"loop": {"rate": 500}}, geometry="name = 'x'\n", metadata={"method": "four_angles"}, fsync=False, **kw)
    rec.start(thread=thread)
    frames = _frames(n_frames, time.time() if t0 is None else t0)
    for i, m in enumerate(frames):
        rec.frame_in(m)
        if i % (n_frames // n_sol) == 0:
            t = int(m.timestamp * 1e9)
            rec.sample_set(t, i & 0xFF, {"L1": 0.5, "t1_1": 0.1})
            rec.solution(t, _solution(i // (n_frames // n_sol), valid=(i % 3 != 0)))
            rec.frame_out(can.Message(arbitration_id=0x300, data=b"\x01\x02"), t + 1000)
        if not thread:
            rec.pump()
    rec.diagnostics(time.time_ns(), {"ticks": n_sol})
    rec.close()
    return rec, frames


def test_recorder_without_a_thread_writes_the_same_log(tmp_path: Path) -> None:
    """start(thread=False) + pump(): the same frames and ticks as with the writer thread, and no thread runs."""
    before = threading.active_count()
    runs = {}
    for thread in (True, False):
        rec, frames = _record(tmp_path / str(thread), thread=thread, t0=1_700_000_000.0)
        assert rec.state()["state"] == "closed" and rec.state()["dropped"] == 0 and rec._thread is (None if not thread else rec._thread)
        [path] = log_files(tmp_path / str(thread))
        rx, ticks = [], []
        for topic, _, data in _read_all(path, True):
            if topic == fmt.TOPIC_RX:
                b = fmt.decode_frames_block(data)
                rx += list(zip(b["t_ns"].tolist(), b["id"].tolist()))
            elif topic == fmt.TOPIC_SOLUTION:
                c = fmt.decode_ticks_block(data)
                ticks += list(zip(c["t_ns"].tolist(), c["tick"].tolist(), c["flags"].tolist()))
        runs[thread] = (sorted(rx), sorted(ticks))
        assert len(rx) == len(frames) and len(ticks) == 100
    assert runs[True] == runs[False]
    assert threading.active_count() == before


@pytest.mark.parametrize("seeking", [True, False])
def test_round_trip_both_readers(tmp_path: Path, seeking: bool) -> None:
    """The JSON encoding (hexapose <= 0.1, still written on request): one message per record."""
    rec, frames = _record(tmp_path, encoding="json")
    st = rec.state()
    assert st["state"] == "closed" and st["dropped"] == 0 and st["error"] is None
    [path] = log_files(tmp_path)
    msgs = _read_all(path, seeking)
    rx = [(t, json.loads(d)) for topic, t, d in msgs if topic == fmt.TOPIC_RX]
    assert len(rx) == len(frames)
    for (t, r), m in zip(sorted(rx, key=lambda x: x[0]), frames):
        assert t == round(m.timestamp * 1e9)
        assert r["timestamp"]["sec"] * 10**9 + r["timestamp"]["nsec"] == t
        assert r["id"] == m.arbitration_id and r["extended"] == m.is_extended_id and r["dlc"] == m.dlc
        assert bytes.fromhex(r["data"]) == bytes(m.data)
        jsonschema.validate(r, fmt.CAN_FRAME_SCHEMA)
    topics = [m[0] for m in msgs]
    assert topics.count(fmt.TOPIC_SOLUTION) == 100
    assert topics.count(fmt.TOPIC_SAMPLE_SET) == 100
    assert topics.count(fmt.TOPIC_TX) == 100
    n_valid = sum(1 for i in range(100) if (i * 20) % 3 != 0)
    assert topics.count(fmt.TOPIC_TF) == n_valid
    assert topics.count(fmt.TOPIC_DIAGNOSTICS) == 1
    sol = [json.loads(d) for topic, _, d in msgs if topic == fmt.TOPIC_SOLUTION]
    assert all(s["cost"] is None for s in sol)
    diag = [json.loads(d) for topic, _, d in msgs if topic == fmt.TOPIC_DIAGNOSTICS][0]
    assert diag["ticks"] == 100 and diag["recorder"]["state"] == "recording"


def test_fixed_layout_frames_have_one_length(tmp_path: Path) -> None:
    _record(tmp_path, encoding="json")
    [path] = log_files(tmp_path)
    lengths = {len(d) for topic, _, d in _read_all(path, True) if topic in (fmt.TOPIC_RX, fmt.TOPIC_TX)}
    assert lengths == {fmt.frame_record_size(8)}


@pytest.mark.parametrize("seeking", [True, False])
def test_compact_round_trip_independent_reader(tmp_path: Path, seeking: bool) -> None:
    """The compact encoding read back by mcap's readers and mcap-ros2-support's CDR decoder
    (no hexapose code): every frame, every tick, in blocks."""
    from mcap_ros2.decoder import DecoderFactory

    rec, frames = _record(tmp_path)
    st = rec.state()
    assert st["state"] == "closed" and st["dropped"] == 0 and st["error"] is None
    [path] = log_files(tmp_path)
    dec = DecoderFactory()
    rx, tx, ticks, topics = [], [], [], []
    with open(path, "rb") as f:
        reader = SeekingReader(f) if seeking else NonSeekingReader(f)
        for schema, ch, m in reader.iter_messages(log_time_order=False):
            topics.append(ch.topic)
            if ch.message_encoding != "cdr":
                continue
            assert schema.encoding == "ros2msg"
            msg = dec.decoder_for("cdr", schema)(m.data)
            if ch.topic == fmt.TOPIC_SOLUTION:
                ticks += list(zip(msg.t_ns, msg.tick, msg.sample, msg.status_code, msg.flags))
                continue
            n, w = len(msg.t_ns), msg.data_width
            assert m.log_time == msg.t_ns[0] and w == 8
            planes = bytes(msg.data)
            for k in range(n):
                data = bytes(planes[j * n + k] for j in range(w))[: msg.dlc[k]]
                (rx if ch.topic == fmt.TOPIC_RX else tx).append((msg.t_ns[k], msg.id[k], msg.flags[k], msg.dlc[k], data))
    assert len(rx) == len(frames) and topics.count(fmt.TOPIC_RX) < len(frames) / 100  # blocks, not one message per frame
    for (t, fid, fl, dlc, data), m in zip(sorted(rx), frames):
        assert t == round(m.timestamp * 1e9) and fid == m.arbitration_id and dlc == m.dlc and data == bytes(m.data)
        assert bool(fl & fmt.F_EXTENDED) == m.is_extended_id
    assert len(tx) == 100 and all(x[1] == 0x300 and x[4] == b"\x01\x02" for x in tx)
    assert [x[1] for x in sorted(ticks)] == list(range(100))
    assert all(bool(x[4] & fmt.T_VALID) == ((i * 20) % 3 != 0) for i, x in enumerate(sorted(ticks)))
    assert fmt.TOPIC_SAMPLE_SET not in topics and topics.count(fmt.TOPIC_DIAGNOSTICS) == 1


def test_single_frames_are_packed_by_the_writer_within_a_block_span(tmp_path: Path) -> None:
    """frame_in's single frames (queued as they come, packed on the writer's side): every frame in
    order with its time, no block spanning more than BLOCK_NS, and a frame without a receive time
    stamped when it is written (after the call, before the file is closed)."""
    rec = Recorder(tmp_path, fsync=False).start()
    t0 = 1_700_000_000.0
    frames = [can.Message(timestamp=t0 + 1e-3 * i, arbitration_id=0x100 + i % 7, data=bytes([i & 0xFF] * 8)) for i in range(3000)]
    for m in frames:
        rec.frame_in(m)
    before = time.time_ns()
    rec.frame_in(can.Message(timestamp=0.0, arbitration_id=0x7FF, data=b"\x01"))
    rec.close()
    after = time.time_ns()
    [path] = log_files(tmp_path)
    rows, spans = [], []
    for topic, _, data in _read_all(path, True):
        if topic == fmt.TOPIC_RX:
            b = fmt.decode_frames_block(data)
            t = b["t_ns"].tolist()
            spans.append(max(t) - min(t))
            rows += list(zip(t, b["id"].tolist()))
    assert rows[:-1] == [(round(m.timestamp * 1e9), m.arbitration_id) for m in frames]
    assert rows[-1][1] == 0x7FF and before <= rows[-1][0] <= after
    assert len(spans) >= 3000 * 1e6 // fmt.BLOCK_NS and max(spans) < fmt.BLOCK_NS


def test_frame_transform_matches_foxglove_shape(tmp_path: Path) -> None:
    _record(tmp_path)
    [path] = log_files(tmp_path)
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        [ch] = [c for c in summary.channels.values() if c.topic == fmt.TOPIC_TF]
        schema = summary.schemas[ch.schema_id]
        assert schema.name == "foxglove.FrameTransform" and schema.encoding == "jsonschema" and ch.message_encoding == "json"
        registered = json.loads(schema.data)
        tfs = [json.loads(m.data) for _, _, m in reader.iter_messages(topics=[fmt.TOPIC_TF])]
    # Foxglove's schema: these five required keys, Vector3 x/y/z, Quaternion x/y/z/w, time sec/nsec.
    assert set(registered["required"]) == {"timestamp", "parent_frame_id", "child_frame_id", "translation", "rotation"}
    assert tfs
    for tf in tfs:
        jsonschema.validate(tf, registered)
        assert tf["parent_frame_id"] == "base" and tf["child_frame_id"] == "platform"
        assert set(tf["translation"]) == {"x", "y", "z"} and set(tf["rotation"]) == {"x", "y", "z", "w"}
        assert tf["rotation"]["w"] == 1.0 and tf["translation"]["z"] == 0.7


def test_log_is_self_contained(tmp_path: Path) -> None:
    _record(tmp_path)
    [path] = log_files(tmp_path)
    with open(path, "rb") as f:
        reader = make_reader(f)
        att = {a.name: a.data for a in reader.iter_attachments()}
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    assert att[fmt.ATTACH_GEOMETRY] == b"name = 'x'\n"
    assert json.loads(att[fmt.ATTACH_CONFIG]) == {"loop": {"rate": 500}}
    assert meta["hexapose"]["method"] == "four_angles" and meta["hexapose"]["version"]
    assert meta["config"] == {"loop.rate": "500"}


class _StalledRecorder(Recorder):
    """A recorder whose writer waits for `gate` before draining (to fill the queue on purpose)."""

    gate: threading.Event

    def _drain(self, complete: bool = False) -> None:
        if self.gate.is_set():
            super()._drain(complete)


def test_full_queue_drops_counts_and_logs(tmp_path: Path) -> None:
    rec = _StalledRecorder(tmp_path, queue_size=50, fsync=False)
    rec.gate = threading.Event()
    rec.start()
    for m in _frames(500, time.time()):
        rec.frame_in(m)  # never blocks
    rec.solution(time.time_ns(), _solution(1))
    st = rec.state()
    assert st["dropped"] == 451 and st["dropped_by_topic"] == {fmt.TOPIC_RX: 450, fmt.TOPIC_SOLUTION: 1}
    rec.gate.set()
    rec.close()
    [path] = log_files(tmp_path)
    msgs = _read_all(path, True)
    with Log(path) as log:
        assert log.record_counts()[fmt.TOPIC_RX] == 50
    events = [json.loads(d) for topic, _, d in msgs if topic == fmt.TOPIC_RECORDER]
    drops = [e for e in events if e["event"] == "dropped"]
    assert sum(e["dropped"] for e in drops) == 451 and drops[-1]["dropped_total"] == 451


def test_rotate_by_size_and_on_request_with_retention(tmp_path: Path) -> None:
    rec = Recorder(tmp_path, rotate_bytes=60_000, keep_files=3, fsync=False, chunk_seconds=0.02, geometry="g = 1\n")
    rec.start()
    t0 = time.time()
    sent = 0
    while len(rec.files) < 6 and time.time() - t0 < 30:
        for m in _frames(200, time.time()):
            rec.frame_in(m)
            sent += 1
        time.sleep(0.03)
    assert len(rec.files) >= 6
    rec.rotate()
    n = len(rec.files)
    deadline = time.time() + 5
    while len(rec.files) == n and time.time() < deadline:
        time.sleep(0.01)
    assert len(rec.files) == n + 1
    rec.close()
    left = log_files(tmp_path)
    assert [str(p) for p in left] == rec.files[-3:]  # the three newest, oldest deleted
    for p in left:
        with open(p, "rb") as f:
            reader = make_reader(f)
            assert {a.name for a in reader.iter_attachments()} >= {fmt.ATTACH_GEOMETRY}
            events = [json.loads(m.data)["event"] for _, _, m in reader.iter_messages(topics=[fmt.TOPIC_RECORDER])]
            assert events[0] == "start" and events[-1] == "stop"
            assert p.name.startswith("hexapose-") and p.suffix == ".mcap"


def test_retention_by_bytes(tmp_path: Path) -> None:
    for i in range(5):  # old files from an earlier run, 10 kB each
        (tmp_path / f"hexapose-2020010{i + 1}-000000.mcap").write_bytes(b"x" * 10_000)
    (tmp_path / "unrelated.mcap").write_bytes(b"y" * 50_000)
    rec = Recorder(tmp_path, keep_bytes=25_000, dbc="VERSION \"\"\n", fsync=False).start()
    rec.close()
    names = sorted(p.name for p in tmp_path.iterdir())
    assert "unrelated.mcap" in names
    assert "hexapose-20200105-000000.mcap" in names and "hexapose-20200104-000000.mcap" in names
    assert "hexapose-20200103-000000.mcap" not in names


def test_unwritable_directory_is_a_state_not_an_exception(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    rec = Recorder(blocker / "logs").start()
    st = rec.state()
    assert st["state"] == "error" and "cannot create" in st["error"]
    rec.frame_in(can.Message(arbitration_id=1))
    assert rec.state()["dropped"] == 1
    rec.close()


def test_bad_options_fail_at_construction(tmp_path: Path) -> None:
    from hexapose.replay.errors import RecordingError

    with pytest.raises(RecordingError, match="chunk_seconds"):
        Recorder(tmp_path, chunk_seconds=2.0)
    with pytest.raises(RecordingError, match="compression"):
        Recorder(tmp_path, compression="gzip")
    with pytest.raises(RecordingError, match="geometry"):
        Recorder(tmp_path, geometry=tmp_path / "missing.toml")


DISK_FULL_SCRIPT = textwrap.dedent(
    """
    import json, resource, signal, sys, time
    import can
    from hexapose.replay.recorder import Recorder
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)   # EFBIG instead of being killed
    resource.setrlimit(resource.RLIMIT_FSIZE, (200_000, 200_000))
    rec = Recorder(sys.argv[1], fsync=False, chunk_seconds=0.02).start()
    ticks = 0
    err_tick = None
    t0 = time.time()
    while time.time() - t0 < 20:
        for i in range(100):
            rec.frame_in(can.Message(timestamp=time.time(), arbitration_id=0x100 + i, data=bytes(8)))
        rec.solution(time.time_ns(), {"tick": ticks, "status": "unique", "pose": None})
        ticks += 1                     # the "loop" keeps going
        if err_tick is None and rec.state()["state"] == "error":
            err_tick = ticks
        if err_tick is not None and ticks > err_tick + 50:
            break
        time.sleep(0.002)
    rec.close()
    print(json.dumps({"ticks": ticks, "err_tick": err_tick, "state": rec.state()}))
    """
)


def test_disk_full_leaves_caller_running(tmp_path: Path) -> None:
    out = subprocess.run([sys.executable, "-c", DISK_FULL_SCRIPT, str(tmp_path)], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    res = json.loads(out.stdout)
    assert res["err_tick"] is not None, res
    assert res["ticks"] > res["err_tick"] + 50  # the loop went on after recording failed
    st = res["state"]
    assert st["state"] == "error" and "File too large" in st["error"] and st["dropped"] > 0
    # what was written before the failure is still readable up to the last complete chunk
    from hexapose.replay.recover import scan

    [path] = log_files(tmp_path)
    assert scan(path).messages > 0
