"""The path-traced polish on the bundled examples: does a path tracer render the exported values
with the fitted look, before and after `fit --polish pathtrace`, and at what cost?

    python benchmarks/polish.py [--examples street_lamps,foggy_pier,god_rays] [--width 300] [--spp 256] [--out-dir docs]

For each example (its stage, fit.usda's patterns, target.jpg): the fast fit as `usdfog fit` runs it,
and the same fit with `--polish pathtrace` (default PolishOptions), each exported to a layer. Then
every layer's values are path traced (usdfog.pathtrace: Mitsuba 3 `volpath`, multiple scattering,
max_depth 64, L_m ignored as a path tracer ignores it) at --width (the target area-averaged in
linear light onto that grid) and --spp, with a seed the polish never used, and scored by the
held-out pixel error (usdfog.fit.polish.HeldOut: display RMS over the pixels 8 or more scene pixels
from every pattern sample, the render through a 3x3 median). Rows: the values the target was
rendered with (look.usda), the fast export, the polished export; beside them usdfog's own render
of the fast export (what the fast fit reaches in its own model) and the Monte Carlo spread (two
seeds of the polished values). Writes polish.md, polish.json, polish.png (the errors and the
polish's seconds) and polish_images.png (target and renders) into --out-dir.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import pathlib
import platform
import sys
import tempfile
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
EXAMPLES = ("street_lamps", "foggy_pier", "god_rays")
CHECK_SEED = 2024            # the check renders' seed (the polish's loop uses PolishOptions.seed)


def run_example(name: str, width: int, spp: int, folder: pathlib.Path) -> tuple[dict, dict]:
    from usdfog import pathtrace
    from usdfog.fit.polish import HeldOut, PolishOptions
    from usdfog.fit.problem import Problem
    from usdfog.images import display_encode, read_target
    from usdfog.job import job_from_fields, run_fit
    from usdfog.render import Renderer, RenderOptions
    from usdfog.usd.read import read_fit_settings, read_scene, read_stage
    from usdfog.usd.stage import open_stage

    example = ROOT / "examples" / name
    stage, patterns = example / f"{name}.usda", example / "fit.usda"
    fast_out, polished_out = folder / f"{name}.fast.usda", folder / f"{name}.polished.usda"
    fast = run_fit(job_from_fields(dict(stage=stage, layers=[patterns], out=fast_out)))
    loads = os.getloadavg()
    polished = run_fit(job_from_fields(dict(stage=stage, layers=[patterns], out=polished_out, polish="pathtrace")))
    loads = (loads, os.getloadavg())

    composed = open_stage(stage, [patterns])
    settings = read_fit_settings(composed)
    problem = Problem(read_stage(composed), settings, read_target(settings.target))
    W, H = problem.size
    height = round(H * width / W)
    held_out = HeldOut(problem, width, height)
    truth = read_scene(stage, layers=[patterns, example / "look.usda"])
    scenes = {"truth": truth, "fast": read_scene(stage, layers=[patterns, fast_out]),
              "polished": read_scene(stage, layers=[patterns, polished_out])}
    mask, reference = held_out.mask, held_out.target[held_out.mask]
    rms = lambda display: float(np.sqrt(np.mean((display[mask] - reference) ** 2)))
    errors, plain, noise, corrected, seconds, images = {}, {}, {}, {}, {}, {}
    for label, scene in scenes.items():
        started = time.perf_counter()
        a, b = (pathtrace.render(scene, width, height, spp=spp, max_depth=64, seed=CHECK_SEED + k) for k in (0, 1))
        seconds[label] = (time.perf_counter() - started) / 2
        images[label] = (a + b) / 2
        errors[label] = held_out.error(a)               # one render through HeldOut's 3x3 median
        # Both seeds' mean, no median: its display noise estimated from their difference, and taken out.
        plain[label] = rms(display_encode(images[label]))
        noise[label] = float(np.sqrt(np.mean((display_encode(a) - display_encode(b))[mask] ** 2))) / 2
        corrected[label] = float(np.sqrt(max(plain[label] ** 2 - noise[label] ** 2, 0.0)))
    with Renderer(scenes["fast"], width, height, RenderOptions()) as renderer:
        images["usdfog"] = renderer.render()
    errors["usdfog"] = plain["usdfog"] = corrected["usdfog"] = rms(display_encode(images["usdfog"]))
    record = {
        "example": name, "width": width, "height": height, "spp": spp, "seed": CHECK_SEED,
        "heldOutPixels": int(held_out.mask.sum()),
        "error": {k: 255 * v for k, v in errors.items()},
        "errorMean": {k: 255 * v for k, v in plain.items()}, "noise": {k: 255 * v for k, v in noise.items()},
        "errorCorrected": {k: 255 * v for k, v in corrected.items()},
        "checkRenderSeconds": seconds,
        "fast": {"status": fast.status, "evaluations": fast.evaluations, "seconds": fast.seconds,
                 "parameters": fast.parameters},
        "polish": {**polished.polish_json(), "jobSeconds": polished.seconds, "loadAverage": loads},
        "polished": polished.parameters,
        "options": dataclasses.asdict(PolishOptions()),
    }
    pictures = {"target": held_out.target, **{k: v for k, v in images.items()}}
    return record, pictures


def model_gap(name: str, width: int, spp: int) -> dict:
    """Where the gap comes from: the values the target was rendered with (look.usda), rendered by usdfog
    (GL, with and without L_m) and path traced in single (max_depth 2) and multiple scattering; the
    image means' ratios per channel."""
    from usdfog import pathtrace
    from usdfog.render import Renderer, RenderOptions
    from usdfog.usd.read import read_fit_settings, read_scene
    from usdfog.usd.stage import open_stage

    example = ROOT / "examples" / name
    truth = read_scene(example / f"{name}.usda", layers=[example / "look.usda"])
    m = truth.medium
    no_ambient = dataclasses.replace(truth, medium=m.with_values(m.extinction, m.albedo, 0.0))
    W, H = read_fit_settings(open_stage(example / f"{name}.usda", [example / "fit.usda"])).scene_resolution
    height = round(H * width / W)
    means = {}
    for label, scene in (("usdfog", truth), ("usdfog without L_m", no_ambient)):
        with Renderer(scene, width, height, RenderOptions()) as renderer:
            means[label] = renderer.render().mean(axis=(0, 1))
    for label, depth in (("single", pathtrace.SINGLE_SCATTER_DEPTH), ("multiple", 64)):
        means[label] = pathtrace.render(truth, width, height, spp=spp, max_depth=depth, seed=CHECK_SEED).mean(axis=(0, 1))
    return {"example": name, "width": width, "height": height, "spp": spp,
            "means": {k: [float(c) for c in v] for k, v in means.items()}}


def report(records: list[dict], args, elapsed: float, gaps: list[dict] = ()) -> str:
    from usdfog import gl
    from usdfog.fit.polish import PolishOptions
    o = PolishOptions()
    ratio = lambda r, key: r[key]["polished"] / r[key]["fast"]
    passed = [r["example"] for r in records if ratio(r, "error") <= 0.5 and ratio(r, "errorCorrected") <= 0.5]
    r0 = records[0]
    lines = [
        "# The path-traced polish on the examples", "",
        f"`python benchmarks/polish.py --width {args.width} --spp {args.spp}` ({elapsed:.0f} s on {os.cpu_count()} "
        f"CPUs, {platform.machine()}, GL `{gl.default_context().info['GL_RENDERER']}`, Mitsuba 3 `scalar_rgb`). "
        "The machine was shared with other jobs: seconds are wall-clock under that load (the load averages "
        "before and after each polish are in polish.json).", "",
        "Each example is fitted as `usdfog fit` runs it (the fast fit: usdfog's single scattering plus L_m) and "
        f"again with `--polish pathtrace` (default options: the loop at {o.width} px wide, {o.spp} spp per render, "
        f"max_depth {o.max_depth}, seed {o.seed} for every render, at most {o.max_renders} renders). Every exported "
        "layer is then path traced (Mitsuba `volpath`, multiple scattering, max_depth 64, L_m ignored as a path "
        f"tracer ignores it) at {r0['width']}x{r0['height']}, {r0['spp']} spp, twice (seeds {r0['seed']} and "
        f"{r0['seed'] + 1}, neither used by the loop), and scored against the target (the 600x400 JPEG "
        "area-averaged in linear light onto the same grid) on the held-out pixels: those 8 or more scene pixels "
        "from every pattern sample. Two scores, display RMS in 8-bit steps (/255):", "",
        "- **held-out error**: usdfog.fit.polish.HeldOut, the first render through a 3x3 median per channel "
        "(the loop's own measure; a median keeps out the fireflies of point lights in a scattering medium);",
        "- **noise-corrected**: the two renders' mean, no median, with its Monte Carlo noise (estimated per pixel "
        "from the two renders' difference; `noise` below) taken out in quadrature: sqrt(RMS^2 - noise^2).", "",
        "| example | score | truth's values, path traced | fast export, path traced | polished export, path traced "
        "| after / before | fast export in usdfog (its own model) |",
        "|---|---|---:|---:|---:|---:|---:|"]
    for r in records:
        for key, label in (("error", "held-out error"), ("errorCorrected", "noise-corrected")):
            e = r[key]
            lines.append(f"| {r['example']} | {label} | {e['truth']:.1f} | {e['fast']:.1f} | **{e['polished']:.1f}** | "
                         f"{ratio(r, key):.2f} | {e['usdfog']:.1f} |")
        n = r["noise"]
        lines.append(f"| {r['example']} | noise of the mean | {n['truth']:.1f} | {n['fast']:.1f} | {n['polished']:.1f} "
                     "| | |")
    lines += [
        "", f"Acceptance (the polished export's error at most half the fast export's, by both scores): met on "
        f"{len(passed)} of {len(records)} examples ({', '.join(passed) or 'none'}).", "",
        "*truth's values*: look.usda, the values the target was rendered with (by usdfog: single scattering plus "
        "L_m), path traced: their gap is the difference between the models, which no fitting error explains and "
        "which the polish is there to take up. *fast export in usdfog*: the fast fit's layer rendered by usdfog "
        "itself (GL ray caster, L_m included), what the fast fit reaches in its own model.", "",
        "## Cost", "",
        "| example | fast fit: evaluations, s | polish: renders, (sigma_t, rho) trials, s | s per render | "
        "loop's objective, before -> after | loop's held-out error, before -> after | load average |",
        "|---|---:|---:|---:|---:|---:|---:|"]
    for r in records:
        p, f = r["polish"], r["fast"]
        h = p["heldOut"]
        lines.append(f"| {r['example']} | {f['evaluations']}, {f['seconds']:.1f} | {p['renders']}, {p['trials']}, "
                     f"{p['seconds']:.0f} | {p['seconds'] / p['renders']:.1f} | {p['objective']['initial']:.3g} -> "
                     f"{p['objective']['final']:.3g} | {h['initial']:.1f} -> {h['final']:.1f} | "
                     f"{p['loadAverage'][0][0]:.1f}, {p['loadAverage'][1][0]:.1f} |")
    lines += [
        "", f"The loop's numbers are on its own renders ({'x'.join(map(str, r0['polish']['resolution']))}, "
        f"{r0['polish']['spp']} spp, the seed it fitted with); the check renders took {np.mean([np.mean(list(r['checkRenderSeconds'].values())) for r in records]):.0f} s each on average.",
    ]
    if gaps:
        g0 = gaps[0]
        ratio3 = lambda g, a, b: "/".join(f"{x / y:.2f}" for x, y in zip(g["means"][a], g["means"][b]))
        lines += [
            "", "## Where the gap comes from", "",
            "The values the target was rendered with (look.usda) in both renderers, image means per channel "
            f"(R/G/B) at {g0['width']}x{g0['height']} (path traced with {g0['spp']} spp): in single scattering "
            f"(max_depth {2}) the path tracer agrees with usdfog's model without L_m (units and conventions match; "
            "tests/test_pathtrace.py checks it pixel by pixel); with multiple scattering it does not, and neither "
            "does it agree with usdfog's model with L_m, the target's.", "",
            "| example | path traced, single scattering / usdfog without L_m | path traced, multiple / usdfog without "
            "L_m | path traced, multiple / usdfog with L_m (the target's model) |", "|---|---:|---:|---:|"]
        for g in gaps:
            lines.append(f"| {g['example']} | {ratio3(g, 'single', 'usdfog without L_m')} | "
                         f"{ratio3(g, 'multiple', 'usdfog without L_m')} | {ratio3(g, 'multiple', 'usdfog')} |")
        dark = [g["example"] for g in gaps if np.mean(g["means"]["multiple"]) < np.mean(g["means"]["usdfog"])]
        lines += ["", "Brighter than the target (last column above 1), the polish takes it up by dimming the lights "
                  "and moving the fog. Darker (" + (", ".join(dark) or "none here") + "), the target's look rests "
                  "on L_m's glow, which no sigma_t, rho or emission makes in a path tracer (god_rays' hall has no "
                  "light but the spot's, through its wheel window): the polish can only trade the rays' brightness "
                  "against the hall's, and moves the error little."]
    lines += [
        "", "## Values", "",
        "| example | parameter | fast fit | polished |", "|---|---|---|---|"]
    for r in records:
        for name, value in r["polished"].items():
            fast = r["fast"]["parameters"].get(name, "(held)")
            lines.append(f"| {r['example']} | `{name}` | {_fmt(fast)} | {_fmt(value)} |")
    lines += ["", "![held-out error and cost](polish.png)", "", "![target and path-traced renders](polish_images.png)", ""]
    return "\n".join(lines)


def _fmt(value) -> str:
    if isinstance(value, (list, tuple)):
        return "(" + ", ".join(f"{v:.3g}" for v in value) + ")"
    return f"{value:.4g}" if isinstance(value, float) else str(value)


def chart(records: list[dict], path: pathlib.Path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [r["example"] for r in records]
    x = np.arange(len(names))
    fig, (ax, cost) = plt.subplots(1, 2, figsize=(11, 4), gridspec_kw={"width_ratios": [3, 1.3]})
    bars = [("usdfog", "fast fit, usdfog's own render", "#bbbbbb"), ("truth", "truth's values, path traced", "#8da0cb"),
            ("fast", "fast export, path traced", "#fc8d62"), ("polished", "polished export, path traced", "#66c2a5")]
    width = 0.2
    for k, (key, label, colour) in enumerate(bars):
        values = [r["error"][key] for r in records]
        ax.bar(x + (k - 1.5) * width, values, width, label=label, color=colour)
        ax.plot(x + (k - 1.5) * width, [r["errorCorrected"][key] for r in records], "kD", ms=3,
                label="noise-corrected mean of two seeds" if k == 0 else None)
        for xi, v in zip(x, values):
            ax.text(xi + (k - 1.5) * width, v + 0.4, f"{v:.1f}", ha="center", fontsize=7)
    ax.plot([], [], " ", label="dashed: half the fast export's")
    for xi, r in zip(x, records):
        ax.hlines(r["error"]["fast"] / 2, xi - 2 * width, xi + 2 * width, colors="k", linestyles="dashed", lw=0.8)
    ax.set_xticks(x, names)
    ax.set_ylabel("held-out pixel error (display RMS, /255)")
    ax.set_ylim(0, 1.25 * max(max(r["error"].values()) for r in records))
    ax.set_title(f"path traced at {records[0]['width']}x{records[0]['height']}, {records[0]['spp']} spp")
    ax.legend(fontsize=7, loc="upper left")
    seconds = [r["polish"]["seconds"] for r in records]
    fast = [r["fast"]["seconds"] for r in records]
    cost.bar(x - 0.2, fast, 0.4, label="fast fit", color="#bbbbbb")
    cost.bar(x + 0.2, seconds, 0.4, label="polish", color="#66c2a5")
    for xi, r, s in zip(x, records, seconds):
        cost.text(xi + 0.2, s + 1, f"{r['polish']['renders']} renders", ha="center", fontsize=7)
    cost.set_xticks(x, names, fontsize=7)
    cost.set_ylabel("seconds (wall, 2 shared CPU cores)")
    cost.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def strip(pictures: dict[str, dict], path: pathlib.Path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from usdfog.images import display_encode
    columns = [("target", "target (resampled)"), ("usdfog", "fast fit, usdfog"), ("fast", "fast export, path traced"),
               ("polished", "polished, path traced")]
    fig, axes = plt.subplots(len(pictures), len(columns), figsize=(3 * len(columns), 2.1 * len(pictures)), squeeze=False)
    for row, (name, images) in zip(axes, pictures.items()):
        for ax, (key, title) in zip(row, columns):
            image = images[key] if key == "target" else display_encode(images[key])
            ax.imshow(np.clip(image, 0, 1))
            ax.set_xticks([])
            ax.set_yticks([])
            ax.set_title(f"{name}: {title}", fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--examples", default=",".join(EXAMPLES))
    parser.add_argument("--width", type=int, default=300)
    parser.add_argument("--spp", type=int, default=256)
    parser.add_argument("--out-dir", type=pathlib.Path, default=ROOT / "docs")
    args = parser.parse_args(argv)
    started = time.perf_counter()
    records, pictures = [], {}
    gaps = [model_gap(name, args.width, args.spp // 4) for name in args.examples.split(",")]
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.examples.split(","):
            record, images = run_example(name, args.width, args.spp, pathlib.Path(tmp))
            print(json.dumps({k: record[k] for k in ("example", "error", "errorCorrected")}), flush=True)
            records.append(record)
            pictures[name] = images
    elapsed = time.perf_counter() - started
    args.out_dir.mkdir(parents=True, exist_ok=True)
    (args.out_dir / "polish.json").write_text(json.dumps({"examples": records, "gap": gaps}, indent=1) + "\n")
    chart(records, args.out_dir / "polish.png")
    strip(pictures, args.out_dir / "polish_images.png")
    text = report(records, args, elapsed, gaps)
    (args.out_dir / "polish.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
