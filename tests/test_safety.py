"""Two users at once and killed jobs, for real: `usdfog fit` processes started side by side on one shot,
and fits interrupted by SIGTERM, SIGINT and SIGKILL at seeded random moments, the write included.
What must hold: every layer listed once in a valid shot, no partial or temporary file (after SIGKILL,
at worst a temporary file that the next run removes), inputs byte-identical, and a re-run writing
the same layer but for its timing."""

import hashlib
import pathlib
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from pxr import Sdf

from children import kill_mid_write
from fitting import setup
from test_fit import LAMPS_TRUTH, _lamp_patterns

FIT = ["--steps", "48", "--max-evals", "300"]
SHOT = """#usda 1.0
(
    subLayers = [@./street_lamps.usda@]
)
"""


def _usdfog(*args, cwd=None) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "usdfog", *map(str, args)], cwd=cwd,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _hashes(paths) -> dict:
    return {p: hashlib.sha256(p.read_bytes()).hexdigest() for p in paths}


def _sublayers(shot: pathlib.Path) -> list[str]:
    layer = Sdf.Layer.OpenAsAnonymous(str(shot))   # kept alive while its list is read
    return list(layer.subLayerPaths)


def _temporaries(folder: pathlib.Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if ".usdfog-" in p.name and not p.name.endswith("-lock"))


@pytest.fixture
def case(tmp_path, capsys):
    stage = setup(tmp_path, "street_lamps", LAMPS_TRUTH, capsys)
    _lamp_patterns(capsys, stage)
    (tmp_path / "shot.usda").write_text(SHOT)
    inputs = [stage, tmp_path / "target.exr", tmp_path / "truth.usda"]
    return stage, inputs


def test_eight_fits_into_one_shot_at_once_all_land_one_after_the_other(case, tmp_path):
    """Each edit of the shot is made under its lock on the shot as it is then: each re-fit of the
    stage replaces the earlier one's entry (issue 21: never stacked), so the shot ends whole, byte
    for byte as it was but for one fit's entry, and every fit's layer is whole."""
    stage, inputs = case
    shot = tmp_path / "shot.usda"
    before = _hashes(inputs)
    jobs = [_usdfog("fit", stage, *FIT, "--out", tmp_path / f"fit{k}.usda", "--into", shot) for k in range(8)]
    for job in jobs:
        _, err = job.communicate(timeout=300)
        assert job.returncode == 0, err
    listed = _sublayers(shot)
    assert len(listed) == 2 and listed[0] in {f"./fit{k}.usda" for k in range(8)} and listed[1] == "./street_lamps.usda"
    assert shot.read_text() == SHOT.replace("[@./street_lamps.usda@]", f"[@{listed[0]}@, @./street_lamps.usda@]")
    assert all(_layer_is_whole(tmp_path / f"fit{k}.usda") for k in range(8))
    assert _hashes(inputs) == before and _temporaries(tmp_path) == []


def _layer_is_whole(path: pathlib.Path) -> bool:
    layer = Sdf.Layer.OpenAsAnonymous(str(path))
    return layer is not None and "usdfog" in layer.customLayerData


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT, signal.SIGKILL], ids=["SIGTERM", "SIGINT", "SIGKILL"])
def test_a_killed_fit_leaves_no_partial_output(case, tmp_path, signum):
    stage, inputs = case
    shot, out = tmp_path / "shot.usda", tmp_path / "fit.usda"
    before = _hashes([*inputs, shot])
    # SIGINT ends a fit as SIGTERM does (cli.Terminated is a KeyboardInterrupt, one clean-up): the
    # report's outputs are held to it under SIGTERM and SIGKILL, and SIGINT's fits go without one.
    report_option = [] if signum == signal.SIGINT else ["--report", tmp_path / "report"]
    args = ["fit", stage, *FIT, "--out", out, "--into", shot, *report_option]
    started = time.perf_counter()
    whole = _usdfog(*args)
    assert whole.wait(timeout=300) == 0
    duration = time.perf_counter() - started
    for path in (out, tmp_path / "report"):
        subprocess.run(["rm", "-rf", str(path)], check=True)
    shot.write_text(SHOT)
    # Seeded moments over the whole run: start-up, reading, the fit, and the write at its end.
    for delay in np.random.default_rng(signum).uniform(0.05, 1.05 * duration, 4):
        job = _usdfog(*args)
        time.sleep(delay)
        job.send_signal(signum)
        _, err = job.communicate(timeout=300)
        assert "Traceback" not in err, err
        if job.returncode == 0:              # the signal came after the end
            assert _layer_is_whole(out)
        else:
            assert not out.exists() or _layer_is_whole(out)
        # Before the CLI's handlers are in, the signal ends the process at once; after, it says so.
        said = {signal.SIGTERM: (143, "usdfog: terminated (SIGTERM)\n"),
                signal.SIGINT: (130, "usdfog: interrupted (SIGINT)\n")}.get(signum)
        if said and job.returncode > 0:
            assert (job.returncode, err[-len(said[1]):]) == said, err
        elif job.returncode != 0:
            assert job.returncode == -signum
        listed = _sublayers(shot)
        assert listed in (["./street_lamps.usda"], ["./fit.usda", "./street_lamps.usda"])
        assert ("./fit.usda" in listed) == out.exists()
        report = tmp_path / "report"
        if signum != signal.SIGKILL:
            assert _temporaries(tmp_path) == [] and (not report.exists() or _temporaries(report) == [])
        assert _hashes(inputs) == {k: v for k, v in before.items() if k in inputs}
        for path in (out, tmp_path / "report"):
            subprocess.run(["rm", "-rf", str(path)], check=True)
        shot.write_text(SHOT)
    if signum == signal.SIGKILL:    # the next run removes what it left (after SIGTERM and SIGINT: nothing, checked above)
        assert _usdfog(*args).wait(timeout=300) == 0
        assert _temporaries(tmp_path) == [] and _temporaries(tmp_path / "report") == []


def test_a_rerun_writes_the_same_layer_but_its_timing(case, tmp_path):
    stage, _ = case

    def layer_text():
        job = _usdfog("fit", stage, *FIT, "--out", tmp_path / "fit.usda")
        assert job.wait(timeout=300) == 0
        timing = ("double seconds = ", "string date = ")
        return [l for l in (tmp_path / "fit.usda").read_text().splitlines() if not l.strip().startswith(timing)]

    assert layer_text() == layer_text()


def test_the_next_write_removes_what_usd_left_of_a_killed_write(tmp_path):
    """SIGKILL while USD writes a layer to usdfog's temporary sibling leaves USD's own temporary file
    beside it (TfSafeOutputFile: `.<stem>.usdfog-<pid>-<random>.<6 random>`, renamed over the sibling
    when whole); the next write of that layer removes it with ours. A live process's are kept."""
    out = tmp_path / "shot.fogfit.usda"
    ours, seen = kill_mid_write(out)
    assert seen, "USD wrote no temporary file of its own"
    left = _temporaries(tmp_path)
    usds = [name for name in left if name != ours]
    assert ours in left and usds and all(n.startswith(ours.rsplit(".", 1)[0] + ".") for n in usds), left
    alive = tmp_path / f".shot.fogfit.usdfog-{1}-abcdefgh.Zq12Xy"    # init's: a live process
    alive.write_text("")
    from usdfog.outputs import atomic_path
    with atomic_path(out) as tmp:
        pathlib.Path(tmp).write_text("#usda 1.0\n")
    assert _temporaries(tmp_path) == [alive.name] and out.read_text() == "#usda 1.0\n"
