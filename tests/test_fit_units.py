"""The fit's parts on their own, without GL: parameters, objective, optimisers, determinacy, and the
variable-projection start on a problem whose radiance parts are written out by hand."""

import dataclasses
import math

import numpy as np
import pytest

from usdfog.fit.determinacy import UNDETERMINED, jacobian, noise_uncertainty, to_hold, uncertainty
from usdfog.fit.objective import Objective
from usdfog.fit.optimize import METHODS, Stop
from usdfog.fit.params import Parameter, ParameterSpace, emission_names, extinction_range, medium_names
from usdfog.fit.problem import Problem
from usdfog.fit.scan import RHO_GRID, scan
from usdfog.fit.trials import Trials, sigma_grid
from usdfog.images import Target, display_encode
from usdfog.patterns import FitSettings, Pattern
from usdfog.render import TABLE_SIZE, Parts
from usdfog.scene import Camera, Light, Medium, Scene


# -- parameters ------------------------------------------------------------------------------------

def test_asinh_parameters_leave_zero_and_their_scale_does_not_vanish_there():
    p = Parameter("x", 0.0, 0.0, 10.0, "asinh", scale=0.01)
    lo, hi = p.bounds
    assert lo == 0.0 and hi == pytest.approx(np.arcsinh(1000))
    # dx/dz at 0 is the scale: a step inwards from the bound moves the value.
    assert p.from_internal(1e-3) == pytest.approx(1e-5, rel=1e-3)
    assert p.from_internal(p.to_internal(5.0) + 1e-6) - 5.0 == pytest.approx(math.hypot(5.0, 0.01) * 1e-6, rel=1e-3)
    for x in (0.0, 1e-4, 0.3, 10.0):
        assert p.from_internal(p.to_internal(x)) == pytest.approx(x, abs=1e-15, rel=1e-12)
    assert p.from_internal(50.0) == 10.0      # beyond the bound clamps


def test_albedo_is_linear_up_to_its_bound():
    p = Parameter("rho", 1.0, 0.0, 1.0, "linear", scale=0.5)
    assert p.bounds == (0.0, 2.0) and p.to_internal(1.0) == 2.0
    assert p.from_internal(1.9) == pytest.approx(0.95)


# -- objective -------------------------------------------------------------------------------------

def _objective(target, clipped=None, fog=None):
    n = len(target)
    return Objective(np.zeros(n, bool) if fog is None else fog, np.ones(n), np.asarray(target, float),
                     np.zeros(n, bool) if clipped is None else clipped)


def test_hue_meets_itself_across_red_and_weighs_nothing_at_grey():
    # Two reds at hue 0.99 and 0.01 differ by 0.02 of the circle, not 0.98.
    red_a, red_b = np.array([[1.0, 0.0, 0.06]]), np.array([[1.0, 0.06, 0.0]])
    near = _objective(red_a).residuals(red_b)
    far = _objective(red_a).residuals(np.array([[0.0, 1.0, 1.0]]))
    assert np.sum(near ** 2) < 0.01 * np.sum(far ** 2)
    grey = _objective(np.array([[0.5, 0.5, 0.5]]))
    assert np.allclose(grey.residuals(np.array([[0.5, 0.5, 0.5]])), 0.0)


def test_a_clipped_sample_only_says_at_least_this_bright():
    o = _objective(np.array([[1.0, 1.0, 1.0]]), clipped=np.array([True]))
    assert np.allclose(o.residuals(np.array([[1.0, 0.2, 0.9]])), 0.0)      # brighter or as bright: free
    assert o.residuals(np.array([[0.5, 0.5, 0.5]]))[0] == pytest.approx(-0.5)


# -- optimisers ------------------------------------------------------------------------------------

def _rosenbrock(z):
    return np.array([10 * (z[1] - z[0] ** 2), 1 - z[0]])


@pytest.mark.parametrize("method", ["least-squares", "nelder-mead"])
def test_optimisers_sit_on_a_bound_when_the_minimum_lies_beyond_it(method):
    # The minimum (1, 1) lies beyond the upper bound 0.5 of z0: the constrained minimum is on it.
    bounds = (np.array([-2.0, -2.0]), np.array([0.5, 2.0]))
    outcome = METHODS[method](_rosenbrock, np.array([-1.2, 1.0]), bounds, max_evals=4000)
    assert outcome.ended == "done"
    assert outcome.z[0] == pytest.approx(0.5, abs=2e-3) and outcome.z[1] == pytest.approx(0.25, abs=5e-3)


@pytest.mark.parametrize("method", list(METHODS))
def test_the_budget_is_a_hard_cap(method):
    calls = []

    def residuals(z):
        calls.append(z)
        return _rosenbrock(z)

    bounds = (np.full(2, -5.0), np.full(2, 5.0))
    outcome = METHODS[method](residuals, np.array([-1.2, 1.0]), bounds, max_evals=5)
    assert len(calls) == 5 and outcome.nfev == 5 and outcome.ended == "budget"


def test_a_residual_function_can_stop_the_run():
    def residuals(z):
        raise Stop("callback")
    outcome = METHODS["least-squares"](residuals, np.zeros(2), (np.full(2, -1.0), np.full(2, 1.0)), max_evals=10)
    assert outcome.ended == "callback"


# -- determinacy -----------------------------------------------------------------------------------

def test_a_parameter_at_its_bound_is_judged_by_moving_it_inwards():
    # r depends on z1 only for z1 >= 0 (a quantity >= 0 on its lower bound): central differences
    # would halve its slope; mirrored (|z|) they would see none. One-sided inwards sees all of it.
    def residuals(z):
        return np.array([z[0] - 0.3, 0.5 * z[1], z[0] + z[1]])
    bounds = (np.array([-1.0, 0.0]), np.array([1.0, 1.0]))
    J = jacobian(residuals, np.array([0.2, 0.0]), bounds)
    assert np.allclose(J, [[1.0, 0.0], [0.0, 0.5], [1.0, 1.0]], atol=1e-9)


def test_what_the_residuals_do_not_see_is_held_with_what_it_trades_against():
    rng = np.random.default_rng(1)
    a = rng.normal(size=200)
    # Column 2 sees nothing; columns 0 and 1 move the residuals together (a valley).
    J = np.stack([a, a, np.zeros(200), rng.normal(size=200)], axis=1)
    hold = to_hold(["a", "b", "unseen", "d"], J)
    assert set(hold) == {"unseen", "a"} or set(hold) == {"unseen", "b"}
    held_valley = next(n for n in hold if n != "unseen")
    assert hold[held_valley] == [{"a": "b", "b": "a"}[held_valley]]
    keep = [k for k, n in enumerate(["a", "b", "unseen", "d"]) if n not in hold]
    assert (uncertainty(J[:, keep]) <= UNDETERMINED).all()


# -- the variable-projection start, on parts written out by hand -------------------------------------

W, H = 40, 30


def _scene(lights=2):
    camera = Camera("/Cam", np.eye(4), "perspective", 20.0, 36.0, 27.0)
    medium = Medium("/Fog", 0.1, 0.7, 0.02, np.eye(4), np.array([-10.0, -10, -40]), np.array([10.0, 10, 5]))
    light = Light("/L0", "sphere", np.array([0.0, 0, -5]), np.array([0.0, 0, -1]), 0.1, 100.0, 0.0, (1.0, 0.8, 0.6),
                  geometry_factor=0.25)
    lamps = tuple(dataclasses.replace(light, path=f"/L{k}", position=np.array([2.0 * k - 1, 0, -5]))
                  for k in range(lights))
    return Scene("scene.usda", None, camera, lamps, (), medium)


def _problem(scene, display, clipped=None):
    glow = Pattern("/UsdFogFit/glow", "glow", (12.0, 15.0), (20.0, 15.0), (12.0, 15.0), (20.0, 15.0), 3, 12, 1.0)
    fog = Pattern("/UsdFogFit/fog", "fog", (2.0, 28.0), (38.0, 3.0), (2.0, 28.0), (38.0, 3.0), 1, 24, 1.0)
    settings = FitSettings("/UsdFogFit", None, scene_resolution=(W, H), patterns=(glow, fog))
    target = Target("target.exr", display, np.zeros((H, W), bool) if clipped is None else clipped, "lin", True)
    return Problem(scene, settings, target)


def _parts(pixels, lights, medium, rng):
    """Radiance parts that vary smoothly over the image, as a render's do: each a random level times
    a random low-frequency wave in x and y; sigma_t tabulated on the fit's grid for `medium`'s box."""
    scale, upper = extinction_range(medium)
    sigma = sigma_grid(upper, scale)
    x, y = pixels[:, 0].astype(float), pixels[:, 1].astype(float)

    def field(lo, hi, *shape):
        level = rng.uniform(lo, hi, shape)
        phase = rng.uniform(0, 2 * np.pi, (2, *shape))
        wave = np.sin(0.15 * x.reshape(-1, *[1] * len(shape)) + phase[0]) * np.cos(0.2 * y.reshape(-1, *[1] * len(shape)) + phase[1])
        return level * (1.0 + 0.5 * wave)

    tau = field(1.0, 30.0, lights, 6)                                # node path lengths
    c = field(0.0, 1e-3, lights, 6, 3)                               # node weights
    table = np.einsum("plkc,plkj->pljc", c, np.exp(-sigma[None, None, None, :] * tau[..., None]))
    slope = -np.einsum("plkc,plkj->pljc", c * tau[..., None], np.exp(-sigma[None, None, None, :] * tau[..., None]))
    return Parts(path_in_fog=field(5.0, 45.0), surface=field(0.0, 2e-3, lights, 3),
                 surface_path=field(5.0, 60.0, lights), sigma=sigma, table=table, slope=slope), scale


def test_the_scan_finds_the_truth_from_any_start():
    """Truth on a grid node of sigma_t and of rho: the scan's best candidate is the truth, whatever the
    stage says (here every value at a schema fallback and the lamps alike). The linear solve samples
    linear radiance where the objective samples display values (bilinear taps either way), which on
    smooth images differs slightly; the polish removes it."""
    rng = np.random.default_rng(3)
    truth_scene = _scene()
    placeholder = np.zeros((H, W, 3))
    pixels = _problem(truth_scene, placeholder).pixels
    parts, scale = _parts(pixels, 2, truth_scene.medium, rng)
    trials = Trials(parts, sigma_scale=scale)
    sigma_t, rho, L_m = float(parts.sigma[20]), float(RHO_GRID[4]), 0.03
    emissions = [np.array([300.0, 200.0, 90.0]), np.array([80.0, 160.0, 240.0])]
    lights = tuple(l.with_emission(1.0, e) for l, e in zip(truth_scene.lights, emissions))
    medium = truth_scene.medium.with_values(sigma_t, rho, L_m)
    display = placeholder.copy()
    display[pixels[:, 1], pixels[:, 0]] = display_encode(trials.radiance(medium, lights))
    assert display.max() < 1.0

    stage = dataclasses.replace(truth_scene, medium=truth_scene.medium.with_values(0.0, 1.0, 0.0))
    problem = _problem(stage, display)
    space = ParameterSpace.build(stage, problem.fit_lights, ambient_scale=problem.ambient_scale())
    best = scan(problem, trials, space)[0]
    ext, alb, amb = medium_names(stage.medium)
    assert best.values[ext] == sigma_t and best.values[alb] == rho
    assert best.values[amb] == pytest.approx(L_m, rel=2e-3)
    for light, emission in zip(stage.lights, emissions):
        mean = best.values[emission_names(light.path)[0]]
        assert mean == pytest.approx(emission.mean(), rel=2e-3)
    # The objective is zero at the truth (float32 display values aside) and small at the scan's best.
    truth = dict(best.values, **{ext: sigma_t, alb: rho, amb: L_m})
    for light, emission in zip(stage.lights, emissions):
        truth.update(zip(emission_names(light.path), (emission.mean(), *np.log(emission[[0, 2]] / emission[1]))))
    for values, most in ((truth, 1e-12), (best.values, 1e-6)):
        r = problem.residuals(trials.radiance(*space.scene_values(values)))
        assert r @ r < most


def test_the_problem_samples_without_gl():
    scene = _scene(1)
    problem = _problem(scene, np.full((H, W, 3), 0.25))
    assert problem.pixels.shape[1] == 2 and problem.objective.size == 3 * 12 + 24
    flat = problem.samples(np.full((len(problem.pixels), 3), 0.5))
    assert np.allclose(flat, display_encode(np.full((1, 3), 0.5)))
    assert problem.linear_samples(np.ones((len(problem.pixels), 2, 3))).shape == (problem.objective.size, 2, 3)
    assert np.allclose(problem.linear_samples(np.ones(len(problem.pixels))), 1.0)
    assert TABLE_SIZE == len(sigma_grid(1.0, 0.01))


def test_the_analytic_jacobian_matches_finite_differences():
    """The chain (emission and fog quantities, radiance from the parts, display slope, sampler,
    objective) against central differences of the residuals. Steps of 1e-3: smaller ones drown in
    the float32 of the display transform. Rows whose sample sits on a kink (two channels equal, as
    at the display's ceiling) differ by construction; the rest agree to 1%."""
    rng = np.random.default_rng(5)
    scene = _scene()
    pixels = _problem(scene, np.zeros((H, W, 3))).pixels
    parts, scale = _parts(pixels, 2, scene.medium, rng)
    trials = Trials(parts, sigma_scale=scale)
    lights = tuple(l.with_emission(1.0, e) for l, e in zip(scene.lights, ([300.0, 200, 90], [80.0, 160, 240])))
    truth = scene.medium.with_values(0.12, 0.7, 0.03)
    display = np.zeros((H, W, 3))
    display[pixels[:, 1], pixels[:, 0]] = display_encode(trials.radiance(truth, lights))
    problem = _problem(scene, display)
    space = ParameterSpace.build(scene, problem.fit_lights, ambient_scale=problem.ambient_scale())
    z = space.initial() + rng.uniform(-0.2, 0.2, len(space.initial()))
    z[1] = min(z[1], 1.9)

    def residuals(z):
        return problem.residuals(trials.radiance(*space.scene_values(space.values(z))))

    medium, fitted = space.scene_values(space.values(z))
    analytic = problem.residual_jacobian(trials.radiance(medium, fitted),
                                         trials.radiance_and_jacobian(medium, fitted, space.fitted_lights)[1]) @ space.quantity_jacobian(z)
    numeric = jacobian(residuals, z, space.bounds())
    scale_k = np.abs(numeric).max(axis=0)
    bad = (np.abs(analytic - numeric) > 0.01 * scale_k).any(axis=1)
    assert bad.mean() < 0.05
    np.testing.assert_allclose(analytic[~bad], numeric[~bad], atol=0.01 * scale_k.max())


# -- what the target's noise leaves ----------------------------------------------------------------

def _noisy_problem(scene, display, noise, objective):
    problem = _problem(scene, display)
    settings = dataclasses.replace(problem.settings, objective=objective)
    return Problem(scene, settings, dataclasses.replace(problem.target, noise=noise))


@pytest.mark.parametrize("objective", ["hsv", "rgb"])
def test_the_reported_uncertainty_is_the_spread_that_noise_draws_give(objective):
    """The sandwich of determinacy.noise_uncertainty against the spread of the Gauss-Newton step from
    the truth over 80 targets with white noise of 1/255 per pixel: the filters overlap, so
    neighbouring samples share noise, and the objective's weighting is not the noise's; the spread's
    own sampling error is about 8%. The rgb objective leaves less uncertainty than the thesis'."""
    rng = np.random.default_rng(11)
    scene = _scene()
    noise = 1.0 / 255
    pixels = _noisy_problem(scene, np.zeros((H, W, 3)), noise, objective).pixels      # the noise filter's taps
    parts, scale = _parts(pixels, 2, scene.medium, rng)
    trials = Trials(parts, sigma_scale=scale)
    lights = tuple(l.with_emission(1.0, e) for l, e in zip(scene.lights, ([300.0, 200, 90], [80.0, 160, 240])))
    truth_medium = scene.medium.with_values(0.12, 0.7, 0.03)
    truth = dataclasses.replace(scene, medium=truth_medium, lights=lights)
    clean = np.full((H, W, 3), 0.2)
    clean[pixels[:, 1], pixels[:, 0]] = display_encode(trials.radiance(truth_medium, lights))
    problem = _noisy_problem(truth, clean, noise, objective)
    assert problem.colour == objective and problem.filter[0] > 0
    space = ParameterSpace.build(truth, problem.fit_lights, ambient_scale=problem.ambient_scale())
    z = space.initial()
    radiance = trials.radiance(*space.scene_values(space.values(z)))
    J = problem.residual_jacobian(radiance, trials.radiance_and_jacobian(truth_medium, lights, space.fitted_lights)[1]) @ \
        space.quantity_jacobian(z)
    predicted = noise_uncertainty(J, problem.residual_noise(radiance))
    steps = []
    for _ in range(80):
        noisy = _noisy_problem(truth, clean + rng.normal(0.0, noise, clean.shape), noise, objective)
        r = noisy.residuals(radiance)
        steps.append(-np.linalg.lstsq(J, r, rcond=None)[0])
    spread = np.std(steps, axis=0)
    ratio = spread / predicted
    assert 0.8 < np.median(ratio) < 1.25 and ((0.6 < ratio) & (ratio < 1.6)).all(), ratio
    if objective == "rgb":
        hsv_problem = _noisy_problem(truth, clean, noise, "hsv")
        J_hsv = hsv_problem.residual_jacobian(radiance, trials.radiance_and_jacobian(truth_medium, lights, space.fitted_lights)[1]) @ \
            space.quantity_jacobian(z)
        assert (predicted < noise_uncertainty(J_hsv, hsv_problem.residual_noise(radiance))).mean() > 0.7


def test_auto_compares_rgb_only_where_the_target_shows_the_scene_s_own_view():
    scene = _scene(1)
    same = _problem(scene, np.full((H, W, 3), 0.25))
    assert same.colour == "rgb" and "own view" in same.colour_reason
    moved = dataclasses.replace(same.settings.patterns[1], target_end=(30.0, 5.0))
    other = Problem(scene, dataclasses.replace(same.settings, patterns=(same.settings.patterns[0], moved)), same.target)
    assert other.colour == "hsv" and "another view" in other.colour_reason
    forced = Problem(scene, dataclasses.replace(same.settings, objective="hsv"), same.target)
    assert (forced.colour, forced.colour_reason) == ("hsv", "usdfog:fit:objective")
    # rgb compares each fog sample's three channels, hsv its saturation.
    assert same.objective.size == other.objective.size
    assert len(same.objective.owners) == 3 * 36 + 3 * 24 and len(forced.objective.owners) == 3 * 36 + 24


def test_a_shared_error_per_pattern_is_estimated_from_what_the_parameters_leave():
    """solve.shared_variance on residuals drawn with covariance C0 + t U U^T: 8 patterns of 30
    samples, one error per pattern and channel shared by its samples (U, as Problem.pattern_noise
    builds it), C0 white, 4 fitted parameters. Over 200 draws its mean is within 15% of t, and
    without the shared part it is 0 in most draws and small in the rest; where the parameters can
    absorb each pattern's shared error whole (J spans U: a glow's mean, which its lamp's emission
    takes) it sees nothing, whatever t."""
    from usdfog.fit.solve import shared_variance
    rng = np.random.default_rng(5)
    patterns, per, t = 8, 30, 0.5
    G = rng.uniform(0.5, 1.5, (patterns * per, 3))
    groups = np.repeat(np.arange(patterns), per)
    U = ((groups[:, None] == np.arange(patterns))[:, :, None] * G[:, None, :]).reshape(len(G), -1)
    C0 = np.eye(len(G))
    J = rng.normal(size=(len(G), 4))
    L = np.linalg.cholesky(C0 + t * U @ U.T)
    with_shared = [shared_variance(C0, U, J, L @ rng.normal(size=len(G))) for _ in range(100)]
    without = np.array([shared_variance(C0, U, J, rng.normal(size=len(G))) for _ in range(100)])
    assert np.mean(with_shared) == pytest.approx(t, rel=0.15), np.mean(with_shared)
    assert (without == 0).mean() > 0.5 and without.max() < 0.1 * t, without.max()
    absorbed = np.column_stack([J, U])
    assert all(shared_variance(C0, U, absorbed, L @ rng.normal(size=len(G))) < 1e-9 for _ in range(20))
