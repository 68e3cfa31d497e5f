"""The ray caster against independent mathematics: scipy's quad, closed forms, UsdLux's rules.

Every reference here is computed from the integral the renderer claims to evaluate (README,
"Rendering model"), never from the renderer's own output.
"""

import math

import numpy as np
import pytest
from pxr import UsdLux
from scipy.integrate import quad

from usdfog.render import DEFAULT_TOLERANCE, Renderer, RenderOptions
from usdfog.usd.read import read_scene

import conftest
from conftest import (box_exit, camera_usda, distant_light_usda, fog_usda, pixel_rays, quad_usda, sphere_light_usda,
                      spot_light_usda)

W, H = 48, 32
INV_4PI = 1.0 / (4.0 * math.pi)
QUADRATURE = "steps"


@pytest.fixture(autouse=True, params=["steps", "tolerance"])
def quadrature(request):
    """Every test here holds for both quadratures: the fits' default 400 fixed steps, and the
    quadrature to the `render` command's default tolerance (shaders/frame.glsl)."""
    global QUADRATURE
    QUADRATURE = request.param
    return request.param


def render(path, width, height, layers=(), **options):
    if QUADRATURE == "tolerance":
        options.setdefault("tolerance", DEFAULT_TOLERANCE)
    return conftest.render(path, width, height, layers, **options)


def segment_in_box(a, b, lo, hi):
    """Length of segment a->b inside the box lo..hi (an independent slab test)."""
    d = b - a
    t0, t1 = 0.0, 1.0
    for k in range(3):
        if abs(d[k]) < 1e-15:
            if not lo[k] <= a[k] <= hi[k]:
                return 0.0
            continue
        u, v = sorted(((lo[k] - a[k]) / d[k], (hi[k] - a[k]) / d[k]))
        t0, t1 = max(t0, u), min(t1, v)
    return max(t1 - t0, 0.0) * float(np.linalg.norm(d))


def ray_box(o, w, lo, hi):
    t0, t1 = -np.inf, np.inf
    for k in range(3):
        if abs(w[k]) < 1e-15:
            if not lo[k] <= o[k] <= hi[k]:
                return np.inf, -np.inf
            continue
        u, v = sorted(((lo[k] - o[k]) / w[k], (hi[k] - o[k]) / w[k]))
        t0, t1 = max(t0, u), min(t1, v)
    return max(t0, 0.0), t1


def inscatter_quad(o, w, p, sigma_t, albedo, ta, tb, lo, hi, visible=None):
    """sigma_s f integral of T(x_o, x_t) T(x_t, x_l) V / d^2 over [ta, tb], per unit intensity."""
    def f(t):
        x = o + t * w
        d = np.linalg.norm(x - p)
        if visible is not None and not visible(x):
            return 0.0
        return math.exp(-sigma_t * (t - ta) - sigma_t * segment_in_box(x, p, lo, hi)) / (d * d)
    b = float(np.dot(p - o, w))
    points = [b] if ta < b < tb else None
    value = quad(f, ta, tb, points=points, epsabs=0, epsrel=1e-10, limit=400)[0]
    return albedo * sigma_t * INV_4PI * value


@pytest.fixture(scope="module")
def inside_fog(tmp_path_factory):
    """test_single_scattering_camera_inside_fog's stage and its integral at every pixel away from the
    lamp, the same for both quadratures and so integrated once: (stage, [(pixel, expected)])."""
    sigma_t, albedo, ambient = 0.3, 0.8, 0.05
    lo, hi = (-10, -10, -10), (10, 10, 10)
    path = conftest.write_stage(tmp_path_factory.mktemp("inside"), camera_usda() + fog_usda(
        sigma_t, albedo, ambient, lo, hi) + sphere_light_usda(
        "Lamp", (1.0, 0.5, -4.0), 500, color=(1, 0.6, 0.3), extra="bool inputs:normalize = 1"))
    scene = read_scene(path)
    light = scene.lights[0]
    o, w = pixel_rays(scene, W, H)
    references = []
    for i in range(len(o)):
        b = np.dot(light.position - o[i], w[i])
        if np.linalg.norm(o[i] + b * w[i] - light.position) < 0.1:
            continue
        t1 = box_exit(o[i:i + 1], w[i:i + 1], lo, hi)[0]
        scatter = inscatter_quad(o[i], w[i], light.position, sigma_t, albedo, 0.0, t1, lo, hi)
        references.append((i, scatter * light.radiant_intensity + albedo * ambient * (1 - math.exp(-sigma_t * t1))))
    return path, references


def test_single_scattering_camera_inside_fog(inside_fog):
    """Camera inside a fog box, one point light, no geometry: within 0.5% of the integral."""
    path, references = inside_fog
    _, image = render(path, W, H)  # default step count
    rendered = image.reshape(-1, 3)
    worst = max(float(np.max(np.abs(rendered[i] / expected - 1))) for i, expected in references)
    assert len(references) > 0.9 * W * H
    assert worst < 0.005, f"worst relative error {worst:.2e} over {len(references)} pixels"


def test_single_scattering_camera_and_light_outside_fog(stage_file):
    """The box is entered and left along the view ray, and the light sits above it: both the view
    and the light path are clipped to the box."""
    sigma_t, albedo = 0.4, 0.9
    lo, hi = (-3, -2, -9), (3, 2, -3)
    path = stage_file(camera_usda() + fog_usda(sigma_t, albedo, 0.0, lo, hi) + sphere_light_usda(
        "Lamp", (0.5, 3.0, -6.0), 800, extra="bool inputs:normalize = 1"))
    scene, image = render(path, W, H)
    light = scene.lights[0]
    o, w = pixel_rays(scene, W, H)
    rendered = image.reshape(-1, 3)
    worst, checked = 0.0, 0
    for i in range(0, len(o), 3):
        ta, tb = ray_box(o[i], w[i], np.array(lo, float), np.array(hi, float))
        if tb <= ta:
            assert np.all(rendered[i] == 0)
            continue
        expected = inscatter_quad(o[i], w[i], light.position, sigma_t, albedo, ta, tb,
                                  np.array(lo, float), np.array(hi, float)) * light.radiant_intensity
        worst = max(worst, float(np.max(np.abs(rendered[i] / expected - 1))))
        checked += 1
    assert checked > 100
    assert worst < 0.005, f"worst relative error {worst:.2e}"


def _ground_scene(stage_file, sigma_t, albedo, light_body, extra=""):
    lo, hi = (-10, -1, -10), (10, 10, 10)
    body = (camera_usda(translate=(0, 3, 4), rotate=(-40, 0, 0))
            + quad_usda("Ground", [(-5, 0, -5), (5, 0, -5), (5, 0, 5), (-5, 0, 5)], color=(0.5, 0.4, 0.3))
            + light_body + extra)
    if sigma_t is not None:
        body += fog_usda(sigma_t, albedo, 0.0, lo, hi)
    return stage_file(body), np.array(lo, float), np.array(hi, float)


def _ground_hits(scene):
    o, w = pixel_rays(scene, W, H)
    t = -o[:, 1] / w[:, 1]
    x = o + t[:, None] * w
    on_ground = (t > 0) & (np.abs(x[:, 0]) < 4.8) & (np.abs(x[:, 2]) < 4.8)
    return o, w, t, x, on_ground


KD = np.array([0.5, 0.4, 0.3])


def test_lambert_plane_under_point_light_in_fog(stage_file):
    """A diffuse plane in an absorbing fog (albedo 0): kd/pi I cos/d^2 times both transmittances."""
    sigma_t = 0.2
    path, lo, hi = _ground_scene(stage_file, sigma_t, 0.0, sphere_light_usda(
        "Lamp", (0.5, 2.0, -0.5), 400, extra="bool inputs:normalize = 1"))
    scene, image = render(path, W, H)
    light = scene.lights[0]
    o, w, t, x, on_ground = _ground_hits(scene)
    to_light = light.position - x
    d = np.linalg.norm(to_light, axis=1)
    cos = to_light[:, 1] / d
    expected = (np.exp(-sigma_t * t) * np.exp(-sigma_t * d) * cos / d ** 2)[:, None] * KD / math.pi \
        * light.radiant_intensity
    rel = np.abs(image.reshape(-1, 3)[on_ground] / expected[on_ground] - 1)
    assert on_ground.sum() > 500
    assert rel.max() < 0.005, f"worst relative error {rel.max():.2e}"


def test_lit_plane_in_scattering_fog_adds_inscatter(stage_file):
    sigma_t, albedo = 0.2, 0.9
    path, lo, hi = _ground_scene(stage_file, sigma_t, albedo, sphere_light_usda(
        "Lamp", (0.5, 2.0, -0.5), 400, extra="bool inputs:normalize = 1"))
    scene, image = render(path, W, H)
    light = scene.lights[0]
    o, w, t, x, on_ground = _ground_hits(scene)
    rendered = image.reshape(-1, 3)
    worst = 0.0
    for i in np.flatnonzero(on_ground)[::7]:
        d = np.linalg.norm(light.position - x[i])
        surface = math.exp(-sigma_t * (t[i] + d)) * (light.position[1] - x[i, 1]) / d ** 3 * KD / math.pi
        scatter = inscatter_quad(o[i], w[i], light.position, sigma_t, albedo, 0.0, t[i], lo, hi)
        expected = (surface + scatter) * light.radiant_intensity
        worst = max(worst, float(np.max(np.abs(rendered[i] / expected - 1))))
    assert worst < 0.005, f"worst relative error {worst:.2e}"


# An occluding square at y = 1 over |x|, |z| < 0.5, under a light at (0, 2.5, 0).
OCCLUDER = quad_usda("Occluder", [(-0.5, 1, -0.5), (0.5, 1, -0.5), (0.5, 1, 0.5), (-0.5, 1, 0.5)])
LIGHT_P = np.array([0.0, 2.5, 0.0])


def _occluded(x, margin=0.0):
    """Whether the segment x -> light crosses the square (by `margin` inside its edges)."""
    if x[1] >= 1.0:
        return False
    s = (1.0 - x[1]) / (LIGHT_P[1] - x[1])
    q = x + s * (LIGHT_P - x)
    return abs(q[0]) < 0.5 - margin and abs(q[2]) < 0.5 - margin


def _blocked_by_occluder(o, w):
    t = (1.0 - o[:, 1]) / w[:, 1]
    q = o + t[:, None] * w
    return (t > 0) & (np.abs(q[:, 0]) < 0.55) & (np.abs(q[:, 2]) < 0.55)


def test_point_behind_occluder_gets_no_direct_light(stage_file):
    path, _, _ = _ground_scene(stage_file, None, 0.0, sphere_light_usda(
        "Lamp", tuple(LIGHT_P), 400, extra="bool inputs:normalize = 1"), OCCLUDER)
    scene, image = render(path, W, H)
    o, w, t, x, on_ground = _ground_hits(scene)
    rendered = image.reshape(-1, 3)
    seen = on_ground & ~_blocked_by_occluder(o, w)
    shadowed = np.array([_occluded(p, margin=0.06) for p in x])   # well inside the shadow
    lit = np.array([not _occluded(p, margin=-0.06) for p in x])   # well outside it
    assert (seen & shadowed).sum() > 20 and (seen & lit).sum() > 300
    assert np.all(rendered[seen & shadowed] == 0.0)
    d = np.linalg.norm(LIGHT_P - x, axis=1)
    expected = ((LIGHT_P[1] - x[:, 1]) / d ** 3)[:, None] * KD / math.pi * scene.lights[0].radiant_intensity
    rel = np.abs(rendered[seen & lit] / expected[seen & lit] - 1)
    assert rel.max() < 0.005


def test_inscatter_through_a_shadow_drops_by_visibility(stage_file):
    """Rays that cross the occluder's shadow volume lose exactly the in-scatter of the shadowed stretch."""
    sigma_t, albedo = 0.2, 0.9
    path, lo, hi = _ground_scene(stage_file, sigma_t, albedo, sphere_light_usda(
        "Lamp", tuple(LIGHT_P), 400, extra="bool inputs:normalize = 1"), OCCLUDER)
    scene, image = render(path, W, H)
    _, unshadowed = render(path, W, H, shadows=False)
    I = scene.lights[0].radiant_intensity
    o, w, t, x, on_ground = _ground_hits(scene)
    rendered, free = image.reshape(-1, 3), unshadowed.reshape(-1, 3)
    candidates = np.flatnonzero(on_ground & ~_blocked_by_occluder(o, w)
                                & np.array([_occluded(p, margin=0.06) for p in x]))
    assert len(candidates) > 10
    for i in candidates:
        expected = inscatter_quad(o[i], w[i], LIGHT_P, sigma_t, albedo, 0.0, t[i], lo, hi,
                                  visible=lambda p: not _occluded(p)) * I
        full = inscatter_quad(o[i], w[i], LIGHT_P, sigma_t, albedo, 0.0, t[i], lo, hi) * I
        assert np.all(expected < 0.97 * full)  # the shadow takes a real share of the ray
        d = np.linalg.norm(LIGHT_P - x[i])
        surface = math.exp(-sigma_t * (t[i] + d)) * (LIGHT_P[1] - x[i, 1]) / d ** 3 * KD / math.pi * I
        drop_expected = full - expected + surface  # the ground itself is in the shadow too
        drop_rendered = free[i] - rendered[i]
        # Shadow-map edges are one texel wide: allow 1% of the unshadowed in-scatter.
        assert np.all(np.abs(drop_rendered - drop_expected) < 0.01 * full), (i, drop_rendered, drop_expected)


def _smoothstep(e0, e1, x):
    s = np.clip((x - e0) / (e1 - e0), 0, 1)
    return s * s * (3 - 2 * s)


@pytest.mark.parametrize("angle,softness,focus,tint", [(30, 0.0, 0.0, (0, 0, 0)), (35, 0.4, 0.0, (0, 0, 0)),
                                                        (60, 0.2, 3.0, (0.2, 0.1, 0.0))])
def test_spot_cone_on_a_plane(stage_file, angle, softness, focus, tint):
    """ShapingAPI: cone, smoothstep softness, and focus with its tint, as the UsdLux docs define them."""
    light = spot_light_usda("Spot", (0.3, 2.0, -0.5), 400, (-90, 0, 0),
                            {"cone:angle": angle, "cone:softness": softness, "focus": focus, "focusTint": tint})
    path, _, _ = _ground_scene(stage_file, None, 0.0, light)
    scene, image = render(path, W, H)
    o, w, t, x, on_ground = _ground_hits(scene)
    p = scene.lights[0].position
    to_x = x - p
    d = np.linalg.norm(to_x, axis=1)
    cos_off = to_x @ np.array([0.0, -1.0, 0.0]) / d        # the light's -Z points down
    theta = np.degrees(np.arccos(np.clip(cos_off, -1, 1)))
    cone = np.where(theta > angle, 0.0, 1.0 - _smoothstep(angle * (1 - softness), angle, theta)
                    if softness > 0 else 1.0)
    focus_color = np.asarray(tint) + (np.abs(cos_off) ** focus)[:, None] * (1 - np.asarray(tint)) \
        if focus > 0 else np.ones((len(x), 3))
    expected = (cos_off / d ** 2 * cone)[:, None] * focus_color * KD / math.pi * scene.lights[0].radiant_intensity
    # Keep away from the hard edge, where a pixel straddles lit and unlit ground.
    away = on_ground & (np.abs(theta - angle) > 1.5)
    rendered = image.reshape(-1, 3)
    assert (away & (theta < angle)).sum() > 50 and (away & (theta > angle)).sum() > 50
    err = np.abs(rendered[away] - expected[away])
    assert np.all(err <= 0.005 * np.abs(expected[away]) + 1e-7)


DISTANT = distant_light_usda("Sun", 3, (1, 0.9, 0.8), (-60, 0, 0))
SUN_DIR = np.array([0.0, -math.sin(math.radians(60)), -math.cos(math.radians(60))])  # -Z rotated by -60 about X


def test_distant_light_on_a_plane_in_absorbing_fog(stage_file):
    sigma_t = 0.1
    path, lo, hi = _ground_scene(stage_file, sigma_t, 0.0, DISTANT)
    scene, image = render(path, W, H)
    assert np.allclose(scene.lights[0].axis, SUN_DIR)
    o, w, t, x, on_ground = _ground_hits(scene)
    to_sun = -SUN_DIR
    path_in_box = box_exit(x, np.broadcast_to(to_sun, x.shape), lo, hi)
    expected = (np.exp(-sigma_t * (t + path_in_box)) * to_sun[1])[:, None] * KD / math.pi \
        * 3 * np.array([1, 0.9, 0.8])
    rel = np.abs(image.reshape(-1, 3)[on_ground] / expected[on_ground] - 1)
    assert rel.max() < 0.005


def test_distant_light_inscatter(stage_file):
    sigma_t, albedo = 0.25, 0.7
    lo, hi = np.array([-10.0, -10, -10]), np.array([10.0, 10, 10])
    path = stage_file(camera_usda() + fog_usda(sigma_t, albedo, 0.0, lo, hi) + DISTANT)
    scene, image = render(path, W, H)
    o, w = pixel_rays(scene, W, H)
    E = 3 * np.array([1, 0.9, 0.8])
    to_sun = -SUN_DIR
    rendered = image.reshape(-1, 3)
    for i in range(0, len(o), 37):
        t1 = box_exit(o[i:i + 1], w[i:i + 1], lo, hi)[0]

        def f(t):
            x = o[i] + t * w[i]
            return math.exp(-sigma_t * (t + box_exit(x[None], to_sun[None], lo, hi)[0]))
        expected = albedo * sigma_t * INV_4PI * quad(f, 0, t1, epsrel=1e-10, limit=200)[0] * E
        assert np.allclose(rendered[i], expected, rtol=0.005, atol=0)


# -- UsdLux parameters change the render exactly as the spec says -----------------------------------

LAMP = """
    def SphereLight "Lamp" {
        float inputs:intensity = 50
        float inputs:radius = 0.1
        double3 xformOp:translate = (0.5, 1.5, -0.5)
        uniform token[] xformOpOrder = ["xformOp:translate"]
    }"""


def _blackbody(kelvin):
    return np.array(UsdLux.BlackbodyTemperatureAsRgb(kelvin)) / np.array(UsdLux.BlackbodyTemperatureAsRgb(6500))


@pytest.mark.parametrize("override,factor", [
    ("float inputs:intensity = 150", lambda: 3.0),                       # L = intensity ...
    ("float inputs:exposure = 1.5", lambda: 2.0 ** 1.5),                 # ... * 2^exposure
    ("color3f inputs:color = (0.2, 0.5, 1)", lambda: np.array([0.2, 0.5, 1.0])),
    ("bool inputs:normalize = 1", lambda: 0.25 / (math.pi * 0.1 ** 2)),  # L / area: I = L/4, not pi r^2 L
    ("bool inputs:enableColorTemperature = 1\n float inputs:colorTemperature = 3000", lambda: _blackbody(3000)),
    ("bool inputs:enableColorTemperature = 1\n float inputs:colorTemperature = 6500", lambda: 1.0),  # white
    ("bool treatAsPoint = 1", lambda: 1.0),                              # the far field either way
])
def test_usdlux_sphere_light_parameters(stage_file, tmp_path, override, factor):
    path, _, _ = _ground_scene(stage_file, 0.15, 0.8, LAMP)
    layer = tmp_path / "override.usda"
    layer.write_text('#usda 1.0\nover "World" {\n over "Lamp" {\n ' + override + "\n }\n}\n")
    _, base = render(path, W, H)
    _, changed = render(path, W, H, layers=[layer])
    expected = base * np.asarray(factor())
    assert np.allclose(changed, expected, rtol=2e-5, atol=1e-9)
    assert np.abs(changed - base).max() > 0 or np.allclose(factor(), 1.0)


def test_usdlux_distant_light_angle_without_normalize(stage_file, tmp_path):
    """Without normalize a DistantLight's intensity is radiance over its disc: E = pi sin^2(angle/2) L."""
    path, _, _ = _ground_scene(stage_file, 0.1, 0.5, DISTANT)
    layer = tmp_path / "angle.usda"
    layer.write_text('#usda 1.0\nover "World" {\n over "Sun" {\n bool inputs:normalize = 0\n'
                     ' float inputs:angle = 10\n }\n}\n')
    _, base = render(path, W, H)
    _, changed = render(path, W, H, layers=[layer])
    assert np.allclose(changed, base * math.pi * math.sin(math.radians(5)) ** 2, rtol=2e-5, atol=1e-9)


def test_a_single_large_triangle_casts_its_whole_shadow(stage_file):
    """Regression: the shadow map once interpolated the distance to the light across each triangle,
    which overestimates it inside a large one, so a two-triangle floor let light leak below it."""
    body = camera_usda(translate=(0, -3, 0)) + fog_usda(0.1, 0.9) \
        + sphere_light_usda("Lamp", (0, 0, -5), 300, extra="bool inputs:normalize = 1") \
        + quad_usda("Floor", [(-10, -1, -10), (10, -1, -10), (10, -1, 10), (-10, -1, 10)])
    path = stage_file(body)
    _, lit = render(path, W, H, shadows=False)
    _, shadowed = render(path, W, H)
    below = slice(H // 2 + 2, None)          # rows whose rays stay under the floor
    assert lit[below].min() > 0 and np.all(shadowed[below] == 0.0)


# Its renders fix their steps (no render() here): the autouse quadrature's two cases ran it twice alike.
@pytest.mark.parametrize("quadrature", ["steps"])
def test_inscatter_converges_across_shadow_edges_like_without_them(stage_file, quadrature):
    """The march weighs each node by the lit fraction of its cell (edges found by bisection), not by
    the visibility at the node, which the midpoint rule integrates to only half a cell per edge. On
    every ray that crosses the shadow volume's edge: at 24 steps within 1% of the quadrature with
    exact visibility (the shadow map's texels allow that much, as in the test above); and at 24, 48
    and 96 steps the quadrature error (RMS against the renderer's own 1536 steps, which share its
    texels) is under an eighth of the midpoint rule's with exact visibility (against quad)."""
    sigma_t, albedo = 0.2, 0.9
    path, lo, hi = _ground_scene(stage_file, sigma_t, albedo, sphere_light_usda(
        "Lamp", tuple(LIGHT_P), 400, extra="bool inputs:normalize = 1"), OCCLUDER)
    scene = read_scene(path)
    I = scene.lights[0].radiant_intensity
    o, w, t, x, on_ground = _ground_hits(scene)
    # Rays to ground in the shadow, or lit beyond it, that cross the shadow volume's edge: the
    # surface term, clear of the edge there, is the fog-free render times the fog's transmittance.
    clear = np.array([_occluded(p, margin=0.06) or not _occluded(p, margin=-0.06) for p in x])
    crossing = [i for i in np.flatnonzero(on_ground & clear & ~_blocked_by_occluder(o, w))
                if any(_occluded(o[i] + s * w[i]) for s in np.linspace(0, t[i], 400))]
    assert len(crossing) > 20
    fog = {}
    with Renderer(scene, W, H, RenderOptions(steps=24)) as renderer:
        bare = renderer.render(medium=scene.medium.with_values(0.0, albedo, 0.0)).reshape(-1, 3)[crossing]
        for steps in (24, 48, 96, 1536):
            fog[steps] = renderer.render_pixels(np.stack([np.array(crossing) % W, np.array(crossing) // W], 1),
                                                steps=steps)
    d = np.linalg.norm(LIGHT_P - x[crossing], axis=1)
    inscatter = fog[24] - bare * np.exp(-sigma_t * (t[crossing] + d))[:, None]
    expected = np.array([inscatter_quad(o[i], w[i], LIGHT_P, sigma_t, albedo, 0.0, t[i], lo, hi,
                                        visible=lambda p: not _occluded(p)) for i in crossing])[:, None] * I
    assert np.max(np.abs(inscatter / expected - 1)) < 0.01
    error = {n: np.sqrt(np.mean((fog[n] - fog[1536]) ** 2)) for n in (24, 48, 96)}
    midpoint = {n: np.sqrt(np.mean([(_equiangular_midpoint(o[i], w[i], sigma_t, albedo, t[i], lo, hi, n) - e) ** 2
                                    for i, e in zip(crossing, expected[:, 0] / I[0])])) * I[0] for n in (24, 48, 96)}
    assert all(error[n] < midpoint[n] / 8 for n in error), (error, midpoint)


def _equiangular_midpoint(o, w, sigma_t, albedo, tb, lo, hi, n):
    """The in-scatter by the midpoint rule in the angle seen from the light, with exact visibility."""
    b = float(np.dot(LIGHT_P - o, w))
    h = float(np.linalg.norm(o + b * w - LIGHT_P))
    a0, a1 = math.atan((0.0 - b) / h), math.atan((tb - b) / h)
    theta = a0 + (np.arange(n) + 0.5) * (a1 - a0) / n
    total = 0.0
    for t in b + h * np.tan(theta):
        x = o + t * w
        if not _occluded(x):
            total += math.exp(-sigma_t * (t + segment_in_box(x, LIGHT_P, lo, hi)))
    return albedo * sigma_t * INV_4PI * total * (a1 - a0) / n / h
