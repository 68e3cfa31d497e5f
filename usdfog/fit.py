"""Inverse transfer: fit fog and light parameters so the scene's pattern samples match the target's.

`fit(problem, options) -> FitResult`, shaped like scipy's OptimizeResult. A trial renders only the
pixels the pattern samples read (bilinear taps, through a small filter for 8-bit targets); geometry, G-buffer and shadow maps are built
once, when the `Problem` is made.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np
from scipy import ndimage
from threadpoolctl import threadpool_limits

from . import camera as cam
from .errors import RenderError, SceneError
from .images import Target, display_decode, display_encode
from .objective import Objective
from .optimize import METHODS, STATUS, Outcome
from .params import ParameterSpace, extinction_range
from .patterns import FitSettings, Pattern, Sampler, inside, sample_points
from .render import Renderer, RenderOptions
from .scene import Light, Medium, Scene
from .trials import Trials

NOISE = 1.0 / 255.0          # the display-value noise the determinacy check assumes (8-bit quantisation)
UNDETERMINED = 0.05          # a parameter whose 1-sigma relative uncertainty exceeds this is undetermined
STEP_TOLERANCE = {           # step counts are chosen so that doubling them moves the samples' display
    "ldr": 0.25 / 255,       # values (RMS) by less than a quarter of an 8-bit step for an 8-bit target,
    "hdr": 0.1 / 255,        # and by a tenth of one for a float target, which can tell finer ones
}
MAX_STEPS = 1024
CLIP_MARGIN = 2              # pixels around an 8-bit target's clipped pixels that count as clipped
UNSEEN = 1e3                 # at the start, one this many times less determined than the best one is
                             # one the patterns cannot see at all (a bad start makes every one look weak)


TRIALS = {
    "table": "decomposed once on the GPU, sigma_t tabulated: a trial is a spline lookup and a sum",
    "exact": "decomposed once on the GPU, the quadrature sums re-evaluated in float64 per trial",
    "pixels": "the GL ray caster marches only the pixels the samples read, every trial",
    "full": "the GL ray caster renders the whole frame every trial (the thesis' way)",
}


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
    undetermined: dict[str, dict]        # internal parameter -> {"value", "kept": "stage" | "fit"}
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


class Problem:
    """The scene, the target and the patterns, with everything that does not depend on the fitted
    values computed once."""

    def __init__(self, scene: Scene, settings: FitSettings, target: Target, steps: int | None = None,
                 trials: str = "table", view=None, tolerance: float | None = None):
        if trials not in TRIALS:
            raise ValueError(f"unknown trial mode {trials!r} ({', '.join(TRIALS)})")
        if not settings.patterns:
            raise SceneError(f"{settings.path}: no control patterns (add some with `usdfog pattern add`)")
        self.scene, self.settings, self.target = scene, settings, target
        self.size = settings.scene_resolution or cam.default_resolution(scene.camera)
        light_paths = {l.path: i for i, l in enumerate(scene.lights)}
        for path in settings.lights:
            if path not in light_paths:
                raise SceneError(f"{settings.path}.usdfog:fit:lights: {path} is not a light usdfog renders")
        self.fit_lights = settings.lights or tuple(light_paths)
        self.patterns = tuple(self._resolve(p, light_paths) for p in settings.patterns)
        scene_pts, target_pts, fog, weights, owner = [], [], [], [], []
        for k, pattern in enumerate(self.patterns):
            s, t = sample_points(pattern)
            keep = inside(s, self.size) & inside(t, target.size)
            if not keep.any():
                raise SceneError(f"{pattern.path}: none of its samples lies inside both images")
            scene_pts.append(s[keep])
            target_pts.append(t[keep])
            fog.append(np.full(keep.sum(), pattern.kind == "fog"))
            weights.append(np.full(keep.sum(), pattern.weight))
            owner.append(np.full(keep.sum(), k))
        self.scene_points = np.concatenate(scene_pts)
        self.target_points = np.concatenate(target_pts)
        self.owner = np.concatenate(owner)
        filtered = target.subsampling is not None
        target_sampler = Sampler.build(self.target_points, target.size, filtered)
        target_samples = target_sampler.sample(target.display)
        # JPEG rings around a clipped core for a few pixels: samples that near a clipped pixel only
        # say "bright", like the clipped ones.
        mask = ndimage.binary_dilation(target.clipped, iterations=CLIP_MARGIN) if filtered else target.clipped
        clipped = target_sampler.sample(np.repeat(mask[..., None], 3, -1).astype(np.float64))[:, 0] > 0
        self.objective = Objective(np.concatenate(fog), np.concatenate(weights), target_samples, clipped,
                                   settings.alpha, settings.beta)
        self._sampler = Sampler.build(self.scene_points, self.size, filtered)
        taps = self._sampler.taps
        self.pixels, self._inverse = np.unique(taps.reshape(-1, 2), axis=0, return_inverse=True)
        self._inverse = self._inverse.reshape(taps.shape[:2])
        self.view, self.trials = view, trials
        self.renderer = Renderer(scene, *self.size, RenderOptions(steps=steps or 400))
        # The step count: as asked, the thesis' 400 for full-frame trials, else the smallest that
        # meets the tolerance on these samples.
        self.step_error = None
        self._trials = None
        parts = None
        if steps is None and trials != "full":
            tolerance = tolerance or STEP_TOLERANCE["hdr" if target.hdr else "ldr"]
            steps, self.step_error, parts = self._choose_steps(tolerance, decomposed=trials in ("table", "exact"))
        self.steps = steps or 400
        if trials in ("table", "exact"):
            scale, upper = extinction_range(scene.medium) if scene.medium else (1.0, 1.0)
            parts = parts or self.renderer.decompose(self.pixels, steps=self.steps)
            self._trials = Trials(parts, trials, sigma_upper=upper, sigma_scale=scale)
        self.lights_used = (tuple(scene.lights[i].path for i in self._trials.active) if self._trials
                            else tuple(l.path for l in scene.lights))

    def _resolve(self, pattern: Pattern, light_paths) -> Pattern:
        w, h = self.size
        tw, th = self.target.size
        if pattern.kind == "ray":
            if pattern.light not in light_paths:
                raise SceneError(f"{pattern.path}.usdfog:pattern:light: {pattern.light} is not a light usdfog renders")
            light = self.scene.lights[light_paths[pattern.light]]
            if light.kind != "sphere":
                raise SceneError(f"{pattern.path}: a ray pattern needs a light with a position, "
                                 f"{light.path} is a distant light")
            start, in_front = cam.project(self.scene.camera, w, h, light.position[None])
            if not in_front[0]:
                raise SceneError(f"{pattern.path}: light {light.path} is behind the camera")
            pattern = dataclasses.replace(pattern, scene_start=tuple(float(c) for c in start[0]))
        marks = [("scene", pattern.scene_end, (w, h)), ("target", pattern.target_start, (tw, th)),
                 ("target", pattern.target_end, (tw, th))]
        if pattern.kind != "ray":
            marks.append(("scene", pattern.scene_start, (w, h)))
        for side, point, (iw, ih) in marks:
            if not (0 <= point[0] <= iw and 0 <= point[1] <= ih):
                raise SceneError(f"{pattern.path}: {side} point {point} lies outside the {side} image ({iw}x{ih})")
        return pattern

    def samples(self, medium: Medium | None, lights: tuple[Light, ...]) -> np.ndarray:
        """Display-referred scene colours at the pattern samples, for these values."""
        if self._trials is not None:
            radiance = self._trials.radiance(medium, lights)
        elif self.trials == "pixels":
            radiance = self.renderer.render_pixels(self.pixels, lights, medium, self.steps)
        else:
            radiance = self.renderer.render(lights, medium)[self.pixels[:, 1], self.pixels[:, 0]]
        # Non-finite, or beyond float32, which the GL renderer and the image files use.
        if not np.isfinite(radiance).all() or np.abs(radiance).max(initial=0.0) > np.finfo(np.float32).max:
            raise RenderError(f"{self.scene.source}: a trial render produced non-finite values "
                              "(an emission beyond float range?)")
        display = display_encode(radiance, **({"view": self.view} if self.view else {}))
        return self._sampler.apply(display[self._inverse])

    def _choose_steps(self, tolerance: float, decomposed: bool):
        """Double the step count until N and 2N differ by less than `tolerance` (RMS over the samples'
        pixels) in display values, with the fog made visible (its start may be clear air). Returns
        2N, that difference, and (when `decomposed`) the parts at 2N, which the trials then use:
        the comparison runs on decompositions, so the last one is the one kept. The RMS, not the
        maximum: along a shadow edge the midpoint rule converges only as 1/N, in a handful of pixels."""
        medium = self.scene.medium
        if medium is None:
            return 1, 0.0, None
        scale, _ = extinction_range(medium)
        probe = medium.with_values(max(medium.extinction, 10 * scale), max(medium.albedo, 0.5), medium.ambient)
        lights = self.scene.lights

        def look(n):
            if decomposed:
                parts = self.renderer.decompose(self.pixels, steps=n)
                return display_encode(Trials(parts, "exact").radiance(probe, lights)), parts
            return display_encode(self.renderer.render_pixels(self.pixels, None, probe, n)), None

        n = 64
        previous, _ = look(n)
        while True:
            current, parts = look(2 * n)
            error = float(np.sqrt(np.mean((current - previous) ** 2)))
            if error < tolerance or 2 * n >= MAX_STEPS:
                return 2 * n, error, parts
            previous, n = current, 2 * n

    def target_colors(self) -> dict[str, np.ndarray]:
        """Linear colour of the target's glow and ray samples per light, to start each light's
        colour from (thesis 4.3.2). A glow belongs to the light projected nearest its scene centre."""
        w, h = self.size
        positions = {l.path: cam.project(self.scene.camera, w, h, l.position[None])[0][0]
                     for l in self.scene.lights if l.kind == "sphere" and l.path in self.fit_lights}
        colors: dict[str, list] = {}
        linear = display_decode(self.objective.target)
        for k, pattern in enumerate(self.patterns):
            owner = pattern.light if pattern.kind == "ray" else None
            if pattern.kind == "glow" and positions:
                owner = min(positions, key=lambda p: np.linalg.norm(positions[p] - pattern.scene_start))
            if owner in positions:
                mask = (self.owner == k) & ~self.objective.clipped
                if mask.any():
                    colors.setdefault(owner, []).append(linear[mask].mean(axis=0))
        return {p: np.mean(c, axis=0) for p, c in colors.items() if np.mean(c, axis=0).max() > 0}

    def close(self):
        self.renderer.release()


def _objective(problem: Problem, space: ParameterSpace):
    """The residual function the optimisers see: the objective's residuals and the bounds' penalty."""
    def r(z):
        medium, lights = space.scene_values(space.values(z))
        return np.append(problem.objective.residuals(problem.samples(medium, lights)), space.penalty(z))
    return r


def _residuals(problem: Problem, space: ParameterSpace, z) -> np.ndarray:
    medium, lights = space.scene_values(space.values(z))
    return problem.objective.residuals(problem.samples(medium, lights))


def jacobian(problem: Problem, space: ParameterSpace, z: np.ndarray, h: float = 1e-3) -> np.ndarray:
    """Central-difference Jacobian of the residuals in internal coordinates (2n evaluations)."""
    columns = []
    for k in range(len(z)):
        dz = np.zeros_like(z)
        dz[k] = h
        columns.append((_residuals(problem, space, z + dz) - _residuals(problem, space, z - dz)) / (2 * h))
    return np.stack(columns, axis=1) if columns else np.zeros((0, 0))


def determinacy(J: np.ndarray) -> tuple[np.ndarray, list[np.ndarray]]:
    """Per-parameter 1-sigma uncertainty under NOISE in the target samples, and the weak directions.

    Gauss-Newton covariance NOISE^2 (J^T J / w)^-1, with w the residuals' mean weight (each residual
    carries sqrt(weight / total weight)); in internal units, which for asinh and linear parameters
    away from 0 are relative. A parameter is undetermined when its sigma exceeds UNDETERMINED; the
    weak directions (sigma above UNDETERMINED too) say which combinations are, weakest first.
    """
    if J.size == 0:
        return np.zeros(0), []
    eigval, eigvec = np.linalg.eigh(J.T @ J * len(J))
    sigma_dir = NOISE / np.sqrt(np.maximum(eigval, 1e-300))
    sigma = np.sqrt((eigvec ** 2) @ (sigma_dir ** 2))
    weak = [eigvec[:, j] for j in np.argsort(-sigma_dir) if sigma_dir[j] > UNDETERMINED]
    return sigma, weak


def _to_hold(names: list[str], J: np.ndarray, relative: bool = False) -> list[str]:
    """The parameters to hold so that the rest are determined: greedy backward elimination, each
    round holding the one with the largest uncertainty given those already held (deleting its
    Jacobian column conditions on it), until every sigma is below UNDETERMINED, or with `relative`,
    below UNSEEN times the smallest."""
    keep = list(range(len(names)))
    hold: list[str] = []
    while keep:
        sigma, _ = determinacy(J[:, keep])
        worst = int(np.argmax(sigma))
        if sigma[worst] <= (UNSEEN * sigma.min() if relative else UNDETERMINED):
            break
        hold.append(names[keep.pop(worst)])
    return hold


def _visible_fog(space: ParameterSpace) -> ParameterSpace:
    """The start with fog thick enough to see (optical depth >= 1 across the box) and albedo >= 0.5."""
    medium = space.scene.medium
    if medium is None:
        return space
    values = space.values(space.initial())
    ext, alb = f"{medium.path}.usdfog:extinction", f"{medium.path}.usdfog:albedo"
    scale = next(p.scale for p in space.parameters if p.name == ext)
    return space.with_values({ext: max(values[ext], 10.0 * scale), alb: max(values[alb], 0.5)})


def fit(problem: Problem, options: FitOptions = FitOptions(), callback=None) -> FitResult:
    """Fit the scene's fog and the chosen lights to the target (see FitOptions and _fit)."""
    # The fit's matrices are small (samples x 3 + 3L): BLAS threads only cost there, up to 200x
    # for an SVD when the cores are busy (measured on the 2-core machine).
    with threadpool_limits(limits=1, user_api="blas"):
        return _fit(problem, options, callback)


def _fit(problem: Problem, options: FitOptions, callback) -> FitResult:
    """Fit the scene's fog and the chosen lights to the target (see FitOptions).

    After the optimiser stops, the Jacobian at the solution shows which parameter combinations the
    patterns leave undetermined. For each weak direction one parameter is held (the one that moves
    most along it): at the stage's value when the rest can still reproduce the fit, else where the
    fit left it; the rest are refitted and checked again.
    """
    started = time.perf_counter()
    if options.method not in METHODS:
        raise ValueError(f"unknown method {options.method!r} ({', '.join(METHODS)})")
    method = METHODS[options.method]
    space = ParameterSpace.build(problem.scene, problem.fit_lights, colors=problem.target_colors(),
                                 ambient_scale=_ambient_scale(problem))
    initial_space = ParameterSpace.build(problem.scene, problem.fit_lights)
    initial_values = {p.name: p.value for p in initial_space.parameters}
    r0 = _objective(problem, initial_space)(initial_space.initial())
    f0 = float(r0 @ r0)
    evaluations, history = 1, [(1, f0)]

    def run(space: ParameterSpace, budget):
        nonlocal evaluations
        outcome: Outcome = method(_objective(problem, space), space.initial(), step=options.step,
                                  max_evals=max(budget, 1), xatol=options.xatol, fatol=options.fatol,
                                  callback=callback)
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
        hold = _to_hold([p.name for p in probe.varying], J, relative=True)
        if hold:
            space = space.hold(set(hold), {n: initial_values[n] for n in hold if n in initial_values})
            undetermined.update({n: {"value": space.values(space.initial())[n], "kept": "stage"} for n in hold})
    # Keep a third of the budget for the check at the solution and the refits it may ask for.
    space, outcome = run(space, (2 * options.max_evals) // 3 - evaluations)
    sigma = np.zeros(0)
    for _ in range(len(space.parameters)):
        if not options.determinacy or outcome.status == 2 or not space.varying:
            break
        if outcome.jacobian is not None and outcome.jacobian.shape[1] == len(space.varying):
            J = outcome.jacobian[:-1]                     # least squares brings its own (less the penalty row)
        else:
            J = jacobian(problem, space, space.initial())
            evaluations += 2 * J.shape[1]
        sigma, _ = determinacy(J)
        hold = _to_hold([p.name for p in space.varying], J)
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
        undetermined.update({n: {"value": values_now[n], "kept": kept} for n in hold})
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


def _ambient_scale(problem: Problem) -> float:
    """A radiance scale for L_m's asinh map: 1% of the target's mean linear brightness."""
    linear = display_decode(problem.objective.target)
    return max(float(linear.mean()) * 1e-2, 1e-6)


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
