"""What the draw page holds: the stage's control patterns and fit settings as drafts, checked as
`usdfog pattern add` and `pattern settings` check them, and written back through the same functions
(usdfog.usd.write) on Save only.

Save edits a copy of the one layer it writes (the stage's sidecar, `--layer`, or with `--in-root`
the root layer) in a temporary sibling, under that layer's lock, through `add_pattern`,
`remove_pattern` and `configure`, and renames it over the layer when every edit has succeeded: the
layer changes whole or not at all, and no other file is touched.

A fit from the page fits what the page holds, saved or not: the same edits go to a layer in a
temporary directory, composed over the stage (see `Session.fit_edits` and `write_fit_layers`).

Every request may come at any time from any thread, and none waits on another's files: the session
lock guards what is in memory and is held only for work bounded by the limits (usdfog.limits: a
pattern's sample points, the patterns of a stage); reading the stage or the target and writing a
layer happen outside it, and their result is swapped in under it. Save and a change of the
target's colour space each run one at a time (their own locks).
"""

from __future__ import annotations

import dataclasses
import os
import pathlib
import shutil
import threading

import numpy as np

from .. import camera as cam
from .. import limits, rules
from ..errors import InputError, UsdFogError
from ..images import DEFAULT, Colour, read_target
from ..outputs import check_writable, edit_lock, temporary_sibling
from ..patterns import KINDS, FitSettings, Pattern, inside, sample_points
from ..usd import read as usd_read
from ..usd import write as usd_write
from ..usd.stage import open_stage, sidecar_path

SETTINGS_PATH = usd_read.SETTINGS_PATH


class RequestError(UsdFogError, exit_code=2):
    """A request the page or a script sent that `usdfog pattern ...` would refuse (HTTP 400): its
    message is the CLI's line for the same input."""


class Conflict(UsdFogError, exit_code=4):
    """A request that cannot be served in the session's present state (HTTP 409)."""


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
    in_frame: bool                      # camera.light_pixel's, as `inspect` says it

    def to_json(self) -> dict:
        return {"path": self.path, "kind": self.kind, "pixel": None if self.pixel is None else list(self.pixel),
                "in_frame": self.in_frame}


# -- checks, with the CLI's messages -----------------------------------------------------------------

def _range_message(option: str, low, above: bool = False) -> str:
    # typer's wording for a value outside an option's `min` or `max`, as `usdfog pattern add` prints it
    return f"{option}: Input should be {'less' if above else 'greater'} than or equal to {low:g}"


def shown(value, width: int = 80) -> str:
    """A request's value in a message: its repr, cut to `width` characters (a body may hold a
    megabyte, a message is one line)."""
    text = repr(value)
    return text if len(text) <= width else text[:width - 3] + "..."


def _points(value, count: int, option: str) -> tuple[tuple[float, float], ...]:
    shape = "X0,Y0:X1,Y1" if count == 2 else "X,Y"
    if value is None:
        raise RequestError(f"{option}: missing (see --help)")
    ok = isinstance(value, (list, tuple)) and len(value) == count and all(
        isinstance(p, (list, tuple)) and len(p) == 2 and all(limits.finite_number(c) for c in p) for p in value)
    if not ok:
        raise RequestError(f"{option}: {_cli_points(value)!r} is not {shape} (pixels)")
    return tuple((float(p[0]), float(p[1])) for p in value)


def _cli_points(value) -> str:
    """A JSON point list written as the CLI's option value, for messages."""
    try:
        text = ":".join(",".join(f"{c:g}" for c in p) for p in value)
    except (TypeError, ValueError):
        text = str(value)
    return text if len(text) <= 80 else text[:77] + "..."


def _int(body: dict, key: str, low: int, high: int, default: int) -> int:
    value = body.get(key)
    if value is None:
        return default
    if not limits.finite_number(value) or value != int(value):
        raise RequestError(f"--{key}: Input should be a valid integer")
    if value < low:
        raise RequestError(_range_message(f"--{key}", low))
    if value > high:
        raise RequestError(_range_message(f"--{key}", high, above=True))
    return int(value)


def _float(value, option: str, low: float, default: float) -> float:
    if value is None:
        return default
    if not limits.finite_number(value):
        raise RequestError(f"{option}: Input should be a valid number")
    if value < low:
        raise RequestError(_range_message(option, low))
    return float(value)


@dataclasses.dataclass(frozen=True)
class _Read:
    """What Session._read takes from the files: the stage, its settings and saved patterns, the
    target. Made without the session lock, swapped in under it (Session._assign)."""

    scene: object
    size: tuple[int, int]
    resolution_saved: bool
    target_path: pathlib.Path
    target_saved: str | None
    saved_settings: dict
    camera_saved: str | None
    saved: dict
    drafts: dict
    lights: tuple
    target: object
    target_png: bytes
    colorspace: str          # the colour space `target` was read in (the page's, or the saved one)
    prim_types: dict         # path -> what the prim is (usd_read.prim_types), for a light that is not one


class Session:
    """One stage, its target and the page's drafts; every method may be called from any thread."""

    def __init__(self, stage, *, target=None, layer=None, camera: str | None = None, colour: Colour | None = None):
        self.stage = pathlib.Path(stage)
        self.colour = colour or DEFAULT        # what the target is shown in, and the GL process renders and fits in
        self.layer = pathlib.Path(layer) if layer is not None else None
        self.target_arg = pathlib.Path(target) if target is not None else None
        self.camera_arg = camera
        self.lock = threading.RLock()          # what is in memory; never held over reading or writing files
        self._saving = threading.Lock()        # one Save at a time
        self._recolouring = threading.Lock()   # one change of the target's colour space at a time
        self._edits = 0                        # draft and setting edits so far (Save keeps those made meanwhile)
        self._json: dict = {}                  # Draft -> its pattern_json (sample points), for the state
        self.defaults = usd_read.pattern_fallbacks()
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
        self._assign(self._read(), keep_drafts=False)

    def _read(self, colorspace: str | None = None) -> _Read:
        """Read the files (no lock held): the stage with its layer, its settings, the target in
        `colorspace` (None: the saved one), reusing the target in memory where it is the same."""
        composed = self._composed()
        settings = usd_read.read_fit_settings(composed)
        camera = self.camera_arg or (settings.camera if settings else None)
        scene = usd_read.read_stage(composed, camera=camera, colour=self.colour)
        prim_types = usd_read.prim_types(composed)
        del composed
        size = (settings.scene_resolution if settings and settings.scene_resolution
                else cam.default_resolution(scene.camera))
        target = self.target_arg or (pathlib.Path(settings.target) if settings and settings.target else None)
        if target is None:
            raise InputError(f"{self.stage}: no target image: give --target or set it with "
                             "`usdfog pattern settings --target-image`")
        held = settings or FitSettings(path=SETTINGS_PATH, target=None)   # none yet: the defaults
        saved_settings = {"target_colorspace": held.target_colorspace, "lights": list(held.lights),
                          "alpha": held.alpha, "beta": held.beta}
        patterns = settings.patterns if settings else ()
        own = self._own_names({p.name for p in patterns})
        lights = tuple(_light_info(scene, size, l) for l in scene.lights)
        colorspace = saved_settings["target_colorspace"] if colorspace is None else colorspace
        current = getattr(self, "target", None)
        if current is not None and self.target_path == target and getattr(self, "_target_colorspace", None) == colorspace:
            image, png = current, self.target_png
        else:
            image, png = _read_target(target, colorspace, self.colour)
        return _Read(scene=scene, size=size, resolution_saved=bool(settings and settings.scene_resolution),
                     target_path=target, target_saved=settings.target if settings else None,
                     saved_settings=saved_settings, camera_saved=settings.camera if settings else None,
                     saved={p.name: _draft(p) for p in patterns if p.name in own},
                     drafts={p.name: _draft(p, locked=p.name not in own) for p in patterns},
                     lights=lights, target=image, target_png=png, colorspace=colorspace, prim_types=prim_types)

    def _assign(self, read: _Read, keep_drafts: bool):
        """What `_read` found becomes the session's; with `keep_drafts`, the drafts and settings the
        page holds stay (they were edited while it was read)."""
        with self.lock:
            self.scene, self.size, self.resolution_saved = read.scene, read.size, read.resolution_saved
            self.target_path, self.target_saved, self.camera_saved = read.target_path, read.target_saved, read.camera_saved
            self.saved_settings, self.saved, self.lights = read.saved_settings, read.saved, read.lights
            self.prim_types = read.prim_types
            if not keep_drafts:
                self.drafts = read.drafts
                self.settings = dict(read.saved_settings, lights=list(read.saved_settings["lights"]))
            self.target, self.target_png, self._target_colorspace = read.target, read.target_png, read.colorspace
            self._json = {}

    def _writes_sidecar(self) -> bool:
        return self.layer is not None and os.path.realpath(self.layer) == os.path.realpath(sidecar_path(self.stage))

    def _own_names(self, composed: set[str]) -> set[str]:
        """Names of the patterns Save can edit: with a layer (`--layer`, or the stage's sidecar, the
        default), those the stage alone does not compose (the layer's own); without, every one (the
        root layer's, as `pattern remove` sees it). The stage alone is without its sidecar where
        the sidecar is the layer Save writes: its patterns are the layer's own."""
        if self.layer is None or not self.layer.exists():
            return composed if self.layer is None else set()
        settings = usd_read.read_fit_settings(open_stage(self.stage, sidecar=not self._writes_sidecar()))
        return composed - {p.name for p in (settings.patterns if settings else ())}

    def light_start(self, path: str | None) -> tuple[float, float] | None:
        for light in self.lights:
            if light.path == path:
                return light.pixel
        return None

    # -- what the page shows ------------------------------------------------------------------------

    def pattern_json(self, d: Draft) -> dict:
        """The pattern as the page shows it, with its sample points (at most MAX_PATTERN_POINTS;
        kept per draft until the stage or the target is read again)."""
        with self.lock:
            cached = self._json.get(d)
            if cached is None:
                cached = self._json[d] = self._pattern_json(d)
            return dict(cached, saved=d.name in self.saved and self.saved[d.name].same(d))

    def _pattern_json(self, d: Draft) -> dict:
        start = self.light_start(d.light) if d.kind == "ray" else None
        out = {"name": d.name, "kind": d.kind, "scene": [list(p) for p in d.scene], "target": [list(p) for p in d.target],
               "light": d.light, "rings": d.rings, "samples": d.samples, "weight": d.weight, "locked": d.locked,
               "scene_start": list(start) if start else (list(d.scene[0]) if d.kind != "ray" else None)}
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
                "lights": [l.to_json() for l in self.lights],
                "patterns": [self.pattern_json(d) for d in self.drafts.values()],
                "settings": dict(self.settings, lights=list(self.settings["lights"])),
                "defaults": dict(self.defaults),
                "limits": {"rings": limits.MAX_RINGS, "samples": limits.MAX_SAMPLES,
                           "pattern_points": limits.MAX_PATTERN_POINTS, "patterns": limits.MAX_PATTERNS,
                           "points": limits.MAX_POINTS},
                "dirty": self.dirty(),
            }

    def dirty(self) -> bool:
        """Whether Save would write anything."""
        with self.lock:
            remove, add = self._pattern_edits()
            return bool(remove or add or self._settings_edits())

    # -- editing (memory only) ----------------------------------------------------------------------

    def check(self, body, *, replacing: str | None = None) -> Draft:
        """A draft from a JSON pattern, or a RequestError with `usdfog pattern add`'s message."""
        if not isinstance(body, dict):
            raise RequestError("request body: not a JSON object")
        unknown = sorted(set(body) - {"kind", "name", "scene", "target", "light", "rings", "samples", "weight"})
        if unknown:
            raise RequestError(f"{shown(unknown[0])[1:-1]}: no such field (known: kind, name, scene, target, light, "
                               "rings, samples, weight)")
        kind = body.get("kind")
        if kind is None:
            raise RequestError("kind: missing (see --help)")
        if not isinstance(kind, str) or kind not in KINDS:
            raise RequestError(f"kind: Value error, {shown(kind)} is not one of {', '.join(repr(k) for k in KINDS)}.")
        light = body.get("light")
        if kind == "ray":
            if light is None:
                raise RequestError("--light: a ray pattern needs --light PRIM")
            if not isinstance(light, str):
                raise RequestError(f"--light {shown(light)}: no such prim")
            scene = _points(body.get("scene"), 1, "--scene")
        else:
            light = None
            scene = _points(body.get("scene"), 2, "--scene")
        target = _points(body.get("target"), 2, "--target")
        rings = _int(body, "rings", 1, limits.MAX_RINGS, self.defaults["rings"])
        samples = _int(body, "samples", 1, limits.MAX_SAMPLES, self.defaults["samples"])
        weight = _float(body.get("weight"), "--weight", 0.0, self.defaults["weight"])
        request = rules.Request(kind, (scene[0], scene[-1]), target, rings, samples, light, body.get("name"))
        with self.lock:
            others = [d for n, d in self.drafts.items() if n != replacing]
            setup = rules.Setup(scene_size=tuple(self.size), target_size=tuple(self.target.size),
                                lights=rules.lights_of(self.scene, self.size) if kind == "ray" else {},
                                prim_type=self.prim_types.get,
                                taken=frozenset(d.name for d in others), count=len(others),
                                points=sum(limits.pattern_points(d.kind, d.rings, d.samples) for d in others))
            try:
                name = rules.check_pattern(request, setup)
            except UsdFogError as exc:      # the CLI's line, as the page's 400
                raise RequestError(str(exc)) from None
        return Draft(name, kind, scene, target, light, rings, samples, weight)

    def add(self, body) -> dict:
        """Add the pattern `body`; it is kept only when the page can show it (its JSON made first)."""
        with self.lock:
            draft = self.check(body)
            shown_json = self.pattern_json(draft)
            self.drafts[draft.name] = draft
            self._edits += 1
            return shown_json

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
            shown_json = self.pattern_json(draft)
            drafts = {}
            for key, value in self.drafts.items():   # keep the list's order
                drafts[draft.name if key == name else key] = draft if key == name else value
            self.drafts = drafts
            self._edits += 1
            return shown_json

    def delete(self, name: str) -> str:
        with self.lock:
            self._editable(name)
            del self.drafts[name]
            self._edits += 1
            return f"{SETTINGS_PATH}/{name}"

    def _editable(self, name: str) -> Draft:
        draft = self.drafts.get(name)
        if draft is None:
            raise LookupError(f"{self.writes}: no pattern {shown(name)} under {SETTINGS_PATH}")
        if draft.locked:
            raise RequestError(f"{SETTINGS_PATH}/{name}: is composed from a layer this session does not write "
                               f"({self.writes} is the one it writes)")
        return draft

    def configure(self, body) -> dict:
        """Change the fit settings the page holds: target_colorspace, lights, alpha, beta. A new
        colour space reads the target again, outside the session lock."""
        if not isinstance(body, dict):
            raise RequestError("request body: not a JSON object")
        unknown = sorted(set(body) - {"target_colorspace", "lights", "alpha", "beta"})
        if unknown:
            raise RequestError(f"{shown(unknown[0])[1:-1]}: no such setting (known: target_colorspace, lights, "
                               "alpha, beta)")
        with self._recolouring:
            with self.lock:
                new = self._configured(body)
                recolour = new["target_colorspace"] != self._target_colorspace
                path = self.target_path
            if recolour:
                try:
                    image, png = _read_target(path, new["target_colorspace"], self.colour)
                except UsdFogError as exc:
                    raise RequestError(str(exc)) from None
            with self.lock:
                new = self._configured(body)     # again: an edit may have come in meanwhile
                self.settings = new
                if recolour:
                    self.target, self.target_png, self._target_colorspace = image, png, new["target_colorspace"]
                    self._json = {}
                self._edits += 1
                return dict(new, lights=list(new["lights"]))

    def _configured(self, body: dict) -> dict:
        """The settings with `body`'s changes, checked (under the lock)."""
        new = dict(self.settings, lights=list(self.settings["lights"]))
        if "alpha" in body:
            new["alpha"] = _float(body["alpha"], "--alpha", 0.0, new["alpha"])
        if "beta" in body:
            new["beta"] = _float(body["beta"], "--beta", 0.0, new["beta"])
        try:
            rules.check_weights(new["alpha"], new["beta"])
        except UsdFogError as exc:      # the line of `pattern settings --alpha ... --beta ...`
            raise RequestError(str(exc)) from None
        if "lights" in body:
            lights = body["lights"]
            if not isinstance(lights, list) or not all(isinstance(l, str) for l in lights):
                raise RequestError(f"--fit-light: {shown(lights)} is not a list of light prim paths")
            setup = rules.Setup(lights=rules.lights_of(self.scene, self.size), prim_type=self.prim_types.get)
            try:
                new["lights"] = list(rules.check_fit_lights(lights, setup))
            except UsdFogError as exc:      # the line of `pattern settings --fit-light ...`
                raise RequestError(str(exc)) from None
        if "target_colorspace" in body:
            value = body["target_colorspace"]
            if not isinstance(value, str):
                raise RequestError(f"--target-colorspace: {shown(value)} is not a colour space name")
            new["target_colorspace"] = value
        return new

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
        """The page's edits through `pattern remove`, `pattern add` and `pattern settings`' code (each
        kind in one write), without their locks: they edit a staged copy of this session's own (Save
        holds the lock)."""
        sidecar = not self._writes_sidecar()     # a staged copy of the sidecar stands in for it
        if remove:
            usd_write.remove_patterns.__wrapped__(stage, list(remove), layer=layer)
        if add:
            usd_write.add_patterns.__wrapped__(stage, [dict(
                kind=d.kind, scene=[d.scene[0], d.scene[0]] if d.kind == "ray" else list(d.scene),
                target=list(d.target), light=d.light, rings=d.rings if d.kind == "glow" else None,
                samples=d.samples, weight=d.weight, name=d.name) for d in add], layer=layer, sidecar=sidecar,
                colour=self.colour)
        if settings:
            usd_write.configure.__wrapped__(stage, layer=layer, sidecar=sidecar, **settings)

    def save(self) -> dict:
        """Write the page's patterns and settings to the layer the page writes (the sidecar, `--layer`
        or the root layer), whole or not at all; returns what was done. What the page holds is taken
        under the session lock; the layer is written and read back without it (requests meanwhile are
        answered, and edits made meanwhile stay on the page)."""
        with self._saving:
            with self.lock:
                remove, add = self._pattern_edits()
                settings = self._settings_edits()
                edits, colorspace = self._edits, self.settings["target_colorspace"]
            real = self.writes
            if not (remove or add or settings):
                return {"written": None, "removed": [], "added": [], "settings": []}
            check_writable(real)
            staged = temporary_sibling(real)    # a hidden sibling: relative asset paths resolve as in `real`
            try:
                # Under the layer's lock, as `pattern` commands take it: an edit of theirs meanwhile is kept.
                with edit_lock(real):
                    self._write(real, staged, remove, add, settings)
            finally:
                staged.unlink(missing_ok=True)    # the lock could not be taken: nothing was written
            read = self._read(colorspace)
            with self.lock:
                self._assign(read, keep_drafts=self._edits != edits)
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

    def fit_edits(self) -> tuple[list[str], list[Draft], dict]:
        """What a fit from the page writes over the stage (taken under the lock, cheaply): a Conflict
        where the page's changes are to patterns of the stage's root layer, which only Save edits."""
        with self.lock:
            remove, add = self._pattern_edits()
            settings = self._settings_edits()
        settings.pop("target", None)     # the job names the target itself
        if self.layer is None and remove:
            raise Conflict(f"{self.stage}: patterns changed or deleted on the page ({', '.join(remove)}) are "
                           "stored in the stage's root layer: Save first, or draw into a --layer")
        if self._writes_sidecar() and remove:
            # Every command composes the sidecar itself: a stronger copy cannot take its patterns away.
            raise Conflict(f"{self.layer}: patterns changed or deleted on the page ({', '.join(remove)}) are "
                           "stored in the stage's sidecar, which every fit composes: Save first")
        return remove, add, settings

    def write_fit_layers(self, directory: pathlib.Path, edits) -> list[pathlib.Path]:
        """Layers that make the stage hold exactly `edits` (fit_edits), written in `directory`,
        strongest first: what a fit from the page composes instead of `--layer`. No lock is held."""
        remove, add, settings = edits
        page = pathlib.Path(directory) / "page.usda"
        if self.layer is not None:
            # The written layer's copy with the page's edits replaces it (its relative asset
            # paths are not read: the job gives the target).
            if self.layer.exists():
                shutil.copyfile(self.layer, page)
            self._apply(self.stage, page, remove, add, settings)
        elif add or settings:
            self._apply(self.stage, page, [], add, settings)
        return [page] if page.exists() else []


def _light_info(scene, size, light) -> LightInfo:
    return LightInfo(light.path, light.kind, *cam.light_pixel(scene.camera, *size, light))


def _read_target(path, colorspace: str, colour: Colour):
    """The target in `colorspace` and its display-encoded PNG (what the page shows), read without
    the session lock."""
    from .worker import png_bytes

    target = read_target(path, colorspace, colour)
    return target, png_bytes(target.display)
