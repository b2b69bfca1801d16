"""The closed forms of Merlet (1993), one function per sensor set (pure Python floats).

Each function takes the cached geometry constants (:mod:`.kernel`), one
observation and the instrumented legs (0-based indices), and returns a
:class:`ClosedForm`: the candidate poses (p, R) that satisfy the measurements
the method used, the names of those measurements, a condition figure and, when
the method cannot give a pose, a status and a reason.

Conventions (README "Conventions"): B_i = a_i + rho_i n(t1_i, t2_i) is the
platform joint of leg i in the base frame; a pose maps a platform point b to
p + R b.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from .kernel import Consts, Mat, Obs, Vec, leg_point, leg_vector
from .codes import Reason
from .sensors import name
from .solution import Status

SHARED_JOINT_TOL = 1e-6
"""m: two instrumented legs whose platform joints are closer than this share a joint (degenerate)."""

T2_SINGULAR = math.radians(0.5)
"""rad: |t2| within this of 90 degrees is the U-joint singularity (t1 loses its meaning): degenerate."""

ROOT_COND_LIMIT = 1e7
"""Condition figure above which a root pair counts as a double root (tangent circle): degenerate."""

PASSIVE_COND_LIMIT = 1e10
"""Condition number of the 9x9 passive-leg matrix above which it counts as rank-deficient."""

ROOT_SLACK = 1e-6
"""Relative slack on |c| <= sqrt(a^2 + b^2) before a root equation counts as having no real root.

Inside the slack (noise on a near-tangent case) the root is taken as the double root."""


class ClosedForm:
    """What a closed form gives: its candidates (p, R), the measurement names it used, its
    condition figure, and status (DEGENERATE or NO_SOLUTION, with a message) when it has no
    candidate.  groups (three_angles): both rotation roots per B_j point; the caller keeps one per
    group by its weighted score.

    A plain class rather than a dataclass: compiled, a dataclass's generated __init__ stays
    interpreted (one per solve).
    """

    def __init__(self, candidates: list[tuple[Vec, Mat]] | None = None, used: frozenset[str] = frozenset(), condition: float = math.nan,
                 status: Status | None = None, message: str = "", groups: list[list[tuple[Vec, Mat]]] | None = None) -> None:  # fmt: skip
        self.candidates: list[tuple[Vec, Mat]] = [] if candidates is None else candidates
        self.used = used
        self.condition = condition
        self.status = status
        self.message = message
        self.groups: list[list[tuple[Vec, Mat]]] = [] if groups is None else groups

    def __repr__(self) -> str:
        return f"ClosedForm({len(self.candidates)} candidates, condition={self.condition:.3g}, status={self.status}, message={self.message!r})"


def used_names(lengths: Sequence[int], both: Sequence[int], t1: Sequence[int] = (), passive: int = 0) -> frozenset[str]:
    """Names of the measurements a closed form used: the lengths of legs `lengths`, both encoders of legs
    `both`, t1 of legs `t1` (0-based leg indices), the first `passive` passive lengths."""
    out = {name("length", i + 1) for i in lengths} | {name("passive", 7 + k) for k in range(passive)}
    out |= {name(e, i + 1) for i in both for e in ("t1", "t2")} | {name("t1", i + 1) for i in t1}
    return frozenset(out)


def _sub(a: Vec, b: Vec) -> Vec:
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


def _cross(a: Vec, b: Vec) -> Vec:
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _dot(a: Vec, b: Vec) -> float:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _norm(a: Vec) -> float:
    return math.sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2])


def _unit(a: Vec) -> Vec:
    n = _norm(a)
    return (a[0] / n, a[1] / n, a[2] / n)


def _perp_frame(e: Vec) -> tuple[Vec, Vec]:
    """Two unit vectors g, h with (e, g, h) right-handed orthonormal."""
    ax = abs(e[0]), abs(e[1]), abs(e[2])
    k = (1.0, 0.0, 0.0) if ax[0] <= ax[1] and ax[0] <= ax[2] else ((0.0, 1.0, 0.0) if ax[1] <= ax[2] else (0.0, 0.0, 1.0))
    g = _unit(_cross(k, e))
    h = _cross(e, g)
    return g, h


_T2_LIMIT = math.pi / 2 - T2_SINGULAR
"""rad: the largest |t2| that is not at the U-joint singularity (see check_encoder)."""


def check_encoder(o: Obs, i: int, need_t2: bool) -> tuple[Reason, str] | None:
    """(reason, message) when leg i's encoders are missing or at the U-joint singularity, else None."""
    e = o.enc[i]
    if e is None or (need_t2 and e[1] is None):
        return Reason.MISSING, f"leg {i + 1}: encoder {'t2' if e is not None else 't1'} missing"
    if e[1] is not None and abs(e[1]) > _T2_LIMIT:
        return Reason.SINGULAR, f"leg {i + 1}: |t2| = {math.degrees(abs(e[1])):.3f} deg is at the U-joint singularity (90 deg): t1 carries no information"
    return None


def _refused(why: tuple[Reason, str]) -> "ClosedForm":
    """The ClosedForm of a measurement the method cannot use (status from the reason)."""
    return ClosedForm(status=Status(why[0].status), message=why[1])


# --------------------------------------------------------------------------- four_angles (Prop. 1)


class _Other:
    """Another leg k of an instrumented pair, in the pair's frame: alpha, beta, gamma the
    coordinates of b_k - m (platform frame, m), d2 = beta^2 + gamma^2, chi = atan2(gamma, beta),
    and its base joint a_k (base frame, m); what the single solve's loop reads of them."""

    def __init__(self, k: int, al: float, d2: float, chi: float, a: Vec) -> None:
        self.k = k
        self.al: float = al
        self.d2: float = d2
        self.chi: float = chi
        self.ax: float = a[0]
        self.ay: float = a[1]
        self.az: float = a[2]


class PairConsts:
    """Platform frame of an instrumented pair (i, j) and the other legs' coordinates in it."""

    def __init__(self, C: Consts, i: int, j: int):
        bi, bj = C.b[i], C.b[j]
        d = _sub(bj, bi)
        self.D = _norm(d)
        self.shared = self.D < SHARED_JOINT_TOL
        if self.shared:
            return
        f = _unit(d)
        g, h = _perp_frame(f)
        self.f, self.g, self.h = f, g, h
        self.m = ((bi[0] + bj[0]) / 2, (bi[1] + bj[1]) / 2, (bi[2] + bj[2]) / 2)
        # other legs k: (k, alpha, beta, gamma, d^2, chi)
        self.others = []
        for k in range(6):
            if k in (i, j):
                continue
            q = _sub(C.b[k], self.m)
            al, be, ga = _dot(q, f), _dot(q, g), _dot(q, h)
            d2 = be * be + ga * ga
            self.others.append((k, al, be, ga, d2, math.atan2(ga, be)))
        # the same as native floats with the base joint a_k, for the single solve's loop
        self.others_a: list[_Other] = [_Other(t[0], t[1], t[4], t[5], C.a[t[0]]) for t in self.others]
        # four_angles' `used` set per root leg k (built once: it is the same set every tick)
        self.used: dict[int, frozenset[str]] = {}


def pair_consts(C: Consts, i: int, j: int) -> PairConsts:
    key = (i, j)
    pc = C.pairs.get(key)
    if pc is None:
        pc = PairConsts(C, i, j)
        C.pairs[key] = pc
    return pc


def _roots_about_axis(C: Consts, o: Obs, pc: PairConsts, Bi: Vec, Bj: Vec) -> ClosedForm | tuple:
    """Core of Prop. 1 with B_i, B_j known: the two roots of the best-conditioned other leg."""
    e0 = Bj[0] - Bi[0]
    e1 = Bj[1] - Bi[1]
    e2 = Bj[2] - Bi[2]
    Dm = math.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
    if Dm < SHARED_JOINT_TOL:
        return ClosedForm(status=Status.DEGENERATE, message="B_i and B_j coincide: the rotation axis B_iB_j is undefined")
    e0, e1, e2 = e0 / Dm, e1 / Dm, e2 / Dm
    # (g, h) = _perp_frame(e), inline (same operations)
    a0, a1, a2 = abs(e0), abs(e1), abs(e2)
    k0, k1, k2 = (1.0, 0.0, 0.0) if a0 <= a1 and a0 <= a2 else ((0.0, 1.0, 0.0) if a1 <= a2 else (0.0, 0.0, 1.0))
    g0, g1, g2 = k1 * e2 - k2 * e1, k2 * e0 - k0 * e2, k0 * e1 - k1 * e0
    n = math.sqrt(g0 * g0 + g1 * g1 + g2 * g2)
    g0, g1, g2 = g0 / n, g1 / n, g2 / n
    h0, h1, h2 = e1 * g2 - e2 * g1, e2 * g0 - e0 * g2, e0 * g1 - e1 * g0
    M0 = (Bi[0] + Bj[0]) / 2
    M1 = (Bi[1] + Bj[1]) / 2
    M2 = (Bi[2] + Bj[2]) / 2
    best = -1  # the best-conditioned other leg (index k), its G, H, chi and ratio
    bG = bH = bchi = bratio = 0.0
    best_q = -1.0
    worst_ratio = 0.0
    worst_leg = -1
    L = o.L
    sqrt = math.sqrt
    for ot in pc.others_a:
        k, al, d2 = ot.k, ot.al, ot.d2
        if d2 < 1e-12:
            continue  # b_k on the line B_iB_j: no information on phi
        c0x = M0 + al * e0 - ot.ax
        c0y = M1 + al * e1 - ot.ay
        c0z = M2 + al * e2 - ot.az
        G = c0x * g0 + c0y * g1 + c0z * g2
        H = c0x * h0 + c0y * h1 + c0z * h2
        A = 2.0 * sqrt((G * G + H * H) * d2)
        rho = L[k]
        c = rho * rho - (c0x * c0x + c0y * c0y + c0z * c0z) - d2
        if A <= 0.0:
            continue
        ratio = c / A
        if abs(ratio) > worst_ratio:
            worst_ratio, worst_leg = abs(ratio), k
        if abs(ratio) > 1.0:
            continue
        quality = (1.0 - ratio * ratio) * A * A / (rho * rho)
        if quality > best_q:
            best_q = quality
            best, bG, bH, bchi, bratio = k, G, H, ot.chi, ratio
    if best < 0:
        if worst_ratio > 1.0 + ROOT_SLACK:
            return ClosedForm(status=Status.NO_SOLUTION, message=f"no rotation about B_iB_j fits: leg {worst_leg + 1} length cannot be reached (|c|/sqrt(a^2+b^2) = {worst_ratio:.6g})")
        return ClosedForm(status=Status.DEGENERATE, message="every other leg is tangent (double root): the rotation about B_iB_j is ill-conditioned")
    k, ratio = best, bratio
    base = math.atan2(bH, bG) - bchi
    s = math.sqrt(max(0.0, 1.0 - ratio * ratio))
    cond = 1.0 / s if s > 0 else math.inf
    if cond > ROOT_COND_LIMIT:
        return ClosedForm(status=Status.DEGENERATE, message=f"the two roots about B_iB_j coincide (condition {cond:.3g})", condition=cond)
    half = math.acos(ratio)
    f0, f1, f2 = pc.f
    p0, p1, p2 = pc.g
    q0, q1, q2 = pc.h
    m0, m1, m2 = pc.m
    cands = []
    for phi in (base + half, base - half):
        cp, sp = math.cos(phi), math.sin(phi)
        # R = e f^T + E2 g'^T + E3 h'^T, E2 = cp g + sp h, E3 = -sp g + cp h
        a0, a1, a2 = cp * g0 + sp * h0, cp * g1 + sp * h1, cp * g2 + sp * h2
        b0, b1, b2 = -sp * g0 + cp * h0, -sp * g1 + cp * h1, -sp * g2 + cp * h2
        R = (
            e0 * f0 + a0 * p0 + b0 * q0, e0 * f1 + a0 * p1 + b0 * q1, e0 * f2 + a0 * p2 + b0 * q2,
            e1 * f0 + a1 * p0 + b1 * q0, e1 * f1 + a1 * p1 + b1 * q1, e1 * f2 + a1 * p2 + b1 * q2,
            e2 * f0 + a2 * p0 + b2 * q0, e2 * f1 + a2 * p1 + b2 * q1, e2 * f2 + a2 * p2 + b2 * q2,
        )  # fmt: skip
        p = (
            M0 - (R[0] * m0 + R[1] * m1 + R[2] * m2),
            M1 - (R[3] * m0 + R[4] * m1 + R[5] * m2),
            M2 - (R[6] * m0 + R[7] * m1 + R[8] * m2),
        )
        cands.append((p, R))
    return cands, k, cond


def four_angles(C: Consts, o: Obs, legs: Sequence[int]) -> ClosedForm:
    """Prop. 1: both encoders on legs i and j (0-based) and the other lengths.

    B_i, B_j from the encoders; the pose is then a rotation phi about line
    B_iB_j.  Each other leg k gives a cos(phi) + b sin(phi) = c; the
    best-conditioned leg gives two roots, the candidates; the remaining legs
    pick between them (scored by the caller).  condition = 1/sin(half the angle
    between the two roots) (large = near a double root).
    """
    i, j = legs
    ei, ej = o.enc[i], o.enc[j]
    lim = _T2_LIMIT
    if ei is None or ej is None or ei[1] is None or ej[1] is None or abs(ei[1]) > lim or abs(ej[1]) > lim:
        for leg in (i, j):
            why = check_encoder(o, leg, True)
            if why:
                return _refused(why)
    pc = pair_consts(C, i, j)
    if pc.shared:
        return ClosedForm(status=Status.DEGENERATE, message=f"legs {i + 1} and {j + 1} share a platform joint: B{i + 1}B{j + 1} does not fix the rotation axis", condition=math.inf)
    Bi = leg_point(C, i, o.L[i], ei[0], ei[1])  # type: ignore[index,arg-type]
    Bj = leg_point(C, j, o.L[j], ej[0], ej[1])  # type: ignore[index,arg-type]
    out = _roots_about_axis(C, o, pc, Bi, Bj)
    if isinstance(out, ClosedForm):
        return out
    cands, k, cond = out
    used = pc.used.get(k)
    if used is None:
        used = pc.used[k] = used_names((i, j, k), (i, j))
    return ClosedForm(cands, used, cond)


# --------------------------------------------------------------------------- six_angles


def six_angles(C: Consts, o: Obs, legs: Sequence[int]) -> ClosedForm:
    """Both encoders on legs i, j, k: B_i, B_j, B_k directly, pose from the three points.

    The rotation is the triad fit (B_j - B_i, normal of the triangle), the
    position puts the platform centroid of the three joints on the base
    centroid.  condition = ell^2 / (2 x triangle area) of the platform joints.
    """
    i, j, k = legs
    for leg in (i, j, k):
        why = check_encoder(o, leg, True)
        if why:
            return _refused(why)
    bi, bj, bk = C.b[i], C.b[j], C.b[k]
    f1 = _sub(bj, bi)
    nf = _cross(f1, _sub(bk, bi))
    area2 = _norm(nf)
    if _norm(f1) < SHARED_JOINT_TOL or area2 < SHARED_JOINT_TOL**2 * 1e3 or area2 < 1e-9 * C.ell * C.ell:
        return ClosedForm(status=Status.DEGENERATE, message=f"platform joints of legs {i + 1}, {j + 1}, {k + 1} are shared or collinear: three points do not fix the pose", condition=math.inf)
    pts = []
    for leg in (i, j, k):
        e = o.enc[leg]
        pts.append(leg_point(C, leg, o.L[leg], e[0], e[1]))  # type: ignore[index,arg-type]
    Bi, Bj, Bk = pts
    e1 = _sub(Bj, Bi)
    ne = _cross(e1, _sub(Bk, Bi))
    if _norm(e1) < SHARED_JOINT_TOL or _norm(ne) < 1e-12:
        return ClosedForm(status=Status.DEGENERATE, message="measured joints B are collinear", condition=math.inf)
    E1, E3 = _unit(e1), _unit(ne)
    E2 = _cross(E3, E1)
    F1, F3 = _unit(f1), _unit(nf)
    F2 = _cross(F3, F1)
    R = tuple(E1[r] * F1[c] + E2[r] * F2[c] + E3[r] * F3[c] for r in range(3) for c in range(3))
    cb = ((Bi[0] + Bj[0] + Bk[0]) / 3, (Bi[1] + Bj[1] + Bk[1]) / 3, (Bi[2] + Bj[2] + Bk[2]) / 3)
    cp = ((bi[0] + bj[0] + bk[0]) / 3, (bi[1] + bj[1] + bk[1]) / 3, (bi[2] + bj[2] + bk[2]) / 3)
    p = (
        cb[0] - (R[0] * cp[0] + R[1] * cp[1] + R[2] * cp[2]),
        cb[1] - (R[3] * cp[0] + R[4] * cp[1] + R[5] * cp[2]),
        cb[2] - (R[6] * cp[0] + R[7] * cp[1] + R[8] * cp[2]),
    )
    used = used_names((i, j, k), (i, j, k))
    return ClosedForm([(p, R)], used, C.ell * C.ell / area2)  # type: ignore[list-item]


# --------------------------------------------------------------------------- three_angles (Prop. 2)


def three_angles(C: Consts, o: Obs, legs: Sequence[int]) -> ClosedForm:
    """Prop. 2: both encoders on leg i, encoder t1 on leg j.

    B_j lies on the circle (centre a_j, normal v'_j, radius rho_j) and on the
    sphere (centre B_i, radius |b_i - b_j|): (q.w') cos t2 + (q.u) sin t2 = c,
    two roots t2, two B_j; each is solved as four_angles and keeps its better
    root, so at most two candidates.  ``groups`` holds both roots per B_j (the
    caller keeps the root with the better weighted score, see
    solving.select); ``candidates`` the root that fits the remaining lengths
    best (unweighted), for callers without the weights.
    condition = the larger of the circle-sphere and the four_angles figures.
    """
    i, j = legs
    why = check_encoder(o, i, True)
    if why:
        return _refused(why)
    if o.enc[j] is None:
        return ClosedForm(status=Status.NO_SOLUTION, message=f"leg {j + 1}: encoder t1 missing")
    pc = pair_consts(C, i, j)
    if pc.shared:
        return ClosedForm(status=Status.DEGENERATE, message=f"legs {i + 1} and {j + 1} share a platform joint", condition=math.inf)
    ei = o.enc[i]
    Bi = leg_point(C, i, o.L[i], ei[0], ei[1])  # type: ignore[index,arg-type]
    t1 = o.enc[j][0]  # type: ignore[index]
    u, v, w, a = C.u[j], C.v[j], C.w[j], C.a[j]
    c1, s1 = math.cos(t1), math.sin(t1)
    wp = (c1 * w[0] - s1 * v[0], c1 * w[1] - s1 * v[1], c1 * w[2] - s1 * v[2])
    q = _sub(a, Bi)
    rho = o.L[j]
    qw, qu = _dot(q, wp), _dot(q, u)
    A = math.hypot(qw, qu)
    c = (pc.D * pc.D - _dot(q, q) - rho * rho) / (2.0 * rho)
    if A <= 0.0:
        return ClosedForm(status=Status.DEGENERATE, message=f"the circle of B{j + 1} is centred on B{i + 1}", condition=math.inf)
    ratio = c / A
    if abs(ratio) > 1.0 + ROOT_SLACK:
        return ClosedForm(status=Status.NO_SOLUTION, message=f"the circle of B{j + 1} does not meet the sphere about B{i + 1} (|c|/A = {abs(ratio):.6g})")
    ratio = max(-1.0, min(1.0, ratio))
    s = math.sqrt(1.0 - ratio * ratio)
    cond_cs = 1.0 / s if s > 0 else math.inf
    if cond_cs > ROOT_COND_LIMIT:
        return ClosedForm(status=Status.DEGENERATE, message=f"the circle of B{j + 1} is tangent to the sphere about B{i + 1} (condition {cond_cs:.3g})", condition=cond_cs)
    base = math.atan2(qu, qw)
    half = math.acos(ratio)
    cands: list[tuple[Vec, Mat]] = []
    conds = [cond_cs]
    used_k: set[int] = set()
    groups: list[list[tuple[Vec, Mat]]] = []
    last: ClosedForm | None = None
    for t2 in (base + half, base - half):
        s2, c2 = math.sin(t2), math.cos(t2)
        Bj = (a[0] + rho * (s2 * u[0] + c2 * wp[0]), a[1] + rho * (s2 * u[1] + c2 * wp[1]), a[2] + rho * (s2 * u[2] + c2 * wp[2]))
        out = _roots_about_axis(C, o, pc, Bi, Bj)
        if isinstance(out, ClosedForm):
            last = out
            continue
        pair, k, cond = out
        conds.append(cond)
        used_k.add(k)
        # keep the root that fits the lengths of the legs not used so far best
        best = min(pair, key=lambda pr: _length_misfit(C, o, pr[0], pr[1], (i, j, k)))
        cands.append(best)
        groups.append(list(pair))
    if not cands:
        assert last is not None
        return last
    return ClosedForm(cands, used_names((i, j, *sorted(used_k)), (i,), (j,)), max(conds), groups=groups)


def _length_misfit(C: Consts, o: Obs, p: Vec, R: Mat, skip: tuple[int, ...]) -> float:
    s = 0.0
    for k in range(6):
        if k in skip:
            continue
        rho = leg_vector(C.lenj[k], p, R)[6]
        s += (rho - o.L[k]) ** 2
    return s


# --------------------------------------------------------------------------- passive_legs (Prop. 3)


class PassiveConsts:
    """The 9x9 matrix of Prop. 3 (depends on geometry only), factored once.

    Unknowns x = (c_x, c_y, (R^T c)_x, (R^T c)_y, r11, r12, r21, r22, |c|^2),
    c = p the platform origin in the base frame; row of leg k:
    (-2 a_x, -2 a_y, 2 b_x, 2 b_y, -2 a_x b_x, -2 a_x b_y, -2 a_y b_x, -2 a_y b_y, 1),
    right-hand side rho_k^2 - |a_k|^2 - |b_k|^2.  Needs every base joint at
    z = 0 (base frame) and every platform joint at z = 0 (platform frame).
    """

    def __init__(self, C: Consts):
        self.reason = ""
        self.inverse: list[list[float]] | None = None
        self.condition = math.inf
        pts = list(zip(C.a, C.b)) + list(zip(C.ap, C.bp))
        if len(C.ap) != 3:
            self.reason = f"passive_legs needs 3 passive legs, the geometry has {len(C.ap)}"
            return
        if any(abs(a[2]) > 1e-9 for a, _ in pts) or any(abs(b[2]) > 1e-9 for _, b in pts):
            self.reason = "passive_legs needs every base joint at z = 0 (base frame) and every platform joint at z = 0 (platform frame)"
            return
        Mx = np.array([[-2 * a[0], -2 * a[1], 2 * b[0], 2 * b[1], -2 * a[0] * b[0], -2 * a[0] * b[1], -2 * a[1] * b[0], -2 * a[1] * b[1], 1.0] for a, b in pts])
        self.matrix = Mx
        sv = np.linalg.svd(Mx, compute_uv=False)
        self.singular_values = sv
        self.condition = float(sv[0] / sv[-1]) if sv[-1] > 0 else math.inf
        self.rank = int(np.sum(sv > sv[0] * 1e-12))
        if self.condition > PASSIVE_COND_LIMIT:
            self.reason = f"the 9x9 passive-leg matrix is rank-deficient (rank {self.rank}, condition {self.condition:.3g})"
            return
        self.inverse = np.linalg.inv(Mx).tolist()
        self.c0 = [float(a[0] ** 2 + a[1] ** 2 + b[0] ** 2 + b[1] ** 2) for a, b in pts]


def passive_consts(C: Consts) -> PassiveConsts:
    if C.passive is None:
        C.passive = PassiveConsts(C)
    return C.passive


def passive_legs(C: Consts, o: Obs, legs: Sequence[int] = ()) -> ClosedForm:
    """Prop. 3: the 9 lengths (6 actuated + 3 passive), planar base and platform.

    One 9x9 linear solve (pre-factored), then c_z = +sqrt(|c|^2 - c_x^2 - c_y^2)
    (platform above the base plane), r31, r32 from R^T c, the rest of R by
    orthonormal completion.  condition = condition number of the 9x9 matrix.
    """
    pc = passive_consts(C)
    if pc.inverse is None:
        return ClosedForm(status=Status.DEGENERATE, message=pc.reason, condition=pc.condition)
    if len(o.P) != 3:
        return ClosedForm(status=Status.NO_SOLUTION, message=f"passive_legs needs 3 passive lengths, got {len(o.P)}")
    rhs = [r * r - c for r, c in zip(list(o.L) + list(o.P), pc.c0)]
    x = [sum(mi * ri for mi, ri in zip(row, rhs)) for row in pc.inverse]
    cx, cy, qx, qy, r11, r12, r21, r22, cc = x
    cz2 = cc - cx * cx - cy * cy
    scale = max(cc, 1e-12)
    if cz2 <= 1e-12 * scale:
        if cz2 < -1e-6 * scale:
            return ClosedForm(status=Status.NO_SOLUTION, message=f"|c|^2 < c_x^2 + c_y^2 ({cz2:.3g} m^2): the lengths fit no pose", condition=pc.condition)
        return ClosedForm(status=Status.DEGENERATE, message="the platform origin is in the base plane (c_z = 0): the two mirror poses merge", condition=pc.condition)
    cz = math.sqrt(cz2)
    r31 = (qx - r11 * cx - r21 * cy) / cz
    r32 = (qy - r12 * cx - r22 * cy) / cz
    c1 = (r11, r21, r31)
    c2 = (r12, r22, r32)
    n1, n2 = _norm(c1), _norm(c2)
    if n1 < 1e-6 or n2 < 1e-6:
        return ClosedForm(status=Status.NO_SOLUTION, message="the linear solve gives no rotation", condition=pc.condition)
    c1 = (c1[0] / n1, c1[1] / n1, c1[2] / n1)
    c2 = (c2[0] / n2, c2[1] / n2, c2[2] / n2)
    err = _dot(c1, c2) / 2
    x1 = _unit((c1[0] - err * c2[0], c1[1] - err * c2[1], c1[2] - err * c2[2]))
    x2 = _unit((c2[0] - err * c1[0], c2[1] - err * c1[1], c2[2] - err * c1[2]))
    x3 = _cross(x1, x2)
    R = (x1[0], x2[0], x3[0], x1[1], x2[1], x3[1], x1[2], x2[2], x3[2])
    used = used_names(range(6), (), (), passive=3)
    return ClosedForm([((cx, cy, cz), R)], used, pc.condition)
