"""systemd notify protocol against real AF_UNIX datagram sockets (path and abstract)."""

from __future__ import annotations

import os
import socket
from pathlib import Path

import pytest

from hexapose.daemon.notify import Notifier


@pytest.fixture
def listener(tmp_path: Path):  # type: ignore[no-untyped-def]
    path = tmp_path / "notify.sock"
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(str(path))
    s.settimeout(2.0)
    yield str(path), s
    s.close()


def recv(s: socket.socket) -> str:
    return s.recv(4096).decode()


def test_ready_status_stopping(listener) -> None:  # type: ignore[no-untyped-def]
    path, s = listener
    n = Notifier(environ={"NOTIFY_SOCKET": path})
    assert n.enabled
    assert n.ready("up: 500 Hz")
    assert recv(s) == "READY=1\nSTATUS=up: 500 Hz"
    assert n.status("unique; bus active\nsecond line dropped")
    assert recv(s) == "STATUS=unique; bus active"
    assert n.stopping()
    assert recv(s) == "STOPPING=1"
    assert n.sent == 3 and n.failures == 0
    n.close()


def test_abstract_namespace() -> None:
    name = f"hexapose-test-{os.getpid()}"
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind("\0" + name)
    s.settimeout(2.0)
    try:
        n = Notifier(environ={"NOTIFY_SOCKET": "@" + name})
        assert n.ready()
        assert recv(s) == "READY=1"
    finally:
        s.close()


def test_watchdog_interval_and_pacing(listener) -> None:  # type: ignore[no-untyped-def]
    path, s = listener
    n = Notifier(environ={"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "200000", "WATCHDOG_PID": str(os.getpid())})
    assert n.watchdog_interval == pytest.approx(0.1)  # half of WATCHDOG_USEC
    assert n.watchdog(now=10.0)
    assert recv(s) == "WATCHDOG=1"
    assert not n.watchdog(now=10.05)  # not yet due: nothing sent
    assert n.watchdog(now=10.11)
    assert recv(s) == "WATCHDOG=1"
    s.settimeout(0.05)
    with pytest.raises(TimeoutError):
        s.recv(4096)


def test_watchdog_for_another_pid_or_unset_is_off(listener) -> None:  # type: ignore[no-untyped-def]
    path, _ = listener
    assert Notifier(environ={"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "200000", "WATCHDOG_PID": "1"}).watchdog_interval is None
    n = Notifier(environ={"NOTIFY_SOCKET": path})
    assert n.watchdog_interval is None and not n.watchdog(now=1.0)


def test_no_socket_is_a_noop_and_bad_address_raises() -> None:
    n = Notifier(environ={})
    assert not n.enabled and not n.ready() and not n.watchdog(now=0.0)
    with pytest.raises(ValueError, match="NOTIFY_SOCKET"):
        Notifier(environ={"NOTIFY_SOCKET": "relative/path"})


def test_send_failure_is_counted_not_raised(tmp_path: Path) -> None:
    n = Notifier(environ={"NOTIFY_SOCKET": str(tmp_path / "gone.sock")})
    assert not n.ready()
    assert n.failures == 1 and n.sent == 0


def test_a_receiver_that_does_not_read_never_blocks_the_sender(listener) -> None:  # type: ignore[no-untyped-def]
    path, s = listener
    n = Notifier(environ={"NOTIFY_SOCKET": path})
    sent = sum(n.status(f"line {i}") for i in range(2000))  # far more than a datagram queue holds
    assert n.failures > 0 and sent == n.sent < 2000  # returned (did not block), the overflow counted
    assert recv(s) == "STATUS=line 0"
