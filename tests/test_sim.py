"""Plant simulator on python-can's virtual bus: frames equal the IK of the truth, faults are counted."""

from __future__ import annotations

import json
import math

import can
import numpy as np
import pytest

from hexapose.dbc.codec import Codec
from hexapose.daemon.sim import CsvTrajectory, Faults, Simulator, Sinusoid, SmoothRandom, Static, make_trajectory
from hexapose.solvers import ConfigError, Geometry, Pose, inverse_kinematics
from hexapose.solvers.noise import NoiseModel



def _drain(rx: can.BusABC) -> list[can.Message]:
    out = []
    while (m := rx.recv(0.05)) is not None:
        out.append(m)
    return out


def test_sensor_set_follows_geometry_encoders(general: Geometry, planar9: Geometry) -> None:
    assert Simulator.sensor_names(general) == ["L1", "L2", "L3", "L4", "L5", "L6", "t1_1", "t2_1", "t1_2", "t2_2"]
    names = Simulator.sensor_names(planar9)
    assert names[:6] == [f"L{k}" for k in range(1, 7)] and names[-3:] == ["L7", "L8", "L9"]
    sim = Simulator(planar9, noise=NoiseModel(), rate_hz=100)
    s = sim.generate_sample(0)
    ids = {m.arbitration_id for m in s.frames}
    assert ids == {m.frame_id for m in sim.codec.input_messages_for(names)}


@pytest.mark.parametrize("fd", [False, True], ids=["classic", "fd"])
def test_frames_carry_the_ik_of_the_truth(general: Geometry, vbus, tmp_path, fd: bool) -> None:
    tx, rx = vbus
    codec = Codec.from_dbc(fd=fd)
    truth = tmp_path / "truth.jsonl"
    sim = Simulator(general, Codec.from_dbc(fd=fd), tx, Sinusoid.default(general), NoiseModel(), rate_hz=200, truth_path=truth, realtime=False)
    stats = sim.run(samples=300)
    assert stats.samples == 300 and stats.send_errors == 0
    frames = [codec.decode(m) for m in _drain(rx)]
    assert all(f is not None for f in frames) and not codec.rejects
    lines = [json.loads(x) for x in truth.read_text().splitlines()]
    assert len(lines) == 300
    assert set(lines[0]) >= {"sample", "t", "position", "quaternion"}
    by_counter: dict[int, dict[str, float]] = {}
    for f in frames:
        by_counter.setdefault(f.sample, {}).update(f.values)
    # the last `modulus` samples are unambiguous by counter
    for rec in lines[-min(200, codec.sample_modulus):]:
        assert rec["t"] == pytest.approx(rec["sample"] / 200)
        got = by_counter[rec["counter"]]
        ik = inverse_kinematics(general, Pose(rec["position"], rec["quaternion"]))
        for k in range(6):
            assert got[f"L{k + 1}"] == pytest.approx(ik.lengths[k], abs=2.5e-7 + 1e-12)
        for leg in (1, 2):
            assert got[f"t1_{leg}"] == pytest.approx(ik.angles[leg][0], abs=2.5e-7 + 1e-12)
            assert got[f"t2_{leg}"] == pytest.approx(ik.angles[leg][1], abs=2.5e-7 + 1e-12)
        assert "t1_3" not in got


def test_noise_is_applied(general: Geometry) -> None:
    sim = Simulator(general, trajectory=Static(Pose(general.home_position)), noise=NoiseModel(length_sigma=1e-5), rate_hz=100, seed=3)
    ik = inverse_kinematics(general, Pose(general.home_position))
    err = np.array([sim.generate_sample(k).values["L1"] - ik.lengths[0] for k in range(400)])
    assert 0.7e-5 < err.std() < 1.3e-5 and abs(err.mean()) < 3e-6


def _run_faults(general: Geometry, faults: Faults, n: int = 400, fd: bool = False):
    sim = Simulator(general, Codec.from_dbc(fd=fd), None, Sinusoid.default(general), NoiseModel(), rate_hz=500, faults=faults, seed=7)
    codec = Codec.from_dbc(fd=fd)
    samples = [sim.generate_sample(k) for k in range(n)]
    frames = [codec.decode(m) for s in samples for m in s.frames]
    return sim, codec, samples, frames


@pytest.mark.parametrize("fd", [False, True], ids=["classic", "fd"])
def test_frame_faults_are_counted_by_reason(general: Geometry, fd: bool) -> None:
    sim, codec, _, _ = _run_faults(general, Faults(bad_crc=0.05), fd=fd)
    assert sim.stats.injected["bad_crc"] > 0
    assert sum(n for (i, r), n in codec.rejects.items() if r == "crc") == sim.stats.injected["bad_crc"]

    sim, codec, _, _ = _run_faults(general, Faults(wrong_dlc=0.05), fd=fd)
    assert sim.stats.injected["wrong_dlc"] > 0
    assert sum(n for (i, r), n in codec.rejects.items() if r == "dlc") == sim.stats.injected["wrong_dlc"]

    sim, codec, _, _ = _run_faults(general, Faults(unknown_id=0.2), fd=fd)
    assert sim.stats.injected["unknown_id"] > 0
    assert sum(n for (i, r), n in codec.rejects.items() if r == "unknown_id") == sim.stats.injected["unknown_id"]

    sim, codec, _, _ = _run_faults(general, Faults(counter_jump=0.05), fd=fd)
    jumps = sim.stats.injected["counter_jump"]
    assert jumps > 0 and not codec.rejects
    for fid in {f for (f, _) in codec.events}:
        assert codec.events[(fid, "counter_jump")] == jumps

    sim, codec, _, frames = _run_faults(general, Faults(garbage_rate_hz=50.0, garbage_burst=30), fd=fd)
    assert sim.stats.injected["garbage"] > 0
    assert sum(codec.rejects.values()) == sim.stats.injected["garbage"]
    assert sum(codec.accepted.values()) == 400 * (5 if not fd else 2)


def test_drop_and_window(general: Geometry) -> None:
    faults = Faults(drop=1.0, drop_messages=("HXP_LEN_34",), start_s=0.2, stop_s=0.4)
    sim, codec, samples, _ = _run_faults(general, faults)
    assert sim.stats.injected["drop"] == 100  # 0.2 s at 500 Hz, one message
    missing = [s.sample for s in samples if 0x101 not in {m.arbitration_id for m in s.frames}]
    assert missing == list(range(100, 200))
    assert codec.events[(0x101, "counter_jump")] == 1


def test_stuck_and_bias(general: Geometry) -> None:
    sim, codec, samples, frames = _run_faults(general, Faults(stuck=("L3",), bias={"t1_2": 1e-3}, start_s=0.1))
    l3 = [s.values["L3"] for s in samples]
    assert len(set(l3[50:])) == 1 and len(set(l3[:50])) > 1
    for s in samples[60:70]:
        ik = inverse_kinematics(general, Pose(s.position, s.quaternion))
        assert s.values["t1_2"] - ik.angles[2][0] == pytest.approx(1e-3, abs=1e-9)
    assert sim.stats.injected["stuck"] == 350 and sim.stats.injected["bias"] == 350


def test_faults_parse() -> None:
    f = Faults.parse(["drop=0.1", "stuck=L3,L4", "bias=L2:1e-4", "bad_crc=0.01", "garbage=2", "burst=5", "from=1", "until=2.5",
                      "drop_messages=HXP_LEN_12"])
    assert f.drop == 0.1 and f.stuck == ("L3", "L4") and f.bias == {"L2": 1e-4} and f.garbage_rate_hz == 2
    assert f.garbage_burst == 5 and f.start_s == 1 and f.stop_s == 2.5 and f.drop_messages == ("HXP_LEN_12",)
    for bad in ("drop", "drop=2", "wobble=1", "bias=L2:x"):
        with pytest.raises(ConfigError):
            Faults.parse([bad])
    with pytest.raises(ConfigError, match="no measurement"):
        Simulator(faults=Faults(stuck=("L12",)))


def test_trajectories(general: Geometry, tmp_path) -> None:
    t = np.linspace(0, 10, 501)
    for traj in (Sinusoid.default(general), SmoothRandom.default(general, seed=2), make_trajectory("static", general)):
        p, q = traj.poses(t)
        assert p.shape == (501, 3) and q.shape == (501, 4)
        assert np.allclose(np.linalg.norm(q, axis=1), 1)
        assert np.all(np.abs(p - general.home_position) <= np.array(general.workspace.position) * 0.5 + 1e-12)
    p, _ = SmoothRandom.default(general, seed=2).poses(t)
    assert np.max(np.abs(np.diff(p, axis=0))) < 0.01  # smooth: < 1 cm per 20 ms
    csvp = tmp_path / "poses.csv"
    csvp.write_text("t,x,y,z,roll,pitch,yaw\n0,0,0,0.7,0,0,0\n1,0.1,0,0.7,0,0,0.2\n")
    traj = CsvTrajectory.load(csvp)
    p, q = traj.poses(np.array([0.0, 0.5, 1.0, 2.0]))
    assert p[:, 0] == pytest.approx([0, 0.05, 0.1, 0.1])
    assert Pose(p[3], q[3]).rpy()[2] == pytest.approx(0.2)
    assert Pose(p[1], q[1]).rpy()[2] == pytest.approx(0.1, abs=1e-3)
    (tmp_path / "bad.csv").write_text("t,x,y\n0,1,2\n")
    with pytest.raises(ConfigError, match="columns"):
        CsvTrajectory.load(tmp_path / "bad.csv")
    with pytest.raises(ConfigError, match="unknown trajectory"):
        make_trajectory("zigzag", general)


def test_realtime_thread_start_stop(general: Geometry, vbus, tmp_path) -> None:
    tx, rx = vbus
    truth = tmp_path / "t.csv"
    sim = Simulator(general, None, tx, rate_hz=500, truth_path=truth, jitter_s=2e-4, latency_s=1e-4)
    sim.start()
    got = 0
    while got < 50:
        assert rx.recv(2.0) is not None
        got += 1
    stats = sim.stop()
    assert not sim.running and stats.samples > 0 and stats.frames_sent >= 50
    rows = truth.read_text().splitlines()
    assert rows[0].startswith("sample,counter,t,mono,x,y,z,qw") and len(rows) == stats.samples + 1


def test_run_needs_a_bus(general: Geometry) -> None:
    with pytest.raises(ConfigError, match="bus"):
        Simulator(general).run(samples=1)
    with pytest.raises(ConfigError):
        Simulator(general, rate_hz=0)


def test_sim_command(vbus, tmp_path, capsys: pytest.CaptureFixture[str]) -> None:
    from hexapose.daemon.cli import main

    tx, rx = vbus
    truth = tmp_path / "truth.jsonl"
    name = tx.channel_info.removeprefix("Virtual bus channel ")
    rc = main(["sim", "-i", "virtual", "-c", name, "--samples", "20", "--fast", "--truth", str(truth), "--fault", "bad_crc=1"])
    assert rc == 0
    stats = json.loads(capsys.readouterr().out)
    assert stats["samples"] == 20 and stats["injected"]["bad_crc"] == 100
    assert len(truth.read_text().splitlines()) == 20
    assert math.isfinite(stats["elapsed_s"])
    assert len(_drain(rx)) == 100


class FakeTime:
    """A monotonic clock whose sleep always oversleeps by `over` seconds (and once stalls)."""

    def __init__(self, over: float = 3e-4, stall_at: float | None = None, stall: float = 0.0):
        self.now = 100.0
        self.over = over
        self.stall_at = stall_at
        self.stall = stall

    def clock(self) -> float:
        return self.now

    def sleep(self, d: float) -> None:
        self.now += d + self.over
        if self.stall_at is not None and self.now >= self.stall_at:
            self.now += self.stall
            self.stall_at = None


class RecordingBus(can.BusABC):
    def __init__(self, clock):
        self.clock = clock
        self.sent: list[tuple[float, can.Message]] = []
        super().__init__(channel="rec")

    def send(self, msg, timeout=None):
        self.sent.append((self.clock(), msg))

    def _recv_internal(self, timeout):
        return None, False


def test_pacing_uses_absolute_deadlines_so_oversleep_does_not_accumulate(general: Geometry) -> None:
    ft = FakeTime(over=3e-4)
    bus = RecordingBus(ft.clock)
    sim = Simulator(general, bus=bus, noise=NoiseModel(), rate_hz=500, clock=ft.clock, sleep=ft.sleep)
    stats = sim.run(samples=2000)
    assert stats.samples == 2000 and stats.late_skipped == 0
    t0 = bus.sent[0][0]
    # sample k is sent within one oversleep after its deadline t0 + k / rate, for every k: no drift
    late = [t - (t0 + k / 500.0) for k, (t, _) in enumerate(bus.sent[::5])]
    assert max(late) <= 3e-4 + 1e-9 and min(late) >= -1e-9
    bus.shutdown()


def test_a_stall_skips_late_samples_then_keeps_the_schedule(general: Geometry) -> None:
    ft = FakeTime(over=1e-9, stall_at=100.5, stall=0.1)  # 50 periods lost at t = 0.5 s
    bus = RecordingBus(ft.clock)
    sim = Simulator(general, bus=bus, noise=NoiseModel(), rate_hz=500, clock=ft.clock, sleep=ft.sleep, max_lag=5)
    stats = sim.run(duration=1.0)
    assert 40 <= stats.late_skipped <= 50
    assert stats.samples + stats.late_skipped == 500
    codec = Codec.from_dbc()
    counters = [codec.decode_message(m).counter for _, m in bus.sent[::5]]
    jumps = [(b - a) % 256 for a, b in zip(counters, counters[1:])]
    assert sorted(set(jumps)) == [1, stats.late_skipped + 1]  # one gap: the lost samples
    t_last = bus.sent[-1][0]
    assert t_last - 100.0 == pytest.approx(499 / 500, abs=1e-6)  # back on the original schedule
    bus.shutdown()


def _raw_pair(monkeypatch: pytest.MonkeyPatch):  # type: ignore[no-untyped-def]
    """The simulator's SocketCAN path on a datagram socket pair: what it sends arrives on `rx`."""
    import socket

    import hexapose.daemon.sim as sim_mod
    from hexapose.daemon.bus import SocketcanIO

    tx, rx = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)
    tx.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 20)
    rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
    ios: list[SocketcanIO] = []

    def fake_frame_io(bus: can.BusABC) -> SocketcanIO:
        ios.append(SocketcanIO(bus, sock=tx))
        return ios[-1]

    monkeypatch.setattr(sim_mod, "frame_io", fake_frame_io)
    return tx, rx, ios


def _received(rx) -> list[bytes]:  # type: ignore[no-untyped-def]
    out = []
    rx.setblocking(False)
    while True:
        try:
            out.append(rx.recv(72))
        except BlockingIOError:
            return out


@pytest.mark.parametrize("fd", [False, True])
def test_on_socketcan_a_sample_is_one_send_and_pre_encoded_frames_equal_the_codecs(general: Geometry, monkeypatch: pytest.MonkeyPatch, fd: bool) -> None:
    """On SocketCAN the simulator sends each sample's frames with one sendmmsg, packed as
    python-can would; prepare(encode=True) (what `hexapose sim` does for a run without faults)
    sends exactly the frames the codec encodes sample by sample."""
    from can.interfaces.socketcan.socketcan import build_can_frame

    tx, rx, ios = _raw_pair(monkeypatch)

    class NoBus(can.BusABC):
        def __init__(self) -> None:
            super().__init__(channel="raw")

        def send(self, msg, timeout=None):  # type: ignore[no-untyped-def]
            raise AssertionError("the raw socket path sends, not python-can")

        def _recv_internal(self, timeout):  # type: ignore[no-untyped-def]
            return None, False

    n = 40
    try:
        a = Simulator(general, Codec.from_dbc(fd=fd), NoBus(), rate_hz=200, seed=5, realtime=False, keep=True)
        a.prepare(samples=n)
        sa = a.run(samples=n)
        got_a = _received(rx)
        assert got_a == [build_can_frame(m) for s in (a.generated or []) for m in s.frames]
        assert sa.frames_sent == len(got_a) and ios[-1].syscalls == n  # one sendmmsg per sample
        b = Simulator(general, Codec.from_dbc(fd=fd), NoBus(), rate_hz=200, seed=5, realtime=False)
        b.prepare(samples=n, encode=True)
        assert b._packed is not None and len(b._packed) == n
        sb = b.run(samples=n)
        assert _received(rx) == got_a and sb.frames_sent == len(got_a) and sb.samples == n
    finally:
        tx.close()
        rx.close()
