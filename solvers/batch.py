# mypy: disable-error-code="index,arg-type,misc,attr-defined,assignment,dict-item,operator,var-annotated"
# (numpy's stubs type np.where / np.nonzero / boolean masks too loosely for this array code)
"""`solve_batch`: N measurements at once, vectorised with numpy (for replay and studies).

The same pipeline as :func:`hexapose.solvers.solve` (see :mod:`.solving`),
step for step, on arrays: closed form -> candidates -> gated scoring ->
chi-square tests -> bounded, branch-guarded Gauss-Newton refinement.  Rows
are grouped by which sensors they carry (NaN in t1/t2 = encoder not fitted),
each group is solved in one vectorised pass.  Results agree with N single
calls to round-off (pose to ~1e-12, same status codes; an iteration count can
differ by one where a step lands exactly at the stopping tolerance).

four_angles with exactly the encoders of its two legs (the throughput case
of issue #2) goes through a dedicated fast path (see the section "four_angles
fast path"); chunks are solved on a thread pool (``threads``), with results
independent of the thread count.

Outputs are plain arrays (:class:`BatchSolution`); status and method are the
integer codes of PLAN/README (unique=0, ambiguous=1, degenerate=2,
inconsistent=3, no_solution=4; six_angles=1 ... lengths_only=5).
"""

from __future__ import annotations

import math
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np

from . import kernel as K
from . import methods as Mth
from . import solving as S
from .codes import METHOD_CODES, METHOD_SPECS
from .codes import STATUS_CODES as _SC
from .errors import MeasurementError
from .geometry import Geometry
from .measurement import Measurement
from .pose import Pose
from .rotation import Array, matrix_to_quat, quat_to_matrix
from . import pipeline as Pl
from .pipeline import DEFAULT_TUNING, SolverTuning, diagnose
from . import sensors as SM
from .sensors import name as sensor_name
from .sensors import to_geometric_batch

UNIQUE, AMBIGUOUS, DEGENERATE, INCONSISTENT, NO_SOLUTION = (_SC[k] for k in ("unique", "ambiguous", "degenerate", "inconsistent", "no_solution"))
CHUNK = 4096
"""Rows solved per vectorised pass: small enough that the temporaries stay in cache."""
FAST_CHUNK = 8192
"""Rows per pass of the four_angles fast path, one thread (measured best of 2k..16k)."""
FAST_CHUNK_THREADS = 16384
"""Rows per pass of the fast path with threads > 1 (measured: 8192 rows gain nothing from a second thread)."""
OK = -1


@dataclass
class BatchSolution:
    """Per-row results of :func:`solve_batch` (N rows).

    position (N, 3) m and quaternion (N, 4) (w, x, y, z): the chosen pose, NaN
    when there is none (degenerate / no_solution).  status (N,) int8 codes;
    method (N,) int8 codes; cost (N,) chi2/dof; condition (N,); iterations
    (N,) int; refined (N,) bool; n_candidates (N,) int; worst (N,) name of
    the measurement that disagrees most ('' unless inconsistent);
    alt_position / alt_quaternion: the runner-up candidate (closed form, not
    refined), NaN when there is only one.
    """

    position: Array
    quaternion: Array
    status: np.ndarray
    method: np.ndarray
    cost: Array
    condition: Array
    iterations: np.ndarray
    refined: np.ndarray
    n_candidates: np.ndarray
    worst: np.ndarray
    alt_position: Array
    alt_quaternion: Array
    messages: dict[int, str] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.status.shape[0])

    def pose(self, n: int) -> Pose | None:
        if not np.all(np.isfinite(self.position[n])):
            return None
        return Pose(self.position[n], self.quaternion[n])


# --------------------------------------------------------------------------- vector helpers


def _dot(a: Array, b: Array) -> Array:
    if a.shape[-1] == 3:
        return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]
    return np.einsum("...i,...i->...", a, b)


def _unit(a: Array) -> Array:
    return a / np.sqrt(_dot(a, a))[..., None]


def _leg_point(C: K.Consts, i: int, rho: Array, t1: Array, t2: Array) -> Array:
    """B_i = a_i + rho n(t1, t2) (M, 3) (:func:`.sensors.joint_point`)."""
    return np.stack(SM.joint_point(C.a[i], C.u[i], C.v[i], C.w[i], rho, np.cos(t1), np.sin(t1), np.cos(t2), np.sin(t2)), axis=1)


def _rotate_left(d: Array, R: Array) -> Array:
    """Rot(d) @ R for rotation vectors d (M, 3)."""
    th2 = _dot(d, d)
    small = th2 < 1e-16
    th = np.sqrt(np.where(small, 1.0, th2))
    a = np.where(small, 1.0 - th2 / 6.0, np.sin(th) / th)
    b = np.where(small, 0.5 - th2 / 24.0, (1.0 - np.cos(th)) / np.where(small, 1.0, th2))
    d0, d1, d2 = d[:, 0], d[:, 1], d[:, 2]
    Q = np.empty((d.shape[0], 3, 3))
    Q[:, 0, 0] = 1.0 - b * (d1 * d1 + d2 * d2)
    Q[:, 1, 1] = 1.0 - b * (d0 * d0 + d2 * d2)
    Q[:, 2, 2] = 1.0 - b * (d0 * d0 + d1 * d1)
    Q[:, 0, 1] = -a * d2 + b * d0 * d1
    Q[:, 1, 0] = a * d2 + b * d0 * d1
    Q[:, 0, 2] = a * d1 + b * d0 * d2
    Q[:, 2, 0] = -a * d1 + b * d0 * d2
    Q[:, 1, 2] = -a * d0 + b * d1 * d2
    Q[:, 2, 1] = a * d0 + b * d1 * d2
    return Q @ R


def _distance(ell: float, p1: Array, R1: Array, p2: Array, R2: Array) -> Array:
    """sqrt(abs(p1 - p2)^2 + (ell * angle(R1^T R2))^2) for (M, 3) / (M, 3, 3) poses.

    Only the trace and the antisymmetric part of rel = R1^T R2 are needed:
    six entries and the trace, summed column by column (no einsum over 3x3).
    """
    a = [[R1[:, j, i] for i in range(3)] for j in range(3)]  # a[j][i] = R1[j, i]
    b = [[R2[:, j, k] for k in range(3)] for j in range(3)]

    def rel(i: int, k: int) -> Array:
        return a[0][i] * b[0][k] + a[1][i] * b[1][k] + a[2][i] * b[2][k]

    tr = rel(0, 0) + rel(1, 1) + rel(2, 2)
    s = np.sqrt((rel(2, 1) - rel(1, 2)) ** 2 + (rel(0, 2) - rel(2, 0)) ** 2 + (rel(1, 0) - rel(0, 1)) ** 2)
    ang = np.arctan2(s, tr - 1.0)
    dp = p1 - p2
    return np.sqrt(_dot(dp, dp) + (ell * ang) ** 2)


def _step_norm(ell: float, dx: Array) -> Array:
    return Pl.step_norm(dx[:, 0], dx[:, 1], dx[:, 2], dx[:, 3], dx[:, 4], dx[:, 5], ell)


def _wrap(a: Array) -> Array:
    return np.where((a > -math.pi) & (a <= math.pi), a, a - K.TWO_PI * np.floor((a + math.pi) / K.TWO_PI))


def _quat_b(R: Array) -> Array:
    """:func:`rotation.matrix_to_quat` of R (M, 3, 3) on whole columns, no per-branch masks (see _quat_cols)."""
    return _quat_cols(*(R[:, r, c] for r in range(3) for c in range(3))).T


def _quat_cols(r00: Array, r01: Array, r02: Array, r10: Array, r11: Array, r12: Array, r20: Array, r21: Array, r22: Array) -> Array:
    """Quaternions (4, M) (w, x, y, z) of the rotations given as nine (M,) columns, as matrix_to_quat.

    Same Shepperd branch per row (trace, r00, r11, r22: the largest, first on
    ties), same formulas, same normalisation and sign (w >= 0).  When every row
    takes the trace branch (rotations under 90 deg: the chosen poses) the other
    branches are not formed at all.
    """
    tr = r00 + r11 + r22
    first = (tr >= r00) & (tr >= r11) & (tr >= r22)
    a = r21 - r12
    b = r02 - r20
    c = r10 - r01
    out = np.empty((4, tr.shape[0]))
    if np.all(first):
        s = np.sqrt(1.0 + tr) * 2
        out[0] = 0.25 * s
        np.divide(a, s, out=out[1])
        np.divide(b, s, out=out[2])
        np.divide(c, s, out=out[3])
    else:
        # branch masks (np.where chains: np.choose is ~3x slower per element)
        b1 = ~first & (r00 >= r11) & (r00 >= r22)
        b2 = ~first & ~b1 & (r11 >= r22)
        b3 = ~(first | b1 | b2)

        def sel(x0: Array, x1: Array, x2: Array, x3: Array) -> Array:
            return np.where(b1, x1, np.where(b2, x2, np.where(b3, x3, x0)))

        s = np.sqrt(1.0 + sel(tr, r00 - r11 - r22, r11 - r00 - r22, r22 - r00 - r11)) * 2
        d = r01 + r10
        e = r02 + r20
        f = r12 + r21
        q4 = 0.25 * s
        a, b, c, d, e, f = a / s, b / s, c / s, d / s, e / s, f / s
        out[0] = sel(q4, a, b, c)
        out[1] = sel(a, q4, d, e)
        out[2] = sel(b, d, q4, f)
        out[3] = sel(c, e, f, q4)
    n = out[0] * out[0] + out[1] * out[1] + out[2] * out[2] + out[3] * out[3]
    np.sqrt(n, out=n)
    n[out[0] < 0.0] *= -1.0
    out /= n
    return out


# --------------------------------------------------------------------------- the measurement layout of a group


class _Layout:
    """Column layout of one sensor pattern: names, weights and where each column comes from."""

    def __init__(self, C: K.Consts, has_t1: Sequence[bool], has_t2: Sequence[bool], npass: int):
        self.has_t1 = list(has_t1)
        self.has_t2 = list(has_t2)
        self.npass = npass
        names = K.measurement_names(has_t1, has_t2, npass)
        self.enc_cols: list[tuple[int, int]] = [(i, kind) for i in range(6) if has_t1[i] for kind in ((1, 2) if has_t2[i] else (1,))]  # (leg, 1|2)
        self.names = names
        self.n = len(names)
        self.w = np.array([C.wL] * 6 + [C.wP] * npass + [C.wE] * len(self.enc_cols))
        self.index = {nm: k for k, nm in enumerate(names)}


def _measured(lay: _Layout, L: Array, P: Array, t1: Array, t2: Array) -> Array:
    cols = [L, P[:, : lay.npass]]
    for i, kind in lay.enc_cols:
        cols.append((t1 if kind == 1 else t2)[:, i : i + 1])
    return np.concatenate(cols, axis=1)


_ENC_KIND = {1: "t1", 2: "t2"}
"""_Layout.enc_cols' encoder code -> sensor kind."""


def _predict_T(C: K.Consts, lay: _Layout, pT: Array, RT: Array, jac: bool, only: Array | None = None) -> tuple[Array, Array | None]:
    """Component-major prediction: pT (3, M), RT (3, 3, M) -> pred (n, M) and J (6, n, M).

    J is parameter-major (J[a] is the contiguous (n, M) column a of every
    row's Jacobian), so the normal equations reduce contiguous blocks.

    Every operation is on a contiguous (M,) array with Python-float
    coefficients: much faster than einsum over small trailing axes.

    only (n,) bool, without jac: predict just those measurements; the other
    rows of pred are left untouched (the caller fills them).
    """
    M = pT.shape[1]
    n = lay.n
    pred = np.empty((n, M))
    if only is not None:
        need = [bool(x) for x in only]
        need_leg = need[: 6 + lay.npass]  # pts rows: the six legs, then the passive legs
        for c, (i, _k) in enumerate(lay.enc_cols):
            need_leg[i] = need_leg[i] or need[6 + lay.npass + c]  # an encoder needs its leg's vector
    else:
        need = need_leg = [True] * n
    J = np.empty((6, n, M)) if jac else None
    p = (pT[0], pT[1], pT[2])
    R = (RT[0, 0], RT[0, 1], RT[0, 2], RT[1, 0], RT[1, 1], RT[1, 2], RT[2, 0], RT[2, 1], RT[2, 2])
    legs = []
    pts = [(C.a[i], C.b[i]) for i in range(6)] + [(C.ap[k], C.bp[k]) for k in range(lay.npass)]
    for row, (a, b) in enumerate(pts):
        if not need_leg[row]:
            legs.append(None)
            continue
        d, q = SM.leg_vector(p, R, a, b)
        rho = SM.leg_length(d)
        pred[row] = rho
        if row < 6:
            legs.append((d, q, rho))
        if jac:
            J[:, row] = SM.pose_row(SM.length_gradient(d, rho), q)  # type: ignore[index]
    row = 6 + lay.npass
    for i, kind in lay.enc_cols:
        if not need[row]:
            row += 1
            continue
        d, q, rho = legs[i]  # type: ignore[misc]
        pred[row], g = SM.encoder(_ENC_KIND[kind], d, rho, C.u[i], C.v[i], C.w[i], jac)
        if jac:
            J[:, row] = SM.pose_row(g, q)  # type: ignore[index]
        row += 1
    return pred, J


def _predict(C: K.Consts, G: Geometry, lay: _Layout, p: Array, R: Array, jac: bool) -> tuple[Array, Array | None]:
    """Predicted readings (M, n) and, if jac, d(pred)/dx (M, n, 6) at poses p (M,3), R (M,3,3)."""
    pred, J = _predict_T(C, lay, np.ascontiguousarray(p.T), np.ascontiguousarray(R.transpose(1, 2, 0)), jac)
    return pred.T, (J.transpose(2, 1, 0) if J is not None else None)


def _weighted_residuals_T(lay: _Layout, measT: Array, predT: Array) -> Array:
    r = measT - predT
    ne = 6 + lay.npass
    for c, (i, kind) in enumerate(lay.enc_cols):
        if kind == 1:
            r[ne + c] = _wrap(r[ne + c])
    return r * lay.w[:, None]


def _weighted_residuals(lay: _Layout, meas: Array, pred: Array) -> Array:
    return _weighted_residuals_T(lay, meas.T, pred.T).T


def _chol_solve_T(N: list[list[Array]], g: list[Array]) -> tuple[Array, Array, list[list[Array]]]:
    """Component-major 6x6 Cholesky solve mirroring kernel.NormalEq.solve; returns (dx (6, M), ok, L)."""
    tol = 1e-14 * np.maximum.reduce([N[i][i] for i in range(6)])
    L: list[list[Array]] = [[None] * 6 for _ in range(6)]  # type: ignore[list-item]
    inv: list[Array] = [None] * 6  # type: ignore[list-item]
    ok = np.ones(tol.shape, dtype=bool)
    for j in range(6):
        s = N[j][j].copy()
        for k in range(j):
            s -= L[j][k] * L[j][k]
        ok &= s > tol
        d = np.sqrt(np.where(s > 0, s, 1.0))
        L[j][j] = d
        inv[j] = 1.0 / d
        for i in range(j + 1, 6):
            t = N[i][j].copy()
            for k in range(j):
                t -= L[i][k] * L[j][k]
            L[i][j] = t * inv[j]
    y: list[Array] = [None] * 6  # type: ignore[list-item]
    for i in range(6):
        t = g[i].copy()
        for k in range(i):
            t -= L[i][k] * y[k]
        y[i] = t * inv[i]
    x: list[Array] = [None] * 6  # type: ignore[list-item]
    for i in range(5, -1, -1):
        t = y[i].copy()
        for k in range(i + 1, 6):
            t -= L[k][i] * x[k]
        x[i] = t * inv[i]
    return np.array(x), ok, L


class _LinB:
    """Vectorised :class:`solving._Lin` over M candidate poses (component-major inside)."""

    def __init__(self, C: K.Consts, G: Geometry, lay: _Layout, meas: Array, p: Array, R: Array):
        self.p, self.R = p, R
        pT = np.ascontiguousarray(p.T)
        RT = np.ascontiguousarray(R.transpose(1, 2, 0))
        predT, JT = _predict_T(C, lay, pT, RT, True)
        resT = _weighted_residuals_T(lay, meas.T, predT)
        JT *= lay.w[None, :, None]  # type: ignore[operator]
        Jc = [JT[a] for a in range(6)]  # (n, M) each, contiguous
        N = [[None] * 6 for _ in range(6)]
        for a in range(6):
            for b in range(a + 1):
                N[a][b] = N[b][a] = np.einsum("nm,nm->m", Jc[a], Jc[b])
        g = [np.einsum("nm,nm->m", Jc[a], resT) for a in range(6)]
        dxT, self.ok, self.Lc = _chol_solve_T(N, g)  # type: ignore[arg-type]
        self.resT, self.JT = resT, JT
        self.res = resT.T
        self.J = JT.transpose(2, 1, 0)
        self.dx = dxT.T
        self.rr = np.einsum("nm,nm->m", resT, resT)
        gdx = sum(g[a] * dxT[a] for a in range(6))
        self.chi2_lin = np.where(self.ok, np.maximum(0.0, self.rr - gdx), self.rr)
        self.step = np.where(self.ok, Pl.step_norm(dxT[0], dxT[1], dxT[2], dxT[3], dxT[4], dxT[5], C.ell), np.inf)


def _diagnose_rows(C: K.Consts, lay: _Layout, meas: Array, p: Array, R: Array, rows: np.ndarray, tu: SolverTuning) -> np.ndarray:
    """Worst-sensor names (M,) object: :func:`.pipeline.diagnose` on each row flagged in `rows`, '' elsewhere.

    The diagnosis is written once, on one set: an inconsistent row is rare in
    a healthy log, and naming the same sensor as the single solve matters more
    than its speed.
    """
    out = np.full(meas.shape[0], "", dtype=object)
    for r in np.nonzero(rows)[0]:
        o = _obs_of(lay, meas[r])
        Rr = R[r]
        pt = (float(p[r, 0]), float(p[r, 1]), float(p[r, 2]))
        Rt = tuple(float(x) for x in Rr.reshape(9))
        out[r] = diagnose(C, o, pt, Rt, tu).worst  # type: ignore[arg-type]
    return out


def _obs_of(lay: _Layout, row: Array) -> K.Obs:
    """The kernel observation of one row of a layout's measurement matrix (its columns in layout order)."""
    ne = 6 + lay.npass
    angles: dict[int, list[float | None]] = {}
    for c, (i, kind) in enumerate(lay.enc_cols):
        angles.setdefault(i + 1, [None, None])[kind - 1] = float(row[ne + c])
    m = Measurement(tuple(float(x) for x in row[:6]), {k: (v[0], v[1]) for k, v in angles.items()}, tuple(float(x) for x in row[6:ne]))
    return K.Obs(m, lay.npass)


# --------------------------------------------------------------------------- closed forms (vectorised)


class _CF:
    """Vectorised closed-form output for M rows with up to nc candidates each."""

    def __init__(self, M: int, nc: int, n: int, poses: bool = True):
        # poses=False: the caller sets p and R itself (no NaN fill of arrays about to be replaced)
        self.p = np.full((M, nc, 3), np.nan) if poses else np.empty((0, nc, 3))
        self.R = np.full((M, nc, 3, 3), np.nan) if poses else np.empty((0, nc, 3, 3))
        self.valid = np.zeros((M, nc), dtype=bool)
        self.used = np.zeros((M, n), dtype=bool)
        self.condition = np.full(M, np.nan)
        self.fail = np.full(M, OK, dtype=np.int8)
        self.message = np.full(M, "", dtype=object)
        self.roots_p: Array | None = None  # three_angles: (M, slot, root, 3), both rotation roots per B_j
        self.roots_R: Array | None = None


def _root_condition(ratio: Array, fail: np.ndarray, msg: np.ndarray, why: Any) -> Array:
    """Condition 1 / sqrt(1 - ratio^2) of the root pairs acos(ratio) (inf at a double root); a live row
    above methods.ROOT_COND_LIMIT becomes DEGENERATE with the message why(row, condition)."""
    s = np.sqrt(np.maximum(0.0, 1.0 - ratio * ratio))
    with np.errstate(divide="ignore"):
        cond = np.where(s > 0, 1.0 / np.where(s > 0, s, 1.0), np.inf)
    dg = (cond > Mth.ROOT_COND_LIMIT) & (fail == OK)
    for r in np.nonzero(dg)[0]:
        msg[r] = why(r, cond[r])
    fail[dg] = DEGENERATE
    return cond  # type: ignore[no-any-return]


def _roots_b(C: K.Consts, pc: Mth.PairConsts, L: Array, Bi: Array, Bj: Array):  # type: ignore[no-untyped-def]
    """Vectorised :func:`methods._roots_about_axis`: returns p (M,2,3), R (M,2,3,3), k (M,), cond, fail, message."""
    M = Bi.shape[0]
    fail = np.full(M, OK, dtype=np.int8)
    msg = np.full(M, "", dtype=object)
    # component columns: e = unit(B_j - B_i), (g, h) = _perp_frame(e), Mid = (B_i + B_j) / 2
    ex, ey, ez = Bj[:, 0] - Bi[:, 0], Bj[:, 1] - Bi[:, 1], Bj[:, 2] - Bi[:, 2]
    Dm = np.sqrt(ex * ex + ey * ey + ez * ez)
    bad = Dm < Mth.SHARED_JOINT_TOL
    fail[bad] = DEGENERATE
    msg[bad] = "B_i and B_j coincide: the rotation axis B_iB_j is undefined"
    dn = np.where(bad, 1.0, Dm)
    ex, ey, ez = ex / dn, ey / dn, ez / dn
    aX, aY, aZ = np.abs(ex), np.abs(ey), np.abs(ez)
    c0_ = (aX <= aY) & (aX <= aZ)
    c1_ = ~c0_ & (aY <= aZ)
    kx, ky, kz = c0_.astype(float), c1_.astype(float), (~c0_ & ~c1_).astype(float)
    gx, gy, gz = ky * ez - kz * ey, kz * ex - kx * ez, kx * ey - ky * ex  # k x e (as np.cross)
    gn = np.sqrt(gx * gx + gy * gy + gz * gz)
    gx, gy, gz = gx / gn, gy / gn, gz / gn
    hx, hy, hz = ey * gz - ez * gy, ez * gx - ex * gz, ex * gy - ey * gx  # e x g
    mx, my, mz = (Bi[:, 0] + Bj[:, 0]) / 2, (Bi[:, 1] + Bj[:, 1]) / 2, (Bi[:, 2] + Bj[:, 2]) / 2
    no = len(pc.others)
    # other legs' quality per row, leg-major (no, M): every op on contiguous columns
    qual = np.full((no, M), -np.inf)
    Gs = np.zeros((no, M))
    Hs = np.zeros((no, M))
    ratios = np.zeros((no, M))
    chis = np.zeros(no)
    skipped = np.zeros(no, dtype=bool)
    worst_ratio = np.zeros(M)
    worst_leg = np.full(M, -1)
    ks = []
    for col, (k, al, be, ga, d2, chi) in enumerate(pc.others):
        ks.append(k)
        chis[col] = chi
        if d2 < 1e-12:
            skipped[col] = True
            continue
        akx, aky, akz = C.a[k]
        cx = mx + al * ex - akx
        cy = my + al * ey - aky
        cz = mz + al * ez - akz
        G_ = cx * gx + cy * gy + cz * gz
        H_ = cx * hx + cy * hy + cz * hz
        A = 2.0 * np.sqrt((G_ * G_ + H_ * H_) * d2)
        rho = L[:, k]
        c = rho * rho - (cx * cx + cy * cy + cz * cz) - d2
        okA = A > 0.0
        ratio = c / np.where(okA, A, 1.0)
        ar = np.abs(ratio)
        upd = okA & (ar > worst_ratio)
        worst_ratio = np.where(upd, ar, worst_ratio)
        worst_leg = np.where(upd, k, worst_leg)
        valid = okA & (ar <= 1.0)
        qual[col] = np.where(valid, (1.0 - ratio * ratio) * A * A / (rho * rho), -np.inf)
        Gs[col], Hs[col], ratios[col] = G_, H_, ratio
    best = np.argmax(qual, axis=0)
    ar_ = np.arange(M)
    anyv = np.isfinite(qual[best, ar_])
    nosol = ~anyv & (worst_ratio > 1.0 + Mth.ROOT_SLACK) & (fail == OK)
    for r in np.nonzero(nosol)[0]:
        msg[r] = f"no rotation about B_iB_j fits: leg {worst_leg[r] + 1} length cannot be reached (|c|/sqrt(a^2+b^2) = {worst_ratio[r]:.6g})"
    fail[nosol] = NO_SOLUTION
    tang = ~anyv & ~nosol & (fail == OK)
    fail[tang] = DEGENERATE
    msg[tang] = "every other leg is tangent (double root): the rotation about B_iB_j is ill-conditioned"
    ratio = ratios[best, ar_]
    # the angle base only for the chosen leg (one arctan2 instead of one per leg)
    base = np.where(skipped[best], 0.0, np.arctan2(Hs[best, ar_], Gs[best, ar_]) - chis[best])
    cond = _root_condition(ratio, fail, msg, lambda r, c: f"the two roots about B_iB_j coincide (condition {c:.3g})")
    half = np.arccos(np.clip(ratio, -1.0, 1.0))
    # R = [e, E2, E3] [f; g; h] with E2 = cos(phi) g + sin(phi) h, E3 = cos(phi) h - sin(phi) g, per element:
    # R_rc = e_r f_c + cos(phi) (g_r g_c + h_r h_c) + sin(phi) (h_r g_c - g_r h_c); p = Mid - R m.
    (f0, f1, f2), (g0, g1, g2), (h0, h1, h2) = pc.f, pc.g, pc.h
    fc, gc, hc = (f0, f1, f2), (g0, g1, g2), (h0, h1, h2)
    m0, m1, m2 = pc.m
    fm, gm, hm = f0 * m0 + f1 * m1 + f2 * m2, g0 * m0 + g1 * m1 + g2 * m2, h0 * m0 + h1 * m1 + h2 * m2
    er, gr, hr = (ex, ey, ez), (gx, gy, gz), (hx, hy, hz)
    cosT = [[gr[r] * gc[c] + hr[r] * hc[c] for c in range(3)] for r in range(3)]
    sinT = [[hr[r] * gc[c] - gr[r] * hc[c] for c in range(3)] for r in range(3)]
    P = np.empty((M, 2, 3))
    RR = np.empty((M, 2, 3, 3))
    mid = (mx, my, mz)
    p0 = [mid[r] - fm * er[r] for r in range(3)]
    pcos = [gm * gr[r] + hm * hr[r] for r in range(3)]
    psin = [gm * hr[r] - hm * gr[r] for r in range(3)]
    for slot, sign in enumerate((1.0, -1.0)):
        phi = base + sign * half
        cp, sp = np.cos(phi), np.sin(phi)
        for r in range(3):
            for c in range(3):
                RR[:, slot, r, c] = er[r] * fc[c] + cp * cosT[r][c] + sp * sinT[r][c]
            P[:, slot, r] = p0[r] - cp * pcos[r] - sp * psin[r]
    k_arr = np.array(ks)[best]
    return P, RR, k_arr, cond, fail, msg


def _cf_four(C: K.Consts, G: Geometry, lay: _Layout, L: Array, t1: Array, t2: Array, P: Array, legs: Sequence[int]) -> _CF:
    i, j = legs
    M = L.shape[0]
    out = _CF(M, 2, lay.n, poses=False)
    pc = Mth.pair_consts(C, i, j)
    if pc.shared:
        out.fail[:] = DEGENERATE
        out.condition[:] = np.inf
        out.message[:] = f"legs {i + 1} and {j + 1} share a platform joint: B{i + 1}B{j + 1} does not fix the rotation axis"
        out.p, out.R = np.full((M, 2, 3), np.nan), np.full((M, 2, 3, 3), np.nan)
        return out
    Bi = _leg_point(C, i, L[:, i], t1[:, i], t2[:, i])
    Bj = _leg_point(C, j, L[:, j], t1[:, j], t2[:, j])
    p, R, k, cond, fail, msg = _roots_b(C, pc, L, Bi, Bj)
    out.p, out.R = p, R
    out.fail, out.message = fail, msg
    ok = fail == OK
    out.valid[ok] = True
    out.condition = np.where(ok | np.isfinite(cond), cond, np.nan)
    out.condition[(fail != OK) & ~((fail == DEGENERATE) & (cond > Mth.ROOT_COND_LIMIT))] = np.nan
    for nm in Mth.used_names((i, j), (i, j)):
        out.used[:, lay.index[nm]] = True
    out.used[np.arange(M), k] = True
    return out


def _cf_six(C: K.Consts, G: Geometry, lay: _Layout, L: Array, t1: Array, t2: Array, P: Array, legs: Sequence[int]) -> _CF:
    i, j, k = legs
    M = L.shape[0]
    out = _CF(M, 1, lay.n)
    bi, bj, bk = (np.array(C.b[x]) for x in (i, j, k))
    f1 = bj - bi
    nf = np.cross(f1, bk - bi)
    area2 = float(np.linalg.norm(nf))
    if np.linalg.norm(f1) < Mth.SHARED_JOINT_TOL or area2 < Mth.SHARED_JOINT_TOL**2 * 1e3 or area2 < 1e-9 * C.ell * C.ell:
        out.fail[:] = DEGENERATE
        out.condition[:] = np.inf
        out.message[:] = f"platform joints of legs {i + 1}, {j + 1}, {k + 1} are shared or collinear: three points do not fix the pose"
        return out
    Bs = [_leg_point(C, x, L[:, x], t1[:, x], t2[:, x]) for x in (i, j, k)]
    e1 = Bs[1] - Bs[0]
    ne = np.cross(e1, Bs[2] - Bs[0])
    bad = (np.sqrt(_dot(e1, e1)) < Mth.SHARED_JOINT_TOL) | (np.sqrt(_dot(ne, ne)) < 1e-12)
    E1, E3 = _unit(e1), _unit(ne)
    E2 = np.cross(E3, E1)
    F1, F3 = f1 / np.linalg.norm(f1), nf / area2
    F2 = np.cross(F3, F1)
    R = np.stack([E1, E2, E3], axis=2) @ np.stack([F1, F2, F3], axis=0)
    cb = (Bs[0] + Bs[1] + Bs[2]) / 3
    cp = (bi + bj + bk) / 3
    p = cb - R @ cp
    out.p[:, 0], out.R[:, 0] = p, R
    out.valid[:, 0] = ~bad
    out.fail[bad] = DEGENERATE
    out.message[bad] = "measured joints B are collinear"
    out.condition[:] = np.where(bad, np.inf, C.ell * C.ell / area2)
    for x in (i, j, k):
        for nm in Mth.used_names((x,), (x,)):
            out.used[:, lay.index[nm]] = True
    return out


def _length_misfit_b(C: K.Consts, G: Geometry, L: Array, p: Array, R: Array, skip: Array) -> Array:
    e2 = (SM.leg_lengths(G.A, G.B, p, R) - L) ** 2
    e2[skip] = 0.0
    return e2.sum(axis=1)


def _cf_three(C: K.Consts, G: Geometry, lay: _Layout, L: Array, t1: Array, t2: Array, P: Array, legs: Sequence[int]) -> _CF:
    i, j = legs
    M = L.shape[0]
    out = _CF(M, 2, lay.n)
    pc = Mth.pair_consts(C, i, j)
    if pc.shared:
        out.fail[:] = DEGENERATE
        out.condition[:] = np.inf
        out.message[:] = f"legs {i + 1} and {j + 1} share a platform joint"
        return out
    Bi = _leg_point(C, i, L[:, i], t1[:, i], t2[:, i])
    u, v, w, a = (np.array(x) for x in (C.u[j], C.v[j], C.w[j], C.a[j]))
    c1, s1 = np.cos(t1[:, j])[:, None], np.sin(t1[:, j])[:, None]
    wp = c1 * w - s1 * v
    q = a - Bi
    rho = L[:, j]
    qw, qu = _dot(q, wp), _dot(q, u)
    A = np.hypot(qw, qu)
    c = (pc.D * pc.D - _dot(q, q) - rho * rho) / (2.0 * rho)
    fail = out.fail
    msg = out.message
    zero = A <= 0.0
    fail[zero] = DEGENERATE
    msg[zero] = f"the circle of B{j + 1} is centred on B{i + 1}"
    ratio = c / np.where(zero, 1.0, A)
    far = (np.abs(ratio) > 1.0 + Mth.ROOT_SLACK) & (fail == OK)
    for r in np.nonzero(far)[0]:
        msg[r] = f"the circle of B{j + 1} does not meet the sphere about B{i + 1} (|c|/A = {abs(ratio[r]):.6g})"
    fail[far] = NO_SOLUTION
    ratio = np.clip(ratio, -1.0, 1.0)
    cond_cs = _root_condition(ratio, fail, msg, lambda r, c: f"the circle of B{j + 1} is tangent to the sphere about B{i + 1} (condition {c:.3g})")
    out.condition = np.where(zero, np.inf, np.where(far, np.nan, cond_cs))
    base = np.arctan2(qu, qw)
    half = np.arccos(ratio)
    conds = [cond_cs]
    sub_fail, sub_msg = [], []
    roots_p = np.full((M, 2, 2, 3), np.nan)
    roots_R = np.full((M, 2, 2, 3, 3), np.nan)
    for slot, sign in enumerate((1.0, -1.0)):
        tt = base + sign * half
        s2, c2 = np.sin(tt)[:, None], np.cos(tt)[:, None]
        Bj = a + rho[:, None] * (s2 * u + c2 * wp)
        p, R, k, cond, f2, m2 = _roots_b(C, pc, L, Bi, Bj)
        good = (f2 == OK) & (fail == OK)
        sub_fail.append(f2)
        sub_msg.append(m2)
        conds.append(np.where(good, cond, -np.inf))
        skip = np.zeros((M, 6), dtype=bool)
        skip[:, [i, j]] = True
        skip[np.arange(M), k] = True
        m0 = _length_misfit_b(C, G, L, p[:, 0], R[:, 0], skip)
        m1 = _length_misfit_b(C, G, L, p[:, 1], R[:, 1], skip)
        pick = np.where(m1 < m0, 1, 0)
        out.p[:, slot] = p[np.arange(M), pick]
        out.R[:, slot] = R[np.arange(M), pick]
        roots_p[:, slot], roots_R[:, slot] = p, R
        out.valid[:, slot] = good
        out.used[np.nonzero(good)[0], k[good]] = True
    # compact: a row whose first root failed but second succeeded has its candidate in slot 0
    shift = ~out.valid[:, 0] & out.valid[:, 1]
    out.p[shift, 0], out.R[shift, 0] = out.p[shift, 1], out.R[shift, 1]
    roots_p[shift, 0], roots_R[shift, 0] = roots_p[shift, 1], roots_R[shift, 1]
    out.roots_p, out.roots_R = roots_p, roots_R
    out.valid[shift, 0], out.valid[shift, 1] = True, False
    none = (fail == OK) & ~out.valid[:, 0]
    # like the single form, report the failure of the last root tried
    fail[none] = sub_fail[1][none]
    for r in np.nonzero(none)[0]:
        msg[r] = sub_msg[1][r]
    ok = fail == OK
    cmax = np.max(np.stack(conds, axis=1), axis=1)
    out.condition = np.where(ok, cmax, out.condition)
    out.condition[none] = np.nan
    for nm in Mth.used_names((i, j), (i,), (j,)):
        out.used[:, lay.index[nm]] = True
    return out


def _cf_passive(C: K.Consts, G: Geometry, lay: _Layout, L: Array, t1: Array, t2: Array, P: Array, legs: Sequence[int] = ()) -> _CF:
    M = L.shape[0]
    out = _CF(M, 1, lay.n)
    pc = Mth.passive_consts(C)
    if pc.inverse is None:
        out.fail[:] = DEGENERATE
        out.condition[:] = pc.condition
        out.message[:] = pc.reason
        return out
    rho = np.concatenate([L, P[:, :3]], axis=1)
    rhs = rho * rho - np.array(pc.c0)
    x = rhs @ np.array(pc.inverse).T
    cx, cy, qx, qy, r11, r12, r21, r22, cc = x.T
    cz2 = cc - cx * cx - cy * cy
    scale = np.maximum(cc, 1e-12)
    low = cz2 <= 1e-12 * scale
    neg = low & (cz2 < -1e-6 * scale)
    for r in np.nonzero(neg)[0]:
        out.message[r] = f"|c|^2 < c_x^2 + c_y^2 ({cz2[r]:.3g} m^2): the lengths fit no pose"
    out.fail[neg] = NO_SOLUTION
    zz = low & ~neg
    out.fail[zz] = DEGENERATE
    out.message[zz] = "the platform origin is in the base plane (c_z = 0): the two mirror poses merge"
    cz = np.sqrt(np.where(low, 1.0, cz2))
    r31 = (qx - r11 * cx - r21 * cy) / cz
    r32 = (qy - r12 * cx - r22 * cy) / cz
    c1 = np.stack([r11, r21, r31], axis=1)
    c2 = np.stack([r12, r22, r32], axis=1)
    n1, n2 = np.sqrt(_dot(c1, c1)), np.sqrt(_dot(c2, c2))
    tiny = ~low & ((n1 < 1e-6) | (n2 < 1e-6))
    out.fail[tiny] = NO_SOLUTION
    out.message[tiny] = "the linear solve gives no rotation"
    c1 = c1 / np.where(n1 > 0, n1, 1.0)[:, None]
    c2 = c2 / np.where(n2 > 0, n2, 1.0)[:, None]
    err = (_dot(c1, c2) / 2)[:, None]
    x1 = _unit(c1 - err * c2)
    x2 = _unit(c2 - err * c1)
    x3 = np.cross(x1, x2)
    out.R[:, 0] = np.stack([x1, x2, x3], axis=2)
    out.p[:, 0] = np.stack([cx, cy, cz], axis=1)
    out.valid[:, 0] = out.fail == OK
    out.condition[:] = pc.condition
    out.used[:, : 6 + min(3, lay.npass)] = True
    return out


# --------------------------------------------------------------------------- selection and refinement


def _select_b(C: K.Consts, G: Geometry, lay: _Layout, meas: Array, cf: _CF, refine: bool, max_iter: int, tol: float, res_out: Array | None, tu: SolverTuning) -> dict[str, Array]:
    """Vectorised :func:`solving.select` for the rows of cf without a failure."""
    rows = np.nonzero(cf.fail == OK)[0]
    M = rows.size
    nvalid = _rows(cf.valid, rows).sum(axis=1)
    ell = C.ell
    dof = lay.n - 6
    T = tu.threshold(dof)
    max_move = tu.max_move
    meas_r = _rows(meas, rows)
    n = lay.n
    slots_p = _rows(cf.p, rows)
    slots_R = _rows(cf.R, rows)

    def blank(m: int) -> dict[str, Any]:
        return {"res": np.zeros((m, n)), "dx": np.zeros((m, 6)), "ok": np.zeros(m, dtype=bool), "rr": np.full(m, np.inf),
                "chi2": np.full(m, np.inf), "step": np.full(m, np.inf), "g": np.zeros(m, dtype=bool)}  # fmt: skip

    def lin_into(d: dict[str, Any], where: np.ndarray, sel: np.ndarray, p: Array, R: Array) -> None:
        """Linearise poses p, R (rows sel of this chunk) into d at positions `where`."""
        if where.size == 0:
            return
        lb = _LinB(C, G, lay, meas_r[sel], p, R)
        d["res"][where], d["dx"][where], d["ok"][where] = lb.res, lb.dx, lb.ok
        d["rr"][where], d["chi2"][where], d["step"][where] = lb.rr, lb.chi2_lin, lb.step

    def pair_eval(sel: np.ndarray, pa: Array, Ra: Array, pb: Array, Rb: Array, ensure_one: bool = True) -> tuple[dict[str, Any], dict[str, Any]]:
        """solving._gated on two candidates per row (rows sel): gate, then linearise only the kept ones.

        A gated candidate is stored as its raw score: rr = chi2 = masked raw cost, step = inf, ok = False."""
        m = sel.size
        meas_t = _rows(meas_r, sel)
        rsel = _rows(rows, sel)
        lim_l, lim_e = tu.gate_limits(_rows(cf.condition, rsel), _colreduce(np.maximum, meas_t, 6), 1.0 / C.wL, 1.0 / C.wE)
        # component-major: rows = measurements, columns = the m candidates a, then the m candidates b;
        # limits on the weighted residuals
        lim = np.empty((n, m))
        for k in range(n):
            lim[k] = (lim_l if k < 6 + lay.npass else lim_e) * lay.w[k]
        usedT = _rows(cf.used, rsel).T
        lim[usedT] = np.inf
        pT = np.concatenate([pa.T, pb.T], axis=1)
        RT = np.concatenate([Ra.transpose(1, 2, 0), Rb.transpose(1, 2, 0)], axis=2)
        measT = meas_t.T
        # only the measurements some row did not use enter the gate and the raw score (as solving._gated)
        only = ~np.all(usedT, axis=1)
        meas2 = np.concatenate([measT, measT], axis=1)
        predT = _predict_T(C, lay, pT, RT, False, only=only)[0]
        predT[~only] = meas2[~only]  # residual exactly 0: masked anyway
        rT = _weighted_residuals_T(lay, meas2, predT)
        gated = np.any(np.abs(rT) > np.concatenate([lim, lim], axis=1), axis=0)
        ga, gb = gated[:m], gated[m:]
        rT *= ~np.concatenate([usedT, usedT], axis=1)  # a gated candidate is scored on the measurements the closed form did not use
        rr2 = np.einsum("nm,nm->m", rT, rT)
        rra, rrb = rr2[:m], rr2[m:]
        ra, rb = rT[:, :m].T, rT[:, m:].T
        if ensure_one:
            both = ga & gb
            sec = Pl.second_better(rra, rrb)  # the best raw one (first on ties) is linearised
            ga = np.where(both, sec, ga)
            gb = np.where(both, ~sec, gb)
        da, db = blank(m), blank(m)
        ka, kb = np.nonzero(~ga)[0], np.nonzero(~gb)[0]
        if ka.size + kb.size:
            # one linearisation pass over the kept candidates of both slots
            lb = _LinB(C, G, lay, meas_t[np.concatenate([ka, kb])], np.concatenate([pa[ka], pb[kb]]), np.concatenate([Ra[ka], Rb[kb]]))
            for d, k_, part in ((da, ka, slice(0, ka.size)), (db, kb, slice(ka.size, None))):
                d["res"][k_], d["dx"][k_], d["ok"][k_] = lb.res[part], lb.dx[part], lb.ok[part]
                d["rr"][k_], d["chi2"][k_], d["step"][k_] = lb.rr[part], lb.chi2_lin[part], lb.step[part]
        for d, g_, r_, rr_ in ((da, ga, ra, rra), (db, gb, rb, rrb)):
            gi = np.nonzero(g_)[0]
            d["res"][gi], d["rr"][gi], d["chi2"][gi], d["g"][gi] = r_[gi], rr_[gi], rr_[gi], True
        return da, db

    def take(dst: dict[str, Any], src: dict[str, Any], at: np.ndarray, mask: np.ndarray | None = None) -> None:
        for key in dst:
            dst[key][at] = src[key] if mask is None else src[key][mask]

    two = nvalid >= 2
    t = np.nonzero(two)[0]
    u = np.nonzero(~two)[0]
    slot_data = [blank(M), blank(M)]
    if cf.roots_p is not None:
        pose_p = np.full((M, 2, 3), np.nan)
        pose_R = np.full((M, 2, 3, 3), np.nan)
    else:
        pose_p, pose_R = slots_p, slots_R  # read only below
    if cf.roots_p is not None:
        # three_angles: per B_j point keep the rotation root with the better weighted score (solving._pick_root)
        rp, rR = cf.roots_p[rows], cf.roots_R[rows]
        for s in (0, 1):
            vs = np.nonzero(cf.valid[rows, s])[0]
            if vs.size == 0:
                continue
            A, B = pair_eval(vs, rp[vs, s, 0], rR[vs, s, 0], rp[vs, s, 1], rR[vs, s, 1], ensure_one=False)
            rad = Pl.branch_radius(_distance(ell, rp[vs, s, 0], rR[vs, s, 0], rp[vs, s, 1], rR[vs, s, 1]), max_move)
            s0 = Pl.score(A["rr"], A["chi2"], A["step"], rad)
            s1 = Pl.score(B["rr"], B["chi2"], B["step"], rad)
            second = Pl.second_better(s0, s1)
            chosen = {key: np.where(second.reshape((-1,) + (1,) * (A[key].ndim - 1)), B[key], A[key]) for key in A}
            take(slot_data[s], chosen, vs)
            pose_p[vs, s] = np.where(second[:, None], rp[vs, s, 1], rp[vs, s, 0])
            pose_R[vs, s] = np.where(second[:, None, None], rR[vs, s, 1], rR[vs, s, 0])
        # every root far off (a faulty sensor): linearise the best raw one so that it can be refined
        g0 = slot_data[0]["g"] | ~cf.valid[rows, 0]
        g1 = slot_data[1]["g"] | ~cf.valid[rows, 1]
        allg = np.nonzero(g0 & g1)[0]
        if allg.size:
            rr0 = np.where(cf.valid[rows[allg], 0], slot_data[0]["rr"][allg], np.inf)
            rr1 = np.where(cf.valid[rows[allg], 1], slot_data[1]["rr"][allg], np.inf)
            s_best = np.where(Pl.second_better(rr0, rr1), 1, 0)
            for s in (0, 1):
                at = allg[s_best == s]
                lin_into(slot_data[s], at, at, pose_p[at, s], pose_R[at, s])
                slot_data[s]["g"][at] = False
    else:
        if t.size:
            if t.size == M:
                slot_data = list(pair_eval(t, slots_p[:, 0], slots_R[:, 0], slots_p[:, 1], slots_R[:, 1]))
            else:
                A, B = pair_eval(t, slots_p[t, 0], slots_R[t, 0], slots_p[t, 1], slots_R[t, 1])
                take(slot_data[0], A, t)
                take(slot_data[1], B, t)
        lin_into(slot_data[0], u, u, slots_p[u, 0], slots_R[u, 0])
    A, B = slot_data
    ambiguous = np.zeros(M, dtype=bool)
    radius = np.full(M, max_move)
    # radius = min(MAX_MOVE, dist / 2) is only compared with step sizes; abs(dp) <= dist, so
    # min(MAX_MOVE, abs(dp) / 2) is a lower bound, and the rotation part of dist is computed
    # only for rows where a comparison is not already decided by that bound (rad_exact False)
    rad_exact = np.ones(M, dtype=bool)
    pick = np.zeros(M, dtype=bool)  # best is slot 1
    alt_p = np.full((M, 3), np.nan)
    alt_R = np.full((M, 3, 3), np.nan)
    if t.size:
        if t.size == M:  # every row has two candidates: views, no gather
            pa, Ra, pb, Rb = pose_p[:, 0], pose_R[:, 0], pose_p[:, 1], pose_R[:, 1]
        else:
            pa, Ra, pb, Rb = pose_p[t, 0], pose_R[t, 0], pose_p[t, 1], pose_R[t, 1]
        dpx, dpy, dpz = pa[:, 0] - pb[:, 0], pa[:, 1] - pb[:, 1], pa[:, 2] - pb[:, 2]
        rad = Pl.branch_radius(np.sqrt(dpx * dpx + dpy * dpy + dpz * dpz), max_move)
        exact = ~(rad < max_move)  # capped by the position alone (or NaN: stays NaN either way)
        stA, stB = A["step"][t], B["step"][t]
        need = ~exact & ((np.isfinite(stA) & (stA > rad)) | (np.isfinite(stB) & (stB > rad)))
        if np.any(need):
            ni = np.nonzero(need)[0]
            rad[ni] = Pl.branch_radius(_distance(ell, pa[ni], Ra[ni], pb[ni], Rb[ni]), max_move)
            exact[ni] = True
        sa = Pl.score(A["rr"][t], A["chi2"][t], stA, rad)
        sb = Pl.score(B["rr"][t], B["chi2"][t], stB, rad)
        pick_b = Pl.second_better(sa, sb)
        pick[t] = pick_b
        radius[t] = rad
        rad_exact[t] = exact
        runner = np.where(pick_b, sa, sb)
        ambiguous[t] = Pl.ambiguous(runner, dof, T)
        alt_p[t] = np.where(pick_b[:, None], pa, pb)
        alt_R[t] = np.where(pick_b[:, None, None], Ra, Rb)
    # the best candidate's data
    slot = pick.astype(np.intp)
    bp = pose_p[np.arange(M), slot]
    bR = pose_R[np.arange(M), slot]
    sel1 = pick[:, None]
    b_res = np.where(sel1, B["res"], A["res"])
    b_dx = np.where(sel1, B["dx"], A["dx"])
    b_ok = np.where(pick, B["ok"], A["ok"])
    b_chi2 = np.where(pick, B["chi2"], A["chi2"])
    b_lin = ~np.where(pick, B["g"], A["g"])
    has_dx = b_ok & b_lin
    res_final = None
    if refine:
        p, R = bp.copy(), bR.copy()
        its = np.zeros(M, dtype=np.int64)
        kept = np.ones(M, dtype=bool)
        rho_min = Pl.refine_scale(_colreduce(np.minimum, meas_r, 6))
        acc = np.zeros(M)  # sum of step norms: an upper bound of the distance moved (as solving._refine)
        active = has_dx.copy()
        dx = b_dx.copy()
        skipped = ~has_dx
        for _ in range(max_iter):
            a = np.nonzero(active)[0]
            if a.size == 0:
                break
            dxa = _rows(dx, a)
            pn = _rows(p, a) + dxa[:, :3]
            Rn = _rotate_left(dxa[:, 3:], _rows(R, a))
            its[a] += 1
            s = _step_norm(ell, dxa)
            acc[a] += s
            rad_a = _rows(radius, a)
            # the distance moved is at most acc: only rows past their radius on that bound need it
            far = np.nonzero(_rows(acc, a) > rad_a)[0]
            lb = far[~rad_exact[a[far]]]
            if lb.size:  # past the lower bound of the radius: the exact radius decides
                al_ = a[lb]
                radius[al_] = Pl.branch_radius(_distance(ell, pose_p[al_, 0], pose_R[al_, 0], pose_p[al_, 1], pose_R[al_, 1]), max_move)
                rad_exact[al_] = True
                rad_a = _rows(radius, a)
                far = np.nonzero(_rows(acc, a) > rad_a)[0]
            moved = np.zeros(a.size)  # (0: the sum of the steps, its upper bound, is within the radius)
            if far.size:
                af = a[far]
                moved[far] = _distance(ell, bp[af], bR[af], pn[far], Rn[far])
            left = Pl.left_branch(s, moved, rad_a)
            p[a], R[a] = pn, Rn
            la_ = a[left]
            kept[la_] = False
            p[la_], R[la_] = bp[la_], bR[la_]
            stop = left | Pl.refine_converged(s, _rows(rho_min, a), tol)
            active[a[stop]] = False
            cont = a[~stop]
            if cont.size and _ < max_iter - 1:
                nl = _LinB(C, G, lay, meas_r[cont], p[cont], R[cont])
                dx[cont] = nl.dx
                # a singular system mid-way keeps the current pose (as the single form)
                active[cont[~nl.ok]] = False
        kept &= ~skipped
        its = np.where(skipped, 0, its)
        res_final = _weighted_residuals(lay, meas_r, _predict(C, G, lay, p, R, False)[0])
        chi2 = _dot(res_final, res_final)
        incons = Pl.inconsistent(chi2, dof, T)
        worst = _diagnose_rows(C, lay, meas_r, p, R, incons, tu)
    else:
        p, R = bp, bR
        its = np.zeros(M, dtype=np.int64)
        kept = np.zeros(M, dtype=bool)
        chi2 = b_chi2
        incons = Pl.inconsistent(chi2, dof, T)
        worst = _diagnose_rows(C, lay, meas_r, bp, bR, incons, tu)
        res_final = b_res
    if res_out is not None:
        phys = res_final / lay.w
        if not refine:
            used_best = cf.used[rows]
            phys = np.where(used_best, np.nan, phys)
        res_out[rows] = phys
    status = np.where(incons, INCONSISTENT, np.where(ambiguous, AMBIGUOUS, UNIQUE)).astype(np.int8)
    cost = Pl.cost(chi2, dof)
    return {
        "rows": rows, "p": p, "R": R, "status": status, "cost": cost, "iterations": its, "refined": kept,
        "worst": worst, "n_candidates": nvalid, "alt_p": alt_p, "alt_R": alt_R,
    }  # fmt: skip


# --------------------------------------------------------------------------- four_angles fast path
#
# The throughput path of issue #2 (>= 1 M poses/s): the whole four_angles
# pipeline of one chunk (closed form -> gate -> linearise -> score -> refine)
# on component-major float64 columns, one contiguous (M,) array per component
# of p, R, J, N.  Every row that would leave the common case (a closed-form
# failure, an exact branch radius needed, a faulty / inconsistent row, a
# rank-deficient system, a non-finite step) is flagged `irregular` and solved
# again by the general path above, so the fast path only has to be right on
# the rows it keeps.  The differences to the general path are in the order of
# floating-point operations only (round-off, ~1e-16 relative):
# - cos/sin of the encoder angles from tan(t / 2) (numpy's float64 tan is
#   vectorised, its sin/cos are not: ~5x slower per element);
# - the two rotation roots phi = base +- acos(ratio) from the angle-sum
#   identities (no atan2 / acos / sin / cos at all);
# - the sensor weights folded into the Jacobian rows as they are formed;
# - the root-pair quality of each other leg as (A^2 - c^2) / rho^2 (the same
#   number as (1 - ratio^2) A^2 / rho^2 without a sqrt per leg).
# The six legs (and the four other legs of the gate, both candidates) are
# stacked on a leading axis, so one numpy call covers 6K elements: fewer,
# longer calls (less interpreter time per row, and long enough for a second
# thread to compute while one holds the GIL).  Large temporaries are freed
# (`del`) as soon as they are used: the allocator then hands the same,
# cache-warm memory to the next one (measured: ~15 % faster per row).
# Refinement: one Gauss-Newton step per chunk; the rows that want more
# (~8 % on noisy data) are collected over all chunks and continued together
# (_fast_more), instead of one small, overhead-bound pass per chunk.

_POSE = 12
"""Rows of a component-major pose block X (12, M): px, py, pz, then R row-major."""


def _fast_ok(C: K.Consts, lay: _Layout, i: int, j: int) -> bool:
    """Whether the fast path applies: exactly the four encoders of legs i, j, no passive legs, a usable pair."""
    if lay.npass or lay.enc_cols != [(i, 1), (i, 2), (j, 1), (j, 2)]:
        return False
    pc = Mth.pair_consts(C, i, j)
    return not pc.shared and all(o[4] >= 1e-12 for o in pc.others)


def _cs_half(t: Array) -> tuple[Array, Array]:
    """(cos t, sin t) from u = tan(t / 2): cos = (1 - u^2) / (1 + u^2), sin = 2 u / (1 + u^2)."""
    u = np.tan(0.5 * t)
    u2 = u * u
    inv = 1.0 / (1.0 + u2)
    return (1.0 - u2) * inv, (2.0 * inv) * u


def _leg_point_f(C: K.Consts, i: int, rho: Array, t1: Array, t2: Array) -> tuple[Array, Array, Array]:
    """B_i = a_i + rho n(t1, t2) as three (M,) columns (kernel.leg_point)."""
    (ux, uy, uz), (vx, vy, vz), (wx, wy, wz), (ax, ay, az) = C.u[i], C.v[i], C.w[i], C.a[i]
    c1, s1 = _cs_half(t1)
    c2, s2 = _cs_half(t2)
    k = rho * c2
    m = rho * s2
    kc, ks = k * c1, k * s1
    return ax + m * ux + kc * wx - ks * vx, ay + m * uy + kc * wy - ks * vy, az + m * uz + kc * wz - ks * vz


class _FastConsts:
    """Per (geometry, pair i, j) constants of the fast path as broadcastable float64 columns."""

    def __init__(self, C: K.Consts, i: int, j: int):
        self.i, self.j = i, j
        self.pc = pc = Mth.pair_consts(C, i, j)
        col = lambda vals: np.array(vals, dtype=float).T.reshape(3, -1, 1)
        self.A, self.B = col(C.a), col(C.b)  # (3, 6, 1)
        self.U, self.V, self.W = col([C.u[i], C.u[j]]), col([C.v[i], C.v[j]]), col([C.w[i], C.w[j]])  # (3, 2, 1)
        ks = [o[0] for o in pc.others]
        self.ks = np.array(ks)
        self.Ak = col([C.a[k] for k in ks])  # (3, no, 1) the other legs' base joints
        self.Bk = self.B[:, ks]
        self.Ak4 = self.Ak[:, :, :, None]  # (3, no, 1, 1) against (2, M) candidate pairs
        self.Bk4 = self.Bk[:, :, :, None]
        self.al = np.array([[o[1]] for o in pc.others])  # (no, 1)
        self.d2 = np.array([[o[4]] for o in pc.others])
        self.cchi = np.array([math.cos(o[5]) for o in pc.others])
        self.schi = np.array([math.sin(o[5]) for o in pc.others])
        self.legs = [i, j]


def _fast_consts(C: K.Consts, i: int, j: int) -> _FastConsts:
    key = ("batch_fast", i, j)
    fc = C.extra.get(key)
    if fc is None:
        fc = C.extra[key] = _FastConsts(C, i, j)
    return fc


_UP = (0, 6, 11, 15, 18, 20)
"""Row offsets of the packed upper triangle of a 6x6 normal matrix (21 entries)."""


def _chol6(N: Array, g: Array) -> tuple[Array, Array]:
    """Component-major 6x6 Cholesky solve N x = g for K systems at once: x (6, K), ok (K,).

    N (21, K): the upper triangle packed by rows, N[a, b] (b >= a) = N[_UP[a] + b - a].  Same
    algorithm, order of operations and singularity test as _chol_solve_T /
    kernel.NormalEq.solve (a pivot <= 1e-14 x the largest diagonal entry: not
    ok), written as in-place whole-column operations with one scratch column
    (no temporaries, no copies of the factor).
    """
    K_ = N.shape[1]
    dg = [N[_UP[a]] for a in range(6)]
    tol = np.maximum(np.maximum(np.maximum(dg[0], dg[1]), np.maximum(dg[2], dg[3])), np.maximum(dg[4], dg[5]))
    tol *= 1e-14
    Lc = np.empty((6, 6, K_))  # Lc[i, j] = L[i, j], lower triangle
    inv = np.empty((6, K_))
    ok = np.ones(K_, dtype=bool)
    tmp = np.empty(K_)
    for j in range(6):
        s = Lc[j, j]
        s[:] = dg[j]
        for k in range(j):
            np.multiply(Lc[j, k], Lc[j, k], out=tmp)
            s -= tmp
        ok &= s > tol
        s[~(s > 0)] = 1.0  # a failed pivot: any positive value (the row is not ok)
        np.sqrt(s, out=s)
        ij = inv[j]
        np.divide(1.0, s, out=ij)
        for i in range(j + 1, 6):
            t = Lc[i, j]
            t[:] = N[_UP[j] + i - j]
            for k in range(j):
                np.multiply(Lc[i, k], Lc[j, k], out=tmp)
                t -= tmp
            t *= ij
    y = np.empty((6, K_))
    for i in range(6):
        t = y[i]
        t[:] = g[i]
        for k in range(i):
            np.multiply(Lc[i, k], y[k], out=tmp)
            t -= tmp
        t *= inv[i]
    x = np.empty((6, K_))
    for i in range(5, -1, -1):
        t = x[i]
        t[:] = y[i]
        for k in range(i + 1, 6):
            np.multiply(Lc[k, i], x[k], out=tmp)
            t -= tmp
        t *= inv[i]
    return x, ok


def _lin_s(C: K.Consts, fc: _FastConsts, meas: Array, X: Array, full: bool = True) -> dict[str, Array]:
    """Linearise poses X (12, K) over the 10 four_angles measurements meas (10, K).

    Internal measurement order L1..L6, t1_i, t1_j, t2_i, t2_j; the six legs (and
    the two encoder legs) are stacked on a leading axis so that every numpy
    call works on 6K (2K) elements: fewer, longer calls (less interpreter
    time, and long enough for a second thread to run while one holds the GIL).
    Returns res (10, K) weighted residuals, and with full: dx (6, K), ok, rr,
    chi2, step (as _LinB).  full=False: residuals only.
    """
    K_ = X.shape[1]
    wL, wE = C.wL, C.wE
    R = X[3:].reshape(3, 3, K_)
    Bx, By, Bz = fc.B[0], fc.B[1], fc.B[2]
    q = np.empty((3, 6, K_))
    for r in range(3):
        qr = q[r]
        np.multiply(R[r, 0], Bx, out=qr)
        qr += R[r, 1] * By
        qr += R[r, 2] * Bz
    d = q + X[:3, None, :]
    d -= fc.A
    rho = d[0] * d[0]
    rho += d[1] * d[1]
    rho += d[2] * d[2]
    np.sqrt(rho, out=rho)
    res = np.empty((10, K_))
    np.subtract(meas[:6], rho, out=res[:6])
    res[:6] *= wL
    e = fc.legs
    de, qe, rhoe = d[:, e], q[:, e], rho[e]
    U, V, W = fc.U, fc.V, fc.W
    Xe = de[0] * W[0] + de[1] * W[1] + de[2] * W[2]
    Y = de[0] * V[0] + de[1] * V[1] + de[2] * V[2]
    np.negative(Y, out=Y)
    hh = Xe * Xe + Y * Y
    np.maximum(hh, 1e-300, out=hh)
    t = np.subtract(meas[6:8], np.arctan2(Y, Xe))
    res[6:8] = _wrap(t)
    res[6:8] *= wE
    s = de[0] * U[0] + de[1] * U[1] + de[2] * U[2]
    h = np.sqrt(hh)
    np.subtract(meas[8:10], np.arctan2(s, h), out=res[8:10])
    res[8:10] *= wE
    if not full:
        return {"res": res}
    J = np.empty((6, 10, K_))
    np.multiply(d, wL / rho, out=J[:3, :6])
    k = -wE / hh
    np.multiply(Xe * V + Y * W, k, out=J[:3, 6:8])
    r2 = rhoe * rhoe
    k1 = wE * h / r2
    k2 = wE * s / (h * r2)
    np.subtract(k1 * U, k2 * (de - s * U), out=J[:3, 8:10])
    # rotation columns: lever arm q x the translation column, the six legs, then the four encoders
    # (t1 and t2 rows of legs i, j as a (2, 2, K) view against q of legs i, j)
    for a, (u_, v_) in ((3, (1, 2)), (4, (2, 0)), (5, (0, 1))):
        np.multiply(q[u_], J[v_, :6], out=J[a, :6])
        J[a, :6] -= q[v_] * J[u_, :6]
        e4 = J[a, 6:].reshape(2, 2, K_)
        np.multiply(qe[u_], J[v_, 6:].reshape(2, 2, K_), out=e4)
        e4 -= qe[v_] * J[u_, 6:].reshape(2, 2, K_)
    del q, d, qe, de  # cache-warm memory for the normal equations
    # normal equations: upper triangle packed by rows (N[a, a:] = Np[_UP[a]:_UP[a] + 6 - a]), one einsum per row
    N = np.empty((21, K_))
    for a in range(6):
        np.einsum("bnm,nm->bm", J[a:], J[a], out=N[_UP[a] : _UP[a] + 6 - a])
    g = np.einsum("anm,nm->am", J, res)
    del J
    dxT, ok = _chol6(N, g)
    del N
    rr = np.einsum("nm,nm->m", res, res)
    gdx = g[0] * dxT[0]
    for a in range(1, 6):
        gdx += g[a] * dxT[a]
    step = Pl.step_norm(dxT[0], dxT[1], dxT[2], dxT[3], dxT[4], dxT[5], C.ell)
    return {"res": res, "dx": dxT, "ok": ok, "rr": rr, "chi2": np.maximum(0.0, rr - gdx), "step": step}


def _rotate_left_f(d: Array, X: Array) -> Array:
    """Pose block X (12, K) moved by dx (6, K): p + dx[:3], Rot(dx[3:]) R (as _rotate_left)."""
    d0, d1, d2 = d[3], d[4], d[5]
    th2 = d0 * d0 + d1 * d1 + d2 * d2
    small = th2 < 1e-16
    th = np.sqrt(np.where(small, 1.0, th2))
    # sin(th) / th and (1 - cos(th)) / th^2 from u = tan(th / 2) (vectorised, unlike np.sin / np.cos):
    # sin = 2u / (1 + u^2), 1 - cos = 2u^2 / (1 + u^2), the latter without the cancellation of 1 - cos
    u = np.tan(0.5 * th)
    w = 2.0 / (1.0 + u * u)
    w /= th
    a = np.where(small, 1.0 - th2 / 6.0, w * u)
    w *= u * u
    w /= th
    b = np.where(small, 0.5 - th2 / 24.0, w)
    q = (
        (1.0 - b * (d1 * d1 + d2 * d2), -a * d2 + b * d0 * d1, a * d1 + b * d0 * d2),
        (a * d2 + b * d0 * d1, 1.0 - b * (d0 * d0 + d2 * d2), -a * d0 + b * d1 * d2),
        (-a * d1 + b * d0 * d2, a * d0 + b * d1 * d2, 1.0 - b * (d0 * d0 + d1 * d1)),
    )
    out = np.empty_like(X)
    np.add(X[0], d[0], out=out[0])
    np.add(X[1], d[1], out=out[1])
    np.add(X[2], d[2], out=out[2])
    for r in range(3):
        qr0, qr1, qr2 = q[r]
        for c in range(3):
            o = out[3 + 3 * r + c]
            np.multiply(qr0, X[3 + c], out=o)
            o += qr1 * X[6 + c]
            o += qr2 * X[9 + c]
    return out


def _quat_f(X: Array) -> Array:
    """Quaternions (K, 4) of the rotations of pose block X (12, K) (as _quat_b)."""
    return _quat_cols(*X[3:]).T


def _fast_four(C: K.Consts, lay: _Layout, i: int, j: int, L: Array, T1: Array, T2: Array, refine: bool, max_iter: int, tol: float, tu: SolverTuning, defer: bool = False) -> dict[str, Any]:
    """four_angles on M rows (every row live: ranges and U-joint checked); see the section comment.

    Returns the per-row results and `irregular` (M,) bool: rows to solve again with the general path.
    defer (refine): stop after the first Gauss-Newton step and return the rows that want more as
    `pending` with their state (acc, rad, rho_min, meas), for :func:`_fast_more`.
    """
    M = L.shape[0]
    fc = _fast_consts(C, i, j)
    pc = fc.pc
    max_move = tu.max_move
    Lc = np.ascontiguousarray(L.T)  # (6, M)
    meas = np.empty((10, M))  # internal order: L1..L6, t1_i, t1_j, t2_i, t2_j
    meas[:6] = Lc
    meas[6], meas[7], meas[8], meas[9] = T1[:, i], T1[:, j], T2[:, i], T2[:, j]
    Bix, Biy, Biz = _leg_point_f(C, i, Lc[i], meas[6], meas[8])
    Bjx, Bjy, Bjz = _leg_point_f(C, j, Lc[j], meas[7], meas[9])
    # --- the rotation axis B_iB_j and its perpendicular frame (methods._perp_frame)
    ex, ey, ez = Bjx - Bix, Bjy - Biy, Bjz - Biz
    Dm = np.sqrt(ex * ex + ey * ey + ez * ez)
    irregular = Dm < Mth.SHARED_JOINT_TOL
    inv = 1.0 / Dm
    ex *= inv
    ey *= inv
    ez *= inv
    aX, aY, aZ = np.abs(ex), np.abs(ey), np.abs(ez)
    c0_ = (aX <= aY) & (aX <= aZ)
    c1_ = ~c0_ & (aY <= aZ)
    kx, ky, kz = c0_.astype(float), c1_.astype(float), (~(c0_ | c1_)).astype(float)
    gx, gy, gz = ky * ez - kz * ey, kz * ex - kx * ez, kx * ey - ky * ex
    inv = 1.0 / np.sqrt(gx * gx + gy * gy + gz * gz)
    gx *= inv
    gy *= inv
    gz *= inv
    hx, hy, hz = ey * gz - ez * gy, ez * gx - ex * gz, ex * gy - ey * gx
    mx, my, mz = (Bix + Bjx) * 0.5, (Biy + Bjy) * 0.5, (Biz + Bjz) * 0.5
    # --- the other legs (stacked, (no, M)): each one's root pair; the best-conditioned one gives the candidates
    al, Ak = fc.al, fc.Ak
    cx = mx + (al * ex - Ak[0])
    cy = my + (al * ey - Ak[1])
    cz = mz + (al * ez - Ak[2])
    G_ = cx * gx + cy * gy + cz * gz
    H_ = cx * hx + cy * hy + cz * hz
    A2 = G_ * G_ + H_ * H_
    A2 *= fc.d2
    A2 *= 4.0  # A^2, A = 2 sqrt((G^2 + H^2) d^2)
    rho = Lc[fc.ks]
    c = cx * cx + cy * cy + cz * cz
    np.subtract(rho * rho, c, out=c)
    c -= fc.d2
    # quality (1 - ratio^2) A^2 / rho^2 = (A^2 - c^2) / rho^2 (ratio = c / A); a leg with
    # A = 0 or |ratio| > 1 has no real root pair.  The sqrt and the ratio only for the chosen leg.
    c2 = c * c
    qual = A2 - c2
    qual /= rho * rho
    qual[~((A2 > 0.0) & (c2 <= A2))] = -np.inf
    best = np.argmax(qual, axis=0)
    cols = np.arange(M)
    irregular |= ~np.isfinite(qual[best, cols])
    G_, H_ = G_[best, cols], H_[best, cols]
    ratio = c[best, cols] / np.sqrt(A2[best, cols])
    # free the stacked (no, M) temporaries now: the allocator hands the same, cache-warm memory to what follows
    del cx, cy, cz, A2, c, c2, qual
    kbest = fc.ks[best]
    cchi, schi = fc.cchi[best], fc.schi[best]
    s = np.sqrt(np.maximum(0.0, 1.0 - ratio * ratio))
    cond = 1.0 / s
    irregular |= ~(cond <= Mth.ROOT_COND_LIMIT)
    # phi = atan2(H, G) - chi +- acos(ratio), as cos / sin by the angle-sum identities
    rinv = 1.0 / np.sqrt(G_ * G_ + H_ * H_)
    ca, sa = G_ * rinv, H_ * rinv
    cb, sb = ca * cchi + sa * schi, sa * cchi - ca * schi
    cbr, sbr, cbs, sbs = cb * ratio, sb * ratio, cb * s, sb * s
    cp = np.concatenate([cbr - sbs, cbr + sbs]).reshape(2, M)
    sp = np.concatenate([sbr + cbs, sbr - cbs]).reshape(2, M)
    # R_rc = e_r f_c + cos(phi) (g_r g_c + h_r h_c) + sin(phi) (h_r g_c - g_r h_c); p = Mid - R m
    f3, g3, h3 = pc.f, pc.g, pc.h
    m0, m1, m2 = pc.m
    fm, gm, hm = f3[0] * m0 + f3[1] * m1 + f3[2] * m2, g3[0] * m0 + g3[1] * m1 + g3[2] * m2, h3[0] * m0 + h3[1] * m1 + h3[2] * m2
    er, gr, hr, mid = (ex, ey, ez), (gx, gy, gz), (hx, hy, hz), (mx, my, mz)
    X2 = np.empty((_POSE, 2, M))  # both candidates: slot 0 = base + half, slot 1 = base - half
    for r in range(3):
        # E2 = cos(phi) g + sin(phi) h, E3 = cos(phi) h - sin(phi) g; R_rc = e_r f_c + E2_r g_c + E3_r h_c
        E2 = cp * gr[r]
        E2 += sp * hr[r]
        E3 = cp * hr[r]
        E3 -= sp * gr[r]
        for c_ in range(3):
            o = X2[3 + 3 * r + c_]
            np.multiply(E2, g3[c_], out=o)
            o += E3 * h3[c_]
            o += er[r] * f3[c_]
        # p_r = Mid_r - (R m)_r = Mid_r - e_r (f.m) - E2_r (g.m) - E3_r (h.m)
        pr = X2[r]
        np.multiply(E2, -gm, out=pr)
        pr -= E3 * hm
        pr += mid[r] - fm * er[r]
    # free the closed form's columns (cache-warm memory for the gate and the linearisation)
    del er, gr, hr, mid, ex, ey, ez, gx, gy, gz, hx, hy, hz, mx, my, mz, cp, sp, E2, E3, Bix, Biy, Biz, Bjx, Bjy, Bjz
    del aX, aY, aZ, c0_, c1_, kx, ky, kz, inv, Dm, ca, sa, cb, sb, cbr, sbr, cbs, sbs, rinv, G_, H_, cchi, schi, s, ratio, pr, o
    # --- gate (solving._gated): the lengths the closed form did not use, (no, 2, M) at once
    Lmax = np.maximum(np.maximum(Lc[0], Lc[1]), np.maximum(np.maximum(Lc[2], Lc[3]), np.maximum(Lc[4], Lc[5])))
    lim = tu.gate_limits(cond, Lmax, 1.0 / C.wL, 1.0 / C.wE)[0] * C.wL  # on weighted length residuals
    Bk = fc.Bk4
    dd = None
    for r in range(3):
        q = X2[3 + 3 * r] * Bk[0]
        q += X2[4 + 3 * r] * Bk[1]
        q += X2[5 + 3 * r] * Bk[2]
        q += X2[r]
        q -= fc.Ak4[r]
        q *= q
        if dd is None:
            dd = q
        else:
            dd += q
    np.sqrt(dd, out=dd)
    rk = rho[:, None, :] - dd  # (no, 2, M)
    rk *= C.wL
    rk[:, :, :] *= (kbest != fc.ks[:, None])[:, None, :]  # the leg the closed form used: residual 0
    gated = np.any(np.abs(rk) > lim, axis=0)
    rk *= rk
    rr = rk.sum(axis=0)
    del dd, rk, q
    ga, gb = gated[0], gated[1]
    rra, rrb = rr[0], rr[1]
    both = ga & gb
    # at least the best raw one (the first on ties) is linearised
    sec = Pl.second_better(rra, rrb)
    ga = np.where(both, sec, ga)
    gb = np.where(both, ~sec, gb)
    # --- linearise: set 1 = each row's first kept candidate, set 2 = the b of rows keeping both
    X1 = np.where(ga, X2[:, 1], X2[:, 0])
    l1 = _lin_s(C, fc, meas, X1)
    del X1
    two = np.nonzero(~ga & ~gb)[0]
    l2 = _lin_s(C, fc, meas[:, two], X2[:, 1][:, two]) if two.size else None
    # scores: rr if the step leaves the branch, else chi2_lin; a gated candidate: its raw rr
    dpx, dpy, dpz = X2[0, 0] - X2[0, 1], X2[1, 0] - X2[1, 1], X2[2, 0] - X2[2, 1]
    rad = Pl.branch_radius(np.sqrt(dpx * dpx + dpy * dpy + dpz * dpz), max_move)
    lb = rad < max_move  # only a lower bound of the radius: the exact one is needed if a step exceeds it
    step1 = l1["step"]
    irregular |= ~l1["ok"] | (lb & (step1 > rad))
    score1 = Pl.score(l1["rr"], l1["chi2"], step1, rad)
    sa = np.where(ga, rra, score1)  # a kept -> a is in set 1
    sb = np.where(ga, score1, rrb)  # a gated -> b is in set 1 (b kept)
    if l2 is not None:
        st2, rad2 = l2["step"], rad[two]
        irregular[two] |= ~l2["ok"] | (lb[two] & (st2 > rad2))
        sb[two] = Pl.score(l2["rr"], l2["chi2"], st2, rad2)
    pick_b = Pl.second_better(sa, sb)
    runner = np.where(pick_b, sa, sb)
    dof = 6 + 4 - 6
    T = tu.threshold(dof)
    ambiguous = Pl.ambiguous(runner, dof, T)
    # the best must be a linearised candidate (it is, unless every kept one scores worse than a gated one)
    irregular |= np.where(pick_b, gb, ga)
    from_2 = pick_b & ~ga  # best = b and a was kept: b's data is in set 2
    Xbest = np.where(pick_b, X2[:, 1], X2[:, 0])
    Xalt = np.where(pick_b, X2[:, 0], X2[:, 1])
    b_dx = l1["dx"]
    b_chi2 = l1["chi2"]
    if l2 is not None and np.any(from_2):
        f2 = np.nonzero(from_2[two])[0]
        b_dx[:, two[f2]] = l2["dx"][:, f2]
        b_chi2[two[f2]] = l2["chi2"][f2]
    del l1, l2, X2
    pending = np.zeros(0, dtype=np.intp)
    if refine:
        its = np.zeros(M, dtype=np.int64)
        acc = np.zeros(M)
        rho_min = Pl.refine_scale(np.minimum(np.minimum(np.minimum(Lc[0], Lc[1]), np.minimum(Lc[2], Lc[3])), np.minimum(Lc[4], Lc[5])))
        # one step here; the few rows that want more (~8 % on noisy data) are continued by the
        # caller over all chunks at once (_fast_more), not in a small pass per chunk
        defer = defer and max_iter > 1
        X, cont = _gn_loop(C, fc, meas, Xbest, None, b_dx, its, acc, rad, rho_min, 1 if defer else max_iter, tol, irregular)
        del Xbest
        res = _lin_s(C, fc, meas, X, full=False)["res"]
        chi2 = np.einsum("nm,nm->m", res, res)
        kept = np.ones(M, dtype=bool)
    else:
        X = Xbest
        its = np.zeros(M, dtype=np.int64)
        kept = np.zeros(M, dtype=bool)
        chi2 = b_chi2
    irregular |= Pl.inconsistent(chi2, dof, T)  # the general path's w-test names the worst sensor
    out = {
        "X": X, "Xalt": Xalt, "status": np.where(ambiguous, AMBIGUOUS, UNIQUE).astype(np.int8), "cost": chi2 / dof,
        "iterations": its, "refined": kept, "condition": cond, "irregular": irregular, "pending": pending,
    }  # fmt: skip
    if refine and defer and cont.size:
        pending = cont[~irregular[cont]]
        out.update(pending=pending, acc=acc[pending], rad=rad[pending], rho_min=rho_min[pending], meas=meas[:, pending])
    return out


def _gn_loop(C: K.Consts, fc: _FastConsts, meas: Array, X: Array, a: np.ndarray | None, dx: Array, its: np.ndarray, acc: Array, rad: Array, rho_min: Array, n_iter: int, tol: float, irregular: np.ndarray) -> tuple[Array, np.ndarray]:
    """Up to n_iter Gauss-Newton steps of solving._refine on pose block X (12, M); its, acc, irregular updated in place.

    a: the active rows (None = all), dx (6, len(a)) their first step.  A
    row leaving its branch (accumulated move above rad, the lower bound of
    the branch radius) or with a non-finite step is flagged irregular.
    Returns the new X and the rows that want another step after the last one.
    """
    cont = np.zeros(0, dtype=np.intp)
    for it in range(n_iter):
        Xn = _rotate_left_f(dx, X if a is None else X[:, a])
        s = Pl.step_norm(dx[0], dx[1], dx[2], dx[3], dx[4], dx[5], C.ell)
        if a is None:
            del X  # the old block: memory for the next allocation
            its += 1
            acc += s
            X = Xn
            irregular |= Pl.left_branch(s, acc, rad)  # (on the bounds: the general path decides exactly)
            stop = Pl.refine_converged(s, rho_min, tol)
            cont = np.nonzero(~stop)[0]
        else:
            its[a] += 1
            acc[a] += s
            X[:, a] = Xn
            irregular[a] |= Pl.left_branch(s, acc[a], rad[a])
            stop = Pl.refine_converged(s, rho_min[a], tol)
            cont = a[~stop]
        if cont.size == 0 or it == n_iter - 1:
            break
        nl = _lin_s(C, fc, meas[:, cont], X[:, cont])
        # a singular system mid-way keeps the current pose (as the single form)
        okc = nl["ok"]
        a = cont[okc]
        dx = nl["dx"][:, okc]
        if a.size == 0:
            return X, a
    return X, cont


def _fast_more(C: K.Consts, fc: _FastConsts, meas: Array, X: Array, its: np.ndarray, acc: Array, rad: Array, rho_min: Array, n_iter: int, tol: float, tu: SolverTuning) -> tuple[Array, Array, np.ndarray]:
    """The refinement steps after the first of the rows _fast_four left pending: (X, chi2, irregular); its updated in place."""
    irregular = np.zeros(X.shape[1], dtype=bool)
    nl = _lin_s(C, fc, meas, X)
    ok = nl["ok"]
    a = np.nonzero(ok)[0]
    if a.size:
        X, _ = _gn_loop(C, fc, meas, X, a, nl["dx"][:, ok], its, acc, rad, rho_min, n_iter, tol, irregular)
    res = _lin_s(C, fc, meas, X, full=False)["res"]
    chi2 = np.einsum("nm,nm->m", res, res)
    irregular |= Pl.inconsistent(chi2, 4, tu.threshold(4))  # dof of four_angles: 10 measurements - 6
    return X, chi2, irregular


# --------------------------------------------------------------------------- Newton (vectorised)


def _newton_b(C: K.Consts, G: Geometry, lay: _Layout, meas: Array, p0: Array, R0: Array, tu: SolverTuning) -> dict[str, Array]:
    tol, max_iter = tu.newton_tol, tu.newton_max_iterations
    M = meas.shape[0]
    p, R = p0.copy(), R0.copy()
    rho_m = meas[:, :6]
    outcome = np.zeros(M, dtype=np.int8)  # 0 running/capped, 1 converged, 2 diverged, 3 singular
    its = np.zeros(M, dtype=np.int64)
    Jl = np.tile(np.eye(6), (M, 1, 1))
    for _ in range(max_iter):
        a = np.nonzero(outcome == 0)[0]
        if a.size == 0:
            break
        pc, Rc = SM.pose_components(p[a], R[a])
        d, q = SM.leg_vector(pc, Rc, SM.columns(G.A), SM.columns(G.B))
        rho = SM.leg_length(d)
        J = np.stack(SM.pose_row(SM.length_gradient(d, rho), q), axis=-1)  # (M, 6 legs, 6)
        its[a] += 1
        rhs = rho_m[a] - rho
        try:
            dx = np.linalg.solve(J, rhs[..., None])[..., 0]
            sing = np.zeros(a.size, dtype=bool)
        except np.linalg.LinAlgError:
            dx = np.zeros((a.size, 6))
            sing = np.zeros(a.size, dtype=bool)
            for r in range(a.size):
                try:
                    dx[r] = np.linalg.solve(J[r], rhs[r])
                except np.linalg.LinAlgError:
                    sing[r] = True
        Jl[a] = J
        outcome[a[sing]] = 3
        ok = ~sing
        a2, dx2 = a[ok], dx[ok]
        p[a2] = p[a2] + dx2[:, :3]
        R[a2] = _rotate_left(dx2[:, 3:], R[a2])
        step = _step_norm(C.ell, dx2)
        moved = np.sqrt(_dot(p[a2] - p0[a2], p[a2] - p0[a2]))
        div = Pl.diverged(step, moved, tu.newton_diverge)
        outcome[a2[div]] = 2
        outcome[a2[~div & (step < tol)]] = 1
    with np.errstate(all="ignore"):
        cond = np.linalg.cond(Jl)
    cond = np.where(outcome == 3, np.inf, cond)
    outcome = np.where((outcome == 1) & Pl.singular(cond, tu.newton_singular_cond), 3, outcome)
    return {"p": p, "R": R, "outcome": outcome, "iterations": its, "condition": cond}


# --------------------------------------------------------------------------- entry point


def solve_batch(
    geometry: Geometry,
    lengths: Array,
    t1: Array | None = None,
    t2: Array | None = None,
    passive: Array | None = None,
    method: str = "auto",
    refine: bool = True,
    *,
    legs: Sequence[int] | None = None,
    prior: Pose | tuple[Array, Array] | None = None,
    max_iterations: int | None = None,
    tol: float | None = None,
    residuals: bool = False,
    threads: int | None = None,
    tuning: SolverTuning | None = None,
) -> BatchSolution:
    """Solve N measurements; same results as N calls of :func:`hexapose.solvers.solve`.

    lengths (N, 6) m; t1, t2 (N, 6) rad with NaN where an encoder is not
    fitted (None = no encoders); passive (N, k) m (None = none).  method, legs,
    max_iterations, tol, tuning: as in solve.  prior (lengths_only warm start): one
    Pose for every row, or (positions (N, 3), quaternions (N, 4)); default the
    home pose.  residuals=True adds ``residual_names``/``residuals`` (N, n)
    attributes per sensor pattern (only when every row has the same pattern).

    threads: worker threads over the chunks (None = os.cpu_count(); 1 = all
    in the calling thread).  numpy releases the GIL inside its elementwise
    loops, so a second thread computes while the first runs Python; with
    threads the four_angles fast path takes FAST_CHUNK_THREADS-row chunks,
    long enough per numpy call that the GIL hand-over does not eat the gain
    (at 8192 rows 2 threads gain nothing).  On a loaded machine (no idle
    core) threads=1 can be faster.  The results are identical whatever the
    thread count and chunk size (each row's result depends on its own data
    only; a chunk writes only its own rows).

    Invalid rows (a non-positive or non-finite length) raise MeasurementError
    naming the row, as Measurement would.
    """
    tu = DEFAULT_TUNING if tuning is None else tuning
    max_iterations = tu.max_iterations if max_iterations is None else max_iterations
    tol = tu.tol if tol is None else tol
    _check_prior_b(prior)
    lengths, t1, t2, passive = to_geometric_batch(geometry, lengths, t1, t2, passive)  # readings -> geometric values
    C = K.consts(geometry)
    L = np.asarray(lengths, dtype=float)
    if L.ndim != 2 or L.shape[1] != 6:
        raise MeasurementError(f"lengths: expected shape (N, 6), got {L.shape}")
    N = L.shape[0]
    T1 = np.full((N, 6), np.nan) if t1 is None else np.asarray(t1, dtype=float).reshape(N, 6)
    T2 = np.full((N, 6), np.nan) if t2 is None else np.asarray(t2, dtype=float).reshape(N, 6)
    npg = len(geometry.passive_legs)
    P = np.zeros((N, 0)) if passive is None else np.asarray(passive, dtype=float).reshape(N, -1)
    if P.shape[1] > npg:
        raise MeasurementError(f"passive: {P.shape[1]} passive lengths but the geometry has {npg} passive legs")
    # whole-array tests first (a row-wise reduce over 6 columns is slow); the row is named only on failure
    good = (L > 0) & (L < np.inf)
    if not (np.all(good) and np.all((P > 0) & (P < np.inf))):
        bad = ~np.all(np.isfinite(L) & (L > 0), axis=1) | ~np.all(np.isfinite(P) & (P > 0), axis=1)
        raise MeasurementError(f"row {int(np.nonzero(bad)[0][0])}: lengths must be finite positive metres")
    h1 = np.isfinite(T1)
    h2 = np.isfinite(T2)
    t2_bad = h2 & ~h1
    if np.any(t2_bad):
        raise MeasurementError(f"row {int(np.nonzero(np.any(t2_bad, axis=1))[0][0])}: t2 without t1")

    out = BatchSolution(
        position=np.full((N, 3), np.nan), quaternion=np.full((N, 4), np.nan),
        status=np.full(N, NO_SOLUTION, dtype=np.int8), method=np.zeros(N, dtype=np.int8),
        cost=np.full(N, np.nan), condition=np.full(N, np.nan), iterations=np.zeros(N, dtype=np.int64),
        refined=np.zeros(N, dtype=bool), n_candidates=np.zeros(N, dtype=np.int64),
        worst=np.full(N, "", dtype=object), alt_position=np.full((N, 3), np.nan), alt_quaternion=np.full((N, 4), np.nan),
    )  # fmt: skip
    if N == 0:
        keys, inverse = np.zeros(0), np.zeros(0, dtype=np.intp)
    elif np.all(h1 == h1[0]) and np.all(h2 == h2[0]):  # one sensor pattern (the common case)
        keys, inverse = np.zeros(1), np.zeros(N, dtype=np.intp)
    else:
        code = (h1.astype(np.int64) @ (1 << np.arange(6))) + (h2.astype(np.int64) @ (1 << np.arange(6, 12)))
        keys, inverse = np.unique(code, return_inverse=True)
    chunks = []
    for gk in range(keys.shape[0]):
        members = np.arange(N) if keys.shape[0] == 1 else np.nonzero(inverse == gk)[0]
        size = CHUNK
        if _fast_group(C, geometry, L, T1, T2, P, h1, h2, npg, method, legs, members[0], residuals):
            # with threads, longer chunks: each numpy call then runs long enough without the GIL
            # for the other thread to work meanwhile (at 8192 rows 2 threads gain nothing)
            nt = _threads(threads, 1 << 30)
            if nt > 1 and members.size > FAST_CHUNK:
                # equal chunks, a multiple of nt of them: no thread left alone with a last short chunk
                n_ch = nt * -(-members.size // (nt * FAST_CHUNK_THREADS))
                size = -(-members.size // n_ch)
            else:
                size = FAST_CHUNK
        chunks.extend(members[c : c + size] for c in range(0, members.size, size))
    res_arr = None
    if residuals and keys.shape[0] == 1 and N:
        lay0 = _Layout(C, h1[0].tolist(), h2[0].tolist(), P.shape[1])
        res_arr = np.full((N, lay0.n), np.nan)
        out.residual_names = lay0.names  # type: ignore[attr-defined]
    args = (C, geometry, L, T1, T2, P, h1, h2, npg, method, legs, refine, max_iterations, tol, tu, prior, res_arr, out)
    nt = _threads(threads, len(chunks))
    if N > CHUNK:
        _settle_allocator()
    # numpy releases the GIL inside its ufunc loops: chunks solve in parallel.  Each chunk
    # writes only its own rows of `out`, and a row's result depends on its own data only,
    # so the results are the same whatever the thread count.
    ex = ThreadPoolExecutor(max_workers=nt) if nt > 1 else None
    try:
        run = ex.map if ex is not None else map
        pending = [p for p in run(lambda idx: _solve_chunk(idx, *args), chunks) if p is not None]
        if pending:
            # the fast path's rows that want more than one refinement step, over all chunks at once
            pieces = _merge_pending(pending, FAST_CHUNK_THREADS if nt > 1 else FAST_CHUNK)
            # rows that left the common case on a later step: the general path solves them again
            # (per piece: one leg pair, so one sensor pattern)
            for r in run(lambda pc: _finish_pending(pc, C, max_iterations, tol, tu, out), pieces):
                if r.size:
                    _solve_chunk(np.sort(r), *args, fast=False)
    finally:
        if ex is not None:
            ex.shutdown()
    if res_arr is not None:
        out.residuals = res_arr  # type: ignore[attr-defined]
    return out


def _settle_allocator() -> None:
    """Free one large untouched block, so that the chunks' temporaries stay in the heap whatever came before.

    glibc's malloc serves blocks above its mmap threshold with mmap and returns free heap above twice
    that threshold to the system; both thresholds rise to the size of the largest mmap'ed block
    freed so far (up to 32 MB).  The chunks allocate and free temporaries of a few MB each: with a
    low threshold (a caller that never freed a large block) every chunk faults its pages in again
    (measured: 10x the page faults and 0.6x the throughput of the four_angles fast path).  The
    block is never written, so this costs an mmap and a munmap.
    """
    block = np.empty(24 << 20, dtype=np.uint8)
    del block


def _check_prior_b(prior: Pose | tuple[Array, Array] | None) -> None:
    """solving.check_prior for solve_batch's prior: one Pose, or (positions (N, 3), quaternions (N, 4))."""
    if prior is None or isinstance(prior, Pose):
        S.check_prior(prior)
        return
    pos, quat = (np.asarray(x, dtype=float) for x in prior)
    if not np.all(np.isfinite(pos)):
        raise MeasurementError(f"prior: row {int(np.nonzero(~np.all(np.isfinite(pos), axis=-1))[0][0])}: position must be finite metres")
    q2 = np.einsum("...i,...i->...", quat, quat) if quat.ndim else quat
    bad = ~np.isfinite(q2) | ~(q2 > 0.0)
    if np.any(bad):
        raise MeasurementError(f"prior: row {int(np.nonzero(np.atleast_1d(bad))[0][0])}: quaternion must be finite and non-zero")


def _fast_group(C: K.Consts, geometry: Geometry, L: Array, T1: Array, T2: Array, P: Array, h1: np.ndarray, h2: np.ndarray, npg: int, method: str, legs: Sequence[int] | None, r: int, residuals: bool) -> bool:
    """Whether the sensor pattern of row r goes through the four_angles fast path (it then gets FAST_CHUNK rows per chunk)."""
    if residuals or method not in ("auto", "four_angles"):
        return False
    meth, legs0, why = S._resolve(geometry, C, _obs_from_row(L[r], T1[r], T2[r], P[r], npg), method, legs)
    return meth == "four_angles" and not why and _fast_ok(C, _Layout(C, h1[r].tolist(), h2[r].tolist(), P.shape[1]), legs0[0], legs0[1])  # type: ignore[index]


def _threads(threads: int | None, n_chunks: int) -> int:
    """Worker threads for n_chunks chunks: `threads` (None = os.cpu_count()), at most one per chunk."""
    if threads is None:
        threads = os.cpu_count() or 1
    if threads < 1:
        raise ValueError(f"threads must be >= 1, got {threads}")
    return max(1, min(threads, n_chunks))


def _put(dst: Array, rows: np.ndarray, val: Array) -> None:
    """dst[rows] = val; a slice assignment when rows is one contiguous run (no fancy-index scatter)."""
    if rows.size and int(rows[-1]) - int(rows[0]) == rows.size - 1:
        dst[int(rows[0]) : int(rows[-1]) + 1] = val
    else:
        dst[rows] = val


def _solve_chunk(
    idx: np.ndarray, C: K.Consts, geometry: Geometry, L: Array, T1: Array, T2: Array, P: Array, h1: np.ndarray, h2: np.ndarray, npg: int,
    method: str, legs: Sequence[int] | None, refine: bool, max_iterations: int, tol: float, tu: SolverTuning, prior: Pose | tuple[Array, Array] | None,
    res_arr: Array | None, out: BatchSolution, fast: bool = True,
) -> dict[str, Any] | None:
    """Solve the rows idx (one sensor pattern) into their rows of `out`.

    Returns the fast path's pending refinement (rows wanting more than one
    step, with their state) for the caller to finish over all chunks, or None.
    fast=False: the general path only.
    """
    has_t1 = h1[idx[0]].tolist()
    has_t2 = h2[idx[0]].tolist()
    lay = _Layout(C, has_t1, has_t2, P.shape[1])
    # _resolve works on presence only: ask it with a representative Obs
    rep = _obs_from_row(L[idx[0]], T1[idx[0]], T2[idx[0]], P[idx[0]], npg)
    meth, legs0, why = S._resolve(geometry, C, rep, method, legs)
    _put(out.method, idx, METHOD_CODES[meth])
    if why:
        out.status[idx] = NO_SOLUTION
        for r in idx:
            out.messages[int(r)] = why
        return None
    Lg, T1g, T2g, Pg = _rows(L, idx), _rows(T1, idx), _rows(T2, idx), _rows(P, idx)
    fail = np.full(idx.size, OK, dtype=np.int8)
    msg = np.full(idx.size, "", dtype=object)
    cond = np.full(idx.size, np.nan)
    # the ranges, then the U-joint singularity on the legs the method uses (as solve)
    _ranges_b(C, Lg, T1g, T2g, Pg, has_t1, has_t2, fail, msg)
    for i in legs0 or ():
        if has_t2[i]:
            sing = (np.abs(T2g[:, i]) > math.pi / 2 - Mth.T2_SINGULAR) & (fail == OK)
            for r in np.nonzero(sing)[0]:
                msg[r] = f"leg {i + 1}: |t2| = {math.degrees(abs(T2g[r, i])):.3f} deg is at the U-joint singularity (90 deg): t1 carries no information"
            fail[sing] = DEGENERATE
            cond[sing] = np.inf
    live = np.nonzero(fail == OK)[0]
    pending = None
    if fast and meth == "four_angles" and live.size and res_arr is None and _fast_ok(C, lay, legs0[0], legs0[1]):  # type: ignore[index]
        with np.errstate(all="ignore"):
            f = _fast_four(C, lay, legs0[0], legs0[1], _rows(Lg, live), _rows(T1g, live), _rows(T2g, live), refine, max_iterations, tol, tu, defer=True)  # type: ignore[index]
        pend = f["pending"]
        irr = f["irregular"]
        if pend.size:
            keep = ~irr[pend]  # (an irregular row is never pending; kept defensive: the general path owns it)
            pend = pend[keep]
            pending = {
                "rows": idx[live[pend]], "X": f["X"][:, pend], "its": f["iterations"][pend], "acc": f["acc"][keep], "rad": f["rad"][keep],
                "rho_min": f["rho_min"][keep], "meas": f["meas"][:, keep], "legs": (legs0[0], legs0[1]),  # type: ignore[index]
            }  # fmt: skip
        if np.any(irr):
            reg = np.nonzero(~irr)[0]
            X, Xalt = f["X"][:, reg], f["Xalt"][:, reg]
            vals = {k: f[k][reg] for k in ("status", "cost", "iterations", "refined", "condition")}
        else:
            reg = None
            X, Xalt, vals = f["X"], f["Xalt"], f
        lr = live if reg is None else live[reg]
        rows = _rows(idx, lr)
        _put(out.position, rows, X[:3].T)
        _put(out.quaternion, rows, _quat_f(X))
        _put(out.alt_position, rows, Xalt[:3].T)
        _put(out.alt_quaternion, rows, _quat_f(Xalt))
        for k in ("status", "cost", "iterations", "refined"):
            _put(getattr(out, k), rows, vals[k])
        _put(out.n_candidates, rows, 2)
        cond[lr] = vals["condition"]
        live = live[irr]  # the rest: the general path
    meas = _measured(lay, Lg, Pg, T1g, T2g) if live.size or meth == "lengths_only" else None
    if meth == "lengths_only":
        _batch_newton(C, geometry, lay, meas, prior, idx, live, fail, msg, cond, out, tu)
    elif live.size:
        a, b_, c_, d_ = _rows(Lg, live), _rows(T1g, live), _rows(T2g, live), _rows(Pg, live)
        cf = METHOD_SPECS[meth].closed_form("many")(C, geometry, lay, a, b_, c_, d_, legs0 or ())
        fail[live] = cf.fail
        cfail = np.nonzero(cf.fail != OK)[0]
        msg[live[cfail]] = cf.message[cfail]
        cond[live] = cf.condition
        sub = np.full((live.size, lay.n), np.nan) if res_arr is not None else None
        if np.any(cf.fail == OK):
            r = _select_b(C, geometry, lay, _rows(meas, live), cf, refine, max_iterations, tol, sub, tu)
            rows = idx[live[r["rows"]]]
            out.position[rows] = r["p"]
            out.quaternion[rows] = _quat_b(r["R"])
            out.status[rows] = r["status"]
            out.cost[rows] = r["cost"]
            out.iterations[rows] = r["iterations"]
            out.refined[rows] = r["refined"]
            out.worst[rows] = r["worst"]
            out.n_candidates[rows] = r["n_candidates"]
            ap = r["alt_p"]
            alt_ok = np.isfinite(ap[:, 0]) & np.isfinite(ap[:, 1]) & np.isfinite(ap[:, 2])
            if np.all(alt_ok):
                out.alt_position[rows] = r["alt_p"]
                out.alt_quaternion[rows] = _quat_b(r["alt_R"])
            elif np.any(alt_ok):
                out.alt_position[rows[alt_ok]] = r["alt_p"][alt_ok]
                out.alt_quaternion[rows[alt_ok]] = _quat_b(r["alt_R"][alt_ok])
        if res_arr is not None and sub is not None:
            res_arr[idx[live]] = sub
    _put(out.condition, idx, cond)
    failed = np.nonzero(fail != OK)[0]
    out.status[idx[failed]] = fail[failed]
    for r in failed:
        out.messages[int(idx[r])] = str(msg[r])
    return pending


def _finish_pending(pend: dict[str, Any], C: K.Consts, max_iterations: int, tol: float, tu: SolverTuning, out: BatchSolution) -> np.ndarray:
    """Finish the refinement of pending fast-path rows (one piece of _merge_pending); returns the rows turned irregular."""
    with np.errstate(all="ignore"):
        X, chi2, irr = _fast_more(C, _fast_consts(C, *pend["legs"]), pend["meas"], pend["X"], pend["its"], pend["acc"], pend["rad"], pend["rho_min"], max_iterations - 1, tol, tu)
    rows = pend["rows"]
    ok = ~irr
    r = rows[ok]
    out.position[r] = X[:3, ok].T
    out.quaternion[r] = _quat_f(X[:, ok])
    out.iterations[r] = pend["its"][ok]
    out.cost[r] = chi2[ok] / 4  # dof of four_angles: 10 measurements - 6
    return rows[irr]


def _merge_pending(items: list[dict[str, Any]], size: int) -> list[dict[str, Any]]:
    """Pending records of the same leg pair concatenated, then cut into pieces of at most `size` rows."""
    out = []
    for legs in sorted({it["legs"] for it in items}):
        group = [it for it in items if it["legs"] == legs]
        cat = {k: (np.concatenate([it[k] for it in group], axis=-1) if k != "legs" else legs) for k in group[0]}
        n = cat["rows"].size
        for c in range(0, n, size):
            out.append({k: (v[..., c : c + size] if k != "legs" else v) for k, v in cat.items()})
    return out


def _colreduce(op: Any, A: Array, k: int) -> Array:
    """op.reduce over the first k columns of A (M, n) as k - 1 whole-column ops (a row-wise reduce of short rows is slow)."""
    out = op(A[:, 0], A[:, 1])
    for c in range(2, k):
        op(out, A[:, c], out=out)
    return out


def _rows(A: Array, idx: np.ndarray) -> Array:
    """A[idx] for sorted row indices; a view (no copy) when idx is one contiguous run."""
    if idx.size and int(idx[-1]) - int(idx[0]) == idx.size - 1:
        return A[int(idx[0]) : int(idx[-1]) + 1]
    return A[idx]


def _obs_from_row(L: Array, t1: Array, t2: Array, P: Array, npg: int) -> K.Obs:
    ang = {i + 1: (float(t1[i]), float(t2[i]) if np.isfinite(t2[i]) else None) for i in range(6) if np.isfinite(t1[i])}
    return K.Obs(Measurement(tuple(L), ang, tuple(P)), npg)


def _ranges_b(C: K.Consts, L: Array, T1: Array, T2: Array, P: Array, has_t1: list[bool], has_t2: list[bool], fail: np.ndarray, msg: np.ndarray) -> None:
    allL = np.concatenate([L, P], axis=1)
    # one whole-block test first: rows out of range are rare, the per-column pass below names them
    lo = np.array([r[0] for r in C.len_range[: allL.shape[1]]])
    hi = np.array([r[1] for r in C.len_range[: allL.shape[1]]])
    bad = ~((allL >= lo) & (allL <= hi))
    enc = [(T1[:, i], C.t1_range[i]) for i in range(6) if has_t1[i]] + [(T2[:, i], C.t2_range[i]) for i in range(6) if has_t2[i]]
    if not np.any(bad) and all(np.all((col >= lo_) & (col <= hi_)) for col, (lo_, hi_) in enc):
        return
    cols = [(allL[:, k], sensor_name("length" if k < 6 else "passive", k + 1), C.len_range[k]) for k in range(allL.shape[1])]
    for i in range(6):
        cols += [(T1[:, i], sensor_name("t1", i + 1), C.t1_range[i])] if has_t1[i] else []
        cols += [(T2[:, i], sensor_name("t2", i + 1), C.t2_range[i])] if has_t2[i] else []
    for col, nm, (lo, hi) in cols:  # in the order of solving._check_ranges: its first message wins
        out = ~((col >= lo) & (col <= hi)) & (fail == OK)
        for r in np.nonzero(out)[0]:
            msg[r] = S.range_message(nm, float(col[r]), lo, hi)
        fail[out] = NO_SOLUTION


def _batch_newton(C: K.Consts, G: Geometry, lay: _Layout, meas: Array, prior: Pose | tuple[Array, Array] | None, idx: np.ndarray, live: np.ndarray, fail: np.ndarray, msg: np.ndarray, cond: Array, out: BatchSolution, tu: SolverTuning) -> None:
    n = idx.size
    if prior is None:
        p0 = np.tile(G.home_position, (n, 1))
        R0 = np.tile(quat_to_matrix(G.home_quaternion), (n, 1, 1))
    elif isinstance(prior, Pose):
        p0 = np.tile(prior.position, (n, 1))
        R0 = np.tile(prior.rotation, (n, 1, 1))
    else:
        p0 = np.asarray(prior[0], dtype=float)[idx]
        R0 = quat_to_matrix(np.asarray(prior[1], dtype=float)[idx])
    if live.size == 0:
        return
    r = _newton_b(C, G, lay, meas[live], p0[live], R0[live], tu)
    rows = idx[live]
    oc = r["outcome"]
    cond[live] = r["condition"]
    out.iterations[rows] = r["iterations"]
    conv = oc == 1
    fail[live[oc == 3]] = DEGENERATE
    fail[live[(oc == 2) | (oc == 0)]] = NO_SOLUTION
    for k in np.nonzero(~conv)[0]:
        msg[live[k]] = {0: "capped", 2: "diverged", 3: "singular"}[int(oc[k])]
    cr = rows[conv]
    if cr.size == 0:
        return
    q = matrix_to_quat(r["R"][conv])
    Rq = quat_to_matrix(q)  # the single form evaluates residuals at the published (quaternion) pose
    res = _weighted_residuals(lay, meas[live[conv]], _predict(C, G, lay, r["p"][conv], Rq, False)[0])
    dof = lay.n - 6
    chi2 = _dot(res[:, 6:], res[:, 6:])
    T = tu.threshold(dof)
    incons = Pl.inconsistent(chi2, dof, T)
    out.position[cr] = r["p"][conv]
    out.quaternion[cr] = q
    out.status[cr] = np.where(incons, INCONSISTENT, UNIQUE)
    out.cost[cr] = Pl.cost(chi2, dof)
    out.n_candidates[cr] = 1
    if np.any(incons):
        names = np.array(lay.names, dtype=object)
        w = names[6 + Pl.largest_residual(res[:, 6:])]
        out.worst[cr[incons]] = w[incons]
