"""Height fog in the fit: the falloff H by a profile over it, and the choice of model (uniform or height).

The trials (trials.py) evaluate any extinction, albedo, ambient and emission from one decomposition,
but the decomposition is for one density field: H changes the nodes' weights and paths themselves
(shaders/medium.glsl). So H is fitted as a profile: for each H the evaluator decomposes once more
(Evaluator.use_falloff, one GPU pass at the samples' pixels) and the fit of solve.py fits the rest;
the profile's least objective over log H is found on a geometric grid over FALLOFF_RANGE (in units of
the fog box's height along the up axis), each H's fit from the nearest H's values, refined by bounded
Brent from every local least of the grid, then by Gauss-Newton steps of H with the rest (the
derivative by log H from two decompositions more; NEWTON_STEPS). sigma_t0 is the extinction at
the stage's height origin h0 (which stays: with it free, sigma_t0 and h0 are one valley).

Model selection ("model no more than the scene needs"): the uniform model is fitted first, as
without height fog. Where the stage authors no falloff and the uniform fit reaches the threshold (it
converges, or is unexplained: residuals beyond the error model, which the test's noise then leaves
out), a score test at that fit asks whether the samples pull towards a density that changes
with height at all (`score`: two short marches more, for the derivative along 1/H at 0; SCORE_CHI2);
only where they do is the height model fitted. Otherwise (the uniform fit is above the threshold, or the
stage authors height fog) the height model is fitted and kept where it lowers the objective by more
than the target's noise allows, by a likelihood-ratio test with one degree of freedom (`chi2_drop`:
the drop over the noise variance along the direction the residuals moved, chi-square with one
degree of freedom under uniform fog, SELECT_CHI2 of it), and its fit converges (explains the samples
within the noise: more freedom that still does not is fitting what neither model reproduces, such as
a path tracer's multiple scattering); else the uniform values stand.
H is undetermined, held and named, where the profile does not rise by that test on either side of
its least value within the range (the patterns do not see the density change with height). Where H
is fitted, every sigma is the joint one with H's (the final fit's Jacobian carries d residuals /
d log H, solve._Fit's `columns`): a sigma_t0 with H held is too small by what it trades against H.
"""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np
import scipy   # its submodules load on first use: commands that end early start without them

from ..scene import HEIGHT_FALLOFF, Override, overridden

FALLOFF_RANGE = (0.02, 50.0)     # H searched, in units of the fog box's height along the up axis
GRID = 13                        # the profile's first points, geometric over FALLOFF_RANGE (a factor 1.9 apart)
LOG_TOLERANCE = 2e-3             # Brent's tolerance in log H (0.2% in H)
# The likelihood ratio (chi-square, one degree of freedom) the height model must reach to be kept, and
# the score test to be tried: 5 sigma of a one-parameter test (false alarm 6e-7 per fit).
SELECT_CHI2 = 25.0
DERIVATIVE_STEP = 0.02           # log H step of d residuals / d log H at the fitted H (its joint sigma)
NEWTON_STEPS = 3                 # joint Gauss-Newton refinements of H after the profile, at most
NEWTON_TOLERANCE = 0.1           # ... until a step is below this many of H's sigma
# The score test's: 3 sigma. A false alarm costs only the profile's time (the likelihood ratio then
# decides), a miss a wrong answer reported converged (a JPEG's uniform fit 11 sigma off scored 20).
SCORE_CHI2 = 9.0
SCORE_FALLOFF = 100.0            # H (in fog box heights) of the score test's derivative along 1/H at 0
SCORE_STEPS = 16                 # ... and the march steps of its two passes (height_direction)


def falloff_name(medium_path: str) -> str:
    return HEIGHT_FALLOFF.parameter(medium_path)


def box_height(medium) -> float:
    """The fog box's extent along the up axis, world scene units."""
    heights = medium.corners() @ np.asarray(medium.up)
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


def residuals(evaluator, result) -> np.ndarray:
    """The objective's residuals at a fit's values, from the evaluator's current decomposition."""
    return evaluator.problem.residuals(evaluator.radiance(result.medium, result.lights))


def noise_covariance(problem, evaluator, result, scaled: bool = True, linearised=None) -> np.ndarray:
    """The residuals' noise covariance (R, R) at a fit's values as its sigmas take it (solve.sigma_noise,
    from the fit's Jacobian at them): a JPEG's shared error per pattern in it, which a test with the
    per-sample noise alone took for a density that changes with height (thin uniform fog, a JPEG at
    quality 95: height fog kept at a likelihood ratio of 28.7, 4.4 sigma from uniform, "converged").
    `scaled` False: without the residuals' excess over it (SigmaNoise.noise); `linearised`: the fit's
    _linearised where the caller has it."""
    from .solve import sigma_noise
    radiance, r, J = linearised or _linearised(problem, evaluator, result)
    taken = sigma_noise(problem, problem.noise_components(radiance, evaluator.step_error), radiance, r, J, J.shape[1])
    return taken.covariance if scaled else taken.noise


def _linearised(problem, evaluator, result) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(radiance, residuals, their Jacobian by every fitted value) at a fit's values, from the trials."""
    radiance, d_radiance = evaluator.trials.radiance_and_jacobian(result.medium, result.lights,
                                                                  problem.space().fitted_lights)
    return radiance, problem.residuals(radiance), problem.residual_jacobian(radiance, d_radiance)


def chi2_drop(r_more: np.ndarray, r_less: np.ndarray, C: np.ndarray) -> float:
    """The likelihood-ratio statistic of one parameter more: (O_less - O_more) / v, O = r.r, v the
    noise variance along the direction d = r_less - r_more the residuals moved (d C d / d d). Linearised,
    under the smaller model the larger one's freedom removes the noise's component along the unit
    vector q = d / |d| (O_less - O_more = (q.e)^2), whose variance is q C q: chi-square with one degree
    of freedom. The objective is a weighted mean (objective.py), so its residuals' variances are each
    sample's over the number of samples; a per-sample floor (1/255 / sqrt(12)) as the unit was too
    large by that number (issue 24: height kept out at 14 of those units, thousands of these).""" 
    d = r_less - r_more
    dd = float(d @ d)
    if dd <= 0.0:
        return 0.0
    return (float(r_less @ r_less) - float(r_more @ r_more)) * dd / float(d @ C @ d)


def score(problem, evaluator, uniform, steps: int | None = None, scaled: bool = True) -> float:
    """The score (Lagrange multiplier) test for height fog at a uniform fit: the residuals' component
    along the derivative by 1/H at 0 that the uniform model's own parameters cannot absorb, squared over
    its noise variance (chi-square with one degree of freedom under uniform fog). The derivative is
    the residuals' change to a falloff of SCORE_FALLOFF fog box heights (a density change of 1% across
    the box: linear), the uniform model's from the trials' Jacobian, and the noise the uniform fit's
    sigmas took (FitResult.noise) where it has it; `scaled` False: the error model's without the
    residuals' excess over it (noise_covariance). `steps`: the marches' (SCORE_STEPS)."""
    at = _linearised(problem, evaluator, uniform)
    _, r, J = at
    j = height_direction(problem, evaluator, uniform, steps or SCORE_STEPS)
    q = j - J @ np.linalg.lstsq(J, j, rcond=None)[0]
    C = uniform.noise if scaled and uniform.noise is not None else \
        noise_covariance(problem, evaluator, uniform, scaled, at)
    v = float(q @ C @ q)
    return float(q @ r) ** 2 / v if v > 0 else 0.0


def height_direction(problem, evaluator, uniform, steps: int) -> np.ndarray:
    """d residuals along 1/H at the uniform fit, times SCORE_FALLOFF fog box heights: the difference of
    two marches of the uniform fit's values at the samples' pixels (shaders/march.glsl, one GPU pass
    each), with and without that falloff, at `steps`. A decomposition for that falloff (as the
    profile's), its sigma_t table included, for one radiance cost the street example about 4 of its
    13.5 CPU s; the two passes at SCORE_STEPS cost it about 0.4. Both marches share their nodes, so
    the quadrature's error cancels in the difference but for its own change with H, which is smooth:
    the test reads a direction, not the fit's precision (issue 24, against the decomposition at the
    fit's steps: street 0.033 against 0.008, pier 1.07 against 1.06, god rays 2.00 against 2.07, the
    JPEG height fog that must be caught 20.01 against 20.16)."""
    falloff = SCORE_FALLOFF * box_height(problem.scene.medium)
    flat, tilted = (evaluator.march(uniform.medium.with_height(h), uniform.lights, steps) for h in (0.0, falloff))
    return problem.residuals(tilted) - problem.residuals(flat)


def select(problem, evaluator, options, run, warm=None):
    """The fit with the model chosen (module docstring): `run(problem, evaluator, options, warm,
    columns=None)` is one fit of solve.py at the evaluator's current falloff. Returns the FitResult,
    its `height` set."""
    started = time.perf_counter()
    medium = problem.scene.medium
    stage_falloff = medium.height_falloff
    if stage_falloff > 0:       # the uniform model to compare with, by the same transport
        evaluator.use_falloff(0.0)
        evaluator.problem = evaluator.problem.with_single_scattering()
    spent = [0]                 # evaluations of every fit here, against the one budget

    def fit_once(fit_options, start, columns=None):
        left = options.max_evals - spent[0]
        if left < 1:
            raise _Spent()
        result = run(evaluator.problem, evaluator, dataclasses.replace(fit_options, max_evals=left), start,
                     columns=columns)
        spent[0] += result.evaluations
        if result.status == "stopped" and fit_options is not options:    # the callback stopped the profile
            raise _Spent("stopped")
        return result

    uniform = fit_once(options, warm)
    done = lambda result, choice: dataclasses.replace(result, height=choice, evaluations=spent[0],
                                                      seconds=time.perf_counter() - started)
    if uniform.status == "stopped":         # the callback stopped the fit: nothing more is tried
        return done(uniform, HeightChoice("uniform", "stopped by the callback; height fog not tried", 0.0))
    if stage_falloff == 0 and uniform.scattering is not None and uniform.scattering.model == "multiple":
        return done(uniform, HeightChoice(
            "uniform", "the values are for multiple scattering, which is traced in uniform fog only; "
                       "height fog not tried", 0.0))
    if stage_falloff == 0 and uniform.status in ("converged", "unexplained"):
        # Within the threshold is not within the noise along every direction: a JPEG's threshold
        # let uniform fog 17% off a height fog's sigma_t0 "converge" (issue 24). The score test asks.
        # An unexplained fit is at uniform fog's least too, with residuals beyond the error model:
        # the test asks whether they pull towards height fog, in the error model's noise without
        # that excess (which height fog's own residuals would swell, hiding it). A profile per such
        # fit cost a spot-rect-dome JPEG 20-30 decompositions of its 83 emitters, 40 minutes
        # (benchmarks/results/references_spot_rect_dome.md).
        t = score(evaluator.problem, evaluator, uniform, scaled=uniform.converged)
        if t <= SCORE_CHI2:
            explains = ("explains the samples within the target's noise" if uniform.converged else
                        "reaches the threshold with residuals the error model does not explain (unexplained)")
            return done(uniform, HeightChoice(
                "uniform", f"uniform fog {explains}, and they do not pull towards a density that changes with "
                           f"height (score test {t:.3g}, chi-square with one degree of freedom, at most "
                           f"{SCORE_CHI2:g}); height fog not tried", 0.0))
    # The profile's fits: no determinacy rounds, and from the nearest H's values alone (a scan per H,
    # where most H do not explain the samples, spent the 6000 evaluations on a noisy target).
    quick = dataclasses.replace(options, determinacy=False, scan=False)
    r_uniform = residuals(evaluator, uniform)
    profile: dict[float, tuple[float, object, np.ndarray]] = {}   # H -> (objective, fit, residuals)
    best_values = [uniform.parameters]

    def at(log_h: float) -> float:
        falloff = float(math.exp(log_h))
        if falloff not in profile:
            evaluator.use_falloff(falloff)
            # From the nearest H's values (the uniform fit's at first): a Brent step in one valley
            # from the values of the other valley's least stops there (continuation in H).
            near = min(profile, key=lambda h: abs(math.log(h) - log_h), default=None)
            result = fit_once(quick, best_values[0] if near is None else profile[near][1].parameters)
            profile[falloff] = (result.objective, result, residuals(evaluator, result))
            if result.objective <= min(f for f, *_ in profile.values()):
                best_values[0] = result.parameters
        return profile[falloff][0]

    try:
        return done(*_profile(problem, evaluator, options, uniform, r_uniform, stage_falloff, at, fit_once,
                              best_values, profile))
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
            tuple(sorted((h, f) for h, (f, *_) in profile.items()))))


def _uniform(uniform, stage_falloff: float, name: str, held: dict | None = None):
    """The uniform fit's result as the fit's, over a stage's height fog (its falloff written 0)."""
    x, written = dict(uniform.x), uniform.written
    if stage_falloff > 0:
        x[name], written = 0.0, overridden(written, Override(uniform.medium.path, HEIGHT_FALLOFF, 0.0))
    return dataclasses.replace(uniform, held={**uniform.held, **(held or {})}, x=x, written=written,
                               parameters={**uniform.parameters, name: 0.0})


class _Spent(Exception):
    """The evaluation budget is spent (between the fits of a profile)."""


def _profile(problem, evaluator, options, uniform, r_uniform, stage_falloff, at, fit_once, best_values, profile):
    """The height model from the profile `at` (select): (FitResult, HeightChoice)."""
    medium = problem.scene.medium

    scale = box_height(medium)
    lo, hi = (math.log(scale * r) for r in FALLOFF_RANGE)
    grid = np.linspace(lo, hi, GRID)
    # From the top of the range down: there the density is all but uniform, and the uniform fit's
    # values are the first start; each lower H starts from the one above.
    values = [at(g) for g in grid[::-1]][::-1]
    # Brent from every local least of the grid, not the least alone: the profile can have two
    # valleys, the height fog's and uniform fog's at the top of the range, and a grid point on each
    # side of the first can both lie above the second (issue 24, a JPEG target on the 7-point grid
    # before: H 1.03 and 3.8 around the truth's 2.16 at 0.0024 and 0.0013, H 700 at 0.00065, where
    # the truth's values reach 5.4e-5; the grid's points are now a factor 1.9 apart, not 3.7).
    least = [k for k in range(GRID) if values[k] <= min(values[max(k - 1, 0)], values[min(k + 1, GRID - 1)])]
    log_best, f_least = float(grid[int(np.argmin(values))]), min(values)
    for k in least:
        refined = scipy.optimize.minimize_scalar(at, bounds=(grid[max(k - 1, 0)], grid[min(k + 1, GRID - 1)]),
                                                 method="bounded", options={"xatol": LOG_TOLERANCE})
        if refined.fun < f_least:
            log_best, f_least = float(refined.x), float(refined.fun)
    at(log_best)
    falloff = float(math.exp(log_best))
    f_best, best, r_best = profile[falloff]
    f_uniform = uniform.objective
    # The noise as the fit's sigmas take it, at the height model's best (its residuals are noise
    # under either model: the larger model's, as an F test's denominator).
    C = noise_covariance(evaluator.problem, evaluator, best)
    for edge in (lo, hi):
        at(edge)
    drop = chi2_drop(r_best, r_uniform, C)
    rise = max(chi2_drop(r_best, profile[float(math.exp(edge))][2], C) for edge in (lo, hi))
    seen = max(rise, drop) > SELECT_CHI2
    better = drop > SELECT_CHI2
    trace = tuple(sorted((h, f) for h, (f, *_) in profile.items()))
    name = falloff_name(medium.path)
    test = f"likelihood ratio {drop:.3g}, chi-square with one degree of freedom, {SELECT_CHI2:g} needed"
    if not better and (seen or stage_falloff == 0):
        reason = (f"height fog's least objective {f_best:.3g} (H {falloff:.3g}) is not below uniform fog's "
                  f"{f_uniform:.3g} by more than the target's noise allows ({test}): uniform fog kept")
        evaluator.use_falloff(0.0)
        return (_uniform(uniform, stage_falloff, name, {name: _held(0.0, "stage")} if not seen else {}),
                HeightChoice("uniform", reason, 0.0, trace, f_uniform, f_best))
    # The height model: H where the profile is least (the stage's where the patterns cannot see it).
    if not seen:
        falloff = stage_falloff
    evaluator.use_falloff(falloff)
    final = fit_once(options, best_values[0], columns=_falloff_column(evaluator, falloff, name) if seen else None)
    for _ in range(NEWTON_STEPS if seen else 0):
        # Brent's H is the profile's least within LOG_TOLERANCE, which can be more than H's sigma
        # (0.2% against 0.17%: 3.5 sigma off, issue 24): Gauss-Newton steps of all the values
        # together, H's with them, to the joint least squares.
        step = _newton_step(evaluator, final, falloff)
        if abs(step) <= NEWTON_TOLERANCE * final.uncertainty.get(name, _uncertainty(0.0, 1.0)).relative:
            break
        falloff *= math.exp(step)
        evaluator.use_falloff(falloff)
        final = fit_once(options, final.parameters, columns=_falloff_column(evaluator, falloff, name))
    if seen and not final.converged:
        # More freedom that lowers the objective but still does not explain the samples is fitting
        # what neither model reproduces (multiple scattering a path tracer rendered, say): uniform.
        evaluator.use_falloff(0.0)
        reason = (f"height fog (H {falloff:.4g}) lowers the objective from {f_uniform:.3g} to {final.objective:.3g} "
                  f"but does not explain the samples either ({final.status}): uniform fog kept")
        return _uniform(uniform, stage_falloff, name), HeightChoice("uniform", reason, 0.0, trace, f_uniform,
                                                                     final.objective)
    extra = {"parameters": {**final.parameters, name: falloff}, "x": dict(final.x),
             "written": final.written, "held": dict(final.held)}
    if seen:
        extra["x"][name] = falloff
        extra["written"] = overridden(final.written, Override(final.medium.path, HEIGHT_FALLOFF, falloff))
        reason = (f"height fog (H {falloff:.4g}) lowers the objective from {f_uniform:.3g} (uniform) to "
                  f"{final.objective:.3g}, by more than the target's noise allows ({test})")
    else:
        extra["held"][name] = _held(falloff, "stage")
        reason = (f"height fog of the stage's H {falloff:.4g}: the patterns do not see the density change with "
                  f"height (over H from {math.exp(lo):.3g} to {math.exp(hi):.3g} the objective rises from its "
                  f"least by at most a likelihood ratio of {max(rise, drop):.3g}, {SELECT_CHI2:g} needed)")
    return (dataclasses.replace(final, **extra),
            HeightChoice("height", reason, falloff, trace, f_uniform, final.objective))


def _newton_step(evaluator, result, falloff: float) -> float:
    """The Gauss-Newton step in log H from a fit at `falloff`: the least-squares step of every value
    (the trials' Jacobian in their quantities) and log H (central differences) together."""
    _, r, J = _linearised(evaluator.problem, evaluator, result)
    column = _falloff_column(evaluator, falloff, "")(result.medium, result.lights)[""][0]
    return float(np.linalg.lstsq(np.column_stack([J, column]), -r, rcond=None)[0][-1])


def _falloff_column(evaluator, falloff: float, name: str):
    """solve._Fit's `columns` for H at `falloff`: d residuals / d log H by central differences over
    DERIVATIVE_STEP, each side its own decomposition (the evaluator goes back to `falloff`'s, kept)."""
    def columns(medium, lights):
        sides = []
        for step in (DERIVATIVE_STEP, -DERIVATIVE_STEP):
            evaluator.use_falloff(falloff * math.exp(step))
            sides.append(evaluator.problem.residuals(evaluator.radiance(medium, lights)))
        evaluator.use_falloff(falloff)
        return {name: ((sides[0] - sides[1]) / (2.0 * DERIVATIVE_STEP), falloff)}
    return columns


def _held(value: float, kept: str):
    from .solve import Held
    return Held(value, kept)


def _uncertainty(sigma: float, relative: float):
    from .solve import Uncertainty
    return Uncertainty(sigma, relative)
