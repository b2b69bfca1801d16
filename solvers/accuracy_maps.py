"""Maps of the accuracy study: error and runner-up margin across the workspace,
and the sweep through the paper's Fig. 3 special geometry.

compute_maps / fig3_sweep are pure (numbers only); plot_all draws PNGs with
matplotlib (the optional ``plots`` extra) and raises ImportError without it.
Grids: x-y slices through home (home z, home orientation) and roll-pitch
slices at the home position (yaw 0); metres and radians.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from . import accuracy, ambiguity
from .geometry import Geometry
from .ik import inverse_kinematics_batch
from .noise import apply_noise_batch
from .sensors import to_readings
from .rotation import Array, matrix_to_quat, quat_to_matrix, rpy_to_matrix


def _xy_grid(geometry: Geometry, box: Any, n: int) -> tuple[Array, Array, Array, Array]:
    hx, hy = box.position[0], box.position[1]
    xs = np.linspace(-hx, hx, n)
    ys = np.linspace(-hy, hy, n)
    X, Y = np.meshgrid(xs, ys)
    pos = geometry.home_position + np.stack([X.ravel(), Y.ravel(), np.zeros(X.size)], axis=1)
    quat = np.broadcast_to(geometry.home_quaternion, (X.size, 4)).copy()
    return xs, ys, pos, quat


def _rp_grid(geometry: Geometry, box: Any, n: int) -> tuple[Array, Array, Array, Array]:
    hr, hp = box.orientation[0], box.orientation[1]
    rs = np.linspace(-hr, hr, n)
    ps = np.linspace(-hp, hp, n)
    Rr, Pp = np.meshgrid(rs, ps)
    R_home = quat_to_matrix(geometry.home_quaternion)
    mats = np.array([R_home @ rpy_to_matrix(r, p, 0.0) for r, p in zip(Rr.ravel(), Pp.ravel())])
    pos = np.broadcast_to(geometry.home_position, (Rr.size, 3)).copy()
    return rs, ps, pos, matrix_to_quat(mats)


def _margins(geometry: Geometry, pos: Array, quat: Array) -> dict[str, Array]:
    out: dict[str, Array] = {}
    enc4 = accuracy.method_encoders(geometry, "four_angles")
    enc3 = accuracy.method_encoders(geometry, "three_angles")
    if enc4:
        out["four_angles"] = ambiguity.four_angles_margin(geometry, pos, quat, tuple(enc4)).same_branch  # type: ignore[arg-type]
    if enc3:
        m3 = ambiguity.three_angles_margin(geometry, pos, quat, tuple(enc3))  # type: ignore[arg-type]
        out["three_angles"] = np.minimum(m3.same_branch, m3.other_branch)  # type: ignore[arg-type]
    return out


def compute_maps(geometry: Geometry, config: Any, grid: int = 25, draws: int = 10) -> dict[str, Any]:
    """Margin maps (x-y and roll-pitch) and error maps (x-y, with noise) at the geometry's encoder bits."""
    box = config.box or geometry.workspace
    bits = geometry.sensors.encoder_bits
    sigma_L = geometry.sensors.length_sigma if config.length_sigma is None else config.length_sigma
    xs, ys, pos, quat = _xy_grid(geometry, box, grid)
    rs, ps, pos_rp, quat_rp = _rp_grid(geometry, box, grid)
    rho = float(np.mean(inverse_kinematics_batch(geometry, pos, quat)["lengths"]))
    sB = accuracy.sigma_B(geometry, sigma_L, bits, rho)
    maps: dict[str, Any] = {"xs": xs, "ys": ys, "rs": rs, "ps": ps, "sigma_B": sB, "bits": bits, "geometry": geometry.name, "margin_xy": {}, "margin_rp": {}, "error_xy": {}}
    for name, m in _margins(geometry, pos, quat).items():
        maps["margin_xy"][name] = (m / sB).reshape(grid, grid)
    for name, m in _margins(geometry, pos_rp, quat_rp).items():
        maps["margin_rp"][name] = (m / sB).reshape(grid, grid)
    message = ""
    try:
        from . import solve  # noqa: F401
    except ImportError:
        message = "solver not available: no error maps"
    if not message:
        method = next((m for m in ("four_angles", "three_angles", "six_angles", "passive_legs") if accuracy.method_encoders(geometry, m) is not None), None)
        if method is not None:
            enc = accuracy.method_encoders(geometry, method) or {}
            model = config.noise(geometry, bits, enc)
            rng = np.random.default_rng([config.seed, 3])
            exact = inverse_kinematics_batch(geometry, np.repeat(pos, draws, axis=0), np.repeat(quat, draws, axis=0))
            noisy = apply_noise_batch(to_readings(geometry, exact), model, rng)
            truth_p, truth_q = np.repeat(pos, draws, axis=0), np.repeat(quat, draws, axis=0)
            for refine in (False, True):
                res = accuracy.solve_many(geometry, method, noisy, enc, refine=refine)
                dp, _ = accuracy.pose_errors(res, truth_p, truth_q)
                dp = np.where(res.status == 0, dp, np.nan).reshape(grid * grid, draws)
                with np.errstate(all="ignore"):
                    med = np.nanmedian(np.where(np.isfinite(dp), dp, np.nan), axis=1) if np.any(np.isfinite(dp)) else np.full(grid * grid, np.nan)
                maps["error_xy"][f"{method}{' refined' if refine else ''}"] = med.reshape(grid, grid)
    summary = {
        "geometry": geometry.name,
        "grid": grid,
        "bits": bits,
        "sigma_B_m": sB,
        "note": message,
        "min_margin_xy": {k: float(np.min(v)) for k, v in maps["margin_xy"].items()},
        "min_margin_rp": {k: float(np.min(v)) for k, v in maps["margin_rp"].items()},
        "median_error_xy_m": {k: float(np.nanmedian(v)) if np.any(np.isfinite(v)) else None for k, v in maps["error_xy"].items()},
    }
    maps["summary"] = summary
    return maps


def fig3_sweep(config: Any, draws: int = 20) -> dict[str, Any]:
    """Four sensors near the paper's Fig. 3 special geometry.

    The shipped fig3-exception machine is shifted from home by y = -0.2 + dy,
    so that B_1 and B_2 sit dy off the special plane y = 0 (dy = 0: the twin
    family of the file's header).  For each dy: the four_angles runner-up
    misfit (m), and for a few dy the fraction of noisy solves that the solver
    reports ambiguous.  half_width: the abs(dy) below which the runner-up fits
    within 3 sigma_B, per encoder bit depth.
    """
    g = Geometry.example("fig3-exception")
    legs = (1, 2)
    mags = np.logspace(-8, -1.5, 53)
    dys = np.concatenate([-mags[::-1], [0.0], mags])
    pos = g.home_position + np.stack([np.zeros_like(dys), dys - 0.2, np.zeros_like(dys)], axis=1)
    quat = np.broadcast_to(g.home_quaternion, (dys.size, 4)).copy()
    misfit = ambiguity.four_angles_margin(g, pos, quat, legs).same_branch
    rho = float(np.mean(inverse_kinematics_batch(g, pos, quat)["lengths"]))
    sigma_L = g.sensors.length_sigma if config.length_sigma is None else config.length_sigma
    half: dict[str, dict[str, float]] = {}
    pos_side = dys > 0
    for b in config.bits:
        sB = accuracy.sigma_B(g, sigma_L, b, rho)
        inside = pos_side & (misfit < accuracy.FIT_SIGMAS * sB)
        width = float(np.max(dys[inside])) if np.any(inside) else 0.0
        half[str(b)] = {"sigma_B_m": sB, "dy_m": width}
    solver_amb: dict[str, dict[str, float]] = {}
    try:
        from . import solve  # noqa: F401

        have_solver = True
    except ImportError:
        have_solver = False
    check_dys = (0.0, 3e-6, 1e-5, 3e-5, 1e-4, 3e-4, 1e-3, 1e-2)
    if have_solver:
        rng = np.random.default_rng([config.seed, 4])
        enc = {1: ("t1", "t2"), 2: ("t1", "t2")}
        for b in config.bits:
            model = config.noise(g, b, enc)
            gm = accuracy.matched_geometry(g, model)
            row: dict[str, float] = {}
            for dy in check_dys:
                p = np.repeat((g.home_position + [0.0, dy - 0.2, 0.0])[None], draws, axis=0)
                q = np.repeat(g.home_quaternion[None], draws, axis=0)
                noisy = apply_noise_batch(to_readings(g, inverse_kinematics_batch(g, p, q)), model, rng)
                res = accuracy.solve_many(gm, "four_angles", noisy, enc, refine=True)
                row[f"{dy:g}"] = float(np.mean(res.status == 1))
            solver_amb[str(b)] = row
    # The solver's own answer: the largest checked dy still reported ambiguous by half the draws.
    solver_width = {
        b: {"dy_m": max((float(k) for k, v in row.items() if v >= 0.5), default=0.0), "sigma_B_m": half[b]["sigma_B_m"]} for b, row in solver_amb.items()
    }
    summary = {
        "geometry": g.name,
        "half_width_m": half,
        "solver_half_width_m": solver_width,
        "solver_ambiguous": solver_amb,
        "solver_draws": draws,
        "slope": float(np.median(misfit[dys > 1e-6] / dys[dys > 1e-6])),
    }
    return {"dys": dys, "misfit": misfit, "rho": rho, "sigma_L": sigma_L, "summary": summary, "bits": list(config.bits)}


def plot_all(maps: dict[str, Any], sweep: dict[str, Any], out: Path, result: dict[str, Any] | None = None) -> list[Path]:
    """Draw every PNG into `out`; returns the paths.  ImportError without matplotlib."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written: list[Path] = []

    def save(fig: Any, path: Path) -> None:
        fig.tight_layout()
        fig.savefig(path, dpi=110)
        plt.close(fig)
        written.append(path)

    g = maps["geometry"]
    ext_xy = [maps["xs"][0] * 1e3, maps["xs"][-1] * 1e3, maps["ys"][0] * 1e3, maps["ys"][-1] * 1e3]
    ext_rp = [math.degrees(maps["rs"][0]), math.degrees(maps["rs"][-1]), math.degrees(maps["ps"][0]), math.degrees(maps["ps"][-1])]
    for kind, ext, xl, yl in (("margin_xy", ext_xy, "x - x_home (mm)", "y - y_home (mm)"), ("margin_rp", ext_rp, "roll (deg)", "pitch (deg)")):
        for name, m in maps[kind].items():
            fig, ax = plt.subplots(figsize=(5.5, 4.5))
            im = ax.imshow(np.log10(np.maximum(m, 1e-3)), origin="lower", extent=ext, aspect="auto", cmap="viridis")
            if np.nanmin(m) < 3.0 < np.nanmax(m):  # the margin = 3 line exists only where the map crosses it
                ax.contour(np.log10(np.maximum(m, 1e-3)), levels=[math.log10(3.0)], colors="r", origin="lower", extent=ext)
            fig.colorbar(im, ax=ax, label="log10 runner-up margin (sigma_B)")
            ax.set_xlabel(xl)
            ax.set_ylabel(yl)
            ax.set_title(f"{g}: {name} runner-up margin, {maps['bits']} bits\n(red: margin = 3, the runner-up fits within the noise)", fontsize=9)
            path = out / f"{kind}_{name}.png"
            save(fig, path)
    for name, e in maps["error_xy"].items():
        fig, ax = plt.subplots(figsize=(5.5, 4.5))
        im = ax.imshow(e * 1e6, origin="lower", extent=ext_xy, aspect="auto", cmap="magma")
        fig.colorbar(im, ax=ax, label="median position error (um)")
        ax.set_xlabel("x - x_home (mm)")
        ax.set_ylabel("y - y_home (mm)")
        ax.set_title(f"{g}: {name}, {maps['bits']} bits, position error", fontsize=9)
        path = out / f"error_xy_{name.replace(' ', '_')}.png"
        save(fig, path)
    # Fig. 3 sweep
    fig, ax = plt.subplots(figsize=(6, 4.2))
    dys, mis = sweep["dys"], sweep["misfit"]
    sel = dys > 0
    ax.loglog(dys[sel], np.maximum(mis[sel], 1e-15), "k.-", label="runner-up misfit (dy > 0)")
    sel = dys < 0
    ax.loglog(-dys[sel], np.maximum(mis[sel], 1e-15), "b+", label="runner-up misfit (dy < 0)")
    for b in sweep["bits"]:
        s = accuracy.sigma_B(Geometry.example("fig3-exception"), sweep["sigma_L"], b, sweep["rho"])
        ax.axhline(3 * s, ls="--", lw=0.8, color=plt.cm.viridis(b / 24), label=f"3 sigma_B, {b} bits")
    ax.set_xlabel("abs(dy): distance of B1, B2 from the special plane (m)")
    ax.set_ylabel("four_angles runner-up misfit (m)")
    ax.set_title("fig3-exception: where four sensors stop telling the twins apart", fontsize=9)
    ax.legend(fontsize=7)
    path = out / "fig3_sweep.png"
    save(fig, path)
    if result is not None:
        rows = [r for r in result["rows"] if r["bits"] != "exact"]
        if rows:
            fig, ax = plt.subplots(figsize=(6, 4.2))
            names = sorted({(r["method"], r["variant"], r["refine"]) for r in rows})
            for method, variant, refine in names:
                sel_rows = sorted((r for r in rows if (r["method"], r["variant"], r["refine"]) == (method, variant, refine)), key=lambda r: r["bits"])
                xs = [r["bits"] for r in sel_rows if r["position_error_m"]["median"] is not None]
                ys = [r["position_error_m"]["median"] * 1e6 for r in sel_rows if r["position_error_m"]["median"] is not None]
                if xs:
                    ax.semilogy(xs, ys, "o-" if refine else "x--", label=f"{method}{' ' + variant if variant else ''}{' refined' if refine else ''}")
            ax.set_xlabel("encoder bits")
            ax.set_ylabel("median position error (um)")
            ax.set_title(f"{g}: position error vs encoder bit depth", fontsize=9)
            ax.legend(fontsize=6)
            path = out / "error_vs_bits.png"
            save(fig, path)
    return written
