"""A batch manifest: the shots to fit, read and checked whole before anything runs.

Two forms, one shot per entry, with the fields of `usdfog fit`'s options as usdfog.job.job_from_fields
names them ("stage" required; "target", "layers", "out", "into", "method", "steps", "trials", "time",
"max_evals", "report", "require_converged", ...):

- `.jsonl`: one JSON object per line (blank lines are skipped);
- `.toml`: one `[[shot]]` table per shot.

Relative paths are relative to the manifest's folder, so a manifest means the same files whatever
directory the batch, or a farm's worker, runs in. An unknown field, a wrong type or value, a missing
stage, or two shots writing one layer is a ManifestError naming the file, the line and the field.
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
import re
import tomllib

from .. import frames, paths
from ..errors import FieldError, InputError, ManifestError, OutputError
from ..job import FIELD_KINDS, REPORT_FILES, FitJob, job_from_fields
from ..usd.stage import stage_files
from ..limits import MAX_JSON_DEPTH, MAX_MANIFEST_BYTES, MAX_SHOTS, JSONError, depth, load_json
from .resume import output_of

FORMATS = (".jsonl", ".toml")
_TOML_SHOT = re.compile(r"^\s*\[\[\s*shot\s*\]\]\s*(#.*)?$")


@dataclasses.dataclass(frozen=True)
class Shot:
    """One manifest entry: where it is written (`line`, 1-based) and its job, paths made absolute."""

    line: int
    job: FitJob


def _read_text(path: pathlib.Path) -> str:
    paths.check_file(path, "manifest")        # a FIFO would block the reader
    try:
        return paths.read_text(path, MAX_MANIFEST_BYTES, "split it into several manifests")
    except OSError as exc:
        raise InputError(f"{path}: cannot read the manifest ({exc.strerror})") from None
    except ValueError as exc:
        raise ManifestError(f"{path}: {exc}") from None


def _jsonl(path: pathlib.Path, text: str) -> list[tuple[int, dict, dict[str, int]]]:
    entries = []
    for number, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        try:
            fields = load_json(line)
        except JSONError as exc:
            raise ManifestError(f"{path}:{number}: {exc}") from None
        if not isinstance(fields, dict):
            raise ManifestError(f"{path}:{number}: expected a JSON object, got {type(fields).__name__}")
        entries.append((number, fields, {}))
        if len(entries) > MAX_SHOTS:
            raise ManifestError(f"{path}:{number}: more than {MAX_SHOTS} shots; split it into several manifests")
    return entries


def _toml(path: pathlib.Path, text: str) -> list[tuple[int, dict, dict[str, int]]]:
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ManifestError(f"{path}: not TOML ({exc})") from None
    except RecursionError:         # tomllib's parser recurses into nested arrays and tables
        raise ManifestError(f"{path}: not TOML this reader takes (nested deeper than Python can parse)") from None
    if depth(data) > MAX_JSON_DEPTH:
        raise ManifestError(f"{path}: nested deeper than {MAX_JSON_DEPTH} levels")
    other = sorted(set(data) - {"shot"})
    if other:
        raise ManifestError(f"{path}: unknown key {json.dumps(other[0])} (a manifest holds [[shot]] tables)")
    shots = data.get("shot", [])
    if not isinstance(shots, list) or not all(isinstance(s, dict) for s in shots):
        raise ManifestError(f"{path}: \"shot\" must be [[shot]] tables")
    if len(shots) > MAX_SHOTS:
        raise ManifestError(f"{path}: more than {MAX_SHOTS} shots; split it into several manifests")
    # tomllib keeps no positions: find each [[shot]] header, and each key's line inside its table,
    # so that errors name a line as they do for .jsonl.
    lines = text.splitlines()
    headers = [n for n, line in enumerate(lines, start=1) if _TOML_SHOT.match(line)]
    if len(headers) != len(shots):     # written some other way (an inline array): number the shots
        return [(0, fields, {}) for fields in shots]
    entries = []
    for k, (start, fields) in enumerate(zip(headers, shots)):
        end = headers[k + 1] - 1 if k + 1 < len(headers) else len(lines)
        keys = {}
        for number in range(start + 1, end + 1):
            match = re.match(r"\s*([A-Za-z0-9_\"'-]+)\s*=", lines[number - 1])
            if match:
                keys.setdefault(match.group(1).strip("\"'"), number)
        entries.append((start, fields, keys))
    return entries


def _anchored(job: FitJob, base: pathlib.Path) -> FitJob:
    """`job` with every path field (the field table's "path" and "paths", job.FIELD_KINDS) relative to `base`."""
    def absolute(p):
        return None if p is None else pathlib.Path(os.path.normpath(base / p))
    return dataclasses.replace(job, **{
        name: tuple(absolute(p) for p in getattr(job, name)) if kind == "paths" else absolute(getattr(job, name))
        for name, kind in FIELD_KINDS.items() if kind in ("path", "paths")})


def read_manifest(path, results=None, *, stages: bool = True, colour=None) -> list[Shot]:
    """Every shot of the manifest at `path`, checked whole before anything runs: each shot's fields,
    then the files (every stage there, and no file one shot writes that another shot reads or
    writes: _check_files); a ManifestError at the first fault. `results`: the batch's results file,
    which must be none of those files either (an OutputError). `stages=False` leaves a missing
    stage to its own shot (pipeline.shot: a farm's task per shot, where shot 2's missing stage is
    shot 2's failure, exit 3, not every task's); the checks across shots hold all the same. Every
    job compares in `colour` (images.Colour; None: the default), the batch's --ocio-config and
    --display: the workers get it with the job."""
    path = pathlib.Path(path)
    if path.suffix.lower() not in FORMATS:
        raise ManifestError(f"{path}: not a manifest ({' or '.join(FORMATS)})")
    if results is not None and os.path.realpath(results) == os.path.realpath(path):
        raise OutputError(f"--results {results}: is the manifest")
    text = _read_text(path)
    entries = (_jsonl if path.suffix.lower() == ".jsonl" else _toml)(path, text)
    if not entries:
        raise ManifestError(f"{path}: no shots")
    base = path.resolve().parent
    shots, names, writes = [], [], {}
    for index, (line, fields, key_lines) in enumerate(entries, start=1):
        where = f"{path}:{line}" if line else f"{path}: shot {index}"
        try:
            job = _anchored(job_from_fields(fields, colour), base)
        except FieldError as exc:
            at = key_lines.get(exc.field)
            raise ManifestError(f"{path}:{at}: {exc}" if at else f"{where}: {exc}") from None
        out = os.path.realpath(output_of(job))
        if out in writes:
            raise ManifestError(f"{where}: writes the same layer as {writes[out]} ({out}); give each shot its own \"out\"")
        writes[out] = f"line {line}" if line else f"shot {index}"
        shots.append(Shot(line=line or index, job=job))
        names.append((where, writes[out]))
    _check_files(shots, names, results, stages)
    return shots


# -- what each shot reads and writes, across the manifest -----------------------------------------

@dataclasses.dataclass
class _Files:
    """One shot's files, real path -> what the file is to the shot."""

    reads: dict[str, str]
    writes: dict[str, str]


def _files(job: FitJob) -> _Files:
    """What the shot's fit reads (its stage and every file that composes, at layer level; its
    target, every frame of a sequence) and writes (its layer, its report's images, its `--into`
    shot, which it edits)."""
    reads = {real: "a layer its stage composes" for real in stage_files(job.stage, job.layers)}
    reads.update({os.path.realpath(p): "a layer it names" for p in job.layers})
    reads[os.path.realpath(job.stage)] = "its stage"
    if job.target is not None:
        folder, name = os.path.split(os.fspath(job.target))
        folder = os.path.realpath(folder)
        try:
            targets = [frames.path_for(name, f) for f in job.frames] if job.frames else [name]
        except ValueError:        # the fit refuses the name itself
            targets = [name]
        reads.update({os.path.join(folder, t): "its target" for t in targets})
    writes = {os.path.realpath(output_of(job)): 'its "out"'}
    if job.report is not None:
        writes.update({os.path.realpath(job.report / n): f"its report's {n}" for n in REPORT_FILES})
    if job.into is not None:
        writes[os.path.realpath(job.into)] = 'its "into" shot'
    return _Files(reads, writes)


def _check_files(shots: list[Shot], names: list[tuple[str, str]], results, stages: bool = True) -> None:
    """Every stage there, and across shots no file written by one shot and read or written by
    another (two shots may fit into one `into` shot: that edit is made under the shot's lock), and
    no results file among them: one shot's output replacing another's input, or the results file
    appended to a layer, would lose what the other held."""
    for shot, (where, _) in zip(shots, names) if stages else ():
        stage = shot.job.stage
        if not os.path.lexists(stage):
            raise ManifestError(f'{where}: field "stage": {stage}: no such stage file')
        if os.path.isdir(stage):
            raise ManifestError(f'{where}: field "stage": {stage}: is a directory, not a stage file')
    files = [_files(shot.job) for shot in shots]
    writers: dict[str, tuple[int, str]] = {}      # real path -> (shot index, what it is to it)
    for k, used in enumerate(files):
        for real, what in used.writes.items():
            other = writers.get(real)
            if other is not None and not (what == other[1] == 'its "into" shot'):
                raise ManifestError(f"{names[k][0]}: writes {real} ({what}), which {names[other[0]][1]} writes too "
                                    f"({other[1]})")
            writers.setdefault(real, (k, what))
    for k, used in enumerate(files):
        for real, what in used.reads.items():
            other = writers.get(real)
            if other is not None and other[0] != k:
                j, written = other
                first, second = sorted((j, k))
                doing = (f"reads {real} ({what}), which {names[j][1]} writes ({written})" if k == second else
                         f"writes {real} ({written}), which {names[k][1]} reads ({what})")
                raise ManifestError(f"{names[second][0]}: {doing}; usdfog never overwrites an input")
    if results is None:
        return
    real = os.path.realpath(results)
    for k, used in enumerate(files):
        for verb, mine in (("writes", used.writes), ("reads", used.reads)):
            if real in mine:
                raise OutputError(f"--results {results}: {names[k][1]} of the manifest {verb} it ({mine[real]}); "
                                  "the results file must be a file of its own")
