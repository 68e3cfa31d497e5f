"""Time to the first image of a progressive render (Renderer.progressive: `render --preview` and the
draw page) on the street (600x400), in fresh processes: this tree and a baseline tree in turn, with
Mesa's shader disk cache on (as users have it: programs compiled before load from it) and off (every
program compiled), ROUNDS times.

    python benchmarks/preview_start.py --baseline TREE [--rounds 3] [--out FILE.md]

Each process (`--child`) times, from before the Renderer's construction, the set-up, the coarse
frame and the full frame (wall s and its own CPU s: llvmpipe's threads are the process's), prints
the load average at its start and the full frame's SHA-1 (the same on both trees: the final frame
is bit-identical). TREE is a checkout (`git archive main | tar -x -C /tmp/main`); each process runs
in its tree with it first on PYTHONPATH.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
STAGE = ROOT / "examples/street_lamps/street_lamps.usda"
SIZE = (600, 400)


def child(stage: str) -> dict:
    t0, c0 = time.perf_counter(), time.process_time()
    from usdfog.render import DEFAULT_TOLERANCE, Renderer, RenderOptions
    from usdfog.usd.read import read_scene
    import numpy as np

    scene = read_scene(stage)
    out = {"load": os.getloadavg()[0], "import": [time.perf_counter() - t0, time.process_time() - c0]}
    t0, c0 = time.perf_counter(), time.process_time()
    with Renderer(scene, *SIZE, RenderOptions(tolerance=DEFAULT_TOLERANCE)) as r:
        out["setup"] = [time.perf_counter() - t0, time.process_time() - c0]
        for frame in r.progressive(DEFAULT_TOLERANCE):
            out[frame.level] = [time.perf_counter() - t0, time.process_time() - c0]
            if frame.level == "full":
                out["sha1"] = hashlib.sha1(np.ascontiguousarray(frame.image).tobytes()).hexdigest()[:12]
    return out


def run(tree: Path, cache: bool) -> dict:
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(tree), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep))
    env.pop("MESA_SHADER_CACHE_DISABLE", None)
    if not cache:
        env["MESA_SHADER_CACHE_DISABLE"] = "true"
    done = subprocess.run([sys.executable, str(Path(__file__).resolve()), "--child", str(STAGE)], env=env, cwd=tree,
                          capture_output=True, text=True)
    if done.returncode:
        raise SystemExit(f"{tree}: {done.stderr[-2000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--baseline", type=Path, required=False, help="a checkout of the commit to compare with")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--out", type=Path)
    parser.add_argument("--child", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        print(json.dumps(child(args.child)))
        return 0
    trees = [("this", ROOT)] + ([("baseline", args.baseline.resolve())] if args.baseline else [])
    f = lambda pair: f"{pair[0]:.2f} ({pair[1]:.2f})"
    lines = [f"<!-- python benchmarks/preview_start.py {' '.join(argv if argv is not None else sys.argv[1:])} -->",
             f"| round | Mesa shader cache | tree | load | set-up s (CPU s) | coarse frame s (CPU s) "
             f"| full frame s (CPU s) | full frame SHA-1 |", "|---:|---|---|---:|---:|---:|---:|---|"]
    for k in range(args.rounds):
        for cache in (True, False):
            for name, tree in trees:
                r = run(tree, cache)
                lines.append(f"| {k + 1} | {'on' if cache else 'off'} | {name} | {r['load']:.1f} | {f(r['setup'])} "
                             f"| {f(r['coarse'])} | {f(r['full'])} | {r['sha1']} |")
                print(lines[-1], file=sys.stderr, flush=True)
    text = "\n".join(lines) + "\n"
    print(text, end="")
    if args.out:
        args.out.write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
