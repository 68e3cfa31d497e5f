"""Where a fit starts, whatever the stage says: a scan by variable projection.

For a fixed sigma_t and rho the radiance of every sample is linear in the rest (trials.py):

    L_c = sum_l E_lc g_l [S_lc exp(-sigma_t tau_l) + rho sigma_t A_lc(sigma_t)] + rho L_m (1 - exp(-sigma_t D))

(E_lc each fitted light's emission per channel, g_l its geometry factor, lights not fitted fixed at
the stage's). So on a grid of (sigma_t, rho) (sigma_t: the trial table's grid) the best non-negative emissions and ambient come from one
small linear least-squares solve (scipy's NNLS) on the unclipped samples, weighted by the slope of the
display encoding at the target so that it approximates display-value differences. The grid's local
minima, best first, are the candidates the fit polishes with the thesis' objective; none of them
depends on the stage's fog or light values, so neither does the fit's basin.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import scipy   # its submodules load on first use: commands that end early start without them

from ..images import display_decode
from .params import ParameterSpace, emission_names, extinction_range, medium_names, ratios
from .problem import Problem, display_slope
from .trials import Trials, sigma_grid

RHO_GRID = np.array([0.05, 0.2, 0.35, 0.5, 0.65, 0.8, 0.9, 1.0])
CANDIDATES = 4          # local minima of the scan handed to the polish, at most
CEILING = 1.0 - 0.5 / 255


@dataclasses.dataclass(frozen=True)
class Candidate:
    values: dict[str, float]     # parameter name -> physical value (every parameter of the space)
    cost: float                  # the scan's weighted linear least-squares cost


def scan(problem: Problem, trials: Trials, space: ParameterSpace) -> list[Candidate]:
    """The scan's candidates, best first (at most CANDIDATES), as values of `space`'s parameters."""
    scene, parts = problem.scene, trials.parts
    objective = problem.objective
    active = [int(i) for i in trials.active]
    fitted = [k for k, i in enumerate(active) if scene.lights[i].path in problem.fit_lights]
    fixed = [k for k in range(len(active)) if k not in fitted]
    # Samples at the display's ceiling (an LDR target's clipped ones, or an HDR target's beyond the
    # display range) say only "at least this bright": the linear solve leaves them out.
    keep = ~objective.clipped & (objective.target.max(axis=1) < CEILING)
    target = display_decode(objective.target[keep], problem.colour_choice).astype(np.float64)          # (N, 3)
    # Row weights: the objective's term weights (alpha, beta over their patterns' weights) times the
    # display encoding's slope, so that a linear residual costs about what its display difference does.
    fog = objective.fog[keep]
    w = objective.weights[keep]
    term = np.where(fog, objective.alpha / max(w[fog].sum(), 1e-30), objective.beta / max(w[~fog].sum(), 1e-30))
    rows = np.sqrt(w * term)[:, None] * display_slope(target, problem.colour_choice)             # (N, 3)

    geometry = np.array([scene.lights[i].geometry_factor for i in active])               # (L,)
    fixed_intensity = np.array([scene.lights[active[k]].radiant_intensity for k in fixed]).reshape(-1, 3)
    medium = scene.medium
    if medium is None:
        sigmas, rhos = np.zeros(1), np.zeros(1)
    else:
        sigmas, rhos = sigma_grid(*reversed(extinction_range(medium))), RHO_GRID
    # The linear parts at the samples, for every sigma_t of the grid: (N, L, J, 3) and (N, J).
    decay = np.exp(-sigmas[None, None, :] * parts.surface_path[:, :, None])              # (P, E, J)
    surface = problem.linear_samples(trials.per_light(parts.surface[:, :, None, :] * decay[..., None]))[keep]
    inscatter = problem.linear_samples(np.stack([trials.inscatter_sums(s) for s in sigmas], axis=2))[keep]
    ambient = problem.linear_samples(1.0 - np.exp(-sigmas[None, :] * parts.path_in_fog[:, None]))[keep]

    n, n_fit = len(target), len(fitted)
    cost = np.full((len(sigmas), len(rhos)), np.inf)
    solutions = {}
    for j, sigma in enumerate(sigmas):
        for i, rho in enumerate(rhos):
            basis = surface[:, :, j] + (rho * sigma) * inscatter[:, :, j]                 # (N, L, 3)
            rhs = target - np.einsum("nlc,lc->nc", basis[:, fixed], fixed_intensity)
            # Unknowns: E_lc for each fitted light and channel, then L_m; rows: (sample, channel).
            design = np.zeros((n, 3, 3 * n_fit + 1))
            for a, k in enumerate(fitted):
                for c in range(3):
                    design[:, c, 3 * a + c] = geometry[k] * basis[:, k, c]
            design[:, :, -1] = rho * ambient[:, j, None]
            x, residual = scipy.optimize.nnls((design * rows[..., None]).reshape(3 * n, -1), (rhs * rows).ravel())
            cost[j, i] = residual ** 2
            solutions[j, i] = x
    return [_candidate(space, problem, active, fitted, sigmas[j], rhos[i], solutions[j, i], cost[j, i])
            for j, i in _local_minima(cost)[:CANDIDATES]]


def _local_minima(cost: np.ndarray) -> list[tuple[int, int]]:
    """Grid points no neighbour (8-connected) beats, best first."""
    padded = np.pad(cost, 1, constant_values=np.inf)
    J, I = cost.shape
    minima = []
    for j in range(J):
        for i in range(I):
            window = padded[j:j + 3, i:i + 3]
            if np.isfinite(cost[j, i]) and cost[j, i] <= window.min():
                minima.append((j, i))
    return sorted(minima, key=lambda ji: cost[ji])


def _candidate(space, problem, active, fitted, sigma, rho, x, cost) -> Candidate:
    values = space.values()
    medium = problem.scene.medium
    if medium is not None:
        ext, alb, amb = medium_names(medium)
        values[ext], values[alb], values[amb] = float(sigma), float(rho), float(x[-1])
    for a, k in enumerate(fitted):
        light = problem.scene.lights[active[k]]
        mean, rg, bg = ratios(x[3 * a:3 * a + 3])
        names = emission_names(light.path)
        if mean > 0:
            values[names[0]], values[names[1]], values[names[2]] = mean, rg, bg
        else:   # no light of its own in any sample: keep the stage's colour, at no brightness
            values[names[0]] = 0.0
    bounded = {p.name: min(max(values[p.name], p.lower), p.upper) for p in space.parameters}
    return Candidate(bounded, float(cost))
