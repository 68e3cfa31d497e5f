"""What the reader takes from a stage: schema, camera, geometry, materials, lights, time."""

import filecmp
import math
import pathlib
import subprocess
import sys

import numpy as np
import pytest
from pxr import Gf, Sdf, Usd, UsdGeom

import usdfog.usd  # noqa: F401  (registers the schema plugin)
from usdfog import camera as cam
from usdfog.errors import SceneError
from usdfog.render import Renderer, RenderOptions
from usdfog.usd.read import read_scene

from conftest import camera_usda, fog_usda, sphere_light_usda

REPO = pathlib.Path(__file__).resolve().parents[1]
LAMP = sphere_light_usda("Lamp", (0, 3, 0), 100, extra="bool inputs:normalize = 1")


# -- schema ----------------------------------------------------------------------------------------

def test_generated_schema_files_are_up_to_date(tmp_path):
    subprocess.run([sys.executable, str(REPO / "schemas" / "generate.py"), str(tmp_path)], check=True)
    for name in ("plugInfo.json", "generatedSchema.usda"):
        assert filecmp.cmp(tmp_path / name, REPO / "schemas" / name, shallow=False), name


def test_fog_medium_api_is_registered_with_documented_fallbacks():
    stage = Usd.Stage.CreateInMemory()
    volume = stage.DefinePrim("/Fog", "Volume")
    xform = stage.DefinePrim("/X", "Xform")
    assert volume.CanApplyAPI("FogMediumAPI")
    assert not xform.CanApplyAPI("FogMediumAPI")
    volume.ApplyAPI("FogMediumAPI")
    fallbacks = {"usdfog:extinction": 0.0, "usdfog:albedo": 1.0, "usdfog:ambient": 0.0}
    for name, value in fallbacks.items():
        attr = volume.GetAttribute(name)
        assert attr.GetTypeName() == Sdf.ValueTypeNames.Float
        assert not attr.IsAuthored() and attr.Get() == value
    source = (REPO / "schemas" / "schema.usda").read_text()
    for name in fallbacks:  # each property documents its unit or range
        doc = source.split(f"float {name}")[1].split('"""')[1]
        assert any(word in doc for word in ("per scene unit", "nits", "[0, 1]")), name


# -- camera ----------------------------------------------------------------------------------------

def _camera(stage_file, **kw):
    path = stage_file(camera_usda(**kw) + LAMP)
    return read_scene(path).camera, path


@pytest.mark.parametrize("offsets", [(0.0, 0.0), (3.0, -2.0)])
def test_window_matches_gf_frustum(stage_file, offsets):
    camera, path = _camera(stage_file, translate=(1, 2, 3), rotate=(10, 20, 5), focal=35, aperture=(36, 24))
    stage = Usd.Stage.Open(str(path))
    usd_cam = UsdGeom.Camera(stage.GetPrimAtPath("/World/Camera"))
    usd_cam.GetHorizontalApertureOffsetAttr().Set(offsets[0])
    usd_cam.GetVerticalApertureOffsetAttr().Set(offsets[1])
    gf = usd_cam.GetCamera(Usd.TimeCode.Default())
    from usdfog.usd.read import read_stage
    camera = read_stage(stage).camera
    window = gf.frustum.GetWindow()
    assert np.allclose(cam.window(camera, 600, 400), (window.min[0], window.max[0], window.min[1], window.max[1]))
    # Rays and projection invert each other, and the camera sits where USD puts it.
    pixels = np.array([[0.5, 0.5], [300.0, 200.0], [599.5, 10.25]])
    origins, dirs = cam.primary_rays(camera, 600, 400, pixels)
    back, in_front = cam.project(camera, 600, 400, origins + 7.0 * dirs)
    assert in_front.all() and np.allclose(back, pixels, atol=1e-6)
    assert np.allclose(origins[0], gf.transform.Transform(Gf.Vec3d(0, 0, 0)))


def test_expand_aperture_conforms_to_the_image_aspect(stage_file):
    camera, _ = _camera(stage_file, aperture=(36, 24))
    x0, x1, y0, y1 = cam.window(camera, 400, 400)   # squarer than 3:2: the height grows
    assert math.isclose(x1 - x0, 36 / 20) and math.isclose(y1 - y0, 36 / 20)
    x0, x1, y0, y1 = cam.window(camera, 900, 300)   # wider: the width grows
    assert math.isclose(y1 - y0, 24 / 20) and math.isclose(x1 - x0, 3 * 24 / 20)
    assert cam.default_resolution(camera) == (600, 400)


@pytest.mark.parametrize("projection,offset", [("perspective", 0.0), ("perspective", 4.0), ("orthographic", 6.0)])
def test_rasterised_geometry_lands_where_the_camera_projects_it(stage_file, projection, offset):
    """A small lit cube renders centred on its projected position (G-buffer and ray maths agree)."""
    extra = f'\n token projection = "{projection}"\n float horizontalApertureOffset = {offset}'
    body = camera_usda(translate=(0, 0, 6), focal=30, aperture=(36, 24)).replace(
        "float focalLength", extra + "\n float focalLength")
    body += """
    def DistantLight "Sun" {
        float inputs:intensity = 2
        bool inputs:normalize = 1
    }
    def Cube "Box" {
        double size = 0.3
        color3f[] primvars:displayColor = [(1, 1, 1)]
        double3 xformOp:translate = (0.7, 0.4, 0)
        uniform token[] xformOpOrder = ["xformOp:translate"]
    }"""
    path = stage_file(body)
    scene = read_scene(path)
    with Renderer(scene, 120, 80, RenderOptions(steps=4)) as r:
        image = r.render()
    lit = image[..., 0] > 0
    ys, xs = np.nonzero(lit)
    centre = np.array([xs.mean() + 0.5, ys.mean() + 0.5])
    projected, _ = cam.project(scene.camera, 120, 80, np.array([[0.7, 0.4, 0.15]]))  # the lit front face
    assert lit.sum() > 4
    assert np.allclose(centre, projected[0], atol=0.75)


# -- geometry --------------------------------------------------------------------------------------

MESH = """
    def Mesh "Shape" {
        int[] faceVertexCounts = [4, 5, 3]
        int[] faceVertexIndices = [0, 1, 2, 3, 4, 5, 6, 7, 8, 0, 2, 4]
        int[] holeIndices = [2]
        point3f[] points = [(0,0,0), (1,0,0), (1,1,0), (0,1,0), (3,0,0), (4,0,0), (4.5,1,0), (3.5,2,0), (2.5,1,0)]
        uniform token orientation = "%s"
        double3 xformOp:translate = (0, 0, -2)
        double3 xformOp:scale = (2, 2, 2)
        uniform token[] xformOpOrder = ["xformOp:translate", "xformOp:scale"]
    }"""


@pytest.mark.parametrize("orientation,normal_z", [("rightHanded", 1.0), ("leftHanded", -1.0)])
def test_mesh_triangulation_transform_and_orientation(stage_file, orientation, normal_z):
    scene = read_scene(stage_file(camera_usda() + LAMP + MESH % orientation))
    (mesh,) = scene.meshes
    assert mesh.positions.shape == (2 + 3, 3, 3)      # quad + pentagon; the hole is dropped
    assert np.allclose(mesh.positions[:, :, 2], -2.0)
    assert np.isclose(mesh.positions[..., 0].max(), 9.0) and np.isclose(mesh.positions[..., 1].max(), 4.0)
    assert np.allclose(mesh.normals, [0, 0, normal_z])
    area = 0.5 * np.linalg.norm(np.cross(mesh.positions[:, 1] - mesh.positions[:, 0],
                                         mesh.positions[:, 2] - mesh.positions[:, 0]), axis=1).sum()
    assert np.isclose(area, 4 * (1 + 2.5))              # both polygons (shoelace areas), scaled by 2x2


def test_implicit_gprims_are_tessellated_at_their_size(stage_file):
    body = camera_usda() + LAMP + """
    def Cube "C" {
        double size = 3
    }
    def Sphere "S" {
        double radius = 0.5
    }
    def Cylinder "Y" {
        double radius = 0.2
        double height = 4
        uniform token axis = "X"
    }"""
    scene = read_scene(stage_file(body))
    cube, sphere, cylinder = scene.meshes
    assert np.isclose(np.abs(cube.positions).max(), 1.5) and len(cube.positions) == 12
    assert np.allclose(np.linalg.norm(sphere.positions, axis=-1), 0.5)
    assert np.allclose(np.abs(cylinder.positions[..., 0]).max(), 2.0)
    assert np.allclose(np.hypot(cylinder.positions[..., 1], cylinder.positions[..., 2]).max(), 0.2)


def test_invisible_guide_proxy_and_unsupported_prims_are_skipped_and_reported(stage_file):
    body = camera_usda() + LAMP + """
    def Cube "Hidden" {
        token visibility = "invisible"
        def Cube "Child" {}
    }
    def Cube "Guide" {
        uniform token purpose = "guide"
    }
    def Cube "Proxy" {
        uniform token purpose = "proxy"
    }
    def Capsule "Pill" {}
    def PortalLight "Panel" {}
    def Volume "Cloud" {
        float3[] extent = [(-1,-1,-1), (1,1,1)]
    }
    def Cube "Kept" {}"""
    scene = read_scene(stage_file(body))
    assert [m.path for m in scene.meshes] == ["/World/Kept"]
    reasons = {s.path: s.reason for s in scene.skipped}
    assert reasons["/World/Hidden"] == "invisible" and "/World/Hidden/Child" not in reasons
    assert reasons["/World/Guide"] == "purpose guide" and reasons["/World/Proxy"] == "purpose proxy"
    assert "Capsule" in reasons["/World/Pill"]
    assert reasons["/World/Panel"] == ("PortalLight light is not supported (SphereLight, DistantLight, "
                                       "RectLight, DiskLight, CylinderLight, DomeLight)")
    assert "FogMediumAPI" in reasons["/World/Cloud"] and scene.medium is None
    assert [l.path for l in scene.lights] == ["/World/Lamp"]


def test_instance_proxies_and_payloads_are_read(stage_file, tmp_path):
    (tmp_path / "asset.usda").write_text('#usda 1.0\n(defaultPrim = "Asset")\ndef Xform "Asset" {\n'
                                         ' def Cube "Body" {\n  double size = 1\n }\n}\n')
    body = camera_usda() + LAMP + """
    def Xform "A" (
        instanceable = true
        references = @./asset.usda@
    ) {
        double3 xformOp:translate = (-2, 0, 0)
        uniform token[] xformOpOrder = ["xformOp:translate"]
    }
    def Xform "B" (
        instanceable = true
        references = @./asset.usda@
    ) {
        double3 xformOp:translate = (2, 0, 0)
        uniform token[] xformOpOrder = ["xformOp:translate"]
    }
    def Xform "C" (payload = @./asset.usda@) {}"""
    scene = read_scene(stage_file(body))
    centres = sorted(float(m.positions[..., 0].mean()) for m in scene.meshes)
    assert [m.path for m in sorted(scene.meshes, key=lambda m: m.path)] == \
        ["/World/A/Body", "/World/B/Body", "/World/C/Body"]
    assert np.allclose(centres, [-2, 0, 2])


def test_values_are_read_at_the_time_code(stage_file):
    body = camera_usda() + fog_usda(0.1, 0.9) + """
    def SphereLight "Lamp" {
        float inputs:intensity.timeSamples = { 1: 10, 2: 20 }
        double3 xformOp:translate.timeSamples = { 1: (0, 1, 0), 2: (0, 3, 0) }
        uniform token[] xformOpOrder = ["xformOp:translate"]
    }"""
    body = body.replace("float usdfog:extinction = 0.1", "float usdfog:extinction.timeSamples = { 1: 0.1, 2: 0.4 }")
    path = stage_file(body)
    at1, at2 = read_scene(path, time=1), read_scene(path, time=2)
    assert (at1.lights[0].intensity, at2.lights[0].intensity) == (10, 20)
    assert at1.lights[0].position[1] == 1 and at2.lights[0].position[1] == 3
    assert math.isclose(at2.medium.extinction, 0.4, rel_tol=1e-6)


def test_materials_map_to_phong(stage_file):
    body = camera_usda() + LAMP + """
    def Material "Shiny" {
        token outputs:surface.connect = </World/Shiny/S.outputs:surface>
        def Shader "S" {
            uniform token info:id = "UsdPreviewSurface"
            color3f inputs:diffuseColor = (0.6, 0.3, 0.1)
            color3f inputs:specularColor = (0.2, 0.2, 0.2)
            int inputs:useSpecularWorkflow = 1
            float inputs:roughness = 0.5
            token outputs:surface
        }
    }
    def Material "Metal" {
        token outputs:surface.connect = </World/Metal/S.outputs:surface>
        def Shader "S" {
            uniform token info:id = "UsdPreviewSurface"
            color3f inputs:diffuseColor = (0.9, 0.5, 0.2)
            float inputs:metallic = 1
            token outputs:surface
        }
    }
    def Cube "A" (prepend apiSchemas = ["MaterialBindingAPI"]) {
        rel material:binding = </World/Shiny>
    }
    def Cube "B" (prepend apiSchemas = ["MaterialBindingAPI"]) {
        rel material:binding = </World/Metal>
    }
    def Cube "C" {
        color3f[] primvars:displayColor = [(0.1, 0.7, 0.2)]
    }
    def Cube "D" {}"""
    a, b, c, d = (m.material for m in read_scene(stage_file(body)).meshes)
    assert a.source == "UsdPreviewSurface" and a.kd == pytest.approx((0.6, 0.3, 0.1))
    assert a.ks == pytest.approx((0.2, 0.2, 0.2)) and a.alpha == pytest.approx(0.25)
    assert b.kd == pytest.approx((0, 0, 0)) and b.ks == pytest.approx((0.9, 0.5, 0.2))  # metals: colour is specular
    assert c.source == "displayColor" and c.kd == pytest.approx((0.1, 0.7, 0.2)) and c.ks == (0, 0, 0)
    assert d.source == "default" and d.kd == pytest.approx((0.18, 0.18, 0.18))


def test_several_fog_volumes_are_refused(stage_file):
    body = camera_usda() + LAMP + fog_usda(0.1, 0.9) + fog_usda(0.1, 0.9).replace('"Fog"', '"Fog2"')
    with pytest.raises(SceneError, match="^/World/Fog, /World/Fog2: several fog Volumes"):
        read_scene(stage_file(body))


def test_fog_box_follows_the_volume_transform(stage_file):
    body = camera_usda() + LAMP + fog_usda(0.1, 0.9, lo=(-1, -1, -1), hi=(1, 1, 1)).replace(
        "float3[] extent", 'double3 xformOp:translate = (0, 0, -5)\n double3 xformOp:scale = (2, 1, 1)\n'
        ' uniform token[] xformOpOrder = ["xformOp:translate", "xformOp:scale"]\n float3[] extent')
    medium = read_scene(stage_file(body)).medium
    corner = medium.world_from_box @ np.array([1.0, 1.0, 1.0, 1.0])
    assert np.allclose(corner[:3], (2, 1, -4))


LINKED = """
    def SphereLight "Linked" (prepend apiSchemas = ["ColorSpaceAPI"]) {
        float inputs:intensity = 50
        float inputs:radius = 0.01
        color3f inputs:color = (1, 0.5, 0.25)
        uniform token colorSpace:name = "lin_ap1_scene"
        rel collection:lightLink:excludes = </World/Floor>
        uniform bool collection:shadowLink:includeRoot = 0
        double3 xformOp:translate = (0, 3, -5)
        uniform token[] xformOpOrder = ["xformOp:translate"]
    }"""

# ACEScg (AP1, D60 adapted to D65 as OCIO's built-in config does) to linear Rec.709: the matrix of
# the ACES documentation (S-2014-004's AP1 with the Bradford CAT), independent of OCIO.
AP1_TO_REC709 = np.array([[1.70505, -0.62179, -0.08326],
                          [-0.13026, 1.14080, -0.01055],
                          [-0.02400, -0.12897, 1.15297]])


def test_light_and_shadow_linking_are_warned_about_and_light_colour_spaces_read_through_ocio(stage_file, capsys):
    """A light whose collection:lightLink or collection:shadowLink says anything but "everything" is
    read as if it included everything, and every command that renders or fits it says so in one line
    naming the collection (the default collections, as on the plain light, say nothing). A light's
    colour authored in ACEScg (UsdColorSpaceAPI colorSpace:name lin_ap1_scene) is read into the
    rendering space, linear Rec.709, through OCIO."""
    from usdfog.cli import main
    stage = stage_file(camera_usda() + LINKED + sphere_light_usda("Plain", (1, 3, -5), 50)
                       + '\n    def Mesh "Floor" {\n        int[] faceVertexCounts = [4]\n'
                       '        int[] faceVertexIndices = [0, 1, 2, 3]\n'
                       '        point3f[] points = [(-5, 0, -9), (5, 0, -9), (5, 0, 1), (-5, 0, 1)]\n    }')
    scene = read_scene(stage)
    linked, plain = (next(l for l in scene.lights if l.path.endswith(n)) for n in ("Linked", "Plain"))
    assert [a.path for a in scene.approximated] == ["/World/Linked.collection:lightLink",
                                                    "/World/Linked.collection:shadowLink"]
    assert np.allclose(linked.color, AP1_TO_REC709 @ [1, 0.5, 0.25], atol=2e-3), linked.color
    assert linked.color_space == "ACEScg" and plain.color_space is None and plain.color == (1, 1, 1)
    capsys.readouterr()
    assert main(["render", str(stage), "-o", str(stage.with_suffix(".exr")), "--resolution", "16x12",
                 "--steps", "4"]) == 0
    warnings = [l for l in capsys.readouterr().err.splitlines() if "warning" in l]
    assert warnings == [
        "usdfog: warning: /World/Linked.collection:lightLink: the light illuminates only what it includes; usdfog "
        "renders neither light nor shadow linking: as if it included everything",
        "usdfog: warning: /World/Linked.collection:shadowLink: only what it includes casts the light's shadows; "
        "usdfog renders neither light nor shadow linking: as if it included everything"]



# A studio's own colour space, defined in the stage (UsdColorSpaceDefinitionAPI: linear, Adobe RGB
# (1998) primaries, D65) under a name OCIO's built-in config does not have.
WARM = """
    def Scope "Set" (prepend apiSchemas = ["ColorSpaceDefinitionAPI:warm"]) {
        uniform token colorSpaceDefinition:warm:name = "Studio Warm"
        uniform float2 colorSpaceDefinition:warm:redChroma = (0.64, 0.33)
        uniform float2 colorSpaceDefinition:warm:greenChroma = (0.21, 0.71)
        uniform float2 colorSpaceDefinition:warm:blueChroma = (0.15, 0.06)
        uniform float2 colorSpaceDefinition:warm:whitePoint = (0.3127, 0.329)
        uniform float colorSpaceDefinition:warm:gamma = 1
        uniform float colorSpaceDefinition:warm:linearBias = 0
        def SphereLight "Warm" (prepend apiSchemas = ["ColorSpaceAPI"]) {
            float inputs:intensity = 50
            float inputs:radius = 0.01
            color3f inputs:color = (1, 0.5, 0.25)
            uniform token colorSpace:name = "Studio Warm"
            double3 xformOp:translate = (0, 3, -5)
            uniform token[] xformOpOrder = ["xformOp:translate"]
        }
    }"""


def _rgb_to_xyz(red, green, blue, white=(0.3127, 0.3290)) -> np.ndarray:
    """The RGB -> XYZ matrix of a linear space from its primaries and white point (chromaticities)."""
    xyz = np.array([[x / y, 1.0, (1 - x - y) / y] for x, y in (red, green, blue)]).T
    scale = np.linalg.solve(xyz, np.array([white[0] / white[1], 1.0, (1 - white[0] - white[1]) / white[1]]))
    return xyz * scale


# Linear Adobe RGB (1998) to linear Rec.709, both D65: from the primaries, independent of OCIO.
ADOBE_TO_REC709 = (np.linalg.inv(_rgb_to_xyz((0.64, 0.33), (0.30, 0.60), (0.15, 0.06)))
                   @ _rgb_to_xyz((0.64, 0.33), (0.21, 0.71), (0.15, 0.06)))


def _studio_config(path: pathlib.Path) -> pathlib.Path:
    """OCIO's built-in CG config and one colour space more, the studio's "Studio Warm" (the same
    space as the stage defines it: the config's linear Adobe RGB under the studio's name)."""
    import PyOpenColorIO as ocio
    config = ocio.Config.CreateFromFile("ocio://cg-config-latest")
    warm = ocio.ColorSpace(ocio.REFERENCE_SPACE_SCENE, name="Studio Warm")
    warm.setTransform(ocio.ColorSpaceTransform(src="lin_adobergb_scene", dst="ACES2065-1"),
                      ocio.COLORSPACE_DIR_TO_REFERENCE)
    config.addColorSpace(warm)
    path.write_text(config.serialize())
    return path


def test_a_light_colour_space_only_the_chosen_config_has_is_read_through_it(stage_file, capsys, monkeypatch):
    """A light's colour space is looked up in the request's OCIO config (`usdfog --ocio-config`,
    the value every command hands the reader), not in OCIO's built-in one: through the studio's
    config the colour is converted into linear Rec.709; without it, one warning line names the
    attribute, the colour space and the config that lacks it, and the colour is read as it is."""
    import json

    from usdfog import images
    from usdfog.cli import main
    monkeypatch.delenv("OCIO", raising=False)
    stage = stage_file(camera_usda() + WARM)
    config = _studio_config(stage.parent / "studio.ocio")
    expected = ADOBE_TO_REC709 @ [1, 0.5, 0.25]
    light = read_scene(stage, colour=images.chosen(str(config))).lights[0]
    assert np.allclose(light.color, expected, atol=2e-3) and light.color_space == "Studio Warm", (light.color, expected)
    render = ["render", str(stage), "-o", str(stage.with_suffix(".exr")), "--resolution", "16x12", "--steps", "4"]
    capsys.readouterr()
    assert main(["--ocio-config", str(config), "inspect", str(stage), "--json"]) == 0
    shown = json.loads(capsys.readouterr().out)
    assert np.allclose(shown["lights"][0]["color"], expected, atol=2e-3) and shown["approximated"] == []
    assert main(["--ocio-config", str(config), *render]) == 0
    assert "warning" not in capsys.readouterr().err
    # Without it: OCIO's built-in config has no "Studio Warm".
    assert read_scene(stage).lights[0].color == (1, 0.5, 0.25)
    assert main(render) == 0
    assert [l for l in capsys.readouterr().err.splitlines() if "warning" in l] == [
        "usdfog: warning: /World/Set/Warm.inputs:color: its colour space 'Studio Warm' (UsdColorSpaceAPI "
        "colorSpace:name) is not one the OCIO config ocio://cg-config-latest (built-in) has; read as linear Rec.709"]
