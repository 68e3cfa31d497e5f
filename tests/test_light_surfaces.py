"""The pixels that show an area light's surface, which usdfog does not draw, and the fit's samples
there: marked against independent ray-shape intersections, left out of the fit."""

import numpy as np
import pytest
from scipy import ndimage

from usdfog import camera as cam
from usdfog import emitters
from usdfog.fit.problem import Problem
from usdfog.images import Target
from usdfog.errors import SceneError
from usdfog.patterns import FitSettings, Pattern, Sampler, inside, sample_points
from usdfog.usd.read import read_scene

from conftest import quad_usda
from test_area_lights import CAMERA, GROUND, H, W, light_usda


def _covered(scene, light, supersample=8, hidden=None):
    """Pixels any of whose supersample x supersample rays meets `light`'s surface (either side), and
    is not `hidden(origins, directions)` (world rays): the ray-shape intersections in the light's frame."""
    ys, xs = np.mgrid[0:H * supersample, 0:W * supersample]
    points = np.stack([xs.ravel() + 0.5, ys.ravel() + 0.5], axis=1) / supersample
    o, d = cam.primary_rays(scene.camera, W, H, points)
    clear = np.ones(len(o), bool) if hidden is None else ~hidden(o, d)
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
    hit &= clear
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


PANEL = light_usda("RectLight", (0.3, 1.0, -0.5), rotate="(-30, 0, 0)", width=1.5, height=0.6)


def _problem(scene, *patterns):
    settings = FitSettings("/UsdFogFit", None, scene_resolution=(W, H), patterns=patterns)
    target = Target("target.exr", np.full((H, W, 3), 0.5), np.zeros((H, W), bool), "lin", True)
    return Problem(scene, settings, target)


def _on_panel(scene):
    """A pixel position in the middle of the panel's pixels (the middle row's middle)."""
    seen = emitters.seen_surfaces(scene, W, H)["/World/Light"]
    ys, xs = np.nonzero(seen)
    y = int(np.median(ys))
    return seen, float(np.median(xs[ys == y])) + 0.5, y + 0.5


def test_samples_that_see_a_light_surface_are_left_out_and_reported(stage_file):
    """Glow rings around a panel's middle, reaching past it: the samples whose pixels show the panel
    are the lamp, not glow, and are left out; the rest stay, and the problem says how many it left
    out of which pattern, for which light."""
    scene = read_scene(stage_file(CAMERA + GROUND + PANEL))
    seen, x, y = _on_panel(scene)
    glow = Pattern("/UsdFogFit/glow", "glow", (x, y), (x + 9, y), (x, y), (x + 9, y), 3, 16, 1.0)
    fog = Pattern("/UsdFogFit/fog", "fog", (2, H - 2), (W - 2, H - 2), (2, H - 2), (W - 2, H - 2), 1, 8, 1.0)
    every = sample_points(glow)[0]
    every = every[inside(every, (W, H))]
    on = seen[every[:, 1].astype(int), every[:, 0].astype(int)]
    assert on.any() and not on.all()
    problem = _problem(scene, glow, fog)
    kept = problem.scene_points
    # no kept sample reads a pixel that shows the panel (bilinear: the pixels of weight around the point)
    sampler = Sampler.build(kept, (W, H))
    assert not (seen[sampler.taps[..., 1], sampler.taps[..., 0]] & (sampler.luma > 0)).any()
    lost = problem.on_light_surfaces
    assert list(lost) == ["/UsdFogFit/glow"]
    assert lost["/UsdFogFit/glow"]["/World/Light"] == len(every) - int(np.sum(problem.owner == 0)) >= on.sum()
    assert np.sum(problem.owner == 1) == 8              # the fog line, off the panel, keeps all of its
    assert len(problem.objective.target) == len(kept)


def test_a_pattern_wholly_on_a_light_surface_fails_naming_it(stage_file):
    scene = read_scene(stage_file(CAMERA + GROUND + PANEL))
    _, x, y = _on_panel(scene)
    line = Pattern("/UsdFogFit/onPanel", "fog", (x - 1, y), (x + 1, y), (x - 1, y), (x + 1, y), 1, 4, 1.0)
    with pytest.raises(SceneError, match=r"^/UsdFogFit/onPanel: every sample sees the emitting surface of "
                                         r"/World/Light, which is not fog or glow"):
        _problem(scene, line)


def test_a_light_surface_behind_a_mesh_is_not_seen(stage_file):
    """A wall between the camera and the panel hides it: no pixel shows its surface, so no sample is
    left out (the camera ray meets the wall first)."""
    wall = quad_usda("Wall", [(-3, -1, 1), (3, -1, 1), (3, 4, 1), (-3, 4, 1)])
    scene = read_scene(stage_file(CAMERA + GROUND + PANEL + wall))
    assert emitters.seen_surfaces(scene, W, H) == {}


def test_a_wall_over_half_a_light_surface_hides_that_half(stage_file):
    """The wall's left part (x < 0.3 in the plane z = 1, between the camera and the panel) hides the
    panel's pixels whose rays cross it there: marked are the pixels with a ray that misses it, and
    their ring."""
    wall = quad_usda("Wall", [(-3, -1, 1), (0.3, -1, 1), (0.3, 4, 1), (-3, 4, 1)])
    scene = read_scene(stage_file(CAMERA + GROUND + PANEL + wall))
    behind = lambda o, d: o[:, 0] + (1 - o[:, 2]) / d[:, 2] * d[:, 0] < 0.3
    clear = _covered(scene, scene.lights[0], hidden=behind)
    whole = _covered(scene, scene.lights[0])
    assert 10 < clear.sum() < whole.sum() - 10
    seen = emitters.seen_surfaces(scene, W, H)["/World/Light"]
    assert (seen >= clear).all() and (seen <= ndimage.binary_dilation(clear, np.ones((3, 3), bool))).all()
