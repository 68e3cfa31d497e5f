"""The default fit's wall time and accuracy against an earlier commit, side by side in one run.

    python benchmarks/versus.py [--rev REV] [--repeats 7] [--out docs/versus.md]

REV (default: the commit before the fit package, 61956a9) and HEAD are each checked out into a
temporary worktree and installed from there (`pip install --no-deps --target`), so both versions
run on this interpreter's dependencies and neither sees uncommitted changes. Each version gets one long-lived worker process that imports it, fits once to warm up
(shader compilation on llvmpipe), then runs the fits it is sent; the two are sent the same fits in
turn (old, new, old, new, ...), so that both see the same machine load. The cases are the examples'
clean targets, as in chart.py: the stage with `look.usda` over it rendered at 600x400 with 1024
steps into an EXR, fitted with the example's patterns from the stage's own values (`_fallbacks`:
also from every `usdfog:` value at its schema fallback). Reported per case and version: the median
and range of `seconds` (the job's wall time, stage loading to written layer), evaluations, status,
and the largest parameter error against `look.usda`.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import platform
import shutil
import subprocess
import sys
import tempfile

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
CASES = ("street_lamps", "god_rays", "foggy_pier")
SIZE, TARGET_STEPS = (600, 400), 1024
WORKER = r"""
import json, sys
sys.path.insert(0, sys.argv[1])
import contextlib, io
from usdfog.cli import main
for line in sys.stdin:
    args = json.loads(line)
    out = io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(io.StringIO()):
        code = main(args)
    print(json.dumps({"code": code, "result": json.loads(out.getvalue()) if code == 0 else None}), flush=True)
"""


def log(*args):
    print(*args, file=sys.stderr, flush=True)


class Worker:
    def __init__(self, site: str):
        self.proc = subprocess.Popen([sys.executable, "-c", WORKER, site], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, text=True, cwd=tempfile.gettempdir())

    def fit(self, args: list[str]) -> dict:
        self.proc.stdin.write(json.dumps(args) + "\n")
        self.proc.stdin.flush()
        reply = json.loads(self.proc.stdout.readline())
        if reply["code"] != 0:
            raise RuntimeError(f"fit {args} exited {reply['code']}")
        return reply["result"]

    def close(self):
        self.proc.stdin.close()
        self.proc.wait()


def install(rev: str, tmp: pathlib.Path) -> str:
    tree, site = tmp / "tree", tmp / "site"
    subprocess.run(["git", "worktree", "add", "--detach", str(tree), rev], cwd=ROOT, check=True, capture_output=True)
    try:
        subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps",
                        "--target", str(site), str(tree)], check=True, capture_output=True)
    finally:
        subprocess.run(["git", "worktree", "remove", "--force", str(tree)], cwd=ROOT, capture_output=True)
    return str(site)


def fallbacks(stage: pathlib.Path, out: pathlib.Path):
    """A copy of the stage with the fog's usdfog: values removed but extinction, set to 0."""
    lines = [l for l in stage.read_text().splitlines() if "usdfog:albedo" not in l and "usdfog:ambient" not in l]
    text = "\n".join(l if "usdfog:extinction" not in l else l.split("=")[0] + "= 0" for l in lines) + "\n"
    out.write_text(text)


def parameter_error(stage, layer, truth) -> float:
    from usdfog.usd.read import read_scene
    fitted = read_scene(stage, layers=[layer])
    errors = [abs(getattr(fitted.medium, a) / getattr(truth.medium, a) - 1) for a in ("extinction", "albedo", "ambient")]
    for got, want in zip(fitted.lights, truth.lights):
        errors += list(np.abs(got.emission / np.where(want.emission > 0, want.emission, 1) - 1))
    return float(max(errors))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--rev", default="61956a9")
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--cases", default=",".join(CASES))
    parser.add_argument("--out", type=pathlib.Path)
    args = parser.parse_args(argv)
    from usdfog import gl, images
    from usdfog.render import Renderer, RenderOptions
    from usdfog.usd.read import read_scene

    head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout.strip()
    rows = []
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = pathlib.Path(tmp_name)
        log(f"installing {args.rev} ...")
        workers = {args.rev: Worker(install(args.rev, tmp / "old")), "HEAD": Worker(install("HEAD", tmp / "new"))}
        for name in args.cases.split(","):
            folder = tmp / name
            shutil.copytree(ROOT / "examples" / name, folder)
            stage = folder / f"{name}.usda"
            truth = read_scene(stage, layers=[folder / "look.usda"])
            with Renderer(truth, *SIZE, RenderOptions(steps=TARGET_STEPS)) as renderer:
                images.write_image(folder / "target.exr", renderer.render())
            fallbacks(stage, folder / f"{name}_fallbacks.usda")
            log(f"{name}: target rendered")
            for variant in (stage, folder / f"{name}_fallbacks.usda"):
                fit_args = lambda out: ["fit", str(variant), "--layer", str(folder / "fit.usda"), "--target",
                                        str(folder / "target.exr"), "--out", str(out), "--json"]
                for version, worker in workers.items():   # warm-up: shader compilation, caches
                    worker.fit(fit_args(folder / "warm.usda"))
                runs = {v: [] for v in workers}
                for k in range(args.repeats):
                    for version, worker in workers.items():
                        out = folder / f"{version}_{k}.usda"
                        result = worker.fit(fit_args(out))
                        runs[version].append((result, parameter_error(variant, out, truth)))
                for version, results in runs.items():
                    seconds = [r["seconds"] for r, _ in results]
                    r, err = results[0]
                    rows.append(dict(case=variant.stem, version=version, median=float(np.median(seconds)),
                                     low=min(seconds), high=max(seconds), evaluations=r["evaluations"],
                                     status=r["status"], error=err))
                    log(f"{variant.stem} {version}: median {np.median(seconds):.2f} s, {r['evaluations']} evals, "
                        f"{r['status']}, parameter error {100 * err:.3g}%")
        for worker in workers.values():
            worker.close()
    lines = ["## The default fit against an earlier commit, side by side", "",
             f"`python benchmarks/versus.py --rev {args.rev} --repeats {args.repeats}`: {os.cpu_count()} CPUs "
             f"({platform.machine()}), GL `{gl.default_context().info['GL_RENDERER']}`; HEAD is `{head}`. Targets: "
             f"the examples' `look.usda`, {SIZE[0]}x{SIZE[1]}, {TARGET_STEPS} steps, EXR. `*_fallbacks`: the stage "
             "with extinction 0 and albedo and ambient unauthored. Alternating runs of the two versions; "
             "wall time is the job's `seconds`.", "",
             "| case | version | median s | range s | evaluations | status | largest parameter error |",
             "|---|---|---:|---:|---:|---|---:|"]
    for r in rows:
        lines.append(f"| {r['case']} | {r['version']} | {r['median']:.2f} | {r['low']:.2f}-{r['high']:.2f} "
                     f"| {r['evaluations']} | {r['status']} | {100 * r['error']:.3g}% |")
    by = {(r["case"], r["version"]): r for r in rows}
    lines += [""] + [f"- {case}: HEAD takes {by[case, 'HEAD']['median'] / by[case, args.rev]['median']:.2f}x the "
                     f"wall time of {args.rev}" for case in dict.fromkeys(r["case"] for r in rows)]
    text = "\n".join(lines) + "\n"
    if args.out:
        args.out.write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
