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

from . import frames, images
from .errors import FieldError, InputError, OutputError, SceneError, UsageError
from .fit.evaluator import MODES, Evaluator, TrialOptions
from .fit.optimize import METHODS
from .fit.polish import POLISHES, PolishOptions, PolishResult, apply, judge, polish
from .fit.problem import Problem
from .fit.solve import STARTS, Conditional, FitOptions, FitResult, Held, Prior, Uncertainty, fit
from .images import check_output, check_target_file, read_target
from .outputs import Outputs, check_writable, edit_lock
from .patterns import OBJECTIVES, SCATTERING_MODELS, FitSettings, filter_orders
from .scene import Override, Scene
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
    objective: str | None = None     # overrides the stage's usdfog:fit:objective
    scattering: str | None = None    # overrides the stage's usdfog:fit:scattering
    frames: tuple[int, ...] = ()     # a sequence: frame F at time code F, the target's frame token filled in
    smooth: float = 0.0              # a sequence's temporal smoothness (solve.Prior's weight); 0: none
    polish: str | None = None        # "pathtrace": refit with a path tracer in the loop (fit/polish.py); None: none
    options: FitOptions = FitOptions()
    trials: TrialOptions = TrialOptions()
    polish_options: PolishOptions = PolishOptions()
    colour: images.Colour = images.DEFAULT     # OCIO config and display: --ocio-config, --display (not a field)

    def __post_init__(self):
        if self.objective is not None and self.objective not in OBJECTIVES:
            raise FieldError("objective", f"{self.objective!r} is not one of {', '.join(OBJECTIVES)}")
        if self.scattering is not None and self.scattering not in SCATTERING_MODELS:
            raise FieldError("scattering", f"{self.scattering!r} is not one of {', '.join(SCATTERING_MODELS)}")
        if self.frames and self.time is not None:
            raise FieldError("time", "a sequence's frames give its times (leave time out with frames)")
        if not 0.0 <= self.smooth < float("inf"):
            raise FieldError("smooth", f"must be finite and >= 0 (is {self.smooth})")
        if self.smooth and len(self.frames) < 2:
            raise FieldError("smooth", "smooths a sequence; give frames")
        if self.polish is not None and self.polish not in POLISHES:
            raise FieldError("polish", f"{self.polish!r} is not one of {', '.join(POLISHES)}")
        if self.polish is not None and self.frames:
            raise FieldError("polish", "polishes one frame (leave out frames)")
        if self.target is not None and (problem := frames.padding_problem(os.fspath(self.target))):
            raise FieldError("target", problem)


OPTION_FIELDS = {"method": ("options", "method"), "max_evals": ("options", "max_evals"),
                 "start": ("options", "start"), "trials": ("trials", "mode"), "steps": ("trials", "steps")}
PATH_FIELDS = {"stage", "target", "out", "into", "report"}
# What each field takes, checked before anything runs (a manifest's wrong type is refused whole):
# "path" a string or path, "paths" a list of them, "text", "number" (finite), "flag" (true/false),
# "count" (an integer >= 1), or a tuple of the allowed strings.
FIELD_KINDS = {**dict.fromkeys(PATH_FIELDS, "path"), "layers": "paths", "target_colorspace": "text",
               "time": "number", "require_converged": "flag", "fog_material": "flag", "max_evals": "count",
               "steps": "count", "method": tuple(METHODS), "start": STARTS, "trials": tuple(MODES),
               "objective": OBJECTIVES, "scattering": SCATTERING_MODELS, "frames": "frames", "smooth": "number",
               "polish": tuple(POLISHES)}
_EXPECTED = {"path": "a path (a string)", "paths": "a list of paths", "text": "a string", "number": "a number",
             "flag": "true or false", "count": "an integer",
             "frames": "frames as FIRST-LAST[xSTEP] (a string) or a list of frame numbers"}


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
    if kind == "frames":      # "1001-1024x2" as --frames takes it, or a list of frame numbers: one parse
        listed = isinstance(value, (list, tuple)) and value and all(
            isinstance(f, numbers.Integral) and not isinstance(f, bool) for f in value)
        if isinstance(value, str) or listed:
            try:
                return frames.parse(value if isinstance(value, str) else ",".join(str(int(f)) for f in value))
            except ValueError as exc:
                raise FieldError(name, str(exc)) from None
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


def job_from_fields(fields: dict, colour: images.Colour | None = None) -> FitJob:
    """A job from flat fields, as `usdfog fit` names its options (manifests use the same names),
    comparing in `colour` (None: images.DEFAULT). None means "the default". Every field is checked
    here, before anything runs: an unknown field, a wrong type or value, or no stage raises
    FieldError (a UsageError and a ValueError) naming it."""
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
    return FitJob(**direct, options=FitOptions(**nested["options"]), trials=TrialOptions(**nested["trials"]),
                  colour=colour or images.DEFAULT)


@dataclasses.dataclass(frozen=True)
class ModelChoice:
    """What the fit chose to model."""

    trials: str
    steps: int
    step_error: float
    shadows: bool
    lights_used: tuple[str, ...]
    emitters: dict[str, int]         # the sampled lights' cells or directions (usdfog/emitters.py), by path
    colour: dict[str, str]           # the OCIO config, display and view the samples compare in (images.colour_used)
    pixels: int
    samples: int
    target_noise: float
    filter: str
    objective: str                   # what the samples compare, and why (Problem._colour)
    starts: int                      # candidates the variable-projection scan found (0: the stage's values,
                                     # or a sequence's previous frame)
    reused: bool = False             # the decomposition was a sequence's earlier frame's
    scattering: dict | None = None   # the transport the values are for, why, and the indirect light's
                                     # model (fit/solve.Scattering)
    fog: dict | None = None          # uniform or height fog, why, and the profile over H (fit/height.py)
    residual: str = ""               # what a JPEG target's residuals compare, and why (Problem._residual)

    def to_json(self) -> dict:
        return {"trials": self.trials, "steps": self.steps, "stepError": self.step_error, "shadows": self.shadows,
                "lightsUsed": list(self.lights_used), "emitters": dict(self.emitters), "colour": dict(self.colour),
                "pixels": self.pixels,
                "samples": self.samples,
                "targetNoise": self.target_noise, "filter": self.filter,
                "objective": self.objective, "starts": self.starts, "reused": self.reused,
                "scattering": self.scattering, "fog": self.fog, "residual": self.residual}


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
    uncertainty: dict[str, Uncertainty]
    model: ModelChoice
    into: pathlib.Path | None
    report: pathlib.Path | None
    warnings: tuple[str, ...]
    polish: PolishResult | None = None         # the path-traced polish, when the job asked for one:
    fast: dict[str, object] | None = None      # then `parameters` are its values, these the fast fit's
    conditional: dict[str, Conditional] = dataclasses.field(default_factory=dict)
                                               # determined values that hold only given held ones
    misfit: tuple[float, float] = (0.0, math.inf)   # chi-square per degree of freedom, and its limit
    overridden: tuple[str, ...] = ()           # the --into shot's "prim.attr" whose own opinions win over the fit
    on_light_surfaces: dict[str, dict[str, int]] = dataclasses.field(default_factory=dict)
                                               # pattern -> light -> samples left out: they see its surface

    @property
    def converged(self) -> bool:
        return self.status == "converged"

    def polish_json(self) -> dict | None:
        return None if self.polish is None else {**self.polish.to_json(), "fast": self.fast}

    def to_json(self) -> dict:
        return {
            "output": None if self.output is None else str(self.output),
            "status": self.status,
            "message": self.message,
            "method": self.method,
            "objective": {"initial": self.objective_initial, "final": self.objective_final,
                          "threshold": self.threshold,
                          "misfit": {"chiSquarePerDof": self.misfit[0],
                                     "limit": self.misfit[1] if math.isfinite(self.misfit[1]) else None}},
            "evaluations": self.evaluations,
            "seconds": self.seconds,
            "parameters": self.parameters,
            "undetermined": {n: {"value": h.value, "kept": h.kept, "with": list(h.trades)}
                             for n, h in self.undetermined.items()},
            "uncertainty": {n: {"sigma": u.sigma, "relative": u.relative, "basis": u.basis}
                            for n, u in self.uncertainty.items()},
            "conditional": {n: {"given": dict(c.given), "slope": dict(c.slope)} for n, c in self.conditional.items()},
            "model": self.model.to_json(),
            "into": None if self.into is None else str(self.into),
            "report": None if self.report is None else str(self.report),
            "polish": self.polish_json(),
            "overridden": list(self.overridden),
            "onLightSurfaces": self.on_light_surfaces,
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


def _as_written(written: tuple[Override, ...], scene: Scene, colour: images.Colour) -> tuple[Override, ...]:
    """The fit's overrides as the layer writes them: a light's colour in its own colour space
    (UsdColorSpaceAPI, in `colour`'s config as the scene was read; the fit's values are in the
    rendering one), as the stage reads it."""
    from .images import convert_rgb, scene_linear
    spaces = {l.path: l.color_space for l in scene.lights if l.color_space}
    return tuple(dataclasses.replace(o, value=tuple(convert_rgb(o.value, scene_linear(colour), spaces[o.prim], colour)))
                 if o.attribute.written == "light colour" and o.prim in spaces else o for o in written)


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
                       emitters=evaluator.renderer.emitters.sampled(problem.scene.lights),
                       colour=images.colour_used(problem.colour_choice),
                       pixels=int(len(problem.pixels)), samples=int(problem.objective.size),
                       target_noise=problem.target.noise, filter=_filter_name(problem),
                       objective=f"{problem.colour} ({problem.colour_reason})", starts=result.candidates,
                       reused=evaluator.reused,
                       scattering=result.scattering.to_json() if result.scattering is not None else None,
                       fog=result.height.to_json() if result.height is not None else None,
                       residual=f"{problem.residual} ({problem.residual_reason})")


def _held_warning(name: str, held: Held) -> str:
    where = "the stage value" if held.kept == "stage" else "where the fit left it, written"
    return f"{name}: the patterns do not determine it{held.trade_note}; kept at {held.value:g} ({where})"


def _on_surfaces_warning(lost: dict[str, dict[str, int]]) -> str:
    each = "; ".join(f"{pattern} {n} ({light})" for pattern, per_light in lost.items() for light, n in per_light.items())
    return ("samples left out, as they see an area light's emitting surface, which is the lamp, not fog or glow "
            f"(usdfog draws no light's surface), per pattern (light): {each}")


@dataclasses.dataclass(frozen=True)
class SequenceSummary:
    """A finished sequence (`frames`): each frame's summary, and the one layer that holds them all."""

    stage: pathlib.Path
    output: pathlib.Path | None
    frames: tuple[tuple[int, FitSummary], ...]
    smooth: float
    seconds: float
    into: pathlib.Path | None
    warnings: tuple[str, ...]

    @property
    def status(self) -> str:
        """converged when every frame did, else the first other status."""
        return next((s.status for _, s in self.frames if not s.converged), "converged")

    @property
    def converged(self) -> bool:
        return self.status == "converged"

    @property
    def message(self) -> str:
        bad = [f for f, s in self.frames if not s.converged]
        return (f"{len(self.frames)} frames converged" if not bad else
                f"{len(bad)} of {len(self.frames)} frames did not converge (first: {bad[0]}: "
                f"{dict(self.frames)[bad[0]].message})")

    @property
    def evaluations(self) -> int:
        return sum(s.evaluations for _, s in self.frames)

    @property
    def overridden(self) -> tuple[str, ...]:
        """The --into shot's attributes whose own opinions win over the fit, at any frame."""
        return tuple(dict.fromkeys(a for _, s in self.frames for a in s.overridden))

    def to_json(self) -> dict:
        shared = ("output", "into", "report")
        return {"output": None if self.output is None else str(self.output), "status": self.status,
                "message": self.message, "evaluations": self.evaluations, "seconds": self.seconds,
                "smooth": self.smooth, "into": None if self.into is None else str(self.into),
                "frames": [{"frame": f, **{k: v for k, v in s.to_json().items() if k not in shared}}
                           for f, s in self.frames],
                "overridden": list(self.overridden), "warnings": list(self.warnings)}


@dataclasses.dataclass(frozen=True)
class _Frame:
    frame: int | None
    time: float | None
    path: pathlib.Path


@dataclasses.dataclass(frozen=True)
class _Fitted:
    plate: _Frame
    summary: FitSummary
    result: FitResult
    scene: object
    target: object


def _plates(job: FitJob, stage, name: str, where: str) -> list[_Frame]:
    """The frames to fit and each one's target: one at the fit's time, or `job.frames` with the
    target name's frame token filled in. `where`: what named the target (for messages)."""
    problem = frames.padding_problem(name)
    if problem:     # before any name is made: the limit is on memory
        error = UsageError if where == "--target" else SceneError
        raise error(f"{where} {name}: {problem}")
    if not job.frames:
        if frames.numbered(name):
            raise InputError(f"--target {name}: names a numbered sequence; give --frames to fit it")
        return [_Frame(None, usd_write.fit_time(stage, job.time), pathlib.Path(name))]
    if not frames.numbered(name):
        raise InputError(f"--target {name}: --frames needs a numbered sequence (plate.####.exr or plate.%04d.exr)")
    return [_Frame(f, float(f), pathlib.Path(frames.path_for(name, f))) for f in job.frames]


def _prior(job: FitJob, previous: FitResult | None) -> Prior | None:
    if not job.smooth or previous is None or not previous.uncertainty:
        return None
    return Prior(previous.parameters, {n: u.sigma for n, u in previous.uncertainty.items()}, job.smooth,
                 previous.residual_noise)


@dataclasses.dataclass(frozen=True)
class FitProgress:
    """Where a fit is, as run_fit's `progress` sees it after every trial (and every polish render)."""
    step: str                # "fit" or "polish"
    count: int               # trials (fit) or path-traced renders (polish) of this frame so far
    objective: float         # the best objective of this frame so far (inf before the first)
    frame: int               # 0-based index of the frame
    frames: int              # frames of the job (1 for a single fit)
    budget: int              # the step's hard cap on `count` (max_evals, the polish's max_renders)
    label = "fit"            # the progress line's label (the report's: fit/report.py ReportProgress)
    bound = True             # the fraction is of the budget (an upper bound)

    @property
    def fraction(self) -> float | None:
        """Of the job's evaluation budget: an upper bound on the work done (a fit stops where it
        converges); None in the polish (its renders are of another budget)."""
        if self.step != "fit":
            return None
        return (self.frame + min(self.count / self.budget, 1.0)) / self.frames

    def text(self) -> str:
        where = f"frame {self.frame + 1} of {self.frames}, " if self.frames > 1 else ""
        what = "evaluations" if self.step == "fit" else "path-traced renders (polish)"
        return f"{where}{self.count} {what} (budget {self.budget}), objective {self.objective:.6g}"


def _progress(progress, index: int, frames: int, job: FitJob):
    """The fit's and the polish's callbacks for frame `index` of `frames`, each calling
    `progress(FitProgress)` and passing on what it returns (False stops the fit)."""
    if progress is None:
        return None, None
    budgets = {"fit": job.options.max_evals, "polish": job.polish_options.max_renders}

    def callback(step: str):
        return lambda n, f: progress(FitProgress(step, int(n), float(f), index, frames, budgets[step]))

    return callback("fit"), callback("polish")


@dataclasses.dataclass
class FitPlan:
    """What a fit reads and writes, checked before any work (plan_fit): the stage and its settings,
    the frames with their targets, the outputs, and every input's digest (`hashes`, real path ->
    sha256; the fit adds a density grid's file when it reads one)."""

    job: FitJob
    stage_path: pathlib.Path
    stage: object                       # the opened Usd.Stage
    settings: FitSettings
    plates: list[_Frame]
    place: object                       # usd_write.ShotPlace of --into, else None
    out: pathlib.Path
    report: pathlib.Path | None
    hashes: dict[str, str]


def plan_fit(job: FitJob) -> FitPlan:
    """The fit's inputs and outputs, before any work: every file the stage composes, the targets, and
    the `--into` shot with what it composes are inputs (never written, hashed now and checked after);
    every output is checked here (OutputError) and written after the fit."""
    stage_path = pathlib.Path(job.stage)
    stage = open_stage(stage_path, job.layers)
    # A stage that is its own --into shot: its root layer is the output, its earlier fits are not read.
    own = job.into is not None and os.path.realpath(job.into) == os.path.realpath(stage.GetRootLayer().realPath)
    if own:
        usd_write.own_fits_muted(stage)
    inputs = {real: "a layer of the stage" for real in used_files(stage)}
    if own:
        inputs.pop(os.path.realpath(job.into))
    settings = usd_read.read_fit_settings(stage)
    if settings is None or not settings.patterns:
        raise SceneError(f"{stage_path}: no control patterns (add some with `usdfog pattern add`)")
    name = str(job.target) if job.target else settings.target
    if name is None:
        raise InputError(f"{stage_path}: no target image: give --target or set it with `usdfog pattern settings`")
    plates = _plates(job, stage, name, "--target" if job.target else f"{settings.path}.usdfog:fit:target")
    for plate in plates:
        check_target_file(plate.path)
        inputs.setdefault(os.path.realpath(plate.path), "a target image")
    place = None
    if job.into is not None:   # the shot's root layer is an output; what it composes are inputs
        _, shot_files, place = usd_write.check_shot(job.into, stage)
        shot_files.pop(os.path.realpath(job.into), None)
        inputs.update({real: "a layer of the --into shot" for real in shot_files if real not in inputs})
        edit_lock(job.into).check()
    out, report = _check_outputs(job, inputs)
    usd_write.check_recordable(out, [*inputs, *(p.path for p in plates), job.stage, *job.layers], job.into)
    if job.polish is not None:       # before any work: the path tracer must be there
        from . import pathtrace
        pathtrace.require()
    hashes = {real: _sha256(real) for real in inputs if os.path.isfile(real)}
    if job.objective is not None:
        settings = dataclasses.replace(settings, objective=job.objective)
    if job.scattering is not None:
        settings = dataclasses.replace(settings, scattering=job.scattering)
    return FitPlan(job, stage_path, stage, settings, plates, place, out, report, hashes)


def fit_frames(plan: FitPlan, outputs: Outputs, progress=None) -> list[_Fitted]:
    """Fit each frame of the plan, each from the one before (warm: the scan runs only where that does
    not converge) and, where the scene differs only in the fitted values, with the same
    decomposition; the report (the first frame's) is staged in `outputs`."""
    job, settings = plan.job, plan.settings
    done: list[_Fitted] = []
    evaluator = None
    try:
        for index, plate in enumerate(plan.plates):
            fitting, polishing = _progress(progress, index, len(plan.plates), job)
            frame_started = time.perf_counter()     # a frame's time: its reading and set-up too
            scene = usd_read.read_stage(plan.stage, camera=settings.camera, time=plate.time, colour=job.colour)
            if scene.medium is not None and scene.medium.grid is not None:
                # the density grid's file is an input as the layers are: hashed, recorded, checked
                plan.hashes.setdefault(os.path.realpath(scene.medium.grid.file), _sha256(scene.medium.grid.file))
            target = read_target(plate.path, job.target_colorspace or settings.target_colorspace, job.colour)
            problem = Problem(scene, settings, target, job.colour, jpeg_model=job.options.jpeg_model,
                              jpeg_residual=job.options.jpeg_residual)
            if evaluator is None or not evaluator.rebind(problem):
                if evaluator is not None:
                    evaluator.release()
                evaluator = Evaluator(problem, job.trials)
            previous = done[-1].result if done else None
            result = fit(problem, evaluator, job.options, callback=fitting,
                         warm=previous.parameters if previous else None, prior=_prior(job, previous))
            problem = evaluator.problem     # the fog the values are for (a fitted height falloff's)
            if plan.report is not None and not done:     # the fast fit's (its renders are usdfog's)
                from .fit.report import write_report
                write_report(outputs, plan.report, problem, evaluator, result, progress)
            polished = fast = None
            grid = problem.scene.medium is not None and problem.scene.medium.grid is not None
            skipped_polish = job.polish is not None and (grid or result.height is not None
                                                         and result.height.model == "height")
            if skipped_polish:
                pass        # height fog and grids are single scattering only; the polish is multiple
            elif job.polish is not None:
                polished, fast = polish(problem, result.parameters, result.held, job.polish_options,
                                        callback=polishing), result.x
                polished = judge(result, polished)
                if polished.kept == "polish":
                    result = apply(problem, result, polished)
            summary = _summary(job, plan.stage_path, plan.out, plan.report, problem, evaluator, result,
                               time.perf_counter() - frame_started, polished, fast)
            if skipped_polish:
                chose = "the fog is a density grid's" if grid else "the fit chose height fog"
                summary = dataclasses.replace(summary, warnings=summary.warnings + (
                    f"{problem.scene.medium.path}: path-traced polish not run: {chose}, whose "
                    "values are for single scattering (multiple scattering is traced in uniform fog only)",))
            done.append(_Fitted(plate, summary, result, scene, target))
    finally:
        if evaluator is not None:
            evaluator.release()
    return done


def write_layer(plan: FitPlan, done: list[_Fitted], seconds: float):
    """The override layer of the fitted frames (an anonymous Sdf layer: usd_write.export writes it)
    with its provenance (`seconds`: the fit's time so far, a sequence's record), and its warnings."""
    job, first = plan.job, done[0]
    record = usd_write.provenance(first.summary, first.scene, first.target, job, plan.hashes, plan.out,
                                  first.plate.time)
    if job.frames:
        record.update(usd_write.sequence_provenance([(d.plate.frame, d.summary) for d in done], job.smooth, seconds))
    layer, warnings = usd_write.fit_layer(
        plan.stage, {d.plate.time: _as_written(d.result.written, d.scene, job.colour) for d in done}, record, plan.place)
    if job.fog_material and first.result.medium is not None:
        usd_write.add_fog_material(layer, plan.stage, {d.plate.time: d.result.medium for d in done},
                                   first.scene.meters_per_unit, plan.place)
    return layer, list(warnings)


def insert_into_shot(plan: FitPlan, done: list[_Fitted], outputs: Outputs) -> tuple[list[str], list[tuple[str, ...]]]:
    """Re-read, edit and replace the --into shot under its lock (no other job's edit is lost), with the
    staged layer as its sublayer, and commit `outputs`; then check that the shot composes each frame's
    values. Returns the shot's warnings, and per frame the attributes whose own opinions in the
    shot win over the fit."""
    job = plan.job
    with edit_lock(job.into):
        fitted = sorted({plan.place.map(o.path) for d in done for o in d.result.written})
        warnings = usd_write.insert_sublayer(job.into, outputs.stage(pathlib.Path(job.into)), plan.out, fitted,
                                             plan.stage.GetRootLayer().realPath)
        outputs.commit()
    overridden = [tuple(usd_write.check_applied(job.into, _as_written(d.result.written, d.scene, job.colour),
                                                plan.place, d.plate.time)) for d in done]
    return warnings, overridden


def run_fit(job: FitJob, progress=None) -> "FitSummary | SequenceSummary":
    """Read, fit, write, in the four steps: plan_fit (every input and output checked, the inputs
    hashed), fit_frames, write_layer, and insert_into_shot where there is one. `progress(FitProgress)`
    sees every trial and polish render, and `progress(ReportProgress)` the report's renders. Every output is written after the fit, all together
    (outputs.Outputs), and only where every frame converged or `require_converged` is off; the inputs
    are checked unchanged at the end. A sequence (`job.frames`) writes one layer of time samples."""
    started = time.perf_counter()
    plan = plan_fit(job)
    with Outputs() as outputs:
        done = fit_frames(plan, outputs, progress)
        summaries = [d.summary for d in done]
        write = all(s.converged for s in summaries) or not job.require_converged
        if not write:
            summaries = [dataclasses.replace(s, output=None, into=None, report=None) for s in summaries]
        else:
            layer, extra = write_layer(plan, done, time.perf_counter() - started)
            usd_write.export(layer, outputs.stage(plan.out), plan.out)
            if job.into is None:
                outputs.commit()
            else:
                warnings, overridden = insert_into_shot(plan, done, outputs)
                extra += warnings
                summaries = [dataclasses.replace(s, overridden=o) for s, o in zip(summaries, overridden)]
            # The layer's and the shot's warnings go with the last frame (the only one, for one fit).
            summaries[-1] = dataclasses.replace(summaries[-1], warnings=summaries[-1].warnings + tuple(extra))
    for real, digest in plan.hashes.items():
        if _sha256(real) != digest:  # a bug, never expected: say so loudly
            raise RuntimeError(f"input {real} changed during the fit")
    seconds = time.perf_counter() - started
    if not job.frames:
        return dataclasses.replace(summaries[0], seconds=seconds)
    return SequenceSummary(stage=plan.stage_path, output=plan.out if write else None,
                           frames=tuple((d.plate.frame, s) for d, s in zip(done, summaries)), smooth=job.smooth,
                           seconds=seconds, into=job.into if write else None,
                           warnings=tuple(f"frame {d.plate.frame}: {w}" for d, s in zip(done, summaries)
                                          for w in s.warnings))


def _summary(job: FitJob, stage_path, out, report, problem: Problem, evaluator: Evaluator, result: FitResult,
             seconds: float, polished: PolishResult | None = None, fast: dict | None = None) -> FitSummary:
    warnings = [f"{s.path}: {s.reason}; not in the fit" for s in problem.scene.skipped if s.changes_image]
    warnings += [f"{s.path}: {s.reason}" for s in problem.scene.approximated]
    warnings += [_held_warning(name, held) for name, held in result.held.items()]
    warnings += [c.note(name) + ": its value and sigma are for that value" for name, c in result.conditional.items()]
    warnings += [f"{name}: the target's noise ({255 * problem.pixel_noise:.2g}/255 per pixel) leaves it uncertain "
                 f"by about {100 * u.relative:.2g}% (1 sigma)" for name, u in result.uncertainty.items()
                 if u.relative > UNCERTAIN]
    if problem.on_light_surfaces:
        warnings.append(_on_surfaces_warning(problem.on_light_surfaces))
    # A misplaced ray start is said whatever the status: the objective may still explain it.
    warnings += [f"{r.note()}; the values fit those marks" for r in problem.off_rays]
    if not result.converged:
        warnings.append(f"not converged ({result.status}): {result.message}")
    if polished is not None and polished.status != "done":
        warnings.append(f"path-traced polish: {polished.message}")
    if polished is not None:
        warnings += polished.notes
    return FitSummary(
        stage=stage_path, output=out, method=job.options.method, status=result.status,
        message=result.message, objective_initial=result.initial_objective, objective_final=result.objective,
        threshold=result.threshold, evaluations=result.evaluations, seconds=seconds,
        parameters=result.x, undetermined=result.held, uncertainty=result.uncertainty,
        model=model_choice(problem, evaluator, result), into=job.into, report=report, warnings=tuple(warnings),
        polish=polished, fast=fast, conditional=result.conditional, misfit=result.misfit,
        on_light_surfaces=problem.on_light_surfaces)
