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
from scipy.interpolate import CubicHermiteSpline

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
    spline: CubicHermiteSpline

    @classmethod
    def build(cls, parts: Parts, scale: float) -> "SigmaTable":
        u = np.arcsinh(parts.sigma / scale)
        slope = parts.slope * (scale * np.cosh(u))[:, None]           # dA/du = dA/dsigma dsigma/du
        return cls(scale, float(parts.sigma[-1]), CubicHermiteSpline(u, parts.table, slope, axis=2))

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
    with every node, `table` from tabulated parts (Renderer.decompose with a sigma_grid)."""

    def __init__(self, parts: Parts, sigma_scale: float = 0.01):
        self.mode = "exact" if parts.table is None else "table"
        sums = parts.nodes if parts.table is None else parts.table
        # Lights that add nothing to any sample are left out of the trials.
        contributes = (np.abs(parts.surface).sum(axis=(0, 2)) > 0) | (np.abs(sums).sum(axis=(0, 2, 3)) > 0)
        self.active = np.flatnonzero(contributes)
        if len(self.active) < parts.surface.shape[1]:
            parts = parts.lights(self.active)
        self.parts = parts
        self.table = SigmaTable.build(parts, sigma_scale) if self.mode == "table" else None

    def inscatter_sums(self, sigma_t: float) -> np.ndarray:
        if self.table is not None:
            return self.table(sigma_t)
        p = self.parts
        return np.einsum("plkc,plk->plc", p.nodes, np.exp(-sigma_t * p.node_path))

    def inscatter_slope(self, sigma_t: float) -> np.ndarray:
        if self.table is not None:
            return self.table.slope(sigma_t)
        p = self.parts
        return -np.einsum("plkc,plk->plc", p.nodes, p.node_path * np.exp(-sigma_t * p.node_path))

    def jacobian(self, medium: Medium | None, lights: tuple[Light, ...], fitted: tuple[int, ...]) -> np.ndarray:
        """d radiance / d (sigma_t, rho, L_m, then per light of `fitted` (scene indices) its emission
        R, G, B): (P, 3, 3 + 3 len(fitted)). The radiance is linear in all but sigma_t (module docstring)."""
        p = self.parts
        sigma_t, rho, L_m = (medium.extinction, medium.albedo, medium.ambient) if medium else (0.0, 0.0, 0.0)
        intensity = np.array([lights[i].radiant_intensity for i in self.active]).reshape(-1, 3)      # (L, 3)
        decay = np.exp(-sigma_t * p.surface_path)[..., None]                                     # (P, L, 1)
        surface = p.surface * decay
        sums, slope = self.inscatter_sums(sigma_t), self.inscatter_slope(sigma_t)
        fog_decay = np.exp(-sigma_t * p.path_in_fog)
        J = np.zeros((len(p.path_in_fog), 3, 3 + 3 * len(fitted)))
        d_sigma = -p.surface_path[..., None] * surface + rho * (sums + sigma_t * slope)
        J[:, :, 0] = np.einsum("plc,lc->pc", d_sigma, intensity) + (rho * L_m * p.path_in_fog * fog_decay)[:, None]
        J[:, :, 1] = np.einsum("plc,lc->pc", sigma_t * sums, intensity) + (L_m * (1.0 - fog_decay))[:, None]
        J[:, :, 2] = (rho * (1.0 - fog_decay))[:, None]
        per_unit = surface + rho * sigma_t * sums                                                 # (P, L, 3)
        column = {int(i): k for k, i in enumerate(self.active)}
        for a, i in enumerate(fitted):
            if i in column:
                for c in range(3):
                    J[:, c, 3 + 3 * a + c] = lights[i].geometry_factor * per_unit[:, column[i], c]
        return J

    def radiance(self, medium: Medium | None, lights: tuple[Light, ...]) -> np.ndarray:
        p = self.parts
        sigma_t, rho, L_m = (medium.extinction, medium.albedo, medium.ambient) if medium else (0.0, 0.0, 0.0)
        intensity = np.array([lights[i].radiant_intensity for i in self.active])        # (L, 3)
        surface = p.surface * np.exp(-sigma_t * p.surface_path)[..., None]            # (P, L, 3)
        total = surface if sigma_t == 0 else surface + rho * sigma_t * self.inscatter_sums(sigma_t)
        L = np.einsum("plc,lc->pc", total, intensity)
        return L + (rho * L_m * (1.0 - np.exp(-sigma_t * p.path_in_fog)))[:, None]
