"""Everything usdfog writes to USD: control patterns, fit settings, the override layer, and its
insertion into a shot. Files are written whole or not at all (a temporary sibling, then rename)."""

from __future__ import annotations

import os
import pathlib
import re

from pxr import Gf, Sdf, Usd, UsdGeom, UsdLux, Vt

from ..errors import InputError, OutputError, SceneError
from ..images import atomic_path
from .read import PATTERN_TYPE, SETTINGS_PATH, SETTINGS_TYPE
from .stage import open_layer, open_stage

_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
_F = Sdf.ValueTypeNames


def _export(layer: Sdf.Layer, path: pathlib.Path):
    with atomic_path(path) as tmp:
        if not layer.Export(tmp):
            raise OutputError(f"{path}: cannot write the layer")


def _edit_layer(stage_path, layer_path) -> tuple[Sdf.Layer, pathlib.Path, bool]:
    """The layer patterns are written to: the stage's root layer, or `layer_path` (new when missing)."""
    if layer_path is None:
        layer = open_layer(stage_path)
        return layer, pathlib.Path(layer.realPath), False
    path = pathlib.Path(layer_path)
    if path.exists():
        return open_layer(path, "layer"), path, False
    if not Sdf.FileFormat.FindByExtension(path.suffix.lstrip(".")):
        raise OutputError(f"{path}: not a USD layer name (use .usda, .usdc or .usd)")
    return Sdf.Layer.CreateAnonymous(path.suffix), path, True


def _save(layer: Sdf.Layer, path: pathlib.Path, new: bool):
    if new or layer.anonymous:
        _export(layer, path)
    elif not layer.Save():
        raise OutputError(f"{path}: cannot save the layer")


def _settings_spec(layer: Sdf.Layer, composed: Usd.Stage) -> Sdf.PrimSpec:
    spec = layer.GetPrimAtPath(SETTINGS_PATH)
    if spec:
        return spec
    exists = composed.GetPrimAtPath(SETTINGS_PATH)
    if exists and exists.GetTypeName() != SETTINGS_TYPE:
        raise SceneError(f"{SETTINGS_PATH}: is a {exists.GetTypeName() or 'typeless prim'}, not a {SETTINGS_TYPE}")
    specifier = Sdf.SpecifierOver if exists else Sdf.SpecifierDef
    return Sdf.PrimSpec(layer, SETTINGS_PATH.lstrip("/"), specifier, "" if exists else SETTINGS_TYPE)


def _set(spec: Sdf.PrimSpec, name: str, type_name, value, uniform: bool = True):
    attr = spec.attributes.get(name) or Sdf.AttributeSpec(
        spec, name, type_name, Sdf.VariabilityUniform if uniform else Sdf.VariabilityVarying)
    attr.default = value


def _set_targets(spec: Sdf.PrimSpec, name: str, paths):
    rel = spec.relationships.get(name) or Sdf.RelationshipSpec(spec, name, False)
    rel.targetPathList.explicitItems = [Sdf.Path(p) for p in paths]


def _composed(stage_path, layer_path, new: bool) -> Usd.Stage:
    return open_stage(stage_path, [] if (layer_path is None or new) else [layer_path])


def add_pattern(stage_path, kind: str, scene, target, *, light: str | None = None, rings: int | None = None,
                samples: int | None = None, weight: float | None = None, name: str | None = None, layer=None) -> str:
    """Author a FogControlPattern under /UsdFogFit; returns its prim path. rings, samples and weight
    are authored only when given: otherwise the schema's fallbacks apply."""
    edit, path, new = _edit_layer(stage_path, layer)
    composed = _composed(stage_path, layer, new)
    if name is None:
        taken = {p.GetName() for p in composed.GetPrimAtPath(SETTINGS_PATH).GetChildren()} \
            if composed.GetPrimAtPath(SETTINGS_PATH) else set()
        name = next(f"{kind}{i}" for i in range(1, 10000) if f"{kind}{i}" not in taken)
    elif not _NAME.match(name):
        raise SceneError(f"--name {name!r}: not a valid prim name (letters, digits, _; not starting with a digit)")
    prim_path = f"{SETTINGS_PATH}/{name}"
    if composed.GetPrimAtPath(prim_path):
        raise SceneError(f"{prim_path}: a pattern of that name exists; remove it first or choose another --name")
    if kind == "ray":
        lamp = composed.GetPrimAtPath(light) if light and Sdf.Path.IsValidPathString(light) else None
        if not lamp:
            raise SceneError(f"--light {light}: no such prim")
        if not lamp.HasAPI(UsdLux.LightAPI):
            raise SceneError(f"--light {light}: is a {lamp.GetTypeName() or 'typeless prim'}, not a light")
    settings = _settings_spec(edit, composed)
    spec = Sdf.PrimSpec(settings, name, Sdf.SpecifierDef, PATTERN_TYPE)
    _set(spec, "usdfog:pattern:kind", _F.Token, kind)
    if kind != "ray":
        _set(spec, "usdfog:pattern:scene:start", _F.Float2, tuple(scene[0]))
    _set(spec, "usdfog:pattern:scene:end", _F.Float2, tuple(scene[1]))
    _set(spec, "usdfog:pattern:target:start", _F.Float2, tuple(target[0]))
    _set(spec, "usdfog:pattern:target:end", _F.Float2, tuple(target[1]))
    if kind == "glow" and rings is not None:
        _set(spec, "usdfog:pattern:rings", _F.Int, int(rings))
    if samples is not None:
        _set(spec, "usdfog:pattern:samples", _F.Int, int(samples))
    if weight is not None:
        _set(spec, "usdfog:pattern:weight", _F.Float, float(weight))
    if kind == "ray":
        _set_targets(spec, "usdfog:pattern:light", [light])
    _save(edit, path, new)
    return prim_path


def remove_pattern(stage_path, name: str, layer=None) -> str:
    edit, path, new = _edit_layer(stage_path, layer)
    prim_path = Sdf.Path(f"{SETTINGS_PATH}/{name}") if _NAME.match(name) else None
    spec = edit.GetPrimAtPath(prim_path) if prim_path and not new else None
    if not spec:
        where = path if layer is not None else stage_path
        raise SceneError(f"{where}: no pattern {name!r} under {SETTINGS_PATH}")
    del edit.GetPrimAtPath(SETTINGS_PATH).nameChildren[name]
    _save(edit, path, new)
    return str(prim_path)


def configure(stage_path, *, layer=None, target=None, colorspace=None, camera=None, scene_resolution=None,
              alpha=None, beta=None, lights=None) -> str:
    """Author the /UsdFogFit settings that are given (others are left as they are)."""
    edit, path, new = _edit_layer(stage_path, layer)
    settings = _settings_spec(edit, _composed(stage_path, layer, new))
    if target is not None:
        target = pathlib.Path(target).resolve()
        # Asset paths are anchored to their layer; write it relative so the set-up moves with its files.
        relative = os.path.relpath(target, path.resolve().parent)
        _set(settings, "usdfog:fit:target", _F.Asset, Sdf.AssetPath(_dot_relative(relative)), uniform=False)
    if colorspace is not None:
        _set(settings, "usdfog:fit:targetColorSpace", _F.String, colorspace)
    if camera is not None:
        _set_targets(settings, "usdfog:fit:camera", [camera])
    if scene_resolution is not None:
        _set(settings, "usdfog:fit:sceneResolution", _F.Int2, Gf.Vec2i(*scene_resolution))
    if alpha is not None:
        _set(settings, "usdfog:fit:alpha", _F.Float, float(alpha))
    if beta is not None:
        _set(settings, "usdfog:fit:beta", _F.Float, float(beta))
    if lights is not None:
        _set_targets(settings, "usdfog:fit:lights", lights)
    _save(edit, path, new)
    return SETTINGS_PATH


def _dot_relative(relative: str) -> str:
    # A bare "x/y.usda" is a search path for the default resolver; "./x/y.usda" is anchored.
    return relative if relative.startswith(("./", "../", "/")) else "./" + relative


# -- the fit's override layer -----------------------------------------------------------------------

# The fitted attributes' schema types; anything else the fit writes is a float.
_FIT_TYPES = {"inputs:color": _F.Color3f}


def _vt(value):
    """Provenance values as USD dictionaries take them: lists of strings as string arrays, None as "none"."""
    if isinstance(value, dict):
        return {k: _vt(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return Vt.StringArray([str(v) for v in value])
    return "none" if value is None else value


LIGHT_UNITS = ("SphereLight: radiant intensity I = pi r^2 L (L/4 with inputs:normalize), "
               "L = intensity * 2^exposure * color; DistantLight: illuminance E = L (normalize or angle 0)")


def provenance(summary, scene, target, job, hashes: dict[str, str]) -> dict:
    """The layer's record of how it was made, from the job's typed summary (usdfog.job.FitSummary)."""
    from .. import __version__
    return {
        "version": __version__,
        "stage": str(pathlib.Path(job.stage).resolve()),
        "layers": [str(pathlib.Path(p).resolve()) for p in job.layers],
        "target": str(pathlib.Path(target.path).resolve()),
        "targetColorSpace": target.colorspace,
        "sha256": hashes,
        "camera": scene.camera.path,
        "time": "default" if job.time is None else job.time,
        "method": summary.method,
        "start": job.options.start,
        "objectiveInitial": summary.objective_initial,
        "objectiveFinal": summary.objective_final,
        "objectiveThreshold": summary.threshold,
        "evaluations": summary.evaluations,
        "seconds": round(summary.seconds, 3),
        "status": summary.status,
        "message": summary.message,
        "undetermined": {k: f"{h.value:.9g} (kept at the {h.kept} value){h.trade_note}"
                         for k, h in summary.undetermined.items()},
        "lightUnits": LIGHT_UNITS,
        "model": summary.model.to_json(),
    }


def write_fit_layer(path, stage: Usd.Stage, overrides: dict[str, dict[str, object]], provenance: dict) -> pathlib.Path:
    """An anonymous layer of `over` opinions, exported atomically to `path`.

    overrides: prim path -> {attribute name: value}. Lights inside instances get
    `instanceable = false` on their instance root, since opinions under an instance are ignored.
    """
    path = pathlib.Path(path)
    layer = Sdf.Layer.CreateAnonymous(".usda")
    with Sdf.ChangeBlock():
        for prim_path, attrs in overrides.items():
            prim = stage.GetPrimAtPath(prim_path)
            if prim and prim.IsInstanceProxy():
                root = prim
                while not root.IsInstance():
                    root = root.GetParent()
                Sdf.CreatePrimInLayer(layer, root.GetPath()).instanceable = False
            spec = Sdf.CreatePrimInLayer(layer, prim_path)
            for name, value in attrs.items():
                type_name = _FIT_TYPES.get(name, _F.Float)
                value = Gf.Vec3f(*value) if type_name == _F.Color3f else float(value)
                Sdf.AttributeSpec(spec, name, type_name).default = value
    layer.customLayerData = {"usdfog": _vt(provenance)}
    layer.comment = "usdfog fit: sublayer this into the shot (strongest first) to apply the fitted fog and lights."
    metadata = layer.pseudoRoot
    metadata.SetInfo("metersPerUnit", UsdGeom.GetStageMetersPerUnit(stage))
    metadata.SetInfo("upAxis", UsdGeom.GetStageUpAxis(stage))
    metadata.SetInfo("timeCodesPerSecond", stage.GetTimeCodesPerSecond())
    metadata.SetInfo("framesPerSecond", stage.GetFramesPerSecond())
    default = stage.GetDefaultPrim()
    roots = [p.name for p in layer.rootPrims]
    if default and default.GetName() in roots:
        layer.defaultPrim = default.GetName()
    elif roots:
        layer.defaultPrim = roots[0]
    _export(layer, path)
    return path


def check_shot(shot_path, stage: Usd.Stage) -> Sdf.Layer:
    """The shot layer `--into` will edit; refuse one that does not compose the stage."""
    shot = open_layer(shot_path, "shot")
    stage_real = os.path.realpath(stage.GetRootLayer().realPath)
    if os.path.realpath(shot.realPath) == stage_real:
        raise InputError(f"--into {shot_path}: is the stage itself; usdfog never modifies its input stage")
    if not os.access(shot.realPath, os.W_OK):
        raise OutputError(f"--into {shot_path}: not writable")
    composed = Usd.Stage.Open(shot)  # keep it alive: its layers expire with it
    used = {os.path.realpath(l.realPath) for l in composed.GetUsedLayers() if l.realPath}
    if stage_real not in used:
        raise InputError(f"--into {shot_path}: does not compose the stage {stage.GetRootLayer().realPath}")
    return shot


def insert_sublayer(shot: Sdf.Layer, layer_path, fitted: list[str]) -> list[str]:
    """Make `layer_path` the shot's strongest sublayer (idempotent); return warnings about opinions in
    the shot's root layer that still win over fitted attributes (`fitted`: "prim.attr" paths)."""
    layer_real = os.path.realpath(layer_path)
    relative = _dot_relative(os.path.relpath(layer_real, os.path.dirname(shot.realPath)))
    keep = [p for p in shot.subLayerPaths
            if os.path.realpath(Sdf.ComputeAssetPathRelativeToLayer(shot, p)) != layer_real]
    shot.subLayerPaths = [relative] + keep
    if not shot.Save():
        raise OutputError(f"{shot.realPath}: cannot save")
    warnings = []
    composed = Usd.Stage.Open(shot)
    for attr_path in fitted:
        attr = composed.GetAttributeAtPath(attr_path)
        stack = attr.GetPropertyStack() if attr else []
        if stack and stack[0].layer == shot:
            warnings.append(f"{shot.realPath}: its own opinion on {attr_path} still wins over the fitted value")
    return warnings
