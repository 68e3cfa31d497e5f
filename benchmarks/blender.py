"""The fitted look in Blender 5.0 (Cycles on the CPU) against usdfog's own render.

    python benchmarks/blender.py [--out benchmarks/results/blender.md] [--size 300x200] [--samples 256]

For each example: the fast fit of its stage to its own target (`usdfog fit STAGE --layer fit.usda`,
the bundled set-up), then

- Blender's own USD importer (`bpy.ops.wm.usd_import`, its defaults) on a shot that sublayers the fit
  layer over the stage, rendered by Cycles (48x32, 64 samples, the importer's bounces, view
  Standard, three seeds) with the fog box and without it: the box must render as nothing (issue 23:
  "no opaque box"); and, as controls, the box exactly on the Volume's extent (no BOX_MARGIN) and the
  box as a Cube gprim (the writer before issue 23);
- `usdfog blender STAGE --layer FIT -o SHOT.blend` rendered by Cycles as saved (single scattering,
  L_m as emission on view rays), with its box pixel filter and with pixel centres (as usdfog samples),
  against `usdfog render` at the same size, display-referred (8 bit, sRGB): the image mean's relative
  difference and the mean absolute error in 8-bit steps;
- the same without the glossy lobes (every material's ks set to 0, on the Scene records, both
  renderers): how much of the difference is usdfog's Phong lobe against Cycles' GGX.

Wall-clock seconds are on this machine's 2 CPU cores shared with other jobs: read them as rough.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import platform
import subprocess
import sys
import tempfile
import time

import numpy as np
import OpenImageIO as oiio

from usdfog import aovs, blender
from usdfog.images import write_image
from usdfog.render import Renderer
from usdfog.usd.read import read_scene

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
from test_blender import IMPORT, importer_shots  # noqa: E402

EXAMPLES = ("street_lamps", "foggy_pier", "god_rays")
IMPORT_SEEDS = (0, 1, 2)
IMPORT_SAMPLES = 64


def _usdfog(*args):
    done = subprocess.run([sys.executable, "-m", "usdfog", *map(str, args)], capture_output=True, text=True, cwd=ROOT)
    if done.returncode:
        raise SystemExit(f"usdfog {' '.join(map(str, args))}: {done.stderr.strip()}")
    return done.stdout


def _pixels(path) -> np.ndarray:
    return oiio.ImageBuf(str(path)).get_pixels(oiio.UINT8)[..., :3].astype(np.float64)


def _compare(a, b) -> tuple[float, float]:
    return a.mean() / b.mean() - 1.0, float(np.abs(a - b).mean())


def _no_gloss(scene):
    return dataclasses.replace(scene, meshes=tuple(
        dataclasses.replace(m, material=dataclasses.replace(m.material, ks=(0.0, 0.0, 0.0))) for m in scene.meshes))


def run(size: tuple[int, int], samples: int) -> list[dict]:
    rows = []
    w, h = size
    with tempfile.TemporaryDirectory(prefix="usdfog-blender-bench-") as folder:
        folder = pathlib.Path(folder)
        for example in EXAMPLES:
            stage = ROOT / "examples" / example / f"{example}.usda"
            layer = folder / f"{example}.fogfit.usda"
            started = time.perf_counter()
            fit = json.loads(_usdfog("fit", stage, "--layer", stage.with_name("fit.usda"), "--out", layer, "--json"))
            fit_seconds = time.perf_counter() - started
            # Blender's importer on the fit layer over the stage: the box as written, as a Cube gprim
            # (the old writer), exactly on the extent (no margin); the importer's bounces, three seeds.
            shots = importer_shots(folder, stage, layer.read_text(), read_scene(stage, layers=[layer]).medium,
                                   prefix=f"{example}.")
            imported = {n: [] for n in ("fit", "none", "cube", "exact")}
            for seed in IMPORT_SEEDS:
                images = folder / f"{example}.{seed}"
                images.mkdir()
                done = subprocess.run([blender.python(), "-c", IMPORT, str(images), "default", str(IMPORT_SAMPLES), str(seed),
                                       *shots], capture_output=True, text=True)
                if done.returncode:
                    raise SystemExit(f"{example}: the importer script failed: {done.stderr[-2000:]}")
                for n in imported:
                    imported[n].append(_pixels(images / f"{n}.png").mean())
            # usdfog blender, rendered as saved.
            blend = folder / f"{example}.blend"
            started = time.perf_counter()
            _usdfog("blender", stage, "--layer", layer, "-o", blend)
            build_seconds = time.perf_counter() - started
            reference = folder / f"{example}.usdfog.png"
            _usdfog("render", stage, "--layer", layer, "-o", reference, "--resolution", f"{w}x{h}")
            ref = _pixels(reference)
            found = {}
            for name, width in (("box", None), ("centres", 0.01)):
                out = folder / f"{example}.{name}.png"
                started = time.perf_counter()
                blender.render_blend(blend, out, width=w, height=h, samples=samples, filter_width=width)
                found[name] = (*_compare(_pixels(out), ref), time.perf_counter() - started)
            # Without the glossy lobes, both renderers, pixel centres.
            scene = _no_gloss(read_scene(stage, layers=[layer]))
            out = folder / f"{example}.nogloss.png"
            blender.render(scene, blender.settings("single", w, h, samples=samples, adaptive_threshold=0,
                                                   filter_width=0.01), out)
            with Renderer(scene, w, h, aovs.render_options()) as renderer:     # as `usdfog render` renders
                write_image(folder / f"{example}.nogloss.usdfog.png", aovs.render_frame(renderer).image)
            nogloss = _compare(_pixels(out), _pixels(folder / f"{example}.nogloss.usdfog.png"))
            rows.append(dict(example=example, status=fit["status"], fit_seconds=fit_seconds, imported=imported,
                             build_seconds=build_seconds, box=found["box"], centres=found["centres"], nogloss=nogloss))
            print(json.dumps(rows[-1]), flush=True)
    return rows


def report(rows: list[dict], size, samples) -> str:
    w, h = size
    lines = [
        "# The fitted look in Blender (Cycles) against usdfog",
        "",
        f"`python benchmarks/blender.py --size {w}x{h} --samples {samples}` on {platform.node()} "
        f"({platform.machine()}, Python {platform.python_version()}; Blender's bpy 5.0, Cycles on the CPU). "
        "The module docstring says what each column is.",
        "",
        f"## Blender's USD importer on the fit layer (image mean of a 48x32 Cycles render, 0-255, the importer's "
        f"bounces, {IMPORT_SAMPLES} samples; each seed {', '.join(map(str, IMPORT_SEEDS))} and their mean)",
        "",
        "| example | with the fog box | without it | change (mean of seeds) | box exactly on the extent | "
        "box as a Cube gprim (the old writer) |",
        "|---|---|---|---:|---:|---:|",
    ]
    for r in rows:
        i = {k: np.array(v) for k, v in r["imported"].items()}
        change = lambda k: 100 * (i[k].mean() / i["none"].mean() - 1)
        fmt = lambda v: " / ".join(f"{x:.2f}" for x in v)
        lines.append(f"| {r['example']} | {fmt(i['fit'])} | {fmt(i['none'])} | {change('fit'):+.2f}% | "
                     f"{i['exact'].mean():.2f} ({change('exact'):+.1f}%) | {i['cube'].mean():.2f} ({change('cube'):+.1f}%) |")
    lines += [
        "",
        f"## `usdfog blender` rendered by Cycles against `usdfog render`, {w}x{h}, {samples} samples (display, 8 bit)",
        "",
        "| example | fit | image mean, box filter | MAE, box filter | image mean, pixel centres | MAE, pixel centres | "
        "without glossy lobes: mean, MAE | Cycles render s |",
        "|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        (bm, be, bs), (cm, ce, cs), (nm, ne) = r["box"], r["centres"], r["nogloss"]
        lines.append(f"| {r['example']} | {r['status']}, {r['fit_seconds']:.0f} s | {100 * bm:+.2f}% | {be:.2f}/255 | "
                     f"{100 * cm:+.2f}% | {ce:.2f}/255 | {100 * nm:+.2f}%, {ne:.2f}/255 | {cs:.1f} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=pathlib.Path, default=ROOT / "benchmarks/results/blender.md")
    parser.add_argument("--size", default="300x200")
    parser.add_argument("--samples", type=int, default=256)
    args = parser.parse_args(argv)
    size = tuple(int(v) for v in args.size.split("x"))
    text = report(run(size, args.samples), size, args.samples)
    args.out.write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
