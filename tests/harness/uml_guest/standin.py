#!/usr/bin/python3
"""Boot-test stand-in for `hexapose run` (harness development only, never shipped).

Speaks the notify protocol like the daemon (READY=1 once a raw CAN socket on
vcan0 is bound, WATCHDOG=1 every 10 ms tick, STOPPING=1 on SIGTERM) so the
boot/watchdog/restart plumbing can be tested before the daemon exists.
"""

import os
import signal
import socket
import time

stop = False


def notify(msg: str) -> None:
    addr = os.environ.get("NOTIFY_SOCKET")
    if not addr:
        return
    if addr.startswith("@"):
        addr = "\0" + addr[1:]
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as s:
        s.connect(addr)
        s.sendall(msg.encode())


def on_term(*_):
    global stop
    stop = True


signal.signal(signal.SIGTERM, on_term)
can = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
can.bind(("vcan0",))
with open(os.path.join(os.environ["LOGS_DIRECTORY"], "standin.log"), "a") as fh:
    fh.write(f"started {time.time()}\n")
notify("READY=1\nSTATUS=stand-in running")
while not stop:
    notify("WATCHDOG=1")
    time.sleep(0.01)
notify("STOPPING=1")
