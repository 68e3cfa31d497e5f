"""Mitsuba 3 (usdfog.pathtrace) against usdfog's GL ray caster and closed forms.

Two independent renderers of the same plain Scene: where the models agree (single scattering,
delta lights, diffuse surfaces) the images must agree to within Monte Carlo noise, pixel for
pixel. usdfog samples each pixel at its centre, Mitsuba's box filter averages over the pixel, so
the usdfog references are rendered supersampled and box-averaged onto the same grid.
"""

import dataclasses
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.ndimage import maximum_filter, uniform_filter

from usdfog import camera as cam
from usdfog import pathtrace
from usdfog.errors import RenderError, SceneError
from usdfog.render import Renderer, RenderOptions
from usdfog.usd.read import read_scene

from conftest import (camera_usda, fog_usda, ground_slab_scenes, pixel_rays, quad_usda, sphere_light_usda,
                      spot_light_usda)
from test_render_physics import DISTANT

KD = np.array([0.5, 0.4, 0.3])
GROUND = quad_usda("Ground", [(-5, 0, -5), (5, 0, -5), (5, 0, 5), (-5, 0, 5)], color=(0.5, 0.4, 0.3))
CAMERA = dict(translate=(0, 3, 4), rotate=(-40, 0, 0))
FOG_LO, FOG_HI = (-10, -1, -10), (10, 10, 10)
# Above and behind the top of the frame: rays that pass close to a point light are where free-flight
# sampling is noisiest (usdfog's equiangular march is not), so the light stays out of view.
LAMP_P = (1.0, 4.0, 0.0)
LAMP = sphere_light_usda("Lamp", LAMP_P, 400, extra="bool inputs:normalize = 1")
W, H = 64, 48          # 4:3 on a 3:2 aperture: expandAperture conforms the height


def _fog_scene(stage_file, extinction=0.1, albedo=0.8):
    return read_scene(stage_file(camera_usda(**CAMERA) + GROUND + LAMP
                                 + fog_usda(extinction, albedo, 0.0, FOG_LO, FOG_HI)))


def _usdfog(scene, width, height, factor, steps):
    """usdfog's render at factor x the resolution, box-averaged onto width x height; and the fine image."""
    with Renderer(scene, width * factor, height * factor, RenderOptions(steps=steps)) as renderer:
        fine = renderer.render()
    return fine.reshape(height, factor, width, factor, 3).mean(axis=(1, 3)), fine


def _blocks(image, size):
    h, w = image.shape[:2]
    return image.reshape(h // size, size, w // size, size, -1).mean(axis=(1, 3))


def _single_scattering_agreement(label, scene, width, height, spp, steps, seeds, factor=4):
    """Two Mitsuba renders at SINGLE_SCATTER_DEPTH against usdfog `factor` x supersampled: RMS and
    tail of the per-pixel z-scores, relative errors of the channel means and of the 8x8-pixel blocks,
    the median relative noise; printed under `label`."""
    ref, _ = _usdfog(scene, width, height, factor, steps)
    a, b = (pathtrace.render(scene, width, height, spp=spp, max_depth=pathtrace.SINGLE_SCATTER_DEPTH, seed=s)
            for s in seeds)
    assert a.shape == (height, width, 3) and a.dtype == np.float32
    m = (a + b) / 2
    # ((a - b) / 2)^2 estimates the variance of m per pixel; pooled over 3x3 pixels (9 squares),
    # the RMS of z against pure noise is sqrt(9/7) = 1.13 (9 times the mean of 1/chi^2_9). 0.5% of
    # usdfog's own quadrature and supersampling error is added in quadrature.
    var = uniform_filter(((a - b) / 2) ** 2, size=(3, 3, 1), mode="nearest")
    z = (m - ref) / np.sqrt(var + (5e-3 * ref) ** 2)
    rms_z, beyond = float(np.sqrt(np.mean(z ** 2))), float(np.mean(np.abs(z) > 4))
    means, blocks = m.mean(axis=(0, 1)) / ref.mean(axis=(0, 1)) - 1, _blocks(m, 8) / _blocks(ref, 8) - 1
    noise = float(np.median(np.sqrt(var) / ref))
    print(f"{label}: RMS z {rms_z:.3f}, |z| > 4 at {beyond:.2%}, means {means}, "
          f"worst 8x8 block {np.abs(blocks).max():.4f}, median noise {noise:.4f}")
    return rms_z, beyond, means, blocks, noise


def test_single_scattering_matches_usdfog(stage_file):
    """Camera inside a fog box, a point light, a diffuse ground: camera, pixel grid, light units,
    medium, in-scatter and both transmittances at once."""
    scene = _fog_scene(stage_file)
    assert scene.lights[0].radiant_intensity == pytest.approx([100.0] * 3)  # normalize: 400 / 4
    assert pathtrace.scene_dict(scene, W, H)["sensor"]["medium"] == {"type": "ref", "id": "fog"}
    rms_z, beyond, means, blocks, noise = _single_scattering_agreement("single scattering",
                                                                       scene, W, H, 256, 200, (1, 2))
    # At these 512 samples the noise is about 3.8% of a pixel (median). Measured over seeds: RMS z
    # 1.12-1.16, under 0.5% of the pixels beyond 4, whole-image means within 0.12%, 8x8-pixel blocks
    # within 1.9% (a block's noise is about 0.5%).
    assert np.abs(means).max() < 0.005      # ~7 sigma of the whole-image mean
    assert np.abs(blocks).max() < 0.04
    assert rms_z < 1.3
    assert beyond < 0.01


def test_distant_light_in_fog_matches_usdfog(stage_file):
    """A DistantLight through the fog box: its irradiance in the fog, attenuated along the axis to
    the box's side, single-scattered towards the camera, and the lit ground behind the fog."""
    sun = DISTANT.replace("(-60, 0, 0)", "(-60, 20, 0)")    # the sun of test_render_physics, turned
    scene = read_scene(stage_file(camera_usda(**CAMERA) + GROUND + sun + fog_usda(0.15, 0.9, 0.0, FOG_LO, FOG_HI)))
    rms_z, beyond, means, blocks, noise = _single_scattering_agreement("distant light in fog",
                                                                       scene, 48, 32, 512, 100, (7, 8))
    # Noise about 6% of a pixel (median) at 1024 samples; measured: means within 0.1%, blocks 1.6%.
    assert np.abs(means).max() < 0.01
    assert np.abs(blocks).max() < 0.04
    assert rms_z < 1.3
    assert beyond < 0.01


def test_area_lights_and_the_dome_match_usdfog(stage_file):
    """A RectLight and a DiskLight facing the ground in fog, a CylinderLight, and a uniform DomeLight:
    Mitsuba's rectangle, disk, cylinder and constant emitters against usdfog's cells and directions
    (usdfog/emitters.py).
    The lights sit above the frame (Mitsuba would show their surfaces, usdfog does not)."""
    from test_area_lights import dome_usda, light_usda
    lights = (light_usda("RectLight", (-1.0, 3.2, 0.0), width=2, height=1, intensity=30)
              + light_usda("DiskLight", (1.5, 3.0, 1.0), radius=0.6, intensity=20).replace('"Light"', '"Disk"')
              + light_usda("CylinderLight", (0.0, 3.4, 2.0), rotate="(0, 30, 0)", radius=0.1, length=2,
                           intensity=20).replace('"Light"', '"Tube"')
              + dome_usda(0.2))
    scene = read_scene(stage_file(camera_usda(**CAMERA) + GROUND + lights + fog_usda(0.1, 0.8, 0.0, FOG_LO, FOG_HI)))
    assert [l.kind for l in scene.lights] == ["rect", "disk", "cylinder", "dome"]
    # 2x supersampled, not 4x: this scene's emitters (three area lights' cells, the dome's 64
    # directions) made usdfog's fixed-step march at 4x the slowest step of the suite (336 s on the
    # loaded machine, 79 s at 2x, Mitsuba's render 4 s); the checks below are on whole-image means
    # and 8x8-pixel blocks, which a 2x2 box already resolves. 32 steps, not 100: usdfog's image at 32
    # is within 0.01% of its image at 100 in the means and 0.03% in every block (measured), against
    # the 1.5% and 4% asserted, at a third of the march.
    rms_z, beyond, means, blocks, noise = _single_scattering_agreement("area lights and dome in fog",
                                                                       scene, 48, 32, 256, 32, (3, 4), factor=2)
    # usdfog's cells and 64 directions are approximations (test_area_lights.py measures them
    # against the integrals): the whole image within 1.5%, blocks within 4%.
    assert np.abs(means).max() < 0.015
    assert np.abs(blocks).max() < 0.04


def test_absorbing_fog_dims_surfaces_by_both_transmittances(stage_file):
    """Albedo 0: the ground alone, exp(-sigma_t (t + d)) kd/pi I cos/d^2, through the fog on the view
    path and on the shadow ray (volpath keeps the fog as the medium at the opaque ground)."""
    sigma_t = 0.1
    scene = _fog_scene(stage_file, extinction=sigma_t, albedo=0.0)
    f = 4
    ref, fine = _usdfog(scene, W, H, f, 16)
    m = pathtrace.render(scene, W, H, spp=256, max_depth=pathtrace.SINGLE_SCATTER_DEPTH, seed=3)
    # The closed form at the same 4x4 sub-pixel centres, box-averaged.
    o, w = pixel_rays(scene, W * f, H * f)
    t = -o[:, 1] / w[:, 1]
    x = o + t[:, None] * w
    on_ground = (t > 0) & (np.abs(x[:, 0]) < 5) & (np.abs(x[:, 2]) < 5)
    to_light = np.asarray(LAMP_P) - x
    d = np.linalg.norm(to_light, axis=1)
    surface = np.where(on_ground, to_light[:, 1] / d ** 3, 0.0)[:, None] * KD / math.pi * 100.0
    views, lights = np.exp(-sigma_t * t)[:, None], np.exp(-sigma_t * d)[:, None]

    def pixels(values):
        return values.reshape(H, f, W, f, 3).mean(axis=(1, 3))
    expected = pixels(surface * views * lights)
    inside = pixels(np.repeat(on_ground[:, None], 3, axis=1).astype(float))[..., 0] == 1
    assert inside.sum() > 1500
    assert np.abs(ref[inside] / expected[inside] - 1).max() < 0.005          # usdfog itself
    dark = maximum_filter(fine.reshape(H, f, W, f, 3).max(axis=(1, 3, 4)), size=3) == 0
    assert dark.sum() > 300 and np.all(m[dark] == 0)        # no in-scatter, off the ground
    # Per pixel the transmittances are estimated by free-flight sampling (about 8% noise per pixel
    # here), so compare over all ground pixels (~0.2%) and 8x8 blocks of them (~1%).
    ratio = m[inside].mean(axis=0) / expected[inside].mean(axis=0) - 1
    full = _blocks(inside[..., None].astype(float), 8)[..., 0] == 1          # 8x8 blocks all on the ground
    blocks = _blocks(m, 8)[full] / _blocks(expected, 8)[full]
    print(f"absorbing fog: ground mean ratio - 1 = {ratio}, worst 8x8 block {np.abs(blocks - 1).max():.4f}")
    assert np.abs(ratio).max() < 0.02
    assert full.sum() >= 10 and np.abs(blocks - 1).max() < 0.06
    # The test can tell: without the shadow ray's transmittance, or the view ray's, it would be off.
    for wrong in (surface * views, surface * lights):
        assert m[inside].mean() / pixels(wrong)[inside].mean() < 0.8


def _distant_scene(stage_file, projection):
    sun = DISTANT
    if projection == "perspective":
        camera = camera_usda(**CAMERA)
        extra = "float horizontalApertureOffset = 4\n    float verticalApertureOffset = -3"
    else:
        camera = camera_usda(**CAMERA, aperture=(160, 100))
        extra = ('token projection = "orthographic"\n    float horizontalApertureOffset = 20\n'
                 '    float verticalApertureOffset = -10')
    camera = camera.replace('def Camera "Camera" {', 'def Camera "Camera" {\n    ' + extra, 1)
    return read_scene(stage_file(camera + GROUND + sun))


def _shifted(mask, dx, dy):
    """mask moved by (dx, dy) samples, edges repeated."""
    pad = np.pad(mask, ((abs(dy),) * 2, (abs(dx),) * 2), mode="edge")
    return pad[abs(dy) - dy:abs(dy) - dy + mask.shape[0], abs(dx) - dx:abs(dx) - dx + mask.shape[1]]


@pytest.mark.parametrize("projection,size", [("perspective", (48, 36)), ("orthographic", (48, 32))])
def test_distant_light_on_a_plane_and_the_pixel_grid(stage_file, projection, size):
    """E kd/pi cos on the plane inside its outline, and the outline itself on usdfog's pixel grid:
    aperture offsets, conforming, both projections."""
    scene = _distant_scene(stage_file, projection)
    camera = scene.camera
    assert camera.projection == projection and camera.horizontal_aperture_offset != 0
    width, height = size
    f = 8
    ref, fine = _usdfog(scene, width, height, f, 8)
    m = pathtrace.render(scene, width, height, spp=256, max_depth=pathtrace.SINGLE_SCATTER_DEPTH, seed=0)
    E = 3 * np.array([1.0, 0.9, 0.8])
    expected = E * math.sin(math.radians(60)) * KD / math.pi
    lit = (fine.sum(axis=2) > 0).astype(float)

    def coverage(mask):
        return mask.reshape(height, f, width, f).mean(axis=(1, 3))
    cover = coverage(lit)
    inside, edge = cover == 1, (cover > 0) & (cover < 1)
    assert inside.sum() > 400 and edge.sum() > 30
    worst_m = float(np.abs(m[inside] / expected - 1).max())
    worst_ref = float(np.abs(ref[inside] / expected - 1).max())
    assert worst_m < 1e-4 and worst_ref < 1e-4      # both exact up to float rounding (~1e-6)
    assert np.all(m[maximum_filter(cover, size=3) == 0] == 0)   # off the ground, clear of its outline
    # On the outline the pixel is the ground's radiance times the covered fraction. Mitsuba's
    # fraction has binomial noise, at most 1/32 at 256 samples, and usdfog's 8x8 sub-samples
    # resolve it to a few 1/64: measured 0.03-0.05 on average. The same outline moved by a quarter
    # of a pixel (2 sub-samples) in x or y is 2-7x further off.
    fraction = m.mean(axis=2) / expected.mean()
    aligned = float(np.abs(fraction - cover)[edge].mean())
    shifted = []
    for dx, dy in ((2, 0), (-2, 0), (0, 2), (0, -2)):
        moved = coverage(_shifted(lit, dx, dy))
        near = edge | ((moved > 0) & (moved < 1))
        shifted.append(float(np.abs(fraction - moved)[near].mean()))
    print(f"distant light, {projection}: interior worst {worst_m:.1e} (usdfog {worst_ref:.1e}); outline "
          f"{aligned:.4f} vs quarter-pixel shifts {np.round(shifted, 4)}")
    assert aligned < 0.06
    assert aligned < 0.6 * min(shifted)


def test_spot_cone_maps_cutoff_and_full_beam(stage_file):
    """ShapingAPI -> spot: full strength inside cone*(1 - softness), dark outside the cone, and within
    the linear-vs-smoothstep difference (0.096 of full strength) on the ramp."""
    angle, softness = 35.0, 0.4
    light = spot_light_usda("Spot", (0.3, 2.0, -0.5), 400, (-90, 0, 0), {"cone:angle": 35, "cone:softness": 0.4})
    scene = read_scene(stage_file(camera_usda(**CAMERA) + GROUND + light))
    assert scene.lights[0].shaping
    spot = pathtrace.scene_dict(scene, W, H)["light_0"]
    assert spot["type"] == "spot" and spot["cutoff_angle"] == 35 and spot["beam_width"] == pytest.approx(21)
    ref, _ = _usdfog(scene, W, H, 4, 8)
    m = pathtrace.render(scene, W, H, spp=256, max_depth=pathtrace.SINGLE_SCATTER_DEPTH, seed=0)
    # The angle off the spot's axis at each pixel's four corners: a pixel spans a few degrees.
    ys, xs = np.mgrid[0:H + 1, 0:W + 1]
    corners = np.stack([xs.ravel(), ys.ravel()], axis=1).astype(float)
    o, w = cam.primary_rays(scene.camera, W, H, corners)
    t = -o[:, 1] / w[:, 1]
    x = o + t[:, None] * w
    to_x = x - scene.lights[0].position
    theta = np.degrees(np.arccos(np.clip(-to_x[:, 1] / np.linalg.norm(to_x, axis=1), -1, 1)))
    on = ((t > 0) & (np.abs(x[:, 0]) < 5) & (np.abs(x[:, 2]) < 5)).reshape(H + 1, W + 1)
    theta = theta.reshape(H + 1, W + 1)

    def over_corners(a, op):
        return op(op(a[:-1, :-1], a[1:, :-1]), op(a[:-1, 1:], a[1:, 1:])).ravel()
    on_ground = over_corners(on, np.logical_and)
    lo, hi = over_corners(theta, np.minimum), over_corners(theta, np.maximum)
    centre = x.reshape(H + 1, W + 1, 3)
    centre = (centre[:-1, :-1] + centre[1:, 1:]).reshape(-1, 3) / 2
    to_c = centre - scene.lights[0].position
    d = np.linalg.norm(to_c, axis=1)
    unshaped = (-to_c[:, 1] / d ** 3)[:, None] * KD / math.pi * scene.lights[0].radiant_intensity
    m, ref = m.reshape(-1, 3), ref.reshape(-1, 3)
    core = on_ground & (hi < angle * (1 - softness) - 0.5)
    dark = on_ground & (lo > angle + 0.5)
    ramp = on_ground & ~core & ~dark
    assert core.sum() > 20 and dark.sum() > 200 and ramp.sum() > 30
    # The core's radiance varies by several % across a pixel near the lamp, which 256 random samples
    # per pixel integrate to a few 0.1%.
    assert np.abs(m[core] / ref[core] - 1).max() < 0.01
    assert np.all(m[dark] == 0) and np.all(ref[dark] == 0)
    ramp_error = np.abs(m[ramp] - ref[ramp]) / unshaped[ramp]
    print(f"spot: core worst {np.abs(m[core] / ref[core] - 1).max():.4f}, ramp worst {ramp_error.max():.3f} "
          "of full strength")
    # 0.096 at most between the two ramps, plus the noise of sampling a steep ramp across a pixel.
    assert ramp_error.max() < 0.12


def test_multiple_scattering_adds_light(stage_file):
    """More depth, more light: the orders beyond the first add a plausible share everywhere."""
    scene = _fog_scene(stage_file)
    w, h = 32, 24
    assert np.all(pathtrace.render(scene, w, h, spp=4, max_depth=1) == 0)  # depth 1: visible emitters only
    single = pathtrace.render(scene, w, h, spp=256, max_depth=pathtrace.SINGLE_SCATTER_DEPTH, seed=4)
    double = pathtrace.render(scene, w, h, spp=256, max_depth=3, seed=5)
    full = pathtrace.render(scene, w, h, spp=256, max_depth=64, seed=6)
    gain, second = full.mean() / single.mean(), double.mean() / single.mean()
    blocks = _blocks(full, 8) / _blocks(single, 8)
    print(f"multiple scattering: depth 3 / depth 2 = {second:.3f}, depth 64 / depth 2 = {gain:.3f}, "
          f"8x8 blocks {blocks.min():.3f}-{blocks.max():.3f}")
    # The fog's albedo is 0.8 over an optical size of about 1 (sigma_t 0.1, a 20-unit box, the
    # camera and lamp inside) and the ground reflects 0.3-0.5, so each further order brings back
    # well under half of the one before it (measured: the second order adds 46% to the first, all
    # later ones together 33%, about 0.4 per order); and as no scattering keeps more than 80% of
    # the energy, all orders together carry at most 1/(1 - 0.8) = 5 times the first's.
    assert 1.0 < second < gain
    assert gain - second < second - 1.0
    assert 1.15 < gain < 2.5
    assert blocks.min() > 1.05


def test_a_ground_on_the_fog_box_face_keeps_the_fog_in_its_bounces(stage_file):
    """A diffuse ground (kd 0.6) lit through a fog slab whose bottom face it lies on, against the same
    slab with its bottom 0.5 below the ground (fog there is under an opaque ground: unseen, unlit),
    both with every bounce (max_depth 64): the same image. A fog cube whose face coincided with the
    ground lost the fog from the ground's bounces: 13.5% dark (0.600 against 0.694)."""
    means = [np.mean([pathtrace.render(scene, 24, 16, spp=1024, max_depth=64, seed=s).mean() for s in range(2)])
             for scene in ground_slab_scenes(stage_file)]
    print(f"the ground on the box's face: {means[0]:.5f}, the box's face below it: {means[1]:.5f}")
    assert means[0] == pytest.approx(means[1], rel=0.01)


def test_scene_dict_media_ambient_and_refusals(stage_file):
    scene = _fog_scene(stage_file)
    moved = scene.camera.world_from_camera.copy()
    moved[:3, 3] = (0, 3, 14)                                        # behind the box's +Z face
    outside = dataclasses.replace(scene, camera=dataclasses.replace(scene.camera, world_from_camera=moved))
    assert "medium" not in pathtrace.scene_dict(outside, 8, 6)["sensor"]
    assert pathtrace.scene_dict(scene, 8, 6)["fog_box"]["interior"] == {"type": "ref", "id": "fog"}
    assert "environment" not in pathtrace.scene_dict(dataclasses.replace(
        scene, medium=scene.medium.with_values(0.1, 0.8, 0.3)), 8, 6)
    # ambient=True: L_m as a uniform environment; through fog of zero extinction it is seen as is.
    import mitsuba as mi
    glow = dataclasses.replace(scene, lights=(), meshes=(), medium=scene.medium.with_values(0.0, 0.8, 0.3))
    image = np.array(mi.render(mi.load_dict(pathtrace.scene_dict(glow, 8, 6, spp=4, ambient=True)), spp=4))
    assert np.allclose(image, 0.3, rtol=1e-6)
    with pytest.raises(SceneError, match="non-square pixels"):
        pathtrace.render(dataclasses.replace(scene, camera=dataclasses.replace(
            scene.camera, conform_policy="adjustPixelAspectRatio")), 8, 8)
    bright = dataclasses.replace(scene.meshes[0].material, kd=(0.9, 0.9, 0.9), ks=(0.3, 0.3, 0.3))
    with pytest.raises(SceneError, match="energy-conserving"):
        pathtrace.scene_dict(dataclasses.replace(
            scene, meshes=(dataclasses.replace(scene.meshes[0], material=bright),)), 8, 6)


def test_unknown_variant_is_reported(stage_file, monkeypatch):
    scene = _fog_scene(stage_file)
    monkeypatch.setenv(pathtrace.VARIANT_ENV, "no_such_variant")
    with pytest.raises(RenderError, match="no_such_variant.*USDFOG_MITSUBA_VARIANT.*scalar_rgb"):
        pathtrace.render(scene, 8, 6, spp=1)


MISSING_MITSUBA = """
import sys
sys.modules["mitsuba"] = None          # what Python does for a package that is not installed
import numpy as np
from usdfog import camera as cam
from usdfog import pathtrace
from usdfog.errors import RenderError
from usdfog.scene import Camera, Scene
assert not pathtrace.available()
scene = Scene("inline", None, Camera("/Cam", np.eye(4), "perspective", 20.0, 36.0, 24.0), (), (), None)
for call in (pathtrace.render, pathtrace.scene_dict):
    try:
        call(scene, 4, 3)
    except RenderError as exc:
        print(f"{type(exc).__name__} {exc.exit_code}: {exc}")
    else:
        raise SystemExit("no error")
assert "pxr" not in sys.modules, "usdfog.pathtrace must not import pxr"
"""


def test_missing_mitsuba_says_how_to_install_it():
    root = Path(__file__).resolve().parents[1]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(root), os.environ.get("PYTHONPATH")])))
    done = subprocess.run([sys.executable, "-c", MISSING_MITSUBA], capture_output=True, text=True, env=env,
                          cwd=root, timeout=60)
    assert done.returncode == 0, done.stderr
    line = "RenderError 6: path tracing needs Mitsuba 3: pip install 'usdfog[pathtrace]'"
    assert done.stdout.splitlines() == [line, line]
