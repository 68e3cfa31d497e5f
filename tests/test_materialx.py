"""The fitted fog as renderers read it: a box over the fog Volume's extent with a MaterialX volume
material, checked by the MaterialX library's validation, by UsdValidation, and by its numbers."""

import math

import numpy as np
from pxr import Gf, Sdf, Usd, UsdGeom, UsdShade

from usdfog.usd import materialx
from usdfog.usd.read import read_scene

from fitting import fit, run, setup, validation_errors
from test_fit import LAMPS_TRUTH, _lamp_patterns


def _shader_input(stage, path, name):
    return UsdShade.Shader(stage.GetPrimAtPath(path)).GetInput(name).Get()


def test_the_fit_layer_carries_the_medium_as_a_box_with_a_materialx_volume(tmp_path, capsys):
    stage = setup(tmp_path, "street_lamps", LAMPS_TRUTH, capsys)
    _lamp_patterns(capsys, stage)
    result = fit(capsys, stage)
    composed = Usd.Stage.Open(str(stage))
    composed.GetSessionLayer().subLayerPaths.append(result["output"])
    box = composed.GetPrimAtPath(f"/World/{materialx.BOX}")
    assert box and box.IsA(UsdGeom.Cube)
    # The box is the fog Volume's extent in world space.
    bounds = UsdGeom.BBoxCache(Usd.TimeCode.Default(), ["default", "render"]).ComputeWorldBound(box).ComputeAlignedRange()
    volume = UsdGeom.Boundable(composed.GetPrimAtPath("/World/Fog"))
    world = volume.ComputeLocalToWorldTransform(Usd.TimeCode.Default())
    lo, hi = (np.array(v, dtype=float) for v in volume.GetExtentAttr().Get())
    corners = np.array([world.Transform(Gf.Vec3d(float(x), float(y), float(z))) for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                        for z in (lo[2], hi[2])])
    assert np.allclose(bounds.GetMin(), corners.min(axis=0), atol=1e-4)
    assert np.allclose(bounds.GetMax(), corners.max(axis=0), atol=1e-4)
    # The material: absorption (1 - rho) sigma_t and scattering rho sigma_t per metre (metersPerUnit 1).
    material, _ = UsdShade.MaterialBindingAPI(box).ComputeBoundMaterial()
    assert material.GetPath() == f"/World/{materialx.MATERIAL}"
    sigma, rho = (result["parameters"][f"/World/Fog.usdfog:{a}"] for a in ("extinction", "albedo"))
    root = material.GetPath()
    assert np.allclose(_shader_input(composed, root.AppendChild("absorption"), "absorption"), (1 - rho) * sigma, rtol=1e-5)
    assert np.allclose(_shader_input(composed, root.AppendChild("scattering"), "scattering"), rho * sigma, rtol=1e-5)
    assert _shader_input(composed, root.AppendChild("scattering"), "anisotropy") == 0
    assert material.GetVolumeOutput("mtlx").GetConnectedSources()[0][0].source.GetPath() == root.AppendChild("volume")
    # Validated by UsdValidation, and by MaterialX on the same network.
    assert validation_errors(composed) == []
    fitted = read_scene(stage, layers=[result["output"]])
    valid, message = materialx.document(fitted.medium, fitted.meters_per_unit).validate()
    assert valid, message
    # usdfog's own reader leaves the box out: the fitted scene has the stage's geometry.
    assert fitted.triangle_count == read_scene(stage).triangle_count
    assert any(s.path.endswith(materialx.BOX) for s in fitted.skipped)


def test_no_fog_material_and_export(tmp_path, capsys):
    stage = setup(tmp_path, "street_lamps", LAMPS_TRUTH, capsys)
    _lamp_patterns(capsys, stage)
    result = fit(capsys, stage, "--no-fog-material")
    assert not Sdf.Layer.FindOrOpen(result["output"]).GetPrimAtPath(f"/World/{materialx.BOX}")
    # `usdfog export` for any stage; centimetres: the coefficients per metre are 100 times per unit.
    cm = tmp_path / "cm.usda"
    cm.write_text(stage.read_text().replace("metersPerUnit = 1", "metersPerUnit = 0.01"))
    out = tmp_path / "fog.usda"
    code, printed, err = run(capsys, "export", cm, "-o", out)
    assert code == 0 and printed.strip() == str(out), err
    layer = Sdf.Layer.FindOrOpen(str(out))
    medium = read_scene(cm).medium
    shader = layer.GetAttributeAtPath(f"/World/{materialx.MATERIAL}/scattering.inputs:scattering")
    assert math.isclose(shader.default[0], medium.albedo * medium.extinction / 0.01, rel_tol=1e-6)
    code, _, err = run(capsys, "export", cm, "-o", cm)
    assert code == 5 and err.strip() == f"usdfog: error: {cm}: is a layer of the stage; usdfog never overwrites its inputs"
