"""The headless ray caster: moderngl over the shaders in shaders/.

A `Renderer` is built once per scene and resolution. Construction does the
work that does not depend on emission or fog values: it uploads geometry,
rasterises primary visibility (world position, normal, material per pixel)
and renders one shadow map per light. A render then only uploads the light
table and the medium's three numbers and runs the ray march
(shaders/march.glsl) over a list of pixels, the whole frame or a few.

Two quadratures of the same integral (README, "Rendering model"):
- fixed steps (`RenderOptions.steps`, march.glsl and decompose.glsl): what the fits use, the
  trials reproducing the full render to float precision;
- to a tolerance (`RenderOptions.tolerance`, frame.glsl, `Quadrature`): each ray's lit intervals,
  located exactly as the shadow maps' lookup has them by a visibility scan (scan.glsl: stretches
  bounded by a min/max pyramid of the maps, cells it cannot decide walked texel by texel),
  integrated by Gauss-Legendre panels, or
  in closed form (airlight.glsl) where that is exact (`LightPath`); the node counts are the fewest
  whose doubling changes a sparse probe of the frame by less than the tolerance, and lights that
  cannot change the image by more than half of it are left out (usdfog/reach.py). A frame
  renders in tiles of pixels and batches of lights, one program per kind of light, so its size and
  its light count are bounded only by host memory (and the G-buffer by GL's texture size).
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Callable

import moderngl
import numpy as np

from . import camera as cam
from . import gl
from . import reach
from .emitters import AREA_SAMPLES, DOME_SAMPLES, Emitters
from .indirect.grid import MAX_CELLS as INDIRECT_CELLS
from .errors import RenderError
from .scene import DEFAULT_MATERIAL, Light, Medium, Scene

_GROUP = 64                 # local_size_x of march.glsl
_MAX_GROUPS = 65535         # GL's guaranteed work-group count per dispatch
# llvmpipe ends a shader invocation's loops, all of them together, after 65535 iterations (gallivm's
# loop limiter) and carries on with wrong sums; the march loops about lights x (steps + 64) times.
LLVMPIPE_LOOP_LIMIT = 65535
TABLE_SIZE = 48             # sigma_t values a tabulating decompose.glsl sums at (fixed there)
_LIGHT_FLOATS = 40          # std430 size of `Light` in common.glsl
_KINDS = {"sphere": 0, "distant": 1}
LOBE_CELL, LOBE_DOME = 1.0, 2.0   # common.glsl's Light.lobe.w: an area light's cell, a dome's direction
DEFAULT_TOLERANCE = 0.03    # display steps (of 255): the largest change the last doubling of the nodes may make
TILE_PIXELS = 1 << 16       # pixels per dispatch of a frame render (bounded GPU buffers)
PREVIEW_STRIDE = 4          # a progressive render's first frame: a ray per 4 x 4 pixels (`Renderer.progressive`)
# ... each by march.glsl at this many steps per light: a small program that compiles in a fraction of
# frame.glsl's time (whose compile was most of the first image: 1.7-2.5 CPU s on the street); on the
# street its rays are within 2.8 display steps of the final frame's, 0.024 on average (the block
# fill's own error, 1.2 on average, is the preview's: benchmarks/results/render_speed.md)
PREVIEW_STEPS = 24
_LOOP_BUDGET = 60000        # loop iterations a frame dispatch may plan for, under LLVMPIPE_LOOP_LIMIT
# A density grid's optical depth along a path is marched (shaders/medium.glsl segment_depth): nodes
# per voxel the path crosses, and at most this many per path (each a trilinear lookup; llvmpipe's
# loop limit counts them, `_grid_loops`).
GRID_STEPS_PER_VOXEL = 2
GRID_MAX_STEPS = 64
# scan.glsl's constants, passed to it as defines:
_MAX_EDGES = 32             # shadow edges a ray keeps per light
# The exact scan's stretches: cells in groups of BLOCK, groups in coarse groups of BLOCK2. 4 x 4
# did 24% fewer stretch tests on the street (a 64-cell coarse group was decided at once in 7% of
# cases there), yet took as long (4.57 CPU s against 4.66, in turn in one run), and 1.15x as long
# where the coarse groups decide everything (the analytic stages with a shadow map but no shadow in
# the fog: four times the coarse tests): benchmarks/results/render_speed.md, issue 25.
BLOCK_SHIFT = 3             # log2 of the cells per group
BLOCK2_SHIFT = 3            # log2 of the groups per coarse group
BLOCK, BLOCK2 = 1 << BLOCK_SHIFT, 1 << BLOCK2_SHIFT
LEAST_SCAN = 64             # the fewest cells a scan takes: a dome's coarse scan, and map_scan's floor
_AOV_RECORD_LIMIT = 129     # vec4 records per pixel of an AOV dispatch (1 + 2 lights each)
ATLAS_TEXELS = 1 << 25      # the shadow atlas's most texels (128 MiB of float32, and as much depth)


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
class Quadrature:
    """The node counts of frame.glsl's quadrature (per light per ray):

    | field    | meaning |
    |---|---|
    | panels   | Gauss-Legendre panels across the ray's span in the fog; a lit interval gets at least one |
    | order    | Gauss-Legendre nodes per panel (2, 3, 4 or 6) |
    | scan     | cells of the visibility scan across the span, for lights that something shadows: it finds the shadow maps' visibility exactly whatever their number (scan.glsl), which sets only how much is decided at once |
    | halvings | bisection steps per shadow edge of the coarse scan of a dome's directions (`COARSE_SCAN`, to 1/2^halvings of a cell) |
    """

    panels: int = 1
    order: int = 4
    scan: int = 64
    halvings: int = 8

    def __post_init__(self):
        if self.order not in (2, 3, 4, 6):
            raise ValueError("order must be 2, 3, 4 or 6")
        if self.panels < 1 or self.scan < BLOCK * BLOCK2 or self.scan % (BLOCK * BLOCK2) or self.halvings < 0:
            raise ValueError(f"panels must be at least 1, scan a multiple of {BLOCK * BLOCK2}, halvings at least 0")


    def loop_iterations(self, scanned: bool, walk: int = 0, node_loops: int = 1) -> int:
        """An upper bound on frame.glsl's loop iterations per light (the Gauss-Legendre loop counted
        as if not unrolled): its panels, and for a light whose visibility is scanned scan.glsl's
        stretches (a step per coarse group, group and cell) and, with `walk` (the exact scan's steps
        per cell, `walk_steps`), a walk of every cell, else the coarse scan's cells and halvings.
        `node_loops`: what a node costs (`_grid_loops`: a density grid marches its paths)."""
        panels = 16 * self.panels + (_MAX_EDGES // 2 + 1 if scanned else 1)
        work = panels * (self.order * node_loops + 1) + 1 + 2 * (node_loops - 1)
        if not scanned:
            return work
        if walk:
            return work + self.scan // (BLOCK * BLOCK2) + self.scan // BLOCK + self.scan * (1 + walk) + _MAX_EDGES + 1
        return work + self.scan + _MAX_EDGES * (self.halvings + 1) + 1

    def describe(self) -> str:
        return (f"Gauss-Legendre {self.panels} panels x {self.order} nodes, "
                f"visibility scan {self.scan} cells (exact to the shadow maps' texels)")


def walk_steps(kind: int, scan: int, shadow_size: int) -> int:
    """The most texels one cell of scan.glsl's exact scan crosses: its steps per walk. A sphere
    light's cell subtends at most pi / scan (the scan goes in the angle seen from the light), and a
    cube face's gnomonic map stretches an angle by at most 3 (radially at a corner), of which
    3 / sqrt(2) along one axis: at most 2.12 pi / scan * shadow_size / 2 texel lines of each axis,
    one more for each of the three faces it can touch, and one to start. A distant light's cell is at
    most the scene's diameter / scan long, and its map's texels 1.01 of the scene's diameter /
    shadow_size wide: at most shadow_size / scan + 1 lines of each axis."""
    if kind == _KINDS["sphere"]:
        return math.ceil(2.12 * math.pi * shadow_size / scan) + 7
    return 2 * math.ceil(shadow_size / scan) + 3


# A dome's direction stands for a cell of 4 pi / 64 sr: its shadow in the fog is blurred over that
# cell in truth, so finding its hard edge finely buys nothing: the error against 256 directions is
# the same at the frame's scan and at this one, which is 3-4x faster (benchmarks/area_lights.py).
COARSE_SCAN = {"scan": LEAST_SCAN, "halvings": 2}
CLOSED_FORM_LOOPS = 2 * (12 + 20) + 1   # airlight.glsl's loop iterations per light (two U(z), if not unrolled)
LEVELS = 7                  # quadratures a tolerance is sought among: Quadrature(), doubled 6 times
DISPLAY_CLIP = 8.0          # radiance above which choose_quadrature compares no more (3 stops over white)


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

    def describe(self) -> str:
        """The quadrature, and how many lights took each way."""
        counts = {m: self.methods.count(m) for m in dict.fromkeys(self.methods)}
        ways = ", ".join(f"{n} {m}" for m, n in counts.items())
        return self.quadrature.describe() + (f"; emitters: {ways}" if ways else "")


@dataclasses.dataclass(frozen=True, order=True)
class LightPath:
    """How frame.glsl integrates one light's in-scatter: the defines of the program built for it
    (llvmpipe runs both sides of every branch, so what a light does not need is compiled out).

    | field   | meaning |
    |---|---|
    | kind    | `_KINDS`: 0 sphere, 1 distant |
    | scan    | its visibility is scanned along each ray (something in its shadow maps is in front of fog) |
    | shaping | ShapingAPI applies (sphere lights) |
    | in_fog  | a sphere light inside the fog box: its path to any point of fog lies in the fog |
    | closed  | the closed form of Sun et al. 2005 (airlight.glsl) instead of the quadrature: an isotropic sphere light in the fog that nothing shadows there, and through whose sphere no pixel's ray passes |
    | coarse  | a direction of a dome: its visibility is scanned at `COARSE_SCAN` (see there) |
    """

    kind: int
    scan: bool
    shaping: bool
    in_fog: bool
    closed: bool = False
    coarse: bool = False

    def quadrature(self, frame: "Quadrature") -> "Quadrature":
        """The quadrature this light's batches run: the frame's, with COARSE_SCAN for a coarse one."""
        return dataclasses.replace(frame, **COARSE_SCAN) if self.coarse else frame

    def defines(self) -> dict[str, int]:
        return {"LIGHT_KIND": self.kind, "SCAN": int(self.scan), "SHAPING": int(self.shaping),
                "IN_FOG": int(self.in_fog), "CLOSED": int(self.closed), "EXACT": int(self.scan and not self.coarse)}

    def name(self) -> str:
        return "closed form" if self.closed else "visibility scan" if self.scan else "quadrature"


def _atlas_cells(lights) -> list[tuple[int, int]]:
    """Per light, the (row, column) of the shadow atlas its maps start at: a sphere light's six
    faces fill a row, distant lights' single maps share rows six at a time."""
    cells, row, column = [], -1, 6
    for light in lights:
        if light.kind == "sphere":
            row, column = row + 1, 6
            cells.append((row, 0))
        else:
            if column == 6:
                row, column = row + 1, 0
            cells.append((row, column))
            column += 1
    return cells


class _EmitterLights(tuple):
    """A light table already in emitters (Renderer._emitted), passed between the public methods."""


@dataclasses.dataclass(frozen=True)
class Refinement:
    """One frame of `Renderer.progressive`: `level` "coarse" (a ray per block of pixels) or "full"
    (the frame at the tolerance, with its `stats`), and the seconds since the render began."""

    level: str
    image: np.ndarray
    seconds: float
    stats: "FrameStats | None"


def _tiles(width: int, height: int, tile_pixels: int) -> list[tuple[int, int, int, int]]:
    """A frame's tiles (y0, y1, x0, x1) in order: bands of whole rows of at most `tile_pixels`
    pixels, or pieces of one row where a row alone is more."""
    if width > tile_pixels:
        return [(y, y + 1, x0, min(width, x0 + tile_pixels)) for y in range(height) for x0 in range(0, width, tile_pixels)]
    rows = max(1, min(height, tile_pixels // width))
    return [(y0, min(height, y0 + rows), 0, width) for y0 in range(0, height, rows)]


def _orthonormal_frame(forward: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    helper = np.array([0.0, 1.0, 0.0]) if abs(forward[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    right = np.cross(forward, helper)
    right /= np.linalg.norm(right)
    return right, np.cross(right, forward)


class Renderer:
    def __init__(self, scene: Scene, width: int, height: int,
                 options: RenderOptions = RenderOptions(), ctx: moderngl.Context | None = None):
        if width < 1 or height < 1:
            raise ValueError("resolution must be at least 1x1")
        self.scene, self.width, self.height, self.options = scene, width, height, options
        # The shaders see emitters: the scene's sphere and distant lights, and its area lights and
        # domes as cells (usdfog/emitters.py). Light arguments and per-light results are the scene's.
        self.emitters = Emitters.of(scene.lights, options.area_samples, options.dome_samples)
        self._gpu = dataclasses.replace(scene, lights=self.emitters.lights)
        self.ctx = ctx or gl.default_context()
        self._loop_limited = "llvmpipe" in self.ctx.info["GL_RENDERER"]
        self._resources: list = []
        self._centre, self._radius = reach.scene_bounds(self._gpu)
        self._near_field = reach.NEAR_FIELD * self._radius
        self._build_geometry()
        self._render_gbuffer()
        self._gbuffer_data = None       # the G-buffer read back, once (`surfaces`)
        self._frames = {i: self._distant_frame(l) for i, l in enumerate(self._gpu.lights) if l.kind == "distant"}
        self._shadowed = options.shadows and self._vbo is not None
        # One atlas holds every light's maps, 6 faces across: a row per sphere light, six distant
        # lights' maps to a row (a dome's 64 directions in 11 rows), within GL's limit and ATLAS_TEXELS.
        self._cells = _atlas_cells(self._gpu.lights)
        rows = 1 + max((row for row, _ in self._cells), default=0)
        limit = self.ctx.info["GL_MAX_TEXTURE_SIZE"]
        self._shadow_size = min(options.shadow_size, limit // max(6, rows), math.isqrt(ATLAS_TEXELS // (6 * rows)))
        self._atlas_rows = rows
        # the shaders' slot: a sphere light's row, a distant light's 6 row + column; -1 without maps
        self._slots = [(r if l.kind == "sphere" else 6 * r + c) if self._shadowed else -1
                       for l, (r, c) in zip(self._gpu.lights, self._cells)]
        self._fog_shadowed = [False] * len(self._gpu.lights)
        self._lights_buffer = self._keep(self.ctx.buffer(self._light_table(self._gpu.lights).tobytes()))
        self._render_shadows()
        self._fog_shadowed_measured = False
        self._marches: dict = {}        # Medium.kind -> march.glsl
        self._grid_texture = self._upload_grid(scene.medium)
        self._frame_programs: dict = {}   # (order, aovs, LightPath's defines) -> frame.glsl
        self._core: dict[int, bool] = {}   # light index -> whether pixel rays pass through its sphere
        self._culls: dict = {}             # the last culling's key -> culled lights
        self.last_frame: FrameStats | None = None
        self._decompose: dict = {}     # tabulating or not -> program
        self._pixel_buffer = None
        self._pixels = np.zeros((0, 2), dtype=np.int32)
        self._out_buffer = None
        self._scratch = [None, None]   # scan.glsl's scratch buffers: edges, undecided cells
        self._indirect = None          # usdfog/indirect's model of this scene, made on first need
        self._indirect_fields = None   # (key, SSBO) of the last values' fields
        self._core_tables = None       # the cores' tables (SSBO) of the last render

    @property
    def shadowed(self) -> bool:
        """Whether shadow maps were made (shadows asked for, and geometry to cast them)."""
        return self._shadowed

    @property
    def shadow_size(self) -> int:
        """Texels per side of each light's shadow-map faces: options.shadow_size, or fewer where
        many lights share the atlas (GL's texture side and ATLAS_TEXELS)."""
        return self._shadow_size

    def shadow_maps(self, index: int) -> np.ndarray | None:
        """Emitter `index`'s shadow maps as made (`self.emitters`: a sphere or distant light is its
        own emitter): (faces, shadow_size, shadow_size) float32, rows from the bottom of the atlas
        as GL has them, the occluder's distance per texel (6 cube faces for a sphere light, in
        common.glsl's FACE_* order; 1 depth map for a distant one), float32's max where nothing is
        in front. None without shadow maps."""
        if not self._shadowed:
            return None
        n, (row, column) = self._shadow_size, self._cells[index]
        count = 6 if self._gpu.lights[index].kind == "sphere" else 1
        atlas = np.frombuffer(self._atlas.read(), dtype=np.float32).reshape(n * self._atlas_rows, 6 * n)
        maps = atlas[row * n:(row + 1) * n, column * n:(column + count) * n]      # (v, face, u)
        return maps.reshape(n, count, n).transpose(1, 0, 2).copy()

    # -- set-up, once per scene -------------------------------------------------------------------

    def _keep(self, resource):
        self._resources.append(resource)
        return resource

    def _build_geometry(self):
        scene = self._gpu
        materials = []
        index = {}
        attrs = []
        for mesh in scene.meshes:
            key = id(mesh.material)
            if key not in index:
                index[key] = len(materials)
                materials.append(mesh.material)
            count = mesh.positions.shape[0] * 3
            attrs.append(np.concatenate([
                mesh.positions.reshape(-1, 3), mesh.normals.reshape(-1, 3),
                np.full((count, 1), index[key], dtype=np.float32)], axis=1))
        self.materials = tuple(materials) or (DEFAULT_MATERIAL,)
        table = np.array([[*m.kd, 0.0, *m.ks, m.alpha] for m in self.materials], dtype=np.float32)
        self._materials_buffer = self._keep(self.ctx.buffer(table.tobytes()))
        self._vertex_count = sum(len(a) for a in attrs)
        self._vbo = None
        if self._vertex_count:
            data = np.concatenate(attrs).astype(np.float32)
            self._vbo = self._keep(self.ctx.buffer(data.tobytes()))

    def _render_gbuffer(self):
        ctx, w, h = self.ctx, self.width, self.height
        self._gbuffer = [self._keep(ctx.texture((w, h), 4, dtype="f4")) for _ in range(2)]
        for tex in self._gbuffer:
            tex.filter = (moderngl.NEAREST, moderngl.NEAREST)
        depth = self._keep(ctx.depth_renderbuffer((w, h)))
        fbo = self._keep(ctx.framebuffer(color_attachments=self._gbuffer, depth_attachment=depth))
        fbo.use()
        fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
        if not self._vbo:
            return
        prog = self._keep(gl.program(ctx, "gbuffer.glsl"))
        prog["clip_from_world"].write(cam.clip_from_world(self._gpu.camera, w, h).T.astype("f4").tobytes())
        vao = self._keep(ctx.vertex_array(prog, [(self._vbo, "3f 3f 1f", "in_position", "in_normal", "in_material")]))
        ctx.enable(moderngl.DEPTH_TEST)
        ctx.disable(moderngl.CULL_FACE)
        vao.render(moderngl.TRIANGLES)
        ctx.disable(moderngl.DEPTH_TEST)

    def _upload_grid(self, medium: Medium | None):
        """A density grid's voxels as a 3D R32F texture (shaders/medium.glsl: texelFetch, so no
        filtering), None without a grid. The voxels go x fastest: values[i, j, k] is texel (i, j, k)."""
        if medium is None or medium.grid is None:
            return None
        values = medium.grid.values
        limit = self.ctx.info.get("GL_MAX_3D_TEXTURE_SIZE", 2048)
        if max(values.shape) > limit:
            raise RenderError(f"{medium.grid.path}: the grid spans {'x'.join(map(str, values.shape))} voxels, over "
                              f"this GL device's 3D texture side ({limit})")
        texture = self._keep(self.ctx.texture3d(values.shape, 1, np.ascontiguousarray(values.transpose(2, 1, 0)).tobytes(),
                                                dtype="f4"))
        texture.filter = (moderngl.NEAREST, moderngl.NEAREST)
        return texture

    def _render_shadows(self):
        """The atlas (`_atlas_cells`): a row of 6 cube faces of distance per sphere light, one map of
        depth along the axis per distant light, six to a row. Without occluders a dummy texel."""
        n, lights = self._shadow_size, self._gpu.lights
        size = (6 * n, n * self._atlas_rows) if self._shadowed else (1, 1)
        self._atlas = self._keep(self.ctx.texture(size, 1, dtype="f4"))
        self._atlas.filter = (moderngl.NEAREST, moderngl.NEAREST)
        if not self._shadowed:
            return
        depth = self._keep(self.ctx.depth_renderbuffer(size))
        fbo = self._keep(self.ctx.framebuffer(color_attachments=[self._atlas], depth_attachment=depth))
        fbo.use()
        fbo.clear(float(np.finfo(np.float32).max), 0.0, 0.0, 0.0, depth=1.0)
        prog = self._keep(gl.program(self.ctx, "shadow.glsl"))
        vao = self._keep(self.ctx.vertex_array(prog, [(self._vbo, "3f 12x 4x", "in_position")]))
        self._lights_buffer.bind_to_storage_buffer(1)
        self.ctx.enable(moderngl.DEPTH_TEST)
        self.ctx.disable(moderngl.CULL_FACE)
        reach = 2.0 * self._radius
        for i, (light, (row, column)) in enumerate(zip(lights, self._cells)):
            prog["light_index"] = i
            if light.kind == "sphere":
                _set(prog, "near", self._near_field)
                _set(prog, "far", reach + float(np.linalg.norm(light.position - self._centre)))
                for face in range(6):
                    prog["face"] = face
                    fbo.viewport = (face * n, row * n, n, n)
                    vao.render(moderngl.TRIANGLES)
            else:
                _set(prog, "near", 0.0)
                _set(prog, "far", 2.0 * reach)
                fbo.viewport = (column * n, row * n, n, n)
                vao.render(moderngl.TRIANGLES)
        self.ctx.disable(moderngl.DEPTH_TEST)

    def _shadows_reaching_fog(self) -> list[bool]:
        """Per light, whether anything in its shadow map lies in front of some fog: a texel whose
        occluder distance is below where the texel's ray from the light leaves the fog box. Where
        none does, no fog is in its shadow and frame.glsl's in-scatter skips visibility (surfaces
        still look it up). Measured once, on the first frame render."""
        medium = self._gpu.medium
        lights = self._gpu.lights
        self._bounds, self._bound_levels, self._bounds_width = self._keep(self.ctx.buffer(reserve=8)), 1, 8
        if not self._shadowed or medium is None:
            return [False] * len(lights)
        self._resources.remove(self._bounds)
        self._bounds.release()
        n = self._shadow_size
        rows = self._atlas_rows
        atlas = np.frombuffer(self._atlas.read(), dtype=np.float32).reshape(n * rows, 6 * n)
        box_from_world = medium.box_from_world
        lo, hi = np.asarray(medium.box_min, np.float64), np.asarray(medium.box_max, np.float64)
        faces = [((1, 0, 0), (0, 0, 1), (0, 1, 0)), ((-1, 0, 0), (0, 0, -1), (0, 1, 0)),
                 ((0, 1, 0), (1, 0, 0), (0, 0, -1)), ((0, -1, 0), (1, 0, 0), (0, 0, 1)),
                 ((0, 0, 1), (-1, 0, 0), (0, 1, 0)), ((0, 0, -1), (1, 0, 0), (0, 1, 0))]  # common.glsl's FACE_*

        def exits(origins, dirs):
            """Where rays (world, |dirs| = 1) leave the box, or -inf where they miss it."""
            ob = origins @ box_from_world[:3, :3].T + box_from_world[:3, 3]
            db = dirs @ box_from_world[:3, :3].T
            with np.errstate(divide="ignore", invalid="ignore"):
                t0, t1 = (lo - ob) / db, (hi - ob) / db
            t0, t1 = np.nan_to_num(t0, nan=-np.inf), np.nan_to_num(t1, nan=np.inf)
            enter, leave = np.minimum(t0, t1).max(axis=1), np.maximum(t0, t1).min(axis=1)
            return np.where((leave > np.maximum(enter, 0.0)), leave, -np.inf)

        # Blocks of texels: the nearest occluder in the block against the farthest exit of the
        # rays through its corners and centre (the exit distance is smooth across a block; 1% spare).
        block = max(1, n // 32)
        m = -(-n // block)
        edges = np.minimum(np.arange(m + 1) * block, n) / n * 2 - 1        # block edges in s
        corners = [(edges[:-1], edges[:-1]), (edges[1:], edges[:-1]), (edges[:-1], edges[1:]), (edges[1:], edges[1:]),
                   ((edges[:-1] + edges[1:]) / 2, (edges[:-1] + edges[1:]) / 2)]
        shadowed = []
        for i, (light, (row, column)) in enumerate(zip(lights, self._cells)):
            count = 6 if light.kind == "sphere" else 1
            first = column * n
            maps = atlas[row * n:(row + 1) * n, first:first + count * n].reshape(n, count, n)   # (v, face, u); clear: FLT_MAX
            if n % block:
                padded = np.full((m * block, count, m * block), np.finfo(np.float32).max, dtype=np.float32)
                padded[:n, :, :n] = maps
                maps = padded
            nearest = maps.reshape(m, block, count, m, block).min(axis=(1, 4)).transpose(1, 0, 2)  # (face, v, u)
            farthest = np.full((count, m, m), -np.inf)
            for su, sv in corners:
                u, v = np.meshgrid(su, sv)                                          # (v block, u block)
                for f in range(count):
                    if light.kind == "sphere":
                        fwd, right, up = (np.array(a, dtype=np.float64) for a in faces[f])
                        dirs = fwd + u.reshape(-1, 1) * right + v.reshape(-1, 1) * up
                        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
                        leave = exits(np.broadcast_to(light.position, dirs.shape), dirs)
                    else:
                        world_from_light = np.linalg.inv(self._frames[i][0])
                        uv = np.stack([(u.ravel() + 1) / 2, (v.ravel() + 1) / 2, np.zeros(u.size), np.ones(u.size)], 1)
                        origins = (uv @ world_from_light.T)[:, :3]
                        leave = exits(origins, np.broadcast_to(light.axis, origins.shape))
                    farthest[f] = np.maximum(farthest[f], leave.reshape(m, m))
            shadowed.append(bool((nearest < farthest * 1.01 + 1e-6 * self._radius).any()))
        self._bounds, self._bound_levels, self._bounds_width = self._bounds_buffer(atlas, n)
        return shadowed

    def _bounds_buffer(self, atlas: np.ndarray, n: int):
        """scan.glsl's `Bounds`: levels m = 0, 1, ... of a pyramid over the whole atlas, where level m
        holds, per block of 2^(m+1) x 2^(m+1) texels, the nearest and the farthest occluder distance
        over the 2 x 2 blocks from it on (a box of texels narrower than a block lies in the 2 x 2
        blocks from its corner's: one lookup; that decided the street's cells as four lookups of
        single blocks did, in 0.8x the time), up to blocks of 2^L >= n texels (a stretch's image
        within one face spans fewer than n texels a side). The atlas is padded to whole blocks of
        the coarsest level with the clear value (FLT_MAX: no occluder), so that every level covers
        all of it. The levels lie side by side in a grid of the padded atlas's width, level m from
        column width - width / 2^m on, stored in tiles of 8 x 8 (2 x 2 neighbours are then mostly one
        cache line: on llvmpipe a lookup that misses the cache costs several that do not). Returns
        the buffer, L and the grid's width."""
        levels = max(1, (n - 1).bit_length())
        unit = max(1 << levels, 16)
        rows, columns = atlas.shape
        big = np.finfo(np.float32).max
        lo = np.full((-(-rows // unit) * unit, -(-columns // unit) * unit), big, np.float32)
        lo[:rows, :columns] = atlas
        hi = lo
        width = lo.shape[1]
        packed = np.zeros((lo.shape[0] // 2, width, 2), np.float32)
        for m in range(levels):
            h, w = lo.shape[0] // 2, lo.shape[1] // 2
            lo = lo.reshape(h, 2, w, 2).min(axis=(1, 3))
            hi = hi.reshape(h, 2, w, 2).max(axis=(1, 3))
            first = width - (width >> m)
            # each block's entry: the 2 x 2 blocks from it on (one lookup for a box's 2 x 2 blocks)
            lo_p = np.pad(lo, ((0, 1), (0, 1)), constant_values=big)
            hi_p = np.pad(hi, ((0, 1), (0, 1)), constant_values=big)
            packed[:h, first:first + w, 0] = np.minimum(np.minimum(lo_p[:-1, :-1], lo_p[1:, :-1]),
                                                        np.minimum(lo_p[:-1, 1:], lo_p[1:, 1:]))
            packed[:h, first:first + w, 1] = np.maximum(np.maximum(hi_p[:-1, :-1], hi_p[1:, :-1]),
                                                        np.maximum(hi_p[:-1, 1:], hi_p[1:, 1:]))
        tiled = packed.reshape(packed.shape[0] // 8, 8, width // 8, 8, 2).transpose(0, 2, 1, 3, 4)
        buffer = self._keep(self.ctx.buffer(np.ascontiguousarray(tiled).tobytes()))
        return buffer, levels, width

    def _distant_frame(self, light: Light) -> tuple[np.ndarray, float]:
        """World -> (u, v, depth) for a distant light's orthographic shadow map, and its half width."""
        forward = light.axis
        right, up = _orthonormal_frame(forward)
        r = self._radius * 1.01
        eye = self._centre - forward * 2.0 * self._radius
        m = np.eye(4)
        m[0, :3], m[0, 3] = right / (2 * r), 0.5 - right @ self._centre / (2 * r)
        m[1, :3], m[1, 3] = up / (2 * r), 0.5 - up @ self._centre / (2 * r)
        m[2, :3], m[2, 3] = forward, -forward @ eye
        return m, r

    # -- per trial -------------------------------------------------------------------------------

    def _light_table(self, lights) -> np.ndarray:
        table = np.zeros((max(1, len(lights)), _LIGHT_FLOATS), dtype=np.float32)
        # An emission beyond float32 becomes inf here; the render's finiteness check reports it.
        with np.errstate(over="ignore"):
            self._fill_light_table(table, lights)
        return table

    def _fill_light_table(self, table, lights):
        for i, light in enumerate(lights):
            frame, half_width = self._frames.get(i, (np.zeros((4, 4)), 0.0))
            radius = light.radius if light.kind == "sphere" else half_width
            table[i, 0:4] = (*light.position, _KINDS[light.kind])
            table[i, 4:8] = (*light.axis, radius)
            table[i, 8:12] = (*light.radiant_intensity, self._slots[i])
            table[i, 12:16] = (math.radians(light.cone_angle), light.cone_softness, light.focus,
                               1.0 if light.shaping else 0.0)
            # w: unused (common.glsl's focus_tint is an rgb)
            table[i, 16:20] = (*light.focus_tint, 0.0)
            table[i, 20:24] = ((*light.lobe, LOBE_CELL) if light.lobe is not None else
                               (0.0, 0.0, 0.0, LOBE_DOME if light.background else 0.0))
            table[i, 24:40] = frame.T.reshape(-1)  # GLSL mat4 is column-major

    def render(self, lights: tuple[Light, ...] | None = None, medium: Medium | None | bool = True,
               steps: int | None = None) -> np.ndarray:
        """Linear RGB radiance, (height, width, 3) float32, row 0 at the top of the image (arguments
        as for render_pixels). With the options' `tolerance` and no `steps`, the frame is rendered
        by `render_frame` at the quadrature `choose_quadrature` finds for it."""
        lights = self._emitted(lights)
        if steps is None and self.options.tolerance is not None:
            quadrature, change = self.choose_quadrature(self.options.tolerance, lights, medium)
            return self.render_frame(quadrature, lights, medium, change=change, cull=self.options.tolerance).beauty
        return self.march_frame(lights, medium, steps)

    def progressive(self, tolerance: float = DEFAULT_TOLERANCE, stride: int = PREVIEW_STRIDE):
        """The frame at `tolerance` (display steps), coarse first: yields a `Refinement` per frame,
        (1) a ray at the centre of every `stride` x `stride` block of pixels, by the fixed-step march
        at PREVIEW_STEPS (march.glsl: it compiles in a fraction of frame.glsl's time, which the
        frame's quadrature then spends), each block filled with its ray's value, then (2) the frame
        `render()` gives, bit-identical: the quadrature chosen for `tolerance` and render_frame. A
        caller that stops iterating (an edit came) skips what is left.
        """
        started = time.perf_counter()
        if stride > 1:
            centres = lambda n: np.minimum(np.arange(-(-n // stride)) * stride + stride // 2, n - 1)
            ys, xs = np.meshgrid(centres(self.height), centres(self.width), indexing="ij")   # a block's, or the edge's
            pixels = np.stack([xs.ravel(), ys.ravel()], axis=1).astype(np.int32)
            values = np.empty((len(pixels), 3), np.float32)
            for k in range(0, len(pixels), TILE_PIXELS):
                values[k:k + TILE_PIXELS] = self.render_pixels(pixels[k:k + TILE_PIXELS], steps=PREVIEW_STEPS)
            blocks = values.reshape(xs.shape + (3,))
            image = np.repeat(np.repeat(blocks, stride, axis=0), stride, axis=1)[:self.height, :self.width]
            yield Refinement("coarse", np.ascontiguousarray(image), time.perf_counter() - started, None)
        quadrature, change = self.choose_quadrature(tolerance)
        image = self.render_frame(quadrature, change=change, cull=tolerance).beauty
        yield Refinement("full", image, time.perf_counter() - started,
                         dataclasses.replace(self.last_frame, tolerance=tolerance))

    def march_frame(self, lights: tuple[Light, ...] | None = None, medium: Medium | None | bool = True,
                    steps: int | None = None, tile_pixels: int = TILE_PIXELS) -> np.ndarray:
        """The whole frame by the fixed-step march (arguments as for render_pixels), in the tiles that
        render_frame renders in (`_tiles`): GPU buffers of `tile_pixels` pixels at most, any frame
        size. A pixel's value does not depend on the tiles (one invocation each, the light batches
        summed per pixel), so the frame is bit-identical to one dispatch of all its pixels."""
        lights = self._emitted(lights)
        image = np.zeros((self.height, self.width, 3), dtype=np.float32)
        for y0, y1, x0, x1 in _tiles(self.width, self.height, tile_pixels):
            ys, xs = np.mgrid[y0:y1, x0:x1]
            pixels = np.stack([xs.ravel(), ys.ravel()], axis=1).astype(np.int32)
            image[y0:y1, x0:x1] = self.render_pixels(pixels, lights, medium, steps).reshape(y1 - y0, x1 - x0, 3)
        return image

    def render_pixels(self, pixels: np.ndarray, lights: tuple[Light, ...] | None = None,
                      medium: Medium | None | bool = True, steps: int | None = None) -> np.ndarray:
        """Radiance (N, 3) at integer pixels (N, 2) given as (x, y).

        `lights` replaces the scene's lights (same prims, same order: only emission and shaping
        values may differ). `medium` replaces the scene's medium; True keeps it, None removes it.
        `steps` overrides the options' step count.
        """
        lights = self._emitted(lights)
        density = _density(self._medium(medium))
        if density not in self._marches:
            self._marches[density] = self._keep(gl.compute(self.ctx, "march.glsl", _density_defines(density)))
        out = self._dispatch(self._marches[density], pixels, 4, lights, medium, steps, accumulate=True)
        radiance = out.reshape(-1, 4)[:, :3].copy()
        indirect = self.indirect_radiance(pixels, lights, medium)
        if indirect is not None:
            radiance += indirect.sum(axis=0)
        if not np.isfinite(radiance).all():
            raise RenderError(f"{self._gpu.source}: the render produced non-finite values")
        return radiance

    def _emitted(self, lights) -> "_EmitterLights":
        """The emitters for `lights` (the scene's lights with new values; None: the scene's own)."""
        if isinstance(lights, _EmitterLights):
            return lights
        if lights is None:
            return _EmitterLights(self._gpu.lights)
        lights = tuple(lights)
        if len(lights) != len(self.scene.lights):
            raise ValueError("lights must match the scene's lights one to one")
        return _EmitterLights(self.emitters.with_values(lights))

    def _medium(self, medium: Medium | None | bool) -> Medium | None:
        """The medium a call renders: True the scene's, None none, else the one given."""
        return self._gpu.medium if medium is True else medium

    # -- frames to a tolerance (frame.glsl) ----------------------------------------------------------

    def probe_pixels(self, count: int = 2048) -> np.ndarray:
        """A regular grid of about `count` pixels over the frame, for choosing the quadrature."""
        stride = max(1, int(math.sqrt(self.width * self.height / count)))
        ys, xs = np.mgrid[stride // 2:self.height:stride, stride // 2:self.width:stride]
        return np.stack([xs.ravel(), ys.ravel()], axis=1).astype(np.int32)

    def choose_quadrature(self, tolerance: float = DEFAULT_TOLERANCE, lights: tuple[Light, ...] | None = None,
                          medium: Medium | None | bool = True) -> tuple[Quadrature, float]:
        """The quadrature for a frame, and the change its last doubling made: the scan resolves the
        shadow maps (`map_scan`), and from Quadrature()'s panels they are doubled until a doubling
        changes the probe pixels' display values by at most `tolerance` anywhere; the doubled count
        is kept, so its error is below that change. Display values: the sRGB
        encoding, in steps of 1/255, of the radiance clipped at DISPLAY_CLIP (so that a lamp's core
        does not set the node count, its relative change is what counts there). The fits choose
        their step count the same way (README, "Model no more than the scene needs"). At most
        LEVELS - 1 doublings each. The lights that a render at `tolerance` leaves out (`cull`) are
        left out here too."""
        lights = self._emitted(lights)
        pixels = self.probe_pixels()
        def display(q):
            linear = np.clip(self.render_frame_pixels(pixels, q, lights, medium, cull=tolerance), 0.0, DISPLAY_CLIP)
            return 255.0 * np.where(linear <= 0.0031308, 12.92 * linear, 1.055 * linear ** (1 / 2.4) - 0.055)
        def refine(quadrature, current, finer):
            change = math.inf           # no doubling measured (llvmpipe's loop limit stopped the first)
            for _ in range(LEVELS - 1):
                candidate = finer(quadrature)
                try:
                    shown = display(candidate)
                except OverLoopBudget:     # llvmpipe: the finest quadrature it runs is kept (a grid's
                    break                  # marched paths make each node cost more)
                change = float(np.abs(shown - current).max()) if len(pixels) else 0.0
                quadrature, current = candidate, shown
                if change <= tolerance:
                    break
            return quadrature, current, change
        quadrature = dataclasses.replace(Quadrature(), scan=self.map_scan())
        current = display(quadrature)
        quadrature, current, change = refine(quadrature, current, lambda q: dataclasses.replace(q, panels=2 * q.panels))
        return quadrature, change

    def map_scan(self) -> int:
        """The visibility scan's cells: one per eight texels at a face's centre (2 / shadow_size
        radians each) across the widest span, pi, as a power of two (at least LEAST_SCAN). The
        scan finds the maps' visibility exactly at any count (scan.glsl): the count only trades
        stretches decided at once against texels walked, and on the street 128 to 512 cells took
        the same time, 1024 (two texels a cell) 1.3x that."""
        need = math.pi / (16.0 / self._shadow_size)
        return max(LEAST_SCAN, 1 << math.ceil(math.log2(need)))

    def render_frame_pixels(self, pixels: np.ndarray, quadrature: Quadrature, lights=None, medium=True,
                            cull: float | None = None) -> np.ndarray:
        """Radiance (N, 3) at pixels (N, 2) by frame.glsl's quadrature: what render_frame gives there."""
        lights = self._emitted(lights)
        return self._frame_dispatch(np.ascontiguousarray(pixels, dtype=np.int32).reshape(-1, 2), quadrature,
                                    lights, medium, aovs=False, cull=cull)[0]

    def render_frame(self, quadrature: Quadrature = Quadrature(), lights: tuple[Light, ...] | None = None,
                     medium: Medium | None | bool = True, aovs: bool = False,
                     progress: Callable[[int, int], None] | None = None, tile_pixels: int = TILE_PIXELS,
                     change: float | None = None, cull: float | None = None) -> FrameParts:
        """The whole frame by frame.glsl's quadrature, in tiles of at most `tile_pixels` pixels (rows
        of the image, in order) and batches of lights; a pixel's value does not depend on either.
        With `cull` (display steps), the lights that cannot change any pixel's display value by
        more than half of it together are left out (usdfog/reach.py; their AOVs are zero).
        `progress(done, total)` is called after each tile. With `aovs` the parts are kept (fog and
        surface per light: L x H x W x 3 floats each); without, only `beauty` is filled. The render's
        choices and time are left in `last_frame`."""
        lights = self._emitted(lights)
        started = time.perf_counter()
        w, h = self.width, self.height
        n = len(self.scene.lights)      # AOVs per scene light: its emitters' summed per tile
        beauty = np.zeros((h, w, 3), dtype=np.float32)
        parts = None
        if aovs:
            parts = dict(ambient=np.zeros((h, w, 3), np.float32), transmittance=np.zeros((h, w), np.float32),
                         fog=np.zeros((n, h, w, 3), np.float32), surface=np.zeros((n, h, w, 3), np.float32))
            if self.indirect_radiance(np.zeros((0, 2), np.int32), lights, medium) is not None:
                parts.update(fog_indirect=np.zeros((h, w, 3), np.float32), surface_indirect=np.zeros((h, w, 3), np.float32))
        tiles = _tiles(w, h, tile_pixels)
        batches = 0
        for done, (y0, y1, x0, x1) in enumerate(tiles, start=1):
            ys, xs = np.mgrid[y0:y1, x0:x1]
            pixels = np.stack([xs.ravel(), ys.ravel()], axis=1).astype(np.int32)
            radiance, tile_parts, batches = self._frame_dispatch(pixels, quadrature, lights, medium, aovs, cull)
            beauty[y0:y1, x0:x1] = radiance.reshape(y1 - y0, x1 - x0, 3)
            if aovs:
                parts["ambient"][y0:y1, x0:x1] = tile_parts["ambient"].reshape(y1 - y0, x1 - x0, 3)
                parts["transmittance"][y0:y1, x0:x1] = tile_parts["transmittance"].reshape(y1 - y0, x1 - x0)
                for key in ("fog_indirect", "surface_indirect"):
                    if key in parts:
                        parts[key][y0:y1, x0:x1] = tile_parts[key].reshape(y1 - y0, x1 - x0, 3)
                for key in ("fog", "surface"):
                    per_light = self.emitters.gather(tile_parts[key], n)
                    parts[key][:, y0:y1, x0:x1] = per_light.reshape(n, y1 - y0, x1 - x0, 3)
            if progress is not None:
                progress(done, len(tiles))
        culled = self._culled(cull, lights, medium)
        methods = tuple("culled" if i in culled else path.name() for i, path in enumerate(self.light_paths(lights, medium)))
        self.last_frame = FrameStats(quadrature, change, self.options.tolerance, len(tiles), batches,
                                     time.perf_counter() - started,
                                     tuple(i for i, s in enumerate(self._fog_shadowed) if not s), methods,
                                     tuple(sorted(culled)))
        if aovs:
            return FrameParts(beauty=beauty, **parts)
        empty = np.zeros((0,), np.float32)
        return FrameParts(beauty, empty, empty, empty, empty)

    def light_paths(self, lights: tuple[Light, ...] | None = None, medium: Medium | None | bool = True) -> list[LightPath]:
        """Per light, how frame.glsl integrates its in-scatter (`LightPath`)."""
        lights, medium = self._emitted(lights), self._medium(medium)
        if not self._fog_shadowed_measured:
            self._fog_shadowed = self._shadows_reaching_fog()
            self._fog_shadowed_measured = True
        paths = []
        for i, light in enumerate(lights):
            sphere = light.kind == "sphere"
            paths.append(LightPath(kind=_KINDS[light.kind],
                                   scan=medium is not None and self._shadowed and self._fog_shadowed[i],
                                   shaping=sphere and (light.shaping or light.lobe is not None),
                                   in_fog=sphere and medium is not None and reach.inside_box(light.position, medium),
                                   coarse=light.background and self.options.coarse_dome))
            # Sun et al.'s closed form is for uniform fog.
            if self.options.closed_form and medium is not None and medium.extinction > 0 and medium.kind == "uniform":
                path = paths[-1]
                if sphere and path.in_fog and not (path.scan or path.shaping) and not self._core_rays(i):
                    paths[-1] = dataclasses.replace(path, closed=True)
        return paths

    def _core_rays(self, i: int) -> bool:
        """Whether a pixel's ray passes through light i's sphere (reach.core_rays), once per light."""
        if i not in self._core:
            self._core[i] = reach.core_rays(self._gpu, self.width, self.height, self._gpu.lights[i], self._radius)
        return self._core[i]

    def _culled(self, cull: float | None, lights, medium) -> dict:
        """The lights a render at `cull` display steps leaves out (reach.culled), for these values."""
        if cull is None:
            return {}
        lights, medium = self._emitted(lights), self._medium(medium)
        key = (cull, tuple((tuple(l.radiant_intensity), l.shaping, tuple(l.focus_tint)) for l in lights),
               None if medium is None else (medium.extinction, medium.albedo))
        if key not in self._culls:
            self._culls = {key: reach.culled(self._gpu, cull, lights, medium)}
        return self._culls[key]

    def _frame_batches(self, quadrature: Quadrature, aovs: bool, paths: list[LightPath],
                       culled=()) -> list[tuple[LightPath, list[int]]]:
        """Batches of lights that share a LightPath (in order of first appearance, lights in scene
        order within one), each under llvmpipe's loop limit; the `culled` lights in none."""
        limit = _LOOP_BUDGET if self._loop_limited else math.inf
        most = (_AOV_RECORD_LIMIT - 1) // 2 if aovs else len(paths)
        batches = []
        for path in dict.fromkeys(p for i, p in enumerate(paths) if i not in culled):
            cost = self._light_cost(path, quadrature)
            if cost >= limit:
                raise OverLoopBudget(f"{self._gpu.source}: {quadrature.describe()} needs {cost} loop iterations "
                                  f"per light, over llvmpipe's {LLVMPIPE_LOOP_LIMIT}; use a larger tolerance")
            members = [i for i, p in enumerate(paths) if p == path and i not in culled]
            per_batch = max(1, min(most, int((limit - 1) // cost) if limit < math.inf else most))
            batches += [(path, members[k:k + per_batch]) for k in range(0, len(members), per_batch)]
        return batches

    def _light_cost(self, path: LightPath, quadrature: Quadrature) -> int:
        """frame.glsl's loop iterations per light of this path at most (llvmpipe's limit counts them)."""
        return (path.quadrature(quadrature).loop_iterations(path.scan, self._walk(path, quadrature),
                                                             _grid_loops(self._gpu.medium))
                + (CLOSED_FORM_LOOPS if path.closed else 0))

    def _walk(self, path: LightPath, quadrature: Quadrature) -> int:
        """scan.glsl's steps per walk for this light's batches (0: no walk, the coarse scan or none)."""
        if not path.scan or path.coarse:
            return 0
        return walk_steps(path.kind, path.quadrature(quadrature).scan, self._shadow_size)

    def _frame_program(self, quadrature: Quadrature, aovs: bool, path: LightPath, density: str = "uniform"):
        key = (quadrature.order, aovs, tuple(sorted(path.defines().items())), density)   # the program is its defines
        if key not in self._frame_programs:
            defines = {"ORDER": quadrature.order, **path.defines(), "MAX_EDGES": _MAX_EDGES,
                       "BOUND_LEVELS": self._bound_levels, "BLOCK_SHIFT": BLOCK_SHIFT, "BLOCK2_SHIFT": BLOCK2_SHIFT,
                       **({"AOVS": 1} if aovs else {}), **_density_defines(density)}
            self._frame_programs[key] = self._keep(gl.compute(self.ctx, "frame.glsl", defines))
        return self._frame_programs[key]

    def _frame_dispatch(self, pixels, quadrature: Quadrature, lights, medium, aovs: bool, cull: float | None = None):
        """(radiance (N, 3), parts or None, batch count) at pixels by frame.glsl, batch after batch.
        The light table is uploaded in batch order, so that each batch is a range of it."""
        lights, medium = self._emitted(lights), self._medium(medium)
        count = len(pixels)
        if count and (pixels.min() < 0 or (pixels[:, 0] >= self.width).any() or (pixels[:, 1] >= self.height).any()):
            raise ValueError("pixel outside the image")
        paths = self.light_paths(lights, medium)
        batches = self._frame_batches(quadrature, aovs, paths, self._culled(cull, lights, medium))
        if not batches:      # no lights, or none left: one dispatch for the ambient term
            batches = [(LightPath(0, False, False, False), [])]
        radiance = np.zeros((count, 3), dtype=np.float32)
        n = len(lights)
        parts = None
        if aovs:
            parts = dict(ambient=np.zeros((count, 3), np.float32), transmittance=np.zeros((count,), np.float32),
                         fog=np.zeros((n, count, 3), np.float32), surface=np.zeros((n, count, 3), np.float32))
        if count == 0:
            return radiance, parts, len(batches)
        groups = -(-count // _GROUP)
        if groups > _MAX_GROUPS:
            raise RenderError(f"{count} pixels exceed one dispatch ({_MAX_GROUPS * _GROUP}); render in tiles")
        most_records = max(1 + 2 * len(members) for _, members in batches) if aovs else 1
        if self._ensure_buffers(count, 4 * most_records) or not np.array_equal(pixels, self._pixels):
            self._pixel_buffer.write(pixels.tobytes())
            self._pixels = pixels.copy()
        order = [i for _, members in batches for i in members]
        self._lights_buffer.write(self._light_table(lights)[order or [0]].tobytes())
        self._bind()
        self._bounds.bind_to_storage_buffer(4)
        if any(path.scan for path, _ in batches):     # only scan.glsl has them (SCAN 1)
            self._ensure_edges(count)
        begin = 0
        for path, members in batches:
            program = self._frame_program(quadrature, aovs, path, _density(medium))
            self._set_uniforms(program, medium, len(lights))
            _set(program, "steps", 1)
            _set(program, "panels", quadrature.panels)
            _set(program, "scan", path.quadrature(quadrature).scan)
            _set(program, "halvings", path.quadrature(quadrature).halvings)
            _set(program, "bounds_width", self._bounds_width)
            _set(program, "walk", self._walk(path, quadrature))
            program["pixel_count"] = count
            end = begin + len(members)
            _set(program, "light_begin", begin)
            _set(program, "light_end", end)
            program.run(groups)
            records = 1 + 2 * len(members) if aovs else 1
            out = np.frombuffer(self._out_buffer.read(size=count * records * 16), dtype=np.float32)
            out = out.reshape(count, records, 4)
            if not aovs:
                radiance += out[:, 0, :3]      # batch after batch
            else:
                if begin == 0:
                    parts["ambient"][:] = out[:, 0, :3]
                    parts["transmittance"][:] = out[:, 0, 3]
                    radiance += out[:, 0, :3]
                for j, light in enumerate(members):
                    parts["fog"][light] = out[:, 1 + 2 * j, :3]
                    parts["surface"][light] = out[:, 2 + 2 * j, :3]
                    radiance += out[:, 2 + 2 * j, :3] + out[:, 1 + 2 * j, :3]   # L += surface + fog, as the shader
            begin = end
        indirect = self.indirect_radiance(pixels, lights, medium)
        if indirect is not None:
            radiance += indirect.sum(axis=0)
            if aovs:
                parts["fog_indirect"], parts["surface_indirect"] = indirect
        if not np.isfinite(radiance).all():
            raise RenderError(f"{self._gpu.source}: the render produced non-finite values")
        return radiance, parts, len(batches)

    def decompose(self, pixels: np.ndarray, medium: Medium | None | bool = True, steps: int | None = None,
                  sigma: np.ndarray | None = None) -> "Parts":
        """The parameter-independent parts of the march at `pixels` (shaders/decompose.glsl): every
        node, or with `sigma` (a grid of sigma_t values) the in-scatter sums tabulated on it."""
        n_lights, steps = len(self._gpu.lights), steps or self.options.steps
        tabulate = sigma is not None
        key = (tabulate, _density(self._medium(medium)))
        if key not in self._decompose:
            defines = {**({"TABULATE": 1} if tabulate else {}), **_density_defines(key[1])}
            self._decompose[key] = self._keep(gl.compute(self.ctx, "decompose.glsl", defines))
        program = self._decompose[key]
        if tabulate:
            if len(sigma) != TABLE_SIZE:
                raise ValueError(f"the sigma_t grid has {TABLE_SIZE} values (shaders/decompose.glsl)")
            program["sigma_grid"].write(np.asarray(sigma, dtype="f4").tobytes())
        per_light = 2 * TABLE_SIZE if tabulate else steps
        stride = 1 + n_lights + n_lights * per_light
        raw = self._dispatch(program, pixels, 4 * stride, None, medium, steps).reshape(-1, stride, 4)
        body = raw[:, 1 + n_lights:].reshape(-1, n_lights, per_light, 4).astype(np.float64)
        common = dict(path_in_fog=raw[:, 0, 0].astype(np.float64),
                      surface=raw[:, 1:1 + n_lights, :3].astype(np.float64),
                      surface_path=raw[:, 1:1 + n_lights, 3].astype(np.float64),
                      owner=self.emitters.owner, share=self.emitters.share)
        if not tabulate:
            return Parts(**common, nodes=body[..., :3], node_path=body[..., 3])
        return Parts(**common, sigma=np.asarray(sigma, dtype=np.float64), table=body[:, :, :TABLE_SIZE, :3],
                     slope=-body[:, :, TABLE_SIZE:, :3])

    # -- the indirect light (usdfog/indirect/, shaders/indirect.glsl) ------------------------------

    @property
    def near_field(self) -> float:
        """The smallest light distance the shaders evaluate the 1/d^2 law at (a zero radius's clamp)."""
        return self._near_field

    def occluded(self, i: int, distance: float) -> float:
        """The share of the sphere around sphere emitter i (by solid angle) that its shadow maps
        hold something closer than `distance` in (0 without maps)."""
        if not self._shadowed or self._gpu.lights[i].kind != "sphere":
            return 0.0
        faces, n = self.shadow_maps(i), self._shadow_size
        s = (np.arange(n) + 0.5) / n * 2.0 - 1.0
        solid = (1.0 + s[:, None] ** 2 + s[None, :] ** 2) ** -1.5          # a cube texel's solid angle, relative
        return float((solid * (faces < distance)).sum() / (6.0 * solid.sum()))

    def indirect(self, sigma_t: float):
        """usdfog/indirect's model of this scene (grid, surfels, the direct light at both) for fog of
        about this extinction, made once (again only where sigma_t is far from the last one's)."""
        if self._indirect is None or not self._indirect.serves(sigma_t):
            from .indirect.model import Indirect
            self._indirect = Indirect(self, sigma_t, self.options.indirect_cells)
            self._indirect_fields = self._release_fields()
        return self._indirect

    def _release_fields(self):
        if self._indirect_fields is not None:
            self._resources.remove(self._indirect_fields[1])
            self._indirect_fields[1].release()
        return None

    def indirect_radiance(self, pixels: np.ndarray, lights=None, medium: Medium | None | bool = True) -> np.ndarray | None:
        """The indirect light at integer pixels (N, 2): (2, N, 3), the fog's in-scatter of it and its
        reflection by the surface seen, float32; None unless the medium traces multiple scattering."""
        lights, medium = self._emitted(lights), self._medium(medium)
        if medium is None or not medium.multiple or medium.extinction <= 0 or medium.albedo <= 0 or not len(lights):
            return None
        indirect = self.indirect(medium.extinction)
        owner, share = self.emitters.owner, self.emitters.share
        first = [int(np.flatnonzero(owner == l)[0]) for l in range(len(self.scene.lights))]
        intensity = np.array([lights[e].radiant_intensity / share[e] for e in first], np.float64)   # per scene light
        key = (medium.extinction, medium.albedo, intensity.tobytes())
        if self._indirect_fields is None or self._indirect_fields[0] != key:
            phi, fog, flux = indirect.solve(medium.extinction, medium.albedo).fields(medium.albedo)
            channel = (lambda f: f[:, [0, 0, 0]]) if phi.shape[1] == 1 else (lambda f: f)
            total = lambda f: np.einsum("lc,lcx->cx", intensity, channel(f).reshape(len(first), 3, -1))
            cells = np.stack([total(phi), total(fog)] + [total(flux[k]) for k in range(3)], axis=1)   # (3, 5, C)
            packed = np.zeros((cells.shape[2], 5, 4), np.float32)
            packed[..., :3] = cells.transpose(2, 1, 0)
            self._release_fields()
            self._indirect_fields = (key, self._keep(self.ctx.buffer(packed.tobytes())))
        if "indirect" not in self._decompose:
            self._decompose["indirect"] = self._keep(gl.compute(self.ctx, "indirect.glsl"))
        program = self._decompose["indirect"]
        grid = indirect.grid
        scale = np.eye(4)
        scale[:3, :3] = np.diag(1.0 / grid.cell)
        scale[:3, 3] = -grid.lo / grid.cell
        grid_from_world = scale @ np.linalg.inv(grid.world_from_box)
        pixels = np.ascontiguousarray(pixels, dtype=np.int32).reshape(-1, 2)
        out = np.zeros((2, len(pixels), 3), np.float32)
        from .indirect.grid import MOST_NODES
        from .indirect.transport import OFFSET
        for begin in range(0, len(pixels), _MAX_GROUPS * _GROUP):
            part = pixels[begin:begin + _MAX_GROUPS * _GROUP]
            self._ensure_buffers(len(part), 8)
            self._pixel_buffer.write(part.tobytes())
            self._pixels = part.copy()
            self._bind()
            self._indirect_fields[1].bind_to_storage_buffer(4)
            self._set_uniforms(program, medium, len(lights))
            _set(program, "grid_from_world", grid_from_world.T.astype("f4").tobytes())
            _set(program, "grid_shape", tuple(int(n) for n in grid.shape))
            _set(program, "spacing", grid.spacing)
            _set(program, "offset", OFFSET * grid.spacing)
            _set(program, "most_nodes", MOST_NODES)
            self._core_uniforms(program, indirect, medium, intensity)
            program["pixel_count"] = len(part)
            program.run(-(-len(part) // _GROUP))
            records = np.frombuffer(self._out_buffer.read(size=len(part) * 32), np.float32).reshape(len(part), 2, 4)
            out[:, begin:begin + len(part)] = records[..., :3].transpose(1, 0, 2)
        return out

    def _core_uniforms(self, program, indirect, medium: Medium, intensity: np.ndarray):
        """indirect.glsl's cores (usdfog/indirect/nearfield.py) for these values."""
        from .indirect.nearfield import MAX_CORES, ORDERS, TABLE
        core = indirect.core
        _set(program, "core_count", len(core))
        if not len(core):
            return
        rho, sigma_t = medium.albedo, medium.extinction
        weight = np.zeros((MAX_CORES, ORDERS, 4), np.float32)
        position = np.zeros((MAX_CORES, 4), np.float32)
        for k in range(ORDERS):
            weight[:len(core), k, :3] = rho ** (k + 2) * sigma_t / (4.0 * math.pi) * intensity[indirect.core_owner]
        position[:len(core), :3] = core.position
        _set(program, "core_position", position.tobytes())
        _set(program, "core_weight", weight.tobytes())
        tables = np.ascontiguousarray(indirect.table(sigma_t)[..., :TABLE], dtype=np.float32)
        if self._core_tables is not None:
            self._resources.remove(self._core_tables)
            self._core_tables.release()
        self._core_tables = self._keep(self.ctx.buffer(tables.tobytes()))
        self._core_tables.bind_to_storage_buffer(5)
        _set(program, "core_span", core.span)
        _set(program, "core_reach", core.reach)
        grid = indirect.grid
        world_from_grid = grid.world_from_box.copy()
        world_from_grid[:3, :3] = grid.world_from_box[:3, :3] * grid.cell[None, :]
        world_from_grid[:3, 3] = grid.world_from_box[:3, :3] @ grid.lo + grid.world_from_box[:3, 3]
        _set(program, "world_from_grid", world_from_grid.T.astype("f4").tobytes())

    def surfaces(self, pixels: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """What the G-buffer holds at integer pixels (N, 2) as (x, y): whether a surface is hit, its
        world position (N, 3), its unit normal as rasterised (N, 3; either side), its diffuse
        albedo kd (N, 3) and its material's index in `materials` (N,)."""
        if self._gbuffer_data is None:
            read = lambda t: np.frombuffer(t.read(), np.float32).reshape(self.height, self.width, 4)
            self._gbuffer_data = (read(self._gbuffer[0]), read(self._gbuffer[1]))
        position, normal = self._gbuffer_data
        pixels = np.asarray(pixels, np.int64).reshape(-1, 2)
        p, n = position[pixels[:, 1], pixels[:, 0]], normal[pixels[:, 1], pixels[:, 0]]
        kd = np.array([m.kd for m in self.materials], np.float64)[n[:, 3].astype(np.int64)]
        unit = n[:, :3] / np.maximum(np.linalg.norm(n[:, :3], axis=1, keepdims=True), 1e-30)
        return p[:, 3] > 0.5, p[:, :3].astype(np.float64), unit.astype(np.float64), kd, n[:, 3].astype(np.int64)

    def direct_light(self, points: np.ndarray, normals: np.ndarray | None = None) -> np.ndarray:
        """Each emitter's direct light at world `points` (N, 3), per unit of its intensity
        (shaders/points.glsl): (N, E, 4), rgb the fluence factor, or with `normals` (N, 3) the
        irradiance factor of a surface facing that way, and w the light path's length in the fog (the
        scene's box). Shadows as the renders have them."""
        points = np.asarray(points, np.float64).reshape(-1, 3)
        count, emitters = len(points), len(self._gpu.lights)
        out = np.zeros((count, emitters, 4), np.float32)
        if count == 0 or emitters == 0:
            return out
        if "points" not in self._decompose:
            self._decompose["points"] = self._keep(gl.compute(self.ctx, "points.glsl"))
        program = self._decompose["points"]
        records = np.zeros((count, 2, 4), np.float32)
        records[:, 0, :3] = points
        if normals is not None:
            records[:, 1, :3] = np.asarray(normals, np.float64).reshape(-1, 3)
            records[:, 1, 3] = 1.0
        chunk = min(_MAX_GROUPS * _GROUP, max(_GROUP, (64 << 20) // (16 * emitters)))   # <= 64 MiB out
        self._lights_buffer.write(self._light_table(self._gpu.lights).tobytes())
        self._set_uniforms(program, self._gpu.medium, emitters)
        _set(program, "light_begin", 0)
        _set(program, "light_end", emitters)
        for begin in range(0, count, chunk):
            part = records[begin:begin + chunk]
            n = len(part)
            points_buffer = self.ctx.buffer(part.tobytes())
            out_buffer = self.ctx.buffer(reserve=n * emitters * 16)
            try:
                points_buffer.bind_to_storage_buffer(0)
                self._lights_buffer.bind_to_storage_buffer(1)
                out_buffer.bind_to_storage_buffer(3)
                self._atlas.use(2)
                program["point_count"] = n
                program.run(-(-n // _GROUP))
                out[begin:begin + n] = np.frombuffer(out_buffer.read(), np.float32).reshape(n, emitters, 4)
            finally:
                points_buffer.release()
                out_buffer.release()
        if not np.isfinite(out).all():
            raise RenderError(f"{self._gpu.source}: the direct light at the indirect light's points is not finite")
        return out

    def _dispatch(self, program, pixels, floats_per_pixel, lights, medium, steps=None, accumulate=False) -> np.ndarray:
        """Run march.glsl or decompose.glsl at `pixels`, in batches of lights that stay under
        llvmpipe's loop limit (about lights x (steps + 64) iterations per invocation): `accumulate`
        sums the batches' records (the march's radiance), else each batch writes its own lights'
        records (the decomposition's)."""
        lights, medium = self._emitted(lights), self._medium(medium)
        steps = steps or self.options.steps
        per_batch = max(1, len(lights))
        if self._loop_limited:
            loops = _grid_loops(medium)    # a grid: its view and surface paths marched too
            per_batch = min(per_batch, LLVMPIPE_LOOP_LIMIT // (steps * loops + 64 + loops - 1))
            if per_batch < 1:
                raise RenderError(f"{self._gpu.source}: {steps} steps exceed llvmpipe's {LLVMPIPE_LOOP_LIMIT} "
                                  "loop iterations per ray; use fewer steps")
        pixels = np.ascontiguousarray(pixels, dtype=np.int32).reshape(-1, 2)
        count = len(pixels)
        if count == 0:
            return np.zeros((0, floats_per_pixel), dtype=np.float32)
        if pixels.min() < 0 or (pixels[:, 0] >= self.width).any() or (pixels[:, 1] >= self.height).any():
            raise ValueError("pixel outside the image")
        groups = -(-count // _GROUP)
        if groups > _MAX_GROUPS:
            raise RenderError(f"{count} pixels exceed one dispatch ({_MAX_GROUPS * _GROUP}); render in tiles")
        if self._ensure_buffers(count, floats_per_pixel) or not np.array_equal(pixels, self._pixels):
            self._pixel_buffer.write(pixels.tobytes())  # a fit's trials read the same pixels: once
            self._pixels = pixels.copy()
        self._lights_buffer.write(self._light_table(lights).tobytes())
        self._set_uniforms(program, medium, len(lights))
        _set(program, "steps", steps)
        program["pixel_count"] = count
        self._bind()
        size = count * floats_per_pixel * 4
        read = lambda: np.frombuffer(self._out_buffer.read(size=size), dtype=np.float32).reshape(count, floats_per_pixel)
        total = None
        for begin in range(0, max(1, len(lights)), per_batch):
            _set(program, "light_begin", begin)
            _set(program, "light_end", min(len(lights), begin + per_batch))
            program.run(groups)
            if accumulate:
                total = read() if total is None else total + read()
        return total if accumulate else read()

    def _bind(self):
        """The buffers and textures every pass reads, at the bindings common.glsl declares."""
        self._pixel_buffer.bind_to_storage_buffer(0)
        self._lights_buffer.bind_to_storage_buffer(1)
        self._materials_buffer.bind_to_storage_buffer(2)
        self._out_buffer.bind_to_storage_buffer(3)
        self._gbuffer[0].use(0)
        self._gbuffer[1].use(1)
        self._atlas.use(2)
        if self._grid_texture is not None:
            self._grid_texture.use(3)

    def _ensure_edges(self, count: int):
        """scan.glsl's scratch buffers, bound: the edges (MAX_EDGES floats per pixel of a dispatch)
        and the undecided cells of a coarse group (BLOCK * BLOCK2 pairs of floats per pixel)."""
        for k, per_pixel in enumerate((_MAX_EDGES * 4, BLOCK * BLOCK2 * 8)):
            size = max(1, count) * per_pixel
            if self._scratch[k] is None or self._scratch[k].size < size:
                if self._scratch[k] is not None:
                    self._resources.remove(self._scratch[k])
                    self._scratch[k].release()
                self._scratch[k] = self._keep(self.ctx.buffer(reserve=size))
            self._scratch[k].bind_to_storage_buffer(5 + k)

    def _ensure_buffers(self, count: int, floats_per_pixel: int) -> bool:
        """Grow the pixel and output buffers when a dispatch needs more (they are reused); True when
        the pixel buffer is new."""
        new = self._pixel_buffer is None or self._pixel_buffer.size < count * 8
        if new:
            if self._pixel_buffer is not None:
                self._resources.remove(self._pixel_buffer)
                self._pixel_buffer.release()
            self._pixel_buffer = self._keep(self.ctx.buffer(reserve=count * 8))
        size = count * floats_per_pixel * 4
        if self._out_buffer is None or self._out_buffer.size < size:
            if self._out_buffer is not None:
                self._resources.remove(self._out_buffer)
                self._out_buffer.release()
            self._out_buffer = self._keep(self.ctx.buffer(reserve=size))
        return new

    def _set_uniforms(self, prog, medium: Medium | None, light_count: int):
        scene = self._gpu
        c = scene.camera
        _set(prog, "gbuffer_position", 0)
        _set(prog, "gbuffer_normal", 1)
        _set(prog, "shadow_atlas", 2)
        _set(prog, "density_grid", 3)
        _set(prog, "world_from_camera", c.world_from_camera.T.astype("f4").tobytes())
        _set(prog, "window", cam.window(c, self.width, self.height))
        _set(prog, "resolution", (self.width, self.height))
        _set(prog, "orthographic", c.projection == "orthographic")
        _set(prog, "light_count", light_count)
        _set(prog, "steps", self.options.steps)
        _set(prog, "near_field", self._near_field)
        _set(prog, "shadows", self._shadowed)
        _set(prog, "shadow_size", self._shadow_size)
        _set(prog, "has_medium", medium is not None)
        if medium is not None and medium.grid is not None and not medium.grid.same(
                self.scene.medium.grid if self.scene.medium is not None else None):
            raise ValueError("a density grid's fog renders with the scene's own grid (Medium.with_values)")
        if medium is not None:
            _set(prog, "box_from_world", medium.box_from_world.T.astype("f4").tobytes())
            _set(prog, "box_min", tuple(medium.box_min))
            _set(prog, "box_max", tuple(medium.box_max))
            _set(prog, "up", tuple(float(c) for c in medium.up))
            _set(prog, "height_origin", float(medium.height_origin))
            _set(prog, "inverse_falloff", float(medium.inverse_falloff))
        _set(prog, "sigma_t", medium.extinction if medium else 0.0)
        _set(prog, "rho", medium.albedo if medium else 0.0)
        _set(prog, "L_m", medium.ambient_term if medium else 0.0)

    def release(self):
        for resource in reversed(self._resources):
            resource.release()
        self._resources.clear()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.release()


class OverLoopBudget(RenderError):
    """A frame quadrature whose loops per light exceed llvmpipe's limit."""


def _density(medium: Medium | None) -> str:
    """How a call's fog varies (scene.Medium.kind): its programs are built with HEIGHT_FOG or GRID_FOG
    (shaders/medium.glsl) for height fog or a density grid; uniform fog keeps the programs without
    either, so its renders and fits cost what they did."""
    return "uniform" if medium is None else medium.kind


def _density_defines(density: str) -> dict[str, int]:
    if density == "grid":
        return {"GRID_FOG": 1, "GRID_STEPS_PER_VOXEL": GRID_STEPS_PER_VOXEL, "GRID_MAX_STEPS": GRID_MAX_STEPS}
    return {"HEIGHT_FOG": 1} if density == "height" else {}


def _grid_loops(medium: Medium | None) -> int:
    """The loop iterations a quadrature node costs: 1, and in a density grid's fog the marches of
    its view and light paths (shaders/medium.glsl segment_depth), GRID_MAX_STEPS each at most."""
    return 1 + 2 * GRID_MAX_STEPS if _density(medium) == "grid" else 1


def _set(prog, name, value):
    """Set a uniform the compiler kept; GLSL drops the ones a program never reads."""
    if name not in prog:
        return
    if isinstance(value, bytes):
        prog[name].write(value)
    else:
        prog[name].value = value
