"""Speed against accuracy: chart the wall time of a fit against how close it gets to the truth.

    python benchmarks/chart.py [--quick] [--out-dir docs] [--stride 4]

Each case is a bundled example fitted to a clean synthetic target with known truth: the stage with
`examples/<ex>/look.usda` over it, rendered at 600x400 with 1024 steps into an EXR (no JPEG, no
noise), fitted with the example's patterns (`examples/<ex>/fit.usda`). The target's step count is
above every fit's, so that no fit is compared with its own quadrature (the "inverse crime": a
target rendered at 400 steps is reproduced exactly by 400-step trials and by nothing else, which
flatters the baseline); a photograph has no step count at all. Every run is one
`run_fit(FitJob(...))` over a grid of trial mode x steps x method; per run it records

- wall time: `summary["seconds"]`, the whole job (stage loading, target reading, trial set-up,
  step choice, fit, writing the layer). The GL context is created once, before the first run,
  and is not counted (about 0.5 s through EGL);
- evaluations: the objective evaluations the job made (determinacy checks included);
- parameter error: the largest relative error, fitted against `look.usda`, over every fog parameter
  (extinction, albedo, ambient) and every fitted light's emission channel (L = intensity * 2^exposure
  * colour, R, G and B) that the fit determined. What it reports undetermined is left out and counted
  (a light's three channels are left out when any of its emission parameters is);
- held-out error: RMS over pixels and channels of the display-encoded (`images.display_encode`)
  difference between the fitted scene and the truth, both rendered by the GL ray caster at 600x400,
  400 steps (the same quadrature on both sides: what differs is the parameters), over held-out pixels: those whose centre is at least 8 px from every pattern sample
  (`Problem.scene_points`, ray patterns starting at the light's projected position). To fit the
  time budget only every `--stride`-th pixel of them in x and y is rendered (a regular lattice;
  `--stride 1` renders every held-out pixel). Reported in 8-bit steps (x 255).

The thesis' baseline, `--trials full --steps 400` with Nelder-Mead (the whole frame rendered every
trial), takes hours here, so it is estimated: one trial of a full-frame `Problem` is timed and
multiplied by the evaluation count of the Nelder-Mead run on `table` trials at 400 steps, which
evaluates the same trials up to rounding (within about 1e-6 of the full render; its errors stand
for the baseline's; Nelder-Mead's path depends on rounding either way, `exact` and `table` runs
differ by as much as two full-frame runs would). The speed-up of the default
configuration (least-squares, table trials, automatic steps; its median wall time over 7 runs)
over that estimate is printed; both are measured in the same process, on the same machine,
minutes apart.

Outputs (into `--out-dir`): `speed_accuracy.png` (wall time against held-out and parameter error,
one row per case, log-log, with the Pareto front and the thesis' Table 5.1 times) and
`speed_accuracy.md` (every run, the machine, the baseline). Progress goes to stderr, the table to
stdout. Run with the interpreter usdfog is installed in (here `/tmp/venv/bin/python`).
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import pathlib
import platform
import subprocess
import sys
import tempfile
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
SIZE = (600, 400)            # the examples' scene resolution, and the held-out frame
REFERENCE_STEPS = 1024       # the target: finer than any fit's trials, so none fits its own quadrature
TRUTH_STEPS = 400            # the held-out renders (fitted and truth alike) and the baseline's trials
HELD_OUT_DISTANCE = 8.0      # pixels from the nearest pattern sample
BASELINE_TRIALS = 1          # a full-frame trial takes about a minute here
MODES = ("table", "exact", "pixels")
STEPS = (32, 64, 128, 400, None)
METHODS = ("least-squares", "nelder-mead")
DEFAULT = ("least-squares", "table", None)     # (method, trials, steps) of the default configuration
BASELINE_PROXY = ("nelder-mead", "table", 400)
DEFAULT_REPEATS = 7          # the default configuration's runs, for its median wall time
# Table 5.1 of the thesis: fit times on a Xeon E3-1230 + GTX 670 (600x600, 400 samples per ray).
THESIS = [(2.33, "1 light"), (6.69, "2 lights"), (14.72, "4 lights"), (46.23, "complex scene")]
CASES = {
    "street_lamps": "3 lights; glow and fog lines",
    "god_rays": "1 light; ray lines",
}
COLOURS = {"table": "tab:blue", "exact": "tab:orange", "pixels": "tab:green", "full": "black"}
MARKERS = {"least-squares": "o", "nelder-mead": "^"}


def log(*args):
    print(*args, file=sys.stderr, flush=True)


def grid(quick: bool, full: bool = False) -> list[tuple[str, str, int | None]]:
    """(method, trials, steps) of every run, cheapest trial modes first. `full`: Nelder-Mead on exact
    trials too (about 3 minutes more on 2 idle cores; it lands close to Nelder-Mead on table trials)."""
    if quick:
        return [("least-squares", mode, steps) for mode in ("table", "exact") for steps in (64, None)]
    runs = []
    for mode in MODES:
        for steps in STEPS:
            for method in METHODS:
                # Pixels trials march on llvmpipe every trial: the cheapest step count and auto, least squares.
                if mode == "pixels" and (steps not in (32, None) or method != "least-squares"):
                    continue
                # Nelder-Mead on exact trials is slow (a minute at 400 steps) and adds little.
                if mode == "exact" and method == "nelder-mead" and not full:
                    continue
                runs.append((method, mode, steps))
    return runs


def git_state() -> str:
    def git(*args):
        return subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True).stdout
    try:
        commit = git("rev-parse", "--short", "HEAD").strip()
        dirty = git("status", "--porcelain", "--", "usdfog", "shaders")
    except OSError:
        return "unknown"
    if not commit:
        return "unknown"
    changed = [line[3:] for line in dirty.splitlines() if line.strip()]
    return f"`{commit}`" + (f" + uncommitted changes to {', '.join(f'`{c}`' for c in changed)}" if changed else "")


def steps_label(asked: int | None, chosen: int) -> str:
    return f"auto→{chosen}" if asked is None else str(chosen)


# -- measurements ----------------------------------------------------------------------------------

def parameter_error(truth, fitted, fit_lights, undetermined) -> tuple[float, int]:
    """(largest relative error over the determined quantities, how many were compared)."""
    errors = []
    medium = truth.medium
    if medium is not None:
        for attr in ("extinction", "albedo", "ambient"):
            if f"{medium.path}.usdfog:{attr}" in undetermined:
                continue
            want, got = getattr(medium, attr), getattr(fitted.medium, attr)
            errors.append(abs(got / want - 1.0) if want else abs(got))
    fitted_lights = {l.path: l for l in fitted.lights}
    for light in truth.lights:
        if light.path not in fit_lights or any(n.startswith(f"{light.path}.emission") for n in undetermined):
            continue
        got = fitted_lights[light.path].emission
        for want, value in zip(light.emission, got):
            errors.append(abs(value / want - 1.0) if want else abs(value))
    return (max(errors) if errors else float("nan")), len(errors)


def held_out_pixels(scene_points: np.ndarray, stride: int) -> tuple[np.ndarray, int]:
    """(the lattice of held-out pixels to render (N, 2) as (x, y), all held-out pixels' count)."""
    from scipy.spatial import cKDTree
    w, h = SIZE
    ys, xs = np.mgrid[0:h, 0:w]
    centres = np.stack([xs.ravel() + 0.5, ys.ravel() + 0.5], axis=1)
    distance, _ = cKDTree(scene_points).query(centres)
    held = (distance >= HELD_OUT_DISTANCE).reshape(h, w)
    lattice = np.zeros_like(held)
    lattice[stride // 2::stride, stride // 2::stride] = True
    y, x = np.nonzero(held & lattice)
    return np.stack([x, y], axis=1), int(held.sum())


def pareto(times, errors) -> list[int]:
    """Indices of the runs no other run beats in both time and error (ties: the first), by time."""
    order = sorted(range(len(times)), key=lambda i: (times[i], errors[i]))
    front, best = [], np.inf
    for i in order:
        if errors[i] < best:
            front.append(i)
            best = errors[i]
    return front


def run_case(name: str, runs, stride: int, tmp: pathlib.Path, baseline: bool) -> dict:
    from usdfog import images
    from usdfog.fit.evaluator import Evaluator, TrialOptions
    from usdfog.fit.problem import Problem
    from usdfog.job import job_from_fields, run_fit
    from usdfog.render import Renderer, RenderOptions
    from usdfog.usd.read import read_fit_settings, read_scene, read_stage
    from usdfog.usd.stage import open_stage

    folder = ROOT / "examples" / name
    stage_path, look, patterns = folder / f"{name}.usda", folder / "look.usda", folder / "fit.usda"
    truth = read_scene(stage_path, layers=[look])
    started = time.perf_counter()
    truth_renderer = Renderer(truth, *SIZE, RenderOptions(steps=TRUTH_STEPS))
    target = tmp / f"{name}_truth.exr"
    images.write_image(target, truth_renderer.render(steps=REFERENCE_STEPS))
    log(f"{name}: target rendered at {SIZE[0]}x{SIZE[1]}, {REFERENCE_STEPS} steps, in {time.perf_counter() - started:.1f} s")

    # The baseline's trials (whole frame, 400 steps, every trial), and the samples' scene points.
    stage = open_stage(stage_path, [patterns])
    settings = read_fit_settings(stage)
    scene = read_stage(stage, camera=settings.camera)
    started = time.perf_counter()
    problem = Problem(scene, settings, images.read_target(target))
    scene_points, fit_lights = problem.scene_points.copy(), set(problem.fit_lights)
    trial_seconds = []
    with Evaluator(problem, TrialOptions(mode="full", steps=TRUTH_STEPS)) as evaluator:
        setup = time.perf_counter() - started
        for _ in range(BASELINE_TRIALS if baseline else 0):
            started = time.perf_counter()
            problem.residuals(evaluator.radiance(scene.medium, scene.lights))
            trial_seconds.append(time.perf_counter() - started)
            log(f"{name}: full-frame trial {len(trial_seconds)}/{BASELINE_TRIALS}: {trial_seconds[-1]:.2f} s")

    # One discarded fit first, so that no timed run pays the one-off shader compilation (llvmpipe JIT).
    started = time.perf_counter()
    def fit_case(out, method, trials, steps, **options) -> dict:
        return run_fit(job_from_fields(dict(stage=stage_path, layers=(patterns,), target=target, out=out,
                                            method=method, trials=trials, steps=steps, **options))).to_json()

    fit_case(tmp / f"{name}_warm-up.usda", "least-squares", "table", 32, max_evals=100)
    log(f"{name}: warm-up fit (not counted) {time.perf_counter() - started:.2f} s")

    pixels, held_count = held_out_pixels(scene_points, stride)
    truth_display = images.display_encode(truth_renderer.render_pixels(pixels))
    rows = []
    for k, (method, mode, steps) in enumerate(runs):
        out = tmp / f"{name}_{mode}_{steps}_{method}.usda"
        summary = fit_case(out, method, mode, steps)
        fitted = read_scene(stage_path, layers=[out])
        assert [l.path for l in fitted.lights] == [l.path for l in truth.lights]
        undetermined = set(summary["undetermined"])
        p_err, compared = parameter_error(truth, fitted, fit_lights, undetermined)
        rendered = truth_renderer.render_pixels(pixels, fitted.lights, fitted.medium)
        held_rms = float(np.sqrt(np.mean((images.display_encode(rendered) - truth_display) ** 2)))
        row = dict(case=name, method=method, trials=mode, steps_asked=steps, steps=summary["model"]["steps"],
                   evaluations=summary["evaluations"], seconds=summary["seconds"], param_error=p_err,
                   compared=compared, undetermined=len(undetermined), held_out=held_rms,
                   status=summary["status"])
        rows.append(row)
        log(f"{name} [{k + 1}/{len(runs)}] {method:13s} {mode:6s} steps {steps_label(steps, row['steps']):>8s}: "
            f"{row['seconds']:7.2f} s, {row['evaluations']:5d} evals, param {100 * p_err:6.2f}%, "
            f"held-out {255 * held_rms:.3g}/255, {len(undetermined)} undetermined, {row['status']}")
    truth_renderer.release()

    front = pareto([r["seconds"] for r in rows], [r["held_out"] for r in rows])
    for i, row in enumerate(rows):
        row["pareto"] = i in front
    result = dict(name=name, rows=rows, front=front, held_count=held_count, rendered=len(pixels),
                  setup=setup, trial_seconds=trial_seconds, lights=len(truth.lights))
    proxy = next((r for r in rows if (r["method"], r["trials"], r["steps_asked"]) == BASELINE_PROXY), None)
    default = next((r for r in rows if (r["method"], r["trials"], r["steps_asked"]) == DEFAULT), None)
    if trial_seconds and proxy is not None:
        per_trial = float(np.mean(trial_seconds))
        result["baseline"] = dict(per_trial=per_trial, evaluations=proxy["evaluations"],
                                  seconds=per_trial * proxy["evaluations"], param_error=proxy["param_error"],
                                  held_out=proxy["held_out"], undetermined=proxy["undetermined"])
    if default is not None:   # the default's wall time again, for a median (one run is one draw of the load)
        default = dict(default, repeats=[default["seconds"]] + [
            fit_case(tmp / f"{name}_default.usda", *DEFAULT)["seconds"]
            for _ in range(DEFAULT_REPEATS - 1)])
        log(f"{name}: default wall times {', '.join(f'{t:.2f}' for t in default['repeats'])} s")
    result["default"] = default
    return result


# -- outputs ---------------------------------------------------------------------------------------

def markdown(cases, header: list[str]) -> str:
    lines = ["## usdfog fits: speed against accuracy", "", *header, "",
             "| case | method | trials | steps | evaluations | wall s | param error | undetermined "
             "| held-out RMS (/255) | Pareto front |",
             "|---|---|---|---:|---:|---:|---:|---:|---:|:---:|"]
    for case in cases:
        for r in case["rows"]:
            lines.append(f"| {r['case']} | {r['method']} | {r['trials']} | {steps_label(r['steps_asked'], r['steps'])} "
                         f"| {r['evaluations']} | {r['seconds']:.2f} | {100 * r['param_error']:.3g}% "
                         f"| {r['undetermined']} | {255 * r['held_out']:.3g} | {'yes' if r['pareto'] else 'no'} |")
        b = case.get("baseline")
        if b:
            lines.append(f"| {case['name']} | nelder-mead | full | 400 | {b['evaluations']} "
                         f"| **{b['seconds']:.0f}** (estimated) | {100 * b['param_error']:.3g}% | {b['undetermined']} "
                         f"| {255 * b['held_out']:.3g} | (not ranked) |")
    lines += ["", "### The thesis' baseline against the default configuration", ""]
    for case in cases:
        b, d = case.get("baseline"), case["default"]
        trials = ", ".join(f"{s:.2f}" for s in case["trial_seconds"])
        if b:
            lines.append(f"- **{case['name']}** baseline (`--trials full --steps 400`, nelder-mead, whole frame "
                         f"every trial): {b['per_trial']:.2f} s per trial ({len(case['trial_seconds'])} "
                         f"timed: {trials}; the full-frame set-up took {case['setup']:.2f} s more, not counted) "
                         f"x {b['evaluations']} evaluations (those of the nelder-mead run on table trials at 400 "
                         f"steps, the same trials up to rounding) = **{b['seconds']:.0f} s, estimated (trials timed x "
                         f"evaluations)**; param error {100 * b['param_error']:.3g}%, held-out "
                         f"{255 * b['held_out']:.3g}/255.")
        if b and d:
            repeats = d.get("repeats", [d["seconds"]])
            median = float(np.median(repeats))
            lines.append(f"  Default (least-squares, table trials, automatic steps = {d['steps']}): "
                         f"**{median:.2f} s median wall time** over {len(repeats)} runs "
                         f"({min(repeats):.2f}-{max(repeats):.2f} s), {d['evaluations']} evaluations, "
                         f"param error {100 * d['param_error']:.3g}%, held-out {255 * d['held_out']:.3g}/255: "
                         f"**{b['seconds'] / median:.0f}x faster** than the estimated baseline, held-out error "
                         f"{b['held_out'] / d['held_out']:.3g}x lower.")
        elif not b:
            lines.append(f"- **{case['name']}**: no baseline in this run (`--quick`, or its exact "
                         "nelder-mead 400-step run is not in the grid).")
    return "\n".join(lines)


def chart(cases, path: pathlib.Path, title: str):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib import ticker
    from matplotlib.lines import Line2D

    fig, axes = plt.subplots(len(cases), 2, figsize=(15, 6.2 * len(cases)), squeeze=False)
    for row_axes, case in zip(axes, cases):
        rows, b = case["rows"], case.get("baseline")
        times = [r["seconds"] for r in rows]
        xs = times + ([b["seconds"]] if b else [])
        xlo, xhi = min(xs + [THESIS[0][0]]) / 1.6, max(xs + [THESIS[-1][0]]) * 1.8
        for ax, key, label in ((row_axes[0], "held_out", "held-out RMS error (8-bit steps)"),
                               (row_axes[1], "param_error", "parameter error (max relative, %)")):
            scale = 255.0 if key == "held_out" else 100.0
            # A log axis has no 0: an exact answer would sit at a floor, drawn in a grey band.
            everything = [r[key] * scale for r in rows + ([b] if b else [])]
            positive = [v for v in everything if v > 0]
            floor = min(positive) / 4 if positive else 1e-6
            values = [max(r[key] * scale, floor) for r in rows]
            if len(positive) < len(everything):
                ax.axhspan(floor / 1.4, floor * 1.4, color="0.9", zorder=0)
                ax.text(xlo * 1.08, floor * 1.5, f"exactly 0 (drawn at {floor:.2g})", ha="left", va="bottom",
                        fontsize=7.5, color="0.35")
            for thesis_s, _ in THESIS:
                ax.axvline(thesis_s, color="0.45", lw=1, ls=":", zorder=1)
            front = pareto(times, values)
            fx, fy = [times[i] for i in front], [values[i] for i in front]
            ax.step(fx + [xhi], fy + [fy[-1]], where="post", color="crimson", lw=1.6, alpha=0.7, zorder=2,
                    label="Pareto front")
            for r, t, v in zip(rows, times, values):
                is_default = (r["method"], r["trials"], r["steps_asked"]) == DEFAULT
                ax.scatter(t, v, s=90 if is_default else 55, marker=MARKERS[r["method"]], color=COLOURS[r["trials"]],
                           edgecolors="black" if is_default else "none", linewidths=1.8, zorder=3, alpha=0.85)
                ax.annotate(steps_label(r["steps_asked"], r["steps"]), (t, v),     # auto below: it often
                            xytext=(4, 3) if r["steps_asked"] else (4, -9),       # coincides with its N
                            textcoords="offset points", fontsize=7, color="0.25")
            if b:
                bv = max(b[key] * scale, floor)
                ax.scatter(b["seconds"], bv, s=260, marker="*", color="black", zorder=4, clip_on=False)
                ax.annotate(f"thesis' way: full-frame trials,\n400 steps, nelder-mead\n(estimated: "
                            f"{BASELINE_TRIALS} trial{'s' * (BASELINE_TRIALS != 1)} timed x {b['evaluations']} evals)",
                            (b["seconds"], bv), xytext=(-12, 14), textcoords="offset points", ha="right",
                            fontsize=8)
            d = case["default"]
            if d:
                ax.annotate("default", (d["seconds"], max(d[key] * scale, floor)), xytext=(-6, -13),
                            textcoords="offset points", ha="right", fontsize=8, weight="bold")
            ax.set_xscale("log")
            ax.set_yscale("log")
            ax.set_xlim(xlo, xhi)
            for axis in (ax.xaxis, ax.yaxis):
                axis.set_major_formatter(ticker.FuncFormatter(lambda v, _: f"{v:g}"))
                axis.set_minor_formatter(ticker.NullFormatter())
            top = ax.secondary_xaxis("top")
            top.xaxis.set_major_locator(ticker.FixedLocator([t for t, _ in THESIS]))
            top.xaxis.set_major_formatter(ticker.FixedFormatter([f"{what}\n{t:g} s" for t, what in THESIS]))
            top.xaxis.set_minor_locator(ticker.NullLocator())
            top.tick_params(labelsize=7.5, labelcolor="0.3")
            top.set_xlabel("thesis, GTX 670 (Table 5.1 fit times)", fontsize=8, color="0.3", labelpad=2)
            lo, hi = ax.get_ylim()
            if hi / lo < 100:     # two decades or less: label the 2s and 5s too
                ax.yaxis.set_minor_locator(ticker.LogLocator(subs=(2.0, 5.0)))
                ax.yaxis.set_minor_formatter(ticker.FuncFormatter(lambda v, _: f"{v:g}"))
            ax.set_xlabel("wall time of the whole fit job, s (log; estimated for the star)")
            ax.set_ylabel(label + ", log")
            ax.set_title(f"{case['name']} ({case['lights']} light{'s' * (case['lights'] != 1)}, "
                         f"{CASES[case['name']].split('; ')[1]}): {label.split(' (')[0]}", fontsize=11, pad=6)
            ax.grid(True, which="major", alpha=0.3)
            ax.grid(True, which="minor", alpha=0.08)
    handles = [Line2D([], [], ls="", marker="s", color=COLOURS[m], markersize=9, label=f"trials {m}") for m in MODES]
    handles += [Line2D([], [], ls="", marker=MARKERS[m], color="0.4", markersize=9, label=m) for m in METHODS]
    handles += [Line2D([], [], ls="", marker="o", color="white", markeredgecolor="black", markeredgewidth=1.5,
                       markersize=9, label="default: least-squares, table, auto steps"),
                Line2D([], [], ls="", marker="*", color="black", markersize=13, label="thesis' way (estimated)"),
                Line2D([], [], color="crimson", lw=1.6, label="Pareto front (time vs the panel's error)"),
                Line2D([], [], color="0.45", lw=1, ls=":", label="thesis, GTX 670: Table 5.1 fit times")]
    fig.legend(handles=handles, loc="upper center", ncol=4, fontsize=9, frameon=False, bbox_to_anchor=(0.5, 0.985))
    fig.suptitle(title, fontsize=12, y=0.999)
    fig.text(0.5, 0.004, "Labels: step count (auto→N: chosen from the tolerance). Each run is one run_fit job "
             "on a clean 600x400 target rendered from look.usda; GL context creation excluded.",
             ha="center", fontsize=8.5, color="0.3")
    fig.tight_layout(rect=(0, 0.012, 1, 0.955 if len(cases) > 1 else 0.92))
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true",
                        help="smoke check: street_lamps, table & exact, steps 64 & auto, least-squares, no baseline")
    parser.add_argument("--out-dir", type=pathlib.Path, default=ROOT / "docs")
    parser.add_argument("--stride", type=int, default=4,
                        help="render every STRIDE-th held-out pixel in x and y (1: all of them)")
    parser.add_argument("--cases", nargs="+", choices=list(CASES), default=None)
    parser.add_argument("--full-grid", action="store_true",
                        help="also run nelder-mead on exact trials (default: on table trials only)")
    parser.add_argument("--json", type=pathlib.Path, help="also write the raw measurements here")
    parser.add_argument("--replot", type=pathlib.Path, metavar="FILE.json",
                        help="redraw the chart and table from a --json file, without fitting")
    args = parser.parse_args(argv)
    if args.stride < 1:
        parser.error("--stride must be at least 1")
    args.out_dir.mkdir(parents=True, exist_ok=True)
    if args.replot:
        data = json.loads(args.replot.read_text())
    else:
        data = measure(args)
        if args.json:
            args.json.write_text(json.dumps(data, indent=1) + "\n")
    text = markdown(data["cases"], data["header"])
    print(text)
    (args.out_dir / "speed_accuracy.md").write_text(text + "\n")
    chart(data["cases"], args.out_dir / "speed_accuracy.png", data["title"])
    log(f"wrote {args.out_dir / 'speed_accuracy.md'} and {args.out_dir / 'speed_accuracy.png'}")


def measure(args) -> dict:
    cases = args.cases or (["street_lamps"] if args.quick else list(CASES))
    began, load_before, code_before = time.perf_counter(), os.getloadavg(), git_state()
    from usdfog import gl
    started = time.perf_counter()
    ctx = gl.default_context()
    context_seconds = time.perf_counter() - started
    renderer = ctx.info["GL_RENDERER"]
    log(f"GL context ({renderer}) created in {context_seconds:.2f} s: excluded from every timing")

    runs = grid(args.quick, args.full_grid)
    results = []
    with tempfile.TemporaryDirectory(prefix="usdfog-chart-") as tmp:
        for name in cases:
            results.append(run_case(name, runs, args.stride, pathlib.Path(tmp), baseline=not args.quick))
    total = time.perf_counter() - began
    load_after, code_after = os.getloadavg(), git_state()
    code = f"git {code_before}" + ("" if code_after == code_before else
                                   f" at the start, {code_after} at the end: the sources changed during the run "
                                   "(the Python modules were imported at the start; shaders are read per renderer)")

    date = datetime.datetime.now().astimezone().strftime("%Y-%m-%d %H:%M %Z")
    held = "; ".join(f"{c['name']} {c['rendered']} rendered of {c['held_count']}" for c in results)
    header = [
        f"- machine: {os.cpu_count()} CPUs ({platform.machine()}, Python {platform.python_version()}), "
        f"GL_RENDERER `{renderer}`; {date}",
        f"- code: {code}",
        f"- load average (1 min, all processes, {os.cpu_count()} CPUs) {load_before[0]:.2f} at the start, "
        f"{load_after[0]:.2f} at the end: anything well above this script's own ~1-2 means other programs "
        "inflated the wall times",
        f"- cases: clean synthetic targets, each example's stage + `look.usda` rendered at {SIZE[0]}x{SIZE[1]} "
        f"with {REFERENCE_STEPS} steps (EXR; finer than any fit's trials, so that none is compared with its "
        "own quadrature), fitted with the example's `fit.usda` patterns"
        + (" (`--quick` subset, no baseline)" if args.quick else ""),
        f"- wall s: `run_fit`'s `seconds` (stage loading to the written layer), one run each, after one "
        f"discarded warm-up fit per case; the GL context is created once per process beforehand and "
        f"excluded ({context_seconds:.2f} s here, ~0.5 s cold)",
        "- param error: max relative error over the determined fog parameters and fitted lights' emission "
        "channels (R, G, B), against `look.usda`; undetermined parameters (count in the column) are excluded",
        f"- held-out RMS: display-encoded fitted vs truth render (GL, {TRUTH_STEPS} steps), RMS over the pixels "
        f">= {HELD_OUT_DISTANCE:g} px from every pattern sample, every {args.stride}th in x and y ({held}), "
        "x 255 (8-bit steps); Pareto front: no run of the case is both faster and lower in held-out error",
        f"- total script time {total:.0f} s",
    ]
    title = (f"usdfog: fit time vs accuracy, {os.cpu_count()} CPUs + {renderer.split(' (')[0]}, {date}"
             + (" (--quick subset)" if args.quick else ""))
    return dict(cases=results, header=header, title=title, seconds=total)


if __name__ == "__main__":
    sys.exit(main())
