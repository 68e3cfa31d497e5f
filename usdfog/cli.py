"""`usdfog`: a thin typer CLI over the Python API. Only `main` turns errors into exit codes."""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import signal
import sys
import threading
import time
from enum import Enum
from pathlib import Path
from typing import Annotated, Optional

import typer

from . import __version__
from .errors import FieldError, NotConverged, UsageError, UsdFogError
from .fit.evaluator import MODES, TrialOptions
from .fit.optimize import METHODS
from .fit.polish import POLISHES
from .fit.solve import STARTS, FitOptions
from .patterns import OBJECTIVES, SCATTERING_MODELS
from .blender import Settings as BlenderSettings
from .camera import MAX_SIDE
from .emitters import AREA_SAMPLES, DOME_SAMPLES
from .frames import TIME_RULE
from .limits import MAX_EMITTER_SAMPLES, MAX_PATTERN_POINTS, MAX_RINGS, MAX_SAMPLES, MAX_WORKERS, WORKER_TIMEOUT
from .render import DEFAULT_TOLERANCE, PREVIEW_STEPS, PREVIEW_STRIDE

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  help="Make a USD shot's fog and lights look like a reference image.")


class _Verbosity:
    """-q / -v for this invocation (main resets it)."""

    level = 0           # -1 quiet: errors only; 0: warnings and notes; 1: more


class _Colour:
    """--ocio-config and --display of this invocation, checked (main resets it): the commands put it
    into what they hand on (the render's output, FitJob.colour, the batch's jobs, the draw page)."""

    choice = None       # an images.Colour once the callback ran


def _print_version(value: bool):
    if value:
        print(__version__)
        raise typer.Exit()


@app.callback()
def _options(
    version: Annotated[bool, typer.Option("--version", callback=_print_version, is_eager=True,
                                          help="Print usdfog's version and exit.")] = False,
    verbose: Annotated[bool, typer.Option("-v", "--verbose", help="Say more: the model the fit chose.")] = False,
    quiet: Annotated[bool, typer.Option("-q", "--quiet", help="Errors only: no warnings, notes or progress.")] = False,
    ocio_config: Annotated[Optional[str], typer.Option("--ocio-config", metavar="CONFIG", help="OpenColorIO config "
                                                       "(a file, or a built-in's ocio:// URI; default: $OCIO, else "
                                                       "the built-in CG config).")] = None,
    display: Annotated[Optional[str], typer.Option("--display", metavar="DISPLAY", help="OpenColorIO display that "
                                                   "display-referred images (.png, .jpg, .tif, .dpx, targets) are for "
                                                   "(default: 'sRGB - Display', else the config's default).")] = None,
):
    from .images import chosen

    _Verbosity.level = -1 if quiet else 1 if verbose else 0
    _Colour.choice = chosen(ocio_config, display)

def _resolved(value):
    """Paths as the asset resolver finds them (usd.stage.resolve: search paths too), one or a list."""
    from .usd.stage import resolve

    return [resolve(v) for v in value] if isinstance(value, list) else resolve(value)


StageArg = Annotated[Path, typer.Argument(help="The USD stage (never modified; an asset identifier, as usdview "
                                          "resolves it).", metavar="STAGE", show_default=False, readable=False,
                                          callback=_resolved)]
# readable=False: usdfog's own checks give the one-line error and exit code.
LayerOpt = Annotated[list[Path], typer.Option("--layer", readable=False, callback=_resolved,
                                              help="Extra layer composed over the stage, strongest first (in a "
                                              "session layer; no file is touched).")]
CameraOpt = Annotated[Optional[str], typer.Option("--camera", help="Camera prim path (default: the stage's only camera).")]
def _finite(value: Optional[float]) -> Optional[float]:
    """Option callback: a number, not nan or inf."""
    if value is not None and not math.isfinite(value):
        raise typer.BadParameter(f"{value} is not a finite number")
    return value


ResolutionOpt = Annotated[Optional[str], typer.Option(help="WxH (default: 600 wide at the camera's aperture aspect).")]


def _output(help: str):
    """The -o option of a command that writes one file (readable=False: usdfog's checks give the error)."""
    return typer.Option("-o", "--output", help=help, show_default=False, readable=False)


TimeOpt = Annotated[Optional[float], typer.Option("--time", callback=_finite,
                                                  help=f"Time code to read every value at (default: {TIME_RULE}).")]
# Commands without --time read at the same time, and say so in their help (this sentence).
AT_TIME = f"The stage is read at {TIME_RULE}."


def _resolution(value: Optional[str], option: str) -> Optional[tuple[int, int]]:
    if value is None:
        return None
    try:
        w, h = (int(v) for v in value.lower().split("x"))
    except ValueError:
        raise typer.BadParameter(f"{value!r} is not WxH, e.g. 600x400", param_hint=option) from None
    if w < 1 or h < 1:
        raise typer.BadParameter(f"{value!r}: width and height must be at least 1", param_hint=option)
    if max(w, h) > MAX_SIDE:    # as read.py checks a stage's resolutions
        raise typer.BadParameter(f"{value!r}: a side above {MAX_SIDE} pixels", param_hint=option)
    return w, h


def _colorspace(value: Optional[str]) -> Optional[str]:
    """Option callback: a colour space of the OCIO config."""
    from .images import is_colorspace
    if value is not None and not is_colorspace(value, _Colour.choice):
        raise typer.BadParameter(f"{value!r} is not a colour space of the OCIO config")
    return value


def _view(value: Optional[str]) -> Optional[str]:
    """Option callback: a view of the OCIO config's display."""
    from .images import display, views
    colour = _Colour.choice
    if value is not None and value not in views(colour):
        raise typer.BadParameter(f"{value!r} is not a view of the display {display(colour)!r} "
                                 f"({', '.join(views(colour))})")
    return value


def _note(message: str):
    if _Verbosity.level >= 0:
        print(f"usdfog: {message}", file=sys.stderr)


def _warn_skipped(scene, outcome: str):
    """A light or geometry usdfog cannot render or only approximates: never silently."""
    for skipped in scene.skipped:
        if skipped.changes_image:
            _note(f"warning: {skipped.path}: {skipped.reason}; {outcome}")
    for approximated in scene.approximated:
        _note(f"warning: {approximated.path}: {approximated.reason}")


@app.command()
def render(
    stage: StageArg,
    output: Annotated[Path, _output("Image to write: .exr (linear) or .png (sRGB display).")],
    layer: LayerOpt = [],
    camera: CameraOpt = None,
    resolution: ResolutionOpt = None,
    steps: Annotated[Optional[int], typer.Option(min=1, show_default=False, help="Fixed ray-march samples per light "
                                                 "per ray, as the fits use (default: the quadrature to --tolerance).")] = None,
    tolerance: Annotated[Optional[float], typer.Option(min=1e-6, show_default=False, help="Largest change, in display "
                                                       "steps of 1/255, that doubling the quadrature's nodes may make "
                                                       f"(default: {DEFAULT_TOLERANCE}).")] = None,
    time_code: TimeOpt = None,
    shadows: Annotated[bool, typer.Option(help="Shadow maps for god rays and cast shadows.")] = True,
    view: Annotated[Optional[str], typer.Option(callback=_view, show_default=False, help="OpenColorIO view of the "
                                                "display, for .png (default: Un-tone-mapped, or the config's "
                                                "default view where it has none such).")] = None,
    aovs: Annotated[bool, typer.Option("--aovs", help="Write a multi-layer .exr: beauty, surface, fog (per light "
                                       "and ambient), transmittance.")] = False,
    area_samples: Annotated[int, typer.Option(min=1, max=MAX_EMITTER_SAMPLES, help="Cells a rect or disk light is "
                                              "rendered as (a rect: the nearest grid of near-square cells; "
                                              "inspect prints the count), each a point emitter with its own "
                                              "shadow map (benchmarks/results/area_lights.md).")] = AREA_SAMPLES,
    dome_samples: Annotated[int, typer.Option(min=1, max=MAX_EMITTER_SAMPLES, help="Directions a dome light is "
                                              "rendered as, each a distant emitter with its own shadow map.")] = DOME_SAMPLES,
    preview: Annotated[bool, typer.Option("--preview", help="Progressive: write a coarse frame (a ray per "
                                          f"{PREVIEW_STRIDE} x {PREVIEW_STRIDE} pixels, a {PREVIEW_STEPS}-step march) "
                                          "at once, then the frame at --tolerance over it; the time of each on "
                                          "stderr.")] = False,
):
    """Render STAGE's fog and lights with usdfog's ray caster."""
    from . import camera as cam
    from .aovs import Progress as TileProgress
    from . import text
    from .aovs import metadata, render_frame, render_options, write_aovs
    from .images import check_output, write_image
    from .render import TILE_PIXELS, Renderer
    from .usd.read import read_scene

    size = _resolution(resolution, "--resolution")
    # The quadrature: --steps or --tolerance, one value (RenderOptions) from here to the renderer.
    options = render_options(steps, tolerance, shadows=shadows, area_samples=area_samples, dome_samples=dome_samples)
    if aovs and (options.tolerance is None or output.suffix.lower() != ".exr"):
        raise typer.BadParameter("--aovs writes .exr with the quadrature to a tolerance (no --steps)", param_hint="--aovs")
    if preview and (options.tolerance is None or aovs):
        raise typer.BadParameter("--preview refines to a tolerance, without --steps or --aovs", param_hint="--preview")
    check_output(output)
    started = time.perf_counter()
    scene = read_scene(stage, layers=layer, camera=camera, time=time_code, colour=_Colour.choice)
    if scene.medium is None:
        _note(f"{stage}: no Volume with FogMediumAPI; rendering without fog")
    _warn_skipped(scene, "not rendered")
    width, height = size or cam.default_resolution(scene.camera)
    exr = output.suffix.lower() == ".exr"
    colour = dataclasses.replace(_Colour.choice, view=view)
    if preview:
        with Renderer(scene, width, height, options) as renderer:
            for frame in renderer.progressive(options.tolerance):
                write_image(output, frame.image, colour=colour,
                            metadata=metadata(scene, frame.stats, None, width, height) if exr else None)
                _note(f"wrote the {frame.level} frame to {output} after {frame.seconds:.2f} s"
                      + (f" ({frame.stats.describe()})" if frame.stats is not None else ""))
                _warn_dropped(frame.stats)
        return
    progress = TileProgress(log=width * height > TILE_PIXELS) if _Verbosity.level >= 0 else None
    try:
        with Renderer(scene, width, height, options) as renderer:
            result = render_frame(renderer, aovs=aovs, progress=progress)
    finally:
        if progress is not None:
            progress.close()
    if aovs:
        write_aovs(output, result.parts, scene, result.stats)
    else:
        write_image(output, result.image, colour=colour, metadata=metadata(scene, result.stats, result.steps, width, height)
                    if output.suffix.lower() == ".exr" else None)
    _note(text.render(output, width, height, result, time.perf_counter() - started, scene.time))   # in a log too
    _warn_dropped(result.stats)


def _warn_dropped(stats) -> None:
    """A warning per light whose rays dropped shadow edges (FrameStats.warnings)."""
    for line in stats.warnings() if stats is not None else ():
        _note(f"warning: {line}")


@app.command()
def inspect(
    stage: StageArg,
    layer: LayerOpt = [],
    camera: CameraOpt = None,
    time_code: TimeOpt = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object.")] = False,
):
    """Show what usdfog reads from STAGE: camera, lights with their emission and projected pixel (at
    the fit settings' scene resolution, else the camera's default), medium, what it skips."""
    from . import report
    from .usd.read import read_stage
    from .usd.stage import open_stage

    composed = open_stage(stage, layer)
    scene = read_stage(composed, camera=camera, time=time_code, colour=_Colour.choice)
    size = _scene_size(composed)
    print(json.dumps(report.describe(scene, size), indent=2) if as_json else report.text(scene, size))


def _scene_size(composed) -> Optional[tuple[int, int]]:
    """The fit settings' scene resolution (what patterns are drawn on), None where unset or unreadable
    (`pattern list` reports a broken set-up; inspect shows the scene)."""
    from .usd.read import read_fit_settings

    try:
        settings = read_fit_settings(composed)
    except UsdFogError:
        return None
    return settings.scene_resolution if settings else None


pattern_app = typer.Typer(no_args_is_help=True, help="Control patterns stored in the stage (or a layer).")
app.add_typer(pattern_app, name="pattern")


Method = Enum("Method", {name.replace("-", "_"): name for name in METHODS}, type=str)


TrialMode = Enum("TrialMode", {name: name for name in MODES}, type=str)
Start = Enum("Start", {name: name for name in STARTS}, type=str)
Objective = Enum("Objective", {name: name for name in OBJECTIVES}, type=str)
Scattering = Enum("Scattering", {name: name for name in SCATTERING_MODELS}, type=str)
Polish = Enum("Polish", {name: name for name in POLISHES}, type=str)


class Kind(str, Enum):
    glow = "glow"
    fog = "fog"
    ray = "ray"


def _points(value: Optional[str], count: int, option: str) -> Optional[list[tuple[float, float]]]:
    """'X0,Y0:X1,Y1' (count 2) or 'X,Y' (count 1) -> points."""
    if value is None:
        return None
    try:
        points = [tuple(float(c) for c in part.split(",")) for part in value.split(":")]
    except ValueError:
        points = []
    if len(points) != count or any(len(p) != 2 for p in points) or not all(map(math.isfinite, sum(points, ()))):
        shape = "X0,Y0:X1,Y1" if count == 2 else "X,Y"
        raise typer.BadParameter(f"{value!r} is not {shape} (pixels)", param_hint=option)
    if min(sum(points, ())) < 0:
        raise typer.BadParameter(f"{value!r}: pixel coordinates are >= 0 (origin at the top-left)", param_hint=option)
    return points


PatternLayerOpt = Annotated[Optional[Path], typer.Option("--layer", readable=False,
                            help="Write into this layer (created when missing; default: the stage's sidecar, "
                            "<stem>.patterns.usda beside it, which every command composes).")]
InRootOpt = Annotated[bool, typer.Option("--in-root", help="Write the stage's root layer itself instead (it is "
                                         "re-serialised: its comments and formatting go).")]


def _pattern_layer(stage: Path, layer: Optional[Path], in_root: bool) -> Optional[Path]:
    """The layer a pattern command writes: --layer, the root layer (None) with --in-root, else the sidecar."""
    from .usd.stage import sidecar_path

    if layer is not None and in_root:
        raise UsageError("--in-root: writes the root layer; leave out --layer")
    return None if in_root else layer or sidecar_path(stage)


@pattern_app.command("add", help="Add a control pattern pair (scene image, target image). " + AT_TIME)
def pattern_add(
    stage: StageArg,
    kind: Annotated[Kind, typer.Argument(help="glow, fog or ray.")],
    scene: Annotated[str, typer.Option("--scene", help="Scene-image pixels: CX,CY:EX,EY (glow), X0,Y0:X1,Y1 "
                                       "(fog), EX,EY (ray: it starts at the light).", show_default=False)],
    target: Annotated[str, typer.Option("--target", help="Target-image pixels: CX,CY:EX,EY or X0,Y0:X1,Y1; a "
                                        "ray's EX,EY alone starts at the light's projected pixel (`inspect` "
                                        "shows it), where the target shows the scene's own view (its size).",
                                        show_default=False)],
    light: Annotated[Optional[str], typer.Option("--light", help="ray: the light prim the ray starts from.")] = None,
    rings: Annotated[Optional[int], typer.Option(min=1, max=MAX_RINGS, show_default=False, help="glow: concentric "
                                                 f"circles (default: the schema's, 4; at most {MAX_RINGS}).")] = None,
    samples: Annotated[Optional[int], typer.Option(min=1, max=MAX_SAMPLES, show_default=False, help="Samples per "
                                                   "circle (glow) or along the line (default: the schema's, 16; at "
                                                   f"most {MAX_SAMPLES}, and {MAX_PATTERN_POINTS} in a glow's "
                                                   "rings together).")] = None,
    weight: Annotated[Optional[float], typer.Option(min=0.0, callback=_finite, show_default=False,
                                                    help="Relative weight of the pattern's samples (default: the "
                                                    "schema's, 1).")] = None,
    name: Annotated[Optional[str], typer.Option(help="Prim name (default: kind and a number).")] = None,
    layer: PatternLayerOpt = None,
    in_root: InRootOpt = False,
):
    """Add a control pattern pair (scene image, target image)."""
    from .usd.write import add_pattern

    if kind is Kind.ray:
        if light is None:
            raise typer.BadParameter("a ray pattern needs --light PRIM", param_hint="--light")
        end = _points(scene, 1, "--scene")[0]
        scene_points = [end, end]
    else:
        scene_points = _points(scene, 2, "--scene")
    if kind is Kind.ray and ":" not in target:      # the start: the light's pixel (usdfog.rules)
        target_points = [None, _points(target, 1, "--target")[0]]
    else:
        target_points = _points(target, 2, "--target")
    # What makes a pattern valid (a length, inside its images, a name, a ray's light) is usdfog.rules',
    # which add_pattern asks.
    path = add_pattern(stage, kind.value, scene_points, target_points, light=light, rings=rings, samples=samples,
                       weight=weight, name=name, layer=_pattern_layer(stage, layer, in_root), colour=_Colour.choice)
    print(path)


@pattern_app.command("list", help="List the stage's fit settings and control patterns (a ray's scene start: "
                                  "its light's projected pixel). " + AT_TIME)
def pattern_list(stage: StageArg, layer: LayerOpt = [],
                 as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object.")] = False):
    from .patterns import with_ray_starts
    from .usd.read import read_fit_settings, read_stage
    from .usd.stage import open_stage

    composed = open_stage(stage, layer)
    settings = read_fit_settings(composed)
    if settings is not None and any(p.kind == "ray" for p in settings.patterns):
        settings = with_ray_starts(settings, read_stage(composed, camera=settings.camera, colour=_Colour.choice))
    data = dataclasses.asdict(settings) if settings else {"patterns": []}
    if as_json:
        print(json.dumps(data, indent=2))
        return
    if settings is None:
        print("no fit settings and no patterns")
        return
    size = settings.scene_resolution
    print(f"target {settings.target or '(none)'}  colour space {settings.target_colorspace or '(from the file)'}  "
          f"camera {settings.camera or '(the only one)'}  scene resolution {f'{size[0]}x{size[1]}' if size else '(default)'}")
    print(f"objective {settings.objective}  scattering {settings.scattering}  alpha {settings.alpha:g} "
          f"beta {settings.beta:g}  lights to fit {', '.join(settings.lights) or '(every light the patterns see)'}")
    def xy(point):
        return f"{point[0]:g},{point[1]:g}"

    for p in settings.patterns:
        start = "(no pixel)" if p.scene_start is None else xy(p.scene_start)
        scene = f"{start}:{xy(p.scene_end)}"
        extra = f"  light {p.light}" if p.light else ""
        print(f"{p.name:12s} {p.kind:4s}  scene {scene}  target {xy(p.target_start)}:{xy(p.target_end)}  "
              f"rings {p.rings}  samples {p.samples}  weight {p.weight:g}{extra}")


@pattern_app.command("remove")
def pattern_remove(stage: StageArg, name: Annotated[str, typer.Argument(help="The pattern's name.")],
                   layer: PatternLayerOpt = None, in_root: InRootOpt = False):
    """Remove a control pattern."""
    from .usd.write import remove_pattern

    print(remove_pattern(stage, name, layer=_pattern_layer(stage, layer, in_root)))


@pattern_app.command("settings")
def pattern_settings(
    stage: StageArg,
    target: Annotated[Optional[Path], typer.Option("--target-image", readable=False,
                                                   help="The target image (stored relative to the layer).")] = None,
    colorspace: Annotated[Optional[str], typer.Option("--target-colorspace", callback=_colorspace,
                                                      help="OCIO colour space of the target.")] = None,
    camera: CameraOpt = None,
    scene_resolution: Annotated[Optional[str], typer.Option(help="WxH of the scene image the patterns are drawn on.")] = None,
    alpha: Annotated[Optional[float], typer.Option(min=0.0, callback=_finite, help="Weight of E_fog.")] = None,
    beta: Annotated[Optional[float], typer.Option(min=0.0, callback=_finite, help="Weight of E_light.")] = None,
    objective: Annotated[Optional[Objective], typer.Option(help="What the samples compare (schemas/README.md).")] = None,
    scattering: Annotated[Optional[Scattering], typer.Option(help="The transport the fit's values are for "
                                                             "(schemas/README.md).")] = None,
    fit_light: Annotated[Optional[list[str]], typer.Option("--fit-light", help="A light to fit (repeat; default all).")] = None,
    layer: PatternLayerOpt = None,
    in_root: InRootOpt = False,
):
    """Set what `usdfog fit` matches: target image, camera, scene resolution, alpha, beta, objective, scattering, lights."""
    from .usd.write import configure

    print(configure(stage, layer=_pattern_layer(stage, layer, in_root), target=target, colorspace=colorspace, camera=camera,
                    scene_resolution=_resolution(scene_resolution, "--scene-resolution"), alpha=alpha, beta=beta,
                    objective=objective and objective.value, scattering=scattering and scattering.value,
                    lights=fit_light))


DrawStageArg = Annotated[Path, typer.Argument(help="The USD stage (Save writes its sidecar, or --layer, or with "
                                              "--in-root its root layer).", callback=_resolved,
                                              metavar="STAGE", show_default=False, readable=False)]


@app.command(help="Draw the control patterns on the scene image and the target in a browser: save, fit, "
             "compare.\n\nServes a page on 127.0.0.1 until Ctrl-C; the first line printed is its URL (with its "
             "token). " + AT_TIME)
def draw(
    stage: DrawStageArg,
    target: Annotated[Optional[Path], typer.Option("--target", readable=False, callback=_resolved, help="Target image (default: the "
                                                   "stage's usdfog:fit:target; Save stores it).")] = None,
    layer: PatternLayerOpt = None,
    in_root: InRootOpt = False,
    camera: CameraOpt = None,
    port: Annotated[int, typer.Option(min=0, max=65535, help="Port on 127.0.0.1 (0: a free one).")] = 0,
    no_browser: Annotated[bool, typer.Option("--no-browser", help="Only print the page's URL.")] = False,
):
    from .draw import serve

    return serve(stage, target=target, layer=_pattern_layer(stage, layer, in_root), camera=camera, port=port,
                 open_browser=not no_browser, colour=_Colour.choice)


@app.command()
def fit(
    stage: StageArg,
    target: Annotated[Optional[Path], typer.Option("--target", readable=False, callback=_resolved, help="Target image (default: the stage's "
                                                   "usdfog:fit:target).")] = None,
    target_colorspace: Annotated[Optional[str], typer.Option(callback=_colorspace,
                                                             help="OCIO colour space of the target's pixels.")] = None,
    layer: LayerOpt = [],
    out: Annotated[Optional[Path], typer.Option("--out", readable=False,
                                                help="Override layer to write (default: <stem>.fogfit.usda next to the stage).")] = None,
    into: Annotated[Optional[Path], typer.Option("--into", readable=False, callback=_resolved,
                                                 help="Insert the layer as this shot's strongest sublayer.")] = None,
    max_evals: Annotated[Optional[int], typer.Option(min=1, show_default=False, help="Hard cap on trials, every one "
                                                     f"counted (default: {FitOptions.max_evals}).")] = None,
    method: Annotated[Optional[Method], typer.Option(show_default=False, help="Optimiser (docs/stability.md compares "
                                                     f"them; default: {FitOptions.method}).")] = None,
    start: Annotated[Optional[Start], typer.Option(show_default=False, help="Where the search starts: scan (variable "
                                                   "projection, whatever the stage's values) or stage (its values, "
                                                   f"as the thesis did; default: {FitOptions.start}).")] = None,
    steps: Annotated[Optional[int], typer.Option(min=1, show_default=False, help="Ray-march steps per light per ray "
                                                 "in trials (default: the fewest that meet the tolerance; the "
                                                 "renderer's default for --trials full).")] = None,
    trials: Annotated[Optional[TrialMode], typer.Option(show_default=False, help="How a trial is evaluated: table, "
                                                        "exact (decomposed once on the GPU), pixels, full (the GL ray "
                                                        f"caster per trial; default: {TrialOptions.mode}).")] = None,
    objective: Annotated[Optional[Objective], typer.Option(show_default=False, help="What the samples compare "
                                                           "(default: the stage's usdfog:fit:objective).")] = None,
    scattering: Annotated[Optional[Scattering], typer.Option(show_default=False, help="The transport the values are "
                                                             "for: multiple (path tracers; no ambient), single (the "
                                                             "thesis' single scattering plus ambient L_m), auto "
                                                             "(default: the stage's usdfog:fit:scattering, auto: "
                                                             "multiple).")] = None,
    time_code: TimeOpt = None,
    frames: Annotated[Optional[str], typer.Option(show_default=False, help="Fit a sequence: FIRST-LAST[xSTEP] "
                                                  "(or a comma list), frame F at time code F, the --target's "
                                                  "#### or %04d filled in; one layer of time samples.")] = None,
    smooth: Annotated[Optional[float], typer.Option(min=0.0, callback=_finite, show_default=False,
                                                    help="A sequence's temporal smoothness: the previous frame "
                                                    "weighs as this many frames of evidence (default 0: none).")] = None,
    polish: Annotated[Optional[Polish], typer.Option(show_default=False, help="Then refit with a path tracer in "
                                                     "the loop, for renderers that trace multiple scattering: "
                                                     "pathtrace (Mitsuba 3, pip install 'usdfog\\[pathtrace]'); "   # \\[: rich markup
                                                     "writes ambient 0 (default: none).")] = None,
    require_converged: Annotated[bool, typer.Option("--require-converged", help="Exit 7 and write nothing when the "
                                                    "fit does not converge.")] = False,
    fog_material: Annotated[bool, typer.Option(help="Also write the fog as a box with a MaterialX volume material "
                                               "(renderers read it; --no-fog-material for a studio's own).")] = True,
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object with the result.")] = False,
    report: Annotated[Optional[Path], typer.Option("--report", readable=False,
                                                   help="Write a contact sheet and the convergence curve here.")] = None,
):
    """Fit STAGE's fog and lights to a target image; write the result as an override layer."""
    from . import text
    from .job import job_from_fields, run_fit

    fields = dict(stage=stage, target=target, target_colorspace=target_colorspace, layers=layer, out=out,
                               into=into, time=time_code, report=report, require_converged=require_converged,
                               fog_material=fog_material,
                               objective=objective and objective.value, scattering=scattering and scattering.value,
                               frames=frames, smooth=smooth,
                               method=method and method.value, max_evals=max_evals, start=start and start.value,
                               trials=trials and trials.value, steps=steps, polish=polish and polish.value)
    try:
        job = job_from_fields(fields, colour=_Colour.choice)
    except FieldError as exc:   # the field is the option of the same name
        raise UsageError(f"--{exc.field.replace('_', '-')}: {exc.problem}") from None

    from .progress import Phases

    progress = Phases(quiet=_Verbosity.level < 0)       # the fit's line, then the report's
    try:
        summary = run_fit(job, progress=lambda step: progress.update(step.label, step.text(), step.fraction, step.bound))
    finally:
        progress.close()
    for warning in summary.warnings:
        _note(f"warning: {warning}")
    if _Verbosity.level > 0:
        _note(f"model: {json.dumps(summary.model.to_json())}")
    if as_json:
        print(json.dumps(summary.to_json(), indent=2))
    else:
        print(text.fit(summary))
    if job.require_converged and not summary.converged:
        raise NotConverged(f"{stage}: {summary.message} (status {summary.status}; --require-converged: nothing written)")


@app.command()
def batch(
    manifest: Annotated[Path, typer.Argument(help="The shots: a .jsonl file (a JSON object per line) or a .toml "
                                             "file ([[shot]] tables), with fit's options as fields.",
                                             metavar="MANIFEST", show_default=False, readable=False)],
    workers: Annotated[Optional[int], typer.Option(min=1, max=MAX_WORKERS, show_default=False, help="Worker "
                                                   "processes of the LocalCluster on this machine (default: the "
                                                   f"CPU count; at most {MAX_WORKERS}).")] = None,
    scheduler: Annotated[Optional[str], typer.Option(help="Run on an existing Dask cluster: its scheduler's "
                                                     "address, tcp://HOST:PORT.")] = None,
    worker_timeout: Annotated[Optional[float], typer.Option("--worker-timeout", metavar="SECONDS", show_default=False,
                                                            help="With --scheduler: how long to wait for the "
                                                            f"cluster's first worker (default: {WORKER_TIMEOUT:g} "
                                                            "s); exit 9 when none joined.")] = None,
    results: Annotated[Optional[Path], typer.Option("--results", readable=False, help="Append a JSON line per "
                                                    "shot to this file as each finishes.")] = None,
    resume: Annotated[bool, typer.Option("--resume", help="Skip shots whose layer exists and was made from the "
                                         "inputs as they are now.")] = False,
    as_json: Annotated[bool, typer.Option("--json", help="Print a JSON line per shot and one with the summary.")] = False,
    strict: Annotated[bool, typer.Option("--strict", help="A shot whose --into shot's own opinions win over fitted "
                                         "values fails (exit code 5 in its line; its layer is written).")] = False,
):
    """Fit every shot of MANIFEST on Dask: a result per shot as it finishes, then a summary (a shot without
    a time field is read as fit reads it)."""
    import logging

    from . import text
    from .batch import BatchOptions, run_batch
    from .errors import ShotsFailed
    from .progress import Progress

    options = BatchOptions(workers=workers, scheduler=scheduler, worker_timeout=worker_timeout, results=results,
                           resume=resume, strict=strict, colour=_Colour.choice,
                           # Dask's own warnings (a nanny's "restarting", "still alive after") are its business:
                           # only with -v; a worker lost is in the shot's line.
                           logs={-1: logging.ERROR, 0: logging.ERROR}.get(_Verbosity.level, logging.INFO))
    progress = Progress("batch", quiet=_Verbosity.level < 0)     # a live line on a terminal, a line every 5 s in a log
    try:
        tally = run_batch(manifest, options, emit=lambda r: print(json.dumps(r) if as_json else text.shot(r), flush=True),
                          progress=progress.update)
    finally:
        progress.close()
    print(json.dumps({"summary": tally.to_json()}) if as_json else f"usdfog: batch: {tally.text()}", flush=True)
    if tally.failed:
        raise ShotsFailed(f"{manifest}: {tally.failed} of {tally.shots} shots failed (exit codes in their lines)")


@app.command()
def export(
    stage: StageArg,
    output: Annotated[Path, _output("Layer to write (.usda, .usdc, .usd).")],
    layer: LayerOpt = [],
    time_code: TimeOpt = None,
):
    """Write STAGE's fog as renderers read it: a box with a MaterialX volume material, to sublayer."""
    from .images import check_output
    from .job import LAYER_FORMATS
    from .usd.write import export_fog

    check_output(output, LAYER_FORMATS)
    print(export_fog(stage, layer, output, time_code, colour=_Colour.choice))


@app.command()
def blender(
    stage: StageArg,
    output: Annotated[Path, _output("The Blender file to write (.blend).")],
    layer: LayerOpt = [],
    camera: CameraOpt = None,
    resolution: ResolutionOpt = None,
    time_code: TimeOpt = None,
    scattering: Annotated[Scattering, typer.Option(help="What the fog's values are for: single (usdfog's model: "
                                                   "volume bounces 0, L_m as emission), multiple (a path "
                                                   "tracer's: 64 bounces, no L_m), or auto: what the fog's "
                                                   "usdfog:scattering says.")] = Scattering.auto,
    samples: Annotated[int, typer.Option(min=1, help="Cycles' samples per pixel (adaptive).")] = BlenderSettings.samples,
):
    """Build STAGE as a Blender shot for Cycles: geometry, camera, lights, materials, the fog box with its
    volume material and the render settings the fit needs (bpy: pip install 'usdfog\\[blender]')."""
    from . import blender as shot
    from . import camera as cam
    from .images import check_output
    from .outputs import atomic_path
    from .usd.read import read_stage
    from .usd.stage import open_stage

    size = _resolution(resolution, "--resolution")
    shot.require()       # before any work: exit 6 without bpy
    check_output(output, (".blend",))
    composed = open_stage(stage, layer)
    scene = read_stage(composed, camera=camera, time=time_code, colour=_Colour.choice)
    _warn_skipped(scene, "not built")
    look = shot.scattering_for(scene) if scattering is Scattering.auto else scattering.value
    width, height = size or cam.default_resolution(scene.camera)
    with atomic_path(output) as tmp:
        notes = shot.save(scene, shot.settings(look, width, height, samples=samples), tmp)
    for note in notes:
        _note(f"warning: {note}")
    print(output)
    if sys.stderr.isatty():
        _note(f"wrote {output} ({width}x{height}, {look} scattering, {samples} samples)")


@app.command()
def version():
    """Print usdfog's version."""
    print(__version__)


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised where Python runs next so that every `with` block cleans up on its way out."""


_SIGNALLED: list[int] = []   # the signals that interrupted this run (typer returns 130 for any)


def interrupted() -> bool:
    """Whether a signal ended the last main()."""
    return bool(_SIGNALLED)


def _terminate(signum, frame):
    _SIGNALLED.append(signum)
    raise Terminated()


def _interrupt(signum, frame):
    _SIGNALLED.append(signum)
    raise KeyboardInterrupt()


def _usage_line(exc: typer.TyperException) -> str:
    """A usage error (typer's, from its click) as one line naming the option."""
    kind = type(exc).__name__
    if kind == "NoSuchOption":
        maybe = f" (did you mean {', '.join(exc.possibilities)}?)" if exc.possibilities else ""
        return f"{exc.option_name}: no such option{maybe}"
    param = getattr(exc, "param", None)
    hint = getattr(exc, "param_hint", None) or (param.opts[0] if param is not None and param.opts else None)
    hint = hint if isinstance(hint, str) or hint is None else " / ".join(hint)
    if kind == "MissingParameter":
        return f"{hint or 'an argument'}: missing (see --help)"
    message = getattr(exc, "message", None) or exc.format_message()
    return f"{hint}: {message}" if hint else message


def _error(message: str, code: int, argv) -> int:
    """One line on stderr; with --json also a JSON object on stdout (message, exit code, and what it
    names: the text before the message's first ': ')."""
    message = " ".join(message.split())
    print(f"usdfog: error: {message}", file=sys.stderr)
    if "--json" in (sys.argv[1:] if argv is None else argv):
        print(json.dumps({"error": message, "exit_code": code, "subject": message.split(": ", 1)[0]}))
    return code


@functools.cache
def _command():
    """The click command that typer makes of `app`, made once: typer makes it anew at each call
    (0.04-0.1 s of reading every command's signature), and tests call main() by the thousand."""
    return typer.main.get_command(app)


def main(argv: list[str] | None = None) -> int:
    """Run the CLI; the one place where errors become exit codes (README, "Exit codes")."""
    for stream in (sys.stdout, sys.stderr):   # file names that are not UTF-8 print escaped
        if hasattr(stream, "reconfigure"):
            stream.reconfigure(errors="backslashreplace")
    # What the commands import, imported before the handlers go in: an interrupt inside an import
    # would have pxr print a traceback of its own.
    from . import job, render  # noqa: F401
    from .usd import read, write  # noqa: F401
    _Verbosity.level, _Colour.choice = 0, None
    handlers = {}
    if threading.current_thread() is threading.main_thread():
        handlers = {signal.SIGTERM: signal.signal(signal.SIGTERM, _terminate),
                    signal.SIGINT: signal.signal(signal.SIGINT, _interrupt)}
    _SIGNALLED.clear()
    try:
        result = _command().main(args=argv, prog_name="usdfog", standalone_mode=False)
        if _SIGNALLED:     # typer (0.2x) turned the interrupt into a plain exit status 130
            raise Terminated() if _SIGNALLED[0] == signal.SIGTERM else KeyboardInterrupt()
        return result if isinstance(result, int) else 0
    except typer.Exit as exc:
        return exc.exit_code
    except typer.Abort:
        print("usdfog: interrupted", file=sys.stderr)
        return 130
    except typer.TyperException as exc:   # usage errors
        return _error(_usage_line(exc), getattr(exc, "exit_code", 2), argv)
    except UsdFogError as exc:
        return _error(str(exc), exc.exit_code, argv)
    except Terminated:
        print("usdfog: terminated (SIGTERM)", file=sys.stderr)
        return 128 + signal.SIGTERM
    except KeyboardInterrupt:
        print("usdfog: interrupted (SIGINT)", file=sys.stderr)
        return 130
    except Exception as exc:  # a bug: one line, with the traceback on request
        if os.environ.get("USDFOG_DEBUG"):
            raise
        print(f"usdfog: internal error: {type(exc).__name__}: {' '.join(str(exc).split())} "
              "(set USDFOG_DEBUG=1 for a traceback)", file=sys.stderr)
        return 1
    finally:
        for signum, handler in handlers.items():
            signal.signal(signum, handler)


if __name__ == "__main__":
    sys.exit(main())
