"""The decision pipeline's constants (:class:`SolverTuning`) and its diagnosis step.

Every number that decides a status or bounds a refinement lives in one frozen
dataclass, :class:`SolverTuning`: :func:`~hexapose.solvers.solve` and
:func:`~hexapose.solvers.solve_batch` take one (``tuning=``, default
:data:`DEFAULT_TUNING`), the daemon builds one from ``[solver.tuning]``.

The diagnosis (:func:`diagnose`) names the measurement that disagrees most
when a set is inconsistent.  It is written once, on one set; the batch solver
calls it for its inconsistent rows, so a batch names the same sensor as N
single solves.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Mapping, Sequence


from . import kernel as K
from .kernel import (  # the decision rules, re-exported (see below)
    ambiguous, branch_radius, cost, diverged, inconsistent, largest_residual, left_branch, refine_converged, refine_scale,
    score, second_better, singular, step_norm,
)

__all__ = [
    "DEFAULT_TUNING", "Diagnosis", "SolverTuning", "ambiguous", "branch_radius", "cost", "diagnose", "diverged", "inconsistent",
    "largest_residual", "left_branch", "refine_converged", "refine_scale", "score", "second_better", "singular", "step_norm",
]  # fmt: skip


@dataclass(frozen=True)
class SolverTuning:
    """The tunable constants of the decision pipeline (units in each field's comment).

    Gate (a candidate far off on a measurement the closed form did not use is
    scored by its raw misfit, not linearised): the closed form's propagated
    uncertainty is sigma_pred = gate_length_sigmas sigma_L + kappa rho_max
    sigma_E for a length and kappa sigma_E for an angle, with kappa =
    gate_kappa max(1, condition); a candidate is far off beyond gate sigma_pred.

    Tests: chi2 > T(dof) is inconsistent, a runner-up with chi2 <= T(dof) is
    ambiguous; T is the upper chi-square quantile (Wilson-Hilferty) at the
    standard-normal quantile chi2_z (4.7534 = false-alarm probability 1e-6 per
    set).

    Refinement: at most max_iterations Gauss-Newton steps, stop below tol
    (m); it may move at most max_move (m, position plus ell x rotation) and at
    most half the distance to the other candidate (the branch guard).

    lengths_only (Newton): stop below newton_tol (m), at most
    newton_max_iterations; a step or total move above newton_diverge (m) is
    divergence; a final condition number above newton_singular_cond is
    singular.

    Diagnosis: at most diagnosis_iterations Gauss-Newton steps per fit (see
    :func:`diagnose`).
    """

    gate: float = 30.0  # propagated sigmas
    gate_kappa: float = 5.0  # kappa = gate_kappa * max(1, condition of the closed form)
    gate_length_sigmas: float = 3.0  # sigma_L multiples in a length's sigma_pred
    chi2_z: float = 4.753424  # standard normal quantile of the false-alarm probability (1e-6)
    max_move: float = 0.02  # m
    max_iterations: int = 5
    tol: float = 1e-9  # m (1/1000 of a 1 um length sigma)
    newton_tol: float = 1e-12  # m
    newton_max_iterations: int = 50
    newton_diverge: float = 1.0  # m
    newton_singular_cond: float = 1e12
    diagnosis_iterations: int = 10

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            x = getattr(self, f.name)
            if f.type in (int, "int"):
                if isinstance(x, bool) or not isinstance(x, int) or x < 1:
                    raise ValueError(f"{f.name}: expected an integer >= 1, got {x!r}")
            elif isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x) or x <= 0:
                raise ValueError(f"{f.name}: expected a finite positive number, got {x!r}")

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any]) -> "SolverTuning":
        """A tuning with the fields in `values` overridden; ValueError naming an unknown or bad key."""
        names = [f.name for f in dataclasses.fields(cls)]
        unknown = sorted(set(values) - set(names))
        if unknown:
            raise ValueError(f"unknown key(s) {unknown} (have: {', '.join(names)})")
        kw: dict[str, Any] = {k: (float(v) if isinstance(v, int) and not isinstance(v, bool) and cls.__dataclass_fields__[k].type in (float, "float") else v) for k, v in values.items()}
        return cls(**kw)

    def threshold(self, dof: int) -> float:
        """The chi-square test threshold T(dof) (0 for dof <= 0)."""
        return K.chi2_threshold(dof, self.chi2_z)

    def gate_limits(self, condition: Any, rho_max: Any, sigma_length: float, sigma_encoder: float) -> tuple[Any, Any]:
        """(length limit m, angle limit rad) of the candidate gate for a closed form of this condition.

        rho_max: the longest measured leg (m).  Floats for one set, or (M,)
        arrays of conditions and rho_max for the batch's columns.
        """
        return K.gate_limits(self.gate, self.gate_kappa, self.gate_length_sigmas, condition, rho_max, sigma_length, sigma_encoder)


DEFAULT_TUNING = SolverTuning()
"""The shipped constants."""


# The decision rules (score, ranking, branch radius and guard, the tests, the cost, the refinement's
# stop test, the step norm, Newton's outcomes) are defined in kernel.py, on floats and numpy columns
# alike, so that mypyc compiles them with the single solve's path; they are this module's API too.

# --------------------------------------------------------------------------- diagnosis


@dataclass(frozen=True)
class Diagnosis:
    """The measurement that disagrees most: its name, its normalised residual w (sigmas), and
    whether the others fit within the noise without it (``alone``)."""

    worst: str
    w: float
    alone: bool

    def describe(self) -> str:
        tail = "the others agree without it" if self.alone else "the others still disagree without it: more than one sensor may be faulty"
        return f"worst {self.worst} ({self.w:.1f} sigma; {tail})"


def _fit(C: K.Consts, o: K.Obs, p: K.Vec, R: K.Mat, drop: int | None, iters: int) -> tuple[K.Vec, K.Mat, list[float], list[tuple[float, ...]], Any]:
    """Unconstrained weighted Gauss-Newton from (p, R) over every measurement but `drop`.

    Returns the fitted pose, the weighted residuals and Jacobian rows there
    (the dropped one's residual kept, its row zeroed in the normal
    equations) and the Cholesky factor (None when singular).
    """
    zero = (0.0,) * 6
    for _ in range(iters + 1):
        res, rows = K.linearise(C, o, p, R)
        fit_res, fit_rows = res, rows
        if drop is not None:
            fit_res = list(res)
            fit_rows = list(rows)
            fit_res[drop], fit_rows[drop] = 0.0, zero
        dx, chol = K.normal_equations(fit_res, fit_rows).solve(factor=True)
        if dx is None or _ == iters:
            return p, R, res, rows, chol
        p = (p[0] + dx[0], p[1] + dx[1], p[2] + dx[2])
        R = K.rotate_left(dx[3], dx[4], dx[5], R)
        step = K.step_norm(dx[0], dx[1], dx[2], dx[3], dx[4], dx[5], C.ell)
        if not math.isfinite(step) or step < 1e-13:
            break
    res, rows = K.linearise(C, o, p, R)
    fit_res, fit_rows = res, rows
    if drop is not None:
        fit_res, fit_rows = list(res), list(rows)
        fit_res[drop], fit_rows[drop] = 0.0, zero
    return p, R, res, rows, K.normal_equations(fit_res, fit_rows).solve(factor=True)[1]


def _w_test(res: Sequence[float], rows: Sequence[Sequence[float]], chol: Any) -> tuple[int, float]:
    """Index and value of the largest normalised residual |r_i| / sqrt(1 - h_ii) (Baarda's w-test)."""
    if chol is not None:
        h = K.leverages(chol, rows)
        best, best_w = -1, -1.0
        for i, (r, hi) in enumerate(zip(res, h)):
            red = 1.0 - hi
            if red < 1e-9:
                continue  # a measurement nothing else checks: it cannot be named
            wv = abs(r) / math.sqrt(red)
            if wv > best_w:
                best, best_w = i, wv
        if best >= 0:
            return best, best_w
    i = max(range(len(res)), key=lambda k: abs(res[k]))
    return i, abs(res[i])


def diagnose(C: K.Consts, o: K.Obs, p: K.Vec, R: K.Mat, tuning: SolverTuning = DEFAULT_TUNING) -> Diagnosis:
    """Name the measurement of an inconsistent set that disagrees most.

    1. Fit the pose to every measurement (weighted Gauss-Newton from (p, R),
       no branch guard: this pose is for the diagnosis only, never published).
       A gross fault (centimetres) moves the published pose far from the
       least-squares fit, where a linearised test would blame a healthy
       sensor; at the fit it is the local test it is meant to be.
    2. Baarda's w-test there: the largest |r_i| / (sigma_i sqrt(1 - h_ii)), h the
       hat-matrix diagonal.  Under a single faulty sensor that is the sensor
       (in a linear model, removing measurement i lowers chi2 by exactly w_i^2).
    3. Re-identify: fit again without it; ``alone`` says whether the others
       then pass the chi-square test.
    """
    n_it = tuning.diagnosis_iterations
    p1, R1, res, rows, chol = _fit(C, o, p, R, None, n_it)
    k, wv = _w_test(res, rows, chol)
    _, _, res2, _, _ = _fit(C, o, p1, R1, k, n_it)
    chi2_rest = sum(r * r for i, r in enumerate(res2) if i != k)
    return Diagnosis(o.names[k], wv, chi2_rest <= tuning.threshold(o.n - 7))
