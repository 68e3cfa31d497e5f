"""Sequences against single-frame fits: time per frame, flicker, and what smoothing costs.

    python benchmarks/sequence.py [--frames N] [--out benchmarks/results/sequence.md]

On the street example (600x400, its patterns, the look it was made with):

- static: N JPEG plates of one unchanging look, each with its own sensor noise (1/255 Gaussian in
  display values) and quality-90 JPEG: cold fits of each frame alone (`usdfog fit` per plate), and
  the sequence (`--frames`) without and with smoothing. Time per frame, and flicker: the spread
  (standard deviation over frames, relative to the truth) of each fitted value, the largest over
  the fog's three and the lamps' emission channels.
- ramp: N clean float plates of the lamp on the left brightening by 40% and the fog thickening by
  60% over the sequence: the largest error against the truth per frame, without and with smoothing
  (smoothing lags a ramp: the price of its lower flicker).
"""

from __future__ import annotations

import argparse
import os
import pathlib
import platform
import shutil
import statistics
import sys
import tempfile
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "street_lamps"
SMOOTH = (0.0, 1.0, 3.0)
NOISE = 1.0 / 255


def _ramp_layer(frames: int) -> str:
    last = frames
    return f"""#usda 1.0
over "World" {{
    over "Lights" {{
        over "LampLeft" {{
            float inputs:intensity.timeSamples = {{ 1: 420, {last}: 588 }}
            color3f inputs:color = (1, 0.55, 0.3)
        }}
        over "LampCentre" {{
            float inputs:intensity = 220
            color3f inputs:color = (0.6, 0.8, 1)
        }}
    }}
    over "Fog" {{
        float usdfog:extinction.timeSamples = {{ 1: 0.09, {last}: 0.144 }}
        float usdfog:albedo = 0.75
        float usdfog:ambient = 0.05
    }}
}}
"""


def _values(scene) -> np.ndarray:
    m = scene.medium
    return np.concatenate([[m.extinction, m.albedo, m.ambient], *[l.emission for l in scene.lights]])


def _render(stage, layers, out, time_code=None):
    from usdfog.cli import main
    args = ["-q", "render", str(stage), "-o", str(out)]
    for layer in layers:
        args += ["--layer", str(layer)]
    if time_code is not None:
        args += ["--time", str(time_code)]
    assert main(args) == 0


def static(folder: pathlib.Path, frames: int, lines: list[str]):
    from PIL import Image

    from usdfog.images import read_target
    from usdfog.job import job_from_fields, run_fit
    from usdfog.usd.read import read_scene

    stage, patterns, look = folder / "street_lamps.usda", folder / "fit.usda", folder / "look.usda"
    _render(stage, [look], folder / "clean.exr")
    clean = read_target(folder / "clean.exr").display
    rng = np.random.default_rng(7)
    for f in range(1, frames + 1):
        noisy = np.clip(clean + rng.normal(0.0, NOISE, clean.shape), 0.0, 1.0)
        Image.fromarray(np.round(255 * noisy).astype(np.uint8)).save(folder / f"plate.{f:04d}.jpg", quality=90)
    truth = _values(read_scene(stage, layers=[look]))

    def spread(series):
        return float(np.max(np.std(np.array(series), axis=0) / np.abs(truth)))

    cold, cold_values = [], []
    for f in range(1, frames + 1):
        out = folder / f"cold.{f}.usda"
        started = time.perf_counter()
        run_fit(job_from_fields(dict(stage=stage, layers=[patterns], target=folder / f"plate.{f:04d}.jpg", out=out)))
        cold.append(time.perf_counter() - started)
        cold_values.append(_values(read_scene(stage, layers=[out])))
    rows = [("cold fits, one per plate", statistics.median(cold), statistics.median(cold), spread(cold_values),
             float(np.max(np.abs(np.mean(cold_values, axis=0) / truth - 1))))]
    for smooth in SMOOTH:
        out = folder / f"seq.{smooth}.usda"
        summary = run_fit(job_from_fields(dict(stage=stage, layers=[patterns], target=folder / "plate.####.jpg",
                                               frames=f"1-{frames}", smooth=smooth, out=out)))
        seconds = [s.seconds for _, s in summary.frames]
        series = [_values(read_scene(stage, layers=[out], time=f)) for f in range(1, frames + 1)]
        rows.append((f"sequence, smooth {smooth:g}", seconds[0], statistics.median(seconds[1:]), spread(series),
                     float(np.max(np.abs(np.mean(series, axis=0) / truth - 1)))))
    lines += ["## A static shot on noisy JPEG plates", "",
              f"{frames} plates of one look, each with its own 1/255 noise, JPEG quality 90. Seconds are each "
              "frame's fit (the cold ones: the whole job, stage and plate reading included). Flicker: the "
              "largest spread over the frames (1 sigma, relative to the truth) of a fitted value; bias: the "
              "largest error of the values' mean over the frames.", "",
              "| run | first frame s | later frames s (median) | flicker | bias |", "|---|---:|---:|---:|---:|"]
    lines += [f"| {name} | {first:.2f} | {later:.2f} | {100 * flicker:.2f}% | {100 * bias:.2f}% |"
              for name, first, later, flicker, bias in rows]
    lines.append("")
    return rows


def ramp(folder: pathlib.Path, frames: int, lines: list[str]):
    from usdfog.job import job_from_fields, run_fit
    from usdfog.usd.read import read_scene

    stage, patterns = folder / "street_lamps.usda", folder / "fit.usda"
    truth_layer = folder / "ramp.usda"
    truth_layer.write_text(_ramp_layer(frames))
    for f in range(1, frames + 1):
        _render(stage, [truth_layer], folder / f"ramp.{f:04d}.exr", f)
    lines += ["## A ramp on clean plates: what smoothing costs", "",
              f"{frames} float plates: the left lamp brightens by 40% and the fog thickens by 60% over the "
              "sequence. The largest error of any fitted value against the truth at its frame.", "",
              "| smooth | median error | largest error | later frames s (median) |", "|---:|---:|---:|---:|"]
    for smooth in SMOOTH:
        out = folder / f"ramp.{smooth}.usda"
        summary = run_fit(job_from_fields(dict(stage=stage, layers=[patterns], target=folder / "ramp.####.exr",
                                               frames=f"1-{frames}", smooth=smooth, out=out)))
        errors = []
        for f in range(1, frames + 1):
            got = _values(read_scene(stage, layers=[out], time=f))
            want = _values(read_scene(stage, layers=[truth_layer], time=f))
            errors.append(float(np.max(np.abs(got / want - 1))))
        later = statistics.median(s.seconds for _, s in summary.frames[1:])
        lines.append(f"| {smooth:g} | {100 * statistics.median(errors):.2f}% | {100 * max(errors):.2f}% | {later:.2f} |")
    lines.append("")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--frames", type=int, default=12)
    parser.add_argument("--out", type=pathlib.Path, default=ROOT / "benchmarks" / "results" / "sequence.md")
    args = parser.parse_args(argv)
    from usdfog import gl
    started = time.perf_counter()
    lines = ["# usdfog sequences against single-frame fits", "",
             f"`python benchmarks/sequence.py --frames {args.frames}` on {os.cpu_count()} CPUs ({platform.machine()}, "
             f"GL `{gl.default_context().info['GL_RENDERER']}`); the street example at 600x400 with its patterns.", ""]
    with tempfile.TemporaryDirectory() as tmp:
        folder = pathlib.Path(tmp)
        for name in ("street_lamps.usda", "fit.usda", "look.usda"):
            shutil.copyfile(EXAMPLE / name, folder / name)
        static(folder, args.frames, lines)
        ramp(folder, args.frames, lines)
    lines.append(f"Whole run: {time.perf_counter() - started:.0f} s.")
    text = "\n".join(lines) + "\n"
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
