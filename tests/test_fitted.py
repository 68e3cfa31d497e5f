"""The one table of fitted attributes (scene.FITTED): the schemas agree with it, and the override
layer writes every fitted value as the table says."""

from pxr import Sdf, Usd

import usdfog.usd  # noqa: F401  (registers usdfog's schemas)
from usdfog.scene import (ALBEDO, AMBIENT, COLOR, DENSITY_SCALE, EXTINCTION, FITTED, FOG_SCATTERING, HEIGHT_FALLOFF,
                          INTENSITY, Override, overridden)
from usdfog.usd.write import fit_layer


def test_the_fitted_attributes_are_the_schemas_with_their_types_and_variability():
    # A fog attribute is FogMediumAPI's, a light's UsdLux's: the table's type is the schema's, and
    # only what the layer writes once for every frame is uniform.
    registry = Usd.SchemaRegistry()
    prims = {"fog": registry.FindAppliedAPIPrimDefinition("FogMediumAPI"),
             "light": registry.FindConcretePrimDefinition("SphereLight")}
    assert set(FITTED) == {"usdfog:extinction", "usdfog:density:scale", "usdfog:albedo", "usdfog:ambient",
                           "usdfog:height:falloff", "usdfog:scattering", "inputs:intensity", "inputs:color"}
    for name, attribute in FITTED.items():
        spec = prims[attribute.on].GetAttributeDefinition(name)
        assert spec, name
        assert str(spec.GetTypeName()) == attribute.type, name
        assert (spec.GetVariability() == Sdf.VariabilityUniform) == (attribute.written == "uniform"), name


def test_the_fit_layer_writes_each_override_with_the_table_s_type():
    stage = Usd.Stage.CreateInMemory()
    stage.DefinePrim("/World/Fog", "Volume")
    stage.DefinePrim("/World/Lamp", "SphereLight")
    fog = [Override("/World/Fog", a, 0.25) for a in (EXTINCTION, DENSITY_SCALE, ALBEDO, AMBIENT, HEIGHT_FALLOFF)]
    lamp = [Override("/World/Lamp", INTENSITY, 12.5), Override("/World/Lamp", COLOR, (1.0, 0.5, 0.25))]
    written = overridden((*fog, *lamp), Override("/World/Fog", FOG_SCATTERING, "multiple"),
                         Override("/World/Fog", ALBEDO, 0.75))
    assert [o.path for o in written][:3] == ["/World/Fog.usdfog:extinction", "/World/Fog.usdfog:density:scale",
                                             "/World/Fog.usdfog:albedo"]     # replaced in place, the rest after
    layer, warnings = fit_layer(stage, {None: written}, {})
    assert warnings == []
    for o in written:
        spec = layer.GetAttributeAtPath(o.path)
        assert spec.typeName == Sdf.ValueTypeNames.Find(o.attribute.type), o.path
        assert (spec.variability == Sdf.VariabilityUniform) == (o.attribute is FOG_SCATTERING), o.path
        got = spec.default
        assert (tuple(got) if o.attribute is COLOR else got) == o.value, o.path
    assert layer.GetAttributeAtPath("/World/Fog.usdfog:albedo").default == 0.75
    assert {o.path: o.plain() for o in written}["/World/Lamp.inputs:color"] == [1.0, 0.5, 0.25]
