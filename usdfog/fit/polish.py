"""The path-traced polish (`usdfog fit --polish pathtrace`): the fast fit's values refitted with an
independent path tracer in the loop, so that a renderer that traces multiple scattering renders the
exported values with the fitted look.

Why. The fast fit's model is single scattering plus a constant ambient term L_m. A path tracer
traces the multiply scattered light that L_m stands for, and has no L_m: rendered by one
(usdfog.pathtrace: Mitsuba 3 `volpath`, max_depth 64), even the values an example's target was made
with are far off that target (docs/polish.md measures it), the fog brighter where multiple
scattering adds to it and darker where L_m stood for more. So the polish sets L_m to 0 and refits
sigma_t, rho and the fitted lights' emissions to the same patterns, with the path tracer rendering
every trial. Plain data in (Problem, the fit's values, what it held); no pxr, no GL context.

How (variable projection, as scan.py does for the fast model):

1. With L_m = 0 a path-traced image is linear in each light's emission, channel by channel:
   L = F + sum_k sum_c e_kc P_kc(sigma_t, rho), P_k light k alone at unit emission, F the lights the
   polish keeps (not fitted, or held by the fast fit). A trial at (sigma_t, rho) renders each varied
   light alone (one render each, plus one for F) and gets the emissions from a bounded least-squares
   solve of the objective's residuals over the e_kc (no render: the images are combined at the
   samples' pixels). A light whose colour the fast fit held keeps it and gets one scale.
2. Outside it, the one or two of sigma_t, rho that the fast fit determined, in the fit's own bounded
   internal coordinates (params.py), by scipy's least_squares (trust-region reflective, bounds) on the
   reduced residuals with forward differences of `step`.
3. Common random numbers: every render has the same seed, so the Monte Carlo noise is one fixed
   pattern that moves with the parameters instead of a fresh draw per trial, and a finite difference
   sees the parameter, not the noise.
4. The loop renders `width` pixels wide (the problem's scene resolution scaled down): the patterns' samples are read
   from it bilinearly, and the target's from the target area-averaged (in linear light) onto the same
   grid, through the problem's objective (its colour, weights, alpha, beta and clipped samples).

Cost: (varied lights + 1 if any is kept) renders per trial; `max_renders` caps them all (running out
is a status, the best trial seen is the result). The result's held-out error is measured on the
loop's own renders (HeldOut), so it costs nothing more; benchmarks/polish.py checks at more samples.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import scipy   # its submodules load on first use: commands that end early start without them

from .. import pathtrace
from ..images import display_decode, display_encode
from ..patterns import Sampler
from ..scene import FOG_SCATTERING, Light, Medium, Override, Scene, overridden
from .params import ParameterSpace, emission_names, medium_names, ratios, with_emission
from .problem import Problem, display_slope, tap_pixels
from .solve import FitResult
from .solve import _attributes as attributes   # the fit's own mapping of values to USD attributes
from .solve import as_json

POLISHES = ("pathtrace",)
HELD_OUT_DISTANCE = 8.0      # scene pixels from the nearest pattern sample (benchmarks/stability.py's)
COLOUR_SIGMAS = 3.0          # a polished colour ratio further than this many of the fast fit's 1-sigma
                             # from its value is warned about (issue 21: (1, .70, .40) -> (1, .25, .14))

STATUS = {   # status -> message; formatted with the polish's numbers
    "done": "the path-traced polish stopped at an objective of {final:.3g} (from {initial:.3g}) "
            "after {renders} renders",
    "budget": "the path-traced polish spent its {max_renders} renders, at an objective of {final:.3g} "
              "(from {initial:.3g})",
}


@dataclasses.dataclass(frozen=True)
class PolishOptions:
    """How the path-traced polish renders and searches.

    | option      | default | meaning |
    |-------------|---------|---------|
    | width       | 150     | the loop's image width in pixels (at most the problem's scene resolution's; the height in proportion: 600x400 -> 150x100) |
    | spp         | 32      | samples per pixel per render (each varied light alone, and the kept ones together) |
    | max_depth   | 64      | volpath's path length: multiple scattering (pathtrace.SINGLE_SCATTER_DEPTH = 2 is the fast model's) |
    | seed        | 7       | the sampler's seed, the same for every render (common random numbers) |
    | max_renders | 120     | hard cap on renders, every one counted |
    | step        | 0.05    | forward-difference step in internal units (about 5% of sigma_t, 0.025 of rho) |
    | ftol        | 1e-3    | relative change of the objective at which the search stops (below the loop's Monte Carlo noise) |
    """

    width: int = 150
    spp: int = 32
    max_depth: int = 64
    seed: int = 7
    max_renders: int = 120
    step: float = 0.05
    ftol: float = 1e-3

    def __post_init__(self):
        if self.width < 1:
            raise ValueError(f"width: must be at least 1 (is {self.width})")
        if self.spp < 1:
            raise ValueError(f"spp: must be at least 1 (is {self.spp})")
        if self.max_depth < 1 and self.max_depth != -1:
            raise ValueError(f"max_depth: must be at least 1, or -1 (is {self.max_depth})")
        if self.max_renders < 1:
            raise ValueError(f"max_renders: must be at least 1 (is {self.max_renders})")
        if not self.step > 0.0:
            raise ValueError(f"step: must be > 0 (is {self.step})")


@dataclasses.dataclass(frozen=True)
class PolishResult:
    parameters: dict[str, float]     # every parameter's physical value (params.py names), L_m 0
    varied: tuple[str, ...]          # the parameters the polish fitted
    medium: Medium
    lights: tuple[Light, ...]
    objective_initial: float         # the objective (the loop's grid) of a path-traced render of the fast fit's values, L_m 0
    objective_final: float           # ... of the polish's values
    held_out_initial: float | None   # HeldOut's error (display RMS, 0-1) of the same renders; None when the
    held_out_final: float | None     # target is another view
    renders: int
    trials: int                      # (sigma_t, rho) points rendered
    seconds: float
    status: str                      # a key of STATUS
    message: str
    resolution: tuple[int, int]
    spp: int
    max_depth: int
    history: tuple[tuple[int, float], ...]   # (renders, best objective so far) at improvements
    kept: str = "polish"             # whose values the layer gets: "polish", or "fast" where the polish's
                                     # are worse (judge)
    notes: tuple[str, ...] = ()      # judge's warnings: why the fast fit's values are kept, colours that moved

    def to_json(self) -> dict:
        held = (None if self.held_out_initial is None else
                {"initial": 255 * self.held_out_initial, "final": 255 * self.held_out_final, "unit": "1/255"})
        return {"method": "pathtrace", "status": self.status, "message": self.message,
                "objective": {"initial": self.objective_initial, "final": self.objective_final},
                "heldOut": held, "renders": self.renders, "trials": self.trials, "seconds": self.seconds,
                "resolution": list(self.resolution), "spp": self.spp, "maxDepth": self.max_depth,
                "varied": list(self.varied), "kept": self.kept, "notes": list(self.notes)}


class _Budget(Exception):
    pass


def area_resample(image: np.ndarray, width: int, height: int) -> np.ndarray:
    """`image` (H, W, C) averaged onto a width x height grid over the same extent: each new pixel
    the exact mean of the old pixels' areas it covers."""
    def weights(n_old: int, n_new: int) -> np.ndarray:
        edges = np.linspace(0.0, n_old, n_new + 1)
        lo, hi = edges[:-1, None], edges[1:, None]
        k = np.arange(n_old)[None, :]
        overlap = np.clip(np.minimum(hi, k + 1) - np.maximum(lo, k), 0.0, None)
        return overlap / overlap.sum(axis=1, keepdims=True)
    h, w = image.shape[:2]
    return np.einsum("yi,ijc,xj->yxc", weights(h, height), np.asarray(image, dtype=np.float64), weights(w, width))


def _same_view(problem: Problem) -> bool:
    """Whether the target shows the scene's own view, pixel for pixel (every sample at the same place)."""
    return (tuple(problem.target.size) == tuple(problem.size)
            and np.allclose(problem.scene_points, problem.target_points, atol=0.5))


class Grid:
    """The problem on a coarser pixel grid (w, h): the patterns' samples read bilinearly from a
    w x h render, against the target area-averaged in linear light onto the matching grid, through
    the problem's objective; and the held-out pixels (HeldOut)."""

    def __init__(self, problem: Problem, width: int, height: int):
        self.problem, self.width, self.height = problem, int(width), int(height)
        self.colour = problem.colour_choice
        W, H = problem.size
        sx, sy = self.width / W, self.height / H
        self.sampler = Sampler.build(problem.scene_points * (sx, sy), (self.width, self.height))
        self.pixels, self.tap_pixels = tap_pixels(self.sampler)
        tw, th = problem.target.size
        tw_, th_ = max(1, round(tw * sx)), max(1, round(th * sy))
        self.target = self._encode(area_resample(display_decode(problem.target.display, self.colour), tw_, th_))
        target_samples = Sampler.build(problem.target_points * (tw_ / tw, th_ / th), (tw_, th_)).sample(self.target)
        self.objective = dataclasses.replace(problem.objective, target=target_samples)
        self.held_out = HeldOut(problem, self.width, self.height, self.target) if _same_view(problem) else None

    def _encode(self, linear: np.ndarray) -> np.ndarray:
        return display_encode(linear, self.colour).astype(np.float64)

    def at_pixels(self, image: np.ndarray) -> np.ndarray:
        """A (h, w, ...) image's values at the pixels the samples read: (P, ...)."""
        return image[self.pixels[:, 1], self.pixels[:, 0]]

    def samples(self, radiance: np.ndarray) -> np.ndarray:
        """Display-referred samples from linear radiance at `pixels` (P, 3)."""
        return self.sampler.apply(self._encode(radiance)[self.tap_pixels])

    def residuals(self, radiance: np.ndarray) -> np.ndarray:
        return self.objective.residuals(self.samples(radiance))

    def jacobian(self, radiance: np.ndarray, basis: np.ndarray) -> np.ndarray:
        """d residuals / d c for radiance F + basis @ c at `pixels` (basis (P, 3, M)): (R, M)."""
        d_display = display_slope(radiance, self.problem.colour_choice)[..., None] * basis
        d_samples = self.sampler.apply(d_display[self.tap_pixels])
        per_sample = self.objective.sample_derivatives(self.samples(radiance))
        return np.einsum("rc,rcm->rm", per_sample, d_samples[self.objective.owners])


class HeldOut:
    """Display-referred RMS difference from the target (area-averaged in linear light onto the
    render's grid) over the pixels no pattern sample reads: at least HELD_OUT_DISTANCE scene pixels
    from every sample. A path-traced render's fireflies would dominate the error: it is compared
    through a 3x3 median per channel (the target as it is)."""

    def __init__(self, problem: Problem, width: int, height: int, target: np.ndarray | None = None):
        self.colour = problem.colour_choice
        if target is None:
            target = display_encode(area_resample(display_decode(problem.target.display, self.colour), width, height),
                                    self.colour)
        self.target = np.asarray(target, dtype=np.float64)
        W, H = problem.size
        ys, xs = np.mgrid[0:height, 0:width]
        centres = np.stack([xs.ravel() + 0.5, ys.ravel() + 0.5], axis=1) * (W / width, H / height)
        distance, _ = scipy.spatial.cKDTree(problem.scene_points).query(centres)
        self.mask = (distance >= HELD_OUT_DISTANCE).reshape(height, width)

    def error(self, radiance: np.ndarray) -> float:
        """The error (0-1 display units) of a linear (h, w, 3) render."""
        display = scipy.ndimage.median_filter(display_encode(radiance, self.colour), size=(3, 3, 1))
        return float(np.sqrt(np.mean((display[self.mask] - self.target[self.mask]) ** 2)))


@dataclasses.dataclass(frozen=True)
class _Group:
    """Lights rendered together: one varied light (`light` index) or the kept ones (None)."""

    light: int | None
    mode: str                  # "rgb": a coefficient per channel; "scale": one (colour held); "fixed": none


def _groups(space: ParameterSpace, held: set[str]) -> list[_Group]:
    groups = []
    for i in space.fitted_lights:
        mean, *ratio = emission_names(space.scene.lights[i].path)
        if mean in held:
            continue
        groups.append(_Group(i, "scale" if set(ratio) & held else "rgb"))
    varied = {g.light for g in groups}
    if any(i not in varied for i in range(len(space.scene.lights))):
        groups.append(_Group(None, "fixed"))
    return groups


class _Trials:
    """Renders (sigma_t, rho) points, solves the emissions at each, and counts renders against the budget."""

    def __init__(self, problem: Problem, space: ParameterSpace, values: dict[str, float], held: set[str],
                 options: PolishOptions, callback=None):
        self.problem, self.space, self.options = problem, space, options
        self.callback = callback
        W, H = problem.size
        self.width = min(int(options.width), W)
        self.height = max(1, round(H * self.width / W))
        self.grid = Grid(problem, self.width, self.height)
        self.medium, self.lights = space.scene_values(values)
        self.groups = _groups(space, held)
        # Each group's scene is loaded into the path tracer once; a trial changes only the fog's values.
        o = options
        self.loaded = [pathtrace.Loaded(self._scene(self.medium, g), self.width, self.height, spp=o.spp,
                                        max_depth=o.max_depth, seed=o.seed) for g in self.groups]
        self.renders, self.cache = 0, {}
        # Each group's start coefficients (its emission, or its colour's scale 1).
        self.c0 = np.concatenate([self.lights[g.light].emission if g.mode == "rgb" else [1.0]
                                  for g in self.groups if g.mode != "fixed"] or [np.zeros(0)])
        self.start = None           # (f, full image) at the fast fit's values
        self.best = None            # (f, key, coefficients, full image) of the best trial
        self.history: list[tuple[int, float]] = []

    def _scene(self, medium: Medium, group: _Group) -> Scene:
        scene = self.problem.scene
        if group.light is None:
            varied = {g.light for g in self.groups if g.light is not None}
            lights = tuple(l for i, l in enumerate(self.lights) if i not in varied)
        else:
            light = self.lights[group.light]
            unit = np.ones(3) if group.mode == "rgb" else light.emission
            lights = (with_emission(light, unit),)
        return dataclasses.replace(scene, lights=lights, medium=medium)

    def evaluate(self, extinction: float, albedo: float):
        """(residuals, coefficients, full radiance image) at (sigma_t, rho), L_m 0; cached."""
        key = (extinction, albedo)
        if key in self.cache:
            return self.cache[key]
        if self.renders + len(self.groups) > self.options.max_renders:
            raise _Budget()
        medium = self.medium.with_values(extinction, albedo, 0.0)
        images = [loaded.render(medium) for loaded in self.loaded]
        self.renders += len(images)
        fixed = np.zeros((self.height, self.width, 3))
        columns = []
        for g, image in zip(self.groups, images):
            if g.mode == "fixed":
                fixed = fixed + image
            elif g.mode == "scale":
                columns.append(image[..., None])
            else:
                for c in range(3):
                    column = np.zeros_like(image)
                    column[..., c] = image[..., c]
                    columns.append(column[..., None])
        basis = np.concatenate(columns, axis=-1) if columns else np.zeros((self.height, self.width, 3, 0))
        if self.start is None:      # the fast fit's own values, path traced: where the polish starts
            full = fixed + basis @ self.c0
            r = self.grid.residuals(self.grid.at_pixels(full))
            self.start = (float(r @ r), full)
        c = self._emissions(self.grid.at_pixels(fixed), self.grid.at_pixels(basis))
        full = fixed + basis @ c
        r = self.grid.residuals(self.grid.at_pixels(full))
        f = float(r @ r)
        if self.best is None or f < self.best[0]:
            self.best = (f, key, c, full)
            self.history.append((self.renders, f))
            if self.callback is not None:
                self.callback(self.renders, f)
        self.cache[key] = (r, c, full)
        return self.cache[key]

    def _emissions(self, fixed: np.ndarray, basis: np.ndarray) -> np.ndarray:
        """The coefficients >= 0 that minimise the objective for radiance fixed + basis @ c (step 1)."""
        if basis.shape[-1] == 0:
            return np.zeros(0)
        start = self.best[2] if self.best is not None else self.c0
        residuals = lambda c: self.grid.residuals(fixed + basis @ c)
        jacobian = lambda c: self.grid.jacobian(fixed + basis @ c, basis)
        top = np.abs(start).max(initial=0.0)
        scale = np.maximum(np.abs(start), 1e-3 * top) if top > 0 else "jac"
        solved = scipy.optimize.least_squares(residuals, np.maximum(start, 0.0), jac=jacobian,
                                              bounds=(0.0, np.inf), x_scale=scale, method="trf")
        return solved.x

    def values(self, key, c: np.ndarray) -> tuple[dict[str, float], Medium, tuple[Light, ...]]:
        """Every parameter's value, the medium and the lights at a trial's point and coefficients."""
        extinction, albedo = key
        medium = self.medium.with_values(extinction, albedo, 0.0)
        lights, k = list(self.lights), 0
        for g in self.groups:
            if g.mode == "rgb":
                lights[g.light] = with_emission(lights[g.light], c[k:k + 3])
                k += 3
            elif g.mode == "scale":
                lights[g.light] = with_emission(lights[g.light], c[k] * lights[g.light].emission)
                k += 1
        values = self.space.values()
        ext, alb, amb = medium_names(medium)
        values.update({ext: medium.extinction, alb: medium.albedo, amb: 0.0})
        for i in self.space.fitted_lights:
            values.update(zip(emission_names(lights[i].path), ratios(lights[i].emission)))
        return values, medium, tuple(lights)


def polish(problem: Problem, values: dict[str, float], held=(), options: PolishOptions = PolishOptions(),
           callback=None) -> PolishResult:
    """Refit the fast fit's `values` (FitResult.parameters) with the path tracer in the loop (module
    docstring), keeping the parameters in `held` (FitResult.held) where they are. `callback(renders, f)`
    sees each improvement. RenderError without Mitsuba."""
    started = time.perf_counter()
    if problem.scene.medium is None:
        from ..errors import SceneError
        raise SceneError(f"{problem.scene.source}: no fog Volume: the path-traced polish refits the fog")
    held = set(held)
    space = problem.space()
    space = space.with_values(values)
    trials = _Trials(problem, space, space.values(), held, options, callback)
    ext, alb, _ = medium_names(problem.scene.medium)
    outer = [p for p in space.parameters if p.name in (ext, alb) and p.name not in held]
    start = {p.name: p.value for p in space.parameters if p.name in (ext, alb)}

    def point(z) -> tuple[float, float]:
        x = dict(start)
        x.update({p.name: p.from_internal(float(zi)) for p, zi in zip(outer, z)})
        return x[ext], x[alb]

    z0 = np.array([p.to_internal(p.value) for p in outer])
    lo, hi = (np.array([p.bounds[k] for p in outer]) for k in (0, 1))
    status = "done"
    try:
        trials.evaluate(*point(z0))
        if outer:
            fun = lambda z: trials.evaluate(*point(z))[0]

            def jac(z):
                r = fun(z)
                J = np.empty((len(r), len(z)))
                for k in range(len(z)):
                    h = options.step if z[k] + options.step <= hi[k] else -options.step
                    dz = np.zeros(len(z))
                    dz[k] = h
                    J[:, k] = (fun(z + dz) - r) / h
                return J
            scipy.optimize.least_squares(fun, z0, jac=jac, bounds=(lo, hi), method="trf", ftol=options.ftol,
                                         xtol=1e-3, x_scale=1.0)
    except _Budget:
        status = "budget"
        if trials.best is None:
            raise ValueError(f"max_renders: {options.max_renders} renders cannot cover one trial "
                             f"({len(trials.groups)} renders)") from None
    f, key, c, full = trials.best
    f0, first = trials.start
    parameters, medium, lights = trials.values(key, c)
    held_out = trials.grid.held_out
    before = None if held_out is None else held_out.error(first)
    after = None if held_out is None else held_out.error(full)
    message = STATUS[status].format(final=f, initial=f0, renders=trials.renders, max_renders=options.max_renders)
    varied = tuple(p.name for p in outer) + tuple(
        n for g in trials.groups if g.light is not None
        for n in emission_names(problem.scene.lights[g.light].path)[:3 if g.mode == "rgb" else 1])
    return PolishResult(parameters=parameters, varied=varied, medium=medium, lights=lights, objective_initial=f0,
                        objective_final=f, held_out_initial=before, held_out_final=after, renders=trials.renders,
                        trials=len(trials.cache), seconds=time.perf_counter() - started, status=status,
                        message=message, resolution=(trials.width, trials.height), spp=options.spp,
                        max_depth=options.max_depth, history=tuple(trials.history))


def judge(result: FitResult, polished: PolishResult) -> PolishResult:
    """`polished` with what the layer should get: the fast fit's values (kept "fast") where the polish
    made either measure worse than the path-traced render of the fast fit's values it started from
    (the held-out pixels' error, the objective on the loop's grid), else its own; and notes (warnings)
    saying so, and naming each fitted light whose colour the polish moved more than COLOUR_SIGMAS of
    the fast fit's 1-sigma (an exchange of colour for fog that the patterns do not support)."""
    notes, worse = [], []
    if polished.held_out_final is not None and polished.held_out_final > polished.held_out_initial:
        worse.append(f"held-out error {255 * polished.held_out_initial:.3g}/255 -> "
                     f"{255 * polished.held_out_final:.3g}/255")
    if polished.objective_final > polished.objective_initial:
        worse.append(f"objective {polished.objective_initial:.4g} -> {polished.objective_final:.4g}")
    kept = "fast" if worse else "polish"
    if worse:
        notes.append(f"path-traced polish: its values are worse than the fast fit's rendered the same way "
                     f"({', '.join(worse)}): the fast fit's values are kept and written")
    moves: dict[str, list[tuple[str, float, float, float]]] = {}     # light -> (ratio, before, after, sigmas)
    for name in polished.varied:
        if not name.endswith((":r/g", ":b/g")) or name not in result.parameters or name not in result.uncertainty:
            continue
        before, after, sigma = result.parameters[name], polished.parameters[name], result.uncertainty[name].sigma
        if abs(after - before) > COLOUR_SIGMAS * sigma:
            light, ratio = name.rsplit(".emission:", 1)
            moves.setdefault(light, []).append((ratio, before, after, abs(after - before) / sigma if sigma > 0
                                                else float("inf")))
    for light, moved in moves.items():
        ratios = ", ".join(f"{r} {np.exp(b):.3g} -> {np.exp(a):.3g}" for r, b, a, _ in moved)
        notes.append(f"path-traced polish: {light}'s colour moved ({ratios}), up to "
                     f"{max(s for *_, s in moved):.3g} sigma of the fast fit's uncertainty"
                     + (" (not written: the fast fit's values are kept)" if worse else ""))
    message = polished.message + ("" if not worse else "; worse than the fast fit's values: they are kept")
    return dataclasses.replace(polished, kept=kept, notes=tuple(notes), message=message)


def apply(problem: Problem, result: FitResult, polished: PolishResult) -> FitResult:
    """The fit's result with the polish's values: what the layer writes (L_m 0 and usdfog:scattering
    multiple included: the values are for a renderer that traces multiple scattering) and reports. The fast fit's objective and
    status stay (they are its own); its uncertainty goes (it was the fast model's); L_m is no longer
    held (the polish sets it)."""
    ambient = medium_names(problem.scene.medium)[2]
    held = {n: h for n, h in result.held.items() if n != ambient}
    stage = problem.space()
    values, lights = polished.parameters, polished.lights
    medium = polished.medium.with_scattering("multiple")      # the path tracer's transport, L_m 0
    kept = {n for n, h in held.items() if h.kept == "stage"}
    written = overridden(attributes(stage, values, medium, lights, kept), Override(medium.path, FOG_SCATTERING, "multiple"))
    return dataclasses.replace(
        result, x=as_json(attributes(stage, values, medium, lights, set(held))), parameters=dict(values), held=held,
        written=written, medium=medium, lights=lights, uncertainty={})
