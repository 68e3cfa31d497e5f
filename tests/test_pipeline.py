"""pipeline.batch: many shots in worker processes, one result line each, failures reported."""

import json

from fitting import setup
from test_fit import LAMPS_TRUTH, _lamp_patterns

from pipeline import batch


def test_batch_fits_every_shot_and_reports_the_bad_one(tmp_path, capsys):
    shots = []
    for name in ("a", "b"):
        folder = tmp_path / name
        folder.mkdir()
        stage = setup(folder, "street_lamps", LAMPS_TRUTH, capsys)
        _lamp_patterns(capsys, stage)
        shots.append({"stage": str(stage), "steps": 32, "max_evals": 300})
    shots.append({"stage": str(tmp_path / "missing.usda")})
    manifest = tmp_path / "shots.jsonl"
    manifest.write_text("".join(json.dumps(s) + "\n" for s in shots))
    out = tmp_path / "results.jsonl"
    assert batch.main([str(manifest), "--jobs", "2", "--out", str(out)]) == 1
    results = [json.loads(line) for line in out.read_text().splitlines()]
    assert [r["stage"] for r in results] == [s["stage"] for s in shots]
    for r, s in zip(results[:2], shots):
        assert r["output"].endswith("street_lamps.fogfit.usda") and r["evaluations"] <= 300 + 60
        assert r["objective"]["final"] < r["objective"]["initial"]
    assert results[2]["exit_code"] == 3 and "missing.usda" in results[2]["error"]
