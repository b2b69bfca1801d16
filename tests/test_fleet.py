"""`hexapose fleet`: one Dask task per log on a local cluster (127.0.0.1), failures reported per log."""

from __future__ import annotations

import functools
import json
import shutil
from pathlib import Path

import pytest

import pyarrow.parquet as pq

from hexapose.daemon import fleet
from hexapose.daemon.cli import main
from hexapose.replay import format as fmt
from hexapose.replay.logread import Log
from hexapose.replay.synth import make_log


@pytest.fixture(scope="module")
def logs(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    root = tmp_path_factory.mktemp("fleet")
    out = []
    for i, host in enumerate(("rig-a", "rig-a", "rig-b")):
        path, _d, _s = make_log(root / f"src{i}", seconds=0.6, rate=200.0, seed=i, metadata={"hostname": host}, encoding="json")  # residual levels: the JSON encoding
        dst = root / "logs" / f"{host}-{i}.mcap"
        dst.parent.mkdir(exist_ok=True)
        shutil.move(str(path), dst)
        out.append(dst)
    bad = root / "logs" / "broken.mcap"
    bad.write_bytes(b"not an mcap file at all")
    out.append(bad)
    return out


def test_summary_per_log_and_per_machine_with_a_failing_log(logs: list[Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    report = tmp_path / "summary.json"
    code = main(["fleet", "summary", str(logs[0].parent), "--workers", "2", "--json", str(report)])
    out, err = capsys.readouterr()
    assert code == 1  # one log failed ...
    assert "broken.mcap" in err and err.count("error:") == 1
    doc = json.loads(report.read_text())
    ok = [r for r in doc["logs"] if r["ok"]]
    assert len(ok) == 3  # ... and the other three were done
    for r in ok:
        with Log(r["log"]) as log:
            sols = log.json_messages(fmt.TOPIC_SOLUTION)
        assert r["ticks"] == len(sols) and r["valid"] == sum(1 for _, s in sols if s.get("valid"))
    machines = {m["machine"]: m for m in doc["machines"]}
    assert set(machines) == {"rig-a", "rig-b"}
    assert machines["rig-a"]["logs"] == 2 and machines["rig-b"]["logs"] == 1
    assert machines["rig-a"]["ticks"] == sum(r["ticks"] for r in ok if r["machine"] == "rig-a")
    assert "rig-b" in out


def test_solve_reports_no_difference_with_the_recorded_geometry(logs: list[Path], capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["fleet", "solve", *map(str, logs[:2]), "--workers", "1"]) == 0
    out = capsys.readouterr().out
    assert all(p.name in out for p in logs[:2]) and "2 of 2 logs done" in out
    with fleet.client(workers=1) as c:
        rows = fleet.run(fleet.solve_log, [str(p) for p in logs[:2]], dask_client=c)
    for r in rows:
        assert r["ok"] and r["compared"] > 0 and r["status_differs"] == 0
        assert max(r["max_abs_difference"].values()) < 1e-9


def test_export_writes_a_dataset_partitioned_by_machine_and_day(logs: list[Path], tmp_path: Path) -> None:
    out = tmp_path / "dataset"
    assert main(["fleet", "export", *map(str, logs[:3]), "--out", str(out), "--workers", "2"]) == 0
    files = sorted(out.rglob("*.parquet"))
    assert len(files) == 3
    assert {f.parent.parent.name for f in files} == {"machine=rig-a", "machine=rig-b"}
    assert all(f.parent.name.startswith("day=") for f in files)
    table = pq.read_table(out)  # the hive partitions come back as columns
    assert {"machine", "day", "t_ns", "in_L1"} <= set(table.column_names)
    assert table.num_rows == sum(pq.read_metadata(f).num_rows for f in files)
    # a second export without --force keeps the files and says so
    assert main(["fleet", "export", *map(str, logs[:1]), "--out", str(out), "--workers", "1"]) == 1


@pytest.mark.slow
def test_calibrate_per_machine_and_day_and_the_drift_between_days(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from calib_support import perturbed, random_poses, synth_log, write_geometry

    from hexapose.solvers import Geometry

    nominal = Geometry.example("general-6-6")
    nominal_file = write_geometry(nominal, tmp_path / "nominal.toml")
    rig_a = perturbed(nominal, 5)
    rig_b = perturbed(nominal, 6)
    logs = tmp_path / "logs"
    day = 86400.0
    for i, (host, truth, t0) in enumerate((("rig-a", rig_a, 1.7e9), ("rig-a", rig_a, 1.7e9 + day), ("rig-b", rig_b, 1.7e9))):
        P, Q = random_poses(nominal, 400, seed=20 + i)
        src = synth_log(tmp_path / f"src{i}", truth, nominal_file, P, Q, rate=100.0, seed=i, t0=t0, hostname=host)
        logs.mkdir(exist_ok=True)
        shutil.move(str(src), logs / f"{host}-{i}.mcap")
    out = tmp_path / "calibrated"
    report = tmp_path / "cal.json"
    assert main(["fleet", "calibrate", str(logs), "--geometry", str(nominal_file), "--out", str(out), "--json", str(report), "--workers", "2"]) == 0
    doc = json.loads(report.read_text())
    rows = [r for r in doc["logs"] if "parameters" in r]
    assert sorted((r["machine"], r["day"]) for r in rows) == [("rig-a", "2023-11-14"), ("rig-a", "2023-11-15"), ("rig-b", "2023-11-14")]
    for r in rows:  # each machine-day calibrated: held-out sets unique again
        assert r["holdout"]["calibrated"]["unique_fraction"] >= 0.95 > r["holdout"]["nominal"]["unique_fraction"]
    # the same machine on two days: no parameter drifts beyond what the report's sigmas allow
    drift_a = [d for d in doc["drift"] if d["machine"] == "rig-a"]
    assert drift_a and all(len(d["days"]) == 2 for d in drift_a)
    assert sum(d["drifting"] for d in drift_a) <= 1
    cal = Geometry.load(out / "rig-b" / "2023-11-14.toml")
    # the file written for rig-b is the geometry its report describes
    est = {q["name"]: q["estimate"] for q in next(r for r in rows if r["machine"] == "rig-b")["parameters"]}
    assert [est[f"offset_L{i}"] for i in range(1, 7)] == pytest.approx([leg.length_offset for leg in cal.legs], abs=1e-12)
    assert any(abs(leg.length_offset) > 1e-5 for leg in cal.legs)
    printed = capsys.readouterr().out
    assert ("no parameter moved" in printed) == (not any(d["drifting"] for d in doc["drift"]))


def test_drift_flags_a_parameter_that_moved_between_days() -> None:
    def day(d: str, est: float) -> dict:
        return {"ok": True, "machine": "m", "day": d, "parameters": [{"name": "offset_L1", "unit": "m", "estimate": est, "sigma": 1e-6}]}

    steady = fleet.drift([day("2026-01-01", 1e-3), day("2026-01-02", 1e-3 + 1e-6)])
    moved = fleet.drift([day("2026-01-01", 1e-3), day("2026-01-02", 1e-3 + 2e-5)])
    assert not steady[0]["drifting"] and moved[0]["drifting"]
    assert moved[0]["days"][-1]["change"] == pytest.approx(2e-5) and moved[0]["days"][-1]["z"] > 10


def test_a_second_run_on_the_same_client_computes_again(logs: list[Path], tmp_path: Path) -> None:
    # Task keys name the job, the index and the file. Without a part unique to the run, a
    # second run on a client (or a shared scheduler) that still held the first run's keys got
    # the first run's results back: seen as "instant" repeat runs in `bench fleet`.
    path = tmp_path / "rig-x.mcap"
    shutil.copyfile(logs[0], path)
    with fleet.client(workers=1) as c:
        keys: list[str] = []
        submit = c.submit

        def spy(*args: object, **kwargs: object) -> object:
            keys.append(str(kwargs["key"]))
            return submit(*args, **kwargs)

        c.submit = spy  # type: ignore[method-assign]
        first = fleet.run(fleet.summarize_log, [str(path)], dask_client=c)
        held = c.submit(fleet.summarize_log, str(path), pure=False, key=keys[0])  # the first run's key, still held
        shutil.copyfile(logs[2], path)  # another log under the same name
        second = fleet.run(fleet.summarize_log, [str(path)], dask_client=c)
        del held
    assert len(keys) == 3 and keys[0] != keys[2] and "-0-rig-x.mcap-" in keys[0]
    assert first[0]["ok"] and second[0]["ok"]
    assert (first[0]["machine"], second[0]["machine"]) == ("rig-a", "rig-b")


# --------------------------------------------------------------------------- the compact encoding

_FAULT = {"bias": {"L3": 0.003}, "bias_after_s": 0.6}  # L3 off by 3 mm in the second half: inconsistent solves naming L3


def _compact_1(directory: Path, **kw: object) -> Path:
    """A log written in the compact-1 layout (Ticks without cost, dof and worst, as hexapose wrote
    them before compact-2; the block bytes are checked against the old encoder in test_ticks_format)."""
    lines = fmt.TICKS_MSG.splitlines(True)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(fmt, "COMPACT", "compact-1")
        mp.setattr(fmt, "TICKS_MSG", "".join(lines[: len(lines) - len(fmt.TICK_COLUMNS_2)]))
        mp.setattr(fmt, "encode_ticks_block", functools.partial(fmt.encode_ticks_block, columns=fmt.TICK_COLUMNS_1))
        path, _d, _s = make_log(directory, **kw)  # type: ignore[arg-type]
    return path


@pytest.fixture(scope="module")
def encodings(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """One faulty machine's log written three ways: JSON, compact (compact-2) and compact-1."""
    root = tmp_path_factory.mktemp("encodings")
    kw = {"seconds": 1.2, "rate": 200.0, "seed": 4, "metadata": {"hostname": "rig-c"}, **_FAULT}
    out = {}
    for enc in ("json", "compact"):
        path, _d, _s = make_log(root / enc, encoding=enc, **kw)  # type: ignore[arg-type]
        out[enc] = path
    out["compact-1"] = _compact_1(root / "compact-1", **kw)
    return out


def test_summary_of_a_compact_log_names_the_worst_sensor_and_the_residual_level(encodings: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with Log(encodings["compact"]) as log:
        assert log.is_compact(fmt.TOPIC_SOLUTION)
        assert log.scan.channels[log.channel_id(fmt.TOPIC_SOLUTION)].metadata[fmt.LAYOUT_KEY] == "compact-2"  # type: ignore[index]
    report = tmp_path / "summary.json"
    assert main(["fleet", "summary", str(encodings["compact"]), "--workers", "1", "--json", str(report)]) == 0
    [r] = json.loads(report.read_text())["logs"]
    assert r["ok"] and r["machine"] == "rig-c" and r["ticks"] == 240
    assert r["worst_sensor"] == "L3" and r["worst_counts"]["L3"] == r["statuses"]["inconsistent"] >= 100
    assert r["valid"] == r["statuses"]["unique"] < r["ticks"]
    [level] = r["residual_level"]  # one window of 60 s
    assert level["t_s"] == 0.0 and level["solves"] == r["ticks"] and level["chi2_dof_median"] > 0
    assert "L3" in capsys.readouterr().out


def test_summary_is_the_same_for_both_encodings(encodings: dict[str, Path], monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(fleet, "LEVEL_WINDOW_S", 0.3)  # several windows in a 1.2 s log (in this process: no Dask here)
    j = fleet._summary(str(encodings["json"]))
    c = fleet._summary(str(encodings["compact"]))
    for key in ("ticks", "valid", "statuses", "drops", "gaps", "largest_gap_s", "worst_sensor", "worst_counts", "duration_s", "start_ns", "day", "machine"):
        assert c[key] == j[key], key
    assert j["worst_sensor"] == "L3" and j["statuses"]["inconsistent"] > 0
    assert [w["t_s"] for w in c["residual_level"]] == [w["t_s"] for w in j["residual_level"]] == pytest.approx([0.0, 0.3, 0.6, 0.9])
    assert [w["solves"] for w in c["residual_level"]] == [w["solves"] for w in j["residual_level"]]
    # the compact cost is a float32: the medians agree to its precision
    assert [w["chi2_dof_median"] for w in c["residual_level"]] == pytest.approx([w["chi2_dof_median"] for w in j["residual_level"]], rel=1e-6)
    before, after = c["residual_level"][1]["chi2_dof_median"], c["residual_level"][2]["chi2_dof_median"]
    assert after > 100 * before  # the faulty sensor shows in the level over time


def test_compact_1_logs_stay_readable_by_replay_and_fleet(encodings: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    old = encodings["compact-1"]
    with Log(old) as log:
        cid = log.channel_id(fmt.TOPIC_SOLUTION)
        assert log.scan.channels[cid].metadata[fmt.LAYOUT_KEY] == "compact-1"  # type: ignore[index]
        assert b"cost" not in log.scan.schemas[log.scan.channels[cid].schema_id].data  # type: ignore[index]
    assert main(["replay", "info", str(old)]) == 0
    assert main(["replay", "solve", str(old), "--json"]) == 0
    assert main(["replay", "export", str(old), "--csv", str(tmp_path / "t.csv"), "--parquet", str(tmp_path / "t.parquet")]) == 0
    assert pq.read_metadata(tmp_path / "t.parquet").num_rows == 240
    capsys.readouterr()
    report = tmp_path / "summary.json"
    assert main(["fleet", "summary", str(old), str(encodings["compact"]), "--workers", "1", "--json", str(report)]) == 0
    r1, r2 = json.loads(report.read_text())["logs"]
    assert r1["ok"] and r1["worst_sensor"] is None and r1["worst_counts"] == {} and r1["residual_level"] == []  # not recorded in compact-1
    for key in ("ticks", "valid", "statuses", "drops", "gaps", "duration_s"):
        assert r1[key] == r2[key], key
    assert main(["fleet", "solve", str(old), "--workers", "1"]) == 0
    assert main(["fleet", "export", str(old), "--out", str(tmp_path / "ds"), "--workers", "1"]) == 0
    assert len(list((tmp_path / "ds").rglob("*.parquet"))) == 1


def test_a_log_closes_while_a_view_of_its_map_is_still_alive(encodings: dict[str, Path]) -> None:
    # In a Dask worker, `fleet summary` failed now and then with "BufferError: cannot close
    # exported pointers exist": the worker's sampling profiler holds frames (and so their views
    # of the file's map) after their functions returned, while the job closes the log.
    with Log(encodings["compact"]) as log:
        view = log.scan.raw(0, 8)  # what such a frame holds
    assert log.scan._buf is None  # closed for the log ...
    assert bytes(view) == b"\x89MCAP0\r\n"  # ... and the map stays until its last view goes
    del view
