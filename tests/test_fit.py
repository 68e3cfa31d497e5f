"""Fits against known truth: targets rendered from hidden values, recovered from the stage's own."""

import hashlib
import json
import math

import numpy as np
import pytest
import OpenImageIO as oiio
from pxr import Sdf, Usd

from usdfog import images
from usdfog.usd.read import read_scene

from fitting import W, H, add, emissions, fit, light_pixels, medium, overs, run, setup, validation_errors

LAMPS = {"LampLeft": (420, (1.0, 0.55, 0.3)), "LampCentre": (220, (0.6, 0.8, 1.0))}   # intensity, colour
LAMPS_TRUTH = overs(LAMPS, extinction=0.09, albedo=0.75, ambient=0.05)


def _lamp_patterns(capsys, stage, glow=True, fog=True, size=(W, H), rings=3, samples=12):
    w, h = size
    s = w / W
    if glow:
        for centre in light_pixels(stage, size).values():
            add(capsys, stage, "glow", [centre, centre + (12 * s, 0)], None, "--rings", rings, "--samples", samples)
    if fog:  # along the road, near to far; across the far kerb; across the sky, where the fog's
        # ambient glow is seen against the lamps' airlight
        count = 16 * (samples // 12)
        add(capsys, stage, "fog", [(w / 2, h - 1), (w / 2, h * 0.55)], None, "--samples", count)
        add(capsys, stage, "fog", [(4 * s, h - 4 * s), (w * 0.4, h * 0.6)], None, "--samples", count)
        add(capsys, stage, "fog", [(2 * s, 6 * s), (w - 2 * s, 6 * s)], None, "--samples", count)


def _sha(path):
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_glow_and_fog_lines_recover_every_parameter(tmp_path, capsys):
    stage = setup(tmp_path, "street_lamps", LAMPS_TRUTH, capsys)
    _lamp_patterns(capsys, stage)
    before = {p: _sha(p) for p in (stage, tmp_path / "target.exr", tmp_path / "truth.usda")}
    result = fit(capsys, stage)
    out = tmp_path / "street_lamps.fogfit.usda"
    assert result["output"] == str(out) and out.exists()
    assert result["undetermined"] == {}
    truth, fitted = emissions(stage, [tmp_path / "truth.usda"]), emissions(stage, [out])
    for path in truth:
        assert np.allclose(fitted[path], truth[path], rtol=0.02), (path, fitted[path], truth[path])
    assert np.allclose(medium(stage, [out]), medium(stage, [tmp_path / "truth.usda"]), rtol=0.02)
    assert result["objective"]["final"] < 1e-3 * result["objective"]["initial"]
    assert {p: _sha(p) for p in before} == before            # inputs untouched


def test_fit_layer_is_a_clean_override(tmp_path, capsys):
    stage = setup(tmp_path, "street_lamps", LAMPS_TRUTH, capsys)
    _lamp_patterns(capsys, stage)
    result = fit(capsys, stage, "--max-evals", 400)
    layer = Sdf.Layer.FindOrOpen(result["output"])
    specs = []
    layer.Traverse(layer.pseudoRoot.path, lambda p: specs.append(layer.GetObjectAtPath(p)))
    prims = [s for s in specs if isinstance(s, Sdf.PrimSpec)]
    source = Usd.Stage.Open(str(stage))
    # Only overs on the stage's prims; new prims are the fog's box and material for other renderers.
    assert prims and all(p.specifier == Sdf.SpecifierOver for p in prims if source.GetPrimAtPath(p.path))
    assert {str(p.path) for p in prims if not source.GetPrimAtPath(p.path)} >= {"/World/UsdFogBox", "/World/UsdFogMaterial"}
    written = {str(s.path) for s in specs if isinstance(s, Sdf.AttributeSpec)}
    assert written >= set(result["parameters"]) and "/World/Fog.usdfog:extinction" in written
    assert layer.defaultPrim == "World"
    assert layer.pseudoRoot.GetInfo("metersPerUnit") == 1 and layer.pseudoRoot.GetInfo("upAxis") == "Y"
    assert layer.pseudoRoot.GetInfo("timeCodesPerSecond") == source.GetTimeCodesPerSecond()
    info = layer.customLayerData["usdfog"]
    assert info["evaluations"] == result["evaluations"] and math.isclose(info["objectiveFinal"],
                                                                         result["objective"]["final"])
    # Paths relative to the layer, with who made it, where and when, and the medium's units.
    assert info["stage"] == "./street_lamps.usda" and "./street_lamps.usda" in info["sha256"]
    assert info["user"] and info["host"] and info["date"].endswith("+00:00")
    assert all(kind in info["lightUnits"] for kind in ("SphereLight", "DistantLight", "RectLight", "DiskLight",
                                                       "CylinderLight", "DomeLight")), info["lightUnits"]
    assert info["mediumUnits"]["usdfog:extinction"] == "per scene unit (metersPerUnit 1: x / 1 per metre)"


SHOT = """#usda 1.0
(
    defaultPrim = "World"
    metersPerUnit = 1
    upAxis = "Y"
    subLayers = [@./lighting.usda@, @./street_lamps.usda@]
)
over "World" {
    over "Lights" {
        over "LampRight" {
            float inputs:intensity = 123
        }
    }
}
"""


def test_into_a_shot_that_references_the_stage_writes_the_overs_where_it_does(tmp_path, capsys):
    """The shot holds the stage under /Shot/Env (a reference): the layer's overs go there, and the
    composed shot shows the fitted values. Two references are refused, naming both places."""
    stage = setup(tmp_path, "street_lamps", LAMPS_TRUTH, capsys)
    _lamp_patterns(capsys, stage)
    shot = tmp_path / "shot.usda"
    shot.write_text('#usda 1.0\ndef Xform "Shot" {\n    def Xform "Env" (references = @./street_lamps.usda@</World>) {}\n}\n')
    result = fit(capsys, stage, "--into", shot)
    layer = Sdf.Layer.FindOrOpen(result["output"])
    assert layer.GetPrimAtPath("/Shot/Env/Fog") and not layer.GetPrimAtPath("/World")
    composed = Usd.Stage.Open(str(shot))
    extinction = composed.GetAttributeAtPath("/Shot/Env/Fog.usdfog:extinction").Get()
    assert math.isclose(extinction, result["parameters"]["/World/Fog.usdfog:extinction"], rel_tol=1e-6)

    twice = tmp_path / "twice.usda"
    twice.write_text('#usda 1.0\ndef Xform "A" (references = @./street_lamps.usda@</World>) {}\n'
                     'def Xform "B" (references = @./street_lamps.usda@</World>) {}\n')
    code, _, err = run(capsys, "fit", stage, "--steps", 48, "--into", twice, "--out", tmp_path / "b.usda")
    assert code == 4 and err.strip() == (f"usdfog: error: --into {twice}: brings the stage in at /A, /B; a fit layer "
                                         "can follow one sublayer, reference or payload of it (fit into the asset's "
                                         "own layer stack instead)")
    assert not (tmp_path / "b.usda").exists()


def test_into_a_shot_inserts_the_layer_strongest_once_and_validates(tmp_path, capsys):
    stage = setup(tmp_path, "street_lamps", LAMPS_TRUTH, capsys)
    _lamp_patterns(capsys, stage)
    (tmp_path / "lighting.usda").write_text('#usda 1.0\nover "World" {}\n')
    shot = tmp_path / "shot.usda"
    shot.write_text(SHOT)
    for _ in range(2):  # idempotent
        code, out, err = run(capsys, "fit", stage, "--into", shot, "--max-evals", 300, "--steps", 48)
        assert code == 0, err
    layer = Sdf.Layer.FindOrOpen(str(shot))
    layer.Reload()
    assert list(layer.subLayerPaths) == ["./street_lamps.fogfit.usda", "./lighting.usda", "./street_lamps.usda"]
    # The shot's own opinion on LampRight still wins, and usdfog says so.
    assert "LampRight.inputs:intensity" in err and "still wins" in err
    composed = Usd.Stage.Open(str(shot))
    fog = composed.GetPrimAtPath("/World/Fog")
    stack = fog.GetAttribute("usdfog:extinction").GetPropertyStack()
    assert stack[0].layer.realPath == str(tmp_path / "street_lamps.fogfit.usda")
    assert validation_errors(composed) == []


def test_glow_lines_against_the_sky_leave_albedo_undetermined(tmp_path, capsys, stage_file):
    """Where the glow samples see only airlight, rho scales every light and L_m alike: the fit must
    say rho is undetermined, and still recover what is determined, the products rho * emission."""
    from conftest import camera_usda, fog_usda, sphere_light_usda
    body = camera_usda(aperture=(36, 24)) + fog_usda(0.05, 0.9, 0.0, (-20, -20, -40), (20, 20, 5)) \
        + sphere_light_usda("A", (-2, 0.5, -8), 300, color=(1, 0.8, 0.6), extra="bool inputs:normalize = 1") \
        + sphere_light_usda("B", (2.5, -0.5, -12), 200, color=(0.7, 0.8, 1.0), extra="bool inputs:normalize = 1")
    stage = stage_file(body, "sky.usda")
    truth = ('over "World" {\n over "A" {\n float inputs:intensity = 450\n }\n'
             ' over "Fog" {\n float usdfog:extinction = 0.12\n float usdfog:albedo = 0.6\n }\n}\n')
    (tmp_path / "truth.usda").write_text("#usda 1.0\n" + truth)
    code, _, err = run(capsys, "render", stage, "--layer", tmp_path / "truth.usda", "-o", tmp_path / "t.exr",
                       "--resolution", f"{W}x{H}", "--steps", 48)
    assert code == 0, err
    run(capsys, "pattern", "settings", stage, "--target-image", tmp_path / "t.exr", "--scene-resolution", f"{W}x{H}")
    for centre in light_pixels(stage).values():
        add(capsys, stage, "glow", [centre, centre + (14, 0)], None, "--rings", 4, "--samples", 12)
    result = fit(capsys, stage)
    assert "/World/Fog.usdfog:albedo" in result["undetermined"]
    assert "/World/Fog.usdfog:albedo" not in result["parameters"]
    out = tmp_path / "sky.fogfit.usda"
    truth_rho, fit_rho = medium(stage, [tmp_path / "truth.usda"])[1], medium(stage, [out])[1]
    truth_e, fit_e = emissions(stage, [tmp_path / "truth.usda"]), emissions(stage, [out])
    for path in truth_e:
        assert np.allclose(fit_rho * fit_e[path], truth_rho * truth_e[path], rtol=0.02), (result["undetermined"], result["parameters"], result["uncertainty"])
    assert math.isclose(medium(stage, [out])[0], 0.12, rel_tol=0.02)


PIER_TRUTH = overs(extinction=0.032)


def _pier_patterns(capsys, stage):
    """Fog lines down the pier's sides and its deck, picked on a 600 x 400 render."""
    s = W / 600
    for a, b in [((150, 280), (300, 185)), ((445, 280), (300, 185)), ((300, 399), (300, 180))]:
        add(capsys, stage, "fog", [(a[0] * s, a[1] * s), (b[0] * s, b[1] * s)], None, "--samples", 32)


def test_fog_lines_alone_fit_the_fog_and_hold_what_they_cannot_see(tmp_path, capsys):
    """Saturation barely changes when the lights are scaled, and albedo and ambient trade off in it:
    fog lines alone cannot tell those apart. The fit must say so, keep them at the stage's values,
    and fit sigma_t given them (the stage's values are the truth here, so sigma_t must come out)."""
    stage = setup(tmp_path, "foggy_pier", PIER_TRUTH, capsys)
    _pier_patterns(capsys, stage)
    result = fit(capsys, stage)
    held = result["undetermined"]
    assert any(name.endswith(".emission") for name in held)
    for name, u in held.items():
        assert name not in result["parameters"] and u["kept"] == "stage"
    assert math.isclose(result["parameters"]["/World/Fog.usdfog:extinction"], 0.032, rel_tol=0.02)
    out = tmp_path / "foggy_pier.fogfit.usda"
    stage_e, fitted = emissions(stage), emissions(stage, [out])
    for path in stage_e:
        if any(n.startswith(path + ".emission") for n in held):
            assert np.allclose(fitted[path], stage_e[path], rtol=1e-6)


def test_jpeg_target_with_clipped_lamp_cores(tmp_path, capsys):
    """A JPEG (quality 90, 4:2:0 chroma) of the target at half the default 600-pixel width (300x200,
    a quarter of the pixels: 36 s at load about 15, where 600x400 took 91 s at load 20-26; every value within 1.1%):
    clipped lamp cores, 8-bit quantisation and block artefacts. Every parameter within 5% of the truth."""
    size = (300, 200)
    stage = setup(tmp_path, "street_lamps", LAMPS_TRUTH, capsys, size=size)
    encoded = images.display_encode(images.read_exr(tmp_path / "target.exr"))
    jpeg = tmp_path / "target.jpg"
    buf = oiio.ImageBuf(oiio.ImageSpec(*size, 3, oiio.FLOAT))
    buf.set_pixels(oiio.ROI(), encoded)
    buf.specmod().attribute("Compression", "jpeg:90")
    assert buf.write(str(jpeg), "uint8")
    target = images.read_target(jpeg)
    assert target.clipped.any()                               # the lamp cores clip
    _lamp_patterns(capsys, stage, size=size, rings=5, samples=24)
    result = fit(capsys, stage, "--target", jpeg)
    assert result["undetermined"] == {}
    out = tmp_path / "street_lamps.fogfit.usda"
    truth, fitted = emissions(stage, [tmp_path / "truth.usda"]), emissions(stage, [out])
    for path in truth:
        assert np.allclose(fitted[path], truth[path], rtol=0.05), (path, fitted[path] / truth[path] - 1)
    got, want = medium(stage, [out]), medium(stage, [tmp_path / "truth.usda"])
    assert np.allclose(got, want, rtol=0.05), got / want - 1


RAYS_TRUTH = overs({"Spot": (8500, (1.0, 0.8, 0.6))}, extinction=0.13)


def _ray_patterns(capsys, stage) -> str:
    """Ray lines from the spot's projected position (computed, not clicked) to end points picked on a
    600 x 400 render: along lit shafts, between them, on the floor. Returns the spot's path."""
    s = W / 600
    ends = [(90, 280), (150, 280), (215, 282), (300, 285), (480, 292), (120, 300), (260, 300), (590, 200),
            (590, 90), (420, 330)]
    light = "/World/Lights/Spot"
    lx, ly = light_pixels(stage)[light]
    for x, y in ends:
        code, out, err = run(capsys, "pattern", "add", stage, "ray", "--light", light, "--scene",
                             f"{x * s},{y * s}", "--target", f"{lx},{ly}:{x * s},{y * s}", "--samples", 24)
        assert code == 0, err
    return light


def test_ray_lines_recover_the_light_and_extinction(tmp_path, capsys):
    """Ray lines start at the light's projected position (computed, not clicked) and run along the
    shafts and the shadows between them, out to the lit floor."""
    stage = setup(tmp_path, "god_rays", RAYS_TRUTH, capsys)
    light = _ray_patterns(capsys, stage)
    result = fit(capsys, stage)
    out = tmp_path / "god_rays.fogfit.usda"
    truth, fitted = emissions(stage, [tmp_path / "truth.usda"]), emissions(stage, [out])
    assert f"{light}.inputs:intensity" in result["parameters"]
    assert np.allclose(fitted[light], truth[light], rtol=0.02), fitted[light] / truth[light] - 1
    assert math.isclose(result["parameters"]["/World/Fog.usdfog:extinction"], 0.13, rel_tol=0.02)


_RAY_ENDS = [(90, 280), (150, 280), (215, 282), (300, 285), (480, 292), (120, 300), (260, 300), (590, 200),
             (590, 90), (420, 330)]       # on a 600 x 400 render, as _ray_patterns's


def _truth_errors(stage, tmp_path, result) -> dict[str, float]:
    """Each reported parameter's actual error, in its uncertainty's terms: the fog's values, and a
    light's mean emission and log colour ratios (params.ratios)."""
    from usdfog.fit.params import emission_names, ratios
    truth = tmp_path / "truth.usda"
    errors = {}
    want_m, got_m = read_scene(stage, layers=[truth]).medium, read_scene(stage, layers=[result["output"]]).medium
    for name in ("extinction", "albedo", "ambient"):
        errors[f"{want_m.path}.usdfog:{name}"] = getattr(got_m, name) - getattr(want_m, name)
    fitted = emissions(stage, [result["output"]])
    for path, e in emissions(stage, [truth]).items():
        (m0, rg0, bg0), (m1, rg1, bg1) = ratios(e), ratios(fitted[path])
        for name, error in zip(emission_names(path), (m1 - m0, rg1 - rg0, bg1 - bg0)):
            errors[name] = error
    return errors


def test_a_ray_line_added_without_the_lights_pixel_fits_the_truth(tmp_path, capsys):
    """Issue 21, point 3: `pattern add ray` without the target start starts the line at the light's
    projected pixel (the target shows the scene's own view); no pixel typed, every value within 0.1%."""
    stage = setup(tmp_path, "god_rays", RAYS_TRUTH, capsys)
    light, s = "/World/Lights/Spot", W / 600
    for x, y in _RAY_ENDS:
        code, _, err = run(capsys, "pattern", "add", stage, "ray", "--light", light, "--scene", f"{x * s},{y * s}",
                           "--target", f"{x * s},{y * s}", "--samples", 24)
        assert code == 0, err
    code, out, err = run(capsys, "pattern", "list", stage, "--json")
    pixel = light_pixels(stage)[light]
    for p in json.loads(out)["patterns"]:
        assert p["scene_start"] == pytest.approx(pixel, abs=1e-9)          # not [0, 0]
        assert p["target_start"] == pytest.approx(pixel, abs=1e-4)         # a float2 in the layer
    result = fit(capsys, stage)
    assert result["status"] == "converged", result["message"]
    # At the pixel (to the float2's precision) the marks agree, and nothing says otherwise.
    assert result["model"]["objective"] == "rgb (auto: the target shows the scene's own view (every pattern's marks agree))"
    assert not any("px off" in w for w in result["warnings"]), result["warnings"]
    truth, fitted = emissions(stage, [tmp_path / "truth.usda"]), emissions(stage, [result["output"]])
    assert np.allclose(fitted[light], truth[light], rtol=1e-3), fitted[light] / truth[light] - 1
    assert math.isclose(result["parameters"]["/World/Fog.usdfog:extinction"], 0.13, rel_tol=1e-3)
    # Where the target is not the scene image's size it cannot be the shot's own view: refused.
    code, _, err = run(capsys, "pattern", "settings", stage, "--scene-resolution", "60x40")
    assert code == 0, err
    code, _, err = run(capsys, "pattern", "add", stage, "ray", "--light", light, "--scene", "10,30", "--target", "10,30")
    assert (code, err.strip()) == (2, "usdfog: error: --target: /UsdFogFit/ray11: without a start it starts at "
                                   f"{light}'s pixel, which needs the target image to show the scene's own view; "
                                   f"the target is {W}x{H}, the scene image 60x40: give X0,Y0:X1,Y1")


def test_a_ray_start_2px_off_is_not_converged_and_says_how_uncertain_it_is(tmp_path, capsys):
    """Issue 21, point 3: ray lines started 2 px off the light's pixel (at 120 px wide: 10 px at
    600) gave values 13-67% off with status local-minimum and 1-sigmas 500 times smaller than their
    errors. Above what the noise explains, the uncertainty is what the residuals say (solve.py
    UNCERTAINTY_BASES "misfit"): every 1-sigma at least a third of its actual error."""
    stage = setup(tmp_path, "god_rays", RAYS_TRUTH, capsys)
    light, s = "/World/Lights/Spot", W / 600
    lx, ly = light_pixels(stage)[light]
    for x, y in _RAY_ENDS:
        code, _, err = run(capsys, "pattern", "add", stage, "ray", "--light", light, "--scene", f"{x * s},{y * s}",
                           "--target", f"{lx + 2},{ly}:{x * s},{y * s}", "--samples", 24)
        assert code == 0, err
    result = fit(capsys, stage)
    assert result["status"] != "converged", result["message"]
    errors = _truth_errors(stage, tmp_path, result)
    assert set(result["uncertainty"]) <= set(errors)
    for name, u in result["uncertainty"].items():
        assert u["basis"] == "misfit" and u["sigma"] >= abs(errors[name]) / 3, (name, u, errors[name])
    assert abs(errors["/World/Fog.usdfog:extinction"]) > 0.1 * 0.13     # the case is the one it claims
    # `auto` checks the ray marks it compares: the other marks agree, so the view is the scene's own
    # and the objective stays rgb (hsv lost the acceptance above), but no message may say "every
    # pattern's marks agree": model.objective and a warning name each ray, its start and the offset.
    objective = result["model"]["objective"]
    assert objective.startswith("rgb (auto: the target shows the scene's own view (the other marks agree), but ")
    assert "every pattern's marks agree" not in json.dumps(result)
    start = f"({lx + 2:.4g}, {ly:.4g}) is 2 px off {light}'s pixel ({lx:.4g}, {ly:.4g})"
    for k in range(1, len(_RAY_ENDS) + 1):
        note = (f"/UsdFogFit/ray{k}'s target start {start}, where its scene start is: its samples compare "
                "different points (`pattern add ray --target X1,Y1`, the end alone, starts it at the light's pixel)")
        assert note in objective
        assert f"{note}; the values fit those marks" in result["warnings"], result["warnings"]


def _from_fallbacks(stage):
    """The stage as a user would leave it: fog extinction 0, albedo and ambient not authored (their
    schema fallbacks, 1 and 0); every lamp as the example authors it (one intensity, one colour)."""
    text = stage.read_text()
    for line in ("float usdfog:extinction = 0.15", "float usdfog:albedo = 0.9", "float usdfog:ambient = 0.03"):
        assert line in text
    text = text.replace("float usdfog:extinction = 0.15", "float usdfog:extinction = 0")
    stage.write_text(text.replace("float usdfog:albedo = 0.9", "").replace("float usdfog:ambient = 0.03", ""))


def test_a_fit_from_the_schema_fallbacks_finds_the_truth(tmp_path, capsys):
    """Issue 8's outside report: from extinction 0 and unauthored albedo and ambient, the fit stopped
    in a basin 20,000 times above the truth, held albedo and ambient, and said "converged". The
    variable-projection start does not depend on those values."""
    stage = setup(tmp_path, "street_lamps", LAMPS_TRUTH, capsys)
    _from_fallbacks(stage)
    _lamp_patterns(capsys, stage)
    result = fit(capsys, stage)
    assert result["status"] == "converged" and result["undetermined"] == {}
    assert result["objective"]["final"] <= result["objective"]["threshold"]
    out = tmp_path / "street_lamps.fogfit.usda"
    truth_e = emissions(stage, [tmp_path / "truth.usda"])
    for path, e in emissions(stage, [out]).items():
        assert np.allclose(e, truth_e[path], rtol=0.01), path
    assert np.allclose(medium(stage, [out]), [0.09, 0.75, 0.05], rtol=0.01)


def _centre_lamp_as_a_panel(text: str) -> str:
    """The street with its centre lamp a RectLight of 1.2 x 0.4 facing down, normalize off."""
    sphere = text[text.index('def SphereLight "LampCentre"'):text.index('def SphereLight "LampRight"')]
    panel = (sphere.replace('def SphereLight "LampCentre"', 'def RectLight "LampCentre"')
             .replace("float inputs:radius = 0.15", "float inputs:width = 1.2\n            float inputs:height = 0.4")
             .replace("            bool inputs:normalize = 1\n", "")
             .replace('["xformOp:translate"]', '["xformOp:translate", "xformOp:rotateXYZ"]\n'
                      '            float3 xformOp:rotateXYZ = (-90, 0, 0)'))
    return text.replace(sphere, panel)


def test_a_fit_finds_an_area_lights_emission(tmp_path, capsys):
    """Issue 10, point 7: the centre lamp a RectLight (16 cells); its emission and the fog found
    from the fallbacks as for the point lights."""
    truth = LAMPS_TRUTH.replace("float inputs:intensity = 220", "float inputs:intensity = 70")
    stage = setup(tmp_path, "street_lamps", truth, capsys, edit=_centre_lamp_as_a_panel)
    assert [l.kind for l in read_scene(stage).lights] == ["sphere", "rect", "sphere"]
    _from_fallbacks(stage)
    _lamp_patterns(capsys, stage)
    result = fit(capsys, stage)
    assert result["status"] == "converged"
    assert result["model"]["emitters"] == {"/World/Lights/LampCentre": 14}     # 7 x 2 cells of 0.17 x 0.2
    # what it left out for seeing the panel's surface, in the JSON and the layer's provenance alike
    info = Sdf.Layer.FindOrOpen(result["output"]).customLayerData["usdfog"]
    lost = result["onLightSurfaces"]
    assert list(lost) == ["/UsdFogFit/glow2"] and lost["/UsdFogFit/glow2"]["/World/Lights/LampCentre"] > 0
    assert {k: dict(v) for k, v in info["onLightSurfaces"].items()} == lost
    count = lost["/UsdFogFit/glow2"]["/World/Lights/LampCentre"]
    assert [w for w in result["warnings"] if "emitting surface" in w] == [
        "samples left out, as they see an area light's emitting surface, which is the lamp, not fog or glow "
        f"(usdfog draws no light's surface), per pattern (light): /UsdFogFit/glow2 {count} (/World/Lights/LampCentre)"]
    out = tmp_path / "street_lamps.fogfit.usda"
    truth_e = emissions(stage, [tmp_path / "truth.usda"])
    for path, e in emissions(stage, [out]).items():
        assert np.allclose(e, truth_e[path], rtol=0.01), path
    assert np.allclose(medium(stage, [out]), [0.09, 0.75, 0.05], rtol=0.01)


def test_a_fit_above_what_the_noise_explains_is_not_called_converged(tmp_path, capsys):
    """The thesis' way (plain Nelder-Mead from the stage's values) from clear air ends in a local
    minimum. Its status says so, with both numbers, in --json, the warnings and the layer's
    provenance; --require-converged makes it exit 7 and write nothing."""
    stage = setup(tmp_path, "street_lamps", LAMPS_TRUTH, capsys)
    _from_fallbacks(stage)
    _lamp_patterns(capsys, stage)
    thesis = ["--steps", 48, "--start", "stage", "--method", "nelder-mead-plain"]
    code, out, err = run(capsys, "fit", stage, "--json", *thesis)
    assert code == 0
    result = json.loads(out)
    final, threshold = result["objective"]["final"], result["objective"]["threshold"]
    assert result["status"] == "local-minimum" and final > 100 * threshold
    assert f"{final:.3g}" in result["message"] and f"{threshold:.3g}" in result["message"]
    assert f"usdfog: warning: not converged (local-minimum): {result['message']}" in err.splitlines()
    info = Sdf.Layer.FindOrOpen(result["output"]).customLayerData["usdfog"]
    assert info["status"] == "local-minimum" and info["objectiveThreshold"] == threshold

    layer = tmp_path / "strict.usda"
    code, out, err = run(capsys, "fit", stage, *thesis, "--out", layer, "--require-converged")
    lines = err.strip().splitlines()
    assert code == 7 and not layer.exists()
    assert lines[-1].startswith(f"usdfog: error: {stage}: nelder-mead-plain stopped at an objective of")
    assert lines[-1].endswith("(status local-minimum; --require-converged: nothing written)")


def test_max_evals_caps_every_trial(tmp_path, capsys):
    stage = setup(tmp_path, "street_lamps", LAMPS_TRUTH, capsys)
    _lamp_patterns(capsys, stage)
    result = fit(capsys, stage, "--max-evals", 5)
    assert result["evaluations"] == 5 and result["status"] == "budget"
    assert "the evaluation budget (5) is spent" in result["message"]


def test_an_animated_light_keeps_its_animation_and_units_are_written_only_where_authored(tmp_path, capsys):
    """A fit at --time 12 of an intensity animated over 1..24: the layer carries the stage's samples
    with the one at 12 replaced (one sample alone would hold for every frame). The stage authors no
    metersPerUnit: the layer writes none either."""
    stage = setup(tmp_path, "street_lamps", LAMPS_TRUTH, capsys)
    text = stage.read_text()
    assert "    metersPerUnit = 1\n" in text
    text = text.replace("    metersPerUnit = 1\n", "")
    anim = tmp_path / "anim.usda"
    anim.write_text('#usda 1.0\nover "World" {\n over "Lights" {\n  over "LampRight" {\n'
                    "   float inputs:intensity.timeSamples = {\n    1: 250,\n    24: 350,\n   }\n  }\n }\n}\n")
    stage.write_text(text)
    _lamp_patterns(capsys, stage)
    result = fit(capsys, stage, "--layer", anim, "--time", 12)
    layer = Sdf.Layer.FindOrOpen(result["output"])
    assert not layer.pseudoRoot.HasInfo("metersPerUnit")
    path = Sdf.Path("/World/Lights/LampRight.inputs:intensity")
    assert list(layer.ListTimeSamplesForPath(path)) == [1.0, 12.0, 24.0]
    assert layer.QueryTimeSample(path, 1) == 250 and layer.QueryTimeSample(path, 24) == 350
    assert math.isclose(layer.QueryTimeSample(path, 12), result["parameters"][str(path)], rel_tol=1e-6)
    assert layer.customLayerData["usdfog"]["time"] == 12


def test_a_fit_writes_a_light_s_colour_in_its_own_colour_space(tmp_path, capsys):
    """The lamps' colours authored in ACEScg (UsdColorSpaceAPI on their Scope, inherited): the fit
    works in linear Rec.709 and writes the colours back in ACEScg, so the layer holds the truth's own
    numbers and the shot composed with it renders the truth's look."""
    def acescg(text):
        return text.replace('def Scope "Lights"\n    {\n', 'def Scope "Lights" (prepend apiSchemas = ["ColorSpaceAPI"])\n'
                            '    {\n        uniform token colorSpace:name = "lin_ap1_scene"\n', 1)
    stage = setup(tmp_path, "street_lamps", LAMPS_TRUTH, capsys, edit=acescg)
    assert "colorSpace:name" in stage.read_text()
    _lamp_patterns(capsys, stage)
    result = fit(capsys, stage)
    truth, fitted = emissions(stage, [tmp_path / "truth.usda"]), emissions(stage, [result["output"]])
    for path in truth:
        assert np.allclose(fitted[path], truth[path], rtol=0.02), (path, fitted[path], truth[path])
    layer = Sdf.Layer.FindOrOpen(result["output"])
    written = layer.GetAttributeAtPath("/World/Lights/LampLeft.inputs:color").default
    colour = np.array(written) / max(written)
    assert np.allclose(colour, [1.0, 0.55, 0.3], atol=0.02), written     # the truth's ACEScg numbers
