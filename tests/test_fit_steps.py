"""run_fit's steps on their own (job.py): plan_fit checks and hashes before any work, fit_frames
fits, write_layer makes the layer of the fitted overrides, insert_into_shot edits the shot."""

import contextlib
import os

import pytest
from pxr import Sdf

from usdfog.errors import OutputError
from usdfog.job import fit_frames, insert_into_shot, job_from_fields, plan_fit, write_layer
from usdfog.outputs import Outputs
from usdfog.usd import write as usd_write

from fitting import Capture, add, light_pixels, overs, setup

SHOT = overs({"LampLeft": (1,)}, sublayer="./street_lamps.usda")


@pytest.fixture(scope="module")
def example(tmp_path_factory):
    """The street at 120x80, its target the stage's own render, one glow per lamp, and a shot of it
    (one for the module: the plan writes nothing; the steps' test is the only one that edits the shot)."""
    tmp_path, capture = tmp_path_factory.mktemp("steps"), Capture()
    with contextlib.redirect_stdout(capture.out), contextlib.redirect_stderr(capture.err):
        stage = setup(tmp_path, "street_lamps", "", capture)
        for centre in light_pixels(stage).values():
            add(capture, stage, "glow", [centre, centre + (12, 0)], None, "--rings", 2, "--samples", 8)
    (tmp_path / "shot.usda").write_text(SHOT)
    return tmp_path


def test_the_plan_hashes_every_input_and_refuses_an_output_that_is_one(example):
    job = job_from_fields({"stage": example / "street_lamps.usda", "into": example / "shot.usda"})
    plan = plan_fit(job)
    # The stage's layers and the target are inputs; the shot's root layer is an output, not hashed.
    real = lambda name: os.path.realpath(example / name)
    assert set(plan.hashes) == {real("street_lamps.usda"), real("street_lamps.patterns.usda"), real("target.exr")}
    assert plan.out == example / "street_lamps.fogfit.usda" and plan.report is None
    assert [(p.frame, p.time, p.path) for p in plan.plates] == [(None, None, example / "target.exr")]
    with pytest.raises(OutputError) as refused:
        plan_fit(job_from_fields({"stage": example / "street_lamps.usda", "out": example / "street_lamps.usda"}))
    assert str(refused.value) == (f"--out {example / 'street_lamps.usda'}: is an input (a layer of the stage); "
                                  "usdfog never overwrites its inputs")


def test_the_steps_write_the_fitted_overrides_and_the_shot_s_own_opinion_wins(example):
    job = job_from_fields({"stage": example / "street_lamps.usda", "into": example / "shot.usda", "start": "stage", "max_evals": 6, "steps": 8,
                           "fog_material": False})
    plan = plan_fit(job)
    with Outputs() as outputs:
        done = fit_frames(plan, outputs)
        assert len(done) == 1
        written = done[0].result.written
        layer, warnings = write_layer(plan, done, 1.0)
        # Every override of the result and nothing else, with the table's type.
        specs = [a for p in layer.rootPrims for prim in _prims(p) for a in prim.attributes]
        assert sorted(str(a.path) for a in specs) == sorted(o.path for o in written)
        for o in written:
            spec = layer.GetAttributeAtPath(o.path)
            assert spec.typeName == Sdf.ValueTypeNames.Find(o.attribute.type)
            assert tuple(spec.default) == pytest.approx(o.value) if o.attribute.type == "color3f" \
                else spec.default == pytest.approx(o.value, rel=1e-6)
        usd_write.export(layer, outputs.stage(plan.out), plan.out)
        assert not plan.out.exists()                 # staged: written with the shot, under its lock
        shot_warnings, overridden = insert_into_shot(plan, done, outputs)
    assert plan.out.exists()
    assert list(Sdf.Layer.FindOrOpen(str(example / "shot.usda")).subLayerPaths) == \
        ["./street_lamps.fogfit.usda", "./street_lamps.usda"]
    # The shot's own intensity of LampLeft wins over the fit's: said, and returned per frame.
    assert overridden == [("/World/Lights/LampLeft.inputs:intensity",)]
    assert any("/World/Lights/LampLeft.inputs:intensity" in w for w in shot_warnings), shot_warnings


def _prims(spec):
    yield spec
    for child in spec.nameChildren:
        yield from _prims(child)
