"""The glossy part of the surfaces' reflection of direct light: beams along each light's mirror direction.

A surface's GGX lobe (scene.Material: ks D G / (4 cos_i cos_o), Smith's separable masking, no
Fresnel) sends a light's reflection along the light's mirror direction with the lobe's spread; a
diffuse re-emission of the lobe's energy would send most of it along the surface instead (under a
lamp above a fog slab the lobe sends it up and out of the slab). So the surfels' glossy reflection
of every light's direct light is a light of its own:
the surfels of one grid cell and one normal direction are a cluster (as in exchange.py), each lit
from the light's irradiance-weighted mean direction over its emitters, and a cluster of area A and
direct irradiance E radiates the intensity

    I(w_o) = ks A E D(h) G1(w_i) G1(w_o) / (4 cos_i)           (w_o above the surface, 0 below),

whose uncollided fluence at each cell centre, I exp(-sigma_t r) / (r^2 + A / pi) (the disc form of
exchange.py, finite as r -> 0), joins the first flight of the surfaces' reflection
(transport.py's psi_0): the fog scatters it from there, and the renders' and trials' view integrals
read it; D's alpha^2 is widened by (SPREAD h / r)^2, h a cell's width, so that a lobe is never
narrower than the cells that sample it (a roughness-0.15 floor: +2.9% of Mitsuba's image mean
without, +2.6% with; benchmarks/results/multiple.md). It is linear in each light's emission for a
fixed sigma_t (E is per unit of it). What it
leaves out: the beams light no other surface (they pass through geometry as the rest of the
indirect light does), and a dome's reflection, diffuse incident light, is left to the diffuse
albedo kd + ks A (`lobe_albedo`) with the fog's light (surfels.py).
"""

from __future__ import annotations

import dataclasses
import functools
import math

import numpy as np
from scipy import sparse, spatial

MOST_PAIRS = 48_000_000      # lights * clusters * cells kept as a table (float32: 192 MB); beyond it made per solve
SPREAD = 0.5                 # of a cell's width: the least spread of a beam, per unit distance
CHUNK = 65_536               # cluster-cell pairs at a time (their distances, the lobe's table): 256 KB of
                             # float32, so that the lobe's temporaries stay in the cache (1M pairs: 1.5-2x the time)


def ggx(n_h: np.ndarray, cos_i: np.ndarray, cos_o: np.ndarray, a2: np.ndarray) -> np.ndarray:
    """D(h) G1(w_i) G1(w_o) (shaders/raycast.glsl ggx_lobe times 4 cos_i cos_o), for cosines > 0."""
    t = n_h * n_h * (a2 - 1.0) + 1.0
    g = lambda c: 2.0 * c / (c + np.sqrt(a2 + (1.0 - a2) * c * c))
    return a2 / (math.pi * t * t) * g(cos_i) * g(cos_o)


@functools.lru_cache(maxsize=64)
def lobe_albedo(alpha: float, nodes: int = 48) -> float:
    """The GGX lobe's albedo (ks = 1) under uniform incident radiance (cosine-weighted incidence),
    by Gauss-Legendre in the incidence cosine and in the half-vector's GGX cdf, and the midpoint
    rule in azimuth. Measured against Monte Carlo: 0.7971 at alpha 0.36 (0.798), 0.3766 at 1 (0.3766)."""
    a2 = max(float(alpha), 1e-4) ** 2
    x, w = np.polynomial.legendre.leggauss(nodes)
    x, w = (x + 1.0) / 2.0, w / 2.0
    cos_h = 1.0 / np.sqrt(1.0 + a2 * x / (1.0 - x))           # tan^2 theta_h = a2 u / (1 - u), u ~ U(0, 1)
    sin_h = np.sqrt(1.0 - cos_h ** 2)
    phi = 2.0 * np.pi * (np.arange(nodes) + 0.5) / nodes
    h = np.stack([sin_h[:, None] * np.cos(phi), sin_h[:, None] * np.sin(phi),
                  np.broadcast_to(cos_h[:, None], (nodes, nodes))], -1)
    g1 = lambda c: 2.0 * c / (c + np.sqrt(a2 + (1.0 - a2) * c * c))
    total = 0.0
    for mu, weight in zip(x, w):
        i = np.array([np.sqrt(1.0 - mu * mu), 0.0, mu])
        ih = h @ i
        out = (2.0 * ih[..., None] * h - i)[..., 2]
        value = np.where((out > 0) & (ih > 0), g1(mu) * g1(np.maximum(out, 1e-12)) * ih / (mu * cos_h[:, None]), 0.0)
        total += 2.0 * mu * weight * float(value.mean(axis=1) @ w)
    return total


VIEW_NODES = 16             # per axis of view_albedo's quadrature (shaders/indirect.glsl VIEW_NODES too)


def view_albedo(mu: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """The GGX lobe's directional albedo (ks = 1) seen from cos theta_o `mu`: by reciprocity what it
    reflects towards the eye of light that arrives from every direction alike, the fog's. Half-vectors
    at the midpoints of VIEW_NODES steps of the GGX cdf and of the azimuth over [0, pi] (the lobe is
    symmetric): shaders/indirect.glsl view_albedo, the same nodes, so that renders and trials agree.
    Within 2% of the integral for mu >= 0.25 (tests/test_indirect.py), -3.4% at mu 0.1."""
    mu = np.clip(np.asarray(mu, np.float64), 1e-4, 1.0)[..., None, None]
    a2 = np.maximum(np.asarray(alpha, np.float64), 1e-4)[..., None, None] ** 2
    u = (np.arange(VIEW_NODES) + 0.5) / VIEW_NODES
    phi = math.pi * (np.arange(VIEW_NODES) + 0.5) / VIEW_NODES
    cos_h = 1.0 / np.sqrt(1.0 + a2 * (u / (1.0 - u))[:, None])                 # (..., u, 1)
    sin_h = np.sqrt(1.0 - cos_h * cos_h)
    ih = sin_h * np.cos(phi)[None, :] * np.sqrt(1.0 - mu * mu) + cos_h * mu     # (..., u, phi)
    out = 2.0 * ih * cos_h - mu
    g = lambda c: 2.0 * c / (c + np.sqrt(a2 + (1.0 - a2) * c * c))
    value = np.where((out > 0) & (ih > 0), g(mu) * g(np.maximum(out, 1e-12)) * ih / (mu * cos_h), 0.0)
    return value.mean(axis=(-2, -1))


@dataclasses.dataclass(frozen=True)
class Glossy:
    """The glossy clusters of a set of surfels and what their beams need that does not depend on
    sigma_t (module docstring): per cluster its surfels' A ks (`weight`, one sparse (clusters, S)
    matrix per channel), position, normal, alpha^2, area and each light's direction (`incident`),
    the distance to each cell centre, and `lobe` (lights, clusters, cells) I / (ks A E) / (r^2 + A /
    pi), or None where that table would pass MOST_PAIRS (then made per solve)."""

    weight: tuple                   # 3 sparse (clusters, S): A_s ks_s[channel] for the surfels of each cluster
    emitters: np.ndarray            # (E,) bool: emitters whose glossy reflection is a beam (not a dome's)
    position: np.ndarray            # (G, 3)
    normal: np.ndarray              # (G, 3)
    incident: np.ndarray            # (lights, G, 3) unit direction to each light
    a2: np.ndarray                  # (G,) alpha^2
    area: np.ndarray                # (G,)
    centres: np.ndarray             # (cells, 3)
    distance: np.ndarray            # (G, cells) float32
    lobe: np.ndarray | None         # (lights, G, cells) float32
    width: float = 0.0              # half a cell's width: the least spread of a beam at distance r is width / r

    def __len__(self) -> int:
        return len(self.area)

    @classmethod
    def of(cls, grid, surfels, emitters, to_light: np.ndarray, direct: np.ndarray) -> "Glossy | None":
        """The beams of `surfels` (with ks and alpha) lit by `emitters` (render.Renderer.emitters;
        `to_light` (lights, emitters) each emitter's share of its light, `direct` (S, E, 4) their
        irradiance factors at the surfels), None where no surfel is glossy."""
        glossy = np.flatnonzero(surfels.ks.max(axis=1) > 0)
        lights = emitters.lights
        beams = np.array([not getattr(l, "background", False) for l in lights], bool)
        if not len(glossy) or not beams.any():
            return None
        x, n = surfels.position[glossy], surfels.normal[glossy]
        key = np.concatenate([np.stack(np.unravel_index(grid.cell_of(x), grid.shape), 1),
                              np.round(n * 2).astype(np.int64),
                              np.round(surfels.alpha[glossy] * 1e3).astype(np.int64)[:, None]], axis=1)
        _, of, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
        of, G, S = of.ravel(), len(counts), len(surfels)
        A = surfels.area[glossy]
        area = np.bincount(of, weights=A, minlength=G)
        share = sparse.csr_matrix((A / area[of], (of, glossy)), shape=(G, S))
        position = share @ surfels.position
        normal = share @ surfels.normal
        normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-30)
        a2 = (share @ surfels.alpha) ** 2
        weight = tuple(sparse.csr_matrix((A * surfels.ks[glossy, k], (of, glossy)), shape=(G, S)) for k in range(3))
        # Each light's direction at each cluster: its emitters' directions weighted by their irradiance.
        E = direct[..., :3].mean(axis=2) * beams[None, :]                            # (S, E)
        incident = np.zeros((len(to_light), G, 3))
        for e, light in enumerate(lights):
            if not beams[e]:
                continue
            if light.kind == "distant":
                w = np.broadcast_to(-np.asarray(light.axis, np.float64), position.shape)
            else:
                w = np.asarray(light.position, np.float64) - position
                w = w / np.maximum(np.linalg.norm(w, axis=1, keepdims=True), 1e-30)
            strength = share @ E[:, e]                                              # (G,)
            incident += to_light[:, e, None, None] * (strength[:, None] * w)[None]
        incident /= np.maximum(np.linalg.norm(incident, axis=2, keepdims=True), 1e-30)
        centres = grid.centres()
        distance = np.empty((G, len(centres)), np.float32)
        step = max(1, CHUNK // max(len(centres), 1))
        for g0 in range(0, G, step):
            distance[g0:g0 + step] = spatial.distance.cdist(position[g0:g0 + step], centres)
        glossy_set = cls(weight, beams, position, normal, incident, a2, area, centres, distance, None,
                         SPREAD * grid.spacing)
        if len(to_light) * G * len(centres) <= MOST_PAIRS:
            lobe = np.zeros((len(to_light), G, len(centres)), np.float32)   # filled in place: no stacked copy
            for light in range(len(to_light)):
                glossy_set._lobe(light, lobe[light])
            glossy_set = dataclasses.replace(glossy_set, lobe=lobe)
        return glossy_set

    def _lobe(self, light: int, out: np.ndarray | None = None) -> np.ndarray:
        """(G, cells) I / (ks A E) / (r^2 + A / pi) of one light (module docstring), CHUNK pairs at
        a time, into `out` (zeros of that shape) where given."""
        out = np.zeros(self.distance.shape, np.float32) if out is None else out
        # A cluster the light is behind reflects none of it: its row stays 0 (on the street 65% of
        # the pairs, in god_rays' hall 95%).
        facing = np.flatnonzero(np.einsum("gk,gk->g", self.incident[light], self.normal).astype(np.float32) > 0)
        step = max(1, CHUNK // max(len(self.centres), 1))
        for g0 in range(0, len(facing), step):
            rows = facing[g0:g0 + step]
            out[rows] = self._lobe_part(light, rows)
        return out

    def _lobe_part(self, light: int, g: np.ndarray) -> np.ndarray:
        """`_lobe` of clusters g, from dot products only: with w_o = (c - x) / r, cos_o = (c . n -
        x . n) / r, w_o . w_i likewise, and n . h = (cos_o + cos_i) / |w_o + w_i|, |w_o + w_i|^2 =
        2 + 2 w_o . w_i."""
        n, w_i, x = self.normal[g], self.incident[light, g], self.position[g]
        r = np.maximum(self.distance[g], np.float32(1e-6))
        cos_o = ((self.centres @ n.T).T - np.einsum("gk,gk->g", x, n)[:, None]).astype(np.float32) / r
        oi = ((self.centres @ w_i.T).T - np.einsum("gk,gk->g", x, w_i)[:, None]).astype(np.float32) / r
        cos_i = np.einsum("gk,gk->g", w_i, n).astype(np.float32)[:, None]
        n_h = (cos_o + cos_i) / np.sqrt(np.maximum(2.0 + 2.0 * oi, 1e-12))
        lit = (cos_o > 0) & (cos_i > 0)
        c_i = np.maximum(cos_i, np.float32(1e-6))
        # The lobe no narrower than the cell at r looks from the cluster (half its width): a cell
        # centre samples the lobe, and a lobe narrower than a cell would be missed or caught whole.
        a2 = self.a2[g, None].astype(np.float32) + np.float32(self.width) ** 2 / (r * r)
        value = ggx(n_h, c_i, np.maximum(cos_o, np.float32(1e-6)), np.minimum(a2, np.float32(1.0))) / (4.0 * c_i)
        return np.where(lit, value / (r * r + (self.area[g, None] / math.pi).astype(np.float32)), 0.0)

    def fluence(self, E0: np.ndarray, sigma_t: float) -> np.ndarray:
        """(lights, 3, cells): the beams' uncollided fluence at the cell centres for direct
        irradiance E0 (lights, channels, S) of the beam-casting emitters at sigma_t."""
        L = E0.shape[0]
        E0 = np.broadcast_to(E0, (L, 3, E0.shape[2]))
        decay = np.exp(-np.float32(sigma_t) * self.distance)                          # (G, C)
        out = np.zeros((L, 3, len(self.centres)))
        for l in range(L):
            W = np.stack([self.weight[k] @ E0[l, k] for k in range(3)])            # (3, G)
            if not np.any(W):
                continue
            lobe = self.lobe[l] if self.lobe is not None else self._lobe(l)
            out[l] = W.astype(np.float32) @ (lobe * decay)
        return out
