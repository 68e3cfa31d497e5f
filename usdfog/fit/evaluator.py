"""The trial evaluator: owns the GL ray caster for a `Problem`, picks the step count, and renders
trials at the problem's pixels.

The step count is settled first (as asked, or from the tolerance), and then every render this
evaluator makes for the fit uses it: the decomposition, pixel and full-frame trials. Pictures (the
report's panels) are rendered by the frame quadrature to a tolerance instead (`render_frame`).
"""

from __future__ import annotations

import dataclasses
import pickle

import numpy as np

from ..images import display_encode
from ..render import DEFAULT_TOLERANCE, Releasing, Renderer, RenderOptions
from ..scene import Light, Medium, Scene
from .params import extinction_range, visible
from .problem import Problem
from .trials import Trials, sigma_grid

MODES = {
    "table": "decomposed once on the GPU, sigma_t tabulated: a trial is a spline lookup and a sum",
    "exact": "decomposed once on the GPU, the quadrature sums re-evaluated in float64 per trial",
    "pixels": "the GL ray caster marches only the pixels the samples read, every trial",
    "full": "the GL ray caster renders the whole frame every trial (the thesis' way)",
}
STEP_TOLERANCE = {           # step counts are chosen so that doubling them moves the samples' display
    "ldr": 0.25 / 255,       # values (RMS) by less than a quarter of an 8-bit step for an 8-bit target,
    "hdr": 0.1 / 255,        # and by a tenth of one for a float target, which can tell finer ones
}
MIN_STEPS, MAX_STEPS = 128, 1024
KEPT_FALLOFFS = 2            # decompositions for other height falloffs kept (Evaluator.use_falloff)
PROBE_PIXELS = 256           # the step choice looks at this many of the samples' pixels, evenly spread


@dataclasses.dataclass(frozen=True)
class TrialOptions:
    """How trials are rendered.

    | option    | default | meaning |
    |-----------|---------|---------|
    | mode      | table   | one of MODES |
    | steps     | None    | ray-march steps per light per ray; None: the fewest from MIN_STEPS up that meet `tolerance` (the renderer's default, the thesis' 400, for `full`) |
    | tolerance | None    | display-value RMS change on doubling the steps that is small enough; None: STEP_TOLERANCE by target depth |
    """

    mode: str = "table"
    steps: int | None = None
    tolerance: float | None = None

    def __post_init__(self):
        if self.mode not in MODES:
            raise ValueError(f"unknown trial mode {self.mode!r} ({', '.join(MODES)})")
        if self.steps is not None and self.steps < 1:
            raise ValueError("steps must be at least 1")


def static_key(scene: Scene) -> bytes:
    """What the decomposition depends on: the scene with the fitted values (fog coefficients, light
    emission) set aside, as bytes to compare."""
    medium = scene.medium.with_values(0.0, 0.0, 0.0) if scene.medium else None
    lights = tuple(dataclasses.replace(l, intensity=0.0, exposure=0.0, color=(0.0, 0.0, 0.0),
                                       temperature_rgb=(0.0, 0.0, 0.0)) for l in scene.lights)
    return pickle.dumps(dataclasses.replace(scene, medium=medium, lights=lights, source="", time=None))


class Evaluator(Releasing):
    """Renders trials of a problem's scene at its pixels."""

    def __init__(self, problem: Problem, options: TrialOptions = TrialOptions()):
        self.problem, self.options = problem, options
        self.reused = False          # serving a later frame with what an earlier one built (rebind)
        self._receivers = None       # (indirect model, its receivers at the problem's pixels)
        self._kept: dict[float, Trials] = {}     # height falloff -> its decomposition (use_falloff)
        scene = problem.scene
        self.renderer = Renderer(scene, *problem.size)
        try:
            if options.steps is not None or options.mode == "full":
                self.steps = options.steps or RenderOptions().steps
                self.step_error = self._step_error(self.steps)
            else:
                tolerance = options.tolerance or STEP_TOLERANCE["hdr" if problem.target.hdr else "ldr"]
                self.steps, self.step_error = self._choose_steps(tolerance)
            # The decomposition: the trials themselves, and the variable-projection start's model.
            self.trials = self._decompose(scene.medium)
        except BaseException:
            self.renderer.release()
            raise

    def _decompose(self, medium: Medium | None) -> Trials:
        scale, upper = extinction_range(medium) if medium else (1.0, 1.0)
        grid = sigma_grid(upper, scale) if self.options.mode != "exact" else None
        return Trials(self.renderer.decompose(self.problem.pixels, medium=medium,
                                              steps=self.steps, sigma=grid), sigma_scale=scale)

    def use_falloff(self, falloff: float):
        """Serve the problem with the medium's height falloff H set to `falloff` (0: uniform): the
        decomposition again, for that density (fit/height.py); the renderer and step count stay. The
        last KEPT_FALLOFFS decompositions are kept, so that going back (to the uniform fog, or to the
        fitted H after its derivative's neighbours) costs no GPU pass."""
        medium = self.problem.scene.medium
        if medium.height_falloff == falloff:
            return
        if not self.decomposed:
            raise ValueError("a height falloff is fitted from the decomposition (trials table or exact)")
        problem = self.problem.with_medium(medium.with_height(falloff))
        self._kept[medium.height_falloff] = self.trials
        while len(self._kept) > KEPT_FALLOFFS:
            self._kept.pop(next(iter(self._kept)))
        kept = self._kept.pop(falloff, None)
        self.trials = kept if kept is not None else self._decompose(problem.scene.medium)
        self.problem = problem

    def rebind(self, problem: Problem) -> bool:
        """Serve another frame's problem with what this evaluator has built (the renderer, the step
        count, the decomposition), where that is the same: True when the scene differs only in the
        fitted values and the samples read the same pixels, else False (and nothing changes)."""
        if problem.size != self.problem.size or not np.array_equal(problem.pixels, self.problem.pixels):
            return False
        if static_key(problem.scene) != static_key(self.problem.scene):
            return False
        self.problem = problem
        self.reused = True
        return True

    @property
    def decomposed(self) -> bool:
        """Whether trials come from the decomposition (and so have analytic derivatives)."""
        return self.options.mode in ("table", "exact")

    @property
    def lights_used(self) -> tuple[str, ...]:
        """The lights that reach any sample (the trials leave the others out)."""
        return tuple(self.problem.scene.lights[i].path for i in self.trials.active)

    def stencil(self, sigma_t: float, rho: float):
        """The indirect light at the problem's pixels around (sigma_t, rho) (indirect/stencil.py),
        which the trials then add for media that trace multiple scattering."""
        from ..indirect.stencil import Stencil
        indirect = self.renderer.indirect(sigma_t)
        if self._receivers is None or self._receivers[0] is not indirect:
            self._receivers = (indirect, indirect.receivers(self.problem.pixels))
        stencil = Stencil(self._receivers[1], sigma_t, rho)
        self.trials.stencil = stencil
        return stencil

    def radiance(self, medium: Medium | None, lights: tuple[Light, ...]) -> np.ndarray:
        """Linear radiance at the problem's pixels for these values."""
        if self.decomposed:
            return self.trials.radiance(medium, lights)
        if self.options.mode == "pixels":
            return self.march(medium, lights)
        pixels = self.problem.pixels
        return self.render(medium, lights)[pixels[:, 1], pixels[:, 0]]

    def march(self, medium: Medium | None, lights: tuple[Light, ...], steps: int | None = None) -> np.ndarray:
        """Linear radiance at the problem's pixels by the GL march at `steps` (the fit's by default; one
        GPU pass, for any density the renderer draws, a height falloff included: no decomposition)."""
        return self.renderer.render_pixels(self.problem.pixels, lights, medium, steps or self.steps)

    def render_frame(self, medium: Medium | None = None, lights: tuple[Light, ...] | None = None,
                     tolerance: float = DEFAULT_TOLERANCE, progress=None) -> np.ndarray:
        """The whole scene image by the frame quadrature to `tolerance` display steps, as `usdfog
        render` makes it (medium None: the stage's; `progress(done, total)` after each tile): for
        pictures, where the fit's step count would march every pixel at it (on the street a fifth
        of the time, benchmarks/results/report_speed.md)."""
        quadrature, change = self.renderer.choose_quadrature(tolerance, lights, medium)
        return self.renderer.render_frame(quadrature, lights, medium, progress=progress, change=change,
                                          cull=tolerance).beauty

    def _look(self, steps: int) -> np.ndarray | None:
        """Display values at (at most PROBE_PIXELS of) the samples' pixels at `steps`, with the fog made
        visible (its start may be clear air); None without fog."""
        medium = self.problem.scene.medium
        if medium is None:
            return None
        pixels = self.problem.pixels[::-(-len(self.problem.pixels) // PROBE_PIXELS)]
        return display_encode(self.renderer.render_pixels(pixels, None, visible(medium), steps), self.problem.colour_choice)

    def _step_error(self, steps: int) -> float:
        """The quadrature error of `steps` (for the fit's threshold): its RMS difference from twice as
        many. The RMS, not the maximum: a handful of pixels along shadow edges converge more slowly than
        the rest (shaders/raycast.glsl)."""
        fine = self._look(2 * steps)
        return 0.0 if fine is None else float(np.sqrt(np.mean((self._look(steps) - fine) ** 2)))

    def _choose_steps(self, tolerance: float) -> tuple[int, float]:
        """Double the step count from MIN_STEPS / 2 until N and 2N differ by less than `tolerance`
        (_step_error); returns 2N and that difference."""
        if self.problem.scene.medium is None:
            return 1, 0.0
        n = MIN_STEPS // 2
        previous = self._look(n)
        while True:
            current = self._look(2 * n)
            error = float(np.sqrt(np.mean((current - previous) ** 2)))
            if error < tolerance or 2 * n >= MAX_STEPS:
                return 2 * n, error
            previous, n = current, 2 * n

    def release(self):
        self.renderer.release()
