"""The vcan harness's decision: host, UML, or skip -- and skipping fails in CI."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

HARNESS = Path(__file__).resolve().parent / "harness" / "run_vcan.py"


def _load():
    spec = importlib.util.spec_from_file_location("run_vcan", HARNESS)
    assert spec and spec.loader
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_skip_is_a_failure_only_in_ci(monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    h = _load()
    monkeypatch.setattr(h, "host_vcan", lambda: (False, "no vcan here"))
    monkeypatch.setattr(h, "uml_available", lambda: (False, "no linux.uml"))
    monkeypatch.delenv("CI", raising=False)
    assert h.main([]) == 0
    assert "SKIPPED: no vcan here; no linux.uml" in capsys.readouterr().out
    monkeypatch.setenv("CI", "true")
    assert h.main([]) == 1
    assert "skipping them is a failure" in capsys.readouterr().out


def test_prefers_host_then_uml(monkeypatch: pytest.MonkeyPatch) -> None:
    h = _load()
    calls: list[str] = []
    monkeypatch.setattr(h, "run_host", lambda extra, timeout: calls.append("host") or 0)
    monkeypatch.setattr(h, "run_uml", lambda extra, timeout, mem: calls.append("uml") or 0)
    monkeypatch.setattr(h, "uml_available", lambda: (True, "uml"))
    monkeypatch.setattr(h, "host_vcan", lambda: (True, "vcan0 exists"))
    assert h.main([]) == 0 and calls == ["host"]
    monkeypatch.setattr(h, "host_vcan", lambda: (False, "no vcan"))
    assert h.main([]) == 0 and calls == ["host", "uml"]
    # pytest's "no tests collected" is not a pass
    monkeypatch.setattr(h, "run_uml", lambda extra, timeout, mem: 5)
    assert h.main([]) == 1


def test_guest_script_runs_the_vcan_tests_and_reports_back(tmp_path: Path) -> None:
    h = _load()
    if not h.UML_MODULES.is_dir():
        pytest.skip("no UML modules on this host")
    text = h.guest_script(tmp_path, [])
    for needle in ("mount -t proc", "mount -t sysfs", "can.ko", "can-raw.ko", "can-bcm.ko", "can-dev.ko", "vcan.ko",
                   "ip link add dev vcan0 type vcan", "ip link set up vcan0", "-m vcan", "poweroff -f", str(tmp_path / "rc")):
        assert needle in text
    assert text.index("can.ko") < text.index("can-raw.ko") < text.index("vcan.ko")
    assert "mount -t tmpfs" not in text  # hostfs root is the host's real filesystem
