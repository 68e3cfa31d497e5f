"""Failures the stability suite (benchmarks/stability.py) found, kept as regression tests: each
builds one of its synthetic cases and checks the behaviour that now handles it."""

import pathlib
import sys

import numpy as np
import pytest

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "benchmarks"))
import scenes  # noqa: E402
import stability  # noqa: E402

from usdfog.job import job_from_fields, run_fit
from usdfog.usd.read import read_scene


def _fit(**fields) -> dict:
    return run_fit(job_from_fields(fields)).to_json()


def _case(tmp_path, family, seed):
    stage, _, truth = scenes.build_case(tmp_path, family, stability.FAMILIES[family], seed)
    return stage, truth


def _errors(stage, out, truth):
    fitted = read_scene(stage, layers=[out])
    errors = [abs(getattr(fitted.medium, a) / getattr(truth.medium, a) - 1) for a in ("extinction", "albedo", "ambient")]
    for got, want in zip(fitted.lights, truth.lights):
        errors += list(np.abs(got.emission / want.emission - 1))
    return max(errors)


@pytest.mark.parametrize("method", ["least-squares", "nelder-mead"])
def test_fog_that_starts_as_clear_air_fits(tmp_path, method):
    """sigma_t = 0 at the start: asinh coordinates leave 0, and the start's rank check probes a
    visible fog, so albedo (blind while sigma_t = 0) is not held for it."""
    stage, truth = _case(tmp_path, "zero-fog-start", 1)
    out = tmp_path / "fit.usda"
    summary = _fit(stage=stage, method=method, steps=scenes.STEPS, out=out)
    assert summary["undetermined"] == {}
    assert _errors(stage, out, truth) < 0.02


def test_nelder_mead_stops_when_it_stagnates_on_a_flat_valley(tmp_path):
    """Fog lines only: the lights' brightness is a flat valley. Plain Nelder-Mead drifted along it
    until the budget ran out; stagnation detection ends the run and the check names the valley."""
    stage, _ = _case(tmp_path, "undetermined-fog-only", 0)
    budget = 6000
    summary = _fit(stage=stage, method="nelder-mead", steps=scenes.STEPS, out=tmp_path / "f.usda",
                max_evals=budget)
    assert summary["status"] == "converged" and summary["evaluations"] < budget
    assert any(name.endswith(".emission") for name in summary["undetermined"])


def test_least_squares_recovers_four_lights(tmp_path):
    """15 fitted numbers (the thesis' 19): where plain Nelder-Mead and Powell failed in the suite."""
    stage, truth = _case(tmp_path, "lights-4", 0)
    out = tmp_path / "fit.usda"
    summary = _fit(stage=stage, steps=scenes.STEPS, out=out)
    assert summary["undetermined"] == {} and summary["evaluations"] < 1000
    assert _errors(stage, out, truth) < 0.02


def test_a_clean_target_restarts_from_a_local_minimum_under_an_8_bit_step(tmp_path):
    """lights-4 seed 4: least squares stopped at an objective of 8e-7 (0.9% of an 8-bit step squared)
    with 10% errors, which the old fixed threshold (one 8-bit step squared) took as a fit. A float
    target's threshold now follows its noise (none): the restarts find the truth."""
    stage, truth = _case(tmp_path, "lights-4", 4)
    out = tmp_path / "fit.usda"
    summary = _fit(stage=stage, steps=scenes.STEPS, out=out)
    assert summary["undetermined"] == {} and summary["model"]["targetNoise"] < 0.01 / 255
    assert _errors(stage, out, truth) < 0.02


def test_a_noisy_target_is_filtered_and_its_glows_stay_two_sided(tmp_path):
    """noise seed 0 (8-bit target with 1/255 Gaussian noise): the noise is estimated, the samples are
    filtered to a quarter of an 8-bit step, and pixels that the noise pushed to the ceiling do not
    make every filtered glow sample one-sided. The largest error was 4.3% with bilinear samples, and
    6.3% with the filter while any clipped tap made a sample one-sided."""
    stage, truth = _case(tmp_path, "noise", 0)
    out = tmp_path / "fit.usda"
    summary = _fit(stage=stage, steps=scenes.STEPS, out=out)
    model = summary["model"]
    assert 0.9 / 255 < model["targetNoise"] < 1.1 / 255 and model["filter"] == "noise 1/255: 7x7 binomial"
    assert summary["undetermined"] == {}
    assert _errors(stage, out, truth) < 0.02


def test_a_valley_is_named_where_the_truth_names_it(tmp_path):
    """ldr-clipped seed 2: with Lamp2's core clipped, its brightness and the albedo share a valley. The
    check at the truth holds the albedo; the fit once held Lamp2's brightness instead (and named the
    albedo as what it trades against). Judged in working units, the fit now holds the albedo too."""
    stage, _ = _case(tmp_path, "ldr-clipped", 2)
    # Under the thesis' objective, as found (rgb sees the albedo in the unclipped colours around the core).
    summary = _fit(stage=stage, steps=scenes.STEPS, out=tmp_path / "fit.usda", objective="hsv")
    assert list(summary["undetermined"]) == ["/World/Fog.usdfog:albedo"]
    assert summary["status"] == "converged"


@pytest.mark.parametrize("family, seed", [("schema-fallbacks", 7), ("mixed-lights-4", 8)])
def test_glow_cores_beyond_the_display_range_do_not_mislead_the_start(tmp_path, family, seed):
    """Float targets whose lamp cores lie beyond the display range (display value 1): the start's
    linear solve compared them with the model's unclipped radiance, found an ambient ten times the
    truth, and the fit ended in a local minimum 8% (4.6%) off. They are left out of the solve now."""
    stage, truth = _case(tmp_path, family, seed)
    out = tmp_path / "fit.usda"
    summary = _fit(stage=stage, steps=scenes.STEPS, out=out)
    assert summary["status"] == "converged" and summary["undetermined"] == {}
    assert _errors(stage, out, truth) < 0.02


def test_a_held_parameter_is_kept_at_the_stage_only_within_the_threshold(tmp_path):
    """mixed-lights-8 seed 6: the fit reached the truth (objective 2e-14), then held two parameters the
    patterns cannot see at the stage's values, which raised the objective to 1e-6, 13 times what the
    target explains, and ended "local-minimum" after oscillating. The stage's values are kept only
    where the fit stays within the threshold."""
    stage, _ = _case(tmp_path, "mixed-lights-8", 6)
    # Under the thesis' objective, as found (under rgb the patterns see both parameters).
    summary = _fit(stage=stage, steps=scenes.STEPS, out=tmp_path / "fit.usda", objective="hsv")
    assert summary["status"] == "converged" and summary["undetermined"]
    assert summary["objective"]["final"] <= summary["objective"]["threshold"]


def test_a_noisy_plate_of_the_shot_s_own_view_is_fitted_within_2_percent(tmp_path):
    """noise seed 8, which the thesis' objective (fog lines by saturation alone) left 3.8% off: the
    samples carried no more under it (its reported 1-sigma was 2.4%). The default objective on a
    target that shows the scene's own view compares every sample's RGB: within 2%, and the hsv
    fit's error stays within 3 sigma of what it reports."""
    stage, truth = _case(tmp_path, "noise", 8)
    for objective, most in ((None, 0.02), ("hsv", None)):
        out = tmp_path / f"fit-{objective}.usda"
        summary = _fit(stage=stage, steps=scenes.STEPS, out=out, objective=objective)
        assert summary["model"]["objective"].startswith(objective or "rgb (auto")
        assert summary["status"] == "converged" and summary["undetermined"] == {}
        error = _errors(stage, out, truth)
        sigma = max(u["relative"] for u in summary["uncertainty"].values())
        if most is not None:
            assert error < most and sigma < most / 3
        else:
            assert error > 0.02 and error < 3 * sigma


@pytest.mark.parametrize("family, seed", [("height-fog", 0)])
def test_height_fog_is_found_from_the_schema_fallbacks(tmp_path, family, seed):
    """The height-fog family's first seed (H 4.3, a clean float target; the noisy and JPEG families
    run in benchmarks/stability.py: the noisy one's seed 0 costs a minute of the suite), fitted from a
    stage that authors no usdfog: value (uniform fog of extinction 0): uniform fog does
    not explain the target, the fit keeps the height model, and every value, sigma_t0 and H included,
    is within 2% of the truth and within 3 of the sigmas the fit reports for sigma_t0 and H."""
    stage, truth = _case(tmp_path, family, seed)
    assert truth.medium.height and not read_scene(stage).medium.height
    out = tmp_path / "fit.usda"
    summary = _fit(stage=stage, steps=scenes.STEPS, out=out)
    fog = summary["model"]["fog"]
    assert fog["model"] == "height" and fog["objective"]["height"] < fog["objective"]["uniform"], fog
    assert summary["status"] == "converged" and summary["undetermined"] == {}
    fitted = read_scene(stage, layers=[out])
    assert stability.max_error(fitted, truth) < 0.02
    record = stability.height_record(fitted, truth, summary)
    for value in ("falloff", "extinction"):
        assert abs(record[f"{value}_error"]) < 3 * record[f"{value}_sigma"], record


def test_a_density_grid_s_scale_is_found_from_the_schema_fallbacks(tmp_path):
    """The grid family's first seed (a clean float target; the noisy and JPEG families run in
    benchmarks/stability.py; this one cost 5.5 s at load 6, under 9 s in the whole file at load 12-18,
    26-35 s at load 22-24, most of it the grid target's render), fitted from a stage that authors no usdfog: value (the grid at scale 1,
    albedo 1, ambient 0, white lamps): every value, the scale included, within 2% of the truth, and
    the scale within 3 of the sigmas the fit reports for it."""
    stage, truth = _case(tmp_path, "grid", 0)
    start = read_scene(stage).medium
    assert start.kind == "grid" and (start.extinction, start.albedo, start.ambient) == (1.0, 1.0, 0.0)
    assert truth.medium.kind == "grid" and truth.medium.extinction != 1.0
    out = tmp_path / "fit.usda"
    summary = _fit(stage=stage, steps=scenes.STEPS, out=out)
    assert summary["status"] == "converged" and summary["undetermined"] == {}
    fitted = read_scene(stage, layers=[out])
    assert fitted.medium.kind == "grid" and stability.max_error(fitted, truth) < 0.02
    record = stability.grid_record(fitted, truth, summary)
    assert abs(record["scale_error"]) < 3 * record["scale_sigma"], record
