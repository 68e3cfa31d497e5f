"""The headless ray caster: moderngl over the shaders in shaders/.

A `Renderer` is built once per scene and resolution. Construction does the
work that does not depend on emission or fog values: it uploads geometry,
rasterises primary visibility (world position, normal, material per pixel)
and renders one shadow map per light. A render then only uploads the light
table and the medium's three numbers and runs the ray march
(shaders/march.glsl) over a list of pixels, the whole frame or a few.
"""

from __future__ import annotations

import dataclasses
import math

import moderngl
import numpy as np

from . import camera as cam
from . import gl
from .errors import RenderError
from .scene import DEFAULT_MATERIAL, Light, Medium, Scene

_GROUP = 64                 # local_size_x of march.glsl
_MAX_GROUPS = 65535         # GL's guaranteed work-group count per dispatch
# llvmpipe ends a shader invocation's loops, all of them together, after 65535 iterations (gallivm's
# loop limiter) and carries on with wrong sums; the march loops about lights x (steps + 64) times.
LLVMPIPE_LOOP_LIMIT = 65535
TABLE_SIZE = 48             # sigma_t values a tabulating decompose.glsl sums at (fixed there)
_LIGHT_FLOATS = 36          # std430 size of `Light` in common.glsl
_KINDS = {"sphere": 0, "distant": 1}


@dataclasses.dataclass(frozen=True)
class Parts:
    """What a pixel's radiance is made of, per shaders/decompose.glsl (P pixels, L lights, N nodes):

    L = sum_l I_l [rho sigma_t A_l(sigma_t) + surface[l] exp(-sigma_t surface_path[l])]
        + rho L_m (1 - exp(-sigma_t path_in_fog)),   A_l(sigma_t) = sum_k nodes[l, k] exp(-sigma_t node_path[l, k])

    with either the nodes themselves or A_l and its derivative on a grid of sigma_t (`sigma`, `table`, `slope`).
    """

    path_in_fog: np.ndarray              # (P,) the view ray's length inside the fog box
    surface: np.ndarray                  # (P, L, 3) surface response per unit intensity, before fog
    surface_path: np.ndarray             # (P, L) fog length of view plus light path to the surface
    nodes: np.ndarray | None = None      # (P, L, N, 3) in-scatter quadrature weights per unit intensity
    node_path: np.ndarray | None = None  # (P, L, N) fog length of light path plus view path per node
    sigma: np.ndarray | None = None      # (J,) the sigma_t grid of `table`
    table: np.ndarray | None = None      # (P, L, J, 3) A_l at each grid value
    slope: np.ndarray | None = None      # (P, L, J, 3) dA_l / dsigma_t there

    def lights(self, keep: np.ndarray) -> "Parts":
        """The parts of the lights `keep` (indices) only."""
        pick = lambda a: None if a is None else a[:, keep]
        return Parts(self.path_in_fog, self.surface[:, keep], self.surface_path[:, keep], pick(self.nodes),
                     pick(self.node_path), self.sigma, pick(self.table), pick(self.slope))


@dataclasses.dataclass(frozen=True)
class RenderOptions:
    """steps: ray-march samples per light per ray (the thesis used 400 per ray).
    shadows: shadow maps for god rays and cast shadows; off, every light sees every point.
    shadow_size: texels per shadow-map face side."""

    steps: int = 400
    shadows: bool = True
    shadow_size: int = 1024

    def __post_init__(self):
        if self.steps < 1:
            raise ValueError("steps must be at least 1")
        if self.shadow_size < 16:
            raise ValueError("shadow_size must be at least 16")


def _scene_bounds(scene: Scene) -> tuple[np.ndarray, float]:
    """Centre and radius of a sphere around the geometry, the fog box and the lights."""
    points = [m.positions.reshape(-1, 3) for m in scene.meshes]
    if scene.medium is not None:
        lo, hi = scene.medium.box_min, scene.medium.box_max
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        points.append(corners @ scene.medium.world_from_box[:3, :3].T + scene.medium.world_from_box[:3, 3])
    points += [l.position[None, :] for l in scene.lights if l.kind == "sphere"]
    points.append(scene.camera.world_from_camera[None, :3, 3])
    allp = np.concatenate(points)
    lo, hi = allp.min(axis=0), allp.max(axis=0)
    centre = (lo + hi) / 2
    return centre, max(float(np.linalg.norm(hi - lo)) / 2, 1e-3)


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
        self.ctx = ctx or gl.default_context()
        self._loop_limited = "llvmpipe" in self.ctx.info["GL_RENDERER"]
        self._resources: list = []
        self._centre, self._radius = _scene_bounds(scene)
        self._near_field = 1e-4 * self._radius
        self._build_geometry()
        self._render_gbuffer()
        self._frames = {i: self._distant_frame(l) for i, l in enumerate(scene.lights) if l.kind == "distant"}
        self._shadowed = options.shadows and self._vbo is not None
        # One atlas holds every light's maps: 6 faces across, a row per light, within GL's limit.
        limit = self.ctx.info["GL_MAX_TEXTURE_SIZE"]
        self._shadow_size = min(options.shadow_size, limit // max(6, len(scene.lights)))
        self._slots = list(range(len(scene.lights))) if self._shadowed else [-1] * len(scene.lights)
        self._lights_buffer = self._keep(self.ctx.buffer(self._light_table(scene.lights).tobytes()))
        self._render_shadows()
        self._march = self._keep(gl.compute(self.ctx, "march.glsl"))
        self._decompose: dict = {}     # tabulating or not -> program
        self._pixel_buffer = None
        self._pixels = np.zeros((0, 2), dtype=np.int32)
        self._frame = None
        self._out_buffer = None

    @property
    def shadowed(self) -> bool:
        """Whether shadow maps were made (shadows asked for, and geometry to cast them)."""
        return self._shadowed

    # -- set-up, once per scene -------------------------------------------------------------------

    def _keep(self, resource):
        self._resources.append(resource)
        return resource

    def _build_geometry(self):
        scene = self.scene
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
        table = np.array([[*m.kd, 0.0, *m.ks, m.shininess] for m in self.materials], dtype=np.float32)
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
        prog["clip_from_world"].write(cam.clip_from_world(self.scene.camera, w, h).T.astype("f4").tobytes())
        vao = self._keep(ctx.vertex_array(prog, [(self._vbo, "3f 3f 1f", "in_position", "in_normal", "in_material")]))
        ctx.enable(moderngl.DEPTH_TEST)
        ctx.disable(moderngl.CULL_FACE)
        vao.render(moderngl.TRIANGLES)
        ctx.disable(moderngl.DEPTH_TEST)

    def _render_shadows(self):
        """One atlas row per light: 6 cube faces of distance for a sphere light, one face of depth
        along the axis for a distant light. Without occluders the atlas is a dummy texel."""
        n, lights = self._shadow_size, self.scene.lights
        size = (6 * n, n * len(lights)) if self._shadowed else (1, 1)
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
        for i, light in enumerate(lights):
            prog["light_index"] = i
            if light.kind == "sphere":
                _set(prog, "near", self._near_field)
                _set(prog, "far", reach + float(np.linalg.norm(light.position - self._centre)))
                for face in range(6):
                    prog["face"] = face
                    fbo.viewport = (face * n, i * n, n, n)
                    vao.render(moderngl.TRIANGLES)
            else:
                _set(prog, "near", 0.0)
                _set(prog, "far", 2.0 * reach)
                fbo.viewport = (0, i * n, n, n)
                vao.render(moderngl.TRIANGLES)
        self.ctx.disable(moderngl.DEPTH_TEST)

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
            table[i, 16:20] = (*light.focus_tint, 0.0)
            table[i, 20:36] = frame.T.reshape(-1)  # GLSL mat4 is column-major

    def render(self, lights: tuple[Light, ...] | None = None, medium: Medium | None | bool = True,
               steps: int | None = None) -> np.ndarray:
        """Linear RGB radiance, (height, width, 3) float32, row 0 at the top of the image (arguments
        as for render_pixels)."""
        if self._frame is None:  # the whole frame's pixel list, made once
            ys, xs = np.mgrid[0:self.height, 0:self.width]
            self._frame = np.stack([xs.ravel(), ys.ravel()], axis=1).astype(np.int32)
        return self.render_pixels(self._frame, lights, medium, steps).reshape(self.height, self.width, 3)

    def render_pixels(self, pixels: np.ndarray, lights: tuple[Light, ...] | None = None,
                      medium: Medium | None | bool = True, steps: int | None = None) -> np.ndarray:
        """Radiance (N, 3) at integer pixels (N, 2) given as (x, y).

        `lights` replaces the scene's lights (same prims, same order: only emission and shaping
        values may differ). `medium` replaces the scene's medium; True keeps it, None removes it.
        `steps` overrides the options' step count.
        """
        out = self._dispatch(self._march, pixels, 4, lights, medium, steps)
        radiance = out.reshape(-1, 4)[:, :3].copy()
        if not np.isfinite(radiance).all():
            raise RenderError(f"{self.scene.source}: the render produced non-finite values")
        return radiance

    def decompose(self, pixels: np.ndarray, medium: Medium | None | bool = True, steps: int | None = None,
                  sigma: np.ndarray | None = None) -> "Parts":
        """The parameter-independent parts of the march at `pixels` (shaders/decompose.glsl): every
        node, or with `sigma` (a grid of sigma_t values) the in-scatter sums tabulated on it."""
        n_lights, steps = len(self.scene.lights), steps or self.options.steps
        tabulate = sigma is not None
        if tabulate not in self._decompose:
            defines = {"TABULATE": 1} if tabulate else {}
            self._decompose[tabulate] = self._keep(gl.compute(self.ctx, "decompose.glsl", defines))
        program = self._decompose[tabulate]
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
                      surface_path=raw[:, 1:1 + n_lights, 3].astype(np.float64))
        if not tabulate:
            return Parts(**common, nodes=body[..., :3], node_path=body[..., 3])
        return Parts(**common, sigma=np.asarray(sigma, dtype=np.float64), table=body[:, :, :TABLE_SIZE, :3],
                     slope=-body[:, :, TABLE_SIZE:, :3])

    def _dispatch(self, program, pixels, floats_per_pixel, lights, medium, steps=None) -> np.ndarray:
        lights = self.scene.lights if lights is None else tuple(lights)
        if len(lights) != len(self.scene.lights):
            raise ValueError("lights must match the scene's lights one to one")
        medium = self.scene.medium if medium is True else medium
        steps = steps or self.options.steps
        if self._loop_limited and len(lights) * (steps + 64) > LLVMPIPE_LOOP_LIMIT:
            raise RenderError(f"{self.scene.source}: {len(lights)} lights x {steps} steps exceed llvmpipe's "
                              f"{LLVMPIPE_LOOP_LIMIT} loop iterations per ray; use fewer steps")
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
        self._pixel_buffer.bind_to_storage_buffer(0)
        self._lights_buffer.bind_to_storage_buffer(1)
        self._materials_buffer.bind_to_storage_buffer(2)
        self._out_buffer.bind_to_storage_buffer(3)
        self._gbuffer[0].use(0)
        self._gbuffer[1].use(1)
        self._atlas.use(2)
        program.run(groups)
        size = count * floats_per_pixel * 4
        return np.frombuffer(self._out_buffer.read(size=size), dtype=np.float32).reshape(count, floats_per_pixel)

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
        scene = self.scene
        c = scene.camera
        _set(prog, "gbuffer_position", 0)
        _set(prog, "gbuffer_normal", 1)
        _set(prog, "shadow_atlas", 2)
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
        if medium is not None:
            _set(prog, "box_from_world", medium.box_from_world.T.astype("f4").tobytes())
            _set(prog, "box_min", tuple(medium.box_min))
            _set(prog, "box_max", tuple(medium.box_max))
        _set(prog, "sigma_t", medium.extinction if medium else 0.0)
        _set(prog, "rho", medium.albedo if medium else 0.0)
        _set(prog, "L_m", medium.ambient if medium else 0.0)

    def release(self):
        for resource in reversed(self._resources):
            resource.release()
        self._resources.clear()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.release()


def _set(prog, name, value):
    """Set a uniform the compiler kept; GLSL drops the ones a program never reads."""
    if name not in prog:
        return
    if isinstance(value, bytes):
        prog[name].write(value)
    else:
        prog[name].value = value
