"""Height fog (FogMediumAPI's usdfog:height:*): sigma_t(h) = extinction exp(-(h - h0) / H).

The references integrate the density numerically (scipy's quad, a dense trapezoid), never with the
closed form the renderer uses.
"""

import dataclasses
import functools
import json
import math

import numpy as np
import pytest
from scipy.integrate import quad, trapezoid

from usdfog.render import DEFAULT_TOLERANCE
from usdfog.scene import Medium
from usdfog.usd.read import read_scene

import conftest
from conftest import camera_usda, pixel_rays, quad_usda, sphere_light_usda

W, H = 40, 28
INV_4PI = 1.0 / (4.0 * math.pi)


def height_fog_usda(extinction, albedo, falloff, origin, ambient=0.0, lo=(-10, -10, -10), hi=(10, 10, 10),
                    scattering=None):
    extra = f'uniform token usdfog:scattering = "{scattering}"' if scattering else ""
    return f"""
    def Volume "Fog" (prepend apiSchemas = ["FogMediumAPI"]) {{
        float usdfog:extinction = {extinction}
        float usdfog:albedo = {albedo}
        float usdfog:ambient = {ambient}
        float usdfog:height:falloff = {falloff}
        float usdfog:height:origin = {origin}
        {extra}
        float3[] extent = [{tuple(map(float, lo))}, {tuple(map(float, hi))}]
    }}"""


def _density(x, falloff, origin):
    return math.exp(-(x[1] - origin) / falloff)


def depth_numeric(a, b, falloff, origin, lo, hi, n=801):
    """The integral of the density along a -> b inside the box lo..hi: a trapezoid on n points."""
    s = np.linspace(0.0, 1.0, n)
    x = a[None, :] + s[:, None] * (b - a)[None, :]
    inside = np.all((x >= lo) & (x <= hi), axis=1)
    f = np.exp(-(x[:, 1] - origin) / falloff) * inside
    return float(trapezoid(f, s) * np.linalg.norm(b - a))


def test_closed_form_depth_against_quadrature():
    """Medium.segment_depth (the closed form shaders/medium.glsl evaluates) against scipy's quad of
    the density, for rays up, down, level and nearly level, and falloffs from 0.05 to 1e4 units."""
    rng = np.random.default_rng(3)
    for falloff in (0.05, 0.7, 3.0, 40.0, 1e4):
        medium = Medium("/Fog", 0.3, 0.8, 0.0, np.eye(4), -np.ones(3), np.ones(3),
                        height_falloff=falloff, height_origin=0.4)
        for k in range(12):
            a, b = rng.uniform(-2, 2, 3), rng.uniform(-2, 2, 3)
            if k == 0:
                b[1] = a[1]                       # level: sinh(x) / x at 0
            if k == 1:
                b[1] = a[1] + 1e-4 * falloff      # within the series
            w = b - a
            length = float(np.linalg.norm(w))
            expected = quad(lambda s: math.exp(-((a + s * w / length)[1] - 0.4) / falloff), 0.0, length,
                            epsabs=0, epsrel=1e-12)[0]
            got = float(medium.segment_depth(a, b))
            assert got == pytest.approx(expected, rel=1e-9), (falloff, k)
    uniform = Medium("/Fog", 0.3, 0.8, 0.0, np.eye(4), -np.ones(3), np.ones(3))
    assert float(uniform.segment_depth(np.zeros(3), np.array([3.0, 4.0, 0.0]))) == 5.0


def _scene(stage_file, falloff, origin, lo, hi, ambient=0.0):
    body = (camera_usda(translate=(0, 3, 6), rotate=(-20, 0, 0))
            + quad_usda("Ground", [(-6, 0, -8), (6, 0, -8), (6, 0, 4), (-6, 0, 4)], color=(0.5, 0.4, 0.3))
            + height_fog_usda(0.35, 0.8, falloff, origin, ambient, lo, hi)
            + sphere_light_usda("Lamp", (0.8, 2.0, -2.5), 600, extra="bool inputs:normalize = 1"))
    return stage_file(body)


KD = np.array([0.5, 0.4, 0.3])


@pytest.fixture(scope="module")
def height_integral(tmp_path_factory):
    """test_height_fog_render_against_integral's stage and its reference at every 5th pixel away from
    the lamp, the same for both quadratures and so integrated once: (stage, [(pixel, expected)])."""
    falloff, origin, sigma_t, albedo, ambient = 1.5, 1.0, 0.35, 0.8, 0.04
    lo, hi = np.array([-20.0, -1.0, -20.0]), np.array([20.0, 12.0, 20.0])
    path = _scene(functools.partial(conftest.write_stage, tmp_path_factory.mktemp("height")),
                  falloff, origin, lo, hi, ambient)
    scene = read_scene(path)
    light = scene.lights[0]
    p = light.position
    o, w = pixel_rays(scene, W, H)
    references = []
    for i in range(0, len(o), 5):
        t_hit = -o[i, 1] / w[i, 1] if w[i, 1] < 0 else math.inf
        x_hit = o[i] + t_hit * w[i]
        on_ground = math.isfinite(t_hit) and abs(x_hit[0]) < 5.9 and -7.9 < x_hit[2] < 3.9
        tb = t_hit if on_ground else conftest.box_exit(o[i:i + 1], w[i:i + 1], lo, hi)[0]
        b = float(np.dot(p - o[i], w[i]))
        if np.linalg.norm(o[i] + b * w[i] - p) < 0.2:
            continue

        def integrand(t):
            x = o[i] + t * w[i]
            d = np.linalg.norm(x - p)
            tau = depth_numeric(o[i], x, falloff, origin, lo, hi, 201) + depth_numeric(x, p, falloff, origin, lo, hi, 201)
            return _density(x, falloff, origin) * math.exp(-sigma_t * tau) / (d * d)

        points = [b] if 0 < b < tb else None
        fog = albedo * sigma_t * INV_4PI * quad(integrand, 0.0, tb, points=points, epsrel=1e-7, limit=200)[0]
        tau_view = depth_numeric(o[i], o[i] + tb * w[i], falloff, origin, lo, hi)
        expected = fog * light.radiant_intensity + albedo * ambient * (1 - math.exp(-sigma_t * tau_view))
        if on_ground:
            to_light = p - x_hit
            d = np.linalg.norm(to_light)
            tau = tau_view + depth_numeric(x_hit, p, falloff, origin, lo, hi)
            expected = expected + KD / math.pi * light.radiant_intensity * to_light[1] / d ** 3 * math.exp(-sigma_t * tau)
        references.append((i, expected))
    return path, references


@pytest.mark.parametrize("quadrature", ["steps", "tolerance"])
def test_height_fog_render_against_integral(height_integral, quadrature):
    """Camera in height fog (H = 1.5, h0 = 1) over a lit ground plane, a point light in the fog and
    an ambient L_m: in-scatter sigma_s(x) f I exp(-tau_view - tau_light) / d^2, the surface's
    kd / pi I cos / d^2 exp(-tau), and rho L_m (1 - exp(-tau_D)), with every tau a numeric integral of
    the density, against both quadratures (the fits' 400 steps, the render's tolerance)."""
    path, references = height_integral
    options = {"tolerance": DEFAULT_TOLERANCE} if quadrature == "tolerance" else {}
    scene, image = conftest.render(path, W, H, **options)
    assert scene.medium.height and scene.medium.height_falloff == pytest.approx(1.5)
    rendered = image.reshape(-1, 3)
    worst = max(float(np.max(np.abs(rendered[i] / expected - 1))) for i, expected in references)
    assert len(references) > 150
    assert worst < 0.005, f"worst relative error {worst:.2e} over {len(references)} pixels"


@pytest.mark.parametrize("quadrature", ["steps", "tolerance"])
def test_a_long_falloff_renders_the_uniform_fog(stage_file, quadrature):
    """H far beyond the box (1e6 units, density within 1e-5 of 1 in it) renders what the uniform fog
    of the same extinction renders, through the height-fog programs."""
    lo, hi = np.array([-20.0, -1.0, -20.0]), np.array([20.0, 12.0, 20.0])
    options = {"tolerance": DEFAULT_TOLERANCE} if quadrature == "tolerance" else {}
    _, height = conftest.render(_scene(stage_file, 1e6, 0.0, lo, hi, 0.03), W, H, **options)
    _, uniform = conftest.render(_scene(stage_file, 0.0, 0.0, lo, hi, 0.03), W, H, **options)
    assert np.abs(height / uniform - 1).max() < 2e-4


def test_fallbacks_mean_uniform_fog(stage_file):
    path = stage_file(camera_usda() + conftest.fog_usda(0.2, 0.9) + sphere_light_usda("Lamp", (0, 0, -3), 10))
    medium = read_scene(path).medium
    assert not medium.height and medium.height_falloff == 0.0 and medium.height_origin == 0.0
    assert medium.inverse_falloff == 0.0


def test_up_axis_z_is_the_height(tmp_path):
    text = conftest.HEADER.replace('upAxis = "Y"', 'upAxis = "Z"') + 'def Xform "World" {\n' + \
        camera_usda() + height_fog_usda(0.2, 0.9, 2.0, 1.0) + sphere_light_usda("Lamp", (0, 0, -3), 10) + "\n}\n"
    path = tmp_path / "z.usda"
    path.write_text(text)
    medium = read_scene(path).medium
    assert medium.up == (0.0, 0.0, 1.0)
    assert medium.density(np.array([5.0, 7.0, 3.0])) == pytest.approx(math.exp(-1.0))


def test_height_fog_matches_mitsuba_heterogeneous_medium(stage_file):
    """usdfog's height fog against Mitsuba's `heterogeneous` medium on the density grid the adapter
    bakes (usdfog.pathtrace), single scattering: camera in the fog, a point light, a lit ground."""
    from test_pathtrace import CAMERA, GROUND, LAMP, _single_scattering_agreement
    lo, hi = (-10, -1, -10), (10, 10, 10)
    scene = read_scene(stage_file(camera_usda(**CAMERA) + GROUND + LAMP
                                  + height_fog_usda(0.25, 0.8, 1.5, 1.0, 0.0, lo, hi)))
    assert pathtrace_dict(scene)["fog"]["type"] == "heterogeneous"
    rms_z, beyond, means, blocks, noise = _single_scattering_agreement("height fog against Mitsuba",
                                                                       scene, 48, 32, 256, 200, (1, 2))
    assert np.abs(means).max() < 0.01
    assert rms_z < 1.3
    assert beyond < 0.01


def pathtrace_dict(scene):
    from usdfog import pathtrace
    return pathtrace.scene_dict(scene, 8, 6)


def test_multiple_scattering_in_height_fog_is_refused(capfd, stage_file, tmp_path):
    """usdfog/indirect/ traces multiple scattering in uniform fog only: a height-fog Volume that asks
    for it is refused, one line naming the attribute, exit 4, nothing written."""
    from test_cli_errors import Untouched, assert_one_line_error, run
    path = stage_file(camera_usda() + height_fog_usda(0.2, 0.9, 2.0, 0.0, scattering="multiple")
                      + sphere_light_usda("Lamp", (0, 0, -3), 10))
    out = tmp_path / "out.png"
    guard = Untouched(path, out)
    code, stdout, stderr = run(capfd, "render", path, "-o", out, "--resolution", "8x6")
    assert_one_line_error(code, stdout, stderr, 4, "/World/Fog.usdfog:scattering", "height fog")
    guard.check()


def height_truth(falloff) -> str:
    """The street's lamps as test_fit's truth has them, in denser height fog of `falloff`."""
    from test_fit import LAMPS
    from fitting import overs
    return overs(LAMPS, extinction=0.12, albedo=0.75, ambient=0.05, height_falloff=falloff)


def _fit_from_fallbacks(tmp_path, capsys, falloff):
    from test_fit import _from_fallbacks, _lamp_patterns
    from fitting import fit, setup
    stage = setup(tmp_path, "street_lamps", height_truth(falloff), capsys)
    _from_fallbacks(stage)
    _lamp_patterns(capsys, stage)
    return stage, fit(capsys, stage)


@pytest.mark.parametrize("falloff", [3.0])
def test_height_fog_fitted_from_the_fallbacks(tmp_path, capsys, falloff):
    """A target of height fog (H = 3, about the lamps' height of 4.5; h0 the fallback 0) fitted from
    the schema's fallbacks (extinction 0, uniform): the fit finds uniform fog does not explain it,
    keeps the height model and recovers sigma_t0 and H within 2%, the rest as for uniform fog."""
    from fitting import emissions
    stage, result = _fit_from_fallbacks(tmp_path, capsys, falloff)
    fog = result["model"]["fog"]
    assert fog["model"] == "height", fog
    out = tmp_path / "street_lamps.fogfit.usda"
    fitted, truth = read_scene(stage, layers=[out]).medium, read_scene(stage, layers=[tmp_path / "truth.usda"]).medium
    assert fitted.height_falloff == pytest.approx(falloff, rel=0.02)
    assert fitted.extinction == pytest.approx(truth.extinction, rel=0.02)
    assert fitted.albedo == pytest.approx(truth.albedo, rel=0.02)
    assert result["parameters"]["/World/Fog.usdfog:height:falloff"] == pytest.approx(fitted.height_falloff, rel=1e-6)
    truth_e = emissions(stage, [tmp_path / "truth.usda"])
    for path, e in emissions(stage, [out]).items():
        assert np.allclose(e, truth_e[path], rtol=0.02), path
    assert fog["objective"]["height"] < fog["objective"]["uniform"]
    assert result["status"] == "converged" and result["undetermined"] == {}
    assert "/World/Fog.usdfog:height:falloff" in result["uncertainty"]
    _check_density_network(stage, out, fitted)
    # A callback that stops the fit in the profile (below anything uniform fog reaches here) stops it
    # there: "stopped", the uniform fit's values.
    from usdfog.job import job_from_fields, run_fit
    stopped = run_fit(job_from_fields(dict(stage=stage, out=tmp_path / "stopped.usda", steps=48)),
                      progress=lambda p: p.objective > 0.5 * fog["objective"]["uniform"])
    assert stopped.status == "stopped" and stopped.model.fog["model"] == "uniform", stopped.model.fog


def _check_density_network(stage, layer, medium):
    """The fit layer's fog material carries the height fog's density as a MaterialX network of
    standard nodes: exp(-(up . P_world - h0) / H) scaling the three coefficients."""
    import MaterialX as mx
    from pxr import Usd, UsdShade
    from usdfog.usd import materialx
    from fitting import validation_errors
    composed = Usd.Stage.Open(str(stage))
    composed.GetSessionLayer().subLayerPaths.append(str(layer))
    root = f"/World/{materialx.MATERIAL}"
    shader = lambda name: UsdShade.Shader(composed.GetPrimAtPath(f"{root}/{name}"))
    assert shader("position").GetInput("space").Get() == "world"
    assert tuple(shader("height").GetInput("in2").Get()) == pytest.approx(medium.up)
    assert shader("rate").GetInput("in2").Get() == pytest.approx(-1.0 / medium.height_falloff, rel=1e-6)
    scattering = shader("scattering").GetInput("scattering").GetConnectedSources()[0][0].source
    assert scattering.GetPath() == f"{root}/scattering_density"
    assert np.allclose(shader("scattering_density").GetInput("in1").Get(), medium.albedo * medium.extinction, rtol=1e-5)
    assert validation_errors(composed) == []
    library = mx.createDocument()
    mx.loadLibraries(mx.getDefaultDataLibraryFolders(), mx.getDefaultDataSearchPath(), library)
    material = UsdShade.Material(composed.GetPrimAtPath(root))
    for s in (UsdShade.Shader(p) for p in material.GetPrim().GetChildren()):
        node = s.GetIdAttr().Get()
        definition = library.getNodeDef("ND_UsdPreviewSurface_surfaceshader" if node == "UsdPreviewSurface" else node)
        assert definition is not None, node
        for put in s.GetInputs():
            assert definition.getActiveInput(put.GetBaseName()) is not None, (node, put.GetBaseName())
    valid, message = materialx.document(medium, 1.0).validate()
    assert valid, message


def test_a_uniform_target_keeps_the_uniform_model(tmp_path, capsys):
    """A uniform target, and a stage that authors height fog (H = 5): the fit tries both models, the
    height model lowers the objective by no more than noise, and the uniform fog is what it writes
    (falloff 0 over the stage's 5), with the truth's values."""
    from test_fit import LAMPS, _lamp_patterns
    from fitting import fit, medium, overs, refuses_multiple_scattering, setup
    edit = lambda text: text.replace("float usdfog:ambient = 0.03", "float usdfog:ambient = 0.03\n"
                                     "        float usdfog:height:falloff = 5")
    stage = setup(tmp_path, "street_lamps", overs(LAMPS, extinction=0.09, albedo=0.75, ambient=0.05, height_falloff=0),
                  capsys, edit=edit)
    assert read_scene(stage).medium.height_falloff == 5.0
    _lamp_patterns(capsys, stage)
    refuses_multiple_scattering(capsys, stage, "height fog (/World/Fog.usdfog:height:falloff 5)")
    result = fit(capsys, stage)
    fog = result["model"]["fog"]
    assert fog["model"] == "uniform", fog
    assert len(fog["profile"]) >= 7
    out = tmp_path / "street_lamps.fogfit.usda"
    assert read_scene(stage, layers=[out]).medium.height_falloff == 0.0
    assert np.allclose(medium(stage, [out]), [0.09, 0.75, 0.05], rtol=0.01)


def test_height_fog_in_blender_renders_as_usdfog_does(stage_file, tmp_path):
    """`usdfog blender`'s fog material carries the height fog's density (position, dot product and
    math nodes): Cycles at single scattering against usdfog's render of a ground and a wall in height
    fog lit by a point light, image mean within 2%, as the uniform mappings (tests/test_blender.py)."""
    from usdfog import blender
    from usdfog.images import write_image
    from usdfog.render import Renderer
    from test_blender import SAMPLES, SIZE, _pixels
    body = (camera_usda(translate=(0, 2, 6), rotate=(-12, 0, 0))
            + quad_usda("Ground", [(-6, 0, -12), (6, 0, -12), (6, 0, 4), (-6, 0, 4)])
            + quad_usda("Wall", [(-6, 0, -8), (6, 0, -8), (6, 5, -8), (-6, 5, -8)], color=(0.4, 0.45, 0.5))
            + sphere_light_usda("Lamp", (0.5, 3.0, -3.0), 300, extra="bool inputs:normalize = 1")
            + height_fog_usda(0.3, 0.8, 1.5, 0.0, 0.0, (-8, -1, -14), (8, 8, 8)))
    scene = read_scene(stage_file(body))
    cycles = tmp_path / "cycles.png"
    blender.render(scene, blender.settings("single", *SIZE, samples=SAMPLES, filter_width=0.01), cycles)
    with Renderer(scene, *SIZE) as renderer:
        write_image(tmp_path / "usdfog.png", renderer.render(steps=64))
    a, b = _pixels(cycles), _pixels(tmp_path / "usdfog.png")
    uniform = dataclasses.replace(scene, medium=scene.medium.with_height(0.0))
    with Renderer(uniform, *SIZE) as renderer:
        write_image(tmp_path / "uniform.png", renderer.render(steps=64))
    c = _pixels(tmp_path / "uniform.png")
    mean = a.mean() / b.mean() - 1
    print(f"height fog: Cycles image mean {a.mean():.2f}, usdfog's {b.mean():.2f} ({100 * mean:+.2f}%), "
          f"uniform fog's {c.mean():.2f}; mean absolute error {np.abs(a - b).mean():.2f}/255")
    assert abs(mean) <= 0.02 and np.abs(a - b).mean() <= 3.0
    assert abs(c.mean() / b.mean() - 1) > 0.1       # the test tells height fog from uniform


def test_inspect_states_the_height_fog_with_its_units(capfd, stage_file):
    from test_cli_errors import run
    path = stage_file(camera_usda() + height_fog_usda(0.2, 0.9, 2.5, 1.0) + sphere_light_usda("Lamp", (0, 0, -3), 10))
    code, out, err = run(capfd, "inspect", path)
    assert code == 0, err
    assert "height fog: sigma_t falls off as exp(-(h - 1) / 2.5), h the height along upAxis Y in scene units" in out
    code, out, err = run(capfd, "inspect", path, "--json")
    assert json.loads(out)["medium"]["height"] == {"falloff": 2.5, "origin": 1.0, "up": [0.0, 1.0, 0.0],
                                                   "units": "scene units along the up axis"}


def test_the_trials_reproduce_the_height_fog_march(stage_file):
    """The decomposition (shaders/decompose.glsl) of height fog: the trials' radiance, exact and tabulated,
    at other extinctions and albedos than the stage's, against the march itself at those values."""
    from fitting import check_trials_against_march
    lo, hi = np.array([-20.0, -1.0, -20.0]), np.array([20.0, 12.0, 20.0])
    check_trials_against_march(read_scene(_scene(stage_file, 1.5, 1.0, lo, hi, 0.04)), (W, H), 64, ((0.2, 0.6), (0.55, 0.9)))


def test_the_selection_statistic_is_chi_square_with_one_degree_of_freedom():
    """fit/height.py's likelihood ratio against known truth: a linear model and one with a column
    more, both fitted by unweighted least squares (as the fit's objective is) to data of the smaller
    one plus noise of a known covariance with correlated neighbours and unequal variances (a
    filter's overlapping samples, a weighted mean's residuals). Over 4000 draws the statistic has
    chi-square(1)'s mean 1, and 5% of the draws above its 95% point 3.84; the drop in units of the
    residuals' mean noise variance (the rule before issue 24's round 3) is not that distribution."""
    from usdfog.fit.height import chi2_drop
    rng = np.random.default_rng(24)
    n = 120
    t = np.linspace(0.0, 1.0, n)
    less = np.column_stack([np.ones(n), t])
    more = np.column_stack([less, np.exp(-3.0 * t)])
    scale = np.sqrt(np.linspace(0.5, 2.0, n)) * 1e-3
    C = np.exp(-np.abs(t[:, None] - t[None, :]) / 0.05) * np.outer(scale, scale)
    noise = rng.standard_normal((4000, n)) @ np.linalg.cholesky(C).T
    y = less @ np.array([0.3, 0.2]) + noise
    residual = lambda X, y: y - X @ np.linalg.lstsq(X, y, rcond=None)[0]
    stats, units = [], []
    for row in y:
        r_less, r_more = residual(less, row), residual(more, row)
        stats.append(chi2_drop(r_more, r_less, C))
        units.append((r_less @ r_less - r_more @ r_more) / np.mean(np.diag(C)))
    stats = np.array(stats)
    assert stats.mean() == pytest.approx(1.0, abs=0.07)            # sigma of the mean: sqrt(2 / 4000) = 0.022
    assert np.mean(stats > 3.841) == pytest.approx(0.05, abs=0.01)
    assert np.mean(units) > 4.0                                      # the old unit: several times too small here


def test_h_is_held_and_named_where_the_patterns_see_one_height(tmp_path, capsys):
    """A lamp at the camera's height, a wall it lights, and one fog line along the horizon row through
    the lamp's glow onto the wall: every sample's ray is level (the row's pixel centres are the
    principal point's height) and the lamp lies at that height too, so every optical depth the samples
    read is a length times the density at that one height, h0 here: sigma_t0 whatever H. The profile
    over H is flat (exactly: no edge of the range is reached through a bound either), so the fit keeps
    the stage's H (the truth's), names it in `undetermined` (kept at the stage's value, in no valley
    with another), and `model.fog` says the patterns do not see the density change with height. One
    line of 48 samples is little to judge the rest by under the determinacy check's 8-bit noise, so
    the albedo and the lamp's emission are held too, where the fit left them: at the truth."""
    from fitting import add, fit, run
    from usdfog import images
    size = (64, 41)                       # odd: row 20's centre (y 20.5) is the horizon
    falloff, level = 2.0, 1.0
    camera = camera_usda(translate=(0, level, 4))
    wall = quad_usda("Wall", [(-10, -1, -12), (10, -1, -12), (10, 8, -12), (-10, 8, -12)], color=(0.5, 0.45, 0.4))

    def stage_text(extinction, albedo, ambient, intensity):
        return (conftest.HEADER + 'def Xform "World" {\n' + camera + wall
                + sphere_light_usda("Lamp", (1.0, level, -8.0), intensity)
                + height_fog_usda(extinction, albedo, falloff, level, ambient, (-10, -1, -20), (10, 8, 6)) + "\n}\n")
    truth, stage = tmp_path / "truth.usda", tmp_path / "scene.usda"
    truth.write_text(stage_text(0.06, 0.8, 0.03, 40.0))
    stage.write_text(stage_text(0.02, 0.6, 0.01, 15.0))
    _, linear = conftest.render(truth, *size)
    target = images.write_image(tmp_path / "target.exr", linear)
    code, _, err = run(capsys, "pattern", "settings", stage, "--target-image", target,
                       "--scene-resolution", f"{size[0]}x{size[1]}")
    assert code == 0, err
    add(capsys, stage, "fog", [(1.0, 20.5), (63.0, 20.5)], None, "--samples", "48")
    result = fit(capsys, stage)
    fog = result["model"]["fog"]
    name = "/World/Fog.usdfog:height:falloff"
    assert fog["model"] == "height" and fog["falloff"] == falloff, fog
    assert "the patterns do not see the density change with height" in fog["why"], fog["why"]
    assert result["undetermined"][name] == {"value": falloff, "kept": "stage", "with": []}
    assert all(name not in held["with"] for held in result["undetermined"].values())
    assert all(held["kept"] == "fit" for n, held in result["undetermined"].items() if n != name)
    assert name not in result["uncertainty"] and result["status"] == "converged"
    assert abs(fog["objective"]["height"] - fog["objective"]["uniform"]) < 1e-12
    fitted = read_scene(stage, layers=[tmp_path / "scene.fogfit.usda"])
    assert fitted.medium.height_falloff == falloff
    assert [fitted.medium.extinction, fitted.medium.albedo, fitted.medium.ambient] == pytest.approx([0.06, 0.8, 0.03],
                                                                                                    rel=0.02)
    assert np.allclose(fitted.lights[0].emission, read_scene(truth).lights[0].emission, rtol=0.02)


def _small_height_fog_case(tmp_path, capsys, kind):
    """The street example's height fog (height_truth(3.0)) at 64x41, its target rendered from the
    truth as an 8-bit PNG with 1/255 Gaussian noise (`kind` "noise") or a JPEG of quality 85
    ("jpeg"), fitted from the schema's fallbacks with the lamp patterns of test_fit.py."""
    from test_fit import _from_fallbacks, _lamp_patterns
    from test_jpeg import write_jpeg
    from fitting import run, setup
    from usdfog import images
    size = (64, 41)
    stage = setup(tmp_path, "street_lamps", height_truth(3.0), capsys, target_name="clean.exr", size=size)
    display = images.display_encode(images.read_exr(tmp_path / "clean.exr"))
    if kind == "jpeg":
        target = write_jpeg(tmp_path / "target.jpg", display, 85)
    else:
        noisy = display + np.random.default_rng(24).normal(0.0, 1.0 / 255, display.shape)
        target = images.write_image(tmp_path / "target.png",
                                    images.display_decode(np.clip(noisy, 0, 1).astype(np.float32)))
    code, _, err = run(capsys, "pattern", "settings", stage, "--target-image", target)
    assert code == 0, err
    _from_fallbacks(stage)
    _lamp_patterns(capsys, stage, size=size)
    return stage, read_scene(stage, layers=[tmp_path / "truth.usda"])


def test_a_noisy_height_fog_target_is_found_within_its_sigma(tmp_path, capsys):
    """Issue 24's wrong answers reported as right ones, on a 64x41 case: a noisy 8-bit target of
    height fog fitted from the fallbacks keeps the height model (by the likelihood ratio in the
    residuals' own noise, not a per-sample floor), converges, and every value, sigma_t0 and H
    included, lies within 3 of the sigmas it reports, H's among them (the joint sigma: sigma_t0's
    with H held was 6.6 of its sigma off on the stability suite's noisy seed 8)."""
    from fitting import fit
    from test_stability import stability
    stage, truth = _small_height_fog_case(tmp_path, capsys, "noise")
    result = fit(capsys, stage)
    fog = result["model"]["fog"]
    assert fog["model"] == "height" and "likelihood ratio" in fog["why"], fog
    assert result["status"] == "converged" and result["undetermined"] == {}, result["message"]
    fitted = read_scene(stage, layers=[tmp_path / "street_lamps.fogfit.usda"])
    sigma = result["uncertainty"]
    assert "/World/Fog.usdfog:height:falloff" in sigma
    assert stability.max_z(fitted, truth, sigma) < 3.0, (fitted.medium, truth.medium, sigma)


def test_a_jpeg_height_fog_target_is_not_reported_right_where_it_is_wrong(tmp_path, capsys):
    """The same case as a JPEG of quality 85: height fog is tried (the uniform fit's JPEG threshold
    let uniform fog "converge" 17% off a height fog's sigma_t0 on the stability suite's JPEG seed 8,
    height fog never tried), and whatever the fit keeps, it does not say "converged" with a value
    more than 3 of its sigmas off (at 64x41 the height model lowers the objective 20-fold, H within
    5%, but its residuals stay above what the block model explains: uniform fog is kept, not
    converged)."""
    from fitting import fit
    from test_stability import stability
    stage, truth = _small_height_fog_case(tmp_path, capsys, "jpeg")
    result = fit(capsys, stage)
    fog = result["model"]["fog"]
    assert fog["profile"] and fog["objective"]["height"] < fog["objective"]["uniform"], fog
    fitted = read_scene(stage, layers=[tmp_path / "street_lamps.fogfit.usda"])
    if result["status"] == "converged":
        assert stability.max_z(fitted, truth, result["uncertainty"]) < 3.0, (fitted.medium, result["uncertainty"])
    else:
        assert fog["model"] == "uniform" and "does not explain the samples either" in fog["why"], fog


def test_the_score_test_reads_the_height_from_two_short_marches(tmp_path, capsys):
    """The score test's derivative along 1/H (height.height_direction: two marches of SCORE_STEPS,
    with and without a falloff of SCORE_FALLOFF box heights) against the one it replaced, from the
    decomposition at that falloff at the fit's steps (issue 24: 5.5 of the street example's 13.5 CPU
    s): at the uniform fog of the truth's sigma_t0 on the 64x41 JPEG height fog target the two
    derivatives agree within 5% and so do the scores (8.16 against 8.10 when written: the residuals'
    excess over the noise scales the noise there), and on that fog's own uniform render, where nothing
    pulls towards height fog, both scores are 0 to rounding."""
    import types
    from usdfog.fit import height
    from usdfog.fit.evaluator import Evaluator, TrialOptions
    from usdfog.fit.problem import Problem
    from usdfog.images import read_target, write_image
    from usdfog.usd.read import read_fit_settings, read_stage
    from usdfog.usd.stage import open_stage
    stage, truth = _small_height_fog_case(tmp_path, capsys, "jpeg")
    composed = open_stage(stage)
    settings = read_fit_settings(composed)
    scene = read_stage(composed)
    flat = types.SimpleNamespace(medium=truth.medium.with_height(0.0), lights=truth.lights, noise=None)

    def scores(target):
        problem = Problem(scene, settings, target)
        with Evaluator(problem, TrialOptions(steps=48)) as evaluator:
            marched = height.score(problem, evaluator, flat)
            r = height.residuals(evaluator, flat)
            evaluator.use_falloff(height.SCORE_FALLOFF * height.box_height(scene.medium))
            decomposed = height.residuals(evaluator, flat) - r
            evaluator.use_falloff(0.0)
            j = height.height_direction(problem, evaluator, flat, height.SCORE_STEPS)
        # The replaced test's statistic from the decomposition's derivative, the same noise and Jacobian.
        original = height.height_direction
        height.height_direction = lambda *_: decomposed
        try:
            with Evaluator(problem, TrialOptions(steps=48)) as evaluator:
                reference = height.score(problem, evaluator, flat)
        finally:
            height.height_direction = original
        return marched, reference, j, decomposed

    marched, reference, j, decomposed = scores(read_target(settings.target))
    assert marched == pytest.approx(reference, rel=0.05) and marched > 1.0, (marched, reference)
    assert np.linalg.norm(j - decomposed) < 0.05 * np.linalg.norm(decomposed)
    # The uniform fog's own render as the target: the residuals are the trials' quadrature against
    # the target's (48 steps each), nothing along height fog.
    from usdfog.render import Renderer, RenderOptions
    with Renderer(dataclasses.replace(truth, medium=flat.medium), 64, 41, RenderOptions(steps=48)) as renderer:
        write_image(tmp_path / "uniform.exr", renderer.render())
    marched, reference, *_ = scores(read_target(tmp_path / "uniform.exr"))
    assert marched < 1e-3 * height.SCORE_CHI2 and reference < 1e-3 * height.SCORE_CHI2, (marched, reference)
