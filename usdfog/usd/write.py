"""Everything usdfog writes to USD: control patterns, fit settings, the override layer, and its
insertion into a shot. Files are written whole or not at all (a temporary sibling, then rename)."""

from __future__ import annotations

import contextvars
import dataclasses
import functools
import datetime
import getpass
import os
import pathlib
import socket

import numpy as np
from pxr import Gf, Pcp, Sdf, Usd, UsdGeom, Vt

from .. import images, limits, paths, rules
from ..errors import InputError, OutputError, SceneError
from ..outputs import atomic_path, check_writable, edit_lock
from ..scene import ALBEDO, AMBIENT, DENSITY_SCALE, EXTINCTION, Fitted, Override
from .read import PATTERN_TYPE, SETTINGS_PATH, SETTINGS_TYPE, pattern_fallbacks, prim_type, read_fit_settings, read_time
from .stage import check_readable, named, open_layer, open_stage, quiet, reload, used_files

_F = Sdf.ValueTypeNames


def _export(layer: Sdf.Layer, path: pathlib.Path):
    with atomic_path(path) as tmp:
        if not layer.Export(tmp):
            raise OutputError(f"{path}: cannot write the layer")


_CHECKING = contextvars.ContextVar("usdfog_pattern_check", default=False)


def _locked(edit):
    """A pattern edit under its layer's lock (edit_lock), read afresh from disk: two at once both land.
    It runs once without writing first, so that input it refuses leaves no lock file behind."""
    @functools.wraps(edit)
    def run(stage_path, *args, layer=None, **kwargs):
        token = _CHECKING.set(True)
        try:
            edit(stage_path, *args, layer=layer, **kwargs)
        finally:
            _CHECKING.reset(token)
        with edit_lock(layer if layer is not None else stage_path):
            return edit(stage_path, *args, layer=layer, **kwargs)
    return run


def _edit_layer(stage_path, layer_path) -> tuple[Sdf.Layer, pathlib.Path, bool]:
    """The layer patterns are written to: the stage's root layer, or `layer_path` (new when missing),
    as it is on disk now (another process may have edited it since this one opened it)."""
    if layer_path is None:
        layer = open_layer(stage_path)
        reload(layer)                # also drops a check's or a failed edit's changes in memory
        return layer, pathlib.Path(named(layer.realPath)), False
    path = pathlib.Path(layer_path)
    if path.exists():
        layer = open_layer(path, "layer")
        reload(layer)                # also drops a check's or a failed edit's changes in memory
        return layer, path, False
    if not path.suffix.lstrip(".") or not Sdf.FileFormat.FindByExtension(path.suffix.lstrip(".")):
        raise OutputError(f"{path}: not a USD layer name (use .usda, .usdc or .usd)")
    return Sdf.Layer.CreateAnonymous(path.suffix), path, True


def _save(layer: Sdf.Layer, path: pathlib.Path, new: bool):
    """Write the edited layer atomically (Sdf's Save writes in place); nothing while _locked checks."""
    check_writable(path)
    if _CHECKING.get():
        return
    _export(layer, path)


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


def _composed(stage_path, layer_path, new: bool, sidecar: bool = True) -> Usd.Stage:
    """The stage with the layer being edited; `sidecar` False where that layer is a staged copy of
    the stage's sidecar (the draw page's Save), which stands in for the sidecar."""
    return open_stage(stage_path, [] if (layer_path is None or new) else [layer_path], sidecar=sidecar)


@_locked
def add_pattern(stage_path, kind: str, scene, target, *, light: str | None = None, rings: int | None = None,
                samples: int | None = None, weight: float | None = None, name: str | None = None, layer=None,
                colour: images.Colour = images.DEFAULT) -> str:
    """Author a FogControlPattern under /UsdFogFit; returns its prim path. rings, samples and weight
    are authored only when given: otherwise the schema's fallbacks apply."""
    return add_patterns.__wrapped__(stage_path, [dict(kind=kind, scene=scene, target=target, light=light, rings=rings,
                                                      samples=samples, weight=weight, name=name)], layer=layer,
                                   colour=colour)[0]


@_locked
def add_patterns(stage_path, patterns: list[dict], layer=None, sidecar: bool = True,
                 colour: images.Colour = images.DEFAULT) -> list[str]:
    """Author several FogControlPatterns at once (each as add_pattern's keyword arguments, with
    `kind`, `scene` and `target`), checked one after the other as add_pattern checks one, in one
    write of the layer: the draw page's Save of many patterns reads the stage once, not once each.
    `colour`: the request's colour choice, which the scene is read in (read.read_stage)."""
    edit, path, new = _edit_layer(stage_path, layer)
    composed = _composed(stage_path, layer, new, sidecar)
    setup = _setup(composed, any(p["kind"] == "ray" for p in patterns), colour)
    fallback = pattern_fallbacks()
    settings = None
    written = []
    for p in patterns:
        kind, scene, target, light = p["kind"], p["scene"], p["target"], p.get("light")
        rings, samples, weight = p.get("rings"), p.get("samples"), p.get("weight")
        if kind == "ray" and target[0] is None:       # the start left out: the light's pixel
            # The refusal names the pattern it would have made (check_pattern names it again, the same).
            prim = f"{SETTINGS_PATH}/{rules.check_name(p.get('name'), kind, setup.taken)}"
            target = [rules.ray_target_start(light, setup, prim), target[1]]
        request = rules.Request(kind, tuple(map(tuple, scene)), tuple(map(tuple, target)),
                                rings or fallback["rings"], samples or fallback["samples"], light, p.get("name"))
        name = rules.check_pattern(request, setup)
        prim_path = f"{SETTINGS_PATH}/{name}"
        setup = dataclasses.replace(setup, taken=setup.taken | {name}, count=setup.count + 1, points=setup.points +
                                    limits.pattern_points(kind, request.rings, request.samples))
        if settings is None:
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
        written.append(prim_path)
    _save(edit, path, new)
    return written


def _setup(composed: Usd.Stage, rays: bool, colour: images.Colour) -> rules.Setup:
    """What new patterns are checked against (usdfog.rules): the stage's patterns and their names,
    the scene image at the fit's scene resolution (or the camera's default), the target when the
    settings name one that can be read, and (for `rays`) the lights as usdfog reads them. The scene
    is read only where a size or a light needs it."""
    from .. import camera as cam
    from ..images import image_size
    from .read import read_stage

    held = read_fit_settings(composed)
    taken = {p.GetName() for p in composed.GetPrimAtPath(SETTINGS_PATH).GetChildren()} \
        if composed.GetPrimAtPath(SETTINGS_PATH) else set()
    patterns = held.patterns if held else ()
    size = held.scene_resolution if held and held.scene_resolution else None
    target_size = image_size(held.target) if held and held.target and os.path.isfile(held.target) else None
    lights = {}
    if size is None or rays:
        scene = read_stage(composed, camera=held.camera if held else None, colour=colour)
        size = size or cam.default_resolution(scene.camera)
        lights = rules.lights_of(scene, size) if rays else {}

    return rules.Setup(scene_size=size, target_size=target_size, lights=lights, prim_type=prim_type(composed),
                       taken=frozenset(taken), count=len(patterns),
                       points=sum(limits.pattern_points(p.kind, p.rings, p.samples) for p in patterns))


@_locked
def remove_pattern(stage_path, name: str, layer=None) -> str:
    return remove_patterns.__wrapped__(stage_path, [name], layer=layer)[0]


@_locked
def remove_patterns(stage_path, names: list[str], layer=None) -> list[str]:
    """Remove control patterns from the layer, in one write of it."""
    edit, path, new = _edit_layer(stage_path, layer)
    removed = []
    for name in names:
        prim_path = Sdf.Path(f"{SETTINGS_PATH}/{name}") if rules.valid_name(name) else None
        spec = edit.GetPrimAtPath(prim_path) if prim_path and not new else None
        if not spec:
            where = path if layer is not None else stage_path
            raise SceneError(f"{where}: no pattern {name!r} under {SETTINGS_PATH}")
        del edit.GetPrimAtPath(SETTINGS_PATH).nameChildren[name]
        removed.append(str(prim_path))
    _save(edit, path, new)
    return removed


@_locked
def configure(stage_path, *, layer=None, target=None, colorspace=None, camera=None, scene_resolution=None,
              alpha=None, beta=None, objective=None, scattering=None, lights=None, sidecar: bool = True) -> str:
    """Author the /UsdFogFit settings that are given (others are left as they are)."""
    edit, path, new = _edit_layer(stage_path, layer)
    composed = _composed(stage_path, layer, new, sidecar)
    if camera is not None:
        prim = composed.GetPrimAtPath(camera) if Sdf.Path.IsValidPathString(camera) else None
        if not prim:
            raise SceneError(f"--camera {camera}: no such prim")
        if not prim.IsA(UsdGeom.Camera):
            raise SceneError(f"--camera {camera}: is a {prim.GetTypeName() or 'typeless prim'}, not a Camera")
    if lights:      # the lights usdfog renders, as the page and the fit check them
        rules.check_fit_lights(lights, _setup(composed, True, images.DEFAULT))
    if alpha is not None or beta is not None:     # with the weight left as the stage has it
        held = composed.GetPrimAtPath(SETTINGS_PATH)
        stage_value = lambda name: held.GetAttribute(f"usdfog:fit:{name}").Get() if held else None
        weights = [given if given is not None else stage_value(name) for name, given in (("alpha", alpha), ("beta", beta))]
        if None not in weights:
            rules.check_weights(*map(float, weights))
    if target is not None:
        check_readable(pathlib.Path(target), "target image")
    settings = _settings_spec(edit, composed)
    if target is not None:
        target = pathlib.Path(target).resolve()
        # Asset paths are anchored to their layer; write it relative so the set-up moves with its files.
        relative = os.path.relpath(target, path.resolve().parent)
        if not paths.is_utf8(relative):    # an asset path is UTF-8 text in the layer
            raise InputError(f"{target}: the name is not UTF-8, and the layer stores the target by name "
                             "(USD's text is UTF-8); rename it")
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
    if objective is not None:
        _set(settings, "usdfog:fit:objective", _F.Token, objective)
    if scattering is not None:
        _set(settings, "usdfog:fit:scattering", _F.Token, scattering)
    if lights is not None:
        _set_targets(settings, "usdfog:fit:lights", lights)
    _save(edit, path, new)
    return SETTINGS_PATH


def _dot_relative(relative: str) -> str:
    # A bare "x/y.usda" is a search path for the default resolver; "./x/y.usda" is anchored.
    return relative if relative.startswith(("./", "../", "/")) else "./" + relative


# -- the fit's override layer -----------------------------------------------------------------------

# The fitted attributes' value types (scene.Fitted.type) as Sdf's.
_SDF_TYPES = {"float": _F.Float, "color3f": _F.Color3f, "token": _F.Token}


def _vt(value):
    """Provenance values as USD dictionaries take them: lists of strings as string arrays, None as "none"."""
    if isinstance(value, dict):
        return {k: _vt(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return Vt.StringArray([str(v) for v in value])
    return "none" if value is None else value


LIGHT_UNITS = ("L = intensity * 2^exposure * color (in linear Rec.709); SphereLight: radiant intensity "
               "I = pi r^2 L (L/4 with inputs:normalize); DistantLight: illuminance E = L (normalize or angle 0, "
               "else pi sin^2(angle/2) L); RectLight, DiskLight, CylinderLight: L times the emitting area A "
               "(L with inputs:normalize), shared out among point cells of the surface; DomeLight: 4 pi L, "
               "shared out among directions")


def _relative(path, base: pathlib.Path) -> str:
    """`path` relative to the directory `base` where it can be (the same file system), else absolute."""
    real = os.path.realpath(path)
    try:
        if os.stat(real).st_dev == os.stat(base).st_dev:
            return _dot_relative(os.path.relpath(real, base))
    except OSError:
        pass
    return real


def check_recordable(out: pathlib.Path, inputs, into: pathlib.Path | None = None):
    """Refuse, before a fit, an input whose name the fit layer's provenance cannot hold: it records
    every input by its path relative to the layer (`provenance`), and USD's text is UTF-8, which a
    name from a Latin-1 file system is not (paths.py). The same for the layer's own path relative to
    an `--into` shot, which lists it. (Rendering, inspecting and the pattern commands take such
    names; they record none.)"""
    base = pathlib.Path(os.path.realpath(out)).parent
    for path in inputs:
        if not paths.is_utf8(_relative(path, base)):
            raise InputError(f"{path}: the name is not UTF-8, and a fit records its inputs by name in its "
                             "layer (USD's text is UTF-8); rename it")
    if into is not None and not paths.is_utf8(_relative(out, pathlib.Path(os.path.realpath(into)).parent)):
        raise OutputError(f"{out}: the name is not UTF-8, and --into lists the layer by name in "
                          f"{into} (USD's text is UTF-8); give --out a UTF-8 name")


def provenance(summary, scene, target, job, hashes: dict[str, str], out: pathlib.Path, time: float | None) -> dict:
    """The layer's record of how it was made, from the job's typed summary (usdfog.job.FitSummary);
    paths relative to the layer's directory where they can be."""
    from .. import __version__
    base = pathlib.Path(os.path.realpath(out)).parent
    mpu = scene.meters_per_unit
    polish = {} if getattr(summary, "polish", None) is None else {"polish": summary.polish_json()}
    return {
        "version": __version__,
        "user": getpass.getuser(),
        "host": socket.gethostname(),
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "stage": _relative(job.stage, base),
        "layers": [_relative(p, base) for p in job.layers],
        "target": _relative(target.path, base),
        "targetColorSpace": target.colorspace,
        "sha256": {_relative(p, base): digest for p, digest in hashes.items()},
        "camera": scene.camera.path,
        "time": "default" if time is None else time,
        "mediumUnits": {**({DENSITY_SCALE.name: "a factor on the density grid's values, which are per scene unit "
                                                f"(metersPerUnit {mpu:g}: x / {mpu:g} per metre)"}
                           if scene.medium is not None and scene.medium.grid is not None else
                           {EXTINCTION.name: f"per scene unit (metersPerUnit {mpu:g}: x / {mpu:g} per metre)"}),
                        ALBEDO.name: "ratio", AMBIENT.name: "nits"},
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
        "conditional": {k: c.note(k) for k, c in summary.conditional.items()},
        "misfit": summary.misfit[0],
        "onLightSurfaces": summary.on_light_surfaces,   # pattern -> light -> samples left out
        "lightUnits": LIGHT_UNITS,
        "model": summary.model.to_json(),
        **polish,       # the path-traced polish's record, the fast fit's values among it
    }


def sequence_provenance(frames, smooth: float, seconds: float) -> dict:
    """What a sequence adds to the provenance (`frames`: (frame, FitSummary) in order): the overall
    status, and each frame's."""
    bad = [f for f, s in frames if not s.converged]
    return {
        "frames": {str(f): {"status": s.status, "objectiveFinal": s.objective_final, "evaluations": s.evaluations,
                            "seconds": round(s.seconds, 3)} for f, s in frames},
        "frameRange": f"{frames[0][0]}-{frames[-1][0]} ({len(frames)} frames)",
        "smooth": smooth,
        "status": "converged" if not bad else dict(frames)[bad[0]].status,
        "message": f"{len(frames) - len(bad)} of {len(frames)} frames converged",
        "evaluations": sum(s.evaluations for _, s in frames),
        "seconds": round(seconds, 3),
    }


def fit_time(stage: Usd.Stage, time: float | None) -> float | None:
    """The time code a fit reads and writes at: every command's (read.read_time)."""
    return read_time(stage, time)


def fit_layer(stage: Usd.Stage, frames: dict[float | None, tuple[Override, ...]], provenance: dict,
              place: "ShotPlace | None" = None) -> tuple[Sdf.Layer, list[str]]:
    """An anonymous layer of `over` opinions (`export` writes it), and warnings.

    frames: time code (None: Default) -> the overrides (scene.Fitted says how each is written), authored where `place`
    puts the stage's prims (a shot that references the stage under another prim). One fit at one time
    writes a default value, unless the stage animates the attribute: then the stage's time samples
    with the one at the fit's time replaced (a single sample in a stronger layer would hold for every
    frame); without a time such an attribute gets a default, which does (warned). A sequence writes a
    time sample at every frame it fitted, over the stage's own samples where it has them, and the
    first frame's value as the default (what a reader at the Default time sees). Lights
    inside instances get `instanceable = false` on their instance root, since opinions under an
    instance are ignored (warned). The stage's metersPerUnit and upAxis are written where it authors
    them.
    """
    layer = Sdf.Layer.CreateAnonymous(".usda")
    where = place.map if place is not None else (lambda path: path)
    warnings = []
    by_attribute: dict[str, dict[Fitted, dict[float | None, object]]] = {}
    for time, overrides in frames.items():
        for o in overrides:
            by_attribute.setdefault(o.prim, {}).setdefault(o.attribute, {})[time] = o.value
    sequence = len(frames) > 1
    with Sdf.ChangeBlock():
        for prim_path, attrs in by_attribute.items():
            prim = stage.GetPrimAtPath(prim_path)
            if prim and prim.IsInstanceProxy():
                root = prim
                while not root.IsInstance():
                    root = root.GetParent()
                Sdf.CreatePrimInLayer(layer, where(str(root.GetPath()))).instanceable = False
                warnings.append(f"{root.GetPath()}: is instanceable; the layer sets instanceable = false on it "
                                f"so that the fitted values under it ({prim_path}) apply")
            spec = Sdf.CreatePrimInLayer(layer, where(prim_path))
            for attribute, values in attrs.items():
                name, type_name = attribute.name, _SDF_TYPES[attribute.type]
                time, value = next(iter(values.items()))
                if attribute.written == "uniform":      # one value for every frame
                    Sdf.AttributeSpec(spec, name, type_name, Sdf.VariabilityUniform).default = value
                    continue
                convert = (lambda v: Gf.Vec3f(*v)) if type_name == _F.Color3f else float
                attr_spec = Sdf.AttributeSpec(spec, name, type_name)
                source = prim.GetAttribute(name) if prim else None
                samples = source.GetTimeSamples() if source else []
                if (samples or sequence) and time is not None:
                    for t in samples:
                        layer.SetTimeSample(attr_spec.path, t, source.Get(t))
                    for t, v in values.items():
                        layer.SetTimeSample(attr_spec.path, t, convert(v))
                    if sequence:
                        # A reader at the Default time (an application without a frame, a
                        # stage with no time range) sees the fitted look: the first frame's.
                        attr_spec.default = convert(value)
                else:
                    attr_spec.default = convert(value)
                    if samples:
                        warnings.append(f"{prim_path}.{name} is animated; the fitted value (read at Default "
                                        "time) overrides every frame: fit with --time to keep the animation")
    layer.customLayerData = {"usdfog": _vt(provenance)}
    layer.comment = "usdfog fit: sublayer this into the shot (strongest first) to apply the fitted fog and lights."
    metadata = layer.pseudoRoot
    root_layer = stage.GetRootLayer()
    for key, value in (("metersPerUnit", UsdGeom.GetStageMetersPerUnit(stage)), ("upAxis", UsdGeom.GetStageUpAxis(stage))):
        if root_layer.pseudoRoot.HasInfo(key):
            metadata.SetInfo(key, value)
    metadata.SetInfo("timeCodesPerSecond", stage.GetTimeCodesPerSecond())
    metadata.SetInfo("framesPerSecond", stage.GetFramesPerSecond())
    default = stage.GetDefaultPrim()
    roots = [p.name for p in layer.rootPrims]
    if default and default.GetName() in roots:
        layer.defaultPrim = default.GetName()
    elif roots:
        layer.defaultPrim = roots[0]
    return layer, warnings


def add_fog_material(layer: Sdf.Layer, stage: Usd.Stage, media: dict, meters_per_unit: float,
                     place: "ShotPlace | None" = None):
    """The medium in renderers' terms (materialx.py) into `layer`, beside the fog Volume of `stage`
    (where `place` puts it in a shot). `media`: time code (None: Default) -> the fitted medium; a
    sequence's coefficients are time samples at its frames."""
    from . import materialx
    time, medium = next(iter(media.items()))
    volume = stage.GetPrimAtPath(medium.path)
    local = UsdGeom.Xformable(volume).GetLocalTransformation(Usd.TimeCode.Default() if time is None else time)
    path = Sdf.Path(place.map(medium.path) if place else medium.path)
    edit = Usd.Stage.Open(layer)
    materialx.author(edit, medium, meters_per_unit, str(path), np.array(local).T)
    if len(media) > 1:
        materialx.animate(edit, str(path), media, meters_per_unit)
    # Defining the new prims defined their ancestors in this layer too: they are the stage's (or the
    # shot's) prims, which the layer only overrides.
    for ancestor in path.GetParentPath().GetPrefixes():
        layer.GetPrimAtPath(ancestor).specifier = Sdf.SpecifierOver


def export_fog(stage_path, layers, out: pathlib.Path, time: float | None = None,
               colour: images.Colour = images.DEFAULT) -> pathlib.Path:
    """`usdfog export`: a layer with the stage's medium as a box and a MaterialX volume material
    (the stage read in `colour`, the request's colour choice)."""
    from .read import read_stage
    stage = open_stage(stage_path, layers)
    if os.path.realpath(out) in used_files(stage):
        raise OutputError(f"{out}: is a layer of the stage; usdfog never overwrites its inputs")
    scene = read_stage(stage, time=fit_time(stage, time), colour=colour)
    if scene.medium is None:
        raise SceneError(f"{stage_path}: no Volume with FogMediumAPI to export")
    layer = Sdf.Layer.CreateAnonymous(".usda")
    layer.comment = "usdfog export: the fog medium as a box with a MaterialX volume material; sublayer it."
    add_fog_material(layer, stage, {fit_time(stage, time): scene.medium}, scene.meters_per_unit)
    with atomic_path(out) as tmp:
        export(layer, pathlib.Path(tmp), out)
    return out


def export(layer: Sdf.Layer, path: pathlib.Path, target: pathlib.Path | None = None):
    """Write `layer` to `path` as it stands (a staged temporary file; `target` names the file it will
    become, for messages)."""
    if not layer.Export(str(path)):
        raise OutputError(f"{target or path}: cannot write the layer")


@dataclasses.dataclass(frozen=True)
class ShotPlace:
    """Where the stage's prims appear in a shot: `stage_root` (a prim path of the stage, "/" for the
    whole stage in the shot's own layer stack) at `shot_root`."""

    stage_root: str = "/"
    shot_root: str = "/"

    def map(self, path: str) -> str:
        """The shot's path of the stage's prim or property `path`."""
        if self.stage_root == "/":
            return path if self.shot_root == "/" else self.shot_root + path
        if path != self.stage_root and not path.startswith(self.stage_root + "/") \
                and not path.startswith(self.stage_root + "."):
            raise SceneError(f"{path}: is not under {self.stage_root}, which the --into shot brings in at {self.shot_root}")
        return self.shot_root + path[len(self.stage_root):]


def _shot_place(composed: Usd.Stage, stage: Usd.Stage, shot_path) -> ShotPlace:
    """How the shot brings the stage in: in its layer stack (sublayers: paths as they are), or by one
    reference or payload (paths under the prim that holds it). Several places, or only deeper in
    another asset, are refused: a layer of overs cannot follow them."""
    stage_real = os.path.realpath(stage.GetRootLayer().realPath)
    if stage_real in {os.path.realpath(l.realPath) for l in composed.GetLayerStack() if l.realPath}:
        return ShotPlace()
    places = []
    for prim in Usd.PrimRange.Stage(composed, Usd.TraverseInstanceProxies()):
        for arc in Usd.PrimCompositionQuery(prim).GetCompositionArcs():
            if arc.GetArcType() not in (Pcp.ArcTypeReference, Pcp.ArcTypePayload) or arc.IsAncestral():
                continue
            root = arc.GetTargetNode().layerStack.identifier.rootLayer
            if root.realPath and os.path.realpath(root.realPath) == stage_real:
                places.append(ShotPlace(str(arc.GetTargetPrimPath()), str(prim.GetPath())))
    if len(places) != 1:
        where = ", ".join(p.shot_root for p in places) or "no prim of its own"
        raise SceneError(f"--into {shot_path}: brings the stage in at {where}; a fit layer can follow one "
                         "sublayer, reference or payload of it (fit into the asset's own layer stack instead)")
    return places[0]


def check_shot(shot_path, stage: Usd.Stage) -> tuple[Sdf.Layer, dict[str, str], ShotPlace]:
    """The shot layer `--into` will edit, the files it composes (real path -> identifier) but earlier
    fit layers, and where the stage's prims appear in it; refuse a shot that cannot be written or
    does not compose the stage. The shot may be the stage's own root layer (a stage that is its
    shot takes its own fit: only its sublayer list changes; own_fits_muted first)."""
    shot = open_layer(shot_path, "shot")
    stage_real = os.path.realpath(stage.GetRootLayer().realPath)
    try:
        check_writable(pathlib.Path(shot.realPath))
    except OutputError:
        raise OutputError(f"--into {shot_path}: not writable") from None
    composed = open_stage(shot_path)
    used = used_files(composed)
    if stage_real not in used:
        raise InputError(f"--into {shot_path}: does not compose the stage {stage.GetRootLayer().realPath}")
    # Earlier fit layers the shot lists (usdfog provenance in their layer data) are its own outputs:
    # a re-fit may replace one. The rest of what it composes is input.
    with quiet():
        fits = {os.path.realpath(l.realPath) for l in composed.GetUsedLayers()
                if l.realPath and "usdfog" in l.customLayerData}
    return shot, {real: name for real, name in used.items() if real not in fits}, _shot_place(composed, stage, shot_path)


def own_fits_muted(stage: Usd.Stage) -> list[str]:
    """Mute, in `stage`, the fit layers of its own that its root layer sublayers (a stage that took
    its own fit with `--into` itself): a re-fit reads the shot without them, as it was before any
    fit, and writes one of them anew. Returns their real paths."""
    root = stage.GetRootLayer()
    stage_real = os.path.realpath(root.realPath)
    muted = []
    for entry in root.subLayerPaths:
        real = os.path.realpath(os.path.join(os.path.dirname(stage_real), entry))
        if _fit_of(real, stage_real):
            with quiet():
                layer = Sdf.Layer.FindOrOpen(paths.library_path(real))
            stage.MuteLayer(layer.identifier)
            muted.append(real)
    return muted


def check_applied(shot_path, fitted: tuple[Override, ...], place: ShotPlace, time: float | None) -> list[str]:
    """After writing: the composed shot shows the fitted values at `time` (`fitted`: the stage's
    overrides), but where its root layer has an opinion of its own: those attributes (the
    shot's "prim.attr" paths) are returned, the shot's own opinions overriding the fit. Elsewhere an
    OutputError names the first attribute where it does not."""
    composed = open_stage(shot_path)
    with quiet():
        composed.Reload()            # this process may hold the shot and an earlier layer as they were
    own = composed.GetRootLayer()
    overridden = []
    for o in fitted:
        name, value = o.path, o.value
        attr = composed.GetAttributeAtPath(place.map(name))
        got = attr.Get(Usd.TimeCode.Default() if time is None else time) if attr else None
        shown = got is not None and all(abs(float(a) - float(b)) <= 1e-5 * max(1.0, abs(float(b)))
                                        for a, b in zip(_flat(got), _flat(value)))
        if own.GetAttributeAtPath(place.map(name)):
            if not shown:
                overridden.append(place.map(name))
            continue
        if not shown:
            raise OutputError(f"--into {shot_path}: {place.map(name)} composes to {got}, not the fitted {value}")
    return overridden


def _flat(value):
    return list(value) if hasattr(value, "__len__") else [value]


def insert_sublayer(shot_path, staged: pathlib.Path, layer_path, fitted: list[str], stage_path) -> list[str]:
    """Write to `staged` the shot as it is on disk now (call it under `edit_lock`) with `layer_path` as
    its sublayer: in the place of an earlier fit layer of the same stage (`stage_path`), never
    stacked on it, else first (the strongest); return warnings, about opinions in the shot's root layer that
    still win over fitted attributes (`fitted`: "prim.attr" paths) among them. A .usda shot is edited
    in its text (header.py): only the sublayer list changes, every other byte is kept. Any other
    (a crate file) goes through Sdf, which writes it anew (warned)."""
    from . import header
    shot_real = os.path.realpath(shot_path)
    with quiet():
        # Fresh from disk, not the registry's copy; its name is UTF-8 (check_recordable), its folder may not be.
        shot = Sdf.Layer.OpenAsAnonymous(paths.library_path(shot_real))
    if shot is None:
        raise InputError(f"--into {shot_path}: not a readable USD file")
    base = os.path.dirname(shot_real)
    layer_real = os.path.realpath(layer_path)
    relative = _dot_relative(os.path.relpath(layer_real, base))
    stage_real = os.path.realpath(stage_path)

    def replaces(entry: str) -> bool:
        real = os.path.realpath(os.path.join(base, entry))
        return real == layer_real or _fit_of(real, stage_real)

    # The layer in the first earlier fit's place (where a person may have moved it), the other
    # earlier fits gone; else first: as header.with_sublayer edits the text.
    listed = list(shot.subLayerPaths)
    first = next((k for k, p in enumerate(listed) if replaces(p)), None)
    wanted = [relative] + listed if first is None else \
        [relative if k == first else p for k, p in enumerate(listed) if k == first or not replaces(p)]
    warnings = []
    with open(shot_real, "rb") as f:
        raw = f.read()
    edited = None
    if raw.startswith(b"#usda"):
        try:
            text = header.with_sublayer(raw.decode("utf-8"), relative, replaces)
            check = Sdf.Layer.CreateAnonymous(".usda")
            with quiet():
                parsed = check.ImportFromString(text)
            if parsed and list(check.subLayerPaths) == wanted:
                edited = text.encode("utf-8")
        except (header.HeaderError, UnicodeDecodeError):
            pass
        if edited is None:
            warnings.append(f"{shot_real}: its header could not be edited in place; its sublayer list was "
                            "edited through USD, which writes the whole file anew (comments and layout go)")
    else:
        warnings.append(f"{shot_real}: not a .usda text file; its sublayer list was edited through USD, "
                        "which writes the whole file anew")
    if edited is not None:
        with open(staged, "wb") as f:
            f.write(edited)
    else:
        shot.subLayerPaths = wanted
        export(shot, staged, pathlib.Path(shot_path))
    for attr_path in fitted:
        spec = shot.GetAttributeAtPath(attr_path)
        if spec and (spec.HasDefaultValue() or shot.GetNumTimeSamplesForPath(attr_path)):
            warnings.append(f"{shot_real}: its own opinion on {attr_path} still wins over the fitted value")
    return warnings


def _fit_of(layer_real: str, stage_real: str) -> bool:
    """Whether the file `layer_real` is a fit layer (usdfog's provenance) of the stage `stage_real`."""
    if not os.path.isfile(layer_real):
        return False
    with quiet():
        layer = Sdf.Layer.FindOrOpen(paths.library_path(layer_real))
    record = layer.customLayerData.get("usdfog") if layer else None
    fitted = record.get("stage") if isinstance(record, dict) else None
    return isinstance(fitted, str) and os.path.realpath(
        os.path.join(os.path.dirname(layer_real), fitted)) == stage_real
