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
