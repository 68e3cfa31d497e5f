"""The indirect light's transport on the grid, order by order in the albedo.

Per unit of one light's radiant intensity, with phi_0 its direct (unscattered) fluence, the fog's
radiance per unit length emitted by scattering is j = rho sigma_t / (4 pi) (phi_0 + phi), phi the
fluence of indirect light: light that has scattered in the fog, or been reflected by a surface, at
least once. Surfels (surfels.py) reflect what reaches them diffusely: their radiosity is
B = kd (E_0 + E), E_0 the lights' direct irradiance and E the fog's, in the P1 approximation
E = phi_v / 4 + n . F_v / 2 of the field phi_v, F_v that the fog's emission alone makes
(kernels.py); their emission (B / pi) max(n.w, 0) enters the grid as its P1 part,
(B / pi)(1/4 + n.w / 2) (n the face's inward normal for a side outside the grid's region whose light
enters through it: surfels.py). phi is the field of both emissions, and

    phi = sum_k rho^k psi_k,

each order psi_k one more scattering in the fog (with the surface reflections between them): psi_0
is the first flight of the surfaces' reflection of direct light, psi_1 the first scattering of
phi_0 and of psi_0, and so on. The orders are independent of rho, so one solve serves every albedo,
exactly; they fall geometrically (the fog keeps a fraction lambda < 1 of each order), and the sum is
taken until an order adds less than `TOLERANCE` of the total at the largest albedo asked for, with
the geometric tail of the last ratio beyond it.

Surfaces also light one another directly, through the fog's transmittance (exchange.py): every
order's surface radiosity bounces between them before it enters the grid, and what they receive of
it joins the fields they read.

What this leaves out: geometry does not occlude the indirect light (it passes through walls as the
fog does not); only the inside of a closed mesh scatters nothing (solids.py, `fog_share`). benchmarks/multiple.py measures the
model against Mitsuba 3's multiple scattering.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterator

import numpy as np
from scipy import sparse

from .exchange import Exchange
from .kernels import Convolution
from .surfels import OFFSET, Surfels

TOLERANCE = 3e-4            # an order's share of the total at which the sum stops
MAX_ORDERS = 80


@dataclasses.dataclass
class Orders:
    """The orders of one solve, float32: `psi` (orders, lights, channels, nx, ny, nz) the indirect
    fluence's; `fog` the same shape and `flux` (orders, 3, ...) the fluence and flux of the fog's
    emission alone plus the surfaces' inter-reflection, what surfaces receive (order k holds
    rho^k's part; order 0 the inter-reflection of the direct light only). `ratio`:
    (lights, channels) the last orders' ratio, for the geometric tail. Channels are 3 with surfaces
    (their albedos colour the light) and 1 without (grey). `rho_max`: the albedo the sum was taken
    to TOLERANCE for; `extend` takes it further from where it stopped."""

    psi: np.ndarray
    fog: np.ndarray
    flux: np.ndarray
    ratio: np.ndarray
    rho_max: float = 1.0
    more: Iterator | None = dataclasses.field(default=None, repr=False, compare=False)   # the next orders

    def fields(self, rho: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """phi, phi_v and F_v (3, ...) at albedo rho: (lights, channels, nx, ny, nz) each."""
        K = len(self.psi)
        powers = rho ** np.arange(K, dtype=np.float64)
        # The tail: order K - 1 + m is about ratio^m times order K - 1.
        q = np.clip(rho * self.ratio, 0.0, 0.999)
        tail = (powers[-1] * q / (1.0 - q))[..., None, None, None]          # (lights, channels, 1, 1, 1)
        phi = np.tensordot(powers, self.psi, axes=(0, 0)) + tail * self.psi[-1]
        fog = np.tensordot(powers, self.fog, axes=(0, 0)) + tail * self.fog[-1]
        flux = np.tensordot(powers, self.flux, axes=(0, 0)) + tail[None] * self.flux[-1]
        return phi, fog, flux

    def extend(self, rho_max: float, tolerance: float = TOLERANCE) -> "Orders":
        """These orders, taken on until the sum is within `tolerance` at albedo `rho_max` (the
        orders do not depend on it: a larger one only runs the sum on)."""
        if rho_max <= self.rho_max or self.more is None:
            return self
        psi, fog, flux = list(self.psi), list(self.fog), list(self.flux)
        total = np.tensordot(rho_max ** np.arange(len(psi), dtype=np.float64), self.psi, axes=(0, 0))
        previous = _norm(psi[-1])
        ratio = self.ratio
        done = len(psi) > 2 and _converged(len(psi) - 1, _norm(psi[-1]), ratio, total, rho_max, tolerance)
        while not done:
            order = next(self.more, None)
            if order is None:
                break
            for kept, part in zip((psi, fog, flux), order):
                kept.append(part)
            k = len(psi) - 1
            total += rho_max ** k * psi[-1]
            norm = _norm(psi[-1])
            ratio = np.where(previous > 0, norm / np.maximum(previous, 1e-300), 0.0)
            previous = norm
            done = k > 2 and _converged(k, norm, ratio, total, rho_max, tolerance)
        return Orders(np.stack(psi), np.stack(fog), np.stack(flux), np.minimum(ratio, 0.999), rho_max, self.more)


def _norm(order: np.ndarray) -> np.ndarray:
    """(lights, channels): an order's size."""
    return np.sqrt(np.sum(np.square(order, dtype=np.float64), axis=(2, 3, 4)))


def _converged(k: int, norm, ratio, total, rho_max: float, tolerance: float) -> bool:
    """Whether the orders after k, a geometric tail of `ratio`, add under `tolerance` of the sum at rho_max."""
    size = np.sqrt(np.sum(np.square(total), axis=(2, 3, 4)))
    q = np.clip(rho_max * ratio, 0.0, 0.999)
    left = rho_max ** k * norm * q / (1.0 - q)
    return bool(np.all(left <= tolerance * np.maximum(size, 1e-300)))


@dataclasses.dataclass(frozen=True)
class SurfelMaps:
    """The sparse maps between the grid and a set of surfels (built once per grid). A surfel meets
    the grid half a cell out on its side (`OFFSET`): a cell centre within half a cell of a surface
    averages fog on both sides of it, where the grid's field also fills solids and the ground's
    underside, which the surface itself hides from its fog side."""

    gather: sparse.csr_matrix      # (S, cells): trilinear weights at the surfels
    splat: sparse.csr_matrix       # (cells, S): its transpose over the cell volume (point -> density)

    @classmethod
    def of(cls, grid, surfels: Surfels) -> "SurfelMaps":
        g = grid.gather(surfels.position + OFFSET * grid.spacing * surfels.normal)
        return cls(g, (g.T / grid.volume).tocsr())


def solve(conv: Convolution, phi0: np.ndarray, surfels: Surfels, maps: SurfelMaps | None, E0: np.ndarray | None,
          rho_max: float = 1.0, tolerance: float = TOLERANCE, near: np.ndarray | None = None,
          exchange: Exchange | None = None, beams: np.ndarray | None = None,
          sky: np.ndarray | None = None, fog_share: np.ndarray | None = None) -> Orders:
    """The orders for lights whose direct fluence at the cells is phi0 (lights, 1 or 3 channels,
    cells) and whose direct irradiance at the surfels is E0 (lights, channels, surfels), both per
    unit radiant intensity at conv's sigma_t (module docstring), summed to `tolerance` at `rho_max`.
    `near` (orders, 2, lights, 1, cells): scatterings taken in closed form (nearfield.py; phi0 lacks
    their source): near[k, 0] is added to order k + 1, and near[k, 1], the part of it whose next
    scattering is in near[k + 1], is kept out of that order's emission. `exchange`: the surfaces'
    inter-reflection (exchange.py), added to every order's surface radiosity and to what surfaces
    receive. `beams` (lights, 3, cells): the uncollided fluence of the surfaces' glossy reflection of
    direct light (glossy.py), added to psi_0; `sky` (lights, 3, S): the part of E0 from domes, light
    from every direction alike, which surfaces reflect with kd + ks A as they do the fog's.
    `fog_share` (cells,): the share of each cell that is fog (solids.py), which its emission is
    weighted by (None: all fog)."""
    more = _scatterings(conv, phi0, surfels, maps, E0, near, exchange, beams, sky, fog_share)
    first = [part[None] for part in next(more)]
    L, channels = first[0].shape[1:3]
    return Orders(*first, np.zeros((L, channels)), 0.0, more).extend(rho_max, tolerance)


def _scatterings(conv, phi0, surfels, maps, E0, near, exchange, beams=None, sky=None,
                 fog_share=None) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """(psi_k, fog_k, flux_k) for k = 0, 1, ... MAX_ORDERS - 1: each one more scattering (`solve`)."""
    grid, sigma_t = conv.grid, conv.sigma_t
    L, c0, C = phi0.shape
    # rho sigma_t / (4 pi) per unit albedo, where the cell is fog (solids scatter nothing)
    a1 = sigma_t / (4.0 * math.pi) * (1.0 if fog_share is None else fog_share.reshape(grid.shape))
    surfaces = maps is not None and len(surfels) > 0 and E0 is not None
    channels = 3 if surfaces or c0 == 3 else 1
    shape = (L, channels) + tuple(grid.shape)
    rows = L * channels

    def emission(B: np.ndarray):
        """The P1 sources of radiosities B (lights * channels, S): the isotropic part's spectrum and
        the dipoles' (3, ...)."""
        A = surfels.area
        iso = maps.splat @ (B * (A / (4.0 * math.pi))).T                   # (cells, rows)
        dip = [maps.splat @ (B * (A * surfels.entry[:, k] / (2.0 * math.pi))).T for k in range(3)]
        as_grid = lambda f: np.ascontiguousarray(f.T).reshape(shape)
        return conv.spectrum(as_grid(iso)), conv.spectrum(np.stack([as_grid(d) for d in dip]))

    def at_surfels(field: np.ndarray) -> np.ndarray:
        return (maps.gather @ field.reshape(rows, C).T).T                   # (rows, S)

    transfer = exchange.at(sigma_t) if surfaces and exchange is not None else None

    def reflected(B: np.ndarray):
        """B with what surfaces pass one another (exchange.py), and what they receive of it as
        fields (phi_v, F_v) read as phi_v / 4 + n . F_v / 2; zeros without an exchange."""
        if transfer is None:
            return B, 0.0, 0.0
        gained, a, b = exchange(transfer, B)
        return B + gained, (4.0 * a).reshape(shape), (2.0 * b).reshape((3,) + shape)

    zero = np.zeros(shape, np.float32)
    last, fog0, flux0 = zero, zero, np.zeros((3,) + shape, np.float32)
    if surfaces:
        kd = np.tile(surfels.kd.T, (L, 1))                                   # (rows, S): light-major
        albedo = np.tile(surfels.diffuse_albedo().T, (L, 1))                 # the fog's light: kd + ks A
        B0 = kd * np.broadcast_to(E0, (L, channels, len(surfels))).reshape(rows, -1)
        if sky is not None:     # the domes' glossy part, as the fog's light (kd is in B0 already)
            B0 = B0 + (albedo - kd) * sky.reshape(rows, -1)
        B0, received, received_flux = reflected(B0)
        last = conv.fluence(*emission(B0))
        if beams is not None:
            last = last + beams.reshape(shape)
        last = last.astype(np.float32)
        fog0, flux0 = (zero + received).astype(np.float32), (flux0 + received_flux).astype(np.float32)
    yield last, fog0, flux0
    direct = np.broadcast_to(phi0.reshape((L, c0) + tuple(grid.shape)), shape)
    grid_shape = (L, 1) + tuple(grid.shape)
    for k in range(1, MAX_ORDERS):
        kept_out = near[k - 2, 1].reshape(grid_shape) if near is not None and 2 <= k <= len(near) + 1 else 0.0
        j = a1 * (last - kept_out + (direct if k == 1 else 0.0))
        spectrum = conv.spectrum(j)
        phi_v, F_v = conv.fluence(spectrum), conv.flux(spectrum)
        extra = near[k - 1, 0].reshape(grid_shape) if near is not None and k <= len(near) else 0.0
        phi_v = phi_v + extra
        received, received_flux = 0.0, 0.0
        if surfaces:
            E = at_surfels(phi_v) / 4.0 + 0.5 * sum(surfels.normal[:, m] * at_surfels(F_v[m]) for m in range(3))
            B, received, received_flux = reflected(albedo * E)
            iso, dip = emission(B)
            order = conv.fluence(spectrum + iso, dip) + extra
        else:
            order = phi_v
        last = order.astype(np.float32)
        yield last, (phi_v + received).astype(np.float32), (F_v + received_flux).astype(np.float32)
