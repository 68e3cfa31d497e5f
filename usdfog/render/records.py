"""The renderer's plain records: its options (`RenderOptions`), and what its entry points return
(`Parts`: the decomposition the fits' trials sum; `FrameParts`, `FrameStats`: a frame to a
tolerance and what it chose; `Refinement`: a progressive render's frames). No GL here.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ..emitters import AREA_SAMPLES, DOME_SAMPLES
from ..indirect.grid import MAX_CELLS as INDIRECT_CELLS
from .quadrature import Quadrature


@dataclasses.dataclass(frozen=True)
class Parts:
    """What a pixel's radiance is made of, per shaders/decompose.glsl (P pixels, L lights, N nodes):

    L = sum_l I_l [rho sigma_t A_l(sigma_t) + surface[l] exp(-sigma_t surface_path[l])]
        + rho L_m (1 - exp(-sigma_t path_in_fog)),   A_l(sigma_t) = sum_k nodes[l, k] exp(-sigma_t node_path[l, k])

    with either the nodes themselves or A_l and its derivative on a grid of sigma_t (`sigma`, `table`, `slope`).
    The lights l are emitters (usdfog/emitters.py): I_l = share[l] * radiant_intensity of scene light owner[l].
    """

    path_in_fog: np.ndarray              # (P,) the view ray's length inside the fog box
    surface: np.ndarray                  # (P, L, 3) surface response per unit intensity, before fog
    surface_path: np.ndarray             # (P, L) fog length of view plus light path to the surface
    nodes: np.ndarray | None = None      # (P, L, N, 3) in-scatter quadrature weights per unit intensity
    node_path: np.ndarray | None = None  # (P, L, N) fog length of light path plus view path per node
    sigma: np.ndarray | None = None      # (J,) the sigma_t grid of `table`
    table: np.ndarray | None = None      # (P, L, J, 3) A_l at each grid value
    slope: np.ndarray | None = None      # (P, L, J, 3) dA_l / dsigma_t there
    owner: np.ndarray | None = None      # (L,) the scene light each emitter belongs to (None: emitter l is light l)
    share: np.ndarray | None = None      # (L,) its share of that light's radiant intensity (None: all 1)

    def __post_init__(self):
        count = self.surface.shape[1]
        if self.owner is None:
            object.__setattr__(self, "owner", np.arange(count))
        if self.share is None:
            object.__setattr__(self, "share", np.ones(count))

    def lights(self, keep: np.ndarray) -> "Parts":
        """The parts of the emitters `keep` (indices) only."""
        pick = lambda a: None if a is None else a[:, keep]
        return Parts(self.path_in_fog, self.surface[:, keep], self.surface_path[:, keep], pick(self.nodes),
                     pick(self.node_path), self.sigma, pick(self.table), pick(self.slope),
                     self.owner[keep], self.share[keep])


@dataclasses.dataclass(frozen=True)
class RenderOptions:
    """| option      | default | meaning |
    |---|---|---|
    | steps       | 400     | fixed-step ray-march samples per light per ray (the thesis used 400); the fits' quadrature |
    | shadows     | True    | shadow maps for god rays and cast shadows; off, every light sees every point |
    | shadow_size | 1024    | texels per shadow-map face side |
    | tolerance   | None    | display steps (of 255): `render()` without `steps` then uses the quadrature to a tolerance (`Quadrature`, frame.glsl) chosen for it, and leaves out the lights that cannot change the image by more than half of it (usdfog/reach.py); None: fixed steps. `DEFAULT_TOLERANCE` is the `render` command's |
    | closed_form | True    | frame renders integrate the lights where it holds in closed form (`LightPath.closed`); False: by the quadrature (for comparisons) |
    | area_samples | 16     | cells of a rect or disk light, each a point emitter with its own shadow map (usdfog/emitters.py; a cylinder has 12 around, up to 8 along) |
    | dome_samples | 64     | directions of a dome light, each a distant emitter with its own shadow map |
    | coarse_dome | True    | frame renders scan a dome's directions' visibility at `COARSE_SCAN`; False: at the frame's scan (for comparisons) |
    | indirect_cells | 6000 | the most cells of the grid multiple scattering is solved on (media with `usdfog:scattering` multiple; usdfog/indirect/grid.py) |
    """

    steps: int = 400
    shadows: bool = True
    shadow_size: int = 1024
    tolerance: float | None = None
    closed_form: bool = True
    area_samples: int = AREA_SAMPLES
    dome_samples: int = DOME_SAMPLES
    coarse_dome: bool = True
    indirect_cells: int = INDIRECT_CELLS

    def __post_init__(self):
        if self.tolerance is not None and not self.tolerance > 0:
            raise ValueError("tolerance must be positive")
        if self.steps < 1:
            raise ValueError("steps must be at least 1")
        if self.shadow_size < 16:
            raise ValueError("shadow_size must be at least 16")
        if self.area_samples < 1 or self.dome_samples < 1:
            raise ValueError("area_samples and dome_samples must be at least 1")
        if self.indirect_cells < 1:
            raise ValueError("indirect_cells must be at least 1")


@dataclasses.dataclass(frozen=True)
class FrameParts:
    """A frame and what it is made of (H, W image rows, L lights), all float32:
    beauty = ambient + sum_l (surface[l] + fog[l]), in that order, as frame.glsl adds them."""

    beauty: np.ndarray           # (H, W, 3)
    ambient: np.ndarray          # (H, W, 3) rho L_m (1 - exp(-sigma_t D)): the thesis' multiple-scattering part
    transmittance: np.ndarray    # (H, W) exp(-sigma_t D) of the view ray to its surface (or through the fog)
    fog: np.ndarray              # (L, H, W, 3) single-scattered in-scatter per light
    surface: np.ndarray          # (L, H, W, 3) surface term per light, view transmittance included
    fog_indirect: np.ndarray | None = None       # (H, W, 3) multiply scattered light (usdfog/indirect), or None
    surface_indirect: np.ndarray | None = None   # (H, W, 3) the fog's light reflected by the surface seen


@dataclasses.dataclass(frozen=True)
class FrameStats:
    """What a frame render chose and cost. Light indices are emitters' (Renderer.emitters: the
    scene's lights, an area light or dome as its cells)."""

    quadrature: Quadrature
    change: float | None         # display steps the chosen quadrature's doubling changed the probe by
    tolerance: float | None
    tiles: int
    batches: int                 # dispatches per tile (batches of lights)
    seconds: float
    unshadowed: tuple[int, ...]  # lights that skip visibility (nothing in their shadow maps reaches the fog)
    methods: tuple[str, ...] = ()   # per light: "visibility scan", "quadrature", "closed form" or "culled"
    culled: tuple[int, ...] = ()    # lights left out: below the tolerance everywhere on screen (reach.py)
    # per scene light with any: (prim path, rays (pixel x emitter) whose visibility scan found more shadow
    # edges than it keeps, quadrature.max_edges or COARSE_EDGES): past its last kept edge each takes the
    # visibility there for the rest of the ray, too dark or too bright where that changes again
    overflows: tuple[tuple[str, int], ...] = ()

    def describe(self) -> str:
        """The quadrature, how many lights took each way, and the rays that dropped shadow edges."""
        counts = {m: self.methods.count(m) for m in dict.fromkeys(self.methods)}
        ways = ", ".join(f"{n} {m}" for m, n in counts.items())
        dropped = sum(n for _, n in self.overflows)
        return (self.quadrature.describe() + (f"; emitters: {ways}" if ways else "")
                + (f"; {dropped} rays dropped shadow edges (too many to keep)" if dropped else ""))

    def warnings(self) -> list[str]:
        """A line per light whose rays dropped shadow edges (`overflows`): those pixels are wrong."""
        return [f"{path}: {n} rays (pixel x emitter) crossed more shadow edges than the visibility scan keeps; past "
                "the last kept edge their fog is lit or shadowed as there, not as the shadow maps say"
                for path, n in self.overflows]


@dataclasses.dataclass(frozen=True)
class Refinement:
    """One frame of `Renderer.progressive`: `level` "coarse" (a ray per block of pixels) or "full"
    (the frame at the tolerance, with its `stats`), and the seconds since the render began."""

    level: str
    image: np.ndarray
    seconds: float
    stats: "FrameStats | None"
