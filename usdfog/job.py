"""A fit job end to end, as the CLI and pipeline/ run it: read, fit, write, report.

Inputs are never modified: their content hashes are taken before and checked after. Outputs are
validated before any work, and each is written whole or not at all.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
import pathlib
import time

from . import __version__
from .errors import InputError, OutputError, SceneError
from .fit import FitOptions, fit
from .images import check_output, read_target
from .patterns import filter_orders
from .problem import Problem
from .usd import read as usd_read
from .usd import write as usd_write
from .usd.stage import open_stage

LAYER_FORMATS = (".usda", ".usdc", ".usd")
LIGHT_UNITS = ("SphereLight: radiant intensity I = pi r^2 L (L/4 with inputs:normalize), "
               "L = intensity * 2^exposure * color; DistantLight: illuminance E = L (normalize or angle 0)")


@dataclasses.dataclass(frozen=True)
class FitJob:
    stage: pathlib.Path
    target: pathlib.Path | None = None
    target_colorspace: str | None = None
    layers: tuple[pathlib.Path, ...] = ()
    out: pathlib.Path | None = None
    into: pathlib.Path | None = None
    max_evals: int = 6000
    method: str = "least-squares"
    steps: int | None = None       # None: chosen from the tolerance (400 for --trials full)
    trials: str = "table"
    time: float | None = None
    report: pathlib.Path | None = None


def _sha256(path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def default_output(stage: pathlib.Path) -> pathlib.Path:
    return stage.with_name(f"{stage.name.rsplit('.', 1)[0]}.fogfit.usda")


def _check_outputs(job: FitJob, inputs: list[pathlib.Path]) -> pathlib.Path:
    out = pathlib.Path(job.out) if job.out else default_output(pathlib.Path(job.stage))
    check_output(out, LAYER_FORMATS)
    real_inputs = {os.path.realpath(p) for p in inputs}
    if os.path.realpath(out) in real_inputs:
        raise OutputError(f"--out {out}: is one of the inputs; usdfog never overwrites its inputs")
    if job.report is not None:
        report = pathlib.Path(job.report)
        if report.exists() and not report.is_dir():
            raise OutputError(f"--report {report}: exists and is not a directory")
        if not (report if report.exists() else report.parent if str(report.parent) else pathlib.Path(".")).is_dir():
            raise OutputError(f"--report {report}: its parent directory does not exist")
    return out


def _overrides(result) -> dict[str, dict[str, object]]:
    """prim path -> {attribute: value} for what the layer writes."""
    out: dict[str, dict[str, object]] = {}
    for name, value in result.written.items():
        prim, attr = name.split(".", 1)
        out.setdefault(prim, {})[attr] = value
    return out


def model_report(problem) -> dict:
    """What the fit chose to model, for --json and the layer's provenance."""
    return {
        "trials": problem.trials,
        "steps": problem.steps,
        "stepError": problem.step_error,
        "shadows": problem.renderer.shadowed,
        "lightsUsed": list(problem.lights_used),
        "pixels": int(len(problem.pixels)),
        "samples": int(problem.objective.size),
        "targetNoise": problem.target.noise,
        "filter": _filter_name(problem),
    }


def _trades(undetermined: dict) -> str:
    return f" (it trades against {', '.join(undetermined['with'])})" if undetermined["with"] else ""


def _filter_name(problem) -> str:
    luma, chroma = problem.filter
    if not luma and not chroma:
        return "bilinear"
    jpeg = problem.target.subsampling is not None
    why = [f"JPEG ({problem.target.subsampling})"] if jpeg else []
    if problem.filter != filter_orders(0.0, jpeg):     # the noise widened the filter
        why.append(f"noise {255 * problem.target.noise:.2g}/255")
    kernels = (f"{luma + 1}x{luma + 1} binomial" if luma == chroma else
               f"luma {luma + 1}x{luma + 1}, chroma {chroma + 1}x{chroma + 1} binomial")
    return f"{' and '.join(why)}: {kernels}"


def run_fit(job: FitJob, progress=None) -> dict:
    started = time.perf_counter()
    stage_path = pathlib.Path(job.stage)
    stage = open_stage(stage_path, job.layers)
    inputs = [stage_path, *map(pathlib.Path, job.layers)]
    out = _check_outputs(job, inputs)
    settings = usd_read.read_fit_settings(stage)
    if settings is None or not settings.patterns:
        raise SceneError(f"{stage_path}: no control patterns (add some with `usdfog pattern add`)")
    target_path = pathlib.Path(job.target) if job.target else (pathlib.Path(settings.target) if settings.target else None)
    if target_path is None:
        raise InputError(f"{stage_path}: no target image: give --target or set it with `usdfog pattern settings`")
    inputs.append(target_path)
    shot = usd_write.check_shot(job.into, stage) if job.into else None
    hashes = {str(p.resolve()): _sha256(p) for p in inputs if p.is_file()}

    scene = usd_read.read_stage(stage, camera=settings.camera, time=job.time)
    target = read_target(target_path, job.target_colorspace or settings.target_colorspace)
    problem = Problem(scene, settings, target, steps=job.steps, trials=job.trials)
    try:
        result = fit(problem, FitOptions(method=job.method, max_evals=job.max_evals),
                     callback=progress)
        seconds = time.perf_counter() - started
        warnings = [f"{name}: the patterns do not determine it{_trades(u)}; kept at {u['value']:g} "
                    f"({'the stage value' if u['kept'] == 'stage' else 'where the fit left it, written'})"
                    for name, u in result.undetermined.items()]
        for light in scene.lights:
            attr = stage.GetPrimAtPath(light.path).GetAttribute("inputs:intensity")
            if f"{light.path}.inputs:intensity" in result.written and attr.GetNumTimeSamples():
                warnings.append(f"{light.path}.inputs:intensity is animated; the fitted value overrides every frame")
        provenance = {
            "version": __version__,
            "stage": str(stage_path.resolve()),
            "layers": [str(p.resolve()) for p in map(pathlib.Path, job.layers)],
            "target": str(target_path.resolve()),
            "targetColorSpace": target.colorspace,
            "sha256": hashes,
            "camera": scene.camera.path,
            "time": "default" if job.time is None else job.time,
            "method": job.method,
            "objectiveInitial": result.initial_objective,
            "objectiveFinal": result.objective,
            "evaluations": result.evaluations,
            "seconds": round(seconds, 3),
            "status": result.message,
            "undetermined": {k: f"{u['value']:.9g} (kept at the {u['kept']} value){_trades(u)}"
                             for k, u in result.undetermined.items()},
            "lightUnits": LIGHT_UNITS,
            "model": model_report(problem),
        }
        usd_write.write_fit_layer(out, stage, _overrides(result), provenance)
        if shot is not None:
            warnings += usd_write.insert_sublayer(shot, out, list(result.written))
        if job.report is not None:
            from .fit_report import write_report
            write_report(pathlib.Path(job.report), problem, result)
    finally:
        problem.close()
    for path, digest in hashes.items():
        if _sha256(path) != digest:  # a bug, never expected: say so loudly
            raise RuntimeError(f"input {path} changed during the fit")
    return {
        "output": str(out),
        "status": "converged" if result.status == 0 else "budget" if result.status == 1 else "stopped",
        "message": result.message,
        "objective": {"initial": result.initial_objective, "final": result.objective},
        "evaluations": result.evaluations,
        "seconds": time.perf_counter() - started,
        "parameters": result.x,
        "undetermined": result.undetermined,
        "uncertainty": result.uncertainty,
        "model": model_report(problem),
        "into": str(job.into) if job.into else None,
        "report": str(job.report) if job.report else None,
        "warnings": warnings,
    }
