"""`fit --into` edits the shot's root layer as a person would (issue 21, point 2): only the header's
sublayer list changes, an earlier fit layer's entry is replaced rather than stacked, and a stage that
is its own shot takes its own fit."""

import json
import shutil

import numpy as np
import pytest
from pxr import Sdf

from fitting import REPO, W, H, overs, run
from usdfog.usd.header import HeaderError, sublayers, with_sublayer
from usdfog.usd.read import read_scene

NEW = "./shot.fogfit.usda"


def _fit_entry(path: str) -> bool:
    return path.endswith(".fogfit.usda") or path == "./other.usda"


def _parsed(text: str) -> list[str]:
    layer = Sdf.Layer.CreateAnonymous(".usda")
    assert layer.ImportFromString(text), text
    return list(layer.subLayerPaths)


def _outside_list(text: str) -> tuple[str, str]:
    """The text before the sublayer list's "[" and after its "]" (there is one list)."""
    start = text.index("subLayers = [") + len("subLayers = [")
    return text[:start], text[text.index("]", start):]


HEADERS = {
    # a header with comments, a doc string holding brackets, a dictionary with a "subLayers" key of
    # its own, several entries with a layer offset and comments among them, an earlier fit
    "several": ('#usda 1.0\n(\n    # shot 010: fx over lighting over the set\n    doc = """Shot (010) ] [ the pier"""\n'
                '    customLayerData = {\n        string subLayers = "not the list"\n    }\n'
                '    subLayers = [\n        # fit first\n        @./old.fogfit.usda@,\n'
                '        @./fx.usda@ (offset = 10; scale = 2),  // fx, retimed\n        @./lgt.usda@\n    ]\n'
                '    metersPerUnit = 0.01\n    upAxis = "Z"\n)\n\n# the set comes in by payload\n'
                'def Xform "Set" (payload = @./set.usda@) {}\n'),
    "one": '#usda 1.0\n(\n    upAxis = "Z"\n    subLayers = [@./lgt.usda@]\n)\n',
    "stacked": '#usda 1.0\n(\n    subLayers = [@./a.fogfit.usda@, @./lgt.usda@, @./other.usda@, @./cam.usda@]\n)\n',
    "stacked-at-the-end": ('#usda 1.0\n(\n    subLayers = [\n        @./lgt.usda@,\n        @./a.fogfit.usda@,\n'
                           '        @./b.fogfit.usda@,  # an older one\n        @./other.usda@\n    ]\n)\n'),
    "empty": '#usda 1.0\n(\n    subLayers = []\n)\n',
}


@pytest.mark.parametrize("name", sorted(HEADERS))
def test_the_sublayer_list_is_edited_in_the_text(name):
    text = HEADERS[name]
    before = _parsed(text)
    edited = with_sublayer(text, NEW, _fit_entry)
    first = next((k for k, p in enumerate(before) if _fit_entry(p)), None)    # an earlier fit's place
    wanted = [NEW] + before if first is None else \
        [NEW if k == first else p for k, p in enumerate(before) if k == first or not _fit_entry(p)]
    assert _parsed(edited) == sublayers(edited) == wanted
    if name == "several":
        # Every byte outside the list kept; inside it, only the old fit's path changed.
        assert _outside_list(edited) == _outside_list(text)
        assert edited == text.replace("@./old.fogfit.usda@", f"@{NEW}@")
        assert Sdf.Layer.CreateAnonymous(".usda").ImportFromString(edited)
    if name == "one":
        assert edited == text.replace("[@./lgt.usda@]", f"[@{NEW}@, @./lgt.usda@]")
    if name == "stacked":       # two earlier fits: one entry left, in the first one's place
        assert edited == text.replace("@./a.fogfit.usda@", f"@{NEW}@").replace("@./other.usda@, ", "")
    if name == "stacked-at-the-end":     # the first earlier fit's place; the run after it goes whole
        assert edited == ('#usda 1.0\n(\n    subLayers = [\n        @./lgt.usda@,\n        @./shot.fogfit.usda@\n'
                          '    ]\n)\n')
    assert with_sublayer(edited, NEW, _fit_entry) == edited        # idempotent


def test_a_header_without_a_list_gets_one_and_the_rest_stays():
    bare = '#usda 1.0\n\n# no metadata\ndef Xform "World" {}\n'
    edited = with_sublayer(bare, NEW, _fit_entry)
    assert _parsed(edited) == [NEW] and edited.endswith(bare[len("#usda 1.0\n"):])
    meta = '#usda 1.0\n(\n    # the shot\n    defaultPrim = "World"\n)\ndef Xform "World" {}\n'
    edited = with_sublayer(meta, NEW, _fit_entry)
    assert _parsed(edited) == [NEW]
    assert edited == meta.replace(')\n', f'    subLayers = [\n        @{NEW}@\n    ]\n)\n', 1)
    for bad in ('#usda 1.0\n(\n    subLayers = [@./a.usda@ @./b.usda@]\n)\n', '#usda 1.0\n(\n    doc = "open\n)\n'):
        with pytest.raises(HeaderError):
            with_sublayer(bad, NEW, _fit_entry)


SHOT = """#usda 1.0
(
    # Shot 010. Lighting is in lgt.usda; keep this header tidy, it is reviewed.
    doc = \"\"\"The pier at dusk (see the [wiki])\"\"\"
    startTimeCode = 1001
    endTimeCode = 1001
    subLayers = [
        # lighting and set
        @./lgt.usda@
    ]
    metersPerUnit = 1
)

# The shot adds nothing of its own yet.
over "World" (
    doc = "kept as written"
)
{
}
"""


def _shot(tmp_path, capsys):
    """god_rays as the lighting sublayer of a commented shot, its own target and three ray lines
    started at the spot's pixel."""
    shutil.copyfile(REPO / "examples/god_rays/god_rays.usda", tmp_path / "lgt.usda")
    shot = tmp_path / "shot.usda"
    shot.write_text(SHOT)
    code, _, err = run(capsys, "render", shot, "-o", tmp_path / "t.exr", "--resolution", f"{W}x{H}", "--steps", 16)
    assert code == 0, err
    code, _, err = run(capsys, "pattern", "settings", shot, "--target-image", tmp_path / "t.exr",
                       "--scene-resolution", f"{W}x{H}")
    assert code == 0, err
    for end in ("30,60", "60,70", "100,75"):
        code, _, err = run(capsys, "pattern", "add", shot, "ray", "--light", "/World/Lights/Spot", "--scene", end,
                           "--target", end)
        assert code == 0, err
    return shot


def test_a_stage_that_is_its_own_shot_takes_its_own_fit_and_keeps_its_bytes(tmp_path, capsys):
    shot = _shot(tmp_path, capsys)
    for out, entry in ((None, "./shot.fogfit.usda"), (tmp_path / "other.usda", "./other.usda"),
                       (None, "./shot.fogfit.usda")):
        extra = [] if out is None else ["--out", out]
        code, stdout, err = run(capsys, "fit", shot, "--into", shot, "--steps", 16, "--json", *extra)
        assert code == 0, err
        result = json.loads(stdout)
        assert result["into"] == str(shot) and result["output"] == str(out or tmp_path / "shot.fogfit.usda")
        text = shot.read_text()
        # One entry, the latest fit's, in the place of the earlier one: no stacking, no other byte.
        assert text == SHOT.replace("        @./lgt.usda@\n", f"        @{entry}@,\n        @./lgt.usda@\n"), text
        layer = Sdf.Layer.FindOrOpen(str(shot))
        layer.Reload()
        assert list(layer.subLayerPaths) == [entry, "./lgt.usda"]
    # The composed shot shows the fit, at its start time code.
    code, stdout, err = run(capsys, "inspect", shot, "--json")
    assert code == 0, err
    fitted = Sdf.Layer.FindOrOpen(str(tmp_path / "shot.fogfit.usda"))
    fitted.Reload()
    extinction = fitted.GetAttributeAtPath("/World/Fog.usdfog:extinction").default
    assert json.loads(stdout)["medium"]["extinction"] == pytest.approx(extinction, rel=1e-6)


def test_a_crate_shot_is_edited_through_usd_and_says_so(tmp_path, capsys):
    shot = _shot(tmp_path, capsys)
    crate = tmp_path / "seq.usdc"          # a sequence-level layer over the shot, in crate form
    layer = Sdf.Layer.CreateNew(str(crate))
    layer.subLayerPaths = ["./shot.usda"]
    assert layer.Save()
    code, stdout, err = run(capsys, "fit", shot, "--into", crate, "--steps", 16, "--json")
    assert code == 0, err
    assert f"usdfog: warning: {crate}: not a .usda text file; its sublayer list was edited through USD, which " \
           "writes the whole file anew" in err
    layer = Sdf.Layer.FindOrOpen(str(crate))
    layer.Reload()
    assert list(layer.subLayerPaths) == ["./shot.fogfit.usda", "./shot.usda"]


TD_SHOT = """#usda 1.0
(
    # Shot 020 as a pipeline builds it: the set by payload, lighting and camera in sublayers.
    # Reviewed in version control: keep the order of this header.
    doc = \"\"\"Shot 020, the hall (centimetres, Z up)\"\"\"
    metersPerUnit = 0.01
    upAxis = "Z"
    startTimeCode = 1001
    endTimeCode = 1001
    subLayers = [
        @./lgt.usda@,  # the lighting department's
        @./cam.usda@   # layout's camera, with its film-back offset
    ]
)

def Xform "World" (
    payload = @./set.usda@</World>
)
{
}
"""
# The shot's root layer after its own fit: one sublayer entry added, every other byte as it was.
TD_FITTED = TD_SHOT.replace("        @./lgt.usda@,", "        @./shot.fogfit.usda@,\n        @./lgt.usda@,")
LGT = """#usda 1.0
over "World" {
    over "Lights" {
        def RectLight "Panel" {
            float inputs:intensity = 30
            float inputs:width = 1
            float inputs:height = 0.5
            color3f inputs:color = (0.8, 0.9, 1.0)
            double3 xformOp:translate = (4, 5, 6)
            float3 xformOp:rotateXYZ = (-90, 0, 0)
            uniform token[] xformOpOrder = ["xformOp:translate", "xformOp:rotateXYZ"]
        }
        def DistantLight "Sky" {
            float inputs:intensity = 0.05
            color3f inputs:color = (0.6, 0.7, 1.0)
            float3 xformOp:rotateXYZ = (-60, 20, 0)
            uniform token[] xformOpOrder = ["xformOp:rotateXYZ"]
        }
    }
}
"""
CAM = """#usda 1.0
over "World" {
    over "Camera" {
        float horizontalApertureOffset = 1.5
        float verticalApertureOffset = -0.8
    }
}
"""


def _td_shot(folder, capsys, truth_text: str, frames=(None,)):
    """The TD's shot of issue 21 in `folder`: a shot in centimetres and Z up, its set by payload, its
    lights (a spot, a rect, a distant) and camera (a film-back offset) in sublayers, its root layer
    commented; a target rendered from `truth_text` at each of `frames` (None: one target.exr at the
    shot's time, else target.<frame>.exr at that time), the fit set up with ray lines added without
    the light's pixel. Returns the shot and the spot's path."""
    from test_fit import _RAY_ENDS

    shutil.copyfile(REPO / "examples/god_rays/god_rays.usda", folder / "set.usda")
    for name, text in (("lgt.usda", LGT), ("cam.usda", CAM), ("shot.usda", TD_SHOT)):
        (folder / name).write_text(text)
    (folder / "truth.usda").write_text("#usda 1.0\n" + truth_text)
    shot, spot = folder / "shot.usda", "/World/Lights/Spot"
    for frame in frames:
        at = [] if frame is None else ["--time", frame]
        code, _, err = run(capsys, "render", shot, "--layer", folder / "truth.usda", "-o",
                           folder / ("target.exr" if frame is None else f"target.{frame}.exr"),
                           "--resolution", f"{W}x{H}", "--steps", 48, *at)
        assert code == 0, err
    target = folder / ("target.exr" if frames[0] is None else f"target.{frames[0]}.exr")
    code, _, err = run(capsys, "pattern", "settings", shot, "--target-image", target,
                       "--scene-resolution", f"{W}x{H}", "--fit-light", spot)
    assert code == 0, err
    s = W / 600
    for x, y in _RAY_ENDS:
        end = f"{x * s},{y * s}"
        code, _, err = run(capsys, "pattern", "add", shot, "ray", "--light", spot, "--scene", end, "--target", end,
                           "--samples", 12)
        assert code == 0, err
    return shot, spot


def _shows_the_fit(capsys, shot, fitted, spot, folder, target):
    """`inspect` and `render` without --time show the composed values `fitted` (a read Scene), the
    render matching `target` (an EXR rendered from the truth) as one at the truth does."""
    from usdfog.images import read_exr

    code, out, err = run(capsys, "inspect", shot, "--json")
    assert code == 0, err
    shown = json.loads(out)
    assert shown["time"] == 1001            # the shot's startTimeCode
    assert shown["medium"]["extinction"] == pytest.approx(fitted.medium.extinction, rel=1e-6)
    got = {l.path: l.emission for l in fitted.lights}
    assert {l["path"]: l["emission"] for l in shown["lights"]}[spot] == pytest.approx(list(got[spot]), rel=1e-5)
    code, _, err = run(capsys, "render", shot, "-o", folder / "after.exr", "--resolution", f"{W}x{H}", "--steps", 48)
    assert code == 0, err
    after, want = read_exr(folder / "after.exr"), read_exr(target)
    assert np.abs(after - want).max() <= 2e-3 * want.max()


def _within_truth(fitted, truth, spot):
    want, got = ({l.path: l.emission for l in scene.lights} for scene in (truth, fitted))
    assert np.allclose(got[spot], want[spot], rtol=1e-3), got[spot] / want[spot] - 1
    assert fitted.medium.extinction == pytest.approx(truth.medium.extinction, rel=1e-3)


def test_a_pipeline_shot_takes_its_own_fit_from_ray_lines_nobody_typed(tmp_path, capsys):
    """Issue 21's acceptance, for one frame: ray lines added without the light's pixel, `fit
    shot.usda --into shot.usda`: the spot and the fog within 0.1% of the truth, the root layer byte
    for byte as it was but for one sublayer entry, and `inspect` and `render` without --time showing
    the fitted values."""
    from test_fit import RAYS_TRUTH

    shot, spot = _td_shot(tmp_path, capsys, RAYS_TRUTH)
    code, out, err = run(capsys, "inspect", shot, "--json")
    seen = json.loads(out)
    assert seen["time"] == 1001 and seen["metersPerUnit"] == 0.01 and seen["upAxis"] == "Z"
    assert seen["camera"]["apertureOffset"] == pytest.approx([1.5, -0.8])
    assert sorted(l["kind"] for l in seen["lights"]) == ["distant", "rect", "sphere"]

    code, out, err = run(capsys, "fit", shot, "--into", shot, "--steps", 48, "--json")
    assert code == 0, err
    result = json.loads(out)
    assert result["status"] == "converged", result["message"]
    assert shot.read_text() == TD_FITTED
    truth = read_scene(shot, layers=[tmp_path / "truth.usda"])
    fitted = read_scene(shot)                       # at its start time code, the fit composed
    assert fitted.time == 1001
    _within_truth(fitted, truth, spot)
    _shows_the_fit(capsys, shot, fitted, spot, tmp_path, tmp_path / "target.exr")


# The spot brightening and the fog thinning over frames 1001-1003 (linear between the samples).
TD_RAMP = overs({"Spot": ({1001: 8500, 1003: 9500}, (1.0, 0.8, 0.6))}, extinction={1001: 0.13, 1003: 0.12})
TD_FRAMES = (1001, 1002, 1003)


def test_a_pipeline_shot_takes_its_own_fit_as_a_sequence(tmp_path, capsys):
    """Issue 21's acceptance, for a 3-frame sequence (`fit --frames`) of the same shot: the root
    layer byte for byte as it was but for one sublayer entry, every frame within 0.1% of the truth
    at its time, and `inspect` and `render` without --time (the shot's startTimeCode, 1001) showing
    the fitted values."""
    shot, spot = _td_shot(tmp_path, capsys, TD_RAMP, TD_FRAMES)
    code, out, err = run(capsys, "fit", shot, "--into", shot, "--target", tmp_path / "target.####.exr",
                         "--frames", "1001-1003", "--steps", 48, "--json")
    assert code == 0, err
    result = json.loads(out)
    assert result["status"] == "converged" and [f["frame"] for f in result["frames"]] == list(TD_FRAMES)
    assert shot.read_text() == TD_FITTED
    for frame in TD_FRAMES:
        _within_truth(read_scene(shot, time=frame), read_scene(shot, layers=[tmp_path / "truth.usda"], time=frame), spot)
    fitted = read_scene(shot)
    assert fitted.time == 1001
    _shows_the_fit(capsys, shot, fitted, spot, tmp_path, tmp_path / "target.1001.exr")


def test_a_pipeline_shot_takes_its_own_fit_in_a_batch(tmp_path, capsys):
    """Issue 21's acceptance, in a 2-shot batch (`usdfog batch`, its own process, real Dask workers
    on 127.0.0.1, a shot each) of the same shot, each fitted into itself: each root layer byte for byte as it was
    but for one sublayer entry, each within 0.1% of the truth, and `inspect` and `render` without
    --time showing the fitted values."""
    import subprocess
    import sys

    from test_fit import RAYS_TRUTH

    template = tmp_path / "template"
    template.mkdir()
    _td_shot(template, capsys, RAYS_TRUTH)
    entries = []
    for k in range(2):
        shutil.copytree(template, tmp_path / f"shot{k}")
        entries.append({"stage": f"shot{k}/shot.usda", "into": f"shot{k}/shot.usda", "steps": 48})
    shutil.rmtree(template)           # nothing of a shot may read the template's files
    manifest = tmp_path / "shots.jsonl"
    manifest.write_text("".join(json.dumps(e) + "\n" for e in entries))
    batch = subprocess.run([sys.executable, "-m", "usdfog", "batch", str(manifest), "--workers", "2", "--results",
                            str(tmp_path / "results.jsonl"), "--json"], capture_output=True, text=True, timeout=600)
    assert batch.returncode == 0, batch.stderr
    assert all(line.startswith("usdfog: ") for line in batch.stderr.splitlines()), batch.stderr   # no Dask lines
    lines = [json.loads(line) for line in batch.stdout.splitlines()]
    assert sorted(r["line"] for r in lines[:2]) == [1, 2]
    assert lines[2]["summary"]["done"] == 2, lines[2]
    for result in lines[:2]:
        folder = tmp_path / f"shot{result['line'] - 1}"
        shot, spot = folder / "shot.usda", "/World/Lights/Spot"
        assert result["status"] == "converged" and result["overridden"] == [], result
        assert shot.read_text() == TD_FITTED
        fitted = read_scene(shot)
        _within_truth(fitted, read_scene(shot, layers=[folder / "truth.usda"]), spot)
        _shows_the_fit(capsys, shot, fitted, spot, folder, folder / "target.exr")
