"""The status socket's server: a Unix stream socket (mode 0660) that answers one JSON
document per connection, then closes (the protocol: :mod:`hexapose.daemon.status`).

The server runs on its own daemon thread; building the document reads the
loop's counters without locks (ints and a few dict copies under the GIL).
"""

from __future__ import annotations

import json
import logging
import math
import os
import socket
import stat
import threading
from pathlib import Path
from typing import Any, Callable

from hexapose.solvers.errors import HexaposeError

log = logging.getLogger(__name__)

SOCKET_MODE = 0o660


class StatusError(HexaposeError):
    """The status socket cannot be served (path in use by a live daemon, bad directory, ...)."""


class StatusServer:
    """Serve ``provider()`` as JSON on the Unix socket at `path`."""

    def __init__(self, path: str | Path, provider: Callable[[], dict[str, Any]]):
        self.path = Path(path)
        self.provider = provider
        self.requests = 0
        self.errors = 0
        self._sock: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

    def start(self) -> None:
        """Bind (removing a stale socket left by a dead daemon) and start serving."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if self.path.exists() or self.path.is_symlink():
            if not stat.S_ISSOCK(os.lstat(self.path).st_mode):
                raise StatusError(f"status socket path {self.path} exists and is not a socket")
            if _alive(self.path):
                raise StatusError(f"another hexapose daemon answers on {self.path}")
            self.path.unlink()
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM | socket.SOCK_CLOEXEC)
        old = os.umask(0o117)  # the socket is created 0660 (no window with wider rights)
        try:
            sock.bind(str(self.path))
        except OSError as exc:
            sock.close()
            raise StatusError(f"cannot bind status socket {self.path}: {exc.strerror}") from exc
        finally:
            os.umask(old)
        os.chmod(self.path, SOCKET_MODE)
        sock.listen(8)
        sock.settimeout(0.2)
        self._sock = sock
        self._thread = threading.Thread(target=self._serve, name="hexapose-status", daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        assert self._sock is not None
        while not self._stop.is_set():
            try:
                conn, _ = self._sock.accept()
            except TimeoutError:
                continue
            except OSError:
                if self._stop.is_set():
                    return
                self.errors += 1
                continue
            with conn:
                try:
                    conn.settimeout(1.0)
                    doc = self.provider()
                    try:
                        text = json.dumps(doc, default=_json_default, allow_nan=False)
                    except ValueError:  # a NaN/inf somewhere: JSON has none, send null instead
                        text = json.dumps(_finite(doc), default=_json_default, allow_nan=False)
                    conn.sendall(text.encode() + b"\n")
                    self.requests += 1
                except Exception as exc:  # noqa: BLE001 - a client or a document bug must not kill the server
                    self.errors += 1
                    log.warning("status request failed: %s", exc)

    def close(self) -> None:
        """Stop serving and remove the socket file."""
        self._stop.set()
        if self._sock is not None:
            self._sock.close()
            self._sock = None
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        try:
            if stat.S_ISSOCK(os.lstat(self.path).st_mode):
                self.path.unlink()
        except FileNotFoundError:
            pass


def _finite(x: Any) -> Any:
    """A copy of a JSON-like tree with non-finite floats replaced by None."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_finite(v) for v in x]
    return x


def _json_default(x: Any) -> Any:
    import numpy as np

    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, (set, frozenset, tuple)):
        return list(x)
    return str(x)


def _alive(path: Path) -> bool:
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.settimeout(0.5)
    try:
        s.connect(str(path))
        return True
    except OSError:
        return False
    finally:
        s.close()


