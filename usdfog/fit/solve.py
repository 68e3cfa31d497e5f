"""Inverse transfer: fit fog and light parameters so the scene's pattern samples match the target's.

`fit(problem, evaluator, options) -> FitResult`, shaped like scipy's OptimizeResult:

1. Start: the variable-projection scan (scan.py) gives candidates that do not depend on the stage's
   values (`start="stage"` starts from the stage instead, as the thesis did).
2. Polish: the chosen optimiser on the thesis' objective from the best candidate, then from the next
   ones while the result is above the objective that the target's noise and the step error explain
   (Problem.threshold), keeping the best.
3. Determinacy at the solution (determinacy.py): every parameter, held ones included, is judged in its
   working units; the undetermined are held (at the stage's value when the samples cannot tell it
   from the fitted one, else where the fit left it), the rest refitted, and held ones that have become
   visible freed, until the held set settles.
4. Status from one table (STATUS): `converged` only at or below the threshold.

Every trial, the scan's candidates, Jacobians and refits included, counts against `max_evals`.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import scipy   # its submodules load on first use: commands that end early start without them
from threadpoolctl import threadpool_limits

from . import height
from .determinacy import jacobian, noise_uncertainty, to_hold
from .height import HeightChoice
from .evaluator import Evaluator
from .optimize import METHODS, Outcome, Stop
from .params import ParameterSpace, emission_names, medium_attributes, medium_names
from .problem import JPEG_MODELS, JPEG_RESIDUALS, NOISE, Problem
from .scan import scan
from ..errors import SceneError
from ..scene import AMBIENT, COLOR, FOG_SCATTERING, INTENSITY, Light, Medium, Override, overridden

STARTS = ("scan", "stage")
MAX_ROUNDS = 3               # determinacy rounds at the solution (hold, refit, re-test)
MAX_CENTRES = 4              # stencils of the indirect light a fit may move through
RESTART_MOVING = False       # whether the polish in a stencil that may yet move runs the optimiser's
                             # restarts too (benchmarks/multiple.py --parts time compares both)
WALK_XATOL = 10.0            # its xatol there (least-squares: steps of 1e-3, internal units): where it
                             # ends only places the next stencil, within 60% of a 0.25 half-width
MULTIPLE_DEPTH = 0.02        # optical depth across the image's fog below which auto does not trace multiple scattering

STATUS = {   # status -> message; formatted with the fit's numbers
    "converged": "{method} reached an objective of {final:.3g}, within the {threshold:.3g} that the "
                 "target's noise and the step error explain",
    "local-minimum": "{method} stopped at an objective of {final:.3g}, above the {threshold:.3g} that the "
                     "target's noise and the step error explain: a local minimum, or a look the model "
                     "cannot reproduce",
    "unexplained": "{method} reached an objective of {final:.3g}, within the {threshold:.3g} that the "
                   "target's noise and the step error explain, but its residuals are not that noise: "
                   "chi-square {misfit:.3g} per degree of freedom under the target's error model, above "
                   "the {misfit_limit:.3g} that noise reaches (structure the model does not reproduce)",
    "budget": "the evaluation budget ({max_evals}) is spent, at an objective of {final:.3g} "
              "(a fit is at most {threshold:.3g})",
    "stopped": "stopped by the callback at an objective of {final:.3g}",
}


@dataclasses.dataclass(frozen=True)
class FitOptions:
    """How the fit searches.

    | option      | default       | meaning |
    |-------------|---------------|---------|
    | method      | least-squares | optimiser (optimize.METHODS), chosen from the stability suite |
    | max_evals   | 6000          | hard cap on trials: scan candidates, optimiser steps, Jacobians and refits |
    | start       | scan          | "scan": variable projection (scan.py); "stage": the stage's values (the thesis) |
    | determinacy | True          | hold what the patterns leave undetermined (and name it) |
    | step        | 0.5           | Nelder-Mead's initial simplex and Powell's first steps (internal units); least squares ignores it |
    | xatol       | 1e-4          | step size at convergence (internal units, ~relative) |
    | fatol       | 1e-3 / 255^2  | objective changes that do not matter (Nelder-Mead): a thousandth of an 8-bit step squared |
    | jpeg_model  | blocks        | a JPEG target's error model (problem.JPEG_MODELS); "filter" is usdfog's before issue 19, for benchmarks/references.py |
    | jpeg_residual | filtered    | what a JPEG target's residuals compare (problem.JPEG_RESIDUALS): "ycbcr" the file's own planes, each residual over its block-model sigma (fit/ycbcr.py) |
    | scan        | True          | a warm start that does not converge goes on to the scan's starts; False: the warm polish is the fit (height.py's profile, which steps in H from the nearest H's values) |
    """

    method: str = "least-squares"
    max_evals: int = 6000
    start: str = "scan"
    determinacy: bool = True
    step: float = 0.5
    xatol: float = 1e-4
    fatol: float = 1e-3 * NOISE ** 2
    jpeg_model: str = JPEG_MODELS[0]
    jpeg_residual: str = JPEG_RESIDUALS[0]
    scan: bool = True

    def __post_init__(self):
        if self.method not in METHODS:
            raise ValueError(f"unknown method {self.method!r} ({', '.join(METHODS)})")
        if self.start not in STARTS:
            raise ValueError(f"unknown start {self.start!r} ({', '.join(STARTS)})")
        if self.max_evals < 1:
            raise ValueError("max_evals must be at least 1")
        if self.jpeg_model not in JPEG_MODELS:
            raise ValueError(f"unknown JPEG model {self.jpeg_model!r} ({', '.join(JPEG_MODELS)})")
        if self.jpeg_residual not in JPEG_RESIDUALS:
            raise ValueError(f"unknown JPEG residual {self.jpeg_residual!r} ({', '.join(JPEG_RESIDUALS)})")


@dataclasses.dataclass(frozen=True)
class Held:
    """A parameter the patterns leave undetermined."""

    value: float
    kept: str                        # "stage": at the stage's value; "fit": where the fit left it (written)
    trades: tuple[str, ...] = ()     # the parameters undetermined until it was held (one valley)

    @property
    def trade_note(self) -> str:
        return f" (it trades against {', '.join(self.trades)})" if self.trades else ""


@dataclasses.dataclass(frozen=True)
class Uncertainty:
    """A fitted parameter's 1-sigma in the parameter's units, and as a fraction of its value (a
    colour log-ratio's sigma is one already), and what it is (a key of UNCERTAINTY_BASES)."""

    sigma: float
    relative: float
    basis: str = "noise"


UNCERTAINTY_BASES = {   # Uncertainty.basis -> what the sigma says
    "noise": "what the target's noise (and the trials' step error) leaves",
    "noise-scaled": "the target's noise scaled by the residuals' excess over it (the Birge ratio, "
                    "the square root of chi-square per degree of freedom)",
    "noise-shared": "the target's noise (scaled as for noise-scaled) plus an error that every sample of a "
                    "pattern shares: a JPEG's share of its block error per pattern, and the variance that the "
                    "residuals' pattern means show beyond the noise (restricted maximum likelihood)",
    "misfit": "what the residuals say of a fit that does not reproduce the target: the larger of the noise's "
              "sigma scaled by the square root of the objective over its threshold, and the cluster-robust "
              "sandwich with each pattern a cluster (how far the patterns' samples pull the values apart)",
}


@dataclasses.dataclass(frozen=True)
class Conditional:
    """A determined parameter whose value holds only given held ones: what the samples fix is a
    combination with them (the product rho sigma_t in thin fog), so its value and sigma are those
    given the held values. `slope` is d value / d held along that combination (physical units)."""

    given: dict[str, float]
    slope: dict[str, float]

    def note(self, name: str) -> str:
        given = " and ".join(f"the held {n} = {v:g}" for n, v in self.given.items())
        slopes = ", ".join(f"{s:+.3g} per unit of {n}" for n, s in self.slope.items())
        return f"{name}: determined only given {given} (it moves by {slopes})"


@dataclasses.dataclass(frozen=True)
class Prior:
    """Temporal smoothness for a frame of a sequence: a penalty on the change from the previous
    frame's values, each in units of its 1-sigma there, weighted so that the previous frame counts as
    `weight` frames of this one's evidence (moving a parameter by one sigma raises the objective by
    about one residual's noise variance, `noise`; the penalty charges `weight` times that)."""

    values: dict[str, float]
    sigma: dict[str, float]
    weight: float
    noise: float

    def residuals(self, space: ParameterSpace, z: np.ndarray) -> np.ndarray:
        terms = self._terms(space)
        x = space.values(z)
        return np.array([c * (x[p.name] - self.values[p.name]) / self.sigma[p.name] for _, p, c in terms])

    def jacobian(self, space: ParameterSpace, z: np.ndarray) -> np.ndarray:
        terms = self._terms(space)
        J = np.zeros((len(terms), len(z)))
        for row, (k, p, c) in enumerate(terms):
            J[row, k] = c * p.derivative(z[k]) / self.sigma[p.name]
        return J

    def _terms(self, space: ParameterSpace):
        c = float(np.sqrt(self.weight * self.noise))
        return [(k, p, c) for k, p in enumerate(space.varying)
                if p.name in self.values and self.sigma.get(p.name, 0.0) > 0]


@dataclasses.dataclass(frozen=True)
class Scattering:
    """The transport a fit's values are for (scene.SCATTERING), why, and the indirect light's
    stencils the trials read (indirect/stencil.py; none where it was not traced)."""

    model: str
    reason: str
    stencils: tuple = ()

    def to_json(self) -> dict:
        out = {"model": self.model, "why": self.reason}
        if self.stencils:
            indirect = self.stencils[-1].indirect
            out.update(grid=indirect.grid.describe(), surfels=len(indirect.surfels),
                       stencils=[s.describe() for s in self.stencils],
                       solves=sum(s.solves for s in self.stencils))
        return out


@dataclasses.dataclass(frozen=True)
class FitResult:
    x: dict[str, object]             # "<prim>.<attribute>" -> value (JSON's), for what the patterns determine
    parameters: dict[str, float]     # every parameter's physical value at the solution
    held: dict[str, Held]
    written: tuple[Override, ...]    # what the override layer gets: x, plus held values kept where the
                                     # fit left them (the look needs them)
    objective: float
    initial_objective: float
    threshold: float
    evaluations: int
    status: str                      # a key of STATUS
    message: str
    history: tuple[tuple[int, float], ...]   # (evaluations, best objective so far) at improvements
    seconds: float
    medium: Medium | None
    lights: tuple[Light, ...]
    candidates: int                  # starts the scan found
    uncertainty: dict[str, "Uncertainty"]    # per determined parameter, from the target's noise
    residual_noise: float            # the residuals' mean noise variance there (a Prior's `noise`)
    scattering: "Scattering | None" = None   # the transport the values are for, and how it was fitted
    conditional: dict[str, "Conditional"] = dataclasses.field(default_factory=dict)
                                     # determined parameters whose values hold only given held ones
    misfit: tuple[float, float] = (0.0, float("inf"))   # the residuals' chi-square per degree of freedom
                                     # under the target's error model, and its limit (Problem.misfit)
    height: "HeightChoice | None" = None   # uniform or height fog, and why (fit/height.py)
    # The residuals' noise covariance (R, R) as the sigmas took it (a JPEG's planes scaled, the Birge
    # ratio), for height.select's score test; fit() drops it (R^2 floats a result need not carry).
    noise: "np.ndarray | None" = dataclasses.field(default=None, repr=False, compare=False)

    @property
    def converged(self) -> bool:
        return self.status == "converged"


class TrialCounter:
    """The fit's one evaluation counter: every trial goes through it, against the hard budget, with the
    best point seen (as physical values) and the history for the convergence plot."""

    def __init__(self, problem: Problem, evaluator: Evaluator, max_evals: int, callback, prior: Prior | None = None):
        self.problem, self.evaluator, self.max_evals, self.callback = problem, evaluator, max_evals, callback
        self.prior = prior
        self.count, self.best_f, self.best_values = 0, np.inf, None
        self.history: list[tuple[int, float]] = []

    @property
    def left(self) -> int:
        return self.max_evals - self.count

    def radiance(self, space: ParameterSpace, z, budget: bool = True) -> np.ndarray:
        """One trial's radiance at the problem's pixels, counted against the budget (with `budget`;
        without, counted only: for what is measured after the fit has settled)."""
        if budget and self.count >= self.max_evals:
            raise Stop("budget")
        radiance = self.evaluator.radiance(*space.scene_values(space.values(z)))
        self.count += 1
        return radiance

    def _tell(self):
        # Every trial, not only improvements: a log's progress line then counts what was done.
        if self.callback is not None and self.callback(self.count, self.best_f) is False:
            raise Stop("callback")

    def residual_function(self, space: ParameterSpace, prior: bool = True):
        """The optimiser's residuals: the objective's, then the prior's (with `prior` and a Prior)."""
        def residuals(z) -> np.ndarray:
            values = space.values(z)
            r = self.problem.residuals(self.radiance(space, z))
            f = float(r @ r)     # the best point and the history are the objective's alone, on one scale
            if f < self.best_f:
                self.best_f, self.best_values = f, values
                self.history.append((self.count, f))
            self._tell()
            if prior and self.prior is not None:
                r = np.concatenate([r, self.prior.residuals(space, z)])
            return r
        return residuals

    def jacobian_function(self, space: ParameterSpace, prior: bool = True):
        """d residuals / dz from the decomposition (trials.py) and the chain through the display, the
        sampler and the objective (problem.py), counted as one trial; None for trials the GL ray
        caster marches (pixels, full), which get finite differences."""
        if not self.evaluator.decomposed:
            return None

        def jacobian(z) -> np.ndarray:
            if self.count >= self.max_evals:
                raise Stop("budget")
            medium, lights = space.scene_values(space.values(z))
            radiance, d_radiance = self.evaluator.trials.radiance_and_jacobian(medium, lights, space.fitted_lights)
            self.count += 1
            self._tell()
            J = self.problem.residual_jacobian(radiance, d_radiance) @ space.quantity_jacobian(z)
            return J if not prior or self.prior is None else np.vstack([J, self.prior.jacobian(space, z)])
        return jacobian

    def objective(self, space: ParameterSpace) -> float:
        """The objective alone (no prior) at `space`'s values."""
        r = self.residual_function(space, prior=False)(space.initial())
        return float(r @ r)


def fit(problem: Problem, evaluator: Evaluator, options: FitOptions = FitOptions(), callback=None, *,
        warm: dict[str, float] | None = None, prior: Prior | None = None) -> FitResult:
    """Fit the scene's fog and the chosen lights to the target (module docstring). `callback(n, f)`
    sees every trial (n trials so far, f the best objective so far); returning False stops the fit. `warm`: values to polish from first (a
    sequence's previous frame); the scan runs only if that polish does not converge. `prior`: a
    temporal smoothness penalty; the status judges the objective without it."""
    # The fit's matrices are small (samples x 3 + 3L): BLAS threads only cost there, up to 200x
    # for an SVD when the cores are busy (measured on the 2-core machine).
    with threadpool_limits(limits=1, user_api="blas"):
        run = lambda p, e, o, w, columns=None: _Fit(p, e, o, callback, w, prior, columns).run()
        return dataclasses.replace(_fit(problem, evaluator, options, run, warm), noise=None)


def _fit(problem, evaluator, options, run, warm):
    """fit's choice of what is fitted: uniform fog, a density grid's, or the model chosen (height.select)."""
    medium = problem.scene.medium
    if medium is None or not evaluator.decomposed:
        return run(problem, evaluator, options, warm)
    if medium.height and problem.settings.scattering == "multiple":
        raise SceneError(f"{problem.settings.path}.usdfog:fit:scattering: multiple scattering is not fitted in "
                         f"height fog ({medium.path}.usdfog:height:falloff {medium.height_falloff:g}); use single")
    if medium.grid is not None:
        # A density grid's fog: its scale, albedo and ambient are fitted as uniform fog's values
        # (the trials' optical depths are the grid's); there is no model to choose.
        if problem.settings.scattering == "multiple":
            raise SceneError(f"{problem.settings.path}.usdfog:fit:scattering: multiple scattering is not fitted "
                             f"in a density grid's fog ({medium.path}.field:density {medium.grid.path}); use single")
        return run(problem, evaluator, options, warm)
    return height.select(problem, evaluator, options, run, warm=warm)


class _Fit:
    def __init__(self, problem, evaluator, options: FitOptions, callback, warm=None, prior=None, columns=None):
        self.problem, self.evaluator, self.options, self.warm = problem, evaluator, options, warm
        # `columns(medium, lights) -> {name: (d residuals / d log value, value)}`: parameters fitted
        # outside this fit (a height fog's H, by its profile: fit/height.py) whose uncertainty is the
        # joint one with the rest, so that each sigma carries theirs.
        self.columns = columns
        self.method = METHODS[options.method]
        self.trials = TrialCounter(problem, evaluator, options.max_evals, callback, prior)
        self.threshold = problem.threshold(evaluator.step_error)
        self.held: dict[str, Held] = {}
        self.candidates = 0
        self.limits: dict[str, tuple[float, float]] = {}     # the stencil's, once multiple scattering is fitted
        self.stencils: list = []
        self.scattering, self.scattering_reason = "single", ""

    def run(self) -> FitResult:
        started = time.perf_counter()
        problem, options = self.problem, self.options
        stage = problem.space()
        self.stage_values = stage.values()
        space, outcome, status, sigma, noise = stage, None, "stopped", {}, 0.0
        self.conditional, self.misfit, self.noise = {}, (0.0, float("inf")), None
        self.misfit_bound: dict[str, Uncertainty] = {}
        f0 = np.nan
        try:
            f0 = self.trials.objective(stage)
            space, outcome = self._start_and_polish(stage)
            self.scattering, trace = self._scattering(space)
            if self.scattering == "multiple":
                space, outcome = self._multiple(space, trace)
                stage = self.problem.space()
                self.stage_values = {**stage.values(), **{n: v for n, v in self.stage_values.items() if n in stage.names}}
            if options.determinacy:
                space, outcome, sigma, noise = self._settle(space, outcome)
            final = outcome.fun if self.trials.prior is None else self.trials.objective(space)
            status = ("local-minimum" if final > self.threshold else
                      "unexplained" if self.misfit[0] > self.misfit[1] else "converged")
            if status == "local-minimum":
                # Above what the noise explains, the noise's sigma says nothing of the error (700
                # times too small, issue 21): report what the residuals can do to each value.
                sigma = {n: max(u, self.misfit_bound.get(n, u), key=lambda v: v.sigma) for n, u in sigma.items()}
            values = space.values()
        except Stop as stop:
            status = "budget" if stop.reason == "budget" else "stopped"
            values, final = self.trials.best_values or self.stage_values, self.trials.best_f
        medium, lights = stage.scene_values(values)
        stage_kept = {n for n, h in self.held.items() if h.kept == "stage"}
        message = STATUS[status].format(method=options.method, final=final, threshold=self.threshold,
                                        max_evals=options.max_evals, misfit=self.misfit[0],
                                        misfit_limit=self.misfit[1])
        if self.conditional:     # what was fitted, said with the status
            message += "; " + "; ".join(c.note(n) for n, c in self.conditional.items())
        written = _attributes(stage, values, medium, lights, stage_kept)
        if medium is not None and medium.multiple:
            # What a renderer of multiple scattering needs: no ambient, and the transport said.
            written = overridden(written, Override(medium.path, AMBIENT, 0.0),
                                 Override(medium.path, FOG_SCATTERING, "multiple"))
        return FitResult(
            x=as_json(_attributes(stage, values, medium, lights, set(self.held))), parameters=values, held=dict(self.held),
            written=written, objective=float(final),
            initial_objective=float(f0), threshold=self.threshold, evaluations=self.trials.count, status=status,
            message=message, history=tuple(self.trials.history), seconds=time.perf_counter() - started,
            medium=medium, lights=lights, candidates=self.candidates, uncertainty=sigma, residual_noise=noise,
            scattering=Scattering(self.scattering, self.scattering_reason, tuple(self.stencils)),
            conditional=dict(self.conditional), misfit=self.misfit, noise=self.noise)

    def _scattering(self, space: ParameterSpace) -> tuple[str, bool]:
        """The transport the values are fitted for (usdfog:fit:scattering, or `--scattering`), whether
        the trials trace the multiply scattered light, and in `self.scattering_reason` what chose
        them: auto fits for multiple scattering, and traces it unless the fog the image shows is
        too thin to scatter light twice (MULTIPLE_DEPTH across), where single scattering with no
        ambient is what a path tracer renders."""
        choice = self.problem.settings.scattering
        medium = self.problem.scene.medium
        if medium is None:
            self.scattering_reason = "no fog"
            return "single", False
        if medium.height:
            self.scattering_reason = "height fog: the thesis' single scattering plus ambient L_m (multiple " \
                                     "scattering is traced in uniform fog only)"
            return "single", False
        if medium.grid is not None:
            self.scattering_reason = "a density grid's fog: the thesis' single scattering plus ambient L_m " \
                                     "(multiple scattering is traced in uniform fog only)"
            return "single", False
        if choice == "single":
            self.scattering_reason = "usdfog:fit:scattering single: the thesis' single scattering plus ambient L_m"
            return "single", False
        if choice == "multiple":
            self.scattering_reason = "usdfog:fit:scattering multiple: multiple scattering traced, as path tracers render it"
            return "multiple", True
        from ..indirect.grid import Grid
        sigma_t = space.values()[medium_names(medium)[0]]
        grid = Grid.for_scene(self.problem.scene, sigma_t=sigma_t or None)
        depth = sigma_t * float(np.linalg.norm(grid.edges @ np.asarray(grid.shape, float)))
        if depth < MULTIPLE_DEPTH:
            self.scattering_reason = (f"auto: the fog is {depth:.2g} optical depths across what the image shows, "
                                      "too thin to scatter light twice: single scattering with no ambient, as "
                                      "path tracers render it")
            return "multiple", False
        self.scattering_reason = (f"auto: the fog is {depth:.2g} optical depths across what the image shows; "
                                  "multiple scattering traced, as path tracers render it")
        return "multiple", True

    def _multiple(self, space: ParameterSpace, trace: bool) -> tuple[ParameterSpace, Outcome]:
        """From the fast fit's values (single scattering plus L_m), the values for a medium that
        traces multiple scattering, with no L_m. With `trace`, the trials add the indirect light's
        stencil (indirect/stencil.py) around the current extinction and albedo, the optimiser stays
        inside it, and the stencil moves to where the optimiser ended until it ends well inside
        (MAX_CENTRES stencils at most)."""
        values = space.values()
        self.problem = self.problem.with_scattering("multiple")
        self.trials.problem = self.problem
        ext, alb, _ = medium_names(self.problem.scene.medium)
        space = self._scaled(values).with_values(values)
        if not trace:
            return self._polish(space)
        for _ in range(MAX_CENTRES):
            stencil = self.evaluator.stencil(values[ext], values[alb])
            self.stencils.append(stencil)
            self.limits = {ext: stencil.bounds[:2], alb: stencil.bounds[2:]}
            # Where the stencil may yet move, one run of the optimiser (with the stencil's analytic
            # derivatives, no restarts from finite differences) to WALK_XATOL says where it goes; the
            # stencil that stays gets the full polish (the street: 243 trials to 103, the same values).
            if RESTART_MOVING:
                space, outcome = self._polish(space)
            else:
                space, outcome = self._polish(space, restarts=False, xatol=WALK_XATOL)
            values = space.values()
            if stencil.inside(values[ext], values[alb]):
                break
        return (space, outcome) if RESTART_MOVING else self._polish(space)

    def _polish(self, space: ParameterSpace, restarts: bool = True,
                xatol: float | None = None) -> tuple[ParameterSpace, Outcome]:
        """The optimiser from `space`'s values, within `self.limits` (the stencil's box, where one
        is set); the space moved to where it ended. Without `restarts`, the method's first run only
        (optimize.least_squares runs again from where it stopped while above its good_enough);
        `xatol` in place of the options' (a coarser end where only its place matters)."""
        o = self.options
        lo, hi = (b.copy() for b in space.bounds())
        for k, p in enumerate(space.varying):
            if p.name in self.limits:
                a, b = self.limits[p.name]
                lo[k], hi[k] = max(lo[k], p.to_internal(a)), min(hi[k], p.to_internal(b))
        bounds = (lo, hi)
        outcome = self.method(self.trials.residual_function(space), space.initial(), bounds,
                              max_evals=max(self.trials.left, 1), step=o.step, xatol=xatol or o.xatol, fatol=o.fatol,
                              good_enough=self.threshold if restarts else np.inf,
                              jacobian=self.trials.jacobian_function(space))
        if outcome.ended != "done":
            raise Stop(outcome.ended)
        return space.with_values(space.values(outcome.z)), outcome

    def _start_and_polish(self, stage: ParameterSpace) -> tuple[ParameterSpace, Outcome]:
        if self.options.start == "stage":
            return self._polish(stage)
        result = None
        if self.warm is not None:
            warm = self._polish(self._scaled(self.warm).with_values(self.warm))
            if self._fits(warm) or not self.options.scan:
                return warm
            # It competes with the scan's: a height fog profile's fit at H 700 from the uniform fit's
            # values (a JPEG's local minimum, 0.00063) lost to the scan's worse one (0.000649), and
            # every H looked worse than uniform fog (issue 24).
            result = warm
        candidates = scan(self.problem, self.evaluator.trials, stage)
        self.candidates = len(candidates)
        space = self._scaled(candidates[0].values)
        starts = sorted((space.with_values(c.values) for c in candidates), key=self.trials.objective)
        for start in starts:
            polished = self._polish(start)
            if result is None or polished[1].fun < result[1].fun:
                result = polished
            if self._fits(result):
                break
        return result

    def _scaled(self, values: dict[str, float]) -> ParameterSpace:
        """The stage's space with emission working scales from the brightness `values` show (1% of
        each light's mean emission there): the scan's best start, or the previous frame's fit."""
        stage = self.problem.space()
        scales = {}
        for i in stage.fitted_lights:
            path = stage.scene.lights[i].path
            if values.get(emission_names(path)[0], 0.0) > 0:
                scales[path] = 1e-2 * values[emission_names(path)[0]]
        return self.problem.space(emission_scales=scales)

    def _fits(self, polished: tuple[ParameterSpace, Outcome]) -> bool:
        """Whether the objective alone (without a prior) is within the threshold there."""
        space, outcome = polished
        return (outcome.fun if self.trials.prior is None else self.trials.objective(space)) <= self.threshold

    def _settle(self, space: ParameterSpace, outcome: Outcome):
        """Hold what the patterns leave undetermined at the solution, refit the rest, and free held
        parameters that have become determined, until the held set settles (module docstring, 3)."""
        for _ in range(MAX_ROUNDS):
            free = space.hold(set())
            # What the samples determine, without the prior (which would make everything look determined).
            analytic = self.trials.jacobian_function(free, prior=False)
            J = analytic(free.initial()) if analytic else jacobian(self.trials.residual_function(free, prior=False),
                                                                     free.initial(), free.bounds())
            hold = to_hold(free.names, J)
            if set(hold) == set(self.held):
                break
            new = {n: self.stage_values[n] for n in hold if n not in self.held}
            refit, trial = self._polish(space.hold(set(hold), new))
            kept = "stage"
            # The stage's values stay when the samples cannot tell them from the fitted ones: the fit
            # stays within what the target's noise explains (and no worse than it was).
            if trial.fun > max(self.threshold, outcome.fun):
                refit, trial = self._polish(space.hold(set(hold)))
                kept = "fit"
            space, outcome = refit, trial
            values = space.values()
            self.held = {n: self.held[n] if n in self.held else Held(values[n], kept, tuple(w))
                         for n, w in hold.items()}
        # What the target's noise leaves of each determined parameter, at the last Jacobian (the
        # solution's, unless the held set did not settle within MAX_ROUNDS: then the one before).
        z = dict(zip(free.names, free.initial()))
        varying = [p for p in free.varying if p.name not in hold]
        radiance = self.trials.radiance(free, free.initial(), budget=False)
        parts = self.problem.noise_components(radiance, self.evaluator.step_error)
        # The parameters fitted outside (self.columns) join the Jacobian: a sigma with one of them
        # fixed is the conditional one, too small by what it trades against them (a height fog's
        # sigma_t0 against H: 6.6 of its sigma off, issue 24).
        extra = self.columns(*free.scene_values(free.values())) if self.columns is not None else {}
        J_d = np.column_stack([J[:, [free.names.index(p.name) for p in varying]]]
                              + [np.asarray(c, np.float64)[:, None] for c, _ in extra.values()])
        n_d, dof_used = len(varying), len(varying) + len(extra)
        r = self.problem.residuals(radiance)
        # Residuals with more in them than the error model explains (a look the model misses, an
        # error the model leaves out): the status says so, and the sigmas grow to cover it (sigma_noise).
        taken = sigma_noise(self.problem, parts, radiance, r, J_d, dof_used)
        self.misfit, self.noise, basis = taken.misfit, taken.covariance, taken.basis
        sigma = noise_uncertainty(J_d, self.noise)
        physical = [float(s * p.derivative(z[p.name])) for p, s in zip(varying, sigma)]
        self.conditional = _conditional(free, z, varying, [p for p in free.varying if p.name in hold], J, sigma[:n_d])
        # What the residuals say, for a fit that does not reproduce the target (local-minimum, run):
        # the larger of the noise's sigma scaled by the objective's excess over what the noise
        # explains (a Birge ratio that needs no error model: any target's, HDR ones included), and
        # the cluster-robust sandwich with each pattern a cluster: a mark off by a pixel or a look
        # the model misses moves a pattern's samples together, which noise-like scaling averages
        # away; how far the patterns pull apart does not.
        final = float(r @ r)
        scaled = np.sqrt(max(final / self.threshold, 1.0)) * sigma if self.threshold > 0 else sigma
        clusters = self.problem.residual_patterns
        robust = np.maximum(scaled, _clustered(J_d, r, clusters)) if J_d.size else scaled
        self.misfit_bound = {p.name: Uncertainty(s, p.relative(s), "misfit") for p, s in
                             zip(varying, (float(b * p.derivative(z[p.name])) for p, b in zip(varying, robust)))}
        uncertainty = {p.name: Uncertainty(s, p.relative(s), basis) for p, s in zip(varying, physical)}
        for (name, (_, value)), s, b in zip(extra.items(), sigma[n_d:], robust[n_d:]):   # log units: relative
            uncertainty[name] = Uncertainty(float(s * value), float(s), basis)
            self.misfit_bound[name] = Uncertainty(float(b * value), float(b), "misfit")
        return space, outcome, uncertainty, float(np.mean(np.diag(taken.noise))) if taken.noise.size else 0.0


def _clustered(J: np.ndarray, r: np.ndarray, clusters: np.ndarray) -> np.ndarray:
    """The cluster-robust (Liang-Zeger) sandwich's 1-sigma: sqrt(diag(H^-1 M H^-1)), H = J^T J,
    M = G/(G-1) sum_k g_k g_k^T over the G clusters' gradients g_k = J_k^T r_k (which sum to 0 at a
    minimum: M measures how far the clusters disagree). G/(G-1): the few-clusters correction."""
    H_inv = np.linalg.pinv(J.T @ J)
    ids = np.unique(clusters)
    g = np.stack([J[clusters == k].T @ r[clusters == k] for k in ids])
    G = len(ids)
    meat = g.T @ g * (G / (G - 1) if G > 1 else 1.0)
    return np.sqrt(np.clip(np.diag(H_inv @ meat @ H_inv), 0.0, None))


def plane_scales(parts: list[np.ndarray], r: np.ndarray) -> np.ndarray:
    """The scales a_k >= 1 (never below the model) of the residuals' covariance C = C_0 + sum_k a_k C_k,
    each modelled part's estimated from the residuals r: one scoring step of restricted maximum
    likelihood from a = 1, r^T V C_k V r = sum_j a_j tr(V C_k V C_j) + tr(V C_k V C_0), V = C^-1 at a = 1
    (the fitted parameters' few degrees of freedom left out)."""
    base = sum(parts)
    scale = float(np.mean(np.diag(base))) or 1.0
    V = np.linalg.inv(base + 1e-9 * scale * np.eye(len(base)))
    Vr = V @ r
    VC = [V @ C for C in parts]
    k = len(parts) - 1
    F = np.array([[np.sum(VC[i + 1] * VC[j + 1].T) for j in range(k)] for i in range(k)])
    b = np.array([float(Vr @ parts[i + 1] @ Vr) - np.sum(VC[i + 1] * VC[0].T) for i in range(k)])
    a, *_ = np.linalg.lstsq(F, b, rcond=None)
    return np.maximum(a, 1.0)


@dataclasses.dataclass(frozen=True)
class SigmaNoise:
    """The residuals' noise as a fit's sigmas take it (sigma_noise)."""
    noise: np.ndarray                 # C (R, R): the error model, its parts scaled, the shared errors added
    excess: float                     # what C leaves: chi-square per degree of freedom, at least 1
    basis: str                        # Uncertainty.basis
    misfit: tuple[float, float]       # Problem.misfit against the error model as it is (the status's test)

    @property
    def covariance(self) -> np.ndarray:
        return self.excess * self.noise


def sigma_noise(problem, parts: list[np.ndarray], radiance: np.ndarray, r: np.ndarray, J: np.ndarray,
                dof_used: int) -> SigmaNoise:
    """The residuals' covariance as a fit's sigmas take it, excess * C, from the error model's parts
    (Problem.noise_components) at a fit whose radiance, residuals r and Jacobian J (the determined
    parameters' columns) these are. A JPEG's planes each scaled by the excess its own part shows
    (plane_scales). An error that every sample of a pattern shares, which per-sample scaling averages
    away (a glow's mean off by 4.7-8.1 of the sigma the model gives it,
    benchmarks/results/jpeg_error_parts.md: a colour ratio at 3.3 sigma), only where there is an
    error model (not a clean render's): a JPEG's share of its planes' error per pattern
    (Problem.jpeg_shared, scaled as its plane), which the residuals cannot show where the pattern's
    own lamp absorbs it, and a shared error of the variance the residuals' pattern means show
    (shared_variance). The misfit is the error model's as it is, before any scaling."""
    misfit = problem.misfit(r, sum(parts), dof_used)
    scales = plane_scales(parts, r) if len(parts) > 1 else np.ones(0)
    noise = parts[0] + sum(a * C for a, C in zip(scales, parts[1:]))
    excess = max(problem.misfit(r, noise, dof_used)[0], 1.0)
    basis = "noise-scaled" if excess > 1.0 else "noise"
    if np.isfinite(misfit[1]) and J.size:
        jpeg = problem.jpeg_shared(radiance)
        noise = noise + sum(a * C for a, C in zip(scales, jpeg))
        U = problem.pattern_noise(radiance)
        shared = shared_variance(noise, U, J, r)
        noise = noise + shared * (U @ U.T)
        if jpeg or shared > 0:
            excess = max(problem.misfit(r, noise, dof_used)[0], 1.0)
            basis = "noise-shared"
    return SigmaNoise(noise, excess, basis, misfit)


def shared_variance(C0: np.ndarray, U: np.ndarray, J: np.ndarray, r: np.ndarray) -> float:
    """The variance t >= 0 of a low-rank component U U^T of the residuals' covariance C = C0 + t U U^T,
    by restricted maximum likelihood: the likelihood of the residuals' part that the fitted
    parameters (Jacobian J) cannot absorb. Whitened by C0 (L L^T) and with J's columns projected
    out, the residuals' components u_i along the singular vectors of the projected L^-1 U (singular
    values s_i) have variances 1 + t s_i^2 and the rest 1: t is where sum_i s_i^2 (u_i^2 / (1 + t s_i^2)
    - 1) / (1 + t s_i^2) = 0, or 0 where that is below 0 at t = 0. A shared error that the
    parameters absorb whole (a glow's mean, which its lamp's emission takes) shows nothing; what the
    other patterns' means show is the estimate. Over the residuals the error reaches (C0's diagonal
    above 0), as Problem.misfit."""
    seen = np.diag(C0) > 0
    C0, U, J, r = C0[np.ix_(seen, seen)], U[seen], J[seen], r[seen]
    ridge = 1e-9 * float(np.mean(np.diag(C0)))
    L = scipy.linalg.cholesky(C0 + ridge * np.eye(len(C0)), lower=True)
    W, Jw, rw = (scipy.linalg.solve_triangular(L, a, lower=True) for a in (U, J, r))
    Q, sj, _ = np.linalg.svd(Jw, full_matrices=False)
    Q = Q[:, sj > 1e-10 * sj.max(initial=0.0)]
    y, B = rw - Q @ (Q.T @ rw), W - Q @ (Q.T @ W)
    V, s, _ = np.linalg.svd(B, full_matrices=False)
    s2 = s ** 2
    keep = s2 > 1e-12 * s2.max(initial=0.0)
    s2, u2 = s2[keep], (V[:, keep].T @ y) ** 2

    def score(t: float) -> float:
        d = 1.0 + t * s2
        return float(np.sum(s2 * (u2 / d - 1.0) / d))

    if not s2.size or score(0.0) <= 0:
        return 0.0
    hi = 1.0 / s2.max()
    while score(hi) > 0:
        hi *= 4.0
    return float(scipy.optimize.brentq(score, 0.0, hi, xtol=1e-6 * hi))


HELD_RANGE = 10.0            # how far (working units, within its bounds) a held parameter may be off: a
                             # held value is one the samples do not fix, so anywhere in its range (albedo's
                             # is 2 units; L_m's 9.9 from 0: a factor e per unit above its scale)


def _conditional(free: ParameterSpace, z: dict, varying, held, J: np.ndarray, sigma: np.ndarray) -> dict:
    """The determined parameters whose value depends on a held one: at the solution, moving held h
    by dz_h moves the least-squares solution of the rest by S dz_h, S = -J_d^+ J_h (working units).
    A value that moves by more than three of its sigmas when h moves across its range (HELD_RANGE
    at most) is only determined given h: its sigma holds only there (Conditional), and so is every other
    number of a light whose colour ratio or scale is held."""
    if not held or not varying:
        return {}
    names = free.names
    J_d = J[:, [names.index(p.name) for p in varying]]
    J_h = J[:, [names.index(p.name) for p in held]]
    S = -np.linalg.pinv(J_d) @ J_h
    lo, hi = free.bounds()
    span = [min(HELD_RANGE, float(hi[names.index(p.name)] - lo[names.index(p.name)])) for p in held]
    values = free.values()
    out = {}
    # A light's emission is one colour: with one of its numbers held, the others are given it,
    # however weakly they move at the solution (a mean fitted to a glow's brightness for the held
    # colour is that colour's mean; measured 76% off at 11 sigma where the linear test missed it).
    light = lambda name: name.rsplit(".emission", 1)[0] if ".emission" in name else None
    for i, p in enumerate(varying):
        on = [k for k, h in enumerate(held)
              if abs(S[i, k]) * span[k] > 3.0 * sigma[i]
              or (light(p.name) is not None and light(p.name) == light(h.name))]
        if on:
            dx = p.derivative(z[p.name])
            out[p.name] = Conditional(
                given={held[k].name: values[held[k].name] for k in on},
                slope={held[k].name: float(S[i, k] * dx / (held[k].derivative(z[held[k].name]) or np.inf))
                       for k in on})
    return out


def _attributes(space, values, medium, lights, excluded) -> tuple[Override, ...]:
    """The overrides for the fitted values, leaving out what depends on an `excluded` parameter:
    fog attributes one to one, and a light's intensity and colour together (its colour is normalised
    to a largest channel of 1, so both depend on all three of its emission parameters)."""
    out: list[Override] = []
    if medium is not None:
        for attribute in medium_attributes(medium):
            name = attribute.parameter(medium.path)
            if name in values and name not in excluded:
                out.append(Override(medium.path, attribute, values[name]))
    for i in space.fitted_lights:
        light = lights[i]
        if not set(emission_names(light.path)) & excluded:
            out += [Override(light.path, INTENSITY, light.intensity), Override(light.path, COLOR, tuple(light.color))]
    return tuple(out)


def as_json(overrides: tuple[Override, ...]) -> dict[str, object]:
    """"<prim>.<attribute>" -> value, as a result's JSON reports overrides."""
    return {o.path: o.plain() for o in overrides}
