"""Property-based fuzzing of usdfog's error contract (issue 9), with hypothesis.

    python benchmarks/fuzz.py --cases 10000 [--seed N] [--results DIR]

Generates cases of four kinds and runs `usdfog.cli.main` in-process on each, in a directory of its
own (fresh file names every case: USD's layer registry would otherwise hand back a layer of the
same name still in memory):

- `usda`: a valid stage (every prim type and attribute usdfog reads) mutated 1-4 times: attribute
  values and types replaced, lines removed, duplicated or swapped, random tokens inserted, the
  text truncated; then `inspect`, `pattern list`, `pattern add` or `render --resolution 8x6
  --steps 2` on it;
- `attribute`: one attribute usdfog consumes given a value or a type from a pool of bad ones;
- `pattern`: `pattern add` with random point specs, kinds and options, then `pattern list`;
- `options`: `render`, `inspect` and `pattern list` with random option strings.

Every run is held to the contract: an exit code of the README's table (1 is a bug), no traceback;
on failure exactly one stderr line `usdfog: error: ...`, nothing on stdout (under `--json`, the
one JSON error object), and the case's
directory unchanged (no file added or left, every input byte-identical). The summary prints the
counts by exit code (and by kind and command); every violation is written, with the files and
argv that caused it, to `<results>/failures.jsonl`, and the summary to `<results>/summary.json`.
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import hashlib
import io
import json
import os
import pathlib
import shutil
import stat
import sys
import tempfile
import time

import numpy as np
from hypothesis import HealthCheck, Phase, given, seed as hypothesis_seed, settings, strategies as st

DOCUMENTED = {0, 2, 3, 4, 5, 6, 7}

BASE_STAGE = '''#usda 1.0
(
    defaultPrim = "World"
    metersPerUnit = 1
    upAxis = "Y"
    renderSettingsPrimPath = "/Render"
)

def Xform "World"
{
    def Camera "Camera"
    {
        float focalLength = 35
        float horizontalAperture = 36
        float verticalAperture = 24
        float horizontalApertureOffset = 0
        float2 clippingRange = (0.1, 100)
        token projection = "perspective"
        double3 xformOp:translate = (0, 1.5, 6)
        float3 xformOp:rotateXYZ = (-5, 0, 0)
        uniform token[] xformOpOrder = ["xformOp:translate", "xformOp:rotateXYZ"]
    }

    def SphereLight "Lamp" (
        prepend apiSchemas = ["ShapingAPI"]
    )
    {
        float inputs:intensity = 300
        float inputs:exposure = 0
        color3f inputs:color = (1, 0.9, 0.8)
        float inputs:radius = 0.05
        bool inputs:normalize = 1
        bool inputs:enableColorTemperature = 0
        float inputs:colorTemperature = 6500
        float inputs:shaping:cone:angle = 60
        float inputs:shaping:cone:softness = 0.2
        float inputs:shaping:focus = 0
        color3f inputs:shaping:focusTint = (0, 0, 0)
        double3 xformOp:translate = (0, 2, 0)
        uniform token[] xformOpOrder = ["xformOp:translate"]
    }

    def DistantLight "Sun"
    {
        float inputs:intensity = 0.5
        float inputs:angle = 0.5
        float3 xformOp:rotateXYZ = (-60, 0, 0)
        uniform token[] xformOpOrder = ["xformOp:rotateXYZ"]
    }

    def Mesh "Quad" (
        prepend apiSchemas = ["MaterialBindingAPI"]
    )
    {
        int[] faceVertexCounts = [4, 3]
        int[] faceVertexIndices = [0, 1, 2, 3, 0, 2, 4]
        int[] holeIndices = [1]
        point3f[] points = [(-1, 0, -1), (1, 0, -1), (1, 0, 1), (-1, 0, 1), (0, 1, 0)]
        normal3f[] primvars:normals = [(0, 1, 0)] (
            interpolation = "vertex"
        )
        int[] primvars:normals:indices = [0, 0, 0, 0, 0]
        uniform token orientation = "rightHanded"
        rel material:binding = </World/Paint>
    }

    def Cube "Box"
    {
        double size = 1
        color3f[] primvars:displayColor = [(0.5, 0.4, 0.3)]
        float3 xformOp:scale = (1, 0.5, 1)
        double3 xformOp:translate = (2, 0, 0)
        uniform token[] xformOpOrder = ["xformOp:translate", "xformOp:scale"]
    }

    def Sphere "Ball"
    {
        double radius = 0.5
        uniform token purpose = "default"
        token visibility = "inherited"
    }

    def Cylinder "Post"
    {
        double radius = 0.1
        double height = 2
        uniform token axis = "Y"
    }

    def Material "Paint"
    {
        token outputs:surface.connect = </World/Paint/Surface.outputs:surface>

        def Shader "Surface"
        {
            uniform token info:id = "UsdPreviewSurface"
            color3f inputs:diffuseColor = (0.6, 0.3, 0.1)
            float inputs:roughness = 0.5
            float inputs:metallic = 0
            int inputs:useSpecularWorkflow = 0
            color3f inputs:specularColor = (0.2, 0.2, 0.2)
            token outputs:surface
        }
    }

    def Volume "Fog" (
        prepend apiSchemas = ["FogMediumAPI"]
    )
    {
        float usdfog:extinction = 0.2
        float usdfog:albedo = 0.9
        float usdfog:ambient = 0.01
        float3[] extent = [(-5, 0, -5), (5, 4, 5)]
    }
}

def RenderSettings "Render"
{
    uniform token aspectRatioConformPolicy = "expandAperture"
}

def FogFitSettings "UsdFogFit"
{
    uniform int2 usdfog:fit:sceneResolution = (8, 6)
    asset usdfog:fit:target = @./target.png@
    uniform string usdfog:fit:targetColorSpace = ""
    uniform float usdfog:fit:alpha = 1
    uniform float usdfog:fit:beta = 1
    rel usdfog:fit:camera = </World/Camera>
    rel usdfog:fit:lights = </World/Lamp>

    def FogControlPattern "glow1"
    {
        uniform token usdfog:pattern:kind = "glow"
        uniform int usdfog:pattern:rings = 2
        uniform int usdfog:pattern:samples = 4
        uniform float2 usdfog:pattern:scene:start = (4, 2)
        uniform float2 usdfog:pattern:scene:end = (5, 2)
        uniform float2 usdfog:pattern:target:start = (4, 2)
        uniform float2 usdfog:pattern:target:end = (5, 2)
        uniform float usdfog:pattern:weight = 1
    }

    def FogControlPattern "fog1"
    {
        uniform token usdfog:pattern:kind = "fog"
        uniform int usdfog:pattern:samples = 4
        uniform float2 usdfog:pattern:scene:start = (1, 5)
        uniform float2 usdfog:pattern:scene:end = (7, 5)
        uniform float2 usdfog:pattern:target:start = (1, 5)
        uniform float2 usdfog:pattern:target:end = (7, 5)
    }

    def FogControlPattern "ray1"
    {
        uniform token usdfog:pattern:kind = "ray"
        rel usdfog:pattern:light = </World/Lamp>
        uniform float2 usdfog:pattern:scene:end = (4, 5)
        uniform float2 usdfog:pattern:target:start = (4, 2)
        uniform float2 usdfog:pattern:target:end = (4, 5)
    }
}
'''
LINES = BASE_STAGE.splitlines()
ATTRIBUTE_LINES = [i for i, line in enumerate(LINES) if " = " in line and not line.strip().startswith(
    ("defaultPrim", "metersPerUnit", "upAxis", "renderSettingsPrimPath", "prepend", "interpolation"))]

VALUES = ["nan", "inf", "-inf", "-1", "0", "1", "-0.3", "0.5", "1e38", "3.5e38", "1e-45", "2147483647", "2147483648",
          "-2147483649", "9e99", '"x"', '""', "(1, 2)", "(1, 2, 3)", "(1, 2, 3, 4)", "(nan, 0, 0)", "(0, inf)",
          "(0, 0, 0)", "(-1, -1, -1)", "[]", "[1]", "[(1, 2, 3)]", "[0, 1, 2, 99]", "[-1]", "[0, 0, 0]", "None",
          "true", "@./x.png@", "@@", "</World/Lamp>", "</Nope>", "</World/Camera.focalLength>", '"perspective"',
          '"orthographic"', '"fisheye"', '"X"', '"glow"', '"ray"', '"leftHanded"', '"invisible"', '"guide"',
          '["xformOp:translate"]', '["xformOp:nope"]', '["!invert!xformOp:translate"]', '["!resetXformStack!"]',
          "((1,0,0,0),(0,1,0,0),(0,0,1,0),(0,0,0,1))", "((0,0,0,0),(0,0,0,0),(0,0,0,0),(0,0,0,0))",
          "((1,0,0,0),(0,1,0,0),(0,0,1,0),(nan,0,0,1))", "1e6", "-1e6", "127", "128", "1023", "1024", "1e300",
          "[(0, 1, 0), (0, 1, 0)]", "[(1, 0, 0), (0, nan, 0)]", "[(-5, 0, -5), (5, 4, 5), (1, 1, 1)]",
          "[(5, 0, 5), (-5, 4, -5)]", "(0, 0)", "(-8, 6)", "(100000, 100000)", "{ 0: nan, 1: 2 }"]
TYPES = ["float", "double", "half", "int", "int64", "uint", "bool", "string", "token", "asset", "float2", "float3",
         "float4", "double3", "color3f", "color3d", "point3f", "normal3f", "vector3f", "float[]", "int[]", "float3[]",
         "point3f[]", "color3f[]", "matrix4d", "quatf", "int2", "int3", "token[]", "string[]", "rel", "uniform float",
         "custom float", "normal3d[]", "double3[]"]
TOKENS = ["{", "}", "(", ")", "[", "]", "<", ">", "@", "=", ",", ":", ".", '"', "def", "over", "class", "rel", "prepend",
          "nan", "inf", "None", "#", "\\", "\x00", "\u00e9", "\t", "\n", "usdfog:", "inputs:", "xformOp:", "[]",
          "uniform", "timeSamples", "connect", " 9e99 ", "-", "apiSchemas", "references = @./nope.usda@",
          "subLayers = [@./nope.usda@]"]
POINT_TOKENS = ["0", "1", "3", "7.5", "-2", "1e9", "nan", "inf", "-inf", "", "a", "1.2.3", " ", "0x10", "1_0", "٣"]
RESOLUTIONS = ["8x6", "4x3", "1x1", "2x9", "0x0", "abc", "120x", "x6", "8x", "-4x3", "8x-6", "8x6x2", "", "8*6",
               "0x6", "8x0", "1.5x2", "8X6", " 8x6", "٨x٦", "99999999999x1"]
STEPS = ["2", "1", "0", "-1", "abc", "1.5", "", "3", "2 ", "1e2"]
TIMES = ["0", "1", "-1", "nan", "inf", "-inf", "abc", "", "1e300", "0.5", "-0"]
CAMERAS = ["/World/Camera", "/World/Nope", "/World", "/World/Lamp", "World/Camera", "/World/Camera.focalLength",
           "", "/", "//", "/World/<bad>", "/World/Camera/Child", "\u00e9"]
VIEWS = ["Un-tone-mapped", "ACES 2.0 - SDR 100 nits (Rec.709)", "Bogus", ""]
OUTPUTS = ["out.png", "out.exr", "out.jpg", "out", "out.usda", "sub/out.png", ".", "OUT.PNG"]


@dataclasses.dataclass(frozen=True)
class Case:
    kind: str                      # usda | attribute | pattern | options
    command: str
    files: tuple                   # ((name, text), ...)
    argvs: tuple                   # runs, each an argv with "{d}" for the case's directory

    def to_json(self) -> dict:
        return {"kind": self.kind, "command": self.command, "files": dict(self.files), "argvs": [list(a) for a in self.argvs]}


# -- strategies ------------------------------------------------------------------------------------

def _replace_value(line: str, value: str) -> str:
    head, _, _ = line.partition(" = ")
    return f"{head} = {value}"


def _replace_type(line: str, type_name: str) -> str:
    stripped = line.lstrip()
    indent = line[:len(line) - len(stripped)]
    words = stripped.split(" ")
    skip = 1 if words[0] in ("uniform", "custom") else 0
    if len(words) <= skip + 1:
        return line
    return indent + " ".join(words[:skip] + [type_name] + words[skip + 1:])


_DIMENSIONS = {"2": 2, "3": 3, "4": 4}
SCALARS = ["nan", "inf", "-inf", "-1", "0", "1", "-0.3", "0.5", "1e38", "3.5e38", "1e-45", "1e300", "-1e300", "127",
           "128", "1024", "100000"]


def _scalar(draw, base: str) -> str:
    if base in ("int", "int64", "uint", "uchar"):
        return str(draw(st.one_of(st.integers(-3, 12), st.sampled_from([2**31 - 1, -2**31, 2**40]))))
    if base == "bool":
        return draw(st.sampled_from(["0", "1", "true", "false"]))
    if base in ("token", "string"):
        return '"' + draw(st.sampled_from(["", "x", "perspective", "orthographic", "glow", "fog", "ray", "X", "Y",
                                           "leftHanded", "invisible", "guide", "vertex", "faceVarying",
                                           "expandAperture", "squash", "UsdPreviewSurface", "xformOp:translate"])) + '"'
    if base == "asset":
        return draw(st.sampled_from(["@./target.png@", "@./nope.png@", "@@", "@/dev/null@", "@./shot.usda@"]))
    return draw(st.one_of(st.sampled_from(SCALARS), st.floats(width=32).map(lambda v: f"{v:.7g}")))


@st.composite
def typed_value(draw, type_name: str) -> str:
    """A value the usda parser takes for `type_name` (so that the reader, not the parser, meets it)."""
    array = type_name.endswith("[]")
    base = type_name[:-2] if array else type_name
    if base.startswith("matrix"):
        rows = [[draw(st.sampled_from(["1", "0", "0", "nan", "2", "-1", "1e38"])) for _ in range(4)] for _ in range(4)]
        one = "(" + ", ".join("(" + ", ".join(r) + ")" for r in rows) + ")"
    else:
        n = next((_DIMENSIONS[c] for c in base[-2:] if c in _DIMENSIONS), 1) if base[-1:] in "fdh" or \
            base[-1:] in _DIMENSIONS else 1
        core = base.rstrip("fdh").rstrip("234") if n > 1 else base
        core = {"color": "float", "point": "float", "normal": "float", "vector": "float", "texCoord": "float",
                "quat": "float"}.get(core, core)
        parts = [_scalar(draw, core) for _ in range(n)]
        one = parts[0] if n == 1 else "(" + ", ".join(parts) + ")"
    if not array:
        return one
    count = draw(st.integers(0, 6))
    return "[" + ", ".join([one] + [typed_value_one(draw, base) for _ in range(count - 1)] if count else []) + "]"


def typed_value_one(draw, base: str) -> str:
    return draw(typed_value(base))


def _line_type(line: str) -> str | None:
    words = line.strip().split(" ")
    words = [w for w in words if w not in ("uniform", "custom", "varying")]
    return words[0] if len(words) > 2 and words[2] == "=" else None


def _value_for(draw, line: str) -> str:
    type_name = _line_type(line)
    if type_name and draw(st.integers(0, 2)):
        return draw(typed_value(type_name))
    return draw(st.one_of(st.sampled_from(VALUES), st.floats().map(repr), st.integers().map(str)))


@st.composite
def mutation(draw, lines: list[str]) -> list[str]:
    op = draw(st.sampled_from(["value", "value", "type", "delete", "duplicate", "token", "swap", "truncate", "rename"]))
    if not lines:
        return lines
    i = draw(st.integers(0, len(lines) - 1))
    line = lines[i]
    if op == "value":
        choices = [j for j, l in enumerate(lines) if " = " in l] or [i]
        j = draw(st.sampled_from(choices))
        lines[j] = _replace_value(lines[j], _value_for(draw, lines[j]))
    elif op == "type":
        choices = [j for j, l in enumerate(lines) if " = " in l] or [i]
        j = draw(st.sampled_from(choices))
        lines[j] = _replace_type(lines[j], draw(st.sampled_from(TYPES)))
    elif op == "delete":
        del lines[i]
    elif op == "duplicate":
        lines.insert(i, line)
    elif op == "token":
        at = draw(st.integers(0, len(line)))
        lines[i] = line[:at] + draw(st.sampled_from(TOKENS)) + line[at:]
    elif op == "swap":
        j = draw(st.integers(0, len(lines) - 1))
        lines[i], lines[j] = lines[j], lines[i]
    elif op == "truncate":
        cut = draw(st.integers(0, sum(len(l) + 1 for l in lines)))
        text = "\n".join(lines)[:cut]
        return text.split("\n")
    else:
        old = draw(st.sampled_from(["World", "Lamp", "Camera", "Paint", "Surface", "Fog", "UsdFogFit", "glow1"]))
        new = draw(st.sampled_from(["Nope", "World", "Lamp", "", "1x", "a b"]))
        lines[i] = line.replace(old, new)
    return lines


STAGE_COMMANDS = {
    "inspect": lambda: ("inspect", "{d}/shot.usda"),
    "inspect-json": lambda: ("inspect", "{d}/shot.usda", "--json"),
    "list": lambda: ("pattern", "list", "{d}/shot.usda"),
    "add": lambda: ("pattern", "add", "{d}/shot.usda", "fog", "--scene", "1,1:5,5", "--target", "1,1:5,5",
                    "--layer", "{d}/patterns.usda"),
    "render": lambda: ("render", "{d}/shot.usda", "-o", "{d}/out.png", "--resolution", "8x6", "--steps", "2"),
}
COMMAND_WEIGHTS = ["inspect"] * 3 + ["inspect-json", "list", "list", "add", "render", "render"]


@st.composite
def usda_case(draw) -> Case:
    lines = list(LINES)
    for _ in range(draw(st.integers(1, 4))):
        lines = draw(mutation(lines))
    command = draw(st.sampled_from(COMMAND_WEIGHTS))
    return Case("usda", command, (("shot.usda", "\n".join(lines) + "\n"),), (STAGE_COMMANDS[command](),))


@st.composite
def attribute_case(draw) -> Case:
    lines = list(LINES)
    i = draw(st.sampled_from(ATTRIBUTE_LINES))
    if draw(st.integers(0, 2)):
        lines[i] = _replace_value(lines[i], _value_for(draw, lines[i]))
    else:
        lines[i] = _replace_type(lines[i], draw(st.sampled_from(TYPES)))
    command = draw(st.sampled_from(COMMAND_WEIGHTS))
    return Case("attribute", command, (("shot.usda", "\n".join(lines) + "\n"),), (STAGE_COMMANDS[command](),))


@st.composite
def _coordinate(draw) -> str:
    """Mostly a number inside or near the 8x6 images; one in twelve anything."""
    roll = draw(st.integers(0, 11))
    if roll == 0:
        return draw(st.sampled_from(POINT_TOKENS))
    if roll == 1:
        return draw(st.floats(width=32).map(lambda v: f"{v:g}"))
    if roll < 6:
        return str(draw(st.integers(-1, 9)))
    return f"{draw(st.floats(-0.5, 8.5)):.3f}"


@st.composite
def _points(draw, count: int) -> str:
    """Mostly `count` well-formed points (of any numbers), sometimes a malformed spec."""
    if draw(st.integers(0, 4)) == 0:
        count = draw(st.integers(0, 3))
    points = []
    for _ in range(count):
        n = 2 if draw(st.integers(0, 5)) else draw(st.sampled_from([1, 3]))
        points.append(",".join(draw(_coordinate()) for _ in range(n)))
    return (":" if draw(st.integers(0, 9)) else draw(st.sampled_from([";", " ", "::"]))).join(points)


@st.composite
def pattern_case(draw) -> Case:
    kind = draw(st.sampled_from(["fog", "glow", "ray"] * 4 + ["haze", ""]))
    argv = ["pattern", "add", "{d}/shot.usda", kind]
    if draw(st.integers(0, 9)):
        argv += ["--scene", draw(_points(1 if kind == "ray" else 2))]
    if draw(st.integers(0, 9)):
        argv += ["--target", draw(_points(2))]
    options = {
        "--light": st.sampled_from(["/World/Lamp", "/World/Sun", "/World/Nope", "/World/Box", "World/Lamp", ""]),
        "--rings": st.sampled_from(["1", "4", "2", "3", "0", "-1", "abc", "1e3", "2.5"]),
        "--samples": st.sampled_from(["1", "16", "4", "8", "0", "-3", "x", "100000"]),
        "--weight": st.sampled_from(["1", "0", "0.5", "2", "3.5", "-1", "nan", "inf", "abc", "1e39"]),
        "--name": st.sampled_from(["mine", "other", "p_2", "glow1", "1bad", "a/b", "", "x y", "\u00e9"]),
        "--layer": st.sampled_from(["{d}/patterns.usda", "{d}/patterns.txt", "{d}/no/p.usda", "{d}/shot.usda", "{d}"]),
    }
    for option, values in options.items():
        if draw(st.integers(0, 3)) == 0 or (option == "--light" and kind == "ray" and draw(st.booleans())):
            argv += [option, draw(values)]
    lines = list(LINES)
    if draw(st.integers(0, 3)) == 0:
        lines = draw(mutation(lines))
    layer = next((argv[i + 1] for i, a in enumerate(argv) if a == "--layer" and i + 1 < len(argv)), None)
    listing = ("pattern", "list", "{d}/shot.usda") + (("--layer", layer) if layer else ())
    return Case("pattern", "add", (("shot.usda", "\n".join(lines) + "\n"),), (tuple(argv), listing))


@st.composite
def options_case(draw) -> Case:
    command = draw(st.sampled_from(["render", "render", "inspect", "list"]))
    if command == "render":
        argv = ["render", "{d}/shot.usda"]
        if draw(st.integers(0, 9)):
            argv += ["-o", "{d}/" + draw(st.sampled_from(OUTPUTS))]
        argv += ["--resolution", draw(st.sampled_from(RESOLUTIONS))]   # never the 600-wide default
        argv += ["--steps", draw(st.sampled_from(STEPS))]
        pool = {"--time": TIMES, "--camera": CAMERAS, "--view": VIEWS}
    elif command == "inspect":
        argv = ["inspect", "{d}/shot.usda"]
        pool = {"--time": TIMES, "--camera": CAMERAS}
    else:
        argv = ["pattern", "list", "{d}/shot.usda"]
        pool = {}
    for option, values in pool.items():
        if draw(st.integers(0, 2)) == 0:
            argv += [option, draw(st.sampled_from(values))]
    extras = draw(st.lists(st.sampled_from(["--json", "--no-shadows", "--bogus", "--layer", "{d}/nope.usda",
                                            "{d}/extra.usda", "--", "-o", "--steps", "--layer={d}/shot.usda"]),
                           max_size=2))
    if command != "render":
        extras = [e for e in extras if e != "--no-shadows"]
    return Case("options", command, (("shot.usda", BASE_STAGE),), (tuple(argv + extras),))


def fuzz_cases():
    return st.one_of(usda_case(), usda_case(), usda_case(), attribute_case(), attribute_case(), pattern_case(),
                     options_case())


# -- running a case --------------------------------------------------------------------------------

class _Capture:
    """fd 1 and fd 2 redirected to temporary files (what pxr's C++ prints counts too), and Python's
    sys.stdout and sys.stderr to buffers (under pytest they are not fds 1 and 2)."""

    def __enter__(self):
        sys.stdout.flush()
        sys.stderr.flush()
        self._files = [tempfile.TemporaryFile(), tempfile.TemporaryFile()]
        self._saved = [os.dup(1), os.dup(2)]
        for fd, f in zip((1, 2), self._files):
            os.dup2(f.fileno(), fd)
        self._streams = (sys.stdout, sys.stderr)
        sys.stdout, sys.stderr = self._python = (io.StringIO(), io.StringIO())
        return self

    def __exit__(self, *exc):
        sys.stdout, sys.stderr = self._streams
        texts = []
        for fd, saved, f, python in zip((1, 2), self._saved, self._files, self._python):
            os.dup2(saved, fd)
            os.close(saved)
            f.seek(0)
            texts.append(f.read().decode(errors="replace") + python.getvalue())
            f.close()
        self.out, self.err = texts
        return False


def snapshot(d: pathlib.Path) -> dict[str, str]:
    out = {}
    for path in sorted(d.rglob("*")):
        info = path.lstat()
        rel = str(path.relative_to(d))
        if stat.S_ISREG(info.st_mode):
            out[rel] = hashlib.sha256(path.read_bytes()).hexdigest()
        else:
            out[rel] = f"{stat.S_IFMT(info.st_mode):o}"
    return out


def _target(path: pathlib.Path):
    from usdfog.images import write_image
    y, x = np.mgrid[0:6, 0:8]
    write_image(path, np.stack([x / 8 + 0.1, y / 6 + 0.1, 0.3 + 0 * x], -1).astype(np.float32))


_TARGET_BYTES: bytes | None = None


def run_case(case: Case, root: pathlib.Path) -> list[dict]:
    """Run each argv of `case` in a fresh directory; one result per run."""
    global _TARGET_BYTES
    from usdfog.cli import main

    d = pathlib.Path(tempfile.mkdtemp(dir=root))
    try:
        for name, text in case.files:
            (d / name).write_text(text, errors="surrogateescape")
        if _TARGET_BYTES is None:
            _target(root / "target.png")
            _TARGET_BYTES = (root / "target.png").read_bytes()
        (d / "target.png").write_bytes(_TARGET_BYTES)
        results = []
        for argv in case.argvs:
            argv = [a.replace("{d}", str(d)) for a in argv]
            before = snapshot(d)
            problems = []
            capture = _Capture()
            started = time.perf_counter()
            with capture:
                try:
                    code = main(argv)
                except BaseException as exc:     # noqa: BLE001 - anything escaping main is a bug
                    if isinstance(exc, KeyboardInterrupt):
                        raise
                    code = f"escaped {type(exc).__name__}: {exc}"
            seconds = time.perf_counter() - started
            err, out = capture.err, capture.out
            if code == 1:
                problems.append("exit 1")
            elif code not in DOCUMENTED:
                problems.append(f"undocumented exit {code}")
            if "Traceback" in err:
                problems.append("traceback")
            if code != 0:
                lines = err.strip().splitlines()
                if len(lines) != 1:
                    problems.append(f"{len(lines)} stderr lines")
                elif not lines[0].startswith("usdfog: error: ") and code != 1:
                    problems.append("stderr line does not start 'usdfog: error: '")
                if "--json" in argv and out:     # README: under --json the error is also a JSON object
                    try:
                        obj = json.loads(out)
                        if not isinstance(obj, dict) or obj.get("exit_code") != code or "error" not in obj:
                            problems.append("stdout on failure is not the JSON error object")
                    except ValueError:
                        problems.append("stdout on failure is not the JSON error object")
                elif out:
                    problems.append("stdout on failure")
                after = snapshot(d)
                if after != before:
                    added = sorted(set(after) - set(before))
                    changed = sorted(k for k in before if after.get(k) != before[k])
                    problems.append(f"directory changed (added {added}, changed {changed})")
            results.append({"argv": argv, "code": code, "stderr": err[-2000:], "stdout": out[-500:], "problems": problems,
                            "seconds": round(seconds, 4)})
            if code != 0:
                break      # a follow-up run (pattern list after add) only after a success
        return results
    finally:
        for path in d.rglob("*"):
            if not path.is_symlink():
                path.chmod(0o755 if path.is_dir() else 0o644)
        shutil.rmtree(d, ignore_errors=True)


# -- the driver ------------------------------------------------------------------------------------

@dataclasses.dataclass
class Tally:
    cases: int = 0
    runs: int = 0
    by_code: collections.Counter = dataclasses.field(default_factory=collections.Counter)
    by_kind: collections.Counter = dataclasses.field(default_factory=collections.Counter)
    failures: list = dataclasses.field(default_factory=list)
    examples: dict = dataclasses.field(default_factory=dict)   # "kind command -> code": a few stderr lines
    record: frozenset = frozenset()                            # exit codes whose cases are kept whole
    recorded: list = dataclasses.field(default_factory=list)
    seconds: float = 0.0

    def add(self, case: Case, results: list[dict]):
        self.cases += 1
        for i, r in enumerate(results):
            self.runs += 1
            code = r["code"] if isinstance(r["code"], int) else "escaped"
            self.by_code[code] += 1
            command = case.command if i == 0 else "list"
            key = f"{case.kind} {command} -> {code}"
            self.by_kind[key] += 1
            if code != 0 and len(self.examples.setdefault(key, [])) < 3:
                self.examples[key].append(r["stderr"].strip()[:300])
            if r["problems"]:
                self.failures.append({**case.to_json(), **r})
            elif code in self.record:
                self.recorded.append({**case.to_json(), **r})

    def summary(self) -> dict:
        return {"cases": self.cases, "runs": self.runs, "seconds": round(self.seconds, 1),
                "by_exit_code": {str(k): v for k, v in sorted(self.by_code.items(), key=lambda kv: str(kv[0]))},
                "by_kind_command_code": dict(sorted(self.by_kind.items())),
                "examples": dict(sorted(self.examples.items())),
                "failures": len(self.failures),
                "failure_kinds": dict(collections.Counter(p for f in self.failures for p in f["problems"]))}


def explore(strategy, cases: int, run, *, seed: int | None = None, derandomize: bool = False):
    """`run(value)` for `cases` values that hypothesis draws from `strategy`: generation only (no
    shrinking, no example database), seeded where asked, derandomized for the suite."""
    done = 0

    @settings(max_examples=cases, database=None, deadline=None, derandomize=derandomize, phases=[Phase.generate],
              suppress_health_check=list(HealthCheck))
    @given(value=strategy)
    def each(value):
        nonlocal done
        if done < cases:
            done += 1
            run(value)

    (each if seed is None else hypothesis_seed(seed)(each))()


def fuzz(cases: int, *, seed: int | None = None, derandomize: bool = False, root: pathlib.Path | None = None,
         progress=None, record=()) -> Tally:
    """Generate and run `cases` cases; the tally of what they did (with the cases whose exit code is
    in `record` kept whole)."""
    os.environ.pop("USDFOG_DEBUG", None)
    tally = Tally(record=frozenset(record))
    own_root = root is None
    root = pathlib.Path(tempfile.mkdtemp(prefix="usdfog-fuzz-")) if own_root else root
    started = time.perf_counter()

    def run(case):
        tally.add(case, run_case(case, root))
        if progress and tally.cases % 250 == 0:
            progress(tally)

    try:
        explore(fuzz_cases(), cases, run, seed=seed, derandomize=derandomize)
    finally:
        tally.seconds = time.perf_counter() - started
        if own_root:
            shutil.rmtree(root, ignore_errors=True)
    return tally


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--cases", type=int, default=1000, help="cases to generate (default 1000)")
    parser.add_argument("--seed", type=int, default=None, help="hypothesis seed (default: random)")
    parser.add_argument("--results", type=pathlib.Path,
                        default=pathlib.Path(tempfile.gettempdir()) / "usdfog-fuzz-results",
                        help="where summary.json and failures.jsonl go")
    parser.add_argument("--record", type=int, action="append", default=[], metavar="CODE",
                        help="also keep the cases that exit CODE (repeat), in recorded.jsonl")
    args = parser.parse_args(argv)

    def progress(t: Tally):
        print(f"{t.cases} cases, {t.runs} runs, exits {dict(sorted(t.by_code.items(), key=str))}, "
              f"{len(t.failures)} failures, {time.perf_counter() - start:.0f} s", file=sys.stderr, flush=True)

    start = time.perf_counter()
    tally = fuzz(args.cases, seed=args.seed, progress=progress, record=args.record)
    args.results.mkdir(parents=True, exist_ok=True)
    summary = tally.summary()
    (args.results / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    for name, rows in (("failures.jsonl", tally.failures), ("recorded.jsonl", tally.recorded)):
        with open(args.results / name, "w") as f:
            for row in rows:
                f.write(json.dumps(row) + "\n")
    print(json.dumps({k: summary[k] for k in ("cases", "runs", "seconds", "by_exit_code", "failures", "failure_kinds")},
                     indent=2))
    print(f"details: {args.results / 'summary.json'}; failures: {args.results / 'failures.jsonl'}")
    return 1 if tally.failures else 0


if __name__ == "__main__":
    sys.exit(main())
