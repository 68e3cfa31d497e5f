"""Optimisers over the internal parameter vector: each takes the residual function r(z) (the
objective is |r|^2) and returns an `Outcome`. All are deterministic for the same inputs.

- `nelder-mead`: scipy's, with Gao & Han's adaptive coefficients (they keep the simplex from
  collapsing in higher dimension), a simplex sized in internal units (each about one natural step of
  its parameter, see params.py), an evaluation budget, and Kelley-style restarts: when a run stops
  (converged or stagnated), a fresh, smaller simplex is built around the best vertex, until a
  restart no longer improves the objective.
- `nelder-mead-adaptive`: the same without restarts; `nelder-mead-plain`: scipy's defaults (fixed
  coefficients, its 5% initial simplex), as the thesis ran it.
- `powell`: scipy's Powell, from the same start and first step.
- `least-squares`: scipy's trust-region reflective on the residual vector, with a 2-point
  finite-difference Jacobian: it keeps the sum-of-squares structure that the others throw away.
  When it converges to a point that does not fit (objective above `good_enough`), it restarts from
  fixed kicks off the start, keeping the best.
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import numpy as np
from scipy import optimize

STATUS = {
    0: "converged: the simplex shrank below the tolerances or stagnated, and a restart found nothing better",
    1: "stopped: the evaluation budget is spent",
    2: "stopped by the callback",
}


@dataclasses.dataclass
class Outcome:
    z: np.ndarray
    fun: float
    nfev: int
    status: int
    history: list[tuple[int, float]]     # (evaluations so far, best objective so far), at improvements
    restarts: int = 0

    @property
    def message(self) -> str:
        return STATUS[self.status]


class _Budget(Exception):
    pass


class _Abort(Exception):
    pass


class _Stagnated(Exception):
    pass


class _Counter:
    """Counts evaluations, keeps the best point, ends the run when the budget is spent, and detects
    stagnation (Kelley): over the last `window` evaluations the best value fell by less than
    `rtol` of itself (or `atol`), as happens when the simplex drifts along a flat valley and never
    shrinks."""

    def __init__(self, fun, budget: int, callback=None, window: int = 0, rtol: float = 1e-4, atol: float = 0.0):
        self.fun, self.budget, self.callback = fun, budget, callback
        self.window, self.rtol, self.atol = window, rtol, atol
        self.nfev, self.best_f, self.best_z = 0, np.inf, None
        self.history: list[tuple[int, float]] = []
        self._mark = (0, np.inf)       # (evaluation, best value) at the start of the window

    def residuals(self, z) -> np.ndarray:
        if self.nfev >= self.budget:
            raise _Budget
        if self.window and self.nfev - self._mark[0] >= self.window:
            if self._mark[1] - self.best_f <= max(self.rtol * abs(self.best_f), self.atol):
                self._mark = (self.nfev, self.best_f)
                raise _Stagnated
            self._mark = (self.nfev, self.best_f)
        r = np.asarray(self.fun(z), dtype=np.float64)
        f = float(r @ r)
        self.nfev += 1
        if f < self.best_f:
            self.best_f, self.best_z = f, np.array(z, dtype=np.float64)
            self.history.append((self.nfev, f))
            if self.callback is not None and self.callback(self.nfev, f, self.best_z) is False:
                raise _Abort
        return r

    def __call__(self, z) -> float:
        r = self.residuals(z)
        return float(r @ r)


def _run(counter: _Counter, body) -> int:
    """Run `body`, turning the counter's exceptions into a status."""
    try:
        body()
    except _Budget:
        return 1
    except _Abort:
        return 2
    return 0


def nelder_mead(residuals: Callable[[np.ndarray], np.ndarray], z0: np.ndarray, *, step: float = 0.5,
                max_evals: int = 2000, xatol: float = 1e-4, fatol: float = 1e-12, max_restarts: int = 4,
                adaptive: bool = True, scaled_simplex: bool = True, callback=None) -> Outcome:
    """fatol: objective changes below this do not matter (it also ends a stagnating run)."""
    z0 = np.asarray(z0, dtype=np.float64)
    n = len(z0)
    counter = _Counter(residuals, max_evals, callback, window=30 * (n + 1) if max_restarts else 0, atol=fatol)
    if n == 0:
        counter(z0)
        return Outcome(z0, counter.best_f, counter.nfev, 0, counter.history)
    state = {"restarts": 0}

    def body():
        size, centre, previous = step, z0, np.inf
        while True:
            options = dict(adaptive=adaptive, xatol=xatol, fatol=fatol, maxfev=max_evals, maxiter=max_evals)
            if scaled_simplex:
                options["initial_simplex"] = np.vstack([centre, centre + size * np.eye(n)])
            try:
                optimize.minimize(counter, centre, method="Nelder-Mead", options=options)
            except _Stagnated:
                pass
            improved = previous - counter.best_f
            if state["restarts"] >= max_restarts or improved <= max(fatol, 1e-9 * abs(counter.best_f)):
                return
            previous, centre = counter.best_f, counter.best_z
            size *= 0.5
            state["restarts"] += 1

    status = _run(counter, body)
    return Outcome(counter.best_z, counter.best_f, counter.nfev, status, counter.history, state["restarts"])


def nelder_mead_adaptive(residuals, z0, **kw) -> Outcome:
    return nelder_mead(residuals, z0, **{**kw, "max_restarts": 0})


def nelder_mead_plain(residuals, z0, **kw) -> Outcome:
    return nelder_mead(residuals, z0, **{**kw, "max_restarts": 0, "adaptive": False, "scaled_simplex": False})


def powell(residuals, z0, *, step: float = 0.5, max_evals: int = 2000, xatol: float = 1e-4,
           fatol: float = 1e-12, callback=None) -> Outcome:
    z0 = np.asarray(z0, dtype=np.float64)
    counter = _Counter(residuals, max_evals, callback)

    def body():
        optimize.minimize(counter, z0, method="Powell",
                          options=dict(xtol=xatol, ftol=1e-10, maxfev=max_evals, direc=step * np.eye(len(z0))))

    status = _run(counter, body)
    return Outcome(counter.best_z if counter.best_z is not None else z0, counter.best_f, counter.nfev, status,
                   counter.history)


def least_squares(residuals, z0, *, step: float = 0.5, max_evals: int = 2000, xatol: float = 1e-4,
                  fatol: float = 1e-12, good_enough: float = 0.0, max_restarts: int = 3, callback=None) -> Outcome:
    """Trust-region reflective Gauss-Newton. Its tolerances are relative: ftol/gtol on the cost,
    xtol on the step (internal units are ~relative already). Its first trust region is |z0| wide,
    so the parameters' upper bounds (a penalty residual, params.py) are what keeps a first step
    from jumping to where every sample has clipped to white."""
    z0 = np.asarray(z0, dtype=np.float64)
    counter = _Counter(residuals, max_evals, callback)
    state = {"restarts": 0}
    # Fixed directions for the restarts, so a fit is deterministic.
    kicks = np.random.default_rng(0).normal(size=(max_restarts, len(z0)))

    def body():
        start = z0
        while True:
            optimize.least_squares(counter.residuals, start, method="trf", jac="2-point", diff_step=1e-4,
                                   x_scale=1.0, xtol=xatol * 1e-2, ftol=1e-10, gtol=1e-12,
                                   max_nfev=max_evals)
            # A local minimum that does not fit the target: start again, a few steps off the start.
            if counter.best_f <= good_enough or state["restarts"] >= max_restarts:
                return
            start = z0 + 2.0 * step * kicks[state["restarts"]]
            state["restarts"] += 1

    status = _run(counter, body)
    return Outcome(counter.best_z if counter.best_z is not None else z0, counter.best_f, counter.nfev, status,
                   counter.history, state["restarts"])


METHODS = {
    "nelder-mead": nelder_mead,
    "nelder-mead-adaptive": nelder_mead_adaptive,
    "nelder-mead-plain": nelder_mead_plain,
    "powell": powell,
    "least-squares": least_squares,
}

