"""A fit job end to end, as the CLI and pipeline/ run it: read, fit, write, report.

Inputs are never modified: their content hashes are taken before and checked after. Outputs are
validated before any work, and each is written whole or not at all; with `require_converged`, a fit
that did not converge writes nothing.
"""

from __future__ import annotations

import dataclasses
import difflib
import hashlib
import json
import math
import numbers
import os
import pathlib
import time

from .errors import FieldError, InputError, OutputError, SceneError
from .fit.evaluator import MODES, Evaluator, TrialOptions
from .fit.optimize import METHODS
from .fit.problem import Problem
from .fit.solve import STARTS, FitOptions, FitResult, Held, fit
from .images import check_output, read_target
from .outputs import Outputs, check_writable
from .patterns import filter_orders
from .usd import read as usd_read
from .usd import write as usd_write
from .usd.stage import open_stage, used_files

LAYER_FORMATS = (".usda", ".usdc", ".usd")
REPORT_FILES = ("contact_sheet.png", "convergence.png")
UNCERTAIN = 0.02     # a determined parameter less certain than this (1 sigma) is named in a warning


@dataclasses.dataclass(frozen=True)
class FitJob:
    """One shot's fit. The search and the trials are the options objects' own (their defaults are
    the only ones)."""

    stage: pathlib.Path
    target: pathlib.Path | None = None
    target_colorspace: str | None = None
    layers: tuple[pathlib.Path, ...] = ()
    out: pathlib.Path | None = None
    into: pathlib.Path | None = None
    time: float | None = None
    report: pathlib.Path | None = None
    require_converged: bool = False
    fog_material: bool = True        # the medium also as a box with a MaterialX volume material
    options: FitOptions = FitOptions()
    trials: TrialOptions = TrialOptions()


OPTION_FIELDS = {"method": ("options", "method"), "max_evals": ("options", "max_evals"),
                 "start": ("options", "start"), "trials": ("trials", "mode"), "steps": ("trials", "steps")}
PATH_FIELDS = {"stage", "target", "out", "into", "report"}
# What each field takes, checked before anything runs (a manifest's wrong type is refused whole):
# "path" a string or path, "paths" a list of them, "text", "number" (finite), "flag" (true/false),
# "count" (an integer >= 1), or a tuple of the allowed strings.
FIELD_KINDS = {**dict.fromkeys(PATH_FIELDS, "path"), "layers": "paths", "target_colorspace": "text",
               "time": "number", "require_converged": "flag", "fog_material": "flag", "max_evals": "count",
               "steps": "count", "method": tuple(METHODS), "start": STARTS, "trials": tuple(MODES)}
_EXPECTED = {"path": "a path (a string)", "paths": "a list of paths", "text": "a string", "number": "a number",
             "flag": "true or false", "count": "an integer"}


def _shown(value) -> str:
    try:
        return json.dumps(value if not isinstance(value, os.PathLike) else os.fspath(value))
    except (TypeError, ValueError):
        return repr(value)


def _field_value(name: str, value):
    """`value` as FitJob takes field `name`, or a FieldError saying what the field takes."""
    kind = FIELD_KINDS[name]
    if isinstance(kind, tuple):
        if not isinstance(value, str) or value not in kind:
            raise FieldError(name, f"expected one of {', '.join(map(json.dumps, kind))}, got {_shown(value)}")
        return value
    if kind == "path" and isinstance(value, (str, os.PathLike)) and os.fspath(value):
        return pathlib.Path(value)
    if kind == "paths" and isinstance(value, (list, tuple)):
        bad = [v for v in value if not isinstance(v, (str, os.PathLike)) or not os.fspath(v)]
        if not bad:
            return tuple(pathlib.Path(v) for v in value)
        raise FieldError(name, f"expected a list of paths, got {_shown(bad[0])} in it")
    if kind == "text" and isinstance(value, str):
        return value
    # bool is an int to Python, never a number or a count to a user
    if kind == "number" and isinstance(value, numbers.Real) and not isinstance(value, bool):
        if not math.isfinite(value):
            raise FieldError(name, f"expected a finite number, got {_shown(value)}")
        return float(value)
    if kind == "flag" and isinstance(value, bool):
        return value
    if kind == "count" and isinstance(value, numbers.Integral) and not isinstance(value, bool):
        if value < 1:
            raise FieldError(name, f"expected an integer of at least 1, got {value}")
        return int(value)
    raise FieldError(name, f"expected {_EXPECTED[kind]}, got {_shown(value)}")


def job_from_fields(fields: dict) -> FitJob:
    """A job from flat fields, as `usdfog fit` names its options (manifests use the same names).
    None means "the default". Every field is checked here, before anything runs: an unknown field, a
    wrong type or value, or no stage raises FieldError (a UsageError and a ValueError) naming it."""
    unknown = sorted(set(fields) - set(FIELD_KINDS))
    if unknown:
        close = difflib.get_close_matches(unknown[0], FIELD_KINDS, n=1)
        hint = f"did you mean {json.dumps(close[0])}?" if close else f"known: {', '.join(sorted(FIELD_KINDS))}"
        raise FieldError(unknown[0], f"unknown ({hint})")
    if fields.get("stage") is None:
        raise FieldError("stage", "missing (every job names its stage)")
    direct, nested = {}, {"options": {}, "trials": {}}
    for name, value in fields.items():
        if value is None:
            continue
        value = _field_value(name, value)
        if name in OPTION_FIELDS:
            group, key = OPTION_FIELDS[name]
            nested[group][key] = value
        else:
            direct[name] = value
    return FitJob(**direct, options=FitOptions(**nested["options"]), trials=TrialOptions(**nested["trials"]))


@dataclasses.dataclass(frozen=True)
class ModelChoice:
    """What the fit chose to model."""

    trials: str
    steps: int
    step_error: float
    shadows: bool
    lights_used: tuple[str, ...]
    pixels: int
    samples: int
    target_noise: float
    filter: str
    starts: int                      # candidates the variable-projection scan found (0: the stage's values)

    def to_json(self) -> dict:
        return {"trials": self.trials, "steps": self.steps, "stepError": self.step_error, "shadows": self.shadows,
                "lightsUsed": list(self.lights_used), "pixels": self.pixels, "samples": self.samples,
                "targetNoise": self.target_noise, "filter": self.filter, "starts": self.starts}


@dataclasses.dataclass(frozen=True)
class FitSummary:
    """A finished job: what `fit --json` prints, what the batch runner streams, what the layer's
    provenance records (usd/write.py)."""

    stage: pathlib.Path
    output: pathlib.Path | None      # None: nothing written (require_converged and not converged)
    method: str
    status: str                      # a key of usdfog.fit.solve.STATUS
    message: str
    objective_initial: float
    objective_final: float
    threshold: float
    evaluations: int
    seconds: float
    parameters: dict[str, object]    # USD attribute -> value, what the patterns determine
    undetermined: dict[str, Held]
    uncertainty: dict[str, float]
    model: ModelChoice
    into: pathlib.Path | None
    report: pathlib.Path | None
    warnings: tuple[str, ...]

    @property
    def converged(self) -> bool:
        return self.status == "converged"

    def to_json(self) -> dict:
        return {
            "output": None if self.output is None else str(self.output),
            "status": self.status,
            "message": self.message,
            "method": self.method,
            "objective": {"initial": self.objective_initial, "final": self.objective_final,
                          "threshold": self.threshold},
            "evaluations": self.evaluations,
            "seconds": self.seconds,
            "parameters": self.parameters,
            "undetermined": {n: {"value": h.value, "kept": h.kept, "with": list(h.trades)}
                             for n, h in self.undetermined.items()},
            "uncertainty": self.uncertainty,
            "model": self.model.to_json(),
            "into": None if self.into is None else str(self.into),
            "report": None if self.report is None else str(self.report),
            "warnings": list(self.warnings),
        }


def _sha256(path) -> str:
    digest = hashlib.sha256()
    try:
        with open(path, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                digest.update(block)
    except OSError as exc:
        raise InputError(f"{path}: cannot read ({exc.strerror})") from None
    return digest.hexdigest()


def default_output(stage: pathlib.Path) -> pathlib.Path:
    return stage.with_name(f"{stage.name.rsplit('.', 1)[0]}.fogfit.usda")


def _check_outputs(job: FitJob, inputs: dict[str, str]) -> tuple[pathlib.Path, pathlib.Path | None]:
    """The job's outputs (the layer, the report directory), refused before any work when one is an
    input (`inputs`: real path -> what it is) or cannot be written."""
    out = pathlib.Path(job.out) if job.out else default_output(pathlib.Path(job.stage))
    check_output(out, LAYER_FORMATS)
    real = os.path.realpath(out)
    if real in inputs:
        raise OutputError(f"--out {out}: is an input ({inputs[real]}); usdfog never overwrites its inputs")
    if job.into is not None and real == os.path.realpath(job.into):
        raise OutputError(f"--out {out}: is the --into shot; the layer must be a file of its own")
    report = None if job.report is None else pathlib.Path(job.report)
    if report is not None:
        if report.exists() and not report.is_dir():
            raise OutputError(f"--report {report}: exists and is not a directory")
        parent = report.parent if str(report.parent) else pathlib.Path(".")
        if not report.exists() and not parent.is_dir():
            raise OutputError(f"--report {report}: its parent directory does not exist")
        for name in REPORT_FILES:
            if os.path.realpath(report / name) in inputs:
                raise OutputError(f"--report {report}: its {name} would overwrite an input")
        try:
            check_writable(report / REPORT_FILES[0] if report.exists() else report)
        except OutputError:
            raise OutputError(f"--report {report}: not writable") from None
    return out, report


def _overrides(written: dict[str, object]) -> dict[str, dict[str, object]]:
    """prim path -> {attribute: value} for what the layer writes."""
    out: dict[str, dict[str, object]] = {}
    for name, value in written.items():
        prim, attr = name.split(".", 1)
        out.setdefault(prim, {})[attr] = value
    return out


def _filter_name(problem: Problem) -> str:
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


def model_choice(problem: Problem, evaluator: Evaluator, result: FitResult) -> ModelChoice:
    return ModelChoice(trials=evaluator.options.mode, steps=evaluator.steps, step_error=evaluator.step_error,
                       shadows=evaluator.renderer.shadowed, lights_used=evaluator.lights_used,
                       pixels=int(len(problem.pixels)), samples=int(problem.objective.size),
                       target_noise=problem.target.noise, filter=_filter_name(problem), starts=result.candidates)


def _held_warning(name: str, held: Held) -> str:
    where = "the stage value" if held.kept == "stage" else "where the fit left it, written"
    return f"{name}: the patterns do not determine it{held.trade_note}; kept at {held.value:g} ({where})"


def run_fit(job: FitJob, progress=None) -> FitSummary:
    """Read, fit, write. `progress(n, objective)` sees each improvement. Every file the stage
    composes, the target, and the `--into` shot with what it composes are inputs: never written,
    hashed before and checked after. Every output is checked before the fit and written after it,
    all together (outputs.Outputs)."""
    started = time.perf_counter()
    stage_path = pathlib.Path(job.stage)
    stage = open_stage(stage_path, job.layers)
    inputs = {real: "a layer of the stage" for real in used_files(stage)}
    settings = usd_read.read_fit_settings(stage)
    if settings is None or not settings.patterns:
        raise SceneError(f"{stage_path}: no control patterns (add some with `usdfog pattern add`)")
    target_path = pathlib.Path(job.target) if job.target else (pathlib.Path(settings.target) if settings.target else None)
    if target_path is None:
        raise InputError(f"{stage_path}: no target image: give --target or set it with `usdfog pattern settings`")
    inputs.setdefault(os.path.realpath(target_path), "the target image")
    place = None
    if job.into is not None:   # the shot's root layer is an output; what it composes are inputs
        _, shot_files, place = usd_write.check_shot(job.into, stage)
        shot_files.pop(os.path.realpath(job.into), None)
        inputs.update({real: "a layer of the --into shot" for real in shot_files if real not in inputs})
    out, report = _check_outputs(job, inputs)
    hashes = {real: _sha256(real) for real in inputs if os.path.isfile(real)}

    when = usd_write.fit_time(stage, job.time)
    scene = usd_read.read_stage(stage, camera=settings.camera, time=when)
    target = read_target(target_path, job.target_colorspace or settings.target_colorspace)
    problem = Problem(scene, settings, target)
    with Evaluator(problem, job.trials) as evaluator:
        result = fit(problem, evaluator, job.options, callback=progress)
        warnings = [_held_warning(name, held) for name, held in result.held.items()]
        warnings += [f"{name}: determined to about {100 * sigma:.2g}% only (1 sigma of its working scale under "
                     "8-bit noise in the target)" for name, sigma in result.uncertainty.items() if sigma > UNCERTAIN]
        if not result.converged:
            warnings.append(f"not converged ({result.status}): {result.message}")
        write = result.converged or not job.require_converged
        summary = FitSummary(
            stage=stage_path, output=out if write else None, method=job.options.method, status=result.status,
            message=result.message, objective_initial=result.initial_objective, objective_final=result.objective,
            threshold=result.threshold, evaluations=result.evaluations, seconds=time.perf_counter() - started,
            parameters=result.x, undetermined=result.held, uncertainty=result.uncertainty,
            model=model_choice(problem, evaluator, result), into=job.into if write else None,
            report=report if write else None, warnings=tuple(warnings))
        if write:
            layer, layer_warnings = usd_write.fit_layer(
                stage, _overrides(result.written), usd_write.provenance(summary, scene, target, job, hashes, out, when),
                when, place)
            if job.fog_material and result.medium is not None:
                usd_write.add_fog_material(layer, stage, result.medium, scene.meters_per_unit, place, when)
            summary = dataclasses.replace(summary, warnings=summary.warnings + tuple(layer_warnings))
            with Outputs() as outputs:
                usd_write.export(layer, outputs.stage(out), out)
                if report is not None:
                    from .fit.report import write_report
                    write_report(outputs, report, problem, evaluator, result)
                if job.into is None:
                    outputs.commit()
                else:   # re-read, edit and replace the shot under its lock: no other job's edit is lost
                    with usd_write.shot_lock(job.into):
                        shot_warnings = usd_write.insert_sublayer(job.into, outputs.stage(pathlib.Path(job.into)),
                                                                  out, [place.map(n) for n in result.written])
                        outputs.commit()
                    usd_write.check_applied(job.into, result.written, place, when)
                    summary = dataclasses.replace(summary, warnings=summary.warnings + tuple(shot_warnings))
    for real, digest in hashes.items():
        if _sha256(real) != digest:  # a bug, never expected: say so loudly
            raise RuntimeError(f"input {real} changed during the fit")
    return dataclasses.replace(summary, seconds=time.perf_counter() - started)
