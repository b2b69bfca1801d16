"""solve_batch: >= 10,000 random workspace poses per method and geometry, and agreement with solve()."""

from __future__ import annotations

import numpy as np
import pytest

from hexapose.solvers import STATUS_CODES, Geometry, Measurement, Pose, inverse_kinematics_batch, solve, solve_batch
from hexapose.solvers.noise import NoiseModel, apply_noise_batch
from hexapose.solvers.rotation import matrix_to_quat, quat_to_matrix, rotation_angle_between, rpy_to_matrix

N_POSES = 10_000

# encoder columns (0-based legs) fitted per method: (both encoders, t1 only)
FITTED = {
    "six_angles": ([0, 1, 2], []),
    "four_angles": ([0, 1], []),
    "three_angles": ([0], [1]),
    "lengths_only": ([], []),
    "passive_legs": ([], []),
}


def workspace_poses(g: Geometry, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """n poses uniform in the workspace box (+-0.1 m, +-15 deg roll/pitch/yaw) around home."""
    rng = np.random.default_rng(seed)
    ws = g.workspace
    pos = g.home_position + rng.uniform(-1, 1, (n, 3)) * np.array(ws.position)
    ang = rng.uniform(-1, 1, (n, 3)) * np.array(ws.orientation)
    R = np.array([rpy_to_matrix(*a) for a in ang])
    return pos, matrix_to_quat(R)


def readings(g: Geometry, method: str, rd: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
    full, t1only = FITTED[method]
    n = rd["lengths"].shape[0]
    t1 = np.full((n, 6), np.nan)
    t2 = np.full((n, 6), np.nan)
    t1[:, full] = rd["t1"][:, full]
    t2[:, full] = rd["t2"][:, full]
    t1[:, t1only] = rd["t1"][:, t1only]
    passive = rd["passive"] if g.passive_legs else None
    return rd["lengths"], t1, t2, passive


def row_measurement(L: np.ndarray, t1: np.ndarray, t2: np.ndarray, P: np.ndarray | None, n: int) -> Measurement:
    ang = {i + 1: (float(t1[n, i]), None if np.isnan(t2[n, i]) else float(t2[n, i])) for i in range(6) if np.isfinite(t1[n, i])}
    return Measurement(tuple(L[n]), ang, tuple(P[n]) if P is not None else ())


CASES = [(g, m) for g in ("general-6-6", "fig3-exception") for m in ("six_angles", "four_angles", "three_angles", "lengths_only")] + [("planar-9-leg", "passive_legs")]


@pytest.mark.parametrize("gname,method", CASES)
def test_batch_round_trip_10k(gname: str, method: str) -> None:
    g = Geometry.example(gname)
    pos, q = workspace_poses(g, N_POSES, seed=7)
    L, t1, t2, P = readings(g, method, inverse_kinematics_batch(g, pos, q))
    prior = (pos + 1e-3, q) if method == "lengths_only" else None
    b = solve_batch(g, L, t1, t2, P, method=method, prior=prior)
    assert np.all(b.status == 0), np.bincount(b.status)
    assert np.all(b.method == {"six_angles": 1, "four_angles": 2, "three_angles": 3, "passive_legs": 4, "lengths_only": 5}[method])
    dp = np.linalg.norm(b.position - pos, axis=1)
    da = rotation_angle_between(quat_to_matrix(b.quaternion), quat_to_matrix(q))
    assert dp.max() <= 1e-9 and da.max() <= 1e-9, (dp.max(), da.max())


@pytest.mark.parametrize("gname,method", CASES)
@pytest.mark.parametrize("refine", [True, False])
def test_batch_equals_single_calls(gname: str, method: str, refine: bool) -> None:
    g = Geometry.example(gname)
    pos, q = workspace_poses(g, 300, seed=9)
    exact = inverse_kinematics_batch(g, pos, q)
    rng = np.random.default_rng(4)
    noisy = apply_noise_batch(exact, NoiseModel.from_geometry(g), rng)
    biased = apply_noise_batch(exact, NoiseModel.from_geometry(g, bias={"L5": 5e-3}), rng)
    # rows: exact, noisy and faulty mixed
    rd = {k: np.concatenate([exact[k][:100], noisy[k][100:200], biased[k][200:]]) for k in exact}
    L, t1, t2, P = readings(g, method, rd)
    prior = Pose(g.home_position, g.home_quaternion)
    b = solve_batch(g, L, t1, t2, P, method=method, refine=refine, prior=prior)
    same_iter = 0
    for n in range(300):
        s = solve(g, row_measurement(L, t1, t2, P, n), method, prior=prior, refine=refine)
        assert STATUS_CODES[s.status] == b.status[n], (n, s.message, b.messages.get(n))
        if s.pose is None:
            assert np.all(np.isnan(b.position[n]))
            continue
        assert np.allclose(s.pose.position, b.position[n], atol=1e-12)
        assert np.allclose(s.pose.quaternion, b.quaternion[n], atol=1e-12)
        assert s.refined == b.refined[n]
        assert (s.worst or "") == b.worst[n]
        assert np.isclose(s.cost, b.cost[n], rtol=1e-6, atol=1e-12)
        same_iter += s.iterations == b.iterations[n]
    assert same_iter >= 297


def test_batch_mixed_sensor_patterns(general: Geometry) -> None:
    """Rows with different encoders fitted (NaN = not fitted) are grouped and resolved like single calls."""
    pos, q = workspace_poses(general, 60, seed=2)
    rd = inverse_kinematics_batch(general, pos, q)
    t1, t2 = rd["t1"].copy(), rd["t2"].copy()
    t1[:20, 2:] = np.nan
    t2[:20, 2:] = np.nan  # four_angles
    t1[20:40, 3:] = np.nan
    t2[20:40, 3:] = np.nan  # six_angles
    t2[40:, 1:] = np.nan
    t1[40:, 2:] = np.nan  # three_angles
    b = solve_batch(general, rd["lengths"], t1, t2)
    assert list(np.unique(b.method[:20])) == [2] and list(np.unique(b.method[20:40])) == [1] and list(np.unique(b.method[40:])) == [3]
    assert np.all(b.status == 0)
    assert np.abs(b.position - pos).max() < 1e-9


def test_batch_quaternion_matches_matrix_to_quat_on_every_branch() -> None:
    """The batch's column-wise Shepperd conversion picks the same branch and value as rotation.matrix_to_quat."""
    from hexapose.solvers.batch import _quat_b

    rng = np.random.default_rng(3)
    q = rng.normal(size=(4000, 4))
    R = quat_to_matrix(q / np.linalg.norm(q, axis=1)[:, None])  # every angle up to 180 deg: all four branches
    R = np.concatenate([R, np.array([np.eye(3), np.diag([1.0, -1, -1]), np.diag([-1.0, 1, -1]), np.diag([-1.0, -1, 1])])])
    assert np.abs(_quat_b(R) - matrix_to_quat(R)).max() < 1e-15
    small = R[np.trace(R, axis1=1, axis2=2) > 1.5]  # the trace-only fast path
    assert small.shape[0] > 100
    assert np.abs(_quat_b(small) - matrix_to_quat(small)).max() < 1e-15


@pytest.mark.parametrize("method", ["four_angles", "six_angles"])
def test_batch_threads_give_identical_results(method: str) -> None:
    """Chunks solved on 2 threads: every output bit-identical to 1 thread (several chunks, clean and faulty rows)."""
    from hexapose.solvers.batch import CHUNK, FAST_CHUNK

    g = Geometry.example("general-6-6")
    n = 2 * max(CHUNK, FAST_CHUNK) + 500
    pos, q = workspace_poses(g, n, seed=11)
    exact = inverse_kinematics_batch(g, pos, q)
    rng = np.random.default_rng(5)
    noisy = apply_noise_batch(exact, NoiseModel.from_geometry(g), rng)
    biased = apply_noise_batch(exact, NoiseModel.from_geometry(g, bias={"L4": 5e-3}), rng)
    rd = {k: np.where(np.arange(n)[:, None] % 7 == 0, biased[k], noisy[k]) for k in exact}
    L, t1, t2, P = readings(g, method, rd)
    for refine in (True, False):
        a = solve_batch(g, L, t1, t2, P, method=method, refine=refine, threads=1)
        b = solve_batch(g, L, t1, t2, P, method=method, refine=refine, threads=2)
        assert 0 < np.sum(a.status == 3) < n  # some faulty rows are flagged, most are not
        for f in ("position", "quaternion", "alt_position", "alt_quaternion", "cost", "condition", "status", "iterations", "refined", "n_candidates", "worst"):
            assert np.array_equal(getattr(a, f), getattr(b, f), equal_nan=f not in ("status", "iterations", "refined", "n_candidates", "worst")), f
        assert a.messages == b.messages


def test_batch_fast_path_fallbacks_match_the_general_path(monkeypatch: pytest.MonkeyPatch) -> None:
    """Rows the four_angles fast path hands back (at the closed form, or on a later refinement step) get the general path's result."""
    from hexapose.solvers import batch as B

    g = Geometry.example("general-6-6")
    pos, q = workspace_poses(g, 3000, seed=12)
    rd = apply_noise_batch(inverse_kinematics_batch(g, pos, q), NoiseModel.from_geometry(g), np.random.default_rng(6))
    L, t1, t2, P = readings(g, "four_angles", rd)
    ref = solve_batch(g, L, t1, t2, method="four_angles", threads=1)
    assert np.sum(ref.iterations >= 2) > 50  # some rows take the deferred second step
    real_more, real_four = B._fast_more, B._fast_four

    def more_all_irregular(*a, **k):  # type: ignore[no-untyped-def]
        X, chi2, irr = real_more(*a, **k)
        return X, chi2, np.ones_like(irr)

    def four_half_irregular(*a, **k):  # type: ignore[no-untyped-def]
        f = real_four(*a, **k)
        f["irregular"][::2] = True
        return f

    for name, fn in (("_fast_more", more_all_irregular), ("_fast_four", four_half_irregular)):
        with monkeypatch.context() as mp:
            mp.setattr(B, name, fn)
            b = solve_batch(g, L, t1, t2, method="four_angles", threads=1)
        for f in ("position", "quaternion", "alt_position", "alt_quaternion", "cost"):
            assert np.allclose(getattr(b, f), getattr(ref, f), rtol=1e-9, atol=1e-12), (name, f)
        for f in ("status", "iterations", "refined", "n_candidates", "worst"):
            assert np.array_equal(getattr(b, f), getattr(ref, f)), (name, f)


def test_batch_empty_and_single_row(general: Geometry) -> None:
    """Zero rows give an empty result; one row agrees with solve (the fast path's smallest chunk)."""
    pos, q = workspace_poses(general, 1, seed=13)
    L, t1, t2, _ = readings(general, "four_angles", inverse_kinematics_batch(general, pos, q))
    empty = solve_batch(general, L[:0], t1[:0], t2[:0], method="four_angles")
    assert len(empty) == 0 and empty.position.shape == (0, 3)
    one = solve_batch(general, L, t1, t2, method="four_angles")
    s = solve(general, row_measurement(L, t1, t2, None, 0), "four_angles")
    assert one.status[0] == STATUS_CODES[s.status] and np.allclose(one.position[0], s.pose.position, atol=1e-12)
    with pytest.raises(ValueError):
        solve_batch(general, L, t1, t2, threads=0)
