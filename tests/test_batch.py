"""`usdfog batch` for real: the CLI in its own process on a LocalCluster, the same manifest on a
`dask scheduler` and two `dask worker`s started here on 127.0.0.1 (farm.py's commands), a worker
SIGKILLed in the middle of a shot, a batch SIGKILLed and resumed. Shots are copies of the examples
with targets rendered from known values, small enough that a fit takes about a second."""

from __future__ import annotations

import contextlib
import gc
import json
import os
import pathlib
import pty
import re
import shutil
import signal
import subprocess
import sys
import threading
import time

import psutil
import pytest
import dask
from distributed import Client, LocalCluster

from children import Answering
from fitting import REPO, add, overs, run, setup
from test_fit import LAMPS_TRUTH, PIER_TRUTH, W, _lamp_patterns

from pipeline import farm
from usdfog import job
from usdfog.batch import engine, read_manifest
from usdfog.batch.results import ResultsFile

FAST = {"steps": 32, "max_evals": 300}
# A shot of a few seconds, to be killed in the middle: every trial marched on the GL device.
SLOW = {"steps": 64, "max_evals": 120, "trials": "pixels"}


class _Captured:
    """fitting.run's capsys for module-scoped set-ups (pytest captures the output anyway)."""

    def readouterr(self):
        return "", ""


@pytest.fixture(scope="module")
def templates(tmp_path_factory) -> dict[str, pathlib.Path]:
    """One fit set-up of each kind, copied into every test's shots: street lamps (glows and fog
    lines), the foggy pier (fog lines only)."""
    out, quiet = {}, _Captured()
    folder = tmp_path_factory.mktemp("street")
    out["street"] = setup(folder, "street_lamps", LAMPS_TRUTH, quiet)
    _lamp_patterns(quiet, out["street"])
    folder = tmp_path_factory.mktemp("pier")
    out["pier"] = setup(folder, "foggy_pier", PIER_TRUTH, quiet)
    s = W / 600
    for a, b in [((150, 280), (300, 185)), ((445, 280), (300, 185)), ((300, 399), (300, 180))]:
        add(quiet, out["pier"], "fog", [(a[0] * s, a[1] * s), (b[0] * s, b[1] * s)], None, "--samples", 32)
    return out


def _copy(template: pathlib.Path, folder: pathlib.Path) -> pathlib.Path:
    folder.mkdir(parents=True)
    sidecar = template.name.rsplit(".", 1)[0] + ".patterns.usda"     # the patterns `pattern add` wrote
    for name in (template.name, sidecar, "target.exr", "truth.usda"):
        shutil.copyfile(template.parent / name, folder / name)
    return folder / template.name


def _shots(templates, folder: pathlib.Path, count: int, options: dict) -> list[dict]:
    """`count` good shots, street and pier alternating, with paths relative to `folder` (the
    manifest's folder)."""
    kinds = ("street", "pier")
    return [{"stage": str(_copy(templates[kinds[k % 2]], folder / f"shot{k}").relative_to(folder)), **options}
            for k in range(count)]


def _broken(folder: pathlib.Path) -> list[dict]:
    """Two shots broken in different ways: a stage that is not USD (exit 3; a stage that is not
    there is refused with the manifest, before any cluster), and an example stage without its
    fit.usda, so without patterns (exit 4)."""
    bare, gone = folder / "bare", folder / "gone"
    bare.mkdir()
    gone.mkdir()
    shutil.copyfile(REPO / "examples/street_lamps/street_lamps.usda", bare / "street_lamps.usda")
    (gone / "street_lamps.usda").write_bytes(b"\x00 not a stage")
    return [{"stage": "gone/street_lamps.usda"}, {"stage": "bare/street_lamps.usda", **FAST}]


def _manifest(path: pathlib.Path, entries: list[dict]) -> pathlib.Path:
    path.write_text("".join(json.dumps(e) + "\n" for e in entries))
    return path


def _usdfog(*args, **kwargs) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "usdfog", *map(str, args)], stdout=subprocess.PIPE,
                            stderr=kwargs.pop("stderr", subprocess.PIPE), text=True, **kwargs)


def _lines(path: pathlib.Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()] if path.exists() else []


def _check_results(folder: pathlib.Path, entries: list[dict], results: list[dict]):
    """The results of a batch of good shots and then _broken's two: every good shot fitted and
    written, each broken one with its message and exit code, each line naming its manifest line."""
    assert sorted(r["line"] for r in results) == list(range(1, len(entries) + 1))
    by_line = {r["line"]: r for r in results}
    for line, entry in enumerate(entries, start=1):
        result = by_line[line]
        assert result["stage"] == str(folder / entry["stage"])
        if entry["stage"].startswith("shot"):
            assert "error" not in result, result
            assert pathlib.Path(result["output"]).is_file() and result["status"] == "converged"
            assert result["objective"]["final"] < result["objective"]["initial"]
    gone, bare = by_line[len(entries) - 1], by_line[len(entries)]
    assert gone["exit_code"] == 3 and gone["error"].startswith(f"{folder / 'gone/street_lamps.usda'}: not a readable USD file")
    assert bare["exit_code"] == 4 and "no control patterns" in bare["error"]


# -- the manifest, refused before anything runs ------------------------------------------------------

@pytest.mark.parametrize("name, text, line", [
    ("shots.jsonl", '{"stage": "a.usda"}\n\n{"stage": "b.usda", "steps": "x"}\n',
     'shots.jsonl:3: field "steps": expected an integer, got "x"'),
    ("shots.jsonl", '{"stage": "a.usda", "max-evals": 5}\n',
     'shots.jsonl:1: field "max-evals": unknown (did you mean "max_evals"?)'),
    ("shots.jsonl", '{"stage": "a.usda"}\n{"target": "t.exr"}\n',
     'shots.jsonl:2: field "stage": missing (every job names its stage)'),
    ("shots.jsonl", '{"stage": "a.usda", "layers": "l.usda"}\n',
     'shots.jsonl:1: field "layers": expected a list of paths, got "l.usda"'),
    ("shots.jsonl", '{"stage": "a.usda", "method": "simplex"}\n',
     'shots.jsonl:1: field "method": expected one of "least-squares", "nelder-mead", '
     '"nelder-mead-adaptive", "nelder-mead-plain", "powell", got "simplex"'),
    ("shots.jsonl", '{"stage": "a.usda", "require_converged": "yes"}\n',
     'shots.jsonl:1: field "require_converged": expected true or false, got "yes"'),
    ("shots.jsonl", '{"stage": "a.usda",}\n', "shots.jsonl:1: not JSON (Expecting property name"),
    ("shots.jsonl", '["a.usda"]\n', "shots.jsonl:1: expected a JSON object, got list"),
    ("shots.jsonl", '{"stage": "a.usda"}\n{"stage": "./a.usda"}\n',
     "shots.jsonl:2: writes the same layer as line 1"),
    ("shots.jsonl", "\n\n", "shots.jsonl: no shots"),
    ("shots.toml", '[[shot]]\nstage = "a.usda"\n\n[[shot]]\nstage = "b.usda"\n# a comment\nsteps = true\n',
     'shots.toml:7: field "steps": expected an integer, got true'),
    ("shots.toml", '[[shot]]\nstage = "a.usda"\ntime = "1"\n', 'shots.toml:3: field "time": expected a number, got "1"'),
    ("shots.toml", '[shots]\nstage = "a.usda"\n', 'shots.toml: unknown key "shots" (a manifest holds [[shot]] tables)'),
    ("shots.toml", '[[shot]]\nstage = \n', "shots.toml: not TOML (Invalid value (at line 2, column 9))"),
    ("shots.json", "{}", "shots.json: not a manifest (.jsonl or .toml)"),
])
def test_a_bad_manifest_is_refused_whole_before_anything_runs(tmp_path, capsys, name, text, line):
    manifest = tmp_path / name
    manifest.write_text(text)
    results = tmp_path / "results.jsonl"
    code, out, err = run(capsys, "batch", manifest, "--results", results)
    assert code == 2 and out == ""
    assert err.count("\n") == 1 and err.startswith(f"usdfog: error: {tmp_path}/{line}"), err
    assert not results.exists()       # opened after the manifest is read, before the cluster starts


def _stage(path: pathlib.Path) -> pathlib.Path:
    """A stage file that is there (what the manifest's checks before the cluster need)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("#usda 1.0\n")
    return path


def test_other_refusals(tmp_path, capsys):
    code, _, err = run(capsys, "batch", tmp_path / "none.jsonl")
    assert code == 3 and err == f"usdfog: error: {tmp_path}/none.jsonl: no such manifest file\n"
    _stage(tmp_path / "a.usda")
    manifest = _manifest(tmp_path / "shots.jsonl", [{"stage": "a.usda"}])
    code, _, err = run(capsys, "batch", manifest, "--workers", 2, "--scheduler", "tcp://127.0.0.1:1")
    assert code == 2 and "--workers: a cluster at --scheduler has the workers it has" in err
    code, _, err = run(capsys, "batch", manifest, "--scheduler", "farm01")
    assert code == 2 and err == ("usdfog: error: --scheduler farm01: not a scheduler address (missing port number "
                                 "in address 'farm01')\n")
    code, _, err = run(capsys, "batch", manifest, "--worker-timeout", 1)
    assert code == 2 and err == ("usdfog: error: --worker-timeout: only with --scheduler (a LocalCluster starts its "
                                 "own workers)\n")
    for seconds in ("0", "-1", "inf", "nan"):
        code, _, err = run(capsys, "batch", manifest, "--scheduler", "tcp://127.0.0.1:1", "--worker-timeout", seconds)
        assert code == 2 and err == (f"usdfog: error: --worker-timeout {float(seconds):g}: a number of seconds "
                                     "above 0\n"), seconds
    code, _, err = run(capsys, "batch", manifest, "--results", manifest)
    assert code == 5 and err == f"usdfog: error: --results {manifest}: is the manifest\n"
    results = tmp_path / "results.jsonl"
    with ResultsFile(results):            # what a batch holds while it writes there
        code, _, err = run(capsys, "batch", manifest, "--results", results)
    assert code == 5 and err == f"usdfog: error: --results {results}: another usdfog batch is writing it\n"


# -- across the manifest's shots: nothing one shot writes is another's, checked before any cluster ----

def _show(folder: pathlib.Path) -> dict[str, pathlib.Path]:
    """Two shots' files as a show has them: s1 with its stage and the layer its fit writes, s2 with
    its stage (which sublayers s2/base.usda), a hand-made patterns layer and a shot it fits into."""
    files = {"s1": _stage(folder / "s1/street_lamps.usda"), "s1 fit": folder / "s1/fit.usda",
             "s2 base": _stage(folder / "s2/base.usda"), "s2 patterns": folder / "s2/fit.usda",
             "s2 shot": folder / "s2/shot.usda"}
    files["s2"] = folder / "s2/foggy_pier.usda"
    files["s2"].write_text('#usda 1.0\n(\n    subLayers = [@./base.usda@]\n)\n')
    files["s2 patterns"].write_text("#usda 1.0\n# the patterns, drawn by hand\n")
    files["s2 shot"].write_text('#usda 1.0\n(\n    subLayers = [@./foggy_pier.usda@]\n)\n')
    return files


def _snapshot(folder: pathlib.Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.mark.parametrize("entries, results, code, line", [
    # an output that is another shot's input: the shot 2 lost its hand-made patterns layer
    ([{"stage": "s1/street_lamps.usda", "out": "s2/fit.usda"}, {"stage": "s2/foggy_pier.usda", "layers": ["s2/fit.usda"]}],
     None, 2, 'shots.jsonl:2: reads {d}/s2/fit.usda (a layer it names), which line 1 writes (its "out"); usdfog '
              'never overwrites an input'),
    ([{"stage": "s2/foggy_pier.usda", "layers": ["s2/fit.usda"]}, {"stage": "s1/street_lamps.usda", "out": "s2/fit.usda"}],
     None, 2, 'shots.jsonl:2: writes {d}/s2/fit.usda (its "out"), which line 1 reads (a layer it names); usdfog '
              'never overwrites an input'),
    # ... one its stage composes without the manifest naming it
    ([{"stage": "s1/street_lamps.usda", "out": "s2/base.usda"}, {"stage": "s2/foggy_pier.usda"}],
     None, 2, 'shots.jsonl:2: reads {d}/s2/base.usda (a layer its stage composes), which line 1 writes (its "out")'),
    # ... the stage of another, edited as an --into shot
    ([{"stage": "s1/street_lamps.usda", "into": "s2/foggy_pier.usda"}, {"stage": "s2/foggy_pier.usda"}],
     None, 2, 'shots.jsonl:2: reads {d}/s2/foggy_pier.usda (its stage), which line 1 writes (its "into" shot)'),
    # two shots writing one file: the layer (as before), a report, an out that is another's --into shot
    ([{"stage": "s1/street_lamps.usda", "report": "r"}, {"stage": "s2/foggy_pier.usda", "report": "r"}],
     None, 2, "shots.jsonl:2: writes {d}/r/contact_sheet.png (its report's contact_sheet.png), which line 1 writes too"),
    ([{"stage": "s1/street_lamps.usda", "into": "s2/shot.usda"}, {"stage": "s2/foggy_pier.usda", "out": "s2/shot.usda"}],
     None, 2, 'shots.jsonl:2: writes {d}/s2/shot.usda (its "out"), which line 1 writes too (its "into" shot)'),
    # a stage that is not there: refused with the manifest (README), not after a cluster started
    ([{"stage": "s1/street_lamps.usda"}, {"stage": "s3/gone.usda"}],
     None, 2, 'shots.jsonl:2: field "stage": {d}/s3/gone.usda: no such stage file'),
    # the results file: an input appended to, an --into shot or a shot's layer (which the layer's rename
    # would have replaced, its lines going to an unlinked file)
    ([{"stage": "s2/foggy_pier.usda", "layers": ["s2/fit.usda"]}], "s2/fit.usda", 5,
     "--results {d}/s2/fit.usda: line 1 of the manifest reads it (a layer it names); the results file must be a "
     "file of its own"),
    ([{"stage": "s2/foggy_pier.usda", "into": "s2/shot.usda"}], "s2/shot.usda", 5,
     '--results {d}/s2/shot.usda: line 1 of the manifest writes it (its "into" shot)'),
    ([{"stage": "s1/street_lamps.usda", "out": "s1/fit.usda"}], "s1/fit.usda", 5,
     '--results {d}/s1/fit.usda: line 1 of the manifest writes it (its "out")'),
    ([{"stage": "s1/street_lamps.usda"}], "s1/street_lamps.usda", 5,
     "--results {d}/s1/street_lamps.usda: line 1 of the manifest reads it (its stage)"),
])
def test_a_file_two_shots_share_is_refused_before_any_cluster(tmp_path, capsys, entries, results, code, line):
    """Every shot's inputs and outputs against every other's and the results file, before anything
    runs: one line naming both shots (or the results file and the shot) and the file; every file
    as it was, no results file made, no lock left."""
    _show(tmp_path)
    manifest = _manifest(tmp_path / "shots.jsonl", entries)
    before = _snapshot(tmp_path)
    extra = ["--resume", "--results", tmp_path / results] if results else []
    code_, out, err = run(capsys, "batch", manifest, *extra)
    assert (code_, out) == (code, "")
    assert err.count("\n") == 1 and err.startswith("usdfog: error: "), err
    expected = line.format(d=tmp_path)
    assert expected in err, (expected, err)
    if not expected.startswith("--results"):
        assert err.startswith(f"usdfog: error: {tmp_path}/{expected.split(':')[0]}:"), err
    assert _snapshot(tmp_path) == before
    assert sorted(p.name for p in tmp_path.rglob(".*")) == []      # no lock, no temporary file


def test_shots_may_fit_into_one_shot_and_read_one_target(tmp_path):
    """What two shots may share: the --into shot (each edit is made under its lock) and inputs."""
    _show(tmp_path)
    manifest = _manifest(tmp_path / "shots.jsonl", [
        {"stage": "s1/street_lamps.usda", "into": "s2/shot.usda", "out": "s2/one.usda", "target": "plate.exr"},
        {"stage": "s2/foggy_pier.usda", "into": "s2/shot.usda", "out": "s2/two.usda", "target": "plate.exr",
         "layers": ["s2/fit.usda"]}])
    assert [shot.line for shot in read_manifest(manifest)] == [1, 2]


def test_a_manifest_that_cannot_be_read_safely_is_refused(tmp_path, capsys):
    """A FIFO (its reader would block), a line nested deeper than the JSON limit (Python's parser
    recurses: exit 1 once), NaN (not JSON), TOML nested too deep, a results file that is a FIFO or
    a file no batch wrote."""
    os.mkfifo(tmp_path / "fifo.jsonl")
    code, out, err = run(capsys, "batch", tmp_path / "fifo.jsonl")
    assert (code, out) == (3, "") and err == (f"usdfog: error: {tmp_path}/fifo.jsonl: is not a regular file (a "
                                               "manifest file must be one)\n")
    for name, text, problem in [
        ("deep.jsonl", '{"stage": ' + "[" * 100000 + "\n", "shots.jsonl:1: nested deeper than 32 levels"),
        ("deep2.jsonl", '{"stage": "a.usda", "layers": ' + "[" * 40 + "]" * 40 + "}\n",
         "shots.jsonl:1: nested deeper than 32 levels"),
        ("nan.jsonl", '{"stage": "a.usda", "time": NaN}\n', "shots.jsonl:1: NaN is not JSON (a number must be finite)"),
        ("deep.toml", "[[shot]]\nstage = " + "[" * 100000 + "\n", "shots.toml: not TOML"),
        ("deep2.toml", '[[shot]]\nstage = "a.usda"\nlayers = ' + "[" * 40 + "]" * 40 + "\n",
         "shots.toml: nested deeper than 32 levels"),
    ]:
        manifest = tmp_path / f"shots{pathlib.Path(name).suffix}"
        manifest.write_text(text)
        code, out, err = run(capsys, "batch", manifest)
        assert (code, out) == (2, ""), (name, err)
        assert err.count("\n") == 1 and err.startswith(f"usdfog: error: {tmp_path}/{problem}"), (name, err)
    _stage(tmp_path / "a.usda")
    manifest = _manifest(tmp_path / "shots.jsonl", [{"stage": "a.usda"}])
    os.mkfifo(tmp_path / "results.jsonl")
    code, out, err = run(capsys, "batch", manifest, "--results", tmp_path / "results.jsonl")
    assert (code, out) == (5, "") and err == f"usdfog: error: --results {tmp_path}/results.jsonl: is not a regular file\n"
    # A file no batch wrote (an image beside the shots): not one byte of it changed, no cluster.
    picture = tmp_path / "plate.png"
    picture.write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(range(256)))
    before = picture.read_bytes()
    code, out, err = run(capsys, "batch", manifest, "--results", picture)
    assert (code, out) == (5, "") and err == (f"usdfog: error: --results {picture}: not a results file (it does not "
                                              "start with a JSON line); give a new file or one a batch wrote\n")
    assert picture.read_bytes() == before and not (tmp_path / ".plate.png.usdfog-lock").exists()


@pytest.mark.parametrize("name, reply, why", [
    ("an HTTP server answering 400", lambda c: (c.recv(4096), c.sendall(b"HTTP/1.1 400 Bad Request\r\n"
                                                                           b"Content-Length: 0\r\n\r\n")),
     "what answers there is not a Dask scheduler (MemoryError: "),
    ("64 bytes of 0xff", lambda c: c.sendall(b"\xff" * 64), "what answers there is not a Dask scheduler (ValueError: "),
    ("a port that accepts and never speaks", lambda c: None, "no Dask scheduler answered in 2 s"),
])
def test_a_scheduler_address_where_no_dask_answers_exits_9(tmp_path, capsys, name, reply, why):
    """Whatever answers at --scheduler, the batch ends with exit 9 within Dask's connect timeout
    (distributed.comm.timeouts.connect, here 2 s; at most usdfog.limits.CONNECT_TIMEOUT), and
    leaves no client behind (_no_client_left)."""
    _stage(tmp_path / "a.usda")
    manifest = _manifest(tmp_path / "shots.jsonl", [{"stage": "a.usda"}])
    peer = Answering(reply)
    try:
        with dask.config.set({"distributed.comm.timeouts.connect": "2s"}):
            code, out, err = run(capsys, "batch", manifest, "--scheduler", peer.address)
    finally:
        peer.close()
    assert (code, out) == (9, ""), err
    assert err.startswith(f"usdfog: error: --scheduler {peer.address}: {why}") and err.count("\n") == 1, err
    _no_client_left()


def test_a_scheduler_address_of_a_web_server_exits_9(tmp_path, capsys):
    """`python3 -m http.server` at --scheduler (it held a batch for good)."""
    _stage(tmp_path / "a.usda")
    manifest = _manifest(tmp_path / "shots.jsonl", [{"stage": "a.usda"}])
    web = subprocess.Popen([sys.executable, "-m", "http.server", "0", "--bind", "127.0.0.1"], cwd=tmp_path,
                           stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        port = re.search(r"port (\d+)", web.stdout.readline()).group(1)
        with dask.config.set({"distributed.comm.timeouts.connect": "2s"}):
            code, out, err = run(capsys, "batch", manifest, "--scheduler", f"tcp://127.0.0.1:{port}")
    finally:
        web.kill()
        web.wait()
    assert (code, out) == (9, "") and err.startswith(f"usdfog: error: --scheduler tcp://127.0.0.1:{port}: "), err
    assert err.count("\n") == 1
    _no_client_left()


def _no_client_left(timeout: float = 30.0):
    """Every Dask client this process made is closed and its IO loop thread gone, within `timeout`
    (a client left behind by a handshake that never ends goes once its peer has closed). Dask left a
    client whose handshake a peer that is not Dask broke half made, its IO loop running; the garbage
    collector closed it later from whatever thread allocated, and where that thread held
    LoopRunner's class-wide lock (a new Client starting) it waited on itself for good: the module's
    next in-process Client hung for 17 minutes (usdfog.batch.engine._Client)."""
    deadline = time.monotonic() + timeout
    while True:
        unclosed = [c.status for c in gc.get_objects() if isinstance(c, Client) and c.status != "closed"]
        loops = [t.name for t in threading.enumerate() if t.name == "IO loop"]
        if not unclosed and not loops:
            return
        assert time.monotonic() < deadline, f"left behind: clients {unclosed}, {len(loops)} IO loop threads"
        time.sleep(0.1)


def test_a_cluster_that_cannot_be_used_exits_9(tmp_path, capsys):
    _stage(tmp_path / "a.usda")
    manifest = _manifest(tmp_path / "shots.jsonl", [{"stage": "a.usda"}])
    with dask.config.set({"distributed.comm.timeouts.connect": "1s"}):   # nothing listens on port 1
        code, _, err = run(capsys, "batch", manifest, "--scheduler", "tcp://127.0.0.1:1")
    err = _without_progress(err)        # a loaded machine may take the 5 s of a progress line first
    assert code == 9 and err.startswith("usdfog: error: --scheduler tcp://127.0.0.1:1: cannot connect (")
    assert err.count("\n") == 1
    # A worker of two threads would share the process's one GL context between them: refused.
    with LocalCluster(n_workers=1, threads_per_worker=2, processes=False, protocol="tcp", host="127.0.0.1",
                      dashboard_address="127.0.0.1:0") as cluster:      # None would be Dask's :8787, every interface
        code, _, err = run(capsys, "batch", manifest, "--scheduler", cluster.scheduler_address)
    err = _without_progress(err)
    assert code == 9 and err.startswith("usdfog: error: worker tcp://127.0.0.1:") and err.count("\n") == 1
    assert "has 2 threads; usdfog's GL context is one per process and not thread-safe: start workers with " \
           "--nthreads 1" in err


def test_a_scheduler_that_no_worker_joins_exits_9_after_the_worker_timeout(tmp_path, capsys):
    """A real scheduler on 127.0.0.1 without workers: the GL plugin registers at once on no worker,
    and the batch's shots waited there for good. --worker-timeout 1: exit 9 saying what it waited
    for, nothing written, no client left."""
    _stage(tmp_path / "a.usda")
    results = tmp_path / "results.jsonl"
    manifest = _manifest(tmp_path / "shots.jsonl", [{"stage": "a.usda"}])
    with LocalCluster(n_workers=0, processes=False, protocol="tcp", host="127.0.0.1",
                      dashboard_address="127.0.0.1:0") as cluster:
        address = cluster.scheduler_address
        code, out, err = run(capsys, "batch", manifest, "--scheduler", address, "--worker-timeout", "1",
                             "--results", results)
        assert not cluster.scheduler.tasks            # no shot was submitted
    err = _without_progress(err)
    assert (code, out) == (9, "")
    assert err == f"usdfog: error: --scheduler {address}: no worker joined the cluster in 1 s (--worker-timeout)\n"
    assert not results.exists() or results.read_bytes() == b""
    _no_client_left()


def test_a_toml_manifest_names_its_shots_by_their_lines_with_paths_from_its_folder(tmp_path):
    manifest = tmp_path / "show" / "shots.toml"
    _stage(tmp_path / "show/sh010/shot.usda")
    absolute = _stage(tmp_path / "abs/sh020.usda")
    manifest.write_text('# the show\n[[shot]]\nstage = "sh010/shot.usda"\nlayers = ["sh010/fit.usda"]\n\n'
                        f'[[shot]]\nstage = "{absolute}"\nout = "../out/sh020.fogfit.usda"\nsteps = 64\n')
    first, second = read_manifest(manifest)
    assert (first.line, second.line) == (2, 6)
    assert first.job.stage == tmp_path / "show/sh010/shot.usda" and first.job.layers == (tmp_path / "show/sh010/fit.usda",)
    assert second.job.stage == absolute and second.job.out == tmp_path / "out/sh020.fogfit.usda"
    assert second.job.trials.steps == 64


def test_the_manifest_knows_every_field_of_the_job():
    """A field added to FitJob (part 2's frames) must say what it takes, or manifests refuse it. The
    colour choice is the command line's (`usdfog --display ... batch`), the same for every shot."""
    fields = {f.name for f in job.dataclasses.fields(job.FitJob)} - {"options", "trials", "polish_options", "colour"}
    assert set(job.FIELD_KINDS) == fields | set(job.OPTION_FIELDS)


_PROGRESS = re.compile(r"^usdfog: batch: [#-]+ \d+/\d+ shots, \d+ failed, [\d.]+ shots/min(, dashboard "
                       r"http://127\.0\.0\.1:\d+/status)?, \d+%, [\d.]+ s elapsed(, about \d+ s left)?\n", re.M)


def _without_progress(err: str) -> str:
    """A batch's stderr without its progress lines (a line every LOG_EVERY s in a log: how many depends
    on the machine's load)."""
    return _PROGRESS.sub("", err)


# -- on a LocalCluster ---------------------------------------------------------------------------------

def test_a_batch_on_a_local_cluster_fits_the_good_shots_and_reports_the_broken(templates, tmp_path):
    entries = _shots(templates, tmp_path, 4, FAST) + _broken(tmp_path)
    manifest = _manifest(tmp_path / "shots.jsonl", entries)
    results = tmp_path / "results.jsonl"
    started = time.perf_counter()
    batch = _usdfog("batch", manifest, "--workers", 2, "--results", results, "--json", cwd=tmp_path.parent)
    out, err = batch.communicate(timeout=300)
    seconds = time.perf_counter() - started
    assert batch.returncode == 8, err
    # Without a terminal: progress lines every few seconds (however many the machine's load makes),
    # none of Dask's log lines (its nannies' warnings failed this test under load), then the error.
    *progress, last = err.splitlines()
    assert last == f"usdfog: error: {manifest}: 2 of 6 shots failed (exit codes in their lines)", err
    assert all(_PROGRESS.fullmatch(line + "\n") for line in progress), err
    elapsed = [float(re.search(r"([\d.]+) s elapsed", line).group(1)) for line in progress]
    assert all(b - a >= 5.0 - 0.11 for a, b in zip(elapsed, elapsed[1:])), err     # LOG_EVERY apart at least
    lines = [json.loads(l) for l in out.splitlines()]
    assert lines[:6] == _lines(results)       # the file has what stdout streamed, in the same order
    _check_results(tmp_path, entries, lines[:6])
    summary = lines[6]["summary"]
    assert (summary["shots"], summary["done"], summary["failed"], summary["skipped"]) == (6, 4, 2, 0)
    assert 0 < summary["seconds"] < seconds and summary["shotsPerMinute"] > 0
    assert lines[7] == {"error": f"{manifest}: 2 of 6 shots failed (exit codes in their lines)", "exit_code": 8,
                        "subject": str(manifest)}
    workers = {r["worker"] for r in lines[:6]}
    assert len(workers) == 2 and all(w.startswith("tcp://127.0.0.1:") for w in workers)


# -- every process a batch starts ends with it, whatever ends the batch -------------------------------

class _Busy:
    """`count` busy processes (a Python loop each) loading the machine while the block runs."""

    def __init__(self, count: int):
        self.count = count

    def __enter__(self):
        self.processes = [subprocess.Popen([sys.executable, "-c", "while True: pass"], stdin=subprocess.DEVNULL,
                                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
                          for _ in range(self.count)]
        return self

    def __exit__(self, *exc):
        for process in self.processes:
            process.kill()
        for process in self.processes:
            process.wait()


def _left_to_init(process: psutil.Process) -> bool:
    """An exited process (a zombie) that init now has to reap."""
    try:
        return process.status() == psutil.STATUS_ZOMBIE and process.ppid() == 1
    except psutil.NoSuchProcess:
        return True


class _Descendants:
    """Every process descended from the batch (this process's child whose command line names
    `manifest`) while the block runs, polled every 50 ms: {pid: (its start time, its command)}."""

    def __init__(self, manifest: pathlib.Path):
        self.manifest, self.seen, self.batch = str(manifest), {}, None
        self._stop = threading.Event()

    def _poll(self):
        while not self._stop.wait(0.05):
            try:
                if self.batch is None:
                    self.batch = next((c for c in psutil.Process().children()
                                       if self.manifest in c.cmdline() and "batch" in c.cmdline()), None)
                if self.batch is not None:
                    for child in self.batch.children(recursive=True):
                        # The latest command line: a spawned process polled between its fork and its
                        # exec still shows its parent's. An exited one (a zombie) shows none: it keeps
                        # the one it ran.
                        created, command = child.create_time(), " ".join(child.cmdline()[2:4])
                        if command or self.seen.get(child.pid, (None,))[0] != created:
                            self.seen[child.pid] = (created, command)
            except psutil.Error:        # exited meanwhile: the next round sees what is left
                pass

    def __enter__(self):
        self._thread = threading.Thread(target=self._poll, daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()

    def alive(self) -> list[str]:
        """Those still there: running, or zombies of a process of ours that nobody reaped. A zombie
        whose parent is init is not ours to reap: it has exited, holds nothing, and init reaps it
        when it runs (processes.Child.end leaves a worker the kernel had not finished freeing after
        END_TIMEOUT to init; at load 22 this machine's init took over 20 s to reap one)."""
        left = []
        for pid, (created, command) in self.seen.items():
            try:
                process = psutil.Process(pid)
                if process.create_time() == created and not _left_to_init(process):
                    left.append(f"{pid} {process.status()} {command}")
            except psutil.NoSuchProcess:
                pass
        return left

    def wait_for(self, word: str, timeout: float = 180):
        """Until a descendant's command line has `word` (e.g. the LocalCluster's workers are up)."""
        deadline = time.monotonic() + timeout
        while not any(word in command for _, command in self.seen.values()):
            assert time.monotonic() < deadline, f"no process with {word!r} in {timeout} s: {self.seen}"
            time.sleep(0.05)


def test_a_batch_under_load_returns_to_a_caller_that_captures_its_output_and_leaves_no_process(templates, tmp_path):
    """A farm wrapper's subprocess.run(capture_output=True) returns once the batch exits: none of the
    processes the batch started (the LocalCluster's process, its worker, multiprocessing's resource
    tracker) is left, none held the batch's stdout or stderr, and Dask's nanny never had to kill a
    worker ("Worker process still alive after 4.0 seconds, killing"), on a machine loaded with a
    busy process per CPU. (benchmarks/batch_exit.py times it: 20 batches, 2 busy processes per CPU.)"""
    entries = _shots(templates, tmp_path, 1, FAST) + _broken(tmp_path)[:1]
    manifest = _manifest(tmp_path / "shots.jsonl", entries)
    with _Busy(len(os.sched_getaffinity(0))), _Descendants(manifest) as batch:
        done = subprocess.run([sys.executable, "-m", "usdfog", "batch", str(manifest), "--workers", "1", "--json"],
                              capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert done.returncode == 8, done.stderr
    assert _without_progress(done.stderr) == f"usdfog: error: {manifest}: 1 of 2 shots failed (exit codes in their lines)\n"
    lines = [json.loads(line) for line in done.stdout.splitlines()]
    assert sorted(r["line"] for r in lines[:2]) == [1, 2] and lines[2]["summary"]["done"] == 1
    assert any("multiprocessing.spawn" in command for _, command in batch.seen.values()), batch.seen
    assert batch.alive() == []


@pytest.mark.parametrize("signum, code, line", [(signal.SIGINT, 130, "usdfog: interrupted (SIGINT)"),
                                                (signal.SIGTERM, 143, "usdfog: terminated (SIGTERM)")])
def test_an_interrupted_batch_leaves_no_process(templates, tmp_path, signum, code, line):
    manifest = _manifest(tmp_path / "shots.jsonl", _shots(templates, tmp_path, 3, SLOW))
    with _Descendants(manifest) as batch:
        process = _usdfog("batch", manifest, "--workers", 1, cwd=tmp_path)
        try:
            batch.wait_for("multiprocessing.spawn")       # the LocalCluster's worker is up
            time.sleep(1.0)
            process.send_signal(signum)
            out, err = process.communicate(timeout=120)
        finally:
            process.kill()
            process.wait()
    assert process.returncode == code and _without_progress(err) == line + "\n", err
    assert batch.alive() == []


def test_a_batch_that_fails_after_its_cluster_started_leaves_no_process(templates, tmp_path):
    """The workers cannot make their GL context (no EGL vendor library for them to find): exit 6 once
    the cluster is up, and the cluster goes with the batch."""
    manifest = _manifest(tmp_path / "shots.jsonl", _shots(templates, tmp_path, 1, FAST))
    with _Descendants(manifest) as batch:
        done = subprocess.run([sys.executable, "-m", "usdfog", "batch", str(manifest), "--workers", "1"],
                              capture_output=True, text=True, timeout=300, cwd=tmp_path,
                              env={**os.environ, "__EGL_VENDOR_LIBRARY_DIRS": str(tmp_path / "no-egl")})
    assert done.returncode == 6, done.stderr
    assert done.stderr.splitlines()[-1].startswith("usdfog: error: cannot create a headless OpenGL 4.3 context")
    assert any("multiprocessing.spawn" in command for _, command in batch.seen.values()), batch.seen
    assert batch.alive() == []


# -- on a farm's cluster: dask scheduler and dask worker, started here ---------------------------------

def _dask(command: list[str]) -> list[str]:
    return [str(pathlib.Path(sys.executable).with_name("dask")), *command[1:]]


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    """A `dask scheduler` and two `dask worker`s on 127.0.0.1 with free ports, as pipeline/farm.py
    starts them on a farm; the scheduler's address. Torn down after, whatever happened."""
    folder = tmp_path_factory.mktemp("cluster")
    address_file = folder / "scheduler.json"
    env = {**os.environ, **farm.scheduler_env()}
    processes = []
    try:
        with open(folder / "scheduler.log", "w") as log:
            processes.append(subprocess.Popen(_dask(farm.scheduler_command(
                "127.0.0.1", port=0, dashboard_port=0, scheduler_file=str(address_file))), env=env,
                stdout=log, stderr=log, stdin=subprocess.DEVNULL))
        logs = lambda: "; ".join(f"{p.name}: {' | '.join(p.read_text().splitlines()[-5:])}"
                                 for p in sorted(folder.glob("*.log")))
        deadline = time.monotonic() + 60
        address = None
        while address is None:       # written by the scheduler once it listens (not atomically: retried)
            assert time.monotonic() < deadline, f"dask scheduler: no address in {address_file} after 60 s ({logs()})"
            with contextlib.suppress(OSError, ValueError, KeyError):
                address = json.loads(address_file.read_text())["address"]
            time.sleep(0.1)
        for k in range(2):
            with open(folder / f"worker{k}.log", "w") as log:
                processes.append(subprocess.Popen(_dask(farm.worker_command(address, "127.0.0.1")),
                                                  stdout=log, stderr=log, stdin=subprocess.DEVNULL))
        with _connected(address) as client:
            try:
                client.wait_for_workers(2, timeout=120)
            except TimeoutError as exc:
                pytest.fail(f"the dask workers at {address}: {exc} ({logs()})")
        yield address
    finally:
        for process in reversed(processes):
            process.terminate()
        for process in processes:
            try:
                process.wait(timeout=30)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()


@contextlib.contextmanager
def _connected(address: str):
    """An in-process client of the module's cluster, made as the batch makes its own
    (engine._client: within a deadline that names what it waited for, a client that failed closed
    at once) and closed in bounded time after (engine._close)."""
    client = engine._client(address, f"the module's dask scheduler {address}")
    try:
        yield client
    finally:
        engine._close(client)


def test_the_same_batch_on_a_dask_scheduler_and_two_workers(templates, tmp_path, cluster):
    entries = _shots(templates, tmp_path, 4, FAST) + _broken(tmp_path)
    manifest = _manifest(tmp_path / "shots.jsonl", entries)
    results = tmp_path / "results.jsonl"
    batch = _usdfog("batch", manifest, "--scheduler", cluster, "--results", results)
    out, err = batch.communicate(timeout=300)
    assert batch.returncode == 8, err
    _check_results(tmp_path, entries, _lines(results))
    assert out.splitlines()[-1].startswith("usdfog: batch: 6 shots: 4 done (0 not converged, 0 skipped), 0 overridden by the shot, 2 failed")
    # One GL context per worker process, made once (by the plugin) and reused by every shot there.
    ran = {}
    for r in _lines(results):
        ran[r["worker"]] = ran.get(r["worker"], 0) + ("error" not in r)
    with _connected(cluster) as client:
        made = client.run(lambda: __import__("usdfog.gl").gl.default_context.cache_info()._asdict())
    assert set(ran) <= set(made) and max(ran.values()) >= 2
    for address, shots in ran.items():
        assert made[address]["misses"] == 1 and made[address]["hits"] >= shots, (address, made, ran)


OWN_OPINION = overs({"LampLeft": (2000,)}, sublayer="./street_lamps.usda")


def test_a_shot_whose_own_opinion_overrides_the_fit_is_its_own_category_and_fails_under_strict(
        templates, tmp_path, cluster):
    """A shot fitted --into a shot file whose root layer authors the lamp's intensity itself (a
    stronger opinion than any sublayer): the layer is written, but the composed shot keeps 2000, so
    the shot is "overridden" (its line and the summary say so, naming the attribute), not done; with
    --strict it fails with exit code 5 and the batch exits 8. The plain shot beside it is done."""
    entries = _shots(templates, tmp_path, 2, FAST)
    entries = [{**entries[0], "into": "shot0/shot.usda"}, {**entries[1]}]
    (tmp_path / "shot0" / "shot.usda").write_text(OWN_OPINION)
    manifest = _manifest(tmp_path / "shots.jsonl", entries)
    batch = _usdfog("batch", manifest, "--scheduler", cluster, "--json")
    out, err = batch.communicate(timeout=300)
    assert batch.returncode == 0, err
    lines = [json.loads(l) for l in out.splitlines()]
    by_line = {r["line"]: r for r in lines[:2]}
    lamp = "/World/Lights/LampLeft.inputs:intensity"
    assert by_line[1]["overridden"] == [lamp] and "error" not in by_line[1]
    assert by_line[2]["overridden"] == [] and by_line[2]["status"] == "converged"
    summary = lines[2]["summary"]
    assert (summary["shots"], summary["done"], summary["overridden"], summary["failed"]) == (2, 1, 1, 0)
    fitted = by_line[1]["parameters"][lamp]
    assert abs(fitted - 420) < 5                                # the fit found the truth ...
    from usdfog.usd.read import read_scene
    light = next(l for l in read_scene(tmp_path / "shot0" / "shot.usda").lights if l.path == "/World/Lights/LampLeft")
    assert light.intensity == 2000                              # ... and the shot still shows its own
    # The text result line and summary, as `batch` without --json prints these results (text.shot,
    # Tally.text; the scheduler and resume tests run that path): the category, with the attribute named.
    from usdfog import text as results_text
    from usdfog.batch.results import Tally
    tally = Tally(2)
    for result in lines[:2]:
        tally.add(result)
    text = [results_text.shot(r) for r in lines[:2]] + [f"usdfog: batch: {tally.text()}"]
    assert any(l.startswith(f"overridden {tmp_path / entries[0]['stage']} (line 1): converged") and
               l.endswith(f"; the shot {tmp_path / 'shot0/shot.usda'} keeps its own opinion on {lamp} (not the "
                          "fitted value)") for l in text), text
    assert text[-1].startswith("usdfog: batch: 2 shots: 1 done (0 not converged, 0 skipped), 1 overridden by the "
                               "shot, 0 failed"), text
    # --strict: a failure of its own, exit code 5, named; the batch exits 8.
    batch = _usdfog("batch", manifest, "--scheduler", cluster, "--json", "--strict")
    out, err = batch.communicate(timeout=300)
    assert batch.returncode == 8, err
    lines = [json.loads(l) for l in out.splitlines()]
    failed = next(r for r in lines[:2] if r["line"] == 1)
    assert failed["exit_code"] == 5 and failed["error"] == (
        f"--into {tmp_path / 'shot0/shot.usda'}: its own opinion on {lamp} wins over the fitted value (--strict; "
        f"the layer {failed['output']} is written)")
    assert (lines[2]["summary"]["done"], lines[2]["summary"]["overridden"], lines[2]["summary"]["failed"]) == (1, 0, 1)
    assert _without_progress(err) == f"usdfog: error: {manifest}: 1 of 2 shots failed (exit codes in their lines)\n"


def _executing(client: Client) -> dict[str, list[str]]:
    return client.run(lambda dask_worker: [str(ts.key) for ts in dask_worker.state.executing])


def test_a_worker_killed_during_a_shot_has_the_shot_retried_and_the_batch_completes(templates, tmp_path, cluster):
    entries = _shots(templates, tmp_path, 2, SLOW)
    manifest = _manifest(tmp_path / "shots.jsonl", entries)
    results = tmp_path / "results.jsonl"
    batch = _usdfog("batch", manifest, "--scheduler", cluster, "--results", results)
    try:
        with _connected(cluster) as client:
            deadline, victim = time.monotonic() + 120, None
            while victim is None and time.monotonic() < deadline:
                for address, keys in _executing(client).items():
                    if keys and keys[0].startswith("fit-"):
                        time.sleep(0.5)                  # well inside the shot, not at its start
                        if _executing(client).get(address) == keys:
                            victim = address, keys[0]
                            break
                time.sleep(0.1)
            assert victim is not None, "no shot ran"
            address, key = victim
            os.kill(client.run(os.getpid, workers=[address])[address], signal.SIGKILL)
        out, err = batch.communicate(timeout=300)
    finally:
        batch.kill()
        batch.wait()
    assert batch.returncode == 0, err
    lines = _lines(results)
    assert sorted(r["line"] for r in lines) == [1, 2] and not any("error" in r for r in lines)
    retried = next(r for r in lines if r["line"] == int(key.split("-")[1]))
    assert retried["worker"] != address and pathlib.Path(retried["output"]).is_file()


# -- a killed batch, resumed --------------------------------------------------------------------------

def _listening(process: psutil.Process) -> list[str]:
    return [c.laddr.ip for p in [process, *process.children(recursive=True)]
            for c in p.net_connections("inet") if c.status == psutil.CONN_LISTEN]


def test_resume_after_a_killed_batch_redoes_only_the_unfinished_shots(templates, tmp_path):
    entries = _shots(templates, tmp_path, 4, FAST)
    manifest = _manifest(tmp_path / "shots.jsonl", entries)
    results = tmp_path / "results.jsonl"
    batch = _usdfog("batch", manifest, "--workers", 2, "--results", results)
    try:
        deadline = time.monotonic() + 120
        while len(_lines(results)) < 2 and time.monotonic() < deadline:
            time.sleep(0.05)
        process = psutil.Process(batch.pid)
        workers = process.children(recursive=True)
        listening = _listening(process)
        os.kill(batch.pid, signal.SIGKILL)
        batch.wait(timeout=30)
    finally:
        batch.kill()
        batch.wait()
    finished = _lines(results)
    assert 2 <= len(finished) < 4
    # Every server the batch ran (scheduler, dashboard, workers, nannies) listened on loopback only.
    assert listening and set(listening) == {"127.0.0.1"}
    # The workers went with the batch: no shot goes on fitting (and writing) behind the rerun's back.
    _, alive = psutil.wait_procs(workers, timeout=20)
    assert [p for p in alive if not _left_to_init(p)] == []      # a zombie is fitting nothing

    layers = {line for line, e in enumerate(entries, start=1) if job.default_output(tmp_path / e["stage"]).exists()}
    assert {r["line"] for r in finished} <= layers
    changed = min(layers)                         # an input edited since: that shot is redone
    stage = tmp_path / entries[changed - 1]["stage"]
    stage.write_text(stage.read_text() + "# edited\n")

    leader, follower = pty.openpty()              # a terminal for the progress bar
    screen = bytearray()
    rerun = _usdfog("batch", manifest, "--workers", 2, "--results", results, "--resume", stderr=follower,
                    env={**os.environ, "COLUMNS": "200"})
    os.close(follower)
    reader = threading.Thread(target=_drain, args=(leader, screen))
    reader.start()
    out, _ = rerun.communicate(timeout=300)
    reader.join(timeout=10)
    assert rerun.returncode == 0, screen.decode(errors="replace")
    rerun_lines = _lines(results)[len(finished):]
    assert sorted(r["line"] for r in rerun_lines) == [1, 2, 3, 4]
    skipped = {r["line"] for r in rerun_lines if r.get("skipped") == "resume"}
    assert skipped == layers - {changed}
    assert all("error" not in r and pathlib.Path(r["output"]).is_file() for r in rerun_lines)
    text = re.sub(r"\x1b\[[0-9;?]*[A-Za-z]", "", screen.decode(errors="replace"))    # without rich's colours
    assert re.search(r"usdfog: batch: #+-* \d/4 shots, 0 failed, [\d.]+ shots/min, dashboard http://127\.0\.0\.1:\d+/status", text), text
    assert re.match(rf"usdfog: batch: 4 shots: 4 done \(\d not converged, {len(skipped)} skipped\), 0 overridden by the shot, 0 failed", out.splitlines()[-1])


def _drain(fd: int, into: bytearray):
    while True:
        try:
            data = os.read(fd, 4096)
        except OSError:          # the terminal's other end closed
            break
        if not data:
            break
        into += data
    os.close(fd)


def test_the_workers_compare_colour_as_the_batch_was_told(templates, tmp_path, cluster):
    """`usdfog --display ... batch`: the workers (other processes, their own environment) fit in the
    display the submitter chose, and each result says which config, display and view it used."""
    manifest = _manifest(tmp_path / "shots.jsonl", _shots(templates, tmp_path, 1, FAST))
    batch = _usdfog("--display", "Display P3 - Display", "batch", manifest, "--scheduler", cluster, "--json")
    out, err = batch.communicate(timeout=300)
    assert batch.returncode == 0, err
    assert json.loads(out.splitlines()[0])["model"]["colour"] == {
        "config": "ocio://cg-config-latest (built-in)", "display": "Display P3 - Display", "view": "Un-tone-mapped"}


def test_a_manifest_s_every_path_field_is_relative_to_its_folder(tmp_path):
    # The field table (job.FIELD_KINDS) says which fields are paths: each is anchored, none forgotten.
    from usdfog.job import FIELD_KINDS
    folder = tmp_path / "shots"
    shutil.copytree(REPO / "examples" / "street_lamps", folder / "a")
    (folder / "a" / "shot.usda").write_text("#usda 1.0\n(\n    subLayers = [@./street_lamps.usda@]\n)\n")
    values = {"stage": "a/street_lamps.usda", "target": "a/target.jpg", "out": "a/fit.fogfit.usda",
              "into": "a/shot.usda", "report": "a/report", "layers": ["a/fit.usda"]}
    assert set(values) == {n for n, kind in FIELD_KINDS.items() if kind in ("path", "paths")}
    manifest = folder / "shots.jsonl"
    manifest.write_text(json.dumps(values) + "\n")
    (shot,) = read_manifest(manifest)
    for name, value in values.items():
        expected = tuple(folder / v for v in value) if isinstance(value, list) else folder / value
        assert getattr(shot.job, name) == expected, name
