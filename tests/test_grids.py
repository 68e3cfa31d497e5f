"""Density grids: a fog Volume whose `field:density` is an OpenVDBAsset (usdfog/vdb.py reads it with
OpenVDB's own module, bpy's copy, in a child process of $USDFOG_BLENDER_PYTHON).

The grids are written here from a known analytic density; the references integrate that density
(scipy's quad), never the grid the renderer samples.
"""

import math
import os

import numpy as np
import pytest
from scipy.integrate import quad

from usdfog import vdb
from usdfog.usd.read import read_scene

import conftest
from conftest import camera_usda, sphere_light_usda

W, H = 40, 28
INV_4PI = 1.0 / (4.0 * math.pi)
N = 24                                  # voxels a side
LO, HI = np.array([-6.0, -4.0, -14.0]), np.array([6.0, 4.0, -2.0])   # the voxels' box, scene units
CENTRE, SIGMA = np.array([0.5, -0.5, -8.0]), 2.5


def blob(x):
    """The analytic density (per scene unit): a floor and a Gaussian blob, smooth, flat at the box's faces."""
    x = np.asarray(x, dtype=np.float64)
    return 0.05 + 0.25 * np.exp(-np.sum((x - CENTRE) ** 2, axis=-1) / (2 * SIGMA ** 2))


def local_from_index(lo=LO, hi=HI, n=N):
    """Voxel (i, j, k)'s centre at lo + (ijk + 0.5) * size: the voxels fill lo..hi exactly."""
    size = (hi - lo) / n
    m = np.diag([*size, 1.0])
    m[:3, 3] = lo + 0.5 * size
    return m


def write_blob(path, density=blob, n=N, lo=LO, hi=HI, extra=None):
    m = local_from_index(lo, hi, n)
    i = np.arange(n)
    ii, jj, kk = np.meshgrid(i, i, i, indexing="ij")
    centres = np.stack([ii, jj, kk, np.ones_like(ii)], axis=-1) @ m.T
    grids = {"density": (density(centres[..., :3]).astype(np.float32), m), **(extra or {})}
    vdb.write(str(path), grids)
    return path


def grid_fog_usda(albedo=0.8, ambient=0.0, scale=None, file="./cloud.vdb", name="density", extra="", field=""):
    scale_line = f"float usdfog:density:scale = {scale}" if scale is not None else ""
    return f"""
    def Volume "Fog" (prepend apiSchemas = ["FogMediumAPI"]) {{
        float usdfog:albedo = {albedo}
        float usdfog:ambient = {ambient}
        {scale_line}
        {extra}
        rel field:density = </World/Fog/density>
        def OpenVDBAsset "density" {{
            asset filePath = @{file}@
            token fieldName = "{name}"
            {field}
        }}
    }}"""


@pytest.fixture(scope="module")
def blob_vdb(tmp_path_factory):
    return write_blob(tmp_path_factory.mktemp("grid") / "cloud.vdb")


def test_a_grid_is_read_as_a_plain_record(stage_file, tmp_path, blob_vdb):
    """The grid's voxels, its transform and its box come back as written: the record's density at the
    voxel centres is the analytic one (float32), the box is lo..hi under the Volume's transform, and
    the fitted value is usdfog:density:scale (fallback 1: the grid as authored)."""
    os.link(blob_vdb, tmp_path / "cloud.vdb")
    path = stage_file(camera_usda() + sphere_light_usda("Lamp", (0, 0, -3), 10) + grid_fog_usda().replace(
        'def Volume "Fog" (prepend apiSchemas = ["FogMediumAPI"]) {',
        'def Volume "Fog" (prepend apiSchemas = ["FogMediumAPI"]) {\n'
        '        double3 xformOp:translate = (1, 2, 3)\n        uniform token[] xformOpOrder = ["xformOp:translate"]'))
    medium = read_scene(path).medium
    grid = medium.grid
    assert medium.kind == "grid" and medium.extinction == 1.0 and medium.albedo == pytest.approx(0.8)
    assert grid.path == "/World/Fog/density" and grid.name == "density" and grid.index == 0
    assert grid.file == str(tmp_path / "cloud.vdb") and grid.values.dtype == np.float32 and grid.shape == (N, N, N)
    corners = np.array([[*medium.box_min, 1.0], [*medium.box_max, 1.0]]) @ medium.world_from_box.T
    assert np.allclose(corners[:, :3], [LO + (1, 2, 3), HI + (1, 2, 3)], atol=1e-9)
    rng = np.random.default_rng(1)
    points = LO + (HI - LO) * (0.1 + 0.8 * rng.random((200, 3)))
    # trilinear between voxel centres: within the blob's curvature over a voxel (h^2 / 8 |f''|)
    assert np.allclose(medium.density(points + (1, 2, 3)), blob(points), rtol=0.01, atol=1e-4)
    assert medium.density(np.array([[0.0, 0.0, 5.0]]))[0] == 0.0        # outside the voxels


def test_scale_and_field_index(stage_file, tmp_path):
    """usdfog:density:scale scales the grid; fieldIndex picks among grids of one name."""
    write_blob(tmp_path / "cloud.vdb", extra={"temperature": (np.ones((2, 2, 2), np.float32), np.eye(4))})
    path = stage_file(camera_usda() + sphere_light_usda("Lamp", (0, 0, -3), 10)
                      + grid_fog_usda(scale=2.5, field="int fieldIndex = 0"))
    medium = read_scene(path).medium
    assert medium.extinction == 2.5 and medium.grid.shape == (N, N, N)


@pytest.mark.parametrize("case, fog, code, subject, words", [
    ("missing-file", dict(file="./nowhere.vdb"), 3, "nowhere.vdb", "no such file (the OpenVDB file of "
                                                                   "/World/Fog/density.filePath)"),
    ("no-such-grid", dict(name="smoke"), 4, "/World/Fog/density.fieldName",
     'no grid named "smoke" (its grids: "density", "velocity")'),
    ("no-such-index", dict(field="int fieldIndex = 1"), 4, "/World/Fog/density.fieldIndex",
     '1 grid(s) named "density", no fieldIndex 1'),
    ("not-float", dict(name="velocity"), 4, "/World/Fog/density.fieldName",
     'the grid "velocity" holds vec3s values, not a scalar float density'),
    ("extinction-too", dict(extra="float usdfog:extinction = 0.3"), 4, "/World/Fog.usdfog:extinction",
     "does not apply to a density grid's fog"),
    ("multiple", dict(extra='uniform token usdfog:scattering = "multiple"'), 4, "/World/Fog.usdfog:scattering",
     "multiple scattering is not rendered in a density grid's fog"),
    ("negative-scale", dict(scale=-1), 4, "/World/Fog.usdfog:density:scale", "-1 is outside [0, inf]"),
])
def test_a_bad_grid_is_one_line_naming_it(capfd, stage_file, tmp_path, case, fog, code, subject, words):
    """Every grid error is one line naming the field prim and attribute (or the file), exit 3 for a
    file that cannot be read, 4 for the rest, nothing written."""
    from test_cli_errors import Untouched, assert_one_line_error, run
    write_blob(tmp_path / "cloud.vdb", n=4, extra={"velocity": (np.zeros((2, 2, 2, 3), np.float32), np.eye(4))})
    path = stage_file(camera_usda() + grid_fog_usda(**fog) + sphere_light_usda("Lamp", (0, 0, -3), 10))
    out = tmp_path / "out.png"
    guard = Untouched(path, out)
    got, stdout, stderr = run(capfd, "render", path, "-o", out, "--resolution", "8x6")
    assert_one_line_error(got, stdout, stderr, code, subject, words)
    guard.check()


def test_without_a_reader_the_grid_is_refused_as_before(capfd, stage_file, tmp_path, monkeypatch):
    """No OpenVDB reader (no interpreter with bpy's openvdb at $USDFOG_BLENDER_PYTHON): the line of
    before the reader, exit 4 naming the field, with the reason."""
    from test_cli_errors import Untouched, assert_one_line_error, run
    write_blob(tmp_path / "cloud.vdb", n=4)
    monkeypatch.setenv("USDFOG_BLENDER_PYTHON", str(tmp_path / "no-python"))
    path = stage_file(camera_usda() + grid_fog_usda() + sphere_light_usda("Lamp", (0, 0, -3), 10))
    out = tmp_path / "out.png"
    guard = Untouched(path, out)
    got, stdout, stderr = run(capfd, "render", path, "-o", out, "--resolution", "8x6")
    assert_one_line_error(got, stdout, stderr, 4, "/World/Fog.field:density", "/World/Fog/density (OpenVDBAsset)",
                          "density grids are not read", "no OpenVDB reader")
    guard.check()
