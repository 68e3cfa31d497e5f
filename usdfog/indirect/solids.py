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

DIRECTION = np.array([0.8017, 0.4279, 0.4173])     # the parity rays' direction: off every axis and diagonal
CHUNK = 1 << 20                                     # point-triangle pairs per block of the parity test
SEGMENTS = 256                                      # segments per group of `blocked`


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
        out[candidate] = _crossings(tri, p, np.broadcast_to(DIRECTION, p.shape), np.inf) % 2 == 1
    return out


def blocked(triangles: np.ndarray, starts: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """Whether each segment from starts (N, 3) to ends (N, 3) crosses a triangle of (T, 3, 3).
    Short segments: they are tested in spatially sorted groups of SEGMENTS, each against the
    triangles whose bounds meet the group's."""
    starts, ends = np.asarray(starts, np.float64), np.asarray(ends, np.float64)
    out = np.zeros(len(starts), bool)
    if not len(triangles) or not len(starts):
        return out
    tri = np.asarray(triangles, np.float64)
    t_lo, t_hi = tri.min(axis=1), tri.max(axis=1)
    order = np.lexsort(np.round(starts / max(float(np.ptp(starts, axis=0).max()), 1e-30) * 16).T)
    for begin in range(0, len(order), SEGMENTS):
        group = order[begin:begin + SEGMENTS]
        lo = np.minimum(starts[group], ends[group]).min(axis=0)
        hi = np.maximum(starts[group], ends[group]).max(axis=0)
        near = np.all((t_hi >= lo) & (t_lo <= hi), axis=1)
        if near.any():
            out[group] = _crossings(tri[near], starts[group], ends[group] - starts[group], 1.0) > 0
    return out


def _crossings(tri: np.ndarray, origins: np.ndarray, directions: np.ndarray, t_max: float) -> np.ndarray:
    """(N,) how many triangles each ray o + t d meets at 0 < t < t_max (Moller-Trumbore)."""
    v0, e1, e2 = tri[:, 0], tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    scale = np.maximum(np.linalg.norm(e1, axis=1) * np.linalg.norm(e2, axis=1), 1e-300)
    crossings = np.zeros(len(origins), np.int64)
    step = max(1, CHUNK // max(len(v0), 1))
    for start in range(0, len(origins), step):
        d = directions[start:start + step, None, :]                             # (n, 1, 3)
        h = np.cross(d, e2[None])                                              # (n, T, 3)
        a = np.einsum("tk,ntk->nt", e1, h)
        ok = np.abs(a) > 1e-12 * scale
        f = np.where(ok, 1.0, 0.0) / np.where(ok, a, 1.0)
        s = origins[start:start + step, None, :] - v0[None]                    # (n, T, 3)
        u = f * np.einsum("ntk,ntk->nt", s, h)
        q = np.cross(s, e1[None])
        v = f * np.einsum("nk,ntk->nt", d[:, 0], q)
        t = f * np.einsum("tk,ntk->nt", e2, q)
        crossings[start:start + step] = np.sum(ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0) & (t < t_max), axis=1)
    return crossings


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
