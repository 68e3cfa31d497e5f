"""Height fog in the fit: the falloff H by a profile over it, and the choice of model (uniform or height).

The trials (trials.py) evaluate any extinction, albedo, ambient and emission from one decomposition,
but the decomposition is for one density field: H changes the nodes' weights and paths themselves
(shaders/medium.glsl). So H is fitted as a profile: for each H the evaluator decomposes once more
(Evaluator.use_falloff, one GPU pass at the samples' pixels) and the fit of solve.py fits the rest;
the profile's least objective over log H is found on a geometric grid over FALLOFF_RANGE (in units of
the fog box's height along the up axis) and refined by bounded Brent. sigma_t0 is the extinction at
the stage's height origin h0 (which stays: with it free, sigma_t0 and h0 are one valley).

Model selection ("model no more than the scene needs"): the uniform model is fitted first, as
without height fog. Where it explains the samples (the fit converges) and the stage authors no
falloff, nothing more is tried: a uniform scene's fit costs what it did. Otherwise the height model
is fitted and kept only where it lowers the objective by more than SELECT_SIGMA^2 residual noise
variances (one parameter more lowers it by about one at the noise) and its fit converges (explains
the samples within the noise: more freedom that still does not is fitting what neither model
reproduces, such as a path tracer's multiple scattering); else the uniform values stand.
H is undetermined, held and named, where the profile does not rise by that much on either side of
its least value within the range (the patterns do not see the density change with height).
"""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np
from scipy.optimize import minimize_scalar

from .problem import NOISE_FLOOR

FALLOFF_RANGE = (0.02, 50.0)     # H searched, in units of the fog box's height along the up axis
GRID = 7                         # the profile's first points, geometric over FALLOFF_RANGE
LOG_TOLERANCE = 2e-3             # Brent's tolerance in log H (0.2% in H)
SELECT_SIGMA = 5.0               # the height model must lower the objective by this^2 noise variances
CURVATURE_STEP = 0.02            # log H step of the profile's curvature at its least value (H's sigma)


def falloff_name(medium_path: str) -> str:
    return f"{medium_path}.usdfog:height:falloff"


def box_height(medium) -> float:
    """The fog box's extent along the up axis, world scene units."""
    lo, hi = np.asarray(medium.box_min, np.float64), np.asarray(medium.box_max, np.float64)
    corners = np.array([[(hi if i & (1 << k) else lo)[k] for k in range(3)] + [1.0] for i in range(8)])
    heights = (corners @ np.asarray(medium.world_from_box, np.float64).T)[:, :3] @ np.asarray(medium.up)
    return float(heights.max() - heights.min())


@dataclasses.dataclass(frozen=True)
class HeightChoice:
    """Which fog the fit's values are for, why, and the profile of the objective over H it read."""

    model: str                       # "uniform" | "height"
    reason: str
    falloff: float                   # H of the values (0: uniform)
    profile: tuple[tuple[float, float], ...] = ()   # (H, least objective) in the order fitted
    uniform_objective: float | None = None
    height_objective: float | None = None

    def to_json(self) -> dict:
        out = {"model": self.model, "why": self.reason, "falloff": self.falloff}
        if self.profile:
            out["profile"] = [[h, f] for h, f in self.profile]
            out["objective"] = {"uniform": self.uniform_objective, "height": self.height_objective}
        return out


def noise_variance(problem, result) -> float:
    """A residual's noise variance at a fit (its residual_noise, floored at the target's encoding)."""
    floor = NOISE_FLOOR["hdr" if problem.target.hdr else "ldr"]
    return max(float(result.residual_noise), floor ** 2)


def select(problem, evaluator, options, run, warm=None):
    """The fit with the model chosen (module docstring): `run(problem, evaluator, options, warm)` is
    one fit of solve.py at the evaluator's current falloff. Returns the FitResult, its `height` set."""
    started = time.perf_counter()
    medium = problem.scene.medium
    stage_falloff = medium.height_falloff
    if stage_falloff > 0:       # the uniform model to compare with, by the same transport
        evaluator.use_falloff(0.0)
        evaluator.problem = evaluator.problem.with_single_scattering()
    spent = [0]                 # evaluations of every fit here, against the one budget

    def fit_once(fit_options, start):
        left = options.max_evals - spent[0]
        if left < 1:
            raise _Spent()
        result = run(evaluator.problem, evaluator, dataclasses.replace(fit_options, max_evals=left), start)
        spent[0] += result.evaluations
        if result.status == "stopped" and fit_options is not options:    # the callback stopped the profile
            raise _Spent("stopped")
        return result

    uniform = fit_once(options, warm)
    done = lambda result, choice: dataclasses.replace(result, height=choice, evaluations=spent[0],
                                                      seconds=time.perf_counter() - started)
    if uniform.status == "stopped":         # the callback stopped the fit: nothing more is tried
        return done(uniform, HeightChoice("uniform", "stopped by the callback; height fog not tried", 0.0))
    if stage_falloff == 0 and uniform.converged:
        return done(uniform, HeightChoice(
            "uniform", "uniform fog explains the samples within the target's noise; height fog not tried", 0.0))
    if stage_falloff == 0 and uniform.scattering is not None and uniform.scattering.model == "multiple":
        return done(uniform, HeightChoice(
            "uniform", "the values are for multiple scattering, which is traced in uniform fog only; "
                       "height fog not tried", 0.0))
    noise = noise_variance(problem, uniform)
    quick = dataclasses.replace(options, determinacy=False)
    profile: dict[float, tuple[float, object]] = {}
    best_values = [uniform.parameters]

    def at(log_h: float) -> float:
        falloff = float(math.exp(log_h))
        if falloff not in profile:
            evaluator.use_falloff(falloff)
            result = fit_once(quick, best_values[0])
            profile[falloff] = (result.objective, result)
            if result.objective <= min(f for f, _ in profile.values()):
                best_values[0] = result.parameters
        return profile[falloff][0]

    try:
        return done(*_profile(problem, evaluator, options, uniform, stage_falloff, noise, at, fit_once, best_values,
                              profile))
    except _Spent as spent_out:
        # The uniform fit stands as it ended (its values; its status, or "stopped" where the callback
        # stopped the profile): the budget is the fit's whole.
        evaluator.use_falloff(0.0)
        result = _uniform(uniform, stage_falloff, falloff_name(medium.path))
        if spent_out.args == ("stopped",):
            from .solve import STATUS
            result = dataclasses.replace(result, status="stopped", message=STATUS["stopped"].format(final=result.objective))
        return done(result, HeightChoice(
            "uniform", f"the evaluation budget ({options.max_evals}) ran out, or the callback stopped the fit, "
                       "while height fog was fitted; the uniform fit's values", 0.0,
            tuple(sorted((h, f) for h, (f, _) in profile.items()))))


def _uniform(uniform, stage_falloff: float, name: str, held: dict | None = None):
    """The uniform fit's result as the fit's, over a stage's height fog (its falloff written 0)."""
    x, written = dict(uniform.x), dict(uniform.written)
    if stage_falloff > 0:
        x[name] = written[name] = 0.0
    return dataclasses.replace(uniform, held={**uniform.held, **(held or {})}, x=x, written=written,
                               parameters={**uniform.parameters, name: 0.0})


class _Spent(Exception):
    """The evaluation budget is spent (between the fits of a profile)."""


def _profile(problem, evaluator, options, uniform, stage_falloff, noise, at, fit_once, best_values, profile):
    """The height model from the profile `at` (select): (FitResult, HeightChoice)."""
    medium = problem.scene.medium

    scale = box_height(medium)
    lo, hi = (math.log(scale * r) for r in FALLOFF_RANGE)
    grid = np.linspace(lo, hi, GRID)
    values = [at(g) for g in grid]
    k = int(np.argmin(values))
    a, b = grid[max(k - 1, 0)], grid[min(k + 1, GRID - 1)]
    refined = minimize_scalar(at, bounds=(a, b), method="bounded", options={"xatol": LOG_TOLERANCE})
    log_best = float(refined.x) if refined.fun <= values[k] else float(grid[k])
    f_best = at(log_best)
    falloff = float(math.exp(log_best))
    f_uniform = uniform.objective
    edges = (at(lo), at(hi))
    seen = max(edges[0], edges[1], f_uniform) - f_best > SELECT_SIGMA ** 2 * noise
    better = f_uniform - f_best > SELECT_SIGMA ** 2 * noise
    trace = tuple(sorted((h, f) for h, (f, _) in profile.items()))
    name = falloff_name(medium.path)
    if not better and (seen or stage_falloff == 0):
        reason = (f"height fog's least objective {f_best:.3g} (H {falloff:.3g}) is not below uniform fog's "
                  f"{f_uniform:.3g} by more than the target's noise allows ({SELECT_SIGMA:g}^2 x {noise:.3g}): "
                  "uniform fog kept")
        evaluator.use_falloff(0.0)
        return (_uniform(uniform, stage_falloff, name, {name: _held(0.0, "stage")} if not seen else {}),
                HeightChoice("uniform", reason, 0.0, trace, f_uniform, f_best))
    # The height model: H where the profile is least (the stage's where the patterns cannot see it).
    if not seen:
        falloff = stage_falloff
    evaluator.use_falloff(falloff)
    final = fit_once(options, best_values[0])
    if seen and not final.converged:
        # More freedom that lowers the objective but still does not explain the samples is fitting
        # what neither model reproduces (multiple scattering a path tracer rendered, say): uniform.
        evaluator.use_falloff(0.0)
        reason = (f"height fog (H {falloff:.4g}) lowers the objective from {f_uniform:.3g} to {final.objective:.3g} "
                  f"but does not explain the samples either ({final.status}): uniform fog kept")
        return _uniform(uniform, stage_falloff, name), HeightChoice("uniform", reason, 0.0, trace, f_uniform,
                                                                     final.objective)
    extra = {"parameters": {**final.parameters, name: falloff}, "x": dict(final.x),
             "written": dict(final.written), "held": dict(final.held), "uncertainty": dict(final.uncertainty)}
    if seen:
        extra["x"][name] = extra["written"][name] = falloff
        sigma = _log_sigma(at, log_best, noise)
        if sigma is not None:
            extra["uncertainty"][name] = _uncertainty(sigma * falloff, sigma)
        reason = (f"height fog (H {falloff:.4g}) lowers the objective from {f_uniform:.3g} (uniform) to "
                  f"{final.objective:.3g}, by more than the target's noise allows ({SELECT_SIGMA:g}^2 x {noise:.3g})")
    else:
        extra["held"][name] = _held(falloff, "stage")
        reason = (f"height fog of the stage's H {falloff:.4g}: the patterns do not see the density change with "
                  f"height (the objective moves by at most {max(edges) - f_best:.3g} over H from "
                  f"{math.exp(lo):.3g} to {math.exp(hi):.3g})")
    return (dataclasses.replace(final, **extra),
            HeightChoice("height", reason, falloff, trace, f_uniform, final.objective))


def _log_sigma(at, log_h: float, noise: float) -> float | None:
    """1-sigma of log H from the profile's curvature: the objective r.r rises by one noise variance
    there (white noise: chi-square by one)."""
    h = CURVATURE_STEP
    curvature = (at(log_h + h) - 2.0 * at(log_h) + at(log_h - h)) / (h * h)
    if curvature <= 0:
        return None
    return math.sqrt(2.0 * noise / curvature)


def _held(value: float, kept: str):
    from .solve import Held
    return Held(value, kept)


def _uncertainty(sigma: float, relative: float):
    from .solve import Uncertainty
    return Uncertainty(sigma, relative)
