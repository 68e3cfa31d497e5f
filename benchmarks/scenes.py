"""Synthetic fit problems with known truth, built in code: a row of K lamps in fog over a ground with
coloured boxes at several depths. Used by the stability suite and the regression tests."""

from __future__ import annotations

import dataclasses
import pathlib

import numpy as np

WIDTH, HEIGHT = 200, 130
STEPS = 32

# The stability suite's families (benchmarks/stability.py): each varies one thing.
FAMILIES = {
    "random-start": dict(lights=3),
    "noise": dict(lights=3, ldr=True, noise=1 / 255),
    "ldr-clipped": dict(lights=3, ldr=True, brightness=4.0),
    "lights-1": dict(lights=1),
    "lights-2": dict(lights=2),
    "lights-4": dict(lights=4),
    "lights-8": dict(lights=8),
    "thin-fog": dict(lights=3, extinction=(0.004, 0.012)),
    "thick-fog": dict(lights=3, extinction=(0.25, 0.5)),
    "zero-fog-start": dict(lights=3, zero_start=True),
    "undetermined-glow-sky": dict(lights=2, patterns="glow", expect={"usdfog:albedo"}),
    "undetermined-fog-only": dict(lights=3, patterns="fog", expect={".emission"}),
}

HEADER = """#usda 1.0
(
    defaultPrim = "World"
    metersPerUnit = 1
    upAxis = "Y"
)
"""
BOXES = [((-3.0, -1.0, -6.0), (1, 0.1, 0.1)), ((2.5, -1.0, -9.0), (0.1, 0.8, 0.15)),
         ((-1.5, -1.0, -13.0), (0.1, 0.2, 1.0)), ((3.5, -1.0, -20.0), (0.9, 0.8, 0.1))]


@dataclasses.dataclass(frozen=True)
class Values:
    extinction: float
    albedo: float
    ambient: float
    lights: tuple[tuple[float, tuple[float, float, float]], ...]   # (intensity, colour) per lamp


def lamp_positions(count: int) -> list[tuple[float, float, float]]:
    """Lamps low over the ground, so that they light it and the boxes strongly: lit surfaces are what
    tells albedo from intensity (in the airlight they only appear as a product)."""
    half = min(5.0, 1.25 * (count - 1))       # 2.5 m apart at most
    xs = np.linspace(-half, half, count) if count > 1 else np.array([0.0])
    return [(float(x), 0.2 + 0.3 * (k % 2), -7.0 - 1.5 * (k % 3)) for k, x in enumerate(xs)]


def stage_text(values: Values, count: int, depth: float = 40.0) -> str:
    lamps = ""
    for k, ((intensity, color), pos) in enumerate(zip(values.lights, lamp_positions(count))):
        lamps += f"""
    def SphereLight "Lamp{k}" {{
        float inputs:intensity = {intensity!r}
        color3f inputs:color = {tuple(map(float, color))}
        float inputs:radius = 0.05
        bool inputs:normalize = 1
        double3 xformOp:translate = {pos}
        uniform token[] xformOpOrder = ["xformOp:translate"]
    }}"""
    boxes = ""
    for k, (pos, color) in enumerate(BOXES):
        boxes += f"""
    def Cube "Box{k}" {{
        double size = 1.2
        color3f[] primvars:displayColor = [{color}]
        double3 xformOp:translate = {(pos[0], pos[1] + 0.1, pos[2])}
        uniform token[] xformOpOrder = ["xformOp:translate"]
    }}"""
    return HEADER + f"""def Xform "World" {{
    def Camera "Camera" {{
        float focalLength = 18
        float horizontalAperture = 36
        float verticalAperture = 23.4
        float2 clippingRange = (0.05, 200)
        double3 xformOp:translate = (0, 0.3, 2)
        uniform token[] xformOpOrder = ["xformOp:translate"]
    }}
    def Mesh "Ground" {{
        int[] faceVertexCounts = [4]
        int[] faceVertexIndices = [0, 1, 2, 3]
        point3f[] points = [(-30, -1.6, 5), (30, -1.6, 5), (30, -1.6, -{depth}), (-30, -1.6, -{depth})]
        color3f[] primvars:displayColor = [(0.35, 0.33, 0.3)]
    }}{boxes}{lamps}
    def Volume "Fog" (prepend apiSchemas = ["FogMediumAPI"]) {{
        float usdfog:extinction = {values.extinction!r}
        float usdfog:albedo = {values.albedo!r}
        float usdfog:ambient = {values.ambient!r}
        float3[] extent = [(-30, -2, -{depth}), (30, 12, 5)]
    }}
}}
"""


def random_values(rng: np.random.Generator, count: int, extinction=(0.04, 0.2), brightness=1.0) -> Values:
    lights = []
    for _ in range(count):
        color = rng.uniform(0.35, 1.0, 3)
        lights.append((float(brightness * rng.uniform(150, 600)), tuple(float(c) for c in color / color.max())))
    return Values(float(np.exp(rng.uniform(*np.log(extinction)))), float(rng.uniform(0.5, 0.95)),
                  float(rng.uniform(0.02, 0.1)), tuple(lights))


def write_case(folder: pathlib.Path, start: Values, truth: Values, count: int) -> tuple[pathlib.Path, pathlib.Path]:
    """The stage (start values) and a truth layer of the hidden values."""
    folder.mkdir(parents=True, exist_ok=True)
    stage = folder / "scene.usda"
    stage.write_text(stage_text(start, count))
    overs = "".join(f'    over "Lamp{k}" {{\n        float inputs:intensity = {i!r}\n'
                    f"        color3f inputs:color = {tuple(map(float, c))}\n    }}\n"
                    for k, (i, c) in enumerate(truth.lights))
    truth_layer = folder / "truth.usda"
    truth_layer.write_text('#usda 1.0\nover "World" {\n' + overs +
                           f'    over "Fog" {{\n        float usdfog:extinction = {truth.extinction!r}\n'
                           f"        float usdfog:albedo = {truth.albedo!r}\n"
                           f"        float usdfog:ambient = {truth.ambient!r}\n    }}\n}}\n")
    return stage, truth_layer


def glow_patterns(stage, count: int, radius: float = 20.0, rings: int = 4, samples: int = 12):
    from usdfog import camera as cam
    from usdfog.usd.read import read_scene
    scene = read_scene(stage)
    centres = [cam.project(scene.camera, WIDTH, HEIGHT, l.position[None])[0][0] for l in scene.lights]
    if len(centres) > 1:  # neighbouring glows should not overlap much
        gaps = [np.linalg.norm(a - b) for i, a in enumerate(centres) for b in centres[i + 1:]]
        radius = min(radius, 0.6 * min(gaps))
    return [("glow", [(x, y), (x + radius, y)], rings, samples) for x, y in centres]


def fog_patterns(samples: int = 24):
    w, h = WIDTH, HEIGHT
    return [("fog", [(0.3 * w, 0.98 * h), (0.55 * w, 0.55 * h)], 1, samples),     # the boxes, near to far
            ("fog", [(0.5 * w, 0.99 * h), (0.5 * w, 0.6 * h)], 1, samples),       # the ground into the depth
            ("fog", [(0.02 * w, 0.8 * h), (0.98 * w, 0.8 * h)], 1, samples),      # across the lit ground
            ("fog", [(0.02 * w, 0.06 * h), (0.98 * w, 0.06 * h)], 1, samples)]    # the sky: ambient glow


def build_case(folder: pathlib.Path, family: str, spec: dict, seed: int):
    """One stability-suite case in `folder`: the stage at its start values with patterns and a
    target rendered from the truth. Returns (stage, truth layer, truth scene)."""
    from usdfog import images
    from usdfog.render import Renderer, RenderOptions
    from usdfog.usd import write
    from usdfog.usd.read import read_scene

    rng = np.random.default_rng([seed, sum(map(ord, family))])
    count = spec["lights"]
    extinction = spec.get("extinction", (0.04, 0.2))
    truth = random_values(rng, count, extinction, spec.get("brightness", 1.0))
    start = random_values(rng, count, extinction, spec.get("brightness", 1.0))
    if spec.get("zero_start"):
        start = Values(0.0, start.albedo, start.ambient, start.lights)
    stage, truth_layer = write_case(folder, start, truth, count)
    truth_scene = read_scene(stage, layers=[truth_layer])
    with Renderer(truth_scene, WIDTH, HEIGHT, RenderOptions(steps=STEPS)) as renderer:
        linear = renderer.render()
    if spec.get("ldr"):
        display = images.display_encode(linear) + rng.normal(0.0, spec.get("noise", 0.0), linear.shape)
        target = folder / "target.png"
        images.write_image(target, images.display_decode(np.clip(display, 0, 1).astype(np.float32)))
    else:
        target = folder / "target.exr"
        images.write_image(target, linear)
    write.configure(stage, target=target, scene_resolution=(WIDTH, HEIGHT))
    kinds = spec.get("patterns", "glow+fog")
    patterns = (glow_patterns(stage, count) if "glow" in kinds else []) + (fog_patterns() if "fog" in kinds else [])
    for kind, points, rings, samples in patterns:
        write.add_pattern(stage, kind, points, points, rings=rings, samples=samples)
    return stage, truth_layer, truth_scene
