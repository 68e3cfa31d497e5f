"""The share of each grid cell that is fog and not the inside of a closed mesh.

The grid's fields fill the whole fog box, solids too: a building block in the fog is, to the
transport, fog that scatters the light passing through it, though a path tracer's light never enters
it. Cells inside closed meshes (every edge shared by two triangles: cubes, blocks, closed posts)
therefore scatter nothing: their emission is weighted by the share of their subsample points that
lie outside every closed mesh (transport.solve's `fog_share`). Open meshes (a ground quad, a wall
with one side) bound no inside and count as fog on both sides.

The inside test is the parity of a ray's crossings (along a fixed direction off every axis, so that
it meets no edge of an axis-aligned mesh exactly).
"""

from __future__ import annotations

import numpy as np

from ..triangles import crossings

DIRECTION = np.array([0.8017, 0.4279, 0.4173])     # the parity rays' direction: off every axis and diagonal


def closed(triangles: np.ndarray) -> bool:
    """Whether a triangle soup (T, 3, 3) is closed: every edge is shared by exactly two triangles
    (vertices matched after rounding to 1e-6 of the mesh's size)."""
    if len(triangles) < 4:
        return False
    size = float(np.ptp(triangles.reshape(-1, 3), axis=0).max()) or 1.0
    keys = np.round(triangles.reshape(-1, 3) / (1e-6 * size)).astype(np.int64)
    _, vertex = np.unique(keys, axis=0, return_inverse=True)
    vertex = vertex.reshape(-1, 3)
    edges = np.sort(np.concatenate([vertex[:, [0, 1]], vertex[:, [1, 2]], vertex[:, [2, 0]]]), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    return bool(np.all(counts == 2))


def inside(triangles: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Whether each point (N, 3) lies inside the closed mesh `triangles` (T, 3, 3): an odd number of
    crossings along DIRECTION (Moller-Trumbore)."""
    points = np.asarray(points, np.float64)
    tri = np.asarray(triangles, np.float64)
    lo, hi = tri.reshape(-1, 3).min(axis=0), tri.reshape(-1, 3).max(axis=0)
    candidate = np.all((points >= lo) & (points <= hi), axis=1)     # outside the bounds: outside
    out = np.zeros(len(points), bool)
    p = points[candidate]
    if len(p):
        out[candidate] = crossings(tri, p, np.broadcast_to(DIRECTION, p.shape), np.inf) % 2 == 1
    return out


def fog_share(grid, meshes, per_axis: int = 2) -> np.ndarray | None:
    """(cells,) the share of each cell's per_axis^3 subsample points outside every closed mesh, or
    None where no closed mesh takes any (every cell all fog)."""
    points = grid.subsamples(per_axis)
    flat = points.reshape(-1, 3)
    solid = np.zeros(len(flat), bool)
    for mesh in meshes:
        if len(mesh.positions) and closed(mesh.positions):
            solid |= inside(mesh.positions, flat)
    if not solid.any():
        return None
    return 1.0 - solid.reshape(points.shape[:2]).mean(axis=1)
