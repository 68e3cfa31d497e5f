"""A corpus of bad inputs, each held to the CLI's error contract (README, "Exit codes").

Every case builds its files in a directory of its own, runs `usdfog.cli.main` in-process and
asserts: the documented exit code; exactly one line on stderr (captured at the fd level, capfd, so
that what pxr, libpng, libjpeg or OpenEXR print from C counts), starting `usdfog: error: ` and
naming the thing at fault; no traceback; nothing on stdout (under --json, the one JSON error
object the README documents); nothing added to or left in the case's
directory; every file there byte-identical (sha256) with its mode unchanged.

Cases are data: (id, build, exit code, substrings of the line). `build(d)` writes the case's files
into `d` and returns the argv. Most fail before any GL work; those that render use 16x12 pixels
and 4 steps.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import stat
from pathlib import Path
from typing import Callable

import numpy as np
import OpenEXR
import OpenImageIO as oiio
import pytest

from usdfog.cli import main

from test_cli_errors import TEXTURED_DOME, directory_for_nobody, run_unprivileged

USAGE, INPUT, SCENE, OUTPUT, RENDER = 2, 3, 4, 5, 6
FAST = ["--resolution", "16x12", "--steps", "4"]
FIT_FAST = ["--steps", "4", "--max-evals", "5"]

# -- stage text ------------------------------------------------------------------------------------

HEADER = '''#usda 1.0
(
    defaultPrim = "World"
    metersPerUnit = 1
    upAxis = "Y"
)
'''


def block(kind: str, name: str, props: dict, override: dict, api: str = "", indent: str = "    ") -> str:
    """`def kind "name"` with `props` (key: line), `override` replacing (or, None, dropping) lines
    by key and adding new keys."""
    lines = {**props, **override}
    body = "\n".join(f"{indent}    {line}" for line in lines.values() if line is not None)
    meta = f' (\n{indent}    prepend apiSchemas = [{api}]\n{indent})' if api else ""
    return f'{indent}def {kind} "{name}"{meta}\n{indent}{{\n{body}\n{indent}}}\n'


CAMERA = {
    "focal": "float focalLength = 35",
    "hap": "float horizontalAperture = 36",
    "vap": "float verticalAperture = 24",
    "clip": "float2 clippingRange = (0.1, 100)",
    "translate": "double3 xformOp:translate = (0, 1.5, 6)",
    "order": 'uniform token[] xformOpOrder = ["xformOp:translate"]',
}
LAMP = {
    "intensity": "float inputs:intensity = 300",
    "radius": "float inputs:radius = 0.05",
    "normalize": "bool inputs:normalize = 1",
    "translate": "double3 xformOp:translate = (0, 2, 0)",
    "order": 'uniform token[] xformOpOrder = ["xformOp:translate"]',
}
SUN = {
    "intensity": "float inputs:intensity = 2",
    "angle": "float inputs:angle = 0.5",
    "rotate": "float3 xformOp:rotateXYZ = (-60, 0, 0)",
    "order": 'uniform token[] xformOpOrder = ["xformOp:rotateXYZ"]',
}
GROUND = {
    "size": "double size = 1",
    "scale": "float3 xformOp:scale = (10, 0.1, 10)",
    "order": 'uniform token[] xformOpOrder = ["xformOp:scale"]',
}
QUAD = {
    "counts": "int[] faceVertexCounts = [4]",
    "indices": "int[] faceVertexIndices = [0, 1, 2, 3]",
    "points": "point3f[] points = [(-1, 0, -1), (1, 0, -1), (1, 0, 1), (-1, 0, 1)]",
}
FOG = {
    "extinction": "float usdfog:extinction = 0.2",
    "albedo": "float usdfog:albedo = 0.9",
    "ambient": "float usdfog:ambient = 0.01",
    "extent": "float3[] extent = [(-5, 0, -5), (5, 4, 5)]",
}
FOG_API = '"FogMediumAPI"'
SHADER = {
    "id": 'uniform token info:id = "UsdPreviewSurface"',
    "diffuse": "color3f inputs:diffuseColor = (0.6, 0.3, 0.1)",
    "roughness": "float inputs:roughness = 0.5",
    "out": "token outputs:surface",
}


def camera(**override) -> str:
    return block("Camera", "Camera", CAMERA, override)


def lamp(**override) -> str:
    return block("SphereLight", "Lamp", LAMP, override)


def fog(**override) -> str:
    return block("Volume", "Fog", FOG, override, FOG_API)


def material(**override) -> str:
    shader = block("Shader", "S", SHADER, override, indent="        ")
    return ('    def Material "Paint"\n    {\n        token outputs:surface.connect = </World/Paint/S.outputs:surface>\n'
            f'{shader}    }}\n'
            '    def Cube "Box" (\n        prepend apiSchemas = ["MaterialBindingAPI"]\n    )\n    {\n'
            '        rel material:binding = </World/Paint>\n    }\n')


def shot(*, cameras: str | None = None, lights: str | None = None, geometry: str | None = None,
         medium: str | None = None, root: str = "", header: str = HEADER) -> str:
    """A valid shot, or one with a part replaced: /World holds the camera, the lights, the
    geometry and the fog; `root` is added after /World (settings, other root prims)."""
    return (header + 'def Xform "World"\n{\n' + (camera() if cameras is None else cameras)
            + (lamp() if lights is None else lights)
            + (block("Cube", "Ground", GROUND, {}) if geometry is None else geometry)
            + (fog() if medium is None else medium) + "}\n" + root)


PATTERN = {
    "kind": 'uniform token usdfog:pattern:kind = "fog"',
    "samples": "uniform int usdfog:pattern:samples = 4",
    "scene:start": "uniform float2 usdfog:pattern:scene:start = (2, 2)",
    "scene:end": "uniform float2 usdfog:pattern:scene:end = (12, 10)",
    "target:start": "uniform float2 usdfog:pattern:target:start = (2, 2)",
    "target:end": "uniform float2 usdfog:pattern:target:end = (12, 10)",
}
SETTINGS = {
    "resolution": "uniform int2 usdfog:fit:sceneResolution = (16, 12)",
    "target": "asset usdfog:fit:target = @./target.png@",
}


def pattern(name: str = "fog1", **override) -> str:
    return block("FogControlPattern", name, PATTERN, override, indent="    ")


def settings(patterns: str | None = None, **override) -> str:
    text = block("FogFitSettings", "UsdFogFit", SETTINGS, override, indent="")
    inner = pattern() if patterns is None else patterns
    return text[:text.rindex("}")] + inner + "}\n"


# -- images ----------------------------------------------------------------------------------------

def _gradient(w: int = 16, h: int = 12, noise: bool = False) -> np.ndarray:
    y, x = np.mgrid[0:h, 0:w]
    rgb = np.stack([x / w, y / h, 0.5 + 0 * x], axis=-1).astype(np.float32) * 0.8 + 0.1
    if noise:
        rgb = rgb + np.random.default_rng(1).uniform(-0.1, 0.1, rgb.shape).astype(np.float32)
    return np.clip(rgb, 0, 1)


def write_pixels(path: Path, pixels: np.ndarray, channels: str = "RGB"):
    """Pixels as the file's format has them: EXR through OpenEXR (any channel names), others
    8-bit through OpenImageIO."""
    if path.suffix == ".exr":
        if channels == "RGB":
            data = {"RGB": np.ascontiguousarray(pixels, dtype=np.float32)}
        else:
            data = {c: np.ascontiguousarray(pixels[..., i], dtype=np.float32) for i, c in enumerate(channels)}
        with OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}, data) as exr:
            exr.write(str(path))
        return
    h, w, n = pixels.shape
    out = oiio.ImageOutput.create(str(path))
    assert out is not None and out.open(str(path), oiio.ImageSpec(w, h, n, oiio.UINT8)), oiio.geterror()
    assert out.write_image(np.ascontiguousarray(pixels, dtype=np.float32))
    out.close()


MAGIC = {".png": b"\x89PNG\r\n\x1a\n", ".jpg": b"\xff\xd8\xff\xe0", ".exr": b"\x76\x2f\x31\x01",
         ".tif": b"II*\x00"}


def image(path: Path, kind: str):
    """A target image that is wrong in the way `kind` says."""
    if kind == "empty":
        path.write_bytes(b"")
    elif kind == "garbage":
        path.write_bytes(MAGIC.get(path.suffix, b"") + np.random.default_rng(7).bytes(600))
    elif kind == "text":
        path.write_text("this is not an image\n")
    elif kind == "truncated":
        write_pixels(path, _gradient(160, 120, noise=True))
        data = path.read_bytes()
        path.write_bytes(data[:len(data) * 3 // 5])
    elif kind == "black":
        write_pixels(path, np.zeros((12, 16, 3), np.float32))
    elif kind == "nan":
        pixels = _gradient()
        pixels[3, 4, 1] = np.nan
        write_pixels(path, pixels)
    elif kind == "inf":
        pixels = _gradient()
        pixels[5, 5, 0] = np.inf
        write_pixels(path, pixels)
    elif kind == "negative-inf":
        pixels = _gradient()
        pixels[0, 0, 2] = -np.inf
        write_pixels(path, pixels)
    elif kind == "z-only":
        write_pixels(path, _gradient()[..., :1], channels="Z")
    elif kind == "alpha-only":
        write_pixels(path, _gradient()[..., :1], channels="A")
    elif kind == "uv":
        write_pixels(path, _gradient()[..., :2], channels="UV")
    elif kind == "directory":
        path.mkdir()
    elif kind == "fifo":
        os.mkfifo(path)
    elif kind == "good":
        write_pixels(path, _gradient())
    else:
        raise ValueError(kind)


# -- cases -----------------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class Case:
    id: str
    build: Callable[[Path], list]
    code: int
    names: tuple[str, ...] = ()
    unprivileged: bool = False   # run as `nobody` in a subprocess (root reads files whatever their mode)
    env: Callable[[Path], dict] | None = None     # environment variables the case sets, from its directory


CASES: list[Case] = []


def case(id: str, build, code: int, *names: str, unprivileged: bool = False, env=None):
    assert id not in {c.id for c in CASES}, id
    CASES.append(Case(id, build, code, names, unprivileged, env))


def files(d: Path, spec: dict):
    """Write {name: text | bytes | callable(path)}."""
    for name, content in spec.items():
        path = d / name
        path.parent.mkdir(parents=True, exist_ok=True)
        if callable(content):
            content(path)
        elif isinstance(content, bytes):
            path.write_bytes(content)
        else:
            path.write_text(content)


def render_argv(d: Path, stage="shot.usda", out="out.png", *extra) -> list:
    return ["render", d / stage, "-o", d / out, *FAST, *extra]


COMMANDS = {
    "render": lambda d: render_argv(d),
    "inspect": lambda d: ["inspect", d / "shot.usda"],
    "inspect-json": lambda d: ["inspect", d / "shot.usda", "--json"],
    "list": lambda d: ["pattern", "list", d / "shot.usda"],
    "fit": lambda d: ["fit", d / "shot.usda", *FIT_FAST],
    "add": lambda d: ["pattern", "add", d / "shot.usda", "fog", "--scene", "1,1:5,5", "--target", "1,1:5,5",
                      "--layer", d / "patterns.usda"],
}


def stage_case(id: str, text: str, code: int, *names: str, command: str = "render", extra=(), more: dict | None = None):
    """A case whose shot is `text` (plus `more` files), run with `command`."""
    def build(d):
        files(d, {"shot.usda": text, **(more or {})})
        return COMMANDS[command](d) + [a(d) if callable(a) else a for a in extra]
    case(id, build, code, *names)


# --- the stage file itself ------------------------------------------------------------------------

for command in ("render", "inspect", "list", "fit", "add"):
    case(f"stage-missing-{command}", COMMANDS[command], INPUT, "shot.usda")
for name, content in [
    ("empty", ""),
    ("whitespace", "   \n\n"),
    ("binary-garbage", np.random.default_rng(3).bytes(512)),
    ("nul-bytes", b"\x00" * 64),
    ("text", "this is a text file, not a USD layer\n"),
    ("json", '{"World": {"type": "Xform"}}\n'),
    ("no-header", shot()[len("#usda 1.0\n"):]),
    ("wrong-version", shot().replace("#usda 1.0", "#usda 9.9", 1)),
    ("unclosed-brace", shot()[:-4]),
    ("truncated-mid-value", shot()[:shot().index("float inputs:radius") + 20]),
    ("bad-value", shot().replace("float inputs:radius = 0.05", "float inputs:radius = ")),
    ("bad-metadata", shot().replace('upAxis = "Y"', 'upAxis = ')),
    ("string-for-float", shot().replace("float inputs:radius = 0.05", 'float inputs:radius = "big"')),
    ("tuple-for-float", shot().replace("float inputs:radius = 0.05", "float inputs:radius = (1, 2)")),
    ("duplicate-prim", shot().replace('def Cube "Ground"', 'def Camera "Camera" {}\n    def Cube "Ground"')),
    ("bad-prim-name", shot().replace('"Ground"', '"Gro und"')),
    ("unterminated-string", shot().replace('upAxis = "Y"', 'upAxis = "Y')),
]:
    for command in ("render", "inspect") if name in ("empty", "binary-garbage", "text") else ("render",):
        case(f"stage-{name}-{command}", lambda d, c=content, cmd=command: (files(d, {"shot.usda": c}), COMMANDS[cmd](d))[-1],
             INPUT, "shot.usda")
for suffix in (".txt", ".json", "", ".usdz.bak", ".abc"):
    case(f"stage-extension-{suffix or 'none'}",
         lambda d, s=suffix: (files(d, {f"shot{s}": shot()}), ["render", d / f"shot{s}", "-o", d / "out.png", *FAST])[-1],
         INPUT, f"shot{suffix}")
case("stage-usdc-garbage", lambda d: (files(d, {"shot.usdc": b"PXR-USDC" + b"\x07" * 200}),
                                       render_argv(d, "shot.usdc"))[-1], INPUT, "shot.usdc")
case("stage-usdc-text", lambda d: (files(d, {"shot.usdc": shot()}), render_argv(d, "shot.usdc"))[-1], INPUT, "shot.usdc")
case("stage-usd-garbage", lambda d: (files(d, {"shot.usd": b"\x01\x02garbage"}), render_argv(d, "shot.usd"))[-1],
     INPUT, "shot.usd")
case("stage-directory", lambda d: ((d / "shot.usda").mkdir(), COMMANDS["render"](d))[-1], INPUT, "shot.usda")
case("stage-directory-inspect", lambda d: ((d / "shot.usda").mkdir(), COMMANDS["inspect"](d))[-1], INPUT, "shot.usda")
case("stage-fifo", lambda d: (os.mkfifo(d / "shot.usda"), COMMANDS["render"](d))[-1], INPUT, "shot.usda")
case("stage-fifo-list", lambda d: (os.mkfifo(d / "shot.usda"), COMMANDS["list"](d))[-1], INPUT, "shot.usda")
case("stage-dangling-symlink", lambda d: ((d / "shot.usda").symlink_to(d / "gone.usda"), COMMANDS["render"](d))[-1],
     INPUT, "shot.usda")
case("stage-dev-null", lambda d: ["render", "/dev/null", "-o", d / "out.png", *FAST], INPUT, "/dev/null")
case("stage-unreadable", lambda d: (files(d, {"shot.usda": shot()}), (d / "shot.usda").chmod(0), COMMANDS["inspect"](d))[-1],
     INPUT, "shot.usda", unprivileged=True)
case("stage-unreadable-render", lambda d: (files(d, {"shot.usda": shot()}), (d / "shot.usda").chmod(0),
                                           COMMANDS["render"](d))[-1], INPUT, "shot.usda", unprivileged=True)

# --- layers and composition arcs ------------------------------------------------------------------

GOOD_LAYER = "#usda 1.0\n"
for name, content, where in [
    ("layer-missing", None, "extra.usda"),
    ("layer-garbage", b"\x00\x01garbage", "extra.usda"),
    ("layer-text", "not a layer\n", "extra.usda"),
    ("layer-directory", "dir", "extra.usda"),
    ("layer-fifo", "fifo", "extra.usda"),
]:
    def build(d, content=content):
        files(d, {"shot.usda": shot()})
        if content == "dir":
            (d / "extra.usda").mkdir()
        elif content == "fifo":
            os.mkfifo(d / "extra.usda")
        elif content is not None:
            files(d, {"extra.usda": content})
        return render_argv(d) + ["--layer", d / "extra.usda"]
    case(name, build, INPUT, where)
case("layer-wrong-extension", lambda d: (files(d, {"shot.usda": shot(), "extra.txt": GOOD_LAYER}),
                                         render_argv(d) + ["--layer", d / "extra.txt"])[-1], INPUT, "extra.txt")
case("layer-no-extension", lambda d: (files(d, {"shot.usda": shot(), "extra": GOOD_LAYER}),
                                      render_argv(d) + ["--layer", d / "extra"])[-1], INPUT, "extra")
case("layer-given-twice", lambda d: (files(d, {"shot.usda": shot(), "extra.usda": GOOD_LAYER}),
                                     ["pattern", "list", d / "shot.usda", "--layer", d / "extra.usda",
                                      "--layer", d / "extra.usda"])[-1], USAGE, "--layer", "extra.usda")
case("layer-missing-inspect", lambda d: (files(d, {"shot.usda": shot()}),
                                         ["inspect", d / "shot.usda", "--layer", d / "nope.usda"])[-1], INPUT, "nope.usda")
case("layer-missing-fit", lambda d: (files(d, {"shot.usda": shot(root=settings())}),
                                     ["fit", d / "shot.usda", "--layer", d / "nope.usda", *FIT_FAST])[-1], INPUT, "nope.usda")
case("layer-missing-list", lambda d: (files(d, {"shot.usda": shot(root=settings())}),
                                      ["pattern", "list", d / "shot.usda", "--layer", d / "nope.usda"])[-1],
     INPUT, "nope.usda")
case("layer-unreadable", lambda d: (files(d, {"shot.usda": shot(), "extra.usda": GOOD_LAYER}),
                                    (d / "extra.usda").chmod(0), render_argv(d) + ["--layer", d / "extra.usda"])[-1],
     INPUT, "extra.usda", unprivileged=True)


def with_header(text: str, meta: str) -> str:
    return text.replace('    upAxis = "Y"\n', f'    upAxis = "Y"\n    {meta}\n', 1)


for name, meta, more, where in [
    ("sublayer-missing", "subLayers = [@./base.usda@]", {}, "base.usda"),
    ("sublayer-garbage", "subLayers = [@./base.usda@]", {"base.usda": b"\x00garbage\xff"}, "base.usda"),
    ("sublayer-text", "subLayers = [@./base.usda@]", {"base.usda": "not usd\n"}, "base.usda"),
    ("sublayer-self-cycle", "subLayers = [@./shot.usda@]", {}, "shot.usda"),
    ("sublayer-two-cycle", "subLayers = [@./base.usda@]",
     {"base.usda": '#usda 1.0\n(\n    subLayers = [@./shot.usda@]\n)\n'}, "shot.usda"),
    ("sublayer-missing-nested", "subLayers = [@./base.usda@]",
     {"base.usda": '#usda 1.0\n(\n    subLayers = [@./deeper.usda@]\n)\n'}, "deeper.usda"),
    ("sublayer-directory", "subLayers = [@./base@]", {"base/x.usda": GOOD_LAYER}, "base"),
]:
    stage_case(name, with_header(shot(), meta), INPUT, where, more=more)
    if name in ("sublayer-missing", "sublayer-self-cycle"):
        stage_case(name + "-inspect", with_header(shot(), meta), INPUT, where, command="inspect", more=more)
        stage_case(name + "-list", with_header(shot(), meta), INPUT, where, command="list", more=more)

ASSET = '#usda 1.0\n(\n    defaultPrim = "Asset"\n)\ndef Xform "Asset"\n{\n    def Cube "Body" {}\n}\n'
for name, arc, more, where in [
    ("reference-missing", "references = @./asset.usda@", {}, "asset.usda"),
    ("reference-garbage", "references = @./asset.usda@", {"asset.usda": b"\x00\x00garbage"}, "asset.usda"),
    ("reference-missing-prim", "references = @./asset.usda@</Nope>", {"asset.usda": ASSET}, "/Nope"),
    ("reference-no-default-prim", "references = @./asset.usda@", {"asset.usda": ASSET.replace(
        '(\n    defaultPrim = "Asset"\n)\n', "")}, "asset.usda"),
    ("reference-self-cycle", "references = </World/Thing>", {}, "/World/Thing"),
    ("payload-missing", "payload = @./asset.usda@", {}, "asset.usda"),
    ("payload-garbage", "payload = @./asset.usda@", {"asset.usda": "garbage\n"}, "asset.usda"),
    ("internal-reference-missing", "references = </World/Nothing>", {}, "/World/Nothing"),
    ("inherits-cycle", "inherits = </World/Thing>", {}, "/World/Thing"),
]:
    thing = f'    def Xform "Thing" (\n        {arc}\n    )\n    {{\n    }}\n'
    stage_case(name, shot(geometry=block("Cube", "Ground", GROUND, {}) + thing), INPUT, where, more=more)
stage_case("reference-missing-inspect", shot(geometry='    def Xform "Thing" (\n        references = @./a.usda@\n'
                                                      '    )\n    {\n    }\n'), INPUT, "a.usda", command="inspect")

# --- the camera -----------------------------------------------------------------------------------

for name, override, names in [
    ("focal-zero", {"focal": "float focalLength = 0"}, ("/World/Camera", "focalLength")),
    ("focal-negative", {"focal": "float focalLength = -35"}, ("/World/Camera", "focalLength", "-35")),
    ("focal-nan", {"focal": "float focalLength = nan"}, ("/World/Camera", "focalLength")),
    ("focal-inf", {"focal": "float focalLength = inf"}, ("/World/Camera", "focalLength")),
    ("focal-string", {"focal": 'string focalLength = "35mm"'}, ("/World/Camera.focalLength", "float", "string")),
    ("focal-double", {"focal": "double focalLength = 35"}, ("/World/Camera.focalLength", "double")),
    ("focal-array", {"focal": "float[] focalLength = [35]"}, ("/World/Camera.focalLength",)),
    ("focal-negative-float32", {"focal": "float focalLength = -0.3"}, ("/World/Camera.focalLength", "-0.3)")),
    ("haperture-zero", {"hap": "float horizontalAperture = 0"}, ("/World/Camera", "horizontalAperture")),
    ("vaperture-negative", {"vap": "float verticalAperture = -24"}, ("/World/Camera", "verticalAperture")),
    ("vaperture-nan", {"vap": "float verticalAperture = nan"}, ("/World/Camera", "verticalAperture")),
    ("haperture-int", {"hap": "int horizontalAperture = 36"}, ("/World/Camera.horizontalAperture", "int")),
    ("offset-nan", {"offset": "float horizontalApertureOffset = nan"}, ("/World/Camera.horizontalApertureOffset",)),
    ("offset-string", {"offset": 'string verticalApertureOffset = "up"'}, ("/World/Camera.verticalApertureOffset",)),
    ("clip-inverted", {"clip": "float2 clippingRange = (100, 0.1)"}, ("/World/Camera.clippingRange",)),
    ("clip-zero-near", {"clip": "float2 clippingRange = (0, 100)"}, ("/World/Camera.clippingRange",)),
    ("clip-nan", {"clip": "float2 clippingRange = (nan, 100)"}, ("/World/Camera.clippingRange",)),
    ("clip-float3", {"clip": "float3 clippingRange = (0.1, 100, 1)"}, ("/World/Camera.clippingRange", "float3")),
    ("clip-string", {"clip": 'string clippingRange = "near"'}, ("/World/Camera.clippingRange",)),
    ("projection-token", {"projection": 'token projection = "fisheye"'}, ("/World/Camera.projection", "fisheye")),
    ("projection-string", {"projection": 'string projection = "perspective"'}, ("/World/Camera.projection",)),
    ("translate-nan", {"translate": "double3 xformOp:translate = (nan, 1.5, 6)"},
     ("/World/Camera.xformOp:translate",)),
    ("translate-inf", {"translate": "double3 xformOp:translate = (0, inf, 6)"}, ("/World/Camera.xformOp:translate",)),
    ("translate-string", {"translate": 'string xformOp:translate = "here"'}, ("/World/Camera.xformOp:translate",)),
    ("translate-float", {"translate": "double xformOp:translate = 3"}, ("/World/Camera.xformOp:translate",)),
    ("xform-order-missing-op", {"order": 'uniform token[] xformOpOrder = ["xformOp:rotateXYZ"]'},
     ("/World/Camera.xformOpOrder", "xformOp:rotateXYZ")),
    ("xform-order-not-an-op", {"order": 'uniform token[] xformOpOrder = ["translate"]'},
     ("/World/Camera.xformOpOrder", "translate")),
    ("xform-order-unknown-op", {"order": 'uniform token[] xformOpOrder = ["xformOp:twist"]',
                                "twist": "double xformOp:twist = 3"}, ("/World/Camera.xformOpOrder", "xformOp:twist")),
    ("xform-matrix-nan", {"translate": "matrix4d xformOp:transform = ( (1, 0, 0, 0), (0, 1, 0, 0), (0, 0, 1, 0), "
                                       "(nan, 0, 0, 1) )",
                          "order": 'uniform token[] xformOpOrder = ["xformOp:transform"]'},
     ("/World/Camera.xformOp:transform",)),
    ("xform-matrix-float", {"translate": "float xformOp:transform = 1",
                            "order": 'uniform token[] xformOpOrder = ["xformOp:transform"]'},
     ("/World/Camera.xformOp:transform", "matrix4d")),
    ("scale-zero", {"scale": "float3 xformOp:scale = (0, 0, 0)",
                    "order": 'uniform token[] xformOpOrder = ["xformOp:translate", "xformOp:scale"]'},
     ("/World/Camera", "singular")),
    ("rotate-nan", {"rotate": "float xformOp:rotateY = nan",
                    "order": 'uniform token[] xformOpOrder = ["xformOp:translate", "xformOp:rotateY"]'},
     ("/World/Camera.xformOp:rotateY",)),
    ("orient-string", {"orient": 'string xformOp:orient = "north"',
                       "order": 'uniform token[] xformOpOrder = ["xformOp:orient"]'}, ("/World/Camera.xformOp:orient",)),
]:
    stage_case(f"camera-{name}", shot(cameras=camera(**override)), SCENE, *names)
stage_case("camera-none", shot(cameras=""), SCENE, "shot.usda", "no camera")
stage_case("camera-two", shot(cameras=camera() + block("Camera", "Witness", CAMERA, {})), SCENE,
           "/World/Camera", "/World/Witness")
stage_case("camera-focal-string-inspect", shot(cameras=camera(focal='string focalLength = "35mm"')), SCENE,
           "/World/Camera.focalLength", command="inspect")
for name, path, names in [("missing", "/World/Nope", ("/World/Nope",)), ("xform", "/World", ("/World", "Camera")),
                          ("cube", "/World/Ground", ("/World/Ground",)), ("relative", "World/Camera", ("World/Camera",)),
                          ("property", "/World/Camera.focalLength", ("/World/Camera.focalLength",)),
                          ("empty", "", ("--camera",)), ("junk", "/World/<bad>", ("/World/<bad>",))]:
    stage_case(f"camera-option-{name}", shot(), SCENE, *names, extra=("--camera", path))
stage_case("camera-parent-nan", shot(cameras='    def Xform "Rig"\n    {\n        double3 xformOp:translate = (nan, 0, 0)\n'
                                             '        uniform token[] xformOpOrder = ["xformOp:translate"]\n'
                                             + camera().replace("    ", "        ") + "    }\n"),
           SCENE, "/World/Rig.xformOp:translate")
stage_case("conform-policy-unknown", shot(root='def RenderSettings "Settings"\n{\n'
                                               '    uniform token aspectRatioConformPolicy = "squash"\n}\n',
                                          header=with_header(HEADER, 'renderSettingsPrimPath = "/Settings"')),
           SCENE, "aspectRatioConformPolicy", "squash")

# --- lights ---------------------------------------------------------------------------------------

for name, override, names in [
    ("intensity-string", {"intensity": 'string inputs:intensity = "bright"'}, ("/World/Lamp.inputs:intensity", "string")),
    ("intensity-negative", {"intensity": "float inputs:intensity = -0.3"}, ("/World/Lamp.inputs:intensity", "-0.3)")),
    ("intensity-nan", {"intensity": "float inputs:intensity = nan"}, ("/World/Lamp.inputs:intensity",)),
    ("intensity-inf", {"intensity": "float inputs:intensity = inf"}, ("/World/Lamp.inputs:intensity",)),
    ("intensity-neg-inf", {"intensity": "float inputs:intensity = -inf"}, ("/World/Lamp.inputs:intensity",)),
    ("intensity-double", {"intensity": "double inputs:intensity = 300"}, ("/World/Lamp.inputs:intensity", "double")),
    ("intensity-int", {"intensity": "int inputs:intensity = 300"}, ("/World/Lamp.inputs:intensity", "int")),
    ("intensity-array", {"intensity": "float[] inputs:intensity = [300]"}, ("/World/Lamp.inputs:intensity",)),
    ("intensity-token", {"intensity": 'token inputs:intensity = "high"'}, ("/World/Lamp.inputs:intensity",)),
    ("exposure-string", {"exposure": 'string inputs:exposure = "+2"'}, ("/World/Lamp.inputs:exposure",)),
    ("exposure-nan", {"exposure": "float inputs:exposure = nan"}, ("/World/Lamp.inputs:exposure",)),
    ("exposure-huge", {"exposure": "float inputs:exposure = 1e6"}, ("/World/Lamp.inputs:exposure",)),
    ("exposure-bool", {"exposure": "bool inputs:exposure = 1"}, ("/World/Lamp.inputs:exposure",)),
    ("color-array", {"color": "color3f[] inputs:color = [(1, 1, 1)]"}, ("/World/Lamp.inputs:color", "color3f[]")),
    ("color-string", {"color": 'string inputs:color = "white"'}, ("/World/Lamp.inputs:color",)),
    ("color-scalar", {"color": "float inputs:color = 1"}, ("/World/Lamp.inputs:color",)),
    ("color-double3", {"color": "color3d inputs:color = (1, 1, 1)"}, ("/World/Lamp.inputs:color",)),
    ("color-float4", {"color": "color4f inputs:color = (1, 1, 1, 1)"}, ("/World/Lamp.inputs:color",)),
    ("color-negative", {"color": "color3f inputs:color = (1, -0.3, 1)"}, ("/World/Lamp.inputs:color", "-0.3,")),
    ("color-nan", {"color": "color3f inputs:color = (1, nan, 1)"}, ("/World/Lamp.inputs:color",)),
    ("temperature-negative", {"enable": "bool inputs:enableColorTemperature = 1",
                              "kelvin": "float inputs:colorTemperature = -100"}, ("/World/Lamp.inputs:colorTemperature",)),
    ("temperature-string", {"enable": "bool inputs:enableColorTemperature = 1",
                            "kelvin": 'string inputs:colorTemperature = "warm"'}, ("/World/Lamp.inputs:colorTemperature",)),
    ("temperature-enable-string", {"enable": 'string inputs:enableColorTemperature = "yes"'},
     ("/World/Lamp.inputs:enableColorTemperature",)),
    ("normalize-string", {"normalize": 'string inputs:normalize = "yes"'}, ("/World/Lamp.inputs:normalize",)),
    ("normalize-float", {"normalize": "float inputs:normalize = 1"}, ("/World/Lamp.inputs:normalize",)),
    ("radius-negative", {"radius": "float inputs:radius = -1"}, ("/World/Lamp.inputs:radius",)),
    ("radius-nan", {"radius": "float inputs:radius = nan"}, ("/World/Lamp.inputs:radius",)),
    ("radius-string", {"radius": 'string inputs:radius = "small"'}, ("/World/Lamp.inputs:radius",)),
    ("radius-double", {"radius": "double inputs:radius = 0.05"}, ("/World/Lamp.inputs:radius",)),
    ("translate-nan", {"translate": "double3 xformOp:translate = (0, nan, 0)"}, ("/World/Lamp.xformOp:translate",)),
    ("translate-string", {"translate": 'string xformOp:translate = "up"'}, ("/World/Lamp.xformOp:translate",)),
    ("translate-overflow-float32", {"translate": "double3 xformOp:translate = (0, 1e300, 0)"}, ("/World/Lamp", "32-bit")),
    ("xform-order-missing-op", {"order": 'uniform token[] xformOpOrder = ["xformOp:translate", "xformOp:scale"]'},
     ("/World/Lamp.xformOpOrder", "xformOp:scale")),
    ("xform-order-string", {"order": 'uniform string xformOpOrder = "xformOp:translate"'}, ("/World/Lamp.xformOpOrder",)),
    ("scale-zero", {"scale": "float3 xformOp:scale = (0, 0, 0)",
                    "order": 'uniform token[] xformOpOrder = ["xformOp:translate", "xformOp:scale"]'},
     ("/World/Lamp", "singular")),
    ("shaping-angle-nan", {"cone": "float inputs:shaping:cone:angle = nan"}, ("/World/Lamp.inputs:shaping:cone:angle",)),
    ("shaping-angle-string", {"cone": 'string inputs:shaping:cone:angle = "wide"'},
     ("/World/Lamp.inputs:shaping:cone:angle",)),
    ("shaping-tint-string", {"tint": 'string inputs:shaping:focusTint = "red"'}, ("/World/Lamp.inputs:shaping:focusTint",)),
    ("shaping-focus-nan", {"focus": "float inputs:shaping:focus = nan"}, ("/World/Lamp.inputs:shaping:focus",)),
    ("visibility-token", {"visibility": 'token visibility = "hidden"'}, ("/World/Lamp.visibility", "hidden")),
]:
    api = '"ShapingAPI"' if name.startswith("shaping") else ""
    stage_case(f"light-{name}", shot(lights=block("SphereLight", "Lamp", LAMP, override, api)), SCENE, *names)
for name, override, names in [
    ("angle-nan", {"angle": "float inputs:angle = nan"}, ("/World/Sun.inputs:angle",)),
    ("angle-string", {"angle": 'string inputs:angle = "narrow"'}, ("/World/Sun.inputs:angle",)),
    ("rotate-nan", {"rotate": "float3 xformOp:rotateXYZ = (nan, 0, 0)"}, ("/World/Sun.xformOp:rotateXYZ",)),
    ("rotate-double", {"rotate": "double xformOp:rotateXYZ = 3"}, ("/World/Sun.xformOp:rotateXYZ",)),
    ("intensity-negative", {"intensity": "float inputs:intensity = -2"}, ("/World/Sun.inputs:intensity",)),
]:
    stage_case(f"distant-{name}", shot(lights=block("DistantLight", "Sun", SUN, override)), SCENE, *names)
stage_case("light-intensity-nan-at-time", shot(lights=lamp(
    intensity="float inputs:intensity.timeSamples = { 0: nan, 1: 4 }")), SCENE, "/World/Lamp.inputs:intensity",
    extra=("--time", "0"))
stage_case("light-unknown-type-name", shot(lights=lamp(radius="flaot inputs:radius = 0.05")), SCENE,
           "/World/Lamp.inputs:radius", "flaot")
stage_case("light-emission-beyond-float32-render", shot(lights=lamp(intensity="float inputs:intensity = 3e38",
                                                                  exposure="float inputs:exposure = 60")),
           RENDER, "non-finite")
stage_case("light-none", shot(lights=""), SCENE, "shot.usda", "no supported light")
stage_case("light-only-textured-dome", shot(lights=TEXTURED_DOME), SCENE, "shot.usda", "no supported light")
stage_case("light-intensity-string-inspect", shot(lights=lamp(intensity='string inputs:intensity = "x"')), SCENE,
           "/World/Lamp.inputs:intensity", command="inspect-json")
stage_case("light-intensity-string-fit", shot(lights=lamp(intensity='string inputs:intensity = "x"'), root=settings()),
           SCENE, "/World/Lamp.inputs:intensity", command="fit", more={"target.png": lambda p: image(p, "good")})
stage_case("light-intensity-string-in-layer", shot(), SCENE, "/World/Lamp.inputs:intensity", "string", "extra.usda",
           extra=("--layer", lambda d: d / "extra.usda"),
           more={"extra.usda": '#usda 1.0\nover "World"\n{\n    over "Lamp"\n    {\n'
                               '        string inputs:intensity = "x"\n    }\n}\n'})

# --- geometry -------------------------------------------------------------------------------------

for name, override, names in [
    ("indices-out-of-range", {"indices": "int[] faceVertexIndices = [0, 1, 2, 7]"}, ("/World/Quad.faceVertexIndices", "7")),
    ("indices-negative", {"indices": "int[] faceVertexIndices = [0, -1, 2, 3]"}, ("/World/Quad.faceVertexIndices",)),
    ("indices-float", {"indices": "float[] faceVertexIndices = [0, 1, 2, 3]"}, ("/World/Quad.faceVertexIndices", "float[]")),
    ("counts-sum", {"counts": "int[] faceVertexCounts = [5]"}, ("/World/Quad.faceVertexCounts",)),
    ("counts-negative", {"counts": "int[] faceVertexCounts = [6, -2]"}, ("/World/Quad.faceVertexCounts", "negative")),
    ("counts-string", {"counts": 'string faceVertexCounts = "4"'}, ("/World/Quad.faceVertexCounts",)),
    ("holes-out-of-range", {"holes": "int[] holeIndices = [3]"}, ("/World/Quad.holeIndices", "3")),
    ("holes-negative", {"holes": "int[] holeIndices = [-1]"}, ("/World/Quad.holeIndices",)),
    ("holes-float", {"holes": "float[] holeIndices = [0]"}, ("/World/Quad.holeIndices",)),
    ("points-string", {"points": 'string points = "many"'}, ("/World/Quad.points", "string")),
    ("points-nan", {"points": "point3f[] points = [(-1, 0, -1), (1, nan, -1), (1, 0, 1), (-1, 0, 1)]"},
     ("/World/Quad.points", "element 1")),
    ("points-inf", {"points": "point3f[] points = [(-1, 0, -1), (1, 0, -1), (1, 0, inf), (-1, 0, 1)]"},
     ("/World/Quad.points",)),
    ("points-float2", {"points": "float2[] points = [(-1, 0), (1, 0), (1, 1), (-1, 1)]"}, ("/World/Quad.points",)),
    ("points-single", {"points": "point3f points = (1, 2, 3)"}, ("/World/Quad.points",)),
    ("points-double", {"points": "point3d[] points = [(-1, 0, -1), (1, 0, -1), (1, 0, 1), (-1, 0, 1)]"},
     ("/World/Quad.points",)),
    ("normals-count", {"normals": "normal3f[] normals = [(0, 1, 0), (0, 1, 0)]"}, ("/World/Quad.normals", "2")),
    ("normals-string", {"normals": 'string normals = "up"'}, ("/World/Quad.normals",)),
    ("normals-nan", {"normals": "normal3f[] normals = [(0, 1, 0), (0, nan, 0), (0, 1, 0), (0, 1, 0)]"},
     ("/World/Quad.normals",)),
    ("primvar-normals-indices", {"normals": "normal3f[] primvars:normals = [(0, 1, 0)] (interpolation = \"vertex\")",
                                 "nidx": "int[] primvars:normals:indices = [0, 0, 5, 0]"},
     ("/World/Quad.primvars:normals:indices", "5")),
    ("primvar-normals-negative-index", {"normals": "normal3f[] primvars:normals = [(0, 1, 0)] (interpolation = \"vertex\")",
                                        "nidx": "int[] primvars:normals:indices = [0, -1, 0, 0]"},
     ("/World/Quad.primvars:normals:indices",)),
    ("primvar-normals-count", {"normals": "normal3f[] primvars:normals = [(0, 1, 0), (0, 1, 0)] "
                                          "(interpolation = \"faceVarying\")"}, ("/World/Quad.primvars:normals",)),
    ("primvar-normals-uniform-count", {"normals": "normal3f[] primvars:normals = [(0, 1, 0), (0, 1, 0)] "
                                                  "(interpolation = \"uniform\")"}, ("/World/Quad.primvars:normals",)),
    ("primvar-normals-indices-float", {"normals": "normal3f[] primvars:normals = [(0, 1, 0)] (interpolation = \"vertex\")",
                                       "nidx": "float[] primvars:normals:indices = [0, 0, 0, 0]"},
     ("/World/Quad.primvars:normals:indices",)),
    ("primvar-normals-float", {"normals": "float[] primvars:normals = [0, 1, 0] (interpolation = \"constant\")"},
     ("/World/Quad.primvars:normals",)),
    ("display-color-indices", {"color": "color3f[] primvars:displayColor = [(1, 0, 0)]",
                               "cidx": "int[] primvars:displayColor:indices = [2]"},
     ("/World/Quad.primvars:displayColor:indices",)),
    ("display-color-string", {"color": 'string primvars:displayColor = "red"'}, ("/World/Quad.primvars:displayColor",)),
    ("display-color-negative", {"color": "color3f[] primvars:displayColor = [(1, -0.3, 0)]"},
     ("/World/Quad.primvars:displayColor", "-0.3,")),
    ("display-color-nan", {"color": "color3f[] primvars:displayColor = [(1, nan, 0)]"},
     ("/World/Quad.primvars:displayColor",)),
    ("orientation-token", {"orientation": 'uniform token orientation = "clockwise"'}, ("/World/Quad.orientation",)),
    ("translate-nan", {"translate": "double3 xformOp:translate = (0, 0, nan)",
                       "order": 'uniform token[] xformOpOrder = ["xformOp:translate"]'},
     ("/World/Quad.xformOp:translate",)),
    ("purpose-token", {"purpose": 'uniform token purpose = "hero"'}, ("/World/Quad.purpose", "hero")),
    ("points-overflow-float32", {"points": "point3f[] points = [(-1, 0, -1), (1, 0, -1), (1, 0, 3e38), (-1, 0, 1)]",
                                 "scale": "float3 xformOp:scale = (10, 10, 10)",
                                 "order": 'uniform token[] xformOpOrder = ["xformOp:scale"]'}, ("/World/Quad", "32-bit")),
]:
    stage_case(f"mesh-{name}", shot(geometry=block("Mesh", "Quad", QUAD, override)), SCENE, *names)
for name, kind, override, names in [
    ("cube-size-string", "Cube", {"size": 'string size = "big"'}, ("/World/Ground.size",)),
    ("cube-size-nan", "Cube", {"size": "double size = nan"}, ("/World/Ground.size",)),
    ("cube-size-negative", "Cube", {"size": "double size = -1"}, ("/World/Ground.size",)),
    ("cube-size-float", "Cube", {"size": "float size = 1"}, ("/World/Ground.size", "float")),
    ("cube-scale-string", "Cube", {"scale": 'string xformOp:scale = "wide"'}, ("/World/Ground.xformOp:scale",)),
    ("cube-scale-nan", "Cube", {"scale": "float3 xformOp:scale = (10, nan, 10)"}, ("/World/Ground.xformOp:scale",)),
    ("sphere-radius-string", "Sphere", {"size": 'string radius = "big"'}, ("/World/Ground.radius",)),
    ("sphere-radius-negative", "Sphere", {"size": "double radius = -2"}, ("/World/Ground.radius",)),
    ("cylinder-axis", "Cylinder", {"size": 'uniform token axis = "W"'}, ("/World/Ground.axis", "W")),
    ("cylinder-height-nan", "Cylinder", {"size": "double height = nan"}, ("/World/Ground.height",)),
    ("cylinder-radius-string", "Cylinder", {"size": 'string radius = "r"'}, ("/World/Ground.radius",)),
]:
    stage_case(f"gprim-{name}", shot(geometry=block(kind, "Ground", GROUND, override)), SCENE, *names)

for name, override, names in [
    ("diffuse-string", {"diffuse": 'string inputs:diffuseColor = "red"'}, ("/World/Paint/S.inputs:diffuseColor",)),
    ("diffuse-nan", {"diffuse": "color3f inputs:diffuseColor = (nan, 0, 0)"}, ("/World/Paint/S.inputs:diffuseColor",)),
    ("diffuse-negative", {"diffuse": "color3f inputs:diffuseColor = (0.5, -0.3, 0)"},
     ("/World/Paint/S.inputs:diffuseColor", "-0.3,")),
    ("diffuse-array", {"diffuse": "color3f[] inputs:diffuseColor = [(1, 0, 0)]"}, ("/World/Paint/S.inputs:diffuseColor",)),
    ("roughness-string", {"roughness": 'string inputs:roughness = "smooth"'}, ("/World/Paint/S.inputs:roughness",)),
    ("roughness-nan", {"roughness": "float inputs:roughness = nan"}, ("/World/Paint/S.inputs:roughness",)),
    ("metallic-inf", {"metallic": "float inputs:metallic = inf"}, ("/World/Paint/S.inputs:metallic",)),
    ("metallic-double", {"metallic": "double inputs:metallic = 1"}, ("/World/Paint/S.inputs:metallic",)),
    ("workflow-float", {"workflow": "float inputs:useSpecularWorkflow = 1"},
     ("/World/Paint/S.inputs:useSpecularWorkflow",)),
    ("specular-negative", {"workflow": "int inputs:useSpecularWorkflow = 1",
                           "specular": "color3f inputs:specularColor = (-1, 0, 0)"},
     ("/World/Paint/S.inputs:specularColor",)),
    ("specular-string", {"workflow": "int inputs:useSpecularWorkflow = 1",
                         "specular": 'string inputs:specularColor = "white"'}, ("/World/Paint/S.inputs:specularColor",)),
    ("id-string", {"id": 'uniform string info:id = "UsdPreviewSurface"'}, ("/World/Paint/S.info:id",)),
]:
    stage_case(f"material-{name}", shot(geometry=block("Cube", "Ground", GROUND, {}) + material(**override)), SCENE, *names)

# --- the fog medium -------------------------------------------------------------------------------

for name, override, names in [
    ("extinction-negative", {"extinction": "float usdfog:extinction = -0.2"}, ("usdfog:extinction", "-0.2 ")),
    ("albedo-above-one", {"albedo": "float usdfog:albedo = 1.5"}, ("usdfog:albedo", "1.5")),
    ("albedo-negative", {"albedo": "float usdfog:albedo = -0.1"}, ("usdfog:albedo", "-0.1 ")),
    ("ambient-negative", {"ambient": "float usdfog:ambient = -1"}, ("usdfog:ambient",)),
    ("ambient-inf", {"ambient": "float usdfog:ambient = inf"}, ("usdfog:ambient",)),
    ("extinction-nan", {"extinction": "float usdfog:extinction = nan"}, ("usdfog:extinction",)),
    ("extinction-inf", {"extinction": "float usdfog:extinction = inf"}, ("usdfog:extinction",)),
    ("extinction-double", {"extinction": "double usdfog:extinction = 0.5"}, ("usdfog:extinction", "double")),
    ("extinction-string", {"extinction": 'string usdfog:extinction = "thick"'}, ("usdfog:extinction", "string")),
    ("extinction-array", {"extinction": "float[] usdfog:extinction = [0.5]"}, ("usdfog:extinction",)),
    ("extinction-relationship", {"extinction": "rel usdfog:extinction = </World/Lamp>"}, ("usdfog:extinction",)),
    ("albedo-string", {"albedo": 'string usdfog:albedo = "high"'}, ("usdfog:albedo",)),
    ("misspelt-extinction", {"extinction": "float usdfog:extintion = 0.5"}, ("usdfog:extintion",)),
    ("misspelt-relationship", {"rel": "rel usdfog:lights = </World/Lamp>"}, ("usdfog:lights",)),
    ("no-extent", {"extent": None}, ("/World/Fog", "extent")),
    ("extent-inverted", {"extent": "float3[] extent = [(5, 0, -5), (-5, 4, 5)]"}, ("/World/Fog.extent",)),
    ("extent-flat", {"extent": "float3[] extent = [(-5, 0, -5), (5, 0, 5)]"}, ("/World/Fog.extent",)),
    ("extent-three-points", {"extent": "float3[] extent = [(-5, 0, -5), (5, 4, 5), (6, 6, 6)]"}, ("/World/Fog.extent",)),
    ("extent-nan", {"extent": "float3[] extent = [(-5, nan, -5), (5, 4, 5)]"}, ("/World/Fog.extent",)),
    ("extent-string", {"extent": 'string extent = "big"'}, ("/World/Fog.extent",)),
    ("extent-double", {"extent": "double3[] extent = [(-5, 0, -5), (5, 4, 5)]"}, ("/World/Fog.extent",)),
    ("scale-zero", {"scale": "float3 xformOp:scale = (1, 0, 1)", "order": 'uniform token[] xformOpOrder = ["xformOp:scale"]'},
     ("/World/Fog", "singular")),
    ("scale-overflow-float32", {"scale": "double3 xformOp:scale = (1e200, 1, 1)",
                                "order": 'uniform token[] xformOpOrder = ["xformOp:scale"]'}, ("32-bit",)),
    ("translate-nan", {"t": "double3 xformOp:translate = (nan, 0, 0)",
                       "order": 'uniform token[] xformOpOrder = ["xformOp:translate"]'}, ("/World/Fog.xformOp:translate",)),
]:
    stage_case(f"fog-{name}", shot(medium=fog(**override)), SCENE, "/World/Fog", *names)
stage_case("fog-albedo-inspect", shot(medium=fog(albedo="float usdfog:albedo = 1.5")), SCENE, "/World/Fog.usdfog:albedo",
           command="inspect")
stage_case("fog-two-volumes", shot(medium=fog() + block("Volume", "Fog2", FOG, {}, FOG_API)), SCENE,
           "/World/Fog, /World/Fog2: several fog Volumes")
stage_case("fog-without-api", shot(medium=block("Volume", "Fog", FOG, {})), SCENE, "/World/Fog.usdfog:", FOG_API.strip('"'))
stage_case("fog-api-on-cube", shot(medium=block("Cube", "Fog", {"size": "double size = 1"}, {}, FOG_API)), SCENE,
           "/World/Fog", "Volume")
stage_case("fog-misspelt-in-layer", shot(), SCENE, "/World/Fog.usdfog:albedoo", extra=("--layer", lambda d: d / "look.usda"),
           more={"look.usda": '#usda 1.0\nover "World"\n{\n    over "Fog"\n    {\n        float usdfog:albedoo = 0.5\n'
                              '    }\n}\n'})
stage_case("fog-double-in-layer", shot(), SCENE, "/World/Fog.usdfog:extinction", "look.usda",
           extra=("--layer", lambda d: d / "look.usda"),
           more={"look.usda": '#usda 1.0\nover "World"\n{\n    over "Fog"\n    {\n'
                              '        double usdfog:extinction = 0.5\n    }\n}\n'})

# --- fit settings and patterns (pattern list reads them strictly; so does fit) --------------------

for name, override, names in [
    ("misspelt-alpha", {"alpah": "uniform float usdfog:fit:alpah = 1"}, ("/UsdFogFit.usdfog:fit:alpah",)),
    ("misspelt-namespace", {"x": "uniform float usdfog:fitalpha = 1"}, ("/UsdFogFit.usdfog:fitalpha",)),
    ("alpha-negative", {"alpha": "uniform float usdfog:fit:alpha = -0.3"}, ("/UsdFogFit.usdfog:fit:alpha", "-0.3)")),
    ("alpha-nan", {"alpha": "uniform float usdfog:fit:alpha = nan"}, ("/UsdFogFit.usdfog:fit:alpha",)),
    ("alpha-string", {"alpha": 'uniform string usdfog:fit:alpha = "1"'}, ("/UsdFogFit.usdfog:fit:alpha", "string")),
    ("beta-inf", {"beta": "uniform float usdfog:fit:beta = inf"}, ("/UsdFogFit.usdfog:fit:beta",)),
    ("alpha-beta-zero", {"alpha": "uniform float usdfog:fit:alpha = 0", "beta": "uniform float usdfog:fit:beta = 0"},
     ("/UsdFogFit", "alpha", "beta")),
    ("resolution-string", {"resolution": 'uniform string usdfog:fit:sceneResolution = "16x12"'},
     ("/UsdFogFit.usdfog:fit:sceneResolution", "string")),
    ("resolution-negative", {"resolution": "uniform int2 usdfog:fit:sceneResolution = (-16, 12)"},
     ("/UsdFogFit.usdfog:fit:sceneResolution",)),
    ("resolution-zero-width", {"resolution": "uniform int2 usdfog:fit:sceneResolution = (0, 12)"},
     ("/UsdFogFit.usdfog:fit:sceneResolution",)),
    ("resolution-float2", {"resolution": "uniform float2 usdfog:fit:sceneResolution = (16, 12)"},
     ("/UsdFogFit.usdfog:fit:sceneResolution", "float2")),
    ("resolution-int3", {"resolution": "uniform int3 usdfog:fit:sceneResolution = (16, 12, 1)"},
     ("/UsdFogFit.usdfog:fit:sceneResolution",)),
    ("target-string", {"target": 'string usdfog:fit:target = "./target.png"'}, ("/UsdFogFit.usdfog:fit:target", "string")),
    ("colorspace-float", {"cs": "uniform float usdfog:fit:targetColorSpace = 1"},
     ("/UsdFogFit.usdfog:fit:targetColorSpace",)),
    ("camera-missing-prim", {"camera": "rel usdfog:fit:camera = </World/Nope>"}, ("/UsdFogFit.usdfog:fit:camera", "/World/Nope")),
    ("camera-not-camera", {"camera": "rel usdfog:fit:camera = </World/Ground>"}, ("/UsdFogFit.usdfog:fit:camera", "/World/Ground")),
    ("camera-two", {"camera": "rel usdfog:fit:camera = [</World/Camera>, </World/Camera2>]"},
     ("/UsdFogFit.usdfog:fit:camera",)),
    ("camera-attribute", {"camera": 'uniform string usdfog:fit:camera = "/World/Camera"'},
     ("/UsdFogFit.usdfog:fit:camera", "relationship")),
    ("lights-missing-prim", {"lights": "rel usdfog:fit:lights = </World/Nope>"}, ("/UsdFogFit.usdfog:fit:lights", "/World/Nope")),
    ("lights-attribute", {"lights": 'string usdfog:fit:lights = "/World/Lamp"'}, ("/UsdFogFit.usdfog:fit:lights",)),
    ("alpha-relationship", {"alpha": "rel usdfog:fit:alpha = </World/Lamp>"}, ("/UsdFogFit.usdfog:fit:alpha",)),
]:
    cameras = camera() + block("Camera", "Camera2", CAMERA, {}) if name == "camera-two" else None
    stage_case(f"settings-{name}", shot(cameras=cameras, root=settings(**override)), SCENE, *names, command="list")
stage_case("settings-wrong-type", shot(root='def Xform "UsdFogFit"\n{\n}\n'), SCENE, "/UsdFogFit", "FogFitSettings",
           command="list")
stage_case("settings-child-not-a-pattern", shot(root=settings(patterns=pattern() + '    def Xform "glow9"\n    {\n    }\n')),
           SCENE, "/UsdFogFit/glow9", "FogControlPattern", command="list")
stage_case("settings-child-misspelt-type", shot(root=settings(patterns=pattern().replace("FogControlPattern",
                                                                                        "FogControlPatern"))),
           SCENE, "/UsdFogFit/fog1", command="list")
stage_case("settings-misspelt-fit", shot(root=settings(alpah="uniform float usdfog:fit:alpah = 1")), SCENE,
           "/UsdFogFit.usdfog:fit:alpah", command="fit", more={"target.png": lambda p: image(p, "good")})

for name, override, names in [
    ("kind-token", {"kind": 'uniform token usdfog:pattern:kind = "haze"'}, ("usdfog:pattern:kind", "haze")),
    ("kind-string", {"kind": 'uniform string usdfog:pattern:kind = "fog"'}, ("usdfog:pattern:kind", "string")),
    ("rings-zero", {"rings": "uniform int usdfog:pattern:rings = 0"}, ("usdfog:pattern:rings",)),
    ("samples-zero", {"samples": "uniform int usdfog:pattern:samples = 0"}, ("usdfog:pattern:samples",)),
    ("samples-negative", {"samples": "uniform int usdfog:pattern:samples = -4"}, ("usdfog:pattern:samples",)),
    ("samples-string", {"samples": 'uniform string usdfog:pattern:samples = "4"'}, ("usdfog:pattern:samples", "string")),
    ("samples-float", {"samples": "uniform float usdfog:pattern:samples = 4"}, ("usdfog:pattern:samples", "float")),
    ("weight-negative", {"weight": "uniform float usdfog:pattern:weight = -0.3"}, ("usdfog:pattern:weight", "-0.3)")),
    ("weight-inf", {"weight": "uniform float usdfog:pattern:weight = inf"}, ("usdfog:pattern:weight",)),
    ("weight-nan", {"weight": "uniform float usdfog:pattern:weight = nan"}, ("usdfog:pattern:weight",)),
    ("weight-int", {"weight": "uniform int usdfog:pattern:weight = 1"}, ("usdfog:pattern:weight", "int")),
    ("start-string", {"scene:start": 'uniform string usdfog:pattern:scene:start = "2,2"'}, ("usdfog:pattern:scene:start",)),
    ("start-float3", {"scene:start": "uniform float3 usdfog:pattern:scene:start = (2, 2, 0)"},
     ("usdfog:pattern:scene:start", "float3")),
    ("end-nan", {"scene:end": "uniform float2 usdfog:pattern:scene:end = (nan, 10)"}, ("usdfog:pattern:scene:end",)),
    ("target-end-int2", {"target:end": "uniform int2 usdfog:pattern:target:end = (12, 10)"},
     ("usdfog:pattern:target:end", "int2")),
    ("target-start-inf", {"target:start": "uniform float2 usdfog:pattern:target:start = (inf, 2)"},
     ("usdfog:pattern:target:start",)),
    ("target-start-array", {"target:start": "uniform float2[] usdfog:pattern:target:start = [(2, 2)]"},
     ("usdfog:pattern:target:start",)),
    ("misspelt-samples", {"sampels": "uniform int usdfog:pattern:sampels = 4"}, ("usdfog:pattern:sampels",)),
    ("misspelt-namespace", {"x": "uniform int usdfog:patern:samples = 4"}, ("usdfog:patern:samples",)),
    ("ray-no-light", {"kind": 'uniform token usdfog:pattern:kind = "ray"'}, ("usdfog:pattern:light",)),
    ("ray-light-missing", {"kind": 'uniform token usdfog:pattern:kind = "ray"',
                           "light": "rel usdfog:pattern:light = </World/Nope>"}, ("usdfog:pattern:light", "/World/Nope")),
    ("ray-light-not-light", {"kind": 'uniform token usdfog:pattern:kind = "ray"',
                             "light": "rel usdfog:pattern:light = </World/Ground>"}, ("usdfog:pattern:light", "/World/Ground")),
    ("ray-two-lights", {"kind": 'uniform token usdfog:pattern:kind = "ray"',
                        "light": "rel usdfog:pattern:light = [</World/Lamp>, </World/Ground>]"}, ("usdfog:pattern:light",)),
    ("light-attribute", {"kind": 'uniform token usdfog:pattern:kind = "ray"',
                         "light": 'string usdfog:pattern:light = "/World/Lamp"'}, ("usdfog:pattern:light",)),
]:
    stage_case(f"pattern-{name}", shot(root=settings(patterns=pattern(**override))), SCENE, "/UsdFogFit/fog1", *names,
               command="list")
stage_case("pattern-weight-inf-fit", shot(root=settings(patterns=pattern(weight="uniform float usdfog:pattern:weight = inf"))),
           SCENE, "/UsdFogFit/fog1.usdfog:pattern:weight", command="fit", more={"target.png": lambda p: image(p, "good")})
stage_case("pattern-outside-scene-image",
           shot(root=settings(patterns=pattern(**{"scene:end": "uniform float2 usdfog:pattern:scene:end = (60, 10)"}))),
           SCENE, "/UsdFogFit/fog1", "outside", command="fit", more={"target.png": lambda p: image(p, "good")})
stage_case("pattern-outside-target-image",
           shot(root=settings(patterns=pattern(**{"target:start": "uniform float2 usdfog:pattern:target:start = (-3, 2)"}))),
           SCENE, "/UsdFogFit/fog1", "outside", command="fit", more={"target.png": lambda p: image(p, "good")})
# A pattern without a length authored in USD (a glow's centre on its edge, a fog line's two ends at one
# point) is refused by the reader as `pattern add` refuses it: one rule, patterns.coinciding.
GLOW_AT_A_POINT = pattern("glow1", kind='uniform token usdfog:pattern:kind = "glow"',
                          **{"scene:end": "uniform float2 usdfog:pattern:scene:end = (2, 2)"})
FOG_AT_A_POINT = pattern(**{"target:end": "uniform float2 usdfog:pattern:target:end = (2, 2)"})
for command in ("fit", "list"):
    stage_case(f"pattern-glow-centre-is-edge-{command}", shot(root=settings(patterns=GLOW_AT_A_POINT)), SCENE,
               "/UsdFogFit/glow1", "usdfog:pattern:scene:start", "coincide", command=command,
               more={"target.png": lambda p: image(p, "good")})
    stage_case(f"pattern-fog-points-coincide-{command}", shot(root=settings(patterns=FOG_AT_A_POINT)), SCENE,
               "/UsdFogFit/fog1", "usdfog:pattern:target:start", "coincide", command=command,
               more={"target.png": lambda p: image(p, "good")})
for kind, scene_points in [("glow", "3,3:3,3"), ("fog", "4,5:4,5")]:
    case(f"add-{kind}-no-length", lambda d, k=kind, sp=scene_points: (files(d, {"shot.usda": shot()}), [
        "pattern", "add", d / "shot.usda", k, "--scene", sp, "--target", "1,1:5,5", "--layer", d / "patterns.usda"])[-1],
         USAGE, "--scene", "coincide")

# A name that is not UTF-8 (a byte 0xff, as a Latin-1 file system gives it; Python holds it as the
# surrogate \udcff) that a layer would have to record: refused naming the file, printed escaped.
# (Rendering such a stage, and the pattern commands, work: test_a_stage_whose_name_is_not_utf8_renders.)
LATIN1 = "st\udcffage.usda"
case("fit-stage-name-not-utf8", lambda d: (files(d, {LATIN1: shot(root=settings()), "target.png": lambda p: image(p, "good")}),
                                           ["fit", d / LATIN1, *FIT_FAST])[-1], INPUT, "st\\udcffage.usda", "not UTF-8")


def latin1_image(path: Path):
    """A good target at `path`, whose name is not UTF-8 (written under another name: OpenImageIO
    cannot be handed this one)."""
    image(path.with_name("t.png"), "good")
    path.with_name("t.png").rename(path)


case("fit-target-name-not-utf8", lambda d: (files(d, {"shot.usda": shot(root=settings()), "t\udcff.png": latin1_image}),
                                            ["fit", d / "shot.usda", "--target", d / "t\udcff.png", *FIT_FAST])[-1],
     INPUT, "t\\udcff.png", "not UTF-8")
case("settings-target-name-not-utf8", lambda d: (files(d, {"shot.usda": shot(), "t\udcff.png": latin1_image}),
                                                 ["pattern", "settings", d / "shot.usda", "--target-image",
                                                  d / "t\udcff.png", "--layer", d / "fit.usda"])[-1],
     INPUT, "t\\udcff.png", "not UTF-8")

stage_case("fit-no-patterns", shot(root=settings(patterns="")), SCENE, "no control patterns", command="fit",
           more={"target.png": lambda p: image(p, "good")})
stage_case("fit-no-settings", shot(), SCENE, "no control patterns", command="fit")
stage_case("fit-no-target", shot(root=settings(target=None)), INPUT, "no target image", command="fit")
stage_case("fit-settings-target-missing", shot(root=settings()), INPUT, "target.png", command="fit")
stage_case("fit-lights-not-light", shot(root=settings(lights="rel usdfog:fit:lights = </World/Ground>")), SCENE,
           "/World/Ground", command="fit", more={"target.png": lambda p: image(p, "good")})

# --- target images, every format ------------------------------------------------------------------

FIT_STAGE = shot(root=settings(target=None))
for suffix in (".png", ".jpg", ".exr", ".tif"):
    kinds = ["missing", "empty", "garbage", "text", "truncated", "black", "directory", "fifo"]
    if suffix == ".exr":
        kinds += ["nan", "inf", "negative-inf", "z-only", "alpha-only", "uv"]
    for kind in kinds:
        def build(d, suffix=suffix, kind=kind):
            files(d, {"shot.usda": FIT_STAGE})
            if kind != "missing":
                image(d / f"target{suffix}", kind)
            return ["fit", d / "shot.usda", "--target", d / f"target{suffix}", *FIT_FAST]
        case(f"target-{suffix[1:]}-{kind}", build, INPUT, f"target{suffix}")
case("fit-colorspace-unknown", lambda d: (files(d, {"shot.usda": FIT_STAGE}), image(d / "good.png", "good"),
                                           ["fit", d / "shot.usda", "--target", d / "good.png", *FIT_FAST,
                                            "--target-colorspace", "Not A Space"])[-1],
     USAGE, "--target-colorspace")
for name, target, extra in [
    ("png-named-exr", "png.exr", []),
]:
    def build(d, target=target, extra=extra):
        files(d, {"shot.usda": FIT_STAGE})
        if target == "png.exr":
            image(d / "x.png", "good")
            (d / "x.png").rename(d / target)
        else:
            image(d / target, "good")
        return ["fit", d / "shot.usda", "--target", d / target, *FIT_FAST, *extra]
    case(f"target-{name}", build, INPUT, target)
case("target-unreadable", lambda d: (files(d, {"shot.usda": FIT_STAGE}), image(d / "t.png", "good"), (d / "t.png").chmod(0),
                                     ["fit", d / "shot.usda", "--target", d / "t.png", *FIT_FAST])[-1],
     INPUT, "t.png", unprivileged=True)
stage_case("target-settings-colorspace-unknown", shot(root=settings(cs='uniform string usdfog:fit:targetColorSpace = "nope"')),
           INPUT, "target.png", command="fit", more={"target.png": lambda p: image(p, "good")})

# --- pattern add, remove, settings ----------------------------------------------------------------


def add_case(id: str, code: int, *names: str, args=(), kind: str = "fog", scene: str | None = "1,1:5,5",
             target: str | None = "1,1:5,5", text: str | None = None, layer: bool = True, more: dict | None = None):
    def build(d):
        files(d, {"shot.usda": shot() if text is None else text, **(more or {})})
        argv = ["pattern", "add", d / "shot.usda", kind]
        if scene is not None:
            argv += ["--scene", scene]
        if target is not None:
            argv += ["--target", target]
        if layer:
            argv += ["--layer", d / "patterns.usda"]
        return argv + [a(d) if callable(a) else a for a in args]
    case(f"add-{id}", build, code, *names)


for name, value in [("one-point", "1,2"), ("letters", "a,b:c,d"), ("three-coords", "1,2,3:4,5,6"), ("half", "1,2:3"),
                    ("nan", "nan,1:2,3"), ("inf", "1,inf:2,3"), ("empty", ""), ("colon-only", ":"),
                    ("three-points", "1,1:2,2:3,3"), ("spaces", "1 1:2 2")]:
    add_case(f"scene-{name}", USAGE, "--scene", scene=value)
add_case("target-nan", USAGE, "--target", target="1,1:nan,2")
add_case("target-missing", USAGE, "--target", target=None)
add_case("scene-missing", USAGE, "--scene", scene=None)
add_case("ray-scene-two-points", USAGE, "--scene", kind="ray", scene="1,1:5,5", args=("--light", "/World/Lamp"))
add_case("zero-length-fog", USAGE, "--scene", scene="3,3:3,3")
add_case("zero-length-glow", USAGE, "--scene", kind="glow", scene="3,3:3,3")
add_case("zero-length-target", USAGE, "--target", target="4,4:4,4")
add_case("negative-point", USAGE, "--scene", scene="-5,-5:5,5")
for option, value in [("--weight", "inf"), ("--weight", "nan"), ("--weight", "-1"), ("--weight", "abc"), ("--rings", "0"),
                      ("--samples", "0"), ("--samples", "-3"), ("--samples", "1.5"), ("--rings", "many")]:
    add_case(f"{option[2:]}-{value}", USAGE, option, args=(option, value))
add_case("kind-unknown", USAGE, kind="haze")
add_case("ray-without-light", USAGE, "--light", kind="ray", scene="5,5")
add_case("ray-light-missing", SCENE, "/World/Nope", kind="ray", scene="5,5", args=("--light", "/World/Nope"))
add_case("ray-light-not-light", SCENE, "/World/Ground", kind="ray", scene="5,5", args=("--light", "/World/Ground"))
add_case("ray-light-relative", SCENE, "World/Lamp", kind="ray", scene="5,5", args=("--light", "World/Lamp"))
add_case("name-invalid", SCENE, "--name", args=("--name", "1bad"))
add_case("name-with-slash", SCENE, "--name", args=("--name", "a/b"))
add_case("name-taken", SCENE, "/UsdFogFit/fog1", text=shot(root=settings()), layer=False, args=("--name", "fog1"))
add_case("layer-unknown-extension", OUTPUT, "patterns.txt", layer=False, args=("--layer", lambda d: d / "patterns.txt"))
add_case("layer-no-extension", OUTPUT, "noext", layer=False, args=("--layer", lambda d: d / "noext"))
add_case("layer-directory", INPUT, "pdir.usda", layer=False, more={"pdir.usda/x": "x"},
         args=("--layer", lambda d: d / "pdir.usda"))
add_case("layer-missing-parent", OUTPUT, "patterns.usda", layer=False,
         args=("--layer", lambda d: d / "no" / "patterns.usda"))
add_case("layer-garbage", INPUT, "patterns.usda", layer=False, more={"patterns.usda": b"\x00garbage"},
         args=("--layer", lambda d: d / "patterns.usda"))
add_case("layer-read-only", OUTPUT, "patterns.usda", layer=False,
         more={"patterns.usda": lambda p: (p.write_text(GOOD_LAYER), p.chmod(0o444))},
         args=("--layer", lambda d: d / "patterns.usda"))
add_case("stage-read-only", OUTPUT, "shot.usda", layer=False, args=("--in-root",),
         more={"shot.usda": lambda p: (p.write_text(shot()), p.chmod(0o444))})
add_case("sidecar-read-only", OUTPUT, "shot.patterns.usda", layer=False,
         more={"shot.patterns.usda": lambda p: (p.write_text(GOOD_LAYER), p.chmod(0o444))})
add_case("layer-and-in-root", USAGE, "--in-root", args=("--in-root",))
add_case("stage-bad-settings-type", SCENE, "/UsdFogFit", text=shot(root='def Xform "UsdFogFit"\n{\n}\n'))
add_case("stage-garbage", INPUT, "shot.usda", text="garbage\n")

case("remove-missing-name", lambda d: (files(d, {"shot.usda": shot(root=settings())}),
                                       ["pattern", "remove", d / "shot.usda", "nope"])[-1], SCENE, "nope")
case("remove-bad-name", lambda d: (files(d, {"shot.usda": shot(root=settings())}),
                                   ["pattern", "remove", d / "shot.usda", "../x"])[-1], SCENE, "../x")
case("remove-no-settings", lambda d: (files(d, {"shot.usda": shot()}),
                                      ["pattern", "remove", d / "shot.usda", "fog1"])[-1], SCENE, "fog1")
case("remove-missing-layer", lambda d: (files(d, {"shot.usda": shot(root=settings())}),
                                        ["pattern", "remove", d / "shot.usda", "fog1", "--layer", d / "p.usda"])[-1],
     SCENE, "fog1")
for name, args, code, names in [
    ("resolution-zero", ["--scene-resolution", "0x0"], USAGE, ("--scene-resolution",)),
    ("resolution-letters", ["--scene-resolution", "abc"], USAGE, ("--scene-resolution",)),
    ("resolution-half", ["--scene-resolution", "120x"], USAGE, ("--scene-resolution",)),
    ("alpha-negative", ["--alpha", "-1"], USAGE, ("--alpha",)),
    ("alpha-nan", ["--alpha", "nan"], USAGE, ("--alpha",)),
    ("beta-inf", ["--beta", "inf"], USAGE, ("--beta",)),
    ("camera-not-camera", ["--camera", "/World/Ground"], SCENE, ("/World/Ground",)),
    ("camera-missing", ["--camera", "/World/Nope"], SCENE, ("/World/Nope",)),
    ("fit-light-missing", ["--fit-light", "/World/Nope"], SCENE, ("/World/Nope",)),
    ("fit-light-not-light", ["--fit-light", "/World/Ground"], SCENE, ("/World/Ground",)),
    ("target-image-missing", ["--target-image", "nope.png"], INPUT, ("nope.png",)),
    ("colorspace-unknown", ["--target-colorspace", "Not A Space"], USAGE, ("--target-colorspace",)),
    ("layer-unknown-extension", ["--layer", "s.txt"], OUTPUT, ("s.txt",)),
]:
    def build(d, args=args):
        files(d, {"shot.usda": shot()})
        return ["pattern", "settings", d / "shot.usda", *[d / a if a.endswith((".png", ".txt")) else a for a in args]]
    case(f"settings-option-{name}", build, code, *names)

# --- CLI options ----------------------------------------------------------------------------------


def option_case(id: str, argv: Callable[[Path], list], code: int, *names: str, text: str | None = None,
                more: dict | None = None):
    def build(d):
        files(d, {"shot.usda": shot() if text is None else text, **(more or {})})
        return argv(d)
    case(f"option-{id}", build, code, *names)


for value in ("0x0", "abc", "120x", "x120", "1.5x2", "-4x3", "16x-12", "16x12x2", "", "16*12", "0x12", "16x0"):
    option_case(f"resolution-{value or 'empty'}", lambda d, v=value: ["render", d / "shot.usda", "-o", d / "out.png",
                                                                      "--resolution", v, "--steps", "4"],
                USAGE, "--resolution")
option_case("resolution-huge", lambda d: ["render", d / "shot.usda", "-o", d / "out.png", "--resolution", "20000x20000",
                                          "--steps", "4"], USAGE, "--resolution")
for value in ("0", "-1", "abc", "1.5", ""):
    option_case(f"steps-{value or 'empty'}", lambda d, v=value: ["render", d / "shot.usda", "-o", d / "out.png",
                                                                 "--resolution", "16x12", "--steps", v], USAGE, "--steps")
for value in ("nan", "inf", "-inf", "abc", ""):
    option_case(f"time-{value or 'empty'}", lambda d, v=value: render_argv(d) + ["--time", v], USAGE, "--time")
    if value in ("nan", "abc"):
        option_case(f"inspect-time-{value}", lambda d, v=value: ["inspect", d / "shot.usda", "--time", v], USAGE, "--time")
option_case("unknown-option", lambda d: render_argv(d) + ["--bogus"], USAGE, "--bogus")
option_case("unknown-option-inspect", lambda d: ["inspect", d / "shot.usda", "--frobnicate"], USAGE, "--frobnicate")
option_case("misspelt-option", lambda d: render_argv(d) + ["--stpes", "4"], USAGE, "--stpes")
option_case("missing-output", lambda d: ["render", d / "shot.usda", *FAST], USAGE, "-o")
option_case("output-without-value", lambda d: ["render", d / "shot.usda", "-o"], USAGE, "-o")
option_case("missing-stage", lambda d: ["render", "-o", d / "out.png", *FAST], USAGE, "stage")
option_case("missing-stage-inspect", lambda d: ["inspect"], USAGE, "stage")
option_case("unknown-command", lambda d: ["rendr", d / "shot.usda"], USAGE, "rendr")
option_case("unknown-pattern-command", lambda d: ["pattern", "ad", d / "shot.usda"], USAGE, "ad")
option_case("extra-argument", lambda d: render_argv(d) + ["extra.usda"], USAGE, "extra.usda")
option_case("view-unknown", lambda d: render_argv(d) + ["--view", "Bogus View"], USAGE, "--view", "Bogus View")
option_case("camera-missing-inspect", lambda d: ["inspect", d / "shot.usda", "--camera", "/World/Nope"], SCENE, "/World/Nope")
option_case("fit-method-unknown", lambda d: ["fit", d / "shot.usda", "--method", "gradient-descent"], USAGE, "--method")
option_case("fit-trials-unknown", lambda d: ["fit", d / "shot.usda", "--trials", "some"], USAGE, "--trials")
option_case("fit-start-unknown", lambda d: ["fit", d / "shot.usda", "--start", "middle"], USAGE, "--start")
option_case("fit-max-evals-zero", lambda d: ["fit", d / "shot.usda", "--max-evals", "0"], USAGE, "--max-evals")
option_case("fit-steps-zero", lambda d: ["fit", d / "shot.usda", "--steps", "0"], USAGE, "--steps")
option_case("fit-time-nan", lambda d: ["fit", d / "shot.usda", "--time", "nan", *FIT_FAST], USAGE, "--time",
            text=shot(root=settings()), more={"target.png": lambda p: image(p, "good")})

# --- outputs --------------------------------------------------------------------------------------

for name, out, code, names, more in [
    ("format-bmp", "out.bmp", OUTPUT, ("out.bmp",), {}),
    ("format-gif", "out.gif", OUTPUT, ("out.gif",), {}),
    ("format-none", "out", OUTPUT, ("out",), {}),
    ("format-usda", "out.usda", OUTPUT, ("out.usda",), {}),
    ("directory", "render.png", OUTPUT, ("render.png",), {"render.png/keep": "x"}),
    ("missing-parent", "renders/out.png", OUTPUT, ("renders/out.png",), {}),
    ("parent-is-file", "file/out.png", OUTPUT, ("file/out.png",), {"file": "x"}),
    ("read-only-file", "out.png", OUTPUT, ("out.png",), {"out.png": lambda p: (p.write_bytes(b"old"), p.chmod(0o444))}),
    ("is-the-stage", "shot.usda", OUTPUT, ("shot.usda",), {}),
]:
    def build(d, out=out, more=more):
        files(d, {"shot.usda": shot(), **more})
        return ["render", d / "shot.usda", "-o", d / out, *FAST]
    case(f"output-{name}", build, code, *names)
case("output-proc", lambda d: (files(d, {"shot.usda": shot()}), ["render", d / "shot.usda", "-o", "/proc/usdfog-x.png",
                                                                 *FAST])[-1], OUTPUT, "/proc/usdfog-x.png")

FIT_READY = {"shot.usda": shot(root=settings()), "target.png": lambda p: image(p, "good")}
for name, args, code, names, more in [
    ("out-format-png", ["--out", "fit.png"], OUTPUT, ("fit.png",), {}),
    ("out-format-none", ["--out", "fit"], OUTPUT, ("fit",), {}),
    ("out-directory", ["--out", "fit.usda"], OUTPUT, ("fit.usda",), {"fit.usda/keep": "x"}),
    ("out-missing-parent", ["--out", "no/fit.usda"], OUTPUT, ("no/fit.usda",), {}),
    ("out-read-only", ["--out", "fit.usda"], OUTPUT, ("fit.usda",),
     {"fit.usda": lambda p: (p.write_text(GOOD_LAYER), p.chmod(0o444))}),
    ("out-is-the-stage", ["--out", "shot.usda"], OUTPUT, ("shot.usda",), {}),
    ("out-is-a-layer", ["--out", "extra.usda", "--layer", "extra.usda"], OUTPUT, ("extra.usda",), {"extra.usda": GOOD_LAYER}),
    ("out-is-a-sublayer", ["--out", "base.usda"], OUTPUT, ("base.usda",),
     {"shot.usda": with_header(shot(root=settings()), "subLayers = [@./base.usda@]"), "base.usda": GOOD_LAYER}),
    ("out-equals-into", ["--out", "main.usda", "--into", "main.usda"], OUTPUT, ("main.usda",),
     {"main.usda": '#usda 1.0\n(\n    subLayers = [@./shot.usda@]\n)\n'}),
    ("into-missing", ["--into", "main.usda"], INPUT, ("main.usda",), {}),
    ("into-not-composing", ["--into", "main.usda"], INPUT, ("main.usda",), {"main.usda": GOOD_LAYER}),
    ("into-read-only", ["--into", "main.usda"], OUTPUT, ("main.usda",),
     {"main.usda": lambda p: (p.write_text('#usda 1.0\n(\n    subLayers = [@./shot.usda@]\n)\n'), p.chmod(0o444))}),
    ("into-garbage", ["--into", "main.usda"], INPUT, ("main.usda",), {"main.usda": b"\x00garbage"}),
    ("report-is-a-file", ["--report", "report"], OUTPUT, ("report",), {"report": "x"}),
    ("report-missing-parent", ["--report", "no/report"], OUTPUT, ("no/report",), {}),
    ("out-is-the-target", ["--out", "target.usda", "--target", "target.usda"], OUTPUT, ("target.usda",),
     {"target.usda": GOOD_LAYER}),
]:
    def build(d, args=args, more=more):
        files(d, {**FIT_READY, **more})
        return ["fit", d / "shot.usda", *FIT_FAST, *[a if a.startswith("--") else d / a for a in args]]
    case(f"fit-{name}", build, code, *names)

# --- limits on what sizes memory or time (usdfog/limits.py) ----------------------------------------

for name, args in [("samples-huge", ("--samples", "100000000")), ("samples-beyond-int32", ("--samples", "3000000000")),
                   ("rings-huge", ("--rings", "100000"))]:
    add_case(name, USAGE, args[0], kind="glow", args=args)
add_case("glow-too-many-points", USAGE, "--samples", "4096", kind="glow", args=("--rings", "64", "--samples", "128"))
add_case("name-trailing-newline", SCENE, "--name", args=("--name", "ok\n"))
case("remove-name-trailing-newline", lambda d: (files(d, {"shot.usda": shot(root=settings())}),
                                                ["pattern", "remove", d / "shot.usda", "fog1\n"])[-1], SCENE, "fog1")


def many_patterns(count: int, samples: int = 4) -> str:
    return "".join(pattern(f"fog{k}", samples=f"uniform int usdfog:pattern:samples = {samples}") for k in range(count))


for command in ("list", "fit"):
    stage_case(f"pattern-samples-huge-{command}", shot(root=settings(pattern(samples="uniform int usdfog:pattern:samples "
                                                                              "= 100000000"))),
               SCENE, "/UsdFogFit/fog1.usdfog:pattern:samples", "1024", command=command,
               more={"target.png": lambda p: image(p, "good")})
    stage_case(f"pattern-rings-huge-{command}", shot(root=settings(pattern(
        kind='uniform token usdfog:pattern:kind = "glow"', rings="uniform int usdfog:pattern:rings = 100000"))),
        SCENE, "/UsdFogFit/fog1.usdfog:pattern:rings", command=command, more={"target.png": lambda p: image(p, "good")})
stage_case("pattern-glow-too-many-points", shot(root=settings(pattern(
    kind='uniform token usdfog:pattern:kind = "glow"', rings="uniform int usdfog:pattern:rings = 64",
    samples="uniform int usdfog:pattern:samples = 128"))), SCENE, "/UsdFogFit/fog1", "8192", command="list")
stage_case("patterns-too-many", shot(root=settings(many_patterns(257))), SCENE, "/UsdFogFit", "257", command="fit",
           more={"target.png": lambda p: image(p, "good")})
stage_case("patterns-too-many-points", shot(root=settings(many_patterns(17, 1024))), SCENE, "/UsdFogFit", "17408",
           command="list")
stage_case("add-to-a-full-stage", shot(root=settings(many_patterns(256))), SCENE, "/UsdFogFit", "257", command="add")
for option in ("--area-samples", "--dome-samples"):
    option_case(f"render{option[1:]}-huge", lambda d, o=option: render_argv(d) + [o, "100000000"], USAGE, option)
option_case("fit-target-padding-huge", lambda d: ["fit", d / "shot.usda", "--target", d / "plate.%0999999999d.exr",
                                                  "--frames", "1-3", *FIT_FAST], USAGE, "--target", "999999999",
            text=shot(root=settings()))
option_case("fit-target-padding-hashes", lambda d: ["fit", d / "shot.usda", "--target", d / ("plate." + "#" * 33 + ".exr"),
                                                    "--frames", "1-3", *FIT_FAST], USAGE, "--target", "33 digits",
            text=shot(root=settings()))
stage_case("settings-target-padding-huge", shot(root=settings(target="asset usdfog:fit:target = @./p.%0999999999d.png@")),
           SCENE, "/UsdFogFit.usdfog:fit:target", command="fit", extra=("--frames", "1-3"))

# --- every path read as a file: regular, and text that decodes ----------------------------------

stage_case("sublayer-fifo", with_header(shot(), "subLayers = [@./sub.usda@]"), INPUT, "sub.usda", "shot.usda",
           command="inspect", more={"sub.usda": lambda p: os.mkfifo(p)})
stage_case("reference-fifo", shot(geometry='    def Xform "Prop" (\n        references = @./prop.usda@\n    )\n    {\n    }\n'),
           INPUT, "prop.usda", command="render", more={"prop.usda": lambda p: os.mkfifo(p)})
stage_case("sublayer-of-a-layer-fifo", shot(), INPUT, "deep.usda", command="render",
           extra=("--layer", lambda d: d / "extra.usda"),
           more={"extra.usda": '#usda 1.0\n(\n    subLayers = [@./deep.usda@]\n)\n', "deep.usda": lambda p: os.mkfifo(p)})
BAD_CONFIG = b"ocio_profile_version: 2\nroles:\n  default: raw\ncolorspaces:\n  - !<ColorSpace>\n    name: r\xffaw\n"
for name, content in [("fifo", lambda p: os.mkfifo(p)), ("not-utf8", BAD_CONFIG), ("directory", lambda p: p.mkdir()),
                      ("missing", None)]:
    def build(d, content=content):
        files(d, {"shot.usda": shot(), **({"cfg.ocio": content} if content is not None else {})})
        return ["--ocio-config", d / "cfg.ocio", *render_argv(d)]
    case(f"ocio-config-{name}", build, INPUT, "OCIO config", "cfg.ocio", "--ocio-config")
case("ocio-env-fifo", lambda d: (files(d, {"shot.usda": shot(), "cfg.ocio": lambda p: os.mkfifo(p)}), render_argv(d))[-1],
     INPUT, "OCIO config", "cfg.ocio", "$OCIO", env=lambda d: {"OCIO": d / "cfg.ocio"})
case("ocio-env-not-utf8-fit", lambda d: (files(d, {**FIT_READY, "cfg.ocio": BAD_CONFIG}),
                                         ["fit", d / "shot.usda", *FIT_FAST])[-1],
     INPUT, "OCIO config", "cfg.ocio", "$OCIO", env=lambda d: {"OCIO": d / "cfg.ocio"})

# --- lock files that cannot be used ----------------------------------------------------------------

add_case("lock-file-a-directory", OUTPUT, ".patterns.usda.usdfog-lock", "a directory",
         more={".patterns.usda.usdfog-lock/keep": "x"})
add_case("lock-file-a-symlink", OUTPUT, ".patterns.usda.usdfog-lock", "symbolic link",
         more={".patterns.usda.usdfog-lock": lambda p: os.symlink("elsewhere", p)})
add_case("lock-file-a-symlink-loop", OUTPUT, ".patterns.usda.usdfog-lock",
         more={".patterns.usda.usdfog-lock": lambda p: os.symlink(p.name, p)})
case("into-lock-file-a-directory", lambda d: (files(d, {**FIT_READY, "main.usda": '#usda 1.0\n(\n    subLayers = [@./shot.usda@]\n)\n',
                                                        ".main.usda.usdfog-lock/keep": "x"}),
                                              ["fit", d / "shot.usda", *FIT_FAST, "--into", d / "main.usda"])[-1],
     OUTPUT, ".main.usda.usdfog-lock")


# -- the runner ------------------------------------------------------------------------------------


def snapshot(d: Path) -> dict[str, str]:
    """Every entry under `d` (links not followed): its kind, mode and, for files, sha256."""
    out = {}
    for path in sorted(d.rglob("*")):
        rel = str(path.relative_to(d))
        info = path.lstat()
        if stat.S_ISLNK(info.st_mode):
            out[rel] = f"link {os.readlink(path)}"
        elif stat.S_ISREG(info.st_mode):
            try:
                digest = hashlib.sha256(path.read_bytes()).hexdigest()
            except PermissionError:    # unprivileged runs of pytest: the mode is compared still
                digest = "unreadable"
            out[rel] = f"file {info.st_mode:o} {digest}"
        else:
            out[rel] = f"{stat.S_IFMT(info.st_mode):o} {info.st_mode:o}"
    return out


@pytest.fixture
def case_dir():
    """A directory `nobody` can read and write too (unprivileged cases), removed afterwards."""
    yield from directory_for_nobody("usdfog-bad-", 0o777)


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_bad_input(case: Case, case_dir: Path, capfd, monkeypatch):
    argv = [str(a) for a in case.build(case_dir)]
    for key, value in (case.env(case_dir) if case.env else {}).items():
        monkeypatch.setenv(key, str(value))
    before = snapshot(case_dir)
    capfd.readouterr()
    if case.unprivileged:
        code, out, err = run_unprivileged(*argv, cwd=case_dir)
    else:
        code = main(argv)
        out, err = capfd.readouterr()
    assert code == case.code, f"exit {code}, expected {case.code}; stderr: {err!r}"
    assert "Traceback" not in err, err
    lines = err.strip().splitlines()
    assert len(lines) == 1, f"stderr is not one line: {err!r}"
    line = lines[0]
    assert line.startswith("usdfog: error: "), line
    for name in case.names:
        assert name in line, f"{name!r} not named in {line!r}"
    if "--json" in argv:     # README: under --json the error is also one JSON object on stdout
        error = json.loads(out)
        assert error["exit_code"] == case.code and error["error"] in line, out
    else:
        assert out == "", f"unexpected stdout: {out!r}"
    assert snapshot(case_dir) == before, "the case's directory changed"
    # The same path never twice in one line (a message names each thing once).
    words = [w.strip("(),;:'\"@<>") for w in line[len("usdfog: error: "):].split()]
    paths = [w for w in words if w.count("/") >= 2]
    assert len(paths) == len(set(paths)), f"a path is named twice: {line!r}"


# -- inputs that once ended in an internal error or a refusal, and are good ----------------------------

def _pixels(path: Path) -> np.ndarray:
    image = oiio.ImageInput.open(str(path))
    pixels = image.read_image("uint8")
    image.close()
    return pixels


def test_a_stage_whose_name_is_not_utf8_renders(case_dir, capfd):
    """A byte 0xff in the stage's name: USD opens it under a stand-in that anchors its asset paths
    where it is (usd/stage.py), so it renders as the same stage under a UTF-8 name does; inspect
    prints its name escaped, and the pattern commands write its sidecar, named after it."""
    over_base = '#usda 1.0\n(\n    subLayers = [@./base.usda@]\n)\n'
    files(case_dir, {"base.usda": shot(), LATIN1: over_base, "stage.usda": over_base})
    stage = case_dir / LATIN1
    for name, out in ((LATIN1, "latin1.png"), ("stage.usda", "utf8.png")):
        assert main(["render", str(case_dir / name), "-o", str(case_dir / out), *FAST]) == 0
    out, err = capfd.readouterr()     # render's final line, in a log too, and nothing else
    assert out == "" and [l.split(" (")[0] for l in err.splitlines()] == [
        f"usdfog: wrote {case_dir / 'latin1.png'}", f"usdfog: wrote {case_dir / 'utf8.png'}"], err
    assert np.array_equal(_pixels(case_dir / "latin1.png"), _pixels(case_dir / "utf8.png"))
    assert main(["inspect", str(stage)]) == 0
    assert capfd.readouterr().out.splitlines()[0].startswith(f"stage     {case_dir}/st\\udcffage.usda  at time")
    assert main(["pattern", "add", str(stage), "fog", "--scene", "2,2:12,10", "--target", "2,2:12,10"]) == 0
    assert main(["pattern", "list", str(stage)]) == 0
    assert capfd.readouterr().out.splitlines()[-1].startswith("fog1         fog   scene 2,2:12,10")
    assert b"st\xffage.patterns.usda" in os.listdir(os.fsencode(case_dir))


def test_a_fit_in_a_folder_whose_name_is_not_utf8(case_dir, capfd):
    """The folder's name is not UTF-8, the files' are: USD reaches them through /proc/self/fd
    (paths.py), and the fit records them relative to its layer, so it runs whole."""
    folder = case_dir / "sh\udcff010"
    files(folder, {"shot.usda": FIT_READY["shot.usda"]})
    image(case_dir / "target.png", "good")          # the test's writer cannot be handed the folder
    (case_dir / "target.png").rename(folder / "target.png")
    assert main(["fit", str(folder / "shot.usda"), *FIT_FAST, "--json"]) == 0
    result = json.loads(capfd.readouterr().out)
    assert result["output"] == str(folder / "shot.fogfit.usda") and (folder / "shot.fogfit.usda").is_file()
    assert main(["render", str(folder / "shot.usda"), "--layer", str(folder / "shot.fogfit.usda"), "-o",
                 str(folder / "fitted.png"), *FAST]) == 0
    assert (folder / "fitted.png").is_file()


def test_render_steps_beyond_one_dispatch(case_dir, capfd):
    """`--steps` at 2100x2000 (4,200,000 pixels, more than one dispatch's 4,194,240): the fixed-step
    march goes in tiles, as the quadrature's frame does (test_render_speed_paths: bit-identical)."""
    files(case_dir, {"shot.usda": shot()})
    assert main(["render", str(case_dir / "shot.usda"), "-o", str(case_dir / "big.jpg"), "--resolution", "2100x2000",
                 "--steps", "1"]) == 0
    out, err = capfd.readouterr()     # progress lines in a log (however many its time makes), then the final one
    *progress, last = err.splitlines()
    assert out == "" and last.startswith(f"usdfog: wrote {case_dir / 'big.jpg'} (2100x2000 at time Default, "), err
    assert all(line.startswith("usdfog: render: ") for line in progress), err
    assert _pixels(case_dir / "big.jpg").shape == (2000, 2100, 3)


def test_the_corpus_is_large_and_covers_every_exit_code():
    assert len(CASES) >= 200
    assert {c.code for c in CASES} >= {USAGE, INPUT, SCENE, OUTPUT, RENDER}
