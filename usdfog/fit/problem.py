"""The fit's problem without GL: the scene, the target and the patterns' samples, the filters and clip
masks they are read through, the objective, and the objective level that counts as a fit.

The trial evaluator (evaluator.py) renders radiance at `Problem.pixels`; `Problem.residuals` turns
that into the objective's residuals. Everything here is plain numpy and can be tested alone.
"""

from __future__ import annotations

import copy
import dataclasses

import numpy as np
import scipy   # its submodules load on first use: commands that end early start without them

from .. import camera as cam
from .. import emitters
from .. import rules
from ..errors import RenderError, SceneError
from ..images import DEFAULT, Colour, Target, display_decode, display_encode
from ..jpeg import BlockError
from ..patterns import BT601, FitSettings, Pattern, Sampler, filter_orders, inside, sample_points
from ..scene import Scene
from .objective import Objective
from .params import ParameterSpace
from . import ycbcr

NOISE = 1.0 / 255.0          # one 8-bit display step
CLIP_MARGIN = 2              # pixels around a JPEG target's clipped pixels that count as clipped
NOISE_CLIP_SHARE = 0.5       # noise-filtered samples with this share of clipped pixels count as clipped
# The samples' noise floor: float targets carry the model's own error (float32, the step count),
# 8-bit ones at least their quantisation (1/sqrt(12) of a step).
NOISE_FLOOR = {"hdr": 0.01 / 255, "ldr": NOISE / np.sqrt(12)}
JPEG_GOOD_ENOUGH = 10 * NOISE ** 2   # the "filter" model's threshold: what JPEG's blocks leave where the fit is right
# How a JPEG target's compression error is modelled (jpeg_model):
# - "blocks": the file's quantisation tables and each block's coefficients (usdfog/jpeg.py) give the
#   covariance of the target samples' error, which the uncertainty, the threshold and the residual
#   check carry (the default);
# - "filter": the samples' error taken as white 8-bit quantisation after the pre-filter, with the fixed
#   threshold JPEG_GOOD_ENOUGH (usdfog before issue 19; kept to measure against).
JPEG_MODELS = ("blocks", "filter")
# What a JPEG target's residuals compare (jpeg_residual):
# - "filtered": the samples through the JPEG pre-filter (patterns.JPEG_ORDERS), in the objective's
#   colour (the default);
# - "ycbcr": bilinear samples in the file's own planes, luma per sample and chroma per chroma block,
#   each over its sigma under the block model (fit/ycbcr.py); needs the block model and the rgb
#   objective (else "filtered", said in `residual_reason`). Measured worse than "filtered"
#   (benchmarks/results/references_ycbcr.md: median largest error at quality 85 worse in four of
#   five families), so kept as an option.
JPEG_RESIDUALS = ("filtered", "ycbcr")
# The residual check (Problem.misfit): a fit's residuals, whitened by their covariance under the
# target's error model, sum to chi-square with (residuals - parameters) degrees of freedom; more than
# this many sigma of that distribution above its mean is structure the error model does not explain.
MISFIT_SIGMA = 3.0
# A JPEG's residuals carry what the block model leaves out (the chroma planes' resampling, the
# quantiser's pull of each coefficient towards zero): at fits within their sigma of the truth on the
# six families of benchmarks/references.py, chi-square per degree of freedom was 1.0-4.4 (quality 75
# to 95). Its limit is this many times the white one; the sigmas still grow by the whole excess.
JPEG_UNMODELLED = 5.0
# The share of a JPEG sample's error (the block model's variance there, as its plane is scaled) that
# every sample of its pattern shares (Problem.jpeg_shared). A glow's mean is off by 4.7-8.1 of the
# model's sigma for it (benchmarks/results/jpeg_error_parts.md), which a share of 0.5-1 would give,
# a fog line's by up to 3.4 (about 0.1). Tried at 0.1, 0.25 and 0.5 on benchmarks/references.py's
# outside fog seed 2 jpeg85 (a colour ratio at 3.3 sigma without: 1.7, 1.2, 0.9), seed 0 jpeg75 (the
# fog's values at 3.2 together: 3.0, 2.7, 2.5; what they share is not a pattern's) and coloured
# lamps seed 0 jpeg75-95 (RMS z 0.55-0.71, 0.43-0.62, 0.34-0.52: larger sigmas than needed there).
JPEG_PATTERN_SHARED = 0.25
# How far (pixels) a ray's target start may lie from its light's projected pixel and still be at it,
# where the target shows the scene's own view: the layer stores the start as a float2 (float32: 1e-4
# px at 2k). A start 2 px off at 120 px wide gave the spot 13.5% low (issue 21).
MARK_TOLERANCE = 0.01


@dataclasses.dataclass(frozen=True)
class OffRay:
    """A ray pattern whose target start is not at its light's pixel (the scene start the fit puts
    there), in a target that shows the scene's own view: its samples compare different points."""

    path: str                               # the FogControlPattern prim
    light: str | None                       # the light it starts from
    pixel: tuple[float, float]              # the light's projected pixel (the scene start)
    target_start: tuple[float, float]       # where the pattern starts it in the target

    @staticmethod
    def distance_of(pattern: Pattern) -> float:
        return float(np.hypot(*np.subtract(pattern.target_start, pattern.scene_start)))

    @property
    def distance(self) -> float:
        return float(np.hypot(*np.subtract(self.target_start, self.pixel)))

    def note(self) -> str:
        (x, y), (lx, ly) = self.target_start, self.pixel
        return (f"{self.path}'s target start ({x:.4g}, {y:.4g}) is {self.distance:.3g} px off {self.light}'s "
                f"pixel ({lx:.4g}, {ly:.4g}), where its scene start is: its samples compare different points "
                "(`pattern add ray --target X1,Y1`, the end alone, starts it at the light's pixel)")


def display_slope(linear: np.ndarray, colour: Colour = DEFAULT) -> np.ndarray:
    """d(display)/d(linear) per value, by central differences through `colour`'s display transform
    (0 where the display clips)."""
    h = np.maximum(1e-3 * np.abs(linear), 1e-6)
    low = np.maximum(linear - h, 0.0)
    return (display_encode(linear + h, colour) - display_encode(low, colour)) / (linear + h - low)


def tap_pixels(sampler: Sampler) -> tuple[np.ndarray, np.ndarray]:
    """The pixels a sampler's taps read, each once (P, 2), and where each tap reads among them (N, K)."""
    pixels, inverse = np.unique(sampler.taps.reshape(-1, 2), axis=0, return_inverse=True)
    return pixels, inverse.reshape(sampler.taps.shape[:2])


def _weight_matrices(sampler: Sampler) -> tuple[scipy.sparse.csr_matrix, scipy.sparse.csr_matrix]:
    """The sampler's luma and chroma weights as sparse (samples x pixels) matrices (the same object
    twice where one filter serves the whole colour)."""
    n, k = sampler.luma.shape
    pixels, taps = tap_pixels(sampler)
    rows, cols = np.repeat(np.arange(n), k), taps.ravel()
    luma = scipy.sparse.csr_matrix((sampler.luma.ravel(), (rows, cols)), shape=(n, len(pixels)))
    if sampler.chroma is None:
        return luma, luma
    return luma, scipy.sparse.csr_matrix((sampler.chroma.ravel(), (rows, cols)), shape=luma.shape)


def _shared(G: np.ndarray, groups: np.ndarray) -> np.ndarray:
    """(R, R): one error of unit variance per channel shared by the residuals of a group (G: each
    residual's derivative by its sample's colour, (R, 3))."""
    return (G @ G.T) * (groups[:, None] == groups[None, :])


class Problem:
    """The scene, the target and the patterns, with everything that does not depend on the fitted
    values computed once."""

    def __init__(self, scene: Scene, settings: FitSettings, target: Target, colour: Colour = DEFAULT,
                 jpeg_model: str = JPEG_MODELS[0], jpeg_residual: str = JPEG_RESIDUALS[0]):
        if jpeg_model not in JPEG_MODELS:
            raise ValueError(f"unknown JPEG model {jpeg_model!r} ({', '.join(JPEG_MODELS)})")
        if jpeg_residual not in JPEG_RESIDUALS:
            raise ValueError(f"unknown JPEG residual {jpeg_residual!r} ({', '.join(JPEG_RESIDUALS)})")
        if not settings.patterns:
            raise SceneError(f"{settings.path}: no control patterns (add some with `usdfog pattern add`)")
        # The OCIO config, display and view the samples compare in (the target was read for it);
        # `self.colour` is the objective's colour space (rgb or hsv).
        self.scene, self.settings, self.target, self.colour_choice = scene, settings, target, colour
        self.size = settings.scene_resolution or cam.default_resolution(scene.camera)
        light_paths = {l.path: i for i, l in enumerate(scene.lights)}
        lights = rules.lights_of(scene, self.size)
        # The fit has only the scene: whatever it does not render is not a light it renders (where the
        # lights are set, pattern settings and the page name the prim's type).
        rules.check_fit_lights(settings.lights, rules.Setup(lights=lights, prim_type=lambda path: rules.LIGHT),
                               option=f"{settings.path}.usdfog:fit:lights")
        self.fit_lights = settings.lights or tuple(light_paths)
        self.patterns = tuple(self._resolve(p, lights) for p in settings.patterns)
        jpeg = target.subsampling is not None
        self.off_rays: tuple[OffRay, ...] = ()
        self.colour, self.colour_reason = self._colour()
        # A JPEG whose tables cannot be read (not baseline or progressive) keeps the "filter" model.
        self.jpeg_model = None if not jpeg else "blocks" if jpeg_model == "blocks" and target.jpeg else "filter"
        self.residual, self.residual_reason = self._residual(jpeg_residual)
        # The filter both sides are sampled through: JPEG's, and/or one that averages the noise away.
        # The filter follows the noise (which it averages); the sigmas are a pixel's whole error against
        # the truth, the file's rounding in it (images.Target.error: white once the noise is a quarter
        # step or more, which every filter needs; below that, no filter and the rounding floors it).
        self.filter = filter_orders(target.noise, jpeg and self.residual == "filtered")
        order = min(self.filter)
        self.sample_noise = target.error / np.sqrt(np.pi * order) if order else target.error
        scene_pts, target_pts, owner = [], [], []
        for k, pattern in enumerate(self.patterns):
            s, t = sample_points(pattern)
            keep = inside(s, self.size) & inside(t, target.size)
            if not keep.any():
                raise SceneError(f"{pattern.path}: none of its samples lies inside both images")
            scene_pts.append(s[keep])
            target_pts.append(t[keep])
            owner.append(np.full(keep.sum(), k))
        self.scene_points = np.concatenate(scene_pts)
        self.target_points = np.concatenate(target_pts)
        self.owner = np.concatenate(owner)
        self.on_light_surfaces = self._leave_out_light_surfaces()
        fog = np.array([p.kind == "fog" for p in self.patterns])[self.owner]
        weights = np.array([p.weight for p in self.patterns], float)[self.owner]
        target_sampler = Sampler.build(self.target_points, target.size, self.filter)
        target_samples = target_sampler.sample(target.display)
        self._target_weights = _weight_matrices(target_sampler)
        self.pixel_noise = max(target.error, NOISE_FLOOR["hdr" if target.hdr else "ldr"])
        # A JPEG's own error (jpeg_model "blocks"): per plane its colour and the covariance (N, N) of
        # its error in the target samples. The white part left is the decoder's rounding to 8 bits:
        # any noise the original had went into the coefficients, which the blocks' variances hold.
        self.jpeg_error = None
        if self.jpeg_model == "blocks":
            block_error = BlockError(target.jpeg, target.display)
            self.jpeg_error = block_error.covariance(tap_pixels(target_sampler)[0], *self._target_weights)
            self.pixel_noise = NOISE_FLOOR["ldr"]
        # A sample that reads a clipped pixel only says "at least this bright". JPEG rings around a
        # clipped core for a few pixels, so there the pixels near one count too. Noise clips pixels
        # just under the ceiling at random, which would make a wide noise filter's samples near every
        # glow one-sided: there a sample counts as clipped when half its filter weight is, and
        # otherwise compares as it is (the scene's display values clip at the same ceiling).
        mask = scipy.ndimage.binary_dilation(target.clipped, iterations=CLIP_MARGIN) if jpeg else target.clipped
        share = target_sampler.sample(np.repeat(mask[..., None], 3, -1).astype(np.float64))[:, 0]
        clipped = share >= NOISE_CLIP_SHARE if self.filter[0] and not jpeg else share > 0
        self.sampler = Sampler.build(self.scene_points, self.size, self.filter)
        self.objective = Objective(fog, weights, target_samples, clipped,
                                   settings.alpha, settings.beta, self.colour)
        # The pixels a trial renders, and where each of the sampler's taps reads among them.
        self.pixels, self.tap_pixels = tap_pixels(self.sampler)
        self._luma = _weight_matrices(self.sampler)[0]
        # The "ycbcr" residuals' map of the objective's (None: the objective's own), and each
        # residual's pattern (the cluster-robust sigma's clusters).
        self.transform = None
        self.residual_patterns = self.owner[self.objective.owners]
        if self.residual == "ycbcr":
            tables = target.jpeg
            groups = None if tables.chroma is None else ycbcr.chroma_groups(self.target_points, tables.chroma_step, self.owner)
            owners = self.objective.owners
            one_sided = (self.objective.clipped & ~self.objective.fog)[owners[::3]]
            whitened, first = ycbcr.transform(owners, one_sided, groups, self._residual_noise(self.objective.target))
            # Each residual's sigma NOISE / sqrt(count), the scale the objective's residuals have and
            # the determinacy test assumes (determinacy.uncertainty): at unit sigma every parameter
            # looked determined (thin fog's albedo held by none of 15 fits, 40-99% off).
            self.transform = NOISE / np.sqrt(whitened.shape[0]) * whitened
            self.residual_patterns = self.owner[first]

    def _leave_out_light_surfaces(self) -> dict[str, dict[str, int]]:
        """Drop the samples whose filter reads a pixel that shows an area light's emitting surface in
        the scene's view (emitters.seen_surfaces): such a pixel is the lamp, not fog or glow, whatever
        the target's renderer draws there (usdfog draws nothing; a path tracer or a photo the lamp).
        Returns how many each pattern lost, per light; a pattern left with none is an error."""
        sampler = Sampler.build(self.scene_points, self.size, self.filter)
        weight = sampler.luma if sampler.chroma is None else np.maximum(sampler.luma, sampler.chroma)
        reads = weight > 0
        out = np.zeros(len(self.scene_points), bool)
        lost: dict[str, dict[str, int]] = {}
        for light, mask in emitters.seen_surfaces(self.scene, *self.size).items():
            seen = (mask[sampler.taps[..., 1], sampler.taps[..., 0]] & reads).any(axis=1)
            for k in np.unique(self.owner[seen]):
                lost.setdefault(self.patterns[k].path, {})[light] = int(np.sum(seen & (self.owner == k)))
            out |= seen
        for k, pattern in enumerate(self.patterns):
            if not np.any(~out & (self.owner == k)):
                raise SceneError(f"{pattern.path}: every sample sees the emitting surface of "
                                 f"{', '.join(lost[pattern.path])}, which is not fog or glow; move the pattern off the light")
        self.scene_points, self.target_points, self.owner = self.scene_points[~out], self.target_points[~out], self.owner[~out]
        return lost

    def _residual(self, chosen: str) -> tuple[str, str]:
        """What a JPEG target's residuals compare (JPEG_RESIDUALS), and why."""
        if self.target.subsampling is None:
            return "filtered", "not a JPEG target: the objective's residuals"
        if chosen == "filtered":
            return chosen, "jpeg_residual: the samples through the JPEG pre-filter, in the objective's colour"
        if self.jpeg_model != "blocks" or self.colour != "rgb":
            why = "the block model" if self.jpeg_model != "blocks" else "the rgb objective"
            return "filtered", f"jpeg_residual ycbcr needs {why}: the samples through the JPEG pre-filter"
        return chosen, ("jpeg_residual: the file's YCbCr, luma per sample, chroma per chroma block, each over "
                        "its block-model sigma (fit/ycbcr.py)")

    def _colour(self) -> tuple[str, str]:
        """What the objective compares (usdfog:fit:objective), and why."""
        chosen = self.settings.objective
        if chosen != "auto":
            return chosen, "usdfog:fit:objective"
        # A ray pattern's scene start is the light's projection, computed: the view is told by the
        # other marks. A ray's target start is then checked apart (off_rays): where the view is the
        # scene's own, a start off the light's pixel is a misplaced mark, not another view. Counting
        # it as another view (hsv) hid the misplacement and lost the rgb comparison that lets the
        # fit say it is not converged (tests/test_fit.py, the ray start 2 px off).
        same = self.target.size == tuple(self.size) and all(
            p.target_end == p.scene_end and (p.kind == "ray" or p.target_start == p.scene_start)
            for p in self.patterns)
        if not same:
            return "hsv", "auto: the target is another view (the patterns' marks differ between the images)"
        self.off_rays = tuple(OffRay(p.path, p.light, p.scene_start, p.target_start) for p in self.patterns
                              if p.kind == "ray" and OffRay.distance_of(p) > MARK_TOLERANCE)
        if not self.off_rays:
            return "rgb", "auto: the target shows the scene's own view (every pattern's marks agree)"
        return "rgb", ("auto: the target shows the scene's own view (the other marks agree), but "
                       + "; ".join(r.note() for r in self.off_rays))

    def _resolve(self, pattern: Pattern, lights) -> Pattern:
        """The pattern with a ray's start at its light's projection, checked by usdfog.rules as
        `pattern add` checks it (the reader could not: the rendered lights and the image sizes)."""
        wording = rules.attributes(pattern.path)
        if pattern.kind == "ray":
            # The reader saw that the relationship targets a light prim.
            setup = rules.Setup(lights=lights, prim_type=lambda path: rules.LIGHT)
            light = rules.check_light(pattern.light, setup, wording, option=f"{pattern.path}.usdfog:pattern:light")
            pattern = dataclasses.replace(pattern, scene_start=light.pixel)
        rules.check_inside(pattern.kind, (pattern.scene_start, pattern.scene_end),
                           (pattern.target_start, pattern.target_end),
                           rules.Setup(scene_size=tuple(self.size), target_size=tuple(self.target.size)), wording)
        return pattern

    # -- trials ------------------------------------------------------------------------------------

    def samples(self, radiance: np.ndarray) -> np.ndarray:
        """Display-referred scene colours at the pattern samples, from linear radiance at `pixels`."""
        # Non-finite, or beyond float32, which the GL renderer and the image files use.
        if not np.isfinite(radiance).all() or np.abs(radiance).max(initial=0.0) > np.finfo(np.float32).max:
            raise RenderError(f"{self.scene.source}: a trial render produced non-finite values "
                              "(an emission beyond float range?)")
        display = display_encode(radiance, self.colour_choice)
        return self.sampler.apply(display[self.tap_pixels])

    def residuals(self, radiance: np.ndarray) -> np.ndarray:
        """The objective's residuals (O = |r|^2) for linear radiance at `pixels`."""
        return self._mapped(self.objective.residuals(self.samples(radiance)))

    def _mapped(self, a: np.ndarray, both: bool = False) -> np.ndarray:
        """Residuals (or their derivatives, (R, ...)) in the residual space: through `transform`
        where there is one (`both`: a covariance, A a A^T)."""
        if self.transform is None:
            return a
        out = self.transform @ a
        return np.asarray(self.transform @ out.T) if both else out

    def residual_jacobian(self, radiance: np.ndarray, d_radiance: np.ndarray) -> np.ndarray:
        """d residuals / d q for radiance at `pixels` and its derivative d_radiance (P, 3, K) by K
        quantities q: through the display encoding's slope, the (linear) sampler and each residual's
        derivative by its own sample's colour. (R, K)."""
        d_display = display_slope(radiance, self.colour_choice)[..., None] * d_radiance
        d_samples = self.sampler.apply(d_display[self.tap_pixels])                         # (N, 3, K)
        per_sample = self.objective.sample_derivatives(self.samples(radiance))             # (R, 3)
        return self._mapped(np.einsum("rc,rck->rk", per_sample, d_samples[self.objective.owners]))

    def residual_noise(self, radiance: np.ndarray, step_error: float = 0.0) -> np.ndarray:
        """The covariance (R, R) of the residuals that the target's error causes, at the fit whose
        radiance at `pixels` this is: white noise of `pixel_noise` per pixel and channel, through the
        target's sampler (whose filters overlap, so neighbouring samples share noise), a JPEG's block
        error (jpeg_error) where it is modelled, and `step_error` per sample and channel (the trials'
        quadrature against the target's), each through the residual's derivative by its target
        sample (to first order the negative of its derivative by the scene sample where the two
        agree)."""
        return sum(self.noise_components(radiance, step_error))

    def noise_components(self, radiance: np.ndarray, step_error: float = 0.0) -> list[np.ndarray]:
        """residual_noise in its parts (R, R) each: the white part (pixel noise and step error) first,
        then a JPEG's Y, Cb and Cr planes' (where modelled), for a fit to scale apart
        (solve.py: what the block model leaves out is not the same share in every plane)."""
        return self._residual_noise(self.samples(radiance), step_error, parts=True)

    def _residual_noise(self, samples: np.ndarray, step_error: float = 0.0, parts: bool = False):
        G = -self.objective.sample_derivatives(samples)                                   # (R, 3)
        owners = self.objective.owners
        luma, chroma = self._target_weights
        one_filter = luma is chroma
        luma, chroma = luma[owners], chroma[owners]
        gram = lambda a, b: (a @ b.T).toarray()
        cov = (G @ G.T) * gram(chroma, chroma)
        if not one_filter:
            # Chroma through its own filter, luma (BT.601) through the luma one (patterns.Sampler.apply):
            # sample = C v_c + D (b . v), D = luma - chroma weights.
            D = luma - chroma
            u, s = G @ BT601, G.sum(axis=1)
            cross = np.outer(u, s) * gram(chroma, D)
            cov += cross + cross.T + (BT601 @ BT601) * np.outer(s, s) * gram(D, D)
        cov *= self.pixel_noise ** 2
        if step_error:
            cov += step_error ** 2 * _shared(G, owners)
        out = [cov]
        if self.jpeg_error is not None:
            for colour, K in self.jpeg_error:
                g = G @ colour
                out.append(np.outer(g, g) * K[np.ix_(owners, owners)])
        out = [self._mapped(C, both=True) for C in out]
        return out if parts else sum(out)

    def pattern_noise(self, radiance: np.ndarray) -> np.ndarray:
        """U (R, 3 patterns) with U U^T the covariance of an error of unit variance per channel that
        every sample of a pattern shares (one draw per pattern), through each residual's derivative
        by its target sample, for a fit to estimate its variance from the residuals
        (solve.shared_variance)."""
        G = -self.objective.sample_derivatives(self.samples(radiance))
        one_hot = self.owner[self.objective.owners][:, None] == np.arange(len(self.patterns))
        return self._mapped((one_hot[:, :, None] * G[:, None, :]).reshape(len(G), -1))

    def jpeg_shared(self, radiance: np.ndarray) -> list[np.ndarray]:
        """Per JPEG plane (as noise_components' parts after the first; none without the block model),
        the covariance (R, R) of one error per pattern that all its samples share, of the variance
        the model gives one of its samples there (their mean): what a JPEG's blocks err the same way
        over a whole glow (benchmarks/results/jpeg_error_parts.md), which the model's independent
        blocks leave out and which the residuals cannot show (the glow's lamp absorbs it)."""
        if self.jpeg_error is None:
            return []
        samples = self.samples(radiance)
        G = -self.objective.sample_derivatives(samples)
        owners = self.objective.owners
        pattern = self.owner
        out = []
        for colour, K in self.jpeg_error:
            per_sample = np.diag(K)
            mean = np.bincount(pattern, per_sample) / np.bincount(pattern)
            g = (G @ colour) * np.sqrt(JPEG_PATTERN_SHARED * mean[pattern[owners]])
            out.append(self._mapped(_shared(g[:, None], pattern[owners]), both=True))
        return out

    def misfit(self, residuals: np.ndarray, covariance: np.ndarray, parameters: int) -> tuple[float, float]:
        """How far the residuals at a fit are from what the target's error explains: (chi-square per
        degree of freedom, the most that counts as explained). Chi-square is r^T C^-1 r over the
        residuals the error reaches (a clipped sample's one-sided residual at its bound reaches none),
        with (those residuals - parameters) degrees of freedom; the limit is MISFIT_SIGMA of that
        distribution above its mean. A float target with less noise than 8-bit quantisation adds (a
        clean render) has the model's own precision for a floor, not an error model to test against,
        and the "filter" JPEG model has none: (0, inf) there. A noisier float target (a path tracer's
        samples, a scanned plate) is tested as an 8-bit one is: a path-traced street whose fit was
        within its threshold with every lamp 12-15% off had a chi-square of 6.7 per degree of freedom."""
        if (self.target.hdr and self.target.noise < NOISE_FLOOR["ldr"]) or self.jpeg_model == "filter":
            return 0.0, float("inf")
        seen = np.diag(covariance) > 0
        dof = int(seen.sum()) - parameters
        if dof < 1:
            return 0.0, float("inf")
        C = covariance[np.ix_(seen, seen)]
        r = residuals[seen]
        ridge = 1e-9 * float(np.mean(np.diag(C)))
        chi2 = float(r @ np.linalg.solve(C + ridge * np.eye(len(C)), r))
        limit = 1.0 + MISFIT_SIGMA * float(np.sqrt(2.0 / dof))
        return chi2 / dof, limit * (JPEG_UNMODELLED if self.jpeg_error is not None else 1.0)

    def linear_samples(self, values: np.ndarray) -> np.ndarray:
        """Per-pixel values (P, ...) at the samples, through the luma filter: a linear map, so the
        variable-projection start (scan.py) can sample the radiance's linear parts."""
        values = np.asarray(values)
        return (self._luma @ values.reshape(len(values), -1)).reshape(self._luma.shape[0], *values.shape[1:])

    # -- what counts as a fit ----------------------------------------------------------------------

    def threshold(self, step_error: float = 0.0) -> float:
        """The objective the target's noise and the step error explain: a fit above it does not fit.
        At the truth each term of the objective is a weighted mean over about three components (V and
        the chroma vector) of sigma^2 each, sigma the samples' noise: this allows three sigma in each."""
        if self.jpeg_model == "filter":
            return JPEG_GOOD_ENOUGH
        if self.jpeg_error is not None:
            # The objective the model's error leaves at the truth is the trace of the residuals'
            # covariance there; three sigma per component, as below, is nine times it.
            expected = float(np.trace(self._residual_noise(self.objective.target, step_error)))
            return 9.0 * expected
        floor = NOISE_FLOOR["hdr" if self.target.hdr else "ldr"]
        sigma = max(self.sample_noise, step_error, floor)
        return float((self.objective.alpha + self.objective.beta) * 3 * (3 * sigma) ** 2)

    def with_scattering(self, scattering: str) -> "Problem":
        """The same problem for a medium whose values are for `scattering` (scene.Medium)."""
        other = copy.copy(self)
        other.scene = dataclasses.replace(self.scene, medium=self.scene.medium.with_scattering(scattering))
        return other

    def with_medium(self, medium) -> "Problem":
        """The same problem for another medium of the same box (a height fog's falloff, fit/height.py)."""
        other = copy.copy(self)
        other.scene = dataclasses.replace(self.scene, medium=medium)
        return other

    def with_single_scattering(self) -> "Problem":
        """The same problem with the fit's scattering setting single (fit/height.py: height fog is
        fitted with single scattering only)."""
        other = copy.copy(self)
        other.settings = dataclasses.replace(self.settings, scattering="single")
        return other

    def space(self, emission_scales: dict[str, float] | None = None) -> ParameterSpace:
        """The fit's parameters at the stage's values (params.ParameterSpace), L_m at ambient_scale."""
        return ParameterSpace.build(self.scene, self.fit_lights, ambient_scale=self.ambient_scale(),
                                    emission_scales=emission_scales)

    def ambient_scale(self) -> float:
        """L_m's working scale: 1% of the target's mean linear brightness at the samples."""
        return max(float(display_decode(self.objective.target, self.colour_choice).mean()) * 1e-2, 1e-6)
