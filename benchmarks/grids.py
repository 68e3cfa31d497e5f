"""Density grids (issue 24 point 2): fits of the grid's scale from the schema fallbacks, render times
against uniform fog, and the forward render against Mitsuba's heterogeneous medium.

    python benchmarks/grids.py [--scales 0.5,1.6,4] [--spp 1024] [--out FILE.md]

Needs the Blender extra (its OpenVDB module reads and writes the grids: $USDFOG_BLENDER_PYTHON) and
Mitsuba 3. The scene is tests/test_grids.py's: a 24^3 grid over a 12 x 10 x 12 box, a lamp in it, a
lit ground; the density the Gaussian blob on a floor (its grid) or the multilinear ramp.

1. Fits (`usdfog fit`'s defaults, 96x64, 48 steps) of targets rendered at each scale in --scales with
   albedo 0.7, L_m 0.03 and the lamp recoloured, from the fallbacks (scale 1, albedo 1, L_m 0, a white
   lamp): each value's relative error, evaluations and seconds, and what the fit names undetermined
   (held at the stage's value; the values determined only given it are off by what that costs).
2. Render time at 96x64: the grid against uniform fog of the grid's mean density, the fits' march
   (48 steps) and the frame at the default tolerance, each the median of 3 in turn.
3. The ramp grid against Mitsuba (two seeds of --spp, single scattering, no L_m) at 48x32, usdfog
   4x supersampled: the channel means' relative difference and the largest per-pixel difference in
   8-bit display steps.
"""

from __future__ import annotations

import argparse
import dataclasses
import pathlib
import statistics
import sys
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))


def _stage(folder: pathlib.Path, density) -> pathlib.Path:
    import conftest
    import test_grids as g
    vdb = g.write_blob(folder / "cloud.vdb", density=density)
    path = folder / "grid.usda"
    path.write_text(conftest.HEADER + 'def Xform "World" {\n' + g._body(vdb) + "\n}\n")
    return path


def fits(scales, lines):
    import contextlib
    import json
    import test_grids as g
    from fitting import Capture, run
    from usdfog.usd.read import read_scene
    lines += ["## Fits from the fallbacks", "",
              "| scale | scale error | albedo error | L_m error | worst lamp channel | evaluations | seconds | status | undetermined (held) |",
              "|---|---|---|---|---|---|---|---|---|"]
    for scale in scales:
        with tempfile.TemporaryDirectory() as tmp:
            folder = pathlib.Path(tmp)
            stage = _stage(folder, g.blob)
            text = stage.read_text()
            for line in ("float usdfog:albedo = 0.8", "float usdfog:ambient = 0.04", "float usdfog:density:scale = 2.0"):
                assert line in text, line
                text = text.replace(line, "")       # the schema's fallbacks
            stage.write_text(text)
            (folder / "truth.usda").write_text("#usda 1.0\n" + g.GRID_TRUTH.replace("1.6", repr(scale)))
            capsys = Capture()
            with contextlib.redirect_stdout(capsys.out), contextlib.redirect_stderr(capsys.err):
                g.fit_setup(capsys, stage, folder / "truth.usda")
                code, out, err = run(capsys, "fit", stage, "--steps", 48, "--json")
            assert code == 0, err
            result = json.loads(out)
            fitted = read_scene(stage, layers=[folder / "grid.fogfit.usda"])
            truth = read_scene(stage, layers=[folder / "truth.usda"])
            rel = lambda a, b: abs(a / b - 1)
            lamp = max(abs(fitted.lights[0].emission / truth.lights[0].emission - 1))
            lines.append(f"| {scale:g} | {rel(fitted.medium.extinction, truth.medium.extinction):.2e} | "
                         f"{rel(fitted.medium.albedo, truth.medium.albedo):.2e} | "
                         f"{rel(fitted.medium.ambient, truth.medium.ambient):.2e} | {lamp:.2e} | "
                         f"{result['evaluations']} | {result['seconds']:.2f} | {result['status']} | "
                         f"{', '.join(n.split('.', 1)[1] for n in result['undetermined']) or 'none'} |")
            print(lines[-1], flush=True)
    lines.append("")


def render_times(lines):
    import numpy as np
    import test_grids as g
    from usdfog.render import DEFAULT_TOLERANCE, Renderer, RenderOptions
    from usdfog.usd.read import read_scene
    w, h = 96, 64
    with tempfile.TemporaryDirectory() as tmp:
        scene = read_scene(_stage(pathlib.Path(tmp), g.blob))
    mean = float(np.mean(scene.medium.grid.values))
    uniform = dataclasses.replace(scene, medium=dataclasses.replace(scene.medium, grid=None,
                                                                     extinction=scene.medium.extinction * mean))
    lines += ["## Render time, 96x64 (median of 3, seconds)", "",
              f"The grid against uniform fog of its mean density ({mean:.4f} x scale 2), the same box.", "",
              "| fog | march, 48 steps | frame, tolerance 0.03 |", "|---|---|---|"]
    for name, s in (("uniform", uniform), ("grid", scene)):
        march, frame = [], []
        for _ in range(3):
            with Renderer(s, w, h, RenderOptions(steps=48)) as r:
                t = time.perf_counter()
                r.render()
                march.append(time.perf_counter() - t)
            with Renderer(s, w, h, RenderOptions(tolerance=DEFAULT_TOLERANCE)) as r:
                t = time.perf_counter()
                r.render()
                frame.append(time.perf_counter() - t)
        lines.append(f"| {name} | {statistics.median(march):.2f} | {statistics.median(frame):.2f} |")
        print(lines[-1], flush=True)
    lines.append("")


def mitsuba(spp, lines):
    import numpy as np
    import test_grids as g
    from usdfog import pathtrace
    from usdfog.images import display_encode
    from usdfog.render import Renderer, RenderOptions
    from usdfog.usd.read import read_scene
    w, h, factor = 48, 32, 4
    with tempfile.TemporaryDirectory() as tmp:
        scene = read_scene(_stage(pathlib.Path(tmp), g.ramp))
    scene = dataclasses.replace(scene, medium=scene.medium.with_values(g.SCALE, g.ALBEDO, 0.0))
    with Renderer(scene, w * factor, h * factor, RenderOptions(steps=128)) as r:
        ours = r.render().reshape(h, factor, w, factor, 3).mean(axis=(1, 3))
    theirs = sum(pathtrace.render(scene, w, h, spp=spp, max_depth=pathtrace.SINGLE_SCATTER_DEPTH, seed=s)
                 for s in (1, 2)) / 2
    means = theirs.mean(axis=(0, 1)) / ours.mean(axis=(0, 1)) - 1
    steps = 255 * np.abs(display_encode(theirs) - display_encode(ours)).max()
    lines += ["## Against Mitsuba 3 (ramp grid, single scattering)", "",
              f"48x32, Mitsuba two seeds of {spp} spp, usdfog 4x supersampled at 128 steps: channel means "
              f"{', '.join(f'{100 * m:+.2f}%' for m in means)}; largest pixel difference {steps:.2f} display steps "
              "(Mitsuba's noise included).", ""]
    print(lines[-2], flush=True)


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--scales", default="0.5,1.6,4")
    parser.add_argument("--spp", type=int, default=1024)
    parser.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "grids.md"))
    args = parser.parse_args()
    lines = ["# Density grids", "", f"`python benchmarks/grids.py --scales {args.scales} --spp {args.spp}`", ""]
    fits([float(s) for s in args.scales.split(",")], lines)
    render_times(lines)
    mitsuba(args.spp, lines)
    pathlib.Path(args.out).write_text("\n".join(lines) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
