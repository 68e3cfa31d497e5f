"""Fit many shots, a process per CPU, one JSON line per shot.

    python -m pipeline.batch MANIFEST.jsonl [--jobs N] [--out RESULTS.jsonl]

Each manifest line is a JSON object with the fields of usdfog.job.FitJob ("stage" is required;
"target", "layers", "out", "into", "max_evals", "method", "steps", "trials", "time", "report").
Each result line is the fit's summary (as `usdfog fit --json` prints it) with "stage", or for a
shot that failed, {"stage", "error", "exit_code"}. Shots are independent: one failing does not
stop the others. The exit code is 0 when every shot fitted, else 1 (a manifest that cannot be
read: 2). Every worker process makes its own GL context; the farm's distributed engine can call
`fit_one` the same way.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import json
import os
import pathlib
import sys

def parse_job(entry: dict):
    from usdfog.job import job_from_fields

    return job_from_fields(entry)


def fit_one(entry: dict) -> dict:
    """Fit one shot; never raises for a bad shot, it reports it."""
    from usdfog.errors import UsdFogError
    from usdfog.job import run_fit

    stage = entry.get("stage")
    try:
        summary = run_fit(parse_job(entry))
    except UsdFogError as exc:
        return {"stage": stage, "error": str(exc), "exit_code": exc.exit_code}
    except (ValueError, TypeError) as exc:
        return {"stage": stage, "error": f"bad manifest entry: {exc}", "exit_code": 2}
    return {"stage": stage, **summary.to_json()}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m pipeline.batch", description=__doc__.splitlines()[0])
    parser.add_argument("manifest", type=pathlib.Path)
    parser.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--out", type=pathlib.Path, help="results (default: standard output)")
    args = parser.parse_args(argv)
    try:
        entries = [json.loads(line) for line in args.manifest.read_text().splitlines() if line.strip()]
    except (OSError, json.JSONDecodeError) as exc:
        print(f"pipeline.batch: error: {args.manifest}: {exc}", file=sys.stderr)
        return 2
    # A fresh interpreter per worker: GL contexts and pxr's registries are per process.
    context = __import__("multiprocessing").get_context("spawn")
    with concurrent.futures.ProcessPoolExecutor(max_workers=max(1, args.jobs), mp_context=context) as pool:
        results = list(pool.map(fit_one, entries))
    text = "".join(json.dumps(r) + "\n" for r in results)
    if args.out:
        from usdfog.images import atomic_path
        with atomic_path(args.out) as tmp:
            pathlib.Path(tmp).write_text(text)
    else:
        sys.stdout.write(text)
    return 0 if all("error" not in r for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())
