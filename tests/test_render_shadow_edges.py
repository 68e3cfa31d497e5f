"""A ray with many shadow edges (shaders/scan.glsl): the frame quadrature keeps them all.

Along the left edge of examples/god_rays' leftmost shaft a camera ray runs nearly within the
shaft's shadow sheet and crosses the staircase of the shadow map's texels 40 to 60 times. The scan
kept 32 edges per ray and light and dropped the rest with the lit intervals after them: these
pixels rendered up to 57 display steps darker than a 4096-step march. A ray with more edges than
the scan keeps is counted, and the render says so: here with the scan's cap set back to 32
(quadrature.MAX_EDGES, the define the renderer passes frame.glsl).
"""

import re
from pathlib import Path

import numpy as np
import OpenEXR

from usdfog import aovs, camera
from usdfog.cli import main
from usdfog.render import Quadrature, Renderer
from usdfog.render import quadrature as quadrature_module
from usdfog.render import renderer as renderer_module
from usdfog.render.quadrature import display_steps
from usdfog.usd.read import read_scene

from conftest import camera_usda, fog_usda, quad_usda

STAGE = Path(__file__).resolve().parents[1] / "examples" / "god_rays" / "god_rays.usda"
# (x, y) at the stage's 600 x 400: the pixels that were farthest off (57 to 20 display steps)
EDGE_PIXELS = np.array([[125, 114], [120, 138], [115, 162], [117, 153], [112, 177], [110, 186], [107, 201],
                        [102, 225], [109, 192], [104, 216]], np.int32)


def test_a_ray_along_a_shadow_sheet_keeps_all_its_edges():
    scene = read_scene(STAGE)
    with Renderer(scene, *camera.default_resolution(scene.camera)) as renderer:
        # the quadrature choose_quadrature takes there at the default tolerance
        frame = renderer.render_frame_pixels(EDGE_PIXELS, Quadrature(panels=2, scan=renderer.map_scan()))
        fine = renderer.render_pixels(EDGE_PIXELS, steps=4096)
    # the march's own error here: 1024 steps are 0.7 display steps off 4096, and 4096 steps 0.1 off
    # 16384, from which the frame is 0.003 off at the three pixels farthest from the 4096-step march
    assert np.abs(display_steps(frame) - display_steps(fine)).max() < 0.5


def test_a_frame_counts_the_rays_whose_scan_dropped_edges(monkeypatch):
    scene = read_scene(STAGE)
    with Renderer(scene, *camera.default_resolution(scene.camera)) as renderer:
        quadrature = Quadrature(panels=2, scan=renderer.map_scan())
        renderer.render_frame(quadrature)
        assert renderer.last_frame.overflows == () and "dropped" not in renderer.last_frame.describe()
        monkeypatch.setattr(quadrature_module, "MAX_EDGES", 32)
        renderer.render_frame(quadrature)
    # 474 rays of this frame cross more than 32 edges, as scan.glsl's SCAN_STATS counted them
    # (usdfog/render/quadrature.py, MAX_EDGES): each is one ray of the one light
    assert renderer.last_frame.overflows == (("/World/Lights/Spot", 474),)
    assert "; 474 rays dropped shadow edges" in renderer.last_frame.describe()


def test_render_warns_of_dropped_edges_and_writes_them_in_the_exr(monkeypatch, capsys, tmp_path):
    monkeypatch.setattr(quadrature_module, "MAX_EDGES", 32)
    out = tmp_path / "god_rays.exr"
    assert main(["render", str(STAGE), "-o", str(out), "--resolution", "150x100"]) == 0
    err = capsys.readouterr().err
    warned = re.search(r"^usdfog: warning: /World/Lights/Spot: (\d+) rays \(pixel x emitter\) crossed more shadow "
                       r"edges than the visibility scan keeps", err, re.M)
    assert warned and int(warned[1]) > 0, err
    summary = f"; {warned[1]} rays dropped shadow edges"
    assert summary in err          # the summary line
    header = OpenEXR.File(str(out), header_only=True).header()
    assert summary in header["usdfogQuadrature"]


def test_a_dome_counts_its_rays_past_the_coarse_scans_cap(monkeypatch, stage_file):
    """The coarse scan of a dome's directions (COARSE_EDGES) counts its dropped edges as the exact one."""
    ground = quad_usda("Ground", [(-6, -1.5, -6), (-6, -1.5, 6), (6, -1.5, 6), (6, -1.5, -6)])
    blocker = quad_usda("Blocker", [(-0.6, 0.8, -0.6), (0.6, 0.8, -0.6), (0.6, 0.8, 0.6), (-0.6, 0.8, 0.6)])
    dome = '\n    def DomeLight "Sky" {\n        float inputs:intensity = 0.3\n    }'
    scene = read_scene(stage_file(camera_usda(translate=(0, 0.5, 8), focal=28) + ground + blocker + dome
                                  + fog_usda(0.1, 0.8, 0.0, (-5, -1.5, -5), (5, 3, 5))))
    with Renderer(scene, 48, 32, aovs.render_options()) as renderer:
        renderer.render_frame()
        assert renderer.last_frame.overflows == ()
        # a ray into the blocker's shadow and out again has two edges: one is kept
        monkeypatch.setattr(renderer_module, "COARSE_EDGES", 1)
        renderer.render_frame()
    (path, rays), = renderer.last_frame.overflows
    assert path == "/World/Sky" and 0 < rays <= 48 * 32 * len(renderer.emitters.lights)
