"""`--aovs`: the fog as compositing layers that add up to the beauty."""

import numpy as np
import OpenEXR
import pytest

from usdfog import aovs
from usdfog.render import Quadrature, Renderer
from usdfog.usd.read import read_scene

from conftest import camera_usda, fog_usda, quad_usda, sphere_light_usda


@pytest.fixture
def scene(stage_file):
    body = (camera_usda(translate=(0, 1, 2)) + fog_usda(0.15, 0.8, 0.05, (-10, -1, -20), (10, 8, 5))
            + sphere_light_usda("Lamp", (-2.0, 1.5, -8.0), 300, color=(1, 0.7, 0.4), extra="bool inputs:normalize = 1")
            + sphere_light_usda("Other", (2.0, 3.5, -5.0), 200, extra="bool inputs:normalize = 1")
            + quad_usda("Floor", [(-10, -1, -20), (10, -1, -20), (10, -1, 5), (-10, -1, 5)])
            + quad_usda("Slat", [(-1, 2, -7), (2, 2, -7), (2, 2.3, -6), (-1, 2.3, -6)], color=(0.3, 0.3, 0.3)))
    return read_scene(stage_file(body))


def test_aov_layers_add_up_to_the_beauty(scene, tmp_path):
    with Renderer(scene, 48, 32) as renderer:
        result = aovs.render_frame(renderer, aovs=True)
        plain = renderer.render_frame(result.stats.quadrature).beauty
    path = aovs.write_aovs(tmp_path / "fog.exr", result.parts, scene, result.stats)
    exr = OpenEXR.File(str(path), separate_channels=True)   # (a `with` block empties header() on exit)
    header, channels = exr.header(), {k: v.pixels.copy() for k, v in exr.channels().items()}
    assert header["usdfogCamera"] == "/World/Camera" and "Gauss-Legendre" in header["usdfogQuadrature"]
    rgb = lambda layer: np.stack([channels[f"{layer}{c}"] for c in "RGB"], axis=-1).astype(np.float64)
    beauty, fog, surface = rgb(""), rgb("fog."), rgb("surface.")
    eps = np.finfo(np.float32).eps * 8 * np.abs(beauty).max()
    assert fog.max() > 0 and surface.max() > 0 and channels["transmittance.Y"].min() < 1
    # beauty = surface + fog, fog = ambient + the lights' in-scatter, surface = the lights' surface terms
    assert np.abs(surface + fog - beauty).max() <= eps
    assert np.abs(rgb("fog_ambient.") + rgb("fog_Lamp.") + rgb("fog_Other.") - fog).max() <= eps
    assert np.abs(rgb("surface_Lamp.") + rgb("surface_Other.") - surface).max() <= eps
    # the AOV render's beauty is the plain render's to float precision
    assert np.abs(beauty - plain).max() <= eps
    # the ambient layer is exactly rho L_m (1 - T)
    m = scene.medium
    expected = m.albedo * m.ambient * (1 - channels["transmittance.Y"].astype(np.float64))
    assert np.allclose(channels["fog_ambient.R"], expected, rtol=1e-5, atol=1e-8)


def test_progress_is_quiet_off_a_terminal(scene, capsys):
    import io
    stream = io.StringIO()
    progress = aovs.Progress(stream, after=0.0)
    with Renderer(scene, 48, 32) as renderer:
        renderer.render_frame(Quadrature(), progress=progress, tile_pixels=48 * 4)
    assert stream.getvalue() == ""
