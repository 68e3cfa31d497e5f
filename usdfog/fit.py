"""Inverse transfer: fit fog and light parameters so the scene's pattern samples match the target's.

`fit(problem, options) -> FitResult`, shaped like scipy's OptimizeResult. A trial renders only the
pixels the pattern samples read (4 bilinear taps each); geometry, G-buffer and shadow maps are built
once, when the `Problem` is made.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from . import camera as cam
from .errors import SceneError
from .images import Target, display_decode, display_encode
from .objective import Objective
from .optimize import METHODS, Outcome
from .params import ParameterSpace
from .patterns import FitSettings, Pattern, bilinear, bilinear_taps, inside, sample_points
from .render import Renderer, RenderOptions
from .scene import Light, Medium, Scene

NOISE = 1.0 / 255.0          # the display-value noise the determinacy check assumes (8-bit quantisation)
UNDETERMINED = 0.05          # a parameter whose 1-sigma relative uncertainty exceeds this is undetermined


@dataclasses.dataclass(frozen=True)
class FitOptions:
    """method: optimiser name (optimize.METHODS). max_evals: evaluation budget for the whole fit.
    steps: ray-march samples per light per ray in trials. step: initial simplex size (internal units).
    xatol: simplex size at convergence (internal units, ~relative). determinacy: check which
    parameters the patterns determine at the solution, and hold the others."""

    method: str = "nelder-mead"
    max_evals: int = 3000
    steps: int = 400
    step: float = 0.5
    xatol: float = 1e-4
    determinacy: bool = True


@dataclasses.dataclass
class FitResult:
    x: dict[str, object]                 # written attribute -> value, determined parameters only
    parameters: dict[str, float]         # every internal parameter's physical value at the solution
    undetermined: dict[str, float]       # parameters the patterns do not pin down, and the value they keep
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

    def __init__(self, scene: Scene, settings: FitSettings, target: Target, steps: int = 400, view=None):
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
        target_samples = bilinear(target.display, self.target_points)
        clipped = bilinear(target.clipped[..., None].astype(np.float64), self.target_points)[:, 0] > 0
        self.objective = Objective(np.concatenate(fog), np.concatenate(weights), target_samples, clipped,
                                   settings.alpha, settings.beta)
        taps, self._weights = bilinear_taps(self.scene_points, self.size)
        self.pixels, self._inverse = np.unique(taps.reshape(-1, 2), axis=0, return_inverse=True)
        self._inverse = self._inverse.reshape(taps.shape[:2])
        self.renderer = Renderer(scene, *self.size, RenderOptions(steps=steps))
        self.view = view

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
        radiance = self.renderer.render_pixels(self.pixels, lights, medium)
        display = display_encode(radiance, **({"view": self.view} if self.view else {}))
        return np.einsum("nk,nkc->nc", self._weights, display[self._inverse])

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
    def f(z):
        medium, lights = space.scene_values(space.values(z))
        r = problem.objective.residuals(problem.samples(medium, lights))
        return float(r @ r) + space.penalty(z) ** 2
    return f


def _residuals(problem: Problem, space: ParameterSpace, z) -> np.ndarray:
    medium, lights = space.scene_values(space.values(z))
    return problem.objective.residuals(problem.samples(medium, lights))


def uncertainty(problem: Problem, space: ParameterSpace, z: np.ndarray, h: float = 1e-3) -> tuple[np.ndarray, int]:
    """1-sigma uncertainty of each varying internal coordinate under NOISE in the target samples
    (Gauss-Newton covariance from a central-difference Jacobian); for asinh and linear parameters
    away from 0 this is a relative error. Returns (sigmas, evaluations used)."""
    columns = []
    for k in range(len(z)):
        dz = np.zeros_like(z)
        dz[k] = h
        columns.append((_residuals(problem, space, z + dz) - _residuals(problem, space, z - dz)) / (2 * h))
    J = np.stack(columns, axis=1)
    # Residuals carry sqrt(weight / total weight); per-sample noise NOISE scales the same way.
    count = max(len(J), 1)
    eigval, eigvec = np.linalg.eigh(J.T @ J * count)
    inv = np.where(eigval > 1e-300, 1.0 / np.maximum(eigval, 1e-300), np.inf)
    variance = (eigvec ** 2) @ np.where(np.isfinite(inv), inv, 1e300)
    return NOISE * np.sqrt(variance), 2 * len(z)


def fit(problem: Problem, options: FitOptions = FitOptions(), callback=None) -> FitResult:
    """Fit the scene's fog and the chosen lights to the target (see FitOptions)."""
    started = time.perf_counter()
    if options.method not in METHODS:
        raise ValueError(f"unknown method {options.method!r} ({', '.join(METHODS)})")
    method = METHODS[options.method]
    space = ParameterSpace.build(problem.scene, problem.fit_lights, colors=problem.target_colors(),
                                 ambient_scale=_ambient_scale(problem))
    initial_space = ParameterSpace.build(problem.scene, problem.fit_lights)
    initial_values = {p.name: p.value for p in initial_space.parameters}
    f0 = _objective(problem, initial_space)(initial_space.initial())
    evaluations, history = 1, [(1, f0)]

    def run(space: ParameterSpace, z0, budget):
        nonlocal evaluations
        outcome: Outcome = method(_objective(problem, space), z0, step=options.step, max_evals=budget,
                                  xatol=options.xatol, callback=callback)
        history.extend((evaluations + n, f) for n, f in outcome.history)
        evaluations += outcome.nfev
        return outcome

    outcome = run(space, space.initial(), options.max_evals)
    space = space.with_values(space.values(outcome.z))
    undetermined: dict[str, float] = {}
    sigmas: dict[str, float] = {}
    while options.determinacy and outcome.status != 2 and space.varying:
        sigma, used = uncertainty(problem, space, space.initial())
        evaluations += used
        sigmas = {p.name: float(s) for p, s in zip(space.varying, sigma)}
        worst = int(np.argmax(sigma))
        if sigma[worst] <= UNDETERMINED:
            break
        # Hold the least determined parameter: at the stage's value when the look survives that,
        # else where the fit left it on its flat valley; refit the rest.
        name = space.varying[worst].name
        best = None
        for value in (initial_values.get(name), space.values(space.initial())[name]):
            held = space.hold({name}, {name: value})
            trial = run(held, held.initial(), max(options.max_evals - evaluations, 50))
            if best is None or trial.fun < best[1].fun:
                best = (held, trial)
            if trial.fun <= outcome.fun * 1.02 + 1e-12:
                break
        space, outcome = best[0].with_values(best[0].values(best[1].z)), best[1]
        undetermined[name] = space.values(space.initial())[name]
        sigmas.pop(name, None)
    values = space.values(space.initial())
    medium, lights = space.scene_values(values)
    written = _written(problem, space, values, medium, lights, set(undetermined))
    return FitResult(
        x=written, parameters=values, undetermined=undetermined, objective=outcome.fun,
        initial_objective=f0, evaluations=evaluations, status=outcome.status, message=outcome.message,
        history=_monotone(history), seconds=time.perf_counter() - started, medium=medium, lights=lights,
        uncertainty=sigmas)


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


def _written(problem, space, values, medium, lights, undetermined) -> dict[str, object]:
    """The attributes the override layer gets: determined fog values, and each fitted light's
    intensity and colour (unless its emission is undetermined)."""
    out: dict[str, object] = {}
    if medium is not None:
        for attr in ("extinction", "albedo", "ambient"):
            name = f"{medium.path}.usdfog:{attr}"
            if name in values and name not in undetermined:
                out[name] = values[name]
    for i in space.fitted_lights:
        light = lights[i]
        names = {f"{light.path}.emission", f"{light.path}.emission:r/g", f"{light.path}.emission:b/g"}
        if not names & undetermined:
            out[f"{light.path}.inputs:intensity"] = light.intensity
            out[f"{light.path}.inputs:color"] = list(light.color)
        elif f"{light.path}.emission" not in undetermined:
            out[f"{light.path}.inputs:intensity"] = light.intensity
    return out
