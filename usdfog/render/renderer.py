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

The fog a call renders: the scene's by default; `medium=` another Medium of the same scene (new
values, the same box and grid), or `fog=False` clear air. The parts: quadrature.py (the
quadratures and their costs), lighttable.py (the std430 light table), shadows.py (the atlas and
what it holds), resources.py (GL objects, programs and the one dispatcher), records.py.
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Callable

import moderngl
import numpy as np

from .. import camera as cam
from .. import gl
from .. import reach
from ..emitters import Emitters
from ..errors import RenderError
from ..scene import DEFAULT_MATERIAL, Light, Medium, Scene
from . import shadows
from .lighttable import distant_frame, light_table
from .quadrature import (BLOCK, BLOCK2, BLOCK2_SHIFT, BLOCK_SHIFT, DEFAULT_TOLERANCE, KINDS, LLVMPIPE_LOOP_LIMIT,
                         COARSE_EDGES, LightPath, Quadrature, choose, density, density_defines, display_steps,
                         frame_batches, march_batch, map_scan, max_edges)
from .records import FrameParts, FrameStats, Parts, Refinement, RenderOptions
from .resources import GROUP, MOST_PIXELS, Batch, Dispatcher, Releasing, Resources, set_uniform

TABLE_SIZE = 48             # sigma_t values a tabulating decompose.glsl sums at (fixed there)
TILE_PIXELS = 1 << 16       # pixels per dispatch of a frame render (bounded GPU buffers)
PREVIEW_STRIDE = 4          # a progressive render's first frame: a ray per 4 x 4 pixels (`Renderer.progressive`)
# ... each by march.glsl at this many steps per light: a small program that compiles in a fraction of
# frame.glsl's time (whose compile was most of the first image: 1.7-2.5 CPU s on the street); on the
# street its rays are within 2.8 display steps of the final frame's, 0.024 on average (the block
# fill's own error, 1.2 on average, is the preview's: benchmarks/results/render_speed.md)
PREVIEW_STEPS = 24


class _EmitterLights(tuple):
    """A light table already in emitters (Renderer._emitted), passed between the methods."""


def _tiles(width: int, height: int, tile_pixels: int) -> list[tuple[int, int, int, int]]:
    """A frame's tiles (y0, y1, x0, x1) in order: bands of whole rows of at most `tile_pixels`
    pixels, or pieces of one row where a row alone is more."""
    if width > tile_pixels:
        return [(y, y + 1, x0, min(width, x0 + tile_pixels)) for y in range(height) for x0 in range(0, width, tile_pixels)]
    rows = max(1, min(height, tile_pixels // width))
    return [(y0, min(height, y0 + rows), 0, width) for y0 in range(0, height, rows)]


def _tile_pixels(y0: int, y1: int, x0: int, x1: int) -> np.ndarray:
    ys, xs = np.mgrid[y0:y1, x0:x1]
    return np.stack([xs.ravel(), ys.ravel()], axis=1).astype(np.int32)


class Renderer(Releasing):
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
        self._resources = Resources(self.ctx)
        self._centre, self._radius = reach.scene_bounds(self._gpu)
        self._near_field = reach.NEAR_FIELD * self._radius
        self._build_geometry()
        self._render_gbuffer()
        self._gbuffer_data = None       # the G-buffer read back, once (`surfaces`)
        self._frames = {i: distant_frame(l, self._centre, self._radius)
                        for i, l in enumerate(self._gpu.lights) if l.kind == "distant"}
        # One atlas holds every light's maps (shadows.py).
        self._atlas = shadows.ShadowAtlas(self._resources, self._gpu.lights, options.shadow_size,
                                          options.shadows and self._vbo is not None)
        self._fog_shadowed = [False] * len(self._gpu.lights)
        self._lights_buffer = self._resources.keep(self.ctx.buffer(self._table(self._gpu.lights).tobytes()))
        self._atlas.render(self._resources, self._vbo, self._lights_buffer, self._gpu.lights, self._centre,
                           self._radius, self._near_field)
        self._fog_shadowed_measured = False
        self._grid_texture = self._upload_grid(scene.medium)
        self._dispatcher = Dispatcher(self._resources, width, height, self._lights_buffer, self._bind)
        self._core: dict[int, bool] = {}   # light index -> whether pixel rays pass through its sphere
        self._culls: dict = {}             # the last culling's key -> culled lights
        self.last_frame: FrameStats | None = None
        self._indirect = None          # usdfog/indirect's model of this scene, made on first need
        self._indirect_fields = None   # (key, SSBO) of the last values' fields
        self._core_tables = None       # the cores' tables (SSBO) of the last render

    @property
    def shadowed(self) -> bool:
        """Whether shadow maps were made (shadows asked for, and geometry to cast them)."""
        return self._atlas.shadowed

    @property
    def shadow_size(self) -> int:
        """Texels per side of each light's shadow-map faces: options.shadow_size, or fewer where
        many lights share the atlas (GL's texture side and shadows.ATLAS_TEXELS)."""
        return self._atlas.size

    def shadow_maps(self, index: int) -> np.ndarray | None:
        """Emitter `index`'s shadow maps as made (`self.emitters`: a sphere or distant light is its
        own emitter): (faces, shadow_size, shadow_size) float32, rows from the bottom of the atlas
        as GL has them, the occluder's distance per texel (6 cube faces for a sphere light, in
        common.glsl's FACE_* order; 1 depth map for a distant one), float32's max where nothing is
        in front. None without shadow maps."""
        if not self.shadowed:
            return None
        return shadows.face_maps(self._atlas.read(), self._atlas.size, self._atlas.cells[index],
                                 self._gpu.lights[index].kind)

    # -- set-up, once per scene -------------------------------------------------------------------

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
        self._materials_buffer = self._resources.keep(self.ctx.buffer(table.tobytes()))
        self._vertex_count = sum(len(a) for a in attrs)
        self._vbo = None
        if self._vertex_count:
            data = np.concatenate(attrs).astype(np.float32)
            self._vbo = self._resources.keep(self.ctx.buffer(data.tobytes()))

    def _render_gbuffer(self):
        ctx, w, h, keep = self.ctx, self.width, self.height, self._resources.keep
        self._gbuffer = [keep(ctx.texture((w, h), 4, dtype="f4")) for _ in range(2)]
        for tex in self._gbuffer:
            tex.filter = (moderngl.NEAREST, moderngl.NEAREST)
        depth = keep(ctx.depth_renderbuffer((w, h)))
        fbo = keep(ctx.framebuffer(color_attachments=self._gbuffer, depth_attachment=depth))
        fbo.use()
        fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
        if not self._vbo:
            return
        prog = keep(gl.program(ctx, "gbuffer.glsl"))
        prog["clip_from_world"].write(cam.clip_from_world(self._gpu.camera, w, h).T.astype("f4").tobytes())
        vao = keep(ctx.vertex_array(prog, [(self._vbo, "3f 3f 1f", "in_position", "in_normal", "in_material")]))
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
        texture = self._resources.keep(self.ctx.texture3d(
            values.shape, 1, np.ascontiguousarray(values.transpose(2, 1, 0)).tobytes(), dtype="f4"))
        texture.filter = (moderngl.NEAREST, moderngl.NEAREST)
        return texture

    def _measure_fog_shadows(self):
        """Which lights' shadows reach the fog (shadows.reaching_fog) and scan.glsl's bounds over the
        atlas (shadows.bounds_pyramid): measured once, on the first frame render."""
        medium = self._gpu.medium
        if not self.shadowed or medium is None:
            self._fog_shadowed = [False] * len(self._gpu.lights)
            self._bounds, self._bound_levels, self._bounds_width = self._resources.keep(self.ctx.buffer(reserve=8)), 1, 8
        else:
            atlas, n = self._atlas.read(), self._atlas.size
            self._fog_shadowed = shadows.reaching_fog(atlas, n, self._atlas.cells, self._gpu.lights, medium,
                                                      self._frames, self._radius)
            bounds, self._bound_levels, self._bounds_width = shadows.bounds_pyramid(atlas, n)
            self._bounds = self._resources.keep(self.ctx.buffer(bounds.tobytes()))
        self._fog_shadowed_measured = True

    # -- per trial -------------------------------------------------------------------------------

    def _table(self, lights) -> np.ndarray:
        return light_table(lights, self._atlas.slots, self._frames)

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

    def _fog(self, medium: Medium | None, fog: bool) -> Medium | None:
        """The medium a call renders (reach.fog_medium): `medium`, else the scene's; none with fog=False."""
        return reach.fog_medium(self._gpu, medium, fog)

    def render(self, lights: tuple[Light, ...] | None = None, medium: Medium | None = None,
               steps: int | None = None, *, fog: bool = True) -> np.ndarray:
        """Linear RGB radiance, (height, width, 3) float32, row 0 at the top of the image (arguments
        as for render_pixels). With the options' `tolerance` and no `steps`, the frame is rendered
        by `render_frame` at the quadrature `choose_quadrature` finds for it."""
        lights, medium = self._emitted(lights), self._fog(medium, fog)
        if steps is None and self.options.tolerance is not None:
            quadrature, change = self._choose(self.options.tolerance, lights, medium)
            return self._render_frame(quadrature, lights, medium, change=change, cull=self.options.tolerance).beauty
        return self._march_frame(lights, medium, steps)

    def progressive(self, tolerance: float = DEFAULT_TOLERANCE, stride: int = PREVIEW_STRIDE):
        """The frame at `tolerance` (display steps), coarse first: yields a `Refinement` per frame,
        (1) a ray at the centre of every `stride` x `stride` block of pixels, by the fixed-step march
        at PREVIEW_STEPS (march.glsl: it compiles in a fraction of frame.glsl's time, which the
        frame's quadrature then spends), each block filled with its ray's value, then (2) the frame
        `render()` gives, bit-identical: the quadrature chosen for `tolerance` and render_frame. A
        caller that stops iterating (an edit came) skips what is left.
        """
        started = time.perf_counter()
        lights, medium = self._emitted(None), self._gpu.medium
        if stride > 1:
            centres = lambda n: np.minimum(np.arange(-(-n // stride)) * stride + stride // 2, n - 1)
            ys, xs = np.meshgrid(centres(self.height), centres(self.width), indexing="ij")   # a block's, or the edge's
            pixels = np.stack([xs.ravel(), ys.ravel()], axis=1).astype(np.int32)
            values = np.empty((len(pixels), 3), np.float32)
            for k in range(0, len(pixels), TILE_PIXELS):
                values[k:k + TILE_PIXELS] = self._march_pixels(pixels[k:k + TILE_PIXELS], lights, medium, PREVIEW_STEPS)
            blocks = values.reshape(xs.shape + (3,))
            image = np.repeat(np.repeat(blocks, stride, axis=0), stride, axis=1)[:self.height, :self.width]
            yield Refinement("coarse", np.ascontiguousarray(image), time.perf_counter() - started, None)
        quadrature, change = self._choose(tolerance, lights, medium)
        image = self._render_frame(quadrature, lights, medium, change=change, cull=tolerance).beauty
        yield Refinement("full", image, time.perf_counter() - started,
                         dataclasses.replace(self.last_frame, tolerance=tolerance))

    def march_frame(self, lights: tuple[Light, ...] | None = None, medium: Medium | None = None,
                    steps: int | None = None, tile_pixels: int = TILE_PIXELS, *, fog: bool = True) -> np.ndarray:
        """The whole frame by the fixed-step march (arguments as for render_pixels), in the tiles that
        render_frame renders in (`_tiles`): GPU buffers of `tile_pixels` pixels at most, any frame
        size. A pixel's value does not depend on the tiles (one invocation each, the light batches
        summed per pixel), so the frame is bit-identical to one dispatch of all its pixels."""
        return self._march_frame(self._emitted(lights), self._fog(medium, fog), steps, tile_pixels)

    def _march_frame(self, lights, medium, steps, tile_pixels=TILE_PIXELS) -> np.ndarray:
        image = np.zeros((self.height, self.width, 3), dtype=np.float32)
        for y0, y1, x0, x1 in _tiles(self.width, self.height, tile_pixels):
            values = self._march_pixels(_tile_pixels(y0, y1, x0, x1), lights, medium, steps)
            image[y0:y1, x0:x1] = values.reshape(y1 - y0, x1 - x0, 3)
        return image

    def render_pixels(self, pixels: np.ndarray, lights: tuple[Light, ...] | None = None,
                      medium: Medium | None = None, steps: int | None = None, *, fog: bool = True) -> np.ndarray:
        """Radiance (N, 3) at integer pixels (N, 2) given as (x, y).

        `lights` replaces the scene's lights (same prims, same order: only emission and shaping
        values may differ). `medium` replaces the scene's medium (same box and grid, new values);
        `fog=False` renders without one. `steps` overrides the options' step count.
        """
        return self._march_pixels(pixels, self._emitted(lights), self._fog(medium, fog), steps)

    def _march_pixels(self, pixels, lights, medium, steps) -> np.ndarray:
        program = self._resources.compute("march.glsl", density_defines(density(medium)))
        out = self._march_dispatch(program, pixels, 4, lights, medium, steps, accumulate=True)
        radiance = out.reshape(-1, 4)[:, :3].copy()
        indirect = self._indirect_radiance(pixels, lights, medium)
        if indirect is not None:
            radiance += indirect.sum(axis=0)
        if not np.isfinite(radiance).all():
            raise RenderError(f"{self._gpu.source}: the render produced non-finite values")
        return radiance

    # -- frames to a tolerance (frame.glsl) ----------------------------------------------------------

    def probe_pixels(self, count: int = 2048) -> np.ndarray:
        """A regular grid of about `count` pixels over the frame, for choosing the quadrature."""
        stride = max(1, int(math.sqrt(self.width * self.height / count)))
        ys, xs = np.mgrid[stride // 2:self.height:stride, stride // 2:self.width:stride]
        return np.stack([xs.ravel(), ys.ravel()], axis=1).astype(np.int32)

    def choose_quadrature(self, tolerance: float = DEFAULT_TOLERANCE, lights: tuple[Light, ...] | None = None,
                          medium: Medium | None = None, *, fog: bool = True) -> tuple[Quadrature, float]:
        """The quadrature for a frame, and the change its last doubling made (quadrature.choose):
        the scan resolves the shadow maps (`map_scan`), and from Quadrature()'s panels they are
        doubled until a doubling changes the probe pixels' display values (quadrature.display_steps)
        by at most `tolerance` anywhere. The fits choose their step count the same way (README,
        "Model no more than the scene needs"). The lights that a render at `tolerance` leaves out
        (`cull`) are left out here too."""
        return self._choose(tolerance, self._emitted(lights), self._fog(medium, fog))

    def _choose(self, tolerance, lights, medium) -> tuple[Quadrature, float]:
        pixels = self.probe_pixels()
        shown = lambda q: display_steps(self._frame_dispatch(pixels, q, lights, medium, aovs=False, cull=tolerance)[0])
        return choose(dataclasses.replace(Quadrature(), scan=self.map_scan()), shown, tolerance)

    def map_scan(self) -> int:
        """The visibility scan's cells for this renderer's maps (quadrature.map_scan)."""
        return map_scan(self.shadow_size)

    def render_frame_pixels(self, pixels: np.ndarray, quadrature: Quadrature, lights=None,
                            medium: Medium | None = None, cull: float | None = None, *, fog: bool = True) -> np.ndarray:
        """Radiance (N, 3) at pixels (N, 2) by frame.glsl's quadrature: what render_frame gives there."""
        return self._frame_dispatch(pixels, quadrature, self._emitted(lights), self._fog(medium, fog),
                                    aovs=False, cull=cull)[0]

    def render_frame(self, quadrature: Quadrature = Quadrature(), lights: tuple[Light, ...] | None = None,
                     medium: Medium | None = None, aovs: bool = False,
                     progress: Callable[[int, int], None] | None = None, tile_pixels: int = TILE_PIXELS,
                     change: float | None = None, cull: float | None = None, *, fog: bool = True) -> FrameParts:
        """The whole frame by frame.glsl's quadrature, in tiles of at most `tile_pixels` pixels (rows
        of the image, in order) and batches of lights; a pixel's value does not depend on either.
        With `cull` (display steps), the lights that cannot change any pixel's display value by
        more than half of it together are left out (usdfog/reach.py; their AOVs are zero).
        `progress(done, total)` is called after each tile. With `aovs` the parts are kept (fog and
        surface per light: L x H x W x 3 floats each); without, only `beauty` is filled. The render's
        choices and time are left in `last_frame`."""
        return self._render_frame(quadrature, self._emitted(lights), self._fog(medium, fog), aovs, progress,
                                  tile_pixels, change, cull)

    def _render_frame(self, quadrature, lights, medium, aovs=False, progress=None, tile_pixels=TILE_PIXELS,
                      change=None, cull=None) -> FrameParts:
        started = time.perf_counter()
        w, h = self.width, self.height
        n = len(self.scene.lights)      # AOVs per scene light: its emitters' summed per tile
        beauty = np.zeros((h, w, 3), dtype=np.float32)
        parts = None
        if aovs:
            parts = dict(ambient=np.zeros((h, w, 3), np.float32), transmittance=np.zeros((h, w), np.float32),
                         fog=np.zeros((n, h, w, 3), np.float32), surface=np.zeros((n, h, w, 3), np.float32))
            if self._indirect_radiance(np.zeros((0, 2), np.int32), lights, medium) is not None:
                parts.update(fog_indirect=np.zeros((h, w, 3), np.float32), surface_indirect=np.zeros((h, w, 3), np.float32))
        tiles = _tiles(w, h, tile_pixels)
        batches = 0
        overflows = np.zeros(len(lights), np.int64)
        for done, (y0, y1, x0, x1) in enumerate(tiles, start=1):
            radiance, tile_parts, batches, dropped = self._frame_dispatch(_tile_pixels(y0, y1, x0, x1), quadrature,
                                                                          lights, medium, aovs, cull)
            overflows += dropped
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
        methods = tuple("culled" if i in culled else path.name() for i, path in enumerate(self._light_paths(lights, medium)))
        self.last_frame = FrameStats(quadrature, change, self.options.tolerance, len(tiles), batches,
                                     time.perf_counter() - started,
                                     tuple(i for i, s in enumerate(self._fog_shadowed) if not s), methods,
                                     tuple(sorted(culled)), self._overflows(overflows))
        if aovs:
            return FrameParts(beauty=beauty, **parts)
        empty = np.zeros((0,), np.float32)
        return FrameParts(beauty, empty, empty, empty, empty)

    def _overflows(self, per_emitter: np.ndarray) -> tuple[tuple[str, int], ...]:
        """FrameStats.overflows: per scene light with any, its prim path and the rays (pixel x
        emitter) whose scan dropped edges."""
        per_light = np.bincount(self.emitters.owner, per_emitter, len(self.scene.lights)).astype(np.int64)
        return tuple((self.scene.lights[l].path, int(c)) for l, c in enumerate(per_light) if c)

    def light_paths(self, lights: tuple[Light, ...] | None = None, medium: Medium | None = None, *,
                    fog: bool = True) -> list[LightPath]:
        """Per light, how frame.glsl integrates its in-scatter (`LightPath`)."""
        return self._light_paths(self._emitted(lights), self._fog(medium, fog))

    def _light_paths(self, lights, medium) -> list[LightPath]:
        if not self._fog_shadowed_measured:
            self._measure_fog_shadows()
        paths = []
        for i, light in enumerate(lights):
            sphere = light.kind == "sphere"
            paths.append(LightPath(kind=KINDS[light.kind],
                                   scan=medium is not None and self.shadowed and self._fog_shadowed[i],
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

    def _culled(self, cull: float | None, lights, medium: Medium | None) -> dict:
        """The lights a render at `cull` display steps leaves out (reach.culled), for these emitters
        and this medium (None: none)."""
        if cull is None:
            return {}
        lights = self._emitted(lights)
        key = (cull, tuple((tuple(l.radiant_intensity), l.shaping, tuple(l.focus_tint)) for l in lights),
               None if medium is None else (medium.extinction, medium.albedo))
        if key not in self._culls:
            self._culls = {key: reach.culled(self._gpu, cull, lights, medium, fog=medium is not None)}
        return self._culls[key]

    def _frame_batches(self, quadrature: Quadrature, aovs: bool, paths: list[LightPath],
                       culled=()) -> list[tuple[LightPath, list[int]]]:
        """frame.glsl's batches of these lights (quadrature.frame_batches)."""
        return frame_batches(paths, quadrature, self.shadow_size, self._gpu.medium, aovs, culled,
                             self._loop_limited, self._gpu.source)

    def _light_cost(self, path: LightPath, quadrature: Quadrature) -> int:
        """frame.glsl's loop iterations per light of this path at most (llvmpipe's limit counts them)."""
        return path.cost(quadrature, self.shadow_size, self._gpu.medium)

    def _frame_program(self, quadrature: Quadrature, aovs: bool, path: LightPath, kind: str = "uniform"):
        defines = {"ORDER": quadrature.order, **path.defines(), "MAX_EDGES": max_edges(kind), "COARSE_EDGES": COARSE_EDGES,
                   "BOUND_LEVELS": self._bound_levels, "BLOCK_SHIFT": BLOCK_SHIFT, "BLOCK2_SHIFT": BLOCK2_SHIFT,
                   **({"AOVS": 1} if aovs else {}), **density_defines(kind)}
        return self._resources.compute("frame.glsl", defines)

    def _frame_dispatch(self, pixels, quadrature: Quadrature, lights, medium: Medium | None, aovs: bool,
                        cull: float | None = None):
        """(radiance (N, 3), parts or None, batch count, the rays per emitter whose scan dropped
        edges (scan.glsl `Overflows`)) at pixels by frame.glsl, batch after batch.
        The light table is uploaded in batch order, so that each batch is a range of it."""
        pixels = self._dispatcher.checked(pixels)
        count = len(pixels)
        paths = self._light_paths(lights, medium)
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
            return radiance, parts, len(batches), np.zeros(n, np.int64)
        common = self._uniforms(medium, n)
        runs, begin = [], 0
        for path, members in batches:
            frame = path.quadrature(quadrature)
            uniforms = {**common, "steps": 1, "panels": quadrature.panels, "scan": frame.scan,
                        "halvings": frame.halvings, "bounds_width": self._bounds_width,
                        "walk": path.walk(quadrature, self.shadow_size)}
            records = 1 + 2 * len(members) if aovs else 1
            runs.append((Batch(self._frame_program(quadrature, aovs, path, density(medium)), begin,
                               begin + len(members), 4 * records, uniforms), members))
            begin += len(members)
        order = [i for _, members in batches for i in members]
        scans = any(path.scan for path, _ in batches)

        def bind():
            self._bounds.bind_to_storage_buffer(4)
            if scans:     # only scan.glsl has them (SCAN 1)
                self._dispatcher.bind_scratch(count, (max_edges(density(medium)) * 4, BLOCK * BLOCK2 * 8))
                self._dispatcher.bind_overflows(len(order))

        dispatches = self._dispatcher.run(pixels, [b for b, _ in runs], self._table(lights)[order or [0]], bind)
        for (batch, members), (_, read) in zip(runs, dispatches):
            out = read().reshape(count, -1, 4)
            if not aovs:
                radiance += out[:, 0, :3]      # batch after batch
            else:
                if batch.begin == 0:
                    parts["ambient"][:] = out[:, 0, :3]
                    parts["transmittance"][:] = out[:, 0, 3]
                    radiance += out[:, 0, :3]
                for j, light in enumerate(members):
                    parts["fog"][light] = out[:, 1 + 2 * j, :3]
                    parts["surface"][light] = out[:, 2 + 2 * j, :3]
                    radiance += out[:, 2 + 2 * j, :3] + out[:, 1 + 2 * j, :3]   # L += surface + fog, as the shader
        overflows = np.zeros(n, np.int64)      # per emitter: rays whose scan dropped edges (scan.glsl)
        if scans:
            overflows[order] = self._dispatcher.read_overflows(len(order))
        indirect = self._indirect_radiance(pixels, lights, medium)
        if indirect is not None:
            radiance += indirect.sum(axis=0)
            if aovs:
                parts["fog_indirect"], parts["surface_indirect"] = indirect
        if not np.isfinite(radiance).all():
            raise RenderError(f"{self._gpu.source}: the render produced non-finite values")
        return radiance, parts, len(batches), overflows

    def decompose(self, pixels: np.ndarray, medium: Medium | None = None, steps: int | None = None,
                  sigma: np.ndarray | None = None, *, fog: bool = True) -> "Parts":
        """The parameter-independent parts of the march at `pixels` (shaders/decompose.glsl): every
        node, or with `sigma` (a grid of sigma_t values) the in-scatter sums tabulated on it."""
        medium = self._fog(medium, fog)
        n_lights, steps = len(self._gpu.lights), steps or self.options.steps
        tabulate = sigma is not None
        program = self._resources.compute("decompose.glsl", {**({"TABULATE": 1} if tabulate else {}),
                                                             **density_defines(density(medium))})
        if tabulate:
            if len(sigma) != TABLE_SIZE:
                raise ValueError(f"the sigma_t grid has {TABLE_SIZE} values (shaders/decompose.glsl)")
            program["sigma_grid"].write(np.asarray(sigma, dtype="f4").tobytes())
        per_light = 2 * TABLE_SIZE if tabulate else steps
        stride = 1 + n_lights + n_lights * per_light
        raw = self._march_dispatch(program, pixels, 4 * stride, self._emitted(None), medium, steps).reshape(-1, stride, 4)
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
        if not self.shadowed or self._gpu.lights[i].kind != "sphere":
            return 0.0
        return shadows.occluded_share(self.shadow_maps(i), distance)

    def indirect(self, sigma_t: float):
        """usdfog/indirect's model of this scene (grid, surfels, the direct light at both) for fog of
        about this extinction, made once (again only where sigma_t is far from the last one's)."""
        if self._indirect is None or not self._indirect.serves(sigma_t):
            from ..indirect.model import Indirect
            self._indirect = Indirect(self, sigma_t, self.options.indirect_cells)
            self._indirect_fields = self._release_fields()
        return self._indirect

    def _release_fields(self):
        if self._indirect_fields is not None:
            self._resources.drop(self._indirect_fields[1])
        return None

    def indirect_radiance(self, pixels: np.ndarray, lights=None, medium: Medium | None = None, *,
                          fog: bool = True) -> np.ndarray | None:
        """The indirect light at integer pixels (N, 2): (2, N, 3), the fog's in-scatter of it and its
        reflection by the surface seen, float32; None unless the medium traces multiple scattering."""
        return self._indirect_radiance(pixels, self._emitted(lights), self._fog(medium, fog))

    def _indirect_radiance(self, pixels, lights, medium: Medium | None) -> np.ndarray | None:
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
            self._indirect_fields = (key, self._resources.keep(self.ctx.buffer(packed.tobytes())))
        program = self._resources.compute("indirect.glsl")
        from ..indirect.grid import MOST_NODES
        from ..indirect.transport import OFFSET
        grid = indirect.grid
        scale = np.eye(4)
        scale[:3, :3] = np.diag(1.0 / grid.cell)
        scale[:3, 3] = -grid.lo / grid.cell
        grid_from_world = scale @ np.linalg.inv(grid.world_from_box)
        uniforms = {**self._uniforms(medium, len(lights)), "grid_from_world": grid_from_world.T.astype("f4").tobytes(),
                    "grid_shape": tuple(int(n) for n in grid.shape), "spacing": grid.spacing,
                    "offset": OFFSET * grid.spacing, "most_nodes": MOST_NODES,
                    **self._core_uniforms(indirect, medium, intensity)}

        def bind():
            self._indirect_fields[1].bind_to_storage_buffer(4)
            if len(indirect.core):
                self._core_tables.bind_to_storage_buffer(5)

        pixels = self._dispatcher.checked(pixels)
        out = np.zeros((2, len(pixels), 3), np.float32)
        for begin in range(0, len(pixels), MOST_PIXELS):
            part = pixels[begin:begin + MOST_PIXELS]
            for _, read in self._dispatcher.run(part, [Batch(program, 0, 0, 8, uniforms)], None, bind):
                out[:, begin:begin + len(part)] = read().reshape(len(part), 2, 4)[..., :3].transpose(1, 0, 2)
        return out

    def _core_uniforms(self, indirect, medium: Medium, intensity: np.ndarray) -> dict:
        """indirect.glsl's cores (usdfog/indirect/nearfield.py) for these values; their tables
        uploaded (bound at 5 by the dispatch)."""
        from ..indirect.nearfield import MAX_CORES, ORDERS, TABLE
        core = indirect.core
        if not len(core):
            return {"core_count": 0}
        rho, sigma_t = medium.albedo, medium.extinction
        weight = np.zeros((MAX_CORES, ORDERS, 4), np.float32)
        position = np.zeros((MAX_CORES, 4), np.float32)
        for k in range(ORDERS):
            weight[:len(core), k, :3] = rho ** (k + 2) * sigma_t / (4.0 * math.pi) * intensity[indirect.core_owner]
        position[:len(core), :3] = core.position
        tables = np.ascontiguousarray(indirect.table(sigma_t)[..., :TABLE], dtype=np.float32)
        self._resources.drop(self._core_tables)
        self._core_tables = self._resources.keep(self.ctx.buffer(tables.tobytes()))
        grid = indirect.grid
        world_from_grid = grid.world_from_box.copy()
        world_from_grid[:3, :3] = grid.world_from_box[:3, :3] * grid.cell[None, :]
        world_from_grid[:3, 3] = grid.world_from_box[:3, :3] @ grid.lo + grid.world_from_box[:3, 3]
        return {"core_count": len(core), "core_position": position.tobytes(), "core_weight": weight.tobytes(),
                "core_span": core.span, "core_reach": core.reach,
                "world_from_grid": world_from_grid.T.astype("f4").tobytes()}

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
        scene's box). Shadows as the renders have them. Points, not pixels: its buffers are its own."""
        points = np.asarray(points, np.float64).reshape(-1, 3)
        count, emitters = len(points), len(self._gpu.lights)
        out = np.zeros((count, emitters, 4), np.float32)
        if count == 0 or emitters == 0:
            return out
        program = self._resources.compute("points.glsl")
        records = np.zeros((count, 2, 4), np.float32)
        records[:, 0, :3] = points
        if normals is not None:
            records[:, 1, :3] = np.asarray(normals, np.float64).reshape(-1, 3)
            records[:, 1, 3] = 1.0
        chunk = min(MOST_PIXELS, max(GROUP, (64 << 20) // (16 * emitters)))   # <= 64 MiB out
        self._lights_buffer.write(self._table(self._gpu.lights).tobytes())
        for name, value in {**self._uniforms(self._gpu.medium, emitters), "light_begin": 0, "light_end": emitters}.items():
            set_uniform(program, name, value)
        for begin in range(0, count, chunk):
            part = records[begin:begin + chunk]
            n = len(part)
            points_buffer = self.ctx.buffer(part.tobytes())
            out_buffer = self.ctx.buffer(reserve=n * emitters * 16)
            try:
                points_buffer.bind_to_storage_buffer(0)
                self._lights_buffer.bind_to_storage_buffer(1)
                out_buffer.bind_to_storage_buffer(3)
                self._atlas.texture.use(2)
                program["point_count"] = n
                program.run(-(-n // GROUP))
                out[begin:begin + n] = np.frombuffer(out_buffer.read(), np.float32).reshape(n, emitters, 4)
            finally:
                points_buffer.release()
                out_buffer.release()
        if not np.isfinite(out).all():
            raise RenderError(f"{self._gpu.source}: the direct light at the indirect light's points is not finite")
        return out

    def _march_dispatch(self, program, pixels, floats_per_pixel, lights, medium, steps=None,
                        accumulate=False) -> np.ndarray:
        """Run march.glsl or decompose.glsl at `pixels`, in batches of lights that stay under
        llvmpipe's loop limit (quadrature.march_batch): `accumulate` sums the batches' records (the
        march's radiance), else each batch writes its own lights' records (the decomposition's)."""
        steps = steps or self.options.steps
        per_batch = march_batch(len(lights), steps, medium, self._loop_limited)
        if per_batch < 1:
            raise RenderError(f"{self._gpu.source}: {steps} steps exceed llvmpipe's {LLVMPIPE_LOOP_LIMIT} "
                              "loop iterations per ray; use fewer steps")
        pixels = self._dispatcher.checked(pixels)
        count = len(pixels)
        if count == 0:
            return np.zeros((0, floats_per_pixel), dtype=np.float32)
        uniforms = {**self._uniforms(medium, len(lights)), "steps": steps}
        batches = [Batch(program, begin, min(len(lights), begin + per_batch), floats_per_pixel, uniforms)
                   for begin in range(0, max(1, len(lights)), per_batch)]
        total = last = None
        for _, read in self._dispatcher.run(pixels, batches, self._table(lights)):
            if accumulate:
                total = read() if total is None else total + read()
            last = read
        return total if accumulate else last()

    def _bind(self):
        """The buffers and textures every pass reads besides the dispatcher's own (pixels at 0, output
        at 3), at the bindings common.glsl declares."""
        self._lights_buffer.bind_to_storage_buffer(1)
        self._materials_buffer.bind_to_storage_buffer(2)
        self._gbuffer[0].use(0)
        self._gbuffer[1].use(1)
        self._atlas.texture.use(2)
        if self._grid_texture is not None:
            self._grid_texture.use(3)

    def _uniforms(self, medium: Medium | None, light_count: int) -> dict:
        """The uniforms every pass reads: camera, image, shadows, and the medium rendered (None: none)."""
        scene = self._gpu
        c = scene.camera
        uniforms = {"gbuffer_position": 0, "gbuffer_normal": 1, "shadow_atlas": 2, "density_grid": 3,
                    "world_from_camera": c.world_from_camera.T.astype("f4").tobytes(),
                    "window": cam.window(c, self.width, self.height), "resolution": (self.width, self.height),
                    "orthographic": c.projection == "orthographic", "light_count": light_count,
                    "steps": self.options.steps, "near_field": self._near_field, "shadows": self.shadowed,
                    "shadow_size": self.shadow_size, "has_medium": medium is not None}
        if medium is not None and medium.grid is not None and not medium.grid.same(
                self.scene.medium.grid if self.scene.medium is not None else None):
            raise ValueError("a density grid's fog renders with the scene's own grid (Medium.with_values)")
        if medium is not None:
            uniforms.update(box_from_world=medium.box_from_world.T.astype("f4").tobytes(),
                            box_min=tuple(medium.box_min), box_max=tuple(medium.box_max),
                            up=tuple(float(c) for c in medium.up), height_origin=float(medium.height_origin),
                            inverse_falloff=float(medium.inverse_falloff))
        uniforms.update(sigma_t=medium.extinction if medium else 0.0, rho=medium.albedo if medium else 0.0,
                        L_m=medium.ambient_term if medium else 0.0)
        return uniforms

    def release(self):
        self._resources.release()
