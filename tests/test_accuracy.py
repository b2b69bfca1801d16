"""The accuracy study's code paths at small sample counts, checking their own consistency.

Every test here computes both sides: no number is hard-coded from a run.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from hexapose.daemon.cli import main
from hexapose.solvers import Geometry, Pose, inverse_kinematics, solve
from hexapose.solvers import accuracy, ambiguity, prop2
from hexapose.solvers.accuracy import StudyConfig, run_study
from hexapose.solvers.noise import NoiseModel


def _row(result: dict, method: str, bits: object, refine: object, variant: str = "") -> dict:
    return next(r for r in result["rows"] if r["method"] == method and r["bits"] == bits and r["refine"] == refine and r["variant"] == variant)


@pytest.fixture(scope="module")
def bits_study(general: Geometry) -> dict:
    cfg = StudyConfig(samples=40, seed=5, bits=(12, 14, 17, 20), timing_samples=0, methods=("six_angles", "four_angles", "three_angles", "lengths_only"))
    return run_study(general, cfg)


def test_noise_free_errors_at_round_off(bits_study: dict) -> None:
    for method in ("six_angles", "four_angles", "three_angles"):
        for refine in (False, True):
            r = _row(bits_study, method, "exact", refine)
            assert r["unique"] == 1.0, (method, refine, r)
            assert r["position_error_m"]["max"] < 1e-9
            assert r["orientation_error_rad"]["max"] < 1e-9
            assert r["wrong_branch"] == 0
    r = _row(bits_study, "lengths_only", "exact", None, "warm prior")
    assert r["position_error_m"]["max"] < 1e-9


def test_error_grows_as_encoder_bits_fall(bits_study: dict) -> None:
    for method in ("six_angles", "four_angles", "three_angles"):
        med = [_row(bits_study, method, b, False)["position_error_m"]["median"] for b in (20, 17, 14, 12)]
        assert all(a < b for a, b in zip(med, med[1:])), (method, med)
        ori = [_row(bits_study, method, b, False)["orientation_error_rad"]["median"] for b in (20, 17, 14, 12)]
        assert all(a < b for a, b in zip(ori, ori[1:])), (method, ori)


def test_refined_error_not_above_unrefined(bits_study: dict) -> None:
    for method in ("six_angles", "four_angles", "three_angles"):
        for b in (12, 14, 17):
            un = _row(bits_study, method, b, False)
            re = _row(bits_study, method, b, True)
            assert re["position_error_m"]["median"] <= un["position_error_m"]["median"], (method, b)
            assert re["position_error_m"]["p99"] <= un["position_error_m"]["p99"], (method, b)
            assert re["branch_jump"] == 0


def test_refined_error_near_lengths_only_newton(bits_study: dict) -> None:
    # Same noisy readings for every method: refinement brings the closed form
    # to the accuracy of the length sensors, i.e. of Newton at the true branch.
    newton = _row(bits_study, "lengths_only", 12, None, "warm prior")["position_error_m"]["median"]
    for method in ("six_angles", "four_angles", "three_angles"):
        refined = _row(bits_study, method, 12, True)["position_error_m"]["median"]
        assert refined < 1.5 * newton, (method, refined, newton)


def test_encoder_bias_gives_inconsistent(general: Geometry) -> None:
    cfg = StudyConfig(samples=12, seed=2, bits=(17,), encoder_bias=5e-3, timing_samples=0, methods=("four_angles",), exact=False)
    r = _row(run_study(general, cfg), "four_angles", 17, True)
    assert r["inconsistent"] > 0.5


def test_sample_poses_inside_box_and_reachable(general: Geometry) -> None:
    rng = np.random.default_rng(0)
    pos, quat, _ = accuracy.sample_poses(general, 50, rng)
    half = np.array(general.workspace.position)
    assert np.all(np.abs(pos - general.home_position) <= half + 1e-12)
    for p, q in zip(pos, quat):
        m = inverse_kinematics(general, Pose(p, q))
        assert all(leg.min_length <= L <= leg.max_length for leg, L in zip(general.legs, m.lengths))


def test_method_encoders_avoid_shared_platform_joints(planar9: Geometry) -> None:
    enc = accuracy.method_encoders(planar9, "four_angles")
    assert enc is not None and len(enc) == 2
    a, b = (planar9.B[leg - 1] for leg in enc)
    assert np.linalg.norm(a - b) > 1e-6  # legs 1-2 of this machine share a joint
    assert accuracy.method_encoders(Geometry.example("general-6-6"), "passive_legs") is None


def test_margin_zero_on_fig3_family_and_grows_off_it(fig3: Geometry) -> None:
    dys = np.array([0.0, 1e-6, 1e-5, 1e-4, 1e-3])
    pos = fig3.home_position + np.stack([np.zeros(5), dys - 0.2, np.zeros(5)], axis=1)
    quat = np.repeat(fig3.home_quaternion[None], 5, axis=0)
    m = ambiguity.four_angles_margin(fig3, pos, quat, (1, 2)).same_branch
    assert m[0] < 1e-12
    assert all(a < b for a, b in zip(m, m[1:]))
    # and the runner-up at dy = 0 is a real twin: the solver reports it ambiguous
    meas = inverse_kinematics(fig3, Pose(pos[0], quat[0])).with_angles({1: ("t1", "t2"), 2: ("t1", "t2")})
    assert solve(fig3, meas, "four_angles").status.value == "ambiguous"


def test_prop2_counter_counts_a_constructed_both_fit_case() -> None:
    g = ambiguity.mirror_twin_geometry()
    pose, twin = ambiguity.mirror_twin_pose(g)
    m1, m2 = inverse_kinematics(g, pose), inverse_kinematics(g, twin)
    # the construction: same 6 lengths, same t1/t2 of leg 1, same t1 of leg 2, different poses
    assert np.allclose(m1.lengths, m2.lengths, atol=1e-12)
    assert abs(m1.angles[1][0] - m2.angles[1][0]) < 1e-12 and abs(m1.angles[1][1] - m2.angles[1][1]) < 1e-12  # type: ignore[operator]
    assert abs(m1.angles[2][0] - m2.angles[2][0]) < 1e-12
    assert max(pose.distance(twin)) > 0.1
    # the counter: the twin pose among random ones is counted, and only it
    rng = np.random.default_rng(4)
    pos, quat, _ = accuracy.sample_poses(g, 30, rng)
    pos = np.vstack([pos, pose.position])
    quat = np.vstack([quat, pose.quaternion])
    counted = accuracy.count_both_fit(g, pos, quat, (1, 2), 1e-6, 17)
    assert counted["both_fit"] == 1
    assert counted["hits"] == [30]
    # and hexapose's three_angles solver, on the exact readings, cannot tell them apart either
    check = prop2.solver_check(g, pose, twin, (1, 2))
    assert check["solver_status"] == "ambiguous"
    assert check["pose_found"] and check["twin_found"]


def test_general_geometry_twin_is_exact(general: Geometry) -> None:
    rng = np.random.default_rng(0)
    pos, quat, _ = accuracy.sample_poses(general, 2, rng)
    tw = ambiguity.find_prop2_twin(general, Pose(pos[1], quat[1]))
    assert tw is not None
    m1, m2 = inverse_kinematics(general, tw.pose), inverse_kinematics(general, tw.twin)
    assert np.max(np.abs(np.subtract(m1.lengths, m2.lengths))) < 1e-10
    for a, b in ((m1.angles[1][0], m2.angles[1][0]), (m1.angles[1][1], m2.angles[1][1]), (m1.angles[2][0], m2.angles[2][0])):
        assert abs(math.remainder(a - b, 2 * math.pi)) < 1e-10  # type: ignore[operator]
    assert abs(m1.angles[2][1] - m2.angles[2][1]) > 1e-3  # type: ignore[operator]  # t2 of leg 2 tells them apart


def test_noise_model_from_config_applies_encoder_bias(general: Geometry) -> None:
    cfg = StudyConfig(encoder_bias=1e-3, bias={"L3": 2e-6})
    model = cfg.noise(general, 14, {1: ("t1", "t2"), 2: ("t1",)})
    assert isinstance(model, NoiseModel) and model.encoder_bits == 14
    assert model.bias == {"L3": 2e-6, "t1_1": 1e-3, "t2_1": 1e-3, "t1_2": 1e-3}


def test_geometry_toml_round_trips(tmp_path) -> None:  # type: ignore[no-untyped-def]
    g = ambiguity.mirror_twin_geometry()
    path = tmp_path / "g.toml"
    path.write_text(prop2.geometry_toml(g, "header"))
    back = Geometry.load(path)
    assert np.allclose(back.A, g.A) and np.allclose(back.B, g.B) and np.allclose(back.U, g.U) and np.allclose(back.V, g.V)
    assert back.encoders == g.encoders


def test_cli_accuracy_writes_tables_and_json(tmp_path, capsys) -> None:  # type: ignore[no-untyped-def]
    out = tmp_path / "acc"
    rc = main([
        "accuracy", "--geometry", "general-6-6", "--samples", "12", "--bits", "12,17", "--timing-samples", "3",
        "--grid", "4", "--census-geometries", "2", "--census-poses", "20", "--twin-starts", "0", "--out", str(out), "--no-plots", "--quiet",
        "--methods", "four_angles,three_angles,lengths_only",
    ])  # fmt: skip
    assert rc == 0
    data = json.loads((out / "accuracy.json").read_text())
    methods = {r["method"] for r in data["rows"]}
    assert methods == {"four_angles", "three_angles", "lengths_only"}
    assert {r["bits"] for r in data["rows"]} == {"exact", 12, 17}
    assert data["prop2"]["mirror_twin"]["solver_status"] == "ambiguous"
    assert (out / "accuracy.md").read_text().startswith("### general-6-6")
    assert Geometry.load(out / "prop2-twin-geometry.toml").name == "prop2-mirror-twin"
    assert "| 12 | four_angles | yes |" in capsys.readouterr().out


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["--bits", "12,x"], "--bits"),
        (["--box", "0.1,0.1"], "--box"),
        (["--bias", "Q7=1"], "--bias"),
        (["--methods", "five_angles"], "--methods"),
        (["--samples", "3"], "--samples"),
    ],
)
def test_cli_accuracy_bad_flags_are_clear_errors(tmp_path, capsys, argv, needle) -> None:  # type: ignore[no-untyped-def]
    rc = main(["accuracy", "--geometry", "general-6-6", "--out", str(tmp_path / "x"), "--quiet", *argv])
    assert rc == 1
    err = capsys.readouterr().err
    assert err.startswith("error:") and needle in err
    assert not (tmp_path / "x" / "accuracy.json").exists()


def test_cli_accuracy_missing_geometry_file(tmp_path, capsys) -> None:  # type: ignore[no-untyped-def]
    rc = main(["accuracy", "--geometry", str(tmp_path / "nope.toml"), "--out", str(tmp_path / "x"), "--quiet"])
    assert rc == 1
    assert "nope.toml" in capsys.readouterr().err


@pytest.mark.parametrize("method", ["four_angles", "three_angles", "lengths_only"])
def test_study_batch_path_equals_single_calls(general: Geometry, method: str) -> None:
    rng = np.random.default_rng(8)
    pos, quat, _ = accuracy.sample_poses(general, 30, rng)
    model = StudyConfig().noise(general, 14, {})
    from hexapose.solvers.ik import inverse_kinematics_batch
    from hexapose.solvers.noise import apply_noise_batch

    noisy = apply_noise_batch(inverse_kinematics_batch(general, pos, quat), model, rng)
    gm = accuracy.matched_geometry(general, model)
    enc = accuracy.method_encoders(general, method)
    assert enc is not None
    priors = accuracy.perturb_poses(pos, quat, (1e-4, 1e-3), rng) if method == "lengths_only" else None
    a = accuracy.solve_many(gm, method, noisy, enc, refine=True, priors=priors, use_batch=True)
    b = accuracy.solve_many(gm, method, noisy, enc, refine=True, priors=priors, use_batch=False)
    assert np.array_equal(a.status, b.status)
    assert np.allclose(a.positions, b.positions, atol=1e-12, equal_nan=True)
    assert np.allclose(np.abs(np.sum(a.quaternions * b.quaternions, axis=1)), 1.0, atol=1e-12)


def test_cli_accuracy_plots_or_says_why_not(tmp_path, capsys) -> None:  # type: ignore[no-untyped-def]
    import importlib.util

    out = tmp_path / "acc"
    rc = main([
        "accuracy", "--geometry", "general-6-6", "--samples", "10", "--bits", "14", "--timing-samples", "0", "--grid", "4",
        "--census-geometries", "0", "--census-poses", "10", "--twin-starts", "0", "--methods", "four_angles", "--out", str(out), "--quiet",
    ])  # fmt: skip
    assert rc == 0
    pngs = sorted(out.glob("*.png"))
    if importlib.util.find_spec("matplotlib") is None:
        assert not pngs
        assert "matplotlib is not installed" in capsys.readouterr().err
    else:
        names = {p.name for p in pngs}
        assert {"fig3_sweep.png", "margin_xy_four_angles.png", "margin_rp_four_angles.png", "error_xy_four_angles_refined.png", "error_vs_bits.png"} <= names
        assert all(p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for p in pngs)
