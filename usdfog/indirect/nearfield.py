"""The first scatterings near a point light, in closed form: what the grid cannot resolve.

A point light's direct fluence I exp(-sigma_t r) / r^2 peaks without bound at the light, and so does
the fluence of its first scattering (as 1/r) and of its second (as ln r), which a view ray passing
the lamp integrates into the tight glow a path tracer shows. Cells of the grid average them away.
So, for an isotropic point light whose surroundings within the core radius R are fog (inside the box,
little of it in its shadow maps), the direct light is split:

    phi_0 = w(r) I exp(-sigma_t r) / r^2  +  the rest,        w = 1 within R/2, cos^2 down to 0 at R,

and the first part's first scattering is exact, a function of r alone (the light at the origin, r1
the source's distance to it, r2 the receiver's; the bipolar form of the volume integral):

    phi_1(r) = rho sigma_t / (4 pi) (2 pi / r) integral_0^R w(r1) exp(-sigma_t r1) / r1
               [E1(sigma_t |r - r1|) - E1(sigma_t (r + r1))] dr1.

The second scattering of phi_1 within the largest ball about the light inside the fog box is a
function of r too, by the same integral with the source rho sigma_t / (4 pi) phi_1 (ORDERS). The grid
solves the rest (and scatters phi_1 only beyond that ball), and holds phi_1 and phi_2 as their values
at the cell centres; what a view ray adds beyond that is each minus its trilinear interpolation from
those values, integrated along the part of the ray within R + 2 cells of the light (`Views`, and
shaders/indirect.glsl), where the two differ. Their flux is not added (surfaces within two cells of a
lamp receive the cells' fluence only).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from scipy import sparse, special

CORE_CELLS = 1.5            # the core radius R, in cells
REACH_CELLS = 2.0           # the correction reaches this many cells beyond R
TABLE = 96                  # radii of the tabulated r phi_1(r), 0..R + reach
FAR_TABLE = 48              # and beyond it, to the grid's diagonal
MAX_CORES = 16              # point lights that get a core (the rest: the grid alone)
OCCLUDED = 0.25             # the most of the sphere that geometry within the core radius may shadow
VIEW_NODES = 48             # equiangular nodes of a ray's correction
QUADRATURE = 48             # Gauss-Legendre nodes on each side of first_scattering's singularity
ORDERS = 5                  # the scatterings near a core taken in closed form: the first to the fifth


def taper(r: np.ndarray, R: float) -> np.ndarray:
    x = np.clip((np.asarray(r, np.float64) - R / 2) / (R / 2), 0.0, 1.0)
    return np.cos(0.5 * np.pi * x) ** 2


def first_scattering(r: np.ndarray, R: float, sigma_t: float) -> np.ndarray:
    """phi_1(r) per unit radiant intensity and unit albedo (module docstring), at radii r > 0. The
    integrand's logarithmic singularity at r1 = r is split off: each side of it by Gauss-Legendre
    in u, r1 = r -+ (distance to the end) u^2, which leaves the integrand smooth in u."""
    r = np.asarray(r, np.float64)
    u, w = np.polynomial.legendre.leggauss(QUADRATURE)
    u, w = (u + 1) / 2, w / 2

    def integrand(r1, radius):
        near, far = sigma_t * np.abs(radius - r1), sigma_t * (radius + r1)
        if sigma_t > 0:
            log = special.exp1(np.maximum(near, 1e-300)) - special.exp1(far)
        else:
            log = np.log((radius + r1) / np.maximum(np.abs(radius - r1), 1e-300))
        return taper(r1, R) * np.exp(-sigma_t * r1) / np.maximum(r1, 1e-300) * log

    total = np.zeros(len(r))
    for lo, hi in ((np.zeros_like(r), np.minimum(r, R)), (np.minimum(r, R), np.full_like(r, R))):
        width = hi - lo
        # The singular end is r (where it lies in [lo, hi]): lo's side for the upper piece, hi's for the lower.
        lower = lo == 0
        r1 = np.where(lower[:, None], hi[:, None] - width[:, None] * u ** 2, lo[:, None] + width[:, None] * u ** 2)
        jacobian = 2 * width[:, None] * u
        with np.errstate(invalid="ignore", over="ignore"):
            piece = np.sum(w * jacobian * integrand(r1, r[:, None]), axis=1)
        total += np.where(width > 0, piece, 0.0)
    return sigma_t / (4.0 * math.pi) * 2.0 * math.pi / np.maximum(r, 1e-300) * total


def next_scattering(r: np.ndarray, radii: np.ndarray, limit: float, sigma_t: float) -> np.ndarray:
    """(len(r), len(radii)): the linear map from the k-th r1 phi_k(r1) (tabulated at `radii`) to
    phi_(k+1)(r), the next scattering per unit radiant intensity and unit albedo to the k + 1 within
    `limit` of the light: the same bipolar integral with the source rho sigma_t / (4 pi) phi_k
    (module docstring), the table read by linear interpolation. It depends on no order: made once,
    it serves them all (its exponential integrals were most of a solve's table)."""
    r = np.asarray(r, np.float64)
    u, w = np.polynomial.legendre.leggauss(QUADRATURE)
    u, w = (u + 1) / 2, w / 2
    out = np.zeros((len(r), len(radii)))
    rows = np.broadcast_to(np.arange(len(r))[:, None], (len(r), QUADRATURE))
    for lo, hi in ((np.zeros_like(r), np.minimum(r, limit)), (np.minimum(r, limit), np.full_like(r, limit))):
        width = hi - lo
        lower = lo == 0
        r1 = np.where(lower[:, None], hi[:, None] - width[:, None] * u ** 2, lo[:, None] + width[:, None] * u ** 2)
        near, far = sigma_t * np.abs(r[:, None] - r1), sigma_t * (r[:, None] + r1)
        with np.errstate(invalid="ignore", over="ignore"):
            weight = w * 2 * width[:, None] * u * (special.exp1(np.maximum(near, 1e-300)) - special.exp1(far))
        weight = np.where(width[:, None] > 0, weight, 0.0)
        # np.interp's weights: the bracketing radii, clamped at the table's ends
        i = np.clip(np.searchsorted(radii, r1, side="right") - 1, 0, len(radii) - 2)
        f = np.clip((r1 - radii[i]) / (radii[i + 1] - radii[i]), 0.0, 1.0)
        np.add.at(out, (rows, i), weight * (1.0 - f))
        np.add.at(out, (rows, i + 1), weight * f)
    return sigma_t / (4.0 * math.pi) * 2.0 * math.pi / np.maximum(r, 1e-300)[:, None] * out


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
    limit: np.ndarray           # (N,) the largest ball about each light inside the fog box: its second
                                # scattering of phi_1 within it is in closed form too (ORDERS)

    @classmethod
    def of(cls, grid, emitters, medium, occluded, near_field: float) -> "Core":
        """The cores of `emitters` (the renderer's) that qualify; occluded(i, r) is the share of the
        sphere around emitter i in which its shadow maps hold something closer than r (the split is
        exact whatever shadows there are, nearer shadows leave the grid a sharper part to resolve)."""
        R = CORE_CELLS * grid.spacing
        reach = R + REACH_CELLS * grid.spacing
        pick, clamp, limit = [], [], []
        lo, hi = grid.lo, grid.lo + grid.cell * np.asarray(grid.shape)
        for i, light in enumerate(emitters):
            if light.kind != "sphere" or light.shaping or light.lobe is not None:
                continue
            # Its core inside the fog box (box space: the grid's axes), so that what scatters there is
            # fog and reaches any point of the box in a straight line through fog, and the part of it
            # where w is 1 inside the grid (its rim may reach below a ground the grid starts at).
            centre = grid.box(light.position[None])[0]
            half = R / np.linalg.norm(grid.world_from_box[:3, :3], axis=0)
            inside = (np.all(centre - half >= medium.box_min) and np.all(centre + half <= medium.box_max)
                      and np.all(centre - half / 2 >= lo) and np.all(centre + half / 2 <= hi))
            # Its shadow maps read back only where the rest qualifies (the pier's lamps lie outside the
            # box: 0.18 CPU s of its fit's 3.6 read them for nothing).
            if inside and occluded(i, R) <= OCCLUDED:
                pick.append(i)
                clamp.append(max(light.radius, near_field))
                stretch = np.linalg.norm(grid.world_from_box[:3, :3], axis=0)
                limit.append(float(np.min(np.minimum(centre - medium.box_min, medium.box_max - centre) * stretch)))
        far = float(np.linalg.norm(grid.edges @ np.asarray(grid.shape, np.float64)))
        pick, clamp, limit = pick[:MAX_CORES], clamp[:MAX_CORES], limit[:MAX_CORES]
        return cls(np.asarray(pick, np.int64), np.array([emitters[i].position for i in pick]).reshape(-1, 3),
                   np.asarray(clamp), R, reach, reach + 2.0 * grid.spacing, far, np.minimum(np.asarray(limit), far))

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
        """(cores, ORDERS, radii): r phi_k(r) at `radii` (finite at 0), per unit radiant intensity and
        unit albedo to the k: phi_1 the same for every core, phi_2 within each one's `limit`."""
        r = self.radii()
        first = r * first_scattering(r, self.radius, sigma_t)
        first[0] = 2.0 * first[1] - first[2]          # the limit at 0
        out = np.zeros((len(self), ORDERS, len(r)))
        out[:, 0] = first
        maps: dict[float, np.ndarray] = {}          # cores of one limit share the map
        for n, limit in enumerate(self.limit):
            if float(limit) not in maps:
                maps[float(limit)] = r[:, None] * next_scattering(r, r, limit, sigma_t)
            for k in range(1, ORDERS):
                nxt = maps[float(limit)] @ out[n, k - 1]
                nxt[0] = nxt[1]                       # r phi_k -> 0 for k >= 2 (phi_2 is logarithmic at 0)
                out[n, k] = nxt
        return out

    def fluence(self, table: np.ndarray, r: np.ndarray) -> np.ndarray:
        """phi_k at distances r, from one row of the table (its last axis: radii)."""
        r = np.asarray(r, np.float64)
        return np.interp(r, self.radii(), table) / np.maximum(r, 1e-6 * self.reach)

    def lookup(self, r: np.ndarray) -> sparse.csr_matrix:
        """(len(r), radii): the linear map from a table row to phi_k at distances r (`fluence`'s)."""
        r = np.asarray(r, np.float64).ravel()
        radii = self.radii()
        i = np.clip(np.searchsorted(radii, r) - 1, 0, len(radii) - 2)
        f = np.clip((r - radii[i]) / (radii[i + 1] - radii[i]), 0.0, 1.0)
        inverse = 1.0 / np.maximum(r, 1e-6 * self.reach)
        return _rows(np.stack([(1.0 - f) * inverse, f * inverse], 1), np.stack([i, i + 1], 1), len(radii))


def _rows(values: np.ndarray, columns: np.ndarray, width: int) -> sparse.csr_matrix:
    """The sparse matrix whose row i holds values[i] at columns[i] (both (rows, k))."""
    rows, k = values.shape
    return sparse.csr_matrix((values.ravel(), columns.ravel(), np.arange(0, rows * k + 1, k)), shape=(rows, width))

class Views:
    """What view rays add near the cores (module docstring): per ray (P), core (N) and order
    (ORDERS), the integral of exp(-sigma_t (t - fog_start)) [phi_k - its trilinear interpolation from
    the cell centres] over the ray's part of [t0, t1] within `reach` of the core, by VIEW_NODES
    midpoints equally spaced in the angle seen from the core. The nodes and the linear maps from a
    core's table to phi_k at them and at the cell centres depend on no fitted value: they are made
    once, and a call at a sigma_t is three sparse products."""

    def __init__(self, core: Core, grid, origins: np.ndarray, directions: np.ndarray, t0: np.ndarray,
                 t1: np.ndarray, fog_start: np.ndarray):
        self.count, self.parts = len(origins), []
        centres = grid.centres()
        fraction = (np.arange(VIEW_NODES) + 0.5) / VIEW_NODES
        for s in core.position:
            b = np.einsum("ij,ij->i", s - origins, directions)
            h = np.linalg.norm(origins + b[:, None] * directions - s, axis=1)
            half = np.sqrt(np.maximum(core.reach ** 2 - h ** 2, 0.0))
            a, c = np.maximum(t0, b - half), np.minimum(t1, b + half)
            rays = np.flatnonzero((c > a) & (h < core.reach))
            hh = np.maximum(h[rays], 1e-6 * core.reach)
            lo, hi = np.arctan((a[rays] - b[rays]) / hh), np.arctan((c[rays] - b[rays]) / hh)
            theta = lo[:, None] + (hi - lo)[:, None] * fraction[None]
            t = b[rays, None] + hh[:, None] * np.tan(theta)
            dt = hh[:, None] * (hi - lo)[:, None] / VIEW_NODES / np.cos(theta) ** 2
            x = (origins[rays, None] + t[..., None] * directions[rays, None]).reshape(-1, 3)
            index, weight = grid.trilinear(x)
            self.parts.append((rays, core.lookup(np.linalg.norm(x - s, axis=-1)), _rows(weight, index, grid.count),
                               core.lookup(np.linalg.norm(centres - s, axis=-1)), dt.ravel(),
                               (t - fog_start[rays, None]).ravel()))

    def __call__(self, table: np.ndarray, sigma_t: float) -> np.ndarray:
        """(P, N, ORDERS) at sigma_t, from the cores' tables at it (Core.table)."""
        out = np.zeros((self.count, len(self.parts), ORDERS))
        for n, (rays, exact, trilinear, cells, dt, depth) in enumerate(self.parts):
            if len(rays):
                nodes = exact @ table[n].T - trilinear @ (cells @ table[n].T)
                weight = (dt * np.exp(-sigma_t * depth)).reshape(len(rays), VIEW_NODES)
                # the weighted sum over each ray's nodes in one pass (the street: 25% of the call)
                out[rays, n] = np.einsum("rjk,rj->rk", nodes.reshape(len(rays), VIEW_NODES, ORDERS), weight)
        return out
