"""The recorder in a child process: same records as in-process, nothing lost, the caller never waits."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import can
import pytest
from mcap.reader import make_reader

from hexapose.daemon.config import config_from_dict
from hexapose.daemon.run import Daemon
from hexapose.replay.logread import Log
from hexapose.replay.recorder import Recorder
from hexapose.replay.recorder_process import RecorderProcess
from hexapose.replay.errors import RecordingError


def _counts(path: str | Path) -> dict[str, int]:
    """Records per topic (frames, ticks, messages) of a finished, indexed file."""
    with open(path, "rb") as fh:
        s = make_reader(fh).get_summary()
    assert s is not None and s.statistics is not None  # finished: summary and statistics present
    with Log(path) as log:
        return log.record_counts()


def _frame(k: int) -> can.Message:
    return can.Message(arbitration_id=0x100 + k % 4, data=bytes((k + i) % 256 for i in range(8)), timestamp=1.7e9 + k * 1e-3)


def _feed(rec: object, n: int, start: int = 0) -> None:
    for k in range(start, start + n):
        rec.frame_in(_frame(k))  # type: ignore[attr-defined]
        rec.sample_set(1_700_000_000_000_000_000 + k, k, {"L1": 0.5 + k * 1e-6})  # type: ignore[attr-defined]
        rec.solution(1_700_000_000_000_000_000 + k, {"tick": k, "valid": True,  # type: ignore[attr-defined]
                                                     "pose": {"position": [0.0, 0.0, 0.5], "quaternion": [1.0, 0.0, 0.0, 0.0]}})


def test_same_records_as_in_process(tmp_path: Path) -> None:
    rp = RecorderProcess(tmp_path / "p", fsync=False).start()
    assert rp.state()["state"] == "recording"
    assert rp.state()["process"]["running"]
    _feed(rp, 3000)
    rp.close()
    st = rp.state()
    assert st["state"] == "closed" and st["error"] is None and st["dropped"] == 0
    assert not st["process"]["running"] and rp.child_cpu_s > 0
    (f,) = rp.files
    got = _counts(f)
    ref = Recorder(tmp_path / "t", fsync=False).start()
    _feed(ref, 3000)
    ref.close()
    want = _counts(ref.files[0])
    for topic in ("/can/rx", "/hexapose/solution"):
        assert got[topic] == want[topic] == 3000
    assert got["/hexapose/platform_tf"] == want["/hexapose/platform_tf"] > 0
    # the records themselves are the same as the in-process recorder writes
    with Log(f) as a, Log(ref.files[0]) as b:
        fa, fb = a.frames(), b.frames()
        assert (fa.t_ns == fb.t_ns).all() and (fa.id == fb.id).all() and (fa.data == fb.data).all()
        assert list(a.solutions()) == list(b.solutions())


def test_rotate_starts_a_new_file(tmp_path: Path) -> None:
    rp = RecorderProcess(tmp_path, fsync=False).start()
    _feed(rp, 100)
    time.sleep(0.3)  # let the child write them before the rotation request
    rp.rotate()
    _feed(rp, 100, start=100)
    rp.close()
    assert len(rp.files) == 2
    total = sum(_counts(f).get("/hexapose/solution", 0) for f in rp.files)
    assert total == 200


def test_validation_happens_in_the_caller(tmp_path: Path) -> None:
    with pytest.raises(RecordingError, match="compression"):
        RecorderProcess(tmp_path, compression="bogus")


def test_unwritable_directory_is_an_error_state_not_an_exception(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    rp = RecorderProcess(blocker / "logs", fsync=False).start()
    st = rp.state()
    assert st["state"] == "error" and st["error"]
    _feed(rp, 10)  # never raises; counted as dropped
    assert rp.state()["dropped"] == 30
    rp.close()
    assert rp.state()["state"] == "error"


def test_stalled_child_never_blocks_the_caller_and_drops_are_counted(tmp_path: Path) -> None:
    rp = RecorderProcess(tmp_path, fsync=False, queue_size=2000).start()
    pid = rp.state()["process"]["pid"]
    os.kill(pid, signal.SIGSTOP)
    try:
        _feed(rp, 20_000)  # 60,000 records: far more than the socket and the queue hold
        st = rp.state()
        assert st["dropped"] > 0
        assert st["dropped_by_topic"]["/hexapose/solution"] > 0
    finally:
        os.kill(pid, signal.SIGCONT)
    rp.close()
    st = rp.state()
    assert st["state"] == "closed"
    c = _counts(rp.files[0])
    # every record is either in the file or counted as dropped
    # every record is either in the file or counted as dropped (sample sets are not written in
    # the compact encoding: the tick's sample and latency say which set it solved)
    by = st["dropped_by_topic"]
    assert c["/can/rx"] + by.get("/can/rx", 0) == 20_000
    assert c["/hexapose/solution"] + by.get("/hexapose/solution", 0) == 20_000


def test_child_killed_shows_as_error_and_later_records_count_as_dropped(tmp_path: Path) -> None:
    rp = RecorderProcess(tmp_path, fsync=False).start()
    _feed(rp, 10)
    pid = rp.state()["process"]["pid"]
    os.kill(pid, signal.SIGKILL)
    rp._proc.wait(5)  # type: ignore[union-attr]
    st = rp.state()
    assert st["state"] == "error" and "exited" in st["error"]
    _feed(rp, 10)
    assert rp.state()["dropped"] >= 30
    rp.close()  # never raises


def test_daemon_killed_loses_nothing_the_child_received(tmp_path: Path) -> None:
    """SIGKILL of the recording process: the child finishes the file with every record handed over."""
    script = textwrap.dedent(
        f"""
        import os, signal, time, can
        from hexapose.replay.recorder_process import RecorderProcess
        rp = RecorderProcess({str(tmp_path)!r}, fsync=False).start()
        for k in range(5000):
            rp.frame_in(can.Message(arbitration_id=0x100, data=bytes(8), timestamp=1.7e9 + k * 1e-3))
            rp.solution(1_700_000_000_000_000_000 + k, {{"tick": k}})
        rp.flush()
        while rp.pending():
            time.sleep(0.01); rp.flush()
        # every record is now in the socket or already in the child: SIGKILL must lose none
        print(rp.state()["process"]["pid"], flush=True)
        os.kill(os.getpid(), signal.SIGKILL)
        """
    )
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60)
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    child = int(proc.stdout.split()[0])
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline and Path(f"/proc/{child}").exists():
        time.sleep(0.05)
    assert not Path(f"/proc/{child}").exists(), "the child must exit once its parent is gone"
    (f,) = list(tmp_path.glob("hexapose-*.mcap"))
    c = _counts(f)  # an indexed, finished file: no recovery needed
    assert c["/can/rx"] == 5000 and c["/hexapose/solution"] == 5000


def test_daemon_uses_the_child_process_unless_configured_off(tmp_path: Path) -> None:
    base = {"bus": {"interface": "virtual", "channel": "rp-test"}, "geometry": {"example": "general-6-6"}, "status": {"enabled": False}}
    on = Daemon(config_from_dict({**base, "recording": {"directory": str(tmp_path)}}, source="<t>"))
    off = Daemon(config_from_dict({**base, "recording": {"directory": str(tmp_path), "process": False}}, source="<t>"))
    assert isinstance(on.recorder, RecorderProcess)
    assert isinstance(off.recorder, Recorder)


@pytest.mark.slow
def test_big_backlog_closes_cleanly_with_two_busy_loops(tmp_path: Path) -> None:
    """Recorder starvation: a child (nice +10) holding a big backlog, two busy loops on the
    cores, then close(): it waits while the child works (no fixed timeout to outrun), the
    child raises its priority to finish, and the file is complete."""
    from hexapose.replay import format as fmt

    busy = [subprocess.Popen([sys.executable, "-c", "while 1: pass"]) for _ in range(2)]
    try:
        rp = RecorderProcess(tmp_path, fsync=False, fd=True, queue_size=400_000).start()
        pid = rp.state()["process"]["pid"]
        os.kill(pid, signal.SIGSTOP)  # the child falls behind: everything below waits in the queue
        packer = fmt.FramePacker()
        n = 60_000
        try:
            for k in range(n):
                t = 1_700_000_000_000_000_000 + k * 1_000_000
                for j in range(4):
                    packer.add(t - 50_000 + j * 20_000, 0x100 + j, fmt.F_FD | fmt.F_BRS, 24, bytes((k + j + i) & 0xFF for i in range(24)))
                rp.frames_in(packer.take())
                rp.solution(t, {"tick": k, "sample": k & 0xFFFF, "status": "unique", "status_code": 0, "valid": True, "fresh": False, "pose": None})
        finally:
            os.kill(pid, signal.SIGCONT)
        t0 = time.monotonic()
        rp.close()
        took = time.monotonic() - t0
        st = rp.state()
    finally:
        for b in busy:
            b.kill()
            b.wait()
    assert st["state"] == "closed" and st["error"] is None and st["dropped"] == 0, (st, took)
    c = _counts(rp.files[0])
    assert c["/can/rx"] == 4 * n and c["/hexapose/solution"] == n
    print(f"closed a backlog of {5 * n} records in {took:.1f} s with two busy loops")


def test_both_recorders_implement_the_protocol(tmp_path: Path) -> None:
    """The daemon types against RecorderLike: the in-process Recorder and RecorderProcess both
    implement every member of it, with the same parameters."""
    import inspect

    from hexapose.replay.recorder import RecorderLike

    members = [m for m in RecorderLike.__dict__ if not m.startswith("_")]
    assert {"frames_in", "frames_out", "solution", "close", "state", "files"} <= set(members)
    for cls in (Recorder, RecorderProcess):
        for m in members:
            want, got = getattr(RecorderLike, m), getattr(cls, m, None)
            assert got is not None, (cls, m)
            if callable(want):
                wp = [(p.name, p.kind) for p in inspect.signature(want).parameters.values()]
                gp = [(p.name, p.kind) for p in inspect.signature(got).parameters.values() if p.kind != p.KEYWORD_ONLY]
                assert gp == wp, (cls.__name__, m, gp, wp)
    assert isinstance(Recorder(tmp_path / "a", fsync=False), RecorderLike)
    assert isinstance(RecorderProcess(tmp_path / "b", fsync=False), RecorderLike)


def _feed_ticks(rec: object, n: int) -> None:
    """What the daemon feeds a compact log: one packed Ticks row per tick, a pose when valid."""
    from hexapose.replay import format as fmt

    for k in range(n):
        t = 1_700_000_000_000_000_000 + k * 1_000_000  # 1 kHz
        row = fmt.tick_values(t, k, k % 65536, 0, valid=k % 5 != 0, continuity=False, fresh=True, solved=True,
                              solver_status="unique", method="four_angles", cost=0.5, dof=4, solve_time_s=3e-5,
                              latency_ns=200_000, age_s=2e-4)
        pose = ((0.0, 0.001 * k, 0.5), (1.0, 0.0, 0.0, 0.0)) if k % 5 != 0 else None
        rec.tick(t, fmt.pack_tick(row), pose)  # type: ignore[attr-defined]


def test_tick_rows_give_the_same_log_in_both_recorders(tmp_path: Path) -> None:
    rp = RecorderProcess(tmp_path / "p", fsync=False).start()
    _feed_ticks(rp, 2000)
    rp.close()
    ref = Recorder(tmp_path / "t", fsync=False).start()
    _feed_ticks(ref, 2000)
    ref.close()
    got, want = _counts(rp.files[0]), _counts(ref.files[0])
    assert got["/hexapose/solution"] == want["/hexapose/solution"] == 2000
    assert got["/hexapose/platform_tf"] == want["/hexapose/platform_tf"] == 40  # 2 s at 20 Hz
    with Log(rp.files[0]) as a, Log(ref.files[0]) as b:
        sa, sb = list(a.solutions()), list(b.solutions())
    assert sa == sb
    t, rec = sa[7]
    assert (rec["tick"], rec["sample"], rec["valid"], rec["solution"]["method"], rec["latency_s"]) == (7, 7, True, "four_angles", 2e-4)


def test_a_tick_row_in_a_json_log_is_recorded_as_its_record(tmp_path: Path) -> None:
    ref = Recorder(tmp_path / "j", fsync=False, encoding="json").start()
    _feed_ticks(ref, 10)
    ref.close()
    with Log(ref.files[0]) as log:
        sols = list(log.solutions())
    assert [r["tick"] for _, r in sols] == list(range(10))
    assert sols[1][1]["pose"]["position"] == [0.0, 0.001, 0.5] and sols[0][1]["valid"] is False


def test_the_batch_is_sent_by_the_ticks_own_time(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Every SEND_EVERY_S of tick time (no clock read), and at once after the wall clock was set back."""
    from hexapose.replay import recorder_process as RP

    rp = RecorderProcess(tmp_path, fsync=False)
    sent: list[int] = []
    monkeypatch.setattr(rp, "flush", lambda: sent.append(len(rp._batch)))
    rp._accepting = True
    t0 = 1_700_000_000_000_000_000
    step = 1_000_000  # 1 kHz
    for k in range(100):
        rp.tick(t0 + k * step, b"r")
    every = round(RP.SEND_EVERY_S * 1e9 / step)
    assert sent == [k + 1 for k in range(0, 100, every)]  # the first tick, then one per SEND_EVERY_S (batch never emptied here)
    n = len(sent)
    rp.tick(t0 - 3600 * 10**9, b"r")  # the clock set back an hour
    assert len(sent) == n + 1
