"""The pixels that may show an area light's surface, which usdfog does not draw, and the fit's
samples there: marked against independent ray-shape intersections, compared one-sided."""

import numpy as np
import pytest
from scipy import ndimage

from usdfog import camera as cam
from usdfog import emitters
from usdfog.fit.problem import Problem
from usdfog.images import Target
from usdfog.patterns import FitSettings, Pattern
from usdfog.usd.read import read_scene

from test_area_lights import CAMERA, GROUND, H, W, light_usda


def _covered(scene, light, supersample=8):
    """Pixels any of whose supersample x supersample rays meets `light`'s surface (either side): the
    ray-shape intersections in the light's frame."""
    ys, xs = np.mgrid[0:H * supersample, 0:W * supersample]
    points = np.stack([xs.ravel() + 0.5, ys.ravel() + 0.5], axis=1) / supersample
    o, d = cam.primary_rays(scene.camera, W, H, points)
    light_from_world = np.linalg.inv(light.world_from_light)
    o = o @ light_from_world[:3, :3].T + light_from_world[:3, 3]
    d = d @ light_from_world[:3, :3].T
    if light.kind == "cylinder":     # along local X: y^2 + z^2 = r^2, |x| <= length / 2
        a, b = d[:, 1] ** 2 + d[:, 2] ** 2, 2 * (o[:, 1] * d[:, 1] + o[:, 2] * d[:, 2])
        c = o[:, 1] ** 2 + o[:, 2] ** 2 - light.radius ** 2
        disc = b * b - 4 * a * c
        root = np.sqrt(np.maximum(disc, 0.0))
        hit = np.zeros(len(o), bool)
        for t in ((-b - root) / (2 * a), (-b + root) / (2 * a)):
            hit |= (disc >= 0) & (t > 0) & (np.abs(o[:, 0] + t * d[:, 0]) <= light.length / 2)
    else:                            # the plane z = 0
        t = -o[:, 2] / d[:, 2]
        x, y = o[:, 0] + t * d[:, 0], o[:, 1] + t * d[:, 1]
        inside = ((np.abs(x) <= light.width / 2) & (np.abs(y) <= light.height / 2) if light.kind == "rect"
                  else x * x + y * y <= light.radius ** 2)
        hit = (t > 0) & inside
    return hit.reshape(H, supersample, W, supersample).any(axis=(1, 3))


@pytest.mark.parametrize("kind, size, rotate", [
    ("RectLight", dict(width=1.5, height=0.6), "(-30, 20, 0)"),
    ("RectLight", dict(width=1.5, height=0.6), "(150, 0, 0)"),          # its back to the camera
    ("DiskLight", dict(radius=0.4), "(-60, 0, 0)"),
    ("CylinderLight", dict(radius=0.15, length=1.2), "(0, 30, 10)"),
])
def test_the_pixels_that_may_show_a_light_surface_are_found(stage_file, kind, size, rotate):
    """Every pixel that shows part of the surface is marked, and only those and the ring of one
    pixel around them (a target's antialiased edge and its filter's spread)."""
    scene = read_scene(stage_file(CAMERA + GROUND + light_usda(kind, (0.3, 1.0, -0.5), rotate=rotate, **size)))
    covered = _covered(scene, scene.lights[0])
    assert covered.sum() > 20
    seen = emitters.seen_surfaces(scene, W, H)[scene.lights[0].path]
    ring = ndimage.binary_dilation(covered, np.ones((3, 3), bool))
    assert (seen >= covered).all() and (seen <= ring).all(), kind
    assert seen.sum() >= 0.9 * ring.sum()


def test_a_light_behind_the_camera_or_out_of_the_frame_shows_no_surface(stage_file):
    for translate in ((0, 3, 6), (30, 1, -0.5)):
        scene = read_scene(stage_file(CAMERA + GROUND + light_usda("RectLight", translate, width=1, height=1)))
        assert emitters.seen_surfaces(scene, W, H) == {}


def test_samples_on_a_light_surface_say_only_at_least_this_bright(stage_file):
    """Glow rings around a panel's middle: the samples that may show the panel count as clipped
    (one-sided), the rest as they are, and the problem says how many per light."""
    scene = read_scene(stage_file(CAMERA + GROUND + light_usda("RectLight", (0.3, 1.0, -0.5), rotate="(-30, 0, 0)",
                                                               width=1.5, height=0.6)))
    seen = emitters.seen_surfaces(scene, W, H)["/World/Light"]
    ys, xs = np.nonzero(seen)
    y, start = float(np.median(ys)) + 0.5, float(np.median(xs[ys == int(np.median(ys))])) + 0.5
    glow = Pattern("/UsdFogFit/glow", "glow", (start, y), (start + 9, y), (start, y), (start + 9, y), 3, 16, 1.0)
    settings = FitSettings("/UsdFogFit", None, scene_resolution=(W, H), patterns=(glow,))
    target = Target("target.exr", np.full((H, W, 3), 0.5), np.zeros((H, W), bool), "lin", True)
    problem = Problem(scene, settings, target)
    on = seen[problem.scene_points[:, 1].astype(int), problem.scene_points[:, 0].astype(int)]
    assert on.any() and not on.all()
    assert (problem.objective.clipped[on]).all()
    assert problem.on_surfaces == {"/World/Light": int(problem.objective.clipped.sum())}
