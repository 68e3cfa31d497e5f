"""`--report DIR`: a contact sheet (initial | target | fitted, patterns drawn, each panel labelled)
and the convergence curve (the best objective so far, up to the fit's last evaluation)."""

from __future__ import annotations

import dataclasses
import pathlib

import numpy as np
import OpenImageIO as oiio

from ..errors import OutputError
from ..images import display_encode
from ..patterns import sample_points

COLORS = {"glow": (1.0, 0.85, 0.1), "fog": (0.2, 0.9, 1.0), "ray": (1.0, 0.3, 0.9)}
LABELS = ("initial (the stage)", "target", "fitted")
LABEL_HEIGHT = 18        # pixels of the strip above the panels that names them


def _buf(display: np.ndarray) -> oiio.ImageBuf:
    buf = oiio.ImageBuf(oiio.ImageSpec(display.shape[1], display.shape[0], 3, oiio.FLOAT))
    buf.set_pixels(oiio.ROI(), np.ascontiguousarray(display, dtype=np.float32))
    return buf


def _draw(buf: oiio.ImageBuf, problem, side: str):
    for pattern in problem.patterns:
        scene, target = sample_points(pattern)
        points = scene if side == "scene" else target
        color = COLORS[pattern.kind]
        for x, y in points:
            oiio.ImageBufAlgo.render_box(buf, int(x) - 1, int(y) - 1, int(x) + 1, int(y) + 1, color, fill=True)
        if pattern.kind != "glow":
            (x0, y0), (x1, y1) = points[0], points[-1]
            oiio.ImageBufAlgo.render_line(buf, int(x0), int(y0), int(x1), int(y1), color)


@dataclasses.dataclass(frozen=True)
class ReportProgress:
    """Where the report is, as run_fit's `progress` sees it (as job.FitProgress for the fit)."""
    what: str                   # what is being done: the panel and its tiles
    fraction: float | None      # of the report's renders done
    label = "report"            # the progress line's label
    bound = False               # the fraction is of the work itself, not of a budget

    def text(self) -> str:
        return self.what


def _panels(problem, evaluator, result, progress=None) -> tuple[np.ndarray, np.ndarray]:
    """The initial and fitted panels' display values, by the frame quadrature at the render
    command's default tolerance: the fitted panel is the frame `usdfog render` makes of the fitted layer,
    where the written values round-trip. Not the fit's fixed-step march: at 128 steps that took 46 s
    a panel on the street against 8-11 s, on 2 loaded cores, and the two differ by at most one 8-bit
    step, 0.04 RMS (benchmarks/results/report_speed.md)."""
    images = []
    for index, (name, medium, lights) in enumerate((("initial", None, None),
                                                     ("fitted", result.medium, result.lights))):
        where = f"the {name} panel ({index + 1} of 2)"
        tiles = None
        if progress is not None:
            progress(ReportProgress(f"{where}: choosing the quadrature", index / 2))
            tiles = lambda done, total: progress(ReportProgress(f"{where}: {done}/{total} tiles",
                                                                (index + done / total) / 2))
        images.append(display_encode(evaluator.render_frame(medium, lights, progress=tiles), problem.colour_choice))
    return images[0], images[1]


def contact_sheet(problem, evaluator, result, progress=None) -> np.ndarray:
    initial, fitted = _panels(problem, evaluator, result, progress)
    h = initial.shape[0]
    target = problem.target.display
    # The target is shown at the scene image's height, so the three panels line up.
    width_t = max(1, round(target.shape[1] * h / target.shape[0]))
    panels = [_buf(initial), _buf(target), _buf(fitted)]
    _draw(panels[0], problem, "scene")
    _draw(panels[1], problem, "target")
    _draw(panels[2], problem, "scene")
    panels[1] = oiio.ImageBufAlgo.resize(panels[1], roi=oiio.ROI(0, width_t, 0, h, 0, 1, 0, 3))
    gap = 8
    sheet_w = initial.shape[1] * 2 + width_t + 2 * gap
    sheet = oiio.ImageBuf(oiio.ImageSpec(sheet_w, h + LABEL_HEIGHT, 3, oiio.FLOAT))
    x = 0
    for panel, label in zip(panels, LABELS):
        oiio.ImageBufAlgo.paste(sheet, x, LABEL_HEIGHT, 0, 0, panel)
        # A strip above the panel, not over it: the image and its patterns stay whole.
        oiio.ImageBufAlgo.render_text(sheet, x + 2, LABEL_HEIGHT - 5, label, LABEL_HEIGHT - 6, "", (1.0, 1.0, 1.0))
        x += panel.spec().width + gap
    return sheet.get_pixels(oiio.FLOAT)


def curve(result) -> tuple[tuple[int, ...], tuple[float, ...]]:
    """The convergence plot's steps: (evaluations, best objective so far) at each improvement, and
    the best held to the last evaluation the fit counts (result.evaluations, as `fit` reports it)."""
    evals, values = zip(*result.history) if result.history else ((0,), (result.objective,))
    if evals[-1] < result.evaluations:
        evals, values = (*evals, result.evaluations), (*values, values[-1])
    return tuple(evals), tuple(values)


def write_report(outputs, directory: pathlib.Path, problem, evaluator, result, progress=None):
    """The report's files (job.REPORT_FILES), staged in `outputs` (usdfog.outputs.Outputs);
    `progress(ReportProgress)` as the panels render."""
    outputs.directory(directory)
    sheet = contact_sheet(problem, evaluator, result, progress)
    if progress is not None:
        progress(ReportProgress("writing the contact sheet and the convergence curve", None))
    import matplotlib
    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    out = oiio.ImageBuf(oiio.ImageSpec(sheet.shape[1], sheet.shape[0], 3, oiio.FLOAT))
    out.set_pixels(oiio.ROI(), np.ascontiguousarray(sheet))
    if not out.write(str(outputs.stage(directory / "contact_sheet.png")), "uint8"):
        raise OutputError(f"{directory / 'contact_sheet.png'}: cannot write ({out.geterror()})")
    evals, values = curve(result)
    fig, ax = plt.subplots(figsize=(6, 3.5), dpi=110)
    ax.step(evals, values, where="post")
    ax.set_yscale("log")
    ax.set_xlabel(f"evaluations ({result.evaluations} in all)")
    ax.set_ylabel("objective O (best so far)")
    ax.set_title("usdfog fit: convergence")
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(outputs.stage(directory / "convergence.png"), format="png")
    plt.close(fig)
