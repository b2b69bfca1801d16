"""Reading back the recorded solves: the pattern fast path equals json.loads on every record
(logs in the JSON encoding of hexapose <= 0.1); the compact Ticks blocks give the same solves."""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hexapose.replay import format as fmt
from hexapose.replay import recorded as R
from hexapose.replay.logread import Log
from hexapose.replay.recorder import Recorder
from hexapose.replay.resolve import SetTable, _find_sets
from hexapose.replay.synth import make_log


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, object, list]:
    return make_log(tmp_path_factory.mktemp("log"), seconds=0.5, rate=500, seed=5, encoding="json")


def _reference(log: Log) -> list[tuple[int, dict]]:
    """What the recorded solves are by definition: json.loads of every fresh record, in log-time order."""
    out = []
    for t, rec in log.json_messages(fmt.TOPIC_SOLUTION):
        if rec.get("fresh", True) and rec.get("solution") is not None:
            out.append((t, rec))
    return out


def _check(rs: R.RecordedSolves, ref: list[tuple[int, dict]]) -> None:
    assert len(rs) == len(ref)
    assert rs.t_ns.tolist() == [t for t, _ in ref]
    for k, (_, rec) in enumerate(ref):
        sol = rec["solution"]
        assert bool(rs.has_sample[k]) == (rec.get("sample") is not None)
        if rec.get("sample") is not None:
            assert rs.sample[k] == rec["sample"]
        assert rs.status[k] == sol["status"] and rs.method[k] == sol.get("method")
        pose = sol.get("pose")
        assert bool(rs.has_pose[k]) == (pose is not None)
        if pose is not None:
            want = [math.nan if v is None else v for v in [*pose["position"], *pose["quaternion"]]]
            got = [*rs.position[k], *rs.quaternion[k]]
            assert np.array_equal(np.array(got), np.array(want, float), equal_nan=True)  # bit-identical to json's floats


def test_pattern_path_equals_json(synthetic) -> None:
    path, stand, _ = synthetic
    with Log(path) as log:
        rs = R.recorded_solves(log)
        ref = _reference(log)
    assert len(rs) == stand.solved
    _check(rs, ref)


def test_json_path_gives_the_same(synthetic, monkeypatch: pytest.MonkeyPatch) -> None:
    path, _, _ = synthetic
    with Log(path) as log:
        fast = R.recorded_solves(log)
        monkeypatch.setattr(R, "_RECORD_RE", re.compile(rb"(?!)"))  # no record has the daemon's shape
        slow = R.recorded_solves(log)
    for k in ("t_ns", "sample", "has_sample", "has_pose"):
        assert np.array_equal(getattr(fast, k), getattr(slow, k)), k
    assert np.array_equal(fast.position, slow.position) and np.array_equal(fast.quaternion, slow.quaternion)
    assert fast.status == slow.status and fast.method == slow.method


def test_records_of_other_shapes(tmp_path: Path) -> None:
    """Daemon-shaped records mixed with reordered keys, a null pose, NaN in a pose, a cached re-publish and no data."""
    rec = Recorder(tmp_path, fsync=False, encoding="json").start()
    pose = {"position": [0.1, -0.2, 0.7000000000000001], "quaternion": [1.0, 0.0, 1e-17, -0.0]}

    def daemon(tick: int, sample: int | None, fresh: bool, solution: dict | None) -> dict:
        r = {"tick": tick, "sample": sample, "status": "unique", "status_code": 0, "valid": True, "continuity": False, "fresh": fresh,
             "pose": pose, "solve_time_s": 1e-5, "latency_s": None, "age_s": 0.0}
        if solution is not None:
            r["solution"] = solution
        return r

    t0 = 1_700_000_000_000_000_000
    records = [
        daemon(1, 0, True, {"status": "unique", "method": "four_angles", "pose": pose, "candidates": [pose], "residuals": {"L1": 1e-7}}),
        daemon(2, 1, True, {"status": "no_solution", "method": None, "pose": None, "candidates": []}),
        daemon(3, 1, False, {"status": "unique", "method": "four_angles", "pose": pose}),  # not fresh: left out
        daemon(4, None, False, None),  # no data
        {"solution": {"pose": {"quaternion": [1.0, 0.0, 0.0, 0.0], "position": [0.0, 0.0, 0.5]}, "method": "auto", "status": "ambiguous"}, "sample": 7, "tick": 5},
        daemon(6, 8, True, {"status": "unique", "method": "six_angles", "pose": {"position": [float("nan"), 0.0, 0.5], "quaternion": [1.0, 0.0, 0.0, 0.0]}}),
        daemon(7, 9, True, {"status": "degenerate", "method": "six_angles", "pose": pose}),
    ]
    for k, r in enumerate(records):
        rec.solution(t0 + k * 2_000_000, r)
    rec.close()
    with Log(rec.files[0]) as log:
        rs = R.recorded_solves(log)
        ref = _reference(log)
    assert [r["tick"] for _, r in ref] == [1, 2, 5, 6, 7]
    _check(rs, ref)
    assert np.isnan(rs.position[3, 0]) and rs.has_pose[3]


def test_find_sets_equals_the_dict_lookup() -> None:
    rng = np.random.default_rng(1)
    n = 500
    ns = np.sort(rng.choice(10**6, n, replace=False)).astype(np.int64) * 10 + 1_700_000_000_000_000_000
    sets = SetTable(np.arange(n) % 256, ns, {})
    k = rng.integers(0, n, 300)
    t = ns[k] + rng.integers(-4, 5, 300)  # within +-3 ns: found; 4: not
    sample = (k % 256).astype(np.int64)
    sample[::17] += 1  # wrong counter: not found
    has = np.ones(300, bool)
    has[::23] = False
    got = _find_sets(sets, sample, has, t)
    by_key = {key: i for i, key in enumerate(zip(sets.sample.tolist(), sets.newest_ns.tolist()))}
    want = []
    for s, h, tt in zip(sample.tolist(), has.tolist(), t.tolist()):
        i = -1
        if h:
            for dt in (0, -1, 1, -2, 2, -3, 3):
                if (s, tt + dt) in by_key:
                    i = by_key[(s, tt + dt)]
                    break
        want.append(i)
    assert got.tolist() == want and 0 < sum(i >= 0 for i in want) < 300


def _home_values(g: Any) -> dict[str, float]:
    """Every sensor reading of geometry `g` at its home pose (no noise), by measurement name."""
    from hexapose.solvers.ik import inverse_kinematics_batch

    r = inverse_kinematics_batch(g, g.home_position[None, :], np.array([[1.0, 0.0, 0.0, 0.0]]))
    values = {f"L{i + 1}": float(r["lengths"][0, i]) for i in range(6)}
    for leg in sorted(g.encoders):
        for e in g.encoders[leg]:
            values[f"{e}_{leg}"] = float(r[e][0, leg - 1])
    return values


def test_the_daemons_record_takes_the_pattern_path(tmp_path: Path) -> None:
    """A record built by the daemon's own Daemon.solution_record, written by the Recorder, is cut out by the pattern."""
    from types import SimpleNamespace

    from hexapose.daemon.loop import TickOutput
    from hexapose.daemon.run import Daemon
    from hexapose.solvers import Geometry, solve
    from hexapose.replay.resolve import measurement_of, required_names

    g = Geometry.example("general-6-6")
    values = _home_values(g)
    assert set(required_names(g, ())) <= set(values)
    sol = solve(g, measurement_of(g, (), values), "auto")
    out = TickOutput(now=1.0, status=sol.status.value, valid=sol.valid, continuity=False, pose=sol.pose, solution=sol, sample=3,
                     fresh=True, newest_rx=0.9999, age=1e-4, solve_time=2e-5)
    fake = SimpleNamespace(state=SimpleNamespace(diag=SimpleNamespace(ticks=42)))
    record = Daemon.solution_record(fake, out, 1.0001)  # type: ignore[arg-type]
    rec = Recorder(tmp_path, fsync=False, encoding="json").start()
    rec.solution(1_700_000_000_000_000_000, record)
    rec.close()
    with Log(rec.files[0]) as log:
        c = log.scan.chunks[-1]
        idx = c.index[log.channel_id(fmt.TOPIC_SOLUTION)]
        data = log.scan.chunk_data(c)
        off = int(idx[0, 1])
        length = int.from_bytes(data[off + 1 : off + 9], "little")
        assert R._RECORD_RE.match(data, off + 31, off + 9 + length) is not None
        rs = R.recorded_solves(log)
        _check(rs, _reference(log))
    assert rs.sample.tolist() == [3] and rs.status == [sol.status.value]


def test_compact_ticks_give_the_same_solves(tmp_path: Path) -> None:
    """The same synthetic run in both encodings: the compact log's solves have the same times,
    samples, statuses and methods; their poses, where a FrameTransform was written (20 Hz),
    are bit-identical; the set times equal the JSON log's sample-set times."""
    a, _, _ = make_log(tmp_path / "j", seconds=0.5, rate=500, seed=5, encoding="json")
    b, _, _ = make_log(tmp_path / "c", seconds=0.5, rate=500, seed=5)
    with Log(a) as la, Log(b) as lb:
        ref, got = R.recorded_solves(la), R.recorded_solves(lb)
        set_times = np.sort(la.scan.times(la.channel_id(fmt.TOPIC_SAMPLE_SET)))
    assert got.t_ns.tolist() == ref.t_ns.tolist() and got.sample.tolist() == ref.sample.tolist()
    assert got.status == ref.status and got.method == ref.method
    assert got.set_ns is not None and np.array_equal(got.set_ns, set_times)
    k = np.flatnonzero(got.has_pose)
    assert 9 <= len(k) <= 11
    assert np.array_equal(got.position[k], ref.position[k]) and np.array_equal(got.quaternion[k], ref.quaternion[k])


def test_compact_ticks_take_the_gather_path_and_equal_the_block_decoder(tmp_path: Path) -> None:
    """Every Ticks block the recorder writes passes the shape check (so the columns are gathered
    for all blocks at once), and the gathered columns equal decode_ticks_block's, block by block."""
    from hexapose.replay.logread import message_bodies

    path, _, _ = make_log(tmp_path, seconds=0.6, rate=500, seed=6, chunk_seconds=0.05)
    with Log(path) as log:
        cid = log.channel_id(fmt.TOPIC_SOLUTION)
        bodies = [bytes(b) for c in log.scan.chunks if cid in c.index for _, b in message_bodies(log.scan.chunk_data(c), c.index[cid])]
    shapes = [R._tick_shape(b) for b in bodies]
    assert len(bodies) > 3 and None not in shapes and {s[1] for s in shapes if s} == {2}  # compact-2
    counts = [s[0] for s in shapes if s]
    one = [fmt.decode_ticks_block(b) for b in bodies]
    assert counts == [len(c["t_ns"]) for c in one]
    starts = np.cumsum([0] + [len(b) for b in bodies[:-1]])
    got = fmt.decode_seq_blocks(b"".join(bodies), starts, np.array(counts), fmt.TICK_COLUMNS)
    for k, _ in fmt.TICK_COLUMNS:
        want = np.concatenate([c[k] for c in one])
        assert got[k].dtype == want.dtype and np.array_equal(got[k], want), k
    for n in range(len(bodies[0])):  # every cut: refused exactly when the decoder raises
        try:
            fmt.decode_ticks_block(bodies[0][:n])
            decodes = True
        except ValueError:
            decodes = False
        assert (R._tick_shape(bodies[0][:n]) is not None) == decodes, n


def test_recorders_frame_transforms_take_the_pattern(tmp_path: Path) -> None:
    """The FrameTransform pattern reads the seven numbers json.loads reads (signs of zero and
    subnormals included) and leaves a non-finite one to json.loads."""
    import json

    rng = np.random.default_rng(1)
    for i in range(3000):
        v = rng.normal(size=7) * 10.0 ** rng.integers(-30, 30, 7)
        if i % 5 == 0:
            v[rng.integers(7)] = rng.choice([0.0, -0.0, 1.0, 1e16, 5e-324, 123456789.0])
        b = fmt.encode_tf(1_700_000_000_123_456_789 + i, v[:3], v[3:])
        m = R._TF_RE.fullmatch(b)
        assert m is not None, b
        r = json.loads(b)
        want = [r["translation"][k] for k in "xyz"] + [r["rotation"][k] for k in "xyzw"]
        got = [float(x) for x in m.groups()]
        assert got == want and np.array_equal(np.signbit(got), np.signbit(want)), b
    assert R._TF_RE.fullmatch(fmt.encode_tf(1, [math.nan, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0])) is None


def test_compact_1_ticks_blocks_are_gathered_with_their_own_columns() -> None:
    """A compact-1 Ticks block (no cost, dof, worst) is recognised as such and gathered with
    the columns decode_ticks_block gives it (cost NaN, dof and worst NO_CODE), alone or mixed
    with compact-2 blocks; a compact-2 block cut inside its tail is refused, as the decoder does."""
    recs = [
        {"tick": k, "sample": k, "status": "unique", "valid": True, "fresh": True, "solve_time_s": 1e-4, "latency_s": 5e-4, "age_s": 1e-3,
         "solution": {"status": "unique", "method": "four_angles", "cost": 1.5 + k, "residuals": dict.fromkeys(["L1", "L2", "L3", "L4", "L5", "L6", "t1_1", "t2_1"], 0.0), "worst": "L2"}}
        for k in range(5)
    ]
    rows = [fmt.tick_row(1_000_000 * (k + 1), r) for k, r in enumerate(recs)]
    old = fmt.encode_ticks_block(rows[:3], fmt.TICK_COLUMNS_1)
    new = fmt.encode_ticks_block(rows[3:])
    assert R._tick_shape(old) == (3, 1) and R._tick_shape(new) == (2, 2)
    for bodies in ([old], [old, new], [new, old]):
        starts = np.cumsum([0] + [len(b) for b in bodies[:-1]])
        shapes = np.array([R._tick_shape(b) for b in bodies])
        got = R._decode_ticks(b"".join(bodies), starts, shapes)
        one = [fmt.decode_ticks_block(b) for b in bodies]
        for k, _ in fmt.TICK_COLUMNS:
            want = np.concatenate([c[k] for c in one])
            assert got[k].dtype == want.dtype and np.array_equal(got[k], want, equal_nan=k == "cost"), k
    assert np.isnan(R._decode_ticks(old, np.array([0]), np.array([(3, 1)]))["cost"]).all()
    cut = new[: len(fmt.encode_ticks_block(rows[3:], fmt.TICK_COLUMNS_1)) + 6]  # a compact-2 block cut inside cost/dof/worst
    with pytest.raises(ValueError):
        fmt.decode_ticks_block(cut)
    assert R._tick_shape(cut) is None


def test_the_compact_tick_row_is_the_row_of_the_full_record() -> None:
    """Daemon.tick_row (what a compact log is fed, straight from the decision) is the Ticks row
    of solution_record with the set's receive time, packed and unpacked unchanged, and the
    transform's pose is the record's: for a solved tick, a re-published one and no_data."""
    from types import SimpleNamespace

    from hexapose.daemon.loop import TickOutput
    from hexapose.daemon.run import Daemon
    from hexapose.solvers import Geometry, solve
    from hexapose.replay.resolve import measurement_of

    g = Geometry.example("general-6-6")
    values = _home_values(g)
    sol = solve(g, measurement_of(g, (), values), "auto")
    fake = SimpleNamespace(state=SimpleNamespace(diag=SimpleNamespace(ticks=7)))
    outs = [
        TickOutput(now=1.0, status=sol.status.value, valid=sol.valid, continuity=False, pose=sol.pose, solution=sol, sample=3,
                   fresh=True, newest_rx=0.9999, age=1e-4, solve_time=2e-5),
        TickOutput(now=1.002, status=sol.status.value, valid=sol.valid, continuity=False, pose=sol.pose, solution=sol, sample=3,
                   fresh=False, newest_rx=0.9999, age=2.1e-3, solve_time=0.0),
        TickOutput(now=1.004, status="no_data", valid=False, continuity=False, pose=None, solution=None, sample=None,
                   fresh=False, newest_rx=math.nan, age=math.inf, solve_time=0.0),
    ]
    solved = 0
    for out in outs:
        t_send = out.now + 1e-4
        t_ns = int(t_send * 1e9)
        full = Daemon.solution_record(fake, out, t_send)  # type: ignore[arg-type]
        row = Daemon.tick_row(fake, out, t_ns)  # type: ignore[arg-type]
        set_ns = int(out.newest_rx * 1e9) if out.fresh else None
        want = fmt.tick_row(t_ns, full, set_ns)
        assert row == want or all(a == b or (a != a and b != b) for a, b in zip(row, want))  # NaN cost equals NaN
        want32 = (*want[:10], float(np.float32(want[10])), *want[11:])  # the cost column is float32
        assert all(a == b or (a != a and b != b) for a, b in zip(fmt.TICK_ROW.unpack(fmt.pack_tick(row)), want32))
        back = fmt.tick_record_of(fmt.pack_tick(row))
        assert (back["tick"], back["status"], back["valid"], back["fresh"]) == (7, full["status"], full["valid"], full["fresh"])
        if "solution" in full:
            solved += 1
            assert row[len(fmt.TICK_COLUMNS_1) + 1] == len(full["solution"]["residuals"]) - 6
            assert back["solution"]["method"] == full["solution"]["method"]
        assert (out.pose.to_dict() if out.valid and out.pose is not None else None) == (full["pose"] if full["valid"] else None)
    assert solved == 1
    # a cost beyond float32 is stored as inf, as the column would hold it (struct would refuse it)
    big = fmt.tick_values(1, 1, 1, 0, valid=False, continuity=False, fresh=True, solved=True, solver_status="unique", method="auto", cost=1e300)
    assert fmt.TICK_ROW.unpack(fmt.pack_tick(big))[10] == math.inf
