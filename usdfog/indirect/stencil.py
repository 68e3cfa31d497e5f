"""The indirect light at a fit's pixels for any extinction and albedo near a centre: what a trial reads.

A solve (transport.py) is exact in the albedo and costs an FFT per order; a trial must cost a few
numpy operations. So the radiance per unit of each light's radiant intensity is solved on a stencil,
`SIGMA_NODES` extinctions spaced by `SIGMA_STEP` in ln sigma_t around the centre by `RHO_NODES`
albedos (Chebyshev nodes over the centre +- `RHO_HALF`), and a trial interpolates it: a Lagrange
polynomial in ln sigma_t and in rho, with its derivatives for the Jacobian. The fit keeps its
trials inside the stencil and moves the centre to where it ended until that settles
(fit/solve.py), so that at the solution the model is the solve's to within its interpolation
error there, which is smallest at the centre.
"""

from __future__ import annotations

import numpy as np

SIGMA_NODES = 3
SIGMA_STEP = 0.25           # ln sigma_t between nodes: the stencil spans sigma_t x exp(+-0.25)
RHO_NODES = 4
RHO_HALF = 0.2              # albedos within this of the centre's
INSIDE = 0.6                # a fit that ends within this share of the half-width needs no new stencil


def _lagrange(nodes: np.ndarray, x: float) -> tuple[np.ndarray, np.ndarray]:
    """Lagrange basis values and their derivatives at x."""
    n = len(nodes)
    value, slope = np.ones(n), np.zeros(n)
    for j in range(n):
        others = np.delete(nodes, j)
        denominator = np.prod(nodes[j] - others)
        value[j] = np.prod(x - others) / denominator
        slope[j] = sum(np.prod(x - np.delete(others, m)) for m in range(n - 1)) / denominator
    return value, slope


class Stencil:
    """Radiance (pixels, lights, 3) per unit radiant intensity of each scene light, on the stencil
    around (sigma_t, rho) (module docstring)."""

    def __init__(self, indirect, receivers, sigma_t: float, rho: float):
        self.centre, self.indirect = (float(sigma_t), float(rho)), indirect
        self.u = np.log(sigma_t) + SIGMA_STEP * (np.arange(SIGMA_NODES) - (SIGMA_NODES - 1) / 2)
        lo, hi = max(0.0, rho - RHO_HALF), min(1.0, rho + RHO_HALF)
        if hi - lo < RHO_HALF:      # at a bound: the full width inwards
            lo, hi = (0.0, RHO_HALF) if lo == 0.0 else (1.0 - RHO_HALF, 1.0)
        k = np.arange(RHO_NODES)
        self.rho = (lo + hi) / 2 + (hi - lo) / 2 * np.cos((2 * k + 1) * np.pi / (2 * RHO_NODES))[::-1]
        self.bounds = (float(np.exp(self.u[0])), float(np.exp(self.u[-1])), float(lo), float(hi))
        self.solves = 0
        table = []
        for u in self.u:
            sigma = float(np.exp(u))
            orders = indirect.solve(sigma, float(self.rho.max()))
            self.solves += 1
            table.append(np.stack([receivers.radiance(orders.fields(float(r)), sigma, float(r)) for r in self.rho]))
        self.table = np.stack(table)          # (sigma nodes, rho nodes, pixels, lights, 3)

    def inside(self, sigma_t: float, rho: float) -> bool:
        """Whether (sigma_t, rho) lies well inside the stencil (INSIDE of the way from its centre to
        its edge), or on an edge that is the albedo's own bound: no need to move it."""
        half = SIGMA_STEP * (SIGMA_NODES - 1) / 2
        s0, s1, r0, r1 = self.bounds
        margin = (1.0 - INSIDE) * (r1 - r0) / 2
        rho_in = (r0 + margin <= rho or r0 == 0.0) and (rho <= r1 - margin or r1 == 1.0)
        return abs(np.log(max(sigma_t, 1e-30)) - self.u[len(self.u) // 2]) <= INSIDE * half and rho_in

    def __call__(self, sigma_t: float, rho: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The radiance and its derivatives in sigma_t and in rho at (sigma_t, rho)."""
        u = np.log(max(sigma_t, 1e-30))
        a, da = _lagrange(self.u, u)
        b, db = _lagrange(self.rho, rho)
        value = np.einsum("i,j,ijplc->plc", a, b, self.table)
        d_sigma = np.einsum("i,j,ijplc->plc", da, b, self.table) / max(sigma_t, 1e-30)
        d_rho = np.einsum("i,j,ijplc->plc", a, db, self.table)
        return value, d_sigma, d_rho

    def describe(self) -> str:
        s0, s1, r0, r1 = self.bounds
        return f"sigma_t {s0:.4g}-{s1:.4g} x albedo {r0:.3g}-{r1:.3g}"
