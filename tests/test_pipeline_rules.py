"""The decision rules and the sensor model are written once: on one set (floats) and on columns they agree."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hexapose.solvers import Geometry, Pose, inverse_kinematics
from hexapose.solvers import kernel as K
from hexapose.solvers import pipeline as P
from hexapose.solvers import sensors as SM
from hexapose.solvers.batch import _Layout, _predict_T
from hexapose.solvers.pipeline import DEFAULT_TUNING
from hexapose.solvers.rotation import quat_to_matrix

RNG = np.random.default_rng(3)
# values with ties, zeros, infinities and the scales the pipeline sees (no NaN: see test_nan_rows_documented)
POOL = np.array([0.0, 1e-13, 1e-9, 0.01, 0.02, 0.5, 1.0, 3.0, 17.0, 1e6, math.inf])


def _cols(k: int, n: int = 400) -> list[np.ndarray]:
    return [RNG.choice(POOL, n) * RNG.choice([1.0, 1.0, 0.7], n) for _ in range(k)]


RULES = [
    ("score", lambda a, b, c, d: P.score(a, b, c, d), 4),
    ("second_better", lambda a, b: P.second_better(a, b), 2),
    ("branch_radius", lambda a: P.branch_radius(a, 0.02), 1),
    ("ambiguous", lambda a: P.ambiguous(a, 4, DEFAULT_TUNING.threshold(4)), 1),
    ("inconsistent", lambda a: P.inconsistent(a, 4, DEFAULT_TUNING.threshold(4)), 1),
    ("no redundancy", lambda a: P.inconsistent(a, 0, DEFAULT_TUNING.threshold(0)), 1),
    ("cost", lambda a: P.cost(a, 4), 1),
    ("cost dof 0", lambda a: P.cost(a, 0), 1),
    ("refine_scale", lambda a: P.refine_scale(a), 1),
    ("refine_converged", lambda a, b: P.refine_converged(a, b + 1e-3, 1e-9), 2),
    ("left_branch", lambda a, b, c: P.left_branch(a, b, c), 3),
    ("step_norm", lambda a, b, c, d, e, f: P.step_norm(a, b, c, d, e, f, 0.3), 6),
    ("diverged", lambda a, b: P.diverged(a, b, DEFAULT_TUNING.newton_diverge), 2),
    ("singular", lambda a: P.singular(a * 1e12, DEFAULT_TUNING.newton_singular_cond), 1),
]


@pytest.mark.parametrize("name,rule,nargs", RULES, ids=[r[0] for r in RULES])
def test_rule_gives_the_same_on_floats_and_on_columns(name: str, rule: object, nargs: int) -> None:
    """Every rule: the column result is, row by row and to the bit, the one-set result (so batch = single)."""
    cols = _cols(nargs)
    with np.errstate(invalid="ignore"):  # inf / inf, as in a batch row with an infinite step
        col = np.asarray(rule(*cols))  # type: ignore[operator]
    one = np.array([rule(*(float(c[r]) for c in cols)) for r in range(cols[0].size)])  # type: ignore[operator]
    assert col.shape == one.shape
    assert np.array_equal(col, one.astype(col.dtype)), name
    if name != "no redundancy":  # (never true: no redundancy, no test)
        assert len(set(one.tolist())) > 1  # the sample reaches both outcomes / many values


def test_rules_say_what_the_pipeline_means() -> None:
    T = DEFAULT_TUNING.threshold(4)
    assert P.score(5.0, 1.0, 0.03, 0.02) == 5.0 and P.score(5.0, 1.0, 0.01, 0.02) == 1.0  # a step off the branch: raw |r|^2
    assert not P.second_better(1.0, 1.0) and P.second_better(1.0, 0.5)  # ties keep the first
    assert P.branch_radius(1.0, 0.02) == 0.02 and P.branch_radius(0.01, 0.02) == 0.005
    assert P.inconsistent(T * 1.01, 4, T) and not P.inconsistent(T, 4, T) and not P.inconsistent(1e9, 0, 0.0)
    assert P.ambiguous(T, 4, T) and not P.ambiguous(0.0, 0, 0.0)
    assert P.cost(0.0, 0) == 0.0 and P.cost(1e-3, 0) == math.inf and P.cost(8.0, 4) == 2.0
    assert P.refine_converged(1e-10, 1.0, 1e-9) and P.refine_converged(1e-7, 1e-3, 1e-9) and not P.refine_converged(1e-4, 1.0, 1e-9)
    assert P.left_branch(math.inf, 0.0, 1.0) and P.left_branch(0.1, 1.5, 1.0) and not P.left_branch(0.1, 0.5, 1.0)
    assert P.largest_residual([1.0, -3.0, 3.0]) == 1 and list(P.largest_residual(np.array([[1.0, -3.0, 3.0], [4.0, 0.0, 1.0]]))) == [1, 0]


def test_sensor_model_on_floats_and_columns_and_the_kernel_agree(general: Geometry) -> None:
    """sensors' component model on floats, on columns, its array form (linearise) and the kernel's float form: one model."""
    g = general
    C = K.consts(g)
    n = 50
    pos = g.home_position + RNG.uniform(-0.05, 0.05, (n, 3))
    q = RNG.normal(size=(n, 4)) * [1, 0.05, 0.05, 0.05]
    q /= np.linalg.norm(q, axis=1)[:, None]
    R = quat_to_matrix(q)
    names = ["L1", "L2", "L3", "L4", "L5", "L6", "t1_1", "t2_1", "t1_2", "t2_2"]
    lay_s = SM.layout(g, names)
    pred, Jp, _ = SM.linearise(g, lay_s, pos, R)
    lay = _Layout(C, [True, True] + [False] * 4, [True, True] + [False] * 4, 0)
    predT, JT = _predict_T(C, lay, np.ascontiguousarray(pos.T), np.ascontiguousarray(R.transpose(1, 2, 0)), True)
    assert np.array_equal(predT.T, pred)  # one model: the batch's columns and the array form agree to the bit
    assert np.array_equal(JT.transpose(2, 1, 0), Jp)  # type: ignore[union-attr]
    for r in range(n):
        m = inverse_kinematics(g, Pose(pos[r], q[r])).with_angles({1: ("t1", "t2"), 2: ("t1", "t2")})
        o = K.Obs(m, 0)
        res, rows = K.linearise(C, o, tuple(pos[r]), tuple(R[r].reshape(9)))  # type: ignore[arg-type]
        w = np.array([C.wL] * 6 + [C.wE] * 4)
        assert np.allclose(np.array(res) / w, 0.0, atol=1e-12)  # the inverse kinematics reads what the kernel predicts
        assert np.allclose(np.array(rows) / w[:, None], Jp[r], rtol=1e-12, atol=1e-12)  # type: ignore[index]
        # one pose on floats through the component model
        (d, qq) = SM.leg_vector(tuple(pos[r]), tuple(R[r].reshape(9)), C.a[0], C.b[0])
        assert math.isclose(SM.leg_length(d), pred[r, 0], rel_tol=1e-15)
