"""The OCIO config: --ocio-config over $OCIO over the built-in one, any display and view of it."""

import numpy as np
import OpenImageIO as oiio
import PyOpenColorIO as ocio

from fitting import REPO, run

STAGE = REPO / "examples/street_lamps/street_lamps.usda"
RENDER = ["render", STAGE, "--resolution", "60x40", "--steps", "8"]


def _renamed_config(path):
    """The built-in studio config with its sRGB display and its linear Rec.709 colour space renamed,
    as a studio's own config names them: usdfog must find them by what they are, not by name."""
    text = ocio.Config.CreateFromFile("ocio://studio-config-latest").serialize()
    text = text.replace("sRGB - Display", "Studio Monitor").replace("Linear Rec.709 (sRGB)", "Linear BT.709")
    path.write_text(text)
    return path


def _pixels(path):
    return oiio.ImageBuf(str(path)).get_pixels(oiio.FLOAT)


def test_ocio_is_honoured_and_ocio_config_overrides_it(tmp_path, capsys, monkeypatch):
    assert run(capsys, *RENDER, "-o", tmp_path / "builtin.png")[0] == 0
    config = _renamed_config(tmp_path / "studio.ocio")
    monkeypatch.setenv("OCIO", str(config))
    code, _, err = run(capsys, *RENDER, "-o", tmp_path / "studio.png")
    assert code == 0, err
    # The same sRGB encoding of the same linear Rec.709, found under other names.
    assert np.abs(_pixels(tmp_path / "studio.png") - _pixels(tmp_path / "builtin.png")).max() <= 1 / 255
    code, _, err = run(capsys, *RENDER, "-o", tmp_path / "raw.png", "--view", "Raw")
    assert code == 0, err
    code, _, err = run(capsys, *RENDER, "-o", tmp_path / "x.png", "--view", "Nope")
    assert code == 2 and "'Nope' is not a view of the display 'Studio Monitor'" in err
    monkeypatch.setenv("OCIO", str(tmp_path / "missing.ocio"))
    code, _, err = run(capsys, *RENDER, "-o", tmp_path / "y.png")
    assert code == 3 and err == f"usdfog: error: OCIO config {tmp_path / 'missing.ocio'} ($OCIO): no such OCIO config file\n"
    code, _, err = run(capsys, "--ocio-config", "ocio://cg-config-latest", *RENDER, "-o", tmp_path / "z.png")
    assert code == 0, err
    assert np.array_equal(_pixels(tmp_path / "z.png"), _pixels(tmp_path / "builtin.png"))


def test_every_output_format_and_the_exr_s_colour_metadata(tmp_path, capsys):
    """EXR linear float with Rec.709 chromaticities and the colour space; PNG, JPEG, TIFF (16 bit)
    and DPX (10 bit) display-referred, all through OpenImageIO."""
    bits = {"png": 8, "jpg": 8, "tif": 16, "dpx": 10}
    for ext in ("exr", *bits):
        code, _, err = run(capsys, *RENDER, "-o", tmp_path / f"a.{ext}")
        assert code == 0, (ext, err)
    spec = oiio.ImageInput.open(str(tmp_path / "a.exr")).spec()
    assert spec.format == oiio.FLOAT and spec.getattribute("oiio:ColorSpace")
    assert np.allclose(spec.getattribute("chromaticities"), (0.64, 0.33, 0.30, 0.60, 0.15, 0.06, 0.3127, 0.3290))
    png = _pixels(tmp_path / "a.png")
    for ext, depth in bits.items():
        image = oiio.ImageInput.open(str(tmp_path / f"a.{ext}"))
        spec = image.spec()
        assert spec.get_int_attribute("oiio:BitsPerSample", 8 * spec.format.size()) == depth, ext
        image.close()
        # The same display values, to the coarser of the two quantisations (JPEG: its compression).
        assert np.abs(_pixels(tmp_path / f"a.{ext}") - png).mean() < (3 if ext == "jpg" else 0.6) / 255, ext


def test_an_exr_carries_the_camera_as_nuke_reads_it_and_the_time(tmp_path, capsys):
    """worldToCamera and worldToNDC, row-vector matrices (p_row @ M): the camera's position maps to
    the origin, and a point on the optical axis in front of it to NDC x = y = 0."""
    from usdfog import camera as cam
    from usdfog.usd.read import read_scene

    out = tmp_path / "a.exr"
    assert run(capsys, *RENDER, "-o", out, "--time", 3)[0] == 0
    spec = oiio.ImageInput.open(str(out)).spec()
    to_camera = np.array(spec.getattribute("worldToCamera")).reshape(4, 4)
    to_ndc = np.array(spec.getattribute("worldToNDC")).reshape(4, 4)
    assert spec.getattribute("usdfogTime") == "3"
    camera = read_scene(STAGE).camera
    eye = np.append(camera.world_from_camera[:3, 3], 1.0)
    assert np.allclose(eye @ to_camera, [0, 0, 0, 1], atol=1e-4)
    ahead = camera.world_from_camera @ np.array([0.0, 0.0, -10.0, 1.0])
    x, y, _, w = ahead @ to_ndc
    x0, x1, y0, y1 = cam.window(camera, 60, 40)
    assert np.allclose([x / w, y / w], [-(x1 + x0) / (x1 - x0), -(y1 + y0) / (y1 - y0)], atol=1e-4)


def test_any_display_of_the_config_and_its_views(tmp_path, capsys):
    """--display picks another display of the config; --view then accepts that display's views."""
    p3 = ["--display", "Display P3 - Display"]
    assert run(capsys, *RENDER, "-o", tmp_path / "srgb.png")[0] == 0
    code, _, err = run(capsys, *p3, *RENDER, "-o", tmp_path / "p3.png")
    assert code == 0, err
    # P3's primaries are wider: the same linear Rec.709 image encodes to other, less saturated values.
    assert np.abs(_pixels(tmp_path / "p3.png") - _pixels(tmp_path / "srgb.png")).max() > 4 / 255
    tone_mapped = ["--view", "ACES 2.0 - SDR 100 nits (P3 D65)"]   # a view of the P3 display only
    code, _, err = run(capsys, *p3, *RENDER, *tone_mapped, "-o", tmp_path / "aces.png")
    assert code == 0, err
    code, _, err = run(capsys, *RENDER, *tone_mapped, "-o", tmp_path / "no.png")
    assert code == 2 and "is not a view of the display 'sRGB - Display'" in err
    code, _, err = run(capsys, "--display", "Nope", *RENDER, "-o", tmp_path / "no.png")
    assert code == 3 and err.strip() == ("usdfog: error: --display 'Nope': not a display of the OCIO config "
                                         "ocio://cg-config-latest (built-in: sRGB - Display, Display P3 - Display, "
                                         "Display P3 HDR - Display, Gamma 2.2 Rec.709 - Display, Gamma 2.6 P3-D65 - "
                                         "Display, Rec.1886 Rec.709 - Display, Rec.2100-PQ - Display, "
                                         "ST2084-P3-D65 - Display)")
    assert not (tmp_path / "no.png").exists()
