"""The daemon's pure core: coherent sample sets, stale/no_data, ambiguity policy, caching.

No bus and no clock: frames and times are invented; the solver is a stand-in
where the test is about the loop's decisions, not about solving (the last test
runs the real solver on the Fig. 3 machine, where every solve is ambiguous).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hexapose.daemon.config import config_from_dict
from hexapose.daemon.loop import expire, Assembler, DaemonState, required_names, step
from hexapose.solvers import Geometry, Pose, Solution, Status
from hexapose.solvers.ik import inverse_kinematics


@dataclass(frozen=True)
class Frame:
    sample: int
    values: dict[str, float]
    timestamp: float = 0.0
    arbitration_id: int = 0x100


def cfg(**sections: Any):  # type: ignore[no-untyped-def]
    data: dict[str, Any] = {"bus": {"interface": "virtual"}, "geometry": {"example": "general-6-6"}}
    data.update(sections)
    return config_from_dict(data, source="test")


REQ = ("a", "b", "c")


def test_set_completes_only_with_every_required_name() -> None:
    a = Assembler(REQ, 256)
    assert not a.add(Frame(5, {"a": 1.0}), 0.0)
    assert not a.add(Frame(5, {"b": 2.0}), 0.001)
    assert a.latest is None
    assert a.add(Frame(5, {"c": 3.0, "extra": 9.0}), 0.002)
    assert a.latest is not None and a.latest.sample == 5
    assert dict(a.latest.values) == {"a": 1.0, "b": 2.0, "c": 3.0, "extra": 9.0}
    assert a.latest.completed == 0.002 and a.completed == 1


def test_older_instant_never_mixes_with_newer() -> None:
    a = Assembler(REQ, 256)
    # sample 7 starts, then sample 8 arrives complete before 7 finishes
    a.add(Frame(7, {"a": 70.0, "b": 71.0}), 0.0)
    for n in REQ:
        a.add(Frame(8, {n: 80.0}), 0.001)
    assert a.latest is not None and a.latest.sample == 8
    assert 7 not in a.pending and a.abandoned == 1
    # the late remainder of sample 7 is dropped, never merged into 8 or completing 7
    assert not a.add(Frame(7, {"c": 72.0}), 0.002)
    assert a.late == 1 and a.latest.sample == 8
    assert set(a.latest.values.values()) == {80.0}


def test_interleaved_instants_complete_independently() -> None:
    a = Assembler(REQ, 256)
    a.add(Frame(1, {"a": 1}), 0)
    a.add(Frame(2, {"a": 2}), 0)
    a.add(Frame(1, {"b": 1}), 0)
    a.add(Frame(2, {"b": 2}), 0)
    assert a.add(Frame(1, {"c": 1}), 0) and a.latest.sample == 1  # type: ignore[union-attr]
    assert a.add(Frame(2, {"c": 2}), 0) and a.latest.sample == 2  # type: ignore[union-attr]
    assert set(a.latest.values.values()) == {2}  # type: ignore[union-attr]


def test_counter_wraps() -> None:
    a = Assembler(REQ, 256)
    for s in (254, 255, 0, 1):
        done = [a.add(Frame(s, {n: float(s)}), 0.0) for n in REQ]
        assert done == [False, False, True], s
        assert a.latest.sample == s  # type: ignore[union-attr]
    assert a.newer(0, 255) and not a.newer(255, 0) and not a.newer(1, 1)
    assert not a.add(Frame(255, {"a": 0.0}), 0.0)  # 255 is older than 1 after the wrap
    assert a.late == 1


def test_resync_after_a_long_gap_accepts_any_counter() -> None:
    a = Assembler(REQ, 256, resync_after=0.1)
    for n in REQ:
        a.add(Frame(100, {n: 1.0}), 0.0)
    # a sensor restart: counters begin again at 0 (which looks "older" than 100 half the time)
    assert not a.add(Frame(50, {"a": 1.0}), 0.05)  # within the gap: late
    for n in REQ:
        a.add(Frame(50, {n: 2.0}), 1.0)
    assert a.latest.sample == 50 and a.resyncs == 1  # type: ignore[union-attr]


def test_required_names_follow_geometry_and_legs() -> None:
    g = Geometry.example("general-6-6")
    names = required_names(g)
    assert names[:6] == ("L1", "L2", "L3", "L4", "L5", "L6")
    enc = {f"{e}_{leg}" for leg, es in g.encoders.items() for e in es}
    assert set(names[6:]) == enc
    first = sorted(g.encoders)[0]
    assert set(required_names(g, [first])[6:]) == {f"{e}_{first}" for e in g.encoders[first]}
    p9 = Geometry.example("planar-9-leg")
    assert {"L7", "L8", "L9"} <= set(required_names(p9))


# ----------------------------------------------------------------------------- step


@dataclass
class FakeSolve:
    """Returns a fixed Solution and records the calls (prior included)."""

    solution: Solution
    calls: list[dict[str, Any]] = field(default_factory=list)

    def __call__(self, geometry: Any, measurement: Any, method: str, prior: Any = None, **kw: Any) -> Solution:
        self.calls.append({"measurement": measurement, "method": method, "prior": prior, **kw})
        return self.solution


def home_frames(g: Geometry, sample: int, pose: Pose | None = None) -> list[Frame]:
    pose = pose or Pose(g.home_position, g.home_quaternion)
    m = inverse_kinematics(g, pose)
    vals = {f"L{i + 1}": x for i, x in enumerate(m.lengths)}
    for leg, (t1, t2) in m.angles.items():
        vals[f"t1_{leg}"] = t1
        if t2 is not None:
            vals[f"t2_{leg}"] = t2
    for j, x in enumerate(m.passive):
        vals[f"L{7 + j}"] = x
    return [Frame(sample, {k: v}, timestamp=100.0 + sample) for k, v in vals.items()]


def make_state(solution: Solution, **sections: Any) -> tuple[DaemonState, FakeSolve]:
    fake = FakeSolve(solution)
    return DaemonState.from_config(cfg(**sections), solve=fake), fake


def test_no_data_then_solve_then_cache_then_stale() -> None:
    c = cfg()
    g = c.geometry.geometry
    home = Pose(g.home_position, g.home_quaternion)
    st, fake = make_state(Solution(pose=home, status=Status.UNIQUE, method="four_angles"))
    _, out = step(st, [], now=0.0)
    assert out.status == "no_data" and not out.valid and out.pose is None
    _, out = step(st, [(f, 0.010) for f in home_frames(g, 1)], now=0.0105)
    assert out.status == "unique" and out.valid and out.fresh and out.pose is home
    assert len(fake.calls) == 1 and fake.calls[0]["prior"] is None
    assert out.newest_rx == 101.0
    # the same set again within max age: published from the cache, not solved again
    _, out = step(st, [], now=0.0115)
    assert out.valid and not out.fresh and len(fake.calls) == 1
    # older than max age (1.5 periods = 3 ms): stale, not valid
    _, out = step(st, [], now=0.010 + 0.0031)
    assert out.status == "stale" and not out.valid and out.pose is None
    assert st.diag.stale_ticks == 1 and st.diag.no_data_ticks == 1
    # a new set: solved with the previous valid pose as prior
    _, out = step(st, [(f, 0.020) for f in home_frames(g, 2)], now=0.0201)
    assert out.valid and fake.calls[-1]["prior"] is home


def test_a_pose_that_aged_past_max_age_before_its_send_goes_out_stale() -> None:
    """expire(): the age is checked again when the tick is about to send (a slow solve, a starved process)."""
    c = cfg()
    g = c.geometry.geometry
    home = Pose(g.home_position, g.home_quaternion)
    st, _ = make_state(Solution(pose=home, status=Status.UNIQUE, method="four_angles"))
    encoded: list[bool] = []
    st.encode = lambda state, out: encoded.append(out.valid) or ()  # type: ignore[assignment,func-returns-value]
    _, out = step(st, [(f, 0.010) for f in home_frames(g, 1)], now=0.0105)
    assert out.valid and encoded == [True]
    # sent in time: unchanged, the same object
    assert expire(st, out, 0.010 + 0.9 * c.loop.max_age) is out
    valid0, stale0 = st.diag.valid_ticks, st.diag.stale_ticks
    late = expire(st, out, 0.010 + 1.1 * c.loop.max_age)
    assert late.status == "stale" and not late.valid and late.pose is None and late.sample == out.sample
    assert encoded == [True, False]  # its frames encoded again, as invalid
    assert st.diag.valid_ticks == valid0 - 1 and st.diag.stale_ticks == stale0 + 1 and st.diag.expired_at_send == 1
    assert st.diag.status_counts["unique"] == 0 and st.diag.status_counts["stale"] == 1
    # an invalid tick is never touched
    assert expire(st, late, 10.0) is late


def test_stale_within_two_ticks_when_frames_stop() -> None:
    c = cfg()
    g = c.geometry.geometry
    T = c.loop.period
    st, _ = make_state(Solution(pose=Pose(g.home_position, g.home_quaternion), status=Status.UNIQUE, method="x"))
    step(st, [(f, 0.0) for f in home_frames(g, 1)], now=0.0)
    statuses = [step(st, [], now=k * T + 0.6 * T)[1].status for k in (1, 2)]
    assert statuses[-1] == "stale"


@pytest.mark.parametrize("status", [Status.DEGENERATE, Status.INCONSISTENT, Status.NO_SOLUTION])
def test_non_unique_is_never_valid(status: Status) -> None:
    c = cfg()
    g = c.geometry.geometry
    home = Pose(g.home_position, g.home_quaternion)
    st, _ = make_state(Solution(pose=home, status=status, method="x", worst="t1_1"))
    _, out = step(st, [(f, 0.0) for f in home_frames(g, 1)], now=0.0)
    assert out.status == status.value and not out.valid and out.pose is None
    assert out.to_dict()["worst"] == "t1_1"


def _ambiguous(home: Pose, offset: float) -> Solution:
    near = Pose(home.position + [0.0005, 0, 0], home.quaternion)
    far = Pose(home.position + [offset, 0, 0], home.quaternion)
    return Solution(pose=far, status=Status.AMBIGUOUS, method="x", candidates=(far, near))


@pytest.mark.parametrize("policy, far, expect_valid", [("continuity", 0.05, True), ("reject", 0.05, False), ("continuity", 0.001, False)])
def test_ambiguity_policy(policy: str, far: float, expect_valid: bool) -> None:
    c = cfg(solver={"ambiguity": policy})
    g = c.geometry.geometry
    home = Pose(g.home_position, g.home_quaternion)
    fake = FakeSolve(Solution(pose=home, status=Status.UNIQUE, method="x"))
    st = DaemonState.from_config(c, solve=fake)
    _, out = step(st, [(f, 0.0) for f in home_frames(g, 1)], now=0.0)
    assert out.valid
    fake.solution = _ambiguous(home, far)
    _, out = step(st, [(f, 0.002) for f in home_frames(g, 2)], now=0.002)
    assert out.status == "ambiguous"
    assert out.valid is expect_valid and out.continuity is expect_valid
    if expect_valid:
        assert out.pose is not None and out.pose.distance(home)[0] == pytest.approx(0.0005)
    else:
        assert out.pose is None


def test_ambiguous_without_a_recent_previous_pose_is_invalid() -> None:
    c = cfg()
    g = c.geometry.geometry
    home = Pose(g.home_position, g.home_quaternion)
    st, fake = make_state(Solution(pose=home, status=Status.UNIQUE, method="x"))
    step(st, [(f, 0.0) for f in home_frames(g, 1)], now=0.0)
    fake.solution = _ambiguous(home, 0.05)
    _, out = step(st, [(f, 1.0) for f in home_frames(g, 2)], now=1.0)  # previous valid pose is 1 s old
    assert out.status == "ambiguous" and not out.valid


def test_bad_measurement_and_solver_exception_are_counted_not_raised() -> None:
    c = cfg()
    g = c.geometry.geometry
    st, fake = make_state(Solution(pose=None, status=Status.NO_SOLUTION, method="x"))
    frames = home_frames(g, 1)
    bad = [dataclasses.replace(f, values={k: -1.0 for k in f.values}) if "L1" in f.values else f for f in frames]
    _, out = step(st, [(f, 0.0) for f in bad], now=0.0)
    assert out.status == "no_solution" and not out.valid and st.diag.measurement_errors == 1

    def boom(*a: Any, **k: Any) -> Solution:
        raise RuntimeError("solver bug")

    st.solve = boom
    _, out = step(st, [(f, 0.002) for f in home_frames(g, 2)], now=0.002)
    assert out.status == "no_solution" and st.diag.solver_errors == 1


def test_measurement_built_from_names(tmp_path: Path) -> None:
    c = cfg()
    g = c.geometry.geometry
    st, fake = make_state(Solution(pose=None, status=Status.NO_SOLUTION, method="x"))
    step(st, [(f, 0.0) for f in home_frames(g, 3)], now=0.0)
    m = fake.calls[0]["measurement"]
    ref = inverse_kinematics(g, Pose(g.home_position, g.home_quaternion))
    assert m.lengths == pytest.approx(ref.lengths)
    assert set(m.angles) == set(g.encoders)
    for leg in m.angles:
        assert m.angles[leg][0] == pytest.approx(ref.angles[leg][0])


# ----------------------------------------------------------------------------- continuity with the real solver


def _fig3_pose(g: Geometry, angle: float, dx: float = 0.0) -> Pose:
    """A pose of the paper's Fig. 3 machine: four_angles gives it and its mirror twin."""
    from hexapose.solvers.rotation import axis_angle_matrix

    p = g.home_position + np.array([dx, -0.2, 0.0])
    B1, B2 = p + g.B[0], p + g.B[1]
    Rm = axis_angle_matrix(B2 - B1, angle)
    return Pose.from_matrix(Rm @ (p - B1) + B1, Rm)


def test_continuity_tracks_through_real_ambiguous_solves() -> None:
    """Fig. 3 machine, the real solver: every solve is ambiguous (the pose and its mirror twin);
    with a recent valid pose the daemon publishes the candidate next to it, flagged, and
    keeps tracking from tick to tick; without one nothing is valid."""
    c = cfg(geometry={"example": "fig3-exception"}, solver={"ambiguity": "continuity"})
    g = c.geometry.geometry
    T = c.loop.period
    st = DaemonState.from_config(c)  # the real solve()
    poses = [_fig3_pose(g, 0.12, dx=k * 2e-4) for k in range(4)]  # 0.2 mm per tick
    _, out = step(st, [(f, 0.0) for f in home_frames(g, 1, poses[0])], now=0.0)
    assert out.status == "ambiguous" and not out.valid and out.pose is None
    assert out.solution is not None and len(out.solution.candidates) == 2
    # the daemon's memory of the previous tick's valid pose (as if it had been tracking)
    st.last_valid_pose, st.last_valid_time = _fig3_pose(g, 0.12, dx=-2e-4), 0.0
    for k, truth in enumerate(poses[1:], start=1):
        _, out = step(st, [(f, k * T) for f in home_frames(g, 1 + k, truth)], now=k * T)
        assert out.status == "ambiguous" and out.valid and out.continuity, k
        dp, ang = out.pose.distance(truth)  # type: ignore[union-attr]
        assert dp < 1e-9 and ang < 1e-9, k
        assert st.last_valid_pose is out.pose  # the next tick continues from this one
    # a previous pose on the twin's branch: continuity follows that branch (why it is flagged)
    twin = next(cd for cd in out.solution.candidates if cd.distance(poses[-1])[0] > 1e-3)  # type: ignore[union-attr]
    st.last_valid_pose, st.last_valid_time = twin, 4 * T
    _, out = step(st, [(f, 5 * T) for f in home_frames(g, 6, poses[-1])], now=5 * T)
    assert out.valid and out.continuity and out.pose.distance(twin)[0] < 1e-9  # type: ignore[union-attr]


# ----------------------------------------------------------------------------- staleness from the receive time (D1)


def _stamped(g: Geometry, sample: int, rx: float) -> list[Frame]:
    return [dataclasses.replace(f, timestamp=rx) for f in home_frames(g, sample)]


def test_a_set_received_long_before_the_tick_is_stale_however_recently_it_was_read() -> None:
    """The daemon stopped (SIGSTOP) for 1.5 s while frames kept arriving: the loop reads a set
    just before the tick, but its frames were received 1.5 s earlier (bus timestamps on the
    wall clock, here 1000 s ahead of the loop's clock)."""
    c = cfg()
    g = c.geometry.geometry
    st, fake = make_state(Solution(pose=Pose(g.home_position, g.home_quaternion), status=Status.UNIQUE, method="x"))
    st.rx_offset = 1000.0
    now = 50.0
    _, out = step(st, [(f, now - 0.0001) for f in _stamped(g, 1, 1000.0 + now - 1.5)], now=now)
    assert out.status == "stale" and not out.valid and out.pose is None and not out.fresh
    assert out.age == pytest.approx(1.5) and out.received == pytest.approx(now - 1.5)
    assert fake.calls == []  # not even solved
    # the next set, received 0.5 ms before the tick: fresh and valid
    _, out = step(st, [(f, now + 0.0019) for f in _stamped(g, 2, 1000.0 + now + 0.0015)], now=now + 0.002)
    assert out.valid and out.fresh and out.age == pytest.approx(0.0005)


def test_a_solved_set_goes_stale_when_reread_and_its_age_never_undercuts_the_read_time() -> None:
    c = cfg()
    g = c.geometry.geometry
    st, fake = make_state(Solution(pose=Pose(g.home_position, g.home_quaternion), status=Status.UNIQUE, method="x"))
    st.rx_offset = 0.0
    _, out = step(st, [(f, 10.0) for f in _stamped(g, 1, 9.9995)], now=10.0001)
    assert out.valid and out.fresh and len(fake.calls) == 1
    # the loop froze 1 s after solving: the cached set is not published again
    _, out = step(st, [], now=11.0)
    assert out.status == "stale" and not out.valid and out.age == pytest.approx(1.0005)
    # a bus timestamp ahead of the read time (offset error, clock granularity) counts the read time
    _, out = step(st, [(f, 12.0) for f in _stamped(g, 2, 12.004)], now=12.001)
    assert out.valid and out.received == 12.0 and out.age == pytest.approx(0.001)


@pytest.mark.parametrize("rx", [0.0, float("nan"), 1e12])
def test_timestamps_on_another_clock_fall_back_to_the_read_time_and_are_counted(rx: float) -> None:
    c = cfg()
    g = c.geometry.geometry
    st, _ = make_state(Solution(pose=Pose(g.home_position, g.home_quaternion), status=Status.UNIQUE, method="x"))
    st.rx_offset = 1.7e9  # wall clock minus monotonic
    _, out = step(st, [(f, 20.0) for f in _stamped(g, 1, rx)], now=20.001)
    assert out.valid and out.received == 20.0
    assert st.untrusted_timestamps == 1


def test_measurement_fast_is_the_measurement() -> None:
    """Measurement._fast (the loop's constructor): the same object as Measurement(...) for the
    daemon's decoded sets, the same result or the same error for anything else."""
    from hexapose.solvers.errors import MeasurementError
    from hexapose.solvers.measurement import Measurement

    good = ((1.0, 1.1, 1.2, 1.3, 1.4, 1.5), {1: (0.1, 0.2), 4: (0.3, None)}, (0.9,))
    for args in [good, (good[0], {}, ()), ((1, 1.1, 1.2, 1.3, 1.4, 1.5), {1: (0.1, 0.2)}, ()), (good[0], {4: (0.3, None), 1: (0.1, 0.2)}, ()),
                 (good[0], {1: (0.1, 0.2)}, (1,))]:
        fast, full = Measurement._fast(*args), Measurement(*args)  # type: ignore[arg-type]
        assert fast == full and list(fast.angles) == list(full.angles)
        assert all(type(x) is float for x in (*fast.lengths, *fast.passive))
    for bad in [((1.0, 1.1, -1.2, 1.3, 1.4, 1.5), {}, ()), ((1.0, 1.1, math.nan, 1.3, 1.4, 1.5), {}, ()), ((1.0,) * 5, {}, ()),
                (good[0], {1: (math.inf, None)}, ()), (good[0], {7: (0.1, None)}, ()), (good[0], {}, (0.0,))]:
        with pytest.raises(MeasurementError) as e_full:
            Measurement(*bad)  # type: ignore[arg-type]
        with pytest.raises(MeasurementError) as e_fast:
            Measurement._fast(*bad)  # type: ignore[arg-type]
        assert str(e_fast.value) == str(e_full.value)
