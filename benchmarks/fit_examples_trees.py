"""The bundled examples' default fits in several source trees, in turn, for a side-by-side time.

    python benchmarks/fit_examples_trees.py [--rounds N] NAME=TREE [NAME=TREE ...]

Each TREE (a checkout or a `git archive` of a commit, with its own shaders/ and schemas/) runs its
own `benchmarks/fit_examples.py` under `nice`, with PYTHONPATH to it, once per round, the trees in
the order given; prints per run the child process's CPU time (user + sys, every thread: imports, the
three fits, writing their layers), its wall time, the load average, and each fit's evaluations,
final objective and wall seconds (fit_examples.py's table), then each tree's mean CPU time. CPU time,
not wall: the machine is shared, and a run's wall time there scatters by several times.
"""

import argparse
import os
import re
import resource
import subprocess
import sys
import time


def main(argv=None) -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("trees", nargs="+", help="NAME=TREE")
    args = parser.parse_args(argv)
    trees = dict(t.split("=", 1) for t in args.trees)
    cpu = {name: [] for name in trees}
    for k in range(1, args.rounds + 1):
        for name, tree in trees.items():
            before = resource.getrusage(resource.RUSAGE_CHILDREN)
            started = time.perf_counter()
            out = subprocess.run(["nice", sys.executable, "benchmarks/fit_examples.py"], cwd=tree, capture_output=True,
                                 text=True, env={**os.environ, "PYTHONPATH": tree})
            after = resource.getrusage(resource.RUSAGE_CHILDREN)
            if out.returncode:
                print(out.stderr[-2000:], file=sys.stderr)
                return 1
            seconds = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
            cpu[name].append(seconds)
            rows = [[c.strip() for c in line.split("|")[1:-1]] for line in out.stdout.splitlines()
                    if re.match(r"\| (street_lamps|foggy_pier|god_rays) \|", line)]
            print(f"round {k} {name}: cpu {seconds:.2f} s, process wall {time.perf_counter() - started:.1f} s, "
                  f"load {os.getloadavg()[0]:.1f}; "
                  + "; ".join(f"{c[0]} ev {c[4]} final {c[6]} wall {c[7]}" for c in rows), flush=True)
    for name, values in cpu.items():
        print(f"{name}: mean cpu {sum(values) / len(values):.2f} s over {len(values)} rounds")
    return 0


if __name__ == "__main__":
    sys.exit(main())
