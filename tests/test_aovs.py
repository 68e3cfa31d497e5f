"""`--aovs`: the fog as compositing layers that add up to the beauty."""

import numpy as np
import OpenEXR
import pytest

from usdfog import aovs
from usdfog.cli import main
from usdfog.render import Quadrature, Renderer
from usdfog.usd.read import read_scene

from conftest import camera_usda, fog_usda, quad_usda, sphere_light_usda


@pytest.fixture
def stage(stage_file):
    body = (camera_usda(translate=(0, 1, 2)) + fog_usda(0.15, 0.8, 0.05, (-10, -1, -20), (10, 8, 5))
            + sphere_light_usda("Lamp", (-2.0, 1.5, -8.0), 300, color=(1, 0.7, 0.4), extra="bool inputs:normalize = 1")
            + sphere_light_usda("Other", (2.0, 3.5, -5.0), 200, extra="bool inputs:normalize = 1")
            + quad_usda("Floor", [(-10, -1, -20), (10, -1, -20), (10, -1, 5), (-10, -1, 5)])
            + quad_usda("Slat", [(-1, 2, -7), (2, 2, -7), (2, 2.3, -6), (-1, 2.3, -6)], color=(0.3, 0.3, 0.3)))
    return stage_file(body)


@pytest.fixture
def scene(stage):
    return read_scene(stage)


def test_aov_layers_add_up_to_the_beauty(scene, tmp_path):
    with Renderer(scene, 48, 32, aovs.render_options()) as renderer:      # the `render` command's quadrature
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


def test_progress_off_a_terminal_is_log_lines_not_a_bar(scene):
    """No terminal: lines of percent and elapsed time (every `every` s; 0 here: every tile), never the
    bar's carriage returns and escape codes."""
    import io
    stream = io.StringIO()
    progress = aovs.Progress(stream, after=0.0, every=0.0)
    with Renderer(scene, 48, 32) as renderer:
        renderer.render_frame(Quadrature(), progress=progress, tile_pixels=48 * 4)
    progress.close()
    text = stream.getvalue()
    assert "\r" not in text and "\033" not in text
    lines = text.splitlines()
    assert lines[0].startswith("usdfog: render: setting up (shadow maps, the quadrature), ")
    assert lines[-1].startswith("usdfog: render: 8/8 tiles, 100%, ") and lines[-1].endswith(" s elapsed")


FIT = """#usda 1.0
over "World" {
    over "Fog" {
        float usdfog:extinction = 0.3
        float usdfog:albedo = 0.7
        float usdfog:ambient = 0.2
    }
}
"""


def _channels(path):
    exr = OpenEXR.File(str(path), separate_channels=True)
    return {k: v.pixels.astype(np.float64) for k, v in exr.channels().items()}


def test_the_fog_of_a_layer_named_on_the_command_line_as_an_element_over_a_plate(stage, tmp_path, capsys):
    """`render --layer FIT --aovs`: the fog that FIT sets, alone, as a premultiplied element (A = 1 - T):
    over the plate seen through it (here usdfog's own, the surface layer / T) it is the beauty, the
    README's Nuke merge (Shuffle fog to rgba, Merge over)."""
    fit = tmp_path / "fit.usda"
    fit.write_text(FIT)
    out, plain = tmp_path / "fog.exr", tmp_path / "plain.exr"
    assert main(["render", str(stage), "--layer", str(fit), "--aovs", "-o", str(out), "--resolution", "48x32"]) == 0
    assert main(["render", str(stage), "--aovs", "-o", str(plain), "--resolution", "48x32"]) == 0
    c = _channels(out)
    rgb = lambda layer: np.stack([c[f"{layer}{k}"] for k in "RGB"], axis=-1)
    T, alpha = c["transmittance.Y"], c["fog.A"]
    assert np.abs(alpha - (1 - T)).max() <= 1e-6
    seen = T > 1e-3
    plate = rgb("surface.")[seen] / T[seen, None]
    comp = rgb("fog.")[seen] + (1 - alpha[seen, None]) * plate      # Nuke's over: A + B (1 - a)
    beauty = rgb("")[seen]
    assert np.abs(comp - beauty).max() <= 1e-5 * np.abs(beauty).max()
    # The element is the layer's fog, not the stage's: its ambient part is rho L_m (1 - T) with the
    # layer's values, and it is thicker than the stage's own.
    m = read_scene(stage, layers=[fit]).medium
    assert (m.extinction, m.albedo, m.ambient) == pytest.approx((0.3, 0.7, 0.2))
    assert np.allclose(c["fog_ambient.G"], m.albedo * m.ambient * (1 - T), rtol=1e-5, atol=1e-8)
    assert (T <= _channels(plain)["transmittance.Y"] + 1e-7).all() and T.min() < _channels(plain)["transmittance.Y"].min()


def test_the_aov_file_has_the_beauty_exr_s_camera_matrices_chromaticities_and_colour_space(stage, tmp_path):
    """One header for both EXRs. worldToCamera and worldToNDC in OpenEXR's layout (Imath M44f,
    row-vector: p_row @ M, the translation in the last row; Nuke reads them so): the camera's
    position maps to the origin, a point on its axis ahead to NDC (0, 0) shifted by the window's
    offset, in the AOV file as in the beauty (the AOV file once stored them transposed)."""
    from usdfog import camera as cam
    from usdfog.images import REC709_CHROMATICITIES

    beauty, layered = tmp_path / "beauty.exr", tmp_path / "aovs.exr"
    assert main(["render", str(stage), "-o", str(beauty), "--resolution", "48x32"]) == 0
    assert main(["render", str(stage), "--aovs", "-o", str(layered), "--resolution", "48x32"]) == 0
    headers = [OpenEXR.File(str(p), header_only=True).header() for p in (beauty, layered)]
    camera = read_scene(stage).camera
    eye = np.append(camera.world_from_camera[:3, 3], 1.0)
    ahead = camera.world_from_camera @ np.array([0.0, 0.0, -7.0, 1.0])
    x0, x1, y0, y1 = cam.window(camera, 48, 32)
    for header in headers:
        to_camera, to_ndc = np.asarray(header["worldToCamera"]), np.asarray(header["worldToNDC"])
        assert to_camera.shape == to_ndc.shape == (4, 4)
        assert np.allclose(eye @ to_camera, [0, 0, 0, 1], atol=1e-5)
        assert np.allclose(to_camera[3, :3], -eye[:3] @ to_camera[:3, :3], atol=1e-5)  # the translation's row
        x, y, _, w = ahead @ to_ndc
        assert np.allclose([x / w, y / w], [-(x1 + x0) / (x1 - x0), -(y1 + y0) / (y1 - y0)], atol=1e-5)
        assert np.allclose(header["chromaticities"], REC709_CHROMATICITIES)
    for key in ("worldToCamera", "worldToNDC", "chromaticities"):
        assert np.array_equal(np.asarray(headers[0][key]), np.asarray(headers[1][key])), key
    assert headers[0]["colorInteropID"] == headers[1]["colorInteropID"] == "lin_rec709_scene"
    assert headers[0]["usdfogCamera"] == headers[1]["usdfogCamera"] == "/World/Camera"


def test_the_render_command_s_quadrature_is_one_value_from_the_option_to_the_renderer(stage, scene, tmp_path, capsys):
    """`--steps` and `--tolerance` each go into RenderOptions once (aovs.render_options) and nowhere
    else: what `render` writes is, bit for bit, the renderer's own frame for those options (the
    fixed-step march; the quadrature chosen for the tolerance, with that tolerance in the header)."""
    from usdfog.images import read_exr
    from usdfog.render import RenderOptions

    def written(*options) -> tuple[np.ndarray, dict]:
        out = tmp_path / f"{len(list(tmp_path.iterdir()))}.exr"
        assert main(["render", str(stage), "--resolution", "48x32", *options, "-o", str(out)]) == 0
        with OpenEXR.File(str(out), header_only=True) as exr:
            header = dict(exr.header())
        return read_exr(out), header

    with Renderer(scene, 48, 32, RenderOptions(steps=12)) as renderer:
        fixed = renderer.march_frame()
    image, header = written("--steps", "12")
    assert np.array_equal(image, fixed) and header["usdfogQuadrature"] == "12 fixed steps"
    with Renderer(scene, 48, 32, RenderOptions(tolerance=0.1)) as renderer:
        quadrature, change = renderer.choose_quadrature(0.1)
        to_tolerance = renderer.render_frame(quadrature, change=change, cull=0.1).beauty
    image, header = written("--tolerance", "0.1")
    assert np.array_equal(image, to_tolerance) and header["usdfogTolerance"].startswith("0.1/255 display")
    capsys.readouterr()         # the renders' own lines ("wrote ...")
    assert main(["render", str(stage), "--steps", "4", "--tolerance", "0.1", "-o", str(tmp_path / "x.exr")]) == 2
    assert capsys.readouterr().err == "usdfog: error: --tolerance: give --steps or --tolerance, not both\n"
