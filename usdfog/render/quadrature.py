"""The two quadratures of the ray march's integral and what they cost (README, "Rendering model"):
frame.glsl's to a tolerance (`Quadrature`, `LightPath`, the choice of node counts) and, for both,
the loop iterations llvmpipe's limit counts. No GL here: the Renderer builds programs from these
numbers (`LightPath.defines`, `density_defines`) and dispatches them.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Callable

import numpy as np

from ..errors import RenderError
from ..scene import Medium

KINDS = {"sphere": 0, "distant": 1}   # common.glsl's LIGHT_* (an emitter is one or the other)
DEFAULT_TOLERANCE = 0.03    # display steps (of 255): the largest change the last doubling of the nodes may make
# llvmpipe ends a shader invocation's loops, all of them together, after 65535 iterations (gallivm's
# loop limiter) and carries on with wrong sums; the march loops about lights x (steps + 64) times.
LLVMPIPE_LOOP_LIMIT = 65535
# A density grid's optical depth along a path is marched (shaders/medium.glsl segment_depth): nodes
# per voxel the path crosses, and at most this many per path (each a trilinear lookup; llvmpipe's
# loop limit counts them, `grid_loops`).
GRID_STEPS_PER_VOXEL = 2
GRID_MAX_STEPS = 64
# scan.glsl's constants, passed to it as defines:
# Shadow edges a ray keeps per light (the exact scan's). A ray that runs along a shadow sheet seen
# nearly edge-on crosses the staircase of the map's texels over and over: on examples/god_rays at
# 600 x 400 one ray has 212 edges, 474 rays more than 32 (scan.glsl's SCAN_STATS). With 32 the scan
# dropped the rest, the ray's lit intervals after its 32nd edge with them: up to 57 display steps
# darker than a 4096-step march along a shaft's edge, which no doubling of the panels changes.
# A ray that still has more is counted (scan.glsl `Overflows`, FrameStats.overflows) and warned of.
MAX_EDGES = 256
# In a density grid's fog each panel's nodes march the grid, and the panels of 256 edges are over
# llvmpipe's loop limit (84475 iterations for a point light): 32 there, as before (max_edges).
GRID_MAX_EDGES = 32
COARSE_EDGES = 32           # the coarse scan's (a dome's direction): its LEAST_SCAN cells, in a local array
# The exact scan's stretches: cells in groups of BLOCK, groups in coarse groups of BLOCK2. 4 x 4
# did 24% fewer stretch tests on the street (a 64-cell coarse group was decided at once in 7% of
# cases there), yet took as long (4.57 CPU s against 4.66, in turn in one run), and 1.15x as long
# where the coarse groups decide everything (the analytic stages with a shadow map but no shadow in
# the fog: four times the coarse tests): benchmarks/results/render_speed.md, issue 25.
BLOCK_SHIFT = 3             # log2 of the cells per group
BLOCK2_SHIFT = 3            # log2 of the groups per coarse group
BLOCK, BLOCK2 = 1 << BLOCK_SHIFT, 1 << BLOCK2_SHIFT
LEAST_SCAN = 64             # the fewest cells a scan takes: a dome's coarse scan, and map_scan's floor
LOOP_BUDGET = 60000         # loop iterations a frame dispatch may plan for, under LLVMPIPE_LOOP_LIMIT
AOV_RECORD_LIMIT = 129      # vec4 records per pixel of an AOV dispatch (1 + 2 lights each)


@dataclasses.dataclass(frozen=True)
class Quadrature:
    """The node counts of frame.glsl's quadrature (per light per ray):

    | field    | meaning |
    |---|---|
    | panels   | Gauss-Legendre panels across the ray's span in the fog; a lit interval gets at least one |
    | order    | Gauss-Legendre nodes per panel (2, 3, 4 or 6) |
    | scan     | cells of the visibility scan across the span, for lights that something shadows: it finds the shadow maps' visibility exactly whatever their number (scan.glsl), which sets only how much is decided at once; a ray keeps `max_edges` edges per light (256; 32 in a density grid's fog), and drops any after them (counted: FrameStats.overflows) |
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


    def loop_iterations(self, scanned: bool, walk: int = 0, node_loops: int = 1, edges: int | None = None) -> int:
        """An upper bound on frame.glsl's loop iterations per light (the Gauss-Legendre loop counted
        as if not unrolled): its panels, and for a light whose visibility is scanned scan.glsl's
        stretches (a step per coarse group, group and cell) and, with `walk` (the exact scan's steps
        per cell, `walk_steps`), a walk of every cell, else the coarse scan's cells and halvings.
        `node_loops`: what a node costs (`grid_loops`: a density grid marches its paths); `edges`: the
        exact scan's cap (max_edges; MAX_EDGES)."""
        exact = MAX_EDGES if edges is None else edges
        edges = exact if walk else COARSE_EDGES
        panels = 16 * self.panels + (edges // 2 + 1 if scanned else 1)
        work = panels * (self.order * node_loops + 1) + 1 + 2 * (node_loops - 1)
        if not scanned:
            return work
        if walk:
            return work + self.scan // (BLOCK * BLOCK2) + self.scan // BLOCK + self.scan * (1 + walk) + exact + 1
        return work + self.scan + COARSE_EDGES * (self.halvings + 1) + 1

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
    if kind == KINDS["sphere"]:
        return math.ceil(2.12 * math.pi * shadow_size / scan) + 7
    return 2 * math.ceil(shadow_size / scan) + 3


# A dome's direction stands for a cell of 4 pi / 64 sr: its shadow in the fog is blurred over that
# cell in truth, so finding its hard edge finely buys nothing: the error against 256 directions is
# the same at the frame's scan and at this one, which is 3-4x faster (benchmarks/area_lights.py).
COARSE_SCAN = {"scan": LEAST_SCAN, "halvings": 2}
CLOSED_FORM_LOOPS = 2 * (12 + 20) + 1   # airlight.glsl's loop iterations per light (two U(z), if not unrolled)
LEVELS = 7                  # quadratures a tolerance is sought among: Quadrature(), doubled 6 times
DISPLAY_CLIP = 8.0          # radiance above which choose_quadrature compares no more (3 stops over white)


def map_scan(shadow_size: int) -> int:
    """The visibility scan's cells: one per eight texels at a face's centre (2 / shadow_size
    radians each) across the widest span, pi, as a power of two (at least LEAST_SCAN). The
    scan finds the maps' visibility exactly at any count (scan.glsl): the count only trades
    stretches decided at once against texels walked, and on the street 128 to 512 cells took
    the same time, 1024 (two texels a cell) 1.3x that."""
    need = math.pi / (16.0 / shadow_size)
    return max(LEAST_SCAN, 1 << math.ceil(math.log2(need)))


def display_steps(linear: np.ndarray) -> np.ndarray:
    """What choose_quadrature compares: the sRGB encoding, in steps of 1/255, of the radiance
    clipped at DISPLAY_CLIP (so that a lamp's core does not set the node count, its relative change
    is what counts there)."""
    linear = np.clip(linear, 0.0, DISPLAY_CLIP)
    return 255.0 * np.where(linear <= 0.0031308, 12.92 * linear, 1.055 * linear ** (1 / 2.4) - 0.055)


class OverLoopBudget(RenderError):
    """A frame quadrature whose loops per light exceed llvmpipe's limit."""


def choose(start: Quadrature, shown: Callable[[Quadrature], np.ndarray], tolerance: float) -> tuple[Quadrature, float]:
    """The quadrature for a frame, and the change its last doubling made: from `start` the panels
    are doubled until a doubling changes `shown` (the probe pixels' display values at a quadrature)
    by at most `tolerance` anywhere; the doubled count is kept, so its error is below that change.
    At most LEVELS - 1 doublings. A quadrature over llvmpipe's loop budget (`OverLoopBudget`) ends
    the search at the finest that ran (change inf when not even the first doubling did)."""
    quadrature, current = start, shown(start)
    change = math.inf           # no doubling measured (llvmpipe's loop limit stopped the first)
    for _ in range(LEVELS - 1):
        candidate = dataclasses.replace(quadrature, panels=2 * quadrature.panels)
        try:
            finer = shown(candidate)
        except OverLoopBudget:     # llvmpipe: the finest quadrature it runs is kept (a grid's
            break                  # marched paths make each node cost more)
        change = float(np.abs(finer - current).max()) if finer.size else 0.0
        quadrature, current = candidate, finer
        if change <= tolerance:
            break
    return quadrature, change


@dataclasses.dataclass(frozen=True, order=True)
class LightPath:
    """How frame.glsl integrates one light's in-scatter: the defines of the program built for it
    (llvmpipe runs both sides of every branch, so what a light does not need is compiled out).

    | field   | meaning |
    |---|---|
    | kind    | `KINDS`: 0 sphere, 1 distant |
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

    def walk(self, frame: "Quadrature", shadow_size: int) -> int:
        """scan.glsl's steps per walk for this light's batches (0: no walk, the coarse scan or none)."""
        if not self.scan or self.coarse:
            return 0
        return walk_steps(self.kind, self.quadrature(frame).scan, shadow_size)

    def cost(self, frame: "Quadrature", shadow_size: int, medium: Medium | None) -> int:
        """frame.glsl's loop iterations per light of this path at most (llvmpipe's limit counts them)."""
        return (self.quadrature(frame).loop_iterations(self.scan, self.walk(frame, shadow_size), grid_loops(medium),
                                                       max_edges(density(medium)))
                + (CLOSED_FORM_LOOPS if self.closed else 0))


def frame_batches(paths: list[LightPath], quadrature: Quadrature, shadow_size: int, medium: Medium | None,
                  aovs: bool, culled=(), loop_limited: bool = True, source: str = "") -> list[tuple[LightPath, list[int]]]:
    """frame.glsl's batches: the lights (indices of `paths`) that share a LightPath, in order of
    first appearance and in scene order within one, each batch under llvmpipe's loop budget where
    `loop_limited` (`LightPath.cost` per light, with the scene's `medium`), at most
    (AOV_RECORD_LIMIT - 1) / 2 lights with `aovs`; the `culled` lights in none. A path whose one
    light is over the budget raises OverLoopBudget (`source`: the stage, for the message)."""
    limit = LOOP_BUDGET if loop_limited else math.inf
    most = (AOV_RECORD_LIMIT - 1) // 2 if aovs else len(paths)
    batches = []
    for path in dict.fromkeys(p for i, p in enumerate(paths) if i not in culled):
        cost = path.cost(quadrature, shadow_size, medium)
        if cost >= limit:
            raise OverLoopBudget(f"{source}: {quadrature.describe()} needs {cost} loop iterations "
                                 f"per light, over llvmpipe's {LLVMPIPE_LOOP_LIMIT}; use a larger tolerance")
        members = [i for i, p in enumerate(paths) if p == path and i not in culled]
        per_batch = max(1, min(most, int((limit - 1) // cost) if limit < math.inf else most))
        batches += [(path, members[k:k + per_batch]) for k in range(0, len(members), per_batch)]
    return batches


def density(medium: Medium | None) -> str:
    """How a call's fog varies (scene.Medium.kind): its programs are built with HEIGHT_FOG or GRID_FOG
    (shaders/medium.glsl) for height fog or a density grid; uniform fog keeps the programs without
    either, so its renders and fits cost what they did."""
    return "uniform" if medium is None else medium.kind


def density_defines(kind: str) -> dict[str, int]:
    if kind == "grid":
        return {"GRID_FOG": 1, "GRID_STEPS_PER_VOXEL": GRID_STEPS_PER_VOXEL, "GRID_MAX_STEPS": GRID_MAX_STEPS}
    return {"HEIGHT_FOG": 1} if kind == "height" else {}


def max_edges(kind: str) -> int:
    """The shadow edges the exact scan keeps per ray and light in fog of this `density`."""
    return GRID_MAX_EDGES if kind == "grid" else MAX_EDGES


def grid_loops(medium: Medium | None) -> int:
    """The loop iterations a quadrature node costs: 1, and in a density grid's fog the marches of
    its view and light paths (shaders/medium.glsl segment_depth), GRID_MAX_STEPS each at most."""
    return 1 + 2 * GRID_MAX_STEPS if density(medium) == "grid" else 1


def march_batch(lights: int, steps: int, medium: Medium | None, loop_limited: bool) -> int:
    """Lights per dispatch of march.glsl or decompose.glsl at `steps`: all of them, or under
    llvmpipe's loop limit (about lights x (steps + 64) iterations per invocation; a grid's view and
    surface paths marched too); 0 where not even one light fits."""
    per_batch = max(1, lights)
    if loop_limited:
        loops = grid_loops(medium)
        per_batch = min(per_batch, LLVMPIPE_LOOP_LIMIT // (steps * loops + 64 + loops - 1))
    return per_batch
