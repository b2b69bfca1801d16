"""systemd's notify protocol (sd_notify(3)), stdlib only, after systemd's
``notify-selfcontained-example.py``: one datagram per message to the
``AF_UNIX`` socket named by ``$NOTIFY_SOCKET`` (a leading ``@`` is the
abstract namespace).  Without ``$NOTIFY_SOCKET`` every call is a no-op.
A malformed address raises at construction; a failed send (including a
receiver whose queue is full: sends never block) is logged and counted, never
swallowed silently and never raised into the loop.
"""

from __future__ import annotations

import logging
import os
import socket
import time

log = logging.getLogger(__name__)


class Notifier:
    """Sends READY=1 / STATUS= / WATCHDOG=1 / STOPPING=1 to the service manager.

    watchdog_interval: seconds between WATCHDOG=1 pings (half of
    ``$WATCHDOG_USEC``, which systemd sets when ``WatchdogSec=`` is on and
    ``$WATCHDOG_PID`` is unset or ours), or None when the watchdog is off.
    """

    def __init__(self, address: str | None = None, environ: dict[str, str] | None = None):
        env = os.environ if environ is None else environ
        addr = env.get("NOTIFY_SOCKET") if address is None else address
        self.address = addr or None
        self.failures = 0
        self.sent = 0
        self._sock: socket.socket | None = None
        if self.address:
            if self.address[0] not in "/@":
                raise ValueError(f"NOTIFY_SOCKET must be an absolute path or an abstract '@name', got {self.address!r}")
            self._target = "\0" + self.address[1:] if self.address[0] == "@" else self.address
            self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
        usec, pid = env.get("WATCHDOG_USEC"), env.get("WATCHDOG_PID")
        on = bool(usec) and (not pid or pid == str(os.getpid()))
        self.watchdog_interval: float | None = int(usec) / 2e6 if on and usec and int(usec) > 0 else None
        self._next_ping = 0.0

    @property
    def enabled(self) -> bool:
        return self._sock is not None

    def notify(self, message: str) -> bool:
        """Send one datagram (newline-separated ``KEY=VALUE`` lines).  True when sent."""
        if self._sock is None:
            return False
        try:
            # never block the loop: a receiver that does not read (its queue full) costs a
            # counted failure, not a stalled tick
            self._sock.sendto(message.encode(), socket.MSG_DONTWAIT, self._target)
            self.sent += 1
            return True
        except OSError as exc:
            self.failures += 1
            if self.failures == 1 or self.failures % 1000 == 0:
                log.warning("sd_notify to %s failed (%d failures so far): %s", self.address, self.failures, exc)
            return False

    def ready(self, status: str = "") -> bool:
        return self.notify("READY=1" + (f"\nSTATUS={status}" if status else ""))

    def status(self, text: str) -> bool:
        return self.notify(f"STATUS={text.splitlines()[0] if text else ''}")

    def stopping(self) -> bool:
        return self.notify("STOPPING=1")

    def watchdog(self, now: float | None = None) -> bool:
        """WATCHDOG=1 if the watchdog is on and half its interval has passed (monotonic ``now``, s).

        Call it only from a healthy loop: a hung or late loop then stops pinging
        and systemd restarts the service.
        """
        if self.watchdog_interval is None or self._sock is None:
            return False
        now = time.monotonic() if now is None else now
        if now < self._next_ping:
            return False
        self._next_ping = now + self.watchdog_interval
        return self.notify("WATCHDOG=1")

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
