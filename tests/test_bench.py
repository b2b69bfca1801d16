"""`hexapose bench` as a CI smoke test: tiny sizes, nothing asserted about time."""

from __future__ import annotations

import json

import pytest

from hexapose.daemon.cli import bench as cli_bench
from hexapose.daemon.cli import main


def test_bench_all_quick_runs_every_built_suite(tmp_path, capsys) -> None:  # type: ignore[no-untyped-def]
    out = tmp_path / "bench.json"
    assert main(["bench", "all", "--quick", "--json", str(out)]) == 0
    data = json.loads(out.read_text())
    built = cli_bench.available_suites()
    assert built, "no bench suite is built at all"
    assert sorted(data["suites"]) == sorted(built)
    assert sorted(data["unavailable"]) == sorted(set(cli_bench.SUITES) - set(built))
    assert data["quick"] is True
    for key in ("cpu", "cores", "python", "numpy", "hexapose"):
        assert key in data["machine"]
    for suite, figures in data["suites"].items():
        assert figures, suite
        for f in figures:
            assert isinstance(f["name"], str) and isinstance(f["unit"], str)
            assert isinstance(f["median"], (int, float)) and isinstance(f["p99"], (int, float))
            if "baseline" in f:  # a closed form names its Newton baseline, measured in the same run
                assert any(g["name"] == f["baseline"] for g in figures), (suite, f)
    table = capsys.readouterr().out
    for suite in built:
        assert f"| {suite} |" in table


def _result(figures: dict[str, list[dict]], when: str) -> dict:
    return {"machine": {"cpu": "test cpu", "time": when, "hexapose": "0"}, "quick": False, "suites": figures}


def test_bench_compare_prints_ratios(tmp_path, capsys) -> None:  # type: ignore[no-untyped-def]
    a = _result({"solvers": [{"name": "solve", "unit": "us", "median": 40.0, "p99": 80.0}, {"name": "gone", "unit": "us", "median": 1.0, "p99": 1.0}]}, "A-time")
    b = _result({"solvers": [{"name": "solve", "unit": "us", "median": 30.0, "p99": 100.0}, {"name": "new", "unit": "us", "median": 2.0, "p99": 2.0}]}, "B-time")
    pa, pb = tmp_path / "a.json", tmp_path / "b.json"
    pa.write_text(json.dumps(a))
    pb.write_text(json.dumps(b))
    assert main(["bench", "--compare", str(pa), str(pb)]) == 0
    out = capsys.readouterr().out
    assert "A-time" in out and "B-time" in out
    row = next(line for line in out.splitlines() if line.startswith("| solvers | solve |"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert float(cells[5]) == pytest.approx(30.0 / 40.0, abs=1e-3)
    assert float(cells[6]) == pytest.approx(100.0 / 80.0, abs=1e-3)
    assert "A only: solvers / gone" in out and "B only: solvers / new" in out


def test_bench_compare_rejects_non_results(tmp_path, capsys) -> None:  # type: ignore[no-untyped-def]
    bad = tmp_path / "bad.json"
    bad.write_text('{"x": 1}')
    assert main(["bench", "--compare", str(bad), str(bad)]) == 1
    assert "not a bench result" in capsys.readouterr().err


def test_bench_report_has_baseline_ratio(tmp_path, capsys) -> None:  # type: ignore[no-untyped-def]
    figs = [
        {"name": "newton", "unit": "us", "median": 300.0, "p99": 400.0},
        {"name": "four_angles refined", "unit": "us", "median": 60.0, "p99": 90.0, "baseline": "newton"},
        {"name": "batch", "unit": "poses/s", "median": 2e6, "p99": 2e6, "baseline": "batch newton"},
        {"name": "batch newton", "unit": "poses/s", "median": 5e5, "p99": 5e5},
    ]
    p = tmp_path / "r.json"
    p.write_text(json.dumps(_result({"solvers": figs}, "T")))
    assert main(["bench", "--report", str(p), "--loaded"]) == 0
    out = capsys.readouterr().out
    assert "a busy machine" in out
    row = next(line for line in out.splitlines() if "| four_angles refined |" in line)
    assert "5.00 (vs newton)" in row  # 300 / 60: time, lower is better
    row = next(line for line in out.splitlines() if "| batch |" in line)
    assert "4.00 (vs batch newton)" in row  # 2e6 / 5e5: throughput, higher is better


def test_bench_unknown_suite_is_an_error(capsys) -> None:  # type: ignore[no-untyped-def]
    assert main(["bench", "nosuch"]) == 1
    assert "unknown bench suite" in capsys.readouterr().err


def test_bench_report_says_busy_and_load_from_the_results(tmp_path, capsys) -> None:  # type: ignore[no-untyped-def]
    res = _result({"solvers": [{"name": "x", "unit": "us", "median": 1.0, "p99": 2.0}]}, "T")
    p = tmp_path / "r.json"
    p.write_text(json.dumps(res))
    assert main(["bench", "--report", str(p)]) == 0
    assert "busy machine" not in capsys.readouterr().out
    res["loaded"] = True  # what `hexapose bench --loaded --json FILE` keeps
    res["machine"].update(load_average=[2.5, 1.0, 0.5], load_average_end=[4.0, 2.0, 1.0])
    p.write_text(json.dumps(res))
    assert main(["bench", "--report", str(p)]) == 0
    out = capsys.readouterr().out
    assert "a busy machine" in out
    assert "at the start: 2.5, 1, 0.5; at the end: 4, 2, 1" in out


def test_calibrate_bench_peak_rss_is_the_childs_own_not_its_parents() -> None:
    """A child started from a large process reports its own peak (VmHWM), not the parent's
    size at the fork (which ru_maxrss keeps across exec: inside `bench all` that was the other
    suites' memory, 570 MB against the calibration's ~100 MB)."""
    import subprocess
    import sys

    import numpy as np

    from hexapose.daemon.bench.calibrate import peak_rss_mb

    big = np.ones(256 * 2**20 // 8)  # 256 MB, touched
    assert peak_rss_mb() >= 256
    code = "from hexapose.daemon.bench.calibrate import peak_rss_mb; print(peak_rss_mb())"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    child = float(r.stdout.strip())
    del big
    assert 1 < child < 200, child  # an interpreter with numpy imported: tens of MB


def test_work_floor_misses_every_slot_when_the_work_does_not_fit() -> None:
    """bench daemon's work floor burns thread CPU per period: more than the slot holds is a
    miss every time (on any machine, however loaded: the burn is CPU time, not wall time)."""
    from hexapose.daemon.bench.daemon import work_floor

    rate = 200.0
    r = work_floor(rate, 0.1, 1.2 / rate, 0.1)
    assert r == {"n": 20, "missed": 20}
    r = work_floor(rate, 0.1, 0.0, 0.1)
    assert r["n"] == 20 and 0 <= r["missed"] < 20
