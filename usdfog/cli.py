"""`usdfog`: a thin typer CLI over the Python API. Only `main` turns errors into exit codes."""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path
from typing import Annotated, Optional

import typer

from . import __version__
from .errors import UsdFogError

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  help="Make a USD shot's fog and lights look like a reference image.")

StageArg = Annotated[Path, typer.Argument(help="The USD stage (never modified).", metavar="STAGE", show_default=False,
                                              readable=False)]
# readable=False: usdfog's own checks give the one-line error and exit code.
LayerOpt = Annotated[list[Path], typer.Option("--layer", readable=False, help="Extra layer composed over the stage, "
                                              "strongest first (in a session layer; no file is touched).")]
CameraOpt = Annotated[Optional[str], typer.Option("--camera", help="Camera prim path (default: the stage's only camera).")]
TimeOpt = Annotated[Optional[float], typer.Option("--time", help="Time code to read every value at (default: Default).")]


def _resolution(value: Optional[str]) -> Optional[tuple[int, int]]:
    if value is None:
        return None
    try:
        w, h = (int(v) for v in value.lower().split("x"))
    except ValueError:
        raise typer.BadParameter(f"{value!r} is not WxH, e.g. 600x400") from None
    if w < 1 or h < 1:
        raise typer.BadParameter(f"{value!r}: width and height must be at least 1")
    return w, h


def _note(message: str):
    print(f"usdfog: {message}", file=sys.stderr)


@app.command()
def render(
    stage: StageArg,
    output: Annotated[Path, typer.Option("-o", "--output", help="Image to write: .exr (linear) or .png (sRGB display).",
                                         show_default=False, readable=False)],
    layer: LayerOpt = [],
    camera: CameraOpt = None,
    resolution: Annotated[Optional[str], typer.Option(help="WxH (default: 600 wide at the camera's aperture aspect).")] = None,
    steps: Annotated[int, typer.Option(min=1, help="Ray-march samples per light per ray.")] = 400,
    time_code: TimeOpt = None,
    shadows: Annotated[bool, typer.Option(help="Shadow maps for god rays and cast shadows.")] = True,
    view: Annotated[str, typer.Option(help="OpenColorIO view of the sRGB display, for .png.")] = "Un-tone-mapped",
):
    """Render STAGE's fog and lights with usdfog's ray caster."""
    from . import camera as cam
    from .images import check_output, write_image
    from .render import Renderer, RenderOptions
    from .usd.read import read_scene

    size = _resolution(resolution)
    check_output(output)
    started = time.perf_counter()
    scene = read_scene(stage, layers=layer, camera=camera, time=time_code)
    if scene.medium is None:
        _note(f"{stage}: no Volume with FogMediumAPI; rendering without fog")
    width, height = size or cam.default_resolution(scene.camera)
    with Renderer(scene, width, height, RenderOptions(steps=steps, shadows=shadows)) as renderer:
        image = renderer.render()
    write_image(output, image, view=view)
    if sys.stderr.isatty():
        _note(f"wrote {output} ({width}x{height}, {steps} steps, {time.perf_counter() - started:.2f} s)")


@app.command()
def inspect(
    stage: StageArg,
    layer: LayerOpt = [],
    camera: CameraOpt = None,
    time_code: TimeOpt = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object.")] = False,
):
    """Show what usdfog reads from STAGE: camera, lights and their emission, medium, what it skips."""
    from . import report
    from .usd.read import read_scene

    scene = read_scene(stage, layers=layer, camera=camera, time=time_code)
    print(json.dumps(report.describe(scene), indent=2) if as_json else report.text(scene))


@app.command()
def version():
    """Print usdfog's version."""
    print(__version__)


def main(argv: list[str] | None = None) -> int:
    try:
        app(args=argv, prog_name="usdfog")
    except SystemExit as exc:
        return exc.code if isinstance(exc.code, int) else 0 if exc.code is None else 1
    except UsdFogError as exc:
        print(f"usdfog: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print("usdfog: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # a bug: one line, with the traceback on request
        if os.environ.get("USDFOG_DEBUG"):
            raise
        print(f"usdfog: internal error: {type(exc).__name__}: {exc} (set USDFOG_DEBUG=1 for a traceback)",
              file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
