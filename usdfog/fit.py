"""Inverse transfer: fit fog and light parameters so the scene's pattern samples match the target's.

`fit(problem, options) -> FitResult`, shaped like scipy's OptimizeResult, over a `Problem`
(problem.py), with the rank checks of determinacy.py.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np
from threadpoolctl import threadpool_limits

from .determinacy import NOISE, determinacy, jacobian, to_hold
from .optimize import METHODS, STATUS, Outcome
from .params import ParameterSpace, visible
from .problem import Problem, ambient_scale, residual_function
from .scene import Light, Medium

# The samples' noise floor: float targets carry the model's own error (float32, the step count),
# 8-bit ones at least their quantisation (1/sqrt(12) of a step).
NOISE_FLOOR = {"hdr": 0.01 / 255, "ldr": NOISE / np.sqrt(12)}
JPEG_GOOD_ENOUGH = 10 * NOISE ** 2   # JPEG's block errors leave this much where the fit is right


def good_enough(problem: Problem) -> float:
    """An objective above this does not fit the target: least squares restarts from elsewhere.
    At the truth each term of the objective is a weighted mean over about three components (V and
    the chroma vector) of sigma^2 each, sigma the samples' noise: this allows three sigma in each."""
    if problem.target.subsampling is not None:
        return JPEG_GOOD_ENOUGH
    floor = NOISE_FLOOR["hdr" if problem.target.hdr else "ldr"]
    sigma = max(problem.sample_noise, problem.step_error or 0.0, floor)
    return (problem.objective.alpha + problem.objective.beta) * 3 * (3 * sigma) ** 2


@dataclasses.dataclass(frozen=True)
class FitOptions:
    """method: optimiser name (optimize.METHODS). max_evals: evaluation budget for the whole fit.
    step: initial simplex size (internal units). xatol: simplex size at convergence (internal
    units, ~relative). fatol: objective changes that do not matter. determinacy: check which parameters the patterns determine at the solution,
    and hold the others."""

    method: str = "least-squares"        # chosen from the stability suite (docs/stability.md)
    max_evals: int = 6000
    step: float = 0.5
    xatol: float = 1e-4
    fatol: float = 1e-3 * NOISE ** 2     # a thousandth of an 8-bit step squared: below any target's noise
    determinacy: bool = True


@dataclasses.dataclass
class FitResult:
    x: dict[str, object]                 # attribute -> value, for what the patterns determine
    parameters: dict[str, float]         # every internal parameter's physical value at the solution
    undetermined: dict[str, dict]        # internal parameter -> {"value", "kept": "stage" | "fit",
                                         #   "with": the parameters it trades against}
    written: dict[str, object]           # what the override layer gets: x, plus undetermined values
                                         # kept where the fit left them (the look needs them)
    objective: float
    initial_objective: float
    evaluations: int
    status: int
    message: str
    history: list[tuple[int, float]]
    seconds: float
    medium: Medium | None
    lights: tuple[Light, ...]
    uncertainty: dict[str, float] = dataclasses.field(default_factory=dict)

    @property
    def success(self) -> bool:
        return self.status == 0


def _visible_fog(space: ParameterSpace) -> ParameterSpace:
    """The start with its fog made visible (params.visible)."""
    medium, _ = space.scene_values(space.values(space.initial()))
    if medium is None:
        return space
    probe = visible(medium)
    return space.with_values({f"{medium.path}.usdfog:extinction": probe.extinction,
                              f"{medium.path}.usdfog:albedo": probe.albedo})


def fit(problem: Problem, options: FitOptions = FitOptions(), callback=None) -> FitResult:
    """Fit the scene's fog and the chosen lights to the target (see FitOptions and _fit)."""
    # The fit's matrices are small (samples x 3 + 3L): BLAS threads only cost there, up to 200x
    # for an SVD when the cores are busy (measured on the 2-core machine).
    with threadpool_limits(limits=1, user_api="blas"):
        return _fit(problem, options, callback)


def _fit(problem: Problem, options: FitOptions, callback) -> FitResult:
    """Fit the scene's fog and the chosen lights to the target (see FitOptions).

    At the start and after the optimiser stops, the Jacobian shows which parameters the patterns
    leave undetermined (determinacy.to_hold). Those are held: at the stage's value when the rest can
    still reproduce the fit, else where the fit left it; the rest are refitted and checked again.
    """
    started = time.perf_counter()
    if options.method not in METHODS:
        raise ValueError(f"unknown method {options.method!r} ({', '.join(METHODS)})")
    method = METHODS[options.method]
    space = ParameterSpace.build(problem.scene, problem.fit_lights, colors=problem.target_colors(),
                                 ambient_scale=ambient_scale(problem))
    initial_space = ParameterSpace.build(problem.scene, problem.fit_lights)
    initial_values = {p.name: p.value for p in initial_space.parameters}
    r0 = residual_function(problem, initial_space)(initial_space.initial())
    f0 = float(r0 @ r0)
    evaluations, history = 1, [(1, f0)]

    def run(space: ParameterSpace, budget):
        nonlocal evaluations
        extra = {"good_enough": good_enough(problem)} if options.method == "least-squares" else {}
        outcome: Outcome = method(residual_function(problem, space), space.initial(), step=options.step,
                                  max_evals=max(budget, 1), xatol=options.xatol, fatol=options.fatol,
                                  callback=callback, **extra)
        history.extend((evaluations + n, f) for n, f in outcome.history)
        evaluations += outcome.nfev
        return space.with_values(space.values(outcome.z)), outcome

    undetermined: dict[str, dict] = {}
    # The search starts where the fog is visible: in clear air (sigma_t = 0) or with albedo 0 nothing
    # in the objective responds to albedo or ambient, and Gauss-Newton steps from there go astray.
    space = _visible_fog(space)
    if options.determinacy:
        # Rank check at the start: what the patterns cannot see at all (every light's brightness,
        # from fog lines alone) is held at the stage's value before the optimiser can drift along it.
        probe = space
        J = jacobian(problem, probe, probe.initial())
        evaluations += 2 * J.shape[1]
        hold = to_hold([p.name for p in probe.varying], J, relative=True)
        if hold:
            space = space.hold(set(hold), {n: initial_values[n] for n in hold if n in initial_values})
            undetermined.update({n: {"value": space.values(space.initial())[n], "kept": "stage", "with": w}
                                 for n, w in hold.items()})
    # Keep a third of the budget for the check at the solution and the refits it may ask for.
    space, outcome = run(space, (2 * options.max_evals) // 3 - evaluations)
    sigma = np.zeros(0)
    for _ in range(len(space.parameters)):
        if not options.determinacy or outcome.status == 2 or not space.varying:
            break
        J = jacobian(problem, space, space.initial())
        evaluations += 2 * J.shape[1]
        sigma = determinacy(J)
        hold = to_hold([p.name for p in space.varying], J)
        if not hold:
            break
        at_stage = space.hold(set(hold), {n: initial_values[n] for n in hold if n in initial_values})
        refit, trial = run(at_stage, options.max_evals - evaluations)
        kept = "stage"
        # The stage's values stay when the samples cannot tell them from the fitted ones: the
        # objective (a mean squared display difference) grows by less than one 8-bit step squared.
        if trial.fun <= outcome.fun + NOISE ** 2:
            space, outcome = refit, trial
        else:  # the stage's values cannot carry the look: keep them where the fit found them
            space, kept = space.hold(set(hold)), "fit"
        values_now = space.values(space.initial())
        undetermined.update({n: {"value": values_now[n], "kept": kept, "with": w} for n, w in hold.items()})
    values = space.values(space.initial())
    medium, lights = space.scene_values(values)
    determined = _attributes(space, values, medium, lights, set(undetermined))
    written = _attributes(space, values, medium, lights, {n for n, u in undetermined.items() if u["kept"] == "stage"})
    status = 1 if evaluations >= options.max_evals and outcome.status == 0 else outcome.status
    return FitResult(
        x=determined, parameters=values, undetermined=undetermined, written=written, objective=outcome.fun,
        initial_objective=f0, evaluations=evaluations, status=status, message=STATUS[status],
        history=_monotone(history), seconds=time.perf_counter() - started, medium=medium, lights=lights,
        uncertainty={p.name: float(s) for p, s in zip(space.varying, sigma)})


def _monotone(history):
    out, best = [], np.inf
    for n, f in sorted(history):
        if f < best:
            best = f
            out.append((n, f))
    return out


def _attributes(space, values, medium, lights, excluded) -> dict[str, object]:
    """USD attributes for the fitted values, leaving out what depends on an `excluded` parameter:
    fog attributes one to one, and a light's intensity and colour together (its colour is normalised
    to a largest channel of 1, so both depend on all three of its emission parameters)."""
    out: dict[str, object] = {}
    if medium is not None:
        for attr in ("extinction", "albedo", "ambient"):
            name = f"{medium.path}.usdfog:{attr}"
            if name in values and name not in excluded:
                out[name] = values[name]
    for i in space.fitted_lights:
        light = lights[i]
        if not {f"{light.path}.emission", f"{light.path}.emission:r/g", f"{light.path}.emission:b/g"} & excluded:
            out[f"{light.path}.inputs:intensity"] = light.intensity
            out[f"{light.path}.inputs:color"] = list(light.color)
    return out
