"""Optimisers over the bounded internal parameter vector: each takes the residual function r(z) (the
objective is |r|^2), a start, the box bounds and an evaluation budget, and returns an `Outcome`.
All are deterministic for the same inputs, and all take the bounds natively (a parameter can sit on
its bound and leave it).

| method | what it is |
|---|---|
| `least-squares` | scipy's trust-region reflective on the residual vector, 2-point Jacobian: it keeps the sum-of-squares structure that the others throw away (the default, from the stability suite) |
| `nelder-mead` | scipy's, with Gao & Han's adaptive coefficients, a simplex sized in internal units, and Kelley-style restarts: when a run stops (converged or stagnated), a fresh, smaller simplex is built around the best vertex, until a restart no longer improves the objective |
| `nelder-mead-adaptive` | the same without restarts |
| `nelder-mead-plain` | scipy's defaults (fixed coefficients, its 5% initial simplex), as the thesis ran it |
| `powell` | scipy's Powell, from the same start and first step |

Each takes `good_enough`, the objective below which a fit needs nothing more (least squares runs
again from where it stopped above it; the others ignore it). The residual function may raise `Stop`
(the fit's budget is spent, or its callback asked to stop): the run ends there with the best point
it saw.
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import numpy as np
import scipy   # its submodules load on first use: commands that end early start without them


class Stop(Exception):
    """Raised by a residual function to end the fit: `reason` is "budget" or "callback"."""

    def __init__(self, reason: str):
        super().__init__(reason)
        self.reason = reason


class _Stagnated(Exception):
    pass


@dataclasses.dataclass
class Outcome:
    z: np.ndarray
    fun: float
    nfev: int
    ended: str                  # "done" (the method's own stopping rule), "budget" or "callback"
    restarts: int = 0


class _Counter:
    """Counts a run's evaluations, keeps its best point, and detects stagnation (Kelley): over the
    last `window` evaluations the best value fell by less than `rtol` of itself (or `atol`), as
    happens when a simplex drifts along a flat valley and never shrinks."""

    def __init__(self, fun, budget: int, window: int = 0, rtol: float = 1e-4, atol: float = 0.0):
        self.fun, self.budget = fun, budget
        self.window, self.rtol, self.atol = window, rtol, atol
        self.nfev, self.best_f, self.best_z = 0, np.inf, None
        self._mark = (0, np.inf)       # (evaluation, best value) at the start of the window

    def residuals(self, z) -> np.ndarray:
        if self.nfev >= self.budget:
            raise Stop("budget")
        if self.window and self.nfev - self._mark[0] >= self.window:
            if self._mark[1] - self.best_f <= max(self.rtol * abs(self.best_f), self.atol):
                self._mark = (self.nfev, self.best_f)
                raise _Stagnated
            self._mark = (self.nfev, self.best_f)
        r = np.asarray(self.fun(z), dtype=np.float64)
        self.nfev += 1
        f = float(r @ r)
        if f < self.best_f:
            self.best_f, self.best_z = f, np.array(z, dtype=np.float64)
        return r

    def __call__(self, z) -> float:
        r = self.residuals(z)
        return float(r @ r)

    def outcome(self, z0, ended: str, restarts: int = 0) -> Outcome:
        z = self.best_z if self.best_z is not None else np.asarray(z0, dtype=np.float64)
        if ended == "done" and self.nfev >= self.budget:   # scipy's own maxfev ended it
            ended = "budget"
        return Outcome(z, self.best_f, self.nfev, ended, restarts)


def _run(body) -> str:
    try:
        body()
    except Stop as stop:
        return stop.reason
    return "done"


Residuals = Callable[[np.ndarray], np.ndarray]


def nelder_mead(residuals: Residuals, z0, bounds, *, max_evals: int, step: float = 0.5, xatol: float = 1e-4,
                fatol: float = 1e-12, good_enough: float = 0.0, jacobian=None, max_restarts: int = 4,
                adaptive: bool = True, scaled_simplex: bool = True) -> Outcome:
    """fatol: objective changes below this do not matter (it also ends a stagnating run). Its
    restarts run while they improve, whatever `good_enough` says; it uses no derivatives."""
    z0 = np.asarray(z0, dtype=np.float64)
    n = len(z0)
    counter = _Counter(residuals, max_evals, window=30 * (n + 1) if max_restarts else 0, atol=fatol)
    lo, hi = bounds
    state = {"restarts": 0}

    def body():
        size, centre, previous = step, z0, np.inf
        while True:
            options = dict(adaptive=adaptive, xatol=xatol, fatol=fatol, maxfev=max_evals, maxiter=max_evals)
            if scaled_simplex:
                # Steps inwards from a bound, so that no vertex is clipped onto its neighbour.
                direction = np.where(centre + size > hi, -1.0, 1.0)
                options["initial_simplex"] = np.vstack([centre, centre + size * np.diag(direction)])
            try:
                scipy.optimize.minimize(counter, centre, method="Nelder-Mead", bounds=list(zip(lo, hi)),
                                        options=options)
            except _Stagnated:
                pass
            improved = previous - counter.best_f
            if state["restarts"] >= max_restarts or improved <= max(fatol, 1e-9 * abs(counter.best_f)):
                return
            previous, centre = counter.best_f, counter.best_z
            size *= 0.5
            state["restarts"] += 1

    if n == 0:
        ended = _run(lambda: counter(z0))
        return counter.outcome(z0, ended)
    ended = _run(body)
    return counter.outcome(z0, ended, state["restarts"])


def nelder_mead_adaptive(residuals, z0, bounds, **kw) -> Outcome:
    return nelder_mead(residuals, z0, bounds, **{**kw, "max_restarts": 0})


def nelder_mead_plain(residuals, z0, bounds, **kw) -> Outcome:
    return nelder_mead(residuals, z0, bounds, **{**kw, "max_restarts": 0, "adaptive": False, "scaled_simplex": False})


def powell(residuals, z0, bounds, *, max_evals: int, step: float = 0.5, xatol: float = 1e-4,
           fatol: float = 1e-12, good_enough: float = 0.0, jacobian=None) -> Outcome:
    """`good_enough` and `jacobian` are not used: scipy's Powell stops by its own tolerances and
    uses no derivatives."""
    z0 = np.asarray(z0, dtype=np.float64)
    counter = _Counter(residuals, max_evals)
    lo, hi = bounds

    def body():
        if len(z0) == 0:
            counter(z0)
            return
        scipy.optimize.minimize(counter, z0, method="Powell", bounds=list(zip(lo, hi)),
                                options=dict(xtol=xatol, ftol=1e-10, maxfev=max_evals, direc=step * np.eye(len(z0))))

    return counter.outcome(z0, _run(body))


# Least squares' Jacobians, one per run (below): the analytic one where the trials give it, then
# finite differences, forward, central (across a kink it averages the two sides), and forward with a
# smaller step.
JACOBIANS = (("2-point", 1e-3), ("3-point", 1e-3), ("2-point", 1e-4))


def least_squares(residuals, z0, bounds, *, max_evals: int, step: float = 0.5, xatol: float = 1e-4,
                  fatol: float = 1e-12, good_enough: float = 0.0, jacobian=None) -> Outcome:
    """Trust-region reflective Gauss-Newton; tolerances relative (internal units are ~relative
    already); its first trust region is |z0| wide, within the bounds. `jacobian(z)`: the residuals'
    derivative, else finite differences.

    The objective has kinks (HSV's max and min switch channels; display values clip at 1): where a
    finite-difference step straddles one, the Jacobian is wrong, the trust region collapses and the
    run stops short. Ended above `good_enough`, it runs again from where it stopped with the next of
    JACOBIANS, while each run at least halves the objective."""
    z0 = np.asarray(z0, dtype=np.float64)
    counter = _Counter(residuals, max_evals)
    lo, hi = bounds
    state = {"restarts": 0}
    runs = ([(jacobian, None)] if jacobian is not None else []) + list(JACOBIANS)

    def body():
        if len(z0) == 0:
            counter(z0)
            return
        start, previous = np.clip(z0, lo, hi), np.inf
        for jac, diff_step in runs:
            scipy.optimize.least_squares(counter.residuals, start, bounds=(lo, hi), method="trf", jac=jac,
                                         diff_step=diff_step, x_scale=1.0, xtol=xatol * 1e-4, ftol=1e-12, gtol=1e-14,
                                         max_nfev=max_evals)
            if counter.best_f <= good_enough or counter.best_f > 0.5 * previous:
                return
            start, previous = counter.best_z, counter.best_f
            state["restarts"] += 1

    return counter.outcome(z0, _run(body), state["restarts"])


METHODS = {
    "least-squares": least_squares,
    "nelder-mead": nelder_mead,
    "nelder-mead-adaptive": nelder_mead_adaptive,
    "nelder-mead-plain": nelder_mead_plain,
    "powell": powell,
}
