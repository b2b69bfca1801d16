"""passive_legs (Prop. 3): the 9x9 linear system and its rank-deficient geometries.

With rho^2 linear in x = (c_x, c_y, (R^T c)_x, (R^T c)_y, r11, r12, r21, r22, |c|^2),
row k of the matrix is phi(a_k, b_k) = (1, a, b, a (x) b) up to constants, so the
matrix is singular iff a polynomial f(a, b) = alpha + beta.a + gamma.b + a^T E b
vanishes at all nine joint pairs.  For the paper's machine (platform triangle
B1 = B2, B3 = B4, B5 = B6, passive legs meeting at P) that happens exactly when
 - A7, A8, A9 are collinear (f(., P) need not vanish identically), or
 - P is on a side line of the triangle: B1B3, B1B5 or B3B5, or
 - the base lines A1A2, A3A4, A5A6 are concurrent (or all parallel): the
   paper's two conditions on A4 ("same y as A3", "on the line from the middle
   of A1A2 to A3") are this condition for its symmetric base.
These are built below from the shipped planar-9-leg machine and must give DEGENERATE.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest

from conftest import random_poses
from hexapose.solvers import Geometry, Pose, Status, inverse_kinematics, solve
from hexapose.solvers import kernel as K
from hexapose.solvers import methods as M


def variant(g: Geometry, **edits: list[float]) -> Geometry:
    """Copy of g with base/platform points replaced: keys like a4=[x, y], p=[x, y] (all passive platform points)."""
    d = copy.deepcopy(g.to_dict())
    for key, xy in edits.items():
        if key == "p":
            for pl in d["passive_leg"]:
                pl["platform"] = [xy[0], xy[1], 0.0]
            continue
        kind, n = key[0], int(key[1:])
        table = d["leg"][n - 1] if n <= 6 else d["passive_leg"][n - 7]
        table["base" if kind == "a" else "platform"] = [xy[0], xy[1], 0.0]
    return Geometry.from_dict(d, source="variant")


def _line_intersection(p1: np.ndarray, p2: np.ndarray, q1: np.ndarray, q2: np.ndarray) -> np.ndarray:
    A = np.array([p2 - p1, -(q2 - q1)]).T
    s, _ = np.linalg.solve(A, q1 - p1)
    return p1 + s * (p2 - p1)


def exceptions(g: Geometry) -> dict[str, Geometry]:
    A = g.A[:, :2]
    Ap = g.A_passive[:, :2]
    B1, B3, B5 = g.B[0, :2], g.B[2, :2], g.B[4, :2]
    X = _line_intersection(A[0], A[1], A[4], A[5])
    out = {
        "A7 A8 A9 collinear": variant(g, a9=list(Ap[0] + 1.7 * (Ap[1] - Ap[0]))),
        "P on B1B3": variant(g, p=list(0.4 * B1 + 0.6 * B3)),
        "P on B1B5": variant(g, p=list(0.7 * B1 + 0.3 * B5)),
        "P on B3B5": variant(g, p=list(0.5 * B3 + 0.5 * B5)),
        "A1A2, A3A4, A5A6 concurrent": variant(g, a4=list(A[2] + 0.8 * (X - A[2]))),
    }
    # all three base lines parallel (A1A2 is x = const in the shipped file)
    d12 = A[1] - A[0]
    out["A1A2, A3A4, A5A6 parallel"] = variant(g, a4=list(A[2] - 0.5 * d12), a6=list(A[4] + 0.4 * d12))
    return out


def test_shipped_machine_is_regular(planar9: Geometry) -> None:
    pc = M.passive_consts(K.consts(planar9))
    assert pc.inverse is not None and pc.rank == 9 and pc.condition < 1e4


@pytest.mark.parametrize("case", ["A7 A8 A9 collinear", "P on B1B3", "P on B1B5", "P on B3B5", "A1A2, A3A4, A5A6 concurrent", "A1A2, A3A4, A5A6 parallel"])
def test_paper_exceptions_are_degenerate(planar9: Geometry, case: str) -> None:
    g = exceptions(planar9)[case]
    pc = M.passive_consts(K.consts(g))
    assert pc.rank < 9, pc.singular_values
    pose = Pose(g.home_position + [0.01, -0.02, 0.0])
    m = inverse_kinematics(g, pose).with_angles({})
    s = solve(g, m, "passive_legs")
    assert s.status is Status.DEGENERATE and s.pose is None and "rank" in s.message
    # auto does not pick a degenerate passive_legs: it falls back to the Newton baseline
    assert solve(g, m, prior=pose).method == "lengths_only"


@pytest.mark.parametrize("case", ["A7 A8 A9 collinear", "P on B1B3", "A1A2, A3A4, A5A6 concurrent"])
def test_near_exceptions_are_regular_and_exact(planar9: Geometry, case: str) -> None:
    """A small move away from each exception restores full rank and the exact pose."""
    g0 = exceptions(planar9)[case]
    d = g0.to_dict()
    d["passive_leg"][2]["base"][1] += 0.03
    d["passive_leg"][0]["platform"] = [p + 0.02 for p in d["passive_leg"][0]["platform"][:2]] + [0.0]
    d["passive_leg"][1]["platform"] = d["passive_leg"][0]["platform"]
    d["passive_leg"][2]["platform"] = d["passive_leg"][0]["platform"]
    d["leg"][3]["base"][0] += 0.03
    g = Geometry.from_dict(d)
    assert M.passive_consts(K.consts(g)).rank == 9
    for pose in random_poses(g, 50, seed=1):
        s = solve(g, inverse_kinematics(g, pose).with_angles({}), "passive_legs")
        assert s.status is Status.UNIQUE
        dp, da = s.pose.distance(pose)  # type: ignore[union-attr]
        assert dp < 1e-8 and da < 1e-8


def test_passive_round_trip_single(planar9: Geometry) -> None:
    for refine in (True, False):
        for pose in random_poses(planar9, 300, seed=4):
            s = solve(planar9, inverse_kinematics(planar9, pose).with_angles({}), refine=refine)
            assert s.method == "passive_legs" and s.status is Status.UNIQUE
            dp, da = s.pose.distance(pose)  # type: ignore[union-attr]
            assert dp <= 1e-9 and da <= 1e-9


def test_passive_bias_named(planar9: Geometry) -> None:
    from hexapose.solvers.noise import NoiseModel, apply_noise

    rng = np.random.default_rng(0)
    for name in ("L2", "L8"):
        noise = NoiseModel.from_geometry(planar9, bias={name: 5e-3})
        for pose in random_poses(planar9, 3, seed=6):
            m = apply_noise(planar9, inverse_kinematics(planar9, pose).with_angles({}), noise, rng)
            s = solve(planar9, m)
            assert s.status is Status.INCONSISTENT and s.worst is not None


def test_passive_non_planar_geometry_is_degenerate(general: Geometry) -> None:
    m = inverse_kinematics(general, Pose(general.home_position)).with_angles({})
    s = solve(general, m, "passive_legs")
    assert s.status is Status.NO_SOLUTION  # no passive lengths in the measurement
