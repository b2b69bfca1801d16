"""A valid pose must still be fresh when it goes out, not only when its tick checked the age.

Seen end to end on vcan in User-Mode Linux (tests/test_e2e_vcan.py): with
``max_sample_age`` 30 ms at 50 Hz, poses left with ``Valid = 1`` up to 66 ms after
the newest frame of their set was received.  ``loop.step()`` ages the set at the
tick's ``now``, then solves; the daemon encodes and sends after that, so whatever
the solve, the encoding and a preempted process cost comes on top of an age that
already passed the check.  Here the solve is made slow on purpose (60 ms) to show
it on the host in a deterministic way.
"""

from __future__ import annotations

import time
from typing import Any

from daemon_support import DaemonThread, Sensors, channel_name, make_config
from hexapose.solvers import Pose
from hexapose.solvers.solution import Solution, Status

SOLVE_S = 0.06


def test_a_pose_older_than_max_sample_age_when_sent_is_not_valid() -> None:
    ch = channel_name()
    cfg = make_config(ch, loop={"rate_hz": 10.0, "max_sample_age_ms": 30.0})
    g = cfg.geometry.geometry
    home = Pose(g.home_position, g.home_quaternion)
    max_age = cfg.loop.max_age

    def slow_solve(geometry: Any, measurement: Any, method: str, prior: Any = None, **kw: Any) -> Solution:
        time.sleep(SOLVE_S)
        return Solution(pose=home, status=Status.UNIQUE, method="four_angles", refined=True, cost=0.5)

    sensors = Sensors(g, ch, rate_hz=10.0)
    sensors.start()
    try:
        with DaemonThread(cfg, solve=slow_solve) as dt:
            dt.wait_for(lambda t: sum(x.fresh for x in t) >= 10, timeout=60)
            with dt._lock:
                ticks, sent = list(dt.ticks), list(dt.sent)
    finally:
        sensors.stop()
    solved = [(x, s) for x, s in zip(ticks, sent) if x.fresh]
    assert len(solved) >= 10
    # the age when the pose left: kernel (here: bus) receive time of the set's newest frame to
    # the wall-clock time after the tick's last frame; 10 ms for the sends themselves
    late_valid = [round((s - x.newest_rx) * 1e3, 1) for x, s in solved if x.valid and s - x.newest_rx > max_age + 0.01]
    assert not late_valid, f"valid poses older than max_sample_age {max_age * 1e3:.0f} ms when sent (ms): {late_valid[:10]}"
    # every solve took longer than max_sample_age: each went out stale, and was counted so
    assert all(x.status == "stale" and not x.valid for x, _ in solved)
    assert dt.daemon.state.diag.expired_at_send >= len(solved)


def test_the_last_check_comes_after_the_frames_are_prepared_and_a_late_send_is_counted(monkeypatch: Any) -> None:
    """The frames are prepared for the kernel (FrameIO.prepare: packed, on SocketCAN) before
    the last age check, so only the send itself follows it.  A process that loses its CPU
    inside the send (here: a send that takes longer than max_sample_age) cannot recall the
    frame: it is counted in ``valid_sent_late``, not silent."""
    from hexapose.daemon.bus import VirtualIO
    from hexapose.daemon import loop as loop_mod
    from hexapose.daemon import run as run_mod

    ch = channel_name()
    cfg = make_config(ch, loop={"rate_hz": 10.0, "max_sample_age_ms": 30.0})
    g = cfg.geometry.geometry
    home = Pose(g.home_position, g.home_quaternion)
    order: list[str] = []

    def solve(geometry: Any, measurement: Any, method: str, prior: Any = None, **kw: Any) -> Solution:
        return Solution(pose=home, status=Status.UNIQUE, method="four_angles", refined=True, cost=0.5)

    real_prepare, real_send, real_expire = VirtualIO.prepare, VirtualIO.send_prepared, loop_mod.expire

    def prepare(self: Any, msgs: Any) -> Any:
        order.append("prepare")
        return real_prepare(self, msgs)

    def expire(state: Any, out: Any, now: float) -> Any:
        order.append("check")
        return real_expire(state, out, now)

    def slow_send(self: Any, prepared: Any) -> int:
        order.append("send")
        time.sleep(0.05)  # preempted inside the send: longer than max_sample_age
        return real_send(self, prepared)

    monkeypatch.setattr(VirtualIO, "prepare", prepare)
    monkeypatch.setattr(VirtualIO, "send_prepared", slow_send)
    monkeypatch.setattr(run_mod, "expire", expire)
    sensors = Sensors(g, ch, rate_hz=10.0)
    sensors.start()
    try:
        with DaemonThread(cfg, solve=solve) as dt:
            dt.wait_for(lambda t: sum(x.fresh and x.valid for x in t) >= 3, timeout=60)
            with dt._lock:
                ticks = list(dt.ticks)
    finally:
        sensors.stop()
    valid = [x for x in ticks if x.fresh and x.valid]
    assert len(valid) >= 3
    # each tick: prepare, check, send (a stale one is prepared again after the check)
    first = order.index("send")
    assert order[first - 2 : first + 1] == ["prepare", "check", "send"], order[:12]
    assert all(order[i - 1] in ("check", "prepare") for i, x in enumerate(order) if x == "send")
    diag = dt.daemon.diagnostics()
    assert diag["valid_sent_late"] >= len(valid) and diag["valid_sent_late"] == dt.daemon.state.diag.valid_sent_late
    assert f"{diag['valid_sent_late']} valid sent late" in dt.daemon.one_line()  # systemd STATUS=, hexapose demo
