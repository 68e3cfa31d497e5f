"""`fit --report`'s two panel renders (initial, fitted), before and after issue-34c in one run: the
fixed-step march at the fit's step count (Evaluator.render, what the report rendered) against the
frame quadrature at each tolerance asked (Evaluator.render_frame, `usdfog render`'s way), each
panel's time and its difference from the march in the contact sheet's 8-bit display steps; with
`--reference STEPS`, both against a march at STEPS (which of the two is nearer the integral).

    python benchmarks/report_speed.py examples/street_lamps examples/foggy_pier [--tolerance 0.03 0.5] [--reference 1024]

Each example is fitted as `usdfog fit STAGE --layer fit.usda` fits it (job.run_fit); the panels are
rendered where run_fit would write the report, with its problem, evaluator and result. Markdown on
stdout.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import sys
import tempfile
import time

import numpy as np

import usdfog.fit.report
from usdfog.images import display_encode
from usdfog.job import job_from_fields, run_fit


def eight_bit(image: np.ndarray, colour) -> np.ndarray:
    """The panel as the contact sheet's PNG holds it (display values rounded to 8 bits)."""
    return np.clip(np.round(display_encode(image, colour) * 255), 0, 255)


def _row(name, panel, render, seconds, image, against) -> str:
    diff = np.abs(image - against) if against is not None else None
    scores = (f"{diff.max():.0f} | {np.sqrt(np.mean(diff ** 2)):.3f} | {int((diff > 1).sum())}"
              if diff is not None else " | | ")
    return f"| {name} | {panel} | {render} | {seconds:.2f} | {scores} |"


def measure(name: str, tolerances: list[float], reference: int | None) -> list[str]:
    rows = []

    def panels(outputs, directory, problem, evaluator, result, progress=None):
        values = {"initial": (None, None), "fitted": (result.medium, result.lights)}
        march, first = {}, {}
        for panel, (medium, lights) in values.items():
            started = time.perf_counter()
            march[panel] = eight_bit(evaluator.renderer.render(lights, medium, evaluator.steps), problem.colour_choice)
            rows.append(_row(name, panel, f"march, {evaluator.steps} steps", time.perf_counter() - started,
                             march[panel], None))
        for tolerance in tolerances:
            for panel, (medium, lights) in values.items():
                started = time.perf_counter()
                image = eight_bit(evaluator.render_frame(medium, lights, tolerance), problem.colour_choice)
                rows.append(_row(name, panel, f"quadrature, tolerance {tolerance:g}", time.perf_counter() - started,
                                 image, march[panel]))
                first.setdefault(panel, image)
        if reference is None:
            return
        for panel, (medium, lights) in values.items():
            started = time.perf_counter()
            truth = eight_bit(evaluator.renderer.render(lights, medium, reference), problem.colour_choice)
            seconds = time.perf_counter() - started
            rows.append(_row(name, panel, f"the march against a {reference}-step march", seconds, march[panel], truth))
            rows.append(_row(name, panel, f"tolerance {tolerances[0]:g} against the {reference}-step march", seconds,
                             first[panel], truth))

    usdfog.fit.report.write_report = panels     # run_fit imports it when it writes the report
    folder = pathlib.Path(name)
    stage = next(p for p in folder.glob("*.usda") if p.name not in ("fit.usda", "look.usda"))
    with tempfile.TemporaryDirectory() as out:
        run_fit(job_from_fields(dict(stage=stage, layers=[folder / "fit.usda"], out=pathlib.Path(out) / "fit.usda",
                                     report=pathlib.Path(out) / "report")))
    return rows


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("examples", nargs="+")
    parser.add_argument("--tolerance", nargs="+", type=float, default=[0.03])
    parser.add_argument("--reference", type=int, help="also score the first tolerance's panels and the "
                        "march's against a march at this many steps (its time in both rows)")
    args = parser.parse_args()
    print(f"`{' '.join(['python', 'benchmarks/report_speed.py', *sys.argv[1:]])}`, load "
          f"{' '.join(f'{x:.2f}' for x in os.getloadavg())} at the start\n")
    print("| example | panel | render (against the march, or as named) | s | max 8-bit steps apart | RMS | "
          "pixels over 1 step apart |\n"
          "|---|---|---|---|---|---|---|")
    for name in args.examples:
        for row in measure(name.rstrip("/"), args.tolerance, args.reference):
            print(row, flush=True)
    print(f"\nload {' '.join(f'{x:.2f}' for x in os.getloadavg())} at the end")


if __name__ == "__main__":
    main()
