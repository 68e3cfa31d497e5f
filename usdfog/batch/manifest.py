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

from ..errors import FieldError, InputError, ManifestError
from ..job import FitJob, job_from_fields
from .resume import output_of

FORMATS = (".jsonl", ".toml")
_TOML_SHOT = re.compile(r"^\s*\[\[\s*shot\s*\]\]\s*(#.*)?$")


@dataclasses.dataclass(frozen=True)
class Shot:
    """One manifest entry: where it is written (`line`, 1-based) and its job, paths made absolute."""

    line: int
    job: FitJob


def _read_text(path: pathlib.Path) -> str:
    try:
        return path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError(f"{path}: no such manifest file") from None
    except IsADirectoryError:
        raise InputError(f"{path}: is a directory, not a manifest file") from None
    except UnicodeDecodeError as exc:
        raise ManifestError(f"{path}: not UTF-8 text (byte {exc.start})") from None
    except OSError as exc:
        raise InputError(f"{path}: cannot read the manifest ({exc.strerror})") from None


def _jsonl(path: pathlib.Path, text: str) -> list[tuple[int, dict, dict[str, int]]]:
    entries = []
    for number, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        try:
            fields = json.loads(line)
        except json.JSONDecodeError as exc:
            raise ManifestError(f"{path}:{number}: not JSON ({exc.msg} at column {exc.colno})") from None
        if not isinstance(fields, dict):
            raise ManifestError(f"{path}:{number}: expected a JSON object, got {type(fields).__name__}")
        entries.append((number, fields, {}))
    return entries


def _toml(path: pathlib.Path, text: str) -> list[tuple[int, dict, dict[str, int]]]:
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ManifestError(f"{path}: not TOML ({exc})") from None
    other = sorted(set(data) - {"shot"})
    if other:
        raise ManifestError(f"{path}: unknown key {json.dumps(other[0])} (a manifest holds [[shot]] tables)")
    shots = data.get("shot", [])
    if not isinstance(shots, list) or not all(isinstance(s, dict) for s in shots):
        raise ManifestError(f"{path}: \"shot\" must be [[shot]] tables")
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
    def absolute(p):
        return None if p is None else pathlib.Path(os.path.normpath(base / p))
    return dataclasses.replace(job, stage=absolute(job.stage), target=absolute(job.target), out=absolute(job.out),
                               into=absolute(job.into), report=absolute(job.report),
                               layers=tuple(absolute(p) for p in job.layers))


def read_manifest(path) -> list[Shot]:
    """Every shot of the manifest at `path`, checked; a ManifestError at the first fault."""
    path = pathlib.Path(path)
    if path.suffix.lower() not in FORMATS:
        raise ManifestError(f"{path}: not a manifest ({' or '.join(FORMATS)})")
    text = _read_text(path)
    entries = (_jsonl if path.suffix.lower() == ".jsonl" else _toml)(path, text)
    if not entries:
        raise ManifestError(f"{path}: no shots")
    base = path.resolve().parent
    shots, writes = [], {}
    for index, (line, fields, key_lines) in enumerate(entries, start=1):
        where = f"{path}:{line}" if line else f"{path}: shot {index}"
        try:
            job = _anchored(job_from_fields(fields), base)
        except FieldError as exc:
            at = key_lines.get(exc.field)
            raise ManifestError(f"{path}:{at}: {exc}" if at else f"{where}: {exc}") from None
        out = os.path.realpath(output_of(job))
        if out in writes:
            raise ManifestError(f"{where}: writes the same layer as {writes[out]} ({out}); give each shot its own \"out\"")
        writes[out] = f"line {line}" if line else f"shot {index}"
        shots.append(Shot(line=line or index, job=job))
    return shots
