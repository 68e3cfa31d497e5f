"""The first scattering near a point light, in closed form: what the grid cannot resolve.

A point light's direct fluence I exp(-sigma_t r) / r^2 peaks without bound at the light, and so does
the fluence of its first scattering (as 1/r), which a view ray passing the lamp integrates into
the tight glow a path tracer shows. Cells of the grid average it away. So, for an isotropic point
light whose surroundings within the core radius R are fog (inside the box and the grid, nothing in
its shadow maps there), the direct light is split:

    phi_0 = w(r) I exp(-sigma_t r) / r^2  +  the rest,        w = 1 within R/2, cos^2 down to 0 at R,

and the first part's first scattering is exact, a function of r alone (the light at the origin, r1
the source's distance to it, r2 the receiver's; the bipolar form of the volume integral):

    phi_1(r) = rho sigma_t / (4 pi) (2 pi / r) integral_0^R w(r1) exp(-sigma_t r1) / r1
               [E1(sigma_t |r - r1|) - E1(sigma_t (r + r1))] dr1.

The grid solves the rest, and holds phi_1 as its values at the cell centres; what a view ray adds
beyond that is phi_1 minus its trilinear interpolation from those values, integrated along the
part of the ray within R + 2 cells of the light (`Core.view`, and shaders/indirect.glsl), where the
two differ. The flux of phi_1 is not added (surfaces within two cells of a lamp receive the cells'
fluence only).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from scipy import integrate, special

CORE_CELLS = 1.5            # the core radius R, in cells
REACH_CELLS = 2.0           # the correction reaches this many cells beyond R
TABLE = 96                  # radii of the tabulated r phi_1(r), 0..R + reach
FAR_TABLE = 48              # and beyond it, to the grid's diagonal
MAX_CORES = 16              # point lights that get a core (the rest: the grid alone)
OCCLUDED = 0.25             # the most of the sphere that geometry within the core radius may shadow
VIEW_NODES = 48             # equiangular nodes of a ray's correction


def taper(r: np.ndarray, R: float) -> np.ndarray:
    x = np.clip((np.asarray(r, np.float64) - R / 2) / (R / 2), 0.0, 1.0)
    return np.cos(0.5 * np.pi * x) ** 2


def first_scattering(r: np.ndarray, R: float, sigma_t: float) -> np.ndarray:
    """phi_1(r) per unit radiant intensity and unit albedo (module docstring)."""
    def inner(r1, r):
        if sigma_t > 0:
            a, b = sigma_t * abs(r - r1), sigma_t * (r + r1)
            log = special.exp1(a) - special.exp1(b) if a > 0 else np.inf
        else:
            log = math.log((r + r1) / abs(r - r1)) if r != r1 else np.inf
        return taper(r1, R) * math.exp(-sigma_t * r1) / r1 * log

    out = np.zeros(len(r))
    for k, radius in enumerate(np.asarray(r, np.float64)):
        if radius <= 0:
            continue
        points = [radius] if radius < R else None
        value, _ = integrate.quad(inner, 0.0, R, args=(radius,), points=points, limit=200)
        out[k] = sigma_t / (4.0 * math.pi) * 2.0 * math.pi / radius * value
    return out


@dataclasses.dataclass(frozen=True)
class Core:
    """The closed-form cores of a grid's isotropic point emitters (module docstring)."""

    emitters: np.ndarray        # (N,) emitter indices
    position: np.ndarray        # (N, 3)
    clamp: np.ndarray           # (N,) the shaders' 1/d^2 clamp (the lamp's radius or the near field)
    radius: float               # R
    reach: float                # R + the correction's reach: rays read the correction within it
    span: float                 # the table's even part, to `reach` + two cells (the 8 cell centres
                                # around any point within `reach`)
    far: float                  # the grid's diagonal: the table reaches every cell centre

    @classmethod
    def of(cls, grid, emitters, medium, occluded, near_field: float) -> "Core":
        """The cores of `emitters` (the renderer's) that qualify; occluded(i, r) is the share of the
        sphere around emitter i in which its shadow maps hold something closer than r (the split is
        exact whatever shadows there are, nearer shadows leave the grid a sharper part to resolve)."""
        R = CORE_CELLS * grid.spacing
        reach = R + REACH_CELLS * grid.spacing
        pick, clamp = [], []
        lo, hi = grid.lo, grid.lo + grid.cell * np.asarray(grid.shape)
        for i, light in enumerate(emitters):
            if light.kind != "sphere" or light.shaping or light.lobe is not None or occluded(i, R) > OCCLUDED:
                continue
            # Its core inside the grid and the fog box (box space: the grid's axes), so that what
            # scatters there is fog and reaches any point of the box in a straight line through fog.
            centre = grid.box(light.position[None])[0]
            half = R / np.linalg.norm(grid.world_from_box[:3, :3], axis=0)
            inside = np.all(centre - half >= np.maximum(lo, medium.box_min)) and np.all(
                centre + half <= np.minimum(hi, medium.box_max))
            if inside:
                pick.append(i)
                clamp.append(max(light.radius, near_field))
        far = float(np.linalg.norm(grid.edges @ np.asarray(grid.shape, np.float64)))
        pick, clamp = pick[:MAX_CORES], clamp[:MAX_CORES]
        return cls(np.asarray(pick, np.int64), np.array([emitters[i].position for i in pick]).reshape(-1, 3),
                   np.asarray(clamp), R, reach, reach + 2.0 * grid.spacing, far)

    def __len__(self) -> int:
        return len(self.emitters)

    def direct(self, points: np.ndarray, sigma_t: float) -> np.ndarray:
        """The split-off direct fluence w I exp(-sigma_t r) / d^2 at points (..., 3) per unit intensity
        of each core's emitter: (N, ...)."""
        out = []
        for p, c in zip(self.position, self.clamp):
            r = np.linalg.norm(points - p, axis=-1)
            d = np.maximum(r, c)
            out.append(taper(r, self.radius) * np.exp(-sigma_t * r) / (d * d))
        return np.array(out)

    def radii(self) -> np.ndarray:
        """The table's radii: TABLE evenly to `span` (what the correction reads), then FAR_TABLE
        spaced evenly in ln r to `far` (what only cell centres read)."""
        near = np.linspace(0.0, self.span, TABLE)
        return np.concatenate([near, self.span * np.geomspace(1.0, max(self.far / self.span, 1.0) + 1e-9,
                                                              FAR_TABLE + 1)[1:]])

    def table(self, sigma_t: float) -> np.ndarray:
        """r phi_1(r) at `radii` (finite at 0), per unit radiant intensity and unit albedo."""
        r = self.radii()
        values = r * first_scattering(r, self.radius, sigma_t)
        values[0] = 2.0 * values[1] - values[2]          # the limit at 0
        return values

    def fluence(self, table: np.ndarray, r: np.ndarray) -> np.ndarray:
        """phi_1 at distances r, from the table."""
        r = np.asarray(r, np.float64)
        return np.interp(r, self.radii(), table) / np.maximum(r, 1e-6 * self.reach)


def view(core: Core, table: np.ndarray, grid, origins: np.ndarray, directions: np.ndarray, t0: np.ndarray,
         t1: np.ndarray, fog_start: np.ndarray, sigma_t: float) -> np.ndarray:
    """Per ray (P) and core (N): the integral of exp(-sigma_t (t - fog_start)) [phi_1 - its trilinear
    interpolation from the cell centres] over the ray's part of [t0, t1] within `reach` of the core,
    by VIEW_NODES midpoints equally spaced in the angle seen from the core (module docstring)."""
    out = np.zeros((len(origins), len(core)))
    centres = grid.centres()
    k = (np.arange(VIEW_NODES) + 0.5) / VIEW_NODES
    for n, s in enumerate(core.position):
        b = np.einsum("ij,ij->i", s - origins, directions)
        h = np.linalg.norm(origins + b[:, None] * directions - s, axis=1)
        half = np.sqrt(np.maximum(core.reach ** 2 - h ** 2, 0.0))
        a, c = np.maximum(t0, b - half), np.minimum(t1, b + half)
        rays = np.flatnonzero((c > a) & (h < core.reach))
        if not len(rays):
            continue
        hh = np.maximum(h[rays], 1e-6 * core.reach)
        lo, hi = np.arctan((a[rays] - b[rays]) / hh), np.arctan((c[rays] - b[rays]) / hh)
        theta = lo[:, None] + (hi - lo)[:, None] * k[None]
        t = b[rays, None] + hh[:, None] * np.tan(theta)
        dt = hh[:, None] * (hi - lo)[:, None] / VIEW_NODES / np.cos(theta) ** 2
        x = origins[rays, None] + t[..., None] * directions[rays, None]
        exact = core.fluence(table, np.linalg.norm(x - s, axis=-1))
        index, weight = grid.trilinear(x.reshape(-1, 3))
        cell = core.fluence(table, np.linalg.norm(centres[index] - s, axis=-1))
        smooth = np.sum(weight * cell, axis=1).reshape(t.shape)
        out[rays, n] = np.sum(dt * np.exp(-sigma_t * (t - fog_start[rays, None])) * (exact - smooth), axis=1)
    return out
