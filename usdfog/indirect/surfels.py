"""Surface samples for the indirect light: points spread over the scene's geometry inside the grid.

Each surfel stands for an equal share of the surface area around it and reflects diffusely (kd / pi)
what reaches it: the lights' direct irradiance (from the GPU, usdfog/render/renderer.py `direct_light`) and
the light the fog scatters onto it (transport.py). A closed mesh reflects on its outside only (its
normals' side); an open one, a ground quad, on both sides, each side a surfel of its own. A side
whose reflection leaves the grid's region (the outside of a wall the fog box ends at, a ground's
underside) has no fog to light and is left out: the grid would take its light in at its edge cells,
through the wall. A side outside the region whose light reaches it through an opening (a window's
reveal, the sides of its bars) is kept with the share that crosses the region's face (`_into_grid`).

A surfel's direct light is the mean over up to FINE samples of the surface around it (spread evenly
over each triangle; each sample goes to the nearest surfel of its mesh and side): the lights' direct
irradiance varies on a surfel's scale (a window's shafts and the bars' shadows on a floor, a spot's
cone on a reveal, the floor under a lamp), which one point per surfel leaves to chance
(tests/test_indirect.py: +55.6% of the closed form under a lamp 0.25 above a floor, +0.1% now).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from scipy import sparse, spatial

from ..scene import Scene
from .glossy import lobe_albedo
from .grid import Grid
from ..triangles import blocked

PER_CELL_FACE = 4.0         # surfels per cell face of area (grid spacing^2)
MOST = 24000
RAYS = 32                   # directions a side outside the grid's region tests its way into it by
FINE = 16                   # direct-light samples per surfel, at most
MOST_SAMPLES = 1 << 18      # direct-light samples in all, at most (times the emitters: Indirect's budget)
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
    samples: np.ndarray | None = None         # (F, 3) world points its direct light is the mean of; None: position
    sample_normal: np.ndarray | None = None   # (F, 3)
    sample_area: np.ndarray | None = None     # (F,) the area each stands for (its share in its surfel's mean)
    owner: np.ndarray | None = None           # (F,) the surfel each sample belongs to
    entry: np.ndarray | None = None           # (S, 3) the normal its light enters the grid with (`_into_grid`); None: normal

    def __post_init__(self):
        if self.ks is None:
            object.__setattr__(self, "ks", np.zeros_like(self.kd))
        if self.alpha is None:
            object.__setattr__(self, "alpha", np.ones(len(self.area)))
        if self.entry is None:
            object.__setattr__(self, "entry", self.normal)
        if self.samples is None:
            object.__setattr__(self, "samples", self.position)
            object.__setattr__(self, "sample_normal", self.normal)
            object.__setattr__(self, "sample_area", self.area)
            object.__setattr__(self, "owner", np.arange(len(self.area)))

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

    def irradiance(self, direct: np.ndarray) -> np.ndarray:
        """(S, E, 4) the surfels' direct light from `direct` (F, E, 4) at the samples (renderer.direct_light):
        rgb the area-weighted mean, w (the fog path's length) the irradiance-weighted mean, so that
        E exp(-sigma_t w) is the mean of the samples' to first order in sigma_t times their spread."""
        S = len(self)
        weight = sparse.csr_matrix((self.sample_area / np.maximum(self.area[self.owner], 1e-300),
                                    (self.owner, np.arange(len(self.owner)))), shape=(S, len(self.owner)))
        F, E = direct.shape[:2]
        rgb = direct[..., :3].astype(np.float64)
        out = np.empty((S, E, 4), np.float32)
        out[..., :3] = (weight @ rgb.reshape(F, -1)).reshape(S, E, 3)
        power = rgb.sum(axis=2)                                                   # (F, E)
        lit = weight @ power
        length = (weight @ (power * direct[..., 3])) / np.maximum(lit, 1e-300)
        out[..., 3] = np.where(lit > 0, length, weight @ direct[..., 3].astype(np.float64))
        return out

    @classmethod
    def none(cls) -> "Surfels":
        empty = np.zeros((0, 3))
        return cls(empty, empty, empty, np.zeros(0))

    @classmethod
    def of(cls, scene: Scene, grid: Grid, most: int = MOST, samples: int = MOST_SAMPLES) -> "Surfels":
        """Area-uniform samples of every triangle that lies in the grid's region, each with up to
        FINE (and `samples` in all) points of the surface around it for its direct light."""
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
        group = np.repeat(np.arange(len(tris)), [len(t) for t in tris])      # a mesh's samples join its surfels only
        tris, normals, kd, ks, alpha, sides = map(np.concatenate, (tris, normals, kd, ks, alpha, sides))
        area = 0.5 * np.linalg.norm(np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]), axis=1)
        total = float(area.sum())
        if total <= 0:
            return cls.none()
        count = int(np.clip(PER_CELL_FACE * total / grid.spacing ** 2, 64, most))
        fine = int(np.clip(samples // count, 1, FINE))
        rng = np.random.default_rng(_SEED)
        # Stratified by area: each triangle gets floor(its share) samples, the remainder by chance.
        share = area / total * count * fine
        per = np.floor(share).astype(np.int64)
        extra = rng.random(len(share)) < share - per
        per += extra
        which = np.repeat(np.arange(len(tris)), per)
        j = np.arange(len(which)) - np.repeat(np.cumsum(per) - per, per)          # the sample's index in its triangle
        # Spread evenly over each triangle (a shifted Halton sequence, folded onto the triangle): iid
        # points would leave a share of the irradiance that varies on their scale to chance.
        from scipy.stats import qmc     # scipy.stats is slow to import: only where surfels are made
        halton = qmc.Halton(2, scramble=False).random(int(j.max(initial=0)) + 2)[j + 1]
        u, v = ((halton[:, k] + rng.random()) % 1.0 for k in range(2))
        flip = u + v > 1.0
        u[flip], v[flip] = 1.0 - u[flip], 1.0 - v[flip]
        # A triangle's first per / fine points (the remainder by chance) are its surfels.
        heads_per = per // fine + (rng.random(len(per)) < per / fine - per // fine)
        head = j < heads_per[which]
        t = tris[which]
        position = t[:, 0] + u[:, None] * (t[:, 1] - t[:, 0]) + v[:, None] * (t[:, 2] - t[:, 0])
        each = np.full(len(which), total / max(len(which), 1))
        two = sides[which] == 2
        # The second side of open meshes: the same points, facing the other way.
        which, head = np.concatenate([which, which[two]]), np.concatenate([head, head[two]])
        position = np.concatenate([position, position[two]])
        normal = np.concatenate([normals[which[:len(two)]], -normals[which[len(two):]]])
        into, facing = _into_grid(scene, grid, position, normal)
        each = np.concatenate([each, each[two]]) * into
        kept = np.flatnonzero(each > 0)
        if not len(kept):
            return cls.none()
        # Each sample belongs to the nearest surfel of its mesh and side.
        heads = kept[head[kept]]
        if not len(heads):
            heads = kept[:1]
        key = lambda i: np.concatenate([position[i], 4.0 * grid.spacing * normal[i],
                                        1e3 * grid.spacing * group[which[i], None]], axis=1)
        _, nearest = spatial.cKDTree(key(heads)).query(key(kept))
        surfel_area = np.bincount(nearest, each[kept], minlength=len(heads))
        w = which[heads]
        return cls(position[heads], normal[heads], kd[w], surfel_area, ks[w], alpha[w],
                   position[kept], normal[kept], each[kept], nearest, facing[heads])


def _into_grid(scene: Scene, grid: Grid, position: np.ndarray, normal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(S,) the share of each side's diffuse reflection that reaches the grid's fog, and (S, 3) the
    normal it enters with. A side that meets the grid half a cell out: 1 and its own normal. A side
    outside the grid's region (a window's reveal, a bar in a wall the fog box ends at), within a
    cell of the region's face: the share of its Lambertian emission that crosses the face unblocked
    by geometry (`_through_face`: the view factor (1 + n . u) / 2 of the face, u its inward normal,
    where nothing is in the way), entering as a surface facing u (`Surfels.entry`); 0 for the
    outside of that wall and a ground's underside, whose light would reach the grid only through them."""
    meet = position + OFFSET * grid.spacing * normal
    share, facing = grid.contains(meet).astype(np.float64), np.array(normal, np.float64)
    out = np.flatnonzero(share == 0)
    if not len(out):
        return share, facing
    # The nearest point of the region (just inside it), and the inward direction to it.
    edge = 1e-3 * grid.cell
    face = np.clip(grid.box(meet[out]), grid.lo + edge, grid.lo + grid.cell * np.asarray(grid.shape) - edge)
    world = face @ grid.world_from_box[:3, :3].T + grid.world_from_box[:3, 3]
    inward = world - meet[out]
    inward /= np.maximum(np.linalg.norm(inward, axis=1, keepdims=True), 1e-30)
    factor = 0.5 * (1.0 + np.einsum("ij,ij->i", normal[out], inward))
    # Only a side within a cell of the region: farther out (a ground beyond the region the grid
    # covers) its light would cross fog the grid does not hold.
    near = (factor > 1e-3) & (np.linalg.norm(world - position[out], axis=1) <= grid.spacing)
    if near.any():
        triangles = np.concatenate([m.positions for m in scene.meshes if len(m.positions)]).astype(np.float64)
        share[out[near]] = _through_face(grid, triangles, position[out[near]], normal[out[near]], world[near],
                                         inward[near])
        facing[out[near]] = inward[near]
    return share, facing


def _through_face(grid: Grid, triangles, position, normal, face, inward) -> np.ndarray:
    """(N,) the share of each point's Lambertian emission about `normal` that crosses the plane
    through `face` with normal `inward` into the grid's region within two cells, unblocked by
    `triangles` (the view factor (1 + n . u) / 2 where nothing is in the way): RAYS
    cosine-distributed directions (Malley's method on a Fibonacci disc), each of weight 1 / RAYS."""
    reach = grid.spacing
    i = np.arange(RAYS) + 0.5
    r, phi = np.sqrt(i / RAYS), math.pi * (1.0 + math.sqrt(5.0)) * i
    local = np.stack([r * np.cos(phi), r * np.sin(phi), np.sqrt(1.0 - r * r)], axis=1)        # (K, 3)
    # An orthonormal frame about each normal (Duff et al. 2017).
    sign = np.where(normal[:, 2] >= 0, 1.0, -1.0)
    a = -1.0 / (sign + normal[:, 2])
    b = normal[:, 0] * normal[:, 1] * a
    t1 = np.stack([1.0 + sign * normal[:, 0] ** 2 * a, sign * b, -sign * normal[:, 0]], axis=1)
    t2 = np.stack([b, sign + normal[:, 1] ** 2 * a, -normal[:, 1]], axis=1)
    w = (local[None, :, 0:1] * t1[:, None] + local[None, :, 1:2] * t2[:, None]
         + local[None, :, 2:3] * normal[:, None])                                                # (N, K, 3)
    start = position + 1e-4 * reach * normal                                                     # off its own surface
    towards = np.einsum("nkj,nj->nk", w, inward)
    depth = np.einsum("nj,nj->n", face - start, inward)                                         # to the face's plane
    t = np.where(towards > 1e-6, depth[:, None] / np.maximum(towards, 1e-6), np.inf)
    crosses = t <= 2.0 * reach
    at = start[:, None] + np.where(crosses, t, 0.0)[..., None] * w + 1e-3 * reach * inward[:, None]
    crosses &= grid.contains(at.reshape(-1, 3)).reshape(crosses.shape)      # onto the face, not past its edge
    pick = np.flatnonzero(crosses.ravel())
    hit = np.zeros(crosses.size, bool)
    if len(pick):
        n, k = np.divmod(pick, RAYS)
        hit[pick] = blocked(triangles, start[n], start[n] + t.ravel()[pick, None] * w[n, k])
    return (crosses & ~hit.reshape(crosses.shape)).mean(axis=1)


def _closed(positions: np.ndarray) -> bool:
    """Whether every edge of the triangles is shared by exactly two of them (a closed surface)."""
    scale = float(np.abs(positions).max()) or 1.0
    key = np.round(positions.reshape(-1, 3) / (1e-6 * scale)).astype(np.int64)
    _, vertex = np.unique(key, axis=0, return_inverse=True)
    tri = vertex.reshape(-1, 3)
    edges = np.sort(np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]]), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    return bool(len(counts)) and bool(np.all(counts == 2))
