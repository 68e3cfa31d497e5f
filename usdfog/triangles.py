"""Rays and segments against triangle soups (T, 3, 3), in numpy: Moller-Trumbore over every pair,
in blocks of CHUNK ray-triangle pairs. For the few thousand rays a fit's set-up casts (the grid's
solids, a window's openings, the pixels that show a light's surface), not for a render."""

from __future__ import annotations

import numpy as np

CHUNK = 1 << 20             # ray-triangle pairs per block
SEGMENTS = 256              # segments per group of `blocked`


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
            out[group] = crossings(tri[near], starts[group], ends[group] - starts[group], 1.0) > 0
    return out


def crossings(tri: np.ndarray, origins: np.ndarray, directions: np.ndarray, t_max: float) -> np.ndarray:
    """(N,) how many triangles each ray o + t d meets at 0 < t < t_max (Moller-Trumbore)."""
    v0, e1, e2 = tri[:, 0], tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    scale = np.maximum(np.linalg.norm(e1, axis=1) * np.linalg.norm(e2, axis=1), 1e-300)
    count = np.zeros(len(origins), np.int64)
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
        count[start:start + step] = np.sum(ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0) & (t < t_max), axis=1)
    return count
