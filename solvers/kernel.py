"""Small-vector kernel of the single-solve hot path (pure Python floats).

At one pose per call the work is on 3-vectors and 3x3 matrices, where numpy's
per-call overhead (about a microsecond) dominates the arithmetic.  So the single
solve works on tuples of floats with the ``math`` module:

- a position is a tuple ``(x, y, z)`` in metres, base frame;
- a rotation is a row-major 9-tuple ``(r00, r01, r02, r10, ..., r22)`` mapping
  platform coordinates to base coordinates.

Per-geometry constants (joint centres as floats, sigmas, pair frames of the
four_angles method, the factored passive-leg matrix) are computed once per
:class:`~hexapose.solvers.geometry.Geometry` object and cached in a weak
dictionary keyed by the geometry itself (see :func:`consts`).

The measurement vector of one sample (:class:`Obs`) is ordered L1..L6,
L7..L9 (passive), then per leg with encoders t1_i, t2_i.  Residuals are
*measured minus predicted*, weighted by 1/sigma of each sensor.

The sensor model on floats is :func:`linearise_into` (with :func:`leg_vector`
and :func:`ujoint_xy`, which the candidate gate :func:`gate_residuals` shares):
it hands each measurement's residual and Jacobian row to a :class:`Sink`; a
Gauss-Newton step accumulates them in a :class:`NormalEq` and solves it.  The
loops run over the per-leg :class:`Joint` constants (``Consts.lenj``) and the
per-pattern encoder list ``Obs.encl``.
"""

from __future__ import annotations

import functools
import math
import weakref
from typing import Any, Sequence

import numpy as np

from .geometry import Geometry
from .measurement import Measurement
from .sensors import name

Vec = tuple[float, float, float]
Mat = tuple[float, float, float, float, float, float, float, float, float]

IDENTITY: Mat = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)
TWO_PI = 2.0 * math.pi


# --------------------------------------------------------------------------- rotations


def quat_to_mat(q: Any) -> Mat:
    """Row-major rotation of a unit quaternion (w, x, y, z)."""
    w, x, y, z = float(q[0]), float(q[1]), float(q[2]), float(q[3])
    n = math.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    return (
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    )  # fmt: skip


def mat_to_quat(R: Sequence[float]) -> tuple[float, float, float, float]:
    """Unit quaternion (w >= 0) of a row-major rotation (Shepperd's method)."""
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = R
    tr = r00 + r11 + r22
    if tr >= r00 and tr >= r11 and tr >= r22:
        s = math.sqrt(1.0 + tr) * 2
        q = (0.25 * s, (r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s)
    elif r00 >= r11 and r00 >= r22:
        s = math.sqrt(1.0 + r00 - r11 - r22) * 2
        q = ((r21 - r12) / s, 0.25 * s, (r01 + r10) / s, (r02 + r20) / s)
    elif r11 >= r22:
        s = math.sqrt(1.0 + r11 - r00 - r22) * 2
        q = ((r02 - r20) / s, (r01 + r10) / s, 0.25 * s, (r12 + r21) / s)
    else:
        s = math.sqrt(1.0 + r22 - r00 - r11) * 2
        q = ((r10 - r01) / s, (r02 + r20) / s, (r12 + r21) / s, 0.25 * s)
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    if q[0] < 0:
        n = -n
    return (q[0] / n, q[1] / n, q[2] / n, q[3] / n)


def rotate_left(d0: float, d1: float, d2: float, R: Mat) -> Mat:
    """Rot(dtheta) @ R, dtheta = (d0, d1, d2) a rotation vector in the base frame (rad)."""
    th2 = d0 * d0 + d1 * d1 + d2 * d2
    if th2 < 1e-16:
        a = 1.0 - th2 / 6.0
        b = 0.5 - th2 / 24.0
    else:
        th = math.sqrt(th2)
        a = math.sin(th) / th
        b = (1.0 - math.cos(th)) / th2
    # Q = I + a K + b K^2, K = [d]x
    q00 = 1.0 - b * (d1 * d1 + d2 * d2)
    q11 = 1.0 - b * (d0 * d0 + d2 * d2)
    q22 = 1.0 - b * (d0 * d0 + d1 * d1)
    q01 = -a * d2 + b * d0 * d1
    q10 = a * d2 + b * d0 * d1
    q02 = a * d1 + b * d0 * d2
    q20 = -a * d1 + b * d0 * d2
    q12 = -a * d0 + b * d1 * d2
    q21 = a * d0 + b * d1 * d2
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = R
    return (
        q00 * r00 + q01 * r10 + q02 * r20, q00 * r01 + q01 * r11 + q02 * r21, q00 * r02 + q01 * r12 + q02 * r22,
        q10 * r00 + q11 * r10 + q12 * r20, q10 * r01 + q11 * r11 + q12 * r21, q10 * r02 + q11 * r12 + q12 * r22,
        q20 * r00 + q21 * r10 + q22 * r20, q20 * r01 + q21 * r11 + q22 * r21, q20 * r02 + q21 * r12 + q22 * r22,
    )  # fmt: skip


def rotation_angle(R1: Mat, R2: Mat) -> float:
    """Angle (rad) of R1^T R2."""
    a00, a01, a02, a10, a11, a12, a20, a21, a22 = R1
    b00, b01, b02, b10, b11, b12, b20, b21, b22 = R2
    # trace(R1^T R2) = sum of elementwise products
    tr = a00 * b00 + a01 * b01 + a02 * b02 + a10 * b10 + a11 * b11 + a12 * b12 + a20 * b20 + a21 * b21 + a22 * b22
    # skew part of R1^T R2
    m01 = a00 * b01 + a10 * b11 + a20 * b21
    m10 = a01 * b00 + a11 * b10 + a21 * b20
    m02 = a00 * b02 + a10 * b12 + a20 * b22
    m20 = a02 * b00 + a12 * b10 + a22 * b20
    m12 = a01 * b02 + a11 * b12 + a21 * b22
    m21 = a02 * b01 + a12 * b11 + a22 * b21
    s = math.sqrt((m21 - m12) ** 2 + (m02 - m20) ** 2 + (m10 - m01) ** 2)
    return math.atan2(s, tr - 1.0)


def wrap(a: float) -> float:
    """Angle wrapped to (-pi, pi]."""
    if -math.pi < a <= math.pi:
        return a
    return a - TWO_PI * math.floor((a + math.pi) / TWO_PI)


@functools.lru_cache(maxsize=64)
def chi2_threshold(dof: int, z: float = 4.753424) -> float:
    """Upper chi-square quantile for `dof` degrees of freedom (Wilson-Hilferty).

    z is the standard normal quantile of the false-alarm probability; the
    default 4.7534 is p = 1e-6 per sample (one false 'inconsistent' per
    ~17 minutes at 1 kHz if the noise model is right).
    """
    if dof <= 0:
        return 0.0
    k = float(dof)
    return k * (1.0 - 2.0 / (9.0 * k) + z * math.sqrt(2.0 / (9.0 * k))) ** 3


# --------------------------------------------------------------------------- the decision rules
#
# (pipeline.py re-exports these; they live here so that mypyc compiles them with the single solve.)
# Each rule of the pipeline written once, for one set (Python floats, as the single solve and the
# four_angles tick pass them) and for many (numpy columns, as solve_batch passes them): the rules are
# plain arithmetic and comparisons, and the few primitives that differ between the two (a
# selection, a minimum, a square root) dispatch on the argument's type.  The flows of
# :mod:`.solving` and :mod:`.batch` call them; neither writes a rule of its own.


def _where(cond: Any, a: Any, b: Any) -> Any:
    """a where cond, else b (np.where on arrays, a conditional expression on one value)."""
    if isinstance(cond, np.ndarray):
        return np.where(cond, a, b)
    return a if cond else b


def _minimum(a: Any, b: Any) -> Any:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return np.minimum(a, b)
    return min(a, b)


def _maximum(a: Any, b: Any) -> Any:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return np.maximum(a, b)
    return max(a, b)


def _sqrt(x: Any) -> Any:
    return np.sqrt(x) if isinstance(x, np.ndarray) else math.sqrt(x)


def _isfinite(x: Any) -> Any:
    return np.isfinite(x) if isinstance(x, np.ndarray) else math.isfinite(x)


def step_norm(d0: Any, d1: Any, d2: Any, d3: Any, d4: Any, d5: Any, ell: float) -> Any:
    """Size (m) of a pose step (dp, dtheta): sqrt(|dp|^2 + ell^2 |dtheta|^2), ell the platform's length."""
    return _sqrt(d0 * d0 + d1 * d1 + d2 * d2 + ell * ell * (d3 * d3 + d4 * d4 + d5 * d5))


def branch_radius(separation: Any, max_move: float) -> Any:
    """How far refinement may move a candidate (m): min(max_move, half the distance to the other candidate).

    A lower bound of the separation (the position part alone) gives a lower
    bound of the radius; it is exact wherever it reaches max_move.
    """
    return _minimum(max_move, 0.5 * separation)


def score(rr: Any, chi2_lin: Any, step: Any, radius: Any) -> Any:
    """A candidate's score: its linearised chi2 after one step, or its raw |r|^2 when that step leaves its branch."""
    return _where(step > radius, rr, chi2_lin)


def second_better(first: Any, second: Any) -> Any:
    """Whether the second of two candidates ranks before the first: a strictly lower score (ties keep the first)."""
    return second < first


def ambiguous(runner_up: Any, dof: int, threshold: float) -> Any:
    """The runner-up also fits within the noise: its score <= T(dof) (never with no redundancy)."""
    return (dof > 0) & (runner_up <= threshold)


def inconsistent(chi2: Any, dof: int, threshold: float) -> Any:
    """The measurements disagree beyond the noise: chi2 > T(dof) (never with no redundancy)."""
    return (dof > 0) & (chi2 > threshold)


def cost(chi2: Any, dof: int) -> Any:
    """chi2 / dof (about 1 when the data fit at the noise); with no redundancy 0 for an exact fit, else inf."""
    if dof > 0:
        return chi2 / dof
    return _where(chi2 == 0, 0.0, math.inf)


def gate_limits(gate: float, gate_kappa: float, gate_length_sigmas: float, condition: Any, rho_max: Any, sigma_length: float, sigma_encoder: float) -> tuple[Any, Any]:
    """(length limit m, angle limit rad) of the candidate gate (see :meth:`.pipeline.SolverTuning.gate_limits`).

    kappa = gate_kappa max(1, condition) (a non-finite condition counts as 1);
    sigma_pred = gate_length_sigmas sigma_L + kappa rho_max sigma_E for lengths,
    kappa sigma_E for angles; the limits are gate sigma_pred.
    """
    if isinstance(condition, np.ndarray):
        kappa = gate_kappa * np.maximum(1.0, np.where(np.isfinite(condition), condition, 1.0))
        sig_e = kappa * sigma_encoder
        return gate * (gate_length_sigmas * sigma_length + rho_max * sig_e), gate * sig_e
    c = float(condition)
    k = gate_kappa * max(1.0, c if math.isfinite(c) else 1.0)
    se = k * sigma_encoder
    return gate * (gate_length_sigmas * sigma_length + float(rho_max) * se), gate * se


def refine_scale(shortest_length: Any) -> Any:
    """rho_min (m) of the refinement's second-order stop test: the shortest measured leg, at least 1 mm."""
    return _maximum(1e-3, shortest_length)


def refine_converged(step: Any, rho_min: Any, tol: float) -> Any:
    """Refinement stops when the step (m) or its second-order remainder step^2 / rho_min is below tol."""
    return (step < tol) | (step * step / rho_min < tol)


def left_branch(step: Any, moved: Any, radius: Any) -> Any:
    """Refinement left its candidate's branch: a non-finite step, or moved (m) beyond the branch radius.

    moved is the distance from the closed-form pose; the sum of the step
    norms is an upper bound of it, so only a sum above the radius needs it.
    """
    return ~_isfinite(step) | (moved > radius) if isinstance(step, np.ndarray) else not math.isfinite(step) or moved > radius


def largest_residual(res: Any) -> Any:
    """Index of the largest |residual| (the first on ties), per row of an array: lengths_only's worst sensor."""
    if isinstance(res, np.ndarray):
        return np.argmax(np.abs(res), axis=-1)
    return max(range(len(res)), key=lambda j: abs(res[j]))


def diverged(step: Any, moved: Any, lim: float) -> Any:
    """lengths_only: a non-finite step, or a step or total move above lim (m; SolverTuning.newton_diverge)."""
    if isinstance(step, np.ndarray):
        return ~np.isfinite(step) | (step > lim) | (moved > lim)
    return not math.isfinite(step) or step > lim or moved > lim


def singular(condition: Any, lim: float) -> Any:
    """lengths_only: the final Jacobian's condition number is not below lim (SolverTuning.newton_singular_cond)."""
    return ~(condition < lim) if isinstance(condition, np.ndarray) else not condition < lim


# --------------------------------------------------------------------------- constants


class Consts:
    """Per-geometry constants of the single solve (read-only after build)."""

    def __init__(self, g: Geometry):
        self.geometry_ref = weakref.ref(g)
        self.a: list[Vec] = [tuple(float(x) for x in leg.base) for leg in g.legs]  # type: ignore[misc]
        self.b: list[Vec] = [tuple(float(x) for x in leg.platform) for leg in g.legs]  # type: ignore[misc]
        self.u: list[Vec] = [tuple(float(x) for x in leg.u) for leg in g.legs]  # type: ignore[misc]
        self.v: list[Vec] = [tuple(float(x) for x in leg.v) for leg in g.legs]  # type: ignore[misc]
        self.w: list[Vec] = [tuple(float(x) for x in leg.w) for leg in g.legs]  # type: ignore[misc]
        self.ap: list[Vec] = [tuple(float(x) for x in p.base) for p in g.passive_legs]  # type: ignore[misc]
        self.bp: list[Vec] = [tuple(float(x) for x in p.platform) for p in g.passive_legs]  # type: ignore[misc]
        self.len_range = [(leg.min_length, leg.max_length) for leg in g.legs] + [(p.min_length, p.max_length) for p in g.passive_legs]
        self.len_lo: list[float] = [float(lo) for lo, _ in self.len_range]
        self.len_hi: list[float] = [float(hi) for _, hi in self.len_range]
        self.t1_range = [leg.t1_range for leg in g.legs]
        self.t2_range = [leg.t2_range for leg in g.legs]
        s = g.sensors
        self.wL = 1.0 / s.length_sigma
        self.wP = 1.0 / s.passive_sigma
        self.wE = 1.0 / s.encoder_sigma
        # characteristic length of the platform (m): converts rotation to displacement
        self.ell = max(1e-3, sum(math.sqrt(x * x + y * y + z * z) for x, y, z in self.b) / 6.0)
        # every length sensor's joints, axes and weight as native floats, in Obs order (actuated legs, then passive)
        zero: Vec = (0.0, 0.0, 0.0)
        self.lenj: list[Joint] = [Joint(a, b, u, v, w, self.wL) for a, b, u, v, w in zip(self.a, self.b, self.u, self.v, self.w)]
        self.lenj += [Joint(a, b, zero, zero, zero, self.wP) for a, b in zip(self.ap, self.bp)]
        self.pairs: dict[tuple[int, int], Any] = {}
        self.passive: Any = None  # built lazily by methods.passive_consts
        self.extra: dict[Any, Any] = {}  # small per-geometry caches (gate plans, method resolution)


_CACHE: "weakref.WeakKeyDictionary[Geometry, Consts]" = weakref.WeakKeyDictionary()


class _Last:
    """The geometry of the last :func:`consts` call and its constants (one machine per daemon: a
    weak reference compared by identity is cheaper than the weak dictionary's lookup).  One
    attribute holding both, replaced whole, so that a thread never sees one without the other."""

    def __init__(self) -> None:
        self.pair: tuple[Any, Consts] | None = None


_LAST = _Last()


def consts(g: Geometry) -> Consts:
    """The cached :class:`Consts` of geometry `g` (built on first use)."""
    last = _LAST.pair
    if last is not None and last[0]() is g:
        return last[1]
    try:
        c = _CACHE[g]
    except KeyError:
        c = Consts(g)
        _CACHE[g] = c
    _LAST.pair = (c.geometry_ref, c)
    return c


# --------------------------------------------------------------------------- observations


class Obs:
    """One measurement as flat float lists (see module docstring for the order)."""

    __slots__ = ("L", "P", "enc", "names", "n", "has_t1", "has_t2", "key", "encl")

    def __init__(self, m: Measurement, n_passive: int):
        self.L = m.lengths
        self.P = m.passive[:n_passive] if n_passive else ()
        # enc[i] = (t1, t2 or None) or None, i = 0..5
        enc: list[tuple[float, float | None] | None] = [None] * 6
        key = len(self.P)
        for leg, pair in m.angles.items():
            enc[leg - 1] = pair
            key |= (1 << (2 * leg)) | ((pair[1] is not None) << (2 * leg + 1))
        self.enc = enc
        self.key = key  # the sensor pattern: which encoders are present, how many passive lengths
        layout = _LAYOUTS.get(key)
        if layout is None:
            has_t1 = [e is not None for e in enc]
            has_t2 = [e is not None and e[1] is not None for e in enc]
            names = measurement_names(has_t1, has_t2, len(self.P))
            encl = tuple((i, has_t2[i]) for i in range(6) if has_t1[i])
            layout = (has_t1, has_t2, names, encl, len(names))
            _LAYOUTS[key] = layout
        self.has_t1, self.has_t2, self.names, self.encl, self.n = layout


def measurement_names(has_t1: Sequence[bool], has_t2: Sequence[bool], n_passive: int) -> list[str]:
    """The measurement order of a sensor pattern: L1..L6, the passive lengths, then t1_i (t2_i) by leg."""
    out = [name("length", i) for i in range(1, 7)] + [name("passive", 7 + k) for k in range(n_passive)]
    for i in range(6):
        if has_t1[i]:
            out.append(name("t1", i + 1))
            if has_t2[i]:
                out.append(name("t2", i + 1))
    return out


_LAYOUTS: dict[int, tuple[list[bool], list[bool], list[str], tuple[tuple[int, bool], ...], int]] = {}
"""Per sensor pattern: presence flags, names, the encoder legs in Obs order as (leg index, has t2),
and the number of measurements (at most 3 * 4^6 patterns; shared, read-only)."""


def leg_point(C: Consts, i: int, rho: float, t1: float, t2: float) -> Vec:
    """B_i = a_i + rho n(t1, t2), base frame (leg index i is 0-based)."""
    s2, c2 = math.sin(t2), math.cos(t2)
    s1, c1 = math.sin(t1), math.cos(t1)
    u, v, w, a = C.u[i], C.v[i], C.w[i], C.a[i]
    k = rho * c2
    return (
        a[0] + rho * s2 * u[0] + k * (c1 * w[0] - s1 * v[0]),
        a[1] + rho * s2 * u[1] + k * (c1 * w[1] - s1 * v[1]),
        a[2] + rho * s2 * u[2] + k * (c1 * w[2] - s1 * v[2]),
    )


# --------------------------------------------------------------------------- the sensor model on floats
#
# Written for the ahead-of-time compiler: the joints are native objects with float fields
# (:class:`Joint`), the pose is passed as unboxed tuples, and each measurement's weighted residual
# and row go straight to a :class:`Sink` method with float arguments, so that the compiled step
# allocates no Python float per Jacobian entry.  Interpreted, the same source is the oracle.


class Joint:
    """One leg's constants as floats: base joint a (base frame, m), platform joint b (platform
    frame, m), the U-joint axes u, v, w (base frame; zero for a passive leg) and the weight
    1/sigma (1/m) of its length sensor."""

    def __init__(self, a: Vec, b: Vec, u: Vec, v: Vec, w: Vec, weight: float) -> None:
        self.ax: float = a[0]
        self.ay: float = a[1]
        self.az: float = a[2]
        self.bx: float = b[0]
        self.by: float = b[1]
        self.bz: float = b[2]
        self.u0: float = u[0]
        self.u1: float = u[1]
        self.u2: float = u[2]
        self.v0: float = v[0]
        self.v1: float = v[1]
        self.v2: float = v[2]
        self.w0: float = w[0]
        self.w1: float = w[1]
        self.w2: float = w[2]
        self.weight: float = weight


def leg_vector(jt: Joint, p: Vec, R: Mat) -> tuple[float, float, float, float, float, float, float]:
    """(d, q, rho) of a leg: q = R b (the platform joint's lever arm), d = p + q - a (joint to joint),
    base frame, m; rho = |d| (the leg's length)."""
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = R
    bx, by, bz = jt.bx, jt.by, jt.bz
    qx = r00 * bx + r01 * by + r02 * bz
    qy = r10 * bx + r11 * by + r12 * bz
    qz = r20 * bx + r21 * by + r22 * bz
    dx = p[0] + qx - jt.ax
    dy = p[1] + qy - jt.ay
    dz = p[2] + qz - jt.az
    return dx, dy, dz, qx, qy, qz, math.sqrt(dx * dx + dy * dy + dz * dz)


def ujoint_xy(jt: Joint, dx: float, dy: float, dz: float) -> tuple[float, float, float]:
    """(X, Y, s) of leg vector d in its U-joint frame: t1 = atan2(Y, X), t2 = atan2(s, sqrt(X^2 + Y^2)).

    X = d.w, Y = -d.v, s = d.u (the leg's axes).
    """
    return (dx * jt.w0 + dy * jt.w1 + dz * jt.w2, -(dx * jt.v0 + dy * jt.v1 + dz * jt.v2), dx * jt.u0 + dy * jt.u1 + dz * jt.u2)


class Sink:
    """Receives what :func:`linearise_into` computes, one measurement at a time in Obs order: the
    weighted residual r and the weighted row (j0..j5) = d(predicted)/d(dp, dtheta)."""

    def add(self, r: float, j0: float, j1: float, j2: float, j3: float, j4: float, j5: float) -> None:
        raise NotImplementedError


class RowList(Sink):
    """A sink that keeps the rows as 6-tuples (what :func:`linearise` returns)."""

    def __init__(self) -> None:
        self.rows: list[tuple[float, ...]] = []

    def add(self, r: float, j0: float, j1: float, j2: float, j3: float, j4: float, j5: float) -> None:
        self.rows.append((j0, j1, j2, j3, j4, j5))


def linearise_into(C: Consts, o: Obs, p: Vec, R: Mat, sink: Sink | None) -> list[float]:
    """Weighted residuals at (p, R), each with its Jacobian row handed to `sink` (none: residuals only).

    The one definition of the sensor model on floats (the vectorised one is
    :mod:`.sensors`): length rho = |d|, gradient n = d / rho; t1 = atan2(Y, X),
    gradient -(X v + Y w) / (X^2 + Y^2); t2 = atan2(s, h), h = sqrt(X^2 + Y^2),
    gradient (h u - (s / h) (d - s u)) / rho^2 (see :func:`ujoint_xy`); a row
    w.r.t. x = (dp, dtheta) of a reading with gradient g w.r.t. d is (g, q x g).
    dp in metres (base frame), dtheta a small rotation vector in the base frame
    (R <- Rot(dtheta) R); residual = J dx to first order.  Residuals are
    measured minus predicted, times 1/sigma, in Obs order.
    """
    res: list[float] = []
    L = o.L
    nL = len(L)
    P = o.P
    nlen = 6 + len(P)
    joints = C.lenj
    for k in range(nlen):
        jt = joints[k]
        dx, dy, dz, qx, qy, qz, rho = leg_vector(jt, p, R)
        w = jt.weight
        r = ((L[k] if k < nL else P[k - nL]) - rho) * w
        res.append(r)
        if sink is not None:
            f = w / rho
            gx, gy, gz = dx * f, dy * f, dz * f
            sink.add(r, gx, gy, gz, qy * gz - qz * gy, qz * gx - qx * gz, qx * gy - qy * gx)
    wE = C.wE
    enc = o.enc
    for i, has2 in o.encl:
        e = enc[i]
        assert e is not None
        jt = joints[i]
        # the leg's vector once more (15 flops): keeping the length loop's would box 7 floats per leg
        dx, dy, dz, qx, qy, qz, rho = leg_vector(jt, p, R)
        X, Y, s = ujoint_xy(jt, dx, dy, dz)
        hh = max(X * X + Y * Y, 1e-300)
        t = e[0] - math.atan2(Y, X)
        r = (t if -math.pi < t <= math.pi else wrap(t)) * wE
        res.append(r)
        if sink is not None:
            f = -wE / hh
            gx = f * (X * jt.v0 + Y * jt.w0)
            gy = f * (X * jt.v1 + Y * jt.w1)
            gz = f * (X * jt.v2 + Y * jt.w2)
            sink.add(r, gx, gy, gz, qy * gz - qz * gy, qz * gx - qx * gz, qx * gy - qy * gx)
        if has2:
            t2 = e[1]
            assert t2 is not None
            h = math.sqrt(hh)
            r = (t2 - math.atan2(s, h)) * wE
            res.append(r)
            if sink is not None:
                f1 = wE * h / (rho * rho)
                f2 = wE * s / (h * rho * rho)
                gx = f1 * jt.u0 - f2 * (dx - s * jt.u0)
                gy = f1 * jt.u1 - f2 * (dy - s * jt.u1)
                gz = f1 * jt.u2 - f2 * (dz - s * jt.u2)
                sink.add(r, gx, gy, gz, qy * gz - qz * gy, qz * gx - qx * gz, qx * gy - qy * gx)
    return res


def linearise(C: Consts, o: Obs, p: Vec, R: Mat, rows: bool = True) -> tuple[list[float], list[tuple[float, ...]]]:
    """Weighted residuals and weighted Jacobian rows (6-tuples, one per measurement) at (p, R),
    as :func:`linearise_into` defines them; rows=False: residuals only (the rows list is empty)."""
    if not rows:
        return linearise_into(C, o, p, R, None), []
    sink = RowList()
    res = linearise_into(C, o, p, R, sink)
    return res, sink.rows


def residuals(C: Consts, o: Obs, p: Vec, R: Mat) -> list[float]:
    """Weighted residuals (measured - predicted) / sigma, in Obs order (:func:`linearise_into` without rows)."""
    return linearise_into(C, o, p, R, None)


class NormalEq(Sink):
    """The normal equations N = J^T J (6x6, upper triangle kept) and g = J^T r of the rows added,
    and their Cholesky solve."""

    def __init__(self) -> None:
        self.n00 = self.n01 = self.n02 = self.n03 = self.n04 = self.n05 = 0.0
        self.n11 = self.n12 = self.n13 = self.n14 = self.n15 = 0.0
        self.n22 = self.n23 = self.n24 = self.n25 = 0.0
        self.n33 = self.n34 = self.n35 = 0.0
        self.n44 = self.n45 = 0.0
        self.n55 = 0.0
        self.g0 = self.g1 = self.g2 = self.g3 = self.g4 = self.g5 = 0.0

    def add(self, r: float, j0: float, j1: float, j2: float, j3: float, j4: float, j5: float) -> None:
        self.n00 += j0 * j0; self.n01 += j0 * j1; self.n02 += j0 * j2; self.n03 += j0 * j3; self.n04 += j0 * j4; self.n05 += j0 * j5
        self.n11 += j1 * j1; self.n12 += j1 * j2; self.n13 += j1 * j3; self.n14 += j1 * j4; self.n15 += j1 * j5
        self.n22 += j2 * j2; self.n23 += j2 * j3; self.n24 += j2 * j4; self.n25 += j2 * j5
        self.n33 += j3 * j3; self.n34 += j3 * j4; self.n35 += j3 * j5
        self.n44 += j4 * j4; self.n45 += j4 * j5
        self.n55 += j5 * j5
        self.g0 += j0 * r; self.g1 += j1 * r; self.g2 += j2 * r; self.g3 += j3 * r; self.g4 += j4 * r; self.g5 += j5 * r  # fmt: skip

    def solve(self, factor: bool = False) -> tuple[list[float] | None, list[list[float]] | None]:
        """x = N^-1 g and (factor=True) the Cholesky factor of N; (None, None) when singular.

        A pivot below 1e-14 times the largest diagonal entry counts as
        singular.  Straight-line code: about 4x faster than the loop form at n = 6.
        """
        tol = 1e-14 * max(self.n00, self.n11, self.n22, self.n33, self.n44, self.n55)
        s = self.n00
        if s <= tol:
            return None, None
        l00 = math.sqrt(s)
        i0 = 1.0 / l00
        l10 = self.n01 * i0
        l20 = self.n02 * i0
        l30 = self.n03 * i0
        l40 = self.n04 * i0
        l50 = self.n05 * i0
        s = self.n11 - l10 * l10
        if s <= tol:
            return None, None
        l11 = math.sqrt(s)
        i1 = 1.0 / l11
        l21 = (self.n12 - l20 * l10) * i1
        l31 = (self.n13 - l30 * l10) * i1
        l41 = (self.n14 - l40 * l10) * i1
        l51 = (self.n15 - l50 * l10) * i1
        s = self.n22 - l20 * l20 - l21 * l21
        if s <= tol:
            return None, None
        l22 = math.sqrt(s)
        i2 = 1.0 / l22
        l32 = (self.n23 - l30 * l20 - l31 * l21) * i2
        l42 = (self.n24 - l40 * l20 - l41 * l21) * i2
        l52 = (self.n25 - l50 * l20 - l51 * l21) * i2
        s = self.n33 - l30 * l30 - l31 * l31 - l32 * l32
        if s <= tol:
            return None, None
        l33 = math.sqrt(s)
        i3 = 1.0 / l33
        l43 = (self.n34 - l40 * l30 - l41 * l31 - l42 * l32) * i3
        l53 = (self.n35 - l50 * l30 - l51 * l31 - l52 * l32) * i3
        s = self.n44 - l40 * l40 - l41 * l41 - l42 * l42 - l43 * l43
        if s <= tol:
            return None, None
        l44 = math.sqrt(s)
        i4 = 1.0 / l44
        l54 = (self.n45 - l50 * l40 - l51 * l41 - l52 * l42 - l53 * l43) * i4
        s = self.n55 - l50 * l50 - l51 * l51 - l52 * l52 - l53 * l53 - l54 * l54
        if s <= tol:
            return None, None
        l55 = math.sqrt(s)
        i5 = 1.0 / l55
        y0 = self.g0 * i0
        y1 = (self.g1 - l10 * y0) * i1
        y2 = (self.g2 - l20 * y0 - l21 * y1) * i2
        y3 = (self.g3 - l30 * y0 - l31 * y1 - l32 * y2) * i3
        y4 = (self.g4 - l40 * y0 - l41 * y1 - l42 * y2 - l43 * y3) * i4
        y5 = (self.g5 - l50 * y0 - l51 * y1 - l52 * y2 - l53 * y3 - l54 * y4) * i5
        x5 = y5 * i5
        x4 = (y4 - l54 * x5) * i4
        x3 = (y3 - l43 * x4 - l53 * x5) * i3
        x2 = (y2 - l32 * x3 - l42 * x4 - l52 * x5) * i2
        x1 = (y1 - l21 * x2 - l31 * x3 - l41 * x4 - l51 * x5) * i1
        x0 = (y0 - l10 * x1 - l20 * x2 - l30 * x3 - l40 * x4 - l50 * x5) * i0
        if not factor:
            return [x0, x1, x2, x3, x4, x5], None
        return [x0, x1, x2, x3, x4, x5], [[l00, 0.0, 0.0, 0.0, 0.0, 0.0], [l10, l11, 0.0, 0.0, 0.0, 0.0], [l20, l21, l22, 0.0, 0.0, 0.0], [l30, l31, l32, l33, 0.0, 0.0], [l40, l41, l42, l43, l44, 0.0], [l50, l51, l52, l53, l54, l55]]


def normal_equations(res: Sequence[float], rows: Sequence[Sequence[float]]) -> NormalEq:
    """The :class:`NormalEq` of residuals and rows given as lists (the diagnosis' re-fits)."""
    ne = NormalEq()
    for row, r in zip(rows, res):
        ne.add(r, row[0], row[1], row[2], row[3], row[4], row[5])
    return ne


def leverages(Lm: list[list[float]], rows: Sequence[Sequence[float]]) -> list[float]:
    """Diagonal of the hat matrix J (J^T J)^-1 J^T, one per row (Lm: the Cholesky factor of J^T J)."""
    out = []
    for row in rows:
        # h = row^T N^-1 row = |L^-1 row|^2
        n = len(row)
        y = [0.0] * n
        for i in range(n):
            Li = Lm[i]
            y[i] = (row[i] - sum(Li[k] * y[k] for k in range(i))) / Li[i]
        out.append(sum(x * x for x in y))
    return out


def gate_residuals(C: Consts, o: Obs, p: Vec, R: Mat, plan: list[tuple[int, int, int]], lim_l: float, lim_e: float) -> tuple[list[float], float] | None:
    """The selected measurements' misfit at (p, R) against per-kind limits (the candidate gate).

    plan: (column in Obs order, kind, index) per measurement to gate, kind 0 =
    actuated length of leg index, 1 = passive length, 2 = t1 of leg index, 3 =
    t2 of leg index.  lim_l (m) applies to lengths (kinds 0 and 1), lim_e (rad)
    to encoders.  Returns None when every residual is
    within its limit, else (the weighted residuals of the items in a vector
    of all o.n measurements, zeros elsewhere; the sum of their squares).
    Residuals are measured minus predicted, as in :func:`residuals`.
    """
    far = False
    cols: list[int] = []
    got: list[float] = []
    joints = C.lenj
    for col, kind, i in plan:
        jt = joints[6 + i] if kind == 1 else joints[i]
        dx, dy, dz, _, _, _, rho = leg_vector(jt, p, R)
        if kind < 2:  # a length (actuated, passive)
            r = (o.L[i] if kind == 0 else o.P[i]) - rho
            lim = lim_l
            rw = r * jt.weight
        else:
            X, Y, s = ujoint_xy(jt, dx, dy, dz)
            e = o.enc[i]
            assert e is not None
            if kind == 2:
                r = wrap(e[0] - math.atan2(Y, X))
            else:
                t2 = e[1]
                assert t2 is not None
                r = t2 - math.atan2(s, math.sqrt(X * X + Y * Y))
            lim = lim_e
            rw = r * C.wE
        cols.append(col)
        got.append(rw)
        if abs(r) > lim:
            far = True
    if not far:
        return None
    out = [0.0] * o.n
    ss = 0.0
    for k in range(len(cols)):
        out[cols[k]] = got[k]
        ss += got[k] * got[k]
    # = sum of squares over `out`: the zeros add nothing, exactly
    return out, ss
