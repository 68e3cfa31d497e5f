"""Transport between the grid's cells: the point kernel of a homogeneous medium, integrated over cells.

A source of radiance per unit length j(x') (isotropic, per steradian) inside a homogeneous medium of
extinction sigma_t gives at x the fluence

    phi(x) = integral j(x') exp(-sigma_t r) / r^2 dV',     r = |x - x'|,

and the vector flux towards the sources F(x) = integral j(x') u exp(-sigma_t r) / r^2 dV', with
u = (x' - x) / r, the unit direction from x to the source (so that a surface of normal n at x
receives, in the P1 approximation, the irradiance phi / 4 + n.F / 2). Light that leaves the box does
not come back, and the box is convex: the exponential is the whole transmittance between two points
of the grid. No geometry occludes it (transport.py says what that leaves out).

On the grid, with j constant over each cell, phi at cell centre a is sum_b W0[a - b] j_b with

    W0[D] = integral over the cell at offset D of exp(-sigma_t r) / r^2 dV'     (and W1 with u),

a convolution, applied by FFT (zero-padded to at least 2n - 1 per axis, so no cell sees another
through the wrap-around). The cell integrals: the target's own cell in closed form along each
direction (integral dOmega (1 - exp(-sigma_t R(Omega))) / sigma_t, R the distance to the cell's
boundary, over a Fibonacci set of directions), its neighbours up to two cells away by 4^3-point
Gauss-Legendre, up to six away by 2^3 points, and the rest by the midpoint rule, whose error there
is below 0.2% (h^2 / (12 r^2)).
"""

from __future__ import annotations

import os

import numpy as np
from scipy import fft

from ..emitters import fibonacci_sphere
from .grid import Grid

SELF_DIRECTIONS = 4096       # directions of the own cell's radial integral
NEAR, MIDDLE = 2, 6          # index distances (max norm) up to which 4^3 and 2^3 Gauss points are used
WORKERS = max(1, min(4, len(os.sched_getaffinity(0))))   # FFT threads: the CPUs this process may use


def _gauss(order: int) -> tuple[np.ndarray, np.ndarray]:
    x, w = np.polynomial.legendre.leggauss(order)
    return x / 2, w / 2          # on [-1/2, 1/2], weights summing to 1


def _integrand(offsets: np.ndarray, sigma_t: float) -> tuple[np.ndarray, np.ndarray]:
    """exp(-sigma_t r) / r^2 and its product with u at world offsets (..., 3) from the target."""
    r = np.linalg.norm(offsets, axis=-1)
    scalar = np.exp(-sigma_t * r) / (r * r)
    return scalar, scalar[..., None] * offsets / r[..., None]


def own_cell(edges: np.ndarray, sigma_t: float) -> float:
    """integral over a parallelepiped of edges `edges` (columns), centred on the target, of
    exp(-sigma_t r) / r^2 dV: sum over directions of (1 - exp(-sigma_t R)) / sigma_t (R for sigma_t 0)."""
    directions = fibonacci_sphere(SELF_DIRECTIONS)
    local = directions @ np.linalg.inv(edges).T
    R = 0.5 / np.abs(local).max(axis=1)
    radial = R if sigma_t <= 0 else -np.expm1(-sigma_t * R) / sigma_t
    return float(4.0 * np.pi * radial.mean())


def cell_kernels(grid: Grid, sigma_t: float) -> tuple[np.ndarray, np.ndarray]:
    """W0 (2n-1 per axis) and W1 (..., 3) for every index offset, centred at index n - 1.

    The convolution indexes its kernel by target minus source, D = a - b: the source cell lies at
    -D from the target, so the kernel is integrated over the cell at -D (W1 towards it)."""
    E, V = grid.edges, grid.volume
    axes = [np.arange(-(n - 1), n) for n in grid.shape]
    D = -np.stack(np.meshgrid(*axes, indexing="ij"), -1).astype(np.float64)
    centre = tuple(n - 1 for n in grid.shape)
    with np.errstate(divide="ignore", invalid="ignore"):
        W0, W1 = _integrand(D @ E.T, sigma_t)
    W0, W1 = W0 * V, W1 * V
    reach = np.abs(D).max(axis=-1)
    for order, lower, upper in ((4, 1, NEAR), (2, NEAR + 1, MIDDLE)):
        pick = (reach >= lower) & (reach <= upper)
        if not pick.any():
            continue
        x, w = _gauss(order)
        nodes = np.stack(np.meshgrid(x, x, x, indexing="ij"), -1).reshape(-1, 3)
        weights = np.einsum("i,j,k->ijk", w, w, w).reshape(-1)
        points = (D[pick][:, None, :] + nodes[None]) @ E.T
        s, v = _integrand(points, sigma_t)
        W0[pick] = V * s @ weights
        W1[pick] = V * np.einsum("pnk,n->pk", v, weights)
    W0[centre] = own_cell(E, sigma_t)
    W1[centre] = 0.0
    return W0, W1


class Convolution:
    """W0 and W1 of one sigma_t on one grid, applied by FFT to stacks of fields (R, nx, ny, nz)."""

    def __init__(self, grid: Grid, sigma_t: float, workers: int = WORKERS):
        self.grid, self.sigma_t, self.workers = grid, float(sigma_t), workers
        self.shape = grid.shape
        self.size = tuple(fft.next_fast_len(2 * n - 1, real=True) for n in grid.shape)
        W0, W1 = cell_kernels(grid, sigma_t)
        axes = (0, 1, 2)
        self.K0 = fft.rfftn(W0.astype(np.float32), self.size, axes=axes, workers=workers)
        self.K1 = np.stack([fft.rfftn(W1[..., k].astype(np.float32), self.size, axes=axes, workers=workers)
                            for k in range(3)])
        self._crop = tuple(slice(n - 1, 2 * n - 1) for n in grid.shape)

    # The transforms one axis at a time, pruned: a field fills only the first n of the 2n - 1 (or
    # more) padded points per axis, and only n of the convolution's points are kept, so each axis
    # transforms only the lines that are not all zero (forward) or that are kept (back): rfftn's and
    # irfftn's numbers to float32 rounding (1e-7-5e-7 of the largest), 13-59% less time on the
    # examples' grids (benchmarks/results/multiple.md, stop 36).

    def spectrum(self, fields: np.ndarray) -> np.ndarray:
        """The FFT of fields (..., nx, ny, nz)."""
        (X, Y, Z), w = self.size, self.workers
        spectrum = fft.rfft(np.asarray(fields, np.float32), Z, axis=-1, workers=w)
        return fft.fft(fft.fft(spectrum, Y, axis=-2, workers=w), X, axis=-3, workers=w)

    def _back(self, spectrum: np.ndarray) -> np.ndarray:
        (cx, cy, cz), w = self._crop, self.workers
        lines = fft.ifft(spectrum, axis=-3, workers=w)[..., cx, :, :]
        lines = fft.ifft(lines, axis=-2, workers=w)[..., cy, :]
        return fft.irfft(lines, self.size[2], axis=-1, workers=w)[..., cz]

    def fluence(self, sources: np.ndarray, dipoles: np.ndarray | None = None) -> np.ndarray:
        """phi from isotropic sources' spectrum (..., spectrum), and optionally dipole sources'
        (3, ..., spectrum) whose emission is d.w (w the direction of travel, away from the source):
        their fluence is -d . (W1 * ...), W1 pointing towards the source."""
        total = sources * self.K0
        if dipoles is not None:
            for k in range(3):
                total = total - dipoles[k] * self.K1[k]
        return self._back(total)

    def flux(self, sources: np.ndarray) -> np.ndarray:
        """F, towards the sources, from isotropic sources' spectrum: (3, ..., nx, ny, nz)."""
        return np.stack([self._back(sources * self.K1[k]) for k in range(3)])
