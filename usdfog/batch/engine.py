"""The batch on Dask distributed: a cluster to run on, every shot submitted, results as they finish.

The cluster is a LocalCluster of worker processes on this machine, every server on 127.0.0.1, run in
a process of its own that the batch ends, with every process it started, whatever ends the batch
(local.py), or an existing one at a scheduler's address (a farm's `dask scheduler` and `dask
worker`s; see pipeline/README.md). Each worker is one process with one thread and one GL context
(worker.GLContext).

| option    | default         | meaning |
|-----------|-----------------|---------|
| workers   | the CPU count   | LocalCluster worker processes (not with `scheduler`) |
| scheduler | None            | address of an existing cluster's scheduler, e.g. tcp://farm01:8786 |
| worker_timeout | None        | with `scheduler`: seconds to wait for its first worker (None: limits.WORKER_TIMEOUT) |
| results   | None            | results file: a JSON line per shot appended as each finishes (results.ResultsFile) |
| resume    | False           | skip shots whose layer is up to date with their inputs (resume.py) |
| strict    | False           | a shot whose `into` shot's own opinions win over fitted values fails (exit code 5 in its line) |
| logs      | logging.ERROR   | level of Dask's own log messages (distributed's logger; `batch -v`: INFO) |

Retries: a shot whose worker dies under it (killed, out of memory) runs again on another worker, up
to ALLOWED_FAILURES deaths; after that it is reported with exit code 137. On a LocalCluster usdfog
sets this; a farm's scheduler takes it from its own Dask configuration (pipeline/README.md).
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import math
import os
import pathlib
import signal
import threading
import time
import uuid
from collections.abc import Callable, Iterator

import dask
from dask.utils import parse_timedelta
from distributed import Client, KilledWorker, as_completed
from distributed.comm import get_address_host_port

from .. import images
from ..errors import ClusterError, OutputError, UsageError, UsdFogError
from ..limits import CONNECT_TIMEOUT, MAX_WORKERS, WORKER_TIMEOUT
from .local import local_cluster, one_line as _one_line, sealed, set_log_level
from .manifest import Shot, read_manifest
from .results import ResultsFile, Tally
from .worker import GLContext, fit_shot

LOST_SHOT = 128 + signal.SIGKILL   # a shot's exit code when its workers kept dying, as a SIGKILLed fit's
CLOSE_TIMEOUT = 5.0        # seconds the client may take to say goodbye to the scheduler
PLUGIN_TIMEOUT = 300.0     # seconds every worker may take to make its GL context (llvmpipe, a loaded machine)


@dataclasses.dataclass(frozen=True)
class BatchOptions:
    """How a batch runs (the table in the module's docstring)."""

    workers: int | None = None
    scheduler: str | None = None
    worker_timeout: float | None = None
    results: pathlib.Path | None = None
    resume: bool = False
    logs: int = logging.ERROR
    strict: bool = False
    colour: images.Colour | None = None     # --ocio-config and --display: every job carries it to its worker

    def __post_init__(self):
        if self.workers is not None and self.scheduler is not None:
            raise UsageError("--workers: a cluster at --scheduler has the workers it has; give one or the other")
        if self.workers is not None and not 1 <= self.workers <= MAX_WORKERS:
            raise UsageError(f"--workers {self.workers}: at least 1 and at most {MAX_WORKERS}")
        if self.scheduler is not None:
            scheduler_address(self.scheduler)
        if self.worker_timeout is not None:
            if self.scheduler is None:
                raise UsageError("--worker-timeout: only with --scheduler (a LocalCluster starts its own workers)")
            if not 0 < self.worker_timeout < math.inf:
                raise UsageError(f"--worker-timeout {self.worker_timeout:g}: a number of seconds above 0")


def scheduler_address(scheduler: str) -> tuple[str, int]:
    """(host, port) of a `--scheduler` address, or a UsageError: checked before anything runs."""
    try:
        host, port = get_address_host_port(scheduler)
    except ValueError as exc:
        raise UsageError(f"--scheduler {scheduler}: not a scheduler address ({_one_line(exc)})") from None
    if not 0 < port < 65536:
        raise UsageError(f"--scheduler {scheduler}: not a scheduler address (port {port} is not 1-65535)")
    return host, port


def cpu_count() -> int:
    """The CPUs this process may run on (its affinity: what a farm slot or a container grants)."""
    return len(os.sched_getaffinity(0))


@contextlib.contextmanager
def connect(scheduler: str | None = None, workers: int | None = None,
            logs: int = logging.ERROR, worker_timeout: float | None = None) -> Iterator[Client]:
    """A client of the cluster at `scheduler`, once it has a worker (a ClusterError after
    `worker_timeout` seconds, default WORKER_TIMEOUT, without one), or of a LocalCluster of `workers`
    processes (default: the CPU count) made for the batch and ended after it (local.local_cluster:
    every process of it ended and reaped, whatever ends the block); every worker has its GL context."""
    set_log_level(logs)
    with contextlib.ExitStack() as stack:
        if scheduler is None:
            address = stack.enter_context(local_cluster(workers or cpu_count(), logs))
            client = _client(address, "the LocalCluster's scheduler")
        else:
            scheduler_address(scheduler)
            client = _client(scheduler)
        # Closed before the LocalCluster ends (the stack unwinds in turn, even past an interrupt here),
        # and in bounded time: Client's own exit waits twice its connect timeout.
        stack.callback(_close, client)
        if scheduler is not None:
            _wait_for_a_worker(client, scheduler, WORKER_TIMEOUT if worker_timeout is None else worker_timeout)
        try:
            _within(PLUGIN_TIMEOUT, "usdfog: the workers' GL contexts", lambda: client.register_plugin(GLContext()),
                    f"the workers made no GL context in {PLUGIN_TIMEOUT:g} s (usdfog's worker plugin)")
        except UsdFogError:
            raise
        except Exception as exc:      # a worker that cannot even load usdfog's plugin
            raise ClusterError(f"the workers cannot run usdfog ({type(exc).__name__}: {exc})") from None
        yield client


class _Client(Client):
    """A Client that, when its start fails, closes itself there and then. Dask's own leaves a client
    whose handshake raised anything but OSError (a peer that is not Dask: MemoryError, ValueError)
    half made: status "connecting", its IO loop thread running. The cyclic garbage collector later
    closes it from Client.__del__, in whatever thread allocates then; where that is a thread inside
    LoopRunner.start or stop (a new Client, a LocalCluster), the close takes LoopRunner's class-wide
    lock that the thread already holds, and it waits for good (no timeout applies; a forced
    collection there shows it). tests/test_batch.py's cluster fixture, whose in-process Client made
    no connection and outlived its 60 s timeout by 17 minutes on a loaded machine, after the tests
    of peers that are not Dask, hung so."""

    def start(self, **kwargs):
        try:
            super().start(**kwargs)
        except BaseException:
            with contextlib.suppress(Exception):
                self.close(timeout=CLOSE_TIMEOUT)
            # A start that failed with OSError is "closed" by Dask, its IO loop thread left running.
            with contextlib.suppress(Exception):
                self._loop_runner.stop()
            raise


def _wait_for_a_worker(client: Client, scheduler: str, seconds: float):
    """Return once the cluster has a worker, or raise a ClusterError after `seconds`: the GL plugin
    registers at once on a cluster without workers, and the shots would then wait for good."""
    late = f"--scheduler {scheduler}: no worker joined the cluster in {seconds:g} s (--worker-timeout)"
    try:
        # Dask's own timeout, and ours a little after it, in case the scheduler stops answering
        _within(seconds + CLOSE_TIMEOUT, "usdfog: waiting for a worker",
                lambda: client.wait_for_workers(1, timeout=seconds), late)
    except UsdFogError:
        raise
    except TimeoutError:
        raise ClusterError(late) from None
    except Exception as exc:      # the scheduler went away meanwhile
        raise ClusterError(f"--scheduler {scheduler}: lost while waiting for a worker "
                           f"({type(exc).__name__}: {_one_line(exc)})") from None


def _within(seconds: float, name: str, call: Callable, late: str):
    """`call()` in a thread of its own (named `name`), its result or its exception; a ClusterError
    saying `late` when it has not returned in `seconds` (the thread is left behind: the batch exits)."""
    outcome: dict = {}

    def attempt():
        try:
            outcome["value"] = call()
        except BaseException as exc:      # anything at all: it is raised in the caller's thread below
            outcome["error"] = exc

    thread = threading.Thread(target=attempt, daemon=True, name=name)
    thread.start()
    thread.join(seconds)
    if thread.is_alive():
        raise ClusterError(late)
    if "error" in outcome:
        raise outcome["error"]
    return outcome["value"]


def _client(scheduler: str, what: str | None = None) -> Client:
    """A client of the scheduler at `scheduler` (`what`: how errors name it; default --scheduler and
    the address), or a ClusterError within Dask's connect timeout (distributed.comm.timeouts.connect,
    at most CONNECT_TIMEOUT) and 3 s more, whatever answers there: Dask's timeout bounds the
    connection, not the handshake after it (an HTTP server, or a port that accepts and never speaks,
    held a batch for good), and what a peer that is not Dask sends can make Dask fail in any way (an
    HTTP reply read as a frame length: MemoryError). The attempt runs in a thread of its own, left
    behind when it is late: the batch exits. A client that failed is closed (_Client)."""
    timeout = min(CONNECT_TIMEOUT, parse_timedelta(dask.config.get("distributed.comm.timeouts.connect"), "s"))
    what = what or f"--scheduler {scheduler}"
    try:
        # Dask's own timeout first, where it fires (nothing listening)
        return _within(timeout + 3.0, "usdfog: connecting to the scheduler", lambda: _Client(scheduler, timeout=timeout),
                       f"{what}: no Dask scheduler answered in {timeout:g} s")
    except (KeyboardInterrupt, UsdFogError):
        raise
    except OSError as exc:       # refused, reset, unreachable (Dask's CommClosedError is one)
        raise ClusterError(f"{what}: cannot connect ({type(exc).__name__}: {_one_line(exc)})") from None
    except BaseException as exc:
        # Anything else is what a peer that is not Dask made of Dask's reading (an HTTP reply read
        # as frame lengths: MemoryError, ValueError): name that, not the symptom alone.
        raise ClusterError(f"{what}: what answers there is not a Dask scheduler "
                           f"({type(exc).__name__}: {_one_line(exc)[:200]})") from None


def _close(client: Client):
    with contextlib.suppress(Exception):    # a scheduler already gone, or too slow to answer
        client.close(timeout=CLOSE_TIMEOUT)


def dashboard(client: Client) -> str | None:
    """The Dask dashboard's address, where the scheduler serves one."""
    try:
        return client.dashboard_link or None
    except (KeyError, AttributeError):
        return None


def _lost(shot: Shot, exc: BaseException) -> dict:
    """The result of a shot that the cluster, not the fit, failed."""
    stage = str(shot.job.stage)
    if isinstance(exc, KilledWorker):
        return {"stage": stage, "error": f"{stage}: {exc.allowed_failures + 1} workers died while fitting it "
                f"(killed, or out of memory; the last {exc.last_worker.address}); not retried again",
                "exit_code": LOST_SHOT}
    text = " ".join(str(exc).split())
    return {"stage": stage, "error": f"{stage}: lost by the cluster ({type(exc).__name__}{': ' + text if text else ''})",
            "exit_code": ClusterError.exit_code}


def stream(client: Client, shots: list[Shot], resume: bool = False) -> Iterator[dict]:
    """Submit every shot at once (the scheduler queues them); yield each result line as it finishes."""
    # Keys name the manifest line (the dashboard groups them as "fit"); the uuid keeps two batches of
    # one manifest on one cluster apart.
    futures = {client.submit(*sealed(fit_shot, shot.job, resume), key=f"fit-{shot.line}-{uuid.uuid4().hex}"): shot
               for shot in shots}
    finished = as_completed(futures, with_results=True, raise_errors=False)
    try:
        for future, result in finished:
            shot = futures.pop(future)         # dropping the future releases its result on the cluster
            yield {"line": shot.line, **(_lost(shot, result) if isinstance(result, BaseException) else result)}
    finally:
        if futures:     # interrupted: cancel the rest first, so that nothing still waits on a closing cluster
            finished.clear()
            # Within a deadline: a scheduler that no longer answers must not keep an interrupted batch.
            with contextlib.suppress(ClusterError):
                _within(CLOSE_TIMEOUT, "usdfog: cancelling the shots", lambda: client.cancel(list(futures)),
                        f"the scheduler did not cancel the shots in {CLOSE_TIMEOUT:g} s")


def strict(result: dict) -> dict:
    """`batch --strict`: a shot whose --into shot keeps its own opinions over fitted values is a
    failure (exit code 5: the output does not show the fit), naming them; its layer stays written."""
    if "error" in result or not result.get("overridden"):
        return result
    return {**result, "exit_code": OutputError.exit_code,
            "error": (f"--into {result['into']}: its own opinion on {', '.join(result['overridden'])} wins over the "
                      f"fitted value (--strict; the layer {result['output']} is written)")}


def run_batch(manifest, options: BatchOptions = BatchOptions(), emit: Callable[[dict], None] = lambda r: None,
              progress: Callable[[str, float], None] | None = None) -> Tally:
    """Fit every shot of `manifest`: each result goes to `emit` (and the results file) as it finishes,
    `progress(line, fraction)` sees the progress line and the fraction of the shots finished; returns the tally. The manifest is checked whole first: a bad
    one raises ManifestError before any cluster starts."""
    tally_started = time.monotonic()
    shots = read_manifest(manifest, options.results, colour=options.colour)
    with contextlib.ExitStack() as stack:
        results = stack.enter_context(ResultsFile(options.results)) if options.results is not None else None
        client = stack.enter_context(connect(options.scheduler, options.workers, options.logs, options.worker_timeout))
        tally = Tally(len(shots), started=tally_started, ready=time.monotonic())
        link = dashboard(client)
        if progress is not None:
            progress(tally.progress(link), tally.finished / tally.shots)
        for result in stack.enter_context(contextlib.closing(stream(client, shots, options.resume))):
            if options.strict:
                result = strict(result)
            tally.add(result)
            if results is not None:
                results.write(result)
            emit(result)
            if progress is not None:
                progress(tally.progress(link), tally.finished / tally.shots)
    return tally
