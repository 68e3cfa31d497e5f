"""Property-based fuzzing of the draw server's API and of batch manifests (issue 20), with hypothesis.

    python benchmarks/fuzz_surfaces.py [--draw N] [--manifests N] [--seed S] [--results DIR]

- `draw`: one `usdfog draw --no-browser` (a subprocess, on 127.0.0.1, a copy of the street-lamps
  example with a 120x80 scene image) and N requests generated against it: JSON bodies of every
  shape (the fields each endpoint takes, with values of every type: huge and non-integer numbers,
  nested lists, names with newlines, unknown fields), raw bodies (bytes that are not JSON or not
  UTF-8, NaN, nesting 10 to 100,000 deep, bodies up to 2 MiB), every route and method, Save and
  fits now and then, with and without the token, with another site's Origin. Each answer is held
  to the contract: a documented status (never 500), a JSON error of one line `usdfog: error: ...`,
  answered within MAX_SECONDS; at the end the server still answers, and its stderr holds its
  start-up line and, after Ctrl-C, its line saying so (no traceback, nothing else).
- `manifest`: N manifests (`.jsonl` or `.toml`) of shots whose fields take values of every type
  and whose paths are drawn from a small show of files (stages, layers, a target, a FIFO, a
  directory, names that are missing), so that shots share and collide; each run through `usdfog
  batch MANIFEST [--results FILE] --scheduler tcp://127.0.0.1:1` in-process (Dask's connect
  timeout 0.2 s: a manifest that passes every check ends at the cluster, exit 9). Each run: a
  documented exit code (2, 3, 5 or 9; never 1), one stderr line `usdfog: error: ...`, no traceback,
  nothing on stdout, within MAX_SECONDS, and no file of the show changed (the results file may be
  made, empty, and the folders it is in: it is locked before the cluster is reached).

It prints the counts by status and exit code, the slowest request or run, and writes
`<results>/draw_summary.json`, `manifest_summary.json` and the failures (`*_failures.jsonl`).
tests/test_fuzz.py runs a seeded sample of both.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import dataclasses
import http.client
import importlib.util
import json
import os
import pathlib
import queue
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
import urllib.parse

from hypothesis import strategies as st

HERE = pathlib.Path(__file__).resolve().parent
REPO = HERE.parent
MAX_SECONDS = 5.0
DRAW_STATUSES = {200, 201, 202, 400, 403, 404, 405, 409, 413}
BATCH_CODES = {2, 3, 5, 9}

_spec = importlib.util.spec_from_file_location("usdfog_fuzz_base", HERE / "fuzz.py")
base = importlib.util.module_from_spec(_spec)
sys.modules[_spec.name] = base
_spec.loader.exec_module(base)


@dataclasses.dataclass
class Tally:
    """What the runs did: counts by outcome, the slowest, and every violation with its input."""

    cases: int = 0
    by_outcome: collections.Counter = dataclasses.field(default_factory=collections.Counter)
    by_route: collections.Counter = dataclasses.field(default_factory=collections.Counter)
    failures: list = dataclasses.field(default_factory=list)
    slowest: tuple = (0.0, None)
    seconds: float = 0.0

    def add(self, key: str, outcome, seconds: float, problems: list[str], record: dict):
        self.cases += 1
        self.by_outcome[str(outcome)] += 1
        self.by_route[f"{key} -> {outcome}"] += 1
        if seconds > self.slowest[0]:
            self.slowest = (seconds, key)
        if problems:
            self.failures.append({**record, "outcome": outcome, "seconds": round(seconds, 3), "problems": problems})

    def summary(self) -> dict:
        return {"cases": self.cases, "seconds": round(self.seconds, 1), "by_outcome": dict(sorted(self.by_outcome.items())),
                "slowest": {"seconds": round(self.slowest[0], 3), "what": self.slowest[1]},
                "by_route": dict(sorted(self.by_route.items())), "failures": len(self.failures),
                "failure_kinds": dict(collections.Counter(p.split(":")[0] for f in self.failures
                                                          for p in f["problems"]))}


# -- values of every type --------------------------------------------------------------------------

NUMBERS = st.one_of(
    st.integers(-3, 40), st.sampled_from([0, 1, 63, 64, 65, 1023, 1024, 1025, 4096, 4097, 3000000, 100000000,
                                          2 ** 31, 3000000000, 2 ** 63, -(2 ** 63), 10 ** 30]),
    st.floats(allow_nan=False, allow_infinity=False), st.sampled_from([1e308, -1e308, 0.5, 1.5, 4.0, -0.0]))
SCALARS = st.one_of(st.none(), st.booleans(), NUMBERS, st.text(max_size=12))
JSON_VALUES = st.recursive(SCALARS, lambda inner: st.one_of(st.lists(inner, max_size=3),
                                                            st.dictionaries(st.text(max_size=6), inner, max_size=3)),
                           max_leaves=8)
COORD = st.one_of(st.floats(-20, 140), st.floats(-20, 620), st.integers(0, 600))
POINT = st.one_of(st.tuples(COORD, COORD).map(list), JSON_VALUES)
NAMES = st.one_of(st.sampled_from(["fog1", "fog2", "glow1", "ray1", "road", "a_b", "ok\n", "9lives", "a/b", "",
                                   "x" * 300, "é", "fog1 "]),
                  st.from_regex(r"[A-Za-z_][A-Za-z0-9_]{0,8}", fullmatch=True), JSON_VALUES)
LIGHTS = ("/World/Lights/Lamp1", "/World/Lights/Lamp2", "/World/Lights/Lamp3", "/World/Lights/Moon")


@st.composite
def plausible_pattern(draw):
    """A pattern the page would send: two distinct points on each image, counts in range."""
    kind = draw(st.sampled_from(["glow", "fog", "fog", "ray"]))
    scene = [[draw(st.integers(0, 120)), draw(st.integers(0, 80))] for _ in range(1 if kind == "ray" else 2)]
    target = [[draw(st.integers(0, 600)), draw(st.integers(0, 400))] for _ in range(2)]
    if kind != "ray":
        scene[1][0] = (scene[0][0] + 1 + scene[1][0]) % 121
    target[1][0] = (target[0][0] + 1 + target[1][0]) % 601
    body = {"kind": kind, "scene": scene, "target": target, "samples": draw(st.integers(1, 64))}
    if kind == "ray":
        body["light"] = draw(st.sampled_from(LIGHTS))
    if kind == "glow":
        body["rings"] = draw(st.integers(1, 8))
    if draw(st.booleans()):
        body["name"] = draw(st.from_regex(r"[A-Za-z_][A-Za-z0-9_]{0,6}", fullmatch=True))
    return body


@st.composite
def pattern_body(draw, partial: bool = False):
    if not partial and draw(st.floats(0, 1)) < 0.5:
        return draw(plausible_pattern())
    keys = {
        "kind": st.one_of(st.sampled_from(["glow", "fog", "ray"]), JSON_VALUES),
        "name": NAMES,
        "scene": st.one_of(st.lists(POINT, min_size=1, max_size=2), JSON_VALUES),
        "target": st.one_of(st.lists(POINT, min_size=2, max_size=2), JSON_VALUES),
        "light": st.one_of(st.sampled_from(LIGHTS), JSON_VALUES),
        "rings": NUMBERS, "samples": NUMBERS, "weight": st.one_of(NUMBERS, JSON_VALUES),
        "extra": JSON_VALUES,
    }
    body = {}
    for key, strategy in keys.items():
        wanted = draw(st.floats(0, 1)) < (0.3 if partial or key in ("light", "rings", "extra", "weight") else 0.85)
        if wanted:
            body[key] = draw(strategy)
    if "extra" in body and draw(st.booleans()):
        body[draw(st.text(min_size=1, max_size=8))] = body.pop("extra")
    else:
        body.pop("extra", None)
    return body


@st.composite
def settings_body(draw):
    keys = {"alpha": st.one_of(NUMBERS, JSON_VALUES), "beta": st.one_of(NUMBERS, JSON_VALUES),
            "lights": st.one_of(st.lists(st.sampled_from(LIGHTS + ("/World/Nope",)), max_size=3), JSON_VALUES),
            "target_colorspace": st.one_of(st.sampled_from(["", "sRGB Encoded Rec.709 (sRGB)", "ACEScg", "nope"]),
                                           JSON_VALUES),
            "other": JSON_VALUES}
    return {k: draw(v) for k, v in keys.items() if draw(st.floats(0, 1)) < 0.4}


RAW_BODIES = st.one_of(
    st.binary(max_size=64),
    st.integers(10, 100000).map(lambda n: b"[" * n),
    st.integers(10, 60).map(lambda n: b'{"a":' * n + b"1" + b"}" * n),
    st.sampled_from([b'{"kind": "fog", "samples": NaN}', b'{"samples": Infinity}', b'{"kind": "glow", "rings": -Infinity}',
                     b"\xff\xfe{}", b'{"kind": "fog",', b"null", b"[]", b'"text"', b"1e400", b'{"samples": 1e400}']),
    st.integers(1, 2).map(lambda mib: b" " * ((mib << 20) + 1) + b"{}"))


@st.composite
def draw_request(draw):
    """(method, path, JSON body or None, raw body or None, auth: token | none | wrong, Origin or None)."""
    name = draw(st.one_of(st.sampled_from(["fog1", "fog2", "glow1", "ray1", "nothere"]), st.text(max_size=20)))
    quoted = urllib.parse.quote(name, safe="") or "x"
    route = draw(st.sampled_from(["add", "add", "add", "add", "replace", "replace", "delete", "settings", "state",
                                  "patterns", "get-settings", "image", "fit-get", "raw", "raw", "save", "fit",
                                  "fit-stop", "wrong-method", "unknown"]))
    body = raw = None
    method, path = {"add": ("POST", "/api/patterns"), "replace": ("PUT", f"/api/patterns/{quoted}"),
                    "delete": ("DELETE", f"/api/patterns/{quoted}"), "settings": ("PUT", "/api/settings"),
                    "state": ("GET", "/api/state"), "patterns": ("GET", "/api/patterns"),
                    "get-settings": ("GET", "/api/settings"), "fit-get": ("GET", "/api/fit"),
                    "save": ("POST", "/api/save"), "fit": ("POST", "/api/fit"), "fit-stop": ("DELETE", "/api/fit"),
                    "wrong-method": ("PATCH", "/api/patterns"), "unknown": ("GET", f"/api/{quoted}"),
                    "image": ("GET", f"/api/images/{draw(st.sampled_from(['scene', 'target', 'before', 'after', quoted]))}.png"
                              f"?quality={draw(st.sampled_from(['preview', 'fine', 'x']))}"),
                    "raw": (draw(st.sampled_from(["POST", "PUT"])),
                            draw(st.sampled_from(["/api/patterns", "/api/settings", f"/api/patterns/{quoted}"])))}[route]
    if route == "add":
        body = draw(pattern_body())
    elif route == "replace":
        body = draw(pattern_body(partial=True))
    elif route == "settings":
        body = draw(settings_body())
    elif route == "raw":
        raw = draw(RAW_BODIES)
    auth = draw(st.sampled_from(["token"] * 18 + ["none", "wrong"]))
    origin = draw(st.sampled_from([None] * 8 + ["http://evil.example"]))
    return route, method, path, body, raw, auth, origin


# -- the draw server -------------------------------------------------------------------------------

class DrawServer:
    """`usdfog draw --no-browser` over a copy of the street-lamps example (120x80 scene image)."""

    def __init__(self, root: pathlib.Path):
        from usdfog.cli import main
        shot = root / "shot"
        shot.mkdir()
        example = REPO / "examples" / "street_lamps"
        for name in ("street_lamps.usda", "look.usda", "target.jpg"):
            shutil.copy(example / name, shot / name)
        self.stage, self.layer = shot / "street_lamps.usda", shot / "draw.usda"
        with base._Capture():
            assert main(["pattern", "settings", str(self.stage), "--layer", str(self.layer), "--scene-resolution",
                         "120x80", "--target-image", str(shot / "target.jpg")]) == 0
        self.log = root / "draw.log"
        self.proc = subprocess.Popen([sys.executable, "-m", "usdfog", "draw", str(self.stage), "--layer",
                                      str(self.layer), "--no-browser"], stdin=subprocess.DEVNULL,
                                     stdout=subprocess.PIPE, stderr=open(self.log, "w"), text=True)
        lines: queue.Queue = queue.Queue()
        threading.Thread(target=lambda: lines.put(self.proc.stdout.readline()), daemon=True).start()
        url = lines.get(timeout=120).strip()
        parts = urllib.parse.urlsplit(url)
        self.host, self.port = parts.hostname, parts.port
        self.token = urllib.parse.parse_qs(parts.query)["token"][0]

    def request(self, method: str, path: str, data: bytes | None, headers: dict) -> tuple[int, bytes, str]:
        connection = http.client.HTTPConnection(self.host, self.port, timeout=60)
        try:
            connection.request(method, path, body=data, headers=headers)
            response = connection.getresponse()
            return response.status, response.read(), response.getheader("Content-Type", "")
        finally:
            connection.close()

    def reset(self):
        """Delete every pattern the page holds (not counted as cases)."""
        headers = {"Host": f"127.0.0.1:{self.port}", "Authorization": f"Bearer {self.token}"}
        status, state, _ = self.request("GET", "/api/state", None, headers)
        if status == 200:
            for p in json.loads(state)["patterns"]:
                self.request("DELETE", f"/api/patterns/{urllib.parse.quote(p['name'], safe='')}", None, headers)

    def close(self) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        return self.proc.returncode


def run_draw_request(server: DrawServer, request) -> tuple[str, object, float, list[str], dict]:
    route, method, path, body, raw, auth, origin = request
    headers = {"Host": f"127.0.0.1:{server.port}"}
    if auth == "token":
        headers["Authorization"] = f"Bearer {server.token}"
    elif auth == "wrong":
        headers["Authorization"] = "Bearer nope"
    if origin:
        headers["Origin"] = origin
    data = raw if raw is not None else (json.dumps(body).encode() if body is not None else None)
    if data is not None:
        headers["Content-Type"] = "application/json"
    problems = []
    started = time.perf_counter()
    try:
        status, answer, _ = server.request(method, path, data, headers)
    except (OSError, http.client.HTTPException) as exc:
        status, answer = f"no answer ({type(exc).__name__})", b""
    seconds = time.perf_counter() - started
    if status not in DRAW_STATUSES:
        problems.append(f"status: {status}")
    if seconds > MAX_SECONDS:
        problems.append(f"slow: {seconds:.1f} s")
    if isinstance(status, int) and status >= 400:
        try:
            said = json.loads(answer)["error"]
            if "\n" in said or not said.startswith("usdfog: error: "):
                problems.append(f"error line: {said[:200]!r}")
        except (ValueError, KeyError, TypeError):
            problems.append(f"error body: not the JSON error ({answer[:100]!r})")
    if auth != "token" and status not in (403,) and not (method == "GET" and status == 404 and path.startswith("/static")):
        problems.append(f"auth: {auth} got {status}")
    if origin and method not in ("GET", "HEAD") and auth == "token" and status != 403:
        problems.append(f"origin: another site's change got {status}")
    record = {"route": route, "method": method, "path": path[:200], "body": body if raw is None else None,
              "raw": None if raw is None else raw[:200].decode("latin-1"), "auth": auth, "origin": origin,
              "answer": answer[:300].decode("utf-8", "replace") if isinstance(answer, bytes) else str(answer)}
    key = f"{route} {'' if auth == 'token' else auth + ' '}{'origin ' if origin else ''}".strip()
    return key, status, seconds, problems, record


def fuzz_draw(cases: int, *, seed: int | None = None, derandomize: bool = False, root: pathlib.Path | None = None,
              progress=None) -> Tally:
    tally = Tally()
    own = root is None
    root = pathlib.Path(tempfile.mkdtemp(prefix="usdfog-fuzz-draw-")) if own else root
    server = DrawServer(root)
    started = time.perf_counter()

    def run(request):
        if tally.cases % 200 == 199:     # room for new patterns again (the stage's limits are reached)
            server.reset()
        tally.add(*run_draw_request(server, request))
        if progress and tally.cases % 500 == 0:
            progress("draw", tally)

    try:
        base.explore(draw_request(), cases, run, seed=seed, derandomize=derandomize)
        # Afterwards: the server answers, and said nothing but its start-up line.
        status, _, _ = server.request("GET", "/api/state", None, {"Host": f"127.0.0.1:{server.port}",
                                                                   "Authorization": f"Bearer {server.token}"})
        problems = [] if status == 200 else [f"status: the state after the run: {status}"]
        code = server.close()
        said = server.log.read_text().splitlines()
        if (len(said) != 2 or not said[0].startswith("usdfog: drawing on ") or said[1] != "usdfog: interrupted (SIGINT)"
                or code != 130):
            problems.append(f"server: exit {code}, stderr {said[:5]}")
        tally.add("the server, after the run", status, 0.0, problems, {"stderr": said[:20]})
    finally:
        server.close()
        tally.seconds = time.perf_counter() - started
        if own:
            shutil.rmtree(root, ignore_errors=True)
    return tally


# -- batch manifests -------------------------------------------------------------------------------

SHOW_PATHS = ["s1/street_lamps.usda", "s1/fit.usda", "s1/street_lamps.fogfit.usda", "s2/pier.usda", "s2/base.usda",
              "s2/fit.usda", "s2/shot.usda", "plate.png", "plate.####.png", "fifo.usda", "dir.usda", "gone.usda",
              "s3/nothing.usda", "r", "../outside.usda", "", "s1/../s1/street_lamps.usda", "st\udcffage.usda"]
FIELD_VALUES = {
    "stage": st.sampled_from(SHOW_PATHS), "target": st.sampled_from(SHOW_PATHS), "out": st.sampled_from(SHOW_PATHS),
    "into": st.sampled_from(SHOW_PATHS), "report": st.sampled_from(SHOW_PATHS),
    "layers": st.lists(st.sampled_from(SHOW_PATHS), max_size=3),
    "time": NUMBERS, "steps": NUMBERS, "max_evals": NUMBERS, "smooth": NUMBERS,
    "method": st.sampled_from(["least-squares", "nelder-mead", "powell", "simplex"]),
    "trials": st.sampled_from(["table", "exact", "pixels", "full", "some"]),
    "frames": st.one_of(st.sampled_from(["1-3", "1001-1024x2", "5-1", "1-200000", "x", "1,2,3"]),
                        st.lists(st.integers(-5, 5), max_size=4)),
    "require_converged": st.one_of(st.booleans(), JSON_VALUES), "polish": st.sampled_from(["pathtrace", "none"]),
    "objective": st.sampled_from(["auto", "hsv", "rgb", "lab"]), "target_colorspace": st.one_of(st.text(max_size=8), NUMBERS),
}


STAGES = ["s1/street_lamps.usda", "s2/pier.usda", "s2/shot.usda", "s1/../s1/street_lamps.usda"]
PLAUSIBLE = {"out": ["s1/fit.usda", "s2/fit.usda", "s1/out.usda", "s2/out.usda", "s2/base.usda", "s2/shot.usda"],
             "into": ["s2/shot.usda", "s1/street_lamps.usda", "s2/pier.usda"], "layers": ["s1/fit.usda", "s2/fit.usda"],
             "report": ["r", "s1/report", "s2/report"], "target": ["plate.png", "plate.####.png", "s2/fit.usda"]}


@st.composite
def shot_fields(draw):
    """A shot's fields: most of them plausible (a stage of the show, paths among its files, options
    of the right type), so that manifests reach the checks across shots and the cluster; the rest
    of every type."""
    if draw(st.floats(0, 1)) < 0.6:
        fields = {"stage": draw(st.sampled_from(STAGES))}
        for key, names in PLAUSIBLE.items():
            if draw(st.floats(0, 1)) < 0.3:
                fields[key] = ([draw(st.sampled_from(names))] if key == "layers" else draw(st.sampled_from(names)))
        if draw(st.floats(0, 1)) < 0.2:
            fields["frames"] = "1-3"
        if draw(st.floats(0, 1)) < 0.2:
            fields["steps"] = draw(st.integers(1, 64))
        return fields
    fields = {}
    if draw(st.floats(0, 1)) < 0.95:
        fields["stage"] = draw(st.one_of(st.sampled_from(SHOW_PATHS[:7] * 3), FIELD_VALUES["stage"]))
    for key, strategy in FIELD_VALUES.items():
        if key != "stage" and draw(st.floats(0, 1)) < 0.18:
            fields[key] = draw(st.one_of(strategy, JSON_VALUES) if draw(st.floats(0, 1)) < 0.2 else strategy)
    if draw(st.floats(0, 1)) < 0.05:
        fields[draw(st.text(min_size=1, max_size=10))] = draw(JSON_VALUES)
    return fields


def _toml_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return json.dumps(value) if value == value and abs(value) != float("inf") else "nan"
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, list):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{json.dumps(k)} = {_toml_value(v)}" for k, v in value.items()) + "}"
    return '""'


@st.composite
def manifest_case(draw):
    """(file name, text, results path or None)."""
    shots = draw(st.lists(shot_fields(), min_size=0, max_size=4))
    kind = draw(st.sampled_from([".jsonl"] * 6 + [".toml"] * 3 + [".json"]))
    if kind == ".toml":
        text = "".join("[[shot]]\n" + "".join(f"{json.dumps(k)} = {_toml_value(v)}\n" for k, v in s.items()) + "\n"
                       for s in shots)
    else:
        text = "".join(json.dumps(s) + "\n" for s in shots)
    mangle = draw(st.sampled_from(["none"] * 14 + ["truncate", "garbage", "deep", "nan", "bytes"]))
    if mangle == "truncate" and text:
        text = text[:draw(st.integers(0, len(text) - 1))]
    elif mangle == "garbage":
        text += draw(st.text(max_size=30)) + "\n"
    elif mangle == "deep":
        text += '{"stage": ' + "[" * draw(st.integers(30, 50000)) + "\n"
    elif mangle == "nan":
        text += '{"stage": "s1/street_lamps.usda", "time": NaN}\n'
    results = draw(st.one_of(st.none(), st.none(), st.sampled_from(SHOW_PATHS + ["results.jsonl"] * 6)))
    raw = draw(st.binary(max_size=40)) if mangle == "bytes" else None
    return kind, text, raw, results


def _show(root: pathlib.Path):
    """The files the manifests name: two shots' stages and layers, a target, a FIFO, a directory."""
    from usdfog.images import write_image
    import numpy as np
    (root / "s1").mkdir()
    (root / "s2").mkdir()
    shutil.copy(REPO / "examples/street_lamps/street_lamps.usda", root / "s1/street_lamps.usda")
    (root / "s1/fit.usda").write_text("#usda 1.0\n")
    (root / "s2/base.usda").write_text("#usda 1.0\n")
    (root / "s2/pier.usda").write_text('#usda 1.0\n(\n    subLayers = [@./base.usda@]\n)\n')
    (root / "s2/fit.usda").write_text("#usda 1.0\n# hand-made patterns\n")
    (root / "s2/shot.usda").write_text('#usda 1.0\n(\n    subLayers = [@./pier.usda@]\n)\n')
    (root / "st\udcffage.usda").write_text("#usda 1.0\n")
    os.mkfifo(root / "fifo.usda")
    (root / "dir.usda").mkdir()
    (root / "r").mkdir()
    y, x = np.mgrid[0:6, 0:8]
    write_image(root / "plate.png", np.stack([x / 8 + 0.1, y / 6 + 0.1, 0.3 + 0 * x], -1).astype(np.float32))


def run_manifest(case, root: pathlib.Path, number: int) -> tuple[str, object, float, list[str], dict]:
    from usdfog.cli import main
    kind, text, raw, results = case
    manifest = root / f"m{number}{kind}"
    if raw is not None:
        manifest.write_bytes(raw)
    else:
        manifest.write_text(text, errors="surrogateescape")
    argv = ["batch", str(manifest), "--scheduler", "tcp://127.0.0.1:1"]
    if results is not None:
        argv += ["--results", str(root / results)]
    before = base.snapshot(root)
    problems = []
    capture = base._Capture()
    started = time.perf_counter()
    with capture:
        try:
            code = main(argv)
        except BaseException as exc:     # noqa: BLE001 - anything escaping main is a bug
            if isinstance(exc, KeyboardInterrupt):
                raise
            code = f"escaped {type(exc).__name__}"
    seconds = time.perf_counter() - started
    if code not in BATCH_CODES:
        problems.append(f"exit: {code}")
    if "Traceback" in capture.err:
        problems.append("traceback")
    lines = capture.err.strip().splitlines()
    if len(lines) != 1 or not lines[0].startswith("usdfog: error: "):
        problems.append(f"stderr: {len(lines)} lines")
    if capture.out:
        problems.append("stdout")
    if seconds > MAX_SECONDS:
        problems.append(f"slow: {seconds:.1f} s")
    after = base.snapshot(root)
    # What a run may leave: its manifest; a results file it made (empty: locked before the cluster
    # is reached) and that file's lock, which stays by design (outputs.edit_lock).
    made, folders = {manifest.name}, []
    if results is not None:
        named = os.path.relpath(os.path.normpath(root / results), root)
        made |= {named, os.path.join(os.path.dirname(named), f".{os.path.basename(named)}.usdfog-lock")}
        # and the folders it is in that were not there (the lock makes them, as for any output)
        folder = os.path.dirname(named)
        while folder and not folder.startswith(".."):
            if folder not in before:
                folders.append(folder)
            folder = os.path.dirname(folder)
        made |= set(folders)
    changed = sorted(k for k in set(before) | set(after)
                     if before.get(k) != after.get(k) and not (k in made and k not in before))
    if changed:
        problems.append(f"files: {changed}")
    for name in made:                      # the next case starts from the same show
        path = root / name
        if (name not in before or name == manifest.name) and path.is_file() and not path.is_symlink():
            path.unlink()                  # (and every snapshot hashes the show only, not past manifests)
    for folder in folders:                 # deepest first
        with contextlib.suppress(OSError):
            (root / folder).rmdir()
    record = {"manifest": (raw.decode("latin-1") if raw is not None else text)[:600], "kind": kind,
              "results": results, "stderr": capture.err[-400:]}
    return f"{kind} {'--results ' if results else ''}", code, seconds, problems, record


def _warm_up(root: pathlib.Path):
    """One untimed run of each way through the batch's checks before the timed cases: the first
    run in this process imports what each needs (usdfog's CLI, the manifest readers, pxr, Dask's
    client), 1.6 s on an idle machine and up to 16 s at a load of 16, which a `usdfog batch`
    process spends at its start, not on its manifest."""
    import dask
    from usdfog.cli import main
    shots = '{"stage": "s1/street_lamps.usda", "into": "s2/shot.usda", "target": "plate.png"}\n'
    with dask.config.set({"distributed.comm.timeouts.connect": "0.2s"}), base._Capture():
        for name, text in (("w.jsonl", ""), ("w.jsonl", shots), ("w.toml", '[[shot]]\nstage = "s2/pier.usda"\n')):
            (root / name).write_text(text)
            main(["batch", str(root / name), "--scheduler", "tcp://127.0.0.1:1"])
            (root / name).unlink()


def fuzz_manifests(cases: int, *, seed: int | None = None, derandomize: bool = False,
                   root: pathlib.Path | None = None, progress=None) -> Tally:
    import dask

    os.environ.pop("USDFOG_DEBUG", None)
    tally = Tally()
    own = root is None
    root = pathlib.Path(tempfile.mkdtemp(prefix="usdfog-fuzz-manifests-")) if own else root
    _show(root)
    _warm_up(root)
    started = time.perf_counter()

    def run(case):
        tally.add(*run_manifest(case, root, tally.cases))
        if progress and tally.cases % 500 == 0:
            progress("manifests", tally)

    try:
        with dask.config.set({"distributed.comm.timeouts.connect": "0.2s"}):
            base.explore(manifest_case(), cases, run, seed=seed, derandomize=derandomize)
    finally:
        tally.seconds = time.perf_counter() - started
        if own:
            shutil.rmtree(root, ignore_errors=True)
    return tally


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--draw", type=int, default=10000, help="draw requests to generate (default 10000)")
    parser.add_argument("--manifests", type=int, default=10000, help="manifests to generate (default 10000)")
    parser.add_argument("--seed", type=int, default=None, help="hypothesis seed (default: random)")
    parser.add_argument("--results", type=pathlib.Path,
                        default=pathlib.Path(tempfile.gettempdir()) / "usdfog-fuzz-surfaces",
                        help="where the summaries and failures go")
    args = parser.parse_args(argv)
    args.results.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()

    def progress(what, t: Tally):
        print(f"{what}: {t.cases} cases, {dict(t.by_outcome)}, {len(t.failures)} failures, "
              f"{time.perf_counter() - start:.0f} s", file=sys.stderr, flush=True)

    failed = 0
    for name, count, run in (("draw", args.draw, fuzz_draw), ("manifest", args.manifests, fuzz_manifests)):
        if count <= 0:
            continue
        tally = run(count, seed=args.seed, progress=progress)
        summary = tally.summary()
        (args.results / f"{name}_summary.json").write_text(json.dumps(summary, indent=2) + "\n")
        with open(args.results / f"{name}_failures.jsonl", "w") as f:
            for row in tally.failures:
                f.write(json.dumps(row, default=str) + "\n")
        print(json.dumps({name: {k: summary[k] for k in ("cases", "seconds", "by_outcome", "slowest", "failures",
                                                          "failure_kinds")}}, indent=2))
        failed += len(tally.failures)
    print(f"details: {args.results}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
