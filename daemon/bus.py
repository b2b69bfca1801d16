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

import ctypes
import ctypes.util
import errno as errno_mod
import logging
import math
import os
import queue
import select
import socket
import struct
import time
from typing import Any, Sequence

import can

from hexapose.dbc.codec import new_message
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
        self._failed: BaseException | None = None  # send_many: a failure after the first frame, raised next call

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

    def prepare(self, msgs: Sequence[Any]) -> Sequence[Any]:
        """`msgs` as :meth:`send_prepared` takes them (here: themselves).  Done before a tick's
        last freshness check, so that only the send itself is left after it."""
        return msgs

    def send_prepared(self, prepared: Sequence[Any]) -> int:
        """:meth:`send_many` of what :meth:`prepare` made."""
        return self.send_many(prepared)

    def send_many(self, msgs: Sequence[Any]) -> int:
        """Send `msgs` in order; how many went out.  A failure of the first frame raises (as
        :meth:`send`); a later one ends the call early and is raised by the next call (the
        caller's call from the frame that failed), which sends nothing."""
        exc = self._failed
        if exc is not None:
            self._failed = None
            raise exc
        sent = 0
        for m in msgs:
            try:
                self.send(m)
            except (can.CanError, OSError) as e:
                if sent:
                    self._failed = e
                    return sent
                raise
            sent += 1
        return sent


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
            c = new_message(ts, msg.arbitration_id, bytearray(msg.data), msg.is_fd, msg.bitrate_switch,  # the receiver's own bytes, as with deepcopy
                            msg.is_extended_id, msg.is_remote_frame, msg.is_error_frame, bus.channel_id, q is not own,
                            msg.error_state_indicator, msg.dlc)
            try:
                q.put(c, block=True, timeout=None)
            except queue.Full:
                all_sent = False
        if not all_sent:
            raise can.CanOperationError("Could not send message to one or more recipients")


class _Iovec(ctypes.Structure):
    _fields_ = [("iov_base", ctypes.c_void_p), ("iov_len", ctypes.c_size_t)]


class _Msghdr(ctypes.Structure):
    _fields_ = [("msg_name", ctypes.c_void_p), ("msg_namelen", ctypes.c_uint32), ("msg_iov", ctypes.POINTER(_Iovec)),
                ("msg_iovlen", ctypes.c_size_t), ("msg_control", ctypes.c_void_p), ("msg_controllen", ctypes.c_size_t),
                ("msg_flags", ctypes.c_int)]


class _Mmsghdr(ctypes.Structure):
    _fields_ = [("msg_hdr", _Msghdr), ("msg_len", ctypes.c_uint)]


class _Pollfd(ctypes.Structure):
    _fields_ = [("fd", ctypes.c_int), ("events", ctypes.c_short), ("revents", ctypes.c_short)]


_POLLIN = 0x001
_CMSG_HDR = struct.Struct("@Nii")  # struct cmsghdr: cmsg_len, cmsg_level, cmsg_type
_CMSG_DATA = (_CMSG_HDR.size + ctypes.sizeof(ctypes.c_size_t) - 1) // ctypes.sizeof(ctypes.c_size_t) * ctypes.sizeof(ctypes.c_size_t)
_FRAME_HEADER = struct.Struct("=IBB1xB")  # can_id, len, flags (FD), len8_dlc: the header of can_frame / canfd_frame
_MSG_DONTWAIT = socket.MSG_DONTWAIT


def _libc() -> Any:
    """libc with recvmmsg / sendmmsg and clock_nanosleep (glibc, musl); None where absent."""
    global _LIBC
    if _LIBC is False:
        try:
            lib = ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)
            lib.recvmmsg.argtypes = [ctypes.c_int, ctypes.POINTER(_Mmsghdr), ctypes.c_uint, ctypes.c_int, ctypes.c_void_p]
            lib.sendmmsg.argtypes = [ctypes.c_int, ctypes.POINTER(_Mmsghdr), ctypes.c_uint, ctypes.c_int]
            lib.clock_nanosleep.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.c_void_p, ctypes.c_void_p]
            lib.ppoll.argtypes = [ctypes.c_void_p, ctypes.c_ulong, ctypes.c_void_p, ctypes.c_void_p]
            _LIBC = lib
        except (OSError, AttributeError):
            _LIBC = None
    return _LIBC


_LIBC: Any = False


_FD_LEN = bytes(min(x for x in (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64) if x >= n) for n in range(65))


def pack_frame(msg: Any) -> bytes:
    """A frame as the kernel takes it, byte for byte what python-can's ``build_can_frame``
    builds: ``struct can_frame`` (16 bytes) or, for an FD frame, ``struct canfd_frame`` (72
    bytes; flags FDF 0x04, BRS 0x01, ESI 0x02), the payload zero-padded (an FD payload to
    the next valid FD length) and the DLC in the last header byte."""
    can_id = msg.arbitration_id
    if msg.is_extended_id:
        can_id |= _CAN_EFF_FLAG
    if msg.is_remote_frame:
        can_id |= _CAN_RTR_FLAG
    if msg.is_error_frame:
        can_id |= _CAN_ERR_FLAG
    data = bytes(msg.data)
    flags = (0x01 if msg.bitrate_switch else 0) | (0x02 if msg.error_state_indicator else 0)
    if msg.is_fd:
        return _FRAME_HEADER.pack(can_id, msg.dlc if msg.is_remote_frame else _FD_LEN[len(data)], flags | 0x04, msg.dlc) + data.ljust(64, b"\0")
    return _FRAME_HEADER.pack(can_id, msg.dlc if msg.is_remote_frame else len(data), flags, msg.dlc) + data.ljust(8, b"\0")


def unpack_frame(frame: bytes) -> can.Message:
    """The ``can.Message`` of a packed frame (:func:`pack_frame`'s inverse)."""
    can_id, length, flags, _dlc = _FRAME_HEADER.unpack_from(frame)
    is_fd = len(frame) == _CANFD_MTU
    ext = bool(can_id & _CAN_EFF_FLAG)
    return can.Message(arbitration_id=can_id & (0x1FFFFFFF if ext else 0x7FF), is_extended_id=ext,
                       is_remote_frame=bool(can_id & _CAN_RTR_FLAG), is_error_frame=bool(can_id & _CAN_ERR_FLAG),
                       data=frame[8 : 8 + length], is_fd=is_fd, bitrate_switch=is_fd and bool(flags & 0x01),
                       error_state_indicator=is_fd and bool(flags & 0x02))


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


_CLOCK_MONOTONIC = 1
_TIMER_ABSTIME = 1


def sleep_until(deadline: float) -> None:
    """Sleep until `deadline` on ``time.monotonic``'s clock: one ``clock_nanosleep(TIMER_ABSTIME)``
    where libc has it (``time.sleep`` reads the clock first: two system calls, which cost
    tens of microseconds each in User-Mode Linux), else ``time.sleep``.  Returns at once for a
    deadline in the past, and early when a signal arrives.""" 
    lib = _libc()
    if lib is None:
        rem = deadline - time.monotonic()
        if rem > 0:
            time.sleep(rem)
        return
    sec = math.floor(deadline)
    ts = _Timespec(int(sec), int((deadline - sec) * 1e9))
    lib.clock_nanosleep(_CLOCK_MONOTONIC, _TIMER_ABSTIME, ctypes.byref(ts), None)  # EINTR: back early, the caller looks again


class _Batch:
    """`n` preallocated ``struct mmsghdr`` for one ``recvmmsg`` / ``sendmmsg`` call: a frame
    buffer of 72 bytes (CANFD_MTU) and, for receiving, a control buffer for the timestamp."""

    def __init__(self, n: int, control: bool):
        self.n = n
        self.frames = ctypes.create_string_buffer(_CANFD_MTU * n)
        self.ctrl = ctypes.create_string_buffer(_ANC_SIZE * n) if control else None
        self.iov = (_Iovec * n)()
        self.hdr = (_Mmsghdr * n)()
        base = ctypes.addressof(self.frames)
        cbase = ctypes.addressof(self.ctrl) if self.ctrl is not None else 0
        for i in range(n):
            self.iov[i].iov_base = base + i * _CANFD_MTU
            self.iov[i].iov_len = _CANFD_MTU
            h = self.hdr[i].msg_hdr
            h.msg_iov = ctypes.pointer(self.iov[i])
            h.msg_iovlen = 1
            if self.ctrl is not None:
                h.msg_control = cbase + i * _ANC_SIZE
                h.msg_controllen = _ANC_SIZE


class SocketcanIO(FrameIO):
    """SocketCAN: the raw socket read and written directly.

    Receiving: one ``recvmmsg(MSG_DONTWAIT)`` takes every queued frame (up to the batch
    size) in one system call, with its kernel receive time (SO_TIMESTAMPNS, which
    python-can enables); fewer frames than asked for means the queue ran dry, so no
    further call is needed to find it empty.  :meth:`wait` is one ``select`` and that
    ``recvmmsg``: the frames beyond the first are handed out by the next :meth:`queued`
    without a system call.  No ``can.Message`` is built (:class:`RxFrame`).  Where libc has
    no ``recvmmsg`` (and with ``batch=False``): one ``recvmsg`` per frame and one more that
    finds the queue empty.

    Sending goes straight to the socket without waiting: a full transmit queue is an
    error (ENOBUFS / EAGAIN), never a stall of the loop; :meth:`send_many` sends a tick's
    frames with one ``sendmmsg``.  Kernel filters, FD mode and error-frame settings stay
    python-can's.  :attr:`syscalls` counts the system calls made here."""

    kind = "socketcan"
    BATCH = 64  # frames per recvmmsg call

    def __init__(self, bus: can.BusABC, sock: socket.socket | None = None, *, batch: bool = True):
        super().__init__(bus)
        self.sock = sock if sock is not None else bus.socket  # type: ignore[attr-defined]
        self.channel = getattr(bus, "channel", None)
        self._select = select.select
        self._fd = self.sock.fileno()
        lib = _libc() if batch else None
        self._lib = lib
        self._rx = _Batch(self.BATCH, control=True) if lib is not None else None
        self._tx = _Batch(8, control=False) if lib is not None else None
        self._rx_used = self.BATCH  # headers whose msg_controllen the kernel may have changed
        self._rx_frames = ctypes.addressof(self._rx.frames) if self._rx is not None else 0
        self._rx_ctrl = ctypes.addressof(self._rx.ctrl) if self._rx is not None and self._rx.ctrl is not None else 0
        self._held: list[RxFrame] = []  # frames read by wait() beyond the first
        self._held_dry = True  # whether the read that filled _held found the queue empty
        self._after_wait = False  # _held holds the rest of wait()'s read, not yet handed out
        if lib is not None:
            self.kind = "socketcan-mmsg"
        self._pfd = _Pollfd(self._fd, _POLLIN, 0)
        self._pfd_ref = ctypes.byref(self._pfd)
        self._ts = _Timespec(0, 0)
        self._ts_ref = ctypes.byref(self._ts)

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

    def _read(self, out: list[Any], limit: int) -> bool:
        """One recvmmsg of up to `limit` frames appended to `out`; True when the queue ran dry."""
        rx = self._rx
        assert rx is not None and self._lib is not None
        n_ask = min(limit, rx.n)
        hdr = rx.hdr
        for i in range(min(self._rx_used, n_ask)):
            hdr[i].msg_hdr.msg_controllen = _ANC_SIZE  # the kernel wrote the length it used
        self.syscalls += 1
        n = self._lib.recvmmsg(self._fd, hdr, n_ask, _MSG_DONTWAIT, None)
        if n < 0:
            err = ctypes.get_errno()
            if n_ask >= self._rx_used:
                self._rx_used = 0
            if err in (errno_mod.EAGAIN, errno_mod.EINTR):
                return True
            raise can.CanOperationError(f"Failed to receive: {os.strerror(err)}", err)
        if n_ask >= self._rx_used:  # else headers past n_ask may still hold an old length: keep resetting them
            self._rx_used = n
        frames = ctypes.string_at(self._rx_frames, n * _CANFD_MTU)  # only what arrived
        ctrl = ctypes.string_at(self._rx_ctrl, n * _ANC_SIZE)
        channel = self.channel
        unpack_ts = _TIMESPEC.unpack_from
        unpack_cmsg = _CMSG_HDR.unpack_from
        unpack_head = _HEADER.unpack_from
        for i in range(n):
            h = hdr[i]
            size = h.msg_len
            off = i * _CANFD_MTU
            ts = 0.0
            if h.msg_hdr.msg_controllen >= _CMSG_DATA + _TIMESPEC.size:
                coff = i * _ANC_SIZE
                _clen, level, kind = unpack_cmsg(ctrl, coff)
                if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS:
                    sec, ns = unpack_ts(ctrl, coff + _CMSG_DATA)
                    ts = sec + ns * 1e-9
            if ts == 0.0:
                ts = time.time()
            can_id, length = unpack_head(frames, off)
            is_fd = size == _CANFD_MTU
            out.append(RxFrame(ts, can_id, frames[off + 8 : off + 8 + length], is_fd, frames[off + 5] if is_fd else 0, channel))
        return n < n_ask

    def wait(self, timeout: float) -> Any:
        if self._held:
            return self._held.pop(0)
        self.syscalls += 1
        lib = self._lib
        if lib is not None:
            # ppoll: one system call (select.select reads the clock first for its deadline)
            timeout = max(0.0, timeout)
            sec = int(timeout)
            self._ts.tv_sec, self._ts.tv_nsec = sec, int((timeout - sec) * 1e9)
            r = lib.ppoll(self._pfd_ref, 1, self._ts_ref, None)
            if r < 0:
                err = ctypes.get_errno()
                if err == errno_mod.EINTR:
                    return None
                raise can.CanOperationError(f"Failed to receive: {os.strerror(err)}", err)
            if r == 0:
                return None
        else:
            try:
                ready = self._select((self.sock,), (), (), max(0.0, timeout))[0]
            except OSError as exc:
                raise can.CanOperationError(f"Failed to receive: {exc.strerror}", exc.errno) from exc
            if not ready:
                return None
        out: list[Any] = []
        if self._rx is not None:
            dry = self._read(out, self._rx.n)
            if not out:
                return None
            self._held = out[1:]
            self._held_dry = dry
            self._after_wait = True
            return out[0]
        self._queued_one_by_one(out, 1)
        return out[0] if out else None

    def queued(self, out: list[Any], limit: int) -> bool:
        if self._after_wait:
            # the rest of wait()'s read first; when that read found the queue dry, so is it now
            # as far as this pass goes (frames that came since wake the next wait at once)
            held = self._held
            take = held[:limit]
            out.extend(take)
            del held[:limit]
            if held:
                return False
            self._after_wait = False
            if self._held_dry:
                return True
            limit -= len(take)
            if limit <= 0:
                return False
        if self._rx is not None:
            while limit > 0:
                n0 = len(out)
                if self._read(out, limit):
                    return True
                limit -= len(out) - n0
            return False
        return self._queued_one_by_one(out, limit)

    def _queued_one_by_one(self, out: list[Any], limit: int) -> bool:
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
            self.sock.send(pack_frame(msg), _MSG_DONTWAIT)
        except OSError as exc:
            raise can.CanOperationError(f"Failed to transmit: {exc.strerror}", exc.errno) from exc

    def send_packed(self, frames: Sequence[bytes]) -> int:
        """Send packed frames (:func:`pack_frame`), one ``sendmmsg`` per 8; how many went out
        before the first failure.  Raises ``can.CanOperationError`` when none of a call's
        frames went out (the errno of the failure)."""
        tx, lib = self._tx, self._lib
        if tx is None or lib is None:
            sent = 0
            for f in frames:
                self.syscalls += 1
                try:
                    self.sock.send(f, _MSG_DONTWAIT)
                except OSError as exc:
                    if sent:
                        return sent
                    raise can.CanOperationError(f"Failed to transmit: {exc.strerror}", exc.errno) from exc
                sent += 1
            return sent
        sent = 0
        total = len(frames)
        base = ctypes.addressof(tx.frames)
        while sent < total:
            chunk = frames[sent : sent + tx.n]
            for i, f in enumerate(chunk):
                ctypes.memmove(base + i * _CANFD_MTU, f, len(f))
                tx.iov[i].iov_len = len(f)
            self.syscalls += 1
            n = lib.sendmmsg(self._fd, tx.hdr, len(chunk), _MSG_DONTWAIT)
            if n < 0:
                err = ctypes.get_errno()
                if sent:
                    return sent
                raise can.CanOperationError(f"Failed to transmit: {os.strerror(err)}", err)
            sent += n
            if n < len(chunk):
                return sent
        return sent

    def send_many(self, msgs: Sequence[Any]) -> int:
        """Send `msgs` in order with as few system calls as the kernel allows; how many went out
        before the first failure (the failure itself is raised when it is the first frame)."""
        return self.send_packed([pack_frame(m) for m in msgs])

    def prepare(self, msgs: Sequence[Any]) -> Sequence[Any]:
        """The frames packed as the kernel takes them (:func:`pack_frame`)."""
        return [pack_frame(m) for m in msgs]

    def send_prepared(self, prepared: Sequence[Any]) -> int:
        return self.send_packed(prepared)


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
