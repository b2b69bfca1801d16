"""Shared fixtures: the shipped example geometries and random workspace poses."""

from __future__ import annotations

import numpy as np
import pytest

from hexapose.solvers import Geometry, Pose
from hexapose.solvers.rotation import rpy_to_matrix


@pytest.fixture(scope="session")
def general() -> Geometry:
    return Geometry.example("general-6-6")


@pytest.fixture(scope="session")
def fig3() -> Geometry:
    return Geometry.example("fig3-exception")


@pytest.fixture(scope="session")
def planar9() -> Geometry:
    return Geometry.example("planar-9-leg")


def random_poses(geometry: Geometry, n: int, seed: int = 0) -> list[Pose]:
    """n poses uniform in the geometry's workspace box around its home pose."""
    rng = np.random.default_rng(seed)
    ws = geometry.workspace
    out = []
    for _ in range(n):
        dp = rng.uniform(-1, 1, 3) * np.array(ws.position)
        r, p, y = rng.uniform(-1, 1, 3) * np.array(ws.orientation)
        R = rpy_to_matrix(r, p, y)
        out.append(Pose.from_matrix(geometry.home_position + dp, R))
    return out


@pytest.fixture
def vcan_channel() -> str:
    """Name of a SocketCAN vcan interface that is up: vcan0 (``HEXAPOSE_VCAN_CHANNEL`` overrides).

    The vcan tests run through ``tests/harness/run_vcan.py`` (host vcan0, else
    inside User-Mode Linux); run directly on a host without vcan they skip.
    """
    import os
    from pathlib import Path

    name = os.environ.get("HEXAPOSE_VCAN_CHANNEL", "vcan0")
    sysfs = Path("/sys/class/net") / name
    if not sysfs.exists():
        pytest.skip(f"{name} does not exist here: run the vcan tests with tests/harness/run_vcan.py")
    try:
        up = int((sysfs / "flags").read_text().strip(), 16) & 0x1
    except (OSError, ValueError):
        up = 0
    if not up:
        pytest.skip(f"{name} is not up")
    return name


@pytest.fixture
def vbus():  # type: ignore[no-untyped-def]
    """A pair of python-can virtual buses on a fresh channel: (tx, rx)."""
    import uuid

    import can

    ch = f"hexapose-{uuid.uuid4().hex}"
    tx = can.Bus(interface="virtual", channel=ch)
    rx = can.Bus(interface="virtual", channel=ch)
    yield tx, rx
    tx.shutdown()
    rx.shutdown()
