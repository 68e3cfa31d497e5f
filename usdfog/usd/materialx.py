"""The fitted fog in the terms production renderers read: a closed box mesh over the fog Volume's extent
with a bound UsdShade material whose MaterialX network is the same homogeneous medium.

    <volumematerial>  <-  <volume vdf=... edf=...>  <-
        vdf: <add_vdf> of
            <absorption_vdf absorption = (1 - rho) sigma_t>
            <anisotropic_vdf scattering = rho sigma_t, anisotropy = 0>   (isotropic, as usdfog's model)
        edf: <uniform_edf color = rho sigma_t L_m>                       (L_m as emission, below)

Height fog (scene.Medium.height) scales all three by the density as a function of position, in the
network: <position space=world> -> <dotproduct with the up axis> -> <subtract h0> -> <multiply by
-1/H> -> <exp>, and each coefficient a <multiply> of its constant by that density (`_DENSITY`).

A density grid's fog (scene.Medium.grid) has no box: the same network, each coefficient a <multiply>
of its constant (the scale's) by <geompropvalue geomprop="density">, the field the Volume names as
its density as renderers bind it, is bound to the fog Volume itself (`_author_grid`).

MaterialX's coefficients are rates per metre (MaterialX PBR spec, "Volumes"); usdfog's sigma_t is per
scene unit, so all three are divided by metersPerUnit. usdfog's ambient term L_m, the multiply
scattered light, adds sigma_s L_m per unit length along a view ray, attenuated on the way to the
camera: exactly a uniform volume emission of radiance rho sigma_t L_m per metre. With it, a renderer
in single scattering reproduces usdfog's look; one that traces multiple scattering should leave it
out (it computes what L_m stands for). In USD the Material prim plays the volumematerial (its
`outputs:mtlx:volume` terminal, as UsdMtlx translates MaterialX documents); `document` builds the
same network as a MaterialX document, which the MaterialX library validates.

The box is a Mesh (not a Cube gprim: Blender 5.0's USD importer drops a gprim's material binding and
renders the box as an opaque grey wall), and the material also has a surface that renders as
nothing, a UsdPreviewSurface of opacity 0 on `outputs:surface`, for every importer that reads only
surfaces (Blender's: the imported box is a transparent Principled BSDF; tests/test_blender.py).
"""

from __future__ import annotations

import numpy as np
from pxr import Gf, Sdf, Usd, UsdGeom, UsdShade

from ..scene import BOX_FACES, BOX_POINTS, Medium
from .read import FOG_CONTAINER

BOX = "UsdFogBox"                 # the box gprim, beside the fog Volume, with its transform and extent
MATERIAL = "UsdFogMaterial"       # the material, beside them


def coefficients(medium: Medium, meters_per_unit: float) -> tuple[tuple[float, ...], ...]:
    """(absorption, scattering, emission) per metre, RGB: the emission is the radiance that L_m adds
    per metre of view ray, rho sigma_t L_m."""
    per_metre = medium.extinction / meters_per_unit
    absorption = (1.0 - medium.albedo) * per_metre
    scattering = medium.albedo * per_metre
    return (absorption,) * 3, (scattering,) * 3, (scattering * medium.ambient,) * 3


_NODES = (  # name, MaterialX node definition, inputs from the coefficients (set below)
    ("absorption", "ND_absorption_vdf"),
    ("scattering", "ND_anisotropic_vdf"),
    ("medium", "ND_add_vdf"),
    ("emission", "ND_uniform_edf"),
    ("volume", "ND_volume"),
)
# Height fog's density network (module docstring): name, node definition, inputs (value or the node it
# reads), and the three coefficients' multiplies of their constant (in1) by the density (in2).
_DENSITY = (
    ("position", "ND_position_vector3"),
    ("height", "ND_dotproduct_vector3"),
    ("above", "ND_subtract_float"),
    ("rate", "ND_multiply_float"),
    ("density", "ND_exp_float"),
)
_SCALED = (  # multiply node, its definition, the coefficient node and input it feeds
    ("absorption_density", "ND_multiply_vector3FA", "absorption", "absorption"),
    ("scattering_density", "ND_multiply_vector3FA", "scattering", "scattering"),
    ("emission_density", "ND_multiply_color3FA", "emission", "color"),
)
SURFACE = "surface"              # the UsdPreviewSurface that renders as nothing (module docstring)
# The box is the extent grown by this fraction of its largest half-size on every side, so that no face
# lies in the plane of a wall that bounds the fog: a transparent face there z-fights the wall (Blender's
# import of the god_rays shot rendered 27% darker with the box exactly on the end wall).
BOX_MARGIN = 1e-4


def author(stage: Usd.Stage, medium: Medium, meters_per_unit: float, volume_path: str,
           parent_from_volume: np.ndarray):
    """Define the box and its material beside the fog Volume `volume_path` (a gprim may not hold
    another) in `stage`'s edit target: the box carries the Volume's transform `parent_from_volume`
    (4x4, column vectors) and spans its extent (and BOX_MARGIN). A density grid's fog has no box: the
    material is bound to the Volume itself, whose field renderers read (`_author_grid`)."""
    parent = Sdf.Path(volume_path).GetParentPath()
    absorption, scattering, emission = coefficients(medium, meters_per_unit)
    if medium.grid is not None:
        return None, _author_grid(stage, medium, volume_path, (absorption, scattering, emission))
    lo, hi = np.asarray(medium.box_min, float), np.asarray(medium.box_max, float)
    box = UsdGeom.Mesh.Define(stage, parent.AppendChild(BOX))
    box.CreatePointsAttr([Gf.Vec3f(*p) for p in BOX_POINTS])
    box.CreateFaceVertexCountsAttr([4] * len(BOX_FACES))
    box.CreateFaceVertexIndicesAttr([i for face in BOX_FACES for i in face])
    box.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
    box.AddTransformOp().Set(Gf.Matrix4d(*np.asarray(parent_from_volume, float).T.ravel()))
    box.AddTranslateOp().Set(Gf.Vec3d(*((lo + hi) / 2)))
    half = (hi - lo) / 2
    box.AddScaleOp().Set(Gf.Vec3f(*(half + BOX_MARGIN * half.max())))
    box.CreateExtentAttr([(-1.0, -1.0, -1.0), (1.0, 1.0, 1.0)])
    box.GetPrim().CreateAttribute(FOG_CONTAINER, Sdf.ValueTypeNames.Bool, custom=False).Set(True)  # usdfog skips it
    material, shaders = _network(stage, parent.AppendChild(MATERIAL), (absorption, scattering, emission))
    if medium.height:
        _author_density(stage, material, shaders, medium, (absorption, scattering, emission))
    # The surface that renders as nothing, for importers that read only surfaces.
    surface = UsdShade.Shader.Define(stage, material.GetPath().AppendChild(SURFACE))
    surface.CreateIdAttr("UsdPreviewSurface")
    surface.CreateInput("opacity", Sdf.ValueTypeNames.Float).Set(0.0)
    material.CreateSurfaceOutput().ConnectToSource(surface.CreateOutput("surface", Sdf.ValueTypeNames.Token))
    UsdShade.MaterialBindingAPI.Apply(box.GetPrim()).Bind(material)
    return box, material


def _network(stage, material_path: Sdf.Path, constants):
    """The material's volume network (module docstring) at `material_path`: its shaders by name."""
    absorption, scattering, emission = constants
    material = UsdShade.Material.Define(stage, material_path)
    shaders = {}
    for name, node in _NODES:
        shader = UsdShade.Shader.Define(stage, material.GetPath().AppendChild(name))
        shader.CreateIdAttr(node)
        shaders[name] = shader
    shaders["absorption"].CreateInput("absorption", Sdf.ValueTypeNames.Vector3f).Set(Gf.Vec3f(*absorption))
    shaders["scattering"].CreateInput("absorption", Sdf.ValueTypeNames.Vector3f).Set(Gf.Vec3f(0.0, 0.0, 0.0))
    shaders["scattering"].CreateInput("scattering", Sdf.ValueTypeNames.Vector3f).Set(Gf.Vec3f(*scattering))
    shaders["scattering"].CreateInput("anisotropy", Sdf.ValueTypeNames.Float).Set(0.0)
    shaders["emission"].CreateInput("color", Sdf.ValueTypeNames.Color3f).Set(Gf.Vec3f(*emission))
    vdf = Sdf.ValueTypeNames.Token     # UsdMtlx's type for VDF, EDF and shader connections
    for name in ("absorption", "scattering", "medium", "emission"):
        shaders[name].CreateOutput("out", vdf)
    shaders["medium"].CreateInput("in1", vdf).ConnectToSource(shaders["absorption"].GetOutput("out"))
    shaders["medium"].CreateInput("in2", vdf).ConnectToSource(shaders["scattering"].GetOutput("out"))
    shaders["volume"].CreateInput("vdf", vdf).ConnectToSource(shaders["medium"].GetOutput("out"))
    shaders["volume"].CreateInput("edf", vdf).ConnectToSource(shaders["emission"].GetOutput("out"))
    material.CreateVolumeOutput("mtlx").ConnectToSource(shaders["volume"].CreateOutput("out", vdf))
    return material, shaders


GRID_DENSITY = ("density", "ND_geompropvalue_float")   # a density grid's field, read by the renderer


def _author_grid(stage, medium: Medium, volume_path: str, constants):
    """A density grid's fog: the volume network with each coefficient multiplied by the field the
    Volume names as its density, read as the geometric property `density` (MaterialX's
    `geompropvalue`: what renderers bind a Volume's `field:density` to; the grid itself stays the
    Volume's OpenVDBAsset, the same file usdfog renders), the material bound to the Volume."""
    material, shaders = _network(stage, Sdf.Path(volume_path).GetParentPath().AppendChild(MATERIAL), constants)
    F, V3, C3 = Sdf.ValueTypeNames.Float, Sdf.ValueTypeNames.Vector3f, Sdf.ValueTypeNames.Color3f
    name, definition = GRID_DENSITY
    density = UsdShade.Shader.Define(stage, material.GetPath().AppendChild(name))
    density.CreateIdAttr(definition)
    density.CreateInput("geomprop", Sdf.ValueTypeNames.String).Set("density")
    density.CreateInput("default", F).Set(0.0)
    density.CreateOutput("out", F)
    for (scaled_name, node, target, port), constant in zip(_SCALED, constants):
        kind = C3 if port == "color" else V3
        scaled = UsdShade.Shader.Define(stage, material.GetPath().AppendChild(scaled_name))
        scaled.CreateIdAttr(node)
        scaled.CreateInput("in1", kind).Set(Gf.Vec3f(*constant))
        scaled.CreateInput("in2", F).ConnectToSource(density.GetOutput("out"))
        scaled.CreateOutput("out", kind)
        shaders[target].GetInput(port).ConnectToSource(scaled.GetOutput("out"))
    volume = stage.OverridePrim(volume_path)
    UsdShade.MaterialBindingAPI.Apply(volume).Bind(material)
    return material


def _author_density(stage, material, shaders, medium: Medium, constants):
    """Height fog's density network (module docstring) in the material, feeding the coefficients."""
    F, V3, C3 = Sdf.ValueTypeNames.Float, Sdf.ValueTypeNames.Vector3f, Sdf.ValueTypeNames.Color3f
    node = {}
    for name, definition in _DENSITY:
        node[name] = UsdShade.Shader.Define(stage, material.GetPath().AppendChild(name))
        node[name].CreateIdAttr(definition)
        node[name].CreateOutput("out", V3 if name == "position" else F)
    node["position"].CreateInput("space", Sdf.ValueTypeNames.String).Set("world")
    node["height"].CreateInput("in1", V3).ConnectToSource(node["position"].GetOutput("out"))
    node["height"].CreateInput("in2", V3).Set(Gf.Vec3f(*medium.up))
    node["above"].CreateInput("in1", F).ConnectToSource(node["height"].GetOutput("out"))
    node["above"].CreateInput("in2", F).Set(float(medium.height_origin))
    node["rate"].CreateInput("in1", F).ConnectToSource(node["above"].GetOutput("out"))
    node["rate"].CreateInput("in2", F).Set(-float(medium.inverse_falloff))
    node["density"].CreateInput("in", F).ConnectToSource(node["rate"].GetOutput("out"))
    for (name, definition, target, port), constant in zip(_SCALED, constants):
        kind = C3 if port == "color" else V3
        scaled = UsdShade.Shader.Define(stage, material.GetPath().AppendChild(name))
        scaled.CreateIdAttr(definition)
        scaled.CreateInput("in1", kind).Set(Gf.Vec3f(*constant))
        scaled.CreateInput("in2", F).ConnectToSource(node["density"].GetOutput("out"))
        scaled.CreateOutput("out", kind)
        shaders[target].GetInput(port).ConnectToSource(scaled.GetOutput("out"))


def animate(stage: Usd.Stage, volume_path: str, media: dict, meters_per_unit: float):
    """Time samples of the coefficients that `author` set, one per time code of `media` (time code ->
    Medium): a sequence's fitted fog."""
    material = Sdf.Path(volume_path).GetParentPath().AppendChild(MATERIAL)
    def constant(node: str, port: str):
        # height fog: the constant is the density multiply's in1 (_author_density)
        scaled = UsdShade.Shader.Get(stage, material.AppendChild(f"{node}_density"))
        if scaled:
            return scaled.GetInput("in1")
        return UsdShade.Shader.Get(stage, material.AppendChild(node)).GetInput(port)

    absorption, scattering, emission = constant("absorption", "absorption"), constant("scattering", "scattering"), \
        constant("emission", "color")
    for time, medium in media.items():
        a, s, e = coefficients(medium, meters_per_unit)
        absorption.Set(Gf.Vec3f(*a), time)
        scattering.Set(Gf.Vec3f(*s), time)
        emission.Set(Gf.Vec3f(*e), time)


def document(medium: Medium, meters_per_unit: float):
    """The same network as a MaterialX document (`doc.validate()` checks it against the libraries)."""
    import MaterialX as mx

    absorption, scattering, emission = coefficients(medium, meters_per_unit)
    library = mx.createDocument()
    mx.loadLibraries(mx.getDefaultDataLibraryFolders(), mx.getDefaultDataSearchPath(), library)
    doc = mx.createDocument()
    doc.importLibrary(library)
    nodes = {name: doc.addNodeInstance(doc.getNodeDef(node), name) for name, node in _NODES}
    nodes["absorption"].setInputValue("absorption", mx.Vector3(*absorption))
    nodes["scattering"].setInputValue("absorption", mx.Vector3(0.0, 0.0, 0.0))
    nodes["scattering"].setInputValue("scattering", mx.Vector3(*scattering))
    nodes["scattering"].setInputValue("anisotropy", 0.0)
    nodes["emission"].setInputValue("color", mx.Color3(*emission))
    nodes["medium"].setConnectedNode("in1", nodes["absorption"])
    nodes["medium"].setConnectedNode("in2", nodes["scattering"])
    nodes["volume"].setConnectedNode("vdf", nodes["medium"])
    nodes["volume"].setConnectedNode("edf", nodes["emission"])
    if medium.grid is not None:
        name, node = GRID_DENSITY
        field = doc.addNodeInstance(doc.getNodeDef(node), name)
        field.setInputValue("geomprop", "density")
        field.setInputValue("default", 0.0)
        for (scaled_name, node, target, port), constant in zip(_SCALED, (absorption, scattering, emission)):
            scaled = doc.addNodeInstance(doc.getNodeDef(node), scaled_name)
            scaled.setInputValue("in1", (mx.Color3 if port == "color" else mx.Vector3)(*constant))
            scaled.setConnectedNode("in2", field)
            nodes[target].setConnectedNode(port, scaled)
    if medium.height:
        density = {name: doc.addNodeInstance(doc.getNodeDef(node), name) for name, node in _DENSITY}
        density["position"].setInputValue("space", "world")
        density["height"].setConnectedNode("in1", density["position"])
        density["height"].setInputValue("in2", mx.Vector3(*medium.up))
        density["above"].setConnectedNode("in1", density["height"])
        density["above"].setInputValue("in2", float(medium.height_origin))
        density["rate"].setConnectedNode("in1", density["above"])
        density["rate"].setInputValue("in2", -float(medium.inverse_falloff))
        density["density"].setConnectedNode("in", density["rate"])
        for (name, node, target, port), constant in zip(_SCALED, (absorption, scattering, emission)):
            scaled = doc.addNodeInstance(doc.getNodeDef(node), name)
            scaled.setInputValue("in1", (mx.Color3 if port == "color" else mx.Vector3)(*constant))
            scaled.setConnectedNode("in2", density["density"])
            nodes[target].setConnectedNode(port, scaled)
    material = doc.addMaterialNode("usdfog_fog", None)
    material.setCategory("volumematerial")
    material.setType("material")
    material.addInput("volumeshader", "volumeshader").setConnectedNode(nodes["volume"])
    return doc
