"""One shot of a batch manifest as one command, for farm managers that run a command per task
(OpenCue, Deadline): the task's frame number picks the shot.

    python -m pipeline.shot MANIFEST N [--results FILE] [--resume]

N is the shot's position in the manifest, 1 to the number of shots (a job's frame range 1-K runs them
all). The manifest is checked whole, as `usdfog batch` checks it (a stage that is missing is its own
shot's failure, exit 3, not every task's), and the shot runs in this process
through the same task as on a Dask worker (usdfog.batch.worker.fit_shot): its result line goes to
standard output (and is appended to --results, under the file's lock, waiting for the other tasks'
lines), and the exit code is the shot's, as `usdfog fit` exits: 0 done, 2-7 the shot's own input or
environment (a manager should not retry it unchanged), 1 a bug. A task killed by the manager is
retried by the manager's own rules; --resume makes a retry skip a shot that was finished already.
"""

from __future__ import annotations

import argparse
import json
import sys

RESULTS_WAIT = 60.0       # seconds a task waits for the other tasks' lines to be written


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m pipeline.shot", description=__doc__.splitlines()[0])
    parser.add_argument("manifest")
    parser.add_argument("n", type=int, help="the shot's position in the manifest, from 1")
    parser.add_argument("--results", help="append the result line to this file too")
    parser.add_argument("--resume", action="store_true", help="skip the shot if its layer is up to date")
    args = parser.parse_args(argv)

    from usdfog.batch import read_manifest
    from usdfog.batch.results import ResultsFile
    from usdfog.errors import UsdFogError

    try:
        shots = read_manifest(args.manifest, args.results, stages=False)     # a missing stage: its shot's exit 3
        if not 1 <= args.n <= len(shots):
            print(f"pipeline.shot: error: {args.manifest}: no shot {args.n} (it has {len(shots)})", file=sys.stderr)
            return 2
        shot = shots[args.n - 1]
        from usdfog.batch.worker import fit_shot     # here: Dask comes with it, and a refused task needs none

        result = {"line": shot.line, **fit_shot(shot.job, args.resume)}
        result.pop("worker")                  # no Dask worker here
        if args.results:
            with ResultsFile(args.results, wait=RESULTS_WAIT) as results:
                results.write(result)
    except UsdFogError as exc:
        print(f"pipeline.shot: error: {' '.join(str(exc).split())}", file=sys.stderr)
        return exc.exit_code
    print(json.dumps(result), flush=True)
    return result.get("exit_code", 0)


if __name__ == "__main__":
    sys.exit(main())
