"""The cases issue 20 lists, each run as a hostile user ran it, held or broken.

    python benchmarks/hostile.py [--tree DIR] [--only NAME...] [--out FILE]

Each case is what the issue says broke on HEAD 369caee (the batch, draw, OCIO and lock surfaces),
run against this tree's usdfog or, with `--tree DIR`, the one in DIR (first on PYTHONPATH; e.g.
the commit before: `git archive HEAD~1 | tar -x -C /tmp/before`), every process with a limit on its
address space (4 GiB: what grew to 9.8 GB ends as a MemoryError instead of taking the machine) and
a wall-clock limit (a case past it is a hang). A case holds when it gets what the README promises:
its documented exit code or HTTP status, one line `usdfog: error: ...` on stderr (or in the JSON
error), no traceback on any stream, within its time, and nothing lost (the files it names are
byte-identical afterwards) or left behind (no process, no temporary file that the next run keeps).

The batch cases that a tree does not refuse up front start a LocalCluster of one worker and fit
copies of the bundled examples (steps 32, at most 50 evaluations): a few minutes in all on such a
tree. The draw cases share one `usdfog draw --no-browser` per tree (restarted when a case kills
it); the page case drives Debian's chromium through Playwright. The markdown (stdout, and `--out`)
has a row per case: held or broken, and what happened.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import http.client
import json
import os
import pathlib
import queue
import re
import resource
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
import urllib.parse

import psutil

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))   # the suite's helpers
from children import Answering, interrupt, kill_mid_write, stop_the_gl_process  # noqa: E402

LIMIT = 4 << 30            # address space of every process a case starts
CHROMIUM = pathlib.Path("/usr/bin/chromium")


@dataclasses.dataclass
class Outcome:
    held: bool
    what: str


class World:
    """The tree under test, a scratch folder, and the environment its processes get."""

    def __init__(self, tree: pathlib.Path | None):
        self.tree = tree
        self.folder = pathlib.Path(tempfile.mkdtemp(prefix="usdfog-hostile-"))
        self.env = dict(os.environ)
        self.env.pop("USDFOG_DEBUG", None)
        if tree is not None:
            self.env["PYTHONPATH"] = os.pathsep.join([str(tree), self.env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
        self._draw = None
        self._count = 0

    def dir(self, name: str) -> pathlib.Path:
        self._count += 1
        d = self.folder / f"{self._count:02d}-{name}"
        d.mkdir()
        return d

    def usdfog(self, *args, cwd=None, timeout: float = 90, env=None, stdin=subprocess.DEVNULL):
        """(exit code or "hang", stdout, stderr, seconds) of `python -m usdfog ARGS`."""
        started = time.perf_counter()
        process = subprocess.Popen([sys.executable, "-m", "usdfog", *map(str, args)], cwd=cwd,
                                   env={**self.env, **(env or {})}, stdin=stdin, stdout=subprocess.PIPE,
                                   stderr=subprocess.PIPE, text=True, errors="replace", start_new_session=True,
                                   preexec_fn=_limited)
        try:
            out, err = process.communicate(timeout=timeout)
            code = process.returncode
        except subprocess.TimeoutExpired:
            _kill_group(process)
            out, err = process.communicate()
            code = "hang"
        return code, out, err, time.perf_counter() - started

    def close(self):
        if self._draw is not None:
            self._draw.close()
        shutil.rmtree(self.folder, ignore_errors=True)

    # -- one draw server for the API cases ---------------------------------------------------------

    def draw(self) -> "Draw":
        if self._draw is None or self._draw.proc.poll() is not None:
            self._draw = Draw(self)
        return self._draw


def _limited():
    resource.setrlimit(resource.RLIMIT_AS, (LIMIT, LIMIT))


def _kill_group(process):
    try:
        os.killpg(process.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass


def _sha(path: pathlib.Path) -> str | None:
    return hashlib.sha256(path.read_bytes()).hexdigest() if path.is_file() else None


def _one_line(err: str, code) -> tuple[bool, str]:
    lines = err.strip().splitlines()
    ok = len(lines) == 1 and lines[0].startswith("usdfog: error: ") and "Traceback" not in err
    return ok, f"exit {code}, {len(lines)} stderr line{'s' * (len(lines) != 1)}: {(lines[0] if lines else '')[:160]}"


def _expect(result, code: int, *names: str) -> Outcome:
    got, out, err, seconds = result
    ok, said = _one_line(err, got)
    named = all(n in err for n in names)
    return Outcome(got == code and ok and named, f"{said} ({seconds:.1f} s)")


# -- shots as the batches had them ------------------------------------------------------------

def _example(folder: pathlib.Path, name: str) -> pathlib.Path:
    shutil.copytree(ROOT / "examples" / name, folder, dirs_exist_ok=True)
    return folder / f"{name}.usda"


def _show(world: World) -> pathlib.Path:
    d = world.dir("show")
    _example(d / "s1", "street_lamps")
    _example(d / "s2", "foggy_pier")
    (d / "s1/shot.usda").write_text("#usda 1.0\n(\n    subLayers = [@./street_lamps.usda@]\n)\n")
    return d


FAST = {"steps": 32, "max_evals": 50}


def _batch(world: World, d: pathlib.Path, shots: list[dict], *extra, timeout: float = 400):
    manifest = d / "shots.jsonl"
    manifest.write_text("".join(json.dumps({**s, **FAST}) + "\n" for s in shots))
    return world.usdfog("batch", manifest, "--workers", 1, *extra, cwd=d, timeout=timeout)


def case_out_is_another_shots_layer(world: World) -> Outcome:
    d = _show(world)
    before = _sha(d / "s2/fit.usda")
    result = _batch(world, d, [{"stage": "s1/street_lamps.usda", "layers": ["s1/fit.usda"], "out": "s2/fit.usda"},
                               {"stage": "s2/foggy_pier.usda", "layers": ["s2/fit.usda"]}])
    kept = _sha(d / "s2/fit.usda") == before
    outcome = _expect(result, 2, "s2/fit.usda", "line 1")
    return Outcome(outcome.held and kept, f"{outcome.what}; shot 2's patterns layer {'kept' if kept else 'REPLACED'}")


def _results_case(world: World, shot: dict, results: str, *extra) -> Outcome:
    d = _show(world)
    before = {p: _sha(d / p) for p in ("s1/fit.usda", "s1/shot.usda", "s1/street_lamps.usda")}
    result = _batch(world, d, [shot], "--results", d / results, *extra)
    changed = [p for p, h in before.items() if _sha(d / p) != h]
    outcome = _expect(result, 5, "--results")
    return Outcome(outcome.held and not changed, f"{outcome.what}; {'changed: ' + ', '.join(changed) if changed else 'every file kept'}")


def case_results_is_a_layer_with_resume(world):
    return _results_case(world, {"stage": "s1/street_lamps.usda", "layers": ["s1/fit.usda"], "out": "s1/out.usda"},
                         "s1/fit.usda", "--resume")


def case_results_is_an_into_shot(world):
    return _results_case(world, {"stage": "s1/street_lamps.usda", "layers": ["s1/fit.usda"], "into": "s1/shot.usda",
                                 "out": "s1/out.usda"}, "s1/shot.usda")


def case_results_is_a_shots_out(world):
    d_result = _results_case(world, {"stage": "s1/street_lamps.usda", "layers": ["s1/fit.usda"], "out": "s1/B.usda"},
                             "s1/B.usda")
    return d_result


def case_missing_stage_before_the_cluster(world):
    d = world.dir("missing-stage")
    result = _batch(world, d, [{"stage": "gone.usda"}])
    return _expect(result, 2, "gone.usda")


# -- the CLI ------------------------------------------------------------------------------------------

def _fit_setup(world: World, name: str) -> tuple[pathlib.Path, pathlib.Path]:
    d = world.dir(name)
    return _example(d, "street_lamps"), d


def case_pattern_add_samples_huge(world):
    stage, d = _fit_setup(world, "samples-huge")
    result = world.usdfog("pattern", "add", stage, "fog", "--scene", "1,1:5,5", "--target", "1,1:5,5",
                          "--samples", "100000000", "--layer", d / "p.usda")
    return _expect(result, 2, "--samples")


def case_pattern_add_samples_beyond_int32(world):
    stage, d = _fit_setup(world, "samples-int32")
    result = world.usdfog("pattern", "add", stage, "fog", "--scene", "1,1:5,5", "--target", "1,1:5,5",
                          "--samples", "3000000000", "--layer", d / "p.usda")
    return _expect(result, 2, "--samples")


def case_pattern_add_name_with_newline(world):
    stage, d = _fit_setup(world, "name-newline")
    result = world.usdfog("pattern", "add", stage, "fog", "--scene", "1,1:5,5", "--target", "1,1:5,5",
                          "--name", "ok\n", "--layer", d / "p.usda")
    return _expect(result, 4, "--name")


def _lock_case(world, name, make) -> Outcome:
    stage, d = _fit_setup(world, name)
    make(d / ".p.usda.usdfog-lock")
    result = world.usdfog("pattern", "add", stage, "fog", "--scene", "1,1:5,5", "--target", "1,1:5,5",
                          "--layer", d / "p.usda")
    return _expect(result, 5, ".p.usda.usdfog-lock")


def case_lock_file_a_directory(world):
    return _lock_case(world, "lock-dir", lambda p: p.mkdir())


def case_lock_file_a_symlink(world):
    return _lock_case(world, "lock-symlink", lambda p: os.symlink(p.name, p))


def case_fit_into_the_stage(world):
    stage, d = _fit_setup(world, "into-stage")
    result = world.usdfog("fit", stage, "--layer", d / "fit.usda", "--into", stage, "--steps", 32)
    return _expect(result, 5, "--into")


def case_target_padding_huge(world):
    stage, d = _fit_setup(world, "padding")
    result = world.usdfog("fit", stage, "--layer", d / "fit.usda", "--target", d / "plate.%0999999999d.exr",
                          "--frames", "1-3", timeout=120)
    return _expect(result, 2, "--target")


def _config(path: pathlib.Path, kind: str):
    if kind == "fifo":
        os.mkfifo(path)
    else:
        path.write_bytes(b"ocio_profile_version: 2\nroles:\n  default: raw\ncolorspaces:\n  - !<ColorSpace>\n"
                         b"    name: r\xffaw\n")


def case_ocio_config_fifo(world):
    stage, d = _fit_setup(world, "ocio-fifo")
    _config(d / "cfg.ocio", "fifo")
    result = world.usdfog("--ocio-config", d / "cfg.ocio", "render", stage, "-o", d / "x.png", "--resolution", "16x12",
                          "--steps", 2, timeout=60)
    return _expect(result, 3, "cfg.ocio")


def case_ocio_env_fifo(world):
    stage, d = _fit_setup(world, "ocio-env-fifo")
    _config(d / "cfg.ocio", "fifo")
    result = world.usdfog("render", stage, "-o", d / "x.png", "--resolution", "16x12", "--steps", 2, timeout=60,
                          env={"OCIO": str(d / "cfg.ocio")})
    return _expect(result, 3, "cfg.ocio")


def case_ocio_config_not_utf8_render(world):
    stage, d = _fit_setup(world, "ocio-bytes-render")
    _config(d / "cfg.ocio", "bytes")
    result = world.usdfog("--ocio-config", d / "cfg.ocio", "render", stage, "-o", d / "x.png", "--resolution", "16x12",
                          "--steps", 2)
    return _expect(result, 3, "cfg.ocio")


def case_ocio_config_not_utf8_fit(world):
    stage, d = _fit_setup(world, "ocio-bytes-fit")
    _config(d / "cfg.ocio", "bytes")
    result = world.usdfog("fit", stage, "--layer", d / "fit.usda", "--steps", 32, "--max-evals", 20,
                          env={"OCIO": str(d / "cfg.ocio")})
    outcome = _expect(result, 3, "cfg.ocio")
    blamed = "target image" in result[2]
    return Outcome(outcome.held and not blamed, outcome.what + ("; blames the target image" if blamed else ""))


# -- --scheduler at something that is not Dask ----------------------------------------------------

def _scheduler_case(world, address: str) -> Outcome:
    d = _show(world)
    manifest = d / "shots.jsonl"
    manifest.write_text(json.dumps({"stage": "s1/street_lamps.usda", "layers": ["s1/fit.usda"]}) + "\n")
    result = world.usdfog("batch", manifest, "--scheduler", address, cwd=d, timeout=60)
    outcome = _expect(result, 9, "--scheduler")
    return Outcome(outcome.held and result[3] < 40, outcome.what)


def case_scheduler_http_400(world):
    peer = Answering(lambda c: (c.recv(4096), c.sendall(b"HTTP/1.1 400 Bad Request\r\nContent-Length: 0\r\n\r\n"),
                            time.sleep(120)))
    try:
        return _scheduler_case(world, peer.address)
    finally:
        peer.close()


def case_scheduler_http_server(world):
    web = subprocess.Popen([sys.executable, "-m", "http.server", "0", "--bind", "127.0.0.1"], cwd=world.folder,
                           stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        port = re.search(r"port (\d+)", web.stdout.readline()).group(1)
        return _scheduler_case(world, f"tcp://127.0.0.1:{port}")
    finally:
        web.kill()
        web.wait()


def case_scheduler_bytes_ff(world):
    peer = Answering(lambda c: (c.sendall(b"\xff" * 64), time.sleep(120)))
    try:
        return _scheduler_case(world, peer.address)
    finally:
        peer.close()


# -- draw -------------------------------------------------------------------------------------------

class Draw:
    def __init__(self, world: World, browser: str | None = None):
        d = world.dir("draw")
        self.stage = _example(d, "street_lamps")
        self.layer = d / "draw.usda"
        assert world.usdfog("pattern", "settings", self.stage, "--layer", self.layer, "--scene-resolution", "120x80",
                            "--target-image", d / "target.jpg")[0] == 0
        self.log = d / "draw.log"
        args = [sys.executable, "-m", "usdfog", "draw", str(self.stage), "--layer", str(self.layer)]
        env = {**world.env, **({"BROWSER": browser} if browser else {})}
        self.proc = subprocess.Popen([*args, *([] if browser else ["--no-browser"])], env=env, stdin=subprocess.DEVNULL,
                                     stdout=subprocess.PIPE, stderr=open(self.log, "w"), text=True,
                                     preexec_fn=_limited)
        lines: queue.Queue = queue.Queue()
        threading.Thread(target=lambda: lines.put(self.proc.stdout.readline()), daemon=True).start()
        self.url = lines.get(timeout=180).strip()
        parts = urllib.parse.urlsplit(self.url)
        self.port, self.token = parts.port, urllib.parse.parse_qs(parts.query)["token"][0]

    def request(self, method, path, data: bytes | None = None, headers=None, timeout=30):
        c = http.client.HTTPConnection("127.0.0.1", self.port, timeout=timeout)
        started = time.perf_counter()
        try:
            c.request(method, path, body=data, headers={"Authorization": f"Bearer {self.token}",
                                                        "Content-Type": "application/json", **(headers or {})})
            r = c.getresponse()
            return r.status, r.read(), time.perf_counter() - started
        except (OSError, http.client.HTTPException) as exc:
            return f"no answer in {timeout} s ({type(exc).__name__})", b"", time.perf_counter() - started
        finally:
            c.close()

    def close(self):
        interrupt(self.proc, 30)
        return self.log.read_text(errors="replace")


FOG = {"kind": "fog", "scene": [[10, 70], [60, 40]], "target": [[50, 350], [300, 200]]}


def _api_case(world, method, path, data: bytes, status: int, kept_state=True) -> Outcome:
    draw = world.draw()
    log_before = draw.log.read_text(errors="replace")
    got, body, seconds = draw.request(method, path, data, timeout=20)
    try:
        said = json.loads(body)["error"]
    except (ValueError, KeyError, TypeError):
        said = body[:120].decode("utf-8", "replace")
    after, state, after_seconds = draw.request("GET", "/api/state", timeout=20)
    grew = draw.log.read_text(errors="replace")[len(log_before):]
    held = (got == status and "\n" not in said and str(said).startswith("usdfog: error: ") and seconds < 5
            and (after == 200 or not kept_state) and "Traceback" not in grew)
    if got == 201:      # a base tree kept it: take it away again for the next case
        with_name = json.loads(body).get("name")
        draw.request("DELETE", f"/api/patterns/{urllib.parse.quote(with_name or '', safe='')}", timeout=20)
    return Outcome(held, f"HTTP {got} in {seconds:.1f} s: {str(said)[:110]}; then GET /api/state {after}"
                         f"{'; a traceback on its stderr' if 'Traceback' in grew else ''}")


def case_draw_samples_huge(world):
    return _api_case(world, "POST", "/api/patterns", json.dumps({**FOG, "samples": 100000000}).encode(), 400)


def case_draw_samples_3e6(world):
    return _api_case(world, "POST", "/api/patterns", json.dumps({**FOG, "samples": 3000000}).encode(), 400)


def case_draw_samples_1e308(world):
    return _api_case(world, "POST", "/api/patterns", json.dumps({**FOG, "samples": 1e308}).encode(), 400)


def case_draw_rings_and_samples_huge(world):
    return _api_case(world, "POST", "/api/patterns",
                     json.dumps({**FOG, "kind": "glow", "rings": 100000, "samples": 100000}).encode(), 400)


def case_draw_samples_2_63(world):
    return _api_case(world, "POST", "/api/patterns", json.dumps({**FOG, "samples": 2 ** 63}).encode(), 400)


def case_draw_nested_list(world):
    return _api_case(world, "POST", "/api/patterns", b"[" * 100000, 400)


def case_draw_nested_settings(world):
    return _api_case(world, "PUT", "/api/settings", b'{"a":' * 50000 + b"1" + b"}" * 50000, 400)


def case_draw_deep_name(world):
    return _api_case(world, "POST", "/api/patterns",
                     json.dumps({**FOG, "name": json.loads("[" * 900 + "]" * 900)}).encode(), 400)


def case_draw_name_with_newline(world):
    outcome = _api_case(world, "POST", "/api/patterns", json.dumps({**FOG, "name": "ok\n"}).encode(), 400)
    draw = world.draw()
    saved, body, _ = draw.request("POST", "/api/save", timeout=30)
    return Outcome(outcome.held and saved == 200, f"{outcome.what}; Save then {saved}")


def case_draw_origin_not_checked(world):
    draw = world.draw()
    got, body, _ = draw.request("POST", "/api/patterns", json.dumps(FOG).encode(), headers={"Origin": "http://evil.example"})
    if got == 201:
        draw.request("DELETE", f"/api/patterns/{json.loads(body)['name']}")
    return Outcome(got == 403, f"a change from Origin http://evil.example with the token: HTTP {got}")


RECORDER = '#!/bin/sh\nprintf \'%s\\n\' "$@" >> "$(dirname "$0")/argv.txt"\n'


def case_token_on_the_browsers_command_line(world):
    d = world.dir("browser")
    recorder = d / "browser.sh"
    recorder.write_text(RECORDER)
    recorder.chmod(0o755)
    draw = Draw(world, browser=str(recorder))
    try:
        deadline = time.monotonic() + 60
        while not (d / "argv.txt").exists() and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(0.3)
        argv = (d / "argv.txt").read_text().splitlines() if (d / "argv.txt").exists() else []
    finally:
        draw.close()
    leaked = any(draw.token in a for a in argv)
    return Outcome(bool(argv) and not leaked, f"the browser's command line: {argv[:1]}"
                                              f"{' (the token)' if leaked else ''}")


def case_token_stays_in_the_address(world):
    if not CHROMIUM.exists():
        return Outcome(False, "no /usr/bin/chromium to open the page with")
    from playwright.sync_api import sync_playwright
    draw = world.draw()
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=str(CHROMIUM), headless=True,
                                    args=["--no-sandbox", "--headless", "--disable-gpu"])
        try:
            page = browser.new_page()
            page.goto(draw.url)
            page.wait_for_function("window.usdfog && window.usdfog.ready", timeout=60000)
            address = page.url
        finally:
            browser.close()
    return Outcome("token" not in address, f"the address bar after the page loaded: {address.split('?')[0]}"
                                           f"{'?token=...' if 'token' in address else ''}")


def case_page_waits_on_the_render(world):
    """A held-out 600x400 stage with two saved patterns, opened while the scene cannot render (the
    GL process stopped as soon as it starts Python: a machine loaded enough that the first render
    takes minutes): within 10 s the page shows the patterns, the target, the lights and the fit
    settings, the scene as "rendering…"."""
    if not CHROMIUM.exists():
        return Outcome(False, "no /usr/bin/chromium to open the page with")
    from playwright.sync_api import sync_playwright
    d = world.dir("page")
    stage = _example(d, "street_lamps")
    layer = d / "held_out.usda"
    for args in (["settings", "--scene-resolution", "600x400", "--target-image", d / "target.jpg"],
                 ["add", "glow", "--scene", "200,150:230,150", "--target", "200,150:230,150", "--name", "halo"],
                 ["add", "fog", "--scene", "10,370:300,200", "--target", "20,370:300,200", "--name", "haze"]):
        got = world.usdfog("pattern", args[0], stage, *args[1:], "--layer", layer)
        if got[0] != 0:
            return Outcome(False, f"pattern {args[0]}: {got[2].strip()[:120]}")
    proc = subprocess.Popen([sys.executable, "-m", "usdfog", "draw", str(stage), "--layer", str(layer), "--no-browser"],
                            env=world.env, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                            stderr=subprocess.DEVNULL, text=True, preexec_fn=_limited)
    gl = None
    try:
        gl = stop_the_gl_process(proc, 60)
        url = proc.stdout.readline().strip()
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=str(CHROMIUM), headless=True,
                                        args=["--no-sandbox", "--headless", "--disable-gpu"])
            try:
                page = browser.new_page()
                opened = time.perf_counter()
                page.goto(url)
                try:
                    page.wait_for_function("window.usdfog && window.usdfog.ready && window.usdfog.shown('target')",
                                           timeout=10000)
                except Exception:
                    pass
                seconds = time.perf_counter() - opened
                seen = page.evaluate("""() => ({
                    patterns: [...document.querySelectorAll('#patterns li.pattern')].map(e => e.dataset.name),
                    target: Boolean(window.usdfog && window.usdfog.shown && window.usdfog.shown('target')),
                    lights: document.querySelectorAll('#lights li').length,
                    alpha: document.querySelector('#alpha').value,
                    scene: document.querySelector('#scene-quality').textContent})""")
            finally:
                browser.close()
    finally:
        interrupt(proc, 30, stopped=gl)
    held = (gl is not None and seen["patterns"] == ["halo", "haze"] and seen["target"] and seen["lights"] > 0
            and seen["alpha"] != "" and seen["scene"] == "rendering…" and seconds < 10)
    return Outcome(held, f"{'GL process stopped; ' if gl else 'no GL process seen; '}after {seconds:.1f} s the page "
                         f"showed patterns {seen['patterns']}, target {'shown' if seen['target'] else 'not shown'}, "
                         f"{seen['lights']} lights, alpha {seen['alpha']!r}, the scene {seen['scene']!r}")


def _descendants(pid: int) -> list[psutil.Process]:
    try:
        return psutil.Process(pid).children(recursive=True)
    except psutil.Error:
        return []


def case_draw_sigkill_leaves_nothing(world):
    """SIGKILL of draw: its GL process (and anything it started) goes; its temporary directory is
    removed by the next `usdfog draw`."""
    draw = Draw(world)
    time.sleep(1.0)
    children = _descendants(draw.proc.pid)
    draw.proc.kill()
    draw.proc.wait()
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and any(c.is_running() and c.status() != psutil.STATUS_ZOMBIE for c in children
                                              if _exists(c)):
        time.sleep(0.1)
    alive = [c.pid for c in children if _exists(c) and c.is_running() and c.status() != psutil.STATUS_ZOMBIE]
    left = list(pathlib.Path(tempfile.gettempdir()).glob(f"usdfog-draw-*{draw.proc.pid}*"))
    again = Draw(world)
    still = [p for p in left if p.exists()]
    again.close()
    for path in still:
        shutil.rmtree(path, ignore_errors=True)
    return Outcome(not alive and not still, f"{len(children)} processes it started, {len(alive)} alive 30 s after; "
                                            f"its temporary directory {'kept by' if still else 'gone after'} the next draw")


def _exists(process: psutil.Process) -> bool:
    try:
        process.status()
        return True
    except psutil.Error:
        return False


def case_draw_shutdown_says_one_line(world):
    """Ctrl-C, three times: the server's stderr holds its start-up line and its interrupted line,
    never a resource tracker's warning after them."""
    extra = []
    for _ in range(3):
        draw = Draw(world)
        time.sleep(2.0)
        said = draw.close().splitlines()
        extra += [l for l in said if not (l.startswith("usdfog: drawing on ") or l == "usdfog: interrupted (SIGINT)")]
    return Outcome(not extra, f"lines besides usdfog's own: {extra[:2]}" if extra else "only usdfog's own lines")


def case_usd_temporary_after_sigkill(world):
    d = world.dir("usd-temporary")
    out = d / "shot.fogfit.usda"
    ours, _ = kill_mid_write(out, env=world.env)
    usd = [p.name for p in d.iterdir() if p.name != ours]
    subprocess.run([sys.executable, "-c", "import pathlib, sys; from usdfog.outputs import atomic_path\n"
                    "with atomic_path(pathlib.Path(sys.argv[1])) as t: pathlib.Path(t).write_text('#usda 1.0\\n')",
                    str(out)], env=world.env, check=True)
    left = sorted(p.name for p in d.iterdir() if ".usdfog-" in p.name)
    return Outcome(bool(usd) and not left, f"USD's temporary file {usd[:1]}; after the next write: {left or 'none left'}")


CASES = [
    ("data loss: a shot's out is another shot's layer", case_out_is_another_shots_layer),
    ("data loss: --results is a layer (--resume)", case_results_is_a_layer_with_resume),
    ("data loss: --results is an --into shot", case_results_is_an_into_shot),
    ("data loss: --results is a shot's out", case_results_is_a_shots_out),
    ("draw: samples 100000000", case_draw_samples_huge),
    ("draw: samples 3000000", case_draw_samples_3e6),
    ("draw: samples 1e308", case_draw_samples_1e308),
    ("draw: rings 100000, samples 100000", case_draw_rings_and_samples_huge),
    ("draw: samples 2^63", case_draw_samples_2_63),
    ("pattern add --samples 100000000", case_pattern_add_samples_huge),
    ("pattern add --samples 3000000000", case_pattern_add_samples_beyond_int32),
    ("--scheduler: an HTTP server answering 400", case_scheduler_http_400),
    ("--scheduler: python -m http.server", case_scheduler_http_server),
    ("--scheduler: 64 bytes of 0xff", case_scheduler_bytes_ff),
    ("--ocio-config a FIFO", case_ocio_config_fifo),
    ("OCIO a FIFO", case_ocio_env_fifo),
    ("an OCIO config with a 0xff byte: render", case_ocio_config_not_utf8_render),
    ("an OCIO config with a 0xff byte: fit", case_ocio_config_not_utf8_fit),
    ("fit --target plate.%0999999999d.exr --frames 1-3", case_target_padding_huge),
    ("draw: '[' * 100000", case_draw_nested_list),
    ("draw: 50,000 nested objects in PUT /api/settings", case_draw_nested_settings),
    ("draw: a 900-deep name", case_draw_deep_name),
    ("pattern add --name 'ok\\n'", case_pattern_add_name_with_newline),
    ("draw: name 'ok\\n', then Save", case_draw_name_with_newline),
    ("a lock file that is a directory", case_lock_file_a_directory),
    ("a lock file that is a symlink", case_lock_file_a_symlink),
    ("the token on the browser's command line", case_token_on_the_browsers_command_line),
    ("the token left in the address bar", case_token_stays_in_the_address),
    ("the page waits on the preview render (600x400, two saved patterns)", case_page_waits_on_the_render),
    ("Origin not checked", case_draw_origin_not_checked),
    ("SIGKILL of draw: its GL process and temporary directory", case_draw_sigkill_leaves_nothing),
    ("USD's temporary file after a SIGKILL mid-write", case_usd_temporary_after_sigkill),
    ("a missing stage in a manifest, before any cluster", case_missing_stage_before_the_cluster),
    ("fit stage.usda --into stage.usda", case_fit_into_the_stage),
    ("draw's shutdown: no resource tracker warning", case_draw_shutdown_says_one_line),
]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--tree", type=pathlib.Path, default=None)
    parser.add_argument("--only", nargs="*", default=None, help="run the cases whose names contain these words")
    parser.add_argument("--out", type=pathlib.Path, default=None)
    args = parser.parse_args(argv)
    world = World(args.tree)
    rows, held = [], 0
    started = time.perf_counter()
    try:
        for name, run in CASES:
            if args.only and not any(w in name for w in args.only):
                continue
            case_started = time.perf_counter()
            try:
                outcome = run(world)
            except Exception as exc:           # the script's own trouble with a case: counted broken, said
                outcome = Outcome(False, f"the case could not run: {type(exc).__name__}: {exc}")
            held += outcome.held
            rows.append(f"| {name} | {'held' if outcome.held else '**broken**'} | "
                        f"{outcome.what.replace('|', '/')} | {time.perf_counter() - case_started:.0f} |")
            print(rows[-1], file=sys.stderr, flush=True)
    finally:
        world.close()
    command = "python benchmarks/hostile.py " + " ".join(argv if argv is not None else sys.argv[1:])
    text = "\n".join([f"`{command.strip()}`", "",
                      f"{held} of {len(rows)} cases held ({'the tree ' + str(args.tree) if args.tree else 'this tree'}; "
                      f"{time.perf_counter() - started:.0f} s, load average {os.getloadavg()[0]:.1f} at the end).", "",
                      "| case | | what happened | s |", "|---|---|---|---:|", *rows]) + "\n"
    print(text)
    if args.out:
        args.out.write_text(text)
    return 0 if held == len(rows) else 1


if __name__ == "__main__":
    sys.exit(main())
