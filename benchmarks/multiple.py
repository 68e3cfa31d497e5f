"""Multiple scattering (usdfog/indirect/, `usdfog:scattering multiple`) against path tracers: does the
fast fit give values that a path tracer renders as the target shows, and at what cost?

    python benchmarks/multiple.py [--parts forward,targets,examples,time] [--width 300] [--spp 2048]
                                  [--cache DIR] [--out benchmarks/results/multiple.md]

Mitsuba 3 renders every reference (usdfog.pathtrace: `volpath`, max_depth 64); its `llvm_ad_rgb`
variant is several times faster than the default `scalar_rgb` where drjit finds an LLVM it can use
(Debian's libllvm19: `USDFOG_MITSUBA_VARIANT=llvm_ad_rgb DRJIT_LIBLLVM_PATH=/usr/lib/x86_64-linux-gnu/libLLVM.so.19.1`).
Path-traced targets are kept in --cache between runs.

Parts:
- forward: a fog box lit by a point light above it, optical depth 0.1, 1 and 5 across (Mitsuba, eight
  seeds), and a point light inside unbounded fog at the same depths per 4 units (the exact infinite-
  medium solution: tests/test_indirect.py's), image means of usdfog's render with multiple scattering.
- targets: path-traced targets of known values on four scenes (the three examples' stages, their
  patterns at --width, and a courtyard with a spot and a rect light), fitted from the schema's fallbacks
  (no fog, white lights of intensity 1) for multiple scattering and, beside it, for single scattering
  plus L_m (today's): every determined parameter's error against the truth, the status, and the
  held-out error of the fitted values path traced again (two seeds, their noise taken out in
  quadrature), in 8-bit steps.
- examples: the examples as bundled (their JPEG targets: the thesis' single scattering plus L_m
  looks), the fast fit for multiple scattering and for single scattering, each layer path traced
  (held-out error as above), beside the polish's figures in docs/polish.md.
- time: each example's fit for single scattering and for multiple scattering (the default walk of
  the stencil, and one that runs the optimiser's restarts in every stencil: WALKS), interleaved in this process (the GL context
  warm), the median of --repeats runs each, their evaluations and solves, and what the faster walks
  cost: the fitted values' change and the stencil's error at them in 8-bit steps.
- cells: the grid's cell budget (RenderOptions.indirect_cells) against the forward cases, the street
  example's look path traced at 90x60 (with its surfaces, and with them black), and the solve's time.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import datetime
import json
import os
import pathlib
import platform
import re
import shutil
import statistics
import sys
import tempfile
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
EXAMPLES = ("street_lamps", "foggy_pier", "god_rays")
SEEDS = (2024, 2025)             # the check renders' seeds (targets use TARGET_SEED)
TARGET_SEED = 11


def _load():
    global pathtrace, images, cli_main, read_scene, Renderer, RenderOptions
    from usdfog import images, pathtrace  # noqa: F401
    from usdfog.cli import main as cli_main  # noqa: F401
    from usdfog.render import Renderer, RenderOptions  # noqa: F401
    from usdfog.usd.read import read_scene  # noqa: F401


def cli(*args) -> int:
    return cli_main([str(a) for a in args])


# -- forward ----------------------------------------------------------------------------------------

FORWARD = {"box": ("fog box, lamp above it (Mitsuba, 8 seeds x 2048)", 2.0, (0, 2.4, 0.5)),
           "unbounded": ("unbounded fog, lamp inside (exact)", None, (0, 1.7, 1.5))}
_REFERENCES: dict = {}


def _forward_case(folder: pathlib.Path, kind: str, tau: float, budget: int | None = None):
    """(usdfog with multiple scattering, usdfog single scattering alone, the reference, usdfog's
    seconds): image means of a point light's fog, optical depth tau per 4 units (tests/test_indirect.py)."""
    from test_indirect import _infinite_medium_collided
    from conftest import HEADER, camera_usda, fog_usda, sphere_light_usda
    from usdfog import camera as cam
    from scipy import integrate
    _, half, lamp = FORWARD[kind]
    box = half or (400.0 if tau < 0.5 else 40.0)
    body = camera_usda(translate=(0, 0, 8), focal=50) + sphere_light_usda(
        "Lamp", lamp, 400, extra="bool inputs:normalize = 1") + fog_usda(tau / 4, 0.9, 0.0, (-box,) * 3, (box,) * 3)
    path = folder / "forward.usda"
    path.write_text(HEADER + 'def Xform "World" {\n' + body + "\n}\n")
    scene = read_scene(path)
    scene = dataclasses.replace(scene, medium=scene.medium.with_scattering("multiple"))
    W, H = 32, 22
    options = RenderOptions(tolerance=0.03, **({"indirect_cells": budget} if budget else {}))
    started = time.perf_counter()
    with Renderer(scene, 2 * W, 2 * H, options) as renderer:
        ours = float(renderer.render().reshape(H, 2, W, 2, 3).mean(axis=(1, 3)).mean())
        single = renderer.render(medium=scene.medium.with_scattering("single")).reshape(H, 2, W, 2, 3).mean(axis=(1, 3))
    seconds = time.perf_counter() - started
    if (kind, tau) not in _REFERENCES:
        if half:
            _REFERENCES[kind, tau] = float(np.mean([pathtrace.render(scene, W, H, spp=2048, max_depth=64, seed=s).mean()
                                                    for s in range(8)]))
        else:
            sigma_t, albedo, light = scene.medium.extinction, scene.medium.albedo, scene.lights[0]
            radii = np.geomspace(1e-4, 60 / sigma_t, 300)
            table = np.log(_infinite_medium_collided(radii, sigma_t, albedo))
            ys, xs = np.mgrid[0:H, 0:W]
            origins, directions = cam.primary_rays(scene.camera, W, H, np.stack([xs.ravel(), ys.ravel()], 1) + 0.5)
            exact = []
            for o, d in zip(origins, directions):
                b = np.dot(light.position - o, d)
                h = np.linalg.norm(o + b * d - light.position)
                theta = np.linspace(np.arctan(-b / h), np.arctan((30 / sigma_t - b) / h), 4001)
                t = b + h * np.tan(theta)
                G = np.exp(np.interp(np.log(np.hypot(h, t - b)), np.log(radii), table))
                exact.append(integrate.trapezoid(np.exp(-sigma_t * t) * G * h / np.cos(theta) ** 2, theta))
            _REFERENCES[kind, tau] = float(single.mean() + albedo * sigma_t * light.radiant_intensity[0] * np.mean(exact))
    return ours, float(single.mean()), _REFERENCES[kind, tau], seconds


def forward(folder: pathlib.Path) -> list[str]:
    rows = ["| case | optical depth | usdfog, multiple | reference | difference | single scattering alone | seconds (usdfog) |",
            "|---|---:|---:|---:|---:|---:|---:|"]
    for kind, (label, _, _) in FORWARD.items():
        for tau in (0.1, 1.0, 5.0):
            ours, single, reference, seconds = _forward_case(folder, kind, tau)
            rows.append(f"| {label} | {tau:g} | {ours:.5f} | {reference:.5f} | {ours / reference - 1:+.2%} | "
                        f"{single / reference - 1:+.1%} | {seconds:.2f} |")
            print(rows[-1], file=sys.stderr, flush=True)
    return rows


# -- the grid's size: time against accuracy -----------------------------------------------------------

CELLS = (1500, 3000, 6000, 12000, 24000)


def cells(folder: pathlib.Path, spp: int) -> list[str]:
    """usdfog's render with multiple scattering at each grid budget against the references: the
    unbounded lamp at optical depth 1 (exact), the box at 5 (Mitsuba), the street example's look
    (Mitsuba, 90x60, with its surfaces and with them black): image means and the worst 10x10 block."""
    from usdfog.scene import Material
    rows = ["| cells | grid (street) | unbounded, depth 1 | box, depth 5 | street: mean, worst block | street, black surfaces: mean, worst block | street: solve s |",
            "|---:|---|---:|---:|---|---|---:|"]
    references = {}
    example = ROOT / "examples" / "street_lamps"
    look = folder / "street_look.usda"
    look.write_text(re.sub(r"float usdfog:ambient = [0-9.eE+-]+", "float usdfog:ambient = 0",
                           (example / "look.usda").read_text()))
    street = read_scene(example / "street_lamps.usda", layers=[look])
    street = dataclasses.replace(street, medium=street.medium.with_scattering("multiple"))
    black = Material("", (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 1.0, "default")
    dark = dataclasses.replace(street, meshes=tuple(dataclasses.replace(m, material=black) for m in street.meshes))
    W, H = 90, 60
    for label, scene in (("full", street), ("black", dark)):
        cache = folder / f"street_{label}_{spp}.npy"
        if not cache.exists():
            np.save(cache, pathtrace.render(scene, W, H, spp=spp, max_depth=64, seed=21))
        references[label] = np.load(cache)
    blocks = lambda a: a.reshape(H // 10, 10, W // 10, 10, 3).mean(axis=(1, 3))
    for budget in CELLS:
        options = RenderOptions(tolerance=0.03, indirect_cells=budget)
        figures = []
        for scene, reference in ((street, references["full"]), (dark, references["black"])):
            with Renderer(scene, 4 * W, 4 * H, options) as renderer:
                started = time.perf_counter()
                indirect = renderer.indirect(scene.medium.extinction)
                indirect.solve(scene.medium.extinction, scene.medium.albedo)
                seconds = time.perf_counter() - started
                image = renderer.render().reshape(H, 4, W, 4, 3).mean(axis=(1, 3))
                grid = indirect.grid.describe()
            ratio = blocks(image)[..., 1] / blocks(reference)[..., 1] - 1
            figures.append((f"{image.mean() / reference.mean() - 1:+.1%}, {np.abs(ratio).max():.0%}", seconds, grid))
        unbounded, box = (ours / reference - 1 for ours, _, reference, _ in
                           (_forward_case(folder, "unbounded", 1.0, budget), _forward_case(folder, "box", 5.0, budget)))
        rows.append(f"| {budget} | {figures[0][2]} | {unbounded:+.2%} | {box:+.2%} | {figures[0][0]} | {figures[1][0]} | {figures[0][1]:.2f} |")
        print(rows[-1], file=sys.stderr, flush=True)
    return rows


# -- path-traced targets of known values ---------------------------------------------------------------

COURTYARD = '''
    def Camera "Camera" {
        float focalLength = 18
        float horizontalAperture = 36
        float verticalAperture = 24
        float2 clippingRange = (0.05, 500)
        double3 xformOp:translate = (0, 1.6, 8)
        float3 xformOp:rotateXYZ = (-6, 0, 0)
        uniform token[] xformOpOrder = ["xformOp:translate", "xformOp:rotateXYZ"]
    }
    def Xform "Lights" {
        def SphereLight "Spot" (prepend apiSchemas = ["ShapingAPI"]) {
            float inputs:intensity = 3000
            float inputs:radius = 0.05
            bool inputs:normalize = 1
            color3f inputs:color = (1, 0.8, 0.6)
            float inputs:shaping:cone:angle = 35
            float inputs:shaping:cone:softness = 0.3
            double3 xformOp:translate = (-2.5, 4.5, -2)
            float3 xformOp:rotateXYZ = (-80, -15, 0)
            uniform token[] xformOpOrder = ["xformOp:translate", "xformOp:rotateXYZ"]
        }
        def RectLight "Panel" {
            float inputs:intensity = 40
            float inputs:width = 2
            float inputs:height = 1
            color3f inputs:color = (0.6, 0.8, 1)
            double3 xformOp:translate = (3, 3.5, -3)
            float3 xformOp:rotateXYZ = (-90, 0, 0)
            uniform token[] xformOpOrder = ["xformOp:translate", "xformOp:rotateXYZ"]
        }
    }
    def Mesh "Ground" {
        int[] faceVertexCounts = [4]
        int[] faceVertexIndices = [0, 1, 2, 3]
        point3f[] points = [(-12, 0, -12), (12, 0, -12), (12, 0, 12), (-12, 0, 12)]
        color3f[] primvars:displayColor = [(0.35, 0.33, 0.3)]
    }
    def Cube "Wall" {
        double size = 1
        double3 xformOp:translate = (0, 4, -7)
        double3 xformOp:scale = (20, 8, 0.4)
        uniform token[] xformOpOrder = ["xformOp:translate", "xformOp:scale"]
        color3f[] primvars:displayColor = [(0.5, 0.45, 0.4)]
    }
    def Cube "Crate" {
        double size = 1
        double3 xformOp:translate = (-1, 0.6, -2)
        double3 xformOp:scale = (1.2, 1.2, 1.2)
        uniform token[] xformOpOrder = ["xformOp:translate", "xformOp:scale"]
        color3f[] primvars:displayColor = [(0.6, 0.3, 0.15)]
    }
    def Volume "Fog" (prepend apiSchemas = ["FogMediumAPI"]) {
        float usdfog:extinction = 0.12
        float usdfog:albedo = 0.8
        float usdfog:ambient = 0
        float3[] extent = [(-12, 0, -12), (12, 9, 12)]
    }
'''


def _scale_patterns(text: str, factor: float, target: str) -> str:
    def scale(match):
        values = ", ".join(f"{float(v) * factor:g}" for v in match.group(2).split(","))
        return f"float2 {match.group(1)} = ({values})"
    text = re.sub(r"float2 (usdfog:pattern:[a-z:]+) = \(([^)]*)\)", scale, text)
    text = re.sub(r"uniform int2 usdfog:fit:sceneResolution = \([^)]*\)", "", text)
    return re.sub(r"asset usdfog:fit:target = @[^@]*@", f"asset usdfog:fit:target = @./{target}@", text)


def _fallbacks(scene) -> str:
    """A layer that puts the fog and the lights at the schema's fallbacks (what a user leaves)."""
    tree: dict = {}
    def put(path: str, lines: list[str]):
        node = tree
        for name in path.strip("/").split("/"):
            node = node.setdefault(name, {})
        node[None] = lines
    put(scene.medium.path, ["float usdfog:extinction = 0", "float usdfog:albedo = 1", "float usdfog:ambient = 0"])
    for light in scene.lights:
        put(light.path, ["float inputs:intensity = 1", "color3f inputs:color = (1, 1, 1)"])

    def emit(node: dict, depth: int) -> list[str]:
        pad = "    " * depth
        out = [pad + line for line in node.get(None, [])]
        for name, child in node.items():
            if name is not None:
                out += [f'{pad}over "{name}"', pad + "{"] + emit(child, depth + 1) + [pad + "}"]
        return out
    return "#usda 1.0\n\n" + "\n".join(emit(tree, 0)) + "\n"


def build_case(name: str, folder: pathlib.Path, width: int) -> tuple[pathlib.Path, pathlib.Path, pathlib.Path]:
    """(stage, patterns layer, truth layer) of a case in `folder`, patterns at `width`."""
    from conftest import HEADER
    folder.mkdir(parents=True, exist_ok=True)
    if name == "courtyard":
        stage = folder / "courtyard.usda"
        stage.write_text(HEADER + 'def Xform "World" {\n' + COURTYARD + "\n}\n")
        truth = folder / "truth.usda"
        truth.write_text("#usda 1.0\n")
        patterns = folder / "fit.usda"
        if not patterns.exists():
            scene = read_scene(stage)
            from usdfog import camera as cam
            height = round(width / scene.camera.aperture_aspect)
            cli("pattern", "settings", stage, "--layer", patterns, "--scene-resolution", f"{width}x{height}")
            spot = cam.project(scene.camera, width, height, scene.lights[0].position[None])[0][0]
            panel = cam.project(scene.camera, width, height, scene.lights[1].position[None])[0][0]
            s = width / 300
            for args in (["ray", "--light", "/World/Lights/Spot", "--scene", f"{spot[0] + 10 * s:.1f},{height - 20 * s:.1f}",
                          "--target", f"{spot[0]:.1f},{spot[1]:.1f}:{spot[0] + 10 * s:.1f},{height - 20 * s:.1f}"],
                         ["glow", "--scene", f"{panel[0]:.1f},{panel[1]:.1f}:{panel[0] + 25 * s:.1f},{panel[1]:.1f}"],
                         ["fog", "--scene", f"{width / 2:.1f},{height - 2:.1f}:{width / 2:.1f},{height * 0.55:.1f}"],
                         ["fog", "--scene", f"{4 * s:.1f},{12 * s:.1f}:{width - 4 * s:.1f},{12 * s:.1f}"]):
                kind, rest = args[0], args[1:]
                if kind != "ray":
                    rest = rest + ["--target", rest[1]]
                code = cli("pattern", "add", stage, kind, *rest, "--samples", "24", "--layer", patterns)
                assert code == 0, args
        return stage, patterns, truth
    example = ROOT / "examples" / name
    stage = folder / f"{name}.usda"
    shutil.copyfile(example / f"{name}.usda", stage)
    factor = width / 600
    patterns = folder / "fit.usda"
    patterns.write_text(_scale_patterns((example / "fit.usda").read_text(), factor, "target.exr"))
    truth = folder / "truth.usda"
    truth.write_text(re.sub(r"float usdfog:ambient = [0-9.eE+-]+", "float usdfog:ambient = 0",
                            (example / "look.usda").read_text()))
    return stage, patterns, truth


def _held_out(stage, layers, target_path: pathlib.Path, width: int, spp: int) -> tuple[float, float]:
    """The fitted values' path-traced held-out error against the target (display RMS x 255 on the
    pixels 8 px from every sample, fitted-side): (noise-corrected, the two renders' noise)."""
    from usdfog.fit.polish import HeldOut
    from usdfog.fit.problem import Problem
    from usdfog.images import display_encode, read_target
    from usdfog.usd.read import read_fit_settings, read_stage
    from usdfog.usd.stage import open_stage
    composed = open_stage(stage, layers)
    settings = read_fit_settings(composed)
    target = read_target(target_path)
    problem = Problem(read_stage(composed), settings, target)
    W, H = problem.size
    height = round(H * width / W)
    held = HeldOut(problem, width, height)
    scene = read_scene(stage, layers=layers)
    a, b = (pathtrace.render(scene, width, height, spp=spp, max_depth=64, seed=s) for s in SEEDS)
    mask, reference = held.mask, held.target[held.mask]
    plain = float(np.sqrt(np.mean((display_encode((a + b) / 2)[mask] - reference) ** 2)))
    noise = float(np.sqrt(np.mean((display_encode(a) - display_encode(b))[mask] ** 2))) / 2
    return 255 * float(np.sqrt(max(plain ** 2 - noise ** 2, 0.0))), 255 * noise


def _errors(stage, fitted_layer, truth_layer, result) -> dict[str, float]:
    """Relative errors of the determined fog values and every fitted light's emission (its largest channel, signed)."""
    fitted, truth = read_scene(stage, layers=[fitted_layer]), read_scene(stage, layers=[truth_layer])
    out = {}
    undetermined = result.get("undetermined", {})
    for name, f, t in (("extinction", fitted.medium.extinction, truth.medium.extinction),
                       ("albedo", fitted.medium.albedo, truth.medium.albedo)):
        if not any(k.endswith(name) for k in undetermined):
            out[name] = f / t - 1
    for fl, tl in zip(fitted.lights, truth.lights):
        if not any(k.startswith(fl.path + ".emission") for k in undetermined):
            ratio = np.asarray(fl.emission) / np.asarray(tl.emission) - 1
            out[fl.path.rsplit("/", 1)[-1]] = float(ratio[np.argmax(np.abs(ratio))])    # signed
    return out


def targets(folder: pathlib.Path, width: int, spp: int, names, models=("multiple", "single")) -> list[str]:
    rows = ["| scene | model | status | largest parameter error (which; its reported 1-sigma) | every determined parameter's error (its 1-sigma) | held-out error (/255, noise) | fit s |",
            "|---|---|---|---|---|---:|---:|"]
    for name in names:
        case = folder / name
        stage, patterns, truth = build_case(name, case, width)
        target = case / "target.exr"
        composed = read_scene(stage, layers=[patterns, truth])
        from usdfog import camera as cam
        size = cam.default_resolution(composed.camera, width)
        if not target.exists():
            started = time.perf_counter()
            image = pathtrace.render(composed, size[0], size[1], spp=spp, max_depth=64, seed=TARGET_SEED)
            images.write_image(target, image)
            print(f"{name}: target {time.perf_counter() - started:.0f} s", file=sys.stderr, flush=True)
        cli("pattern", "settings", stage, "--layer", patterns, "--target-image", target,
            "--scene-resolution", f"{size[0]}x{size[1]}")
        start = case / "fallbacks.usda"
        start.write_text(_fallbacks(read_scene(stage)))
        for model in models:
            out = case / f"fit_{model}.usda"
            started = time.perf_counter()
            from usdfog.job import job_from_fields, run_fit
            summary = run_fit(job_from_fields(dict(stage=stage, layers=[start, patterns], out=out, scattering=model)))
            seconds = time.perf_counter() - started
            result = summary.to_json()
            errors = _errors(stage, out, truth, result)
            worst = max(errors.items(), key=lambda kv: abs(kv[1]))
            sigmas = {k: max((u["relative"] for n, u in result.get("uncertainty", {}).items() if k in n), default=0.0)
                      for k in errors}
            error, noise = _held_out(stage, [out, start, patterns], target, width, spp // 2)
            every = ", ".join(f"{k} {v:+.1%} ({sigmas[k]:.1%})" for k, v in errors.items())
            rows.append(f"| {name} | {model} | {result['status']} | {abs(worst[1]):.1%} ({worst[0]}; {sigmas[worst[0]]:.1%}) | "
                        f"{every} | "
                        f"{error:.1f} ({noise:.1f}) | {seconds:.1f} |")
            print(rows[-1], file=sys.stderr, flush=True)
    return rows


# -- the examples as bundled ---------------------------------------------------------------------------

POLISH = {"street_lamps": 8.4, "foggy_pier": 7.7, "god_rays": 24.2}    # docs/polish.md, held-out, 300x200


def examples(folder: pathlib.Path, width: int, spp: int) -> list[str]:
    rows = ["| example | model | status | path-traced held-out error (/255, noise) | fit s | the polish (docs/polish.md) |",
            "|---|---|---|---:|---:|---:|"]
    from usdfog.job import job_from_fields, run_fit
    for name in EXAMPLES:
        example = ROOT / "examples" / name
        stage, patterns = example / f"{name}.usda", example / "fit.usda"
        for model in ("single", "multiple"):
            out = folder / f"{name}.{model}.usda"
            started = time.perf_counter()
            summary = run_fit(job_from_fields(dict(stage=stage, layers=[patterns], out=out, scattering=model)))
            seconds = time.perf_counter() - started
            error, noise = _held_out(stage, [out, patterns], example / "target.jpg", width, spp)
            rows.append(f"| {name} | {model} | {summary.status} | {error:.1f} ({noise:.1f}) | {seconds:.1f} | {POLISH[name]} |")
            print(rows[-1], file=sys.stderr, flush=True)
    return rows


# -- time ----------------------------------------------------------------------------------------------

# The multiple-scattering fit's ways of walking its stencil, measured side by side (fit/solve.py
# RESTART_MOVING, indirect/stencil.py SIGMA_STEP): the default (one coarse run of the optimiser in a
# stencil that may yet move), and stop 33's (the restarts in every stencil: the values to compare with).
# A stencil twice as wide (SIGMA_STEP 0.5) was measured at stop 34 and not taken (results/multiple.md).
WALKS = {"multiple, restarts in every stencil": (True, 0.25), "multiple": (False, 0.25)}


def _walk(restart: bool, step: float):
    from usdfog.fit import solve
    from usdfog.indirect import stencil

    @contextlib.contextmanager
    def walking():
        kept = solve.RESTART_MOVING, stencil.SIGMA_STEP
        solve.RESTART_MOVING, stencil.SIGMA_STEP = restart, step
        try:
            yield
        finally:
            solve.RESTART_MOVING, stencil.SIGMA_STEP = kept
    return walking()


def _term_error(seen: dict, out: pathlib.Path, stage: pathlib.Path) -> tuple[float, float]:
    """The fit's last stencil at its fitted values against a solve there (Receivers.at): the samples'
    pixels' display values, whole radiance, max and RMS difference in 8-bit steps."""
    from usdfog.images import display_encode
    evaluator, stencil = seen["evaluator"], seen["stencil"]
    scene = read_scene(stage, layers=[out])
    medium, lights = scene.medium.with_scattering("multiple"), scene.lights
    receivers = evaluator._receivers[1]
    intensity = np.array([l.radiant_intensity for l in lights]).reshape(-1, 3)
    evaluator.trials.stencil = stencil
    ours = evaluator.trials.radiance(medium, lights)
    exact = ours + np.einsum("plc,lc->pc", receivers.at(medium.extinction, medium.albedo)
                             - stencil(medium.extinction, medium.albedo, False), intensity)
    colour = evaluator.problem.colour_choice
    d = 255 * (display_encode(ours, colour) - display_encode(exact, colour))
    return float(np.abs(d).max()), float(np.sqrt(np.mean(d ** 2)))


def fit_time(folder: pathlib.Path, repeats: int) -> list[str]:
    """Each example's fit with the single-scattering model (the thesis' L_m) and with the multiple-
    scattering one in each of WALKS, interleaved in this process (the GL context warm; a first round
    discarded as a warm-up): every run's wall seconds (and CPU seconds, which other programs on the
    machine inflate less), evaluations and solves; for the multiple fits of the last round the
    fitted values against the restarts-everywhere walk's, and the last stencil's error at them (_term_error)."""
    from usdfog.fit.evaluator import Evaluator
    from usdfog.job import job_from_fields, run_fit
    rows = ["| example | model | wall s, median (runs) | CPU s, median | evaluations | solves | x single (wall, CPU) | "
            "largest change of a fitted value from the restarts-everywhere walk | stencil against a solve at the values: max, RMS (8-bit steps) |",
            "|---|---|---|---:|---:|---:|---|---|---|"]
    original = Evaluator.stencil
    seen: dict = {}

    def stencil(self, sigma_t, rho):
        seen["evaluator"], seen["stencil"] = self, original(self, sigma_t, rho)
        return seen["stencil"]
    Evaluator.stencil = stencil
    try:
        for name in EXAMPLES:
            example = ROOT / "examples" / name
            stage, patterns = example / f"{name}.usda", example / "fit.usda"
            models = {"single": None, **WALKS}
            runs = {m: [] for m in models}
            accuracy = {}
            for round_ in range(repeats + 1):           # the first discarded (warm-up)
                for model, walk in models.items():
                    out = folder / f"t_{name}_{len(runs[model])}_{list(models).index(model)}.usda"
                    seen.clear()
                    cpu = time.process_time()
                    with _walk(*walk) if walk else contextlib.nullcontext():
                        summary = run_fit(job_from_fields(dict(stage=stage, layers=[patterns], out=out,
                                                               scattering="single" if walk is None else "multiple")))
                    cpu = time.process_time() - cpu
                    runs[model].append((summary.seconds, cpu, summary.evaluations,
                                        (summary.model.scattering or {}).get("solves", 0)))
                    if round_ == repeats and walk is not None:
                        accuracy[model] = (summary.parameters, _term_error(seen, out, stage))
            single = runs["single"][1:]
            base = accuracy["multiple, restarts in every stencil"][0]
            for model, kept in runs.items():
                kept = kept[1:]
                wall, cpu = statistics.median(k[0] for k in kept), statistics.median(k[1] for k in kept)
                ratio = (f"{wall / statistics.median(k[0] for k in single):.2f}x, "
                         f"{cpu / statistics.median(k[1] for k in single):.2f}x")
                change = term = "–"
                if model in accuracy:
                    values, (worst, rms) = accuracy[model]
                    diffs = {k: abs(v / base[k] - 1) for k, v in values.items() if isinstance(v, float) and base.get(k)}
                    which = max(diffs, key=diffs.get)
                    change, term = f"{diffs[which]:.3%} ({which.rsplit('/', 1)[-1]})", f"{worst:.3f}, {rms:.3f}"
                rows.append(f"| {name} | {model} | {wall:.2f} ({', '.join(f'{k[0]:.2f}' for k in kept)}) | {cpu:.2f} | "
                            f"{'/'.join(sorted({str(k[2]) for k in kept}))} | {'/'.join(sorted({str(k[3]) for k in kept}))} | "
                            f"{ratio} | {change} | {term} |")
                print(rows[-1], file=sys.stderr, flush=True)
    finally:
        Evaluator.stencil = original
    return rows


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--parts", default="forward,targets,examples,time,cells")
    parser.add_argument("--width", type=int, default=300)
    parser.add_argument("--spp", type=int, default=2048)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--scenes", default="street_lamps,foggy_pier,god_rays,courtyard")
    parser.add_argument("--models", default="multiple,single", help="the targets' fits, in turn")
    parser.add_argument("--cache", type=pathlib.Path, default=pathlib.Path(tempfile.gettempdir()) / "usdfog-multiple")
    parser.add_argument("--out", type=pathlib.Path, default=ROOT / "benchmarks" / "results" / "multiple.md")
    args = parser.parse_args(argv)
    _load()
    from usdfog import gl
    gl.default_context()
    args.cache.mkdir(parents=True, exist_ok=True)
    parts = args.parts.split(",")
    started, loads = time.perf_counter(), [os.getloadavg()[0]]
    sections = [f"# Multiple scattering against path tracers\n",
                f"`python benchmarks/multiple.py --parts {args.parts} --width {args.width} --spp {args.spp}` "
                f"({datetime.datetime.now(datetime.timezone.utc):%Y-%m-%d %H:%M} UTC; {platform.machine()}, "
                f"{os.cpu_count()} CPUs; Mitsuba variant {os.environ.get('USDFOG_MITSUBA_VARIANT') or 'scalar_rgb'}).\n"]
    if "forward" in parts:
        sections += ["## Forward: image means\n"] + forward(args.cache) + [""]
    if "targets" in parts:
        sections += ["## Path-traced targets of known values, fitted from the schema's fallbacks\n"]
        sections += targets(args.cache / "targets", args.width, args.spp, args.scenes.split(","),
                            args.models.split(",")) + [""]
    if "examples" in parts:
        sections += ["## The examples as bundled (targets: single scattering plus L_m looks)\n"]
        sections += examples(args.cache, args.width, args.spp // 4) + [""]
    if "time" in parts:
        sections += ["## Fit time\n"] + fit_time(args.cache, args.repeats) + [""]
    if "cells" in parts:
        sections += ["## The grid's size: time against accuracy\n"] + cells(args.cache, args.spp) + [""]
    loads.append(os.getloadavg()[0])
    sections.append(f"Total {time.perf_counter() - started:.0f} s; load average (1 min) {loads[0]:.1f} at the start, "
                    f"{loads[1]:.1f} at the end (2 CPUs: above ~2 other programs inflated the times).")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text("\n".join(sections) + "\n")
    print("\n".join(sections))
    return 0


if __name__ == "__main__":
    sys.exit(main())
