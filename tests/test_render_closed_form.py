"""The closed form of Sun et al. 2005 in frame renders (shaders/airlight.glsl), and culling of the
lights that cannot change the image (usdfog/reach.py), against independent references: scipy's
exp1 through usdfog.analytic.airlight, a brute-force test of every pixel's ray, and renders
without the culled light."""

import numpy as np
import pytest

from usdfog import reach, report
from usdfog.analytic import airlight
from usdfog.render import DEFAULT_TOLERANCE, Quadrature, Renderer, RenderOptions
from usdfog.usd.read import read_scene

from conftest import box_exit, camera_usda, fog_usda, pixel_rays, quad_usda, sphere_light_usda

W, H = 48, 32
SIGMA_T, ALBEDO = 0.2, 0.8
LO, HI = (-10, -10, -10), (10, 10, 10)


def _stage(stage_file, *lights):
    return stage_file(camera_usda() + fog_usda(SIGMA_T, ALBEDO, 0.0, LO, HI) + "".join(lights))


def _closed_form(scene):
    o, w = pixel_rays(scene, W, H)
    t1 = box_exit(o, w, LO, HI)
    total = np.zeros((len(o), 3))
    for light in scene.lights:
        total += airlight(SIGMA_T, ALBEDO, light.radiant_intensity, o, w, light.position, np.zeros(len(o)), t1)
    return total


def test_closed_form_for_a_light_no_ray_passes_through(stage_file):
    """A lamp beside the frame (its glow fills it; no pixel's ray passes through its sphere) is
    integrated in closed form, within 1e-5 of the closed form evaluated with scipy's exp1, and
    within the tolerance's reach of the quadrature."""
    scene = read_scene(_stage(stage_file, sphere_light_usda("Lamp", (6.0, 1.0, -3.0), 500, extra="bool inputs:normalize = 1")))
    expected = _closed_form(scene)
    with Renderer(scene, W, H) as closed, Renderer(scene, W, H, RenderOptions(closed_form=False)) as quadrature:
        assert closed.light_paths()[0].closed and not quadrature.light_paths()[0].closed
        q, _ = closed.choose_quadrature(DEFAULT_TOLERANCE)
        image = closed.render_frame(q).beauty.reshape(-1, 3)
        assert closed.last_frame.methods == ("closed form",)
        assert "1 closed form" in closed.last_frame.describe()
        by_quadrature = quadrature.render_frame(q).beauty.reshape(-1, 3)
    rel = np.abs(image / expected - 1)
    assert rel.max() < 1e-5, rel.max()
    assert np.abs(by_quadrature / expected - 1).max() < 5e-5


def test_rays_through_a_lamp_keep_the_quadrature(stage_file):
    """reach.core_rays agrees with a test of every pixel's ray, and a lamp some ray passes through
    is integrated by the quadrature (which treats those rays as grazing its sphere)."""
    lamps = [sphere_light_usda(f"L{k}", p, 300, radius=r) for k, (p, r) in enumerate(
        [((0.0, 0.0, -4.0), 0.15), ((0.31, -0.17, -5.0), 0.02), ((6.0, 1.0, -3.0), 0.2), ((0.0, 0.0, 3.0), 0.15),
         ((2.0, 1.3, -2.0), 0.004)])]
    scene = read_scene(_stage(stage_file, *lamps))
    o, w = pixel_rays(scene, W, H)
    with Renderer(scene, W, H) as renderer:
        paths = renderer.light_paths()
    for light, path in zip(scene.lights, paths):
        to_light = light.position - o
        h = np.linalg.norm(to_light - np.einsum("ij,ij->i", to_light, w)[:, None] * w, axis=1)
        through = bool((h < light.radius).any())
        assert reach.core_rays(scene, W, H, light) == through or (not through and h.min() < 1.01 * light.radius)
        assert path.closed == (not reach.core_rays(scene, W, H, light))
    assert [paths[k].closed for k in (0, 2, 3)] == [False, True, False]   # the one behind the camera too


def _street(stage_file, far_lamp: bool):
    body = (camera_usda(translate=(0, 1, 2)) + fog_usda(0.3, 0.8, 0.02, (-10, -2, -300), (10, 8, 5))
            + sphere_light_usda("Lamp", (-1.0, 2.0, -6.0), 300, extra="bool inputs:normalize = 1")
            + quad_usda("Floor", [(-10, -1, -300), (10, -1, -300), (10, -1, 5), (-10, -1, 5)]))
    if far_lamp:   # 200 units down the fog: exp(-0.3 * 200) of it reaches the camera
        body += sphere_light_usda("FarLamp", (0.5, 2.0, -200.0), 40, extra="bool inputs:normalize = 1")
    return read_scene(stage_file(body, "far.usda" if far_lamp else "near.usda"))


def test_a_far_dim_lamp_is_culled_and_inspect_names_it(stage_file):
    """A lamp 200 units down the fog is left out at the default tolerance: the frame is the frame
    of the stage without it, what it would have added is within its bound and within half the
    tolerance, and inspect names it; the near lamp stays."""
    with_lamp, without = _street(stage_file, True), _street(stage_file, False)
    culled = reach.culled(with_lamp, DEFAULT_TOLERANCE)
    assert list(culled) == [1]
    q = Quadrature(panels=4, scan=64)
    with Renderer(with_lamp, W, H) as renderer:
        full = renderer.render_frame(q).beauty
        assert renderer.last_frame.culled == ()
        cut = renderer.render_frame(q, cull=DEFAULT_TOLERANCE).beauty
        assert renderer.last_frame.culled == (1,) and renderer.last_frame.methods[1] == "culled"
    with Renderer(without, W, H) as renderer:
        reference = renderer.render_frame(q).beauty
    assert full.max() > 0.1
    assert np.abs(cut - reference).max() <= 1e-6 * reference.max()
    far_lamp = np.abs(full - cut).max()          # what the far lamp adds, rounding aside
    assert far_lamp * reach.DISPLAY_SLOPE <= culled[1].bound + 1e-4
    assert culled[1].bound <= DEFAULT_TOLERANCE / 2
    described = report.describe(with_lamp)["lights"]
    assert described[0]["culled"] is None and "at most" in described[1]["culled"]["reason"]
    assert "culled    /World/FarLamp" in report.text(with_lamp)
