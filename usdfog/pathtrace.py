"""An independent reference renderer: the plain `Scene` path traced by Mitsuba 3.

Optional (`pip install 'usdfog[pathtrace]'`); mitsuba is imported only inside the functions, and
this module never imports pxr: its one input is the frozen records of usdfog/scene.py. The variant
is `scalar_rgb` unless the environment variable `USDFOG_MITSUBA_VARIANT` names another (e.g.
`llvm_ad_rgb`); the integrator is `volpath`, the sampler `independent`. Without Mitsuba,
`render` and `scene_dict` raise RenderError with the message `MISSING` (a missing renderer is not
the user's usage error but a missing device, as README's exit code 6 says).

What maps exactly onto Mitsuba:

- Camera: a `perspective` sensor (`orthographic` for orthographic cameras) whose window is usdfog's
  conformed window (usdfog/camera.py) for the same width and height, aperture offsets included
  (Mitsuba's `principal_point_offset_x/y`, a translation for orthographic cameras), so the two
  pixel grids coincide. UsdGeom cameras look down -Z with +X right; Mitsuba's local frame looks
  down +Z with +X to the *left* of the image, so `to_world = world_from_camera @ diag(-1, 1, -1, 1)`.
  Mitsuba assumes square pixels: an `adjustPixelAspectRatio` camera whose aperture aspect is not
  the image's raises SceneError.
- Pixels: `hdrfilm` with a `box` reconstruction filter, so a pixel is the average over its own
  area (no blur across pixels); usdfog samples each pixel at its centre only. The two agree away
  from edges, and at edges with usdfog supersampled and box-averaged (tests/test_pathtrace.py).
- Clipping: Mitsuba starts camera rays on the near plane, which would cut the fog between the eye
  and that plane out of both the in-scatter and the transmittance; usdfog marches the fog from
  the eye and clips only the rasterised geometry. The sensor's near plane is therefore put at
  `NEAR_CLIP_FRACTION` of the camera's: geometry closer than the camera's near plane (culled by
  usdfog) is seen here. The far plane is the camera's (usdfog marches fog past it; Mitsuba stops).
- Sphere lights: `point` emitters of radiant intensity `light.radiant_intensity` (W/sr in
  Mitsuba's units, the same far-field quantity usdfog uses; the sphere's radius is ignored as
  usdfog ignores it beyond clamping 1/d^2 inside the sphere).
- Distant lights: `directional` emitters, `irradiance` = `light.radiant_intensity` (the illuminance
  on a surface facing the light, usdfog's E), `direction` = `light.axis`.
- Rect, disk and cylinder lights: `rectangle`, `disk` and `cylinder` shapes on the light's
  transform with an `area` emitter of radiance L (`radiant_intensity / area`: one-sided, Lambertian,
  as UsdLux), and a `null` BSDF, so that they cast no shadow and reflect nothing, as in usdfog. One
  difference: a camera ray that meets one sees its surface here; usdfog draws no light's surface.
  ShapingAPI on them raises SceneError (an area emitter has no cone).
- Dome lights: a `constant` environment of radiance L (with `ambient`, L_m added to it: Mitsuba
  takes one environment emitter).
- Fog: a `cube` mapped onto the fog box (`world_from_box` @ `Medium.boundary()`, the box with a
  margin, so that a surface the box ends at keeps the fog in its bounces) with a `null` BSDF
  and `interior` = a `homogeneous` medium (`sigma_t` = extinction, `albedo` = albedo, `isotropic`
  phase, i.e. sigma_s = albedo * sigma_t and 1/(4 pi), as shaders/march.glsl). The sensor gets the
  medium when the camera is inside the box. Opaque meshes declare no media of their own: volpath
  then keeps the medium a ray is in when it scatters off them (it changes media only at shapes
  with interior/exterior declarations, here the null cube), so surfaces inside the fog are lit
  through the fog and their bounces and shadow rays are attenuated (tested). Height fog is a
  `heterogeneous` medium instead, `scale` = extinction and `sigma_t` a `gridvolume` of the density
  baked over the box (`_height_grid`); it renders only with the heights' grid (not with a new
  falloff in `Loaded.render`). A density grid's fog is the same `heterogeneous` medium, `scale` =
  usdfog:density:scale and `sigma_t` a `gridvolume` of the grid's own voxels (`_density_grid`: the
  same array, over the same index box, both interpolating trilinearly between voxel centres).
- Diffuse surfaces: `twosided` `diffuse` with reflectance kd (f = kd/pi), two-sided like usdfog.
- Depth: `max_depth = SINGLE_SCATTER_DEPTH` (2) is exactly usdfog's single-scattering model:
  volpath counts one depth per real scattering event (medium or non-null surface; null crossings
  of the fog box are free), lights surfaces by emitter sampling only while depth + 1 < max_depth,
  and stops a path once depth reaches max_depth. With 2: the surface seen from the camera gets
  its direct light (depth 0) and the fog along the view ray its single in-scatter (the scatter
  makes depth 1 < 2, its emitter sample counts); a bounce or second scatter (depth 2) adds nothing.
  Point and directional lights are delta lights, so no path can hit one by chance. Larger values
  add multiple scattering (and inter-reflection); Russian roulette starts after depth 5.

What maps only approximately:

- Shaped sphere lights (UsdLux ShapingAPI): a `spot` emitter along `light.axis` with
  `cutoff_angle` = the cone angle and `beam_width` = cone_angle * (1 - softness). Both cut off at
  the same angle and are at full strength inside beam_width, but Mitsuba ramps *linearly* in angle
  between the two where UsdLux uses 1 - smoothstep (same ends and midpoint; they differ by up to
  0.096 of full strength, a fifth of the way into the ramp from either end). `shaping:focus` and
  `focusTint` are ignored (Mitsuba's spot has no cos^focus profile): usdfog scales a focused
  light by focusTint + (1 - focusTint) |cos|^focus, this adapter by 1. A shaped light with a cone
  angle of 0 emits nothing and is left out; one of 180 degrees or more is a point light.
- Specular: usdfog's GGX lobe (scene.Material) is a GGX microfacet mirror (`roughconductor`,
  material "none", i.e. Fresnel 1, Mitsuba's separable Smith G) of the same alpha, blended with
  the diffuse lobe by `blendbsdf` (weight w = max ks / (max kd + max ks), reflectances kd/(1-w) and
  ks/w, so f = kd/pi + ks * lobe): the same BSDF. Materials with max kd + max ks > 1 raise
  SceneError: Mitsuba's reflectances are bounded by 1.
- The ambient term L_m (medium.ambient) has no counterpart in a path tracer, where multiply
  scattered light is traced (max_depth > SINGLE_SCATTER_DEPTH): it is ignored by default. With
  `scene_dict(..., ambient=True)` it becomes the radiance of a uniform environment around the
  scene (`constant` emitter), the boundary condition under which a deep, conservative fog glows at
  exactly L_m with full multiple scattering, as usdfog's term does; elsewhere they differ (the
  environment is also seen through thin fog and lights surfaces).
"""

from __future__ import annotations

import math
import os

import numpy as np

from . import camera as cam
from .errors import RenderError, SceneError
from .scene import AREA_KINDS, Light, Material, Medium, Mesh, Scene

DEFAULT_VARIANT = "scalar_rgb"
VARIANT_ENV = "USDFOG_MITSUBA_VARIANT"
SINGLE_SCATTER_DEPTH = 2        # volpath's max_depth for direct light plus single scattering (above)
NEAR_CLIP_FRACTION = 1e-3       # the sensor's near plane, as a fraction of the camera's (above)
MISSING = "path tracing needs Mitsuba 3: pip install 'usdfog[pathtrace]'"
_FOG_ID = "fog"


def available() -> bool:
    """Whether Mitsuba 3 can be imported."""
    try:
        import mitsuba  # noqa: F401
    except ImportError:
        return False
    return True


def require() -> None:
    """RenderError (`MISSING`, or the variant's problem) unless Mitsuba can render here: for a job
    to fail before its work."""
    _mitsuba()


def _mitsuba():
    """The mitsuba module with the variant set (scalar_rgb, or $USDFOG_MITSUBA_VARIANT)."""
    try:
        import mitsuba as mi
    except ImportError:
        raise RenderError(MISSING) from None
    variant = os.environ.get(VARIANT_ENV) or DEFAULT_VARIANT
    if mi.variant() != variant:
        try:
            mi.set_variant(variant)
        except (ImportError, AttributeError, ValueError) as exc:
            raise RenderError(f"Mitsuba variant {variant!r} (${VARIANT_ENV}) is not usable here: {exc}; "
                              f"this build has {', '.join(mi.variants())}") from None
    return mi


def _rgb(value) -> dict:
    return {"type": "rgb", "value": [float(c) for c in value]}


def _transform(mi, matrix: np.ndarray):
    return mi.ScalarTransform4f(np.asarray(matrix, dtype=np.float64).tolist())


# -- camera -----------------------------------------------------------------------------------------

# Mitsuba's camera frame (looks down +Z, +X to the image's left, +Y up) in UsdGeom's (-Z, +X right).
_MITSUBA_FROM_USD_CAMERA = np.diag([-1.0, 1.0, -1.0, 1.0])


def _sensor(mi, scene: Scene, width: int, height: int, spp: int, seed: int, in_fog: bool) -> dict:
    camera = scene.camera
    x0, x1, y0, y1 = cam.window(camera, width, height)
    if not math.isclose((x1 - x0) / (y1 - y0), width / height, rel_tol=1e-6):
        raise SceneError(f"{camera.path}: non-square pixels (conform policy {camera.conform_policy!r} with "
                         f"aperture aspect {camera.aperture_aspect:.4g} at {width}x{height}); Mitsuba's "
                         "cameras need square pixels")
    near, far = camera.clipping_range
    sensor = {
        "near_clip": float(near) * NEAR_CLIP_FRACTION,
        "far_clip": float(far),
        "film": {"type": "hdrfilm", "width": int(width), "height": int(height), "pixel_format": "rgb",
                 "rfilter": {"type": "box"}},
        "sampler": {"type": "independent", "sample_count": int(spp), "seed": int(seed)},
    }
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    if camera.projection == "perspective":
        sensor.update(type="perspective", fov_axis="x", fov=math.degrees(2 * math.atan((x1 - x0) / 2)),
                      # The principal point offset is in units of the film: +x right, +y down.
                      principal_point_offset_x=cx / (x1 - x0), principal_point_offset_y=-cy / (y1 - y0),
                      to_world=_transform(mi, camera.world_from_camera @ _MITSUBA_FROM_USD_CAMERA))
    elif camera.projection == "orthographic":
        # Mitsuba's orthographic window is [-1, 1] x [-1/aspect, 1/aspect] of its local frame.
        shift = np.eye(4)
        shift[:2, 3] = cx, cy
        scale = np.diag([(x1 - x0) / 2, (y1 - y0) / 2 * (width / height), 1.0, 1.0])
        sensor.update(type="orthographic",
                      to_world=_transform(mi, camera.world_from_camera @ shift @ scale @ _MITSUBA_FROM_USD_CAMERA))
    else:
        raise SceneError(f"{camera.path}: projection {camera.projection!r} is not path traced")
    if in_fog:
        sensor["medium"] = {"type": "ref", "id": _FOG_ID}
    return sensor


def _camera_in_fog(scene: Scene, width: int, height: int) -> bool:
    """Whether the camera rays start inside the fog box (all of them, or none: else SceneError)."""
    medium, camera = scene.medium, scene.camera
    if medium is None:
        return False
    if camera.projection == "orthographic":
        x0, x1, y0, y1 = cam.window(camera, width, height)
        local = np.array([[x, y, 0.0, 1.0] for x in (x0, x1) for y in (y0, y1)])
    else:
        local = np.array([[0.0, 0.0, 0.0, 1.0]])
    p = (medium.box_from_world @ camera.world_from_camera @ local.T).T[:, :3]
    inside = np.all((p > medium.box_min) & (p < medium.box_max), axis=1)
    if inside.any() and not inside.all():
        raise SceneError(f"{camera.path}: the orthographic image plane straddles the fog box {medium.path}; "
                         "Mitsuba gives all camera rays one starting medium")
    return bool(inside.all())


# -- lights, materials, geometry --------------------------------------------------------------------

# Mitsuba's shapes for UsdLux's area lights, from UsdLux's local frame: the rectangle and disk span
# [-1, 1]^2 and the unit disk in XY facing +Z (UsdLux's emit along -Z: flip_normals), the cylinder
# runs along +Z from 0 to 1 (UsdLux's along X, centred).
def _area_shape(light: Light) -> tuple[str, np.ndarray, bool]:
    if light.kind == "rect":
        return "rectangle", np.diag([light.width / 2, light.height / 2, 1.0, 1.0]), True
    if light.kind == "disk":
        return "disk", np.diag([light.radius, light.radius, 1.0, 1.0]), True
    r, h = light.radius, light.length
    return "cylinder", np.array([[0, 0, h, -h / 2], [r, 0, 0, 0], [0, r, 0, 0], [0, 0, 0, 1.0]]), False


def _light(mi, light: Light) -> dict | None:
    intensity = _rgb(light.radiant_intensity)
    if light.kind == "distant":
        return {"type": "directional", "direction": [float(c) for c in light.axis], "irradiance": intensity}
    if light.kind in AREA_KINDS:
        if light.shaping:
            raise SceneError(f"{light.path}: ShapingAPI on a {light.kind} light is not path traced "
                             "(Mitsuba's area emitters have no cone)")
        shape, local, flip = _area_shape(light)
        return {"type": shape, "to_world": _transform(mi, light.world_from_light @ local), "flip_normals": flip,
                "bsdf": {"type": "null"}, "emitter": {"type": "area", "radiance": _rgb(light.radiant_intensity / light.area)}}
    position = [float(c) for c in light.position]
    if not light.shaping or light.cone_angle >= 180.0:
        return {"type": "point", "position": position, "intensity": intensity}
    cutoff = float(light.cone_angle)
    if cutoff <= 0.0:
        return None
    softness = min(max(float(light.cone_softness), 0.0), 1.0)
    axis = np.asarray(light.axis, dtype=np.float64)
    helper = [0.0, 1.0, 0.0] if abs(axis[1]) < 0.9 else [1.0, 0.0, 0.0]
    to_world = mi.ScalarTransform4f().look_at(origin=position, target=(np.asarray(position) + axis).tolist(),
                                              up=helper)
    return {"type": "spot", "to_world": to_world, "intensity": intensity, "cutoff_angle": cutoff,
            "beam_width": cutoff * (1.0 - softness)}


def _bsdf(material: Material) -> dict:
    kd, ks = np.asarray(material.kd, dtype=np.float64), np.asarray(material.ks, dtype=np.float64)
    if kd.min() < 0.0 or ks.min() < 0.0 or kd.max() + ks.max() > 1.0 + 1e-6:
        raise SceneError(f"{material.path or 'the default material'}: kd {tuple(kd)} + ks {tuple(ks)} is not an "
                         "energy-conserving reflectance (each in [0, 1], max kd + max ks <= 1), which Mitsuba's "
                         "BSDFs need")
    diffuse = {"type": "diffuse", "reflectance": _rgb(kd)}
    if ks.max() <= 0.0:
        return {"type": "twosided", "bsdf": diffuse}
    # f = (1 - w) f_0 + w f_1 with f_0 = diffuse kd/(1-w), f_1 = mirror microfacets ks/w: kd/pi + ks lobe,
    # every reflectance within [0, 1] when max kd + max ks <= 1.
    w = float(ks.max() / (kd.max() + ks.max()))
    glossy = {"type": "roughconductor", "material": "none", "distribution": "ggx",
              "alpha": float(material.alpha),
              "specular_reflectance": _rgb(np.minimum(ks / w, 1.0))}
    if w >= 1.0:
        return {"type": "twosided", "bsdf": glossy}
    diffuse["reflectance"] = _rgb(np.minimum(kd / (1.0 - w), 1.0))
    return {"type": "twosided", "bsdf": {"type": "blendbsdf", "weight": w, "bsdf_0": diffuse, "bsdf_1": glossy}}


def _mesh(mi, mesh: Mesh, name: str, bsdfs: dict):
    """A mitsuba.Mesh of the world-space triangles, one vertex per corner (normals are per corner)."""
    key = id(mesh.material)
    if key not in bsdfs:
        bsdfs[key] = mi.load_dict(_bsdf(mesh.material))
    props = mi.Properties()
    props["bsdf"] = bsdfs[key]
    count = len(mesh.positions)
    shape = mi.Mesh(name, 3 * count, count, props, has_vertex_normals=True)
    params = mi.traverse(shape)
    params["vertex_positions"] = np.ascontiguousarray(mesh.positions, dtype=np.float32).ravel()
    params["vertex_normals"] = np.ascontiguousarray(mesh.normals, dtype=np.float32).ravel()
    params["faces"] = np.arange(3 * count, dtype=np.uint32)
    params.update()
    return shape


def _fog_box(mi, scene: Scene) -> dict:
    medium = scene.medium
    lo, hi = medium.boundary()
    if np.any(hi <= lo):
        raise SceneError(f"{medium.path}: the fog box is empty")
    box = np.eye(4)
    box[:3, :3] = np.diag((hi - lo) / 2)
    box[:3, 3] = (hi + lo) / 2
    world_from_cube = np.asarray(medium.world_from_box, dtype=np.float64) @ box
    if np.linalg.det(world_from_cube[:3, :3]) < 0:
        # A mirroring transform would turn the cube's normals inwards, swapping interior and
        # exterior; the cube is symmetric, so mirror it back first.
        world_from_cube = world_from_cube @ np.diag([-1.0, 1.0, 1.0, 1.0])
    return {"type": "cube", "to_world": _transform(mi, world_from_cube), "bsdf": {"type": "null"},
            "interior": {"type": "ref", "id": _FOG_ID}}


HEIGHT_GRID_CELLS = 512     # a height fog's grid cells along each box axis the density varies on,
HEIGHT_GRID_TOTAL = 1 << 21  # and at most this many in all (a box turned off the up axis: 128^3)


def _height_grid(mi, medium: Medium) -> dict:
    """Height fog as a `gridvolume` over the fog box: the density (scene.Medium.density, the
    heterogeneous medium's `scale` is the extinction) at the cell centres, HEIGHT_GRID_CELLS along
    each box axis the height changes on (fewer where it changes on several: HEIGHT_GRID_TOTAL) and
    one along the others. Mitsuba interpolates it
    trilinearly: exact where the density is constant, relative error (dh / H)^2 / 8 with dh a
    cell's height, and constant in the half cells at the box's faces."""
    lo, hi = np.asarray(medium.box_min, dtype=np.float64), np.asarray(medium.box_max, dtype=np.float64)
    # the height's change across the box along each of its local axes, in units of H
    slope = np.abs(np.asarray(medium.up) @ medium.world_from_box[:3, :3]) * (hi - lo) * medium.inverse_falloff
    varying = int(sum(s > 1e-6 for s in slope))
    n = min(HEIGHT_GRID_CELLS, int(round(HEIGHT_GRID_TOTAL ** (1.0 / max(varying, 1)))))
    cells = [n if s > 1e-6 else 1 for s in slope]
    axes = [lo[k] + (np.arange(n) + 0.5) / n * (hi[k] - lo[k]) for k, n in enumerate(cells)]
    z, y, x = np.meshgrid(axes[2], axes[1], axes[0], indexing="ij")           # VolumeGrid is (z, y, x, c)
    local = np.stack([x, y, z, np.ones_like(x)], axis=-1)
    density = medium.density((local @ np.asarray(medium.world_from_box, dtype=np.float64).T)[..., :3])
    unit = np.eye(4)                                                          # the grid's [0, 1]^3 -> box
    unit[:3, :3] = np.diag(hi - lo)
    unit[:3, 3] = lo
    return {"type": "gridvolume", "grid": mi.VolumeGrid(density[..., None].astype(np.float32)),
            "to_world": _transform(mi, np.asarray(medium.world_from_box, dtype=np.float64) @ unit)}


def _density_grid(mi, medium: Medium) -> dict:
    """A density grid (scene.DensityGrid) as a `gridvolume` of its voxels: VolumeGrid of the same
    array ((z, y, x, 1), Mitsuba's order), its [0, 1]^3 the grid's index box under the fog's
    transform. Mitsuba's texture puts values at cell centres, interpolates trilinearly and clamps
    to the edge, as usdfog's shaders do (shaders/medium.glsl)."""
    lo, hi = np.asarray(medium.box_min, dtype=np.float64), np.asarray(medium.box_max, dtype=np.float64)
    unit = np.eye(4)
    unit[:3, :3] = np.diag(hi - lo)
    unit[:3, 3] = lo
    values = np.ascontiguousarray(medium.grid.values.transpose(2, 1, 0)[..., None], dtype=np.float32)
    return {"type": "gridvolume", "grid": mi.VolumeGrid(values),
            "to_world": _transform(mi, np.asarray(medium.world_from_box, dtype=np.float64) @ unit)}


# -- the scene and the render -----------------------------------------------------------------------

def scene_dict(scene: Scene, width: int, height: int, *, spp: int = 64, max_depth: int = 64,
               ambient: bool = False, seed: int = 0) -> dict:
    """The `mitsuba.load_dict` input for `scene` at width x height (module docstring for the mapping).

    Meshes are ready `mitsuba.Mesh` objects (in the current variant). `ambient`: render
    medium.ambient as a uniform environment of that radiance (module docstring), else ignore it.
    """
    if width < 1 or height < 1:
        raise ValueError("resolution must be at least 1x1")
    if spp < 1:
        raise ValueError("spp must be at least 1")
    if max_depth < 1 and max_depth != -1:
        raise ValueError("max_depth must be at least 1 (or -1, unbounded)")
    mi = _mitsuba()
    in_fog = _camera_in_fog(scene, width, height)
    result = {"type": "scene",
              "integrator": {"type": "volpath", "max_depth": int(max_depth)},
              "sensor": _sensor(mi, scene, width, height, spp, seed, in_fog)}
    medium = scene.medium
    if medium is not None:
        result[_FOG_ID] = {"type": "homogeneous", "sigma_t": float(medium.extinction),
                           "albedo": float(medium.albedo), "phase": {"type": "isotropic"}}
        if medium.kind != "uniform":
            grid = _density_grid(mi, medium) if medium.grid is not None else _height_grid(mi, medium)
            result[_FOG_ID] = {"type": "heterogeneous", "sigma_t": grid,
                               "scale": float(medium.extinction), "albedo": float(medium.albedo),
                               "phase": {"type": "isotropic"}}
        result["fog_box"] = _fog_box(mi, scene)
    # One environment emitter at most (Mitsuba): the domes' radiance, and L_m where asked for.
    environment = sum((l.radiant_intensity / (4.0 * math.pi) for l in scene.lights if l.kind == "dome"), np.zeros(3))
    if medium is not None and ambient:
        environment = environment + medium.ambient
    if np.max(environment) > 0.0:
        result["environment"] = {"type": "constant", "radiance": _rgb(environment)}
    for i, light in enumerate(scene.lights):
        if light.kind == "dome":
            continue
        emitter = _light(mi, light)
        if emitter is not None:
            result[f"light_{i}"] = emitter
    bsdfs: dict = {}
    for i, mesh in enumerate(scene.meshes):
        if len(mesh.positions):
            result[f"mesh_{i}"] = _mesh(mi, mesh, f"mesh_{i}", bsdfs)
    return result


class Loaded:
    """`scene` loaded into Mitsuba once (its meshes, BSDFs, lights and sensor); `render(medium)`
    renders it with the fog's sigma_t and albedo replaced, which is all a polish trial changes."""

    def __init__(self, scene: Scene, width: int, height: int, *, spp: int = 64, max_depth: int = 64, seed: int = 0):
        self._mi = _mitsuba()
        self.scene, self.width, self.height, self.spp, self.seed = scene, width, height, int(spp), int(seed)
        self._loaded = self._mi.load_dict(scene_dict(scene, width, height, spp=spp, max_depth=max_depth, seed=seed))
        # The fog's two values, found where the traversal reaches the medium first (the sensor's, or
        # the box's interior): one object, so setting them once sets them everywhere.
        params = self._mi.traverse(self._loaded)
        self._fog = {name: next((k for k in params.keys() if k.endswith(f"{name}.value.value")), None)
                     for name in ("sigma_t", "albedo")}
        if scene.medium is not None and scene.medium.kind != "uniform":    # a heterogeneous medium's extinction
            self._fog["sigma_t"] = next((k for k in params.keys() if k == "scale" or k.endswith(".scale")), None)
        self._params = params

    def render(self, medium: Medium | None = None) -> np.ndarray:
        """Linear RGB radiance as `render()`, with `medium`'s extinction and albedo (None: the scene's)."""
        own = self.scene.medium
        if medium is not None and own is not None and (medium.height_falloff, medium.height_origin) != (
                own.height_falloff, own.height_origin):
            raise ValueError("the height fog's grid is the loaded scene's: its falloff and origin stay")
        if medium is not None and own is not None and own.grid is not None and not own.grid.same(medium.grid):
            raise ValueError("the density grid is the loaded scene's: only its scale and albedo change")
        if medium is not None and self._fog["sigma_t"] is not None:
            self._params[self._fog["sigma_t"]] = float(medium.extinction)
            self._params[self._fog["albedo"]] = float(medium.albedo)
            self._params.update()
        image = np.array(self._mi.render(self._loaded, spp=self.spp, seed=self.seed), dtype=np.float32)
        image = image.reshape(self.height, self.width, -1)[..., :3]
        if not np.isfinite(image).all():
            raise RenderError(f"{self.scene.source}: the path-traced render produced non-finite values")
        return np.ascontiguousarray(image)


def render(scene: Scene, width: int, height: int, *, spp: int = 64, max_depth: int = 64,
           seed: int = 0) -> np.ndarray:
    """Linear RGB radiance, (height, width, 3) float32, row 0 at the top: usdfog's pixel grid.

    `max_depth=SINGLE_SCATTER_DEPTH` gives usdfog's single-scattering model (without L_m); more
    adds multiple scattering. `seed` seeds the independent sampler.
    """
    return Loaded(scene, width, height, spp=spp, max_depth=max_depth, seed=seed).render()
