"""The quadrature to a tolerance (shaders/frame.glsl): tiles, light batches, the choice of nodes, and
its accuracy against a very fine fixed-step march."""

import dataclasses

import numpy as np

import usdfog.render as render_module
from usdfog.render import DEFAULT_TOLERANCE, Quadrature, Renderer, RenderOptions
from usdfog.usd.read import read_scene

from conftest import camera_usda, fog_usda, quad_usda, sphere_light_usda
from test_trials import scene  # noqa: F401  (the same mixed-light scene)

W, H = 60, 40


def test_tiles_are_bit_identical_to_one_dispatch(scene):
    with Renderer(scene, W, H) as renderer:
        q = Quadrature(panels=4, scan=64)
        whole = renderer.render_frame(q, tile_pixels=W * H).beauty
        assert renderer.last_frame.tiles == 1
        bands = renderer.render_frame(q, tile_pixels=7 * W).beauty          # bands of 7 rows
        pieces = renderer.render_frame(q, tile_pixels=W // 3 + 1).beauty   # pieces of rows
        assert renderer.last_frame.tiles > H
    assert whole.max() > 0
    assert np.array_equal(whole, bands) and np.array_equal(whole, pieces)


def test_the_fixed_step_march_in_tiles_is_bit_identical_to_one_dispatch(scene):
    """`render --steps N` goes in render_frame's tiles (a frame beyond one dispatch's 4,194,240
    pixels renders); a pixel's value does not depend on them."""
    with Renderer(scene, W, H, RenderOptions(steps=16)) as renderer:
        ys, xs = np.mgrid[0:H, 0:W]
        whole = renderer.render_pixels(np.stack([xs.ravel(), ys.ravel()], axis=1)).reshape(H, W, 3)  # one dispatch
        tiled = renderer.render()                                       # W x H fits one tile
        bands = renderer.march_frame(tile_pixels=7 * W)                 # bands of 7 rows
        pieces = renderer.march_frame(tile_pixels=W // 3 + 1)           # pieces of rows
    assert whole.max() > 0
    assert np.array_equal(whole, tiled) and np.array_equal(whole, bands) and np.array_equal(whole, pieces)


def test_light_batches_add_up_to_one_batch(scene, monkeypatch):
    with Renderer(scene, W, H) as renderer:
        q = Quadrature(panels=4, scan=64)
        one = renderer.render_frame(q).beauty
        assert renderer.last_frame.batches == len(set(renderer.light_paths()))   # a batch per kind of light
        most = max(renderer._light_cost(path, q) for path in renderer.light_paths())
        monkeypatch.setattr(render_module.quadrature, "LOOP_BUDGET", most + 1)  # a light per batch
        split = renderer.render_frame(q).beauty
        assert renderer.last_frame.batches == len(scene.lights)
    assert np.allclose(split, one, rtol=1e-6, atol=1e-7 * one.max())


def test_tolerance_render_matches_a_fine_march(scene):
    """At the default tolerance the frame is as close to a 2048-step march as the 400-step one is.
    (2048 is within 5.9e-5 of 4096 here, a quarter of the 400-step march's error of 2.3e-4 and a
    tenth of the 1e-4 floor's 6.8e-4; the tolerance's frame was 1.3e-5 from 4096, 5.7e-5 from 2048.)"""
    with Renderer(scene, W, H, RenderOptions(tolerance=DEFAULT_TOLERANCE)) as renderer:
        fast = renderer.render()
        chosen = renderer.last_frame
        fine = renderer.render(steps=2048)
        default = renderer.render(steps=400)
    assert chosen.change <= DEFAULT_TOLERANCE
    err_fast, err_default = np.abs(fast - fine).max(), np.abs(default - fine).max()
    assert err_fast <= max(err_default, 1e-4 * fine.max()), (err_fast, err_default, chosen)


def test_unshadowed_lights_skip_visibility(stage_file):
    """A floor below the fog box cannot shadow the fog: the light's in-scatter does no visibility
    scan, and the frame is the same as with shadows off."""
    body = (camera_usda(translate=(0, 1, 2)) + fog_usda(0.2, 0.8, 0.0, (-10, 0, -20), (10, 8, 5))
            + sphere_light_usda("Lamp", (0.0, 3.0, -8.0), 300, extra="bool inputs:normalize = 1")
            + quad_usda("Floor", [(-10, -1, -20), (10, -1, -20), (10, -1, 5), (-10, -1, 5)]))
    scene = read_scene(stage_file(body))
    with Renderer(scene, W, H) as on, Renderer(scene, W, H, RenderOptions(shadows=False)) as off:
        q = Quadrature()
        a = on.render_frame(q).beauty
        assert on.last_frame.unshadowed == (0,)
        b = off.render_frame(q).beauty
    assert np.allclose(a, b, rtol=1e-5, atol=1e-6 * b.max())


def test_many_lights_render(stage_file):
    """200 lamps: light batches keep every dispatch under llvmpipe's loop limit, and the frame is
    the sum of the lights' frames."""
    rng = np.random.default_rng(1)
    lamps = "".join(sphere_light_usda(f"Lamp{i}", (rng.uniform(-8, 8), rng.uniform(0, 6), rng.uniform(-18, -2)),
                                      rng.uniform(5, 50), extra="bool inputs:normalize = 1") for i in range(200))
    body = (camera_usda(translate=(0, 1, 2)) + fog_usda(0.1, 0.8, 0.0, (-10, -1, -20), (10, 8, 5)) + lamps
            + quad_usda("Floor", [(-10, -1, -20), (10, -1, -20), (10, -1, 5), (-10, -1, 5)]))
    scene = read_scene(stage_file(body))
    with Renderer(scene, 24, 16) as renderer:
        q = Quadrature()
        parts = renderer.render_frame(q, aovs=True)
        assert renderer.last_frame.batches >= 1
        single = renderer.render_frame_pixels(np.array([[5, 9]]), q)
    total = parts.ambient + parts.fog.sum(axis=0) + parts.surface.sum(axis=0)
    assert np.isfinite(parts.beauty).all() and parts.beauty.min() > 0
    assert np.allclose(total, parts.beauty, rtol=1e-5)
    assert np.allclose(single[0], parts.beauty[9, 5], rtol=1e-5)


def _display(linear):
    """choose_quadrature's display values: sRGB in steps of 1/255, clipped at DISPLAY_CLIP."""
    x = np.clip(linear, 0.0, render_module.DISPLAY_CLIP)
    return 255.0 * np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055)


def _strip(name, centre, along, across, length, width):
    """A flat strip (a quad) `length` along unit `along` and `width` along unit `across`."""
    c, a, b = np.array(centre), np.array(along) * length / 2, np.array(across) * width / 2
    return quad_usda(name, [tuple(round(float(v), 5) for v in p) for p in (c - a - b, c + a - b, c + a + b, c - a + b)])


def test_thin_occluders_are_not_stepped_over(stage_file):
    """A fence of 24 slats 1.5 cm wide, 2.5 m in front of a lamp, turned 0-75 degrees about the
    vertical and leaning 0-30: their shadows in the fog are sheets thinner than a cell of the
    visibility scan, seen nearly edge-on. The frame at the default tolerance stays within it of a
    4096-step march (the scan bounds every texel a cell's image crosses; looking at the cells'
    ends only, it stepped over them)."""
    lamp = np.array([0.0, 2.5, -12.0])
    body = (camera_usda(translate=(0, 1.7, 2), rotate=(4, 0, 0), focal=18)
            + fog_usda(0.08, 0.85, 0.0, (-20, -0.5, -40), (20, 15, 8))
            + sphere_light_usda("Lamp", tuple(lamp), 400, radius=0.1, extra="bool inputs:normalize = 1"))
    for k in range(24):
        turn, lean = np.radians(75.0 * ((k * 7) % 24) / 23), np.radians(30.0 * ((k * 5) % 24) / 23)
        centre = lamp + (-6.0 + 12.0 * k / 23, 1.2 - lamp[1], 2.5)
        body += _strip(f"Slat{k}", centre, (-np.sin(lean), np.cos(lean), 0.0), (np.cos(turn), 0.0, np.sin(turn)), 2.2, 0.015)
    scene = read_scene(stage_file(body))
    with Renderer(scene, W, H, RenderOptions(tolerance=DEFAULT_TOLERANCE)) as renderer:
        fast = renderer.render()
        fine = renderer.render(steps=4096)
    with Renderer(scene, W, H, RenderOptions(shadows=False)) as unshadowed:
        open_fog = unshadowed.render(steps=4096)
    assert np.abs(_display(open_fog) - _display(fine)).max() > 1.0      # the shadows show
    err = np.abs(_display(fast) - _display(fine)).max()
    assert err <= DEFAULT_TOLERANCE, err


def test_progressive_render_ends_on_the_frame_at_the_tolerance(scene):
    """Renderer.progressive (render --preview, the draw page): a coarse frame of one ray per 4 x 4
    pixels first, each block its ray's value by the PREVIEW_STEPS march (a small program, not the
    frame's), then the frame a fresh renderer's render() gives, bit-identical."""
    with Renderer(scene, W, H, RenderOptions(tolerance=DEFAULT_TOLERANCE)) as fresh:
        today = fresh.render()
    with Renderer(scene, W, H, RenderOptions(tolerance=DEFAULT_TOLERANCE)) as renderer:
        frames = list(renderer.progressive(DEFAULT_TOLERANCE))
        assert [f.level for f in frames] == ["coarse", "full"]
        coarse, full = frames
        assert coarse.seconds <= full.seconds and coarse.stats is None
        assert full.stats.tolerance == DEFAULT_TOLERANCE and full.stats.change <= DEFAULT_TOLERANCE
        assert np.array_equal(full.image, today)
        centres = np.array([[x, y] for y in range(2, H, 4) for x in range(2, W, 4)], np.int32)
        ray = renderer.render_pixels(centres, steps=render_module.PREVIEW_STEPS)
    assert coarse.image.shape == full.image.shape
    assert np.array_equal(coarse.image[2::4, 2::4].reshape(-1, 3), ray)
    assert np.array_equal(coarse.image[3::4, 3::4], coarse.image[::4, ::4])   # blocks of one value
    assert np.abs(coarse.image - full.image).max() > 0                       # it is a preview
    # ... close to the frame at its rays: the march's own error (measured: max 1.52, mean 0.038 display steps)
    at_rays = np.abs(_display(ray) - _display(full.image[2::4, 2::4].reshape(-1, 3))).max(axis=1)
    assert at_rays.max() < 3.0 and at_rays.mean() < 0.2, (at_rays.max(), at_rays.mean())
    with Renderer(scene, W + 1, H + 2) as odd:                                # a part block at the edges
        coarse = next(odd.progressive(DEFAULT_TOLERANCE))
        edge = odd.render_pixels(np.array([[W, H + 1]], np.int32), steps=render_module.PREVIEW_STEPS)
    assert coarse.image.shape == (H + 2, W + 1, 3) and np.array_equal(coarse.image[-1, -1], edge[0])


def test_render_preview_writes_the_frame_at_the_tolerance(scene, tmp_path, capfd):
    """`render --preview` writes the coarse frame, then over it the frame `render` writes; with
    --steps it is a usage error naming --preview."""
    from usdfog.cli import main
    from usdfog.images import read_exr

    stage, plain, preview = scene.source, tmp_path / "plain.exr", tmp_path / "preview.exr"
    assert main(["render", str(stage), "-o", str(plain), "--resolution", f"{W}x{H}"]) == 0
    assert main(["render", str(stage), "-o", str(preview), "--resolution", f"{W}x{H}", "--preview"]) == 0
    err = capfd.readouterr().err
    assert "wrote the coarse frame" in err and "wrote the full frame" in err
    assert np.array_equal(read_exr(preview), read_exr(plain))
    assert main(["render", str(stage), "-o", str(tmp_path / "x.exr"), "--preview", "--steps", "8"]) == 2
    err = capfd.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("usdfog: error: ") and "--preview" in err[0]
    assert not (tmp_path / "x.exr").exists()


def test_frames_without_a_scan_allocate_no_scan_buffers(scene):
    """scan.glsl's scratch buffers (edges and undecided cells, 42 MB for a full tile) belong to
    the lights whose visibility is scanned: a frame without shadows, the same frame's lights
    unscanned, never makes them; a shadowed one does, at its dispatch's size."""
    with Renderer(scene, W, H, RenderOptions(shadows=False)) as renderer:
        assert not any(path.scan for path in renderer.light_paths())
        assert renderer.render_frame(Quadrature(panels=4, scan=64)).beauty.max() > 0
        assert renderer._dispatcher.scratch == [None, None]
    with Renderer(scene, W, H) as renderer:
        assert any(path.scan for path in renderer.light_paths())
        renderer.render_frame(Quadrature(panels=4, scan=64))
        edges, pending = renderer._dispatcher.scratch
        assert edges.size == W * H * render_module.MAX_EDGES * 4
        assert pending.size == W * H * render_module.BLOCK * render_module.BLOCK2 * 8


def _floor_distances(n: int) -> np.ndarray:
    """From 2 above a floor, the distance to it through the texel centres of a cube map's -Y face
    of n x n texels (common.glsl's FACE_NEG_Y: forward -Y, right +X, up +Z): 2 |d| / |d_y|."""
    s = (np.arange(n) + 0.5) / n * 2 - 1
    sv, su = np.meshgrid(s, s, indexing="ij")
    return 2 * np.sqrt(1 + su ** 2 + sv ** 2)


def test_shadow_maps_hold_each_texels_distance_to_the_occluder(stage_file):
    """Renderer.shadow_maps (what benchmarks/render_speed.py's reference checks against the frame's):
    a lamp 2 above a 100 x 100 floor sees it through its -Y face at each texel's distance, and
    nothing through its +Y face; 300 lamps share the atlas at a smaller side, their maps the same."""
    path = stage_file(camera_usda(translate=(0, 1, 8)) + fog_usda(0.1, 0.8)
                      + sphere_light_usda("Lamp", (0, 2, 0), 50)
                      + quad_usda("Floor", [(-50, 0, -50), (50, 0, -50), (50, 0, 50), (-50, 0, 50)]))
    scene = read_scene(path)
    with Renderer(scene, 8, 6, RenderOptions(shadow_size=32)) as renderer:
        maps = renderer.shadow_maps(0)
    assert maps.shape == (6, 32, 32)
    assert np.abs(maps[3] / _floor_distances(32) - 1).max() < 1e-5
    assert (maps[2] == np.finfo(np.float32).max).all()
    with Renderer(dataclasses.replace(scene, lights=scene.lights * 300), 8, 6) as crowded:
        n = crowded.shadow_size
        last = crowded.shadow_maps(299)
    assert n < 1024 and last.shape == (6, n, n)
    # its row is 299 faces up the atlas: the rasteriser's float32 rounds there (measured 1.02e-5)
    assert np.abs(last[3] / _floor_distances(n) - 1).max() < 1e-4
    with Renderer(scene, 8, 6, RenderOptions(shadows=False)) as unshadowed:
        assert unshadowed.shadow_maps(0) is None
