"""`usdfog batch` throughput with 1 and 2 LocalCluster workers side by side, and the scheduler's cost
per task, for the farm plan in pipeline/README.md.

    python benchmarks/batch_speed.py [--copies 4] [--rounds 5] [--out benchmarks/results/batch_speed.md]

The shots are the bundled examples as they are fitted by `./run.sh example` (each stage with its
fit.usda and JPEG target), `--copies` of each, every one writing its own layer in a temporary folder.
For each round the 1-worker and the 2-worker batch run one after the other on the same shots (the
order alternates between rounds, so that the other jobs sharing this machine weigh on both alike).
Each batch is timed from the first submission to the last result, with the cluster already started
(its start is timed apart): shots per minute is what the workers deliver. Then one LocalCluster
worker runs 2,000 tasks that do nothing, which is what the scheduler and the worker add per shot.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import pathlib
import platform
import statistics
import sys
import tempfile
import time

import psutil

ROOT = pathlib.Path(__file__).resolve().parents[1]
EXAMPLES = ("street_lamps", "foggy_pier", "god_rays")
EMPTY_TASKS = 2000


def _shots(folder: pathlib.Path, copies: int):
    from usdfog.batch.manifest import Shot
    from usdfog.job import job_from_fields

    shots = []
    for k in range(copies):
        for name in EXAMPLES:
            example = ROOT / "examples" / name
            job = job_from_fields({"stage": str(example / f"{name}.usda"), "layers": [str(example / "fit.usda")],
                                   "out": str(folder / f"{name}-{k}.fogfit.usda")})
            shots.append(Shot(line=len(shots) + 1, job=job))
    return shots


def _worker_cpu() -> float:
    """CPU seconds the worker processes (this process' children) have used so far."""
    total = 0.0
    for child in psutil.Process().children(recursive=True):
        with contextlib.suppress(psutil.Error):
            times = child.cpu_times()
            total += times.user + times.system
    return total


def _batch(shots, workers: int) -> dict:
    from usdfog.batch import connect, stream

    started = time.perf_counter()
    with connect(workers=workers) as client:
        ready, cpu = time.perf_counter(), _worker_cpu()
        results = list(stream(client, shots))
        seconds, cpu = time.perf_counter() - ready, _worker_cpu() - cpu
        load = os.getloadavg()[0]
    failed = [r for r in results if "error" in r]
    assert not failed, failed[0]
    return {"workers": workers, "start": ready - started, "seconds": seconds, "rate": 60 * len(shots) / seconds,
            "fit": statistics.mean(r["seconds"] for r in results), "load": load,
            "converged": sum(r["status"] == "converged" for r in results), "cpu": cpu / len(shots),
            "cores": cpu / seconds}


def _overhead() -> float:
    """Seconds the scheduler and a worker add per task: empty tasks, one worker, one thread."""
    from usdfog.batch import connect
    from distributed import wait

    with connect(workers=1) as client:
        wait(client.map(int, range(100), pure=False))       # warm
        started = time.perf_counter()
        wait(client.map(int, range(EMPTY_TASKS), pure=False))
        return (time.perf_counter() - started) / EMPTY_TASKS


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--copies", type=int, default=4, help="copies of each example (shots: 3 x copies)")
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--out", type=pathlib.Path)
    args = parser.parse_args(argv)
    from usdfog import gl

    runs = []
    with tempfile.TemporaryDirectory() as tmp:
        shots = _shots(pathlib.Path(tmp), args.copies)
        for round_ in range(args.rounds):
            for workers in ((1, 2) if round_ % 2 == 0 else (2, 1)):
                run = _batch(shots, workers)
                runs.append(run)
                print(f"round {round_ + 1}, {workers} worker(s): {run['rate']:.1f} shots/min "
                      f"({run['seconds']:.1f} s, load {run['load']:.1f})", file=sys.stderr, flush=True)
    overhead = _overhead()
    by = {n: [r for r in runs if r["workers"] == n] for n in (1, 2)}
    rate = {n: statistics.median(r["rate"] for r in rs) for n, rs in by.items()}
    ratios = [b["rate"] / a["rate"] for a, b in zip(by[1], by[2])]
    cpu = {n: statistics.median(r["cpu"] for r in rs) for n, rs in by.items()}
    cores = {n: statistics.median(r["cores"] for r in rs) for n, rs in by.items()}

    lines = ["## `usdfog batch` throughput: 1 and 2 LocalCluster workers", "",
             f"- machine: {len(os.sched_getaffinity(0))} CPUs ({platform.machine()}), GL "
             f"`{gl.default_context().info['GL_RENDERER']}`; **shared with other engineers' jobs** while it ran "
             "(the load column: above 2 on 2 CPUs, others were running): compare 1 and 2 workers within a round",
             f"- shots: the {len(EXAMPLES)} bundled examples with their fit.usda and JPEG targets, {args.copies} "
             f"copies each ({len(shots)} shots), each writing its own layer",
             "- timed from the first submission to the last result, the cluster already up (its start apart)", "",
             "- worker CPU: the worker processes' CPU time over the batch, per shot and per second of the batch "
             "(cores they kept busy)", "",
             "| round | workers | cluster start (s) | batch (s) | shots/min | mean fit (s) | worker CPU per shot (s) | "
             "cores busy | converged | load (1 min) |",
             "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for k, run in enumerate(runs):
        lines.append(f"| {k // 2 + 1} | {run['workers']} | {run['start']:.1f} | {run['seconds']:.1f} | {run['rate']:.1f} | "
                     f"{run['fit']:.2f} | {run['cpu']:.2f} | {run['cores']:.2f} | {run['converged']}/{len(shots)} | "
                     f"{run['load']:.1f} |")
    lines += ["", f"2 workers against 1: **{statistics.median(ratios):.2f}x** the shots per minute (median of "
              f"{len(ratios)} rounds: {', '.join(f'{r:.2f}x' for r in ratios)}); acceptance: at least 1.5x.",
              f"Median shots per minute: {rate[1]:.1f} with 1 worker, {rate[2]:.1f} with 2.", "",
              # What other jobs leave the batch shows in the cores its workers kept busy: where 2 workers
              # keep no more busy than 1, the machine had no more to give, whatever the batch does.
              f"Worker CPU per shot (median): {cpu[1]:.2f} s with 1 worker, {cpu[2]:.2f} s with 2; cores kept busy "
              f"(median): {cores[1]:.2f} with 1 worker, {cores[2]:.2f} with 2.", "",
              f"Scheduler and worker cost per task ({EMPTY_TASKS} empty tasks, 1 worker): "
              f"{1000 * overhead:.2f} ms.", ""]
    text = "\n".join(lines)
    print(text)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
