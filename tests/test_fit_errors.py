"""Bad input to the fit: one line naming the thing, the documented exit code, no traceback, no
output, inputs untouched."""

import hashlib

import numpy as np
import pytest

from usdfog import images

from fitting import W, H, run, setup
from test_fit import LAMPS_TRUTH, _lamp_patterns


def _snapshot(folder):
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in folder.iterdir() if p.is_file()}


@pytest.fixture
def shot(tmp_path, capsys):
    stage = setup(tmp_path, "street_lamps", LAMPS_TRUTH, capsys)
    _lamp_patterns(capsys, stage)
    return stage


def _fails(capsys, stage, code, *words, args=()):
    before = _snapshot(stage.parent)
    got, out, err = run(capsys, "fit", stage, "--steps", 16, "--max-evals", 50, *args)
    lines = err.strip().splitlines()
    assert got == code, err
    assert len(lines) == 1 and lines[0].startswith("usdfog: error: ") and "Traceback" not in err, err
    for word in words:
        assert word in lines[0], (word, lines[0])
    assert _snapshot(stage.parent) == before             # no output, inputs untouched
    return lines[0]


def test_target_missing(shot, capsys):
    _fails(capsys, shot, 3, "nope.png", args=("--target", shot.parent / "nope.png"))


def test_target_is_a_directory(shot, capsys):
    (shot.parent / "dir.png").mkdir()
    _fails(capsys, shot, 3, "dir.png", args=("--target", shot.parent / "dir.png"))


def test_target_unreadable_garbage(shot, capsys):
    (shot.parent / "bad.jpg").write_bytes(b"not a jpeg at all")
    _fails(capsys, shot, 3, "bad.jpg", args=("--target", shot.parent / "bad.jpg"))


def test_target_all_black(shot, capsys):
    images.write_image(shot.parent / "black.exr", np.zeros((H, W, 3), np.float32))
    _fails(capsys, shot, 3, "black.exr", "all black", args=("--target", shot.parent / "black.exr"))


def test_target_with_nan(shot, capsys):
    pixels = np.full((H, W, 3), 0.5, np.float32)
    pixels[3, 4, 1] = np.nan
    images.write_image(shot.parent / "nan.exr", pixels)
    _fails(capsys, shot, 3, "nan.exr", "non-finite", args=("--target", shot.parent / "nan.exr"))


def test_pattern_outside_its_image(shot, capsys):
    # Refused where it is drawn ...
    code, _, err = run(capsys, "pattern", "add", shot, "fog", "--scene", f"10,10:{W + 40},10", "--target", "10,10:20,10")
    assert code == 2 and err.strip() == f"usdfog: error: --scene: point {W + 40},10 lies outside its image ({W}x{H})"
    # ... and where a hand-written layer holds it.
    layer = shot.parent / "outside.usda"
    layer.write_text('#usda 1.0\nover "UsdFogFit" {\n    def FogControlPattern "fog" {\n'
                     '        uniform token usdfog:pattern:kind = "fog"\n'
                     f'        uniform float2 usdfog:pattern:scene:start = (10, 10)\n'
                     f'        uniform float2 usdfog:pattern:scene:end = ({W + 40}, 10)\n'
                     '        uniform float2 usdfog:pattern:target:start = (10, 10)\n'
                     '        uniform float2 usdfog:pattern:target:end = (20, 10)\n    }\n}\n')
    _fails(capsys, shot, 4, "/UsdFogFit/fog", "outside the scene image", args=("--layer", layer))


def test_pattern_with_zero_samples(shot, capsys):
    assert run(capsys, "pattern", "add", shot, "fog", "--scene", "1,1:5,5", "--target", "1,1:5,5",
               "--samples", 0)[0] == 2
    layer = shot.parent / "zero.usda"
    layer.write_text('#usda 1.0\nover "UsdFogFit" {\n def FogControlPattern "empty" {\n'
                     ' uniform token usdfog:pattern:kind = "fog"\n uniform int usdfog:pattern:samples = 0\n }\n}\n')
    _fails(capsys, shot, 4, "/UsdFogFit/empty", "sample", args=("--layer", layer))


def test_ray_pattern_naming_a_missing_light(shot, capsys):
    code, _, err = run(capsys, "pattern", "add", shot, "ray", "--light", "/World/Nope", "--scene", "5,5",
                       "--target", "1,1:5,5")
    assert code == 4 and "/World/Nope" in err and len(err.strip().splitlines()) == 1
    layer = shot.parent / "ray.usda"
    layer.write_text('#usda 1.0\nover "UsdFogFit" {\n def FogControlPattern "beam" {\n'
                     ' uniform token usdfog:pattern:kind = "ray"\n rel usdfog:pattern:light = </World/Nope>\n'
                     ' uniform float2 usdfog:pattern:scene:end = (5, 5)\n'
                     ' uniform float2 usdfog:pattern:target:end = (5, 5)\n }\n}\n')
    _fails(capsys, shot, 4, "/UsdFogFit/beam", "/World/Nope", args=("--layer", layer))


def test_no_patterns(tmp_path, capsys):
    stage = setup(tmp_path, "street_lamps", LAMPS_TRUTH, capsys)
    _fails(capsys, stage, 4, "no control patterns")


def test_light_to_fit_that_is_not_a_light(shot, capsys):
    # Refused where it is set ...
    code, _, err = run(capsys, "pattern", "settings", shot, "--fit-light", "/World/Geometry/Road")
    assert code == 4 and err.strip() == "usdfog: error: --fit-light /World/Geometry/Road: is a Mesh, not a light"
    # ... and where a hand-written layer sets it.
    layer = shot.parent / "lights.usda"
    layer.write_text('#usda 1.0\nover "UsdFogFit" {\n    rel usdfog:fit:lights = </World/Geometry/Road>\n}\n')
    _fails(capsys, shot, 4, "/World/Geometry/Road", "not a light", args=("--layer", layer))


def test_render_that_is_not_finite(shot, capsys):
    layer = shot.parent / "hot.usda"
    layer.write_text('#usda 1.0\nover "World" {\n over "Lights" {\n over "LampLeft" {\n'
                     ' float inputs:intensity = 3e38\n float inputs:exposure = 60\n }\n }\n}\n')
    _fails(capsys, shot, 6, "non-finite", args=("--layer", layer))
    _fails(capsys, shot, 6, "non-finite", args=("--layer", layer, "--trials", "pixels"))


@pytest.mark.parametrize("where", ["directory", "proc"])
def test_output_path_not_writable(shot, capsys, where):
    out = shot.parent / "out.usda"
    if where == "directory":
        out.mkdir()
    else:
        out = "/proc/usdfog-fit.usda"
    _fails(capsys, shot, 5, str(out) if where == "proc" else "out.usda", args=("--out", out))


def test_into_a_shot_that_does_not_compose_the_stage(shot, capsys):
    other = shot.parent / "other.usda"
    other.write_text('#usda 1.0\ndef Xform "Elsewhere" {}\n')
    _fails(capsys, shot, 3, "other.usda", "does not compose", args=("--into", other))
