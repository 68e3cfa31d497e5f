"""The voxel grid the indirect light is solved on, and the linear maps between it and the scene.

The grid is uniform in the fog box's own space (Medium.world_from_box), so that a world-space offset
between two cells depends only on their index offset and the transport is a convolution (kernels.py).
It covers the part of the box the scene can see: the box clipped to the region around the camera,
what it sees of the box, the lights and the geometry, grown by as much again (light scattered farther away than that comes
back through a whole scene's width of fog, and its share is below what the grid resolves anyway).

Values live at cell centres. A field is read at a point by trilinear interpolation (`gather`),
clamped to the grid's edge cells beyond them; a point source is spread onto the cells by the
transpose of the same weights (`splat`), which keeps its total. Both are sparse matrices, built once
per set of points: a trial only multiplies.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import scipy   # its submodules load on first use: commands that end early start without them

from .. import camera as cam
from ..scene import Scene

MAX_CELLS = 6000            # the grid's cell budget (benchmarks/multiple.py charts its cost and error)
NODES_PER_CELL = 2.0        # the view integral's midpoints per cell length (shaders/indirect.glsl too)
MOST_NODES = 256            # and at most this many per ray
_GROW = 1.0                 # the region of interest is grown by this fraction of its size on every side
SEEN_DEPTH = 8.0            # optical depth along the view rays beyond which the grid need not reach
GROW_DEPTH = 4.0            # mean free paths the region grows by, at most
GROUND_SHARE = 0.2          # of the upward-facing area, that a ground the grid starts at holds


@dataclasses.dataclass(frozen=True)
class Grid:
    """`shape` cells over [lo, lo + shape * cell] of the fog box's space.

    | field          | meaning |
    |---|---|
    | world_from_box | the fog box's 4x4 affine transform (Medium.world_from_box) |
    | lo             | the grid's lower corner, box space |
    | cell           | a cell's size along each box axis, box space |
    | shape          | cells along each box axis |
    """

    world_from_box: np.ndarray
    lo: np.ndarray
    cell: np.ndarray
    shape: tuple[int, int, int]

    @classmethod
    def for_scene(cls, scene: Scene, max_cells: int = MAX_CELLS, sigma_t: float | None = None) -> "Grid":
        """The grid over the part of `scene`'s fog box around its camera, lights and geometry
        (module docstring), with at most `max_cells` cells of near-cubic world-space shape. With
        `sigma_t`, what the camera sees of the box ends at an optical depth of SEEN_DEPTH, and the
        region grows by at most GROW_DEPTH mean free paths: in dense fog the rest is dark."""
        medium = scene.medium
        if medium is None:
            raise ValueError("a grid needs a fog box")
        box_from_world = medium.box_from_world
        reach = SEEN_DEPTH / sigma_t if sigma_t else np.inf
        points = [scene.camera.world_from_camera[:3, 3], _seen(scene, reach)]
        points += [l.position for l in scene.lights if l.local]
        points += [m.positions.reshape(-1, 3) for m in scene.meshes if len(m.positions)]
        points = np.vstack([np.atleast_2d(p) for p in points]).astype(np.float64)
        inside = points @ box_from_world[:3, :3].T + box_from_world[:3, 3]
        lo, hi = np.asarray(medium.box_min, np.float64), np.asarray(medium.box_max, np.float64)
        seen_lo, seen_hi = np.clip(inside.min(axis=0), lo, hi), np.clip(inside.max(axis=0), lo, hi)
        grow = min(_GROW * (seen_hi - seen_lo).max(), GROW_DEPTH / sigma_t if sigma_t else np.inf)
        region_lo, region_hi = np.maximum(lo, seen_lo - grow), np.minimum(hi, seen_hi + grow)
        region_lo = _above_ground(scene, region_lo, region_hi)
        size = region_hi - region_lo
        # World length of a box-space unit along each box axis: cells near-cubic in the world.
        stretch = np.linalg.norm(medium.world_from_box[:3, :3], axis=0)
        world = np.maximum(size * stretch, 1e-9 * float((size * stretch).max()))
        shape = near_cubic(world, max_cells)
        return cls(np.asarray(medium.world_from_box, np.float64), region_lo, size / np.asarray(shape), shape)

    @property
    def count(self) -> int:
        return int(np.prod(self.shape))

    @property
    def edges(self) -> np.ndarray:
        """A cell's edge vectors in the world, as columns (3, 3)."""
        return self.world_from_box[:3, :3] * self.cell[None, :]

    @property
    def volume(self) -> float:
        """A cell's world-space volume."""
        return float(abs(np.linalg.det(self.edges)))

    @property
    def spacing(self) -> float:
        """The longest world-space edge of a cell."""
        return float(np.linalg.norm(self.edges, axis=0).max())

    def centres(self) -> np.ndarray:
        """World positions of the cell centres, (count, 3) in C order of the shape."""
        idx = np.stack(np.meshgrid(*[np.arange(n) for n in self.shape], indexing="ij"), -1).reshape(-1, 3)
        return self.world(self.lo + (idx + 0.5) * self.cell)

    def world(self, box_points: np.ndarray) -> np.ndarray:
        return box_points @ self.world_from_box[:3, :3].T + self.world_from_box[:3, 3]

    def box(self, world_points: np.ndarray) -> np.ndarray:
        box_from_world = np.linalg.inv(self.world_from_box)
        return np.asarray(world_points, np.float64) @ box_from_world[:3, :3].T + box_from_world[:3, 3]


    def contains(self, world_points: np.ndarray) -> np.ndarray:
        """Whether each world point (N, 3) lies in the grid's region."""
        f = (self.box(world_points) - self.lo) / self.cell
        return np.all((f >= 0.0) & (f <= np.asarray(self.shape)), axis=1)

    def subsamples(self, per_axis: int) -> np.ndarray:
        """World positions of per_axis^3 points spread evenly over each cell (the midpoint rule of a
        cell average), (count, per_axis^3, 3)."""
        s = (np.arange(per_axis) + 0.5) / per_axis
        offsets = np.stack(np.meshgrid(s, s, s, indexing="ij"), -1).reshape(1, -1, 3)
        idx = np.stack(np.meshgrid(*[np.arange(n) for n in self.shape], indexing="ij"), -1).reshape(-1, 1, 3)
        return self.world(self.lo + (idx + offsets) * self.cell)

    def trilinear(self, world_points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The 8 cells (flat indices, (N, 8)) and weights (N, 8) that interpolate a field at each
        point, clamped to the edge cells beyond the outermost centres."""
        f = (self.box(world_points) - self.lo) / self.cell - 0.5
        index, weight = [], []
        for axis, n in enumerate(self.shape):
            u = np.clip(f[:, axis], 0.0, n - 1)
            low = np.minimum(u.astype(np.int64), max(n - 2, 0))
            t = u - low if n > 1 else np.zeros_like(u)
            index.append(np.stack([low, np.minimum(low + 1, n - 1)]))        # (2, N)
            weight.append(np.stack([1.0 - t, t]))
        nx, ny, nz = self.shape
        flat = (index[0][:, None, None] * ny + index[1][None, :, None]) * nz + index[2][None, None, :]
        w = weight[0][:, None, None] * weight[1][None, :, None] * weight[2][None, None, :]
        return flat.reshape(8, -1).T, w.reshape(8, -1).T

    def gather(self, world_points: np.ndarray) -> scipy.sparse.csr_matrix:
        """(N, count) trilinear interpolation weights at the points (`trilinear`)."""
        index, weight = self.trilinear(world_points)
        return scipy.sparse.csr_matrix((weight.ravel(), index.ravel(), np.arange(0, 8 * len(index) + 1, 8)),
                                       shape=(len(index), self.count))

    def cell_of(self, world_points: np.ndarray) -> np.ndarray:
        """The flat index of the cell each point lies in (clamped to the grid)."""
        f = np.floor((self.box(world_points) - self.lo) / self.cell).astype(np.int64)
        f = np.clip(f, 0, np.asarray(self.shape) - 1)
        return np.ravel_multi_index(f.T, self.shape)

    def span(self, origins: np.ndarray, directions: np.ndarray, t_max: np.ndarray | None = None):
        """The parameter interval of each ray o + t d inside the grid's region, [t0, t1] (t0 >= 0;
        empty where t1 <= t0), cut at t_max."""
        box_from_world = np.linalg.inv(self.world_from_box)
        o = np.asarray(origins, np.float64) @ box_from_world[:3, :3].T + box_from_world[:3, 3]
        d = np.asarray(directions, np.float64) @ box_from_world[:3, :3].T
        hi = self.lo + self.cell * np.asarray(self.shape)
        with np.errstate(divide="ignore", invalid="ignore"):
            a, b = (self.lo - o) / d, (hi - o) / d
        a, b = np.nan_to_num(a, nan=-np.inf), np.nan_to_num(b, nan=np.inf)
        t0 = np.maximum(np.minimum(a, b).max(axis=1), 0.0)
        t1 = np.maximum(a, b).min(axis=1)
        if t_max is not None:
            t1 = np.minimum(t1, t_max)
        return t0, t1

    def describe(self) -> str:
        return f"{self.shape[0]}x{self.shape[1]}x{self.shape[2]} cells of {self.spacing:.3g}"


def ray_nodes(grid: Grid, origins: np.ndarray, directions: np.ndarray, t_begin: np.ndarray, t_end: np.ndarray,
              per_cell: float = NODES_PER_CELL, most: int = MOST_NODES):
    """Midpoint nodes along each ray's segment [t_begin, t_end] (clipped to the grid), about
    `per_cell` per cell length and at most `most`: (ray index, t, dt) per node, flat arrays. The
    view integral of a field is then sum dt * exp(-sigma_t t_fog) * field(x(t)) (transport.py)."""
    t0, t1 = grid.span(origins, directions)
    t0, t1 = np.maximum(t0, t_begin), np.minimum(t1, t_end)
    length = np.maximum(t1 - t0, 0.0)
    count = np.where(length > 0, np.clip(np.ceil(per_cell * length / grid.spacing), 1, most), 0).astype(np.int64)
    ray = np.repeat(np.arange(len(count)), count)
    first = np.repeat(np.cumsum(count) - count, count)
    k = np.arange(int(count.sum())) - first
    dt = (length / np.maximum(count, 1))[ray]
    t = t0[ray] + (k + 0.5) * dt
    return ray, t, dt


def near_cubic(world: np.ndarray, cells: int) -> tuple[int, int, int]:
    """Cells per axis for a box of world extents `world` with about `cells` cells of near-cubic shape."""
    side = (float(np.prod(world)) / cells) ** (1.0 / 3.0)
    return tuple(int(max(1, math.floor(w / side))) for w in world)


def _above_ground(scene: Scene, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """The region's lower corner raised to the ground where it has one: the lowest horizontal
    surface, facing up, that holds GROUND_SHARE of the geometry's upward-facing area, with the
    camera and the lights above it. Fog below a ground is fog no light reaches (the ground shadows it
    from everything above), and cells that straddle the ground would average its lit side with it:
    the fog a camera sees at a grazing angle just above a lit ground is where a grid is coarsest."""
    medium = scene.medium
    box_from_world = medium.box_from_world
    up_world = np.array([0.0, 0.0, 1.0]) if scene.up_axis == "Z" else np.array([0.0, 1.0, 0.0])
    up_box = box_from_world[:3, :3] @ up_world
    axis = int(np.argmax(np.abs(up_box)))
    if abs(up_box[axis]) < 0.999 * np.linalg.norm(up_box):
        return lo                                   # the box is not upright: no axis to cut along
    sign = np.sign(up_box[axis])
    heights, areas = [], []
    for mesh in scene.meshes:
        if not len(mesh.positions):
            continue
        tris = mesh.positions.astype(np.float64)
        n = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
        area = 0.5 * np.linalg.norm(n, axis=1)
        facing = (np.abs(n @ up_world) >= 0.999 * 2 * area) & (area > 0)
        if facing.any():
            box = (tris[facing].reshape(-1, 3) @ box_from_world[:3, :3].T + box_from_world[:3, 3]).reshape(-1, 3, 3)
            heights.append(box[:, :, axis].mean(axis=1))
            areas.append(area[facing])
    if not heights:
        return lo
    heights, areas = np.concatenate(heights), np.concatenate(areas)
    inside = (heights > lo[axis]) & (heights < hi[axis])
    if not inside.any():
        return lo
    level = np.round(heights * sign / (1e-3 * (hi[axis] - lo[axis]))) * (1e-3 * (hi[axis] - lo[axis])) * sign
    levels, which = np.unique(level[inside], return_inverse=True)
    share = np.bincount(which, areas[inside]) / areas.sum()
    big = levels[share >= GROUND_SHARE]
    if not len(big) or sign < 0:
        return lo
    ground = float(big.min())
    above = [scene.camera.world_from_camera[:3, 3]] + [l.position for l in scene.lights if l.local]
    if any((box_from_world[:3, :3] @ p + box_from_world[:3, 3])[axis] <= ground for p in above):
        return lo
    out = lo.copy()
    out[axis] = max(lo[axis], ground)
    return out


def _seen(scene: Scene, reach: float = np.inf, rays: int = 9) -> np.ndarray:
    """Where a rays x rays lattice of the camera's rays enters and leaves the fog box (world points),
    at most `reach` into it: the part of the box the image shows."""
    medium, camera = scene.medium, scene.camera
    width, height = cam.default_resolution(camera, 64)
    s = (np.arange(rays) + 0.5) / rays
    pixels = np.stack(np.meshgrid(s * width, s * height), -1).reshape(-1, 2)
    origins, directions = cam.primary_rays(camera, width, height, pixels)
    enter, t1 = medium.interval(origins, directions)
    t0 = np.maximum(enter, 0.0)
    t1 = np.minimum(t1, t0 + reach)
    hit = t1 > t0
    ends = np.concatenate([origins[hit] + t0[hit, None] * directions[hit], origins[hit] + t1[hit, None] * directions[hit]])
    return ends if len(ends) else np.zeros((0, 3))
