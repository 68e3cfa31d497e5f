"""Trials that cost only what the objective reads.

For a homogeneous medium the march of shaders/march.glsl is, at every pixel (render.Parts):

    L = sum_l I_l [rho sigma_t A_l(sigma_t) + S_l exp(-sigma_t tau_l)] + rho L_m (1 - exp(-sigma_t D))
    A_l(sigma_t) = sum_k c_lk exp(-sigma_t tau_lk)

linear in each light's emission, in rho and in L_m; only sigma_t enters through the sums A_l.
The GL ray caster computes the parts once per fit (geometry, shadows and visibility included);
then a trial is a few numpy operations. Two ways to evaluate A_l:

- "exact": the sums themselves, float64: the same quadrature as the ray caster, to its float32 precision.
- "table": A_l and its derivative tabulated once, by the GL march itself, on a grid of sigma_t
  (uniform in asinh(sigma_t / s), the same map the fit uses) and interpolated with a cubic Hermite
  spline: no exponentials in the trial at all, and no per-node read-back.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import scipy   # its submodules load on first use: commands that end early start without them

from ..render import TABLE_SIZE, Parts
from ..scene import Light, Medium


def sigma_grid(upper: float, scale: float, size: int = TABLE_SIZE) -> np.ndarray:
    """The table's sigma_t values: uniform in asinh(sigma_t / scale) over [0, upper]."""
    return scale * np.sinh(np.linspace(0.0, np.arcsinh(upper / scale), size))


@dataclasses.dataclass
class SigmaTable:
    """A_l(sigma_t) for all pixels and lights: a cubic Hermite spline through the tabulated sums and
    their derivatives (both from the GPU), in u = asinh(sigma_t / scale): C1, fourth order, and
    nothing to solve."""

    scale: float
    upper: float
    spline: scipy.interpolate.CubicHermiteSpline

    @classmethod
    def build(cls, sigma: np.ndarray, table: np.ndarray, slope: np.ndarray, scale: float) -> "SigmaTable":
        """From A (P, L, J, 3) and dA/dsigma_t at the grid `sigma` (J,)."""
        u = np.arcsinh(sigma / scale)
        slope = slope * (scale * np.cosh(u))[:, None]                  # dA/du = dA/dsigma dsigma/du
        # The grid's axis first and contiguous, where scipy works on it: given axis=2 it makes the
        # same coefficients (bit for bit) through strided copies, 3-4 times slower (0.14-0.19 s
        # against 0.03-0.05 s for 1500 pixels, 3 lights; 1.06 against 0.30 s at the street's 15220 pixels);
        # a height-fog fit builds one per falloff tried.
        table, slope = (np.ascontiguousarray(np.moveaxis(a, 2, 0)) for a in (table, slope))
        return cls(scale, float(sigma[-1]), scipy.interpolate.CubicHermiteSpline(u, table, slope, axis=0))

    def __call__(self, sigma_t: float) -> np.ndarray:
        # Beyond the grid (the fit's upper bound) the sums stay at the edge.
        return self.spline(np.arcsinh(min(sigma_t, self.upper) / self.scale))

    def slope(self, sigma_t: float) -> np.ndarray:
        """dA/dsigma_t (zero beyond the grid, where the sums stay at the edge)."""
        if sigma_t > self.upper:
            return np.zeros_like(self(sigma_t))
        u = np.arcsinh(sigma_t / self.scale)
        return self.spline(u, 1) / (self.scale * np.cosh(u))


class Trials:
    """Radiance at the decomposed pixels for any fitted values, without the GPU: `exact` from parts
    with every node, `table` from tabulated parts (Renderer.decompose with a sigma_grid).

    The parts are per emitter (usdfog/emitters.py: an area light's cells, a dome's directions); the
    surfaces stay so (each cell its own light path), the in-scatter sums are added up per scene light
    (`per_light`), so that a dome's 64 directions cost a trial one spline, not 64."""

    def __init__(self, parts: Parts, sigma_scale: float = 0.01):
        self.mode = "exact" if parts.table is None else "table"
        sums = parts.nodes if parts.table is None else parts.table
        # Emitters that add nothing to any sample are left out of the trials.
        contributes = (np.abs(parts.surface).sum(axis=(0, 2)) > 0) | (np.abs(sums).sum(axis=(0, 2, 3)) > 0)
        keep = np.flatnonzero(contributes)
        if len(keep) < parts.surface.shape[1]:
            parts = parts.lights(keep)
        self.parts = parts
        self.active = np.unique(parts.owner)          # the scene lights that add to some sample
        # per_light's weights: emitter e adds share[e] of scene light owner[e]'s radiant intensity
        self._gather = (parts.owner[None, :] == self.active[:, None]) * parts.share[None, :]   # (L, E)
        self.table = None
        if self.mode == "table":
            self.table = SigmaTable.build(parts.sigma, self.per_light(parts.table), self.per_light(parts.slope),
                                          sigma_scale)
        # The indirect light for media that trace multiple scattering (indirect/stencil.py): radiance
        # per unit of each scene light's radiant intensity near the stencil's centre; set by the fit.
        self.stencil = None

    def per_light(self, per_emitter: np.ndarray) -> np.ndarray:
        """(P, E, ...) per unit of each emitter's intensity -> (P, L, ...) per unit of each active
        scene light's radiant intensity."""
        return np.moveaxis(np.tensordot(self._gather, per_emitter, axes=([1], [1])), 0, 1)

    def inscatter_sums(self, sigma_t: float) -> np.ndarray:
        """A_l(sigma_t) per active scene light: (P, L, 3)."""
        if self.table is not None:
            return self.table(sigma_t)
        p = self.parts
        return self.per_light(np.einsum("plkc,plk->plc", p.nodes, np.exp(-sigma_t * p.node_path)))

    def inscatter_slope(self, sigma_t: float) -> np.ndarray:
        if self.table is not None:
            return self.table.slope(sigma_t)
        p = self.parts
        return -self.per_light(np.einsum("plkc,plk->plc", p.nodes, p.node_path * np.exp(-sigma_t * p.node_path)))

    def radiance_and_jacobian(self, medium: Medium | None, lights: tuple[Light, ...],
                              fitted: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
        """`radiance` and d radiance / d (sigma_t, rho, L_m, then per light of `fitted` (scene indices)
        its emission R, G, B): (P, 3, 3 + 3 len(fitted)), from the terms they share. The radiance is
        linear in all but sigma_t (module docstring)."""
        p = self.parts
        sigma_t, rho, L_m = (medium.extinction, medium.albedo, medium.ambient_term) if medium else (0.0, 0.0, 0.0)
        emitted, intensity = self._intensities(lights)                                           # (E, 3), (L, 3)
        surface = p.surface * np.exp(-sigma_t * p.surface_path)[..., None]                       # (P, E, 3)
        sums, slope = self.inscatter_sums(sigma_t), self.inscatter_slope(sigma_t)                # (P, L, 3)
        fog_decay = np.exp(-sigma_t * p.path_in_fog)
        J = np.zeros((len(p.path_in_fog), 3, 3 + 3 * len(fitted)))
        J[:, :, 0] = (np.einsum("plc,lc->pc", -p.surface_path[..., None] * surface, emitted)
                      + np.einsum("plc,lc->pc", rho * (sums + sigma_t * slope), intensity)
                      + (rho * L_m * p.path_in_fog * fog_decay)[:, None])
        J[:, :, 1] = np.einsum("plc,lc->pc", sigma_t * sums, intensity) + (L_m * (1.0 - fog_decay))[:, None]
        if not (medium is not None and medium.multiple):
            J[:, :, 2] = (rho * (1.0 - fog_decay))[:, None]
        per_unit = self.per_light(surface) + rho * sigma_t * sums                                # (P, L, 3)
        column = {int(i): k for k, i in enumerate(self.active)}
        for a, i in enumerate(fitted):
            if i in column:
                for c in range(3):
                    J[:, c, 3 + 3 * a + c] = lights[i].geometry_factor * per_unit[:, column[i], c]
        radiance = self._radiance(surface, emitted, sums, intensity, sigma_t, rho, L_m)
        indirect = self._indirect(medium)
        if indirect is not None:
            unit, d_sigma, d_rho = indirect                                                      # (P, scene lights, 3)
            scene_intensity = np.array([l.radiant_intensity for l in lights]).reshape(-1, 3)
            radiance += np.einsum("plc,lc->pc", unit, scene_intensity)
            J[:, :, 0] += np.einsum("plc,lc->pc", d_sigma, scene_intensity)
            J[:, :, 1] += np.einsum("plc,lc->pc", d_rho, scene_intensity)
            for a, i in enumerate(fitted):
                for c in range(3):
                    J[:, c, 3 + 3 * a + c] += lights[i].geometry_factor * unit[:, i, c]
        return radiance, J

    def _indirect(self, medium: Medium | None, derivatives: bool = True):
        """The stencil's radiance per unit intensity (and its derivatives), for a medium that traces
        multiple scattering (None otherwise, or without fog)."""
        if self.stencil is None or medium is None or not medium.multiple or medium.extinction <= 0:
            return None
        return self.stencil(medium.extinction, medium.albedo, derivatives)

    def _intensities(self, lights: tuple[Light, ...]) -> tuple[np.ndarray, np.ndarray]:
        """The radiant intensities for the scene's `lights` of each emitter (E, 3) and of each
        active light (L, 3)."""
        p = self.parts
        per_light = np.array([l.radiant_intensity for l in lights]).reshape(-1, 3)
        return p.share[:, None] * per_light[p.owner], per_light[self.active]

    def radiance(self, medium: Medium | None, lights: tuple[Light, ...]) -> np.ndarray:
        p = self.parts
        sigma_t, rho, L_m = (medium.extinction, medium.albedo, medium.ambient_term) if medium else (0.0, 0.0, 0.0)
        emitted, intensity = self._intensities(lights)
        surface = p.surface * np.exp(-sigma_t * p.surface_path)[..., None]            # (P, E, 3)
        sums = self.inscatter_sums(sigma_t) if sigma_t != 0 else None
        radiance = self._radiance(surface, emitted, sums, intensity, sigma_t, rho, L_m)
        indirect = self._indirect(medium, derivatives=False)
        if indirect is not None:
            scene_intensity = np.array([l.radiant_intensity for l in lights]).reshape(-1, 3)
            radiance += np.einsum("plc,lc->pc", indirect, scene_intensity)
        return radiance

    def _radiance(self, surface, emitted, sums, intensity, sigma_t, rho, L_m) -> np.ndarray:
        L = np.einsum("plc,lc->pc", surface, emitted)
        if sigma_t != 0:
            L += np.einsum("plc,lc->pc", rho * sigma_t * sums, intensity)
        return L + (rho * L_m * (1.0 - np.exp(-sigma_t * self.parts.path_in_fog)))[:, None]
