"""Area lights and the dome: what each cell or direction costs against what it buys.

    python benchmarks/area_lights.py [--out benchmarks/results/area_lights.md]

usdfog renders an area light as cells of its surface and a dome as directions (usdfog/emitters.py).
For each count, one 240x160 render at the `render` command's default tolerance (time, wall and
CPU) and its error against the integral UsdLux defines (usdfog.analytic.polygon_cosine, Lambert's
formula), on the ground of a 10 x 10 plane (kd 0.5) seen from above:

- a 2 x 1 RectLight 1.2 above the ground (the near field) and 4.0 above it (farther);
- a uniform DomeLight over the open ground, and with a wall 3 high behind (its shadow).

Errors are relative, over the ground's pixels (its edges left out): the largest and the median.

Then the dome in fog (the wall, fog of sigma_t 0.1 and albedo 0.8 over the ground): frame renders
scan a dome's directions' visibility coarsely (render.COARSE_SCAN); against the frame's own scan
(`RenderOptions(coarse_dome=False)`), both against 256 directions at the frame's scan, over every
pixel, relative and in display steps (sRGB, of 255).
"""

from __future__ import annotations

import argparse
import math
import pathlib
import platform
import sys
import tempfile
import time

import numpy as np

from usdfog.analytic import polygon_cosine
from usdfog.emitters import AREA_SAMPLES, DOME_SAMPLES
from usdfog.render import DEFAULT_TOLERANCE, Renderer, RenderOptions
from usdfog.usd.read import read_scene

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "tests"))
from conftest import HEADER, camera_usda, fog_usda, pixel_rays, quad_usda  # noqa: E402
from test_area_lights import dome_usda, light_usda  # noqa: E402

W, H = 240, 160
HEADER += 'def Xform "World" {\n'
CAMERA = camera_usda(translate=(0, 3, 4), rotate=(-40, 0, 0), clipping=(1, 1e6))
GROUND = quad_usda("Ground", [(-5, 0, -5), (5, 0, -5), (5, 0, 5), (-5, 0, 5)])
WALL_CORNERS = [(-5, 0, -2), (5, 0, -2), (5, 3, -2), (-5, 3, -2)]
WALL = quad_usda("Wall", WALL_CORNERS)
UP = np.array([0.0, 1.0, 0.0])
EVERYWHERE = lambda x: np.ones(len(x), dtype=bool)      # noqa: E731
DOME = dome_usda(2)
FOG = fog_usda(0.1, 0.8, lo=(-6, -1, -6), hi=(6, 6, 6))


def rect(height):
    return light_usda("RectLight", (0.5, height, -0.5), width=2, height=1)


def ground(scene):
    o, w = pixel_rays(scene, W, H)
    t = -o[:, 1] / w[:, 1]
    x = o + t[:, None] * w
    return x, (t > 0) & (np.abs(x[:, 0]) < 4.8) & (np.abs(x[:, 2]) < 4.8)


def measure(path, expected_E, mask_of, option, counts):
    scene = read_scene(path)
    x, on_ground = ground(scene)
    mask = mask_of(x) & on_ground
    expected = 0.5 / math.pi * expected_E(x)
    rows = []
    for count in counts:
        options = RenderOptions(tolerance=DEFAULT_TOLERANCE, **{option: count})
        wall, cpu = time.perf_counter(), time.process_time()
        with Renderer(scene, W, H, options) as renderer:
            image = renderer.render()
            emitters = len(renderer.emitters.lights)
        wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
        rel = np.abs(image.reshape(-1, 3)[mask, 0] / expected[mask] - 1)
        rows.append((count, emitters, wall, cpu, float(rel.max()), float(np.median(rel))))
        print(f"{path.stem} {option}={count}: {wall:.2f} s, worst {rel.max():.4f}", file=sys.stderr)
    return rows


SCAN_NAMES = {True: "coarse (the default)", False: "the frame's"}


def srgb(linear):
    x = np.clip(linear, 0.0, 1.0)
    return 255.0 * np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055)


def dome_in_fog(path):
    """Rows (dome_samples, coarse, wall s, CPU s, worst relative, median relative, worst display steps)."""
    scene = read_scene(path)

    def frame(count, coarse):
        options = RenderOptions(tolerance=DEFAULT_TOLERANCE, dome_samples=count, coarse_dome=coarse)
        wall, cpu = time.perf_counter(), time.process_time()
        with Renderer(scene, W, H, options) as renderer:
            image = renderer.render()
        return image, time.perf_counter() - wall, time.process_time() - cpu
    reference, _, _ = frame(256, False)
    rows = []
    for count in (64, 128):
        for coarse in (False, True):
            image, wall, cpu = frame(count, coarse)
            rel = np.abs(image / np.maximum(reference, 1e-6) - 1)
            rows.append((count, coarse, wall, cpu, float(rel.max()), float(np.median(rel)),
                         float(np.abs(srgb(image) - srgb(reference)).max())))
            print(f"dome in fog {count} coarse={coarse}: {wall:.2f} s", file=sys.stderr)
    return rows


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=pathlib.Path)
    args = parser.parse_args()
    tmp = pathlib.Path(tempfile.mkdtemp(prefix="usdfog-area-"))
    cases = []
    for height in (1.2, 4.0):
        path = tmp / f"rect_{height}.usda"
        path.write_text(HEADER + CAMERA + GROUND + rect(height) + "\n}\n")
        corners = np.array([(-0.5, height, -1.0), (1.5, height, -1.0), (1.5, height, 0.0), (-0.5, height, 0.0)])
        cases.append((f"RectLight 2 x 1, {height} above the ground", "area_samples",
                      measure(path, lambda x, c=corners: 5.0 * polygon_cosine(x, UP, c), EVERYWHERE,
                              "area_samples", [1, 4, 16, 64])))
    open_path, wall_path = tmp / "dome_open.usda", tmp / "dome_wall.usda"
    open_path.write_text(HEADER + CAMERA + GROUND + DOME + "\n}\n")
    wall_path.write_text(HEADER + CAMERA + GROUND + WALL + DOME + "\n}\n")
    domes = [16, 32, 64, 128, 256]
    cases.append(("DomeLight over open ground", "dome_samples",
                  measure(open_path, lambda x: np.full(len(x), 2.0 * math.pi), EVERYWHERE,
                          "dome_samples", domes)))
    wall = np.array(WALL_CORNERS, dtype=float)
    cases.append(("DomeLight, a wall 3 high behind", "dome_samples",
                  measure(wall_path, lambda x: 2.0 * (math.pi - polygon_cosine(x, UP, wall)), lambda x: x[:, 2] > -1.9,
                          "dome_samples", domes)))
    fog_path = tmp / "dome_fog.usda"
    fog_path.write_text(HEADER + CAMERA + GROUND + WALL + DOME + FOG + "\n}\n")
    fog_rows = dome_in_fog(fog_path)
    lines = ["python benchmarks/area_lights.py" + (f" --out {args.out}" if args.out else ""), "",
             "# Area lights and the dome: cells and directions against accuracy", "",
             f"{platform.processor() or platform.machine()}, {W}x{H} at the default tolerance "
             f"({DEFAULT_TOLERANCE}/255); errors relative to Lambert's formula over the ground's pixels. "
             f"Defaults: {AREA_SAMPLES} cells (rect, disk), {DOME_SAMPLES} directions (dome).", ""]
    for title, option, rows in cases:
        lines += [f"## {title}", "", f"| {option} | emitters | wall s | CPU s | worst error | median error |",
                  "|---:|---:|---:|---:|---:|---:|"]
        lines += [f"| {c} | {e} | {w:.2f} | {u:.2f} | {worst:.2%} | {median:.2%} |" for c, e, w, u, worst, median in rows]
        lines.append("")
    lines += ["## DomeLight and a wall in fog: the coarse scan of a dome's directions", "",
              "Against 256 directions at the frame's scan, every pixel. The worst pixels lie along the crease where "
              "the wall meets the ground (a row of pixels: the shadow maps' bias there).", "",
              "| dome_samples | scan | wall s | CPU s | worst error | median error | worst display steps |",
              "|---:|---|---:|---:|---:|---:|---:|"]
    lines += [f"| {c} | {SCAN_NAMES[coarse]} | {w:.2f} | {u:.2f} | {worst:.2%} | {median:.2%} | {steps:.2f} |"
              for c, coarse, w, u, worst, median, steps in fog_rows]
    lines.append("")
    text = "\n".join(lines)
    print(text)
    if args.out:
        args.out.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
