"""What a TD expects of a command-line tool: --version, -q and -v, progress in a farm log, and errors
as JSON objects under --json."""

import dataclasses
import io
import json
import re
import shutil
import time

import numpy as np
import OpenImageIO as oiio

from usdfog import __version__
from usdfog.progress import Progress

from fitting import REPO, run, setup
from test_fit import LAMPS_TRUTH, _lamp_patterns


def test_version(capsys):
    assert run(capsys, "--version") == (0, f"{__version__}\n", "")


def test_an_error_under_json_is_also_a_json_object(capsys, tmp_path):
    code, out, err = run(capsys, "fit", tmp_path / "nope.usda", "--json")
    assert code == 3 and err == f"usdfog: error: {tmp_path / 'nope.usda'}: no such stage file\n"
    assert json.loads(out) == {"error": f"{tmp_path / 'nope.usda'}: no such stage file", "exit_code": 3,
                               "subject": str(tmp_path / "nope.usda")}


def test_quiet_leaves_only_the_result_and_verbose_adds_the_model(capsys, tmp_path):
    stage = setup(tmp_path, "street_lamps", LAMPS_TRUTH, capsys)
    _lamp_patterns(capsys, stage, fog=False)
    # A budget too small to converge: the fit warns, and -q keeps only the result.
    code, out, err = run(capsys, "fit", stage, "--steps", 48, "--max-evals", 3)
    assert code == 0 and "usdfog: warning: not converged (budget)" in err
    code, out, err = run(capsys, "-q", "fit", stage, "--steps", 48, "--max-evals", 3)
    assert code == 0 and err == "" and out.startswith(str(stage.with_name("street_lamps.fogfit.usda")))
    code, out, err = run(capsys, "-v", "fit", stage, "--steps", 48)
    model = next(l for l in err.splitlines() if l.startswith("usdfog: model: "))
    assert json.loads(model[len("usdfog: model: "):])["steps"] == 48


def test_progress_in_a_log_is_a_line_every_few_seconds():
    log = io.StringIO()
    progress = Progress("fit", stream=log, every=0.0)
    progress.update("10 evaluations (budget 40), objective 0.5", 0.25, bound=True)
    progress.close()
    line = log.getvalue().strip()
    assert re.fullmatch(r"usdfog: fit: 10 evaluations \(budget 40\), objective 0\.5, 25%, [\d.]+ s elapsed, "
                        r"at most \d+ s left", line), line
    quiet = io.StringIO()
    Progress("fit", quiet=True, stream=quiet, every=0.0).update("x")
    assert quiet.getvalue() == ""


def _elapsed(err: str, label: str) -> list[float]:
    """The elapsed seconds of each `usdfog: LABEL: ...` progress line of a log."""
    return [float(m.group(1)) for m in re.finditer(rf"^usdfog: {label}: .*?, ([\d.]+) s elapsed", err, re.M)]


def test_a_fit_in_a_log_says_how_far_it_is_at_the_promised_interval(capsys, tmp_path, monkeypatch):
    """Off a terminal (capsys), a fit of several seconds prints a progress line every LOG_EVERY s (here
    0.3 s, to keep the test short): its evaluations against the budget, percent, elapsed and the time
    left at most, from a heartbeat however long a phase goes without a trial. The gaps are checked
    against the interval loosely (never an absolute time: the machine is shared)."""
    from usdfog import progress
    stage = setup(tmp_path, "street_lamps", LAMPS_TRUTH, capsys)
    _lamp_patterns(capsys, stage, fog=False)
    monkeypatch.setattr(progress, "LOG_EVERY", 0.3)
    started = time.monotonic()
    code, out, err = run(capsys, "fit", stage, "--steps", 48)
    seconds = time.monotonic() - started
    assert code == 0, err
    lines = [l for l in err.splitlines() if l.startswith("usdfog: fit: ")]
    assert lines and all(re.fullmatch(r"usdfog: fit: \d+ evaluations \(budget 6000\), objective \S+, \d+%, "
                                      r"[\d.]+ s elapsed(, at most \d+ s left)?", l) for l in lines), lines
    elapsed = _elapsed(err, "fit")
    gaps = np.diff(elapsed)
    assert (gaps >= 0.3 - 0.11).all(), elapsed            # never more often than the interval (printed to 0.1 s)
    # About one line per interval of the fit's time (loosely: a loaded machine delays the heartbeat).
    assert len(lines) >= 0.25 * seconds / 0.3 - 2, (len(lines), seconds)
    assert gaps.size == 0 or gaps.max() < max(3.0, 0.5 * seconds), elapsed


def test_render_in_a_log_says_how_far_it_is_and_ends_with_its_line(capsys, tmp_path, monkeypatch):
    """`render` off a terminal: progress lines (percent of the tiles, elapsed) for a frame of more than
    one tile (300x240: 2), none for one tile (an error then stays one line), and the final line."""
    from usdfog import progress
    monkeypatch.setattr(progress, "LOG_EVERY", 0.25)
    out_path = tmp_path / "a.exr"
    code, _, err = run(capsys, "render", REPO / "examples/street_lamps/street_lamps.usda", "-o", out_path,
                       "--resolution", "300x240", "--steps", "8")
    assert code == 0, err
    assert re.search(r"^usdfog: render: (setting up \(shadow maps, the quadrature\)|\d+/\d+ tiles, \d+%), "
                     r"[\d.]+ s elapsed", err, re.M), err
    assert (np.diff(_elapsed(err, "render")) >= 0.25 - 0.11).all(), err   # (printed to 0.1 s)
    assert re.search(rf"^usdfog: wrote {re.escape(str(out_path))} \(300x240 at time Default, .* s\)$", err, re.M), err
    code, _, err = run(capsys, "render", REPO / "examples/street_lamps/street_lamps.usda", "-o", out_path,
                       "--resolution", "120x80", "--steps", "8")
    assert code == 0 and "usdfog: render: " not in err and err.startswith("usdfog: wrote "), err
    code, _, err = run(capsys, "-q", "render", REPO / "examples/street_lamps/street_lamps.usda", "-o", out_path,
                       "--resolution", "60x40")
    assert code == 0 and err == ""


def test_a_light_usdfog_cannot_render_is_named_in_a_warning(capsys, tmp_path):
    shutil.copyfile(REPO / "examples/street_lamps/street_lamps.usda", tmp_path / "street_lamps.usda")
    shot = tmp_path / "shot.usda"
    shot.write_text('#usda 1.0\n(\n    subLayers = [@./street_lamps.usda@]\n)\ndef DomeLight "Sky" {\n'
                    '    asset inputs:texture:file = @sky.exr@\n}\n')
    code, _, err = run(capsys, "render", shot, "-o", tmp_path / "a.exr", "--resolution", "30x20", "--steps", 4)
    assert code == 0
    assert ("usdfog: warning: /Sky: DomeLight with inputs:texture:file is not supported (a dome of uniform "
            "colour is); not rendered") in err


def test_inspect_names_an_area_lights_cells_and_render_takes_other_counts(capsys, tmp_path):
    from test_area_lights import CAMERA, GROUND, light_usda
    from conftest import HEADER
    stage = tmp_path / "panel.usda"
    stage.write_text(HEADER + 'def Xform "World" {\n' + CAMERA + GROUND
                     + light_usda("RectLight", (0.5, 1.2, -0.5), width=2, height=1) + "\n}\n")
    code, out, _ = run(capsys, "inspect", stage)
    assert code == 0 and ("light     /World/Light  rect, width 2 x height 1, area 2; L = [5.0, 5.0, 5.0] nits, "
                          "L A = [10.0, 10.0, 10.0], rendered as 18 cells") in out
    code, out, _ = run(capsys, "inspect", stage, "--json")
    light = json.loads(out)["lights"][0]
    assert (light["size"], light["area"], light["emitters"], light["emissionTimesArea"]) == (
        {"width": 2.0, "height": 1.0}, 2.0, 18, [10.0, 10.0, 10.0])
    images = {}
    for cells in (1, 64):
        out_path = tmp_path / f"cells{cells}.exr"
        assert run(capsys, "render", stage, "-o", out_path, "--resolution", "24x16", "--steps", 8,
                   "--area-samples", cells)[0] == 0
        images[cells] = oiio.ImageBuf(str(out_path)).get_pixels(oiio.FLOAT)
    # One cell is a point light at the panel's centre: brighter right under it, dimmer to the sides.
    assert not np.allclose(images[1], images[64], rtol=0.02)


def test_help_texts_keep_the_extras_in_their_pip_lines():
    """Rich markup took `[pathtrace]` for a tag: `fit --help` printed pip install 'usdfog'."""
    import subprocess
    import sys
    env = {**__import__("os").environ, "COLUMNS": "400"}
    for command, extra in (("fit", "pathtrace"), ("blender", "blender")):
        done = subprocess.run([sys.executable, "-m", "usdfog", command, "--help"], capture_output=True, text=True,
                              env=env, timeout=120)
        assert done.returncode == 0 and f"pip install 'usdfog[{extra}]'" in done.stdout, done.stdout


def test_pattern_list_shows_every_setting_and_the_report_labels_its_panels_and_counts_every_evaluation(
        capsys, tmp_path):
    """`pattern list` names the objective, the scattering and the lights to fit besides the target;
    `fit --report`'s contact sheet has a label strip over its three panels, and the convergence curve
    runs to the evaluations the fit reports (it stopped at the last improvement)."""
    from usdfog.fit import report
    stage = setup(tmp_path, "street_lamps", LAMPS_TRUTH, capsys)
    _lamp_patterns(capsys, stage, fog=False)
    assert run(capsys, "pattern", "settings", stage, "--fit-light", "/World/Lights/LampLeft",
               "--objective", "rgb")[0] == 0
    code, out, _ = run(capsys, "pattern", "list", stage)
    assert code == 0
    assert "objective rgb  scattering single  alpha 1 beta 1  lights to fit /World/Lights/LampLeft" in out, out
    assert re.search(r"scene resolution (\d+x\d+|\(default\))", out), out
    code, out, err = run(capsys, "fit", stage, "--steps", 48, "--json", "--report", tmp_path / "report")
    assert code == 0, err
    result = json.loads(out)
    sheet = oiio.ImageInput.open(str(tmp_path / "report/contact_sheet.png"))
    pixels = sheet.read_image(oiio.FLOAT)
    sheet.close()
    strip = pixels[:report.LABEL_HEIGHT]
    assert pixels.shape[0] == 80 + report.LABEL_HEIGHT            # the scene image's height and the strip
    width = pixels.shape[1]
    thirds = [strip[:, : width // 3], strip[:, width // 3: 2 * width // 3], strip[:, 2 * width // 3:]]
    assert all((t > 0.5).any() for t in thirds)                    # text over each panel
    assert (pixels[report.LABEL_HEIGHT:] > 0).any()

    # The case: the last improvement at evaluation 20 of the 23 the fit counts.
    record = dataclasses.make_dataclass("Record", ["history", "evaluations", "objective"])
    evals, values = report.curve(record(((1, 4.0), (5, 2.0), (20, 1.0)), 23, 1.0))
    assert evals == (1, 5, 20, 23) and values == (4.0, 2.0, 1.0, 1.0)
    assert result["evaluations"] > 0


def test_the_readme_s_exit_codes_are_the_error_classes_codes():
    """README's table is the one list of exit codes (errors.py had a second one that nothing read and
    that had drifted from it): every code an error class carries is in the table, and every code in
    the table is one of those, success, a bug (1) or a signal's (130, 143)."""
    import re

    from usdfog import errors

    # Every module that defines an error class, imported, so that its subclasses are found.
    import usdfog.batch.engine  # noqa: F401
    import usdfog.draw.session  # noqa: F401

    text = (REPO / "README.md").read_text()
    table = text.split("### Exit codes", 1)[1].split("\n\n", 2)[1]
    listed = {int(m) for m in re.findall(r"^\| (\d+) \|", table, flags=re.M)}

    def classes(cls):
        return {cls, *(c for sub in cls.__subclasses__() for c in classes(sub))}

    carried = {c.exit_code for c in classes(errors.UsdFogError)}
    assert listed == carried | {0, 1, 130, 143}, (sorted(listed), sorted(carried))
