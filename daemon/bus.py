"""Open a python-can bus the python-can way, with hexapose's error rules.

:func:`open_bus` takes python-can's keys (``interface``, ``channel``,
``bitrate``, ``fd`` and any backend keyword).  Per key, the first source that
sets it wins: the explicit argument, ``can.rc``, the environment
(``CAN_INTERFACE``, ``CAN_CHANNEL``, ``CAN_BITRATE``, ``CAN_CONFIG`` JSON),
then the config files (``~/can.conf``, ``/etc/can.conf``, ``~/.can``,
``~/.canrc``, section ``[default]`` or `context`) -- exactly
``can.util.load_config``.

Failures raise :class:`~hexapose.solvers.errors.BusError` with the errno of
the underlying OSError when there is one (``from`` the original).  On
socketcan, python-can only logs a failed socket option and carries on; here a
requested feature that did not take (CAN FD frames, kernel receive filters)
stops the open instead, so the daemon never runs with less than it asked for.
"""

from __future__ import annotations

import errno as errno_mod
import logging
import queue
import select
import socket
import struct
import time
from typing import Any, Sequence

import can

from hexapose.dbc.errors import BusError

log = logging.getLogger(__name__)


def bus_config(
    interface: str | None = None,
    channel: str | int | None = None,
    bitrate: int | None = None,
    fd: bool | None = None,
    *,
    context: str | None = None,
    config_path: str | None = None,
    **kw: Any,
) -> dict[str, Any]:
    """The merged python-can configuration (explicit args, can.rc, CAN_* env, config files)."""
    given: dict[str, Any] = {k: v for k, v in kw.items() if v is not None}
    for key, val in (("interface", interface), ("channel", channel), ("bitrate", bitrate)):
        if val is not None:
            given[key] = val
    if fd:
        given["fd"] = True
    try:
        cfg = dict(can.util.load_config(path=config_path, config=given, context=context))
    except can.CanInterfaceNotImplementedError as exc:
        if '"None"' in str(exc):
            raise BusError("no CAN interface given (use --interface, CAN_INTERFACE, can.rc or ~/can.conf)") from exc
        raise BusError(f"unknown CAN interface: {exc}") from exc
    except (ValueError, TypeError) as exc:
        raise BusError(f"bad CAN configuration: {exc}") from exc
    if not cfg.get("interface"):
        raise BusError("no CAN interface given (use --interface, CAN_INTERFACE, can.rc or ~/can.conf)")
    if cfg.get("channel") is None and cfg["interface"] in ("socketcan", "virtual"):
        raise BusError(f"no CAN channel given for interface {cfg['interface']!r} (use --channel or CAN_CHANNEL)")
    return cfg


def describe(cfg: dict[str, Any]) -> str:
    """'socketcan:vcan0 (FD)'-style one-liner of a config."""
    fd = " (FD)" if cfg.get("fd") else ""
    rate = f" @ {cfg['bitrate']} bit/s" if cfg.get("bitrate") else ""
    return f"{cfg.get('interface')}:{cfg.get('channel')}{rate}{fd}"


def open_bus(
    interface: str | None = None,
    channel: str | int | None = None,
    bitrate: int | None = None,
    fd: bool = False,
    *,
    can_filters: Sequence[dict[str, int]] | None = None,
    receive_own_messages: bool = False,
    context: str | None = None,
    config_path: str | None = None,
    **kw: Any,
) -> can.BusABC:
    """Open a bus; raise BusError (errno kept) instead of OSError / CanError.

    can_filters: python-can filter dicts ``{"can_id": .., "can_mask": .., "extended": False}``;
    on socketcan they must be applied in the kernel or the open fails.
    """
    cfg = bus_config(interface, channel, bitrate, fd, context=context, config_path=config_path, **kw)
    what = describe(cfg)
    try:
        bus = can.Bus(can_filters=list(can_filters) if can_filters else None, receive_own_messages=receive_own_messages, **cfg)
    except OSError as exc:
        raise BusError(f"cannot open CAN bus {what}: {exc.strerror or exc}", errno=exc.errno) from exc
    except can.CanError as exc:
        code = getattr(exc, "error_code", None)
        cause = exc.__cause__
        if isinstance(cause, OSError) and cause.errno:
            code = cause.errno
        raise BusError(f"cannot open CAN bus {what}: {exc}", errno=code) from exc
    except (ImportError, ValueError, TypeError, NotImplementedError) as exc:
        raise BusError(f"cannot open CAN bus {what}: {exc}") from exc
    try:
        _verify(bus, cfg, bool(can_filters))
    except BusError:
        bus.shutdown()
        raise
    return bus


def _verify(bus: can.BusABC, cfg: dict[str, Any], filtered: bool) -> None:
    sock = getattr(bus, "socket", None)
    if cfg.get("interface") != "socketcan" or sock is None:
        return
    from can.interfaces.socketcan import constants

    if cfg.get("fd"):
        try:
            on = sock.getsockopt(constants.SOL_CAN_RAW, constants.CAN_RAW_FD_FRAMES)
        except OSError as exc:
            raise BusError(f"{describe(cfg)}: cannot enable CAN FD frames: {exc.strerror}", errno=exc.errno) from exc
        if not on:
            raise BusError(f"{describe(cfg)}: the kernel did not enable CAN FD frames", errno=errno_mod.EOPNOTSUPP)
    if filtered and not getattr(bus, "_is_filtered", True):
        raise BusError(f"{describe(cfg)}: kernel receive filters could not be set", errno=errno_mod.EOPNOTSUPP)


def _positive_int(text: str) -> int:
    """argparse type of --bitrate: an integer > 0 (0 or a negative rate is a usage error, not a bus error)."""
    import argparse

    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer > 0, got {text!r}") from None
    if value <= 0:
        raise argparse.ArgumentTypeError(f"expected an integer > 0, got {text!r}")
    return value


def add_bus_arguments(parser: Any, *, default_interface: str | None = None, default_channel: str | None = None) -> None:
    """python-can style bus flags: --interface/-i, --channel/-c, --bitrate/-b, --fd, --bus-context."""
    parser.add_argument("-i", "--interface", default=default_interface, help="python-can interface (socketcan, virtual, ...); default from CAN_INTERFACE / can.rc / ~/can.conf")
    parser.add_argument("-c", "--channel", default=default_channel, help="channel (vcan0, can0, a virtual channel name); default from CAN_CHANNEL / config")
    parser.add_argument("-b", "--bitrate", type=_positive_int, default=None, help="nominal bit rate, bit/s (where the interface sets it)")
    parser.add_argument("--fd", action="store_true", help="CAN FD (use the hexapose_fd.dbc profile)")
    parser.add_argument("--bus-context", default=None, metavar="SECTION", help="section of the python-can config file")


# --------------------------------------------------------------------------- batched frame I/O


class RxFrame:
    """A received frame: the attributes of a ``can.Message`` the daemon and the recorder read.

    Built by the SocketCAN fast path instead of a ``can.Message`` (whose constructor checks
    every field: about 4 us a frame).  timestamp: kernel receive time (SO_TIMESTAMPNS, wall
    clock, s)."""

    __slots__ = ("timestamp", "arbitration_id", "data", "dlc", "is_extended_id", "is_fd", "bitrate_switch",
                 "error_state_indicator", "is_error_frame", "is_remote_frame", "is_rx", "channel")

    def __init__(self, timestamp: float, can_id: int, data: bytes, is_fd: bool, flags: int, channel: Any = None):
        self.timestamp = timestamp
        self.is_extended_id = bool(can_id & _CAN_EFF_FLAG)
        self.arbitration_id = can_id & (0x1FFFFFFF if self.is_extended_id else 0x7FF)
        self.is_remote_frame = bool(can_id & _CAN_RTR_FLAG)
        self.is_error_frame = bool(can_id & _CAN_ERR_FLAG)
        self.data = data
        self.dlc = len(data)
        self.is_fd = is_fd
        self.bitrate_switch = bool(flags & 0x01) if is_fd else False
        self.error_state_indicator = bool(flags & 0x02) if is_fd else False
        self.is_rx = True
        self.channel = channel

    def __repr__(self) -> str:
        return f"RxFrame(0x{self.arbitration_id:03X}, {self.data.hex()}, t={self.timestamp:.6f}{', FD' if self.is_fd else ''})"


_CAN_EFF_FLAG = 0x80000000
_CAN_RTR_FLAG = 0x40000000
_CAN_ERR_FLAG = 0x20000000
_CANFD_MTU = 72
_SO_TIMESTAMPNS = 35
_TIMESPEC = struct.Struct("@ll")
_HEADER = struct.Struct("=IB")
_ANC_SIZE = socket.CMSG_SPACE(_TIMESPEC.size)
_new_message = object.__new__
"""Makes a can.Message without running its __init__ (every slot is set right after)."""


class FrameIO:
    """Reads every queued frame of a python-can bus in one go, and sends.

    :meth:`wait` blocks until a frame is queued (or the timeout), :meth:`queued` reads what
    is queued without waiting.  Built by :func:`frame_io` for the bus at hand; this base
    class works with any python-can bus (``recv(timeout)``, then ``recv(0)`` until empty).
    Errors are python-can's (``can.CanError``) or ``OSError``: the caller treats them as a
    bus failure."""

    kind = "python-can"

    def __init__(self, bus: can.BusABC):
        self.bus = bus
        self.syscalls = 0  # system calls of the fast paths (reads, waits, sends); 0 here: python-can's own

    def wait(self, timeout: float) -> Any:
        """Block up to `timeout` s for a frame; the frame, or None."""
        return self.bus.recv(timeout=max(0.0, timeout))

    def queued(self, out: list[Any], limit: int) -> bool:
        """Append up to `limit` queued frames to `out` without waiting; True when the queue ran dry."""
        recv = self.bus.recv
        for _ in range(limit):
            m = recv(timeout=0.0)
            if m is None:
                return True
            out.append(m)
        return False

    def send(self, msg: can.Message) -> None:
        self.bus.send(msg)


class VirtualIO(FrameIO):
    """python-can's in-process ``virtual`` bus: its queue read directly (no per-frame
    ``recv`` bookkeeping), with python-can's software filters applied as ``recv`` would."""

    kind = "virtual"

    def __init__(self, bus: can.BusABC):
        super().__init__(bus)
        self._q: queue.Queue[Any] = bus.queue  # type: ignore[attr-defined]
        self._match = bus._matches_filters if bus.filters else None
        # an unbounded queue.Queue is a deque under a mutex: take a batch under one lock
        # acquisition (no per-frame get(), no exception for the empty queue)
        self._deque = self._q.queue if self._q.maxsize <= 0 else None

    def wait(self, timeout: float) -> Any:
        try:
            m = self._q.get(timeout=max(0.0, timeout))
        except queue.Empty:
            return None
        if self._match is not None and not self._match(m):
            return self.wait(0.0)
        return m

    def queued(self, out: list[Any], limit: int) -> bool:
        dq = self._deque
        if dq is not None:
            with self._q.mutex:
                if not dq:
                    return True
                n = min(limit, len(dq))
                popleft = dq.popleft
                batch = [popleft() for _ in range(n)]
                dry = not dq
            if self._match is None:
                out.extend(batch)
            else:
                out.extend(m for m in batch if self._match(m))
            return dry
        get = self._q.get_nowait
        match = self._match
        n = 0
        while n < limit:
            try:
                m = get()
            except queue.Empty:
                return True
            if match is None or match(m):
                out.append(m)
                n += 1
        return False

    def send(self, msg: can.Message) -> None:
        """What ``VirtualBus.send`` does (a copy of `msg` into every other queue of the channel,
        stamped now, ``is_rx`` set), with a copy of the message's fields instead of its
        ``copy.deepcopy`` (measured 20-35 us per frame and receiver: the biggest part of sending)."""
        bus: Any = self.bus
        bus._check_if_open()
        ts = msg.timestamp if bus.preserve_timestamps else time.time()
        own = bus.queue
        skip_own = not bus.receive_own_messages
        all_sent = True
        for q in bus.channel:
            if q is own and skip_own:
                continue
            c = _new_message(can.Message)
            c.timestamp = ts
            c.arbitration_id = msg.arbitration_id
            c.is_extended_id = msg.is_extended_id
            c.is_remote_frame = msg.is_remote_frame
            c.is_error_frame = msg.is_error_frame
            c.channel = bus.channel_id
            c.dlc = msg.dlc
            c.data = bytearray(msg.data)  # the receiver's own bytes, as with deepcopy
            c.is_fd = msg.is_fd
            c.is_rx = q is not own
            c.bitrate_switch = msg.bitrate_switch
            c.error_state_indicator = msg.error_state_indicator
            try:
                q.put(c, block=True, timeout=None)
            except queue.Full:
                all_sent = False
        if not all_sent:
            raise can.CanOperationError("Could not send message to one or more recipients")


class SocketcanIO(FrameIO):
    """SocketCAN: the raw socket read directly.

    One ``recvmsg(MSG_DONTWAIT)`` per frame (python-can: a ``select`` and a ``recvmsg``)
    and one more that finds the queue empty, no ``can.Message`` built (:class:`RxFrame`);
    the receive time is the kernel's (SO_TIMESTAMPNS, which python-can enables).  Sends go
    straight to the socket without waiting: a full transmit queue is an error (ENOBUFS /
    EAGAIN), never a stall of the loop.  Kernel filters, FD mode and error-frame settings
    stay python-can's."""

    kind = "socketcan"

    def __init__(self, bus: can.BusABC, sock: socket.socket | None = None):
        super().__init__(bus)
        self.sock = sock if sock is not None else bus.socket  # type: ignore[attr-defined]
        self.channel = getattr(bus, "channel", None)
        from can.interfaces.socketcan.socketcan import build_can_frame

        self._build = build_can_frame
        self._select = select.select

    def _frame(self, cf: bytes, anc: list[tuple[int, int, bytes]]) -> RxFrame:
        ts = 0.0
        for level, kind, data in anc:
            if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS:
                sec, ns = _TIMESPEC.unpack_from(data)
                ts = sec + ns * 1e-9
        if ts == 0.0:
            ts = time.time()
        can_id, length = _HEADER.unpack_from(cf)
        is_fd = len(cf) == _CANFD_MTU
        return RxFrame(ts, can_id, cf[8 : 8 + length], is_fd, cf[5] if is_fd else 0, self.channel)

    def wait(self, timeout: float) -> Any:
        self.syscalls += 1
        try:
            ready = self._select((self.sock,), (), (), max(0.0, timeout))[0]
        except OSError as exc:
            raise can.CanOperationError(f"Failed to receive: {exc.strerror}", exc.errno) from exc
        if not ready:
            return None
        out: list[Any] = []
        self.queued(out, 1)
        return out[0] if out else None

    def queued(self, out: list[Any], limit: int) -> bool:
        recvmsg = self.sock.recvmsg
        frame = self._frame
        for _ in range(limit):
            self.syscalls += 1
            try:
                cf, anc, _flags, _addr = recvmsg(_CANFD_MTU, _ANC_SIZE, socket.MSG_DONTWAIT)
            except (BlockingIOError, InterruptedError):
                return True
            except OSError as exc:
                raise can.CanOperationError(f"Failed to receive: {exc.strerror}", exc.errno) from exc
            out.append(frame(cf, anc))
        return False

    def send(self, msg: can.Message) -> None:
        self.syscalls += 1
        try:
            self.sock.send(self._build(msg), socket.MSG_DONTWAIT)
        except OSError as exc:
            raise can.CanOperationError(f"Failed to transmit: {exc.strerror}", exc.errno) from exc


def frame_io(bus: can.BusABC) -> FrameIO:
    """The fastest :class:`FrameIO` for `bus`: raw socket on SocketCAN, the queue on python-can's
    virtual bus, else python-can's ``recv`` / ``send``."""
    try:
        from can.interfaces.socketcan import SocketcanBus
        from can.interfaces.virtual import VirtualBus
    except ImportError:  # pragma: no cover - python-can always ships both
        return FrameIO(bus)
    if isinstance(bus, SocketcanBus) and isinstance(getattr(bus, "socket", None), socket.socket):
        return SocketcanIO(bus)
    if isinstance(bus, VirtualBus) and isinstance(getattr(bus, "queue", None), queue.Queue):
        return VirtualIO(bus)
    return FrameIO(bus)
