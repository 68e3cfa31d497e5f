"""Surface samples for the indirect light: points spread over the scene's geometry inside the grid.

Each surfel stands for an equal share of the surface area around it and reflects diffusely (kd / pi)
what reaches it: the lights' direct irradiance (from the GPU, usdfog/render/renderer.py `direct_light`) and
the light the fog scatters onto it (transport.py). A closed mesh reflects on its outside only (its
normals' side); an open one, a ground quad, on both sides, each side a surfel of its own. A side
whose reflection leaves the grid's region (the outside of a wall the fog box ends at, a ground's
underside) has no fog to light and is left out: the grid would take its light in at its edge cells,
through the wall.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ..scene import Scene
from .glossy import lobe_albedo
from .grid import Grid

PER_CELL_FACE = 4.0         # surfels per cell face of area (grid spacing^2)
MOST = 24000
OFFSET = 0.5                # cells out from a surface at which it meets the grid (transport.SurfelMaps)
_SEED = 20261221            # deterministic: the same scene gives the same surfels


@dataclasses.dataclass(frozen=True)
class Surfels:
    position: np.ndarray    # (S, 3) world
    normal: np.ndarray      # (S, 3) world unit normal of the side it reflects on
    kd: np.ndarray          # (S, 3) diffuse albedo
    area: np.ndarray        # (S,) world area it stands for
    ks: np.ndarray | None = None      # (S, 3) the GGX lobe's albedo at normal incidence (glossy.py); None: 0
    alpha: np.ndarray | None = None   # (S,) its roughness

    def __post_init__(self):
        if self.ks is None:
            object.__setattr__(self, "ks", np.zeros_like(self.kd))
        if self.alpha is None:
            object.__setattr__(self, "alpha", np.ones(len(self.area)))

    def __len__(self) -> int:
        return len(self.area)

    def diffuse_albedo(self) -> np.ndarray:
        """(S, 3) the albedo for light that arrives from every direction, the fog's: kd + ks A(alpha),
        A the GGX lobe's hemispherical albedo (glossy.lobe_albedo). The lights' direct light is
        reflected by kd alone here: its glossy part leaves along the mirror direction (glossy.py)."""
        albedo = np.array(self.kd, np.float64)
        for a in np.unique(self.alpha[self.ks.max(axis=1) > 0]) if len(self) else ():
            pick = self.alpha == a
            albedo[pick] += self.ks[pick] * lobe_albedo(float(a))
        return albedo

    @classmethod
    def none(cls) -> "Surfels":
        empty = np.zeros((0, 3))
        return cls(empty, empty, empty, np.zeros(0))

    @classmethod
    def of(cls, scene: Scene, grid: Grid, most: int = MOST) -> "Surfels":
        """Area-uniform samples of every triangle that lies in the grid's region."""
        tris, normals, kd, ks, alpha, sides = [], [], [], [], [], []
        # Within half a cell of the grid (a ground it starts at, whose fog region may end just
        # above it): the grid's edge cells hold their light.
        margin = 0.5 * grid.cell
        lo, hi = grid.lo - margin, grid.lo + grid.cell * np.asarray(grid.shape) + margin
        for mesh in scene.meshes:
            if not len(mesh.positions):
                continue
            centre = grid.box(mesh.positions.mean(axis=1).astype(np.float64))
            keep = np.all((centre >= lo) & (centre <= hi), axis=1)
            if not keep.any():
                continue
            t = mesh.positions[keep].astype(np.float64)
            n = mesh.normals[keep].astype(np.float64).mean(axis=1)
            n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)
            tris.append(t)
            normals.append(n)
            kd.append(np.broadcast_to(np.asarray(mesh.material.kd, np.float64), (len(t), 3)))
            ks.append(np.broadcast_to(np.asarray(mesh.material.ks, np.float64), (len(t), 3)))
            alpha.append(np.full(len(t), float(mesh.material.alpha)))
            sides.append(np.full(len(t), 1 if _closed(mesh.positions) else 2))
        if not tris:
            return cls.none()
        tris, normals, kd, ks, alpha, sides = map(np.concatenate, (tris, normals, kd, ks, alpha, sides))
        area = 0.5 * np.linalg.norm(np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]), axis=1)
        total = float(area.sum())
        if total <= 0:
            return cls.none()
        count = int(np.clip(PER_CELL_FACE * total / grid.spacing ** 2, 64, most))
        rng = np.random.default_rng(_SEED)
        # Stratified by area: each triangle gets floor(its share) samples, the remainder by chance.
        share = area / total * count
        per = np.floor(share).astype(np.int64)
        extra = rng.random(len(share)) < share - per
        per += extra
        which = np.repeat(np.arange(len(tris)), per)
        u, v = rng.random(len(which)), rng.random(len(which))
        flip = u + v > 1.0
        u[flip], v[flip] = 1.0 - u[flip], 1.0 - v[flip]
        t = tris[which]
        position = t[:, 0] + u[:, None] * (t[:, 1] - t[:, 0]) + v[:, None] * (t[:, 2] - t[:, 0])
        each = np.full(len(which), total / max(len(which), 1))
        normal, albedo, two = normals[which], kd[which], sides[which] == 2
        lobe, roughness = ks[which], alpha[which]
        # The second side of open meshes: the same points, facing the other way.
        position = np.concatenate([position, position[two]])
        normal = np.concatenate([normal, -normal[two]])
        albedo = np.concatenate([albedo, albedo[two]])
        lobe, roughness = np.concatenate([lobe, lobe[two]]), np.concatenate([roughness, roughness[two]])
        each = np.concatenate([each, each[two]])
        faces_fog = grid.contains(position + OFFSET * grid.spacing * normal)
        return cls(position[faces_fog], normal[faces_fog], albedo[faces_fog], each[faces_fog],
                   lobe[faces_fog], roughness[faces_fog])


def _closed(positions: np.ndarray) -> bool:
    """Whether every edge of the triangles is shared by exactly two of them (a closed surface)."""
    scale = float(np.abs(positions).max()) or 1.0
    key = np.round(positions.reshape(-1, 3) / (1e-6 * scale)).astype(np.int64)
    _, vertex = np.unique(key, axis=0, return_inverse=True)
    tri = vertex.reshape(-1, 3)
    edges = np.sort(np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]]), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    return bool(len(counts)) and bool(np.all(counts == 2))
