"""The commands that start a farm's Dask cluster for `usdfog batch --scheduler` (README.md here shows
them; tests/test_batch.py runs them on 127.0.0.1).

    python -m pipeline.farm HOST [--port 8786]      print the scheduler's and a worker's command lines

The scheduler's environment sets what usdfog sets on its own LocalCluster (usdfog.batch.local.CONFIG):
a shot survives ALLOWED_FAILURES deaths of its worker, and each worker holds one shot at a time. Each
worker is one process with one thread: its GL context is one per process and not thread-safe.
"""

from __future__ import annotations

import argparse
import shlex
import sys

from usdfog.batch.local import CONFIG


def scheduler_env() -> dict[str, str]:
    """local.CONFIG as Dask reads it from the environment (DASK_ + the key, "." as "__")."""
    return {"DASK_" + key.upper().replace(".", "__").replace("-", "_"): str(value) for key, value in CONFIG.items()}


def scheduler_command(host: str, port: int = 8786, dashboard_port: int = 8787,
                      scheduler_file: str | None = None) -> list[str]:
    """`dask scheduler` listening on `host` only (the farm's own network, never 0.0.0.0)."""
    command = ["dask", "scheduler", "--host", host, "--port", str(port),
               "--dashboard-address", f"{host}:{dashboard_port}"]
    return command + (["--scheduler-file", scheduler_file] if scheduler_file else [])


def worker_command(scheduler: str, host: str, processes: int | str = 1, memory: str = "auto") -> list[str]:
    """`dask worker`s on one machine: `processes` of one thread each (a nanny restarts one that dies);
    `scheduler` is an address or, with --scheduler-file, that file."""
    where = ["--scheduler-file", scheduler] if not scheduler.partition("://")[1] else [scheduler]
    return ["dask", "worker", *where, "--host", host, "--nworkers", str(processes), "--nthreads", "1",
            "--memory-limit", memory, "--no-dashboard"]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m pipeline.farm", description=__doc__.splitlines()[0])
    parser.add_argument("host", help="the scheduler's host name on the farm's network")
    parser.add_argument("--port", type=int, default=8786)
    args = parser.parse_args(argv)
    env = " ".join(f"{k}={v}" for k, v in scheduler_env().items())
    print(f"{env} {shlex.join(scheduler_command(args.host, args.port))}")
    # On each worker machine: its own name and a process per core, as the shell finds them there.
    worker = shlex.join(worker_command(f"tcp://{args.host}:{args.port}", "HOSTNAME", processes="NPROC"))
    print(worker.replace("HOSTNAME", "$(hostname)").replace("NPROC", "$(nproc)"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
