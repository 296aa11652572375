"""Levenberg-Marquardt on the normal equations, as a pure function: arrays and a trial callback in, a result
with a named stop reason out (scipy's optimize/_lsq/trf.py is the model; lm.comp runs the same loop on the GPU).

The problem is in LM's scaled controls x (theta = base + x * span), starting at x = 0 with its normal
equations given. Marquardt's diagonal scaling, Nielsen's damping update, MINPACK's stopping tests; with
`project`, every step stays inside the box [lo, hi]: a control at a bound whose descent direction points out
is held for the step, and the step of the others is clipped to the box (its predicted reduction is the
clipped step's).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import scipy.linalg

from .metric import NormalEquations

AT_BOUND = 1e-12  # how close to a bound counts as at it (scaled units)
INITIAL_DAMPING = 1e-3  # mu, relative to the scaled diagonal
MAX_DAMPING = 1e16  # past this no damping makes the system solvable: stop
DIAG_FLOOR = 1e-12  # the scaled diagonal's floor, relative to its largest entry

# why LM stopped; the codes are lm.comp's S_WHY
BUDGET, XTOL, FTOL, ALL_HELD, NO_DAMPING = "budget", "xtol", "ftol", "all held", "no damping helps"
WHY_CODES = {1: BUDGET, 2: XTOL, 3: FTOL, 4: ALL_HELD, 5: NO_DAMPING}

# a trial: the cost at x, and a callable giving its normal equations (in x units) when LM goes on from x
Trial = Callable[[np.ndarray], tuple[float, Callable[[], NormalEquations]]]


@dataclass
class LMResult:
    """Where LM ended: x, its cost, the controls the last step held at a bound, evaluations made, why."""

    x: np.ndarray
    cost: float
    held: np.ndarray  # bool per control: held at a bound by the last step
    nfev: int
    why: str


def solve_damped(jtj: np.ndarray, jtr: np.ndarray, damping: np.ndarray, step: np.ndarray) -> np.ndarray:
    """The LM step h of the `step` controls: (J^T J + diag(damping)) h = -J^T r on them, by Cholesky (LAPACK's
    dposv: one call, no checks, since LM solves one per evaluation). Raises LinAlgError when the damped
    system is not positive definite or not finite, so LM raises the damping."""
    if step.all():
        a, b, dmp = jtj.copy(), -jtr, damping
    else:
        idx = np.flatnonzero(step)
        a, b, dmp = jtj[np.ix_(idx, idx)], -jtr[idx], damping[idx]
    a[np.diag_indices(len(b))] += dmp
    if not (np.isfinite(a).all() and np.isfinite(b).all()):
        raise np.linalg.LinAlgError("the damped normal equations are not finite")
    _, h, info = scipy.linalg.lapack.dposv(a, b, overwrite_a=True)
    if info != 0:
        raise np.linalg.LinAlgError(f"the damped normal equations are not positive definite (dposv info {info})")
    return h


def levenberg_marquardt(first: NormalEquations, trial: Trial, lo: np.ndarray, hi: np.ndarray, max_nfev: int,
                        nfev: int = 0, ftol: float = 1e-2, xtol: float = 1e-3, project: bool = False) -> LMResult:
    """LM from x = 0, whose normal equations (x units) are `first`; `nfev` evaluations are already spent.

    Stops as MINPACK does: after `max_nfev` evaluations, when a step changes the scaled controls by less than
    xtol (relative), or when both the actual and the predicted relative reductions of the cost are below ftol
    (on an accepted or a rejected step). The accepted point's normal equations are asked for only when LM
    goes on from it.
    """
    ne = first
    n = len(ne.jtr)
    x = np.zeros(n)
    cost = ne.cost
    diag = np.diag(ne.jtj).copy()
    d2 = np.maximum(diag, DIAG_FLOOR * max(float(diag.max(initial=0.0)), 1e-300))
    mu, nu = INITIAL_DAMPING, 2.0
    held = np.zeros(n, dtype=bool)
    why = BUDGET
    while nfev < max_nfev:
        if project:  # at a bound with the descent direction (-J^T r) pointing out: held this step
            held = ((x <= lo + AT_BOUND) & (ne.jtr > 0)) | ((x >= hi - AT_BOUND) & (ne.jtr < 0))
        step = ~held
        if not step.any():
            why = ALL_HELD
            break
        try:
            h = np.zeros(n)
            h[step] = solve_damped(ne.jtj, ne.jtr, mu * d2, step)
        except np.linalg.LinAlgError:
            if not np.isfinite(mu * nu) or mu > MAX_DAMPING:
                why = NO_DAMPING  # no damping makes the system solvable (non-finite sums): keep the last good x
                break
            mu, nu = mu * nu, nu * 2
            continue
        if project:
            h = np.clip(x + h, lo, hi) - x
        dn = np.sqrt(d2)
        if np.linalg.norm(dn * h) <= xtol * (np.linalg.norm(dn * x) + xtol):
            why = XTOL
            break
        trial_cost, trial_equations = trial(x + h)
        nfev += 1
        predicted = -(2.0 * h @ ne.jtr + h @ ne.jtj @ h)
        actual = cost - trial_cost
        rho = actual / predicted if predicted > 0 else -1.0
        if rho > 0:
            x = x + h
            done = actual <= ftol * cost and predicted <= ftol * cost
            cost = trial_cost
            if done or nfev >= max_nfev:
                why = FTOL if done else BUDGET
                break  # the accepted point's Jacobian is never needed
            ne = trial_equations()
            d2 = np.maximum(d2, np.diag(ne.jtj))
            mu *= max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
            nu = 2.0
        else:
            if abs(actual) <= ftol * cost and predicted <= ftol * cost:
                why = FTOL  # MINPACK's ftol test on a rejected step: little promised, less found
                break
            mu, nu = mu * nu, nu * 2
    return LMResult(x, float(cost), held, nfev, why)
