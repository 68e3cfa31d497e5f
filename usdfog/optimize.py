"""Optimisers over the internal parameter vector, each returning an `Outcome`.

`nelder-mead` is scipy's, with Gao & Han's adaptive coefficients (they keep the simplex from
collapsing in higher dimension), a simplex sized in internal units (each about one natural step of
its parameter, see params.py), an evaluation budget, and Kelley-style restarts: when a run stops
(converged or stagnated), a fresh, smaller simplex is built around the best vertex, until a
restart no longer improves the objective. Deterministic for the same inputs.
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

    def __call__(self, z):
        if self.nfev >= self.budget:
            raise _Budget
        if self.window and self.nfev - self._mark[0] >= self.window:
            if self._mark[1] - self.best_f <= max(self.rtol * abs(self.best_f), self.atol):
                self._mark = (self.nfev, self.best_f)
                raise _Stagnated
            self._mark = (self.nfev, self.best_f)
        f = float(self.fun(z))
        self.nfev += 1
        if f < self.best_f:
            self.best_f, self.best_z = f, np.array(z, dtype=np.float64)
            self.history.append((self.nfev, f))
            if self.callback is not None and self.callback(self.nfev, f, self.best_z) is False:
                raise _Abort
        return f


def nelder_mead(fun: Callable[[np.ndarray], float], z0: np.ndarray, *, step: float = 0.5, max_evals: int = 2000,
                xatol: float = 1e-4, fatol: float = 1e-12, max_restarts: int = 4,
                callback=None) -> Outcome:
    """fatol: objective changes below this do not matter (it also ends a stagnating run)."""
    z0 = np.asarray(z0, dtype=np.float64)
    n = len(z0)
    counter = _Counter(fun, max_evals, callback, window=30 * (n + 1), atol=fatol)
    if n == 0:
        counter(z0)
        return Outcome(z0, counter.best_f, counter.nfev, 0, counter.history)
    status, restarts, size, centre = 0, 0, step, z0
    previous = np.inf
    try:
        while True:
            simplex = np.vstack([centre, centre + size * np.eye(n)])
            try:
                optimize.minimize(counter, centre, method="Nelder-Mead",
                                  options=dict(adaptive=True, initial_simplex=simplex, xatol=xatol, fatol=fatol,
                                               maxfev=max_evals, maxiter=max_evals))
            except _Stagnated:
                pass
            improved = previous - counter.best_f
            if restarts >= max_restarts or improved <= max(fatol, 1e-9 * abs(counter.best_f)):
                break
            previous, centre = counter.best_f, counter.best_z
            size *= 0.5
            restarts += 1
    except _Budget:
        status = 1
    except _Abort:
        status = 2
    return Outcome(counter.best_z, counter.best_f, counter.nfev, status, counter.history, restarts)


METHODS = {"nelder-mead": nelder_mead}
