"""The renderer's parts on their own (usdfog/render/): the light table's layout against
shaders/common.glsl's struct, the shadow analysis and scan.glsl's bounds over atlases made here
with known occluders, the doubling search of the quadrature; and the one dispatcher: the frame and
march paths' checks and their renders agreeing with each other."""

import math
import re
from pathlib import Path

import numpy as np
import pytest

from conftest import camera_usda, fog_usda, quad_usda, sphere_light_usda
from usdfog.errors import RenderError
from usdfog.render import Quadrature, Renderer, RenderOptions
from usdfog.render import lighttable, quadrature, shadows
from usdfog.render.quadrature import OverLoopBudget
from usdfog.render.resources import MOST_PIXELS
from usdfog.scene import Light, Medium
from usdfog.usd.read import read_scene

COMMON = Path(__file__).resolve().parents[1] / "shaders" / "common.glsl"
# std430 (GLSL 4.60, 7.6.2.2): a vec4's and a mat4 column's base alignment is 16 bytes, a vec3's 16
# with 12 bytes of size, a vec2's 8, a scalar's 4; a struct's size rounds up to its largest member's.
STD430 = {"float": (4, 4), "int": (4, 4), "vec2": (8, 8), "vec3": (16, 12), "vec4": (16, 16), "mat4": (16, 64)}


def glsl_struct(text: str, name: str) -> list[tuple[str, int, int]]:
    """(member, byte offset, byte size) of a GLSL struct by std430's rules."""
    body = re.search(rf"struct\s+{name}\s*\{{(.*?)\}};", text, re.S).group(1)
    body = re.sub(r"//[^\n]*", "", body)
    offset, members, largest = 0, [], 4
    for kind, member in re.findall(r"(\w+)\s+(\w+)\s*;", body):
        align, size = STD430[kind]
        offset = -(-offset // align) * align
        members.append((member, offset, size))
        offset += size
        largest = max(largest, align)
    return members + [("<size>", -(-offset // largest) * largest, 0)]


def test_the_light_table_is_common_glsls_struct():
    """lighttable.FIELDS and LIGHT_FLOATS are `struct Light` of common.glsl member by member,
    offsets and size, by std430; and light_table puts a light's values at those offsets."""
    members = glsl_struct(COMMON.read_text(), "Light")
    assert [(m, o, s) for m, o, s in members[:-1]] == [(m, 4 * first, 4 * n) for m, first, n in lighttable.FIELDS]
    assert members[-1][1] == 4 * lighttable.LIGHT_FLOATS
    sun = Light("/Sun", "distant", np.zeros(3), np.array([0.0, -1.0, 0.0]), 0.0, 2.0, 0.0, (1.0, 0.5, 0.25))
    lamp = Light("/Lamp", "sphere", np.array([1.0, 2.0, 3.0]), np.array([0.0, 0.0, -1.0]), 0.25, 4.0, 1.0,
                 (1.0, 1.0, 1.0), shaping=True, cone_angle=30.0, cone_softness=0.2, focus=1.5,
                 focus_tint=(0.1, 0.2, 0.3))
    frame = lighttable.distant_frame(sun, np.zeros(3), 5.0)
    table = lighttable.light_table((lamp, sun), [3, 7], {1: frame})
    assert table.shape == (2, lighttable.LIGHT_FLOATS) and table.dtype == np.float32
    field = {m: (first, n) for m, first, n in lighttable.FIELDS}
    at = lambda i, m: table[i, field[m][0]:field[m][0] + field[m][1]]
    assert np.array_equal(at(0, "position_kind"), np.float32([1, 2, 3, 0]))          # LIGHT_SPHERE 0
    assert np.array_equal(at(0, "axis_radius"), np.float32([0, 0, -1, 0.25]))
    assert np.array_equal(at(0, "intensity_slot"), np.float32([*lamp.radiant_intensity, 3]))
    assert np.allclose(at(0, "shaping"), [math.radians(30.0), 0.2, 1.5, 1.0])
    assert np.allclose(at(0, "focus_tint")[:3], [0.1, 0.2, 0.3]) and at(0, "lobe")[3] == 0.0
    assert at(1, "position_kind")[3] == 1 and at(1, "axis_radius")[3] == np.float32(frame[1])   # half width
    assert at(1, "intensity_slot")[3] == 7
    # a mat4 is column-major in GLSL: column j is the frame's column j
    assert np.array_equal(at(1, "light_from_world").reshape(4, 4).T, frame[0].astype(np.float32))
    assert "const float LOBE_CELL = 1.0;" in COMMON.read_text() and lighttable.LOBE_CELL == 1.0


def _box(lo, hi) -> Medium:
    return Medium("/Fog", 0.1, 0.8, 0.0, np.eye(4), np.array(lo, float), np.array(hi, float))


def _sphere_atlas(n: int, face: int, distance: float) -> tuple[np.ndarray, list]:
    """An atlas of one sphere light's six faces (one row), clear but for `face` at `distance`."""
    atlas = np.full((n, 6 * n), shadows.CLEAR, np.float32)
    atlas[:, face * n:(face + 1) * n] = distance
    return atlas, shadows.atlas_cells([_lamp()])


def _lamp():
    return Light("/Lamp", "sphere", np.zeros(3), np.array([0.0, 0.0, -1.0]), 0.0, 1.0, 0.0, (1.0, 1.0, 1.0))


@pytest.mark.parametrize("face, distance, reaches", [
    (0, 1.5, True),      # +X: an occluder 1.5 from the lamp, in front of the box's face at x = 2
    (0, 10.0, False),    # +X: one beyond where every ray through the face leaves the box (x = 4: at most 6.1)
    (1, 1.5, False),     # -X: rays there never meet the box
])
def test_a_shadow_reaches_the_fog_only_in_front_of_it(face, distance, reaches):
    """shadows.reaching_fog over an atlas made here: a lamp at the origin, a fog box x 2..4 (y, z
    -1..1) on its +X side, and an occluder filling one cube face at one distance."""
    n = 32
    atlas, cells = _sphere_atlas(n, face, distance)
    medium = _box((2, -1, -1), (4, 1, 1))
    assert shadows.reaching_fog(atlas, n, cells, [_lamp()], medium, {}, 5.0) == [reaches]


def test_a_distant_lights_shadow_reaches_the_fog_above_the_occluder():
    """A sun straight down over a fog box 0 < y < 2; its map's depths run along the axis from the
    eye 2 radii above the centre (lighttable.distant_frame): an occluder at y = 3 is in front of the
    fog, one at y = -1 (under the box) is not."""
    sun = Light("/Sun", "distant", np.zeros(3), np.array([0.0, -1.0, 0.0]), 0.0, 1.0, 0.0, (1.0, 1.0, 1.0))
    radius, n = 4.0, 32
    frame = lighttable.distant_frame(sun, np.zeros(3), radius)
    medium = _box((-1, 0, -1), (1, 2, -1 + 2))
    cells = shadows.atlas_cells([sun])
    for y, reaches in ((3.0, True), (-1.0, False)):
        atlas = np.full((n, 6 * n), shadows.CLEAR, np.float32)
        atlas[:, :n] = 2.0 * radius - y          # depth from the eye at y = 2 radius
        assert shadows.reaching_fog(atlas, n, cells, [sun], medium, {0: frame}, radius) == [reaches], y


def test_the_bounds_pyramid_holds_each_blocks_nearest_and_farthest():
    """shadows.bounds_pyramid's levels 0 and 1 against min/max over the texels of the 2 x 2 blocks
    from each block on, untiled from its 8 x 8 tiles; past the padded atlas's edge a block counts
    as clear both ways (FLT_MAX: the bounds stay conservative)."""
    n = 16
    atlas = np.random.default_rng(2).uniform(1.0, 9.0, (n, 6 * n)).astype(np.float32)
    tiled, levels, width = shadows.bounds_pyramid(atlas, n)
    assert levels == 4 and tiled.dtype == np.float32
    packed = tiled.transpose(0, 2, 1, 3, 4).reshape(tiled.shape[0] * 8, width, 2)
    big = np.finfo(np.float32).max
    padded = np.full((-(-n // 16) * 16 + 4, width + 4), big, np.float32)
    padded[:n, :6 * n] = atlas
    for m in (0, 1):
        block, first = 2 << m, width - (width >> m)
        for by, bx in ((0, 0), (1, 3), (2, 5), (16 // block - 1, 0), (0, 6 * n // block - 1)):
            texels = padded[by * block:(by + 2) * block, bx * block:(bx + 2) * block]
            assert packed[by, first + bx, 0] == texels.min() and packed[by, first + bx, 1] == texels.max(), (m, by, bx)


def test_the_faces_of_one_light_and_their_occluded_share():
    """face_maps takes a light's faces out of its row; occluded_share weighs texels by solid angle:
    one face of six, a sixth."""
    n = 8
    atlas, cells = _sphere_atlas(n, 2, 1.0)
    faces = shadows.face_maps(atlas, n, cells[0], "sphere")
    assert faces.shape == (6, n, n) and (faces[2] == 1.0).all() and (faces[[0, 1, 3, 4, 5]] == shadows.CLEAR).all()
    assert shadows.occluded_share(faces, 2.0) == pytest.approx(1 / 6) and shadows.occluded_share(faces, 0.5) == 0.0


def test_the_doubling_search_stops_at_the_tolerance_or_the_loop_budget():
    """quadrature.choose: panels doubled until a doubling changes the shown values by at most the
    tolerance, the doubled count kept; a quadrature over llvmpipe's budget ends the search at the
    finest that ran."""
    shown = lambda q: np.full(3, 100.0 / q.panels)           # changes 50, 25, 12.5, 6.25, ...
    assert quadrature.choose(Quadrature(), shown, 10.0) == (Quadrature(panels=16), 6.25)

    def budget(q):
        if q.panels > 4:
            raise OverLoopBudget("over")
        return shown(q)
    assert quadrature.choose(Quadrature(), budget, 10.0) == (Quadrature(panels=4), 25.0)
    assert quadrature.choose(Quadrature(), lambda q: budget(q) if q.panels < 2 else budget(Quadrature(panels=8)),
                             10.0) == (Quadrature(), math.inf)
    # at most LEVELS - 1 doublings
    assert quadrature.choose(Quadrature(), lambda q: np.full(3, float(q.panels)), 0.0)[0].panels == 2 ** (quadrature.LEVELS - 1)


@pytest.fixture
def scene(stage_file):
    ground = quad_usda("Ground", [(-6, -1.5, -6), (-6, -1.5, 6), (6, -1.5, 6), (6, -1.5, -6)])
    blocker = quad_usda("Blocker", [(-0.6, 0.8, -0.6), (0.6, 0.8, -0.6), (0.6, 0.8, 0.6), (-0.6, 0.8, 0.6)])
    body = (camera_usda(translate=(0, 0.5, 8), focal=28) + ground + blocker
            + sphere_light_usda("Lamp", (0.3, 2.2, 0.2), 300, extra="bool inputs:normalize = 1")
            + fog_usda(0.12, 0.8, 0.02, (-5, -1.5, -5), (5, 3, 5)))
    return read_scene(stage_file(body))


W, H = 24, 16


def test_the_dispatcher_paths_agree(scene):
    """The entry points over the one dispatcher, bit for bit: the march one pixel list at a time or a
    tiled frame; frame.glsl tile by tile or as one list; the scene's medium by default or given;
    and the same pixels again (the pixel buffer reused) render the same."""
    ys, xs = np.mgrid[0:H, 0:W]
    every = np.stack([xs.ravel(), ys.ravel()], axis=1)
    with Renderer(scene, W, H, RenderOptions(steps=16, shadow_size=64)) as r:
        frame = r.march_frame(tile_pixels=5 * W)
        assert frame.max() > 0 and np.array_equal(r.render_pixels(every).reshape(H, W, 3), frame)
        assert np.array_equal(r.render(medium=scene.medium), r.render())
        q = Quadrature(panels=2, scan=r.map_scan())
        tiles = r.render_frame(q, tile_pixels=3 * W).beauty
        assert np.array_equal(r.render_frame_pixels(every, q).reshape(H, W, 3), tiles)
        buffer = r._dispatcher.pixel_buffer
        assert np.array_equal(r.render_frame_pixels(every, q).reshape(H, W, 3), tiles)
        assert r._dispatcher.pixel_buffer is buffer
        # clear air: fog=False is the render without a medium, and differs from the fog's
        clear = r.render(fog=False)
        assert not np.array_equal(clear, frame) and np.array_equal(r.march_frame(fog=False), clear)
        with pytest.raises(ValueError, match="fog=False"):
            r.render(medium=scene.medium, fog=False)


def test_the_dispatcher_checks_pixels_the_same_on_every_path(scene):
    """A pixel outside the image, or more pixels than one dispatch runs, are refused alike by the
    march, the decomposition and frame.glsl's path."""
    with Renderer(scene, W, H, RenderOptions(steps=8, shadow_size=64)) as r:
        q = Quadrature(panels=1, scan=r.map_scan())
        for call in (r.render_pixels, r.decompose, lambda p: r.render_frame_pixels(p, q)):
            with pytest.raises(ValueError, match="^pixel outside the image$"):
                call(np.array([[W, 0]]))
            with pytest.raises(RenderError, match=rf"^{MOST_PIXELS + 64} pixels exceed one dispatch \({MOST_PIXELS}\); "
                                                  "render in tiles$"):
                call(np.zeros((MOST_PIXELS + 64, 2), np.int32))


def test_frame_batches_group_lights_by_path_under_the_loop_budget(monkeypatch):
    """quadrature.frame_batches: a batch per LightPath in order of first appearance (lights in scene
    order), culled lights in none, split under llvmpipe's budget and at 64 lights with AOVs; a path
    whose one light is over the budget is refused with the stage's name."""
    a, b = quadrature.LightPath(0, False, False, False), quadrature.LightPath(1, False, False, False)
    q = Quadrature()
    batches = lambda paths, **kw: quadrature.frame_batches(paths, q, 64, None, **{"aovs": False, **kw})
    assert batches([a, b, a, a], loop_limited=False) == [(a, [0, 2, 3]), (b, [1])]
    assert batches([a, b, a, a], loop_limited=False, culled={2}) == [(a, [0, 3]), (b, [1])]
    assert [len(m) for _, m in batches([a] * 70, loop_limited=False, aovs=True)] == [64, 6]
    cost = a.cost(q, 64, None)
    assert cost == q.loop_iterations(False)             # no scan, no grid: the panels alone
    monkeypatch.setattr(quadrature, "LOOP_BUDGET", 2 * cost + 1)
    assert batches([a, b, a, a]) == [(a, [0, 2]), (a, [3]), (b, [1])]
    monkeypatch.setattr(quadrature, "LOOP_BUDGET", cost)
    with pytest.raises(OverLoopBudget, match="^" + re.escape(f"/stage.usda: {q.describe()} needs {cost} loop iterations "
                                                             "per light, over llvmpipe's 65535; use a larger tolerance") + "$"):
        batches([a], source="/stage.usda")
