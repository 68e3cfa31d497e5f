"""The fitted fog as renderers read it: a box over the fog Volume's extent with a MaterialX volume
material (L_m as its emission) and a surface that renders as nothing, checked by the MaterialX
library's validation and node definitions, by UsdValidation, and by its numbers."""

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
    # A closed mesh (Blender's importer drops a Cube gprim's binding): six quads, normals outward.
    assert box and box.IsA(UsdGeom.Mesh)
    mesh = UsdGeom.Mesh(box)
    points = np.array(mesh.GetPointsAttr().Get(), dtype=float)
    assert list(mesh.GetFaceVertexCountsAttr().Get()) == [4] * 6
    faces = np.array(mesh.GetFaceVertexIndicesAttr().Get()).reshape(6, 4)
    for face in faces:
        a, b, c = points[face[:3]]
        assert np.dot(np.cross(b - a, c - b), points[face].mean(axis=0)) > 0     # counter-clockwise from outside
    assert sorted(map(tuple, points)) == sorted((x, y, z) for x in (-1, 1) for y in (-1, 1) for z in (-1, 1))
    # The box is the fog Volume's extent in world space.
    bounds = UsdGeom.BBoxCache(Usd.TimeCode.Default(), ["default", "render"]).ComputeWorldBound(box).ComputeAlignedRange()
    volume = UsdGeom.Boundable(composed.GetPrimAtPath("/World/Fog"))
    world = volume.ComputeLocalToWorldTransform(Usd.TimeCode.Default())
    lo, hi = (np.array(v, dtype=float) for v in volume.GetExtentAttr().Get())
    corners = np.array([world.Transform(Gf.Vec3d(float(x), float(y), float(z))) for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                        for z in (lo[2], hi[2])])
    # (grown by BOX_MARGIN of its largest half-size on every side: no face in a bounding wall's plane)
    margin = materialx.BOX_MARGIN * (hi - lo).max() / 2
    assert np.allclose(bounds.GetMin(), corners.min(axis=0) - margin, atol=1e-5)
    assert np.allclose(bounds.GetMax(), corners.max(axis=0) + margin, atol=1e-5)
    # The material: absorption (1 - rho) sigma_t and scattering rho sigma_t per metre (metersPerUnit 1).
    material, _ = UsdShade.MaterialBindingAPI(box).ComputeBoundMaterial()
    assert material.GetPath() == f"/World/{materialx.MATERIAL}"
    sigma, rho = (result["parameters"][f"/World/Fog.usdfog:{a}"] for a in ("extinction", "albedo"))
    root = material.GetPath()
    assert np.allclose(_shader_input(composed, root.AppendChild("absorption"), "absorption"), (1 - rho) * sigma, rtol=1e-5)
    assert np.allclose(_shader_input(composed, root.AppendChild("scattering"), "scattering"), rho * sigma, rtol=1e-5)
    assert _shader_input(composed, root.AppendChild("scattering"), "anisotropy") == 0
    assert material.GetVolumeOutput("mtlx").GetConnectedSources()[0][0].source.GetPath() == root.AppendChild("volume")
    # L_m as the volume's emission: the radiance rho sigma_t L_m that it adds per metre of view ray.
    ambient = result["parameters"]["/World/Fog.usdfog:ambient"]
    assert ambient > 0
    assert np.allclose(_shader_input(composed, root.AppendChild("emission"), "color"), rho * sigma * ambient, rtol=1e-5)
    volume = UsdShade.Shader(composed.GetPrimAtPath(root.AppendChild("volume")))
    assert volume.GetInput("edf").GetConnectedSources()[0][0].source.GetPath() == root.AppendChild("emission")
    # The surface that renders as nothing.
    surface = material.ComputeSurfaceSource()[0]
    assert surface.GetIdAttr().Get() == "UsdPreviewSurface" and surface.GetInput("opacity").Get() == 0.0
    # Validated by UsdValidation, and by MaterialX on the same network.
    assert validation_errors(composed) == []
    fitted = read_scene(stage, layers=[result["output"]])
    valid, message = materialx.document(fitted.medium, fitted.meters_per_unit).validate()
    assert valid, message
    _in_the_standard_library(material)
    # usdfog's own reader leaves the box out: the fitted scene has the stage's geometry.
    assert fitted.triangle_count == read_scene(stage).triangle_count
    assert any(s.path.endswith(materialx.BOX) for s in fitted.skipped)


def _in_the_standard_library(material):
    """Every shader of the material's networks is a node of MaterialX's standard libraries, with every
    input it sets and the output it connects: the MaterialX volume by its nodedef id, the surface by
    the library's UsdPreviewSurface definition."""
    import MaterialX as mx

    library = mx.createDocument()
    mx.loadLibraries(mx.getDefaultDataLibraryFolders(), mx.getDefaultDataSearchPath(), library)
    shaders = [UsdShade.Shader(p) for p in material.GetPrim().GetChildren()]
    assert {s.GetIdAttr().Get() for s in shaders} == {"ND_absorption_vdf", "ND_anisotropic_vdf", "ND_add_vdf",
                                                       "ND_uniform_edf", "ND_volume", "UsdPreviewSurface"}
    for shader in shaders:
        node = shader.GetIdAttr().Get()
        definition = library.getNodeDef("ND_UsdPreviewSurface_surfaceshader" if node == "UsdPreviewSurface" else node)
        assert definition is not None, node
        for put in shader.GetInputs():
            assert definition.getActiveInput(put.GetBaseName()) is not None, (node, put.GetBaseName())
        for put in shader.GetOutputs():
            assert definition.getActiveOutput("out") is not None, node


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
    emission = layer.GetAttributeAtPath(f"/World/{materialx.MATERIAL}/emission.inputs:color")
    assert math.isclose(emission.default[0], medium.albedo * medium.extinction / 0.01 * medium.ambient, rel_tol=1e-6)
    code, _, err = run(capsys, "export", cm, "-o", cm)
    assert code == 5 and err.strip() == f"usdfog: error: {cm}: is a layer of the stage; usdfog never overwrites its inputs"
