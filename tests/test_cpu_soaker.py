"""The soaker's arithmetic (tests/harness/e2e.py): the CPU of each process of the real kernel
path from phases of a SCHED_IDLE counter, fed with invented marks (no process, no clock)."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent / "harness"))

import e2e


def _soaker(idle_rate: float) -> e2e.Soaker:
    s = e2e.Soaker.__new__(e2e.Soaker)  # no process: only the arithmetic
    s.idle_rate = idle_rate
    return s


def test_busy_is_the_time_the_soaker_did_not_get() -> None:
    s = _soaker(1000.0)  # blocks per second with nothing else running
    assert s.busy((100.0, 0), (110.0, 10_000)) == pytest.approx(0.0)
    assert s.busy((100.0, 0), (110.0, 7_500)) == pytest.approx(2.5)
    assert s.busy((100.0, 0), (110.0, 12_000)) == 0.0  # faster than idle (noise): never negative


def test_each_process_gets_what_its_phase_adds() -> None:
    s = _soaker(1000.0)
    # feeder alone 10 s: 10 % of the CPU.  Everything 10 s: 50 % (200 ticks, 1000 sensor frames);
    # with a second candump 10 s: 60 %, over 1000 frames (1 ms per frame); without the daemon 10 s: 20 %
    phases = {"feeder": ((0.0, 0), (10.0, 9_000)),
              "all": ((100.0, 0), (110.0, 5_000)),
              "all+candump": ((120.0, 0), (130.0, 4_000)),
              "no_daemon": ((140.0, 0), (150.0, 8_000))}
    times = [120.0 + i * 0.01 for i in range(1000)]
    cpu = e2e.soaked_cpu(s, phases, times, all_ticks=200, wall=60.0, n_in=6000, n_status=1200)
    assert cpu["feeder"] == pytest.approx(0.1 * 60.0)
    assert cpu["floor"] == pytest.approx(1e-3 * 6000)
    assert cpu["status_cap"] == pytest.approx(1e-3 * 1200)
    # the daemon's phase adds 30 % of 10 s = 3 s, less the status capture's 200 frames at 1 ms: 2.8 s over 200 ticks
    assert cpu["daemon"] == pytest.approx(2.8 / 200 * 1200)


def test_missing_calibration_is_an_error() -> None:
    s = _soaker(0.0)
    with pytest.raises(AssertionError, match="calibrate"):
        s.busy((0.0, 0), (1.0, 1))


def test_calibration_takes_the_least_disturbed_interval(monkeypatch: pytest.MonkeyPatch) -> None:
    """Anything else running only slows the soaker: its idle rate is the fastest interval."""
    s = _soaker(0.0)
    marks = iter([(0.0, 0), (1.0, 1000), (1.0, 1000), (2.0, 1500), (2.0, 1500), (3.0, 2400)])
    s.mark = lambda: next(marks)  # type: ignore[method-assign]
    monkeypatch.setattr(e2e.time, "sleep", lambda _s: None)
    assert s.calibrate(3.0, parts=3) == pytest.approx(1000.0)
    assert s.busy((0.0, 0), (1.0, 500)) == pytest.approx(0.5)
