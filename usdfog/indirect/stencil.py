"""The indirect light at a fit's pixels for any extinction and albedo near a centre: what a trial reads.

A solve (transport.py) costs an FFT per order; a trial must cost a few numpy operations. Two facts
make that possible:

- **The albedo is exact.** The fields are a series in it, phi = sum_k rho^k psi_k plus a geometric
  tail (transport.Orders), and the radiance at the pixels is linear in the fields: rho times the
  fog's part along the view ray, plus the surfaces' (model.Receivers.parts). So a `Series` holds the
  radiance of each order, and a trial at any albedo up to the solve's `rho_max` sums them: no
  interpolation in rho. The orders are nearly dependent (one light's fluence spreading further each
  scattering), so they are compressed first: a truncated SVD keeps the `RANK` share of them (the
  street: 32 orders in 12 fields, singular values falling to 1e-6), and only those fields' radiance
  is computed.
- **Extinction is interpolated.** `SIGMA_NODES` series spaced by `SIGMA_STEP` in ln sigma_t around
  the centre, and a Lagrange polynomial in ln sigma_t between them, with its derivative for the
  Jacobian. The centres lie on a lattice (whole steps in ln sigma_t), so that a stencil moved by a
  step reuses the series of the nodes it shares with the last (model.py keeps them).

The fit keeps its trials inside the stencil (ln sigma_t within its nodes, rho up to `rho_max`) and
moves the centre to where it ended until that settles (fit/solve.py), so that at the solution the
model is the solve's to within the interpolation in sigma_t, which is smallest at the centre.
"""

from __future__ import annotations

import dataclasses

import numpy as np

SIGMA_NODES = 3
SIGMA_STEP = 0.25           # ln sigma_t between nodes: the stencil spans sigma_t x exp(+-0.25)
RHO_HEADROOM = 0.2          # a stencil's solves serve albedos up to its centre's plus this
RHO_SNAP = 0.05             # the albedo ceilings' lattice
INSIDE = 0.6                # a fit that ends within this share of the half-width needs no new stencil
RANK = 1e-6                 # the orders' singular values kept, relative to the largest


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


@dataclasses.dataclass(frozen=True)
class Series:
    """The radiance (pixels, lights, 3) per unit radiant intensity of each scene light at one
    sigma_t, as a function of the albedo (module docstring):

        L(rho) = sum_j p_j(rho) (rho V_j + S_j) + t(rho) (rho V_K + S_K) + sum_k rho^(k + 2) N_k

    p_j(rho) = sum_k rho^k C_kj the orders' polynomial in the compressed fields j, V_j and S_j
    their radiance's fog and surface parts, t the orders' geometric tail (per light and channel)
    times the last order's radiance V_K, S_K, and N_k the cores' closed-form orders (nearfield.py)."""

    rho_max: float
    coefficients: np.ndarray    # C (orders, fields)
    rows: np.ndarray            # (2 fields + core orders, pixels * lights * 3): V_j, then S_j, then N_k
    last: np.ndarray            # (2, pixels, lights, 3): V_K, S_K
    ratio: np.ndarray           # (lights, channels): the orders' last ratio (transport.Orders)

    @classmethod
    def of(cls, receivers, orders, sigma_t: float, rho_max: float) -> "Series":
        K = len(orders.psi)
        shapes = (orders.psi.shape[1:], orders.fog.shape[1:], orders.flux.shape[1:])
        X = np.concatenate([orders.psi.reshape(K, -1), orders.fog.reshape(K, -1), orders.flux.reshape(K, -1)], axis=1)
        # The SVD through the orders' Gram matrix (K x K): its eigenvalues are the squared singular
        # values, resolved in float64 well below RANK^2 of the largest.
        gram = X.astype(np.float64) @ X.T.astype(np.float64)
        eigenvalues, U = np.linalg.eigh(gram)
        eigenvalues, U = eigenvalues[::-1], U[:, ::-1]
        s = np.sqrt(np.clip(eigenvalues, 0.0, None))
        r = max(int(np.sum(s > RANK * s[0])), 1) if s[0] > 0 else 1
        fields = (U[:, :r] / np.maximum(s[:r], 1e-300)).T @ X                 # (r, M): V^T = S^-1 U^T X
        cut = np.cumsum([int(np.prod(shape)) for shape in shapes])
        phi, fog, flux = (part.reshape((r,) + shape) for part, shape in zip(np.split(fields, cut[:2], axis=1), shapes))
        V, S = receivers.parts(phi, fog, flux, sigma_t)                       # (r, P, L, 3) each
        C = U[:, :r] * s[:r]
        last = np.stack([np.tensordot(C[-1], V, axes=(0, 0)), np.tensordot(C[-1], S, axes=(0, 0))])
        cores = receivers.cores(sigma_t)
        # float32: a trial reads every row, and it is the memory it reads that it waits for.
        rows = np.concatenate([V.reshape(r, -1), S.reshape(r, -1), cores.reshape(len(cores), -1)]).astype(np.float32)
        return cls(float(rho_max), C, rows, last, np.asarray(orders.ratio, np.float64))

    def weights(self, rho: float) -> tuple[np.ndarray, np.ndarray]:
        """The rows' weights at rho and their derivatives in rho."""
        K, r = self.coefficients.shape
        k = np.arange(K, dtype=np.float64)
        powers = rho ** k
        slopes = np.concatenate([[0.0], k[1:] * rho ** (k[1:] - 1)])
        p, dp = powers @ self.coefficients, slopes @ self.coefficients
        n = self.rows.shape[0] - 2 * r                                          # the cores' orders
        c = np.arange(n, dtype=np.float64) + 2.0
        w = np.concatenate([rho * p, p, rho ** c])
        dw = np.concatenate([p + rho * dp, dp, c * rho ** (c - 1)])
        return w, dw

    def tail(self, rho: float) -> tuple[np.ndarray, np.ndarray]:
        """(pixels, lights, 3): the geometric tail's radiance at rho and its derivative in rho."""
        K = len(self.coefficients)
        q = rho * self.ratio
        free = q < 0.999                    # transport.Orders.fields clips q there
        q = np.minimum(q, 0.999)
        t = rho ** (K - 1) * q / (1.0 - q)
        dt = (K - 1) * rho ** max(K - 2, 0) * q / (1.0 - q) + np.where(free, rho ** (K - 1) * self.ratio / (1.0 - q) ** 2, 0.0)
        V, S = self.last
        both = rho * V + S
        return both * t[None], V * t[None] + both * dt[None]


class Stencil:
    """Radiance (pixels, lights, 3) per unit radiant intensity of each scene light, on the stencil
    around (sigma_t, rho) (module docstring)."""

    def __init__(self, receivers, sigma_t: float, rho: float):
        self.centre, self.indirect = (float(sigma_t), float(rho)), receivers.indirect
        centre = SIGMA_STEP * round(np.log(sigma_t) / SIGMA_STEP)
        self.u = centre + SIGMA_STEP * (np.arange(SIGMA_NODES) - (SIGMA_NODES - 1) / 2)
        rho_max = min(1.0, RHO_SNAP * round(rho / RHO_SNAP) + RHO_HEADROOM)
        self.bounds = (float(np.exp(self.u[0])), float(np.exp(self.u[-1])), 0.0, float(rho_max))
        solves = self.indirect.solves
        self.series = [receivers.series(float(np.exp(u)), rho_max) for u in self.u]
        self.solves = self.indirect.solves - solves
        self._rows = np.concatenate([s.rows for s in self.series])
        self._shape = self.series[0].last.shape[1:]

    def inside(self, sigma_t: float, rho: float) -> bool:
        """Whether (sigma_t, rho) lies well inside the stencil (INSIDE of the way from its centre to
        its edge in ln sigma_t, and the albedo that much of RHO_HEADROOM below the ceiling, unless
        the ceiling is the albedo's own bound): no need to move it."""
        half = SIGMA_STEP * (SIGMA_NODES - 1) / 2
        rho_max = self.bounds[3]
        rho_in = rho <= rho_max - (1.0 - INSIDE) * RHO_HEADROOM or rho_max == 1.0
        return abs(np.log(max(sigma_t, 1e-30)) - self.u[len(self.u) // 2]) <= INSIDE * half and rho_in

    def __call__(self, sigma_t: float, rho: float, derivatives: bool = True):
        """The radiance and its derivatives in sigma_t and in rho at (sigma_t, rho) (the radiance
        alone without `derivatives`)."""
        sigma_t = max(sigma_t, 1e-30)
        a, da = _lagrange(self.u, np.log(sigma_t))
        n_out = 3 if derivatives else 1
        weights, tails = [], np.zeros((n_out,) + self._shape)
        for n, series in enumerate(self.series):
            w, dw = series.weights(rho)
            t, dt = series.tail(rho)
            weights.append(np.stack([a[n] * w, da[n] / sigma_t * w, a[n] * dw][:n_out]))
            tails += np.stack([a[n] * t, da[n] / sigma_t * t, a[n] * dt][:n_out])
        flat = (np.concatenate(weights, axis=1).astype(np.float32) @ self._rows).reshape((n_out,) + self._shape) + tails
        return (flat[0], flat[1], flat[2]) if derivatives else flat[0]

    def describe(self) -> str:
        s0, s1, r0, r1 = self.bounds
        return f"sigma_t {s0:.4g}-{s1:.4g} x albedo {r0:.3g}-{r1:.3g}"
