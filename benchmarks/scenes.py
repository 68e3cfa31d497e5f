"""Synthetic fit problems with known truth, built in code: a row of K lamps in fog over a ground with
coloured boxes at several depths. Used by the stability suite and the regression tests.

The lamps are SphereLights unless a family says otherwise (`Lamp`): `mixed-lights-N` mixes plain
SphereLights, spots (SphereLight + ShapingAPI aimed at the ground ahead) and at most one DistantLight
(a moon). The start and the truth share the lamps' kinds and placement; the truth layer overrides
only intensity and colour, whatever the kind."""

from __future__ import annotations

import dataclasses
import math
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
    # Fog lines compared by saturation (the thesis' objective): blind to the lamps' brightness. (Under
    # rgb, the default for these targets, the fog lines' lit ground determines it.)
    "undetermined-fog-only": dict(lights=3, patterns="fog", expect={".emission"}, objective="hsv"),
    # Starts as a user leaves a stage: no usdfog: attribute on the Volume (schema fallbacks
    # extinction 0, albedo 1, ambient 0), every lamp at one intensity, white.
    "schema-fallbacks": dict(lights=3, start="fallbacks", start_intensity=300.0),
    # Starts on a bound, by seed % 6: extinction 0; albedo 0; albedo 1; ambient 0; all at once
    # (extinction 0, ambient 0, albedo 0 or 1 by seed // 6); extinction at 0.9x the fit's upper bound.
    "bound-starts": dict(lights=3, start="bounds"),
    # Starts far off: extinction truth * 10^U(-1.5, 1.5), intensities truth * 10^U(-1, 1) per lamp,
    # albedo U(0.05, 1), ambient 0 (even seeds) or truth * 10^U(-1, 1) (odd seeds).
    "wide-starts": dict(lights=3, start="wide"),
    # Lamps of mixed kinds (`mixed_lamps`): sphere, spot, and at most one distant moon.
    **{f"mixed-lights-{n}": dict(lights=n, kinds="mixed") for n in (1, 2, 4, 8)},
    # The target from an independent path tracer with multiple scattering (usdfog.pathtrace), whose
    # fog has no ambient term: the truth's ambient is 0, and the model's single scattering plus ambient
    # is only an approximation of it, so the suite scores held-out pixels, not parameters. 512 samples
    # per pixel: about 26-31 CPU seconds a target for the thick, bright fogs (Mitsuba scalar_rgb on 2
    # cores: 13-16 s when both are free), less for thin ones; display-referred noise 5/255 (thin) to
    # 11/255 (thick), with fireflies (point lights in a multiply scattering medium have unbounded
    # variance, so more samples help slowly), which the fit's noise filter averages.
    "pathtraced": dict(lights=3, target="pathtrace", spp=512, max_depth=64, truth_known=False),
    # Height fog (FogMediumAPI's usdfog:height:falloff, h0 the fallback 0): the truth's H drawn
    # log-uniform over a decade around the scene's heights (the ground at -1.6, the lamps at 0.2-0.5,
    # the sky's fog line looking up through the box to 12), the start every usdfog: value at its
    # schema fallback (uniform fog of extinction 0): the fit must find that uniform fog does not
    # explain the target and fit H. Clean (float), 8-bit with 1/255 Gaussian noise, and JPEG 85.
    "height-fog": dict(lights=3, start="fallbacks", start_intensity=300.0, falloff=(1.0, 10.0)),
    "height-fog-noise": dict(lights=3, start="fallbacks", start_intensity=300.0, falloff=(1.0, 10.0),
                             ldr=True, noise=1 / 255),
    "height-fog-jpeg": dict(lights=3, start="fallbacks", start_intensity=300.0, falloff=(1.0, 10.0), jpeg=85),
    # A density grid (the fog Volume's field:density, an OpenVDBAsset written here from the analytic
    # `bank`; needs $USDFOG_BLENDER_PYTHON, whose OpenVDB writes and reads it): the truth's
    # usdfog:density:scale drawn log-uniform over a decade (sigma_t 0.012-0.12 on the bank's floor,
    # 0.05-0.48 at its core: the thin to the thick families' fog), albedo, ambient and lamps as the
    # other families draw them; the start every usdfog: value at its schema fallback (scale 1, albedo
    # 1, ambient 0), every lamp alike. Clean (float), 8-bit with 1/255 Gaussian noise, and JPEG 85.
    "grid": dict(lights=3, start="fallbacks", start_intensity=300.0, grid=(0.4, 4.0)),
    "grid-noise": dict(lights=3, start="fallbacks", start_intensity=300.0, grid=(0.4, 4.0), ldr=True, noise=1 / 255),
    "grid-jpeg": dict(lights=3, start="fallbacks", start_intensity=300.0, grid=(0.4, 4.0), jpeg=85),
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


DEPTH = 40.0     # the ground and the fog box reach this far into -Z (stage_text's default)
GROUND_Y = -1.6  # the ground plane's height (stage_text)


# The grid families' voxels: GRID_SHAPE voxels filling GRID_LO..GRID_HI (scene units, the Volume has no
# transform), 2 x 1 x 2 units each; the camera (z 2) and the lamps inside, the boxes and 32 m of ground.
GRID_LO, GRID_HI = np.array([-20.0, -2.0, -32.0]), np.array([20.0, 8.0, 4.0])
GRID_SHAPE = (20, 10, 18)


def bank(x):
    """The grid families' density (per scene unit, times usdfog:density:scale): a floor of 0.03 and a
    bank of 0.09 more, a Gaussian lying over the lamps' row (at x 3, 0.3 m up, 10 m ahead; 5 m wide,
    2 m high, 7 m deep), so that sigma_t varies 4x across the view."""
    x = np.asarray(x, dtype=np.float64)
    d = (x - (3.0, 0.3, -10.0)) / (5.0, 2.0, 7.0)
    return 0.03 + 0.09 * np.exp(-0.5 * np.sum(d * d, axis=-1))


def write_grid(path: pathlib.Path) -> pathlib.Path:
    """`bank` sampled at the voxel centres of GRID_SHAPE over GRID_LO..GRID_HI, as the float grid
    "density" of the .vdb `path` (usdfog.vdb, OpenVDB through $USDFOG_BLENDER_PYTHON)."""
    from usdfog import vdb
    size = (GRID_HI - GRID_LO) / GRID_SHAPE
    local_from_index = np.diag([*size, 1.0])
    local_from_index[:3, 3] = GRID_LO + 0.5 * size
    ijk = np.stack(np.meshgrid(*map(np.arange, GRID_SHAPE), indexing="ij"), axis=-1)
    vdb.write(str(path), {"density": (bank(GRID_LO + (ijk + 0.5) * size).astype(np.float32), local_from_index)})
    return path


def fog_box(depth: float = DEPTH) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """The fog Volume's extent (no transform: it is its world box)."""
    return (-30.0, -2.0, -depth), (30.0, 12.0, 5.0)


def extinction_upper(depth: float = DEPTH) -> float:
    """The fit's upper bound on sigma_t for the fog box: optical depth 50 across its diagonal
    (usdfog's extinction_range, computed here from the fixed box)."""
    lo, hi = fog_box(depth)
    return 50.0 / float(np.linalg.norm(np.subtract(hi, lo)))


@dataclasses.dataclass(frozen=True)
class Values:
    extinction: float | None     # None: not authored on the stage (the schema's fallback)
    albedo: float | None
    ambient: float | None
    lights: tuple[tuple[float, tuple[float, float, float]], ...]   # (intensity, colour) per lamp
    falloff: float | None = None  # usdfog:height:falloff H (None: not authored, uniform fog)


@dataclasses.dataclass(frozen=True)
class Lamp:
    """One lamp's kind and placement (shared by start and truth; the fit sees only its emission).

    kind: "sphere" (SphereLight), "spot" (SphereLight with ShapingAPI) or "distant" (DistantLight).
    rotate: xformOp:rotateXYZ in degrees, turning the light's -Z onto its aim (spot, distant)."""

    kind: str
    position: tuple[float, float, float]
    rotate: tuple[float, float, float] | None = None
    cone_angle: float = 90.0        # spot: inputs:shaping:cone:angle, degrees off the axis
    cone_softness: float = 0.0      # spot: inputs:shaping:cone:softness
    angle: float = 0.53             # distant: inputs:angle, the angular diameter in degrees


def aim(direction) -> tuple[float, float, float]:
    """rotateXYZ angles (degrees) that turn -Z onto `direction`: Ry(psi) Rx(theta) (0, 0, -1) =
    (-sin psi cos theta, sin theta, -cos psi cos theta)."""
    d = np.asarray(direction, dtype=np.float64)
    d = d / np.linalg.norm(d)
    theta = math.asin(float(np.clip(d[1], -1.0, 1.0)))
    psi = math.atan2(-float(d[0]), -float(d[2]))
    return (math.degrees(theta), math.degrees(psi), 0.0)


def sphere_lamps(count: int) -> tuple[Lamp, ...]:
    return tuple(Lamp("sphere", pos) for pos in lamp_positions(count))


def lamp_positions(count: int) -> list[tuple[float, float, float]]:
    """Lamps low over the ground, so that they light it and the boxes strongly: lit surfaces are what
    tells albedo from intensity (in the airlight they only appear as a product)."""
    half = min(5.0, 1.25 * (count - 1))       # 2.5 m apart at most
    xs = np.linspace(-half, half, count) if count > 1 else np.array([0.0])
    return [(float(x), 0.2 + 0.3 * (k % 2), -7.0 - 1.5 * (k % 3)) for k, x in enumerate(xs)]


def lamp_text(k: int, intensity: float, color, lamp: Lamp) -> str:
    head = f"""
        float inputs:intensity = {intensity!r}
        color3f inputs:color = {tuple(map(float, color))}"""
    if lamp.kind == "sphere":
        return f"""
    def SphereLight "Lamp{k}" {{{head}
        float inputs:radius = 0.05
        bool inputs:normalize = 1
        double3 xformOp:translate = {lamp.position}
        uniform token[] xformOpOrder = ["xformOp:translate"]
    }}"""
    if lamp.kind == "spot":
        return f"""
    def SphereLight "Lamp{k}" (prepend apiSchemas = ["ShapingAPI"]) {{{head}
        float inputs:radius = 0.05
        bool inputs:normalize = 1
        float inputs:shaping:cone:angle = {lamp.cone_angle!r}
        float inputs:shaping:cone:softness = {lamp.cone_softness!r}
        double3 xformOp:translate = {lamp.position}
        float3 xformOp:rotateXYZ = {lamp.rotate}
        uniform token[] xformOpOrder = ["xformOp:translate", "xformOp:rotateXYZ"]
    }}"""
    if lamp.kind == "distant":
        return f"""
    def DistantLight "Lamp{k}" {{{head}
        float inputs:angle = {lamp.angle!r}
        bool inputs:normalize = 1
        float3 xformOp:rotateXYZ = {lamp.rotate}
        uniform token[] xformOpOrder = ["xformOp:rotateXYZ"]
    }}"""
    raise ValueError(f"lamp kind {lamp.kind!r}")


def stage_text(values: Values, count: int, depth: float = DEPTH, lamps: tuple[Lamp, ...] | None = None,
               grid: pathlib.Path | None = None) -> str:
    """The stage at `values`; with `grid` (a .vdb file, write_grid's) the fog's density is that grid and
    `values.extinction` its usdfog:density:scale (the Volume has no extent: the grid's voxels are the box)."""
    lamps = sphere_lamps(count) if lamps is None else lamps
    lamp_block = "".join(lamp_text(k, intensity, color, lamp)
                         for k, ((intensity, color), lamp) in enumerate(zip(values.lights, lamps)))
    fog = "".join(f"\n        float usdfog:{name} = {value!r}"
                  for name, value in (("density:scale" if grid else "extinction", values.extinction),
                                      ("albedo", values.albedo), ("ambient", values.ambient),
                                      ("height:falloff", values.falloff))
                  if value is not None)
    boxes = ""
    for k, (pos, color) in enumerate(BOXES):
        boxes += f"""
    def Cube "Box{k}" {{
        double size = 1.2
        color3f[] primvars:displayColor = [{color}]
        double3 xformOp:translate = {(pos[0], pos[1] + 0.1, pos[2])}
        uniform token[] xformOpOrder = ["xformOp:translate"]
    }}"""
    density = (f"""
        rel field:density = </World/Fog/density>
        def OpenVDBAsset "density" {{
            asset filePath = @{grid}@
            token fieldName = "density"
        }}""" if grid else f"""
        float3[] extent = [(-30, -2, -{depth}), (30, 12, 5)]""")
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
    }}{boxes}{lamp_block}
    def Volume "Fog" (prepend apiSchemas = ["FogMediumAPI"]) {{{fog}{density}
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


def mixed_lamps(rng: np.random.Generator, count: int) -> tuple[Lamp, ...]:
    """Lamps of mixed kinds at lamp_positions(count): each a plain SphereLight, a spot or (at most one)
    a DistantLight moon, by the rng. Spots (cone 35-60 degrees off the axis, softness 0-0.5) aim at
    the ground 0.5-3 m ahead (-Z) of them, up to 1.5 m to either side; the moon shines down at 30-55
    degrees from any azimuth, through the fog box's top and sides."""
    lamps, moon = [], False
    for pos in lamp_positions(count):
        u = float(rng.uniform())
        if not moon and u < 0.2:
            moon = True
            elevation, azimuth = np.radians(rng.uniform(30.0, 55.0)), rng.uniform(-np.pi, np.pi)
            direction = (np.cos(elevation) * np.sin(azimuth), -np.sin(elevation), -np.cos(elevation) * np.cos(azimuth))
            lamps.append(Lamp("distant", pos, rotate=aim(direction), angle=0.53))
        elif u < (0.6 if not moon else 0.5):
            lamps.append(Lamp("sphere", pos))
        else:
            target = (pos[0] + rng.uniform(-1.5, 1.5), GROUND_Y, pos[2] - rng.uniform(0.5, 3.0))
            lamps.append(Lamp("spot", pos, rotate=aim(np.subtract(target, pos)),
                              cone_angle=float(rng.uniform(35.0, 60.0)), cone_softness=float(rng.uniform(0.0, 0.5))))
    return tuple(lamps)


def moon_intensity(rng: np.random.Generator, brightness: float = 1.0) -> float:
    """A DistantLight's inputs:intensity with normalize on: illuminance in lux, faint beside the lamps
    (about 20 lux on the ground under them) and dimmed again by the fog on its way down (to 2-50%
    at the ground); still a tenth to a half of the image's mean brightness, so the fog lines see it."""
    return float(brightness * rng.uniform(1.0, 4.0))


def with_moon(rng: np.random.Generator, values: Values, lamps: tuple[Lamp, ...], brightness: float = 1.0) -> Values:
    """`values` with a moon's intensity (drawn) for the distant lamp, if there is one."""
    return dataclasses.replace(values, lights=tuple(
        (moon_intensity(rng, brightness), c) if lamp.kind == "distant" else (i, c)
        for (i, c), lamp in zip(values.lights, lamps)))


def write_case(folder: pathlib.Path, start: Values, truth: Values, count: int,
               lamps: tuple[Lamp, ...] | None = None,
               grid: pathlib.Path | None = None) -> tuple[pathlib.Path, pathlib.Path]:
    """The stage (start values; `lamps`, SphereLights by default; `grid`, stage_text's) and a truth
    layer of the hidden values: intensity and colour per lamp whatever its kind, and the three fog
    values (with a grid, its scale in place of the extinction)."""
    folder.mkdir(parents=True, exist_ok=True)
    stage = folder / "scene.usda"
    stage.write_text(stage_text(start, count, lamps=lamps, grid=grid))
    overs = "".join(f'    over "Lamp{k}" {{\n        float inputs:intensity = {i!r}\n'
                    f"        color3f inputs:color = {tuple(map(float, c))}\n    }}\n"
                    for k, (i, c) in enumerate(truth.lights))
    sigma_t = "density:scale" if grid else "extinction"
    truth_layer = folder / "truth.usda"
    truth_layer.write_text('#usda 1.0\nover "World" {\n' + overs +
                           f'    over "Fog" {{\n        float usdfog:{sigma_t} = {truth.extinction!r}\n'
                           f"        float usdfog:albedo = {truth.albedo!r}\n"
                           f"        float usdfog:ambient = {truth.ambient!r}\n"
                           + (f"        float usdfog:height:falloff = {truth.falloff!r}\n" if truth.falloff is not None
                              else "") + "    }\n}\n")
    return stage, truth_layer


def glow_patterns(stage, count: int, radius: float = 20.0, rings: int = 4, samples: int = 12):
    from usdfog import camera as cam
    from usdfog.usd.read import read_scene
    scene = read_scene(stage)
    # Only lights with a position glow; a distant light has none (the fog lines see it).
    centres = [cam.project(scene.camera, WIDTH, HEIGHT, l.position[None])[0][0]
               for l in scene.lights if l.kind != "distant"]
    if len(centres) > 1:  # neighbouring glows should not overlap much
        gaps = [np.linalg.norm(a - b) for i, a in enumerate(centres) for b in centres[i + 1:]]
        radius = min(radius, 0.6 * min(gaps))
    return [("glow", [(x, y), (x + radius, y)], rings, samples) for x, y in centres]


def special_start(rng: np.random.Generator, spec: dict, seed: int, truth: Values, start: Values) -> Values:
    """The start of the start-value families (the spec's "start"); `start` (a random draw) otherwise."""
    kind = spec.get("start")
    if kind is None:
        return start
    if kind == "fallbacks":   # nothing authored on the fog, every lamp alike
        return Values(None, None, None, tuple((float(spec["start_intensity"]), (1.0, 1.0, 1.0)) for _ in truth.lights))
    if kind == "bounds":
        which = seed % 6
        if which == 0:
            return dataclasses.replace(start, extinction=0.0)
        if which == 1:
            return dataclasses.replace(start, albedo=0.0)
        if which == 2:
            return dataclasses.replace(start, albedo=1.0)
        if which == 3:
            return dataclasses.replace(start, ambient=0.0)
        if which == 4:
            return dataclasses.replace(start, extinction=0.0, albedo=float((seed // 6) % 2), ambient=0.0)
        return dataclasses.replace(start, extinction=0.9 * extinction_upper())
    if kind == "wide":
        extinction = truth.extinction * 10.0 ** rng.uniform(-1.5, 1.5)
        lights = tuple((i * 10.0 ** rng.uniform(-1.0, 1.0), c) for (i, _), (_, c) in zip(truth.lights, start.lights))
        albedo = rng.uniform(0.05, 1.0)
        ambient = 0.0 if seed % 2 == 0 else truth.ambient * 10.0 ** rng.uniform(-1.0, 1.0)
        return Values(float(extinction), float(albedo), float(ambient), tuple((float(i), c) for i, c in lights))
    raise ValueError(f"start {kind!r}")


def write_jpeg(path: pathlib.Path, display: np.ndarray, quality: int) -> pathlib.Path:
    """An 8-bit JPEG of `display` at `quality` (4:2:0), through OpenImageIO as `usdfog render -o x.jpg`
    writes one (benchmarks/references.py)."""
    import OpenImageIO as oiio
    h, w = display.shape[:2]
    buf = oiio.ImageBuf(oiio.ImageSpec(w, h, 3, oiio.FLOAT))
    buf.set_pixels(oiio.ROI(), np.ascontiguousarray(np.clip(display, 0.0, 1.0), dtype=np.float32))
    buf.specmod().attribute("Compression", f"jpeg:{int(quality)}")
    buf.specmod().attribute("oiio:ColorSpace", "srgb_rec709_scene")
    if not buf.write(str(path), "uint8"):
        raise RuntimeError(buf.geterror())
    return path


def fog_patterns(samples: int = 24):
    w, h = WIDTH, HEIGHT
    return [("fog", [(0.3 * w, 0.98 * h), (0.55 * w, 0.55 * h)], 1, samples),     # the boxes, near to far
            ("fog", [(0.5 * w, 0.99 * h), (0.5 * w, 0.6 * h)], 1, samples),       # the ground into the depth
            ("fog", [(0.02 * w, 0.8 * h), (0.98 * w, 0.8 * h)], 1, samples),      # across the lit ground
            ("fog", [(0.02 * w, 0.06 * h), (0.98 * w, 0.06 * h)], 1, samples)]    # the sky: ambient glow


def build_case(folder: pathlib.Path, family: str, spec: dict, seed: int):
    """One stability-suite case in `folder`: the stage at its start values with patterns and a
    target rendered from the truth (by usdfog's renderer, or for a spec with target="pathtrace" by
    usdfog.pathtrace, imported only then). Returns (stage, truth layer, truth scene)."""
    from usdfog import images
    from usdfog.render import Renderer, RenderOptions
    from usdfog.usd import write
    from usdfog.usd.read import read_scene

    rng = np.random.default_rng([seed, sum(map(ord, family))])
    count = spec["lights"]
    extinction = spec.get("extinction", (0.04, 0.2))
    brightness = spec.get("brightness", 1.0)
    truth = random_values(rng, count, extinction, brightness)
    start = random_values(rng, count, extinction, brightness)
    if spec.get("zero_start"):
        start = Values(0.0, start.albedo, start.ambient, start.lights)
    lamps = None
    if spec.get("kinds") == "mixed":
        lamps = mixed_lamps(rng, count)
        truth = with_moon(rng, truth, lamps, brightness)
        start = with_moon(rng, start, lamps, brightness)
    if spec.get("target") == "pathtrace":   # a path tracer has no ambient term
        truth = dataclasses.replace(truth, ambient=0.0)
    if spec.get("falloff"):                 # drawn last: the other families' draws stay as they were
        truth = dataclasses.replace(truth, falloff=float(np.exp(rng.uniform(*np.log(spec["falloff"])))))
    if spec.get("grid"):                    # the grid's scale, drawn last likewise
        truth = dataclasses.replace(truth, extinction=float(np.exp(rng.uniform(*np.log(spec["grid"])))))
    start = special_start(rng, spec, seed, truth, start)
    folder.mkdir(parents=True, exist_ok=True)
    grid = write_grid(folder / "fog.vdb") if spec.get("grid") else None
    stage, truth_layer = write_case(folder, start, truth, count, lamps, grid)
    truth_scene = read_scene(stage, layers=[truth_layer])
    if spec.get("target") == "pathtrace":
        from usdfog import pathtrace
        linear = np.asarray(pathtrace.render(truth_scene, WIDTH, HEIGHT, spp=spec["spp"],
                                             max_depth=spec.get("max_depth", 64), seed=seed), dtype=np.float32)
    else:
        with Renderer(truth_scene, WIDTH, HEIGHT, RenderOptions(steps=STEPS)) as renderer:
            linear = renderer.render()
    if spec.get("ldr"):
        display = images.display_encode(linear) + rng.normal(0.0, spec.get("noise", 0.0), linear.shape)
        target = folder / "target.png"
        images.write_image(target, images.display_decode(np.clip(display, 0, 1).astype(np.float32)))
    elif spec.get("jpeg"):
        target = write_jpeg(folder / "target.jpg", images.display_encode(linear), spec["jpeg"])
    else:
        target = folder / "target.exr"
        images.write_image(target, linear)
    write.configure(stage, target=target, scene_resolution=(WIDTH, HEIGHT), objective=spec.get("objective"))
    kinds = spec.get("patterns", "glow+fog")
    patterns = (glow_patterns(stage, count) if "glow" in kinds else []) + (fog_patterns() if "fog" in kinds else [])
    for kind, points, rings, samples in patterns:
        write.add_pattern(stage, kind, points, points, rings=rings, samples=samples)
    return stage, truth_layer, truth_scene
