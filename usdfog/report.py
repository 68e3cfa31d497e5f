"""Human and JSON descriptions of a scene (`usdfog inspect`)."""

from __future__ import annotations

from . import camera as cam
from . import reach
from .emitters import Emitters
from .scene import AREA_KINDS, Scene

# What the renderer scales by (scene.Light.radiant_intensity), per kind of light: JSON key, symbol.
MEASURES = {"sphere": ("radiantIntensity", "I"), "distant": ("illuminance", "E"), "dome": ("emissionOverSphere", "4 pi L"),
            **{k: ("emissionTimesArea", "L A") for k in AREA_KINDS}}

# the render command's default tolerance, in display steps (usdfog/render/quadrature.py DEFAULT_TOLERANCE;
# usdfog.render imports moderngl, which inspect does not need)
from .render import DEFAULT_TOLERANCE  # noqa: E402


def _round(values, digits=6):
    return [round(float(v), digits) for v in values]


def _culled(scene: Scene) -> dict:
    """Lights a render at the default tolerance leaves out, by index: {tolerance, reason}."""
    return {i: {"tolerance": DEFAULT_TOLERANCE, "reason": r.reason()}
            for i, r in reach.culled(scene, DEFAULT_TOLERANCE).items()}


def _light(l, culled, samples: int, pixel) -> dict:
    size = {"rect": {"width": l.width, "height": l.height}, "disk": {"radius": l.radius},
            "cylinder": {"radius": l.radius, "length": l.length}}.get(l.kind)
    return {
        "path": l.path, "kind": l.kind,
        "position": _round(l.position) if l.local else None,
        # where it projects in the scene image (a ray line's start; camera.light_pixel): None for a
        # light without a position or behind the camera
        "pixel": None if pixel[0] is None else list(pixel[0]), "inFrame": pixel[1],
        "axis": _round(l.axis),
        "radius": l.radius if l.kind == "sphere" else None,
        "size": size, "area": l.area if size else None,
        # the point or distant emitters it is rendered as (usdfog/emitters.py), at the default counts
        "emitters": samples,
        "intensity": l.intensity, "exposure": l.exposure, "color": _round(l.color),
        "temperatureRgb": _round(l.temperature_rgb),
        "emission": _round(l.emission),
        MEASURES[l.kind][0]: _round(l.radiant_intensity),
        "spot": ({"coneAngle": l.cone_angle, "coneSoftness": l.cone_softness, "focus": l.focus,
                  "focusTint": _round(l.focus_tint)} if l.shaping else None),
        # left out of renders at the default tolerance: below it everywhere on screen (usdfog/reach.py)
        "culled": culled,
    }


def describe(scene: Scene, size: tuple[int, int] | None = None) -> dict:
    """`size`: the scene image the lights' pixels are in (default: the camera's default resolution)."""
    c = scene.camera
    size = tuple(size) if size else cam.default_resolution(c)
    culled = _culled(scene)
    samples = Emitters.of(scene.lights).sampled(scene.lights)
    return {
        "stage": scene.source,
        "time": scene.time,
        "metersPerUnit": scene.meters_per_unit,
        "upAxis": scene.up_axis,
        "camera": {
            "path": c.path, "projection": c.projection, "focalLength": c.focal_length,
            "aperture": [c.horizontal_aperture, c.vertical_aperture],
            "apertureOffset": [c.horizontal_aperture_offset, c.vertical_aperture_offset],
            "clippingRange": list(c.clipping_range), "conformPolicy": c.conform_policy,
            "position": _round(c.world_from_camera[:3, 3]),
            "resolution": list(size),
        },
        "lights": [_light(l, culled.get(i), samples.get(l.path, 1), cam.light_pixel(c, *size, l))
                   for i, l in enumerate(scene.lights)],
        "medium": None if scene.medium is None else {
            "path": scene.medium.path, "extinction": scene.medium.extinction,
            "albedo": scene.medium.albedo, "ambient": scene.medium.ambient,
            "extinctionPerMetre": scene.medium.extinction / scene.meters_per_unit,
            "units": {"extinction": "per scene unit", "extinctionPerMetre": f"per metre (metersPerUnit "
                      f"{scene.meters_per_unit:g})", "albedo": "ratio", "ambient": "nits"},
            "extent": [_round(scene.medium.box_min), _round(scene.medium.box_max)],
            # height fog: sigma_t(h) = extinction exp(-(h - origin) / falloff); None: uniform
            "height": {"falloff": scene.medium.height_falloff, "origin": scene.medium.height_origin,
                       "up": list(scene.medium.up), "units": "scene units along the up axis"}
            if scene.medium.height else None,
            # a density grid: sigma_t(x) = extinction (usdfog:density:scale) x the grid; None: none
            "grid": _grid(scene.medium.grid),
        },
        "geometry": {"meshes": len(scene.meshes), "triangles": scene.triangle_count},
        "skipped": [{"path": s.path, "reason": s.reason} for s in scene.skipped],
        "approximated": [{"path": s.path, "reason": s.reason} for s in scene.approximated],
    }


def _grid(grid) -> dict | None:
    if grid is None:
        return None
    values = grid.values
    return {"field": grid.path, "file": grid.file, "fieldName": grid.name, "fieldIndex": grid.index,
            "voxels": list(grid.shape), "indexMin": list(grid.index_min),
            "density": {"min": float(values.min()), "max": float(values.max()), "mean": float(values.mean())},
            "units": "the grid's values per scene unit; extinction is usdfog:density:scale, a factor on them; "
                     "extent is the voxels' box in index space"}


def text(scene: Scene, size: tuple[int, int] | None = None) -> str:
    """The scene as `usdfog inspect` prints it (usdfog/text.py formats it)."""
    from . import text
    return text.scene(describe(scene, size))
