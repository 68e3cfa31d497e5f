"""`usdfog batch` ending on a loaded machine: how soon a caller that captures its output gets it back
after the batch's last result line, and whether any process the batch started outlives it.

    python benchmarks/batch_exit.py [--batches 20] [--per-core 2] [--shots 2] [--workers 1]
                                    [--tree DIR] [--out FILE]

Each batch is `python -m usdfog batch MANIFEST --workers 1 --json`, run as a farm wrapper runs it
(`subprocess.run(..., capture_output=True)`: both pipes read to their end), the batches one after
the other, while `--per-core` busy processes per CPU (a Python loop each, started here and stopped
at the end) load the machine. The shots are copies of the street-lamps example with a target
rendered from known values (the tests' set-up, tests/fitting.py), `steps` 32 and `max_evals` 300,
as tests/test_batch.py fits them.

Per batch it records: the exit code; the seconds from the start to the last result line on stdout;
from that line to the batch's exit and to the end of both pipes (what the caller waits for: the
later of the two is "returned"); every process that descended from the batch while it ran (polled
every 0.1 s with psutil), and which of them still exist when the caller has its output back
(zombies counted); the lines on stderr, and those that are Dask's nanny killing a worker ("Worker
process still alive"). A batch whose pipes are still open 120 s after its last result line is
recorded as hung, and what it left is killed (the processes this script's batch started).

`--tree DIR` runs the usdfog in DIR instead (first on PYTHONPATH), e.g. the commit before:
`git archive HEAD~1 | tar -x -C /tmp/before`. Markdown goes to stdout (and `--out`).
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import platform
import shutil
import statistics
import subprocess
import sys
import tempfile
import threading
import time

import psutil

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
HUNG_AFTER = 120.0          # seconds after the last result line that count as "never returned"
OPTIONS = {"steps": 32, "max_evals": 300}


class _Quiet:
    """fitting.setup's capsys: nothing to capture here."""

    def readouterr(self):
        return "", ""


def _template(folder: pathlib.Path) -> pathlib.Path:
    from fitting import setup
    from test_fit import LAMPS_TRUTH, _lamp_patterns

    folder.mkdir(parents=True)
    stage = setup(folder, "street_lamps", LAMPS_TRUTH, _Quiet())
    _lamp_patterns(_Quiet(), stage)
    return stage


def _manifest(template: pathlib.Path, folder: pathlib.Path, shots: int) -> pathlib.Path:
    sidecar = template.name.rsplit(".", 1)[0] + ".patterns.usda"
    lines = []
    for k in range(shots):
        shot = folder / f"shot{k}"
        shot.mkdir(parents=True)
        for name in (template.name, sidecar, "target.exr", "truth.usda"):
            shutil.copyfile(template.parent / name, shot / name)
        lines.append(json.dumps({"stage": f"shot{k}/{template.name}", **OPTIONS}))
    manifest = folder / "shots.jsonl"
    manifest.write_text("\n".join(lines) + "\n")
    return manifest


def _busy(count: int) -> list[subprocess.Popen]:
    return [subprocess.Popen([sys.executable, "-c", "while True: pass"], stdin=subprocess.DEVNULL,
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL) for _ in range(count)]


def _descendants(process: psutil.Process, seen: dict):
    try:
        for child in process.children(recursive=True):
            try:
                seen.setdefault(child.pid, (child.create_time(), " ".join(child.cmdline()[:4])))
            except psutil.Error:
                pass
    except psutil.Error:
        pass


def _still_there(seen: dict) -> list[str]:
    left = []
    for pid, (created, command) in seen.items():
        try:
            process = psutil.Process(pid)
            if process.create_time() == created:
                left.append(f"{pid} {process.status()} {command}")
        except psutil.Error:
            pass
    return left


def _kill(seen: dict):
    for pid, (created, _) in seen.items():
        try:
            process = psutil.Process(pid)
            if process.create_time() == created:
                process.kill()
        except psutil.Error:
            pass


def _batch(manifest: pathlib.Path, workers: int, env: dict) -> dict:
    started = time.monotonic()
    batch = subprocess.Popen([sys.executable, "-m", "usdfog", "batch", str(manifest), "--workers", str(workers),
                              "--json"], stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                             env=env, cwd=manifest.parent)
    times = {"last": None, "stdout": None, "stderr": None, "exit": None}
    results, errors = [], []

    def read_out():
        for raw in batch.stdout:
            line = json.loads(raw)
            if "line" in line:
                results.append(line)
                times["last"] = time.monotonic()
        times["stdout"] = time.monotonic()

    def read_err():
        for raw in batch.stderr:
            errors.append(raw.decode(errors="replace").rstrip("\n"))
        times["stderr"] = time.monotonic()

    def wait():
        batch.wait()
        times["exit"] = time.monotonic()

    threads = [threading.Thread(target=f, daemon=True) for f in (read_out, read_err, wait)]
    for t in threads:
        t.start()
    seen: dict = {}
    me = psutil.Process(batch.pid)
    hung = False
    while any(t.is_alive() for t in threads):
        _descendants(me, seen)
        if times["last"] is not None and time.monotonic() - times["last"] > HUNG_AFTER:
            hung = True
            break
        time.sleep(0.1)
    returned = time.monotonic()
    left = _still_there(seen)
    if hung:
        _kill(seen)
        batch.kill()
        for t in threads:
            t.join(10)
    last = times["last"]
    return {"code": batch.returncode, "results": len(results), "failed": sum("error" in r for r in results),
            "to_last": None if last is None else last - started,
            "exit": None if last is None or times["exit"] is None else times["exit"] - last,
            "returned": None if last is None or hung else returned - last, "hung": hung,
            "started": len(seen), "left": left, "stderr": errors,
            "nanny": sum("Worker process still alive" in e for e in errors)}


def _fmt(value, digits=2):
    return "-" if value is None else f"{value:.{digits}f}"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batches", type=int, default=20)
    parser.add_argument("--per-core", type=int, default=2, help="busy processes per CPU")
    parser.add_argument("--shots", type=int, default=2)
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--tree", type=pathlib.Path, help="run the usdfog in this source tree")
    parser.add_argument("--out", type=pathlib.Path)
    args = parser.parse_args(argv)

    env = dict(os.environ)
    if args.tree is not None:
        env["PYTHONPATH"] = os.pathsep.join([str(args.tree.resolve()), *filter(None, [env.get("PYTHONPATH")])])
    cpus = len(os.sched_getaffinity(0))
    rows = []
    with tempfile.TemporaryDirectory(prefix="usdfog-batch-exit-") as tmp:
        template = _template(pathlib.Path(tmp) / "template")
        busy = _busy(args.per_core * cpus)
        try:
            time.sleep(1.0)
            for k in range(args.batches):
                manifest = _manifest(template, pathlib.Path(tmp) / f"batch{k}", args.shots)
                row = _batch(manifest, args.workers, env)
                row["load"] = os.getloadavg()[0]
                rows.append(row)
                print(f"batch {k + 1}/{args.batches}: exit {row['code']}, returned {_fmt(row['returned'])} s after "
                      f"its last result, {len(row['left'])} of {row['started']} processes left, load "
                      f"{row['load']:.1f}", file=sys.stderr, flush=True)
        finally:
            for process in busy:
                process.kill()
            for process in busy:
                process.wait()

    lines = [f"`python benchmarks/batch_exit.py {' '.join(argv if argv is not None else sys.argv[1:])}`", "",
             f"{platform.node()}: {cpus} CPUs, {args.per_core * cpus} busy processes ({args.per_core} per CPU), "
             f"{args.batches} batches of {args.shots} shots, --workers {args.workers}"
             + (f", usdfog from {args.tree}" if args.tree else ""), "",
             "| batch | exit | start to last result (s) | last result to exit (s) | last result to returned (s) "
             "| processes started | left after return | stderr lines | nanny kills | load |",
             "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for k, r in enumerate(rows, start=1):
        returned = "hung (> %g)" % HUNG_AFTER if r["hung"] else _fmt(r["returned"])
        lines.append(f"| {k} | {r['code']} | {_fmt(r['to_last'], 1)} | {_fmt(r['exit'])} | {returned} | "
                     f"{r['started']} | {len(r['left'])} | {len(r['stderr'])} | {r['nanny']} | {r['load']:.1f} |")
    done = [r["returned"] for r in rows if r["returned"] is not None]
    lines += ["", f"- returned after the last result line: median {_fmt(statistics.median(done) if done else None)} s, "
              f"max {_fmt(max(done) if done else None)} s; hung {sum(r['hung'] for r in rows)} of {len(rows)}; "
              f"within 30 s: {sum(1 for d in done if d <= 30)} of {len(rows)}",
              f"- processes left after return: {sum(len(r['left']) for r in rows)} (of "
              f"{sum(r['started'] for r in rows)} started)",
              f"- exit codes: {sorted({r['code'] for r in rows})}; shots failed: {sum(r['failed'] for r in rows)}; "
              f"nanny kill warnings: {sum(r['nanny'] for r in rows)}; stderr lines: {sum(len(r['stderr']) for r in rows)}"]
    for k, r in enumerate(rows, start=1):
        for left in r["left"]:
            lines.append(f"  - batch {k} left: {left}")
        for line in r["stderr"]:
            lines.append(f"  - batch {k} stderr: {line}")
    text = "\n".join(lines) + "\n"
    print(text)
    if args.out is not None:
        args.out.write_text(text)
    failed = any(r["hung"] or r["left"] or r["returned"] is None or r["returned"] > 30 for r in rows)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
