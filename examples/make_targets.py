"""Regenerate each example's target image and fit set-up (patterns and settings).

    python examples/make_targets.py

For each example this renders `look.usda` (the hidden values the target shows) over the stage into
`target.jpg`, 600 pixels wide, at 1024 steps (more than any fit uses), as a JPEG like a plate or
photo would come, and writes `fit.usda`: the fit settings and control patterns, in a layer of their
own so the stage file stays as written.
usdfog never reads look.usda when fitting; it is here so that the fitted values can be checked.
"""

import pathlib
import sys

import numpy as np
import OpenImageIO as oiio

from usdfog import camera as cam
from usdfog import images
from usdfog.cli import main
from usdfog.usd.read import read_scene

HERE = pathlib.Path(__file__).resolve().parent
SIZE = (600, 400)
STEPS = 1024      # finer than any fit's trials: a photograph has no step count


def cli(*args):
    code = main([str(a) for a in args])
    if code:
        sys.exit(code)


def render_target(example: pathlib.Path, stage: pathlib.Path):
    exr = example / "target.exr"
    cli("render", stage, "--layer", example / "look.usda", "-o", exr, "--resolution", f"{SIZE[0]}x{SIZE[1]}",
        "--steps", STEPS)
    encoded = images.display_encode(images.read_exr(exr))
    exr.unlink()
    buf = oiio.ImageBuf(oiio.ImageSpec(*SIZE, 3, oiio.FLOAT))
    buf.set_pixels(oiio.ROI(), encoded)
    buf.specmod().attribute("Compression", "jpeg:92")
    buf.write(str(example / "target.jpg"), "uint8")


def start(name: str) -> tuple[pathlib.Path, pathlib.Path]:
    """The example's stage, with its target rendered and an empty fit layer: (stage, layer)."""
    example = HERE / name
    stage = example / f"{name}.usda"
    render_target(example, stage)
    return stage, fresh_layer(example, stage)


def fresh_layer(example: pathlib.Path, stage: pathlib.Path) -> pathlib.Path:
    layer = example / "fit.usda"
    layer.unlink(missing_ok=True)
    cli("pattern", "settings", stage, "--layer", layer, "--target-image", example / "target.jpg",
        "--scene-resolution", f"{SIZE[0]}x{SIZE[1]}")
    return layer


def projected(stage: pathlib.Path) -> dict[str, np.ndarray]:
    scene = read_scene(stage)
    return {l.path: cam.project(scene.camera, *SIZE, l.position[None])[0][0]
            for l in scene.lights if l.kind == "sphere"}


def fog_lines(stage: pathlib.Path, layer: pathlib.Path, **lines: str):
    """Fog lines drawn at the same place on the scene image and the target (same camera)."""
    for name, line in lines.items():
        cli("pattern", "add", stage, "fog", "--scene", line, "--target", line, "--samples", 32,
            "--name", name, "--layer", layer)


def street_lamps():
    stage, layer = start("street_lamps")
    for path, (x, y) in projected(stage).items():   # the target was rendered from this camera
        c = f"{x:.1f},{y:.1f}:{x + 60:.1f},{y:.1f}"
        cli("pattern", "add", stage, "glow", "--scene", c, "--target", c, "--rings", 5, "--samples", 24,
            "--name", "glow_" + path.rsplit("/", 1)[-1], "--layer", layer)
    fog_lines(stage, layer, fog_road="300,399:300,220", fog_kerb="20,380:240,240", fog_sky="10,30:590,30")


def foggy_pier():
    stage, layer = start("foggy_pier")
    fog_lines(stage, layer, fog_left="150,280:300,185", fog_right="445,280:300,185", fog_deck="300,399:300,180")


def god_rays():
    stage, layer = start("god_rays")
    (lx, ly), = projected(stage).values()
    light = "/World/Lights/Spot"
    ends = [(90, 280), (150, 280), (215, 282), (300, 285), (480, 292), (120, 300), (260, 300), (590, 200),
            (590, 90), (420, 330)]
    for k, (x, y) in enumerate(ends):
        cli("pattern", "add", stage, "ray", "--light", light, "--scene", f"{x},{y}",
            "--target", f"{float(lx)!r},{float(ly)!r}:{x},{y}", "--samples", 32, "--name", f"ray{k + 1}", "--layer", layer)


if __name__ == "__main__":
    street_lamps()
    foggy_pier()
    god_rays()
