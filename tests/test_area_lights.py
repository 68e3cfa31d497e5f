"""Rect, disk and cylinder lights and the uniform dome against independent integrals.

Every reference is the integral UsdLux defines (a Lambertian emitter of luminance L; a dome of
radiance L from every direction), computed here by closed forms (Lambert's polygon formula, the
disk's on-axis form factor) or by quadratures far finer than the renderer's cells, never from the
renderer. The renderer's own approximation (usdfog/emitters.py: cells of the surface, directions of
the dome) has the errors measured here, printed, and bounded with some margin.
"""

import math

import numpy as np
import pytest

from usdfog.analytic import polygon_cosine
from usdfog.render import DEFAULT_TOLERANCE
from usdfog.usd.read import read_scene

import conftest
from conftest import camera_usda, fog_usda, pixel_rays, quad_usda

W, H = 48, 32
KD = np.array([0.5, 0.4, 0.3])
GROUND = quad_usda("Ground", [(-5, 0, -5), (5, 0, -5), (5, 0, 5), (-5, 0, 5)], color=(0.5, 0.4, 0.3))
CAMERA = camera_usda(translate=(0, 3, 4), rotate=(-40, 0, 0))
DOWN = "(-90, 0, 0)"       # rotateXYZ that turns a light's -Z to world -Y
QUADRATURE = "steps"


@pytest.fixture(autouse=True, params=["steps", "tolerance"])
def quadrature(request):
    """Both quadratures: the fits' fixed steps and the render command's default tolerance."""
    global QUADRATURE
    QUADRATURE = request.param
    return request.param


def render(path, **options):
    if QUADRATURE == "tolerance":
        options.setdefault("tolerance", DEFAULT_TOLERANCE)
    return conftest.render(path, W, H, **options)


def light_usda(kind, translate, rotate=DOWN, intensity=5.0, **inputs):
    lines = "\n".join(f"        {'float' if k != 'normalize' else 'bool'} inputs:{k} = {v}" for k, v in inputs.items())
    return f"""
    def {kind} "Light" {{
        float inputs:intensity = {intensity}
{lines}
        double3 xformOp:translate = {tuple(translate)}
        float3 xformOp:rotateXYZ = {rotate}
        uniform token[] xformOpOrder = ["xformOp:translate", "xformOp:rotateXYZ"]
    }}"""


def dome_usda(intensity):
    return f"""
    def DomeLight "Sky" {{
        float inputs:intensity = {intensity}
    }}"""


def ground_points(scene):
    """The ground's hit points per pixel, and which pixels see it (away from its edges)."""
    o, w = pixel_rays(scene, W, H)
    t = -o[:, 1] / w[:, 1]
    x = o + t[:, None] * w
    return x, (t > 0) & (np.abs(x[:, 0]) < 4.8) & (np.abs(x[:, 2]) < 4.8)


def surface_irradiance(points, normal, cells, cell_normals, areas, L):
    """E = L sum over fine cells of cos_l cos / d^2 dA, the emitting side only."""
    E = np.zeros(len(points))
    for start in range(0, len(cells), 4096):
        y, n, a = cells[start:start + 4096], cell_normals[start:start + 4096], areas[start:start + 4096]
        d = points[:, None, :] - y[None, :, :]                         # from the emitter to the point
        r2 = (d ** 2).sum(axis=2)
        cos_l = np.maximum((d * n[None]).sum(axis=2), 0.0) / np.sqrt(r2)
        cos_p = np.maximum(-(d @ normal), 0.0) / np.sqrt(r2)
        E += (cos_l * cos_p / r2 * a[None]).sum(axis=1)
    return L * E


def check(rendered, expected, mask, bound, what, median=1.0, least=300):
    rel = np.abs(rendered[mask] / expected[mask] - 1)
    print(f"{what} ({QUADRATURE}): worst relative error {rel.max():.4f}, median {np.median(rel):.4f} "
          f"over {mask.sum()} pixels")
    assert mask.sum() > least
    assert rel.max() < bound and np.median(rel) < median


def test_rect_light_on_a_plane_is_lamberts_polygon(stage_file):
    """A 2 x 1 RectLight 1.2 above the ground, facing it: E = L x (Lambert's polygon formula)."""
    scene, image = render(stage_file(CAMERA + GROUND + light_usda("RectLight", (0.5, 1.2, -0.5), width=2, height=1)))
    light = scene.lights[0]
    assert light.kind == "rect" and light.area == pytest.approx(2.0) and light.geometry_factor == pytest.approx(2.0)
    x, on_ground = ground_points(scene)
    corners = np.array([(-0.5, 1.2, -1.0), (1.5, 1.2, -1.0), (1.5, 1.2, 0.0), (-0.5, 1.2, 0.0)])
    E = 5.0 * polygon_cosine(x, np.array([0.0, 1.0, 0.0]), corners)
    expected = E[:, None] * KD / math.pi
    # Cells of 1/3 at 1.2 above the ground: measured 1.1% at worst, under the light.
    check(image.reshape(-1, 3), expected, on_ground, 0.02, "rect light")


def test_rect_and_disk_lights_emit_from_one_side(stage_file):
    for kind, size in (("RectLight", dict(width=2, height=1)), ("DiskLight", dict(radius=0.5))):
        scene, image = render(stage_file(CAMERA + GROUND + light_usda(kind, (0.5, 1.2, -0.5), rotate="(90, 0, 0)", **size)))
        assert image.max() == 0.0, kind      # facing up, away from the ground and the camera


# The references below depend on the stage alone, not on the quadrature: each is integrated once per
# module (a fixture), and both quadratures' renders are checked against it.

@pytest.fixture(scope="module")
def disk_integral(tmp_path_factory):
    """test_disk_light_on_a_plane_is_the_area_integral's stage, its quadrature's on-axis value and
    its reference per pixel: (stage, on_axis, expected)."""
    r, h = DISK
    path = conftest.write_stage(tmp_path_factory.mktemp("disk"),
                                CAMERA + GROUND + light_usda("DiskLight", (0.0, h, 0.0), radius=r))
    rho, phi = np.meshgrid((np.arange(100) + 0.5) / 100 * r, (np.arange(200) + 0.5) / 200 * 2 * math.pi)
    cells = np.stack([rho.ravel() * np.cos(phi.ravel()), np.full(rho.size, h), rho.ravel() * np.sin(phi.ravel())], axis=1)
    areas = (r / 100) * (2 * math.pi / 200) * rho.ravel()
    down = np.broadcast_to([0.0, -1.0, 0.0], cells.shape)
    up = np.array([0.0, 1.0, 0.0])
    on_axis = surface_irradiance(np.zeros((1, 3)), up, cells, down, areas, 1.0)[0]
    x, on_ground = ground_points(read_scene(path))
    expected = np.ones((len(x), 3))       # the integral where it is checked only (20000 cells a pixel)
    expected[on_ground] = surface_irradiance(x[on_ground], up, cells, down, areas, 5.0)[:, None] * KD / math.pi
    return path, on_axis, expected


DISK = (0.8, 1.0)       # the disk light's radius and height above the ground


def test_disk_light_on_a_plane_is_the_area_integral(disk_integral):
    """A DiskLight of radius 0.8 at 1.0 above the ground: a 100 x 200 polar quadrature of the area
    integral, itself checked against the on-axis closed form pi r^2 / (h^2 + r^2)."""
    r, h = DISK
    path, on_axis, expected = disk_integral
    scene, image = render(path)
    assert scene.lights[0].area == pytest.approx(math.pi * r * r)
    assert on_axis == pytest.approx(math.pi * r * r / (h * h + r * r), rel=1e-4)
    check(image.reshape(-1, 3), expected, ground_points(scene)[1], 0.03, "disk light")


@pytest.fixture(scope="module")
def cylinder_integral(tmp_path_factory):
    """test_cylinder_light_on_a_plane_is_the_area_integral's stage and its reference per pixel."""
    r, length, y0 = CYLINDER
    path = conftest.write_stage(tmp_path_factory.mktemp("cylinder"), CAMERA + GROUND + light_usda(
        "CylinderLight", (0.0, y0, 0.0), rotate="(0, 0, 0)", radius=r, length=length))
    s, a = np.meshgrid((np.arange(100) + 0.5) / 100 - 0.5, (np.arange(120) + 0.5) / 120 * 2 * math.pi)
    normals = np.stack([np.zeros(a.size), np.cos(a.ravel()), np.sin(a.ravel())], axis=1)
    cells = np.stack([s.ravel() * length, np.full(a.size, y0), np.zeros(a.size)], axis=1) + r * normals
    areas = np.full(a.size, length / 100 * r * 2 * math.pi / 120)
    x, on_ground = ground_points(read_scene(path))
    expected = np.ones((len(x), 3))       # the integral where it is checked only (12000 cells a pixel)
    expected[on_ground] = surface_irradiance(x[on_ground], np.array([0.0, 1.0, 0.0]), cells, normals, areas,
                                             5.0)[:, None] * KD / math.pi
    return path, expected


CYLINDER = (0.15, 2.0, 0.8)     # the cylinder light's radius, length and height above the ground


def test_cylinder_light_on_a_plane_is_the_area_integral(cylinder_integral):
    """A CylinderLight (length 2 along X, radius 0.15) 0.8 above the ground, its side emitting
    outwards: a 100 x 120 midpoint rule over the side."""
    r, length, _ = CYLINDER
    path, expected = cylinder_integral
    scene, image = render(path)
    assert scene.lights[0].area == pytest.approx(2 * math.pi * r * length)
    check(image.reshape(-1, 3), expected, ground_points(scene)[1], 0.04, "cylinder light")


def test_normalize_divides_by_the_world_area(stage_file):
    scaled = light_usda("RectLight", (0, 1, 0), width=2, height=1, normalize=1).replace(
        '["xformOp:translate", "xformOp:rotateXYZ"]', '["xformOp:translate", "xformOp:rotateXYZ", "xformOp:scale"]\n'
        '        float3 xformOp:scale = (3, 1, 1)')
    light = read_scene(stage_file(CAMERA + GROUND + scaled)).lights[0]
    assert light.area == pytest.approx(6.0) and light.geometry_factor == 1.0      # L A = intensity
    plain = read_scene(stage_file(CAMERA + GROUND + scaled.replace("bool inputs:normalize = 1", ""))).lights[0]
    assert plain.geometry_factor == pytest.approx(6.0)
    # A light of no area is left out, and the image's warning names it (changes_image).
    flat = read_scene(stage_file(CAMERA + GROUND + light_usda("RectLight", (0, 1, 0), width=0, height=1)
                                 + light_usda("DiskLight", (0, 1, 0), radius=0.5).replace('"Light"', '"Disk"')))
    assert [l.path for l in flat.lights] == ["/World/Disk"]
    assert [(s.path, s.reason, s.changes_image) for s in flat.skipped] == [
        ("/World/Light", "the light has no area (its size or its transform is zero)", True)]


NEAR = 1.0     # three of the light's cells (2/6 x 1/3)


@pytest.fixture(scope="module")
def rect_fog_integral(tmp_path_factory):
    """test_rect_light_inscatter_in_fog_is_the_volume_integral's stage and its reference at every 5th
    pixel whose ray passes no nearer the light than NEAR: (stage, [(pixel, expected)])."""
    sigma_t, albedo = 0.2, 0.8
    body = (camera_usda() + fog_usda(sigma_t, albedo, 0.0, (-6, -6, -6), (6, 6, 6))
            + light_usda("RectLight", (0.0, 1.5, -5.0), width=2, height=1))
    path = conftest.write_stage(tmp_path_factory.mktemp("rect"), body)
    o, w = pixel_rays(read_scene(path), W, H)
    u, v = np.meshgrid((np.arange(32) + 0.5) / 32 * 2 - 1, (np.arange(16) + 0.5) / 16 - 0.5)
    cells = np.stack([u.ravel(), np.full(u.size, 1.5), -5.0 - v.ravel()], axis=1)
    dA = 2.0 / u.size
    references = []
    # The nodes once (an eigenproblem of 240: made per ray it was 94% of this test, 3.5 min under load).
    nodes, weights = np.polynomial.legendre.leggauss(240)
    for i in range(0, len(o), 5):
        t_exit = conftest.box_exit(o[i:i + 1], w[i:i + 1], (-6, -6, -6), (6, 6, 6))[0]
        t = (nodes + 1) / 2 * t_exit
        x = o[i] + t[:, None] * w[i]
        nearest = np.stack([np.clip(x[:, 0], -1, 1), np.full(len(x), 1.5), np.clip(x[:, 2], -5.5, -4.5)], axis=1)
        if np.linalg.norm(x - nearest, axis=1).min() < NEAR:
            continue        # rays close to the light: within a few cells, the cells show
        d = x[:, None, :] - cells[None]
        r2 = (d ** 2).sum(axis=2)
        cos_l = np.maximum(-d[..., 1], 0.0) / np.sqrt(r2)
        per_t = (5.0 * cos_l * np.exp(-sigma_t * np.sqrt(r2)) / r2).sum(axis=1) * dA
        references.append((i, albedo * sigma_t / (4 * math.pi) * (weights * np.exp(-sigma_t * t) * per_t).sum()
                           * t_exit / 2))
    return path, references


def test_rect_light_inscatter_in_fog_is_the_volume_integral(rect_fog_integral):
    """Camera in fog, a RectLight above the view facing down, no geometry: the single-scattered light
    along each ray, rho sigma_t / (4 pi) int e^(-sigma_t t) int L cos_l e^(-sigma_t d) / d^2 dA dt, by
    a 32 x 16 midpoint rule over the light and 240 Gauss-Legendre nodes along the ray."""
    path, references = rect_fog_integral
    _, image = render(path)
    rendered = image.reshape(-1, 3)[:, 0]
    checked, worst = 0, 0.0
    for i, expected in references:
        if expected < 1e-4:
            assert rendered[i] < 1e-4
            continue
        worst = max(worst, abs(rendered[i] / expected - 1))
        checked += 1
    print(f"rect light in fog ({QUADRATURE}): worst relative error {worst:.4f} over {checked} pixels")
    assert checked > 100
    assert worst < 0.02


def test_dome_light_on_open_ground_gives_kd_L(stage_file):
    """A uniform dome of L over a plane with nothing above it: E = pi L, so the ground shows kd L;
    where the view misses the ground, the dome itself, L."""
    scene, image = render(stage_file(CAMERA + GROUND + dome_usda(2.0)))
    assert scene.lights[0].kind == "dome" and scene.lights[0].geometry_factor == pytest.approx(4 * math.pi)
    x, on_ground = ground_points(scene)
    check(image.reshape(-1, 3), np.broadcast_to(2.0 * KD, (W * H, 3)), on_ground, 0.02, "dome on open ground")
    sky = ~((np.abs(x[:, 0]) < 5.2) & (np.abs(x[:, 2]) < 5.2)) | (np.abs(x[:, 1]) > 1)   # rays that miss the ground
    assert sky.sum() > 100 and np.allclose(image.reshape(-1, 3)[sky], 2.0, rtol=1e-5)     # the dome, seen


def test_dome_light_is_shadowed_by_a_wall(stage_file):
    """A wall 3 high across the back of the ground: E = L (pi - the wall's polygon integral)."""
    wall = quad_usda("Wall", [(-5, 0, -2), (5, 0, -2), (5, 3, -2), (-5, 3, -2)])
    scene, image = render(stage_file(CAMERA + GROUND + wall + dome_usda(2.0)))
    x, on_ground = ground_points(scene)
    in_front = on_ground & (x[:, 2] > -1.9)
    corners = np.array([(-5, 0, -2), (5, 0, -2), (5, 3, -2), (-5, 3, -2)], dtype=float)
    E = 2.0 * (math.pi - polygon_cosine(x, np.array([0.0, 1.0, 0.0]), corners))
    # The edge of the wall's shadow falls between the dome's 64 directions: measured 7.7% at worst
    # (either sign, from point to point), 1.3% median (benchmarks/area_lights.py charts more).
    check(image.reshape(-1, 3), E[:, None] * KD / math.pi, in_front, 0.09, "dome behind a wall", median=0.02)


def test_dome_light_inscatter_in_fog_is_the_sphere_integral(stage_file):
    """Camera in a fog box under a dome, no geometry: rho sigma_t L / (4 pi) int e^(-sigma_t t)
    int e^(-sigma_t s(x, w)) dw dt, s the distance to the box's side, by a 32 x 64 Gauss-Legendre by
    uniform product rule on the sphere and 48 nodes along the ray; plus the dome behind the fog,
    L e^(-sigma_t D)."""
    sigma_t, albedo, L = 0.3, 0.8, 2.0
    lo, hi = np.array([-4.0, -4.0, -4.0]), np.array([4.0, 4.0, 4.0])
    scene, image = render(stage_file(camera_usda() + fog_usda(sigma_t, albedo, 0.0, lo, hi) + dome_usda(L)))
    o, w = pixel_rays(scene, W, H)
    mu, mu_w = np.polynomial.legendre.leggauss(32)
    phi = (np.arange(64) + 0.5) / 64 * 2 * math.pi
    mu_g, phi_g = np.meshgrid(mu, phi)
    s_ = np.sqrt(1 - mu_g ** 2)
    dirs = np.stack([s_ * np.cos(phi_g), s_ * np.sin(phi_g), mu_g], axis=-1).reshape(-1, 3)
    dw = (np.broadcast_to(mu_w, mu_g.shape) * 2 * math.pi / 64).ravel()
    t_nodes, t_weights = np.polynomial.legendre.leggauss(48)
    rendered = image.reshape(-1, 3)[:, 0]
    worst = 0.0
    for i in range(0, len(o), 37):
        t_exit = conftest.box_exit(o[i:i + 1], w[i:i + 1], lo, hi)[0]
        t = (t_nodes + 1) / 2 * t_exit
        x = o[i] + t[:, None] * w[i]
        s = np.min(np.where(dirs[None] > 0, (hi - x[:, None]) / np.where(dirs == 0, 1, dirs)[None],
                            np.where(dirs[None] < 0, (lo - x[:, None]) / np.where(dirs == 0, 1, dirs)[None], np.inf)), axis=2)
        per_t = (np.exp(-sigma_t * s) * dw).sum(axis=1)
        expected = albedo * sigma_t * L / (4 * math.pi) * (t_weights * np.exp(-sigma_t * t) * per_t).sum() * t_exit / 2
        expected += L * math.exp(-sigma_t * t_exit)       # the dome itself, seen through the fog
        worst = max(worst, abs(rendered[i] / expected - 1))
    print(f"dome in fog ({QUADRATURE}): worst relative error {worst:.4f}")
    assert worst < 0.02


def test_a_shaped_rect_light_lights_its_cone(stage_file):
    """ShapingAPI on a RectLight: each point of the surface emits only within 60 degrees of -Z (the
    cone's edge blurred over its width). The reference masks a 120 x 60 midpoint rule of the area
    integral by that cone; inside the cone from every point the two agree pixel by pixel, outside
    it from every point both are 0, and the ground's whole irradiance agrees."""
    cone = 60.0
    shaped = light_usda("RectLight", (0.5, 1.2, -0.5), width=2, height=1).replace(
        '"Light" {', f'"Light" (prepend apiSchemas = ["ShapingAPI"]) {{\n        float inputs:shaping:cone:angle = {cone}')
    scene, image = render(stage_file(CAMERA + GROUND + shaped))
    u, v = np.meshgrid((np.arange(120) + 0.5) / 120 * 2 - 1.5, (np.arange(60) + 0.5) / 60 - 1.0)
    cells = np.stack([u.ravel() + 1.0, np.full(u.size, 1.2), v.ravel()], axis=1)      # x in [-0.5, 1.5], z in [-1, 0]
    down = np.broadcast_to([0.0, -1.0, 0.0], cells.shape)
    areas = np.full(len(cells), 2.0 / len(cells))
    x, on_ground = ground_points(scene)
    d = x[:, None, :] - cells[None]
    inside = (-d[..., 1] / np.linalg.norm(d, axis=2)) > math.cos(math.radians(cone))      # (P, cells)
    E = np.zeros(len(x))
    for k in range(len(x)):
        if inside[k].any():
            E[k] = surface_irradiance(x[k:k + 1], np.array([0.0, 1.0, 0.0]), cells[inside[k]], down[inside[k]],
                                      areas[inside[k]], 5.0)[0]
    expected = E[:, None] * KD / math.pi
    rendered = image.reshape(-1, 3)
    lit_from_all, dark = on_ground & inside.all(axis=1), on_ground & ~inside.any(axis=1)
    assert lit_from_all.sum() > 20 and dark.sum() > 300
    assert np.all(rendered[dark] == 0.0)
    check(rendered, expected, lit_from_all, 0.03, "shaped rect light, inside its cone", least=20)
    total = rendered[on_ground].sum() / expected[on_ground].sum() - 1
    print(f"shaped rect light ({QUADRATURE}): the ground's whole irradiance {total:+.4f}")
    assert abs(total) < 0.03
