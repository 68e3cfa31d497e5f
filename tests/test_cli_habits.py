"""What a TD expects of a command-line tool: --version, -q and -v, progress in a farm log, and errors
as JSON objects under --json."""

import io
import json
import shutil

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
    progress.update("10 evaluations, objective 0.5")
    progress.close()
    line = log.getvalue().strip()
    assert line.startswith("usdfog: fit: 10 evaluations, objective 0.5, ") and line.endswith(" s")
    quiet = io.StringIO()
    Progress("fit", quiet=True, stream=quiet, every=0.0).update("x")
    assert quiet.getvalue() == ""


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
