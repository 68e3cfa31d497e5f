"""What the draw page holds: the stage's control patterns and fit settings as drafts, checked as
`usdfog pattern add` and `pattern settings` check them, and written back through the same functions
(usdfog.usd.write) on Save only.

Save edits a copy of the one layer it writes (the stage's sidecar, `--layer`, or with `--in-root`
the root layer) in a temporary sibling, under that layer's lock, through `add_pattern`,
`remove_pattern` and `configure`, and renames it over the layer when every edit has succeeded: the
layer changes whole or not at all, and no other file is touched.

A fit from the page fits what the page holds, saved or not: the same edits go to a layer in a
temporary directory, composed over the stage (see `Session.fit_layers`).
"""

from __future__ import annotations

import dataclasses
import math
import os
import pathlib
import re
import shutil
import threading

import numpy as np

from .. import camera as cam
from ..errors import InputError, UsdFogError
from ..images import read_target
from ..outputs import check_writable, edit_lock, temporary_sibling
from ..patterns import KINDS, NO_LENGTH, FitSettings, Pattern, coinciding, inside, sample_points
from ..scene import LOCAL_KINDS
from ..usd import read as usd_read
from ..usd import write as usd_write
from ..usd.stage import open_stage

NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")     # a prim name, as usd/write.py checks it
SETTINGS_PATH = usd_read.SETTINGS_PATH


class RequestError(UsdFogError):
    """A request the page or a script sent that `usdfog pattern ...` would refuse (HTTP 400): its
    message is the CLI's line for the same input."""

    exit_code = 2


class Conflict(UsdFogError):
    """A request that cannot be served in the session's present state (HTTP 409)."""

    exit_code = 4


def schema_fallbacks() -> dict[str, object]:
    """rings, samples and weight of a FogControlPattern that does not author them: the schema's
    fallbacks (schemas/generatedSchema.usda), the one place these defaults live."""
    from pxr import Usd  # the schema registry only; importing usdfog.usd registered the plugin

    definition = Usd.SchemaRegistry().FindConcretePrimDefinition(usd_read.PATTERN_TYPE)
    out = {}
    for key in ("rings", "samples", "weight"):
        name = f"usdfog:pattern:{key}"
        if hasattr(definition, "GetAttributeFallbackValue"):
            value = definition.GetAttributeFallbackValue(name)
        else:
            value = definition.GetAttributeDefinition(name).GetFallbackValue()
        out[key] = float(value) if key == "weight" else int(value)
    return out


@dataclasses.dataclass(frozen=True)
class Draft:
    """A pattern as the page holds it. Points are pixels of their own image; `scene` is
    [start, end] for glow and fog lines and [end] for a ray line (it starts at the light)."""

    name: str
    kind: str
    scene: tuple[tuple[float, float], ...]
    target: tuple[tuple[float, float], tuple[float, float]]
    light: str | None
    rings: int
    samples: int
    weight: float
    locked: bool = False        # composed from a layer Save does not write: shown, not editable

    def same(self, other: "Draft") -> bool:
        """Whether saving this over `other` would change nothing."""
        def key(d):
            return (d.name, d.kind, d.scene, d.target, d.light, d.rings if d.kind == "glow" else None,
                    d.samples, d.weight)
        return key(self) == key(other)

    def pattern(self, start: tuple[float, float] | None) -> Pattern:
        """The plain pattern the fit reads (ray: `start` is the light's projected position)."""
        scene_start = self.scene[0] if self.kind != "ray" else start
        return Pattern(path=f"{SETTINGS_PATH}/{self.name}", kind=self.kind, scene_start=scene_start,
                       scene_end=self.scene[-1], target_start=self.target[0], target_end=self.target[1],
                       rings=self.rings, samples=self.samples, weight=self.weight, light=self.light)


def _draft(p: Pattern, locked: bool = False) -> Draft:
    scene = (p.scene_end,) if p.kind == "ray" else (p.scene_start, p.scene_end)
    return Draft(p.name, p.kind, tuple(tuple(map(float, q)) for q in scene),
                 (tuple(map(float, p.target_start)), tuple(map(float, p.target_end))),
                 p.light, p.rings, p.samples, p.weight, locked)


@dataclasses.dataclass(frozen=True)
class LightInfo:
    path: str
    kind: str
    pixel: tuple[float, float] | None   # projected position in scene-image pixels (None: behind the camera)

    def to_json(self, size) -> dict:
        inside_frame = self.pixel is not None and 0 <= self.pixel[0] <= size[0] and 0 <= self.pixel[1] <= size[1]
        return {"path": self.path, "kind": self.kind, "pixel": None if self.pixel is None else list(self.pixel),
                "in_frame": inside_frame}


# -- checks, with the CLI's messages -----------------------------------------------------------------

def _range_message(option: str, low) -> str:
    # typer's wording for a value below an option's `min`, as `usdfog pattern add` prints it
    return f"{option}: Input should be greater than or equal to {low:g}"


def _points(value, count: int, option: str) -> tuple[tuple[float, float], ...]:
    shape = "X0,Y0:X1,Y1" if count == 2 else "X,Y"
    if value is None:
        raise RequestError(f"{option}: missing (see --help)")
    ok = isinstance(value, (list, tuple)) and len(value) == count and all(
        isinstance(p, (list, tuple)) and len(p) == 2 and all(
            isinstance(c, (int, float)) and not isinstance(c, bool) and math.isfinite(c) for c in p) for p in value)
    if not ok:
        raise RequestError(f"{option}: {_cli_points(value)!r} is not {shape} (pixels)")
    return tuple((float(p[0]), float(p[1])) for p in value)


def _cli_points(value) -> str:
    """A JSON point list written as the CLI's option value, for messages."""
    try:
        return ":".join(",".join(f"{c:g}" for c in p) for p in value)
    except (TypeError, ValueError):
        return str(value)


def _int(body: dict, key: str, low: int, default: int) -> int:
    value = body.get(key)
    if value is None:
        return default
    if isinstance(value, bool) or not isinstance(value, (int, float)) or value != int(value):
        raise RequestError(f"--{key}: Input should be a valid integer")
    if value < low:
        raise RequestError(_range_message(f"--{key}", low))
    return int(value)


def _float(value, option: str, low: float, default: float) -> float:
    if value is None:
        return default
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise RequestError(f"{option}: Input should be a valid number")
    if value < low:
        raise RequestError(_range_message(option, low))
    return float(value)


class Session:
    """One stage, its target and the page's drafts; every method may be called from any thread."""

    def __init__(self, stage, *, target=None, layer=None, camera: str | None = None):
        self.stage = pathlib.Path(stage)
        self.layer = pathlib.Path(layer) if layer is not None else None
        self.target_arg = pathlib.Path(target) if target is not None else None
        self.camera_arg = camera
        self.lock = threading.RLock()
        self.defaults = schema_fallbacks()
        self.load()

    # -- reading ----------------------------------------------------------------------------------

    @property
    def writes(self) -> pathlib.Path:
        """The one file Save writes."""
        return self.layer if self.layer is not None else self.stage

    def _composed(self):
        return open_stage(self.stage, [self.layer] if self.layer is not None and self.layer.exists() else [])

    def load(self):
        """(Re)read the stage: scene, lights, target, saved patterns and settings. The drafts become
        the saved state."""
        with self.lock:
            composed = self._composed()
            settings = usd_read.read_fit_settings(composed)
            camera = self.camera_arg or (settings.camera if settings else None)
            self.scene = usd_read.read_stage(composed, camera=camera)
            del composed
            self.size = (settings.scene_resolution if settings and settings.scene_resolution
                         else cam.default_resolution(self.scene.camera))
            self.resolution_saved = bool(settings and settings.scene_resolution)
            target = self.target_arg or (pathlib.Path(settings.target) if settings and settings.target else None)
            if target is None:
                raise InputError(f"{self.stage}: no target image: give --target or set it with "
                                 "`usdfog pattern settings --target-image`")
            self.target_path = target
            self.target_saved = settings.target if settings else None
            held = settings or FitSettings(path=SETTINGS_PATH, target=None)   # none yet: the defaults
            self.saved_settings = {"target_colorspace": held.target_colorspace, "lights": list(held.lights),
                                   "alpha": held.alpha, "beta": held.beta}
            self.settings = dict(self.saved_settings, lights=list(self.saved_settings["lights"]))
            self.camera_saved = settings.camera if settings else None
            patterns = settings.patterns if settings else ()
            own = self._own_names({p.name for p in patterns})
            self.saved = {p.name: _draft(p) for p in patterns if p.name in own}
            self.drafts = {p.name: _draft(p, locked=p.name not in own) for p in patterns}
            self.lights = tuple(self._light_info(l) for l in self.scene.lights)
            self.read_target_image()

    def _own_names(self, composed: set[str]) -> set[str]:
        """Names of the patterns Save can edit: with `--layer`, those the stage alone does not
        compose (the layer's own); without, every one (the root layer's, as `pattern remove` sees it)."""
        if self.layer is None or not self.layer.exists():
            return composed if self.layer is None else set()
        settings = usd_read.read_fit_settings(open_stage(self.stage))
        return composed - {p.name for p in (settings.patterns if settings else ())}

    def read_target_image(self):
        with self.lock:
            self.target = read_target(self.target_path, self.settings["target_colorspace"])

    def _light_info(self, light) -> LightInfo:
        if not light.local:
            return LightInfo(light.path, light.kind, None)
        pixel, in_front = cam.project(self.scene.camera, *self.size, light.position[None])
        return LightInfo(light.path, light.kind, tuple(float(c) for c in pixel[0]) if in_front[0] else None)

    def light_start(self, path: str | None) -> tuple[float, float] | None:
        for light in self.lights:
            if light.path == path:
                return light.pixel
        return None

    # -- what the page shows ------------------------------------------------------------------------

    def pattern_json(self, d: Draft) -> dict:
        start = self.light_start(d.light) if d.kind == "ray" else None
        out = {"name": d.name, "kind": d.kind, "scene": [list(p) for p in d.scene], "target": [list(p) for p in d.target],
               "light": d.light, "rings": d.rings, "samples": d.samples, "weight": d.weight, "locked": d.locked,
               "scene_start": list(start) if start else (list(d.scene[0]) if d.kind != "ray" else None),
               "saved": d.name in self.saved and self.saved[d.name].same(d)}
        if d.kind == "ray" and start is None:
            out["sample_points"] = {"scene": [], "target": [], "kept": []}
            return out
        scene_pts, target_pts = sample_points(d.pattern(start))
        kept = inside(scene_pts, self.size) & inside(target_pts, self.target.size)
        out["sample_points"] = {"scene": np.round(scene_pts, 3).tolist(), "target": np.round(target_pts, 3).tolist(),
                                "kept": kept.tolist()}
        return out

    def state(self) -> dict:
        with self.lock:
            return {
                "stage": str(self.stage.resolve()),
                "layer": None if self.layer is None else str(self.layer.resolve()),
                "writes": str(self.writes.resolve()),
                "camera": self.scene.camera.path,
                "scene": {"size": list(self.size), "resolution_saved": self.resolution_saved},
                "target": {"path": str(pathlib.Path(self.target_path).resolve()), "size": list(self.target.size),
                           "colorspace": self.target.colorspace},
                "lights": [l.to_json(self.size) for l in self.lights],
                "patterns": [self.pattern_json(d) for d in self.drafts.values()],
                "settings": dict(self.settings, lights=list(self.settings["lights"])),
                "defaults": dict(self.defaults),
                "dirty": self.dirty(),
            }

    def dirty(self) -> bool:
        """Whether Save would write anything."""
        return bool(self._pattern_edits()[0] or self._pattern_edits()[1] or self._settings_edits())

    # -- editing (memory only) ----------------------------------------------------------------------

    def check(self, body, *, replacing: str | None = None) -> Draft:
        """A draft from a JSON pattern, or a RequestError with `usdfog pattern add`'s message."""
        if not isinstance(body, dict):
            raise RequestError("request body: not a JSON object")
        unknown = sorted(set(body) - {"kind", "name", "scene", "target", "light", "rings", "samples", "weight"})
        if unknown:
            raise RequestError(f"{unknown[0]}: no such field (known: kind, name, scene, target, light, rings, "
                               "samples, weight)")
        kind = body.get("kind")
        if kind is None:
            raise RequestError("kind: missing (see --help)")
        if kind not in KINDS:
            raise RequestError(f"kind: Value error, {kind!r} is not one of {', '.join(repr(k) for k in KINDS)}.")
        light = body.get("light")
        if kind == "ray":
            if light is None:
                raise RequestError("--light: a ray pattern needs --light PRIM")
            if not isinstance(light, str):
                raise RequestError(f"--light {light}: no such prim")
            scene = _points(body.get("scene"), 1, "--scene")
        else:
            light = None
            scene = _points(body.get("scene"), 2, "--scene")
        target = _points(body.get("target"), 2, "--target")
        side = coinciding(kind, (scene[0], scene[-1]), target)
        if side is not None:
            raise RequestError(f"--{side}: {_cli_points(body.get(side))!r}: {NO_LENGTH}")
        rings = _int(body, "rings", 1, self.defaults["rings"])
        samples = _int(body, "samples", 1, self.defaults["samples"])
        weight = _float(body.get("weight"), "--weight", 0.0, self.defaults["weight"])
        with self.lock:
            name = body.get("name")
            taken = set(self.drafts) - {replacing}
            if name is None or name == "":
                name = next(f"{kind}{i}" for i in range(1, 10000) if f"{kind}{i}" not in taken)
            elif not isinstance(name, str) or not NAME.match(name):
                raise RequestError(f"--name {name!r}: not a valid prim name (letters, digits, _; not starting "
                                   "with a digit)")
            if name in taken:
                raise RequestError(f"{SETTINGS_PATH}/{name}: a pattern of that name exists; remove it first or "
                                   "choose another --name")
            if kind == "ray":
                self._check_light(light, name)
        return Draft(name, kind, scene, target, light, rings, samples, weight)

    def _check_light(self, light: str, name: str):
        kinds = {l.path: l for l in self.lights}
        if light not in kinds:
            skipped = {s.path: s.reason for s in self.scene.skipped}
            if light in skipped:
                raise RequestError(f"--light {light}: not a light usdfog renders ({skipped[light]})")
            raise RequestError(f"--light {light}: no such prim")
        info = kinds[light]
        if info.kind not in LOCAL_KINDS:
            raise RequestError(f"{SETTINGS_PATH}/{name}: a ray pattern needs a light with a position, "
                               f"{light} is a {info.kind} light")
        if info.pixel is None:
            raise RequestError(f"{SETTINGS_PATH}/{name}: light {light} is behind the camera")

    def add(self, body) -> dict:
        with self.lock:
            draft = self.check(body)
            self.drafts[draft.name] = draft
            return self.pattern_json(draft)

    def replace(self, name: str, body) -> dict:
        """Replace pattern `name` (a rename when the body names another)."""
        with self.lock:
            old = self._editable(name)
            body = dict(body) if isinstance(body, dict) else body
            if isinstance(body, dict):
                body.setdefault("name", name)
                for key in ("kind", "scene", "target", "light", "rings", "samples", "weight"):
                    if key not in body:
                        body[key] = getattr(old, key) if key not in ("scene", "target") else \
                            [list(p) for p in getattr(old, key)]
            draft = self.check(body, replacing=name)
            drafts = {}
            for key, value in self.drafts.items():   # keep the list's order
                drafts[draft.name if key == name else key] = draft if key == name else value
            self.drafts = drafts
            return self.pattern_json(draft)

    def delete(self, name: str) -> str:
        with self.lock:
            self._editable(name)
            del self.drafts[name]
            return f"{SETTINGS_PATH}/{name}"

    def _editable(self, name: str) -> Draft:
        draft = self.drafts.get(name)
        if draft is None:
            raise LookupError(f"{self.writes}: no pattern {name!r} under {SETTINGS_PATH}")
        if draft.locked:
            raise RequestError(f"{SETTINGS_PATH}/{name}: is composed from a layer this session does not write "
                               f"({self.writes} is the one it writes)")
        return draft

    def configure(self, body) -> dict:
        """Change the fit settings the page holds: target_colorspace, lights, alpha, beta."""
        if not isinstance(body, dict):
            raise RequestError("request body: not a JSON object")
        unknown = sorted(set(body) - {"target_colorspace", "lights", "alpha", "beta"})
        if unknown:
            raise RequestError(f"{unknown[0]}: no such setting (known: target_colorspace, lights, alpha, beta)")
        with self.lock:
            new = dict(self.settings, lights=list(self.settings["lights"]))
            if "alpha" in body:
                new["alpha"] = _float(body["alpha"], "--alpha", 0.0, new["alpha"])
            if "beta" in body:
                new["beta"] = _float(body["beta"], "--beta", 0.0, new["beta"])
            if new["alpha"] + new["beta"] == 0:
                raise RequestError(f"{SETTINGS_PATH}: usdfog:fit:alpha and usdfog:fit:beta must be >= 0, not both 0")
            if "lights" in body:
                lights = body["lights"]
                if not isinstance(lights, list) or not all(isinstance(l, str) for l in lights):
                    raise RequestError(f"--fit-light: {lights!r} is not a list of light prim paths")
                known = {l.path for l in self.lights}
                for path in lights:
                    if path not in known:
                        raise RequestError(f"{SETTINGS_PATH}.usdfog:fit:lights: {path} is not a light usdfog renders")
                new["lights"] = list(dict.fromkeys(lights))
            recolour = False
            if "target_colorspace" in body:
                value = body["target_colorspace"]
                if not isinstance(value, str):
                    raise RequestError(f"--target-colorspace: {value!r} is not a colour space name")
                recolour = value != new["target_colorspace"]
                new["target_colorspace"] = value
            old = self.settings
            self.settings = new
            if recolour:
                try:
                    self.read_target_image()
                except UsdFogError as exc:
                    self.settings = old
                    self.read_target_image()
                    raise RequestError(str(exc)) from None
            return dict(new, lights=list(new["lights"]))

    # -- writing ------------------------------------------------------------------------------------

    def _pattern_edits(self) -> tuple[list[str], list[Draft]]:
        """(names to remove from the written layer, drafts to add to it), in the page's order."""
        editable = {n: d for n, d in self.drafts.items() if not d.locked}
        remove = [n for n, d in self.saved.items() if n not in editable or not editable[n].same(d)]
        add = [d for n, d in editable.items() if n not in self.saved or not self.saved[n].same(d)]
        return remove, add

    def _settings_edits(self) -> dict:
        """`configure` arguments for what differs from the saved settings (and what pins the page's
        coordinates: the scene resolution, the target and camera given on the command line)."""
        edits = {}
        for key, arg in (("target_colorspace", "colorspace"), ("alpha", "alpha"), ("beta", "beta")):
            if self.settings[key] != self.saved_settings[key]:
                edits[arg] = self.settings[key]
        if self.settings["lights"] != self.saved_settings["lights"]:
            edits["lights"] = list(self.settings["lights"])
        if not self.resolution_saved:
            edits["scene_resolution"] = tuple(self.size)
        if self.target_arg is not None and (self.target_saved is None or
                                            pathlib.Path(self.target_saved).resolve() != self.target_arg.resolve()):
            edits["target"] = self.target_arg
        if self.camera_arg is not None and self.camera_arg != self.camera_saved:
            edits["camera"] = self.camera_arg
        return edits

    def _apply(self, stage, layer, remove, add, settings):
        """The page's edits through `pattern remove`, `pattern add` and `pattern settings`' code,
        without their locks: they edit a staged copy of this session's own (Save holds the lock)."""
        for name in remove:
            usd_write.remove_pattern.__wrapped__(stage, name, layer=layer)
        for d in add:
            scene = [d.scene[0], d.scene[0]] if d.kind == "ray" else list(d.scene)
            usd_write.add_pattern.__wrapped__(stage, d.kind, scene, list(d.target), light=d.light,
                                              rings=d.rings if d.kind == "glow" else None, samples=d.samples,
                                              weight=d.weight, name=d.name, layer=layer)
        if settings:
            usd_write.configure.__wrapped__(stage, layer=layer, **settings)

    def save(self) -> dict:
        """Write the page's patterns and settings to the layer the page writes (the sidecar, `--layer`
        or the root layer), whole or not at all; returns what was done."""
        with self.lock:
            remove, add = self._pattern_edits()
            settings = self._settings_edits()
            real = self.writes
            if not (remove or add or settings):
                return {"written": None, "removed": [], "added": [], "settings": []}
            check_writable(real)
            staged = temporary_sibling(real)    # a hidden sibling: relative asset paths resolve as in `real`
            # Under the layer's lock, as `pattern` commands take it: an edit of theirs meanwhile is kept.
            with edit_lock(real):
                self._write(real, staged, remove, add, settings)
            self.load_keeping_target()
            return {"written": str(real.resolve()), "removed": remove, "added": [d.name for d in add],
                    "settings": sorted(settings)}

    def _write(self, real: pathlib.Path, staged: pathlib.Path, remove, add, settings):
        """The edits on a staged copy of `real`, renamed over it when every one has succeeded."""
        try:
            if real.exists():
                shutil.copyfile(real, staged)
                shutil.copymode(real, staged)
            else:
                staged.unlink()             # a new layer: add_pattern creates it
            if self.layer is None:
                self._apply(staged, None, remove, add, settings)
            else:
                self._apply(self.stage, staged, remove, add, settings)
            os.replace(staged, real)
        finally:
            if staged.exists():
                staged.unlink()

    def load_keeping_target(self):
        colorspace = self.settings["target_colorspace"]
        self.load()
        if self.settings["target_colorspace"] != colorspace:   # cannot differ after a save; kept safe
            self.settings["target_colorspace"] = colorspace
            self.read_target_image()

    def fit_layers(self, directory: pathlib.Path) -> list[pathlib.Path]:
        """Layers that make the stage hold exactly the page's patterns and settings, written in
        `directory`, strongest first: what a fit from the page composes instead of `--layer`."""
        with self.lock:
            remove, add = self._pattern_edits()
            settings = self._settings_edits()
            settings.pop("target", None)     # the job names the target itself
            page = pathlib.Path(directory) / "page.usda"
            if self.layer is not None:
                # The written layer's copy with the page's edits replaces it (its relative asset
                # paths are not read: the job gives the target).
                if self.layer.exists():
                    shutil.copyfile(self.layer, page)
                self._apply(self.stage, page, remove, add, settings)
                return [page] if page.exists() else []
            if remove:
                raise Conflict(f"{self.stage}: patterns changed or deleted on the page ({', '.join(remove)}) are "
                               "stored in the stage's root layer: Save first, or draw into a --layer")
            if add or settings:
                self._apply(self.stage, page, [], add, settings)
            return [page] if page.exists() else []
