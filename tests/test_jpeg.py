"""8-bit and JPEG targets (issue 19): the JPEG's own tables, the block error model against the known
error of real files, a status that needs residuals the error model explains, and values that hold
only given a held one said as such."""

import json

import numpy as np
import OpenImageIO as oiio
import pytest
from scipy import sparse

from usdfog import images, jpeg
from usdfog.patterns import Sampler, filter_orders

from conftest import HEADER, camera_usda, fog_usda, quad_usda, render, sphere_light_usda
from fitting import STEPS, add, run

# libjpeg's standard tables (ITU-T T.81 Annex K), natural order, and its quality scaling.
K1 = np.array([16, 11, 10, 16, 24, 40, 51, 61, 12, 12, 14, 19, 26, 58, 60, 55, 14, 13, 16, 24, 40, 57, 69, 56,
               14, 17, 22, 29, 51, 87, 80, 62, 18, 22, 37, 56, 68, 109, 103, 77, 24, 35, 55, 64, 81, 104, 113, 92,
               49, 64, 78, 87, 103, 121, 120, 101, 72, 92, 95, 98, 112, 100, 103, 99]).reshape(8, 8)


def standard(base, quality):
    scale = 5000 / quality if quality < 50 else 200 - 2 * quality
    return np.clip((base * scale + 50) // 100, 1, 255)


def write_jpeg(path, display, quality):
    buf = oiio.ImageBuf(oiio.ImageSpec(display.shape[1], display.shape[0], 3, oiio.FLOAT))
    buf.set_pixels(oiio.ROI(), np.ascontiguousarray(display, dtype=np.float32))
    buf.specmod().attribute("Compression", f"jpeg:{quality}")
    assert buf.write(str(path), "uint8"), buf.geterror()
    return path


@pytest.fixture(scope="module")
def clean(tmp_path_factory):
    """A display-referred render with coloured glows, fog and a lit floor (what a JPEG plate shows)."""
    path = tmp_path_factory.mktemp("jpeg") / "scene.usda"
    body = (camera_usda(translate=(0, 1, 4)) + fog_usda(0.15, 0.8, 0.05, (-10, -1, -20), (10, 8, 6))
            + sphere_light_usda("Lamp", (-1.0, 1.5, -3.0), 200, color=(1, 0.5, 0.2))
            + sphere_light_usda("Blue", (1.5, 1.0, -5.0), 150, color=(0.2, 0.5, 1.0))
            + quad_usda("Floor", [(-10, -1, -20), (10, -1, -20), (10, -1, 5), (-10, -1, 5)]))
    path.write_text(HEADER + 'def Xform "World" {\n' + body + "\n}\n")
    _, linear = render(path, 192, 128, steps=48)
    return images.display_encode(linear)


@pytest.mark.parametrize("quality", [75, 95])
def test_the_tables_are_read_from_the_file(tmp_path, clean, quality):
    path = write_jpeg(tmp_path / "t.jpg", clean, quality)
    tables = jpeg.read_tables(path)
    assert np.array_equal(tables.luma, standard(K1, quality))     # zig-zag undone
    assert tables.chroma is not None and tables.chroma_step == (2, 2)       # OpenImageIO writes 4:2:0
    target = images.read_target(path)
    assert target.jpeg is not None and np.array_equal(target.jpeg.luma, tables.luma)


def test_files_without_tables_have_none(tmp_path, clean):
    png = images.write_image(tmp_path / "t.png", images.display_decode(clean))
    assert jpeg.read_tables(png) is None and images.read_target(png).jpeg is None
    whole = write_jpeg(tmp_path / "t.jpg", clean, 85).read_bytes()
    cut = tmp_path / "cut.jpg"
    cut.write_bytes(whole[:150])          # inside the tables: no model, never an exception
    assert jpeg.read_tables(cut) is None


@pytest.mark.parametrize("quality", [75, 85])
def test_the_block_model_predicts_the_error_of_filtered_samples(tmp_path, clean, quality):
    """The decoded file against the image it was made from (the known error): through the fit's JPEG
    filter at 300 points, the measured error's variance over the model's (rounding to 8 bits
    included) is near 1 per channel, where the white-noise model of the rounding alone is far below."""
    path = write_jpeg(tmp_path / "t.jpg", clean, quality)
    decoded = images.read_target(path).display
    rng = np.random.default_rng(quality)
    points = rng.uniform(4, (188, 124), (300, 2))
    sampler = Sampler.build(points, (192, 128), filter_orders(0.0, jpeg=True))
    error = sampler.sample(decoded.astype(np.float64)) - sampler.sample(np.round(clean * 255) / 255)
    pixels, inverse = np.unique(sampler.taps.reshape(-1, 2), axis=0, return_inverse=True)
    n, k = sampler.luma.shape
    rows, cols = np.repeat(np.arange(n), k), inverse.ravel()
    luma = sparse.csr_matrix((sampler.luma.ravel(), (rows, cols)), shape=(n, len(pixels)))
    chroma = sparse.csr_matrix((sampler.chroma.ravel(), (rows, cols)), shape=(n, len(pixels)))
    model = jpeg.BlockError(jpeg.read_tables(path), decoded)
    variance = sum(np.outer(np.diag(K), colour ** 2) for colour, K in model.covariance(pixels, luma, chroma))
    ratio = (error ** 2).mean(axis=0) / variance.mean(axis=0)
    assert np.all((ratio > 0.5) & (ratio < 2.0)), ratio
    white = (1 / 255) ** 2 / 12 * float((sampler.chroma ** 2).sum(axis=1).mean())   # rounding, filtered
    assert np.all((error ** 2).mean(axis=0) > 3 * white)


def _thin_fog(tmp_path, capsys):
    """Thin fog (optical depth about 0.02 along the view): the samples see rho sigma_t, not each."""
    lamps = (sphere_light_usda("Lamp", (-1.0, 0.8, -6.0), 3000, radius=0.05)
             + sphere_light_usda("Warm", (1.2, 0.5, -8.0), 2500, radius=0.05, color=(1, 0.8, 0.6)))
    floor = quad_usda("Floor", [(-20, -1, -30), (20, -1, -30), (20, -1, 5), (-20, -1, 5)])
    start = HEADER + 'def Xform "World" {\n' + camera_usda(translate=(0, 0.3, 2)) + lamps + floor + """
    def Volume "Fog" (prepend apiSchemas = ["FogMediumAPI"]) {
        float3[] extent = [(-20, -1, -30), (20, 10, 5)]
    }
}
"""
    stage = tmp_path / "thin.usda"
    stage.write_text(start)
    (tmp_path / "truth.usda").write_text("#usda 1.0\nover \"World\" {\n over \"Fog\" {\n"
                                         "  float usdfog:extinction = 0.0006\n  float usdfog:albedo = 0.7\n"
                                         "  float usdfog:ambient = 2\n }\n}\n")
    code, _, err = run(capsys, "render", stage, "--layer", tmp_path / "truth.usda", "-o", tmp_path / "target.png",
                       "--resolution", "96x64")
    assert code == 0, err
    code, _, err = run(capsys, "pattern", "settings", stage, "--target-image", tmp_path / "target.png",
                       "--scene-resolution", "96x64")
    assert code == 0, err
    for y in (60, 8):
        add(capsys, stage, "fog", [(2, y), (94, y)], None, "--samples", "24")
    add(capsys, stage, "fog", [(48, 63), (48, 30)], None, "--samples", "16")
    return stage


@pytest.fixture(scope="module")
def thin_fog(tmp_path_factory):
    """_thin_fog's stage and its fit to its own clean target, once for the three tests that read them
    (the same inputs gave the same fit in each): (stage, the fit's layer, its exit code, stdout, stderr)."""
    import contextlib
    from fitting import Capture
    folder, capture = tmp_path_factory.mktemp("thin"), Capture()
    with contextlib.redirect_stdout(capture.out), contextlib.redirect_stderr(capture.err):
        stage = _thin_fog(folder, capture)
        layer = folder / "fit.usda"
        return (stage, layer, *run(capture, "fit", stage, "--json", "--out", layer))


def test_a_value_determined_only_given_a_held_one_says_so(thin_fog):
    """Thin fog: one of extinction and albedo is held, and the other is reported conditional on it
    (in the JSON, the warnings, the message and the provenance), never as a bare value."""
    stage, layer, code, out, err = thin_fog
    assert code == 0, err
    result = json.loads(out)
    fog = ("/World/Fog.usdfog:extinction", "/World/Fog.usdfog:albedo")
    held = [n for n in fog if n in result["undetermined"]]
    assert len(held) == 1, result["undetermined"]
    other = fog[1 - fog.index(held[0])]
    conditional = result["conditional"][other]
    assert held[0] in conditional["given"] and set(conditional["given"]) <= set(result["undetermined"])
    assert conditional["given"][held[0]] == pytest.approx(result["undetermined"][held[0]]["value"])
    assert conditional["slope"][held[0]] < 0        # rho sigma_t is what the samples see
    note = f"{other}: determined only given the held {next(iter(conditional['given']))} = "
    assert note in result["message"]
    assert any(w.startswith(note) for w in result["warnings"]) and f"usdfog: warning: {note}" in err
    from pxr import Sdf
    record = Sdf.Layer.FindOrOpen(str(layer)).customLayerData["usdfog"]
    assert record["conditional"][other].startswith(note)


def test_residuals_the_noise_does_not_explain_are_not_converged(tmp_path, capsys, thin_fog):
    """An 8-bit target with a soft bump of 3/255 the scene cannot make: the objective is within its
    threshold, but the residuals are not the target's noise, so the status is `unexplained` (with
    the numbers), and --require-converged exits 7 writing nothing."""
    stage, _, code, out, _ = thin_fog
    clean = json.loads(out)["objective"]["misfit"]["chiSquarePerDof"]
    assert code == 0 and clean < 2
    target = images.read_target(stage.parent / "target.png")
    y, x = np.mgrid[0:64, 0:96]
    bump = 3 / 255 * np.exp(-((x - 30) ** 2 + (y - 60) ** 2) / 50.0)
    images.write_image(tmp_path / "bump.png", images.display_decode(np.clip(target.display + bump[..., None], 0, 1)))
    code, out, err = run(capsys, "fit", stage, "--target", tmp_path / "bump.png", "--json", "--out", tmp_path / "b.usda")
    result = json.loads(out)
    misfit = result["objective"]["misfit"]
    assert code == 0 and result["status"] == "unexplained", result["message"]
    assert result["objective"]["final"] <= result["objective"]["threshold"]
    assert misfit["chiSquarePerDof"] > max(misfit["limit"], 2 * clean)
    assert f"chi-square {misfit['chiSquarePerDof']:.3g} per degree of freedom" in result["message"]
    assert f"usdfog: warning: not converged (unexplained): {result['message']}" in err.splitlines()
    layer = tmp_path / "gated.usda"
    code, out, err = run(capsys, "fit", stage, "--target", tmp_path / "bump.png", "--out", layer, "--require-converged")
    assert code == 7 and not layer.exists()
    assert err.splitlines()[-1].endswith("(status unexplained; --require-converged: nothing written)")


def test_a_noisy_float_target_is_held_to_its_noise_as_an_8_bit_one_is(tmp_path, capsys, thin_fog):
    """A float target with 2/255 of white noise (as a path tracer's samples have): a clean render's
    model precision is not its floor; its residuals are tested against its noise. With only the noise
    the fit is `converged` (chi-square near 1); with a soft bump of 4/255 the scene cannot make it is
    `unexplained`. (A path-traced street fitted within its threshold with every lamp 12-15% off had
    been called converged: float targets were never tested.)"""
    stage = thin_fog[0]
    clean = images.read_target(stage.parent / "target.png").display
    rng = np.random.default_rng(3)
    y, x = np.mgrid[0:64, 0:96]
    bump = 4 / 255 * np.exp(-((x - 30) ** 2 + (y - 60) ** 2) / 50.0)
    results = {}
    for name, extra in (("noise", 0.0), ("bump", bump)):
        display = np.clip(clean + rng.normal(0.0, 2 / 255, clean.shape) + np.asarray(extra)[..., None], 0, 1)
        target = images.write_image(tmp_path / f"{name}.exr", images.display_decode(display))
        assert images.read_target(target).hdr
        code, out, err = run(capsys, "fit", stage, "--target", target, "--json", "--out", tmp_path / f"{name}.usda")
        assert code == 0, err
        results[name] = json.loads(out)
    noise, bumped = results["noise"], results["bump"]
    assert 1.5 / 255 < noise["model"]["targetNoise"] < 2.5 / 255
    assert noise["status"] == "converged", noise["message"]
    assert noise["objective"]["misfit"]["chiSquarePerDof"] < noise["objective"]["misfit"]["limit"]
    assert bumped["status"] == "unexplained", bumped["message"]
    assert bumped["objective"]["misfit"]["chiSquarePerDof"] > bumped["objective"]["misfit"]["limit"]


def _coloured_lamps(tmp_path, capsys, quality):
    """Coloured lamps in fog (benchmarks/references.py's first family, small), 128x80: the truth
    stage, the start stage (white lamps, the fog at the schema's fallbacks) with glow and fog
    patterns, the truth's linear render and its JPEG of `quality` (the target)."""
    def lamps(red, blue, white=False):
        return (sphere_light_usda("Red", (-1.2, 1.2, -4.0), red, radius=0.03, color=(1, 1, 1) if white else (1, 0.25, 0.1))
                + sphere_light_usda("Blue", (1.2, 0.9, -5.0), blue, radius=0.03,
                                    color=(1, 1, 1) if white else (0.15, 0.4, 1.0)))
    floor = quad_usda("Floor", [(-10, -1, -20), (10, -1, -20), (10, -1, 5), (-10, -1, 5)])
    truth_fog = fog_usda(0.12, 0.75, 0.04, (-10, -1, -20), (10, 8, 6))
    camera = camera_usda(translate=(0, 1, 4))
    truth = tmp_path / "truth.usda"
    truth.write_text(HEADER + 'def Xform "World" {\n' + camera + lamps(600, 500) + floor + truth_fog + "\n}\n")
    stage = tmp_path / "scene.usda"
    stage.write_text(HEADER + 'def Xform "World" {\n' + camera + lamps(200, 200, white=True) + floor + """
    def Volume "Fog" (prepend apiSchemas = ["FogMediumAPI"]) {
        float3[] extent = [(-10, -1, -20), (10, 8, 6)]
    }
}
""")
    size = (128, 80)
    _, linear = render(truth, *size)
    target = write_jpeg(tmp_path / "target.jpg", images.display_encode(linear), quality)
    code, _, err = run(capsys, "pattern", "settings", stage, "--target-image", target, "--scene-resolution", "128x80")
    assert code == 0, err
    from fitting import light_pixels
    for (x, y) in light_pixels(stage, size).values():
        add(capsys, stage, "glow", [(x, y), (x + 14, y)], None, "--rings", "5", "--samples", "12")
    for y in (76, 6):
        add(capsys, stage, "fog", [(3, y), (125, y)], None, "--samples", "24")
    add(capsys, stage, "fog", [(64, 79), (64, 45)], None, "--samples", "16")
    return truth, stage, linear, target


def test_a_jpeg_fit_reports_an_uncertainty_that_covers_its_error(tmp_path, capsys):
    """Coloured lamps in fog, the target a quality-75 JPEG (benchmarks/references.py's first family,
    small): with the block model every determined value is within 3 of its reported sigma of the
    truth (or the fit is not called converged); the white-noise model before it (`filter`) called
    the same fit converged with errors of many of its sigmas, on the same estimates."""
    from usdfog.fit.evaluator import TrialOptions
    from usdfog.fit.params import emission_names, medium_names, ratios
    from usdfog.fit.solve import FitOptions
    from usdfog.job import FitJob, run_fit
    from usdfog.usd.read import read_scene

    truth, stage, _, _ = _coloured_lamps(tmp_path, capsys, 75)
    scene = read_scene(truth)
    want = dict(zip(medium_names(scene.medium), (0.12, 0.75, 0.04)))
    for light in scene.lights:
        want.update(zip(emission_names(light.path), ratios(light.emission)))

    def z_scores(model):
        # The suite's 48 steps (fitting.STEPS), not the 128 the step tolerance chooses here: every z
        # of both models the same to 0.06 (the block model's to 0.01), both statuses and the
        # estimates the same, at 0.4 of the marches' time (measured).
        job = FitJob(stage=stage, out=tmp_path / f"{model}.usda", options=FitOptions(jpeg_model=model),
                     trials=TrialOptions(steps=STEPS))
        summary = run_fit(job)
        fitted = read_scene(stage, layers=[tmp_path / f"{model}.usda"])
        got = dict(zip(medium_names(fitted.medium),
                       (fitted.medium.extinction, fitted.medium.albedo, fitted.medium.ambient)))
        for light in fitted.lights:
            got.update(zip(emission_names(light.path), ratios(light.emission)))
        # What holds only given a held value is scored by the conditional test above, not here.
        return summary, {n: (got[n] - want[n]) / u.sigma for n, u in summary.uncertainty.items()
                         if n not in summary.conditional}, got

    new, z_new, got_new = z_scores("blocks")
    old, z_old, got_old = z_scores("filter")
    assert z_new and set(z_new) == set(z_old)
    assert new.status != "converged" or max(map(abs, z_new.values())) <= 3, z_new
    assert old.status == "converged" and max(map(abs, z_old.values())) > 3 * max(map(abs, z_new.values())), z_old
    assert all(abs(got_new[n] - got_old[n]) <= 1e-3 * max(abs(want[n]), 1e-3) for n in want)   # the same estimates


@pytest.mark.parametrize("quality", [75, 85])
def test_blocks_of_the_same_index_share_their_error(tmp_path, clean, quality):
    """The decoded file's luma coefficients against the encoder's input's (the known error): between
    neighbouring blocks that decoded the same frequency to the same non-zero index, the errors are
    correlated about as the shared groups say (SHARED, where independent blocks gave 0). (Between
    different indices they are anti-correlated, -0.4 to -0.6 here: a smooth coefficient across a
    step's boundary rounds down on one side and up on the other. The groups leave that out, which
    over-states the error of a mean over a ramp of indices.)"""
    path = write_jpeg(tmp_path / "t.jpg", clean, quality)
    decoded = images.read_target(path).display.astype(np.float64)
    model = jpeg.BlockError(jpeg.read_tables(path), decoded)

    def coefficients(rgb):
        y = 255.0 * rgb @ np.array([0.299, 0.587, 0.114])      # JPEG's luma (T.871)
        blocks = y.reshape(y.shape[0] // 8, 8, y.shape[1] // 8, 8).transpose(0, 2, 1, 3)
        return np.einsum("vy,abyx,ux->abvu", jpeg.DCT, blocks, jpeg.DCT).reshape(*blocks.shape[:2], 64)

    error = coefficients(decoded) - coefficients(np.round(clean * 255) / 255)
    index = model.luma[1]
    groups = jpeg.shared_groups(index)
    a, b = np.s_[:, :-1], np.s_[:, 1:]                 # each block and the one to its right
    same = (groups[a] == groups[b]) & (groups[a] >= 0)
    corr = lambda m: float(np.sum(error[a][m] * error[b][m]) / np.sqrt(np.sum(error[a][m] ** 2) * np.sum(error[b][m] ** 2)))
    assert same.sum() > 100
    assert 0.5 * jpeg.SHARED < corr(same) < 1.0, corr(same)


@pytest.fixture(scope="module")
def references_fit(tmp_path_factory):
    """fit(family, seed, fmt): benchmarks/references.py's case and its target in `fmt`, fitted: (case,
    summary). Each case is built (its truth rendered) once for the module's tests, every format with it."""
    import pathlib
    import sys
    sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "benchmarks"))
    import references
    built = {}
    formats = references.FORMATS + ("jpeg85",)

    def fit(family, seed, fmt):
        if (family, seed) not in built:
            case = references.draw(family, seed)
            built[family, seed] = case, references.build(tmp_path_factory.mktemp(f"{family}-{seed}"), case, formats)
        case, paths = built[family, seed]
        return case, references.fit_case(paths, fmt, paths["stage"].parent)
    return fit


def _references_case(references_fit, family, seed, fmt):
    """benchmarks/references.py's case, its target in `fmt`, fitted and scored against the truth."""
    case, summary = references_fit(family, seed, fmt)
    import references             # on the path from the fixture
    scored = references.score(case, summary)
    print({n: round(r["z"], 2) for n, r in scored["rows"].items()})
    return scored


def test_an_unexplained_uniform_fit_takes_the_score_test_not_the_profile(references_fit):
    """benchmarks/references.py's centimetre-dense seed 3 as an 8-bit PNG: the uniform fit reaches
    the threshold with residuals beyond the error model (unexplained). Height fog's whole profile ran
    for every such fit (26 decompositions here, 194 s against 14 at load 28; a spot-rect-dome JPEG's
    83 emitters made it 40 minutes); the score test now asks first, and nothing pulls towards
    height fog: uniform fog, not tried, the status and values as the profile left them (1.32% off
    at most, 0.31 sigma)."""
    case, summary = references_fit("centimetre-dense", 3, "png")
    fog = summary["model"]["fog"]
    assert summary["status"] == "unexplained", summary["message"]
    assert fog["model"] == "uniform" and "height fog not tried" in fog["why"] and "profile" not in fog, fog


def test_a_glows_shared_jpeg_error_is_in_its_lamps_sigma(references_fit):
    """benchmarks/references.py's outside-fog seed 2 at quality 85: Lamp0's glow is off the same way
    over the whole pattern (its Y-plane mean 8 of the block model's sigma for it,
    benchmarks/results/jpeg_error_parts.md), which its lamp's colour takes and no residual shows. With
    the block model alone the fit converged with Lamp0's r/g 3.32 of its sigma off; with each
    pattern's share of its error (Problem.jpeg_shared) every value is within 3 of its sigma, and the
    estimates are the same (3.50% off for that ratio)."""
    scored = _references_case(references_fit, "outside-fog", 2, "jpeg85")
    ratio = scored["rows"]["/World/Lamp0.emission:r/g"]
    assert scored["status"] == "converged" and not scored["conditional_rows"]
    assert ratio["error"] == pytest.approx(0.0350, abs=0.001)
    assert scored["max_z"] <= 3.0, scored["rows"]


def test_a_jpegs_shared_error_is_not_taken_for_height_fog(references_fit):
    """benchmarks/references.py's thin-fog seed 3 at quality 95, uniform fog: the model-selection tests
    took the noise without each pattern's shared error (which the sigmas have), the score test tried
    height fog and the likelihood ratio kept it (28.7, 25 needed: H 162, 11.6 fog box heights), and the
    fit converged with H 4.4 of its sigma from uniform. With the sigmas' noise in both tests uniform
    fog is kept, and every determined value is within 3 of its sigma."""
    scored = _references_case(references_fit, "thin-fog", 3, "jpeg95")
    assert not any(name.endswith("usdfog:height:falloff") for name in scored["rows"]), scored["rows"]
    assert scored["max_z"] <= 3.0, scored["rows"]


def test_the_jpeg_domain_residuals_are_whitened_and_fit_end_to_end(tmp_path, capsys):
    """FitOptions.jpeg_residual "ycbcr" (usdfog/fit/ycbcr.py) on a quality-85 JPEG of _coloured_lamps: at
    the truth (the uncompressed render) the residuals are the file's error in its own YCbCr, each
    over its block-model sigma, so their RMS is near 1 (1.36 here; the block model's variances
    are within 0.5-2 of the measured error, test above); and a fit in that domain runs end to end, its
    provenance saying which residuals it compared."""
    from usdfog.fit.evaluator import TrialOptions
    from usdfog.fit.problem import NOISE, Problem
    from usdfog.fit.solve import FitOptions
    from usdfog.job import FitJob, run_fit
    from usdfog.usd.read import read_fit_settings, read_stage
    from usdfog.usd.stage import open_stage

    _, stage, linear, target = _coloured_lamps(tmp_path, capsys, 85)

    composed = open_stage(stage)
    problem = Problem(read_stage(composed), read_fit_settings(composed), images.read_target(target), jpeg_residual="ycbcr")
    assert problem.residual == "ycbcr" and problem.filter == (0, 0), problem.residual_reason
    radiance = linear[problem.pixels[:, 1], problem.pixels[:, 0]]
    r = problem.residuals(radiance)
    sigma = np.sqrt(np.diag(problem.residual_noise(radiance)))
    # One sigma for all (whitened at the target, and the truth is close to it), on the objective's scale
    # (determinacy.uncertainty's): an 8-bit step over the root of the residuals' count.
    assert np.allclose(sigma, NOISE / np.sqrt(len(r)), rtol=0.05)
    rms = float(np.sqrt(np.mean((r / sigma) ** 2)))
    assert 0.6 < rms < 1.6, rms         # measured 1.36: what the block model leaves out (Problem.JPEG_UNMODELLED)

    job = FitJob(stage=stage, out=tmp_path / "fit.usda", options=FitOptions(jpeg_residual="ycbcr"),
                 trials=TrialOptions(steps=STEPS))
    summary = run_fit(job)
    assert summary.model.residual.startswith("ycbcr ("), summary.model.residual
    assert summary.status in ("converged", "unexplained"), summary.message
    assert "ycbcr (" in (tmp_path / "fit.usda").read_text()        # the provenance says so
