"""Density grids: a fog Volume whose `field:density` is an OpenVDBAsset (usdfog/vdb.py reads it with
OpenVDB's own module, bpy's copy, in a child process of $USDFOG_BLENDER_PYTHON).

The grids are written here from a known analytic density; the references integrate that density
(scipy's quad), never the grid the renderer samples.
"""

import dataclasses
import math
import os

import numpy as np
import pytest
from scipy.integrate import fixed_quad, quad

from usdfog import vdb
from usdfog.usd.read import read_scene

import conftest
from conftest import camera_usda, pixel_rays, quad_usda, sphere_light_usda

W, H = 40, 28
INV_4PI = 1.0 / (4.0 * math.pi)
N = 24                                  # voxels a side
LO, HI = np.array([-6.0, -5.0, -14.0]), np.array([6.0, 5.0, -2.0])   # the voxels' box, scene units
CENTRE, SIGMA = np.array([0.5, -0.5, -8.0]), 2.0


def blob(x):
    """A smooth analytic density (per scene unit): a floor and a Gaussian blob."""
    x = np.asarray(x, dtype=np.float64)
    return 0.05 + 0.25 * np.exp(-np.sum((x - CENTRE) ** 2, axis=-1) / (2 * SIGMA ** 2))


C_LO, C_HI = LO + (HI - LO) / (2 * N), HI - (HI - LO) / (2 * N)     # the outermost voxel centres


def ramp(x):
    """A multilinear density in the voxel centres' box, constant beyond it (in the outer half voxels):
    a function the trilinear grid reproduces exactly, so what is left is the renderer's own error."""
    u = np.clip((np.asarray(x, dtype=np.float64) - C_LO) / (C_HI - C_LO), 0.0, 1.0)
    return 0.05 + 0.25 * u[..., 0] * (1.0 - u[..., 1]) + 0.1 * u[..., 2]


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
def ramp_vdb(tmp_path_factory):
    return write_blob(tmp_path_factory.mktemp("grid") / "cloud.vdb", density=ramp)


def test_a_grid_is_read_as_a_plain_record(stage_file, tmp_path, ramp_vdb):
    """The grid's voxels, its transform and its box come back as written: the record's density is the
    multilinear ramp the voxels sample (float32; trilinear interpolation holds it exactly), the box is
    lo..hi under the Volume's transform, and the fitted value is usdfog:density:scale (fallback 1:
    the grid as authored)."""
    os.link(ramp_vdb, tmp_path / "cloud.vdb")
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
    points = LO + (HI - LO) * rng.random((200, 3))
    assert np.allclose(medium.density(points + (1, 2, 3)), ramp(points), rtol=1e-6, atol=0)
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


# -- rendering: the grid against the analytic medium's integrals ------------------------------------------

SCALE, ALBEDO, AMBIENT = 2.0, 0.8, 0.04
LAMP = np.array([1.0, 1.0, -7.0])
KD = np.array([0.5, 0.4, 0.3])
GROUND_Y = -4.0
DENSITIES = {"ramp": ramp, "blob": blob}


def _slab(o, w, lo=LO, hi=HI):
    """The ray o + t w's interval inside the box lo..hi (t0 > t1: it misses), an independent slab test."""
    with np.errstate(divide="ignore", invalid="ignore"):
        a, b = (lo - o) / w, (hi - o) / w
    return max(np.minimum(a, b).max(), 0.0), np.maximum(a, b).min()


def _kinks(a, b):
    """The fractions s in (0, 1) where a -> b crosses a face of the voxel centres' box (ramp's kinks)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.concatenate([(C_LO - a) / (b - a), (C_HI - a) / (b - a)])
    return np.sort(s[np.isfinite(s) & (s > 0) & (s < 1)])


def _depth(density, a, b):
    """The analytic medium's optical depth along a -> b (both in the box): SCALE times the integral
    of `density`, 48-node Gauss-Legendre on each piece between ramp's kinks (a polynomial there, so
    exact; the blob is analytic, converged far below the tolerance)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    length = float(np.linalg.norm(b - a))
    if length == 0.0:
        return 0.0
    cuts = [0.0, *_kinks(a, b), 1.0]
    f = lambda s: density(a[None, :] + s[:, None] * (b - a)[None, :])
    return SCALE * length * sum(fixed_quad(f, s0, s1, n=48)[0] for s0, s1 in zip(cuts, cuts[1:]))


def _body(vdb_path):
    import textwrap
    return textwrap.indent(textwrap.dedent(
        camera_usda()
        + quad_usda("Ground", [(-6, GROUND_Y, -14), (6, GROUND_Y, -14), (6, GROUND_Y, -2), (-6, GROUND_Y, -2)],
                    color=tuple(map(float, KD)))
        + grid_fog_usda(ALBEDO, AMBIENT, SCALE, file=str(vdb_path))
        + sphere_light_usda("Lamp", tuple(LAMP), 600, extra="bool inputs:normalize = 1")), "    ")


@pytest.fixture(scope="module", params=list(DENSITIES))
def reference(request, tmp_path_factory):
    """A stage whose grid samples `density` at its voxel centres, and the analytic medium's radiance
    and view transmittance at every 11th pixel (scipy's quad over the view ray, the optical depths by
    _depth): in-scatter sigma_s(x) f I exp(-tau_view - tau_light) / d^2, the ground's
    kd / pi I cos / d^2 exp(-tau), and rho L_m (1 - exp(-tau_view))."""
    density = DENSITIES[request.param]
    folder = tmp_path_factory.mktemp(request.param)
    vdb_path = write_blob(folder / "cloud.vdb", density=density)
    path = folder / "scene.usda"
    path.write_text(conftest.HEADER + 'def Xform "World" {\n' + _body(vdb_path) + "\n}\n")
    scene = read_scene(path)
    light = scene.lights[0]
    o, w = pixel_rays(scene, W, H)
    rows = []
    for i in range(0, len(o), 11):
        ta, tb = _slab(o[i], w[i])
        t_hit = (GROUND_Y - o[i, 1]) / w[i, 1] if w[i, 1] < 0 else math.inf
        x_hit = o[i] + t_hit * w[i]
        on_ground = math.isfinite(t_hit) and abs(x_hit[0]) < 6 and -14 < x_hit[2] < -2
        if on_ground:
            tb = min(tb, t_hit)
        b = float(np.dot(LAMP - o[i], w[i]))
        if tb <= ta or np.linalg.norm(o[i] + b * w[i] - LAMP) < 0.3:
            continue
        x_a, x_b = o[i] + ta * w[i], o[i] + tb * w[i]

        def integrand(t):
            x = o[i] + t * w[i]
            d = np.linalg.norm(x - LAMP)
            return SCALE * density(x) * math.exp(-_depth(density, x_a, x) - _depth(density, x, LAMP)) / (d * d)

        points = [b] if ta < b < tb else []
        points += [ta + s * (tb - ta) for s in _kinks(x_a, x_b)]
        fog = ALBEDO * INV_4PI * quad(integrand, ta, tb, points=points or None, epsrel=1e-7, limit=200)[0]
        tau_view = _depth(density, x_a, x_b)
        expected = fog * light.radiant_intensity + ALBEDO * AMBIENT * (1 - math.exp(-tau_view))
        if on_ground:
            to_light = LAMP - x_hit
            d = np.linalg.norm(to_light)
            tau = tau_view + _depth(density, x_hit, LAMP)
            expected = expected + KD / math.pi * light.radiant_intensity * to_light[1] / d ** 3 * math.exp(-tau)
        rows.append((i, expected, math.exp(-tau_view)))
    return request.param, path, rows


# The renderer's own error (the ramp, which the grid holds exactly: measured 1.5e-4 at worst) and the
# grid's against a smooth medium it samples at 24^3 (the blob, sigma 4 to 6 voxels: measured 1.1% at
# worst, 0.5% median; its view transmittance 1.7%: the interpolation's error summed along the ray).
TOLERANCE = {"ramp": 0.002, "blob": 0.015}
TRANSMITTANCE_TOLERANCE = {"ramp": 0.001, "blob": 0.025}


@pytest.mark.parametrize("quadrature", ["steps", "tolerance"])
def test_grid_render_against_the_analytic_integral(reference, quadrature):
    """A grid of a known density (a multilinear ramp; a Gaussian blob on a floor), 24^3 voxels, with
    a lamp in it over a lit ground, scale 2: usdfog's render in both quadratures (the fits' march, the
    render's tolerance) against scipy's quad of the analytic medium, radiance and, for the frame, the
    view transmittance."""
    from usdfog.render import DEFAULT_TOLERANCE, Renderer, RenderOptions
    name, path, rows = reference
    scene = read_scene(path)
    assert scene.medium.kind == "grid" and scene.medium.extinction == SCALE
    options = RenderOptions(tolerance=DEFAULT_TOLERANCE) if quadrature == "tolerance" else RenderOptions(steps=128)
    with Renderer(scene, W, H, options) as renderer:
        if quadrature == "tolerance":
            q, _ = renderer.choose_quadrature(DEFAULT_TOLERANCE)
            parts = renderer.render_frame(q, aovs=True)
            image, transmittance = parts.beauty.reshape(-1, 3), parts.transmittance.ravel()
        else:
            ys, xs = np.mgrid[0:H, 0:W]
            image = renderer.render_pixels(np.stack([xs.ravel(), ys.ravel()], axis=1).astype(np.int32))
            transmittance = None
    errors = np.array([float(np.max(np.abs(image[i] / expected - 1))) for i, expected, _ in rows])
    print(f"{name}, {quadrature}: worst {errors.max():.2e}, median {np.median(errors):.2e} over {len(rows)} pixels")
    assert len(rows) > 60
    assert errors.max() < TOLERANCE[name], f"worst relative error {errors.max():.2e} over {len(rows)} pixels"
    if transmittance is not None:
        worst_t = max(abs(float(transmittance[i]) / t - 1) for i, _, t in rows)
        print(f"{name}: worst transmittance error {worst_t:.2e}")
        assert worst_t < TRANSMITTANCE_TOLERANCE[name], f"worst transmittance error {worst_t:.2e}"


@pytest.mark.parametrize("reference", ["ramp"], indirect=True)     # the same array on both sides: one suffices
def test_grid_matches_mitsuba_heterogeneous_medium(reference):
    """usdfog's grid fog against Mitsuba 3's `heterogeneous` medium whose `gridvolume` is the same
    array over the same box (usdfog.pathtrace), at single scattering: the lamp in the grid's fog over
    the lit ground. Image means within 2% (the issue's acceptance), and the per-pixel z-scores as the
    uniform fog's references have them."""
    from usdfog import pathtrace
    from test_pathtrace import _single_scattering_agreement
    name, path, _ = reference
    scene = read_scene(path)
    # Mitsuba renders no L_m (pathtrace: single scattering is max_depth 2): none on either side
    scene = dataclasses.replace(scene, medium=scene.medium.with_values(SCALE, ALBEDO, 0.0))
    fog = pathtrace.scene_dict(scene, 8, 6)["fog"]
    assert fog["type"] == "heterogeneous" and fog["scale"] == SCALE
    rms_z, beyond, means, blocks, noise = _single_scattering_agreement(f"{name} grid against Mitsuba",
                                                                       scene, 48, 32, 256, 64, (1, 2))
    # Measured: means 1.4% under usdfog's 4x supersampled render (3.5% at 2x: the lamp's glow in the
    # pixels around it, which supersampling resolves; a uniform fog of the same set-up: 1.6% at 2x),
    # worst 8x8 block 4.1%, RMS z 1.15.
    assert np.abs(means).max() < 0.02
    assert np.abs(blocks).max() < 0.06
    assert rms_z < 1.3
    assert beyond < 0.01


# -- fitting: the grid's scale, the albedo and the lamp ---------------------------------------------------

def test_the_trials_reproduce_the_grid_march(reference):
    """The decomposition (shaders/decompose.glsl) of a grid's fog: the trials' radiance, exact and
    tabulated, at other scales and albedos than the stage's, against the march itself at those values:
    the optical depths it records are the grid's integrals per unit scale."""
    from fitting import check_trials_against_march
    _, path, _ = reference
    check_trials_against_march(read_scene(path), (W, H), 48, ((0.7, 0.6), (3.5, 0.9)))


def fit_setup(capsys, stage, truth, size=(96, 64)):
    """A target rendered from `truth` beside `stage`, the fit's settings, a glow line about the lamp
    and three fog lines (the sky, the ground near to far, across the ground)."""
    from fitting import add, light_pixels, run
    w, h = size
    target = stage.parent / "target.exr"
    code, _, err = run(capsys, "render", stage, "--layer", truth, "-o", target, "--resolution", f"{w}x{h}", "--steps", 48)
    assert code == 0, err
    code, _, err = run(capsys, "pattern", "settings", stage, "--target-image", target, "--scene-resolution", f"{w}x{h}")
    assert code == 0, err
    centre = light_pixels(stage, (w, h))["/World/Lamp"]
    add(capsys, stage, "glow", [centre, centre + (12, 0)], None, "--rings", 3, "--samples", 12)
    for line in ([(2, 6), (w - 2, 6)], [(w / 2, h - 2), (w / 2, 4)], [(2, h - 4), (w - 2, h * 0.6)]):
        add(capsys, stage, "fog", line, None, "--samples", 16)


GRID_TRUTH = """
over "World" {
    over "Fog" {
        float usdfog:density:scale = 1.6
        float usdfog:albedo = 0.7
        float usdfog:ambient = 0.03
    }
    over "Lamp" {
        float inputs:intensity = 500
        color3f inputs:color = (1.0, 0.6, 0.3)
    }
}
"""


def test_grid_scale_albedo_and_lamp_fitted(tmp_path, capsys):
    """A target rendered from a known scale (1.6), albedo, ambient and lamp, fitted from the schema's
    fallbacks (scale 1, albedo 1, ambient 0; the lamp white at 600): every value within 2%, written as
    usdfog:density:scale (never usdfog:extinction) and read back as the grid's scale."""
    from fitting import emissions, fit, refuses_multiple_scattering
    write_blob(tmp_path / "cloud.vdb")
    body = (camera_usda()
            + quad_usda("Ground", [(-6, GROUND_Y, -14), (6, GROUND_Y, -14), (6, GROUND_Y, -2), (-6, GROUND_Y, -2)],
                        color=tuple(map(float, KD)))
            + """
    def Volume "Fog" (prepend apiSchemas = ["FogMediumAPI"]) {
        rel field:density = </World/Fog/density>
        def OpenVDBAsset "density" {
            asset filePath = @./cloud.vdb@
            token fieldName = "density"
        }
    }"""
            + sphere_light_usda("Lamp", tuple(LAMP), 600, extra="bool inputs:normalize = 1"))
    stage = tmp_path / "grid.usda"
    stage.write_text(conftest.HEADER + 'def Xform "World" {\n' + body + "\n}\n")
    (tmp_path / "truth.usda").write_text("#usda 1.0\n" + GRID_TRUTH)
    fit_setup(capsys, stage, tmp_path / "truth.usda")
    refuses_multiple_scattering(capsys, stage, "a density grid's fog (/World/Fog.field:density /World/Fog/density)")
    result = fit(capsys, stage)
    print({k: v for k, v in result["parameters"].items()}, result["status"], result["evaluations"], result["seconds"])
    assert result["status"] == "converged" and result["undetermined"] == {}, result
    assert "/World/Fog.usdfog:density:scale" in result["parameters"]
    assert "/World/Fog.usdfog:extinction" not in result["parameters"]
    out = tmp_path / "grid.fogfit.usda"
    from pxr import Sdf
    layer = Sdf.Layer.FindOrOpen(str(out))
    written = set(layer.GetPrimAtPath("/World/Fog").attributes.keys())
    assert "usdfog:density:scale" in written and "usdfog:extinction" not in written
    fitted, truth = read_scene(stage, layers=[out]).medium, read_scene(stage, layers=[tmp_path / "truth.usda"]).medium
    assert fitted.kind == "grid" and truth.extinction == pytest.approx(1.6)
    assert fitted.extinction == pytest.approx(truth.extinction, rel=0.02)
    assert fitted.albedo == pytest.approx(truth.albedo, rel=0.02)
    assert fitted.ambient == pytest.approx(truth.ambient, rel=0.02)
    truth_e = emissions(stage, [tmp_path / "truth.usda"])
    for path, e in emissions(stage, [out]).items():
        assert np.allclose(e, truth_e[path], rtol=0.02), path
    _check_grid_material(stage, out, fitted)


def _check_grid_material(stage, layer_path, medium):
    """The layer's fog material for a grid: no box; the MaterialX volume network bound to the fog
    Volume itself, each coefficient its constant (the fitted scale's) times the `density` geometric
    property, which renderers bind to the Volume's field (the same OpenVDBAsset usdfog reads);
    UsdValidation and MaterialX find nothing wrong."""
    from pxr import Usd, UsdShade
    from usdfog.usd import materialx
    from fitting import validation_errors
    composed = Usd.Stage.Open(str(stage))
    composed.GetSessionLayer().subLayerPaths.append(str(layer_path))
    root = f"/World/{materialx.MATERIAL}"
    assert not composed.GetPrimAtPath(f"/World/{materialx.BOX}")
    bound, _ = UsdShade.MaterialBindingAPI(composed.GetPrimAtPath("/World/Fog")).ComputeBoundMaterial()
    assert bound and str(bound.GetPath()) == root
    shader = lambda name: UsdShade.Shader(composed.GetPrimAtPath(f"{root}/{name}"))
    assert shader("density").GetIdAttr().Get() == "ND_geompropvalue_float"
    assert shader("density").GetInput("geomprop").Get() == "density"
    scattering = shader("scattering").GetInput("scattering").GetConnectedSources()[0][0].source
    assert scattering.GetPath() == f"{root}/scattering_density"
    assert np.allclose(shader("scattering_density").GetInput("in1").Get(), medium.albedo * medium.extinction, rtol=1e-5)
    assert validation_errors(composed) == []
    valid, message = materialx.document(medium, 1.0).validate()
    assert valid, message


def test_export_writes_the_grid_material(capfd, stage_file, tmp_path):
    """`usdfog export` of a grid's fog: the material bound to the Volume, reading its field."""
    from test_cli_errors import run
    write_blob(tmp_path / "cloud.vdb", n=4)
    path = stage_file(camera_usda() + grid_fog_usda(scale=1.5) + sphere_light_usda("Lamp", (0, 0, -3), 10))
    out = tmp_path / "fog.usda"
    code, stdout, stderr = run(capfd, "export", path, "-o", out)
    assert code == 0, stderr
    _check_grid_material(path, out, read_scene(path).medium)


@pytest.mark.parametrize("reference", ["ramp"], indirect=True)
def test_grid_in_blender_renders_as_usdfog_does(reference, tmp_path):
    """`usdfog blender` builds a grid's fog as a Volume object of the same .vdb file (its density the
    grid's attribute times scale / metersPerUnit in the fog material): Cycles at single scattering
    against usdfog's render, image mean within 2% (as the uniform and height fog mappings)."""
    from usdfog import blender
    from usdfog.images import write_image
    from usdfog.render import Renderer
    from test_blender import SAMPLES, _pixels
    _, path, _ = reference
    scene = read_scene(path)
    cycles = tmp_path / "cycles.png"
    blender.render(scene, blender.settings("single", W, H, samples=SAMPLES, filter_width=0.01), cycles)
    with Renderer(scene, W, H) as renderer:
        write_image(tmp_path / "usdfog.png", renderer.render(steps=64))
    a, b = _pixels(cycles), _pixels(tmp_path / "usdfog.png")
    mean = a.mean() / b.mean() - 1
    print(f"grid: Cycles image mean {a.mean():.2f}, usdfog's {b.mean():.2f} ({100 * mean:+.2f}%); "
          f"mean absolute error {np.abs(a - b).mean():.2f}/255")
    # Measured: mean +0.00%, mean absolute error 2.90/255 (Cycles' noise at 64 samples; -0.25% and 2.93 at 60x40)
    assert abs(mean) <= 0.02 and np.abs(a - b).mean() <= 4.0


def test_inspect_states_the_grid(capfd, stage_file, tmp_path):
    """`inspect` names the grid, its file, voxels and density range, and what sigma_t means there."""
    from test_cli_errors import run
    write_blob(tmp_path / "cloud.vdb", density=ramp)
    path = stage_file(camera_usda() + grid_fog_usda(scale=1.5) + sphere_light_usda("Lamp", (0, 0, -3), 10))
    code, stdout, stderr = run(capfd, "inspect", path)
    assert code == 0, stderr
    assert f'density grid /World/Fog/density: "density" of {tmp_path / "cloud.vdb"}, 24x24x24 voxels' in stdout
    code, stdout, stderr = run(capfd, "inspect", path, "--json")
    import json
    medium = json.loads(stdout)["medium"]
    assert medium["extinction"] == 1.5 and medium["grid"]["voxels"] == [N, N, N]
    assert medium["grid"]["density"]["max"] == pytest.approx(float(ramp(np.array([HI[0], LO[1], HI[2]]))), rel=1e-6)


@pytest.mark.parametrize("reference", ["ramp"], indirect=True)
def test_the_same_grid_read_again_renders_with_one_renderer(reference, tmp_path):
    """A sequence's next frame reads its stage again: a new record of the same voxels, which the
    renderer built for the first takes (the fits' rebind); another grid it refuses."""
    from usdfog.render import Renderer
    _, path, _ = reference
    first, again = read_scene(path), read_scene(path)
    assert again.medium.grid is not first.medium.grid and again.medium.grid.same(first.medium.grid)
    pixels = np.array([[20, 14], [5, 20], [33, 3]], dtype=np.int32)
    with Renderer(first, W, H) as renderer:
        a = renderer.render_pixels(pixels, None, first.medium, steps=16)
        b = renderer.render_pixels(pixels, None, again.medium.with_values(SCALE, ALBEDO, AMBIENT), steps=16)
        assert np.array_equal(a, b)
        other = write_blob(tmp_path / "other.vdb", density=blob)
        changed = read_scene(path, layers=[_over_file(tmp_path, other)]).medium
        assert not changed.grid.same(first.medium.grid)
        with pytest.raises(ValueError, match="the scene's own grid"):
            renderer.render_pixels(pixels, None, changed, steps=16)


def _over_file(folder, vdb_path):
    layer = folder / "other.usda"
    layer.write_text(f'#usda 1.0\nover "World" {{\n over "Fog" {{\n  over "density" {{\n   asset filePath = @{vdb_path}@\n'
                     '  }\n }\n}\n')
    return layer
