"""Area lights and domes as the point and distant emitters the shaders render.

A RectLight, DiskLight or CylinderLight of luminance L is a Lambertian emitter (UsdLux): an element
dA of its surface, normal n, sends I(w) = L dA max(0, n.w) towards w, times the light's shaping. Its
surface is cut into cells of equal area, and each cell becomes a point emitter at its centre with
that cosine lobe (`Light.lobe`) and I = L A_cell: the midpoint rule of the area integral, so the
surfaces and the fog see the light's extent, its one-sidedness and its shaping, each cell with its
own shadow map. The rule's error falls as (cell size / distance)^2: it is exact in the far field of
a rect or disk and within a few per cent from one light size away (tests/test_area_lights.py).

A DomeLight of uniform luminance L is the integral over directions of a distant light of radiance
L: the sphere is cut into `dome_samples` cells of equal solid angle (a spherical Fibonacci set), each
a distant light of illuminance E = 4 pi L / K towards its centre, with its own shadow map; where a
view ray meets no geometry each adds L / K, so the dome is the background, as renderers show it.

`Emitters` keeps which scene light each emitter belongs to and its share of that light's
`radiant_intensity`, so that a trial's emission values reach every emitter, and renders and fits
can sum per-emitter parts back per light.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import scipy   # its submodules load on first use: commands that end early start without them

from . import camera as cam
from .triangles import blocked
from .scene import AREA_KINDS, Light, Scene

AREA_SAMPLES = 16           # cells of a rect or disk light
AROUND = 12                 # cells around a cylinder light: its far field within 2% (module tests)
MAX_ALONG = 8               # cells along a cylinder light, at most
DOME_SAMPLES = 64           # directions of a dome light: irradiance within 1.6% of pi L for any normal
SURFACE_SPACING = 0.5       # pixels between the points a light's surface is projected as (seen_surfaces)
MAX_SURFACE_POINTS = 1 << 22
SUBPIXELS = 8               # camera rays per pixel side that test whether it shows a light's surface


@dataclasses.dataclass(frozen=True)
class Emitters:
    """The emitters of a scene's lights: `lights[e]` belongs to scene light `owner[e]` and carries
    `share[e]` of its radiant_intensity (1 for a sphere or distant light, its own emitter)."""

    lights: tuple[Light, ...]
    owner: np.ndarray           # (E,) int, index into the scene's lights
    share: np.ndarray           # (E,) float

    @classmethod
    def of(cls, lights: tuple[Light, ...], area_samples: int = AREA_SAMPLES,
           dome_samples: int = DOME_SAMPLES) -> "Emitters":
        emitters, owner, share = [], [], []
        for i, light in enumerate(lights):
            if light.kind in AREA_KINDS:
                points, normals = _area_cells(light, area_samples)
                radius = 0.5 * math.sqrt(light.area / len(points))   # the near-field clamp: half a cell
                parts = [dataclasses.replace(light, kind="sphere", position=p, lobe=n, radius=radius,
                                             world_from_light=None, geometry_factor=light.geometry_factor / len(points))
                         for p, n in zip(points, normals)]
            elif light.kind == "dome":
                directions = fibonacci_sphere(dome_samples)
                parts = [dataclasses.replace(light, kind="distant", axis=-d, shaping=False, background=True,
                                             geometry_factor=light.geometry_factor / len(directions))
                         for d in directions]
            else:
                parts = [light]
            emitters += parts
            owner += [i] * len(parts)
            share += [1.0 / len(parts)] * len(parts)
        return cls(tuple(emitters), np.array(owner, dtype=int), np.array(share))

    def with_values(self, lights: tuple[Light, ...]) -> tuple[Light, ...]:
        """The emitters for `lights`, the scene's lights with other emission or shaping values."""
        if all(l.kind in ("sphere", "distant") for l in lights):
            return tuple(lights)        # each its own emitter
        keep = ("intensity", "exposure", "color", "temperature_rgb", "cone_angle", "cone_softness", "focus",
                "focus_tint")
        return tuple(dataclasses.replace(e, **{k: getattr(lights[o], k) for k in keep},
                                         geometry_factor=lights[o].geometry_factor * s)
                     for e, o, s in zip(self.lights, self.owner, self.share))

    def sampled(self, lights: tuple[Light, ...]) -> dict[str, int]:
        """The emitters each area light or dome of `lights` (the scene's) is rendered as, by path."""
        counts = np.bincount(self.owner, minlength=len(lights))
        return {l.path: int(counts[i]) for i, l in enumerate(lights) if l.kind in AREA_KINDS or l.kind == "dome"}

    def gather(self, per_emitter: np.ndarray, count: int) -> np.ndarray:
        """Per-emitter values (E, ...) summed per scene light: (count, ...)."""
        out = np.zeros((count, *per_emitter.shape[1:]), dtype=per_emitter.dtype)
        np.add.at(out, self.owner, per_emitter)
        return out


def fibonacci_sphere(count: int) -> np.ndarray:
    """`count` unit vectors, one per cell of equal solid angle (the spherical Fibonacci set)."""
    i = np.arange(count) + 0.5
    z = 1.0 - 2.0 * i / count
    phi = math.pi * (1.0 + math.sqrt(5.0)) * i
    r = np.sqrt(1.0 - z * z)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def _area_cells(light: Light, count: int) -> tuple[np.ndarray, np.ndarray]:
    """Centres (world) and emitting normals (world, unit) of `light`'s cells of equal area."""
    m = light.world_from_light
    if light.kind == "rect":
        sx = light.width * np.linalg.norm(m[:3, 0])
        sy = light.height * np.linalg.norm(m[:3, 1])
        nx = max(1, round(math.sqrt(count * sx / sy))) if sy > 0 else count
        ny = max(1, round(count / nx))
        u, v = np.meshgrid((np.arange(nx) + 0.5) / nx - 0.5, (np.arange(ny) + 0.5) / ny - 0.5)
        local = np.stack([u.ravel() * light.width, v.ravel() * light.height, np.zeros(u.size)], axis=1)
        normals = np.broadcast_to([0.0, 0.0, -1.0], local.shape)
    elif light.kind == "disk":
        # rings of equal area, ring j of 2j + 1 cells: rings^2 cells of equal area
        rings = max(1, round(math.sqrt(count)))
        local = []
        for j in range(rings):
            r = light.radius * math.sqrt((j * j + (j + 1) ** 2) / 2) / rings if j else 0.0
            a = 2 * math.pi * (np.arange(2 * j + 1) + 0.5 * (j % 2)) / (2 * j + 1)
            local += [np.stack([r * np.cos(a), r * np.sin(a), np.zeros_like(a)], axis=1)]
        local = np.concatenate(local)
        normals = np.broadcast_to([0.0, 0.0, -1.0], local.shape)
    else:   # cylinder: the side, along local X; AROUND cells round, as many along as keep them near square
        along = max(1, min(MAX_ALONG, round(light.length / (2 * math.pi * light.radius / AROUND)))) if light.radius else 1
        x = ((np.arange(along) + 0.5) / along - 0.5) * light.length
        a = 2 * math.pi * (np.arange(AROUND) + 0.5) / AROUND
        x, a = np.meshgrid(x, a)
        normals = np.stack([np.zeros(a.size), np.cos(a.ravel()), np.sin(a.ravel())], axis=1)
        local = np.stack([x.ravel(), np.zeros(a.size), np.zeros(a.size)], axis=1) + light.radius * normals
    points = local @ m[:3, :3].T + m[:3, 3]
    # normals transform by the inverse transpose (a non-uniform scale keeps them normal to the surface)
    world_normals = normals @ np.linalg.inv(m[:3, :3])
    world_normals /= np.linalg.norm(world_normals, axis=1, keepdims=True)
    return points, world_normals


def seen_surfaces(scene: Scene, width: int, height: int) -> dict[str, np.ndarray]:
    """The pixels of a width x height image of the scene's camera that show an area light's emitting
    surface, with the pixels around them, per light path ((H, W) bool; lights the image does not show
    are left out).

    usdfog draws no light's surface, and renderers differ: Mitsuba draws an area emitter's surface,
    Blender's export hides it (blender.py), a photo shows the lamp, often clipped. A target pixel there
    is the fog's light plus whatever the lamp adds, so it is not fog or glow (fit/problem.py leaves
    its samples out). A pixel shows the surface where one of its SUBPIXELS^2 camera rays meets the
    surface (either side) nearer than any mesh; the ring of one pixel around holds a target's
    antialiased edge and a filter's or a JPEG's spread of it."""
    found = {}
    triangles = np.concatenate([m.positions for m in scene.meshes]) if scene.meshes else np.zeros((0, 3, 3))
    for light in scene.lights:
        if light.kind not in AREA_KINDS:
            continue
        mask = np.zeros((height, width), bool)
        pixels = _surface_pixels(light, scene.camera, width, height)
        inside = (pixels[:, 0] >= 0) & (pixels[:, 0] < width) & (pixels[:, 1] >= 0) & (pixels[:, 1] < height)
        if not inside.any():
            continue
        mask[pixels[inside, 1], pixels[inside, 0]] = True
        # the candidates: the surface's projection and its ring (a point grid can miss a pixel's corner)
        ys, xs = np.nonzero(scipy.ndimage.binary_dilation(mask, np.ones((3, 3), bool)))
        shown = _shown(light, scene, width, height, np.stack([xs, ys], axis=1), triangles)
        if not shown.any():
            continue
        mask[:] = False
        mask[ys[shown], xs[shown]] = True
        found[light.path] = scipy.ndimage.binary_dilation(mask, np.ones((3, 3), bool))
    return found


def _shown(light: Light, scene: Scene, width: int, height: int, pixels: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Whether each pixel (N, 2 int) has a camera ray, of SUBPIXELS^2 spread over it, that meets
    `light`'s surface with no triangle nearer."""
    offsets = (np.arange(SUBPIXELS) + 0.5) / SUBPIXELS
    ox, oy = np.meshgrid(offsets, offsets)
    points = (pixels[:, None, :] + np.stack([ox.ravel(), oy.ravel()], axis=1)[None]).reshape(-1, 2)
    origins, directions = cam.primary_rays(scene.camera, width, height, points)
    t = _surface_distance(light, origins, directions).reshape(len(pixels), -1)
    hit = np.isfinite(t)
    shown = hit.any(axis=1)
    if not len(triangles):
        return shown
    # One hitting ray per pixel is tested against the meshes first, the pixel's others only where it
    # is hidden: a pixel needs one clear ray, and the test costs rays x triangles.
    first = np.argmax(hit, axis=1)
    clear = np.zeros(len(pixels), bool)
    clear[shown] = ~_hidden(origins, directions, t, np.flatnonzero(shown) * t.shape[1] + first[shown], triangles)
    rest = hit & ~clear[:, None]
    rest[np.arange(len(pixels)), first] = False
    rays = np.flatnonzero(rest)
    if len(rays):
        np.logical_or.at(clear, rays // t.shape[1], ~_hidden(origins, directions, t, rays, triangles))
    return clear


def _hidden(origins: np.ndarray, directions: np.ndarray, t: np.ndarray, rays: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Whether a triangle lies between the camera and the surface on each of `rays` (flat indices)."""
    # stop just short of the surface, so that a mesh the light lies on does not hide it
    ends = origins[rays] + (t.ravel()[rays] * (1.0 - 1e-6))[:, None] * directions[rays]
    return blocked(triangles, origins[rays], ends)


def _surface_distance(light: Light, origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """The distance (N,) along each ray to `light`'s surface, either side (inf where it misses):
    the ray in the light's frame (UsdLux's: a rect and a disk in XY, a cylinder along X)."""
    light_from_world = np.linalg.inv(light.world_from_light)
    o = origins @ light_from_world[:3, :3].T + light_from_world[:3, 3]
    d = directions @ light_from_world[:3, :3].T       # affine: t is the same in both frames
    with np.errstate(divide="ignore", invalid="ignore"):
        if light.kind == "cylinder":                   # y^2 + z^2 = r^2, |x| <= length / 2
            a, b = d[:, 1] ** 2 + d[:, 2] ** 2, 2 * (o[:, 1] * d[:, 1] + o[:, 2] * d[:, 2])
            c = o[:, 1] ** 2 + o[:, 2] ** 2 - light.radius ** 2
            disc = b * b - 4 * a * c
            root = np.sqrt(np.maximum(disc, 0.0))
            best = np.full(len(o), np.inf)
            for t in ((-b + root) / (2 * a), (-b - root) / (2 * a)):     # the nearer root last, so it wins
                ok = (disc >= 0) & (t > 0) & (np.abs(o[:, 0] + t * d[:, 0]) <= light.length / 2)
                best = np.where(ok, t, best)
            return best
        t = -o[:, 2] / d[:, 2]                         # the plane z = 0
        x, y = o[:, 0] + t * d[:, 0], o[:, 1] + t * d[:, 1]
        on = ((np.abs(x) <= light.width / 2) & (np.abs(y) <= light.height / 2) if light.kind == "rect"
              else x * x + y * y <= light.radius ** 2)
        return np.where(on & (t > 0), t, np.inf)


def _surface_pixels(light: Light, camera, width: int, height: int) -> np.ndarray:
    """The pixels (N, 2 int) that points of `light`'s surface project into, the points spaced at most
    SURFACE_SPACING pixels apart on the image (points behind the camera left out)."""
    def project(nu: int, nv: int):
        u, v = np.meshgrid(np.linspace(0.0, 1.0, nu), np.linspace(0.0, 1.0, nv), indexing="ij")
        xy, front = cam.project(camera, width, height, _surface_points(light, u.ravel(), v.ravel()))
        return xy.reshape(nu, nv, 2), front.reshape(nu, nv)

    coarse, front = project(9, 9)
    if not front.any():
        return np.zeros((0, 2), int)
    with np.errstate(invalid="ignore"):
        du = np.nanmax(np.linalg.norm(np.diff(coarse, axis=0), axis=-1), initial=0.0)
        dv = np.nanmax(np.linalg.norm(np.diff(coarse, axis=1), axis=-1), initial=0.0)
    # 8 coarse steps per side; a side spanning the camera plane projects to huge steps: capped
    nu, nv = (int(min(np.ceil(8 * d / SURFACE_SPACING) + 1, math.sqrt(MAX_SURFACE_POINTS))) for d in (du, dv))
    xy, front = project(max(nu, 2), max(nv, 2))
    xy = xy[front]
    return np.floor(xy[np.isfinite(xy).all(axis=1)]).astype(int)


def _surface_points(light: Light, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """World points of `light`'s emitting surface at parameters u, v in [0, 1] (UsdLux's local frames:
    a rect and a disk in XY, a cylinder along X)."""
    if light.kind == "rect":
        local = np.stack([(u - 0.5) * light.width, (v - 0.5) * light.height, np.zeros_like(u)], axis=1)
    elif light.kind == "disk":
        a, r = 2 * math.pi * u, light.radius * np.sqrt(v)
        local = np.stack([r * np.cos(a), r * np.sin(a), np.zeros_like(u)], axis=1)
    else:
        a = 2 * math.pi * v
        local = np.stack([(u - 0.5) * light.length, light.radius * np.cos(a), light.radius * np.sin(a)], axis=1)
    m = light.world_from_light
    return local @ m[:3, :3].T + m[:3, 3]
