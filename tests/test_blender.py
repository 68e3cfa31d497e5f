"""The fitted look in Blender, for real (bpy 5.0, Cycles on the CPU): Blender's own USD importer on a
fit layer sees no wall, and `usdfog blender` builds each example's fast fit so that Cycles renders
what usdfog renders. (The polished layer, multiple scattering, is checked in tests/test_polish.py.)

Cycles is deterministic for a seed and a sample count, so each number below is the same on every
run; the renders are tiny (60 x 40, 64 samples, pixel centres as usdfog samples them) to keep the
suite quick. Measured there: image means within 0.6% of usdfog's and mean absolute errors of
0.6-2.3/255, of which about 0.8/255 is Cycles' noise at 64 samples (1.6/255 at 256) and the rest the
glossy lobes (measured when usdfog's was Phong, against Cycles' GGX: 0.7/255 on the street) and shadow
edges.
"""

import dataclasses
import json
import math
import re
import subprocess
import sys
import textwrap

import numpy as np
import OpenImageIO as oiio
import pytest

from usdfog import blender
from usdfog.images import read_exr, write_image
from usdfog.render import Renderer
from usdfog.usd.read import read_scene

from conftest import camera_usda, distant_light_usda, fog_usda, ground_slab_scenes, quad_usda
from fitting import fit, run, setup
from test_fit import LAMPS_TRUTH, PIER_TRUTH, RAYS_TRUTH, _lamp_patterns, _pier_patterns, _ray_patterns

SIZE = (60, 40)
SAMPLES = 64
EXAMPLES = {"street_lamps": (LAMPS_TRUTH, _lamp_patterns), "foggy_pier": (PIER_TRUTH, _pier_patterns),
            "god_rays": (RAYS_TRUTH, _ray_patterns)}
_FITS: dict[str, tuple] = {}


def _fast_fit(example, capsys, tmp_path_factory):
    """The example's stage (a copy) and its fast fit's layer, to a target rendered from known values
    (tests/fitting.py), fitted once per session."""
    if example not in _FITS:
        folder = tmp_path_factory.mktemp(example)
        truth, patterns = EXAMPLES[example]
        stage = setup(folder, example, truth, capsys)
        patterns(capsys, stage)
        result = fit(capsys, stage)
        _FITS[example] = stage, result["output"]
    return _FITS[example]


def _pixels(path) -> np.ndarray:
    return oiio.ImageBuf(str(path)).get_pixels(oiio.UINT8)[..., :3].astype(np.float64)


# -- Blender's USD importer on a fit layer --------------------------------------------------------------

IMPORT = textwrap.dedent('''
    # argv: FOLDER BOUNCES SAMPLES SEED NAME=SHOT...: each SHOT imported with Blender's defaults and
    # rendered by Cycles to FOLDER/NAME.png (48x32, view Standard; BOUNCES: Cycles' max bounces, or
    # "default", the importer's scene's); the shot named "fit" also without its fog box, to none.png.
    import json, sys
    import bpy

    folder, bounces, samples, seed = sys.argv[1:5]

    def render(path):
        scene = bpy.context.scene
        scene.render.engine = "CYCLES"
        scene.cycles.samples, scene.cycles.seed, scene.cycles.use_denoising = int(samples), int(seed), False
        if bounces != "default":
            scene.cycles.max_bounces = int(bounces)
        scene.render.resolution_x, scene.render.resolution_y, scene.render.resolution_percentage = 48, 32, 100
        scene.view_settings.view_transform = "Standard"
        scene.render.image_settings.file_format = "PNG"
        scene.render.filepath = path
        bpy.ops.render.render(write_still=True)

    result = {}
    for name, shot in (a.split("=", 1) for a in sys.argv[5:]):
        bpy.ops.wm.read_factory_settings(use_empty=True)
        bpy.ops.wm.usd_import(filepath=shot)          # Blender's defaults
        scene = bpy.context.scene
        scene.camera = next(o for o in scene.objects if o.type == "CAMERA")
        box = bpy.data.objects["UsdFogBox"]
        materials = [m for m in box.data.materials if m is not None]
        principled = [n for m in materials for n in m.node_tree.nodes if n.bl_idname == "ShaderNodeBsdfPrincipled"]
        result[name] = {"materials": [m.name for m in materials],
                        "alpha": [n.inputs["Alpha"].default_value for n in principled]}
        render(f"{folder}/{name}.png")
        if name == "fit":
            bpy.data.objects.remove(box)
            render(f"{folder}/none.png")
    print("RESULT " + json.dumps(result))
''')


def importer_shots(folder, stage, text: str, medium, prefix: str = "") -> list[str]:
    """IMPORT's NAME=SHOT arguments for the fit layer `text` over `stage`: as written ("fit"), its box
    a Cube gprim (the writer's old way, "cube") and exactly on the extent ("exact"), each in a shot as
    a user writes one (the fit layer over the stage): its root layer says the units, which the importer
    takes from the root layer alone. The files go into `folder`, their names after `prefix`."""
    scale = re.search(r"float3 xformOp:scale = \(.*\)", text).group(0)
    layers = {"fit": text, "cube": text.replace('def Mesh "UsdFogBox"', 'def Cube "UsdFogBox"'),
              "exact": text.replace(scale, "float3 xformOp:scale = ({}, {}, {})".format(*(medium.box_max - medium.box_min) / 2))}
    head = '#usda 1.0\n(\n    metersPerUnit = 1\n    upAxis = "Y"\n    subLayers = [@{}@, @{}@]\n)\n'
    shots = []
    for name, body in layers.items():
        (folder / f"{prefix}{name}_fit.usda").write_text(body)
        (folder / f"{prefix}{name}.usda").write_text(head.format(folder / f"{prefix}{name}_fit.usda", stage))
        shots.append(f"{name}={folder / f'{prefix}{name}.usda'}")
    return shots


@pytest.mark.parametrize("example, bounces", [("street_lamps", "default"), ("god_rays", "0")])
def test_blenders_usd_importer_sees_the_fog_box_as_nothing(example, bounces, capsys, tmp_path_factory, tmp_path):
    """Issue 23: Blender's USD importer drops the usdfog: attributes and MaterialX volumes, so the fog
    box must render as nothing there: a Mesh (the importer drops a Cube gprim's binding) bound to a
    material whose UsdPreviewSurface has opacity 0. A Cycles render of the imported shot is the render
    without the box (the acceptance asked for 10%; measured 0.00%); the box written as a Cube gprim,
    the writer's old way, is the opaque grey wall the issue saw. god_rays' end wall lies in the plane
    of the fog's extent: the box is grown by materialx.BOX_MARGIN, and exactly on the extent its
    transparent face z-fights the wall. The street renders with the importer's bounces (the Cube box
    lights it back: +8.9%); god_rays with direct light only: there, the importer's 12 bounces leave
    +-2% of Monte Carlo noise between seeds, with nothing systematic (the mean of three seeds within
    0.4%, benchmarks/blender.py)."""
    stage, layer = _fast_fit(example, capsys, tmp_path_factory)
    text = open(layer).read()
    assert 'def Mesh "UsdFogBox"' in text
    shots = importer_shots(tmp_path, stage, text, read_scene(stage, layers=[layer]).medium)
    done = subprocess.run([blender.python(), "-c", IMPORT, str(tmp_path), bounces, "16", "0", *shots],
                          capture_output=True, text=True, timeout=300)
    lines = [l for l in done.stdout.splitlines() if l.startswith("RESULT ")]
    assert done.returncode == 0 and lines, done.stderr[-2000:]
    result = json.loads(lines[-1][len("RESULT "):])
    assert result["fit"] == {"materials": ["UsdFogMaterial"], "alpha": [0.0]}
    assert result["cube"]["materials"] == []          # the importer's loss that the Mesh avoids
    mean = {n: _pixels(tmp_path / f"{n}.png").mean() for n in ("fit", "none", "cube", "exact")}
    print(f"{example}, imported: image mean {mean['fit']:.3f} with the fog box, {mean['none']:.3f} without it, "
          f"{mean['cube']:.3f} with a Cube box, {mean['exact']:.3f} with the box exactly on the extent")
    assert abs(mean["fit"] / mean["none"] - 1) <= 0.005
    assert abs(mean["cube"] / mean["none"] - 1) >= 0.05
    if example == "god_rays":
        assert mean["exact"] / mean["none"] - 1 <= -0.05


# -- usdfog blender -------------------------------------------------------------------------------------

@pytest.mark.parametrize("example", list(EXAMPLES))
def test_usdfog_blender_renders_the_fast_fit_as_usdfog_does(example, capsys, tmp_path_factory, tmp_path):
    """The shot as `usdfog blender` saves it (single scattering: volume bounces 0, L_m as the fog's
    emission on view rays), rendered by Cycles with only the size, samples and pixel filter changed,
    against usdfog's own render of the stage with the fit layer: image mean within 2% and mean
    absolute error at most 3/255 (issue 23's acceptance)."""
    stage, layer = _fast_fit(example, capsys, tmp_path_factory)
    blend = tmp_path / f"{example}.blend"
    code, out, err = run(capsys, "blender", stage, "--layer", layer, "-o", blend)
    assert code == 0 and out.strip() == str(blend), err
    assert sorted(p.name for p in tmp_path.iterdir()) == [blend.name]      # no temporary or backup file left
    cycles, usdfog = tmp_path / "cycles.png", tmp_path / "usdfog.png"
    blender.render_blend(blend, cycles, width=SIZE[0], height=SIZE[1], samples=SAMPLES, filter_width=0.01)
    code, _, err = run(capsys, "render", stage, "--layer", layer, "-o", usdfog, "--resolution", f"{SIZE[0]}x{SIZE[1]}")
    assert code == 0, err
    a, b = _pixels(cycles), _pixels(usdfog)
    mean, mae = a.mean() / b.mean() - 1, np.abs(a - b).mean()
    print(f"{example}: Cycles image mean {a.mean():.2f}, usdfog's {b.mean():.2f} ({100 * mean:+.2f}%), "
          f"mean absolute error {mae:.2f}/255")
    assert abs(mean) <= 0.02 and mae <= 3.0


def test_the_shot_holds_the_fit_in_blender_units_and_the_settings_it_needs(capsys, tmp_path_factory, tmp_path):
    """What the .blend holds, read back from the file: Cycles without a denoiser, bounces 0, view
    Standard, the stage's camera as the scene's; sphere lights as point lights of 4 pi I W; the fog
    box with scatter rho sigma_t, black absorption (1 - rho) sigma_t and emission rho sigma_t L_m, all
    per metre, and no surface. And in metres whatever the stage's unit: the same scene in centimetres
    (metersPerUnit 0.01: lengths x 100, sigma_t / 100, I x 10^4 for the same irradiance) builds the
    same Blender scene."""
    stage, layer = _fast_fit("street_lamps", capsys, tmp_path_factory)
    metres = read_scene(stage, layers=[layer])
    blend = tmp_path / "shot.blend"
    code, _, err = run(capsys, "blender", stage, "--layer", layer, "-o", blend, "--resolution", "90x60")
    assert code == 0, err
    held = blender.describe(blend)
    s = held["settings"]
    assert (s["engine"], s["denoising"], s["view_transform"], s["look"], s["exposure"]) == ("CYCLES", False, "Standard", "None", 0.0)
    assert (s["volume_bounces"], s["diffuse_bounces"], s["glossy_bounces"], s["max_bounces"]) == (0, 0, 0, 0)
    assert s["resolution"] == [90, 60] and s["camera"] == "Camera"

    def check(held, scene):
        k = scene.meters_per_unit
        for light in scene.lights:
            got = held["lights"][light.path.rsplit("/", 1)[-1]]
            power = 4 * math.pi * light.radiant_intensity * k * k
            assert got["type"] == "POINT" and got["prim"] == light.path
            assert np.allclose(got["energy"] * np.array(got["color"]), power, rtol=1e-5)
            assert np.allclose(got["location"], light.position * k, atol=1e-5)
        m = scene.medium
        per_metre = m.extinction / k
        fog = held["fog"]
        assert fog["ShaderNodeVolumeScatter"]["Density"] == pytest.approx(m.albedo * per_metre, rel=1e-5)
        assert fog["ShaderNodeVolumeAbsorption"]["Density"] == pytest.approx((1 - m.albedo) * per_metre, rel=1e-5)
        assert fog["ShaderNodeVolumeAbsorption"]["Color"][:3] == [0.0, 0.0, 0.0]
        assert fog["ShaderNodeMath"]["linked"] == ["Value"]      # times the Light Path's Is Camera Ray
        assert fog["ShaderNodeMath"]["factor"] == pytest.approx(per_metre * m.albedo * m.ambient, rel=1e-5)
        assert not fog["surface_linked"]
        box = held["meshes"]["UsdFogBox"]
        corners = (m.world_from_box[:3, :3] @ np.stack(m.boundary(), axis=1)).T + m.world_from_box[:3, 3]   # with its margin
        assert np.allclose([box["min"], box["max"]], np.sort(corners, axis=0) * k, atol=1e-4)
        road = held["meshes"]["Road"]
        mesh = next(x for x in scene.meshes if x.path.endswith("/Road"))
        assert np.allclose(road["min"], mesh.positions.reshape(-1, 3).min(axis=0) * k, atol=1e-4)
        assert road["materials"] == ["Asphalt"]
        return per_metre * m.albedo * m.ambient
    emission = check(held, metres)
    # The same scene in centimetres.
    def cm(matrix):
        m = np.array(matrix, dtype=np.float64)
        m[:3, 3] *= 100
        return m
    medium = metres.medium
    centimetres = dataclasses.replace(
        metres, meters_per_unit=0.01,
        camera=dataclasses.replace(metres.camera, world_from_camera=cm(metres.camera.world_from_camera),
                                   clipping_range=tuple(100 * c for c in metres.camera.clipping_range)),
        lights=tuple(dataclasses.replace(l, position=100 * l.position, geometry_factor=1e4 * l.geometry_factor)
                     for l in metres.lights),
        meshes=tuple(dataclasses.replace(x, positions=100 * x.positions) for x in metres.meshes),
        medium=dataclasses.replace(medium, extinction=medium.extinction / 100, world_from_box=cm(medium.world_from_box),
                                   box_min=100 * medium.box_min, box_max=100 * medium.box_max))
    blend_cm = tmp_path / "cm.blend"
    blender.save(centimetres, blender.settings("single", 90, 60), blend_cm)
    held_cm = blender.describe(blend_cm)
    assert check(held_cm, centimetres) == pytest.approx(emission, rel=1e-5)
    for name, light in held["lights"].items():
        assert held_cm["lights"][name]["energy"] == pytest.approx(light["energy"], rel=1e-5)


def test_without_bpy_usdfog_blender_fails_first_with_one_line(capsys, monkeypatch, tmp_path):
    monkeypatch.setenv(blender.PYTHON_ENV, sys.executable)     # bpy looked for here, where it is
    monkeypatch.setitem(sys.modules, "bpy", None)              # not installed (what Python does then)
    blend = tmp_path / "shot.blend"
    code, out, err = run(capsys, "blender", "no-such-stage.usda", "-o", blend)
    assert code == 6 and out == "" and err == f"usdfog: error: {blender.MISSING}\n"
    assert not blend.exists()


# -- the lights the examples do not have ----------------------------------------------------------------

LIGHTS = '''
    def RectLight "Rect" {
        float inputs:intensity = 20
        float inputs:width = 2
        float inputs:height = 1
        double3 xformOp:translate = (-1.5, 2.5, -3)
        float3 xformOp:rotateXYZ = (-90, 0, 0)
        uniform token[] xformOpOrder = ["xformOp:translate", "xformOp:rotateXYZ"]
    }
    def DiskLight "Disk" {
        float inputs:intensity = 30
        float inputs:radius = 0.4
        bool inputs:normalize = 1
        double3 xformOp:translate = (2, 2, -4)
        float3 xformOp:rotateXYZ = (-70, 0, 0)
        uniform token[] xformOpOrder = ["xformOp:translate", "xformOp:rotateXYZ"]
    }
    def DomeLight "Sky" {
        float inputs:intensity = 0.1
        color3f inputs:color = (0.6, 0.7, 1.0)
    }
    def SphereLight "Spot" (prepend apiSchemas = ["ShapingAPI"]) {
        float inputs:intensity = 400
        float inputs:radius = 0.05
        bool inputs:normalize = 1
        float inputs:shaping:cone:angle = 30
        float inputs:shaping:cone:softness = 0.5
        double3 xformOp:translate = (0, 4, -2)
        float3 xformOp:rotateXYZ = (-80, 0, 0)
        uniform token[] xformOpOrder = ["xformOp:translate", "xformOp:rotateXYZ"]
    }'''


def test_area_lights_a_dome_a_sun_and_a_soft_spot_in_blender(stage_file, tmp_path):
    """Each light kind's mapping (the module's table) against usdfog's render of a ground and a wall in
    thin fog: rect and disk lights as area lights of P = pi L A, a uniform dome as the world, a sun of
    E, a spot whose blend fits UsdLux's soft cone. Measured alone, each within 1.8% of usdfog in the
    image mean (the rect's in-scatter near it: usdfog's 16 cells); together within 1%."""
    body = (camera_usda(translate=(0, 2, 6), rotate=(-12, 0, 0))
            + quad_usda("Ground", [(-6, 0, -12), (6, 0, -12), (6, 0, 4), (-6, 0, 4)])
            + quad_usda("Wall", [(-6, 0, -8), (6, 0, -8), (6, 5, -8), (-6, 5, -8)], color=(0.4, 0.45, 0.5))
            + LIGHTS + distant_light_usda("Sun", 1.5, (1, 0.9, 0.8), (-50, 30, 0))
            + fog_usda(0.08, 0.8, 0.02, (-8, -1, -14), (8, 8, 8)))
    scene = read_scene(stage_file(body))
    assert {l.kind for l in scene.lights} == {"rect", "disk", "dome", "sphere", "distant"}
    cycles = tmp_path / "cycles.png"
    blender.render(scene, blender.settings("single", *SIZE, samples=SAMPLES, filter_width=0.01), cycles)
    # usdfog's fixed-step march (the fits'): to a tolerance, the dome's 64 directions in fog take 5x the
    # time for the same image (9e-5 apart at most).
    with Renderer(scene, *SIZE) as renderer:
        write_image(tmp_path / "usdfog.png", renderer.render(steps=64))
    a, b = _pixels(cycles), _pixels(tmp_path / "usdfog.png")
    mean, mae = a.mean() / b.mean() - 1, np.abs(a - b).mean()
    print(f"every light kind: Cycles image mean {a.mean():.2f}, usdfog's {b.mean():.2f} ({100 * mean:+.2f}%), "
          f"mean absolute error {mae:.2f}/255")
    assert abs(mean) <= 0.02 and mae <= 3.0


def test_a_ground_on_the_fog_box_face_keeps_the_fog_in_its_bounces_in_cycles(stage_file, tmp_path):
    """tests/test_pathtrace.py's twin in Cycles (volume bounces as path tracers trace them): a diffuse
    ground on a fog slab's bottom face against the slab with its bottom 0.5 below the ground, the same
    image. A fog box whose face coincided with the ground lost the fog from the ground's bounces: 11%
    dark (0.618 against 0.695)."""
    means = []
    for k, scene in enumerate(ground_slab_scenes(stage_file)):
        out = tmp_path / f"slab{k}.exr"
        blender.render(scene, blender.settings("multiple", 24, 16, samples=1024, filter_width=0.01), out)
        means.append(float(read_exr(out)[..., :3].mean()))
    print(f"Cycles, the ground on the box's face: {means[0]:.5f}, the box's face below it: {means[1]:.5f}")
    assert means[0] == pytest.approx(means[1], rel=0.01)


def test_what_blender_cannot_hold_is_refused_before_any_work(stage_file, capsys, tmp_path):
    body = (camera_usda() + quad_usda("Ground", [(-6, 0, -12), (6, 0, -12), (6, 0, 4), (-6, 0, 4)]) + '''
    def CylinderLight "Tube" {
        float inputs:intensity = 20
        float inputs:radius = 0.1
        float inputs:length = 2
    }''')
    stage, blend = stage_file(body), tmp_path / "shot.blend"
    code, out, err = run(capsys, "blender", stage, "-o", blend)
    assert code == 4 and out == ""
    assert err == ("usdfog: error: /World/Tube: a CylinderLight is not built in Blender (it has no light of that "
                   "shape)\n")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["scene.usda"]
