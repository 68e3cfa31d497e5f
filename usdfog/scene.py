"""The plain scene the renderer and the fit see: frozen records, no pxr.

Frames are in the names (`world_from_camera` maps camera-space points to
world space, column-vector convention: p_world = M @ p_camera). Lengths are
scene units; emission follows UsdLux (nits), see `Light`.
"""

from __future__ import annotations

import dataclasses

import numpy as np


def _rgb(value) -> tuple[float, float, float]:
    r, g, b = (float(c) for c in value)
    return (r, g, b)


@dataclasses.dataclass(frozen=True)
class Camera:
    path: str
    world_from_camera: np.ndarray          # 4x4, rigid (scale removed)
    projection: str                        # "perspective" | "orthographic"
    focal_length: float                    # tenths of a scene unit, like the apertures
    horizontal_aperture: float
    vertical_aperture: float
    horizontal_aperture_offset: float = 0.0
    vertical_aperture_offset: float = 0.0
    clipping_range: tuple[float, float] = (1.0, 1.0e6)
    conform_policy: str = "expandAperture"  # UsdRender aspectRatioConformPolicy
    render_resolution: tuple[int, int] | None = None   # the stage's RenderSettings resolution, where authored

    @property
    def aperture_aspect(self) -> float:
        return self.horizontal_aperture / self.vertical_aperture


LOCAL_KINDS = ("sphere", "rect", "disk", "cylinder")   # lights with a place in the scene (not distant, not dome)
AREA_KINDS = ("rect", "disk", "cylinder")


@dataclasses.dataclass(frozen=True)
class Light:
    """A UsdLux light reduced to what the renderer needs.

    `emission` is the UsdLux luminance L = intensity * 2^exposure * color *
    (normalised blackbody). `radiant_intensity` = geometry_factor * L is what the
    renderer uses:
    - "sphere": the far-field intensity I (pi r^2 L, or L/4 with inputs:normalize);
    - "distant": the illuminance on a surface facing the light, E;
    - "rect", "disk", "cylinder": L times the emitting area A (L with inputs:normalize), which
      usdfog/emitters.py shares out among point samples of the surface;
    - "dome": 4 pi L, the dome's L integrated over the sphere, shared out among directions.
    Area lights also carry `world_from_light` and their size: `width` x `height` (rect),
    `radius` (disk, cylinder), `length` (cylinder, along local X), all in the light's own units.
    """

    path: str
    kind: str                              # "sphere" | "distant" | "rect" | "disk" | "cylinder" | "dome"
    position: np.ndarray                   # world; unused for distant and dome lights
    axis: np.ndarray                       # world unit vector of the light's -Z
    radius: float                          # world radius of a sphere; local radius of a disk or cylinder
    intensity: float
    exposure: float
    color: tuple[float, float, float]
    temperature_rgb: tuple[float, float, float] = (1.0, 1.0, 1.0)
    geometry_factor: float = 1.0
    shaping: bool = False                  # UsdLux.ShapingAPI applied
    cone_angle: float = 90.0               # degrees off the axis
    cone_softness: float = 0.0
    focus: float = 0.0
    focus_tint: tuple[float, float, float] = (0.0, 0.0, 0.0)
    world_from_light: np.ndarray | None = None   # 4x4, area lights
    width: float = 0.0
    height: float = 0.0
    length: float = 0.0
    area: float = 0.0                      # an area light's emitting area, world units^2
    lobe: np.ndarray | None = None         # a cell of an area light: its surface's world normal
                                           # (emission falls off as the cosine to it, none behind)
    background: bool = False               # a direction of a dome: seen where view rays meet no geometry
    color_space: str | None = None         # inputs:color's colour space (UsdColorSpaceAPI) where it is not the
                                           # rendering one: the config's name; `color` is converted from it

    @property
    def local(self) -> bool:
        """Whether the light has a place in the scene (a position patterns and the renderer use)."""
        return self.kind in LOCAL_KINDS

    @property
    def emission(self) -> np.ndarray:
        scale = self.intensity * 2.0 ** self.exposure
        return scale * np.asarray(self.color) * np.asarray(self.temperature_rgb)

    @property
    def radiant_intensity(self) -> np.ndarray:
        return self.geometry_factor * self.emission

    def with_emission(self, intensity: float, color) -> "Light":
        return dataclasses.replace(self, intensity=float(intensity), color=_rgb(color))


@dataclasses.dataclass(frozen=True)
class Material:
    """Lambert plus a GGX microfacet lobe, UsdPreviewSurface's: f = kd/pi + ks D G / (4 cos_i cos_o),
    D the GGX distribution of roughness alpha, G Smith's masking-shadowing (separable), no Fresnel
    factor (ks is the lobe's albedo at normal incidence): what path tracers render the material as
    (shaders/raycast.glsl, pathtrace.py, blender.py)."""

    path: str
    kd: tuple[float, float, float]
    ks: tuple[float, float, float]
    alpha: float                           # GGX roughness: UsdPreviewSurface roughness squared
    source: str                            # "UsdPreviewSurface" | "displayColor" | "default"


DEFAULT_MATERIAL = Material("", (0.18, 0.18, 0.18), (0.0, 0.0, 0.0), 0.25, "default")


@dataclasses.dataclass(frozen=True)
class Mesh:
    path: str
    positions: np.ndarray                  # (T, 3, 3) float32 world-space triangles
    normals: np.ndarray                    # (T, 3, 3) float32 world-space unit normals
    material: Material


SCATTERING = ("single", "multiple")         # usdfog:scattering (schemas/schema.usda says what each renders)
# The fog box as a closed mesh for other renderers (usd/materialx.py, blender.py): the corners of
# [-1, 1]^3 (x, y, z from the bits of the index) and six quads, counter-clockwise seen from outside.
BOX_POINTS = tuple((2.0 * (i & 1) - 1.0, 1.0 * (i & 2) - 1.0, 0.5 * (i & 4) - 1.0) for i in range(8))
BOX_FACES = ((0, 2, 3, 1), (4, 5, 7, 6), (0, 1, 5, 4), (2, 6, 7, 3), (0, 4, 6, 2), (1, 3, 7, 5))


# -- the fitted attributes ---------------------------------------------------------------------------
# What a fit writes, one table for the reader (usd/read.py), the parameters (fit/params.py), the result
# (fit/solve.py) and the override layer (usd/write.py).

@dataclasses.dataclass(frozen=True)
class Fitted:
    """One attribute a fit writes: its USD name, on which prim, its value type, and how the override
    layer writes it: "sampled" (a default, or time samples where the stage animates it or a sequence
    fits it), "uniform" (one value for every frame), "light colour" (sampled, converted from the
    rendering colour space to the light's own, UsdColorSpaceAPI)."""

    name: str                              # the USD attribute
    on: str                                # "fog" | "light"
    type: str                              # "float" | "color3f" | "token" (Sdf value type names)
    written: str                           # "sampled" | "uniform" | "light colour"

    def parameter(self, prim: str) -> str:
        """The fit's name for this attribute of `prim` (its named map's key, its JSON's): "<prim>.<name>"."""
        return f"{prim}.{self.name}"


EXTINCTION = Fitted("usdfog:extinction", "fog", "float", "sampled")          # sigma_t, per scene unit
DENSITY_SCALE = Fitted("usdfog:density:scale", "fog", "float", "sampled")    # a density grid's sigma_t = scale * grid
ALBEDO = Fitted("usdfog:albedo", "fog", "float", "sampled")
AMBIENT = Fitted("usdfog:ambient", "fog", "float", "sampled")                # L_m
HEIGHT_FALLOFF = Fitted("usdfog:height:falloff", "fog", "float", "sampled")  # H (fit/height.py)
FOG_SCATTERING = Fitted("usdfog:scattering", "fog", "token", "uniform")      # SCATTERING
INTENSITY = Fitted("inputs:intensity", "light", "float", "sampled")
COLOR = Fitted("inputs:color", "light", "color3f", "light colour")
FITTED = {a.name: a for a in (EXTINCTION, DENSITY_SCALE, ALBEDO, AMBIENT, HEIGHT_FALLOFF, FOG_SCATTERING,
                              INTENSITY, COLOR)}


@dataclasses.dataclass(frozen=True)
class Override:
    """A fitted value for one attribute of one prim (a colour as an RGB tuple, a token as a str)."""

    prim: str
    attribute: Fitted
    value: float | tuple[float, float, float] | str

    @property
    def path(self) -> str:
        """The attribute's path, "<prim>.<attribute>"."""
        return self.attribute.parameter(self.prim)

    def plain(self):
        """The value as JSON writes it (a colour as a list)."""
        return list(self.value) if self.attribute.type == "color3f" else self.value


def overridden(overrides: tuple[Override, ...], *new: Override) -> tuple[Override, ...]:
    """`overrides` with each of `new` in place of the one for the same prim and attribute, else after them."""
    key = lambda o: (o.prim, o.attribute.name)
    replaced = {key(o): o for o in new}
    out = tuple(replaced.pop(key(o), o) for o in overrides)
    return out + tuple(replaced.values())


UP_AXES = {"Y": (0.0, 1.0, 0.0), "Z": (0.0, 0.0, 1.0)}   # UsdGeom upAxis -> world unit vector
SINHC_SERIES = 0.05      # |x| below which sinh(x) / x is its series (shaders/medium.glsl uses the same)


def sinhc(x):
    """sinh(x) / x, 1 at 0, without the cancellation of sinh near 0."""
    x = np.asarray(x, dtype=np.float64)
    small = np.abs(x) < SINHC_SERIES
    safe = np.where(small, 1.0, x)
    return np.where(small, 1.0 + x * x / 6.0 + x ** 4 / 120.0, np.sinh(safe) / safe)


@dataclasses.dataclass(frozen=True, eq=False)
class DensityGrid:
    """A density grid: the fog Volume's `field:density`, an OpenVDBAsset (usdfog/vdb.py reads it).

    `values[i, j, k]` is the voxel at index (i, j, k) + `index_min` (x first, OpenVDB's order), its
    centre at that integer index point; `local_from_index` maps index space to the Volume's local
    space (OpenVDB's world). The voxels fill the index box [index_min - 0.5, index_min + shape - 0.5],
    which is the fog box of its Medium (box space = index space). Between voxel centres the density
    is trilinear, and constant in the outer half voxels (clamped to the edge): the GPU's texture
    convention (shaders/medium.glsl) and Mitsuba's gridvolume's."""

    path: str                              # the field prim (OpenVDBAsset)
    file: str                              # the .vdb file as resolved
    name: str                              # fieldName: the grid's name in the file
    index: int                             # fieldIndex: which of the grids of that name
    values: np.ndarray                     # (nx, ny, nz) float32, >= 0, per scene unit
    index_min: tuple[int, int, int]
    local_from_index: np.ndarray           # 4x4 affine

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(int(n) for n in self.values.shape)

    def same(self, other: "DensityGrid | None") -> bool:
        """Whether `other` holds the same voxels over the same box (a stage read again, another frame
        of a sequence: a new record, usually of the very array usdfog/vdb.py cached)."""
        return other is not None and (other is self or (
            self.index_min == other.index_min and np.array_equal(self.local_from_index, other.local_from_index)
            and (other.values is self.values or np.array_equal(other.values, self.values))))

    @property
    def box(self) -> tuple[np.ndarray, np.ndarray]:
        """The voxels' box in index space, (min, max)."""
        lo = np.asarray(self.index_min, dtype=np.float64) - 0.5
        return lo, lo + np.asarray(self.shape, dtype=np.float64)

    def sample(self, index_points) -> np.ndarray:
        """The density at index-space points (..., 3): trilinear between voxel centres, clamped to
        the edge voxels (0 outside the box)."""
        p = np.asarray(index_points, dtype=np.float64) - np.asarray(self.index_min, dtype=np.float64)
        n = np.asarray(self.shape)
        inside = ((p >= -0.5) & (p <= n - 0.5)).all(axis=-1)
        p = np.clip(p, 0.0, n - 1.0)
        i0 = np.minimum(np.floor(p).astype(np.int64), n - 1)
        i1 = np.minimum(i0 + 1, n - 1)
        f = p - i0
        v = self.values.astype(np.float64)
        out = np.zeros(p.shape[:-1])
        for corner in range(8):
            pick = [(i1 if corner >> a & 1 else i0)[..., a] for a in range(3)]
            w = np.prod([f[..., a] if corner >> a & 1 else 1.0 - f[..., a] for a in range(3)], axis=0)
            out += w * v[pick[0], pick[1], pick[2]]
        return np.where(inside, out, 0.0)


BOUNDARY_MARGIN = 1e-3      # Medium.boundary: an exported fog boundary's margin, a share of the box's size


@dataclasses.dataclass(frozen=True)
class Medium:
    """A fog box: `box_min`..`box_max` in the Volume's local space, uniform, or height fog where
    `height_falloff` H > 0: sigma_t(x) = extinction * exp(-(up . x - height_origin) / H) (`density`
    is the factor), up the stage's up axis in world space, lengths in scene units; or a density
    grid's voxels, sigma_t(x) = extinction * grid(x), where the box is the grid's index box and
    `world_from_box` the Volume's world transform times the grid's local_from_index.

    `scattering` is the light transport its values are for: "single", single scattering plus the
    thesis' ambient L_m for the light scattered more than once; "multiple", that light traced
    (usdfog/indirect/, as a path tracer does), and `ambient` not rendered."""

    path: str
    extinction: float                      # sigma_t per scene unit
    albedo: float                          # rho
    ambient: float                         # L_m, nits
    world_from_box: np.ndarray             # 4x4 affine
    box_min: np.ndarray
    box_max: np.ndarray
    scattering: str = "single"             # a key of SCATTERING
    height_falloff: float = 0.0            # H, scene units; 0: uniform (H infinite)
    height_origin: float = 0.0             # h0, scene units along `up`: where sigma_t is `extinction`
    up: tuple[float, float, float] = (0.0, 1.0, 0.0)   # the stage's up axis, world unit vector
    grid: DensityGrid | None = None        # a density grid's fog: `extinction` is usdfog:density:scale

    @property
    def kind(self) -> str:
        """How sigma_t varies: "uniform", "height" (height fog) or "grid" (a density grid)."""
        return "grid" if self.grid is not None else "height" if self.height else "uniform"

    @property
    def height(self) -> bool:
        """Whether the fog falls off with height (else it is uniform)."""
        return self.height_falloff > 0.0

    @property
    def inverse_falloff(self) -> float:
        """1 / H per scene unit, 0 in uniform fog (what the shaders take)."""
        return 1.0 / self.height_falloff if self.height else 0.0

    def density(self, points) -> np.ndarray:
        """sigma_t / extinction at world points (..., 3): 1 in uniform fog (inside the box or not),
        a grid's trilinear value (0 outside its voxels)."""
        if self.grid is not None:
            p = np.asarray(points, dtype=np.float64)
            index = p @ self.box_from_world[:3, :3].T + self.box_from_world[:3, 3]
            return self.grid.sample(index)
        h = np.asarray(points, dtype=np.float64) @ np.asarray(self.up)
        return np.exp(-(h - self.height_origin) * self.inverse_falloff)

    def segment_depth(self, a, b) -> np.ndarray:
        """The integral of `density` along the straight segment a -> b (world, (..., 3)), in closed
        form: |b - a| density(midpoint) sinh(x) / x, x = (h_b - h_a) / (2 H) (the box not applied)."""
        if self.grid is not None:
            raise ValueError("a grid's optical depth has no closed form: shaders/medium.glsl marches it")
        a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
        x = ((b - a) @ np.asarray(self.up)) * self.inverse_falloff * 0.5
        return np.linalg.norm(b - a, axis=-1) * self.density(0.5 * (a + b)) * sinhc(x)

    @property
    def box_from_world(self) -> np.ndarray:
        return np.linalg.inv(self.world_from_box)

    def interval(self, origins: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Where world rays (N, 3) enter and leave the box, as distances along them: the slab test of
        shaders/raycast.glsl's medium_span, unclamped (enter < 0 from inside; leave < enter: a miss)."""
        box_from_world = self.box_from_world
        o = origins @ box_from_world[:3, :3].T + box_from_world[:3, 3]
        d = directions @ box_from_world[:3, :3].T
        with np.errstate(divide="ignore", invalid="ignore"):
            a, b = (self.box_min - o) / d, (self.box_max - o) / d
        a, b = np.nan_to_num(a, nan=-np.inf), np.nan_to_num(b, nan=np.inf)
        return np.minimum(a, b).max(axis=1), np.maximum(a, b).min(axis=1)

    def corners(self) -> np.ndarray:
        """The box's eight corners, world space (8, 3)."""
        lo, hi = np.asarray(self.box_min, np.float64), np.asarray(self.box_max, np.float64)
        local = np.array([[(hi if i & (1 << k) else lo)[k] for k in range(3)] + [1.0] for i in range(8)])
        return (local @ np.asarray(self.world_from_box, np.float64).T)[:, :3]

    def boundary(self) -> tuple[np.ndarray, np.ndarray]:
        """The box (box space) that a path tracer's fog boundary spans: `box_min`..`box_max` widened
        by BOUNDARY_MARGIN of its size on every side. Mitsuba and Cycles lose the fog from the bounces
        of a surface that lies on the boundary (a ground on the box's bottom face: 13.5% and 11% dark,
        tests/test_pathtrace.py and test_blender.py); the fog the margin adds is behind the surfaces
        the box ends at, where nothing sees it."""
        lo, hi = np.asarray(self.box_min, np.float64), np.asarray(self.box_max, np.float64)
        pad = BOUNDARY_MARGIN * (hi - lo)
        return lo - pad, hi + pad

    @property
    def multiple(self) -> bool:
        return self.scattering == "multiple"

    @property
    def ambient_term(self) -> float:
        """The L_m the renderer adds: `ambient` with single scattering, none where multiple
        scattering is traced (it stands for that light)."""
        return 0.0 if self.multiple else self.ambient

    def with_values(self, extinction: float, albedo: float, ambient: float) -> "Medium":
        return dataclasses.replace(self, extinction=float(extinction), albedo=float(albedo),
                                   ambient=float(ambient))

    def with_scattering(self, scattering: str) -> "Medium":
        return dataclasses.replace(self, scattering=scattering)

    def with_height(self, falloff: float) -> "Medium":
        """The medium with height falloff H (0: uniform)."""
        return dataclasses.replace(self, height_falloff=float(falloff))


@dataclasses.dataclass(frozen=True)
class Skipped:
    path: str
    reason: str
    changes_image: bool = False     # something the scene shows that usdfog leaves out (warned), not a choice of the stage's


@dataclasses.dataclass(frozen=True)
class Scene:
    source: str                            # the stage's root layer path
    time: float | None                     # the time code read, None for Default
    camera: Camera
    lights: tuple[Light, ...]
    meshes: tuple[Mesh, ...]
    medium: Medium | None
    skipped: tuple[Skipped, ...] = ()
    approximated: tuple[Skipped, ...] = ()   # read, but not as the stage means it (light linking): warned
    meters_per_unit: float = 0.01
    up_axis: str = "Y"

    @property
    def triangle_count(self) -> int:
        return sum(len(m.positions) for m in self.meshes)
