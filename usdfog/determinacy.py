"""Which parameters the patterns determine: the Jacobian of the residuals, the uncertainty it implies
under 8-bit noise in the target, and the parameters to hold so that the rest are determined."""

from __future__ import annotations

import numpy as np

from .params import ParameterSpace
from .problem import Problem, residuals

NOISE = 1.0 / 255.0          # the display-value noise the determinacy check assumes (8-bit quantisation)
UNDETERMINED = 0.05          # a parameter whose 1-sigma relative uncertainty exceeds this is undetermined
UNSEEN = 1e3                 # at the start, one this many times less determined than the best one is
                             # one the patterns cannot see at all (a bad start makes every one look weak)


def jacobian(problem: Problem, space: ParameterSpace, z: np.ndarray, h: float = 1e-3) -> np.ndarray:
    """Central-difference Jacobian of the residuals in internal coordinates (2n evaluations)."""
    columns = []
    for k in range(len(z)):
        dz = np.zeros_like(z)
        dz[k] = h
        columns.append((residuals(problem, space, z + dz) - residuals(problem, space, z - dz)) / (2 * h))
    return np.stack(columns, axis=1) if columns else np.zeros((0, 0))


def determinacy(J: np.ndarray) -> np.ndarray:
    """Per-parameter 1-sigma uncertainty under NOISE in the target samples.

    Gauss-Newton covariance NOISE^2 (J^T J / w)^-1, with w the residuals' mean weight (each residual
    carries sqrt(weight / total weight)); in internal units, which for asinh and linear parameters
    away from 0 are relative. A parameter is undetermined when its sigma exceeds UNDETERMINED.
    """
    if J.size == 0:
        return np.zeros(0)
    eigval, eigvec = np.linalg.eigh(J.T @ J * len(J))
    sigma_dir = NOISE / np.sqrt(np.maximum(eigval, 1e-300))
    return np.sqrt((eigvec ** 2) @ (sigma_dir ** 2))


def to_hold(names: list[str], J: np.ndarray, relative: bool = False) -> dict[str, list[str]]:
    """The parameters to hold so that the rest are determined, each with the parameters it trades
    against (those undetermined until it is held: a valley along which they change together, so
    holding any one of them would do). Greedy backward elimination: each round holds the one with
    the largest uncertainty given those already held (deleting its Jacobian column conditions on
    it), until every sigma is below UNDETERMINED, or with `relative`, below UNSEEN times the smallest."""
    keep = list(range(len(names)))
    hold: dict[str, list[str]] = {}
    sigma = determinacy(J[:, keep])
    while keep:
        limit = UNSEEN * sigma.min() if relative else UNDETERMINED
        worst = int(np.argmax(sigma))
        if sigma[worst] <= limit:
            break
        weak = {keep[k] for k in np.flatnonzero(sigma > limit)} - {keep[worst]}
        name = names[keep.pop(worst)]
        sigma = determinacy(J[:, keep])
        hold[name] = [names[k] for k, s in zip(keep, sigma) if k in weak and s <= limit]
    return hold
