"""Stage -> `usdfog.scene.Scene`: the one module that reads pxr for rendering.

Conventions it fixes (documented in README "Scene conventions"):
- SphereLight is a point with radiant intensity I = pi r^2 L, or L/4 with inputs:normalize, the
  sphere's far field whatever `treatAsPoint` says; L = intensity * 2^exposure * color
  (* blackbody(T) / blackbody(6500) when enabled).
- DistantLight: illuminance E = L with normalize on or angle 0, else pi sin^2(angle/2) L (UsdLux).
- RectLight, DiskLight, CylinderLight: Lambertian emitters of luminance L (L / area with normalize,
  the area in world units), one-sided along -Z for rect and disk, outwards from a cylinder's side;
  DomeLight (and DomeLight_1): a uniform dome of luminance L (normalize ignored), none with a texture.
- UsdPreviewSurface -> Lambert plus GGX (scene.Material): kd = diffuseColor (1 - metallic), ks =
  specularColor (specular workflow) or lerp(0.04, diffuseColor, metallic), alpha = roughness^2.

Reading is strict (pbrt's "unused parameter" spirit): every attribute usdfog consumes goes through
one typed getter, `_read`, which checks every authored opinion's type against the schema's (or the
one usdfog expects), the value's finiteness and, for tokens, the schema's allowedTokens, and names
the attribute and the layer at fault. Topology is checked before it is indexed, transforms before
they are used, and a `usdfog:` property that no schema defines is an error naming it. USD's own
diagnostics never reach stderr raw: reading runs inside a Tf.DiagnosticTrap and the first one
becomes a SceneError naming the prim being read.
"""

from __future__ import annotations

import contextlib
import math

import numpy as np
from pxr import Sdf, Tf, Usd, UsdGeom, UsdLux, UsdRender, UsdShade, UsdVol

from .. import images, limits, rules, vdb
from ..camera import CONFORM_POLICIES, MAX_SIDE
from ..errors import InputError, SceneError
from ..patterns import KINDS, FitSettings, Pattern
from .. import scene as fitted
from ..scene import DEFAULT_MATERIAL, UP_AXES, Camera, DensityGrid, Light, Material, Medium, Mesh, Scene, Skipped
from . import stage as stage_io

FOG_CONTAINER = "usdfog:fogContainer"   # usd/materialx.py's box: the medium in renderers' terms
FOG_API = "FogMediumAPI"
FOG_PROPERTIES = {  # name: (low, high) of the valid range; the fitted ones are scene.FITTED's
    fitted.EXTINCTION.name: (0.0, math.inf),
    fitted.ALBEDO.name: (0.0, 1.0),
    fitted.AMBIENT.name: (0.0, math.inf),
    fitted.HEIGHT_FALLOFF.name: (0.0, math.inf),
    "usdfog:height:origin": (-np.finfo(np.float32).max, np.finfo(np.float32).max),
}
FOG_SCATTERING = fitted.FOG_SCATTERING.name     # the transport the values are for (scene.SCATTERING)
SPHERE_SEGMENTS = (48, 24)      # longitude x latitude of tessellated Sphere gprims
CYLINDER_SEGMENTS = 48

_F = Sdf.ValueTypeNames
# The lights usdfog renders, by schema (the first that matches); usdfog/emitters.py samples the area
# lights and the dome.
_LIGHT_KINDS = ((UsdLux.SphereLight, "sphere"), (UsdLux.DistantLight, "distant"), (UsdLux.RectLight, "rect"),
                (UsdLux.DiskLight, "disk"), (UsdLux.CylinderLight, "cylinder"), (UsdLux.DomeLight, "dome"),
                (UsdLux.DomeLight_1, "dome"))
SUPPORTED_LIGHTS = ", ".join(dict.fromkeys(schema.__name__.split("_")[0] for schema, _ in _LIGHT_KINDS))
# Value types of the xformOps, by op type (UsdGeomXformOp's table).
_VEC3 = (_F.Double3, _F.Float3, _F.Half3)
_SCALAR = (_F.Double, _F.Float, _F.Half)
XFORM_OP_TYPES = {
    **{name: _VEC3 for name in ("translate", "scale", "rotateXYZ", "rotateXZY", "rotateYXZ", "rotateYZX",
                                "rotateZXY", "rotateZYX")},
    **{name: _SCALAR for name in ("rotateX", "rotateY", "rotateZ", "translateX", "translateY", "translateZ",
                                  "scaleX", "scaleY", "scaleZ")},
    "orient": (_F.Quatd, _F.Quatf, _F.Quath),
    "transform": (_F.Matrix4d,),
}
# UsdPreviewSurface inputs usdfog reads, with their types (Sdr's, not a prim definition's).
PREVIEW_INPUTS = {"diffuseColor": (_F.Color3f,), "specularColor": (_F.Color3f,), "roughness": (_F.Float,),
                  "metallic": (_F.Float,), "useSpecularWorkflow": (_F.Int,)}
INTERPOLATIONS = ("constant", "uniform", "varying", "vertex", "faceVarying")
_NON_NUMERIC = (str, bool, Sdf.AssetPath)


# -- messages -------------------------------------------------------------------------------------

def _fmt(value) -> str:
    """A value for a message: floats to 7 significant digits, so float32 values print as authored
    (-0.3, not -0.30000001192092896); vectors as (x, y, z); long arrays by their length."""
    if isinstance(value, (bool, np.bool_, str)):
        return str(value)
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    if isinstance(value, (float, np.floating)):
        return f"{float(value):.7g}"
    try:
        array = np.asarray(_plain(value), dtype=np.float64)
    except (TypeError, ValueError):
        return str(value)
    if array.ndim == 0:
        return f"{float(array):.7g}"
    if array.size > 16:
        return f"{array.shape[0]} values"
    if array.ndim == 1:
        return "(" + ", ".join(f"{v:.7g}" for v in array) + ")"
    return "[" + ", ".join(_fmt(row) for row in array) + "]"


def _plain(value):
    """Gf quaternions as (real, i, j, k); everything else as it is (numpy reads Gf and Vt values)."""
    if hasattr(value, "GetReal") and hasattr(value, "GetImaginary"):
        return (value.GetReal(), *value.GetImaginary())
    return value


def _layer_name(layer: Sdf.Layer) -> str:
    return stage_io.named(layer.realPath or layer.identifier)


def _diagnostic(trap) -> str | None:
    """The first error or warning a Tf.DiagnosticTrap caught since the last call, as one line."""
    found = list(trap.GetErrors()) + list(trap.GetWarnings())
    trap.Clear()
    if not found:
        return None
    return stage_io.one_line(getattr(found[0], "commentary", "") or found[0]) or "USD reported an error"


# -- the typed getter -------------------------------------------------------------------------------

def _float32(array: np.ndarray, where: str, what: str) -> np.ndarray:
    """`array` as the renderer's 32-bit floats, or a SceneError when it does not fit them (a cast
    would print numpy's overflow warning and give inf)."""
    with np.errstate(over="ignore", invalid="ignore"):
        out = np.asarray(array).astype(np.float32)
    if not np.isfinite(out).all():
        raise SceneError(f"{where}: {what} out of the 32-bit float range (|value| > {np.finfo(np.float32).max:.4g})")
    return out


def _schema_type(attr: Usd.Attribute):
    """The type the prim's definition (its typed and applied schemas) gives the attribute, or None."""
    definition = attr.GetPrim().GetPrimDefinition().GetAttributeDefinition(attr.GetName())
    return definition.GetTypeName() if definition else None


def _type_list(types) -> str:
    names = [str(t) for t in types]
    return names[0] if len(names) == 1 else f"{', '.join(names[:-1])} or {names[-1]}"


def _check_finite(value, where: str, is_array: bool):
    array = np.asarray(_plain(value), dtype=np.float64)
    bad = ~np.isfinite(array)
    if not bad.any():
        return
    if is_array and array.ndim >= 1:
        i = int(np.argwhere(bad)[0][0])
        raise SceneError(f"{where}: element {i}, {_fmt(array[i])}, is not finite")
    raise SceneError(f"{where}: {_fmt(array)} is not finite")


def _read(attr: Usd.Attribute, time: Usd.TimeCode, types=None, *, required: bool = False, where: str | None = None):
    """`attr`'s value at `time`, or None when it has none (or the attribute does not exist).

    Strict: every authored opinion (in every layer) must be an attribute of one of `types` (default:
    the schema's type; role-free, so a float3 serves for a color3f), a numeric value must be finite,
    and a token must be one of the schema's allowedTokens. Errors name the attribute and the layer.
    """
    where = where or str(attr.GetPath()) if attr else where
    if not attr:
        if required:
            raise SceneError(f"{where}: has no value")
        return None
    if types is None:
        schema = _schema_type(attr)
        types = (schema,) if schema else None
    wanted = {t.type for t in types} if types else None
    for spec in attr.GetPropertyStack(time):
        type_name = getattr(spec, "typeName", None)
        if type_name is None:
            raise SceneError(f"{where}: is a relationship in {_layer_name(spec.layer)}; it must be an attribute")
        if wanted is not None and type_name.type not in wanted:
            raise SceneError(f"{where}: must be {_type_list(types)}, is {type_name} in {_layer_name(spec.layer)}")
    value = attr.Get(time)
    if value is None:
        if required:
            raise SceneError(f"{where}: has no value (blocked, or no opinion and no fallback)")
        return None
    # The value itself must be of the type too: usda takes `float x = </Path>` under a float.
    if types and not any(isinstance(value, type(t.defaultValue)) for t in types):
        raise SceneError(f"{where}: must be {_type_list(types)}, holds a {type(value).__name__} "
                         f"({stage_io.one_line(value)[:60]})")
    if not isinstance(value, _NON_NUMERIC) and not _is_text(value):
        try:
            _check_finite(value, where, bool(types) and types[0].isArray)
        except (TypeError, ValueError):
            pass   # not numbers (tokens, paths): nothing to check
    if isinstance(value, str) and not isinstance(value, bool):
        allowed = attr.GetMetadata("allowedTokens")
        if allowed and attr.GetTypeName().type == _F.Token.type and value not in allowed:
            raise SceneError(f"{where}: {value!r} is not one of {', '.join(allowed)}")
    return value


def _is_text(value) -> bool:
    """Token and string arrays (xformOpOrder, ...)."""
    try:
        return len(value) > 0 and isinstance(value[0], str)
    except TypeError:
        return False


def _prim_path(path: str) -> Sdf.Path | None:
    """An absolute prim path, or None for anything else (a relative path, a property path, junk)."""
    if not Sdf.Path.IsValidPathString(path):
        return None
    p = Sdf.Path(path)
    return p if p.IsAbsolutePath() and p.IsPrimPath() else None


def _check_namespace(prim: Usd.Prim, namespace: str, kind: str, allowed):
    """Every authored property in `namespace` is one `allowed` names, authored in every layer as the
    definition's kind of property (attribute or relationship)."""
    definition = prim.GetPrimDefinition()
    where = str(prim.GetPath())
    for prop in prim.GetAuthoredProperties():
        name = prop.GetName()
        if not name.startswith(namespace):
            continue
        if name not in allowed:
            raise SceneError(f"{where}.{name}: not a {kind} property ({', '.join(sorted(allowed))})")
        want_rel = definition.GetSpecType(name) == Sdf.SpecTypeRelationship
        for spec in prop.GetPropertyStack(Usd.TimeCode.Default()):
            if isinstance(spec, Sdf.RelationshipSpec) != want_rel:
                if want_rel:
                    raise SceneError(f"{where}.{name}: must be a relationship (rel {name} = </Path>), is an "
                                     f"attribute in {_layer_name(spec.layer)}")
                raise SceneError(f"{where}.{name}: must be an attribute, is a relationship in {_layer_name(spec.layer)}")


def read_scene(path, *, layers=(), camera: str | None = None, time: float | None = None,
               colour: images.Colour = images.DEFAULT) -> Scene:
    """Open `path` (with `layers` composed over it in a session layer) and read its scene."""
    return read_stage(stage_io.open_stage(path, layers), camera=camera, time=time, colour=colour)


def read_time(stage: Usd.Stage, time: float | None) -> float | None:
    """The time code every command reads `stage` at (frames.TIME_RULE): `time`, else the stage's start
    time code where it authors a time range, else None (the Default time)."""
    if time is None and stage.HasAuthoredTimeCodeRange():
        return stage.GetStartTimeCode()
    return time


def read_stage(stage: Usd.Stage, *, camera: str | None = None, time: float | None = None,
               colour: images.Colour = images.DEFAULT) -> Scene:
    """The scene at `time`, or where none is given at the time the one rule picks (read_time).
    `colour` is the request's colour choice (--ocio-config): lights' UsdColorSpaceAPI colour spaces
    are found and converted in its config."""
    time = read_time(stage, time)
    reader = _Reader(stage, Usd.TimeCode(time) if time is not None else Usd.TimeCode.Default(), colour)
    with stage_io.quiet() as trap:
        reader.trap = trap
        return reader.scene(camera, time)


class _Reader:
    def __init__(self, stage: Usd.Stage, time: Usd.TimeCode, colour: images.Colour):
        self.stage, self.time, self.colour = stage, time, colour
        self.trap = None
        self.xforms = UsdGeom.XformCache(time)
        self.checked_xforms: set = set()
        self.skipped: list[Skipped] = []
        self.approximated: list[Skipped] = []
        self.colour_spaces = Usd.ColorSpaceHashCache()
        self.cameras, self.lights, self.meshes, self.volumes = [], [], [], []

    @property
    def root(self) -> str:
        return stage_io.named(self.stage.GetRootLayer().identifier)

    def skip(self, prim, reason: str, changes_image: bool = False):
        self.skipped.append(Skipped(str(prim.GetPath()), reason, changes_image))

    def get(self, attr: Usd.Attribute, what: str | None = None, types=None, required: bool = False):
        """An attribute's value at the read time, typed and checked (`_read`)."""
        return _read(attr, self.time, types, required=required, where=what)

    def number(self, attr, types=None) -> float:
        return float(self.get(attr, types=types, required=True))

    def vector(self, attr, types=None) -> tuple[float, ...]:
        return tuple(float(c) for c in self.get(attr, types=types, required=True))

    @contextlib.contextmanager
    def reading(self, where: str):
        """Turn what USD says while `where` is read (a trapped diagnostic, a Tf.ErrorException) into
        a SceneError naming it."""
        try:
            yield
        except Tf.ErrorException as exc:
            raise SceneError(f"{where}: {stage_io._first_line(exc)}") from None
        if self.trap is not None:
            problem = _diagnostic(self.trap)
            if problem:
                raise SceneError(f"{where}: {problem}")

    # -- transforms ----------------------------------------------------------------------------------

    def _check_xform_ops(self, prim):
        """The xformOps of `prim` and its ancestors, typed and finite, before USD combines them (USD
        would print a coding error and use the identity)."""
        chain = []
        p = prim
        while p and not p.IsPseudoRoot() and p.GetPath() not in self.checked_xforms:
            chain.append(p)
            p = p.GetParent()
        for p in chain:
            self.checked_xforms.add(p.GetPath())
            if not p.IsA(UsdGeom.Xformable):
                continue
            where = str(p.GetPath())
            order = self.get(UsdGeom.Xformable(p).GetXformOpOrderAttr()) or []
            for name in order:
                name = str(name)
                if name == "!resetXformStack!":
                    continue
                op_name = name[len("!invert!"):] if name.startswith("!invert!") else name
                parts = op_name.split(":")
                if len(parts) < 2 or parts[0] != "xformOp" or parts[1] not in XFORM_OP_TYPES:
                    raise SceneError(f"{where}.xformOpOrder: {name!r} is not an xformOp "
                                     "(xformOp:<type>[:suffix], e.g. xformOp:translate, xformOp:rotateXYZ)")
                attr = p.GetAttribute(op_name)
                if not attr or not attr.HasValue():
                    raise SceneError(f"{where}.xformOpOrder: names {op_name}, which has no value")
                self.get(attr, types=XFORM_OP_TYPES[parts[1]], required=True)

    def world_from(self, prim) -> np.ndarray:
        where = str(prim.GetPath())
        self._check_xform_ops(prim)
        with self.reading(where):
            m = np.array(self.xforms.GetLocalToWorldTransform(prim)).T
        if not np.isfinite(m).all():
            raise SceneError(f"{where}: its world transform is not finite")
        return m

    # -- traversal ---------------------------------------------------------------------------------

    def scene(self, camera_path: str | None, time: float | None) -> Scene:
        with self.reading(self.root):
            self._traverse()
        lights = self._each(self.lights, self._light)
        if not lights:
            raise SceneError(f"{self.root}: no supported light (usdfog renders {SUPPORTED_LIGHTS})")
        camera = self._camera(camera_path)
        meshes = self._each(self.meshes, self._mesh)
        medium = self._medium()
        with self.reading(self.root):
            meters_per_unit = UsdGeom.GetStageMetersPerUnit(self.stage)
            up_axis = str(UsdGeom.GetStageUpAxis(self.stage))
        if not (math.isfinite(meters_per_unit) and meters_per_unit > 0):
            raise SceneError(f"{self.root}: metersPerUnit must be > 0 (is {_fmt(meters_per_unit)})")
        return Scene(
            source=self.root, time=time, camera=camera, lights=tuple(lights), meshes=tuple(meshes),
            medium=medium, skipped=tuple(self.skipped), approximated=tuple(self.approximated),
            meters_per_unit=meters_per_unit, up_axis=up_axis)

    def _each(self, prims, read) -> list:
        """`read(prim)` of each prim that reads as something (None: skipped), its errors naming it."""
        records = []
        for prim in prims:
            with self.reading(str(prim.GetPath())):
                record = read(prim)
            if record is not None:
                records.append(record)
        return records

    def _traverse(self):
        it = iter(Usd.PrimRange.Stage(self.stage, Usd.TraverseInstanceProxies(Usd.PrimDefaultPredicate)))
        for prim in it:
            if FOG_API in prim.GetAppliedSchemas() and not prim.IsA(UsdVol.Volume):
                raise SceneError(f"{prim.GetPath()}: {FOG_API} applies to a UsdVol Volume, not a "
                                 f"{prim.GetTypeName() or 'typeless prim'}")
            if prim.IsA(UsdGeom.Camera):
                self.cameras.append(prim)
                continue
            if prim.IsA(UsdGeom.Imageable):
                imageable = UsdGeom.Imageable(prim)
                if self.get(imageable.GetVisibilityAttr()) == UsdGeom.Tokens.invisible:
                    self.skip(prim, "invisible")
                    it.PruneChildren()
                    continue
                purpose = self.get(imageable.GetPurposeAttr())
                if purpose in (UsdGeom.Tokens.guide, UsdGeom.Tokens.proxy):
                    self.skip(prim, f"purpose {purpose}")
                    it.PruneChildren()
                    continue
            if prim.HasAPI(UsdLux.LightAPI):
                self.lights.append(prim)
            elif prim.IsA(UsdGeom.PointInstancer):
                self.skip(prim, "PointInstancer is not supported: its prototypes are not rendered", changes_image=True)
                it.PruneChildren()
            elif self.get(prim.GetAttribute(FOG_CONTAINER), types=(_F.Bool,)) is True:
                self.skip(prim, "the fog medium for other renderers (a box with a MaterialX volume material), "
                                "not a surface")
            elif prim.IsA(UsdGeom.Mesh) or prim.IsA(UsdGeom.Cube) or prim.IsA(UsdGeom.Sphere) \
                    or prim.IsA(UsdGeom.Cylinder):
                self.meshes.append(prim)
            elif prim.IsA(UsdGeom.Gprim) and not prim.IsA(UsdVol.Volume):
                self.skip(prim, f"{prim.GetTypeName()} is not supported geometry (Mesh, Cube, Sphere, Cylinder)", changes_image=True)
            elif prim.GetTypeName() and prim.GetPrimTypeInfo().GetSchemaType() == Tf.Type.Unknown:
                self.skip(prim, f"unknown prim type {prim.GetTypeName()!r}: not read")
            if prim.IsA(UsdVol.Volume):
                self.volumes.append(prim)

    # -- camera --------------------------------------------------------------------------------------

    def _camera(self, path: str | None) -> Camera:
        if path is not None:
            sdf_path = _prim_path(path)
            prim = self.stage.GetPrimAtPath(sdf_path) if sdf_path else None
            if not prim:
                raise SceneError(f"--camera {path}: no such prim")
            if not prim.IsA(UsdGeom.Camera):
                raise SceneError(f"--camera {path}: is a {prim.GetTypeName() or 'typeless prim'}, not a Camera")
        elif not self.cameras:
            raise SceneError(f"{self.root}: no camera")
        elif len(self.cameras) > 1:
            names = ", ".join(str(p.GetPath()) for p in self.cameras)
            raise SceneError(f"{names}: several cameras in {self.root}; choose one with --camera")
        else:
            prim = self.cameras[0]
        where = str(prim.GetPath())
        with self.reading(where):
            return self._read_camera(prim, where)

    def _read_camera(self, prim, where: str) -> Camera:
        cam = UsdGeom.Camera(prim)
        lens = {}
        for name, attr in (("focalLength", cam.GetFocalLengthAttr()),
                           ("horizontalAperture", cam.GetHorizontalApertureAttr()),
                           ("verticalAperture", cam.GetVerticalApertureAttr())):
            lens[name] = self.number(attr)
            if lens[name] <= 0:
                raise SceneError(f"{where}.{name}: must be > 0 (is {_fmt(lens[name])})")
        near, far = self.vector(cam.GetClippingRangeAttr())
        if not 0 < near < far:
            raise SceneError(f"{where}.clippingRange: needs 0 < near < far (is {_fmt(near)}, {_fmt(far)})")
        projection = str(self.get(cam.GetProjectionAttr(), required=True))
        m = self.world_from(prim)
        # Rays want a rigid frame: drop the scale a camera's transform may carry.
        norms = np.linalg.norm(m[:3, :3], axis=0)
        if not (norms > 1e-12).all():
            raise SceneError(f"{where}: its transform is singular (a zero scale)")
        m[:3, :3] /= norms
        _float32(m, where, "transform")
        return Camera(
            path=where, world_from_camera=m,
            projection="orthographic" if projection == UsdGeom.Tokens.orthographic else "perspective",
            focal_length=lens["focalLength"], horizontal_aperture=lens["horizontalAperture"],
            vertical_aperture=lens["verticalAperture"],
            horizontal_aperture_offset=self.number(cam.GetHorizontalApertureOffsetAttr()),
            vertical_aperture_offset=self.number(cam.GetVerticalApertureOffsetAttr()),
            clipping_range=(near, far), conform_policy=self._conform_policy(),
            render_resolution=self._render_resolution())

    def _render_settings(self) -> UsdRender.Settings | None:
        """The stage's RenderSettings: the prim its renderSettingsPrimPath names, else the only one
        under /Render (where UsdRender puts them)."""
        settings = UsdRender.Settings.GetStageRenderSettings(self.stage)
        if settings:
            return settings
        render = self.stage.GetPrimAtPath("/Render")
        found = [p for p in Usd.PrimRange(render) if p.IsA(UsdRender.Settings)] if render else []
        return UsdRender.Settings(found[0]) if len(found) == 1 else None

    def _render_resolution(self) -> tuple[int, int] | None:
        settings = self._render_settings()
        attr = settings.GetResolutionAttr() if settings else None
        if not attr or not attr.HasAuthoredValue():
            return None
        width, height = (int(v) for v in self.get(attr))
        if width < 1 or height < 1:
            raise SceneError(f"{attr.GetPath()}: needs a positive width and height (is {width}x{height})")
        _check_side(str(attr.GetPath()), (width, height))
        return width, height

    def _conform_policy(self) -> str:
        settings = self._render_settings()
        if settings:
            attr = settings.GetAspectRatioConformPolicyAttr()
            policy = self.get(attr)
            if policy:
                if str(policy) not in CONFORM_POLICIES:
                    raise SceneError(f"{attr.GetPath()}: {str(policy)!r} is not one of {', '.join(CONFORM_POLICIES)}")
                return str(policy)
        return "expandAperture"

    # -- lights --------------------------------------------------------------------------------------

    def _light(self, prim) -> Light | None:
        where = str(prim.GetPath())
        kind = next((k for schema, k in _LIGHT_KINDS if prim.IsA(schema)), None)
        if kind is None:
            self.skip(prim, f"{prim.GetTypeName() or 'MeshLightAPI'} light is not supported ({SUPPORTED_LIGHTS})",
                      changes_image=True)
            return None
        if kind == "dome" and self.get(prim.GetAttribute("inputs:texture:file")):
            self.skip(prim, "DomeLight with inputs:texture:file is not supported (a dome of uniform colour is)",
                      changes_image=True)
            return None
        api = UsdLux.LightAPI(prim)
        intensity = self.number(api.GetIntensityAttr())
        exposure = self.number(api.GetExposureAttr())
        color = self.vector(api.GetColorAttr())
        if intensity < 0:
            raise SceneError(f"{where}.inputs:intensity: must be >= 0 (is {_fmt(intensity)})")
        if min(color) < 0:
            raise SceneError(f"{where}.inputs:color: components must be >= 0 (is {_fmt(color)})")
        temperature_rgb = (1.0, 1.0, 1.0)
        if self.get(api.GetEnableColorTemperatureAttr()):
            kelvin = self.number(api.GetColorTemperatureAttr())
            if kelvin <= 0:
                raise SceneError(f"{where}.inputs:colorTemperature: must be > 0 kelvin (is {_fmt(kelvin)})")
            # The spec normalises 6500 K to white; pxr's blackbody table does not (USD.md 1).
            rgb = np.array(UsdLux.BlackbodyTemperatureAsRgb(kelvin)) / np.array(UsdLux.BlackbodyTemperatureAsRgb(6500.0))
            temperature_rgb = tuple(float(c) for c in rgb)
        normalize = bool(self.get(api.GetNormalizeAttr()))
        world = self.world_from(prim)
        axis = -world[:3, 2]
        length = np.linalg.norm(axis)
        if not length > 1e-12:
            raise SceneError(f"{where}: its transform is singular (no direction for the light's -Z)")
        axis = axis / length
        shape = self._light_shape(prim, kind, world, normalize)
        if shape is None:
            return None
        # 2^exposure must be a number at all (Python's floats stop at 2^1024); an emission past what
        # the renderer's 32-bit floats hold renders non-finite, which the renderer reports (exit 6).
        if exposure >= 1024:
            raise SceneError(f"{where}.inputs:exposure: 2^{_fmt(exposure)} overflows (must be < 1024)")
        shaping = {}
        if prim.HasAPI(UsdLux.ShapingAPI):
            api_s = UsdLux.ShapingAPI(prim)
            shaping = dict(
                shaping=True,
                cone_angle=self.number(api_s.GetShapingConeAngleAttr()),
                cone_softness=self.number(api_s.GetShapingConeSoftnessAttr()),
                focus=max(self.number(api_s.GetShapingFocusAttr()), 0.0),
                focus_tint=self.vector(api_s.GetShapingFocusTintAttr()))
            if self.get(api_s.GetShapingIesFileAttr()):
                self.skip(prim, "inputs:shaping:ies:file is not supported; the cone and focus are used")
        _float32(world[:3, 3], where, "position")
        self._links(prim, api)
        color, color_space = self._light_colour(prim, api, color)
        return Light(path=where, kind=kind, position=world[:3, 3].copy(), axis=axis, intensity=intensity,
                     exposure=exposure, color=color, temperature_rgb=temperature_rgb, color_space=color_space,
                     **shape, **shaping)

    def _links(self, prim, api):
        """Light linking and shadow linking are not rendered: a light lights, and every object shadows,
        everything. A collection that says otherwise (anything authored but includeRoot = true) is
        warned about, named."""
        for collection, what in ((api.GetLightLinkCollectionAPI(), "the light illuminates only what it includes"),
                                 (api.GetShadowLinkCollectionAPI(), "only what it includes casts the light's shadows")):
            include_root = collection.GetIncludeRootAttr()
            expression = collection.GetMembershipExpressionAttr()
            authored = (collection.GetIncludesRel().GetTargets() or collection.GetExcludesRel().GetTargets()
                        or (include_root.HasAuthoredValue() and not include_root.Get())
                        or (expression.HasAuthoredValue() and str(expression.Get() or "")))
            if authored:
                self.approximated.append(Skipped(
                    f"{prim.GetPath()}.collection:{collection.GetName()}",
                    f"{what}; usdfog renders neither light nor shadow linking: as if it included everything",
                    True))

    def _light_colour(self, prim, api, color) -> tuple[tuple[float, float, float], str | None]:
        """inputs:color in the rendering colour space: converted through the OCIO config from the
        colour space UsdColorSpaceAPI gives it (the attribute's, else the nearest ancestor's
        colorSpace:name), where that is not the rendering one; the config's name of it, or None.
        The config is the request's (self.colour), as every other colour of the command is."""
        attr = api.GetColorAttr()
        name = str(Usd.ColorSpaceAPI.ComputeColorSpaceName(attr, self.colour_spaces) or "")
        if not name:
            return color, None
        space = images.light_colour_space(name, self.colour)
        if space is None:
            config, where = images.config_source(self.colour)
            self.approximated.append(Skipped(
                str(attr.GetPath()), f"its colour space {name!r} (UsdColorSpaceAPI colorSpace:name) is not one "
                f"the OCIO config {config} ({where}) has; read as linear Rec.709", True))
            return color, None
        rendering = images.scene_linear(self.colour)
        if space == rendering:
            return color, None
        return images.convert_rgb(color, space, rendering, self.colour), space

    def _light_shape(self, prim, kind: str, world: np.ndarray, normalize: bool) -> dict | None:
        """The light's size and geometry_factor (scene.Light), per its kind (module docstring); None
        for an area light of no area."""
        if kind == "distant":
            angle = self.number(UsdLux.DistantLight(prim).GetAngleAttr())
            theta_max = min(max(math.radians(angle) / 2, 0.0), math.pi / 2)
            return dict(radius=0.0, geometry_factor=1.0 if normalize or theta_max == 0 else math.pi * math.sin(theta_max) ** 2)
        if kind == "dome":      # DomeLight ignores normalize (UsdLux)
            return dict(radius=0.0, geometry_factor=4.0 * math.pi)
        if kind == "sphere":
            # A uniformly scaled transform scales the sphere; |det|^(1/3) is that scale.
            scale = abs(np.linalg.det(world[:3, :3])) ** (1.0 / 3.0)
            radius = self._size(UsdLux.SphereLight(prim).GetRadiusAttr()) * scale
            return dict(radius=radius, geometry_factor=0.25 if normalize else math.pi * radius * radius)
        x, y, z = (world[:3, k] for k in range(3))
        size = dict(world_from_light=world.copy(), radius=0.0)
        if kind == "rect":
            light = UsdLux.RectLight(prim)
            size.update(width=self._size(light.GetWidthAttr()), height=self._size(light.GetHeightAttr()))
            area = size["width"] * size["height"] * float(np.linalg.norm(np.cross(x, y)))
            if self.get(light.GetTextureFileAttr()):
                self.skip(prim, "inputs:texture:file is not supported; the light emits its colour uniformly",
                          changes_image=True)
        elif kind == "disk":
            size.update(radius=self._size(UsdLux.DiskLight(prim).GetRadiusAttr()))
            area = math.pi * size["radius"] ** 2 * float(np.linalg.norm(np.cross(x, y)))
        else:
            light = UsdLux.CylinderLight(prim)
            size.update(radius=self._size(light.GetRadiusAttr()), length=self._size(light.GetLengthAttr()))
            # the side's area, its circumference as the transform scales the YZ circle
            area = 2.0 * math.pi * size["radius"] * size["length"] * float(np.linalg.norm(x)) * math.sqrt(
                float(np.linalg.norm(np.cross(y, z))))
        if not area > 0:
            self.skip(prim, "the light has no area (its size or its transform is zero)", changes_image=True)
            return None
        return dict(size, area=area, geometry_factor=1.0 if normalize else area)

    # -- geometry ------------------------------------------------------------------------------------

    def _size(self, attr) -> float:
        value = self.number(attr)
        if value < 0:
            raise SceneError(f"{attr.GetPath()}: must be >= 0 (is {_fmt(value)})")
        return value

    def _mesh(self, prim) -> Mesh | None:
        where = str(prim.GetPath())
        if prim.IsA(UsdGeom.Mesh):
            local = self._polygon_mesh(prim)
        elif prim.IsA(UsdGeom.Cube):
            local = _cube(self._size(UsdGeom.Cube(prim).GetSizeAttr()))
        elif prim.IsA(UsdGeom.Sphere):
            local = _sphere(self._size(UsdGeom.Sphere(prim).GetRadiusAttr()))
        else:
            cyl = UsdGeom.Cylinder(prim)
            local = _cylinder(self._size(cyl.GetRadiusAttr()), self._size(cyl.GetHeightAttr()),
                              str(self.get(cyl.GetAxisAttr(), required=True)))
        if local is None:
            return None
        positions, normals = local
        world = self.world_from(prim)
        positions = positions @ world[:3, :3].T + world[:3, 3]
        # Normals go through the cofactor matrix, det * inverse-transpose: defined for a singular
        # transform too (a cube flattened to a plane), and the determinant's sign fixed below.
        a, b, c = world[:3, 0], world[:3, 1], world[:3, 2]
        cofactor = np.stack([np.cross(b, c), np.cross(c, a), np.cross(a, b)], axis=1)
        det = np.linalg.det(world[:3, :3])
        normals = normals @ (cofactor * (-1.0 if det < 0 else 1.0)).T
        normals /= np.maximum(np.linalg.norm(normals, axis=-1, keepdims=True), 1e-30)
        if det < 0:  # a mirroring transform flips the winding
            positions = positions[:, ::-1]
            normals = normals[:, ::-1]
        return Mesh(where, _float32(positions, where, "world-space points"), normals.astype(np.float32),
                    self._material(prim))

    def _polygon_mesh(self, prim):
        where = str(prim.GetPath())
        mesh = UsdGeom.Mesh(prim)
        points = self.get(mesh.GetPointsAttr())
        counts = self.get(mesh.GetFaceVertexCountsAttr())
        indices = self.get(mesh.GetFaceVertexIndicesAttr())
        if points is None or counts is None or indices is None or not len(points) or not len(counts) \
                or not len(indices):
            self.skip(prim, "empty mesh")
            return None
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        counts = np.asarray(counts, dtype=np.int64)
        indices = np.asarray(indices, dtype=np.int64)
        if (counts < 0).any():
            face = int(np.argmax(counts < 0))
            raise SceneError(f"{where}.faceVertexCounts: face {face} has a negative count ({counts[face]})")
        if counts.sum() != len(indices):
            raise SceneError(f"{where}.faceVertexCounts: sum {counts.sum()} != {len(indices)} faceVertexIndices")
        bad = (indices < 0) | (indices >= len(points))
        if bad.any():
            raise SceneError(f"{where}.faceVertexIndices: index {indices[bad][0]} is out of range for "
                             f"{len(points)} points")
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        keep = counts >= 3
        holes = self.get(mesh.GetHoleIndicesAttr())
        if holes is not None and len(holes):
            holes = np.asarray(holes, dtype=np.int64)
            bad = (holes < 0) | (holes >= len(counts))
            if bad.any():
                raise SceneError(f"{where}.holeIndices: face {holes[bad][0]} is out of range for {len(counts)} faces")
            keep[holes] = False
        # Fan triangulation: face f with c corners -> (s, s+k, s+k+1), k = 1..c-2.
        tri_counts = np.where(keep, counts - 2, 0)
        face_of_tri = np.repeat(np.arange(len(counts)), tri_counts)
        k = np.arange(len(face_of_tri)) - np.repeat(np.cumsum(tri_counts) - tri_counts, tri_counts) + 1
        s = starts[face_of_tri]
        corners = np.stack([s, s + k, s + k + 1], axis=1)          # indices into faceVertexIndices
        if self.get(mesh.GetOrientationAttr()) == UsdGeom.Tokens.leftHanded:
            corners = corners[:, ::-1]
        tris = points[indices[corners]]
        normals = self._authored_normals(mesh, points, counts, indices, corners, face_of_tri)
        with np.errstate(invalid="ignore", divide="ignore"):
            if normals is None:
                normals = np.repeat(_face_normals(tris)[:, None, :], 3, axis=1)
            good = np.isfinite(normals).all(axis=(1, 2)) & (np.linalg.norm(
                np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]), axis=1) > 0)
        return tris[good], normals[good]

    def _primvar(self, primvar: UsdGeom.Primvar, types):
        """A primvar's values, flattened through its indices (checked), as float64, or None."""
        values = self.get(primvar.GetAttr(), types=types)
        if values is None:
            return None
        values = np.asarray(values, dtype=np.float64)
        indices_attr = primvar.GetIndicesAttr()
        if indices_attr and indices_attr.HasAuthoredValue():
            indices = self.get(indices_attr, types=(_F.IntArray,))
            if indices is not None:
                indices = np.asarray(indices, dtype=np.int64)
                bad = (indices < 0) | (indices >= len(values))
                if bad.any():
                    raise SceneError(f"{indices_attr.GetPath()}: index {indices[bad][0]} is out of range for "
                                     f"{len(values)} values")
                values = values[indices]
        return values

    def _authored_normals(self, mesh, points, counts, indices, corners, face_of_tri):
        primvar = UsdGeom.PrimvarsAPI(mesh.GetPrim()).GetPrimvar("normals")
        if primvar and primvar.HasAuthoredValue():
            values = self._primvar(primvar, (_F.Normal3fArray, _F.Double3Array))
            interpolation, attr = primvar.GetInterpolation(), primvar.GetAttr()
        elif mesh.GetNormalsAttr().HasAuthoredValue():
            attr = mesh.GetNormalsAttr()
            values, interpolation = self.get(attr), mesh.GetNormalsInterpolation()
        else:
            return None
        if values is None:
            return None
        values = np.asarray(values, dtype=np.float64).reshape(-1, 3)
        needs = {"vertex": len(points), "varying": len(points), "faceVarying": len(indices),
                 "uniform": len(counts), "constant": 1}
        if interpolation not in needs:
            raise SceneError(f"{attr.GetPath()}: interpolation {interpolation!r} is not one of {', '.join(INTERPOLATIONS)}")
        if len(values) != needs[interpolation]:
            raise SceneError(f"{attr.GetPath()}: {len(values)} {interpolation} normals do not fit the mesh "
                             f"(it needs {needs[interpolation]})")
        if interpolation in (UsdGeom.Tokens.vertex, UsdGeom.Tokens.varying):
            n = values[indices[corners]]
        elif interpolation == UsdGeom.Tokens.faceVarying:
            n = values[corners]
        elif interpolation == UsdGeom.Tokens.uniform:
            n = np.repeat(values[face_of_tri][:, None, :], 3, axis=1)
        else:
            n = np.broadcast_to(values[0], corners.shape + (3,)).copy()
        return n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-30)

    def _material(self, prim) -> Material:
        where = str(prim.GetPath())
        material, _ = UsdShade.MaterialBindingAPI(prim).ComputeBoundMaterial()
        if material:
            shader = material.ComputeSurfaceSource()[0]
            if shader and self.get(shader.GetIdAttr()) == "UsdPreviewSurface":
                return self._preview_surface(shader)
            if shader:
                self.skip(prim, f"material {material.GetPath()}: surface {shader.GetPath()} is not a "
                                "UsdPreviewSurface; using displayColor or the default")
        color = UsdGeom.Gprim(prim).GetDisplayColorPrimvar()
        if color and color.HasAuthoredValue():
            values = self._primvar(color, (_F.Color3fArray,))
            if values is not None and len(values):
                kd = values.reshape(-1, 3).mean(axis=0)
                if kd.min() < 0:
                    raise SceneError(f"{where}.primvars:displayColor: components must be >= 0 (is {_fmt(kd)})")
                return Material(where, tuple(float(c) for c in kd), (0.0, 0.0, 0.0), 1.0, "displayColor")
        return DEFAULT_MATERIAL

    def _preview_surface(self, shader: UsdShade.Shader) -> Material:
        def value(name, fallback):
            inp = shader.GetInput(name)
            if not inp:
                return fallback
            for attr in inp.GetValueProducingAttributes():
                if UsdShade.Output.IsOutput(attr):
                    self.skip(shader.GetPrim(), f"inputs:{name} is connected to {attr.GetPath()}; "
                              "textures are not supported, using the fallback")
                    return fallback
                v = self.get(attr, types=PREVIEW_INPUTS[name])
                return fallback if v is None else v
            return fallback

        where = str(shader.GetPath())
        diffuse = np.array(value("diffuseColor", (0.18, 0.18, 0.18)), dtype=np.float64)
        roughness = min(max(float(value("roughness", 0.5)), 0.0), 1.0)
        if int(value("useSpecularWorkflow", 0)):
            specular = np.array(value("specularColor", (0.0, 0.0, 0.0)), dtype=np.float64)
            if specular.min() < 0:
                raise SceneError(f"{where}.inputs:specularColor: components must be >= 0 (is {_fmt(specular)})")
            kd, ks = diffuse, specular
        else:
            metallic = min(max(float(value("metallic", 0.0)), 0.0), 1.0)
            kd, ks = diffuse * (1.0 - metallic), 0.04 + (diffuse - 0.04) * metallic
        if diffuse.min() < 0:
            raise SceneError(f"{where}.inputs:diffuseColor: components must be >= 0 (is {_fmt(diffuse)})")
        alpha = max(roughness * roughness, 1e-2)
        return Material(where, tuple(map(float, kd)), tuple(map(float, ks)), alpha, "UsdPreviewSurface")

    # -- medium --------------------------------------------------------------------------------------

    def _medium(self) -> Medium | None:
        fog = []
        for prim in self.volumes:
            if FOG_API in prim.GetAppliedSchemas():
                fog.append(prim)
                continue
            ours = [p.GetName() for p in prim.GetAuthoredProperties() if p.GetName().startswith("usdfog:")]
            if ours:
                raise SceneError(f"{prim.GetPath()}.{ours[0]}: the Volume does not apply {FOG_API} "
                                 f"(prepend apiSchemas = [\"{FOG_API}\"])")
            grid = _density_field(prim)
            if grid is not None:
                self.skip(prim, f"Volume without {FOG_API} whose density is the field {grid}: not a fog medium "
                                f"(apply {FOG_API} to render its grid)", changes_image=True)
                continue
            self.skip(prim, f"Volume without {FOG_API}: not a fog medium")
        if not fog:
            return None
        if len(fog) > 1:
            raise SceneError(f"{', '.join(str(p.GetPath()) for p in fog)}: several fog Volumes; "
                             "usdfog renders one homogeneous medium")
        prim = fog[0]
        where = str(prim.GetPath())
        with self.reading(where):
            _check_namespace(prim, "usdfog:", FOG_API, (*FOG_PROPERTIES, FOG_SCATTERING, DENSITY_SCALE))
            scattering = str(self.get(prim.GetAttribute(FOG_SCATTERING), required=True))   # allowedTokens checked
            values = {}
            for name, (low, high) in {**FOG_PROPERTIES, DENSITY_SCALE: (0.0, math.inf)}.items():
                value = self.number(prim.GetAttribute(name))
                if not low <= value <= high:
                    raise SceneError(f"{where}.{name}: {_fmt(value)} is outside [{low:g}, {high:g}]")
                values[name] = value
        grid = self._density_grid(prim)
        if grid is not None:
            return self._grid_medium(prim, grid, values, scattering)
        if prim.GetAttribute(DENSITY_SCALE).HasAuthoredValue():
            raise SceneError(f"{where}.{DENSITY_SCALE}: scales a density grid, and the Volume has none "
                             f"({DENSITY_FIELD}); uniform and height fog take usdfog:extinction")
        with self.reading(where):
            extent_attr = UsdGeom.Boundable(prim).GetExtentAttr()
            if not extent_attr.HasAuthoredValue():
                raise SceneError(f"{where}: fog Volume has no authored extent (the fog box)")
            extent = np.asarray(self.get(extent_attr, required=True), dtype=np.float64)
            if extent.shape != (2, 3) or not (extent[0] < extent[1]).all():
                raise SceneError(f"{where}.extent: needs [min, max] with min < max on every axis (is {_fmt(extent)})")
            world = self.world_from(prim)
        if abs(np.linalg.det(world[:3, :3])) < 1e-12:
            raise SceneError(f"{where}: the fog Volume's transform is singular")
        _float32(world, where, "transform")
        _float32(extent, where + ".extent", "the fog box")
        falloff = values[fitted.HEIGHT_FALLOFF.name]
        if falloff > 0 and scattering == "multiple":
            # usdfog/indirect/ traces multiple scattering in uniform fog only (for now).
            raise SceneError(f"{where}.{FOG_SCATTERING}: multiple scattering is not rendered in height fog "
                             f"(usdfog:height:falloff {_fmt(falloff)}); use single")
        return Medium(where, values[fitted.EXTINCTION.name], values[fitted.ALBEDO.name], values[fitted.AMBIENT.name],
                      world, extent[0].copy(), extent[1].copy(), scattering,
                      height_falloff=falloff if math.isfinite(falloff) else 0.0,
                      height_origin=values["usdfog:height:origin"],
                      up=UP_AXES.get(str(UsdGeom.GetStageUpAxis(self.stage)), UP_AXES["Y"]))


    def _density_grid(self, prim) -> DensityGrid | None:
        """The fog Volume's `field:density` as a DensityGrid (an OpenVDBAsset, read by usdfog/vdb.py),
        None where it names no field. Every error names the field prim and attribute, or the file."""
        where = f"{prim.GetPath()}.{DENSITY_FIELD}"
        with self.reading(where):
            paths = UsdVol.Volume(prim).GetFieldPaths()
        if "density" not in paths:
            return None
        path = paths["density"]
        field = self.stage.GetPrimAtPath(path)
        if not field:
            raise SceneError(f"{where}: target {path} is not a prim of the stage")
        if not field.IsA(UsdVol.OpenVDBAsset):
            raise SceneError(f"{where}: the field {path} is a {field.GetTypeName() or 'typeless prim'}; usdfog reads "
                             "density grids from an OpenVDBAsset")
        asset_api = UsdVol.OpenVDBAsset(field)
        at = str(path)
        with self.reading(at):
            asset = self.get(asset_api.GetFilePathAttr())
            name = self.get(asset_api.GetFieldNameAttr())
            index_attr = asset_api.GetFieldIndexAttr()
            index = int(self.get(index_attr)) if index_attr.HasAuthoredValue() else 0
        if asset is None or not asset.path:
            raise SceneError(f"{at}.filePath: no file named (the OpenVDB file of {where})")
        if not name:
            raise SceneError(f"{at}.fieldName: no grid named (the grid of the OpenVDB file {asset.path})")
        if index < 0:
            raise SceneError(f"{at}.fieldIndex: must be >= 0 (is {index})")
        file = asset.resolvedPath or _anchor(asset_api.GetFilePathAttr(), asset.path)
        try:
            read = vdb.read(file, str(name), index)
        except vdb.GridError as exc:
            if exc.kind in ("missing", "unreadable"):
                raise InputError(f"{file}: {exc} (the OpenVDB file of {at}.filePath)") from None
            if exc.kind == "no-reader":
                # the refusal before a reader was found here (README, "Fog"), with the reason
                raise SceneError(f"{where}: density grids are not read ({path} ({field.GetTypeName()})): "
                                 f"{exc}") from None
            attr = "fieldIndex" if exc.kind == "no-grid" and index else "fieldName"
            raise SceneError(f"{at}.{attr}: {file}: {exc}") from None
        values = read.values
        if not np.isfinite(values).all():
            raise SceneError(f"{at}.fieldName: {file}: the grid \"{name}\" has non-finite values")
        if values.min() < 0:
            raise SceneError(f"{at}.fieldName: {file}: the grid \"{name}\" has negative densities "
                             f"(least {_fmt(float(values.min()))})")
        return DensityGrid(at, file, str(name), index, values, read.index_min, read.local_from_index)

    def _grid_medium(self, prim, grid: DensityGrid, values: dict, scattering: str) -> Medium:
        """A density grid's fog: sigma_t = usdfog:density:scale * the grid, in the grid's voxels (its
        index box under the Volume's transform times the grid's); usdfog:extinction and the height
        fog's attributes do not apply, so an authored one is an error naming it."""
        where = str(prim.GetPath())
        for name in (fitted.EXTINCTION.name, fitted.HEIGHT_FALLOFF.name, "usdfog:height:origin"):
            if prim.GetAttribute(name).HasAuthoredValue():
                raise SceneError(f"{where}.{name}: does not apply to a density grid's fog ({DENSITY_FIELD} "
                                 f"{grid.path}); its extinction is {DENSITY_SCALE} times the grid")
        if scattering == "multiple":
            # usdfog/indirect/ traces multiple scattering in uniform fog only (for now).
            raise SceneError(f"{where}.{FOG_SCATTERING}: multiple scattering is not rendered in a density grid's "
                             f"fog ({DENSITY_FIELD} {grid.path}); use single")
        with self.reading(where):
            world = self.world_from(prim) @ grid.local_from_index
        if abs(np.linalg.det(world[:3, :3])) < 1e-12:
            raise SceneError(f"{where}: the fog Volume's transform times the grid's ({grid.path}) is singular")
        _float32(world, where, "transform")
        lo, hi = grid.box
        return Medium(where, values[DENSITY_SCALE], values[fitted.ALBEDO.name], values[fitted.AMBIENT.name],
                      world, lo, hi, scattering,
                      up=UP_AXES.get(str(UsdGeom.GetStageUpAxis(self.stage)), UP_AXES["Y"]), grid=grid)


DENSITY_FIELD = "field:density"     # UsdVol.Volume's field relationship for the density
DENSITY_SCALE = fitted.DENSITY_SCALE.name   # a density grid's sigma_t = scale * the grid


def _density_field(prim) -> str | None:
    """The field a Volume names as its density ("<path> (<its type>)"), or None where it names none."""
    path = UsdVol.Volume(prim).GetFieldPath("density")
    if not path:
        return None
    target = prim.GetStage().GetPrimAtPath(path)
    kind = target.GetTypeName() if target else "no prim"
    return f"{path} ({kind})"


# -- tessellation of implicit gprims (local space, outward normals, counter-clockwise) --------------

def _face_normals(tris: np.ndarray) -> np.ndarray:
    n = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
    return n / np.linalg.norm(n, axis=1, keepdims=True)


def _cube(size: float):
    h = size / 2
    tris, normals = [], []
    for axis in range(3):
        for sign in (-1.0, 1.0):
            u, v = (axis + 1) % 3, (axis + 2) % 3
            quad = []
            for a, b in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
                p = np.zeros(3)
                p[axis], p[u], p[v] = sign * h, a * h, b * h * sign
                quad.append(p)
            tris += [[quad[0], quad[1], quad[2]], [quad[0], quad[2], quad[3]]]
            normal = np.zeros(3)
            normal[axis] = sign
            normals += [[normal] * 3] * 2
    return np.array(tris), np.array(normals)


def _sphere(radius: float):
    nu, nv = SPHERE_SEGMENTS
    theta = np.linspace(0, np.pi, nv + 1)
    phi = np.linspace(0, 2 * np.pi, nu + 1)
    grid = np.stack([np.sin(theta)[:, None] * np.cos(phi), np.cos(theta)[:, None] * np.ones_like(phi),
                     -np.sin(theta)[:, None] * np.sin(phi)], axis=-1)  # unit normals, Y up
    quads = []
    for i in range(nv):
        for j in range(nu):
            a, b, c, d = grid[i, j], grid[i + 1, j], grid[i + 1, j + 1], grid[i, j + 1]
            if i > 0:
                quads.append([a, b, d])
            if i < nv - 1:
                quads.append([b, c, d])
    normals = np.array(quads)
    return normals * radius, normals


def _cylinder(radius: float, height: float, axis: str):
    n = CYLINDER_SEGMENTS
    phi = np.linspace(0, 2 * np.pi, n + 1)
    ring = np.stack([np.cos(phi), np.sin(phi), np.zeros_like(phi)], axis=1)
    h = height / 2
    tris, normals = [], []
    for j in range(n):
        a, b = ring[j], ring[j + 1]
        lo_a, lo_b = a * radius + [0, 0, -h], b * radius + [0, 0, -h]
        hi_a, hi_b = a * radius + [0, 0, h], b * radius + [0, 0, h]
        tris += [[lo_a, lo_b, hi_b], [lo_a, hi_b, hi_a]]
        normals += [[a, b, b], [a, b, a]]
        tris += [[[0, 0, h], hi_a, hi_b], [[0, 0, -h], lo_b, lo_a]]
        normals += [[[0, 0, 1]] * 3, [[0, 0, -1]] * 3]
    tris, normals = np.array(tris, dtype=np.float64), np.array(normals, dtype=np.float64)
    # Built along Z; rotate the axis into place (cyclic permutations keep handedness).
    order = {"X": [2, 0, 1], "Y": [1, 2, 0], "Z": [0, 1, 2]}[axis]
    return tris[..., order], normals[..., order]


# -- fit settings and control patterns ---------------------------------------------------------------

SETTINGS_PATH = rules.SETTINGS_PATH
SETTINGS_TYPE = "FogFitSettings"
PATTERN_TYPE = "FogControlPattern"


def pattern_fallbacks() -> dict[str, object]:
    """rings, samples and weight of a FogControlPattern that does not author them: the schema's
    fallbacks (schemas/generatedSchema.usda), the one place these defaults live."""
    definition = Usd.SchemaRegistry().FindConcretePrimDefinition(PATTERN_TYPE)
    out = {}
    for key in ("rings", "samples", "weight"):
        name = f"usdfog:pattern:{key}"
        if hasattr(definition, "GetAttributeFallbackValue"):
            value = definition.GetAttributeFallbackValue(name)
        else:
            value = definition.GetAttributeDefinition(name).GetFallbackValue()
        out[key] = float(value) if key == "weight" else int(value)
    return out


def _schema_properties(prim: Usd.Prim) -> set[str]:
    """The `usdfog:` properties the prim's schema defines (schemas/ holds them, once)."""
    return {name for name in prim.GetPrimDefinition().GetPropertyNames() if name.startswith("usdfog:")}


def _short(value: float) -> float:
    """A float32 value as the shortest decimal that reads back as it (129.2, not 129.1999969...), so
    that every message that prints it shows what was authored."""
    return float(str(np.float32(value))) if math.isfinite(value) else float(value)


def read_fit_settings(stage: Usd.Stage) -> FitSettings | None:
    """The stage's /UsdFogFit settings and its patterns, or None when it has none. Strict like the
    medium: typed values, no `usdfog:` property the schema does not define, relationship targets that
    exist, every child prim a FogControlPattern."""
    with stage_io.quiet() as trap:
        try:
            return _fit_settings(stage, trap)
        except Tf.ErrorException as exc:
            raise SceneError(f"{SETTINGS_PATH}: {stage_io._first_line(exc)}") from None


def _fit_settings(stage: Usd.Stage, trap) -> FitSettings | None:
    prim = stage.GetPrimAtPath(SETTINGS_PATH)
    if not prim:
        return None
    where = str(prim.GetPath())
    if prim.GetTypeName() != SETTINGS_TYPE:
        raise SceneError(f"{where}: is a {prim.GetTypeName() or 'typeless prim'}, not a {SETTINGS_TYPE}")
    _check_namespace(prim, "usdfog:", SETTINGS_TYPE, _schema_properties(prim))
    time = Usd.TimeCode.Default()

    def value(name):
        return _read(prim.GetAttribute(name), time, required=True)

    def targets(name, want=None) -> list[str]:
        rel = prim.GetRelationship(name)
        paths = [p for p in rel.GetForwardedTargets()] if rel else []
        for path in paths:
            target = stage.GetPrimAtPath(path) if path.IsPrimPath() else None
            if not target:
                raise SceneError(f"{where}.{name}: target {path} is not a prim of the stage")
            if want is not None and not target.IsA(want):
                raise SceneError(f"{where}.{name}: target {path} is a {target.GetTypeName() or 'typeless prim'}, "
                                 f"not a {want.__name__}")
        return [str(p) for p in paths]

    target = None
    attr = prim.GetAttribute("usdfog:fit:target")
    if attr and attr.HasAuthoredValue():
        asset = _read(attr, time)
        if asset is not None and asset.path:
            target = asset.resolvedPath or _anchor(attr, asset.path)
    resolution = tuple(int(v) for v in value("usdfog:fit:sceneResolution"))
    if resolution != (0, 0) and min(resolution) < 1:
        raise SceneError(f"{where}.usdfog:fit:sceneResolution: needs positive width and height "
                         f"(is {resolution[0]}x{resolution[1]})")
    _check_side(f"{where}.usdfog:fit:sceneResolution", resolution)
    alpha, beta = _short(float(value("usdfog:fit:alpha"))), _short(float(value("usdfog:fit:beta")))
    for name, weight in (("alpha", alpha), ("beta", beta)):
        if weight < 0:
            raise SceneError(f"{where}.usdfog:fit:{name}: must be >= 0 (is {_fmt(weight)})")
    rules.check_weights(alpha, beta, where)
    cameras = targets("usdfog:fit:camera", UsdGeom.Camera)
    if len(cameras) > 1:
        raise SceneError(f"{where}.usdfog:fit:camera: names {len(cameras)} cameras ({', '.join(cameras)}); "
                         "it takes one")
    lights = targets("usdfog:fit:lights")
    objective = str(value("usdfog:fit:objective"))     # _read checks it against the schema's allowedTokens
    scattering = str(value("usdfog:fit:scattering"))
    colorspace = str(value("usdfog:fit:targetColorSpace") or "")
    problem = _diagnostic(trap)
    if problem:
        raise SceneError(f"{where}: {problem}")
    children = prim.GetChildren()
    problem = limits.stage_size(len(children), 0)
    if problem:        # refused before 10^6 prims are read
        raise SceneError(f"{where}: {problem}")
    patterns = []
    for child in children:
        if child.GetTypeName() != PATTERN_TYPE:
            raise SceneError(f"{child.GetPath()}: is a {child.GetTypeName() or 'typeless prim'}, not a "
                             f"{PATTERN_TYPE} (the children of {SETTINGS_PATH} are its patterns)")
        patterns.append(_pattern(child, stage))
        problem = _diagnostic(trap)
        if problem:
            raise SceneError(f"{child.GetPath()}: {problem}")
    problem = limits.stage_size(len(patterns), sum(limits.pattern_points(p.kind, p.rings, p.samples)
                                                   for p in patterns))
    if problem:
        raise SceneError(f"{where}: {problem}")
    return FitSettings(
        path=where, target=target, target_colorspace=colorspace, camera=cameras[0] if cameras else None,
        scene_resolution=None if resolution == (0, 0) else resolution,
        alpha=alpha, beta=beta, objective=objective, scattering=scattering, lights=tuple(lights),
        patterns=tuple(patterns))


def _anchor(attr: Usd.Attribute, path: str) -> str:
    """An asset path anchored to the layer that authors it, for a file that does not resolve."""
    for spec in attr.GetPropertyStack():
        if spec.default is not None:
            return Sdf.ComputeAssetPathRelativeToLayer(spec.layer, path)
    return path


def _pattern(prim, stage: Usd.Stage) -> Pattern:
    where = str(prim.GetPath())
    _check_namespace(prim, "usdfog:", PATTERN_TYPE, _schema_properties(prim))
    time = Usd.TimeCode.Default()

    def get(name):
        return _read(prim.GetAttribute("usdfog:pattern:" + name), time, required=True)

    kind = str(get("kind"))
    if kind not in KINDS:       # before the attributes that depend on it are read
        raise SceneError(f"{where}.usdfog:pattern:kind: {kind!r} is not one of {', '.join(KINDS)}")
    rings, samples, weight = int(get("rings")), int(get("samples")), _short(float(get("weight")))
    if rings < 1:
        raise SceneError(f"{where}.usdfog:pattern:rings: needs at least one ring (is {rings})")
    if samples < 1:
        raise SceneError(f"{where}.usdfog:pattern:samples: needs at least one sample (is {samples})")
    if rings > limits.MAX_RINGS:
        raise SceneError(f"{where}.usdfog:pattern:rings: at most {limits.MAX_RINGS} (is {rings})")
    if samples > limits.MAX_SAMPLES:
        raise SceneError(f"{where}.usdfog:pattern:samples: at most {limits.MAX_SAMPLES} (is {samples})")
    if weight < 0:
        raise SceneError(f"{where}.usdfog:pattern:weight: must be >= 0 (is {_fmt(weight)})")
    light = None
    if kind == "ray":
        rel = prim.GetRelationship("usdfog:pattern:light")
        lights = [str(p) for p in rel.GetForwardedTargets()] if rel else []
        if len(lights) != 1:
            raise SceneError(f"{where}.usdfog:pattern:light: a ray pattern needs exactly one light "
                             f"(has {len(lights)})")
        light = lights[0]
        target = stage.GetPrimAtPath(light) if _prim_path(light) else None
        if not target or not target.HasAPI(UsdLux.LightAPI):
            what = "not a prim of the stage" if not target else \
                f"a {target.GetTypeName() or 'typeless prim'}, not a light"
            raise SceneError(f"{where}.usdfog:pattern:light: {light} is {what}")

    def point(name):
        return tuple(_short(float(c)) for c in get(name))

    points = {name: point(name) for name in ("scene:start", "scene:end", "target:start", "target:end")}
    # As `pattern add` refuses it (the image sizes and the light's facts are the fit's to check).
    rules.check_shape(kind, (points["scene:start"], points["scene:end"]), (points["target:start"], points["target:end"]),
                      rings, samples, rules.attributes(where))
    return Pattern(path=where, kind=kind, scene_start=points["scene:start"], scene_end=points["scene:end"],
                   target_start=points["target:start"], target_end=points["target:end"],
                   rings=rings, samples=samples, weight=weight, light=light)


def _check_side(where: str, resolution) -> None:
    """A stage's resolution within what usdfog renders (camera.MAX_SIDE), as `--resolution` is."""
    if max(resolution) > MAX_SIDE:
        raise SceneError(f"{where}: a side above {MAX_SIDE} pixels (is {resolution[0]}x{resolution[1]})")


def prim_type(composed: Usd.Stage):
    """What a path of `composed` is, as rules.Setup.prim_type says it (for a ray's light and the
    lights to fit): rules.LIGHT for a light prim, else its type name ("" typeless), None where there
    is no such prim."""
    def of(path: str) -> str | None:
        prim = composed.GetPrimAtPath(path) if Sdf.Path.IsValidPathString(path) and path.startswith("/") else None
        if not prim:
            return None
        return rules.LIGHT if prim.HasAPI(UsdLux.LightAPI) else prim.GetTypeName()
    return of


def prim_types(composed: Usd.Stage) -> dict[str, str]:
    """prim_type's answer for every prim of `composed` (instance proxies too), to keep after the
    stage is closed (the draw page's session): path -> what it is."""
    of = prim_type(composed)
    return {str(p.GetPath()): of(str(p.GetPath()))
            for p in Usd.PrimRange.Stage(composed, Usd.TraverseInstanceProxies(Usd.PrimAllPrimsPredicate))}
