"""The indirect light of one scene, on the renderer that renders its direct light.

`Indirect(renderer)` builds, once, what does not depend on the fitted values: the grid, the surfels,
and every emitter's direct light at both (the GPU, render.Renderer.direct_light), with its light
path's length in the fog so that any sigma_t's transmittance is a product. `solve(sigma_t,
rho_max)` then gives the orders of transport.py for every scene light per unit of its radiant
intensity, and `Receivers` turn fields into radiance at pixels:

    L_indirect = rho sigma_t / (4 pi) integral T(x_o, x_t) phi(x_t) dt           (the view ray in the fog)
               + T(x_o, x_s) (kd + ks A(mu_o)) / pi (phi_v / 4 + n . F_v / 2)(x_s)  (the surface it meets)

the second the reflection of the light the fog scatters onto the surface the pixel shows and of
what other surfaces reflect onto it (exchange.py), as light from every direction alike: kd / pi
becomes (kd + ks A(mu_o)) / pi, A the GGX lobe's directional albedo towards the eye (glossy.py). The view integral is the midpoint rule at about two nodes per
cell, reading the field by trilinear interpolation: what the renders and the fits' trials both
evaluate, so that they agree.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from scipy import sparse

from .. import camera as cam
from .exchange import Exchange
from .glossy import Glossy, view_albedo
from .grid import MAX_CELLS, Grid, ray_nodes
from .kernels import Convolution
from .nearfield import ORDERS, Core, Views
from .solids import fog_share
from .stencil import Series
from .surfels import OFFSET, Surfels
from .transport import Orders, SurfelMaps, solve

SUBSAMPLES = 2              # per axis: a cell's direct fluence is the mean of 2^3 points
MOST_PAIRS = 1 << 20       # the surfels' direct-light samples times the emitters, at most (16 MiB of float32 x 4)
RESERVE = 2.0               # a grid serves extinctions within this factor of the one it was placed for


class Indirect:
    """What the indirect light of `renderer.scene` needs, built once (module docstring)."""

    def __init__(self, renderer, sigma_t: float | None = None, max_cells: int = MAX_CELLS):
        scene = renderer.scene
        self.renderer, self.scene, self.sigma_t = renderer, scene, sigma_t
        self.grid = Grid.for_scene(scene, max_cells, sigma_t)
        # Direct-light samples of the surfels: at most MOST_PAIRS sample-emitter pairs (renderer.direct_light's output).
        self.surfels = Surfels.of(scene, self.grid, samples=MOST_PAIRS // max(len(renderer.emitters.owner), 1))
        self.maps = SurfelMaps.of(self.grid, self.surfels) if len(self.surfels) else None
        self.exchange = Exchange.of_surfels(self.grid, self.surfels, OFFSET)
        self.fog_share = fog_share(self.grid, scene.meshes, SUBSAMPLES)     # solids scatter nothing
        owner, share = renderer.emitters.owner, renderer.emitters.share
        # Emitter -> scene light, with the emitter's share of the light's radiant intensity.
        self._to_light = np.zeros((len(scene.lights), len(owner)))
        self._to_light[owner, np.arange(len(owner))] = share
        points = self.grid.subsamples(SUBSAMPLES)
        cells = renderer.direct_light(points.reshape(-1, 3)).reshape(self.grid.count, points.shape[1], len(owner), 4)
        self._cells, self._points = cells, points
        # Point lights whose first scattering near them is taken in closed form (nearfield.py).
        self.core = Core.of(self.grid, renderer.emitters.lights, scene.medium, renderer.occluded,
                            renderer.near_field)
        self.core_owner = owner[self.core.emitters]
        self._tables: dict[float, np.ndarray] = {}
        self._orders: dict[float, Orders] = {}
        self.solves = 0
        self._surfels = (self.surfels.irradiance(renderer.direct_light(self.surfels.samples, self.surfels.sample_normal))
                         if len(self.surfels) else None)
        # The glossy part of the surfaces' reflection of direct light, beams along each light's
        # mirror direction (glossy.py).
        self.glossy = (Glossy.of(self.grid, self.surfels, renderer.emitters, self._to_light, self._surfels)
                       if self._surfels is not None else None)
        self._grey = bool(np.all(cells[..., 0] == cells[..., 1]) and np.all(cells[..., 1] == cells[..., 2]))
        self._convolutions: dict[float, Convolution] = {}

    def serves(self, sigma_t: float) -> bool:
        """Whether the grid, placed for the extinction it was made with, serves `sigma_t` (within a
        factor RESERVE of it): in denser fog it may be too coarse, in thinner too small."""
        return self.sigma_t is None or self.sigma_t / RESERVE <= sigma_t <= self.sigma_t * RESERVE

    def convolution(self, sigma_t: float) -> Convolution:
        key = float(sigma_t)
        if key not in self._convolutions:
            if len(self._convolutions) > 8:
                self._convolutions.clear()
            self._convolutions[key] = Convolution(self.grid, key)
        return self._convolutions[key]

    def direct(self, sigma_t: float) -> tuple[np.ndarray, np.ndarray | None]:
        """phi_0 (lights, channels, cells), the cell means, and E_0 (lights, channels, surfels) per
        unit of each scene light's radiant intensity at sigma_t."""
        channels = 1 if self._grey else 3
        decay = np.exp(-sigma_t * self._cells[..., 3])                          # (C, sub, E)
        per_emitter = np.einsum("csek,cse->eck", self._cells[..., :channels], decay) / self._cells.shape[1]
        if len(self.core):      # the cores' split-off part scatters in closed form (nearfield.py)
            per_emitter[self.core.emitters] -= self.core.direct(self._points, sigma_t).mean(axis=2)[:, :, None]
        phi0 = np.einsum("le,eck->lkc", self._to_light, per_emitter)
        E0 = None
        if self._surfels is not None:
            s = self._surfels
            per_emitter = s[..., :channels] * np.exp(-sigma_t * s[..., 3])[..., None]      # (S, E, ch)
            E0 = np.einsum("le,sek->lks", self._to_light, per_emitter)
        return phi0, E0

    def beams(self, sigma_t: float) -> np.ndarray | None:
        """(lights, 3, cells): the uncollided fluence of the surfaces' glossy reflection of direct
        light (glossy.py) per unit of each scene light's radiant intensity at sigma_t, or None."""
        if self.glossy is None:
            return None
        s = self._surfels
        per_emitter = s[..., :3] * (np.exp(-sigma_t * s[..., 3]) * self.glossy.emitters)[..., None]   # (S, E, 3)
        return self.glossy.fluence(np.einsum("le,sek->lks", self._to_light, per_emitter), sigma_t)

    def sky(self, sigma_t: float) -> np.ndarray | None:
        """(lights, 3, surfels): the direct irradiance from domes' emitters (lights from every
        direction alike, reflected with kd + ks A: surfels.diffuse_albedo) at sigma_t, or None."""
        domes = np.array([bool(getattr(l, "background", False)) for l in self.renderer.emitters.lights])
        if self._surfels is None or not domes.any() or not self.surfels.ks.any():
            return None
        s = self._surfels
        per_emitter = s[..., :3] * (np.exp(-sigma_t * s[..., 3]) * domes)[..., None]
        return np.einsum("le,sek->lks", self._to_light, per_emitter)

    def table(self, sigma_t: float) -> np.ndarray:
        """The cores' r phi_k(r) tables at sigma_t (nearfield.Core.table), made once per sigma_t."""
        key = float(sigma_t)
        if key not in self._tables:
            if len(self._tables) > 8:
                self._tables.clear()
            self._tables[key] = self.core.table(key)
        return self._tables[key]

    def solve(self, sigma_t: float, rho_max: float = 1.0) -> Orders:
        """The orders of the indirect light of every scene light at sigma_t (transport.solve), made
        once per sigma_t: a solve for a larger albedo serves every smaller one, and one for a
        smaller albedo is run on from where it stopped (Orders.extend)."""
        key = float(sigma_t)
        if key in self._orders:
            orders = self._orders[key].extend(rho_max)
            self._orders[key] = orders
            return orders
        if len(self._orders) > 8:
            self._orders.clear()
        phi0, E0 = self.direct(key)
        near = None
        if len(self.core):      # the cores' scatterings in closed form (nearfield.py), per order
            table, centres = self.table(key), self.grid.centres()
            near = np.zeros((ORDERS, 2, len(self.scene.lights), 1, self.grid.count))   # (order, add / keep out)
            for n, (light, position) in enumerate(zip(self.core_owner, self.core.position)):
                r = np.linalg.norm(centres - position, axis=1)
                for k in range(ORDERS):
                    phi = self.core.fluence(table[n, k], r)
                    near[k, 0, light, 0] += phi
                    if k + 1 < ORDERS:   # within the limit its next scattering is the next order's: the grid scatters the rest
                        near[k, 1, light, 0] += np.where(r < self.core.limit[n], phi, 0.0)
        orders = solve(self.convolution(key), phi0, self.surfels, self.maps, E0, rho_max, near=near,
                       exchange=self.exchange, beams=self.beams(key), sky=self.sky(key),
                       fog_share=self.fog_share)
        self.solves += 1
        self._orders[key] = orders
        return orders

    def receivers(self, pixels: np.ndarray) -> "Receivers":
        return Receivers.of(self, pixels)


@dataclasses.dataclass(frozen=True)
class Receivers:
    """Where pixels read the indirect light (module docstring): the nodes of each pixel's view
    integral through the grid, as a sparse (pixels, cells) structure whose values are dt times the
    trilinear weight (times exp(-sigma_t fog) at a sigma_t: `view`), and the surfaces hit."""

    indirect: "Indirect"
    count: int
    indices: np.ndarray         # the view structure's CSR indices
    indptr: np.ndarray
    base: np.ndarray            # dt * trilinear weight per entry
    fog: np.ndarray             # fog length from the camera per entry
    hit: np.ndarray             # (P,) bool: a surface is hit inside (or behind) the fog
    surface: sparse.csr_matrix  # (H, cells) trilinear weights at the hit points
    normal: np.ndarray          # (H, 3) facing the camera
    kd: np.ndarray              # (H, 3) what the surface reflects the fog's light with: kd + ks A(mu_o)
    path: np.ndarray            # (H,) the view ray's fog length to the hit
    cells: int
    views: Views | None         # what the rays add near the cores (nearfield.py)
    _cores: dict = dataclasses.field(default_factory=dict, compare=False, repr=False)
    _series: dict = dataclasses.field(default_factory=dict, compare=False, repr=False)

    @classmethod
    def of(cls, indirect: Indirect, pixels: np.ndarray) -> "Receivers":
        r, grid, medium = indirect.renderer, indirect.grid, indirect.scene.medium
        pixels = np.asarray(pixels, np.int64).reshape(-1, 2)
        origins, directions = cam.primary_rays(indirect.scene.camera, r.width, r.height, pixels + 0.5)
        hit, position, normal, kd, material = r.surfaces(pixels)
        t_hit = np.where(hit, np.einsum("ij,ij->i", position - origins, directions), np.inf)
        # The fog's span on the ray (shaders/raycast.glsl medium_span).
        enter, leave = medium.interval(origins, directions)
        enter, leave = np.maximum(enter, 0.0), np.minimum(leave, t_hit)
        ray, t, dt = ray_nodes(grid, origins, directions, enter, leave)
        index, weight = grid.trilinear(origins[ray] + t[:, None] * directions[ray])      # nodes in ray order
        indptr = np.concatenate([[0], np.cumsum(8 * np.bincount(ray, minlength=len(pixels)))])
        base = (dt[:, None] * weight).ravel()
        fog = np.repeat(t - enter[ray], 8)
        seen = hit & (t_hit > 0)
        n = normal[seen] * np.where(np.einsum("ij,ij->i", normal[seen], directions[seen]) > 0, -1.0, 1.0)[:, None]
        path = np.maximum(np.minimum(t_hit, leave)[seen] - enter[seen], 0.0)
        # The fog's light arrives from every direction: the surface reflects it towards the eye with
        # kd + ks A(mu_o), A the GGX lobe's directional albedo (glossy.view_albedo).
        ks = np.array([m.ks for m in r.materials], np.float64).reshape(-1, 3)[material[seen]]
        alpha = np.array([m.alpha for m in r.materials], np.float64)[material[seen]]
        mu = -np.einsum("ij,ij->i", n, directions[seen])
        albedo = kd[seen] + ks * view_albedo(mu, alpha)[:, None]
        t0, t1 = grid.span(origins, directions)
        views = (Views(indirect.core, grid, origins, directions, np.maximum(t0, enter), np.minimum(t1, leave), enter)
                 if len(indirect.core) else None)
        return cls(indirect, len(pixels), index.ravel(), indptr, base, fog, seen,
                   grid.gather(position[seen] + OFFSET * grid.spacing * n), n, albedo, path, grid.count, views)

    def core(self, sigma_t: float) -> np.ndarray:
        """(pixels, cores, orders): nearfield.Views at sigma_t, per unit albedo squared, once per sigma_t."""
        key = float(sigma_t)
        if key not in self._cores:
            if len(self._cores) > 8:
                self._cores.clear()
            self._cores[key] = self.views(self.indirect.table(key), key)
        return self._cores[key]

    def at(self, sigma_t: float, rho: float, rho_max: float | None = None) -> np.ndarray:
        """`radiance` at (sigma_t, rho) straight from the solve's fields there (for albedos up to
        `rho_max`): what a stencil's series must reproduce (tests/test_indirect.py holds it to this)."""
        orders = self.indirect.solve(float(sigma_t), max(float(rho), rho_max or 0.0))
        return self.radiance(orders.fields(float(rho)), float(sigma_t), float(rho))

    def series(self, sigma_t: float, rho_max: float) -> Series:
        """The radiance at sigma_t as a series in the albedo (stencil.Series), exact for albedos up
        to `rho_max`, made once per sigma_t (a series for a larger albedo serves every smaller one)."""
        key = float(sigma_t)
        if key not in self._series or self._series[key].rho_max < rho_max:
            if len(self._series) > 6:
                self._series.clear()
            self._series[key] = Series.of(self, self.indirect.solve(key, rho_max), key, rho_max)
        return self._series[key]

    def view(self, sigma_t: float) -> sparse.csr_matrix:
        data = self.base * np.exp(-sigma_t * self.fog)
        return sparse.csr_matrix((data, self.indices, self.indptr), shape=(self.count, self.cells))

    def parts(self, phi: np.ndarray, fog: np.ndarray, flux: np.ndarray, sigma_t: float) -> tuple[np.ndarray, np.ndarray]:
        """The radiance (n, pixels, lights, 3) per unit radiant intensity of n sets of fields (phi
        and fog (n, lights, channels, ...), flux (n, 3, lights, channels, ...)) in its two parts:
        the fog's along the view ray per unit albedo, and the surfaces'. Radiance at albedo rho is
        rho times the first plus the second plus the cores' (`radiance`)."""
        n, L, ch = phi.shape[:3]
        C, rows = self.cells, n * L * ch
        view = (self.view(sigma_t) @ phi.reshape(rows, C).T) * (sigma_t / (4.0 * math.pi))          # (P, rows)
        V = np.zeros((n, self.count, L, 3))
        V += np.moveaxis(view.reshape(self.count, n, L, ch), 1, 0)
        S = np.zeros_like(V)
        if self.hit.any():
            E = (self.surface @ fog.reshape(rows, C).T) / 4.0
            for k in range(3):
                E += 0.5 * self.normal[:, k:k + 1] * (self.surface @ flux[:, k].reshape(rows, C).T)
            E = np.moveaxis(E.reshape(-1, n, L, ch), 1, 0)
            S[:, self.hit] = (np.exp(-sigma_t * self.path)[:, None, None] * self.kd[:, None, :] / math.pi) * E
        return V, S

    def cores(self, sigma_t: float) -> np.ndarray:
        """(orders, pixels, lights, 3): what the grid's cells leave of the cores' scatterings
        (nearfield.py), order k + 1 of the albedo seen, per unit albedo^(k + 2)."""
        near = np.zeros((ORDERS, self.count, len(self.indirect.scene.lights), 3))
        if len(self.indirect.core):
            seen = self.core(sigma_t)                                                   # (P, cores, orders)
            for n, light in enumerate(self.indirect.core_owner):
                near[:, :, light, :] += (sigma_t / (4.0 * math.pi)) * np.moveaxis(seen[:, n, :], 1, 0)[..., None]
        return near

    def radiance(self, fields: tuple[np.ndarray, np.ndarray, np.ndarray], sigma_t: float, rho: float) -> np.ndarray:
        """(pixels, lights, 3) per unit radiant intensity of each light, from Orders.fields(rho)."""
        phi, fog, flux = fields
        V, S = self.parts(phi[None], fog[None], flux[None], sigma_t)
        powers = rho ** (np.arange(ORDERS) + 2.0)
        return rho * V[0] + S[0] + np.tensordot(powers, self.cores(sigma_t), axes=(0, 0))
