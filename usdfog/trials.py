"""Trials that cost only what the objective reads.

For a homogeneous medium the march of shaders/march.glsl is, at every pixel (render.Parts):

    L = sum_l I_l [rho sigma_t A_l(sigma_t) + S_l exp(-sigma_t tau_l)] + rho L_m (1 - exp(-sigma_t D))
    A_l(sigma_t) = sum_k c_lk exp(-sigma_t tau_lk)

linear in each light's emission, in rho and in L_m; only sigma_t enters through the sums A_l.
The GL ray caster computes the parts once per fit (geometry, shadows and visibility included);
then a trial is a few numpy operations. Two ways to evaluate A_l:

- "exact": the sums themselves, float64: the same quadrature as the ray caster, to its float32 precision.
- "table": A_l tabulated once on a grid of sigma_t (uniform in asinh(sigma_t / s), the same map the fit
  uses) and interpolated with a cubic spline: no exponentials in the trial at all.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.interpolate import CubicSpline

from .render import Parts
from .scene import Light, Medium


@dataclasses.dataclass
class SigmaTable:
    """A_l(sigma_t) for all pixels and lights on a grid of sigma_t, with a cubic spline through it."""

    scale: float
    upper: float
    spline: CubicSpline

    @classmethod
    def build(cls, parts: Parts, upper: float, scale: float, size: int = 48) -> "SigmaTable":
        grid = np.linspace(0.0, np.arcsinh(upper / scale), size)
        sigma = scale * np.sinh(grid)
        # float32 exponentials, summed in float64: the table is built once and read thousands of times.
        p, l, n, _ = parts.nodes.shape
        channels = [np.ascontiguousarray(parts.nodes[..., c].reshape(p * l, n), dtype=np.float32) for c in range(3)]
        path = parts.node_path.reshape(p * l, n).astype(np.float32)
        values = np.empty((size, p * l, 3))
        for j, s in enumerate(sigma):
            weights = np.exp(np.float32(-s) * path)
            for c, nodes in enumerate(channels):
                values[j, :, c] = np.einsum("qn,qn->q", weights, nodes)
        return cls(scale, upper, CubicSpline(grid, values.reshape(size, p, l, 3), axis=0))

    def __call__(self, sigma_t: float) -> np.ndarray:
        return self.spline(np.arcsinh(min(sigma_t, self.upper) / self.scale))


class Trials:
    """Radiance at the decomposed pixels for any fitted values, without the GPU."""

    def __init__(self, parts: Parts, mode: str = "table", sigma_upper: float = 1.0, sigma_scale: float = 0.01,
                 size: int = 48):
        if mode not in ("exact", "table"):
            raise ValueError(f"unknown trial evaluation {mode!r}")
        self.parts, self.mode = parts, mode
        # Lights that add nothing to any sample are left out of the trials.
        contributes = (np.abs(parts.surface).sum(axis=(0, 2)) > 0) | (np.abs(parts.nodes).sum(axis=(0, 2, 3)) > 0)
        self.active = np.flatnonzero(contributes)
        if len(self.active) < parts.surface.shape[1]:
            self.parts = parts = Parts(parts.path_in_fog, parts.surface[:, self.active],
                                       parts.surface_path[:, self.active], parts.nodes[:, self.active],
                                       parts.node_path[:, self.active])
        self.table = SigmaTable.build(parts, sigma_upper, sigma_scale, size) if mode == "table" else None

    def inscatter_sums(self, sigma_t: float) -> np.ndarray:
        if self.table is not None and sigma_t <= self.table.upper:
            return self.table(sigma_t)
        p = self.parts
        return np.einsum("plkc,plk->plc", p.nodes, np.exp(-sigma_t * p.node_path))

    def radiance(self, medium: Medium | None, lights: tuple[Light, ...]) -> np.ndarray:
        p = self.parts
        sigma_t, rho, L_m = (medium.extinction, medium.albedo, medium.ambient) if medium else (0.0, 0.0, 0.0)
        intensity = np.array([lights[i].radiant_intensity for i in self.active])        # (L, 3)
        surface = p.surface * np.exp(-sigma_t * p.surface_path)[..., None]            # (P, L, 3)
        total = surface if sigma_t == 0 else surface + rho * sigma_t * self.inscatter_sums(sigma_t)
        L = np.einsum("plc,lc->pc", total, intensity)
        return L + (rho * L_m * (1.0 - np.exp(-sigma_t * p.path_in_fog)))[:, None]
