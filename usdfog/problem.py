"""The fit's problem: the scene, the target and the patterns' samples, with everything that does not
depend on the fitted values computed once, and the residuals of a trial.

A trial evaluates only the pixels the samples read (bilinear taps, through binomial filters for
JPEG and noisy targets, patterns.filter_orders); geometry, G-buffer, shadow maps and, for
decomposed trials, the march's parts are made when the `Problem` is.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy import ndimage

from . import camera as cam
from .errors import RenderError, SceneError
from .images import Target, display_decode, display_encode
from .objective import Objective
from .params import ParameterSpace, extinction_range, visible
from .patterns import FitSettings, Pattern, Sampler, filter_orders, inside, sample_points
from .render import Renderer, RenderOptions
from .scene import Light, Medium, Scene
from .trials import Trials, sigma_grid

STEP_TOLERANCE = {           # step counts are chosen so that doubling them moves the samples' display
    "ldr": 0.25 / 255,       # values (RMS) by less than a quarter of an 8-bit step for an 8-bit target,
    "hdr": 0.1 / 255,        # and by a tenth of one for a float target, which can tell finer ones
}
MAX_STEPS = 1024
PROBE_PIXELS = 256           # the step choice looks at this many of the samples' pixels, evenly spread
CLIP_MARGIN = 2              # pixels around a JPEG target's clipped pixels that count as clipped
NOISE_CLIP_SHARE = 0.5       # noise-filtered samples with this share of clipped pixels count as clipped

TRIALS = {
    "table": "decomposed once on the GPU, sigma_t tabulated: a trial is a spline lookup and a sum",
    "exact": "decomposed once on the GPU, the quadrature sums re-evaluated in float64 per trial",
    "pixels": "the GL ray caster marches only the pixels the samples read, every trial",
    "full": "the GL ray caster renders the whole frame every trial (the thesis' way)",
}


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
        jpeg = target.subsampling is not None
        # The filter both sides are sampled through: JPEG's, and/or one that averages the noise away.
        self.filter = filter_orders(target.noise, jpeg)
        order = min(self.filter)
        self.sample_noise = target.noise / np.sqrt(np.pi * order) if order else target.noise
        target_sampler = Sampler.build(self.target_points, target.size, self.filter)
        target_samples = target_sampler.sample(target.display)
        # A sample that reads a clipped pixel only says "at least this bright". JPEG rings around a
        # clipped core for a few pixels, so there the pixels near one count too. Noise clips pixels
        # just under the ceiling at random, which would make a wide noise filter's samples near every
        # glow one-sided: there a sample counts as clipped when half its filter weight is, and
        # otherwise compares as it is (the scene's display values clip at the same ceiling).
        mask = ndimage.binary_dilation(target.clipped, iterations=CLIP_MARGIN) if jpeg else target.clipped
        share = target_sampler.sample(np.repeat(mask[..., None], 3, -1).astype(np.float64))[:, 0]
        clipped = share >= NOISE_CLIP_SHARE if self.filter[0] and not jpeg else share > 0
        self.objective = Objective(np.concatenate(fog), np.concatenate(weights), target_samples, clipped,
                                   settings.alpha, settings.beta)
        self._sampler = Sampler.build(self.scene_points, self.size, self.filter)
        taps = self._sampler.taps
        self.pixels, self._inverse = np.unique(taps.reshape(-1, 2), axis=0, return_inverse=True)
        self._inverse = self._inverse.reshape(taps.shape[:2])
        self.view, self.trials = view, trials
        self.renderer = Renderer(scene, *self.size, RenderOptions(steps=steps or 400))
        # The step count: as asked, the thesis' 400 for full-frame trials, else the smallest that
        # meets the tolerance on these samples.
        self.step_error = None
        if steps is None and trials != "full":
            steps, self.step_error = self._choose_steps(tolerance or STEP_TOLERANCE["hdr" if target.hdr else "ldr"])
        self.steps = steps or 400
        self._trials = None
        if trials in ("table", "exact"):
            scale, upper = extinction_range(scene.medium) if scene.medium else (1.0, 1.0)
            grid = sigma_grid(upper, scale) if trials == "table" else None
            self._trials = Trials(self.renderer.decompose(self.pixels, steps=self.steps, sigma=grid), sigma_scale=scale)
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

    def _choose_steps(self, tolerance: float) -> tuple[int, float]:
        """Double the step count until N and 2N differ by less than `tolerance` (RMS over the samples'
        pixels, at most PROBE_PIXELS of them) in display values, with the fog made visible (its
        start may be clear air). Returns 2N and that difference. The RMS, not the maximum: a handful
        of pixels along shadow edges converge more slowly than the rest (shaders/raycast.glsl)."""
        medium = self.scene.medium
        if medium is None:
            return 1, 0.0
        probe = visible(medium)
        pixels = self.pixels[::-(-len(self.pixels) // PROBE_PIXELS)]

        def look(n):
            return display_encode(self.renderer.render_pixels(pixels, None, probe, n))

        n = 64
        previous = look(n)
        while True:
            current = look(2 * n)
            error = float(np.sqrt(np.mean((current - previous) ** 2)))
            if error < tolerance or 2 * n >= MAX_STEPS:
                return 2 * n, error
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


def residuals(problem: Problem, space: ParameterSpace, z) -> np.ndarray:
    """The objective's residuals for the internal vector z of `space`."""
    medium, lights = space.scene_values(space.values(z))
    return problem.objective.residuals(problem.samples(medium, lights))


def residual_function(problem: Problem, space: ParameterSpace):
    """The residual function the optimisers see: the objective's residuals and the bounds' penalty."""
    return lambda z: np.append(residuals(problem, space, z), space.penalty(z))


def ambient_scale(problem: Problem) -> float:
    """A radiance scale for L_m's asinh map: 1% of the target's mean linear brightness."""
    linear = display_decode(problem.objective.target)
    return max(float(linear.mean()) * 1e-2, 1e-6)
