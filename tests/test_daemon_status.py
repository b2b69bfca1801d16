"""Status socket (mode 0660, one JSON document per connection) and `hexapose status` exit codes."""

from __future__ import annotations

import json
import os
import socket
import stat
import threading
from pathlib import Path
from typing import Any

import pytest

from hexapose.daemon import cli
from hexapose.daemon.cli.status import EXIT_BAD_REPLY, EXIT_INVALID, EXIT_NOT_RUNNING, EXIT_VALID, format_status
from hexapose.daemon.status import NotRunning, query
from hexapose.daemon.status_server import StatusError, StatusServer


def doc(valid: bool) -> dict[str, Any]:
    """A status document of the shape Daemon.status_document builds (keys the CLI reads)."""
    win = {"n": 10, "p50": 0.2, "p99": 0.4, "max": 0.5, "max_ever": 0.6}
    return {
        "hexapose": "0.1.0",
        "pid": 1,
        "running": True,
        "uptime_s": 12.5,
        "config": {"source": "x.toml", "bus": {"interface": "virtual", "channel": "c"}, "loop": {"rate_hz": 500.0}},
        "valid": valid,
        "last": {"status": "unique" if valid else "stale", "valid": valid, "sample": 3, "age_ms": 0.5,
                 "pose": {"position": [0, 0, 0.7], "quaternion": [1, 0, 0, 0]} if valid else None, "method": "four_angles"},
        "diagnostics": {
            "ticks": 100, "deadline_misses": 0, "skipped_slots": 0, "stale_ticks": 1, "no_data_ticks": 0,
            "status_counts": {"unique": 99, "stale": 1}, "rate_achieved_hz": 499.0,
            "latency_ms": win, "solve_time_ms": win, "jitter_ms": win, "tick_cpu_ms": win,
            "frames": {"received": 900, "sent": 500, "rejected": 2, "late": 0, "send_errors": 0,
                       "rejected_by_id": {"0x100": {"crc": 2}}},
            "sample_sets": {"coherent": 100, "abandoned": 0, "resyncs": 0},
            "bus": {"state": "active", "error_frames": 0, "failures": 0, "opens": 1, "last_error": None},
        },
        "recorder": {"state": "off"},
    }


@pytest.fixture
def sock_path(tmp_path: Path) -> Path:
    # AF_UNIX paths are limited to 107 bytes; pytest's tmp_path can be long
    import tempfile

    d = Path(tempfile.mkdtemp(prefix="hxs", dir="/tmp"))
    yield d / "run" / "hexapose.sock"
    for p in sorted(d.rglob("*"), reverse=True):
        p.unlink() if not p.is_dir() else p.rmdir()
    d.rmdir()


def test_serves_json_with_mode_0660(sock_path: Path) -> None:
    server = StatusServer(sock_path, lambda: doc(True))
    server.start()
    try:
        assert stat.S_IMODE(os.stat(sock_path).st_mode) == 0o660
        assert stat.S_ISSOCK(os.stat(sock_path).st_mode)
        got = query(sock_path)
        assert got == json.loads(json.dumps(doc(True)))
        assert query(sock_path)["valid"] is True and server.requests == 2
    finally:
        server.close()
    assert not sock_path.exists()
    with pytest.raises(NotRunning):
        query(sock_path)


def test_stale_socket_is_replaced_live_one_refused(sock_path: Path) -> None:
    sock_path.parent.mkdir(parents=True)
    dead = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    dead.bind(str(sock_path))
    dead.close()  # a socket file nobody listens on (daemon killed)
    a = StatusServer(sock_path, lambda: doc(True))
    a.start()
    try:
        b = StatusServer(sock_path, lambda: doc(False))
        with pytest.raises(StatusError, match="another hexapose daemon"):
            b.start()
        assert query(sock_path)["valid"] is True
    finally:
        a.close()
    sock_path.write_text("not a socket")
    with pytest.raises(StatusError, match="not a socket"):
        StatusServer(sock_path, lambda: doc(True)).start()


def test_provider_error_does_not_kill_server(sock_path: Path) -> None:
    calls = {"n": 0}

    def provider() -> dict[str, Any]:
        calls["n"] += 1
        if calls["n"] == 1:
            raise RuntimeError("bug")
        return doc(True)

    server = StatusServer(sock_path, provider)
    server.start()
    try:
        with pytest.raises(json.JSONDecodeError):
            query(sock_path)
        assert query(sock_path)["valid"] and server.errors == 1
    finally:
        server.close()


@pytest.mark.parametrize("valid, code", [(True, EXIT_VALID), (False, EXIT_INVALID)])
def test_cli_exit_codes_running(sock_path: Path, valid: bool, code: int, capsys: pytest.CaptureFixture[str]) -> None:
    server = StatusServer(sock_path, lambda: doc(valid))
    server.start()
    try:
        assert cli.main(["status", "--socket", str(sock_path)]) == code
        out = capsys.readouterr().out
        assert ("VALID" if valid else "INVALID") in out and "latency" in out and "0x100: crc 2" in out
        assert cli.main(["status", "--socket", str(sock_path), "--json"]) == code
        assert json.loads(capsys.readouterr().out)["valid"] is valid
    finally:
        server.close()


def test_cli_exit_code_not_running(sock_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["status", "--socket", str(sock_path)]) == EXIT_NOT_RUNNING
    assert "no hexapose daemon" in capsys.readouterr().err


def test_cli_exit_code_bad_reply(sock_path: Path) -> None:
    sock_path.parent.mkdir(parents=True)
    srv = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    srv.bind(str(sock_path))
    srv.listen(1)

    def answer() -> None:
        c, _ = srv.accept()
        c.sendall(b"HTTP/1.0 200 OK\r\n\r\nhello")
        c.close()

    t = threading.Thread(target=answer)
    t.start()
    try:
        assert cli.main(["status", "--socket", str(sock_path)]) == EXIT_BAD_REPLY
    finally:
        t.join()
        srv.close()


def test_format_status_shows_pose_and_diagnostics() -> None:
    text = format_status(doc(True))
    assert "position" in text and "+0.700000" in text and "500" in text and "recorder" in text


def test_watch_polls_until_interrupted(sock_path: Path) -> None:
    import signal
    import subprocess
    import sys
    import time

    n = {"calls": 0}

    def provider() -> dict[str, Any]:
        n["calls"] += 1
        return doc(n["calls"] % 2 == 0)

    server = StatusServer(sock_path, provider)
    server.start()
    try:
        exe = Path(sys.executable).with_name("hexapose")
        p = subprocess.Popen([str(exe), "status", "--socket", str(sock_path), "--json", "--watch", "0.05"], stdout=subprocess.PIPE, text=True)
        end = time.monotonic() + 20
        while n["calls"] < 5 and time.monotonic() < end:
            time.sleep(0.02)
        p.send_signal(signal.SIGINT)
        out, _ = p.communicate(timeout=20)
    finally:
        server.close()
    docs = [json.loads(line) for line in out.splitlines() if line.strip()]
    assert len(docs) >= 3  # the last poll may be cut by the interrupt
    assert {d["valid"] for d in docs} == {True, False}
    assert p.returncode in (EXIT_VALID, EXIT_INVALID)


def test_non_finite_numbers_are_sent_as_null(sock_path: Path) -> None:
    d = doc(True)
    d["diagnostics"]["latency_ms"] = {"n": 1, "p50": float("nan"), "p99": float("inf"), "max": 1.0, "max_ever": 1.0}
    server = StatusServer(sock_path, lambda: d)
    server.start()
    try:
        got = query(sock_path)
    finally:
        server.close()
    assert got["diagnostics"]["latency_ms"] == {"n": 1, "p50": None, "p99": None, "max": 1.0, "max_ever": 1.0}


def test_status_command_imports_nothing_heavy(tmp_path: Path) -> None:
    # `hexapose status` is polled by scripts and `--watch`: it pays the interpreter's start-up,
    # argparse, json and socket, not numpy, the daemon, logging, threading or typing.
    import subprocess
    import sys

    code = (
        "import sys\n"
        "from hexapose.daemon.cli import main\n"
        f"rc = main(['status', '--socket', {str(tmp_path / 'none.sock')!r}])\n"
        "heavy = ('numpy', 'typing', 'logging', 'threading', 'pathlib', 'hexapose.daemon.run', 'hexapose.dbc', 'hexapose.replay')\n"
        "print(rc, [m for m in heavy if m in sys.modules])\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.stdout.split("\n")[0] == f"{EXIT_NOT_RUNNING} []", (r.stdout, r.stderr)
