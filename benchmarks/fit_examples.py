"""Fit each bundled example to its target and print wall time, evaluations and objective beside
the thesis' Table 5.1 times, and each fitted value beside the one the target was rendered with.

    python benchmarks/fit_examples.py [--trials table|exact|pixels|full] [--out FILE.md]

Wall time is the whole job as `usdfog fit` runs it: stage loading, target reading, the trial
set-up, the fit and writing the layer (the process start and imports are not counted). The thesis
timed its fits on an Intel Xeon E3-1230 with an NVIDIA GTX 670, 600x600, 400 samples per ray; this
runs on whatever machine runs it, printed in the header (here usually 2 CPU cores with llvmpipe).
"""

import argparse
import os
import pathlib
import platform
import sys
import tempfile


ROOT = pathlib.Path(__file__).resolve().parents[1]
# The thesis' Table 5.1 rows closest to each example: (figure, lights, seconds).
THESIS = {
    "street_lamps": [("5.3 (top)", 2, 6.69), ("5.4 (bottom)", 4, 14.72)],
    "foggy_pier": [("5.5 (top)", 2, 46.23), ("5.5 (bottom)", "?", 11.24)],
    "god_rays": [("5.7", 1, 22.595)],
}


def main(argv=None):
    parser = argparse.ArgumentParser()
    parser.add_argument("--trials", default="table")
    parser.add_argument("--out", type=pathlib.Path)
    args = parser.parse_args(argv)
    from usdfog.job import job_from_fields, run_fit
    from usdfog.usd.read import read_scene
    from usdfog import gl

    lines = ["## usdfog fits of the bundled examples", "",
             f"- machine: {os.cpu_count()} CPUs, {platform.machine()}, GL `{gl.default_context().info['GL_RENDERER']}`",
             f"- trials: `{args.trials}`; thesis: Xeon E3-1230 + GTX 670, 600x600, 400 samples per ray", "",
             "| example | lights | dims | steps | evaluations | objective initial | objective final | wall s | thesis (figure, lights, s) |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---|"]
    details = []
    for name in THESIS:
        folder = ROOT / "examples" / name
        stage = folder / f"{name}.usda"
        with tempfile.TemporaryDirectory() as tmp:
            out = pathlib.Path(tmp) / "fit.usda"
            summary = run_fit(job_from_fields(dict(stage=stage, layers=(folder / "fit.usda",), out=out,
                                                     trials=args.trials))).to_json()
            fitted = read_scene(stage, layers=[out])
        truth = read_scene(stage, layers=[folder / "look.usda"])
        lights = len(truth.lights)
        dims = len(summary["uncertainty"]) + len(summary["undetermined"])
        thesis = "; ".join(f"{f}, {l}, {s:g}" for f, l, s in THESIS[name])
        lines.append(f"| {name} | {lights} | {dims} | {summary['model']['steps']} | {summary['evaluations']} | "
                     f"{summary['objective']['initial']:.3g} | {summary['objective']['final']:.3g} | "
                     f"{summary['seconds']:.2f} | {thesis} |")
        rows = [f"### {name}: fitted against `look.usda` (held: {', '.join(summary['undetermined']) or 'none'})", "",
                "| quantity | fitted | truth | error |", "|---|---:|---:|---:|"]
        quantities = [(f"{truth.medium.path}.usdfog:{a}", getattr(fitted.medium, b), getattr(truth.medium, b))
                      for a, b in (("extinction", "extinction"), ("albedo", "albedo"), ("ambient", "ambient"))]
        quantities += [(f"{l.path} emission {c}", f.emission[k], l.emission[k])
                       for l, f in zip(truth.lights, fitted.lights) for k, c in enumerate("rgb")]
        for label, got, want in quantities:
            err = abs(got / want - 1) if want else abs(got)
            rows.append(f"| {label} | {got:.5g} | {want:.5g} | {100 * err:.2f}% |")
        details += rows + [""]
    text = "\n".join(lines + [""] + details)
    print(text)
    if args.out:
        args.out.write_text(text + "\n")


if __name__ == "__main__":
    sys.exit(main())
