"""Regenerate every chart and table under docs/ in one go, and say how long it took.

    python benchmarks/regenerate.py

Runs, one after the other in fresh processes: the speed-against-accuracy chart (chart.py:
docs/speed_accuracy.png and .md), the stability suite (stability.py: docs/stability.md and
.json), the example fits beside the thesis' Table 5.1 (fit_examples.py: docs/fit_examples.md), and
the default fit against the commit before the fit package, side by side (versus.py: docs/versus.md).
"""

import pathlib
import subprocess
import sys
import time

HERE = pathlib.Path(__file__).resolve().parent
DOCS = HERE.parent / "docs"
STEPS = [
    ["chart.py", "--out-dir", str(DOCS)],
    ["stability.py", "--out-dir", str(DOCS)],
    ["fit_examples.py", "--out", str(DOCS / "fit_examples.md")],
    ["versus.py", "--out", str(DOCS / "versus.md")],
]


def main() -> int:
    DOCS.mkdir(exist_ok=True)
    started = time.perf_counter()
    for step in STEPS:
        t = time.perf_counter()
        code = subprocess.call([sys.executable, str(HERE / step[0]), *step[1:]], stdout=subprocess.DEVNULL)
        print(f"{step[0]}: exit {code}, {time.perf_counter() - t:.0f} s", file=sys.stderr)
        if code:
            return code
    print(f"docs/ regenerated in {time.perf_counter() - started:.0f} s", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
