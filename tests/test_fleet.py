"""`hexapose fleet`: one Dask task per log on a local cluster (127.0.0.1), failures reported per log."""

from __future__ import annotations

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
