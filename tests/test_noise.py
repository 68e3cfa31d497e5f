"""Target noise: the estimate against noise of known level on real renders, the filters it picks,
and a noisy target's fit against the truth."""

import numpy as np
import OpenImageIO as oiio
import pytest

from usdfog import images
from usdfog.patterns import NOISE_GOAL, Sampler, filter_orders

from conftest import HEADER, camera_usda, fog_usda, quad_usda, render, sphere_light_usda


@pytest.fixture(scope="module")
def clean(tmp_path_factory):
    """A display-referred render with glows, fog, a lit floor and a hard-edged box: structure that a
    naive noise estimate (the image's own variation) would count as noise."""
    path = tmp_path_factory.mktemp("noise") / "scene.usda"
    body = (camera_usda(translate=(0, 1, 4)) + fog_usda(0.15, 0.8, 0.05, (-10, -1, -20), (10, 8, 6))
            + sphere_light_usda("Lamp", (-1.0, 1.5, -3.0), 200, color=(1, 0.7, 0.4))
            + sphere_light_usda("Blue", (1.5, 1.0, -5.0), 150, color=(0.4, 0.6, 1.0))
            + quad_usda("Floor", [(-10, -1, -20), (10, -1, -20), (10, -1, 5), (-10, -1, 5)])
            + quad_usda("Wall", [(0.5, -1, -6), (3, -1, -6), (3, 2, -6), (0.5, 2, -6)], color=(0.8, 0.1, 0.1)))
    path.write_text(HEADER + 'def Xform "World" {\n' + body + "\n}\n")
    _, linear = render(path, 240, 160, steps=64)
    return images.display_encode(linear)


def test_a_clean_render_has_no_noise(clean):
    assert images.noise_level(clean) < 0.05 / 255
    assert images.noise_level(np.round(clean * 255) / 255) < 0.3 / 255    # quantisation alone
    # Told the step, the rounding is not noise (0.008/255 measured).
    assert images.noise_level(np.round(clean * 255) / 255, step=1 / 255) < 0.05 / 255


@pytest.mark.parametrize("sigma", [0.5, 1.0, 2.0, 4.0])
def test_noise_of_known_level_is_estimated_within_10_percent(clean, sigma):
    rng = np.random.default_rng(int(sigma * 10))
    noisy = np.clip(clean + rng.normal(0.0, sigma / 255, clean.shape), 0, 1)
    eight_bit = np.round(noisy * 255) / 255
    total = np.hypot(sigma, 1 / np.sqrt(12)) / 255       # with the quantisation's own noise
    assert images.noise_level(noisy) == pytest.approx(sigma / 255, rel=0.1)
    # Quantised, between the added noise and the total (the median counts exact zeros too).
    assert 0.9 * sigma / 255 <= images.noise_level(eight_bit) <= 1.1 * total


@pytest.mark.parametrize("sigma", [0.0, 0.25, 0.5, 1.0, 2.0, 4.0])
def test_an_8_bit_targets_error_is_its_noise_and_rounding_against_the_truth(clean, tmp_path, sigma):
    """An 8-bit PNG of the render with Gaussian noise of `sigma` steps: the error the fit takes for a
    pixel (Target.error) against the file's own error, its values against the clean render's (the
    truth), within 3%; the noise part against `sigma`. Reading the noise without the rounding said
    0.494, 0.988 and 1.977 where these errors were 0.577, 1.041 and 2.021 (issue 19)."""
    rng = np.random.default_rng(100 + int(sigma * 10))
    values = np.round(np.clip(clean + rng.normal(0.0, sigma / 255, clean.shape), 0, 1) * 255).astype(np.uint8)
    path = tmp_path / "noisy.png"
    out = oiio.ImageOutput.create(str(path))
    out.open(str(path), oiio.ImageSpec(values.shape[1], values.shape[0], 3, oiio.UINT8))
    out.write_image(values)
    out.close()
    target = images.read_target(path)
    assert target.step == 1 / 255
    unclipped = ~(values >= 250).any(axis=-1)
    truth = np.sqrt(np.mean((values / 255.0 - clean)[unclipped] ** 2))
    # Without noise the file's rounding error is 0.280/255, where step/sqrt(12) is 0.289/255: the
    # render's values are not quite evenly spread within a step (flat sky).
    assert target.error == pytest.approx(truth, rel=0.04 if sigma == 0 else 0.03)
    assert target.noise == pytest.approx(sigma / 255, rel=0.1, abs=0.05 / 255)


def test_filters_follow_the_noise_and_jpeg():
    assert filter_orders(0.0, jpeg=False) == (0, 0)
    assert filter_orders(NOISE_GOAL, jpeg=False) == (0, 0)
    assert filter_orders(0.0, jpeg=True) == (2, 4)
    luma, chroma = filter_orders(1 / 255, jpeg=False)
    assert luma == chroma and 1 / 255 / np.sqrt(np.pi * luma) <= NOISE_GOAL     # brought to the goal
    assert filter_orders(1 / 255, jpeg=True) == (luma, chroma)
    assert filter_orders(1.0, jpeg=False) == (8, 8)                                # capped


def test_the_filter_brings_white_noise_to_the_goal():
    """The sampled noise of a flat noisy image through the filter the estimate picks."""
    rng = np.random.default_rng(5)
    sigma = 1.5 / 255
    image = 0.5 + rng.normal(0.0, sigma, (300, 300, 3))
    points = rng.uniform(20, 280, (400, 2))
    orders = filter_orders(images.noise_level(image), jpeg=False)
    samples = Sampler.build(points, (300, 300), orders).sample(image)
    bilinear = Sampler.build(points, (300, 300)).sample(image)
    assert np.std(samples) <= NOISE_GOAL * 1.15 < np.std(bilinear)


def test_the_stability_suites_noisy_height_fog_target_has_its_error_as_its_sigma(tmp_path):
    """The stability suite's height-fog-noise seed 8 (1/255 Gaussian noise on its display values,
    written as an 8-bit PNG): the per-pixel sigma the fit takes (Problem.pixel_noise, from
    Target.error) against the file's own error, its values against the truth's render, within 3%.
    With the noise alone (0.988/255 there) the fit's values converged at 3.50 of their sigmas
    (benchmarks/results/stability_height_fog.md, issue 19)."""
    import pathlib
    import sys
    sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "benchmarks"))
    import scenes
    from usdfog.render import Renderer, RenderOptions
    stage, _, truth = scenes.build_case(tmp_path, "height-fog-noise", scenes.FAMILIES["height-fog-noise"], 8)
    with Renderer(truth, scenes.WIDTH, scenes.HEIGHT, RenderOptions(steps=scenes.STEPS)) as renderer:
        display = np.clip(images.display_encode(renderer.render()), 0, 1)
    target = images.read_target(tmp_path / "target.png")
    unclipped = ~target.clipped
    truth_error = float(np.sqrt(np.mean((target.display.astype(np.float64) - display)[unclipped] ** 2)))
    print(f"height-fog-noise seed 8: the file's error {255 * truth_error:.3f}/255, Target.error {255 * target.error:.3f}, "
          f"its noise {255 * target.noise:.3f}, the median's reading {255 * images.noise_level(target.display, target.clipped):.3f}")
    assert target.step == 1 / 255
    assert target.error == pytest.approx(truth_error, rel=0.03), (255 * target.error, 255 * truth_error)
    assert images.noise_level(target.display, target.clipped) < 0.97 * truth_error     # the median's reading
