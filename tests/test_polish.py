"""The path-traced polish (usdfog.fit.polish, `fit --polish pathtrace`) with Mitsuba 3 in the loop.

The target is path traced (multiple scattering, no ambient) from known values, so the polish's model
is the target's: from a start well off in every parameter, it must bring the look back (the held-out
pixels' error at least halved) within a few dozen renders. (The values themselves are not asserted:
on these patterns sigma_t and rho trade against the lamps' brightness within the Monte Carlo noise.)
"""

import dataclasses
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from usdfog import blender
from usdfog import camera as cam
from usdfog import pathtrace
from usdfog.cli import main
from usdfog.fit.params import ParameterSpace, emission_names, medium_names
from usdfog.fit.polish import HeldOut, PolishOptions, area_resample, polish
from usdfog.fit.problem import Problem
from usdfog.images import read_exr, read_target, write_image
from usdfog.job import FitJob, job_from_fields
from usdfog.usd.read import read_fit_settings, read_scene, read_stage
from usdfog.usd.stage import open_stage

from conftest import HEADER, camera_usda, distant_light_usda, fog_usda, quad_usda, sphere_light_usda
from fitting import STEPS

W, H = 96, 64
NORMALIZE = "bool inputs:normalize = 1"
CYCLES_SAMPLES = 64             # Cycles' render of the polished layer (adaptive)
CYCLES_NOISE = 1.0              # 8-bit steps: its held-out error's allowance over the polish's (measured: 0.5 below it)
TRUTH = dict(extinction=0.06, albedo=0.8)
BODY = (camera_usda(translate=(0, 1.6, 6), rotate=(-8, 0, 0))
        + quad_usda("Ground", [(-12, 0, -25), (12, 0, -25), (12, 0, 8), (-12, 0, 8)], color=(0.45, 0.42, 0.38))
        + quad_usda("Wall", [(-12, 0, -14), (12, 0, -14), (12, 9, -14), (-12, 9, -14)], color=(0.3, 0.35, 0.45))
        + sphere_light_usda("LampA", (-2.5, 2.4, -3), 120, color=(1.0, 0.7, 0.4), extra=NORMALIZE)
        + distant_light_usda("Moon", 2.5, (0.6, 0.75, 1.0), (-35, 30, 0))
        + fog_usda(TRUTH["extinction"], TRUTH["albedo"], 0.0, (-14, -1, -26), (14, 10, 9)))


def _cli(*args):
    code = main([str(a) for a in args])
    assert code == 0


def _patterns(stage, truth):
    """A glow around each sphere light, a fog line down the ground and one across the sky."""
    for light in (light for light in truth.lights if light.kind == "sphere"):
        (x, y), = cam.project(truth.camera, W, H, light.position[None])[0]
        c = f"{x:.2f},{y:.2f}:{x + 14:.2f},{y:.2f}"
        _cli("pattern", "add", stage, "glow", "--scene", c, "--target", c, "--rings", 3, "--samples", 16)
    for line in ("48,63:48,34", "4,4:92,4"):
        _cli("pattern", "add", stage, "fog", "--scene", line, "--target", line, "--samples", 16)


@pytest.fixture(scope="module")
def shot(tmp_path_factory):
    """A stage with the truth's values (a lamp and a moon in fog), its target path traced from them
    (512 spp), and patterns: a glow around the lamp, a fog line down the ground and one across the sky."""
    folder = tmp_path_factory.mktemp("polish")
    stage = folder / "scene.usda"
    stage.write_text(HEADER + 'def Xform "World" {\n' + textwrap.indent(textwrap.dedent(BODY), "    ") + "\n}\n")
    truth = read_scene(stage)
    write_image(folder / "target.exr", pathtrace.render(truth, W, H, spp=512, max_depth=64, seed=1))
    _cli("pattern", "settings", stage, "--target-image", folder / "target.exr", "--scene-resolution", f"{W}x{H}")
    _patterns(stage, truth)
    return stage, truth


def _problem(stage):
    composed = open_stage(stage)
    settings = read_fit_settings(composed)
    return Problem(read_stage(composed), settings, read_target(settings.target))


def test_polish_brings_the_look_back_from_a_start_well_off(shot):
    stage, truth = shot
    problem = _problem(stage)
    space = ParameterSpace.build(truth, problem.fit_lights, ambient_scale=problem.ambient_scale())
    ext, alb, amb = medium_names(truth.medium)
    a, b = (emission_names(light.path)[0] for light in truth.lights)
    truth_values = space.values()
    # A fast fit's kind of answer: the fog 60% thick, albedo low, the lamp twice too bright and the
    # moon half too dim, an ambient.
    start = dict(truth_values)
    start.update({ext: 1.6 * TRUTH["extinction"], alb: 0.55, amb: 0.05, a: 2.2 * truth_values[a],
                  b: 0.45 * truth_values[b]})
    result = polish(problem, start, (), PolishOptions(width=64, spp=16, max_renders=40))
    print(json.dumps(result.to_json(), indent=1))
    assert result.medium.ambient == 0.0 and result.parameters[amb] == 0.0
    assert result.renders <= 40 and result.resolution == (64, 43)
    assert result.objective_final <= 0.5 * result.objective_initial
    # The look, checked on renders the loop never saw (another seed, 4x the samples): the held-out
    # pixels (8 px or more from every sample) against the target. At the truth's own values this
    # error is about 4/255 (both images' Monte Carlo noise); the start's is about 5x that.
    check = HeldOut(problem, 64, 43)
    start_medium, start_lights = space.scene_values(start)

    def error(medium, lights):
        scene = dataclasses.replace(truth, medium=medium.with_values(medium.extinction, medium.albedo, 0.0),
                                    lights=lights)
        return check.error(pathtrace.render(scene, 64, 43, spp=64, seed=99))
    before, after = error(start_medium, start_lights), error(result.medium, result.lights)
    print(f"held-out error: {255 * before:.2f}/255 -> {255 * after:.2f}/255")
    assert after <= 0.5 * before
    assert result.held_out_final <= 0.5 * result.held_out_initial     # the loop's own measure agrees


def test_a_path_traced_image_is_linear_in_each_emission_with_common_random_numbers(shot):
    """The variable projection's premise (fit/polish.py, step 1): the same seed, an emission scaled per
    channel, the image scaled the same, to float rounding."""
    _, truth = shot
    lamp = truth.lights[0]
    one = dataclasses.replace(truth, lights=(lamp,))
    unit = dataclasses.replace(truth, lights=(lamp.with_emission(1.0, (1.0, 1.0, 1.0)),))
    image = pathtrace.render(one, 24, 16, spp=8, seed=3)
    scaled = pathtrace.render(unit, 24, 16, spp=8, seed=3) * lamp.radiant_intensity / lamp.geometry_factor
    assert image.max() > 0
    np.testing.assert_allclose(image, scaled, rtol=1e-4, atol=1e-7)


def test_area_resample_averages_whole_pixels():
    rng = np.random.default_rng(0)
    image = rng.random((8, 12, 3))
    blocks = image.reshape(4, 2, 4, 3, 3).mean(axis=(1, 3))          # 2x3 blocks
    np.testing.assert_allclose(area_resample(image, 4, 4), blocks)
    # Not a whole factor: each new pixel still the area mean, so the image mean stays.
    np.testing.assert_allclose(area_resample(image, 5, 3).mean(axis=(0, 1)), image.mean(axis=(0, 1)))


def test_fit_polish_writes_the_polished_values_and_records_them(shot, tmp_path, capsys):
    stage, truth = shot
    out = tmp_path / "fit.usda"
    capsys.readouterr()
    # The fast fit at the suite's 48 steps (fitting.STEPS), not the 128 the step tolerance chooses:
    # the same status, held-out error 17.71 -> 5.27 against 17.73 -> 5.19, Cycles 4.69 against 4.58.
    code = main(["fit", str(stage), "--out", str(out), "--polish", "pathtrace", "--json", "--steps", str(STEPS)])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    summary = json.loads(captured.out)
    p = summary["polish"]
    assert p["method"] == "pathtrace" and p["status"] == "done"
    assert p["renders"] <= PolishOptions().max_renders and p["resolution"] == [W, H] and p["spp"] == 32
    assert p["heldOut"]["final"] < p["heldOut"]["initial"]
    assert set(p["fast"]) <= set(summary["parameters"])
    # The layer holds the polished values, L_m 0 among them: what a path tracer renders.
    fitted = read_scene(stage, layers=[out])
    params = summary["parameters"]
    assert fitted.medium.ambient == 0.0 and params["/World/Fog.usdfog:ambient"] == 0.0
    assert fitted.medium.extinction == pytest.approx(params["/World/Fog.usdfog:extinction"], rel=1e-6)
    for light in fitted.lights:
        assert light.intensity == pytest.approx(params[f"{light.path}.inputs:intensity"], rel=1e-6)
    from pxr import Sdf
    record = Sdf.Layer.FindOrOpen(str(out)).customLayerData["usdfog"]
    assert record["polish"]["renders"] == p["renders"] and "fast" in record["polish"]
    # Cycles renders the polished layer as the polish's path tracer does: `usdfog blender` takes multiple
    # scattering (64 bounces, no L_m) from the layer's provenance, and the render's held-out error
    # against the target is the polish's own (Mitsuba at the loop's seed), within the renders' noise.
    blend = tmp_path / "shot.blend"
    assert main(["blender", str(stage), "--layer", str(out), "-o", str(blend)]) == 0
    held = blender.describe(blend)
    assert held["settings"]["volume_bounces"] == held["settings"]["diffuse_bounces"] == blender.MULTIPLE_BOUNCES
    assert "ShaderNodeEmission" not in held["fog"]
    exr = tmp_path / "cycles.exr"
    blender.render_blend(blend, exr, width=W, height=H, samples=CYCLES_SAMPLES)
    error = 255 * HeldOut(_problem(stage), W, H).error(read_exr(exr))       # 8-bit steps, as heldOut
    print(f"held-out error against the target: Cycles {error:.2f}/255, the polish's {p['heldOut']['final']:.2f}/255 "
          f"(before it {p['heldOut']['initial']:.2f}/255)")
    assert error <= p["heldOut"]["final"] + CYCLES_NOISE


def test_an_unknown_polish_is_a_usage_error(shot, capsys):
    stage, _ = shot
    assert main(["fit", str(stage), "--polish", "raytrace"]) == 2
    assert "raytrace" in capsys.readouterr().err
    with pytest.raises(ValueError, match='field "polish": expected one of "pathtrace", got "raytrace"'):
        job_from_fields({"stage": stage, "polish": "raytrace"})
    with pytest.raises(ValueError, match='field "polish": polishes one frame'):
        FitJob(stage=stage, polish="pathtrace", frames=(1, 2))


MISSING_MITSUBA = """
import sys
sys.modules["mitsuba"] = None          # what Python does for a package that is not installed
from usdfog.cli import main
sys.exit(main(["fit", sys.argv[1], "--polish", "pathtrace", "--out", sys.argv[2]]))
"""


def test_polish_without_mitsuba_fails_before_the_fit(shot, tmp_path):
    stage, _ = shot
    root = Path(__file__).resolve().parents[1]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(root), os.environ.get("PYTHONPATH")])))
    out = tmp_path / "fit.usda"
    done = subprocess.run([sys.executable, "-c", MISSING_MITSUBA, str(stage), str(out)], capture_output=True,
                          text=True, env=env, cwd=root, timeout=120)
    assert done.returncode == 6, done.stderr
    assert done.stderr.strip().splitlines()[-1] == f"usdfog: error: {pathtrace.MISSING}"
    assert not out.exists()


def test_a_polish_for_a_single_scattering_target_is_judged_and_its_colour_moves_are_warned(tmp_path, capsys):
    """Issue 21, point 4: the polish made the held-out error worse and swung the lights' colours,
    with no warning, and those values were written. Against a target of the fast model's own look
    (usdfog's single scattering, no ambient) the path tracer's values trade colour for the multiply
    scattered light: each ratio that moves more than COLOUR_SIGMAS of the fast fit's 1-sigma is
    named, and the layer gets the fast fit's values wherever the polish's measures are worse."""
    from usdfog.fit.evaluator import Evaluator, TrialOptions
    from usdfog.fit.polish import COLOUR_SIGMAS, judge
    from usdfog.fit.solve import fit
    from usdfog.job import run_fit

    stage = tmp_path / "scene.usda"
    stage.write_text(HEADER + 'def Xform "World" {\n' + textwrap.indent(textwrap.dedent(BODY), "    ") + "\n}\n")
    _cli("render", stage, "-o", tmp_path / "target.exr", "--resolution", f"{W}x{H}", "--steps", 48)
    _cli("pattern", "settings", stage, "--target-image", tmp_path / "target.exr", "--scene-resolution", f"{W}x{H}")
    truth = read_scene(stage)
    _patterns(stage, truth)
    options = PolishOptions(width=48, spp=8, max_renders=40)

    # The judgement, on the fit's own result and the polish's.
    problem = _problem(stage)
    evaluator = Evaluator(problem, TrialOptions(steps=48))
    try:
        result = fit(problem, evaluator)
    finally:
        evaluator.release()
    assert result.converged
    polished = polish(problem, result.parameters, result.held, options)
    judged = judge(result, polished)
    ratios = [n for n in polished.varied if n.endswith((":r/g", ":b/g")) and n in result.uncertainty]
    moved = [n for n in ratios if abs(polished.parameters[n] - result.parameters[n])
             > COLOUR_SIGMAS * result.uncertainty[n].sigma]
    print(json.dumps(judged.to_json(), indent=1))
    assert moved, "the single-scattering target makes the path tracer move some colour"
    lights = {n.rsplit(".emission:", 1)[0] for n in moved}      # one note per light, its moved ratios in it
    colour_notes = [n for n in judged.notes if "'s colour moved (" in n]
    assert len(colour_notes) == len(lights)
    for name in moved:
        light, ratio = name.rsplit(".emission:", 1)
        assert any(note.startswith(f"path-traced polish: {light}'s colour moved (") and f"{ratio} " in note
                   for note in colour_notes), (name, colour_notes)
    worse = polished.held_out_final > polished.held_out_initial or polished.objective_final > polished.objective_initial
    assert judged.kept == ("fast" if worse else "polish")
    # Worse held-out pixels (here made so): the fast fit's values are kept, and said to be.
    spoilt = judge(result, dataclasses.replace(polished, held_out_final=2 * polished.held_out_initial + 1e-3,
                                               objective_final=polished.objective_initial))
    assert spoilt.kept == "fast" and spoilt.notes[0].startswith(
        "path-traced polish: its values are worse than the fast fit's rendered the same way (held-out error ")
    assert spoilt.notes[0].endswith("): the fast fit's values are kept and written")
    assert spoilt.message.endswith("; worse than the fast fit's values: they are kept")

    # The job writes what the judgement says, and reports it.
    out = tmp_path / "fit.usda"
    job = dataclasses.replace(job_from_fields(dict(stage=stage, out=out, polish="pathtrace", steps=48)),
                              polish_options=options)
    summary = run_fit(job)
    p = summary.polish
    assert p.kept in ("fast", "polish") and summary.to_json()["polish"]["kept"] == p.kept
    assert all(note in summary.warnings for note in p.notes)
    written = read_scene(stage, layers=[out]).medium
    if p.kept == "fast":     # single scattering's values, its ambient included
        assert written.extinction == pytest.approx(summary.fast["/World/Fog.usdfog:extinction"], rel=1e-6)
        assert written.scattering != "multiple"
    else:
        assert written.ambient == 0.0 and written.extinction == pytest.approx(p.medium.extinction, rel=1e-6)
