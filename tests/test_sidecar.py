"""Pattern commands write a sidecar layer beside the stage, never the stage itself unless told."""

import json
import shutil

from pxr import Sdf

from fitting import REPO, H, STEPS, W, run


def _stage(tmp_path):
    stage = tmp_path / "street_lamps.usda"
    shutil.copyfile(REPO / "examples/street_lamps/street_lamps.usda", stage)
    return stage


def test_patterns_go_to_a_sidecar_that_every_command_composes(tmp_path, capsys):
    stage = _stage(tmp_path)
    written = stage.read_bytes()
    sidecar = tmp_path / "street_lamps.patterns.usda"
    target = tmp_path / "target.exr"
    assert run(capsys, "render", stage, "--layer", REPO / "examples/street_lamps/look.usda", "-o", target,
               "--resolution", f"{W}x{H}", "--steps", STEPS)[0] == 0
    for args in (["settings", stage, "--target-image", target, "--scene-resolution", f"{W}x{H}"],
                 ["add", stage, "glow", "--scene", "17,44:29,44", "--target", "17,44:29,44"],
                 ["add", stage, "fog", "--scene", "60,79:60,44", "--target", "60,79:60,44"]):
        code, out, err = run(capsys, "pattern", *args)
        assert code == 0, err
    assert stage.read_bytes() == written                     # the stage as it was written
    layer = Sdf.Layer.FindOrOpen(str(sidecar))
    assert [p.name for p in layer.GetPrimAtPath("/UsdFogFit").nameChildren] == ["glow1", "fog1"]
    code, out, _ = run(capsys, "pattern", "list", stage, "--json")
    assert [p["path"] for p in json.loads(out)["patterns"]] == ["/UsdFogFit/glow1", "/UsdFogFit/fog1"]
    code, out, err = run(capsys, "fit", stage, "--steps", STEPS, "--json")
    assert code == 0, err
    provenance = Sdf.Layer.FindOrOpen(json.loads(out)["output"]).customLayerData["usdfog"]
    assert "./street_lamps.patterns.usda" in provenance["sha256"]     # an input, hashed
    # Given again with --layer it is composed once, not refused as given twice.
    assert run(capsys, "pattern", "list", stage, "--layer", sidecar)[0] == 0
    assert stage.read_bytes() == written


def test_in_root_writes_the_stage_s_root_layer(tmp_path, capsys):
    stage = _stage(tmp_path)
    code, _, err = run(capsys, "pattern", "add", stage, "fog", "--scene", "1,1:5,5", "--target", "1,1:5,5", "--in-root")
    assert code == 0, err
    assert Sdf.Layer.FindOrOpen(str(stage)).GetPrimAtPath("/UsdFogFit/fog1")
    assert not (tmp_path / "street_lamps.patterns.usda").exists()


def test_two_pattern_commands_at_once_both_land(tmp_path):
    """Eight `pattern add` processes on one sidecar at the same time: each re-reads it under its lock,
    so every pattern is there (without the lock, the last writer's copy drops the others')."""
    import subprocess
    import sys

    stage = _stage(tmp_path)
    procs = [subprocess.Popen([sys.executable, "-m", "usdfog", "pattern", "add", str(stage), "fog", "--scene",
                               f"{k + 1},1:{k + 5},5", "--target", "1,1:5,5", "--name", f"line{k}"],
                              stderr=subprocess.PIPE, text=True) for k in range(8)]
    assert all(p.wait(timeout=120) == 0 for p in procs), [p.stderr.read() for p in procs]
    layer = Sdf.Layer.FindOrOpen(str(tmp_path / "street_lamps.patterns.usda"))
    assert sorted(p.name for p in layer.GetPrimAtPath("/UsdFogFit").nameChildren) == [f"line{k}" for k in range(8)]
