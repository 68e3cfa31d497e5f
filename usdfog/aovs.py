"""What the `render` command does around the renderer: the quadrature's choice, tiles with a
progress bar, the fog as compositing AOVs in a multi-layer OpenEXR, and the final line.

The AOV file is one scanline part whose layers a compositor splits by the channel names' prefix
(Nuke's and OpenEXR's "layer.channel" convention):

| layer                        | channels      | what it holds |
|---|---|---|
| (none)                       | R G B         | the beauty: `surface` + `fog` |
| `surface`                    | R G B         | every light's surface term, view transmittance included |
| `fog`                        | R G B A       | all in-scatter: the lights' single scattering plus `fog_ambient` (and `fog_indirect`); A = 1 - `transmittance` |
| `fog_ambient`                | R G B         | rho L_m (1 - exp(-sigma_t D)): the thesis' multiple-scattering part (`usdfog:scattering` single) |
| `fog_indirect`, `surface_indirect` | R G B   | with `usdfog:scattering` multiple: the multiply scattered light in the fog, and the fog's light the surface seen reflects |
| `fog_<light>`, `surface_<light>` | R G B     | one light's parts (its prim name; a number added when two share one) |
| `transmittance`              | Y             | exp(-sigma_t D) of the view ray: a plate behind the fog is seen times this |

so that beauty = surface + fog, fog = fog_ambient + sum of fog_<light> (+ fog_indirect), surface = sum
of surface_<light> (+ surface_indirect), each to float precision (tests/test_aovs.py). The `fog` layer
is the fog alone as a premultiplied element: over a plate P seen through the fog (no fog of its own),
fog + (1 - A) P = fog + T P, which is a compositor's plain "over" (Nuke: Shuffle the `fog` layer to
rgba, Merge over the plate); the fog's extinction is grey, so one alpha serves the three channels. The header carries the camera, the
stage, the usdfog version and the quadrature (or steps) with its tolerance.
"""

from __future__ import annotations

import dataclasses
import os
import pathlib
import re
import sys
import time
from typing import Callable, TextIO

import numpy as np

from . import __version__
from . import camera as cam
from .errors import OutputError, RenderError, UsageError
from .images import write_exr_layers
from .paths import printable
from .progress import Progress as LogProgress
from .render import DEFAULT_TOLERANCE, FrameParts, FrameStats, Renderer, RenderOptions
from .scene import Scene

PROGRESS_AFTER = 1.0            # seconds before a progress bar appears on a terminal
AOV_MEMORY_LIMIT = 4 << 30      # bytes of per-light layers kept in memory (2 x lights x pixels x 12)


def layer_names(scene: Scene) -> list[str]:
    """One AOV layer suffix per light: its prim name, with _2, _3 ... where names repeat."""
    names, seen = [], {}
    for light in scene.lights:
        base = re.sub(r"[^A-Za-z0-9_]", "_", light.path.rsplit("/", 1)[-1]) or "light"
        seen[base] = seen.get(base, 0) + 1
        names.append(base if seen[base] == 1 else f"{base}_{seen[base]}")
    return names


def aov_channels(parts: FrameParts, scene: Scene) -> dict[str, np.ndarray]:
    """Channel name -> (H, W) float32 of the AOV file (the module's table)."""
    channels: dict[str, np.ndarray] = {}

    def put(layer: str, rgb: np.ndarray):
        prefix = f"{layer}." if layer else ""
        for k, c in enumerate("RGB"):
            channels[prefix + c] = np.ascontiguousarray(rgb[..., k], dtype=np.float32)

    fog = parts.ambient.copy()
    for f in parts.fog:
        fog += f
    surface = np.zeros_like(parts.beauty)
    for s in parts.surface:
        surface += s
    if parts.fog_indirect is not None:
        fog += parts.fog_indirect
        surface += parts.surface_indirect
    put("", parts.beauty)
    put("surface", surface)
    put("fog", fog)
    put("fog_ambient", parts.ambient)
    if parts.fog_indirect is not None:
        put("fog_indirect", parts.fog_indirect)
        put("surface_indirect", parts.surface_indirect)
    for name, f, s in zip(layer_names(scene), parts.fog, parts.surface):
        put(f"fog_{name}", f)
        put(f"surface_{name}", s)
    channels["fog.A"] = np.ascontiguousarray(1.0 - parts.transmittance, dtype=np.float32)
    channels["transmittance.Y"] = np.ascontiguousarray(parts.transmittance, dtype=np.float32)
    return channels


def metadata(scene: Scene, stats: FrameStats | None, steps: int | None, width: int, height: int) -> dict:
    """The render's EXR header: how it was made, and the camera as Nuke reads it (worldToCamera,
    worldToNDC: row-vector matrices, so the transposes of usdfog's column-vector ones)."""
    quadrature = (stats.describe() if stats is not None else f"{steps} fixed steps" if steps is not None
                  else "a coarse preview (render --preview), not the frame at the tolerance")
    data = {"usdfogVersion": __version__, "usdfogStage": printable(scene.source), "usdfogCamera": scene.camera.path,
            "usdfogTime": "Default" if scene.time is None else f"{scene.time:g}", "usdfogQuadrature": quadrature,
            "worldToCamera": np.linalg.inv(scene.camera.world_from_camera).T.astype(np.float32),
            "worldToNDC": cam.ndc_from_world(scene.camera, width, height).T.astype(np.float32)}
    if stats is not None and stats.tolerance is not None:
        data["usdfogTolerance"] = f"{stats.tolerance:g}/255 display (doubling changed the probe {stats.change:.3g}/255)"
    return data


def write_aovs(path: str | os.PathLike, parts: FrameParts, scene: Scene, stats: FrameStats | None,
               steps: int | None = None) -> pathlib.Path:
    """The multi-layer OpenEXR of the module's table, atomically, with the beauty EXR's header (the
    same camera matrices, chromaticities and colour space: images.write_exr_layers)."""
    path = pathlib.Path(path)
    if path.suffix.lower() != ".exr":
        raise OutputError(f"{path}: --aovs writes OpenEXR (.exr), not {path.suffix or '(none)'}")
    height, width = parts.beauty.shape[:2]
    return write_exr_layers(path, aov_channels(parts, scene), metadata(scene, stats, steps, width, height))


class Progress:
    """The render's progress on `stream`: on a terminal a one-line bar (tiles done, time left), shown
    once the render has run for PROGRESS_AFTER seconds and erased when done; in a log (no terminal)
    a line every `every` seconds (default progress.LOG_EVERY; progress.Progress: percent of the tiles, elapsed, time left),
    with `log` (the CLI: frames of more than one tile; a small frame that fails keeps its one error
    line). `close()` when the render has ended, however it ended."""

    def __init__(self, stream: TextIO | None = None, after: float = PROGRESS_AFTER, every: float | None = None,
                 log: bool = True):
        self.stream = sys.stderr if stream is None else stream
        self.after, self.started, self.shown = after, time.perf_counter(), False
        self.enabled = bool(getattr(self.stream, "isatty", lambda: False)())
        self.log = None if self.enabled or not log else LogProgress("render", stream=self.stream, every=every)
        if self.log is not None:
            self.log.update("setting up (shadow maps, the quadrature)")

    def __call__(self, done: int, total: int):
        if self.log is not None:
            self.log.update(f"{done}/{total} tiles", done / total)
            return
        elapsed = time.perf_counter() - self.started
        if not self.enabled or elapsed < self.after or done >= total:
            if self.shown and done >= total:
                self.stream.write("\r\033[K")
                self.stream.flush()
            return
        left = elapsed / done * (total - done)
        bar = "#" * (30 * done // total)
        self.stream.write(f"\rusdfog: rendering [{bar:30s}] {done}/{total} tiles, {left:.0f} s left\033[K")
        self.stream.flush()
        self.shown = True

    def close(self):
        if self.log is not None:
            self.log.close()


@dataclasses.dataclass(frozen=True)
class FrameResult:
    image: np.ndarray                 # (H, W, 3) linear beauty
    parts: FrameParts | None          # with aovs
    stats: FrameStats | None          # None for a fixed-step render
    steps: int | None                 # the fixed step count, or None
    seconds: float


def render_options(steps: int | None = None, tolerance: float | None = None, **options) -> RenderOptions:
    """The `render` command's quadrature as the one value it travels in, RenderOptions: `steps`
    fixed ray-march steps (tolerance None: the fits' march), else the quadrature to `tolerance`
    display steps (DEFAULT_TOLERANCE when None). `options`: the rest of RenderOptions."""
    if steps is not None and tolerance is not None:
        raise UsageError("--tolerance: give --steps or --tolerance, not both")
    if steps is not None:
        return RenderOptions(steps=steps, tolerance=None, **options)
    return RenderOptions(tolerance=DEFAULT_TOLERANCE if tolerance is None else tolerance, **options)


def render_frame(renderer: Renderer, aovs: bool = False, progress: Callable[[int, int], None] | None = None
                 ) -> FrameResult:
    """The `render` command's frame by the renderer's own quadrature (`renderer.options`, see
    render_options): with no tolerance, the fits' fixed-step march (no AOVs); else the quadrature
    chosen for the tolerance, in tiles."""
    started = time.perf_counter()
    tolerance = renderer.options.tolerance
    if tolerance is None:
        if aovs:
            raise RenderError("--aovs needs the quadrature to a tolerance: leave out --steps")
        image = renderer.render()
        return FrameResult(image, None, None, renderer.options.steps, time.perf_counter() - started)
    if aovs:
        pixels = renderer.width * renderer.height
        need = 2 * len(renderer.scene.lights) * pixels * 12
        if need > AOV_MEMORY_LIMIT:
            raise RenderError(f"{renderer.scene.source}: per-light AOVs of {len(renderer.scene.lights)} lights at "
                              f"{renderer.width}x{renderer.height} need {need / 2**30:.1f} GiB (limit "
                              f"{AOV_MEMORY_LIMIT / 2**30:.0f} GiB); render a smaller plate or fewer lights")
    quadrature, change = renderer.choose_quadrature(tolerance)
    parts = renderer.render_frame(quadrature, aovs=aovs, progress=progress, change=change, cull=tolerance)
    return FrameResult(parts.beauty, parts if aovs else None, renderer.last_frame, None, time.perf_counter() - started)
