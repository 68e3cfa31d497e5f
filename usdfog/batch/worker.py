"""What runs on a Dask worker: the plugin that gives each worker process its GL context once, and
the task that fits one shot.

A shot's own failure (its input, its scene, its output) comes back as a result, never as an
exception, so the scheduler never retries it; only a worker that dies under a shot (killed, out of
memory) makes the scheduler run the shot again elsewhere (distributed.scheduler.allowed-failures).
"""

from __future__ import annotations

import asyncio
import os
import traceback

from distributed import WorkerPlugin, get_worker

from .. import __version__
from ..errors import ClusterError, NotConverged, UsdFogError
from ..job import FitJob, run_fit
from .resume import done_before, output_of


class GLContext(WorkerPlugin):
    """One GL context per worker process, made when the worker joins and reused by every shot it runs
    (usdfog.gl.default_context, the process's one context). EGL makes a context current on the thread
    that creates it, so it is made on the thread that runs the worker's tasks; that needs the worker
    to have exactly one (`dask worker --nthreads 1`), and a worker with more is refused."""

    name = "usdfog-gl"

    def __init__(self):
        self.version = __version__     # the submitter's: a worker running another usdfog is refused

    async def setup(self, worker):
        if worker.state.nthreads != 1:
            raise ClusterError(f"worker {worker.address}: has {worker.state.nthreads} threads; usdfog's GL "
                               "context is one per process and not thread-safe: start workers with --nthreads 1")
        if self.version != __version__:
            raise ClusterError(f"worker {worker.address}: runs usdfog {__version__}, the batch {self.version}")
        from .. import gl
        await asyncio.get_running_loop().run_in_executor(worker.executor, gl.default_context)


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


def fit_shot(job: FitJob, resume: bool = False) -> dict:
    """Fit one shot where this worker runs; its result line (without "line"): the `fit --json` object
    with "stage", or "stage", "error" and "exit_code"; "skipped" when --resume found it done. The job
    carries the submitter's --ocio-config and --display (FitJob.colour)."""
    head = {"stage": str(job.stage), "worker": _worker_address()}
    try:
        if resume and (record := done_before(job)) is not None:
            return {**head, "output": str(output_of(job)), "status": record.get("status"), "skipped": "resume"}
        summary = run_fit(job)
    except UsdFogError as exc:
        return {**head, "error": _one_line(exc), "exit_code": exc.exit_code}
    except Exception as exc:        # a bug in usdfog, not the shot's fault: reported, not retried
        result = {**head, "error": _one_line(f"internal error: {type(exc).__name__}: {exc}"), "exit_code": 1}
        if os.environ.get("USDFOG_DEBUG"):
            result["traceback"] = traceback.format_exc()
        return result
    result = {**head, **summary.to_json()}
    if job.require_converged and not summary.converged:   # as `usdfog fit --require-converged` exits
        result.update(error=_one_line(f"{job.stage}: {summary.message} (status {summary.status}; "
                                      "--require-converged: nothing written)"), exit_code=NotConverged.exit_code)
    return result


def _worker_address() -> str | None:
    try:
        return get_worker().address
    except ValueError:              # run outside Dask (pipeline/shot.py)
        return None
