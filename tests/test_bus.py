"""open_bus: python-can config conventions and BusError wrapping."""

from __future__ import annotations

import errno
import socket
import time
import uuid

import can
import pytest

from hexapose.daemon.bus import bus_config, open_bus
from hexapose.dbc.errors import BusError


def test_virtual_bus_from_explicit_args() -> None:
    ch = uuid.uuid4().hex
    with open_bus("virtual", ch) as a, open_bus("virtual", ch) as b:
        a.send(can.Message(arbitration_id=0x123, is_extended_id=False, data=b"\x01\x02"))
        got = b.recv(1.0)
        assert got is not None and got.arbitration_id == 0x123 and bytes(got.data) == b"\x01\x02"


def test_environment_configures_the_bus(monkeypatch: pytest.MonkeyPatch) -> None:
    ch = uuid.uuid4().hex
    monkeypatch.setenv("CAN_INTERFACE", "virtual")
    monkeypatch.setenv("CAN_CHANNEL", ch)
    cfg = bus_config()
    assert cfg["interface"] == "virtual" and cfg["channel"] == ch
    # explicit arguments win over the environment
    assert bus_config(channel="other")["channel"] == "other"
    with open_bus() as bus:
        assert bus.channel_info.endswith(ch)


def test_can_rc_is_honoured(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("CAN_INTERFACE", raising=False)
    monkeypatch.setitem(can.rc, "interface", "virtual")
    monkeypatch.setitem(can.rc, "channel", "rc-channel")
    cfg = bus_config()
    assert cfg["interface"] == "virtual" and cfg["channel"] == "rc-channel"


def test_config_file_context(tmp_path, monkeypatch: pytest.MonkeyPatch) -> None:
    for k in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE", "CAN_CONFIG"):
        monkeypatch.delenv(k, raising=False)
    conf = tmp_path / "can.conf"
    conf.write_text("[default]\ninterface = virtual\nchannel = from-file\n[HS]\nchannel = hs-file\nbitrate = 1000000\n")
    assert bus_config(config_path=str(conf))["channel"] == "from-file"
    hs = bus_config(config_path=str(conf), context="HS")
    assert hs["channel"] == "hs-file" and hs["bitrate"] == 1000000


def test_errors_are_bus_errors(monkeypatch: pytest.MonkeyPatch) -> None:
    for k in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_CONFIG"):
        monkeypatch.delenv(k, raising=False)
    monkeypatch.setattr(can.util, "CONFIG_FILES", [])
    with pytest.raises(BusError, match="no CAN interface"):
        open_bus()
    with pytest.raises(BusError, match="unknown CAN interface"):
        open_bus("no-such-interface", "x")


def test_socketcan_oserror_keeps_errno() -> None:
    try:
        s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    except OSError:
        has_can = False
    else:
        s.close()
        has_can = True
    name = "hxp" + uuid.uuid4().hex[:8]  # an interface that does not exist
    with pytest.raises(BusError) as ei:
        open_bus("socketcan", name)
    assert ei.value.errno in ((errno.ENODEV,) if has_can else (errno.EAFNOSUPPORT, errno.ENODEV))
    assert isinstance(ei.value.__cause__, OSError)


# ----------------------------------------------------------------------------- batched frame I/O


def _socketcan_pair():  # type: ignore[no-untyped-def]
    """A datagram socket pair standing in for a raw CAN socket (same recvmsg / SO_TIMESTAMPNS)."""
    import socket

    a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)
    b.setsockopt(socket.SOL_SOCKET, 35, 1)  # SO_TIMESTAMPNS, as python-can sets on its CAN socket
    return a, b


def test_socketcan_io_reads_every_queued_frame_with_the_kernel_timestamp() -> None:
    """The SocketCAN fast path parses struct can_frame / canfd_frame as python-can does, takes
    the receive time from SO_TIMESTAMPNS, and the codec decodes what it returns."""
    import struct
    import time

    from can.interfaces.socketcan.socketcan import build_can_frame, capture_message

    from hexapose.daemon.bus import SocketcanIO
    from hexapose.dbc.codec import Codec

    codec = Codec.from_dbc()
    msgs = codec.encode_inputs(5, {"L1": 0.5, "L2": 0.51, "L3": 0.52, "L4": 0.53, "L5": 0.54, "L6": 0.55})
    fd = can.Message(arbitration_id=0x123, data=bytes(range(12)), is_fd=True, bitrate_switch=True, is_extended_id=False)
    ext = can.Message(arbitration_id=0x1ABCDE, data=b"\x01\x02", is_extended_id=True)
    err = can.Message(arbitration_id=0x040, data=bytes(8), is_error_frame=True, is_extended_id=False)
    a, b = _socketcan_pair()
    try:
        io = SocketcanIO(None, sock=b)  # type: ignore[arg-type]
        out: list = []
        assert io.queued(out, 64) is True and out == []
        t0 = time.time()
        for m in [*msgs, fd, ext, err]:
            a.send(build_can_frame(m))
        # python-can's own parser on a copy of the first frame, for comparison
        a.send(build_can_frame(msgs[0]))
        out = []
        assert io.queued(out, len(msgs) + 3) is False  # stopped at the limit, one still queued
        ref = capture_message(b)
        assert io.queued([], 64) is True
        for got, m in zip(out, msgs):
            assert got.arbitration_id == m.arbitration_id and bytes(got.data) == bytes(m.data)
            assert not got.is_fd and not got.is_extended_id and not got.is_error_frame and got.dlc == len(m.data)
            assert t0 - 1.0 < got.timestamp <= time.time()
        assert ref is not None and ref.arbitration_id == out[0].arbitration_id and bytes(ref.data) == bytes(out[0].data)
        f, e, r = out[len(msgs):]
        assert f.is_fd and f.bitrate_switch and f.data == bytes(range(12)) and f.arbitration_id == 0x123
        assert e.is_extended_id and e.arbitration_id == 0x1ABCDE and e.data == b"\x01\x02"
        assert r.is_error_frame and r.arbitration_id == 0x040
        decoded = [codec.decode(m) for m in out[: len(msgs)]]
        assert all(d is not None and d.sample == 5 for d in decoded)
        assert decoded[0].values == Codec.from_dbc().decode(msgs[0]).values  # type: ignore[union-attr]  (a fresh codec: no counter history)
        # sending: the frame python-can would build, straight to the socket
        io.send(msgs[1])
        assert a.recv(72) == build_can_frame(msgs[1])
        assert struct.unpack_from("=I", build_can_frame(ext))[0] & 0x80000000
    finally:
        a.close()
        b.close()


def test_frame_io_picks_the_fast_path_for_the_bus() -> None:
    from hexapose.daemon.bus import FrameIO, VirtualIO, frame_io

    bus = can.Bus(interface="virtual", channel="fio-test", can_filters=[{"can_id": 0x100, "can_mask": 0x7FF, "extended": False}])
    other = can.Bus(interface="virtual", channel="fio-test")
    try:
        io = frame_io(bus)
        assert isinstance(io, VirtualIO) and io.kind == "virtual"
        for i in (0x100, 0x200, 0x100):
            other.send(can.Message(arbitration_id=i, data=b"\x00", is_extended_id=False))
        out: list = []
        assert io.queued(out, 64) is True
        assert [m.arbitration_id for m in out] == [0x100, 0x100]  # python-can's filters still apply
        assert io.wait(0.01) is None
        other.send(can.Message(arbitration_id=0x100, data=b"\x01", is_extended_id=False))
        m = io.wait(1.0)
        assert m is not None and m.data == b"\x01"

        class Plain:
            def recv(self, timeout=None):  # type: ignore[no-untyped-def]
                return None

        assert type(frame_io(Plain())) is FrameIO  # type: ignore[arg-type]
    finally:
        bus.shutdown()
        other.shutdown()


def test_virtual_io_send_delivers_what_virtualbus_send_does() -> None:
    """VirtualIO.send (no deepcopy) gives every other receiver on the channel the frame
    python-can's own send gives it: same fields, stamped now, is_rx, the receiver's own data
    buffer; nothing to the sender's own queue."""
    from hexapose.daemon.bus import frame_io

    ch = "vio-send-test"
    a, b, c = (can.Bus(interface="virtual", channel=ch) for _ in range(3))
    try:
        msg = can.Message(arbitration_id=0x123, data=bytearray(b"\x01\x02\x03"), is_extended_id=False, is_fd=True, bitrate_switch=True,
                          error_state_indicator=True, timestamp=5.0)
        a.send(msg)  # python-can's reference
        ref = b.recv(1.0)
        t0 = time.time()
        frame_io(a).send(msg)
        got, got_c = b.recv(1.0), c.recv(1.0)
        assert ref is not None and got is not None and got_c is not None
        for f in ("arbitration_id", "is_extended_id", "is_remote_frame", "is_error_frame", "channel", "dlc", "data", "is_fd", "is_rx", "bitrate_switch",
                  "error_state_indicator"):
            assert getattr(got, f) == getattr(ref, f), f
        assert got.is_rx and got.channel == ch and t0 <= got.timestamp <= time.time()
        assert got.data is not msg.data and got.data is not got_c.data  # each receiver its own bytes
        got.data[0] = 0xFF
        assert msg.data[0] == 1 and got_c.data[0] == 1
        assert a.recv(0.0) is None  # not to itself (receive_own_messages is off)
    finally:
        for x in (a, b, c):
            x.shutdown()


def test_pack_frame_is_byte_for_byte_python_cans_frame_and_unpacks_back() -> None:
    from can.interfaces.socketcan.socketcan import build_can_frame

    from hexapose.daemon.bus import pack_frame, unpack_frame

    msgs = [
        can.Message(arbitration_id=0x100, data=bytes(range(8)), is_extended_id=False),
        can.Message(arbitration_id=0x101, data=b"\x01\x02\x03", is_extended_id=False),
        can.Message(arbitration_id=0x1ABCDE, data=b"\x01\x02", is_extended_id=True),
        can.Message(arbitration_id=0x040, data=bytes(8), is_error_frame=True, is_extended_id=False),
        can.Message(arbitration_id=0x123, data=bytes(range(12)), is_fd=True, bitrate_switch=True, is_extended_id=False),
        can.Message(arbitration_id=0x124, data=bytes(range(10)), is_fd=True, error_state_indicator=True, is_extended_id=False),  # padded to 12
        can.Message(arbitration_id=0x125, data=b"", is_extended_id=False),
    ]
    for m in msgs:
        assert pack_frame(m) == build_can_frame(m), m
        back = unpack_frame(pack_frame(m))
        assert back.arbitration_id == m.arbitration_id and back.is_extended_id == m.is_extended_id
        assert back.is_fd == m.is_fd and back.is_error_frame == m.is_error_frame
        assert bytes(back.data)[: len(m.data)] == bytes(m.data)
        assert back.bitrate_switch == m.bitrate_switch and back.error_state_indicator == m.error_state_indicator


def test_socketcan_io_batches_reads_and_sends_into_single_system_calls() -> None:
    """wait() is one ppoll and one recvmmsg that takes every queued frame; the next queued()
    hands out the rest without a system call; send_many is one sendmmsg.  The one-by-one
    fallback (no recvmmsg in libc) returns the same frames."""
    from can.interfaces.socketcan.socketcan import build_can_frame

    from hexapose.daemon.bus import SocketcanIO, _libc
    from hexapose.dbc.codec import Codec

    if _libc() is None:
        pytest.skip("libc without recvmmsg / sendmmsg")
    codec = Codec.from_dbc()
    msgs = codec.encode_inputs(9, {"L1": 0.5, "L2": 0.51, "L3": 0.52, "L4": 0.53, "L5": 0.54, "L6": 0.55})
    for batch in (True, False):
        a, b = _socketcan_pair()
        try:
            io = SocketcanIO(None, sock=b, batch=batch)  # type: ignore[arg-type]
            assert io.wait(0.01) is None
            io.syscalls = 0
            for m in msgs:
                a.send(build_can_frame(m))
            first = io.wait(1.0)
            rest: list = []
            assert io.queued(rest, 64) is True
            got = [first, *rest]
            assert [(g.arbitration_id, bytes(g.data)) for g in got] == [(m.arbitration_id, bytes(m.data)) for m in msgs]
            assert all(g.timestamp > 0 for g in got)
            if batch:
                assert io.kind == "socketcan-mmsg"
                assert io.syscalls == 2  # ppoll + recvmmsg; queued() found the rest already read, and the queue dry
            else:
                assert io.syscalls == 1 + len(msgs) + 1  # select, one recvmsg per frame, one that finds it empty
            # a limit smaller than what is queued: not dry, the rest comes next time
            for m in msgs:
                a.send(build_can_frame(m))
            part: list = []
            assert io.queued(part, 2) is False and len(part) == 2
            more: list = []
            assert io.queued(more, 64) is True and len(more) == len(msgs) - 2
            io.syscalls = 0
            assert io.send_many(msgs) == len(msgs)
            assert io.syscalls == (1 if batch else len(msgs))
            assert [a.recv(72) for _ in msgs] == [build_can_frame(m) for m in msgs]
        finally:
            a.close()
            b.close()


def test_send_many_reports_how_far_it_got_and_raises_the_failure_on_the_next_call() -> None:
    from hexapose.daemon.bus import FrameIO

    class Failing:
        def __init__(self) -> None:
            self.sent: list[int] = []

        def send(self, msg: can.Message) -> None:
            if msg.arbitration_id == 3:
                raise can.CanOperationError("Transmit buffer full", 105)
            self.sent.append(msg.arbitration_id)

    bus = Failing()
    io = FrameIO(bus)  # type: ignore[arg-type]
    msgs = [can.Message(arbitration_id=i, data=b"", is_extended_id=False) for i in range(1, 6)]
    assert io.send_many(msgs) == 2  # 1 and 2 went out; 3 failed
    with pytest.raises(can.CanOperationError):
        io.send_many(msgs[2:])  # the failure of 3, without sending again
    assert io.send_many(msgs[3:]) == 2
    assert bus.sent == [1, 2, 4, 5]


def test_sleep_until_an_absolute_monotonic_deadline() -> None:
    import time

    from hexapose.daemon.bus import sleep_until

    t0 = time.monotonic()
    sleep_until(t0 + 0.02)
    assert time.monotonic() >= t0 + 0.02
    t1 = time.monotonic()
    sleep_until(t1 - 5.0)  # in the past: at once (wide margin: a busy machine)
    assert time.monotonic() - t1 < 1.0
