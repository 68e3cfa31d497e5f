"""`--report DIR`: a contact sheet (initial | target | fitted, patterns drawn) and the convergence curve."""

from __future__ import annotations

import pathlib

import numpy as np
import OpenImageIO as oiio

from ..errors import OutputError
from ..images import display_encode
from ..patterns import sample_points

COLORS = {"glow": (1.0, 0.85, 0.1), "fog": (0.2, 0.9, 1.0), "ray": (1.0, 0.3, 0.9)}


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


def contact_sheet(problem, evaluator, result) -> np.ndarray:
    initial = display_encode(evaluator.render(), problem.colour_choice)
    fitted = display_encode(evaluator.render(result.medium, result.lights), problem.colour_choice)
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
    sheet = oiio.ImageBuf(oiio.ImageSpec(sheet_w, h, 3, oiio.FLOAT))
    x = 0
    for panel in panels:
        oiio.ImageBufAlgo.paste(sheet, x, 0, 0, 0, panel)
        x += panel.spec().width + gap
    return sheet.get_pixels(oiio.FLOAT)


def write_report(outputs, directory: pathlib.Path, problem, evaluator, result):
    """The report's files (job.REPORT_FILES), staged in `outputs` (usdfog.outputs.Outputs)."""
    import matplotlib
    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    outputs.directory(directory)
    sheet = contact_sheet(problem, evaluator, result)
    out = oiio.ImageBuf(oiio.ImageSpec(sheet.shape[1], sheet.shape[0], 3, oiio.FLOAT))
    out.set_pixels(oiio.ROI(), np.ascontiguousarray(sheet))
    if not out.write(str(outputs.stage(directory / "contact_sheet.png")), "uint8"):
        raise OutputError(f"{directory / 'contact_sheet.png'}: cannot write ({out.geterror()})")
    evals, values = zip(*result.history) if result.history else ((0,), (result.objective,))
    fig, ax = plt.subplots(figsize=(6, 3.5), dpi=110)
    ax.step(evals, values, where="post")
    ax.set_yscale("log")
    ax.set_xlabel("evaluations")
    ax.set_ylabel("objective O (best so far)")
    ax.set_title("usdfog fit: convergence")
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(outputs.stage(directory / "convergence.png"), format="png")
    plt.close(fig)
