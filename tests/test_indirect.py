"""The indirect light (usdfog/indirect/): multiple scattering in the fog and the light surfaces and fog
pass each other, against independent integrals, its own fixed point, the GL pass, and Mitsuba 3's
multiple scattering; and the fits it serves (`usdfog:scattering` multiple)."""

import dataclasses
import math

import numpy as np
import pytest
from scipy import integrate

from usdfog import pathtrace
from usdfog.emitters import fibonacci_sphere
from usdfog.indirect.grid import Grid
from usdfog.indirect.kernels import Convolution, cell_kernels
from usdfog.indirect.nearfield import first_scattering
from usdfog.indirect.surfels import Surfels
from usdfog.indirect.transport import solve
from usdfog.render import Renderer, RenderOptions
from usdfog.usd.read import read_scene

from conftest import camera_usda, cube_usda, fog_usda, quad_usda, sphere_light_usda
from fitting import run


def _grid(shape=(9, 7, 8), cell=(0.5, 0.5, 0.5), lo=(-2.0, -1.5, -2.0)):
    return Grid(np.eye(4), np.asarray(lo, float), np.asarray(cell, float), shape)


@pytest.mark.parametrize("sigma_t", [0.0, 0.3, 2.0])
def test_the_cell_kernels_integrate_the_point_kernel_over_the_grid(sigma_t):
    """Summed over every cell, W0 seen from the centre cell is the integral of exp(-sigma_t r) / r^2 over
    the grid's box: along each direction (1 - exp(-sigma_t R)) / sigma_t, R the distance to the box's
    boundary (an independent quadrature: 20000 directions)."""
    grid = _grid(shape=(9, 9, 9))
    W0, W1 = cell_kernels(grid, sigma_t)
    centre = np.array(grid.shape) // 2
    window = tuple(slice(n - 1 - c, 2 * n - 1 - c) for n, c in zip(grid.shape, centre))
    summed = W0[window].sum()
    directions = fibonacci_sphere(20000)
    half = grid.cell * np.asarray(grid.shape) / 2
    R = np.min(half / np.maximum(np.abs(directions), 1e-12), axis=1)
    radial = R if sigma_t == 0 else -np.expm1(-sigma_t * R) / sigma_t
    exact = 4 * math.pi * radial.mean()
    # Measured: within 0.03% (the midpoint rule's error far from the centre, the directions' here).
    assert summed == pytest.approx(exact, rel=2e-3)
    # The flux kernel is odd: seen from the centre of a symmetric grid it sums to nothing.
    assert np.abs(W1[window].sum(axis=(0, 1, 2))).max() < 1e-9 * summed


def test_the_convolution_is_the_direct_sum():
    """The FFT convolution against the sum over cells, at every cell, for a random source."""
    grid = _grid()
    conv = Convolution(grid, 0.4)
    rng = np.random.default_rng(1)
    source = rng.random(grid.shape)
    W0, W1 = cell_kernels(grid, 0.4)
    n = np.array(grid.shape)
    direct = np.zeros(grid.shape)
    flux = np.zeros((3,) + grid.shape)
    for a in np.ndindex(grid.shape):
        for b in np.ndindex(grid.shape):
            index = tuple(np.array(a) - np.array(b) + n - 1)
            direct[a] += W0[index] * source[b]
            flux[(slice(None),) + a] += W1[index] * source[b]
    spectrum = conv.spectrum(source[None])
    assert np.allclose(conv.fluence(spectrum)[0], direct, rtol=1e-5)
    assert np.allclose(conv.flux(spectrum)[:, 0], flux, atol=1e-5 * np.abs(flux).max())


def test_the_orders_sum_to_the_transport_equations_solution():
    """phi = K * (rho sigma_t / (4 pi) (phi_0 + phi)) solved directly (dense matrix) against the orders'
    sum at three albedos: the orders are exact in the albedo."""
    grid = _grid(shape=(5, 4, 5), cell=(0.6, 0.6, 0.6))
    sigma_t = 0.7
    conv = Convolution(grid, sigma_t)
    rng = np.random.default_rng(2)
    phi0 = rng.random((1, 1, grid.count))
    orders = solve(conv, phi0, Surfels.none(), None, None, rho_max=1.0, tolerance=1e-9)
    W0, _ = cell_kernels(grid, sigma_t)
    n = np.array(grid.shape)
    cells = list(np.ndindex(grid.shape))
    K = np.array([[W0[tuple(np.array(a) - np.array(b) + n - 1)] for b in cells] for a in cells])
    for rho in (0.3, 0.8, 1.0):
        a1 = rho * sigma_t / (4 * math.pi)
        exact = np.linalg.solve(np.eye(len(cells)) - a1 * K, a1 * K @ phi0.ravel())
        phi, _, _ = orders.fields(rho)
        assert np.allclose(phi.ravel(), exact, rtol=2e-4), rho


@pytest.mark.parametrize("sigma_t", [0.0, 0.2, 1.5])
def test_the_first_scattering_near_a_lamp_is_the_volume_integral(sigma_t):
    """nearfield.first_scattering (the bipolar form) against the volume integral in spherical
    coordinates about the receiver, by scipy's nquad."""
    R = 1.0
    from usdfog.indirect.nearfield import taper
    for r in (0.3, 1.0, 2.5):
        def integrand(s, mu):   # source at distance s from the receiver, direction cosine mu to the lamp
            r1 = math.sqrt(max(r * r + s * s - 2 * r * s * mu, 1e-300))
            return 2 * math.pi * taper(r1, R) * math.exp(-sigma_t * (r1 + s)) / (r1 * r1)
        # To 1e-4, 20 times finer than the check (measured: within 2e-5 of the integral to 1e-5, at
        # 0.7 of its time; nquad's default 1.5e-8 cost three times the time of 1e-5)
        opts = {"limit": 200, "epsrel": 1e-4, "epsabs": 0}
        value, _ = integrate.nquad(integrand, [[0, r + R], [-1, 1]], opts=[{"points": [r], **opts}, opts])
        expected = sigma_t / (4 * math.pi) * value
        assert first_scattering(np.array([r]), R, sigma_t)[0] == pytest.approx(expected, rel=2e-3, abs=1e-12)


# -- the scene: a point light above the view in a fog box ------------------------------------------

CAMERA = dict(translate=(0, 0, 8), focal=50)


def _box_scene(stage_file, tau, half=2.0, lamp=(0, 2.4, 0.5), body=""):
    light = sphere_light_usda("Lamp", lamp, 400, extra="bool inputs:normalize = 1")
    scene = read_scene(stage_file(camera_usda(**CAMERA) + light + body
                                  + fog_usda(tau / 4, 0.9, 0.0, (-half,) * 3, (half,) * 3)))
    return dataclasses.replace(scene, medium=scene.medium.with_scattering("multiple"))


def _glossy_quad(name, corners, kd, ks, roughness):
    """A quad bound to a UsdPreviewSurface of diffuse kd and specular ks (grey) and `roughness`."""
    pts = ", ".join(str(tuple(c)) for c in corners)
    return f"""
    def Mesh "{name}" (prepend apiSchemas = ["MaterialBindingAPI"]) {{
        int[] faceVertexCounts = [4]
        int[] faceVertexIndices = [0, 1, 2, 3]
        point3f[] points = [{pts}]
        rel material:binding = </World/{name}Look>
    }}
    def Material "{name}Look" {{
        token outputs:surface.connect = </World/{name}Look/Surface.outputs:surface>
        def Shader "Surface" {{
            uniform token info:id = "UsdPreviewSurface"
            color3f inputs:diffuseColor = ({kd}, {kd}, {kd})
            int inputs:useSpecularWorkflow = 1
            color3f inputs:specularColor = ({ks}, {ks}, {ks})
            float inputs:roughness = {roughness}
            token outputs:surface
        }}
    }}"""


GLOSSY_FLOOR = [(-6, -1.5, -6), (-6, -1.5, 6), (6, -1.5, 6), (6, -1.5, -6)]


def _glossy_slab(stage_file):
    """A glossy floor (kd 0.05, ks 0.6, roughness 0.5) on the bottom face of a fog slab under a lamp."""
    light = sphere_light_usda("Lamp", (0, 2.4, 0.5), 400, extra="bool inputs:normalize = 1")
    body = (camera_usda(translate=(0, 0.5, 8), focal=35) + light + _glossy_quad("Floor", GLOSSY_FLOOR, 0.05, 0.6, 0.5)
            + fog_usda(0.25, 0.9, 0.0, (-4, -1.5, -4), (4, 2, 4)))
    scene = read_scene(stage_file(body))
    return dataclasses.replace(scene, medium=scene.medium.with_scattering("multiple"))


def test_the_gl_pass_is_what_the_trials_read(stage_file):
    """shaders/indirect.glsl against the CPU's Receivers (what a fit's trials read), a ground and a
    glossy wall (its beams, glossy.py, and its directional albedo towards the eye) in the fog and the
    lamp's core in closed form, to float32 precision."""
    ground = quad_usda("Ground", [(-5, -1.5, -5), (5, -1.5, -5), (5, -1.5, 5), (-5, -1.5, 5)], color=(0.5, 0.4, 0.3))
    wall = _glossy_quad("Wall", [(-4, -1.5, -3), (4, -1.5, -3), (4, 3, -3), (-4, 3, -3)], 0.1, 0.5, 0.6)
    scene = _box_scene(stage_file, 1.0, half=4.0, lamp=(0, 1.7, 1.5), body=ground + wall)
    with Renderer(scene, 40, 28) as renderer:
        ys, xs = np.mgrid[0:28, 0:40]
        pixels = np.stack([xs.ravel(), ys.ravel()], 1)
        gl = renderer.indirect_radiance(pixels).sum(axis=0)
        medium = scene.medium
        indirect = renderer.indirect(medium.extinction)
        assert len(indirect.core) == 1 and len(indirect.surfels) > 0 and len(indirect.glossy) > 0
        receivers = indirect.receivers(pixels)
        per_unit = receivers.radiance(indirect.solve(medium.extinction, medium.albedo).fields(medium.albedo),
                                      medium.extinction, medium.albedo)
    cpu = np.einsum("plc,lc->pc", per_unit, np.array([l.radiant_intensity for l in scene.lights]))
    assert np.abs(gl - cpu).max() <= 1e-5 * np.abs(cpu).max()
    assert cpu.min() >= 0 and cpu.max() > 0


@pytest.mark.parametrize("tau", [0.1, 1.0, 5.0])
def test_a_fog_box_lit_by_a_point_light_is_the_path_tracers_multiple_scattering(stage_file, tau):
    """usdfog's render with multiple scattering against Mitsuba 3 (volpath, max_depth 64): a fog box of
    optical depth tau across, lit by a point light just above it (inside fog, a path tracer's samples
    near a point light have unbounded variance: one render's mean then scatters by several per cent),
    whole-image means. Measured: +0.2%, +0.1%, +1.9% (single scattering alone: -4%, -32%, -76%)."""
    scene = _box_scene(stage_file, tau)
    with Renderer(scene, 48, 32, RenderOptions(tolerance=0.03)) as renderer:
        ours = renderer.render().reshape(16, 2, 24, 2, 3).mean(axis=(1, 3)).mean()
    # Four seeds of 2048 samples: their means agree within 0.5%.
    reference = np.mean([pathtrace.render(scene, 24, 16, spp=2048, max_depth=64, seed=s).mean() for s in range(4)])
    print(f"tau {tau}: usdfog {ours:.5f}, Mitsuba {reference:.5f} ({ours / reference - 1:+.2%})")
    assert ours == pytest.approx(float(reference), rel=0.03)


def _infinite_medium_collided(r, sigma_t, albedo):
    """The collided fluence per unit source power of an isotropic point source in an infinite medium of
    isotropic scattering, exact: G0(k) = atan(k / sigma_t) / k is the uncollided point kernel's Fourier
    transform, G = G0 / (1 - albedo sigma_t G0) the whole fluence's, and G(r) = 1 / (2 pi^2 r) integral
    k sin(k r) G(k) dk (Case, de Hoffmann & Placzek; scipy's oscillatory quad)."""
    def collided(k):
        if k <= 0:          # k G_c(k) -> 0 (G_c is finite at k = 0 for albedo < 1)
            return 0.0
        g0 = math.atan(k / sigma_t) / k
        return k * (g0 / (1 - albedo * sigma_t * g0) - g0)
    return np.array([integrate.quad(collided, 0, np.inf, weight="sin", wvar=x, limlst=200)[0] / (2 * math.pi ** 2 * x)
                     for x in r])


@pytest.mark.parametrize("tau, half", [(0.1, 400.0), (1.0, 40.0), (5.0, 40.0)])
def test_a_point_light_in_unbounded_fog_is_the_exact_multiple_scattering(stage_file, tau, half):
    """A point light inside a fog box reaching 10 and more optical depths beyond the view (unbounded, in
    effect): the multiply scattered light at every pixel against the exact infinite-medium solution,
    rho sigma_t I integral exp(-sigma_t t) G_c(|x(t) - light|) dt; the whole image's mean (single
    scattering, exact in usdfog, added to both) within 3%. Measured: -0.03%, -2.6% and +0.3% (with the
    first scattering alone in closed form near the lamp: -2.3%, -7.2% and -1.8%; benchmarks/multiple.py)."""
    scene = _box_scene(stage_file, tau, half=half, lamp=(0, 1.7, 1.5))
    sigma_t, albedo = scene.medium.extinction, scene.medium.albedo
    W, H = 32, 22
    with Renderer(scene, W, H) as renderer:
        ys, xs = np.mgrid[0:H, 0:W]
        pixels = np.stack([xs.ravel(), ys.ravel()], 1)
        ours = renderer.indirect_radiance(pixels).sum(axis=0)[:, 0]
        single = renderer.render(medium=scene.medium.with_scattering("single"))[..., 0].ravel()
    from usdfog import camera as cam
    light = scene.lights[0]
    radii = np.geomspace(1e-4, 60 / sigma_t, 300)
    # far out the oscillatory quadrature's last digits can dip below zero, where the fluence is nil anyway
    table = np.log(np.maximum(_infinite_medium_collided(radii, sigma_t, albedo), np.finfo(float).tiny))
    origins, directions = cam.primary_rays(scene.camera, W, H, pixels + 0.5)
    exact = np.zeros(len(origins))
    for i, (o, d) in enumerate(zip(origins, directions)):
        b = np.dot(light.position - o, d)
        h = np.linalg.norm(o + b * d - light.position)
        theta = np.linspace(np.arctan(-b / h), np.arctan((30 / sigma_t - b) / h), 4001)   # equiangular
        t = b + h * np.tan(theta)
        G = np.exp(np.interp(np.log(np.hypot(h, t - b)), np.log(radii), table))
        exact[i] = integrate.trapezoid(np.exp(-sigma_t * t) * G * h / np.cos(theta) ** 2, theta)
    exact *= albedo * sigma_t * light.radiant_intensity[0]
    total = (single + ours).mean() / (single + exact).mean() - 1
    print(f"tau {tau}: multiple scattering {ours.mean():.5f} against {exact.mean():.5f}; image mean {total:+.2%}")
    assert abs(total) < 0.03


def _fit_stage(tmp_path, capsys, scattering):
    """The street example at 120x80 with its target rendered with multiple scattering from the truth."""
    from fitting import overs, setup
    truth = overs({"LampLeft": (420, (1, 0.55, 0.3))}, extinction=0.09, albedo=0.75, ambient=0, scattering="multiple")
    stage = setup(tmp_path, "street_lamps", truth, capsys)
    code, _, err = run(capsys, "pattern", "settings", stage, "--scattering", scattering)
    assert code == 0, err
    return stage


def test_a_fit_for_multiple_scattering_recovers_the_values_that_made_the_target(tmp_path, capsys):
    """A target rendered with multiple scattering, fitted with it: the values within 1%, the layer says
    the transport, writes no ambient, and usdfog renders it with multiple scattering again."""
    from fitting import emissions, fit, medium
    from test_fit import _lamp_patterns
    stage = _fit_stage(tmp_path, capsys, "multiple")
    _lamp_patterns(capsys, stage)
    result = fit(capsys, stage)
    assert result["model"]["scattering"]["model"] == "multiple"
    assert result["model"]["scattering"]["solves"] >= 3
    out = tmp_path / "street_lamps.fogfit.usda"
    fitted = read_scene(stage, layers=[out])
    assert fitted.medium.scattering == "multiple" and fitted.medium.ambient == 0.0
    assert medium(stage, [out])[:2] == pytest.approx([0.09, 0.75], rel=0.01)
    assert emissions(stage, [out])["/World/Lights/LampLeft"] == pytest.approx(
        emissions(stage, [tmp_path / "truth.usda"])["/World/Lights/LampLeft"], rel=0.01)
    assert result["status"] == "converged"


def test_auto_traces_no_multiple_scattering_in_fog_too_thin_for_it(tmp_path, capsys):
    """auto in fog of optical depth about 0.01 across: single scattering with no ambient, said so."""
    from fitting import fit, setup
    from test_fit import _lamp_patterns
    truth = """over "World" {
    over "Fog" {
        float usdfog:extinction = 0.0002
        float usdfog:ambient = 0
    }
}
"""
    stage = setup(tmp_path, "street_lamps", truth, capsys)
    code, _, err = run(capsys, "pattern", "settings", stage, "--scattering", "auto")
    assert code == 0, err
    _lamp_patterns(capsys, stage)
    result = fit(capsys, stage)
    scattering = result["model"]["scattering"]
    assert scattering["model"] == "multiple" and "too thin to scatter light twice" in scattering["why"]
    assert "solves" not in scattering
    assert read_scene(stage, layers=[tmp_path / "street_lamps.fogfit.usda"]).medium.ambient == 0.0


def test_the_stencil_is_the_solve_in_the_albedo_and_a_moved_one_reuses_its_nodes(stage_file):
    """indirect/stencil.py: at any albedo up to its ceiling the stencil is the solve's series (the
    orders compressed to the fields their SVD keeps), between its extinction nodes the solve to
    within the interpolation in ln sigma_t, its derivatives are the solve's, and a stencil moved one
    step in sigma_t solves only the node it does not share with the last (the centres lie on a lattice)."""
    from usdfog.indirect.stencil import SIGMA_STEP, Stencil
    ground = quad_usda("Ground", [(-5, -1.5, -5), (5, -1.5, -5), (5, -1.5, 5), (-5, -1.5, 5)], color=(0.5, 0.4, 0.3))
    scene = _box_scene(stage_file, 1.0, half=4.0, lamp=(0, 1.7, 1.5), body=ground)
    with Renderer(scene, 24, 16) as renderer:
        ys, xs = np.mgrid[0:16:3, 0:24:3]
        sigma, rho = math.exp(-6 * SIGMA_STEP), 0.7      # on the lattice: the stencil centred on it
        receivers = renderer.indirect(sigma).receivers(np.stack([xs.ravel(), ys.ravel()], 1))
        stencil = Stencil(receivers, sigma, rho)
        assert stencil.solves == 3 and stencil.bounds[2:] == (0.0, pytest.approx(0.9))
        for r in (0.9, 0.64, 0.2):                     # on a node in sigma_t: the series alone
            exact = receivers.at(sigma, r, 0.9)
            assert np.abs(stencil(sigma, r)[0] - exact).max() <= 1e-5 * np.abs(exact).max(), r
        s, r = sigma * 1.07, rho - 0.06                 # between the nodes, inside the stencil
        assert stencil.inside(s, r) and stencil.inside(s, 0.05) and not stencil.inside(s, 0.88)
        value, d_sigma, d_rho = stencil(s, r)
        exact = receivers.at(s, r, 1.0)
        scale = np.abs(exact).max()
        # Measured: 6.6e-4 of the largest value (the quadratic in ln sigma_t; 7.8e-4 when rho was
        # interpolated too), and on a node 2e-7 (the rows' float32 and the SVD's truncation).
        assert np.abs(value - exact).max() <= 1e-3 * scale
        h = 1e-3
        fd_sigma = (receivers.at(s * (1 + h), r, 1.0) - receivers.at(s * (1 - h), r, 1.0)) / (2 * h * s)
        fd_rho = (receivers.at(s, r + h, 1.0) - receivers.at(s, r - h, 1.0)) / (2 * h)
        assert np.abs(d_sigma - fd_sigma).max() <= 2e-2 * np.abs(fd_sigma).max()
        assert np.abs(d_rho - fd_rho).max() <= 2e-3 * np.abs(fd_rho).max()
        moved = Stencil(receivers, sigma * math.exp(SIGMA_STEP), rho)
        assert moved.solves == 1 and moved.bounds[0] == pytest.approx(stencil.bounds[0] * math.exp(SIGMA_STEP))
        assert Stencil(receivers, sigma, rho).solves == 0


def test_a_solve_run_on_to_a_larger_albedo_is_the_solve_for_it(stage_file):
    """transport.Orders.extend: the orders do not depend on the albedo the sum stops at, so a solve
    for a larger one runs the last on from where it stopped, to the same orders as a fresh solve."""
    ground = quad_usda("Ground", [(-5, -1.5, -5), (5, -1.5, -5), (5, -1.5, 5), (-5, -1.5, 5)], color=(0.5, 0.4, 0.3))
    scene = _box_scene(stage_file, 1.0, half=4.0, lamp=(0, 1.7, 1.5), body=ground)
    with Renderer(scene, 24, 16) as renderer:
        sigma = 0.25
        indirect = renderer.indirect(sigma)
        low = indirect.solve(sigma, 0.5)
        high = indirect.solve(sigma, 0.95)
        assert indirect.solves == 1 and len(high.psi) > len(low.psi) and high.rho_max == 0.95
        assert indirect.solve(sigma, 0.7) is high
        indirect._orders.clear()
        fresh = indirect.solve(sigma, 0.95)
        assert indirect.solves == 2 and len(fresh.psi) == len(high.psi)
        for a, b in ((fresh.psi, high.psi), (fresh.fog, high.fog), (fresh.flux, high.flux), (fresh.ratio, high.ratio)):
            np.testing.assert_array_equal(a, b)


def test_surfaces_exchange_the_form_factor_of_parallel_plates():
    """exchange.py against the closed form: two 4 x 4 plates 2 apart, the lower of radiosity 1; the
    irradiance at the upper's centre is the point-to-square form factor (four corner rectangles)."""
    from usdfog.indirect.exchange import Exchange

    def corner(x, y):       # the form factor from a point to a parallel x by y rectangle at its corner, distance 1
        return (x / math.hypot(1, x) * math.atan(y / math.hypot(1, x))
                + y / math.hypot(1, y) * math.atan(x / math.hypot(1, y))) / (2 * math.pi)

    side, gap, n = 4.0, 2.0, 80
    grid = Grid(np.eye(4), np.array([-3.0, -0.5, -3.0]), np.full(3, 0.5), (12, 6, 12))
    s = (np.arange(n) + 0.5) / n * side - side / 2
    x, z = (a.ravel() for a in np.meshgrid(s, s))
    plate = lambda y: np.stack([x, np.full_like(x, y), z], 1)
    up, down = np.tile([0.0, 1.0, 0.0], (len(x), 1)), np.tile([0.0, -1.0, 0.0], (len(x), 1))
    surfels = Surfels(np.concatenate([plate(0.0), plate(gap)]), np.concatenate([up, down]),
                      np.zeros((2 * len(x), 3)), np.full(2 * len(x), (side / n) ** 2))
    exchange = Exchange.of_surfels(grid, surfels, 0.5)
    B = np.zeros((3, len(surfels)))
    B[:, :len(x)] = 1.0
    E = (exchange.member @ B.T).T.astype(np.float32) @ exchange.at(0.0)
    centre = exchange.of[len(x) + np.argmin(np.hypot(x, z))]
    exact = 4 * corner(side / 2 / gap, side / 2 / gap)
    # Measured: -2.2% (the centre cluster's mean over its cell, not the centre point).
    assert E[0, centre] == pytest.approx(exact, rel=0.03)
    # Through fog, each pair's transmittance: the sum falls, but by no more than the nearest pair's.
    assert exact * math.exp(-0.3 * 2 * math.sqrt(3)) < ((exchange.member @ B.T).T.astype(np.float32)
                                                      @ exchange.at(0.3))[0, centre] < E[0, centre] * math.exp(-0.3 * gap)


def test_the_outside_of_a_wall_the_fog_ends_at_lights_no_fog(stage_file):
    """A lamp behind a wall that closes the fog box's back face (an open quad, lit on its outside at
    0.5 units): no light path reaches the fog but through the wall, so multiple scattering adds
    nothing to the single scattering's render (which holds the shadow maps' bias at the wall: at most
    0.003). The wall's outside reflects into clear air; before surfels facing out of the grid were
    left out, the grid took that light in at its edge cells, through the wall (here up to 0.47;
    god_rays: the hall's indirect light 1.9x Mitsuba's)."""
    wall = quad_usda("Wall", [(-3, -3, -2), (3, -3, -2), (3, 3, -2), (-3, 3, -2)], color=(0.6, 0.6, 0.6))
    light = sphere_light_usda("Lamp", (0, 0, -2.5), 400, extra="bool inputs:normalize = 1")
    scene = read_scene(stage_file(camera_usda(**CAMERA) + light + wall + fog_usda(0.5, 0.9, 0.0, (-2,) * 3, (2,) * 3)))
    scene = dataclasses.replace(scene, medium=scene.medium.with_scattering("multiple"))
    with Renderer(scene, 24, 16) as renderer:
        surfels = renderer.indirect(scene.medium.extinction).surfels
        multiple = renderer.render()
        single = renderer.render(medium=scene.medium.with_scattering("single"))
    assert len(surfels) and np.all(surfels.sample_normal[:, 2] > 0.99)      # the inside only
    assert np.array_equal(multiple, single) and single.max() < 0.01


def test_a_wall_lights_the_ground_as_the_path_tracers_inter_reflection(stage_file):
    """A lamp between a wall and the ground (kd 0.6, no specular) in fog too thin to scatter: the
    ground's light from the wall (exchange.py) against Mitsuba 3's inter-reflection (max_depth 64).
    Measured: -0.3% (without the exchange: -12.4%)."""
    ground = quad_usda("Ground", [(-6, -1.5, -6), (-6, -1.5, 6), (6, -1.5, 6), (6, -1.5, -6)], color=(0.6, 0.6, 0.6))
    wall = quad_usda("Wall", [(-6, -1.5, -1), (6, -1.5, -1), (6, 4, -1), (-6, 4, -1)], color=(0.6, 0.6, 0.6))
    light = sphere_light_usda("Lamp", (0, 1.0, 0.0), 400, extra="bool inputs:normalize = 1")
    scene = read_scene(stage_file(camera_usda(translate=(0, 1.0, 8), focal=35) + light + ground + wall
                                  + fog_usda(1e-5, 0.9, 0.0, (-7, -2, -7), (7, 5, 7))))
    multiple = dataclasses.replace(scene, medium=scene.medium.with_scattering("multiple"))
    with Renderer(multiple, 48, 32) as renderer:
        ours = renderer.render().reshape(16, 2, 24, 2, 3).mean(axis=(1, 3))
    with Renderer(scene, 48, 32) as renderer:
        direct = renderer.render().reshape(16, 2, 24, 2, 3).mean(axis=(1, 3))
    reference = np.mean([pathtrace.render(scene, 24, 16, spp=256, max_depth=64, seed=s) for s in range(2)], axis=0)
    print(f"usdfog {ours.mean() / reference.mean() - 1:+.2%} of Mitsuba's mean, without the exchange "
          f"{direct.mean() / reference.mean() - 1:+.2%}")
    assert ours.mean() == pytest.approx(float(reference.mean()), rel=0.03)
    assert direct.mean() < 0.95 * reference.mean()


def test_the_ggx_lobes_directional_albedo_is_its_integral_over_the_hemisphere():
    """glossy.view_albedo (the 16 x 16 nodes the GL pass also uses) and lobe_albedo against the lobe
    (shaders/raycast.glsl ggx_lobe) integrated over 200k Fibonacci directions. Measured: within 2.1%
    (the midpoints converge slowly where the reflected direction leaves the hemisphere: at mu 0.1,
    -3.4%)."""
    from usdfog.indirect.glossy import ggx, lobe_albedo, view_albedo

    d = fibonacci_sphere(200_000)
    for alpha in (0.25, 0.5, 1.0):
        mus = np.array([1.0, 0.7, 0.25])
        exact = []
        for mu in mus:
            wi = np.array([math.sqrt(1 - mu * mu), 0.0, mu])
            h = d + wi
            h /= np.linalg.norm(h, axis=1, keepdims=True)
            lobe = np.where(d[:, 2] > 0, ggx(h[:, 2], mu, np.maximum(d[:, 2], 1e-9), alpha ** 2) / (4 * mu), 0.0)
            exact.append(4 * math.pi * lobe.mean())
        assert view_albedo(mus, alpha) == pytest.approx(exact, rel=0.025)
        # The hemispherical albedo is the cosine-weighted mean of the directional one.
        mu = np.linspace(0.0, 1.0, 2001)[1:]
        assert lobe_albedo(alpha) == pytest.approx(2 * np.mean(mu * view_albedo(mu, alpha)), rel=0.015)


def test_the_glossy_beams_are_the_lobes_integral_over_the_floor(stage_file):
    """The fluence of a glossy floor's beams (glossy.py) at cell centres 1 to 3.3 m above it, along
    the grid's middle line, against the lobe's integral over the floor: ks E(x) D G1 G1 / (4 cos_i)
    exp(-sigma_t r) / r^2, E the lamp's irradiance through the fog, by the midpoint rule on 600 x
    600 points. Measured: their mean +10.0%, cell by cell -15% to +26% (one cluster of surfels per
    cell samples a lobe whose footprint is a few cells wide); a lobe off by its 1 / (4 cos_i) or a
    pi would be off by a factor."""
    from usdfog.indirect.glossy import ggx

    scene = _glossy_slab(stage_file)
    sigma_t = scene.medium.extinction
    with Renderer(scene, 24, 16) as renderer:
        indirect = renderer.indirect(sigma_t)
        beams = indirect.beams(sigma_t)[0, 0]
        irradiance = renderer.direct_light(np.array([[0.3, -1.5, 0.2]]), np.array([[0.0, 1.0, 0.0]]))[0, 0, 0]
    grid, lamp = indirect.grid, np.asarray(scene.lights[0].position, float)
    to_lamp = lamp - np.array([0.3, -1.5, 0.2])
    scale = irradiance / (to_lamp[1] / np.linalg.norm(to_lamp) ** 3)       # the lamp's intensity per unit
    hi = grid.lo + grid.cell * np.asarray(grid.shape)
    n = 600
    x = grid.lo[0] + (np.arange(n) + 0.5) / n * (hi[0] - grid.lo[0])
    z = grid.lo[2] + (np.arange(n) + 0.5) / n * (hi[2] - grid.lo[2])
    X, Z = np.meshgrid(x, z, indexing="ij")
    floor = np.stack([X.ravel(), np.full(X.size, -1.5), Z.ravel()], 1)
    area = (x[1] - x[0]) * (z[1] - z[0])
    d1 = np.linalg.norm(lamp - floor, axis=1)
    wi = (lamp - floor) / d1[:, None]
    E = scale * wi[:, 1] / d1 ** 2 * np.exp(-sigma_t * d1)
    centres = grid.centres()
    index = np.stack(np.unravel_index(np.arange(grid.count), grid.shape), 1)
    ratios = []
    for j in (3, 5, 7, 9):
        for i in range(1, grid.shape[0] - 1, 2):
            c = np.flatnonzero((index[:, 0] == i) & (index[:, 1] == j) & (index[:, 2] == grid.shape[2] // 2))[0]
            r = np.linalg.norm(centres[c] - floor, axis=1)
            wo = (centres[c] - floor) / r[:, None]
            h = wo + wi
            h /= np.linalg.norm(h, axis=1, keepdims=True)
            lobe = ggx(h[:, 1], wi[:, 1], np.maximum(wo[:, 1], 1e-9), 0.25 ** 2) / (4 * wi[:, 1])
            ratios.append(beams[c] / (float(np.sum(0.6 * E * lobe * np.exp(-sigma_t * r) / r ** 2)) * area))
    print(f"beams / integral: mean {np.mean(ratios):.3f}, from {min(ratios):.3f} to {max(ratios):.3f}")
    assert np.mean(ratios) == pytest.approx(1.0, abs=0.15)
    assert 0.75 < min(ratios) and max(ratios) < 1.5


def test_a_glossy_floor_under_a_fog_slab_is_the_path_tracers(stage_file):
    """A glossy floor (kd 0.05, ks 0.6, roughness 0.5) under a lamp in a fog slab against Mitsuba 3
    (max_depth 64): its lobe sends each light's reflection up along the mirror direction (glossy.py)
    and reflects the fog's light towards the eye with kd + ks A(mu_o). Measured: +0.9% of Mitsuba's
    image mean (kd only, before: -13.5%; the lobe's energy re-emitted diffusely: +10.7% against a
    reference that lost the fog in the floor's bounces, pathtrace.py's margin)."""
    scene = _glossy_slab(stage_file)
    with Renderer(scene, 48, 32) as renderer:
        ours = renderer.render().reshape(16, 2, 24, 2, 3).mean(axis=(1, 3))
    reference = np.mean([pathtrace.render(scene, 24, 16, spp=512, max_depth=64, seed=s) for s in range(2)], axis=0)
    print(f"usdfog {ours.mean() / reference.mean() - 1:+.2%} of Mitsuba's mean")
    assert ours.mean() == pytest.approx(float(reference.mean()), rel=0.03)


BLOCK = cube_usda("Block", (0, 0.2, -0.4), (2.4, 2.4, 2.4), color=(0.3, 0.3, 0.3))


def test_the_inside_of_a_closed_mesh_is_no_fog(stage_file):
    """solids.fog_share: the cells' solid volume (their subsample points inside the closed block) is
    the block's volume, to the subsamples' resolution; an open quad bounds no inside."""
    from usdfog.indirect import solids
    floor = quad_usda("Floor", [(-2, -1.9, -2), (2, -1.9, -2), (2, -1.9, 2), (-2, -1.9, 2)])
    light = sphere_light_usda("Lamp", (0, 2.4, 0.5), 400)
    scene = read_scene(stage_file(camera_usda(**CAMERA) + light + BLOCK + floor + fog_usda(0.5, 0.9, 0.0, (-2,) * 3, (2,) * 3)))
    block, quad = (next(m for m in scene.meshes if m.path.endswith(name)) for name in ("Block", "Floor"))
    assert solids.closed(block.positions) and not solids.closed(quad.positions)
    grid = Grid.for_scene(scene, 2000)
    share = solids.fog_share(grid, scene.meshes, per_axis=4)
    solid = float(np.sum(1.0 - share)) * grid.volume
    print(f"solid volume {solid:.3f} of the block's {2.4 ** 3:.3f} ({grid.describe()})")
    assert solid == pytest.approx(2.4 ** 3, rel=0.05)
    assert solids.fog_share(grid, [quad]) is None


def test_a_block_in_the_fog_scatters_no_light_inside_it(stage_file):
    """A closed block (kd 0.3, 2.4 units wide) under a lamp in a fog box of optical depth 5 across,
    against Mitsuba 3 (max_depth 64): cells inside the block scatter nothing (solids.py). Measured:
    +11.2% of Mitsuba's image mean (+27.2% with the block's inside scattering as fog); what is left is
    the transport through the block, which geometry does not occlude (transport.py); at optical depth
    1, +4.9% (+5.9%)."""
    scene = _box_scene(stage_file, 5.0, body=BLOCK)
    with Renderer(scene, 48, 32, RenderOptions(tolerance=0.03)) as renderer:
        ours = renderer.render().reshape(16, 2, 24, 2, 3).mean(axis=(1, 3))
    reference = np.mean([pathtrace.render(scene, 24, 16, spp=512, max_depth=64, seed=s) for s in range(2)], axis=0)
    print(f"usdfog {ours.mean() / reference.mean() - 1:+.2%} of Mitsuba's mean")
    assert ours.mean() == pytest.approx(float(reference.mean()), rel=0.15)


def test_a_surfels_direct_light_is_the_mean_over_the_surface_it_stands_for(stage_file):
    """Surfels.irradiance against the closed form: a lamp 0.25 above the centre of a 6 x 6 floor,
    whose irradiance falls 16-fold within a surfel's width of the point below it. The surfels'
    direct light times their areas sums to I times the solid angle the floor subtends,
    4 asin(a^2 / (a^2 + 4 h^2)), per unit intensity. Measured: +0.11% with the mean of each surfel's
    FINE samples; -11.5% with one sample a surfel at the same (Halton) points, and +55.6% with
    main's one random point a surfel before stop 36 (one landed next to the lamp)."""
    from usdfog.indirect import surfels as surfels_module
    floor = quad_usda("Floor", [(-3, 0, -3), (-3, 0, 3), (3, 0, 3), (3, 0, -3)], color=(0.6, 0.6, 0.6))
    light = sphere_light_usda("Lamp", (0, 0.25, 0), 400, extra="bool inputs:normalize = 1")
    scene = read_scene(stage_file(camera_usda(translate=(0, 3, 8), focal=30) + light + floor
                                  + fog_usda(1e-5, 0.9, 0.0, (-4, -1, -4), (4, 4, 4))))
    exact = 4 * math.asin(36 / (36 + 4 * 0.25 ** 2))
    with Renderer(scene, 24, 16) as renderer:
        grid = Grid.for_scene(scene, 2000)
        surfels = Surfels.of(scene, grid)
        up = surfels.normal[:, 1] > 0
        E = surfels.irradiance(renderer.direct_light(surfels.samples, surfels.sample_normal))
        ours = float(np.sum(E[up, 0, 1] * surfels.area[up]))
        one = Surfels.of(scene, grid, samples=1)
        single_point = float(np.sum((renderer.direct_light(one.position, one.normal)[:, 0, 1] * one.area)[one.normal[:, 1] > 0]))
    print(f"{surfels_module.FINE} samples a surfel: {ours / exact - 1:+.2%}, one: {single_point / exact - 1:+.2%} "
          f"({int(up.sum())} surfels)")
    assert ours == pytest.approx(exact, rel=0.01)


def _window_scene(stage_file, tau):
    """A lamp 0.7 behind a wall (kd 0.6, 0.3 thick) that closes a fog box's back face, its light
    entering through a 1.2 x 1.2 opening whose reveals it lights at close range: god_rays' window."""
    grey = (0.6, 0.6, 0.6)
    wall = (cube_usda("Left", (-1.55, 0, -0.15), (1.9, 5, 0.3), grey) + cube_usda("Right", (1.55, 0, -0.15), (1.9, 5, 0.3), grey)
            + cube_usda("Below", (0, -1.55, -0.15), (1.2, 1.9, 0.3), grey) + cube_usda("Above", (0, 1.55, -0.15), (1.2, 1.9, 0.3), grey))
    light = sphere_light_usda("Lamp", (0, 0, -0.7), 400, extra="bool inputs:normalize = 1")
    scene = read_scene(stage_file(camera_usda(translate=(0, 0, 9), focal=30) + light + wall
                                  + fog_usda(tau / 5, 0.9, 0.0, (-2.5, -2.5, 0), (2.5, 2.5, 5))))
    return dataclasses.replace(scene, medium=scene.medium.with_scattering("multiple"))


def test_the_light_a_windows_reveals_reflect_into_the_fog_is_the_path_tracers(stage_file):
    """The window (optical depth 2 across the box): the reveals lie outside the fog box, so their
    reflection enters the grid through its face, with the share of it that crosses the face
    unblocked (surfels._into_grid). The indirect light (usdfog's multiple less its single
    scattering) against Mitsuba 3's (max_depth 64 less 2). Measured (stop 36, 2 x 1024 spp): 0.907
    of Mitsuba's, 0.821 with main's code (the reveals left out); at optical depth 5 0.968 (0.890), at
    0.5 0.783 (0.659); what is left was not traced."""
    scene = _window_scene(stage_file, 2.0)
    with Renderer(scene, 48, 32, RenderOptions(tolerance=0.03)) as renderer:
        ours = renderer.render().reshape(16, 2, 24, 2, 3).mean(axis=(1, 3))
        single = renderer.render(medium=scene.medium.with_scattering("single")).reshape(16, 2, 24, 2, 3).mean(axis=(1, 3))
    full, direct = (np.mean([pathtrace.render(scene, 24, 16, spp=512, max_depth=d, seed=s) for s in range(2)], axis=0)
                    for d in (64, 2))
    ratio = float((ours - single).mean() / (full - direct).mean())
    print(f"indirect light {ratio:.3f} of Mitsuba's; whole image {ours.mean() / full.mean() - 1:+.2%}")
    assert 0.86 < ratio < 1.10       # main's 0.821 is below
