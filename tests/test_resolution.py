"""Asset identifiers as the resolver finds them, and the stage's RenderSettings resolution."""

import json
import os
import shutil
import subprocess
import sys

import OpenImageIO as oiio

from fitting import REPO, run
from usdfog.usd.read import read_scene

STAGE = REPO / "examples/street_lamps/street_lamps.usda"


def test_the_stage_argument_is_found_on_the_resolver_s_search_path(tmp_path):
    """A bare name, not in the working directory, found in PXR_AR_DEFAULT_SEARCH_PATH as usdview
    finds it; a fit's layer goes beside the file it found."""
    assets, work = tmp_path / "assets", tmp_path / "work"
    assets.mkdir(), work.mkdir()
    shutil.copyfile(STAGE, assets / "street_lamps.usda")
    env = dict(os.environ, PXR_AR_DEFAULT_SEARCH_PATH=str(assets))
    done = subprocess.run([sys.executable, "-m", "usdfog", "inspect", "street_lamps.usda", "--json"], cwd=work,
                          env=env, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout)["camera"]["path"] == "/World/Camera"
    done = subprocess.run([sys.executable, "-m", "usdfog", "inspect", "nowhere.usda"], cwd=work, env=env,
                          capture_output=True, text=True, timeout=120)
    assert (done.returncode, done.stderr) == (3, "usdfog: error: nowhere.usda: no such stage file\n")


def _shot(tmp_path, metadata: str, body: str):
    """A shot that sublayers a copy of the street example, with its own metadata and prims."""
    shutil.copyfile(STAGE, tmp_path / "street_lamps.usda")
    stage = tmp_path / "shot.usda"
    stage.write_text(f"#usda 1.0\n(\n{metadata}    subLayers = [@./street_lamps.usda@]\n)\n{body}")
    return stage


def test_render_settings_resolution_is_the_default(tmp_path, capsys):
    stage = _shot(tmp_path, '    renderSettingsPrimPath = "/Render/Main"\n',
                  'def Scope "Render" {\n    def RenderSettings "Main" {\n        uniform int2 resolution = (96, 54)\n'
                  '    }\n}\n')
    assert read_scene(stage).camera.render_resolution == (96, 54)
    code, _, err = run(capsys, "render", stage, "-o", tmp_path / "a.exr", "--steps", 8)
    assert code == 0, err
    spec = oiio.ImageInput.open(str(tmp_path / "a.exr")).spec()
    assert (spec.width, spec.height) == (96, 54)
    # Without renderSettingsPrimPath, the only RenderSettings under /Render serves; a bad one is named.
    stage.write_text(stage.read_text().replace('    renderSettingsPrimPath = "/Render/Main"\n', "")
                     .replace("(96, 54)", "(0, 54)"))
    code, _, err = run(capsys, "render", stage, "-o", tmp_path / "b.exr", "--steps", 8)
    assert (code, err) == (4, "usdfog: error: /Render/Main.resolution: needs a positive width and height (is 0x54)\n")
    # One past what --resolution takes would reach the GL allocation: refused, named, nothing written.
    stage.write_text(stage.read_text().replace("(0, 54)", "(200000, 100000)"))
    code, _, err = run(capsys, "render", stage, "-o", tmp_path / "c.exr", "--steps", 8)
    assert (code, err) == (4, "usdfog: error: /Render/Main.resolution: a side above 16384 pixels (is 200000x100000)\n")
    assert not (tmp_path / "c.exr").exists()


def test_inspect_says_the_time_it_read_and_the_medium_s_units(tmp_path, capsys):
    stage = _shot(tmp_path, "    metersPerUnit = 0.01\n",
                  'over "World" {\n    over "Fog" {\n        float usdfog:extinction.timeSamples = { 1: 0.1, 3: 0.3 }\n'
                  '    }\n}\n')
    code, out, _ = run(capsys, "inspect", stage, "--time", 2)
    assert code == 0 and out.splitlines()[0] == f"stage     {stage}  at time 2, metersPerUnit 0.01, upAxis Y"
    assert "sigma_t 0.2 per scene unit (20 per metre)" in out
    code, out, _ = run(capsys, "inspect", stage, "--json")
    data = json.loads(out)
    assert data["time"] is None and data["medium"]["units"]["extinctionPerMetre"] == "per metre (metersPerUnit 0.01)"
