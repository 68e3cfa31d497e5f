"""Shared helpers: real .usda stages written to tmp_path, and renders through the real GL context."""

import functools
import textwrap

import numpy as np
import pytest

from usdfog import camera as cam
from usdfog.render import Renderer, RenderOptions
from usdfog.usd.read import read_scene

HEADER = """#usda 1.0
(
    defaultPrim = "World"
    metersPerUnit = 1
    upAxis = "Y"
)
"""


def camera_usda(translate=(0, 0, 0), rotate=(0, 0, 0), focal=20, aperture=(36, 24), clipping=(0.01, 1000)):
    return f"""
    def Camera "Camera" {{
        float focalLength = {focal}
        float horizontalAperture = {aperture[0]}
        float verticalAperture = {aperture[1]}
        float2 clippingRange = {tuple(clipping)}
        double3 xformOp:translate = {tuple(translate)}
        float3 xformOp:rotateXYZ = {tuple(rotate)}
        uniform token[] xformOpOrder = ["xformOp:translate", "xformOp:rotateXYZ"]
    }}"""


def fog_usda(extinction, albedo, ambient=0.0, lo=(-10, -10, -10), hi=(10, 10, 10)):
    return f"""
    def Volume "Fog" (prepend apiSchemas = ["FogMediumAPI"]) {{
        float usdfog:extinction = {extinction}
        float usdfog:albedo = {albedo}
        float usdfog:ambient = {ambient}
        float3[] extent = [{_t(lo)}, {_t(hi)}]
    }}"""


def _t(values):
    return "(" + ", ".join(repr(float(v)) for v in values) + ")"


def sphere_light_usda(name, position, intensity, radius=0.01, color=(1, 1, 1), extra=""):
    position = _t(position)
    return f"""
    def SphereLight "{name}" {{
        float inputs:intensity = {intensity}
        float inputs:radius = {radius}
        color3f inputs:color = {tuple(color)}
        bool treatAsPoint = 1
        double3 xformOp:translate = {position}
        uniform token[] xformOpOrder = ["xformOp:translate"]
        {extra}
    }}"""


def spot_light_usda(name, position, intensity, rotate, shaping: dict):
    """A normalized sphere light with ShapingAPI, its -Z (the cone's axis) turned by `rotate` (XYZ
    degrees), `shaping` its inputs:shaping: values by name ("cone:angle": 35; a tuple is a colour)."""
    lines = "".join(f"\n        {'color3f' if isinstance(v, tuple) else 'float'} inputs:shaping:{k} = {v}"
                    for k, v in shaping.items())
    light = sphere_light_usda(name, position, intensity, extra=f"""bool inputs:normalize = 1{lines}
        float3 xformOp:rotateXYZ = {tuple(rotate)}
        uniform token[] xformOpOrder = ["xformOp:translate", "xformOp:rotateXYZ"]""")
    light = light.replace(f'def SphereLight "{name}" {{',
                          f'def SphereLight "{name}" (prepend apiSchemas = ["ShapingAPI"]) {{')
    return light.replace('uniform token[] xformOpOrder = ["xformOp:translate"]\n', "", 1)


def distant_light_usda(name, intensity, color, rotate):
    """A normalized DistantLight along its -Z turned by `rotate` (XYZ degrees)."""
    return f"""
    def DistantLight "{name}" {{
        float inputs:intensity = {intensity}
        bool inputs:normalize = 1
        color3f inputs:color = {tuple(color)}
        float3 xformOp:rotateXYZ = {tuple(rotate)}
        uniform token[] xformOpOrder = ["xformOp:rotateXYZ"]
    }}"""


def quad_usda(name, corners, color=(0.5, 0.5, 0.5)):
    pts = ", ".join(str(tuple(c)) for c in corners)
    return f"""
    def Mesh "{name}" {{
        int[] faceVertexCounts = [4]
        int[] faceVertexIndices = [0, 1, 2, 3]
        point3f[] points = [{pts}]
        color3f[] primvars:displayColor = [{tuple(color)}]
    }}"""


def cube_usda(name, centre, size, color=(0.5, 0.5, 0.5)):
    """A closed UsdGeom Cube `size` (x, y, z) wide about `centre`."""
    return f"""
    def Cube "{name}" {{
        double size = 1
        double3 xformOp:translate = {_t(centre)}
        double3 xformOp:scale = {_t(size)}
        uniform token[] xformOpOrder = ["xformOp:translate", "xformOp:scale"]
        color3f[] primvars:displayColor = [{tuple(color)}]
    }}"""


def ground_slab_scenes(stage_file):
    """Two stages of one scene for a path tracer: a diffuse ground (kd 0.6) under a lamp, lit through a
    fog slab whose bottom face it lies on, and the same slab with its bottom 0.5 below the ground (fog
    under an opaque ground is unseen and unlit). A path tracer whose fog boundary coincides with the
    ground loses the fog from the ground's bounces (scene.Medium.boundary)."""
    ground = quad_usda("Ground", [(-6, -1.5, -6), (-6, -1.5, 6), (6, -1.5, 6), (6, -1.5, -6)], color=(0.6, 0.6, 0.6))
    body = camera_usda(translate=(0, 0.5, 8), focal=35) + ground + sphere_light_usda(
        "Lamp", (0, 2.4, 0.5), 400, extra="bool inputs:normalize = 1")
    return [read_scene(stage_file(body + fog_usda(0.25, 0.9, 0.0, (-4, bottom, -4), (4, 2, 4)), f"slab{-bottom}.usda"))
            for bottom in (-1.5, -2.0)]


def write_stage(folder, body: str, name: str = "scene.usda"):
    """The path of a stage written in `folder` whose /World holds `body`."""
    path = folder / name
    path.write_text(HEADER + 'def Xform "World" {\n' + textwrap.indent(textwrap.dedent(body), "    ") + "\n}\n")
    return path


@pytest.fixture
def stage_file(tmp_path):
    """write(body, name='scene.usda') -> path of a stage whose /World holds `body`."""
    return functools.partial(write_stage, tmp_path)


# -- the closing note: figures a test prints after the summary (screenshots, timings) -------------
# A test's own print is captured, and under pytest-xdist (./run.sh test runs the suite in two
# worker processes) a plugin registered in a worker never reaches the terminal. So a note travels
# as a user property of the test's report, which xdist sends to the controller, and the
# controller's terminal summary prints the notes, one section per title.

_NOTE = "usdfog closing note"
_NOTES: dict[str, list[str]] = {}


@pytest.fixture
def closing_note(record_property):
    """closing_note(title, line): `line` under the section `title` at the end of the run."""
    def note(title: str, line: str):
        record_property(_NOTE, (title, line))
    return note


def pytest_runtest_logreport(report):
    if report.when == "call":
        for key, value in report.user_properties:
            if key == _NOTE:
                title, line = value
                _NOTES.setdefault(title, []).append(line)


def pytest_terminal_summary(terminalreporter):
    for title, lines in _NOTES.items():
        terminalreporter.section(title)
        for line in lines:
            terminalreporter.write_line(line)


def render(path, width, height, layers=(), **options):
    scene = read_scene(path, layers=layers)
    with Renderer(scene, width, height, RenderOptions(**options)) as renderer:
        return scene, renderer.render()


def pixel_rays(scene, width, height):
    """Origins, directions (H*W, 3) through pixel centres, row-major like render()."""
    ys, xs = np.mgrid[0:height, 0:width]
    centres = np.stack([xs.ravel() + 0.5, ys.ravel() + 0.5], axis=1)
    return cam.primary_rays(scene.camera, width, height, centres)


def box_exit(origins, dirs, lo, hi):
    """Exit distance of rays starting inside the axis-aligned box lo..hi (an independent slab test)."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    with np.errstate(divide="ignore"):
        t_hi = np.where(dirs > 0, (hi - origins) / dirs, np.where(dirs < 0, (lo - origins) / dirs, np.inf))
    return t_hi.min(axis=1)
