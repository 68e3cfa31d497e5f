"""A few hundred seeded cases of the fuzzer (benchmarks/fuzz.py), held to the error contract.

Mutated stages, attribute values and types, pattern specs and option strings, run in-process on
`inspect`, `pattern add/list` and `render --resolution 8x6 --steps 2`: no exit 1, no traceback, and
every failure one `usdfog: error: ` line that leaves its directory as it was. Derandomized, so the
same cases run every time; `python benchmarks/fuzz.py --cases 10000` runs the long, random version.
"""

import importlib.util
import json
import pathlib
import sys

REPO = pathlib.Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("usdfog_fuzz", REPO / "benchmarks" / "fuzz.py")
fuzz = importlib.util.module_from_spec(_spec)
sys.modules[_spec.name] = fuzz      # its dataclasses look their module up
_spec.loader.exec_module(fuzz)

CASES = 500


def test_fuzzed_inputs_keep_the_error_contract(tmp_path):
    tally = fuzz.fuzz(CASES, derandomize=True, root=tmp_path)
    assert tally.cases == CASES
    failures = [{k: f[k] for k in ("kind", "argv", "code", "stderr", "problems")} for f in tally.failures]
    assert not failures, json.dumps(failures[:3], indent=1)
    assert set(tally.by_code) <= fuzz.DOCUMENTED, tally.summary()["by_exit_code"]
    # The cases reach past the reader: some succeed, some fail in each way the contract knows.
    assert {0, 2, 3, 4} <= set(tally.by_code), tally.summary()["by_exit_code"]


_spec = importlib.util.spec_from_file_location("usdfog_fuzz_surfaces", REPO / "benchmarks" / "fuzz_surfaces.py")
surfaces = importlib.util.module_from_spec(_spec)
sys.modules[_spec.name] = surfaces
_spec.loader.exec_module(surfaces)


def test_fuzzed_draw_requests_are_all_answered_by_the_contract(tmp_path):
    """A seeded sample of benchmarks/fuzz_surfaces.py's draw requests (`--draw 10000` runs the long
    one): every one answered with a documented status and one JSON error line, never a 500, and the
    server's stderr clean at the end."""
    tally = surfaces.fuzz_draw(200, derandomize=True, root=tmp_path)
    assert tally.failures == [], json.dumps(tally.failures[:3], indent=1, default=str)
    outcomes = set(tally.by_outcome)
    assert {"200", "201", "400", "403", "404"} <= outcomes, tally.summary()["by_outcome"]


def test_a_path_with_a_slash_too_many_is_no_route_not_a_redirect(tmp_path):
    """The long draw fuzz found DELETE /api/patterns/..%2F answered 307 (Starlette's redirect to the
    path without its slash): such a path is no route, a 404 with the one JSON error line."""
    server = surfaces.DrawServer(tmp_path)
    try:
        for method, path in (("DELETE", "/api/patterns/..%2F"), ("GET", "/api/state/"), ("PUT", "/api/patterns/a/")):
            key, status, _, problems, record = surfaces.run_draw_request(
                server, ("pattern", method, path, None, None, "token", None))
            assert status == 404 and problems == [], record
    finally:
        assert server.close() == 130          # Ctrl-C's exit code (README)


def test_fuzzed_manifests_keep_the_error_contract(tmp_path):
    """A seeded sample of the manifest fuzzer: every batch refused before any shot runs, or ended at
    the cluster (exit 9), with one line and no file of the show changed."""
    tally = surfaces.fuzz_manifests(100, derandomize=True, root=tmp_path)
    assert tally.failures == [], json.dumps(tally.failures[:3], indent=1, default=str)
    assert {"2", "9"} <= set(tally.by_outcome), tally.summary()["by_outcome"]
