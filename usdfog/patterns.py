"""Control patterns as plain data, and the sample points they produce.

Coordinates are pixels of their own image: x to the right, y down, origin at the top-left corner of
the top-left pixel. A pattern's scene-image and target-image samples correspond one to one.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

KINDS = ("glow", "fog", "ray")
OBJECTIVES = ("auto", "hsv", "rgb")     # usdfog:fit:objective (schemas/schema.usda says what each compares)
SCATTERING_MODELS = ("auto", "single", "multiple")     # usdfog:fit:scattering (likewise)


@dataclasses.dataclass(frozen=True)
class Pattern:
    path: str                               # the FogControlPattern prim
    kind: str                               # "glow" | "fog" | "ray"
    scene_start: tuple[float, float]        # ray: the light's projected position, filled in by the fit
    scene_end: tuple[float, float]
    target_start: tuple[float, float]
    target_end: tuple[float, float]
    rings: int                              # defaults: the schema's fallbacks (usd/read.py reads them)
    samples: int
    weight: float
    light: str | None = None                # ray: the light prim it starts from

    @property
    def name(self) -> str:
        return self.path.rsplit("/", 1)[-1]


@dataclasses.dataclass(frozen=True)
class FitSettings:
    path: str                               # the FogFitSettings prim
    target: str | None                      # resolved absolute path of the target image
    target_colorspace: str = ""
    camera: str | None = None
    scene_resolution: tuple[int, int] | None = None
    alpha: float = 1.0
    beta: float = 1.0
    objective: str = "auto"                 # a key of OBJECTIVES
    scattering: str = "single"              # a key of SCATTERING_MODELS (the schema's fallback)
    lights: tuple[str, ...] = ()            # empty: every light
    patterns: tuple[Pattern, ...] = ()


def with_ray_starts(settings: FitSettings, scene) -> FitSettings:
    """`settings` with each ray pattern's scene start the light's projected pixel in the scene image
    (camera.light_pixel, as the fit puts it there), or None where the light has no pixel (not a light
    `scene` renders, no position, behind the camera): what `pattern list` shows."""
    from . import camera as cam

    size = settings.scene_resolution or cam.default_resolution(scene.camera)
    lights = {l.path: l for l in scene.lights}
    def start(p: Pattern):
        if p.kind != "ray":
            return p
        light = lights.get(p.light)
        pixel = cam.light_pixel(scene.camera, *size, light)[0] if light is not None else None
        return dataclasses.replace(p, scene_start=pixel)
    return dataclasses.replace(settings, patterns=tuple(start(p) for p in settings.patterns))


def _line(start, end, count: int) -> np.ndarray:
    f = np.linspace(0.0, 1.0, count) if count > 1 else np.array([0.5])
    return np.asarray(start, float) + f[:, None] * (np.asarray(end, float) - np.asarray(start, float))


def _circles(centre, edge, rings: int, samples: int) -> np.ndarray:
    """`rings` circles out to radius |edge - centre|, `samples` points each, starting towards `edge`."""
    centre, edge = np.asarray(centre, float), np.asarray(edge, float)
    radius = float(np.linalg.norm(edge - centre))
    start = math.atan2(edge[1] - centre[1], edge[0] - centre[0])
    radii = radius * np.arange(1, rings + 1) / rings
    angles = start + 2.0 * np.pi * np.arange(samples) / samples
    r, a = np.meshgrid(radii, angles, indexing="ij")
    return centre + np.stack([r.ravel() * np.cos(a.ravel()), r.ravel() * np.sin(a.ravel())], axis=1)


def sample_points(pattern: Pattern) -> tuple[np.ndarray, np.ndarray]:
    """(scene points, target points), each (N, 2), in corresponding order."""
    if pattern.kind == "glow":
        return (_circles(pattern.scene_start, pattern.scene_end, pattern.rings, pattern.samples),
                _circles(pattern.target_start, pattern.target_end, pattern.rings, pattern.samples))
    return (_line(pattern.scene_start, pattern.scene_end, pattern.samples),
            _line(pattern.target_start, pattern.target_end, pattern.samples))


def inside(points: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Whether continuous pixel positions can be sampled bilinearly (between pixel centres or on the
    edge pixels' outer halves, which clamp)."""
    w, h = size
    return (points[:, 0] >= 0) & (points[:, 0] <= w) & (points[:, 1] >= 0) & (points[:, 1] <= h)


def bilinear_taps(points: np.ndarray, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """The 4 integer pixels (N, 4, 2) around each point and their weights (N, 4).

    Pixel (i, j) has its centre at (i + 0.5, j + 0.5); positions beyond the outer centres clamp.
    """
    w, h = size
    u = np.clip(points[:, 0] - 0.5, 0.0, w - 1.0)
    v = np.clip(points[:, 1] - 0.5, 0.0, h - 1.0)
    i0 = np.minimum(np.floor(u).astype(np.int64), max(w - 2, 0))
    j0 = np.minimum(np.floor(v).astype(np.int64), max(h - 2, 0))
    fu, fv = u - i0, v - j0
    i1, j1 = np.minimum(i0 + 1, w - 1), np.minimum(j0 + 1, h - 1)
    taps = np.stack([np.stack([i0, j0], 1), np.stack([i1, j0], 1), np.stack([i0, j1], 1), np.stack([i1, j1], 1)], 1)
    weights = np.stack([(1 - fu) * (1 - fv), fu * (1 - fv), (1 - fu) * fv, fu * fv], 1)
    return taps, weights


# Filters applied to both sides alike, binomial kernels of an even order n ((n+1) x (n+1) pixels):
# - JPEG targets: luma through order 2, chroma through order 4. JPEG quantises chroma coarsely, in
#   8x8 blocks of a plane often kept at half resolution (4:2:0); without the filter those errors
#   around the glows pull the fit along the albedo-intensity valley. (Emulating the 4:2:0
#   resampling itself was tried: it removed little, the quantisation dominates.) Luma is BT.601's,
#   as JPEG's YCbCr uses.
# - Noisy targets (grain, sensor noise): luma and chroma through the order that brings the
#   estimated noise down to NOISE_GOAL: an order-n kernel keeps 1/sqrt(pi n) of white noise.
BT601 = np.array([0.299, 0.587, 0.114])
JPEG_ORDERS = (2, 4)
NOISE_GOAL = 0.25 / 255      # per-sample noise the filter aims for: a quarter of an 8-bit step
MAX_ORDER = 8


def filter_orders(noise: float, jpeg: bool) -> tuple[int, int]:
    """(luma, chroma) binomial orders for a target with this estimated noise (0: bilinear only)."""
    ratio = noise / NOISE_GOAL
    order = 0 if ratio <= 1 else min(MAX_ORDER, 2 * int(np.ceil(ratio ** 2 / np.pi / 2)))
    luma, chroma = JPEG_ORDERS if jpeg else (0, 0)
    return max(luma, order), max(chroma, order)


def binomial(order: int, size: int) -> list[tuple[tuple[int, int], float]]:
    """A 2D binomial kernel of `order` as (offset, weight) pairs on the (size+1)^2 offsets of a
    kernel of order `size` (zero weight outside its own), so kernels can share their taps."""
    row = {k - order // 2: math.comb(order, k) / 2.0 ** order for k in range(order + 1)}
    half = size // 2
    return [((dx, dy), row.get(dx, 0.0) * row.get(dy, 0.0)) for dy in range(-half, half + 1)
            for dx in range(-half, half + 1)]


def filter_taps(points: np.ndarray, size: tuple[int, int], stencil) -> tuple[np.ndarray, np.ndarray]:
    """Integer pixels (N, K, 2) and weights (N, K) of bilinear sampling at `points`, through a
    stencil of (offset, weight) pairs (offsets in pixels)."""
    taps, weights = [], []
    for (dx, dy), w in stencil:
        t, k = bilinear_taps(points + (dx, dy), size)
        taps.append(t)
        weights.append(k * w)
    return np.concatenate(taps, axis=1), np.concatenate(weights, axis=1)


@dataclasses.dataclass(frozen=True)
class Sampler:
    """Bilinear samples at fixed points of an image, optionally through binomial filters (above).
    `taps` (N, K, 2) are the pixels it reads; `luma` and `chroma` weigh them (N, K)."""

    taps: np.ndarray
    luma: np.ndarray
    chroma: np.ndarray | None    # None: one filter for the whole colour

    @classmethod
    def build(cls, points: np.ndarray, size: tuple[int, int], orders: tuple[int, int] = (0, 0)) -> "Sampler":
        luma_order, chroma_order = orders
        widest = max(orders)
        taps, luma = filter_taps(points, size, binomial(luma_order, widest))
        if luma_order == chroma_order:
            return cls(taps, luma, None)
        _, chroma = filter_taps(points, size, binomial(chroma_order, widest))
        return cls(taps, luma, chroma)

    def apply(self, values: np.ndarray) -> np.ndarray:
        """Combine tap values (N, K, 3, ...): the chroma-weighted colour with the luma-weighted luma
        (a linear map, so it applies to derivatives too, trailing axes kept)."""
        luma = np.einsum("nk,nkc...->nc...", self.luma, values)
        if self.chroma is None:
            return luma
        chroma = np.einsum("nk,nkc...->nc...", self.chroma, values)
        return chroma + np.einsum("nc...,c->n...", luma - chroma, BT601)[:, None]

    def sample(self, image: np.ndarray) -> np.ndarray:
        return self.apply(image[self.taps[..., 1], self.taps[..., 0]])
