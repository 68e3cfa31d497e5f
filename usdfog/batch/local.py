"""The batch's LocalCluster, in a process of its own: `python -m usdfog.batch.local WORKERS LEVEL`.

The Dask scheduler and the nannies run in this process, every server on 127.0.0.1; each nanny's
worker is a process this one starts (multiprocessing, spawn), and so is multiprocessing's resource
tracker. `usdfog batch` starts it as a usdfog.processes.Child (`local_cluster`): the whole process
group ends when the batch ends it or is gone, and none of them holds the batch's stdout or stderr
(their log lines reach the batch's stderr through its relay). It answers with one message,
{"address": the scheduler's} or {"error": why the cluster did not start}, and then waits to be
ended. Only distributed is imported here; the workers import usdfog as their tasks need it.
"""

from __future__ import annotations

import contextlib
import logging
import pickle
import sys
import threading
from collections.abc import Iterator

from .. import processes
from ..errors import ClusterError

ALLOWED_FAILURES = 2       # worker deaths a shot survives: it runs at most 3 times
CONFIG = {
    "distributed.scheduler.allowed-failures": ALLOWED_FAILURES,
    # One shot per worker thread at a time, the rest wait at the scheduler: a worker that dies then
    # takes only the shot it was running with it (and only that shot's retry count goes up).
    "distributed.scheduler.worker-saturation": 1.0,
}
START_TIMEOUT = 300.0      # seconds the cluster may take to start (its workers' imports, on a loaded machine)


def set_log_level(level: int):
    """Dask's log messages from `level` up; below `batch -v`'s INFO, not those of the event loops
    under it either: asyncio's "Future exception was never retrieved" for a close that timed out
    on a loaded machine, which nothing the user does can act on (with -v they show)."""
    logging.getLogger("distributed").setLevel(level)
    for loop in ("asyncio", "tornado"):
        logging.getLogger(loop).setLevel(level if level <= logging.INFO else logging.CRITICAL + 1)


def one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


@contextlib.contextmanager
def local_cluster(workers: int, logs: int) -> Iterator[str]:
    """A LocalCluster of `workers` processes of one thread, in a process of its own, for as long as
    the block runs; its scheduler's address. Dask logs from `logs` up (a logging level). However
    the block ends, every process of the cluster has ended and been reaped when it has."""
    with processes.Child(__name__, str(workers), str(logs), name="the LocalCluster's process") as child:
        try:
            answer = child.receive(START_TIMEOUT)
        except TimeoutError:
            raise ClusterError(f"cannot start a LocalCluster (not up after {START_TIMEOUT:g} s)") from None
        except processes.ChildGone as exc:
            raise ClusterError(f"cannot start a LocalCluster ({exc})") from None
        if "error" in answer:
            raise ClusterError(f"cannot start a LocalCluster ({answer['error']})")
        yield answer["address"]


def sealed(function, *args) -> tuple:
    """`function(*args)` as a task whose function is `run_sealed` and whose one argument is bytes: a
    Dask scheduler unpickles the tasks it is given, and this way it imports only this module, not
    the fit behind a shot (seconds of a loaded machine's CPU, in the LocalCluster's process)."""
    return run_sealed, pickle.dumps((function, args), protocol=pickle.HIGHEST_PROTOCOL)


def run_sealed(payload: bytes):
    """On a worker: the call that `sealed` packed."""
    function, args = pickle.loads(payload)
    return function(*args)


def main(argv: list[str]) -> int:
    receive, send = processes.adopted()
    processes.lifeline(receive)       # the batch gone: this process group goes too
    workers, level = int(argv[0]), int(argv[1])

    import dask
    from distributed import LocalCluster

    set_log_level(level)
    dask.config.set(CONFIG)
    try:
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                               scheduler_port=0, dashboard_address="127.0.0.1:0", silence_logs=level)
    except Exception as exc:          # Dask's "Cluster failed to start", a port, a worker that died
        send.send({"error": one_line(exc)})
    else:
        send.send({"address": cluster.scheduler_address})
    send.close()
    threading.Event().wait()          # until the batch ends this process group (Child.end)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
