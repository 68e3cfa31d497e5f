"""pipeline/: the farm recipes, run here. shot.py as a per-task manager runs it (a process per shot,
the exit code the shot's), and farm.py's commands as pipeline/README.md prints them (tests/test_batch.py
starts its cluster with them)."""

import json
import pathlib
import subprocess
import sys

from fitting import REPO, setup
from test_fit import LAMPS_TRUTH, _lamp_patterns

from pipeline import farm


def _shot(*args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "pipeline.shot", *map(str, args)], cwd=REPO,
                          capture_output=True, text=True, timeout=300)


def test_a_task_per_shot_fits_its_shot_and_exits_with_its_code(tmp_path, capsys):
    stage = setup(tmp_path, "street_lamps", LAMPS_TRUTH, capsys)
    _lamp_patterns(capsys, stage)
    manifest = tmp_path / "shots.jsonl"
    manifest.write_text(json.dumps({"stage": stage.name, "steps": 32, "max_evals": 300}) + "\n"
                        + json.dumps({"stage": "missing.usda"}) + "\n")
    results = tmp_path / "results.jsonl"

    done = _shot(manifest, 1, "--results", results)
    assert done.returncode == 0 and done.stderr == "", done.stderr
    line = json.loads(done.stdout)
    assert line["line"] == 1 and line["stage"] == str(stage) and line["status"] == "converged"
    assert pathlib.Path(line["output"]).is_file() and "worker" not in line

    again = _shot(manifest, 1, "--results", results, "--resume")      # a retry of a finished task
    assert again.returncode == 0 and json.loads(again.stdout)["skipped"] == "resume"

    failed = _shot(manifest, 2, "--results", results)
    assert failed.returncode == 3
    assert json.loads(failed.stdout) == {"line": 2, "stage": str(tmp_path / "missing.usda"),
                                         "error": f"{tmp_path / 'missing.usda'}: no such stage file", "exit_code": 3}
    assert [json.loads(l)["line"] for l in results.read_text().splitlines()] == [1, 1, 2]

    beyond = _shot(manifest, 3)
    assert beyond.returncode == 2 and beyond.stderr == f"pipeline.shot: error: {manifest}: no shot 3 (it has 2)\n"
    manifest.write_text('{"stage": "a.usda", "steps": 0}\n')
    bad = _shot(manifest, 1)
    assert bad.returncode == 2
    assert bad.stderr == f'pipeline.shot: error: {manifest}:1: field "steps": expected an integer of at least 1, got 0\n'
    # The checks across shots hold for a task too: shot 1's layer would replace shot 2's input.
    manifest.write_text('{"stage": "a.usda", "out": "b.usda"}\n{"stage": "c.usda", "layers": ["b.usda"]}\n')
    crossed = _shot(manifest, 1)
    assert (crossed.returncode, crossed.stdout) == (2, "")
    assert crossed.stderr == (f"pipeline.shot: error: {manifest}:2: reads {tmp_path / 'b.usda'} (a layer it names), "
                              "which line 1 writes (its \"out\"); usdfog never overwrites an input\n")


def test_the_readme_shows_farm_py_commands():
    printed = subprocess.run([sys.executable, "-m", "pipeline.farm", "farm01"], cwd=REPO, capture_output=True,
                             text=True, timeout=60, check=True).stdout.splitlines()
    readme = (REPO / "pipeline" / "README.md").read_text().splitlines()
    assert len(printed) == 2 and all(line in readme for line in printed), printed
    assert farm.scheduler_env() == {"DASK_DISTRIBUTED__SCHEDULER__ALLOWED_FAILURES": "2",
                                    "DASK_DISTRIBUTED__SCHEDULER__WORKER_SATURATION": "1.0"}
