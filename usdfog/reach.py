"""What a light can reach on screen, from the plain scene alone (no GL): an upper bound on the
radiance it adds to any pixel, so that a render may leave out lights that cannot change the image
by more than its tolerance (usdfog/render, `usdfog inspect`), and whether any pixel's ray passes
through its sphere (where the renderer's quadrature treats rays as grazing it, which the closed
form does not reproduce).

The bound, per sphere light of radiant intensity I (its largest channel) and shaping factor at
most s (1, or the focus tint where that is larger), in a fog of sigma_t and rho:
- surfaces: Lambert plus GGX (README, "Rendering model") times the light's cosine is at most
  f = kd/pi + ks / (2 pi alpha^3) (D <= 1/(pi alpha^2), G <= G1(o) and G1(o) / (4 cos_o) <= 1/(2 alpha);
  the largest channel, the largest over the materials), the irradiance at most I s / r^2 with r
  the light's distance from the nearest triangle (no less than the renderer's clamp), and the
  transmittance of view plus light path at most exp(-sigma_t D_s): with the camera, the light and
  every triangle inside the fog box D_s is the camera's distance from the light (a path from the
  camera to a surface point and on to the light is no shorter), else the camera's and the
  light's distances from the box's faces where both lie inside it, else 0: I s f exp(-sigma_t D_s) / r^2;
- fog: the in-scatter integral f_p integral V s T / d^2 dt is at most s exp(-sigma_t D) / (4 h)
  (f_p = 1/(4 pi), integral dt / d^2 <= pi / h over the whole line), with h the clamped distance
  of a ray from the light, no less than its radius, and D the least fog path from a ray's entry
  into the fog to the light (the camera's distance from it where both lie inside the fog box,
  else 0): rho sigma_t I s exp(-sigma_t D) / (4 h);
and a display value (the sRGB encoding, in steps of 1/255) changes by at most 255 * 12.92 times a
change of linear radiance (the encoding's steepest slope, at black). Distant lights are never
left out (no falloff to bound them by).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from . import camera as cam
from .scene import Light, Medium, Scene

DISPLAY_SLOPE = 255.0 * 12.92       # display steps per unit of linear radiance, at most
NEAR_FIELD = 1e-4                   # of the scene's radius: the least light distance rays are evaluated at


def scene_bounds(scene: Scene) -> tuple[np.ndarray, float]:
    """Centre and radius of a sphere around the geometry, the fog box, the sphere lights and the camera."""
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


def inside_box(point: np.ndarray, medium: Medium) -> bool:
    """Whether `point` lies inside the fog box by more than float32 can blur (1e-4 of its size), so
    that every segment from it to a point of fog lies in the fog."""
    p = medium.box_from_world[:3, :3] @ np.asarray(point, np.float64) + medium.box_from_world[:3, 3]
    lo, hi = np.asarray(medium.box_min, np.float64), np.asarray(medium.box_max, np.float64)
    margin = 1e-4 * float(np.max(hi - lo))
    return bool(np.all(p > lo + margin) and np.all(p < hi - margin))


def _box_coordinates(points: np.ndarray, medium: Medium) -> np.ndarray:
    return np.asarray(points, np.float64) @ medium.box_from_world[:3, :3].T + medium.box_from_world[:3, 3]


def _face_distance(point: np.ndarray, medium: Medium) -> float:
    """The distance of a point inside the fog box from its faces, in world units."""
    p = _box_coordinates(point[None], medium)[0]
    lo, hi = np.asarray(medium.box_min, np.float64), np.asarray(medium.box_max, np.float64)
    # box units to world units: the smallest stretch of the box's transform
    stretch = float(np.linalg.svd(medium.world_from_box[:3, :3], compute_uv=False).min())
    return float(min((p - lo).min(), (hi - p).min())) * stretch


def _triangle_distance(p: np.ndarray, triangles: np.ndarray) -> float:
    """The least distance from p to any of the triangles (T, 3, 3)."""
    if len(triangles) == 0:
        return math.inf
    a, b, c = (triangles[:, k].astype(np.float64) for k in range(3))
    n = np.cross(b - a, c - a)
    area2 = np.einsum("ij,ij->i", n, n)
    with np.errstate(invalid="ignore", divide="ignore"):
        plane = np.einsum("ij,ij->i", p - a, n) / np.sqrt(area2)
        q = p - plane[:, None] * n / np.sqrt(area2)[:, None]        # p projected onto the plane
        # inside when q is on the inner side of all three edges
        inside = np.ones(len(a), dtype=bool)
        for u, v in ((a, b), (b, c), (c, a)):
            inside &= np.einsum("ij,ij->i", np.cross(v - u, q - u), n) >= 0
    best = np.where(inside & (area2 > 0), np.abs(plane), np.inf)
    for u, v in ((a, b), (b, c), (c, a)):
        e = v - u
        ee = np.einsum("ij,ij->i", e, e)
        with np.errstate(invalid="ignore", divide="ignore"):
            s = np.clip(np.einsum("ij,ij->i", p - u, e) / ee, 0.0, 1.0)
        s = np.where(ee > 0, s, 0.0)
        best = np.minimum(best, np.linalg.norm(p - (u + s[:, None] * e), axis=1))
    return float(best.min())


@dataclasses.dataclass(frozen=True)
class Reach:
    """A light's bound (`bound` display steps of 1/255 at most, anywhere on screen) and its parts."""

    bound: float
    surface: float          # linear radiance bound of the surfaces it lights
    fog: float              # linear radiance bound of its in-scatter
    distance: float         # its distance from the nearest triangle
    fog_path: float         # D: the least fog path from a ray's entry into the fog to it
    surface_path: float     # D_s: the least fog path from the camera to a surface and on to it

    def reason(self) -> str:
        return (f"adds at most {self.bound:.2g}/255 to any pixel: surfaces <= {self.surface:.3g} (at "
                f"{self.distance:.3g} units or more, through {self.surface_path:.3g} units of fog or more), "
                f"fog <= {self.fog:.3g} (through {self.fog_path:.3g} units of fog or more)")


@dataclasses.dataclass(frozen=True)
class _SceneFacts:
    """What every light's bound reads of the scene and the medium, found once per culling."""

    radius: float                # scene_bounds' radius
    f: float                     # the brightest material's largest BRDF value times the light's cosine
    enclosed: bool               # every mesh vertex lies in the fog box (within its float margin)

    @classmethod
    def of(cls, scene: Scene, medium: Medium | None) -> "_SceneFacts":
        materials = {id(m.material): m.material for m in scene.meshes}.values()
        f = max((max(m.kd) / math.pi + max(m.ks) / (2 * math.pi * m.alpha ** 3) for m in materials), default=0.0)
        enclosed = False
        if medium is not None:
            lo, hi = np.asarray(medium.box_min, np.float64), np.asarray(medium.box_max, np.float64)
            margin = 1e-4 * float(np.max(hi - lo))
            enclosed = all(((q >= lo - margin) & (q <= hi + margin)).all()
                           for q in (_box_coordinates(m.positions.reshape(-1, 3), medium) for m in scene.meshes))
        return cls(scene_bounds(scene)[1], f, enclosed)


def fog_medium(scene: Scene, medium: Medium | None = None, fog: bool = True) -> Medium | None:
    """The medium a render or a bound is for: `medium` (the scene's with other values), else the
    scene's own; none with `fog` False (clear air). The renderer's `medium=` and `fog=` mean this."""
    if not fog:
        if medium is not None:
            raise ValueError("a medium given with fog=False")
        return None
    return scene.medium if medium is None else medium


def reach(scene: Scene, light: Light, medium: Medium | None, facts: _SceneFacts | None = None) -> Reach | None:
    """The bound of the module's docstring for a sphere light in `medium` (None: clear air), None
    for a distant light (`facts`: the scene's, when the caller has them for all its lights)."""
    if light.kind != "sphere":
        return None
    facts = facts or _SceneFacts.of(scene, medium)
    clamp = max(light.radius, NEAR_FIELD * facts.radius)
    intensity = float(np.max(light.radiant_intensity))
    shaping = max(1.0, float(np.max(light.focus_tint))) if light.shaping else 1.0
    f = facts.f
    distance = min((_triangle_distance(light.position, m.positions) for m in scene.meshes), default=math.inf)
    fog, fog_path, surface_path = 0.0, 0.0, 0.0
    if medium is not None and medium.extinction > 0:
        eye = scene.camera.world_from_camera[:3, 3]
        if scene.camera.projection == "perspective" and inside_box(eye, medium) and inside_box(light.position, medium):
            fog_path = float(np.linalg.norm(light.position - eye))
            margin = 1e-4 * float(np.max(np.asarray(medium.box_max, np.float64) - np.asarray(medium.box_min, np.float64)))
            surface_path = (fog_path - 4 * margin * float(np.linalg.norm(medium.world_from_box[:3, :3], 2))
                            if facts.enclosed else _face_distance(eye, medium) + _face_distance(light.position, medium))
            surface_path = max(0.0, min(fog_path, surface_path))
        sigma_t = medium.extinction
        if medium.height:
            # Height fog: the densest corner of the box bounds sigma_s, and no path is credited with
            # its attenuation (its density may be as low as the thinnest corner's).
            sigma_t *= float(medium.density(medium.corners()).max())
            fog_path = surface_path = 0.0
        elif medium.grid is not None:
            # A density grid: its densest voxel bounds sigma_s, and no path is credited with
            # attenuation (a path may cross no voxel with any density).
            sigma_t *= float(medium.grid.values.max())
            fog_path = surface_path = 0.0
        fog = (medium.albedo * sigma_t * intensity * shaping
               * math.exp(-medium.extinction * fog_path) / (4.0 * clamp))
    surface = (intensity * shaping * f * math.exp(-(medium.extinction if medium else 0.0) * surface_path)
               / max(distance, clamp) ** 2 if f > 0 else 0.0)
    return Reach(DISPLAY_SLOPE * (surface + fog), surface, fog, distance, fog_path, surface_path)


def culled(scene: Scene, tolerance: float, lights: tuple[Light, ...] | None = None,
           medium: Medium | None = None, *, fog: bool = True) -> dict[int, Reach]:
    """The lights to leave out of a render at `tolerance` display steps: the least bounds first,
    while together they stay within half of it (the other half is the quadrature's). `medium`,
    `fog`: as the renderer's (`fog_medium`)."""
    lights = scene.lights if lights is None else lights
    medium = fog_medium(scene, medium, fog)
    facts = _SceneFacts.of(scene, medium)
    bounds = [(r.bound, i, r) for i, r in ((i, reach(scene, l, medium, facts)) for i, l in enumerate(lights))
              if r is not None]
    out, spent = {}, 0.0
    for bound, i, r in sorted(bounds, key=lambda x: (x[0], x[1])):
        if spent + bound > tolerance / 2:
            break
        spent += bound
        out[i] = r
    return out


def core_rays(scene: Scene, width: int, height: int, light: Light, radius: float | None = None) -> bool:
    """Whether the line of some pixel's camera ray (through its centre) passes within the light's
    clamped radius (the renderer's h clamp), conservatively: True where unsure. `radius`: the
    scene's (scene_bounds), when the caller has it."""
    radius = scene_bounds(scene)[1] if radius is None else radius
    r = max(light.radius, NEAR_FIELD * radius) * 1.001 + 1e-9 * radius
    c = scene.camera
    camera_from_world = np.linalg.inv(c.world_from_camera)
    v = camera_from_world[:3, :3] @ light.position + camera_from_world[:3, 3]
    x0, x1, y0, y1 = cam.window(c, width, height)
    pitch = max((x1 - x0) / width, (y1 - y0) / height)
    if c.projection == "perspective":
        dist = float(np.linalg.norm(v))
        if dist <= r:
            return True
        alpha = math.asin(r / dist)
        if alpha > 0.2:
            return True
        centres = []
        for axis in (v / dist, -v / dist):       # lines, not rays: a light behind the camera counts
            theta = math.acos(min(1.0, -axis[2]))
            if theta + alpha > 1.4:               # near the image plane's horizon: no frame reaches there
                frame = math.atan(math.hypot(max(abs(x0), abs(x1)), max(abs(y0), abs(y1))))
                if theta - alpha > frame:
                    continue
                return True
            spread = 1.5 * alpha / math.cos(theta + alpha) ** 2 + pitch
            centres.append((axis[0] / -axis[2], axis[1] / -axis[2], spread))
    else:
        centres = [(v[0], v[1], r + pitch)]
    for sx, sy, spread in centres:
        # the pixels whose centres' window coordinates lie within `spread` of (sx, sy)
        i0 = max(0, math.floor((sx - spread - x0) / (x1 - x0) * width))
        i1 = min(width, math.ceil((sx + spread - x0) / (x1 - x0) * width) + 1)
        j0 = max(0, math.floor((y1 - sy - spread) / (y1 - y0) * height))
        j1 = min(height, math.ceil((y1 - sy + spread) / (y1 - y0) * height) + 1)
        if i0 >= i1 or j0 >= j1:
            continue
        ys, xs = np.mgrid[j0:j1, i0:i1]
        o, d = cam.primary_rays(c, width, height, np.stack([xs.ravel() + 0.5, ys.ravel() + 0.5], axis=1))
        to_light = light.position - o
        along = np.einsum("ij,ij->i", to_light, d)
        if (np.linalg.norm(to_light - along[:, None] * d, axis=1) < r).any():
            return True
    return False
