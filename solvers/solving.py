"""`solve`: one measurement -> one :class:`Solution` (pure, no I/O).

Pipeline of the closed-form methods (six_angles, four_angles, three_angles,
passive_legs):

1. The closed form (:mod:`.methods`) gives every candidate pose that satisfies
   the measurements it used.
2. Each candidate is linearised over *all* measurements present (six lengths,
   passive lengths, every encoder), each weighted by 1/sigma of its sensor
   (``geometry.sensors``: length_sigma, passive_sigma, encoder_sigma).  Its
   score is the predicted weighted least-squares cost after one Gauss-Newton
   step, chi2_lin = |r|^2 - g.dx (r weighted residuals, g = J^T r).  A
   candidate whose step would leave its own branch (move more than half the
   distance to the nearest other candidate, or more than ``max_move``) is scored
   by its raw |r|^2 instead.  Candidates are ordered by score.
3. Tests, with dof = (number of measurements) - 6 and the chi-square upper
   quantile T(dof) at false-alarm probability 1e-6 (Wilson-Hilferty,
   :meth:`.pipeline.SolverTuning.threshold`):
   - AMBIGUOUS when the runner-up also scores <= T (it fits within the noise);
     both poses are returned, best first, pose = the best, not valid.
   - INCONSISTENT when the best, after refinement, has chi2 > T; ``worst``
     names the measurement that disagrees most (:func:`.pipeline.diagnose`:
     Baarda's w-test at the unconstrained least-squares fit, then a re-fit
     without it), which under a single faulty sensor is that sensor.
   - otherwise UNIQUE.
4. Refinement (default on): Gauss-Newton on all weighted measurements from the
   best candidate, at most ``max_iterations`` steps, stopping when the step
   (position plus ell x rotation, m) or its second-order remainder
   |dx|^2 / rho_min falls below ``tol``.  It must stay on the candidate's
   branch: if the accumulated move exceeds the branch radius (see 2.) the
   refinement is dropped and the closed-form pose kept (``refined=False``,
   message says so).

``residuals`` holds measured minus predicted in SI units (m, rad): after
refinement for every measurement present, without refinement for the
measurements the closed form did not use.  ``cost`` = chi2 / dof (about 1
when the data fit at the noise).

lengths_only is the classic baseline: Newton-Raphson on the six lengths from
the explicit warm start ``prior`` (default: the geometry's home pose),
analytic Jacobian, stopping when the step is below 1e-12 m.  Its outcomes are
kept apart: converged -> UNIQUE (or INCONSISTENT if encoders / passive legs
present disagree: a wrong assembly mode shows up there), diverged and
capped -> NO_SOLUTION, singular (numpy condition number of the final
Jacobian above 1e12, or a singular solve) -> DEGENERATE; the message starts
with the outcome word.

Every constant these steps compare against (gate, kappa, chi-square quantile,
max_move, iteration caps, tolerances) is a field of
:class:`.pipeline.SolverTuning`; ``solve(..., tuning=...)`` overrides them.
"""

from __future__ import annotations

import functools
import math
from typing import Sequence

import numpy as np

from . import kernel as K
from . import methods as Mth
from .geometry import Geometry
from .measurement import Measurement
from .pose import Pose
from .codes import METHOD_CODES, METHOD_SPECS, METHODS, STATUS_CODES, Reason, method_spec
from .sensors import name, parse, to_geometric
from .errors import MeasurementError
from .pipeline import DEFAULT_TUNING, SolverTuning, diagnose
from .solution import Solution, Status

__all__ = ["METHODS", "METHOD_CODES", "STATUS_CODES", "solve"]

# --------------------------------------------------------------------------- helpers


def _rotation_array(R: Sequence[float]) -> dict[str, np.ndarray]:
    """The 3x3 rotation array of a pose made by make_pose (built on first use)."""
    # R is orthonormal to round-off (closed forms and Rodrigues updates), so it
    # is stored as is rather than rebuilt from q (same matrix to ~1e-16).
    return {"_R": np.array(R, dtype=float).reshape(3, 3)}


def _pose_arrays(p: Sequence[float], R: Sequence[float]) -> dict[str, np.ndarray]:
    """position, quaternion and rotation arrays of a pose given as tuples."""
    return {"position": np.array(p, dtype=float), "quaternion": np.array(K.mat_to_quat(R)), **_rotation_array(R)}


def make_pose(p: Sequence[float], R: Sequence[float]) -> Pose:
    """A Pose from a position tuple and a row-major rotation, without numpy round trips.

    position and quaternion are set at once (every consumer reads them); the
    rotation matrix is built on first use of ``pose.rotation``.
    """
    return Pose._deferred(functools.partial(_rotation_array, R), {"position": np.array(p, dtype=float), "quaternion": np.array(K.mat_to_quat(R))})


def _eager_pose(p: Sequence[float], R: Sequence[float]) -> Pose:
    """make_pose(p, R) with the rotation matrix built at once (Newton's pose: it is the next call's prior)."""
    pose = object.__new__(Pose)
    pose.__dict__.update(_pose_arrays(p, R))
    return pose


def _deferred_pose(p: Sequence[float], R: Sequence[float]) -> Pose:
    """make_pose(p, R) with every array built on first use (runner-up candidates are rarely read)."""
    return Pose._deferred(functools.partial(_pose_arrays, p, R))


def pose_tuple(pose: Pose) -> tuple[K.Vec, K.Mat]:
    p = pose.position
    return (float(p[0]), float(p[1]), float(p[2])), K.quat_to_mat(pose.quaternion)


def distance(C: K.Consts, a: tuple[K.Vec, K.Mat], b: tuple[K.Vec, K.Mat]) -> float:
    """Scaled distance between poses: sqrt(|dp|^2 + (ell * angle)^2), metres."""
    (p1, R1), (p2, R2) = a, b
    dp2 = (p1[0] - p2[0]) ** 2 + (p1[1] - p2[1]) ** 2 + (p1[2] - p2[2]) ** 2
    ang = K.rotation_angle(R1, R2)
    return math.sqrt(dp2 + (C.ell * ang) ** 2)


def _step_norm(C: K.Consts, dx: Sequence[float]) -> float:
    return K.step_norm(dx[0], dx[1], dx[2], dx[3], dx[4], dx[5], C.ell)  # type: ignore[no-any-return]


def _weights(C: K.Consts, o: K.Obs) -> list[float]:
    """1/sigma per measurement in Obs order (cached per sensor pattern; do not modify)."""
    key = ("weights", o.key)
    w = C.extra.get(key)
    if w is None:
        w = [C.wL] * 6 + [C.wP] * len(o.P) + [C.wE] * (o.n - 6 - len(o.P))
        C.extra[key] = w
    return w  # type: ignore[no-any-return]


class _Cand:
    """A scored candidate pose (p, R): its weighted residuals, Gauss-Newton step dx (None: not
    linearised or singular), |r|^2, linearised chi2 after the step, the step's size (m) and score."""

    __slots__ = ("p", "R", "res", "dx", "rr", "chi2_lin", "step", "score")

    def __init__(self, p: K.Vec, R: K.Mat, res: list[float], dx: list[float] | None, rr: float, chi2_lin: float, step: float) -> None:
        self.p: K.Vec = p
        self.R: K.Mat = R
        self.res: list[float] = res
        self.dx: list[float] | None = dx
        self.rr: float = rr
        self.chi2_lin: float = chi2_lin
        self.step: float = step
        self.score: float = chi2_lin


def _sumsq(xs: list[float]) -> float:
    s = 0.0
    for x in xs:
        s += x * x
    return s


class _Lin(_Cand):
    """One candidate linearised over all measurements: its weighted residuals, step and scores.

    One weighted Gauss-Newton step: :func:`.kernel.linearise_into` the normal
    equations (:class:`.kernel.NormalEq`) and their Cholesky solve.
    """

    __slots__ = ()

    def __init__(self, C: K.Consts, o: K.Obs, p: K.Vec, R: K.Mat):
        ne = K.NormalEq()
        res = K.linearise_into(C, o, p, R, ne)
        dx: list[float] | None = ne.solve()[0]
        rr = _sumsq(res)
        if dx is None:
            super().__init__(p, R, res, None, rr, rr, math.inf)
        else:
            gdx = ne.g0 * dx[0] + ne.g1 * dx[1] + ne.g2 * dx[2] + ne.g3 * dx[3] + ne.g4 * dx[4] + ne.g5 * dx[5]
            super().__init__(p, R, res, dx, rr, max(0.0, rr - gdx), _step_norm(C, dx))


def _refine(C: K.Consts, o: K.Obs, lin: _Cand, radius: float, max_iter: int, tol: float) -> tuple[K.Vec, K.Mat, int, bool, str]:
    """Gauss-Newton from lin's candidate; returns (p, R, iterations, kept, note)."""
    start = (lin.p, lin.R)
    p, R = lin.p, lin.R
    dx = lin.dx
    s = lin.step  # _step_norm(C, dx)
    rho_min = K.refine_scale(min(o.L))
    it = 0
    acc = 0.0  # sum of step norms: an upper bound of the distance moved (triangle inequality)
    while dx is not None and it < max_iter:
        p = (p[0] + dx[0], p[1] + dx[1], p[2] + dx[2])
        R = K.rotate_left(dx[3], dx[4], dx[5], R)
        it += 1
        acc += s
        # the distance moved only when the sum of the steps (its upper bound) passes the radius
        if K.left_branch(s, distance(C, start, (p, R)) if acc > radius else 0.0, radius):
            return start[0], start[1], it, False, f"refinement left the candidate's branch (moved more than {radius:.3g} m); closed-form pose kept"
        if K.refine_converged(s, rho_min, tol):
            break
        nl = _Lin(C, o, p, R)
        dx, s = nl.dx, nl.step
    if dx is None and it == 0:
        return p, R, 0, False, "refinement skipped: the weighted Jacobian is rank-deficient"
    return p, R, it, True, ""


class _Raw(_Cand):
    """A candidate scored by its raw residuals only (clearly not a fit; see :func:`_gated`)."""

    __slots__ = ()

    def __init__(self, p: K.Vec, R: K.Mat, res: list[float], rr: float | None = None):
        """res: weighted residuals; rr: sum of their squares when already known."""
        r2 = _sumsq(res) if rr is None else rr
        super().__init__(p, R, res, None, r2, r2, math.inf)


def _gated(C: K.Consts, o: K.Obs, cf: Mth.ClosedForm, tu: SolverTuning, ensure_one: bool = True) -> list[_Cand]:
    """Score several candidates; only the plausible ones are linearised (the costly part).

    A candidate's unused measurements are compared with the uncertainty the
    closed form itself propagates from the encoders (:meth:`SolverTuning.gate_limits`:
    sigma_pred = 3 sigma_L + kappa rho_max sigma_E for lengths (m), kappa sigma_E
    for angles, kappa = 5 max(1, condition)).  A candidate off by more than
    gate sigma_pred on some measurement cannot become a fit within the noise by refinement and is
    scored by its raw cost; at least the best raw candidate is always linearised.
    """
    key = (cf.used, o.key)
    items = C.extra.get(key)
    if items is None:
        items = []
        for k, nm in enumerate(o.names):
            if nm in cf.used:
                continue
            kind, leg = parse(nm)
            items.append((k, _GATE_KIND[kind], leg - 7 if kind == "passive" else leg - 1))
        if len(C.extra) > 4096:
            C.extra.clear()
        C.extra[key] = items
    lim_l, lim_e = tu.gate_limits(cf.condition, max(o.L), 1.0 / C.wL, 1.0 / C.wE)
    raws: list[_Cand | None] = []
    for p, R in cf.candidates:
        far = K.gate_residuals(C, o, p, R, items, lim_l, lim_e)
        raws.append(None if far is None else _Raw(p, R, far[0], far[1]))
    if ensure_one and None not in raws:
        # the best raw one (the first on ties) is linearised
        b = 0
        for k in range(1, len(raws)):
            if K.second_better(raws[b].rr, raws[k].rr):  # type: ignore[union-attr]
                b = k
        raws[b] = None
    out: list[_Cand] = []
    for k, r in enumerate(raws):
        if r is None:
            p, R = cf.candidates[k]
            out.append(_Lin(C, o, p, R))
        else:
            out.append(r)
    return out


_GATE_KIND = {"length": 0, "passive": 1, "t1": 2, "t2": 3}
"""Sensor kind -> the kind code of kernel.gate_residuals' plan."""


def _radius2(C: K.Consts, a: tuple[K.Vec, K.Mat], b: tuple[K.Vec, K.Mat], max_move: float) -> float:
    """Branch radius of two candidates: min(max_move, half their distance)."""
    p0, p1 = a[0], b[0]
    dp = math.sqrt((p0[0] - p1[0]) ** 2 + (p0[1] - p1[1]) ** 2 + (p0[2] - p1[2]) ** 2)
    # |dp| is a lower bound of the distance: skip the rotation angle when it already decides
    sep = dp if dp >= 2 * max_move else distance(C, a, b)
    return K.branch_radius(sep, max_move)  # type: ignore[no-any-return]


def _pick_root(C: K.Consts, o: K.Obs, cf: Mth.ClosedForm, pair: list[tuple[K.Vec, K.Mat]], tu: SolverTuning) -> _Cand:
    """three_angles: of the two rotation roots found for one B_j, the one with the better weighted score."""
    two = _gated(C, o, Mth.ClosedForm(list(pair), cf.used, cf.condition), tu, ensure_one=False)
    rad = _radius2(C, pair[0], pair[1], tu.max_move)
    s0 = K.score(two[0].rr, two[0].chi2_lin, two[0].step, rad)
    s1 = K.score(two[1].rr, two[1].chi2_lin, two[1].step, rad)
    return two[1] if K.second_better(s0, s1) else two[0]


# --------------------------------------------------------------------------- method choice


def _full_legs(o: K.Obs) -> list[int]:
    return [i for i in range(6) if o.has_t2[i]]


def _has(o: K.Obs, i: int, need: str) -> bool:
    """Whether leg i (0-based) carries the encoders `need` ("t1t2" or "t1") of a method's leg slot."""
    return o.has_t2[i] if need == "t1t2" else o.has_t1[i]


def _default_legs(o: K.Obs, slots: Sequence[str]) -> list[int] | None:
    """The legs a method uses when none are given: per slot in order, the first free leg with its encoders.

    A "t1" slot prefers a leg with t1 only (a leg with both is better kept for a "t1t2" slot).
    """
    out: list[int] = []
    for need in slots:
        free = [i for i in range(6) if i not in out and _has(o, i, need)]
        if need == "t1":
            free = [i for i in free if not o.has_t2[i]] + [i for i in free if o.has_t2[i]]
        if not free:
            return None
        out.append(free[0])
    return out


def _auto(C: K.Consts, o: K.Obs, legs0: list[int] | None) -> str:
    """The method "auto" runs: the first of METHOD_SPECS (in their order) whose sensors are present."""
    for spec in METHOD_SPECS.values():
        if spec.legs:
            if legs0 is None:
                if _default_legs(o, spec.legs) is None:
                    continue
            elif len(legs0) != len(spec.legs) or not all(_has(o, i, need) for i, need in zip(legs0, spec.legs)):
                continue
            return spec.name
        if legs0 is not None:
            continue
        if spec.passive:
            if len(o.P) == spec.passive and Mth.passive_consts(C).inverse is not None:
                return spec.name
            continue
        return spec.name
    # legs given but their encoders fit no method: the first method taking that many legs says what is missing
    for spec in METHOD_SPECS.values():
        if legs0 is not None and len(spec.legs) == len(legs0):
            return spec.name
    raise ValueError("legs= with method auto needs " + " or ".join(sorted({str(len(s.legs)) for s in METHOD_SPECS.values() if s.legs})) + " legs")


def _resolve(geometry: Geometry, C: K.Consts, o: K.Obs, method: str, legs: Sequence[int] | None) -> tuple[str, list[int] | None, str]:
    """(method, 0-based legs or None, reason if the sensors do not allow it).

    Driven by the method's spec (codes.METHOD_SPECS): its leg slots say
    which encoders each instrumented leg needs, ``passive`` how many passive
    lengths.
    """
    if method != "auto":
        method_spec(method)  # ValueError naming the choices
    if legs is not None:
        legs0 = [int(x) - 1 for x in legs]
        if any(not 0 <= x < 6 for x in legs0) or len(set(legs0)) != len(legs0):
            raise ValueError(f"legs must be distinct leg numbers 1..6, got {list(legs)!r}")
    else:
        legs0 = None
    if method == "auto":
        method = _auto(C, o, legs0)
    spec = METHOD_SPECS[method]
    slots = spec.legs
    if slots:
        if legs0 is None:
            legs0 = _default_legs(o, slots)
            if legs0 is None:
                full = _full_legs(o)
                if all(need == "t1t2" for need in slots):
                    have = ", ".join(str(i + 1) for i in full) or "none"
                    return method, None, f"{method} needs both encoders on {len(slots)} legs; the measurement has them on {len(full)} ({have})"
                return method, None, f"{method} needs " + " and ".join("both encoders on one leg" if n == "t1t2" else "encoder t1 on another leg" for n in slots)
        if len(legs0) != len(slots):
            raise ValueError(f"{method} takes {len(slots)} legs ({', '.join(slots)}), got {len(legs0)}")
        lacking = [(i + 1, need) for i, need in zip(legs0, slots) if not _has(o, i, need)]
        if lacking:
            return method, legs0, f"{method}: " + "; ".join(f"leg {leg} needs {'both encoders' if need == 't1t2' else 'encoder t1'}" for leg, need in lacking)
    elif spec.passive and len(o.P) != spec.passive:
        return method, None, f"{method} needs {spec.passive} passive lengths, the measurement has {len(o.P)}"
    return method, legs0, ""


def _in_ranges(C: K.Consts, o: K.Obs) -> bool:
    """True when every reading is within its range (the fast test; _check_ranges says which is not)."""
    len_lo, len_hi = C.len_lo, C.len_hi
    L, P = o.L, o.P
    nL = len(L)
    for k in range(nL + len(P)):
        x = L[k] if k < nL else P[k - nL]
        if not len_lo[k] <= x <= len_hi[k]:
            return False
    enc = o.enc
    t1r, t2r = C.t1_range, C.t2_range
    for i, has2 in o.encl:
        e = enc[i]
        lo, hi = t1r[i]
        if not lo <= e[0] <= hi:  # type: ignore[index]
            return False
        if has2:
            lo, hi = t2r[i]
            if not lo <= e[1] <= hi:  # type: ignore[index,operator]
                return False
    return True


def range_message(sensor: str, value: float, lo: float, hi: float) -> str:
    """The NO_SOLUTION message of a reading outside its configured range [lo, hi] (m for a length, rad for an encoder)."""
    if parse(sensor)[0] in ("length", "passive"):
        return f"{sensor} = {value:.9g} m is outside the leg's range [{lo:g}, {hi:g}] m"
    return f"{sensor} = {value:.9g} rad is outside the encoder range [{lo:g}, {hi:g}] rad"


def _check_ranges(C: K.Consts, o: K.Obs) -> str:
    """The message of the first reading outside its range (lengths, then encoders by leg), or ''."""
    for i, x in enumerate(list(o.L) + list(o.P)):
        lo, hi = C.len_range[i]
        if not lo <= x <= hi:
            return range_message(name("length" if i < 6 else "passive", i + 1), x, lo, hi)
    for i in range(6):
        e = o.enc[i]
        if e is None:
            continue
        checks: tuple[tuple[str, float | None, tuple[float, float]], ...] = (("t1", e[0], C.t1_range[i]), ("t2", e[1], C.t2_range[i]))
        for kind, y, (lo, hi) in checks:
            if y is not None and not lo <= y <= hi:
                return range_message(name(kind, i + 1), y, lo, hi)
    return ""


# --------------------------------------------------------------------------- solve


def solve(
    geometry: Geometry,
    measurement: Measurement,
    method: str = "auto",
    prior: Pose | None = None,
    *,
    refine: bool = True,
    legs: Sequence[int] | None = None,
    max_iterations: int | None = None,
    tol: float | None = None,
    tuning: SolverTuning | None = None,
) -> Solution:
    """Platform pose from one measurement.

    geometry: the machine.  measurement: lengths (m), encoder angles (rad),
    passive lengths (m).  method: "auto" (the first method of
    codes.METHOD_SPECS whose sensors are present: 3 legs with both encoders ->
    six_angles, 2 -> four_angles, 1 plus a t1 -> three_angles, 3 passive
    lengths on a planar machine -> passive_legs, else lengths_only) or one of
    METHODS.  prior: warm start of lengths_only (ignored by the closed forms).
    refine: weighted Gauss-Newton over all sensors after the closed form.
    legs: instrumented leg numbers (1..6) the method uses (default: the first
    legs whose encoders are present).  tuning: the pipeline's constants
    (default :data:`~hexapose.solvers.pipeline.DEFAULT_TUNING`);
    max_iterations, tol: refinement bounds (tol in metres), default the
    tuning's.

    Never raises for a measurement that merely does not fit (statuses say
    that); raises ValueError for an unknown method or bad ``legs`` and
    MeasurementError for more passive lengths than the geometry has or a
    prior that is no pose (non-finite, zero quaternion).
    """
    measurement = to_geometric(geometry, measurement)  # sensor readings -> geometric values (the one place)
    tu = DEFAULT_TUNING if tuning is None else tuning
    C = K.consts(geometry)
    npass = len(geometry.passive_legs)
    if len(measurement.passive) > npass:
        raise MeasurementError(f"passive: {len(measurement.passive)} passive lengths but the geometry has {npass} passive legs")
    o = K.Obs(measurement, npass)
    rkey = ("resolve", o.key, method, None if legs is None else tuple(legs))
    cached = C.extra.get(rkey)
    if cached is None:
        res = _resolve(geometry, C, o, method, legs)  # depends on the sensor pattern only
        spec = METHOD_SPECS[res[0]]
        cached = C.extra[rkey] = (*res, spec.closed_form("single") if spec.single is not None else None)
    method, legs0, why, closed_form = cached
    if why:
        return Solution(None, Status.NO_SOLUTION, method, message=why)
    # Ranges first: a reading outside its configured range is named as such (even near |t2| = 90 deg)
    if not _in_ranges(C, o):
        return Solution(None, Status.NO_SOLUTION, method, message=_check_ranges(C, o))
    # A reading in range at |t2| ~ 90 deg is not wrong, but the joint is singular
    enc = o.enc
    for i in legs0 or ():
        e = enc[i]
        if e is not None and e[1] is not None and abs(e[1]) > Mth._T2_LIMIT:  # check_encoder's singular case
            reason = Mth.check_encoder(o, i, False)
            if reason is not None and reason[0] is Reason.SINGULAR:
                return Solution(None, Status.DEGENERATE, method, condition=math.inf, message=reason[1])
    if method == "lengths_only":
        return newton(geometry, measurement, prior, tuning=tu, _C=C, _o=o)
    assert closed_form is not None  # every method but lengths_only has one
    cf = closed_form(C, o, legs0 or ())
    if cf.status is not None:
        return Solution(None, cf.status, method, condition=cf.condition, message=cf.message)
    return select(C, o, method, cf, refine, tu.max_iterations if max_iterations is None else max_iterations, tu.tol if tol is None else tol, tu)


def select(C: K.Consts, o: K.Obs, method: str, cf: Mth.ClosedForm, refine: bool, max_iterations: int, tol: float, tu: SolverTuning = DEFAULT_TUNING) -> Solution:
    """Steps 2-4 of the module docstring on the closed form's candidates."""
    max_move = tu.max_move
    if cf.groups:
        lins = [_pick_root(C, o, cf, g, tu) for g in cf.groups]
        if all(isinstance(x, _Raw) for x in lins):
            # every root is far off (a faulty sensor): linearise the best raw one (the first on ties) so that it can be refined
            b = 0
            for k in range(1, len(lins)):
                if K.second_better(lins[b].rr, lins[k].rr):
                    b = k
            lins[b] = _Lin(C, o, lins[b].p, lins[b].R)
    elif len(cf.candidates) == 1:
        p0, R0 = cf.candidates[0]
        lins = [_Lin(C, o, p0, R0)]
    else:
        lins = _gated(C, o, cf, tu)
    n = len(lins)
    if n == 1:
        radii = [max_move]
        order = [0]
    elif n == 2:
        l0, l1 = lins
        r = _radius2(C, (l0.p, l0.R), (l1.p, l1.R), max_move)
        radii = [r, r]
        l0.score = K.score(l0.rr, l0.chi2_lin, l0.step, r)
        l1.score = K.score(l1.rr, l1.chi2_lin, l1.step, r)
        order = [1, 0] if K.second_better(l0.score, l1.score) else [0, 1]  # what sorted() gives for two
    else:
        radii = [max_move] * n
        for a in range(n):
            sep = min(distance(C, (lins[a].p, lins[a].R), (lins[b].p, lins[b].R)) for b in range(n) if b != a)
            radii[a] = K.branch_radius(sep, max_move)
        for a in range(n):
            lins[a].score = K.score(lins[a].rr, lins[a].chi2_lin, lins[a].step, radii[a])
        order = sorted(range(n), key=lambda k: lins[k].score)
    dof = o.n - 6
    T = tu.threshold(dof)
    best = lins[order[0]]
    ambiguous = n > 1 and K.ambiguous(lins[order[1]].score, dof, T)
    w = _weights(C, o)
    message = ""
    if refine:
        p, R, its, kept, note = _refine(C, o, best, radii[order[0]], max_iterations, tol)
        message = note
        res = K.residuals(C, o, p, R)
        chi2 = _sumsq(res)
        names = o.names
        residuals = {}
        for k in range(len(res)):
            residuals[names[k]] = res[k] / w[k]
    else:
        p, R, its, kept = best.p, best.R, 0, False
        chi2 = best.chi2_lin
        residuals = {nm: best.res[k] / w[k] for k, nm in enumerate(o.names) if nm not in cf.used}
    inconsistent = K.inconsistent(chi2, dof, T)
    pose = make_pose(p, R)
    cost = K.cost(chi2, dof)
    cands = [pose]
    for k in order[1:]:
        lk = lins[k]
        if ambiguous and k == order[1] and refine:
            pk, Rk, _, _, _ = _refine(C, o, lk, radii[k], max_iterations, tol)
            cands.append(_deferred_pose(pk, Rk))
        else:
            cands.append(_deferred_pose(lk.p, lk.R))
    worst = None
    if inconsistent:
        status = Status.INCONSISTENT
        d = diagnose(C, o, p, R, tu)
        worst = d.worst
        message = f"chi2 = {chi2:.4g} > {T:.4g} ({dof} dof): the measurements disagree beyond the noise; {d.describe()}" + (f"; {message}" if message else "")
    elif ambiguous:
        status = Status.AMBIGUOUS
        message = f"two poses fit within the noise (runner-up chi2 {lins[order[1]].score:.3g} <= {T:.3g})" + (f"; {message}" if message else "")
    else:
        status = Status.UNIQUE
    return Solution._fast(pose, status, method, tuple(cands), residuals, cost, cf.condition, its, kept, worst, message)


def check_prior(prior: Pose | None) -> None:
    """MeasurementError unless `prior` is None or a pose (finite position, finite non-zero quaternion)."""
    if prior is None:
        return
    try:
        p = [float(x) for x in prior.position]
        q = [float(x) for x in prior.quaternion]
    except (AttributeError, TypeError, ValueError) as exc:
        raise MeasurementError(f"prior: expected a Pose, got {type(prior).__name__}") from exc
    if len(p) != 3 or not all(map(math.isfinite, p)):
        raise MeasurementError(f"prior: position must be 3 finite metres, got {p!r}")
    if len(q) != 4 or not all(map(math.isfinite, q)) or not sum(x * x for x in q) > 0.0:
        raise MeasurementError(f"prior: quaternion must be finite and non-zero, got {q!r}")


# --------------------------------------------------------------------------- lengths_only


def newton(geometry: Geometry, measurement: Measurement, prior: Pose | None = None, *, tol: float | None = None, max_iterations: int | None = None,
           tuning: SolverTuning | None = None, _C: K.Consts | None = None, _o: K.Obs | None = None) -> Solution:  # fmt: skip
    """lengths_only: Newton-Raphson on the six leg lengths (the classic baseline).

    prior: explicit warm start (default: geometry home pose).  Unknowns
    x = (dp, dtheta) (m, rad, base frame; R <- Rot(dtheta) R); Jacobian row of
    leg i: (n_i, (R b_i) x n_i), n_i the unit leg direction.  Stops when
    |dp| + ell |dtheta| (as a 2-norm) < tol metres.  See module docstring for
    the outcome -> status mapping.  Encoders / passive lengths present are
    not used but checked: their residuals go into ``residuals`` and a
    misfit above the chi-square threshold gives INCONSISTENT (e.g. Newton
    converged to another assembly mode).  tol, max_iterations: default the
    tuning's newton_tol, newton_max_iterations.  MeasurementError for a prior
    that is no pose.
    """
    check_prior(prior)
    tu = DEFAULT_TUNING if tuning is None else tuning
    tol = tu.newton_tol if tol is None else tol
    max_iterations = tu.newton_max_iterations if max_iterations is None else max_iterations
    C = _C if _C is not None else K.consts(geometry)
    o = _o if _o is not None else K.Obs(measurement, len(geometry.passive_legs))
    if prior is None:
        p = geometry.home_position.astype(float).copy()
        R = Pose(geometry.home_position, geometry.home_quaternion).rotation.copy()
    else:
        p = np.array(prior.position, dtype=float)
        R = prior.rotation.copy()
    # the six lengths alone, on the kernel's sensor model: weighted residuals (L - rho) / sigma_L and
    # rows (n, q x n) / sigma_L (the common weight leaves the Newton step unchanged)
    ol = K.Obs(Measurement(o.L, {}, ()), 0)
    pt: K.Vec = (float(p[0]), float(p[1]), float(p[2]))
    Rt: K.Mat = tuple(float(x) for x in R.reshape(9))  # type: ignore[assignment]
    p0 = pt
    outcome = "capped"
    J = np.eye(6)
    it = 0
    for it in range(1, max_iterations + 1):
        res, rows = K.linearise(C, ol, pt, Rt)
        J = np.array(rows)
        try:
            dx = np.linalg.solve(J, np.array(res)).tolist()
        except np.linalg.LinAlgError:
            outcome = "singular"
            break
        pt = (pt[0] + dx[0], pt[1] + dx[1], pt[2] + dx[2])
        Rt = K.rotate_left(dx[3], dx[4], dx[5], Rt)
        step = K.step_norm(dx[0], dx[1], dx[2], dx[3], dx[4], dx[5], C.ell)
        if K.diverged(step, math.sqrt((pt[0] - p0[0]) ** 2 + (pt[1] - p0[1]) ** 2 + (pt[2] - p0[2]) ** 2), tu.newton_diverge):
            outcome = "diverged"
            break
        if step < tol:
            outcome = "converged"
            break
    cond = float(np.linalg.cond(J)) if outcome != "singular" else math.inf
    if outcome == "converged" and K.singular(cond, tu.newton_singular_cond):
        outcome = "singular"
    if outcome != "converged":
        status = Status.DEGENERATE if outcome == "singular" else Status.NO_SOLUTION
        msg = {
            "singular": f"singular: the length Jacobian is singular (condition {cond:.3g})",
            "diverged": f"diverged after {it} iterations",
            "capped": f"capped: no convergence to {tol:g} m in {max_iterations} iterations",
        }[outcome]
        return Solution(None, status, "lengths_only", condition=cond, iterations=it, message=msg)
    pose = _eager_pose(pt, Rt)
    pt, Rt = pose_tuple(pose)
    res = K.residuals(C, o, pt, Rt)
    w = _weights(C, o)
    residuals = {o.names[k]: res[k] / w[k] for k in range(6, o.n)}
    dof = o.n - 6
    chi2 = sum(r * r for r in res[6:])
    T = tu.threshold(dof)
    status = Status.UNIQUE
    worst = None
    msg = f"converged in {it} iterations"
    if K.inconsistent(chi2, dof, T):
        status = Status.INCONSISTENT
        k = 6 + K.largest_residual(res[6:])
        worst = o.names[k]
        msg += f"; the sensors Newton did not use disagree (chi2 {chi2:.4g} > {T:.4g}, worst {worst}): another assembly mode or a faulty sensor"
    elif dof == 0:
        msg += " (assembly mode not verifiable from lengths alone)"
    cost = K.cost(chi2, dof)
    return Solution(pose, status, "lengths_only", (pose,), residuals, cost, cond, it, False, worst, msg)
