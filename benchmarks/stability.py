"""Stability where methods fail: many randomised fit problems per family, each optimiser on each.

    python benchmarks/stability.py [--cases N] [--other-cases N] [--jobs N] [--methods m1,m2] [--families f1,f2] [--out-dir docs]
                                   [--name stability]

A case draws hidden values (the truth) and different starting values for a row of lamps in fog
(benchmarks/scenes.py, which lists the families), renders the target from the truth, draws glow and
fog lines, and fits from the start; each case is built once and fitted by every method that runs
on it (the default on --cases seeds, the others on --other-cases). Families vary one thing each:
random starts; target noise (8-bit, +-1/255 Gaussian); LDR targets with clipped lamp cores; 1 to 8
lights (6 to 27 fitted numbers; the thesis' 7 to 35); lights of mixed kinds (sphere, spot through
ShapingAPI, a distant moon); very thin and very thick fog; starts as users leave a stage (every
`usdfog:` value at its schema fallback, the lamps alike), on each bound, and far off (extinction over
three decades, intensities 0.1x to 10x); patterns that leave parameters undetermined (glow lines
against the sky only, where albedo scales every light alike; fog lines only, which cannot see the
lamps' brightness); height fog (H over a decade) fitted from the fallbacks, on clean, noisy and
JPEG targets; density grids (an OpenVDB grid of a known analytic density, its scale over a decade)
fitted from the fallbacks likewise; and targets from an independent path tracer with multiple scattering
(usdfog.pathtrace on Mitsuba 3), where no parameter is "true".

Whether a case is determined is decided at the truth, not by the fit: the Jacobian there, with the
fit's own criterion (usdfog.fit.determinacy: 1-sigma above 5% of the working scale under 8-bit
noise), says which parameters the patterns cannot pin down. A determined case is solved when the fit
reports nothing undetermined and every fog parameter and every light's emission per channel is within
2% of the truth. An undetermined case is solved when the fit names as undetermined a parameter that
the truth's check holds too, held or as one it trades against (a valley of albedo and a lamp's
brightness is named whichever of the two the fit holds). A truth-free case is solved when the fit
lowers the held-out pixels' error (pixels 8 px or more from every sample) below the stage's as it
started. A height-fog case also records the model the fit chose and sigma_t0's and H's errors
beside the 1-sigma it reports; a grid case the scale's error beside its 1-sigma, and whether a case
that says "converged" is off by more than 3 of the sigmas it reports. Every case records the fit's
status, and the report counts the cases that say "converged" with an error above 2%. Writes
stability.md (success rate, median evaluations and seconds per method and family) and stability.json
(every case) into --out-dir (NAME.md and NAME.json with --name).
"""
from __future__ import annotations

import argparse
import concurrent.futures
import json
import multiprocessing
import os
import pathlib
import platform
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import scenes  # noqa: E402

# Optimisers, and "METHOD/OBJECTIVE" for one with the objective forced (the default is the stage's
# usdfog:fit:objective, "auto": rgb on these targets, which show the scene's own view).
METHODS = ["least-squares", "nelder-mead", "nelder-mead-adaptive", "nelder-mead-plain", "powell", "least-squares/hsv"]
# The thesis' objective runs on every case of these families too, to compare the two objectives.
COMPARE_OBJECTIVES = ("noise",)
FAMILIES = scenes.FAMILIES
TOLERANCE = 0.02
MAX_EVALS = 6000
HELD_OUT_DISTANCE = 8.0      # pixels from the nearest pattern sample
HELD_OUT_GAIN = 1.0          # truth-free families: solved when the fit lowers the held-out error


def run_seed(family: str, seed: int, methods: list[str]) -> list[dict]:
    """One case of `family` (built once), fitted by each of `methods`."""
    from usdfog.job import job_from_fields, run_fit
    from usdfog.usd.read import read_scene

    spec = FAMILIES[family]
    known = spec.get("truth_known", True)
    records = []
    with tempfile.TemporaryDirectory() as tmp:
        folder = pathlib.Path(tmp)
        stage, truth_layer, truth_scene = scenes.build_case(folder, family, spec, seed)
        held_out = None if known else HeldOut(stage)
        holds = {}
        for label in methods:
            method, _, objective = label.partition("/")
            objective = objective or None
            if objective not in holds:
                holds[objective] = truth_holds(stage, truth_layer, objective) if known else []
            hidden = holds[objective]
            out = folder / f"fit-{label.replace('/', '-')}.usda"
            record = dict(family=family, seed=seed, method=label, determined=not hidden, hidden=hidden,
                          truth_known=known)
            started = time.perf_counter()
            try:
                summary = run_fit(job_from_fields(dict(stage=stage, method=method, objective=objective, steps=scenes.STEPS,
                                                        out=out, max_evals=MAX_EVALS))).to_json()
            except Exception as exc:  # a method that crashes is a failure of that method, recorded
                records.append(dict(record, success=False, consistent=False, error=f"{type(exc).__name__}: {exc}",
                                    seconds=time.perf_counter() - started, evaluations=0, max_error=None,
                                    undetermined=[], trades=[], status="crashed"))
                continue
            held = sorted(summary["undetermined"])
            trades = sorted({n for u in summary["undetermined"].values() for n in u["with"]} - set(held))
            sigma = max((u["relative"] for u in summary["uncertainty"].values()), default=0.0)
            record.update(evaluations=summary["evaluations"], seconds=summary["seconds"], undetermined=held,
                          trades=trades, status=summary["status"], steps=summary["model"]["steps"],
                          max_sigma=float(sigma), objective=summary["objective"]["final"],
                          threshold=summary["objective"]["threshold"])
            fitted = read_scene(stage, layers=[out])
            if not known:
                before, after = held_out.error(None), held_out.error(fitted)
                record.update(held_out_before=before, held_out_after=after, max_error=None,
                              success=bool(after <= HELD_OUT_GAIN * before), consistent=bool(after < before))
            else:
                error = max_error(fitted, truth_scene)
                if hidden:
                    success = consistent = bool(set(held + trades) & set(hidden))
                else:
                    success = not held and error <= TOLERANCE
                    # Under target noise no estimator beats its own uncertainty: within 3 sigma of what it reports.
                    consistent = not held and error <= max(TOLERANCE, 3 * sigma)
                record.update(max_error=float(error), success=bool(success), consistent=bool(consistent),
                              max_z=max_z(fitted, truth_scene, summary["uncertainty"]))
                if truth_scene.medium.height:
                    record.update(height_record(fitted, truth_scene, summary))
                if truth_scene.medium.grid is not None:
                    record.update(grid_record(fitted, truth_scene, summary))
            records.append(record)
    return records


def max_error(fitted, truth) -> float:
    """The largest relative error over the fog's three values (and its height falloff H, where the
    truth is height fog) and every light's emission channels."""
    errors = [abs(getattr(fitted.medium, a) / getattr(truth.medium, a) - 1) for a in ("extinction", "albedo", "ambient")]
    if truth.medium.height:
        errors.append(abs(fitted.medium.height_falloff / truth.medium.height_falloff - 1))
    for got, want in zip(fitted.lights, truth.lights):
        errors += list(np.abs(got.emission / want.emission - 1))
    return float(max(errors))


def height_record(fitted, truth, summary: dict) -> dict:
    """A height-fog case's model choice, and sigma_t0's and H's errors beside the 1-sigma the fit
    reports for them (relative; None where it reports none: H held, or uniform fog kept)."""
    from usdfog.fit.height import falloff_name
    from usdfog.fit.params import medium_names
    fog = summary["model"].get("fog") or {}
    sigma = lambda name: summary["uncertainty"].get(name, {}).get("relative")
    h = falloff_name(truth.medium.path)
    return dict(fog_model=fog.get("model"), fog_why=fog.get("why"), falloff_truth=truth.medium.height_falloff,
                falloff_fitted=fitted.medium.height_falloff,
                falloff_error=fitted.medium.height_falloff / truth.medium.height_falloff - 1, falloff_sigma=sigma(h),
                extinction_error=fitted.medium.extinction / truth.medium.extinction - 1,
                extinction_sigma=sigma(medium_names(truth.medium)[0]))


def grid_record(fitted, truth, summary: dict) -> dict:
    """A density-grid case's scale (usdfog:density:scale, the fitted sigma_t) and its error beside the
    1-sigma the fit reports for it (relative; None where it reports none: the scale held)."""
    from usdfog.fit.params import medium_names
    u = summary["uncertainty"].get(medium_names(truth.medium)[0], {})
    return dict(scale_truth=truth.medium.extinction, scale_fitted=fitted.medium.extinction,
                scale_error=fitted.medium.extinction / truth.medium.extinction - 1, scale_sigma=u.get("relative"))


def max_z(fitted, truth, uncertainty: dict) -> float:
    """The largest |fitted - truth| / sigma over the fitted parameters, sigma as the fit reports it
    from the target's noise (in each parameter's own terms: emission mean and colour log-ratios)."""
    from usdfog.fit.height import falloff_name
    from usdfog.fit.params import emission_names, medium_names, ratios

    def values(scene):
        out = dict(zip(medium_names(scene.medium), (scene.medium.extinction, scene.medium.albedo,
                                                           scene.medium.ambient)))
        out[falloff_name(scene.medium.path)] = scene.medium.height_falloff
        for light in scene.lights:
            out.update(zip(emission_names(light.path), ratios(light.emission)))
        return out
    got, want = values(fitted), values(truth)
    return float(max((abs(got[n] - want[n]) / u["sigma"] for n, u in uncertainty.items() if u["sigma"] > 0),
                     default=np.nan))


class HeldOut:
    """Display-referred RMS difference from the target over the pixels no pattern sample reads (at
    least HELD_OUT_DISTANCE px from every sample), for the stage's values or fitted ones. The target
    is a path tracer's, with Monte Carlo noise and fireflies that would otherwise dominate both
    errors alike: it is compared through a 5x5 median per channel."""

    def __init__(self, stage):
        from scipy import ndimage
        from scipy.spatial import cKDTree

        from usdfog.fit.problem import Problem
        from usdfog.images import read_target
        from usdfog.usd import read
        from usdfog.usd.stage import open_stage

        composed = open_stage(stage)
        self.settings = read.read_fit_settings(composed)
        self.scene = read.read_stage(composed)
        self.target = read_target(self.settings.target)
        self.reference = ndimage.median_filter(self.target.display, size=(5, 5, 1))
        points = Problem(self.scene, self.settings, self.target).scene_points
        w, h = self.target.size
        ys, xs = np.mgrid[0:h, 0:w]
        distance, _ = cKDTree(points).query(np.stack([xs.ravel() + 0.5, ys.ravel() + 0.5], axis=1))
        self.mask = (distance >= HELD_OUT_DISTANCE).reshape(h, w)

    def error(self, fitted) -> float:
        from usdfog.images import display_encode
        from usdfog.render import Renderer, RenderOptions
        scene = self.scene if fitted is None else fitted
        with Renderer(scene, *self.target.size, RenderOptions(steps=scenes.STEPS)) as renderer:
            display = display_encode(renderer.render())
        return float(np.sqrt(np.mean((display[self.mask] - self.reference[self.mask]) ** 2)))


def truth_holds(stage, truth_layer, objective: str | None = None) -> list[str]:
    """The parameters the patterns leave undetermined at the truth (what a perfect fit should hold),
    under the stage's objective or `objective`."""
    import dataclasses

    from usdfog.fit.determinacy import to_hold
    from usdfog.fit.evaluator import Evaluator, TrialOptions
    from usdfog.fit.params import ParameterSpace
    from usdfog.fit.problem import Problem
    from usdfog.fit.solve import TrialCounter
    from usdfog.images import read_target
    from usdfog.usd import read
    from usdfog.usd.stage import open_stage

    composed = open_stage(stage, [truth_layer])
    scene = read.read_stage(composed)
    settings = read.read_fit_settings(composed)
    if objective:
        settings = dataclasses.replace(settings, objective=objective)
    problem = Problem(scene, settings, read_target(settings.target))
    with Evaluator(problem, TrialOptions(steps=scenes.STEPS)) as evaluator:
        space = ParameterSpace.build(scene, problem.fit_lights, ambient_scale=problem.ambient_scale())
        J = TrialCounter(problem, evaluator, 10 ** 9, None).jacobian_function(space)(space.initial())
        return list(to_hold(space.names, J))


def _run(args):
    return run_seed(*args)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--cases", type=int, default=10, help="cases per family for the default method")
    parser.add_argument("--other-cases", type=int, default=2, help="cases per family for the other methods")
    parser.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--methods", default=",".join(METHODS))
    parser.add_argument("--families", default=",".join(FAMILIES))
    parser.add_argument("--out-dir", type=pathlib.Path, default=pathlib.Path("docs"))
    parser.add_argument("--name", default="stability", help="the files' stem: NAME.md and NAME.json")
    args = parser.parse_args(argv)
    methods, families = args.methods.split(","), args.families.split(",")
    if any(FAMILIES[f].get("grid") for f in families):
        # The grid families write their grids with OpenVDB ($USDFOG_BLENDER_PYTHON): found missing
        # here, not by every worker's case after the others' minutes.
        from usdfog.vdb import GridError
        with tempfile.TemporaryDirectory() as tmp:
            try:
                scenes.write_grid(pathlib.Path(tmp) / "probe.vdb")
            except GridError as exc:
                print(f"stability.py: error: the grid families need OpenVDB: {exc}", file=sys.stderr)
                return 2
    from usdfog.fit.solve import FitOptions
    default = FitOptions().method
    def runs(method, family, seed):
        if method == default or seed < args.other_cases:
            return True
        return "/" in method and family in COMPARE_OBJECTIVES and seed < args.cases
    work = [(f, seed, [m for m in methods if runs(m, f, seed)])
            for f in families for seed in range(max(args.cases, args.other_cases))]
    started = time.perf_counter()
    with concurrent.futures.ProcessPoolExecutor(args.jobs, mp_context=multiprocessing.get_context("spawn")) as pool:
        results = [r for records in pool.map(_run, work) for r in records]
    elapsed = time.perf_counter() - started
    args.out_dir.mkdir(parents=True, exist_ok=True)
    (args.out_dir / f"{args.name}.json").write_text(json.dumps(results, indent=1) + "\n")
    text = report(results, methods, families, elapsed, args)
    (args.out_dir / f"{args.name}.md").write_text(text)
    print(text)
    return 0


def report(results, methods, families, elapsed, args) -> str:
    from usdfog import gl
    cell = {}
    for r in results:
        cell.setdefault((r["family"], r["method"]), []).append(r)
    lines = ["# Stability suite", "",
             f"{args.cases} random cases per family for the default method, {args.other_cases} for the others; "
             f"{len(results)} fits in "
             f"{elapsed:.0f} s on {os.cpu_count()} CPUs ({platform.machine()}, GL `{gl.create_context().info['GL_RENDERER']}`), "
             f"{args.jobs} worker processes. Success: determined families, every fog parameter and light emission "
             f"channel within {TOLERANCE:.0%} of the truth and nothing reported undetermined; undetermined families, "
             "the parameters the patterns cannot see named as undetermined; truth-free families, the held-out "
             "pixels' error below the unfitted stage's. Cells: successes/cases, median "
             "evaluations, median seconds per fit (the whole job, stage loading included).", "",
             "| family | " + " | ".join(methods) + " |", "|---|" + "---|" * len(methods)]
    for f in families:
        row = [f]
        for m in methods:
            rs = cell.get((f, m), [])
            ok = sum(r["success"] for r in rs)
            row.append(f"{ok}/{len(rs)}, {np.median([r['evaluations'] for r in rs]):.0f} ev, "
                       f"{np.median([r['seconds'] for r in rs]):.2f} s" if rs else "")
        lines.append("| " + " | ".join(row) + " |")
    lines += ["", "| method | determined cases solved | ... or within 3 sigma of their reported uncertainty | "
              "undetermined cases named | truth-free cases whose held-out error fell | converged with an error "
              f"above {TOLERANCE:.0%} | median evaluations | median s |", "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for m in methods:
        mine = [r for r in results if r["method"] == m]
        det = [r for r in mine if r["truth_known"] and r["determined"]]
        und = [r for r in mine if r["truth_known"] and not r["determined"]]
        free = [r for r in mine if not r["truth_known"]]
        wrong = [r for r in det if r["status"] == "converged" and (r["max_error"] or 0) > TOLERANCE]
        def rate(rs, key="success"):
            ok = sum(r[key] for r in rs)
            return f"{ok}/{len(rs)} ({100 * ok / max(len(rs), 1):.0f}%)"
        lines.append(f"| {m} | {rate(det)} | {rate(det, 'consistent')} | {rate(und)} | {rate(free)} | {len(wrong)} | "
                     f"{np.median([r['evaluations'] for r in mine]):.0f} | "
                     f"{np.median([r['seconds'] for r in mine]):.2f} |")
    from usdfog.fit.solve import FitOptions
    default = FitOptions().method
    compared = [r for r in results if r["family"] in COMPARE_OBJECTIVES and r["method"].startswith(default)]
    if any("/" in r["method"] for r in compared):
        lines += ["", "## The objectives on noisy targets", "",
                  f"The {', '.join(COMPARE_OBJECTIVES)} family fitted by {default} under the default objective (the "
                  "stage's `auto`: rgb, since these targets show the scene's own view) and under the thesis' (hsv), "
                  "case by case. sigma: the largest 1-sigma the fit reports from the target's noise (relative); "
                  "error / sigma: the largest over the case's parameters (about 2 for a calibrated sigma over "
                  "a case's 12 parameters).", "",
                  "| objective | solved | median max error | largest max error | median sigma | median of the largest "
                  "error / sigma | median evaluations |", "|---|---:|---:|---:|---:|---:|---:|"]
        for label in sorted({r["method"] for r in compared}):
            rs = [r for r in compared if r["method"] == label]
            name = label.partition("/")[2] or "auto (rgb)"
            lines.append(f"| {name} | {sum(r['success'] for r in rs)}/{len(rs)} | "
                         f"{100 * np.median([r['max_error'] for r in rs]):.2f}% | "
                         f"{100 * max(r['max_error'] for r in rs):.2f}% | "
                         f"{100 * np.median([r['max_sigma'] for r in rs]):.2f}% | "
                         f"{np.median([r.get('max_z', np.nan) for r in rs]):.2f} | "
                         f"{np.median([r['evaluations'] for r in rs]):.0f} |")
    free = [r for r in results if not r["truth_known"]]
    if free:
        lines += ["", "## Truth-free cases: held-out error against the target (display RMS, /255)", "",
                  "Targets path-traced with multiple scattering (usdfog.pathtrace, Mitsuba 3); the truth's parameters "
                  "are not what the model's single scattering plus ambient needs, so the score is the held-out "
                  "pixels' error of the stage as it started and as fitted.", "",
                  "| seed | method | before | after | status |", "|---:|---|---:|---:|---|"]
        for r in free:
            if "held_out_after" in r:
                lines.append(f"| {r['seed']} | {r['method']} | {255 * r['held_out_before']:.2f} "
                             f"| {255 * r['held_out_after']:.2f} | {r['status']} |")
    height = [r for r in results if "fog_model" in r]
    if height:
        pct = lambda v: "-" if v is None else f"{100 * v:+.3f}%"
        sig = lambda v: "-" if v is None else f"{100 * v:.3f}%"
        lines += ["", "## Height fog: errors beside the reported 1-sigma", "",
                  "Targets of height fog (H drawn over a decade), fitted from the schema fallbacks (uniform fog of "
                  "extinction 0). model: what the fit chose (`model.fog`); sigma: the relative 1-sigma it reports "
                  "(the joint one, H's with the rest); max error / z: over every fitted value, H included.", "",
                  "| family | seed | method | H truth | model | H error | H sigma | sigma_t0 error | sigma_t0 sigma "
                  "| max error | max z | status |", "|---|---:|---|---:|---|---:|---:|---:|---:|---:|---:|---|"]
        for r in height:
            lines.append(f"| {r['family']} | {r['seed']} | {r['method']} | {r['falloff_truth']:.3g} | {r['fog_model']} "
                         f"| {pct(r['falloff_error'])} | {sig(r['falloff_sigma'])} | {pct(r['extinction_error'])} "
                         f"| {sig(r['extinction_sigma'])} | {100 * r['max_error']:.3f}% | {r['max_z']:.2f} "
                         f"| {r['status']} |")
        lines += ["", "Per family: the RMS of error / sigma (1 where the sigmas are right) for sigma_t0 and H over the "
                  "cases that report both, and the cases that say \"converged\" with a value more than 3 of its "
                  "sigmas off (max z > 3) or more than 2% off.", "",
                  "| family | cases | height kept | within 2% | converged, max z > 3 | converged, error > 2% "
                  "| RMS z sigma_t0 | RMS z H | RMS max z |", "|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
        for family in dict.fromkeys(r["family"] for r in height):
            rs = [r for r in height if r["family"] == family]
            both = [r for r in rs if r["extinction_sigma"] and r["falloff_sigma"]]
            rms = lambda zs: f"{float(np.sqrt(np.mean(np.square(zs)))):.2f}" if len(zs) else "-"
            lines.append(f"| {family} | {len(rs)} | {sum(r['fog_model'] == 'height' for r in rs)} "
                         f"| {sum(r['max_error'] <= TOLERANCE for r in rs)} "
                         f"| {sum(r['status'] == 'converged' and r['max_z'] > 3 for r in rs)} "
                         f"| {sum(r['status'] == 'converged' and r['max_error'] > TOLERANCE for r in rs)} "
                         f"| {rms([r['extinction_error'] / r['extinction_sigma'] for r in both])} "
                         f"| {rms([r['falloff_error'] / r['falloff_sigma'] for r in both])} "
                         f"| {rms([r['max_z'] for r in rs if np.isfinite(r['max_z'])])} |")
    grid = [r for r in results if "scale_truth" in r]
    if grid:
        pct = lambda v: "-" if v is None else f"{100 * v:+.4f}%"
        sig = lambda v: "-" if v is None else f"{100 * v:.4f}%"
        z = lambda r: r.get("max_z") if r.get("max_z") is not None and np.isfinite(r["max_z"]) else None
        within = lambda r: (r["max_error"] or 0) <= TOLERANCE
        wrong = [r for r in grid if r["status"] == "converged" and z(r) is not None and z(r) > 3]
        lines += ["", "## Density grids: errors beside the reported 1-sigma", "",
                  "Targets of a density grid (benchmarks/scenes.py `bank`, usdfog:density:scale drawn "
                  "log-uniform over 0.4-4), fitted from the schema fallbacks (scale 1, albedo 1, ambient 0, white "
                  "lamps). sigma: the relative 1-sigma the fit reports for the scale; max error / max z: over every "
                  "fitted value (max z: |fitted - truth| / sigma, the largest over the parameters).", "",
                  f"{sum(map(within, grid))}/{len(grid)} within {TOLERANCE:.0%} (every value); "
                  f"{sum(1 for r in grid if z(r) is not None and z(r) <= 3)}/{len(grid)} within 3 sigma (every "
                  f"fitted value); converged with an error above 3 sigma: {len(wrong)}"
                  + (" (" + ", ".join(f"{r['family']} seed {r['seed']}" for r in wrong) + ")" if wrong else "")
                  + ".", "",
                  "| family | seed | method | scale truth | scale error | scale sigma | max error | max z "
                  "| undetermined | status |", "|---|---:|---|---:|---:|---:|---:|---:|---|---|"]
        for r in grid:
            lines.append(f"| {r['family']} | {r['seed']} | {r['method']} | {r['scale_truth']:.3g} "
                         f"| {pct(r['scale_error'])} | {sig(r['scale_sigma'])} | {100 * r['max_error']:.4f}% "
                         f"| {'-' if z(r) is None else f'{z(r):.2f}'} "
                         f"| {', '.join(n.replace('/World/', '') for n in r['undetermined']) or '-'} | {r['status']} |")
    failures = [r for r in results if not r["success"]]
    lines += ["", f"## Failures ({len(failures)})", "",
              "| family | seed | method | case | max error | fit held (trades against) | truth holds | status |",
              "|---|---:|---|---|---:|---|---|---|"]
    short = lambda names: ", ".join(n.replace("/World/", "") for n in names)
    for r in failures:
        err = f"{r['max_error']:.3g}" if r.get("max_error") is not None else r.get("error", "")
        trades = f" ({short(r['trades'])})" if r.get("trades") else ""
        lines.append(f"| {r['family']} | {r['seed']} | {r['method']} | {'determined' if r['determined'] else 'undetermined'} "
                     f"| {err} | {short(r['undetermined'])}{trades} | {short(r['hidden'])} | {r.get('status', '')} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.exit(main())
