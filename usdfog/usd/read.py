"""Stage -> `usdfog.scene.Scene`: the one module that reads pxr for rendering.

Conventions it fixes (documented in README "Scene conventions"):
- SphereLight is a point with radiant intensity I = pi r^2 L, or L/4 with inputs:normalize, the
  sphere's far field whatever `treatAsPoint` says; L = intensity * 2^exposure * color
  (* blackbody(T) / blackbody(6500) when enabled).
- DistantLight: illuminance E = L with normalize on or angle 0, else pi sin^2(angle/2) L (UsdLux).
- UsdPreviewSurface -> normalised Phong: kd = diffuseColor (1 - metallic), ks = specularColor
  (specular workflow) or lerp(0.04, diffuseColor, metallic), n = 2 / alpha^2 - 2, alpha = roughness^2.
"""

from __future__ import annotations

import math

import numpy as np
from pxr import Gf, Sdf, Usd, UsdGeom, UsdLux, UsdRender, UsdShade, UsdVol

from ..errors import SceneError
from ..patterns import KINDS, FitSettings, Pattern
from ..scene import DEFAULT_MATERIAL, Camera, Light, Material, Medium, Mesh, Scene, Skipped
from . import stage as stage_io

FOG_CONTAINER = "usdfog:fogContainer"   # usd/materialx.py's box: the medium in renderers' terms
FOG_API = "FogMediumAPI"
FOG_PROPERTIES = {  # name: (low, high) of the valid range
    "usdfog:extinction": (0.0, math.inf),
    "usdfog:albedo": (0.0, 1.0),
    "usdfog:ambient": (0.0, math.inf),
}
SPHERE_SEGMENTS = (48, 24)      # longitude x latitude of tessellated Sphere gprims
CYLINDER_SEGMENTS = 48


def read_scene(path, *, layers=(), camera: str | None = None, time: float | None = None) -> Scene:
    """Open `path` (with `layers` composed over it in a session layer) and read its scene."""
    return read_stage(stage_io.open_stage(path, layers), camera=camera, time=time)


def read_stage(stage: Usd.Stage, *, camera: str | None = None, time: float | None = None) -> Scene:
    reader = _Reader(stage, Usd.TimeCode(time) if time is not None else Usd.TimeCode.Default())
    return reader.scene(camera, time)


def _finite(value, what: str):
    array = np.asarray(value, dtype=np.float64)
    if not np.isfinite(array).all():
        raise SceneError(f"{what}: value is not finite ({value})")
    return value


class _Reader:
    def __init__(self, stage: Usd.Stage, time: Usd.TimeCode):
        self.stage, self.time = stage, time
        self.xforms = UsdGeom.XformCache(time)
        self.skipped: list[Skipped] = []
        self.cameras, self.lights, self.meshes, self.volumes = [], [], [], []

    def skip(self, prim, reason: str):
        self.skipped.append(Skipped(str(prim.GetPath()), reason))

    def get(self, attr: Usd.Attribute, what: str | None = None):
        """An attribute's value at the read time, checked for finiteness."""
        value = attr.Get(self.time)
        if value is not None and not isinstance(value, (str, bool, Sdf.AssetPath)):
            _finite(value, what or str(attr.GetPath()))
        return value

    def world_from(self, prim) -> np.ndarray:
        return np.array(self.xforms.GetLocalToWorldTransform(prim)).T

    # -- traversal ---------------------------------------------------------------------------------

    def scene(self, camera_path: str | None, time: float | None) -> Scene:
        self._traverse()
        lights = [l for l in (self._light(p) for p in self.lights) if l is not None]
        if not lights:
            raise SceneError(f"{self.stage.GetRootLayer().identifier}: no supported light "
                             "(usdfog renders SphereLight and DistantLight)")
        return Scene(
            source=self.stage.GetRootLayer().identifier,
            time=time,
            camera=self._camera(camera_path),
            lights=tuple(lights),
            meshes=tuple(m for m in (self._mesh(p) for p in self.meshes) if m is not None),
            medium=self._medium(),
            skipped=tuple(self.skipped),
            meters_per_unit=UsdGeom.GetStageMetersPerUnit(self.stage),
            up_axis=str(UsdGeom.GetStageUpAxis(self.stage)),
        )

    def _traverse(self):
        it = iter(Usd.PrimRange.Stage(self.stage, Usd.TraverseInstanceProxies(Usd.PrimDefaultPredicate)))
        for prim in it:
            if prim.IsA(UsdGeom.Camera):
                self.cameras.append(prim)
                continue
            if prim.IsA(UsdGeom.Imageable):
                imageable = UsdGeom.Imageable(prim)
                if imageable.GetVisibilityAttr().Get(self.time) == UsdGeom.Tokens.invisible:
                    self.skip(prim, "invisible")
                    it.PruneChildren()
                    continue
                purpose = imageable.GetPurposeAttr().Get(self.time)
                if purpose in (UsdGeom.Tokens.guide, UsdGeom.Tokens.proxy):
                    self.skip(prim, f"purpose {purpose}")
                    it.PruneChildren()
                    continue
            if prim.HasAPI(UsdLux.LightAPI):
                self.lights.append(prim)
            elif prim.IsA(UsdGeom.PointInstancer):
                self.skip(prim, "PointInstancer is not supported: its prototypes are not rendered")
                it.PruneChildren()
            elif prim.GetAttribute(FOG_CONTAINER).Get() is True:
                self.skip(prim, "the fog medium for other renderers (a box with a MaterialX volume material), "
                                "not a surface")
            elif prim.IsA(UsdGeom.Mesh) or prim.IsA(UsdGeom.Cube) or prim.IsA(UsdGeom.Sphere) \
                    or prim.IsA(UsdGeom.Cylinder):
                self.meshes.append(prim)
            elif prim.IsA(UsdGeom.Gprim) and not prim.IsA(UsdVol.Volume):
                self.skip(prim, f"{prim.GetTypeName()} is not supported geometry (Mesh, Cube, Sphere, Cylinder)")
            if prim.IsA(UsdVol.Volume):
                self.volumes.append(prim)

    # -- camera --------------------------------------------------------------------------------------

    def _camera(self, path: str | None) -> Camera:
        if path is not None:
            prim = self.stage.GetPrimAtPath(path) if Sdf.Path.IsValidPathString(path) else None
            if not prim:
                raise SceneError(f"--camera {path}: no such prim")
            if not prim.IsA(UsdGeom.Camera):
                raise SceneError(f"--camera {path}: is a {prim.GetTypeName() or 'typeless prim'}, not a Camera")
        elif not self.cameras:
            raise SceneError(f"{self.stage.GetRootLayer().identifier}: no camera")
        elif len(self.cameras) > 1:
            names = ", ".join(str(p.GetPath()) for p in self.cameras)
            raise SceneError(f"{self.stage.GetRootLayer().identifier}: several cameras ({names}); choose one with --camera")
        else:
            prim = self.cameras[0]
        gf = UsdGeom.Camera(prim).GetCamera(self.time)
        where = str(prim.GetPath())
        for name in ("focalLength", "horizontalAperture", "verticalAperture"):
            value = _finite(getattr(gf, name), f"{where}.{name}")
            if value <= 0:
                raise SceneError(f"{where}.{name}: must be > 0 (is {value})")
        near, far = _finite((gf.clippingRange.min, gf.clippingRange.max), f"{where}.clippingRange")
        if not 0 < near < far:
            raise SceneError(f"{where}.clippingRange: needs 0 < near < far (is {near}, {far})")
        m = np.array(gf.transform).T
        # Rays want a rigid frame: drop the scale a camera's transform may carry.
        m[:3, :3] /= np.linalg.norm(m[:3, :3], axis=0)
        return Camera(
            path=where, world_from_camera=m,
            projection="perspective" if gf.projection == Gf.Camera.Perspective else "orthographic",
            focal_length=gf.focalLength, horizontal_aperture=gf.horizontalAperture,
            vertical_aperture=gf.verticalAperture,
            horizontal_aperture_offset=_finite(gf.horizontalApertureOffset, f"{where}.horizontalApertureOffset"),
            vertical_aperture_offset=_finite(gf.verticalApertureOffset, f"{where}.verticalApertureOffset"),
            clipping_range=(near, far), conform_policy=self._conform_policy())

    def _conform_policy(self) -> str:
        settings = UsdRender.Settings.GetStageRenderSettings(self.stage)
        if settings:
            policy = settings.GetAspectRatioConformPolicyAttr().Get(self.time)
            if policy:
                return str(policy)
        return "expandAperture"

    # -- lights --------------------------------------------------------------------------------------

    def _light(self, prim) -> Light | None:
        where = str(prim.GetPath())
        if prim.IsA(UsdLux.SphereLight):
            kind = "sphere"
        elif prim.IsA(UsdLux.DistantLight):
            kind = "distant"
        else:
            self.skip(prim, f"{prim.GetTypeName() or 'MeshLightAPI'} light is not supported (SphereLight, DistantLight)")
            return None
        api = UsdLux.LightAPI(prim)
        intensity = float(self.get(api.GetIntensityAttr()))
        exposure = float(self.get(api.GetExposureAttr()))
        color = tuple(float(c) for c in self.get(api.GetColorAttr()))
        if intensity < 0:
            raise SceneError(f"{where}.inputs:intensity: must be >= 0 (is {intensity})")
        if min(color) < 0:
            raise SceneError(f"{where}.inputs:color: components must be >= 0 (is {color})")
        temperature_rgb = (1.0, 1.0, 1.0)
        if self.get(api.GetEnableColorTemperatureAttr()):
            kelvin = float(self.get(api.GetColorTemperatureAttr()))
            # The spec normalises 6500 K to white; pxr's blackbody table does not (USD.md 1).
            rgb = np.array(UsdLux.BlackbodyTemperatureAsRgb(kelvin)) / np.array(UsdLux.BlackbodyTemperatureAsRgb(6500.0))
            temperature_rgb = tuple(float(c) for c in rgb)
        normalize = bool(self.get(api.GetNormalizeAttr()))
        world = self.world_from(prim)
        axis = -world[:3, 2]
        axis = axis / np.linalg.norm(axis)
        if kind == "sphere":
            # A uniformly scaled transform scales the sphere; |det|^(1/3) is that scale.
            scale = abs(np.linalg.det(world[:3, :3])) ** (1.0 / 3.0)
            radius = float(self.get(UsdLux.SphereLight(prim).GetRadiusAttr())) * scale
            if radius < 0:
                raise SceneError(f"{where}.inputs:radius: must be >= 0 (is {radius})")
            factor = 0.25 if normalize else math.pi * radius * radius
        else:
            radius = 0.0
            angle = float(self.get(UsdLux.DistantLight(prim).GetAngleAttr()))
            theta_max = min(max(math.radians(angle) / 2, 0.0), math.pi / 2)
            factor = 1.0 if normalize or theta_max == 0 else math.pi * math.sin(theta_max) ** 2
        shaping = {}
        if prim.HasAPI(UsdLux.ShapingAPI):
            api_s = UsdLux.ShapingAPI(prim)
            shaping = dict(
                shaping=True,
                cone_angle=float(self.get(api_s.GetShapingConeAngleAttr())),
                cone_softness=float(self.get(api_s.GetShapingConeSoftnessAttr())),
                focus=max(float(self.get(api_s.GetShapingFocusAttr())), 0.0),
                focus_tint=tuple(float(c) for c in self.get(api_s.GetShapingFocusTintAttr())))
            if api_s.GetShapingIesFileAttr().Get(self.time):
                self.skip(prim, "inputs:shaping:ies:file is not supported; the cone and focus are used")
        return Light(path=where, kind=kind, position=world[:3, 3].copy(), axis=axis, radius=radius,
                     intensity=intensity, exposure=exposure, color=color,
                     temperature_rgb=temperature_rgb, geometry_factor=factor, **shaping)

    # -- geometry ------------------------------------------------------------------------------------

    def _mesh(self, prim) -> Mesh | None:
        where = str(prim.GetPath())
        if prim.IsA(UsdGeom.Mesh):
            local = self._polygon_mesh(prim)
        elif prim.IsA(UsdGeom.Cube):
            size = float(self.get(UsdGeom.Cube(prim).GetSizeAttr()))
            local = _cube(size)
        elif prim.IsA(UsdGeom.Sphere):
            local = _sphere(float(self.get(UsdGeom.Sphere(prim).GetRadiusAttr())))
        else:
            cyl = UsdGeom.Cylinder(prim)
            local = _cylinder(float(self.get(cyl.GetRadiusAttr())), float(self.get(cyl.GetHeightAttr())),
                              str(cyl.GetAxisAttr().Get(self.time)))
        if local is None:
            return None
        positions, normals = local
        world = self.world_from(prim)
        positions = positions @ world[:3, :3].T + world[:3, 3]
        normal_matrix = np.linalg.inv(world[:3, :3]).T
        normals = normals @ normal_matrix.T
        normals /= np.maximum(np.linalg.norm(normals, axis=-1, keepdims=True), 1e-30)
        if np.linalg.det(world[:3, :3]) < 0:  # a mirroring transform flips the winding
            positions = positions[:, ::-1]
            normals = normals[:, ::-1]
        return Mesh(where, positions.astype(np.float32), normals.astype(np.float32), self._material(prim))

    def _polygon_mesh(self, prim):
        where = str(prim.GetPath())
        mesh = UsdGeom.Mesh(prim)
        points = self.get(mesh.GetPointsAttr())
        counts = self.get(mesh.GetFaceVertexCountsAttr())
        indices = self.get(mesh.GetFaceVertexIndicesAttr())
        if not points or not counts or not indices:
            self.skip(prim, "empty mesh")
            return None
        points = np.asarray(points, dtype=np.float64)
        counts = np.asarray(counts, dtype=np.int64)
        indices = np.asarray(indices, dtype=np.int64)
        if counts.sum() != len(indices) or (counts < 0).any():
            raise SceneError(f"{where}.faceVertexCounts: sum {counts.sum()} != {len(indices)} faceVertexIndices")
        if indices.min() < 0 or indices.max() >= len(points):
            raise SceneError(f"{where}.faceVertexIndices: index out of range for {len(points)} points")
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        keep = counts >= 3
        holes = self.get(mesh.GetHoleIndicesAttr()) or []
        if len(holes):
            keep[np.asarray(holes, dtype=np.int64)] = False
        # Fan triangulation: face f with c corners -> (s, s+k, s+k+1), k = 1..c-2.
        tri_counts = np.where(keep, counts - 2, 0)
        face_of_tri = np.repeat(np.arange(len(counts)), tri_counts)
        k = np.arange(len(face_of_tri)) - np.repeat(np.cumsum(tri_counts) - tri_counts, tri_counts) + 1
        s = starts[face_of_tri]
        corners = np.stack([s, s + k, s + k + 1], axis=1)          # indices into faceVertexIndices
        if self.get(mesh.GetOrientationAttr()) == UsdGeom.Tokens.leftHanded:
            corners = corners[:, ::-1]
        tris = points[indices[corners]]
        normals = self._authored_normals(mesh, points, indices, corners, face_of_tri)
        if normals is None:
            normals = np.repeat(_face_normals(tris)[:, None, :], 3, axis=1)
        good = np.isfinite(normals).all(axis=(1, 2)) & (np.linalg.norm(
            np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]), axis=1) > 0)
        return tris[good], normals[good]

    def _authored_normals(self, mesh, points, indices, corners, face_of_tri):
        primvar = UsdGeom.PrimvarsAPI(mesh.GetPrim()).GetPrimvar("normals")
        if primvar and primvar.HasAuthoredValue():
            values, interpolation = primvar.ComputeFlattened(self.time), primvar.GetInterpolation()
        elif mesh.GetNormalsAttr().HasAuthoredValue():
            values, interpolation = mesh.GetNormalsAttr().Get(self.time), mesh.GetNormalsInterpolation()
        else:
            return None
        values = np.asarray(values, dtype=np.float64)
        if interpolation in (UsdGeom.Tokens.vertex, UsdGeom.Tokens.varying) and len(values) == len(points):
            n = values[indices[corners]]
        elif interpolation == UsdGeom.Tokens.faceVarying and len(values) == len(indices):
            n = values[corners]
        elif interpolation == UsdGeom.Tokens.uniform and len(values) > face_of_tri.max(initial=-1):
            n = np.repeat(values[face_of_tri][:, None, :], 3, axis=1)
        elif interpolation == UsdGeom.Tokens.constant and len(values) >= 1:
            n = np.broadcast_to(values[0], corners.shape + (3,)).copy()
        else:
            self.skip(mesh.GetPrim(), f"normals ignored: {len(values)} {interpolation} values do not fit the mesh; "
                      "using face normals")
            return None
        return n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-30)

    def _material(self, prim) -> Material:
        material, _ = UsdShade.MaterialBindingAPI(prim).ComputeBoundMaterial()
        if material:
            shader = material.ComputeSurfaceSource()[0]
            if shader and shader.GetIdAttr().Get() == "UsdPreviewSurface":
                return self._preview_surface(shader)
            if shader:
                self.skip(prim, f"material {material.GetPath()}: surface {shader.GetPath()} is not a "
                                "UsdPreviewSurface; using displayColor or the default")
        color = UsdGeom.Gprim(prim).GetDisplayColorPrimvar()
        if color and color.HasAuthoredValue():
            values = np.asarray(color.ComputeFlattened(self.time), dtype=np.float64)
            if len(values):
                kd = tuple(float(c) for c in _finite(values.mean(axis=0), f"{prim.GetPath()}.primvars:displayColor"))
                return Material(str(prim.GetPath()), kd, (0.0, 0.0, 0.0), 1.0, "displayColor")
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
                v = self.get(attr)
                return fallback if v is None else v
            return fallback

        diffuse = np.array(value("diffuseColor", (0.18, 0.18, 0.18)), dtype=np.float64)
        roughness = min(max(float(value("roughness", 0.5)), 0.0), 1.0)
        if int(value("useSpecularWorkflow", 0)):
            kd, ks = diffuse, np.array(value("specularColor", (0.0, 0.0, 0.0)), dtype=np.float64)
        else:
            metallic = min(max(float(value("metallic", 0.0)), 0.0), 1.0)
            kd, ks = diffuse * (1.0 - metallic), 0.04 + (diffuse - 0.04) * metallic
        alpha = max(roughness * roughness, 1e-2)
        return Material(str(shader.GetPath()), tuple(map(float, kd)), tuple(map(float, ks)),
                        2.0 / (alpha * alpha) - 2.0, "UsdPreviewSurface")

    # -- medium --------------------------------------------------------------------------------------

    def _medium(self) -> Medium | None:
        fog = []
        for prim in self.volumes:
            if FOG_API in prim.GetAppliedSchemas():
                fog.append(prim)
            else:
                self.skip(prim, f"Volume without {FOG_API}: not a fog medium")
        if not fog:
            return None
        if len(fog) > 1:
            raise SceneError(f"several fog Volumes ({', '.join(str(p.GetPath()) for p in fog)}); "
                             "usdfog renders one homogeneous medium")
        prim = fog[0]
        where = str(prim.GetPath())
        for attr in prim.GetAuthoredAttributes():
            name = attr.GetName()
            if name.startswith("usdfog:") and name not in FOG_PROPERTIES:
                raise SceneError(f"{where}.{name}: not a {FOG_API} property "
                                 f"({', '.join(FOG_PROPERTIES)})")
        values = {}
        for name, (low, high) in FOG_PROPERTIES.items():
            attr = prim.GetAttribute(name)
            for spec in attr.GetPropertyStack(self.time):
                if spec.typeName != Sdf.ValueTypeNames.Float:
                    raise SceneError(f"{where}.{name}: must be float, is {spec.typeName} in {spec.layer.identifier}")
            value = self.get(attr, f"{where}.{name}")
            if not low <= value <= high:
                raise SceneError(f"{where}.{name}: {value} is outside [{low}, {high}]")
            values[name] = float(value)
        extent_attr = UsdGeom.Boundable(prim).GetExtentAttr()
        if not extent_attr.HasAuthoredValue():
            raise SceneError(f"{where}: fog Volume has no authored extent (the fog box)")
        extent = np.asarray(self.get(extent_attr, f"{where}.extent"), dtype=np.float64)
        if extent.shape != (2, 3) or not (extent[0] < extent[1]).all():
            raise SceneError(f"{where}.extent: needs min < max on every axis (is {extent.tolist()})")
        world = self.world_from(prim)
        if abs(np.linalg.det(world[:3, :3])) < 1e-12:
            raise SceneError(f"{where}: the fog Volume's transform is singular")
        return Medium(where, values["usdfog:extinction"], values["usdfog:albedo"], values["usdfog:ambient"],
                      world, extent[0].copy(), extent[1].copy())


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

SETTINGS_PATH = "/UsdFogFit"
SETTINGS_TYPE = "FogFitSettings"
PATTERN_TYPE = "FogControlPattern"


def read_fit_settings(stage: Usd.Stage) -> FitSettings | None:
    """The stage's /UsdFogFit settings and its patterns, or None when it has none."""
    prim = stage.GetPrimAtPath(SETTINGS_PATH)
    if not prim:
        return None
    where = str(prim.GetPath())
    if prim.GetTypeName() != SETTINGS_TYPE:
        raise SceneError(f"{where}: is a {prim.GetTypeName() or 'typeless prim'}, not a {SETTINGS_TYPE}")

    def value(name):
        attr = prim.GetAttribute(name)
        v = attr.Get()
        if isinstance(v, float):
            _finite(v, f"{where}.{name}")
        return v

    def targets(name):
        rel = prim.GetRelationship(name)
        return [str(p) for p in rel.GetForwardedTargets()] if rel else []

    target = None
    attr = prim.GetAttribute("usdfog:fit:target")
    if attr and attr.HasAuthoredValue():
        asset = attr.Get()
        target = asset.resolvedPath or _anchor(attr, asset.path)
    resolution = tuple(int(v) for v in value("usdfog:fit:sceneResolution"))
    if resolution != (0, 0) and min(resolution) < 1:
        raise SceneError(f"{where}.usdfog:fit:sceneResolution: needs positive width and height (is {resolution})")
    alpha, beta = float(value("usdfog:fit:alpha")), float(value("usdfog:fit:beta"))
    if alpha < 0 or beta < 0 or alpha + beta == 0:
        raise SceneError(f"{where}: usdfog:fit:alpha and usdfog:fit:beta must be >= 0, not both 0")
    cameras = targets("usdfog:fit:camera")
    patterns = tuple(_pattern(child) for child in prim.GetChildren() if child.GetTypeName() == PATTERN_TYPE)
    return FitSettings(
        path=where, target=target, target_colorspace=str(value("usdfog:fit:targetColorSpace") or ""),
        camera=cameras[0] if cameras else None,
        scene_resolution=None if resolution == (0, 0) else resolution,
        alpha=alpha, beta=beta, lights=tuple(targets("usdfog:fit:lights")), patterns=patterns)


def _anchor(attr: Usd.Attribute, path: str) -> str:
    """An asset path anchored to the layer that authors it, for a file that does not resolve."""
    for spec in attr.GetPropertyStack():
        if spec.default is not None:
            return Sdf.ComputeAssetPathRelativeToLayer(spec.layer, path)
    return path


def _pattern(prim) -> Pattern:
    where = str(prim.GetPath())

    def get(name):
        v = prim.GetAttribute("usdfog:pattern:" + name).Get()
        if v is not None and not isinstance(v, str):
            _finite(v, f"{where}.usdfog:pattern:{name}")
        return v

    kind = str(get("kind"))
    if kind not in KINDS:
        raise SceneError(f"{where}.usdfog:pattern:kind: {kind!r} is not one of {', '.join(KINDS)}")
    rings, samples, weight = int(get("rings")), int(get("samples")), float(get("weight"))
    if rings < 1 or samples < 1:
        raise SceneError(f"{where}: a pattern needs at least one ring and one sample (rings {rings}, samples {samples})")
    if weight < 0:
        raise SceneError(f"{where}.usdfog:pattern:weight: must be >= 0 (is {weight})")
    light = None
    if kind == "ray":
        rel = prim.GetRelationship("usdfog:pattern:light")
        lights = [str(p) for p in rel.GetForwardedTargets()] if rel else []
        if len(lights) != 1:
            raise SceneError(f"{where}.usdfog:pattern:light: a ray pattern needs exactly one light")
        light = lights[0]

    def point(name):
        return tuple(float(c) for c in get(name))

    return Pattern(path=where, kind=kind, scene_start=point("scene:start"), scene_end=point("scene:end"),
                   target_start=point("target:start"), target_end=point("target:end"),
                   rings=rings, samples=samples, weight=weight, light=light)

