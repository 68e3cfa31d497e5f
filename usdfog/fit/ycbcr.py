"""A JPEG target compared in its own domain (FitOptions.jpeg_residual "ycbcr", issue 19 point 4).

Why. A JPEG's error is per plane (usdfog/jpeg.py): the Y plane's per image pixel, Cb's and Cr's per
pixel of the file's chroma planes (half resolution each way at 4:2:0), each plane's rounding
independent of the others'. In display RGB every channel carries all three planes' errors, and
the pre-filter (patterns.JPEG_ORDERS) only averages the chroma error down, the same weight
wherever it is large or small. Taken to the file's own YCbCr (JFIF BT.601: the inverse of the
decoder's RGB = Y + CB Cb + CR Cr, so each plane's error lands in its own row), the residuals are:

- Y per sample;
- Cb and Cr, each the mean over a pattern's samples in one of the file's chroma DCT blocks (8 chroma
  pixels each way: 16x16 image pixels at 4:2:0), where a plane's error is mostly its few low
  frequencies' and shared by every sample there;
- a clipped glow sample's one-sided brightness residual as it is (Objective: it has no chroma);

each divided by its sigma under the block model at the target (the Y, Cb or Cr plane's variance in
that combination, the white 8-bit rounding included), so that least squares weighs every residual
by its inverse variance in the domain where the errors are nearly independent. The samples are read
bilinearly (no pre-filter: the chroma blocks average instead). The map is fixed (linear in the RGB
objective's residuals, built once), so Problem applies it to residuals, Jacobians and the error
model's covariances alike (scaled to the objective's residuals' size, which the determinacy test
assumes), and the uncertainty, threshold and residual check follow.

Measured against the pre-filter on five of benchmarks/references.py's families (quality 85, seeds
0-4: benchmarks/results/references_ycbcr.md): a third of the fit time and its sigmas hold, but the
median largest error is worse in four families of five, so it is not the default.
"""

from __future__ import annotations

import numpy as np
import scipy   # its submodules load on first use: commands that end early start without them

from ..jpeg import CB, CR

BLOCK = 8                    # chroma pixels per DCT block, each way


def rgb_to_ycbcr() -> np.ndarray:
    """(3, 3): display RGB differences to Y, Cb, Cr (rows), the inverse of the decoder's transform."""
    return np.linalg.inv(np.column_stack([np.ones(3), CB, CR]))


def chroma_groups(points: np.ndarray, step: tuple[int, int], pattern: np.ndarray) -> np.ndarray:
    """Which chroma average each target sample joins (an id): its pattern's samples in one of the
    file's chroma DCT blocks, for target points (N, 2: x, y in image pixels), a file whose chroma
    pixel is `step` (x, y) image pixels, and each sample's pattern (N,)."""
    bx = np.floor(points[:, 0] / (step[0] * BLOCK)).astype(np.int64)
    by = np.floor(points[:, 1] / (step[1] * BLOCK)).astype(np.int64)
    per_row, blocks = int(bx.max(initial=0)) + 1, int(by.max(initial=0)) + 1
    return (pattern * blocks + by) * per_row + bx


def transform(owners: np.ndarray, one_sided: np.ndarray, groups: np.ndarray | None,
              covariance: np.ndarray) -> tuple[scipy.sparse.csr_matrix, np.ndarray]:
    """The whitened YCbCr residuals as a map A (R', R) of the RGB objective's residuals (R: three per
    sample, `owners` their samples), and the sample each new residual's first term reads (R',).
    `one_sided` (R // 3): triplets whose first residual is a clipped sample's bound alone; `groups`
    (N samples): which chroma average a sample joins (None: a greyscale file, luma alone);
    `covariance` (R, R): the RGB residuals' under the block model at the target."""
    M = rgb_to_ycbcr()
    triplet = np.arange(len(owners) // 3)
    rows, cols, vals, first = [], [], [], []

    def add(columns, weights):
        rows.append(np.full(len(columns), len(first)))
        cols.append(columns)
        vals.append(weights)
        first.append(owners[columns[0]])

    for k in triplet:
        if one_sided[k]:
            add(np.array([3 * k]), np.ones(1))
        else:
            add(3 * k + np.arange(3), M[0])
    if groups is not None:
        two_sided = triplet[~one_sided]
        keys = groups[owners[3 * two_sided]]
        for key in np.unique(keys):
            members = two_sided[keys == key]
            columns = (3 * members[:, None] + np.arange(3)).ravel()
            for plane in M[1:]:
                add(columns, np.tile(plane, len(members)) / len(members))
    T = scipy.sparse.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                                shape=(len(first), len(owners)))
    variance = np.asarray((T @ covariance) * T.toarray()).sum(axis=1)
    keep = variance > 0          # a residual no error reaches has no sigma to weigh it by
    scale = scipy.sparse.diags(1.0 / np.sqrt(variance[keep]))
    return (scale @ T[keep]).tocsr(), np.asarray(first)[keep]
