"""A fixed corpus of measurement sets to check that a change to the solvers keeps their results.

    python tools/batch_corpus.py gen  corpus.npz        # the inputs (once, with any tree)
    python tools/batch_corpus.py run  corpus.npz out.npz  # solve_batch and single solves of every set
    python tools/batch_corpus.py cmp  a.npz b.npz        # two trees' outputs: statuses, methods, worst, poses

The inputs are stored, not regenerated, so that two trees solve the very same numbers.
Every method on every shipped geometry, with exact, noisy and faulty sets (a 5 mm and a 5 cm length
fault, an encoder fault), sets at the U-joint singularity and out of range, mixed sensor patterns,
refined and not.
"""

from __future__ import annotations

import sys

import numpy as np

from hexapose.solvers import STATUS_CODES, Geometry, Measurement, Pose, inverse_kinematics_batch, solve, solve_batch
from hexapose.solvers.pipeline import SolverTuning
from hexapose.solvers.noise import NoiseModel, apply_noise_batch
from hexapose.solvers.rotation import matrix_to_quat, rpy_to_matrix

# encoder columns (0-based legs) per method: (both encoders, t1 only)
FITTED = {"six_angles": ([0, 1, 2], []), "four_angles": ([0, 1], []), "three_angles": ([0], [1]), "auto": ([0, 1, 2, 3], [4])}  # fmt: skip
CASES = [(g, m) for g in ("general-6-6", "general-6-6-as-built", "fig3-exception") for m in ("six_angles", "four_angles", "three_angles", "lengths_only", "auto")]
CASES += [("planar-9-leg", "passive_legs"), ("planar-9-leg", "auto"), ("planar-9-leg", "four_angles")]
N = 600
TUNED = SolverTuning(chi2_z=300.0, gate=3.0)


def _rk(refine: bool | str) -> str:
    return "t" if refine == "tuned" else str(int(bool(refine)))


def _gen() -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {}
    for c, (gname, method) in enumerate(CASES):
        g = Geometry.example(gname)
        rng = np.random.default_rng(100 + c)
        ws = g.workspace
        pos = g.home_position + rng.uniform(-1, 1, (N, 3)) * np.array(ws.position)
        ang = rng.uniform(-1, 1, (N, 3)) * np.array(ws.orientation)
        q = matrix_to_quat(np.array([rpy_to_matrix(*a) for a in ang]))
        exact = inverse_kinematics_batch(g, pos, q)
        nm = NoiseModel.from_geometry(g)
        noisy = apply_noise_batch(exact, nm, rng)
        f1 = apply_noise_batch(exact, NoiseModel.from_geometry(g, bias={"L5": 5e-3}), rng)
        f2 = apply_noise_batch(exact, NoiseModel.from_geometry(g, bias={"L2": 5e-2}), rng)
        f3 = apply_noise_batch(exact, NoiseModel.from_geometry(g, bias={"t1_1": 2e-2}), rng)
        parts = [exact, noisy, noisy, f1, f2, f3]
        rd = {k: np.concatenate([p[k][i * 100 : (i + 1) * 100] for i, p in enumerate(parts)]) for k in exact}
        full, t1only = FITTED.get(method, ([], []))
        t1 = np.full((N, 6), np.nan)
        t2 = np.full((N, 6), np.nan)
        t1[:, full] = rd["t1"][:, full]
        t2[:, full] = rd["t2"][:, full]
        t1[:, t1only] = rd["t1"][:, t1only]
        # rows 200..249: another sensor pattern (one encoder pair less / more)
        t1[200:250, 5], t2[200:250, 5] = rd["t1"][200:250, 5], rd["t2"][200:250, 5]
        if full:
            t2[225:250, full[-1]] = np.nan
        L = rd["lengths"].copy()
        # degenerate and out-of-range rows
        if full:
            t2[250:255, full[0]] = np.pi / 2 - 1e-9
        L[255:258, 0] = 100.0
        out[f"{c}.L"], out[f"{c}.t1"], out[f"{c}.t2"] = L, t1, t2
        out[f"{c}.P"] = rd["passive"]
        out[f"{c}.pos"], out[f"{c}.q"] = pos, q
    return out


def _row(L: np.ndarray, t1: np.ndarray, t2: np.ndarray, P: np.ndarray, n: int) -> Measurement:
    ang = {i + 1: (float(t1[n, i]), None if np.isnan(t2[n, i]) else float(t2[n, i])) for i in range(6) if np.isfinite(t1[n, i])}
    return Measurement(tuple(L[n]), ang, tuple(P[n]))


def _run(inp: dict[str, np.ndarray], single: bool) -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {}
    for c, (gname, method) in enumerate(CASES):
        g = Geometry.example(gname)
        L, t1, t2, P = inp[f"{c}.L"], inp[f"{c}.t1"], inp[f"{c}.t2"], inp[f"{c}.P"]
        prior = (inp[f"{c}.pos"] + 1e-3, inp[f"{c}.q"])
        for refine in (True, False, "tuned"):
            # "tuned": refined with a wide chi-square test and a tight gate, so that runners-up
            # fit (ambiguous sets) and more candidates are gated
            tu = TUNED if refine == "tuned" else None
            for threads in (1, 2):
                b = solve_batch(g, L, t1, t2, P if g.passive_legs else None, method=method, refine=bool(refine), prior=prior, threads=threads, tuning=tu)
                k = f"{c}.{_rk(refine)}.{threads}"
                for f in ("position", "quaternion", "status", "method", "cost", "condition", "iterations", "refined", "n_candidates", "alt_position", "alt_quaternion"):
                    out[f"{k}.{f}"] = getattr(b, f)
                out[f"{k}.worst"] = b.worst.astype(str)
            if single:
                pos = np.full((N, 7), np.nan)
                st = np.zeros(N, dtype=np.int8)
                worst = []
                for n in range(N):
                    s = solve(g, _row(L, t1, t2, P, n), method, prior=Pose(prior[0][n], prior[1][n]), refine=bool(refine), tuning=tu)
                    st[n] = STATUS_CODES[s.status]
                    worst.append(s.worst or "")
                    if s.pose is not None:
                        pos[n, :3], pos[n, 3:] = s.pose.position, s.pose.quaternion
                out[f"{c}.{_rk(refine)}.single.pose"] = pos
                out[f"{c}.{_rk(refine)}.single.status"] = st
                out[f"{c}.{_rk(refine)}.single.worst"] = np.array(worst, dtype=str)
    return out


def _cmp(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> int:
    bad = 0
    worst_dp = 0.0
    n_bitdiff = 0
    for k in sorted(a):
        x, y = a[k], b[k]
        if x.dtype.kind in "fc":
            same = np.array_equal(x, y, equal_nan=True)
            if not same:
                n_bitdiff += 1
                d = np.nanmax(np.abs(x - y)) if np.any(np.isfinite(x - y)) else 0.0
                nan_ok = np.array_equal(np.isnan(x), np.isnan(y))
                if k.endswith(("position", "quaternion")):
                    worst_dp = max(worst_dp, d)
                tolerated = nan_ok and (d <= 1e-12 or (k.endswith(("cost", "condition")) and np.allclose(x, y, rtol=1e-6, atol=1e-12, equal_nan=True)))
                print(f"{'~' if tolerated else 'DIFF'} {k}: max |diff| {d:.3g}")
                bad += not tolerated
        elif not np.array_equal(x, y):
            print(f"DIFF {k}: {int(np.sum(x != y))} rows")
            bad += 1
    print(f"{len(a)} arrays, {n_bitdiff} not bit-identical, largest pose difference {worst_dp:.3g}; {bad} beyond tolerance")
    return bad


def _batch_vs_single(o: dict[str, np.ndarray]) -> int:
    bad = 0
    for c in range(len(CASES)):
        for refine in ("1", "0", "t"):
            k = f"{c}.{refine}"
            if f"{k}.single.pose" not in o:
                return 0
            sp, ss, sw = o[f"{k}.single.pose"], o[f"{k}.single.status"], o[f"{k}.single.worst"]
            for threads in (1, 2):
                kb = f"{k}.{threads}"
                bp = np.concatenate([o[f"{kb}.position"], o[f"{kb}.quaternion"]], axis=1)
                e = [int(np.sum(ss != o[f"{kb}.status"])), int(np.sum(sw != o[f"{kb}.worst"])), float(np.nanmax(np.abs(sp - bp), initial=0.0))]
                if e[0] or e[1] or e[2] > 1e-12 or not np.array_equal(np.isnan(sp), np.isnan(bp)):
                    print(f"batch != single {CASES[c]} refine={refine} threads={threads}: status {e[0]}, worst {e[1]}, pose {e[2]:.3g}")
                    bad += 1
    print(f"batch vs single: {bad} cases differ")
    return bad


def main(argv: list[str]) -> int:
    if argv[0] == "gen":
        np.savez(argv[1], **_gen())
        return 0
    if argv[0] == "run":
        inp = dict(np.load(argv[1]))
        out = _run(inp, single="--no-single" not in argv)
        np.savez(argv[2], **out)
        return _batch_vs_single(out)
    if argv[0] == "cmp":
        a, b = dict(np.load(argv[1])), dict(np.load(argv[2]))
        return int(_cmp(a, b) > 0) | int(_batch_vs_single(b) > 0)
    raise SystemExit(__doc__)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
