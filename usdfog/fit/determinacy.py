"""Which parameters the patterns determine: the Jacobian of the residuals in each parameter's working
units (params.py: internal coordinates are those units, so the scale never vanishes at 0 or at a
bound), the uncertainty it implies under 8-bit noise in the target, and the parameters to hold so
that the rest are determined."""

from __future__ import annotations

from typing import Callable

import numpy as np

from .problem import NOISE

UNDETERMINED = 0.05          # a parameter whose 1-sigma uncertainty exceeds this (working units) is undetermined


def jacobian(residuals: Callable[[np.ndarray], np.ndarray], z: np.ndarray, bounds, h: float = 1e-3) -> np.ndarray:
    """Finite-difference Jacobian of the residuals at z: central inside the bounds, one-sided inwards
    on or next to a bound, so a parameter at a bound is judged by what moving it inwards does."""
    lo, hi = bounds
    z = np.asarray(z, dtype=np.float64)
    base = None
    columns = []
    for k in range(len(z)):
        up, down = z.copy(), z.copy()
        up[k], down[k] = z[k] + h, z[k] - h
        if down[k] < lo[k] or up[k] > hi[k]:
            if base is None:
                base = residuals(z)
            other = up if up[k] <= hi[k] else down
            columns.append((residuals(other) - base) / (other[k] - z[k]))
        else:
            columns.append((residuals(up) - residuals(down)) / (2 * h))
    return np.stack(columns, axis=1) if columns else np.zeros((0, 0))


def uncertainty(J: np.ndarray) -> np.ndarray:
    """Per-parameter 1-sigma uncertainty (working units) under NOISE in the target samples.

    Gauss-Newton covariance NOISE^2 (J^T J / w)^-1, with w the residuals' mean weight (each residual
    carries sqrt(weight / total weight)).
    """
    if J.size == 0:
        return np.zeros(J.shape[1] if J.ndim == 2 else 0)
    eigval, eigvec = np.linalg.eigh(J.T @ J * len(J))
    # Directions the residuals do not see at all (to rounding) get eigenvalues at the floor, so that
    # rounding's leak of them into a well-seen parameter's eigenvector stays negligible.
    floor = max(1e-14 * eigval.max(initial=0.0), 1e-300)
    sigma_dir = NOISE / np.sqrt(np.maximum(eigval, floor))
    return np.sqrt((eigvec ** 2) @ (sigma_dir ** 2))


def noise_uncertainty(J: np.ndarray, residual_noise: np.ndarray) -> np.ndarray:
    """Per-parameter 1-sigma uncertainty (working units) that the target's own noise leaves in a
    least-squares fit, for residual noise of covariance `residual_noise` (Problem.residual_noise):
    the sandwich H^-1 J^T C J H^-1 with H = J^T J, which holds for any objective's weighting and for
    samples whose noise is shared (filters that overlap)."""
    if J.size == 0:
        return np.zeros(J.shape[1] if J.ndim == 2 else 0)
    H_inv = np.linalg.pinv(J.T @ J)
    cov = H_inv @ (J.T @ residual_noise @ J) @ H_inv
    return np.sqrt(np.clip(np.diag(cov), 0.0, None))


def to_hold(names: list[str], J: np.ndarray) -> dict[str, list[str]]:
    """The parameters to hold so that the rest are determined, each with the parameters it trades
    against (those undetermined until it is held: a valley along which they change together, so
    holding any one of them would do). Greedy backward elimination: each round holds the one with
    the largest uncertainty given those already held (deleting its Jacobian column conditions on
    it), until every sigma is below UNDETERMINED."""
    keep = list(range(len(names)))
    hold: dict[str, list[str]] = {}
    sigma = uncertainty(J[:, keep])
    while keep:
        worst = int(np.argmax(sigma))
        if sigma[worst] <= UNDETERMINED:
            break
        weak = {keep[k] for k in np.flatnonzero(sigma > UNDETERMINED)} - {keep[worst]}
        name = names[keep.pop(worst)]
        sigma = uncertainty(J[:, keep])
        hold[name] = [names[k] for k, s in zip(keep, sigma) if k in weak and s <= UNDETERMINED]
    return hold
