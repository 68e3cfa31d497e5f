"""The trial shortcuts against the GL ray caster's full render, on the pixels they evaluate."""

import numpy as np
import pytest

from usdfog.errors import RenderError
from usdfog.fit.params import extinction_range
from usdfog.render import Renderer, RenderOptions
from usdfog.fit.trials import Trials, sigma_grid
from usdfog.usd.read import read_scene

from conftest import camera_usda, fog_usda, quad_usda, sphere_light_usda, spot_light_usda

W, H, STEPS = 64, 40, 64


@pytest.fixture
def scene(stage_file):
    """A spot light, a point light, a distant light, an occluder casting god rays, a floor."""
    spot = spot_light_usda("Spot", (1.0, 3.0, -6.0), 900, (-70, 0, 0), {"cone:angle": 35, "cone:softness": 0.3})
    body = (camera_usda(translate=(0, 1, 2)) + fog_usda(0.15, 0.8, 0.05, (-10, -1, -20), (10, 8, 5)) + spot
            + sphere_light_usda("Lamp", (-2.0, 1.5, -8.0), 300, color=(1, 0.7, 0.4), extra="bool inputs:normalize = 1")
            + """
    def DistantLight "Sun" {
        float inputs:intensity = 0.5
        bool inputs:normalize = 1
        float3 xformOp:rotateXYZ = (-50, 20, 0)
        uniform token[] xformOpOrder = ["xformOp:rotateXYZ"]
    }"""
            + quad_usda("Floor", [(-10, -1, -20), (10, -1, -20), (10, -1, 5), (-10, -1, 5)])
            + quad_usda("Slat", [(-1, 2, -7), (2, 2, -7), (2, 2.3, -6), (-1, 2.3, -6)], color=(0.3, 0.3, 0.3)))
    return read_scene(stage_file(body))


def _values(scene, rng):
    medium = scene.medium.with_values(rng.uniform(0.01, 0.4), rng.uniform(0.3, 1.0), rng.uniform(0, 0.2))
    lights = tuple(l.with_emission(l.intensity * rng.uniform(0.3, 3), rng.uniform(0.2, 1, 3)) for l in scene.lights)
    return medium, lights


@pytest.mark.parametrize("mode", ["exact", "table"])
def test_decomposed_trials_match_the_full_render(scene, mode):
    rng = np.random.default_rng(7)
    ys, xs = np.mgrid[0:H, 0:W]
    pixels = np.stack([xs.ravel(), ys.ravel()], axis=1)[rng.choice(W * H, 300, replace=False)]
    with Renderer(scene, W, H, RenderOptions(steps=STEPS)) as renderer:
        scale, upper = extinction_range(scene.medium)
        grid = sigma_grid(upper, scale) if mode == "table" else None
        trials = Trials(renderer.decompose(pixels, sigma=grid), sigma_scale=scale)
        assert trials.mode == mode
        for _ in range(4):
            medium, lights = _values(scene, rng)
            full = renderer.render(lights, medium)[pixels[:, 1], pixels[:, 0]]
            fast = trials.radiance(medium, lights)
            assert full.max() > 0.05 and (full == 0).mean() < 0.5      # lit, fogged and shadowed pixels
            assert np.all(np.abs(fast - full) <= 0.005 * np.abs(full) + 1e-6), np.abs(fast / full - 1).max()


def test_pixel_trials_match_the_full_render(scene):
    rng = np.random.default_rng(3)
    pixels = np.array([[5, 5], [30, 20], [63, 39], [0, 39], [40, 12]])
    with Renderer(scene, W, H, RenderOptions(steps=STEPS)) as renderer:
        medium, lights = _values(scene, rng)
        full = renderer.render(lights, medium)[pixels[:, 1], pixels[:, 0]]
        assert np.array_equal(renderer.render_pixels(pixels, lights, medium), full)


def test_lights_that_add_nothing_are_left_out(stage_file):
    """A sun shining up from under the floor lights nothing the camera sees (and there is no fog to
    scatter it): the trials leave it out, and still match the full render."""
    body = camera_usda(translate=(0, 1, 2)) + quad_usda("Floor", [(-10, -1, -20), (10, -1, -20), (10, -1, 5), (-10, -1, 5)]) \
        + sphere_light_usda("Lamp", (0, 1.5, -6), 300, extra="bool inputs:normalize = 1") + """
    def DistantLight "Under" {
        float inputs:intensity = 5
        bool inputs:normalize = 1
        float3 xformOp:rotateXYZ = (90, 0, 0)
        uniform token[] xformOpOrder = ["xformOp:rotateXYZ"]
    }"""
    scene = read_scene(stage_file(body))
    pixels = np.array([[10, 30], [32, 35], [50, 25]])
    with Renderer(scene, W, H, RenderOptions(steps=8)) as renderer:
        trials = Trials(renderer.decompose(pixels))
        full = renderer.render()[pixels[:, 1], pixels[:, 0]]
    assert [scene.lights[i].path for i in trials.active] == ["/World/Lamp"]
    assert np.allclose(trials.radiance(None, scene.lights), full, rtol=1e-5) and full.min() > 0


def test_table_holds_where_llvmpipe_would_stop_a_loop(scene):
    """The GPU's table (sums and their derivatives) against the sums of the read-back nodes.
    Regression: summing the 48-value table in a loop per node hit llvmpipe's 65535 loop iterations
    per invocation at 3 lights x 440 steps, and the last light's sums came back near 0."""
    pixels = np.array([[x, y] for x in range(4, W, 9) for y in range(3, H, 7)])
    with Renderer(scene, W, H, RenderOptions(steps=600)) as renderer:
        scale, upper = extinction_range(scene.medium)
        grid = sigma_grid(upper, scale)
        table, nodes = renderer.decompose(pixels, sigma=grid), renderer.decompose(pixels)
    exact = np.stack([np.einsum("plkc,plk->plc", nodes.nodes, np.exp(-s * nodes.node_path)) for s in grid], axis=2)
    slope = np.stack([np.einsum("plkc,plk->plc", nodes.nodes, -nodes.node_path * np.exp(-s * nodes.node_path))
                      for s in grid], axis=2)
    assert exact[:, -1].max() > 0                      # the last light scatters into these pixels
    assert np.allclose(table.table, exact, rtol=1e-4, atol=1e-7 * exact.max())
    assert np.allclose(table.slope, slope, rtol=1e-4, atol=1e-7 * np.abs(slope).max())


def test_steps_beyond_llvmpipe_loop_limit_are_refused_not_wrong(scene):
    """llvmpipe stops an invocation's loops after 65535 iterations and goes on with wrong sums: more
    lights x steps than that run in batches of lights, summed as one dispatch would (to float32
    rounding); more steps than that for one light are refused."""
    with Renderer(scene, W, H, RenderOptions(steps=8)) as renderer:
        pixels = np.array([[1, 1], [W // 2, H // 2]])
        many = renderer.render_pixels(pixels, steps=30000)        # 3 lights x 30064: three batches
        alone = [renderer.render_pixels(pixels, lights=tuple(l if i == k else l.with_emission(0.0, l.color)
                                                             for i, l in enumerate(scene.lights)), steps=30000)
                 for k in range(len(scene.lights))]
        medium_only = renderer.render_pixels(pixels, lights=tuple(l.with_emission(0.0, l.color) for l in scene.lights),
                                             steps=30000)
        assert np.allclose(many, sum(alone) - 2 * medium_only, rtol=1e-5)
        # the decomposition in batches too: each writes its own lights' records
        trials = Trials(renderer.decompose(pixels, steps=30000))
        assert np.allclose(trials.radiance(scene.medium, scene.lights), many, rtol=1e-4)
        if "llvmpipe" not in renderer.ctx.info["GL_RENDERER"]:
            return
        with pytest.raises(RenderError) as error:
            renderer.render_pixels(pixels, steps=70000)
    assert str(error.value) == (f"{scene.source}: 70000 steps exceed llvmpipe's 65535 loop "
                                "iterations per ray; use fewer steps")