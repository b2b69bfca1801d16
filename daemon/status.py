"""The status socket's client side: where the socket is and how to ask it.

Protocol: connect, optionally send a line (ignored today; reserved for
requests), read until EOF: one UTF-8 JSON object followed by a newline.  The
document (see :meth:`hexapose.daemon.run.Daemon.status_document`) holds
uptime, the configuration summary, every diagnostic, the last pose and
status, and the recorder state.  The server is :mod:`hexapose.daemon.status_server`.

This module imports only json, os and socket: `hexapose status` (and scripts
polling it) pay the interpreter's start-up and little else.
"""

from __future__ import annotations

import json
import os
import socket
from hexapose.solvers.errors import HexaposeError

TYPE_CHECKING = False  # typing.TYPE_CHECKING without importing typing: `hexapose status` is kept light
if TYPE_CHECKING:
    from pathlib import Path
    from typing import Any


def default_socket_path() -> str:
    """``$RUNTIME_DIRECTORY/hexapose.sock`` under systemd, else ``/run/hexapose/hexapose.sock``."""
    env = os.environ.get("RUNTIME_DIRECTORY")
    if env:
        return os.path.join(env.split(":")[0], "hexapose.sock")
    return "/run/hexapose/hexapose.sock"


class NotRunning(HexaposeError):
    """No daemon answers on the status socket."""


def query(path: str | Path, timeout: float = 2.0) -> dict[str, Any]:
    """Fetch the status document.  Raises NotRunning when nobody answers, ValueError on a bad reply."""
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.settimeout(timeout)
    try:
        try:
            s.connect(str(path))
        except (FileNotFoundError, ConnectionRefusedError) as exc:
            raise NotRunning(f"no hexapose daemon on {path} ({exc.strerror})") from exc
        except PermissionError as exc:
            raise NotRunning(f"cannot connect to {path}: permission denied (are you in the service's group?)") from exc
        except OSError as exc:
            raise NotRunning(f"cannot connect to {path}: {exc.strerror or exc}") from exc
        chunks = []
        try:
            while True:
                b = s.recv(65536)
                if not b:
                    break
                chunks.append(b)
        except TimeoutError as exc:
            raise NotRunning(f"the daemon on {path} did not answer within {timeout:g} s") from exc
    finally:
        s.close()
    data = json.loads(b"".join(chunks).decode())
    if not isinstance(data, dict):
        raise ValueError("status reply is not a JSON object")
    return data
