"""`usdfog draw` under load: several clients at once for a minute, every request timed, the
server's memory sampled.

    python benchmarks/draw_load.py [--clients 8] [--seconds 60] [--tree DIR] [--out FILE]

One `python -m usdfog draw STAGE --layer fit.usda --no-browser` on 127.0.0.1, over a copy of the
street-lamps example (its fit set-up: 600x400 scene image, 7 patterns), with `/api/events` held
open as the page holds it. `--clients` threads, each in a loop until `--seconds` have passed (a
bounded loop: nothing runs after it), each request on a connection of its own with the token:

- `state`: GET /api/state (35% of a client's requests);
- `preview`: GET /api/images/scene.png?quality=preview (15%; 404 until the first render is ready);
- `target`: GET /api/images/target.png (10%);
- `edit`: a pattern of the client's own added (POST /api/patterns), changed (PUT, its samples), or
  deleted (DELETE), in turn (40%);
- and once, from client 0 five seconds in: POST /api/fit, then GET /api/fit every 0.5 s (`fit
  poll`) until the fit is done: the time from the POST to `done` is the fit's.

Each request's latency is from sending it to the end of its answer. Memory: the resident set of
the server's process and of every process it started (its GL process), sampled every 0.25 s with
psutil. The markdown (to stdout, and `--out`) has per kind of request the count, the statuses, the
median, 95th percentile and largest latency and how many took over 5 s, the fit's time, and the
memory's largest and last. `--tree DIR` runs the usdfog in DIR instead (first on PYTHONPATH), e.g.
the commit before: `git archive HEAD~1 | tar -x -C /tmp/before`. It exits 1 if any request went
unanswered, was a 500, or took over 5 s (the fit's own time apart).
"""

from __future__ import annotations

import argparse
import collections
import http.client
import json
import os
import pathlib
import platform
import queue
import random
import shutil
import statistics
import subprocess
import sys
import tempfile
import threading
import time
import urllib.parse

import psutil

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))   # the suite's helpers
from children import interrupt  # noqa: E402

SLOW = 5.0
MIX = [("state", 35), ("preview", 15), ("target", 10), ("edit", 40)]


class Draw:
    """The server, and one request on a fresh connection (as a browser's tab or a script makes them)."""

    def __init__(self, folder: pathlib.Path, tree: pathlib.Path | None):
        shot = folder / "street"
        shutil.copytree(ROOT / "examples" / "street_lamps", shot)
        env = dict(os.environ)
        if tree is not None:
            env["PYTHONPATH"] = os.pathsep.join([str(tree), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
        self.log = folder / "draw.log"
        self.proc = subprocess.Popen([sys.executable, "-m", "usdfog", "draw", str(shot / "street_lamps.usda"),
                                      "--layer", str(shot / "fit.usda"), "--no-browser"], env=env,
                                     # `-m` puts the working directory first on sys.path, before
                                     # PYTHONPATH: run in the tree, or another tree's usdfog answers
                                     cwd=tree or ROOT, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=open(self.log, "w"),
                                     text=True)
        lines: queue.Queue = queue.Queue()
        threading.Thread(target=lambda: lines.put(self.proc.stdout.readline()), daemon=True).start()
        url = urllib.parse.urlsplit(lines.get(timeout=180).strip())
        self.port, self.token = url.port, urllib.parse.parse_qs(url.query)["token"][0]
        self.started = time.perf_counter()

    def request(self, method: str, path: str, body=None) -> tuple[object, bytes]:
        connection = http.client.HTTPConnection("127.0.0.1", self.port, timeout=120)
        headers = {"Authorization": f"Bearer {self.token}"}
        data = None if body is None else json.dumps(body).encode()
        if data is not None:
            headers["Content-Type"] = "application/json"
        try:
            connection.request(method, path, body=data, headers=headers)
            response = connection.getresponse()
            return response.status, response.read()
        except (OSError, http.client.HTTPException) as exc:
            return f"no answer ({type(exc).__name__})", b""
        finally:
            connection.close()

    def events(self, stop: threading.Event):
        """/api/events held open, read to nothing, as the page keeps it."""
        connection = http.client.HTTPConnection("127.0.0.1", self.port, timeout=5)
        try:
            connection.request("GET", "/api/events", headers={"Authorization": f"Bearer {self.token}"})
            response = connection.getresponse()
            while not stop.is_set():
                try:
                    if not response.fp.readline():
                        return
                except TimeoutError:
                    continue
        except (OSError, http.client.HTTPException):
            return
        finally:
            connection.close()

    def close(self) -> list[str]:
        interrupt(self.proc, 60)
        return self.log.read_text().splitlines()


class Memory(threading.Thread):
    """The resident set of the server and of every process it started, every 0.25 s."""

    def __init__(self, pid: int, stop: threading.Event):
        super().__init__(daemon=True)
        self.pid, self.stop = pid, stop
        self.samples: list[tuple[float, int, int]] = []     # (seconds, server, its children together)

    def run(self):
        started = time.perf_counter()
        server = psutil.Process(self.pid)
        while not self.stop.wait(0.25):
            try:
                own = server.memory_info().rss
                children = sum(c.memory_info().rss for c in server.children(recursive=True))
            except psutil.Error:
                continue
            self.samples.append((time.perf_counter() - started, own, children))


def client(draw: Draw, number: int, deadline: float, records: list, fit: dict, seed: int):
    rng = random.Random(seed * 100 + number)
    kinds = [k for k, w in MIX for _ in range(w)]
    edits, step = 0, 0
    mine: str | None = None
    while time.perf_counter() < deadline:
        if number == 0 and "posted" not in fit and time.perf_counter() - draw.started > 5.0:
            began = time.perf_counter()
            status, body = draw.request("POST", "/api/fit")
            records.append(("fit (POST)", status, time.perf_counter() - began))
            fit["posted"] = began
            fit["answer"] = status
        if number == 0 and "posted" in fit and "done" not in fit and time.perf_counter() - fit.get("polled", 0) > 0.5:
            began = time.perf_counter()
            status, body = draw.request("GET", "/api/fit")
            records.append(("fit poll", status, time.perf_counter() - began))
            fit["polled"] = began
            try:
                state = json.loads(body).get("state")
            except ValueError:
                state = None
            if state in ("done", "error"):
                fit["done"], fit["state"] = time.perf_counter() - fit["posted"], state
                fit["error"] = json.loads(body).get("error")
            continue
        kind = rng.choice(kinds)
        began = time.perf_counter()
        if kind == "state":
            status, _ = draw.request("GET", "/api/state")
        elif kind == "preview":
            status, _ = draw.request("GET", "/api/images/scene.png?quality=preview")
        elif kind == "target":
            status, _ = draw.request("GET", "/api/images/target.png")
        else:
            action = ("add", "change", "delete")[step % 3]
            step += 1
            if action == "add":
                mine = f"c{number}_{edits}"
                edits += 1
                x, y = rng.uniform(10, 590), rng.uniform(10, 390)
                body = {"kind": "fog", "name": mine, "scene": [[x, y], [x + 5, y - 5]],
                        "target": [[x, y], [x + 5, y - 5]], "samples": 16}
                status, _ = draw.request("POST", "/api/patterns", body)
            elif action == "change":
                status, _ = draw.request("PUT", f"/api/patterns/{mine}", {"samples": rng.randint(4, 32)})
            else:
                status, _ = draw.request("DELETE", f"/api/patterns/{mine}")
            kind = f"edit ({action})"
        records.append((kind, status, time.perf_counter() - began))


def percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(round(q * (len(ordered) - 1))))]


def run(clients: int, seconds: float, tree: pathlib.Path | None, seed: int) -> dict:
    folder = pathlib.Path(tempfile.mkdtemp(prefix="usdfog-draw-load-"))
    load = os.getloadavg()
    draw = Draw(folder, tree)
    stop = threading.Event()
    memory = Memory(draw.proc.pid, stop)
    memory.start()
    events = threading.Thread(target=draw.events, args=(stop,), daemon=True)
    events.start()
    records: list = []
    fit: dict = {}
    deadline = time.perf_counter() + seconds
    threads = [threading.Thread(target=client, args=(draw, k, deadline, records, fit, seed)) for k in range(clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    # The fit may end after the clients: wait for it (bounded), polling as client 0 did.
    waited = time.perf_counter()
    while "posted" in fit and "done" not in fit and time.perf_counter() - waited < 300:
        status, body = draw.request("GET", "/api/fit")
        try:
            answer = json.loads(body)
        except ValueError:
            answer = {}
        if answer.get("state") in ("done", "error"):
            fit["done"], fit["state"], fit["error"] = time.perf_counter() - fit["posted"], answer["state"], answer.get("error")
        time.sleep(0.5)
    stop.set()
    said = draw.close()
    memory.join()
    events.join(10)
    shutil.rmtree(folder, ignore_errors=True)
    return {"records": records, "fit": fit, "memory": memory.samples, "stderr": said, "load": (load, os.getloadavg())}


def report(result: dict, clients: int, seconds: float, tree) -> tuple[str, bool]:
    by_kind = collections.defaultdict(list)
    for kind, status, latency in result["records"]:
        by_kind[kind].append((status, latency))
    rows = ["| request | count | statuses | median s | p95 s | max s | over 5 s |", "|---|---:|---|---:|---:|---:|---:|"]
    bad = False
    everything = []
    for kind in sorted(by_kind):
        entries = by_kind[kind]
        latencies = [l for _, l in entries]
        everything += latencies
        statuses = collections.Counter(s for s, _ in entries)
        slow = sum(l > SLOW for l in latencies)
        unanswered = sum(1 for s in statuses if not isinstance(s, int) or s >= 500)
        bad |= bool(slow or unanswered)
        rows.append(f"| {kind} | {len(entries)} | {', '.join(f'{s}: {n}' for s, n in sorted(statuses.items(), key=str))} "
                    f"| {statistics.median(latencies):.3f} | {percentile(latencies, 0.95):.3f} | {max(latencies):.3f} | {slow} |")
    rows.append(f"| **all** | {len(everything)} | | {statistics.median(everything):.3f} | "
                f"{percentile(everything, 0.95):.3f} | {max(everything):.3f} | {sum(l > SLOW for l in everything)} |")
    fit = result["fit"]
    samples = result["memory"]
    server = [s for _, s, _ in samples]
    children = [c for _, _, c in samples]
    total = [s + c for _, s, c in samples]
    mib = 1 << 20
    lines = [
        f"{clients} clients for {seconds:g} s on `usdfog draw` ({'the tree ' + str(tree) if tree else 'this tree'}), "
        f"{platform.node()}, {os.cpu_count()} CPUs, load average {result['load'][0][0]:.2f} at the start and "
        f"{result['load'][1][0]:.2f} at the end (1 minute).",
        "",
        *rows,
        "",
        f"The fit: POST answered {fit.get('answer')}, {fit.get('state', 'not done')} "
        f"{'in %.1f s from the POST' % fit['done'] if 'done' in fit else ''}"
        f"{' (' + str(fit.get('error')) + ')' if fit.get('error') else ''}.",
        "",
        f"Memory (resident, {len(samples)} samples): the server {min(server) / mib:.0f}-{max(server) / mib:.0f} MiB "
        f"(last {server[-1] / mib:.0f}), its GL process {min(children) / mib:.0f}-{max(children) / mib:.0f} MiB "
        f"(last {children[-1] / mib:.0f}), together at most {max(total) / mib:.0f} MiB; in the last quarter of the "
        f"run at most {max(total[3 * len(total) // 4:]) / mib:.0f} MiB, in the first quarter "
        f"{max(total[:max(1, len(total) // 4)]) / mib:.0f} MiB." if samples else "Memory: no samples.",
        "",
        f"The server's stderr: {len(result['stderr'])} lines: " + " / ".join(result["stderr"][:4]),
    ]
    return "\n".join(lines) + "\n", bad


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--clients", type=int, default=8)
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--tree", type=pathlib.Path, default=None, help="run the usdfog in this checkout")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--out", type=pathlib.Path, default=None)
    args = parser.parse_args(argv)
    result = run(args.clients, args.seconds, args.tree, args.seed)
    text, bad = report(result, args.clients, args.seconds, args.tree)
    command = "python benchmarks/draw_load.py " + " ".join(argv if argv is not None else sys.argv[1:])
    text = f"`{command.strip()}`\n\n{text}"
    print(text)
    if args.out:
        args.out.write_text(text)
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
