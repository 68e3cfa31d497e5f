"""The plain `Scene` built as a Blender shot, for Cycles: `usdfog blender`, and renders for checks.

Optional (`pip install 'usdfog[blender]'`: bpy, Blender as a Python module; bpy 5.0 needs Python
3.11). Like usdfog/pathtrace.py for Mitsuba, this module never imports pxr: its one input is the
frozen records of usdfog/scene.py. bpy is imported only in a child process, `python -m
usdfog.blender`, that gets the Scene pickled on its stdin: Blender bundles its own USD, OpenImageIO,
OpenColorIO and MaterialX, which must not meet usd-core's and OpenImageIO's in one process, and its
C code prints on stdout. Without bpy, every function raises RenderError (`MISSING`; exit 6, as a
missing Mitsuba) before any work; an error of the child is raised again here, same class, same line.

Units: Blender's are metres (unit scale 1), so every length is scene units times metersPerUnit
(`Scene.meters_per_unit`) and every coefficient per scene unit is divided by it; emissions (nits)
and illuminance do not change.

| usdfog (scene.py) | Blender | mapping |
|---|---|---|
| Camera | camera object, the scene's camera | `sensor_fit` HORIZONTAL: `lens` = `sensor_width` / (x1 - x0) of usdfog's conformed window (camera.py) for the shot's resolution, `shift_x/y` = its centre / (x1 - x0); orthographic `ortho_scale` = (x1 - x0) m; clipping range in metres; transform `world_from_camera` (both look down -Z, +Y up). Non-square pixels raise SceneError. |
| sphere light | point light, radius 0 | power P = 4 pi I mpu^2 W (Cycles' point light of P W has intensity P / (4 pi) W/sr; measured); `energy` = the largest channel, `color` the rest |
| sphere light with ShapingAPI | spot light, radius 0 | P as a point light (Cycles' spot has the point light's intensity inside its cone); `spot_size` = 2 x cone angle; `spot_blend` the least-squares fit of Cycles' ramp (smoothstep in the cosine) to UsdLux's (smoothstep in the angle) (`spot_blend()`: the power within 0.6% for softness up to 0.5; they differ inside the ramp). `shaping:focus` has no counterpart: left out, with a note. A cone of 0 emits nothing (left out); of 180 degrees or more it is a point light; between 90 and 180 degrees SceneError (Blender's widest spot is 180 degrees across). |
| distant light | sun, angle 0 | `energy` = E (W/m^2, a surface facing the sun gets E) |
| rect, disk light | area light (RECTANGLE, DISK) | P = pi x (L A) mpu^2 W (Cycles' area light of P W and area A m^2 has radiance P / (pi A); measured); `size` = width, `size_y` = height, a disk's `size` = 2 r; transform `world_from_light` with its scale; invisible to the camera, as in usdfog. ShapingAPI on them raises SceneError (Blender's area lights have a spread, not a cone). |
| cylinder light | none | SceneError (Blender has no cylinder light) |
| dome light (uniform) | the world's Background | colour L, strength 1 (seen as the background, as in usdfog) |
| Material (Lambert plus GGX) | Diffuse BSDF (kd, roughness 0) + Glossy BSDF | Glossy: GGX, colour ks, Roughness sqrt(alpha) (Blender squares it; the UsdPreviewSurface roughness); ks = 0: the Diffuse BSDF alone |
| Mesh | mesh object per prim | usdfog's world-space triangles (gprims tessellated as usdfog renders them) in metres, per-corner normals as custom normals, named by the prim (custom property `usdfog_prim`: its path) |
| Medium | a box mesh `UsdFogBox` with a volume-only material `UsdFogMaterial` | Volume Scatter (white, density rho sigma_t / mpu, anisotropy 0) + Volume Absorption (BLACK: Cycles absorbs density x (1 - colour), so density (1 - rho) sigma_t / mpu) + Emission (white, strength rho sigma_t L_m / mpu, radiance per metre; measured) when `Settings.emission`; no surface, so the box itself is invisible. Height fog: all three times exp(-(h - h0) / H), h = up . Position / mpu (Geometry, dot product, math nodes; Cycles ray-marches it as a heterogeneous volume). A density grid's fog: a Volume object `UsdFogGrid` of the same .vdb file (transform the Volume prim's, in metres; the file's own voxel transform inside it) instead of the box, all three times the grid's attribute (Attribute node, the grid's name); fieldIndex > 0: SceneError (Blender reads the first grid of a name) |

Render settings (`Settings`; `SCATTERING` names the two that usdfog's layers need):

- `single` (today's fast fit: usdfog's model, single scattering plus L_m): volume, diffuse and
  glossy bounces 0 (the camera ray's scatter and surface hit get their direct light, nothing
  more), L_m as the volume emission rho sigma_t L_m per metre, which a view ray integrates to
  exactly usdfog's rho L_m (1 - exp(-tau)).
- `multiple` (a path tracer's layer: `usdfog:scattering` multiple, as `fit --scattering multiple` and
  `fit --polish pathtrace` write it, L_m 0): `MULTIPLE_BOUNCES`
  bounces of every kind (Mitsuba's max_depth 64 in the polish), no emission: the traced multiple
  scattering is what L_m stood for.

Both: Cycles on the CPU, no denoiser, adaptive sampling to `adaptive_threshold`, the clamps and the
light threshold 0 and no glossy filter (nothing biased), a box pixel filter (a pixel is the average
over its area; usdfog samples its centre), view transform Standard (sRGB, the
plain sRGB encoding as usdfog's Un-tone-mapped view: not Blender's default AgX), look None,
exposure 0, no dither, and PNG output. (`Settings.filter_width` below 1 samples pixel centres
instead, as usdfog does, for comparisons pixel by pixel.)
"""

from __future__ import annotations

import dataclasses
import functools
import importlib.util
import json
import math
import os
import pathlib
import pickle
import subprocess
import sys
import tempfile

import numpy as np

from . import camera as cam
from . import errors
from .errors import RenderError, SceneError
from .scene import AREA_KINDS, BOX_FACES, BOX_POINTS, Light, Material, Medium, Mesh, Scene

MISSING = ("Blender needs bpy: pip install 'usdfog[blender]' (bpy 5.0, on Python 3.11), or name a Python "
           "that has it in $USDFOG_BLENDER_PYTHON")
PYTHON_ENV = "USDFOG_BLENDER_PYTHON"
SENSOR_WIDTH = 36.0             # mm; only lens / sensor_width matters
NEAR_CLIP_FRACTION = 1e-3       # the camera's near plane, as a fraction of the stage's (Camera below)
MULTIPLE_BOUNCES = 64           # bounces of every kind for multiple scattering (the polish's max_depth)
TRANSPARENT_BOUNCES = 8         # Cycles' default; the fog box's faces cost none of them (no surface)
SINGLE, MULTIPLE = "single", "multiple"


@dataclasses.dataclass(frozen=True)
class Settings:
    """The render settings written into the shot (module docstring).

    | field | default | meaning |
    |---|---|---|
    | width, height | (required) | the render resolution, pixels |
    | volume_bounces | 0 | Cycles' volume bounces: 0 is single scattering, more traces multiple scattering |
    | surface_bounces | 0 | diffuse, glossy and transmission bounces: 0 lights surfaces directly only, as usdfog |
    | emission | True | L_m as the fog's volume emission rho sigma_t L_m per metre; False leaves it out |
    | samples | 1024 | Cycles' samples per pixel (the most, with adaptive sampling) |
    | adaptive_threshold | 0.01 | Cycles' adaptive sampling noise threshold; 0 turns it off |
    | seed | 0 | Cycles' seed |
    | filter_width | 1.0 | the pixel filter: 1, a box over the pixel's area; less, a Gaussian that wide (pixels; Cycles' least, 0.01, samples the pixel's centre, as usdfog does: for comparisons) |
    """

    width: int
    height: int
    volume_bounces: int = 0
    surface_bounces: int = 0
    emission: bool = True
    samples: int = 1024
    adaptive_threshold: float = 0.01
    seed: int = 0
    filter_width: float = 1.0

    def __post_init__(self):
        if self.width < 1 or self.height < 1:
            raise ValueError("resolution must be at least 1x1")
        if self.samples < 1:
            raise ValueError("samples must be at least 1")
        if self.volume_bounces < 0 or self.surface_bounces < 0:
            raise ValueError("bounces must be >= 0")


SCATTERING = {  # the look a layer was fitted for -> the Settings fields it needs
    SINGLE: dict(volume_bounces=0, surface_bounces=0, emission=True),
    MULTIPLE: dict(volume_bounces=MULTIPLE_BOUNCES, surface_bounces=MULTIPLE_BOUNCES, emission=False),
}


def settings(scattering: str, width: int, height: int, **fields) -> Settings:
    """Settings for `scattering` ("single" or "multiple", `SCATTERING`), other fields as given."""
    if scattering not in SCATTERING:
        raise ValueError(f"scattering {scattering!r} is not one of {', '.join(SCATTERING)}")
    return Settings(width=width, height=height, **{**SCATTERING[scattering], **fields})


def scattering_for(scene: Scene) -> str:
    """The scattering the scene's fog values are for: its medium's usdfog:scattering (scene.Medium;
    a fit writes it, `multiple` for a path tracer's layer with no L_m); no fog: single."""
    return MULTIPLE if scene.medium is not None and scene.medium.multiple else SINGLE


def python() -> str:
    """The interpreter that runs bpy: $USDFOG_BLENDER_PYTHON where set (a Python 3.11 environment
    with bpy and usdfog, beside one whose numpy bpy's pin of numpy < 2 would hold back), else this one."""
    return os.environ.get(PYTHON_ENV) or sys.executable


def available() -> bool:
    """Whether bpy can be imported there (found, not imported: see the module docstring)."""
    if python() != sys.executable:
        return _finds_bpy(python())
    try:
        return importlib.util.find_spec("bpy") is not None
    except (ImportError, ValueError):     # ValueError: an import blocked by sys.modules["bpy"] = None
        return False


@functools.lru_cache(maxsize=4)
def _finds_bpy(interpreter: str) -> bool:
    try:
        done = subprocess.run([interpreter, "-c", "import importlib.util, sys; import usdfog.blender; "
                               "sys.exit(importlib.util.find_spec('bpy') is None)"], capture_output=True, timeout=120)
    except (OSError, subprocess.TimeoutExpired):
        return False
    return done.returncode == 0


def require() -> None:
    """RenderError (`MISSING`) unless bpy is installed: for a job to fail before its work."""
    if not available():
        raise RenderError(MISSING)


# -- the parent's side: a child process runs bpy -------------------------------------------------------

def _run(request: dict) -> dict:
    """Run `request` in `python -m usdfog.blender` and return its result; an error of the child is
    raised here again (its class and message), a crash as RenderError with Blender's last line."""
    require()
    with tempfile.TemporaryDirectory(prefix="usdfog-blender-") as folder:
        result_path = os.path.join(folder, "result.json")
        request = dict(request, result=result_path)
        done = subprocess.run([python(), "-m", "usdfog.blender"], input=pickle.dumps(request),
                              capture_output=True)
        try:
            with open(result_path, encoding="utf-8") as f:
                result = json.load(f)
        except FileNotFoundError:
            lines = [l for l in (done.stderr + done.stdout).decode(errors="replace").splitlines() if l.strip()]
            last = lines[-1].strip() if lines else "no output"
            raise RenderError(f"Blender (bpy) stopped with exit status {done.returncode}: {last}") from None
    if "error" in result:
        kind = getattr(errors, result["kind"], RenderError)
        kind = kind if isinstance(kind, type) and issubclass(kind, errors.UsdFogError) else RenderError
        raise kind(result["error"])
    return result


def check(scene: Scene, options: Settings) -> None:
    """SceneError, naming the prim, for what the shot cannot hold (the module's table): before any work."""
    camera = scene.camera
    if camera.projection not in ("perspective", "orthographic"):
        raise SceneError(f"{camera.path}: projection {camera.projection!r} is not built in Blender")
    x0, x1, y0, y1 = cam.window(camera, options.width, options.height)
    if not math.isclose((x1 - x0) / (y1 - y0), options.width / options.height, rel_tol=1e-6):
        raise SceneError(f"{camera.path}: non-square pixels (conform policy {camera.conform_policy!r} with "
                         f"aperture aspect {camera.aperture_aspect:.4g} at {options.width}x{options.height}); the "
                         "Blender shot is built for square pixels")
    if scene.medium is not None and scene.medium.grid is not None and scene.medium.grid.index != 0:
        raise SceneError(f"{scene.medium.grid.path}.fieldIndex: {scene.medium.grid.index}: Blender reads a file's "
                         "grids by name, the first of a name only")
    for light in scene.lights:
        if light.kind == "cylinder":
            raise SceneError(f"{light.path}: a CylinderLight is not built in Blender (it has no light of that shape)")
        if light.kind in AREA_KINDS and light.shaping:
            raise SceneError(f"{light.path}: ShapingAPI on a {light.kind} light is not built in Blender (its area "
                             "lights have a spread, not a cone)")
        if light.kind == "sphere" and light.shaping and 90.0 < light.cone_angle < 180.0:
            raise SceneError(f"{light.path}: a cone angle of {light.cone_angle:g} degrees has no Blender spot (at "
                             "most 90 degrees off the axis)")


def save(scene: Scene, options: Settings, path: str | os.PathLike) -> list[str]:
    """Build `scene` in Blender with `options` and save it as the .blend `path` (written whole: the
    caller passes a temporary sibling). Returns the notes (what was left out or approximated)."""
    check(scene, options)
    return _run({"task": "save", "scene": scene, "settings": options, "path": str(path)})["notes"]


def render(scene: Scene, options: Settings, path: str | os.PathLike) -> list[str]:
    """Build `scene` and render it with Cycles to `path`: .png through the view transform (Standard),
    .exr scene-linear. Returns the notes, as `save`."""
    check(scene, options)
    return _run({"task": "render", "scene": scene, "settings": options, "path": str(path)})["notes"]


def render_blend(blend: str | os.PathLike, path: str | os.PathLike, *, width: int | None = None,
                 height: int | None = None, samples: int | None = None, filter_width: float | None = None) -> None:
    """Render a saved shot as it is (its camera, settings and view) to `path`, with only the
    resolution, samples and pixel filter (`Settings.filter_width`) replaced where given: what a
    Blender user gets from the file."""
    _run({"task": "render_blend", "blend": str(blend), "path": str(path), "width": width, "height": height,
          "samples": samples, "filter_width": filter_width})


def describe(blend: str | os.PathLike) -> dict:
    """What a saved shot holds, as plain values: its render settings, camera, lights (type, energy in
    W, colour, world location in metres), objects (mesh vertex bounds in metres) and the fog
    material's volume nodes. For checking a file without opening Blender's interface."""
    return _run({"task": "describe", "blend": str(blend)})


# -- the child's side: bpy ---------------------------------------------------------------------------

def _rgb_energy(rgb) -> tuple[float, tuple[float, float, float]]:
    """A light's RGB power as Blender's energy (the largest channel) and colour (the rest)."""
    rgb = np.asarray(rgb, dtype=np.float64)
    top = float(rgb.max())
    if not top > 0.0:
        return 0.0, (1.0, 1.0, 1.0)
    r, g, b = (float(c) for c in rgb / top)
    return top, (r, g, b)


def _aim(position, axis, metres: float) -> np.ndarray:
    """A light's world matrix in metres: at `position`, its -Z along `axis`."""
    z = -np.asarray(axis, dtype=np.float64)
    z /= np.linalg.norm(z)
    helper = np.array([0.0, 1.0, 0.0]) if abs(z[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2] = x, np.cross(z, x), z
    m[:3, 3] = np.asarray(position, dtype=np.float64) * metres
    return m


def spot_blend(cone_angle: float, softness: float) -> float:
    """Cycles' spot_blend b for UsdLux's cone c and softness s: Cycles ramps smoothstep in the cosine
    (from cos c up to cos c + (1 - cos c) b), UsdLux 1 - smoothstep in the angle (from c (1 - s) to c),
    so no b gives the same profile; b is the least-squares fit of the two, weighted by solid angle
    (the emitted power then agrees within 0.6% for s up to 0.5; at s = 1 Cycles' widest ramp still
    emits 1.6x UsdLux's in the ramp)."""
    c, s = math.radians(cone_angle), min(max(softness, 0.0), 1.0)
    if s <= 0.0:
        return 0.0
    theta = np.linspace(0.0, c, 2001)
    t = np.clip((theta - c * (1.0 - s)) / (c * s), 0.0, 1.0)
    usd = 1.0 - t * t * (3.0 - 2.0 * t)
    blends = np.linspace(1e-3, 1.0, 1000)[:, None]
    u = np.clip((np.cos(theta) - math.cos(c)) / ((1.0 - math.cos(c)) * blends), 0.0, 1.0)
    error = (np.sin(theta) * (u * u * (3.0 - 2.0 * u) - usd) ** 2).sum(axis=1)
    return float(blends[int(np.argmin(error)), 0])


class _Builder:
    """The Blender scene of one `Scene` (bpy passed in: only the child imports it)."""

    def __init__(self, bpy, scene: Scene, options: Settings):
        from mathutils import Matrix

        self.bpy, self.scene, self.options, self.Matrix = bpy, scene, options, Matrix
        self.metres = float(scene.meters_per_unit)
        self.to_metres = np.diag([self.metres, self.metres, self.metres, 1.0])
        self.notes: list[str] = []
        self.materials: dict[Material, object] = {}

    def build(self) -> list[str]:
        bpy = self.bpy
        bpy.ops.wm.read_factory_settings(use_empty=True)
        self.bl = bpy.context.scene
        self.bl.unit_settings.system = "METRIC"
        self.bl.unit_settings.scale_length = 1.0
        self.camera()
        for light in self.scene.lights:
            if light.kind != "dome":
                self.light(light)
        domes = [light for light in self.scene.lights if light.kind == "dome"]
        if domes:
            self.world(domes)
        for mesh in self.scene.meshes:
            if len(mesh.positions):
                self.mesh(mesh)
        if self.scene.medium is not None:
            self.fog(self.scene.medium)
        self.render_settings()
        return self.notes

    def link(self, name: str, data, matrix: np.ndarray, path: str):
        obj = self.bpy.data.objects.new(name, data)
        obj.matrix_world = self.Matrix(np.asarray(matrix, dtype=np.float64).tolist())
        obj["usdfog_prim"] = path
        self.bl.collection.objects.link(obj)
        return obj

    @staticmethod
    def name(path: str) -> str:
        return path.rsplit("/", 1)[-1] or "usdfog"

    # -- camera, lights, materials, geometry, fog ----------------------------------------------------

    def camera(self):
        camera, o = self.scene.camera, self.options
        x0, x1, y0, y1 = cam.window(camera, o.width, o.height)
        data = self.bpy.data.cameras.new(self.name(camera.path))
        data.sensor_fit = "HORIZONTAL"
        data.sensor_width = SENSOR_WIDTH
        span = x1 - x0
        if camera.projection == "perspective":
            data.type = "PERSP"
            data.lens = SENSOR_WIDTH / span
        else:
            data.type = "ORTHO"
            data.ortho_scale = span * self.metres
        # Blender's shift is in units of the fitted (here: horizontal) side of the frame.
        data.shift_x = (x0 + x1) / 2 / span
        data.shift_y = (y0 + y1) / 2 / span
        # Cycles starts camera rays on the near plane, which would cut the fog between the lens and it
        # out (usdfog clips only the geometry): the near plane is put at NEAR_CLIP_FRACTION of the
        # camera's, as pathtrace.py does for Mitsuba.
        near, far = camera.clipping_range
        data.clip_start, data.clip_end = near * NEAR_CLIP_FRACTION * self.metres, far * self.metres
        self.bl.camera = self.link(data.name, data, self.to_metres @ camera.world_from_camera, camera.path)

    def light(self, light: Light):
        bpy, metres2 = self.bpy, self.metres ** 2
        name = self.name(light.path)
        if light.kind == "distant":
            data = bpy.data.lights.new(name, "SUN")
            data.angle = 0.0
            data.energy, data.color = _rgb_energy(light.radiant_intensity)
            matrix = _aim(np.zeros(3), light.axis, self.metres)
        elif light.kind in AREA_KINDS:
            data = bpy.data.lights.new(name, "AREA")
            if light.kind == "rect":
                data.shape, data.size, data.size_y = "RECTANGLE", light.width, light.height
            else:
                data.shape, data.size = "DISK", 2.0 * light.radius
            # radiant_intensity is L x A (scene units^2): P = pi L A in watts over square metres.
            data.energy, data.color = _rgb_energy(math.pi * light.radiant_intensity * metres2)
            matrix = self.to_metres @ light.world_from_light
        else:
            power = 4.0 * math.pi * light.radiant_intensity * metres2
            if light.shaping and light.cone_angle <= 0.0:
                self.notes.append(f"{light.path}: a cone angle of 0 emits nothing; left out")
                return
            if light.shaping and light.cone_angle < 180.0:
                data = bpy.data.lights.new(name, "SPOT")
                data.spot_size = 2.0 * math.radians(light.cone_angle)
                data.spot_blend = spot_blend(light.cone_angle, light.cone_softness)
                if light.focus > 0.0:
                    self.notes.append(f"{light.path}: inputs:shaping:focus {light.focus:g} has no Blender "
                                      "counterpart; left out")
            else:
                data = bpy.data.lights.new(name, "POINT")
            data.shadow_soft_size = 0.0      # usdfog's sphere lights are points beyond their glow
            data.energy, data.color = _rgb_energy(power)
            matrix = _aim(light.position, light.axis, self.metres)
        obj = self.link(name, data, matrix, light.path)
        obj.visible_camera = False           # usdfog draws no light's surface

    def world(self, domes: list[Light]):
        """Uniform domes as the world's Background: their radiances add up, seen where a ray meets nothing."""
        world = self.bpy.data.worlds.new("World")
        self.bl.world = world
        background = next(n for n in world.node_tree.nodes if n.bl_idname == "ShaderNodeBackground")
        radiance = sum((light.radiant_intensity / (4.0 * math.pi) for light in domes), np.zeros(3))
        background.inputs["Color"].default_value = (*(float(c) for c in radiance), 1.0)
        background.inputs["Strength"].default_value = 1.0
        world["usdfog_prim"] = ", ".join(light.path for light in domes)

    def material(self, material: Material):
        if material in self.materials:
            return self.materials[material]
        # Named by the Material prim (a UsdPreviewSurface's path is its shader's), else by its gprim.
        name = {"UsdPreviewSurface": lambda p: p.rsplit("/", 2)[-2], "displayColor": lambda p: f"{self.name(p)}_displayColor"}
        m = self.bpy.data.materials.new(name.get(material.source, lambda p: "usdfog_default")(material.path))
        nodes, links = m.node_tree.nodes, m.node_tree.links
        nodes.clear()
        out = nodes.new("ShaderNodeOutputMaterial")
        diffuse = nodes.new("ShaderNodeBsdfDiffuse")
        diffuse.inputs["Color"].default_value = (*material.kd, 1.0)
        diffuse.inputs["Roughness"].default_value = 0.0
        shader = diffuse.outputs[0]
        if max(material.ks) > 0.0:
            glossy = nodes.new("ShaderNodeBsdfGlossy")
            glossy.distribution = "GGX"
            glossy.inputs["Color"].default_value = (*material.ks, 1.0)
            glossy.inputs["Roughness"].default_value = math.sqrt(material.alpha)
            add = nodes.new("ShaderNodeAddShader")
            links.new(diffuse.outputs[0], add.inputs[0])
            links.new(glossy.outputs[0], add.inputs[1])
            shader = add.outputs[0]
        links.new(shader, out.inputs["Surface"])
        if material.path:
            m["usdfog_prim"] = material.path
        self.materials[material] = m
        return m

    def mesh(self, mesh: Mesh):
        count = len(mesh.positions)
        data = self.bpy.data.meshes.new(self.name(mesh.path))
        corners = np.asarray(mesh.positions, dtype=np.float64).reshape(-1, 3) * self.metres
        data.from_pydata(corners.tolist(), [], np.arange(3 * count).reshape(count, 3).tolist())
        data.normals_split_custom_set(np.asarray(mesh.normals, dtype=np.float64).reshape(-1, 3).tolist())
        data.materials.append(self.material(mesh.material))
        self.link(data.name, data, np.eye(4), mesh.path)

    def fog(self, medium: Medium):
        o, per_metre = self.options, medium.extinction / self.metres
        grid = medium.grid
        if grid is not None:
            # a density grid: a Volume object of the same .vdb file (its voxels' transform is the
            # file's, in the Volume prim's space), the density its grid's attribute
            data = self.bpy.data.volumes.new("UsdFogGrid")
            data.filepath = grid.file
        else:
            lo, hi = medium.boundary()          # with a margin: a ground on the box's face keeps its fog
            data = self.bpy.data.meshes.new("UsdFogBox")
            corners = (lo + hi) / 2 + np.asarray(BOX_POINTS) * (hi - lo) / 2
            data.from_pydata(corners.tolist(), [], [list(f) for f in BOX_FACES])
        m = self.bpy.data.materials.new("UsdFogMaterial")
        nodes, links = m.node_tree.nodes, m.node_tree.links
        nodes.clear()
        out = nodes.new("ShaderNodeOutputMaterial")
        scatter = nodes.new("ShaderNodeVolumeScatter")
        scatter.inputs["Color"].default_value = (1.0, 1.0, 1.0, 1.0)
        scatter.inputs["Density"].default_value = medium.albedo * per_metre
        scatter.inputs["Anisotropy"].default_value = 0.0
        absorb = nodes.new("ShaderNodeVolumeAbsorption")
        absorb.inputs["Color"].default_value = (0.0, 0.0, 0.0, 1.0)       # absorbs density x (1 - colour)
        absorb.inputs["Density"].default_value = (1.0 - medium.albedo) * per_metre
        add = nodes.new("ShaderNodeAddShader")
        links.new(scatter.outputs[0], add.inputs[0])
        links.new(absorb.outputs[0], add.inputs[1])
        volume = add.outputs[0]
        density = self.height_density(nodes, links, medium) if medium.height else None
        if grid is not None:
            attribute = nodes.new("ShaderNodeAttribute")
            attribute.attribute_type = "GEOMETRY"
            attribute.attribute_name = grid.name
            density = attribute.outputs["Fac"]
        if density is not None:
            for shader, value in ((scatter, medium.albedo * per_metre), (absorb, (1.0 - medium.albedo) * per_metre)):
                scaled = nodes.new("ShaderNodeMath")
                scaled.operation = "MULTIPLY"
                scaled.inputs[1].default_value = value
                links.new(density, scaled.inputs[0])
                links.new(scaled.outputs[0], shader.inputs["Density"])
        if o.emission:
            # On view rays only: usdfog's L_m is light already scattered, added along the view ray
            # and never scattered again; Cycles would scatter a volume's own glow once more where any
            # other ray crosses it (a scatter's or a surface's forward ray), 26-63% more in a test box.
            emit = nodes.new("ShaderNodeEmission")
            emit.inputs["Color"].default_value = (1.0, 1.0, 1.0, 1.0)
            path = nodes.new("ShaderNodeLightPath")
            strength = nodes.new("ShaderNodeMath")
            strength.operation = "MULTIPLY"
            strength.inputs[1].default_value = medium.albedo * per_metre * medium.ambient
            links.new(path.outputs["Is Camera Ray"], strength.inputs[0])
            if density is not None:
                local = nodes.new("ShaderNodeMath")
                local.operation = "MULTIPLY"
                links.new(strength.outputs[0], local.inputs[0])
                links.new(density, local.inputs[1])
                strength = local
            links.new(strength.outputs[0], emit.inputs["Strength"])
            total = nodes.new("ShaderNodeAddShader")
            links.new(volume, total.inputs[0])
            links.new(emit.outputs[0], total.inputs[1])
            volume = total.outputs[0]
        elif medium.ambient > 0.0:
            self.notes.append(f"{medium.path}.usdfog:ambient: L_m = {medium.ambient:g} left out (multiple "
                              "scattering traces what it stands for)")
        links.new(volume, out.inputs["Volume"])       # no surface: the box's faces are not seen
        m["usdfog_prim"] = medium.path
        data.materials.append(m)
        if grid is not None:
            world_from_volume = np.asarray(medium.world_from_box) @ np.linalg.inv(grid.local_from_index)
            self.link("UsdFogGrid", data, self.to_metres @ world_from_volume, medium.path)
        else:
            self.link("UsdFogBox", data, self.to_metres @ medium.world_from_box, medium.path)

    def height_density(self, nodes, links, medium: Medium):
        """Height fog's density exp(-(h - h0) / H) at the shading point, h = up . P / metres (Blender's
        world is the stage's in metres, the same axes): the socket of a node chain."""
        position = nodes.new("ShaderNodeNewGeometry")
        height = nodes.new("ShaderNodeVectorMath")
        height.operation = "DOT_PRODUCT"
        height.inputs[1].default_value = tuple(float(c) / self.metres for c in medium.up)
        links.new(position.outputs["Position"], height.inputs[0])
        above = nodes.new("ShaderNodeMath")
        above.operation = "SUBTRACT"
        above.inputs[1].default_value = float(medium.height_origin)
        links.new(height.outputs["Value"], above.inputs[0])
        rate = nodes.new("ShaderNodeMath")
        rate.operation = "MULTIPLY"
        rate.inputs[1].default_value = -float(medium.inverse_falloff)
        links.new(above.outputs[0], rate.inputs[0])
        density = nodes.new("ShaderNodeMath")
        density.operation = "EXPONENT"
        links.new(rate.outputs[0], density.inputs[0])
        return density.outputs[0]

    # -- render settings -----------------------------------------------------------------------------

    def render_settings(self):
        bl, o = self.bl, self.options
        bl.render.engine = "CYCLES"
        c = bl.cycles
        c.device = "CPU"
        c.samples = o.samples
        c.use_adaptive_sampling = o.adaptive_threshold > 0
        if o.adaptive_threshold > 0:
            c.adaptive_threshold = o.adaptive_threshold
        c.use_denoising = False
        c.use_preview_denoising = False
        c.seed, c.use_animated_seed = o.seed, False
        c.max_bounces = max(o.volume_bounces, o.surface_bounces)
        c.diffuse_bounces = c.glossy_bounces = c.transmission_bounces = o.surface_bounces
        c.volume_bounces = o.volume_bounces
        c.transparent_max_bounces = TRANSPARENT_BOUNCES
        c.sample_clamp_direct = c.sample_clamp_indirect = 0.0
        c.light_sampling_threshold = 0.0
        c.blur_glossy = 0.0
        _pixel_filter(c, o.filter_width)
        r = bl.render
        r.resolution_x, r.resolution_y, r.resolution_percentage = o.width, o.height, 100
        r.pixel_aspect_x = r.pixel_aspect_y = 1.0
        r.film_transparent = False
        r.dither_intensity = 0.0
        bl.display_settings.display_device = "sRGB"
        bl.view_settings.view_transform = "Standard"
        bl.view_settings.look = "None"
        bl.view_settings.exposure, bl.view_settings.gamma = 0.0, 1.0
        r.image_settings.file_format = "PNG"
        r.image_settings.color_mode = "RGB"
        r.image_settings.color_depth = "8"


def _pixel_filter(cycles, width: float):
    """Settings.filter_width as Cycles' filter (its box is always one pixel wide, whatever its width)."""
    cycles.pixel_filter_type, cycles.filter_width = ("BOX", 1.0) if width >= 1.0 else ("GAUSSIAN", max(width, 0.01))


def _write_image(bpy, path: str):
    """Render the current scene to `path` (.png through the view; .exr scene-linear, 32-bit float)."""
    r = bpy.context.scene.render
    if path.lower().endswith(".exr"):
        r.image_settings.file_format, r.image_settings.color_mode = "OPEN_EXR", "RGB"
        r.image_settings.color_depth = "32"
    elif path.lower().endswith(".png"):
        r.image_settings.file_format, r.image_settings.color_mode = "PNG", "RGB"
        r.image_settings.color_depth = "8"
    else:
        raise errors.OutputError(f"{path}: Blender renders .png or .exr here")
    r.filepath = path
    r.use_file_extension = False
    bpy.ops.render.render(write_still=True)


def _described(bpy) -> dict:
    bl = bpy.context.scene
    c, v = bl.cycles, bl.view_settings
    settings = {"engine": bl.render.engine, "samples": c.samples, "denoising": c.use_denoising,
                "max_bounces": c.max_bounces, "volume_bounces": c.volume_bounces,
                "diffuse_bounces": c.diffuse_bounces, "glossy_bounces": c.glossy_bounces,
                "view_transform": v.view_transform, "look": v.look, "exposure": v.exposure,
                "resolution": [bl.render.resolution_x, bl.render.resolution_y],
                "pixel_filter": c.pixel_filter_type, "camera": bl.camera.name if bl.camera else None}
    lights = {o.name: {"type": o.data.type, "energy": o.data.energy, "color": list(o.data.color),
                       "location": list(o.matrix_world.translation), "prim": o.get("usdfog_prim")}
              for o in bl.objects if o.type == "LIGHT"}
    meshes = {}
    for o in bl.objects:
        if o.type == "MESH":
            points = np.array([o.matrix_world @ p.co for p in o.data.vertices])
            meshes[o.name] = {"prim": o.get("usdfog_prim"), "min": points.min(axis=0).tolist(),
                              "max": points.max(axis=0).tolist(),
                              "materials": [m.name for m in o.data.materials if m is not None]}
    fog = {}
    material = bpy.data.materials.get("UsdFogMaterial")
    if material is not None:
        for node in material.node_tree.nodes:
            values = {i.name: (list(i.default_value) if hasattr(i.default_value, "__len__") else i.default_value)
                      for i in node.inputs if hasattr(i, "default_value") and i.name in ("Density", "Color", "Strength")}
            values["linked"] = sorted(i.name for i in node.inputs if i.is_linked)
            if node.bl_idname == "ShaderNodeMath":
                values["factor"] = node.inputs[1].default_value
            fog[node.bl_idname] = values
        fog["surface_linked"] = material.node_tree.nodes["Material Output"].inputs["Surface"].is_linked
    return {"settings": settings, "lights": lights, "meshes": meshes, "fog": fog}


def _child(request: dict) -> dict:
    import bpy

    task = request["task"]
    if task == "describe":
        bpy.ops.wm.open_mainfile(filepath=request["blend"])
        return _described(bpy)
    if task == "render_blend":
        bpy.ops.wm.open_mainfile(filepath=request["blend"])
        bl = bpy.context.scene
        if request["width"]:
            bl.render.resolution_x = request["width"]
        if request["height"]:
            bl.render.resolution_y = request["height"]
        if request["samples"]:
            bl.cycles.samples = request["samples"]
        if request["filter_width"] is not None:
            _pixel_filter(bl.cycles, request["filter_width"])
        _write_image(bpy, request["path"])
        return {}
    notes = _Builder(bpy, request["scene"], request["settings"]).build()
    if task == "save":
        bpy.context.preferences.filepaths.save_version = 0     # no .blend1 backup beside the output
        bpy.ops.wm.save_as_mainfile(filepath=request["path"], check_existing=False, compress=True)
    elif task == "render":
        _write_image(bpy, request["path"])
    else:
        raise ValueError(f"unknown task {task!r}")
    return {"notes": notes}


def _main() -> int:
    request = pickle.load(sys.stdin.buffer)
    try:
        result = _child(request)
    except errors.UsdFogError as exc:
        result = {"error": str(exc), "kind": type(exc).__name__}
    except Exception as exc:    # Blender's own errors (RuntimeError from an operator) and bugs
        result = {"error": f"Blender: {type(exc).__name__}: {' '.join(str(exc).split())}", "kind": "RenderError"}
    pathlib.Path(request["result"]).write_text(json.dumps(result), encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(_main())
