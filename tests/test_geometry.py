"""Geometry loading/validation and inverse kinematics conventions."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from conftest import random_poses
from hexapose.solvers import Geometry, GeometryError, Measurement, MeasurementError, Pose, example_names, inverse_kinematics, inverse_kinematics_batch, leg_direction


def test_examples_ship_and_load() -> None:
    assert {"general-6-6", "planar-9-leg", "fig3-exception"} <= set(example_names())
    for name in example_names():
        g = Geometry.example(name)
        assert len(g.legs) == 6
        assert np.allclose(np.einsum("ij,ij->i", g.U, g.V), 0, atol=1e-9)
        assert np.allclose(np.cross(g.U, g.V), g.W)
    assert len(Geometry.example("planar-9-leg").passive_legs) == 3


def _write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "g.toml"
    p.write_text(text)
    return p


LEG = """
[[leg]]
base = [{x}, 0.1, 0.0]
platform = [0.3, {x}, 0.0]
u = [1.0, 0.0, 0.0]
v = [0.0, 1.0, 0.0]
"""


def _six(**override: str) -> str:
    return 'name = "t"\n' + "".join(LEG.format(x=0.1 * i) for i in range(6))


@pytest.mark.parametrize(
    "text, key, words",
    [
        ('name = "t"\n' + "".join(LEG.format(x=0.1 * i) for i in range(5)), "leg", "exactly six"),
        (_six().replace("u = [1.0, 0.0, 0.0]", "u = [1.0, 0.1, 0.0]", 1), "leg[1].u", "unit"),
        (_six().replace("v = [0.0, 1.0, 0.0]", "v = [0.6, 0.8, 0.0]", 1), "leg[1].v", "perpendicular"),
        (_six().replace("platform = [0.3, 0.1, 0.0]", "platform = [0.3, 0.0, 0.0]").replace("base = [0.1, 0.1, 0.0]", "base = [0.0, 0.1, 0.0]"), "leg[2].base", "coincident"),
        (_six().replace("base = [0.0, 0.1, 0.0]\n", "", 1), "leg[1].base", "missing"),
        (_six().replace('name = "t"', 'name = "t"\ncolour = "red"'), "colour", "unknown"),
        (_six() + "[sensors]\nencoder_bits = 99\n", "sensors.encoder_bits", "integer"),
    ],
)
def test_validation_names_file_and_key(tmp_path: Path, text: str, key: str, words: str) -> None:
    path = _write(tmp_path, text)
    with pytest.raises(GeometryError) as err:
        Geometry.load(path)
    msg = str(err.value)
    assert str(path) in msg and key in msg and words in msg
    assert err.value.key is not None and err.value.key.startswith(key)


def test_missing_file_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(GeometryError, match="not found"):
        Geometry.load(tmp_path / "nope.toml")


def test_roundtrip_dict(general: Geometry) -> None:
    g2 = Geometry.from_dict(general.to_dict())
    assert np.array_equal(g2.A, general.A) and np.allclose(g2.V, general.V)


def test_ik_matches_definition(general: Geometry) -> None:
    for pose in random_poses(general, 50, seed=1):
        m = inverse_kinematics(general, pose)
        for i, leg in enumerate(general.legs, start=1):
            Bi = pose.position + pose.rotation @ leg.platform
            assert math.isclose(m.lengths[i - 1], float(np.linalg.norm(Bi - leg.base)), rel_tol=0, abs_tol=1e-12)
            t1, t2 = m.angles[i]
            # B_i = a_i + rho_i n(t1, t2)
            assert np.allclose(leg.base + m.lengths[i - 1] * leg_direction(general, i, t1, t2), Bi, atol=1e-12)


def test_home_pose_has_zero_angles(general: Geometry) -> None:
    m = inverse_kinematics(general, Pose(general.home_position))
    assert max(abs(a) for pair in m.angles.values() for a in pair if a is not None) < 1e-9


def test_ik_batch_equals_single(planar9: Geometry) -> None:
    poses = random_poses(planar9, 20, seed=2)
    batch = inverse_kinematics_batch(planar9, np.array([p.position for p in poses]), np.array([p.quaternion for p in poses]))
    for k, pose in enumerate(poses):
        m = inverse_kinematics(planar9, pose)
        assert np.allclose(batch["lengths"][k], m.lengths, atol=1e-14)
        assert np.allclose(batch["passive"][k], m.passive, atol=1e-14)
        assert np.allclose(batch["t1"][k], [m.angles[i][0] for i in range(1, 7)], atol=1e-14)


def test_measurement_json_and_errors() -> None:
    m = Measurement.from_json('{"lengths": [1,1,1,1,1,1], "angles": {"1": [0.1, 0.2], "2": [0.3, null]}, "passive": []}')
    assert m.angles == {1: (0.1, 0.2), 2: (0.3, None)}
    assert Measurement.from_dict(m.to_dict()) == m
    with pytest.raises(MeasurementError, match="6 leg lengths"):
        Measurement((1.0,) * 5)
    with pytest.raises(MeasurementError, match="finite positive"):
        Measurement((1.0,) * 5 + (float("nan"),))
    with pytest.raises(MeasurementError, match="1..6"):
        Measurement((1.0,) * 6, {7: (0.0, 0.0)})
    with pytest.raises(MeasurementError, match="unknown key"):
        Measurement.from_dict({"lengths": [1] * 6, "angle": {}})
