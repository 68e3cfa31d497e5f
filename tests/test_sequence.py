"""Sequences: `usdfog fit --frames` over numbered plates, into one layer of time samples."""

import json

import numpy as np
import pytest
from pxr import Sdf, Usd

from fitting import REPO, H, STEPS, W, overs, run
from test_fit import LAMPS, _lamp_patterns

from usdfog import frames
from usdfog.usd.read import read_scene

# A lamp that brightens and fog that thickens over frames 1-12 (linear between the samples).
RAMP = "#usda 1.0\n" + overs({**LAMPS, "LampLeft": ({1: 300, 12: 520}, (1.0, 0.55, 0.3))},
                               extinction={1: 0.06, 12: 0.12}, albedo=0.75, ambient=0.05)
FRAMES = range(1, 13)


def test_frame_ranges_and_numbered_names():
    assert frames.parse("1001-1004") == (1001, 1002, 1003, 1004)
    assert frames.parse("1-9x4,20") == (1, 5, 9, 20)
    assert frames.parse("3,1-3") == (3, 1, 2)
    for bad, why in (("1-x", "is not a frame"), ("5-1", "comes before"), ("1-5x0", "at least 1")):
        with pytest.raises(ValueError, match=why):
            frames.parse(bad)
    assert frames.path_for("plate.####.exr", 7) == "plate.0007.exr"
    assert frames.path_for("plate.%04d.exr", 1001) == "plate.1001.exr"
    assert frames.path_for("p.%d.#.exr", 12) == "p.12.12.exr"
    assert frames.numbered("plate.##.exr") and not frames.numbered("plate.exr")


def _plates(capsys, folder, stage, truth, frames):
    """The ramp layer as `truth`, its plates rendered with `usdfog render --time F`, and the patterns."""
    truth.write_text(RAMP)
    for f in frames:
        code, _, err = run(capsys, "render", stage, "--layer", truth, "-o", folder / f"plate.{f:04d}.exr",
                           "--resolution", f"{W}x{H}", "--steps", STEPS, "--time", f)
        assert code == 0, err
    code, _, err = run(capsys, "pattern", "settings", stage, "--scene-resolution", f"{W}x{H}")
    assert code == 0, err
    _lamp_patterns(capsys, stage)


@pytest.fixture
def ramp(tmp_path, capsys):
    """The street example with a ramp layer and its 12 plates, rendered with `usdfog render --time F`."""
    stage = tmp_path / "street_lamps.usda"
    stage.write_text((REPO / "examples/street_lamps/street_lamps.usda").read_text())
    truth = tmp_path / "ramp.usda"
    _plates(capsys, tmp_path, stage, truth, FRAMES)
    return stage, truth


def test_a_ramp_is_fitted_frame_by_frame_into_one_layer_of_time_samples(tmp_path, capsys, ramp):
    stage, truth = ramp
    shot = tmp_path / "shot.usda"
    shot.write_text("#usda 1.0\n(\n    subLayers = [@./street_lamps.usda@]\n)\n")
    code, out, err = run(capsys, "fit", stage, "--target", tmp_path / "plate.####.exr", "--frames", "1-12",
                         "--steps", STEPS, "--into", shot, "--json")
    assert code == 0, err
    result = json.loads(out)
    assert result["status"] == "converged" and [f["frame"] for f in result["frames"]] == list(FRAMES)
    layer_path = tmp_path / "street_lamps.fogfit.usda"
    assert result["output"] == str(layer_path)
    # Every frame within 2% of the truth at its time, read back through the layer and through the shot.
    composed = Usd.Stage.Open(str(shot))
    for f in FRAMES:
        want = read_scene(stage, layers=[truth], time=f)
        got = read_scene(stage, layers=[layer_path], time=f)
        for a, b in zip(got.lights, want.lights):
            assert np.allclose(a.emission, b.emission, rtol=0.02), (f, a.path, a.emission, b.emission)
        for name in ("extinction", "albedo", "ambient"):
            assert getattr(got.medium, name) == pytest.approx(getattr(want.medium, name), rel=0.02), (f, name)
        ext = composed.GetAttributeAtPath("/World/Fog.usdfog:extinction").Get(f)
        assert ext == pytest.approx(want.medium.extinction, rel=0.02)
    # One sample per frame (the ramp is read at each frame), and the first frame's as the default
    # (what a reader at the Default time sees).
    spec = Sdf.Layer.FindOrOpen(str(layer_path)).GetAttributeAtPath("/World/Fog.usdfog:extinction")
    assert sorted(spec.GetInfo("timeSamples")) == [float(f) for f in FRAMES]
    assert spec.default == spec.layer.QueryTimeSample(spec.path, 1.0)
    # The frames after the first start from their neighbour (no scan) on the first frame's decomposition.
    models = [f["model"] for f in result["frames"]]
    assert not models[0]["reused"] and all(m["reused"] for m in models[1:])
    assert models[0]["starts"] > 0 and all(m["starts"] == 0 for m in models[1:])
    provenance = Sdf.Layer.FindOrOpen(str(layer_path)).customLayerData["usdfog"]
    assert provenance["frameRange"] == "1-12 (12 frames)" and provenance["status"] == "converged"


@pytest.fixture
def numbered(tmp_path, capsys):
    """The street example set up as `ramp` is, with 12 numbered plates that are one render copied:
    what the option checks look at is the names and the files, not the frames' pixels."""
    stage = tmp_path / "street_lamps.usda"
    stage.write_text((REPO / "examples/street_lamps/street_lamps.usda").read_text())
    first = tmp_path / "plate.0001.exr"
    code, _, err = run(capsys, "render", stage, "-o", first, "--resolution", f"{W}x{H}", "--steps", STEPS)
    assert code == 0, err
    for f in FRAMES[1:]:
        (tmp_path / f"plate.{f:04d}.exr").write_bytes(first.read_bytes())
    code, _, err = run(capsys, "pattern", "settings", stage, "--scene-resolution", f"{W}x{H}")
    assert code == 0, err
    _lamp_patterns(capsys, stage)
    return stage


def test_sequence_options_are_checked_before_any_work(tmp_path, capsys, numbered):
    stage = numbered
    cases = [
        (["--frames", "1-x"], 2, "--frames: '1-x' is not a frame, FIRST-LAST or FIRST-LASTxSTEP"),
        (["--frames", "1-3", "--time", "2"], 2, "--time: a sequence's frames give its times (leave time out with frames)"),
        (["--smooth", "1"], 2, "--smooth: smooths a sequence; give frames"),
        (["--frames", "1-3", "--target", tmp_path / "plate.0001.exr"], 3,
         f"--target {tmp_path / 'plate.0001.exr'}: --frames needs a numbered sequence (plate.####.exr or plate.%04d.exr)"),
        (["--frames", "1-13", "--target", tmp_path / "plate.####.exr"], 3,
         f"target image {tmp_path / 'plate.0013.exr'}: no such file"),
    ]
    for extra, code_want, message in cases:
        code, out, err = run(capsys, "fit", stage, *extra)
        assert (code, err.strip()) == (code_want, f"usdfog: error: {message}"), extra
    assert not (tmp_path / "street_lamps.fogfit.usda").exists()


def test_without_a_time_every_command_shows_a_sequence_fit(tmp_path, capsys):
    """Issue 21, point 1: after `fit --frames`, `inspect` and `render` without --time showed the
    stage's old look (the layer held time samples only, and a Default-time read took the weaker
    layer's default). One time rule now: the stage's startTimeCode where it authors a time range,
    else Default; and the sequence's layer authors the first frame's values as defaults."""
    from usdfog.images import read_exr

    stage = tmp_path / "street_lamps.usda"
    stage.write_text((REPO / "examples/street_lamps/street_lamps.usda").read_text())
    truth = tmp_path / "ramp.usda"
    _plates(capsys, tmp_path, stage, truth, (1, 2, 3))
    code, out, err = run(capsys, "fit", stage, "--target", tmp_path / "plate.####.exr", "--frames", "1-3",
                         "--steps", STEPS, "--json")
    assert code == 0, err
    layer = tmp_path / "street_lamps.fogfit.usda"
    fit_layer = Sdf.Layer.FindOrOpen(str(layer))
    spec = fit_layer.GetAttributeAtPath("/World/Fog.usdfog:extinction")
    samples = {t: fit_layer.QueryTimeSample(spec.path, t) for t in fit_layer.ListTimeSamplesForPath(spec.path)}
    assert sorted(samples) == [1.0, 2.0, 3.0] and spec.default == samples[1.0]    # the first frame's
    fitted_3 = samples[3.0]
    assert fitted_3 == pytest.approx(read_scene(stage, layers=[truth], time=3).medium.extinction, rel=0.02)

    # The stage authors no time range: Default, where the layer's default (frame 1's fit, the
    # truth's 0.06) wins over the stage's own 0.15.
    code, out, err = run(capsys, "inspect", stage, "--layer", layer, "--json")
    assert code == 0, err
    shown = json.loads(out)
    assert shown["time"] is None and shown["medium"]["extinction"] == pytest.approx(samples[1.0], rel=1e-6)
    assert samples[1.0] == pytest.approx(0.06, rel=0.02)

    # A shot that authors its frame range (3-3 here): every command reads at its start, frame 3.
    shot = tmp_path / "shot.usda"
    shot.write_text("#usda 1.0\n(\n    startTimeCode = 3\n    endTimeCode = 3\n"
                    "    subLayers = [@./street_lamps.fogfit.usda@, @./street_lamps.usda@]\n)\n")
    code, out, err = run(capsys, "inspect", shot)
    assert code == 0, err
    assert " at time 3," in out.splitlines()[0], out
    code, out, err = run(capsys, "inspect", shot, "--json")
    assert json.loads(out)["time"] == 3 and json.loads(out)["medium"]["extinction"] == pytest.approx(fitted_3, rel=1e-6)
    images = {}
    for name, extra in (("plain", []), ("at3", ["--time", 3]), ("at1", ["--time", 1])):
        code, _, err = run(capsys, "render", shot, "-o", tmp_path / f"{name}.exr", "--resolution", f"{W}x{H}",
                           "--steps", STEPS, *extra)
        assert code == 0, err
        images[name] = read_exr(tmp_path / f"{name}.exr")
    assert np.array_equal(images["plain"], images["at3"]) and not np.allclose(images["plain"], images["at1"])
    # Each command's --help states the rule, from one place (frames.TIME_RULE).
    for command in (["render"], ["inspect"], ["fit"], ["export"], ["blender"], ["pattern", "add"],
                    ["pattern", "list"], ["draw"]):
        code, out, _ = run(capsys, *command, "--help")
        words = " ".join(out.replace("│", " ").split())       # rich's boxes and line breaks
        assert code == 0 and "startTimeCode where it authors a time range" in words, command
