"""Light that surfaces pass to one another without scattering on the way: inter-reflection.

transport.py lets surfaces light the fog and the fog light surfaces; a path tracer also carries a
wall's reflection straight to the ground. Without fog that is a sixth to a quarter of the street
example's road brightness (Mitsuba, max_depth 64 against 2), and the P1 grid cannot carry it: a
flat surface would light itself through its own cells. So surfels (surfels.py) are merged into
clusters, one per grid cell and normal direction, and exchange radiosity B (exitance, the
surfaces' kd times their irradiance) point to point:

    E_j = sum_i B_i A_i cos_i cos_j exp(-sigma_t r_ij) / (pi r_ij^2 + A_i),

the disc form factor (the point-to-disc one on its axis, A / (pi r^2 + A), finite as r -> 0) with
the fog's transmittance between them; clusters facing away from each other exchange nothing, and
geometry does not occlude (as in the rest of the indirect light). B bounces on between surfaces
(E -> kd E -> ...) until a bounce adds less than `TOLERANCE`, the rest summed as the geometric tail
of the last two bounces' ratio. What arrives raises each surfel's
radiosity (so it lights the fog too), and the part that surfaces receive is written into the fields
receivers read, phi_v / 4 + n . F_v / 2 (transport.Orders fog and flux): a + n . b fitted per cell
to the clusters around it (least squares with the trilinear weights the receivers read with), so
that renders (shaders/indirect.glsl) and trials read the same.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from scipy import sparse, spatial

TOLERANCE = 1e-2            # a bounce's share of the total at which the exchange stops (the rest: its geometric tail)
MAX_BOUNCES = 8
MOST_CLUSTERS = 3000        # dense pairs: 9M of them at most
RIDGE = 1e-3                # of a cell's weight, keeps its directional part from fitting noise


@dataclasses.dataclass(frozen=True)
class Exchange:
    """The clusters of a set of surfels on a grid and what does not depend on sigma_t (module
    docstring): `member` (clusters, S) the area-weighted mean over a cluster's surfels, `of` each
    surfel's cluster, `form` (senders, receivers) the form factors without the fog, `distance`
    between clusters, `kd` (clusters, 3), and the per-cell fit of a + n . b (`design`, `inverse`)."""

    member: sparse.csr_matrix
    of: np.ndarray
    form: np.ndarray
    distance: np.ndarray
    kd: np.ndarray
    gather_t: sparse.csr_matrix      # (cells, clusters) trilinear weights, transposed
    design: np.ndarray               # (clusters, 4): 1 and the normal
    inverse: np.ndarray              # (cells, 4, 4) inverse normal equations (zero where no cluster)

    def __len__(self) -> int:
        return len(self.kd)

    @classmethod
    def of_surfels(cls, grid, surfels, offset: float) -> "Exchange | None":
        """The clusters of `surfels` (None where there are fewer than two), their fit to the cells
        read `offset` cells out along each normal, as transport.SurfelMaps reads them."""
        if len(surfels) < 2:
            return None
        cell = grid.cell_of(surfels.position)
        scale = 1
        while True:     # coarser cells until the dense pairs fit
            coarse = np.stack(np.unravel_index(cell, grid.shape), 1) // scale
            key = np.concatenate([coarse, np.round(surfels.normal * 2).astype(np.int64)], axis=1)
            _, of, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
            if len(counts) <= MOST_CLUSTERS:
                break
            scale *= 2
        of = of.ravel()
        n_c, S = len(counts), len(surfels)
        area = np.bincount(of, weights=surfels.area, minlength=n_c)
        weights = surfels.area / area[of]
        member = sparse.csr_matrix((weights, (of, np.arange(S))), shape=(n_c, S))
        position = member @ surfels.position
        normal = member @ surfels.normal
        normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-30)
        kd = member @ surfels.kd
        # Pairs as (clusters, clusters) matrices only: (x_j - x_i) . n = x_j . n - x_i . n.
        distance = spatial.distance.cdist(position, position)                   # sender i, receiver j
        along = normal @ position.T                                             # [i, j] = x_j . n_i, so [j, i] = x_i . n_j
        own = np.einsum("ck,ck->c", position, normal)
        # Clusters at one point (a cell's two normals on a corner) pass each other nothing; the
        # cosines of clusters nearly at one point are rounding's, kept within [0, 1].
        apart = distance > 0
        cos_i = np.divide(along - own[:, None], distance, out=np.zeros_like(distance), where=apart).clip(0.0, 1.0)
        cos_j = np.divide(along.T - own[None, :], distance, out=np.zeros_like(distance), where=apart).clip(0.0, 1.0)
        form = area[:, None] * cos_i * cos_j / (math.pi * distance ** 2 + area[:, None])
        np.fill_diagonal(form, 0.0)
        gather = grid.gather(position + offset * grid.spacing * normal)
        design = np.concatenate([np.ones((n_c, 1)), normal], axis=1)
        outer = np.einsum("ca,cb->cab", design, design).reshape(n_c, 16)
        normal_eq = (gather.T @ outer).reshape(-1, 4, 4)
        total = normal_eq[:, 0, 0]
        empty = (total <= 0)[:, None, None]
        ridge = RIDGE * total[:, None, None] * np.diag([0.0, 1.0, 1.0, 1.0]) + empty * np.eye(4)
        inverse = np.linalg.inv(normal_eq + ridge) * ~empty
        return cls(member, of, form.astype(np.float32), distance.astype(np.float32), kd,
                   gather.T.tocsr(), design, inverse)

    def at(self, sigma_t: float) -> np.ndarray:
        """(senders, receivers) transfer with the fog's transmittance at sigma_t."""
        return self.form * np.exp(-np.float32(sigma_t) * self.distance)

    def __call__(self, transfer: np.ndarray, B: np.ndarray):
        """What radiosities B (lights * 3 channels, S) of surfels pass on through `transfer` (`at`),
        bouncing: the radiosity each surfel gains (rows, S), and the fields a + n . b that receivers
        read of the irradiance that reaches them: (rows, cells) a and (3, rows, cells) b."""
        rows = B.shape[0]
        kd = np.tile(self.kd.T, (rows // 3, 1))                                 # (rows, clusters), light-major
        b = np.ascontiguousarray((self.member @ B.T).T, np.float32)             # (rows, clusters)
        total, last = np.zeros(b.shape), None
        for _ in range(MAX_BOUNCES):
            E = (b @ transfer).astype(np.float64)                                # (rows, receivers)
            total += E
            size = np.abs(E).sum()
            if size <= TOLERANCE * max(np.abs(total).sum(), 1e-300):
                if last:
                    q = min(size / last, 0.9)
                    total += E * (q / (1.0 - q))
                break
            last, b = size, np.ascontiguousarray(kd * E, np.float32)
        gained = kd[:, self.of] * total[:, self.of]                                        # (rows, S)
        rhs = self.gather_t @ np.einsum("rc,ca->cra", total, self.design).reshape(len(self), -1)
        coef = self.inverse @ rhs.reshape(-1, rows, 4).transpose(0, 2, 1)                   # (cells, 4, rows)
        return gained, coef[:, 0].T, np.transpose(coef[:, 1:], (1, 2, 0))
